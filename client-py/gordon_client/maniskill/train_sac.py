"""SAC on a ManiSkill3 task whose rewards all come from the GORDON service.

    python -m gordon_client.maniskill.train_sac --env StackCube-v1 --server 127.0.0.1:50051 \\
        --task stackcube --steps 50000 --num-envs 2 --out runs/stackcube-learned

stable-baselines3 SAC on state observations over ``--num-envs`` CPU envs in spawned
processes (:func:`~.envs.make_vector_env`). ``--reward learned`` (the default) wraps the
vector in :class:`~gordon_client.wrappers.LearnedRewardVector`: each step every sub-env's scene
goes to the service in one ``Score`` call and the service's reward is what SAC learns
from. ``--reward env`` trains on the simulator's dense reward (the oracle baseline). Either
way the env's own dense return and success are logged, per episode, to
``OUT/episodes.csv``, and SB3's progress to ``OUT/progress.csv`` and TensorBoard
(events in ``OUT``); checkpoints go to ``OUT/checkpoints``; ``OUT/summary.json`` has the totals.

Long-horizon tasks with subtask bundles: ``--subtask M --demos DIR`` trains subpolicy M
from the demos' simulator states at the discovered end of subtask M − 1 (robot joints
perturbed), rewarded by subtask M's model; compose the subpolicies with
``python -m gordon_client.maniskill.evaluate --policy P0 --policy P1 ...``.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from .envs import TASKS, make_vector_env


def _episode_logger(out: pathlib.Path, n: int) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeLogger(BaseCallback):
        """Per episode: the training return, the env's dense return, success (at the end
        and ever), length. Written to episodes.csv and SB3's logger."""

        def __init__(self) -> None:
            super().__init__()
            self.train_ret = np.zeros(n)
            self.env_ret = np.zeros(n)
            self.length = np.zeros(n, dtype=np.int64)
            self.ever = np.zeros(n, dtype=bool)
            self.episodes: list[dict[str, Any]] = []
            self._f = (out / "episodes.csv").open("w", newline="")
            self._w = csv.writer(self._f)
            self._w.writerow(["episode", "env_steps", "length", "train_return", "env_return", "success", "success_once"])

        def _on_step(self) -> bool:
            rewards = self.locals["rewards"]
            dones = self.locals["dones"]
            for i, info in enumerate(self.locals["infos"]):
                last = info.get("final_info", info) if dones[i] else info
                self.train_ret[i] += float(rewards[i])
                self.env_ret[i] += float(last.get("env_reward", 0.0))
                self.length[i] += 1
                self.ever[i] |= bool(last.get("success", False))
                if dones[i]:
                    ep = {
                        "episode": len(self.episodes),
                        "env_steps": int(self.num_timesteps),
                        "length": int(self.length[i]),
                        "train_return": round(float(self.train_ret[i]), 5),
                        "env_return": round(float(self.env_ret[i]), 5),
                        "success": bool(last.get("success", False)),
                        "success_once": bool(self.ever[i]),
                    }
                    self.episodes.append(ep)
                    self._w.writerow(ep.values())
                    self._f.flush()
                    recent = self.episodes[-20:]
                    self.logger.record("rollout/env_return", float(np.mean([e["env_return"] for e in recent])))
                    self.logger.record("rollout/train_return", float(np.mean([e["train_return"] for e in recent])))
                    self.logger.record("rollout/success", float(np.mean([e["success"] for e in recent])))
                    self.logger.record("rollout/success_once", float(np.mean([e["success_once"] for e in recent])))
                    self.train_ret[i] = self.env_ret[i] = 0.0
                    self.length[i] = 0
                    self.ever[i] = False
            return True

        def _on_training_end(self) -> None:
            self._f.close()

    return EpisodeLogger()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.train_sac", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(TASKS))
    p.add_argument("--server", default="127.0.0.1:50051", help="reward service address (--reward learned)")
    p.add_argument("--task", help="served task name (default: the env's, e.g. stackcube)")
    p.add_argument("--reward", choices=("learned", "env"), default="learned")
    p.add_argument("--steps", type=int, default=50_000, help="env steps (all sub-envs together)")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--control-mode", default="pd_joint_delta_pos")
    p.add_argument("--max-episode-steps", type=int, default=100)
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--buffer-size", type=int, default=300_000)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.8, help="ManiSkill's SAC baselines use 0.8 for short horizons")
    p.add_argument("--net", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between checkpoints (0: none)")
    p.add_argument("--subtask", type=int, help="train subpolicy M (needs --demos and a subtask bundle)")
    p.add_argument("--demos", type=pathlib.Path, help="demo collection (demos.jsonl + states.npz) for subtask start states")
    p.add_argument("--qpos-noise", type=float, default=0.02, help="start-state perturbation of the robot's joints (rad)")
    a = p.parse_args(argv)
    if a.subtask is not None and (a.demos is None or a.reward != "learned"):
        p.error("--subtask needs --demos and --reward learned")

    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import configure

    from .sb3_vec_env import SB3VecEnv
    from .session import worker_session

    a.out.mkdir(parents=True, exist_ok=True)
    with worker_session(a.server if a.reward == "learned" else None, a.env, a.task) as session:
        task = session.task
        env_kwargs: dict[str, Any] = {"control_mode": a.control_mode, "max_episode_steps": a.max_episode_steps}
        if session.client is not None and a.subtask is not None:
            from .starts import subtask_start_states

            env_kwargs["start_states"] = subtask_start_states(session.client, task, a.demos, a.subtask)
            env_kwargs["qpos_noise"] = a.qpos_noise
            print(f"subtask {a.subtask}: {len(env_kwargs['start_states'])} start states from {a.demos}", flush=True)
        vec = session.wrap(make_vector_env(a.env, a.num_envs, **env_kwargs), subtask=a.subtask, episode_prefix=f"sac-{a.seed}")
        env = SB3VecEnv(vec)
        try:
            env.seed(a.seed)
            model = SAC(
                "MlpPolicy",
                env,
                learning_rate=a.learning_rate,
                buffer_size=a.buffer_size,
                learning_starts=a.learning_starts,
                batch_size=a.batch_size,
                gamma=a.gamma,
                train_freq=1,
                gradient_steps=1,
                policy_kwargs={"net_arch": a.net},
                seed=a.seed,
                device="cpu",
                verbose=0,
            )
            model.set_logger(configure(str(a.out), ["csv", "tensorboard"]))
            episodes = _episode_logger(a.out, a.num_envs)
            callbacks: list[Any] = [episodes]
            if a.checkpoint_every > 0:
                every = max(a.checkpoint_every // a.num_envs, 1)
                callbacks.append(CheckpointCallback(every, str(a.out / "checkpoints"), name_prefix="sac"))
            t0 = time.perf_counter()
            model.learn(total_timesteps=a.steps, callback=CallbackList(callbacks), progress_bar=True)
            wall = time.perf_counter() - t0
            model.save(a.out / "sac_final")
        finally:
            env.close()
        eps = episodes.episodes
        recent = eps[-20:]
        summary = {
            "env": a.env,
            "task": task,
            "reward": a.reward,
            "subtask": a.subtask,
            "env_steps": int(model.num_timesteps),
            "episodes": len(eps),
            "wall_s": round(wall, 1),
            "env_steps_per_s": round(model.num_timesteps / wall, 1),
            "frames_scored": session.frames_scored,
            "recent_success": float(np.mean([e["success"] for e in recent])) if recent else 0.0,
            "recent_env_return": float(np.mean([e["env_return"] for e in recent])) if recent else 0.0,
            "model": str(a.out / "sac_final.zip"),
        }
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
