"""The Prometheus endpoint over the real server: request, latency, frame, error, reward,
batch and episode metrics appear with bounded labels after real traffic."""

from __future__ import annotations

import re
import urllib.request

import grpc
import gymnasium as gym
import pytest

from gordon_client import RewardClient

from conftest import ROOT, serve


def value(text: str, pattern: str) -> float:
    m = re.search(rf"^{pattern} (\S+)$", text, re.M)
    assert m, f"no {pattern} in metrics"
    return float(m.group(1))


def test_metrics_after_traffic():
    _, info = gym.make("gordon/StubPlace1-v0").reset(seed=8)
    scene = info["scene"]
    with serve(ROOT / "models") as s, RewardClient(s.target, resume=False) as c:
        frames = [{"episode": f"m{i}", "step": 0, "reset": True, "objects": scene} for i in range(5)]
        bad = {"episode": "bad", "step": 0, "reset": True, "objects": [dict(scene[1], center=[float("nan"), 0.1])]}
        rs = c.score("stub-place1", [*frames, bad])
        assert [r.error is None for r in rs] == [True] * 5 + [False]
        with c.stream("stub-place1") as stream:
            stream.score([{"episode": "m0", "step": 1, "objects": scene}])
        with pytest.raises(grpc.RpcError):
            c.score("no-such-task", frames)
        with urllib.request.urlopen(f"http://{s.metrics_target}/metrics", timeout=10) as r:
            assert r.status == 200
            text = r.read().decode()
    assert value(text, r'gordon_requests_total\{method="Score",code="OK"\}') == 1
    assert value(text, r'gordon_requests_total\{method="Score",code="NOT_FOUND"\}') == 1
    assert value(text, r'gordon_requests_total\{method="ScoreStream",code="OK"\}') == 1
    assert value(text, r'gordon_request_duration_seconds_count\{method="Score"\}') == 2
    assert value(text, r'gordon_frames_scored_total\{task="stub-place1",version="1"\}') == 6
    assert value(text, r'gordon_frame_errors_total\{task="stub-place1",reason="center"\}') == 1
    assert value(text, r'gordon_reward_count\{task="stub-place1",version="1"\}') == 6
    assert value(text, r"gordon_batch_frames_sum") == 7  # request frames per batch, refused ones included
    assert value(text, r"gordon_live_episodes") == 5
    assert value(text, r"gordon_queue_frames") == 0
