"""Scripted ManiSkill3 negatives (gordon_client.maniskill.negatives) on StackCube-v1: each
kind ends as the simulator says it should, none succeeds, and the frames are collect.py's
format with its object ids. Needs scripts/setup-maniskill.sh (CI runs it)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mani_skill", reason="ManiSkill3 not installed: run scripts/setup-maniskill.sh")

from conftest import read_episodes

pytestmark = pytest.mark.slow  # the ManiSkill3 simulator

ENV = "StackCube-v1"
FIRST = ["wrong_order", "lift_hold", "arm_only", "misplaced"]
LATER = ["hover", "near_miss", "beside"]  # recorded by a second run into the same directory
KINDS = FIRST + LATER
SEED = 500_000
H = 0.02  # StackCube's cube half size


def center(frame: dict, oid: str) -> np.ndarray:
    return np.asarray(next(o["center"] for o in frame["objects"] if o["id"] == oid))


@pytest.fixture(scope="module")
def negatives(tmp_path_factory) -> dict:
    import torch

    from gordon_client.maniskill import collect, negatives

    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("negatives")
    for kinds in (FIRST, LATER):
        negatives.main(
            ["--env", ENV, "--kinds", ",".join(kinds), "--episodes", "2", "--seed", str(SEED), "--out", str(base / "neg"), "--no-progress"]
        )
    collect.collect(ENV, 1, base / "demos", seed=0, progress=False)
    return {
        "kinds": {k: read_episodes(base / "neg" / f"{k}.jsonl") for k in KINDS},
        "summary": json.loads((base / "neg" / "negatives.json").read_text()),
        "demo": next(iter(read_episodes(base / "demos" / "demos.jsonl").values())),
        "length": negatives.DEMO_LENGTHS[ENV],
    }


def test_every_kind_made_and_summarised(negatives):
    """Including the kinds of the first run: the second one adds to the summary."""
    summary = negatives["summary"]
    assert sorted(summary["kinds"]) == sorted(KINDS)
    for kind in KINDS:
        eps = negatives["kinds"][kind]
        assert sorted(eps) == [f"{kind}-{SEED + i:06d}" for i in range(2)], (kind, summary["kinds"][kind])
        assert summary["kinds"][kind]["episodes"] == 2
        assert summary["kinds"][kind]["frames"] == sum(map(len, eps.values()))


def test_frames_are_the_demos_format(negatives):
    demo = negatives["demo"]
    ids = [o["id"] for o in demo[0]["objects"]]
    for kind, eps in negatives["kinds"].items():
        for ep, frames in eps.items():
            assert [fr["step"] for fr in frames] == list(range(len(frames)))
            assert len(frames) >= negatives["length"], (ep, len(frames))  # padded to a demo's length
            for fr in frames:
                assert set(fr) == set(demo[0]), kind
                assert fr["episode"] == ep
                assert [o["id"] for o in fr["objects"]] == ids
                # (collect.py's first reset frame also has the reset's "reconfigure" flag)
                assert set(fr["stages"]) == set(demo[1]["stages"])
                assert set(fr["objects"][0]) == set(demo[0]["objects"][0])


def test_no_negative_succeeds(negatives):
    for eps in negatives["kinds"].values():
        for ep, frames in eps.items():
            assert not frames[-1]["success"], ep
            assert not any(fr["success"] for fr in frames), ep


def test_wrong_order_ends_with_cube_b_on_cube_a(negatives):
    for ep, frames in negatives["kinds"]["wrong_order"].items():
        a, b = center(frames[-1], "cubeA"), center(frames[-1], "cubeB")
        assert np.linalg.norm((b - a)[:2]) < 0.02, ep
        assert abs((b - a)[2] - 2 * H) < 0.005, ep
        assert np.linalg.norm(a - center(frames[0], "cubeA")) < 0.01, ep  # cubeA stayed put
        assert not frames[-1]["stages"]["is_cubeA_on_cubeB"], ep


def test_lift_hold_ends_grasped_high_not_over_b(negatives):
    for ep, frames in negatives["kinds"]["lift_hold"].items():
        last = frames[-1]
        assert last["stages"]["is_cubeA_grasped"], ep
        a, b = center(last, "cubeA"), center(last, "cubeB")
        assert a[2] > H + 0.08, ep
        assert np.linalg.norm((a - b)[:2]) > 0.05, ep
        # held still: the last frames barely differ
        assert np.linalg.norm(a - center(frames[-10], "cubeA")) < 0.002, ep


def test_arm_only_moves_the_arm_not_the_cubes(negatives):
    for ep, frames in negatives["kinds"]["arm_only"].items():
        for cube in ("cubeA", "cubeB"):
            start = center(frames[0], cube)
            assert max(np.linalg.norm(center(fr, cube) - start) for fr in frames) <= 1e-3, (ep, cube)
        hand = np.array([center(fr, "panda_hand") for fr in frames])
        assert np.linalg.norm(hand - hand[0], axis=1).max() > 0.05, ep  # the arm did move
        assert not any(fr["stages"]["is_cubeA_grasped"] for fr in frames[1:]), ep


def test_misplaced_puts_cube_a_on_the_table_beside_b(negatives):
    for ep, frames in negatives["kinds"]["misplaced"].items():
        last = frames[-1]
        a, b = center(last, "cubeA"), center(last, "cubeB")
        assert abs(a[2] - H) < 0.005, ep
        assert 0.07 <= np.linalg.norm((a - b)[:2]) <= 0.13, ep
        assert not last["stages"]["is_cubeA_grasped"], ep
        assert np.linalg.norm(a - center(frames[0], "cubeA")) > 0.03, ep  # it was moved


def test_hover_holds_cube_a_grasped_just_above_b(negatives):
    from gordon_client.maniskill.negatives import HOVER_RANGE

    for ep, frames in negatives["kinds"]["hover"].items():
        last = frames[-1]
        assert last["stages"]["is_cubeA_grasped"], ep
        a, b = center(last, "cubeA"), center(last, "cubeB")
        assert np.linalg.norm((a - b)[:2]) < 0.015, ep
        # above where a stack rests it, by the range (grasp slip: a few mm)
        assert HOVER_RANGE[0] - 0.003 <= (a - b)[2] - 2 * H <= HOVER_RANGE[1] + 0.005, (ep, a - b)
        assert not last["stages"]["is_cubeA_on_cubeB"], ep


def test_near_miss_puts_cube_a_down_just_beside_b(negatives):
    from gordon_client.maniskill.negatives import NEAR_MISS

    lo, hi = NEAR_MISS["table"]
    for ep, frames in negatives["kinds"]["near_miss"].items():
        last = frames[-1]
        a, b = center(last, "cubeA"), center(last, "cubeB")
        assert abs(a[2] - H) < 0.005, ep  # on the table
        assert lo - 0.008 <= np.linalg.norm((a - b)[:2]) - 2 * H <= hi + 0.008, (ep, a - b)
        assert not last["stages"]["is_cubeA_grasped"], ep


def test_beside_holds_cube_a_level_with_bs_top_just_off_its_side(negatives):
    from gordon_client.maniskill.negatives import BESIDE_GAP, BESIDE_HEIGHT

    for ep, frames in negatives["kinds"]["beside"].items():
        last = frames[-1]
        assert last["stages"]["is_cubeA_grasped"] and not last["stages"]["is_cubeA_on_cubeB"], ep
        a, b = center(last, "cubeA"), center(last, "cubeB")
        assert BESIDE_GAP[0] - 0.005 <= np.linalg.norm((a - b)[:2]) - 2 * H <= BESIDE_GAP[1] + 0.008, (ep, a - b)
        assert BESIDE_HEIGHT[0] - 0.005 <= (a - b)[2] - 2 * H <= BESIDE_HEIGHT[1] + 0.005, (ep, a - b)


def test_a_wrong_goal_carry_is_kept_clear_of_the_goal():
    from gordon_client.maniskill.negatives import WRONG_GOAL_CLEARANCE, _segment_distance

    goal = np.array([0.0, 0.0, 0.2])
    # A carry from one side of the goal to the other passes through it; one beside it does not.
    assert _segment_distance(goal, np.array([-0.1, 0.0, 0.2]), np.array([0.1, 0.0, 0.2])) == 0.0
    assert _segment_distance(goal, np.array([-0.1, 0.06, 0.2]), np.array([0.1, 0.06, 0.2])) > WRONG_GOAL_CLEARANCE
    # Beyond the segment's end the distance is to the end point.
    assert abs(_segment_distance(goal, np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.1])) - 0.1) < 1e-12
