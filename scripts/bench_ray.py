"""Scale-out benchmarks (BENCHMARKS "Many machines"), not CI:

1. ``scaling``: aggregate env steps/s of N Ray env runners (``gordon_client.ray.train
   --address local``) against 1 and 2 ``gordon serve`` replicas on this machine, every
   reward from the service, and the same collection in one process without Ray
   (``--address none``, 1 runner) for the per-frame overhead Ray adds. The runners step
   the policy's sampled actions with no learning (``--utd 0``) so that what is measured is
   env + policy + reward service + Ray, not SAC's updates.
2. ``sac``: ``gordon_client.ray.train`` on a ManiSkill3 task (``--sac-env``, learned reward
   from the bundled model) while SAC learns, with and without ``--overlap`` (the runners
   step the next round while the learner trains), for each ``--sac-utd``; side by side,
   interleaved, median of ``--repeats``.
3. ``recovery``: a ReplicaClient over two replicas scoring one episode frame by frame; its
   replica is killed (``kill -9``) or drained (SIGTERM) and the time from the kill to the
   first successful reward (on the other replica) is recorded; p50/p99 over ``--kills``.

    .venv/bin/python scripts/bench_ray.py [--runners 1 2 4 8] [--steps 3000] [--repeats 3] [--kills 20] \\
        [--only scaling|sac|recovery] [--out docs/ray-bench.json]

Results are written to ``--out`` as each part ends (a rerun keeps the recovery numbers
there and redoes the scaling).
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from stages import last_json, log  # noqa: E402

from gordon_client.frames import FrameEncoder  # noqa: E402
from gordon_client.replicas import ReplicaClient  # noqa: E402
from gordon_client.scene import SceneLayout  # noqa: E402

from conftest import Server  # noqa: E402

MODELS = ROOT / "models"
ENV, TASK = "gordon/StubPlace3-v0", "stub-place3"


def save(out: pathlib.Path, results: dict[str, Any]) -> None:
    out.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")


def ray_train(cmd: list[str]) -> dict[str, Any]:
    """Runs a ``gordon_client.ray.train`` command; its summary (the last stdout line)."""
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(run.stderr[-3000:])
    return last_json(run.stdout)


def collect_rate(servers: list[Server], runners: int, steps: int, address: str) -> dict[str, Any]:
    target = "ipv4:" + ",".join(s.target for s in servers) if len(servers) > 1 else servers[0].target
    with tempfile.TemporaryDirectory() as out:
        cmd = [
            sys.executable, "-m", "gordon_client.ray.train", "--address", address, "--num-cpus", str(os.cpu_count() or 2),
            "--env", ENV, "--task", TASK, "--server", target, "--env-runners", str(runners), "--steps", str(steps),
            "--rollout", "50", "--utd", "0", "--learning-starts", "0", "--net", "256", "256",
            "--checkpoint-every", "0", "--out", out,
        ]  # fmt: skip
        return ray_train(cmd)


def scaling(a: argparse.Namespace, results: dict[str, Any]) -> None:
    """Every configuration once per repeat, interleaved (both replicas up throughout, the
    1-replica runs using the first), the median of the repeats reported."""
    configs = [("none", 1, 1)] + [("local", n, r) for r in (1, 2) for n in a.runners]
    samples: dict[str, list[float]] = {}
    servers = [Server(MODELS), Server(MODELS)]
    try:
        for rep in range(a.repeats):
            for address, n, replicas in configs:
                key = f"{'ray' if address == 'local' else 'single-process'}/{n} runners/{replicas} replicas"
                s = collect_rate(servers[:replicas], n, a.steps, address)
                samples.setdefault(key, []).append(s["env_steps_per_s"])
                log(f"repeat {rep}: {key}: {s['env_steps_per_s']} env steps/s")
    finally:
        for s in servers:
            s.stop()
    rows = {}
    for (address, n, replicas), (key, rates) in zip(configs, samples.items(), strict=True):
        rows[key] = {
            "address": address,
            "runners": n,
            "replicas": replicas,
            "env_steps_per_s": round(float(np.median(rates)), 1),
            "samples": rates,
        }
    results["scaling"] = rows
    results["scaling_steps"] = a.steps
    single, ray1 = rows["single-process/1 runners/1 replicas"], rows["ray/1 runners/1 replicas"]
    results["ray_overhead_us_per_frame"] = round(1e6 * (1 / ray1["env_steps_per_s"] - 1 / single["env_steps_per_s"]), 1)
    save(a.out, results)


def sac(a: argparse.Namespace, results: dict[str, Any]) -> None:
    from gordon_client.maniskill.envs import task_name

    configs = [(utd, overlap) for utd in a.sac_utd for overlap in (False, True)]
    samples: dict[tuple[float, bool], list[float]] = {}
    with Server(MODELS) as server:
        for rep in range(a.repeats):
            for utd, overlap in configs:
                with tempfile.TemporaryDirectory() as out:
                    cmd = [
                        sys.executable, "-m", "gordon_client.ray.train", "--address", "local", "--num-cpus", "2",
                        "--env", a.sac_env, "--task", task_name(a.sac_env), "--server", server.target,
                        "--env-runners", str(a.sac_runners), "--steps", str(a.sac_steps), "--rollout", "50",
                        "--utd", str(utd), "--learning-starts", "500", "--batch-size", "256", "--net", "256", "256", "256",
                        "--max-episode-steps", "50", "--checkpoint-every", "0", "--out", out,
                    ] + (["--overlap"] if overlap else [])  # fmt: skip
                    rate = ray_train(cmd)["env_steps_per_s"]
                samples.setdefault((utd, overlap), []).append(rate)
                log(f"repeat {rep}: {a.sac_env} UTD {utd} overlap {overlap}: {rate} env steps/s")
    results["sac"] = {
        f"{a.sac_env}/{a.sac_runners} runners/UTD {utd}/{'overlap' if overlap else 'in turn'}": {
            "env_steps_per_s": round(float(np.median(rates)), 1),
            "samples": rates,
        }
        for (utd, overlap), rates in samples.items()
    }
    results["sac_steps"] = a.sac_steps
    save(a.out, results)


def episode_frames() -> list:
    """One StubPlace3 demonstration, encoded frame by frame (one frame per request)."""
    import gymnasium as gym

    from gordon_client.stub import register_envs
    from gordon_client.stub.scripted import demo_episode

    register_envs()
    demo = demo_episode(gym.make(ENV), 4242, "x")
    layout = SceneLayout.of(demo[0]["objects"])
    out = []
    for t, frame in enumerate(demo):
        c, h, q = (x[None] for x in layout.arrays(frame["objects"]))
        out.append((t, c, h, q, t == 0, t == len(demo) - 1, layout))
    return out


def recovery(a: argparse.Namespace, results: dict[str, Any]) -> None:
    frames = episode_frames()
    # Each failover logs a line per retry; the numbers are what this measures.
    logging.getLogger("gordon_client").setLevel(logging.ERROR)
    for (how, sig), after in itertools.product((("kill -9", signal.SIGKILL), ("SIGTERM drain", signal.SIGTERM)), a.failover_after):
        key = f"recovery/{how}/failover_after {after} s"
        if key in results:
            continue
        times = []
        for k in range(a.kills):
            servers = [Server(MODELS), Server(MODELS)]
            try:
                with ReplicaClient([s.target for s in servers], failover_after=after) as client:
                    episode = f"kill{k}"
                    cut = len(frames) // 2
                    for t, c, h, q, reset, end, layout in frames[:cut]:
                        client.score(TASK, FrameEncoder(layout).batch([episode], [t], c, h, q, resets=[reset], ends=[end]))
                    home = client.replica_of(TASK, episode)
                    assert home is not None
                    servers[home].proc.send_signal(sig)
                    servers[home].proc.wait(timeout=30)
                    t0 = time.perf_counter()
                    t, c, h, q, reset, end, layout = frames[cut]
                    (r,) = client.score(TASK, FrameEncoder(layout).batch([episode], [t], c, h, q, resets=[reset], ends=[end]))
                    times.append(time.perf_counter() - t0)
                    assert r.error is None and client.replica_of(TASK, episode) == 1 - home
            finally:
                for s in servers:
                    s.stop()
        ms = np.array(times) * 1e3
        results[key] = {
            "kills": a.kills,
            "p50_ms": round(float(np.percentile(ms, 50)), 1),
            "p99_ms": round(float(np.percentile(ms, 99)), 1),
            "max_ms": round(float(ms.max()), 1),
            "failover_after_s": after,
        }
        log(f"{key}: {results[key]}")
        save(a.out, results)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runners", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--steps", type=int, default=3000, help="env steps per scaling measurement")
    p.add_argument("--repeats", type=int, default=3, help="rounds over the scaling configurations (median reported)")
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--failover-after", type=float, nargs="+", default=[1.0, 0.2], help="ReplicaClient's failover_after (s)")
    p.add_argument("--only", choices=("scaling", "sac", "recovery"))
    p.add_argument("--sac-env", default="PushCube-v1")
    p.add_argument("--sac-runners", type=int, default=2)
    p.add_argument("--sac-steps", type=int, default=4000)
    p.add_argument("--sac-utd", type=float, nargs="+", default=[0.25, 0.125])
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "ray-bench.json")
    a = p.parse_args()
    results = json.loads(a.out.read_text()) if a.out.is_file() else {}
    results["machine"] = f"{os.cpu_count()} cores"
    if a.only in (None, "scaling"):
        scaling(a, results)
    if a.only in (None, "sac"):
        sac(a, results)
    if a.only in (None, "recovery"):
        recovery(a, results)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
