"""A stub-env worker whose rewards come from the GORDON service.

    python -m gordon_client.stub.worker --target 127.0.0.1:50051 --env gordon/StubPlace1-v0 --task stub-place1

Runs episodes with the scripted demonstrator (``--policy scripted``) or random actions
through ``LearnedReward`` and prints, per step, the learned reward, the goal probability
and the env's own success.
"""

from __future__ import annotations

import argparse
import sys
from typing import cast

import gymnasium as gym
import numpy as np

from ..executor import SequentialExecutor
from ..replicas import connect
from ..wrappers import LearnedReward
from . import STUB_ENVS, register_envs
from .env import StubPlaceEnv
from .scripted import ScriptedPlacer, ScriptedSubpolicy, failure_plan, success_plan


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.stub.worker", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--target", default="127.0.0.1:50051")
    p.add_argument("--env", default="gordon/StubPlace1-v0", choices=sorted(STUB_ENVS))
    p.add_argument("--task", default="stub-place1")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument(
        "--policy",
        choices=("scripted", "failure", "random", "executor"),
        default="scripted",
        help="executor: one scripted subpolicy per subtask, switched on the service's subtask_done",
    )
    p.add_argument("--every", type=int, default=1, help="print every N-th step")
    p.add_argument(
        "--replicas",
        action="store_true",
        help="--target names several replicas (ipv4:H:P1,H:P2, or dns:///NAME:PORT for every address of NAME): "
        "each episode on one of them, moved to another if it dies",
    )
    a = p.parse_args(argv)
    register_envs()
    env = LearnedReward(gym.make(a.env), connect(a.target, replicas=a.replicas), a.task)
    if a.policy == "executor":
        return run_executor(env, a)
    for ep in range(a.episodes):
        seed = a.seed + ep
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        base = cast(StubPlaceEnv, env.unwrapped)
        if a.policy == "scripted":
            policy = ScriptedPlacer(base, success_plan(base, rng), rng)
            act = policy.act
        elif a.policy == "failure":
            policy = ScriptedPlacer(base, failure_plan(base, "stops_early", rng), rng)
            act = policy.act
        else:
            act = env.action_space.sample
        ret, t, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act())
            t += 1
            ret += reward
            done = terminated or truncated
            if t % a.every == 0 or done:
                print(
                    f"episode {ep} step {t:3d}  reward {reward:+8.4f}  goal_prob {info['goal_prob']:.3f}  goal {info['goal']!s:5}  "
                    f"env_success {info['success']!s:5}  (model v{info['model_version']})",
                    flush=True,
                )
        print(f"episode {ep} done after {t} steps: return {ret:+.3f}, env success {info['success']}", flush=True)
    env.close()
    return 0


def run_executor(env: LearnedReward, a: argparse.Namespace) -> int:
    n = cast(StubPlaceEnv, env.unwrapped).n_stages
    for ep in range(a.episodes):
        seed = a.seed + ep
        executor = SequentialExecutor(env, [ScriptedSubpolicy(env, m, seed) for m in range(n)])
        obs, info = executor.reset(seed=seed)
        t, done = 0, False
        while not done:
            obs, reward, terminated, truncated, info = executor.step()
            t += 1
            done = terminated or truncated
            if t % a.every == 0 or done or info["subtask_done"]:
                flag = "  <- subtask done" if info["subtask_done"] else ""
                print(
                    f"episode {ep} step {t:3d}  subtask {info['subtask']}  reward {reward:+8.4f}  goal_prob {info['goal_prob']:.3f}  "
                    f"env_success {info['success']!s:5}  task_done {info['task_done']!s:5}{flag}",
                    flush=True,
                )
        switches = [(s.step, s.to_subtask) for s in executor.stats.switches]
        print(
            f"episode {ep} done after {t} steps: env success {info['success']}, task_done {info['task_done']}, switches {switches}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
