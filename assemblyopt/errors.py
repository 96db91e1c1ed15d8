"""Typed errors. Each says what is wrong and how to fix it; the CLI prints it on one line.

All errors derive from :class:`AssemblyOptError`, so a caller can catch the whole family.
"""

from __future__ import annotations

from collections.abc import Iterable


class AssemblyOptError(Exception):
    """Base class of every error raised on bad input or an unsolvable request.

    Attributes:
        problem: what is wrong, in one sentence.
        fix: what the user can do about it, in one sentence (may be empty).
    """

    def __init__(self, problem: str, fix: str = "") -> None:
        self.problem = problem
        self.fix = fix
        super().__init__(f"{problem} {fix}".strip())


# --- assemblies ------------------------------------------------------------------------


class AssemblyError(AssemblyOptError):
    """Something is wrong with an assembly folder or its meshes."""


class AssemblyNotFound(AssemblyError):
    """The assembly folder does not exist or is not a folder."""


class NoMeshesFound(AssemblyError):
    """The folder holds no mesh file of a supported type."""


class MeshReadError(AssemblyError):
    """A mesh file could not be read or holds no triangles."""


class NonWatertightMesh(AssemblyError):
    """A part mesh is not a closed volume and could not be repaired."""


class PartsInterpenetrate(AssemblyError):
    """Two parts overlap deeper than the tolerance in the assembled pose.

    Attributes:
        pair: the two part ids.
        depth_m: the estimated penetration depth in metres.
    """

    def __init__(self, pair: tuple[str, str], depth_m: float, tolerance_m: float) -> None:
        self.pair = pair
        self.depth_m = depth_m
        super().__init__(
            f"parts {pair[0]!r} and {pair[1]!r} interpenetrate by {depth_m * 1e3:.2f} mm "
            f"(tolerance {tolerance_m * 1e3:.2f} mm) in the assembled pose.",
            "Fix the meshes so that the parts only touch, check `units`, or raise "
            "`max_penetration_m` if the overlap is intended.",
        )


class ConfigError(AssemblyOptError):
    """A configuration file (config.json, workcell file) is malformed."""


# --- names -----------------------------------------------------------------------------


class UnknownName(AssemblyOptError, KeyError):
    """A name (robot, workcell, frame, joint, part, bundled assembly) is not known.

    The message lists the valid names, like ``FrameNotFound`` in pink.
    """

    kind = "name"

    def __init__(self, name: str, valid: Iterable[str], where: str = "") -> None:
        self.name = name
        self.valid = sorted(valid)
        shown = ", ".join(self.valid[:40]) + (" ..." if len(self.valid) > 40 else "")
        at = f" in {where}" if where else ""
        AssemblyOptError.__init__(
            self, f"unknown {self.kind} {name!r}{at}.", f"Valid {self.kind}s: {shown}."
        )

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return Exception.__str__(self)


class UnknownWorkcell(UnknownName):
    kind = "workcell"


class UnknownRobot(UnknownName):
    kind = "robot"


class FrameNotFound(UnknownName):
    kind = "frame"


class JointNotFound(UnknownName):
    kind = "joint"


class PartNotFound(UnknownName):
    kind = "part"


class UnknownBundledAssembly(UnknownName):
    kind = "bundled assembly"


class UnknownController(UnknownName):
    kind = "controller"


# --- workcells -------------------------------------------------------------------------


class WorkcellError(AssemblyOptError):
    """A workcell description cannot be built (missing URDF, bad gripper, ...)."""


class UnreachableWorkcell(WorkcellError):
    """The assembly or fixture region lies out of an arm's reach."""


# --- planning --------------------------------------------------------------------------


class DisassemblyError(AssemblyOptError):
    """Some parts can never be removed; names them and what blocks them.

    Attributes:
        stuck: part id -> the parts that block it (in its candidate directions).
        on_ground: the stuck parts that some direction meets the table (the ground) in
            first: built another way up, they may come free.
    """

    def __init__(self, stuck: dict[str, list[str]], on_ground: Iterable[str] = ()) -> None:
        self.stuck = stuck
        self.on_ground = frozenset(on_ground)
        text = "; ".join(
            f"{p!r} blocked by {', '.join(map(repr, b)) or 'the ground'}" for p, b in stuck.items()
        )
        problem = f"{len(stuck)} part(s) cannot be disassembled: {text}."
        fix = (
            "Check for interlocked or overlapping parts, or raise the work budget "
            "(--max-pushes) and allow compliant (multi-segment) paths."
        )
        if self.on_ground:
            ground = ", ".join(map(repr, sorted(self.on_ground)))
            problem = problem[:-1] + f"; the table is the first thing in the way of {ground}."
            fix = (
                "Another way up may free them: `assemblyopt plan` tries the assembly's resting "
                "orientations in turn (--orientations N). " + fix
            )
        super().__init__(problem, fix)
