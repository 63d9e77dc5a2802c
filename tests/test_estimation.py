"""EKF and MHE of the torsional string and the rock factor (controllers/estimation.py).

Scenario of every closed-loop test: the stiff-PI severe case (220 kN at 12.57 rad/s) from rest on the
drive as these tests were written (the set point stepped and the torque rate unlimited: STEPPED),
torque-driven top drive, seeded sensor noise; the plant stick-slips (period ~8 s, bit speed 0-28 rad/s).
The stiff PI acts on the measured top-drive speed only, so the plant's trajectory does not depend on the
estimator: runs that differ only in the estimator (or the telemetry) see the same truth and the same
noise.  Figures quoted in comments were measured with these seeds
(docs/estimation.md has them for five seeds).
"""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
from scipy.stats import chi2

from controllers.baselines import stiff_pi_controller
from controllers.estimation import (DISTURBANCE, EKF, MHE, ROCK_FACTOR, _ekf_function, estimate_errors, estimator_model,
                                    rock_factor_truth)
from toolbox.closed_loop import ClosedLoop, ParameterEvent
from toolbox.model import ModelConfig
from toolbox.parameters import seed001
from toolbox.rig import RigParameters

TORSION = ModelConfig(coupling="none", top_drive="torque")
B0 = 0.0239          # m, seed 001
#: The drive these tests were written on: the set point stepped to the target and the torque rate unlimited
#: (the drive's ramp and torque-rate limit opened).  On the default drive the MHE falls back in 24 of 1161
#: solves (2.1 %) instead of 10.
STEPPED = RigParameters().replace(speed_reference_rate_limit=1e6, torque_rate_limit=1e12)


@pytest.fixture(scope="module")
def params():
    return seed001()


@pytest.fixture(scope="module")
def plant(params):
    return ClosedLoop(TORSION, params, rig=STEPPED)


@pytest.fixture(scope="module")
def ekf_run(plant, params):
    est = EKF(record=True, disturbance=False)
    result = plant.run(stiff_pi_controller(params), 100.0, estimator=est, seed=2)
    return result, est


# ------------------------------------------------------------------------------------------------
# The model: the same symbolic plant, augmented; its discrete map and Jacobian
# ------------------------------------------------------------------------------------------------
def test_rock_factor_scales_the_bit_torque_of_the_symbolic_model(params):
    """The augmentation b0 -> b0 rock (casadi.substitute) scales T_bit and nothing else.

    At any state, I_m (d bit_speed/dt)(rock) - I_m (d bit_speed/dt)(1) = -(rock - 1) T_bit(bit_speed),
    with T_bit from the independent numpy law in toolbox.parameters; the other derivatives do not move.
    Tolerance 1e-9 relative: both sides are double-precision evaluations of the same sums.
    """
    em = estimator_model()
    assert em.names == ("top_drive_speed", "twist", "bit_speed", ROCK_FACTOR)
    f = em.model.ode_function()
    p = em.model.parameter_vector(params)
    rhs = ca.Function("rhs_aug", [em.xa, em.u, em.p], [em.rhs])
    for td, tw, w in [(12.57, 30.0, 20.0), (12.0, 45.0, 0.1), (3.0, 5.0, 1.5)]:
        x = np.array([td, tw, w])
        base = np.asarray(rhs(np.append(x, 1.0), 1e4, p)).ravel()
        np.testing.assert_allclose(base[:3], np.asarray(f(x, 1e4, p)).ravel(), rtol=1e-12)
        assert base[3] == 0.0                                   # random walk: no drift
        scaled = np.asarray(rhs(np.append(x, 1.3), 1e4, p)).ravel()
        t_bit = float(params.bit_torque(w))
        I_m = params["string_inertia"]
        assert I_m * (scaled[2] - base[2]) == pytest.approx(-0.3 * t_bit, rel=1e-9)
        np.testing.assert_array_equal(scaled[:2], base[:2])


@pytest.mark.parametrize("state", [(12.57, 30.0, 20.0, 1.0), (12.57, 45.0, 0.1, 1.2), (3.0, 5.0, 0.0, 0.8)])
def test_discrete_jacobian_matches_central_differences(params, state):
    """The exact Jacobian of the RK4 map (casadi.jacobian) against central differences of the same map.

    States: slip (bit at 20 rad/s), creep (0.1 rad/s, where the bit's pole is ~ -94 1/s and
    dx+/dx of the bit speed is 0.39) and rest.  Steps h = 1e-6 (1 + |x_j|): truncation O(h^2) ~ 1e-12,
    rounding ~ eps |x| / h ~ 1e-9 (measured: at most 4e-9); tolerance 1e-7 absolute on entries of
    size 1e-3..1.
    """
    em = estimator_model()
    p = em.model.parameter_vector(params)
    x, u = np.array(state, float), 1e4
    A = np.asarray(em.step_jacobian(x, u, p))
    A_fd = np.zeros_like(A)
    for j in range(len(x)):
        h = 1e-6 * (1.0 + abs(x[j]))
        e = np.zeros(len(x))
        e[j] = h
        A_fd[:, j] = (np.asarray(em.step(x + e, u, p)).ravel() - np.asarray(em.step(x - e, u, p)).ravel()) / (2 * h)
    np.testing.assert_allclose(A, A_fd, atol=1e-7, rtol=0)
    assert abs(A[2, 2]) < 1.0                                    # the bit's mode decays over a sample


def test_ekf_cycle_predicts_with_the_rk4_map_and_its_jacobian(params):
    """With the measurement switched off, the one-call EKF Function returns x+ = F(x) and
    P+ = A P A' + Q with A the Jacobian tested above (to 1e-12 relative: same arithmetic)."""
    em = estimator_model()
    fun = _ekf_function(em)
    p = em.model.parameter_vector(params)
    x = np.array([12.5, 30.0, 20.0, 1.1])
    rng = np.random.default_rng(0)
    L = rng.standard_normal((4, 4)) * 0.1
    P = L @ L.T + 1e-3 * np.eye(4)
    Q = np.diag([1e-6, 1e-10, 1e-4, 1e-6])
    R = np.diag([1e-4, 4e4])
    out = np.asarray(fun(np.concatenate([x, P.ravel(order="F")]), 1e4, [12.5, 6000.0], p, Q, R, 13.8, 0.0)).ravel()
    A = np.asarray(em.step_jacobian(x, 1e4, p))
    np.testing.assert_allclose(out[:4], np.asarray(em.step(x, 1e4, p)).ravel(), rtol=1e-12)
    np.testing.assert_allclose(out[4:20].reshape(4, 4, order="F"), A @ P @ A.T + Q, rtol=1e-10, atol=1e-14)
    assert out[23] == 0.0                                         # not accepted: the update was off


# ------------------------------------------------------------------------------------------------
# EKF on the severe case
# ------------------------------------------------------------------------------------------------
def test_ekf_bit_speed_error_after_20_s_is_within_5_percent_of_the_mean(ekf_run):
    """Acceptance: bit-speed RMS error after 20 s <= 5 % of the mean bit speed (measured 0.79 %)."""
    result, est = ekf_run
    assert result.estimator == "ekf" and result.estimate_names == ("top_drive_speed", "twist", "bit_speed",
                                                                   ROCK_FACTOR)
    e = estimate_errors(result, after=20.0, covariances=est)
    assert e.mean_bit_speed == pytest.approx(12.9, abs=0.3)       # stick-slip around the 12.57 rad/s set point
    assert e.relative_bit_speed_rms <= 0.05
    # The rock factor (truth 1) stays within 2 % (measured rms 0.005).
    assert e.rms(ROCK_FACTOR) < 0.02
    # The gate at the 0.999 chi-square quantile should reject ~0.1 % of good samples (measured 7
    # of 10000); far more would mean a mis-modelled measurement, none is possible but unlikely.
    assert est.counters["updates"] == 10000
    assert est.counters["rejected"] <= 30
    assert est.counters["inconsistent_samples"] == 0 and bool(np.all(result.estimate_consistent))


def test_the_default_ekf_carries_the_disturbance_and_keeps_the_bit_speed(plant, params):
    """The default filter (the bit-torque disturbance, the rock factor held) on the same stick-slip run: the bit
    speed within 5 % of the mean after 20 s like the rock-factor filter (measured 0.70 %, the rock-factor
    filter 0.79 %), and the disturbance near its truth, 0 N m: within 2 % of the 5.9 kN m design bit torque
    (measured 29 N m rms, 0.5 %; the margin is for other noise seeds)."""
    est = EKF(record=True)
    result = plant.run(stiff_pi_controller(params), 100.0, estimator=est, seed=2)
    assert result.estimate_names[-2:] == (ROCK_FACTOR, DISTURBANCE)
    e = estimate_errors(result, after=20.0, covariances=est)
    assert e.relative_bit_speed_rms <= 0.05, e.relative_bit_speed_rms
    assert e.rms(DISTURBANCE) < 0.02 * est.torque_scale, e.rms(DISTURBANCE)
    assert e.rms(ROCK_FACTOR) < 1e-3                              # held at 1


def test_ekf_nees_is_inside_the_upper_chi_square_bound(ekf_run):
    """NEES over (top_drive_speed, twist, bit_speed, rock_factor), 4 degrees of freedom, 95 % band
    [0.484, 11.14], samples after 20 s.

    The plant here has no process noise (a deterministic N = 1 string), while the filter carries
    Q > 0 (unmodelled modes of a real string, the rock factor's random walk): its covariance is
    conservative, so the NEES is consistent one-sided only.  Asserted: at least 95 % of the samples
    below the upper bound (measured 99.9 %); and, against a grossly conservative covariance, at least
    75 % inside the two-sided band (measured 85 %; below the band: 15 %, reported in the docs; the
    two-sided 90 % target is not met for this reason).
    """
    result, est = ekf_run
    e = estimate_errors(result, after=20.0, covariances=est)
    assert not e.diagonal
    lo, hi = e.nees_band(0.95)
    assert (lo, hi) == pytest.approx((chi2.ppf(0.025, 4), chi2.ppf(0.975, 4)))
    f = e.nees_fractions(0.95)
    assert f["above"] <= 0.05
    assert f["inside"] >= 0.75


def test_ekf_tracks_a_30_percent_step_in_b0_within_20_s(plant, params):
    """A formation change: b0 steps by +30 % at 30 s (not announced).  The rock factor must be back
    within 5 % of the truth (1.3) within 20 s and stay there (measured: 1.7 s here, at most 4.8 s
    over 4 step times x 5 seeds)."""
    est = EKF(disturbance=False)
    t_step = 30.0
    result = plant.run(stiff_pi_controller(params), 55.0, estimator=est, seed=5,
                       events=[ParameterEvent(t=t_step, changes={"b0": 1.3 * B0})])
    truth = rock_factor_truth(result)
    assert truth[result.time < t_step] == pytest.approx(1.0) and truth[result.time >= t_step] == pytest.approx(1.3)
    rock = result[f"estimate.{ROCK_FACTOR}"]
    assert abs(rock[result.time < t_step][-1] - 1.0) < 0.05        # before the step: nominal
    outside = np.flatnonzero((result.time >= t_step) & (np.abs(rock - truth) > 0.05 * truth))
    recovery = result.time[outside[-1]] - t_step if outside.size else 0.0
    assert recovery <= 20.0
    # ... and the bit speed stays well estimated through the change (measured 1.8 %).
    assert estimate_errors(result, after=20.0).relative_bit_speed_rms <= 0.05


def test_ekf_on_an_n10_string_stays_bounded(params):
    """Model mismatch: the N = 1 estimator on an N = 10 plant (higher torsional modes, a different
    surface torque during the start-up wave).  Measured: bit-speed RMS error 3.9-4.2 % after 20 s
    (five seeds); asserted < 6 %.
    The covariance is then optimistic (NEES above the band ~23 % of the time): reported, not asserted."""
    plant10 = ClosedLoop(ModelConfig(coupling="none", top_drive="torque", string_elements=10), params, rig=STEPPED)
    est = EKF(record=True, disturbance=False)
    result = plant10.run(stiff_pi_controller(params), 100.0, estimator=est, seed=2)
    e = estimate_errors(result, after=20.0, covariances=est)
    assert e.relative_bit_speed_rms < 0.06
    assert e.rms(ROCK_FACTOR) < 0.15                               # rock biased by the mismatch (measured 0.05)
    # The gate flags the mismatch during the start-up and the first slip (measured: episodes up to
    # 20.9 s, 7.8 s in all); afterwards the innovations pass the gate.
    assert np.all(result.estimate_consistent[result.time > 25.0])
    assert not np.all(result.estimate_consistent[result.time < 10.0])


# ------------------------------------------------------------------------------------------------
# Downhole telemetry: the out-of-sequence update
# ------------------------------------------------------------------------------------------------
def test_a_late_downhole_sample_is_fused_at_the_time_it_was_taken(params):
    """Roll-back: a window mean taken at 30 s that arrives 3 s late must leave the filter exactly where
    an on-time sample (no latency) leaves it, from its arrival on; before arrival the two differ.

    Three runs with the same seed (same truth, same noise, same telemetry value): latency 3 s,
    latency 0 s and telemetry off.  The on-time filter fuses at 30.00 s (the bit-speed std drops
    from 0.118 to 0.109 rad/s); from 33.00 s on, the late filter's means and covariances equal it to
    1e-9 (measured: bit-for-bit), and its rewritten buffer at 30.00 s holds the fused posterior.
    """
    runs = {}
    for label, changes in (("late", {}), ("on_time", {"telemetry_latency": 0.0}),
                           ("off", {"telemetry_interval": 1e9, "telemetry_window": 1.0})):
        est = EKF(record=True)
        r = ClosedLoop(TORSION, params, rig=STEPPED.replace(**changes)).run(
            stiff_pi_controller(params), 36.0, estimator=est, seed=3)
        runs[label] = (r, est)
    (late, e_late), (on_time, e_on), (off, e_off) = runs["late"], runs["on_time"], runs["off"]
    k_taken, k_arrived = 3000, 3300
    assert late.time[k_arrived] == pytest.approx(33.0)
    assert e_late.telemetry_log[0]["taken"] == pytest.approx(30.0)
    assert e_late.telemetry_log[0]["arrived"] == pytest.approx(33.0)
    assert e_late.counters["telemetry_fused"] == e_on.counters["telemetry_fused"] == 1
    assert e_off.counters["telemetry_received"] == 0
    i_bit = late.estimate_names.index("bit_speed")
    # On time: informative at the taken time.
    assert on_time.estimate_std[k_taken, i_bit] < 0.97 * off.estimate_std[k_taken, i_bit]
    assert abs(on_time.estimates[k_taken, i_bit] - off.estimates[k_taken, i_bit]) > 1e-2
    # Late: nothing before arrival (identical to telemetry off) ...
    np.testing.assert_array_equal(late.estimates[:k_arrived], off.estimates[:k_arrived])
    # ... and exactly the on-time filter from the arrival on.
    np.testing.assert_allclose(late.estimates[k_arrived:], on_time.estimates[k_arrived:], rtol=0, atol=1e-9)
    P_late = np.asarray(e_late.history["covariance"][k_arrived:])
    P_on = np.asarray(e_on.history["covariance"][k_arrived:])
    np.testing.assert_allclose(P_late, P_on, rtol=0, atol=1e-12)
    # The late filter's buffer was rewritten at the taken time: its posterior is the on-time one.
    b = e_late.buffered(e_late.sample_index - 600, e_late.sample_index - 600)       # t = 30.00 s
    assert b["t"][0] == pytest.approx(30.0)
    np.testing.assert_allclose(b["x"][0], on_time.estimates[k_taken], atol=1e-9)
    # The window-mean prediction before the update lies within 3 sigma of the noisy sample.
    log = e_late.telemetry_log[0]
    assert abs(log["value"] - log["predicted"]) < 3 * log["innovation_std"]


# ------------------------------------------------------------------------------------------------
# The innovation gate
# ------------------------------------------------------------------------------------------------
class _FaultySurfaceTorque:
    """Passes measurements to an estimator with the surface torque offset by dT [N m] on [t0, t1)."""

    name = "faulty"

    def __init__(self, estimator, faults):
        self.estimator, self.faults = estimator, faults

    def reset(self, context):
        self.estimator.reset(context)

    def update(self, t, m):
        offset = sum(dT for t0, t1, dT in self.faults if t0 - 1e-9 <= t < t1 - 1e-9)
        if offset:
            m = dataclasses.replace(m, surface_torque=m.surface_torque + offset)
        return self.estimator.update(t, m)


def test_gate_rejects_an_outlier_and_flags_a_persistent_fault(plant, params):
    """One 20 kN m spike (100 sigma) at 20.00 s is rejected and counted, the estimate barely moves;
    a 3 kN m offset (15 sigma) on [25, 27) s makes the filter inconsistent within 6 samples (more than
    5 rejections in 20) and it is consistent again, with a nominal error, within 6 s of the fault's end
    (measured: 3.7 s).  While inconsistent the gate is open (the default policy, docs/estimation.md), so
    the offset is absorbed into the state (bit-speed error up to 11 rad/s): the flag is what a controller
    must watch."""
    clean = EKF()
    r_clean = plant.run(stiff_pi_controller(params), 40.0, estimator=clean, seed=4)
    spiked = EKF()
    r_spike = plant.run(stiff_pi_controller(params), 40.0, seed=4,
                        estimator=_FaultySurfaceTorque(spiked, [(20.0, 20.01, 2e4)]))
    assert spiked.counters["rejected"] == clean.counters["rejected"] + 1
    assert bool(np.all(r_spike.estimate_consistent))
    k = 2050                                                        # 0.5 s later
    assert abs(r_spike.estimates[k, 2] - r_clean.estimates[k, 2]) < 0.05

    biased = EKF()
    r_bias = plant.run(stiff_pi_controller(params), 40.0, seed=4,
                       estimator=_FaultySurfaceTorque(biased, [(25.0, 27.0, 3e3)]))
    t, ok = r_bias.time, r_bias.estimate_consistent
    assert ok[t < 25.0].all()
    assert not ok[int(round(25.06 / 0.01))]                       # the 6th rejected sample
    assert biased.counters["inconsistent_samples"] > 50
    assert ok[t >= 33.0].all()
    # Recovered: after 33 s the bit-speed RMS error is within 20 % of the fault-free run's (measured
    # 0.089 vs 0.086 rad/s; both runs share truth and noise).
    err = r_bias["estimate.bit_speed"] - r_bias["bit_speed"]
    err_clean = r_clean["estimate.bit_speed"] - r_clean["bit_speed"]
    late = t >= 33.0
    assert np.sqrt(np.mean(err[late] ** 2)) < 1.2 * np.sqrt(np.mean(err_clean[late] ** 2))


# ------------------------------------------------------------------------------------------------
# MHE
# ------------------------------------------------------------------------------------------------
def test_mhe_bit_speed_error_after_20_s_is_within_3_percent(plant, params):
    """Acceptance: MHE (2 s horizon, 40 x 0.05 s, SQP + qrqp) bit-speed RMS error after 20 s <= 3 % of
    the mean (measured 0.74 %); fewer than 2 % of its solves fall back to the EKF (measured 10 of
    1161)."""
    mhe = MHE(ekf=EKF(record=True, disturbance=False), record=True)
    result = plant.run(stiff_pi_controller(params), 60.0, estimator=mhe, seed=2)
    assert result.estimator == "mhe" and mhe.horizon == pytest.approx(2.0)
    e = estimate_errors(result, after=20.0, covariances=mhe)
    assert e.relative_bit_speed_rms <= 0.03
    assert e.rms(ROCK_FACTOR) < 0.02
    assert mhe.counters["solves"] == (6000 - 200) // 5 + 1
    assert mhe.counters["failed"] <= 0.02 * mhe.counters["solves"]
    # The MHE is not a relabelled EKF: its bit speed differs from its internal filter's (measured
    # median difference 4.8e-3 rad/s over the samples after 20 s).
    ekf_bit = np.asarray(mhe.ekf.history["mean"])[:, 2]
    assert np.median(np.abs(result["estimate.bit_speed"] - ekf_bit)[result.time > 20.0]) > 1e-3


class _FlooredWeightMHE(MHE):
    """The MHE as it was before the fix: a state without process noise (the held rock factor, q = 0) weighted by
    ``1/sqrt(max(q, 1e-300))`` = 1e150 in the cost instead of having its noise held at 0."""

    def reset(self, context):
        super().reset(context)
        held = self._q_isq == 0.0
        self._q_isq[held] = 1e150
        n, block = self.ekf.n, 2 * self.ekf.n + 2 * self.mhe_every
        w = (np.arange(self.intervals)[:, None] * block + n + np.flatnonzero(held)[None, :]).ravel()
        self.lbx[w], self.ubx[w] = -np.inf, np.inf


def test_mhe_with_a_held_rock_factor_solves_where_a_floored_weight_gave_nan(plant, params):
    """The field basis' estimator: the disturbance carried, the rock factor held (walk 0).  Weighting its noise by
    1/sqrt(1e-300) put 1e300 on the Gauss-Newton Hessian: every solve's iterate was NaN (CasADi's ``nlp_fg`` NaN
    warnings) and fell back to the EKF, so the "MHE" of the field runs was its EKF.  Reproduced here (4 s from rest,
    40 solves): the old weighting fails every solve, as a counted non-finite result, with the EKF's finite estimate
    returned; the held noise fails none.  Exact counts: the runs are deterministic."""
    runs = {}
    for cls in (_FlooredWeightMHE, MHE):
        mhe = cls(ekf=EKF(disturbance=True, record=True), record=True)
        result = plant.run(stiff_pi_controller(params), 4.0, estimator=mhe, seed=2)
        assert np.all(np.isfinite(result.estimates))
        runs[cls] = (mhe, result)
    old, _ = runs[_FlooredWeightMHE]
    assert old.counters["solves"] == 41 and old.counters["failed"] == 41 == old.counters["failed_non_finite"]
    assert "non_finite" in old.last_failure and old.summary()["counters"]["failed"] == 41
    # On a failed solve the estimate is the internal EKF's, bit for bit (the solves are at k = 200, 205, ...).
    solved = np.arange(200, 401, 5)
    np.testing.assert_array_equal(np.asarray(old.history["mean"])[solved], np.asarray(old.ekf.history["mean"])[solved])
    new, result = runs[MHE]
    assert new.counters["solves"] == 41 and new.counters["failed"] == 0
    rock = new.names.index(ROCK_FACTOR)
    assert np.all(np.asarray(new.history["mean"])[:, rock] == pytest.approx(1.0, abs=1e-3))   # held (prior std 1e-4)
    # and the MHE is not its EKF: it moves the bit speed (measured median 7e-3 rad/s over the solves)
    mhe_bit = np.asarray(new.history["mean"])[solved, 2]
    assert np.median(np.abs(mhe_bit - np.asarray(new.ekf.history["mean"])[solved, 2])) > 1e-4


def test_mhe_does_not_hand_the_nlp_a_non_finite_prior(plant, params):
    """A NaN in the arrival prior is reported (``failed_non_finite_data``) before the solver is called, and the
    estimate is the EKF's."""
    mhe = MHE()
    plant.run(stiff_pi_controller(params), 2.05, estimator=mhe, seed=2)      # the horizon is full from k = 200
    assert mhe.counters["solves"] == 2 and mhe.counters["failed"] == 0
    ekf = mhe.ekf
    k = ekf.sample_index
    ekf._bx[(k - 200) % ekf._cap, 2] = np.nan                                 # the horizon's arrival mean
    assert mhe._solve(k) == "non_finite_data"
    assert mhe.counters["solves"] == 2 and "non-finite" in mhe.last_status


def test_mhe_takes_the_coarse_string_design_model(params):
    """``MHE(string_elements=3)`` runs the EKF's 3-element model end to end (states, solves) on a 3-element string
    plant; the options that contradict a given EKF raise.  A 0.4 s horizon (8 intervals) keeps the test short: the
    default 40-interval NLP of the 8-state model takes ~5 s to build."""
    from studies.closed_loop_study import make_estimator
    mhe = make_estimator("mhe", {"string_elements": 3, "intervals": 8, "record": True})
    assert mhe.string_elements == mhe.ekf.string_elements == 3
    plant3 = ClosedLoop(ModelConfig(coupling="none", top_drive="torque", string_elements=3), params, rig=STEPPED)
    result = plant3.run(stiff_pi_controller(params), 1.0, estimator=mhe, seed=2)
    assert mhe.names[:3] == ("top_drive_speed", "twist_1", "pipe_speed_1")
    assert mhe.names[-2:] == (ROCK_FACTOR, DISTURBANCE)                # the default: the disturbance, rock held
    assert mhe.counters["solves"] == 13 and mhe.counters["failed"] == 0 and np.all(np.isfinite(result.estimates))
    # Each solve's bit speed is within 3 sigma of the truth (sigma ~0.017 rad/s; measured at most 3.2e-4 rad/s off:
    # the design model is the plant's structure from the handbook string, 4 % off in stiffness).
    solved = np.arange(40, 101, 5)
    b = mhe.names.index("bit_speed")
    off = np.abs(np.asarray(mhe.history["mean"])[solved, b] - result["bit_speed"][solved])
    assert np.all(off < 3.0 * result.estimate_std[solved, b])
    summary = json.loads(json.dumps(mhe.summary(), allow_nan=False))      # the run's estimator_diagnostics
    assert summary["string_elements"] == 3 and summary["counters"]["solves"] == 13
    assert 0 < summary["solve_cpu_time_median_s"] <= summary["solve_cpu_time_max_s"]
    with pytest.raises(ValueError, match="contradicts"):
        MHE(ekf=EKF(), string_elements=3)
    with pytest.raises(ValueError, match="not both"):
        MHE(ekf=EKF(), ekf_options={"disturbance": True})
    # the EKF's keywords pass through, as a strategy file's estimator_options do for the EKF
    assert MHE(string_elements=3, disturbance=True, string_friction=True).ekf.string_friction is True
    with pytest.raises(TypeError):
        MHE(no_such_option=1)


def test_estimator_diagnostics_never_lose_a_run():
    """A run's ``estimator_diagnostics``: the estimator's ``summary()``, ``None`` without one, and a user's summary
    that raises or is no dict reported as such."""
    from studies.closed_loop_study import estimator_diagnostics

    class Raises:
        def summary(self):
            raise RuntimeError("boom")

    class Text:
        def summary(self):
            return "fine"

    assert estimator_diagnostics(None) is None and estimator_diagnostics(object()) is None
    assert estimator_diagnostics(Raises()) == {"error": "RuntimeError: boom"}
    assert estimator_diagnostics(Text()) == {"summary": "fine"}
    assert estimator_diagnostics(MHE(string_elements=2))["string_elements"] == 2
