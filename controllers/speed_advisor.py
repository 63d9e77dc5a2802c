"""The speed advisor (issue 16): pick the set point from a speed window, move when telemetry reports whirl.

A :class:`SpeedWindow` is data: per speed of a grid at one WOB, whether the coupled model (simulated from
the start under the strategy, ``stickslip window``) ends free (no stick-slip, no backward whirl, no sustained
contact, the bit at its set point) and why not.  :func:`choose_setpoint` takes the driller's target and
permitted band and returns the free speed closest to the target (the target itself when it is free), with
the reason in words.

:class:`SpeedAdvisor` wraps any controller (``softspeed+window``, ``stiff-pi+window``; the NMPC uses the same
logic, :mod:`controllers.mpc`): the wrapped controller sees the advisor's set point as its
``speed_setpoint`` and tracks it.  When a downhole telemetry word reports lateral vibration (RMS lateral
acceleration above ``whirl_acceleration`` or contact over more than ``whirl_contact`` of its window), the
advisor marks the speed it holds as not free and moves to the next free speed in the band; every change and
its reason is logged (``log``) and written to the Python logger.  A speed it chooses instead of the driller's
target is approached at the drive's reference rate limit (the way the drive passes the driller's target on), and
with ``settle_time`` the window's bound reaches ``on_move`` only once the start has settled.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from .base import Command, ControlContext, Controller, Estimate, Measurement

__all__ = ["SpeedWindow", "choose_setpoint", "SpeedAdvisor", "safe_intervals", "RPM",
           "WHIRL_ACCELERATION", "WHIRL_CONTACT"]

logger = logging.getLogger(__name__)

RPM = math.pi / 30.0
#: RMS lateral acceleration [m/s^2] of a telemetry word above which the advisor calls it whirl: 1 g.  Rolling at
#: 120 rpm runs the centre round r_c at 47.8 rad/s (51 m/s^2); the synchronous orbit off the wall at 110 rpm
#: (3.8 mm at 11.5 rad/s) gives 0.5 m/s^2.
WHIRL_ACCELERATION = 9.81
#: Share of a telemetry word's window in wall contact above which the advisor calls it whirl (the verdict's 5 %).
WHIRL_CONTACT = 0.05
#: A segment's aim meaning "the driller's target, as it moves".
FOLLOW = math.inf


def safe_intervals(rpm, safe) -> list[list[float]]:
    """Runs of consecutive free grid speeds as ``[[min, max], ...]`` [rpm] (a single free speed is ``[r, r]``)."""
    out: list[list[float]] = []
    for r, ok in zip(rpm, safe):
        if ok and out and out[-1][2]:
            out[-1][1] = float(r)
        elif ok:
            out.append([float(r), float(r), True])
        elif out:
            out[-1][2] = False
    return [[lo, hi] for lo, hi, _ in out]


@dataclass(frozen=True)
class SpeedWindow:
    """Which speeds of a grid end free at one WOB under one strategy (the simulated outcome of ``stickslip window``).

    Attributes
    ----------
    wob : float [N]
    rpm : tuple of float
        The speed grid [rpm], increasing.
    safe : tuple of bool
        The simulated run from the start at that set point ends free (the verdict of :mod:`toolbox.metrics`).
    outcomes : tuple of str
        Per speed, what the simulation did, in words, as a verb phrase ("ends free", "ends rolling on the wall,
        backward whirl at -7.6 Hz", ...).
    strategy : str
    clean : tuple of bool or None
        Free without ever having been reported in whirl (a strategy that leaves rolling may end free after a
        spell on the wall: free, not clean).  ``None``: as ``safe``.
    """

    wob: float
    rpm: tuple
    safe: tuple
    outcomes: tuple
    strategy: str = ""
    clean: tuple | None = None

    def __post_init__(self) -> None:
        if self.clean is None:
            object.__setattr__(self, "clean", tuple(self.safe))
        if not (len(self.rpm) == len(self.safe) == len(self.outcomes)) or not self.rpm:
            raise ValueError("a speed window needs rpm, safe and outcomes of one equal, non-zero length")
        if any(b <= a for a, b in zip(self.rpm[:-1], self.rpm[1:])):
            raise ValueError(f"the window's speeds must increase: {self.rpm}")

    def intervals(self) -> list[list[float]]:
        """The safe intervals [[min, max], ...] [rpm]."""
        return safe_intervals(self.rpm, self.safe)

    def outcome_at(self, rpm: float) -> str:
        """What the simulation says at the grid speed nearest ``rpm``."""
        i = int(np.argmin(np.abs(np.asarray(self.rpm) - rpm)))
        if self.outcomes[i].startswith("not simulated"):
            return f"{self.rpm[i]:.4g} rpm {self.outcomes[i]}"
        return f"at {self.rpm[i]:.4g} rpm the coupled model {self.outcomes[i]}"

    def without(self, rpm: float) -> "SpeedWindow":
        """The same window with the grid speed nearest ``rpm`` marked not free (whirl seen there)."""
        i = int(np.argmin(np.abs(np.asarray(self.rpm) - rpm)))
        safe, clean, outcomes = list(self.safe), list(self.clean), list(self.outcomes)
        safe[i] = clean[i] = False
        outcomes[i] = "whirls (reported by the downhole telemetry)"
        return dataclasses.replace(self, safe=tuple(safe), clean=tuple(clean), outcomes=tuple(outcomes))


def choose_setpoint(window: SpeedWindow, target_rpm: float, band: tuple[float, float] | None = None
                    ) -> tuple[float, str]:
    """The free speed in ``band`` closest to ``target_rpm`` [rpm], and why, in words.

    Clean speeds (free without a spell in whirl) first, then free ones: the target itself when it lies in such
    an interval (between grid speeds, ends included); otherwise the nearest such grid speed in the band (the
    lower on a tie); the target when the band holds none (the reason says so).  ``band`` defaults to the
    window's grid.
    """
    lo, hi = band if band is not None else (window.rpm[0], window.rpm[-1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= target_rpm <= hi):
        raise ValueError(f"target {target_rpm:g} rpm lies outside the band [{lo:g}, {hi:g}] rpm")
    free = []
    for flags in (window.clean, window.safe):
        for a, b in safe_intervals(window.rpm, flags):
            if a - 1e-9 <= target_rpm <= b + 1e-9:
                return (float(target_rpm),
                        f"set point {target_rpm:.4g} rpm: the target; {window.outcome_at(target_rpm)}")
        free = [r for r, ok in zip(window.rpm, flags) if ok and lo - 1e-9 <= r <= hi + 1e-9]
        if free:
            break
    if not free:
        return float(target_rpm), (f"set point {target_rpm:.4g} rpm: the target, though no speed in the band "
                                   f"[{lo:.4g}, {hi:.4g}] rpm ends free under {window.strategy or 'this strategy'}; "
                                   f"{window.outcome_at(target_rpm)}")
    best = min(free, key=lambda r: (abs(r - target_rpm), r))
    # why not the target: the outcome at the grid speed nearest it that is not free (the target may lie between)
    unfree = [r for r, ok in zip(window.rpm, window.clean) if not ok] or [target_rpm]
    return float(best), f"set point {best:.4g} rpm: {window.outcome_at(min(unfree, key=lambda r: abs(r - target_rpm)))}"


class SpeedAdvisor(Controller):
    """A controller that tracks the advisor's set point instead of the driller's target (module notes).

    When a telemetry word reports whirl, the advisor marks the speed it holds as not free and, if it knows the
    speed below which rolling cannot hold (``escape_rpm``), leaves the wall first: down to ``escape_rpm``, held
    ``escape_hold`` seconds (the bending spring pulls the BHA off the wall there, :mod:`toolbox.whirl`), then up
    to the next free speed (the target again if the window holds none) at ``return_rate``, so that the way back
    does not throw the BHA onto the wall again.  Without ``escape_rpm`` it moves to the next free speed directly.

    Parameters
    ----------
    inner : Controller
        The controller that tracks the set point (it reads it through ``context.speed_setpoint``).
    window : SpeedWindow
    band : (float, float) [rpm]
        The driller's permitted band.
    escape_rpm : float or None [rpm]
    escape_hold : float [s]
    return_rate : float [rad/s^2]
    whirl_acceleration : float [m/s^2]
    whirl_contact : float [-]
    on_move : callable, optional
        ``on_move(set_point_rad_s, band_rad_s)`` after every change (the NMPC moves its reference constraint).
        With ``settle_time``, ``band_rad_s`` is ``None`` until the start has settled (no bound from the window yet).
    settle_time : float or None [s]
        Hold the window's bound back (``on_move(..., None)``) until the estimated bit speed has stayed within
        ``settle_share`` of the set point for this long (then pass the latest band on): the recovery from the
        first slip after break-out needs the reference above the window's top (measured at 280 kN: the top drive at
        up to 144 rpm after the first slip of a start to 90 rpm).  ``None``: the bound from the first choice.
    settle_share : float [-]

    Attributes
    ----------
    log : list of (float, float, str)
        ``(t [s], set point [rpm], reason)`` for the first choice and every move.
    """

    def __init__(self, inner: Controller, window: SpeedWindow, band: tuple[float, float], *,
                 escape_rpm: float | None = None, escape_hold: float = 8.0, return_rate: float = 0.5,
                 whirl_acceleration: float = WHIRL_ACCELERATION, whirl_contact: float = WHIRL_CONTACT,
                 on_move=None, name: str | None = None, settle_time: float | None = None, settle_share: float = 0.1):
        self.inner, self.window, self.band = inner, window, (float(band[0]), float(band[1]))
        self.escape_rpm = None if escape_rpm is None else float(escape_rpm)
        self.escape_hold, self.return_rate = float(escape_hold), float(return_rate)
        if not (self.escape_hold >= 0 and self.return_rate > 0):
            raise ValueError(f"escape_hold = {escape_hold!r} s must be >= 0 and return_rate = {return_rate!r} "
                             "rad/s^2 > 0")
        self.whirl_acceleration, self.whirl_contact = float(whirl_acceleration), float(whirl_contact)
        self.on_move = on_move
        if settle_time is not None and not (math.isfinite(settle_time) and settle_time >= 0):
            raise ValueError(f"settle_time = {settle_time!r} s: must be None or finite and >= 0")
        if not (math.isfinite(settle_share) and 0 < settle_share < 1):
            raise ValueError(f"settle_share = {settle_share!r}: must lie in (0, 1)")
        self.settle_time, self.settle_share = settle_time, float(settle_share)
        self.name = name or f"{inner.name} + speed window"
        self.drives = tuple(inner.drives)
        if getattr(inner, "sample_time", None) is not None:     # the runner's case builder reads it (an MPC's step)
            self.sample_time = inner.sample_time
        self.log: list[tuple[float, float, str]] = []
        # (t0, rpm at t0 or NaN for a step, rpm aimed at or FOLLOW for the driller's target, ramp rate [rpm/s], the
        # top [rpm] a followed target is held below): steps and ramps
        self._segments: list[tuple[float, float, float, float, float]] = []
        self._drive_rate: float | None = None
        self._rpm = math.nan
        self._escape_until: float | None = None

    # -- the set point the inner controller sees --------------------------------------------------------
    def setpoint(self, t: float) -> float:
        """The set point at ``t`` [rad/s] (the inner controller's ``speed_setpoint``; a ramp while returning)."""
        return float(self.setpoint_trace(np.array([t]))[0])

    def setpoint_trace(self, time: np.ndarray) -> np.ndarray:
        """The set point at each of ``time`` [s], shape (n,) [rad/s]: the driller's target where it is free (it may
        ramp: an operating sequence), else a chosen speed; ramps at ``return_rate`` after leaving the wall."""
        t = np.atleast_1d(np.asarray(time, float))
        starts = np.array([s[0] for s in self._segments])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        t0, r0, r1, rate, cap = (np.array([s[j] for s in self._segments])[idx] for j in range(5))
        follow = np.isinf(r1)
        if follow.any():
            r1 = r1.copy()
            r1[follow] = np.minimum([self._driller(float(x)) / RPM for x in t[follow]], cap[follow])
        ramp = np.where(np.isnan(r0), r1, r0 + np.sign(r1 - r0) * np.minimum(np.abs(r1 - r0), rate * (t - t0)))
        return ramp * RPM

    def _move(self, t: float, rpm: float, reason: str, ramp: bool = False, band=None, follow: bool = False,
              rate: float | None = None) -> None:
        """Move the set point to ``rpm`` (or to following the driller's target): a step, or with ``ramp`` a ramp
        from the set point now at ``rate`` [rad/s^2] (default ``return_rate``)."""
        now = self.setpoint(t) if self._segments else self._driller(t)
        start = float(now / RPM) if ramp else math.nan
        rate = self.return_rate if rate is None else rate
        cap = self._follow_cap(rpm) if follow else math.inf
        self._segments.append((float(t), start, FOLLOW if follow else float(rpm), rate / RPM, cap))
        self._rpm, self._following, self._cap = rpm, follow, cap
        self.log.append((float(t), float(rpm), reason))
        logger.info("%s: t = %.1f s: %s", self.name, t, reason)
        self._band_now = band if band is not None else self.band_around(rpm)
        if self.on_move is not None:
            self.on_move(rpm * RPM, self._band_now if self.settled_at is not None else None)

    def _watch_settling(self, t: float, estimate: Estimate | None) -> None:
        """Mark the start settled once the estimated bit speed has stayed near the set point for ``settle_time``, and
        pass the window's bound on then."""
        if self.settled_at is not None or estimate is None or "bit_speed" not in estimate.names:
            return
        sp = self.setpoint(t)
        if abs(estimate["bit_speed"] - sp) > self.settle_share * sp:
            self._near_since = None
            return
        self._near_since = t if self._near_since is None else self._near_since
        if t - self._near_since >= self.settle_time:
            self.settled_at = float(t)
            logger.info("%s: t = %.1f s: settled (bit within %g %% of the set point for %g s): the window's bound "
                        "applies", self.name, t, 100 * self.settle_share, self.settle_time)
            if self.on_move is not None:
                self.on_move(sp, self._band_now)

    def _follow_cap(self, rpm: float) -> float:
        """The top [rpm] of the interval (clean first, then free) that holds a followed target ``rpm``, within the
        band: the driller's ramp beyond it is not the advisor's set point, now or in an MPC's horizon (measured at
        280 kN / 120 rpm, band 90-150: following the ramp to 120 rpm until it left the clean 90-100 rpm showed the
        NMPC a target of 120 rpm over its horizon, and the start rolled where the window's start at 100 rpm did
        not).  Without a band (the target alone) nothing is held."""
        lo, hi = self.band
        if not lo < hi:
            return math.inf
        for flags in (self._window.clean, self._window.safe):
            for a, b in safe_intervals(self._window.rpm, flags):
                if a - 1e-9 <= rpm <= b + 1e-9:
                    return min(b, hi) if b < self._window.rpm[-1] else hi
        return hi

    def held_reason(self, rpm: float) -> str:
        """Why the set point ``rpm`` [rpm] held at the end of a run: the last move's reason, or -- while the advisor
        follows the driller's target, which moves (a ramp from rest, a sequence) -- the reason at ``rpm`` itself:
        the log's entry names the target at the time following began (90 rpm at t = 0 of a ramp into a 90-150
        band), not the speed held."""
        if not self.log:
            return "the driller's target"
        if not self._following or not math.isfinite(rpm):
            return self.log[-1][2]
        lo, hi = self.band
        return choose_setpoint(self._window, min(max(rpm, lo), hi), self.band)[1]

    def band_around(self, rpm: float) -> tuple[float, float]:
        """The safe interval holding ``rpm``, clipped to the band [rad/s] (the band itself if none holds it)."""
        lo, hi = self.band
        for a, b in self._window.intervals():
            if a - 1e-9 <= rpm <= b + 1e-9:
                return max(a, lo) * RPM, min(b, hi) * RPM
        return lo * RPM, hi * RPM

    # -- the Controller contract ---------------------------------------------------------------------------
    def reset(self, context: ControlContext) -> None:
        self.log, self._segments = [], []
        self._rpm, self._escape_until, self._following, self._cap = math.nan, None, False, math.inf
        #: time [s] the start settled (the window's bound applies from then); at once without ``settle_time``
        self.settled_at: float | None = 0.0 if self.settle_time is None else None
        self._near_since: float | None = None
        self._driller = context.speed_setpoint
        # The driller's target reaches the controller through the drive's ramp (toolbox.rig.ramped_setpoint); a
        # speed the advisor chooses instead goes the same way, so that a run that holds a speed of its window starts
        # as the window's own run at that speed did (measured: the step to 90 rpm at t = 0 of 280 kN / 80 rpm with
        # the band 50-110 rpm ended in stick-slip where the window's ramped start at 90 rpm ends free).
        rig = getattr(context, "rig", None)
        self._drive_rate = None if rig is None else float(rig.drive.speed_reference_rate_limit)
        self._window = self.window
        self._target = math.nan
        self._follow_target(0.0)
        self.inner.reset(dataclasses.replace(context, speed_setpoint=self.setpoint))

    def _follow_target(self, t: float) -> None:
        """Follow the driller's target while it is free (or nothing in the band is), else hold the chosen speed;
        choose again when the target changes (a set-point change, an operating sequence's ramp)."""
        target = self._driller(t) / RPM
        if target == self._target or self._escape_until is not None:
            return
        self._target = target
        lo, hi = self.band
        clipped = min(max(target, lo), hi)
        rpm, reason = choose_setpoint(self._window, clipped, self.band)
        ramp = dict(ramp=self._drive_rate is not None, rate=self._drive_rate)
        if rpm == clipped:                     # the target (the driller's, as it moves: ramped already)
            if not self._following or self._follow_cap(rpm) != self._cap:
                self._move(t, rpm, reason, follow=True, **(ramp if self._segments else {}))
            self._rpm = rpm
        elif self._following or rpm != self._rpm:
            self._move(t, rpm, reason, **ramp)

    def step(self, t: float, measurement: Measurement, estimate: Estimate | None = None) -> Command:
        self._follow_target(t)
        self._watch_settling(t, estimate)
        level = getattr(measurement, "lateral_vibration_sample", None)
        contact = getattr(measurement, "contact_sample", None)
        if self._escape_until is not None and t >= self._escape_until:
            self._escape_until = None
            clipped = min(max(self._target, self.band[0]), self.band[1])
            rpm, why = choose_setpoint(self._window, clipped, self.band)
            self._move(t, rpm, f"off the wall after {self.escape_hold:g} s at {self.escape_rpm:.3g} rpm: back up at "
                               f"{self.return_rate:g} rad/s^2; {why}", ramp=True, follow=rpm == clipped)
        elif level is not None and (level > self.whirl_acceleration or (contact or 0.0) > self.whirl_contact):
            self._whirl_reported(t, level, contact or 0.0)
        return self.inner.step(t, measurement, estimate)

    def _whirl_reported(self, t: float, level: float, contact: float) -> None:
        old = self._rpm
        self._window = self._window.without(old)
        seen = (f"telemetry reports whirl at {old:.4g} rpm (RMS lateral acceleration {level:.3g} m/s^2, contact "
                f"{100 * contact:.0f} % of its window)")
        if self.escape_rpm is not None and self._escape_until is None and contact > self.whirl_contact:
            self._escape_until = t + self.escape_hold
            lo, hi = self.band_around(old)
            self._move(t, self.escape_rpm, f"{seen}: leaving the wall, down to {self.escape_rpm:.3g} rpm where "
                                           f"rolling cannot hold, for {self.escape_hold:g} s",
                       band=(min(self.escape_rpm * RPM, lo), max(hi, old * RPM)))
            return
        rpm, why = choose_setpoint(self._window, old, self.band)
        if rpm != old:
            self._move(t, rpm, f"{seen}; {why}", ramp=True)
        self._target = math.nan                   # choose again against the driller's target at the next step
