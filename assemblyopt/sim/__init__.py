"""Simulation wing: a finished plan executed in MuJoCo (CPU).

- :mod:`assemblyopt.sim.decompose`: convex pieces of part meshes (CoACD, cached);
- :mod:`assemblyopt.sim.scene`: the MuJoCo model of a plan (arms, parts, fixture, table);
- :mod:`assemblyopt.sim.reference`: the plan sampled at the physics rate;
- :mod:`assemblyopt.sim.controllers`: controllers by name (``open-loop`` tracking);
- :mod:`assemblyopt.sim.run`: trials, per-step outcomes, ``sim.json``.
"""

import os
import sys

# offscreen rendering (wrist cameras) on a machine without a display: EGL (Mesa's
# software rasteriser where there is no GPU). MuJoCo reads this when it is imported.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
