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
(entries of other tasks already in the file are kept).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import serve  # noqa: E402


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def task_of(env_id: str) -> str:
    from gordon_client.maniskill.envs import task_name

    return task_name(env_id)


def run_dir(out: pathlib.Path, env_id: str, reward: str, seed: int) -> pathlib.Path:
    return out / env_id / reward / f"seed{seed}"


def finished(run: pathlib.Path, steps: int) -> bool:
    summary = run / "summary.json"
    return summary.is_file() and json.loads(summary.read_text())["env_steps"] >= steps


def train(a: argparse.Namespace, env_id: str, reward: str, seed: int, server: str | None) -> None:
    run = run_dir(a.out, env_id, reward, seed)
    if finished(run, a.steps):
        log(f"{env_id} {reward} seed {seed}: done")
        return
    cmd = [
        sys.executable, "-m", "gordon_client.maniskill.train_sac", "--env", env_id, "--reward", reward,
        "--steps", str(a.steps), "--seed", str(seed), "--num-envs", str(a.num_envs),
        "--gradient-steps", str(a.gradient_steps), "--max-episode-steps", str(a.max_episode_steps),
        "--eval-every", str(a.eval_every), "--checkpoint-every", str(a.checkpoint_every), "--out", str(run),
    ]  # fmt: skip
    if server is not None:
        cmd += ["--server", server, "--task", task_of(env_id)]
    log(f"{env_id} {reward} seed {seed}: " + " ".join(cmd[2:]))
    run.mkdir(parents=True, exist_ok=True)
    with (run / "train.log").open("a") as f:
        subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, check=True)


def evals(run: pathlib.Path) -> list[dict[str, float]]:
    path = run / "evals.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def summarise(a: argparse.Namespace) -> dict:
    path = ROOT / "docs" / "rl-results.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for env_id in a.tasks:
        for reward in a.rewards:
            last = {s: evals(run_dir(a.out, env_id, reward, s)) for s in a.seeds}
            done = {s: rows[-1] for s, rows in last.items() if rows}
            if not done:
                continue
            success = [r["success"] for r in done.values()]
            results.setdefault(env_id, {})[reward] = {
                "success": round(float(np.mean(success)), 4),
                "success_std": round(float(np.std(success)), 4),
                "steps": int(min(r["env_steps"] for r in done.values())),
                "seeds": sorted(done),
            }
    path.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    return results


def plot(a: argparse.Namespace, env_id: str) -> pathlib.Path | None:
    """Evaluation success and env return against env steps, mean ± std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    drew = False
    for reward in a.rewards:
        curves = [evals(run_dir(a.out, env_id, reward, s)) for s in a.seeds]
        curves = [c for c in curves if c]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        x = np.array([r["env_steps"] for r in curves[0][:n]])
        for ax, key in zip(axes, ("success", "env_return"), strict=True):
            y = np.array([[r[key] for r in c[:n]] for c in curves])
            m, s = y.mean(0), y.std(0)
            ax.plot(x, m, label=f"{reward} ({len(curves)} seeds)")
            ax.fill_between(x, m - s, m + s, alpha=0.2)
        drew = True
    if not drew:
        plt.close(fig)
        return None
    for ax, title in zip(axes, ("evaluation success", "evaluation env return"), strict=True):
        ax.set_xlabel("env steps")
        ax.set_title(f"{env_id}: {title}")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    out = ROOT / "docs" / f"rl-{env_id.split('-')[0].lower()}.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def table(results: dict, a: argparse.Namespace) -> str:
    lines = ["| task | reward | env steps | success (mean ± std over seeds) | seeds |", "|---|---|---:|---:|---|"]
    for env_id in a.tasks:
        for reward, r in results.get(env_id, {}).items():
            lines.append(f"| {env_id} | {reward} | {r['steps']} | {r['success']:.2f} ± {r['success_std']:.2f} | {r['seeds']} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["PushCube-v1", "PickCube-v1"])
    p.add_argument("--rewards", nargs="+", default=["learned", "env"], choices=["learned", "env"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "work" / "rl")
    p.add_argument("--models", type=pathlib.Path, default=ROOT / "models")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--gradient-steps", type=int, default=2)
    p.add_argument("--max-episode-steps", type=int, default=50)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--checkpoint-every", type=int, default=10_000)
    p.add_argument("--summarise", action="store_true", help="only rebuild docs/rl-results.json, the plots and the table")
    a = p.parse_args()
    if not a.summarise:
        if "learned" in a.rewards:
            missing = [t for t in a.tasks if not (a.models / task_of(t)).is_dir()]
            if missing:
                raise SystemExit(f"no bundle for {missing} in {a.models}: run bash scripts/train-maniskill-models.sh {' '.join(missing)}")
        with serve(a.models) if "learned" in a.rewards else contextlib.nullcontext() as server:
            target = server.target if server is not None else None
            for env_id in a.tasks:
                for seed in a.seeds:
                    for reward in a.rewards:
                        train(a, env_id, reward, seed, target if reward == "learned" else None)
    results = summarise(a)
    for env_id in a.tasks:
        if (png := plot(a, env_id)) is not None:
            log(f"wrote {png.relative_to(ROOT)}")
    print(table(results, a))
    return 0


if __name__ == "__main__":
    sys.exit(main())
