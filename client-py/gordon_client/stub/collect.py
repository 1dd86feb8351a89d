"""Collects stub-env demonstrations in the trainer's dataset format.

    python -m gordon_client.stub.collect --env gordon/StubPlace1-v0 --episodes 20 --failures 8 --out demos/

writes ``OUT/demos.jsonl`` (successes) and ``OUT/failures.jsonl`` (unsuccessful
trajectories, the trainer's validation negatives). Episode ``i`` uses seed ``seed + i``.
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import sys
from typing import cast

import gymnasium as gym
from tqdm import tqdm

from . import STUB_ENVS, register_envs
from .env import StubPlaceEnv
from .scripted import demo_episode, failure_episode, failure_modes

FAILURE_SEED_OFFSET = 1_000_000


def write_jsonl(path: pathlib.Path, episodes: list[list[dict]]) -> None:
    with path.open("w") as f:
        for frames in episodes:
            for fr in frames:
                f.write(json.dumps(fr, separators=(",", ":")) + "\n")


def collect(env_id: str, episodes: int, failures: int, out: pathlib.Path, seed: int = 0, progress: bool = True) -> dict:
    register_envs()
    env = gym.make(env_id)
    base = cast(StubPlaceEnv, env.unwrapped)
    out.mkdir(parents=True, exist_ok=True)
    demos = [demo_episode(env, seed + i, f"demo-{seed + i:06d}") for i in tqdm(range(episodes), desc="demos", disable=not progress)]
    fails: list[list[dict]] = []
    modes: collections.Counter[str] = collections.Counter()
    for j in tqdm(range(failures), desc="failures", disable=not progress):
        s = seed + FAILURE_SEED_OFFSET + j
        frames, mode = failure_episode(env, s, f"fail-{s:07d}", failure_modes(base)[j % len(failure_modes(base))])
        fails.append(frames)
        modes[mode] += 1
    write_jsonl(out / "demos.jsonl", demos)
    if failures:
        write_jsonl(out / "failures.jsonl", fails)
    summary = {
        "env": env_id,
        "demos": episodes,
        "demo_frames": sum(map(len, demos)),
        "failures": failures,
        "failure_modes": dict(modes),
        "out": str(out),
    }
    (out / "collection.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.stub.collect", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(STUB_ENVS))
    p.add_argument("--episodes", type=int, required=True, help="successful demonstrations")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--failures", type=int, default=0, help="unsuccessful trajectories (validation negatives)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 0 or a.failures < 0:
        p.error("--episodes and --failures must be >= 0")
    print(json.dumps(collect(a.env, a.episodes, a.failures, a.out, a.seed, progress=not a.no_progress)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
