"""Long-horizon tasks: subtask discovery (ours vs UVD), per-subtask rewards, server-side
progression and the sequential executor, on the stub long-horizon tasks."""

from __future__ import annotations

import json
import pathlib

import gymnasium as gym
import numpy as np
import pytest

from gordon_client import RewardClient
from gordon_client.executor import SequentialExecutor
from gordon_client.stub.scripted import ScriptedSubpolicy, demo_episode, failure_episode, failure_modes
from gordon_client.wrappers import LearnedReward, LearnedRewardVector

from conftest import CONFIGS, collect, gordon, serve, train
from stats import spearman_with_time

pytestmark = pytest.mark.slow  # a subtask-discovering training (minutes) before any test

PLACE3 = "gordon/StubPlace3-v0"
GATE = "gordon/StubGatePlace2-v0"
HELD_OUT = [70_000, 70_001, 70_002]


@pytest.fixture(scope="session")
def place3(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("place3")
    demos = collect(base / "demos", PLACE3, episodes=24, failures=6)
    models = base / "models"
    summary = train(demos, models / "stub-place3", "stub-place3", CONFIGS / "small-subtasks.json")
    bundle = pathlib.Path(summary["bundle"])
    return {
        "demos": demos,
        "models": models,
        "summary": summary,
        "bundle": bundle,
        "manifest": json.loads((bundle / "manifest.json").read_text()),
    }


@pytest.fixture(scope="module")
def server3(place3):
    with serve(place3["models"]) as s:
        yield s


def stage_ends(frames: list[dict]) -> list[int]:
    names = list(frames[0]["stages"])
    return [next(t for t, f in enumerate(frames) if f["stages"][n]) for n in names]


def discover(bundle: pathlib.Path, demos: pathlib.Path, method: str, out: pathlib.Path) -> dict:
    gordon("discover", "--model", str(bundle), "--demos", str(demos), "--method", method, "--json", str(out))
    return json.loads(out.read_text())


def test_discovery_on_place3_finds_three_subtasks(place3, tmp_path):
    rec = place3["manifest"]["discovery"]
    assert rec["result"]["subtasks"] == 3
    assert rec["result"]["quality"]["mean_abs_boundary_error"] <= 0.05
    # Fresh held-out demos, segmented by the trained model with the CLI (and plotted).
    held = collect(tmp_path / "held", PLACE3, episodes=8, failures=0, seed=HELD_OUT[0])
    ours = discover(place3["bundle"], held, "gordon", tmp_path / "ours.json")
    uvd = discover(place3["bundle"], held, "uvd", tmp_path / "uvd.json")
    print(f"\nStubPlace3 held-out: ours M={ours['subtasks']} q={ours['quality']}  |  UVD M={uvd['subtasks']} q={uvd['quality']}")
    assert ours["subtasks"] == 3
    assert ours["quality"]["mean_abs_boundary_error"] <= 0.05
    png = tmp_path / "profile.png"
    gordon("discover", "--model", str(place3["bundle"]), "--demos", str(held), "--plot", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_discovery_on_the_gate_task(tmp_path):
    demos = collect(tmp_path / "demos", GATE, episodes=20, failures=0, seed=0)
    summary = train(demos, tmp_path / "models" / "stub-gate", "stub-gate")
    ours = discover(pathlib.Path(summary["bundle"]), demos, "gordon", tmp_path / "ours.json")
    uvd = discover(pathlib.Path(summary["bundle"]), demos, "uvd", tmp_path / "uvd.json")
    print(f"\nStubGatePlace2: ours M={ours['subtasks']} q={ours['quality']}  |  UVD M={uvd['subtasks']} q={uvd['quality']}")
    assert ours["subtasks"] == 3  # open the gate, place, place


def test_bundle_holds_one_model_per_subtask(place3, server3):
    m = place3["manifest"]
    assert [s["index"] for s in m["subtasks"]] == [0, 1, 2]
    for s in m["subtasks"]:
        assert f"{s['dir']}/encoder.safetensors" in m["files"] and f"{s['dir']}/goal.safetensors" in m["files"]
    d = RewardClient(server3.target).describe("stub-place3")
    assert [s.index for s in d.subtasks] == [0, 1, 2]


def test_only_the_last_subtask_learns_from_failures(place3, server3):
    """Failures may finish early subtasks, so those classifiers never see them; no failure
    reaches the last subtask's goal (the task's), so its classifier and threshold do, and
    it fires on no failure episode of any mode."""
    subs = [s["training"]["metrics"] for s in place3["manifest"]["subtasks"]]
    assert [m["failures"] for m in subs[:-1]] == [0] * (len(subs) - 1)
    assert subs[-1]["failures"] > 0 and subs[-1]["rho"] is not None, subs[-1]
    client = RewardClient(server3.target)
    env = gym.make(PLACE3)
    last = len(subs) - 1
    for k, mode in enumerate(failure_modes(env.unwrapped)):
        frames, _ = failure_episode(env, HELD_OUT[1] + 17 + k, "f", mode)
        req = [dict(f, episode=f"last-{mode}", reset=(i == 0), subtask=last) for i, f in enumerate(frames)]
        assert not any(r.goal for r in client.score("stub-place3", req)), mode


def test_each_subtask_reward_rises_over_its_segment(server3):
    client = RewardClient(server3.target)
    env = gym.make(PLACE3)
    for seed in HELD_OUT[:2]:
        frames = demo_episode(env, seed, f"seg-{seed}")
        ends = stage_ends(frames)
        cuts = [0, *ends]
        for m in range(3):
            seg = frames[cuts[m] : cuts[m + 1] + 1]
            # The whole episode is streamed (activity needs its history); subtask m's reward
            # is read with the client's explicit subtask override.
            req = [dict(f, episode=f"seg-{seed}-{m}", reset=(i == 0), subtask=m) for i, f in enumerate(frames[: cuts[m + 1] + 1])]
            rewards = [r.reward - 5.0 * r.goal for r in client.score("stub-place3", req)][cuts[m] :]
            rho = spearman_with_time(rewards)
            assert rho >= 0.8, f"seed {seed} subtask {m}: Spearman {rho:.3f} over {len(seg)} frames"


def test_a_pinned_subpolicy_is_paid_its_own_subtask_after_finishing_it(server3):
    """Per-subtask training pins every frame (``LearnedReward(subtask=m)``): once the
    service says subtask 0 is done, an unpinned episode is scored by subtask 1's model,
    which starts far from its goal, so finishing would lower the reward; a pinned one stays
    in subtask 0 and keeps being paid for it."""
    seed, after = HELD_OUT[2], 20
    runs: dict = {}
    for pin in (None, 0):
        env = LearnedReward(gym.make(PLACE3), server3.target, "stub-place3", subtask=pin, episode_prefix=f"pin-{pin}")
        policy = ScriptedSubpolicy(env, 0, seed)
        obs, info = env.reset(seed=seed)
        policy.start()
        infos, done_at = [info], None
        while done_at is None or len(infos) <= done_at + after:
            obs, _, term, trunc, info = env.step(policy(obs))
            infos.append(info)
            done_at = len(infos) - 1 if done_at is None and info["subtask_done"] else done_at
            assert not (term or trunc), f"pin {pin}: the episode ended before {after} frames after subtask 0"
        runs[pin] = (infos, done_at)
        env.close()
    (free, k), (pinned, k0) = runs[None], runs[0]
    assert k == k0 and [i["scene"] for i in free] == [i["scene"] for i in pinned]  # the same episode
    assert [i["learned_reward"] for i in free[: k + 1]] == [i["learned_reward"] for i in pinned[: k + 1]]
    assert {i["subtask"] for i in free[k + 1 :]} == {1} and {i["subtask"] for i in pinned} == {0}
    paid_free = np.mean([i["learned_reward"] for i in free[k + 1 :]])
    paid_pinned = np.mean([i["learned_reward"] for i in pinned[k + 1 :]])
    assert paid_pinned > paid_free + 0.5, (paid_pinned, paid_free)


def stream_episode(client: RewardClient, frames: list[dict], episode: str) -> list:
    with client.stream("stub-place3") as stream:
        return [stream.score([dict(f, episode=episode, reset=(i == 0))])[0] for i, f in enumerate(frames)]


def test_server_advances_through_subtasks(server3):
    client = RewardClient(server3.target)
    env = gym.make(PLACE3)
    for seed in HELD_OUT:
        frames = demo_episode(env, seed, "p")
        results = stream_episode(client, frames, f"prog-{seed}")
        assert all(r.error is None for r in results)
        advances = [t for t, r in enumerate(results) if r.subtask_done]
        subtasks = [r.subtask for r in results]
        ends = stage_ends(frames)
        print(f"\nseed {seed}: stage ends {ends}, subtask_done at {advances}")
        assert results[-1].task_done, f"task not done; subtasks {subtasks[-5:]}, advances {advances}"
        assert len(advances) == 3
        assert sorted(set(subtasks)) == [0, 1, 2] and subtasks == sorted(subtasks)
        for a, e in zip(advances, ends, strict=True):
            assert e <= a <= e + 5, f"advance at {a}, stage ended at {e}"
    for mode in failure_modes(env.unwrapped):
        frames, _ = failure_episode(env, HELD_OUT[0] + 11, "f", mode)
        results = stream_episode(client, frames, f"fail-{mode}")
        assert not any(r.task_done for r in results), mode


def test_batched_frames_progress_like_streamed_ones(server3):
    client = RewardClient(server3.target)
    frames = demo_episode(gym.make(PLACE3), HELD_OUT[1], "b")
    one_call = client.score("stub-place3", [dict(f, episode="batched", reset=(i == 0)) for i, f in enumerate(frames)])
    streamed = stream_episode(client, frames, "streamed")
    assert [(r.reward, r.subtask, r.subtask_done, r.task_done) for r in one_call] == [
        (r.reward, r.subtask, r.subtask_done, r.task_done) for r in streamed
    ]


def test_executor_completes_place3_on_service_signals(server3):
    env = LearnedReward(gym.make(PLACE3), server3.target, "stub-place3")
    for seed in HELD_OUT[:2]:
        policies = [ScriptedSubpolicy(env, m, seed) for m in range(3)]
        out = SequentialExecutor(env, policies).run_episode(seed=seed)
        assert out["success"] and out["task_done"], out
        assert [(a, b) for _, a, b in out["switches"]] == [(0, 1), (1, 2)], out


def test_executor_reports_an_episode_that_ends_while_repositioning(server3):
    """A repositioning that runs into the time limit: the executor returns that last step
    (truncated) instead of stepping the ended episode, and the next episode starts cleanly
    in subtask 0."""
    limit, seed = 150, HELD_OUT[0]
    env = LearnedReward(gym.make(PLACE3, max_episode_steps=limit), server3.target, "stub-place3")
    moves = []

    def run_out_the_clock(e, i, m):
        while True:
            last = e.step(np.zeros(e.action_space.shape, dtype=np.float32))
            moves.append(m)
            if last[2] or last[3]:
                return last

    executor = SequentialExecutor(env, [ScriptedSubpolicy(env, m, seed) for m in range(3)], reposition=run_out_the_clock)
    executor.reset(seed=seed)
    for _ in range(limit):
        _, _, term, trunc, info = executor.step()
        if term or trunc:
            break
    assert trunc and not term
    assert [(w.from_subtask, w.to_subtask) for w in executor.stats.switches] == [(0, 1)]
    assert moves and set(moves) == {1} and executor.stats.steps + len(moves) == limit
    assert executor.active[0] == 0
    executor.reset(seed=seed)
    _, reward, _, _, info = executor.step()  # scored: the service saw the reset
    assert np.isfinite(reward) and info["subtask"] == 0


class ObsPlacer:
    """A stateless, observation-only controller for subtask m (an SB3-style batched policy):
    reach block m, grasp, carry to region m, release, then keep off it."""

    def __init__(self, m: int, n_blocks: int = 3) -> None:
        self.m, self.n = m, n_blocks

    def predict(self, obs: np.ndarray, deterministic: bool = True):
        out = np.zeros((len(obs), 3), dtype=np.float32)
        for k, o in enumerate(obs):
            g, closed = o[0:2], o[2] > 0.5
            b = o[3 + 2 * self.m : 5 + 2 * self.m]
            r0 = 3 + 2 * (self.n + 1)
            r = o[r0 + 2 * self.m : r0 + 2 * self.m + 2]
            held = closed and np.abs(b - g).max() < 1e-5
            placed = not held and np.abs(b - r).max() < 0.04
            target, grip = (r, 1.0) if held else (b, -1.0)
            delta = (target - g) / 0.03
            if placed:
                out[k] = [0.0, 0.0, -1.0]
            elif np.abs(delta).max() > 1.0:
                out[k] = [*np.clip(delta, -1, 1), grip]
            elif held and np.abs(delta).max() > 1e-3:
                out[k] = [*delta, 1.0]
            else:
                out[k] = [*delta, -1.0 if held else 1.0]  # release at the target / grasp at the block
        return out, None


def test_executor_on_a_vector_env_with_batched_policies(server3):
    venv = gym.vector.SyncVectorEnv([lambda: gym.make(PLACE3)] * 2)
    env = LearnedRewardVector(venv, server3.target, "stub-place3")
    executor = SequentialExecutor(env, [ObsPlacer(m) for m in range(3)])
    executor.reset(seed=[HELD_OUT[0], HELD_OUT[1]])
    done_at = [None, None]  # step of each sub-env's first successful termination
    for _ in range(300):
        _, _, term, _, info = executor.step()
        for i in range(2):
            if done_at[i] is None and term[i] and info["success"][i] and info["task_done"][i]:
                done_at[i] = executor.stats.steps
        if None not in done_at:
            break
    assert None not in done_at, f"first successes {done_at}, switches {executor.stats.switches}"
    per_env = {
        i: [(s.from_subtask, s.to_subtask) for s in executor.stats.switches if s.env_index == i and s.step <= done_at[i]] for i in range(2)
    }
    assert per_env == {0: [(0, 1), (1, 2)], 1: [(0, 1), (1, 2)]}, per_env
    env.close()
