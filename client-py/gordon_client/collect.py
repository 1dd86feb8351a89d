"""``python -m gordon_client.collect`` (the README's command): runs
:mod:`gordon_client.stub.collect`, where the stub demo collector lives (also the
``gordon-collect`` command). A re-export shim."""

from __future__ import annotations

import sys

from .stub.collect import *  # noqa: F403
from .stub.collect import FAILURE_SEED_OFFSET, collect, main, write_jsonl  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
