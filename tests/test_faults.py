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
from toolbox.rig import RigParameters, SensorFault

TORSION = ModelConfig(coupling="none", top_drive="torque")


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop(TORSION, seed001())


class Flaky:
    """The NMPC's CasADi solver or its warm RTI step, raising at every tenth call of either (a count they share;
    stats and the rest pass through)."""

    def __init__(self, solver, calls):
        self._solver, self._calls = solver, calls

    def __call__(self, *args, **kwargs):
        self._calls["n"] += 1
        if self._calls["n"] % 10 == 0:
            raise RuntimeError("injected solver failure")
        return self._solver(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._solver, name)


def test_nmpc_with_a_solver_that_fails_one_step_in_ten(loop, caplog):
    """Every tenth solve raises (injected): the run completes on the SoftSpeed-like fallback for those steps,
    every fallback is counted (10 % of the steps, no more) and logged, and the severe start-up still ends
    free of stick-slip."""
    controller = NMPCController(NMPCSettings(solver="rti", startup="none"), drive_flow=False)
    real_reset = controller.reset
    calls = {"n": 0}

    def reset(context):
        real_reset(context)
        controller.solver = Flaky(controller.solver, calls)
        controller.rti_step = Flaky(controller.rti_step, calls)     # the warm steps (controllers.mpc.RTIStep)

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


def test_a_sensor_fault_sends_the_nmpc_to_its_fallback_until_the_estimate_recovers():
    """A 3 s frozen surface-torque reading during the start-up's stick-slip: the EKF's gate flags the estimate,
    the NMPC falls back to the SoftSpeed-like PI for those steps (reason counted), and once the estimate is
    consistent again the NMPC is back in charge (no fallback in the last 20 s) and the bit is free.

    On the drive this test was written on: the set point stepped, the torque rate unlimited.  On today's drive
    the ramped start-up moves the torque so slowly that a frozen reading stays within the gate (harmless, as in
    steady drilling: docs/estimation.md), so there is no slip to fault."""
    loop = ClosedLoop(TORSION, seed001(), rig=RigParameters().replace(speed_reference_rate_limit=1e6,
                                                                      torque_rate_limit=1e12))
    base = loop.run(NMPCController(NMPCSettings(solver="rti", startup="none"), drive_flow=False), 12.0, estimator=TRUTH,
                    controller_every=10)
    t = base.time
    rate = np.abs(np.gradient(base["surface_torque"], t))
    t0 = float(t[np.argmax(np.where(t > 3.0, rate, 0))]) - 0.1     # where the torque moves fastest
    controller = NMPCController(NMPCSettings(solver="rti", startup="none"), drive_flow=False)
    r = loop.run(controller, 60.0, estimator=EKF(), controller_every=10,
                 faults=[SensorFault("surface_torque", t0, t0 + 3.0, "hold")])
    inconsistent = ~r.estimate_consistent
    assert inconsistent[(r.time >= t0) & (r.time < t0 + 3.0)].any()
    assert controller.fallback_reasons["inconsistent estimate"] >= 1
    # back in charge: no fallback for the estimate in the last 20 s (a solver time-out is another failure,
    # tested above; on a loaded machine the 100 ms budget can be missed at any time)
    late = [rec for rec in controller.log if rec.t > 40.0 and rec.status == "fallback"]
    assert all(rec.reason.startswith("time-out") for rec in late), {rec.reason for rec in late}
    assert compute_metrics(r.plant, window_start=40.0).ssi < 0.05
