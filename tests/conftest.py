"""Shared fixtures: the real `gordon` binary, fresh stub demos, a trained model and a
server on an ephemeral loopback port."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import subprocess
import sys
from collections.abc import Iterator

import pytest

from gordon_client.server import ServerProcess, serve_args

ROOT = pathlib.Path(__file__).resolve().parents[1]
GORDON = pathlib.Path(os.environ.get("GORDON_BIN", ROOT / "target" / "release" / "gordon"))
CONFIGS = ROOT / "tests" / "configs"


def pytest_configure(config: pytest.Config) -> None:
    # scripts/test.sh --fast runs `-m "not slow"`; CI runs everything.
    config.addinivalue_line(
        "markers", "slow: minutes-long: ManiSkill3 simulator runs, SAC, subtask trainings (deselected by scripts/test.sh --fast)"
    )


def read_episodes(path: pathlib.Path) -> dict[str, list[dict]]:
    """The episodes of a dataset JSON-lines file, by id, in order of first appearance."""
    eps: dict[str, list[dict]] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            fr = json.loads(line)
            eps.setdefault(fr["episode"], []).append(fr)
    return eps


def gordon(*args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    if not GORDON.is_file():
        pytest.fail(f"{GORDON} missing: build it with `cargo build --release` (scripts/test.sh does)")
    return subprocess.run([str(GORDON), *args], capture_output=True, text=True, check=check, timeout=timeout)


def collect(out: pathlib.Path, env: str = "gordon/StubPlace1-v0", episodes: int = 24, failures: int = 12, seed: int = 0) -> pathlib.Path:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "gordon_client.stub.collect",
            "--env",
            env,
            "--episodes",
            str(episodes),
            "--failures",
            str(failures),
            "--seed",
            str(seed),
            "--out",
            str(out),
            "--no-progress",
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return out


def train(
    demos: pathlib.Path, out: pathlib.Path, task: str = "stub-place1", config: pathlib.Path = CONFIGS / "small.json", *extra: str
) -> dict:
    # Bounded, with room for a loaded machine: the subtask trainings take minutes.
    res = gordon("train", "--demos", str(demos), "--task", task, "--out", str(out), "--config", str(config), *extra, timeout=1200)
    return json.loads(res.stdout.strip().splitlines()[-1])


class Server(ServerProcess):
    """A `gordon serve` process on 127.0.0.1 with kernel-chosen ports (reward, metrics and,
    with a token, admin). Waits until health says SERVING unless ``wait_serving`` is off."""

    def __init__(
        self,
        models_dir: pathlib.Path,
        *extra: str,
        admin_token: str | None = None,
        wait_serving: bool = True,
        listen: str = "127.0.0.1:0",
    ) -> None:
        env = dict(os.environ)
        env.pop("GORDON_ADMIN_TOKEN", None)
        if admin_token is not None:
            env["GORDON_ADMIN_TOKEN"] = admin_token
        args = serve_args(GORDON, models_dir, *extra, listen=listen, admin_listen="127.0.0.1:0" if admin_token is not None else None)
        super().__init__(args, env=env, wait_serving=wait_serving)

    def metrics(self) -> str:
        import urllib.request

        with urllib.request.urlopen(f"http://{self.metrics_target}/metrics", timeout=10) as r:
            return r.read().decode()

    def metric(self, pattern: str) -> float:
        """The value of the one sample matching ``pattern`` (a regex of name and labels)."""
        import re

        m = re.search(rf"^{pattern} (\S+)$", self.metrics(), re.M)
        if m is None:
            raise AssertionError(f"no {pattern} in metrics")
        return float(m.group(1))

    def rss_kib(self) -> int:
        for line in pathlib.Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError("no VmRSS")


@contextlib.contextmanager
def serve(models_dir: pathlib.Path, *extra: str, **kw) -> Iterator[Server]:
    server = Server(models_dir, *extra, **kw)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> dict:
    """Fresh stub demos (seed 0), a small model trained on them, and its models dir."""
    base = tmp_path_factory.mktemp("slice")
    demos = collect(base / "demos")
    models = base / "models"
    summary = train(demos, models / "stub-place1")
    return {"demos": demos, "models": models, "summary": summary, "bundle": pathlib.Path(summary["bundle"])}


@pytest.fixture(scope="session")
def server(trained) -> Iterator[Server]:
    with serve(trained["models"]) as s:
        yield s
