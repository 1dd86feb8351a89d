"""ManiSkill3 smoke test (real simulator, real server, real SAC): motion-planned StackCube
demos → a small model → served → a few hundred SAC steps whose every reward comes from the
server → the learned reward rises along held-out demos; the extracted boxes match
the simulator's poses; and the long-horizon chain (discovered subtasks, subpolicy start
states, executor switches with mplib repositioning) runs on the simulator. Needs
scripts/setup-maniskill.sh (CI runs it)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mani_skill", reason="ManiSkill3 not installed: run scripts/setup-maniskill.sh")

from gordon_client import RewardClient

from conftest import CONFIGS, ROOT, read_episodes, serve, train
from stats import spearman_with_time

pytestmark = pytest.mark.slow  # the ManiSkill3 simulator

ENV = "StackCube-v1"
TASK = "stackcube"


def run_module(module: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], check=True, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def stackcube(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("maniskill")
    demos, held_out = base / "demos", base / "held-out"
    run_module("gordon_client.maniskill.collect", "--env", ENV, "--episodes", "5", "--failures", "3", "--out", str(demos), "--no-progress")
    run_module(
        "gordon_client.maniskill.collect", "--env", ENV, "--episodes", "2", "--seed", "9000", "--out", str(held_out), "--no-progress"
    )
    models = base / "models"
    summary = train(demos, models / TASK, TASK, CONFIGS / "maniskill-smoke.json")
    return {"base": base, "demos": demos, "held_out": held_out, "models": models, "summary": summary}


def test_collected_demos_have_boxes_stages_and_states(stackcube):
    demos = read_episodes(stackcube["demos"] / "demos.jsonl")
    assert len(demos) == 5
    states = np.load(stackcube["demos"] / "states.npz")
    for ep, frames in demos.items():
        assert frames[-1]["success"] and not frames[0]["success"]
        assert [f["step"] for f in frames] == list(range(len(frames)))
        ids = [o["id"] for o in frames[0]["objects"]]
        assert {"cubeA", "cubeB", "table-workspace", "panda_hand"} <= set(ids) and "ground" not in ids
        assert all([o["id"] for o in f["objects"]] == ids for f in frames), "ids are stable"
        # The simulator's stage predicates: grasped at some point, A on B at the end.
        assert any(f["stages"]["is_cubeA_grasped"] for f in frames)
        assert frames[-1]["stages"]["is_cubeA_on_cubeB"]
        assert states[ep].shape[0] == len(frames)
    summary = json.loads((stackcube["demos"] / "collection.json").read_text())
    assert summary["demos"] == 5 and summary["env"] == ENV


def test_boxes_match_simulator_poses():
    from gordon_client.maniskill.envs import make_env
    from gordon_client.maniskill.scene import SceneExtractor

    env = make_env(ENV)
    rng = np.random.default_rng(0)
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(5):
            _, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        u = env.unwrapped
        boxes = {o["id"]: o for o in info["scene"]}
        for name in ("cubeA", "cubeB"):
            actor = getattr(u, name)
            p = actor.pose.p.numpy().reshape(-1)
            w, x, y, z = actor.pose.q.numpy().reshape(-1)
            half = float(u.cube_half_size[0])
            o = boxes[name]
            # A detector that sees colour tells the red cube from the green one.
            assert o["class"] == {"cubeA": "cube_red", "cubeB": "cube_green"}[name] and o["robot"] is False
            np.testing.assert_allclose(o["center"], p, atol=2e-4)
            # A cube lying flat, turned by yaw θ: its AABB is h(|cos θ| + |sin θ|) wide.
            assert abs(1 - 2 * (x * x + y * y)) > 0.999, "cube still flat on the table"
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            wide = half * (abs(math.cos(yaw)) + abs(math.sin(yaw)))
            np.testing.assert_allclose(o["half_extents"], [wide, wide, half], atol=3e-4)
        links = {link.name for link in u.agent.robot.links if link._objs[0].get_collision_shapes()}
        robot_ids = {o["id"] for o in info["scene"] if o["robot"]}
        assert robot_ids == links and "panda_hand_tcp" not in robot_ids
        # The GPU-sim method (local boxes moved by batched poses) bounds the exact boxes.
        posed = {o["id"]: o for o in SceneExtractor(env, "posed").extract()[0]}
        for oid, o in boxes.items():
            lo, hi = np.subtract(o["center"], o["half_extents"]), np.add(o["center"], o["half_extents"])
            plo = np.subtract(posed[oid]["center"], posed[oid]["half_extents"])
            phi = np.add(posed[oid]["center"], posed[oid]["half_extents"])
            assert (plo <= lo + 1e-4).all() and (phi >= hi - 1e-4).all(), oid
    env.close()


def test_oriented_boxes_are_the_bodies_own_with_their_pose_quaternion():
    from gordon_client.client import frame_to_proto
    from gordon_client.maniskill.envs import make_env
    from gordon_client.maniskill.scene import SceneExtractor

    env = make_env(ENV)
    rng = np.random.default_rng(1)
    yaws = []
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(5):
            env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        u = env.unwrapped
        aabb = SceneExtractor(env).extract()[0]
        assert aabb == SceneExtractor(env, orientation=False).extract()[0], "the AABB path is the default"
        assert not any("orientation" in o for o in aabb)
        oriented = SceneExtractor(env, orientation=True).extract()[0]
        assert [o["id"] for o in oriented] == [o["id"] for o in aabb]
        by_id = {o["id"]: o for o in oriented}
        half = float(u.cube_half_size[0])
        for name in ("cubeA", "cubeB"):
            actor = getattr(u, name)
            o = by_id[name]
            q = actor.pose.q.numpy().reshape(-1)
            w, x, y, z = q
            yaws.append(abs(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))))
            # The cube's own box, however it is turned, and the simulator's quaternion.
            np.testing.assert_allclose(o["half_extents"], [half] * 3, atol=1e-5)
            np.testing.assert_allclose(o["orientation"], q, atol=2e-6)
            np.testing.assert_allclose(o["center"], actor.pose.p.numpy().reshape(-1), atol=2e-4)
            assert abs(np.linalg.norm(o["orientation"]) - 1) < 1e-4
        # Robot links: AABBs, unchanged, without orientation.
        for a in aabb:
            if a["robot"]:
                assert by_id[a["id"]] == a
        # Every frame is wire-ready (3D, unit quaternions: the server's checks).
        msg = frame_to_proto({"episode": "e", "objects": oriented})
        assert sum(len(o.orientation) == 4 for o in msg.objects) == sum(not o["robot"] for o in oriented)
    assert max(yaws) > 0.1, f"no yawed cube in these resets: {yaws}"
    env.close()


def test_sac_rewards_come_from_the_server_and_reward_rises_on_held_out_demos(stackcube):
    base = stackcube["base"]
    with serve(stackcube["models"]) as s:
        frames_metric = rf'gordon_frames_scored_total\{{task="{TASK}",version="1"\}}'
        run = base / "sac"
        res = run_module(
            "gordon_client.maniskill.train_sac",
            "--env", ENV, "--server", s.target, "--task", TASK, "--steps", "300", "--num-envs", "2",
            "--learning-starts", "100", "--batch-size", "64", "--max-episode-steps", "50",
            "--checkpoint-every", "200", "--out", str(run),
        )  # fmt: skip
        summary = json.loads(res.stdout.strip().splitlines()[-1])
        assert summary["env_steps"] == 300 and summary["reward"] == "learned"
        # Left to its default, the update-to-data ratio is 0.5: one gradient step per 2 sub-envs.
        assert (summary["num_envs"], summary["gradient_steps"], summary["net"]) == (2, 1, [128, 128])
        # Every SAC step's reward came from the server: one frame per sub-env per step, plus
        # the first frame of each episode (2 at the start, one more per ended episode).
        episodes = list(csv.DictReader((run / "episodes.csv").open()))
        assert len(episodes) == summary["episodes"] == 6  # 2 envs × 150 steps / 50
        expected = summary["env_steps"] + 2 + len(episodes)
        assert summary["frames_scored"] == expected
        assert s.metric(frames_metric) == expected
        # The run says which bundle paid it.
        assert summary["model_versions"] == ["1"]
        # SAC's training return is the learned reward (negative distance), not the env's.
        for ep in episodes:
            assert float(ep["train_return"]) < 0 < float(ep["env_return"])
        assert (run / "sac_final.zip").is_file() and (run / "progress.csv").is_file()
        assert json.loads((run / "checkpoint" / "meta.json").read_text())["env_steps"] == 200
        assert list(run.glob("events.out.tfevents.*"))

        # The learned reward rises along held-out motion-planned demos.
        with RewardClient(s.target, resume=False) as c:
            for ep, frames in read_episodes(stackcube["held_out"] / "demos.jsonl").items():
                wire = [
                    {"episode": f"held-{ep}", "step": f["step"], "objects": f["objects"], "reset": i == 0} for i, f in enumerate(frames)
                ]
                rewards = np.array([r.reward for r in c.score(TASK, wire)])
                # Robot nodes are masked, so the reach phase (about half a demo) scores the
                # same state: its rewards differ only by float rounding (~1e-7), which
                # ranks would read as order. Differences under 1e-3 (0.1 % of the start-to-goal
                # range) are ties.
                rho = spearman_with_time(np.round(rewards, 3))
                assert rho >= 0.8, f"{ep}: Spearman {rho:.3f} of the learned reward with time"

        # The trained policy evaluates with the simulator's predicates.
        out = base / "eval.json"
        run_module(
            "gordon_client.maniskill.evaluate", "--env", ENV, "--policy", str(run / "sac_final.zip"),
            "--episodes", "2", "--seeds", "0", "--max-episode-steps", "30", "--out", str(out), "--no-progress",
        )  # fmt: skip
        report = json.loads(out.read_text())
        assert set(report["stages"]) == {"S1", "S1→S2", "success"}
        assert report["per_seed"][0]["episodes"] == 2 and 0.0 <= report["success"]["mean"] <= 1.0


def test_demo_states_restore_the_recorded_scene(stackcube):
    """Subtask start states: a recorded simulator state puts the boxes back where the demo
    recorded them, and the perturbation moves only the arm."""
    from gordon_client.maniskill.envs import make_env

    demos = read_episodes(stackcube["demos"] / "demos.jsonl")
    states = np.load(stackcube["demos"] / "states.npz")
    ep, frames = next(iter(demos.items()))
    k = len(frames) // 2
    env = make_env(ENV, start_states=states[ep][k : k + 1], qpos_noise=0.0)
    _, info = env.reset(seed=0)
    got = {o["id"]: o for o in info["scene"]}
    for o in frames[k]["objects"]:
        np.testing.assert_allclose(got[o["id"]]["center"], o["center"], atol=1e-4, err_msg=o["id"])
    env.qpos_noise = 0.05
    _, info = env.reset(seed=1)
    moved = {o["id"]: o for o in info["scene"]}
    for name in ("cubeA", "cubeB"):
        np.testing.assert_allclose(moved[name]["center"], got[name]["center"], atol=1e-4)
    assert max(abs(moved["panda_hand"]["center"][d] - got["panda_hand"]["center"][d]) for d in range(3)) > 1e-3
    env.close()


def test_motion_planned_reposition_reaches_the_target_configuration():
    from gordon_client.maniskill.envs import make_env
    from gordon_client.maniskill.reposition import ARM_JOINTS, MotionPlannedReposition

    env = make_env(ENV)
    env.reset(seed=3)
    start = env.unwrapped.agent.robot.get_qpos().numpy().reshape(-1)
    target = start[:ARM_JOINTS] + np.array([0.4, -0.2, 0.3, 0.25, 0.0, -0.3, 0.4])
    hook = MotionPlannedReposition({1: target})
    moved = hook(env, 0, 1)
    assert moved is not None and not (moved[2] or moved[3]) and hook.log[0][:2] == (1, True) and hook.log[0][2] > 0
    reached = env.unwrapped.agent.robot.get_qpos().numpy().reshape(-1)[:ARM_JOINTS]
    assert np.max(np.abs(reached - target)) < 0.05, reached - target
    assert hook(env, 0, 2) is None  # no target for subtask 2: nothing moves
    env.close()


def test_ignored_terminations_let_an_episode_run_on_after_success():
    """``ignore_terminations`` (train_sac's flag): a success no longer ends the episode, the
    time limit does, and ``info`` still reports the success."""
    from gordon_client.maniskill.envs import make_env

    def step_on_goal(ignore: bool) -> list[tuple[bool, bool, bool]]:
        env = make_env("PushCube-v1", max_episode_steps=3, ignore_terminations=ignore)
        try:
            env.reset(seed=0)
            u = env.base
            # The cube put down on the goal disc's centre: PushCube's success.
            p = u.obj.pose.p.clone()
            p[..., :2] = u.goal_region.pose.p[..., :2]
            u.obj.set_pose(type(u.obj.pose).create_from_pq(p, u.obj.pose.q))
            out = []
            for _ in range(3):
                _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
                out.append((bool(info["success"]), terminated, truncated))
            return out
        finally:
            env.close()

    default, ignored = step_on_goal(False), step_on_goal(True)
    assert default[0] == (True, True, False), default
    assert [s for s, _, _ in ignored] == [True, True, True], ignored
    assert [t for _, t, _ in ignored] == [False, False, False], ignored
    assert ignored[-1][2], f"the time limit still ends it: {ignored}"


def test_batched_maniskill_vector_env_is_scored_per_step(stackcube):
    """The GPU-batched path (ManiSkillVectorEnv + ManiSkillSceneVector, boxes from batched
    poses), run here on the CPU backend with one sub-env: every step and every reset is one
    frame the server scores, and an ended episode's final scene is its own, not the reset's."""
    import gymnasium as gym
    import torch
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    from gordon_client.maniskill.envs import ManiSkillSceneVector
    from gordon_client.wrappers import LearnedRewardVector

    raw = gym.make(ENV, num_envs=1, sim_backend="physx_cpu", obs_mode="state", control_mode="pd_joint_delta_pos", max_episode_steps=10)
    with pytest.raises(ValueError, match="auto_reset=False"):
        ManiSkillSceneVector(ManiSkillVectorEnv(raw, auto_reset=True))
    vec = ManiSkillSceneVector(ManiSkillVectorEnv(raw, auto_reset=False), "posed")
    with serve(stackcube["models"]) as s, RewardClient(s.target, resume=False) as c:
        env = LearnedRewardVector(vec, c, TASK)
        env.reset(seed=0)
        ended = 0
        for _ in range(25):
            action = torch.as_tensor(np.random.default_rng(ended).uniform(-1, 1, (1, 8)), dtype=torch.float32)
            _, reward, term, trunc, info = env.step(action)
            assert np.isfinite(reward).all() and info["scene"][0]
            if "final_info" in info:
                ended += 1
                hand_final = next(o for o in info["final_info"]["scene"][0] if o["id"] == "panda_hand")
                hand_reset = next(o for o in info["scene"][0] if o["id"] == "panda_hand")
                assert hand_final["center"] != hand_reset["center"]
        assert ended == 2
        assert c.frames_scored == 25 + 1 + ended
        assert s.metric(rf'gordon_frames_scored_total\{{task="{TASK}",version="1"\}}') == 25 + 1 + ended
    vec.close()


def test_vector_workers_send_encoded_frames_that_score_like_the_dicts(stackcube):
    """Two spawned ManiSkill3 envs under LearnedRewardVector (same-step autoreset, 10-step
    episodes): the requests are FrameEncoder batches built from ``scene_boxes``, and
    every reward equals what the server gives the same frames sent as dicts, counted."""
    from gordon_client.maniskill.envs import make_vector_env
    from gordon_client.wrappers import LearnedRewardVector

    vec = make_vector_env(ENV, 2, max_episode_steps=10)
    with serve(stackcube["models"]) as s, RewardClient(s.target) as c:
        env = LearnedRewardVector(vec, c, TASK, episode_prefix="fast")
        _, infos = env.reset(seed=[5, 6])
        assert len(env._encoders) == 1, "the reset was not sent as an encoded batch"
        # Per sub-env: the episodes' (scene, reset, end, reward) frames, as scored.
        episodes: list[list[list]] = [[[(infos["scene"][i], True, False, infos["learned_reward"][i])]] for i in range(2)]
        rng = np.random.default_rng(0)
        for _ in range(24):
            _, reward, term, trunc, infos = env.step(rng.uniform(-1, 1, (2, 8)).astype(np.float32))
            for i in range(2):
                if term[i] or trunc[i]:
                    episodes[i][-1].append((infos["final_info"]["scene"][i], False, True, reward[i]))
                    episodes[i].append([(infos["scene"][i], True, False, None)])
                else:
                    episodes[i][-1].append((infos["scene"][i], False, False, reward[i]))
        frames_sent = c.frames_scored
        assert frames_sent == 2 + 24 * 2 + sum(len(e) - 1 for e in episodes)
        assert s.metric(rf'gordon_frames_scored_total\{{task="{TASK}",version="1"\}}') == frames_sent
        with RewardClient(s.target, resume=False) as ref:
            checked = 0
            for i, eps in enumerate(episodes):
                for k, frames in enumerate(eps):
                    wire = [
                        {"episode": f"dict-{i}-{k}", "step": t, "objects": sc, "reset": r, "end": e}
                        for t, (sc, r, e, _) in enumerate(frames)
                    ]
                    for (_, _, _, got), want in zip(frames, ref.score(TASK, wire), strict=True):
                        if got is not None:
                            assert np.float32(got) == np.float32(want.reward)
                            checked += 1
        assert checked >= 50 and sum(len(e) for e in episodes) >= 4
    vec.close()


def test_sac_run_killed_mid_way_resumes_from_its_checkpoint(tmp_path):
    """An env-reward SAC run (2 envs, 400 steps, checkpoints every 100) is killed with
    SIGKILL after its step-200 checkpoint; the same command resumes it: it ends at 400
    steps, episodes.csv starts with the episodes logged by step 200 (as they were), the
    evaluations go on, and the checkpoint and final policy load. Resumed once more from its
    last checkpoint with the replay buffer deleted (a policy kept without it), it refills
    the buffer for --learning-starts steps and ends 100 steps further."""
    import os
    import signal
    import time

    from stable_baselines3 import SAC

    run = tmp_path / "sac"
    cmd = [
        sys.executable, "-m", "gordon_client.maniskill.train_sac", "--env", "PushCube-v1", "--reward", "env",
        "--steps", "400", "--num-envs", "2", "--learning-starts", "50", "--batch-size", "32", "--net", "32", "32",
        "--max-episode-steps", "20", "--checkpoint-every", "100", "--eval-every", "200", "--eval-episodes", "2",
        "--eval-seeds", "100", "--no-progress", "--out", str(run),
    ]  # fmt: skip
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    meta = run / "checkpoint" / "meta.json"
    deadline = time.monotonic() + 300
    while not (meta.is_file() and json.loads(meta.read_text())["env_steps"] >= 200):
        assert first.poll() is None, first.stdout.read().decode()[-3000:]
        assert time.monotonic() < deadline, "no step-200 checkpoint"
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(timeout=30)
    at = json.loads(meta.read_text())["env_steps"]
    assert 200 <= at < 400
    before = (run / "episodes.csv").read_text().splitlines()
    kept = [r for r in before[1:] if int(r.split(",")[1]) <= at]
    assert len(kept) >= 10  # 20-step episodes, 2 envs
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["resumed_at"] == at and summary["env_steps"] == 400
    assert not summary["ignore_terminations"]  # the env reward's episodes end on success
    after = (run / "episodes.csv").read_text().splitlines()
    assert after[: 1 + len(kept)] == before[:1] + kept, "the logged prefix changed"
    assert len(after) > 1 + len(kept) and int(after[-1].split(",")[1]) <= 400
    assert [int(x) for x in after[-1].split(",")[:1]] == [len(after) - 2]  # episode ids go on
    evals = (run / "evals.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in evals[1:]] == [200, 400]
    assert summary["eval"]["episodes"] == 2 and 0.0 <= summary["eval"]["success"] <= 1.0
    assert (run / f"progress.{at}.csv").is_file()
    assert SAC.load(run / "checkpoint" / "sac.zip", device="cpu").num_timesteps >= at
    assert SAC.load(run / "sac_final.zip", device="cpu").num_timesteps == 400
    # A checkpoint kept without its replay buffer resumes too, refilling it first.
    at = json.loads(meta.read_text())["env_steps"]
    (run / "checkpoint" / "replay_buffer.pkl").unlink()
    more = [*cmd[: cmd.index("--steps") + 1], str(at + 100), *cmd[cmd.index("--steps") + 2 :]]
    res = subprocess.run(more, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "replay_buffer.pkl is missing" in res.stdout
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["resumed_at"] == at and summary["env_steps"] == at + 100
    final = SAC.load(run / "sac_final.zip", device="cpu")
    assert final.num_timesteps == at + 100 and final.learning_starts == at + 50


SUBTASKS = "stackcube-subtasks"


def test_resumed_evaluations_keep_older_rows_under_every_stage_column(tmp_path):
    from gordon_client.maniskill.sac_callbacks import EVAL_FIELDS, _csv_writer, stage_fields

    assert stage_fields("StackPyramid-v1") == ["stage1", "stage2", "stage3"]
    assert stage_fields("PushCube-v1") == ["stage1"]  # no stages: stage1 is success
    evals = tmp_path / "evals.csv"
    # An evaluation written before the later stages had columns.
    evals.write_text(",".join([*EVAL_FIELDS, "stage1"]) + "\n50000,0.0,0.0,0.0,0.0,48,0.5833\n")
    fields = [*EVAL_FIELDS, *stage_fields("StackPyramid-v1")]
    f, w = _csv_writer(evals, fields, append=True)
    w.writerow([100000, 0.0, 0.0, 0.1, 0.0, 48, 0.7, 0.1, 0.0])
    f.close()
    with evals.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == fields
    assert [(r["env_steps"], r["stage1"], r["stage2"]) for r in rows] == [("50000", "0.5833", ""), ("100000", "0.7", "0.1")]
    # A column this version does not write is not dropped silently.
    with pytest.raises(ValueError, match="stage3"):
        _csv_writer(evals, [*EVAL_FIELDS, "stage1", "stage2"], append=True)


@pytest.fixture(scope="module")
def stackcube_subtasks(stackcube) -> dict:
    """The same StackCube demos with discovered subtasks: one model per subtask."""
    models = stackcube["base"] / "models-subtasks"
    summary = train(stackcube["demos"], models / SUBTASKS, SUBTASKS, CONFIGS / "maniskill-subtasks-smoke.json", "--subtasks", "auto")
    return {"models": models, "summary": summary}


class DemoTracker:
    """A scripted policy for ``pd_joint_delta_pos``: follows a demo's recorded joint path
    one frame per step (closing the gripper where the demo closes it). Shared by both
    subtasks, it picks the path up again after the repositioning."""

    def __init__(self, env, qpos: np.ndarray) -> None:
        self.env, self.qpos, self.t = env, qpos, 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from gordon_client.maniskill.reposition import joint_delta_action

        now = self.env.unwrapped.agent.robot.get_qpos().numpy().reshape(-1)
        self.t = min(self.t + 1, len(self.qpos) - 1)
        goal, prev = self.qpos[self.t], self.qpos[self.t - 1]
        change = goal[-1] - prev[-1]
        closed = change < -1e-4 or (abs(change) <= 1e-4 and goal[-1] < 0.035)
        return joint_delta_action(now, goal, -1.0 if closed else 1.0)


def test_subtask_chain_on_the_simulator(stackcube, stackcube_subtasks):
    """Long horizon on the real simulator: discovered subtasks, subpolicy start states at the
    service's boundaries, a SAC subpolicy trained from them, and the SequentialExecutor
    switching on the service's signal with an mplib repositioning in between. The chained
    policies here follow a demo's joint path (so the outcome does not depend on how well a
    short SAC run learned); the switch, the repositioning and the task's success are real."""
    from gordon_client.executor import SequentialExecutor
    from gordon_client.maniskill.envs import make_env
    from gordon_client.maniskill.reposition import ARM_JOINTS, MotionPlannedReposition
    from gordon_client.maniskill.starts import joint_positions, subtask_boundaries, subtask_start_states
    from gordon_client.wrappers import LearnedReward

    assert stackcube_subtasks["summary"]["subtasks"] == 2  # reach + grasp, then stack
    demos_dir = stackcube["demos"]
    demos = read_episodes(demos_dir / "demos.jsonl")
    states = np.load(demos_dir / "states.npz")
    demo_frames = sum(len(f) for f in demos.values())
    with serve(stackcube_subtasks["models"]) as s, RewardClient(s.target, resume=False) as c:
        # The service's end of subtask 0 on each demo is inside it, where the cube is held.
        ends = subtask_boundaries(c, SUBTASKS, demos_dir)
        for ep, frames in demos.items():
            assert ends[ep] and 0 < ends[ep][0] < len(frames) - 1, (ep, ends[ep])
            assert frames[ends[ep][0]]["stages"]["is_cubeA_grasped"], (ep, ends[ep][0])

        # Subpolicy 1 starts from those states, in subtask 1.
        starts = subtask_start_states(c, SUBTASKS, demos_dir, 1)
        assert len(starts) == len(demos)
        env = LearnedReward(make_env(ENV, max_episode_steps=200, start_states=starts), c, SUBTASKS, subtask=1, episode_prefix="s1")
        _, info = env.reset(seed=0)
        assert info["subtask"] == 1
        cube = next(o["center"] for o in info["scene"] if o["id"] == "cubeA")
        at_ends = [next(o["center"] for o in demos[e][ends[e][0] + 1]["objects"] if o["id"] == "cubeA") for e in demos]
        assert min(np.max(np.abs(np.subtract(cube, x))) for x in at_ends) < 1e-4  # a boundary state's scene
        env.close()

        run = stackcube["base"] / "sac-subtask-1"
        res = run_module(
            "gordon_client.maniskill.train_sac",
            "--env", ENV, "--server", s.target, "--task", SUBTASKS, "--subtask", "1", "--demos", str(demos_dir),
            "--steps", "100", "--num-envs", "2", "--learning-starts", "50", "--batch-size", "32",
            "--max-episode-steps", "25", "--checkpoint-every", "0", "--eval-every", "100", "--eval-episodes", "2",
            "--eval-seeds", "100", "--out", str(run),
        )  # fmt: skip
        summary = json.loads(res.stdout.strip().splitlines()[-1])
        assert summary["subtask"] == 1 and (run / "sac_final.zip").is_file()
        assert summary["ignore_terminations"], "a learned reward's episodes ended on the simulator's success"
        # Its evaluations start where its training does, at the grasp (subpolicy 0's at the
        # env's own resets, as the chain's do).
        assert summary["start_states"] == summary["eval_start_states"] == len(starts), summary
        assert summary["eval"]["episodes"] == 2 and 0.0 <= summary["eval"]["stage1"] <= 1.0, summary["eval"]
        assert summary["eval"]["stage2"] <= summary["eval"]["stage1"], "S1→S2 is cumulative"
        # The demos were replayed once for the boundaries; then one frame per step and reset.
        assert summary["frames_scored"] == demo_frames + summary["env_steps"] + 2 + summary["episodes"]

        # The chain: demo 0's path from its first state, switched on the service's signal.
        ep = next(iter(demos))
        env = make_env(ENV, max_episode_steps=300, start_states=states[ep][:1], qpos_noise=0.0)
        path = joint_positions(env, states[ep])
        target = joint_positions(env, starts).mean(axis=0)[:ARM_JOINTS]  # subpolicy 1's mean start pose
        env = LearnedReward(env, c, SUBTASKS, episode_prefix="chain")
        tracker = DemoTracker(env, path)
        reposition = MotionPlannedReposition({1: target})
        after: dict = {}

        def hook(e, i, m):
            moved = reposition(e, i, m)
            u = e.unwrapped
            after["error"] = np.max(np.abs(u.agent.robot.get_qpos().numpy().reshape(-1)[:ARM_JOINTS] - target))
            after["held"] = bool(u.agent.is_grasping(u.cubeA).reshape(-1)[0])
            return moved

        executor = SequentialExecutor(env, [tracker, tracker], reposition=hook)
        before = c.frames_scored
        executor.reset(seed=0)
        steps = 0
        while True:
            _, reward, term, trunc, info = executor.step()
            steps += 1
            assert np.isfinite(reward)
            if term or trunc:
                break
        switches = [(w.from_subtask, w.to_subtask) for w in executor.stats.switches]
        assert switches == [(0, 1)]
        assert executor.stats.switches[0].step >= ends[ep][0] - 5
        assert reposition.log[0][:2] == (1, True) and reposition.log[0][2] > 0
        assert after["error"] < 0.05 and after["held"], after  # at the start pose, cube still in hand
        assert info["success"] and term and not trunc, info["stages"]
        # Every frame was scored, the repositioning's included.
        assert c.frames_scored - before == 1 + steps + reposition.log[0][2]
        env.close()


def test_subpolicy_0_trains_from_the_demos_first_frames_when_asked(stackcube, stackcube_subtasks, tmp_path):
    """``train_sac --subtask 0 --first-frames``: subpolicy 0's curriculum (from the env's
    resets alone it stalled, BENCHMARKS): training restores the demos' first frames, its
    evaluations stay on the env's resets, where the chain starts."""
    demos_dir = stackcube["demos"]
    with serve(stackcube_subtasks["models"]) as s:
        res = run_module(
            "gordon_client.maniskill.train_sac",
            "--env", ENV, "--server", s.target, "--task", SUBTASKS, "--subtask", "0", "--first-frames", "--demos", str(demos_dir),
            "--steps", "50", "--num-envs", "2", "--learning-starts", "25", "--batch-size", "16",
            "--max-episode-steps", "25", "--checkpoint-every", "0", "--eval-every", "50", "--eval-episodes", "1",
            "--eval-seeds", "100", "--out", str(tmp_path / "sub0"),
        )  # fmt: skip
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["subtask"] == 0 and summary["start_states"] == len(read_episodes(demos_dir / "demos.jsonl")), summary
    assert summary["eval_start_states"] is None and summary["eval"]["episodes"] == 1, summary


def test_last_subpolicy_paid_by_another_task_starts_at_the_subtask_boundaries(stackcube, stackcube_subtasks, tmp_path):
    """``train_sac --subtask 1 --start-task SUBTASKS --task TASK``: the start states come
    from the subtask bundle's boundaries, and every frame is scored by the full-task model,
    unpinned (its one stage: subtask 0)."""
    import shutil

    models = tmp_path / "models"
    shutil.copytree(stackcube["models"] / TASK, models / TASK)
    shutil.copytree(stackcube_subtasks["models"] / SUBTASKS, models / SUBTASKS)
    demos_dir = stackcube["demos"]
    demo_frames = sum(len(f) for f in read_episodes(demos_dir / "demos.jsonl").values())
    run = tmp_path / "sac-last"
    with serve(models) as s:
        res = run_module(
            "gordon_client.maniskill.train_sac",
            "--env", ENV, "--server", s.target, "--task", TASK, "--start-task", SUBTASKS, "--subtask", "1",
            "--demos", str(demos_dir), "--steps", "60", "--num-envs", "2", "--learning-starts", "40", "--batch-size", "16",
            "--max-episode-steps", "20", "--checkpoint-every", "0", "--out", str(run),
        )  # fmt: skip
        summary = json.loads(res.stdout.strip().splitlines()[-1])
        to_full = s.metric(rf'gordon_frames_scored_total\{{task="{TASK}",version="[^"]+"\}}')
        to_subtasks = s.metric(rf'gordon_frames_scored_total\{{task="{SUBTASKS}",version="[^"]+"\}}')
    assert (summary["task"], summary["start_task"], summary["subtask"]) == (TASK, SUBTASKS, 1)
    assert f"subtask 1: {len(read_episodes(demos_dir / 'demos.jsonl'))} start states" in res.stdout
    # The demos were replayed once through the subtask bundle for the boundaries; every
    # episode frame went to the full-task model (a pinned subtask 1 would be refused there).
    assert to_subtasks == demo_frames
    assert to_full == summary["env_steps"] + 2 + summary["episodes"] == summary["frames_scored"] - demo_frames
