"""The set-up the ManiSkill3 workers share (:mod:`.train_sac`, :mod:`.evaluate`).

:func:`worker_session` pins torch to one thread, names the served task and, with a server,
waits for it to be SERVING and opens a :class:`~gordon_client.client.RewardClient` that is
closed when the ``with`` block ends, on error too::

    with worker_session(a.server, a.env, a.task) as session:
        env = session.wrap(make_env(a.env))  # LearnedReward when there is a server
        ...
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from ..client import RewardClient, wait_for_serving
from .envs import task_name

#: Seconds a worker waits for the reward server to say SERVING.
SERVING_TIMEOUT = 60.0


@dataclass
class WorkerSession:
    #: The served task (``--task``, default the env's, e.g. ``stackcube``).
    task: str
    #: Connected to ``--server``; None without one (the env's own reward).
    client: RewardClient | None

    @property
    def frames_scored(self) -> int:
        return self.client.frames_scored if self.client is not None else 0

    @property
    def model_versions(self) -> list[str]:
        """The served model versions the rewards came from, in order (none without a
        server; a refused frame answers with an empty version)."""
        return sorted(v for v in self.client.model_versions if v) if self.client is not None else []

    def wrap(self, env: Any, **kwargs: Any) -> Any:
        """``env`` with the service's reward (:class:`~gordon_client.wrappers.LearnedReward`,
        or :class:`~gordon_client.wrappers.LearnedRewardVector` for a vector env; ``kwargs``
        go to it); ``env`` itself without a server."""
        if self.client is None:
            return env
        from gymnasium.vector import VectorEnv

        from ..wrappers import LearnedReward, LearnedRewardVector

        if isinstance(env, VectorEnv):
            return LearnedRewardVector(env, self.client, self.task, **kwargs)
        return LearnedReward(env, self.client, self.task, **kwargs)


@contextlib.contextmanager
def worker_session(
    server: str | None, env_id: str, task: str | None = None, *, timeout: float = SERVING_TIMEOUT
) -> Iterator[WorkerSession]:
    """Torch on one thread, the task name and (with ``server``) a client, closed on exit."""
    import torch

    torch.set_num_threads(1)  # two threads on two cores are ~70x slower here
    client = None
    if server:
        wait_for_serving(server, timeout=timeout)
        client = RewardClient(server)
    try:
        yield WorkerSession(task or task_name(env_id), client)
    finally:
        if client is not None:
            client.close()
