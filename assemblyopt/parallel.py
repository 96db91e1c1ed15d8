"""Work shared out over forked processes: the workers inherit what the parent built (the
collision geometry, the solvers' programs), so nothing large is pickled."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

S = TypeVar("S")
X = TypeVar("X")
Y = TypeVar("Y")

#: what the forked workers work on (set around one map only)
_STATE: Any = None
_FN: Any = None


def _call(item: Any) -> Any:
    return _FN(_STATE, item)


def fork_map(fn: Callable[[S, X], Y], state: S, items: Sequence[X], jobs: int) -> list[Y]:
    """``[fn(state, x) for x in items]``, over ``jobs`` forked processes when there is
    more than one item (one item per task, results in order)."""
    global _STATE, _FN
    if jobs <= 1 or len(items) <= 1:
        return [fn(state, x) for x in items]
    _STATE, _FN = state, fn
    try:
        with mp.get_context("fork").Pool(min(jobs, len(items))) as pool:
            return pool.map(_call, list(items), chunksize=1)
    finally:
        _STATE = _FN = None
