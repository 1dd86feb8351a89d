"""The RL benchmark (BENCHMARKS, not CI): SAC with the learned reward and with the env's
dense reward, per task and seed, resumable, summarised into ``docs/rl-results.json`` and
learning curves ``docs/rl-<task>.png``.

    .venv/bin/python scripts/bench_rl.py --tasks PushCube-v1 PickCube-v1 --rewards learned env \\
        --seeds 0 1 --steps 200000 [--out work/rl] [--models models]

Each run is ``python -m gordon_client.maniskill.train_sac`` in ``OUT/<task>/<reward>/seed<k>``
with periodic deterministic evaluation (``--eval-every``; 16 episodes × 3 evaluation seeds)
and checkpoints: a run cut off (session end, kill) resumes from its checkpoint when this
command is run again, and a finished run (``summary.json`` at ``--steps``) is skipped.
Learned-reward runs get their rewards from one ``gordon serve`` over ``--models`` (the
bundled models by default; a task without a bundle there is an error naming the script
that trains it). ``--summarise`` only rebuilds the JSON, the plots and the table from what
the runs wrote.

``docs/rl-results.json``: ``{ENV: {REWARD: {"success": mean, "success_std": s, "steps": n,
"seeds": [...]}}}`` — the last evaluation of each seed's run, mean and std over seeds
(entries of other tasks already in the file are kept). Each finished run's ``summary.json``
and ``evals.csv`` are kept in ``--archive`` (``docs/rl-runs``, committed), and the results
and plots count every seed there: a seed run in another session (whose ``OUT`` is gone)
still counts, so ``--seeds 1`` adds seed 1 to a committed seed 0. An experiment with its
own ``--archive`` reports there (or in ``--report``), never in ``docs/``.

The grid is :mod:`gordon_client.ray.grid`'s, run in turn on this machine (the same runs as
Ray tasks: ``python -m gordon_client.ray.grid --config grid.json --address auto``).
"""

from __future__ import annotations

import argparse
import contextlib
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
ARCHIVE = DOCS / "rl-runs"  # committed; its results are docs/rl-results.json
sys.path.insert(0, str(ROOT / "tests"))

from gordon_client.ray.grid import Grid, collect, log, report, run_grid  # noqa: E402

from conftest import serve  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["PushCube-v1", "PickCube-v1"])
    p.add_argument("--rewards", nargs="+", default=["learned", "env"], choices=["learned", "env"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "work" / "rl")
    p.add_argument("--models", type=pathlib.Path, default=ROOT / "models")
    p.add_argument(
        "--archive", type=pathlib.Path, default=ARCHIVE,
        help="finished runs' summary.json and evals.csv, kept (committed) after OUT is gone; results count every seed here",
    )  # fmt: skip
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--gradient-steps", type=int, default=2)
    # The setting docs/rl-runs was measured with (train_sac's own defaults are faster since).
    p.add_argument("--net", type=int, nargs="+", default=[256, 256, 256], help="train_sac's hidden layers")
    p.add_argument("--max-episode-steps", type=int, default=50)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--checkpoint-every", type=int, default=10_000)
    p.add_argument("--ignore-terminations", action="store_true", help="train_sac's: training episodes run on after success")
    p.add_argument(
        "--report", type=pathlib.Path,
        help="where rl-results.json and the plots go: docs/ with the default --archive, else the archive itself "
        "(an experiment's runs never overwrite the committed summary)",
    )  # fmt: skip
    p.add_argument("--summarise", action="store_true", help="only rebuild the results, the plots and the table")
    a = p.parse_args()
    report_dir = a.report or (DOCS if a.archive.resolve() == ARCHIVE else a.archive)
    report_dir.mkdir(parents=True, exist_ok=True)
    grid = Grid(
        out=a.out.resolve(),
        envs=a.tasks,
        seeds=a.seeds,
        steps=a.steps,
        rewards=a.rewards,
        server="set below" if "learned" in a.rewards else None,
        args=[
            "--num-envs",
            str(a.num_envs),
            "--gradient-steps",
            str(a.gradient_steps),
            "--max-episode-steps",
            str(a.max_episode_steps),
            "--eval-every",
            str(a.eval_every),
            "--checkpoint-every",
            str(a.checkpoint_every),
            "--no-progress",
        ]
        + (["--ignore-terminations"] if a.ignore_terminations else [])
        + ["--net", *map(str, a.net)],  # fmt: skip
        retries=0,
        archive=a.archive.resolve(),
    )
    if a.summarise:
        collect(grid)
        report(grid, report_dir / "rl-results.json", report_dir)
        return 0
    if "learned" in a.rewards:
        missing = [t for t in a.tasks if not (a.models / grid.task(t)).is_dir()]
        if missing:
            raise SystemExit(f"no bundle for {missing} in {a.models}: run bash scripts/train-maniskill-models.sh {' '.join(missing)}")
    with serve(a.models) if "learned" in a.rewards else contextlib.nullcontext() as server:
        grid.server = server.target if server is not None else None
        run_grid(grid, "none")
    report(grid, report_dir / "rl-results.json", report_dir)
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
