"""The simulator's stage predicates per frame (evaluation only, never training input).

Most tasks return their stage predicates from ``evaluate()``; StackPyramid-v1 computes
"A next to B" and "C on A and B" inside ``evaluate()`` and returns only ``success``, so
they are recomputed here with the env's own thresholds.

Right after a reset the simulator has not stepped yet, so its contact data are the
previous episode's last step (the cube still "grasped" at the reset of an env whose last
episode ended holding it): ``just_reset`` evaluates with no contacts for the sub-envs that
were reset, as the fresh state has none simulated yet.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from .scene import as_numpy as _np


def _stack_pyramid(env: Any) -> dict[str, Any]:
    import torch

    pa, pb, pc = env.cubeA.pose.p, env.cubeB.pose.p, env.cubeC.pose.p
    reach = torch.linalg.norm(2 * env.cube_half_size[:2]) + 0.005
    # Each contact query once per step: ``is_grasping`` reads the pairwise contact forces
    # (~2.5 ms each on the CPU backend), and asking it per predicate doubled the step.
    grasped_a, grasped_c = env.agent.is_grasping(env.cubeA), env.agent.is_grasping(env.cubeC)
    released_a = env.cubeA.is_static(lin_thresh=1e-2, ang_thresh=0.5) & ~grasped_a
    released_c = env.cubeC.is_static(lin_thresh=1e-2, ang_thresh=0.5) & ~grasped_c

    def beside(offset: Any) -> Any:
        return torch.linalg.norm(offset[..., :2], axis=1) <= reach

    def on_top(offset: Any) -> Any:
        return beside(offset) & (torch.abs(offset[..., 2]) > 0.02)

    return {
        "is_cubeA_grasped": grasped_a,
        "is_cubeA_next_to_cubeB": beside(pa - pb) & released_a,
        "is_cubeC_grasped": grasped_c,
        "is_cubeC_on_cubeA_and_cubeB": on_top(pa - pc) & on_top(pb - pc) & released_c,
    }


def _grasped(attr: str) -> Any:
    def fn(env: Any) -> dict[str, Any]:
        return {f"is_{attr}_grasped": env.agent.is_grasping(getattr(env, attr))}

    return fn


#: Extra predicates for tasks whose ``evaluate()`` hides them (or has none but success).
HIDDEN_STAGES = {
    "StackPyramid-v1": _stack_pyramid,
    "PegInsertionSide-v1": _grasped("peg"),
    "PlugCharger-v1": _grasped("charger"),
    "PullCubeTool-v1": _grasped("l_shape_tool"),
}


#: Keys of a step's or reset's info that are no predicates (``reconfigure``: the reset
#: rebuilt the scene).
NOT_STAGES = frozenset({"reconfigure", "elapsed_steps"})


def _is_stage(name: str) -> bool:
    """Conditions that hold from the first frame (``*_static``) or restate success are not
    stage endings, and neither are the info's bookkeeping flags (:data:`NOT_STAGES`)."""
    return name not in NOT_STAGES and "static" not in name and not name.startswith("success")


@contextlib.contextmanager
def _no_contacts(u: Any, env_idx: Any) -> Iterator[None]:
    """Contact queries (``scene.get_pairwise_contact_impulses`` / ``_forces``, which
    ``agent.is_grasping`` reads, and ``scene.get_contacts``) answer "no contact" for the
    sub-envs ``env_idx`` (all: ``True``) while inside."""
    import torch

    scene = u.scene
    n = int(getattr(u, "num_envs", 1))
    reset = np.zeros(n, dtype=bool)
    reset[slice(None) if env_idx is True else _np(env_idx).astype(np.int64).reshape(-1)] = True
    original = scene.get_pairwise_contact_impulses

    def impulses(obj1: Any, obj2: Any) -> Any:
        out = original(obj1, obj2)
        keep = torch.as_tensor(~reset, device=out.device)
        return out * keep.reshape(-1, *([1] * (out.ndim - 1))).to(out.dtype)

    # Instance attributes shadow the scene's methods (get_pairwise_contact_forces calls
    # self.get_pairwise_contact_impulses, so it is covered too).
    scene.get_pairwise_contact_impulses = impulses
    if reset.all():
        scene.get_contacts = list
    try:
        yield
    finally:
        scene.__dict__.pop("get_pairwise_contact_impulses", None)
        scene.__dict__.pop("get_contacts", None)


@contextlib.contextmanager
def one_grasp_query_per_object(u: Any) -> Iterator[None]:
    """Inside, ``u.agent.is_grasping`` answers each (object, thresholds) once: for one
    simulator step, between the physics and the next step or state change. StackPyramid's
    ``evaluate()`` asks it three times and its hidden stages twice more, each a pairwise
    contact query (~2.5 ms on the CPU backend, half of a step's wall time)."""
    agent = u.agent
    original = agent.is_grasping
    memo: dict[tuple[Any, ...], Any] = {}

    def is_grasping(obj: Any, *args: Any, **kwargs: Any) -> Any:
        key = (id(obj), args, tuple(sorted(kwargs.items())))
        if key not in memo:
            memo[key] = original(obj, *args, **kwargs)
        return memo[key]

    agent.is_grasping = is_grasping  # an instance attribute shadows the method
    try:
        yield
    finally:
        agent.__dict__.pop("is_grasping", None)


def stage_predicates(
    env: Any, evaluation: dict[str, Any] | None = None, *, just_reset: Any = False
) -> tuple[list[dict[str, bool]], np.ndarray]:
    """Per sub-env: the boolean predicates (``success`` excluded) and the success flags.

    ``evaluation``: the info of the step just taken (its predicates are used; None: the
    env is evaluated now). ``just_reset``: ``True`` (every sub-env) or the indices of the
    sub-envs reset since the last step: the env is evaluated now, with no contacts for
    them (their contact data are stale, see the module's docstring); ``evaluation`` is
    then ignored."""
    u = env.unwrapped
    fresh = just_reset is not False and just_reset is not None
    with _no_contacts(u, just_reset) if fresh else contextlib.nullcontext():
        ev = dict(u.evaluate() if evaluation is None or fresh else evaluation)
        env_id = u.spec.id if u.spec is not None else ""
        if env_id in HIDDEN_STAGES:
            ev.update(HIDDEN_STAGES[env_id](u))
    n = int(getattr(u, "num_envs", 1))
    success = _np(ev.pop("success")).reshape(-1).astype(bool)
    flags = {}
    for k, v in ev.items():
        if not _is_stage(k):
            continue
        a = _np(v)
        if a.dtype == np.bool_ and a.size == n:
            flags[k] = a.reshape(n)
    return [{k: bool(v[i]) for k, v in flags.items()} for i in range(n)], success


#: Each task's stages in the order a solution passes them (success is the last stage).
STAGE_ORDER = {
    "StackCube-v1": ["is_cubeA_grasped", "is_cubeA_on_cubeB"],
    # Cube A need not be lifted: ManiSkill3's own solution pushes it beside B.
    "StackPyramid-v1": ["is_cubeA_next_to_cubeB", "is_cubeC_grasped", "is_cubeC_on_cubeA_and_cubeB"],
    "PegInsertionSide-v1": ["is_peg_grasped"],
    "PlugCharger-v1": ["is_charger_grasped"],
    "PullCubeTool-v1": ["is_l_shape_tool_grasped"],
    "PlaceSphere-v1": ["is_obj_grasped", "is_obj_on_bin"],
    "PickCube-v1": ["is_grasped", "is_obj_placed"],
    "PushCube-v1": [],
}


def cumulative_stages(env_id: str, stages: list[dict[str, bool]], success: list[bool]) -> list[bool]:
    """For one episode: was stage 1 reached, then 1 → 2, …, then success, in order?

    Stage ``k`` counts when every stage ``j ≤ k`` first held at a frame no earlier than
    stage ``j − 1`` first held."""
    order = STAGE_ORDER.get(env_id, [])
    firsts: list[int | None] = []
    for name in order:
        firsts.append(next((t for t, s in enumerate(stages) if s.get(name, False)), None))
    firsts.append(next((t for t, s in enumerate(success) if s), None))
    out: list[bool] = []
    last = -1
    for t in firsts:
        ok = t is not None and t >= last and (not out or out[-1])
        out.append(ok)
        if ok and t is not None:  # ok implies t is not None
            last = t
    return out
