"""The paper's detection noise on recorded frames, client side (DESIGN 2.8): on every frame,
each box's centre moves by ``N(0, σ_c)`` per axis and each half extent is scaled by
``1 + N(0, σ_s)`` (clamped to stay positive).

``gordon eval`` perturbs datasets inside the server binary (core's ``noise.rs``); this is
the same distribution for what is judged through the *served* path (the sequential
executor's switches, a pinned subtask's goal, the centre filter), where frames are streamed
from Python. The draws are not core's: a report made with one is reproducible with it, not
with the other.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Smallest half-extent scale factor (as core's ``MIN_SCALE_FACTOR``).
MIN_SCALE_FACTOR = 1e-3


@dataclass(frozen=True)
class DetectionNoise:
    #: Centre σ per axis, in the frames' units (0.01 = 1 cm for ManiSkill3 scenes).
    center_sigma: float = 0.01
    #: Half-extent relative scale σ per axis.
    scale_sigma: float = 0.05
    seed: int = 0
    #: Robot boxes perturbed too (the paper's every box). False: as given, as from the
    #: arm's kinematics; their draws are made either way, so the other boxes' noise is the same.
    robots: bool = True

    def __post_init__(self) -> None:
        for name in ("center_sigma", "scale_sigma"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and ≥ 0, got {value}")

    def episode_rng(self, key: str) -> np.random.Generator:
        """The noise stream of one episode: a function of the seed and ``key`` only."""
        stream = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
        return np.random.default_rng([self.seed, stream])

    def perturb_frame(self, frame: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """A copy of ``frame`` with its boxes perturbed (object by object: centre, then extents)."""
        objects = []
        for o in frame["objects"]:
            center, half = np.asarray(o["center"], dtype=float), np.asarray(o["half_extents"], dtype=float)
            shift = rng.normal(0.0, self.center_sigma, center.shape)
            scale = np.maximum(1.0 + rng.normal(0.0, self.scale_sigma, half.shape), MIN_SCALE_FACTOR)
            if o.get("robot", False) and not self.robots:
                objects.append(o)
            else:
                objects.append({**o, "center": (center + shift).tolist(), "half_extents": (half * scale).tolist()})
        return {**frame, "objects": objects}

    def perturb_episode(self, frames: list[dict[str, Any]], key: str) -> list[dict[str, Any]]:
        """Copies of an episode's frames, perturbed from the stream of ``key``."""
        rng = self.episode_rng(key)
        return [self.perturb_frame(f, rng) for f in frames]
