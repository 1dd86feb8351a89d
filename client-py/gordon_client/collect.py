"""Deprecated location of the stub demo collector: ``python -m gordon_client.collect`` runs
:mod:`gordon_client.stub.collect` (also the ``gordon-collect`` command)."""

from __future__ import annotations

import sys

from .stub.collect import *  # noqa: F403
from .stub.collect import FAILURE_SEED_OFFSET, collect, main, write_jsonl  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
