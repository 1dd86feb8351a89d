"""SAC on a ManiSkill3 task whose rewards all come from the GORDON service.

    python -m gordon_client.maniskill.train_sac --env StackCube-v1 --server 127.0.0.1:50051 \\
        --task stackcube --steps 50000 --out runs/stackcube-learned

stable-baselines3 SAC on state observations over ``--num-envs`` CPU envs in spawned
processes (:func:`~.envs.make_vector_env`). The defaults (8 sub-envs, 4 gradient steps per
vector step: UTD 0.5; 128×2 MLPs) are the fastest setting measured here that learns PushCube
per env step as well as the 256×3 MLPs it replaced at UTD 0.25–0.5 (BENCHMARKS "Env steps
per second while SAC learns"): on 2 CPU cores the gradient step, not the simulator or the reward
service, sets a run's speed. ``--reward learned`` (the default) wraps the
vector in :class:`~gordon_client.wrappers.LearnedRewardVector`: each step every sub-env's scene
goes to the service in one ``Score`` call and the service's reward is what SAC learns
from; its training episodes run to the time limit after the simulator's success, which the
learned reward never sees (``--no-ignore-terminations``: end there, as with the env reward;
``--end-on-goal``: end on the served goal flag instead, :mod:`.goal_end`).
``--reward env`` trains on the simulator's dense reward (the oracle baseline). Either
way the env's own dense return and success are logged, per episode, to
``OUT/episodes.csv``, and SB3's progress to ``OUT/progress.csv`` and TensorBoard
(events in ``OUT``); ``OUT/summary.json`` has the totals. With ``--eval-every N`` the
deterministic policy is evaluated every N env steps (``--eval-episodes`` per
``--eval-seeds`` seed, seeds apart from training's) into ``OUT/evals.csv`` and TensorBoard.

Resumable: every ``--checkpoint-every`` env steps the policy and replay buffer go to
``OUT/checkpoint`` (swapped in atomically). The same command on the same ``OUT`` resumes
from there (``--no-resume`` starts over); see :mod:`.checkpoint` for what is kept. The
progress bar shows env steps/s, the latest evaluation success and the training reward
per step (the served reward's with ``--reward learned``).

Long-horizon tasks with subtask bundles: ``--subtask M`` trains subpolicy M, every frame
rewarded by subtask M's model; subpolicy 0 from the env's own resets (``--first-frames``:
the demos' first frames, a curriculum to resume without it), a later one
(``--demos DIR``) from the demos' simulator states at the discovered end of subtask M − 1
(robot joints perturbed), where its evaluations start too (``--start-task T --task F``: the
start states from subtask bundle T's boundaries, the frames scored by task F, e.g. the
full-task model for the last subpolicy); compose the subpolicies with
``python -m gordon_client.maniskill.evaluate --policy P0 --policy P1 ...``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from .envs import TASKS, make_vector_env


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m gordon_client.maniskill.train_sac", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", required=True, choices=sorted(TASKS))
    p.add_argument("--server", default="127.0.0.1:50051", help="reward service address (--reward learned)")
    p.add_argument("--task", help="served task name (default: the env's, e.g. stackcube)")
    p.add_argument("--reward", choices=("learned", "env"), default="learned")
    p.add_argument("--steps", type=int, default=50_000, help="env steps (all sub-envs together)")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--control-mode", default="pd_joint_delta_pos")
    p.add_argument("--max-episode-steps", type=int, default=100)
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--buffer-size", type=int, default=300_000)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.8, help="ManiSkill's SAC baselines use 0.8 for short horizons")
    p.add_argument("--net", type=int, nargs="+", default=[128, 128], help="hidden layers of the actor and of each critic")
    p.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between resumable checkpoints (0: none)")
    p.add_argument(
        "--gradient-steps", type=int,
        help="SAC updates per vector step (train_freq 1); default half the sub-envs, an update-to-data ratio of 0.5",
    )  # fmt: skip
    p.add_argument("--eval-every", type=int, default=0, help="env steps between deterministic evaluations (0: none)")
    p.add_argument("--eval-episodes", type=int, default=16, help="evaluation episodes per evaluation seed")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[100, 101, 102], help="evaluation seeds (apart from training's)")
    p.add_argument("--no-resume", action="store_true", help="start over even if OUT has a checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--subtask", type=int, help="train subpolicy M (a subtask bundle; M > 0 needs --demos)")
    p.add_argument("--demos", type=pathlib.Path, help="demo collection (demos.jsonl + states.npz) for subtask start states")
    p.add_argument(
        "--start-task",
        help="served subtask task whose boundaries give --subtask's start states (default --task); with another task, "
        "frames are scored by --task unpinned (e.g. the full-task model paying the last subpolicy)",
    )
    p.add_argument(
        "--ignore-terminations",
        action=argparse.BooleanOptionalAction,
        help="training episodes run to --max-episode-steps after the simulator's success (evaluation still ends on it); "
        "default: on with --reward learned, off with --reward env",
    )
    p.add_argument(
        "--end-on-goal",
        action="store_true",
        help="a training episode ends on the served goal flag, its reward paid as r / (1 - gamma) (see goal_end.py); "
        "evaluation still ends on the simulator's success",
    )
    p.add_argument("--qpos-noise", type=float, default=0.02, help="start-state perturbation of the robot's joints (rad)")
    p.add_argument(
        "--first-frames",
        action="store_true",
        help="--subtask 0: train from the demos' first frames (needs --demos) instead of the env's own resets, "
        "evaluating on the resets still; a curriculum: resume without it",
    )
    a = p.parse_args(argv)
    if a.ignore_terminations is None:
        # A learned reward never sees the simulator's success, and training's episode ends
        # should not either: ended there, a positive goal bonus stops, so SAC learned to stay
        # just short of success (cube A slid around on B, paid every frame; BENCHMARKS).
        a.ignore_terminations = a.reward == "learned"
    if a.gradient_steps is None:
        a.gradient_steps = max(1, a.num_envs // 2)
    if a.subtask is not None and a.reward != "learned":
        p.error("--subtask needs --reward learned")
    if a.end_on_goal and a.reward != "learned":
        p.error("--end-on-goal needs --reward learned (the goal flag is the service's)")
    if a.subtask and a.demos is None:
        p.error("--subtask M > 0 needs --demos (its start states)")
    if a.first_frames and (a.subtask != 0 or a.demos is None):
        p.error("--first-frames needs --subtask 0 and --demos (the demos' first frames)")

    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecEnv

    from .checkpoint import keep_rows_until, latest_checkpoint
    from .goal_end import EndOnGoal
    from .sac_callbacks import Checkpointer, EpisodeLogger, Evaluator, ProgressBar
    from .sb3_vec_env import SB3VecEnv
    from .session import worker_session

    a.out.mkdir(parents=True, exist_ok=True)
    resume = None if a.no_resume else latest_checkpoint(a.out)
    with worker_session(a.server if a.reward == "learned" else None, a.env, a.task) as session:
        task = session.task
        env_kwargs: dict[str, Any] = {"control_mode": a.control_mode, "max_episode_steps": a.max_episode_steps}
        eval_kwargs = dict(env_kwargs)
        env_kwargs["ignore_terminations"] = a.ignore_terminations
        if session.client is not None and (a.subtask or a.first_frames):
            from .starts import subtask_start_states

            # Subpolicy 0 starts where the task does (the env's resets) unless asked: trained
            # from the demos' 25 first frames it grasped in 0.50 of those and 0.25 of fresh
            # resets, but from the resets alone it stalled (S1 0.06 at 1.5e5; BENCHMARKS), and
            # the first frames, then the resets, reached 0.875. Its evaluations stay on the resets.
            env_kwargs["start_states"] = subtask_start_states(session.client, a.start_task or task, a.demos, a.subtask)
            env_kwargs["qpos_noise"] = a.qpos_noise
            if a.subtask:
                eval_kwargs.update(start_states=env_kwargs["start_states"], qpos_noise=a.qpos_noise)
            print(f"subtask {a.subtask}: {len(env_kwargs['start_states'])} start states from {a.demos}", flush=True)
        # A resumed run's new episodes get new ids (the server forgot the cut-off ones).
        prefix = f"sac-{a.seed}" if resume is None else f"sac-{a.seed}-r{resume.env_steps}"
        pin = a.subtask if a.start_task in (None, task) else None
        vec = session.wrap(make_vector_env(a.env, a.num_envs, **env_kwargs), subtask=pin, episode_prefix=prefix)
        sb3_env = SB3VecEnv(vec)
        goal_end = EndOnGoal(sb3_env, a.gamma) if a.end_on_goal else None
        env: VecEnv = sb3_env if goal_end is None else goal_end
        try:
            env.seed(a.seed if resume is None else a.seed + resume.env_steps)
            if resume is None:
                model = SAC(
                    "MlpPolicy",
                    env,
                    learning_rate=a.learning_rate,
                    buffer_size=a.buffer_size,
                    learning_starts=a.learning_starts,
                    batch_size=a.batch_size,
                    gamma=a.gamma,
                    train_freq=1,
                    gradient_steps=a.gradient_steps,
                    policy_kwargs={"net_arch": a.net},
                    seed=a.seed,
                    device="cpu",
                    verbose=0,
                )
                logged = 0
            else:
                model = SAC.load(resume.policy, env=env, device="cpu")
                if resume.replay_buffer.is_file():
                    model.load_replay_buffer(resume.replay_buffer)
                else:
                    # A policy kept without its buffer (the buffer is ~130 MB; a committed
                    # checkpoint holds the policy alone): refill before updating again.
                    model.learning_starts = int(model.num_timesteps) + a.learning_starts
                    print(f"{resume.replay_buffer} is missing: refilling it for {a.learning_starts} env steps", flush=True)
                logged = keep_rows_until(a.out / "episodes.csv", resume.env_steps)
                keep_rows_until(a.out / "evals.csv", resume.env_steps)
                if (a.out / "progress.csv").is_file():
                    (a.out / "progress.csv").rename(a.out / f"progress.{resume.env_steps}.csv")
                print(f"resuming {a.out} at env step {resume.env_steps} ({logged} episodes logged)", flush=True)
            model.set_logger(configure(str(a.out), ["csv", "tensorboard"]))
            episodes = EpisodeLogger(a.out, a.num_envs, start=logged)
            callbacks: list[Any] = [episodes]
            evaluator = None
            if a.eval_every > 0:
                evaluator = Evaluator(a.out, a.env, eval_kwargs, a.eval_every, a.eval_episodes, a.eval_seeds, append=resume is not None)
                callbacks.append(evaluator)
            if a.checkpoint_every > 0:
                callbacks.append(Checkpointer(a.out, a.checkpoint_every))
            if not a.no_progress:
                callbacks.append(ProgressBar(a.steps, episodes, evaluator, f"SAC {a.env} ({a.reward})"))
            done_before = int(model.num_timesteps)
            t0 = time.perf_counter()
            model.learn(total_timesteps=max(a.steps - done_before, 0), callback=CallbackList(callbacks), reset_num_timesteps=False)
            wall = time.perf_counter() - t0
            model.save(a.out / "sac_final")
        finally:
            env.close()
        recent = episodes.recent
        summary = {
            "env": a.env,
            "task": task,
            "reward": a.reward,
            "subtask": a.subtask,
            "start_task": a.start_task,
            "seed": a.seed,
            "ignore_terminations": a.ignore_terminations,
            "end_on_goal": a.end_on_goal,
            "goal_ends": goal_end.goal_ends if goal_end is not None else None,
            # Where training's and evaluation's episodes start: K start states, or the env's resets.
            "start_states": len(env_kwargs["start_states"]) if "start_states" in env_kwargs else None,
            "eval_start_states": len(eval_kwargs["start_states"]) if "start_states" in eval_kwargs else None,
            "num_envs": a.num_envs,
            "gradient_steps": a.gradient_steps,
            "net": a.net,
            "env_steps": int(model.num_timesteps),
            "resumed_at": resume.env_steps if resume is not None else None,
            "episodes": episodes.count,
            "wall_s": round(wall, 1),
            "env_steps_per_s": round((model.num_timesteps - done_before) / wall, 1) if wall > 0 else None,
            "frames_scored": session.frames_scored,
            "model_versions": session.model_versions,
            "recent_success": float(np.mean([e["success"] for e in recent])) if recent else 0.0,
            "recent_env_return": float(np.mean([e["env_return"] for e in recent])) if recent else 0.0,
            "eval": evaluator.latest if evaluator is not None else None,
            "model": str(a.out / "sac_final.zip"),
        }
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
