"""The vertical slice end to end: fresh stub demos → `gordon train` → `gordon serve` on an
ephemeral loopback port → stub env episodes through `LearnedReward`."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from gordon_client import RewardClient
from gordon_client.stub.scripted import FAILURE_MODES, ScriptedPlacer, demo_episode, failure_plan, success_plan
from gordon_client.wrappers import LearnedReward

from stats import spearman_with_time

ENV = "gordon/StubPlace1-v0"
TASK = "stub-place1"
# Failures replay the success seeds (one per failure mode), each cut to the length of the
# success from its seed, so the returns in ρ compare trajectories of equal length.
HELD_OUT_SEEDS = [50_000, 50_001, 50_002, 50_003]


def episode(env: LearnedReward, seed: int, plan, max_steps: int | None = None) -> dict:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    policy = ScriptedPlacer(env.unwrapped, plan(env.unwrapped, rng), rng)
    out = {"reward": [], "dense": [], "goal": [], "goal_prob": [], "success": [], "version": set()}
    beta = env.beta
    while True:
        _, reward, terminated, truncated, info = env.step(policy.act())
        out["reward"].append(reward)
        out["dense"].append(reward - beta * info["goal"])
        out["goal"].append(info["goal"])
        out["goal_prob"].append(info["goal_prob"])
        out["success"].append(info["success"])
        out["version"].add(info["model_version"])
        if terminated or truncated or (max_steps is not None and len(out["reward"]) >= max_steps):
            return out


@pytest.fixture(scope="module")
def env(server):
    e = LearnedReward(gym.make(ENV), server.target, TASK)
    e.beta = e.client.describe(TASK).beta
    yield e
    e.close()


@pytest.fixture(scope="module")
def successes(env):
    eps = [episode(env, s, success_plan) for s in HELD_OUT_SEEDS]
    assert all(e["success"][-1] for e in eps), "the scripted demonstrator must succeed"
    return eps


@pytest.fixture(scope="module")
def failures(env):
    plain = gym.make(ENV)
    eps = []
    for seed in HELD_OUT_SEEDS:
        length = len(demo_episode(plain, seed, "probe")) - 1
        for mode in FAILURE_MODES[1]:
            e = episode(env, seed, lambda base, rng, mode=mode: failure_plan(base, mode, rng), max_steps=length)
            assert not any(e["success"]), f"failure {mode} succeeded"
            e["mode"] = mode
            eps.append(e)
    return eps


def test_training_reports_metrics(trained):
    s = trained["summary"]
    assert s["rho"] is not None and s["rho"] < 1.0
    assert 0.0 < s["goal_threshold"] <= 1.0
    assert (trained["bundle"] / "manifest.json").is_file()


def test_reward_rises_along_held_out_successes(successes):
    for e in successes:
        rho_t = spearman_with_time(e["dense"])
        assert rho_t >= 0.8, f"Spearman(reward, t) = {rho_t:.3f}"
        assert e["dense"][-1] > e["dense"][0] + 0.5, "the goal must score well above the start"


def test_successes_are_discriminated_from_failures(successes, failures):
    r_pos = np.mean([sum(e["dense"]) for e in successes])
    r_neg = np.mean([sum(e["dense"]) for e in failures])
    rho = r_pos / r_neg
    assert rho < 0.9, f"rho = {rho:.3f} (R+ {r_pos:.2f}, R- {r_neg:.2f})"


def test_goal_fires_on_success_ends_and_never_on_failures(successes, failures):
    for e in successes:
        assert e["goal"][-1], f"goal did not fire on the final frame (p={e['goal_prob'][-1]:.3f})"
        assert not e["goal"][0]
    for e in failures:
        assert not any(e["goal"]), f"goal fired on a {e['mode']} failure (max p={max(e['goal_prob']):.3f})"


def test_every_result_carries_the_model_version(successes, failures, server):
    versions = set().union(*(e["version"] for e in successes + failures))
    assert versions == {"1"}


def test_nan_frame_fails_alone(server, trained):
    client = RewardClient(server.target)
    base = gym.make(ENV)
    _, info = base.reset(seed=77)
    frames = []
    for t in range(5):
        frames.append({"episode": "nan-batch", "step": t, "objects": [dict(o) for o in info["scene"]], "reset": t == 0})
        _, _, _, _, info = base.step(np.array([0.5, 0.1, -1.0]))
    frames[2]["objects"][1] = dict(frames[2]["objects"][1], center=[float("nan"), 0.3])
    results = client.score(TASK, frames)
    assert len(results) == 5
    assert results[2].error is not None and results[2].error.startswith("objects[1].center[0]"), results[2].error
    for i in (0, 1, 3, 4):
        assert results[i].error is None and math.isfinite(results[i].reward), results[i]
        assert results[i].version == "1" and len(results[i].model_hash) == 64
    assert client.health() == "SERVING"
    assert client.health("gordon.v1.RewardService") == "SERVING"


def test_stream_matches_unary_bit_for_bit(server):
    client = RewardClient(server.target)
    base = gym.make(ENV)
    _, info = base.reset(seed=78)
    rng = np.random.default_rng(78)
    policy = ScriptedPlacer(base.unwrapped, success_plan(base.unwrapped, rng), rng)
    scenes = [info["scene"]]
    for _ in range(30):
        _, _, term, _, info = base.step(policy.act())
        scenes.append(info["scene"])
        if term:
            break

    def frames(ep):
        return [{"episode": ep, "step": t, "objects": s, "reset": t == 0} for t, s in enumerate(scenes)]

    unary = client.score(TASK, frames("det-unary"))
    with client.stream(TASK) as stream:
        streamed = []
        fs = frames("det-stream")
        for i in range(0, len(fs), 7):  # several batches on one stream, in order
            streamed += stream.score(fs[i : i + 7])
    assert [r.reward for r in unary] == [r.reward for r in streamed]
    assert [r.goal_prob for r in unary] == [r.goal_prob for r in streamed]
    assert len({r.reward for r in unary}) > 1
