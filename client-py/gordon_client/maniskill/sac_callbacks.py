"""stable-baselines3 callbacks of a SAC worker run (:mod:`.train_sac`): per-episode logs,
periodic deterministic evaluation, resumable checkpoints and the progress bar."""

from __future__ import annotations

import csv
import pathlib
import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from .checkpoint import save_checkpoint
from .envs import make_env
from .evaluate import EPISODE_SEED_STRIDE, run_episode
from .stages import STAGE_ORDER

EPISODE_FIELDS = ["episode", "env_steps", "length", "train_return", "env_return", "success", "success_once"]
EVAL_FIELDS = ["env_steps", "success", "success_std", "env_return", "env_return_std", "episodes"]


def stage_fields(env_id: str) -> list[str]:
    """``stage1`` … ``stageK``: the cumulative rates of the env's stages (S1, S1→S2, …;
    :func:`~.stages.cumulative_stages`); ``stage1`` alone (= success) for a task without."""
    return [f"stage{k + 1}" for k in range(max(len(STAGE_ORDER.get(env_id, [])), 1))]


def _csv_writer(path: pathlib.Path, fields: list[str], append: bool) -> tuple[Any, Any]:
    # A resumed run appends; a file it did not write before (evaluations turned on at the
    # resume) still gets its header, and one written with other columns (an older version's)
    # is rewritten under these, its rows kept, a column they lack left empty.
    fresh = not append or not path.is_file() or path.stat().st_size == 0
    if not fresh:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            rows, header = list(reader), reader.fieldnames
        if header != fields:
            if dropped := [c for c in header or [] if c not in fields]:
                raise ValueError(f"{path}: columns {dropped} are not among {fields}; resuming would drop them")
            with path.open("w", newline="") as f:
                rewrite = csv.DictWriter(f, fields, restval="")
                rewrite.writeheader()
                rewrite.writerows(rows)
    f = path.open("w" if fresh else "a", newline="")
    w = csv.writer(f)
    if fresh:
        w.writerow(fields)
    return f, w


class EpisodeLogger(BaseCallback):
    """Per episode: the training return (the served reward's with ``--reward learned``),
    the env's dense return, success (at the end and ever) and length, to ``episodes.csv``
    and SB3's logger. ``start``: episodes already logged (a resumed run appends)."""

    def __init__(self, out: pathlib.Path, n: int, start: int = 0) -> None:
        super().__init__()
        self.train_ret = np.zeros(n)
        self.env_ret = np.zeros(n)
        self.length = np.zeros(n, dtype=np.int64)
        self.ever = np.zeros(n, dtype=bool)
        self.count = start
        self.recent: list[dict[str, Any]] = []
        self._f, self._w = _csv_writer(out / "episodes.csv", EPISODE_FIELDS, append=start > 0)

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
                self._ended(i, bool(last.get("success", False)))
        return True

    def _ended(self, i: int, success: bool) -> None:
        ep = {
            "episode": self.count,
            "env_steps": int(self.num_timesteps),
            "length": int(self.length[i]),
            "train_return": round(float(self.train_ret[i]), 5),
            "env_return": round(float(self.env_ret[i]), 5),
            "success": success,
            "success_once": bool(self.ever[i]),
        }
        self.count += 1
        self.recent = [*self.recent[-19:], ep]
        self._w.writerow(ep.values())
        self._f.flush()
        for key in ("env_return", "train_return", "success", "success_once"):
            self.logger.record(f"rollout/{key}", float(np.mean([e[key] for e in self.recent])))
        self.logger.record("rollout/reward_per_step", self.reward_per_step())
        self.train_ret[i] = self.env_ret[i] = 0.0
        self.length[i] = 0
        self.ever[i] = False

    def reward_per_step(self) -> float:
        """The training reward's mean per step over the recent episodes."""
        if not self.recent:
            return float("nan")
        return float(sum(e["train_return"] for e in self.recent) / max(sum(e["length"] for e in self.recent), 1))

    def _on_training_end(self) -> None:
        self._f.close()


class Evaluator(BaseCallback):
    """Every ``every`` env steps (and at the end): the policy's deterministic success, env
    return and every stage's cumulative rate over ``episodes`` episodes for each of ``seeds``
    (seeds apart from the training ones), on one env in this process (started as training's
    are: ``env_kwargs``); to ``evals.csv``, TensorBoard (``eval/success``,
    ``eval/env_return``, ``eval/stage<k>``) and ``latest``."""

    def __init__(
        self, out: pathlib.Path, env_id: str, env_kwargs: dict[str, Any], every: int, episodes: int, seeds: list[int], append: bool
    ) -> None:
        super().__init__()
        self.env_id, self.env_kwargs = env_id, env_kwargs
        self.every, self.episodes, self.seeds = every, episodes, seeds
        self.next_at = every
        self.latest: dict[str, float] | None = None
        self._env: Any = None
        self.stages = stage_fields(env_id)
        self._f, self._w = _csv_writer(out / "evals.csv", [*EVAL_FIELDS, *self.stages], append=append)

    def _on_training_start(self) -> None:
        self.next_at = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.evaluate()
            self.next_at += self.every
        return True

    def evaluate(self) -> dict[str, float]:
        if self._env is None:
            self._env = make_env(self.env_id, **self.env_kwargs)

        def act(obs: np.ndarray) -> np.ndarray:
            return self.model.predict(obs, deterministic=True)[0]

        per_seed = []
        for s in self.seeds:
            eps = [run_episode(self._env, act, s * EPISODE_SEED_STRIDE + i) for i in range(self.episodes)]
            stages = [np.mean([e["stages"][k] for e in eps]) for k in range(len(self.stages))]
            per_seed.append([np.mean([e["success"] for e in eps]), np.mean([e["env_return"] for e in eps]), *stages])
        success, ret, *stages = np.array(per_seed).T
        row = {
            "env_steps": int(self.num_timesteps),
            "success": round(float(success.mean()), 4),
            "success_std": round(float(success.std()), 4),
            "env_return": round(float(ret.mean()), 4),
            "env_return_std": round(float(ret.std()), 4),
            "episodes": self.episodes * len(self.seeds),
            # stage1 is a subpolicy 0's own goal (e.g. StackCube's grasp); the later ones
            # say how far a subpolicy 1 gets from its start states.
            **{name: round(float(rate.mean()), 4) for name, rate in zip(self.stages, stages, strict=True)},
        }
        self._w.writerow(row.values())
        self._f.flush()
        for key in ("success", "env_return", *self.stages):
            self.logger.record(f"eval/{key}", row[key])
        self.latest = row
        return row

    def _on_training_end(self) -> None:
        if self.latest is None or self.latest["env_steps"] != self.num_timesteps:
            self.evaluate()
        self._f.close()
        if self._env is not None:
            self._env.close()


class Checkpointer(BaseCallback):
    """Every ``every`` env steps: the run's resumable checkpoint (:mod:`.checkpoint`)."""

    def __init__(self, out: pathlib.Path, every: int) -> None:
        super().__init__()
        self.out, self.every = out, every
        self.next_at = every

    def _on_training_start(self) -> None:
        self.next_at = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            save_checkpoint(self.model, self.out)
            self.next_at += self.every
        return True


class ProgressBar(BaseCallback):
    """tqdm over env steps with env steps/s, the latest evaluation success and the
    training reward's mean per step (the served reward with ``--reward learned``)."""

    def __init__(self, total: int, episodes: EpisodeLogger, evaluator: Evaluator | None, label: str) -> None:
        super().__init__()
        self.total, self.episodes, self.evaluator, self.label = total, episodes, evaluator, label
        self._bar: Any = None
        self._t = time.perf_counter()
        self._steps = 0

    def _on_training_start(self) -> None:
        self._bar = tqdm(total=self.total, initial=self.num_timesteps, desc=self.label, unit="step", mininterval=1.0)
        self._t, self._steps = time.perf_counter(), self.num_timesteps

    def _on_step(self) -> bool:
        self._bar.update(self.num_timesteps - self._bar.n)
        now = time.perf_counter()
        if now - self._t >= 2.0:
            rate = (self.num_timesteps - self._steps) / (now - self._t)
            self._t, self._steps = now, self.num_timesteps
            post = {"steps/s": f"{rate:.0f}", "reward/step": f"{self.episodes.reward_per_step():.3f}"}
            if self.evaluator is not None and self.evaluator.latest is not None:
                post["eval"] = f"{self.evaluator.latest['success']:.2f}"
            self._bar.set_postfix(post, refresh=False)
        return True

    def _on_training_end(self) -> None:
        self._bar.close()
