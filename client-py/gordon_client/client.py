"""gRPC client for ``gordon.v1.RewardService``: unary and streaming scoring, deadlines,
and resilience: on UNAVAILABLE (a restarted or draining server) the client reconnects with
exponential backoff and resumes its episodes (``ResumeEpisodes``: their boxes since reset and
their progress), so a restarted server goes on with the same rewards; on
RESOURCE_EXHAUSTED it waits for the server's RetryInfo and retries."""

from __future__ import annotations

import itertools
import json
import logging
import queue
import random
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import grpc

from .frames import EncodedFrames
from .proto import reward_pb2 as pb
from .proto import reward_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

_SCORE = "/gordon.v1.RewardService/Score"
_SCORE_STREAM = "/gordon.v1.RewardService/ScoreStream"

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
    #: Consecutive frames the current subtask's goal has been confirmed.
    goal_streak: int = 0

    @classmethod
    def from_proto(cls, r: pb.FrameResult) -> Result:
        error = f"{r.error.field}: {r.error.reason}" if r.HasField("error") else None
        return cls(
            r.reward, r.distance, r.goal_prob, r.goal, r.subtask, r.subtask_done, r.task_done, r.version, r.model_hash, error, r.goal_streak
        )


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
            # Optional [w, x, y, z] of an oriented 3D box; absent (empty) = axis-aligned.
            orientation=[float(v) for v in o.get("orientation") or ()],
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


Frames = Iterable[Mapping[str, Any]] | EncodedFrames


class Scorer(Protocol):
    """What the wrappers need of a client: ``RewardClient`` or ``ReplicaClient``."""

    @property
    def frames_scored(self) -> int: ...

    def score(self, task: str, frames: Frames, *, timeout: float | None = None) -> list[Result]: ...


@dataclass(frozen=True, slots=True)
class _Pending:
    """A logged frame of an encoded batch: its message is parsed only for a resume."""

    episode_id: str
    reset: bool
    end: bool
    batch: EncodedFrames
    index: int

    def message(self) -> pb.Frame:
        return self.batch.message(self.index)


LoggedFrame = pb.Frame | _Pending


def _message(f: LoggedFrame) -> pb.Frame:
    return f.message() if isinstance(f, _Pending) else f


@dataclass(frozen=True, slots=True)
class _EncodedRequest:
    """A ``ScoreRequest`` already serialised (``data``), from a ``FrameEncoder`` batch."""

    sequence: int
    data: bytes
    batch: EncodedFrames

    @property
    def frames(self) -> list[_Pending]:
        b = self.batch
        return [_Pending(b.episodes[k], b.resets[k], b.ends[k], b, k) for k in range(b.count)]


ScoreRequestLike = pb.ScoreRequest | _EncodedRequest


def score_request(task: str, sequence: int, frames: Frames) -> ScoreRequestLike:
    """The wire request for frame dicts (one protobuf object per box), or for frames a
    ``FrameEncoder`` serialised in one go (sent as they are)."""
    if isinstance(frames, EncodedFrames):
        head = pb.ScoreRequest(task=task, sequence=sequence).SerializeToString()
        return _EncodedRequest(sequence, head + frames.payload, frames)
    return pb.ScoreRequest(task=task, sequence=sequence, frames=[frame_to_proto(f) for f in frames])


def _serialize(req: ScoreRequestLike) -> bytes:
    return req.data if isinstance(req, _EncodedRequest) else req.SerializeToString()


@dataclass(frozen=True, slots=True)
class Backoff:
    """Exponential backoff with jitter for reconnects and overload retries."""

    initial: float = 0.05
    maximum: float = 2.0
    multiplier: float = 2.0
    #: Give up (re-raise) after this long without success.
    deadline: float = 120.0

    def delays(self) -> Iterator[float]:
        d = self.initial
        while True:
            yield d * (0.5 + random.random() / 2)
            d = min(d * self.multiplier, self.maximum)


_RETRY_CODES = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED)


def retry_after(err: grpc.RpcError) -> float | None:
    """The server's ``google.rpc.RetryInfo`` delay, in seconds, if it sent one."""
    try:
        from google.rpc import error_details_pb2
        from grpc_status import rpc_status

        status = rpc_status.from_call(err)
    except Exception:  # noqa: BLE001 - no details is the common case
        return None
    if status is None:
        return None
    for detail in status.details:
        if detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            info = error_details_pb2.RetryInfo()
            detail.Unpack(info)
            return info.retry_delay.seconds + info.retry_delay.nanos / 1e9
    return None


@dataclass(slots=True)
class _EpisodeLog:
    """What the client needs to rebuild an episode on a server that lost it."""

    frames: list[LoggedFrame]
    version: str = ""
    model_hash: str = ""
    subtask: int = 0
    goal_streak: int = 0
    task_done: bool = False


class _Episodes:
    """Per (task, episode): frames since reset and the last progress, updated only from
    accepted results (a refused frame changed nothing on the server)."""

    def __init__(self, max_frames: int) -> None:
        self.max_frames = max_frames
        self._logs: dict[tuple[str, str], _EpisodeLog] = {}
        self._lock = threading.Lock()

    def record(self, task: str, frames: Sequence[LoggedFrame], results: Sequence[pb.FrameResult]) -> None:
        with self._lock:
            for f, r in zip(frames, results, strict=True):
                if r.HasField("error"):
                    continue
                key = (task, f.episode_id)
                if f.end:
                    self._logs.pop(key, None)
                    continue
                ep = self._logs.get(key)
                if f.reset or ep is None:
                    ep = self._logs[key] = _EpisodeLog(frames=[])
                ep.frames.append(f)
                if len(ep.frames) > self.max_frames:
                    # Activity flags are sticky for the episode: a truncated history resumes
                    # approximately. Keep the newest frames and mark the oldest as the reset.
                    del ep.frames[0]
                    first = pb.Frame()
                    first.CopyFrom(_message(ep.frames[0]))
                    first.reset = True
                    ep.frames[0] = first
                ep.version, ep.model_hash = r.version, r.model_hash
                # A frame that completed its subtask leaves the episode on the next one
                # (unless it completed the task).
                ep.subtask = r.subtask + int(r.subtask_done and not r.task_done)
                ep.goal_streak, ep.task_done = r.goal_streak, r.task_done

    def forget(self, task: str, episode_ids: Iterable[str]) -> None:
        with self._lock:
            for e in episode_ids:
                self._logs.pop((task, e), None)

    def snapshot(self, task: str) -> list[tuple[str, _EpisodeLog]]:
        with self._lock:
            return [(e, log) for (t, e), log in self._logs.items() if t == task]

    def take(self, task: str, episode_ids: Iterable[str]) -> list[tuple[str, _EpisodeLog]]:
        """Removes and returns the logs of these episodes (those it holds)."""
        with self._lock:
            out = [(e, self._logs.pop((task, e))) for e in episode_ids if (task, e) in self._logs]
        return out

    def adopt(self, task: str, logs: Iterable[tuple[str, _EpisodeLog]]) -> None:
        with self._lock:
            for e, lg in logs:
                self._logs[(task, e)] = lg

    def __len__(self) -> int:
        return len(self._logs)


def wait_for_serving(target: str, timeout: float = 60.0, service: str = "") -> None:
    """Blocks until the server's health says SERVING (models loaded)."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + timeout
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while True:
            try:
                resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2, wait_for_ready=True)
                if resp.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{target} not SERVING after {timeout} s")
            time.sleep(0.05)


class RewardClient:
    """Client of a GORDON reward server.

    >>> client = RewardClient("127.0.0.1:50051")
    >>> results = client.score("stub-place1", frames)

    With ``resume`` (the default) the client keeps each live episode's frames since its
    reset (a few KB per episode) so it can rebuild them on a restarted server; set it off
    to keep nothing and let UNAVAILABLE reach the caller.
    """

    def __init__(
        self,
        target: str,
        *,
        timeout: float = 10.0,
        wait_ready: float | None = 10.0,
        options: Sequence[tuple[str, Any]] = (),
        resume: bool = True,
        backoff: Backoff = Backoff(),
        max_resume_frames: int = 100_000,
        wait_for_ready: bool = True,
    ) -> None:
        """``wait_for_ready`` off: a call to an unreachable server fails at once with
        UNAVAILABLE instead of waiting out its deadline (replica failover wants that)."""
        self.target = target
        self.wait_for_ready = wait_for_ready
        self.timeout = timeout
        self.resume = resume
        self.backoff = backoff
        #: Reconnects and resumptions so far (for logs and tests).
        self.reconnects = 0
        #: Frames the service answered (scored or refused) and calls that carried them.
        self.frames_scored = 0
        self.score_calls = 0
        #: Model versions the answers came from (each call's first and last frame: a
        #: hot-swap changes the version between calls, never inside one).
        self.model_versions: set[str] = set()
        opts = [
            ("grpc.enable_retries", 1),
            ("grpc.service_config", _SERVICE_CONFIG),
            ("grpc.max_receive_message_length", 16 * 1024 * 1024),
            ("grpc.max_send_message_length", 16 * 1024 * 1024),
            # A restarted server is found quickly.
            ("grpc.initial_reconnect_backoff_ms", 50),
            ("grpc.max_reconnect_backoff_ms", 1000),
            ("grpc.keepalive_time_ms", 30_000),
            *options,
        ]
        self._channel = grpc.insecure_channel(target, options=opts)
        self._stub = pb_grpc.RewardServiceStub(self._channel)
        # Score and ScoreStream take requests serialised here: encoded batches go as they are.
        self._score = self._channel.unary_unary(_SCORE, request_serializer=_serialize, response_deserializer=pb.ScoreResponse.FromString)
        self._score_stream = self._channel.stream_stream(
            _SCORE_STREAM, request_serializer=_serialize, response_deserializer=pb.ScoreResponse.FromString
        )
        self._seq = itertools.count()
        self._episodes = _Episodes(max_resume_frames)
        if wait_ready:
            grpc.channel_ready_future(self._channel).result(timeout=wait_ready)

    # --- scoring ---------------------------------------------------------------------
    def score(self, task: str, frames: Frames, *, timeout: float | None = None) -> list[Result]:
        """Scores frames in one batched call; frames of one episode are scored in order.
        ``frames``: dataset-format dicts, or a ``FrameEncoder`` batch (vector envs).

        A refused frame comes back with ``error`` set; a malformed request raises
        ``grpc.RpcError`` (INVALID_ARGUMENT, NOT_FOUND for an unknown task).
        """
        req = score_request(task, next(self._seq), frames)
        t = timeout if timeout is not None else self.timeout
        resp = self._resilient(task, lambda: self._score(req, timeout=t, wait_for_ready=self.wait_for_ready))
        self._record(task, req, resp)
        return [Result.from_proto(r) for r in resp.results]

    def _record(self, task: str, req: ScoreRequestLike, resp: pb.ScoreResponse) -> None:
        self.frames_scored += len(resp.results)
        self.score_calls += 1
        if resp.results:
            self.model_versions.update((resp.results[0].version, resp.results[-1].version))
        if self.resume:
            self._episodes.record(task, req.frames, resp.results)

    def _resilient(self, task: str, call: Any) -> Any:
        """Runs ``call``; on UNAVAILABLE reconnects with backoff, resumes the task's
        episodes and retries; on RESOURCE_EXHAUSTED waits (RetryInfo) and retries. The
        server refuses both before touching any episode, and a resume restores the
        episodes to before the call, so a retry scores exactly like the first try."""
        if not self.resume:
            return call()
        delays = self.backoff.delays()
        give_up = time.monotonic() + self.backoff.deadline
        resume_needed = False
        while True:
            try:
                if resume_needed:
                    self._resume(task)
                    resume_needed = False
                return call()
            except grpc.RpcError as err:
                code = err.code()
                if code not in _RETRY_CODES or time.monotonic() > give_up:
                    raise
                delay = next(delays)
                if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    delay = retry_after(err) or delay
                else:
                    resume_needed = True
                    self.reconnects += 1
                    log.warning("%s: %s; reconnecting in %.2f s", self.target, err.details(), delay)
                time.sleep(delay)

    def _resume(self, task: str) -> None:
        """Rebuilds this client's live episodes of ``task`` on the server."""
        self.resume_logs(task, self._episodes.snapshot(task))

    def resume_logs(self, task: str, logs: list[tuple[str, _EpisodeLog]]) -> None:
        """Rebuilds these episodes (logs of this or another client) on the server."""
        if not logs:
            return
        # Bounded messages: a few episodes per call.
        for i in range(0, len(logs), 16):
            chunk = logs[i : i + 16]
            req = pb.ResumeEpisodesRequest(
                task=task,
                episodes=[
                    pb.EpisodeResume(
                        episode_id=e,
                        version=lg.version,
                        model_hash=lg.model_hash,
                        frames=[_message(f) for f in lg.frames],
                        subtask=lg.subtask,
                        goal_streak=lg.goal_streak,
                        task_done=lg.task_done,
                    )
                    for e, lg in chunk
                ],
            )
            resp = self._stub.ResumeEpisodes(req, timeout=self.timeout, wait_for_ready=self.wait_for_ready)
            failed = [(e, err) for (e, _), err in zip(chunk, resp.errors, strict=True) if err.field]
            for e, err in failed:
                log.warning("could not resume episode %s: %s: %s", e, err.field, err.reason)
            self._episodes.forget(task, (e for e, _ in failed))
        log.info("resumed %d episodes of %s on %s", len(logs), task, self.target)

    def hand_over(self, task: str, episode_ids: Iterable[str]) -> list[tuple[str, _EpisodeLog]]:
        """Stops tracking these episodes and returns their resume logs, for another client
        (another replica) to :meth:`take_over`."""
        return self._episodes.take(task, episode_ids)

    def take_over(self, task: str, logs: list[tuple[str, _EpisodeLog]]) -> None:
        """Tracks episodes handed over by another client and rebuilds them on this
        client's server, so their next frames score as if they had never moved."""
        self._episodes.adopt(task, logs)
        self.resume_logs(task, logs)

    def end_episodes(self, task: str, episode_ids: Iterable[str]) -> int:
        """Ends episodes explicitly; returns how many the server held."""
        ids = list(episode_ids)
        self._episodes.forget(task, ids)
        resp = self._stub.EndEpisodes(
            pb.EndEpisodesRequest(task=task, episode_ids=ids), timeout=self.timeout, wait_for_ready=self.wait_for_ready
        )
        return resp.ended

    def stream(self, task: str, *, timeout: float | None = None) -> ScoreStream:
        """Opens a bidirectional stream; use as a context manager."""
        return ScoreStream(self, task, timeout)

    # --- metadata --------------------------------------------------------------------
    def describe(self, task: str, *, timeout: float | None = None) -> pb.DescribeTaskResponse:
        return self._stub.DescribeTask(pb.DescribeTaskRequest(task=task), timeout=timeout or self.timeout)

    def health(self, service: str = "", *, timeout: float | None = None) -> str:
        """``SERVING``/``NOT_SERVING``/… from the standard ``grpc.health.v1`` service."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self._channel)
        resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout or self.timeout)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    @property
    def tracked_episodes(self) -> int:
        """Episodes the client could resume."""
        return len(self._episodes)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_END = object()


class ScoreStream:
    """A long-lived ``ScoreStream`` call: each ``score`` sends one batch and waits for its
    response (responses arrive in order, tagged with the request's sequence number). When
    the stream breaks with UNAVAILABLE (server restart, drain) it is reopened and the
    episodes resumed, like ``RewardClient.score``."""

    def __init__(self, client: RewardClient, task: str, timeout: float | None) -> None:
        self.task = task
        self._client = client
        self._timeout = timeout
        self._seq = itertools.count()
        self._open()

    def _open(self) -> None:
        self._requests: queue.Queue[Any] = queue.Queue()
        requests = self._requests
        self._call = self._client._score_stream(self._iter(requests), timeout=self._timeout, wait_for_ready=self._client.wait_for_ready)
        self._responses: Iterator[pb.ScoreResponse] = iter(self._call)
        self._broken = False

    @staticmethod
    def _iter(requests: queue.Queue[Any]) -> Iterator[ScoreRequestLike]:
        while (item := requests.get()) is not _END:
            yield item

    def _roundtrip(self, req: ScoreRequestLike) -> pb.ScoreResponse:
        if self._broken:
            self._call.cancel()
            self._open()
        try:
            self._requests.put(req)
            resp = next(self._responses)
        except (grpc.RpcError, StopIteration):
            self._broken = True
            self._requests.put(_END)
            raise
        if resp.sequence != req.sequence:
            raise RuntimeError(f"stream out of order: sent {req.sequence}, got {resp.sequence}")
        return resp

    def score(self, frames: Frames) -> list[Result]:
        req = score_request(self.task, next(self._seq), frames)
        resp = self._client._resilient(self.task, lambda: self._roundtrip(req))
        self._client._record(self.task, req, resp)
        return [Result.from_proto(r) for r in resp.results]

    def close(self) -> None:
        self._requests.put(_END)
        for _ in self._responses:  # drain until the server closes its side
            pass

    def __enter__(self) -> ScoreStream:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None and not self._broken:
            self.close()
        else:
            self._call.cancel()
