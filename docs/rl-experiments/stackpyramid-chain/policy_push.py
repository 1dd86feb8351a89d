"""What a StackPyramid subpolicy 0 does with cube A, from fresh resets (seeds 3000+).

Per episode (deterministic actions, 50 steps): the horizontal A-B distance at the start,
its minimum and its end, how far A moved, the gripper's (TCP) closest approach to A, and
whether the simulator's "A next to B" (S1) ever held.

    python docs/rl-experiments/stackpyramid-chain/policy_push.py SAC.zip N OUT.json
"""

import json
import sys

import numpy as np

sys.path.insert(0, "client-py")
from stable_baselines3 import SAC

from gordon_client.maniskill.envs import make_env

policy, n, out = SAC.load(sys.argv[1], device="cpu"), int(sys.argv[2]), sys.argv[3]
env = make_env("StackPyramid-v1", max_episode_steps=50)
u = env.base
rows = []
for i in range(n):
    obs, info = env.reset(seed=3000 + i)
    pa0, pb = u.cubeA.pose.p.numpy()[0].copy(), u.cubeB.pose.p.numpy()[0].copy()
    d0 = float(np.linalg.norm((pa0 - pb)[:2]))
    row = {"ab_start": d0, "ab_min": d0, "a_moved": 0.0, "tcp_a_min": 9.0, "s1": False}
    for _ in range(50):
        obs, _, _, _, info = env.step(policy.predict(obs, deterministic=True)[0])
        pa, pb = u.cubeA.pose.p.numpy()[0], u.cubeB.pose.p.numpy()[0]
        row["ab_min"] = min(row["ab_min"], float(np.linalg.norm((pa - pb)[:2])))
        row["a_moved"] = max(row["a_moved"], float(np.linalg.norm(pa - pa0)))
        row["tcp_a_min"] = min(row["tcp_a_min"], float(np.linalg.norm(u.agent.tcp.pose.p.numpy()[0] - pa)))
        row["s1"] |= bool(info["stages"].get("is_cubeA_next_to_cubeB", False))
    row["ab_end"] = float(np.linalg.norm((pa - pb)[:2]))
    rows.append(row)
    print(i, {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
summary = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
summary["a_moved_over_2cm"] = float(np.mean([r["a_moved"] > 0.02 for r in rows]))
summary["closer_to_b"] = float(np.mean([r["ab_end"] < r["ab_start"] - 0.02 for r in rows]))
print(json.dumps(summary))
json.dump(
    {"policy": sys.argv[1], "episodes": n, "reset_seeds": [3000, 3000 + n - 1], "summary": summary, "episodes_detail": rows},
    open(out, "w"),
    indent=1,
)
