"""Throughput and latency of the reward model: the gordon server against PyTorch baselines.

    python -m gordon_client.bench --baseline torch|torch-grpc|gordon --model models/stub-place1/1 \\
        [--target HOST:PORT | --gordon-bin target/release/gordon] --streams N --batch B --seconds S --seed 0

- ``torch``: the PyTorch model in-process (``N`` threads, each scoring its own ``B`` episodes:
  activity, graph features and one forward pass per batch; no RPC).
- ``torch-grpc``: ``torch_server`` (grpcio around the same model) in a subprocess on
  127.0.0.1:0, driven by ``N`` concurrent ``RewardClient`` streams of ``B`` frames a request.
- ``gordon``: a running gordon server at ``--target`` (or one started from ``--gordon-bin``
  with the model's models root), driven the same way.

Each stream plays ``B`` episodes side by side (one frame of each per request, like a worker
with ``B`` vectorised envs); the frames are stub-env demonstrations (``gordon/StubPlace1-v0``
with the scripted demonstrator, seeds ``seed + i``), each episode slot starting at its own
phase and looping with ``reset`` when its episode ends. Latency is per request round trip
(in-process: per batch). Progress goes to stderr; the last stdout line is a JSON summary.
torch always runs with ``torch.set_num_threads(1)``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..server import ServerProcess, launch_server

POOL_EPISODES = 16


def log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def episode_pool(env_id: str, seed: int, n: int = POOL_EPISODES) -> list[list[list[dict]]]:
    """Objects of each frame of ``n`` deterministic stub-env demonstrations."""
    import gymnasium as gym

    from .. import register_envs
    from ..stub.scripted import demo_episode

    register_envs()
    env = gym.make(env_id)
    return [[f["objects"] for f in demo_episode(env, seed + i, f"pool-{i}")] for i in range(n)]


class Slot:
    """One env of a stream: plays the pool's episodes one after another, from its own phase."""

    def __init__(self, name: str, pool: list[list[list[dict]]], index: int) -> None:
        self.name, self.pool = name, pool
        self.ep = index % len(pool)
        self.t = (7 * index) % len(pool[self.ep])
        self.step = 0
        self.reset = True

    def next(self) -> dict[str, Any]:
        frames = self.pool[self.ep]
        frame = {"episode": self.name, "step": self.step, "reset": self.reset, "objects": frames[self.t]}
        self.reset = False
        self.step += 1
        self.t += 1
        if self.t == len(frames):
            self.ep, self.t, self.step, self.reset = (self.ep + 1) % len(self.pool), 0, 0, True
        return frame


class Recorder:
    def __init__(self) -> None:
        self.records: list[tuple[float, float, int]] = []  # (start, latency s, frames)
        self.errors = 0
        self.lock = threading.Lock()
        self.frames = 0

    def add(self, start: float, latency: float, frames: int, errors: int) -> None:
        with self.lock:
            self.records.append((start, latency, frames))
            self.errors += errors
            self.frames += frames


def run_streams(streams: int, batch: int, pool, warmup: float, seconds: float, make_worker: Callable[[int], Callable]) -> dict:
    """Runs ``streams`` threads, each calling its worker ``(slots, rec, stop)``; keeps the
    requests that started after ``warmup`` and finished within the ``seconds`` after it."""
    rec = Recorder()
    stop = threading.Event()
    ready = threading.Barrier(streams + 1)
    failures: list[BaseException] = []

    def body(s: int) -> None:
        slots = [Slot(f"bench-{s}-{j}", pool, s * batch + j) for j in range(batch)]
        try:
            work = make_worker(s)
            ready.wait()
            work(slots, rec, stop)
        except BaseException as e:  # noqa: BLE001 - reported below
            failures.append(e)
            if not ready.broken:
                ready.abort()

    threads = [threading.Thread(target=body, args=(s,), daemon=True) for s in range(streams)]
    for t in threads:
        t.start()
    try:
        ready.wait()
    except threading.BrokenBarrierError:
        pass
    t0 = time.perf_counter()
    end = t0 + warmup + seconds
    while (now := time.perf_counter()) < end and not failures:
        time.sleep(min(1.0, end - now))
        log(f"{now + min(1.0, end - now) - t0:5.1f} s  {rec.frames} frames  {rec.errors} errors")
    stop.set()
    for t in threads:
        t.join(timeout=60)
    if failures:
        log(f"worker failed: {failures[0]!r}")
    lo, hi = t0 + warmup, t0 + warmup + seconds
    kept = [(lat, n) for (st, lat, n) in rec.records if st >= lo and st + lat <= hi]
    lat_us = np.array([lat for lat, _ in kept]) * 1e6
    pct = (lambda q: float(np.percentile(lat_us, q))) if len(lat_us) else (lambda q: float("nan"))
    return {
        "frames_per_s": sum(n for _, n in kept) / seconds,
        "p50_us": pct(50),
        "p99_us": pct(99),
        "p999_us": pct(99.9),
        "errors": rec.errors + len(failures),
        "requests": len(kept),
    }


def torch_worker(model) -> Callable[[int], Callable]:
    def make(_s: int) -> Callable:
        episodes: dict[str, Any] = {}

        def work(slots: list[Slot], rec: Recorder, stop: threading.Event) -> None:
            while not stop.is_set():
                frames = [s.next() for s in slots]
                t = time.perf_counter()
                objects, flags = [], []
                for f in frames:
                    if f["reset"]:
                        episodes[f["episode"]] = model.new_episode()
                    objects.append(f["objects"])
                    flags.append(episodes[f["episode"]].observe(f["objects"]))
                scores = model.score(objects, flags)
                rec.add(t, time.perf_counter() - t, len(scores), 0)

        return work

    return make


def grpc_worker(target: str, task: str) -> Callable[[int], Callable]:
    from ..client import RewardClient

    def make(_s: int) -> Callable:
        client = RewardClient(target, resume=False, wait_ready=30)

        def work(slots: list[Slot], rec: Recorder, stop: threading.Event) -> None:
            with client, client.stream(task) as stream:
                while not stop.is_set():
                    frames = [s.next() for s in slots]
                    t = time.perf_counter()
                    results = stream.score(frames)
                    rec.add(t, time.perf_counter() - t, len(results), sum(r.error is not None for r in results))

        return work

    return make


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--baseline", required=True, choices=["torch", "torch-grpc", "gordon"])
    p.add_argument("--model", type=pathlib.Path, default=pathlib.Path("models/stub-place1/1"), help="bundle version directory")
    p.add_argument("--target", help="gordon: HOST:PORT of a running server")
    p.add_argument("--gordon-bin", help="gordon: start this binary (serve --models-dir <model>/../..) instead of --target")
    p.add_argument("--streams", type=int, default=1)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=1.0, help="seconds run before measuring")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", default="gordon/StubPlace1-v0")
    a = p.parse_args(argv)
    if a.streams < 1 or a.batch < 1 or a.seconds <= 0:
        p.error("--streams and --batch must be >= 1, --seconds > 0")
    if a.baseline == "gordon" and not (a.target or a.gordon_bin):
        p.error("gordon needs --target or --gordon-bin")

    manifest = json.loads((a.model / "manifest.json").read_text())
    task = manifest["task"]
    pool = episode_pool(a.env, a.seed)
    log(f"{a.baseline}: {len(pool)} episodes ({sum(map(len, pool))} frames), {a.streams} streams x {a.batch} frames, {a.seconds} s")
    server: ServerProcess | None = None
    try:
        if a.baseline == "torch":
            import torch

            from .torch_model import TorchRewardModel

            torch.set_num_threads(1)
            make = torch_worker(TorchRewardModel.load(a.model))
        elif a.baseline == "torch-grpc":
            workers = max(16, a.streams + 4)
            cmd = [sys.executable, "-m", "gordon_client.bench.torch_server", "--model", str(a.model), "--workers", str(workers)]
            server = ServerProcess(cmd, stderr=subprocess.DEVNULL)
            target = server.target
            log(f"torch_server at {target}")
            make = grpc_worker(target, task)
        else:
            target = a.target
            if a.gordon_bin:
                server = launch_server(a.gordon_bin, a.model.resolve().parent.parent, stderr=subprocess.DEVNULL)
                target = server.target
                log(f"gordon at {target}")
            make = grpc_worker(target, task)
        summary = run_streams(a.streams, a.batch, pool, a.warmup, a.seconds, make)
    finally:
        if server is not None:
            server.stop()
    out = {"baseline": a.baseline, **summary, "streams": a.streams, "batch": a.batch, "seconds": a.seconds}
    print(json.dumps(out))
    return 0 if summary["requests"] else 1


if __name__ == "__main__":
    sys.exit(main())
