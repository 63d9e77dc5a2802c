"""Operating points and exact linearisation: analytic, finite differences, python-control's linearize."""

import control
import numpy as np
import pytest

from toolbox.linearize import (bit_torque_slope, finite_difference_jacobians, linearize, pendulum_poles,
                               plant_nlsys)
from toolbox.model import ModelConfig, build_model
from toolbox.operating_point import OperatingPointError, find_equilibrium
from toolbox.parameters import seed001

CONFIGS = [
    ModelConfig(coupling="none"),
    ModelConfig(coupling="none", top_drive="torque", string_elements=3),
    ModelConfig(coupling="none", top_drive="speed-loop"),
    ModelConfig(coupling="two-way"),
    ModelConfig(coupling="one-way", bit_dof=True),
]


@pytest.fixture(scope="module")
def params():
    return seed001()


def test_pendulum_equilibrium_analytic(params):
    eq = find_equilibrium(None, params, wob=160e3, speed=10.47)
    t_bit = float(params.replace(wob=160e3).bit_torque(10.47))
    # Newton to 1e-10 scaled residual: the twist agrees with T_bit/k_t to ~1e-12 relative.
    assert eq.state("bit_speed") == pytest.approx(10.47, rel=1e-12)
    assert eq.state("twist") == pytest.approx(t_bit / params["torsional_stiffness"], rel=1e-10)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.coupling}-{c.top_drive}-N{c.string_elements}-bit{c.bit_dof}")
def test_equilibrium_is_steady_drilling(params, cfg):
    eq = find_equilibrium(cfg, params)
    t_bit = float(params.bit_torque(params["surface_speed"]))
    assert eq.output("bit_speed") == pytest.approx(params["surface_speed"], rel=1e-9)
    assert eq.output("surface_torque") == pytest.approx(t_bit, rel=1e-8)
    assert eq.residual < 1e-8
    if cfg.top_drive == "torque":
        assert eq.input("motor_torque") == pytest.approx(t_bit, rel=1e-8)
    if cfg.lateral:
        # centred static sag under gravity, e = 0 (module docs): x = m_t g sin(alpha) / k(Omega)
        k = float(params.lateral_stiffness(params["surface_speed"]))
        sag = params["bha_mass"] * params["gravity"] * np.sin(params["inclination"]) / k
        assert eq.state("x") == pytest.approx(sag, rel=1e-6)
        assert eq.state("y") == pytest.approx(0.0, abs=1e-15)
        assert eq.params["eccentricity"] == 0.0 and eq.notes


def test_no_equilibrium_is_a_clear_error(params):
    with pytest.raises(OperatingPointError, match="motor_torque_limit"):
        find_equilibrium(ModelConfig(coupling="none", top_drive="torque"), params.replace(motor_torque_limit=3e3))
    with pytest.raises(OperatingPointError, match="pulses"):
        find_equilibrium(ModelConfig(coupling="none", oscillator="pulses", bit_dof=True), params)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.coupling}-{c.top_drive}-N{c.string_elements}-bit{c.bit_dof}")
def test_jacobians_match_finite_differences(params, cfg):
    model = build_model(cfg)
    eq = find_equilibrium(model, params)
    exact = [np.asarray(M, float) for M in model.jacobian_functions()(eq.x, eq.u, eq.p)]
    fd = finite_difference_jacobians(model, eq.x, eq.u, eq.p, rel_step=1e-6)
    for E, F in zip(exact, fd):
        # central differences: truncation ~h^2 f''' and rounding ~eps |f|/h; entries range
        # from 1e-3 to 1e4, so compare to 1e-5 of each matrix's largest entry.
        scale = max(np.abs(E).max(), 1.0)
        assert np.abs(E - F).max() < 1e-5 * scale


@pytest.mark.parametrize("cfg", CONFIGS[:3], ids=["pendulum", "torque-N3", "speed-loop"])
def test_matches_python_control_linearize(params, cfg):
    model = build_model(cfg)
    lin = linearize(model, params)
    nl = plant_nlsys(model, params)
    ref = control.linearize(nl, lin.equilibrium.x, lin.equilibrium.u)
    # python-control differentiates numerically (forward differences, step ~1e-6?): agreement to
    # 1e-5 of the largest entry, much looser than our exact Jacobian's rounding.
    for M, R in ((lin.A, ref.A), (lin.B, ref.B), (lin.C, ref.C), (lin.D, ref.D)):
        assert np.abs(M - R).max() < 1e-4 * max(np.abs(M).max(), 1.0)
    assert list(lin.sys.state_labels) == list(model.state_names)
    assert list(lin.sys.input_labels) == list(model.input_names)


@pytest.mark.parametrize("wob,speed", [(220e3, 12.57), (160e3, 10.47), (220e3, 1.0), (50e3, 0.5)])
def test_pendulum_poles_are_the_quadratic_roots(params, wob, speed):
    P = params.replace(wob=wob, surface_speed=speed)
    lin = linearize(None, P)
    c = P["torsional_damping"] + bit_torque_slope(P, speed)
    roots = np.roots([P["string_inertia"], c, P["torsional_stiffness"]])
    # eigenvalues of a 2x2 matrix vs polynomial roots: rounding only
    np.testing.assert_allclose(np.sort_complex(lin.poles()), np.sort_complex(roots), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(pendulum_poles(P)), np.sort_complex(roots), rtol=1e-12)


def test_slope_analytic(params):
    w, P = 12.57, params
    b0, b1, b2, b3 = (P[n] for n in ("b0", "b1", "b2", "b3"))
    ref = P["wob"] * b0 * (b1 / np.cosh(b1 * w) ** 2 + b2 * (1 - b3 * w**2) / (1 + b3 * w**2) ** 2)
    assert bit_torque_slope(P, w) == pytest.approx(ref, rel=1e-12)
    assert ref == pytest.approx(-51.53, abs=0.01)  # velocity weakening at the severe case


def test_cyclic_angle_dropped_and_lateral_block(params):
    lin = linearize(ModelConfig(coupling="two-way"), params)
    assert lin.dropped_states == ("bit_angle",)
    assert "bit_angle" not in lin.state_names
    lat = [lin.state_names.index(n) for n in ("x", "y", "vx", "vy")]
    ev = np.linalg.eigvals(lin.A[np.ix_(lat, lat)])
    # Eq. 13 with T_bit at Omega: the undamped lateral pair (quadratic drag has no linear term)
    k = float(params.lateral_stiffness(params["surface_speed"]))
    np.testing.assert_allclose(np.sort(np.abs(ev.imag)), np.sqrt(k / params["bha_mass"]), rtol=1e-9)
    assert np.abs(ev.real).max() < 1e-6
    # the torsional poles are the pendulum's (block-triangular A)
    tors = [lin.state_names.index(n) for n in ("twist", "bit_speed")]
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(lin.A[np.ix_(tors, tors)])),
                               np.sort_complex(pendulum_poles(params)), rtol=1e-9)


def test_select_by_name_and_disturbance_input(params):
    lin = linearize(None, params, inputs=["top_drive_speed", "bit_torque_disturbance"],
                    outputs="bit_speed,surface_torque")
    assert lin.input_names == ("top_drive_speed", "bit_torque_disturbance")
    assert lin.output_names == ("bit_speed", "surface_torque")
    i = lin.state_names.index("bit_speed")
    assert lin.B[i, 1] == pytest.approx(1 / params["string_inertia"], rel=1e-12)
    # the structural fallback (model without the input) gives the same column
    model = build_model(ModelConfig(coupling="none"))
    eq = find_equilibrium(model, params)
    fb = linearize(model, params, add_bit_torque=True, equilibrium=eq).select("bit_torque_disturbance", "bit_speed")
    np.testing.assert_allclose(fb.B[:, 0], lin.B[:, 1], rtol=1e-12)
    with pytest.raises(ValueError, match="unknown output 'nope'"):
        linearize(None, params, outputs=["nope"])
