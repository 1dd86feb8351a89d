"""Training episodes that end on the served goal flag (``train_sac --end-on-goal``).

The learned reward's goal flag is the completion signal the
:class:`~gordon_client.executor.SequentialExecutor` switches subpolicies on, and an
evaluation ends at the simulator's success; without this a training episode runs on to its
time limit after the goal, so a policy is only paid for letting go of cube A on B if it then
also holds the arm still for the rest of the episode (the fifth StackCube round: it never
learned to let go). Ended there, the goal frame's reward ``r`` is paid as ``r / (1 − γ)``,
what holding the goal for ever would earn: a bonus graded by motion or by the fingers'
opening pays the frames just short of the goal too, and ending is never worth less than
staying there.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn, VecEnvWrapper

from .sb3_vec_env import SB3VecEnv


class EndOnGoal(VecEnvWrapper):
    """Ends a sub-env's episode on the frame the service's goal flag fires (``info["goal"]``)
    and starts its next one there, as an autoreset would: ``done``, not a time-limit
    truncation (SAC does not bootstrap past it), ``terminal_observation`` the goal frame's,
    ``final_info`` the goal step's info, ``goal_end`` True; the other sub-envs run on."""

    def __init__(self, venv: SB3VecEnv, gamma: float) -> None:
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        super().__init__(venv)
        self._vec = venv
        self.scale = 1.0 / (1.0 - gamma)
        #: Episodes ended on the goal flag so far.
        self.goal_ends = 0

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        hit = np.array([bool(info.get("goal", False)) and not done for info, done in zip(infos, dones, strict=True)])
        if not hit.any():
            return obs, rewards, dones, infos
        if not isinstance(obs, np.ndarray):
            raise TypeError(f"EndOnGoal needs array observations, got {type(obs).__name__}")
        reset_obs, reset_infos = self._vec.reset_where(hit)
        for i in np.flatnonzero(hit):
            infos[i] = {
                **reset_infos[i],
                "final_info": infos[i],
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": False,
                "goal_end": True,
            }
            obs[i] = reset_obs[i]
            rewards[i] = rewards[i] * self.scale
        self.goal_ends += int(hit.sum())
        return obs, rewards, dones | hit, infos
