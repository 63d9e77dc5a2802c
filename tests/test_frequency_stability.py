"""Frequency responses, margins, damping, the Hopf boundary, stability maps, describing function."""

import math

import control
import numpy as np
import pytest

from toolbox.describing_function import equivalent_damping, estimate_limit_cycle, simulated_limit_cycle
from toolbox.frequency import (bode_figure, frequency_response, loop_margins, nyquist_figure, plant_path,
                               poles_damping)
from toolbox.linearize import bit_torque_slope
from toolbox.parameters import seed001
from toolbox.stability import eigen_stability_map, hopf_wob, simulated_ssi_map


@pytest.fixture(scope="module")
def params():
    return seed001()


def test_speed_to_bit_speed_is_the_pendulum_transfer_function(params):
    lin = plant_path("speed->bit_speed", params)
    c = params["torsional_damping"]
    d = bit_torque_slope(params, params["surface_speed"])
    I, k = params["string_inertia"], params["torsional_stiffness"]
    w = np.logspace(-2, 2, 50)
    s = 1j * w
    G = (c * s + k) / (I * s**2 + (c + d) * s + k)
    fr = frequency_response(lin, w)
    # exact state-space vs closed-form transfer function: rounding only
    np.testing.assert_allclose(fr.magnitude, np.abs(G), rtol=1e-9)
    assert control.dcgain(lin.sys) == pytest.approx(1.0, rel=1e-12)


def test_other_paths(params):
    # top-drive speed -> surface torque: DC gain is the bit-law slope (torque needed per rad/s)
    lin = plant_path("speed->surface_torque", params)
    assert control.dcgain(lin.sys) == pytest.approx(bit_torque_slope(params, 12.57), rel=1e-9)
    # motor torque -> bit speed: velocity weakening makes the rigid mode unstable (pole +|d|/(J+I))
    lin = plant_path("motor_torque->bit_speed", params)
    d = bit_torque_slope(params, 12.57)
    real = [p.real for p in lin.poles() if abs(p.imag) < 1e-12]
    # the rigid-body pole is -d/(J_td + I_m) to first order in the coupling (1 %: the string mode shifts it)
    assert max(real) == pytest.approx(-d / (params["top_drive_inertia"] + params["string_inertia"]), rel=0.05)
    lin = plant_path("bit_torque->bit_speed", params)
    assert lin.input_names == ("bit_torque_disturbance",)
    assert control.dcgain(lin.sys) == pytest.approx(0.0, abs=1e-15)  # the speed source holds the mean speed


def test_flow_path_when_averaged_model_exists(params):
    try:
        lin = plant_path("flow->bit_speed", params, flow=0.025)
    except ImportError as err:
        pytest.skip(f"averaged oscillator model not built yet (toolbox/averaged.py): {err}")
    assert lin.input_names == ("flow",) and lin.output_names == ("bit_speed",)


def test_margins_and_damping(params):
    lin = plant_path("speed->bit_speed", params)
    pt = poles_damping(lin)
    wn = math.sqrt(params["torsional_stiffness"] / params["string_inertia"])
    c = params["torsional_damping"] + bit_torque_slope(params, 12.57)
    np.testing.assert_allclose(pt.natural_frequency, wn, rtol=1e-10)
    np.testing.assert_allclose(pt.damping, c / (2 * math.sqrt(params["torsional_stiffness"] * params["string_inertia"])),
                               rtol=1e-10)
    m = loop_margins(lin)
    # |1+L| on a 4000-point grid is never below python-control's own margin search of sm
    gm, pm, sm, *_ = control.stability_margins(lin.sys)
    assert m.phase_margin == pytest.approx(pm, rel=1e-9)
    assert m.stability_margin <= sm + 1e-6
    assert m.closed_loop_stable and m.open_loop_unstable_poles == 0


def test_figures(tmp_path, params):
    lin = plant_path("speed->bit_speed", params)
    bode_figure(lin.sys, tmp_path / "b.png", display_margins=True)
    nyquist_figure(lin.sys, tmp_path / "n.png")
    assert (tmp_path / "b.png").stat().st_size > 1000 and (tmp_path / "n.png").stat().st_size > 1000


def test_hopf_boundary_analytic_vs_eigenvalues(params):
    speeds = np.array([1.0, 2.0, 4.0, 6.0])
    w_crit = hopf_wob(params, speeds)
    # closed form: W_crit = -c_t / (b0 f'(Omega))
    b0, b1, b2, b3 = (params[n] for n in ("b0", "b1", "b2", "b3"))
    fp = b1 / np.cosh(b1 * speeds) ** 2 + b2 * (1 - b3 * speeds**2) / (1 + b3 * speeds**2) ** 2
    np.testing.assert_allclose(w_crit, -params["torsional_damping"] / (b0 * fp), rtol=1e-12)
    # eigenvalues cross the axis exactly there: +-0.1 % of W_crit brackets the sign change
    for w, W in zip(speeds, w_crit):
        m = eigen_stability_map(params, [0.999 * W, 1.001 * W], [w])
        assert m.spectral_abscissa[0, 0] < 0 < m.spectral_abscissa[1, 0]
        assert m.frequency[1, 0] == pytest.approx(math.sqrt(params["torsional_stiffness"] / params["string_inertia"]),
                                                  rel=1e-3)  # Hopf: crossing at +-j sqrt(k_t/I_m)
    # the paper's severe case is linearly stable: its W_crit is far above 220 kN
    assert hopf_wob(params, [12.57])[0] > 700e3


def test_severe_case_stable_equilibrium_with_stick_slip(params):
    eig = eigen_stability_map(params, [220e3], [12.57])
    ssi = simulated_ssi_map(params, [220e3], [12.57], duration=60.0)
    assert eig.stable[0, 0]
    assert ssi.ssi[0, 0] > 0.9  # the coexisting limit cycle (README: SSI ~1.05-1.12)


def test_describing_function(params):
    # N(a) -> dT/dphi' as a -> 0 (first-order Taylor; a = 1e-3 rad/s, second-order error ~1e-6 relative)
    assert equivalent_damping(params, 1e-3)[0] == pytest.approx(bit_torque_slope(params, 12.57), rel=1e-4)
    est = estimate_limit_cycle(params)
    assert est.unstable_amplitude < est.amplitude
    assert est.period == pytest.approx(2 * math.pi * math.sqrt(params["string_inertia"] / params["torsional_stiffness"]))
    sim = simulated_limit_cycle(params, duration=100.0)
    # Measured: DF amplitude 12.44 vs simulated (max-min)/2 14.12 rad/s (-12 %); period 7.56 vs 8.22 s
    # (-8 %): the real cycle creeps (stick phase) instead of being sinusoidal.  Bounds 20 % / 12 %.
    assert est.amplitude == pytest.approx(sim.half_amplitude, rel=0.20)
    assert est.period == pytest.approx(sim.period, rel=0.12)
