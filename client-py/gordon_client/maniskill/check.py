"""Set-up check: a ManiSkill3 env resets on the CPU backend and its scene extracts.

python -m gordon_client.maniskill.check [--env StackCube-v1]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m gordon_client.maniskill.check", description=__doc__)
    p.add_argument("--env", default="StackCube-v1")
    a = p.parse_args(argv)
    from .envs import make_env

    env = make_env(a.env)
    obs, info = env.reset(seed=0)
    assert env.action_space.shape is not None
    obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    env.close()
    scene = info["scene"]
    print(
        json.dumps(
            {
                "env": a.env,
                "obs_dim": int(obs.shape[0]),
                "objects": len(scene),
                "robot_links": sum(o["robot"] for o in scene),
                "classes": sorted({o["class"] for o in scene}),
                "env_reward": info["env_reward"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
