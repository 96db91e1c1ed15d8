"""assemblyopt: dual-arm robotic assembly planning as an explicit mathematical program.

The domain layer: parts and assemblies, workcells, robots and grippers, collision queries,
I/O. It imports no solver; :mod:`assemblyopt.formulations` and :mod:`assemblyopt.solvers`
build on it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("assemblyopt")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

from assemblyopt.assembly import (
    Assembly,
    Contact,
    ContactGraph,
    MassProperties,
    Part,
    load_assembly,
)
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
