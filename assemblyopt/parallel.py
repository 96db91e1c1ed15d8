"""Work shared out over forked processes: the workers inherit what the parent built (the
collision geometry, the solvers' programs), so nothing large is pickled."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

S = TypeVar("S")
X = TypeVar("X")
Y = TypeVar("Y")

#: what the forked workers work on (set only while they are forked)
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


class ForkedCall:
    """``fn()`` started now in a forked process (which inherits what ``fn`` reads, so
    nothing large is pickled; only the result comes back), for work that can go on
    beside the caller's: :meth:`result` waits for it. With ``enabled`` False it runs
    in the caller, when :meth:`result` is first asked for. The same result either way."""

    def __init__(self, fn: Callable[[], Any], enabled: bool = True) -> None:
        global _STATE, _FN
        self._fn = fn
        self._pool: Any = None
        self._done = False
        self._value: Any = None
        if enabled:  # fork_map's way: the forked worker inherits what to call
            _STATE, _FN = None, lambda _state, _item: fn()
            try:
                self._pool = mp.get_context("fork").Pool(1)
                self._async = self._pool.apply_async(_call, (None,))
            finally:
                _STATE = _FN = None

    def result(self) -> Any:
        if not self._done:
            if self._pool is None:
                self._value = self._fn()
            else:
                try:
                    self._value = self._async.get()
                finally:
                    self._pool.close()
                    self._pool.join()
                    self._pool = None
            self._done = True
        return self._value

    def cancel(self) -> None:
        """Stop the process (if it still runs) and forget the call."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
