"""Scalar metrics of a simulated drill-string response (stick-slip and whirl).

:func:`compute_metrics` reduces a :class:`~toolbox.simulation.SimulationResult`
to a frozen :class:`Metrics` record over an analysis window (by default the
last 30 % of the run).  :func:`whirl_spectrogram` gives the time-frequency
picture of the lateral motion used in the figures (the paper's Fig. 4).

All quantities are SI (rad/s, s, m, N, Hz).  A field is ``None`` where it is
undefined: lateral fields of a torsion-only run, the stick-slip period when
there is no stick-slip cycle, the whirl frequency when the BHA does not move.

Conventions and pitfalls (see ``shared/seeds/README.md``, "Seed 001"):

* **Stick is creep.** The Tucker-Wang law (tanh regularisation) acts as a
  steep viscous damper near zero speed: in the severe cases the bit creeps at
  0.1-0.2 rad/s while the string winds up and never falls below 0.1 rad/s.
  A 0.1 rad/s threshold therefore reports *no* stick at all.  Two stick
  fractions are reported: ``stick_fraction`` at ``stick_threshold``
  (default 0.1 rad/s) and ``stick_fraction_creep`` at ``creep_threshold``
  (default 0.5 rad/s), which catches the creep.
* **The period does not depend on a threshold.** ``stick_slip_period`` is the
  mean time between successive upward crossings of the window's mean bit
  speed (with hysteresis), so it is independent of the stick thresholds.
* **Two SSI variants exist in the literature.**  ``ssi`` is
  ``(max - min) / (2 mean)``; ``ssi_peak_to_mean`` is ``(max - min) / mean``
  (twice ``ssi``).  Thresholds quoted for one do not apply to the other.
* **Whirl sign.** ``z = x + i y`` with the bit turning in the positive
  (counter-clockwise) sense: a positive frequency is forward whirl, a
  negative one backward whirl.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

__all__ = [
    "Metrics",
    "compute_metrics",
    "closed_loop_metrics",
    "impacts_per_minute",
    "verdict",
    "FREE_SSI",
    "FREE_CONTACT_FRACTION",
    "FREE_SPEED_ERROR",
    "VERDICT_CRITERIA",
    "field_kpis",
    "slow_speed",
    "slow_result",
    "whirl_spectrogram",
    "whirl_frequency",
    "stick_slip_period",
    "lateral_natural_frequency_hz",
    "rolling_frequency_hz",
    "DEFAULT_WINDOW_FRACTION",
    "MIN_WINDOW_SAMPLES",
    "METRIC_UNITS",
]

#: Fraction of the run analysed when no ``window_start`` is given (the last 30 %).
DEFAULT_WINDOW_FRACTION = 0.3
#: Fewest samples an analysis window may hold.
MIN_WINDOW_SAMPLES = 16

#: The verdict (issue 16): a run is **free** only if all three criteria hold over the metrics window.
#: No stick-slip: SSI (half peak-to-peak over mean) below this [-].
FREE_SSI = 0.2
#: No sustained contact: share of the window in wall contact below this [-] (and the whirl not backward).
FREE_CONTACT_FRACTION = 0.05
#: The bit turns at the set point: |mean bit speed - set point| / set point below this [-].
FREE_SPEED_ERROR = 0.10
#: The names :func:`verdict` gives the failing criteria, in this order.
VERDICT_CRITERIA = ("stick-slip", "backward whirl", "sustained contact", "bit speed off set point", "run incomplete",
                    "controller errors")

#: SI unit of every metric key of :meth:`Metrics.as_dict`, of ``stickslip simulate``'s extra keys and of
#: :func:`closed_loop_metrics` ("-" for a ratio or fraction, "" for a count or a label).
METRIC_UNITS: dict[str, str] = {
    "window_start": "s", "window_end": "s", "ssi": "-", "ssi_peak_to_mean": "-", "stick_fraction": "-",
    "stick_fraction_creep": "-", "stick_threshold": "rad/s", "creep_threshold": "rad/s", "stick_slip_period": "s",
    "stick_slip_cycles": "", "min_bit_speed": "rad/s", "mean_bit_speed": "rad/s", "max_bit_speed": "rad/s",
    "whirl_frequency_hz": "Hz", "contact_fraction": "-", "contact_force_threshold": "N",
    "max_radial_displacement": "m", "mean_radial_displacement": "m", "lateral_natural_frequency_hz": "Hz",
    "rolling_frequency_hz": "Hz", "wall_time_s": "s", "flow_lps": "L/s", "ssi_slow": "-",
    "stick_fraction_slow": "-", "stick_fraction_creep_slow": "-", "min_bit_speed_slow": "rad/s",
    "max_bit_speed_slow": "rad/s",
    # closed loop
    "bit_speed_error": "-", "peak_surface_torque": "N m", "peak_motor_torque": "N m",
    "peak_surface_torque_run": "N m", "peak_motor_torque_run": "N m", "mean_flow_lps": "L/s", "pump_energy_J": "J",
    "top_drive_energy_J": "J", "controller_time_median_ms": "ms", "controller_time_max_ms": "ms",
    "fallback_steps": "", "controller_errors": "", "startup_steps": "", "startup_end_s": "s",
    "wall_contact_time_run_s": "s", "max_radial_displacement_run": "m", "peak_bit_speed_run": "rad/s",
    "estimator_bit_speed_rms_error": "rad/s",
    "flow_clipped_by_rating": "", "motor_torque_limited_samples": "", "motor_torque_rate_limited_samples": "",
    "circulation_energy_J": "J", "oscillator_energy_J": "J", "min_flow_lps": "L/s", "flow_refused_samples": "",
    "time_to_quench_s": "s", "backspin_time_s": "s", "peak_surface_torque_to_make_up": "-", "surface_rpm_swing": "rpm",
    "motor_torque_chatter_Nm_per_s": "N m/s",
    "status": "",
    # the verdict (issue 16)
    "impacts_per_minute": "1/min", "backward_whirl": "", "free": "", "verdict": "", "speed_setpoint_rpm": "rpm",
}

_EQ13_NAMES = ("youngs_modulus", "area_moment", "bha_length", "wob", "b0", "b1", "b2", "b3", "bha_mass")
_EQ14_NAMES = ("bha_outer_diameter", "radial_clearance")


@dataclass(frozen=True)
class Metrics:
    """Scalar metrics of one run over an analysis window.

    Attributes
    ----------
    window_start, window_end : float
        Analysis window [s] (absolute simulation time).
    ssi : float or None
        Stick-slip index ``(max - min) / (2 mean)`` of the bit speed over the
        window [-]; ``None`` if the mean bit speed is not positive.
    ssi_peak_to_mean : float or None
        The other common variant, ``(max - min) / mean`` [-] (= 2 ``ssi``).
    stick_fraction : float
        Fraction of window samples with bit speed below ``stick_threshold`` [-].
    stick_fraction_creep : float
        Fraction of window samples with bit speed below ``creep_threshold`` [-]
        (catches the 0.1-0.2 rad/s creep of the tanh law).
    stick_threshold, creep_threshold : float
        The thresholds used [rad/s].
    stick_slip_period : float or None
        Mean time between successive upward crossings of the mean bit speed
        [s]; ``None`` if fewer than two full cycles lie in the window or the
        oscillation is negligible (``ssi`` below ``min_oscillation_ssi``).
    stick_slip_cycles : float
        Number of full cycles the period was averaged over (0 if none).
    min_bit_speed, mean_bit_speed, max_bit_speed : float
        Bit speed statistics over the window [rad/s].
    whirl_frequency_hz : float or None
        Dominant frequency of ``z = x + i y`` [Hz] (complex FFT of the window,
        mean removed); negative = backward whirl.  ``None`` without lateral
        states or if the orbit does not move (rms about its centre below
        ``min_whirl_amplitude``).
    contact_fraction : float or None
        Fraction of window samples in wall contact [-]: ``contact_force`` above
        ``contact_force_threshold``; if the run has no ``contact_force`` output,
        ``r >= radial_clearance``.  ``None`` without lateral states.
    contact_force_threshold : float
        The force threshold used [N].
    max_radial_displacement, mean_radial_displacement : float or None
        Largest and mean ``r = |z|`` over the window [m].
    lateral_natural_frequency_hz : float or None
        Eq. 13, ``sqrt(k(phi')/m_t) / (2 pi)`` [Hz] with ``k`` of Eq. 5
        evaluated at the window's mean bit speed (T_bit included); ``None``
        if parameters are missing or ``k <= 0``.
    rolling_frequency_hz : float or None
        Eq. 14, ``-R_co phi' / r_c / (2 pi)`` [Hz] with the window's mean bit
        speed (the mean ``bha_speed`` if the run has a separate bit degree of
        freedom) and ``R_co = D_co / 2``; ``None`` if parameters are missing.
    impacts_per_minute : float or None
        Wall impacts per minute over the window [1/min]: onsets of contact (a
        sample in contact after one that is not), see :func:`impacts_per_minute`.
        A BHA rolling on the wall all the window long makes none (it is in
        *sustained* contact).  ``None`` without lateral states.
    """

    window_start: float
    window_end: float
    ssi: float | None
    ssi_peak_to_mean: float | None
    stick_fraction: float
    stick_fraction_creep: float
    stick_threshold: float
    creep_threshold: float
    stick_slip_period: float | None
    stick_slip_cycles: float
    min_bit_speed: float
    mean_bit_speed: float
    max_bit_speed: float
    whirl_frequency_hz: float | None
    contact_fraction: float | None
    contact_force_threshold: float
    max_radial_displacement: float | None
    mean_radial_displacement: float | None
    lateral_natural_frequency_hz: float | None
    rolling_frequency_hz: float | None
    impacts_per_minute: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        """Field name -> plain ``float`` or ``None`` (JSON-serialisable).

        The keys ``ssi``, ``stick_fraction``, ``mean_bit_speed``,
        ``max_bit_speed``, ``min_bit_speed``, ``stick_slip_period``,
        ``whirl_frequency_hz``, ``contact_fraction`` and
        ``max_radial_displacement`` are a public (command-line) contract.
        """
        out: dict[str, float | None] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = None if v is None else float(v)
        return out


# ------------------------------------------------------------------------------------------------
# Building blocks (usable on plain arrays)
# ------------------------------------------------------------------------------------------------
def stick_slip_period(time: np.ndarray, speed: np.ndarray, hysteresis: float = 0.1) -> tuple[float | None, int]:
    """Period of an oscillation from upward crossings of its mean level.

    Parameters
    ----------
    time : ndarray, shape (n,)
        Sample times [s], increasing.
    speed : ndarray, shape (n,)
        Signal (bit speed [rad/s]).
    hysteresis : float
        A crossing counts only after the signal has been below
        ``mean - hysteresis * (max - min)`` since the previous one, so that
        noise around the mean level does not produce spurious crossings [-].

    Returns
    -------
    period : float or None
        Mean time between successive crossings [s] (crossing times linearly
        interpolated); ``None`` if fewer than three crossings (two full
        cycles) are found.
    cycles : int
        Number of full cycles averaged over.
    """
    t = np.asarray(time, float)
    s = np.asarray(speed, float)
    if t.shape != s.shape or t.ndim != 1:
        raise ValueError(f"time and speed must be 1-D of equal length, got {t.shape} and {s.shape}")
    level = float(np.mean(s))
    low = level - hysteresis * float(np.ptp(s))
    crossings: list[float] = []
    # Indices where the signal goes from below the mean level to at/above it.
    up = np.flatnonzero((s[:-1] < level) & (s[1:] >= level))
    below_idx = np.flatnonzero(s < low)
    last = -1
    for i in up:
        # armed if the signal was below the low level at some sample in (last, i]
        j = np.searchsorted(below_idx, last + 1)
        armed = j < len(below_idx) and below_idx[j] <= i
        if armed:
            frac = (level - s[i]) / (s[i + 1] - s[i])
            crossings.append(float(t[i] + frac * (t[i + 1] - t[i])))
            last = i
    if len(crossings) < 3:
        return None, max(len(crossings) - 1, 0)
    c = np.asarray(crossings)
    return float(np.mean(np.diff(c))), len(c) - 1


def whirl_frequency(time: np.ndarray, z: np.ndarray, min_amplitude: float = 1e-6) -> float | None:
    """Dominant frequency [Hz] of a complex lateral signal ``z = x + i y``.

    The mean of ``z`` over the window is removed before the FFT.  A whirl
    orbit centred on the borehole axis has a window mean of order
    ``a / (pi N)`` for ``N`` whirl cycles of radius ``a`` (the unfinished
    last cycle), so removing it does not bias the peak; a static offset (a
    BHA resting on the wall, gravity sag) would otherwise put the largest
    peak at 0 Hz and mask the whirl.  A Hann window and 4x zero padding are
    used and the peak is refined by parabolic interpolation of the log
    magnitude, so the estimate is well inside the FFT resolution ``1/T``.

    Parameters
    ----------
    time : ndarray, shape (n,)
        Uniformly spaced sample times [s].
    z : ndarray, shape (n,), complex
        Lateral position ``x + i y`` [m].
    min_amplitude : float
        If the rms of ``z - mean(z)`` is below this [m], there is no whirl
        and ``None`` is returned.

    Returns
    -------
    float or None
        Frequency of the largest spectral peak [Hz]; negative = backward whirl
        (against the bit's positive rotation).
    """
    t = np.asarray(time, float)
    zc = np.asarray(z, complex)
    if t.shape != zc.shape or t.ndim != 1 or len(t) < MIN_WINDOW_SAMPLES:
        raise ValueError(f"time and z must be 1-D of equal length >= {MIN_WINDOW_SAMPLES}, "
                         f"got {t.shape} and {zc.shape}")
    dt = float(t[1] - t[0])
    zc = zc - zc.mean()
    if float(np.sqrt(np.mean(np.abs(zc) ** 2))) < min_amplitude:
        return None
    n = len(zc)
    nfft = 1 << int(math.ceil(math.log2(4 * n)))
    spec = np.abs(np.fft.fft(zc * np.hanning(n), nfft))
    k = int(np.argmax(spec))
    delta = 0.0
    if spec[k] > 0:
        a, b, c = (np.log(max(spec[(k + d) % nfft], 1e-300)) for d in (-1, 0, 1))
        denom = a - 2 * b + c
        if denom < 0:
            delta = 0.5 * (a - c) / denom
    freq = np.fft.fftfreq(nfft, dt)
    df = 1.0 / (nfft * dt)
    return float(freq[k] + delta * df)


def impacts_per_minute(time: np.ndarray, in_contact: np.ndarray) -> float:
    """Wall impacts per minute [1/min]: onsets of contact (a sample in contact after one that is not).

    Parameters
    ----------
    time : ndarray, shape (n,)
        Sample times [s], increasing, n >= 2.
    in_contact : ndarray of bool, shape (n,)
        Whether the BHA touches the wall at each sample.

    Returns
    -------
    float
        Onsets divided by the span ``time[-1] - time[0]`` in minutes.  Contact that lasts the whole
        span (rolling) counts none: it is sustained contact, not impacts.
    """
    t = np.asarray(time, float)
    c = np.asarray(in_contact, bool)
    if t.shape != c.shape or t.ndim != 1 or len(t) < 2 or not t[-1] > t[0]:
        raise ValueError(f"time and in_contact must be 1-D of equal length >= 2 over a positive span, "
                         f"got {t.shape} and {c.shape}")
    onsets = int(np.sum(c[1:] & ~c[:-1]))
    return 60.0 * onsets / float(t[-1] - t[0])


def _param(params: Any, name: str) -> float:
    if isinstance(params, Mapping):
        return float(params[name])
    return float(params[name])  # PlantParameters supports flat-name indexing


def _has_params(params: Any, names: tuple[str, ...]) -> bool:
    if params is None:
        return False
    try:
        for n in names:
            _param(params, n)
    except (KeyError, ValueError, TypeError):
        return False
    return True


def lateral_natural_frequency_hz(params: Any, bit_speed: float = 0.0, include_bit_torque: bool = True) -> float | None:
    """Eq. 13: ``sqrt(k(phi') / m_t) / (2 pi)`` [Hz].

    Parameters
    ----------
    params : PlantParameters or mapping
        Flat parameter names -> values (``youngs_modulus``, ``area_moment``,
        ``bha_length``, ``wob``, ``b0``..``b3``, ``bha_mass``).
    bit_speed : float
        Bit speed [rad/s] at which the Tucker-Wang torque of Eq. 5 is evaluated.
    include_bit_torque : bool
        ``False`` drops the T_bit term of Eq. 5 (the WOB term only).

    Returns
    -------
    float or None
        The frequency [Hz]; ``None`` if ``k <= 0`` (buckled).

    Notes
    -----
    With Table 1 this gives 3.99 Hz at 220 kN with T_bit = 0 and 3.98 Hz with
    it, not the 3.89 Hz printed in the paper (seeds README, item 8).
    """
    from .parameters import tucker_wang_torque
    E, I_a, L = (_param(params, n) for n in ("youngs_modulus", "area_moment", "bha_length"))
    wob, m_t = _param(params, "wob"), _param(params, "bha_mass")
    t_bit = 0.0
    if include_bit_torque:
        t_bit = float(tucker_wang_torque(float(bit_speed), wob, *(_param(params, n) for n in ("b0", "b1", "b2", "b3"))))
    k = E * I_a * math.pi**4 / (2 * L**3) - t_bit * math.pi**3 / (2 * L**2) - wob * math.pi**2 / (2 * L)
    if k <= 0:
        return None
    return math.sqrt(k / m_t) / (2 * math.pi)


def rolling_frequency_hz(params: Any, bit_speed: float) -> float:
    """Eq. 14: backward rolling whirl ``-R_co phi' / r_c / (2 pi)`` [Hz].

    Parameters
    ----------
    params : PlantParameters or mapping
        Needs ``bha_outer_diameter`` (``R_co = D_co / 2``) and ``radial_clearance`` [m].
    bit_speed : float
        Bit speed phi' [rad/s].

    Returns
    -------
    float
        Negative for a positive bit speed (backward whirl) [Hz].
    """
    R = 0.5 * _param(params, "bha_outer_diameter")
    return -R * float(bit_speed) / _param(params, "radial_clearance") / (2 * math.pi)


# ------------------------------------------------------------------------------------------------
# Metrics of a SimulationResult
# ------------------------------------------------------------------------------------------------
def _window(result, window_start: float | None, window_end: float | None):
    t = np.asarray(result.time, float)
    if t.ndim != 1 or len(t) < MIN_WINDOW_SAMPLES:
        raise ValueError(f"the run holds {len(t)} samples; at least {MIN_WINDOW_SAMPLES} are needed")
    t0, t1 = float(t[0]), float(t[-1])
    if window_start is None:
        window_start = t1 - DEFAULT_WINDOW_FRACTION * (t1 - t0)
    end = t1 if window_end is None else float(window_end)
    if not (math.isfinite(window_start) and math.isfinite(end)):
        raise ValueError(f"window [{window_start}, {end}] s must be finite")
    if window_start >= end:
        raise ValueError(f"window_start = {window_start} s must be < window end {end} s "
                         f"(run covers [{t0}, {t1}] s)")
    mask = (t >= window_start - 1e-12) & (t <= end + 1e-12)
    n = int(mask.sum())
    if n < MIN_WINDOW_SAMPLES:
        raise ValueError(f"window [{window_start}, {end}] s holds {n} samples of the run [{t0}, {t1}] s; "
                         f"at least {MIN_WINDOW_SAMPLES} are needed")
    return mask, float(window_start), end


def _signal(result, name: str) -> np.ndarray:
    if not result.has(name):
        names = sorted(set(result.output_names) | set(result.state_names))
        raise ValueError(f"the result has no '{name}' signal (available: {', '.join(names)})")
    return np.asarray(result[name], float)


def compute_metrics(result, window_start: float | None = None, stick_threshold: float = 0.1, *,
                    creep_threshold: float = 0.5, window_end: float | None = None,
                    min_oscillation_ssi: float = 0.05, contact_force_threshold: float = 1.0,
                    min_whirl_amplitude: float = 1e-6, params: Any = None) -> Metrics:
    """Metrics of a run over the window ``[window_start, window_end]``.

    Parameters
    ----------
    result : SimulationResult
        Needs a ``bit_speed`` signal; lateral metrics need ``x`` and ``y``.
    window_start : float, optional
        Start of the analysis window [s]; default: the last 30 % of the run.
    stick_threshold : float
        Bit speed [rad/s] below which a sample counts as stuck (default 0.1).
    creep_threshold : float
        Second, creep-catching stick threshold [rad/s] (default 0.5).
    window_end : float, optional
        End of the window [s]; default the end of the run.
    min_oscillation_ssi : float
        Below this ``ssi`` the oscillation is negligible and
        ``stick_slip_period`` is ``None`` [-].
    contact_force_threshold : float
        Wall force [N] above which a sample counts as in contact (default 1 N).
        The toolbox smooths the contact switch with a softplus of width ``w``
        (``contact_width``, 1 um by default): 1 N is reached at
        ``r ~ r_c - 7 w``, while rolling and impact forces are kN to tens of kN.
    min_whirl_amplitude : float
        rms orbit radius about its centre [m] below which there is no whirl.
    params : PlantParameters or mapping, optional
        Parameters for Eq. 13/14 and the clearance; default ``result.parameters``.

    Returns
    -------
    Metrics

    Raises
    ------
    ValueError
        If the window is empty or too short (< 16 samples), a threshold is
        negative, or the run has no ``bit_speed``.
    """
    for name, v in (("stick_threshold", stick_threshold), ("creep_threshold", creep_threshold),
                    ("contact_force_threshold", contact_force_threshold),
                    ("min_oscillation_ssi", min_oscillation_ssi), ("min_whirl_amplitude", min_whirl_amplitude)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} = {v!r}: must be finite and >= 0")
    speed_all = _signal(result, "bit_speed")
    mask, w0, w1 = _window(result, window_start, window_end)
    t = np.asarray(result.time, float)[mask]
    w = speed_all[mask]
    params = result.parameters if params is None else params

    w_min, w_mean, w_max = float(w.min()), float(w.mean()), float(w.max())
    ssi = (w_max - w_min) / (2 * w_mean) if w_mean > 0 else None
    ssi_pm = None if ssi is None else 2 * ssi
    period, cycles = None, 0
    if ssi is not None and ssi >= min_oscillation_ssi:
        period, cycles = stick_slip_period(t, w)
        if period is None:
            cycles = 0

    whirl = contact = r_max = r_mean = impacts = None
    if result.has("x") and result.has("y"):
        x, y = _signal(result, "x")[mask], _signal(result, "y")[mask]
        z = x + 1j * y
        r = np.asarray(result["radial_displacement"], float)[mask] if result.has("radial_displacement") else np.abs(z)
        r_max, r_mean = float(r.max()), float(r.mean())
        whirl = whirl_frequency(t, z, min_amplitude=min_whirl_amplitude)
        touching = None
        if result.has("contact_force"):
            touching = np.asarray(result["contact_force"], float)[mask] > contact_force_threshold
        elif _has_params(params, ("radial_clearance",)):
            touching = r >= _param(params, "radial_clearance")
        if touching is not None:
            contact = float(np.mean(touching))
            impacts = impacts_per_minute(t, touching)

    f13 = lateral_natural_frequency_hz(params, w_mean) if _has_params(params, _EQ13_NAMES) else None
    # Eq. 14 rolls the BHA: with a separate bit degree of freedom, use the BHA's speed.
    rolling_speed = float(np.mean(np.asarray(result["bha_speed"], float)[mask])) if result.has("bha_speed") else w_mean
    f14 = rolling_frequency_hz(params, rolling_speed) if _has_params(params, _EQ14_NAMES) else None

    return Metrics(
        window_start=w0, window_end=w1, ssi=ssi, ssi_peak_to_mean=ssi_pm,
        stick_fraction=float(np.mean(w < stick_threshold)),
        stick_fraction_creep=float(np.mean(w < creep_threshold)),
        stick_threshold=float(stick_threshold), creep_threshold=float(creep_threshold),
        stick_slip_period=period, stick_slip_cycles=float(cycles),
        min_bit_speed=w_min, mean_bit_speed=w_mean, max_bit_speed=w_max,
        whirl_frequency_hz=whirl, contact_fraction=contact, contact_force_threshold=float(contact_force_threshold),
        max_radial_displacement=r_max, mean_radial_displacement=r_mean,
        lateral_natural_frequency_hz=f13, rolling_frequency_hz=f14, impacts_per_minute=impacts,
    )


def whirl_spectrogram(result, nperseg: int = 2048, noverlap: int | None = None, window: str = "hann",
                      t_start: float | None = None, t_end: float | None = None,
                      detrend: str | bool = "constant") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spectrogram of the whirl ``z = x + i y`` (two-sided; negative = backward whirl).

    Parameters
    ----------
    result : SimulationResult
        Needs ``x`` and ``y`` on a uniform grid.
    nperseg : int
        Samples per segment (2048 at dt = 1 ms: 2.05 s segments, 0.49 Hz bins).
    noverlap : int, optional
        Overlap in samples; default ``3 nperseg / 4``.
    window : str
        Taper (see :func:`scipy.signal.get_window`).
    t_start, t_end : float, optional
        Time span analysed [s]; default the whole run.
    detrend : str or False
        Per-segment detrending (default removes each segment's mean, as
        :func:`whirl_frequency` removes the window's mean).

    Returns
    -------
    frequencies : ndarray, shape (nf,)
        Frequencies [Hz], ascending (fftshifted); negative = backward whirl.
    times : ndarray, shape (nt,)
        Segment centres [s], absolute simulation time.
    power : ndarray, shape (nf, nt)
        Power spectral density of z [m^2/Hz].

    Raises
    ------
    ValueError
        Without lateral states, or if the span holds fewer than ``nperseg`` samples.
    """
    from scipy import signal as sps
    x_all, y_all = _signal(result, "x"), _signal(result, "y")
    t_all = np.asarray(result.time, float)
    lo = t_all[0] if t_start is None else t_start
    hi = t_all[-1] if t_end is None else t_end
    mask = (t_all >= lo - 1e-12) & (t_all <= hi + 1e-12)
    n = int(mask.sum())
    if nperseg < 2 or n < nperseg:
        raise ValueError(f"spectrogram needs nperseg >= 2 and at least nperseg = {nperseg} samples; "
                         f"the span [{lo}, {hi}] s holds {n}")
    t = t_all[mask]
    z = x_all[mask] + 1j * y_all[mask]
    fs = 1.0 / float(t[1] - t[0])
    f, tt, S = sps.spectrogram(z, fs=fs, window=window, nperseg=nperseg, noverlap=noverlap,
                               return_onesided=False, detrend=detrend, scaling="density", mode="psd")
    return np.fft.fftshift(f), tt + t[0], np.fft.fftshift(S, axes=0)


# ------------------------------------------------------------------------------------------------
# The verdict (issue 16)
# ------------------------------------------------------------------------------------------------
def verdict(kpis: Mapping[str, Any], setpoint: float | None, status: str = "completed") -> tuple[bool, list, list]:
    """Is a run free of stick-slip and of backward whirl, at the speed its strategy chose?

    A run is **free** only if all hold over the metrics window:

    * no stick-slip: ``ssi < FREE_SSI`` (0.2);
    * no backward whirl and no sustained contact: ``contact_fraction < FREE_CONTACT_FRACTION`` (0.05)
      and ``whirl_frequency_hz`` not negative;
    * the bit turns at the set point: ``|mean_bit_speed - setpoint| / setpoint < FREE_SPEED_ERROR``
      (10 %: a bit creeping at a tenth of the target is not free);
    * the run completed (``status``);
    * and the controller never raised (``controller_errors``, where given): a run whose strategy failed to
      compute its commands (the runner held the last one) judges the drive, not the strategy.

    The lateral criteria are judged only where the plant has lateral states (``contact_fraction`` and
    ``whirl_frequency_hz`` not both ``None``); a torsion-only run is judged on the torsion alone.

    Parameters
    ----------
    kpis : mapping
        Needs ``ssi``, ``mean_bit_speed`` [rad/s]; ``contact_fraction``, ``whirl_frequency_hz`` [Hz] and
        ``max_radial_displacement`` [m] where the plant is lateral (``None`` otherwise).
    setpoint : float or None
        The bit-speed set point the strategy held over the window [rad/s] (``None``: not judged).
    status : str
        The run's status; anything but ``"completed"`` fails (``run incomplete``).

    Returns
    -------
    free : bool
    failing : list of str
        The failing criteria, named as in :data:`VERDICT_CRITERIA` (empty when free).
    reasons : list of str
        One line per failing criterion with the measured value.
    """
    failing, reasons = [], []
    ssi = kpis.get("ssi")
    if ssi is None or not ssi < FREE_SSI:
        failing.append("stick-slip")
        reasons.append("the bit does not turn (mean speed <= 0)" if ssi is None
                       else f"stick-slip: SSI {ssi:.3g} >= {FREE_SSI:g}")
    whirl, contact = kpis.get("whirl_frequency_hz"), kpis.get("contact_fraction")
    if whirl is not None and whirl < 0:
        failing.append("backward whirl")
        reasons.append(f"backward whirl at {whirl:.3g} Hz")
    if contact is not None and not contact < FREE_CONTACT_FRACTION:
        failing.append("sustained contact")
        reasons.append(f"wall contact {100 * contact:.3g} % of the window (>= {100 * FREE_CONTACT_FRACTION:g} %)")
    mean = kpis.get("mean_bit_speed")
    if setpoint is not None and setpoint > 0 and mean is not None:
        err = (mean - setpoint) / setpoint
        if not abs(err) < FREE_SPEED_ERROR:
            failing.append("bit speed off set point")
            reasons.append(f"mean bit speed {mean * 30 / math.pi:.4g} rpm is {100 * err:+.3g} % off the set point "
                           f"{setpoint * 30 / math.pi:.4g} rpm (limit {100 * FREE_SPEED_ERROR:g} %)")
    if status != "completed":
        failing.append("run incomplete")
        reasons.append(f"the run did not complete (status {status})")
    errors = kpis.get("controller_errors")
    if errors:
        failing.append("controller errors")
        reasons.append(f"the controller raised at {int(errors)} steps (the runner held its last command)")
    return not failing, failing, reasons


# ------------------------------------------------------------------------------------------------
# Metrics of a ClosedLoopResult (toolbox.closed_loop)
# ------------------------------------------------------------------------------------------------
def closed_loop_metrics(result, window_start: float | None = None, stick_threshold: float = 0.1,
                        creep_threshold: float = 0.5, setpoint: np.ndarray | None = None) -> dict[str, Any]:
    """KPIs of a closed-loop run over the window ``[window_start, end]`` (default: the last 30 %).

    Every key is SI; ``None`` where undefined.  The plant metrics of :func:`compute_metrics`
    (``ssi``, ``stick_fraction``, ...) come first, then:

    ``bit_speed_error``
        (mean bit speed - mean set point) / mean set point over the window [-], signed.
    ``speed_setpoint_rpm``
        The mean set point over the window [rpm] (not SI: named so): the driller's target, or the speed a
        strategy with a speed window chose (``setpoint``).
    ``impacts_per_minute``, ``backward_whirl``
        Of :func:`compute_metrics` (lateral plants; ``None`` otherwise).
    ``free``, ``verdict``, ``verdict_reasons``
        :func:`verdict` against that set point: ``True`` only without stick-slip, backward whirl or sustained
        contact, and with the bit within 10 % of the set point; the failing criteria by name, and one line
        each with the measured value.
    ``peak_surface_torque``, ``peak_motor_torque``
        Largest |true surface torque| and |applied motor torque| over the window [N m];
        ``peak_surface_torque_run`` / ``peak_motor_torque_run`` over the whole run.
    ``wall_contact_time_run_s``, ``max_radial_displacement_run``, ``peak_bit_speed_run``
        Over the whole run, start included: the time [s] with a wall force above the contact threshold, the
        largest radial displacement [m] (``None`` without lateral states) and the largest bit speed [rad/s]
        (the first slip's peak from rest).  Not part of the verdict, which judges the KPI window.
    ``mean_flow_lps``
        Mean applied flow over the window [L/s] (not SI: named so).
    ``pump_energy_J``
        Hydraulic energy ``int q p_standpipe dt`` over the window [J] (true pressure): the whole circulation,
        for every strategy.
    ``circulation_energy_J``, ``oscillator_energy_J``
        Its two parts: the circulating system's ``int k q^3 dt`` and the oscillator's own share
        ``int q dp_tool(q) dt`` [J] (0 without a tool): the tool is charged for what it adds.
    ``min_flow_lps``
        Smallest applied flow over the window [L/s].
    ``flow_refused_samples``
        Samples at which a requested flow below the hole-cleaning minimum was refused by the pump.
    ``top_drive_energy_J``
        Mechanical energy ``int T_motor w_td dt`` over the window [J] (motoring counts positive,
        braking negative).
    ``controller_time_median_ms``, ``controller_time_max_ms``
        Wall time per controller step over the whole run [ms].
    ``fallback_steps``, ``controller_errors``
        Controller steps that fell back / raised, over the whole run.
    ``startup_steps``, ``startup_end_s``
        Controller steps of its designed start-up law (status 3, e.g. the NMPC's Z-Torque start) and the time [s]
        it handed over (``None`` without one).
    ``estimator_bit_speed_rms_error``
        RMS of (estimated - true) bit speed over the window [rad/s]; ``None`` without an estimator.
    ``flow_clipped_by_rating``, ``motor_torque_limited_samples``, ``motor_torque_rate_limited_samples``
        Samples at which the pump's pressure rating clipped the flow / the torque limit / the drive's
        torque-rate limit acted.
    ``status``
        ``"completed"`` or ``"partial"``.

    ``setpoint`` (shape (n,), [rad/s]) replaces ``result.setpoint`` (the driller's target the runner logged)
    as the set point the strategy held, for a strategy that chose its own speed.
    """
    plant = result.plant
    m = compute_metrics(plant, window_start=window_start, stick_threshold=stick_threshold,
                        creep_threshold=creep_threshold)
    out: dict[str, Any] = m.as_dict()
    # Backward whirl: the dominant whirl against the bit's rotation; None without lateral states.
    out["backward_whirl"] = (None if m.max_radial_displacement is None
                             else bool(m.whirl_frequency_hz is not None and m.whirl_frequency_hz < 0))
    t = np.asarray(result.time, float)
    mask = (t >= m.window_start - 1e-12) & (t <= m.window_end + 1e-12)
    ts = float(t[1] - t[0])
    sp = result.setpoint if setpoint is None else np.asarray(setpoint, float)
    if sp.shape != result.setpoint.shape:
        raise ValueError(f"setpoint has shape {sp.shape}; the run has {result.setpoint.shape}")
    target = float(np.mean(sp[mask]))
    out["bit_speed_error"] = (m.mean_bit_speed - target) / target if target > 0 else None
    out["speed_setpoint_rpm"] = target * 30.0 / math.pi
    surface = np.abs(np.asarray(plant["surface_torque"], float))
    motor = np.abs(result["applied.motor_torque"])
    out["peak_surface_torque"] = float(surface[mask].max())
    out["peak_motor_torque"] = float(motor[mask].max())
    out["peak_surface_torque_run"] = float(surface.max())
    out["peak_motor_torque_run"] = float(motor.max())
    out.update(_whole_run_kpis(plant, m, ts))
    flow = result["applied.flow"]
    out["mean_flow_lps"] = float(np.mean(flow[mask]) * 1e3)
    # The applied inputs are held over [t_k, t_k+1): a left Riemann sum integrates them exactly.
    inner = mask.copy()
    inner[np.flatnonzero(mask)[-1]] = False
    out["pump_energy_J"] = float(np.sum(flow[inner] * result.standpipe_pressure[inner]) * ts)
    # The oscillator's share: its own pressure drop times the flow (the standpipe less the circulation's k q^2).
    k_loss = (result.meta.get("rig") or {}).get("circulation_loss_coefficient")
    if k_loss is not None:
        q = flow[inner]
        out["circulation_energy_J"] = float(np.sum(k_loss * q ** 3) * ts)
        out["oscillator_energy_J"] = float(np.sum(q * np.maximum(result.standpipe_pressure[inner] - k_loss * q * q, 0.0))
                                           * ts)
    else:
        out["circulation_energy_J"] = out["oscillator_energy_J"] = None
    out["min_flow_lps"] = float(np.min(flow[mask]) * 1e3)
    out["flow_refused_samples"] = (int(np.sum(result["limit.flow_minimum"])) if result.has("limit.flow_minimum")
                                   else None)
    w_td = np.asarray(plant["top_drive_speed"], float)
    torque = result["applied.motor_torque"]
    idx = np.flatnonzero(inner)
    out["top_drive_energy_J"] = float(np.sum(torque[idx] * 0.5 * (w_td[idx] + w_td[idx + 1])) * ts)
    out.update(_controller_kpis(result))
    if "bit_speed" in result.estimate_names:
        err = result["estimate.bit_speed"][mask] - np.asarray(plant["bit_speed"], float)[mask]
        out["estimator_bit_speed_rms_error"] = float(np.sqrt(np.nanmean(err ** 2)))
    else:
        out["estimator_bit_speed_rms_error"] = None
    out["flow_clipped_by_rating"] = int(np.sum(result["limit.flow_pressure_rating"]))
    out["motor_torque_limited_samples"] = int(np.sum(result["limit.motor_torque_limit"]))
    out["motor_torque_rate_limited_samples"] = (int(np.sum(result["limit.motor_torque_rate"]))
                                                if result.has("limit.motor_torque_rate") else None)
    out.update(field_kpis(result, mask))
    out["status"] = result.status
    free, failing, reasons = verdict(out, target, result.status)
    out.update(free=free, verdict=failing, verdict_reasons=reasons)
    return out


def _whole_run_kpis(plant, m: Metrics, ts: float) -> dict:
    """The wall and the bit's peak over the whole run, start included (``closed_loop_metrics``' ``*_run`` keys): a
    start that rolled and left the wall is free at the end, but the BHA was on the wall -- the damage the
    verdict's window does not see."""
    out = {"peak_bit_speed_run": float(np.max(np.asarray(plant["bit_speed"], float)))}
    if m.max_radial_displacement is None or not plant.has("contact_force"):
        return {**out, "wall_contact_time_run_s": None, "max_radial_displacement_run": None}
    force = np.asarray(plant["contact_force"], float)
    out["wall_contact_time_run_s"] = float(np.count_nonzero(force > m.contact_force_threshold) * ts)
    out["max_radial_displacement_run"] = float(np.max(np.asarray(plant["radial_displacement"], float)))
    return out


def _controller_kpis(result) -> dict:
    """Solve times, fallbacks, errors and the designed start-up law's steps over the whole run
    (``closed_loop_metrics``' controller keys; status codes of :data:`toolbox.closed_loop.STATUS_CODES`)."""
    status = result.controller_status
    # a designed start-up law (status 3) costs nothing: the solver's time is judged on the steps it ran
    times = result.controller_time[np.isfinite(result.controller_time) & (status != 3)]
    startup = np.flatnonzero(status == 3)
    end = None
    if startup.size:
        # [s] when the start-up law handed over: the first controller step after its last one (-1: no step)
        after = np.flatnonzero(status[int(startup[-1]) + 1:] >= 0)
        end = float(result.time[int(startup[-1]) + 1 + int(after[0])]) if after.size else float(result.time[-1])
    return {"controller_time_median_ms": float(np.median(times) * 1e3) if times.size else None,
            "controller_time_max_ms": float(np.max(times) * 1e3) if times.size else None,
            "fallback_steps": int(np.sum(status == 1)), "controller_errors": int(np.sum(status == 2)),
            "startup_steps": int(startup.size), "startup_end_s": end}


#: A 10 s window is free of stick-slip when its SSI (half peak-to-peak over mean) is below this.
QUENCH_SSI = 0.2
QUENCH_WINDOW = 10.0     # s
BACKSPIN_SPEED = -0.1    # rad/s: the bit turning backwards


def field_kpis(result, mask: np.ndarray) -> dict[str, Any]:
    """What a drilling engineer reads in a closed-loop run (``mask``: the KPI window).

    ``time_to_quench_s``
        From the end of the WOB ramp (``meta["sequence"]["wob_ramp_end"]``; ``t = 0`` from rest at full WOB)
        to the start of the first 10 s window with the bit-speed SSI below 0.2 [s]; ``None`` if none before
        the run ends.
    ``backspin_time_s``
        Time the bit turns backwards (below -0.1 rad/s) over the whole run [s].
    ``peak_surface_torque_to_make_up``
        Peak true surface torque over the run over the top pipe's make-up torque [-].
    ``surface_rpm_swing``
        Max - min of the measured top-drive speed over the window [rpm] (not SI: named so): what the driller sees.
    ``motor_torque_chatter_Nm_per_s``
        RMS of the applied motor torque's rate over the window [N m/s]: what the drive has to deliver.
    """
    t = np.asarray(result.time, float)
    ts = float(t[1] - t[0])
    w = np.asarray(result.plant["bit_speed"], float)
    seq = (result.meta or {}).get("sequence") or {}
    t0 = seq.get("wob_ramp_end") or 0.0
    out: dict[str, Any] = {"time_to_quench_s": None}
    n_win = int(round(QUENCH_WINDOW / ts)) + 1
    start = int(np.searchsorted(t, t0 - 1e-9))
    if len(w) - start >= n_win:
        step = max(1, int(round(0.1 / ts)))
        windows = np.lib.stride_tricks.sliding_window_view(w[start:], n_win)[::step]
        mean = windows.mean(axis=1)
        ssi = np.where(mean > 0, (windows.max(axis=1) - windows.min(axis=1)) / (2 * np.where(mean > 0, mean, 1)),
                       np.inf)
        free = np.flatnonzero(ssi < QUENCH_SSI)
        if free.size:
            out["time_to_quench_s"] = float(t[start + free[0] * step] - t0)
    out["backspin_time_s"] = float(np.sum(w[:-1] < BACKSPIN_SPEED) * ts)
    mut = ((result.meta or {}).get("rig") or {}).get("make_up_torque")
    peak = float(np.max(np.abs(np.asarray(result.plant["surface_torque"], float))))
    out["peak_surface_torque_to_make_up"] = peak / mut if mut else None
    speed = result["measured.top_drive_speed"][mask]
    out["surface_rpm_swing"] = float((np.max(speed) - np.min(speed)) * 30.0 / math.pi)
    idx = np.flatnonzero(mask)[:-1]          # the torque applied on [t_k, t_k+1) of the window's samples
    torque = result["applied.motor_torque"]
    rate = np.diff(torque[idx[0]:idx[-1] + 1]) / ts if idx.size > 1 else np.zeros(0)
    out["motor_torque_chatter_Nm_per_s"] = float(np.sqrt(np.mean(rate ** 2))) if rate.size else None
    return out


# ------------------------------------------------------------------------------------------------
# The slow bit speed (the oscillator's dither averaged out)
# ------------------------------------------------------------------------------------------------
def slow_speed(result, window_s: float, signal: str = "bit_speed") -> np.ndarray:
    """Centred moving average of ``signal`` over ``window_s`` seconds (one oscillator cycle), shape (n,).

    The ends, where the window does not fit, use the part that does.
    """
    x = np.asarray(result[signal], float)
    n = max(1, int(round(window_s / result.dt)))
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(len(x))
    lo = np.clip(idx - n // 2, 0, len(x))
    hi = np.clip(lo + n, 0, len(x))
    lo = np.clip(hi - n, 0, len(x))
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)


def slow_result(result, window_s: float):
    """A copy of a :class:`~toolbox.simulation.SimulationResult` whose ``bit_speed`` output is the slow bit
    speed (moving average over ``window_s``, one oscillator cycle): the stick-slip metrics of the slow motion,
    without the fast dither of the impacts (which an output grid samples at random phases)."""
    outputs = result.outputs.copy()
    outputs[:, result.output_names.index("bit_speed")] = slow_speed(result, window_s)
    return dataclasses.replace(result, outputs=outputs)
