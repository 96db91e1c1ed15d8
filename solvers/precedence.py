"""Precedence planning (Alg. 1): tiers of removable parts, then the precedence edges.

Tier generation: every remaining part that can leave the others forms the next tier.
Straight pushes are tried for all remaining parts first; only when none of them can leave
does the compliant (multi-segment) search run, so that a part blocked by a part of the
same round is not searched at length while a simple removal exists. Parts of one round
are independent and are planned in parallel (``jobs`` processes).

Graph: each part's path is re-checked, at full resolution, against the parts of earlier
tiers at their assembled poses; every part it would hit gets an edge
``[part, hit]`` (``hit`` is removed first, i.e. assembled after ``part``). The last tier
is split by ground contact (floating parts are removed first) and redundant
(transitively implied) edges are removed.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import networkx as nx
import numpy as np

from assemblyopt.assembly import Assembly
from assemblyopt.collision import densify_path
from assemblyopt.errors import DisassemblyError
from assemblyopt.geometry import Mat4
from assemblyopt.precedence import PrecedenceGraph
from assemblyopt.solvers.disassembly import (
    GROUND,
    DisassemblyConfig,
    DisassemblyPlanner,
    PartResult,
    ScrewSearch,
)

_PLANNER: DisassemblyPlanner | None = None  # set in the parent before forking workers


def _plan_task(
    args: tuple[str, tuple[str, ...], dict[str, list[str]], bool, ScrewSearch | None],
) -> PartResult:
    part, obstacles, hints, compliant, screw = args
    assert _PLANNER is not None
    return _PLANNER.plan(part, obstacles, hints, compliant, screw)


def _edge_task(args: tuple[str, Any, tuple[str, ...]]) -> tuple[str, set[str]]:
    part, poses, earlier = args
    assert _PLANNER is not None
    return part, _PLANNER.colliding_obstacles(part, poses, earlier)


class _Runner:
    """Maps tasks inline (jobs=1) or over a forked process pool."""

    def __init__(self, jobs: int) -> None:
        self.jobs = max(1, jobs)
        self.pool = None
        if self.jobs > 1:
            self.pool = mp.get_context("fork").Pool(self.jobs)

    def map(self, fn: Callable, items: Sequence) -> list:
        if self.pool is None or len(items) <= 1:
            return [fn(x) for x in items]
        return self.pool.map(fn, items, chunksize=1)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()


def plan_precedence(
    assembly: Assembly,
    config: DisassemblyConfig | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
) -> PrecedenceGraph:
    """Tiers, edges and disassembly paths of ``assembly`` (Alg. 1).

    Raises :class:`DisassemblyError` naming the parts that can never be removed and the
    parts that block them.
    """
    global _PLANNER
    t0 = time.perf_counter()
    planner = DisassemblyPlanner(assembly, config)
    _PLANNER = planner
    say = progress or (lambda _msg: None)
    runner = _Runner(jobs)
    try:
        remaining = list(assembly.part_ids)
        hints: dict[str, dict[str, list[str]]] = {p: {} for p in remaining}
        screws: dict[str, ScrewSearch] = {}  # a part's last fruitless screw search
        tiers: list[list[str]] = []
        results: dict[str, PartResult] = {}
        tier_seconds: list[float] = []
        compliant_parts: list[str] = []
        while remaining:
            t_tier = time.perf_counter()
            tier, round_results = _round(runner, remaining, hints, screws, compliant=False)
            if not tier and planner.config.compliant:
                say(
                    f"tier {len(tiers)}: no straight escape; compliant search for "
                    f"{len(remaining)} parts"
                )
                tier, round_results = _round(runner, remaining, hints, screws, compliant=True)
                compliant_parts += tier
            if not tier:
                stuck = {
                    p: sorted(
                        {b for bs in round_results[p].blockers.values() for b in bs if b != GROUND}
                    )
                    for p in remaining
                }
                on_ground = [
                    p
                    for p in remaining
                    if any(set(bs) == {GROUND} for bs in round_results[p].blockers.values())
                ]
                raise DisassemblyError(stuck, on_ground)
            for p in tier:
                results[p] = round_results[p]
            tiers.append(tier)
            remaining = [p for p in remaining if p not in tier]
            tier_seconds.append(time.perf_counter() - t_tier)
            say(f"tier {len(tiers) - 1}: {', '.join(tier)} ({tier_seconds[-1]:.2f} s)")
        tiers, split = _split_last_tier(assembly, tiers)
        if split:
            # the resting parts were planned with the floating ones present; they will be
            # inserted before those, so plan their paths among themselves
            resting = tiers[-1]
            tasks = [(p, tuple(q for q in resting if q != p), {}, False, None) for p in resting]
            for p, r in zip(resting, runner.map(_plan_task, tasks), strict=True):
                if r.success:
                    results[p] = r
        t_edges = time.perf_counter()
        raw_edges = _edges(runner, planner, tiers, results)
        edges_seconds = time.perf_counter() - t_edges
    finally:
        runner.close()
        _PLANNER = None
    graph = nx.DiGraph()
    graph.add_nodes_from(assembly.part_ids)
    graph.add_edges_from(raw_edges)
    reduced = nx.transitive_reduction(graph)
    order = {p: i for i, p in enumerate(assembly.part_ids)}
    edges = tuple(sorted(reduced.edges, key=lambda e: (order[e[0]], order[e[1]])))
    stats = {
        "seconds": time.perf_counter() - t0,
        "tier_seconds": tier_seconds,
        "edge_seconds": edges_seconds,
        "jobs": runner.jobs,
        "tiers": len(tiers),
        "edges": len(edges),
        "raw_edges": len(raw_edges),
        "compliant_parts": compliant_parts,
        "parts": {
            p: {
                "method": r.path.method if r.path else None,
                "seconds": r.seconds,
                "directions_tried": r.directions_tried,
                "length_m": r.path.length_m if r.path else None,
            }
            for p, r in results.items()
        },
    }
    return PrecedenceGraph(
        tiers=tuple(tuple(t) for t in tiers),
        edges=edges,
        paths={p: results[p].path for p in assembly.part_ids},  # type: ignore[misc]
        raw_edges=tuple(raw_edges),
        stats=stats,
    )


def _round(
    runner: _Runner,
    remaining: list[str],
    hints: dict[str, dict[str, list[str]]],
    screws: dict[str, ScrewSearch],
    compliant: bool,
) -> tuple[list[str], dict[str, PartResult]]:
    tasks = [
        (p, tuple(q for q in remaining if q != p), hints[p], compliant, screws.get(p))
        for p in remaining
    ]
    out = dict(zip(remaining, runner.map(_plan_task, tasks), strict=True))
    for p, r in out.items():
        hints[p].update(r.blockers)
        if r.screw_search is not None:
            screws[p] = r.screw_search
    return [p for p in remaining if out[p].success], out


def _split_last_tier(assembly: Assembly, tiers: list[list[str]]) -> tuple[list[list[str]], bool]:
    """Floating parts of the last tier are removed before those resting on the ground."""
    last = tiers[-1]
    on_ground = set(assembly.resting_on_ground())
    resting = [p for p in last if p in on_ground]
    floating = [p for p in last if p not in resting]
    if resting and floating:
        return [*tiers[:-1], floating, resting], True
    return tiers, False


def _edges(
    runner: _Runner,
    planner: DisassemblyPlanner,
    tiers: Iterable[Sequence[str]],
    results: dict[str, PartResult],
) -> list[tuple[str, str]]:
    step = planner.config.step_m
    tasks = []
    earlier: list[str] = []
    for tier in tiers:
        for p in tier:
            path = results[p].path
            assert path is not None
            if earlier:
                poses = densify_path(list(path.poses), max_step_m=step, max_step_rad=0.01)
                tasks.append((p, np.stack(poses), tuple(earlier)))
        earlier += list(tier)
    edges = []
    for part, hits in runner.map(_edge_task, tasks):
        edges += [(part, h) for h in sorted(hits)]
    return edges


def paths_through_table(
    assembly: Assembly,
    graph: PrecedenceGraph,
    T_turned_planned: Mat4,
    eps_m: float = DisassemblyConfig.penetration_eps_m,
) -> list[str]:
    """Parts whose disassembly path in ``graph`` (planned for ``assembly``) would go into
    the table (z < 0) with the assembly turned by ``T_turned_planned``.

    Every other path stays valid in the turned assembly: the parts move together, so only
    the table is new. A part already below the table's plane may go no deeper (as in
    the planner's ground test, ``eps_m`` of penetration is allowed). A part that alone
    rests on the table there is not counted: it is the base, the last to be removed, with
    nothing left around it. The lowest point of a posed part is one of its convex hull's
    vertices; rotating paths are checked every 0.05 rad.
    """
    lowest: dict[str, tuple[float, float]] = {}  # part -> (at rest, along its path)
    for part in assembly.part_ids:
        hull = np.asarray(assembly.part(part).mesh.convex_hull.vertices, float)
        z_rest = float((T_turned_planned[2, :3] @ hull.T + T_turned_planned[2, 3]).min())
        path = graph.paths.get(part)
        if path is None:
            lowest[part] = (z_rest, z_rest)
            continue
        poses = np.stack(densify_path(list(path.poses), max_step_m=1.0, max_step_rad=0.05))
        T = np.einsum("ij,kjl->kil", T_turned_planned, poses)
        z = np.einsum("kj,nj->kn", T[:, 2, :3], hull) + T[:, 2, 3][:, None]
        lowest[part] = (z_rest, float(z.min()))
    floor = min(z for z, _ in lowest.values())
    resting = [p for p, (z, _) in lowest.items() if z <= floor + assembly.contact_eps_m]
    return [
        p
        for p, (z_rest, z_path) in lowest.items()
        if z_path < min(z_rest, 0.0) - eps_m and resting != [p]
    ]
