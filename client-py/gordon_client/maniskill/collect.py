"""Demonstrations from motion-planning solutions (ManiSkill3's, or :mod:`.solutions`), in the
trainer's format.

    python -m gordon_client.maniskill.collect --env StackCube-v1 --episodes 25 --out demos/stackcube

Frames are recorded live while the planner steps the env: every frame's boxes (see
:mod:`.scene`), the simulator's stage predicates and ``success``. Writes

- ``OUT/demos.jsonl``: the successful demos (``--episodes`` of them);
- ``OUT/failures.jsonl``: validation negatives: failed planner attempts, plus
  ``--failures`` interrupted ones (the plan stops at a random 30–85 % of a demo's length
  and the arm holds still until the demo's length is reached);
- ``OUT/states.npz``: every frame's simulator state (``get_state()``), one ``(T, D)``
  array per episode id, to restart from any frame (subtask start states);
- ``OUT/collection.json``: a summary.

Attempt ``i`` uses seed ``seed + i``; attempts continue until ``--episodes`` succeed or
``--max-attempts`` is reached.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pathlib
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from ..collect import write_jsonl
from .envs import TASKS, current_extractor
from .scene import SceneExtractor
from .solutions import OVERRIDES
from .stages import stage_predicates

FAILURE_SEED_OFFSET = 1_000_000


class PlanInterrupted(Exception):
    """Raised inside the planner when an interrupted attempt's step budget is spent."""


class DemoRecorder(gym.Wrapper):
    """Records every frame the planner produces (reset included) for one episode at a time."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.extractor = SceneExtractor(env)
        self.episode_id = ""
        self.frames: list[dict[str, Any]] = []
        self.states: list[np.ndarray] = []
        #: Steps after which the planner is interrupted (None: never).
        self.budget: int | None = None
        self.last_action: Any = None

    def _record(self, raw: dict[str, Any]) -> None:
        # A reset that reconfigured (PegInsertionSide-v1: every reset) rebuilt the scene.
        self.extractor = current_extractor(self.extractor)
        if not self.frames:
            # The reset frame: the predicates of the fresh state, not the reset's info (which
            # has "reconfigure", and contacts, e.g. a grasp, left over from the last episode).
            stages, success = stage_predicates(self.env, just_reset=True)
        else:
            stages, success = stage_predicates(self.env, raw if "success" in raw else None)
        self.frames.append(
            {
                "episode": self.episode_id,
                "step": len(self.frames),
                "objects": self.extractor.extract()[0],
                "stages": stages[0],
                "success": bool(success[0]),
            }
        )
        base: Any = self.env.unwrapped
        state = base.get_state()
        self.states.append(state.detach().cpu().numpy().reshape(-1).astype(np.float32))

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self.frames, self.states = [], []
        self._record(info)
        return obs, info

    def step(self, action: Any):
        if self.budget is not None and len(self.frames) > self.budget:
            raise PlanInterrupted
        self.last_action = action
        out = self.env.step(action)
        self._record(out[4])
        return out


def solutions() -> dict[str, Any]:
    """The motion-planning solution per task: ManiSkill3's, or the project's own where
    ManiSkill3's ends short of the task (:mod:`.solutions`)."""
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    return {k: OVERRIDES.get(k, v) for k, v in MP_SOLUTIONS.items() if k in TASKS}


def make_demo_env(env_id: str) -> DemoRecorder:
    import mani_skill.envs  # noqa: F401

    env = gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos", render_mode=None, sim_backend="physx_cpu")
    return DemoRecorder(env)


def attempt(env: DemoRecorder, solve: Any, seed: int, episode_id: str) -> tuple[bool, str]:
    """One planner run; returns (success, why it failed)."""
    env.episode_id = episode_id
    why = ""
    # The solutions print planner chatter ("screw plan failed"); keep the progress bar clean.
    with contextlib.redirect_stdout(io.StringIO()) as out:
        try:
            res = solve(env, seed=seed, debug=False, vis=False)
        except PlanInterrupted:
            raise
        except Exception as e:  # a planner error is a failed attempt, like a bad plan
            res, why = -1, f"{type(e).__name__}: {e}"
    if res == -1:
        return False, why or (out.getvalue().strip().splitlines() or ["no plan"])[-1]
    ok = bool(env.frames and env.frames[-1]["success"])
    return ok, "" if ok else "plan executed, task not solved"


def interrupted(env: DemoRecorder, solve: Any, seed: int, episode_id: str, length: int, rng: np.random.Generator) -> bool:
    """An attempt stopped part-way, then held still: a negative with partial progress."""
    env.budget = int(rng.uniform(0.30, 0.85) * length)
    try:
        attempt(env, solve, seed, episode_id)
    except PlanInterrupted:
        pass
    finally:
        env.budget = None
    hold = env.last_action
    while env.frames and hold is not None and len(env.frames) < length:
        env.step(hold)
    return bool(env.frames) and not env.frames[-1]["success"]


def collect(
    env_id: str,
    episodes: int,
    out: pathlib.Path,
    *,
    seed: int = 0,
    failures: int = 0,
    max_attempts: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    sols = solutions()
    if env_id not in sols:
        raise SystemExit(f"--env {env_id!r}: no motion-planning solution; choose from {sorted(sols)}")
    env = make_demo_env(env_id)
    out.mkdir(parents=True, exist_ok=True)
    max_attempts = max_attempts if max_attempts is not None else 4 * episodes + 10
    demos: list[list[dict]] = []
    fails: list[list[dict]] = []
    states: dict[str, np.ndarray] = {}
    reasons: dict[str, int] = {}
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"{env_id} demos", disable=not progress)
    tried = 0
    while len(demos) < episodes and tried < max_attempts:
        s = seed + tried
        tried += 1
        ok, why = attempt(env, sols[env_id], s, f"demo-{s:06d}")
        if not env.frames:
            reasons[why] = reasons.get(why, 0) + 1
            continue
        if not ok:
            for fr in env.frames:
                fr["episode"] = f"fail-{s:06d}"
            reasons[why] = reasons.get(why, 0) + 1
            fails.append(env.frames)
        else:
            demos.append(env.frames)
            bar.update(1)
        states[env.frames[0]["episode"]] = np.stack(env.states)
        bar.set_postfix(attempts=tried, failed=len(fails))
    bar.close()
    length = int(np.mean([len(d) for d in demos])) if demos else 100
    rng = np.random.default_rng(seed)
    made = 0
    for j in tqdm(range(failures), desc=f"{env_id} interrupted", disable=not progress):
        s = seed + FAILURE_SEED_OFFSET + j
        if interrupted(env, sols[env_id], s, f"fail-{s:07d}", length, rng):
            fails.append(env.frames)
            states[env.frames[0]["episode"]] = np.stack(env.states)
            made += 1
    reasons["interrupted"] = made
    env.close()
    if len(demos) < episodes:
        print(f"warning: {len(demos)} of {episodes} demos succeeded in {tried} attempts", file=sys.stderr)
    write_jsonl(out / "demos.jsonl", demos)
    write_jsonl(out / "failures.jsonl", fails)
    np.savez_compressed(out / "states.npz", **states)
    summary = {
        "env": env_id,
        "demos": len(demos),
        "demo_frames": sum(map(len, demos)),
        "failures": len(fails),
        "attempts": tried,
        "failure_reasons": reasons,
        "seconds": round(time.perf_counter() - t0, 1),
        "out": str(out),
    }
    (out / "collection.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.collect", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, default=25, help="successful demonstrations")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--failures", type=int, default=0, help="interrupted attempts to add to failures.jsonl")
    p.add_argument("--max-attempts", type=int, help="default 4 × episodes + 10")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.failures < 0:
        p.error("--episodes must be >= 1 and --failures >= 0")
    summary = collect(a.env, a.episodes, a.out, seed=a.seed, failures=a.failures, max_attempts=a.max_attempts, progress=not a.no_progress)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
