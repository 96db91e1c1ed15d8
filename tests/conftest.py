"""Shared fixtures: bundled assemblies and workcells are built once per test session."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from assemblyopt.assembly import Assembly, load_assembly
from assemblyopt.workcell import Workcell, load_workcell

SHARED = Path(__file__).resolve().parents[2] / "shared" / "assemblies" / "fabrica"


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The tests' convex decompositions go to a temporary cache, not the user's."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ASSEMBLYOPT_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


def shared_assembly_dir(name: str) -> Path:
    """Folder of a shared Fabrica assembly, or skip with the reason."""
    path = SHARED / name
    if not path.is_dir():
        pytest.skip(f"shared benchmark data not found at {path} (needs ../shared/assemblies)")
    return path


@pytest.fixture(scope="session")
def peg_beam() -> Assembly:
    return load_assembly("bundled:peg_beam")


@pytest.fixture(scope="session")
def shelf_frame() -> Assembly:
    return load_assembly("bundled:shelf_frame")


@pytest.fixture(scope="session")
def dual_panda() -> Workcell:
    return load_workcell("dual_panda")


@pytest.fixture(scope="session", params=["dual_panda", "dual_ur5", "dual_xarm"])
def any_workcell(request: pytest.FixtureRequest) -> Workcell:
    return load_workcell(request.param)


@pytest.fixture(scope="session")
def planned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid end-to-end plan of bundled:peg_beam (dual_panda), made once per session.

    Under pytest-xdist (``make test``: two workers) the first worker to ask plans it in
    the run's shared temporary folder and the other waits for it (tests only read it, or
    copy it before they write)."""
    from filelock import FileLock

    from assemblyopt.pipeline import run_plan

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # shared by the run's workers
    out = base / "plan_peg_beam"
    with FileLock(str(out) + ".lock"):
        done = base / "plan_peg_beam.ok"  # (beside it: the folder is the plan's alone)
        if not done.is_file():
            stats = run_plan("bundled:peg_beam", out, jobs=2)
            assert stats["success"], stats["stages"]["validate"]["violations"]
            done.write_text("ok\n")
    return out
