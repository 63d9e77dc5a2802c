"""The command line is a public interface: commands, flags and JSON keys are a contract."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import SIMULATE_KEYS



def test_simulate_json_torsional_stick_slip(cli):
    # Torsion alone at 220 kN, 12.57 rad/s: the seeds README's stick-slip limit cycle
    # (SSI ~1.05-1.12, max ~2.26 Omega, period ~8.22 s).  Tolerances are the README's ranges.
    code, out, err = cli("simulate", "--coupling", "none", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert SIMULATE_KEYS <= set(data)
    assert 1.0 < data["ssi"] < 1.15
    assert data["max_bit_speed"] == pytest.approx(2.26 * 12.57, rel=0.02)
    assert data["stick_slip_period"] == pytest.approx(8.22, rel=0.02)
    assert data["whirl_frequency_hz"] is None and data["contact_fraction"] is None  # no lateral states
    assert data["wall_time_s"] > 0


def test_simulate_rpm_and_set_and_out(cli, tmp_path):
    out_file = tmp_path / "run"
    code, out, err = cli("simulate", "--coupling", "none", "--rpm", "100", "--wob", "160e3",
                             "--set", "b1=1.91", "--duration", "100", "--window", "10", "--out", str(out_file), "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["mean_bit_speed"] == pytest.approx(100 * 2 * np.pi / 60, rel=1e-3)  # converged, no stick-slip
    from toolbox.simulation import SimulationResult
    saved = SimulationResult.load(out_file.with_suffix(".npz"))
    assert saved.parameters["wob"] == 160e3
    assert saved.parameters["surface_speed"] == pytest.approx(100 * 2 * np.pi / 60)


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--preset", "nope"], "unknown preset 'nope'"),
    (["simulate", "--set", "nonsense=1"], "unknown parameter 'nonsense'"),
    (["simulate", "--set", "eccentricity=abc"], "'abc' is not a number"),
    (["simulate", "--wob", "abc"], "'abc' is not a number"),
    (["simulate", "--wob", "5e6"], "wob = 5e+06 N: buckles"),
    (["simulate", "--set", "radial_clearance=0"], "radial_clearance = 0 m: must be > 0"),
    (["simulate", "--set", "bha_mass=nan"], "must be finite"),
    (["simulate", "--duration", "-1"], "--duration"),
    (["simulate", "--speed", "1", "--rpm", "10"], "not allowed with"),
    (["params", "--set", "wob"], "expected NAME=VALUE"),
])
def test_bad_input_one_line_exit_2(cli, argv, fragment):
    code, out, err = cli(*argv)
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("stickslip")
    assert fragment in lines[0]
    assert "Traceback" not in err and "nan" not in out.lower()


def test_params_lists_every_parameter_with_unit_and_source(cli):
    code, out, _ = cli("params", "--json")
    assert code == 0
    rows = json.loads(out)
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names))
    for required in ("eccentricity", "b0", "wob", "surface_speed", "radial_clearance", "contact_width"):
        assert required in names
    assert all(r["unit"] and r["source"] and r["description"] for r in rows)
    by_name = {r["name"]: r for r in rows}
    assert by_name["b0"]["value"] == 0.0239 and by_name["b0"]["unit"] == "m"
    assert by_name["eccentricity"]["value"] == 0.014


def test_console_script_entry_point():
    # The installed `stickslip` script and `python -m studies.cli` reach the same main().
    proc = subprocess.run([sys.executable, "-m", "studies.cli", "params"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    assert "eccentricity" in proc.stdout


def test_simulate_solver_flag_names_the_integrator_it_used(cli):
    # --solver picks the integrator; the JSON says which one ran.  Both agree on a short coupled run
    # (2 s from rest, free whirl before the first impact) to the CVODES default's accuracy, 1e-4.
    from toolbox.radau import compiler_available
    if not compiler_available():
        pytest.skip("no C compiler")
    outs = {}
    for solver in ("cvodes", "radau"):
        code, out, err = cli("simulate", "--coupling", "two-way", "--duration", "2", "--solver", solver,
                             "--json", "--no-progress")
        assert code == 0, err
        outs[solver] = json.loads(out)
        assert outs[solver]["solver"] == solver
    assert outs["radau"]["mean_bit_speed"] == pytest.approx(outs["cvodes"]["mean_bit_speed"], rel=1e-4)
    code, out, err = cli("simulate", "--coupling", "none", "--duration", "2", "--json", "--no-progress")
    assert code == 0 and json.loads(out)["solver"] == "cvodes"
