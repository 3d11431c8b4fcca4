"""Datasets on disk: round trip, determinism, interrupted recordings (torchrl_swb/data.py)."""
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_swb.data import dataset_meta, load_dataset, record_dataset

ENV = "swb/BranchingSprites-Spawn2-v0"


def test_round_trip_matches_a_replay_of_the_env(tmp_path):
    path = record_dataset(ENV, tmp_path / "ds", num_episodes=3, max_steps=10, num_envs=1, seed=5, progress=False)
    td = load_dataset(path)
    assert td.batch_size == (3, 10)
    assert td["episode"].tolist() == [[e] * 10 for e in range(3)]
    assert td["valid"].all()
    # one transition per step: done only at the last step (the time limit)
    assert td["truncated"][:, -1].all() and not td["done"][:, :-1].any()
    meta = dataset_meta(path)
    assert meta["env_id"] == ENV and meta["max_steps"] == 10 and meta["complete"]
    # replay in a plain gymnasium env: TorchRL's set_seed(5) resets with seed 5, the collector then
    # resets unseeded before each episode; same actions -> same frames and ground truth
    env = gym.make(ENV, max_steps=10)
    env.reset(seed=5)
    for e in range(3):
        obs, info = env.reset()
        for t in range(10):
            np.testing.assert_array_equal(td["pixels"][e, t].numpy(), obs)
            np.testing.assert_allclose(td["gt_position"][e, t].numpy(), info["gt_position"])
            np.testing.assert_array_equal(td["gt_visible"][e, t].numpy(), info["gt_visible"])
            obs, r, term, trunc, info = env.step(int(td["action"][e, t]))


def test_parallel_recording_is_deterministic(tmp_path):
    a = record_dataset(ENV, tmp_path / "a", num_episodes=4, max_steps=6, num_envs=2, seed=1, progress=False)
    b = record_dataset(ENV, tmp_path / "b", num_episodes=4, max_steps=6, num_envs=2, seed=1, progress=False)
    ta, tb = load_dataset(a), load_dataset(b)
    assert (ta == tb).all()
    assert len({ta["pixels"][e, 0].sum().item() for e in range(4)}) == 4  # four different episodes


def test_existing_dataset_is_not_overwritten(tmp_path):
    path = record_dataset(ENV, tmp_path / "ds", num_episodes=1, max_steps=4, num_envs=1, progress=False)
    before = load_dataset(path)["pixels"].clone()
    with pytest.raises(ValueError, match="overwrite"):
        record_dataset(ENV, path, num_episodes=1, max_steps=4, num_envs=1, progress=False)
    assert torch.equal(load_dataset(path)["pixels"], before)
    record_dataset(ENV, path, num_episodes=2, max_steps=4, num_envs=1, seed=9, overwrite=True, progress=False)
    assert load_dataset(path).batch_size == (2, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # nothing left beside it


def test_failed_recording_leaves_nothing_that_looks_complete(tmp_path):
    def boom(n):
        if n == 2:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        record_dataset(ENV, tmp_path / "ds", num_episodes=5, max_steps=4, num_envs=1, progress=False, _on_episode=boom)
    assert not (tmp_path / "ds").exists()
    partial = [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    assert len(partial) == 1
    with pytest.raises(FileNotFoundError, match="no complete dataset"):
        load_dataset(partial[0])
    with pytest.raises(FileNotFoundError, match="no complete dataset"):
        load_dataset(tmp_path / "ds")


def test_killed_process_leaves_nothing_that_looks_complete(tmp_path):
    code = (
        "import time\n"
        "from torchrl_swb.data import record_dataset\n"
        f"record_dataset({ENV!r}, {str(tmp_path / 'ds')!r}, num_episodes=100000, max_steps=50,"
        " num_envs=1, progress=False, _on_episode=lambda n: print(n, flush=True))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "1"  # it is writing
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (tmp_path / "ds").exists()
    partial = [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    assert len(partial) == 1
    with pytest.raises(FileNotFoundError):
        load_dataset(partial[0])


@pytest.mark.parametrize("bad", [{"num_episodes": 0}, {"max_steps": -1}, {"num_envs": 1.5}])
def test_bad_counts_are_named(tmp_path, bad):
    kwargs = {"num_episodes": 1, "max_steps": 4, "num_envs": 1, **bad}
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        record_dataset(ENV, tmp_path / "ds", progress=False, **kwargs)
