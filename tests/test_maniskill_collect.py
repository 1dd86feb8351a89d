"""ManiSkill3 recording across resets (collect.py's DemoRecorder, envs.py's ManiSkillEnv):
an env that rebuilds its scene on reset (PegInsertionSide-v1) is read from the new scene,
not the removed one, and a reset frame's stages are the fresh state's (no ``reconfigure``
flag, no grasp left over from the previous episode). Needs scripts/setup-maniskill.sh."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mani_skill", reason="ManiSkill3 not installed: run scripts/setup-maniskill.sh")

pytestmark = pytest.mark.slow  # the ManiSkill3 simulator

PEG = "PegInsertionSide-v1"
CUBE = "StackCube-v1"


@pytest.fixture(autouse=True)
def _one_thread():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def objects(frame_or_scene) -> dict[str, dict]:
    scene = frame_or_scene["objects"] if isinstance(frame_or_scene, dict) else frame_or_scene
    return {o["id"]: o for o in scene}


def sim_position(actor) -> np.ndarray:
    return actor.pose.p.detach().cpu().numpy().reshape(-1)


def test_peg_insertion_demos_read_the_rebuilt_scene(tmp_path):
    """PegInsertionSide-v1 reconfigures on every reset: in every recorded demo (not only the
    first) the peg's box follows the peg into the hole, and no frame has a 'reconfigure' stage."""
    from gordon_client.maniskill.collect import collect

    summary = collect(PEG, 2, tmp_path, seed=0, max_attempts=8, progress=False)
    assert summary["demos"] == 2, summary
    episodes: dict[str, list[dict]] = {}
    for line in (tmp_path / "demos.jsonl").read_text().splitlines():
        fr = json.loads(line)
        episodes.setdefault(fr["episode"], []).append(fr)
    assert len(episodes) == 2
    for ep, frames in episodes.items():
        assert frames[-1]["success"], ep
        first, last = objects(frames[0]), objects(frames[-1])
        moved = np.linalg.norm(np.subtract(last["peg_0"]["center"], first["peg_0"]["center"]))
        assert moved > 0.05, f"{ep}: the peg's box moved {moved:.4f} m in a successful demo"
        assert all("reconfigure" not in f["stages"] for f in frames), ep
        assert not frames[0]["stages"]["is_peg_grasped"], ep


def test_maniskill_env_rebuilds_the_extractor_only_when_the_scene_is_rebuilt():
    from gordon_client.maniskill.envs import make_env

    env = make_env(PEG)
    try:
        for seed in (0, 1, 2):
            _, info = env.reset(seed=seed)
            u = env.unwrapped
            got = objects(info["scene"])
            np.testing.assert_allclose(got["peg_0"]["center"], sim_position(u.peg), atol=1e-3, err_msg=f"reset {seed}")
            np.testing.assert_allclose(got["box_with_hole_0"]["center"], sim_position(u.box), atol=0.05, err_msg=f"reset {seed}")
            assert "reconfigure" not in info["stages"]
        # ...and after a step the boxes are still the live simulator's.
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        np.testing.assert_allclose(objects(info["scene"])["peg_0"]["center"], sim_position(env.unwrapped.peg), atol=1e-3)
    finally:
        env.close()

    env = make_env(CUBE)
    try:
        env.reset(seed=0)
        extractor = env.extractor
        _, info = env.reset(seed=1)
        assert env.extractor is extractor, "StackCube-v1 keeps its scene: the extractor is kept"
        np.testing.assert_allclose(objects(info["scene"])["cubeA"]["center"], sim_position(env.unwrapped.cubeA), atol=1e-3)
    finally:
        env.close()


def action_recorder(env_id: str):
    """A DemoRecorder on a fresh ``env_id`` demo env that keeps every action it steps (its
    ``actions``), for a replay in ManiSkillEnv."""
    from gordon_client.maniskill.collect import DemoRecorder, make_demo_env

    class Recording(DemoRecorder):
        actions: list[np.ndarray]

        def step(self, action):
            out = super().step(action)
            self.actions.append(np.asarray(action, dtype=np.float32))
            return out

    rec = Recording(make_demo_env(env_id).env)
    rec.actions = []
    return rec


def test_reset_frame_has_no_reconfigure_flag_and_no_grasp_left_over():
    """After an episode that ends holding cubeA, the next reset's frame is the fresh
    state's: not grasped (the simulator's contacts are still the last step's), and the
    reset's 'reconfigure' flag is no stage; in DemoRecorder and in ManiSkillEnv alike."""
    from gordon_client.maniskill.collect import PlanInterrupted, attempt, solutions
    from gordon_client.maniskill.envs import make_env

    solve = solutions()[CUBE]
    rec = action_recorder(CUBE)
    actions = rec.actions
    try:
        ok, why = attempt(rec, solve, 0, "demo")
        assert ok, why
        grasped = [i for i, f in enumerate(rec.frames) if f["stages"]["is_cubeA_grasped"]]
        assert grasped, "the demo grasps cubeA"
        assert all("reconfigure" not in f["stages"] for f in rec.frames)
        # The same attempt, stopped while cubeA is held.
        rec.budget = grasped[len(grasped) // 2]
        actions.clear()
        with pytest.raises(PlanInterrupted):
            attempt(rec, solve, 0, "held")
        rec.budget = None
        assert rec.frames[-1]["stages"]["is_cubeA_grasped"], "the interrupted episode ends holding cubeA"
        rec.reset(seed=1)
        assert rec.frames[0]["stages"] == {"is_cubeA_grasped": False, "is_cubeA_on_cubeB": False}
        assert not rec.frames[0]["success"]
    finally:
        rec.close()

    # ManiSkillEnv (what evaluate.py and train_sac.py read): replay the held episode's actions.
    env = make_env(CUBE, control_mode="pd_joint_pos")
    try:
        _, info = env.reset(seed=0)
        assert info["stages"] == {"is_cubeA_grasped": False, "is_cubeA_on_cubeB": False}
        for a in actions:
            _, _, _, _, info = env.step(a)
        assert info["stages"]["is_cubeA_grasped"], "the replayed episode ends holding cubeA"
        _, info = env.reset(seed=1)
        assert info["stages"] == {"is_cubeA_grasped": False, "is_cubeA_on_cubeB": False}
        # The stale contacts are only hidden while evaluating the reset frame.
        assert "get_pairwise_contact_impulses" not in vars(env.unwrapped.scene)
    finally:
        env.close()


def test_stackpyramid_demo_passes_every_stage_in_order_and_replays_with_the_same_predicates():
    """StackPyramid-v1's motion-planned solution pushes cube A beside B (it never grasps
    it), then stacks C on both: the cumulative stages count that episode as S1 (A beside
    B) → S2 (C grasped) → S3 (C on A and B) → success. Replayed in ManiSkillEnv, whose step
    asks the contact query once per object, every frame's predicates are the recorder's."""
    from gordon_client.maniskill.collect import attempt, solutions
    from gordon_client.maniskill.envs import make_env
    from gordon_client.maniskill.stages import cumulative_stages

    pyramid = "StackPyramid-v1"
    rec = action_recorder(pyramid)
    actions = rec.actions
    try:
        # The planner fails on some seeds (collect.py retries on the next): the first that solves.
        for seed in range(6):
            actions.clear()
            ok, why = attempt(rec, solutions()[pyramid], seed, "demo")
            if ok:
                break
        assert ok, why
        frames = list(rec.frames)
    finally:
        rec.close()
    stages = [f["stages"] for f in frames]
    assert not any(s["is_cubeA_grasped"] for s in stages), "this solution pushes cube A"
    assert cumulative_stages(pyramid, stages, [f["success"] for f in frames]) == [True] * 4
    assert any(s["is_cubeC_grasped"] for s in stages)

    env = make_env(pyramid, control_mode="pd_joint_pos")
    try:
        _, info = env.reset(seed=seed)
        assert info["stages"] == stages[0]
        for t, a in enumerate(actions, start=1):
            _, _, _, _, info = env.step(a)
            assert info["stages"] == stages[t], t
            assert info["success"] == frames[t]["success"], t
        assert "is_grasping" not in vars(env.unwrapped.agent), "the per-step memo is gone after the step"
    finally:
        env.close()


def test_pushcube_demos_push_the_cube_well_inside_the_disc():
    """The project's PushCube solution (solutions.py) ends the push at the disc's centre, or
    as deep as the arm reaches, not on the disc's edge as ManiSkill3's does (8.2-9.7 cm out
    of 10): the demos' goal is then well inside what success asks."""
    from gordon_client.maniskill.collect import attempt, make_demo_env, solutions

    env = make_demo_env("PushCube-v1")
    ends = []
    try:
        for seed in range(4):
            ok, why = attempt(env, solutions()["PushCube-v1"], seed, f"demo-{seed}")
            assert ok, f"seed {seed}: {why}"
            o = objects(env.frames[-1])
            ends.append(float(np.linalg.norm(np.subtract(o["cube"]["center"][:2], o["goal_region"]["center"][:2]))))
    finally:
        env.close()
    assert max(ends) <= 0.065, ends
    assert min(ends) <= 0.01, f"a goal within reach is pushed onto its centre: {ends}"
