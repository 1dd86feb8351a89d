"""Bad input over the real server: per-frame errors name the field, request errors map to
gRPC codes, and the server stays healthy."""

from __future__ import annotations

import grpc
import gymnasium as gym
import pytest

from gordon_client import RewardClient

TASK = "stub-place1"


@pytest.fixture(scope="module")
def client(server):
    with RewardClient(server.target) as c:
        yield c


@pytest.fixture(scope="module")
def scene():
    _, info = gym.make("gordon/StubPlace1-v0").reset(seed=3)
    return info["scene"]


def frame(scene, episode, step=0, reset=True, **edit):
    objs = [dict(o) for o in scene]
    f = {"episode": episode, "step": step, "objects": objs, "reset": reset}
    f.update(edit)
    return f


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda o: o[1].update(center=[float("inf"), 0.2]), "objects[1].center[0]"),
        (lambda o: o[2].update(center=[0.1, 0.2, 0.3], half_extents=[0.1, 0.1, 0.1]), "objects[2].center"),
        (lambda o: o[1].update(half_extents=[0.1]), "objects[1].half_extents"),
        (lambda o: o[1].update(half_extents=[-0.1, 0.1]), "objects[1].half_extents[0]"),
        (lambda o: o[3].update({"class": "unicorn"}), "objects[3].class"),
        (lambda o: o[2].update(id=o[1]["id"]), "objects[2].id"),
        (lambda o: o.extend(dict(o[1], id=f"extra{i}") for i in range(20)), "objects"),
    ],
)
def test_bad_frame_is_refused_alone(client, scene, mutate, field):
    bad = frame(scene, f"bad-{field}")
    mutate(bad["objects"])
    good = frame(scene, f"good-{field}")
    results = client.score(TASK, [good, bad, frame(scene, f"good2-{field}")])
    assert results[1].error is not None and results[1].error.split(":")[0] == field, results[1].error
    assert results[0].error is None and results[2].error is None
    assert results[0].reward == results[2].reward  # same scene, fresh episodes: same reward


def test_episode_rules(client, scene):
    # Unknown episode without reset.
    r = client.score(TASK, [frame(scene, "never-reset", reset=False)])[0]
    assert r.error.startswith("episode_id: unknown episode")
    # Steps must increase; a refused frame leaves the episode usable.
    rs = client.score(
        TASK,
        [
            frame(scene, "steps", 0),
            frame(scene, "steps", 5, reset=False),
            frame(scene, "steps", 5, reset=False),
            frame(scene, "steps", 6, reset=False),
        ],
    )
    assert [x.error is None for x in rs] == [True, True, False, True]
    assert rs[2].error.startswith("step:")
    # An explicit end releases the episode: the next frame without reset is unknown again.
    rs = client.score(
        TASK, [frame(scene, "ended", 0), frame(scene, "ended", 1, reset=False, end=True), frame(scene, "ended", 2, reset=False)]
    )
    assert rs[1].error is None and rs[2].error.startswith("episode_id")
    assert client.score(TASK, [frame(scene, "", 0)])[0].error.startswith("episode_id")
    assert client.score(TASK, [frame(scene, "sub", 0, subtask=3)])[0].error.startswith("subtask")


def test_request_errors_have_grpc_codes(client, scene):
    with pytest.raises(grpc.RpcError) as e:
        client.score(TASK, [])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        client.score("no-such-task", [frame(scene, "x")])
    assert e.value.code() == grpc.StatusCode.NOT_FOUND and "stub-place1" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        client.score("", [frame(scene, "x")])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_garbage_bytes_are_invalid_argument(server):
    channel = grpc.insecure_channel(server.target)
    raw = channel.unary_unary("/gordon.v1.RewardService/Score", request_serializer=None, response_deserializer=None)
    for payload in (b"\xff\xff\xff\xff", b"\x1a\x05\x0a\x03abc\xff", bytes(range(256))):
        with pytest.raises(grpc.RpcError) as e:
            raw(payload, timeout=5)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
    channel.close()


def test_describe_task(client):
    d = client.describe(TASK)
    assert d.task == TASK and d.box_dim == 2 and d.version == "1"
    assert "gripper" in d.classes and "red_block" in d.classes
    assert len(d.model_hash) == 64 and d.beta == 5.0
    with pytest.raises(grpc.RpcError) as e:
        client.describe("nope")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_still_healthy_after_abuse(client):
    assert client.health() == "SERVING"
