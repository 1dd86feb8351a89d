"""CLI behaviour: dataset errors, determinism, bundle verification at serve time, the
committed gRPC stubs."""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil
import sys

import pytest

from gordon_client import RewardClient

from conftest import ROOT, collect, gordon, serve, train

TINY = {
    "seed": 3,
    "steps": 15,
    "log_every": 5,
    "encoder": {"layers": 1, "hidden": 16, "heads": 2, "class_embedding": 8, "embedding": 8},
    "classifier": {"steps": 20},
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("tiny")
    demos = collect(base / "demos", episodes=8, failures=3, seed=7)
    cfg = base / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    return base, demos, cfg


def sha(p: pathlib.Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_bad_dataset_line_is_reported_as_file_and_line(tmp_path):
    good = '{"episode":"e","step":0,"objects":[{"id":"a","class":"c","robot":false,"center":[0,0],"half_extents":[1,1]}]}'
    (tmp_path / "demos.jsonl").write_text(good + "\n" + good.replace('"step":0', '"step":1').replace("[1,1]", "[1]") + "\n")
    res = gordon("train", "--demos", str(tmp_path), "--task", "t", "--out", str(tmp_path / "out"), check=False)
    assert res.returncode != 0
    assert f"{tmp_path / 'demos.jsonl'}:2: objects[0].half_extents" in res.stderr, res.stderr


def test_training_is_deterministic_for_a_seed(tiny):
    base, demos, cfg = tiny
    a = train(demos, base / "a", "stub-place1", cfg)
    b = train(demos, base / "b", "stub-place1", cfg)
    c = train(demos, base / "c", "stub-place1", cfg, "--seed", "4")
    for f in ("encoder.safetensors", "goal.safetensors"):
        assert sha(pathlib.Path(a["bundle"]) / f) == sha(pathlib.Path(b["bundle"]) / f), f
    assert sha(pathlib.Path(a["bundle"]) / "encoder.safetensors") != sha(pathlib.Path(c["bundle"]) / "encoder.safetensors")
    manifest = json.loads((pathlib.Path(a["bundle"]) / "manifest.json").read_text())
    assert set(manifest["files"]) == {"encoder.safetensors", "goal.safetensors"}
    assert manifest["files"]["encoder.safetensors"] == sha(pathlib.Path(a["bundle"]) / "encoder.safetensors")
    assert manifest["training"]["metrics"]["losses"], "per-interval loss log"


def test_bundle_script_retrains_only_when_the_config_or_the_demos_changed(tiny, tmp_path, monkeypatch):
    """scripts/maniskill_models.py trains the next version when the config file or the demos
    changed and keeps the bundle otherwise; the tolerant τ_c rule is recorded in the manifest."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import maniskill_models

    base, demos, cfg = tiny
    tolerant = tmp_path / "tolerant.json"
    tolerant.write_text(json.dumps({**TINY, "classifier": {"steps": 20, "false_positive_rate": 0.05}}))
    root = tmp_path / "models"
    monkeypatch.setattr(maniskill_models, "ROOT", tmp_path)
    first = maniskill_models.train("stub-place1", demos, tolerant)
    metrics = json.loads((first / "manifest.json").read_text())["training"]["metrics"]
    assert "firing on at most 5.0%" in metrics["threshold_rule"], metrics["threshold_rule"]
    assert maniskill_models.train("stub-place1", demos, tolerant) == first, "same config: kept"
    second = maniskill_models.train("stub-place1", demos, cfg)
    assert second.parent == first.parent == root / "stub-place1" and second != first
    assert maniskill_models.bundle("stub-place1") == second
    assert json.loads((second / "train-config.json").read_text()) == TINY
    # The same config on other demos (a new solution, other seeds): stale, retrained.
    others = collect(tmp_path / "other-demos", episodes=8, failures=3, seed=8)
    third = maniskill_models.train("stub-place1", others, cfg)
    assert third != second and maniskill_models.train("stub-place1", others, cfg) == third


def test_tampered_bundle_is_refused_and_the_others_serve(tiny, tmp_path):
    base, demos, cfg = tiny
    models = tmp_path / "models"
    ok = train(demos, models / "stub-place1", "stub-place1", cfg)
    bad = train(demos, models / "other-task", "other-task", cfg)
    weights = pathlib.Path(bad["bundle"]) / "encoder.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with serve(models) as server:
        client = RewardClient(server.target)
        assert client.describe("stub-place1").version == pathlib.Path(ok["bundle"]).name
        assert list(client.describe("stub-place1").tasks) == ["stub-place1"]
        code = server.stop()
    assert code == 0, "graceful shutdown exits 0"
    assert "refused bundle" in server.log and "SHA-256 mismatch" in server.log


def test_reset_reruns_give_bit_identical_rewards(tiny, tmp_path):
    base, demos, cfg = tiny
    models = tmp_path / "models"
    train(demos, models / "stub-place1", "stub-place1", cfg)
    frames = [json.loads(line) for line in (demos / "demos.jsonl").read_text().splitlines()[:40]]
    ep = frames[0]["episode"]
    frames = [dict(f, reset=(i == 0)) for i, f in enumerate(frames) if f["episode"] == ep]
    runs = []
    for _ in range(2):
        with serve(models) as server:
            runs.append([r.reward for r in RewardClient(server.target).score("stub-place1", frames)])
    assert runs[0] == runs[1]


def test_committed_grpc_stubs_are_up_to_date(tmp_path):
    sys.path.insert(0, str(ROOT / "client-py" / "scripts"))
    import gen_proto

    gen_proto.generate(tmp_path)
    committed = ROOT / "client-py" / "gordon_client" / "proto"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(p.name for p in committed.glob("*_pb2*")), names
    for name in names:
        assert (tmp_path / name).read_text() == (committed / name).read_text(), f"{name} is stale: run client-py/scripts/gen_proto.py"
    shutil.rmtree(tmp_path)
