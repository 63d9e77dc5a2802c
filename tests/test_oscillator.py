"""Tests of toolbox.oscillator: the seed-000 closure, contact laws, data-sheet tool, CasADi torque."""

import json
import math

import casadi as ca
import numpy as np
import pytest
from scipy import integrate

from toolbox.oscillator import (
    HERTZ_DURATION_CONSTANT, LPS, DataSheetOscillator, OscillatorCycle, OscillatorGeometry,
    flow_lps, flow_split_fraction, hertz_contact, impact_exchange, impact_frequency_expr,
    impact_torque_expr, impact_torque_smooth, linear_contact, oscillator_summary, seed000,
    valve_body_motion)

FLOWS = (20.0, 25.0, 30.0)


@pytest.fixture(scope="module")
def tool():
    return seed000()


# --- the seeds README's numbers --------------------------------------------------------------
# The README prints periods to 1 ms, impulses to 1e-3 N m s and pressures to 1 kPa, so the
# tolerances are half a unit of the last printed digit (what rounding allows) plus 0.1 unit:
# H1 at 25 L/s is 0.1454963, 4e-6 below the rounding boundary of the printed 0.146.
README = {
    20.0: dict(period=0.141, h1=0.116, h2=0.035, p_h=19e3),
    25.0: dict(period=0.113, h1=0.146, h2=0.043),
    30.0: dict(period=0.094, h1=0.175, h2=0.052, p_h=43e3),
}


@pytest.mark.parametrize("q", FLOWS)
def test_readme_numbers(tool, q):
    c = tool.cycle_lps(q)
    ref = README[q]
    assert c.period == pytest.approx(ref["period"], abs=0.6e-3)
    assert c.impulses[0] == pytest.approx(ref["h1"], abs=0.6e-3)
    assert c.impulses[1] == pytest.approx(ref["h2"], abs=0.6e-3)
    if "p_h" in ref:
        assert c.hammer_pressure == pytest.approx(ref["p_h"], abs=0.6e3)
    # "Hertz contact 0.2-0.4 ms" is the full elastic Hertz time of the hammer impact; the
    # plastic pulse lasts the approach phase only (half of it).
    assert 0.2e-3 <= c.elastic_contact_durations[0] <= 0.4e-3
    np.testing.assert_allclose(c.contact_durations, 0.5 * c.elastic_contact_durations, rtol=1e-14)
    # "peak torques ~1.0-1.7 kN m"
    assert 1.0e3 <= c.peak_torque <= 1.7e3


def test_flow_split_fractions(tool):
    c = tool.cycle_lps(20.0)
    assert c.hammer_fraction == pytest.approx(0.0750, abs=5e-5)
    assert c.fork_fraction == pytest.approx(0.1216, abs=5e-5)
    assert c.hammer_flow + c.bypass_flow == pytest.approx(c.flow, rel=1e-14)
    assert c.hammer_orifice_flow * 48 == pytest.approx(c.hammer_flow, rel=1e-14)
    assert c.hammer_cavity_flow == pytest.approx(c.hammer_flow / 2, rel=1e-14)


def test_signed_impulses_and_times(tool):
    c = tool.cycle_lps(25.0)
    t1, t2 = c.hammer_stroke_time, c.fork_stroke_time
    np.testing.assert_allclose(c.impact_times, [t1, t1 + t2, 2 * t1 + t2, 2 * t1 + 2 * t2], rtol=1e-14)
    assert c.impulses[0] > 0 and c.impulses[1] > 0
    np.testing.assert_allclose(c.impulses[2:], -c.impulses[:2], rtol=1e-14)
    assert np.sum(c.impulses) == pytest.approx(0.0, abs=1e-15)
    flipped = tool.replace(first_stroke_sign=-1).cycle_lps(25.0)
    np.testing.assert_allclose(flipped.impulses, -c.impulses, rtol=1e-14)


def _exponent(f, q_lps):
    y = np.array([f(q) for q in q_lps])
    return np.polyfit(np.log(q_lps), np.log(y), 1)[0]


def test_scaling_exponents(tool):
    q = np.geomspace(10.0, 40.0, 9)
    assert _exponent(lambda x: tool.cycle_lps(x).period, q) == pytest.approx(-1.0, abs=1e-9)
    assert _exponent(lambda x: tool.cycle_lps(x).impulses[0], q) == pytest.approx(1.0, abs=1e-9)
    assert _exponent(lambda x: tool.cycle_lps(x).impulses[1], q) == pytest.approx(1.0, abs=1e-9)
    assert _exponent(lambda x: tool.cycle_lps(x).hammer_pressure, q) == pytest.approx(2.0, abs=1e-9)
    assert _exponent(lambda x: tool.cycle_lps(x).pressure_drop, q) == pytest.approx(2.0, abs=1e-9)
    assert _exponent(lambda x: tool.cycle_lps(x).mean_abs_torque, q) == pytest.approx(2.0, abs=1e-9)
    # Hertz: duration ~ w^(-1/5), so peak ~ q^(6/5); linear law: duration constant, peak ~ q.
    assert _exponent(lambda x: tool.cycle_lps(x).peak_torque, q) == pytest.approx(1.2, abs=1e-9)
    lin = tool.replace(contact_law="linear")
    assert _exponent(lambda x: lin.cycle_lps(x).peak_torque, q) == pytest.approx(1.0, abs=1e-9)
    assert _exponent(lambda x: lin.cycle_lps(x).contact_duration, q) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("e", [0.0, 0.3, 1.0])
def test_momentum_conserved_through_each_impact(tool, e):
    c = tool.replace(restitution=e).cycle_lps(30.0)
    for ja, jb, wr, h in zip(c.striker_inertias, c.struck_inertias, c.relative_speeds, c.impulses):
        wb0 = 0.37  # the struck group's own speed does not matter (Galilean invariance)
        wa1, wb1, hh = impact_exchange(ja, jb, wb0 + wr, wb0, e)
        assert ja * (wb0 + wr) + jb * wb0 == pytest.approx(ja * wa1 + jb * wb1, rel=1e-13)
        assert hh == pytest.approx(h, rel=1e-12)
        assert jb * (wb1 - wb0) == pytest.approx(h, rel=1e-12)
        # Newton's restitution law
        assert (wb1 - wa1) == pytest.approx(e * wr, abs=1e-12 * abs(wr))
        if e == 0.0:
            assert wa1 == pytest.approx(wb1, rel=1e-13)


def test_elastic_impact_conserves_energy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        ja, jb = rng.uniform(1e-3, 1.0, 2)
        wa, wb = rng.uniform(-50, 50, 2)
        wa1, wb1, _ = impact_exchange(ja, jb, wa, wb, 1.0)
        assert 0.5 * (ja * wa ** 2 + jb * wb ** 2) == pytest.approx(0.5 * (ja * wa1 ** 2 + jb * wb1 ** 2), rel=1e-12)
        pa1, pb1, _ = impact_exchange(ja, jb, wa, wb, 0.0)
        assert 0.5 * (ja * pa1 ** 2 + jb * pb1 ** 2) < 0.5 * (ja * wa ** 2 + jb * wb ** 2) + 1e-12


def test_restitution_scales_impulse_not_peak(tool):
    c0 = tool.cycle_lps(25.0)
    c1 = tool.replace(restitution=1.0).cycle_lps(25.0)
    np.testing.assert_allclose(c1.impulses, 2.0 * c0.impulses, rtol=1e-14)
    np.testing.assert_allclose(c1.contact_durations, c1.elastic_contact_durations, rtol=1e-14)
    np.testing.assert_allclose(c1.pulse_peaks, c0.pulse_peaks, rtol=1e-13)


def test_hertz_matches_numerical_contact_ode():
    """Hertz closed form in angular parametrisation (J reduced inertia, lam_t = lam R_c^(5/2)):

    duration = (4/5) B(2/5, 1/2) theta_max / w = 3.2180 (J^2 / (lam_t^2 w))^(1/5),
    theta_max = (5 J w^2 / (4 lam_t))^(2/5),  peak torque = lam_t theta_max^(3/2).
    Checked against a direct integration of J theta'' = -lam_t theta^(3/2).
    """
    assert HERTZ_DURATION_CONSTANT == pytest.approx(2.9432, abs=1e-4)
    j, w, rc = 4.6928e-3, 24.8, 0.0525
    res = hertz_contact(j, w, rc, 0.012, 210e9, 0.3)
    lam_t = res["stiffness"]
    assert res["duration"] == pytest.approx(
        HERTZ_DURATION_CONSTANT * (5 / 4) ** 0.4 * (j ** 2 / (lam_t ** 2 * w)) ** 0.2, rel=1e-13)
    assert HERTZ_DURATION_CONSTANT * (5 / 4) ** 0.4 == pytest.approx(3.2180, abs=1e-4)

    def rhs(_, y):
        return [y[1], -lam_t * max(y[0], 0.0) ** 1.5 / j]

    def leave(_, y):
        return y[0]
    leave.terminal, leave.direction = True, -1
    sol = integrate.solve_ivp(rhs, [0, 10 * res["duration"]], [0.0, w], events=leave, rtol=1e-12,
                              atol=1e-16, dense_output=True, max_step=res["duration"] / 200)
    t_end = sol.t_events[0][0]
    assert t_end == pytest.approx(res["duration"], rel=1e-6)
    tt = np.linspace(0, t_end, 20001)
    theta = sol.sol(tt)[0]
    assert lam_t * theta.max() ** 1.5 == pytest.approx(res["peak_torque"], rel=1e-6)
    # Eq. 10 in linear form: F = 2E/(3(1-nu^2)) sqrt(R/2) delta^(3/2)
    lam = 2 * 210e9 / (3 * (1 - 0.09)) * math.sqrt(0.012 / 2)
    assert lam_t == pytest.approx(lam * rc ** 2.5, rel=1e-14)


def test_linear_contact_closed_form():
    res = linear_contact(4.7e-3, 30.0, 4e5)
    assert res["duration"] == pytest.approx(math.pi * math.sqrt(4.7e-3 / 4e5), rel=1e-14)
    # half-sine of the elastic impulse 2 J w over the duration has the law's peak
    assert 0.5 * math.pi * 2 * 4.7e-3 * 30.0 / res["duration"] == pytest.approx(res["peak_torque"], rel=1e-13)


@pytest.mark.parametrize("law", ["hertz", "linear"])
def test_pulse_integral_equals_impulse(tool, law):
    c = tool.replace(contact_law=law).cycle_lps(25.0)
    for onset, width, h in zip(c.impact_times, c.contact_durations, c.impulses):
        tt = np.linspace(onset - width, onset + 2 * width, 30001)
        val = integrate.trapezoid(c.torque(tt), tt)
        assert val == pytest.approx(h, rel=1e-6)
    tt = np.linspace(0, c.period, 2_000_001)
    assert integrate.trapezoid(np.abs(c.torque(tt)), tt) / c.period == pytest.approx(c.mean_abs_torque, rel=2e-3)


def test_summary_keys_and_json(tool):
    s = oscillator_summary(tool, 25.0)
    assert set(s) == {"period_s", "frequency_hz", "impulses_Nms", "peak_torque_Nm",
                      "mean_abs_torque_Nm", "contact_duration_s", "pressure_drop_Pa"}
    json.dumps(s)
    assert all(type(v) is float for k, v in s.items() if k != "impulses_Nms")
    assert all(type(v) is float for v in s["impulses_Nms"]) and len(s["impulses_Nms"]) == 4
    assert s["frequency_hz"] == pytest.approx(1 / s["period_s"], rel=1e-15)


@pytest.mark.parametrize("field,value", [
    ("hammer_inertia", -1.0), ("valve_inertia", 0.0), ("hammer_stroke", float("nan")),
    ("fluid_density", float("inf")), ("restitution", 1.5), ("poisson_ratio", 0.5),
    ("contact_law", "rigid"), ("centre_tube_orifice_count", 0), ("first_stroke_sign", 2),
    ("bore_loss_coefficient", -0.1), ("hammer_outer_radius", 0.04)])
def test_bad_geometry_rejected(field, value):
    with pytest.raises(ValueError) as err:
        seed000(**{field: value})
    assert field in str(err.value) or "radii" in str(err.value)


@pytest.mark.parametrize("q", [0.0, -0.02, float("nan"), float("inf"), 20.0])
def test_bad_flow_rejected(tool, q):
    with pytest.raises(ValueError, match="flow"):
        tool.cycle(q)


def test_metadata_documented():
    import dataclasses
    for f in dataclasses.fields(OscillatorGeometry):
        assert {"unit", "source", "description"} <= set(f.metadata), f.name


def test_valve_body_motion(tool):
    c = tool.cycle_lps(20.0)
    t = np.linspace(0, c.period * 1.05, 200001)
    m = valve_body_motion(c, t)
    j2, j3 = tool.hammer_inertia, tool.valve_inertia
    # Eq. 14: after the first impact the valve body moves at (J1+J2) w11 / (J1+J2+J3)
    mid = (t > c.impact_times[0] + c.contact_durations[0]) & (t < c.impact_times[1])
    w2 = (tool.fork_inertia + j2) * c.hammer_speed_at_impact / (tool.fork_inertia + j2 + j3)
    np.testing.assert_allclose(m.angular_velocity[mid], w2, rtol=1e-12)
    assert abs(m.angular_velocity[-1]) < 1e-12     # back at rest after a cycle
    assert np.all(np.diff(m.angle) >= -1e-15)


# --- data-sheet tool -------------------------------------------------------------------------

TABLE = dict(flow_lps=(15.0, 20.0, 30.0), frequency_hz=(5.0, 7.0, 11.0),
             impulse_Nms=(0.1, 0.15, 0.3), pressure_drop_Pa=(1.0e6, 1.8e6, 4.0e6),
             contact_duration_s=2.0e-4)


def test_datasheet_round_trip():
    ds = DataSheetOscillator(**TABLE)
    for q, f, h, dp in zip(TABLE["flow_lps"], TABLE["frequency_hz"], TABLE["impulse_Nms"], TABLE["pressure_drop_Pa"]):
        c = ds.cycle_lps(q)
        assert c.frequency == pytest.approx(f, rel=1e-14)
        np.testing.assert_allclose(c.impulses, [h, -h], rtol=1e-14)
        assert c.pressure_drop == pytest.approx(dp, rel=1e-14)
        assert c.contact_duration == 2.0e-4
        assert c.peak_torque == pytest.approx(math.pi * h / (2 * 2e-4), rel=1e-14)
        assert c.mean_abs_torque == pytest.approx(2 * h * f, rel=1e-14)
        s = oscillator_summary(ds, q)
        assert s["frequency_hz"] == pytest.approx(f, rel=1e-14)
    # linear (monotone) between the nodes
    assert ds.cycle_lps(25.0).frequency == pytest.approx(9.0, rel=1e-14)


def test_datasheet_from_tool_round_trip(tool):
    ds = DataSheetOscillator.from_tool(tool, FLOWS)
    for q in FLOWS:
        c, d = tool.cycle_lps(q), ds.cycle_lps(q)
        assert d.period == pytest.approx(c.period, rel=1e-12)
        assert d.impulses[0] == pytest.approx(c.impulses[0] + c.impulses[1], rel=1e-12)
        assert d.pressure_drop == pytest.approx(c.pressure_drop, rel=1e-12)


@pytest.mark.parametrize("change,match", [
    (dict(flow_lps=(15.0, 15.0, 30.0)), "strictly increasing"),
    (dict(frequency_hz=(5.0, 4.0, 11.0)), "monotone"),
    (dict(impulse_Nms=(0.1, -0.15, 0.3)), "> 0"),
    (dict(pressure_drop_Pa=(1e6, float("nan"), 4e6)), "non-finite"),
    (dict(impulse_Nms=(0.1, 0.2)), "1-D table"),
    (dict(contact_duration_s=0.1), "does not fit"),
    (dict(impact_phases=(0.6, 0.5), impulse_signs=(1, -1)), "impact_phases"),
])
def test_datasheet_invalid_tables(change, match):
    with pytest.raises(ValueError, match=match):
        DataSheetOscillator(**{**TABLE, **change})


def test_datasheet_out_of_range():
    ds = DataSheetOscillator(**TABLE)
    with pytest.raises(ValueError, match="outside the data-sheet range"):
        ds.cycle_lps(35.0)
    with pytest.raises(ValueError, match="outside"):
        ds.cycle_lps(10.0)


# --- CasADi expressions ----------------------------------------------------------------------

def _torque_function(tool):
    ph, q = ca.SX.sym("phase"), ca.SX.sym("flow")
    return ca.Function("T", [ph, q], [impact_torque_expr(tool, ph, q), impact_frequency_expr(tool, q)])


@pytest.mark.parametrize("which", ["geometry", "datasheet"])
def test_symbolic_torque_integrates_to_impulses(tool, which):
    t_ = tool if which == "geometry" else DataSheetOscillator(**TABLE)
    fun = _torque_function(t_)
    for q_lps in (20.0, 25.0, 30.0):
        q = q_lps * LPS
        c = t_.cycle(q)
        f = float(fun(0.0, q)[1])
        assert f == pytest.approx(c.frequency, rel=1e-13)
        per_pulse = []
        for onset, width, h in zip(c.impact_times, c.contact_durations, c.impulses):
            c0, wph = onset / c.period, width / c.period
            ph = np.linspace(c0 - 0.5 * wph, c0 + 1.5 * wph, 40001)
            vals = np.array(fun.map(ph.size)(ph[None, :], q)[0]).ravel()
            per_pulse.append(integrate.trapezoid(vals, ph) / f)   # dt = dphase / f
            assert per_pulse[-1] == pytest.approx(h, rel=1e-6)
            # same numbers from the NumPy twin, and close to the exact half-sine
            np.testing.assert_allclose(vals, impact_torque_smooth(t_, ph, q), rtol=1e-12, atol=1e-9)
            exact = c.torque(ph / f)
            assert np.max(np.abs(vals - exact)) < 0.05 * abs(c.pulse_peaks).max()
        # over one period the signed impulses sum to the cycle's net impulse (zero here)
        assert sum(per_pulse) == pytest.approx(float(np.sum(c.impulses)), abs=1e-7)
        # the expression is periodic in the phase and vanishes between pulses
        assert float(fun(0.25 + 3.0, q)[0]) == pytest.approx(float(fun(0.25, q)[0]), abs=1e-9)
        assert abs(float(fun(0.25, q)[0])) < 1e-9


def test_symbolic_is_differentiable(tool):
    ph, q = ca.SX.sym("phase"), ca.SX.sym("flow")
    e = impact_torque_expr(tool, ph, q)
    jac = ca.Function("J", [ph, q], [ca.jacobian(e, ca.vertcat(ph, q))])
    c = tool.cycle_lps(25.0)
    val = np.array(jac(c.impact_times[0] / c.period + 0.3 * c.contact_durations[0] / c.period, 25 * LPS))
    assert np.all(np.isfinite(val))
    assert "if_else" not in str(e)


def test_flow_lps_helper():
    assert flow_lps(20.0) == pytest.approx(0.02)
    assert flow_split_fraction(0.018, 0.04) == pytest.approx(0.0750054, rel=1e-6)
    assert isinstance(seed000().cycle(flow_lps(20.0)), OscillatorCycle)


@pytest.mark.parametrize("which", ["seed000", "seed000 x100", "datasheet"])
def test_nearest_pulse_torque_is_the_full_sum_to_the_last_bit(which):
    # impact_torque_expr evaluates only the pulse nearest the phase when no two windows can meet;
    # the dropped terms are exactly zero (tanh saturated), so value and derivatives must equal the
    # sum over every pulse bit for bit, at any phase and flow.
    from toolbox.oscillator import SMOOTH_EDGE, _pulses_never_overlap, _torque_of_phase, impact_torque_expr
    from studies.commands.oscillator import make_tool
    tool = {"seed000": seed000(), "seed000 x100": make_tool("seed000", 100.0),
            "datasheet": DataSheetOscillator(**TABLE)}[which]
    assert _pulses_never_overlap(tool, SMOOTH_EDGE)
    phase, flow = ca.SX.sym("phase"), ca.SX.sym("flow")
    nearest = impact_torque_expr(tool, phase, flow)
    full = _torque_of_phase(tool, phase, flow, ca, SMOOTH_EDGE)
    both = ca.Function("both", [phase, flow], [nearest, full, ca.jacobian(nearest, phase), ca.jacobian(full, phase),
                                               ca.jacobian(nearest, flow), ca.jacobian(full, flow)])
    phases = np.concatenate([np.linspace(-2.0, 3.0, 20001), np.random.default_rng(5).uniform(-50.0, 50.0, 5000)])
    flows = (0.015, 0.02, 0.03) if which == "datasheet" else (0.001, 0.015, 0.03, 0.1, 0.2)
    for q in flows:
        out = [np.asarray(v).ravel() for v in both(phases[None, :], q)]
        assert np.max(np.abs(out[0])) > 0
        for a, b in zip(out[0::2], out[1::2]):
            np.testing.assert_array_equal(a, b)


def test_pulses_that_could_meet_keep_the_full_sum():
    # Impacts 0.25 % of a cycle apart with 0.2 ms contacts (0.22 % of a cycle at 11 Hz): the
    # smooth windows' tails overlap, so the nearest-pulse shortcut would be wrong there and the
    # full sum is kept.
    from toolbox.oscillator import SMOOTH_EDGE, _pulses_never_overlap, _torque_of_phase, impact_torque_expr
    close = DataSheetOscillator(**TABLE, impact_phases=(0.5, 0.5025), impulse_signs=(1, 1))
    assert not _pulses_never_overlap(close, SMOOTH_EDGE)
    phase, flow = ca.SX.sym("phase"), ca.SX.sym("flow")
    expr = ca.Function("e", [phase, flow], [impact_torque_expr(close, phase, flow)])
    full = ca.Function("f", [phase, flow], [_torque_of_phase(close, phase, flow, ca, SMOOTH_EDGE)])
    phases = np.linspace(0.49, 0.52, 3001)[None, :]
    np.testing.assert_array_equal(np.asarray(expr(phases, 0.03)), np.asarray(full(phases, 0.03)))
    # ... where the shortcut would indeed be wrong (at 30 L/s, 11 Hz: the tails meet)
    from toolbox.oscillator import _nearest_pulse_torque
    shortcut = ca.Function("s", [phase, flow], [_nearest_pulse_torque(close, phase, flow, SMOOTH_EDGE)])
    assert np.max(np.abs(np.asarray(shortcut(phases, 0.03)) - np.asarray(full(phases, 0.03)))) > 1e-6
