"""The StackCube chain as BENCHMARKS measured it (the sixth round), for any training seed,
resumable (BENCHMARKS, not CI); the same recipe on StackPyramid with ``--env``.

    .venv/bin/python scripts/bench_chain.py --seed 1 --demos work/maniskill/stackcube/train \\
        --out work/chain [--models models] [--env StackPyramid-v1]

Two subpolicies, trained side by side (one process each; on 2 cores that is ~1.15× the
throughput of one after the other), then the chain evaluated by the executor:

- subpolicy 0 (subtask 0 of ``<task>-subtasks``, pinned; StackCube: reach, grasp): ``--first-frames``
  (the demos' first frames) to ``--sub0-curriculum`` env steps, then from the env's own
  resets to ``--sub0-steps``;
- subpolicy 1 (start states at the discovered end of subtask 0, paid by the full-task
  ``<task>`` model; StackCube: stack): to ``--sub1-plain`` env steps as train_sac's default (training
  episodes run to their time limit), then with ``--end-on-goal`` to ``--sub1-steps``;
- the chain: ``python -m gordon_client.maniskill.evaluate --policy P0 --policy P1`` (16
  episodes × evaluation seeds 0, 1, 2, 50 steps per subpolicy, mplib repositioning between)
  into ``OUT/chain.json``.

Every stage is ``train_sac`` on its own ``OUT/sub<M>`` and resumes from that directory's
checkpoint (policy and replay buffer), so the same command after a cut-off goes on where it
stopped; a stage whose ``summary.json`` has reached its steps is skipped. Stopping it
(SIGTERM or Ctrl-C) stops each stage's whole process group (its vector-env workers
too) and the server, so nothing is left running. One
``gordon serve --models-dir MODELS`` pays both (point ``--models`` at a directory holding
the bundle versions a replicate must share).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
from collections.abc import Callable

import grpc

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "client-py"))

from stages import PY  # noqa: E402

from gordon_client.client import RewardClient  # noqa: E402
from gordon_client.maniskill.envs import task_name  # noqa: E402
from gordon_client.ray.grid import summary_of  # noqa: E402

from conftest import serve  # noqa: E402

#: The tasks whose subtask bundle discovers two subtasks, one per subpolicy here.
ENVS = ["StackCube-v1", "StackPyramid-v1"]
CHILD_ENV = {**os.environ, "PYTHONPATH": str(ROOT / "client-py")}
#: The stages running now, each in its own session (its vector-env workers with it).
RUNNING: set[subprocess.Popen] = set()
STOPPING = threading.Event()


def run_logged(cmd: list[str], log: pathlib.Path) -> None:
    """``cmd`` to its end, its output appended to ``log``; stopped with this script."""
    if STOPPING.is_set():
        raise SystemExit("stopped")
    with log.open("a") as f:
        print(f"# {' '.join(cmd)}", file=f, flush=True)
        child = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=CHILD_ENV, start_new_session=True)
        RUNNING.add(child)
        try:
            rc = child.wait()
        finally:
            RUNNING.discard(child)
    if rc != 0:
        raise subprocess.CalledProcessError(rc, cmd)


def stop(signum: int, _frame: object) -> None:
    """Stop every running stage's process group, then this script (the server with it)."""
    STOPPING.set()
    for child in list(RUNNING):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGTERM)
    print(f"stopped by {signal.Signals(signum).name}: the same command resumes", file=sys.stderr, flush=True)
    raise SystemExit(128 + signum)


def reached(out: pathlib.Path, steps: int) -> bool:
    """Whether the run in ``out`` has finished at ``steps`` env steps or more."""
    summary = summary_of(out)
    return summary is not None and summary.get("env_steps", 0) >= steps


def train(env: str, out: pathlib.Path, steps: int, args: list[str], log: pathlib.Path) -> None:
    """One train_sac stage (resuming ``out``), skipped when it has already reached ``steps``."""
    if reached(out, steps):
        return
    run_logged([PY, "-m", "gordon_client.maniskill.train_sac", "--env", env, "--steps", str(steps), "--out", str(out), *args], log)


def subpolicy_0(a: argparse.Namespace, server: str) -> None:
    out = a.out / "sub0"
    common = ["--server", server, "--task", f"{a.task}-subtasks", "--subtask", "0", "--seed", str(a.seed), *a.common]
    train(a.env, out, a.sub0_curriculum, [*common, "--first-frames", "--demos", str(a.demos)], a.out / "sub0.log")
    train(a.env, out, a.sub0_steps, common, a.out / "sub0.log")


def subpolicy_1(a: argparse.Namespace, server: str) -> None:
    out = a.out / "sub1"
    common = ["--server", server, "--task", a.task, "--start-task", f"{a.task}-subtasks", "--subtask", "1"]
    common += ["--demos", str(a.demos), "--seed", str(a.seed), *a.common]
    train(a.env, out, a.sub1_plain, common, a.out / "sub1.log")
    train(a.env, out, a.sub1_steps, [*common, "--end-on-goal"], a.out / "sub1.log")


def chain(a: argparse.Namespace, server: str) -> dict:
    report = a.out / "chain.json"
    if not report.is_file():
        cmd = [PY, "-m", "gordon_client.maniskill.evaluate", "--env", a.env, "--server", server, "--task", f"{a.task}-subtasks"]
        cmd += ["--policy", str(a.out / "sub0" / "sac_final.zip"), "--policy", str(a.out / "sub1" / "sac_final.zip")]
        cmd += ["--demos", str(a.demos), "--episodes", str(a.episodes), "--seeds", *map(str, a.eval_seeds)]
        cmd += ["--max-episode-steps", str(a.max_episode_steps), "--out", str(report), "--no-progress"]
        run_logged(cmd, a.out / "chain.log")
    return json.loads(report.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default=ENVS[0], choices=ENVS)
    p.add_argument("--seed", type=int, required=True, help="training seed of both subpolicies")
    p.add_argument("--demos", type=pathlib.Path, required=True, help="the task's demo collection (demos.jsonl + states.npz)")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--models", type=pathlib.Path, default=ROOT / "models")
    p.add_argument("--sub0-curriculum", type=int, default=200_000, help="subpolicy 0's env steps from the demos' first frames")
    p.add_argument("--sub0-steps", type=int, default=400_000)
    p.add_argument("--sub1-plain", type=int, default=300_000, help="subpolicy 1's env steps before --end-on-goal")
    p.add_argument("--sub1-steps", type=int, default=700_000)
    p.add_argument("--max-episode-steps", type=int, default=50, help="per subpolicy, in training and in the chain")
    p.add_argument("--eval-every", type=int, default=50_000)
    p.add_argument("--num-envs", type=int, default=8, help="train_sac's sub-envs per subpolicy (its default setting otherwise)")
    p.add_argument("--checkpoint-every", type=int, default=10_000, help="must divide each subpolicy's first stage")
    p.add_argument("--episodes", type=int, default=16, help="chain episodes per evaluation seed")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[0, 1, 2])
    a = p.parse_args()
    if not a.sub0_curriculum <= a.sub0_steps or not a.sub1_plain <= a.sub1_steps:
        p.error("each subpolicy's first stage must end at or before its last")
    if a.checkpoint_every <= 0 or a.sub0_curriculum % a.checkpoint_every or a.sub1_plain % a.checkpoint_every:
        # The next stage resumes from the checkpoint at the first stage's last step.
        p.error("--checkpoint-every must divide --sub0-curriculum and --sub1-plain")
    a.task = task_name(a.env)
    a.out = a.out.resolve()
    a.demos = a.demos.resolve()
    a.out.mkdir(parents=True, exist_ok=True)
    a.common = ["--max-episode-steps", str(a.max_episode_steps), "--eval-every", str(a.eval_every)]
    a.common += ["--checkpoint-every", str(a.checkpoint_every), "--num-envs", str(a.num_envs), "--no-progress"]
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, stop)
    with serve(a.models.resolve()) as server:
        try:
            with RewardClient(server.target, resume=False) as client:
                found = len(client.describe(f"{a.task}-subtasks").subtasks)
        except grpc.RpcError as e:
            p.error(f"{a.models}: {e.details()}")
        if found != 2:
            p.error(f"{a.task}-subtasks is served with {found} subtasks; this chain trains two subpolicies, one per subtask")
        errors: list[BaseException] = []

        def run(stage: Callable[[argparse.Namespace, str], None]) -> None:
            try:
                stage(a, server.target)
            except BaseException as e:  # noqa: BLE001 (reported below, after both stop)
                errors.append(e)

        threads = [threading.Thread(target=run, args=(s,)) for s in (subpolicy_0, subpolicy_1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise SystemExit(f"a subpolicy failed: {errors[0]} (see {a.out}/sub0.log, sub1.log)")
        report = chain(a, server.target)
    print(json.dumps({"seed": a.seed, "out": str(a.out), "stages": report["stages"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
