"""The experiment grid (gordon_client.ray.grid): a 2 seeds × 2 rewards grid of tiny stub-env
SAC runs against a real `gordon serve`, run in turn with Ray unimportable, and as Ray tasks
on a local instance (127.0.0.1, 2 CPUs) with one run's trainer killed mid-way."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow  # 4 SAC runs, each a process importing torch

from conftest import ROOT, Server  # noqa: E402

ENV = "gordon/StubPlace1-v0"
TASK = "stub-place1"
FRAMES = rf'gordon_frames_scored_total\{{task="{TASK}",version="1"\}}'


def frames_on(server: Server) -> float:
    """The server's frames-scored counter (absent until its first frame)."""
    try:
        return server.metric(FRAMES)
    except AssertionError:
        return 0.0


@pytest.fixture(scope="module")
def server():
    s = Server(ROOT / "models")
    yield s
    s.stop()


def write_grid(tmp_path, server: Server, steps: int, **extra) -> tuple:
    cfg = {
        "out": str(tmp_path / "grid"),
        "envs": [ENV],
        "seeds": [0, 1],
        "rewards": ["learned", "env"],
        "steps": steps,
        "server": server.target,
        "tasks": {ENV: TASK},
        "args": ["--env-runners", "2", "--rollout", "10", "--learning-starts", "100", "--batch-size", "64",
                 "--net", "32", "32", "--max-episode-steps", "25", "--checkpoint-every", "100"],
        **extra,
    }  # fmt: skip
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(cfg))
    return path, tmp_path / "grid"


def grid(config, address: str, *more: str, env=None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "gordon_client.ray.grid", "--config", str(config), "--address", address, *more]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def finished(proc: subprocess.Popen) -> str:
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-4000:]
    return out


def no_ray_env(tmp_path) -> dict:
    """An environment in which ``import ray`` fails, as on a machine without Ray."""
    blocker = tmp_path / "no-ray" / "ray"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('ray is not installed here')\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(blocker.parent), env.get("PYTHONPATH", "")])
    return env


def test_a_grid_runs_in_turn_without_ray_and_a_rerun_runs_nothing(tmp_path, server):
    archive = tmp_path / "archive"
    config, out = write_grid(tmp_path, server, steps=300, archive=str(archive))
    env = no_ray_env(tmp_path)
    check = subprocess.run([sys.executable, "-c", "import ray"], env=env, capture_output=True, text=True)
    assert check.returncode != 0 and "ray is not installed here" in check.stderr
    before = frames_on(server)
    table = finished(grid(config, "none", "--results", str(tmp_path / "rl-results.json"), env=env))
    summary = json.loads((out / "grid-summary.json").read_text())
    runs = summary["runs"]
    assert [(r["reward"], r["seed"]) for r in runs] == [("learned", 0), ("env", 0), ("learned", 1), ("env", 1)]
    assert all(r["status"] == "done" and r["attempts"] == 1 and r["env_steps"] == 300 for r in runs), runs
    learned = [r for r in runs if r["reward"] == "learned"]
    assert all(r["frames_scored"] > 300 for r in learned)  # every step and reset scored
    assert all(r["frames_scored"] == 0 for r in runs if r["reward"] == "env")
    assert frames_on(server) - before == sum(r["frames_scored"] for r in learned)
    results = summary["results"][ENV]
    assert set(results) == {"learned", "env"}
    assert all(v["seeds"] == [0, 1] and v["steps"] == 300 and 0.0 <= v["success"] <= 1.0 for v in results.values())
    assert json.loads((tmp_path / "rl-results.json").read_text()) == summary["results"]
    assert f"| {ENV} | learned | 300 |" in table

    # Every run is finished: the same command runs nothing again and scores nothing.
    frames = frames_on(server)
    finished(grid(config, "none", env=env))
    again = json.loads((out / "grid-summary.json").read_text())["runs"]
    assert [r["attempts"] for r in again] == [0, 0, 0, 0]
    assert frames_on(server) == frames

    # Each finished run's record is in the archive, and outlives OUT: a grid of seed 0 alone
    # over an empty OUT counts the archived seed 1 too (results and the merged file).
    for r in runs:
        kept = archive / ENV.replace("/", "_") / r["reward"] / f"seed{r['seed']}"
        assert [p.name for p in kept.iterdir()] == ["summary.json"]  # the stub trainer runs no evaluations
        assert json.loads((kept / "summary.json").read_text())["env_steps"] == 300
    cfg = json.loads(config.read_text())
    config.write_text(json.dumps({**cfg, "seeds": [0], "out": str(tmp_path / "elsewhere")}))
    (tmp_path / "rl-results.json").unlink()
    finished(grid(config, "none", "--summarise", "--results", str(tmp_path / "rl-results.json"), env=env))
    merged = json.loads((tmp_path / "rl-results.json").read_text())
    assert merged == summary["results"], (merged, summary["results"])


def test_ray_tasks_run_the_grid_and_a_killed_run_resumes_from_its_checkpoint(tmp_path, server):
    config, out = write_grid(tmp_path, server, steps=1500, retries=1)
    victim = out / ENV.replace("/", "_") / "learned" / "seed0"
    proc = grid(config, "local")
    deadline = time.monotonic() + 400
    while not ((victim / "checkpoint" / "meta.json").is_file() and (victim / "trainer.pid").is_file()):
        assert proc.poll() is None, proc.stdout.read()[-4000:] if proc.stdout else ""
        assert time.monotonic() < deadline, "the run did not get to its first checkpoint"
        time.sleep(0.02)
    assert not (victim / "summary.json").exists(), "the run finished before it could be killed"
    os.kill(int((victim / "trainer.pid").read_text()), signal.SIGKILL)
    finished(proc)
    runs = {(r["reward"], r["seed"]): r for r in json.loads((out / "grid-summary.json").read_text())["runs"]}
    assert len(runs) == 4 and all(r["status"] == "done" and r["env_steps"] == 1500 for r in runs.values()), runs
    killed = runs[("learned", 0)]
    assert killed["attempts"] == 2 and killed["resumed_at"] is not None and 100 <= killed["resumed_at"] < 1500, killed
    assert all(r["attempts"] == 1 and r["resumed_at"] is None for k, r in runs.items() if k != ("learned", 0))
    log = (victim / "train.log").read_text()
    assert f"resuming {victim} at env step {killed['resumed_at']}" in log
    # The episode log: the rows up to the checkpoint kept, then the resumed run's, in order.
    steps = [int(line.split(",")[1]) for line in (victim / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] < 1500


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"seed": [0]}, "unknown grid fields ['seed']"),
        ({"server": None}, "server: a grid with learned-reward runs needs"),
        ({"rewards": ["learned", "oracle"]}, "rewards: ['oracle'] not in"),
    ],
)
def test_a_bad_grid_config_is_refused_naming_the_field(tmp_path, change, message):
    cfg = {"out": str(tmp_path / "grid"), "envs": [ENV], "seeds": [0], "steps": 10, "server": "127.0.0.1:1", **change}
    cfg = {k: v for k, v in cfg.items() if v is not None}
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(cfg))
    run = subprocess.run([sys.executable, "-m", "gordon_client.ray.grid", "--config", str(path)], capture_output=True, text=True)
    assert run.returncode == 2 and message in run.stderr, run.stderr
    assert not (tmp_path / "grid").exists()
