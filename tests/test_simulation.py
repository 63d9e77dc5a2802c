"""The Simulator against independent integrators and closed forms; results I/O; errors.

References: scipy's ``solve_ivp`` (DOP853 for the non-stiff torsion, Radau with the
exact CasADi Jacobian for the stiff lateral model) driving the same right-hand side
``model.ode_function()``, and the exact zero-order-hold discretisation of the linear
torsional pendulum (``wob = 0``).
"""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.simulation import IntegrationError, SimulationResult, Simulator

PARAMS = seed001()       # 220 kN @ 12.57 rad/s: the paper's stick-slip case
OMEGA = 12.57


@pytest.fixture(scope="module")
def torsion():
    return build_model(ModelConfig(coupling="none"))


@pytest.fixture(scope="module")
def one_way():
    return build_model(ModelConfig(coupling="one-way"))


def _rhs(model, params, u):
    f = model.ode_function()
    pv = model.parameter_vector(params)
    return lambda t, x: np.asarray(f(x, u, pv)).ravel()


# ---------------------------------------------------------------------------------------------
# Accuracy against scipy
# ---------------------------------------------------------------------------------------------
def test_torsional_accuracy_vs_dop853(torsion):
    res = Simulator(torsion).run(PARAMS, 100.0)          # defaults: cvodes, rtol 1e-7, atol 1e-10
    ref = solve_ivp(_rhs(torsion, PARAMS, OMEGA), (0.0, res.time[-1]), torsion.rest_state(), method="DOP853",
                    t_eval=res.time, rtol=1e-10, atol=1e-12)
    assert ref.success
    bs = res["bit_speed"]
    assert bs.max() > 2 * OMEGA                 # stick-slip limit cycle (max ~2.26 Omega)
    err = np.abs(ref.y[1] - bs).max()
    # The reference's own error (DOP853 at rtol 1e-10 vs 1e-12): 2.4e-8 rad/s.  Measured error of
    # the Simulator: 1.4e-4 rad/s with its default 10 s chunks (2.4e-4 with 1 s chunks), i.e.
    # 5e-6 of the 28 rad/s peak, a small phase drift of the slip peaks accumulated over 12
    # cycles.  Bound 7.5e-4 rad/s: ~3x the worst measured.
    assert err < 7.5e-4, err
    assert np.abs(ref.y[0] - res["twist"]).max() < 7.5e-4       # measured 1.2e-4 rad


@pytest.mark.slow
def test_one_way_accuracy_vs_radau(one_way):
    """One-way, 220 kN @ 12.57, 4.8 s from rest: 4.4 s of free whirl, then the first wall impacts.

    Radau at rtol 1e-10 costs ~1e5 right-hand-side calls per second of contact from Python
    (8 s from rest took 250 s), so the window stops 0.35 s after the first impact (4.446 s):
    ~7 s here.  Measured errors of the Simulator (defaults): bit speed 2.5e-7 rad/s; radial
    displacement 3e-8 m before the first impact, 1.5e-6 m over the window (the impacts amplify
    differences: the wall is a 1 kHz oscillator with k_s = 1e9 N/m).  Bounds ~3-4x those.
    """
    T = 4.8
    res = Simulator(one_way).run(PARAMS, T)
    pv = one_way.parameter_vector(PARAMS)
    jac = ca.Function("jac_x", [one_way.x, one_way.u, one_way.p], [ca.jacobian(one_way.rhs, one_way.x)])
    ref = solve_ivp(_rhs(one_way, PARAMS, OMEGA), (0.0, res.time[-1]), one_way.rest_state(), method="Radau",
                    t_eval=res.time, rtol=1e-10, atol=1e-12, jac=lambda t, x: np.asarray(jac(x, OMEGA, pv)))
    assert ref.success
    r_ref = np.hypot(ref.y[3], ref.y[4])
    assert r_ref.max() > PARAMS["radial_clearance"] + 1e-4          # the window does include impacts
    assert np.abs(ref.y[1] - res["bit_speed"]).max() < 1e-6
    before = res.time < 4.44
    assert np.abs(r_ref - res["radial_displacement"])[before].max() < 1e-7
    assert np.abs(r_ref - res["radial_displacement"]).max() < 5e-6


# ---------------------------------------------------------------------------------------------
# Time-varying input: zero-order hold on the right intervals
# ---------------------------------------------------------------------------------------------
def _zoh_reference(x0, U, dt):
    """Exact ZOH discretisation of I phi'' = k tw + c (Omega - phi'), tw' = Omega - phi' (T_bit = 0)."""
    I, k, c = (PARAMS[n] for n in ("string_inertia", "torsional_stiffness", "torsional_damping"))
    A = np.array([[0.0, -1.0], [k / I, -c / I]])
    B = np.array([1.0, c / I])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = A * dt, B * dt
    E = expm(M)
    X = [np.asarray(x0, float)]
    for u in U:
        X.append(E[:2, :2] @ X[-1] + E[:2, 2] * u)
    return np.array(X)


@pytest.mark.parametrize("rtol,bound", [(1e-9, 3e-7), (1e-7, 1.5e-4)])
def test_piecewise_input_exact_zoh(torsion, rtol, bound):
    # 47 steps of 0.05 s with 1 s chunks: two full chunks and a 0.35 s tail.  Random levels
    # 5-15 rad/s, one per step.  Measured max state error: 9.3e-8 (rtol 1e-9, atol 1e-12) and
    # 4.2e-5 (rtol 1e-7: the integrator restarts at every input jump); bounds ~3x.  Shifting
    # the input by one step either way gives 0.30: the intervals are unambiguous.
    dt, n = 0.05, 47
    U = np.random.default_rng(0).uniform(5, 15, n)
    x0 = np.array([0.2, 3.0])
    sim = Simulator(torsion, dt=dt, chunk=1.0, rtol=rtol, atol=1e-12 if rtol < 1e-8 else 1e-10)
    res = sim.run(PARAMS.replace(wob=0.0), n * dt, x0=x0, input_signal=U[:, None])
    assert res.states.shape == (n + 1, 2)
    assert np.abs(res.states - _zoh_reference(x0, U, dt)).max() < bound
    for shifted in (np.r_[U[0], U[:-1]], np.r_[U[1:], U[-1]]):
        assert np.abs(res.states - _zoh_reference(x0, shifted, dt)).max() > 0.1
    # Recorded inputs: row k is the input of the interval ending at t_k; row 0 repeats row 1.
    np.testing.assert_array_equal(res["top_drive_speed"], np.r_[U[0], U])


def test_callable_and_array_inputs_agree(torsion):
    # A callable is evaluated at the start of each step: identical numbers to the array.
    dt, n = 0.05, 40

    def u_of_t(t):
        return 8.0 + 2.0 * math.floor(t / 0.3)

    U = np.array([u_of_t(k * dt) for k in range(n)])
    sim = Simulator(torsion, dt=dt, chunk=1.0)
    a = sim.run(PARAMS.replace(wob=0.0), n * dt, input_signal=u_of_t)
    b = sim.run(PARAMS.replace(wob=0.0), n * dt, input_signal=U)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.inputs, b.inputs)


def test_piecewise_input_nonlinear_vs_dop853(torsion):
    # 220 kN, top-drive speed 12.57 -> 10.47 -> 15 -> 8 rad/s every 5 s; solve_ivp segment by
    # segment.  Measured max bit-speed error 4.5e-5 rad/s (peak 31 rad/s); bound 1.5e-4.
    levels = [12.57, 10.47, 15.0, 8.0]
    dt, T = 1e-3, 20.0
    t = dt * np.arange(int(round(T / dt)))
    U = np.array([levels[int(tk // 5.0)] for tk in t])
    res = Simulator(torsion).run(PARAMS, T, input_signal=U)
    parts, x = [], torsion.rest_state()
    for j, level in enumerate(levels):
        te = res.time[j * 5000:(j + 1) * 5000 + 1]
        seg = solve_ivp(_rhs(torsion, PARAMS, level), (te[0], te[-1]), x, method="DOP853", t_eval=te,
                        rtol=1e-10, atol=1e-12)
        parts.append(seg.y if j == len(levels) - 1 else seg.y[:, :-1])
        x = seg.y[:, -1]
    ref = np.hstack(parts)
    assert ref.shape[1] == res.time.size
    assert np.abs(ref[1] - res["bit_speed"]).max() < 1.5e-4


# ---------------------------------------------------------------------------------------------
# SimulationResult: persistence, window, lookup
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_result(one_way):
    return Simulator(one_way, dt=1e-2).run(PARAMS, 2.0, metadata={"case": "unit-test"})


def test_save_load_round_trip(short_result, tmp_path):
    res = short_result
    path = res.save(tmp_path / "sub" / "run")            # suffix added, parent created
    assert path == tmp_path / "sub" / "run.npz"
    assert path.exists() and path.with_suffix(".json").exists()
    meta = json.loads(path.with_suffix(".json").read_text())      # plain JSON metadata
    assert meta["format"] == "stickslip.SimulationResult/1"
    with np.load(path, allow_pickle=False) as data:                 # no object arrays (no pickle)
        assert set(data.files) == {"time", "states", "outputs", "inputs"}
    back = SimulationResult.load(tmp_path / "sub" / "run.json")    # either suffix works
    for name in ("time", "states", "outputs", "inputs"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    for name in ("state_names", "state_units", "output_names", "output_units", "input_names", "input_units"):
        assert getattr(back, name) == getattr(res, name)
    assert back.parameters == res.parameters
    assert back.model == res.model and back.model["case"] == "unit-test"
    assert back.stats["solver"] == res.stats["solver"] and back.stats["rtol"] == res.stats["rtol"]
    np.testing.assert_array_equal(back["radial_displacement"], res["radial_displacement"])


def test_load_rejects_foreign_json(tmp_path, short_result):
    path = short_result.save(tmp_path / "run.npz")
    path.with_suffix(".json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a stickslip simulation result"):
        SimulationResult.load(path)


def test_window(short_result):
    res = short_result
    w = res.window(0.5, 1.2)
    assert w.time[0] == pytest.approx(0.5) and w.time[-1] == pytest.approx(1.2)
    assert w.time.size == 71 and w.states.shape == (71, res.states.shape[1])
    k0 = int(round(0.5 / res.dt))
    np.testing.assert_array_equal(w.states, res.states[k0:k0 + 71])
    np.testing.assert_array_equal(w["bit_speed"], res["bit_speed"][k0:k0 + 71])
    assert w.dt == pytest.approx(res.dt)
    assert res.window(1.5).time[-1] == res.time[-1]                # open end
    with pytest.raises(ValueError, match="fewer than 2 samples"):
        res.window(5.0, 6.0)


def test_getitem(short_result):
    res = short_result
    np.testing.assert_array_equal(res["twist"], res.outputs[:, res.output_names.index("twist")])
    np.testing.assert_array_equal(res["vx"], res.states[:, res.state_names.index("vx")])  # a state only
    assert res["top_drive_speed"].shape == res.time.shape
    assert res.has("bit_speed") and not res.has("nope")
    with pytest.raises(KeyError) as err:
        res["nope"]
    assert "nope" in str(err.value) and "bit_speed" in str(err.value)   # lists the known signals


# ---------------------------------------------------------------------------------------------
# Failures and validation
# ---------------------------------------------------------------------------------------------
def test_integration_error_localised(one_way):
    # max_steps limits the steps per output interval (CVODES mxstep per call; see the report).
    # 40 steps per ms suffice for the free whirl but not for the first impact (4.446 s): the
    # failure is reported for the 1 s chunk starting at 4 s, with the state there.
    sim = Simulator(one_way, solver="cvodes", chunk=1.0, max_steps=40, rtol=1e-7, atol=1e-10)
    with pytest.raises(IntegrationError) as err:
        sim.run(PARAMS, 6.0)
    e = err.value
    assert e.time == pytest.approx(4.0)
    msg = str(e)
    assert "t = 4 s" in msg
    for name in one_way.state_names:
        assert f"{name}=" in msg
    good = Simulator(one_way, solver="cvodes", chunk=1.0, rtol=1e-7, atol=1e-10).run(PARAMS, 4.0)
    np.testing.assert_allclose(e.state, good.states[-1], rtol=1e-12, atol=1e-15)


def test_integration_error_in_tail_chunk(one_way):
    # The same limit applies to the last, partial chunk (4.0-4.8 s of a 4.8 s run; the limit is
    # hit at ~4.55 s with 30-50 steps, measured).
    with pytest.raises(IntegrationError) as err:
        Simulator(one_way, solver="cvodes", chunk=1.0, max_steps=40, rtol=1e-7, atol=1e-10).run(PARAMS, 4.8)
    assert err.value.time == pytest.approx(4.0)


def test_integration_error_absurd_parameters(one_way):
    # A raw parameter vector bypasses validation: NaN mass makes the right-hand side fail at t = 0.
    pv = one_way.parameter_vector(PARAMS)
    pv[one_way.parameter_names.index("bha_mass")] = np.nan
    with pytest.raises(IntegrationError) as err:
        Simulator(one_way).run(pv, 1.0)
    assert err.value.time == 0.0
    assert "t = 0 s" in str(err.value) and "bit_speed=0" in str(err.value)


def test_make_step_failure_names_the_time_and_state(torsion):
    # make_step runs through a buffered call of the one-step integrator; a CVODES failure inside it
    # must still end as an IntegrationError with the solver's message, the time and the state.
    pv = torsion.parameter_vector(PARAMS)
    pv[:] = np.nan
    sim = Simulator(torsion, dt=0.01)
    with pytest.raises(IntegrationError, match="CV_FIRST_RHSFUNC_ERR") as err:
        sim.make_step(torsion.rest_state(), np.array([OMEGA]), pv, t=3.0)
    assert err.value.time == 3.0
    with pytest.raises(ValueError, match="broadcast"):          # a wrong state length: no integration
        sim.make_step(np.zeros(torsion.nx + 1), np.array([OMEGA]), torsion.parameter_vector(PARAMS))


def test_make_step_matches_run(torsion):
    sim = Simulator(torsion, dt=0.01)
    pv = torsion.parameter_vector(PARAMS)
    x = torsion.rest_state()
    for _ in range(5):
        x = sim.make_step(x, np.array([OMEGA]), pv)
    res = sim.run(PARAMS, 0.05)
    # Five separate integrator calls vs one call on a grid: both within the integrator's error
    # (rtol 1e-7), measured difference 2.7e-7 relative on the bit speed; bound 1e-6.
    np.testing.assert_allclose(x, res.states[-1], rtol=1e-6, atol=1e-10)


@pytest.mark.skipif(not __import__("shutil").which("gcc"), reason="needs a C compiler")
def test_cvodes_jit_same_answer_and_clean_working_directory(one_way, tmp_path, monkeypatch):
    # JIT only compiles the same expressions: the answer must agree to round-off and the
    # integrator's path, bound 1e-9 relative (CVODES at rtol 1e-7 takes the same steps up to
    # round-off).  CasADi's integrator JIT once left a jit_tmp*.c in the working directory on
    # every run; the working directory must stay empty.
    monkeypatch.chdir(tmp_path)
    plain = Simulator(one_way, dt=1e-3, solver="cvodes").run(PARAMS, 0.2)
    compiled = Simulator(one_way, dt=1e-3, solver="cvodes", jit=True).run(PARAMS, 0.2)
    np.testing.assert_allclose(compiled.states, plain.states, rtol=1e-9, atol=1e-12)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("duration", [0.0, -1.0, math.nan, math.inf])
def test_bad_duration(torsion, duration):
    with pytest.raises(ValueError, match="duration"):
        Simulator(torsion).run(PARAMS, duration)


def test_duration_shorter_than_step(torsion):
    with pytest.raises(ValueError, match="shorter than one output step"):
        Simulator(torsion, dt=0.1).run(PARAMS, 0.01)


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan, math.inf])
def test_bad_dt(torsion, dt):
    with pytest.raises(ValueError, match="dt"):
        Simulator(torsion, dt=dt)


def test_bad_solver_and_tolerances(torsion):
    with pytest.raises(ValueError, match="solver"):
        Simulator(torsion, solver="euler")
    with pytest.raises(ValueError, match="rtol"):
        Simulator(torsion, rtol=0.0)
    with pytest.raises(ValueError, match="atol"):
        Simulator(torsion, atol=-1.0)


def test_bad_x0(torsion, one_way):
    with pytest.raises(ValueError, match="shape"):
        Simulator(torsion).run(PARAMS, 1.0, x0=np.zeros(3))
    with pytest.raises(ValueError, match="7 states"):
        Simulator(one_way).run(PARAMS, 1.0, x0=np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        Simulator(torsion).run(PARAMS, 1.0, x0=np.array([0.0, math.nan]))


def test_bad_inputs(torsion):
    sim = Simulator(torsion, dt=0.1)
    with pytest.raises(ValueError, match="finite"):
        sim.run(PARAMS, 1.0, input_signal=math.nan)
    U = np.full(10, OMEGA)
    U[3] = math.inf
    with pytest.raises(ValueError, match="finite"):
        sim.run(PARAMS, 1.0, input_signal=U)
    with pytest.raises(ValueError, match="finite"):
        sim.run(PARAMS, 1.0, input_signal=lambda t: math.nan if t > 0.5 else OMEGA)
    with pytest.raises(ValueError, match="shape"):
        sim.run(PARAMS, 1.0, input_signal=np.full(9, OMEGA))
