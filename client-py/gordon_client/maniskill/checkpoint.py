"""Resumable SAC runs: the latest checkpoint of a run (policy, replay buffer, the episode
count at that step), written atomically, and what a resumed run keeps of its logs.

The restart rule: a run resumes from its latest checkpoint at env step k with the policy,
the optimiser states and the replay buffer as they were at k; the episodes running at k
are lost (the envs are reset), so ``episodes.csv`` keeps the episodes that ended by step k
and goes on from there, and ``evals.csv`` keeps the evaluations up to k. SB3's
``progress.csv`` of the cut-off part is kept as ``progress.<k>.csv``. A checkpoint without
its replay buffer (a policy kept across machines: the buffer is ~130 MB) resumes with an
empty one, refilled for ``--learning-starts`` env steps before the updates go on.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
from dataclasses import dataclass
from typing import Any

CHECKPOINT = "checkpoint"


@dataclass(frozen=True)
class Checkpoint:
    directory: pathlib.Path
    env_steps: int

    @property
    def policy(self) -> pathlib.Path:
        return self.directory / "sac.zip"

    @property
    def replay_buffer(self) -> pathlib.Path:
        return self.directory / "replay_buffer.pkl"


def latest_checkpoint(out: pathlib.Path) -> Checkpoint | None:
    """The run's checkpoint, if a complete one was written."""
    meta = out / CHECKPOINT / "meta.json"
    if not meta.is_file():
        return None
    info = json.loads(meta.read_text())
    return Checkpoint(out / CHECKPOINT, int(info["env_steps"]))


def save_checkpoint(model: Any, out: pathlib.Path) -> Checkpoint:
    """Writes the policy and replay buffer into a fresh directory and swaps it in, so a
    run killed mid-write still has its previous checkpoint."""
    final = out / CHECKPOINT
    tmp = out / f".{CHECKPOINT}.tmp"
    old = out / f".{CHECKPOINT}.old"
    for d in (tmp, old):
        _remove(d)
    tmp.mkdir(parents=True)
    model.save(tmp / "sac.zip")
    model.save_replay_buffer(tmp / "replay_buffer.pkl")
    (tmp / "meta.json").write_text(json.dumps({"env_steps": int(model.num_timesteps)}) + "\n")
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    _remove(old)
    return Checkpoint(final, int(model.num_timesteps))


def _remove(d: pathlib.Path) -> None:
    if d.exists():
        for f in d.iterdir():
            f.unlink()
        d.rmdir()


def keep_rows_until(path: pathlib.Path, env_steps: int) -> int:
    """Truncates a CSV with an ``env_steps`` column to the rows at or before
    ``env_steps``; returns how many rows it keeps (0 when there is no file)."""
    if not path.is_file():
        return 0
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        rows = list(reader)
    if header is None:
        return 0
    col = header.index("env_steps")
    kept = [r for r in rows if int(r[col]) <= env_steps]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(kept)
    os.replace(tmp, path)
    return len(kept)
