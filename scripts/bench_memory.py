"""Memory benchmark: RSS of a `gordon serve` holding N concurrent episodes (default 10k).

    .venv/bin/python scripts/bench_memory.py [--episodes 10000] [--task stub-place1]

Starts the server on 127.0.0.1:0 over the bundled models, opens the episodes in 1000-frame
requests (each with every object of the task, slightly different positions), scores a few
more frames of each, and prints a JSON line: RSS before/after, per-episode bytes.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import random
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from gordon_client import RewardClient  # noqa: E402

from conftest import serve  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=10_000)
    ap.add_argument("--task", default="stub-place1")
    ap.add_argument("--frames", type=int, default=5, help="frames per episode")
    args = ap.parse_args()
    rng = random.Random(0)
    with serve(ROOT / "models") as s, RewardClient(s.target, resume=False) as c:
        d = c.describe(args.task)
        classes = list(d.classes)[: d.max_objects]

        def objects(e: int) -> list[dict]:
            return [
                {
                    "id": f"{k}-{e % 7}",
                    "class": k,
                    "robot": k == "gripper",
                    "center": [rng.uniform(0.1, 0.9) for _ in range(d.box_dim)],
                    "half_extents": [0.03] * d.box_dim,
                }
                for k in classes
            ]

        c.score(args.task, [{"episode": "warm", "step": 0, "reset": True, "objects": objects(0)}])
        before = s.rss_kib()
        for step in range(args.frames):
            for base in range(0, args.episodes, 1000):
                n = min(1000, args.episodes - base)
                rs = c.score(
                    args.task,
                    [{"episode": f"m{e}", "step": step, "reset": step == 0, "objects": objects(e)} for e in range(base, base + n)],
                )
                assert all(r.error is None for r in rs), next(r.error for r in rs if r.error)
        after = s.rss_kib()
        live = [ln for ln in s.metrics().splitlines() if ln.startswith(("gordon_live_episodes ", "gordon_episode_bytes "))]
    print(
        json.dumps(
            {
                "episodes": args.episodes,
                "rss_before_mb": round(before / 1024, 1),
                "rss_after_mb": round(after / 1024, 1),
                "rss_per_episode_bytes": round((after - before) * 1024 / args.episodes),
                "server": live,
            }
        )
    )


if __name__ == "__main__":
    main()
