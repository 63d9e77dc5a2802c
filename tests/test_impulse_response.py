"""Tests of toolbox.impulse_response: Eq. 38-43 (corrected) and the CasADi finite-pulse simulation."""

import math

import numpy as np
import pytest

from toolbox.impulse_response import (
    StringSegment, convergence_study, impulse_response, seed000_segment, simulate_pulse_train,
    train_response)
from toolbox.oscillator import seed000


@pytest.fixture(scope="module")
def cycle30():
    return seed000().cycle_lps(30.0)


def test_eq39_hollow_cylinder():
    seg = StringSegment.from_pipe(0.127, 0.057, 1.0, density=7850.0, shear_modulus=80e9)
    m = 7850 * math.pi / 4 * (0.127 ** 2 - 0.057 ** 2)
    assert seg.inertia == pytest.approx(0.5 * m * (0.0635 ** 2 + 0.0285 ** 2), rel=1e-14)
    assert seg.stiffness == pytest.approx(math.pi * 80e9 * (0.127 ** 4 - 0.057 ** 4) / 32, rel=1e-13)
    assert seg.damping == 0.0
    assert seed000_segment().natural_frequency / (2 * math.pi) == pytest.approx(508.08, abs=0.01)
    damped = StringSegment.from_pipe(0.127, 0.057, 1.0, damping_ratio=0.05)
    assert damped.damping_ratio == pytest.approx(0.05, rel=1e-13)


@pytest.mark.parametrize("zeta", [0.0, 0.05])
def test_single_impulse_closed_form(zeta):
    seg = seed000_segment(zeta)
    t = np.linspace(0, 0.02, 2001)
    r = impulse_response(seg, [0.003], [0.2], t)
    s = np.clip(t - 0.003, 0, None)
    wn, wd = seg.natural_frequency, seg.damped_frequency
    expected = np.where(t > 0.003, 0.2 / (seg.inertia * wd) * np.exp(-zeta * wn * s) * np.sin(wd * s), 0.0)
    np.testing.assert_allclose(r.angle, expected, atol=1e-15)
    # angular velocity is the time derivative of the angle
    inner = (t > 0.0035) & (t < t[-2])   # central differences only
    np.testing.assert_allclose(np.gradient(r.angle, t)[inner], r.angular_velocity[inner],
                               atol=2e-3 * np.abs(r.angular_velocity).max())
    # the velocity jumps by H / J at the impact
    just_after = impulse_response(seg, [0.003], [0.2], [0.003 + 1e-12]).angular_velocity[0]
    assert just_after == pytest.approx(0.2 / seg.inertia, rel=1e-6)


def test_train_superposition_and_intervals(cycle30):
    """Corrected Eq. 42: between 2t1+t2 and 2t1+2t2 exactly three terms act, with H3 = -H1."""
    seg = seed000_segment()
    c = cycle30
    t1, t2 = c.hammer_stroke_time, c.fork_stroke_time
    t = np.linspace(2 * t1 + t2 + 1e-4, 2 * t1 + 2 * t2 - 1e-4, 101)
    r = train_response(seg, c, t)
    j, w = seg.inertia, seg.natural_frequency
    h1, h2 = c.impulses[0], c.impulses[1]
    by_hand = (h1 * np.sin(w * (t - t1)) + h2 * np.sin(w * (t - t1 - t2)) - h1 * np.sin(w * (t - 2 * t1 - t2))) / (j * w)
    np.testing.assert_allclose(r.angle, by_hand, rtol=1e-10, atol=1e-16)
    # before the first impact nothing moves
    r0 = train_response(seg, c, np.linspace(0, 0.99 * t1, 50))
    assert np.all(r0.angle == 0.0)


def test_response_scales_with_flow():
    """Before the second impact the angle is H1/(J w_n) sin(...), so its peak is exactly ~ q.

    Over a whole cycle the undamped segment is *not* monotone in flow: H2 lands t2 after H1 on a
    still-ringing segment and adds or cancels depending on w_n t2 (1.90e-4, 4.17e-4, 2.84e-4 rad
    at 20/25/30 L/s with the default segment).
    """
    seg, tool = seed000_segment(), seed000()
    first, whole = [], []
    for q in (20.0, 25.0, 30.0):
        c = tool.cycle_lps(q)
        t = np.linspace(0, c.period, 40001)
        th = np.abs(train_response(seg, c, t).angle)
        first.append(th[(t > c.impact_times[0]) & (t <= c.impact_times[1])].max())
        whole.append(th.max())
        assert first[-1] == pytest.approx(c.impulses[0] / math.sqrt(seg.inertia * seg.stiffness), rel=1e-6)
    np.testing.assert_allclose(np.array(first) / np.array([20.0, 25.0, 30.0]), first[0] / 20.0, rtol=1e-6)
    np.testing.assert_allclose(whole, [1.896e-4, 4.166e-4, 2.843e-4], rtol=2e-3)


def test_convergence_rates(cycle30):
    """CVODES with half-sine pulses -> analytic impulses as the width w -> 0.

    Measured (30 L/s, one cycle): onset-aligned pulses converge at rate 0.996 (O(w): the pulse
    centroid lags the impulse by w/2), centred pulses at rate 1.998 (O(w^2)).
    """
    seg = seed000_segment()
    widths = [2e-4, 1e-4, 5e-5, 2.5e-5]
    onset = convergence_study(seg, cycle30, widths, n_grid=1200, alignment="onset")
    centre = convergence_study(seg, cycle30, widths, n_grid=1200, alignment="centre")
    for r in (onset, centre):
        assert np.all(np.diff(r.angle_errors) < 0) and np.all(np.diff(r.velocity_errors) < 0)
    assert onset.angle_rate == pytest.approx(1.0, abs=0.1)
    assert onset.velocity_rate == pytest.approx(1.0, abs=0.1)
    assert centre.angle_rate == pytest.approx(2.0, abs=0.15)
    assert centre.velocity_rate == pytest.approx(2.0, abs=0.15)
    # leading-order constant of the O(w) error: relative error ~ w_n w / 2
    assert onset.angle_errors[-1] == pytest.approx(seg.natural_frequency * widths[-1] / 2, rel=0.05)
    assert centre.angle_errors[-1] < 1e-3


def test_simulation_with_damping_matches():
    seg = seed000_segment(0.1)
    t = np.linspace(0, 0.01, 801)
    ref = impulse_response(seg, [0.002, 0.006], [0.15, -0.05], t)
    sim = simulate_pulse_train(seg, [0.002, 0.006], [0.15, -0.05], 1e-6, t, alignment="centre")
    outside = (np.abs(t - 0.002) > 1e-6) & (np.abs(t - 0.006) > 1e-6)   # grid points inside a pulse differ by O(1)
    assert np.max(np.abs(sim.angle - ref.angle)[outside]) < 1e-5 * np.max(np.abs(ref.angle))
    assert np.max(np.abs(sim.angular_velocity - ref.angular_velocity)[outside]) < 1e-5 * np.max(np.abs(ref.angular_velocity))


def test_bad_inputs():
    with pytest.raises(ValueError, match="inertia"):
        StringSegment(inertia=-1.0, stiffness=1.0)
    with pytest.raises(ValueError, match="stiffness"):
        StringSegment(inertia=1.0, stiffness=float("nan"))
    with pytest.raises(ValueError, match="damping ratio"):
        StringSegment(inertia=1.0, stiffness=1.0, damping=3.0)
    with pytest.raises(ValueError, match="inner_diameter"):
        StringSegment.from_pipe(0.1, 0.2, 1.0)
    seg = seed000_segment()
    t = np.linspace(0, 0.01, 11)
    with pytest.raises(ValueError, match="overlap"):
        simulate_pulse_train(seg, [0.002, 0.0021], [1.0, 1.0], 5e-4, t)
    with pytest.raises(ValueError, match="alignment"):
        simulate_pulse_train(seg, [0.002], [1.0], 1e-4, t, alignment="left")
    with pytest.raises(ValueError, match="same shape"):
        impulse_response(seg, [0.1, 0.2], [1.0], t)
