"""Rayleigh damping of the N-element string: classical damping with textbook modal ratios."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001


def _linear(N: int, params):
    # Fixed top (ideal speed source at 0), no bit torque: A from the exact CasADi Jacobian.
    model = build_model(ModelConfig(coupling="none", string_elements=N))
    jac = model.jacobian_functions()
    A = np.asarray(jac(np.zeros(model.nx), np.zeros(model.nu), model.parameter_vector(params))[0])
    return model, A


@pytest.mark.parametrize("N", [5, 20])
def test_modal_damping_ratios_follow_rayleigh(N):
    # C = s (a M + b K) with a fixed top is classical damping, so each mode's damping ratio is
    # zeta_i = s (a / w_i + b w_i) / 2 with w_i the undamped lumped modes (sqrt of the
    # generalised eigenvalues of K, M).  Exact up to eigen-solver round-off: tolerance 1e-8.
    params = seed001().replace(wob=0.0)
    model, A = _linear(N, params)
    d = params.drill_string
    I_p = 3 * (d.string_inertia - d.bha_inertia)
    M = np.diag([I_p / N] * (N - 1) + [I_p / (2 * N) + d.bha_inertia])
    k = N * d.torsional_stiffness
    K = np.zeros((N, N))
    for j in range(N):  # element j joins node j-1 (node -1 = the fixed top) and node j
        K[j, j] += k
        if j > 0:
            K[j - 1, j - 1] += k
            K[j - 1, j] -= k
            K[j, j - 1] -= k
    w = np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True))
    s = d.torsional_damping / (d.rayleigh_inertia * d.string_inertia + d.rayleigh_stiffness * d.torsional_stiffness)
    zeta_expected = s * (d.rayleigh_inertia / w + d.rayleigh_stiffness * w) / 2
    eig = np.linalg.eigvals(A)
    under = zeta_expected < 1
    osc = eig[eig.imag > 0]
    osc = osc[np.argsort(np.abs(osc))]
    wn = np.abs(osc)
    zeta = -osc.real / wn
    assert len(osc) == under.sum()
    np.testing.assert_allclose(wn, w[under], rtol=1e-8)
    np.testing.assert_allclose(zeta, zeta_expected[under], rtol=1e-8)
    # The first mode keeps the pendulum's damping ratio to within 3 %, modes 2-3 stay lightly damped.
    zeta_pendulum = d.torsional_damping / (2 * np.sqrt(d.torsional_stiffness * d.string_inertia))
    assert zeta[0] == pytest.approx(zeta_pendulum, rel=0.03)
    assert 0.1 < zeta[1] < 0.2 and 0.1 < zeta[2] < 0.25


def test_single_element_uses_c_t_as_given():
    # N = 1 is the paper's pendulum: c_t enters as printed, whatever the Rayleigh coefficients.
    a = seed001().replace(wob=0.0)
    b = a.replace(rayleigh_inertia=1.0, rayleigh_stiffness=0.0)
    np.testing.assert_array_equal(_linear(1, a)[1], _linear(1, b)[1])
    d = a.drill_string
    assert _linear(1, a)[1][1, 1] == pytest.approx(-d.torsional_damping / d.string_inertia, rel=1e-14)
