"""ManiSkill3 benchmark (BENCHMARKS.md, not CI): reward quality and RL with the learned reward.

    .venv/bin/python scripts/bench_maniskill.py [--out work/bench-maniskill] [--sac-steps 15000]

1. Demos: ``--demos`` motion-planned successes + interrupted negatives per task (train), and
   a separate validation set (other seeds).
2. SAC at a fixed env-step budget on PickCube-v1, PushCube-v1, StackCube-v1 with the
   learned reward (served by ``gordon serve``) and with the env's dense reward; success
   rates from ``evaluate`` over 3 seeds; wall time and env steps/s.
3. ρ table (``gordon eval``: ours, robot included, GraphIRL-style; clean and with detection
   noise) on StackCube-v1 and StackPyramid-v1.
4. Long horizon: StackPyramid-v1 with discovered subtasks, one SAC subpolicy per subtask
   from the demos' boundary states, chained by the executor with mplib repositioning.

Every stage writes its JSON under OUT and is skipped when that JSON exists (rerun to resume).
``tables.md`` is the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
from typing import Any

from stages import PY, collect, last_json, log, run

ROOT = pathlib.Path(__file__).resolve().parents[1]
GORDON = ROOT / "target" / "release" / "gordon"
CONFIG = ROOT / "models" / "maniskill.train.json"
RL_TASKS = ["PickCube-v1", "PushCube-v1", "StackCube-v1"]
RHO_TASKS = ["StackCube-v1", "StackPyramid-v1"]
LONG = "StackPyramid-v1"


def task_of(env_id: str) -> str:
    sys.path.insert(0, str(ROOT / "client-py"))
    from gordon_client.maniskill.envs import task_name

    return task_name(env_id)


def train(demos: pathlib.Path, models: pathlib.Path, task: str, *extra: str) -> dict:
    summary = models / f"{task}.train.json"
    if not summary.exists():
        s = last_json(run(GORDON, "train", "--demos", demos, "--task", task, "--out", models / task, "--config", CONFIG, *extra))
        summary.write_text(json.dumps(s, indent=2))
    return json.loads(summary.read_text())


def start_server(models: pathlib.Path, log_path: pathlib.Path) -> Any:
    """``gordon serve`` over ``models`` on an ephemeral loopback port, stderr to ``log_path``,
    SERVING when it returns (a :class:`gordon_client.server.ServerProcess`)."""
    sys.path.insert(0, str(ROOT / "client-py"))
    from gordon_client.server import launch_server

    return launch_server(GORDON, models, stderr=log_path.open("w"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "work" / "bench-maniskill")
    p.add_argument("--demos", type=int, default=25)
    p.add_argument("--failures", type=int, default=10)
    p.add_argument("--val", type=int, default=10, help="validation successes (and as many interrupted failures)")
    p.add_argument("--sac-steps", type=int, default=15_000)
    p.add_argument("--subtask-steps", type=int, default=8_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--eval-steps", type=int, help="training steps of the robot-included and GraphIRL variants (default: the config's)")
    p.add_argument("--long-steps", type=int, default=800, help="full-task and per-subtask model steps for the long-horizon run")
    p.add_argument("--skip", nargs="*", default=[], choices=["rho", "sac", "long"])
    p.add_argument("--rl-tasks", nargs="+", default=RL_TASKS, choices=RL_TASKS, help="tasks of the SAC comparison")
    a = p.parse_args()
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PYTHONPATH", str(ROOT / "client-py"))
    models = out / "models"
    # Only the demos of the stages that run.
    needed = {"sac": a.rl_tasks, "rho": RHO_TASKS, "long": [LONG]}
    tasks = sorted({env_id for stage, ids in needed.items() if stage not in a.skip for env_id in ids})
    t0 = time.perf_counter()
    data = {}
    for env_id in tasks:
        data[env_id] = (
            collect(env_id, out / "demos" / env_id, a.demos, a.failures, 0),
            collect(env_id, out / "val" / env_id, a.val, a.val, 50_000),
        )

    if "sac" not in a.skip:
        for env_id in a.rl_tasks:
            train(data[env_id][0], models, task_of(env_id))
        server = start_server(models, out / "server.log")
        try:
            for env_id in a.rl_tasks:
                task = task_of(env_id)
                for reward in ("learned", "env"):
                    run_dir = out / "sac" / f"{task}-{reward}"
                    if not (run_dir / "summary.json").exists():
                        run(PY, "-m", "gordon_client.maniskill.train_sac", "--env", env_id, "--server", server.target, "--task", task, "--reward", reward,
                            "--steps", a.sac_steps, "--num-envs", 2, "--net", 256, 256, 256, "--max-episode-steps", 50, "--checkpoint-every", 0, "--out", run_dir,
                            capture=run_dir.with_suffix(".log"), with_stderr=True)  # fmt: skip
                    ev = run_dir / "eval.json"
                    if not ev.exists():
                        run(PY, "-m", "gordon_client.maniskill.evaluate", "--env", env_id, "--policy", run_dir / "sac_final.zip",
                            "--episodes", a.eval_episodes, "--seeds", 0, 1, 2, "--max-episode-steps", 50, "--out", ev, "--no-progress")  # fmt: skip
        finally:
            server.stop(timeout=60)

    if "rho" not in a.skip:
        for env_id in RHO_TASKS:
            task = task_of(env_id)
            train(data[env_id][0], models, task)
            report = out / f"rho-{task}.json"
            if not report.exists():
                bundle = sorted((models / task).iterdir())[-1]
                run(
                    GORDON,
                    "eval",
                    "--demos",
                    data[env_id][0],
                    "--val",
                    data[env_id][1],
                    "--model",
                    bundle,
                    "--config",
                    CONFIG,
                    "--out",
                    report,
                    *(["--steps", a.eval_steps] if a.eval_steps else []),
                    capture=out / f"rho-{task}.log",
                    with_stderr=True,
                )

    if "long" not in a.skip:
        task = task_of(LONG) + "-subtasks"
        summary = train(data[LONG][0], models, task, "--subtasks", "auto", "--steps", str(a.long_steps))
        server = start_server(models, out / "server-long.log")
        try:
            n = int(summary.get("subtasks") or 1)
            policies = []
            for m in range(n):
                run_dir = out / "sac" / f"{task}-{m}"
                if not (run_dir / "summary.json").exists():
                    extra = ["--subtask", str(m), "--demos", str(data[LONG][0])]
                    run(PY, "-m", "gordon_client.maniskill.train_sac", "--env", LONG, "--server", server.target, "--task", task,
                        "--steps", a.subtask_steps, "--num-envs", 2, "--net", 256, 256, 256, "--max-episode-steps", 50, "--checkpoint-every", 0,
                        "--out", run_dir, *extra, capture=run_dir.with_suffix(".log"), with_stderr=True)  # fmt: skip
                policies += ["--policy", str(run_dir / "sac_final.zip")]
            ev = out / "sac" / f"{task}-chain-eval.json"
            if not ev.exists():
                run(PY, "-m", "gordon_client.maniskill.evaluate", "--env", LONG, *policies, "--server", server.target, "--task", task,
                    "--demos", data[LONG][0], "--episodes", a.eval_episodes, "--seeds", 0, 1, 2, "--max-episode-steps", 50,
                    "--out", ev, "--no-progress")  # fmt: skip
        finally:
            server.stop(timeout=60)
    log(f"done in {time.perf_counter() - t0:.0f} s")
    run(PY, str(ROOT / "scripts" / "maniskill_tables.py"), out, capture=out / "tables.md", with_stderr=True)
    print((out / "tables.md").read_text().split("\n--- stderr ---")[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
