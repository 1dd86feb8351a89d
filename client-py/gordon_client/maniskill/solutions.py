"""The project's own motion-planning solutions, where ManiSkill3's ends short of what the
demos should teach.

A learned reward's goal is where the demos end. ManiSkill3's PushCube-v1 solution stops
its push when the cube is about 1 cm inside the 10 cm goal disc. Over seeds 0–24 it stops
8.2–9.7 cm from the disc's centre. The goal embedding and the goal classifier then sit on
the disc's edge. The classifier's ±1.5 cm boundary straddles that edge. SAC trained on
``models/pushcube/6`` parked the cube 10.3–11.5 cm from the centre, where the bonus fired
and the task was not solved (BENCHMARKS). :func:`push_cube_to_centre` pushes until the
cube's centre is on the disc's centre. A success is still a success, and a policy's
near miss is no longer next to the demos' goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Pushed at its centre height with the gripper closed, the cube's centre ends one
#: half-size plus this ahead of the TCP (measured over seeds 0–9: 2.0–2.5 cm in all).
FINGER_CONTACT = 0.002
#: A screw plan longer than this (control steps) is refused, here and by the negatives'
#: scripts: through a wrist flip or a far-off joint configuration it can take thousands of
#: steps, and one that must stretch the arm to a far goal 800 and still stop short.
MAX_PLAN_STEPS = 100
#: How far short of the disc's centre a push may stop when the centre is out of reach.
SHORT_OF_CENTRE = (0.0, 0.02, 0.04, 0.06)
#: Where the reach starts, behind the cube's face (clear of it).
REACH_GAP = 0.03


def push_cube_to_centre(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    """PushCube-v1: reach behind the cube, at its centre height, with the gripper closed,
    then push it straight along the line to the goal region until its centre is on the
    region's centre. The signature and return value are ManiSkill3's solutions': the last
    plan's result, or -1 when a plan fails."""
    from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

    env.reset(seed=seed)
    u = env.unwrapped
    planner = PandaArmMotionPlanningSolver(
        env,
        debug=debug,
        vis=vis,
        base_pose=u.agent.robot.pose,
        visualize_target_grasp_pose=vis,
        print_env_info=False,
    )
    cube = np.asarray(u.obj.pose.sp.p, dtype=np.float64)
    goal = np.asarray(u.goal_region.pose.sp.p, dtype=np.float64)
    d = np.append(goal[:2] - cube[:2], 0.0)
    d /= np.linalg.norm(d)
    half = float(np.asarray(u.cube_half_size).reshape(-1)[0])
    q = u.agent.tcp.pose.sp.q  # PushCube's goal lies straight ahead (+x): the start orientation faces it
    planner.close_gripper()
    res = _move(planner, cube - (half + REACH_GAP) * d, q)
    if res != -1:
        # Goals far out (up to 0.3 m ahead of the base's front) are out of the arm's reach
        # at the centre: push as deep into the disc as a plan reaches.
        for short in SHORT_OF_CENTRE:
            end = np.array([goal[0], goal[1], cube[2]]) - (half + FINGER_CONTACT + short) * d
            res = _move(planner, end, q)
            if res != -1:
                break
    planner.close()
    return res


def _move(planner: Any, p: np.ndarray, q: Any) -> Any:
    """A screw motion of the TCP to (p, q) when its plan is at most MAX_PLAN_STEPS; -1 (and
    nothing moves) otherwise."""
    import sapien

    plan = planner.move_to_pose_with_screw(sapien.Pose(p=p, q=q), dry_run=True)
    if plan == -1 or len(plan["position"]) > MAX_PLAN_STEPS:
        return -1
    return planner.follow_path(plan)


#: Replacements for ManiSkill3's ``MP_SOLUTIONS`` entries, by env id.
OVERRIDES = {"PushCube-v1": push_cube_to_centre}
