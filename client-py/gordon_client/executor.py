"""Sequential execution of subpolicies (DESIGN 2.7): one policy per subtask, switched
when the reward service reports that the current subtask is done.

The service tracks each episode's subtask from its goal classifiers; the executor only
reads ``info["subtask"]`` and ``info["subtask_done"]`` (from :class:`LearnedReward`), so
it switches on the service's signal alone. Policies follow stable-baselines3's interface
(``predict(obs, deterministic=True) -> (action, state)``) or are plain callables
``policy(obs) -> action``; on vector envs they receive the rows of the sub-envs they
control. A policy with a ``start(env_index)`` method is told when it takes over.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium.vector import VectorEnv


@runtime_checkable
class Predictor(Protocol):
    """A stable-baselines3-style policy (``BaseAlgorithm``, ``BasePolicy``): ``predict``
    returns ``(action, recurrent_state)``."""

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]: ...


#: A subpolicy: an SB3-style :class:`Predictor` or a plain ``policy(obs) -> action``. Either
#: may have a ``start(env_index)`` method, called when it takes over.
Policy = Predictor | Callable[[np.ndarray], np.ndarray]
#: Called between subtasks with (env, env_index, next_subtask); may step the env (e.g. a
#: motion-planned repositioning), stopping at once if a step ends the episode, and returns
#: its last step's ``(obs, reward, terminated, truncated, info)`` (None when it did not step).
Reposition = Callable[[Any, int, int], Any]


def _act(policy: Policy, obs: np.ndarray) -> np.ndarray:
    if isinstance(policy, Predictor):
        action, _ = policy.predict(obs, deterministic=True)
        return action
    return policy(obs)


@dataclass
class Switch:
    step: int
    env_index: int
    from_subtask: int
    to_subtask: int


@dataclass
class ExecutorStats:
    steps: int = 0
    switches: list[Switch] = field(default_factory=list)


class SequentialExecutor:
    """Drives ``env`` (a :class:`~gordon_client.wrappers.LearnedReward` env, or a
    :class:`~gordon_client.wrappers.LearnedRewardVector` vector env) with ``policies[m]`` while the service says the episode is in subtask ``m``."""

    def __init__(self, env: Any, policies: Sequence[Policy], *, reposition: Reposition | None = None) -> None:
        if not policies:
            raise ValueError("at least one policy")
        self.env = env
        self.policies = list(policies)
        self.reposition = reposition
        self.vector = isinstance(getattr(env, "unwrapped", env), VectorEnv) or hasattr(env, "num_envs")
        self.n = env.num_envs if self.vector else 1
        self.active = np.zeros(self.n, dtype=np.int64)
        self.stats = ExecutorStats()
        self._obs: Any = None

    def _start(self, i: int, subtask: int) -> None:
        policy = self.policies[min(subtask, len(self.policies) - 1)]
        if hasattr(policy, "start"):
            policy.start(i)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.active[:] = np.asarray(info.get("subtask", 0)).reshape(-1)[: self.n] if "subtask" in info else 0
        for i in range(self.n):
            self._start(i, int(self.active[i]))
        self._obs = obs
        return obs, info

    def _actions(self) -> np.ndarray:
        if not self.vector:
            return _act(self.policies[min(int(self.active[0]), len(self.policies) - 1)], self._obs)
        actions = np.zeros((self.n, *self.env.single_action_space.shape), dtype=self.env.single_action_space.dtype)
        for k in np.unique(self.active):
            rows = np.flatnonzero(self.active == k)
            actions[rows] = _act(self.policies[min(int(k), len(self.policies) - 1)], self._obs[rows])
        return actions

    def step(self):
        obs, reward, terminated, truncated, info = self.env.step(self._actions())
        self.stats.steps += 1
        self._obs = obs
        done_flags = np.asarray(info["subtask_done"]).reshape(-1)
        subtasks = np.asarray(info["subtask"]).reshape(-1)
        ended = np.asarray(np.logical_or(terminated, truncated)).reshape(-1)
        for i in range(self.n):
            if ended[i]:
                # Vector envs reset that sub-env on the next step: it starts at subtask 0.
                self.active[i] = 0
                self._start(i, 0)
                continue
            nxt = int(subtasks[i]) + int(done_flags[i])
            if done_flags[i] and nxt < len(self.policies):
                self.stats.switches.append(Switch(self.stats.steps, i, int(subtasks[i]), nxt))
                if self.reposition is not None:
                    moved = self.reposition(self.env, i, nxt)
                    if moved is not None and not self.vector:
                        obs = self._obs = moved[0]
                        if moved[2] or moved[3]:
                            # The episode ended while repositioning: report that step, so
                            # the caller resets instead of stepping an ended episode.
                            self.active[i] = 0
                            self._start(i, 0)
                            return moved
                self.active[i] = nxt
                self._start(i, nxt)
        return obs, reward, terminated, truncated, info

    def run_episode(self, *, seed: int | None = None, max_steps: int = 10_000) -> dict[str, Any]:
        """Single env: one episode to termination. Returns success, task_done, steps, switches."""
        if self.vector:
            raise TypeError("run_episode drives a single env; use reset()/step() on vector envs")
        self.stats = ExecutorStats()
        _, info = self.reset(seed=seed)
        ret = 0.0
        for _ in range(max_steps):
            _, reward, terminated, truncated, info = self.step()
            ret += float(reward)
            if terminated or truncated:
                break
        return {
            "success": bool(info.get("success", False)),
            "task_done": bool(info.get("task_done", False)),
            "steps": self.stats.steps,
            "return": ret,
            "switches": [(s.step, s.from_subtask, s.to_subtask) for s in self.stats.switches],
        }
