"""What the benchmark and bundle scripts share: a timestamped log line, a subprocess that
fails with its command and stderr, the JSON a command prints last, and the resumable
ManiSkill3 data collection."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import time

PY = sys.executable


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run(*args: object, capture: pathlib.Path | None = None, with_stderr: bool = False) -> str:
    """Run ``args``, return stdout; ``capture`` gets stdout (and the stderr tail if
    ``with_stderr``) whatever the exit status, so a failed stage leaves its output behind."""
    log(" ".join(map(str, args)))
    res = subprocess.run([str(a) for a in args], capture_output=True, text=True)
    if capture is not None:
        capture.write_text(res.stdout + ("\n--- stderr ---\n" + res.stderr[-20000:] if with_stderr else ""))
    if res.returncode != 0:
        raise SystemExit(f"failed ({res.returncode}): {' '.join(map(str, args))}\n{res.stderr[-3000:]}")
    return res.stdout


def last_json(text: str) -> dict:
    """The JSON object on the last line of a command's stdout (what ``gordon`` prints)."""
    return json.loads(text.strip().splitlines()[-1])


def collect(env_id: str, out: pathlib.Path, episodes: int, failures: int, seed: int) -> pathlib.Path:
    """Motion-planned successes and interrupted attempts of ``env_id`` from ``seed`` on into
    ``out`` (``gordon_client.maniskill.collect``); skipped when ``out`` already holds them."""
    if not (out / "collection.json").exists():
        run(PY, "-m", "gordon_client.maniskill.collect", "--env", env_id, "--episodes", episodes,
            "--failures", failures, "--seed", seed, "--out", out, "--no-progress")  # fmt: skip
    return out
