"""A subtask bundle against fresh successes and the negatives (issue: the per-subtask models
must pass the same negatives as the full-task ones before a chain can use them).

    python -m gordon_client.maniskill.subtask_eval --server 127.0.0.1:50051 --task stackcube-subtasks \\
        --val work/stackcube/fresh --negatives work/stackcube/negatives --out subtasks-eval.json

Each episode is streamed to the service twice. Unpinned, as the sequential executor sees it:
in how many episodes each subtask is reported done (the executor's switches), which of the
simulator's stage predicates hold on the frame of each switch (a switch is right when the
subtask's stage holds there), and whether the task is reported done. Pinned to the last
subtask (as its subpolicy is paid): whether its goal fires on the last 3 % of the frames
and ever, and ``end_win``, the fraction of (fresh success, episode) pairs whose final frame
is closer to the last subtask's goal embedding. On the fresh successes these are recall; on
a negative kind, false positives.

Every number is reported twice: on the recorded boxes (``kinds``) and through the paper's
detection noise (``noisy``: centre σ 1 cm per axis, half-extent σ 5 %, every frame, seeded
per episode; ``--center-sigma 0 --scale-sigma 0`` skips it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import uuid
from typing import Any

import numpy as np

from ..client import RewardClient
from ..detection_noise import DetectionNoise
from .starts import read_episodes, score_episode

#: Share of an episode's last frames on which a goal counts as recalled (as ``gordon eval``).
FINAL_FRACTION = 0.03


def episode_record(client: RewardClient, task: str, frames: list[dict[str, Any]], last: int, tag: str) -> dict[str, Any]:
    free = score_episode(client, task, frames, f"{tag}-free", label=f"episode {tag}-free")
    pinned = score_episode(client, task, frames, f"{tag}-last", subtask=last, label=f"episode {tag}-last")
    switches = [(t, r.subtask) for t, r in enumerate(free) if r.subtask_done]
    tail = max(1, math.ceil(FINAL_FRACTION * len(frames)))
    return {
        "done": sorted({m for _, m in switches}),
        "stages_at_switch": {int(m): frames[t].get("stages", {}) for t, m in reversed(switches)},
        "task_done": any(r.task_done for r in free),
        "goal_final": any(r.goal for r in pinned[-tail:]),
        "goal_ever": any(r.goal for r in pinned),
        "final_distance": pinned[-1].distance,
    }


def summarise(records: list[dict[str, Any]], subtasks: int, success_distances: list[float]) -> dict[str, Any]:
    n = len(records)
    switch = {}
    for m in range(subtasks):
        at = [r["stages_at_switch"][m] for r in records if m in r["done"]]
        names = sorted({k for s in at for k in s})
        switch[m] = {"rate": len(at) / n, "stages": {k: float(np.mean([bool(s.get(k, False)) for s in at])) for k in names}}
    wins = [s < r["final_distance"] for s in success_distances for r in records]
    return {
        "episodes": n,
        "switch": switch,
        "task_done": float(np.mean([r["task_done"] for r in records])),
        "last_goal_final": float(np.mean([r["goal_final"] for r in records])),
        "last_goal_ever": float(np.mean([r["goal_ever"] for r in records])),
        "last_end_win": float(np.mean(wins)) if wins else None,
    }


def true_or_false(value: str) -> bool:
    """A command-line boolean, spelled as ``gordon eval``'s ``--noise-robots``."""
    if value.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {value!r}")
    return value.lower() == "true"


def kind_summaries(
    client: RewardClient,
    task: str,
    sets: dict[str, dict[str, list[dict[str, Any]]]],
    subtasks: int,
    tag: str,
    noise: DetectionNoise | None,
) -> dict[str, Any]:
    """Per set of episodes (``fresh`` first, then each negative kind; episode id → frames):
    :func:`summarise` of its episodes, each perturbed by ``noise`` when given (its stream
    keyed by set and episode id)."""
    records: dict[str, list[dict[str, Any]]] = {}
    for name, episodes in sets.items():
        records[name] = []
        for k, (ep, frames) in enumerate(episodes.items()):
            if noise is not None:
                frames = noise.perturb_episode(frames, f"{name}/{ep}")
            records[name].append(episode_record(client, task, frames, subtasks - 1, f"{tag}-{name}-{k}"))
    success = [r["final_distance"] for r in records["fresh"]]
    return {name: summarise(recs, subtasks - 1, [] if name == "fresh" else success) for name, recs in records.items()}


def print_table(title: str, kinds: dict[str, Any], subtasks: int) -> None:
    print(title)
    print(
        f"{'':14s}"
        + "".join(f"{'switch ' + str(m):>10s}" for m in range(subtasks - 1))
        + f"{'task_done':>11s}{'goal@end':>10s}{'goal ever':>11s}{'end_win':>9s}"
    )
    for name, s in kinds.items():
        cells = "".join(f"{s['switch'][m]['rate']:>10.2f}" for m in range(subtasks - 1))
        win = "" if s["last_end_win"] is None else f"{s['last_end_win']:.2f}"
        print(f"{name:14s}{cells}{s['task_done']:>11.2f}{s['last_goal_final']:>10.2f}{s['last_goal_ever']:>11.2f}{win:>9s}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.subtask_eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--server", required=True)
    p.add_argument("--task", required=True, help="a served task with subtasks")
    p.add_argument("--val", type=pathlib.Path, required=True, help="fresh collection: its demos.jsonl are the successes")
    p.add_argument("--negatives", type=pathlib.Path, required=True, help="directory of <kind>.jsonl (gordon_client.maniskill.negatives)")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the detection noise")
    p.add_argument("--center-sigma", type=float, default=0.01, help="centre noise σ per axis (0.01 = 1 cm)")
    p.add_argument("--scale-sigma", type=float, default=0.05, help="half-extent relative scale noise σ per axis")
    p.add_argument(
        "--noise-robots",
        type=true_or_false,
        default=True,
        metavar="{true,false}",
        help="perturb the robot's boxes too (false: as from the arm's kinematics)",
    )
    p.add_argument("--out", type=pathlib.Path)
    a = p.parse_args(argv)
    try:
        noise = DetectionNoise(a.center_sigma, a.scale_sigma, a.noise_seed, a.noise_robots)
    except ValueError as e:
        p.error(str(e))
    noisy = a.center_sigma > 0 or a.scale_sigma > 0
    prefix = uuid.uuid4().hex[:8]
    with RewardClient(a.server, resume=False) as client:
        subtasks = len(client.describe(a.task).subtasks)
        if subtasks < 2:
            p.error(f"task {a.task!r} has {subtasks} subtasks: nothing to chain")
        paths = {"fresh": a.val / "demos.jsonl"} | {f.stem: f for f in sorted(a.negatives.glob("*.jsonl"))}
        sets = {name: read_episodes(path) for name, path in paths.items()}  # read once: both passes stream them
        report: dict[str, Any] = {
            "task": a.task,
            "subtasks": subtasks,
            "kinds": kind_summaries(client, a.task, sets, subtasks, f"se-{prefix}", None),
        }
        if noisy:
            report["noise"] = dataclasses.asdict(noise)
            report["noisy"] = kind_summaries(client, a.task, sets, subtasks, f"se-{prefix}-noisy", noise)
    print_table("clean", report["kinds"], subtasks)
    if noisy:
        print()
        print_table(
            f"detection noise: centre σ {noise.center_sigma}, scale σ {noise.scale_sigma}, seed {noise.seed}"
            + ("" if noise.robots else ", robot boxes as given"),
            report["noisy"],
            subtasks,
        )
    if a.out:
        a.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
