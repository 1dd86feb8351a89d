"""A gymnasium ``VectorEnv`` (same-step autoreset) as a stable-baselines3 ``VecEnv``.

SB3 wants the reset observation returned on the step an episode ends, with the final one in
``info["terminal_observation"]``: that is gymnasium's same-step autoreset, so the envs keep
running in gymnasium's ``AsyncVectorEnv`` (spawned processes) and the reward wrapper still
scores every sub-env in one call per step. The final step's own info (success, learned
reward, ...) is under ``info["final_info"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn


def split_infos(infos: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """gymnasium's dict of arrays (with ``_key`` masks) → one dict per sub-env."""
    out: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, value in infos.items():
        if key.startswith("_"):
            continue
        mask = infos.get(f"_{key}")
        parts = split_infos(value, n) if isinstance(value, dict) else None
        for i in range(n):
            if mask is not None and not mask[i]:
                continue
            out[i][key] = parts[i] if parts is not None else value[i]
    return out


class SB3VecEnv(VecEnv):
    def __init__(self, env: VectorEnv) -> None:
        if env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("SB3VecEnv needs a vector env with autoreset_mode=SAME_STEP")
        #: Sync/AsyncVectorEnv or a wrapper over one (get_attr, set_attr and call are theirs).
        self.env: Any = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        obs, infos = self.env.reset(seed=seeds)
        self.reset_infos = split_infos(infos, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def reset_where(self, mask: np.ndarray) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """Resets the sub-envs where ``mask`` is True mid-run (gymnasium's ``reset_mask``; their
        RNGs run on, as in an autoreset): every sub-env's observation, the others' unchanged,
        and one info dict per sub-env, empty for the others."""
        obs, infos = self.env.reset(options={"reset_mask": np.asarray(mask, dtype=bool)})
        return obs, split_infos(infos, self.num_envs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terminated, truncated, infos = self.env.step(self._actions)
        dones = np.logical_or(terminated, truncated)
        per_env = split_infos(infos, self.num_envs)
        for i in np.flatnonzero(dones):
            per_env[i]["terminal_observation"] = infos["final_obs"][i]
            per_env[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, np.asarray(rewards, dtype=np.float32), dones, per_env

    def close(self) -> None:
        self.env.close()

    def _indices(self, indices: VecEnvIndices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":  # asked by VecEnv.__init__; the workers do not render
            return [None for _ in self._indices(indices)]
        values = self.env.get_attr(attr_name)
        return [values[i] for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if indices is not None:
            raise NotImplementedError("set_attr on a subset of sub-envs")
        self.env.set_attr(attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        values = self.env.call(method_name, *method_args, **method_kwargs)
        return [values[i] for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]
