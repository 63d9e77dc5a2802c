"""Parameters from a preset, WOB and speed changed, one run, a signal by name, metrics, save and load.

Run: ``python examples/simulate_and_metrics.py [OUT_DIR]`` (default ``out/examples``).  About 2 s:
torsion only (``coupling="none"``), 40 s from rest.
"""

import math
import sys
from pathlib import Path

import numpy as np

from toolbox.metrics import compute_metrics
from toolbox.parameters import get_preset
from toolbox.plotting import plot_result
from toolbox.simulation import SimulationResult, simulate

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")

# Parameters: the seed-001 preset (frozen dataclasses, SI units), with WOB [N] and speed [rad/s] changed.
params = get_preset("seed001").replace(wob=220e3, surface_speed=120 * math.pi / 30)   # 120 rpm
print(f"WOB {params['wob'] / 1e3:g} kN, top-drive speed {params['surface_speed']:.4g} rad/s")

# One run from rest; "none" is the torsional pendulum (the default, "two-way", adds the BHA's lateral motion).
result = simulate(params, coupling="none", duration=40.0)
bit_speed = result["bit_speed"]                       # a signal by name [rad/s], shape (n,)
print(f"{len(result.time)} samples; outputs: {', '.join(result.output_names)}")
print(f"bit speed at t = 40 s: {bit_speed[-1]:.3f} rad/s, peak {bit_speed.max():.2f} rad/s")

# Metrics over the last 30 % of the run (SI; None where undefined).
m = compute_metrics(result)
print(f"SSI {m.ssi:.3f}; bit below 0.5 rad/s (creep) {100 * m.stick_fraction_creep:.1f} % of the window, "
      f"below 0.1 rad/s {100 * m.stick_fraction:.1f} % (the bit creeps at {m.min_bit_speed:.2f} rad/s)")
assert m.ssi > 0.8  # the severe case stick-slips

# Save (npz + JSON with the metrics, no pickle), load back, draw the figure `stickslip plot` draws.
npz = result.save(out / "severe_torsion")
again = SimulationResult.load(npz)
assert np.array_equal(again["bit_speed"], bit_speed)
plot_result(again, out / "severe_torsion.png")
print(f"saved {npz} (+ .json) and {out / 'severe_torsion.png'}")
