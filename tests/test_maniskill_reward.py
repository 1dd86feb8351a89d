"""The reward's optimum is the task, on the real simulator (StackCube-v1): a small model
trained with the shipped StackCube config on 25 motion-planned demos ranks fresh
successes (seeds it never saw) above the negatives a learning policy produces — the wrong
stacking order, the cube lifted and held, the arm moving alone, cube A held beside cube B
— and its goal bonus fires on the successes' last frames and never on a wrong-order stack,
a cube held beside the other, cube A still held, the arm still moving, or the hand pressed
down on cube A. Needs
scripts/setup-maniskill.sh (CI runs it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("mani_skill", reason="ManiSkill3 not installed: run scripts/setup-maniskill.sh")

import numpy as np

from gordon_client import RewardClient
from gordon_client.maniskill.starts import read_episodes, score_episode

from conftest import ROOT, gordon, serve, train

pytestmark = pytest.mark.slow  # the ManiSkill3 simulator

ENV = "StackCube-v1"
TASK = "stackcube"
SUBTASKS = "stackcube-subtasks"
KINDS = ["wrong_order", "lift_hold", "arm_only", "beside"]
#: Demos and interrupted failures: the bundle script's, and the models train the shipped
#: configs as they are, so the CI models are the bundles' on the same seeds. With 10 demos
#: the StackCube config's bonus still fires on ``beside``, and at 600 encoder steps on 25 the
#: subtask model switches when cubeB is picked up (BENCHMARKS, "StackCube: cube A held
#: beside cube B").
DEMOS, FAILURES = "25", "10"


def run_module(module: str, *args: str) -> None:
    subprocess.run([sys.executable, "-m", module, *args], check=True, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("maniskill-reward")
    demos, fresh, negs = base / "demos", base / "fresh", base / "negatives"
    run_module(
        "gordon_client.maniskill.collect", "--env", ENV, "--episodes", DEMOS, "--failures", FAILURES, "--out", str(demos), "--no-progress"
    )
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
    return {"base": base, "demos": demos, "fresh": fresh, "negatives": negs}


@pytest.fixture(scope="module")
def report(data) -> dict:
    base, demos, fresh, negs = data["base"], data["demos"], data["fresh"], data["negatives"]
    summary = train(demos, base / "models" / TASK, TASK, ROOT / "models" / "maniskill-stack.train.json")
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


def test_goal_bonus_fires_on_fresh_successes_and_never_on_the_wrong_order_or_beside(report):
    """beside is where SAC's last StackCube subpolicy held cube A, paid by the goal bonus
    of the base config (BENCHMARKS, "StackCube: cube A held beside cube B")."""
    fresh = report["fresh"]["clean"]
    assert fresh["goal_fires_episodes"] == 1.0, f"bonus fired at the end of {fresh['goal_fires_episodes']:.2f} of fresh successes"
    for kind in ("wrong_order", "beside"):
        assert report["kinds"][kind]["clean"]["goal_fp"] == 0.0, (kind, report["kinds"][kind]["clean"])


def shipped_reward(data: dict) -> dict:
    """The reward section of the model trained with the shipped StackCube config."""
    manifest = next((data["base"] / "models" / TASK).glob("*/manifest.json"))
    return json.loads(manifest.read_text())["reward"]


def fresh_successes(data: dict) -> list[list[dict]]:
    """The fresh episodes that end in success (at least one)."""
    fresh = [ep for ep in read_episodes(data["fresh"] / "demos.jsonl").values() if ep[-1]["success"]]
    assert fresh
    return fresh


def held(frame: dict, gap: float) -> dict:
    """The frame with the gripper's fingers closed on cube A to centre gap ``gap``, along
    the line they are on: the same scene, the cube held instead of released."""
    boxes = {o["id"]: o for o in frame["objects"]}
    a, left, right = (np.array(boxes[k]["center"]) for k in ("cubeA", "panda_leftfinger", "panda_rightfinger"))
    axis = (left - right) / np.linalg.norm(left - right)
    moved = {"panda_leftfinger": a + axis * gap / 2, "panda_rightfinger": a - axis * gap / 2}
    objects = [{**o, "center": moved[o["id"]].tolist()} if o["id"] in moved else o for o in frame["objects"]]
    return {**frame, "objects": objects}


def test_goal_bonus_needs_cube_a_released(data, report):
    """The shipped StackCube config's release gap (``approach.release``): SAC's last
    subpolicy held cube A on cube B without letting go, which a robot-masked graph cannot
    tell from a stack, and was paid the bonus (BENCHMARKS, "StackCube: cube A held on cube
    B"). Each fresh success streamed as recorded fires on its final frames; the same
    episode with the fingers closed on cube A over those frames (the demos' grasp gap)
    never does there."""
    grip = shipped_reward(data)["approach"]["grip"]
    assert grip["closed"] < grip["release"] < grip["open"], grip
    fresh = fresh_successes(data)
    with serve(data["base"] / "models") as s, RewardClient(s.target, resume=False) as client:
        for k, ep in enumerate(fresh):
            tail = max(1, round(0.1 * len(ep)))
            for name, frames in (("recorded", ep), ("held", ep[:-tail] + [held(f, grip["closed"]) for f in ep[-tail:]])):
                goals = [r.goal for r in score_episode(client, TASK, frames, f"{name}-{k}", label=f"{name} {k}")][-tail:]
                if name == "recorded":
                    assert goals[-1], f"fresh success {k}: no goal on its last frame"
                else:
                    assert not any(goals), f"fresh success {k}: the goal fires with cube A still held"


def test_goal_bonus_grows_with_the_opening_of_the_fingers(data, report):
    """The shipped config's graded release (``approach.graded``): with the robot masked a
    cube held on B and one let go score the same dense reward, and SAC's subpolicy held
    cube A on B for most of its episodes (BENCHMARKS, the fourth round). The same fresh
    success with the fingers closed on cube A over its final frames earns no bonus there,
    opened half way to the release gap about half of it, and the goal fires on neither."""
    reward = shipped_reward(data)
    grip, beta = reward["approach"]["grip"], reward["beta"]
    assert grip["graded"], grip
    half = (grip["closed"] + grip["release"]) / 2
    fresh = fresh_successes(data)
    with serve(data["base"] / "models") as s, RewardClient(s.target, resume=False) as client:
        for k, ep in enumerate(fresh):
            tail = max(1, round(0.1 * len(ep)))
            last = {}
            for name, gap in (("closed", grip["closed"]), ("half", half)):
                frames = ep[:-tail] + [held(f, gap) for f in ep[-tail:]]
                scores = score_episode(client, TASK, frames, f"{name}-{k}", label=f"{name} {k}")
                assert not any(r.goal for r in scores[-tail:]), f"fresh success {k}: goal with the fingers {name}"
                last[name] = scores[-1].reward
            # The dense parts differ only by the approach term's grip part, faded at the goal.
            assert last["half"] - last["closed"] > 0.3 * beta, (k, last, beta)


def moving(frame: dict, offset: float) -> dict:
    """The frame with every robot box shifted by ``offset`` along x: the arm elsewhere, the
    objects (and the robot-masked graph) as they were."""
    objects = [{**o, "center": [o["center"][0] + offset, *o["center"][1:]]} if o["robot"] else o for o in frame["objects"]]
    return {**frame, "objects": objects}


def test_goal_bonus_needs_the_arm_at_rest(data, report):
    """The shipped StackCube config's rest gate (``rest``): SAC's last subpolicy slid cube
    A around on top of cube B, released, with the fingers on either side of it, and was
    paid the bonus on every frame while the simulator never counted the cube static
    (BENCHMARKS, "StackCube: cube A pushed around on cube B"). Each fresh success streamed
    with the arm still moving over its final frames (twice the fitted threshold per frame)
    never fires there, though its goal classifier (on the robot-masked graph) still says
    goal."""
    reward = shipped_reward(data)
    step, tau = 2 * reward["rest"]["threshold"], reward["goal_threshold"]
    fresh = fresh_successes(data)
    with serve(data["base"] / "models") as s, RewardClient(s.target, resume=False) as client:
        for k, ep in enumerate(fresh):
            tail = max(1, round(0.1 * len(ep)))
            moved = ep[:-tail] + [moving(f, step * (i + 1)) for i, f in enumerate(ep[-tail:])]
            still = score_episode(client, TASK, ep, f"still-{k}", label=f"still {k}")[-tail:]
            pushed = score_episode(client, TASK, moved, f"moving-{k}", label=f"moving {k}")[-tail:]
            assert still[-1].goal and not any(r.goal for r in pushed), (k, [r.goal for r in pushed])
            assert pushed[-1].goal_prob >= tau, (k, pushed[-1].goal_prob)


def lowered(frame: dict, depth: float) -> dict:
    """The frame with every robot box lowered by ``depth``: the same arm motion (and
    fingers' gap), the objects (and the robot-masked graph) as they were."""
    objects = [{**o, "center": [*o["center"][:2], o["center"][2] - depth]} if o["robot"] else o for o in frame["objects"]]
    return {**frame, "objects": objects}


def test_goal_bonus_needs_the_hand_clear_of_cube_a(data, report):
    """The shipped StackCube config's clearance gate (``approach.clearance``): SAC's
    rest-gated last subpolicy pressed the panda hand down on cube A resting on cube B,
    released, and was paid the bonus while the cube jittered under the palm (BENCHMARKS,
    "StackCube: the palm pressed on cube A"). Each fresh success streamed with the whole arm
    lowered (a constant offset: no extra motion) until the hand's centre is at or below cube
    A's top over the final 10 % never fires there, though its goal classifier still says
    goal; as recorded it fires on its last frame."""
    reward = shipped_reward(data)
    assert 0.0 < reward["approach"]["clearance"] < 0.02, reward["approach"]
    fresh = fresh_successes(data)
    with serve(data["base"] / "models") as s, RewardClient(s.target, resume=False) as client:
        for k, ep in enumerate(fresh):
            tail = max(1, round(0.1 * len(ep)))
            boxes = [{o["id"]: o for o in f["objects"]} for f in ep[-tail:]]
            depth = max(b["panda_hand"]["center"][2] - b["cubeA"]["center"][2] - b["cubeA"]["half_extents"][2] for b in boxes)
            pressed = [lowered(f, depth) for f in ep]
            recorded = score_episode(client, TASK, ep, f"clear-{k}", label=f"clear {k}")[-tail:]
            palm = score_episode(client, TASK, pressed, f"pressed-{k}", label=f"pressed {k}")[-tail:]
            assert recorded[-1].goal and not any(r.goal for r in palm), (k, [r.goal for r in palm])
            assert palm[-1].goal_prob >= reward["goal_threshold"], (k, palm[-1].goal_prob)


@pytest.fixture(scope="module")
def subtask_report(data) -> dict:
    """The shipped subtask config on the same demos, served, and
    ``subtask_eval`` on the same fresh episodes and negatives, clean and with detection noise."""
    base = data["base"]
    models = base / "models-subtasks"
    config = ROOT / "models" / "maniskill-subtasks.train.json"
    summary = train(data["demos"], models / SUBTASKS, SUBTASKS, config, "--subtasks", "auto")
    assert summary["subtasks"] == 2, summary  # reach and grasp, then stack
    out = base / "subtasks-eval.json"
    with serve(models) as s:
        run_module(
            "gordon_client.maniskill.subtask_eval", "--server", s.target, "--task", SUBTASKS,
            "--val", str(data["fresh"]), "--negatives", str(data["negatives"]), "--out", str(out),
        )  # fmt: skip
    return json.loads(out.read_text())


def test_subtask_models_switch_at_the_grasp_and_finish_only_on_the_stack(subtask_report):
    """What a chain needs from its per-subtask models: the executor's switch comes where
    cube A is in hand on fresh successes and never while the arm moves alone or when the
    other cube is the one picked up; the task is done (and the last subtask's goal fires at
    the end) on fresh successes, never on a cube lifted and held or the arm moving alone;
    the last subtask's reward ends successes closer than either; and the placement gate
    keeps the last subtask's goal off the stack in the wrong order (cube B on A), even with
    the last subtask pinned, where the classifier alone fired on most of them."""
    kinds = subtask_report["kinds"]
    fresh = kinds["fresh"]
    assert fresh["switch"]["0"]["rate"] >= 0.75 and fresh["switch"]["0"]["stages"]["is_cubeA_grasped"] >= 0.9, fresh["switch"]
    assert kinds["arm_only"]["switch"]["0"]["rate"] == 0.0 and kinds["wrong_order"]["switch"]["0"]["rate"] == 0.0
    assert fresh["last_goal_final"] >= 0.75 and fresh["task_done"] >= 0.75, fresh
    for kind in ("lift_hold", "arm_only"):
        assert kinds[kind]["task_done"] == 0.0 and kinds[kind]["last_goal_final"] == 0.0, (kind, kinds[kind])
        assert kinds[kind]["last_end_win"] >= 0.9, (kind, kinds[kind])
    assert kinds["arm_only"]["last_goal_ever"] == 0.0, kinds["arm_only"]
    assert kinds["wrong_order"]["last_goal_ever"] == 0.0, kinds["wrong_order"]


def test_subtask_models_under_detection_noise_finish_no_negative(subtask_report):
    """The paper's detection noise (1 cm, 5 %, every box, every frame) on the same episodes,
    through the served path: jitter alone never makes the task done or the last subtask's
    goal fire on any negative, nor the executor switch while only the arm moves or on the
    wrong order; the successes still carry the last goal at the end and end closer than a
    cube lifted and held or the arm alone in at least 0.75 of the 4 × 3 pairs here (the bundles'
    target, 0.85, is on 10 × 8)."""
    assert subtask_report["noise"] == {"center_sigma": 0.01, "scale_sigma": 0.05, "seed": 0, "robots": True}
    noisy = subtask_report["noisy"]
    assert noisy.keys() == subtask_report["kinds"].keys()
    for kind, s in noisy.items():
        if kind != "fresh":
            assert s["task_done"] == 0.0 and s["last_goal_ever"] == 0.0, (kind, s)
    for kind in ("arm_only", "wrong_order"):
        assert noisy[kind]["switch"]["0"]["rate"] == 0.0, (kind, noisy[kind])
    assert noisy["fresh"]["last_goal_final"] >= 0.5, noisy["fresh"]
    for kind in ("lift_hold", "arm_only"):
        assert noisy[kind]["last_end_win"] >= 0.75, (kind, noisy[kind])
