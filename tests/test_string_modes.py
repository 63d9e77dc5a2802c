"""N-element string: N = 1 is Table 1's pendulum; large N converges to the uniform shaft with an end inertia."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from toolbox.linearize import linearize
from toolbox.model import ModelConfig
from toolbox.parameters import seed001


def analytic_modes(params, n_modes):
    """Roots of x tan x = I_pipe / I_BHA, omega = x sqrt(k_t / I_pipe) (fixed top, BHA end inertia)."""
    ratio = params.drill_string.pipe_inertia / params["bha_inertia"]
    c_over_L = math.sqrt(params["torsional_stiffness"] / params.drill_string.pipe_inertia)
    roots = [brentq(lambda x: x * math.tan(x) - ratio, j * math.pi + 1e-9, j * math.pi + math.pi / 2 - 1e-9)
             for j in range(n_modes)]
    return np.array(roots) * c_over_L


def lumped_modes(params, N):
    """Undamped natural frequencies [rad/s] of the N-element string (WOB 0, c_t 0, top held)."""
    lin = linearize(ModelConfig(coupling="none", string_elements=N), params.replace(wob=0.0, torsional_damping=0.0))
    w = np.abs(np.linalg.eigvals(lin.A).imag)
    return np.unique(np.round(np.sort(w[w > 1e-9]), 12))


def test_n1_is_table1_pendulum():
    P = seed001()
    lin = linearize(ModelConfig(coupling="none", string_elements=1), P, outputs=["surface_torque"])
    i_tw, i_w = lin.state_names.index("twist"), lin.state_names.index("bit_speed")
    k_t = lin.C[0, i_tw]                     # surface torque = k_t twist + ...
    I_m = k_t / lin.A[i_w, i_tw]             # bit_speed' = (k_t twist ...) / I_m
    assert k_t == pytest.approx(314.56, rel=1e-12)
    assert I_m == pytest.approx(455.24, rel=1e-12)


@pytest.mark.parametrize("N", [10, 50])
def test_modes_converge_to_uniform_shaft(N):
    P = seed001()
    exact = analytic_modes(P, 3)
    lumped = lumped_modes(P, N)[:3]
    err = lumped / exact - 1
    # Lumped-mass error of mode j falls as ~1/N^2 and grows with j; measured:
    # N = 10: -0.085 %, -0.73 %, -2.0 %;  N = 50: -0.0034 %, -0.029 %, -0.082 %.
    # Bounds: 1.2x the measured values (the test guards against a change of the lumping).
    bound = {10: [1.0e-3, 8.8e-3, 2.45e-2], 50: [4.1e-5, 3.5e-4, 9.9e-4]}[N]
    assert np.all(np.abs(err) < bound), err
    # first mode: the pendulum (I_pipe/3 + I_BHA) overestimates the exact value by 2.6 %
    assert math.sqrt(P["torsional_stiffness"] / P["string_inertia"]) / exact[0] - 1 == pytest.approx(0.0256, abs=2e-3)
