"""Two `gordon serve` replicas on loopback behind one ``ReplicaClient``: episodes are
spread over both and each stays on its replica; kill -9 of one mid-episode moves its
episodes to the other (resumed from the client's log) with exactly the rewards of an
uninterrupted run, nothing lost or scored twice."""

from __future__ import annotations

import signal

import gymnasium as gym
import numpy as np
import pytest

from gordon_client import RewardClient
from gordon_client.frames import FrameEncoder
from gordon_client.replicas import ReplicaClient, replica_targets
from gordon_client.scene import SceneLayout
from gordon_client.stub.scripted import demo_episode

from conftest import ROOT, Server, serve

MODELS = ROOT / "models"
PLACE3 = "stub-place3"


def as_tuple(r):
    return (r.reward, r.distance, r.goal_prob, r.goal, r.subtask, r.subtask_done, r.task_done, r.version, r.error)


@pytest.fixture(scope="module")
def demos():
    env = gym.make("gordon/StubPlace3-v0")
    eps = [demo_episode(env, 700 + k, "x") for k in range(4)]
    n = min(len(e) for e in eps)
    return [e[:n] for e in eps]


def step_batch(demos, t: int, prefix: str):
    """Frame t of every demo as one FrameEncoder batch (a vector env's step)."""
    objects = [d[t]["objects"] for d in demos]
    layout = SceneLayout.of(objects[0])
    assert all(layout.matches(o) for o in objects)
    c, h, q = (np.stack(a) for a in zip(*(layout.arrays(o) for o in objects), strict=True))
    n = len(demos)
    return FrameEncoder(layout).batch(
        [f"{prefix}{k}" for k in range(n)], [t] * n, c, h, q, resets=[t == 0] * n, ends=[t == len(demos[0]) - 1] * n
    )


def test_replica_targets_parse_grpc_address_lists():
    assert replica_targets("ipv4:127.0.0.1:1,127.0.0.1:2") == ["127.0.0.1:1", "127.0.0.1:2"]
    assert replica_targets(["a:1"]) == ["a:1"]
    with pytest.raises(ValueError, match="no replica"):
        replica_targets("ipv4:")


def test_kill_9_of_a_replica_moves_its_episodes_with_the_same_rewards(demos):
    steps = len(demos[0])
    with serve(MODELS) as ref_server, RewardClient(ref_server.target) as ref:
        reference = [[as_tuple(r) for r in ref.score(PLACE3, step_batch(demos, t, "ref"))] for t in range(steps)]
    a, b = Server(MODELS), Server(MODELS)
    try:
        with ReplicaClient(f"ipv4:{a.target},{b.target}") as client:
            got = []
            kill_at = 75  # after the first subtask completes (~frame 62)
            for t in range(steps):
                if t == kill_at:
                    homes = [client.replica_of(PLACE3, f"w{k}") for k in range(len(demos))]
                    assert sorted(homes) == [0, 0, 1, 1], homes  # spread over both
                    frames_on_a = a.metric(rf'gordon_frames_scored_total\{{task="{PLACE3}",version="1"\}}')
                    assert frames_on_a == 2 * kill_at
                    a.proc.send_signal(signal.SIGKILL)
                    a.proc.wait(timeout=10)
                got.append([as_tuple(r) for r in client.score(PLACE3, step_batch(demos, t, "w"))])
            assert client.failovers == 2
            assert got == reference
            assert client.frames_scored == steps * len(demos)
            # B scored its own two episodes throughout and A's two from the kill on.
            on_b = b.metric(rf'gordon_frames_scored_total\{{task="{PLACE3}",version="1"\}}')
            assert on_b == 2 * steps + 2 * (steps - kill_at)
            assert any(t[5] for row in got[kill_at:] for t in row)  # subtasks advanced after the move
    finally:
        for s in (a, b):
            s.stop()
