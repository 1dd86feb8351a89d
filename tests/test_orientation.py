"""Oriented boxes over the real server (loopback): a bad orientation (NaN, non-unit, wrong
length, on a 2D box) is refused naming ``objects[i].orientation`` (``[k]`` for a
non-finite value) while the neighbouring frames of the batch are scored; a valid one is
scored. The 3D task is trained here on a small synthetic dataset (a cube stacked on a
yawed cube) in a few seconds."""

from __future__ import annotations

import json
import math
import pathlib
import random

import pytest

from gordon_client import RewardClient

from conftest import CONFIGS, ROOT, serve, train

TASK = "stack-yawed"
ORIENTED = "stack-yawed-oriented"
HALF = 0.02


def yaw(theta: float) -> list[float]:
    """The unit quaternion (w, x, y, z) of a rotation by ``theta`` about z."""
    return [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]


def scene(cube: tuple[float, float, float], base_yaw: float, cube_yaw: float = 0.0) -> list[dict]:
    hand = (cube[0], cube[1], cube[2] + 0.05)
    return [
        {"id": "cubeA", "class": "cube_red", "center": list(cube), "half_extents": [HALF] * 3, "orientation": yaw(cube_yaw)},
        {"id": "cubeB", "class": "cube_green", "center": [0.0, 0.0, HALF], "half_extents": [HALF] * 3, "orientation": yaw(base_yaw)},
        {"id": "table", "class": "table", "center": [0.0, 0.0, -0.5], "half_extents": [1.0, 1.0, 0.5]},
        {"id": "hand", "class": "robot_hand", "robot": True, "center": list(hand), "half_extents": [0.03, 0.03, 0.02]},
    ]


def episode(name: str, rng: random.Random, success: bool, steps: int = 30) -> list[dict]:
    start = (rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.2), HALF)
    end = (0.0, 0.0, 3 * HALF) if success else (rng.uniform(-0.2, 0.2), rng.uniform(-0.2, -0.1), HALF)
    base_yaw, cube_yaw = rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi)
    frames = []
    for t in range(steps):
        a = t / (steps - 1)
        lift = 0.08 * math.sin(math.pi * a)
        c = tuple(s + a * (e - s) for s, e in zip(start, end, strict=True))
        c = (c[0], c[1], c[2] + lift)
        frames.append({"episode": name, "step": t, "objects": scene(c, base_yaw, cube_yaw + a * 0.5)})
    return frames


@pytest.fixture(scope="module")
def stack_model(tmp_path_factory) -> pathlib.Path:
    base = tmp_path_factory.mktemp("oriented")
    demos = base / "demos"
    demos.mkdir()
    rng = random.Random(0)
    for kind, success, n in (("demos", True, 10), ("fail", False, 5)):
        with (demos / f"{kind}.jsonl").open("w") as f:
            for e in range(n):
                for fr in episode(f"{kind}-{e}", rng, success):
                    f.write(json.dumps(fr) + "\n")
    small = json.loads((CONFIGS / "small.json").read_text())
    config = dict(small, steps=60, log_every=30, classifier={"steps": 60})
    path = base / "config.json"
    path.write_text(json.dumps(config))
    models = base / "models"
    train(demos, models / TASK, TASK, path)
    # The same task with oriented edges (the offset of each box in the other's frame).
    path = base / "oriented.json"
    path.write_text(json.dumps(dict(config, graph={"edges": "oriented", "position": "height", "scale": 0.1})))
    train(demos, models / ORIENTED, ORIENTED, path)
    return models


@pytest.fixture(scope="module")
def client(stack_model):
    with serve(stack_model) as server, RewardClient(server.target) as c:
        yield c


def frame(episode: str, objects: list[dict]) -> dict:
    return {"episode": episode, "step": 0, "reset": True, "objects": objects}


def test_bad_orientations_refused_alone(client):
    good = scene((0.0, 0.0, 3 * HALF), 0.3, 0.3)
    nan = scene((0.0, 0.0, 3 * HALF), 0.3, 0.3)
    nan[1]["orientation"] = [1.0, 0.0, math.nan, 0.0]
    nonunit = scene((0.0, 0.0, 3 * HALF), 0.3, 0.3)
    nonunit[0]["orientation"] = [0.9, 0.0, 0.0, 0.1]
    both = scene((0.0, 0.0, 3 * HALF), 0.3, 0.3)
    both[0]["orientation"] = [1.0, 0.0, 0.0, 0.1]  # non-unit (first object: named first)
    both[1]["orientation"] = [math.inf, 0.0, 0.0, 0.0]
    short = scene((0.0, 0.0, 3 * HALF), 0.3, 0.3)
    short[1]["orientation"] = [1.0, 0.0, 0.0]
    frames = [frame(f"e{i}", objs) for i, objs in enumerate([good, nan, good, nonunit, good, both, short, good])]
    results = client.score(TASK, frames)
    want = {1: "objects[1].orientation[2]", 3: "objects[0].orientation", 5: "objects[0].orientation", 6: "objects[1].orientation"}
    for i, r in enumerate(results):
        if i in want:
            assert r.error is not None and r.error.split(":")[0] == want[i], (i, r.error)
            assert r.reward == 0.0 and r.version == ""
        else:
            assert r.error is None and math.isfinite(r.reward), (i, r.error)
    assert "not a unit quaternion" in results[3].error
    # Same scene, fresh episodes: the neighbours' scores are the same.
    assert len({results[i].reward for i in (0, 2, 4, 7)}) == 1


def test_orientation_changes_nothing_when_identity_and_is_optional(client):
    # Distance edges: an axis-aligned box scores the same as one with the identity quaternion.
    plain = scene((0.0, 0.0, 3 * HALF), 0.0, 0.0)
    for o in plain:
        o.pop("orientation", None)
    ident = scene((0.0, 0.0, 3 * HALF), 0.0, 0.0)
    a, b = client.score(TASK, [frame("plain", plain), frame("ident", ident)])
    assert a.error is None and b.error is None and a.reward == b.reward


def test_orientation_on_a_2d_box_is_refused():
    # The bundled stub-place1 model has 2D boxes.
    objs = [
        {"id": "gripper", "class": "gripper", "robot": True, "center": [0.3, 0.5], "half_extents": [0.04, 0.04]},
        {"id": "red_block", "class": "red_block", "center": [0.56, 0.15], "half_extents": [0.03, 0.03]},
        {"id": "blue_block", "class": "blue_block", "center": [0.44, 0.3], "half_extents": [0.03, 0.03]},
        {"id": "red_region", "class": "red_region", "center": [0.31, 0.82], "half_extents": [0.08, 0.08]},
    ]
    bad = [dict(o) for o in objs]
    bad[2]["orientation"] = [1.0, 0.0, 0.0, 0.0]
    with serve(ROOT / "models") as server, RewardClient(server.target) as c:
        results = c.score("stub-place1", [frame("a", objs), frame("b", bad), frame("c", objs)])
    assert results[1].error is not None and results[1].error.startswith("objects[2].orientation: "), results[1].error
    assert "2D" in results[1].error
    assert results[0].error is None and results[2].error is None and results[0].reward == results[2].reward


def test_oriented_edge_model_serves_and_sees_the_yaw(client):
    d = client.describe(ORIENTED)
    assert d.box_dim == 3
    # Cube A beside cube B: yawing B moves A to another side of B's own frame.
    beside = [scene((0.05, 0.0, HALF), t) for t in (0.0, 0.7)]
    a, b = client.score(ORIENTED, [frame("yaw0", beside[0]), frame("yaw1", beside[1])])
    assert a.error is None and b.error is None and math.isfinite(a.reward) and math.isfinite(b.reward)
    assert a.distance != b.distance
    # Bad orientations are refused the same way.
    bad = scene((0.05, 0.0, HALF), 0.0)
    bad[1]["orientation"] = [0.5, 0.5, 0.5, 0.4]
    r = client.score(ORIENTED, [frame("bad", bad)])[0]
    assert r.error is not None and r.error.startswith("objects[1].orientation: "), r.error
