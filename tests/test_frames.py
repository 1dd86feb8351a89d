"""The batch frame builder (``gordon_client.frames``): its bytes are exactly the per-object
path's (``frame_to_proto(...).SerializeToString()``) for every shape of frame, and the
real server scores a ``FrameEncoder`` batch exactly like the same frames as dicts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from gordon_client import RewardClient
from gordon_client.client import frame_to_proto, score_request
from gordon_client.frames import FrameEncoder
from gordon_client.scene import SceneLayout
from gordon_client.stub.scripted import ScriptedPlacer, success_plan

ENV = "gordon/StubPlace1-v0"
TASK = "stub-place1"


def layout_objects(rng: np.random.Generator, m: int, dim: int, oriented: bool) -> list[dict]:
    objs = []
    for k in range(m):
        o = {
            # One id over 127 bytes: its length takes a two-byte varint.
            "id": ("link_" * 30 if k == 1 else "obj") + str(k),
            "class": "panda_link" if k < m // 2 else "cube_red",
            "robot": k < m // 2,
            "center": rng.normal(size=dim).tolist(),
            "half_extents": rng.random(dim).tolist(),
        }
        if oriented and k >= m // 2:
            o["orientation"] = [1.0, 0.0, 0.0, 0.0]
        objs.append(o)
    return objs


def with_boxes(objs: list[dict], c: np.ndarray, h: np.ndarray, q: np.ndarray) -> list[dict]:
    out = []
    for k, o in enumerate(objs):
        o = {**o, "center": c[k].tolist(), "half_extents": h[k].tolist()}
        if "orientation" in o:
            o["orientation"] = q[k].tolist()
        out.append(o)
    return out


@pytest.mark.parametrize(("dim", "oriented", "dtype"), [(3, True, np.float32), (3, False, np.float64), (2, False, np.float32)])
def test_encoded_frames_are_the_per_object_bytes(dim, oriented, dtype):
    rng = np.random.default_rng(dim + oriented)
    objs = layout_objects(rng, 15, dim, oriented)
    enc = FrameEncoder(SceneLayout.of(objs))
    n = 12
    c = rng.normal(size=(n, 15, dim)).astype(dtype)
    c[0, 0, 0] = -0.0  # packed floats keep every value, signed zero included
    h = rng.random((n, 15, dim)).astype(dtype)
    q = rng.normal(size=(n, 15, 4)).astype(dtype)
    episodes = [f"ep-{i % 3}" for i in range(n)]
    steps = [0, 1, 127, 128, 300, 2**40, *range(6, 12)]
    resets = [i % 3 == 0 for i in range(n)]
    ends = [i % 4 == 1 for i in range(n)]
    subtasks = [None, 0, 1, 200, *([None] * (n - 4))]
    frames = [
        {
            "episode": episodes[i],
            "step": steps[i],
            "reset": resets[i],
            "end": ends[i],
            "subtask": subtasks[i],
            "objects": with_boxes(objs, c[i], h[i], q[i]),
        }
        for i in range(n)
    ]
    got = enc.encode(episodes, steps, c, h, q if oriented else None, resets=resets, ends=ends, subtasks=subtasks)
    for i, frame in enumerate(frames):
        assert got[i] == frame_to_proto(frame).SerializeToString(), f"frame {i}"
    # As a request: the same message as the per-object request.
    batch = enc.batch(episodes, steps, c, h, q if oriented else None, resets=resets, ends=ends, subtasks=subtasks)
    assert score_request("t", 7, batch).data == score_request("t", 7, frames).SerializeToString()
    assert [batch.message(k).SerializeToString() for k in range(n)] == got
    assert batch.count == n


def test_layout_refuses_what_it_cannot_encode():
    objs = layout_objects(np.random.default_rng(0), 4, 3, oriented=True)
    layout = SceneLayout.of(objs)
    assert layout.matches(objs)
    assert not layout.matches(objs[:3])
    assert not layout.matches([{**objs[0], "class": "other"}, *objs[1:]])
    with pytest.raises(ValueError, match="orientations"):
        FrameEncoder(layout).encode(["e"], [0], np.zeros((1, 4, 3)), np.ones((1, 4, 3)))
    with pytest.raises(ValueError, match="at least one object"):
        SceneLayout.of([])


def test_server_scores_an_encoded_batch_like_the_dicts(server):
    """Stub episodes scored twice, as dicts and through the encoder: the same rewards,
    goal probabilities and frame counts, bit for bit."""
    base = gym.make(ENV)
    _, info = base.reset(seed=91)
    rng = np.random.default_rng(91)
    policy = ScriptedPlacer(base.unwrapped, success_plan(base.unwrapped, rng), rng)
    scenes = [info["scene"]]
    for _ in range(40):
        _, _, term, _, info = base.step(policy.act())
        scenes.append(info["scene"])
        if term:
            break
    layout = SceneLayout.of(scenes[0])
    assert all(layout.matches(s) for s in scenes)
    client = RewardClient(server.target)
    dicts = client.score(
        TASK, [{"episode": "enc-dict", "step": t, "objects": s, "reset": t == 0, "end": t == len(scenes) - 1} for t, s in enumerate(scenes)]
    )
    arrays = [layout.arrays(s) for s in scenes]
    centers, halves, quats = (np.stack(a) for a in zip(*arrays, strict=True))
    n = len(scenes)
    batch = FrameEncoder(layout).batch(
        ["enc-array"] * n, list(range(n)), centers, halves, quats, resets=[t == 0 for t in range(n)], ends=[t == n - 1 for t in range(n)]
    )
    encoded = client.score(TASK, batch)
    assert client.frames_scored == 2 * n
    assert dicts[0].version and client.model_versions == {dicts[0].version}
    assert [r.error for r in encoded] == [None] * n
    assert [r.reward for r in encoded] == [r.reward for r in dicts]
    assert [r.goal_prob for r in encoded] == [r.goal_prob for r in dicts]
    assert len({r.reward for r in dicts}) > 1
    # A frame that fails validation fails alone, naming its field, as with dicts.
    centers[3, 0, 0] = np.nan
    bad = client.score(
        TASK, FrameEncoder(layout).batch(["enc-bad"] * n, list(range(n)), centers, halves, quats, resets=[t == 0 for t in range(n)])
    )
    assert bad[3].error is not None and "center" in bad[3].error
    assert all(r.error is None for i, r in enumerate(bad) if i != 3)
