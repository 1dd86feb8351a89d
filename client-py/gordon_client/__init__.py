"""GORDON client: the reward-service gRPC client (:mod:`.client`), the gymnasium reward
wrappers (:mod:`.wrappers`), the sequential executor (:mod:`.executor`), a server launcher
(:mod:`.server`), the stub envs with their demo collector and worker (:mod:`.stub`, the
envs registered on import) and the ManiSkill3 workers (:mod:`.maniskill`, the ``maniskill``
extra)."""

from .client import Backoff, Result, RewardClient, ScoreStream, wait_for_serving
from .stub import register_envs

register_envs()

__all__ = ["Backoff", "RewardClient", "Result", "ScoreStream", "register_envs", "wait_for_serving"]
__version__ = "0.1.0"
