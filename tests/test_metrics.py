"""Metrics against synthetic signals with known answers, and Eq. 13/14 for Table 1."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from toolbox.metrics import (Metrics, compute_metrics, lateral_natural_frequency_hz, rolling_frequency_hz,
                             stick_slip_period, whirl_frequency, whirl_spectrogram)
from toolbox.parameters import seed001
from toolbox.simulation import SimulationResult

DT = 1e-3
CONTRACT_KEYS = ("ssi", "stick_fraction", "mean_bit_speed", "max_bit_speed", "min_bit_speed",
                 "stick_slip_period", "whirl_frequency_hz", "contact_fraction", "max_radial_displacement")


def make_result(t, parameters=None, **signals) -> SimulationResult:
    """A SimulationResult whose outputs are the given signals."""
    names = tuple(signals)
    outputs = np.column_stack([np.asarray(signals[n], float) for n in names]) if names else np.zeros((len(t), 0))
    empty = np.zeros((len(t), 0))
    return SimulationResult(np.asarray(t, float), empty, outputs, empty, (), (), names,
                            tuple("-" for _ in names), (), (), dict(parameters or {}), {}, {})


def grid(duration=100.0, dt=DT):
    return dt * np.arange(int(round(duration / dt)) + 1)


def relaxation(t, period=8.0, creep=0.15, peak=25.0, slip=2.0):
    """Creep at `creep` rad/s, then a half-sine slip pulse of length `slip` s up to `peak`."""
    phase = np.mod(t, period)
    out = np.full_like(t, creep)
    in_slip = phase >= period - slip
    out[in_slip] = creep + (peak - creep) * np.sin(np.pi * (phase[in_slip] - (period - slip)) / slip)
    return out


# -- torsional metrics ----------------------------------------------------------------------------
def test_sine_ssi_period_and_stats():
    t = grid()
    w = 10.0 + 3.0 * np.sin(2 * np.pi * 0.5 * t)
    m = compute_metrics(make_result(t, bit_speed=w))
    assert m.window_start == pytest.approx(70.0)
    assert m.window_end == pytest.approx(100.0)
    assert m.ssi == pytest.approx(0.3, abs=1e-4)
    assert m.ssi_peak_to_mean == pytest.approx(0.6, abs=2e-4)
    assert m.mean_bit_speed == pytest.approx(10.0, abs=1e-3)
    assert m.min_bit_speed == pytest.approx(7.0, abs=1e-4)
    assert m.max_bit_speed == pytest.approx(13.0, abs=1e-4)
    assert m.stick_slip_period == pytest.approx(2.0, abs=1e-4)
    assert m.stick_slip_cycles >= 14
    assert m.stick_fraction == 0.0 and m.stick_fraction_creep == 0.0


def test_relaxation_period_is_threshold_independent():
    t = grid()
    w = relaxation(t, period=8.2)
    r = make_result(t, bit_speed=w)
    periods = set()
    for thr in (0.1, 0.2, 0.5, 2.0):
        m = compute_metrics(r, window_start=70.0, stick_threshold=thr, creep_threshold=thr)
        periods.add(round(m.stick_slip_period, 6))
        assert m.stick_slip_period == pytest.approx(8.2, abs=2e-3)
    assert len(periods) == 1
    m = compute_metrics(r, window_start=70.0)
    # The creep at 0.15 rad/s is invisible to the 0.1 rad/s threshold (the seeds README pitfall) ...
    assert m.stick_fraction == 0.0
    # ... and caught by the 0.5 rad/s creep threshold: (8.2 - 2)/8.2 of the time, give or take the
    # pulse flanks below 0.5 rad/s and the partial cycle at the window edges.
    assert m.stick_fraction_creep == pytest.approx(6.2 / 8.2, abs=0.05)
    assert m.ssi == pytest.approx((25.0 - 0.15) / (2 * w[t >= 70].mean()), rel=1e-6)


def test_sawtooth_period():
    from scipy.signal import sawtooth
    t = grid()
    w = 12.0 + 10.0 * sawtooth(2 * np.pi * t / 7.3)
    m = compute_metrics(make_result(t, bit_speed=w), window_start=60.0)
    assert m.stick_slip_period == pytest.approx(7.3, abs=2e-3)


def test_period_none_for_negligible_or_too_few_cycles():
    t = grid()
    small = 10.0 + 0.2 * np.sin(2 * np.pi * t)               # SSI = 0.02 < 0.05
    m = compute_metrics(make_result(t, bit_speed=small))
    assert m.ssi == pytest.approx(0.02, abs=1e-4)
    assert m.stick_slip_period is None and m.stick_slip_cycles == 0
    slow = 10.0 + 5.0 * np.sin(2 * np.pi * t / 20.0)           # 1.5 cycles in the 30 s window
    assert compute_metrics(make_result(t, bit_speed=slow)).stick_slip_period is None
    constant = np.full_like(t, 12.57)
    m = compute_metrics(make_result(t, bit_speed=constant))
    assert m.ssi == 0.0 and m.stick_slip_period is None


def test_period_hysteresis_ignores_noise_at_mean_level():
    rng = np.random.default_rng(0)
    t = grid()
    w = relaxation(t, period=8.0) + 0.05 * rng.standard_normal(len(t))
    period, cycles = stick_slip_period(t[t >= 50], w[t >= 50])
    assert period == pytest.approx(8.0, abs=5e-3)
    assert cycles in (5, 6)


def test_ssi_none_when_mean_not_positive():
    t = grid(10.0)
    m = compute_metrics(make_result(t, bit_speed=np.zeros_like(t)))
    assert m.ssi is None and m.ssi_peak_to_mean is None and m.stick_slip_period is None
    assert m.stick_fraction == 1.0


# -- lateral metrics ------------------------------------------------------------------------------
def test_backward_whirl_frequency_and_contact():
    t = grid()
    a = 0.0225
    z = a * np.exp(-1j * 2 * np.pi * 7.6 * t)
    force = np.where(np.mod(t, 1.0) < 0.25, 3e4, 0.0)          # in contact a quarter of the time
    r = make_result(t, bit_speed=np.full_like(t, 12.57), x=z.real, y=z.imag, contact_force=force)
    m = compute_metrics(r)
    resolution = 1.0 / (m.window_end - m.window_start)
    assert m.whirl_frequency_hz == pytest.approx(-7.6, abs=resolution)
    assert m.whirl_frequency_hz == pytest.approx(-7.6, abs=2e-3)   # peak interpolation: well inside
    assert m.contact_fraction == pytest.approx(0.25, abs=1e-3)
    assert m.max_radial_displacement == pytest.approx(a)


def test_forward_whirl_with_static_offset():
    """A static offset would give a 0 Hz peak: the mean is removed (documented choice)."""
    t = grid()
    z = 0.01 + 0.004 * np.exp(1j * 2 * np.pi * (10.47 / (2 * np.pi)) * t)
    r = make_result(t, bit_speed=np.full_like(t, 10.47), x=z.real, y=z.imag)
    m = compute_metrics(r)
    assert m.whirl_frequency_hz == pytest.approx(10.47 / (2 * np.pi), abs=2e-3)
    assert m.whirl_frequency_hz > 0
    assert m.contact_fraction is None       # no contact_force and no radial_clearance parameter


def test_no_whirl_when_orbit_static_and_contact_from_radius():
    t = grid(20.0)
    x = np.full_like(t, 0.0226)
    r = make_result(t, parameters={"radial_clearance": 0.0225}, bit_speed=np.full_like(t, 5.0),
                    x=x, y=np.zeros_like(t))
    m = compute_metrics(r)
    assert m.whirl_frequency_hz is None
    assert m.contact_fraction == 1.0        # fallback: r >= r_c
    assert whirl_frequency(t, x + 0j) is None


def test_torsion_only_has_no_lateral_metrics():
    t = grid(20.0)
    m = compute_metrics(make_result(t, bit_speed=np.full_like(t, 12.57)))
    assert m.whirl_frequency_hz is None and m.contact_fraction is None
    assert m.max_radial_displacement is None and m.mean_radial_displacement is None
    assert m.lateral_natural_frequency_hz is None and m.rolling_frequency_hz is None


# -- Eq. 13 and Eq. 14 for Table 1 ----------------------------------------------------------------
def test_eq13_table1_is_3_99_not_3_89():
    p = seed001()                                    # 220 kN
    f0 = lateral_natural_frequency_hz(p, include_bit_torque=False)
    assert f0 == pytest.approx(3.99, abs=0.005)
    assert f0 == pytest.approx(p.lateral_natural_frequency_hz, rel=1e-12)
    f = lateral_natural_frequency_hz(p, 12.57)
    assert f == pytest.approx(3.98, abs=0.005)
    assert f < f0
    assert abs(f - 3.89) > 0.08                      # the paper's printed value is not reproduced


def test_eq14_rolling_frequencies():
    p = seed001()
    assert rolling_frequency_hz(p, 12.57) == pytest.approx(-7.60, abs=0.005)
    assert rolling_frequency_hz(p, 10.47) == pytest.approx(-6.33, abs=0.005)
    assert rolling_frequency_hz(p.as_dict(), 12.57) == rolling_frequency_hz(p, 12.57)


def test_eq13_none_when_buckled():
    params = dict(seed001().as_dict(), wob=1e9)
    assert lateral_natural_frequency_hz(params, 0.0) is None


def test_metrics_use_result_parameters_and_mean_speed():
    p = seed001()
    t = grid(20.0)
    r = make_result(t, parameters=p.as_dict(), bit_speed=np.full_like(t, 12.57))
    m = compute_metrics(r)
    assert m.lateral_natural_frequency_hz == pytest.approx(lateral_natural_frequency_hz(p, 12.57))
    assert m.rolling_frequency_hz == pytest.approx(-7.602, abs=1e-3)
    m2 = compute_metrics(r, params=p.replace(wob=160e3))
    assert m2.lateral_natural_frequency_hz == pytest.approx(4.10, abs=0.005)


# -- record, serialisation, validation ------------------------------------------------------------
def test_as_dict_contract_and_json():
    t = grid()
    z = 0.02 * np.exp(-1j * 2 * np.pi * 7.6 * t)
    r = make_result(t, parameters=seed001().as_dict(), bit_speed=relaxation(t), x=z.real, y=z.imag,
                    contact_force=np.zeros_like(t))
    m = compute_metrics(r)
    d = m.as_dict()
    for key in CONTRACT_KEYS:
        assert key in d
    assert all(v is None or type(v) is float for v in d.values())
    assert json.loads(json.dumps(d)) == d
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.ssi = 0.0  # type: ignore[misc]
    assert isinstance(m, Metrics)


def test_validation_errors():
    t = grid(10.0)
    r = make_result(t, bit_speed=np.ones_like(t))
    with pytest.raises(ValueError, match="samples"):
        compute_metrics(r, window_start=10.0 - 5 * DT)
    with pytest.raises(ValueError, match="window_start"):
        compute_metrics(r, window_start=20.0)
    with pytest.raises(ValueError, match="bit_speed"):
        compute_metrics(make_result(t, x=np.zeros_like(t)))
    with pytest.raises(ValueError, match="stick_threshold"):
        compute_metrics(r, stick_threshold=-1.0)
    with pytest.raises(ValueError, match="at least"):
        compute_metrics(make_result(t[:5], bit_speed=np.ones(5)))
    with pytest.raises(ValueError, match="'x'"):
        whirl_spectrogram(r)


# -- spectrogram ----------------------------------------------------------------------------------
def test_whirl_spectrogram_backward_negative():
    t = grid(20.0)
    z = 0.02 * np.exp(-1j * 2 * np.pi * 7.6 * t)
    r = make_result(t, x=z.real, y=z.imag)
    f, tt, S = whirl_spectrogram(r, nperseg=2048)
    assert np.all(np.diff(f) > 0) and f[0] < 0 < f[-1]
    assert S.shape == (len(f), len(tt))
    peak = f[np.argmax(S.mean(axis=1))]
    assert peak == pytest.approx(-7.6, abs=1.0 / (2048 * DT))
    assert tt[0] == pytest.approx(1024 * DT, abs=DT)
    f2, tt2, _ = whirl_spectrogram(r, nperseg=1024, t_start=10.0)
    assert tt2[0] > 10.0
    with pytest.raises(ValueError, match="nperseg"):
        whirl_spectrogram(r, nperseg=4096, t_start=18.0)


def test_controller_kpis_count_statuses_and_find_the_start_up_hand_over():
    """Constructed status logs (toolbox.closed_loop.STATUS_CODES): the start-up law's steps (3) are counted and
    kept out of the solve times; the hand-over is the first controller step after the last of them, skipping
    the samples where no step ran (-1); a law still running at the end hands over at the run's end."""
    from types import SimpleNamespace

    from toolbox.metrics import _controller_kpis
    t = np.arange(10) * 0.1
    status = np.array([3, -1, 3, 3, -1, -1, 0, 1, 2, 0])
    solve = np.where(status == 3, 5.0, np.where(status >= 0, 1e-3, np.nan))   # start-up steps are "slow"
    k = _controller_kpis(SimpleNamespace(time=t, controller_status=status, controller_time=solve))
    assert k["startup_steps"] == 3 and k["startup_end_s"] == pytest.approx(0.6)
    assert k["fallback_steps"] == 1 and k["controller_errors"] == 1
    assert k["controller_time_max_ms"] == pytest.approx(1.0)     # no start-up step in the solve times
    running = np.array([0, 3, 3, -1])
    k = _controller_kpis(SimpleNamespace(time=t[:4], controller_status=running, controller_time=np.full(4, 1e-3)))
    assert k["startup_end_s"] == pytest.approx(0.3) and k["startup_steps"] == 2
    k = _controller_kpis(SimpleNamespace(time=t[:3], controller_status=np.zeros(3, int),
                                         controller_time=np.full(3, 2e-3)))
    assert k["startup_steps"] == 0 and k["startup_end_s"] is None and k["controller_time_median_ms"] == pytest.approx(2.0)
