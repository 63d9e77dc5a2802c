"""The NMPC on the speed reference and the flow (issue 8), in the closed loop of toolbox/closed_loop.py.

Short runs on the torsional plant (the one-way plant's torsion is the same; the acceptance on the coupled
plant is measured in docs/mpc.md), the truth state as the estimate unless said otherwise.
"""

import dataclasses
import logging
import math

import casadi as ca
import numpy as np
import pytest

from controllers.baselines import stiff_pi_controller
from controllers.mpc import (RPM, NMPCController, NMPCSettings, nmpc_controller, nmpc_speed_controller)
from toolbox.closed_loop import TRUTH, ClosedLoop, Estimate, Measurement
from toolbox.metrics import compute_metrics
from toolbox.model import ModelConfig
from toolbox.parameters import seed001

PARAMS = seed001()                      # the severe case: 220 kN at 12.57 rad/s
TARGET = PARAMS["surface_speed"]
LIMIT = PARAMS["motor_torque_limit"]
WINDOW = (30 * RPM, 200 * RPM)
#: The NMPC from the first step: these tests check its solver and its contract; its Z-Torque start (the default,
#: NMPCSettings.startup) is tested in tests/test_nmpc_startup.py.
RTI = NMPCSettings(solver="rti", startup="none")


@pytest.fixture(scope="module")
def torsion():
    return ClosedLoop(ModelConfig(coupling="none", top_drive="torque"), PARAMS)


@pytest.fixture(scope="module")
def rti_run(torsion):
    controller = NMPCController(RTI)
    return controller, torsion.run(controller, 60.0, estimator=TRUTH, controller_every=10)


def test_rti_removes_the_severe_stick_slip_from_rest_within_its_limits(torsion, rti_run):
    controller, result = rti_run
    m = compute_metrics(result.plant, window_start=30.0)
    assert m.ssi < 0.05
    assert abs(m.mean_bit_speed / TARGET - 1) < 0.03
    # the stiff PI keeps stick-slip on the same plant
    stiff = torsion.run(stiff_pi_controller(PARAMS), 60.0, estimator=TRUTH)
    assert compute_metrics(stiff.plant, window_start=30.0).ssi > 0.8
    # motor torque never at its limit; the commanded reference respects the window (once inside) and the rate
    assert not result["limit.motor_torque_limit"].any()
    assert np.max(np.abs(result["applied.motor_torque"])) < LIMIT
    ok = np.array([r.status == "ok" for r in controller.log])
    cmd = result["requested.speed_reference"][::10][:len(ok)]
    inside = np.maximum.accumulate(result["applied.speed_reference"][::10][:len(ok)] >= WINDOW[0] - 1e-6)
    assert np.all(cmd[ok & inside] >= WINDOW[0] - 1e-6) and np.all(cmd[ok] <= WINDOW[1] + 1e-6)
    both = ok[1:] & ok[:-1]
    assert np.max(np.abs(np.diff(cmd))[both]) <= 2.0 * 0.1 + 1e-6
    # the flow (no tool: only the pump's power to pay) goes from the driller's 30 L/s down to the hole-cleaning
    # minimum at the pump's rate limit and stays there, never below it
    q, q_min = result["applied.flow"], torsion.rig.pump.minimum_flow
    assert np.all(q >= q_min - 1e-15) and np.all(q[result.time >= 20.0] == q_min)


def test_every_step_reports_status_and_time(rti_run):
    controller, result = rti_run
    steps = int(np.sum(result.controller_status >= 0))
    assert len(controller.log) == steps
    assert result.fallback_steps == controller.fallbacks == sum(controller.fallback_reasons.values())
    assert controller.fallbacks <= 3                      # at most the cold first solves
    times = np.array([r.solve_time for r in controller.log])
    assert np.all(np.isfinite(times)) and np.median(times) < 0.1
    summary = controller.summary()
    assert summary["steps"] == steps and summary["solve_time_median"] == pytest.approx(np.median(times))
    assert controller.plan["bit_speed"].shape == (controller.N + 1,)


def test_ipopt_removes_an_established_stick_slip_cycle(torsion):
    """From the stiff PI's limit cycle (not from rest), the IPOPT NMPC brings the bit to the target."""
    stiff = torsion.run(stiff_pi_controller(PARAMS), 40.0, estimator=TRUTH)
    x0 = stiff.plant.states[-1]
    assert compute_metrics(stiff.plant, window_start=20.0).ssi > 0.8       # in the limit cycle
    controller = NMPCController(NMPCSettings(solver="ipopt", startup="none"))
    result = torsion.run(controller, 30.0, estimator=TRUTH, controller_every=10, x0=x0)
    m = compute_metrics(result.plant, window_start=15.0)
    assert m.ssi < 0.05 and abs(m.mean_bit_speed / TARGET - 1) < 0.03
    assert controller.fallbacks <= 0.05 * len(controller.log)
    assert {r.solver_status for r in controller.log if r.status == "ok"} <= {"Solve_Succeeded",
                                                                           "Solved_To_Acceptable_Level"}


def test_a_failing_solver_falls_back_to_softspeed_and_the_run_goes_on(torsion, caplog):
    """A budget no solve can meet: every step is a time-out, counted and logged, and the SoftSpeed-like PI
    (through the speed reference) still holds the severe case out of stick-slip."""
    controller = NMPCController(dataclasses.replace(RTI, time_budget=1e-7))
    with caplog.at_level(logging.WARNING, logger="controllers.mpc"):
        result = torsion.run(controller, 60.0, estimator=TRUTH, controller_every=10)
    steps = len(controller.log)
    assert result.status == "completed" and steps == 600
    assert controller.fallbacks == result.fallback_steps == steps
    assert controller.fallback_reasons == {"time-out": steps}
    assert sum("fallback" in rec.message for rec in caplog.records) == steps
    m = compute_metrics(result.plant, window_start=40.0)
    assert m.ssi < 0.1 and abs(m.mean_bit_speed / TARGET - 1) < 0.03


def test_estimates_are_read_by_name_and_bad_ones_fall_back(torsion):
    """The EKF's four names in any order drive the controller; an inconsistent or non-finite estimate, or none,
    falls back for that step; a missing name is a configuration error."""
    controller = NMPCController(RTI)
    ctx = torsion.context(controller_every=10)
    controller.reset(ctx)
    names = ("rock_factor", "bit_speed", "twist", "top_drive_speed")
    w, tw = TARGET, float(PARAMS.bit_torque(TARGET)) / PARAMS["torsional_stiffness"]

    def meas(t):
        return Measurement(t=t, top_drive_speed=w, surface_torque=tw * PARAMS["torsional_stiffness"],
                           motor_torque=tw * PARAMS["torsional_stiffness"], flow=0.0, standpipe_pressure=0.0)

    def est(t, values, consistent=True):
        return Estimate(t, names, np.array(values, float), np.eye(4), 3, consistent)

    good = [1.0, w, tw, w]
    for k in range(5):
        cmd = controller.step(0.1 * k, meas(0.1 * k), est(0.1 * k, good))
        assert cmd.status == "ok" and cmd.speed_reference == pytest.approx(w, abs=0.3)
    assert controller.step(0.5, meas(0.5), est(0.5, good, consistent=False)).status == "fallback"
    assert controller.step(0.6, meas(0.6), est(0.6, [math.nan, w, tw, w])).status == "fallback"
    assert controller.step(0.7, meas(0.7), None).status == "fallback"
    assert controller.step(0.8, meas(0.8), est(0.8, good)).status == "ok"
    assert controller.fallback_reasons == {"inconsistent estimate": 1, "non-finite estimate": 1, "no estimate": 1}
    with pytest.raises(KeyError, match="rock_factor"):
        controller.step(0.9, meas(0.9), Estimate(0.9, names[1:], np.array(good[1:]), np.eye(3), 3))


def test_with_the_papers_tool_the_flow_goes_to_the_cheapest_admissible_value():
    """The paper's tool has no lever on the bit torque: nmpc lowers the driller's 25 L/s to the pump's minimum (the
    hole-cleaning flow) at the pump's rate limit and removes stick-slip exactly as nmpc-speed does with the flow held."""
    params = PARAMS.replace(flow_rate=0.025)
    loop = ClosedLoop(ModelConfig(coupling="none", top_drive="torque", oscillator="averaged"), params)
    runs = {}
    for c in (nmpc_controller(RTI), nmpc_speed_controller(RTI)):
        runs[c.name] = (c, loop.run(c, 40.0, estimator=TRUTH, controller_every=10))
    c_full, full = runs["nmpc (rti)"]
    c_speed, held = runs["nmpc-speed (rti)"]
    assert c_full.drives == ("speed_reference", "flow") and c_speed.drives == ("speed_reference",)
    q = full["applied.flow"]
    t = full.time
    rate = loop.rig.pump.flow_rate_limit
    early = (t >= 0.1) & (t <= 8.5)
    assert q[early] == pytest.approx(0.025 - rate * (t[early] - 0.1), abs=2e-4)    # down at the pump's rate limit
    # then at the cheapest flow the hole allows, exactly: the hole-cleaning minimum (16.2 L/s)
    assert np.all(q[t >= 10.0] == loop.rig.pump.minimum_flow)
    assert np.all(held["applied.flow"] == pytest.approx(0.025))
    assert np.all(full["measured.standpipe_pressure"] <= loop.rig.pump.pressure_rating + 5e5)
    ssi = [compute_metrics(r.plant, window_start=25.0).ssi for _, r in runs.values()]
    assert abs(ssi[0] - ssi[1]) < 1e-3                                       # the flow bought nothing
    for _, r in runs.values():
        m = compute_metrics(r.plant, window_start=25.0)
        assert m.ssi < 0.05 and abs(m.mean_bit_speed / TARGET - 1) < 0.03
    # issue 20: the output says why the flow left the driller's value, with the NMPC's own numbers: the cost
    # per second of 25 L/s in its objective (recomputed here from the rig: k q^2 + the tool's drop) and a lever
    # on the bit torque far below 1 %; nothing is reported for the speed reference, which stays at the target
    from studies.closed_loop_study import moved_inputs
    (moved,) = moved_inputs(full, c_full, params)
    assert moved["input"] == "flow" and moved["asked"] == 0.025
    assert moved["applied"] == pytest.approx(loop.rig.pump.minimum_flow, rel=1e-12)    # the hole-cleaning minimum
    q0, s = 0.025, c_full.settings
    pressure = loop.rig.pump.circulation_loss_coefficient * q0**2 + loop.tool.cycle(q0).pressure_drop
    assert f"costs {s.power_weight * q0 * pressure + s.flow_weight * q0:.3g} per second" in moved["reason"]
    lever = float(moved["reason"].split("by at most ")[1].split(" N m")[0])
    assert 0 <= lever < 0.01 * PARAMS.bit_torque(TARGET)
    assert moved["reason"].endswith("the flow's lever on the bit torque is below its cost")
    assert moved_inputs(held, c_speed, params) == []


def test_settings_are_named_documented_and_checked(torsion):
    doc = NMPCSettings.__doc__
    for f in dataclasses.fields(NMPCSettings):
        assert f"    {f.name} :" in doc, f"NMPCSettings.{f.name} is not documented"
    with pytest.raises(ValueError, match="horizon"):
        NMPCSettings(horizon=2.0)
    with pytest.raises(ValueError):
        NMPCSettings(solver="rti", hessian="exact")
    with pytest.raises(ValueError, match="0.05-0.1 s"):
        NMPCController(RTI).reset(torsion.context(controller_every=1))


@pytest.mark.skipif(not ca.has_nlpsol("fatrop"), reason="fatrop not available")
def test_fatrop_and_sqp_agree_with_ipopt_on_one_plan(torsion):
    """One plan from steady drilling with a speed error: fatrop and a converged SQP (HPIPM) match IPOPT."""
    ctx = torsion.context(controller_every=10)
    w, tw = 10.0, float(PARAMS.bit_torque(10.0)) / PARAMS["torsional_stiffness"]
    est = Estimate(0.0, ("top_drive_speed", "twist", "bit_speed", "rock_factor"), np.array([w, tw, w, 1.0]),
                   np.eye(4), 3)
    meas = Measurement(t=0.0, top_drive_speed=w, surface_torque=tw * PARAMS["torsional_stiffness"],
                       motor_torque=tw * PARAMS["torsional_stiffness"], flow=0.0, standpipe_pressure=0.0)
    plans = {}
    for solver in ("ipopt", "fatrop", "sqp"):
        c = NMPCController(NMPCSettings(solver=solver, time_budget=10.0, startup="none"))
        c.reset(ctx)
        cmd = c.step(0.0, meas, est)
        assert cmd.status == "ok", (solver, cmd.info)
        plans[solver] = c.plan["speed_reference"]
    assert np.max(np.abs(plans["fatrop"] - plans["ipopt"])) < 0.05
    assert np.max(np.abs(plans["sqp"] - plans["ipopt"])) < 0.05


def test_the_rti_step_is_sqpmethods_single_iteration(torsion):
    """The warm RTI step (controllers.mpc.RTIStep: one fused linearisation Function and the QP) takes the iterate
    ``sqpmethod`` takes with ``max_iter = 1`` -- at every warm step of a 4 s closed loop from rest (the start-up
    transient, where the plan moves most), compared on the same arguments.  Tolerance 1e-9 of the iterate's
    largest entry: both solve a QP of the same sparsity with the same HPIPM options; the linearisations differ
    only by rounding (the shooting map's Jacobian by the chain rule over RK4 substeps, not by AD through the
    unrolled map: 3e-16 relative), which the QP may amplify by its conditioning (measured: 4e-15)."""
    controller = NMPCController(RTI, drive_flow=False)
    diffs, commands = [], []

    def compare(step):
        def call(x0, p, lbx, ubx, lbg, ubg):
            out = step(x0, p, lbx, ubx, lbg, ubg)
            ref = controller.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            x_ref = np.asarray(ref["x"]).ravel()
            diffs.append(np.max(np.abs(out[2] - x_ref)) / max(1.0, np.max(np.abs(x_ref))))
            assert out[0] and out[1] == str(controller.solver.stats()["return_status"])
            iz = controller.ocp.iz[controller.delay_steps + 1, controller.pm.index("speed_reference")]
            commands.append((out[2][iz] - x_ref[iz]) * controller.ocp.xscale[iz])
            return out
        return call

    reset = controller.reset

    def spy_reset(context):
        reset(context)
        controller.rti_step = compare(controller.ocp.rti)
    controller.reset = spy_reset
    torsion.run(controller, 4.0, estimator=TRUTH, controller_every=10)
    assert len(diffs) >= 35 and max(diffs) <= 1e-9
    assert np.max(np.abs(commands)) <= 1e-9 * TARGET           # the speed reference sent [rad/s]


def test_the_budget_is_measured_on_the_chosen_clock(torsion):
    """A step that sleeps 0.15 s (beyond the 0.1 s budget) costs no CPU: on the default CPU clock it is no time-out,
    on the wall clock every such step is one; each step records its clock and its wall time, the summary the clock."""
    import time

    counts = {}
    for clock in ("cpu", "wall"):
        controller = NMPCController(dataclasses.replace(RTI, budget_clock=clock), drive_flow=False)
        reset = controller.reset

        def sleepy_reset(context, controller=controller, reset=reset):
            reset(context)
            step = controller.ocp.rti

            def call(*args):
                time.sleep(0.15)
                return step(*args)
            controller.rti_step = call
        controller.reset = sleepy_reset
        torsion.run(controller, 1.0, estimator=TRUTH, controller_every=10)
        warm = [r for r in controller.log[1:]]
        assert len(warm) >= 8 and all(r.clock == clock for r in controller.log)
        assert all(r.wall_time >= 0.15 for r in warm)
        counts[clock] = controller.fallback_reasons.get("time-out", 0)
        assert controller.summary()["budget_clock"] == clock and controller.summary()["time_budget_s"] == 0.1
    assert counts["cpu"] == 0                       # the sleeping steps cost microseconds of CPU
    assert counts["wall"] >= 8                      # every sleeping warm step is late on the wall
    with pytest.raises(ValueError, match="budget_clock"):
        NMPCSettings(budget_clock="gpu")


def test_without_a_compiler_the_rti_step_is_the_same(torsion, monkeypatch):
    """Without a C compiler RTIStep linearises with sqpmethod's own Jacobian (the mapped kernel would run in the
    virtual machine, slower): the same iterate at the warm steps of a 2 s closed loop (1e-9 of its largest entry,
    as the comparison with sqpmethod)."""
    import controllers.mpc as mpc

    controller = NMPCController(RTI, drive_flow=False)
    captured = []
    reset = controller.reset

    def spy_reset(context):
        reset(context)
        step = controller.ocp.rti

        def call(*args):
            captured.append([np.array(a, copy=True) for a in args])
            return step(*args)
        controller.rti_step = call
    controller.reset = spy_reset
    torsion.run(controller, 2.0, estimator=TRUTH, controller_every=10)
    monkeypatch.setattr(mpc, "compiler_available", lambda: False)
    plain = mpc.RTIStep(controller.ocp, controller.solver, "hpipm", controller.ocp.qp_opts)
    assert len(captured) >= 15
    for args in captured:
        ref, out = controller.ocp.rti(*args)[2], plain(*args)[2]
        assert np.max(np.abs(out - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))
