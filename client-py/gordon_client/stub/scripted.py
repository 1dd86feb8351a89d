"""Scripted demonstrations and failures for the stub arena.

The demonstrator reaches each block, grasps it, carries it to its region and releases it,
in order, with action noise, per-demo speed and random pauses (so demos differ in timing,
which TCC must align). The failure generator produces trajectories of the same length that
do not succeed: stopping early, placing a block in the wrong place or order, or moving the
distractor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .env import INSIDE, MAX_SPEED, StubPlaceEnv

FAILURE_MODES = {
    1: ("stops_early", "wrong_place", "moves_distractor"),
    3: ("stops_early", "wrong_order", "moves_distractor"),
}


@dataclass
class Move:
    """Carry ``block`` to ``target``; release at ``release_fraction`` of the way if set.
    ``press``: instead, press the gate's button (``block``/``target`` unused)."""

    block: int
    target: np.ndarray
    release_fraction: float | None = None
    press: bool = False


def press_button() -> Move:
    return Move(-1, np.zeros(2), press=True)


def failure_modes(env: StubPlaceEnv) -> tuple[str, ...]:
    if env.gate:
        return ("stops_early", "wrong_order", "moves_distractor")
    return FAILURE_MODES[env.n_blocks]


class ScriptedPlacer:
    """A noisy pick-and-place controller executing a list of moves on a ``StubPlaceEnv``."""

    def __init__(
        self,
        env: StubPlaceEnv,
        plan: list[Move],
        rng: np.random.Generator,
        *,
        speed: float | None = None,
        noise: float = 0.12,
        max_pause: int = 4,
    ) -> None:
        self.env, self.plan, self.rng = env, list(plan), rng
        self.speed = float(rng.uniform(0.55, 1.0)) if speed is None else speed
        self.noise, self.max_pause = noise, max_pause
        self.phase = "reach"
        self.pause = int(rng.integers(0, max_pause + 1))
        self.carry_from: np.ndarray | None = None
        self.hold = 0

    @property
    def done(self) -> bool:
        return not self.plan

    def _towards(self, target: np.ndarray, grip: float) -> tuple[np.ndarray, bool]:
        delta = target - self.env.gripper
        dist = float(np.linalg.norm(delta))
        step = self.speed * MAX_SPEED
        if dist <= step:
            return np.array([*(delta / MAX_SPEED), grip]), True
        move = delta / dist * self.speed
        # Noise fades near the target so grasps and placements stay precise.
        move = move + self.rng.normal(0.0, self.noise, 2) * min(1.0, dist / 0.1)
        return np.array([*np.clip(move, -1, 1), grip]), False

    def act(self) -> np.ndarray:
        if self.pause > 0:
            self.pause -= 1
            return np.array([0.0, 0.0, 1.0 if self.phase == "carry" else -1.0])
        if not self.plan:
            return np.array([*self.rng.normal(0.0, 0.15, 2), -1.0])
        move = self.plan[0]
        if self.phase == "reach":
            if move.press and move.release_fraction is not None:
                # A press that stops part of the way: walk there, then give up.
                target = self.env.gripper + move.release_fraction * (self.env.button - self.env.gripper)
                self.plan = [Move(-1, target)]
                self.phase = "walk"
                return np.array([0.0, 0.0, -1.0])
            action, arrived = self._towards(self.env.button if move.press else self.env.blocks[move.block], -1.0)
            if arrived and move.press:
                self.phase = "press"
                self.hold = int(self.rng.integers(2, 5))
            elif arrived:
                self.phase = "grasp"
            return action
        if self.phase == "walk":
            action, arrived = self._towards(move.target, -1.0)
            if arrived:
                self.plan.clear()
            return action
        if self.phase == "press":
            self.hold -= 1
            if self.hold <= 0:
                self.phase = "release"
            return np.array([0.0, 0.0, 1.0])
        if self.phase == "grasp":
            self.phase = "carry"
            self.carry_from = self.env.gripper.copy()
            return np.array([0.0, 0.0, 1.0])
        if self.phase == "carry":
            if self.env.held != move.block:  # missed the grasp: try again
                self.phase = "reach"
                return np.array([0.0, 0.0, -1.0])
            target = move.target
            if move.release_fraction is not None and self.carry_from is not None:
                target = self.carry_from + move.release_fraction * (move.target - self.carry_from)
            action, arrived = self._towards(target, 1.0)
            if arrived:
                self.phase = "release"
            return action
        # release
        self.plan.pop(0)
        self.phase = "reach"
        self.pause = int(self.rng.integers(0, self.max_pause + 1))
        return np.array([0.0, 0.0, -1.0])


def _region_target(env: StubPlaceEnv, region: int, rng: np.random.Generator) -> np.ndarray:
    return env.regions[region] + rng.uniform(-0.4 * INSIDE, 0.4 * INSIDE, 2)


def success_plan(env: StubPlaceEnv, rng: np.random.Generator, start_stage: int = 0) -> list[Move]:
    """One move per stage, from ``start_stage`` on."""
    moves = ([press_button()] if env.gate else []) + [Move(i, _region_target(env, i, rng)) for i in range(env.n_blocks)]
    return moves[start_stage:]


def failure_plan(env: StubPlaceEnv, mode: str, rng: np.random.Generator) -> list[Move]:
    n = env.n_blocks
    distractor = len(env.block_ids) - 1
    pre = [press_button()] if env.gate else []
    blocks = success_plan(env, rng)[len(pre) :]
    if mode == "stops_early":
        k = int(rng.integers(0, env.n_stages))
        plan = (pre + blocks)[: k + 1]
        plan[k].release_fraction = float(rng.uniform(0.25, 0.6))
        return plan
    if mode == "wrong_place":
        k = int(rng.integers(0, n))
        # Somewhere in the lower arena, well away from every region.
        target = np.array([rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.45)])
        return pre + blocks[:k] + [Move(k, target)]
    if mode == "wrong_order":
        perm = np.arange(n)
        while (perm == np.arange(n)).all():
            perm = rng.permutation(n)
        return pre + [Move(i, _region_target(env, int(perm[i]), rng)) for i in range(n)]
    if mode == "moves_distractor":
        k = int(rng.integers(0, n))
        return pre + blocks[:k] + [Move(distractor, _region_target(env, k, rng))]
    raise ValueError(f"unknown failure mode {mode!r}")


def frame(env: StubPlaceEnv, episode: str, step: int) -> dict[str, Any]:
    return {"episode": episode, "step": step, "objects": env.scene(), "stages": env.stages(), "success": env.success()}


def rollout(env, policy: ScriptedPlacer, seed: int, episode: str, max_steps: int, *, stop_on_success: bool = True) -> list[dict[str, Any]]:
    """Runs ``policy`` from ``env.reset(seed)`` (already done by the caller) for up to ``max_steps``."""
    base: StubPlaceEnv = env.unwrapped
    frames = [frame(base, episode, 0)]
    for t in range(1, max_steps + 1):
        _, _, terminated, truncated, _ = env.step(policy.act())
        frames.append(frame(base, episode, t))
        if (terminated and stop_on_success) or truncated:
            break
    return frames


def _max_steps(env) -> int:
    spec = getattr(env, "spec", None)
    return int(spec.max_episode_steps) if spec is not None and spec.max_episode_steps else 300


def demo_episode(env, seed: int, episode: str, start_stage: int = 0) -> list[dict[str, Any]]:
    """A successful demonstration (retries with derived seeds on the rare missed grasp)."""
    for attempt in range(20):
        s = seed + 7919 * attempt
        env.reset(seed=s, options={"start_stage": start_stage})
        rng = np.random.default_rng(s)
        policy = ScriptedPlacer(env.unwrapped, success_plan(env.unwrapped, rng, start_stage), rng)
        frames = rollout(env, policy, s, episode, _max_steps(env))
        if frames[-1]["success"]:
            return frames
    raise RuntimeError(f"demonstrator failed 20 times from seed {seed}")


def failure_episode(env, seed: int, episode: str, mode: str | None = None) -> tuple[list[dict[str, Any]], str]:
    """An unsuccessful trajectory as long as the successful demo from the same seed."""
    length = len(demo_episode(env, seed, episode)) - 1
    rng = np.random.default_rng(seed + 1)
    modes = failure_modes(env.unwrapped)
    mode = mode or modes[int(rng.integers(0, len(modes)))]
    env.reset(seed=seed)
    policy = ScriptedPlacer(env.unwrapped, failure_plan(env.unwrapped, mode, rng), rng)
    frames = rollout(env, policy, seed, episode, length, stop_on_success=False)
    if any(f["success"] for f in frames):
        raise RuntimeError(f"failure mode {mode} succeeded from seed {seed}")
    return frames, mode


class ScriptedSubpolicy:
    """Scripted subpolicy for stage ``stage`` (press the gate's button, or carry one block to
    its region), for the sequential executor. Ignores the observation: it reads the stub
    env's state, like the demonstrator. ``start`` is called when it takes over."""

    def __init__(self, env, stage: int, seed: int = 0) -> None:
        self.env, self.stage = env, stage
        self.rng = np.random.default_rng(seed + 101 * stage)
        self.controller: ScriptedPlacer | None = None

    def start(self, env_index: int = 0) -> None:
        base: StubPlaceEnv = self.env.unwrapped
        plan = success_plan(base, self.rng)
        offset = base.n_stages - len(plan)
        self.controller = ScriptedPlacer(base, [plan[self.stage - offset]], self.rng)

    def __call__(self, obs) -> np.ndarray:
        if self.controller is None:
            self.start()
        assert self.controller is not None
        return self.controller.act()
