"""The bit degree of freedom below the tool (issue 3): reduction to the foundation, internal torque
pairs, and the high-frequency bit mode that light link damping lets through."""

import numpy as np
import pytest

from toolbox.metrics import compute_metrics
from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.simulation import Simulator


def _metrics(config, params, duration=100.0):
    result = Simulator(build_model(config)).run(params, duration)
    return result, compute_metrics(result, window_start=0.7 * duration)


@pytest.mark.parametrize("wob, speed, stick_slip", [(220e3, 12.57, True), (160e3, 10.47, False)])
def test_bit_dof_reproduces_the_foundation(wob, speed, stick_slip):
    """Oscillator off, default (stiff, well-damped) link: same metrics as the rigid-bit plant."""
    params = seed001().replace(wob=wob, surface_speed=speed)
    _, rigid = _metrics(ModelConfig(coupling="none"), params)
    _, bit = _metrics(ModelConfig(coupling="none", bit_dof=True), params)
    assert (rigid.ssi > 0.9) == stick_slip
    assert bit.ssi == pytest.approx(rigid.ssi, rel=0.01, abs=1e-3)
    assert bit.max_bit_speed == pytest.approx(rigid.max_bit_speed, rel=0.01)
    assert bit.mean_bit_speed == pytest.approx(rigid.mean_bit_speed, rel=0.005)
    assert bit.stick_fraction_creep == pytest.approx(rigid.stick_fraction_creep, abs=0.01)
    if stick_slip:
        assert bit.stick_slip_period == pytest.approx(rigid.stick_slip_period, rel=0.005)
        assert 8.0 < bit.stick_slip_period < 8.4


@pytest.mark.slow
def test_bit_dof_reproduces_the_foundation_one_way():
    """Case 2 (one-way, 220 kN @ 12.57): torsional metrics unchanged by the bit DOF."""
    params = seed001()
    _, rigid = _metrics(ModelConfig(coupling="one-way"), params)
    _, bit = _metrics(ModelConfig(coupling="one-way", bit_dof=True), params)
    assert bit.ssi == pytest.approx(rigid.ssi, rel=0.01)
    assert bit.stick_slip_period == pytest.approx(rigid.stick_slip_period, rel=0.005)
    assert bit.stick_fraction_creep == pytest.approx(rigid.stick_fraction_creep, abs=0.01)


def test_internal_torques_come_in_pairs():
    """Tool link and oscillator torques act +T on the bit and -T on the BHA: total momentum
    I_m w_bha' + J w_bit' equals the external torques (string - bit-rock) at any state."""
    model = build_model(ModelConfig(coupling="none", bit_dof=True, oscillator="pulses"))
    params = seed001()
    p = model.parameter_vector(params)
    f = model.ode_function()
    h = model.output_function()
    rng = np.random.default_rng(3)
    ib, iw = model.state_index("bha_speed"), model.state_index("bit_speed")
    for _ in range(20):
        x = rng.normal(size=model.nx) * np.array([1.0, 5.0, 1e-3, 5.0, 1.0])
        u = np.array([12.57, rng.uniform(0.015, 0.035)])
        xdot = np.asarray(f(x, u, p)).ravel()
        y = dict(zip(model.output_names, np.asarray(h(x, u, p)).ravel()))
        momentum_rate = params["string_inertia"] * xdot[ib] + params["bit_inertia"] * xdot[iw]
        external = y["surface_torque"] - y["bit_torque"]
        assert momentum_rate == pytest.approx(external, rel=1e-9, abs=1e-6)
    # the oscillator torque is really there (a pulse at phase just after the first onset)
    tool_terms = __import__("toolbox.oscillator", fromlist=["seed000"]).seed000().cycle(0.03)
    phase = tool_terms.impact_times[0] / tool_terms.period + 0.5 * tool_terms.contact_durations[0] / tool_terms.period
    y = dict(zip(model.output_names, np.asarray(h([0, 12.57, 0, 12.57, phase], [12.57, 0.03], p)).ravel()))
    assert y["oscillator_torque"] == pytest.approx(tool_terms.pulse_peaks[0], rel=0.02)


def test_stability_threshold_of_the_bit_mode():
    """The bit mode is stable iff c_tool > the law's steepest fall (linearised at the steepest point).

    At that speed the slow string mode is unstable too (c_t = 178 < 3991: the classical
    velocity-weakening instability); only the fast bit modes (|lambda| > 50 1/s) are checked."""
    params = seed001()
    model = build_model(ModelConfig(coupling="none", bit_dof=True))
    jac = model.jacobian_functions()
    w = 0.9177                      # Tucker-Wang's steepest fall at 220 kN: -3991 N m s/rad
    for c, stable in ((1e4, True), (4500.0, True), (3500.0, False), (50.0, False)):
        p = model.parameter_vector(params.replace(tool_damping=c))
        A = np.asarray(jac([0.0, w, 0.0, w], [w], p)[0])
        lam = np.linalg.eigvals(A)
        fast = lam[np.abs(lam) > 50.0]
        assert len(fast) == 2
        assert (np.max(fast.real) < 0) == stable, (c, lam)


def test_light_link_damping_gives_high_frequency_bit_stick_slip():
    """tool_damping = 50 (a few % of critical): on the falling branch of the law (2 rad/s, slope
    -1800 N m s/rad) the bit stick-slips at ~100-200 Hz by itself while the BHA turns steadily; the
    default damping keeps the bit on the BHA."""
    omega = 2.0
    base = seed001().replace(surface_speed=omega)
    model = build_model(ModelConfig(coupling="none", bit_dof=True))
    T = float(base.bit_torque(omega))
    x0 = np.array([T / base["torsional_stiffness"], omega, T / base["tool_stiffness"], omega + 1e-3])
    r = Simulator(model, dt=2e-4).run(base.replace(tool_damping=50.0), 1.0, x0=x0)
    late = r.window(0.5)
    bit, bha = late["bit_speed"], late["bha_speed"]
    assert np.std(bit) > 1.0 and np.min(bit) < 0.5        # the bit sticks and slips
    # the BHA drifts slowly (the mean bit torque changed) but does not take part in the fast mode
    t = late.time - late.time[0]
    bha_fast = bha - np.polyval(np.polyfit(t, bha, 3), t)
    assert np.std(bha_fast) < 0.01 * np.std(bit)
    spec = np.abs(np.fft.rfft(bit - bit.mean()))
    freq = np.fft.rfftfreq(len(bit), late.dt)
    assert 80.0 < freq[np.argmax(spec)] < 250.0
    r0 = Simulator(model, dt=2e-4).run(base, 1.0, x0=x0)
    assert np.std(r0.window(0.5)["bit_speed"]) < 1e-3
