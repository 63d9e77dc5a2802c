"""The closed loop: a sampled plant driven the way a rig's control system drives it.

One loop, owned by one runner (:class:`ClosedLoop`).  At every drive sample ``t_k = k Ts``
(100 Hz by default) the runner

1. reads the plant's state through the rig's sensors (:mod:`toolbox.rig`) into a
   :class:`Measurement`: filtered, noisy top-drive speed and surface torque (motor torque minus
   ``J_td`` times the filtered acceleration, as a drive reports it), the applied motor torque, the
   pump's flow, the standpipe pressure and, when one has arrived, a downhole bit-speed sample;
2. calls the estimator (``update(t, measurement) -> Estimate``) at every drive sample;
3. calls the controller (``step(t, measurement, estimate) -> Command``) every
   ``controller_every`` drive samples; a command takes effect ``computation_delay`` controller
   samples later (one by default) and is held in between (zero-order hold);
4. passes the command through the actuators: a speed reference through its rate limit and the
   drive's own discrete PI speed loop, a motor torque through the torque limit, a flow through the
   pump's range, rate limit and pressure rating (clipped and counted);
5. advances the CasADi plant one drive sample with the applied inputs held;
6. logs everything into a :class:`ClosedLoopResult`.

Controllers and estimators never see the plant's state (except through
``estimator="truth"``, a stand-in for a perfect estimator); they see measurements and the
:class:`ControlContext` (the nominal parameters, the rig, the set points).

The plant is any configuration of :func:`toolbox.model.build_model` with a torque-driven top
drive (``top_drive="torque"``: the top drive's inertia and its motor-torque limit are part of the
plant); a pulse-resolved oscillator plant is stepped with
:class:`toolbox.pulse_simulation.PulseSimulator`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from .design_basis import DesignBasis
from .model import ModelConfig, SymbolicModel, build_model
from .parameters import ParameterError, PlantParameters
from .rig import (LateralSensor, MudPump, RigParameters, SensorFault, TelemetryChannel, TopDrive, drive_limits,
                  lag_coefficient, ramped_setpoint, rated_flow, standpipe_pressure)
from .serialization import jsonable
from .pulse_simulation import simulator_for
from .simulation import IntegrationError, SimulationResult

__all__ = ["Measurement", "Command", "Estimate", "ControlContext", "ControllerProtocol", "EstimatorProtocol",
           "ClosedLoop", "ClosedLoopResult", "ParameterEvent", "TRUTH", "ACTUATORS", "MEASUREMENT_NAMES",
           "STATUS_CODES", "LIMIT_NAMES", "LoopRun", "Decision", "Actuation", "DOWNHOLE_NAMES"]

#: What a controller may drive: the top drive through its speed reference, its motor torque, or a torque added
#: to its speed loop's output (with the reference); the pumps through the flow.
ACTUATORS = ("speed_reference", "motor_torque", "flow", "added_torque")

#: Measured surface signals, in the order of :attr:`ClosedLoopResult.measured`.
MEASUREMENT_NAMES = ("top_drive_speed", "surface_torque", "motor_torque", "flow", "standpipe_pressure")
MEASUREMENT_UNITS = ("rad/s", "N m", "N m", "m^3/s", "Pa")

#: Controller status per sample: code -> meaning (the log stores the code).
STATUS_CODES = {-1: "not run", 0: "ok", 1: "fallback", 2: "error", 3: "startup"}
_COMMAND_CODES = {"fallback": 1, "error": 2, "startup": 3}

#: Actuator limit flags, in the order of :attr:`ClosedLoopResult.limits`.
LIMIT_NAMES = ("motor_torque_limit", "speed_reference_rate", "speed_reference_range", "flow_range",
               "flow_rate", "flow_pressure_rating", "motor_torque_rate", "flow_minimum")


# ------------------------------------------------------------------------------------------------
# What flows around the loop
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Measurement:
    """What a rig measures at time ``t`` [s]; SI units.

    Attributes
    ----------
    t : float
        Sample time [s].
    top_drive_speed : float
        Filtered, noisy top-drive speed [rad/s].
    surface_torque : float
        String torque at the surface as the drive reports it: filtered motor torque minus
        ``J_td`` times the acceleration of the filtered speed, plus noise [N m].
    motor_torque : float
        Motor torque the drive applied over the last sample (after its limit) [N m].
    flow : float
        Pump flow delivered over the last sample [m^3/s] (from the pump strokes: exact).
    standpipe_pressure : float
        Noisy standpipe pressure [Pa].
    bit_speed_sample : float or None
        A downhole bit-speed sample [rad/s] that arrived at this sample (a mean over the telemetry
        window), else ``None``.
    bit_speed_sample_time : float or None
        When that sample was taken (the end of its averaging window) [s].
    lateral_vibration_sample, contact_sample : float or None
        The same telemetry word's downhole lateral-vibration level: RMS lateral acceleration over its window
        [m/s^2] and the share of the window in wall contact [-] (``None`` without a word or lateral states).
    """

    t: float
    top_drive_speed: float
    surface_torque: float
    motor_torque: float
    flow: float
    standpipe_pressure: float
    bit_speed_sample: float | None = None
    bit_speed_sample_time: float | None = None
    lateral_vibration_sample: float | None = None
    contact_sample: float | None = None


#: Columns of :attr:`ClosedLoopResult.downhole`.
DOWNHOLE_NAMES = ("bit_speed_sample", "bit_speed_sample_time", "lateral_vibration_sample", "contact_sample")


@dataclass(frozen=True, slots=True)
class Command:
    """What a controller asks of the actuators; ``None`` leaves an actuator to the runner.

    Attributes
    ----------
    speed_reference : float or None
        Top-drive speed reference [rad/s] into the drive's speed loop.
    motor_torque : float or None
        Motor torque [N m] (bypasses the drive's speed loop).  A controller drives the top drive
        through its motor torque or through its speed reference, not both.
    flow : float or None
        Mud flow [m^3/s].
    added_torque : float or None
        Torque [N m] added to the output of the drive's speed loop (with the speed reference, or the
        set point when the controller does not drive the reference).
    status : str
        ``"ok"``, ``"fallback"`` (the controller used its fallback for this step), ``"startup"`` (its designed
        start-up law, e.g. the NMPC's Z-Torque start until the first slip is over) or ``"error"``.
    solve_time : float or None
        The controller's own solver time [s], if it measures one (the runner measures wall time).
    info : dict
        Free-form diagnostics (solver status text, iterations); not logged per sample.
    """

    speed_reference: float | None = None
    motor_torque: float | None = None
    flow: float | None = None
    status: str = "ok"
    solve_time: float | None = None
    info: dict | None = None
    added_torque: float | None = None


@dataclass(frozen=True)
class Estimate:
    """An estimator's view at time ``t``: states then estimated parameters.

    Attributes
    ----------
    t : float
    names : tuple of str
        Estimated quantities: the first ``n_states`` are states (e.g. ``twist``, ``bit_speed``,
        ``top_drive_speed``), the rest parameters (e.g. ``rock_factor``).
    mean : ndarray, shape (n,)
    covariance : ndarray, shape (n, n)
    n_states : int
    consistent : bool
        ``False`` when the estimator's own checks (innovation gate) say the estimate cannot be
        trusted; controllers then fall back.
    """

    t: float
    names: tuple[str, ...]
    mean: np.ndarray
    covariance: np.ndarray
    n_states: int
    consistent: bool = True

    def __getitem__(self, name: str) -> float:
        try:
            return float(self.mean[self.names.index(name)])
        except ValueError:
            raise KeyError(f"the estimate has no '{name}' (it has: {', '.join(self.names)})") from None

    def std(self, name: str) -> float:
        i = self.names.index(name)
        return float(math.sqrt(max(self.covariance[i, i], 0.0)))

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.names[:self.n_states]

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.names[self.n_states:]

    @property
    def parameters(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.parameter_names, self.mean[self.n_states:])}


@dataclass(frozen=True)
class ControlContext:
    """What controllers and estimators are told at ``reset``: design knowledge, not the plant's state.

    Attributes
    ----------
    params : PlantParameters
        Nominal plant parameters (the design model's; later parameter events are not announced).
    rig : RigParameters
    config : ModelConfig
        The plant's structure.
    sample_time : float
        The controller's sample time [s].
    drive_sample_time : float
        The drive's (and the estimator's) sample time [s].
    computation_delay : float
        Time from a controller step to its command taking effect [s].
    speed_setpoint : callable
        The driller's target top-drive speed ``t -> rad/s``.
    flow_setpoint : callable
        The driller's flow ``t -> m^3/s`` (held when the controller does not drive the flow).
    tool : object or None
        The oscillator tool (``cycle(q)``, ``train_terms(q)``) when the string carries one.
    rated_flow : float
        Largest flow within the pump's range and pressure rating [m^3/s].
    seed : int
    design : toolbox.design_basis.DesignBasis
        The design basis (``params`` is ``design.params``): what the designer knows, never the truth plant.
    """

    params: PlantParameters
    rig: RigParameters
    config: ModelConfig
    sample_time: float
    drive_sample_time: float
    computation_delay: float
    speed_setpoint: Callable[[float], float]
    flow_setpoint: Callable[[float], float]
    tool: Any
    rated_flow: float
    seed: int
    design: DesignBasis | None = None

    def __post_init__(self) -> None:
        if self.design is None:
            object.__setattr__(self, "design", DesignBasis(self.params, None, "the context's parameters"))
        elif self.design.params is not self.params:
            raise ValueError("ControlContext: params must be design.params (the controllers see the design basis only)")

    def tool_pressure_drop(self, flow: float) -> float:
        """The tool's pressure drop [Pa] at ``flow`` [m^3/s] (0 without a tool or flow)."""
        if self.tool is None or flow <= 0:
            return 0.0
        return float(self.tool.cycle(flow).pressure_drop)

    def standpipe_pressure(self, flow: float) -> float:
        """Standpipe pressure [Pa] at ``flow`` [m^3/s]: circulation losses plus the tool's drop."""
        return standpipe_pressure(flow, self.rig.pump, self.tool_pressure_drop if self.tool is not None else None)


@runtime_checkable
class ControllerProtocol(Protocol):
    """What the runner needs of a controller (``controllers.base.Controller`` implements it)."""

    name: str
    drives: tuple[str, ...]

    def reset(self, context: ControlContext) -> None: ...

    def step(self, t: float, measurement: Measurement, estimate: Estimate | None = None) -> Command: ...


@runtime_checkable
class EstimatorProtocol(Protocol):
    """What the runner needs of an estimator (``controllers.base.Estimator`` implements it)."""

    name: str

    def reset(self, context: ControlContext) -> None: ...

    def update(self, t: float, measurement: Measurement) -> Estimate: ...


class _Truth:
    """Sentinel: give the controller the plant's true state as its estimate (a perfect estimator)."""

    name = "truth"

    def __repr__(self) -> str:
        return "TRUTH"


#: Pass as ``estimator=TRUTH`` to hand the controller the true state (for controller development).
TRUTH = _Truth()


@dataclass(frozen=True)
class ParameterEvent:
    """At time ``t`` [s] the plant's parameters change (a WOB step, a formation change, off bottom)."""

    t: float
    changes: dict

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t) and self.t >= 0):
            raise ValueError(f"event time {self.t!r} s: must be finite and >= 0")


# ------------------------------------------------------------------------------------------------
# The result
# ------------------------------------------------------------------------------------------------
_FORMAT = "stickslip.ClosedLoopResult/1"
_ARRAYS = ("time", "measured", "downhole", "requested", "applied", "limits", "estimates", "estimate_std",
           "controller_time", "controller_status")


@dataclass(frozen=True)
class ClosedLoopResult:
    """One closed-loop run, sampled at the drive's rate; every array has ``n`` rows (one per sample).

    Attributes
    ----------
    time : ndarray, shape (n,)
        Sample times ``t_k`` [s].
    plant : SimulationResult
        The true plant trajectory at the sample times (states, outputs, the inputs applied; its
        ``inputs`` row k is the input of the interval that *ends* at ``t_k``, as in every
        :class:`SimulationResult`).  ``compute_metrics(result.plant)`` works on it.
    measured : ndarray, shape (n, 5)
        :data:`MEASUREMENT_NAMES` as measured at ``t_k``.
    downhole : ndarray, shape (n, 4)
        :data:`DOWNHOLE_NAMES` (``bit_speed_sample``, ``bit_speed_sample_time``, ``lateral_vibration_sample``,
        ``contact_sample``) where a telemetry word arrived at ``t_k``; NaN elsewhere.
    requested, applied : ndarray, shape (n, 4)
        :data:`ACTUATORS` as the controller requested them at ``t_k`` (NaN where it did not step or
        does not drive that actuator) and as applied on ``[t_k, t_k+1)`` after the limits
        (``speed_reference`` is NaN while the top drive is torque-commanded, ``added_torque`` NaN
        unless the controller drives it).
    limits : ndarray of bool, shape (n, 8)
        :data:`LIMIT_NAMES`: which limit acted at ``t_k``.
    estimate_names : tuple of str
    estimates, estimate_std : ndarray, shape (n, ne)
        The estimator's mean and standard deviation (ne = 0 without an estimator).
    estimate_consistent : ndarray of bool, shape (n,)
    controller_time : ndarray, shape (n,)
        Wall time of each controller step [s]; NaN where it did not run.
    controller_status : ndarray of int, shape (n,)
        :data:`STATUS_CODES`.
    controller, estimator : str
        Names.
    setpoint : ndarray, shape (n,)
        The driller's target speed [rad/s].
    standpipe_pressure : ndarray, shape (n,)
        The true (noise-free) standpipe pressure at the applied flow [Pa].
    wob : ndarray, shape (n,)
        The weight on bit in force at ``t_k`` [N] (parameter events and operating sequences change it).
    status : str
        ``"completed"`` or ``"partial"`` (the plant's integrator failed; ``message`` says where).
    message : str
    meta : dict
        Rig parameters, seeds, sample times, counters, the wall time.
    """

    time: np.ndarray
    plant: SimulationResult
    measured: np.ndarray
    downhole: np.ndarray
    requested: np.ndarray
    applied: np.ndarray
    limits: np.ndarray
    estimate_names: tuple[str, ...]
    estimates: np.ndarray
    estimate_std: np.ndarray
    estimate_consistent: np.ndarray
    controller_time: np.ndarray
    controller_status: np.ndarray
    setpoint: np.ndarray
    standpipe_pressure: np.ndarray
    controller: str
    estimator: str
    status: str = "completed"
    message: str = ""
    meta: dict = field(default_factory=dict)
    wob: np.ndarray | None = None

    # -- access by name ----------------------------------------------------------------------------
    def __getitem__(self, name: str) -> np.ndarray:
        """A signal by name, shape (n,).

        Plain names are the plant's truth (``bit_speed``, ``surface_torque``, ...); prefixed names
        reach the other groups: ``measured.surface_torque``, ``requested.flow``,
        ``applied.motor_torque``, ``estimate.bit_speed``, ``estimate_std.bit_speed``,
        ``downhole.bit_speed_sample``, ``limit.flow_pressure_rating``; and ``setpoint`` and
        ``standpipe_pressure`` (true).
        """
        if name == "setpoint":
            return self.setpoint
        if name == "standpipe_pressure":
            return self.standpipe_pressure
        if name == "wob" and self.wob is not None:
            return self.wob
        group, _, key = name.partition(".")
        tables = {"measured": (MEASUREMENT_NAMES, self.measured), "requested": (ACTUATORS, self.requested),
                  "applied": (ACTUATORS, self.applied), "estimate": (self.estimate_names, self.estimates),
                  "estimate_std": (self.estimate_names, self.estimate_std),
                  "downhole": (DOWNHOLE_NAMES[:self.downhole.shape[1]], self.downhole),
                  "limit": (LIMIT_NAMES, self.limits)}
        if key and group in tables:
            names, table = tables[group]
            if key not in names:
                raise KeyError(f"unknown signal '{name}' ({group}: {', '.join(names)})")
            return table[:, names.index(key)]
        return self.plant[name]

    def has(self, name: str) -> bool:
        try:
            self[name]
        except KeyError:
            return False
        return True

    @property
    def n(self) -> int:
        return len(self.time)

    @property
    def fallback_steps(self) -> int:
        return int(np.sum(self.controller_status == 1))

    # -- persistence --------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz arrays) and ``path`` with suffix .json (metadata); the plant's trajectory goes
        to ``<stem>_plant.npz/.json``.  Returns the npz path.  No pickle."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        plant_path = self.plant.save(path.with_name(path.stem + "_plant.npz"))
        np.savez_compressed(path, time=self.time, measured=self.measured, downhole=self.downhole,
                            requested=self.requested, applied=self.applied, limits=self.limits,
                            estimates=self.estimates, estimate_std=self.estimate_std,
                            estimate_consistent=self.estimate_consistent, controller_time=self.controller_time,
                            controller_status=self.controller_status, setpoint=self.setpoint,
                            standpipe_pressure=self.standpipe_pressure,
                            **({} if self.wob is None else {"wob": self.wob}))
        meta = {"format": _FORMAT, "plant_file": plant_path.name, "controller": self.controller,
                "estimator": self.estimator, "status": self.status, "message": self.message,
                "estimate_names": list(self.estimate_names), "measurement_names": list(MEASUREMENT_NAMES),
                "measurement_units": list(MEASUREMENT_UNITS), "actuators": list(ACTUATORS),
                "limit_names": list(LIMIT_NAMES), "status_codes": {str(k): v for k, v in STATUS_CODES.items()},
                "meta": jsonable(self.meta, fallback=str)}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True, allow_nan=False))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "ClosedLoopResult":
        """Read a result written by :meth:`save`; a file that is not one is refused."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        meta_path = path.with_suffix(".json")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{meta_path}: cannot read a closed-loop result ({err})") from None
        if meta.get("format") != _FORMAT:
            raise ValueError(f"{meta_path}: not a stickslip closed-loop result (format {meta.get('format')!r})")
        plant = SimulationResult.load(path.with_name(meta["plant_file"]))
        import zipfile
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            n = len(arrays["time"])
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as err:
            raise ValueError(f"{path}: damaged closed-loop result ({type(err).__name__}: {err})") from None
        missing = sorted({"measured", "downhole", "requested", "applied", "limits", "estimates", "estimate_std",
                          "estimate_consistent", "controller_time", "controller_status", "setpoint",
                          "standpipe_pressure"} - set(arrays))
        if missing:
            raise ValueError(f"{path}: damaged closed-loop result: no array '{missing[0]}'")
        for key, value in arrays.items():
            if len(value) != n:
                raise ValueError(f"{path}: array '{key}' has {len(value)} rows, 'time' has {n}: the file is damaged")
        if len(plant.time) != n:
            raise ValueError(f"{path}: the plant trajectory has {len(plant.time)} samples, the log {n}")
        for key, width, fill in (("requested", len(ACTUATORS), np.nan), ("applied", len(ACTUATORS), np.nan),
                                 ("limits", len(LIMIT_NAMES), False)):
            arr = arrays[key]
            if arr.shape[1] < width:     # a file from before the added-torque channel / the torque-rate limit
                arrays[key] = np.concatenate([arr, np.full((n, width - arr.shape[1]), fill, arr.dtype)], axis=1)
        return cls(time=arrays["time"], plant=plant, measured=arrays["measured"], downhole=arrays["downhole"],
                   requested=arrays["requested"], applied=arrays["applied"], limits=arrays["limits"],
                   estimate_names=tuple(meta["estimate_names"]), estimates=arrays["estimates"],
                   estimate_std=arrays["estimate_std"], estimate_consistent=arrays["estimate_consistent"],
                   controller_time=arrays["controller_time"], controller_status=arrays["controller_status"],
                   setpoint=arrays["setpoint"], standpipe_pressure=arrays["standpipe_pressure"],
                   wob=arrays.get("wob"), controller=meta["controller"], estimator=meta["estimator"],
                   status=meta["status"], message=meta["message"], meta=meta["meta"])


# ------------------------------------------------------------------------------------------------
# The runner
# ------------------------------------------------------------------------------------------------
def _as_function(value, name: str, unit: str) -> Callable[[float], float]:
    if callable(value):
        return value
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} = {value!r} {unit}: must be finite")
    return lambda t: v


#: Largest log a run may allocate [bytes] before it is refused up front.
MAX_LOG_BYTES = 4 * 2**30


class ClosedLoop:
    """The closed-loop runner: a plant, its rig, and the loop that drives it.

    Parameters
    ----------
    config : ModelConfig
        The plant's structure.  Its top drive must be torque-driven (``top_drive="torque"``); any
        coupling, string discretisation, bit degree of freedom and oscillator mode is accepted.
    params : PlantParameters
        The plant's parameters at ``t = 0`` (``surface_speed`` is the default speed set point,
        ``flow_rate`` the default flow).
    rig : RigParameters, optional
    tool : optional
        The oscillator tool (default: the seed-000 tool when the plant has an oscillator).
    rtol, atol : float
        Tolerances of the plant's integrator (the solver ``Simulator`` picks: Radau IIA for the
        coupled plant, CVODES for torsion alone).

    The integrator is built once; :meth:`run` can be called many times (a sweep reuses it).
    """

    def __init__(self, config: ModelConfig, params: PlantParameters, rig: RigParameters | None = None,
                 tool: Any = None, rtol: float = 1e-7, atol: float = 1e-10):
        if config.top_drive != "torque":
            raise ValueError(f"top_drive = {config.top_drive!r}: the closed loop drives the top drive through its "
                             "motor torque (its inertia and torque limit belong to the plant): use top_drive='torque'")
        self.rig = rig or RigParameters()
        self.config, self.params = config, params
        if config.oscillator != "off" and tool is None:
            from .oscillator import seed000
            tool = seed000()
        self.tool = tool
        self.model: SymbolicModel = build_model(config, oscillator_tool=tool)
        self.sample_time = self.rig.drive.drive_sample_time
        # No cascade: restarted every drive sample, it gains nothing over one integrator (field string,
        # one-way, 10 s: 3.2 s against 3.05 s, measured side by side).
        self.simulator = simulator_for(self.model, oscillator_tool=tool, cascade=False, dt=self.sample_time, rtol=rtol,
                                       atol=atol)
        self._tool_dp = self._pressure_table() if tool is not None else None
        self.rated_flow = rated_flow(self.rig.pump, self._tool_dp)

    def _pressure_table(self) -> Callable[[float], float]:
        """The tool's pressure drop dp(q), tabulated once over the pump's range (0.1 L/s steps).

        Linear interpolation on q^2: the seed-000 closure gives dp exactly proportional to q^2, so
        the table is exact for it and within 1e-4 relative for data-sheet tools.
        """
        q = np.linspace(0.0, self.rig.pump.max_flow, int(round(self.rig.pump.max_flow / 1e-4)) + 1)
        dp = np.array([0.0] + [float(self.tool.cycle(float(qi)).pressure_drop) for qi in q[1:]])
        q2 = q * q
        return lambda flow: float(np.interp(flow * flow, q2, dp))

    def standpipe_pressure(self, flow: float) -> float:
        """Standpipe pressure [Pa] at ``flow`` [m^3/s] (without noise)."""
        return standpipe_pressure(flow, self.rig.pump, self._tool_dp)

    def default_flow(self) -> float:
        """The driller's flow [m^3/s] when a run names none: the plant's ``flow_rate`` through a tool if it is
        set (> 0), else the rig's ``drilling_flow``: the mud circulates for every strategy."""
        return self.params["flow_rate"] if self.params["flow_rate"] > 0 else self.rig.pump.drilling_flow

    def context(self, controller_every: int = 1, computation_delay: int = 1, speed_setpoint=None,
                flow_setpoint=None, seed: int = 0, design: DesignBasis | None = None) -> ControlContext:
        """What the controllers are told.  ``design`` (default: the plant's own parameters, no string) is the
        design basis; its parameters replace the plant's in the context."""
        ts = self.sample_time
        if design is None:
            design = DesignBasis(self.params, None, "the plant's own parameters (no design basis given)")
        # A field string is the truth: the controllers are told its structure without the string (their
        # design basis is the pendulum of the preset's parameters), never its elements.
        told = self.config if self.config.string is None else dataclasses.replace(self.config, string=None,
                                                                                  string_elements=1)
        return ControlContext(
            params=design.params, rig=self.rig, config=told, sample_time=controller_every * ts,
            drive_sample_time=ts, computation_delay=computation_delay * controller_every * ts,
            speed_setpoint=_as_function(self.params["surface_speed"] if speed_setpoint is None else speed_setpoint,
                                        "speed_setpoint", "rad/s"),
            flow_setpoint=_as_function(self.default_flow() if flow_setpoint is None else flow_setpoint,
                                       "flow_setpoint", "m^3/s"),
            tool=self.tool, rated_flow=self.rated_flow, seed=seed, design=design)

    def run(self, controller: ControllerProtocol, duration: float, *, estimator: Any = None, seed: int = 0,
            controller_every: int = 1, computation_delay: int = 1, speed_setpoint=None, flow_setpoint=None,
            events: Sequence[ParameterEvent] = (), x0: np.ndarray | None = None,
            progress: Callable[[float], None] | None = None,
            faults: Sequence[SensorFault] = (), schedule: Any = None,
            design: DesignBasis | None = None) -> ClosedLoopResult:
        """Run the loop for ``duration`` seconds from ``x0`` (default: rest).

        Parameters
        ----------
        controller : ControllerProtocol
        duration : float
            Simulated time [s], rounded to whole drive samples.
        estimator : EstimatorProtocol, TRUTH or None
            Runs at every drive sample beside any controller; for a controller that does not use it
            the estimate is only logged (and its error reported).
        seed : int
            Seeds every noise source (same seed, same numbers).
        controller_every : int
            The controller runs every this many drive samples (zero-order hold in between).
        computation_delay : int
            Controller samples from a step to its command taking effect (default 1; 0 for none).
        speed_setpoint, flow_setpoint : float or callable, optional
            The driller's targets [rad/s], [m^3/s]; default ``surface_speed`` and ``flow_rate``.
        events : sequence of ParameterEvent
            Changes of the plant's parameters during the run (not announced to the controller).
        x0 : ndarray, optional
            Initial plant state.
        progress : callable, optional
            Called with the simulated time now and then (about every simulated second).
        faults : sequence of SensorFault
            Sensor faults injected into the measurements (dropouts, lost signals, biases, spikes); the
            log's ``measured`` columns hold the faulty readings the controller saw.
        schedule : toolbox.sequence.Schedule, optional
            An operating sequence: while it lasts it sets the weight on bit at every sample and stops and
            starts the pumps; its set points are the default ``speed_setpoint`` and ``flow_setpoint``.
        design : toolbox.design_basis.DesignBasis, optional
            What the controllers and the estimator are told (``ControlContext.design``); default: the
            plant's own parameters without a string, which only a test of the loop itself should rely on.
        """
        run = self.start(controller, duration, estimator=estimator, seed=seed, controller_every=controller_every,
                         computation_delay=computation_delay, speed_setpoint=speed_setpoint,
                         flow_setpoint=flow_setpoint, events=events, x0=x0, faults=faults, schedule=schedule,
                         design=design)
        next_progress = 1.0
        wall0 = _time.perf_counter()
        for k in range(run.n):
            if not run.sample(k):
                break
            if progress is not None and k * self.sample_time >= next_progress:
                progress(k * self.sample_time)
                next_progress += 1.0
        return run.finish(_time.perf_counter() - wall0)

    def start(self, controller: ControllerProtocol, duration: float, *, estimator: Any = None, seed: int = 0,
              controller_every: int = 1, computation_delay: int = 1, speed_setpoint=None, flow_setpoint=None,
              events: Sequence[ParameterEvent] = (), x0: np.ndarray | None = None,
              faults: Sequence[SensorFault] = (), schedule: Any = None,
              design: DesignBasis | None = None) -> "LoopRun":
        """A run set up and reset, not yet stepped (:meth:`run` takes the same arguments and steps it).

        The stages of a sample (:meth:`LoopRun.sense`, ``estimate``, ``decide``, ``actuate``, ``advance``,
        ``log``) can then be called one by one.
        """
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration = {duration!r} s: must be finite and > 0")
        if not (isinstance(controller_every, int) and controller_every >= 1):
            raise ValueError(f"controller_every = {controller_every!r}: must be an integer >= 1")
        if not (isinstance(computation_delay, int) and computation_delay >= 0):
            raise ValueError(f"computation_delay = {computation_delay!r}: must be an integer >= 0")
        drives = tuple(getattr(controller, "drives", ()))
        unknown = [d for d in drives if d not in ACTUATORS]
        if unknown:
            raise ValueError(f"controller {getattr(controller, 'name', controller)!r} drives {unknown}: known "
                             f"actuators are {', '.join(ACTUATORS)}")
        if "motor_torque" in drives and ("speed_reference" in drives or "added_torque" in drives):
            raise ValueError("a controller drives the top drive through its speed reference (optionally with an "
                             "added torque) or its motor torque, not both")
        ts, model = self.sample_time, self.model
        n_steps = int(round(duration / ts))
        if n_steps < 1:
            raise ValueError(f"duration = {duration} s is shorter than one drive sample ({ts} s)")
        n = n_steps + 1
        est_bytes = n * 8 * (2 * model.nx + model.ny + 40)
        if est_bytes > MAX_LOG_BYTES:
            raise ValueError(f"duration = {duration:g} s at {ts:g} s samples needs about {est_bytes / 2**30:.1f} GiB "
                             f"of log; the limit is {MAX_LOG_BYTES / 2**30:.0f} GiB: run shorter pieces")
        events = sorted(events, key=lambda e: e.t)
        params_at = [self.params]
        for ev in events:
            try:
                params_at.append(params_at[-1].replace(**ev.changes))
            except ParameterError as err:
                raise ParameterError(f"event at t = {ev.t:g} s: {err}") from None
        faults = tuple(faults)
        for fault in faults:
            if not isinstance(fault, SensorFault):
                raise ValueError(f"faults: {fault!r} is not a toolbox.rig.SensorFault")
        x = model.rest_state() if x0 is None else np.asarray(x0, float).ravel().copy()
        if x.shape != (model.nx,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x0 must be finite with shape ({model.nx},) for states {model.state_names}")
        if schedule is not None:
            speed_setpoint = schedule.speed if speed_setpoint is None else speed_setpoint
            flow_setpoint = schedule.flow if flow_setpoint is None else flow_setpoint
        ctx = self.context(controller_every, computation_delay, speed_setpoint, flow_setpoint, seed, design)
        # The drive passes the driller's set point on through its own ramp, for every strategy alike.
        ctx = dataclasses.replace(ctx, speed_setpoint=ramped_setpoint(
            ctx.speed_setpoint, n, ts, self.rig.drive.speed_reference_rate_limit, float(x[model.state_index(
                "top_drive_speed")])))
        return LoopRun(self, controller, estimator, ctx, n, x, events, params_at, faults, seed, duration,
                       controller_every, computation_delay, drives, schedule)

    def _truth_estimate(self, t: float, x: np.ndarray, p_vec: np.ndarray, b0_nominal: float | None = None) -> Estimate:
        """The plant's true state and rock factor as an exact estimate.

        The rock factor is the truth's b0 over ``b0_nominal``, the design basis' b0 (default: the plant's own at
        ``t = 0``): a plant drawn with another b0 than the designers' shows a rock factor != 1.
        """
        names = self.model.state_names + ("rock_factor",)
        rock = p_vec[self.model.parameter_names.index("b0")] / (self.params["b0"] if b0_nominal is None else b0_nominal)
        mean = np.append(x, rock)
        return Estimate(t, names, mean, np.zeros((len(names), len(names))), self.model.nx)


@dataclass(frozen=True, slots=True)
class Decision:
    """What the decide stage did at a sample: the request logged, the controller's wall time and status code."""

    requested: tuple[float, ...] | None = None
    wall_time: float = math.nan
    code: int = -1


@dataclass(frozen=True, slots=True)
class Actuation:
    """What the actuate stage applied over ``[t_k, t_k+1)``: :data:`ACTUATORS` and the :data:`LIMIT_NAMES` flags."""

    applied: tuple[float, ...]
    limits: tuple[bool, ...]


class LoopRun:
    """One closed-loop run in progress: the plant's state, the rig's, the controller's command and the logs.

    :meth:`sample` is one drive sample, stage by stage:

    ``sense`` (sensors, telemetry, faults) -> ``estimate`` -> ``decide`` (controller, hold, delay) ->
    ``actuate`` (drive, pump, limits) -> ``advance`` (the plant) -> ``log``.

    Each stage can be called alone (tests do); :meth:`finish` turns the logs into a
    :class:`ClosedLoopResult`.  Built by :meth:`ClosedLoop.start`.
    """

    def __init__(self, loop: ClosedLoop, controller, estimator, ctx: ControlContext, n: int, x: np.ndarray,
                 events: list, params_at: list, faults: tuple, seed: int, duration: float, controller_every: int,
                 computation_delay: int, drives: tuple, schedule=None):
        model, rig, ts = loop.model, loop.rig, loop.sample_time
        self.loop, self.model, self.rig, self.ts, self.n = loop, model, rig, ts, n
        self.controller, self.estimator, self.ctx = controller, estimator, ctx
        self.events, self.params_at, self.faults, self.schedule = events, params_at, faults, schedule
        self.i_wob = model.parameter_names.index("wob")
        self.seed, self.duration, self.drives = seed, duration, drives
        self.controller_every, self.computation_delay = controller_every, computation_delay
        self.delay_samples = computation_delay * controller_every
        self.controller_period = controller_every * ts
        self.drives_speed, self.drives_torque = "speed_reference" in drives, "motor_torque" in drives
        self.drives_flow, self.drives_added = "flow" in drives, "added_torque" in drives
        # Independent streams per noise source: adding a sensor never changes another's noise.
        rng_speed, rng_torque, rng_pressure, rng_telemetry = (np.random.default_rng(s) for s in
                                                              np.random.SeedSequence(seed).spawn(4))
        controller.reset(ctx)
        self.truth = estimator is TRUTH
        if estimator is not None and not self.truth:
            estimator.reset(ctx)
        self.p_vec = model.parameter_vector(loop.params)
        self.x = x
        self.i_td, self.i_bit = model.state_index("top_drive_speed"), model.state_index("bit_speed")
        self.u = model.default_input(loop.params.as_dict())
        self.u[:] = 0.0
        self.i_tm = model.input_index("motor_torque")
        self.i_flow = model.input_names.index("flow") if "flow" in model.input_names else None
        s = rig.sensors
        self.J_td = loop.params["top_drive_inertia"]
        self.a_w, self.a_t = lag_coefficient(ts, s.speed_filter_time), lag_coefficient(ts, s.torque_filter_time)
        w0 = float(x[self.i_td])
        self.drive = TopDrive(rig.drive, loop.params["motor_torque_limit"], loop.params["speed_loop_gain"],
                              loop.params["speed_loop_integral_gain"], ts, w0)
        running = schedule is None or schedule.pumps_on(0.0)
        q0 = min(max(ctx.flow_setpoint(0.0), rig.pump.minimum_flow), loop.rated_flow) if running else 0.0
        self.pump = MudPump(rig.pump, loop.rated_flow, ts, q0, running)
        self.telemetry = TelemetryChannel(rig.telemetry, ts, rng_telemetry, q0 >= rig.telemetry.telemetry_min_flow)
        self.lateral = (LateralSensor(model.state_names, loop.params["radial_clearance"], ts) if loop.config.lateral
                        else None)
        self.speed_noise = rng_speed.standard_normal(n) * s.speed_noise
        self.torque_noise = rng_torque.standard_normal(n) * s.torque_noise
        self.pressure_noise = rng_pressure.standard_normal(n) * s.pressure_noise
        self.speed_filtered = w0
        self.torque_filtered = 0.0
        self.active = Command()                  # the command in force (ZOH)
        self.pending: list[tuple[int, Command]] = []
        self.first_error = ""
        self.controller_errors = 0
        self.status, self.message, self.k_last = "completed", "", n - 1
        self.event_i, self.event_samples, self.schedule_done = 0, [], False
        self.last_good = {"top_drive_speed": w0, "surface_torque": 0.0, "standpipe_pressure": 0.0}
        self._allocate_logs()

    def _allocate_logs(self) -> None:
        n, model = self.n, self.model
        self.X = np.empty((n, model.nx))
        self.U = np.zeros((n, model.nu))
        self.measured = np.full((n, len(MEASUREMENT_NAMES)), np.nan)
        self.downhole = np.full((n, len(DOWNHOLE_NAMES)), np.nan)
        self.requested = np.full((n, len(ACTUATORS)), np.nan)
        self.applied = np.full((n, len(ACTUATORS)), np.nan)
        self.limits = np.zeros((n, len(LIMIT_NAMES)), bool)
        self.ctrl_time = np.full(n, np.nan)
        self.ctrl_status = np.full(n, -1, np.int8)
        self.setpoint = np.empty(n)
        self.wob = np.empty(n)
        self.pressure = np.full(n, np.nan)
        self.est_names: tuple[str, ...] | None = None
        self.est_mean = self.est_std = None
        self.est_ok = np.ones(n, bool)

    # -- the sample ------------------------------------------------------------------------------------
    def sample(self, k: int) -> bool:
        """Drive sample ``k``, stage by stage; ``False`` when the run has ended (last sample, or a failure)."""
        self.apply_events(k)
        self.X[k] = self.x
        measurement = self.sense(k)
        estimate = self.estimate(k, measurement)
        decision = self.decide(k, measurement, estimate)
        actuation = self.actuate(k, measurement) if k < self.n - 1 else None
        self.log(k, measurement, estimate, decision, actuation)
        return actuation is not None and self.advance(k)

    def apply_events(self, k: int) -> None:
        """The events due at sample ``k``: parameter events change the plant's parameters; the operating
        sequence sets the weight on bit and stops or starts the pumps."""
        t = k * self.ts
        while self.event_i < len(self.events) and self.events[self.event_i].t <= t + 1e-9 * self.ts:
            self.event_i += 1
            self.p_vec = self.model.parameter_vector(self.params_at[self.event_i])
            self.event_samples.append(k)
        schedule = self.schedule
        if schedule is not None:
            if schedule.drives_wob(t):
                self.p_vec[self.i_wob] = schedule.wob(t)
            elif not self.schedule_done:          # the sequence has ended: its last WOB holds (events may move it)
                self.p_vec[self.i_wob] = schedule.wob(schedule.end)
                self.schedule_done = True
            self.pump.running = schedule.pumps_on(t)
        self.wob[k] = self.p_vec[self.i_wob]

    def sense(self, k: int) -> Measurement:
        """The rig's sensors at sample ``k``: drive filters, noise, faults and the telemetry that arrived."""
        t, ts, x = k * self.ts, self.ts, self.x
        w_td = float(x[self.i_td])
        previous = self.speed_filtered
        self.speed_filtered = self.a_w * self.speed_filtered + (1.0 - self.a_w) * w_td
        self.torque_filtered = self.a_t * self.torque_filtered + (1.0 - self.a_t) * self.drive.torque
        accel = (self.speed_filtered - previous) / ts if k else 0.0
        flow = self.pump.flow
        self.telemetry.push(t, float(x[self.i_bit]), flow, None if self.lateral is None else self.lateral.reading(x))
        sample = self.telemetry.poll(t)
        word = self.telemetry.lateral if sample is not None else None
        readings = {"top_drive_speed": self.speed_filtered + self.speed_noise[k],
                    "surface_torque": self.torque_filtered - self.J_td * accel + self.torque_noise[k],
                    "standpipe_pressure": self.pressure_noise[k] + self.loop.standpipe_pressure(flow)}
        for fault in self.faults:
            readings[fault.signal] = fault.apply(t, readings[fault.signal], self.last_good[fault.signal], ts)
        for fault in self.faults:
            if not fault.t_start <= t < fault.t_end:
                self.last_good[fault.signal] = readings[fault.signal]
        return Measurement(t=t, top_drive_speed=readings["top_drive_speed"],
                           surface_torque=readings["surface_torque"], motor_torque=self.drive.torque, flow=flow,
                           standpipe_pressure=readings["standpipe_pressure"],
                           bit_speed_sample=None if sample is None else sample[0],
                           bit_speed_sample_time=None if sample is None else sample[1],
                           lateral_vibration_sample=None if word is None else word[0],
                           contact_sample=None if word is None else word[1])

    def estimate(self, k: int, measurement: Measurement) -> Estimate | None:
        """The estimator's update at sample ``k`` (the true state for ``TRUTH``; ``None`` without one)."""
        if self.truth:
            return self.loop._truth_estimate(measurement.t, self.x, self.p_vec, self.ctx.design.params["b0"])
        if self.estimator is not None:
            return self.estimator.update(measurement.t, measurement)
        return None

    def decide(self, k: int, measurement: Measurement, estimate: Estimate | None) -> Decision:
        """The controller's step (every ``controller_every`` samples), its delay and the hold of the command."""
        decision = Decision()
        if k % self.controller_every == 0 and k < self.n - 1:
            t = measurement.t
            c0 = _time.perf_counter()
            try:
                cmd = self.controller.step(t, measurement, estimate)
                if not isinstance(cmd, Command):
                    raise TypeError(f"step() returned {type(cmd).__name__}, not a Command")
                code = _COMMAND_CODES.get(cmd.status, 0)
            except Exception as err:  # a controller fault never loses the run: hold the last command
                self.controller_errors += 1
                self.first_error = self.first_error or f"t = {t:.6g} s: {type(err).__name__}: {err}"
                cmd, code = None, 2
            wall = _time.perf_counter() - c0
            requested = None
            if cmd is not None:
                requested = tuple(getattr(cmd, a) if a in self.drives and getattr(cmd, a) is not None else np.nan
                                  for a in ACTUATORS)
                if self.delay_samples == 0:
                    self.active = cmd
                else:
                    self.pending.append((k + self.delay_samples, cmd))
            decision = Decision(requested, wall, code)
        while self.pending and self.pending[0][0] <= k:
            self.active = self.pending.pop(0)[1]
        return decision

    def actuate(self, k: int, measurement: Measurement) -> Actuation:
        """The command in force through the drive and the pump; the plant's inputs for ``[t_k, t_k+1)``.

        A limit "acts" when it changes what a controller asked for over its own sample: the torque at the
        limit (however it got there: the drive's clip or a controller's own saturation), or a reference or
        flow the rate limiter cannot reach within one controller sample.
        """
        t, active = measurement.t, self.active
        added = active.added_torque if (self.drives_added and active.added_torque is not None) else 0.0
        if self.drives_torque:
            torque, ref, (f_torque, f_rate, f_range, f_torque_rate) = self.drive.step(
                measurement.top_drive_speed, motor_torque=active.motor_torque if active.motor_torque is not None else 0.0)
        else:
            target = (active.speed_reference if (self.drives_speed and active.speed_reference is not None)
                      else self.ctx.speed_setpoint(t))
            torque, ref, (f_torque, f_rate, f_range, f_torque_rate) = self.drive.step(
                measurement.top_drive_speed, speed_reference=target, added_torque=added,
                controller_period=self.controller_period)
        q_target = active.flow if (self.drives_flow and active.flow is not None) else self.ctx.flow_setpoint(t)
        flow, (q_range, q_rate, q_rating, q_refused) = self.pump.step(q_target, self.controller_period)
        self.u[self.i_tm] = torque
        if self.i_flow is not None:
            self.u[self.i_flow] = flow
        return Actuation((ref, torque, flow, added if self.drives_added else np.nan),
                         (f_torque, f_rate, f_range, q_range, q_rate, q_rating, f_torque_rate, q_refused))

    def advance(self, k: int) -> bool:
        """The plant over one drive sample with the inputs held; ``False`` (run partial) if it fails."""
        try:
            x = self.loop.simulator.make_step(self.x, self.u, self.p_vec)
        except IntegrationError as err:
            self.status, self.message, self.k_last = "partial", str(err), k
            return False
        if not np.all(np.isfinite(x)):
            self.status, self.message = "partial", f"non-finite plant state after t = {k * self.ts:.6g} s"
            self.k_last = k
            return False
        self.x = x
        return True

    def log(self, k: int, measurement: Measurement, estimate: Estimate | None, decision: Decision,
            actuation: Actuation | None) -> None:
        """Row ``k`` of every log."""
        m = measurement
        self.measured[k] = (m.top_drive_speed, m.surface_torque, m.motor_torque, m.flow, m.standpipe_pressure)
        self.pressure[k] = self.loop.standpipe_pressure(m.flow)
        if m.bit_speed_sample is not None:
            self.downhole[k] = (m.bit_speed_sample, m.bit_speed_sample_time,
                                *(np.nan if v is None else v for v in (m.lateral_vibration_sample, m.contact_sample)))
        self.setpoint[k] = self.ctx.speed_setpoint(m.t)
        if estimate is not None:
            if self.est_names is None:
                self.est_names = tuple(estimate.names)
                self.est_mean = np.full((self.n, len(self.est_names)), np.nan)
                self.est_std = np.full((self.n, len(self.est_names)), np.nan)
            self.est_mean[k] = estimate.mean
            self.est_std[k] = np.sqrt(np.maximum(np.diag(estimate.covariance), 0.0))
            self.est_ok[k] = estimate.consistent
        if decision.code != -1:
            self.ctrl_time[k], self.ctrl_status[k] = decision.wall_time, decision.code
            if decision.requested is not None:
                self.requested[k] = decision.requested
        if actuation is not None:
            self.applied[k] = actuation.applied
            self.limits[k] = actuation.limits
            self.U[k] = self.u

    # -- the result ------------------------------------------------------------------------------------
    def finish(self, wall: float) -> ClosedLoopResult:
        """The logs up to the last sample reached, as a :class:`ClosedLoopResult`."""
        loop, ts = self.loop, self.ts
        m = self.k_last + 1
        applied, U, limits = self.applied, self.U, self.limits
        applied[m - 1] = applied[m - 2] if m > 1 else applied[m - 1]
        U[m - 1] = U[m - 2] if m > 1 else U[m - 1]
        counters = {"flow_clipped_by_rating": 0, "flow_clipped_by_range": 0, "flow_rate_limited": 0,
                    "motor_torque_limited": 0, "speed_reference_rate_limited": 0,
                    "controller_errors": self.controller_errors, "motor_torque_rate_limited": 0,
                    "flow_refused_below_minimum": 0, "telemetry_words_lost": self.telemetry.words_lost}
        for key, col in (("motor_torque_limited", 0), ("speed_reference_rate_limited", 1),
                         ("flow_clipped_by_range", 3), ("flow_rate_limited", 4), ("flow_clipped_by_rating", 5),
                         ("motor_torque_rate_limited", 6), ("flow_refused_below_minimum", 7)):
            counters[key] = int(limits[:m, col].sum())
        n = self.n
        if self.est_names is None:
            est_names, est_mean, est_std = (), np.zeros((n, 0)), np.zeros((n, 0))
        else:
            est_names, est_mean, est_std = self.est_names, self.est_mean, self.est_std
        plant = self._plant_result(m, wall)
        meta = {"wall_time_s": wall, "seed": self.seed, "drive_sample_time": ts,
                "controller_sample_time": self.controller_period, "computation_delay_s": self.ctx.computation_delay,
                "duration_s": self.duration, "controller_drives": list(self.drives), "counters": counters,
                # the designers' b0: the reference of the rock factor (controllers.estimation.rock_factor_truth)
                "design_b0": float(self.ctx.design.params["b0"]),
                "first_controller_error": self.first_error, "rated_flow": loop.rated_flow, "rig": loop.rig.as_dict(),
                "config": dataclasses.asdict(loop.config),
                "events": [{"t": e.t, "changes": dict(e.changes)} for e in self.events],
                "faults": [dataclasses.asdict(f) for f in self.faults],
                "limits": drive_limits(loop.rig, loop.params["motor_torque_limit"]),
                "sequence": None if self.schedule is None else self.schedule.as_dict(),
                "tool": getattr(loop.tool, "name", type(loop.tool).__name__) if loop.tool is not None else None}
        controller, estimator = self.controller, self.estimator
        return ClosedLoopResult(
            time=ts * np.arange(m), plant=plant, measured=self.measured[:m], downhole=self.downhole[:m],
            requested=self.requested[:m], applied=applied[:m], limits=limits[:m], estimate_names=est_names,
            estimates=est_mean[:m], estimate_std=est_std[:m], estimate_consistent=self.est_ok[:m],
            controller_time=self.ctrl_time[:m], controller_status=self.ctrl_status[:m],
            setpoint=self.setpoint[:m], standpipe_pressure=self.pressure[:m], wob=self.wob[:m],
            controller=getattr(controller, "name", type(controller).__name__),
            estimator="none" if estimator is None else getattr(estimator, "name", type(estimator).__name__),
            status=self.status, message=self.message, meta=meta)

    def _plant_result(self, m: int, wall: float) -> SimulationResult:
        """The plant's trajectory as a SimulationResult (inputs: the interval that ends at t_k); outputs with
        the parameters in force at each sample (events change them mid-run)."""
        loop, model, U = self.loop, self.model, self.U
        U_end = np.vstack([U[:1], U[:m - 1]]) if m > 1 else U[:1]
        Xm = self.X[:m]
        Y = np.empty((m, model.ny))
        starts = [0] + [k for k in self.event_samples if k < m] + [m]
        for seg, (a, b) in enumerate(zip(starts[:-1], starts[1:])):
            if b > a:
                pv = np.tile(model.parameter_vector(self.params_at[seg])[:, None], (1, b - a))
                pv[self.i_wob] = self.wob[a:b]          # the weight on bit of each sample (a sequence ramps it)
                Y[a:b] = np.asarray(model.output_function()(Xm[a:b].T, U_end[a:b].T, pv)).reshape(model.ny, -1).T
        sim = loop.simulator
        return SimulationResult(self.ts * np.arange(m), Xm, Y, U_end, model.state_names, model.state_units,
                                model.output_names, model.output_units, model.input_names, model.input_units,
                                loop.params.as_dict(), {"name": model.name, "coupling": loop.config.coupling},
                                {"solver": sim.solver, "rtol": sim.rtol, "atol": sim.atol, "dt": self.ts,
                                 "wall_time_s": wall})
