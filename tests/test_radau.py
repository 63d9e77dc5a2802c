"""Radau IIA integrator (toolbox/radau.py): analytic solutions, its order, L-stability, an independent
solve of its stage equations, agreement with a tight CVODES reference, and its place in the Simulator."""

from __future__ import annotations

import math
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import fsolve

from toolbox import radau
from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.radau import RADAU_TABLEAU, RadauFailure, RadauIntegrator, radau_step_function
from toolbox.simulation import IntegrationError, Simulator

needs_compiler = pytest.mark.skipif(not radau.compiler_available(), reason="no C compiler")


def _ode(rhs_of, nx: int, n_params: int = 0):
    """A minimal symbolic model (the attributes the integrator reads) for an analytic test problem."""
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", 1), ca.SX.sym("p", max(n_params, 1))
    return SimpleNamespace(x=x, u=u, p=p, rhs=rhs_of(x, u, p), nx=nx, nu=1)


def _oscillator(omega: float, zeta: float):
    return _ode(lambda x, u, p: ca.vertcat(x[1], -omega**2 * x[0] - 2 * zeta * omega * x[1]), 2)


def _oscillator_exact(t, omega, zeta):
    """x(0) = 1, x'(0) = 0 for x'' + 2 zeta omega x' + omega^2 x = 0 (underdamped)."""
    wd = omega * math.sqrt(1 - zeta**2)
    return np.exp(-zeta * omega * t) * (np.cos(wd * t) + zeta * omega / wd * np.sin(wd * t))


@needs_compiler
def test_free_vibration_matches_the_analytic_solution_and_the_error_follows_the_tolerance():
    # Damped free vibration at 10 rad/s over 5 s (8 periods).  Tolerance proportionality: the global
    # error is a small multiple of rtol (here < 30 rtol) and shrinks when rtol does.
    omega, zeta, dt = 10.0, 0.05, 1e-2
    t = dt * np.arange(1, 501)
    errors = []
    for rtol in (1e-5, 1e-7, 1e-9):
        integ = RadauIntegrator(_oscillator(omega, zeta), dt, rtol=rtol, atol=rtol * 1e-3)
        X, stats = integ.integrate([1.0, 0.0], np.zeros((500, 1)), [0.0])
        errors.append(np.max(np.abs(X[:, 0] - _oscillator_exact(t, omega, zeta))))
        assert errors[-1] < 30 * rtol, (rtol, errors[-1])
        assert stats["nsteps"] >= 500
    assert errors[0] > 10 * errors[1] > 100 * errors[2]


def test_one_step_is_the_radau_iia_stability_function():
    # On y' = lambda y one step is y1 = R(h lambda) y0 with R the (2, 3) Pade approximant of exp
    # (Hairer & Wanner IV.5): exact to round-off (1e-12), from h lambda = -0.1 to -1e4.
    model = _ode(lambda x, u, p: p[0] * x, 1, 1)
    step = radau_step_function(model, rtol=1e-12, atol=1e-14, newton_iterations=3)
    for z in (-0.1, -1.0, -10.0, -1e4):
        R = (1 + 2 * z / 5 + z**2 / 20) / (1 - 3 * z / 5 + 3 * z**2 / 20 - z**3 / 60)
        x1 = float(step(1.0, np.zeros(3), 0.0, z, 1.0, 1.0)[0])
        assert abs(x1 - R) < 1e-12 * max(1.0, abs(R)), z


def test_one_step_has_order_five():
    # Damped oscillator, one step from (1, 0): local error O(h^6), so halving h divides it by 64
    # (accepted 50-80: the next term of the expansion still shows at h omega = 0.4-0.1).
    omega, zeta = 10.0, 0.05
    step = radau_step_function(_oscillator(omega, zeta), rtol=1e-12, atol=1e-14, newton_iterations=3)
    errs = []
    for h in (0.04, 0.02, 0.01):
        x1 = float(step([1.0, 0.0], np.zeros(6), 0.0, 0.0, h, 1.0)[0][0])
        errs.append(abs(x1 - _oscillator_exact(h, omega, zeta)))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(50 < r < 80 for r in ratios), ratios


def test_steps_are_l_stable():
    # y' = lambda y with h lambda = -1e8: an L-stable method damps to ~0 in one step (R(inf) = 0);
    # a lightly damped oscillator at h omega = 5 (the contact's radial mode, zeta 2.6e-4) does not grow.
    stiff = radau_step_function(_ode(lambda x, u, p: -1e6 * x, 1), 1e-6, 1e-10)
    assert abs(float(stiff(1.0, np.zeros(3), 0.0, 0.0, 100.0, 1.0)[0])) < 1e-6
    omega, zeta = 1049.0, 2.6e-4
    step = radau_step_function(_oscillator(omega, zeta), 1e-6, 1e-10)
    x = np.array([1.0, 0.0])
    energy0 = 0.5 * (omega**2 * x[0] ** 2 + x[1] ** 2)
    for _ in range(200):
        x = np.asarray(step(x, np.zeros(6), 0.0, 0.0, 5.0 / omega, 1.0)[0]).ravel()
    assert 0.5 * (omega**2 * x[0] ** 2 + x[1] ** 2) <= energy0


def test_stage_solution_matches_an_independent_solve_of_the_collocation_equations():
    # The decoupled simplified Newton (real + complex elimination without pivoting) against scipy's
    # fsolve on the plain stage equations Z = h (A (x) I) F(x + Z), on the coupled plant in rolling
    # contact, where the wall friction makes the Jacobian stiff (~1e5 1/s).
    model = build_model(ModelConfig(coupling="two-way"))
    params = seed001().replace(wob=220e3, surface_speed=12.57)
    pvec = model.parameter_vector(params)
    u = np.asarray(model.default_input(params.as_dict()), float).ravel()
    x0 = Simulator(model, solver="cvodes").run(params, 30.0).states[-1]   # rolling by 30 s
    f = model.ode_function()
    A, n, h = RADAU_TABLEAU["A"], model.nx, 1e-4

    def residual(z):
        Z = z.reshape(3, n)
        F = np.array([np.asarray(f(x0 + Z[i], u, pvec)).ravel() for i in range(3)])
        return (Z - h * A @ F).ravel() / (1e-10 + 1e-7 * np.tile(np.abs(x0), 3))

    z_ref = fsolve(residual, np.zeros(3 * n), xtol=1e-14)
    step = radau_step_function(model, 1e-7, 1e-10, newton_iterations=10)
    x1, z, err, newton, iterations, _, _ = step(x0, np.zeros(3 * n), u, pvec, h, 1.0)
    scale = 1e-10 + 1e-7 * np.abs(x0)
    assert np.max(np.abs(np.asarray(x1).ravel() - (x0 + z_ref.reshape(3, n)[2])) / scale) < 1e-3
    assert float(newton) < 1e-3 and np.isfinite(float(err))


def test_newton_stops_when_converged_and_keeps_going_while_it_has_not():
    # Linear problem: simplified Newton with the exact Jacobian solves the stage equations in one
    # iteration.  From a zero guess the first increment is large and faccon = 1 cannot certify
    # it: a second iteration, at round-off, stops the step.  From the solution as the guess the
    # first increment is at round-off already: one iteration.  Same answer to round-off.
    model = _oscillator(10.0, 0.05)
    step = radau_step_function(model, 1e-6, 1e-9, newton_iterations=7)
    x0, h = [1.0, 0.0], 0.02
    x_a, z_a, _, newton_a, iterations_a, _, _ = step(x0, np.zeros(6), 0.0, 0.0, h, 1.0)
    x_b, _, _, _, iterations_b, _, _ = step(x0, z_a, 0.0, 0.0, h, 1.0)
    assert int(iterations_a) == 2 and int(iterations_b) == 1
    assert float(newton_a) <= radau.newton_tolerance(1e-6)
    np.testing.assert_allclose(np.asarray(x_a).ravel(), np.asarray(x_b).ravel(), rtol=1e-13, atol=1e-15)
    # Nonlinear and stiff (the rolling-contact plant): more iterations are needed from a zero
    # guess, and a cap of 1 leaves the step unconverged, which the integrator rejects.
    plant = build_model(ModelConfig(coupling="two-way"))
    params = seed001()
    pvec, u = plant.parameter_vector(params), np.asarray(plant.default_input(params.as_dict()), float).ravel()
    x = plant.rest_state() + 1e-3
    full = radau_step_function(plant, 1e-7, 1e-10, newton_iterations=7)
    one = radau_step_function(plant, 1e-7, 1e-10, newton_iterations=1)
    res_full = full(x, np.zeros(3 * plant.nx), u, pvec, 1e-4, 1.0)
    res_one = one(x, np.zeros(3 * plant.nx), u, pvec, 1e-4, 1.0)
    assert 2 <= int(res_full[4]) <= 7 and float(res_full[3]) <= radau.newton_tolerance(1e-7)
    assert int(res_one[4]) == 1 and float(res_one[3]) > radau.newton_tolerance(1e-7)
    assert float(res_one[6]) <= 0.5        # the step reduction proposed for the retry


@needs_compiler
def test_integrator_reports_newton_iterations_between_one_and_the_cap_per_attempt():
    model = _oscillator(10.0, 0.05)
    _, stats = RadauIntegrator(model, 1e-2, rtol=1e-7, atol=1e-10).integrate([1.0, 0.0], np.zeros((100, 1)), [0.0])
    attempts = stats["nsteps"] + stats["netfails"]
    assert attempts <= stats["nniters"] <= 7 * attempts


def test_input_only_terms_are_hoisted_without_changing_the_answer():
    # The right-hand side's and the Jacobian's parts that depend on (u, p) alone are computed once
    # per interval (extract_parametric).  On the pulse-resolved plant, where they are the impact
    # law's flow terms, the split expressions must equal the model's at random states, flows and
    # parameters, to round-off (1e-12 relative to the largest entry).
    from toolbox.oscillator import seed000
    tool = seed000()
    model = build_model(ModelConfig(coupling="one-way", bit_dof=True, oscillator="pulses"), oscillator_tool=tool)
    rhs, jac, q, q_of_up = radau._parametric_split(model)
    assert q.shape[0] > 0
    split = ca.Function("split", [model.x, model.u, model.p], ca.substitute([rhs, jac], [q], [q_of_up]))
    whole = ca.Function("whole", [model.x, model.u, model.p], [model.rhs, ca.jacobian(model.rhs, model.x)])
    rng = np.random.default_rng(3)
    pvec = model.parameter_vector(seed001())
    for _ in range(5):
        x = model.rest_state() + rng.normal(0.0, 0.01, model.nx)
        x[model.state_index("oscillator_phase")] = rng.uniform(0.0, 3.0)
        u = np.asarray(model.default_input(seed001().as_dict()), float).ravel()
        u[model.input_index("flow")] = rng.uniform(0.01, 0.04)
        for a, b in zip(split(x, u, pvec), whole(x, u, pvec)):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(a - b)) <= 1e-12 * max(np.max(np.abs(b)), 1.0)


@needs_compiler
@pytest.mark.parametrize("case", [(3, "two-way", 220e3, 12.57), (5, "two-way", 160e3, 10.47)])
def test_coupled_plant_agrees_with_tight_cvodes(case):
    # Issue 10's accuracy goal: bit speed within 1e-3 rad/s of CVODES at rtol 1e-10 over 10 s, at the
    # Simulator's defaults (case 3: impacts, stick-slip dying out, rolling; case 5: free whirl).
    _, coupling, wob, speed = case
    model = build_model(ModelConfig(coupling=coupling))
    params = seed001().replace(wob=wob, surface_speed=speed)
    reference = Simulator(model, solver="cvodes", rtol=1e-10, atol=1e-13).run(params, 10.0)
    sim = Simulator(model)
    assert sim.solver == "radau"
    result = sim.run(params, 10.0)
    assert np.max(np.abs(result["bit_speed"] - reference["bit_speed"])) < 1e-3
    assert result.stats["solver"] == "radau" and result.stats["nsteps"] > 0


@needs_compiler
def test_make_step_continues_a_run():
    model = build_model(ModelConfig(coupling="two-way"))
    params = seed001().replace(wob=220e3, surface_speed=12.57)
    sim = Simulator(model)
    run = sim.run(params, 0.5)
    pvec = model.parameter_vector(params)
    u = np.asarray(model.default_input(params.as_dict()), float).ravel()
    x = run.states[0]
    for k in range(500):
        x = sim.make_step(x, u, pvec, t=k * sim.dt)
    # Same method and tolerance; only the step-size history differs (hint carried between calls).
    assert np.allclose(x, run.states[-1], rtol=1e-5, atol=1e-6)


def test_solver_choice():
    torsion = build_model(ModelConfig(coupling="none"))
    assert Simulator(torsion).solver == "cvodes"
    coupled = build_model(ModelConfig(coupling="one-way"))
    expected = "radau" if radau.compiler_available() else "cvodes"
    assert Simulator(coupled).solver == expected
    assert Simulator(coupled, solver="cvodes").solver == "cvodes"
    assert Simulator(coupled, jit=False).solver == "cvodes"     # no compiling asked: no Radau
    pulses = build_model(ModelConfig(coupling="one-way", bit_dof=True, oscillator="pulses"))
    with pytest.raises(ValueError, match="PulseSimulator"):
        Simulator(pulses, solver="radau", allow_stepping_over_pulses=True)
    assert Simulator(pulses, allow_stepping_over_pulses=True).solver == "cvodes"
    from toolbox.pulse_simulation import PulseSimulator
    assert PulseSimulator(pulses).solver == expected
    assert PulseSimulator(pulses, jit=False).solver == "cvodes"


@needs_compiler
def test_a_collapsed_step_is_a_failure_with_time_and_state():
    # A finite-time blow-up, y' = y^2 from y = 1 (pole at t = 1): the step size collapses near the
    # pole and the integrator says where, instead of returning a wrong number.
    model = _ode(lambda x, u, p: x**2, 1)
    integ = RadauIntegrator(model, 0.05, rtol=1e-8, atol=1e-10, min_step=1e-9)
    with pytest.raises(RadauFailure) as info:
        integ.integrate([1.0], np.zeros((40, 1)), [0.0])
    assert 0.9 < info.value.time <= 1.0
    assert info.value.state[0] > 1e3
    # Through the Simulator the failure is an IntegrationError naming the time (the plant's API).
    sim = Simulator(build_model(ModelConfig(coupling="two-way")))
    sim._radau = integ
    sim.model = SimpleNamespace(state_names=("y",))
    with pytest.raises(IntegrationError, match="below min_step") as info:
        sim._radau_integrate(np.array([1.0]), np.zeros((40, 1)), np.zeros(1), 0.0)
    assert 0.9 < info.value.time <= 1.0


@needs_compiler
def test_compiled_functions_are_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setattr(radau, "CACHE_DIR", tmp_path)
    monkeypatch.setattr(radau, "_LOADED", {})
    model = _oscillator(10.0, 0.05)
    RadauIntegrator(model, 1e-2, rtol=1e-6)
    first = sorted(p.name for p in tmp_path.glob("*.so"))
    assert len(first) == 1
    monkeypatch.setattr(radau, "_LOADED", {})       # a new process: loads, does not compile
    mtime = (tmp_path / first[0]).stat().st_mtime_ns
    RadauIntegrator(model, 1e-2, rtol=1e-6)
    assert (tmp_path / first[0]).stat().st_mtime_ns == mtime
    RadauIntegrator(model, 1e-2, rtol=1e-8)         # another tolerance is other code
    assert len(list(tmp_path.glob("*.so"))) == 2
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_settings_are_refused():
    model = _oscillator(10.0, 0.05)
    for kwargs, match in (({"dt": 0.0}, "dt"), ({"dt": 1e-2, "rtol": -1.0}, "rtol"),
                          ({"dt": 1e-2, "newton_iterations": 0}, "newton_iterations"),
                          ({"dt": 1e-2, "attempts_per_interval": 0}, "attempts_per_interval")):
        with pytest.raises(ValueError, match=match):
            RadauIntegrator(model, jit=False, **kwargs)


@needs_compiler
def test_compiled_output_map_matches_the_plain_output_function():
    # Radau runs evaluate the outputs through a compiled map over blocks of OUTPUT_BLOCK samples;
    # the tail goes through the plain function.  Same numbers to round-off (FMA contraction: 1e-12).
    model = build_model(ModelConfig(coupling="two-way"))
    params = seed001().replace(wob=220e3, surface_speed=12.57)
    result = Simulator(model).run(params, 2.5)              # 2501 samples: one block and a tail
    plain = np.asarray(model.output_function()(result.states.T, result.inputs.T,
                                               model.parameter_vector(params)[:, None])).T
    scale = np.maximum(np.abs(plain).max(axis=0), 1e-300)
    assert np.max(np.abs(result.outputs - plain) / scale) < 1e-12


@needs_compiler
def test_an_unwritable_cache_falls_back_to_the_temporary_directory(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    monkeypatch.setattr(radau, "CACHE_DIR", blocked / "compiled")      # mkdir fails: a file is in the way
    monkeypatch.setattr(radau, "_LOADED", {})
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(radau.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    RadauIntegrator(_oscillator(10.0, 0.05), 1e-2, rtol=1e-6)
    assert list((tmp_path / "tmp").glob("stickslip-compiled-*/*.so"))


def test_auto_falls_back_to_cvodes_when_compiling_fails(monkeypatch):
    # A broken compiler must not cost the user the run: `auto` warns and uses CVODES; asking for
    # radau by name gets the error itself.
    monkeypatch.setattr(radau, "_LOADED", {})
    monkeypatch.setattr(radau, "_compiler", lambda: "false")           # /bin/false: exits 1
    monkeypatch.setattr(radau, "CACHE_DIR", radau.CACHE_DIR / "never-built")
    model = build_model(ModelConfig(coupling="two-way"))
    with pytest.warns(RuntimeWarning, match="using CVODES"):
        sim = Simulator(model)
    assert sim.solver == "cvodes" and not sim.jit
    result = sim.run(seed001().replace(wob=160e3, surface_speed=10.47), 0.5)
    assert result.stats["solver"] == "cvodes" and np.all(np.isfinite(result.states))
    with pytest.raises(RuntimeError, match="failed"):
        Simulator(model, solver="radau")
