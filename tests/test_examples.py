"""Every example script runs with tiny settings (hydra overrides)."""
import json
import subprocess
import sys
from pathlib import Path

import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.model import SWBWorldModel

ROOT = Path(__file__).resolve().parents[1]


def logged_frames(videos: Path, name: str, step: int):
    """The frames ``[T, H, W, 3]`` of a belief animation the csv logger got (torchrl_swb.viz.log_pictures:
    a GIF, or an mp4 where torchcodec is installed, whose frames are then not read: ``None``)."""
    import imageio.v3 as iio

    if (videos / f"{name}_{step}.mp4").exists():
        return None
    return iio.imread(videos / f"{name}_{step}.gif", index=None)


def run(script, *overrides, cwd):
    cmd = [sys.executable, str(ROOT / "examples" / script), *overrides]
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res.stdout


def test_record_example(tmp_path):
    out = run(
        "record.py",
        "env.id=swb/BranchingSpritesGame-v0",
        "env.max_steps=6",
        "env.num_envs=2",
        "record.num_episodes=3",
        f"record.out={tmp_path}/ds",
        f"viz.out={tmp_path}/ep",
        "record.progress=false",
        f"hydra.run.dir={tmp_path}/hydra",
        cwd=tmp_path,
    )
    assert "(3, 6) [episodes, T]" in out
    assert load_dataset(tmp_path / "ds")["gt_position"].shape == (3, 6, 3, 2)
    assert (tmp_path / "ep.png").exists() and (tmp_path / "ep.gif").exists()


def test_pretrain_example_trains_the_aesmc_baseline_and_its_probe(tmp_path):
    """model.kind=aesmc: no curriculum, a matched AESMC model, a probe beside it; the tracking
    benchmark then scores it through the probe."""
    from torchrl_swb.baselines.aesmc import AESMCWorldModel, load_probe

    out = run(
        "pretrain.py", "model.kind=aesmc", "model.preset=tiny", f"data.path={tmp_path}/ds", "data.num_episodes=2",
        "data.max_steps=8", "data.num_envs=1", "train.iterations=3", "train.batch_size=2", "train.seq_len=3",
        "train.num_particles=2", "train.log_every=1", "probe.episodes=2", "probe.iterations=5", "probe.batch_size=8",
        "eval.episodes=1", "eval.steps=4", f"out={tmp_path}/run", "progress=false", "logger=none",
        f"hydra.run.dir={tmp_path}/hydra", cwd=tmp_path,
    )
    assert "no SPACE curriculum" in out and "trained 3 iterations" in out and "held-out: position_log_lik" in out
    model = AESMCWorldModel.load(tmp_path / "run" / "model.pt")
    probe = load_probe(tmp_path / "run" / "model_probe.pt")
    assert probe.num_objects == 2 and probe.latent_dim == model.config.latent_dim
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [row["phase"] for row in history] == ["elbo"] * 3
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tracking.py"), "--quick", "--swb",
                          str(SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "swb.pt")), "--aesmc",
                          str(tmp_path / "run" / "model.pt"), "--out", str(tmp_path / "tr.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    rows = json.loads((tmp_path / "tr.json").read_text())["rows"]
    assert "AESMC K=10" in rows and "segment_log_lik" not in rows["AESMC K=10"]["tracking"]


def test_pretrain_maze_config_trains_an_action_conditioned_model(tmp_path):
    """--config-name pretrain_maze: the maze preset (background, N = 8, 5 actions) on recorded maze data."""
    out = run(
        "pretrain.py", "--config-name", "pretrain_maze", f"data.path={tmp_path}/ds", "data.num_episodes=2",
        "data.max_steps=10", "data.num_envs=1", "train.iterations=3", "train.space_iterations=1", "train.batch_size=1",
        "train.seq_len=3", "train.space_batch=2", "train.num_particles=2", "train.log_every=1", "eval.episodes=1",
        "eval.steps=4", "eval.every_minutes=100", f"out={tmp_path}/run", "progress=false", "logger=none", "threads=1",
        f"hydra.run.dir={tmp_path}/hydra", cwd=tmp_path,
    )
    assert "trained 3 iterations" in out and "held-out:" in out
    model = SWBWorldModel.load(tmp_path / "run" / "model.pt")
    c = model.config
    assert (c.num_files, c.grid_size, c.background, c.num_actions) == (8, 16, True, 5)
    assert c.prior_velocity_max == 0.5 and c.match_exclusive  # the maze yaml's value and pretrain.yaml's switch
    # the maze yaml's test switches replace pretrain.yaml's sprite ones (no wrap, isotropic, learned imagination)
    f = model.filter_config  # the maze yaml's test_overrides, merged over pretrain.yaml's
    assert not f.wrap_x and f.match_distance_scale_hidden == (1.0, 1.0) and f.imagination_velocity_std == (0.0, 0.0)
    assert f.clamp_position and f.match_unclaimed_bonus == 5.0
    assert f.hidden_lineage == "own"  # pretrain.yaml's world-agnostic switches still apply
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["env_id"] == "swb/Maze-v0"


def test_pretrain_model_init_starts_from_a_model_files_weights(tmp_path):
    """model.init=FILE: training starts from FILE's weights (with no training steps and no refit the
    written model holds exactly them); a file of another architecture is refused, naming model.init."""
    torch.manual_seed(3)
    start = SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "start.pt")
    common = ["model.preset=tiny", f"data.path={tmp_path}/ds", "data.num_episodes=2", "data.max_steps=8",
              "data.num_envs=1", "train.iterations=0", "train.space_iterations=0", "train.seq_len=3", "refit.iterations=0",
              "eval.episodes=0", "eval.every_minutes=100", "progress=false", "logger=none", "threads=1",
              f"hydra.run.dir={tmp_path}/hydra"]
    out = run("pretrain.py", f"model.init={start}", f"out={tmp_path}/run", *common, cwd=tmp_path)
    assert "started from the weights of" in out
    got, want = SWBWorldModel.load(tmp_path / "run" / "model.pt").state_dict(), SWBWorldModel.load(start).state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    other = SWBWorldModel(SWBConfig.tiny().replace(hidden_dim=24)).save(tmp_path / "other.pt")
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "pretrain.py"), f"model.init={other}", f"out={tmp_path}/bad",
                          *common], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode != 0 and "model.init=" in res.stderr and "another architecture" in res.stderr
    # a single-Gaussian file warm-starts a mixture prior: every entry it has is taken, the mixture's start fresh
    out = run("pretrain.py", f"model.init={start}", "+model.overrides.prior_velocity_components=3", f"out={tmp_path}/mix",
              *common, cwd=tmp_path)
    assert "entries of the mixture prior start fresh" in out
    mixed = SWBWorldModel.load(tmp_path / "mix" / "model.pt")
    assert mixed.config.prior_velocity_components == 3
    got = mixed.state_dict()
    assert all(torch.equal(got[k], want[k]) for k in want)
    assert {k for k in got if k not in want} == {"prior.mixture.weight", "prior.mixture.bias"}


def test_pretrain_example_smoke(tmp_path):
    from torchrl_swb.model import SWBWorldModel

    out = run(
        "pretrain.py",
        "model.preset=tiny",
        f"data.path={tmp_path}/ds",
        "data.num_episodes=2",
        "data.max_steps=8",
        "data.num_envs=1",
        "train.iterations=4",
        "train.space_iterations=2",
        "train.batch_size=2",
        "train.seq_len=3",
        "train.space_batch=4",
        "train.num_particles=2",
        "train.log_every=1",
        "eval.episodes=0",
        "eval.steps=4",
        "eval.every_minutes=1e-6",
        "eval.progress_episodes=1",
        "refit.iterations=3",
        "refit.episodes=2",
        f"out={tmp_path}/run",
        "progress=false",
        f"hydra.run.dir={tmp_path}/hydra",
        cwd=tmp_path,
    )
    assert "trained 4 iterations" in out
    assert SWBWorldModel.load(tmp_path / "run" / "model.pt").filter_config.hidden_lineage == "own"  # the yaml's test_overrides
    refit = json.loads((tmp_path / "run" / "refit.json").read_text())
    assert refit["iterations"] == 3 and f"refit the prior on {refit['transitions']} visible transitions" in out
    # refit alone, of the model just trained: no training, the model's other weights unchanged
    out = run("pretrain.py", "model.preset=tiny", f"data.path={tmp_path}/ds", "refit.iterations=2", "refit.episodes=2",
              f"refit.checkpoint={tmp_path}/run/model.pt", "eval.episodes=0", f"out={tmp_path}/refit_only",
              "motion.iterations=2", "motion.episodes=2", "motion.branches=2", "motion.hidden_dim=4", "motion.bridge=8",
              "progress=false", f"hydra.run.dir={tmp_path}/hydra_refit", cwd=tmp_path)
    assert "trained" not in out and "refit the prior on" in out
    # ... then the branch motion stage: the prior in the file, the hand-set imagination off
    assert "branch motion fitted on" in out and "hand-set imagination off" in out
    moved = SWBWorldModel.load(tmp_path / "refit_only" / "model.pt")
    assert (moved.config.branch_motion, moved.config.branch_motion_dim) == (2, 4)
    assert moved.filter_config.imagination_velocity_std == (0.0, 0.0) and moved.filter_config.velocity_smoothing == 0.0
    assert json.loads((tmp_path / "refit_only" / "motion.json").read_text())["iterations"] == 2
    a, b = (SWBWorldModel.load(p).state_dict() for p in (tmp_path / "run" / "model.pt", tmp_path / "refit_only" / "model.pt"))
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("prior."))
    model = SWBWorldModel.load(tmp_path / "run" / "model.pt")
    assert model.config.image_size == 32
    # held-out figures after the curriculum, at every log line here (every_minutes ~ 0)
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [("heldout" in row) for row in history] == [False, False, True, True]
    assert set(history[-1]["heldout"]) >= {"visible_position_error", "false_files_per_step"}
    assert (tmp_path / "run" / "model_latest.pt").exists()
    # ... and at each of those evaluations the belief picture of held-out episode 0 went to the csv logger
    videos = tmp_path / "run" / "logs" / "pretrain" / "videos" / "heldout"
    for it in (3, 4):
        frames = logged_frames(videos, "belief", it)
        assert frames is None or frames.shape == (4, 2 * 32 * 2 + 2, 32 * 2, 3)  # eval.steps frames, 32 px x 2
        assert (videos / f"belief_strip_{it}.png").exists() or (videos / f"belief_strip_{it}.mp4").exists()

    # the tracking demo on the model just trained
    out = run(
        "track.py",
        f"model.checkpoint={tmp_path}/run/model.pt",
        "env.episodes=2",
        "env.steps=5",
        "viz.episodes=1",
        "filter.num_particles=3",
        "threads=1",
        f"out={tmp_path}/track",
        f"hydra.run.dir={tmp_path}/hydra_track",
        cwd=tmp_path,
    )
    assert "wrote" in out and (tmp_path / "track" / "episode0.gif").exists()
    metrics = json.loads((tmp_path / "track" / "metrics.json").read_text())
    assert metrics["num_particles"] == 3 and metrics["figures"]["num_steps"] == 2 * 5  # 2 episodes x 5 steps


def test_pretrain_refuses_a_test_override_that_is_not_a_filter_setting_before_any_work(tmp_path):
    """test_overrides holds FilterConfig fields only: an architecture field (fixed by the weights) or
    a removed switch is refused when the job starts, naming test_overrides, before data is recorded."""
    for bad in ("+test_overrides.num_files=3", "+test_overrides.match_what_scale=0.5"):
        cmd = [sys.executable, str(ROOT / "examples" / "pretrain.py"), bad, f"data.path={tmp_path}/ds",
               f"out={tmp_path}/run", "logger=none", "progress=false", f"hydra.run.dir={tmp_path}/hydra"]
        res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert res.returncode != 0
        assert "test_overrides" in res.stderr and bad.split(".")[1].split("=")[0] in res.stderr, res.stderr[-2000:]
        assert not (tmp_path / "ds").exists()  # refused before recording


def test_pretrain_refuses_a_motion_context_without_the_background_before_any_work(tmp_path):
    """motion.context > 0 reads the background image: the sprite config (no background module) is
    refused when the job starts, naming motion.context, before data is recorded."""
    cmd = [sys.executable, str(ROOT / "examples" / "pretrain.py"), "motion.iterations=5", "motion.kind=step",
           "motion.context=8", f"data.path={tmp_path}/ds", f"out={tmp_path}/run", "logger=none", "progress=false",
           f"hydra.run.dir={tmp_path}/hydra"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0
    assert "motion.context > 0 needs motion.kind=step and a model with the background module" in res.stderr, res.stderr[-2000:]
    assert not (tmp_path / "ds").exists()


def test_plan_example_plans_and_draws_the_imagined_futures(tmp_path):
    """examples/plan.py with a tiny model and a reward head that pays for action 2: every step takes it,
    the GIF shows the futures over the frames, the summary holds the returns."""
    import imageio.v3 as iio

    from torchrl_swb.reward import RewardHead, save_reward_head

    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(num_actions=5))
    model.save(tmp_path / "model.pt")
    head = RewardHead.for_model(model, 5)
    with torch.no_grad():  # r = 3 * [a == 2]: rho reads only the action one-hot (the last 5 of its input)
        last = head.rho[-1]
        last.weight.zero_()
        last.bias.zero_()
        head.rho[-3].weight.zero_()
        head.rho[-3].bias.zero_()
        head.rho[0].weight.zero_()
        head.rho[0].bias.zero_()
        head.rho[0].weight[0, -5 + 2] = 1.0  # unit 0 of the first layer = [a == 2]
        head.rho[-3].weight[0, 0] = 1.0
        last.weight[0, 0] = 3.0
    save_reward_head(head, tmp_path / "head.pt")
    out = run("plan.py", f"model.checkpoint={tmp_path}/model.pt", f"model.reward_head={tmp_path}/head.pt",
              "env.episodes=1", "env.max_steps=4", "planner.num_futures=10", "planner.depth=2",
              "planner.num_particles=2", f"out={tmp_path}/plan", "threads=1", cwd=tmp_path)
    assert "mean return" in out
    summary = json.loads((tmp_path / "plan" / "summary.json").read_text())
    assert summary["episodes"][0]["steps"] == 4
    assert summary["episodes"][0]["actions"] == [2, 2, 2, 2]  # the only paid action, every step
    frames = iio.imread(tmp_path / "plan" / "episode0.gif", index=None)
    assert frames.shape[0] == 4 and frames.shape[1:3] == (128, 128)  # 32 px frames drawn 4x
    assert json.loads((tmp_path / "plan" / "summary.json").read_text())["planner"]["kind"] == "rs"
