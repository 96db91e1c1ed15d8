"""What the plan asks of each arm over time, sampled at the physics rate.

Joint targets are the plan's piecewise-linear (t, q) rows with their slopes as velocity
feed-forward and a smoothed acceleration; between an arm's motions it stands at its last
row. The gripper follows the planned aperture, except while it grips a part: from the
end of a closing action on a part (the fingers at the part's width) until the start of
the next opening, the fingers squeeze with the rated force (a servo to the planned
aperture would hold nothing); and while it pushes a part home with the closed jaw.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from assemblyopt.geometry import pose_from_json, transform_points
from assemblyopt.plan import assembling_arm


@dataclass
class Grip:
    """One stretch of time during which an arm squeezes a part."""

    role: str
    part: str
    t_start: float
    t_end: float


@dataclass
class ArmReference:
    q: NDArray[np.float64]  # (n_steps, dof)
    qd: NDArray[np.float64]
    #: acceleration, the slope change smoothed over ``accel_window_s``
    qdd: NDArray[np.float64]
    aperture: NDArray[np.float64]  # (n_steps,)
    squeeze: NDArray[np.bool_]  # (n_steps,)
    #: the planned mass (kg) the arm carries: a part it squeezes and lifts (the
    #: assembling arm's grips; a held sub-assembly rests on the table), else 0
    payload_kg: NDArray[np.float64]  # (n_steps,)
    #: where that mass's centre is in the TCP frame (m), by the planned grasp
    payload_com_tcp: NDArray[np.float64]  # (n_steps, 3)


@dataclass
class StepWindow:
    """The span of one sequence step in the plan's time and its events."""

    step: int
    part: str
    t_start: float
    t_end: float
    #: starts of the assembling arm's openings on this part (the last one lets it go)
    releases: list[float] = field(default_factory=list)
    insert_start: float | None = None
    #: the workcell arm that inserts the part ("hold": the roles are exchanged)
    arm: str = "assemble"


@dataclass
class PlanReference:
    dt_s: float
    n_steps: int
    arms: dict[str, ArmReference]
    grips: list[Grip]
    steps: list[StepWindow]

    def t(self, k: int) -> float:
        return k * self.dt_s

    def index(self, t: float) -> int:
        return int(np.clip(round(t / self.dt_s), 0, self.n_steps - 1))

    def gripped(self, t: float) -> set[str]:
        """Parts some arm squeezes at time ``t``."""
        return {g.part for g in self.grips if g.t_start <= t < g.t_end}


def plan_reference(
    plan: dict[str, Any], dt_s: float, tail_s: float = 1.0, accel_window_s: float = 0.04
) -> PlanReference:
    """Sample the plan's trajectories at ``dt_s`` (plus ``tail_s`` at the end)."""
    wc = plan["workcell"]
    trajs = plan["trajectories"]
    duration = max((tr["t"][-1] for tr in trajs), default=0.0)
    n = int(np.ceil((duration + tail_s) / dt_s)) + 1
    times = np.arange(n) * dt_s
    arms: dict[str, ArmReference] = {}
    grips: list[Grip] = []
    # per (arm, part) an arm carries in: the part's planned mass and centre in the TCP frame
    carried: dict[tuple[str, str], tuple[float, NDArray[np.float64]]] = {}
    for st in plan["sequence"]["steps"]:
        grasp = st.get("assembling_grasp")
        if grasp is None or st.get("pre_placed"):
            continue
        mass = plan["assembly"]["parts"][st["part"]]["mass"]
        T_tcp_part = np.linalg.inv(pose_from_json(grasp["T_part_tcp"]))
        com = transform_points(T_tcp_part, [mass["com_m"]])[0]
        carried[(assembling_arm(st), st["part"])] = (float(mass["mass_kg"]), com)
    for role, arm in wc["arms"].items():
        mine = [tr for tr in trajs if tr["arm"] == role]
        home = np.asarray(arm["home_q"], float)
        T = [np.array([-1.0])]
        Q = [home[None, :]]
        A = [np.array([float(mine[0]["aperture_m"][0]) if mine else 0.04])]
        for tr in mine:
            t = np.asarray(tr["t"], float)
            T.append(t)
            Q.append(np.asarray(tr["q"], float).reshape(len(t), -1))
            A.append(np.asarray(tr["aperture_m"], float))
        t_all = np.concatenate(T)
        q_all = np.concatenate(Q)
        a_all = np.concatenate(A)
        # strictly increasing knots (a motion's first row repeats the last one's end)
        keep = np.r_[True, np.diff(t_all) > 1e-9]
        t_all, q_all, a_all = t_all[keep], q_all[keep], a_all[keep]
        q = np.stack([np.interp(times, t_all, q_all[:, j]) for j in range(q_all.shape[1])], 1)
        # (an arm the plan never moves stands at home: one knot, no slope)
        slope = np.diff(q_all, axis=0) / np.diff(t_all)[:, None] if len(t_all) > 1 else 0 * q_all
        seg = np.clip(np.searchsorted(t_all, times, side="right") - 1, 0, len(slope) - 1)
        qd = slope[seg]
        qd[times >= t_all[-1]] = 0.0
        # acceleration: central difference of the velocity over a window (the rows are
        # a spline sampled every few centiseconds: their slopes change in steps)
        w = max(1, round(0.5 * accel_window_s / dt_s))
        qd_pad = np.concatenate([np.repeat(qd[:1], w, 0), qd, np.repeat(qd[-1:], w, 0)])
        qdd = (qd_pad[2 * w :] - qd_pad[: -2 * w]) / (2 * w * dt_s)
        ap = np.interp(times, t_all, a_all)
        squeeze = np.zeros(n, bool)
        start: tuple[float, str] | None = None
        for tr in mine:
            if tr["kind"] != "gripper" or tr["part"] is None:
                continue
            a = tr["aperture_m"]
            if a[-1] < a[0] and start is None:
                # the fingers close as planned (to the part's width), then squeeze
                start = (float(tr["t"][-1]), tr["part"])
            elif a[-1] > a[0] and start is not None:
                grips.append(Grip(role, start[1], start[0], float(tr["t"][0])))
                start = None
        if start is not None:
            grips.append(Grip(role, start[1], start[0], float(times[-1]) + dt_s))
        payload = np.zeros(n)
        com_tcp = np.zeros((n, 3))
        for g in grips:
            if g.role == role:
                span = (times >= g.t_start) & (times < g.t_end)
                squeeze[span] = True
                if (role, g.part) in carried:
                    payload[span], com_tcp[span] = carried[(role, g.part)]
        for tr in mine:  # pushing a part home: the closed jaw is held shut (a part's edge
            if tr["kind"] == "push":  # between the fingertips would pry them open)
                squeeze[(times >= tr["t"][0]) & (times <= tr["t"][-1])] = True
        arms[role] = ArmReference(q, qd, qdd, ap, squeeze, payload, com_tcp)

    steps: dict[int, StepWindow] = {}
    seq = plan["sequence"]["steps"]
    for tr in trajs:
        k = int(tr["step"])
        if k < 0 or k >= len(seq) or seq[k].get("pre_placed"):
            continue
        arm = assembling_arm(seq[k])
        w = steps.setdefault(k, StepWindow(k, seq[k]["part"], tr["t"][0], tr["t"][-1], arm=arm))
        w.t_start = min(w.t_start, tr["t"][0])
        w.t_end = max(w.t_end, tr["t"][-1])
        a = tr["aperture_m"]
        if tr["arm"] == w.arm and tr["kind"] == "gripper" and tr["part"] == w.part and a[-1] > a[0]:
            w.releases.append(float(tr["t"][0]))
        if tr["kind"] == "insert" and tr["part"] == w.part and w.insert_start is None:
            w.insert_start = float(tr["t"][0])
    return PlanReference(
        dt_s=dt_s,
        n_steps=n,
        arms=arms,
        grips=sorted(grips, key=lambda g: g.t_start),
        steps=[steps[k] for k in sorted(steps)],
    )
