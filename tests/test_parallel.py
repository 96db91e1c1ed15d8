"""assemblyopt.parallel: work over forked processes gives what the caller would get."""

from __future__ import annotations

import os
import time

import numpy as np

from assemblyopt.parallel import ForkedCall, fork_map


def test_fork_map_equals_the_loop_and_inherits_its_state():
    state = {"w": np.arange(5.0)}  # read by the workers, never pickled to them

    def fn(s, x):
        return float(s["w"] @ np.full(5, x)), os.getpid()

    items = [0.5, 1.0, 2.0, 3.0]
    one = fork_map(fn, state, items, 1)
    two = fork_map(fn, state, items, 2)
    assert [v for v, _ in one] == [v for v, _ in two] == [10.0 * x for x in items]
    assert all(pid == os.getpid() for _, pid in one)
    assert all(pid != os.getpid() for _, pid in two)


def test_forked_call_gives_the_callers_result_and_can_be_stopped():
    big = np.random.default_rng(0).normal(size=(200, 200))

    def work():
        return float(np.linalg.eigvalsh(big @ big.T).max()), os.getpid()

    forked = ForkedCall(work)
    here = ForkedCall(work, enabled=False)
    value, pid = forked.result()
    assert value == here.result()[0] == work()[0]
    assert pid != os.getpid() and here.result()[1] == os.getpid()
    assert forked.result() == (value, pid)  # asked again: the same, not run again

    slow = ForkedCall(lambda: time.sleep(60))
    t0 = time.perf_counter()
    slow.cancel()
    assert time.perf_counter() - t0 < 10
