"""Distributed SAC on a local Ray instance (127.0.0.1, 2 CPUs) against two `gordon serve`
replicas on ephemeral loopback ports: 4 env-runner actors on the stub env, every frame
scored exactly once; and a replica killed with SIGKILL mid-run, after which the run
finishes on the other one with every frame answered once."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("ray", reason="the client's ray extra is not installed")
pytestmark = pytest.mark.slow  # a Ray instance, actors importing torch: minutes

from conftest import ROOT, Server  # noqa: E402

MODELS = ROOT / "models"
TASK = "stub-place1"
FRAMES = rf'gordon_frames_scored_total\{{task="{TASK}",version="1"\}}'


def ray_train(a: Server, b: Server, out, steps: int, *more: str) -> subprocess.Popen:
    cmd = [
        sys.executable, "-m", "gordon_client.ray.train", "--address", "local", "--num-cpus", "2",
        "--env", "gordon/StubPlace1-v0", "--task", TASK, "--server", f"ipv4:{a.target},{b.target}",
        "--env-runners", "4", "--steps", str(steps), "--rollout", "10", "--learning-starts", "200",
        "--batch-size", "64", "--net", "32", "32", "--max-episode-steps", "25", "--checkpoint-every", "0",
        "--out", str(out), *more,
    ]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_four_env_runners_over_two_replicas_score_every_frame_once(tmp_path):
    a, b = Server(MODELS), Server(MODELS)
    try:
        # --overlap: each round is stepped while the learner trains on the previous one.
        summary = finish(ray_train(a, b, tmp_path / "run", 400, "--overlap"))
        on_a, on_b = a.metric(FRAMES), b.metric(FRAMES)
    finally:
        a.stop()
        b.stop()
    assert summary["env_steps"] == 400 and summary["env_runners"] == 4
    # One frame per step, plus each runner's first reset and one reset per ended episode.
    frames = 400 + 4 + summary["episodes"]
    assert summary["episodes"] == 16  # 4 runners × 100 steps / 25
    assert summary["frames_scored"] == frames
    assert on_a + on_b == frames and on_a > 0 and on_b > 0, (on_a, on_b)
    rows = (tmp_path / "run" / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + summary["episodes"]
    assert (tmp_path / "run" / "sac_final.zip").is_file()


def test_a_replica_killed_mid_run_the_run_finishes_on_the_other(tmp_path):
    a, b = Server(MODELS), Server(MODELS)
    try:
        proc = ray_train(a, b, tmp_path / "run", 600)
        episodes = tmp_path / "run" / "episodes.csv"
        deadline = time.monotonic() + 400
        while not (episodes.is_file() and len(episodes.read_text().splitlines()) > 8):
            assert proc.poll() is None, proc.stderr.read()[-3000:] if proc.stderr else ""
            assert time.monotonic() < deadline, "the run did not get going"
            time.sleep(0.2)
        a.proc.send_signal(signal.SIGKILL)
        a.proc.wait(timeout=10)
        summary = finish(proc)
        on_b = b.metric(FRAMES)
    finally:
        a.stop()
        b.stop()
    assert summary["env_steps"] == 600
    # Every frame was answered once (the client counts answers), none lost, none twice.
    assert summary["frames_scored"] == 600 + 4 + summary["episodes"]
    assert on_b > summary["frames_scored"] / 2  # B took over A's episodes


@pytest.mark.parametrize(
    ("address", "runners", "asked", "cpus"),
    [("local", 2, None, 0.5), ("local", 8, None, 0.25), ("auto", 8, None, 0.5), ("local", 8, 1.0, 1.0)],
)
def test_runner_actors_ask_for_cpus_a_local_instance_can_place(address, runners, asked, cpus):
    """More runners than a 2-CPU local instance fits at 0.5 CPU each would never be placed
    (the run hangs): locally each asks for at most num_cpus / runners."""
    import argparse

    from gordon_client.ray.train import runner_cpus

    a = argparse.Namespace(address=address, num_cpus=2, env_runners=runners, runner_cpus=asked)
    assert runner_cpus(a) == cpus
