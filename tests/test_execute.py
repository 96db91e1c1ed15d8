"""The execution layer: the integrator, the impedance law, failure detection, advisors,
the executor in simulation, and the recording backend's replay.

The impedance law is checked for passivity on an arm in free space (its energy, kinetic
plus the spring's, computed here from MuJoCo's mass matrix, never grows); the image
advisor against the oracle on frames rendered here; the HTTP advisor against a local
server started by the test; a recorded run against its replay in a fresh simulation.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import ClassVar

import mujoco
import numpy as np
import pytest

from assemblyopt.cli import main
from assemblyopt.errors import ConfigError
from assemblyopt.execute.advisor import (
    ACTIONS,
    AdviceContext,
    HttpAdvisor,
    ImageAdvisor,
    OracleAdvisor,
    lateral_moves,
    make_advisor,
    parse_advice,
)
from assemblyopt.execute.backend import CameraImage, ImpedanceTarget, MujocoBackend
from assemblyopt.execute.control import (
    FailureMonitor,
    FailureRules,
    ImpedanceGains,
    LeakyActionIntegrator,
    path_impedance,
)
from assemblyopt.formulations.insertion import PathFrame, insertion_tasks
from assemblyopt.geometry import make_pose

FRAME = PathFrame.along(np.array([0.1, 0.0, 0.3]), np.array([0.1, 0.02, 0.28]))


def test_leaky_integrator_holds_with_a_zero_policy_and_saturates_at_its_band():
    integ = LeakyActionIntegrator(FRAME, band_m=(0.01, 0.01, 0.02))
    tcp = np.array([0.1, 0.0, 0.3])
    integ.reset(tcp)
    for _ in range(50):
        assert np.array_equal(integ.update(tcp, np.zeros(3)), tcp)
    step = FRAME.R_frame_world.T @ np.array([0.001, -0.001, 0.001])  # +x, -y, +z of the frame
    for _ in range(100):
        target = integ.update(tcp, step)
    rel = FRAME.R_frame_world @ (target - tcp)
    np.testing.assert_allclose(rel, [0.01, -0.01, 0.02], atol=1e-12)


def test_path_impedance_is_softer_along_the_path_and_critically_damped():
    K, D = path_impedance(FRAME, ImpedanceGains())
    along = FRAME.R_frame_world.T @ np.array([0.0, 0.0, 1.0])
    across = FRAME.R_frame_world.T @ np.array([1.0, 0.0, 0.0])
    assert along @ K[:3, :3] @ along == pytest.approx(400.0)
    assert across @ K[:3, :3] @ across == pytest.approx(800.0)
    assert along @ D[:3, :3] @ along == pytest.approx(2 * np.sqrt(400.0))
    np.testing.assert_allclose(K[:3, :3], K[:3, :3].T, atol=1e-9)


def test_failure_monitor_says_seated_stagnant_deviated_and_timed_out():
    rules = FailureRules(window_s=1.0, try_timeout_s=5.0)
    q = np.zeros(7)
    m = FailureMonitor(rules, 30.0)
    end = None
    for k in range(200):  # stuck 8 mm short
        end = m.update(k / 30, 0.008, q, q)
        if end:
            break
    assert end[0] == "failure" and "stagnation" in end[1] and k == 29
    m.reset()
    for k in range(200):  # seated 2 mm short (a part a little off in the hand)
        end = m.update(k / 30, max(0.002, 0.01 - 0.001 * k), q, q)
        if end:
            break
    assert end[0] == "success" and "seated" in end[1]
    m.reset()
    assert m.update(0.0, 0.01, q + np.r_[0.5, np.zeros(6)], q)[0] == "failure"
    m = FailureMonitor(FailureRules(window_s=100.0, try_timeout_s=1.0), 30.0)
    for k in range(40):  # slow but steady: only the clock stops it
        end = m.update(k / 30, 0.03 - 1e-4 * k, q, q)
        if end:
            break
    assert end[0] == "failure" and "time out" in end[1]


@pytest.fixture(scope="module")
def arm_scene(dual_panda):
    from assemblyopt.sim.scene import PhysicsConfig, build_scene

    robots = {"assemble": dual_panda.robot("assemble")}
    return build_scene(robots, None, {}, [], None, PhysicsConfig())


def test_cartesian_impedance_is_passive_on_an_arm_in_free_space(arm_scene):
    """From a 3 cm, 0.1 rad error the energy (kinetic ½q̇ᵀMq̇ plus the springs'
    ½eᵀKe) falls and never grows by more than integration error; the arm ends at the
    target."""
    scene = arm_scene
    data = scene.new_data()
    arm = scene.arms["assemble"]
    data.qpos[arm.qpos] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]
    mujoco.mj_forward(scene.model, data)
    b = MujocoBackend(scene, data, null_stiffness_nm_rad=0.0)
    T0 = b.tcp_pose("assemble")
    R = T0[:3, :3] @ mujoco_rot(0.1)
    target = make_pose(R, T0[:3, 3] + [0.02, -0.015, 0.015])
    K, D = path_impedance(FRAME, ImpedanceGains())
    b.command_impedance("assemble", ImpedanceTarget(target, K, D))
    M = np.zeros((scene.model.nv, scene.model.nv))
    energy = []
    for _ in range(1500):
        b.tick()
        T = b.tcp_pose("assemble")
        e = np.r_[target[:3, 3] - T[:3, 3], rotvec(target[:3, :3] @ T[:3, :3].T)]
        mujoco.mj_fullM(scene.model, data, M)
        qd = data.qvel
        energy.append(0.5 * qd @ M @ qd + 0.5 * e @ K @ e)
    energy = np.array(energy)
    # explicit torques at 500 Hz: energy may rise by integration error while the arm
    # starts (no damping at rest), a hundredth of a percent, never more
    assert np.all(np.diff(energy) <= 1e-4 * energy[0]), np.diff(energy).max()
    assert energy.max() <= energy[0] * (1 + 1e-4)
    assert energy[-1] < 0.01 * energy[0]
    np.testing.assert_allclose(b.tcp_pose("assemble")[:3, 3], target[:3, 3], atol=2e-3)


def mujoco_rot(angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix()


def rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def test_parse_advice_accepts_the_contract_and_rejects_the_rest():
    a = parse_advice(
        'Sure. ```json\n{"action": "Left", "reason": "the peg is right of the hole"}\n```'
    )
    assert (a.action, a.valid) == ("left", True) and "peg" in a.reason
    for bad, why in [
        ("I would move it left.", "no JSON"),
        ('{"action": "left", "reason": }', "malformed"),
        ('{"action": "forward", "reason": "x"}', "not one of"),
        ('{"action": "up", "reason": 3}', "reason"),
        ("[1, 2]", "no JSON"),
    ]:
        r = parse_advice(bad)
        assert r.action == "hold" and not r.valid and why in r.reason, (bad, r)
    assert set(ACTIONS) == {"up", "down", "left", "right", "hold"}
    with pytest.raises(ConfigError, match="unknown advisor"):
        make_advisor("gpt")


class _Chat(BaseHTTPRequestHandler):
    answers: ClassVar[list[tuple[float, int, str]]] = []
    bodies: ClassVar[list[dict]] = []

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        _Chat.bodies.append(body)
        delay, code, content = _Chat.answers.pop(0)
        time.sleep(delay)
        reply = {"choices": [{"message": {"role": "assistant", "content": content}}]}
        data = json.dumps(reply).encode()
        try:
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def log_message(self, *args) -> None:
        pass


def test_http_advisor_against_a_local_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Chat)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        advisor = HttpAdvisor(url, model="test-vlm", timeout_s=0.5)
        frames = [
            CameraImage(
                np.full((8, 8, 3), k, np.uint8),
                np.ones((8, 8), np.float32),
                np.eye(3),
                np.eye(4),
                k,
            )
            for k in range(12)
        ]
        ctx = AdviceContext(frames, np.array([0.0, 0.0, -1.0]))
        _Chat.answers = [
            (0.0, 200, '{"action": "up", "reason": "the part is below the hole"}'),
            (0.0, 200, "move it up a bit"),
            (1.5, 200, '{"action": "up", "reason": "late"}'),
            (0.0, 500, ""),
        ]
        ok = advisor.advise(ctx)
        assert (ok.action, ok.valid, ok.advisor) == ("up", True, "http")
        sent = _Chat.bodies[0]
        assert sent["model"] == "test-vlm"
        content = sent["messages"][0]["content"]
        assert content[0]["type"] == "text" and "JSON" in content[0]["text"]
        images = [c for c in content if c["type"] == "image_url"]
        assert len(images) == 10 and images[0]["image_url"]["url"].startswith(
            "data:image/png;base64,"
        )
        bad = advisor.advise(ctx)
        assert bad.action == "hold" and not bad.valid and "no JSON" in bad.reason
        late = advisor.advise(ctx)
        assert late.action == "hold" and not late.valid and "within 0.5 s" in late.reason
        err = advisor.advise(ctx)
        assert err.action == "hold" and not err.valid and "HTTP 500" in err.reason
    finally:
        server.shutdown()
    with pytest.raises(ConfigError, match="not an http"):
        HttpAdvisor("ftp://x")


def _render_or_skip(backend, role):
    try:
        return backend.camera_image(role)
    except ConfigError as err:
        pytest.skip(f"no offscreen rendering here: {err.problem}")


def test_image_advisor_agrees_with_the_oracle_on_misaligned_frames(planned: Path):
    """Frames rendered here: for each insertion of peg_beam, the arm along its planned
    insertion (50–90 % of the way), the part off in the hand by 1.5–3 mm along one of the
    camera's four lateral directions (and up to 0.5 mm across it). The image advisor,
    which sees only the images and its own rendering of the plan, must agree with the
    oracle on at least 90 % of them."""
    from assemblyopt.execute.run import ExecuteConfig, simulated_workcell
    from assemblyopt.plan import PlanFolder
    from assemblyopt.sim.run import Randomisation

    folder = PlanFolder.load(planned)
    trial, backend, world, _ = simulated_workcell(
        folder, ExecuteConfig(advisor="image", randomisation=Randomisation(0.0)), 0
    )
    sc, d, m = trial.scene, backend.data, backend.model
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "assemble/wrist")
    rng = np.random.default_rng(2)
    agree = n = 0
    for task in insertion_tasks(folder.plan):
        if not task.assembled or task.step < 2:
            continue
        trs = [
            tr
            for tr in folder.plan["trajectories"]
            if tr["step"] == task.step and tr["kind"] == "insert"
        ]
        k0, k1 = world.ref.index(trs[0]["t"][0]), world.ref.index(trs[0]["t"][-1])
        path = task.path_tcp_m[0] - task.path_tcp_m[-1]
        for i in range(12):
            k = k0 + int(rng.uniform(0.5, 0.9) * (k1 - k0))
            for r, arm in sc.arms.items():
                d.qpos[arm.qpos] = world.ref.arms[r].q[k]
            for p in task.assembled:
                sc.set_part_pose(d, p, task.T_world_goal[p])
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            moves = lateral_moves(d.cam_xmat[cam].reshape(3, 3), path)
            name = list(moves)[i % len(moves)]
            perp = np.cross(moves[name], path / np.linalg.norm(path))
            fix = (rng.uniform(1.5, 3.0) * moves[name] + rng.uniform(-0.5, 0.5) * perp) * 1e-3
            T_part = sc.tcp_pose(d, "assemble") @ np.linalg.inv(task.T_part_tcp)
            T_part[:3, 3] -= fix  # the part sits off in the hand; ``fix`` puts it right
            sc.set_part_pose(d, task.part, T_part)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            img = _render_or_skip(backend, "assemble")
            ctx = AdviceContext(
                [img],
                path,
                [world.expected_view(task, img)],
                sc.parts[task.part].rgb,
                [sc.parts[p].rgb for p in task.assembled],
                fix,
            )
            oracle = OracleAdvisor().advise(ctx)
            assert oracle.action == name  # the test set's own answer
            agree += ImageAdvisor().advise(ctx).action == oracle.action
            n += 1
    assert n >= 24 and agree >= 0.9 * n, (agree, n)


def test_a_recorded_run_replays_to_the_same_end_and_the_record_is_complete(
    planned: Path, tmp_path: Path
):
    """A run with the policy controller (an untrained policy: its residual, drawn from its
    Gaussian, dithers about the planned line), two tries, ±3 mm placement noise,
    recorded; its replay in a fresh simulation ends with every part where the run left
    it."""
    from assemblyopt.execute.run import ExecuteConfig, replay_check, run_once
    from assemblyopt.sim.insertion import InsertionEnvConfig
    from assemblyopt.sim.learn import InsertionPolicy

    pol = tmp_path / "untrained.pt"
    InsertionPolicy.untrained(InsertionEnvConfig()).save(pol)
    config = ExecuteConfig(controller="policy", policy_path=str(pol), tries=2)
    rec = tmp_path / "commands.jsonl.gz"
    run = run_once(planned, config, 0, rec)
    steps = run["steps"]
    assert [s["mode"] for s in steps] == ["placement"] + ["policy"] * (len(steps) - 1)
    for s in steps[1:]:
        assert 1 <= len(s["tries"]) <= 2
        assert s["without_intervention"] == (not s["intervention"])
        if s["intervention"]:
            assert s["intervention_reason"]
        assert s["placed"] is not None and s["position_error_mm"] is not None
    check = replay_check(planned, rec)
    assert check["same"], check
    assert check["ticks"] == round(run["simulated_s"] * 500)


def test_execute_cli_refuses_bad_input_in_one_line(planned: Path, capsys):
    assert main(["execute", str(planned), "--backend", "robot"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown backend" in err[0]
    assert main(["execute", str(planned), "--controller", "policy:/nonexistent.pt"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no policy file" in err[0]
    assert main(["simulate", str(planned), "--controller", "policy:/nonexistent.pt"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no policy file" in err[0]  # simulate hands a policy to execute
    assert main(["execute", str(planned), "--replay", str(planned / "plan.json")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a command recording" in err[0]
    from assemblyopt.execute.run import ExecuteConfig

    with pytest.raises(ConfigError, match=r"unknown policy actions 'median'.*sample, mean"):
        ExecuteConfig(controller="policy", policy_actions="median")


def test_kept_runs_are_taken_again_and_only_the_missing_runs_are_run(tmp_path, monkeypatch):
    """``execute_plan(keep_runs=)``: the bookkeeping of resumable runs (a stub stands in
    for the simulation of a run)."""
    import assemblyopt.execute.run as ex

    (tmp_path / "plan.json").write_text(json.dumps({"assembly": {"name": "stub"}}))
    ran: list[int] = []

    def fake_run(out, config, run, record_path=None, log=None):
        ran.append(run)
        step = {
            "step": 1,
            "part": "p",
            "mode": "open-loop",
            "without_intervention": run % 2 == 0,
            "placed": True,
            "tries": [{"outcome": "success" if run % 2 == 0 else "failure"}],
            "unnoticed_failure": False,
        }
        return {"run": run, "steps": [step], "wall_s": 0.5, "simulated_s": 1.0 + config.seed}

    monkeypatch.setattr(ex, "run_once", fake_run)
    kept = tmp_path / "runs"
    first = ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=2), keep_runs=kept)
    assert ran == [0, 1] and len(list(kept.iterdir())) == 2
    again = ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=2), keep_runs=kept)
    assert ran == [0, 1] and again["runs"] == first["runs"]  # nothing run again
    more = ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=3), keep_runs=kept)
    assert ran == [0, 1, 2] and more["runs"][:2] == first["runs"]
    assert [r["run"] for r in more["runs"]] == [0, 1, 2]
    assert more["summary"]["steps_without_intervention"] == round(2 / 3, 4)
    ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=2, seed=1), keep_runs=kept)
    assert ran == [0, 1, 2, 0, 1]  # other settings: other runs
    (tmp_path / "plan.json").write_text(json.dumps({"assembly": {"name": "changed"}}))
    ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=1), keep_runs=kept)
    assert ran[-1:] == [0] and len(ran) == 6  # another plan: run again
    ex.execute_plan(tmp_path, ex.ExecuteConfig(runs=1), keep_runs=kept, record_path="x")
    assert len(ran) == 7  # a recorded run 0 is always run


def test_steps_without_a_robot_test_count_by_whether_a_person_helped() -> None:
    """Screwed and pushed steps go in open loop with no try (the robot has no test of
    them): within any number of tries they count as done if no person was needed; a
    placement (nothing to insert into) is left out of the insertion figures."""
    from assemblyopt.execute.run import summarise_runs

    def step(k: int, mode: str, free: bool, tries: list[str]) -> dict:
        return {
            "step": k,
            "part": f"p{k}",
            "mode": mode,
            "without_intervention": free,
            "placed": free,
            "unnoticed_failure": False,
            "tries": [{"outcome": o} for o in tries],
        }

    steps = [
        step(0, "placement", False, []),
        step(1, "open-loop", True, []),
        step(2, "open-loop", False, []),
        step(3, "open-loop", True, ["failure", "success"]),
    ]
    s = summarise_runs([{"steps": steps}], max_tries=3)
    assert s["insertion_steps"] == 3
    assert s["steps_without_intervention"] == pytest.approx(2 / 3, abs=1e-4)
    by_tries = s["steps_without_intervention_by_tries"]
    assert by_tries == pytest.approx([1 / 3, 2 / 3, 2 / 3], abs=1e-4)
