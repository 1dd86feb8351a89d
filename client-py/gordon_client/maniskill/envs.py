"""ManiSkill3 envs as the workers use them.

:class:`ManiSkillEnv` makes a CPU ManiSkill3 env (``num_envs=1``, torch tensors) a plain
numpy gymnasium env whose ``info`` carries the scene (``info["scene"]``), the stage
predicates, ``success`` and the simulator's dense reward (``env_reward``), so
:class:`~gordon_client.wrappers.LearnedReward` scores it like any other env.
:func:`make_vector_env` runs several in ``AsyncVectorEnv(context="spawn")`` (ManiSkill's CPU
backend refuses ``num_envs > 1``, and forked SAPIEN processes hang). For GPU-batched envs,
:class:`ManiSkillSceneVector` adds the scenes of all sub-envs to a ``ManiSkillVectorEnv``.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, VectorWrapper

from .scene import SceneExtractor
from .scene import as_numpy as _np
from .stages import one_grasp_query_per_object, stage_predicates

#: The tasks with motion-planning solutions, and the model name each one's bundle is served as.
TASKS = {
    "StackCube-v1": "stackcube",
    "StackPyramid-v1": "stackpyramid",
    "PegInsertionSide-v1": "peginsertionside",
    "PlugCharger-v1": "plugcharger",
    "PullCubeTool-v1": "pullcubetool",
    "PlaceSphere-v1": "placesphere",
    "PickCube-v1": "pickcube",
    "PushCube-v1": "pushcube",
}


def task_name(env_id: str) -> str:
    return TASKS.get(env_id) or env_id.split("-v")[0].lower()


def current_extractor(extractor: SceneExtractor) -> SceneExtractor:
    """``extractor`` while its env still has the scene it was built on, else a new one (same
    method and classes). A reset that reconfigures (PegInsertionSide-v1's does, every time:
    the peg's shape changes) replaces the whole ``ManiSkillScene``, actors and robot; an
    extractor built before keeps reading the removed bodies (their boxes never move). The
    check is two identity tests, so call it whenever a scene is read."""
    u = extractor.env
    bodies = extractor.bodies
    if bodies and bodies[0].struct.scene is u.scene and bodies[-1].struct.scene is u.scene:
        return extractor
    return SceneExtractor(u, extractor.method, extractor.classes, orientation=extractor.orientation)


class ManiSkillEnv(gym.Wrapper):
    """A single CPU ManiSkill3 env with numpy I/O and the scene in ``info``."""

    def __init__(
        self,
        env: gym.Env,
        scene_method: str | None = None,
        *,
        start_states: np.ndarray | None = None,
        qpos_noise: float = 0.02,
        ignore_terminations: bool = False,
    ) -> None:
        """``start_states`` (``(K, D)``, from :func:`~.starts.subtask_start_states`): every
        reset restores one of them at random and perturbs the robot's joints by
        ``N(0, qpos_noise)`` radians (subtask training from perturbed start states).
        ``ignore_terminations``: an episode runs to its time limit even after success
        (``terminated`` is always False; ``info["success"]`` still says it), as ManiSkill3's
        SAC baselines train: a task that must *stay* done (PickCube's arm at rest) cannot be
        learned when reaching it ends the episode and its reward."""
        super().__init__(env)
        self.ignore_terminations = ignore_terminations
        self.start_states = None if start_states is None else np.asarray(start_states, dtype=np.float32)
        self.qpos_noise = qpos_noise
        self._rng = np.random.default_rng()
        u: Any = env.unwrapped
        if int(getattr(u, "num_envs", 1)) != 1:
            raise ValueError("ManiSkillEnv wraps one env; use ManiSkillSceneVector for GPU-batched envs")
        self.observation_space = u.single_observation_space
        self.action_space = u.single_action_space
        self.extractor = SceneExtractor(env, scene_method)

    def _info(self, raw: dict[str, Any], reward: Any = None, *, reset: bool = False) -> dict[str, Any]:
        """``reset``: right after a reset (the predicates are evaluated on the fresh state,
        not taken from the reset's info, whose contacts are the last episode's)."""
        self.extractor = current_extractor(self.extractor)
        stages, success = stage_predicates(self.env, raw if "success" in raw else None, just_reset=reset)
        boxes = self.extractor.extract_boxes()[0]
        info = {
            "scene": boxes.objects(),
            # The same boxes as arrays: a vector env stacks them, and LearnedRewardVector
            # builds its requests from them without a protobuf object per box.
            "scene_boxes": boxes.arrays(),
            "stages": stages[0],
            "success": bool(success[0]),
            "elapsed_steps": int(_np(raw.get("elapsed_steps", 0)).reshape(-1)[0]),
        }
        if reward is not None:
            info["env_reward"] = float(_np(reward).reshape(-1)[0])
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, raw = self.env.reset(seed=seed, options=options)
        if self.start_states is not None:
            if seed is not None:
                self._rng = np.random.default_rng(seed)
            obs = self._restart(self.start_states[self._rng.integers(len(self.start_states))])
            raw = self.base.get_info()
        return _np(obs).reshape(-1).astype(np.float32), self._info(raw, reset=True)

    def _restart(self, state: np.ndarray) -> Any:
        import torch

        u = self.base
        u.set_state(torch.as_tensor(state[None]))
        if self.qpos_noise > 0:
            robot = u.agent.robot
            qpos = robot.get_qpos()
            noise = torch.as_tensor(self._rng.normal(0.0, self.qpos_noise, tuple(qpos.shape)), dtype=qpos.dtype)
            noise[..., -2:] = 0  # keep the gripper as it was (it may be holding the object)
            robot.set_qpos(qpos + noise)
            # Controllers track targets: start them at the perturbed pose, not the old one.
            u.agent.controller.reset()
        return u.get_obs()

    def step(self, action: Any):
        # The step's contacts are fixed from its physics on, so the env's evaluate() and the
        # predicates read one grasp query per object.
        with one_grasp_query_per_object(self.base):
            obs, reward, terminated, truncated, raw = self.env.step(np.asarray(action, dtype=np.float32))
            info = self._info(raw, reward)
        return (
            _np(obs).reshape(-1).astype(np.float32),
            info["env_reward"],
            bool(_np(terminated).reshape(-1)[0]) and not self.ignore_terminations,
            bool(_np(truncated).reshape(-1)[0]),
            info,
        )

    @property
    def base(self) -> Any:
        """The ManiSkill3 env under the wrappers (``env.unwrapped``; untyped)."""
        return self.env.unwrapped

    # The simulator state API, for demos' start states and subtask start states.
    def get_state(self) -> np.ndarray:
        return _np(self.base.get_state()).reshape(-1)

    def set_state(self, state: np.ndarray) -> np.ndarray:
        """Restores a state from :meth:`get_state`; returns the observation there."""
        import torch

        u = self.base
        u.set_state(torch.as_tensor(np.asarray(state, dtype=np.float32)[None]))
        return _np(u.get_obs()).reshape(-1).astype(np.float32)


def make_env(
    env_id: str,
    *,
    control_mode: str = "pd_joint_delta_pos",
    reward_mode: str = "normalized_dense",
    max_episode_steps: int | None = None,
    scene_method: str | None = None,
    start_states: np.ndarray | None = None,
    qpos_noise: float = 0.02,
    ignore_terminations: bool = False,
    **kwargs: Any,
) -> ManiSkillEnv:
    """One CPU ManiSkill3 env with state observations (importable for ``spawn``)."""
    import mani_skill.envs  # noqa: F401  (registers the envs)
    import torch

    # ManiSkill keeps its state in torch tensors: with torch's default threads, N env
    # processes on 2 cores oversubscribe them (8 envs ran at 31 steps/s, not ~150).
    torch.set_num_threads(1)

    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps

    def build(mode: str) -> gym.Env:
        return gym.make(
            env_id, obs_mode="state", control_mode=control_mode, reward_mode=mode, sim_backend="physx_cpu", render_mode=None, **kwargs
        )

    try:
        env = build(reward_mode)
    except NotImplementedError:
        # Some tasks (StackPyramid-v1) define no dense reward: the oracle is then sparse.
        env = build("sparse")
    return ManiSkillEnv(env, scene_method, start_states=start_states, qpos_noise=qpos_noise, ignore_terminations=ignore_terminations)


def make_vector_env(env_id: str, num_envs: int, *, same_step: bool = True, **kwargs: Any) -> AsyncVectorEnv:
    """``num_envs`` CPU envs in spawned processes. ``same_step`` autoreset (the default)
    is what stable-baselines3 expects; the final frame's scene is in ``final_info``."""
    fns = [functools.partial(make_env, env_id, **kwargs) for _ in range(num_envs)]
    mode = AutoresetMode.SAME_STEP if same_step else AutoresetMode.NEXT_STEP
    return AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode, shared_memory=False)


class ManiSkillSceneVector(VectorWrapper):
    """GPU-batched ManiSkill3: a ``ManiSkillVectorEnv`` made with ``auto_reset=False``.

    Adds ``infos["scene"]`` (one object list per sub-env, from the batched poses),
    ``infos["stages"]`` and ``infos["success"]`` every step, and does gymnasium's
    same-step autoreset itself, so that an ending sub-env's final scene is read *before*
    its reset: it goes to ``infos["final_info"]`` (with the final stages, success and env
    reward) and its final observation to ``infos["final_obs"]``. That is what
    :class:`~gordon_client.wrappers.LearnedRewardVector` and :class:`~gordon_client.maniskill.sb3_vec_env.SB3VecEnv`
    read."""

    def __init__(self, env: Any, scene_method: str | None = None) -> None:
        if getattr(env, "auto_reset", False):
            raise ValueError("make the ManiSkillVectorEnv with auto_reset=False: the final frame's scene must be read before the reset")
        super().__init__(env)
        self.base = env.base_env
        self.extractor = SceneExtractor(self.base, scene_method)
        self._metadata: dict[str, Any] = {**env.metadata, "autoreset_mode": AutoresetMode.SAME_STEP}

    @property  # type: ignore[misc]  # read-only: the autoreset mode is this wrapper's
    def metadata(self) -> dict[str, Any]:  # type: ignore[override]
        return self._metadata

    def _add(self, infos: dict[str, Any], just_reset: Any = False) -> dict[str, Any]:
        """``just_reset``: True or the sub-envs just reset (see :func:`~.stages.stage_predicates`)."""
        self.extractor = current_extractor(self.extractor)
        infos["scene"] = self.extractor.extract()
        infos["stages"], infos["success"] = stage_predicates(self.base, just_reset=just_reset)
        return infos

    def reset(self, **kwargs: Any):
        obs, infos = self.env.reset(**kwargs)
        idx = (kwargs.get("options") or {}).get("env_idx")
        return obs, self._add(infos, True if idx is None else idx)

    def step(self, actions: Any):
        obs, rew, term, trunc, infos = self.env.step(actions)
        infos = self._add(dict(infos))
        done = np.logical_or(_np(term), _np(trunc)).reshape(-1)
        if done.any():
            import torch

            final = {"scene": infos["scene"], "stages": infos["stages"], "success": infos["success"], "env_reward": _np(rew)}
            final_obs = obs.clone() if hasattr(obs, "clone") else np.copy(obs)
            idx = torch.as_tensor(np.flatnonzero(done), device=self.base.device)
            obs, reset_infos = self.env.reset(options={"env_idx": idx})
            infos = self._add(dict(reset_infos), idx)
            infos["final_info"], infos["final_obs"] = final, final_obs
        return obs, rew, term, trunc, infos
