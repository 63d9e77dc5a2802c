"""Parameters of the seed-001 plant: Table 1 from geometry, listing, replacement, validation.

The reference numbers below are written out independently from the paper
(Table 1, Eq. 2-5) and the seeds README ("Seed 001", items 1-5); nothing here
re-uses the product's formulas.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from toolbox.parameters import (
    DrillStringGeometry,
    ParameterError,
    PipeSection,
    PlantParameters,
    from_geometry,
    get_preset,
    seed001,
    seed001_geometry,
)

# Table 1 as printed (c_h: the printed 465.39; the formula gives 465.38, README item 4).
TABLE1 = {
    "bha_mass": 909.52,            # m_t [kg]
    "area_moment": 4.07e-5,        # I_a [m^4]
    "hydraulic_damping": 465.39,   # c_h [N s^2/m^2]
    "torsional_damping": 178.21,   # c_t [N m s/rad]
    "string_inertia": 455.24,      # I_m [kg m^2]
    "torsional_stiffness": 314.56,  # k_t [N m/rad]
}

# Tolerance for Table 1: 0.5 %.  Table 1 prints 5 significant figures (I_a only 3,
# i.e. +-0.12 %), and k_t needs G = 82.6 GPa printed to 3 figures (+-0.06 %).  0.5 % is
# well above these rounding errors and well below any wrong formula (e.g. /4 instead
# of /8 in Eq. 2-3 is 100 %, rho for pi in I_a is a factor 2500).
TABLE1_RTOL = 5e-3


def _independent_table1() -> dict[str, float]:
    """Eq. 2-4 and README item 4, written out from the raw geometry numbers."""
    rho, rho_f, C_A, C_D, G = 7800.0, 1500.0, 1.7, 1.0, 82.6e9
    D_co, D_ci, L_c = 0.171, 0.071, 8.55
    m = math.pi * rho * (D_co**2 - D_ci**2) * L_c / 8            # Eq. 2
    m_f = math.pi * rho_f * (D_ci**2 + C_A * D_co**2) * L_c / 8  # Eq. 3
    I_a = math.pi * (D_co**4 - D_ci**4) / 64

    def polar(do, di):
        return math.pi * (do**4 - di**4) / 32

    # (length, D_o, D_i): drill pipe, heavy-weight pipe, collars (README item 4)
    pipe = (4733.6, 0.140, 0.119)
    bha = [(171.3, 0.140, 0.076), (294.9, 0.171, 0.071)]
    I_pipe = rho * polar(pipe[1], pipe[2]) * pipe[0]
    I_bha = sum(rho * polar(do, di) * L for L, do, di in bha)
    I_m = I_bha + I_pipe / 3                                      # Eq. 4
    k_t = G * polar(pipe[1], pipe[2]) / pipe[0]
    c_t = 0.35 * I_m + 0.06 * k_t                                 # Rayleigh damping
    c_h = 2 * rho_f * C_D * D_co * L_c / (3 * math.pi)
    return {"bha_mass": m + m_f, "area_moment": I_a, "hydraulic_damping": c_h,
            "torsional_damping": c_t, "string_inertia": I_m, "torsional_stiffness": k_t}


@pytest.mark.parametrize("name", sorted(TABLE1))
def test_geometry_reproduces_table1(name):
    params = from_geometry(seed001_geometry())
    assert params[name] == pytest.approx(TABLE1[name], rel=TABLE1_RTOL)
    # The independent formulas agree with the product to round-off (1e-12: same
    # arithmetic, different order of operations).
    assert params[name] == pytest.approx(_independent_table1()[name], rel=1e-12)


def test_independent_formulas_match_table1():
    # The oracle itself must reproduce Table 1 (else the test above proves nothing).
    # c_h: 465.38 computed vs 465.39 printed (README item 4); all within 0.5 %.
    ref = _independent_table1()
    assert ref["hydraulic_damping"] == pytest.approx(465.38, abs=5e-3)
    for name, value in TABLE1.items():
        assert ref[name] == pytest.approx(value, rel=TABLE1_RTOL), name


def test_from_geometry_static_method_and_preset_agree():
    geo = seed001_geometry()
    a = from_geometry(geo)
    b = PlantParameters.from_geometry(geo)
    assert a == b
    preset = seed001()
    # The preset holds Table 1 as printed; the geometry constructor the computed values:
    # they agree to the Table-1 tolerance, and exactly on every non-derived parameter.
    # (bha_inertia is derived from the geometry too: 233.365 computed, 233.38 in the preset.)
    derived = set(TABLE1) | {"bha_inertia"}
    for name in preset.names():
        if name in derived:
            assert a[name] == pytest.approx(preset[name], rel=TABLE1_RTOL), name
        else:
            assert a[name] == preset[name], name


def test_bha_inertia_from_geometry():
    # I_BHA = rho J L of the rigid sections (README item 4): 171.3 m of 0.140/0.076 m and
    # 294.9 m of 0.171/0.071 m, rho = 7800.  Tolerance 1e-12: the same closed form.
    rho = 7800.0

    def polar(do, di):
        return math.pi * (do**4 - di**4) / 32

    I_bha = rho * (polar(0.140, 0.076) * 171.3 + polar(0.171, 0.071) * 294.9)
    assert from_geometry(seed001_geometry())["bha_inertia"] == pytest.approx(I_bha, rel=1e-12)
    assert seed001()["bha_inertia"] == pytest.approx(I_bha, rel=TABLE1_RTOL)
    with pytest.raises(ParameterError) as err:
        seed001().replace(bha_inertia=500.0)          # > I_m = 455.24 is impossible (Eq. 4)
    _assert_message(err, "bha_inertia", "500", "string_inertia")


def test_seed001_corrections():
    # README items 1-3: b0 = 0.0239 m, e = 14 mm, r_c = 22.5 mm (exact: these are set, not computed).
    p = seed001()
    assert p["b0"] == 0.0239
    assert p["eccentricity"] == 0.014
    assert p["radial_clearance"] == 0.0225
    assert p["wob"] == 220e3 and p["surface_speed"] == 12.57


def test_info_lists_every_field_with_metadata():
    p = seed001()
    rows = p.info()
    names = [r.name for r in rows]
    assert len(names) == len(set(names)), "flat parameter names must be unique"
    groups = [f.name for f in dataclasses.fields(p)]
    assert {r.group for r in rows} == set(groups)
    n_fields = sum(len(dataclasses.fields(getattr(p, g))) for g in groups)
    assert len(rows) == n_fields
    for r in rows:
        assert r.unit.strip(), f"{r.name}: no unit"
        assert r.source.strip(), f"{r.name}: no source"
        assert r.description.strip(), f"{r.name}: no description"
        assert getattr(getattr(p, r.group), r.name) == r.value
        assert p[r.name] == r.value
    assert p.names() == names
    assert p.as_dict() == {r.name: r.value for r in rows}
    # A few units that Table 1 prints wrongly and the README corrects (item 5).
    units = {r.name: r.unit for r in rows}
    assert units["torsional_stiffness"] == "N m/rad"
    assert units["torsional_damping"] == "N m s/rad"
    assert units["b0"] == "m"


def test_replace_returns_validated_copy():
    p = seed001()
    q = p.replace(wob=160e3, surface_speed=10.47, contact_width=1e-7)
    assert (q["wob"], q["surface_speed"], q["contact_width"]) == (160e3, 10.47, 1e-7)
    assert p["wob"] == 220e3 and p["contact_width"] == 1e-6     # original untouched (frozen)
    for name in p.names():
        if name not in ("wob", "surface_speed", "contact_width"):
            assert q[name] == p[name], name
    assert isinstance(q["wob"], float)
    # Zero is allowed where the physics allows it (non-negative fields).
    z = p.replace(torsional_damping=0.0, wob=0.0, eccentricity=0.0)
    assert z["torsional_damping"] == 0.0 and z["wob"] == 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.bha.bha_mass = 1.0  # type: ignore[misc]


def _assert_message(err: pytest.ExceptionInfo, *parts: str) -> None:
    msg = str(err.value)
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


@pytest.mark.parametrize("name,value,limit", [
    ("b0", 0.0, "> 0"),
    ("bha_mass", -909.52, "> 0"),
    ("string_inertia", 0.0, "> 0"),
    ("contact_width", -1e-6, "> 0"),
    ("radial_clearance", 0.0, "> 0"),
    ("radial_clearance", -0.001, "> 0"),
    ("torsional_damping", -1.0, ">= 0"),
    ("wob", -1.0, ">= 0"),
])
def test_sign_errors_name_field_value_limit(name, value, limit):
    with pytest.raises(ParameterError) as err:
        seed001().replace(**{name: value})
    _assert_message(err, name, f"{value:g}", limit)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected(value):
    with pytest.raises(ParameterError) as err:
        seed001().replace(bha_length=value)
    _assert_message(err, "bha_length", str(value), "finite")


def test_non_number_rejected():
    with pytest.raises(ParameterError) as err:
        seed001().replace(wob="220 kN")
    _assert_message(err, "wob", "220 kN")


def test_inner_diameter_must_be_below_outer():
    with pytest.raises(ParameterError) as err:
        seed001().replace(bha_inner_diameter=0.171)
    _assert_message(err, "bha_inner_diameter", "0.171", "bha_outer_diameter")
    with pytest.raises(ParameterError) as err:
        PipeSection(100.0, 0.140, 0.150)
    _assert_message(err, "inner_diameter", "0.15", "outer_diameter", "0.14")


def test_geometry_validation():
    with pytest.raises(ParameterError, match="pipe"):
        DrillStringGeometry(pipe=(), bha=(), collar=PipeSection(1.0, 0.171, 0.071))
    with pytest.raises(ParameterError, match="shear_modulus"):
        dataclasses.replace(seed001_geometry(), shear_modulus=-1.0)


def _independent_buckling_wob(p: PlantParameters) -> float:
    """Eq. 5 > 0 for all bit speeds >= 0  <=>  W < K0 / (b0 g_max pi^3/(2L^2) + pi^2/(2L)).

    g(w) = tanh(b1 w) + b2 w/(1 + b3 w^2) is the Tucker-Wang shape (Eq. 8); its
    maximum over w >= 0 is found here on a dense grid refined by a bounded search.
    """
    b0, b1, b2, b3 = (p[n] for n in ("b0", "b1", "b2", "b3"))
    L, E, I_a = p["bha_length"], p["youngs_modulus"], p["area_moment"]

    def g(w):
        return np.tanh(b1 * w) + b2 * w / (1 + b3 * w**2)

    w = np.linspace(0.0, 20.0, 200001)
    i = int(np.argmax(g(w)))
    res = minimize_scalar(lambda s: -g(s), bounds=(w[max(i - 1, 0)], w[i + 1]), method="bounded",
                          options={"xatol": 1e-12})
    g_max = -res.fun
    K0 = E * I_a * math.pi**4 / (2 * L**3)
    return K0 / (b0 * g_max * math.pi**3 / (2 * L**2) + math.pi**2 / (2 * L))


def test_buckling_wob_rejected_with_limit():
    p = seed001()
    limit = _independent_buckling_wob(p)
    # 1.18 MN with Table 1: the paper's 160/220 kN are far inside.
    assert 1.1e6 < limit < 1.3e6
    # Agreement with the product's limit: 1e-8 relative (both maximise the same smooth
    # function; the bounded search converges to ~1e-12 in the argument, the value is
    # flat there so its error is far smaller).
    assert p.buckling_wob() == pytest.approx(limit, rel=1e-8)

    p.replace(wob=limit * (1 - 1e-6))   # just below: accepted
    with pytest.raises(ParameterError) as err:
        p.replace(wob=limit * (1 + 1e-6))
    msg = str(err.value)
    assert msg.startswith("wob")
    found = re.search(r"must be < ([0-9.eE+-]+) N", msg)
    assert found, msg
    # The message prints the limit to 6 significant figures.
    assert float(found.group(1)) == pytest.approx(limit, rel=1e-5)


def test_buckling_limit_depends_on_geometry():
    # A longer BHA section buckles earlier (K0 ~ 1/L^3): the check must use the current values.
    with pytest.raises(ParameterError, match="wob"):       # 220 kN buckles a 30 m section
        seed001().replace(bha_length=30.0)
    p = seed001().replace(bha_length=30.0, wob=50e3)
    assert p.buckling_wob() == pytest.approx(_independent_buckling_wob(p), rel=1e-8)
    assert 5e4 < p.buckling_wob() < 1.2e5
    with pytest.raises(ParameterError, match="wob"):
        p.replace(wob=1.2e5)


def test_unknown_parameter_name():
    with pytest.raises(ParameterError) as err:
        seed001().replace(weight_on_bit=1.0)
    _assert_message(err, "weight_on_bit", "wob")      # lists the known names
    with pytest.raises(ParameterError, match="no_such"):
        seed001()["no_such"]


def test_presets():
    assert get_preset("seed001") == seed001()
    with pytest.raises(ParameterError) as err:
        get_preset("seed999")
    _assert_message(err, "seed999", "seed001")
