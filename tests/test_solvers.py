"""The fixed-step RK4 scheme against a tight BDF reference, and its failure mode on stiff models."""

from __future__ import annotations

import numpy as np
import pytest

from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.simulation import Simulator


@pytest.fixture(scope="module")
def torsional():
    model = build_model(ModelConfig(coupling="none"))
    params = seed001()  # 220 kN @ 12.57 rad/s: the stick-slip limit cycle, the hardest torsional case
    reference = Simulator(model, rtol=1e-11, atol=1e-13).run(params, 30.0)
    return model, params, reference


@pytest.mark.parametrize("dt, substeps", [(1e-3, 1), (1e-2, 10)])
def test_rk4_matches_tight_bdf_on_stick_slip(torsional, dt, substeps):
    # RK4 at h = 1 ms: the stiffest torsional rate is the Tucker-Wang slope near zero speed,
    # W b0 (b1 + b2) / I_m ~ 120 1/s, so h*lambda ~ 0.12 and the global error is O(h^4):
    # measured 1.2e-7 rad/s over the 30 s limit cycle.  Bound 1e-5 rad/s (on a 28 rad/s peak).
    model, params, reference = torsional
    result = Simulator(model, solver="rk4", dt=dt, substeps=substeps).run(params, 30.0)
    stride = int(round(dt / reference.dt))
    error = np.max(np.abs(result["bit_speed"] - reference["bit_speed"][::stride]))
    assert error < 1e-5


def test_rk4_piecewise_input_and_partial_chunk(torsional):
    # A duration that is not a whole number of chunks and a time-varying input: the RK4 path
    # holds the input over each step exactly like cvodes (agreement to the cvodes tolerance).
    model, params, _ = torsional
    signal = lambda t: 12.57 if t < 3.3 else 8.0  # noqa: E731
    rk4 = Simulator(model, solver="rk4", dt=1e-3, chunk=2.0).run(params, 7.25, input_signal=signal)
    bdf = Simulator(model, rtol=1e-10, atol=1e-12).run(params, 7.25, input_signal=signal)
    assert rk4.time.shape == bdf.time.shape == (7251,)
    assert np.max(np.abs(rk4["bit_speed"] - bdf["bit_speed"])) < 1e-5
    assert np.allclose(rk4["top_drive_speed"], bdf["top_drive_speed"])


@pytest.mark.parametrize("config", [ModelConfig(coupling="two-way"), ModelConfig(coupling="none", bit_dof=True)])
def test_rk4_refused_on_stiff_models(config):
    # On the coupled model's wall friction (~1e5 1/s in contact) explicit RK4 at 1 ms does not blow
    # up -- the tanh saturates -- it chatters on a wrong micro-slip: a silent wrong answer. Refuse it.
    with pytest.raises(ValueError, match="non-stiff"):
        Simulator(build_model(config), solver="rk4", dt=1e-3)


def test_input_steps_restart_the_bdf_history():
    # A 12.57 -> 8 rad/s step at t = 3.3 s: the integrator restarts there, so even a tight
    # tolerance (which fails without the restart) reaches the RK4 result at h = 50 us (error ~1e-9).
    model = build_model(ModelConfig(coupling="none"))
    signal = lambda t: 12.57 if t < 3.3 else 8.0  # noqa: E731
    fine = Simulator(model, solver="rk4", dt=1e-3, substeps=20).run(seed001(), 7.25, input_signal=signal)
    tight = Simulator(model, rtol=1e-10, atol=1e-12).run(seed001(), 7.25, input_signal=signal)
    assert np.max(np.abs(tight["bit_speed"] - fine["bit_speed"])) < 1e-6


def test_bad_solver_settings():
    model = build_model(ModelConfig(coupling="none"))
    with pytest.raises(ValueError, match="solver"):
        Simulator(model, solver="euler")
    with pytest.raises(ValueError, match="substeps"):
        Simulator(model, solver="rk4", substeps=0)


def test_plain_simulator_refuses_pulse_resolved_models():
    # A variable-step BDF steps over 0.1 ms impacts and silently loses them (tests/test_oscillator_plant.py
    # shows it): the plain Simulator refuses such a model; simulator_for picks the pulse-aware one.
    from toolbox.pulse_simulation import PulseSimulator
    from toolbox.pulse_simulation import simulator_for
    model = build_model(ModelConfig(coupling="none", bit_dof=True, oscillator="pulses"))
    with pytest.raises(ValueError, match="PulseSimulator"):
        Simulator(model)
    assert isinstance(simulator_for(model), PulseSimulator)
    assert type(simulator_for(build_model(ModelConfig(coupling="none")))) is Simulator
