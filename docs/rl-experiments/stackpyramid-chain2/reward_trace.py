"""The served subtask-0 reward along a subpolicy-0 episode, with cube A's distance to B.

    python docs/rl-experiments/stackpyramid-chain2/reward_trace.py SAC.zip SERVER SEED...

Fresh resets (``SEED``), 50 deterministic steps; every 5th frame: |AB| in the plane, the
gripper's (TCP) distance to A, the served reward and the distance to subtask 0's goal.
"""

import sys
import uuid

import numpy as np

sys.path.insert(0, "client-py")
from stable_baselines3 import SAC

from gordon_client.client import RewardClient
from gordon_client.maniskill.envs import make_env
from gordon_client.maniskill.starts import score_episode

policy = SAC.load(sys.argv[1], device="cpu")
client = RewardClient(sys.argv[2], resume=False)
env = make_env("StackPyramid-v1", max_episode_steps=50)
u = env.base
for seed in map(int, sys.argv[3:]):
    obs, info = env.reset(seed=seed)
    frames = [{"step": 0, "objects": info["scene"]}]
    ab = []
    tcp = []
    for t in range(50):
        obs, _, _, _, info = env.step(policy.predict(obs, deterministic=True)[0])
        frames.append({"step": t + 1, "objects": info["scene"]})
        pa, pb = u.cubeA.pose.p.numpy()[0], u.cubeB.pose.p.numpy()[0]
        ab.append(np.linalg.norm((pa - pb)[:2]))
        tcp.append(np.linalg.norm(u.agent.tcp.pose.p.numpy()[0] - pa))
    r = score_episode(client, "stackpyramid-subtasks", frames, f"tr-{uuid.uuid4().hex[:6]}", subtask=0, label="x")
    print("seed", seed, "return", round(sum(x.reward for x in r[1:]), 2))
    for t in range(0, 50, 5):
        print(f"  t{t + 1:2d} |AB| {ab[t]:.3f} tcp-A {tcp[t]:.3f} reward {r[t + 1].reward:6.2f} dist {r[t + 1].distance:7.2f}")
