"""An env runner for distributed SAC (:mod:`.train`): one env (a stub env or a ManiSkill3
task) whose every reward comes from the gordon service, stepped with the learner's latest
policy; it returns transitions and the episodes that ended. Plain Python: ``train`` makes
it a Ray actor (``ray.remote(EnvRunner)``), and it runs as it is without Ray. With no
server it trains on the env's own reward (the oracle baseline)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ..replicas import connect
from ..wrappers import LearnedReward


def make_env(env_id: str, max_episode_steps: int | None) -> gym.Env:
    """A stub env (``gordon/...``) or a ManiSkill3 task (needs the maniskill extra)."""
    if env_id.startswith("gordon/"):
        from ..stub import register_envs

        register_envs()
        kwargs: dict[str, Any] = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
        return gym.make(env_id, **kwargs)
    from ..maniskill.envs import make_env as make_maniskill

    return make_maniskill(env_id, max_episode_steps=max_episode_steps)


@dataclass
class Batch:
    """What one ``collect`` call returns."""

    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    #: Ended episodes: length, training (served) return, env return, success.
    episodes: list[dict[str, Any]] = field(default_factory=list)
    frames_scored: int = 0


class EnvRunner:
    def __init__(
        self,
        env_id: str,
        server: str | None,
        task: str,
        *,
        seed: int,
        prefix: str,
        net: list[int],
        max_episode_steps: int | None = None,
    ) -> None:
        import torch

        torch.set_num_threads(1)
        env = make_env(env_id, max_episode_steps)
        # A list of replicas (ipv4:H:P1,H:P2) or every address of a dns: name: a ReplicaClient.
        self.client = connect(server, replicas=server.startswith("dns:")) if server is not None else None
        self.env = LearnedReward(env, self.client, task, episode_prefix=prefix) if self.client is not None else env
        self.env.action_space.seed(seed)
        self._seed = seed
        self._obs: np.ndarray | None = None
        self._ret = self._env_ret = 0.0
        self._len = 0
        self._success = False
        from stable_baselines3.sac.policies import SACPolicy

        self.policy = SACPolicy(self.env.observation_space, self.env.action_space, lambda _: 0.0, net_arch=net)  # type: ignore[arg-type]
        self.policy.set_training_mode(False)

    def spaces(self) -> tuple[gym.Space, gym.Space]:
        return self.env.observation_space, self.env.action_space

    def collect(self, actor_weights: dict[str, Any] | None, steps: int) -> Batch:
        """``steps`` env steps with the policy (sampled actions), or uniformly random
        actions when ``actor_weights`` is None (SAC's warm-up)."""
        if actor_weights is not None:
            self.policy.actor.load_state_dict(actor_weights)
        if self._obs is None:
            self._obs, _ = self.env.reset(seed=self._seed)
        cols: dict[str, list[Any]] = {k: [] for k in ("obs", "next_obs", "actions", "rewards", "terminated", "truncated")}
        episodes = []
        for _ in range(steps):
            obs = self._obs
            if actor_weights is None:
                action = self.env.action_space.sample()
            else:
                action = self.policy.predict(obs, deterministic=False)[0]
            next_obs, reward, term, trunc, info = self.env.step(action)
            self._ret += float(reward)
            self._env_ret += float(info.get("env_reward", reward))
            self._len += 1
            self._success = bool(info.get("success", False))
            for k, v in zip(cols, (obs, next_obs, action, reward, term, trunc), strict=True):
                cols[k].append(v)
            if term or trunc:
                episodes.append({"length": self._len, "train_return": self._ret, "env_return": self._env_ret, "success": self._success})
                self._ret = self._env_ret = 0.0
                self._len = 0
                self._obs, _ = self.env.reset()
            else:
                self._obs = next_obs
        arrays = {k: np.asarray(v, dtype=np.float32 if k in ("obs", "next_obs", "actions", "rewards") else bool) for k, v in cols.items()}
        return Batch(**arrays, episodes=episodes, frames_scored=self.frames_scored)

    @property
    def frames_scored(self) -> int:
        return self.client.frames_scored if self.client is not None else 0

    def close(self) -> None:
        self.env.close()
