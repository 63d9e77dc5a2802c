"""The NMPC's start from rest (issue 16): the Z-Torque-like law until the first slip is over, then the NMPC.

The mechanism the start exists for, checked on the one-way coupled plant with the EKF from surface signals: the
first slip after break-out spins the bit up to its peak, and where that peak passes the speed at which the BHA's
synchronous unbalance orbit reaches the wall (the undamped Jeffcott rotor's orbit, ``toolbox.whirl``; 19.6 rad/s
at 220 kN), the slip throws the BHA onto the wall.
"""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from controllers.baselines import ztorque_controller
from controllers.mpc import RPM, NMPCController, NMPCSettings
from studies.closed_loop_study import run_case, strategy_case
from toolbox.closed_loop import ClosedLoop, Estimate, Measurement
from toolbox.model import ModelConfig
from toolbox.parameters import seed001
from toolbox.whirl import synchronous_orbit_radius

PARAMS = seed001()
NAMES = ("top_drive_speed", "twist", "bit_speed", "rock_factor")


def test_startup_settings_are_checked():
    for bad in ({"startup": "soft"}, {"startup_timeout": -1.0}, {"startup_settle": math.nan},
                {"startup_abort_margin": -0.1}):
        with pytest.raises(ValueError, match="startup"):
            NMPCSettings(**bad)


def _stepper(settings: NMPCSettings, target: float):
    loop = ClosedLoop(ModelConfig(coupling="none", top_drive="torque"), PARAMS.replace(surface_speed=target))
    controller = NMPCController(settings)
    ctx = loop.context(controller_every=10)
    controller.reset(ctx)
    ztorque = ztorque_controller(ctx.params)
    ztorque.reset(ctx)
    return controller, ztorque


def _meas(t, torque, w_td):
    return Measurement(t=t, top_drive_speed=w_td, surface_torque=torque, motor_torque=torque, flow=0.0,
                       standpipe_pressure=0.0)


def _est(t, bit, consistent=True):
    return Estimate(t, NAMES, np.array([bit, 10.0, bit, 1.0]), np.eye(4), 3, consistent)


def test_the_start_is_ztorques_law_until_the_first_slip_is_over():
    """Stepped on constructed signals: the reference is the Z-Torque law's (clipped to 0-200 rpm) to the last digit
    while the bit is stuck, through an inconsistent estimate (no fallback: the start needs no estimate), and through the slip up
    to its peak; the NMPC takes over at the first step the estimated bit speed comes back down through the set
    point, for good."""
    target = 12.57
    controller, ztorque = _stepper(NMPCSettings(solver="rti"), target)
    bits = [0.0] * 10 + [3.0, 8.0, 14.0, 18.0, 16.0, 13.0, 11.0] + [12.0] * 3
    statuses = []
    for k, bit in enumerate(bits):
        t, torque = 0.1 * k, 1e3 * k
        m = _meas(t, torque, min(0.5 * t, target))
        cmd = controller.step(t, m, _est(t, bit, consistent=k not in (5, 11)))
        # the law's reference, never below rest nor above the NMPC's window (200 rpm)
        expected = min(max(ztorque.step(t, m).speed_reference, 0.0), 200 * RPM)
        statuses.append(cmd.status)
        if cmd.status == "startup":
            assert cmd.speed_reference == pytest.approx(expected, rel=1e-12, abs=1e-12)
    over = bits.index(11.0)                      # 13 -> 11 crosses the set point 12.57 from above
    assert statuses[:over] == ["startup"] * over
    assert all(s in ("ok", "fallback") for s in statuses[over:]) and statuses[over] == "ok"
    assert controller.startup_end == pytest.approx(0.1 * over)
    assert controller.fallbacks == 0 and controller.summary()["startup_end"] == pytest.approx(0.1 * over)


def test_the_start_hands_over_when_settled_or_at_its_time_out():
    target = 12.57
    # no overshoot: within 10 % of the set point for startup_settle (1 s) after the break-out
    controller, _ = _stepper(NMPCSettings(solver="rti", startup_settle=1.0), target)
    for k in range(30):
        t = 0.1 * k
        cmd = controller.step(t, _meas(t, 5e3, target), _est(t, 0.0 if k < 5 else 0.95 * target))
        if k < 15:
            assert cmd.status == "startup", k
    assert controller.startup_end == pytest.approx(1.5)
    # a bit that never breaks out: the NMPC takes over at startup_timeout
    controller, _ = _stepper(NMPCSettings(solver="rti", startup_timeout=0.5), target)
    statuses = [controller.step(0.1 * k, _meas(0.1 * k, 5e3, 1.0), _est(0.1 * k, 0.0)).status for k in range(8)]
    assert statuses[:5] == ["startup"] * 5 and statuses[5] != "startup"
    # a string holding more than the design's break-out torque before break-out: the start is abandoned after
    # 0.5 s above (1 + startup_abort_margin) of it (the spring torque: the surface torque less the design's
    # damping times the top-drive speed), not before, and never with the margin None
    breakout = PARAMS.max_bit_torque_per_wob() * PARAMS["wob"]          # 13.4 kN m at 220 kN
    for margin, torque, expected in ((0.03, 1.10 * breakout, 5), (0.03, 1.01 * breakout, None),
                                     (None, 1.5 * breakout, None)):
        controller, _ = _stepper(NMPCSettings(solver="rti", startup_abort_margin=margin), target)
        statuses = [controller.step(0.1 * k, _meas(0.1 * k, torque, 1.0), _est(0.1 * k, 0.0)).status
                    for k in range(10)]
        first = next((k for k, st in enumerate(statuses) if st != "startup"), None)
        assert first == expected, (margin, torque / breakout, statuses)
        if expected is not None:
            assert controller.summary()["startup_reason"].startswith("abandoned: the string holds")
    # startup = "none": the NMPC from the first step
    controller, _ = _stepper(NMPCSettings(solver="rti", startup="none"), target)
    assert controller.step(0.0, _meas(0.0, 0.0, 0.0), _est(0.0, 0.0)).status != "startup"


@pytest.fixture(scope="module")
def starts():
    """220 kN at 120 rpm from rest, one-way plant, EKF from surface signals, 40 s (the Z-Torque start breaks out
    at ~24 s): the default start and the NMPC's own."""
    params = PARAMS.replace(surface_speed=120 * RPM)
    out = {}
    for law in ("ztorque", "none"):
        case = strategy_case("nmpc", params, duration=40.0, controller_options={"startup": law})
        out[law] = run_case(case)
    return out


def test_the_first_slip_stays_below_the_wall_speed_and_off_the_wall(starts):
    """The wall speed: where the synchronous orbit reaches the clearance (19.6 rad/s; the orbit is the closed-form
    Jeffcott radius, tests/test_whirl.py).  The Z-Torque start's first slip peaks below it (measured 18.8 rad/s)
    and the BHA never touches the wall; the NMPC's own start peaks above it (measured 24.2 rad/s) and the BHA hits
    the wall in the slip.  The start-up is reported: the steps it ran and when it handed over."""
    clearance = PARAMS["radial_clearance"]
    wall_speed = brentq(lambda w: synchronous_orbit_radius(PARAMS, w) - clearance, 10.0, 24.0)
    assert 19.0 < wall_speed < 20.0
    peaks, contact = {}, {}
    for law, outcome in starts.items():
        plant = outcome.result.plant
        peaks[law] = float(np.max(plant["bit_speed"]))
        contact[law] = float(np.max(plant["contact_force"]))
    assert peaks["ztorque"] < 0.98 * wall_speed and contact["ztorque"] == 0.0
    assert peaks["none"] > 1.1 * wall_speed and contact["none"] > 1e3
    k = starts["ztorque"].summary
    assert k["startup_steps"] > 100 and 15.0 < k["startup_end_s"] < 35.0
    # the whole-run KPIs say the same: the start, not only the KPI window
    for law, outcome in starts.items():
        assert outcome.summary["peak_bit_speed_run"] == pytest.approx(peaks[law], rel=1e-12)
    assert k["wall_contact_time_run_s"] == 0.0 and k["max_radial_displacement_run"] < clearance
    assert starts["none"].summary["wall_contact_time_run_s"] > 0.5
    assert starts["none"].summary["startup_steps"] == 0 and starts["none"].summary["startup_end_s"] is None
