"""Deprecated location of the stub worker: ``python -m gordon_client.worker`` runs
:mod:`gordon_client.stub.worker` (also the ``gordon-worker`` command)."""

from __future__ import annotations

import sys

from .stub.worker import *  # noqa: F403
from .stub.worker import main, run_executor  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
