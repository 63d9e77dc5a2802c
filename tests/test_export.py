"""Export: .mat/.json/.npz round trips give the same StateSpace; .mat loads with scipy.io.loadmat."""

import json

import numpy as np
import pytest
from scipy.io import loadmat

from toolbox.export import SCHEMA, load_linear_model, save_linear_model
from toolbox.linearize import linearize
from toolbox.model import ModelConfig
from toolbox.parameters import seed001


@pytest.fixture(scope="module")
def lin():
    return linearize(ModelConfig(coupling="two-way", top_drive="torque", string_elements=2), seed001(),
                     outputs=["bit_speed", "surface_torque", "top_drive_speed"])


@pytest.mark.parametrize("suffix", [".mat", ".json", ".npz"])
def test_round_trip(tmp_path, lin, suffix):
    path = save_linear_model(lin, tmp_path / f"plant{suffix}")
    back = load_linear_model(path)
    for a, b in ((back.sys.A, lin.A), (back.sys.B, lin.B), (back.sys.C, lin.C), (back.sys.D, lin.D)):
        np.testing.assert_array_equal(np.asarray(a), b)  # binary doubles / repr round-trip: exact
    assert back.sys.state_labels == list(lin.state_names)
    assert back.sys.input_labels == list(lin.input_names)
    assert back.sys.output_labels == list(lin.output_names)
    assert back.state_units == lin.state_units and back.output_units == lin.output_units
    assert back.operating_point["wob"] == 220e3 and back.dropped_states == ("bit_angle",)
    np.testing.assert_array_equal(back.x_eq, [lin.equilibrium.state(n) for n in lin.state_names])


def test_mat_layout(tmp_path, lin):
    m = loadmat(save_linear_model(lin, tmp_path / "p.mat"))
    assert m["A"].shape == (len(lin.state_names),) * 2 and m["B"].shape == (len(lin.state_names), 1)
    names = [str(v[0]) for v in m["state_names"].ravel()]
    assert names == list(lin.state_names)
    assert str(m["format"][0]) == SCHEMA
    assert json.loads(str(m["operating_point"][0]))["speed"] == 12.57


def test_json_schema(tmp_path, lin):
    rec = json.loads(save_linear_model(lin, tmp_path / "p.json").read_text())
    assert rec["format"] == SCHEMA
    for key in ("A", "B", "C", "D", "state_names", "input_names", "output_names", "state_units", "input_units",
                "output_units", "x_eq", "u_eq", "y_eq", "operating_point", "shapes", "notes"):
        assert key in rec
    assert rec["shapes"]["A"] == [len(lin.state_names)] * 2


def test_bad_suffix(tmp_path, lin):
    with pytest.raises(ValueError, match="unknown format"):
        save_linear_model(lin, tmp_path / "p.txt")
