"""A linear model as a ``control.StateSpace``, its poles and margins, exported and loaded back with scipy.io.

Run: ``python examples/linear_model.py [OUT_DIR]`` (default ``out/examples``).  Under a second.
"""

import sys
from pathlib import Path

import control
import numpy as np
from scipy.io import loadmat

from toolbox.export import save_linear_model
from toolbox.frequency import loop_margins
from toolbox.linearize import linearize
from toolbox.model import ModelConfig
from toolbox.parameters import get_preset

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
params = get_preset("seed001").replace(wob=220e3, surface_speed=12.57)

# linearize returns a LinearModel: .sys is the control.StateSpace (signal names from the CasADi model),
# beside the equilibrium, the units and the modelling notes.
lin = linearize(ModelConfig(coupling="none"), params)
sys_ = lin.sys
assert isinstance(sys_, control.StateSpace)
print(f"states {sys_.state_labels}, inputs {sys_.input_labels}")
print(f"poles {np.round(lin.poles(), 4)} 1/s (stable equilibrium, yet the severe case stick-slips from rest)")

# One transfer path by name, with python-control.
g = lin.select(["top_drive_speed"], ["bit_speed"]).sys
print(f"DC gain top-drive speed -> bit speed: {control.dcgain(g):.3f}")
m = loop_margins(g)
print(f"closing it with unit gain: {m.gain_margin_text()}, PM {m.phase_margin:.1f} deg")

# Export (.mat, .json or .npz: schema stickslip.LinearModel/1, docs/formats.md) and read it back with scipy.io.
path = save_linear_model(lin, out / "severe_plant.mat")
mat = loadmat(path)
names = [str(np.ravel(n)[0]) for n in np.ravel(mat["state_names"])]
back = control.ss(mat["A"], mat["B"], mat["C"], mat["D"], states=names)
assert np.allclose(back.A, sys_.A) and names == list(sys_.state_labels)
print(f"wrote {path}: A {mat['A'].shape}, x_eq {np.ravel(mat['x_eq'])}, format {mat['format'][0]}")
