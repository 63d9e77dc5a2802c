"""Standalone hydraulic torsional oscillator (seed 000) and its train of impact torques.

The tool (upper case, centre tube, fork switch J1, hydraulic hammer J2, valve body J3) turns
mud flow into a periodic train of four torque impulses on the valve body per cycle:

1. hammer + fork (J1 + J2), driven through the hammer stroke ``alpha``, hit the valve body (J3);
2. the fork (J1), driven through its stroke ``beta``, hits the hammer + valve body (J2 + J3);
3. and 4. mirror 1 and 2 in the opposite direction.

The paper's hydraulic chain is underdetermined; this module implements the consistent closure
of ``/work/shared/seeds/README.md`` (section "Seed 000"), see ``docs/oscillator.md``:

* flow split from the u2 law ``u2 = u1 / sqrt(1 + c_f L / (c_D D))`` read as the fraction
  ``1 - u2/u1`` of the inlet flow leaving through the orifices (7.5 % to the hammer through the
  centre tube, 12.2 % to the fork through the upper joint);
* constant-pressure strokes that swallow the delivered volume: ``t1 = alpha S_h / q_h`` with
  ``S_h = L3 (r3^2 - r2^2)``, ``t2 = beta S_f / q_f`` with ``S_f = L4 (r2^2 - r1^2)``;
  the differential drive pressures follow from the kinematics (Eq. 4-7, 15-16) and scale as q^2;
* momentum exchange with the reduced inertias of Eq. 18 and 24; plastic by default (Eq. 14),
  restitution coefficient ``e`` as a parameter: impulse ``H = (1 + e) J_red w_rel``;
* contact duration from Hertz (Eq. 10-12, with the reduced mass ``J_red / R_c^2`` rather than the
  inverse reduced mass of Eq. 9) or from the linear law (Eq. 19-22); the torque pulse is a
  half-sine whose integral equals the impulse.

Rotation convention: positive is the direction of the first hammer stroke of a cycle (the
paper's section 4.2: counter-clockwise positive, first stroke counter-clockwise);
``first_stroke_sign = -1`` flips the whole train. So, by default, H1, H2 > 0 and H3 = -H1,
H4 = -H2.

SI units throughout (flow in m^3/s); helpers with ``_lps`` in their name take litres per second.
The core formulas are written with plain arithmetic so that the same code evaluates floats and
CasADi SX expressions (numeric and symbolic versions agree by construction).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from scipy import integrate, special

__all__ = [
    "LPS",
    "HERTZ_DURATION_CONSTANT",
    "OscillatorGeometry",
    "seed000",
    "ImpactTrain",
    "OscillatorCycle",
    "DataSheetOscillator",
    "ValveBodyMotion",
    "flow_split_fraction",
    "impact_exchange",
    "hertz_contact",
    "linear_contact",
    "oscillator_cycle",
    "flow_lps",
    "half_sine_pulse",
    "valve_body_motion",
    "oscillator_summary",
    "impact_torque_expr",
    "impact_frequency_expr",
    "impact_torque_smooth",
    "SMOOTH_EDGE",
]

#: One litre per second in m^3/s.
LPS = 1.0e-3

#: 2 * int_0^1 dx / sqrt(1 - x^(5/2)) = (4/5) B(2/5, 1/2): Hertz contact duration in units of
#: (maximum compression / approach speed).
HERTZ_DURATION_CONSTANT = 0.8 * float(special.beta(0.4, 0.5))

#: Edge width of the smooth half-sine windows, as a fraction of the pulse width.
SMOOTH_EDGE = 0.02


def _f(unit: str, source: str, description: str, limit: str = "positive") -> dict:
    return {"unit": unit, "source": source, "description": description, "limit": limit}


def _param(default: Any, unit: str, source: str, description: str, limit: str = "positive"):
    return field(default=default, metadata=_f(unit, source, description, limit))


@dataclass(frozen=True)
class OscillatorGeometry:
    """Geometry, inertias and closure constants of the hydraulic torsional oscillator.

    Defaults are the paper's section 4.1 values (``seed000()``) plus the closure assumptions of
    the seeds README. Every field carries ``metadata`` with ``unit``, ``source``,
    ``description`` and the validation ``limit``. Radii are radii (the paper calls them
    diameters). Construction raises ``ValueError`` naming the field, the value and the limit for
    non-finite or out-of-range values.
    """

    # --- hydraulics (section 4.1) -------------------------------------------------------
    centre_tube_orifice_pitch: float = _param(
        0.018, "m", "paper 4.1 (L1)", "orifice pitch of the centre tube (hammer feed)")
    centre_tube_orifice_count: int = _param(
        48, "1", "paper 4.1 (a)", "number of centre-tube orifices (hammer feed)", "count")
    centre_tube_inner_diameter: float = _param(
        0.04, "m", "paper 4.1 (D1)", "inner diameter of the centre tube")
    upper_joint_orifice_pitch: float = _param(
        0.045, "m", "paper 4.1 (L2); used by the closure", "orifice pitch of the upper joint (fork feed)")
    upper_joint_orifice_count: int = _param(
        4, "1", "paper 4.1 (b); reporting only", "number of upper-joint orifices (fork feed)", "count")
    upper_joint_inner_diameter: float = _param(
        0.057, "m", "paper 4.1 (D2); used by the closure", "inner diameter of the upper joint")
    fluid_density: float = _param(
        1000.0, "kg/m^3", "paper 4.1 (rho, water on the bench)", "drilling-fluid density")
    pressure_correction: float = _param(
        0.5, "1", "paper 4.1 (k), Eq. 1", "correction coefficient of the distribution-tube law")
    split_friction_coefficient: float = _param(
        0.03, "1", "paper Eq. 1 u2 law (0.03)", "friction coefficient c_f of u2 = u1/sqrt(1 + c_f L/(c_D D))")
    split_diameter_coefficient: float = _param(
        0.08, "1", "paper Eq. 1 u2 law (0.08)", "coefficient c_D of u2 = u1/sqrt(1 + c_f L/(c_D D))")
    bore_loss_coefficient: float = _param(
        0.0, "1", "closure assumption (paper silent)",
        "extra loss K of the tool bore, dp += K rho u1^2 / 2 with u1 the centre-tube velocity",
        "nonnegative")
    # --- moving parts (section 4.1) -----------------------------------------------------
    fork_inertia: float = _param(0.687e-3, "kg m^2", "paper 4.1 (J1)", "moment of inertia of the fork switch")
    hammer_inertia: float = _param(4.652e-3, "kg m^2", "paper 4.1 (J2)", "moment of inertia of the hydraulic hammer")
    valve_inertia: float = _param(38.772e-3, "kg m^2", "paper 4.1 (J3)", "moment of inertia of the valve body")
    hammer_fork_mass: float = _param(
        4.018, "kg", "paper 4.1 (m1); reporting only",
        "mass of hammer + fork (Eq. 8-9 use it; the closure uses J_red / R_c^2 instead)")
    valve_mass: float = _param(
        15.764, "kg", "paper 4.1 (m2); reporting only", "mass of the valve body (see hammer_fork_mass)")
    fork_inner_radius: float = _param(0.0325, "m", "paper 4.1 (r1, printed as a diameter)", "inner radius of the fork vane")
    hammer_inner_radius: float = _param(0.0465, "m", "paper 4.1 (r2, printed as a diameter)",
                                        "inner radius of the hammer vane = outer radius of the fork vane")
    hammer_outer_radius: float = _param(0.0585, "m", "paper 4.1 (r3, printed as a diameter)", "outer radius of the hammer vane")
    hammer_length: float = _param(0.096, "m", "paper 4.1 (L3)", "axial length of the hammer head")
    fork_length: float = _param(0.086, "m", "paper 4.1 (L4)", "axial length of the fork head")
    hammer_stroke: float = _param(0.7152, "rad", "paper 4.1 (alpha)", "hammer rotation before it hits the valve body")
    fork_stroke: float = _param(0.3314, "rad", "paper 4.1 (beta)", "fork rotation relative to the hammer before it hits it")
    # --- impact closure -----------------------------------------------------------------
    restitution: float = _param(
        0.0, "1", "closure: Eq. 14 is plastic", "coefficient of restitution e in [0, 1] (0 = plastic)", "unit_interval")
    contact_law: str = _param(
        "hertz", "-", "closure: Eq. 10-12 (hertz) or Eq. 19-22 (linear)", "contact law for the pulse duration",
        "choice:hertz,linear")
    youngs_modulus: float = _param(
        210.0e9, "Pa", "assumption: steel (paper silent)", "Young's modulus E of hammer, fork and valve body")
    poisson_ratio: float = _param(
        0.3, "1", "assumption: steel (paper silent)", "Poisson ratio nu", "poisson")
    hertz_radius_hammer: float = _param(
        0.012, "m", "assumption: r3 - r2, the hammer vane depth (paper silent on R)",
        "curvature radius R of each body at the hammer/valve contact (Eq. 10)")
    hertz_radius_fork: float = _param(
        0.014, "m", "assumption: r2 - r1, the fork vane depth (paper silent on R)",
        "curvature radius R of each body at the fork/hammer contact (Eq. 10)")
    linear_contact_stiffness: float = _param(
        4.0e5, "N m/rad", "assumption: gives ~0.34 ms for impact 1, like Hertz (paper silent on N)",
        "torsional contact stiffness N of the linear law T = N delta (Eq. 19)")
    first_stroke_sign: int = _param(
        1, "1", "convention (paper 4.2: counter-clockwise positive, first stroke CCW)",
        "sign of the first hammer stroke in the toolbox convention (+1 or -1)", "sign")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check(f.name, getattr(self, f.name), f.metadata.get("limit", "positive"))
        if not (self.fork_inner_radius < self.hammer_inner_radius < self.hammer_outer_radius):
            raise ValueError(
                "radii must satisfy fork_inner_radius < hammer_inner_radius < hammer_outer_radius, got "
                f"{self.fork_inner_radius!r}, {self.hammer_inner_radius!r}, {self.hammer_outer_radius!r}")

    def cycle(self, flow: float) -> "OscillatorCycle":
        """One cycle at inlet flow ``flow`` [m^3/s]; see :func:`oscillator_cycle`."""
        return oscillator_cycle(self, flow)

    def cycle_lps(self, flow_lps: float) -> "OscillatorCycle":
        """One cycle at inlet flow ``flow_lps`` [L/s]."""
        return oscillator_cycle(self, flow_lps * LPS)

    def replace(self, **changes: Any) -> "OscillatorGeometry":
        """Copy with fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # Symbolic/numeric core shared with impact_torque_expr.
    def train_terms(self, flow: Any) -> dict:
        return _geometry_terms(self, flow)


def _check(name: str, value: Any, limit: str) -> None:
    if limit.startswith("choice:"):
        choices = limit.split(":", 1)[1].split(",")
        if value not in choices:
            raise ValueError(f"{name}={value!r} must be one of {choices}")
        return
    if limit == "count":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}={value!r} must be an integer >= 1")
        return
    if limit == "sign":
        if value not in (1, -1):
            raise ValueError(f"{name}={value!r} must be +1 or -1")
        return
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} must be a real number") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}={value!r} must be finite")
    if limit == "positive" and not v > 0.0:
        raise ValueError(f"{name}={value!r} must be > 0")
    if limit == "nonnegative" and not v >= 0.0:
        raise ValueError(f"{name}={value!r} must be >= 0")
    if limit == "unit_interval" and not 0.0 <= v <= 1.0:
        raise ValueError(f"{name}={value!r} must lie in [0, 1]")
    if limit == "poisson" and not 0.0 <= v < 0.5:
        raise ValueError(f"{name}={value!r} must lie in [0, 0.5)")


def seed000(**overrides: Any) -> OscillatorGeometry:
    """The paper's section 4.1 tool with the seeds-README closure (keyword overrides allowed)."""
    return OscillatorGeometry(**overrides)


def _check_flow(flow: Any) -> float:
    q = float(flow)
    if not math.isfinite(q) or q <= 0.0:
        raise ValueError(f"flow={flow!r} m^3/s must be finite and > 0")
    if q > 1.0:
        raise ValueError(f"flow={flow!r} m^3/s is implausibly large (> 1 m^3/s); was L/s meant? use flow_lps()")
    return q


def flow_lps(flow_in_lps: float) -> float:
    """Convert litres per second to m^3/s."""
    return flow_in_lps * LPS


# ----------------------------------------------------------------------------------------
# Physics pieces (pure functions)
# ----------------------------------------------------------------------------------------

def flow_split_fraction(length: float, diameter: float, c_f: float = 0.03, c_d: float = 0.08) -> float:
    """Fraction of the inlet flow leaving through a distributor's orifices.

    The paper's u2 law ``u2 = u1 / sqrt(1 + c_f L / (c_D D))`` gives the speed left in the bore
    after the orifices; with an unchanged bore area the orifices take ``1 - u2/u1``.

    Parameters
    ----------
    length : orifice pitch L [m].  diameter : bore diameter D [m].
    c_f, c_d : coefficients of the law [-].

    Returns
    -------
    float : fraction in (0, 1) [-].
    """
    return 1.0 - (1.0 + c_f * length / (c_d * diameter)) ** -0.5


def impact_exchange(inertia_a: float, inertia_b: float, speed_a: float, speed_b: float,
                    restitution: float = 0.0) -> tuple[float, float, float]:
    """Momentum exchange of two rotating bodies at an impact (Eq. 14, 17-18, 23-24).

    Body a strikes body b. With the reduced inertia ``J = Ja Jb / (Ja + Jb)`` and the approach
    speed ``w_r = w_a - w_b`` the impulse on b is ``H = (1 + e) J w_r``; angular momentum
    ``Ja w_a + Jb w_b`` is conserved and kinetic energy is conserved for ``e = 1``.

    Returns
    -------
    (speed_a_after [rad/s], speed_b_after [rad/s], impulse_on_b [N m s])
    """
    j_red = inertia_a * inertia_b / (inertia_a + inertia_b)
    h = (1.0 + restitution) * j_red * (speed_a - speed_b)
    return speed_a - h / inertia_a, speed_b + h / inertia_b, h


def hertz_contact(reduced_inertia: Any, approach_speed: Any, contact_radius: Any,
                  curvature_radius: Any, youngs_modulus: Any, poisson_ratio: Any) -> dict:
    """Closed-form elastic Hertz impact in angular form (Eq. 10-12, corrected).

    Eq. 10's force law ``F = lam delta^(3/2)`` with ``lam = 2E/(3(1-nu^2)) sqrt(R/2)`` (two equal
    steel bodies of curvature R) acts at the contact radius ``R_c``. Writing ``delta = R_c theta``
    gives the torque law ``T = lam_t theta^(3/2)``, ``lam_t = lam R_c^(5/2)``, and the contact
    equation ``J theta'' = -lam_t theta^(3/2)`` with ``J`` the *reduced inertia* (Eq. 9's M is
    the inverse of the reduced mass; Eq. 8-12 use linear masses, here ``J / R_c^2``). Then

    ``theta_max = (5 J w^2 / (4 lam_t))^(2/5)``,
    ``duration = c theta_max / w = c (5/4)^(2/5) (J^2 / (lam_t^2 w))^(1/5)`` with
    ``c = (4/5) B(2/5, 1/2) = 2.9433`` (approach + restitution), ``peak = lam_t theta_max^(3/2)``.

    Works for floats and CasADi SX.

    Returns
    -------
    dict with ``duration`` [s], ``peak_torque`` [N m], ``max_compression`` [rad],
    ``stiffness`` lam_t [N m rad^-3/2].
    """
    lam = 2.0 * youngs_modulus / (3.0 * (1.0 - poisson_ratio ** 2)) * (curvature_radius / 2.0) ** 0.5
    lam_t = lam * contact_radius ** 2.5
    theta_max = (5.0 * reduced_inertia * approach_speed ** 2 / (4.0 * lam_t)) ** 0.4
    return {
        "duration": HERTZ_DURATION_CONSTANT * theta_max / approach_speed,
        "peak_torque": lam_t * theta_max ** 1.5,
        "max_compression": theta_max,
        "stiffness": lam_t,
    }


def linear_contact(reduced_inertia: Any, approach_speed: Any, stiffness: Any) -> dict:
    """Elastic impact on the linear law ``T = N delta`` (Eq. 19-22).

    ``J delta'' = -N delta``: duration ``pi sqrt(J / N)`` (twice the compression time of Eq. 22),
    peak ``w sqrt(J N)``, the pulse is exactly a half-sine.
    """
    return {
        "duration": math.pi * (reduced_inertia / stiffness) ** 0.5,
        "peak_torque": approach_speed * (reduced_inertia * stiffness) ** 0.5,
        "max_compression": approach_speed * (reduced_inertia / stiffness) ** 0.5,
        "stiffness": stiffness,
    }


def _geometry_terms(g: OscillatorGeometry, q: Any) -> dict:
    """All cycle quantities at inlet flow ``q`` [m^3/s] as floats or SX (plain arithmetic only)."""
    j1, j2, j3 = g.fork_inertia, g.hammer_inertia, g.valve_inertia
    r1, r2, r3 = g.fork_inner_radius, g.hammer_inner_radius, g.hammer_outer_radius
    e = g.restitution
    frac_h = flow_split_fraction(g.centre_tube_orifice_pitch, g.centre_tube_inner_diameter,
                                 g.split_friction_coefficient, g.split_diameter_coefficient)
    frac_f = flow_split_fraction(g.upper_joint_orifice_pitch, g.upper_joint_inner_diameter,
                                 g.split_friction_coefficient, g.split_diameter_coefficient)
    q_h, q_f = frac_h * q, frac_f * q
    # Swept volume per radian of the driven vanes; Eq. 4's torque P L (r_o^2 - r_i^2) is that of
    # two vanes, each sweeping L (r_o^2 - r_i^2)/2 per radian.
    s_h = g.hammer_length * (r3 ** 2 - r2 ** 2)
    s_f = g.fork_length * (r2 ** 2 - r1 ** 2)
    t1 = g.hammer_stroke * s_h / q_h
    t2 = g.fork_stroke * s_f / q_f
    # Constant acceleration from relative rest (Eq. 5-7, 15-16).
    w_h = 2.0 * g.hammer_stroke / t1
    w_f = 2.0 * g.fork_stroke / t2
    p_h = 2.0 * g.hammer_stroke * (j1 + j2) / (s_h * t1 ** 2)
    p_f = 2.0 * g.fork_stroke * j1 / (s_f * t2 ** 2)
    jt = j1 + j2 + j3
    j_m = (j1 + j2) * j3 / jt   # Eq. 18
    j_n = j1 * (j2 + j3) / jt   # Eq. 24
    rc_h = 0.5 * (r2 + r3)
    rc_f = 0.5 * (r1 + r2)
    if g.contact_law == "hertz":
        c1 = hertz_contact(j_m, w_h, rc_h, g.hertz_radius_hammer, g.youngs_modulus, g.poisson_ratio)
        c2 = hertz_contact(j_n, w_f, rc_f, g.hertz_radius_fork, g.youngs_modulus, g.poisson_ratio)
    else:
        c1 = linear_contact(j_m, w_h, g.linear_contact_stiffness)
        c2 = linear_contact(j_n, w_f, g.linear_contact_stiffness)
    s = float(g.first_stroke_sign)
    h1 = (1.0 + e) * j_m * w_h
    h2 = (1.0 + e) * j_n * w_f
    # Elastic contact = approach + restitution; with restitution e the restitution phase shrinks
    # to e times the approach phase, so the pulse lasts (1+e)/2 of the elastic duration and its
    # half-sine peak pi H / (2 width) = pi J w / duration_elastic is independent of e.
    width1 = 0.5 * (1.0 + e) * c1["duration"]
    width2 = 0.5 * (1.0 + e) * c2["duration"]
    period = 2.0 * (t1 + t2)
    u1 = q / (math.pi * g.centre_tube_inner_diameter ** 2 / 4.0)
    u2 = u1 * (1.0 - frac_h)
    return {
        "flow": q, "hammer_fraction": frac_h, "fork_fraction": frac_f,
        "hammer_flow": q_h, "fork_flow": q_f, "bypass_flow": q - q_h,
        "hammer_orifice_flow": q_h / g.centre_tube_orifice_count,
        "hammer_cavity_flow": q_h / 2.0,
        "fork_orifice_flow": q_f / g.upper_joint_orifice_count,
        "hammer_stroke_time": t1, "fork_stroke_time": t2,
        "hammer_speed_at_impact": w_h, "fork_relative_speed_at_impact": w_f,
        "hammer_pressure": p_h, "fork_pressure": p_f,
        "hammer_reduced_inertia": j_m, "fork_reduced_inertia": j_n,
        "period": period,
        "impact_times": [t1, t1 + t2, 2.0 * t1 + t2, 2.0 * t1 + 2.0 * t2],
        "impulses": [s * h1, s * h2, -s * h1, -s * h2],
        "widths": [width1, width2, width1, width2],
        "elastic_durations": [c1["duration"], c2["duration"]] * 2,
        "law_peaks": [c1["peak_torque"], c2["peak_torque"]] * 2,
        "relative_speeds": [s * w_h, s * w_f, -s * w_h, -s * w_f],
        "reduced_inertias": [j_m, j_n, j_m, j_n],
        "struck_inertias": [j3, j2 + j3, j3, j2 + j3],
        "striker_inertias": [j1 + j2, j1, j1 + j2, j1],
        # Time-averaged differential pressure of the active drive + optional bore loss.
        "pressure_drop": (p_h * t1 + p_f * t2) / (t1 + t2)
        + g.bore_loss_coefficient * g.fluid_density * u1 ** 2 / 2.0,
        # Eq. 1: pressure recovery along the distribution tube (information only).
        "distribution_recovery": g.pressure_correction * g.fluid_density * (u1 ** 2 - u2 ** 2),
    }


# ----------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------

def half_sine_pulse(t: np.ndarray, onset: float, width: float, impulse: float) -> np.ndarray:
    """Half-sine torque pulse [N m] of integral ``impulse`` [N m s] on [onset, onset + width]."""
    t = np.asarray(t, dtype=float)
    s = (t - onset) / width
    inside = (s >= 0.0) & (s <= 1.0)
    return np.where(inside, 0.5 * math.pi * impulse / width * np.sin(math.pi * np.clip(s, 0, 1)), 0.0)


@dataclass(frozen=True)
class ImpactTrain:
    """Periodic train of impact torques on the valve body, common to all tool models.

    Arrays have shape (n_impacts,), in impact order within a cycle that starts at the onset of
    the first hammer stroke.

    Attributes
    ----------
    flow : inlet flow [m^3/s].  period : cycle period [s].  frequency : 1/period [Hz].
    impact_rate : impacts per second [1/s].
    impact_times : contact onsets within a cycle [s], in (0, period].
    impulses : signed impulses on the valve body [N m s].
    contact_durations : pulse widths [s].
    pulse_peaks : signed half-sine peak torques ``pi H / (2 width)`` [N m].
    peak_torque : max |pulse peak| [N m].
    mean_abs_torque : cycle mean of |torque| = sum |H| / period [N m].
    contact_duration : max pulse width [s].
    pressure_drop : tool pressure drop [Pa].
    """

    flow: float
    period: float
    frequency: float
    impact_rate: float
    impact_times: np.ndarray
    impulses: np.ndarray
    contact_durations: np.ndarray
    pulse_peaks: np.ndarray
    peak_torque: float
    mean_abs_torque: float
    contact_duration: float
    pressure_drop: float

    def torque(self, t: np.ndarray) -> np.ndarray:
        """Torque on the valve body [N m] at times ``t`` [s] (periodic, t = 0 at a cycle start)."""
        t = np.asarray(t, dtype=float)
        tau = np.mod(t, self.period)
        out = np.zeros_like(tau)
        for onset, width, h in zip(self.impact_times, self.contact_durations, self.impulses):
            # an impact at the end of the cycle wraps to the start of the next one
            out += half_sine_pulse(tau, onset, width, h) + half_sine_pulse(tau + self.period, onset, width, h)
        return out

    def impulse_instants(self, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """All contact onsets [s] in (0, duration] with their signed impulses [N m s]."""
        n = int(math.ceil(duration / self.period)) + 1
        times = (np.arange(n)[:, None] * self.period + self.impact_times[None, :]).ravel()
        imps = np.tile(self.impulses, n)
        keep = times <= duration * (1 + 1e-12)
        return times[keep], imps[keep]


@dataclass(frozen=True)
class OscillatorCycle(ImpactTrain):
    """Cycle of the geometric (hydraulic) oscillator: :class:`ImpactTrain` plus the hydraulics.

    Attributes (beyond ImpactTrain)
    -------------------------------
    hammer_fraction, fork_fraction : flow split [-].
    hammer_flow, fork_flow, bypass_flow, hammer_orifice_flow, hammer_cavity_flow,
    fork_orifice_flow : flows [m^3/s] (q4, fork feed, q2, q3, q5 = q6, per upper-joint orifice).
    hammer_pressure, fork_pressure : differential drive pressures P4, P5 [Pa].
    distribution_recovery : Eq. 1's P2 - P1 [Pa] (information only).
    hammer_stroke_time, fork_stroke_time : t1, t2 [s].
    hammer_speed_at_impact : omega_11 [rad/s].  fork_relative_speed_at_impact : omega_r2 [rad/s].
    hammer_reduced_inertia, fork_reduced_inertia : J_M, J_N [kg m^2].
    relative_speeds, reduced_inertias, striker_inertias, struck_inertias : per impact, (4,).
    elastic_contact_durations : full elastic contact times of the law [s], (4,).
    law_peak_torques : peak torque of the elastic contact law [N m], (4,).
    contact_mean_torques : |H| / width, the paper's average torque T_A of Eq. 22 [N m], (4,).
    contact_law : "hertz" or "linear".  restitution : e [-].
    """

    hammer_fraction: float
    fork_fraction: float
    hammer_flow: float
    fork_flow: float
    bypass_flow: float
    hammer_orifice_flow: float
    hammer_cavity_flow: float
    fork_orifice_flow: float
    hammer_pressure: float
    fork_pressure: float
    distribution_recovery: float
    hammer_stroke_time: float
    fork_stroke_time: float
    hammer_speed_at_impact: float
    fork_relative_speed_at_impact: float
    hammer_reduced_inertia: float
    fork_reduced_inertia: float
    relative_speeds: np.ndarray
    reduced_inertias: np.ndarray
    striker_inertias: np.ndarray
    struck_inertias: np.ndarray
    elastic_contact_durations: np.ndarray
    law_peak_torques: np.ndarray
    contact_mean_torques: np.ndarray
    contact_law: str
    restitution: float


def _train_fields(flow: float, period: float, times, impulses, widths, pressure_drop: float) -> dict:
    times = np.asarray(times, dtype=float)
    impulses = np.asarray(impulses, dtype=float)
    widths = np.asarray(widths, dtype=float)
    peaks = 0.5 * math.pi * impulses / widths
    return dict(
        flow=float(flow), period=float(period), frequency=1.0 / float(period),
        impact_rate=len(impulses) / float(period), impact_times=times, impulses=impulses,
        contact_durations=widths, pulse_peaks=peaks, peak_torque=float(np.max(np.abs(peaks))),
        mean_abs_torque=float(np.sum(np.abs(impulses)) / period),
        contact_duration=float(np.max(widths)), pressure_drop=float(pressure_drop))


def oscillator_cycle(geometry: OscillatorGeometry, flow: float) -> OscillatorCycle:
    """Compute one cycle of the oscillator at inlet flow ``flow`` [m^3/s].

    Raises
    ------
    ValueError : non-finite or non-positive flow (or > 1 m^3/s, a likely unit slip).
    """
    q = _check_flow(flow)
    d = _geometry_terms(geometry, q)
    base = _train_fields(q, d["period"], d["impact_times"], d["impulses"], d["widths"], d["pressure_drop"])
    arr = lambda k: np.asarray(d[k], dtype=float)  # noqa: E731
    extra = {k: float(d[k]) for k in (
        "hammer_fraction", "fork_fraction", "hammer_flow", "fork_flow", "bypass_flow",
        "hammer_orifice_flow", "hammer_cavity_flow", "fork_orifice_flow", "hammer_pressure",
        "fork_pressure", "distribution_recovery", "hammer_stroke_time", "fork_stroke_time",
        "hammer_speed_at_impact", "fork_relative_speed_at_impact", "hammer_reduced_inertia",
        "fork_reduced_inertia")}
    return OscillatorCycle(
        **base, **extra,
        relative_speeds=arr("relative_speeds"), reduced_inertias=arr("reduced_inertias"),
        striker_inertias=arr("striker_inertias"), struck_inertias=arr("struck_inertias"),
        elastic_contact_durations=arr("elastic_durations"), law_peak_torques=arr("law_peaks"),
        contact_mean_torques=np.abs(arr("impulses")) / arr("widths"),
        contact_law=geometry.contact_law, restitution=float(geometry.restitution))


# ----------------------------------------------------------------------------------------
# Data-sheet tool
# ----------------------------------------------------------------------------------------

def _table(name: str, values: Any, n: int, monotone: bool = True, positive: bool = True) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.ndim != 1 or a.size != n:
        raise ValueError(f"{name} must be a 1-D table of {n} values matching flow_lps, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}={a.tolist()} contains non-finite values")
    if positive and not np.all(a > 0):
        raise ValueError(f"{name}={a.tolist()} must be > 0 everywhere")
    if monotone and np.any(np.diff(a) < 0):
        raise ValueError(f"{name}={a.tolist()} must be non-decreasing with flow (monotone table)")
    return a


@dataclass(frozen=True)
class DataSheetOscillator:
    """Oscillator defined by data-sheet tables instead of geometry.

    Tables are interpolated piecewise-linearly in flow (monotone-preserving, and identical to
    CasADi's ``pw_lin`` so that numeric and symbolic versions agree). Flows outside the table
    raise ``ValueError`` (the symbolic version clamps to the table instead).

    Parameters
    ----------
    flow_lps : strictly increasing flows [L/s], shape (n,), n >= 2.
    frequency_hz : cycle frequency 1/period [Hz], shape (n,), > 0, non-decreasing.
    impulse_Nms : impulse magnitude per impact [N m s], shape (n,), > 0, non-decreasing.
    pressure_drop_Pa : tool pressure drop [Pa], shape (n,), > 0, non-decreasing.
    contact_duration_s : pulse width [s], scalar > 0 (shorter than the gap between impacts).
    impact_phases : contact onsets as fractions of the cycle, strictly increasing in (0, 1].
    impulse_signs : sign of each impact (+1/-1), same length as impact_phases.
    """

    flow_lps: tuple
    frequency_hz: tuple
    impulse_Nms: tuple
    pressure_drop_Pa: tuple
    contact_duration_s: float = 3.0e-4
    impact_phases: tuple = (0.5, 1.0)
    impulse_signs: tuple = (1, -1)

    def __post_init__(self) -> None:
        q = np.asarray(self.flow_lps, dtype=float)
        if q.ndim != 1 or q.size < 2 or not np.all(np.isfinite(q)) or np.any(q <= 0):
            raise ValueError(f"flow_lps={self.flow_lps!r} must be >= 2 finite positive values")
        if np.any(np.diff(q) <= 0):
            raise ValueError(f"flow_lps={q.tolist()} must be strictly increasing")
        n = q.size
        for name in ("frequency_hz", "impulse_Nms", "pressure_drop_Pa"):
            object.__setattr__(self, name, tuple(_table(name, getattr(self, name), n)))
        object.__setattr__(self, "flow_lps", tuple(q))
        _check("contact_duration_s", self.contact_duration_s, "positive")
        ph = np.asarray(self.impact_phases, dtype=float)
        if ph.ndim != 1 or ph.size < 1 or np.any(ph <= 0) or np.any(ph > 1) or np.any(np.diff(ph) <= 0):
            raise ValueError(f"impact_phases={self.impact_phases!r} must be strictly increasing in (0, 1]")
        sg = tuple(int(s) for s in self.impulse_signs)
        if len(sg) != ph.size or any(s not in (1, -1) for s in sg):
            raise ValueError(f"impulse_signs={self.impulse_signs!r} must be +1/-1, one per impact phase")
        gaps = np.diff(np.concatenate([ph, [ph[0] + 1.0]]))
        if self.contact_duration_s * max(self.frequency_hz) >= gaps.min():
            raise ValueError(f"contact_duration_s={self.contact_duration_s!r} does not fit between impacts "
                             f"at the highest tabulated frequency {max(self.frequency_hz)} Hz")
        object.__setattr__(self, "impact_phases", tuple(ph))
        object.__setattr__(self, "impulse_signs", sg)

    @classmethod
    def from_tool(cls, tool: Any, flows_lps: Sequence[float]) -> "DataSheetOscillator":
        """Tabulate another tool (e.g. an OscillatorGeometry) with one impulse per half-cycle.

        The geometric tool's four impacts are lumped as H1 + H2 at the phase of the second impact
        of each half-cycle; use it for tests and as a template, not as an exact equivalent.
        """
        cycles = [tool.cycle(f * LPS) for f in flows_lps]
        c0 = cycles[0]
        half = len(c0.impulses) // 2
        return cls(
            flow_lps=tuple(flows_lps), frequency_hz=tuple(c.frequency for c in cycles),
            impulse_Nms=tuple(float(np.sum(np.abs(c.impulses[:half]))) for c in cycles),
            pressure_drop_Pa=tuple(c.pressure_drop for c in cycles),
            contact_duration_s=float(max(c.contact_duration for c in cycles)),
            impact_phases=(float(c0.impact_times[half - 1] / c0.period), 1.0),
            impulse_signs=(1, -1))

    def _interp(self, name: str, q_lps: Any) -> Any:
        x = np.asarray(self.flow_lps)
        y = np.asarray(getattr(self, name))
        if isinstance(q_lps, (float, int, np.floating, np.integer)):
            return float(np.interp(q_lps, x, y))
        import casadi as ca
        qc = ca.fmin(ca.fmax(q_lps, x[0]), x[-1])
        return ca.pw_lin(qc, ca.DM(x), ca.DM(y))

    def train_terms(self, flow: Any) -> dict:
        q_lps = flow / LPS
        period = 1.0 / self._interp("frequency_hz", q_lps)
        h = self._interp("impulse_Nms", q_lps)
        return {
            "period": period,
            "impact_times": [p * period for p in self.impact_phases],
            "impulses": [s * h for s in self.impulse_signs],
            "widths": [self.contact_duration_s for _ in self.impact_phases],
            "pressure_drop": self._interp("pressure_drop_Pa", q_lps),
        }

    def cycle(self, flow: float) -> ImpactTrain:
        """Impact train at inlet flow ``flow`` [m^3/s]; ValueError outside the table."""
        q = _check_flow(flow)
        q_lps = q / LPS
        lo, hi = self.flow_lps[0], self.flow_lps[-1]
        tol = 1e-12 * hi
        if q_lps < lo - tol or q_lps > hi + tol:
            raise ValueError(f"flow {q_lps:g} L/s is outside the data-sheet range [{lo:g}, {hi:g}] L/s")
        d = self.train_terms(float(min(max(q, lo * LPS), hi * LPS)))
        return ImpactTrain(**_train_fields(q, d["period"], d["impact_times"], d["impulses"],
                                           d["widths"], d["pressure_drop"]))

    def cycle_lps(self, flow_lps: float) -> ImpactTrain:
        return self.cycle(flow_lps * LPS)


# ----------------------------------------------------------------------------------------
# Valve-body kinematics (Figs. 10-11)
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ValveBodyMotion:
    """Valve-body motion over time. time [s], angular_velocity [rad/s], angle [rad]; shape (n,)."""

    time: np.ndarray
    angular_velocity: np.ndarray
    angle: np.ndarray


def valve_body_motion(cycle: OscillatorCycle, t: np.ndarray) -> ValveBodyMotion:
    """Angular velocity and angle of a free valve body (bench, no load) driven by the cycle.

    Bookkeeping of the plastic closure: the valve body starts at rest; impact k changes the speed
    of the group it belongs to (J3 for the hammer impacts, J2 + J3 for the fork impacts, Eq. 14
    and 23) by ``H_k / J_struck``, spread over the half-sine pulse; between impacts it coasts.
    The fluid drives act relative to the valve body and react on the housing. Over a cycle the
    speed returns to zero. ``t`` [s] is an increasing grid starting at 0.
    """
    t = np.asarray(t, dtype=float)
    times, imps = cycle.impulse_instants(float(t[-1]))
    n_imp = len(cycle.impulses)
    struck = np.tile(cycle.struck_inertias, len(times) // n_imp + 1)[: len(times)]
    widths = np.tile(cycle.contact_durations, len(times) // n_imp + 1)[: len(times)]
    w = np.zeros_like(t)
    for tk, hk, jk, wk in zip(times, imps, struck, widths):
        s = np.clip((t - tk) / wk, 0.0, 1.0)
        w += hk / jk * 0.5 * (1.0 - np.cos(math.pi * s))
    angle = integrate.cumulative_trapezoid(w, t, initial=0.0)
    return ValveBodyMotion(time=t, angular_velocity=w, angle=angle)


# ----------------------------------------------------------------------------------------
# Summary and CasADi expressions
# ----------------------------------------------------------------------------------------

def oscillator_summary(tool: Any, flow_lps: float) -> dict:
    """JSON-ready summary of a tool at ``flow_lps`` [L/s] (plain floats, SI units)."""
    c = tool.cycle(flow_lps * LPS)
    return {
        "period_s": float(c.period),
        "frequency_hz": float(c.frequency),
        "impulses_Nms": [float(h) for h in c.impulses],
        "peak_torque_Nm": float(c.peak_torque),
        "mean_abs_torque_Nm": float(c.mean_abs_torque),
        "contact_duration_s": float(c.contact_duration),
        "pressure_drop_Pa": float(c.pressure_drop),
    }


def _smooth_step(x: Any, edge: float, tanh) -> Any:
    return 0.5 * (1.0 + tanh(x / edge))


_WINDOW_INTEGRAL: dict[float, float] = {}


def _window_integral(edge: float) -> float:
    """Integral over u of sin(pi u) S(u) S(1 - u), cached (exact half-sine: 2/pi)."""
    if edge not in _WINDOW_INTEGRAL:
        g = lambda u: math.sin(math.pi * u) * _smooth_step(u, edge, math.tanh) * _smooth_step(1 - u, edge, math.tanh)  # noqa: E731
        a = 30.0 * edge
        val = integrate.quad(g, -a, 1 + a, points=[0.0, 1.0], limit=400, epsabs=1e-14, epsrel=1e-13)[0]
        _WINDOW_INTEGRAL[edge] = val
    return _WINDOW_INTEGRAL[edge]


def _torque_of_phase(tool: Any, phase: Any, flow: Any, lib, edge: float) -> Any:
    d = tool.train_terms(flow)
    period = d["period"]
    norm = (2.0 / math.pi) / _window_integral(edge)
    total = 0.0
    for onset, width, h in zip(d["impact_times"], d["widths"], d["impulses"]):
        c = onset / period          # onset phase
        wph = width / period        # width in cycles
        x = phase - c
        s = x - lib.floor(x + 0.5)  # wrapped to [-0.5, 0.5): the jump sits where the pulse is ~0
        u = s / wph
        amp = 0.5 * math.pi * h / width * norm
        total = total + amp * lib.sin(math.pi * u) * _smooth_step(u, edge, lib.tanh) * _smooth_step(1.0 - u, edge, lib.tanh)
    return total


#: ``tanh(x)`` is exactly -1 in double precision for x <= -19.1: a window ``S(u) S(1 - u)`` is
#: exactly 0 (and so are its derivatives) for ``u <= -19.1 edge`` or ``u >= 1 + 19.1 edge``.
_TANH_SATURATION = 19.1


def _pulses_never_overlap(tool: Any, edge: float, flows=None) -> bool:
    """True when, at every flow of the grid (m^3/s; default 0.1-250 L/s, beyond any rig's pumps),
    each pulse's window is exactly zero wherever another pulse's centre is nearer.

    Then only the nearest pulse contributes to the torque, to the last bit; the check keeps a
    factor 2 of margin on the distance between pulse centres (seed000: at least 5.7 pulse widths
    either side of each pulse, at 200 L/s, against 0.88 needed).
    """
    reach = 0.5 + _TANH_SATURATION * edge          # half the support of a window [pulse widths]
    for q in (np.geomspace(1e-4, 0.25, 400) if flows is None else flows):
        try:
            d = tool.train_terms(float(q))
        except ValueError:      # a flow the tool's data do not cover: unknown, so keep every pulse
            return False
        period = float(d["period"])
        starts = np.asarray(d["impact_times"], float) / period
        widths = np.asarray(d["widths"], float) / period
        if not (np.all(np.isfinite(starts)) and np.all(np.isfinite(widths)) and np.all(widths > 0)):
            return False
        centres = starts + 0.5 * widths
        for i in range(len(centres)):
            for j in range(i + 1, len(centres)):
                gap = abs(centres[i] - centres[j]) % 1.0
                gap = min(gap, 1.0 - gap)
                # A point nearer to j than to i lies at least gap / 2 from i's centre.
                if gap / 2 < 2.0 * reach * max(widths[i], widths[j]):
                    return False
    return True


def _nearest_pulse_torque(tool: Any, phase: Any, flow: Any, edge: float) -> Any:
    """:func:`_torque_of_phase` with only the pulse whose centre is nearest the phase evaluated.

    Valid where :func:`_pulses_never_overlap` holds: the other pulses' terms are exactly zero
    there, so the torque and its derivatives are the same to the last bit, at a quarter of the
    sines and tanh's (the right-hand side's costliest operations on the pulse-resolved plant).
    """
    import casadi as ca
    d = tool.train_terms(flow)
    period = d["period"]
    norm = (2.0 / math.pi) / _window_integral(edge)
    pulses = []
    for onset, width, h in zip(d["impact_times"], d["widths"], d["impulses"]):
        c, wph = onset / period, width / period
        x = phase - (c + 0.5 * wph)
        distance = ca.fabs(x - ca.floor(x + 0.5))           # cycles to this pulse's centre
        pulses.append((distance, c, wph, 0.5 * math.pi * h / width * norm))
    best = pulses[0]
    for candidate in pulses[1:]:
        nearer = candidate[0] < best[0]
        best = tuple(ca.if_else(nearer, a, b) for a, b in zip(candidate, best))
    _, c, wph, amp = best
    x = phase - c
    s = x - ca.floor(x + 0.5)       # as in _torque_of_phase: the same operations on the same values
    u = s / wph
    return amp * ca.sin(math.pi * u) * _smooth_step(u, edge, ca.tanh) * _smooth_step(1.0 - u, edge, ca.tanh)


def impact_torque_expr(tool: Any, phase_sx: Any, flow_sx: Any, edge: float = SMOOTH_EDGE) -> Any:
    """Smooth CasADi expression of the oscillator torque on the valve body [N m].

    Parameters
    ----------
    tool : OscillatorGeometry or DataSheetOscillator.
    phase_sx : casadi SX/MX, phase in cycles (any real; the train repeats every unit), increasing
        at ``impact_frequency_expr(tool, flow)`` [1/s].
    flow_sx : casadi SX/MX or float, inlet flow [m^3/s].
    edge : edge width of the smooth windows as a fraction of each pulse width.

    Each impact is a half-sine ``sin(pi u)`` of width ``w_k`` starting at its onset phase,
    multiplied by tanh steps at both ends (no if_else) and normalised so that its time integral
    is exactly the signed impulse ``H_k``; the phase is wrapped with ``floor`` half a cycle away
    from each pulse, where the pulse and all its derivatives vanish to machine precision.

    Where no two pulses' windows can meet at any flow (:func:`_pulses_never_overlap`, checked
    once per tool and edge), only the pulse nearest the phase is evaluated: the others are exactly
    zero there, so the value and its derivatives are unchanged to the last bit, and the
    expression costs a quarter of the sines and tanh's.
    """
    import casadi as ca
    key = (id(tool), edge)
    if _NEAREST_OK.get(key, (None,))[0] is not tool:
        _NEAREST_OK[key] = (tool, _pulses_never_overlap(tool, edge))
    if _NEAREST_OK[key][1]:
        return _nearest_pulse_torque(tool, phase_sx, flow_sx, edge)
    return _torque_of_phase(tool, phase_sx, flow_sx, ca, edge)


_NEAREST_OK: dict = {}    # (id(tool), edge) -> (tool, checked): the check costs ~0.1 s per tool


def impact_torque_smooth(tool: Any, phase: np.ndarray, flow: float, edge: float = SMOOTH_EDGE) -> np.ndarray:
    """NumPy twin of :func:`impact_torque_expr` (same smooth pulses) [N m]; phase in cycles."""
    return np.asarray(_torque_of_phase(tool, np.asarray(phase, dtype=float), float(flow), np, edge))


def impact_frequency_expr(tool: Any, flow_sx: Any) -> Any:
    """Cycle frequency 1/period [Hz] as a CasADi expression of the flow [m^3/s]."""
    return 1.0 / tool.train_terms(flow_sx)["period"]
