"""GORDON client: the reward-service gRPC client, the ``LearnedReward`` gymnasium wrapper,
stub environments (registered on import) and demo collection."""

from .client import Result, RewardClient, ScoreStream
from .envs import register_envs

register_envs()

__all__ = ["RewardClient", "Result", "ScoreStream", "register_envs"]
__version__ = "0.1.0"
