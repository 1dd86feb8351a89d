"""Subpolicy 1 deterministic episodes from the start states (seeds 2000…): on each frame where
the simulator says success, or the served goal fires, the gates: goal_prob, opening toward the
release gap, hand clearance over cube A, hand motion (mm/frame), cube A motion."""
import json, sys, pathlib
import numpy as np
from stable_baselines3 import SAC
from gordon_client import RewardClient
from gordon_client.maniskill.envs import make_env
from gordon_client.maniskill.starts import subtask_start_states, score_episode

def main():
    policy, server = sys.argv[1], sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 16
    r = json.loads(pathlib.Path("/work/main/models/stackcube/8/manifest.json").read_text())["reward"]
    grip, tau, clr, rest = r["approach"]["grip"], r["goal_threshold"], r["approach"]["clearance"], r["rest"]["threshold"]
    client = RewardClient(server, resume=False)
    states = subtask_start_states(client, "stackcube-subtasks", pathlib.Path("/work/ms/stackcube/train"), 1)
    env = make_env("StackCube-v1", control_mode="pd_joint_delta_pos", max_episode_steps=50, start_states=states)
    pi = SAC.load(policy, device="cpu")
    tot = {"eps": 0, "succ_end": 0, "succ_ever": 0, "goal_eps": 0, "succ_no_goal_eps": 0}
    for i in range(n):
        obs, info = env.reset(seed=2000 + i)
        frames = [{"step": 0, "objects": info["scene"]}]; succ = [info["success"]]
        for t in range(50):
            obs, _, term, trunc, info = env.step(pi.predict(obs, deterministic=True)[0])
            frames.append({"step": t + 1, "objects": info["scene"]}); succ.append(info["success"])
            if term or trunc:
                break
        scores = score_episode(client, "stackcube", frames, f"p2-{i}-{np.random.randint(1<<30)}", label=f"ep {i}")
        B = [{o["id"]: (np.array(o["center"]), np.array(o["half_extents"])) for o in f["objects"]} for f in frames]
        def opening(b):
            g = float(np.linalg.norm(b["panda_leftfinger"][0] - b["panda_rightfinger"][0]))
            return min(abs(g - grip["closed"]) / abs(grip["release"] - grip["closed"]), 1.0)
        def clearance(b):
            (hc, hh), (ac, ah) = b["panda_hand"], b["cubeA"]
            return float((hc[2] - hh[2]) - (ac[2] + ah[2]))
        out = []
        for t in range(len(frames)):
            if succ[t] or scores[t].goal:
                hm = float(np.linalg.norm(B[t]["panda_hand"][0] - B[t - 1]["panda_hand"][0])) * 1000 if t else 0
                am = float(np.linalg.norm(B[t]["cubeA"][0] - B[t - 1]["cubeA"][0])) * 1000 if t else 0
                out.append(f"t{t}:{'S' if succ[t] else '-'}{'G' if scores[t].goal else '-'} p{scores[t].goal_prob:.2f} op{opening(B[t]):.2f} cl{clearance(B[t])*100:.1f}cm hand{hm:.1f} A{am:.1f}")
        g = sum(s.goal for s in scores)
        tot["eps"] += 1; tot["succ_end"] += succ[-1]; tot["succ_ever"] += any(succ); tot["goal_eps"] += g > 0
        tot["succ_no_goal_eps"] += any(succ) and g == 0
        print(f"ep {i}: len {len(frames)-1} succ_end {succ[-1]} goal_frames {g}  " + "  ".join(out[:12]), flush=True)
    print(json.dumps(tot))
    print(f"gates: tau_c {tau}, clearance {clr*100:.2f} cm, rest {rest*1000:.1f} mm")

if __name__ == "__main__":
    main()
