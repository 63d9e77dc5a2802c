"""`stickslip bench closed-loop`: wall times of the closed loop, measured side by side in one run.

A benchmark, not a test: the machine is shared and noisy, so every figure is the best of
``repeats`` runs, and the ratios compare runs made one after the other in the same process.

* ``closed_loop_pi_s``: the torsional plant (torque-driven top drive) with the SoftSpeed-like PI at
  100 Hz, 100 s, sensors, telemetry and logging included.
* ``open_loop_grid_s``: the same plant with a constant motor torque integrated by
  :class:`toolbox.simulation.Simulator` on the same 10 ms output grid (one CVODES call per 10 s).
* ``open_loop_stepped_s``: the same, advanced sample by sample with ``make_step`` (the runner's
  plant stepping alone, without sensors, controller or logs).
* ``ekf_update_us`` / ``mhe_step_ms``: median (and p99, max) time of one EKF update, and of one MHE
  solve (it solves every few drive samples and propagates its EKF in between), inside a closed-loop run.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["run", "format_report", "TimedEstimator"]


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


class TimedEstimator:
    """Wraps an estimator and records the wall time of every update."""

    def __init__(self, inner):
        self.inner, self.name, self.times = inner, inner.name, []

    def reset(self, context):
        self.times = []
        self.inner.reset(context)

    def update(self, t, measurement):
        t0 = time.perf_counter()
        est = self.inner.update(t, measurement)
        self.times.append(time.perf_counter() - t0)
        return est


def run(duration: float = 100.0, repeats: int = 3) -> dict:
    from controllers.baselines import make_baseline
    from toolbox.closed_loop import ClosedLoop
    from toolbox.model import ModelConfig
    from toolbox.parameters import seed001
    from toolbox.simulation import Simulator

    params = seed001()
    config = ModelConfig(coupling="none", top_drive="torque")
    loop = ClosedLoop(config, params)
    controller = make_baseline("softspeed", params)
    loop.run(controller, 1.0)  # warm-up
    closed = _best(lambda: loop.run(controller, duration), repeats)

    sim = Simulator(loop.model, dt=loop.sample_time)
    torque = float(params.bit_torque(params["surface_speed"]))
    sim.run(params, 1.0, input_signal=np.array([torque]))
    grid = _best(lambda: sim.run(params, duration, input_signal=np.array([torque])), repeats)

    pvec = loop.model.parameter_vector(params)
    u = np.array([torque])
    n = int(round(duration / loop.sample_time))

    def stepped():
        x = loop.model.rest_state()
        for _ in range(n):
            x = loop.simulator.make_step(x, u, pvec)

    stepped_s = _best(stepped, repeats)
    report = {"duration_s": duration, "drive_sample_time_s": loop.sample_time, "closed_loop_pi_s": closed,
              "open_loop_grid_s": grid, "open_loop_stepped_s": stepped_s, "ratio_closed_to_open_grid": closed / grid,
              "ratio_closed_to_open_stepped": closed / stepped_s,
              "targets": {"closed_loop_pi_s": 1.0, "ratio_closed_to_open_grid": 3.0}}
    report["coupled"] = _coupled(min(duration, 30.0), repeats)
    from studies.closed_loop_study import estimator_names, make_estimator
    names = [n for n in estimator_names() if n not in ("none", "truth")]
    if not names:
        report["estimators"] = "controllers.estimation is not built yet"
        return report
    for name in names:
        timed = TimedEstimator(make_estimator(name))
        loop.run(controller, min(duration, 30.0), estimator=timed)
        ts = np.asarray(timed.times[1:])
        solves = getattr(timed.inner, "solve_times", None)
        if name == "mhe" and solves:
            # The MHE solves every few samples and propagates its EKF in between: time its solves.
            ts = np.asarray(solves)
            report["mhe_update_median_us"] = float(np.median(np.asarray(timed.times[1:])) * 1e6)
        key = "ekf_update_us" if name == "ekf" else f"{name}_step_ms"
        scale = 1e6 if name == "ekf" else 1e3
        report[key] = float(np.median(ts) * scale)
        report[key.replace("_us", "_p99_us").replace("_ms", "_p99_ms")] = float(np.percentile(ts, 99) * scale)
        report[key.replace("_us", "_max_us").replace("_ms", "_max_ms")] = float(np.max(ts) * scale)
    report["targets"].update({"ekf_update_us": 50.0, "mhe_step_ms": 5.0})
    return report


def _coupled(duration: float, repeats: int) -> dict:
    """The closed loop on the two-way plant (case 3, stiff PI: stick-slip and rolling whirl) on each solver."""
    from controllers.baselines import make_baseline
    from toolbox.closed_loop import ClosedLoop
    from toolbox.model import ModelConfig
    from toolbox.parameters import seed001
    from toolbox.radau import compiler_available
    from toolbox.simulation import Simulator

    params = seed001().replace(wob=220e3, surface_speed=12.57)
    loop = ClosedLoop(ModelConfig(coupling="two-way", top_drive="torque"), params)
    controller = make_baseline("stiff-pi", params)
    out = {"case": "two-way, 220 kN @ 12.57 rad/s, stiff PI", "duration_s": duration, "wall_s": {}}
    for solver in ("cvodes", "radau") if compiler_available() else ("cvodes",):
        loop.simulator = Simulator(loop.model, dt=loop.sample_time, solver=solver)
        loop.run(controller, 0.5)  # warm-up (loads the compiled library)
        out["wall_s"][solver] = _best(lambda: loop.run(controller, duration), min(repeats, 2))
    if "radau" in out["wall_s"]:
        out["cvodes_over_radau"] = out["wall_s"]["cvodes"] / out["wall_s"]["radau"]
    return out


def format_report(report: dict) -> str:
    lines = [f"stickslip bench closed-loop: torsional plant, SoftSpeed-like PI at {1 / report['drive_sample_time_s']:g} Hz, "
             f"{report['duration_s']:g} s simulated (best of the repeats)",
             f"  closed loop (sensors, controller, logs)   {report['closed_loop_pi_s']:.3f} s   (target <= 1 s)",
             f"  open loop, one CVODES call per 10 s       {report['open_loop_grid_s']:.3f} s",
             f"  open loop, stepped sample by sample       {report['open_loop_stepped_s']:.3f} s",
             f"  ratio closed / open (grid)                {report['ratio_closed_to_open_grid']:.1f}x  (target <= 3x)",
             f"  ratio closed / open (stepped)             {report['ratio_closed_to_open_stepped']:.2f}x"]
    c = report.get("coupled")
    if c:
        walls = ", ".join(f"{k} {v:.2f} s" for k, v in c["wall_s"].items())
        ratio = f" (radau {c['cvodes_over_radau']:.1f}x faster)" if "cvodes_over_radau" in c else ""
        lines.append(f"  closed loop on the coupled plant, {c['case']}, {c['duration_s']:g} s: {walls}{ratio}")
    if isinstance(report.get("estimators"), str):
        lines.append(f"  estimators: {report['estimators']}")
    for key, unit, target in (("ekf_update_us", "us", 50.0), ("mhe_step_ms", "ms", 5.0)):
        if key in report:
            p99 = report[key.replace(f"_{unit}", f"_p99_{unit}")]
            mx = report[key.replace(f"_{unit}", f"_max_{unit}")]
            lines.append(f"  {key:<40}  median {report[key]:.3g} {unit}, p99 {p99:.3g}, max {mx:.3g}  "
                         f"(target median <= {target:g} {unit})")
    return "\n".join(lines)
