"""Between subtasks, move the arm to the next subpolicy's start configuration by
collision-aware motion planning (mplib, as in the paper).

The target of subtask ``m`` is the mean arm configuration of its start states (the demos at
the discovered end of subtask ``m − 1``). Obstacles are the scene's non-robot boxes, as
point clouds, except the object the gripper holds (it moves with the hand). The planned
joint path is executed through the env's own controller (``pd_joint_delta_pos`` actions),
so the reward service sees every frame of it; it stops if a step ends the episode.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from .scene import actor_class, as_numpy

log = logging.getLogger(__name__)

#: pd_joint_delta_pos: one unit of action is this many radians.
DELTA_SCALE = 0.1
ARM_JOINTS = 7


def joint_delta_action(qpos: np.ndarray, arm_target: np.ndarray, gripper: float) -> np.ndarray:
    """The ``pd_joint_delta_pos`` action that moves the arm from ``qpos`` towards
    ``arm_target`` (at most one action unit per joint), with the gripper command."""
    arm = np.clip((np.asarray(arm_target)[:ARM_JOINTS] - np.asarray(qpos)[:ARM_JOINTS]) / DELTA_SCALE, -1, 1)
    return np.concatenate([arm, [gripper]]).astype(np.float32)


def _box_points(center: np.ndarray, half: np.ndarray, spacing: float = 0.02) -> np.ndarray:
    axes = [np.linspace(c - h, c + h, max(int(2 * h / spacing) + 1, 2)) for c, h in zip(center, half, strict=True)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_surface = np.isclose(np.abs(g - center), half).any(1)
    return g[on_surface]


class MotionPlannedReposition:
    """A ``SequentialExecutor`` reposition hook: ``hook(env, env_index, next_subtask)``."""

    def __init__(self, targets: dict[int, np.ndarray], *, max_steps: int = 150, tolerance: float = 0.02) -> None:
        self.targets = {int(k): np.asarray(v, dtype=np.float64)[:ARM_JOINTS] for k, v in targets.items()}
        self.max_steps = max_steps
        self.tolerance = tolerance
        self._planner: Any = None
        #: (subtask, planned, executed steps) per call, for reports.
        self.log: list[tuple[int, bool, int]] = []

    def _setup(self, u: Any) -> Any:
        import mplib

        if self._planner is None:
            robot = u.agent.robot
            planner = mplib.Planner(
                urdf=u.agent.urdf_path,
                srdf=u.agent.urdf_path.replace(".urdf", ".srdf"),
                user_link_names=[link.get_name() for link in robot.get_links()],
                user_joint_names=[j.get_name() for j in robot.get_active_joints()],
                move_group="panda_hand_tcp",
            )
            planner.set_base_pose(as_numpy(robot.pose.raw_pose).reshape(-1)[:7])
            self._planner = planner
        return self._planner

    def _obstacles(self, u: Any, scene: list[dict[str, Any]]) -> np.ndarray:
        tcp = u.agent.tcp.pose.p.cpu().numpy().reshape(-1)
        base = u.agent.robot.pose.p.cpu().numpy().reshape(-1)
        pts = []
        for o in scene:
            if o["robot"]:
                continue
            c, h = np.asarray(o["center"]), np.asarray(o["half_extents"])
            if np.all(np.abs(tcp - c) <= h + 0.02):  # held (or touched) by the gripper
                continue
            if actor_class(o["id"]) == "table":  # only its top matters, and not under the robot's base
                top = _box_points(np.array([c[0], c[1], c[2] + h[2] - 0.005]), np.array([min(h[0], 0.6), min(h[1], 0.6), 0.005]), 0.05)
                pts.append(top[np.linalg.norm(top[:, :2] - base[:2], axis=1) > 0.25])
                continue
            pts.append(_box_points(c, h))
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def __call__(self, env: Any, env_index: int, subtask: int) -> Any:
        """Returns the move's last step, ``(obs, reward, terminated, truncated, info)``
        (None when nothing moved)."""
        target = self.targets.get(subtask)
        if target is None:
            return None
        u = env.unwrapped
        planner = self._setup(u)
        qpos = u.agent.robot.get_qpos().cpu().numpy().reshape(-1)
        scene = u_scene(env)
        cloud = self._obstacles(u, scene)
        if len(cloud):
            planner.update_point_cloud(cloud)
        goal = qpos.copy()
        goal[:ARM_JOINTS] = target
        result = planner.plan_qpos_to_qpos([goal], qpos, time_step=u.control_timestep, use_point_cloud=bool(len(cloud)))
        if result.get("status") != "Success":
            log.info("reposition to subtask %d: no plan (%s)", subtask, result.get("status"))
            self.log.append((subtask, False, 0))
            return None
        gripper = 1.0 if qpos[-1] > 0.035 else -1.0  # keep the gripper as it is
        steps, last = 0, None
        for waypoint in list(result["position"]) + [target] * 5:
            if steps >= self.max_steps:
                break
            now = u.agent.robot.get_qpos().cpu().numpy().reshape(-1)[:ARM_JOINTS]
            if np.max(np.abs(np.asarray(waypoint)[:ARM_JOINTS] - now)) < 1e-3 and steps > 0:
                continue
            last = env.step(joint_delta_action(now, waypoint, gripper))
            steps += 1
            if last[2] or last[3]:  # the episode ended (time limit): stop moving it
                break
        self.log.append((subtask, True, steps))
        return last


def u_scene(env: Any) -> list[dict[str, Any]]:
    """The current scene of a (wrapped) :class:`~.envs.ManiSkillEnv`."""
    e = env
    while e is not None and not hasattr(e, "extractor"):
        e = getattr(e, "env", None)
    if e is None:
        raise TypeError("reposition needs a ManiSkillEnv underneath")
    return e.extractor.extract()[0]
