"""Bounded episode state over the real server: idle TTL and capacity evictions are
reported on the episode's next frame, explicit ends free state, and 100k short episodes
leave memory where it started."""

from __future__ import annotations

import re
import time

import gymnasium as gym
import pytest

from gordon_client import RewardClient

from conftest import ROOT, serve

MODELS = ROOT / "models"
TASK = "stub-place1"


@pytest.fixture(scope="module")
def scene():
    _, info = gym.make("gordon/StubPlace1-v0").reset(seed=4)
    return info["scene"]


def metric(text: str, name: str, default: float | None = None) -> float:
    m = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    if m is None and default is not None:
        return default  # a counter family appears on its first increment
    assert m, f"{name} not in metrics"
    return float(m.group(1))


def f(scene, episode, step, **kw):
    return {"episode": episode, "step": step, "objects": scene, **kw}


def test_idle_and_capacity_evictions_are_reported(scene):
    with serve(MODELS, "--episode-ttl-s", "0.4", "--max-episodes", "3") as s, RewardClient(s.target, resume=False) as c:
        # Idle TTL.
        assert c.score(TASK, [f(scene, "idle", 0, reset=True)])[0].error is None
        time.sleep(1.5)
        r = c.score(TASK, [f(scene, "idle", 1)])[0]
        assert r.error is not None and r.error.startswith("episode_id: episode 'idle' was evicted after 0.4 s idle"), r.error
        # Capacity: the least recently used goes first.
        for e in ("a", "b", "c"):
            assert c.score(TASK, [f(scene, e, 0, reset=True)])[0].error is None
        assert c.score(TASK, [f(scene, "a", 1)])[0].error is None  # a is now the most recent
        assert c.score(TASK, [f(scene, "d", 0, reset=True)])[0].error is None  # evicts b
        rs = c.score(TASK, [f(scene, "b", 1), f(scene, "a", 2), f(scene, "c", 1)])
        assert rs[0].error is not None and "was evicted: the server's episode limit (3 episodes" in rs[0].error, rs[0].error
        assert rs[1].error is None and rs[2].error is None
        # Restarting an evicted episode with reset works; a never-seen episode is "unknown".
        assert c.score(TASK, [f(scene, "b", 0, reset=True)])[0].error is None
        assert "unknown episode 'zz'" in c.score(TASK, [f(scene, "zz", 1)])[0].error
        text = s.metrics()
        assert metric(text, 'gordon_episode_evictions_total{reason="idle"}') >= 1
        assert metric(text, 'gordon_episode_evictions_total{reason="capacity"}') >= 2
        assert metric(text, "gordon_live_episodes") <= 3


def test_explicit_end(scene):
    with serve(MODELS) as s, RewardClient(s.target, resume=False) as c:
        c.score(TASK, [f(scene, e, 0, reset=True) for e in ("p", "q", "r")])
        assert metric(s.metrics(), "gordon_live_episodes") == 3
        # By frame flag and by RPC.
        assert c.score(TASK, [f(scene, "p", 1, end=True)])[0].error is None
        assert c.end_episodes(TASK, ["q", "nope"]) == 1
        assert metric(s.metrics(), "gordon_live_episodes") == 1
        assert "unknown episode 'q'" in c.score(TASK, [f(scene, "q", 1)])[0].error


@pytest.mark.slow  # 100k streams: a memory soak, ~90 s
def test_100k_short_episodes_return_memory_to_baseline(scene):
    """Churn: 100k episodes (90 % ended by their frame, 10 % abandoned and evicted by the
    episode limit or the TTL) in 1000-frame requests; memory after ≈ memory before."""
    with serve(MODELS, "--max-episodes", "2000", "--episode-ttl-s", "4") as s, RewardClient(s.target, resume=False) as c:

        def churn(start: int, n: int) -> None:
            for base in range(start, start + n, 1000):
                frames = [f(scene, f"e{i}", 0, reset=True, end=i % 10 != 0) for i in range(base, base + 1000)]
                rs = c.score(TASK, frames)
                assert all(r.error is None for r in rs)

        churn(0, 10_000)  # warm-up: allocator pools, buffers, episode store at its cap
        baseline = s.rss_kib()
        churn(10_000, 100_000)
        after = s.rss_kib()
        text = s.metrics()
        assert metric(text, "gordon_live_episodes") <= 2000
        evicted = sum(metric(text, f'gordon_episode_evictions_total{{reason="{r}"}}', 0) for r in ("capacity", "idle"))
        assert evicted >= 9000, evicted
        print(f"churn: RSS {baseline} KiB after warm-up, {after} KiB after 100k more episodes")
        assert after - baseline < 16 * 1024, (baseline, after)
        # Abandoned episodes expire: nothing is held once they are idle.
        deadline = time.monotonic() + 15
        while metric(s.metrics(), "gordon_live_episodes") > 0 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert metric(s.metrics(), "gordon_live_episodes") == 0
        assert c.health() == "SERVING"
