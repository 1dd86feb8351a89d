"""The stub environments: gymnasium API, scene in info, grasping, predicates, failures,
vectorisation with the learned reward batched per step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gordon_client  # noqa: F401  (registers the envs)
from gordon_client import RewardClient
from gordon_client.stub.env import StubPlaceEnv
from gordon_client.stub.scripted import FAILURE_MODES, ScriptedPlacer, demo_episode, failure_episode, success_plan
from gordon_client.wrappers import LearnedReward, LearnedRewardVector


@pytest.mark.parametrize("env_id", ["gordon/StubPlace1-v0", "gordon/StubPlace3-v0"])
def test_gymnasium_api(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    _, info = env.reset(seed=0)
    robots = [o for o in info["scene"] if o["robot"]]
    assert [o["id"] for o in robots] == ["gripper"]
    n = env.unwrapped.n_blocks
    assert len(info["scene"]) == 1 + (n + 1) + n  # gripper, blocks + distractor, regions
    assert all(len(o["center"]) == 2 and len(o["half_extents"]) == 2 for o in info["scene"])
    assert set(info["stages"]) == set(env.unwrapped.stage_names) and not info["success"]


def test_block_moves_with_a_closed_gripper():
    env = StubPlaceEnv(1)
    env.reset(seed=1)
    env.gripper = env.blocks[0].copy()
    env.step(np.array([0.0, 0.0, 1.0]))
    assert env.held == 0
    before = env.blocks[0].copy()
    env.step(np.array([1.0, 0.0, 1.0]))
    assert env.blocks[0][0] == pytest.approx(before[0] + 0.03)
    env.step(np.array([1.0, 0.0, -1.0]))  # open: released, stays
    released = env.blocks[0].copy()
    env.step(np.array([1.0, 0.0, -1.0]))
    assert np.array_equal(env.blocks[0], released)


def test_success_predicate_is_state_based():
    env = StubPlaceEnv(1)
    env.reset(seed=2)
    env.blocks[0] = env.regions[0]
    assert env.stages() == {"red_block_in_red_region": True} and env.success()
    env.blocks[1] = env.regions[0] + 0.01  # distractor in the region: not a success
    assert not env.success()


@pytest.mark.parametrize("n", [1, 3])
def test_demos_succeed_with_annotated_stages_and_failures_do_not(n):
    env = gym.make(f"gordon/StubPlace{n}-v0")
    frames = demo_episode(env, 11, "d")
    assert frames[-1]["success"] and not frames[0]["success"]
    ends = [next(t for t, f in enumerate(frames) if f["stages"][s]) for s in env.unwrapped.stage_names]
    assert ends == sorted(ends), "stages are achieved in order"
    for mode in FAILURE_MODES[n]:
        fails, m = failure_episode(env, 12, "f", mode)
        assert m == mode and not any(f["success"] for f in fails)
        assert len(fails) == len(demo_episode(env, 12, "d"))


def test_stage_start_states_are_perturbed():
    env = StubPlaceEnv(3)
    _, info = env.reset(seed=3, options={"start_stage": 2})
    assert info["stage_index"] == 2 and info["stages"]["red_block_in_red_region"]


class CountingClient(RewardClient):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls = 0

    def score(self, task, frames, **kw):
        self.calls += 1
        return super().score(task, frames, **kw)


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_vector_env_is_scored_in_one_call_per_step(server, kind):
    # "module:id" makes each spawned worker import gordon_client (which registers the envs).
    fns = [lambda: gym.make("gordon_client:gordon/StubPlace1-v0", max_episode_steps=15)] * 3
    venv = gym.vector.SyncVectorEnv(fns) if kind == "sync" else gym.vector.AsyncVectorEnv(fns, context="spawn")
    client = CountingClient(server.target)
    with pytest.warns(DeprecationWarning, match="LearnedRewardVector"):
        env = LearnedReward(venv, client, "stub-place1")  # deprecated spelling of LearnedRewardVector
    assert isinstance(env, LearnedRewardVector)
    env.reset(seed=[1, 2, 3])
    steps, ended = 20, 0  # crosses the 15-step truncation: autoreset episodes start cleanly
    for _ in range(steps):
        _, rewards, term, trunc, infos = env.step(venv.action_space.sample())
        assert rewards.shape == (3,) and np.isfinite(rewards).all()
        assert infos["goal_prob"].shape == (3,) and "env_reward" in infos
        ended += int(np.sum(term | trunc))
    assert ended >= 3
    assert client.calls == 1 + steps
    env.close()


class _NoTermination(gym.Wrapper):
    """The stub ends its episode on success; here only the served goal flag may end one."""

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        return obs, reward, False, truncated, info


def test_end_on_goal_ends_only_that_sub_env_paying_the_goal_held(server):
    """Two stub sub-envs (same-step autoreset) under LearnedRewardVector, SB3VecEnv and
    EndOnGoal: sub-env 0 is driven to its goal by the scripted placer, sub-env 1 idles. On the
    step the served goal fires, only sub-env 0 is done (not truncated), paid r / (1 - gamma)
    for the served r, its terminal observation is the goal frame's and it starts a new
    episode (one reset frame scored) while sub-env 1's episode runs on."""
    from gymnasium.vector import AutoresetMode

    from gordon_client.maniskill.goal_end import EndOnGoal
    from gordon_client.maniskill.sb3_vec_env import SB3VecEnv

    fns = [lambda: _NoTermination(gym.make("gordon/StubPlace1-v0", max_episode_steps=200))] * 2
    venv = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    client = RewardClient(server.target)
    scored = LearnedRewardVector(venv, client, "stub-place1", episode_prefix="goal-end")
    env = EndOnGoal(SB3VecEnv(scored), gamma=0.8)
    env.seed(3)
    env.reset()
    base: StubPlaceEnv = venv.envs[0].unwrapped
    rng = np.random.default_rng(3)
    placer = ScriptedPlacer(base, success_plan(base, rng), rng)
    for _ in range(150):
        frames_before, episodes_before = client.frames_scored, list(scored._episode)
        act = placer.act() if not placer.done else np.array([0.0, 0.0, -1.0], dtype=np.float32)
        obs, rewards, dones, infos = env.step(np.stack([act, np.zeros(3, dtype=np.float32)]))
        assert not dones[1] and scored._episode[1] == episodes_before[1]
        if not dones[0]:
            assert not infos[0].get("goal", False)
            continue
        goal = infos[0]["final_info"]
        assert goal["goal"] and infos[0]["goal_end"] and not infos[0]["TimeLimit.truncated"]
        assert rewards[0] == pytest.approx(goal["learned_reward"] / (1 - 0.8), rel=1e-6)
        assert rewards[0] != pytest.approx(goal["learned_reward"], rel=1e-3)
        final_obs = infos[0]["terminal_observation"]
        gripper = next(o for o in goal["scene"] if o["robot"])
        assert np.allclose(final_obs[:2], gripper["center"], atol=1e-6), "the terminal observation is the goal frame's"
        assert np.array_equal(obs[0], base._obs()) and not np.array_equal(obs[0], final_obs), "sub-env 0 was not reset"
        assert scored._episode[0] != episodes_before[0]
        assert client.frames_scored == frames_before + 3, "two step frames and sub-env 0's reset frame"
        assert env.goal_ends == 1
        break
    else:
        raise AssertionError("the served goal never fired on the placed block")
    env.close()
