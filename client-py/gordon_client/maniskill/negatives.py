"""Scripted negative episodes (failures of known kinds) for measuring reward quality.

    python -m gordon_client.maniskill.negatives --env StackCube-v1 \\
        --kinds wrong_order,misplaced,lift_hold,arm_only,interrupted --episodes 8 --seed 500000 --out neg/stackcube

Every episode is recorded live, frame by frame, by :class:`~.collect.DemoRecorder` (the
same boxes, stage predicates and ``success`` as the demos of :mod:`.collect`), while the
arm is driven by ManiSkill's own mplib planner (``PandaArmMotionPlanningSolver``, screw
motions; grasp poses from the object's oriented box as the task solutions compute them).
Kinds:

- ``wrong_order``: the right objects in the wrong arrangement (StackCube: cubeB stacked on
  cubeA; StackPyramid: cubeC on cubeA alone, or cubeA on cubeC).
- ``misplaced``: the manipulated object put down off its target (StackCube: cubeA on the
  table ~10 cm beside cubeB; StackPyramid: cubeC ~10 cm beside cubeB; PickCube: back on the
  table ~10 cm from where it was, away from the goal; PushCube: pushed a third of the way to
  the goal; PegInsertionSide / PlugCharger: carried, aligned, to ~8 cm beside the
  pre-insertion pose and held).
- ``lift_hold``: the object grasped, lifted (10 cm; PickCube / PushCube 5 cm) and held.
- ``arm_only``: the arm visits several random reachable TCP poses (>= 12 cm above the table,
  straight-line TCP motions), touching nothing (checked: no object moves more than 1 mm).
- ``interrupted``: the task's solution stopped at 30–85 % and held (:func:`.collect.interrupted`).
- ``wrong_goal`` (tasks with a goal marker): the object brought to ~12 cm from it (PickCube:
  carried in the air to a point 12 cm from ``goal_site``; PushCube: pushed to a point 12 cm
  from the goal region's centre, off to a side (90–150° from the push direction), outside
  its 10 cm radius). An episode whose path passes through the goal is dropped.
- ``hover`` (tasks whose success rests the object on a place: StackCube on cubeB, PushCube
  on the goal disc): the object grasped, carried over that place and held 1–3 cm above
  where it would rest (:data:`HOVER_RANGE`). What a policy paid for the goal's look but not
  its physics learns: SAC on PushCube held the cube 0.8–2.4 cm above the disc.
- ``near_miss``: the object brought just outside where success needs it (:data:`NEAR_MISS`):
  PushCube: pushed straight at the goal's centre, stopping 1.5–4 cm outside the disc;
  StackCube: cubeA put down on the table 1–3 cm from cubeB; PickCube: carried to 4–6 cm
  from the goal (success: within 2.5 cm). Where a goal classifier's boundary is vague, SAC
  stops there (PushCube: just outside the disc's near edge).
- ``beside`` (tasks whose success rests the object on another one: StackCube): the object
  grasped and held level with where success rests it, beside the target, its side
  0.5–2.5 cm from the target's (:data:`BESIDE_GAP`). Where SAC's last StackCube
  subpolicy held cubeA, paid by both goal classifiers.

Episode ``i`` of a kind uses seed ``seed + i`` and has id ``<kind>-<seed:06d>``. Every
episode is padded, holding the last action (the arm still), to ``--length`` frames (default:
the mean length of the task's successful solution demos, :data:`DEMO_LENGTHS`; ``auto``
measures it). An episode is dropped (and counted) when planning fails, when it does not end
as its kind says (e.g. wrong_order without cubeB on cubeA; arm_only moving an object by
more than 1 mm), or when it ends in the simulator's success. Writes ``OUT/<kind>.jsonl``
(the trainer's format) and ``OUT/negatives.json`` (a summary).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from tqdm import tqdm

from ..collect import write_jsonl
from .collect import DemoRecorder, attempt, interrupted, make_demo_env, solutions
from .scene import SceneExtractor
from .solutions import MAX_PLAN_STEPS

KINDS = ("wrong_order", "misplaced", "lift_hold", "arm_only", "interrupted", "wrong_goal", "hover", "near_miss", "beside")

#: Mean frames of a successful solution demo (reset frame included), measured with
#: collect.py's recorder over seeds 500000–500002 (``--length auto`` measures again).
DEMO_LENGTHS = {
    "StackCube-v1": 117,
    "PickCube-v1": 88,
    "PushCube-v1": 79,
    "StackPyramid-v1": 190,
    "PegInsertionSide-v1": 160,
    "PlugCharger-v1": 157,
}

FINGER_LENGTH = 0.025
#: Seeds for ``--length auto`` (apart from any episode's).
MEASURE_SEED = 3_000_000


class Recorder(DemoRecorder):
    """collect.py's recorder, but a reset that rebuilds the scene (PegInsertionSide-v1
    reconfigures on every reset: new peg and box actors) also rebuilds the extractor, which
    would otherwise keep reading the first episode's (removed) bodies: their boxes never move."""

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        if bool(_np(info.get("reconfigure", False)).any()):
            self.extractor = SceneExtractor(self.env)
        self.frames, self.states = [], []
        self._record(info)
        # The reset's info also has a boolean "reconfigure", which is no stage.
        self.frames[0]["stages"].pop("reconfigure", None)
        return obs, info


def make_recorder(env_id: str) -> Recorder:
    return Recorder(make_demo_env(env_id).env)


class Skip(Exception):
    """This episode could not be made (no plan, or it did not end as its kind says)."""


@dataclass
class Task:
    #: The object the task's solution manipulates, and what it goes onto/into (attributes).
    mover: str
    target: str | None = None
    #: wrong_order arrangements: (top, bottom) pairs, one per episode in turn.
    wrong_order: list[tuple[str, str]] = field(default_factory=list)
    #: The goal marker (a visual-only actor), for wrong_goal.
    goal: str | None = None
    lift: float = 0.10
    #: How misplaced/wrong_goal move the object: "table" (put down beside the target),
    #: "push" (PushCube), "air" (PickCube), "insert" (brought beside the insertion pose).
    style: str = "table"
    #: Where ``hover`` holds the object: "target" (on top of ``target``), "goal" (the goal
    #: marker on the table); None: the task's success does not rest it on one place.
    hover: str | None = None


TASK_SPECS = {
    "StackCube-v1": Task("cubeA", "cubeB", [("cubeB", "cubeA")], hover="target"),
    "StackPyramid-v1": Task("cubeC", "cubeB", [("cubeC", "cubeA"), ("cubeA", "cubeC")]),
    "PickCube-v1": Task("cube", goal="goal_site", lift=0.05, style="air"),
    "PushCube-v1": Task("obj", goal="goal_region", lift=0.05, style="push", hover="goal"),
    "PegInsertionSide-v1": Task("peg", "box_with_hole", style="insert"),
    "PlugCharger-v1": Task("charger", "receptacle", lift=0.05, style="insert"),
}


def kind_applies(env_id: str, kind: str) -> str:
    """Why ``kind`` makes no sense for ``env_id`` ("" when it does)."""
    spec = TASK_SPECS.get(env_id)
    if spec is None:
        return f"no scripted negatives for {env_id}"
    if kind == "wrong_order" and not spec.wrong_order:
        return "the task has no order or roles among its objects"
    if kind == "wrong_goal" and spec.goal is None:
        return "the task has no goal marker"
    if kind == "near_miss" and spec.style not in NEAR_MISS:
        return "an insertion's near miss is the aligned, uninserted pose: interrupted covers it"
    if kind == "hover" and spec.hover is None:
        return "the task's success does not rest the object on one place"
    if kind == "beside" and spec.hover != "target":
        return "the task's success does not rest the object on another one"
    if kind == "interrupted" and env_id not in solutions():
        return "no motion-planning solution to interrupt"
    return ""


def _np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


class Script:
    """Drives one episode with ManiSkill's Panda motion planner (screw motions)."""

    def __init__(self, env: DemoRecorder, seed: int, *, vel: float = 0.9) -> None:
        from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

        env.reset(seed=seed)
        self.env = env
        self.u = cast(Any, env.unwrapped)  # ManiSkill3 env (untyped)
        self.rng = np.random.default_rng(seed)
        self.planner = PandaArmMotionPlanningSolver(
            env,
            debug=False,
            vis=False,
            base_pose=self.u.agent.robot.pose,
            visualize_target_grasp_pose=False,
            print_env_info=False,
            joint_vel_limits=vel,
            joint_acc_limits=vel,
        )
        #: Every actor's position at the reset, by scene name and by env attribute.
        self.start = {n: _np(a.pose.p) for n, a in self.u.scene.actors.items()}
        for attr in ("cube", "obj", "cubeA", "cubeB", "cubeC", "peg", "box_with_hole", "charger", "receptacle"):
            if hasattr(self.u, attr):
                self.start[attr] = self.pos(attr)

    def actor(self, name: str) -> Any:
        return getattr(self.u, name)

    def pos(self, name: str) -> np.ndarray:
        return _np(self.actor(name).pose.p)

    def grasped(self, name: str) -> bool:
        return bool(_np(self.u.agent.is_grasping(self.actor(name)))[0])

    def tcp(self) -> Any:
        return self.u.agent.tcp.pose.sp

    def move(self, pose: Any, what: str, *, dry_run: bool = False) -> Any:
        """A screw motion to ``pose``; ``dry_run``: the plan (None when there is none)."""
        res = self.planner.move_to_pose_with_screw(pose, dry_run=True)
        if isinstance(res, int) or len(res["position"]) > MAX_PLAN_STEPS:
            if dry_run:
                return None
            raise Skip(f"no plan: {what}" if isinstance(res, int) else f"plan too long: {what}")
        return res if dry_run else self.planner.follow_path(res)

    def plan_chain(self, poses: list[Any]) -> list[Any] | None:
        """Screw plans through ``poses`` in turn, each from the previous one's end (dry
        run: nothing moves); None when one of them has no plan or is too long."""
        qpos = _np(self.u.agent.robot.get_qpos())
        plans = []
        for pose in poses:
            for _ in range(2):  # as the solver does: a screw plan can fail once and then succeed
                res = self.planner.planner.plan_screw(
                    np.concatenate([pose.p, pose.q]), qpos, time_step=self.u.control_timestep, use_point_cloud=False
                )
                if res["status"] == "Success":
                    break
            if res["status"] != "Success" or len(res["position"]) > MAX_PLAN_STEPS:
                return None
            plans.append(res)
            qpos = np.concatenate([res["position"][-1], qpos[len(res["position"][-1]) :]])  # full qpos: mplib pads badly
        return plans

    def shift(self, delta: np.ndarray, what: str) -> None:
        """Move the TCP by ``delta`` (world frame), orientation kept."""
        import sapien

        t = self.tcp()
        self.move(sapien.Pose(np.asarray(t.p) + delta, t.q), what)

    def grasp_pose(self, name: str) -> Any:
        """A top-down grasp of an object's oriented box (as the solutions compute it),
        trying a quarter turn either way when the first is not reachable."""
        import sapien
        from mani_skill.examples.motionplanning.base_motionplanner.utils import compute_grasp_info_by_obb, get_actor_obb
        from transforms3d.euler import euler2quat

        u = self.u
        down = np.array([0.0, 0.0, -1.0])
        hint = _np(u.agent.tcp.pose.to_transformation_matrix()).reshape(4, 4)[:3, 1]
        info = compute_grasp_info_by_obb(get_actor_obb(self.actor(name)), approaching=down, target_closing=hint, depth=FINGER_LENGTH)
        pose = u.agent.build_grasp_pose(down, info["closing"], info["center"])
        if name == "peg":  # grasp the peg towards its tail, as the task's solution does
            return pose * sapien.Pose([-max(0.05, float(_np(u.peg_half_sizes)[0]) / 2 + 0.01), 0, 0])
        if name == "charger":  # the charger's base, tilted as in the task's solution
            import trimesh

            box = trimesh.primitives.Box(extents=np.array(u._base_size) * 2, transform=u.charger_base_pose.sp.to_transformation_matrix())
            info = compute_grasp_info_by_obb(box, approaching=down, target_closing=hint, depth=FINGER_LENGTH)
            return u.agent.build_grasp_pose(down, info["closing"], info["center"]) * sapien.Pose(q=euler2quat(0, np.deg2rad(15), 0))
        for yaw in (0.0, np.pi / 2, -np.pi / 2):
            cand = pose * sapien.Pose(q=euler2quat(0, 0, yaw))
            if self.move(cand, "grasp", dry_run=True) is not None:
                return cand
        raise Skip(f"no reachable grasp of {name}")

    def pick(self, name: str) -> Any:
        import sapien

        g = self.grasp_pose(name)
        self.move(g * sapien.Pose([0, 0, -0.05]), f"reach {name}")
        self.move(g, f"grasp {name}")
        self.planner.close_gripper()
        return g

    def carry_to(self, name: str, center: np.ndarray, what: str) -> None:
        """Move the held object so that its centre is at ``center`` (TCP orientation kept)."""
        self.shift(np.asarray(center) - self.pos(name), what)

    def place(self, name: str, center: np.ndarray, what: str, *, clearance: float = 0.003) -> None:
        """Carry the held object above ``center`` at its current height, lower it to
        ``clearance`` above it and let go."""
        now = self.pos(name)
        above = np.array([center[0], center[1], max(now[2], center[2] + 0.05)])
        self.carry_to(name, above, f"{what} (over)")
        self.carry_to(name, np.array([center[0], center[1], center[2] + clearance]), f"{what} (down)")
        self.planner.open_gripper()

    def others(self, *skip: str) -> list[np.ndarray]:
        """Positions of the task's other movable objects."""
        out = []
        for name, actor in self.u.scene.actors.items():
            if name in skip or name in ("ground",) or "table" in name or "goal" in name:
                continue
            out.append(_np(actor.pose.p))
        return out

    def table_spot(self, around: np.ndarray, dist: float, mover: str, *, away: list[np.ndarray], min_away: float) -> np.ndarray:
        """A point on the table ``dist`` from ``around`` (xy), in the workspace, at least
        ``min_away`` from every point of ``away``; random direction."""
        z = self.pos(mover)[2]
        for _ in range(64):
            a = self.rng.uniform(0, 2 * np.pi)
            p = np.array([around[0] + dist * np.cos(a), around[1] + dist * np.sin(a), z])
            if abs(p[0]) > 0.2 or abs(p[1]) > 0.3:
                continue
            if all(np.linalg.norm(p[:2] - q[:2]) >= min_away for q in away):
                return p
        raise Skip("no free table spot")

    def hold_still(self, length: int) -> None:
        hold = self.env.last_action
        while hold is not None and len(self.env.frames) < length:
            self.env.step(hold)


def _named(name: str | None, what: str) -> str:
    """A task's optional actor name, where the kind needs it (getattr refuses None alike)."""
    if name is None:
        raise TypeError(f"this task has no {what} actor")
    return name


def _table_z(s: Script, name: str) -> float:
    """The object's centre height when it rests on the table (as it started)."""
    return float(s.start[name][2])


# --------------------------------------------------------------------------- kinds


def wrong_order(s: Script, spec: Task, i: int) -> None:
    top, bottom = spec.wrong_order[i % len(spec.wrong_order)]
    s.pick(top)
    s.shift(np.array([0, 0, spec.lift]), f"lift {top}")
    h = float(_np(s.u.cube_half_size)[2])
    s.place(top, s.pos(bottom) + np.array([0, 0, 2 * h]), f"stack {top} on {bottom}", clearance=0.002)


def misplaced(s: Script, spec: Task, i: int) -> None:
    m = spec.mover
    if spec.style == "push":
        goal = _np(s.actor(_named(spec.goal, "goal")).pose.p)
        start = s.pos(m)
        push(s, m, start + (goal - start) * np.array([1, 1, 0]) / 3, "push a third of the way")
        return
    if spec.style == "insert":
        insert_beside(s, spec)
        return
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    if spec.style == "air":  # PickCube: back on the table, ~10 cm from where it was, off the goal
        goal = _np(s.actor(_named(spec.goal, "goal")).pose.p)
        spot = s.table_spot(s.start[m], 0.10, m, away=[goal], min_away=0.08)
    else:
        spot = s.table_spot(s.pos(_named(spec.target, "target")), 0.10, m, away=[*s.others(m), s.start[m]], min_away=0.07)
    spot[2] = _table_z(s, m)
    s.place(m, spot, f"put {m} down")


def lift_hold(s: Script, spec: Task, i: int) -> None:
    s.pick(spec.mover)
    s.shift(np.array([0, 0, spec.lift]), f"lift {spec.mover}")


def arm_only(s: Script, spec: Task, i: int, length: int) -> None:
    """Random TCP poses at least 12 cm above the table, reached by screw motions (the TCP
    moves in straight lines, so it never comes near the objects); the gripper opens or
    closes at random on the way. (mplib's point-cloud obstacles are not used: with this
    robot's base off the origin they block every plan from some start poses.)"""
    import sapien
    from transforms3d.euler import euler2quat

    q0 = s.tcp().q
    visited = 0
    for _ in range(30):
        if visited >= 5 or len(s.env.frames) >= 0.8 * length:
            break
        p = np.array([s.rng.uniform(-0.2, 0.15), s.rng.uniform(-0.25, 0.25), s.rng.uniform(0.12, 0.35)])
        pose = sapien.Pose(p, euler2quat(0, 0, s.rng.uniform(-np.pi / 2, np.pi / 2)))
        pose = sapien.Pose(p, (pose * sapien.Pose(q=q0)).q)
        res = s.move(pose, "arm pose", dry_run=True)
        if res is None or len(res["position"]) + len(s.env.frames) > 1.1 * length:
            continue
        s.planner.follow_path(res)
        visited += 1
        if s.rng.random() < 0.4:
            (s.planner.close_gripper if s.planner.gripper_state == s.planner.OPEN else s.planner.open_gripper)()
    if visited == 0:
        raise Skip("no reachable arm pose")


#: How close (m) a ``wrong_goal`` carry may pass the goal: twice PickCube's 2.5 cm success
#: radius, so that the episode never passes through the goal on its way to the wrong point.
WRONG_GOAL_CLEARANCE = 0.05


def _segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``x`` to the segment ``a``–``b``."""
    ab = b - a
    t = float(np.clip(np.dot(x - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(x - (a + t * ab)))


def wrong_goal(s: Script, spec: Task, i: int) -> None:

    m = spec.mover
    goal = _np(s.actor(_named(spec.goal, "goal")).pose.p)
    if spec.style == "push":  # to 12 cm from the goal region's centre (radius 10 cm), off to a side
        for _ in range(16):
            a = s.rng.choice([-1.0, 1.0]) * s.rng.uniform(np.deg2rad(90), np.deg2rad(150))
            plans = push_plans(s, m, goal + 0.12 * np.array([np.cos(a), np.sin(a), 0.0]))
            if plans is not None:
                break
        else:
            raise Skip("no push to 12 cm beside the goal")
        s.planner.close_gripper()
        for plan in plans:
            s.planner.follow_path(plan)
        return
    _carry_near(s, spec, 0.12, clearance=WRONG_GOAL_CLEARANCE)


def _carry_near(s: Script, spec: Task, dist: float, *, clearance: float) -> None:
    """Grasp, lift, and carry the object straight to a random point ``dist`` from the goal
    (in the air, in the workspace) whose straight carry passes no nearer the goal than
    ``clearance``."""
    import sapien

    m = spec.mover
    goal = _np(s.actor(_named(spec.goal, "goal")).pose.p)
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    h = _table_z(s, m)
    for _ in range(64):
        d = s.rng.normal(size=3)
        p = goal + dist * d / np.linalg.norm(d)
        if p[2] < h + 0.03 or abs(p[0]) > 0.2 or abs(p[1]) > 0.3:
            continue
        if _segment_distance(goal, s.pos(m), p) < clearance:
            continue  # the straight carry would pass through the goal
        t = s.tcp()
        plan = s.move(sapien.Pose(np.asarray(t.p) + p - s.pos(m), t.q), "carry beside the goal", dry_run=True)
        if plan is not None:
            s.planner.follow_path(plan)
            return
    raise Skip(f"no reachable point {dist:.3f} m from the goal")


#: How far above its resting place (m) ``hover`` holds the object: from above the success
#: tolerance of the table tasks (PushCube: within 5 mm of the table) to 3 cm.
HOVER_RANGE = (0.01, 0.03)
#: How far (m) from the place's centre ``hover`` holds the object, horizontally.
HOVER_OFFSET = {"target": 0.005, "goal": 0.05}
#: Longest straight carry (m) in one plan.
HOVER_LEG = 0.08


def _rest_place(s: Script, spec: Task) -> np.ndarray:
    """Where the task's success rests the object's centre (the middle of that place)."""
    m = spec.mover
    if spec.hover == "target":
        h = float(_np(s.u.cube_half_size)[2])
        return s.pos(_named(spec.target, "target")) + np.array([0.0, 0.0, 2 * h])
    goal = _np(s.actor(_named(spec.goal, "goal")).pose.p)
    return np.array([goal[0], goal[1], _table_z(s, m)])


def _carry_and_hold(s: Script, m: str, at: np.ndarray, where: str) -> None:
    """Carry the lifted ``m`` in short legs to 3 cm over ``at``, then hold it at ``at``."""
    over = np.array([at[0], at[1], max(s.pos(m)[2], at[2] + 0.03)])
    start = s.pos(m)
    legs = max(1, int(np.ceil(np.linalg.norm(over - start) / HOVER_LEG)))
    for k in range(1, legs + 1):  # short screw motions: one long one exceeds MAX_PLAN_STEPS
        s.carry_to(m, start + (over - start) * k / legs, f"carry {m} ({where})")
    s.carry_to(m, at, f"hold {m} {where}")


def _robot_side(s: Script, dist: tuple[float, float]) -> np.ndarray:
    """A horizontal offset on the robot's side, its length drawn from ``dist`` (PushCube's
    goal lies up to 0.3 m out, at the edge of a top-down grasp's reach)."""
    a, r = s.rng.uniform(np.pi / 2, 3 * np.pi / 2), s.rng.uniform(*dist)
    return np.array([r * np.cos(a), r * np.sin(a), 0.0])


def hover(s: Script, spec: Task, i: int) -> None:
    m = spec.mover
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    place = _rest_place(s, spec)
    offset = _robot_side(s, (0.0, HOVER_OFFSET[cast(str, spec.hover)]))
    _carry_and_hold(s, m, place + offset + np.array([0, 0, s.rng.uniform(*HOVER_RANGE)]), "above its place")


#: ``beside`` (tasks that rest the object on another one): the gap (m) between the held
#: object's side and the target's, and the held centre's height relative to where success
#: rests it. SAC's last StackCube subpolicy held cubeA there (4–6.4 cm from cubeB's centre,
#: level with its top) and both goal classifiers paid it (BENCHMARKS, the StackCube chain).
BESIDE_GAP = (0.005, 0.025)
BESIDE_HEIGHT = (-0.01, 0.005)


def beside(s: Script, spec: Task, i: int) -> None:
    m, w = spec.mover, 2 * float(_np(s.u.cube_half_size)[0])
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    offset = _robot_side(s, (w + BESIDE_GAP[0], w + BESIDE_GAP[1])) + np.array([0, 0, s.rng.uniform(*BESIDE_HEIGHT)])
    _carry_and_hold(s, m, _rest_place(s, spec) + offset, f"beside {spec.target}")


#: ``near_miss`` per task style: how far outside the success region the object ends (m):
#: PushCube beyond the 10 cm disc's edge, StackCube the gap between the cubes' faces,
#: PickCube beyond the 2.5 cm success radius (centre distances 4–6 cm).
NEAR_MISS = {"push": (0.015, 0.04), "table": (0.01, 0.03), "air": (0.015, 0.035)}
#: PushCube's goal radius and PickCube's success radius (ManiSkill3's values).
PUSH_RADIUS, PICK_RADIUS = 0.1, 0.025


def near_miss(s: Script, spec: Task, i: int) -> None:
    m = spec.mover
    lo, hi = NEAR_MISS[spec.style]
    if spec.style == "push":  # straight at the centre, stopping short of the disc
        goal, start = _np(s.actor(_named(spec.goal, "goal")).pose.p), s.pos(m)
        u = (goal - start) * np.array([1, 1, 0])
        u /= np.linalg.norm(u)
        push(s, m, goal - (PUSH_RADIUS + s.rng.uniform(lo, hi)) * u, "push to short of the disc")
        return
    if spec.style == "air":
        _carry_near(s, spec, PICK_RADIUS + s.rng.uniform(lo, hi), clearance=PICK_RADIUS + 0.005)
        return
    target = s.pos(_named(spec.target, "target"))
    h = float(_np(s.u.cube_half_size)[2])
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    spot = s.table_spot(target, 2 * h + s.rng.uniform(lo, hi), m, away=[*s.others(m, _named(spec.target, "target"))], min_away=0.07)
    spot[2] = _table_z(s, m)
    s.place(m, spot, f"put {m} down beside {spec.target}")


def push_plans(s: Script, name: str, to: np.ndarray) -> list[Any] | None:
    """Plans that push the object (gripper closed, TCP at its centre height) along a
    straight line until its centre is at ``to`` (xy): above the start behind it, down,
    then the push."""
    import sapien
    from transforms3d.euler import euler2quat

    start = s.pos(name)
    d = np.asarray(to[:2]) - start[:2]
    dist = float(np.linalg.norm(d))
    d = np.append(d / dist, 0.0)
    # Face the push direction; the closed fingers are symmetric, so turn by at most 90°.
    yaw = (np.arctan2(d[1], d[0]) + np.pi / 2) % np.pi - np.pi / 2
    q = (sapien.Pose(q=euler2quat(0, 0, yaw)) * sapien.Pose(q=s.tcp().q)).q
    half = float(_np(s.u.cube_half_size)[0])
    # The closed fingers touch the cube's face when the TCP is ~half + 0.01 behind its centre.
    end = start + dist * d - (half + 0.01) * d
    for gap, up in ((0.03, 0.05), (0.05, 0.05), (0.03, 0.1), (0.05, 0.1)):  # screw plans fail now and then
        behind = start - (half + gap) * d
        plans = s.plan_chain([sapien.Pose(behind + [0, 0, up], q), sapien.Pose(behind, q), sapien.Pose(end, q)])
        if plans is not None:
            return plans
    return None


def push(s: Script, name: str, to: np.ndarray, what: str) -> None:
    plans = push_plans(s, name, to)
    if plans is None:
        raise Skip(f"no plan: {what}")
    s.planner.close_gripper()
    for plan in plans:
        s.planner.follow_path(plan)


def insert_beside(s: Script, spec: Task) -> None:
    """Grasp, lift, then bring the object, aligned as for insertion, to 8 cm beside the
    pre-insertion pose (sideways of the hole / receptacle) and hold it there."""
    import sapien

    m = spec.mover
    s.pick(m)
    s.shift(np.array([0, 0, spec.lift]), f"lift {m}")
    u = s.u
    goal = u.goal_pose.sp
    obj, tcp = s.actor(m).pose.sp, s.tcp()
    back = -0.01 - float(_np(u.peg_half_sizes)[0]) if m == "peg" else -0.05
    pre = goal * sapien.Pose([back, 0, 0]) * obj.inv() * tcp
    side = 0.08 if s.rng.random() < 0.5 else -0.08
    s.move(sapien.Pose(np.asarray(pre.p) + [0, side, 0], pre.q), "beside the insertion pose")


# --------------------------------------------------------------------------- checks


def _moved(frames: list[dict], ids: set[str]) -> float:
    first = {o["id"]: np.asarray(o["center"]) for o in frames[0]["objects"] if o["id"] in ids}
    worst = 0.0
    for fr in frames:
        for o in fr["objects"]:
            if o["id"] in first:
                worst = max(worst, float(np.linalg.norm(np.asarray(o["center"]) - first[o["id"]])))
    return worst


def check(s: Script, spec: Task, kind: str, i: int) -> str:
    """Why the episode does not end as its kind says ("" when it does)."""
    u, frames = s.u, s.env.frames
    if kind == "wrong_order":
        top, bottom = spec.wrong_order[i % len(spec.wrong_order)]
        off = s.pos(top) - s.pos(bottom)
        h = float(_np(u.cube_half_size)[2])
        if np.linalg.norm(off[:2]) > 0.02 or abs(off[2] - 2 * h) > 0.005:
            return f"{top} did not end on {bottom}"
    elif kind == "lift_hold":
        grasped = s.grasped(spec.mover)
        if not grasped:
            return f"{spec.mover} not grasped at the end"
        if s.pos(spec.mover)[2] - s.start[spec.mover][2] < 0.6 * spec.lift:
            return f"{spec.mover} not lifted"
    elif kind == "arm_only":
        ids = {n for n in u.scene.actors if n != "ground" and "table" not in n and "goal" not in n}
        if _moved(frames, ids) > 1e-3:
            return "an object moved more than 1 mm"
    elif kind == "misplaced" and spec.style in ("table", "air"):
        if s.grasped(spec.mover):
            return f"{spec.mover} still grasped"
        if abs(s.pos(spec.mover)[2] - s.start[spec.mover][2]) > 0.01:
            return f"{spec.mover} not on the table"
        if np.linalg.norm(s.pos(spec.mover) - s.start[spec.mover]) < 0.05:
            return f"{spec.mover} put down where it was"
    elif kind in ("misplaced", "wrong_goal") and spec.style == "push":
        if np.linalg.norm(s.pos(spec.mover)[:2] - s.start[spec.mover][:2]) < 0.03:
            return "the cube was hardly pushed"
    elif kind == "near_miss":
        if any(fr["success"] for fr in frames):
            return "passed through the goal"
        lo, hi = NEAR_MISS[spec.style]
        if spec.style == "table":
            gap = float(np.linalg.norm((s.pos(spec.mover) - s.pos(_named(spec.target, "target")))[:2])) - 2 * float(
                _np(u.cube_half_size)[0]
            )
            if s.grasped(spec.mover) or abs(s.pos(spec.mover)[2] - s.start[spec.mover][2]) > 0.01:
                return f"{spec.mover} not put down on the table"
        else:
            radius = PUSH_RADIUS if spec.style == "push" else PICK_RADIUS
            off = s.pos(spec.mover) - _np(s.actor(_named(spec.goal, "goal")).pose.p)
            gap = float(np.linalg.norm(off[:2] if spec.style == "push" else off)) - radius
        if not lo - 0.008 <= gap <= hi + 0.008:
            return f"{spec.mover} ended {gap:.3f} m outside"
    elif kind == "hover":
        if not s.grasped(spec.mover):
            return f"{spec.mover} not grasped at the end"
        off = s.pos(spec.mover) - _rest_place(s, spec)
        if np.linalg.norm(off[:2]) > HOVER_OFFSET[cast(str, spec.hover)] + 0.01:
            return f"{spec.mover} {np.linalg.norm(off[:2]):.3f} m off its place"
        if not HOVER_RANGE[0] - 0.003 <= off[2] <= HOVER_RANGE[1] + 0.005:
            return f"{spec.mover} {off[2]:.3f} m above its place"
    elif kind == "beside":
        if not s.grasped(spec.mover):
            return f"{spec.mover} not grasped at the end"
        off = s.pos(spec.mover) - _rest_place(s, spec)
        gap = float(np.linalg.norm(off[:2])) - 2 * float(_np(u.cube_half_size)[0])
        if not BESIDE_GAP[0] - 0.005 <= gap <= BESIDE_GAP[1] + 0.008:
            return f"{spec.mover} {gap:.3f} m from {spec.target}'s side"
        if not BESIDE_HEIGHT[0] - 0.005 <= off[2] <= BESIDE_HEIGHT[1] + 0.005:
            return f"{spec.mover} {off[2]:.3f} m above where it would rest"
    elif kind == "wrong_goal":
        if any(fr["success"] or fr["stages"].get("is_obj_placed") for fr in frames):
            return "passed through the goal"
        dist = float(np.linalg.norm(s.pos(spec.mover) - _np(s.actor(_named(spec.goal, "goal")).pose.p)))
        if not 0.09 <= dist <= 0.15:
            return f"{spec.mover} ended {dist:.3f} m from the goal"
    return ""


# --------------------------------------------------------------------------- driver


def measure_length(env: DemoRecorder, env_id: str, tries: int = 3) -> int:
    sol = solutions()[env_id]
    lens = []
    for k in range(tries):
        ok, _ = attempt(env, sol, MEASURE_SEED + k, "measure")
        if ok:
            lens.append(len(env.frames))
    return int(np.mean(lens)) if lens else DEMO_LENGTHS.get(env_id, 100)


def episode(env: DemoRecorder, env_id: str, kind: str, seed: int, i: int, length: int) -> list[dict]:
    """One negative episode's frames; raises :class:`Skip` with the reason."""
    spec = TASK_SPECS[env_id]
    env.episode_id = f"{kind}-{seed:06d}"
    if kind == "interrupted":
        if not interrupted(env, solutions()[env_id], seed, env.episode_id, length, np.random.default_rng(seed)):
            raise Skip("success" if env.frames else "no frames")
        return env.frames
    with contextlib.redirect_stdout(io.StringIO()):
        s = Script(env, seed, vel=0.75 if env_id == "PegInsertionSide-v1" else 0.9)
        fn: Callable[..., None] = {
            "wrong_order": wrong_order,
            "misplaced": misplaced,
            "lift_hold": lift_hold,
            "wrong_goal": wrong_goal,
            "hover": hover,
            "near_miss": near_miss,
            "beside": beside,
        }.get(kind, arm_only)
        try:
            fn(s, spec, i, length) if kind == "arm_only" else fn(s, spec, i)
        except Skip:
            raise
        except Exception as e:  # a planner/IK error is an episode that could not be made
            raise Skip(f"{type(e).__name__}: {e}") from e
        s.hold_still(length)
    why = check(s, spec, kind, i)
    if why:
        raise Skip(f"check: {why}")
    if env.frames[-1]["success"]:
        raise Skip("success")
    return env.frames


def generate(
    env_id: str, kinds: list[str], episodes: int, seed: int, out: pathlib.Path, *, length: int | None = None, progress: bool = True
) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    env = make_recorder(env_id)
    t0 = time.perf_counter()
    if length is None:
        with contextlib.redirect_stdout(io.StringIO()):
            length = measure_length(env, env_id)
    summary: dict[str, Any] = {"env": env_id, "seed": seed, "episodes_per_kind": episodes, "length": length, "kinds": {}}
    earlier = _earlier_summary(out / "negatives.json", summary)
    summary["kinds"] = {k: v for k, v in earlier.get("kinds", {}).items() if k not in kinds}
    for kind in kinds:
        why = kind_applies(env_id, kind)
        if why:
            print(f"{env_id}: skipping kind {kind}: {why}", file=sys.stderr)
            summary["kinds"][kind] = {"skipped_kind": why}
            continue
        made: list[list[dict]] = []
        skipped: dict[str, int] = {}
        succeeded = 0
        tk = time.perf_counter()
        bar = tqdm(range(episodes), desc=f"{env_id} {kind}", disable=not progress)
        for i in bar:
            try:
                made.append(episode(env, env_id, kind, seed + i, i, length))
            except Skip as e:
                reason = str(e)
                if reason == "success":
                    succeeded += 1
                else:
                    skipped[reason] = skipped.get(reason, 0) + 1
            bar.set_postfix(made=len(made), dropped=i + 1 - len(made))
        write_jsonl(out / f"{kind}.jsonl", made)
        summary["kinds"][kind] = {
            "episodes": len(made),
            "frames": sum(map(len, made)),
            "skipped": skipped,
            "succeeded_dropped": succeeded,
            "seconds": round(time.perf_counter() - tk, 1),
        }
        if skipped or succeeded:
            print(f"{env_id} {kind}: {len(made)}/{episodes} made; dropped: {skipped}, succeeded {succeeded}", file=sys.stderr)
    env.close()
    summary["seconds"] = round(time.perf_counter() - t0 + earlier.get("seconds", 0.0), 1)
    summary["out"] = str(out)
    (out / "negatives.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _earlier_summary(path: pathlib.Path, now: dict[str, Any]) -> dict[str, Any]:
    """The summary of an earlier run into the same directory, when it used the same env,
    seed, episodes and length (its other kinds are kept: kinds can be added later); {}
    otherwise."""
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    same = all(old.get(k) == now[k] for k in ("env", "seed", "episodes_per_kind", "length"))
    return old if same else {}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.negatives", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(TASK_SPECS))
    p.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, from {','.join(KINDS)} (default all)")
    p.add_argument("--episodes", type=int, default=8, help="attempts per kind")
    p.add_argument("--seed", type=int, default=500_000, help="episode i uses seed + i")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--length", default=None, help="frames per episode (default: the task's demo length; 'auto': measure it)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        p.error(f"--kinds: unknown {bad}; choose from {','.join(KINDS)}")
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if a.length is None:
        length: int | None = DEMO_LENGTHS[a.env]
    elif a.length == "auto":
        length = None
    else:
        length = int(a.length)
    summary = generate(a.env, kinds, a.episodes, a.seed, a.out, length=length, progress=not a.no_progress)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
