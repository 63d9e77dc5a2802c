"""`stickslip closed-loop`: the JSON contract, the files it writes, and one-line errors for bad input."""

from __future__ import annotations

import json

import pytest

from studies.commands.closed_loop import CLOSED_LOOP_KEYS
from toolbox.closed_loop import ClosedLoopResult

# The keys named in the closed-loop issue (a public contract).
ISSUE_KEYS = {"ssi", "stick_fraction", "mean_bit_speed", "bit_speed_error", "peak_surface_torque",
              "peak_motor_torque", "mean_flow_lps", "pump_energy_J", "top_drive_energy_J",
              "controller_time_median_ms", "controller_time_max_ms", "fallback_steps",
              "estimator_bit_speed_rms_error", "wall_time_s"}


def test_json_keys_and_files(cli, tmp_path):
    assert set(CLOSED_LOOP_KEYS) == ISSUE_KEYS
    out = tmp_path / "run"
    code, stdout, _ = cli("closed-loop", "--controller", "softspeed", "--coupling", "none", "--duration", "20",
                          "--out", str(out), "--json")
    assert code == 0
    data = json.loads(stdout)
    assert ISSUE_KEYS <= set(data)
    assert data["estimator_bit_speed_rms_error"] is None and data["fallback_steps"] == 0
    assert data["estimator_diagnostics"] is None                    # an estimator's own account, when it runs one
    # the mud circulates for every strategy: the rig's drilling flow, and its pump energy
    assert data["mean_flow_lps"] == pytest.approx(30.0) and data["pump_energy_J"] > 0
    for name in ("closed_loop.npz", "closed_loop.json", "closed_loop_plant.npz", "summary.json", "closed_loop.png"):
        assert (out / name).stat().st_size > 0
    back = ClosedLoopResult.load(out / "closed_loop.npz")
    assert back.n == 2001 and back.controller == "SoftSpeed-like PI"


def test_text_output_has_units(cli):
    code, stdout, _ = cli("closed-loop", "--controller", "stiff-pi", "--coupling", "none", "--duration", "5",
                          "--rpm", "60")
    assert code == 0
    assert "target 6.283 rad/s (60 rpm)" in stdout
    assert "rad/s (" in stdout and "rpm)" in stdout and "N m" in stdout
    assert "drive and pumps: torque within 60 kN m at 200 kN m/s, speed ramp 2 rad/s^2, flow 16.2-60 L/s" in stdout


def test_oscillator_only_with_flow(cli):
    code, stdout, _ = cli("closed-loop", "--controller", "oscillator-only", "--flow", "25", "--coupling", "none",
                          "--duration", "3", "--json")
    assert code == 0
    data = json.loads(stdout)
    assert data["mean_flow_lps"] == pytest.approx(25.0) and data["flow_lps"] == 25.0
    assert data["pump_energy_J"] > 0


@pytest.mark.parametrize("argv, fragment", [
    (["--controller", "pid"], "--controller 'pid': known are stiff-pi"),
    (["--controller", "stiff-pi", "--flow", "70"], "outside the pump's range"),
    (["--controller", "stiff-pi", "--flow", "-1"], "outside the pump's range"),
    (["--controller", "stiff-pi", "--flow", "10"], "--rig-set min_flow=0"),
    (["--controller", "stiff-pi", "--sample-time", "-0.01"], "--sample-time"),
    (["--controller", "stiff-pi", "--tool-scale", "10"], "--tool-scale needs --flow"),
    (["--controller", "oscillator-only"], "needs a flow"),
    (["--controller", "stiff-pi", "--duration", "0"], "--duration"),
    (["--controller", "stiff-pi", "--rig-set", "speed_noise=-1"], "speed_noise"),
    (["--controller", "stiff-pi", "--rig-set", "pump_speed=1"], "unknown rig parameter"),
    (["--controller", "stiff-pi", "--set", "wob=-5"], "wob"),
])
def test_bad_input_is_one_line_with_status_2(cli, argv, fragment):
    code, stdout, stderr = cli("closed-loop", *argv)
    assert code == 2
    assert fragment in stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
