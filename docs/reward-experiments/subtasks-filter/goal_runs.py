"""Why the executor's task_done falls under detection noise on recorded successes: per fresh
success (noise seed 0, as subtask_eval's), the runs of consecutive goal frames with the last
subtask pinned, the unpinned stream's switch frames, whether the task is done, and its last
30 frames (G goal, s in the last subtask, . before it).

    PYTHONPATH=client-py .venv/bin/python goal_runs.py SERVER TASK FRESH_DIR
"""

import itertools
import pathlib
import sys
import uuid

from gordon_client.client import RewardClient
from gordon_client.detection_noise import DetectionNoise
from gordon_client.maniskill.starts import read_episodes, score_episode

server, task, fresh = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])
noise = DetectionNoise(seed=0)
tag = uuid.uuid4().hex[:6]
with RewardClient(server, resume=False) as client:
    for ep, frames in read_episodes(fresh / "demos.jsonl").items():
        noisy = noise.perturb_episode(frames, f"fresh/{ep}")
        pinned = score_episode(client, task, noisy, f"runs-{tag}-{ep}-pin", subtask=1, label=ep)
        free = score_episode(client, task, noisy, f"runs-{tag}-{ep}-free", label=ep)
        runs = [len(list(v)) for k, v in itertools.groupby(r.goal for r in pinned) if k]
        switches = [t for t, r in enumerate(free) if r.subtask_done]
        tail = "".join("G" if r.goal else ("s" if r.subtask == 1 else ".") for r in free[-30:])
        done = any(r.task_done for r in free)
        print(ep, len(frames), "pinned goal runs", runs[-6:], "switch frames", switches, "done", done, tail)
