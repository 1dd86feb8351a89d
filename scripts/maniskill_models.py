"""Bundled ManiSkill3 reward models: data with fixed seeds, training, and a `gordon eval`
report beside each bundle (`bash scripts/train-maniskill-models.sh [TASK...]` runs this).

    .venv/bin/python scripts/maniskill_models.py [--tasks StackCube-v1 ...] [--work work/maniskill]

Per task, each stage resumable (skipped when its output exists):
1. training demos: 25 motion-planned successes + 10 interrupted attempts, seeds 0…;
2. fresh episodes the model never sees in training: 10 successes + 10 interrupted, seeds
   200000…;
3. negatives a learning policy would produce (``gordon_client.maniskill.negatives``, every
   kind that applies to the task), 8 per kind, seeds 500000…;
4. ``gordon train`` with ``models/maniskill.train.json`` (PushCube-v1:
   ``models/maniskill-push.train.json``, the progress config with the standardised
   classifier behind a planar placement gate; PickCube-v1: ``models/maniskill-grip.train.json``,
   the progress config with the approach term's grip part and the placement gate; StackCube-v1:
   ``models/maniskill-stack.train.json``; PlugCharger-v1: ``models/maniskill-place.train.json``,
   the base with the placement gate; StackPyramid-v1: ``models/maniskill-pyramid.train.json``,
   the base with the approach term's sequence and planar gates) → ``models/<task>/<version>/``;
5. ``gordon eval --model … --negatives …`` (ours, robot included, GraphIRL-style, or the
   ``--variants`` asked for; clean and with detection noise) → ``models/<task>/<version>/eval.json`` and ``eval.txt``;
6. StackCube-v1 and StackPyramid-v1 also: ``gordon train --subtasks auto`` with ``models/maniskill-subtasks.train.json``
   (StackPyramid: ``models/maniskill-pyramid-subtasks.train.json``)
   → ``models/<task>-subtasks/<version>/`` (the sequential executor's per-subtask models),
   checked against the same fresh episodes and negatives by
   ``gordon_client.maniskill.subtask_eval`` → ``subtasks-eval.json`` and ``.txt`` beside it.

A task whose latest bundle was trained with the config file as it reads now (copied beside
the bundle as ``train-config.json``) on the same demos (their SHA-256 in
``train-data.json``) is not retrained; otherwise the next version is trained and
evaluated. Delete ``models/<task>`` to rebuild from scratch.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

from stages import PY, collect, last_json, log, run

ROOT = pathlib.Path(__file__).resolve().parents[1]
GORDON = pathlib.Path(os.environ.get("GORDON_BIN", ROOT / "target" / "release" / "gordon"))
CONFIG = ROOT / "models" / "maniskill.train.json"
# Where the target is a region (PushCube's 10 cm disc), the displaced-goal encoder term;
# at PushCube's margin it flattens StackCube's rise over the demo (BENCHMARKS), so it is per task.
# PickCube adds the approach term's grip part: without it the masked reward pays nothing
# for the grasp; on PushCube, at w = 1, SAC's success fell after 10^5 steps (BENCHMARKS).
# StackCube takes the same term at half PushCube's margin, near displaced goals (3.5 cm and
# more from cubeB, just past where success ends) and raised ones: its goal classifier fired
# on cubeA held beside or over cubeB (BENCHMARKS, "StackCube: cube A held beside cube B").
# PlugCharger and PickCube add the placement gate: the embedding does not resolve the charger
# 1.4 cm short of plugged, nor a cube held just off the goal (BENCHMARKS, "The placement gate").
# PushCube's standardised classifier needs a planar gate (cube on the table near the disc's
# centre): ungated it fired with the cube held outside the disc; plain, its floor (0.885) is
# above the goal frames of today's demos (BENCHMARKS, "PushCube on the recollected data").
TASK_CONFIGS = {
    "StackCube-v1": ROOT / "models" / "maniskill-stack.train.json",
    "PushCube-v1": ROOT / "models" / "maniskill-push.train.json",
    "PickCube-v1": ROOT / "models" / "maniskill-grip.train.json",
    "PlugCharger-v1": ROOT / "models" / "maniskill-place.train.json",
    "StackPyramid-v1": ROOT / "models" / "maniskill-pyramid.train.json",
}
#: Long-horizon tasks that also get a subtask bundle (`models/<task>-subtasks/<version>/`,
#: `gordon train --subtasks auto`) for the sequential executor's chain: the base config with
#: the approach term's grip part, since the first subtask ends at the grasp, which the
#: masked graph barely sees.
#: StackPyramid's gates are planar (its demos set cube A down beside B in any direction), and
#: it takes PushCube's progress ordering: without it subtask 0's reward paid cube A half way
#: to B as much as beside it (BENCHMARKS, "StackPyramid: subtask 0's reward points at cube B").
SUBTASK_CONFIGS = {
    "StackCube-v1": ROOT / "models" / "maniskill-subtasks.train.json",
    "StackPyramid-v1": ROOT / "models" / "maniskill-pyramid-subtasks.train.json",
}
TASKS = ["StackCube-v1", "StackPyramid-v1", "PushCube-v1", "PickCube-v1", "PegInsertionSide-v1", "PlugCharger-v1"]
CONFIG_COPY = "train-config.json"
#: Beside each bundle: the digest of the demos it was trained on (a new solution or seed
#: range makes new demos, and the bundle is then stale whatever its config says).
DATA_COPY = "train-data.json"
VARIANTS = ["ours", "robot", "graphirl"]
KINDS = "wrong_order,misplaced,lift_hold,arm_only,interrupted,wrong_goal,hover,near_miss,beside"
TRAIN_SEED, FRESH_SEED, NEGATIVE_SEED = 0, 200_000, 500_000


def negatives(env_id: str, out: pathlib.Path, episodes: int) -> pathlib.Path:
    """Records the negative kinds the directory's summary lacks (all of them the first
    time; a kind added to KINDS later is recorded alone, beside the others)."""
    summary = out / "negatives.json"
    done = json.loads(summary.read_text()).get("kinds", {}) if summary.exists() else {}
    missing = [k for k in KINDS.split(",") if k not in done]
    if missing:
        run(
            PY,
            "-m",
            "gordon_client.maniskill.negatives",
            "--env",
            env_id,
            "--kinds",
            ",".join(missing),
            "--episodes",
            episodes,
            "--seed",
            NEGATIVE_SEED,
            "--out",
            out,
        )
    return out


def bundle(task: str) -> pathlib.Path | None:
    versions = sorted((p for p in (ROOT / "models" / task).glob("*") if (p / "manifest.json").exists()), key=lambda p: int(p.name))
    return versions[-1] if versions else None


def data_record(demos: pathlib.Path) -> dict:
    return {"demos_sha256": hashlib.sha256((demos / "demos.jsonl").read_bytes()).hexdigest()}


def current(model: pathlib.Path | None, config: pathlib.Path, demos: pathlib.Path) -> bool:
    """Whether ``model`` was trained by this script on ``demos`` with ``config`` as it reads
    now (both recorded beside the bundle; the manifest holds the resolved settings)."""
    if model is None or not (model / CONFIG_COPY).exists() or not (model / DATA_COPY).exists():
        return False
    same_config = json.loads((model / CONFIG_COPY).read_text()) == json.loads(config.read_text())
    return same_config and json.loads((model / DATA_COPY).read_text()) == data_record(demos)


def train(task: str, demos: pathlib.Path, config: pathlib.Path, *extra: str) -> pathlib.Path:
    found = bundle(task)
    if not current(found, config, demos):
        out = run(GORDON, "train", "--demos", demos, "--task", task, "--out", ROOT / "models" / task, "--config", config, *extra)
        found = pathlib.Path(last_json(out)["bundle"])
        shutil.copyfile(config, found / CONFIG_COPY)
        (found / DATA_COPY).write_text(json.dumps(data_record(demos), indent=2) + "\n")
    assert found is not None
    return found


def evaluate(
    model: pathlib.Path, demos: pathlib.Path, fresh: pathlib.Path, negs: pathlib.Path, config: pathlib.Path, variants: list[str]
) -> dict:
    report = model / "eval.json"
    if not report.exists():
        args = ["eval", "--model", model, "--demos", demos, "--val", fresh, "--negatives", negs, "--config", config, "--out", report]
        args += ["--variants", ",".join(variants)]
        if json.loads(config.read_text()).get("rest", {}).get("enabled", False):
            # A rest-gated bonus reads the robot's motion, served from its kinematics: noise on
            # the robot's boxes would shut the gate on every frame (the bonus fails safe).
            args += ["--noise-robots", "false"]
        run(GORDON, *args, capture=model / "eval.txt")
    return json.loads(report.read_text())


def evaluate_subtasks(model: pathlib.Path, fresh: pathlib.Path, negs: pathlib.Path) -> dict:
    """``gordon_client.maniskill.subtask_eval`` on a subtask bundle, served alone on loopback
    → ``subtasks-eval.json`` and ``subtasks-eval.txt`` beside it."""
    report = model / "subtasks-eval.json"
    if not report.exists():
        from gordon_client.server import launch_server

        with tempfile.TemporaryDirectory() as tmp:
            shutil.copytree(model, pathlib.Path(tmp) / model.parent.name / model.name)
            with launch_server(GORDON, tmp, stderr=subprocess.DEVNULL) as server:
                run(PY, "-m", "gordon_client.maniskill.subtask_eval", "--server", server.target, "--task", model.parent.name,
                    "--val", fresh, "--negatives", negs, "--out", report, capture=model / "subtasks-eval.txt")  # fmt: skip
    return json.loads(report.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=TASKS, choices=TASKS)
    p.add_argument("--work", type=pathlib.Path, default=ROOT / "work" / "maniskill")
    p.add_argument("--negatives", type=int, default=8, help="episodes per negative kind")
    p.add_argument(
        "--variants",
        nargs="+",
        default=VARIANTS,
        choices=VARIANTS,
        help="gordon eval's variants (the baselines retrain for 20-25 min each here)",
    )
    a = p.parse_args()
    os.environ.setdefault("PYTHONPATH", str(ROOT / "client-py"))
    sys.path.insert(0, str(ROOT / "client-py"))
    from gordon_client.maniskill.envs import task_name

    for env_id in a.tasks:
        task, work = task_name(env_id), a.work.resolve() / task_name(env_id)
        t0 = time.perf_counter()
        demos = collect(env_id, work / "train", 25, 10, TRAIN_SEED)
        fresh = collect(env_id, work / "fresh", 10, 10, FRESH_SEED)
        negs = negatives(env_id, work / "negatives", a.negatives)
        config = TASK_CONFIGS.get(env_id, CONFIG)
        model = train(task, demos, config)
        evaluate(model, demos, fresh, negs, config, a.variants)
        log(f"{env_id}: {model.relative_to(ROOT)} in {time.perf_counter() - t0:.0f} s")
        if env_id in SUBTASK_CONFIGS:
            t0 = time.perf_counter()
            chain = train(f"{task}-subtasks", demos, SUBTASK_CONFIGS[env_id], "--subtasks", "auto")
            evaluate_subtasks(chain, fresh, negs)
            log(f"{env_id}: {chain.relative_to(ROOT)} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
