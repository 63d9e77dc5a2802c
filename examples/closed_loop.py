"""A closed-loop run: the SoftSpeed-like baseline on the sampled plant, its KPIs, saved and plotted.

Run: ``python examples/closed_loop.py [OUT_DIR]`` (default ``out/examples``).  About 1 s: torsion only,
30 s from rest (``STICKSLIP_EXAMPLE_DURATION`` changes the length).
"""

import os
import sys
from pathlib import Path

from controllers.baselines import make_baseline
from toolbox.closed_loop import ClosedLoop, ClosedLoopResult
from toolbox.metrics import closed_loop_metrics
from toolbox.model import ModelConfig
from toolbox.parameters import seed001
from toolbox.plotting import plot_result

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
duration = float(os.environ.get("STICKSLIP_EXAMPLE_DURATION", "30"))

p = seed001()                                   # 220 kN at 12.57 rad/s: the severe case
loop = ClosedLoop(ModelConfig(coupling="none", top_drive="torque"), p)   # rig defaults: 100 Hz drive, noise
result = loop.run(make_baseline("softspeed", p), duration)

kpi = closed_loop_metrics(result)               # SI, over the last 30 % of the run
# (at 30 s the start-up transient is still decaying: SSI ~0.05; over 100 s it is 2e-4)
print(f"SSI {kpi['ssi']:.3g}, mean bit speed {kpi['mean_bit_speed']:.4g} rad/s, "
      f"peak surface torque {kpi['peak_surface_torque'] / 1e3:.3g} kN m, "
      f"controller {kpi['controller_time_median_ms']:.3f} ms per step")
print(f"measured surface torque at the end: {result['measured.surface_torque'][-1] / 1e3:.3g} kN m")

npz = result.save(out / "softspeed")             # + softspeed.json, softspeed_plant.npz/.json
again = ClosedLoopResult.load(npz)
plot_result(again, out / "softspeed.png")
print(f"saved {npz} and {out / 'softspeed.png'}")
