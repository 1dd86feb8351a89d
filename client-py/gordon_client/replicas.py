"""Several reward-server replicas behind one client: each episode stays on one replica for
its lifetime (the server holds its activity history and progress), and when a replica
dies or drains, its episodes are resumed on another one from the client's resume log, so
their rewards are exactly those an uninterrupted run would give.

    >>> client = ReplicaClient("ipv4:127.0.0.1:50051,127.0.0.1:50052")
    >>> client.score("stub-place1", frames)   # frames of one episode go to one replica

gRPC's own ``round_robin`` balances *calls*, which would send an episode's frames to
different replicas; this client balances *episodes* (a new episode goes to a live
replica holding the fewest, picked by the episode id's hash among ties) and fails over per episode.
``ReplicaClient("dns:///server:50051")`` takes every address the name resolves to when it
is built (``docker compose --scale server=N``); a replica that fails is not taken back.
"""

from __future__ import annotations

import logging
import socket
import threading
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import grpc

from .client import Backoff, Frames, Result, RewardClient
from .frames import EncodedFrames

log = logging.getLogger(__name__)


Resolver = Callable[[str, int], Sequence[str]]


def resolve_host(host: str, port: int) -> list[str]:
    """The addresses ``host`` resolves to (A and AAAA records), as the system resolver
    returns them."""
    return [str(info[4][0]) for info in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)]


def replica_targets(target: str | Sequence[str], resolve: Resolver = resolve_host) -> list[str]:
    """One ``HOST:PORT`` per replica, from ``"ipv4:HOST:P1,HOST:P2"`` (gRPC's address-list
    syntax), ``"HOST:P1,HOST:P2"``, a list, or ``"dns:///NAME:PORT"``: every address NAME
    resolves to now (a compose service scaled to N, a headless Kubernetes service), sorted
    so that every worker sees the replicas in one order."""
    if not isinstance(target, str):
        return list(target)
    if target.startswith("dns:"):
        name = target[len("dns:") :].lstrip("/")
        if "/" in name:  # dns://AUTHORITY/NAME:PORT: the authority is the resolver's, not ours
            name = name.split("/", 1)[1]
        host, sep, port = name.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"{target!r}: a dns: target needs NAME:PORT")
        addresses = sorted(set(resolve(host.strip("[]"), int(port))))
        if not addresses:
            raise ValueError(f"{target!r}: {host} resolves to no address")
        return [f"[{a}]:{port}" if ":" in a else f"{a}:{port}" for a in addresses]
    body = target
    for scheme in ("ipv4:", "ipv6:"):
        if body.startswith(scheme):
            body = body[len(scheme) :]
    out = [t.strip() for t in body.split(",") if t.strip()]
    if not out:
        raise ValueError(f"no replica address in {target!r}")
    return out


def connect(target: str, *, replicas: bool = False, **kwargs: Any) -> RewardClient | ReplicaClient:
    """A :class:`ReplicaClient` for a list of replicas (``ipv4:H:P1,H:P2``) or, with
    ``replicas``, for every address a ``dns:`` name resolves to; else a RewardClient."""
    if replicas or "," in target:
        return ReplicaClient(target, **kwargs)
    return RewardClient(target, **kwargs)


class NoReplicaLeft(RuntimeError):
    """Every replica failed."""


class ReplicaClient:
    """Scores frames on several replicas, one replica per episode; see the module doc.

    ``failover_after``: seconds a replica may stay unreachable (retried with backoff)
    before its episodes move to another one.
    """

    def __init__(
        self,
        target: str | Sequence[str],
        *,
        failover_after: float = 1.0,
        timeout: float = 10.0,
        resolve: Resolver = resolve_host,
        **kwargs: Any,
    ) -> None:
        self.targets = replica_targets(target, resolve)
        backoff = Backoff(initial=0.02, maximum=0.2, deadline=failover_after)
        self.replicas = [
            RewardClient(t, timeout=timeout, wait_ready=None, backoff=backoff, wait_for_ready=False, **kwargs) for t in self.targets
        ]
        self._home: dict[tuple[str, str], int] = {}
        self._down: set[int] = set()
        self._lock = threading.Lock()
        #: Episodes moved to another replica after theirs failed.
        self.failovers = 0

    @property
    def frames_scored(self) -> int:
        return sum(r.frames_scored for r in self.replicas)

    def replica_of(self, task: str, episode: str) -> int | None:
        return self._home.get((task, episode))

    def _live(self) -> list[int]:
        live = [i for i in range(len(self.replicas)) if i not in self._down]
        if not live:
            raise NoReplicaLeft(f"every replica failed: {self.targets}")
        return live

    def _assign(self, task: str, episode: str, reset: bool) -> int:
        key = (task, episode)
        home = self._home.get(key)
        if home is None or reset or home in self._down:
            load = {i: 0 for i in self._live()}
            for (t, _), i in self._home.items():
                if t == task and i in load:
                    load[i] += 1
            # Among the least loaded, the episode id's hash decides: clients that hold one
            # episode each (one per env runner) still spread over the replicas.
            fewest = min(load.values())
            ties = [i for i in sorted(load) if load[i] == fewest]
            home = ties[zlib.crc32(episode.encode()) % len(ties)]
            self._home[key] = home
        return home

    def score(self, task: str, frames: Frames, *, timeout: float | None = None) -> list[Result]:
        """Scores the frames, each episode's on its replica, in order; results in the
        frames' order. A replica that fails is dropped and its episodes resumed elsewhere."""
        if not isinstance(frames, EncodedFrames):
            frames = list(frames)
        items = _split(frames)
        with self._lock:
            order: dict[int, list[int]] = {}
            for k, (episode, reset, _) in enumerate(items):
                order.setdefault(self._assign(task, episode, reset), []).append(k)
            results: list[Result | None] = [None] * len(items)
            pending = list(order.items())
            while pending:
                replica, idx = pending.pop()
                try:
                    got = self.replicas[replica].score(task, _subset(frames, items, idx), timeout=timeout)
                except grpc.RpcError as err:
                    if err.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                        raise
                    moved = self._fail_over(task, replica, err)
                    regroup: dict[int, list[int]] = {}
                    for k in idx:
                        regroup.setdefault(moved[items[k][0]], []).append(k)
                    pending.extend(regroup.items())
                    continue
                for k, r in zip(idx, got, strict=True):
                    results[k] = r
                for k in idx:
                    episode, _, end = items[k]
                    if end:
                        self._home.pop((task, episode), None)
        return [r for r in results if r is not None]

    def _fail_over(self, task: str, replica: int, err: grpc.RpcError) -> dict[str, int]:
        """Marks ``replica`` down and resumes its episodes (of every task) on the live
        replicas; returns the new home of each of ``task``'s moved episodes."""
        self._down.add(replica)
        log.warning("replica %s failed (%s); moving its episodes", self.targets[replica], err.details())
        moved: dict[str, int] = {}
        tasks = {t for (t, _), i in self._home.items() if i == replica} | {task}
        for t in tasks:
            ids = [e for (tt, e), i in self._home.items() if tt == t and i == replica]
            logs = self.replicas[replica].hand_over(t, ids)
            for e in ids:
                del self._home[(t, e)]
            by_home: dict[int, list[Any]] = {}
            for e in ids:
                home = self._assign(t, e, reset=True)
                if t == task:
                    moved[e] = home
            for e, lg in logs:
                by_home.setdefault(self._home[(t, e)], []).append((e, lg))
            for home, chunk in by_home.items():
                self.replicas[home].take_over(t, chunk)
            self.failovers += len(ids)
        return moved

    def close(self) -> None:
        for r in self.replicas:
            r.close()

    def __enter__(self) -> ReplicaClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _split(frames: Frames) -> list[tuple[str, bool, bool]]:
    """(episode, reset, end) of each frame."""
    if isinstance(frames, EncodedFrames):
        return list(zip(frames.episodes, frames.resets, frames.ends, strict=True))
    out = []
    for f in frames:
        episode = f.get("episode_id", f.get("episode"))
        out.append((str(episode), bool(f.get("reset", False)), bool(f.get("end", False))))
    return out


def _subset(frames: Frames, items: list[tuple[str, bool, bool]], idx: list[int]) -> Frames:
    if isinstance(frames, EncodedFrames):
        return frames.subset(idx)
    as_list: list[Mapping[str, Any]] = list(frames)
    return [as_list[k] for k in idx]
