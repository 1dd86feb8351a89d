"""Reward wrappers: replace an env's reward with the GORDON service's.

Follow gymnasium's wrapper conventions: :class:`LearnedReward` wraps a ``gymnasium.Env``
(a ``gymnasium.Wrapper``) and :class:`LearnedRewardVector` a ``gymnasium.vector.VectorEnv``
(a ``VectorWrapper``, all sub-envs scored in one call per step). The env's own reward, the
goal probability, the distance, the goal flag and the model version go to ``info``.
"""

from __future__ import annotations

import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from .client import Frames, Result, RewardClient, Scorer
from .frames import EncodedFrames, FrameEncoder
from .scene import SceneLayout, SceneObjects, info_scene


class FrameRefused(RuntimeError):
    """The service refused a frame the env produced (a scene-extraction bug, not bad luck)."""


def _check(res: Result) -> Result:
    if res.error is not None:
        raise FrameRefused(res.error)
    return res


@dataclass(frozen=True, slots=True)
class _Row:
    """One frame of a vector step's request: whose, and where its scene is."""

    episode: str
    step: int
    env: int
    source: dict[str, Any]
    reset: bool
    end: bool

    @property
    def scene(self) -> Any | None:
        """The sub-env's scene in ``source`` (None: not published)."""
        scenes = self.source.get("scene")
        return None if scenes is None else scenes[self.env]


class _ScoredByService:
    """What both wrappers hold: the client, the task, the scene extractor, episode ids."""

    def _connect(
        self,
        target: str | Scorer,
        task: str,
        scene_fn: Callable[[dict[str, Any]], SceneObjects],
        episode_prefix: str | None,
        subtask: int | None = None,
    ) -> None:
        #: Subtask every frame is pinned to (per-subtask training: a subpolicy is paid its own
        #: subtask's reward, also after the service says that subtask is done, not the next
        #: subtask's, which starts far from its goal and would punish finishing); None: the
        #: service's progression, from subtask 0.
        self.subtask = subtask
        self.client: Scorer = RewardClient(target) if isinstance(target, str) else target
        self.task = task
        self.scene_fn = scene_fn
        self._prefix = episode_prefix or uuid.uuid4().hex[:12]
        self._next_episode = 0

    def _new_episode_id(self) -> str:
        self._next_episode += 1
        return f"{self._prefix}-{self._next_episode - 1}"


class LearnedReward(_ScoredByService, gym.Wrapper):
    """Single-env wrapper: one ``Score`` call per step.

    Wrap vector envs in :class:`LearnedRewardVector`. ``LearnedReward(vector_env, ...)``
    still returns a :class:`LearnedRewardVector` (what it always did) but is deprecated and
    warns (``DeprecationWarning``).
    """

    def __new__(cls, env: Any, *args: Any, **kwargs: Any) -> Any:
        if cls is LearnedReward and isinstance(env, VectorEnv):
            warnings.warn(
                "LearnedReward(vector_env, ...) is deprecated: use LearnedRewardVector(vector_env, ...)",
                DeprecationWarning,
                stacklevel=2,
            )
            return LearnedRewardVector(env, *args, **kwargs)
        return super().__new__(cls)

    def __init__(
        self,
        env: gym.Env,
        target: str | Scorer,
        task: str,
        *,
        scene_fn: Callable[[dict[str, Any]], SceneObjects] = info_scene,
        episode_prefix: str | None = None,
        subtask: int | None = None,
    ) -> None:
        gym.Wrapper.__init__(self, env)
        self._connect(target, task, scene_fn, episode_prefix, subtask)
        self._episode = ""
        self._step = 0

    def _score(self, info: dict[str, Any], *, reset: bool, end: bool) -> Result:
        frame = {"episode": self._episode, "step": self._step, "objects": self.scene_fn(info), "reset": reset, "end": end}
        if self.subtask is not None:
            frame["subtask"] = self.subtask
        return _check(self.client.score(self.task, [frame])[0])

    @staticmethod
    def _annotate(info: dict[str, Any], res: Result) -> None:
        info["learned_reward"] = res.reward
        info["goal_prob"] = res.goal_prob
        info["distance"] = res.distance
        info["goal"] = res.goal
        info["subtask"] = res.subtask
        info["subtask_done"] = res.subtask_done
        info["task_done"] = res.task_done
        info["model_version"] = res.version

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode = self._new_episode_id()
        self._step = 0
        self._annotate(info, self._score(info, reset=True, end=False))
        return obs, info

    def step(self, action):
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        res = self._score(info, reset=False, end=bool(terminated or truncated))
        info["env_reward"] = env_reward
        self._annotate(info, res)
        return obs, res.reward, terminated, truncated, info


class LearnedRewardVector(_ScoredByService, VectorWrapper):
    """Vector-env wrapper: one ``Score`` call per step for every sub-env.

    Handles both of gymnasium's autoreset modes:
    - next-step (the default): the step after an episode ends is the first frame of the
      next episode (sent with ``reset``), and its reward is 0;
    - same-step (what stable-baselines3 expects): a sub-env that ends returns its reset
      observation at once, with the final step's info in ``infos["final_info"]``; its final
      frame (``end``) and the next episode's first frame (``reset``) go in the same call, and
      the step's reward and ``info`` fields are the final frame's.
    """

    def __init__(
        self,
        env: VectorEnv,
        target: str | Scorer,
        task: str,
        *,
        scene_fn: Callable[[dict[str, Any]], SceneObjects] = info_scene,
        episode_prefix: str | None = None,
        subtask: int | None = None,
    ) -> None:
        VectorWrapper.__init__(self, env)
        self._connect(target, task, scene_fn, episode_prefix, subtask)
        n = self.num_envs
        self._episode = [""] * n
        self._step = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        self._same_step = env.metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP
        #: Frame encoders by scene layout key (``scene_boxes["layout"]``).
        self._encoders: dict[int, FrameEncoder] = {}

    def _new_episode(self, i: int) -> None:
        self._episode[i] = self._new_episode_id()
        self._step[i] = 0

    def _row(self, i: int, source: dict[str, Any], *, reset: bool, end: bool) -> _Row:
        """Sub-env ``i``'s frame now (its current episode and step), from ``source``: the
        step's infos, or ``final_info`` for an ending sub-env's last frame."""
        return _Row(self._episode[i], int(self._step[i]), i, source, reset, end)

    def _score_rows(self, rows: list[_Row]) -> list[Result]:
        encoded = self._encoded(rows)
        frames: Frames = encoded if encoded is not None else [self._frame(r) for r in rows]
        return [_check(r) for r in self.client.score(self.task, frames)]

    def _frame(self, r: _Row) -> dict[str, Any]:
        scene = r.scene
        if scene is None:
            raise KeyError(
                "vector infos have no 'scene' (or final_info['scene'] for an ended sub-env): pass scene_fn= or use envs that publish it"
            )
        frame = {"episode": r.episode, "step": r.step, "objects": self.scene_fn({"scene": scene}), "reset": r.reset, "end": r.end}
        if self.subtask is not None:
            frame["subtask"] = self.subtask
        return frame

    def _encoded(self, rows: list[_Row]) -> EncodedFrames | None:
        """The rows as one encoded batch when every one has ``scene_boxes`` in one layout
        (ManiSkillEnv publishes them), else None (the dict path)."""
        if self.scene_fn is not info_scene:
            return None
        boxes: list[Any] = [r.source.get("scene_boxes") for r in rows]
        if any(b is None for b in boxes):
            return None
        keys = {int(b["layout"][r.env]) for b, r in zip(boxes, rows, strict=True)}
        if len(keys) != 1:
            return None
        enc = self._encoder_for(keys.pop(), rows[0])
        if enc is None:
            return None
        if all(r.source is rows[0].source for r in rows) and [r.env for r in rows] == list(range(self.num_envs)):
            arrays = [boxes[0][k] for k in ("center", "half_extents", "orientation")]
        else:
            arrays = [np.stack([b[k][r.env] for b, r in zip(boxes, rows, strict=True)]) for k in ("center", "half_extents", "orientation")]
        return enc.batch(
            [r.episode for r in rows],
            [r.step for r in rows],
            *arrays,
            resets=[r.reset for r in rows],
            ends=[r.end for r in rows],
            subtasks=[self.subtask] * len(rows),
        )

    def _encoder_for(self, key: int, row: _Row) -> FrameEncoder | None:
        """The encoder of layout ``key``, made from the row's scene the first time."""
        enc = self._encoders.get(key)
        if enc is None:
            scene = row.scene
            if scene is None:
                return None
            layout = SceneLayout.of(scene)
            if layout.key != key:
                raise ValueError(f"scene_boxes layout {key} does not match its scene's objects ({layout.key})")
            enc = self._encoders[key] = FrameEncoder(layout)
        return enc

    #: What :meth:`_annotate` adds to ``infos``: the field, the :class:`Result` attribute, the dtype.
    _FIELDS = (
        ("learned_reward", "reward", np.float32),
        ("goal_prob", "goal_prob", np.float32),
        ("distance", "distance", np.float32),
        ("goal", "goal", bool),
        ("subtask", "subtask", np.int64),
        ("subtask_done", "subtask_done", bool),
        ("task_done", "task_done", bool),
        ("model_version", "version", object),
    )

    def _annotate(self, infos: dict[str, Any], results: list[Result], mask: np.ndarray | None = None) -> None:
        """The results into ``infos``, one per sub-env, or (``mask``) one per sub-env where it
        is True, masked as gymnasium masks a partial reset's fields (``_<field>``)."""
        for field, attr, dtype in self._FIELDS:
            values = [getattr(r, attr) for r in results]
            if mask is None:
                infos[field] = np.array(values, dtype=dtype)
                continue
            full = np.zeros(self.num_envs, dtype=dtype)
            full[mask] = values
            infos[field] = full
            infos[f"_{field}"] = mask

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """``options["reset_mask"]`` (gymnasium's partial reset): only those sub-envs start new
        episodes; the others run on in theirs."""
        mask = None if options is None else options.get("reset_mask")
        # gymnasium types VectorEnv.reset's seed as int | None; its envs take a list too.
        obs, infos = self.env.reset(seed=seed, options=options)  # type: ignore[arg-type]
        which = list(range(self.num_envs)) if mask is None else [int(i) for i in np.flatnonzero(mask)]
        for i in which:
            self._new_episode(i)
            self._autoreset[i] = False
        results = self._score_rows([self._row(i, infos, reset=True, end=False) for i in which])
        self._annotate(infos, results, None if mask is None else np.asarray(mask, dtype=bool))
        return obs, infos

    def _step_same_step(self, obs, env_rewards, terminated, truncated, infos):
        ended = np.logical_or(terminated, truncated)
        final = infos.get("final_info", {}) if ended.any() else {}
        rows: list[_Row] = []
        mine: list[int] = []
        for i in range(self.num_envs):
            self._step[i] += 1
            mine.append(len(rows))
            if ended[i]:
                rows.append(self._row(i, final, reset=False, end=True))
                self._new_episode(i)
                rows.append(self._row(i, infos, reset=True, end=False))
            else:
                rows.append(self._row(i, infos, reset=False, end=False))
        results = self._score_rows(rows)
        step_results = [results[k] for k in mine]
        infos["env_reward"] = np.asarray(env_rewards)
        self._annotate(infos, step_results)
        rewards = np.array([r.reward for r in step_results], dtype=np.float32)
        return obs, rewards, terminated, truncated, infos

    def step(self, actions):
        obs, env_rewards, terminated, truncated, infos = self.env.step(actions)
        if self._same_step:
            return self._step_same_step(obs, env_rewards, terminated, truncated, infos)
        resets = self._autoreset.copy()
        for i in range(self.num_envs):
            if resets[i]:
                self._new_episode(i)
            else:
                self._step[i] += 1
        ends = np.logical_or(terminated, truncated) & ~resets
        results = self._score_rows([self._row(i, infos, reset=bool(resets[i]), end=bool(ends[i])) for i in range(self.num_envs)])
        rewards = np.array([0.0 if resets[i] else r.reward for i, r in enumerate(results)], dtype=np.float32)
        infos["env_reward"] = np.asarray(env_rewards)
        self._annotate(infos, results)
        self._autoreset = np.logical_or(terminated, truncated)
        return obs, rewards, terminated, truncated, infos
