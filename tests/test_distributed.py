"""Distributed pretraining (torchrun / DistributedDataParallel, gloo on CPU): P ranks train the
model one process with P times the batch would, and examples/pretrain.py runs under torchrun."""
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from torchrl_swb.data import record_dataset

from ddp_worker import rank_main, train_tiny

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = dict(iterations=6, space_iterations=2, batch_size=2, seq_len=3, space_batch=3, num_particles=2,
                log_every=2, checkpoint_every_s=1e9)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "ds"
    record_dataset("swb/BranchingSprites-NoSpawn2-v0", path, num_episodes=4, max_steps=8, num_envs=1,
                   env_kwargs={"image_size": 32}, progress=False)
    return path


def distance(a: dict, b: dict) -> float:
    return torch.sqrt(sum(((a[k].double() - b[k].double()) ** 2).sum() for k in a if a[k].is_floating_point())).item()


def test_two_ranks_train_the_model_of_one_rank_with_the_doubled_batch(data, tmp_path):
    """2 gloo ranks of batch B (curriculum and ELBO steps) against 1 process of batch 2B, with the
    model's noise made constant (tests/ddp_worker.noiseless) so that only float rounding may
    differ: the parameters' change agrees to 1e-3 of its norm, the ranks end equal (1e-6), and the
    check can fail: 1 process of batch B (the other half of the batch left out) is >= 5 % away."""
    size = 2
    mp.start_processes(rank_main, args=(size, free_port(), str(data), SETTINGS, str(tmp_path)), nprocs=size,
                       start_method="spawn", join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(size)]
    doubled = train_tiny(data, {**SETTINGS, "batch_size": 2 * SETTINGS["batch_size"],
                                "space_batch": 2 * SETTINGS["space_batch"]})
    single = train_tiny(data, SETTINGS)
    torch.manual_seed(0)
    from torchrl_swb.config import SWBConfig
    from torchrl_swb.model import SWBWorldModel

    start = SWBWorldModel(SWBConfig.tiny()).state_dict()
    moved = distance(doubled, start)
    assert moved > 0
    assert distance(ranks[0], ranks[1]) < 1e-6 * moved  # DDP keeps the replicas equal (the same averaged step)
    assert distance(ranks[0], doubled) < 1e-3 * moved
    assert distance(single, doubled) > 0.05 * moved


def torchrun(*args, cwd):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(ROOT / "examples" / "pretrain.py"), *args]
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res.stdout


def test_pretrain_example_runs_under_torchrun_and_resumes_on_one_process(tmp_path):
    # a dataset that is not there yet: rank 0 records it while rank 1 waits at the barrier
    common = ["model.preset=tiny", f"data.path={tmp_path}/ds", "data.num_episodes=4", "data.max_steps=8",
              "data.num_envs=1", "train.space_iterations=2", "train.batch_size=2",
              "train.seq_len=3", "train.space_batch=3", "train.num_particles=2", "train.log_every=1",
              "eval.episodes=0", "eval.progress_episodes=0", "refit.iterations=0", "threads=1",
              f"out={tmp_path}/run", "progress=false", f"hydra.run.dir={tmp_path}/hydra"]
    out = torchrun("train.iterations=4", *common, cwd=tmp_path)
    assert "rank 0 of 2 records" in out and (tmp_path / "ds").is_dir()
    assert out.count("trained 4 iterations") == 1  # rank 0 alone reports and writes
    assert "trained on 2 ranks: global batch 2 x 2 sequences" in out
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [r["iteration"] for r in history] == [1, 2, 3, 4]
    state = torch.load(tmp_path / "run" / "train_state.pt", weights_only=True)
    assert state["iteration"] == 4
    # the same run continued on one process (another number of ranks)
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "pretrain.py"), "train.iterations=6",
                          "resume=true", *common], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [r["iteration"] for r in history] == [1, 2, 3, 4, 5, 6]
    assert [r["phase"] for r in history] == ["space"] * 2 + ["elbo"] * 4
