"""Linear MPC (OSQP) on the exact linear model: discretisation, offset-free tracking, constraints, fallback."""

from __future__ import annotations

import control
import numpy as np
import pytest

from controllers.linear_mpc import LinearMPC, LinearMPCSettings, discretize
from toolbox.closed_loop import ClosedLoop, ParameterEvent
from toolbox.metrics import closed_loop_metrics
from toolbox.model import ModelConfig
from toolbox.parameters import seed001

TORSION = ModelConfig(coupling="none", top_drive="torque")


@pytest.fixture(scope="module")
def params():
    return seed001()


@pytest.fixture(scope="module")
def loop(params):
    return ClosedLoop(TORSION, params)


def test_zero_order_hold_discretisation_matches_python_control(params):
    """The exact ZOH of the linear model equals python-control's c2d (zoh) to 1e-10."""
    c = LinearMPC(params)
    sys = c.linear_model.sys
    d = control.c2d(sys, 0.1, method="zoh")
    np.testing.assert_allclose(c.A, d.A, atol=1e-10)
    np.testing.assert_allclose(c.B[:, 0], d.B[:, 0], atol=1e-10)
    np.testing.assert_allclose(c.E[:, 0], d.B[:, 1], atol=1e-12)
    Ad, Bd = discretize(np.array([[-2.0]]), np.array([[3.0]]), 0.5)     # scalar: e^{-1}, 1.5 (1 - e^{-1})
    assert Ad[0, 0] == pytest.approx(np.exp(-1.0), rel=1e-14)
    assert Bd[0, 0] == pytest.approx(1.5 * (1 - np.exp(-1.0)), rel=1e-13)


def test_severe_case_offset_free_and_within_limits(loop, params):
    """Severe case from rest (the drive's noise, telemetry unused): no stick-slip over the last 30 s
    (SSI < 0.05; measured 0.011), mean bit speed within 0.5 % of the target (measured 0.02 %), the applied
    reference within the driller's window once there and within its rate limit, the motor torque within 60 kN m."""
    r = loop.run(LinearMPC(params), 100.0, controller_every=10)
    m = closed_loop_metrics(r)
    assert m["ssi"] < 0.05 and abs(m["bit_speed_error"]) < 5e-3
    assert m["fallback_steps"] == 0
    ref = r["applied.speed_reference"][:-1]
    assert np.max(np.abs(np.diff(ref))) <= 2.0 * 0.01 * (1 + 1e-9)
    later = r.time[:-1] > 20
    assert ref[later].min() >= 30 * np.pi / 30 - 1e-9 and ref[later].max() <= 200 * np.pi / 30 + 1e-9
    assert np.max(np.abs(r["applied.motor_torque"])) <= 60e3


def test_offset_free_after_a_formation_change(loop, params):
    """A 30 % step in b0 at 40 s (not announced): the disturbance estimate takes it and the bit speed returns
    to the target within 0.5 % over the last 20 s (a plain linear MPC would keep an offset)."""
    r = loop.run(LinearMPC(params), 80.0, controller_every=10,
                 events=[ParameterEvent(40.0, {"b0": 1.3 * params["b0"]})])
    late = r.time > 60
    assert np.mean(r["bit_speed"][late]) == pytest.approx(params["surface_speed"], rel=5e-3)
    assert np.ptp(r["bit_speed"][late]) / params["surface_speed"] < 0.1


def test_solver_failure_falls_back_and_is_counted(params, monkeypatch):
    """An OSQP failure in every other step: the run completes on the SoftSpeed-like fallback, every
    fallback counted in the log."""
    loop = ClosedLoop(TORSION, params)
    c = LinearMPC(params)
    real = c._solver.solve
    calls = {"n": 0}

    class Failed:
        class info:
            status = "primal infeasible"
            iter = 0
        x = None

    def flaky(**kwargs):
        calls["n"] += 1
        return Failed() if calls["n"] % 2 == 0 else real(**kwargs)

    monkeypatch.setattr(c._solver, "solve", flaky)
    r = loop.run(c, 20.0, controller_every=10)
    m = closed_loop_metrics(r)
    assert r.status == "completed"
    assert m["fallback_steps"] == c.counters["fallbacks"] == 100


def test_settings_are_validated():
    with pytest.raises(ValueError, match="horizon"):
        LinearMPCSettings(horizon=0.1, sample_time=0.1)
    with pytest.raises(ValueError, match="min_speed_rpm"):
        LinearMPCSettings(min_speed_rpm=250)
    with pytest.raises(ValueError, match="move_weight"):
        LinearMPCSettings(move_weight=0.0)
