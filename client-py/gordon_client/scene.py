"""Scene extraction: the detected objects of a frame, in the dataset's object format."""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

SceneObjects = list[dict[str, Any]]


def info_scene(info: dict[str, Any]) -> SceneObjects:
    """Envs that publish their scene in ``info["scene"]`` (the stub envs do, every step)."""
    try:
        return info["scene"]
    except KeyError:
        raise KeyError("info has no 'scene': pass scene_fn= to extract the objects of this env") from None


@dataclass(frozen=True)
class SceneLayout:
    """The objects of a scene, in order: what does not change from step to step."""

    ids: tuple[str, ...]
    classes: tuple[str, ...]
    robot: tuple[bool, ...]
    #: Objects that carry an orientation (a unit quaternion ``[w, x, y, z]``).
    oriented: tuple[bool, ...]
    #: Box dimension (2 or 3).
    dim: int

    @classmethod
    def of(cls, objects: Sequence[Mapping[str, Any]]) -> SceneLayout:
        """The layout of one scene in the dataset's object format."""
        if not objects:
            raise ValueError("a layout needs at least one object")
        return cls(
            ids=tuple(str(o["id"]) for o in objects),
            classes=tuple(str(o["class"]) for o in objects),
            robot=tuple(bool(o.get("robot", False)) for o in objects),
            oriented=tuple(bool(o.get("orientation")) for o in objects),
            dim=len(objects[0]["center"]),
        )

    @functools.cached_property
    def key(self) -> int:
        """A stable id of the layout, the same in every process (envs publish it per step
        in ``scene_boxes["layout"]`` instead of the layout itself)."""
        raw = json.dumps([self.ids, self.classes, self.robot, self.oriented, self.dim]).encode()
        return int.from_bytes(hashlib.blake2b(raw, digest_size=8).digest(), "little", signed=True)

    def matches(self, objects: Sequence[Mapping[str, Any]]) -> bool:
        return len(objects) == len(self.ids) and all(
            str(o["id"]) == i and str(o["class"]) == c and bool(o.get("robot", False)) == r and bool(o.get("orientation")) == q
            for o, i, c, r, q in zip(objects, self.ids, self.classes, self.robot, self.oriented, strict=True)
        )

    def arrays(self, objects: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(centers [M, dim], half_extents [M, dim], orientations [M, 4])`` of a scene in
        this layout (rows of objects without an orientation are unused)."""
        centers = np.array([o["center"] for o in objects], dtype=np.float32)
        halves = np.array([o["half_extents"] for o in objects], dtype=np.float32)
        quats = np.zeros((len(objects), 4), dtype=np.float32)
        for k, o in enumerate(objects):
            if self.oriented[k]:
                quats[k] = o["orientation"]
        return centers, halves, quats


@dataclass(frozen=True)
class SceneBoxes:
    """One scene as arrays in a layout: what an env can publish besides (or instead of)
    its object dicts, for :class:`~gordon_client.frames.FrameEncoder`."""

    layout: SceneLayout
    #: ``[M, dim]``, ``[M, dim]``, ``[M, 4]`` (rows of objects without an orientation unused)
    center: np.ndarray
    half_extents: np.ndarray
    orientation: np.ndarray

    def objects(self) -> SceneObjects:
        """The scene in the dataset's object format."""
        out: SceneObjects = []
        for k, (oid, cls, robot, oriented) in enumerate(
            zip(self.layout.ids, self.layout.classes, self.layout.robot, self.layout.oriented, strict=True)
        ):
            obj: dict[str, Any] = {
                "id": oid,
                "class": cls,
                "robot": robot,
                "center": self.center[k].tolist(),
                "half_extents": self.half_extents[k].tolist(),
            }
            if oriented:
                obj["orientation"] = self.orientation[k].tolist()
            out.append(obj)
        return out

    def arrays(self) -> dict[str, Any]:
        """The boxes as an info entry (a vector env stacks it to ``[N, M, ...]`` arrays)."""
        return {
            "center": self.center,
            "half_extents": self.half_extents,
            "orientation": self.orientation,
            "layout": np.int64(self.layout.key),
        }
