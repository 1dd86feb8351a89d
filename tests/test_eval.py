"""`gordon eval`: the reward-quality report (DESIGN 2.8) on stub-place1 — ρ of ours, the
robot-included ablation and the GraphIRL-style baseline, clean and under detection noise."""

from __future__ import annotations

import json
import math
import pathlib

import pytest

from conftest import collect, gordon

VARIANTS = ("ours", "robot", "graphirl")
SMALL = {
    "seed": 0,
    "steps": 200,
    "log_every": 50,
    "encoder": {"layers": 2, "hidden": 64, "heads": 4, "class_embedding": 16, "embedding": 32},
    "classifier": {"steps": 200},
}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("eval")
    train = collect(base / "train", episodes=10, failures=0, seed=0)
    val = collect(base / "val", episodes=8, failures=8, seed=1)
    cfg = base / "small.json"
    cfg.write_text(json.dumps(SMALL))
    return {"base": base, "train": train, "val": val, "config": cfg}


def run_eval(data: dict, out: pathlib.Path, *extra: str) -> tuple[dict, str]:
    res = gordon(
        "eval", "--demos", str(data["train"]), "--val", str(data["val"]), "--config", str(data["config"]), "--out", str(out), *extra
    )
    return json.loads(out.read_text()), res.stdout


@pytest.fixture(scope="module")
def reports(data) -> tuple[dict, dict, str]:
    a, stdout = run_eval(data, data["base"] / "a.json", "--steps", "150")
    b, _ = run_eval(data, data["base"] / "b.json", "--steps", "150")
    return a, b, stdout


def test_report_has_every_variant_with_finite_rho(reports):
    a, _, stdout = reports
    assert a["val_successes"] == 8 and a["val_failures"] == 8
    assert a["config"]["steps"] == 150
    assert set(a["variants"]) == set(VARIANTS)
    for name in VARIANTS:
        v = a["variants"][name]
        assert math.isfinite(v["rho"]) and math.isfinite(v["rho_noise"]), (name, v["rho"], v["rho_noise"])
        assert len(v["clean"]["returns"]) == len(a["episodes"]) == 16
        assert v["rho"] == v["clean"]["rho"] and v["rho_noise"] == v["noise"]["rho"]
        assert a["timings"]["variants"][name]["train_seconds"] > 0
        # The table on stdout: variant, rho, rho_noise, train seconds.
        row = next(line.split() for line in stdout.splitlines() if line.split()[:1] == [name])
        assert float(row[1]) == pytest.approx(v["rho"], abs=1e-4) and float(row[2]) == pytest.approx(v["rho_noise"], abs=1e-4)
    # ρ = R̄⁺/R̄⁻ of negative returns: successes earn more reward, so ours' ρ is below 1.
    ours = a["variants"]["ours"]
    assert ours["rho"] < 1.0, ours["rho"]
    assert ours["clean"]["mean_return_success"] > ours["clean"]["mean_return_failure"]
    # Noise changes the observed boxes, hence the returns.
    assert ours["noise"]["returns"] != ours["clean"]["returns"]


def test_report_is_reproducible(reports):
    a, b, _ = reports
    for name in VARIANTS:
        assert a["variants"][name]["rho"] == b["variants"][name]["rho"], name
        assert a["variants"][name]["rho_noise"] == b["variants"][name]["rho_noise"], name
    a.pop("timings")
    b.pop("timings")
    assert a == b, "everything but the timings is bit-for-bit identical"


def test_given_bundle_and_noise_seed(data, reports, tmp_path):
    res = gordon(
        "train",
        "--demos",
        str(data["train"]),
        "--task",
        "stub-place1",
        "--out",
        str(tmp_path / "m"),
        "--config",
        str(data["config"]),
        "--steps",
        "150",
    )
    bundle = json.loads(res.stdout.strip().splitlines()[-1])["bundle"]
    rep, _ = run_eval(data, tmp_path / "r.json", "--model", bundle, "--variants", "ours")
    ours = rep["variants"]["ours"]
    assert set(rep["variants"]) == {"ours"} and ours["model"]["source"] == "bundle"
    # The bundle is what `gordon eval` trains itself with the same config: the same ρ.
    assert ours["rho"] == reports[0]["variants"]["ours"]["rho"]
    other, _ = run_eval(data, tmp_path / "s.json", "--model", bundle, "--variants", "ours", "--noise-seed", "1")
    assert other["variants"]["ours"]["rho"] == ours["rho"]
    assert other["variants"]["ours"]["rho_noise"] != ours["rho_noise"]


def test_validation_without_failures_is_refused(data):
    res = gordon("eval", "--demos", str(data["train"]), "--val", str(data["train"]), "--steps", "5", check=False)
    assert res.returncode != 0
    assert "no failed episodes" in res.stderr, res.stderr
