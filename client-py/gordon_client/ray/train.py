"""Distributed SAC on Ray: N env-runner actors step their envs (every reward from the
gordon service) and one learner (stable-baselines3's SAC, in this process) trains on
their transitions.

    python -m gordon_client.ray.train --address local --env gordon/StubPlace1-v0 --task stub-place1 \\
        --server ipv4:127.0.0.1:50051,127.0.0.1:50052 --env-runners 4 --steps 20000 --out runs/ray-sac

Why SB3 fed by Ray actors and not RLlib's SAC: the learner, its replay buffer, checkpoints,
``episodes.csv`` and TensorBoard are then exactly the single-machine worker's
(:mod:`gordon_client.maniskill.train_sac`), the runners are ordinary Python objects that
also run without Ray, and the reward path (``LearnedReward`` over a ``RewardClient`` or a
``ReplicaClient``) is the one the rest of the project tests. Each round, the learner
broadcasts its actor's weights, every runner collects ``--rollout`` steps with them, the
learner adds the transitions to its buffer and takes ``utd × new steps`` gradient steps.
With ``--overlap`` the next round is started before those gradient steps, so stepping and
learning run at once (on other cores), the runners' policy one round older.

``--address local`` starts a Ray instance on 127.0.0.1 with ``--num-cpus``; ``auto`` joins
a running cluster; ``none`` runs the runners in this process, one after the other, without
Ray (what one run of :mod:`.grid` does, and the single-process reference of the Ray
overhead benchmark). ``--reward env`` trains on the env's own reward (no server).
``--server`` takes any gRPC target; a list of replicas
(``ipv4:H:P1,H:P2``) gives each runner a ReplicaClient (episodes pinned to a replica,
failover when one dies). Outputs in ``OUT``: ``episodes.csv``, SB3's ``progress.csv`` and
TensorBoard, ``checkpoint/`` (resumable: the same command resumes a cut-off run, see
:mod:`gordon_client.maniskill.checkpoint`), ``summary.json`` with ``env_steps`` and
``frames_scored``.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
import time
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from ..maniskill.checkpoint import keep_rows_until, latest_checkpoint, save_checkpoint
from .runner import EnvRunner

#: Episodes (this session's) behind the summary's ``recent_success``.
RECENT = 20
EPISODE_FIELDS = ["episode", "env_steps", "runner", "length", "train_return", "env_return", "success"]


class SpacesEnv(gym.Env):
    """The runners' spaces, for the learner's SAC (it never steps an env itself)."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        raise RuntimeError("the learner does not step envs; the runners do")

    def step(self, action: Any):
        raise RuntimeError("the learner does not step envs; the runners do")


def start_ray(address: str, num_cpus: int) -> Any:
    import ray

    if address == "local":
        ray.init(num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    return ray


def runner_cpus(a: argparse.Namespace) -> float:
    """Each actor's CPU request: Ray places an actor only where its CPUs are free, so
    more runners than a local instance's CPUs allow would wait forever."""
    if a.runner_cpus is not None:
        return float(a.runner_cpus)
    return min(0.5, a.num_cpus / a.env_runners) if a.address == "local" else 0.5


class RunnerPool:
    """The env runners: Ray actors (``ray`` given), or plain objects stepped in turn."""

    def __init__(self, ray: Any | None, make: list[dict[str, Any]], cpus: float = 0.5) -> None:
        self.ray = ray
        if ray is None:
            self.runners: list[Any] = [EnvRunner(**kw) for kw in make]
        else:
            remote = ray.remote(num_cpus=cpus)(EnvRunner)
            self.runners = [remote.remote(**kw) for kw in make]

    def __len__(self) -> int:
        return len(self.runners)

    def spaces(self) -> tuple[gym.Space, gym.Space]:
        r = self.runners[0]
        return r.spaces() if self.ray is None else self.ray.get(r.spaces.remote())

    def start(self, actor: Any, steps: int) -> Any:
        """Starts a round: every runner's ``steps`` steps with the actor's weights as they
        are now (None: random actions); :meth:`wait` returns its batches."""
        if self.ray is None:
            # Copies: the learner may train before the round is stepped (in wait).
            weights = None if actor is None else {k: v.detach().clone() for k, v in actor.state_dict().items()}
            return (weights, steps)
        weights = None if actor is None else self.ray.put({k: v.cpu() for k, v in actor.state_dict().items()})
        return [r.collect.remote(weights, steps) for r in self.runners]

    def wait(self, round_: Any) -> list[Any]:
        if self.ray is None:
            weights, steps = round_
            return [r.collect(weights, steps) for r in self.runners]
        return self.ray.get(round_)

    def close(self) -> None:
        if self.ray is None:
            for r in self.runners:
                r.close()
        else:
            self.ray.get([r.close.remote() for r in self.runners])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.ray.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--address", default="local", help="'local' (a Ray instance on 127.0.0.1), a cluster address ('auto'), or 'none' (no Ray)"
    )
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    p.add_argument("--env", required=True, help="gordon/StubPlace1-v0 or a ManiSkill3 id")
    p.add_argument("--task", required=True)
    p.add_argument("--reward", choices=("learned", "env"), default="learned", help="env: the env's own reward, no server")
    p.add_argument("--server", help="gRPC target, or ipv4:H:P1,H:P2 for replicas (--reward learned)")
    p.add_argument("--env-runners", type=int, default=2)
    p.add_argument(
        "--runner-cpus",
        type=float,
        help="Ray CPUs per runner actor (default 0.5; on a local instance at most --num-cpus / --env-runners, so all fit)",
    )
    p.add_argument("--steps", type=int, default=20_000, help="env steps, all runners together")
    p.add_argument("--rollout", type=int, default=25, help="env steps per runner per round")
    p.add_argument("--utd", type=float, default=0.25, help="gradient steps per env step (0: collect only)")
    p.add_argument("--learning-starts", type=int, default=500)
    p.add_argument(
        "--overlap",
        action="store_true",
        help="the runners step the next round while the learner trains (with the weights from before that training)",
    )
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--net", type=int, nargs="+", default=[256, 256])
    p.add_argument("--gamma", type=float, default=0.8)
    p.add_argument("--max-episode-steps", type=int)
    p.add_argument("--checkpoint-every", type=int, default=5_000, help="env steps (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args(argv)
    if a.reward == "learned" and a.server is None:
        p.error("--reward learned needs --server")

    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    resume = latest_checkpoint(a.out)
    ray = start_ray(a.address, a.num_cpus) if a.address != "none" else None
    try:
        # A resumed run's new episodes get new ids (the server forgot the cut-off ones).
        tag = "" if resume is None else f"-r{resume.env_steps}"
        runners = RunnerPool(
            ray,
            [
                {
                    "env_id": a.env,
                    "server": a.server if a.reward == "learned" else None,
                    "task": a.task,
                    "seed": a.seed * 1000 + k + (resume.env_steps if resume else 0),
                    "prefix": f"ray-{a.seed}-{k}{tag}",
                    "net": a.net,
                    "max_episode_steps": a.max_episode_steps,
                }
                for k in range(a.env_runners)
            ],
            runner_cpus(a),
        )
        env = SpacesEnv(*runners.spaces())
        if resume is None:
            model = SAC(
                "MlpPolicy",
                env,
                learning_starts=0,
                batch_size=a.batch_size,
                gamma=a.gamma,
                policy_kwargs={"net_arch": a.net},
                seed=a.seed,
                device="cpu",
                buffer_size=max(a.steps, 1000),
            )
            logged = 0
        else:
            model = SAC.load(resume.policy, env=env, device="cpu")
            model.load_replay_buffer(resume.replay_buffer)
            logged = keep_rows_until(a.out / "episodes.csv", resume.env_steps)
            if (a.out / "progress.csv").is_file():
                (a.out / "progress.csv").rename(a.out / f"progress.{resume.env_steps}.csv")
            print(f"resuming {a.out} at env step {resume.env_steps} ({logged} episodes logged)", flush=True)
        model.set_logger(configure(str(a.out), ["csv", "tensorboard"]))
        summary = learn(a, runners, model, logged)
        summary["resumed_at"] = resume.env_steps if resume is not None else None
        runners.close()
    finally:
        if ray is not None:
            ray.shutdown()
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary), flush=True)
    return 0


def learn(a: argparse.Namespace, runners: RunnerPool, model: Any, logged: int) -> dict[str, Any]:
    """Rounds of (broadcast weights, collect, add, train) until ``a.steps``."""
    from tqdm import tqdm

    new = logged == 0
    f = (a.out / "episodes.csv").open("w" if new else "a", newline="")
    w = csv.writer(f)
    if new:
        w.writerow(EPISODE_FIELDS)
    episodes, frames, t0 = logged, [0] * len(runners), time.perf_counter()
    recent: deque[bool] = deque(maxlen=RECENT)
    start = int(model.num_timesteps)
    warmed: tuple[int, float] | None = None
    next_checkpoint = (start // a.checkpoint_every + 1) * a.checkpoint_every if a.checkpoint_every else None
    bar = tqdm(total=a.steps, initial=start, desc=f"ray SAC {a.env}", unit="step")

    def round_at(done: int) -> Any:
        per = min(a.rollout, max((a.steps - done) // len(runners), 1))
        return runners.start(None if done < a.learning_starts else model.policy.actor, per)

    pending = round_at(start) if start < a.steps else None
    while pending is not None:
        batches = runners.wait(pending)
        pending = None
        for k, b in enumerate(batches):
            add(model, b)
            frames[k] = b.frames_scored
            for ep in b.episodes:
                w.writerow(
                    [
                        episodes,
                        model.num_timesteps,
                        k,
                        ep["length"],
                        round(ep["train_return"], 5),
                        round(ep["env_return"], 5),
                        ep["success"],
                    ]
                )
                episodes += 1
                recent.append(bool(ep["success"]))
        f.flush()
        steps = sum(len(b.rewards) for b in batches)
        model.num_timesteps += steps
        bar.update(steps)
        if warmed is None:
            # Rate from here: the first round also waits for the runners' start-up.
            warmed = (int(model.num_timesteps), time.perf_counter())
        more = model.num_timesteps < a.steps
        if more and a.overlap:
            # The runners step the next round while the learner trains on this one.
            pending = round_at(int(model.num_timesteps))
        if a.utd > 0 and model.num_timesteps >= a.learning_starts and model.replay_buffer.size() >= a.batch_size:
            model.train(gradient_steps=max(int(round(a.utd * steps)), 1), batch_size=a.batch_size)
            model.logger.dump(model.num_timesteps)
        if next_checkpoint is not None and model.num_timesteps >= next_checkpoint:
            save_checkpoint(model, a.out)
            next_checkpoint += a.checkpoint_every
        if more and pending is None:
            pending = round_at(int(model.num_timesteps))
    bar.close()
    f.close()
    end = time.perf_counter()
    wall = end - t0
    rated = model.num_timesteps - warmed[0] if warmed is not None else 0
    model.save(a.out / "sac_final")
    return {
        "env": a.env,
        "task": a.task,
        "reward": a.reward,
        "seed": a.seed,
        "env_runners": len(runners),
        "env_steps": int(model.num_timesteps),
        "episodes": episodes,
        "frames_scored": sum(frames),
        "wall_s": round(wall, 1),
        # After the first round (actors started); None when the run had one round.
        "env_steps_per_s": round(rated / (end - warmed[1]), 1) if warmed is not None and rated > 0 else None,
        "recent_success": float(np.mean(recent)) if recent else 0.0,
        "model": str(a.out / "sac_final.zip"),
    }


def add(model: Any, b: Any) -> None:
    """One runner's transitions into the learner's replay buffer (SB3 handles a
    time-limit truncation as not-done through ``TimeLimit.truncated``)."""
    for i in range(len(b.rewards)):
        done = bool(b.terminated[i] or b.truncated[i])
        info = {"TimeLimit.truncated": bool(b.truncated[i] and not b.terminated[i])}
        model.replay_buffer.add(b.obs[i][None], b.next_obs[i][None], b.actions[i][None], np.array([b.rewards[i]]), np.array([done]), [info])


if __name__ == "__main__":
    sys.exit(main())
