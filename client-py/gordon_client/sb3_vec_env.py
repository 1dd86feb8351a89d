"""Former location, a re-export shim of :mod:`gordon_client.maniskill.sb3_vec_env` (needs the
``maniskill`` extra, which installs stable-baselines3)."""

from __future__ import annotations

from .maniskill.sb3_vec_env import SB3VecEnv, split_infos

__all__ = ["SB3VecEnv", "split_infos"]
