"""GORDON client: the reward-service gRPC client, the ``LearnedReward`` gymnasium wrapper,
stub environments (registered on import) and demo collection."""

from .client import Backoff, Result, RewardClient, ScoreStream, wait_for_serving
from .stub import register_envs

register_envs()

__all__ = ["Backoff", "RewardClient", "Result", "ScoreStream", "register_envs", "wait_for_serving"]
__version__ = "0.1.0"
