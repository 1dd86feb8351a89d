"""A planar arena in the spirit of MAGICAL's MatchRegions (pure numpy, no physics engine).

A robot gripper (a box labelled robot) moves continuously; coloured blocks must be placed
into the matching coloured target regions, in order; a distractor block belongs nowhere.
A block under a closed gripper moves with it. Every step exposes the scene (objects with id,
class, robot flag and 2D box), each stage's simulator predicate and success in ``info``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

COLOURS = ("red", "green", "blue")
DISTRACTOR_COLOUR = {1: "blue", 2: "blue", 3: "yellow"}

GRIPPER_HALF = 0.04
BLOCK_HALF = 0.03
REGION_HALF = 0.08
MAX_SPEED = 0.03
# A block is placed when it lies fully inside its region and is released.
INSIDE = REGION_HALF - BLOCK_HALF
# Gate variant: a bar between the blocks and the regions, opened by pressing a button; it
# slides off to the right and, until it is fully open, nothing passes above it.
GATE_Y, GATE_HALF = (0.62, 0.02), (0.42, 0.02)
GATE_OPEN_X = 1.32
GATE_SPEED = 0.08
BUTTON_HALF = 0.03


class StubPlaceEnv(gym.Env):
    """``n_blocks`` blocks to ``n_blocks`` matching regions, in order, plus a distractor.

    Action: ``[dx, dy, grip]`` in [-1, 1]; ``grip > 0`` closes the gripper. Closing over a
    block (centre within the gripper box) grasps it; opening releases it.
    Observation: gripper xy, gripper closed, every block's xy, every region's xy.
    Reward: the simulator's own dense reward (stages done minus distances), the oracle.
    Success: every block released inside its region, the distractor in none (and the gate
    open). The episode terminates once success has held for ``settle_steps`` consecutive
    steps, so a completed scene is seen at rest before the episode ends.
    """

    metadata = {"render_modes": []}

    def __init__(self, n_blocks: int = 1, start_stage: int = 0, gate: bool = False, settle_steps: int = 3) -> None:
        if not 1 <= n_blocks <= len(COLOURS):
            raise ValueError(f"n_blocks must be in 1..{len(COLOURS)}")
        self.n_blocks = n_blocks
        self.start_stage = start_stage
        self.gate = gate
        self.settle_steps = max(1, settle_steps)
        self._success_run = 0
        self.colours = COLOURS[:n_blocks]
        self.block_ids = [f"{c}_block" for c in self.colours] + [f"{DISTRACTOR_COLOUR[n_blocks]}_block"]
        self.region_ids = [f"{c}_region" for c in self.colours]
        self.stage_names = (["gate_open"] if gate else []) + [f"{c}_block_in_{c}_region" for c in self.colours]
        n_obs = 3 + 2 * len(self.block_ids) + 2 * n_blocks + (3 if gate else 0)
        self.observation_space = spaces.Box(-1.0, 2.0, shape=(n_obs,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.gripper = np.zeros(2)
        self.closed = False
        self.held: int | None = None
        self.blocks = np.zeros((len(self.block_ids), 2))
        self.regions = np.zeros((n_blocks, 2))
        self.button = np.zeros(2)
        self.gate_x = 0.5
        self.gate_opening = False

    # --- simulator state -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        xs = np.linspace(0.2, 0.8, self.n_blocks) if self.n_blocks > 1 else np.array([rng.uniform(0.3, 0.7)])
        self.regions = np.stack([xs + rng.uniform(-0.04, 0.04, self.n_blocks), rng.uniform(0.72, 0.85, self.n_blocks)], axis=1)
        placed: list[np.ndarray] = []
        for _ in range(len(self.block_ids) + int(self.gate)):
            for _try in range(1000):
                p = np.array([rng.uniform(0.1, 0.9), rng.uniform(0.12, 0.5)])
                if all(np.abs(p - q).max() > 3 * BLOCK_HALF for q in placed):
                    break
            placed.append(p)
        self.blocks = np.stack(placed[: len(self.block_ids)])
        self.button = placed[-1] if self.gate else np.zeros(2)
        self.gate_x = 0.5
        self.gate_opening = False
        self.gripper = np.array([rng.uniform(0.2, 0.8), rng.uniform(0.4, 0.6)])
        self.closed = False
        self.held = None
        self._success_run = 0
        stage = (options or {}).get("start_stage", self.start_stage)
        # Start of stage m: the first m stages already achieved (blocks perturbed inside their regions).
        if self.gate and stage > 0:
            self.gate_x, self.gate_opening = GATE_OPEN_X, True
        for i in range(min(stage - int(self.gate), self.n_blocks)):
            self.blocks[i] = self.regions[i] + rng.uniform(-0.6 * INSIDE, 0.6 * INSIDE, 2)
        return self._obs(), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.gripper = np.clip(self.gripper + a[:2] * MAX_SPEED, GRIPPER_HALF, 1.0 - GRIPPER_HALF)
        if self.gate:
            if not self.gate_open():
                self.gripper[1] = min(self.gripper[1], GATE_Y[0] - GATE_HALF[1] - GRIPPER_HALF)
            if self.gate_opening:
                self.gate_x = min(GATE_OPEN_X, self.gate_x + GATE_SPEED)
        grip = bool(a[2] > 0.0)
        if grip and self.gate and self.held is None and np.abs(self.button - self.gripper).max() <= GRIPPER_HALF:
            self.gate_opening = True
        if grip and not self.closed:
            self.held = self._block_under_gripper()
        elif not grip:
            self.held = None
        self.closed = grip
        if self.held is not None:
            self.blocks[self.held] = self.gripper
        info = self._info()
        self._success_run = self._success_run + 1 if info["success"] else 0
        return self._obs(), self._dense_reward(info), self._success_run >= self.settle_steps, False, info

    def _block_under_gripper(self) -> int | None:
        d = np.abs(self.blocks - self.gripper).max(axis=1)
        i = int(np.argmin(d))
        return i if d[i] <= GRIPPER_HALF else None

    # --- predicates ------------------------------------------------------------------
    def block_in_region(self, block: int, region: int) -> bool:
        return bool(np.abs(self.blocks[block] - self.regions[region]).max() <= INSIDE and self.held != block)

    def gate_open(self) -> bool:
        return self.gate_x >= GATE_OPEN_X

    def stages(self) -> dict[str, bool]:
        blocks = self.stage_names[1:] if self.gate else self.stage_names
        out = {"gate_open": self.gate_open()} if self.gate else {}
        out.update({name: self.block_in_region(i, i) for i, name in enumerate(blocks)})
        return out

    def success(self) -> bool:
        distractor = len(self.block_ids) - 1
        in_any = any(np.abs(self.blocks[distractor] - r).max() <= REGION_HALF + BLOCK_HALF for r in self.regions)
        return all(self.stages().values()) and not in_any

    @property
    def n_stages(self) -> int:
        return len(self.stage_names)

    def stage_index(self) -> int:
        """Index of the first stage not yet achieved (n_stages when all are)."""
        for i, done in enumerate(self.stages().values()):
            if not done:
                return i
        return self.n_stages

    def _dense_reward(self, info: dict[str, Any]) -> float:
        m = info["stage_index"]
        if m >= self.n_stages:
            return float(self.n_stages + 1.0 * info["success"])
        if self.gate and m == 0:
            return -float(np.linalg.norm(self.gripper - self.button)) - (GATE_OPEN_X - self.gate_x)
        b = m - int(self.gate)
        to_region = float(np.linalg.norm(self.blocks[b] - self.regions[b]))
        to_block = 0.0 if self.held == b else float(np.linalg.norm(self.gripper - self.blocks[b]))
        return m - to_region - 0.5 * to_block

    # --- observation / scene ---------------------------------------------------------
    def _obs(self) -> np.ndarray:
        gate = [*self.button, self.gate_x] if self.gate else []
        return np.concatenate([self.gripper, [float(self.closed)], self.blocks.ravel(), self.regions.ravel(), gate]).astype(np.float32)

    def scene(self) -> list[dict[str, Any]]:
        """Detected objects: the gripper (robot), blocks and regions as 2D boxes."""
        objs = [_box("gripper", "gripper", True, self.gripper, GRIPPER_HALF)]
        objs += [_box(i, i, False, p, BLOCK_HALF) for i, p in zip(self.block_ids, self.blocks, strict=True)]
        objs += [_box(i, i, False, p, REGION_HALF) for i, p in zip(self.region_ids, self.regions, strict=True)]
        if self.gate:
            objs.append(_box("button", "button", False, self.button, BUTTON_HALF))
            objs.append(
                {"id": "gate", "class": "gate", "robot": False, "center": [self.gate_x, GATE_Y[0]], "half_extents": list(GATE_HALF)}
            )
        return objs

    def _info(self) -> dict[str, Any]:
        return {"scene": self.scene(), "stages": self.stages(), "success": self.success(), "stage_index": self.stage_index()}


def _box(obj_id: str, cls: str, robot: bool, centre: np.ndarray, half: float) -> dict[str, Any]:
    return {"id": obj_id, "class": cls, "robot": robot, "center": [float(centre[0]), float(centre[1])], "half_extents": [half, half]}
