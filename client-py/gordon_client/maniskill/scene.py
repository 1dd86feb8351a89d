"""Scene extraction from ManiSkill3 envs: every task actor's and robot link's world-frame
axis-aligned box, with class, robot flag and a stable id, in the dataset's object format.

Two ways to get a box, with the same result for unrotated bodies:
- ``tight`` (CPU sim): ``compute_global_aabb_tight()`` on each body's physx component, the
  exact AABB of its collision geometry at the current pose (~3 µs a body).
- ``posed`` (GPU sim, where per-entity poses are not synced to the host): each body's
  local box is computed once from its shapes, then moved with the batched poses
  (``(num_envs, 7)`` tensors) that ManiSkill keeps on the device. It is the AABB of the
  rotated local box, so it can be looser than ``tight``.

With ``orientation=True`` each task body (not the robot's links) instead gets its own box,
posed: the local box moved by the body's pose (centre ``p + R·c_local``, half extents
``h_local``, the box's own half sizes) and ``"orientation"``, the pose's unit quaternion
``[w, x, y, z]`` (SAPIEN's order), as a pose estimator would report it. Robot links stay
world AABBs without an orientation.

Visual-only bodies (goal markers) have no collision shapes: their box comes from their
render shapes. The ground is left out (it is infinite); the table is kept.

Classes name what a detector that sees shape and colour would report: the actor's name
without its instance suffix (``cubeA`` → ``cube``) and the colour name of its render
material (``cube_red``, ``cube_green``, ``goal_site_green``), so that StackCube's two cubes,
or StackPyramid's three, are different classes; ``classes="name"`` drops the colour.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..scene import SceneBoxes, SceneLayout, SceneObjects

#: Actors that are not objects of the task.
EXCLUDED_ACTORS = frozenset({"ground"})

_SUFFIX = re.compile(r"(_\d+|[A-Z]|\d+)+$")


def actor_class(name: str) -> str:
    """``cubeA`` → ``cube``, ``peg_0`` → ``peg``, ``box_with_hole_0`` → ``box_with_hole``,
    ``table-workspace`` → ``table``: the name without its instance suffix."""
    base = name.split("-")[0]
    stripped = _SUFFIX.sub("", base)
    return (stripped or base).lower()


#: Hue bins (degrees, upper bounds) and their colour names.
_HUES = (
    (15, "red"),
    (45, "orange"),
    (70, "yellow"),
    (170, "green"),
    (200, "cyan"),
    (260, "blue"),
    (300, "purple"),
    (345, "magenta"),
    (361, "red"),
)


def colour_name(rgb: Any) -> str:
    """A colour word for an RGB(A) colour in [0, 1]: ``white``/``grey``/``black`` when
    unsaturated, else the hue's name."""
    import colorsys

    r, g, b = (float(v) for v in list(rgb)[:3])
    h, sat, v = colorsys.rgb_to_hsv(r, g, b)
    if sat < 0.25:
        return "white" if v > 0.85 else "grey" if v > 0.3 else "black"
    deg = h * 360.0
    return next(name for bound, name in _HUES if deg < bound)


def _materials(rb: Any) -> list[Any]:
    mats: list[Any] = []
    for shape in rb.render_shapes:
        parts = shape.parts if hasattr(shape, "parts") else [shape]
        mats.extend(getattr(p, "material", None) for p in parts)
    return [m for m in mats if m is not None]


def appearance(entity: Any) -> str | None:
    """The colour name of an entity's first untextured render material (None if it has
    none: a textured surface has no single colour)."""
    rb = _render_component(entity)
    if rb is None:
        return None
    for m in _materials(rb):
        if getattr(m, "base_color_texture", None) is None:
            return colour_name(m.base_color)
    return None


def link_class(name: str) -> str:
    """Robot links: ``panda_link3`` → ``robot_link``, ``panda_hand`` → ``robot_hand``,
    ``panda_leftfinger`` → ``robot_finger``. Hand and fingers get their own classes: they
    are what touches the objects."""
    n = name.lower()
    if "finger" in n:
        return "robot_finger"
    if "hand" in n or "gripper" in n:
        return "robot_hand"
    return "robot_link"


def as_numpy(x: Any) -> np.ndarray:
    """A torch tensor (CPU or GPU) or array-like as a numpy array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(n, 4) wxyz quaternions (SAPIEN's order) → (n, 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _pose_points(pose: Any, pts: np.ndarray) -> np.ndarray:
    """Points in a shape's frame → its body's frame (``pose`` is a sapien.Pose)."""
    r = _quat_to_matrix(np.asarray(pose.q, dtype=np.float64)[None])[0]
    return pts @ r.T + np.asarray(pose.p, dtype=np.float64)


def _corners(half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return signs * np.asarray(half, dtype=np.float64)


def _collision_points(shape: Any) -> np.ndarray | None:
    """Points whose hull bounds a physx collision shape, in the shape's frame."""
    import sapien

    px = sapien.physx
    if isinstance(shape, px.PhysxCollisionShapeBox):
        return _corners(shape.half_size)
    if isinstance(shape, px.PhysxCollisionShapeSphere):
        return _corners(np.full(3, shape.radius))
    if isinstance(shape, px.PhysxCollisionShapeCapsule | px.PhysxCollisionShapeCylinder):
        extra = shape.radius if isinstance(shape, px.PhysxCollisionShapeCapsule) else 0.0
        return _corners(np.array([shape.half_length + extra, shape.radius, shape.radius]))  # along x
    if isinstance(shape, px.PhysxCollisionShapeConvexMesh | px.PhysxCollisionShapeTriangleMesh):
        return np.asarray(shape.vertices, dtype=np.float64) * np.asarray(shape.scale, dtype=np.float64)
    return None  # planes: unbounded


def _render_points(shape: Any) -> np.ndarray | None:
    import sapien

    if isinstance(shape, sapien.render.RenderShapeTriangleMesh):
        parts = [np.asarray(p.vertices, dtype=np.float64) for p in shape.parts]
        return np.concatenate(parts) * np.asarray(shape.scale, dtype=np.float64) if parts else None
    verts = np.asarray(shape.vertices, dtype=np.float64) if hasattr(shape, "vertices") else None
    return verts if verts is not None and len(verts) else None


@dataclass
class Body:
    """One object of the scene, across the sub-scenes it exists in."""

    id: str
    cls: str
    robot: bool
    #: The ManiSkill struct (Actor or Link) whose ``.pose`` gives the batched poses.
    struct: Any
    #: Per object in ``struct._objs``: a function returning its (2, 3) world AABB (tight).
    tight: list[Any]
    #: Sub-scene index of each of ``struct._objs``.
    scene_idx: list[int]
    #: Local box (centre, half extents) in the body frame, per object; None until needed.
    local: list[tuple[np.ndarray, np.ndarray]] | None = None


def _physx_component(entity: Any) -> Any:
    import sapien

    return entity.find_component_by_type(sapien.physx.PhysxRigidBaseComponent)


def _render_component(entity: Any) -> Any:
    import sapien

    return entity.find_component_by_type(sapien.render.RenderBodyComponent)


def _local_box(points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate(points)
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, (hi - lo) / 2


class SceneExtractor:
    """Lists the bodies of a ManiSkill3 env once, then extracts every sub-env's objects per
    step: ``extract()`` → one :data:`SceneObjects` list per sub-env (``num_envs`` of them)."""

    def __init__(self, env: Any, method: str | None = None, classes: str = "appearance", orientation: bool = False) -> None:
        """``classes``: ``appearance`` (name and colour, the default) or ``name``.
        ``orientation``: task bodies as oriented boxes (their own box and pose quaternion)
        instead of world AABBs; robot links stay AABBs."""
        if classes not in ("appearance", "name"):
            raise ValueError(f"classes must be 'appearance' or 'name', not {classes!r}")
        self.classes = classes
        self.orientation = bool(orientation)
        self.env = env.unwrapped
        gpu = bool(getattr(self.env, "gpu_sim_enabled", False))
        self.method = method or ("posed" if gpu else "tight")
        if self.method not in ("tight", "posed"):
            raise ValueError(f"method must be 'tight' or 'posed', not {self.method!r}")
        if self.method == "tight" and gpu:
            raise ValueError("method 'tight' reads per-entity poses, which the GPU sim does not sync; use 'posed'")
        self.num_envs = int(getattr(self.env, "num_envs", 1))
        self.bodies = self._bodies()
        self._layouts: dict[tuple[tuple[str, ...], tuple[bool, ...]], SceneLayout] = {}

    def _bodies(self) -> list[Body]:
        bodies: list[Body] = []
        for name, actor in self.env.scene.actors.items():
            if name in EXCLUDED_ACTORS:
                continue
            tight = []
            for entity in actor._objs:
                comp = _physx_component(entity)
                if comp is not None and comp.get_collision_shapes():
                    tight.append(comp.compute_global_aabb_tight)
                else:
                    rb = _render_component(entity)
                    if rb is None:
                        raise ValueError(f"actor {name!r} has neither collision nor render shapes")
                    tight.append(rb.compute_global_aabb_tight)
            bodies.append(Body(name, self._actor_class(name, actor), False, actor, tight, self._scene_idxs(actor)))
        robot = self.env.agent.robot
        for link in robot.links:
            comps = link._objs
            if not comps or not comps[0].get_collision_shapes():
                continue  # frames such as the TCP or camera mounts
            tight = [c.compute_global_aabb_tight for c in comps]
            bodies.append(Body(link.name, link_class(link.name), True, link, tight, self._scene_idxs(link)))
        return bodies

    def _actor_class(self, name: str, actor: Any) -> str:
        cls = actor_class(name)
        colour = appearance(actor._objs[0]) if self.classes == "appearance" else None
        return f"{cls}_{colour}" if colour else cls

    def _scene_idxs(self, struct: Any) -> list[int]:
        idx = getattr(struct, "_scene_idxs", None)
        if idx is None:
            return list(range(len(struct._objs)))
        return [int(i) for i in as_numpy(idx).astype(np.int64)]

    @staticmethod
    def _local_boxes(body: Body) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for obj in body.struct._objs:
            entity = obj.entity if body.robot else obj
            comp = obj if body.robot else _physx_component(entity)
            pts: list[np.ndarray] = []
            if comp is not None:
                for shape in comp.get_collision_shapes():
                    p = _collision_points(shape)
                    if p is not None:
                        pts.append(_pose_points(shape.local_pose, p))
            if not pts:
                rb = _render_component(entity)
                for shape in rb.render_shapes if rb is not None else []:
                    p = _render_points(shape)
                    if p is not None:
                        pts.append(_pose_points(shape.local_pose, p))
            if not pts:
                raise ValueError(f"body {body.id!r} has no bounded shape")
            out.append(_local_box(pts))
        return out

    def boxes(self) -> list[dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Per sub-env: body id → (centre, half extents), world frame (with ``orientation``,
        a task body's own half extents: see :meth:`posed_boxes`)."""
        return [{bid: (c, h) for bid, (c, h, _) in boxes.items()} for boxes in self.posed_boxes()]

    def posed_boxes(self) -> list[dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]]:
        """Per sub-env: body id → (centre, half extents, orientation): a world AABB and None,
        or with ``orientation`` for a task body its own box and its pose's wxyz quaternion."""
        per_env: list[dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]] = [{} for _ in range(self.num_envs)]
        for body in self.bodies:
            own = self.orientation and not body.robot
            if self.method == "tight" and not own:
                for k, fn in enumerate(body.tight):
                    lo, hi = np.asarray(fn(), dtype=np.float64)
                    per_env[body.scene_idx[k]][body.id] = ((lo + hi) / 2, (hi - lo) / 2, None)
                continue
            if body.local is None:
                body.local = self._local_boxes(body)
            raw = as_numpy(body.struct.pose.raw_pose).astype(np.float64).reshape(-1, 7)  # (n, p xyz + q wxyz)
            rot = _quat_to_matrix(raw[:, 3:])
            for k, (c, h) in enumerate(body.local):
                r = rot[k]
                if own:
                    per_env[body.scene_idx[k]][body.id] = (raw[k, :3] + r @ c, h, raw[k, 3:])
                else:
                    per_env[body.scene_idx[k]][body.id] = (raw[k, :3] + r @ c, np.abs(r) @ h, None)
        return per_env

    def extract_boxes(self) -> list[SceneBoxes]:
        """Per sub-env: the objects' layout and boxes as arrays, in a fixed order (centres
        and half extents rounded to 1 µm, half extents at least 1e-6)."""
        kinds = {b.id: b for b in self.bodies}
        scenes = []
        for boxes in self.posed_boxes():
            ids = tuple(boxes)
            oriented = tuple(boxes[i][2] is not None for i in ids)
            layout = self._layouts.get((ids, oriented))
            if layout is None:
                layout = SceneLayout(ids, tuple(kinds[i].cls for i in ids), tuple(kinds[i].robot for i in ids), oriented, 3)
                self._layouts[(ids, oriented)] = layout
            quats = np.zeros((len(ids), 4))
            for k, i in enumerate(ids):
                if oriented[k]:
                    quats[k] = boxes[i][2]
            scenes.append(
                SceneBoxes(
                    layout,
                    np.round(np.array([boxes[i][0] for i in ids], dtype=np.float64), 6),
                    np.round(np.maximum(np.array([boxes[i][1] for i in ids], dtype=np.float64), 1e-6), 6),
                    np.round(quats, 6),
                )
            )
        return scenes

    def extract(self) -> list[SceneObjects]:
        """Per sub-env: the objects in the dataset format, in a fixed order."""
        return [b.objects() for b in self.extract_boxes()]
