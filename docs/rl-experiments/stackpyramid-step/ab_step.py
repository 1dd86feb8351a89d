"""A/B in one process: ManiSkillEnv.step on StackPyramid-v1 with the old predicates (five grasp
queries, no per-step memo) and the new ones, in alternating blocks of 50 steps.

    git show 7561c66^:client-py/gordon_client/maniskill/stages.py > /tmp/stages_old.py
    .venv/bin/python docs/rl-experiments/stackpyramid-step/ab_step.py /tmp/stages_old.py
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
import time

import numpy as np

sys.path.insert(0, "client-py")

import gordon_client.maniskill.envs as envs  # noqa: E402
import gordon_client.maniskill.stages as stages  # noqa: E402


def main() -> None:
    spec = importlib.util.spec_from_file_location("gordon_client.maniskill.stages_old", sys.argv[1])
    assert spec is not None and spec.loader is not None
    old = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(old)
    new_fn, new_memo = stages.HIDDEN_STAGES["StackPyramid-v1"], envs.one_grasp_query_per_object
    env = envs.make_env("StackPyramid-v1", max_episode_steps=50)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {"old": [], "new": []}
    for block in range(12):
        which = "old" if block % 2 == 0 else "new"
        stages.HIDDEN_STAGES["StackPyramid-v1"] = old._stack_pyramid if which == "old" else new_fn
        envs.one_grasp_query_per_object = (lambda u: contextlib.nullcontext()) if which == "old" else new_memo
        for _ in range(50):
            a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(a)
            times[which].append(time.perf_counter() - t0)
            if terminated or truncated:
                env.reset()
    o, n = np.median(times["old"]) * 1e3, np.median(times["new"]) * 1e3
    print(f"median ms per step: old {o:.2f}, new {n:.2f}, ratio {o / n:.2f} ({len(times['old'])} + {len(times['new'])} steps)")


if __name__ == "__main__":
    main()
