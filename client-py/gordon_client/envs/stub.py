"""Former location, a re-export shim: see :mod:`gordon_client.stub.env`."""

from __future__ import annotations

from ..stub.env import *  # noqa: F403
from ..stub.env import StubPlaceEnv, _box  # noqa: F401
