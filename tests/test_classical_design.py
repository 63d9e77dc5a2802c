"""SoftSpeed-like PI vs stiff PI: linear design equals the running loop; nonlinear outcome."""

import numpy as np
import pytest

from controllers.speed_control import (characteristic_impedance, closed_loop_poles, first_torsional_mode,
                                       softspeed_tuning, torque_plant)
from studies.classical_design import run_classical_design
from toolbox.linearize import linearize
from toolbox.model import ModelConfig
from toolbox.parameters import seed001


@pytest.fixture(scope="module")
def params():
    return seed001()


def test_tuning_rules(params):
    w_s = first_torsional_mode(params)
    assert w_s == pytest.approx(np.sqrt(params["torsional_stiffness"] / params["string_inertia"]), rel=1e-10)
    t = softspeed_tuning(params, rule="impedance")
    assert t.ki == pytest.approx(params["top_drive_inertia"] * w_s**2, rel=1e-12)
    assert t.kp == pytest.approx(np.sqrt(314.56 * 3 * (455.24 - 233.38)), rel=1e-12)
    assert characteristic_impedance(params) == pytest.approx(t.kp)


def test_linear_design_is_the_built_in_loop(params):
    # C(s) P(s) closed around motor torque -> top-drive speed has the poles of the plant
    # linearised with its own speed loop (same PI): eigenvalues agree to rounding.
    t = softspeed_tuning(params)
    cl = np.sort_complex(closed_loop_poles(torque_plant(params), t.kp, t.ki))
    lin = linearize(ModelConfig(coupling="none", top_drive="speed-loop"), t.apply(params))
    np.testing.assert_allclose(cl, np.sort_complex(lin.poles()), rtol=1e-7, atol=1e-9)


def test_softspeed_removes_stick_slip_in_severe_case(params, tmp_path):
    res = run_classical_design(params, tmp_path, duration=100.0)
    soft, stiff = res.softspeed, res.stiff
    assert soft.margins["closed_loop_stable"] and stiff.margins["closed_loop_stable"]
    assert soft.closed_loop_least_damping > stiff.closed_loop_least_damping
    # stiff PI: the paper's severe stick-slip (SSI ~1.03, creep below 0.5 rad/s ~16 % of the time)
    assert stiff.ssi > 0.9 and stiff.stick_fraction_creep > 0.1
    # SoftSpeed-like PI: the start-up transient dies out (measured SSI ~1e-5)
    assert soft.ssi < 0.01 and soft.stick_fraction_creep == 0.0
    assert soft.peak_surface_torque_window < 0.5 * stiff.peak_surface_torque_window
    for name in ("loop_bode.png", "loop_nyquist.png", "time_traces.png", "summary.json", "plant.mat"):
        assert (tmp_path / name).exists()
