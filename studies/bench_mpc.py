"""`stickslip bench mpc`: solve times of the NMPC (IPOPT, RTI), the linear MPC, the EKF and the MHE, and the
same OCP in do-mpc, measured side by side in one run (a benchmark, not a test).

Problem: the torsional plant (torque-driven top drive, the drive's stiff speed loop) at the paper's severe
case, 220 kN at 12.57 rad/s from rest; the MPCs at 0.1 s with a 4 s horizon (N = 40), the truth state.

* ``nmpc_ipopt_*`` / ``nmpc_rti_*``: ``nmpc-speed`` (:class:`controllers.mpc.NMPCController`) in the
  closed loop: the controller's wall time per step (its solve, the warm start and the bookkeeping).
  ``design_model``: the prediction model timed (its name, its states and the OCP's augmented states).
* ``nmpc_rti_sqpmethod_*``: the same RTI with each warm step taken by CasADi's ``sqpmethod`` (one
  iteration) instead of :class:`controllers.mpc.RTIStep` (the same iterate), run in the same process
  right after; ``rti_step_speedup`` the ratio of the medians (``rti_step_cpu_speedup`` of the CPU
  times).  ``*_cpu_median_ms``: the process's CPU time per controller step, which the other jobs of a
  shared machine do not lengthen as they do the wall time.  ``load_average``: the machine's 1-min load
  at the start and the end (2 cores shared: times under load are longer than alone).
* ``rti_breakdown``: where one warm RTI step's CPU time goes (medians over the RTI run's steps, ms):
  ``step`` (the controller's whole step), ``rti_step`` (:class:`controllers.mpc.RTIStep`), within it
  ``linearisation`` and ``qp`` (HPIPM; ``qp_iterations``), and around it ``bounds``, ``warm_start`` (the
  roll-out), ``multipliers`` (their shift) and ``rest`` (the step minus all these: mirrors of the rig's
  limiters, targets, the log).  ``linearisation`` and ``qp`` are re-timed after the run on the very arguments
  of its warm steps, beside ``linearisation_jac_fg``: the same linearisation by ``sqpmethod``'s own functions
  (``nlp_jac_fg`` and ``nlp_hess_l``, what RTIStep called before); ``linearisation_speedup`` their ratio.
* ``controller_errors`` / ``fallback_reasons`` / ``budget_clock``: per NMPC run (check them before a time).
* ``lmpc_median_ms``: :class:`controllers.linear_mpc.LinearMPC` (OSQP) per step.
* ``ekf_median_us`` / ``mhe_median_ms``: one EKF update / one MHE solve beside the SoftSpeed-like PI.
* ``do_mpc_median_ms``: do-mpc (an optional extra: ``pip install -e ".[bench]"``) on the same OCP: the
  NMPC's own prediction model (its discrete shooting map, RK4 with the same substeps, as a do-mpc
  ``discrete`` model), the same horizon and step, the same speed-channel cost terms and weights (bit-speed
  tracking, the stick-slip term, top-drive tracking, the reference-rate penalty, the terminal weight),
  the driller's window on the reference, its rate limit and the soft bit-speed floor, IPOPT.  It is timed
  at the very states of the RTI run's closed loop, warm-started from its own previous step, so both
  solve the same sequence of problems.  Skipped with a note when do-mpc is not installed.
* ``speedup_vs_do_mpc``: do-mpc's median over the RTI's; ``ipopt_speedup_vs_do_mpc`` over IPOPT's.

Targets (issue 8): RTI median <= 3 ms and max <= 20 ms at N >= 40; >= 3x faster than do-mpc; OSQP
linear MPC <= 0.3 ms.
"""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np

__all__ = ["run", "format_report"]


def _ms(a) -> dict:
    a = np.asarray(a, float) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(np.max(a))}


def _controller_times(result) -> np.ndarray:
    t = result.controller_time
    return t[np.isfinite(t)][1:]          # the first step builds and warms up: left out


def run(duration: float = 30.0) -> dict:
    from controllers.baselines import make_baseline
    from controllers.estimation import EKF, MHE
    from controllers.linear_mpc import LinearMPC
    from controllers.mpc import NMPCController, NMPCSettings
    from toolbox.closed_loop import TRUTH, ClosedLoop
    from toolbox.model import ModelConfig
    from toolbox.parameters import seed001

    params = seed001()
    loop = ClosedLoop(ModelConfig(coupling="none", top_drive="torque"), params)
    report: dict = {"duration_s": duration, "horizon_s": 4.0, "mpc_step_s": 0.1, "N": 40,
                    "load_average": [os.getloadavg()[0]]}
    runs = {}
    for solver, label in (("ipopt", "ipopt"), ("rti", "rti"), ("rti", "rti_sqpmethod")):
        c = NMPCController(NMPCSettings(solver=solver), drive_flow=False)
        cpu = _cpu_times(c)
        parts = _part_times(c) if label == "rti" else None
        with _sqpmethod_steps(c, label == "rti_sqpmethod"):
            r = loop.run(c, duration, estimator=TRUTH, controller_every=10)
        runs[label] = (c, r)
        report[f"nmpc_{label}_controller_errors"] = int(r.meta["counters"]["controller_errors"])
        report[f"nmpc_{label}_fallback_reasons"] = dict(c.fallback_reasons)
        report["budget_clock"] = c.settings.budget_clock
        if parts is not None:
            report["rti_breakdown"] = _breakdown(c, cpu, parts)
        t = _ms(_controller_times(r))
        report[f"nmpc_{label}_median_ms"] = t["median"]
        report[f"nmpc_{label}_p99_ms"] = t["p99"]
        report[f"nmpc_{label}_max_ms"] = t["max"]
        report[f"nmpc_{label}_cpu_median_ms"] = _ms(cpu[1:])["median"]
        report[f"nmpc_{label}_fallbacks"] = int(np.sum(r.controller_status == 1))
    c = runs["rti"][0]
    report["design_model"] = {"name": c.pm.model.name, "states": list(c.pm.model.state_names),
                              "n_states": len(c.pm.model.state_names), "n_augmented": int(c.pm.nz),
                              "substeps": int(c.substeps), "nlp_variables": int(c.ocp.nx)}
    report["rti_step_speedup"] = report["nmpc_rti_sqpmethod_median_ms"] / report["nmpc_rti_median_ms"]
    report["rti_step_cpu_speedup"] = report["nmpc_rti_sqpmethod_cpu_median_ms"] / report["nmpc_rti_cpu_median_ms"]
    r = loop.run(LinearMPC(params), duration, controller_every=10)
    report["lmpc_median_ms"] = _ms(_controller_times(r))["median"]
    from studies.bench_closed_loop import TimedEstimator
    ekf = TimedEstimator(EKF())
    loop.run(make_baseline("softspeed", params), duration, estimator=ekf)
    report["ekf_median_us"] = float(np.median(ekf.times[1:]) * 1e6)
    mhe = MHE()
    loop.run(make_baseline("softspeed", params), duration, estimator=mhe)
    report["mhe_median_ms"] = float(np.median(mhe.solve_times) * 1e3) if mhe.solve_times else None
    try:
        import do_mpc  # noqa: F401
    except ModuleNotFoundError:
        report.update(do_mpc_median_ms=None, speedup_vs_do_mpc=None,
                      do_mpc="do-mpc is not installed: pip install -e \".[bench]\" to compare")
        return _targets(report)
    c_rti, r_rti = runs["rti"]
    states = _states_at_steps(c_rti, r_rti)
    times, moves = _time_do_mpc(c_rti, params, states)
    report["do_mpc_median_ms"] = _ms(times)["median"]
    report["do_mpc_max_ms"] = _ms(times)["max"]
    report["speedup_vs_do_mpc"] = report["do_mpc_median_ms"] / report["nmpc_rti_median_ms"]
    report["ipopt_speedup_vs_do_mpc"] = report["do_mpc_median_ms"] / report["nmpc_ipopt_median_ms"]
    report["do_mpc_version"] = do_mpc.__version__
    return _targets(report)


def _part_times(controller) -> dict:
    """The CPU time [s] of each call of the controller's step parts (bounds, roll-out, multipliers, the RTI step),
    and the arguments of its warm RTI steps, filled during the run."""
    parts: dict = {"bounds": [], "warm_start": [], "multipliers": [], "rti_step": [], "args": []}

    def timed(fn, key):
        def call(*args, **kwargs):
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                parts[key].append(time.process_time() - c0)
        return call
    for name, key in (("_bounds", "bounds"), ("_initial_guess", "warm_start"), ("_shifted_multipliers", "multipliers")):
        setattr(controller, name, timed(getattr(controller, name), key))
    reset = controller.reset

    def reset_with_timed_step(context):
        reset(context)
        step = controller.ocp.rti
        timed_step = timed(step, "rti_step")

        def call(*args):
            parts["args"].append([np.array(a, copy=True) for a in args])
            return timed_step(*args)
        controller.rti_step = call
    controller.reset = reset_with_timed_step
    return parts


def _breakdown(controller, cpu: list, parts: dict) -> dict:
    """Medians [ms] of the step's parts (module notes); the linearisation and the QP re-timed on the warm steps'
    arguments, with ``sqpmethod``'s functions beside the RTIStep's linearisation."""
    import casadi as ca
    rti = controller.ocp.rti
    jac_fg = controller.solver.get_function("nlp_jac_fg")
    hess_l = controller.solver.get_function("nlp_hess_l")
    zeros = ca.DM.zeros(controller.ocp.g.numel())
    timings: dict = {"linearisation": [], "linearisation_jac_fg": [], "qp": []}
    iterations = []
    for x0, p, lbx, ubx, lbg, ubg in parts["args"][1:]:
        c0 = time.process_time()
        g, jac, grad, hess = (a.copy() for a in rti._linearise(x0, p))
        c1 = time.process_time()
        jac_fg(x0, p), hess_l(x0, p, 1.0, zeros)
        c2 = time.process_time()
        rti.qp(h=ca.DM(rti._sparsity["hess"], hess), g=grad, a=ca.DM(rti._sparsity["jac_g"], jac), lba=lbg - g,
               uba=ubg - g, lbx=lbx - x0, ubx=ubx - x0)
        c3 = time.process_time()
        timings["linearisation"].append(c1 - c0)
        timings["linearisation_jac_fg"].append(c2 - c1)
        timings["qp"].append(c3 - c2)
        iterations.append(rti.qp.stats().get("iter_count", -1))
    out = {k: 1e3 * float(np.median(v[1:])) for k, v in parts.items() if k != "args"}
    out.update({k: 1e3 * float(np.median(v)) for k, v in timings.items()})
    out["step"] = 1e3 * float(np.median(cpu[2:]))
    out["rest"] = out["step"] - sum(out[k] for k in ("rti_step", "bounds", "warm_start", "multipliers"))
    out["qp_iterations"] = float(np.median(iterations))
    out["linearisation_speedup"] = out["linearisation_jac_fg"] / out["linearisation"]
    out["steps"] = len(parts["args"]) - 1
    return out


def _cpu_times(controller) -> list:
    """The process's CPU time of each ``step`` of ``controller`` [s], filled during the run: on a shared machine
    the wall time also counts the other jobs' turns, the CPU time only this step's work."""
    times, step = [], controller.step

    def timed(*args, **kwargs):
        c0 = time.process_time()
        try:
            return step(*args, **kwargs)
        finally:
            times.append(time.process_time() - c0)
    controller.step = timed
    return times


@contextlib.contextmanager
def _sqpmethod_steps(controller, on: bool):
    """With ``on``: the controller's warm RTI steps taken by ``sqpmethod`` (its OCP's RTIStep set aside: the OCP is
    cached per process, so it is put back afterwards)."""
    if not on:
        yield
        return
    reset, held = controller.reset, []

    def reset_without_step(context):
        reset(context)
        held.append((controller.ocp, getattr(controller.ocp, "rti", None)))
        controller.ocp.rti = None
    controller.reset = reset_without_step
    try:
        yield
    finally:
        for ocp, step in held:
            ocp.rti = step


def _targets(report: dict) -> dict:
    report["load_average"].append(os.getloadavg()[0])
    report["targets"] = {"nmpc_rti_median_ms": 3.0, "nmpc_rti_max_ms": 20.0, "speedup_vs_do_mpc": 3.0,
                         "lmpc_median_ms": 0.3, "ekf_median_us": 50.0, "mhe_median_ms": 5.0}
    return report


def _states_at_steps(controller, result) -> list[np.ndarray]:
    """The NMPC's augmented state z = [x; r; q] at each controller step of a closed-loop run (truth)."""
    names = controller.pm.model.state_names
    steps = np.flatnonzero(np.isfinite(result.controller_time))[1:]
    ref = result["applied.speed_reference"]
    out = []
    for k in steps:
        x = []
        for n in names:
            if n == "speed_loop_integral":
                # the drive's loop integral: motor torque minus kp times the speed error it acted on
                kp = result.plant.parameters["speed_loop_gain"]
                x.append(result["applied.motor_torque"][k - 1] - kp * (ref[k - 1] - result["top_drive_speed"][k]))
            else:
                x.append(result[n][k])
        out.append(np.array(x + [ref[k - 1], result["applied.flow"][k - 1]], float))
    return out


def _time_do_mpc(controller, params, states) -> tuple[np.ndarray, list]:
    """do-mpc on the NMPC's prediction model and cost (module notes), timed at ``states``."""
    import do_mpc
    s = controller.settings
    pm = controller.pm
    Ts, N = controller.Ts, controller.N
    F = pm.shooting_function(Ts, controller.substeps, hold_excess=s.hold_excess)
    p_num = controller.p_model
    model = do_mpc.model.Model("discrete")
    z = model.set_variable("_x", "z", shape=(pm.nz, 1))
    v = model.set_variable("_u", "v", shape=(2, 1))
    model.set_rhs("z", F(z, v, p_num))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = Ts
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    i_bit, i_td = pm.model.state_index("bit_speed"), pm.model.state_index("top_drive_speed")
    target = params["surface_speed"]
    bit, td = model.x["z", i_bit], model.x["z", i_td]
    lterm = (s.tracking_weight * (bit - target) ** 2 + s.stick_slip_weight * (bit - td) ** 2
             + s.top_drive_tracking_weight * (td - target) ** 2 + s.reference_rate_weight * model.u["v", 0] ** 2)
    mterm = s.terminal_weight * (bit - target) ** 2
    mpc.set_objective(lterm=Ts * lterm, mterm=mterm)
    mpc.set_rterm(v=np.zeros((2, 1)))
    lo, hi = s.speed_window
    mpc.bounds["lower", "_x", "z"] = np.r_[np.full(pm.nx, -np.inf), lo, -np.inf]
    mpc.bounds["upper", "_x", "z"] = np.r_[np.full(pm.nx, np.inf), hi, np.inf]
    rate = controller._ctx.rig.drive.speed_reference_rate_limit
    mpc.bounds["lower", "_u", "v"] = np.array([-rate, 0.0])
    mpc.bounds["upper", "_u", "v"] = np.array([rate, 0.0])
    mpc.set_nl_cons("floor", s.bit_speed_floor - bit, ub=0.0, soft_constraint=True,
                    penalty_term_cons=s.floor_penalty)
    mpc.setup()
    z0 = states[0].reshape(-1, 1)
    mpc.x0 = z0
    mpc.set_initial_guess()
    mpc.make_step(z0)                       # warm-up (builds the solver's workspace)
    times, moves = [], []
    for zk in states:
        t0 = time.perf_counter()
        u = mpc.make_step(zk.reshape(-1, 1))
        times.append(time.perf_counter() - t0)
        moves.append(float(u[0, 0]))
    return np.asarray(times), moves


def format_report(r: dict) -> str:
    dm = r["design_model"]
    load = ", ".join(f"{x:.1f}" for x in r["load_average"])
    lines = [f"stickslip bench mpc: torsional severe case, truth state, N = {r['N']} x {r['mpc_step_s']:g} s, "
             f"{r['duration_s']:g} s closed loops (per-step wall time; 1-min load average {load} at start, end)",
             f"  design model timed: {dm['name']} ({dm['n_states']} states: {', '.join(dm['states'])}; "
             f"{dm['n_augmented']} with the reference and the flow), RK4 x {dm['substeps']} per interval, "
             f"{dm['nlp_variables']} NLP variables"]
    for solver, label in (("ipopt", "ipopt"), ("rti", "rti"), ("rti_sqpmethod", "rti via sqpmethod")):
        lines.append(f"  NMPC {label:<17} median {r[f'nmpc_{solver}_median_ms']:.2f} ms, p99 "
                     f"{r[f'nmpc_{solver}_p99_ms']:.2f}, max {r[f'nmpc_{solver}_max_ms']:.2f} ms "
                     f"(CPU median {r[f'nmpc_{solver}_cpu_median_ms']:.2f} ms), {r[f'nmpc_{solver}_fallbacks']} fallbacks"
                     + ("   (targets: median <= 3 ms, max <= 20 ms)" if solver == "rti" else ""))
    lines.append(f"  RTI via RTIStep against sqpmethod's single iteration: {r['rti_step_speedup']:.2f}x less wall time "
                 f"per step, {r['rti_step_cpu_speedup']:.2f}x less CPU")
    errors = ", ".join(f"{s} {r[f'nmpc_{s}_controller_errors']}" for s in ("ipopt", "rti", "rti_sqpmethod"))
    reasons = "; ".join(f"{s}: {r[f'nmpc_{s}_fallback_reasons'] or 'none'}" for s in ("ipopt", "rti", "rti_sqpmethod"))
    lines.append(f"  controller errors: {errors}; fallback reasons: {reasons}; budget clock: {r['budget_clock']}")
    b = r.get("rti_breakdown")
    if b:
        lines.append(f"  one warm RTI step, CPU medians over {b['steps']} steps: whole step {b['step']:.2f} ms = RTIStep "
                     f"{b['rti_step']:.2f} (linearisation {b['linearisation']:.2f} + HPIPM QP {b['qp']:.2f}, "
                     f"{b['qp_iterations']:.0f} iterations) + bounds {b['bounds']:.2f} + roll-out warm start "
                     f"{b['warm_start']:.2f} + multipliers {b['multipliers']:.2f} + rest {b['rest']:.2f}")
        lines.append(f"  the linearisation by sqpmethod's nlp_jac_fg + nlp_hess_l on the same points: "
                     f"{b['linearisation_jac_fg']:.2f} ms ({b['linearisation_speedup']:.1f}x the fused one's time)")
    lines.append(f"  linear MPC (OSQP)  median {r['lmpc_median_ms']:.3f} ms   (target <= 0.3 ms)")
    lines.append(f"  EKF update         median {r['ekf_median_us']:.1f} us   (target <= 50 us)")
    if r.get("mhe_median_ms") is not None:
        lines.append(f"  MHE solve          median {r['mhe_median_ms']:.2f} ms   (target <= 5 ms)")
    if r.get("do_mpc_median_ms") is None:
        lines.append(f"  do-mpc: {r.get('do_mpc', 'not run')}")
    else:
        lines.append(f"  do-mpc {r['do_mpc_version']} (same OCP, IPOPT)  median {r['do_mpc_median_ms']:.2f} ms, "
                     f"max {r['do_mpc_max_ms']:.2f} ms")
        lines.append(f"  speed-up of the RTI over do-mpc   {r['speedup_vs_do_mpc']:.1f}x   (target >= 3x); "
                     f"of our IPOPT: {r['ipopt_speedup_vs_do_mpc']:.2f}x")
    return "\n".join(lines)
