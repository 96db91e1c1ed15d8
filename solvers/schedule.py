"""Both arms at once: the sequential trajectories of a plan re-timed so that motions that
do not depend on each other overlap (issue: "both arms move at once").

The motion planner plans one arm at a time with the other standing still; this pass keeps
every path and its timing and only moves start times earlier, in the plan's order:

- an arm's motions keep their order and do not overlap (each starts where the last ended);
  plan.json lists the trajectories of both arms in the order they start;
- the events that change what supports the assembly (a gripper closing on or opening from
  a part that is not waiting on the fixture) keep their order across both arms and do not
  overlap one another, so the assembly passes through the same states as in the
  sequential plan, in the same order (the stability report still holds);
- an insertion is one of those events, and it has the cell to itself: nothing of the
  other arm runs during it (the holding arm holds still; an executor may take longer
  than planned to insert). A motion of the other arm listed after it may still run
  before it, if it ends before the insertion starts (the holding arm moving up to its
  next hold while the part is carried in);
- where a motion would now run beside a motion of the other arm, or beside the other arm
  standing elsewhere than where it was planned against, both arms and the parts they carry
  are checked against each other at the union of the two arms' checking times (≤ the
  validator's joint and TCP steps), with the workcell's buffers, until the other arm has
  done everything the sequential plan had it do first (from then on both stand or move
  as planned against). A start that collides is moved later, so that the configuration
  that met the other arm comes only once the other arm's trajectory there (or, where it
  stood, its next one) has ended; a few times at most, then to where the sequential plan
  had it relative to the other arm (valid as planned).

The result is deterministic: no time limit, no randomness.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any

import coal
import numpy as np
from numpy.typing import NDArray

from assemblyopt.collision import BodyGroup, CollisionChecker
from assemblyopt.geometry import Mat4
from assemblyopt.plan import INSERTING, MOVING_A_PART, Trajectory
from assemblyopt.workcell import Workcell, other_arm

__all__ = ["ScheduleConfig", "concurrent_schedule"]

_EPS_S = 1e-9


@dataclass(frozen=True)
class ScheduleConfig:
    """Re-timing settings."""

    #: overlap independent motions of the two arms (False: the sequential plan)
    concurrent: bool = True
    #: colliding starts tried per trajectory before it waits as in the sequential plan
    max_tries: int = 4
    #: checking resolution (the validator's)
    max_joint_step_rad: float = 0.02
    max_tcp_step_m: float = 0.005


@dataclass
class _Timed:
    """One trajectory's checking samples (relative times, q, aperture) and role flags."""

    traj: Trajectory
    rel_t: NDArray[np.float64]
    q: NDArray[np.float64]
    ap: NDArray[np.float64]
    #: changes what supports the assembly (ordered across both arms)
    event: bool
    #: has the cell to itself (an insertion)
    exclusive: bool
    #: the part it moves with its arm and where it is in the TCP frame
    carried: tuple[str, Mat4] | None
    start: float = 0.0

    @property
    def end(self) -> float:
        return self.start + self.traj.duration_s


def _samples(robot: Any, tr: Trajectory, cfg: ScheduleConfig) -> tuple[NDArray, NDArray, NDArray]:
    """Times (from the trajectory's start), q and aperture at the checking resolution."""
    t, q, ap = tr.t - tr.t[0], tr.q, tr.aperture_m
    if len(t) < 2:
        return t.copy(), q.copy(), ap.copy()
    tcp = np.array([robot.fk(x)[:3, 3] for x in q])
    dq = np.abs(np.diff(q, axis=0)).max(axis=1)
    dp = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
    da = np.abs(np.diff(ap))
    # (rows a few centimetres apart: the TCP's chord is within the step; 2x for its arc)
    n = np.maximum(
        1,
        np.ceil(
            np.maximum.reduce([dq / cfg.max_joint_step_rad, 2 * dp / cfg.max_tcp_step_m, da / 1e-3])
        ).astype(int),
    )
    rel, Q, A = [t[:1]], [q[:1]], [ap[:1]]
    for i, m in enumerate(n):
        s = np.arange(1, m + 1) / m
        rel.append(t[i] + s * (t[i + 1] - t[i]))
        Q.append(q[i] + s[:, None] * (q[i + 1] - q[i]))
        A.append(ap[i] + s * (ap[i + 1] - ap[i]))
    return np.concatenate(rel), np.concatenate(Q), np.concatenate(A)


def _classify(trajectories: list[Trajectory], pre_placed: set[str]) -> list[tuple[bool, bool]]:
    """(event, exclusive) per trajectory: see the module docstring."""
    out = []
    picked: set[str] = set()
    for tr in trajectories:
        event = False
        if tr.kind == "gripper" and tr.part is not None:
            closing = tr.aperture_m[-1] < tr.aperture_m[0]
            pickup = (
                closing
                and tr.part not in picked
                and tr.part not in tr.assembled
                and tr.part not in pre_placed
            )
            picked.add(tr.part)
            event = not pickup
        exclusive = tr.kind in INSERTING
        out.append((event or exclusive, exclusive))
    return out


class _Pairs:
    """The two arms (and what they carry) against each other at sampled instants."""

    def __init__(self, workcell: Workcell, part_geoms: dict[str, coal.CollisionGeometry]):
        self.checker = CollisionChecker(workcell.buffers_m)
        self.robots = {r: workcell.robot(r) for r in ("assemble", "hold")}
        self.groups = {r: self.checker.robot_group(rb) for r, rb in self.robots.items()}
        self.part_groups = {p: BodyGroup.of_class("part", {p: g}) for p, g in part_geoms.items()}
        self.checks = 0

    def first_colliding(
        self, confs: list[dict[str, tuple[NDArray, float, tuple[str, Mat4] | None]]]
    ) -> int:
        """Index of the first of ``confs`` (each role: q, aperture, carried) at which the
        arms (and carried parts) come closer than their buffers, or -1. The arms' broad
        phase runs for chunks of instants at once (8, 16, 32, ...: little is wasted when
        an early one hits); the narrow phase, instant by instant in order, up to the
        first hit."""
        start, size = 0, 8
        while start < len(confs):
            k = self._first_in_chunk(confs[start : start + size])
            if k >= 0:
                return start + k
            start, size = start + size, min(2 * size, 256)
        return -1

    def _first_in_chunk(
        self, confs: list[dict[str, tuple[NDArray, float, tuple[str, Mat4] | None]]]
    ) -> int:
        c = self.checker
        A, B = self.groups["assemble"], self.groups["hold"]
        P = {
            role: self.robots[role].geometry_placements_many(
                np.array([x[role][0] for x in confs]), np.array([x[role][1] for x in confs])
            )
            for role in ("assemble", "hold")
        }
        table = c.pair_table(A, B)
        lo_a, hi_a = A.world_aabbs(P["assemble"])
        lo_b, hi_b = B.world_aabbs(P["hold"])
        near = table.overlapping(lo_a, hi_a, lo_b, hi_b)  # (instants, bodies of A, of B)
        near_any = near.any(axis=(1, 2))
        for k, conf in enumerate(confs):
            self.checks += 1
            P_a, P_b = P["assemble"][k], P["hold"][k]
            if near_any[k] and c.narrow_phase(table, P_a, P_b, near[k], first_only=True):
                return k
            carried = {}
            for role, (q, _, held) in conf.items():
                if held is not None:
                    T = self.robots[role].fk(q) @ held[1]
                    carried[role] = (self.part_groups[held[0]], T[None])
            if "assemble" in carried:
                G, T = carried["assemble"]
                if c.group_vs_group(G, T, B, P_b, first_only=True):
                    return k
            if "hold" in carried:
                G, T = carried["hold"]
                if c.group_vs_group(G, T, A, P_a, first_only=True):
                    return k
                if "assemble" in carried:
                    G2, T2 = carried["assemble"]
                    if c.group_vs_group(G, T, G2, T2, first_only=True):
                        return k
        return -1


class _ArmPlan:
    """One arm's trajectories as scheduled so far."""

    def __init__(self, q0: NDArray, ap0: float) -> None:
        self.runs: list[_Timed] = []
        self.starts: list[float] = []
        self.q0, self.ap0 = q0, ap0

    def add(self, x: _Timed) -> None:
        self.runs.append(x)
        self.starts.append(x.start)

    @property
    def free_at(self) -> float:
        return self.runs[-1].end if self.runs else -np.inf

    def clear_of_exclusive(self, s: float, duration_s: float) -> float:
        """The earliest start from ``s`` of a trajectory lasting ``duration_s`` that does
        not overlap any of this arm's insertions."""
        moved = True
        while moved:
            moved = False
            for y in self.runs:
                if y.exclusive and y.start < s + duration_s - _EPS_S and s < y.end - _EPS_S:
                    s, moved = y.end, True
        return s

    def at(self, tau: float) -> tuple[NDArray, float, tuple[str, Mat4] | None, int]:
        """(q, aperture, carried, index of the last run started by ``tau`` or -1)."""
        i = bisect.bisect_right(self.starts, tau + _EPS_S) - 1
        if i < 0:
            return self.q0, self.ap0, None, -1
        x = self.runs[i]
        rel = tau - x.start
        carried = x.carried if x.traj.kind == "transfer" or rel < x.traj.duration_s else None
        if rel >= x.rel_t[-1]:
            return x.q[-1], float(x.ap[-1]), carried, i
        j = int(np.clip(np.searchsorted(x.rel_t, rel, side="right") - 1, 0, len(x.rel_t) - 2))
        s = (rel - x.rel_t[j]) / max(x.rel_t[j + 1] - x.rel_t[j], 1e-12)
        q = x.q[j] + s * (x.q[j + 1] - x.q[j])
        return q, float(x.ap[j] + s * (x.ap[j + 1] - x.ap[j])), carried, i

    def times_in(self, t0: float, t1: float) -> list[float]:
        """This arm's checking instants strictly between ``t0`` and ``t1``."""
        out: list[float] = []
        i0 = max(0, bisect.bisect_right(self.starts, t0) - 1)
        for x in self.runs[i0:]:
            if x.start >= t1:
                break
            ts = x.start + x.rel_t
            out += ts[(ts > t0 + _EPS_S) & (ts < t1 - _EPS_S)].tolist()
        return out


def concurrent_schedule(
    trajectories: list[Trajectory],
    workcell: Workcell,
    part_geoms: dict[str, coal.CollisionGeometry],
    pre_placed: list[str] | tuple[str, ...] = (),
    config: ScheduleConfig | None = None,
) -> tuple[list[Trajectory], dict[str, Any]]:
    """The trajectories re-timed (see the module docstring) and the schedule's stats:
    robot time before and after (s), overlapping trajectories, pair checks.

    ``trajectories`` must be sequential (one arm moving at a time, in execution order)
    and carry the pose of what they move (``Trajectory.T_tcp_carried``)."""
    cfg = config or ScheduleConfig()
    sequential_s = max((tr.t[-1] for tr in trajectories), default=0.0)
    stats: dict[str, Any] = {
        "concurrent": cfg.concurrent,
        "robot_time_sequential_s": round(float(sequential_s), 3),
    }
    if not cfg.concurrent or not trajectories:
        stats["robot_time_s"] = stats["robot_time_sequential_s"]
        return trajectories, stats
    pairs = _Pairs(workcell, part_geoms)
    flags = _classify(trajectories, set(pre_placed))
    arms = {
        r: _ArmPlan(
            workcell.robot(r).rest_q,
            next((float(tr.aperture_m[0]) for tr in trajectories if tr.arm == r), 0.04),
        )
        for r in ("assemble", "hold")
    }
    timed: list[_Timed] = []
    last_event_end = -np.inf
    moved_earlier = waited = 0
    for tr, (event, exclusive) in zip(trajectories, flags, strict=True):
        rel_t, q, ap = _samples(workcell.robot(tr.arm), tr, cfg)
        carried = None
        if tr.kind in MOVING_A_PART and tr.part is not None and tr.T_tcp_carried is not None:
            carried = (tr.part, tr.T_tcp_carried)
        x = _Timed(tr, rel_t, q, ap, event, exclusive, carried)
        me = arms[tr.arm]
        other_role = other_arm(tr.arm)
        other = arms[other_role]
        s_min = max(me.free_at, 0.0)
        if event:
            s_min = max(s_min, last_event_end)
        # where the sequential plan has it relative to the other arm: valid as planned
        s_seq = max(s_min, other.free_at)
        if exclusive:
            s_min = s_seq
        s = other.clear_of_exclusive(s_min, tr.duration_s)
        tries = 0
        while s < s_seq - _EPS_S:
            hit = _first_hit(x, s, other, other_role, pairs)
            if hit is None:
                break
            tries += 1
            # reach the configuration that met the other arm only once the other arm's
            # trajectory there (or, standing, its next one) has ended
            j = other.at(hit)[3]
            ends = [y.end for y in other.runs[max(j, 0) :] if y.end > hit + _EPS_S]
            late = s + max(min(ends) - hit, 1e-3) if ends else s_seq
            s = other.clear_of_exclusive(late, tr.duration_s) if tries < cfg.max_tries else s_seq
        s = min(s, s_seq)
        x.start = s
        if s < tr.t[0] - _EPS_S:
            moved_earlier += 1
        if tries:
            waited += 1
        me.add(x)
        timed.append(x)
        if event:
            last_event_end = max(last_event_end, x.end)
    # the assembled parts at each start (a part arrives when its last insertion ends)
    arrival: dict[str, float] = {}
    for x in timed:
        if x.traj.kind in INSERTING and x.traj.part is not None:
            arrival[x.traj.part] = x.end
    out = []
    for x in sorted(timed, key=lambda y: y.start):  # (stable: ties keep the plan's order)
        now = {p for p, t_end in arrival.items() if t_end <= x.start + _EPS_S}
        assembled = tuple(sorted(set(pre_placed) | now))
        out.append(x.traj.shifted(x.start, assembled))
    overlapping = sum(
        1
        for x in timed
        for y in arms[other_arm(x.traj.arm)].runs
        if y.start < x.end - _EPS_S and x.start < y.end - _EPS_S and x.traj.duration_s > 0
    )
    stats.update(
        {
            "robot_time_s": round(max(x.end for x in timed), 3),
            "trajectories_started_earlier": moved_earlier,
            "trajectories_that_waited": waited,
            "overlapping_pairs": overlapping // 2,
            "pair_checks": pairs.checks,
        }
    )
    return out, stats


def _first_hit(
    x: _Timed, s: float, other: _ArmPlan, other_role: str, pairs: _Pairs
) -> float | None:
    """The first instant at which ``x`` started at ``s`` (and its arm standing where it
    ends, after it) meets the other arm as scheduled so far, or what it carries; None if
    none. Once the other arm has done all it was scheduled to do, both stand or move as
    the sequential plan had them: nothing is checked from then on."""
    settled = other.free_at
    if settled <= s + _EPS_S:
        return None
    own = s + x.rel_t
    times = sorted(set(own[own <= settled + _EPS_S].tolist()) | set(other.times_in(s, settled)))
    last = max(len(x.rel_t) - 2, 0)
    confs = []
    for tau in times:
        rel = tau - s
        if len(x.rel_t) > 1 and rel < x.rel_t[-1]:
            j = int(np.clip(np.searchsorted(x.rel_t, rel, side="right") - 1, 0, last))
            w = float(np.clip((rel - x.rel_t[j]) / max(x.rel_t[j + 1] - x.rel_t[j], 1e-12), 0, 1))
            q = x.q[j] + w * (x.q[j + 1] - x.q[j])
            ap = float(x.ap[j] + w * (x.ap[j + 1] - x.ap[j]))
        else:
            q, ap = x.q[-1], float(x.ap[-1])
        carried = x.carried if (x.traj.kind == "transfer" or rel < x.traj.duration_s) else None
        q_o, ap_o, carried_o, _ = other.at(tau)
        confs.append({x.traj.arm: (q, ap, carried), other_role: (q_o, ap_o, carried_o)})
    k = pairs.first_colliding(confs)
    return None if k < 0 else times[k]
