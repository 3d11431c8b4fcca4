"""Pretraining is reproducible (the same settings give the same model), and a resumed run is the
run it continues: changed settings are refused, naming each, except how long it runs and how often
it logs and checkpoints (torchrl_swb.train.RESUMABLE_FIELDS)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset, record_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]
PRETRAIN = ROOT / "examples" / "pretrain.py"
TINY = ["model.preset=tiny", "data.num_episodes=2", "data.max_steps=6", "data.num_envs=1", "train.iterations=3",
        "train.space_iterations=1", "train.batch_size=2", "train.seq_len=3", "train.space_batch=3",
        "train.num_particles=2", "train.log_every=1", "train.checkpoint_every_s=1e9", "train.max_minutes=null",
        "eval.episodes=0", "eval.progress_episodes=0", "refit.iterations=0", "logger=none", "progress=false",
        "threads=1"]


def pretrain(tmp: Path, name: str, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(PRETRAIN), *TINY, f"data.path={tmp}/ds", f"out={tmp}/{name}",
           f"hydra.run.dir={tmp}/hydra_{name}", *overrides]
    return subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=300)


def trained(res: subprocess.CompletedProcess, out: Path):
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    objectives = [row["objective"] for row in json.loads((out / "history.json").read_text())]
    return objectives, SWBWorldModel.load(out / "model.pt").state_dict()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two runs of examples/pretrain.py with the same settings (the first records the data) and one
    with another train.seed."""
    tmp = tmp_path_factory.mktemp("pretrain")
    out = {name: trained(pretrain(tmp, name, *extra), tmp / name)
           for name, extra in (("a", []), ("b", []), ("seed1", ["train.seed=1"]))}
    return tmp, out


def test_pretraining_twice_with_the_same_settings_gives_the_same_model(runs):
    _, out = runs
    (obj_a, w_a), (obj_b, w_b), (obj_c, w_c) = out["a"], out["b"], out["seed1"]
    assert len(obj_a) == 3 and obj_a == obj_b  # exactly: the same numbers, not close ones
    assert w_a.keys() == w_b.keys() and all(torch.equal(w_a[k], w_b[k]) for k in w_a)
    assert obj_c != obj_a and obj_c[0] != obj_a[0]  # another seed: another model from the first iteration
    assert not all(torch.equal(w_a[k], w_c[k]) for k in w_a)


def test_pretrain_resume_refuses_changed_settings_naming_each_before_any_work(runs):
    tmp, _ = runs
    state = tmp / "a" / "train_state.pt"
    before = state.read_bytes()
    res = pretrain(tmp, "a", "resume=true", "train.lr=0.1", "train.seq_len=4", "train.seed=7")
    assert res.returncode != 0
    err = res.stderr
    for change in ("train.lr: 0.0003 -> 0.1", "train.seq_len: 3 -> 4", "train.seed: 0 -> 7"):
        assert change in err, err[-3000:]
    assert state.read_bytes() == before  # refused before any training or checkpoint
    # what may change: how long it runs, how often it logs and checkpoints
    res = pretrain(tmp, "a", "resume=true", "train.iterations=4", "train.max_minutes=30", "train.log_every=2",
                   "train.checkpoint_every_s=100")
    objectives, _ = trained(res, tmp / "a")
    assert len(objectives) == 4 and "trained 4 iterations" in res.stdout


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "ds"
    record_dataset("swb/BranchingSprites-NoSpawn2-v0", path, num_episodes=2, max_steps=6, num_envs=1,
                   env_kwargs={"image_size": 32}, progress=False)
    return load_dataset(path)


def small(**kw):
    base = dict(iterations=2, space_iterations=1, batch_size=2, seq_len=3, space_batch=3, num_particles=2,
                log_every=1, checkpoint_every_s=1e9)
    return TrainConfig(**{**base, **kw})


def test_train_resume_refuses_other_train_and_model_settings(dataset, tmp_path):
    state = tmp_path / "train_state.pt"
    train(SWBWorldModel(SWBConfig.tiny()), dataset, small(), state_path=state, progress=False)
    fresh = SWBWorldModel(SWBConfig.tiny())
    init = {k: v.clone() for k, v in fresh.state_dict().items()}
    with pytest.raises(ValueError) as info:
        train(fresh, dataset, small(iterations=4, lr=0.1, seq_len=4, seed=7), state_path=state, resume=True,
              progress=False)
    message = str(info.value)
    assert str(state) in message
    assert all(c in message for c in ("train.lr: 0.0003 -> 0.1", "train.seq_len: 3 -> 4", "train.seed: 0 -> 7"))
    assert "iterations" not in message.split(" (only")[0]  # a field that may change is not named
    assert all(torch.equal(init[k], v) for k, v in fresh.state_dict().items())  # nothing loaded
    with pytest.raises(ValueError, match=r"model\.sigma: 0\.05 -> 0\.1"):
        train(SWBWorldModel(SWBConfig.tiny(sigma=0.1)), dataset, small(iterations=3), state_path=state, resume=True,
              progress=False)
    history = train(SWBWorldModel(SWBConfig.tiny()), dataset,
                    small(iterations=3, max_minutes=10.0, checkpoint_every_s=5.0, log_every=3),
                    state_path=state, resume=True, progress=False)
    assert [r["iteration"] for r in history] == [1, 2, 3]


def test_a_state_written_before_a_field_existed_resumes_under_its_default():
    """A training state lacks a TrainConfig / SWBConfig field added later: that run had the
    field's default, so resuming with the default is no change and another value is one."""
    from dataclasses import asdict

    from torchrl_swb.config import SWBConfig
    from torchrl_swb.model import SWBWorldModel
    from torchrl_swb.train import TrainConfig, resume_changes

    model = SWBWorldModel(SWBConfig.tiny())
    old_train = {k: v for k, v in asdict(TrainConfig()).items() if k != "space_kl_warmup_iterations"}
    old_model = {k: v for k, v in model.config.to_dict().items() if k != "slot_nms_radius"}
    state = {"train_config": old_train, "config": old_model}
    assert resume_changes(state, TrainConfig(), model) == []
    assert resume_changes(state, TrainConfig(space_kl_warmup_iterations=5), model) == [
        "train.space_kl_warmup_iterations: 0 -> 5"]
    other = SWBWorldModel(SWBConfig.tiny(slot_nms_radius=0.25))
    assert resume_changes(state, TrainConfig(), other) == ["model.slot_nms_radius: 0.0 -> 0.25"]
