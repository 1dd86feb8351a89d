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
    with pytest.raises(ValueError, match="NAME:PORT"):
        replica_targets("dns:///server")


def test_a_dns_name_resolving_to_two_replicas_spreads_episodes_over_both(demos):
    """``dns:///NAME:PORT`` takes every address NAME resolves to (a compose service scaled to
    2): two servers on one port of two loopback addresses (127.0.0.1, 127.0.0.2). The name
    is resolved by the system resolver for localhost, and by a stand-in returning both
    addresses for the service name (no DNS server on loopback)."""
    frames = rf'gordon_frames_scored_total\{{task="{PLACE3}",version="1"\}}'
    with serve(MODELS) as a:
        port = int(a.target.rsplit(":", 1)[1])
        assert f"127.0.0.1:{port}" in replica_targets(f"dns:///localhost:{port}")
        with serve(MODELS, listen=f"127.0.0.2:{port}") as b:
            both = lambda host, p: ["127.0.0.2", "127.0.0.1", "127.0.0.1"] if host == "gordon-server" else []  # noqa: E731
            with ReplicaClient(f"dns:///gordon-server:{port}", resolve=both) as client:
                assert client.targets == [f"127.0.0.1:{port}", f"127.0.0.2:{port}"]
                homes = set()
                for t in range(len(demos[0])):
                    results = client.score(PLACE3, step_batch(demos, t, "dns"))
                    assert [r.error for r in results] == [None] * len(results)
                    homes |= {client.replica_of(PLACE3, f"dns{k}") for k in range(len(demos))} - {None}
            on_a, on_b = a.metric(frames), b.metric(frames)
    assert homes == {0, 1}
    assert on_a + on_b == len(demos) * len(demos[0]) and on_a > 0 and on_b > 0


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


def test_rolling_hot_swap_then_a_replica_kill_keeps_every_episode_on_its_version(tmp_path):
    """4 workers (a ReplicaClient each) score stub episodes over two replicas while
    version 2 is loaded on both and activated on one, then the other; then one replica is
    killed. No failed frame, every episode finishes on the version it started on (the
    moved ones too: the resume pins them), and both versions were served."""
    import threading
    import time

    from test_admin import TASK, TOKEN, admin, make_version

    from gordon_client.proto import admin_pb2 as apb

    root = tmp_path / "models"
    make_version(root, "1")
    env = gym.make("gordon/StubPlace1-v0")
    demos = [demo_episode(env, 300 + k, "x") for k in range(4)]
    a, b = Server(root, admin_token=TOKEN), Server(root, admin_token=TOKEN)
    try:
        stop = threading.Event()
        episodes: list[dict] = []
        errors: list[str] = []
        failovers: list[int] = []

        def worker(w: int) -> None:
            with ReplicaClient(f"ipv4:{a.target},{b.target}") as client:
                n = 0
                while not stop.is_set():
                    frames = demos[n % len(demos)]
                    ep = {"id": f"w{w}-{n}", "versions": []}
                    for i in range(0, len(frames), 4):
                        chunk = [
                            dict(f, episode=ep["id"], reset=j == 0, end=j == len(frames) - 1)
                            for j, f in enumerate(frames[i : i + 4], start=i)
                        ]
                        for r in client.score(TASK, chunk):
                            if r.error:
                                errors.append(r.error)
                            ep["versions"].append(r.version)
                        time.sleep(0.005)
                    episodes.append(ep)
                    n += 1
                failovers.append(client.failovers)

        threads = [threading.Thread(target=worker, args=(w,)) for w in range(4)]
        for t in threads:
            t.start()
        time.sleep(1.0)
        make_version(root, "2")
        for s in (a, b):
            channel, stub, md = admin(s.admin_target)
            assert stub.LoadModel(apb.LoadModelRequest(path="stub-place1/2"), metadata=md, timeout=60).model.version == "2"
            channel.close()
        for s in (a, b):  # rolling: one replica, then the other
            channel, stub, md = admin(s.admin_target)
            assert stub.ActivateVersion(apb.ActivateVersionRequest(task=TASK, version="2"), metadata=md, timeout=10).active
            channel.close()
            time.sleep(1.0)
        a.proc.send_signal(signal.SIGKILL)
        a.proc.wait(timeout=10)
        time.sleep(1.5)
        stop.set()
        for t in threads:
            t.join(timeout=60)
        assert not any(t.is_alive() for t in threads)
    finally:
        for s in (a, b):
            s.stop()
    assert not errors, errors[:5]
    assert len(episodes) >= 8
    for ep in episodes:
        assert len(set(ep["versions"])) == 1, f"{ep['id']} changed version: {set(ep['versions'])}"
    assert {ep["versions"][0] for ep in episodes} == {"1", "2"}
    assert sum(failovers) >= 1, "no episode was on the killed replica"


def test_the_worker_images_command_scores_through_every_replica_of_a_name():
    """docker/worker.Dockerfile's CMD (``--target dns:///server:50051 --replicas``), with the
    compose service name `server` pointed at a loopback server, runs an episode."""
    import json
    import subprocess
    import sys

    text = (ROOT / "docker" / "worker.Dockerfile").read_text()
    cmd = json.loads(text[text.index("CMD [") + 4 :].split("]", 1)[0].replace("\\\n", "") + "]")
    assert cmd[:3] == ["python", "-m", "gordon_client.worker"] and "--replicas" in cmd
    with serve(MODELS) as server:
        port = server.target.rsplit(":", 1)[1]
        assert cmd[cmd.index("--target") + 1] == "dns:///server:50051"
        cmd[cmd.index("--target") + 1] = f"dns:///localhost:{port}"
        cmd[cmd.index("--episodes") + 1] = "1"
        run = subprocess.run([sys.executable, *cmd[1:]], capture_output=True, text=True, timeout=120)
        scored = server.metric(r'gordon_frames_scored_total\{task="stub-place1",version="1"\}')
    assert run.returncode == 0, run.stderr[-2000:]
    assert "episode 0 done after" in run.stdout
    assert scored > 0
