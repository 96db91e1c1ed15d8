"""assemblyopt: dual-arm robotic assembly planning as an explicit mathematical program.

The package's own modules are the domain: parts and assemblies, workcells, robots and
grippers, grasps, plans, collision queries, I/O, and the independent validator. They
import nothing above them: no formulation, solver, pipeline or report.

Layers above, each importing only those below it (README, "Where things are"):
:mod:`assemblyopt.formulations` (the problem as objects, from ``formulations/``),
:mod:`assemblyopt.solvers` (algorithms, from ``solvers/``), then the wings
:mod:`assemblyopt.report` (viewer, pictures, charts) and :mod:`assemblyopt.pipeline`
(stages, cache, ``run_plan``), and :mod:`assemblyopt.cli` on top.
"""

import os
import sys
from importlib.metadata import PackageNotFoundError, version

# offscreen rendering (the simulation's wrist cameras) on a machine without a display:
# EGL (Mesa's software rasteriser where there is no GPU). MuJoCo reads this variable
# when it is first imported, so it is set here, before anything imports it.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

try:
    __version__ = version("assemblyopt")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

from assemblyopt.assembly import Assembly, MassProperties, Part, load_assembly
from assemblyopt.contacts import Contact, ContactGraph
from assemblyopt.errors import AssemblyOptError
from assemblyopt.workcell import Workcell, load_workcell

__all__ = [
    "Assembly",
    "AssemblyOptError",
    "Contact",
    "ContactGraph",
    "MassProperties",
    "Part",
    "Workcell",
    "__version__",
    "load_assembly",
    "load_workcell",
]
