"""The PyTorch baseline (gordon_client.bench.torch_model) is the same model as the server's:
on stub-env episodes scored frame by frame, with activity, its rewards match the real
gordon server's. Skipped where torch is not installed (scripts/bench-baselines.sh installs it)."""

from __future__ import annotations

import gymnasium as gym
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from gordon_client import RewardClient  # noqa: E402
from gordon_client.bench.torch_model import TorchRewardModel  # noqa: E402
from gordon_client.stub.scripted import demo_episode  # noqa: E402

from conftest import ROOT, serve  # noqa: E402

BUNDLE = ROOT / "models" / "stub-place1" / "1"
TASK = "stub-place1"
SEEDS = [60_000, 60_001, 60_002]
TOL = 1e-4


def test_torch_model_matches_the_server():
    torch.set_num_threads(1)
    model = TorchRewardModel.load(BUNDLE)
    env = gym.make("gordon/StubPlace1-v0")
    episodes = [demo_episode(env, s, f"parity-{s}") for s in SEEDS]
    worst = {"reward": 0.0, "distance": 0.0, "goal_prob": 0.0}
    goals = 0
    with serve(ROOT / "models") as server, RewardClient(server.target) as client:
        for frames in episodes:
            ours = model.score_episode(frames)
            for i, (frame, mine) in enumerate(zip(frames, ours, strict=True)):
                (theirs,) = client.score(TASK, [{**frame, "reset": i == 0}])
                assert theirs.error is None, theirs.error
                for k in worst:
                    worst[k] = max(worst[k], abs(getattr(theirs, k) - getattr(mine, k)))
                assert theirs.goal == mine.goal, (frame["episode"], i)
                goals += mine.goal
    print(f"max abs error over {sum(map(len, episodes))} frames: {worst}")
    assert all(err < TOL for err in worst.values()), worst
    # The goal bonus and the activity weighting are exercised: goals are reached and blocks move.
    assert goals > 0
    for frames in episodes:
        ep = model.new_episode()
        assert any(any(ep.observe(f["objects"])) for f in frames)
