"""One closed-loop case: build the plant and its rig, pick the controller and estimator by name, run, report.

A sweep (benchmark, envelope, tool sizing) is a list of :class:`ClosedLoopCase` and the one function
:func:`run_case`; the command line (``stickslip closed-loop``) runs a single case.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controllers.speed_advisor import choose_setpoint, safe_intervals
from toolbox.design_basis import DesignBasis, nominal_basis
from toolbox.closed_loop import TRUTH, ClosedLoop, ClosedLoopResult, ParameterEvent
from toolbox.metrics import closed_loop_metrics
from toolbox.model import ModelConfig
from toolbox.parameters import PlantParameters, seed001
from toolbox.rig import RigParameters
from toolbox.serialization import jsonable

from .user_objects import display_name, is_import_path, make_user_controller, make_user_estimator

__all__ = ["ClosedLoopCase", "CaseOutcome", "run_case", "declared_models", "model_report",
           "strategy_case", "window_case", "window_grid",
           "slow_view", "make_controller", "make_estimator",
           "make_tool", "controller_names", "estimator_names", "write_outputs", "plot_closed_loop",
           "format_summary"]

BASELINE_NAMES = ("stiff-pi", "softspeed", "ztorque", "oscillator-only", "softspeed-pendulum", "ztorque-pendulum")
#: Baselines told the speed window: the speed advisor picks the set point they track (issue 16).
WINDOW_SUFFIX = "+window"
WINDOW_BASELINES = ("softspeed+window", "stiff-pi+window")
#: Half-width of the band a ``+window`` baseline takes without ``rpm_window`` [rpm].
DEFAULT_BAND_RPM = 30.0
LINEAR_MPC_NAMES = ("lmpc",)
NMPC_NAMES = ("nmpc", "nmpc-speed")
#: The MPCs' defaults on the command line: the real-time iteration, a 4 s horizon, a 0.1 s step.
MPC_DEFAULTS = {"solver": "rti", "horizon": 4.0, "mpc_step": 0.1}


def _optional(module: str):
    """The module if it imports, else None (a controller family not built yet)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            return None
        raise


def controller_names() -> tuple[str, ...]:
    """Every controller the toolbox can build by name."""
    mpc = _optional("controllers.mpc")
    return BASELINE_NAMES + LINEAR_MPC_NAMES + (NMPC_NAMES if mpc is not None else ()) + WINDOW_BASELINES


_ESTIMATOR_CLASSES = {"ekf": "EKF", "mhe": "MHE"}


def _estimator_classes() -> dict:
    est = _optional("controllers.estimation")
    if est is None:
        return {}
    return {name: getattr(est, cls) for name, cls in _ESTIMATOR_CLASSES.items() if hasattr(est, cls)}


def estimator_names() -> tuple[str, ...]:
    return ("none", "truth") + tuple(_estimator_classes())


@dataclass(frozen=True)
class ClosedLoopCase:
    """Everything that defines one closed-loop run (plain data: a sweep is a list of these).

    Attributes
    ----------
    controller, estimator : str
        Names (:func:`controller_names`, :func:`estimator_names`).
    params : PlantParameters
        The plant at ``t = 0``; ``surface_speed`` is the driller's target, ``flow_rate`` the flow set point.
    design_params : PlantParameters or None
        The operating point the controller is tuned at (default: ``params``).
    rig : RigParameters
    coupling, bit_rock, string_elements : plant structure
    string : toolbox.drillstring.FieldString or None
        The field string of the plant (docs/field-plant.md); its elements replace ``string_elements``.
        The controllers are tuned on the pendulum of ``design_params`` (their design basis), never on
        the string itself.
    flow : float or None
        Constant flow [m^3/s]; adds the bit below the oscillator.  ``None``: no oscillator.
    oscillator : {"off", "pulses", "averaged"}
    tool_scale : float
    duration : float [s]
    seed : int
    controller_every : int or None
        Drive samples per controller step; ``None``: the controller's own ``sample_time`` (MPC), else 1.
    computation_delay : int
    events : tuple of ParameterEvent
    faults : tuple of toolbox.rig.SensorFault
    speed_setpoint : float, callable or None
    controller_options : dict
        Keyword options for the controller's factory (e.g. an MPC's horizon).
    label : str
    estimator_options : dict
        Keyword options for the estimator's factory.
    schedule : toolbox.sequence.Schedule or None
        An operating sequence (set points, weight on bit, pumps); ``params`` stays the operating point
        (the controllers' nominal parameters), the schedule sets the weight on bit from ``t = 0``.
    design_string : toolbox.drillstring.FieldString or None
        The string description the designers hold (their nominal drawing of the string); ``None``: the
        plant's ``string``.  The controllers receive it in ``ControlContext.design``, never the plant's elements.
    rpm_window : (float, float) or None
        The driller's permitted band [rpm] around the target (issue 16).  The NMPC and the ``NAME+window``
        baselines pick their set point in it from the speed window (:mod:`studies.window`); the other
        controllers track the target.  ``None``: the NMPC tracks the target; a ``+window`` baseline takes the
        target +- 30 rpm.
    draw : toolbox.uncertainty.TruthDraw or None
        Set when ``params`` and ``string`` are a draw of the uncertain truth (:func:`with_draw`): the plant
        integrates them, the controllers keep ``nominal_params`` and ``design_string``.
    nominal_params : PlantParameters or None
        The nominal parameters the draw was made around (the design basis'); ``None``: ``params`` is nominal.
    """

    controller: str
    estimator: str = "none"
    params: PlantParameters = field(default_factory=seed001)
    design_params: PlantParameters | None = None
    rig: RigParameters = field(default_factory=RigParameters)
    coupling: str = "one-way"
    bit_rock: str = "tucker-wang"
    string_elements: int = 1
    string: Any = None
    flow: float | None = None
    oscillator: str = "off"
    tool_scale: float = 1.0
    duration: float = 100.0
    seed: int = 0
    controller_every: int | None = None
    computation_delay: int = 1
    events: tuple = ()
    faults: tuple = ()
    speed_setpoint: Any = None
    controller_options: dict = field(default_factory=dict)
    label: str = ""
    estimator_options: dict = field(default_factory=dict)
    schedule: Any = None
    rpm_window: tuple | None = None
    design_string: Any = None
    draw: Any = None
    nominal_params: PlantParameters | None = None

    def design_basis(self, design: PlantParameters) -> DesignBasis:
        """The design basis of this case at the design operating point ``design``: the ``design_string`` when
        given (a field basis when the plant is a field string: a draw's nominal string), else
        :func:`toolbox.design_basis.nominal_basis` (a field plant's nominal string; for a lumped plant the seed-001
        string in handbook steel, never the truth's lumped values)."""
        if self.design_string is not None:
            basis = DesignBasis(design, self.design_string, f"the case's design string '{self.design_string.name}'",
                                field=self.string is not None)
        else:
            basis = nominal_basis(design, self.string)
        if self.draw is not None:
            basis = dataclasses.replace(basis, source=basis.source + f" (the plant is draw {self.draw.index} of seed "
                                        f"{self.draw.seed} of the uncertain truth)")
        return basis

    def nominal(self) -> PlantParameters:
        """The nominal parameters: ``params`` unless they are a draw of the uncertain truth."""
        return self.params if self.nominal_params is None else self.nominal_params

    def undrawn(self) -> "ClosedLoopCase":
        """The same case on the nominal plant (itself when it is not a draw)."""
        if self.draw is None:
            return self
        return dataclasses.replace(self, params=self.nominal_params, string=self.design_string, draw=None,
                                   nominal_params=None)

    def config(self) -> ModelConfig:
        oscillator = self.oscillator if self.flow is not None else "off"
        return ModelConfig(coupling=self.coupling, bit_rock=self.bit_rock, string_elements=self.string_elements,
                           top_drive="torque", bit_dof=oscillator == "pulses", oscillator=oscillator, string=self.string)


@dataclass(frozen=True)
class CaseOutcome:
    """A run and its KPIs; ``setpoint`` (shape (n,), [rad/s]) is the set point the strategy held when it chose
    its own speed (a speed window), else ``None`` (the driller's target, ``result.setpoint``)."""

    case: ClosedLoopCase
    result: ClosedLoopResult
    summary: dict
    controller_name: str
    model_name: str
    setpoint: np.ndarray | None = None


def make_tool(scale: float = 1.0):
    from toolbox.oscillator import seed000
    tool = seed000()
    if scale != 1.0:
        from toolbox.averaged import ScaledTool
        tool = ScaledTool(tool, float(scale))
    return tool


def make_controller(name: str, params: PlantParameters, *, flow: float | None = None, string_elements: int = 1,
                    options: dict | None = None):
    """A controller by name (or the user's, by import path: :mod:`studies.user_objects`), tuned at ``params``."""
    options = dict(options or {})
    if is_import_path(name):
        return make_user_controller(name, params, options)
    if name in WINDOW_BASELINES:     # the baseline itself; run_case wraps it in the speed advisor
        name = name.removesuffix(WINDOW_SUFFIX)
    if name in BASELINE_NAMES:
        from controllers.baselines import make_baseline
        if options:
            raise ValueError(f"controller '{name}' takes no options (got {', '.join(options)})")
        return make_baseline(name, params, flow=flow, string_elements=string_elements)
    if name == "lmpc":
        from controllers.linear_mpc import LinearMPC, LinearMPCSettings
        solver = options.pop("solver", "osqp")
        if solver != "osqp":
            raise ValueError(f"lmpc solves its QP with OSQP; --solver {solver} is for the NMPC")
        if "mpc_step" in options:
            options["sample_time"] = options.pop("mpc_step")
        return LinearMPC(params, LinearMPCSettings(**options))
    if name in NMPC_NAMES and _optional("controllers.mpc") is not None:
        from controllers.mpc import NMPCController, NMPCSettings
        opts = {**MPC_DEFAULTS, **options}
        step = float(opts.pop("mpc_step"))
        if not (math.isfinite(step) and 0.05 - 1e-12 <= step <= 0.1 + 1e-12):
            raise ValueError(f"--mpc-step {step:g} s: the NMPC's step must lie in [0.05, 0.1] s")
        if opts["horizon"] < 2 * step:
            raise ValueError(f"--horizon {opts['horizon']:g} s: must hold at least two steps of {step:g} s")
        if opts["solver"] not in ("ipopt", "rti", "sqp", "fatrop"):
            raise ValueError(f"--solver {opts['solver']!r}: must be one of ipopt, rti, sqp, fatrop")
        controller = NMPCController(NMPCSettings(**opts), drive_flow=name == "nmpc")
        controller.sample_time = step     # the runner's case builder reads it (controller_every)
        return controller
    raise ValueError(f"unknown controller '{name}' (known: {', '.join(controller_names())})")


def make_estimator(name: str, options: dict | None = None, params: PlantParameters | None = None):
    """An estimator by name (or the user's, by import path), ``None`` for "none"."""
    if is_import_path(name):
        return make_user_estimator(name, params, options)
    if name == "none":
        return None
    if name == "truth":
        return TRUTH
    classes = _estimator_classes()
    if name in classes:
        return classes[name](**(options or {}))
    raise ValueError(f"unknown estimator '{name}' (known: {', '.join(estimator_names())})")


def run_case(case: ClosedLoopCase, loop: ClosedLoop | None = None, progress: bool = False,
             window_workers: int | None = 1) -> CaseOutcome:
    """Run one case and compute its KPIs (:func:`toolbox.metrics.closed_loop_metrics`).

    ``progress`` shows a bar over simulated time on standard error (tqdm).  A case that chooses its speed
    (``rpm_window``, ``+window``) first reads or computes its speed window (:func:`studies.window.run_window`,
    on ``window_workers`` processes; cached) and judges the run against the set point it held.
    """
    start = time.perf_counter()
    params = case.params if case.flow is None else case.params.replace(flow_rate=case.flow)
    # The nominal plant (a draw of the truth keeps it for the controllers: their design, their speed window)
    nominal = case.nominal() if case.flow is None else case.nominal().replace(flow_rate=case.flow)
    tool = make_tool(case.tool_scale) if case.flow is not None else None
    if loop is None:
        loop = ClosedLoop(case.config(), params, rig=case.rig, tool=tool)
    window = _speed_window(case.undrawn(), nominal, window_workers)
    design = case.design_params or nominal
    if window is not None and case.design_params is None:
        # tuned at the set point it will hold, as each speed of its window was (the same run as the window's there)
        design = nominal.replace(surface_speed=choose_setpoint(window[0], *window[1:])[0] * math.pi / 30.0)
    # On a field string the controllers keep the pendulum of the design parameters: never the truth's elements.
    design_elements = 1 if case.string is not None else case.string_elements
    controller = make_controller(case.controller, design, flow=case.flow, string_elements=design_elements,
                                 options=case.controller_options)
    estimator = make_estimator(case.estimator, case.estimator_options, design)
    advisor = None if window is None else _speed_advisor(case, controller, design, window)
    if advisor is not None:
        controller = advisor
    every = case.controller_every
    if every is None:
        own = getattr(controller, "sample_time", None)
        every = 1 if own is None else int(round(own / loop.sample_time))
        if own is not None and abs(every * loop.sample_time - own) > 1e-9 * own:
            raise ValueError(f"controller '{case.controller}' samples at {own:g} s, not a multiple of the drive's "
                             f"{loop.sample_time:g} s")
    bar = None
    if progress:
        import sys

        from tqdm import tqdm
        bar = tqdm(total=round(case.duration), unit="s sim", desc=case.controller, file=sys.stderr, dynamic_ncols=True)
    result = loop.run(controller, case.duration, estimator=estimator, seed=case.seed,
                      progress=None if bar is None else (lambda t: bar.update(round(t) - bar.n)),
                      controller_every=every, computation_delay=case.computation_delay,
                      speed_setpoint=case.speed_setpoint, events=tuple(case.events), faults=tuple(case.faults),
                      schedule=case.schedule, design=case.design_basis(design))
    if bar is not None:
        bar.update(bar.total - bar.n)
        bar.close()
    setpoint = None if advisor is None else advisor.setpoint_trace(result.time)
    summary = closed_loop_metrics(result, setpoint=setpoint)
    summary.update(_speed_choice(case, advisor, summary.get("speed_setpoint_rpm")))
    slow = slow_view(result, case)
    if slow is not None:
        # Pulse-resolved plant: the stick-slip of the slow motion (bit speed averaged over one oscillator
        # cycle), without the impacts' millisecond dither that the 10 ms samples catch at random phases.
        m = closed_loop_metrics(slow, setpoint=setpoint)
        summary.update({"ssi_slow": m["ssi"], "stick_fraction_slow": m["stick_fraction"],
                        "stick_fraction_creep_slow": m["stick_fraction_creep"],
                        "min_bit_speed_slow": m["min_bit_speed"], "max_bit_speed_slow": m["max_bit_speed"]})
    summary["wall_time_s"] = time.perf_counter() - start
    summary["flow_lps"] = None if case.flow is None else case.flow * 1e3
    summary["controller"] = case.controller
    summary["estimator"] = case.estimator
    summary["moved_inputs"] = moved_inputs(result, controller, params, summary.get("window_start"))
    summary["estimator_diagnostics"] = estimator_diagnostics(estimator)
    # an NMPC's solve budget and the clock it is measured on (through the speed advisor that wraps it)
    budget = getattr(getattr(controller, "inner", controller), "time_budget", None)
    if isinstance(budget, dict):
        summary.update(budget)
    summary["design_model"], summary["plant_model"] = model_report(
        declared_models(controller, estimator), (case.config(), params), loop.model)
    ordered = {k: summary.get(k) for k in _KEY_ORDER}
    ordered.update({k: v for k, v in summary.items() if k not in ordered})
    return CaseOutcome(case, result, ordered, display_name(controller, case.controller), loop.model.name,
                       setpoint)


def estimator_diagnostics(estimator) -> dict | None:
    """The estimator's own account of the run (``summary()``: the MHE's failed solves by reason and its solve times,
    the EKF's gate), ``None`` for one without it; a user's summary that raises or is no dict is reported, not lost."""
    summary = getattr(estimator, "summary", None)
    if not callable(summary):
        return None
    try:
        out = summary()
    except Exception as err:  # the run's result is never lost to its diagnostics
        return {"error": f"{type(err).__name__}: {err}"}
    return out if isinstance(out, dict) else {"summary": str(out)}


def declared_models(controller, estimator, basis=None, bit_rock: str = "tucker-wang") -> dict:
    """The design models a strategy declares, by role (``controller``, ``estimator``): after a run, what each
    built at reset (``design_model``); with ``basis``, what each declares for it (:meth:`declare`), without a
    run.  A strategy that predicts with no model (the baselines, the truth) has no entry."""
    out = {}
    inner = getattr(controller, "inner", controller)        # the speed advisor wraps the controller
    for role, obj in (("controller", inner), ("estimator", estimator)):
        if basis is not None:
            declare = getattr(obj, "declare", None)
            dm = declare(basis, bit_rock) if callable(declare) else None
        else:
            dm = getattr(obj, "design_model", None)
        if dm is not None:
            out[role] = dm
    return out


def model_report(models: dict, plant: tuple[ModelConfig, PlantParameters], plant_model=None) -> tuple:
    """The JSON ``design_model`` and ``plant_model`` of a strategy, side by side.

    ``design_model``: the controller's model (else the estimator's; ``None`` without one) -- ``name``,
    ``configuration``, ``n_states``, its derivation, its characteristic quantities -- with ``parameters``, its
    values of what differs from the plant, ``used_by`` (the roles that predict with it) and, when the estimator's
    model is another, ``estimator`` (the same keys).  ``plant_model``: the plant's ``configuration``, ``n_states``
    and ``parameters``, the plant's values of the same keys.
    """
    from toolbox.design_model import describe_model, mismatch
    pc, pp = plant
    plant_out = describe_model(pc, pp, None if plant_model is None else plant_model.nx)
    if plant_model is not None:
        plant_out["configuration"] = plant_model.name
    if not models:
        return None, {**plant_out, "parameters": {}}

    def one(dm):
        mine, theirs = mismatch((dm.config, dm.params), plant)
        return {**dm.describe(), "parameters": mine}, theirs

    first = models.get("controller") or models["estimator"]
    design, plant_values = one(first)
    design["used_by"] = [role for role, dm in models.items() if dm == first]
    est = models.get("estimator")
    if est is not None and est != first:
        design["estimator"], more = one(est)
        plant_values = {**plant_values, **more}
    return design, {**plant_out, "parameters": plant_values}


def _band(case: ClosedLoopCase, params: PlantParameters) -> tuple[float, float]:
    target = params["surface_speed"] * 30.0 / math.pi
    if case.rpm_window is not None:
        lo, hi = (float(v) for v in case.rpm_window)
    else:
        lo, hi = max(target - DEFAULT_BAND_RPM, 1.0), target + DEFAULT_BAND_RPM
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"rpm window [{lo:g}, {hi:g}] rpm: need 0 < MIN < MAX")
    if not lo - 1e-9 <= target <= hi + 1e-9:
        raise ValueError(f"the target {target:.4g} rpm lies outside the rpm window [{lo:g}, {hi:g}] rpm")
    return lo, hi


def window_grid(band: tuple[float, float], step: float = 10.0) -> list[float]:
    """The speeds [rpm] a window over ``band`` simulates: every ``step`` rpm from its low end, and its high end."""
    lo, hi = band
    grid = list(np.arange(lo, hi - 1e-9, step)) + [hi]
    return [float(round(r, 6)) for r in grid]


def _speed_window(case: ClosedLoopCase, params: PlantParameters, workers: int | None):
    """``(SpeedWindow, target [rpm], band [rpm])`` when the case chooses or watches its speed, else ``None``.

    The ``+window`` baselines and an NMPC with ``rpm_window`` choose their set point from the speed window
    (:func:`studies.window.run_window`, cached); the NMPC on a lateral plant watches the telemetry's lateral word
    even without a window: its window is then the target alone.
    """
    window_user = case.controller in WINDOW_BASELINES or (case.rpm_window is not None and case.controller in NMPC_NAMES)
    lateral = case.coupling != "none"
    if window_user and not lateral:
        raise ValueError(f"{case.controller}: the speed window needs the lateral plant (--coupling one-way or "
                         "two-way)")
    if not (window_user or (lateral and case.controller in NMPC_NAMES)):
        return None
    from controllers.speed_advisor import SpeedWindow

    from .window import run_window, speed_window_for
    target = params["surface_speed"] * 30.0 / math.pi
    if not window_user:
        return (SpeedWindow(params["wob"], (target,), (True,), ("not simulated (no speed window given)",),
                            case.controller), target, (target, target))
    band = _band(case, params)
    base = dataclasses.replace(case, controller=case.controller.removesuffix(WINDOW_SUFFIX), rpm_window=None)
    report = run_window(params, [params["wob"]], window_grid(band), base, window_case, workers=workers,
                        progress=False)
    return speed_window_for(report), target, band


#: Controllers that run with the EKF in a window of their own (as in the benchmark's strategies).
_WITH_EKF = ("nmpc", "nmpc-speed")


def strategy_case(name: str, params: PlantParameters, coupling: str = "one-way", duration: float = 100.0,
                  **overrides) -> ClosedLoopCase:
    """The closed-loop case ``stickslip window --strategy NAME`` simulates (a controller name; the NMPCs with the
    EKF from surface signals)."""
    if name not in controller_names():
        raise ValueError(f"unknown strategy '{name}' (known: {', '.join(controller_names())})")
    kwargs = dict(controller=name, estimator="ekf" if name in _WITH_EKF else "none", params=params,
                  coupling=coupling, duration=duration)
    kwargs.update(overrides)
    return ClosedLoopCase(**kwargs)


def window_case(case: ClosedLoopCase) -> dict:
    """One simulated speed of a window: the KPIs of the verdict and the outcome in words."""
    from .window import SIM_KEYS, describe_outcome
    k = run_case(case).summary
    return {**{key: k.get(key) for key in SIM_KEYS}, "outcome": describe_outcome(k)}


#: The advisor leaves rolling at this fraction of the speed from which rolling can hold (toolbox.whirl).
ESCAPE_FRACTION = 0.85
#: The NMPC's reference takes the window's bound once its estimated bit speed has stayed within 10 % of the set
#: point this long [s]: about one torsional period of the pendulum (7.6 s), so the first slip after break-out is
#: over (controllers.speed_advisor.SpeedAdvisor, settle_time).
SETTLE_TIME = 8.0


def _speed_advisor(case: ClosedLoopCase, controller, design: PlantParameters, window):
    """The speed advisor around ``controller`` with the window of :func:`_speed_window`; it leaves rolling below
    the speed from which rolling can hold (:func:`toolbox.whirl.rolling_threshold_speed` at the design point)."""
    from controllers.speed_advisor import SpeedAdvisor
    from toolbox.whirl import rolling_threshold_speed
    speed_window, _, band = window
    threshold = rolling_threshold_speed(design, case.coupling)
    escape = None if threshold is None else ESCAPE_FRACTION * threshold * 30.0 / math.pi
    on_move = getattr(controller, "set_speed_window", None)
    if on_move is not None:
        # The reference is held below the top of the safe interval once the start has settled (SETTLE_TIME; no
        # window: the NMPC's own window, widened to the escape speed when it leaves rolling).  Its low end stays the
        # NMPC's own: every start from rest passes the low speeds, and a low bound there forces the fastest ramp --
        # measured at 220 kN with [90, 110] rpm, the start at 110 rpm rolled on the wall where the same start under
        # [30, 110] rpm stays off it.
        lo0, hi0 = controller.settings.speed_window
        no_window = band[0] == band[1]

        def on_move(setpoint, limits, _set=controller.set_speed_window):
            if limits is None:                 # the start has not settled: the NMPC's own window
                _set(setpoint, (lo0, hi0))
            else:
                _set(setpoint, (min(limits[0], lo0), max(limits[1], hi0) if no_window else limits[1]))
    return SpeedAdvisor(controller, speed_window, band, escape_rpm=escape, on_move=on_move,
                        settle_time=None if on_move is None else SETTLE_TIME)


def _speed_choice(case: ClosedLoopCase, advisor, held_rpm: float | None = None) -> dict:
    """The JSON keys of the speed choice: the reason of the set point held (``held_rpm`` [rpm], over the KPI
    window), its log and the safe intervals."""
    if advisor is None:
        why = "the driller's target"
        if case.rpm_window is not None:
            why += f" ({case.controller} does not choose its speed; the NMPC and the '+window' baselines do)"
        return {"speed_setpoint_reason": why}
    windowed = advisor.band[0] < advisor.band[1]     # a speed window was computed
    reason = (advisor.held_reason(math.nan if held_rpm is None else float(held_rpm)) if windowed or len(advisor.log) > 1
              else "the driller's target (no speed window)")
    out = {"speed_setpoint_reason": reason,
           "speed_setpoint_log": [{"t": t, "rpm": r, "reason": why} for t, r, why in advisor.log]}
    if windowed:
        out.update(rpm_window=list(advisor.band), safe_rpm=advisor.window.intervals(),
                   clean_rpm=safe_intervals(advisor.window.rpm, advisor.window.clean))
    return out


#: An input counts as moved when its mean over the KPI window departs from the driller's by more than this
#: share of the driller's value, and at least the absolute floor (SI: rad/s, m^3/s).
MOVED_SHARE, MOVED_FLOOR = 0.05, {"speed_reference": 0.1, "flow": 1e-3}


def moved_inputs(result: ClosedLoopResult, controller, params: PlantParameters, window_start=None) -> list[dict]:
    """The inputs the controller drives whose mean over the window departs from what the driller asked.

    Each: ``input``, ``asked`` and ``applied`` (SI: rad/s or m^3/s), ``unit``, and ``reason``: the
    controller's own one line (its optional ``why(actuator, asked, applied)``), else ``None``.
    """
    t = result.time
    mask = t >= (t[-1] * 0.7 if window_start is None else window_start) - 1e-12
    out = []
    for name in getattr(controller, "drives", ()):
        if name == "flow":
            asked, applied = float(params["flow_rate"]), float(np.mean(result["applied.flow"][mask]))
        elif name == "speed_reference":
            asked = float(np.mean(result.setpoint[mask]))
            applied = float(np.nanmean(result["applied.speed_reference"][mask]))
        else:
            continue   # a motor torque has no driller's value to depart from
        if not abs(applied - asked) > max(MOVED_SHARE * abs(asked), MOVED_FLOOR[name]):
            continue
        why = getattr(controller, "why", None)
        reason = why(name, asked, applied) if callable(why) else None
        out.append({"input": name, "asked": asked, "applied": applied,
                    "unit": "m^3/s" if name == "flow" else "rad/s", "reason": reason})
    return out


def slow_view(result: ClosedLoopResult, case: ClosedLoopCase) -> ClosedLoopResult | None:
    """``result`` with the plant's ``bit_speed`` averaged over one oscillator cycle at the case's flow, for a
    pulse-resolved plant at a positive flow; ``None`` otherwise."""
    if case.flow is None or case.flow <= 0 or case.config().oscillator != "pulses":
        return None
    from toolbox.metrics import slow_result
    period = float(make_tool(case.tool_scale).train_terms(case.flow)["period"])
    return dataclasses.replace(result, plant=slow_result(result.plant, period))


_KEY_ORDER = ("ssi", "stick_fraction", "stick_fraction_creep", "mean_bit_speed", "bit_speed_error",
              "peak_surface_torque", "peak_motor_torque", "mean_flow_lps", "pump_energy_J", "top_drive_energy_J",
              "controller_time_median_ms", "controller_time_max_ms", "fallback_steps",
              "estimator_bit_speed_rms_error", "wall_time_s")

_UNITS = {"ssi": "-", "ssi_peak_to_mean": "-", "stick_fraction": "- (bit below 0.1 rad/s)",
          "stick_fraction_creep": "- (bit below 0.5 rad/s: the creep of the tanh law)",
          "mean_bit_speed": "rad/s", "min_bit_speed": "rad/s", "max_bit_speed": "rad/s", "bit_speed_error": "-",
          "peak_surface_torque": "N m", "peak_motor_torque": "N m", "peak_surface_torque_run": "N m",
          "peak_motor_torque_run": "N m", "mean_flow_lps": "L/s", "pump_energy_J": "J", "top_drive_energy_J": "J",
          "controller_time_median_ms": "ms", "controller_time_max_ms": "ms", "estimator_bit_speed_rms_error": "rad/s",
          "wall_time_s": "s", "stick_slip_period": "s", "flow_lps": "L/s", "whirl_frequency_hz": "Hz",
          "max_radial_displacement": "m", "mean_radial_displacement": "m", "window_start": "s", "window_end": "s",
          "circulation_energy_J": "J", "oscillator_energy_J": "J", "min_flow_lps": "L/s", "time_to_quench_s": "s",
          "backspin_time_s": "s", "peak_surface_torque_to_make_up": "-", "surface_rpm_swing": "rpm",
          "motor_torque_chatter_Nm_per_s": "N m/s"}


def format_summary(summary: dict) -> str:
    """The KPIs as aligned text lines with units (rpm beside rad/s)."""
    lines = []
    for key, value in summary.items():
        if key in ("stick_threshold", "creep_threshold", "contact_force_threshold", "moved_inputs", "design_model",
                   "plant_model", "estimator_diagnostics"):
            continue
        unit = _UNITS.get(key, "")
        if value is None:
            text = "-"
        elif isinstance(value, float):
            text = f"{value:.6g}"
            if unit == "rad/s":
                text += f" rad/s ({value * 30 / math.pi:.4g} rpm)"
                unit = ""
        else:
            text = str(value)
        lines.append(f"  {key:<32} {text} {unit}".rstrip())
    return "\n".join(lines)


def plot_closed_loop(result: ClosedLoopResult, path: str | Path, title: str = "") -> Path:
    """The traces a driller looks at: speeds, torques, flow and pressure, and the estimate against the truth."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.time
    has_est = "bit_speed" in result.estimate_names
    rows = 4 if has_est else 3
    fig, axes = plt.subplots(rows, 1, figsize=(10, 2.4 * rows + 0.6), sharex=True)
    ax = axes[0]
    ax.plot(t, result["bit_speed"], color="C3", lw=0.9, label="bit speed (true)")
    ax.plot(t, result["measured.top_drive_speed"], color="C0", lw=0.9, label="top-drive speed (measured)")
    ax.plot(t, result.setpoint, "k--", lw=0.8, label="target")
    ax.set_ylabel("speed [rad/s]")
    rpm = ax.secondary_yaxis("right", functions=(lambda w: w * 30 / math.pi, lambda r: r * math.pi / 30))
    rpm.set_ylabel("[rpm]")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[1]
    ax.plot(t, result["surface_torque"] / 1e3, color="C0", lw=0.9, label="surface torque (true)")
    ax.plot(t, result["applied.motor_torque"] / 1e3, color="C1", lw=0.8, alpha=0.8, label="motor torque (applied)")
    ax.plot(t, result["bit_torque"] / 1e3, color="C3", lw=0.7, alpha=0.7, label="bit torque (true)")
    ax.set_ylabel("torque [kN m]")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[2]
    ax.plot(t, result["applied.flow"] * 1e3, color="C2", lw=1.0, label="flow (applied)")
    ax.set_ylabel("flow [L/s]")
    ax.set_ylim(0.0, max(1.0, 1.15 * float(np.nanmax(result["applied.flow"])) * 1e3))
    ax2 = ax.twinx()
    ax2.plot(t, result["measured.standpipe_pressure"] / 1e6, color="C4", lw=0.5, alpha=0.6,
             label="standpipe pressure (measured)")
    ax2.set_ylabel("pressure [MPa]")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    if has_est:
        ax = axes[3]
        ax.plot(t, result["bit_speed"], color="C3", lw=0.9, label="bit speed (true)")
        ax.plot(t, result["estimate.bit_speed"], color="k", lw=0.8, ls=":", label=f"{result.estimator} estimate")
        dh = result["downhole.bit_speed_sample"]
        got = np.isfinite(dh)
        if got.any():
            ax.plot(result["downhole.bit_speed_sample_time"][got], dh[got], "o", color="C2", ms=4,
                    label="downhole sample (at time taken)")
        ax.set_ylabel("bit speed [rad/s]")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time [s]")
    est = "no estimator" if result.estimator == "none" else f"{result.estimator} estimator"
    fig.suptitle(title or f"{result.controller} ({est}), {result.plant.model.get('name', '')}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(outcome: CaseOutcome, out_dir: str | Path) -> list[str]:
    """The log (npz + JSON), ``summary.json`` and ``closed_loop.png`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = outcome.result.save(out / "closed_loop.npz")
    summary_path = out / "summary.json"
    case = _case_dict(outcome.case)
    summary_path.write_text(json.dumps(jsonable({"summary": outcome.summary, "case": case}, fallback=str),
                                       indent=2, allow_nan=False))
    fig = plot_closed_loop(outcome.result, out / "closed_loop.png")
    return [str(log), str(log.with_suffix(".json")), str(summary_path), str(fig)]


def _case_dict(case: ClosedLoopCase) -> dict:
    d = {f.name: getattr(case, f.name) for f in dataclasses.fields(case)}
    d["params"] = case.params.as_dict()
    d["design_params"] = None if case.design_params is None else case.design_params.as_dict()
    d["rig"] = case.rig.as_dict()
    d["events"] = [{"t": e.t, "changes": dict(e.changes)} for e in case.events if isinstance(e, ParameterEvent)]
    d["faults"] = [dataclasses.asdict(f) for f in case.faults]
    d["speed_setpoint"] = None if case.speed_setpoint is None else repr(case.speed_setpoint)
    d["schedule"] = None if case.schedule is None else case.schedule.as_dict()
    d["design_string"] = None if case.design_string is None else case.design_string.name
    d["draw"] = None if case.draw is None else case.draw.as_dict()
    d["nominal_params"] = None if case.nominal_params is None else case.nominal_params.as_dict()
    return d
