"""AdminService over the real server: token checks, models-root confinement, and a hot
swap (load, activate, rollback) under 8 streaming workers."""

from __future__ import annotations

import json
import pathlib
import shutil
import threading
import time

import grpc
import gymnasium as gym
import pytest

from gordon_client import RewardClient
from gordon_client.proto import admin_pb2 as apb
from gordon_client.proto import admin_pb2_grpc as apb_grpc
from gordon_client.stub.scripted import demo_episode

from conftest import ROOT, serve

TASK = "stub-place1"
TOKEN = "s3cret-admin-token"


def make_version(root: pathlib.Path, version: str) -> pathlib.Path:
    """A copy of the bundled stub-place1 bundle as another version (new manifest → new hash)."""
    src = ROOT / "models" / TASK / "1"
    dst = root / TASK / version
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["version"] = version
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return dst


def admin(target: str, token: str | None = TOKEN):
    channel = grpc.insecure_channel(target)
    stub = apb_grpc.AdminServiceStub(channel)
    md = () if token is None else (("authorization", f"Bearer {token}"),)
    return channel, stub, md


@pytest.fixture()
def root(tmp_path):
    r = tmp_path / "models"
    make_version(r, "1")
    return r


def test_admin_is_off_without_a_token(root):
    with serve(root) as s:
        assert s.admin_target is None
        # Not on the reward port either.
        channel, stub, md = admin(s.target)
        with pytest.raises(grpc.RpcError) as e:
            stub.ListModels(apb.ListModelsRequest(), metadata=md, timeout=5)
        assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED
        channel.close()


def test_admin_refusals(root, tmp_path):
    outside = tmp_path / "outside"
    make_version(outside, "9")
    (root / "escape").symlink_to(outside / TASK / "9", target_is_directory=True)
    with serve(root, admin_token=TOKEN) as s:
        for token, why in [(None, "missing"), ("wrong-token", "invalid"), ("", "invalid"), (TOKEN + "x", "invalid")]:
            channel, stub, md = admin(s.admin_target, token)
            if token == "":
                md = (("authorization", "Bearer "),)
            with pytest.raises(grpc.RpcError) as e:
                stub.ListModels(apb.ListModelsRequest(), metadata=md, timeout=5)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED, (token, e.value)
            assert why in e.value.details()
            channel.close()
        channel, stub, md = admin(s.admin_target)
        for path, code in [
            ("../outside/stub-place1/9", grpc.StatusCode.PERMISSION_DENIED),
            (str(outside / TASK / "9"), grpc.StatusCode.PERMISSION_DENIED),
            ("escape", grpc.StatusCode.PERMISSION_DENIED),
            ("stub-place1/./1", grpc.StatusCode.PERMISSION_DENIED),
            ("", grpc.StatusCode.PERMISSION_DENIED),
            ("stub-place1/7", grpc.StatusCode.NOT_FOUND),
        ]:
            with pytest.raises(grpc.RpcError) as e:
                stub.LoadModel(apb.LoadModelRequest(path=path, activate=True), metadata=md, timeout=30)
            assert e.value.code() == code, (path, e.value)
            assert e.value.details().startswith("path: "), e.value.details()
        # A corrupt bundle is refused and the active version keeps serving.
        bad = make_version(root, "3")
        (bad / "encoder.safetensors").write_bytes(b"\0" * 64)
        with pytest.raises(grpc.RpcError) as e:
            stub.LoadModel(apb.LoadModelRequest(path="stub-place1/3", activate=True), metadata=md, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "bundle refused" in e.value.details()
        # A copy of version 1 under another version's directory is not a second "version 1".
        alias = make_version(root, "4")
        manifest = json.loads((alias / "manifest.json").read_text())
        manifest["version"] = "1"
        (alias / "manifest.json").write_text(json.dumps(manifest, indent=2))
        with pytest.raises(grpc.RpcError) as e:
            stub.LoadModel(apb.LoadModelRequest(path="stub-place1/4", activate=True), metadata=md, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
        assert "manifest says version '1' but the directory is '4'" in e.value.details()
        listed = stub.ListModels(apb.ListModelsRequest(), metadata=md, timeout=5).models
        assert [(m.version, m.active) for m in listed] == [("1", True)]
        # Refusals of what would break serving.
        with pytest.raises(grpc.RpcError) as e:
            stub.UnloadModel(apb.UnloadModelRequest(task=TASK, version="1"), metadata=md, timeout=5)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        with pytest.raises(grpc.RpcError) as e:
            stub.Rollback(apb.RollbackRequest(task=TASK), metadata=md, timeout=5)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        with pytest.raises(grpc.RpcError) as e:
            stub.ActivateVersion(apb.ActivateVersionRequest(task=TASK, version="5"), metadata=md, timeout=5)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        channel.close()
        assert s.proc.poll() is None


def test_hot_swap_under_load(root):
    """8 workers stream episodes while version 2 is loaded, activated and rolled back:
    no failed frame, every episode finishes on the version it started on, and episodes
    started after a change use the newly active version."""
    env = gym.make("gordon/StubPlace1-v0")
    demos = [demo_episode(env, 100 + k, "x") for k in range(4)]
    with serve(root, admin_token=TOKEN) as s:
        stop = threading.Event()
        episodes: list[dict] = []
        errors: list[str] = []
        lock = threading.Lock()

        def worker(w: int) -> None:
            with RewardClient(s.target) as client, client.stream(TASK) as stream:
                n = 0
                while not stop.is_set():
                    frames = demos[n % len(demos)]
                    ep = {"id": f"w{w}-{n}", "started": time.monotonic(), "versions": []}
                    for i in range(0, len(frames), 8):
                        chunk = [
                            dict(f, episode=ep["id"], reset=j == 0, end=j == len(frames) - 1)
                            for j, f in enumerate(frames[i : i + 8], start=i)
                        ]
                        for r in stream.score(chunk):
                            if r.error:
                                errors.append(r.error)
                            ep["versions"].append((r.version, r.model_hash))
                    with lock:
                        episodes.append(ep)
                    n += 1

        threads = [threading.Thread(target=worker, args=(w,)) for w in range(8)]
        for t in threads:
            t.start()
        channel, stub, md = admin(s.admin_target)
        time.sleep(1.5)
        make_version(root, "2")
        loaded = stub.LoadModel(apb.LoadModelRequest(path="stub-place1/2"), metadata=md, timeout=60).model
        assert (loaded.version, loaded.active) == ("2", False)
        time.sleep(1.0)
        activated = stub.ActivateVersion(apb.ActivateVersionRequest(task=TASK, version="2"), metadata=md, timeout=10)
        t_activate = time.monotonic()
        assert activated.active and activated.model_hash == loaded.model_hash
        time.sleep(2.0)
        listed = {m.version: m for m in stub.ListModels(apb.ListModelsRequest(task=TASK), metadata=md, timeout=5).models}
        assert listed["2"].active and not listed["1"].active
        assert sum(m.episodes for m in listed.values()) >= 1
        t_rollback_sent = time.monotonic()
        rolled = stub.Rollback(apb.RollbackRequest(task=TASK), metadata=md, timeout=10)
        t_rollback = time.monotonic()
        assert rolled.version == "1" and rolled.active
        time.sleep(2.0)
        stop.set()
        for t in threads:
            t.join(timeout=60)
        # Version 2 can go now; its episodes (if any are live) finish on it.
        unloaded = stub.UnloadModel(apb.UnloadModelRequest(task=TASK, version="2"), metadata=md, timeout=10)
        assert unloaded.episodes == 0
        channel.close()
        metrics = s.metrics()

    assert not errors, errors[:5]
    assert len(episodes) >= 24, len(episodes)
    hashes = {"1": None, "2": loaded.model_hash}
    for ep in episodes:
        assert len(set(ep["versions"])) == 1, f"{ep['id']} changed version mid-episode: {set(ep['versions'])}"
        version, h = ep["versions"][0]
        if hashes[version] is not None:
            assert h == hashes[version]
        # An episode whose first frame was sent after a change returned uses the new
        # active version (and one sent well before the rollback began still saw v2).
        if t_activate < ep["started"] < t_rollback_sent - 0.2:
            assert version == "2", ep["id"]
        if ep["started"] > t_rollback:
            assert version == "1", ep["id"]
    seen = {ep["versions"][0][0] for ep in episodes}
    assert seen == {"1", "2"}
    assert 'gordon_model_changes_total{task="stub-place1",op="activate"} 1' in metrics
    assert 'gordon_model_changes_total{task="stub-place1",op="rollback"} 1' in metrics
