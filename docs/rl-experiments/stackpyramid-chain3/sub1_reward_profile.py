"""What subpolicy 1's reward pays from its start states, along the demos' own path.

    PYTHONPATH=client-py .venv/bin/python sub1_reward_profile.py SERVER DEMOS [PAYING_TASK] [SUBTASKS]

Per training demo: its subtask-0 boundary t0 as the subtask bundle reports it (subpolicy 1's
start state), then the full-task reward (what pays subpolicy 1) on the demo's frames from t0
on, scored twice: as the tail of the whole episode, and as a fresh episode that starts at t0
(what subpolicy 1's episodes are). PAYING_TASK (default the full-task ``stackpyramid``) equal
to SUBTASKS: the subtask bundle with every frame pinned to subtask 1. The reward at t0, at the first frame with cube C grasped,
and at the end; a reward that pays the second half of the task rises from t0 to C grasped.
"""

import pathlib
import sys
import uuid

import numpy as np

from gordon_client.client import RewardClient
from gordon_client.maniskill.starts import read_demos, score_episode, subtask_boundaries

server, demos = sys.argv[1], pathlib.Path(sys.argv[2])
full = sys.argv[3] if len(sys.argv) > 3 else "stackpyramid"
subtasks = sys.argv[4] if len(sys.argv) > 4 else "stackpyramid-subtasks"
tag = uuid.uuid4().hex[:6]
rows = []
with RewardClient(server, resume=False) as client:
    bounds = subtask_boundaries(client, subtasks, demos)
    for ep, frames in read_demos(demos).items():
        if not bounds.get(ep):
            continue
        t0 = bounds[ep][0]
        grasp = next((t for t in range(t0, len(frames)) if frames[t]["stages"].get("is_cubeC_grasped")), None)
        if grasp is None:
            continue
        pin = 1 if full == subtasks else None
        whole = score_episode(client, full, frames, f"prof-{tag}-{ep}-whole", subtask=pin, label=ep)
        tail = score_episode(client, full, frames[t0:], f"prof-{tag}-{ep}-tail", subtask=pin, label=ep)
        at = [0, grasp - t0, len(frames) - 1 - t0]
        w = [whole[t0 + k].reward for k in at]
        f = [tail[k].reward for k in at]
        rows.append(w + f)
        beside = frames[t0]["stages"].get("is_cubeA_next_to_cubeB")
        print(f"{ep} t0 {t0:3d} C grasped +{grasp - t0:3d} end +{at[2]:3d} beside@t0 {beside!s:5s} "
              f"whole {w[0]:6.2f} {w[1]:6.2f} {w[2]:6.2f}  fresh from t0 {f[0]:6.2f} {f[1]:6.2f} {f[2]:6.2f}")  # fmt: skip
m = np.mean(rows, axis=0)
print(f"mean over {len(rows)}: whole {m[0]:.2f} -> {m[1]:.2f} -> {m[2]:.2f}; fresh from t0 {m[3]:.2f} -> {m[4]:.2f} -> {m[5]:.2f}")
