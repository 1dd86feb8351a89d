"""The reward's optimum is the task, on the real simulator (StackCube-v1): a small model
trained with the shipped ManiSkill config on a few motion-planned demos ranks fresh
successes (seeds it never saw) above the negatives a learning policy produces — the wrong
stacking order, the cube lifted and held, the arm moving alone — and its goal bonus fires
on the successes' last frames and never on a wrong-order stack. Needs
scripts/setup-maniskill.sh (CI runs it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("mani_skill", reason="ManiSkill3 not installed: run scripts/setup-maniskill.sh")

from conftest import ROOT, gordon, train

pytestmark = pytest.mark.slow  # the ManiSkill3 simulator

ENV = "StackCube-v1"
TASK = "stackcube"
KINDS = ["wrong_order", "lift_hold", "arm_only"]
#: Encoder steps of the CI model (the shipped config trains 1500).
STEPS = 600


def run_module(module: str, *args: str) -> None:
    subprocess.run([sys.executable, "-m", module, *args], check=True, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("maniskill-reward")
    demos, fresh, negs = base / "demos", base / "fresh", base / "negatives"
    run_module("gordon_client.maniskill.collect", "--env", ENV, "--episodes", "10", "--failures", "3", "--out", str(demos), "--no-progress")
    run_module(
        "gordon_client.maniskill.collect",
        "--env",
        ENV,
        "--episodes",
        "4",
        "--failures",
        "2",
        "--seed",
        "300000",
        "--out",
        str(fresh),
        "--no-progress",
    )
    run_module(
        "gordon_client.maniskill.negatives",
        "--env",
        ENV,
        "--kinds",
        ",".join(KINDS),
        "--episodes",
        "3",
        "--seed",
        "600000",
        "--out",
        str(negs),
    )
    config = json.loads((ROOT / "models" / "maniskill.train.json").read_text())
    config["steps"] = STEPS
    (base / "config.json").write_text(json.dumps(config))
    summary = train(demos, base / "models" / TASK, TASK, base / "config.json")
    out = base / "eval.json"
    gordon(
        "eval", "--model", summary["bundle"], "--demos", str(demos), "--val", str(fresh),
        "--negatives", str(negs), "--variants", "ours", "--out", str(out),
    )  # fmt: skip
    return json.loads(out.read_text())["negatives"]["variants"]["ours"]


@pytest.mark.parametrize("kind", KINDS)
def test_fresh_successes_end_closer_to_the_goal_than_negatives(report, kind):
    clean = report["kinds"][kind]["clean"]
    assert clean["end_win"] >= 0.9, f"{kind}: successes end closer in only {clean['end_win']:.2f} of pairs"


def test_goal_bonus_fires_on_fresh_successes_and_never_on_the_wrong_order(report):
    fresh = report["fresh"]["clean"]
    assert fresh["goal_fires_episodes"] == 1.0, f"bonus fired at the end of {fresh['goal_fires_episodes']:.2f} of fresh successes"
    assert report["kinds"]["wrong_order"]["clean"]["goal_fp"] == 0.0
