"""`gordon eval`: the reward-quality report (DESIGN 2.8) on stub-place1 — ρ of ours, the
robot-included ablation and the GraphIRL-style baseline, clean and under detection noise;
with `--negatives`, hard negatives by kind (the stub's failure modes and arm-only copies of
the successes) against fresh successes."""

from __future__ import annotations

import json
import math
import pathlib

import pytest

from gordon_client.stub.scripted import FAILURE_MODES

from conftest import ROOT, collect, gordon, read_episodes

VARIANTS = ("ours", "robot", "graphirl")
SMALL = {
    "seed": 0,
    "steps": 200,
    "log_every": 50,
    "encoder": {"layers": 2, "hidden": 64, "heads": 4, "class_embedding": 16, "embedding": 32},
    "classifier": {"steps": 200},
}
BUNDLE = ROOT / "models" / "stub-place1" / "1"


def episode_list(path: pathlib.Path) -> list[list[dict]]:
    """The episodes of a JSON-lines file, in order of first appearance."""
    return list(read_episodes(path).values())


def write_episodes(path: pathlib.Path, episodes: list[list[dict]]) -> None:
    path.write_text("".join(json.dumps(fr) + "\n" for frames in episodes for fr in frames))


def arm_only(frames: list[dict]) -> list[dict]:
    """The episode with every non-robot object frozen at its first position: only the arm moves."""
    first = {o["id"]: o for o in frames[0]["objects"]}
    return [
        {
            **fr,
            "episode": "arm-" + fr["episode"],
            "objects": [o if o["robot"] else first[o["id"]] for o in fr["objects"]],
            "stages": {k: False for k in fr["stages"]},
            "success": False,
        }
        for fr in frames
    ]


def make_negatives(val: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
    """One file per kind: the collected failures split by mode (the collector cycles through
    the env's modes) and arm-only copies of the validation successes."""
    out.mkdir()
    modes = FAILURE_MODES[1]
    kinds: dict[str, list[list[dict]]] = {m: [] for m in modes}
    for j, frames in enumerate(episode_list(val / "failures.jsonl")):
        kinds[modes[j % len(modes)]].append(frames)
    kinds["arm_only"] = [arm_only(frames) for frames in episode_list(val / "demos.jsonl")]
    for kind, eps in kinds.items():
        write_episodes(out / f"{kind}.jsonl", eps)
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("eval")
    train = collect(base / "train", episodes=10, failures=0, seed=0)
    val = collect(base / "val", episodes=8, failures=8, seed=1)
    cfg = base / "small.json"
    cfg.write_text(json.dumps(SMALL))
    negatives = make_negatives(val, base / "negatives")
    return {"base": base, "train": train, "val": val, "config": cfg, "negatives": negatives}


def run_eval(data: dict, out: pathlib.Path, *extra: str) -> tuple[dict, str]:
    res = gordon(
        "eval", "--demos", str(data["train"]), "--val", str(data["val"]), "--config", str(data["config"]), "--out", str(out), *extra
    )
    return json.loads(out.read_text()), res.stdout


@pytest.fixture(scope="module")
def reports(data) -> tuple[dict, dict, str]:
    neg = ("--negatives", str(data["negatives"]))
    a, stdout = run_eval(data, data["base"] / "a.json", "--steps", "150", *neg)
    b, _ = run_eval(data, data["base"] / "b.json", "--steps", "150", *neg)
    return a, b, stdout


@pytest.mark.slow  # two 3-variant `gordon eval` trainings (the `reports` fixture)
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


@pytest.mark.slow  # two 3-variant `gordon eval` trainings (the `reports` fixture)
def test_report_is_reproducible(reports):
    a, b, _ = reports
    for name in VARIANTS:
        assert a["variants"][name]["rho"] == b["variants"][name]["rho"], name
        assert a["variants"][name]["rho_noise"] == b["variants"][name]["rho_noise"], name
    a.pop("timings")
    b.pop("timings")
    assert a == b, "everything but the timings is bit-for-bit identical"


@pytest.mark.slow  # two 3-variant `gordon eval` trainings (the `reports` fixture)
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
    assert "negatives" not in rep and "negatives" not in rep["inputs"], "no --negatives, no negatives section"
    # The bundle is what `gordon eval` trains itself with the same config: the same ρ.
    assert ours["rho"] == reports[0]["variants"]["ours"]["rho"]
    other, _ = run_eval(data, tmp_path / "s.json", "--model", bundle, "--variants", "ours", "--noise-seed", "1")
    assert other["variants"]["ours"]["rho"] == ours["rho"]
    assert other["variants"]["ours"]["rho_noise"] != ours["rho_noise"]


def test_validation_without_failures_is_refused(data):
    res = gordon("eval", "--demos", str(data["train"]), "--val", str(data["train"]), "--steps", "5", check=False)
    assert res.returncode != 0
    assert "no failed episodes" in res.stderr, res.stderr


def in_unit(x) -> bool:
    return isinstance(x, float | int) and math.isfinite(x) and 0.0 <= x <= 1.0


@pytest.mark.slow  # two 3-variant `gordon eval` trainings (the `reports` fixture)
def test_negatives_by_kind(reports):
    a, _, stdout = reports
    neg = a["negatives"]
    kinds = {*FAILURE_MODES[1], "arm_only"}
    assert set(neg["kinds"]) == kinds and neg["fresh"]["episodes"] == 8
    assert neg["kinds"]["arm_only"]["episodes"] == 8 and neg["kinds"]["stops_early"]["episodes"] == 3
    assert set(neg["variants"]) == set(VARIANTS)
    for name in VARIANTS:
        v = neg["variants"][name]
        assert set(v["kinds"]) == kinds, name
        for kind, m in v["kinds"].items():
            for view in ("clean", "noisy"):
                x = m[view]
                assert in_unit(x["end_win"]), (name, kind, view, x)
                assert math.isfinite(x["rho"]), (name, kind, view, x)
                if name == "graphirl":
                    assert x["goal_fp"] is None and x["goal_fp_episodes"] is None
                else:
                    assert in_unit(x["goal_fp"]) and len(x["goal_fp_episodes"]) == round(x["goal_fp"] * x["episodes"])
            # The table: variant, kind, episodes, then clean/noisy pairs.
            row = next(r for r in (line.split() for line in stdout.splitlines()) if r[:2] == [name, kind])
            assert float(row[3].split("/")[0]) == pytest.approx(m["clean"]["end_win"], abs=1e-3), row
        for view in ("clean", "noisy"):
            f = v["fresh"][view]
            assert -1.0 <= f["spearman_min"] <= f["spearman_mean"] <= 1.0, (name, f)
            if name == "graphirl":
                assert f["goal_recall"] is None and f["goal_fires_episodes"] is None
            else:
                assert in_unit(f["goal_recall"]) and in_unit(f["goal_fires_episodes"]), (name, f)
                assert f["goal_recall"] <= f["goal_fires_episodes"]
    ours = neg["variants"]["ours"]
    # Objects that never move: the robot is masked, so the scene never approaches the goal.
    assert ours["kinds"]["arm_only"]["clean"]["end_win"] >= 0.9, ours["kinds"]["arm_only"]
    assert ours["kinds"]["arm_only"]["noisy"]["end_win"] >= 0.9, ours["kinds"]["arm_only"]
    assert a["inputs"]["negatives"] == str(a["negatives"]["dir"])


def test_negatives_with_fresh_successes(data, tmp_path):
    rep, stdout = run_eval(
        data,
        tmp_path / "f.json",
        "--model",
        str(BUNDLE),
        "--variants",
        "ours",
        "--negatives",
        str(data["negatives"]),
        "--fresh",
        str(data["train"]),
    )
    neg = rep["negatives"]
    assert neg["fresh"]["episodes"] == 10 and neg["fresh"]["source"] == str(data["train"])
    assert set(neg["variants"]) == {"ours"}
    assert neg["variants"]["ours"]["kinds"]["arm_only"]["clean"]["end_win"] >= 0.9
    assert any(line.split()[:3] == ["ours", "successes", "10"] for line in stdout.splitlines()), stdout


@pytest.mark.parametrize("case", ["missing", "empty", "success"])
def test_bad_negatives_are_refused_naming_the_file(data, tmp_path, case):
    neg = tmp_path / "neg"
    if case != "missing":
        neg.mkdir()
        write_episodes(neg / "arm_only.jsonl", [arm_only(episode_list(data["val"] / "demos.jsonl")[0])])
    if case == "empty":
        (neg / "misplaced.jsonl").write_text("")
    if case == "success":
        write_episodes(neg / "wrong_order.jsonl", episode_list(data["val"] / "demos.jsonl")[1:2])
    res = gordon("eval", "--demos", str(data["train"]), "--val", str(data["val"]), "--steps", "5", "--negatives", str(neg), check=False)
    assert res.returncode != 0
    expected = {
        "missing": f"{neg}: no such directory",
        "empty": f"{neg / 'misplaced.jsonl'}: empty",
        "success": f"{neg / 'wrong_order.jsonl'}: episode 'demo-000002' is a success",
    }[case]
    assert expected in res.stderr, res.stderr
