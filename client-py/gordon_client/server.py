"""Starts and stops a reward server: ``gordon serve`` (or any server that prints
``listening on HOST:PORT``, like :mod:`gordon_client.bench.torch_server`).

``gordon serve`` prints, on stdout and in this order, ``metrics listening on HOST:PORT``
(with ``--metrics-listen``), ``admin listening on HOST:PORT`` (with ``--admin-listen``) and
``listening on HOST:PORT`` (the reward service) once its sockets are bound, so ``:0`` ports
(kernel-chosen) are usable. :class:`ServerProcess` reads those lines, waits for gRPC health
SERVING (models loaded) and stops the server with SIGTERM (it drains and exits 0)::

    with launch_server("target/release/gordon", "models") as server:
        client = RewardClient(server.target)

The test fixtures, ``python -m gordon_client.bench`` and ``scripts/bench_maniskill.py`` use it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import IO, Any

from .client import wait_for_serving

#: Stdout line prefixes of ``gordon serve`` (the reward service's comes last).
LISTENING = "listening on "
METRICS_LISTENING = "metrics listening on "
ADMIN_LISTENING = "admin listening on "

StrPath = str | os.PathLike[str]


def serve_args(
    binary: StrPath,
    models_dir: StrPath,
    *extra: StrPath,
    listen: str = "127.0.0.1:0",
    metrics_listen: str | None = "127.0.0.1:0",
    admin_listen: str | None = None,
) -> list[str]:
    """The command line of ``gordon serve`` on ``listen`` (default: loopback, an ephemeral
    port), with metrics (and admin, which also needs ``GORDON_ADMIN_TOKEN``) when given."""
    args = [os.fspath(binary), "serve", "--models-dir", os.fspath(models_dir), "--listen", listen]
    if metrics_listen is not None:
        args += ["--metrics-listen", metrics_listen]
    if admin_listen is not None:
        args += ["--admin-listen", admin_listen]
    return [*args, *(os.fspath(e) for e in extra)]


class ServerProcess:
    """A server process started with ``args``; ready once the constructor returns.

    ``target``, ``metrics_target`` and ``admin_target`` are the addresses it printed (the
    last two None when not enabled). With ``stderr=subprocess.PIPE`` (the default) its log
    is collected (:attr:`log`); pass a file or ``subprocess.DEVNULL`` otherwise. Unless
    ``wait_serving`` is off, waits up to ``serving_timeout`` s for health SERVING; a server
    that exits first, or is not SERVING in time, is killed and the error raised.
    """

    def __init__(
        self,
        args: Sequence[StrPath],
        *,
        env: Mapping[str, str] | None = None,
        stderr: int | IO[Any] | None = subprocess.PIPE,
        wait_serving: bool = True,
        serving_timeout: float = 120.0,
    ) -> None:
        self.args = [os.fspath(a) for a in args]
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
        self.stderr_lines: list[str] = []
        self.stdout_lines: list[str] = []
        self.target = ""
        self.metrics_target: str | None = None
        self.admin_target: str | None = None
        self._threads: list[threading.Thread] = []
        if self.proc.stderr is not None:
            self._drain(self.proc.stderr, self.stderr_lines)
        try:
            self._read_addresses()
            assert self.proc.stdout is not None
            self._drain(self.proc.stdout, self.stdout_lines)
            if wait_serving:
                self.wait_serving(serving_timeout)
        except BaseException:
            self.kill()
            raise

    def _drain(self, stream: IO[str], into: list[str]) -> None:
        t = threading.Thread(target=lambda: into.extend(stream), daemon=True)
        t.start()
        self._threads.append(t)

    def _read_addresses(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(METRICS_LISTENING):
                self.metrics_target = line.split()[-1]
            elif line.startswith(ADMIN_LISTENING):
                self.admin_target = line.split()[-1]
            elif line.startswith(LISTENING):
                self.target = line.split()[-1]
                return
            else:
                self.stdout_lines.append(line)
        code = self.proc.wait()
        for t in self._threads:
            t.join(timeout=5)
        raise RuntimeError(f"server did not start: {self.args[0]} exited ({code}) before listening: {self.log[-3000:]}")

    def wait_serving(self, timeout: float = 120.0) -> None:
        """Blocks until health says SERVING (see :func:`~gordon_client.client.wait_for_serving`)."""
        wait_for_serving(self.target, timeout=timeout)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def log(self) -> str:
        """The stderr collected so far (empty unless ``stderr=subprocess.PIPE``)."""
        return "".join(self.stderr_lines)

    def poll(self) -> int | None:
        return self.proc.poll()

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM and wait up to ``timeout`` s (the server drains and exits 0), then SIGKILL.
        Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for t in self._threads:
            t.join(timeout=5)
        assert self.proc.returncode is not None
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()


def launch_server(
    binary: StrPath,
    models_dir: StrPath,
    *extra: StrPath,
    listen: str = "127.0.0.1:0",
    metrics_listen: str | None = "127.0.0.1:0",
    admin_listen: str | None = None,
    **kwargs: Any,
) -> ServerProcess:
    """``gordon serve`` (:func:`serve_args`) as a :class:`ServerProcess` (``kwargs`` go to it),
    ready to use as a context manager that stops it."""
    args = serve_args(binary, models_dir, *extra, listen=listen, metrics_listen=metrics_listen, admin_listen=admin_listen)
    return ServerProcess(args, **kwargs)


__all__ = ["ADMIN_LISTENING", "LISTENING", "METRICS_LISTENING", "ServerProcess", "launch_server", "serve_args"]
