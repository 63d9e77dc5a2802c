"""The speed advisor and the telemetry's lateral word (issue 16), on constructed windows and signals."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from controllers.speed_advisor import RPM, SpeedAdvisor, SpeedWindow, choose_setpoint, safe_intervals
from toolbox.closed_loop import Command, Measurement
from toolbox.rig import LateralSensor, TelemetryChannel, TelemetryParameters

GRID = (60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0, 130.0, 140.0, 150.0)
#: The NMPC's window at 220 kN as issue 16 measured it: free at 80-110 rpm, rolling from 120 rpm.
SAFE = (False, False, True, True, True, True, False, False, False, False)
OUTCOMES = tuple("ends free" if ok else ("ends rolling on the wall, backward whirl at -7.6 Hz" if r >= 120
                                         else "ends in stick-slip") for r, ok in zip(GRID, SAFE))


def window(safe=SAFE):
    return SpeedWindow(220e3, GRID, tuple(safe), OUTCOMES, "nmpc")


def test_safe_intervals():
    assert safe_intervals(GRID, SAFE) == [[80.0, 110.0]]
    assert safe_intervals(GRID, [True] + [False] * 8 + [True]) == [[60.0, 60.0], [150.0, 150.0]]
    assert safe_intervals(GRID, [False] * 10) == []


def test_choose_keeps_a_free_target_and_moves_off_a_rolling_one():
    assert choose_setpoint(window(), 100.0, (90.0, 150.0))[0] == 100.0
    assert choose_setpoint(window(), 105.0, (90.0, 150.0))[0] == 105.0     # inside a safe interval: the target
    rpm, why = choose_setpoint(window(), 120.0, (90.0, 150.0))
    assert rpm == 110.0
    assert why == "set point 110 rpm: at 120 rpm the coupled model ends rolling on the wall, backward whirl at -7.6 Hz"
    # the band limits the choice: nothing free in [120, 150] -> the target, and the reason says so
    rpm, why = choose_setpoint(window(), 130.0, (120.0, 150.0))
    assert rpm == 130.0 and "no speed in the band" in why
    with pytest.raises(ValueError, match="outside the band"):
        choose_setpoint(window(), 170.0, (90.0, 150.0))


def test_choose_prefers_speeds_free_without_a_spell_in_whirl():
    """120 rpm ended free only after leaving rolling (not clean): 110 rpm, free from the start, is preferred."""
    w = SpeedWindow(220e3, GRID, tuple(r >= 80 for r in GRID), OUTCOMES, "nmpc", clean=SAFE)
    assert choose_setpoint(w, 120.0, (90.0, 150.0))[0] == 110.0
    assert choose_setpoint(w, 140.0, (120.0, 150.0))[0] == 140.0     # nothing clean in the band: free will do


def test_choose_tie_takes_the_lower_speed():
    safe = [r in (100.0, 120.0) for r in GRID]
    assert choose_setpoint(window(safe), 110.0, (60.0, 150.0))[0] == 100.0


class Recorder:
    """A stand-in controller that records the set point it is told."""

    name, drives = "recorder", ("speed_reference",)

    def reset(self, context):
        self.setpoint = context.speed_setpoint

    def step(self, t, measurement, estimate=None):
        return Command(speed_reference=self.setpoint(t))


@dataclass(frozen=True)
class Context:
    """The part of a ControlContext the advisor touches (a dataclass: the advisor replaces its set point)."""

    speed_setpoint: object


def context(target_rpm):
    return Context(lambda t: target_rpm * RPM)


def meas(t, level=None, contact=None):
    return Measurement(t, 12.0, 5e3, 5e3, 0.0, 0.0, lateral_vibration_sample=level, contact_sample=contact)


def test_advisor_sets_the_set_point_and_moves_on_reported_whirl():
    moves = []
    adv = SpeedAdvisor(Recorder(), window(), (90.0, 150.0), on_move=lambda sp, band: moves.append((sp, band)))
    adv.reset(context(120.0))
    assert adv.step(0.0, meas(0.0)).speed_reference == pytest.approx(110 * RPM)
    assert moves[-1][1] == pytest.approx((90 * RPM, 110 * RPM))          # the reference kept in [90, 110] rpm
    # a quiet word (synchronous orbit, 0.5 m/s^2) changes nothing
    assert adv.step(30.0, meas(30.0, 0.5, 0.0)).speed_reference == pytest.approx(110 * RPM)
    # whirl reported off the wall (no escape speed known): ramp from 110 to the next free speed, 100 rpm, at
    # the return rate (0.5 rad/s^2: 1.05 rad/s in 2.09 s)
    adv.step(60.0, meas(60.0, 20.0, 0.0))
    t, rpm, why = adv.log[-1]
    assert (t, rpm) == (60.0, 100.0) and why.startswith("telemetry reports whirl at 110 rpm")
    ramp = 10 * RPM / 0.5
    trace = adv.setpoint_trace(np.array([0.0, 59.99, 60.0, 60.0 + ramp / 2, 60.0 + ramp, 90.0]))
    assert trace == pytest.approx(np.array([110, 110, 110, 105, 100, 100]) * RPM)


def test_advisor_leaves_rolling_below_the_escape_speed_then_returns():
    adv = SpeedAdvisor(Recorder(), window(), (90.0, 150.0), escape_rpm=55.0, escape_hold=8.0)
    adv.reset(context(120.0))
    adv.step(33.0, meas(33.0, 51.0, 1.0))                  # rolling: in contact all the window
    assert adv.setpoint(33.0) == pytest.approx(55 * RPM)     # down at once (the rig's rate limit shapes it)
    assert adv.step(40.0, meas(40.0)).speed_reference == pytest.approx(55 * RPM)
    adv.step(41.0, meas(41.0))                              # 8 s later: back up to the next free speed, 100 rpm
    assert adv.log[-1][1] == 100.0 and adv.log[-1][2].startswith("off the wall after 8 s at 55 rpm")
    assert adv.setpoint(41.0 + 45 * RPM / 0.5) == pytest.approx(100 * RPM)
    assert adv.setpoint(41.0 + 20 * RPM / 0.5) == pytest.approx(75 * RPM)


def test_telemetry_word_carries_rms_lateral_acceleration_and_contact():
    """A 1 s window of 101 samples: RMS of a known acceleration sequence and the share in contact, exactly."""
    p = TelemetryParameters(telemetry_interval=10.0, telemetry_window=1.0, telemetry_latency=3.0, telemetry_noise=0.0)
    ch = TelemetryChannel(p, 0.01, np.random.default_rng(0))
    got = None
    for k in range(1401):
        t = 0.01 * k
        a = 3.0 if k % 2 else 4.0
        ch.push(t, 10.0, lateral=(a, 9.0 <= t < 9.5))
        if ch.poll(t) is not None:
            got = (t, ch.lateral)
    assert got[0] == pytest.approx(13.0)
    window = [3.0 if k % 2 else 4.0 for k in range(900, 1001)]
    assert got[1][0] == pytest.approx(math.sqrt(np.mean(np.square(window))), rel=1e-12)
    assert got[1][1] == pytest.approx(50 / 101, rel=1e-12)


def test_lateral_sensor_reads_circular_whirl():
    """Centre on r = 22.5 mm turning at 47.8 rad/s: |a| = r w^2 (to the finite difference's O((w dt)^2))."""
    sensor = LateralSensor(("x", "y", "vx", "vy"), 0.0225, 1e-3)
    r, w = 0.0225, 47.8
    for k in range(3):
        t = k * 1e-3
        x = np.array([r * math.cos(w * t), r * math.sin(w * t), -r * w * math.sin(w * t), r * w * math.cos(w * t)])
        a, contact = sensor.reading(x)
    assert a == pytest.approx(r * w * w, rel=(w * 1e-3) ** 2)
    assert contact


def test_advisor_follows_a_moving_target_while_it_is_free():
    """An operating sequence ramps the driller's target 0 -> 120 rpm in 60 s: the set point follows it while it is
    free (below the band it is clipped to the band's free low end, and the driller's ramp is kept), and holds
    110 rpm once the target passes the safe interval."""
    from dataclasses import dataclass as dc

    @dc(frozen=True)
    class Ctx:
        speed_setpoint: object

    adv = SpeedAdvisor(Recorder(), window(), (90.0, 150.0))
    adv.reset(Ctx(lambda t: min(2.0 * t, 120.0) * RPM))
    for t in np.arange(0.0, 70.0, 0.5):
        adv.step(float(t), meas(float(t)))
    trace = adv.setpoint_trace(np.array([10.0, 50.0, 56.0, 65.0])) / RPM
    assert trace == pytest.approx([20.0, 100.0, 110.0, 110.0])
    assert len(adv.log) == 2                   # follow from t = 0, hold 110 rpm from 55.5 s: no log per sample


def test_held_reason_names_the_speed_held_not_where_following_began():
    """Following a ramp from rest into a 90-150 rpm band whose every speed is free: following began at t = 0 with the
    target clipped to 90 rpm (the log's entry); the reason for the 120 rpm held at the end names 120 rpm."""
    from dataclasses import dataclass as dc

    @dc(frozen=True)
    class Ctx:
        speed_setpoint: object

    free = SpeedWindow(220e3, GRID, (True,) * len(GRID), ("ends free",) * len(GRID), "nmpc")
    adv = SpeedAdvisor(Recorder(), free, (90.0, 150.0))
    adv.reset(Ctx(lambda t: min(2.0 * t, 120.0) * RPM))
    for t in np.arange(0.0, 70.0, 0.5):
        adv.step(float(t), meas(float(t)))
    assert adv.log[-1][2].startswith("set point 90 rpm")
    assert adv.held_reason(120.0) == "set point 120 rpm: the target; at 120 rpm the coupled model ends free"
    # a speed chosen instead of the target keeps its move's reason
    held = SpeedAdvisor(Recorder(), window(), (90.0, 150.0))
    held.reset(context(120.0))
    assert held.held_reason(110.0) == held.log[-1][2]
    assert held.held_reason(110.0).startswith("set point 110 rpm: at 120 rpm")


@dataclass(frozen=True)
class RigContext:
    """A context with the rig: the advisor ramps a speed it chooses at the drive's reference rate limit."""

    speed_setpoint: object
    rig: object


def test_advisor_ramps_a_chosen_speed_as_the_drive_ramps_the_drillers():
    """At 220 kN the window (80-110 rpm free) puts a target of 60 rpm at 80 rpm.  The driller's target reaches the
    advisor already ramped from rest at the drive's 2 rad/s^2 (toolbox.rig.ramped_setpoint); the chosen 80 rpm must
    come the same way, as the window's own run at 80 rpm did -- not as a step at t = 0.  Exact to rounding: the set
    point is the ramp 2 t rad/s until 80 rpm (4.19 s)."""
    from toolbox.rig import RigParameters
    rig = RigParameters()
    rate = rig.drive.speed_reference_rate_limit
    assert rate == pytest.approx(2.0)
    adv = SpeedAdvisor(Recorder(), window(), (50.0, 90.0))
    adv.reset(RigContext(lambda t: min(rate * t, 60 * RPM), rig))
    t_top = 80 * RPM / rate
    times = np.array([0.0, 1.0, 3.0, t_top, t_top + 1.0, 20.0])
    for t in np.arange(0.0, 20.01, 0.1):
        adv.step(float(t), meas(float(t)))
    assert adv.setpoint_trace(times) == pytest.approx(np.minimum(rate * times, 80 * RPM), abs=1e-12)
    assert [r for _, r, _ in adv.log] == [80.0]          # one choice, logged once


def test_advisor_holds_the_windows_bound_back_until_the_start_has_settled():
    """With settle_time, on_move gets no band (None) until the estimated bit speed has stayed within 10 % of the set
    point for settle_time: a slip that leaves the band restarts the clock; then the latest band is passed on."""
    from toolbox.closed_loop import Estimate
    moves = []
    adv = SpeedAdvisor(Recorder(), window(), (90.0, 150.0), settle_time=8.0,
                       on_move=lambda sp, band: moves.append((sp, band)))
    adv.reset(context(120.0))
    assert moves == [(pytest.approx(110 * RPM), None)]

    def est(t, w):
        return Estimate(t, ("bit_speed",), np.array([w]), np.eye(1), 1)

    sp = 110 * RPM
    for t, w in [(0.0, 0.0), (10.0, sp), (15.0, 1.05 * sp), (16.0, 1.2 * sp), (17.0, sp), (24.9, 0.95 * sp)]:
        adv.step(t, meas(t), est(t, w))
    assert adv.settled_at is None and len(moves) == 1    # the slip at 16 s restarted the clock
    adv.step(25.0, meas(25.0), est(25.0, 0.91 * sp))
    assert adv.settled_at == 25.0
    assert moves[-1][1] == pytest.approx((90 * RPM, 110 * RPM))
    with pytest.raises(ValueError, match="settle_time"):
        SpeedAdvisor(Recorder(), window(), (90.0, 150.0), settle_time=-1.0)


def test_nmpc_reference_bound_waits_for_the_start_to_settle():
    """The closed loop's wiring (studies.closed_loop_study._speed_advisor): an NMPC told a window keeps its own
    reference window (30-200 rpm) through the start, and takes the top of the safe interval once its estimated
    bit speed has stayed within 10 % of the set point for SETTLE_TIME; the low end stays its own."""
    from toolbox.closed_loop import Estimate
    from toolbox.parameters import seed001
    from studies.closed_loop_study import SETTLE_TIME, ClosedLoopCase, _speed_advisor

    class NMPCStub(Recorder):
        name = "nmpc-stub"

        def __init__(self):
            self.settings = type("S", (), {"speed_window": (30 * RPM, 200 * RPM)})()
            self.windows = []

        def set_speed_window(self, setpoint, limits):
            self.windows.append(tuple(limits))

    inner = NMPCStub()
    adv = _speed_advisor(ClosedLoopCase(controller="nmpc"), inner, seed001(), (window(), 120.0, (90.0, 150.0)))
    adv.reset(context(120.0))
    assert inner.windows == [pytest.approx((30 * RPM, 200 * RPM))]
    sp = 110 * RPM
    for t in np.arange(20.0, 20.0 + SETTLE_TIME + 0.05, 0.1):
        adv.step(float(t), meas(float(t)), Estimate(float(t), ("bit_speed",), np.array([sp]), np.eye(1), 1))
    assert adv.settled_at == pytest.approx(20.0 + SETTLE_TIME)
    assert inner.windows[-1] == pytest.approx((30 * RPM, 110 * RPM))


def test_advisor_holds_a_followed_target_below_the_top_of_its_interval():
    """The driller's target ramps from rest to 140 rpm; 80-110 rpm is free, so the advisor follows the ramp up to
    110 rpm and the set point -- also the one an MPC reads over its horizon -- never shows the ramp beyond it.
    Without a band (the target alone) the followed target is not held."""
    adv = SpeedAdvisor(Recorder(), window(), (90.0, 150.0))
    adv.reset(context(0.0).__class__(lambda t: min(20.0 * t, 140.0) * RPM))
    trace = adv.setpoint_trace(np.array([2.0, 5.0, 5.5, 6.0, 7.0, 60.0])) / RPM   # read before the steps: a horizon
    assert trace == pytest.approx([40.0, 100.0, 110.0, 110.0, 110.0, 110.0])
    alone = SpeedAdvisor(Recorder(), SpeedWindow(220e3, (140.0,), (True,), ("not simulated",)), (140.0, 140.0))
    alone.reset(context(0.0).__class__(lambda t: (140.0 if t < 30 else 160.0) * RPM))
    assert alone.setpoint_trace(np.array([10.0, 40.0])) / RPM == pytest.approx([140.0, 160.0])
