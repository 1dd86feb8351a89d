"""Start states for subtask policies (paper §3.3, DESIGN 2.7).

Subpolicy ``m`` trains from the demos' simulator states at the *discovered* end of subtask
``m − 1``: each demo is replayed through the reward service as a fresh episode, and the
frame at which the service reports ``subtask_done`` for subtask ``m − 1`` is the boundary.
The states come from the demo collection's ``states.npz`` (one ``(T, D)`` array per episode).
"""

from __future__ import annotations

import collections
import json
import pathlib
import uuid
from typing import Any

import numpy as np

from ..client import RewardClient
from .scene import as_numpy


def read_episodes(path: pathlib.Path) -> dict[str, list[dict[str, Any]]]:
    """A dataset ``.jsonl``'s episodes: episode id → frames, in order."""
    episodes: dict[str, list[dict[str, Any]]] = collections.OrderedDict()
    with path.open() as f:
        for line in f:
            fr = json.loads(line)
            episodes.setdefault(fr["episode"], []).append(fr)
    return episodes


def read_demos(demos: pathlib.Path) -> dict[str, list[dict[str, Any]]]:
    """Successful demos of a collection directory: episode id → frames, in order."""
    return read_episodes(demos / "demos.jsonl")


def score_episode(
    client: RewardClient, task: str, frames: list[dict[str, Any]], episode: str, *, subtask: int | None = None, label: str
) -> list[Any]:
    """A recorded episode's frames scored as one fresh episode ``episode`` (every frame
    pinned to ``subtask`` when given); a refused frame raises, naming ``label``."""
    pin = {} if subtask is None else {"subtask": subtask}
    wire = [{"episode": episode, "step": fr["step"], "objects": fr["objects"], "reset": i == 0, **pin} for i, fr in enumerate(frames)]
    wire[-1]["end"] = True
    results = client.score(task, wire)
    bad = next((r.error for r in results if r.error), None)
    if bad:
        raise ValueError(f"{label}: the service refused a frame: {bad}")
    return results


def subtask_boundaries(client: RewardClient, task: str, demos: pathlib.Path) -> dict[str, list[int]]:
    """Per demo: the frame indices at which the service says each subtask ended."""
    prefix = uuid.uuid4().hex[:8]
    out: dict[str, list[int]] = {}
    for ep, frames in read_demos(demos).items():
        results = score_episode(client, task, frames, f"starts-{prefix}-{ep}", label=f"demo {ep}")
        out[ep] = [t for t, r in enumerate(results) if r.subtask_done]
    return out


def subtask_start_states(client: RewardClient, task: str, demos: pathlib.Path, subtask: int) -> np.ndarray:
    """``(K, D)`` simulator states at the discovered end of subtask ``subtask − 1``, one per
    demo where the service saw that subtask end. ``subtask == 0``: the demos' first frames."""
    states = np.load(demos / "states.npz")
    if subtask == 0:
        return np.stack([states[ep][0] for ep in read_demos(demos) if ep in states])
    picks = []
    for ep, ends in subtask_boundaries(client, task, demos).items():
        if len(ends) >= subtask and ep in states:
            picks.append(states[ep][min(ends[subtask - 1] + 1, len(states[ep]) - 1)])
    if not picks:
        raise ValueError(f"no demo in {demos} reaches the end of subtask {subtask - 1} according to task {task!r}")
    return np.stack(picks)


def joint_positions(env: Any, states: np.ndarray) -> np.ndarray:
    """``(K, dof)``: the robot's joint positions in each of ``states``, restored in turn on
    ``env`` (a wrapped ManiSkill env, left in the last state). The mean over subtask ``m``'s
    start states is where the arm is repositioned to before subpolicy ``m``."""
    import torch

    u = env.unwrapped
    out = []
    for st in states:
        u.set_state(torch.as_tensor(np.asarray(st, dtype=np.float32)[None]))
        out.append(as_numpy(u.agent.robot.get_qpos()).reshape(-1))
    return np.array(out)
