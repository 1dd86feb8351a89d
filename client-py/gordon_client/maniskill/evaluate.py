"""Success rates of trained policies with the simulator's predicates.

    python -m gordon_client.maniskill.evaluate --env StackCube-v1 --policy runs/sc/sac_final.zip \\
        --episodes 20 --seeds 0 1 2

Full-task success (at the episode's end, and ever during it) and the cumulative per-stage
rates (S1, S1→S2, …, then success; see :func:`~.stages.cumulative_stages`), per seed and
as mean ± std over seeds. With several ``--policy`` (one per subtask) the
:class:`~gordon_client.executor.SequentialExecutor` chains them on the service's
``subtask_done`` (so ``--server`` is needed), and with ``--demos`` the arm is moved to each
next subpolicy's start configuration by motion planning (mplib) between subtasks. With
``--server`` the learned return is reported too. Compare a learned-reward policy and the
env-reward oracle by evaluating both with the same seeds.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from .envs import TASKS, make_env
from .stages import STAGE_ORDER, cumulative_stages

EPISODE_SEED_STRIDE = 100_000


def stage_names(env_id: str) -> list[str]:
    order = STAGE_ORDER.get(env_id, [])
    names = ["→".join(f"S{j + 1}" for j in range(k + 1)) for k in range(len(order))]
    return names + ["success"]


def run_episode(env: Any, act: Any, seed: int, executor: Any = None) -> dict[str, Any]:
    if executor is not None:
        obs, info = executor.reset(seed=seed)
    else:
        obs, info = env.reset(seed=seed)
    stages, success = [info["stages"]], [info["success"]]
    env_ret = learned_ret = 0.0
    steps = 0
    while True:
        if executor is not None:
            obs, reward, term, trunc, info = executor.step()
        else:
            obs, reward, term, trunc, info = env.step(act(obs))
        steps += 1
        stages.append(info["stages"])
        success.append(info["success"])
        env_ret += float(info.get("env_reward", 0.0))
        learned_ret += float(info.get("learned_reward", 0.0))
        if term or trunc:
            break
    return {
        "seed": seed,
        "steps": steps,
        "success": bool(success[-1]),
        "success_once": any(success),
        "stages": cumulative_stages(env.unwrapped.spec.id, stages, success),
        "env_return": env_ret,
        "learned_return": learned_ret,
        "switches": [(s.step, s.from_subtask, s.to_subtask) for s in executor.stats.switches] if executor is not None else [],
    }


def summarise(env_id: str, episodes: list[dict[str, Any]], seeds: list[int]) -> dict[str, Any]:
    names = stage_names(env_id)
    per_seed = []
    for s in seeds:
        eps = [e for e in episodes if e["run_seed"] == s]
        row: dict[str, Any] = {"seed": s, "episodes": len(eps), "success": float(np.mean([e["success"] for e in eps]))}
        row["success_once"] = float(np.mean([e["success_once"] for e in eps]))
        row["stages"] = {n: float(np.mean([e["stages"][k] for e in eps])) for k, n in enumerate(names)}
        row["env_return"] = float(np.mean([e["env_return"] for e in eps]))
        per_seed.append(row)

    def ms(values: list[float]) -> dict[str, float]:
        return {"mean": float(np.mean(values)), "std": float(np.std(values))}

    return {
        "success": ms([r["success"] for r in per_seed]),
        "success_once": ms([r["success_once"] for r in per_seed]),
        "stages": {n: ms([r["stages"][n] for r in per_seed]) for n in names},
        "env_return": ms([r["env_return"] for r in per_seed]),
        "per_seed": per_seed,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(TASKS))
    p.add_argument("--policy", action="append", default=[], help="SB3 SAC .zip; repeat per subtask (in order)")
    p.add_argument("--random", action="store_true", help="random actions instead of a policy (a floor to compare with)")
    p.add_argument("--episodes", type=int, default=20, help="per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--server", help="reward service (needed with several policies; adds the learned return)")
    p.add_argument("--task", help="served task name (default: the env's)")
    p.add_argument("--demos", type=pathlib.Path, help="demo collection: subtask start configurations for repositioning")
    p.add_argument("--control-mode", default="pd_joint_delta_pos")
    p.add_argument("--max-episode-steps", type=int, default=100)
    p.add_argument("--out", type=pathlib.Path, help="write the report (JSON) here")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if not a.policy and not a.random:
        p.error("give --policy (one per subtask) or --random")
    if len(a.policy) > 1 and not a.server:
        p.error("several policies are chained on the service's subtask signal: give --server")

    from stable_baselines3 import SAC

    from ..executor import SequentialExecutor
    from .session import worker_session

    steps = a.max_episode_steps * max(len(a.policy), 1)
    with worker_session(a.server, a.env, a.task) as session:
        task, client = session.task, session.client
        env: Any = session.wrap(make_env(a.env, control_mode=a.control_mode, max_episode_steps=steps), episode_prefix="eval")
        try:
            policies = [SAC.load(path, device="cpu") for path in a.policy]
            executor = None
            reposition = None
            if len(policies) > 1:
                if a.demos is not None:
                    from .reposition import MotionPlannedReposition
                    from .starts import joint_positions, subtask_start_states

                    assert client is not None  # several policies need --server (checked above)
                    targets = {
                        m: joint_positions(env, subtask_start_states(client, task, a.demos, m)).mean(axis=0)
                        for m in range(1, len(policies))
                    }
                    reposition = MotionPlannedReposition(targets)
                executor = SequentialExecutor(env, policies, reposition=reposition)

            def act(obs: np.ndarray) -> np.ndarray:
                if a.random:
                    return env.action_space.sample()
                return policies[0].predict(obs, deterministic=True)[0]

            episodes = []
            t0 = time.perf_counter()
            total = a.episodes * len(a.seeds)
            with tqdm(total=total, desc=f"evaluate {a.env}", disable=a.no_progress) as bar:
                for s in a.seeds:
                    env.action_space.seed(s)
                    for i in range(a.episodes):
                        ep = run_episode(env, act, s * EPISODE_SEED_STRIDE + i, executor)
                        ep["run_seed"] = s
                        episodes.append(ep)
                        bar.update(1)
            report = {
                "env": a.env,
                "policies": a.policy or ["random"],
                "trained_on": [_trained_on(pathlib.Path(x)) for x in a.policy],
                "episodes_per_seed": a.episodes,
                "seeds": a.seeds,
                "wall_s": round(time.perf_counter() - t0, 1),
                **summarise(a.env, episodes, a.seeds),
                "repositions": reposition.log if reposition is not None else [],
            }
        finally:
            env.close()
        if client is not None:
            report["frames_scored"] = client.frames_scored
    text = json.dumps(report, indent=2)
    if a.out:
        a.out.write_text(text + "\n")
    print(json.dumps({k: report[k] for k in ("env", "policies", "success", "stages")}, ensure_ascii=False))
    return 0


def _trained_on(policy: pathlib.Path) -> str | None:
    """The reward a policy was trained on, from its run's summary.json when there."""
    for d in (policy.parent, policy.parent.parent):
        f = d / "summary.json"
        if f.exists():
            return json.loads(f.read_text()).get("reward")
    return None


if __name__ == "__main__":
    sys.exit(main())
