"""Frequency responses, margins, poles and damping of the linearised plant.

The transfer paths classical top-drive design needs (:data:`PATHS`):

=========================  ==========================================  ===========================
name                       plant (``ModelConfig``)                     input -> output
=========================  ==========================================  ===========================
``speed->bit_speed``       ideal speed source (the paper)              top_drive_speed -> bit_speed
``motor_torque->bit_speed`` top-drive inertia, torque input             motor_torque -> bit_speed
``motor_torque->top_drive_speed``  same                                motor_torque -> top_drive_speed
``speed->surface_torque``  ideal speed source                          top_drive_speed -> surface_torque
``bit_torque->bit_speed``  speed source + bit disturbance torque       bit_torque_disturbance -> bit_speed
``flow->bit_speed``        bit DOF + averaged oscillator (if built)    flow -> bit_speed
=========================  ==========================================  ===========================

``bit_torque->bit_speed`` is the path of the oscillator's torque (an external
torque at the bit).  ``flow->bit_speed`` goes through the averaged bit-rock
law of ``toolbox/averaged.py`` (``ModelConfig(bit_dof=True,
oscillator="averaged")``); until that module exists it raises ImportError.

Margins (:func:`loop_margins`) are python-control's ``stability_margins`` of
an open loop ``L`` under unity negative feedback: gain margin [-] (absolute,
not dB) at the phase crossover, phase margin [deg] at the gain crossover, the
stability margin ``1/max|S|``.  For a *plant* path such as
``speed->bit_speed`` they are the margins of closing that path with unit gain
(bit speed fed back to the top-drive speed command); the classical design
study (``studies/classical_design.py``) computes them for ``L = C P``.
Figures use python-control's own ``bode_plot`` / ``nyquist_plot``: rad/s on
the frequency axis, magnitude as a ratio (log axis), phase in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import control
import numpy as np

from .linearize import LinearModel, linearize
from .model import ModelConfig
from .parameters import PlantParameters

__all__ = ["PATHS", "PathSpec", "plant_path", "FrequencyResponse", "frequency_response", "Margins",
           "loop_margins", "PoleTable", "poles_damping", "bode_figure", "nyquist_figure", "path_report",
           "DEFAULT_OMEGA"]

#: Default frequency grid [rad/s]: 0.01-100 rad/s covers the first torsional mode
#: (0.83 rad/s), the top-drive speed loop and the lateral mode (25 rad/s).
DEFAULT_OMEGA = np.logspace(-2, 2, 800)


@dataclass(frozen=True)
class PathSpec:
    """One transfer path: the model structure and the input/output names."""

    name: str
    top_drive: str
    input: str
    output: str
    bit_dof: bool = False
    oscillator: str = "off"
    disturbance: bool = False


PATHS: dict[str, PathSpec] = {s.name: s for s in (
    PathSpec("speed->bit_speed", "speed", "top_drive_speed", "bit_speed"),
    PathSpec("motor_torque->bit_speed", "torque", "motor_torque", "bit_speed"),
    PathSpec("motor_torque->top_drive_speed", "torque", "motor_torque", "top_drive_speed"),
    PathSpec("speed->surface_torque", "speed", "top_drive_speed", "surface_torque"),
    PathSpec("bit_torque->bit_speed", "speed", "bit_torque_disturbance", "bit_speed", disturbance=True),
    PathSpec("flow->bit_speed", "speed", "flow", "bit_speed", bit_dof=True, oscillator="averaged"),
)}


def plant_path(name: str, params: PlantParameters, *, coupling: str = "none", string_elements: int = 1,
               bit_rock: str = "tucker-wang", wob: float | None = None, speed: float | None = None,
               flow: float | None = None) -> LinearModel:
    """The SISO linear model of a path of :data:`PATHS` at an operating point.

    Raises
    ------
    ValueError
        Unknown path name.
    ImportError
        ``flow->bit_speed`` before the averaged oscillator model exists.
    """
    if name not in PATHS:
        raise ValueError(f"unknown path '{name}' (known: {', '.join(PATHS)})")
    s = PATHS[name]
    cfg = ModelConfig(coupling=coupling, bit_rock=bit_rock, string_elements=string_elements,
                      top_drive=s.top_drive, bit_dof=s.bit_dof, oscillator=s.oscillator)
    lin = linearize(cfg, params, wob=wob, speed=speed, flow=flow, add_bit_torque=s.disturbance)
    return lin.select([s.input], [s.output])


@dataclass(frozen=True)
class FrequencyResponse:
    """A SISO frequency response.

    Attributes
    ----------
    omega : ndarray, shape (n,)
        Frequencies [rad/s].
    magnitude : ndarray, shape (n,)
        |G(j omega)| [output unit / input unit].
    phase : ndarray, shape (n,)
        Unwrapped phase [deg].
    input, output, input_unit, output_unit : str
    """

    omega: np.ndarray
    magnitude: np.ndarray
    phase: np.ndarray
    input: str
    output: str
    input_unit: str
    output_unit: str

    @property
    def peak(self) -> tuple[float, float]:
        """(peak magnitude, its frequency [rad/s])."""
        i = int(np.argmax(self.magnitude))
        return float(self.magnitude[i]), float(self.omega[i])


def frequency_response(lin: LinearModel, omega: np.ndarray | None = None) -> FrequencyResponse:
    """Frequency response of a SISO :class:`LinearModel` (python-control ``frequency_response``)."""
    if lin.sys.ninputs != 1 or lin.sys.noutputs != 1:
        raise ValueError(f"frequency_response needs a SISO model; select one input and one output "
                         f"(has inputs {lin.input_names}, outputs {lin.output_names})")
    omega = DEFAULT_OMEGA if omega is None else np.asarray(omega, float)
    resp = control.frequency_response(lin.sys, omega)
    mag = np.asarray(resp.magnitude).reshape(-1)
    phase = np.degrees(np.unwrap(np.asarray(resp.phase).reshape(-1)))
    if phase.size:  # start in (-180, 180]
        phase = phase - 360.0 * np.ceil((phase[0] - 180.0) / 360.0)
    return FrequencyResponse(np.asarray(resp.omega), mag, phase, lin.input_names[0], lin.output_names[0],
                             lin.input_units[0], lin.output_units[0])


@dataclass(frozen=True)
class Margins:
    """Classical margins of an open loop ``L`` under unity negative feedback.

    Attributes
    ----------
    gain_margin : float
        [-] (ratio; ``inf`` if the phase never crosses -180 deg).
    phase_margin : float
        [deg] (``inf`` if |L| never crosses 1).
    stability_margin : float
        ``min |1 + L|`` = 1 / max |S| [-].
    phase_crossover, gain_crossover, stability_margin_frequency : float
        Frequencies [rad/s] (``nan`` if none).
    open_loop_unstable_poles : int
        Poles of L in the open right half-plane (Nyquist: the closed loop is stable iff
        the plot encircles -1 this many times counter-clockwise).
    closed_loop_stable : bool
        From the closed-loop poles (the margins alone do not say this when L is unstable).
    """

    gain_margin: float
    phase_margin: float
    stability_margin: float
    phase_crossover: float
    gain_crossover: float
    stability_margin_frequency: float
    open_loop_unstable_poles: int
    closed_loop_stable: bool

    @property
    def gain_margin_db(self) -> float:
        return float(20 * np.log10(self.gain_margin)) if np.isfinite(self.gain_margin) else float("inf")

    def as_dict(self) -> dict:
        return {"gain_margin": self.gain_margin, "gain_margin_db": self.gain_margin_db,
                "phase_margin_deg": self.phase_margin, "stability_margin": self.stability_margin,
                "phase_crossover_rad_s": self.phase_crossover, "gain_crossover_rad_s": self.gain_crossover,
                "stability_margin_frequency_rad_s": self.stability_margin_frequency,
                "open_loop_unstable_poles": self.open_loop_unstable_poles,
                "closed_loop_stable": self.closed_loop_stable}


def loop_margins(L: control.LTI | LinearModel) -> Margins:
    """Margins of the open loop ``L`` (SISO) under unity negative feedback."""
    sys = L.sys if isinstance(L, LinearModel) else L
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(sys)
    # min |1 + L| on a dense grid (python-control's sm can miss the minimum of a
    # high-gain loop); the grid spans the loop's poles and zeros by 3 decades.
    pz = np.concatenate([np.abs(control.poles(sys)), np.abs(control.zeros(sys))])
    pz = pz[np.isfinite(pz) & (pz > 0)]
    lo, hi = (np.log10(pz.min()) - 3, np.log10(pz.max()) + 3) if pz.size else (-3.0, 3.0)
    w = np.logspace(lo, hi, 4000)
    dist = np.abs(1 + np.asarray(control.frequency_response(sys, w).complex).reshape(-1))
    k = int(np.argmin(dist))
    sm, wms = float(min(dist[k], 1.0)), float(w[k]) if dist[k] < 1.0 else float("inf")
    ol = np.asarray(control.poles(sys))
    cl = np.asarray(control.poles(control.feedback(sys, 1)))
    return Margins(float(gm), float(pm), float(sm), float(wpc), float(wgc), float(wms),
                   int(np.sum(ol.real > 1e-12)), bool(np.all(cl.real < 0)))


@dataclass(frozen=True)
class PoleTable:
    """Poles with natural frequency and damping (python-control ``damp``).

    Attributes
    ----------
    poles : ndarray, shape (n,), complex
        [1/s], sorted by natural frequency.
    natural_frequency : ndarray, shape (n,)
        |p| [rad/s].
    damping : ndarray, shape (n,)
        -Re(p)/|p| [-] (negative = unstable).
    """

    poles: np.ndarray
    natural_frequency: np.ndarray
    damping: np.ndarray

    @property
    def frequency_hz(self) -> np.ndarray:
        """Damped frequency |Im p| / (2 pi) [Hz]."""
        return np.abs(self.poles.imag) / (2 * np.pi)

    @property
    def stable(self) -> bool:
        return bool(np.all(self.poles.real < 0))

    def rows(self) -> list[dict]:
        return [{"re": float(p.real), "im": float(p.imag), "wn_rad_s": float(w), "zeta": float(z)}
                for p, w, z in zip(self.poles, self.natural_frequency, self.damping)]


def poles_damping(sys: control.LTI | LinearModel) -> PoleTable:
    """Poles, natural frequencies and damping ratios of a linear system."""
    sys = sys.sys if isinstance(sys, LinearModel) else sys
    wn, zeta, poles = control.damp(sys, doprint=False)
    order = np.argsort(wn, kind="stable")
    return PoleTable(np.asarray(poles)[order], np.asarray(wn)[order], np.asarray(zeta)[order])


def bode_figure(systems: Sequence[control.LTI] | control.LTI, path: str | Path | None = None, *,
                omega: np.ndarray | None = None, labels: Sequence[str] | None = None,
                display_margins: bool | str = False, title: str | None = None):
    """Bode plot with python-control's conventions; saved to ``path`` if given. Returns the figure."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    systems = list(systems) if isinstance(systems, (list, tuple)) else [systems]
    omega = DEFAULT_OMEGA if omega is None else omega
    fig = plt.figure(figsize=(7.5, 6))
    resp = [control.frequency_response(s, omega) for s in systems]
    kwargs = {"display_margins": display_margins} if display_margins else {}
    cplt = control.bode_plot(resp, label=list(labels) if labels else None, title=title, wrap_phase=True,
                             **kwargs)
    fig = cplt.figure
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
    return fig


def nyquist_figure(systems: Sequence[control.LTI] | control.LTI, path: str | Path | None = None, *,
                   omega: np.ndarray | None = None, labels: Sequence[str] | None = None,
                   title: str | None = None):
    """Nyquist plot (python-control ``nyquist_plot``, unit circle shown); saved if ``path``."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    systems = list(systems) if isinstance(systems, (list, tuple)) else [systems]
    plt.figure(figsize=(6.5, 6))
    kw = {"omega": omega} if omega is not None else {}
    resp = [control.nyquist_response(s, **kw) for s in systems]
    cplt = control.nyquist_plot(resp, label=list(labels) if labels else None, unit_circle=True,
                                title=title)
    fig = cplt.figure
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
    return fig


def path_report(params: PlantParameters, names: Sequence[str] | None = None, *, coupling: str = "none",
                string_elements: int = 1, out_dir: str | Path | None = None,
                omega: np.ndarray | None = None) -> dict:
    """Poles, damping, peak gain and margins of several paths; Bode/Nyquist figures in ``out_dir``.

    Paths whose model cannot be built yet (``flow->bit_speed`` before the averaged model)
    are reported with ``"skipped": reason``.
    """
    names = list(PATHS) if names is None else list(names)
    report: dict = {}
    systems, labels = [], []
    for n in names:
        try:
            lin = plant_path(n, params, coupling=coupling, string_elements=string_elements)
        except ImportError as err:
            report[n] = {"skipped": f"model not available: {err}"}
            continue
        fr = frequency_response(lin, omega)
        peak, w_peak = fr.peak
        report[n] = {"input": fr.input, "output": fr.output, "units": f"{fr.output_unit} / {fr.input_unit}",
                     "dc_gain": float(np.real(control.dcgain(lin.sys))), "peak_gain": peak,
                     "peak_frequency_rad_s": w_peak, "poles": poles_damping(lin).rows()}
        if fr.input_unit == fr.output_unit:  # a loop can be closed with unit gain
            report[n]["margins_unity_feedback"] = loop_margins(lin).as_dict()
        systems.append(lin.sys)
        labels.append(n)
    if out_dir is not None and systems:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for sys_, lab in zip(systems, labels):
            stem = lab.replace("->", "_to_")
            bode_figure(sys_, out / f"bode_{stem}.png", omega=omega, labels=[lab], title=f"Bode: {lab}")
        if "speed->bit_speed" in labels:
            nyquist_figure(systems[labels.index("speed->bit_speed")], out / "nyquist_speed_to_bit_speed.png",
                           labels=["speed->bit_speed"], title="Nyquist: top-drive speed -> bit speed")
    return report
