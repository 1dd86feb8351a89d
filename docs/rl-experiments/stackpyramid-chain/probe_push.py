"""Subtask 0 of a StackPyramid subtask bundle: does its reward's optimum put cube A beside B?

Fresh resets (seeds 2000+), arm at rest; cube A slid in 20 frames (then held 10) to one of:
beside (4.5 cm from B's centre, on the A-B line: the simulator's "A next to B"),
halfway (half the way to B), away (half the A-B distance the other way), side (15 cm
perpendicular), stay (not moved). Each path is one fresh episode pinned to subtask 0; reported:
the final frame's served reward, distance to the subtask's goal embedding, goal flag, and the
fraction of resets in which beside's final reward beats each other path's.

    python docs/rl-experiments/stackpyramid-chain/probe_push.py SERVER TASK N OUT.json
"""

import json
import sys
import uuid

import numpy as np
import torch

sys.path.insert(0, "client-py")
from mani_skill.utils.structs import Pose

from gordon_client.client import RewardClient
from gordon_client.maniskill.envs import make_env
from gordon_client.maniskill.starts import score_episode

server, task, n_resets, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
env = make_env("StackPyramid-v1", max_episode_steps=50)
u = env.base
client = RewardClient(server, resume=False)


def put_a(x: np.ndarray, q) -> None:
    u.cubeA.set_pose(Pose.create_from_pq(torch.tensor(x[None], dtype=torch.float32), q))


def slide(pa0: np.ndarray, target: np.ndarray, q, n: int = 30) -> list[dict]:
    frames = []
    for k in range(n):
        put_a(pa0 + (target - pa0) * min(1.0, k / (n - 10)), q)
        frames.append({"step": k, "objects": env.extractor.extract_boxes()[0].objects()})
    put_a(pa0, q)
    return frames


rows = []
for i in range(n_resets):
    env.reset(seed=2000 + i)
    q = u.cubeA.pose.q
    pa0, pb = u.cubeA.pose.p.numpy()[0].copy(), u.cubeB.pose.p.numpy()[0].copy()
    d = pb - pa0
    d[2] = 0
    unit = d / np.linalg.norm(d)
    targets = {
        "beside": pb - unit * 0.045,
        "halfway": pa0 + d * 0.5,
        "away": pa0 - d * 0.5,
        "side": pa0 + np.array([-unit[1], unit[0], 0]) * 0.15,
        "stay": pa0,
    }
    row = {}
    for name, tgt in targets.items():
        tgt = tgt.copy()
        tgt[2] = pa0[2]
        r = score_episode(client, task, slide(pa0, tgt, q), f"probe-{uuid.uuid4().hex[:8]}", subtask=0, label=name)
        row[name] = (r[-1].reward, r[-1].distance, any(x.goal for x in r[-3:]))
    rows.append(row)
    print(
        i,
        f"|AB| {np.linalg.norm(d):.3f}",
        {k: tuple(round(x, 3) if isinstance(x, float) else x for x in v) for k, v in row.items()},
        flush=True,
    )
summary = {}
print(f"{'path':8s} {'reward':>8s} {'distance':>9s} {'goal':>5s} {'beside wins':>11s}")
for k in rows[0]:
    rew, dist, goal = (np.mean([r[k][j] for r in rows]) for j in range(3))
    wins = np.mean([r["beside"][0] > r[k][0] for r in rows]) if k != "beside" else float("nan")
    print(f"{k:8s} {rew:8.3f} {dist:9.4f} {goal:5.2f} {wins:11.2f}")
    summary[k] = {
        "reward": float(rew),
        "distance": float(dist),
        "goal_final": float(goal),
        "beside_wins": None if k == "beside" else float(wins),
    }
json.dump(
    {"task": task, "resets": n_resets, "reset_seeds": [2000, 2000 + n_resets - 1], "paths": summary, "per_reset": rows},
    open(out, "w"),
    indent=1,
)
