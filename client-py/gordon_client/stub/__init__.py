"""The stub arena: 2-D pick-and-place envs registered with gymnasium (on ``import
gordon_client``), their scripted demonstrator (:mod:`.scripted`) and the stub-only CLIs
(:mod:`.collect`: demo collection, :mod:`.worker`: episodes rewarded by the service)."""

from __future__ import annotations

import gymnasium as gym

from .env import StubPlaceEnv

STUB_ENVS = {
    "gordon/StubPlace1-v0": {"n_blocks": 1, "max_episode_steps": 100},
    "gordon/StubPlace3-v0": {"n_blocks": 3, "max_episode_steps": 300},
    # Stages of different kinds: press a button to open a gate, then place, then place.
    "gordon/StubGatePlace2-v0": {"n_blocks": 2, "gate": True, "max_episode_steps": 300},
}


def register_envs() -> None:
    for env_id, spec in STUB_ENVS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="gordon_client.stub.env:StubPlaceEnv",
                kwargs={"n_blocks": spec["n_blocks"], "gate": spec.get("gate", False)},
                max_episode_steps=spec["max_episode_steps"],
            )


__all__ = ["STUB_ENVS", "StubPlaceEnv", "register_envs"]
