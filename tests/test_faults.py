"""Faults survived: an MPC whose solver fails now and then, and a sensor fault caught by the estimator's gate
that sends the MPC to its fallback until the estimate is consistent again."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from controllers.estimation import EKF
from controllers.mpc import NMPCController, NMPCSettings
from toolbox.closed_loop import TRUTH, ClosedLoop
from toolbox.metrics import compute_metrics
from toolbox.model import ModelConfig
from toolbox.parameters import seed001
from toolbox.rig import SensorFault

TORSION = ModelConfig(coupling="none", top_drive="torque")


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop(TORSION, seed001())


class Flaky:
    """The NMPC's CasADi solver, raising at every tenth call (its stats and the rest pass through)."""

    def __init__(self, solver, calls):
        self._solver, self._calls = solver, calls

    def __call__(self, **kwargs):
        self._calls["n"] += 1
        if self._calls["n"] % 10 == 0:
            raise RuntimeError("injected solver failure")
        return self._solver(**kwargs)

    def __getattr__(self, name):
        return getattr(self._solver, name)


def test_nmpc_with_a_solver_that_fails_one_step_in_ten(loop, caplog):
    """Every tenth solve raises (injected): the run completes on the SoftSpeed-like fallback for those steps,
    every fallback is counted (10 % of the steps, no more) and logged, and the severe start-up still ends
    free of stick-slip."""
    controller = NMPCController(NMPCSettings(solver="rti"), drive_flow=False)
    real_reset = controller.reset
    calls = {"n": 0}

    def reset(context):
        real_reset(context)
        controller.solver = Flaky(controller.solver, calls)

    controller.reset = reset
    with caplog.at_level(logging.WARNING, logger="controllers.mpc"):
        r = loop.run(controller, 60.0, estimator=TRUTH, controller_every=10)
    assert r.status == "completed"
    injected = controller.fallback_reasons["exception"]
    assert injected == calls["n"] // 10 >= 55
    assert r.fallback_steps == controller.fallbacks >= injected
    assert sum("injected solver failure" in rec.message for rec in caplog.records) == injected
    m = compute_metrics(r.plant, window_start=40.0)
    assert m.ssi < 0.05


def test_a_sensor_fault_sends_the_nmpc_to_its_fallback_until_the_estimate_recovers(loop):
    """A 3 s frozen surface-torque reading during the start-up's stick-slip: the EKF's gate flags the estimate,
    the NMPC falls back to the SoftSpeed-like PI for those steps (reason counted), and once the estimate is
    consistent again the NMPC is back in charge (no fallback in the last 20 s) and the bit is free."""
    base = loop.run(NMPCController(NMPCSettings(solver="rti"), drive_flow=False), 12.0, estimator=TRUTH,
                    controller_every=10)
    t = base.time
    rate = np.abs(np.gradient(base["surface_torque"], t))
    t0 = float(t[np.argmax(np.where(t > 3.0, rate, 0))]) - 0.1     # where the torque moves fastest
    controller = NMPCController(NMPCSettings(solver="rti"), drive_flow=False)
    r = loop.run(controller, 60.0, estimator=EKF(), controller_every=10,
                 faults=[SensorFault("surface_torque", t0, t0 + 3.0, "hold")])
    inconsistent = ~r.estimate_consistent
    assert inconsistent[(r.time >= t0) & (r.time < t0 + 3.0)].any()
    assert controller.fallback_reasons["inconsistent estimate"] >= 1
    late = r.time > 40.0
    assert not np.any(r.controller_status[late] == 1)
    assert compute_metrics(r.plant, window_start=40.0).ssi < 0.05
