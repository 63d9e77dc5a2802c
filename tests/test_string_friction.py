"""The along-string contact friction in the design models (issue 18): lumped onto the coarse string's nodes.

The design model carries the basis string's soft-string friction (the field plant's normal forces at the design
point, ``ModelConfig(lumped_friction=...)``), each row handed to the two coarse nodes that bracket it along the
compliance (:func:`toolbox.drillstring.lumped_friction`, :func:`toolbox.drillstring.lumped_node_share`).  The
oracle of the statics is the field plant itself: its 48 (50) elements in steady rotation, solved by Newton on the
builder's model.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from controllers.estimation import DISTURBANCE, EKF, FRICTION_SCALE, ROCK_FACTOR, estimator_model
from controllers.mpc import NMPCController, NMPCSettings
from toolbox.bitrock import bit_rock_torque
from toolbox.design_basis import nominal_basis
from toolbox.design_model import coarse_string, design_model, fitted_pendulum, node_friction_capacity
from toolbox.drillstring import lumped_node_share
from toolbox.model import ModelConfig, build_model
from toolbox.presets import plant_preset


@pytest.fixture(scope="module")
def deviated():
    p = plant_preset("field-deviated-5km")
    return p, nominal_basis(p.params, p.string)


def _steady(model, pv, speed):
    """Steady rotation at ``speed`` [rad/s] of a model driven by an ideal speed source: Newton on all its states
    (the twists are linear, the speeds stay at ``speed``).  Returns the state and the outputs by name."""
    x = np.array([speed if "speed" in n else 0.0 for n in model.state_names])
    f, jac = model.ode_function(), model.jacobian_functions()
    for _ in range(8):
        dx = np.linalg.solve(np.asarray(jac(x, [speed], pv)[0]), -np.asarray(f(x, [speed], pv)).ravel())
        x = x + dx
    assert np.max(np.abs(np.asarray(f(x, [speed], pv)))) < 1e-9
    return x, dict(zip(model.output_names, np.asarray(model.output_function()(x, [speed], pv)).ravel()))


def _node_twists(model, x, n):
    """Twist [rad] at each of the n lower nodes of a chain (the cumulative element twists)."""
    names = ["twist"] if n == 1 else [f"twist_{j}" for j in range(1, n + 1)]
    return np.cumsum([x[model.state_index(k)] for k in names])


@pytest.mark.parametrize("preset", ["field-deviated-5km", "field-well-b-2500m"])
def test_lumped_friction_keeps_the_strings_statics(preset):
    """In steady rotation at the operating speed, the design model with the lumped friction has the basis string's
    surface torque, its contact friction, its bit WOB and its twist at every coarse node, to 1e-9 relative (the
    lumping is exact for the statics, docs/robustness.md: what remains is round-off of sums of ~50 rows), for the
    pendulum and N = 2, 3, 5.  The plant's absolute mud drag (Couette on each node), which the design model carries
    as relative (Rayleigh) damping only, is switched off in both for the comparison; with it the plant's surface
    torque is higher by exactly its steady drag ``mu_mud sum(c_j) omega`` (1e-9)."""
    p = plant_preset(preset)
    basis = nominal_basis(p.params, p.string)
    w = p.params["surface_speed"]
    plant = build_model(ModelConfig(coupling="none", string=p.string))
    dry = p.params.replace(mud_viscosity=0.0)
    xp, yp = _steady(plant, plant.parameter_vector(dry), w)
    _, wet = _steady(plant, plant.parameter_vector(p.params), w)
    el = p.string.discretise()
    drag = p.params["mud_viscosity"] * el.node_couette.sum() * w
    assert wet["surface_torque"] - yp["surface_torque"] == pytest.approx(drag, rel=1e-9)
    assert yp["string_friction_torque"] > 0.3 * yp["surface_torque"]          # the friction matters here
    compliance = np.concatenate([[0.0], np.cumsum(1.0 / el.stiffness)])
    fine_twist = np.concatenate([[0.0], _node_twists(plant, xp, el.n_elements)])
    for n in (1, 2, 3, 5):
        dm = design_model(basis, n, friction=True)
        model = build_model(dataclasses.replace(dm.config, top_drive="speed"))
        xc, yc = _steady(model, model.parameter_vector(dm.params.replace(mud_viscosity=0.0)), w)
        for key in ("surface_torque", "string_friction_torque", "bit_wob"):
            assert yc[key] == pytest.approx(yp[key], rel=1e-9, abs=1e-9), (n, key)
        at_nodes = np.interp(np.arange(1, n + 1) / n * compliance[-1], compliance, fine_twist)
        np.testing.assert_allclose(_node_twists(model, xc, n), at_nodes, rtol=1e-9)


def test_lumped_node_share_conserves_each_row_and_is_exact_on_min():
    """Each row's shares sum to its fine shares' (1: nothing lost or made), and the weights w of a fine node at s_i
    satisfy sum_l w_l min(S_l, S_k) = min(s_i, S_k) at every coarse node S_k (the identity behind the statics)."""
    el = plant_preset("field-deviated-5km").string.discretise()
    for n in (1, 3, 7):
        share = lumped_node_share(el, n)
        assert share.shape == (len(el.ss_length), n + 1) and np.all(share >= -1e-15)
        np.testing.assert_allclose(share.sum(axis=1), 1.0, atol=1e-12)
        one_hot = np.eye(el.n_elements + 1)            # the fine nodes themselves as rows
        w = lumped_node_share(dataclasses.replace(el, ss_node_share=one_hot), n)
        s = np.concatenate([[0.0], np.cumsum(1.0 / el.stiffness)])
        S = np.arange(n + 1) / n * s[-1]
        np.testing.assert_allclose(w @ np.minimum(S[:, None], S[None, :]), np.minimum(s[:, None], S[None, :]),
                                   rtol=1e-12, atol=1e-12 * s[-1])
    with pytest.raises(ValueError, match="integer >= 1"):
        lumped_node_share(el, 0)


def test_the_friction_is_carried_when_asked(deviated):
    """``friction=True``: the coarse string carries 32.6 kN m kinetic on field-deviated-5km (the figure
    docs/robustness.md quotes, to 0.5 %); by default no model does (measured worse, docs/robustness.md); a lumped
    (seed-001) basis and a vertical well have no side force and carry none even when asked; the EKF's and the
    NMPC's options reach their design models; bad input raises."""
    p, basis = deviated
    dm = coarse_string(basis, 3, friction=True)
    lf = dm.config.lumped_friction
    assert lf.string == p.string.name and lf.n_elements == 3 and dm.name == "coarse-string-N3-friction"
    assert node_friction_capacity(dm.config, dm.params).sum() == pytest.approx(32.6e3, rel=5e-3)
    assert "32.6 kN m" in dm.derivation
    assert coarse_string(basis, 3).config.lumped_friction is None
    assert fitted_pendulum(basis).config.lumped_friction is None
    assert fitted_pendulum(basis, friction=True).config.lumped_friction.n_elements == 1
    lumped = plant_preset("seed001")
    assert coarse_string(nominal_basis(lumped.params), 3, friction=True).config.lumped_friction is None
    vertical = plant_preset("field-vertical-5km")              # no side force: nothing to carry
    assert coarse_string(nominal_basis(vertical.params, vertical.string), 3, friction=True).config.lumped_friction is None
    assert EKF(string_elements=3, string_friction=True).declare(basis).config.lumped_friction == lf
    assert EKF(string_elements=3).declare(basis).config.lumped_friction is None
    assert NMPCController(NMPCSettings(string_elements=3, string_friction=True)).declare(basis).config.lumped_friction == lf
    with pytest.raises(ValueError, match="lumped string"):
        ModelConfig(string=p.string, lumped_friction=lf)
    with pytest.raises(ValueError, match="lumped string"):
        ModelConfig(string_elements=2, lumped_friction=lf)
    with pytest.raises(ValueError, match="string_friction"):
        EKF(string_friction="yes")
    with pytest.raises(ValueError, match="string_friction"):
        NMPCSettings(string_friction=None)


def test_friction_jacobians_match_central_differences(deviated):
    """The EKF's model with the lumped friction and the friction scale: the continuous Jacobian of the right-hand
    side (the new friction terms, at a state with every node slipping, one node near its Stribeck drop) and the
    discrete RK4 Jacobian match central differences to 1e-6 relative (steps 1e-6 of each state's scale; absolute floor
    1e-8 of the largest entry, above the differences' round-off eps |x| / h ~ 3e-9 on states of ~30)."""
    p, basis = deviated
    dm = coarse_string(basis, 3, top_drive="torque", friction=True)
    em = estimator_model(3, disturbance=False, lumped_friction=dm.config.lumped_friction, friction_scale=True)
    assert em.names[-2:] == (ROCK_FACTOR, FRICTION_SCALE)
    pv = em.model.parameter_vector(dm.params)
    x = np.array([12.0, 30.0, 11.0, 25.0, 1.2, 20.0, 10.5, 1.0, 1.1])     # pipe node 2 at 1.2 rad/s (v = 0.1 m/s)
    assert len(x) == em.n
    u = 3.5e4
    f = ca.Function("f", [em.xa, em.u, em.p], [em.rhs])
    J = np.asarray(ca.Function("J", [em.xa, em.u, em.p], [ca.jacobian(em.rhs, em.xa)])(x, u, pv))
    A = np.asarray(em.step_jacobian(x, u, pv))
    scale = np.array([10.0 if "speed" in n else 10.0 if "twist" in n else 1.0 for n in em.names])
    for j in range(em.n):
        e = np.zeros(em.n)
        e[j] = 1e-6 * scale[j]
        fd = (np.asarray(f(x + e, u, pv)).ravel() - np.asarray(f(x - e, u, pv)).ravel()) / (2 * e[j])
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-6, atol=1e-8 * np.abs(J).max())
        fd = (np.asarray(em.step(x + e, u, pv)).ravel() - np.asarray(em.step(x - e, u, pv)).ravel()) / (2 * e[j])
        np.testing.assert_allclose(A[:, j], fd, rtol=1e-6, atol=1e-8 * np.abs(A).max())   # round-off eps |x| / h ~ 3e-9


def test_friction_scale_scales_the_along_string_friction(deviated):
    """With every node at the operating speed the friction scale's column of the Jacobian is minus each node's
    friction over its inertia (the friction is linear in mu_k; top drive and nodes 1-3 all loaded), and the column's
    torques add up to the model's ``string_friction_torque`` output (1e-9).  Without penetration (ROP 0): the scale
    also scales the axial drag, which moves the bit's WOB and so the bit torque (by 0.2 % of the friction here)."""
    p, basis = deviated
    dm = coarse_string(basis, 3, top_drive="torque", friction=True)
    em = estimator_model(3, lumped_friction=dm.config.lumped_friction, friction_scale=True)
    pv = em.model.parameter_vector(dm.params.replace(rate_of_penetration=0.0))
    w = dm.params["surface_speed"]
    x = np.array([w if "speed" in n else 1.0 if n in (ROCK_FACTOR, FRICTION_SCALE) else 0.0 for n in em.names])
    J = np.asarray(ca.Function("J", [em.xa, em.u, em.p], [ca.jacobian(em.rhs, em.xa)])(x, 0.0, pv))
    col = J[:, em.names.index(FRICTION_SCALE)]
    outputs = dict(zip(em.model.output_names, np.asarray(em.model.output_function()(x[:em.nx], 0.0, pv)).ravel()))
    m = em.model
    speeds = [m.state_index(n) for n in ("pipe_speed_1", "pipe_speed_2", "bit_speed")]
    I_p = 3.0 * (dm.params["string_inertia"] - dm.params["bha_inertia"])
    inertia = np.array([I_p / 3, I_p / 3, I_p / 6 + dm.params["bha_inertia"]])
    node_torque = -col[speeds] * inertia                       # the friction on nodes 1..3 at scale 1
    top = -col[m.state_index("top_drive_speed")] * dm.params["top_drive_inertia"]
    assert top + node_torque.sum() == pytest.approx(outputs["string_friction_torque"], rel=1e-9)
    assert np.all(node_torque > 0) and top > 0


def test_disturbance_and_friction_scale_are_not_separable_at_an_operating_point(deviated):
    """Observability of the EKF's linearised model (N = 3 with the friction, 8 states) at steady drilling on
    field-deviated-5km, from the top-drive speed and the surface torque, scaled as in
    tests/test_disturbance_estimation.py (speeds 10 rad/s, twists 1 rad, rock and scale 1, torque T_bit): with the
    disturbance alone or the friction scale alone the rank is 8 of 8, with both 8 of 9 (singular values below 1e-8
    of the largest: the deficient one ~1e-19, the smallest kept ~3e-7).  In steady rotation the surface sees the sum
    of the torques, not where they act.  (On field-vertical-5km there is no contact friction: the design model
    carries none, and the scale would be unobservable; test_the_friction_is_carried_when_asked.)"""
    for preset, ranks in (("field-deviated-5km", (8, 8, 8)),):
        p = plant_preset(preset)
        basis = nominal_basis(p.params, p.string)
        dm = coarse_string(basis, 3, top_drive="torque", friction=True)
        em = estimator_model(3, disturbance=True, lumped_friction=dm.config.lumped_friction, friction_scale=True)
        pv = em.model.parameter_vector(dm.params)
        w = dm.params["surface_speed"]
        model = build_model(dataclasses.replace(dm.config, top_drive="speed"))
        xs, ys = _steady(model, model.parameter_vector(dm.params), w)
        x = np.zeros(em.n)
        for i, name in enumerate(em.names):
            x[i] = w if "speed" in name else 1.0 if name in (ROCK_FACTOR, FRICTION_SCALE) else 0.0
            if "twist" in name:
                x[i] = xs[model.state_index(name)]
        u = ys["surface_torque"]
        rhs = np.asarray(ca.Function("f", [em.xa, em.u, em.p], [em.rhs])(x, u, pv)).ravel()
        assert np.max(np.abs(rhs)) < 1e-9 * u                     # the steady state of the EKF's own model
        A = np.asarray(ca.Function("A", [em.xa, em.u, em.p], [ca.jacobian(em.rhs, em.xa)])(x, u, pv))
        C = np.asarray(em.measure_jacobian(x, u, pv))
        T = float(bit_rock_torque("tucker-wang", w, dm.params.as_dict()))
        D = np.diag([10.0 if "speed" in n else T if n == DISTURBANCE else 1.0 for n in em.names])
        As, Cs = np.linalg.inv(D) @ A @ D, C @ D
        base = list(range(em.nx))
        i_d, i_s = em.names.index(DISTURBANCE), em.names.index(FRICTION_SCALE)
        for keep, want in zip((base + [i_d], base + [i_s], base + [i_d, i_s]), ranks):
            a, c = As[np.ix_(keep, keep)], Cs[:, keep]
            O = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(len(keep))])
            s = np.linalg.svd(O, compute_uv=False)
            assert np.sum(s > 1e-8 * s[0]) == want, (preset, keep)


def test_the_nmpc_holds_the_estimated_friction_scale(deviated):
    """The NMPC's parameters of a step: both friction factors times the estimate's friction scale, b0 times the
    rock factor, the disturbance in its slot (exact)."""
    p, basis = deviated
    ctl = NMPCController(NMPCSettings(string_elements=3, string_friction=True))
    dm = ctl.declare(basis)
    from controllers.prediction import build_prediction_model
    ctl.pm = build_prediction_model(dm.params, string_elements=3, lumped_friction=dm.config.lumped_friction)
    ctl._cache, ctl._disturbance, ctl._friction_scale = {}, -500.0, 1.25
    got = ctl._parameters(1.1)
    names = ctl.pm.model.parameter_names
    want = ctl.pm.parameter_vector(1.1, disturbance=-500.0)
    for name in ("friction_factor_cased", "friction_factor_open_hole"):
        want[names.index(name)] *= 1.25
    np.testing.assert_array_equal(got, want)


def test_the_ekf_carries_the_friction_scale_instead_of_the_disturbance(deviated):
    """``EKF(friction_scale=True)`` on a field basis whose coarse string carries friction: the scale is the last state
    (prior 1 +- 0.3, walk 0.3^2 / 600 s), the disturbance is off and the rock factor held (walk 0, std 1e-4); asking
    for both raises (one direction at an operating point); on a vertical well (no friction) the scale is not
    carried and the default disturbance is."""
    from tests.test_disturbance_estimation import _context
    p, basis = deviated
    ctx = dataclasses.replace(_context(p.params), design=basis)
    ekf = EKF(string_elements=3, string_friction=True, friction_scale=True)
    ekf.reset(ctx)
    assert ekf.names[-2:] == (ROCK_FACTOR, FRICTION_SCALE) and DISTURBANCE not in ekf.names
    assert ekf.rock_walk == 0.0 and ekf.P[-2, -2] == pytest.approx(1e-8)
    assert ekf.x[-1] == 1.0 and ekf.P[-1, -1] == pytest.approx(0.09)
    assert ekf.Q[-1, -1] == pytest.approx(0.09 / 600.0 * ctx.drive_sample_time, rel=1e-12)
    with pytest.raises(ValueError, match="one direction"):
        EKF(string_elements=3, string_friction=True, friction_scale=True, disturbance=True).reset(ctx)
    vertical = plant_preset("field-vertical-5km")
    ekf.reset(dataclasses.replace(_context(vertical.params), design=nominal_basis(vertical.params, vertical.string)))
    assert FRICTION_SCALE not in ekf.names and ekf.names[-1] == DISTURBANCE
