"""``python -m gordon_client.worker`` (the README's and the worker image's command): runs
:mod:`gordon_client.stub.worker`, where the stub worker lives (also the ``gordon-worker``
command). A re-export shim."""

from __future__ import annotations

import sys

from .stub.worker import *  # noqa: F403
from .stub.worker import main, run_executor  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
