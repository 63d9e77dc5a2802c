"""The averaged oscillator model (issue 3): the bit-rock law averaged over the impact-induced
bit-speed dither, smooth and differentiable, checked against direct integration and the
pulse-resolved plant."""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from toolbox.averaged import (ScaledTool, averaged_bit_torque, averaged_bit_torque_expr, dither_waveform,
                              slow_speed)
from toolbox.pulse_simulation import PulseSimulator
from toolbox.bitrock import bit_rock_torque
from toolbox.model import ModelConfig, build_model
from toolbox.oscillator import seed000
from toolbox.parameters import seed001
from toolbox.simulation import Simulator

SPEEDS = np.array([0.0, 0.03, 0.2, 0.9, 2.0, 6.0, 12.57, 25.0])


@pytest.mark.parametrize("law", ["tucker-wang", "stribeck"])
def test_no_flow_or_a_tiny_tool_gives_the_plain_law(law):
    params = seed001()
    plain = bit_rock_torque(law, SPEEDS, params.as_dict())
    assert np.allclose(averaged_bit_torque(law, SPEEDS, params, 0.0, seed000()), plain, rtol=0, atol=1e-9)
    tiny = ScaledTool(seed000(), 1e-4)
    assert np.allclose(averaged_bit_torque(law, SPEEDS, params, 0.03, tiny), plain, rtol=1e-5, atol=1e-6)


def test_dither_matches_direct_integration():
    """Periodic bit dither on the link (J d'' + c d' + k d = T_osc) vs scipy over 6 cycles."""
    tool = seed000()
    q = 0.025
    J, k, c = 1.0, 1e6, 1e4
    h, v, _ = dither_waveform(tool, q, J, k, c)
    t_nodes = np.concatenate([[0.0], np.cumsum(h)])
    cycle = tool.cycle(q)
    t0 = cycle.impact_times[0]
    A = np.array([[0.0, 1.0], [-k / J, -c / J]])

    def make_rhs(amp, onset, width):
        def rhs(t, x):
            tau = amp * np.sin(np.pi * (t - onset) / width) if amp else 0.0
            return [x[1], (tau - c * x[1] - k * x[0]) / J]
        return rhs

    impulses = np.tile(cycle.impulses, 4)

    # piecewise: fine steps over each pulse, free steps between pulses; 3 cycles (decay k/c = 100 1/s)
    n = 3
    onsets = (np.arange(n + 1)[:, None] * cycle.period + cycle.impact_times[None, :]).ravel()
    widths = np.tile(cycle.contact_durations, n + 1)
    t_end = n * cycle.period + t0 + cycle.period
    edges = sorted({0.0, t_end, *[e for a, w in zip(onsets, widths) for e in (a, a + w) if e < t_end]})
    x, pieces = [0.0, 0.0], []
    for a, b in zip(edges[:-1], edges[1:]):
        hit = [i for i, (o, w) in enumerate(zip(onsets, widths)) if o - 1e-12 <= a < o + w - 1e-12]
        if hit:
            i = hit[0]
            rhs = make_rhs(0.5 * np.pi * impulses[i] / widths[i], onsets[i], widths[i])
        else:
            rhs = make_rhs(0.0, 0.0, 1.0)
        if hit:
            seg = solve_ivp(rhs, (a, b), x, method="Radau", rtol=1e-9, atol=1e-13, dense_output=True,
                            max_step=(b - a) / 40)
            pieces.append((a, b, seg.sol))
            x = seg.y[:, -1]
        else:  # free response: exact
            xa = np.array(x, float)
            pieces.append((a, b, lambda t, a=a, xa=xa: expm(A * (t - a)) @ xa))
            x = expm(A * (b - a)) @ xa

    class _Sol:
        @staticmethod
        def sol(t):
            out = np.empty((2, len(t)))
            for i, ti in enumerate(t):
                for a, b, f in pieces:
                    if a <= ti <= b:
                        out[:, i] = f(ti)
                        break
            return out

    sol = _Sol()
    ref = sol.sol(n * cycle.period + t0 + t_nodes)[1]
    scale = np.max(np.abs(ref))
    assert scale == pytest.approx(np.max(np.abs(v)), rel=0.03)
    assert np.max(np.abs(np.asarray(v) - ref)) < 0.05 * scale


@pytest.mark.parametrize("law", ["tucker-wang", "stribeck"])
def test_averaged_law_is_differentiable(law):
    """CasADi derivatives w.r.t. speed and flow match central differences."""
    params = seed001()
    names = params.names()
    P = {n: ca.SX.sym(n) for n in names}
    w, q = ca.SX.sym("w"), ca.SX.sym("q")
    tool = ScaledTool(seed000(), 30.0)
    T = averaged_bit_torque_expr(law, w, P, q, tool)
    f = ca.Function("f", [w, q, ca.vertcat(*P.values())], [T, ca.jacobian(T, ca.vertcat(w, q))])
    pv = np.array([params[n] for n in names])
    for wv in (0.05, 0.7, 3.0, 12.57):
        for qv in (0.017, 0.028):
            val, jac = f(wv, qv, pv)
            jac = np.asarray(jac).ravel()
            dw, dq = 1e-6 * max(1.0, wv), 1e-7
            fd_w = (float(f(wv + dw, qv, pv)[0]) - float(f(wv - dw, qv, pv)[0])) / (2 * dw)
            fd_q = (float(f(wv, qv + dq, pv)[0]) - float(f(wv, qv - dq, pv)[0])) / (2 * dq)
            assert np.isfinite(float(val))
            assert jac[0] == pytest.approx(fd_w, rel=1e-4, abs=1e-2)
            assert jac[1] == pytest.approx(fd_q, rel=1e-4, abs=1e-1)


def test_averaged_model_builds_linearises_and_runs():
    model = build_model(ModelConfig(coupling="none", oscillator="averaged"))
    assert model.input_names == ("top_drive_speed", "flow")
    assert "oscillator_phase" not in model.state_names
    params = seed001().replace(flow_rate=0.03)
    A, B, C, D = model.jacobian_functions()([0.1, 12.57], [12.57, 0.03], model.parameter_vector(params))
    assert np.all(np.isfinite(np.asarray(A))) and np.all(np.isfinite(np.asarray(B)))
    r = Simulator(model).run(params, 2.0)
    assert np.all(np.isfinite(r["bit_speed"]))


def test_averaged_model_predicts_the_slow_bit_speed_of_the_pulse_plant():
    """Start-up from rest (6 s, torsional, Stribeck, tool x100 at 30 L/s): the averaged model's slow
    bit speed error against the pulse-resolved plant is a fraction of the oscillator's effect."""
    law, q = "stribeck", 0.030
    tool = ScaledTool(seed000(), 100.0)
    params = seed001().replace(flow_rate=q)
    pulses = PulseSimulator(build_model(ModelConfig(coupling="none", bit_rock=law, bit_dof=True,
                                                    oscillator="pulses"), oscillator_tool=tool), tool=tool)
    avg = Simulator(build_model(ModelConfig(coupling="none", bit_rock=law, bit_dof=True, oscillator="averaged"),
                                oscillator_tool=tool))
    off = Simulator(build_model(ModelConfig(coupling="none", bit_rock=law, bit_dof=True)))
    period = tool.cycle(q).period
    ref = slow_speed(pulses.run(params, 6.0), period)
    err_avg = slow_speed(avg.run(params, 6.0), period) - ref
    err_off = slow_speed(off.run(params, 6.0), period) - ref
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rms(err_off) > 0.2                     # the x100 tool matters here
    assert rms(err_avg) < 0.3 * rms(err_off)       # measured 0.079 against 0.38 rad/s
