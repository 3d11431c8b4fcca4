"""The files the package writes and reads back: nothing in a run folder runs code, a broken or
foreign file is refused with a ValueError naming it, and what killed runs leave behind is cleaned
up (temporary files of dead processes, log rows logged twice)."""
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel, PositionProbe, load_probe, save_probe
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset, record_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]


def module_at(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent))  # benchmarks/diag modules import their siblings
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path.parent))
    return module


@pytest.fixture(scope="module")
def rl():
    return module_at(ROOT / "examples" / "rl_common.py", "rl_common_files")


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "ds"
    record_dataset("swb/BranchingSprites-NoSpawn2-v0", path, num_episodes=2, max_steps=6, num_envs=1,
                   env_kwargs={"image_size": 32}, progress=False)
    return path


def small(**kw):
    base = dict(iterations=2, space_iterations=1, batch_size=2, seq_len=3, space_batch=3, num_particles=2,
                log_every=1, checkpoint_every_s=1e9)
    return TrainConfig(**{**base, **kw})


# ------------------------------------------------------------------------ 1. no code runs from a file
class Payload:
    """Unpickled, it creates ``marker`` (what a planted object could do instead)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def plant(path: Path, marker: Path) -> None:
    """Add a payload entry to the real torch file ``path`` (read with weights only: it is ours)."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    blob["payload"] = Payload(marker)
    torch.save(blob, path)


def refused(call, path: Path, marker: Path):
    """``call()`` refuses the file at ``path`` with a ValueError naming it, running nothing."""
    with pytest.raises(ValueError) as info:
        call()
    assert not marker.exists(), "the payload ran"
    assert str(path) in str(info.value)
    return info.value


def test_a_training_state_with_a_payload_is_refused_by_every_reader(dataset_path, tmp_path):
    ds = load_dataset(dataset_path)
    run = tmp_path / "run"
    train(SWBWorldModel(SWBConfig.tiny()), ds, small(), state_path=run / "train_state.pt", progress=False)
    state, marker = run / "train_state.pt", tmp_path / "marker"
    plant(state, marker)
    refused(lambda: train(SWBWorldModel(SWBConfig.tiny()), ds, small(iterations=3), state_path=state, resume=True,
                          progress=False), state, marker)
    curve = module_at(ROOT / "benchmarks" / "pretrain_curve.py", "pretrain_curve_files")
    refused(lambda: curve.load_history(run), state, marker)
    diag = module_at(ROOT / "benchmarks" / "diag" / "common.py", "diag_common_files")
    refused(lambda: diag.read_training_state(str(run)), state, marker)
    refused(lambda: diag.load_training_state(str(state)), state, marker)
    # the job of the issue: examples/pretrain.py out=RUN resume=true runs nothing and fails, naming the file
    cmd = [sys.executable, str(ROOT / "examples" / "pretrain.py"), "model.preset=tiny", f"data.path={dataset_path}",
           f"out={run}", "resume=true", "train.iterations=3", "train.space_iterations=1", "train.batch_size=2",
           "train.seq_len=3", "train.space_batch=3", "train.num_particles=2", "train.log_every=1",
           "train.checkpoint_every_s=1e9", "train.max_minutes=null", "eval.episodes=0", "refit.iterations=0",
           "logger=none", "progress=false", "threads=1", f"hydra.run.dir={tmp_path}/hydra"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and not marker.exists(), res.stdout[-2000:] + res.stderr[-2000:]
    assert "ValueError" in res.stderr and str(state) in res.stderr, res.stderr[-2000:]


def test_model_files_with_a_payload_are_refused(tmp_path):
    marker = tmp_path / "marker"
    swb = SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "model.pt")
    plant(swb, marker)
    refused(lambda: SWBWorldModel.load(swb), swb, marker)
    aesmc = AESMCWorldModel(AESMCConfig.tiny()).save(tmp_path / "aesmc" / "model.pt")
    plant(aesmc, marker)
    refused(lambda: AESMCWorldModel.load(aesmc), aesmc, marker)
    probe = save_probe(PositionProbe(4, 3, 2, width=8), tmp_path / "aesmc" / "model_probe.pt")
    plant(probe, marker)
    refused(lambda: load_probe(probe), probe, marker)


def agent(rl, tmp_path, *, world_model=None):
    """A real agent checkpoint (examples/rl_common.save_checkpoint, what a2c / ppo / dvrl write)
    and what resume_run needs to read it."""
    actor, critic = torch.nn.Linear(3, 2), torch.nn.Linear(3, 1)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()])
    record = rl.RunRecord(tmp_path, backend="none", exp_name="a2c")
    settings = {"env": {"num_envs": 1}, "collector": {"total_frames": 8}}
    extra = {"world_model": world_model.state_dict()} if world_model is not None else None
    path = rl.save_checkpoint(tmp_path / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer, frames=4,
                              world_model_config=SWBConfig.tiny(), settings=settings, record=record, extra=extra)
    kwargs = dict(actor=actor, critic=critic, optimizer=optimizer, record=record, settings=settings,
                  world_model=world_model)
    return path, kwargs


def test_agent_checkpoints_with_a_payload_are_refused(rl, tmp_path):
    marker = tmp_path / "marker"
    path, kwargs = agent(rl, tmp_path / "a2c")
    assert rl.resume_run(path, **kwargs) == 4  # the real file resumes
    plant(path, marker)
    refused(lambda: rl.resume_run(path, **kwargs), path, marker)
    # DVRL's: the world model's weights in the checkpoint
    path, kwargs = agent(rl, tmp_path / "dvrl", world_model=AESMCWorldModel(AESMCConfig.tiny()))
    plant(path, marker)
    refused(lambda: rl.resume_run(path, **kwargs), path, marker)


def test_a_dataset_with_a_pickled_entry_is_refused(dataset_path, tmp_path):
    marker = tmp_path / "marker"
    td = load_dataset(dataset_path).to_tensordict()
    td.set_non_tensor("note", Payload(marker))  # tensordict pickles an object it cannot write as JSON
    planted = tmp_path / "ds"
    td.memmap(planted)
    shutil.copy(dataset_path / "dataset.json", planted / "dataset.json")
    err = refused(lambda: load_dataset(planted), planted, marker)
    assert "pickle" in str(err)


# --------------------------------------------------------------------------- 5. load errors
def rewrite(src: Path, dst: Path, change) -> Path:
    blob = torch.load(src, map_location="cpu", weights_only=True)
    change(blob)
    torch.save(blob, dst)
    return dst


def broken_files(src: Path, tmp_path: Path, first_weight: str):
    """``(path, words the error must hold)`` of each way a real model file can be broken."""

    def extra(b):
        b["state_dict"]["extra.weight"] = torch.zeros(1)

    def missing(b):
        del b["state_dict"][first_weight]

    def no_config(b):
        del b["config"]

    def no_config_v1(b):
        b["version"] = 1
        del b["config"]

    def nan(b):
        b["state_dict"][first_weight] = b["state_dict"][first_weight].clone().fill_(float("nan"))

    def inf(b):
        b["state_dict"][first_weight] = b["state_dict"][first_weight].clone()
        b["state_dict"][first_weight].view(-1)[0] = float("inf")

    cases = [(extra, ["unexpected", "extra.weight"]), (missing, ["missing", first_weight]),
             (no_config, ["config"]), (nan, ["non-finite", first_weight]), (inf, ["non-finite", first_weight])]
    if "filter_config" in torch.load(src, weights_only=True):  # SWB reads version-1 files too
        cases.append((no_config_v1, ["config"]))
    return [(rewrite(src, tmp_path / f"{change.__name__}.pt", change), words) for change, words in cases]


@pytest.mark.parametrize("kind", ["swb", "aesmc"])
def test_a_broken_model_file_is_a_value_error_naming_the_file_and_the_fault(kind, tmp_path):
    if kind == "swb":
        cls, model = SWBWorldModel, SWBWorldModel(SWBConfig.tiny())
    else:
        cls, model = AESMCWorldModel, AESMCWorldModel(AESMCConfig.tiny())
    src = model.save(tmp_path / "model.pt")
    first_weight = next(k for k, v in model.state_dict().items() if v.is_floating_point())
    for path, words in broken_files(src, tmp_path, first_weight):
        with pytest.raises(ValueError) as info:
            cls.load(path)
        message = str(info.value)
        assert str(path) in message and all(w in message for w in words), (path.name, message)


def test_a_probe_with_non_finite_weights_is_refused(tmp_path):
    src = save_probe(PositionProbe(4, 3, 2, width=8), tmp_path / "probe.pt")
    bad = rewrite(src, tmp_path / "nan.pt", lambda b: b["state_dict"]["mlp.0.weight"].fill_(float("nan")))
    with pytest.raises(ValueError, match="non-finite.*mlp.0.weight"):
        load_probe(bad)


# ------------------------------------------------------------ 4. what killed runs leave behind
def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture
def live_pid():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
    yield child.pid
    child.kill()
    child.wait()


def test_stale_temporaries_of_dead_processes_are_removed_and_live_ones_kept(tmp_path):
    from torchrl_swb.data import remove_stale_temporaries

    dead, live = dead_pid(), os.getpid()
    for name in (f".train_state.pt.tmp-{dead}", f".train_state.pt.tmp-{live}", f".other.pt.tmp-{dead}", "model.pt",
                 f".ds.old-{dead}"):
        (tmp_path / name).write_bytes(b"x")
    for name in (f".ds.partial-{dead}", f".ds.partial-{live}"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "pixels.memmap").write_bytes(b"x")
    removed = remove_stale_temporaries(tmp_path, names=["train_state.pt", "ds"])
    assert sorted(p.name for p in removed) == sorted([f".ds.partial-{dead}", f".train_state.pt.tmp-{dead}"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f".train_state.pt.tmp-{live}", f".other.pt.tmp-{dead}", "model.pt", f".ds.old-{dead}", f".ds.partial-{live}"])
    assert [p.name for p in remove_stale_temporaries(tmp_path)] == [f".other.pt.tmp-{dead}"]  # names=None: any


def test_a_run_starting_removes_the_temporaries_of_killed_runs(dataset_path, live_pid, tmp_path):
    dead = dead_pid()
    run = tmp_path / "run"
    run.mkdir()
    for pid in (dead, live_pid):
        (run / f".train_state.pt.tmp-{pid}").write_bytes(b"half a file")
        (run / f".model.pt.tmp-{pid}").write_bytes(b"half a file")
    train(SWBWorldModel(SWBConfig.tiny()), load_dataset(dataset_path), small(iterations=1, space_iterations=1),
          state_path=run / "train_state.pt", progress=False)
    SWBWorldModel(SWBConfig.tiny()).save(run / "model.pt")
    assert sorted(p.name for p in run.iterdir()) == sorted(
        ["train_state.pt", "model.pt", f".train_state.pt.tmp-{live_pid}", f".model.pt.tmp-{live_pid}"])


def test_a_recording_removes_the_partial_folders_of_killed_recordings(live_pid, tmp_path):
    dead = dead_pid()
    for pid in (dead, live_pid):
        (tmp_path / f".ds.partial-{pid}").mkdir()
        (tmp_path / f".ds.partial-{pid}" / "meta.json").write_text("{}")
    (tmp_path / f".other.partial-{dead}").mkdir()  # another dataset's: left to its own recording
    record_dataset("swb/BranchingSprites-NoSpawn2-v0", tmp_path / "ds", num_episodes=1, max_steps=3, num_envs=1,
                   env_kwargs={"image_size": 32}, progress=False)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["ds", f".ds.partial-{live_pid}", f".other.partial-{dead}"])


class Killed(Exception):
    pass


def kill_at(iteration):
    def on_log(row):
        if row["iteration"] == iteration:
            raise Killed  # after the row is logged, before any checkpoint: what a kill leaves
    return on_log


def csv_steps(logs: Path) -> dict:
    return {str(p.relative_to(logs)): [int(float(line.split(",")[0])) for line in p.read_text().splitlines()]
            for p in sorted(logs.rglob("*.csv"))}


def test_a_run_resumed_after_kills_logs_each_iteration_once(dataset_path, tmp_path):
    from torchrl.record.loggers import get_logger

    ds, state = load_dataset(dataset_path), tmp_path / "train_state.pt"
    logger = lambda: get_logger("csv", logger_name=str(tmp_path / "logs"), experiment_name="pretrain")  # noqa: E731
    train(SWBWorldModel(SWBConfig.tiny()), ds, small(iterations=2), state_path=state, logger=logger(), progress=False)
    for kill in (4, 5, 4):  # three kills after the checkpoint at iteration 2
        with pytest.raises(Killed):
            train(SWBWorldModel(SWBConfig.tiny()), ds, small(iterations=6), state_path=state, resume=True,
                  logger=logger(), progress=False, on_log=kill_at(kill))
    history = train(SWBWorldModel(SWBConfig.tiny()), ds, small(iterations=6), state_path=state, resume=True,
                    logger=logger(), progress=False)
    assert [r["iteration"] for r in history] == [1, 2, 3, 4, 5, 6]
    steps = csv_steps(tmp_path / "logs" / "pretrain" / "scalars")
    assert steps == {"space/objective.csv": [1], "space/grad_norm.csv": [1], "space/step_s.csv": [1],
                     "elbo/objective.csv": [2, 3, 4, 5, 6], "elbo/grad_norm.csv": [2, 3, 4, 5, 6],
                     "elbo/step_s.csv": [2, 3, 4, 5, 6]}


def test_an_agent_resumed_after_a_kill_logs_each_frame_count_once(rl, tmp_path):
    path, kwargs = agent(rl, tmp_path)  # a checkpoint at 4 frames
    record = rl.RunRecord(tmp_path, backend="csv", exp_name="a2c", resume=True)
    for frames in (2, 4, 6, 8):  # the killed run logged 6 and 8 after its checkpoint
        record.log(frames, **{"train/loss": 0.5})
    del record
    record = rl.RunRecord(tmp_path, backend="csv", exp_name="a2c", resume=True)
    assert rl.resume_run(path, **{**kwargs, "record": record}) == 4
    for frames in (6, 8):
        record.log(frames, **{"train/loss": 0.25})
    assert csv_steps(tmp_path / "logs" / "a2c" / "scalars") == {"train/loss.csv": [2, 4, 6, 8]}
