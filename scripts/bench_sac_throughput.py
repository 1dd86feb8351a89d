"""SAC worker throughput, settings side by side in one run (BENCHMARKS, not CI): env steps
per second while SAC learns, for each (sub-envs × gradient steps per vector step).

    .venv/bin/python scripts/bench_sac_throughput.py --env StackCube-v1 --reward learned \\
        --settings 2x1 8x2 8x4@128,128 [--steps 4000] [--learning-starts 1000]

With ``--reward learned`` a ``gordon serve`` over ``--models`` (default: the bundled
models) scores every frame. Each setting is two ``train_sac`` runs, of ``--learning-starts``
and of ``--steps`` env steps: the rate while SAC updates is the second's extra steps over
its extra seconds, so start-up and warm-up cancel out. Prints a JSON line per setting and
a Markdown table. A setting is ``SUBENVSxGRADIENT_STEPS``, optionally ``@H1,H2,...`` for the
hidden layers of the actor and critics (train_sac's ``--net``; default its own, 128,128).

``--update-cost 256,256,256 128,128`` instead times one SB3 SAC gradient step (actor, twin
critics, targets; one torch thread, ``--batch-size``) per hidden-layer shape, on a buffer of
random PushCube-sized transitions: what a setting's UTD costs before the simulator.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import serve  # noqa: E402


def sac(
    env: str, reward: str, server: str | None, envs: int, grads: int, steps: int, starts: int, out: pathlib.Path, extra: list[str]
) -> dict:
    cmd = [
        sys.executable, "-m", "gordon_client.maniskill.train_sac", "--env", env, "--reward", reward,
        "--steps", str(steps), "--num-envs", str(envs), "--gradient-steps", str(grads), "--learning-starts", str(starts),
        "--max-episode-steps", "50", "--checkpoint-every", "0", "--no-progress", "--no-resume", "--out", str(out), *extra,
    ]  # fmt: skip
    if server is not None:
        cmd += ["--server", server]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def update_cost(nets: list[str], batch: int, steps: int = 200) -> None:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)

    class Transitions(gym.Env):
        # PushCube-v1's state observation and pd_joint_delta_pos action sizes.
        observation_space = gym.spaces.Box(-1.0, 1.0, (35,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(self.observation_space.shape, np.float32), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}

    print("| hidden layers | batch | ms per gradient step |\n|---|---:|---:|")
    for net in nets:
        model = SAC("MlpPolicy", Transitions(), policy_kwargs={"net_arch": [int(h) for h in net.split(",")]},
                    batch_size=batch, learning_starts=0, device="cpu", seed=0)  # fmt: skip
        model.learn(2 * batch)  # fills the buffer (and trains a little, which warms up)
        t0 = time.perf_counter()
        model.train(gradient_steps=steps, batch_size=batch)
        print(f"| {net} | {batch} | {(time.perf_counter() - t0) / steps * 1e3:.1f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="StackCube-v1")
    ap.add_argument("--reward", choices=("learned", "env"), default="learned")
    ap.add_argument("--models", type=pathlib.Path, default=ROOT / "models")
    ap.add_argument("--settings", nargs="+", default=["2x1", "8x2"], help="SUBENVSxGRADIENT_STEPS[@H1,H2,...]")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--learning-starts", type=int, default=1000)
    ap.add_argument("--update-cost", nargs="+", metavar="H1,H2,...", help="only time a gradient step per hidden-layer shape")
    ap.add_argument("--batch-size", type=int, default=256, help="--update-cost's batch")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more train_sac arguments")
    a = ap.parse_args()
    if a.update_cost:
        update_cost(a.update_cost, a.batch_size)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp, serve(a.models) if a.reward == "learned" else contextlib.nullcontext() as server:
        target = server.target if server is not None else None
        for setting in a.settings:
            shape, _, net = setting.partition("@")
            envs, grads = (int(x) for x in shape.split("x"))
            extra = a.extra + (["--net", *net.split(",")] if net else [])
            # The rate while learning: the extra steps of the long run over the warm-up run.
            short = sac(
                a.env, a.reward, target, envs, grads, a.learning_starts, a.learning_starts, pathlib.Path(tmp) / f"{setting}-w", extra
            )
            full = sac(a.env, a.reward, target, envs, grads, a.steps, a.learning_starts, pathlib.Path(tmp) / setting, extra)
            rate = (full["env_steps"] - short["env_steps"]) / (full["wall_s"] - short["wall_s"])
            row = {
                "setting": setting,
                "envs": envs,
                "gradient_steps": grads,
                "utd": grads / envs,
                "net": ",".join(map(str, full["net"])),
                "learning_steps_per_s": round(rate, 1),
                "overall_steps_per_s": full["env_steps_per_s"],
                "frames_scored": full["frames_scored"],
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(f"\n| sub-envs × gradient steps | hidden layers | UTD | env steps/s while learning | overall ({a.steps} steps) |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['envs']} × {r['gradient_steps']} | {r['net']} | {r['utd']:.3g} | {r['learning_steps_per_s']} | {r['overall_steps_per_s']} |"
        )


if __name__ == "__main__":
    main()
