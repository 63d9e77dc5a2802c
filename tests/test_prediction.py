"""The NMPC's prediction model (issue 8): a reduced configuration of the one model builder, and the
averaged oscillator law tabulated into a B-spline, checked against the averaged law itself."""

import casadi as ca
import numpy as np
import pytest

from controllers.prediction import (BitTorqueTable, PressureTable, TableGrid, bit_torque_table,
                                    build_prediction_model)
from toolbox.averaged import ScaledTool, averaged_bit_torque
from toolbox.bitrock import bit_rock_torque
from toolbox.closed_loop import Estimate
from toolbox.model import ModelConfig, build_model
from toolbox.oscillator import seed000
from toolbox.parameters import seed001
from toolbox.rig import PumpParameters, rated_flow, standpipe_pressure
from toolbox.simulation import Simulator

RATED = 0.0415       # m^3/s: the rated flow of the default pump (34.5 MPa at 2e10 Pa s^2/m^6)
TOOL = seed000()
BIG = ScaledTool(TOOL, 100.0)

# Off-grid check points: bit speeds [rad/s], flows [m^3/s], rock factors [-]
CHECK_SPEEDS = np.concatenate([np.linspace(-1.0, 30.0, 311), np.linspace(-0.05, 0.05, 41)])
CHECK_FLOWS = (0.0013, 0.0091, 0.0187, 0.0263, 0.0341, 0.0409)
CHECK_ROCK = (0.62, 1.0, 1.37, 1.85)


def _table_errors(law, tool, params=None):
    params = params or seed001()
    table = bit_torque_table(law, tool, params, RATED)
    load = params["wob"] * params["b0"]
    worst, lever_err, lever = 0.0, 0.0, 0.0
    for rho in CHECK_ROCK:
        v = dict(params.as_dict(), b0=params["b0"] * rho)
        zero_avg = averaged_bit_torque(law, CHECK_SPEEDS, v, 0.0, tool)
        zero_tab = table.torque(CHECK_SPEEDS, 0.0, v)
        for q in CHECK_FLOWS:
            exact = averaged_bit_torque(law, CHECK_SPEEDS, v, q, tool)
            tab = table.torque(CHECK_SPEEDS, q, v)
            # 1 % of the local torque, or of 0.1 W b0 near zero speed where the torque itself vanishes
            worst = max(worst, float(np.max(np.abs(tab - exact) / np.maximum(np.abs(exact), 0.1 * load * rho))))
            if rho < 1.5:                   # the lever near nominal load (docs/mpc.md: 10 % at rho = 1.85)
                lever = max(lever, float(np.max(np.abs(exact - zero_avg))))
                lever_err = max(lever_err, float(np.max(np.abs((tab - zero_tab) - (exact - zero_avg)))))
    return worst, lever, lever_err


@pytest.mark.parametrize("law, tool", [("tucker-wang", TOOL), ("tucker-wang", BIG), ("stribeck", TOOL)],
                         ids=["tw-paper", "tw-100x", "stribeck-paper"])
def test_table_is_within_one_percent_of_the_averaged_law(law, tool):
    worst, lever, lever_err = _table_errors(law, tool)
    assert worst <= 0.01, f"table error {worst:.2%} of the torque"
    # and it carries the flow's lever (what the NMPC optimises over), not only the plain law
    if lever > 50.0:
        assert lever_err <= 0.05 * lever, f"flow lever {lever:.0f} N m reproduced to {lever_err:.0f} N m"


def test_flow_lever_of_the_papers_tool_is_negligible():
    """The paper's tool moves the averaged bit torque by < 0.1 % over the pump's range; 100x its impulse by
    a few per cent (the NMPC then has almost nothing to buy with flow)."""
    params = seed001()
    w = np.linspace(0.5, 25.0, 50)
    plain = bit_rock_torque("tucker-wang", w, params.as_dict())
    small = averaged_bit_torque("tucker-wang", w, params, RATED, TOOL)
    big = averaged_bit_torque("tucker-wang", w, params, 0.030, BIG)
    assert np.max(np.abs(small / plain - 1)) < 1e-3
    assert 0.005 < np.max(np.abs(big / plain - 1)) < 0.02


def test_the_bspline_sits_inside_an_sx_model():
    """The interpolant is called on SX: the prediction model stays a plain SX model with exact Jacobians."""
    pm = build_prediction_model(seed001(), tool=TOOL, max_flow=RATED)
    assert isinstance(pm.model.rhs, ca.SX) and pm.model.name.endswith("osc-tabulated")
    assert pm.model.input_names == ("speed_reference", "flow")
    x = pm.equilibrium_guess(5.0, flow=0.02)
    u = np.array([5.0, 0.02])
    A, B, _, _ = pm.model.jacobian_functions()(x, u, pm.parameter_vector())
    assert np.all(np.isfinite(np.asarray(A))) and np.all(np.isfinite(np.asarray(B)))
    # the flow's column: d(bit accel)/dq from the table equals the averaged law's finite difference / I_m
    i = pm.model.state_index("bit_speed")
    params = seed001()
    dq = 1e-4
    fd = -(averaged_bit_torque("tucker-wang", 5.0, params, 0.02 + dq, TOOL)
           - averaged_bit_torque("tucker-wang", 5.0, params, 0.02 - dq, TOOL)) / (2 * dq) / params["string_inertia"]
    assert float(np.asarray(B)[i, 1]) == pytest.approx(fd, rel=0.05, abs=1e-4)


def test_prediction_model_is_the_builders_speed_loop_model():
    """No second copy of the dynamics: without a tool it *is* build_model(speed-loop) (its disturbance parameter,
    appended last, at 0); with the paper's tool at zero flow the tabulated law reduces to the plain law."""
    params = seed001()
    rng = np.random.default_rng(1)
    ref = build_model(ModelConfig(coupling="none", top_drive="speed-loop"))
    plain = build_prediction_model(params)
    tab = build_prediction_model(params, tool=TOOL, max_flow=RATED)
    f_ref, f_plain, f_tab = ref.ode_function(), plain.model.ode_function(), tab.model.ode_function()
    p = np.r_[ref.parameter_vector(params), 0.0]
    assert plain.model.parameter_names == ref.parameter_names + ("bit_torque_disturbance",)
    for _ in range(5):
        x = rng.uniform([0, -5, 0, -2e4], [20, 60, 25, 4e4])
        u = rng.uniform(0, 20, 1)
        expected = np.asarray(f_ref(x, u, p[:-1])).ravel()
        assert plain.model.state_names == ref.state_names
        assert np.allclose(np.asarray(f_plain(x, u, p)).ravel(), expected, rtol=1e-12, atol=1e-9)
        assert np.allclose(np.asarray(f_tab(x, np.r_[u, 0.0], p)).ravel(), expected, rtol=1e-9, atol=1e-6)


def test_model_hook_is_optional_and_checked():
    with pytest.raises(ValueError, match="bit_torque_law"):
        build_model(ModelConfig(coupling="none", oscillator="tabulated"))
    with pytest.raises(ValueError, match="tabulated"):
        build_model(ModelConfig(coupling="none"), bit_torque_law=lambda *a: 0.0)


def test_rk4_substeps_follow_the_stiff_bit_rock_law():
    """From a stuck bit (the law's slope 55 kN m s/rad -> |lambda| ~ 120 1/s), the RK4 shooting function with the
    computed substeps follows CVODES on the same model; with one substep per 0.1 s it blows up."""
    params = seed001()
    pm = build_prediction_model(params)
    n = pm.stable_substeps(0.1, rock_factor=1.0)
    assert 4 <= n <= 8
    x0 = pm.equilibrium_guess(0.0)
    x0[pm.model.state_index("twist")] = 5.0         # 1.6 kN m, below the break-out: the bit creeps, the law is steep
    sim = Simulator(pm.model, dt=0.1, rtol=1e-9, atol=1e-9)
    pv = pm.parameter_vector()
    errors = {}
    for sub in (1, n):
        F = pm.shooting_function(0.1, sub)
        x, z, err = x0.copy(), np.r_[x0, 0.0, 0.0], 0.0
        for _ in range(30):
            x = sim.make_step(x, np.array([0.0]), pv)
            z = np.asarray(F(z, [0.0, 0.0], pv)).ravel()
            err = max(err, float(np.max(np.abs(z[:pm.nx] - x) / np.maximum(np.abs(x), 1.0))))
        errors[sub] = err
    assert x[pm.model.state_index("bit_speed")] < 0.1       # still creeping: the stiff regime throughout
    assert errors[n] < 5e-3
    assert errors[1] > 1.0


def test_state_is_read_by_name():
    """The controller's state comes from the estimate by name: the EKF's four names, or the truth's many."""
    params = seed001()
    ekf = Estimate(0.0, ("bit_speed", "rock_factor", "twist", "top_drive_speed"),
                   np.array([3.0, 1.1, 17.0, 4.0]), np.eye(4), 3)
    pm1 = build_prediction_model(params)
    x = pm1.state_from_estimate(ekf, 6000.0)
    assert dict(zip(pm1.model.state_names, x)) == {"top_drive_speed": 4.0, "twist": 17.0, "bit_speed": 3.0,
                                                    "speed_loop_integral": 6000.0}
    pm3 = build_prediction_model(params, string_elements=3)
    x3 = dict(zip(pm3.model.state_names, pm3.state_from_estimate(ekf, 0.0)))
    assert sum(v for k, v in x3.items() if k.startswith("twist_")) == pytest.approx(17.0)
    assert x3["pipe_speed_1"] == pytest.approx(4.0 + (3.0 - 4.0) / 3)
    assert pm1.missing_estimates(ekf) == [] and pm3.missing_estimates(ekf) == []


def test_an_n_element_estimate_is_read_by_its_element_states():
    """An N-element EKF carries twist_i and pipe_speed_i, not a total twist: the N-element prediction model takes
    them by name (before, the NMPC raised at every step and the runner held its last command); the pendulum's
    twist is their sum; a missing element state is named."""
    params = seed001()
    names = ("top_drive_speed", "twist_1", "pipe_speed_1", "twist_2", "pipe_speed_2", "twist_3", "bit_speed",
             "rock_factor")
    values = np.array([4.0, 5.0, 3.9, 6.0, 3.5, 7.0, 3.0, 1.0])
    est = Estimate(0.0, names, values, np.eye(8), 7)
    pm3 = build_prediction_model(params, string_elements=3)
    assert pm3.missing_estimates(est) == []
    x3 = dict(zip(pm3.model.state_names, pm3.state_from_estimate(est, 0.0)))
    assert (x3["twist_1"], x3["twist_2"], x3["twist_3"], x3["pipe_speed_2"]) == (5.0, 6.0, 7.0, 3.5)
    pm1 = build_prediction_model(params)
    assert dict(zip(pm1.model.state_names, pm1.state_from_estimate(est, 0.0)))["twist"] == pytest.approx(18.0)
    partial = Estimate(0.0, names[:5] + names[6:], np.delete(values, 5), np.eye(7), 6)
    assert pm3.missing_estimates(partial) == ["twist (or twist_1, twist_2, twist_3)"]


def test_pressure_table_and_rated_flow():
    pump = PumpParameters()

    def dp(q):
        return float(TOOL.cycle(q).pressure_drop) if q > 0 else 0.0

    table = PressureTable(lambda q: standpipe_pressure(q, pump, dp), pump.max_flow)
    q = np.linspace(0.001, pump.max_flow, 37)
    exact = np.array([standpipe_pressure(v, pump, dp) for v in q])
    got = np.array([float(table.pressure_expr(v)) for v in q])
    assert np.allclose(got, exact, rtol=1e-3)
    assert rated_flow(pump, dp) == pytest.approx(RATED, rel=0.01)


def test_table_grid_is_validated_and_tables_are_reused():
    with pytest.raises(ValueError):
        TableGrid(speed_min=0.0)
    with pytest.raises(ValueError):
        TableGrid(n_flow=2)
    params = seed001()
    assert bit_torque_table("tucker-wang", TOOL, params, RATED) is bit_torque_table("tucker-wang", TOOL, params, RATED)
    with pytest.raises(ValueError):
        BitTorqueTable("tucker-wang", TOOL, params, 0.0)


@pytest.mark.parametrize("tool", [None, TOOL], ids=["plain", "tool-held-excess"])
def test_substep_shooting_and_its_sensitivities_are_the_shooting_map(tool):
    """The RTI's pieces (issue 18): the shooting map from one RK4 substep Function called `substeps` times, and its
    Jacobians by the chain rule over the substeps (compiled, mapped over intervals), against the unrolled SX map
    and CasADi's AD of it -- with the paper's tool, the excess torque held over the interval.  Tolerance 1e-12 of
    each output's largest entry: the same arithmetic in another order (measured <= 4e-16), and central finite
    differences of the map agree with the Jacobian to 1e-6 (their truncation and rounding)."""
    from controllers.prediction import compiled
    params = seed001()
    pm = build_prediction_model(params, tool=tool, max_flow=RATED if tool else None)
    F = pm.shooting_function(0.1, 8, hold_excess=True)
    z, v, p = ca.SX.sym("z", pm.nz), ca.SX.sym("v", 2), ca.SX.sym("p", pm.model.p.numel())
    ad = ca.Function("ad", [z, v, p], [F(z, v, p), ca.jacobian(F(z, v, p), z), ca.jacobian(F(z, v, p), v)])
    dF = compiled(pm.shooting_sensitivity(0.1, 8, hold_excess=True).map(3))
    Fs = compiled(pm.substep_shooting(0.1, 8, hold_excess=True).map(3))
    pv = pm.parameter_vector(1.2, disturbance=300.0)
    zs = [np.r_[pm.equilibrium_guess(w, flow=0.02), w, 0.02] for w in (0.3, 5.0, 14.0)]
    Z, V = np.column_stack(zs), np.array([[0.4, -0.2, 0.0], [1e-3, 0.0, -2e-3]])
    out = [np.asarray(a) for a in dF(Z, V, pv)]
    values = np.asarray(Fs(Z, V, pv))
    for k in range(3):
        ref = [np.asarray(a) for a in ad(Z[:, k], V[:, k], pv)]
        got = [out[0][:, k], out[1][:, k * pm.nz:(k + 1) * pm.nz], out[2][:, 2 * k:2 * k + 2]]
        for r, g in zip(ref, got):
            assert np.max(np.abs(g - r.reshape(g.shape))) <= 1e-12 * np.max(np.abs(r))
        assert np.max(np.abs(values[:, k] - ref[0].ravel())) <= 1e-12 * np.max(np.abs(ref[0]))
        h = 1e-6 * np.maximum(np.abs(Z[:, k]), 1e-3)
        for j in range(pm.nz):
            e = np.zeros(pm.nz)
            e[j] = h[j]
            fd = (np.asarray(F(Z[:, k] + e, V[:, k], pv)) - np.asarray(F(Z[:, k] - e, V[:, k], pv))).ravel() / (2 * h[j])
            assert np.allclose(fd, got[1][:, j], rtol=1e-6, atol=1e-6 * np.max(np.abs(got[1])))
