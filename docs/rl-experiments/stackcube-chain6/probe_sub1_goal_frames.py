"""Subpolicy 1 (deterministic) from the start states, episodes run to 50 frames past the
simulator's success (as training's): at every frame where the served goal fires, what the
simulator says (success, cube A on B, grasped)."""
import json, sys, pathlib, collections
import numpy as np
from stable_baselines3 import SAC
from gordon_client import RewardClient
from gordon_client.maniskill.envs import make_env
from gordon_client.maniskill.starts import subtask_start_states, score_episode

def main():
    policy, server, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    client = RewardClient(server, resume=False)
    states = subtask_start_states(client, "stackcube-subtasks", pathlib.Path("/work/ms/stackcube/train"), 1)
    env = make_env("StackCube-v1", control_mode="pd_joint_delta_pos", max_episode_steps=50, start_states=states, ignore_terminations=True)
    pi = SAC.load(policy, device="cpu")
    c = collections.Counter()
    for i in range(n):
        obs, info = env.reset(seed=3000 + i)
        frames, sims = [{"step": 0, "objects": info["scene"]}], [(info["success"], info["stages"])]
        for t in range(50):
            obs, _, term, trunc, info = env.step(pi.predict(obs, deterministic=True)[0])
            frames.append({"step": t + 1, "objects": info["scene"]}); sims.append((info["success"], info["stages"]))
            if trunc:
                break
        scores = score_episode(client, "stackcube", frames, f"pg-{i}-{np.random.randint(1<<30)}", label=f"ep {i}")
        first_s = next((t for t, (s, _) in enumerate(sims) if s), None)
        first_g = next((t for t, s in enumerate(scores) if s.goal), None)
        kinds = []
        for t, s in enumerate(scores):
            if s.goal:
                succ, st = sims[t]
                k = "success" if succ else ("on_B_released_not_static" if st["is_cubeA_on_cubeB"] and not st["is_cubeA_grasped"] else ("on_B_grasped" if st["is_cubeA_on_cubeB"] else "off_B"))
                c[k] += 1; kinds.append(k)
        c["episodes_success_ever"] += first_s is not None; c["episodes_goal_ever"] += first_g is not None
        c["episodes_goal_without_success_ever"] += first_g is not None and first_s is None
        print(f"ep {i}: first success {first_s} first goal {first_g} goal frames {len(kinds)} {dict(collections.Counter(kinds))}", flush=True)
    print(json.dumps(dict(c)))

if __name__ == "__main__":
    main()
