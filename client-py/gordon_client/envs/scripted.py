"""Former location, a re-export shim: see :mod:`gordon_client.stub.scripted`."""

from __future__ import annotations

from ..stub.scripted import *  # noqa: F403
from ..stub.scripted import _max_steps, _region_target  # noqa: F401
