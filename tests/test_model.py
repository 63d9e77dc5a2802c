"""Physics oracles for the CasADi model of seed 001 (Eq. 1-9, seeds README corrections).

Everything the model is compared with is written out here, independently, from
the paper: Eq. 1 in polar coordinates (with m_t in every unbalance term,
gravity along +x, delta = Heaviside(r >= r_c)), Eq. 5-9, the closed-form damped
oscillator, the work-energy theorems.  The product's formulas are not re-used.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import simpson

from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.simulation import Simulator

PARAMS = seed001()
C = PARAMS.as_dict()          # flat name -> value (Table 1 + README corrections)
LATERAL_STATES = ("twist", "bit_speed", "bit_angle", "x", "y", "vx", "vy")


@pytest.fixture(scope="module")
def models():
    return {c: build_model(ModelConfig(coupling=c)) for c in ("none", "one-way", "two-way")}


# ---------------------------------------------------------------------------------------------
# Independent oracle: Eq. 1 (polar), Eq. 5-9
# ---------------------------------------------------------------------------------------------
def t_bit(w, c=C):
    """Eq. 8 (Tucker-Wang) with b0 a length (README item 1)."""
    return c["wob"] * c["b0"] * (np.tanh(c["b1"] * w) + c["b2"] * w / (1 + c["b3"] * w**2))


def k_lateral(w, c=C):
    """Eq. 5."""
    L = c["bha_length"]
    return (c["youngs_modulus"] * c["area_moment"] * np.pi**4 / (2 * L**3)
            - t_bit(w, c) * np.pi**3 / (2 * L**2) - c["wob"] * np.pi**2 / (2 * L))


def polar_terms(r, th, rd, thd, phi, w, tw, Omega, coupling, c=C):
    """Eq. 1 in polar coordinates, every term separately, plus Eq. 9.

    Returns phi'' and, for the two lateral lines, the list of terms (left side minus
    right side) *without* the inertia term, so that the residual of Eq. 1 is
    ``m_t (r'' - theta'^2 r) + sum(terms_r)`` and ``m_t (theta'' r + 2 r' theta') + sum(terms_t)``.
    """
    m, e, ch = c["bha_mass"], c["eccentricity"], c["hydraulic_damping"]
    R = c["bha_outer_diameter"] / 2
    g_sin = c["gravity"] * np.sin(c["inclination"])
    nu = np.sqrt(rd**2 + (thd * r)**2)                    # |nu| of Eq. 1
    delta = 1.0 if r >= c["radial_clearance"] else 0.0    # Heaviside (README item 7)
    F_n = c["contact_stiffness"] * (r - c["radial_clearance"])          # Eq. 6
    v_rel = w * R + thd * r                                              # Eq. 7
    F_fat = c["wall_friction"] * np.tanh(v_rel / c["friction_velocity"]) * F_n
    s, co = np.sin(phi - th), np.cos(phi - th)
    T_lat = (-ch * nu * (rd * e * s - r * thd * e * co)                  # Eq. 9, c_v = c_h
             - delta * F_n * e * s - delta * F_fat * (R - e * co))
    if coupling != "two-way":
        T_lat = 0.0
    # Eq. 1, line 3, with the twist tw = Omega t - phi:
    phi_dd = (-c["torsional_stiffness"] * (-tw) - c["torsional_damping"] * (w - Omega)
              - t_bit(w, c) + T_lat) / c["string_inertia"]
    terms_r = [ch * nu * rd, k_lateral(w, c) * r,
               -m * g_sin * np.cos(th), -m * e * w**2 * co, -m * e * phi_dd * s, delta * F_n]
    terms_t = [ch * nu * r * thd,
               +m * g_sin * np.sin(th),       # README item 6: -m_t g sin(alpha) sin(theta) on the right
               -m * e * w**2 * s, +m * e * phi_dd * co, delta * F_fat]
    return phi_dd, terms_r, terms_t, T_lat


def random_lateral_state(rng, contact: bool):
    """A state (model order) with r > 0 in a region where the smoothed switch equals the sharp one.

    Contact: r - r_c in [50 w, 0.5 mm], softplus(s) - s = log1p(exp(-s)) <= 2e-22 at s >= 50, i.e.
    a force error <= k_s w 2e-22 = 2e-19 N.  No contact: r <= r_c - 100 w, F_n <= k_s w e^-100.
    """
    rc, w = C["radial_clearance"], C["contact_width"]
    r = rng.uniform(rc + 50 * w, rc + 5e-4) if contact else rng.uniform(1e-3, rc - 100 * w)
    th = rng.uniform(-np.pi, np.pi)
    rd, vth = rng.uniform(-1, 1), rng.uniform(-2, 2)          # r', r theta' [m/s]
    vx = rd * np.cos(th) - vth * np.sin(th)
    vy = rd * np.sin(th) + vth * np.cos(th)
    tw, bs, phi = rng.uniform(-1, 3), rng.uniform(-1, 30), rng.uniform(0, 2 * np.pi)
    return np.array([tw, bs, phi, r * np.cos(th), r * np.sin(th), vx, vy])


def _eval(fun, x, u, p):
    return np.asarray(fun(x, u, p)).ravel()


def test_state_layout(models):
    assert models["none"].state_names == ("twist", "bit_speed")
    for c in ("one-way", "two-way"):
        assert models[c].state_names == LATERAL_STATES
        assert models[c].input_names == ("top_drive_speed",)


@pytest.mark.parametrize("coupling", ["one-way", "two-way"])
@pytest.mark.parametrize("contact", [False, True])
def test_cartesian_rhs_equals_polar_eq1(models, coupling, contact):
    model = models[coupling]
    f = model.ode_function()
    pv = model.parameter_vector(PARAMS)
    rng = np.random.default_rng(2024 + contact + 2 * (coupling == "two-way"))
    worst = 0.0
    for _ in range(200):
        xs = random_lateral_state(rng, contact)
        Omega = rng.uniform(5, 20)
        tw, w, phi, x, y, vx, vy = xs
        dx = _eval(f, xs, Omega, pv)
        r, th = math.hypot(x, y), math.atan2(y, x)
        rd = (x * vx + y * vy) / r
        thd = (x * vy - y * vx) / r**2
        # r'' and theta'' from the model's Cartesian acceleration (a = z''):
        ax, ay = dx[5], dx[6]
        a_r = ax * np.cos(th) + ay * np.sin(th)           # = r'' - r theta'^2
        a_t = -ax * np.sin(th) + ay * np.cos(th)          # = r theta'' + 2 r' theta'
        r_dd = a_r + r * thd**2
        th_dd = (a_t - 2 * rd * thd) / r
        phi_dd, terms_r, terms_t, _ = polar_terms(r, th, rd, thd, phi, w, tw, Omega, coupling)
        m = C["bha_mass"]
        inertia_r = m * (r_dd - thd**2 * r)
        inertia_t = m * (th_dd * r + 2 * rd * thd)
        res_r = inertia_r + sum(terms_r)
        res_t = inertia_t + sum(terms_t)
        scale_r = abs(inertia_r) + sum(abs(t) for t in terms_r)
        scale_t = abs(inertia_t) + sum(abs(t) for t in terms_t)
        # Torsion and kinematics: exact relations.
        scale_phi = (C["torsional_stiffness"] * abs(tw) + C["torsional_damping"] * abs(Omega - w)
                     + abs(t_bit(w))) / C["string_inertia"] + abs(phi_dd)
        worst = max(worst, abs(res_r) / scale_r, abs(res_t) / scale_t, abs(dx[1] - phi_dd) / scale_phi)
        np.testing.assert_allclose(dx[[0, 2, 3, 4]], [Omega - w, w, vx, vy], rtol=1e-15, atol=0)
    # Relative tolerance 1e-9 of the sum of |terms|: measured worst 2e-13 (round-off); the model's r and |v|
    # regularisations (sqrt(r^2 + 1e-18), sqrt(v^2 + 1e-18)) change r >= 1e-3 m and |v| by < 1e-12
    # relative.  Any sign or factor error in a term is >= 1e-6 of the scale here.
    assert worst < 1e-9, worst


def test_torsion_only_rhs(models):
    model = models["none"]
    f = model.ode_function()
    pv = model.parameter_vector(PARAMS)
    rng = np.random.default_rng(7)
    for _ in range(50):
        tw, w, Omega = rng.uniform(-1, 3), rng.uniform(-1, 30), rng.uniform(0, 20)
        dx = _eval(f, [tw, w], Omega, pv)
        phi_dd = (C["torsional_stiffness"] * tw + C["torsional_damping"] * (Omega - w) - t_bit(w)) \
            / C["string_inertia"]
        # 1e-12 relative: the same expression up to operation order.
        np.testing.assert_allclose(dx, [Omega - w, phi_dd], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("contact", [False, True])
def test_lateral_torque_eq9(models, contact):
    rng = np.random.default_rng(11 + contact)
    two, one = models["two-way"], models["one-way"]
    h2, h1, f1 = two.output_function(), one.output_function(), one.ode_function()
    pv2, pv1 = two.parameter_vector(PARAMS), one.parameter_vector(PARAMS)
    i2, i1 = two.output_index("lateral_torque"), one.output_index("lateral_torque")
    for _ in range(100):
        xs = random_lateral_state(rng, contact)
        Omega = rng.uniform(5, 20)
        tw, w, phi, x, y, vx, vy = xs
        r, th = math.hypot(x, y), math.atan2(y, x)
        rd, thd = (x * vx + y * vy) / r, (x * vy - y * vx) / r**2
        *_, T_lat = polar_terms(r, th, rd, thd, phi, w, tw, Omega, "two-way")
        # Eq. 9's terms reach ~1e5 N m in contact (F_fat R_co): compare relative to the sum of
        # the magnitudes of its three terms; 1e-9 as for Eq. 1.
        e, R, ch = C["eccentricity"], C["bha_outer_diameter"] / 2, C["hydraulic_damping"]
        F_n = C["contact_stiffness"] * max(r - C["radial_clearance"], 0.0)
        scale = (ch * math.hypot(rd, r * thd) * e * (abs(rd) + abs(r * thd))
                 + F_n * e + C["wall_friction"] * F_n * (R + e)) + 1e-3
        y2 = _eval(h2, xs, Omega, pv2)
        assert y2[i2] == pytest.approx(T_lat, abs=1e-9 * scale)
        # One-way: T_lat = 0 is applied, both in the output and in the string's acceleration.
        y1 = _eval(h1, xs, Omega, pv1)
        assert y1[i1] == 0.0
        phi_dd_torsion = (C["torsional_stiffness"] * tw + C["torsional_damping"] * (Omega - w) - t_bit(w)) \
            / C["string_inertia"]
        assert _eval(f1, xs, Omega, pv1)[1] == pytest.approx(phi_dd_torsion, rel=1e-12, abs=1e-12)
    if contact:
        # Non-trivial check: in contact, wall friction makes T_lat large (|T_lat| ~ mu F_n R_co).
        assert abs(T_lat) > 10.0


# ---------------------------------------------------------------------------------------------
# Jacobians vs central finite differences
# ---------------------------------------------------------------------------------------------
def _fd_check(model, xs, u, pv, steps, u_step, rtol):
    A, B, Cm, D = (np.asarray(M) for M in model.jacobian_functions()(xs, u, pv))
    worst = 0.0
    for fun, Jx, Ju in ((model.ode_function(), A, B), (model.output_function(), Cm, D)):
        f0 = np.abs(_eval(fun, xs, u, pv))
        J = np.hstack([Jx, Ju])
        Jfd = np.zeros_like(J)
        hs = np.r_[steps, u_step]
        for j in range(model.nx):
            d = np.zeros(model.nx)
            d[j] = hs[j]
            Jfd[:, j] = (_eval(fun, xs + d, u, pv) - _eval(fun, xs - d, u, pv)) / (2 * hs[j])
        Jfd[:, -1] = (_eval(fun, xs, u + u_step, pv) - _eval(fun, xs, u - u_step, pv)) / (2 * u_step)
        # Central differences: truncation ~ h^2 f'''/6, relative to the entry and, since a
        # small entry can be the difference of large parts (e.g. the friction's 1e8 N s/m slope
        # projected on e_x, e_y), to the row's largest change per step max_k |J_ik| h_k (unit-
        # consistent); round-off ~ eps |f| / h (second term, with a factor 100 of headroom).
        row = (np.abs(J) * hs[None, :]).max(axis=1, keepdims=True)
        tol = (rtol * (np.abs(J) + row / hs[None, :])
               + 100 * np.finfo(float).eps * (f0[:, None] + 1.0) / hs[None, :])
        worst = max(worst, float((np.abs(J - Jfd) / tol).max()))
    return worst


@pytest.mark.parametrize("coupling", ["none", "one-way", "two-way"])
def test_jacobians_match_finite_differences(models, coupling):
    model = models[coupling]
    pv = model.parameter_vector(PARAMS)
    rng = np.random.default_rng(5)
    # Steps: 1e-6 rad twist / angle, 1e-5 rad/s bit speed, 1e-8 m positions, 1e-7 m/s velocities,
    # 1e-5 rad/s top-drive speed.  Away from the friction switch (|v_rel| >> V_ref) these keep
    # the truncation error < 1e-8 relative.  Tolerance: rtol = 1e-6 in the metric of _fd_check.
    # Measured (40 states per case) with rtol = 1e-7: worst err/tol = 0.006 (no contact), 0.016
    # (contact), 0.43 (slow slip), i.e. errors <= 4e-8 of the row scale; rtol = 1e-6 leaves >= 20x.
    base = np.array([1e-6, 1e-5, 1e-6, 1e-8, 1e-8, 1e-7, 1e-7])[:model.nx]
    cases = [("free", 1.0)] if coupling == "none" else [("free", 1.0), ("contact", 1.0), ("slow-slip", 1e-2)]
    for kind, factor in cases:
        for _ in range(15):
            if coupling == "none":
                xs = np.array([rng.uniform(-1, 3), rng.uniform(-1, 30)])
            else:
                xs = random_lateral_state(rng, contact=kind != "free")
                if kind == "slow-slip":
                    # Contact with |v_rel| < 3 V_ref: the steep part of tanh(v_rel/V_ref) (slope
                    # mu F_n/V_ref ~ 1e8 N s/m) is exercised; steps 100x smaller resolve it.
                    r = math.hypot(xs[3], xs[4])
                    th = math.atan2(xs[4], xs[3])
                    vth = -xs[1] * C["bha_outer_diameter"] / 2 + rng.uniform(-3, 3) * C["friction_velocity"]
                    rd = rng.uniform(-1, 1)
                    xs[5] = rd * np.cos(th) - vth * np.sin(th)
                    xs[6] = rd * np.sin(th) + vth * np.cos(th)
                    assert r > C["radial_clearance"]
            worst = _fd_check(model, xs, rng.uniform(5, 20), pv, base * factor, 1e-5 * factor, rtol=1e-6)
            assert worst < 1.0, (kind, worst)


# ---------------------------------------------------------------------------------------------
# Torsion: free vibration, steady state, work-energy
# ---------------------------------------------------------------------------------------------
def test_free_torsional_vibration_closed_form(models):
    # wob = 0 -> T_bit = 0: I tw'' + c tw' + k tw = 0 at constant Omega (tw' = Omega - phi').
    p = PARAMS.replace(wob=0.0)
    I, k, c = C["string_inertia"], C["torsional_stiffness"], C["torsional_damping"]
    wn = math.sqrt(k / I)
    zeta = c / (2 * math.sqrt(k * I))
    assert 0 < zeta < 1                        # 0.235: underdamped, omega_n = 0.831 rad/s
    wd = wn * math.sqrt(1 - zeta**2)
    tw0, Omega = 0.5, 12.57
    res = Simulator(models["none"]).run(p, 30.0, x0=np.array([tw0, Omega]), input_signal=Omega)
    t = res.time
    exact = tw0 * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    err = np.abs(res["twist"] - exact).max()
    # Measured 7.1e-7 rad (1.4e-6 of tw0) at the default rtol = 1e-7: global error ~ 10 rtol.
    # Bound 3e-6 rad (4x).  A wrong omega_n or zeta by 1e-4 would give > 1e-5 rad.
    assert err < 3e-6, err
    # The bit speed follows: phi' = Omega - tw'.
    exact_rate = -tw0 * wn / math.sqrt(1 - zeta**2) * np.exp(-zeta * wn * t) * np.sin(wd * t)
    assert np.abs(res["bit_speed"] - (Omega - exact_rate)).max() < 3e-6


def test_free_vibration_converges_with_rtol(models):
    # The error above is the integrator's: at rtol = 1e-9 it falls to 2.7e-8 rad (measured); bound 1e-7.
    p = PARAMS.replace(wob=0.0)
    I, k, c = C["string_inertia"], C["torsional_stiffness"], C["torsional_damping"]
    wn, zeta = math.sqrt(k / I), c / (2 * math.sqrt(k * I))
    wd = wn * math.sqrt(1 - zeta**2)
    res = Simulator(models["none"], rtol=1e-9).run(p, 30.0, x0=np.array([0.5, 12.57]))
    t = res.time
    exact = 0.5 * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    assert np.abs(res["twist"] - exact).max() < 1e-7


@pytest.mark.parametrize("wob,Omega", [(160e3, 12.57), (220e3, 12.57), (160e3, 10.47), (220e3, 10.47)])
def test_steady_state_rhs_vanishes(models, wob, Omega):
    c = dict(C, wob=wob)
    tw_eq = t_bit(Omega, c) / c["torsional_stiffness"]
    p = PARAMS.replace(wob=wob, surface_speed=Omega)
    for coupling in ("none", "one-way"):
        model = models[coupling]
        xs = np.zeros(model.nx)
        xs[:2] = tw_eq, Omega
        if coupling == "one-way":
            xs[2:] = [0.3, 0.01, -0.004, 0.2, 0.1]     # any lateral state: T_lat = 0
        dx = _eval(model.ode_function(), xs, Omega, model.parameter_vector(p))
        # Scale of the terms: k_t tw_eq / I_m ~ 10 rad/s^2; 1e-12 relative is round-off.
        assert abs(dx[0]) < 1e-12 and abs(dx[1]) < 1e-12 * c["torsional_stiffness"] * tw_eq / c["string_inertia"]


def test_160kN_converges_to_equilibrium(models):
    # 160 kN @ 12.57: the start-up transient decays (README); measured twist error 6e-7
    # relative at 100 s, 2e-11 at 150 s (decay ~ e^-0.19 t).  Bounds at 150 s: 1e-8 relative
    # twist, 1e-6 rad/s bit speed over the last 10 s.
    c = dict(C, wob=160e3)
    Omega = 12.57
    tw_eq = t_bit(Omega, c) / c["torsional_stiffness"]
    res = Simulator(models["none"]).run(PARAMS.replace(wob=160e3, surface_speed=Omega), 150.0)
    assert abs(res["twist"][-1] - tw_eq) < 1e-8 * tw_eq
    assert np.abs(res.window(140.0)["bit_speed"] - Omega).max() < 1e-6


def test_torsional_work_energy_balance(models):
    # 220 kN @ 12.57, torsion alone: stick-slip.  E = 1/2 I phi'^2 + 1/2 k tw^2,
    # dE/dt = Omega T_surface - c (Omega - phi')^2 - T_bit phi'.
    I, k, c = C["string_inertia"], C["torsional_stiffness"], C["torsional_damping"]
    Omega = 12.57
    res = Simulator(models["none"], dt=5e-4).run(PARAMS, 30.0)
    tw, w = res["twist"], res["bit_speed"]
    assert w.max() > 2 * Omega                  # the run does stick-slip (max ~2.26 Omega)
    E = 0.5 * I * w**2 + 0.5 * k * tw**2
    surface = k * tw + c * (Omega - w)          # written here, not the model's output
    terms = [Omega * surface, -c * (Omega - w)**2, -t_bit(w) * w]
    work = simpson(sum(terms), x=res.time)
    scale = simpson(sum(np.abs(q) for q in terms), x=res.time)     # ~5.5e6 J
    # Simpson on a 0.5 ms grid: quadrature error << 1e-9 (halving dt changes the result by
    # 3e-8 relative); what remains is the integrator's (rtol 1e-7): measured 1.7e-7.  Bound 1e-6.
    assert abs(E[-1] - E[0] - work) < 1e-6 * scale, (E[-1] - E[0], work, scale)


def _lateral_power_terms(xs, Omega, c=C, smoothed=False):
    """sum F . v of Eq. 1's lateral forces, written out (CasADi symbols), for one-way coupling."""
    tw, w, phi, x, y, vx, vy = ca.vertsplit(xs)
    m, e, ch = c["bha_mass"], c["eccentricity"], c["hydraulic_damping"]
    rc, ks = c["radial_clearance"], c["contact_stiffness"]
    phi_dd = (c["torsional_stiffness"] * tw + c["torsional_damping"] * (Omega - w)
              - c["wob"] * c["b0"] * (ca.tanh(c["b1"] * w) + c["b2"] * w / (1 + c["b3"] * w**2))) \
        / c["string_inertia"]
    T_b = c["wob"] * c["b0"] * (ca.tanh(c["b1"] * w) + c["b2"] * w / (1 + c["b3"] * w**2))
    L = c["bha_length"]
    k_l = (c["youngs_modulus"] * c["area_moment"] * np.pi**4 / (2 * L**3)
           - T_b * np.pi**3 / (2 * L**2) - c["wob"] * np.pi**2 / (2 * L))
    r = ca.sqrt(x**2 + y**2)
    v = ca.sqrt(vx**2 + vy**2)
    v_r = (x * vx + y * vy) / r
    v_t = (x * vy - y * vx) / r
    if smoothed:   # the toolbox's documented regularisation: k_s w softplus((r - r_c)/w)
        wd = c["contact_width"]
        s = (r - rc) / wd
        F_n = ks * wd * (ca.fmax(s, 0) + ca.log1p(ca.exp(-ca.fabs(s))))
    else:          # the paper: delta(r) k_s (r - r_c)
        F_n = ca.if_else(r >= rc, ks * (r - rc), 0)
    F_fat = c["wall_friction"] * ca.tanh((w * c["bha_outer_diameter"] / 2 + v_t) / c["friction_velocity"]) * F_n
    g_sin = c["gravity"] * np.sin(c["inclination"])
    return [
        -ch * v * v**2,                                                  # drag -c_h |v| v . v
        -k_l * (x * vx + y * vy),                                        # elastic -k(phi') z . v
        m * g_sin * vx,                                                  # gravity along +x
        m * e * ((w**2 * ca.cos(phi) + phi_dd * ca.sin(phi)) * vx
                 + (w**2 * ca.sin(phi) - phi_dd * ca.cos(phi)) * vy),    # unbalance (m_t e)
        -F_n * v_r,                                                      # wall normal force
        -F_fat * v_t,                                                    # wall friction, -e_theta
    ]


@pytest.fixture(scope="module")
def one_way_state_at_4s(models):
    # 4.0 s from rest: 0.45 s before the first wall impact (4.446 s).
    return Simulator(models["one-way"]).run(PARAMS, 4.0).states[-1]


@pytest.mark.parametrize("smoothed", [False, True])
def test_lateral_work_energy_one_way(models, one_way_state_at_4s, smoothed):
    """1/2 m_t |v|^2 (T) - (0) = int sum(F . v) dt over 5 s with ~57 % of the time in contact.

    The power is integrated as extra states next to the model's own right-hand side
    (same integrator, same steps): on an output grid, the wall friction (which switches
    within ~1 us) is under-resolved even at dt = 1e-5 s (measured quadrature residual
    2e-4 of the scale), whereas here the integrator's error control covers it.
    """
    model = models["one-way"]
    Omega = 12.57
    q = ca.SX.sym("q", 2)
    P = _lateral_power_terms(model.x, Omega, smoothed=smoothed)
    X = ca.vertcat(model.x, q)
    rhs = ca.vertcat(model.rhs, sum(P), sum(ca.fabs(t) for t in P))
    F = ca.integrator("energy", "cvodes", {"x": X, "u": model.u, "p": model.p, "ode": rhs}, 0.0, 5.0,
                      {"reltol": 1e-8, "abstol": 1e-10, "max_num_steps": 10**7})
    x0 = one_way_state_at_4s
    xf = np.asarray(F(x0=np.r_[x0, 0.0, 0.0], u=Omega, p=model.parameter_vector(PARAMS))["xf"]).ravel()
    m = C["bha_mass"]
    dKE = 0.5 * m * (xf[5]**2 + xf[6]**2) - 0.5 * m * (x0[5]**2 + x0[6]**2)
    work, scale = xf[7], xf[8]                 # scale = int sum |F . v| ~ 1.3e5 J
    assert scale > 1e5 and math.hypot(xf[3], xf[4]) > 0          # contact happened (>= 3.7e4 J of wall work)
    if smoothed:
        # Forces = the model's: the residual is the integrator's; measured 2.6e-7.  Bound 2e-6.
        assert abs(dKE - work) < 2e-6 * scale, (dKE, work, scale)
    else:
        # Paper's sharp switch: the smoothed switch of width w = 1e-6 m acts within a few w of
        # the wall with up to k_s w ln2 = 693 N (grazing contacts); measured residual 1.43e-5
        # of the scale (1.8 J of 1.3e5 J), unchanged from rtol 1e-7 to 1e-9.  Bound 5e-5.
        assert abs(dKE - work) < 5e-5 * scale, (dKE, work, scale)


# ---------------------------------------------------------------------------------------------
# Smoothed contact switch: convergence in its width
# ---------------------------------------------------------------------------------------------
def test_contact_width_convergence(models):
    """Two-way, 220 kN @ 12.57, 1.5 s from 4.3 s (the first wall impact is at 4.45 s).

    Measured max differences (rtol 1e-9, atol 1e-12 so that the integrator is not the floor):
      w = 1e-5 vs 1e-6: bit speed 1.47e-2 rad/s, r 2.7e-4 m
      w = 1e-6 vs 1e-7: bit speed 1.45e-4 rad/s, r 2.8e-6 m
      (w = 1e-7 vs 1e-8: 2.8e-6 rad/s, 5.5e-8 m; 1.4e-6, 2.6e-8 at rtol 1e-10)
    i.e. second order in w (differences shrink 50-100x per decade).  Asserted: a shrink factor
    > 20 per decade (order > 1.3), and default-vs-1e-7 below 5e-4 rad/s (4e-5 of Omega) and
    1e-5 m (0.04 % of r_c; 2 % of the ~0.46 mm peak penetration).
    """
    model = models["two-way"]
    x0 = Simulator(model).run(PARAMS, 4.3).states[-1]
    sim = Simulator(model, rtol=1e-9, atol=1e-12)
    runs = {w: sim.run(PARAMS.replace(contact_width=w), 1.5, x0=x0) for w in (1e-5, 1e-6, 1e-7)}
    assert runs[1e-6]["radial_displacement"].max() > C["radial_clearance"] + 1e-4   # impacts happen

    def diff(a, b, name):
        return np.abs(runs[a][name] - runs[b][name]).max()

    d_bs = diff(1e-5, 1e-6, "bit_speed"), diff(1e-6, 1e-7, "bit_speed")
    d_r = diff(1e-5, 1e-6, "radial_displacement"), diff(1e-6, 1e-7, "radial_displacement")
    assert d_bs[1] < d_bs[0] / 20, d_bs
    assert d_r[1] < d_r[0] / 20, d_r
    assert d_bs[1] < 5e-4, d_bs
    assert d_r[1] < 1e-5, d_r


def test_subsystem_builders_compose_the_models():
    """build_model is a composition of the subsystem builders on a ModelBuilder: composing the pieces by hand
    for the estimator's reduced model (torsion, torque-driven top drive) gives the same model, exactly."""
    import casadi as ca
    import numpy as np

    from toolbox.model import (ModelBuilder, ModelConfig, add_bit_and_tool, add_string, add_top_drive, bit_torque_expr,
                               build_model, finish_top_drive)
    from toolbox.parameters import seed001
    cfg = ModelConfig(coupling="none", top_drive="torque")
    ref = build_model(cfg)
    b = ModelBuilder(ref.parameter_names)
    omega, command = add_top_drive(b, cfg)
    string = add_string(b, cfg, omega)
    bit, _ = add_bit_and_tool(b, cfg, string.bha_speed)
    T_bit = bit_torque_expr(b, cfg, bit, None, None)
    b.set_rhs(string.bha_speed, (string.element_torque[-1] - T_bit) / string.node_inertia[-1])
    finish_top_drive(b, cfg, omega, command, string.surface_torque)
    mine = b.symbolic_model("by-hand", cfg)
    assert mine.state_names == ref.state_names
    x, u, pv = np.array([3.0, 1.5, 2.0]), np.array([7000.0]), ref.parameter_vector(seed001())
    np.testing.assert_array_equal(np.asarray(mine.ode_function()(x, u, pv)), np.asarray(ref.ode_function()(x, u, pv)))
    assert isinstance(mine.rhs, ca.SX)
