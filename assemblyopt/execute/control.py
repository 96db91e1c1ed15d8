"""The insertion controller of the execution layer: impedance in the path frame, the
leaky policy-level action integrator, and failure detection (the method's App. D.4, E.2).

- :func:`path_impedance`: task-space stiffness lower along the insertion path than
  across it (the method: 800, 800, 400 N/m), damping ``2√K``, as world 6×6 matrices for
  :meth:`~assemblyopt.execute.backend.RobotBackend.command_impedance`;
- :class:`LeakyActionIntegrator`: the policy's increments summed into a target that
  cannot run away from the hand: ``target ← clip(target + increment, tcp ± band)``,
  the band in the path frame (the method: ±1, ±1, ±2 cm);
- :class:`FailureMonitor`: a try has failed when it stops making progress along the
  path over a window (stagnation), when a joint strays from the planned configuration,
  or when its time is up.
- :func:`impedance_energy`: kinetic plus spring energy of a free body under the law (the
  test that the law is passive).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from assemblyopt.formulations.insertion import PathFrame


@dataclass(frozen=True)
class ImpedanceGains:
    """Stiffness in the path frame: translation across (x, y) and along (z) the path
    (N/m), rotation (N·m/rad); damping ``2·√K`` (critical for a unit mass). The defaults
    are the method's real-robot ones."""

    across_n_m: float = 800.0
    along_n_m: float = 400.0
    rotation_nm_rad: float = 30.0
    force_limit_n: float = 100.0
    torque_limit_nm: float = 10.0


def path_impedance(
    frame: PathFrame, gains: ImpedanceGains
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(stiffness, damping) as world 6×6 matrices for the path-centric ``frame``
    (``frame.R_frame_world`` maps world vectors into it; the path runs along its −z)."""
    k = np.array([gains.across_n_m, gains.across_n_m, gains.along_n_m])
    R = frame.R_frame_world.T  # columns: the frame's axes in the world
    K = np.zeros((6, 6))
    D = np.zeros((6, 6))
    K[:3, :3] = R @ np.diag(k) @ R.T
    D[:3, :3] = R @ np.diag(2.0 * np.sqrt(k)) @ R.T
    K[3:, 3:] = gains.rotation_nm_rad * np.eye(3)
    D[3:, 3:] = 2.0 * np.sqrt(gains.rotation_nm_rad) * np.eye(3)
    return K, D


@dataclass
class LeakyActionIntegrator:
    """``target ← clip(target + increment, tcp − band, tcp + band)`` with the band in the
    (unscaled, rotated) path frame: the target integrates the policy's increments but
    stays within ``band_m`` of where the hand is, so a blocked hand does not wind the
    target (and the force) up. A zero increment leaves the target where it is."""

    frame: PathFrame
    band_m: tuple[float, float, float] = (0.01, 0.01, 0.02)
    target_m: NDArray[np.float64] | None = None

    def reset(self, tcp_m: NDArray) -> None:
        self.target_m = np.asarray(tcp_m, float).copy()

    def update(self, tcp_m: NDArray, increment_m: NDArray) -> NDArray[np.float64]:
        """The new target (world, m) for the hand at ``tcp_m`` after ``increment_m``."""
        tcp = np.asarray(tcp_m, float)
        if self.target_m is None:
            self.reset(tcp)
        assert self.target_m is not None
        R = self.frame.R_frame_world
        rel = R @ (self.target_m + np.asarray(increment_m, float) - tcp)
        band = np.asarray(self.band_m, float)
        self.target_m = tcp + R.T @ np.clip(rel, -band, band)
        return self.target_m.copy()


@dataclass(frozen=True)
class FailureRules:
    """How a try ends (the method's thresholds where it states them: 3 mm, 10 s).

    Success: the hand within ``at_goal_m`` of the goal along the path, or seated within
    ``success_along_m`` of it (the hand has stopped there: less than ``seated_m`` along
    the path over ``seated_window_s``; a part a little off in the hand bottoms out before
    the hand reaches the goal). Failure: stagnation (less than ``progress_m`` over
    ``window_s`` farther out), a joint ``joint_deviation_rad`` off the planned
    configuration, or ``try_timeout_s`` gone."""

    window_s: float = 1.5
    progress_m: float = 0.001
    joint_deviation_rad: float = 0.35
    try_timeout_s: float = 10.0
    success_along_m: float = 0.003
    at_goal_m: float = 0.0005
    seated_window_s: float = 0.3
    seated_m: float = 0.0002


class FailureMonitor:
    """Feeds on (time, distance left to the goal along the path, joint vector) at the
    policy rate; says how the try ended, ``("success" | "failure", reason)``, or None
    while it goes on (see :class:`FailureRules`)."""

    def __init__(self, rules: FailureRules, rate_hz: float):
        self.rules = rules
        self._window = max(2, round(rules.window_s * rate_hz))
        self._seated = max(2, round(rules.seated_window_s * rate_hz))
        self._left: deque[float] = deque(maxlen=self._window)
        self._t0: float | None = None

    def reset(self) -> None:
        self._left.clear()
        self._t0 = None

    def update(
        self, t_s: float, left_m: float, q: NDArray, q_expected: NDArray
    ) -> tuple[str, str] | None:
        r = self.rules
        if self._t0 is None:
            self._t0 = t_s
        self._left.append(left_m)
        mm = 1000 * left_m
        if left_m < r.at_goal_m:
            return "success", f"{mm:.1f} mm from the goal along the path"
        if len(self._left) >= self._seated and left_m < r.success_along_m:
            recent = list(self._left)[-self._seated :]
            if max(recent) - min(recent) < r.seated_m:
                return "success", f"seated {mm:.1f} mm from the goal along the path"
        dev = np.abs(np.asarray(q, float) - np.asarray(q_expected, float))
        if dev.max() > r.joint_deviation_rad:
            j = int(np.argmax(dev))
            return "failure", f"joint {j + 1} is {np.rad2deg(dev[j]):.0f} deg off the plan"
        if len(self._left) == self._window:
            gained = self._left[0] - min(self._left)
            if gained < r.progress_m:
                return "failure", (
                    f"stagnation: {1000 * gained:.1f} mm along the path in the last "
                    f"{r.window_s:g} s, {mm:.1f} mm to go"
                )
        if t_s - self._t0 >= r.try_timeout_s:
            return "failure", f"time out after {r.try_timeout_s:g} s, {mm:.1f} mm to go"
        return None


def impedance_energy(mass_kg: float, stiffness: NDArray, e_m: NDArray, v_m_s: NDArray) -> float:
    """Kinetic plus spring energy (J) of a point mass at error ``e_m`` from its target
    moving at ``v_m_s`` under translational stiffness ``stiffness`` (3×3)."""
    e = np.asarray(e_m, float)
    v = np.asarray(v_m_s, float)
    return float(0.5 * mass_kg * v @ v + 0.5 * e @ np.asarray(stiffness, float) @ e)
