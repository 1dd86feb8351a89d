"""Each episode's closest frame to the demos' goal offset, in units of the placement tolerance.

Usage: python offsets.py TASK OBJECT TARGET MARGIN FLOOR [--work work/maniskill]

The offset is OBJECT's centre minus TARGET's (world axes) at the training demos' last
frames; the tolerance per axis is MARGIN times the largest deviation from the median plus
FLOOR, as ``core/src/placement.rs`` fits it. A value below 1 means the gate passes on that
frame. Successes are read on their final 3 % only; every other file on all frames.
"""

import argparse
import glob
import json
import pathlib
from collections import defaultdict

import numpy as np


def load(path: str) -> list[list[dict]]:
    episodes: dict[str, list[dict]] = defaultdict(list)
    with open(path) as f:
        for line in f:
            frame = json.loads(line)
            episodes[frame["episode"]].append(frame)
    return [sorted(v, key=lambda d: d["step"]) for v in episodes.values()]


def offset(frame: dict, obj: str, target: str) -> np.ndarray:
    boxes = {o["id"]: o for o in frame["objects"]}
    return np.array(boxes[obj]["center"]) - np.array(boxes[target]["center"])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("task")
    p.add_argument("object")
    p.add_argument("target")
    p.add_argument("margin", type=float)
    p.add_argument("floor", type=float)
    p.add_argument("--work", type=pathlib.Path, default=pathlib.Path("work/maniskill"))
    a = p.parse_args()
    root = a.work / a.task
    ends = np.array([offset(e[-1], a.object, a.target) for e in load(str(root / "train" / "demos.jsonl"))])
    median = np.median(ends, axis=0)
    tolerance = np.abs(ends - median).max(axis=0) * a.margin + a.floor
    print("median offset", median.round(4), "tolerance", tolerance.round(4))

    def report(name: str, episodes: list[list[dict]], final_only: bool) -> None:
        closest = []
        for e in episodes:
            frames = e[-max(1, int(0.03 * len(e))) :] if final_only else e
            units = [np.max(np.abs(offset(f, a.object, a.target) - median) / tolerance) for f in frames]
            closest.append(min(units))
        print(f"{name:24s} n={len(closest):3d}", np.round(np.sort(closest), 2))

    report("fresh successes", load(str(root / "fresh" / "demos.jsonl")), final_only=True)
    report("fresh failures", load(str(root / "fresh" / "failures.jsonl")), final_only=False)
    report("training failures", load(str(root / "train" / "failures.jsonl")), final_only=False)
    for path in sorted(glob.glob(str(root / "negatives" / "*.jsonl"))):
        report(pathlib.Path(path).stem, load(path), final_only=False)


if __name__ == "__main__":
    main()
