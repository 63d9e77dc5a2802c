"""The oscillator in the plant (issue 3): impulses delivered, flow as a time-varying input,
pulse resolution by the simulator, and the Stribeck law with static friction."""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from toolbox.averaged import OSCILLATOR_MIN_FLOW, ScaledTool
from toolbox.pulse_simulation import PulseSimulator
from toolbox.bitrock import bit_rock_torque
from toolbox.model import ModelConfig, build_model
from toolbox.oscillator import seed000
from toolbox.parameters import seed001
from toolbox.simulation import Simulator


def _with_impulse_state(model):
    """The model plus a state integrating the oscillator torque on the bit [N m s]."""
    io = model.output_names.index("oscillator_torque")
    s = ca.SX.sym("impulse")
    return dataclasses.replace(model, x=ca.vertcat(model.x, s), rhs=ca.vertcat(model.rhs, model.y[io]),
                               state_names=model.state_names + ("impulse",),
                               state_units=model.state_units + ("N m s",), _cache={})


@pytest.fixture(scope="module")
def torsional_pulses():
    return build_model(ModelConfig(coupling="none", bit_dof=True, oscillator="pulses"))


def _half_cycle_impulses(result):
    """Impulse delivered between phases 0.2 + k/2 (mid-gaps: each window holds one impact pair)."""
    phase, imp = result["oscillator_phase"], result["impulse"]
    marks = 0.2 + 0.5 * np.arange(int(2 * phase[-1]) + 1)
    marks = marks[(marks > phase[0]) & (marks < phase[-1])]
    return np.diff(np.interp(marks, phase, imp))


@pytest.mark.parametrize("law, flow_lps", [("tucker-wang", 30.0), ("stribeck", 15.0)])
def test_impulse_per_half_cycle_equals_the_signed_impulses(law, flow_lps):
    """Over each half-cycle the simulated plant receives H1 + H2 (then -(H1 + H2)) to 1e-4."""
    model = _with_impulse_state(build_model(ModelConfig(coupling="none", bit_rock=law, bit_dof=True,
                                                        oscillator="pulses")))
    cycle = seed000().cycle_lps(flow_lps)
    expected = cycle.impulses[0] + cycle.impulses[1]
    r = PulseSimulator(model).run(seed001().replace(flow_rate=flow_lps * 1e-3), 2.0)
    d = _half_cycle_impulses(r)
    assert len(d) >= 2 * int(2.0 / cycle.period) - 1
    assert np.allclose(d[0::2], expected, rtol=1e-4)
    assert np.allclose(d[1::2], -expected, rtol=1e-4)
    # phase rate = f(q)
    assert r["oscillator_phase"][-1] == pytest.approx(2.0 * cycle.frequency, rel=1e-9)


# "auto" is Radau where a C compiler is found; CVODES is the fall-back without one: both must
# resolve the pulses.
@pytest.mark.parametrize("solver", ["auto", "cvodes"])
def test_plain_simulator_steps_over_the_pulses_and_pulse_simulator_does_not(torsional_pulses, solver):
    model = _with_impulse_state(torsional_pulses)
    params = seed001().replace(flow_rate=0.030)
    expected = sum(abs(h) for h in seed000().cycle(0.030).impulses[:2])
    plain = _half_cycle_impulses(Simulator(model, allow_stepping_over_pulses=True).run(params, 1.0))
    assert np.min(np.abs(plain)) < 0.5 * expected        # whole pulses missed
    for method in ("funnel", "cap"):
        d = _half_cycle_impulses(PulseSimulator(model, method=method, solver=solver).run(params, 1.0))
        assert np.allclose(np.abs(d), expected, rtol=1e-4), method


@pytest.mark.parametrize("solver", ["auto", "cvodes"])
def test_funnel_and_cap_agree(torsional_pulses, solver):
    params = seed001().replace(flow_rate=0.025)
    a = PulseSimulator(torsional_pulses, method="funnel", solver=solver).run(params, 1.0)
    b = PulseSimulator(torsional_pulses, method="cap", solver=solver).run(params, 1.0)
    assert a.state_names == b.state_names == torsional_pulses.state_names
    assert np.max(np.abs(a["bit_speed"] - b["bit_speed"])) < 1e-3
    assert np.max(np.abs(a["bha_speed"] - b["bha_speed"])) < 1e-5


def test_flow_step_mid_run_changes_the_impact_rate(torsional_pulses):
    """Flow 20 -> 30 L/s at t = 1 s, inside one run: the phase rate follows f(q(t))."""
    tool = seed000()
    f20, f30 = tool.cycle_lps(20).frequency, tool.cycle_lps(30).frequency
    sim = PulseSimulator(_with_impulse_state(torsional_pulses))
    r = sim.run(seed001(), 2.0, input_signal=lambda t: [12.57, 0.020 if t < 1.0 - 1e-9 else 0.030])
    phase, t = r["oscillator_phase"], r.time
    i1 = np.searchsorted(t, 1.0)
    assert (phase[i1] - phase[0]) / t[i1] == pytest.approx(f20, rel=1e-9)
    assert (phase[-1] - phase[i1]) / (t[-1] - t[i1]) == pytest.approx(f30, rel=1e-9)
    assert np.allclose(r["flow"][1:i1 + 1], 0.020) and np.allclose(r["flow"][i1 + 1:], 0.030)
    # impacts after the step carry the 30 L/s impulse
    h30 = sum(seed000().cycle_lps(30).impulses[:2])
    d = _half_cycle_impulses(r.window(1.05))
    assert np.allclose(np.abs(d[1:]), h30, rtol=1e-3)


def test_zero_flow_is_the_tool_off(torsional_pulses):
    params = seed001().replace(flow_rate=0.0)
    r = PulseSimulator(torsional_pulses).run(params, 2.0)
    assert np.all(r["oscillator_torque"] == 0.0)
    off = Simulator(build_model(ModelConfig(coupling="none", bit_dof=True))).run(params, 2.0)
    assert np.max(np.abs(r["bit_speed"] - off["bit_speed"])) < 1e-5
    assert OSCILLATOR_MIN_FLOW == pytest.approx(1e-4)


def test_scaled_tool_scales_impulses_only():
    base, big = seed000(), ScaledTool(seed000(), 10.0)
    a, b = base.cycle_lps(25), big.cycle_lps(25)
    assert np.allclose(b.impulses, 10 * a.impulses)
    assert np.allclose(b.contact_durations, a.contact_durations)
    assert b.period == a.period and b.peak_torque == pytest.approx(10 * a.peak_torque)
    with pytest.raises(ValueError):
        ScaledTool(base, 0.0)


def test_stribeck_law_has_static_friction():
    P = seed001().as_dict()
    Wb0 = P["wob"] * P["b0"]
    w_reg = P["stribeck_regularisation"]
    assert bit_rock_torque("stribeck", 3 * w_reg, P) == pytest.approx(Wb0 * P["stribeck_static"], rel=0.03)
    assert bit_rock_torque("stribeck", 50.0, P) == pytest.approx(Wb0 * P["stribeck_kinetic"], rel=1e-6)
    assert bit_rock_torque("stribeck", -0.3, P) == pytest.approx(-bit_rock_torque("stribeck", 0.3, P))
    # the bit is held: below the static torque a stuck bit creeps at speeds of order w_reg, where
    # Tucker-Wang (a 55 kN m s/rad damper near 0) lets it creep at ~0.1 rad/s
    assert bit_rock_torque("stribeck", 0.01, P) > 0.7 * Wb0 * P["stribeck_static"]
    assert bit_rock_torque("tucker-wang", 0.01, P) < 0.05 * Wb0 * P["stribeck_static"]


@pytest.mark.parametrize("coupling", ["none", "one-way"])
def test_default_integrator_matches_a_tight_capped_reference(coupling):
    # PulseSimulator's default (Radau where compiled) against CVODES at rtol 1e-10 with every step
    # capped at a quarter of the narrowest pulse, over 2 s at 30 L/s.  Measured: 2.8e-9 (torsion)
    # and 5.8e-9 rad/s (one-way) on Radau, 2.8e-6 and 6.2e-7 on CVODES at its default; bounds 1e-7
    # (Radau, where it runs) and 1e-5 (CVODES).
    tool = seed000()
    model = build_model(ModelConfig(coupling=coupling, bit_dof=True, oscillator="pulses"), oscillator_tool=tool)
    params = seed001().replace(flow_rate=0.030)
    reference = PulseSimulator(model, tool=tool, solver="cvodes", method="cap", rtol=1e-10, atol=1e-12,
                               max_step_fraction=0.25).run(params, 2.0)
    for solver in ("auto", "cvodes"):
        result = PulseSimulator(model, tool=tool, solver=solver).run(params, 2.0)
        bound = 1e-7 if result.stats["solver"] == "radau" else 1e-5
        assert np.max(np.abs(result["bit_speed"] - reference["bit_speed"])) < bound, solver


def test_cap_method_on_either_integrator(torsional_pulses):
    # The cap is compiled into Radau's step controller (one build), and applied to CVODES when
    # auto falls to it (jit=False: no compiling).
    radau_sim = PulseSimulator(torsional_pulses, method="cap")
    if radau_sim.solver == "radau":
        assert radau_sim._radau.max_step == pytest.approx(radau_sim.max_step)
    cvodes_sim = PulseSimulator(torsional_pulses, method="cap", jit=False)
    assert cvodes_sim.solver == "cvodes"
    params = seed001().replace(flow_rate=0.030)
    a, b = radau_sim.run(params, 0.5), cvodes_sim.run(params, 0.5)
    assert np.max(np.abs(a["bit_speed"] - b["bit_speed"])) < 1e-5
