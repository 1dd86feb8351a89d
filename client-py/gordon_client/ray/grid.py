"""The experiment grid (tasks × seeds × rewards) as Ray tasks, or one run after another
on this machine without Ray.

    python -m gordon_client.ray.grid --config grid.json --address local|auto|none

``grid.json``::

    {"out": "runs/grid", "envs": ["PushCube-v1"], "rewards": ["learned", "env"],
     "seeds": [0, 1], "steps": 200000, "server": "ipv4:10.0.0.5:50051,10.0.0.6:50051",
     "args": ["--num-envs", "8", "--gradient-steps", "2", "--eval-every", "10000"],
     "retries": 2, "cpus_per_run": 2, "tasks": {"gordon/StubPlace1-v0": "stub-place1"},
     "archive": "docs/rl-runs"}

One run per (env, seed, reward) in ``OUT/<env>/<reward>/seed<k>`` (``/`` in an env id
becomes ``_``): ``python -m gordon_client.maniskill.train_sac`` for a ManiSkill3 id,
``python -m gordon_client.ray.train --address none`` for a stub env (``gordon/...``), or
``"trainer"`` if the config names one; ``args`` go to every run. Each run checkpoints, so a
run that fails (killed, its node lost) is started again up to ``retries`` times and
resumes where its last checkpoint left it; a run whose ``summary.json`` is at ``steps`` is
not run again, so rerunning the command after a cut-off finishes the grid. With Ray each
run is a task of ``cpus_per_run`` CPUs (Ray also retries a task whose worker dies);
``--address none`` runs the same runs in turn, without importing Ray. With ``archive``,
each finished run's ``summary.json`` and ``evals.csv`` are copied to
``ARCHIVE/<env>/<reward>/seed<k>`` (small, meant to be committed; checkpoints stay in OUT),
and the results and plots count every archived seed finished at ``steps`` besides the
grid's own: seeds run on different machines or sessions add up.

``OUT/grid-summary.json``, rewritten as runs finish: ``runs`` (one entry per run: status,
attempts, env steps, where it resumed, success, frames scored) and ``results`` shaped
``{ENV: {REWARD: {"success": mean, "success_std": s, "steps": n, "seeds": [...]}}}`` (a
run's success: its last evaluation's when it ran evaluations, else the success rate of
its last training episodes). ``--results FILE`` merges ``results`` into FILE (e.g.
``docs/rl-results.json``), ``--summarise`` runs nothing and summarises what the runs
wrote, ``--plots DIR`` draws ``rl-<task>.png`` (evaluation success and
env return against env steps, mean ± std over seeds), and the Markdown table goes to stdout.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

REWARDS = ("learned", "env")
ARCHIVED = ("summary.json", "evals.csv")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


@dataclass
class Grid:
    out: pathlib.Path
    envs: list[str]
    seeds: list[int]
    steps: int
    rewards: list[str] = field(default_factory=lambda: list(REWARDS))
    server: str | None = None
    args: list[str] = field(default_factory=list)
    retries: int = 2
    cpus_per_run: float = 1.0
    tasks: dict[str, str] = field(default_factory=dict)
    trainer: str | None = None
    # Where finished runs' records (summary.json, evals.csv) are kept after OUT is gone,
    # e.g. committed: results and plots take every archived seed at ``steps`` with the
    # grid's own, so seeds measured on different machines add up.
    archive: pathlib.Path | None = None

    @classmethod
    def load(cls, path: pathlib.Path) -> Grid:
        raw = json.loads(path.read_text())
        unknown = set(raw) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"{path}: unknown grid fields {sorted(unknown)}")
        missing = [k for k in ("out", "envs", "seeds", "steps") if k not in raw]
        if missing:
            raise ValueError(f"{path}: missing grid fields {missing}")
        archive = pathlib.Path(raw["archive"]).resolve() if raw.get("archive") else None
        grid = cls(**{**raw, "out": pathlib.Path(raw["out"]).resolve(), "args": [str(x) for x in raw.get("args", [])], "archive": archive})
        grid.check()
        return grid

    def check(self) -> None:
        bad = [r for r in self.rewards if r not in REWARDS]
        if bad:
            raise ValueError(f"rewards: {bad} not in {list(REWARDS)}")
        if "learned" in self.rewards and not self.server:
            raise ValueError("server: a grid with learned-reward runs needs the reward server's target")

    def runs(self) -> list[Run]:
        return [
            Run(env, reward, seed, run_dir(self.out, env, reward, seed))
            for env in self.envs
            for seed in self.seeds
            for reward in self.rewards
        ]

    def recorded(self) -> list[Run]:
        """The runs whose results count: the grid's own and every archived seed of its envs
        and rewards finished at ``steps``, each read from OUT where it finished there, else
        from the archive."""
        runs = []
        for env in self.envs:
            for reward in self.rewards:
                archived = set(self.archived_seeds(env, reward))
                for seed in sorted(set(self.seeds) | archived):
                    d = run_dir(self.out, env, reward, seed)
                    if self.archive is not None and seed in archived and summary_of(d) is None:
                        d = run_dir(self.archive, env, reward, seed)
                    runs.append(Run(env, reward, seed, d))
        return runs

    def archived_seeds(self, env: str, reward: str) -> list[int]:
        if self.archive is None:
            return []
        seeds = []
        for d in (self.archive / env.replace("/", "_") / reward).glob("seed*"):
            done = summary_of(d)
            if done is not None and done["env_steps"] == self.steps and d.name[4:].isdigit():
                seeds.append(int(d.name[4:]))
        return sorted(seeds)

    def task(self, env_id: str) -> str:
        if env_id in self.tasks:
            return self.tasks[env_id]
        if env_id.startswith("gordon/"):
            raise ValueError(f"tasks: no served task named for {env_id}")
        from ..maniskill.envs import task_name

        return task_name(env_id)

    def command(self, run: Run) -> list[str]:
        """The run's trainer command line (the same command resumes it)."""
        stub = run.env.startswith("gordon/")
        trainer = self.trainer or ("gordon_client.ray.train" if stub else "gordon_client.maniskill.train_sac")
        cmd = [sys.executable, "-m", trainer, "--env", run.env, "--reward", run.reward, "--seed", str(run.seed)]
        cmd += ["--steps", str(self.steps), "--task", self.task(run.env), "--out", str(run.dir)]
        if trainer == "gordon_client.ray.train":
            cmd += ["--address", "none"]
        if run.reward == "learned":
            cmd += ["--server", str(self.server)]
        return cmd + self.args


@dataclass
class Run:
    env: str
    reward: str
    seed: int
    dir: pathlib.Path

    def entry(self) -> dict[str, Any]:
        """What names the run in the grid summary."""
        return {"env": self.env, "reward": self.reward, "seed": self.seed, "dir": str(self.dir), "attempts": 0}


def run_dir(out: pathlib.Path, env_id: str, reward: str, seed: int) -> pathlib.Path:
    return out / env_id.replace("/", "_") / reward / f"seed{seed}"


def summary_of(run_dir: pathlib.Path) -> dict[str, Any] | None:
    path = run_dir / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def archive_run(run: Run, archive: pathlib.Path) -> pathlib.Path:
    """A finished run's record, its ``summary.json`` and ``evals.csv``, copied to
    ``archive`` (small files, meant to be committed; the checkpoints stay in OUT)."""
    dest = run_dir(archive, run.env, run.reward, run.seed)
    dest.mkdir(parents=True, exist_ok=True)
    for name in ARCHIVED:
        if (run.dir / name).is_file():
            shutil.copyfile(run.dir / name, dest / name)
    return dest


def evals(run_dir: pathlib.Path) -> list[dict[str, float]]:
    """The run's evaluations (``evals.csv``), oldest first; [] when it ran none."""
    path = run_dir / "evals.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def execute(cmd: list[str], run: Run, steps: int, retries: int) -> dict[str, Any]:
    """Runs (or resumes) one run until its summary is at ``steps``, starting it again up to
    ``retries`` times after a failure. Never raises: a run that keeps failing is reported
    as failed, with the tail of its log, and the rest of the grid goes on."""
    run.dir.mkdir(parents=True, exist_ok=True)
    result = run.entry()
    done = summary_of(run.dir)
    rc = 0
    while done is None or done["env_steps"] < steps:
        if result["attempts"] > retries:
            tail = (run.dir / "train.log").read_text()[-2000:]
            return {**result, "status": "failed", "rc": rc, "log_tail": tail}
        result["attempts"] += 1
        with (run.dir / "train.log").open("a") as f:
            f.write(f"\n# attempt {result['attempts']}: {' '.join(cmd)}\n")
            f.flush()
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
            # Where a supervisor (or a test) finds the trainer to signal it.
            (run.dir / "trainer.pid").write_text(f"{proc.pid}\n")
            rc = proc.wait()
        (run.dir / "trainer.pid").unlink(missing_ok=True)
        done = summary_of(run.dir) if rc == 0 else None
    return {**result, **outcome(run, done)}


def outcome(run: Run, done: dict[str, Any]) -> dict[str, Any]:
    """A finished run's entry of the grid summary, from its ``summary.json``."""
    last = evals(run.dir)
    final = last[-1] if last else done.get("eval")
    success = final["success"] if final else done.get("recent_success", 0.0)
    return {
        "status": "done",
        "env_steps": int(done["env_steps"]),
        "resumed_at": done.get("resumed_at"),
        "success": float(success),
        "success_from": "eval" if final else "training episodes",
        "frames_scored": int(done.get("frames_scored", 0)),
    }


def recorded_entries(grid: Grid) -> list[dict[str, Any]]:
    """The grid summary's entries of what the recorded runs wrote, running nothing (a run
    without its ``summary.json`` is reported as not run)."""
    runs = []
    for run in grid.recorded():
        entry = run.entry()
        done = summary_of(run.dir)
        runs.append({**entry, **outcome(run, done)} if done is not None else {**entry, "status": "not run", "rc": None})
    return runs


def collect(grid: Grid) -> dict[str, Any]:
    """The summary of what the runs wrote (with the archived seeds), running nothing; runs
    finished in OUT are kept in the archive on the way."""
    for run in grid.runs():
        done = summary_of(run.dir)
        if done is not None and done["env_steps"] == grid.steps:
            keep(grid, run)
    return write_summary(grid, recorded_entries(grid))


def results_of(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Success mean ± std over the seeds of each (env, reward), from the finished runs."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        if r.get("status") == "done":
            groups.setdefault((r["env"], r["reward"]), []).append(r)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (env, reward), rs in sorted(groups.items()):
        success = [r["success"] for r in rs]
        out.setdefault(env, {})[reward] = {
            "success": round(float(np.mean(success)), 4),
            "success_std": round(float(np.std(success)), 4),
            "steps": min(r["env_steps"] for r in rs),
            "seeds": sorted(r["seed"] for r in rs),
        }
    return out


def write_summary(grid: Grid, runs: list[dict[str, Any]]) -> dict[str, Any]:
    summary = {"runs": runs, "results": results_of(runs), "steps": grid.steps}
    grid.out.mkdir(parents=True, exist_ok=True)
    tmp = grid.out / "grid-summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, grid.out / "grid-summary.json")
    return summary


def run_grid(grid: Grid, address: str = "none", num_cpus: int = 2) -> dict[str, Any]:
    """Every run of the grid, as Ray tasks (``address`` 'local' or a cluster's) or in turn
    (``'none'``); the summary is rewritten as each run ends."""
    grid.out.mkdir(parents=True, exist_ok=True)
    todo = [(run, grid.command(run)) for run in grid.runs()]
    runs: list[dict[str, Any]] = []
    if address == "none":
        for run, cmd in todo:
            log(f"{run.env} {run.reward} seed {run.seed}")
            runs.append(execute(cmd, run, grid.steps, grid.retries))
            if runs[-1]["status"] == "done":
                keep(grid, run)
            log(f"{run.env} {run.reward} seed {run.seed}: {runs[-1]['status']}")
            write_summary(grid, runs)
        return write_summary(grid, runs)
    from .train import start_ray

    ray = start_ray(address, num_cpus)
    try:
        # Ray retries a task whose worker process dies; execute() retries a failed trainer.
        task = ray.remote(num_cpus=grid.cpus_per_run, max_retries=grid.retries)(execute)
        # Each result goes to its run's place in the grid, whatever order they end in.
        pending = {task.remote(cmd, run, grid.steps, grid.retries): k for k, (run, cmd) in enumerate(todo)}
        ended: list[dict[str, Any] | None] = [None] * len(todo)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ready[0])
            run, result = todo[k][0], ray.get(ready[0])
            ended[k] = result
            if result["status"] == "done":
                keep(grid, run)
            log(f"{run.env} {run.reward} seed {run.seed}: {result['status']} ({len(pending)} to go)")
            runs = [r for r in ended if r is not None]
            write_summary(grid, runs)
    finally:
        ray.shutdown()
    return write_summary(grid, runs)


def keep(grid: Grid, run: Run) -> None:
    """A finished run's record into the grid's archive, if it has one."""
    if grid.archive is not None:
        log(f"kept {run.env} {run.reward} seed {run.seed} in {archive_run(run, grid.archive)}")


def merge_results(path: pathlib.Path, results: dict[str, dict[str, dict[str, Any]]]) -> None:
    """``results`` into the JSON at ``path`` (other envs' and rewards' entries kept)."""
    merged = json.loads(path.read_text()) if path.is_file() else {}
    for env, by_reward in results.items():
        merged.setdefault(env, {}).update(by_reward)
    path.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")


def plot(grid: Grid, env_id: str, out_dir: pathlib.Path) -> pathlib.Path | None:
    """Evaluation success and env return against env steps, mean ± std over seeds (None:
    no run of ``env_id`` has evaluations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    drew = False
    for reward in grid.rewards:
        dirs = [r.dir for r in grid.recorded() if r.env == env_id and r.reward == reward and summary_of(r.dir) is not None]
        curves = [c for c in map(evals, dirs) if c]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        x = np.array([r["env_steps"] for r in curves[0][:n]])
        for ax, key in zip(axes, ("success", "env_return"), strict=True):
            y = np.array([[r[key] for r in c[:n]] for c in curves])
            m, s = y.mean(0), y.std(0)
            # A restored record (its evals.csv lost) counts in the results but has no curve.
            seeds = f"{len(curves)} seeds" if len(curves) == len(dirs) else f"curves of {len(curves)} of {len(dirs)} seeds"
            ax.plot(x, m, label=f"{reward} ({seeds})")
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
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"rl-{env_id.split('/')[-1].split('-')[0].lower()}.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = ["| task | reward | env steps | success (mean ± std over seeds) | seeds |", "|---|---|---:|---:|---|"]
    for env_id, by_reward in results.items():
        for reward, r in by_reward.items():
            lines.append(f"| {env_id} | {reward} | {r['steps']} | {r['success']:.2f} ± {r['success_std']:.2f} | {r['seeds']} |")
    return "\n".join(lines)


def report(grid: Grid, results_file: pathlib.Path | None, plots: pathlib.Path | None) -> None:
    """Results (mean ± std over every recorded seed) merged into ``results_file``, the plots
    and the Markdown table on stdout."""
    results = results_of(recorded_entries(grid))
    if results_file is not None and results:
        merge_results(results_file, results)
        log(f"merged into {results_file}")
    if plots is not None:
        for env_id in grid.envs:
            if (png := plot(grid, env_id, plots)) is not None:
                log(f"wrote {png}")
    print(table(results), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.ray.grid", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", type=pathlib.Path, required=True, help="the grid (JSON, see above)")
    p.add_argument("--address", default="none", help="'local' (Ray on 127.0.0.1), a cluster address ('auto'), or 'none' (no Ray)")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    p.add_argument("--results", type=pathlib.Path, help="merge the results into this JSON (e.g. docs/rl-results.json)")
    p.add_argument("--plots", type=pathlib.Path, help="write rl-<task>.png learning curves here")
    p.add_argument("--summarise", action="store_true", help="run nothing: the summary, results and plots of what the runs wrote")
    a = p.parse_args(argv)
    try:
        grid = Grid.load(a.config)
    except (ValueError, TypeError, json.JSONDecodeError) as e:
        p.error(str(e))
    summary = collect(grid) if a.summarise else run_grid(grid, a.address, a.num_cpus)
    report(grid, a.results, a.plots)
    if a.summarise:
        return 0
    failed = [r for r in summary["runs"] if r["status"] != "done"]
    for r in failed:
        log(f"FAILED {r['env']} {r['reward']} seed {r['seed']} after {r['attempts']} attempts (rc {r['rc']}), see {r['dir']}/train.log")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
