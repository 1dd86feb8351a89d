"""The package layout: old module paths re-export the moved ones, the documented
``python -m`` commands and console scripts exist, the wrappers are explicit about vector
envs, and the server-launch helper reads ``gordon serve``'s addresses."""

from __future__ import annotations

import importlib
import subprocess
import sys

import gymnasium as gym
import pytest

from conftest import ROOT, serve

SHIMS = {
    "gordon_client.envs": ("gordon_client.stub", ["STUB_ENVS", "StubPlaceEnv", "register_envs"]),
    "gordon_client.envs.stub": ("gordon_client.stub.env", ["StubPlaceEnv", "MAX_SPEED", "INSIDE", "_box"]),
    "gordon_client.envs.scripted": (
        "gordon_client.stub.scripted",
        ["FAILURE_MODES", "ScriptedPlacer", "ScriptedSubpolicy", "demo_episode", "failure_episode", "failure_plan", "success_plan"],
    ),
    "gordon_client.collect": ("gordon_client.stub.collect", ["collect", "main", "write_jsonl", "FAILURE_SEED_OFFSET"]),
    "gordon_client.worker": ("gordon_client.stub.worker", ["main", "run_executor"]),
}


@pytest.mark.parametrize("old", sorted(SHIMS))
def test_old_module_paths_re_export_the_moved_objects(old):
    new, names = SHIMS[old]
    a, b = importlib.import_module(old), importlib.import_module(new)
    for name in names:
        assert getattr(a, name) is getattr(b, name), name


def test_sb3_vec_env_shim():
    pytest.importorskip("stable_baselines3")
    from gordon_client.maniskill.sb3_vec_env import SB3VecEnv
    from gordon_client.sb3_vec_env import SB3VecEnv as Old

    assert Old is SB3VecEnv


@pytest.mark.parametrize(
    "module", ["gordon_client.collect", "gordon_client.worker", "gordon_client.stub.collect", "gordon_client.stub.worker"]
)
def test_python_m_commands_run(module):
    res = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "--env" in res.stdout


def test_stub_env_ids_register():
    import gordon_client  # noqa: F401

    for env_id in ("gordon/StubPlace1-v0", "gordon/StubPlace3-v0", "gordon/StubGatePlace2-v0"):
        assert env_id in gym.registry
        env = gym.make(env_id)
        env.reset(seed=0)
        env.close()


def test_console_scripts_point_at_mains():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    scripts = tomllib.loads((ROOT / "client-py" / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"gordon-collect", "gordon-worker", "gordon-train-sac", "gordon-evaluate"} <= set(scripts)
    for name, ref in scripts.items():
        module, _, attr = ref.partition(":")
        if module.startswith("gordon_client.maniskill") or module.startswith("gordon_client.bench"):
            continue  # the maniskill extra; imported by their own tests
        assert callable(getattr(importlib.import_module(module), attr)), name


def test_py_typed_marker_is_shipped():
    assert (ROOT / "client-py" / "gordon_client" / "py.typed").is_file()


def test_learned_reward_on_a_vector_env_warns_and_dispatches():
    from gordon_client.client import RewardClient
    from gordon_client.wrappers import LearnedReward, LearnedRewardVector

    venv = gym.vector.SyncVectorEnv([lambda: gym.make("gordon/StubPlace1-v0")] * 2)
    target = RewardClient("127.0.0.1:1", wait_ready=None)  # never called: construction only
    with pytest.warns(DeprecationWarning, match="LearnedRewardVector"):
        env = LearnedReward(venv, target, "t")
    assert isinstance(env, LearnedRewardVector)
    assert isinstance(LearnedRewardVector(venv, target, "t"), LearnedRewardVector)
    target.close()
    venv.close()


def test_server_helper_reads_the_addresses(trained):
    with serve(trained["models"], admin_token="secret") as s:
        assert s.target.startswith("127.0.0.1:") and not s.target.endswith(":0")
        assert s.metrics_target and s.metrics_target.startswith("127.0.0.1:")
        assert s.admin_target and s.admin_target.startswith("127.0.0.1:")
        assert len({s.target, s.metrics_target, s.admin_target}) == 3
        assert s.poll() is None
    assert s.proc.returncode == 0, s.log


def test_server_helper_raises_when_the_server_exits_first(tmp_path):
    from gordon_client.server import launch_server

    from conftest import GORDON

    with pytest.raises(RuntimeError, match="before listening"):
        launch_server(GORDON, tmp_path / "missing", "--no-such-flag")
