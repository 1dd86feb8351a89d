"""Server restarts, shutdown, overload and batching over the real server: kill -9 and
restart with workers resuming bit for bit, SIGTERM drain with streams ended UNAVAILABLE,
RESOURCE_EXHAUSTED with RetryInfo, and frames of many requests in one forward pass."""

from __future__ import annotations

import re
import signal
import socket
import threading
import time

import grpc
import gymnasium as gym
import pytest

from gordon_client import RewardClient
from gordon_client.client import retry_after
from gordon_client.frames import FrameEncoder
from gordon_client.proto import reward_pb2 as pb
from gordon_client.proto import reward_pb2_grpc as pb_grpc
from gordon_client.scene import SceneLayout
from gordon_client.stub.scripted import demo_episode

from conftest import ROOT, Server, serve

MODELS = ROOT / "models"
PLACE3 = "stub-place3"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def as_tuple(r):
    return (r.reward, r.distance, r.goal_prob, r.goal, r.subtask, r.subtask_done, r.task_done, r.version, r.error)


def metric(text: str, name: str) -> float:
    m = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    assert m, f"{name} not in metrics"
    return float(m.group(1))


def wire(frame: dict, *, encoded: bool):
    """One frame as dicts, or as a FrameEncoder batch of its boxes."""
    if not encoded:
        return [frame]
    layout = SceneLayout.of(frame["objects"])
    c, h, q = layout.arrays(frame["objects"])
    return FrameEncoder(layout).batch([frame["episode"]], [frame["step"]], c[None], h[None], q[None], resets=[frame["reset"]])


@pytest.fixture(scope="module")
def place3_demos():
    env = gym.make("gordon/StubPlace3-v0")
    return [demo_episode(env, 500 + k, "x") for k in range(4)]


def test_kill_9_and_restart_resumes_with_the_same_rewards(place3_demos):
    """4 workers stream StubPlace3 demos frame by frame (subtask progression included);
    mid-episode the server is killed with SIGKILL and restarted on the same port. The
    workers reconnect, resume their episodes, and every result equals an uninterrupted
    run's. Two of the workers send FrameEncoder batches (their resume log holds the
    encoded bytes, parsed only for the resume)."""
    port = free_port()
    listen = f"127.0.0.1:{port}"
    server = Server(MODELS, listen=listen)
    try:
        with RewardClient(server.target) as ref_client:
            reference = [
                [as_tuple(r) for f in d for r in ref_client.score(PLACE3, [dict(f, episode=f"ref{k}", reset=f["step"] == d[0]["step"])])]
                for k, d in enumerate(place3_demos)
            ]
        kill_at = 75  # after the first subtask completes (~frame 62)
        reached = threading.Barrier(len(place3_demos) + 1)
        resumed = threading.Event()
        got: list[list[tuple]] = [[] for _ in place3_demos]
        reconnects = [0] * len(place3_demos)
        failures: list[BaseException] = []

        def worker(k: int) -> None:
            try:
                with RewardClient(server.target) as client, client.stream(PLACE3) as stream:
                    for i, f in enumerate(place3_demos[k]):
                        if i == kill_at:
                            reached.wait(timeout=60)
                            resumed.wait(timeout=60)
                        r = stream.score(wire(dict(f, episode=f"w{k}", reset=i == 0), encoded=k % 2 == 1))[0]
                        got[k].append(as_tuple(r))
                    reconnects[k] = client.reconnects
            except BaseException as e:  # noqa: BLE001 - reported below
                failures.append(e)

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(len(place3_demos))]
        for t in threads:
            t.start()
        reached.wait(timeout=60)
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(timeout=10)
        resumed.set()  # workers now hit a dead server and retry with backoff
        time.sleep(0.5)
        server = Server(MODELS, listen=listen, wait_serving=False)
        for t in threads:
            t.join(timeout=120)
        assert not failures, failures
        assert all(n >= 1 for n in reconnects), reconnects
        for k in range(len(place3_demos)):
            assert got[k] == reference[k], f"worker {k} diverged after resuming"
        # The run crossed subtasks after the restart too.
        assert any(t[5] for g in got for t in g[kill_at:])
        assert all(g[-1][6] for g in got)  # task_done at the end
    finally:
        server.stop()


def test_sigterm_drains_then_ends_streams_unavailable():
    with serve(MODELS, "--drain-delay-s", "1", "--shutdown-grace-s", "1.5") as s:
        _, info = gym.make("gordon/StubPlace1-v0").reset(seed=2)
        scene = info["scene"]
        client = RewardClient(s.target, resume=False)
        stream = client.stream("stub-place1")
        assert stream.score([{"episode": "d", "step": 0, "reset": True, "objects": scene}])[0].error is None
        s.proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        assert client.health() == "NOT_SERVING"
        # The open stream keeps working during drain and grace...
        for step in range(1, 4):
            assert stream.score([{"episode": "d", "step": step, "objects": scene}])[0].error is None
            time.sleep(0.2)
        # ...and then ends with UNAVAILABLE.
        deadline = time.monotonic() + 10
        with pytest.raises(grpc.RpcError) as e:
            step = 4
            while time.monotonic() < deadline:
                stream.score([{"episode": "d", "step": step, "objects": scene}])
                step += 1
                time.sleep(0.1)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert s.proc.wait(timeout=15) == 0
        client.close()


def test_overload_is_resource_exhausted_with_retry_info():
    with serve(MODELS, "--max-queue-frames", "8", "--max-frames-per-request", "8", "--max-batch-delay-us", "300000") as s:
        _, info = gym.make("gordon/StubPlace1-v0").reset(seed=2)
        frames = [pb.Frame(episode_id=f"o{i}", reset=True, objects=[_obj(o) for o in info["scene"]]) for i in range(8)]
        with grpc.insecure_channel(s.target) as channel:
            stub = pb_grpc.RewardServiceStub(channel)
            # The first request fills the queue and waits 300 ms for companions.
            first = stub.Score.future(pb.ScoreRequest(task="stub-place1", frames=frames), timeout=10)
            time.sleep(0.1)
            with pytest.raises(grpc.RpcError) as e:
                stub.Score(pb.ScoreRequest(task="stub-place1", frames=frames), timeout=10)
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "overloaded" in e.value.details()
            assert retry_after(e.value) == pytest.approx(0.1)
            assert all(not r.HasField("error") for r in first.result().results)  # nothing dropped
        # The client waits as told and retries: both requests succeed.
        with RewardClient(s.target) as a, RewardClient(s.target) as b:
            dicts = [{"episode": f"c{i}", "step": 0, "reset": True, "objects": info["scene"]} for i in range(8)]
            out: list = []
            t = threading.Thread(target=lambda: out.append(a.score("stub-place1", dicts)))
            t.start()
            time.sleep(0.1)
            second = b.score("stub-place1", [dict(d, episode=d["episode"] + "b") for d in dicts])
            t.join()
            assert all(r.error is None for r in out[0] + second)
            assert [r.reward for r in out[0]] == [r.reward for r in second]
        assert metric(s.metrics(), "gordon_overloaded_total") >= 2


def _obj(o: dict) -> pb.Object:
    return pb.Object(id=o["id"], robot=o["robot"], center=o["center"], half_extents=o["half_extents"], **{"class": o["class"]})


def test_requests_from_many_streams_share_a_forward_pass():
    """8 streams send one frame each at once; with a 50 ms batch window they are merged,
    and the rewards equal those of scoring each frame alone."""
    env = gym.make("gordon/StubPlace1-v0")
    scenes = []
    for k in range(8):
        _, info = env.reset(seed=k)
        scenes.append(info["scene"])
    with serve(MODELS) as alone:
        with RewardClient(alone.target) as c:
            expected = [
                c.score("stub-place1", [{"episode": f"a{k}", "step": 0, "reset": True, "objects": sc}])[0].reward
                for k, sc in enumerate(scenes)
            ]
    with serve(MODELS, "--max-batch-delay-us", "50000") as s:
        go = threading.Barrier(8)
        got = [None] * 8

        def worker(k: int) -> None:
            with RewardClient(s.target) as c, c.stream("stub-place1") as stream:
                go.wait(timeout=30)
                got[k] = stream.score([{"episode": f"b{k}", "step": 0, "reset": True, "objects": scenes[k]}])[0].reward

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        text = s.metrics()
    assert got == expected
    batches = metric(text, "gordon_batch_requests_count")
    frames = metric(text, "gordon_batch_frames_sum")
    assert frames == 8 and batches < 8, (batches, frames)
