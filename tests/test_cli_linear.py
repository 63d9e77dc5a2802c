"""CLI: linearize, map, study classical-design (one-line errors, exit 2)."""

import json

import numpy as np
import pytest

from studies.cli import main
from toolbox.export import load_linear_model


def test_linearize_json_and_file(tmp_path, capsys):
    out = tmp_path / "p.mat"
    assert main(["linearize", "--wob", "200e3", "--speed", "10", "--out", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    for key in ("poles", "state_names", "input_names", "output_names", "operating_point", "margins"):
        assert key in rec
    assert rec["operating_point"]["wob"] == 200e3 and rec["operating_point"]["speed"] == 10.0
    assert rec["margins"]["closed_loop_stable"] is True
    back = load_linear_model(out)
    assert back.sys.state_labels == rec["state_names"]


def test_linearize_select_and_formats(tmp_path, capsys):
    out = tmp_path / "p.npz"
    assert main(["linearize", "--top-drive", "torque", "--elements", "3", "--coupling", "two-way",
                 "--inputs", "motor_torque", "--outputs", "bit_speed,surface_torque", "--out", str(out)]) == 0
    back = load_linear_model(out)
    assert back.sys.input_labels == ["motor_torque"] and back.sys.output_labels == ["bit_speed", "surface_torque"]
    assert "x" in back.sys.state_labels and "bit_angle" not in back.sys.state_labels


@pytest.mark.parametrize("argv,msg", [
    (["linearize", "--inputs", "nope", "--json"], "unknown input 'nope'"),
    (["linearize", "--out", "x.txt"], "suffix"),
    (["linearize", "--top-drive", "torque", "--set", "motor_torque_limit=1000", "--json"], "motor_torque_limit"),
    (["map", "--wob-range", "1", "0", "3"], "MAX must be"),
])
def test_errors_are_one_line(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1


def test_map(tmp_path, capsys):
    assert main(["map", "--wob-range", "150e3", "220e3", "2", "--speed-range", "6", "12.57", "2",
                 "--eigen-resolution", "5", "--duration", "40", "--out", str(tmp_path)]) == 0
    for name in ("eigen_map.npz", "ssi_map.npz", "stability_map.png", "map.json"):
        assert (tmp_path / name).exists()
    rec = json.loads((tmp_path / "map.json").read_text())
    assert np.asarray(rec["ssi"]["ssi"]).shape == (2, 2)


def test_study_registry():
    from studies.commands.study import STUDIES, available_studies
    assert STUDIES["classical-design"] == "studies.classical_design"
    assert "classical-design" in available_studies()
