"""Client cost per frame of building a ``ScoreRequest``: frame dicts (one protobuf object
per box, ``frame_to_proto``) against ``FrameEncoder`` batches from numpy arrays (what
``LearnedRewardVector`` sends for envs that publish ``scene_boxes``), side by side in one
run. No server: this is the Python side only.

    .venv/bin/python scripts/bench_client_frames.py [--objects 15] [--envs 8] [--repeats 7]

The layout is a ManiSkill3 StackCube scene's: 12 robot links (world AABBs) and 3 task
bodies; ``--oriented`` gives the task bodies an orientation. Prints a JSON line with the
median µs per frame of each path (over ``--repeats`` rounds) and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from gordon_client.client import score_request
from gordon_client.frames import FrameEncoder
from gordon_client.scene import SceneBoxes, SceneLayout


def layout(objects: int, oriented: bool) -> SceneLayout:
    robot = max(objects - 3, 0)
    ids = tuple(f"panda_link{k}" for k in range(robot)) + tuple(f"cube{k}" for k in range(objects - robot))
    classes = tuple("panda_link" for _ in range(robot)) + tuple("cube_red" for _ in range(objects - robot))
    flags = tuple(k < robot for k in range(objects))
    return SceneLayout(ids, classes, flags, tuple(oriented and not r for r in flags), 3)


def per_frame_us(fn, frames: int, rounds: int, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(rounds):
            fn()
        samples.append((time.perf_counter() - t) / (rounds * frames) * 1e6)
    return statistics.median(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--objects", type=int, default=15)
    ap.add_argument("--envs", type=int, default=8, help="frames per request (sub-envs)")
    ap.add_argument("--rounds", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--oriented", action="store_true")
    args = ap.parse_args()
    lay = layout(args.objects, args.oriented)
    rng = np.random.default_rng(0)
    n, m = args.envs, args.objects
    boxes = [
        SceneBoxes(lay, rng.normal(size=(m, 3)).round(6), rng.random((m, 3)).round(6), rng.normal(size=(m, 4)).round(6)) for _ in range(n)
    ]
    dicts = [b.objects() for b in boxes]
    stacked = [np.stack([getattr(b, k) for b in boxes]) for k in ("center", "half_extents", "orientation")]
    episodes, steps = [f"worker-{i}" for i in range(n)], [1000 + i for i in range(n)]
    enc = FrameEncoder(lay)

    def from_dicts():
        return score_request(
            "StackCube-v1", 1, [{"episode": e, "step": s, "objects": o} for e, s, o in zip(episodes, steps, dicts, strict=True)]
        )

    def from_arrays():
        return score_request("StackCube-v1", 1, enc.batch(episodes, steps, *stacked))

    assert from_dicts().SerializeToString() == from_arrays().data, "the two paths disagree"
    dict_us = per_frame_us(from_dicts, n, args.rounds, args.repeats)
    array_us = per_frame_us(from_arrays, n, args.rounds, args.repeats)
    print(
        json.dumps(
            {
                "objects": m,
                "envs": n,
                "oriented": args.oriented,
                "dicts_us_per_frame": round(dict_us, 2),
                "encoder_us_per_frame": round(array_us, 2),
                "speedup": round(dict_us / array_us, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
