"""gRPC client for ``gordon.v1.RewardService``: unary and streaming scoring, deadlines,
retries with backoff on UNAVAILABLE."""

from __future__ import annotations

import itertools
import json
import queue
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc

from .proto import reward_pb2 as pb
from .proto import reward_pb2_grpc as pb_grpc

# gRPC's own retry machinery (exponential backoff) for the idempotent unary calls.
_SERVICE_CONFIG = json.dumps(
    {
        "methodConfig": [
            {
                "name": [{"service": "gordon.v1.RewardService", "method": "DescribeTask"}, {"service": "grpc.health.v1.Health"}],
                "retryPolicy": {
                    "maxAttempts": 5,
                    "initialBackoff": "0.05s",
                    "maxBackoff": "2s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        ]
    }
)


@dataclass(frozen=True, slots=True)
class Result:
    """The service's answer for one frame."""

    reward: float
    distance: float
    goal_prob: float
    goal: bool
    subtask: int
    subtask_done: bool
    task_done: bool
    version: str
    model_hash: str
    #: None, or why the frame was refused ("field: reason").
    error: str | None

    @classmethod
    def from_proto(cls, r: pb.FrameResult) -> Result:
        error = f"{r.error.field}: {r.error.reason}" if r.HasField("error") else None
        return cls(r.reward, r.distance, r.goal_prob, r.goal, r.subtask, r.subtask_done, r.task_done, r.version, r.model_hash, error)


def frame_to_proto(frame: Mapping[str, Any]) -> pb.Frame:
    """A dataset-format frame dict (plus optional ``reset``/``end``/``subtask``) to a wire frame."""
    episode = frame.get("episode_id", frame.get("episode"))
    if episode is None:
        raise ValueError("frame needs an 'episode' (or 'episode_id')")
    objects = [
        pb.Object(
            id=str(o["id"]),
            **{"class": str(o["class"])},
            robot=bool(o.get("robot", False)),
            center=[float(v) for v in o["center"]],
            half_extents=[float(v) for v in o["half_extents"]],
        )
        for o in frame.get("objects", ())
    ]
    msg = pb.Frame(
        episode_id=str(episode),
        step=int(frame.get("step", 0)),
        reset=bool(frame.get("reset", False)),
        objects=objects,
        end=bool(frame.get("end", False)),
    )
    if frame.get("subtask") is not None:
        msg.subtask = int(frame["subtask"])
    return msg


class RewardClient:
    """Client of a GORDON reward server.

    >>> client = RewardClient("127.0.0.1:50051")
    >>> results = client.score("stub-place1", frames)
    """

    def __init__(
        self, target: str, *, timeout: float = 10.0, wait_ready: float | None = 10.0, options: Sequence[tuple[str, Any]] = ()
    ) -> None:
        self.target = target
        self.timeout = timeout
        opts = [
            ("grpc.enable_retries", 1),
            ("grpc.service_config", _SERVICE_CONFIG),
            ("grpc.max_receive_message_length", 16 * 1024 * 1024),
            ("grpc.max_send_message_length", 16 * 1024 * 1024),
            *options,
        ]
        self._channel = grpc.insecure_channel(target, options=opts)
        self._stub = pb_grpc.RewardServiceStub(self._channel)
        self._seq = itertools.count()
        if wait_ready:
            grpc.channel_ready_future(self._channel).result(timeout=wait_ready)

    # --- scoring ---------------------------------------------------------------------
    def score(self, task: str, frames: Iterable[Mapping[str, Any]], *, timeout: float | None = None) -> list[Result]:
        """Scores frames in one batched call; frames of one episode are scored in order.

        A refused frame comes back with ``error`` set; a malformed request raises
        ``grpc.RpcError`` (INVALID_ARGUMENT, NOT_FOUND for an unknown task).
        """
        req = pb.ScoreRequest(task=task, sequence=next(self._seq), frames=[frame_to_proto(f) for f in frames])
        resp = self._score_with_retry(req, timeout if timeout is not None else self.timeout)
        return [Result.from_proto(r) for r in resp.results]

    def _score_with_retry(self, req: pb.ScoreRequest, timeout: float) -> pb.ScoreResponse:
        # Score changes episode state, so it is not blindly retried: wait_for_ready makes a
        # call that finds no connection wait (within its deadline) while the channel
        # reconnects with exponential backoff, instead of failing with UNAVAILABLE.
        return self._stub.Score(req, timeout=timeout, wait_for_ready=True)

    def stream(self, task: str, *, timeout: float | None = None) -> ScoreStream:
        """Opens a bidirectional stream; use as a context manager."""
        return ScoreStream(self._stub, task, timeout)

    # --- metadata --------------------------------------------------------------------
    def describe(self, task: str, *, timeout: float | None = None) -> pb.DescribeTaskResponse:
        return self._stub.DescribeTask(pb.DescribeTaskRequest(task=task), timeout=timeout or self.timeout)

    def health(self, service: str = "", *, timeout: float | None = None) -> str:
        """``SERVING``/``NOT_SERVING``/… from the standard ``grpc.health.v1`` service."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self._channel)
        resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout or self.timeout)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_END = object()


class ScoreStream:
    """A long-lived ``ScoreStream`` call: each ``score`` sends one batch and waits for its
    response (responses arrive in order, tagged with the request's sequence number)."""

    def __init__(self, stub: pb_grpc.RewardServiceStub, task: str, timeout: float | None) -> None:
        self.task = task
        self._requests: queue.Queue[Any] = queue.Queue()
        self._seq = itertools.count()
        self._call = stub.ScoreStream(self._iter(), timeout=timeout)
        self._responses: Iterator[pb.ScoreResponse] = iter(self._call)

    def _iter(self) -> Iterator[pb.ScoreRequest]:
        while (item := self._requests.get()) is not _END:
            yield item

    def score(self, frames: Iterable[Mapping[str, Any]]) -> list[Result]:
        seq = next(self._seq)
        self._requests.put(pb.ScoreRequest(task=self.task, sequence=seq, frames=[frame_to_proto(f) for f in frames]))
        resp = next(self._responses)
        if resp.sequence != seq:
            raise RuntimeError(f"stream out of order: sent {seq}, got {resp.sequence}")
        return [Result.from_proto(r) for r in resp.results]

    def close(self) -> None:
        self._requests.put(_END)
        for _ in self._responses:  # drain until the server closes its side
            pass

    def __enter__(self) -> ScoreStream:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        else:
            self._call.cancel()
