"""ρ of the simulator's own dense reward (the oracle) on a collection's validation set, to
read `gordon eval`'s ρ against (BENCHMARKS, not CI).

    .venv/bin/python scripts/oracle_rho.py --env StackCube-v1 --data work/maniskill/stackcube/fresh

Every frame of ``DATA/demos.jsonl`` (successes) and ``DATA/failures.jsonl`` is restored from
``DATA/states.npz`` and scored by the env's normalised dense reward minus 1, so that, like
GORDON's dense reward, the goal scores 0 and the reward is never positive. ρ = R̄⁺ / R̄⁻ over
the per-episode sums, as `gordon eval` computes it (lower is better). The collector's
failures are interrupted demos held still until a demo's length: whatever a reward pays for
partial progress, they keep it for the rest of the episode, and this says how low ρ can go
on them for a reward that measures the task's own progress.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
from tqdm import tqdm

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "client-py"))

from gordon_client.maniskill.envs import ManiSkillEnv, make_env  # noqa: E402
from gordon_client.maniskill.starts import read_episodes  # noqa: E402


def oracle_return(env: ManiSkillEnv, states: np.ndarray) -> float:
    """Sum over the episode's frames of the normalised dense reward minus 1."""
    import torch

    u = env.base
    total = 0.0
    for st in states:
        state = torch.as_tensor(np.asarray(st, dtype=np.float32)[None])
        # Contacts (the grasp test) exist only after a physics step: step from the state,
        # then restore it (checked: the grasp then matches the recorded stage to a frame).
        u.set_state(state)
        u.scene.step()
        u.set_state(state)
        info = u.evaluate()
        obs = u.get_obs(info)
        total += float(u.compute_normalized_dense_reward(obs, None, info).reshape(-1)[0]) - 1.0
    return total


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True)
    p.add_argument("--data", type=pathlib.Path, required=True, help="a collection: demos.jsonl, failures.jsonl, states.npz")
    p.add_argument("--out", type=pathlib.Path, help="per-episode returns and ρ as JSON")
    a = p.parse_args()
    states = np.load(a.data / "states.npz")
    env = make_env(a.env)
    env.reset(seed=0)
    if env.base.reward_mode != "normalized_dense":
        raise SystemExit(f"--env {a.env}: the task defines no dense reward, so there is no oracle to score")
    returns: dict[str, list[float]] = {}
    for kind, file in (("success", "demos.jsonl"), ("failure", "failures.jsonl")):
        ids = list(read_episodes(a.data / file))
        returns[kind] = [oracle_return(env, states[e]) for e in tqdm(ids, desc=kind)]
    mean = {k: float(np.mean(v)) for k, v in returns.items()}
    rho = mean["success"] / mean["failure"]
    print(f"{a.env}: {len(returns['success'])} successes, {len(returns['failure'])} failures")
    print(f"mean return success {mean['success']:.2f}, failure {mean['failure']:.2f}; oracle rho {rho:.4f}")
    if a.out is not None:
        a.out.write_text(json.dumps({"env": a.env, "data": str(a.data), "rho": rho, "mean": mean, "returns": returns}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
