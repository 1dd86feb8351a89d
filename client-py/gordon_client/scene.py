"""Scene extraction: the detected objects of a frame, in the dataset's object format."""

from __future__ import annotations

from typing import Any

SceneObjects = list[dict[str, Any]]


def info_scene(info: dict[str, Any]) -> SceneObjects:
    """Envs that publish their scene in ``info["scene"]`` (the stub envs do, every step)."""
    try:
        return info["scene"]
    except KeyError:
        raise KeyError("info has no 'scene': pass scene_fn= to extract the objects of this env") from None
