"""Former location of the stub envs, now :mod:`gordon_client.stub` (a re-export shim).

Kept so ``gordon_client.envs``, ``gordon_client.envs.stub`` and ``gordon_client.envs.scripted``
imports keep working; they re-export :mod:`gordon_client.stub`, :mod:`gordon_client.stub.env`
and :mod:`gordon_client.stub.scripted`.
"""

from __future__ import annotations

from ..stub import STUB_ENVS, StubPlaceEnv, register_envs

__all__ = ["STUB_ENVS", "StubPlaceEnv", "register_envs"]
