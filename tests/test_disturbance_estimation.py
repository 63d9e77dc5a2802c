"""The unmodelled bit torque: the EKF's ``bit_torque_disturbance`` state and the NMPC's offset-free prediction.

The disturbance is the builder's ``bit_torque_disturbance`` input (``ModelConfig(disturbance_input=True)``), a
torque on the bottom node positive in the drilling direction, made a random-walk state of the EKF and a parameter
of the NMPC's prediction (:func:`toolbox.model.input_as_parameter`).  The truth plant of the convergence tests is
the same builder's model integrated by CVODES (not the EKF's RK4) with a constant extra torque.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from controllers.estimation import DISTURBANCE, EKF, ROCK_FACTOR, estimator_model
from controllers.prediction import DISTURBANCE_ESTIMATE, build_prediction_model
from toolbox.bitrock import bit_rock_torque
from toolbox.closed_loop import ControlContext, Measurement
from toolbox.design_basis import nominal_basis
from toolbox.drillstring import field_string_preset
from toolbox.model import ModelConfig, build_model, input_as_parameter
from toolbox.parameters import seed001
from toolbox.rig import RigParameters

TS = 0.01


@pytest.fixture(scope="module")
def params():
    return seed001()


def _context(params, string=None) -> ControlContext:
    w = params["surface_speed"]
    return ControlContext(params=params, rig=RigParameters(), config=ModelConfig(coupling="none", top_drive="torque"),
                          sample_time=TS, drive_sample_time=TS, computation_delay=0.0, speed_setpoint=lambda t: w,
                          flow_setpoint=lambda t: 0.0, tool=None, rated_flow=0.0, seed=0)


# ------------------------------------------------------------------------------------------------
# The model: one builder, the input made a state (EKF) or a parameter (NMPC)
# ------------------------------------------------------------------------------------------------
def test_input_as_parameter_is_the_builders_model_with_the_input_moved(params):
    """``input_as_parameter`` substitutes a symbol: f(x, u, [p; d]) equals the builder's f(x, [u; d], p) to 1e-12."""
    m = build_model(ModelConfig(coupling="none", top_drive="speed-loop", disturbance_input=True))
    mp = input_as_parameter(m, "bit_torque_disturbance")
    assert mp.input_names == ("speed_reference",) and mp.parameter_names[-1] == "bit_torque_disturbance"
    x = np.array([0.9, 11.0, 12.6, 5000.0])
    p = m.parameter_vector(params)
    for d in (0.0, -1500.0, 800.0):
        ref = np.asarray(m.ode_function()(x, [12.57, d], p)).ravel()
        got = np.asarray(mp.ode_function()(x, [12.57], mp.parameter_vector(params, bit_torque_disturbance=d))).ravel()
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    assert mp.parameter_vector(params)[-1] == 0.0                     # zero by default: the model without it
    with pytest.raises(KeyError, match="not an added parameter"):
        mp.parameter_vector(params, wob=1.0)


def test_disturbance_enters_the_bit_as_a_torque_and_its_jacobian_matches_differences(params):
    """d(bit_speed')/d(d) = 1/I_m exactly; the EKF's discrete Jacobian (with the disturbance column) matches
    central differences of its RK4 map to 1e-6 relative (step 1e-6 of each state's scale: truncation ~1e-12)."""
    em = estimator_model(disturbance=True)
    assert em.names == ("top_drive_speed", "twist", "bit_speed", ROCK_FACTOR, DISTURBANCE)
    p = em.model.parameter_vector(params)
    x = np.array([12.5, 20.0, 11.0, 1.1, -900.0])
    col = np.asarray(ca.Function("j", [em.xa, em.u, em.p], [ca.jacobian(em.rhs, em.xa)])(x, 8e3, p))[:, -1]
    np.testing.assert_allclose(col, [0, 0, 1.0 / params["string_inertia"], 0, 0], rtol=1e-12, atol=1e-15)
    A = np.asarray(em.step_jacobian(x, 8e3, p))
    scale = np.array([10.0, 10.0, 10.0, 1.0, 1e3])
    for j in range(5):
        h = 1e-6 * scale[j]
        e = np.zeros(5)
        e[j] = h
        fd = (np.asarray(em.step(x + e, 8e3, p)).ravel() - np.asarray(em.step(x - e, 8e3, p)).ravel()) / (2 * h)
        np.testing.assert_allclose(A[:, j], fd, rtol=1e-6, atol=1e-9 * np.abs(A).max())


def test_prediction_holds_the_disturbance_as_a_parameter(params):
    """The NMPC's model: a held disturbance d shifts the steady speed-loop integral by -d (the drive supplies the
    bit torque less d), and d = 0 is the model without it."""
    pm = build_prediction_model(params)
    assert pm.model.parameter_names[-1] == DISTURBANCE_ESTIMATE
    f = pm.augmented_rhs()
    w = params["surface_speed"]
    T = float(bit_rock_torque("tucker-wang", w, params.as_dict()))
    for d in (0.0, -2000.0):
        z = np.r_[pm.equilibrium_guess(w), w, 0.0]
        z[pm.index("twist")] = (T - d) / params["torsional_stiffness"]
        z[pm.index("speed_loop_integral")] = T - d
        zdot = np.asarray(f(z, [0.0, 0.0], pm.parameter_vector(1.0, disturbance=d))).ravel()
        assert np.max(np.abs(zdot[:pm.nx])) < 1e-9 * T               # steady: the held torque is in the balance


def test_rock_factor_and_disturbance_are_not_separable_at_an_operating_point(params):
    """Observability of the linearised augmented pair at steady drilling (220 kN, 12.57 rad/s), from the top-drive
    speed and the surface torque.  Scaled by typical magnitudes (speeds 10 rad/s, twist 1 rad, rock 1, torque
    T_bit), the observability matrix has rank 5 of 5 with either the rock factor or the disturbance and rank 4 of 5
    with both (tolerance: singular values below 1e-8 of the largest; the smallest non-zero one is ~1e-4, the
    deficient one ~1e-17).  Its null vector is (d rock, d dist) ~ (1, T_bit): both scale the bit torque alone."""
    w = params["surface_speed"]
    T = float(bit_rock_torque("tucker-wang", w, params.as_dict()))
    em = estimator_model(disturbance=True)
    p = em.model.parameter_vector(params)
    x = np.array([w, T / params["torsional_stiffness"], w, 1.0, 0.0])
    A = np.asarray(ca.Function("A", [em.xa, em.u, em.p], [ca.jacobian(em.rhs, em.xa)])(x, T, p))
    C = np.asarray(em.measure_jacobian(x, T, p))
    D = np.diag([10.0, 1.0, 10.0, 1.0, T])

    def svals(keep):
        As, Cs = (np.linalg.inv(D) @ A @ D)[np.ix_(keep, keep)], (C @ D)[:, keep]
        O = np.vstack([Cs @ np.linalg.matrix_power(As, i) for i in range(len(keep))])
        return np.linalg.svd(O, compute_uv=False), np.linalg.svd(O)[2][-1]

    for keep in ([0, 1, 2, 3], [0, 1, 2, 4]):
        s, _ = svals(keep)
        assert np.sum(s > 1e-8 * s[0]) == 4
    s, v = svals([0, 1, 2, 3, 4])
    assert np.sum(s > 1e-8 * s[0]) == 4
    v = v / v[3]                                                     # scaled null vector: (0, 0, 0, 1, 1)
    np.testing.assert_allclose(v, [0, 0, 0, 1, 1], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Convergence on a plant with a known extra torque
# ------------------------------------------------------------------------------------------------
def _run(params, extra_torque: float, duration: float, seed: int = 3):
    """The torque-driven pendulum (the builder's, with the disturbance input held at ``extra_torque`` [N m]),
    integrated by CVODES over each 10 ms sample, driven by the stiff PI (0.9 rad/s ramped set point: 12.57 rad/s
    at 5 s); the EKF (disturbance on, delay compensation off: the measurements are the instantaneous model
    outputs plus the rig's sensor noise) fed every sample.  Returns times and the estimates' means."""
    m = build_model(ModelConfig(coupling="none", top_drive="torque", disturbance_input=True))
    F = ca.integrator("F", "cvodes", {"x": m.x, "p": ca.vertcat(m.u, m.p), "ode": m.rhs}, 0.0, TS,
                      {"abstol": 1e-10, "reltol": 1e-10})
    h = m.output_function()
    p = m.parameter_vector(params)
    ekf = EKF(disturbance=True, delay_compensation=False)
    ekf.reset(_context(params))
    rng = np.random.default_rng(seed)
    sens = RigParameters().sensors
    w_ref, kp, ki = params["surface_speed"], 1e4, 2e3        # a stiff PI on the top-drive speed
    x, integ, u = np.zeros(m.nx), 0.0, 0.0
    t_log, est = [], []
    for k in range(int(round(duration / TS)) + 1):
        t = k * TS
        y = np.asarray(h(x, [u, extra_torque], p)).ravel()
        w_meas = x[m.state_index("top_drive_speed")] + sens.speed_noise * rng.standard_normal()
        T_meas = y[m.output_index("surface_torque")] + sens.torque_noise * rng.standard_normal()
        e = ekf.update(t, Measurement(t, w_meas, T_meas, u, 0.0, 0.0))
        t_log.append(t)
        est.append(e.mean.copy())
        err = min(w_ref, 0.9 * w_ref * t / 5.0 + 0.1 * w_ref) - w_meas
        integ += ki * err * TS
        u = float(np.clip(kp * err + integ, 0.0, params["motor_torque_limit"]))
        x = np.asarray(F(x0=x, p=np.r_[u, extra_torque, p])["xf"]).ravel()
    return np.array(t_log), np.array(est), ekf


def test_ekf_converges_to_a_constant_extra_torque(params):
    """A constant brake of 1500 N m (a quarter of the 5.9 kN m bit torque: mud drag or friction the model lacks) on
    the string (bit speed 9-15 rad/s): the disturbance estimate's mean over the last 10 s of 30 s is within 50 N m
    of it (measured 0.8 N m), no sample there more than 150 N m off (measured 83 N m: the rig's 200 N m torque
    noise, filtered), and the rock factor, held, stays 1."""
    t, est, ekf = _run(params, -1500.0, 30.0)
    i_d = ekf.names.index(DISTURBANCE)
    late = t >= 20.0
    d_mean = float(np.mean(est[late, i_d]))
    assert abs(d_mean + 1500.0) < 50.0, f"disturbance estimate {d_mean:.0f} N m (truth -1500)"
    assert np.max(np.abs(est[late, i_d] + 1500.0)) < 150.0
    assert np.all(np.abs(est[:, ekf.names.index(ROCK_FACTOR)] - 1.0) < 1e-3)


def test_ekf_disturbance_stays_near_zero_without_one(params):
    """No extra torque: the disturbance estimate's mean over the last 10 s is within 50 N m of 0 (measured 0.9 N m),
    no sample more than 150 N m off (measured 83 N m)."""
    t, est, ekf = _run(params, 0.0, 30.0)
    d = est[t >= 20.0, ekf.names.index(DISTURBANCE)]
    assert abs(float(np.mean(d))) < 50.0, f"disturbance estimate {np.mean(d):.0f} N m (truth 0)"
    assert np.max(np.abs(d)) < 150.0


def test_the_disturbance_is_on_by_default_on_every_basis(params):
    """Every design basis lacks something that acts as a torque (a field string's friction; any plant's damping or
    law shape unlike the designer's): by default the filter carries the disturbance with the rock factor held, on a
    lumped basis as on a field one; ``disturbance=False`` is the rock-factor filter."""
    field = dataclasses.replace(_context(params), design=nominal_basis(params, field_string_preset("field-vertical-5km")))
    assert field.design.field and not nominal_basis(params).field
    for context in (_context(params), field):
        ekf = EKF()
        ekf.reset(context)
        assert ekf.names[-2:] == (ROCK_FACTOR, DISTURBANCE) and ekf.rock_walk == 0.0
    # the walk: 30 % of the design's bit torque (5.9 kN m at 220 kN, 12.57 rad/s) over 600 s
    assert ekf.Q[-1, -1] == pytest.approx((0.3 * 5907.25) ** 2 / 600.0 * TS, rel=1e-4)
    rock = EKF(disturbance=False)
    rock.reset(field)
    assert DISTURBANCE not in rock.names and rock.rock_walk == 2e-4 and rock.carries_disturbance(field) is False


def test_the_nmpc_holds_the_estimated_disturbance_over_its_horizon(params):
    """Steady drilling under a 2 kN m brake the design model lacks: the drive supplies T_bit + 2000 N m and the twist
    holds it.  With the estimate's ``bit_torque_disturbance`` (-2000 N m) the NMPC's plan is at rest at the target
    (planned bit speed within 1e-6 rad/s of it over the horizon, measured 2e-9: the solver's tolerance); without it
    the same state is out of balance by 2 kN m and the plan's bit speed leaves the target by more than 1 rad/s
    (measured 3.1 rad/s)."""
    from controllers.mpc import NMPCController, NMPCSettings
    from toolbox.closed_loop import ClosedLoop, Estimate

    loop = ClosedLoop(ModelConfig(coupling="none", top_drive="torque"), params)
    w, d = params["surface_speed"], -2000.0
    T = float(params.bit_torque(w)) - d
    tw = T / params["torsional_stiffness"]
    meas = Measurement(t=0.0, top_drive_speed=w, surface_torque=T, motor_torque=T, flow=0.0, standpipe_pressure=0.0)
    spread = {}
    for names, values in ((("top_drive_speed", "twist", "bit_speed", ROCK_FACTOR, DISTURBANCE), [w, tw, w, 1.0, d]),
                          (("top_drive_speed", "twist", "bit_speed", ROCK_FACTOR), [w, tw, w, 1.0])):
        c = NMPCController(NMPCSettings(solver="rti", startup="none"))
        c.reset(loop.context(controller_every=10))
        c.step(0.0, meas, Estimate(0.0, names, np.array(values), np.eye(len(names)), 3))
        assert c._disturbance == (d if DISTURBANCE in names else 0.0)
        spread[len(names)] = float(np.max(np.abs(c.plan["bit_speed"] - w)))
    assert spread[5] < 1e-6 and spread[4] > 1.0, spread
