"""examples/a2c.py and examples/ppo.py: smoke runs with tiny settings, a clear error when no world model
resolves, and a behavioural check that the stock A2C loss trains the actor through the belief embedding."""
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from torchrl_swb.config import SWBConfig
from torchrl_swb.model import SWBWorldModel

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
GAME = "swb/BranchingSpritesGame-v0"

#: shared tiny settings: an untrained 32-pixel model, K = 3, 2 envs, 10-step episodes
TINY = [
    "world_model.random_init=true", "world_model.random_init_preset=tiny", "world_model.num_particles=3",
    "env.num_envs=2", "env.max_steps=10", "collector.total_frames=200",
    "model.embedding_dim=16", "model.hidden_dim=32", "logger.num_test_episodes=2", "logger.test_interval=100",
    "logger.checkpoint_interval=100", "logger.progress=false", "threads=1",
]
PER_SCRIPT = {  # a2c runs the default ParallelEnv (spawned workers), ppo the in-process SerialEnv
    "a2c.py": ["collector.frames_per_batch=20", "env.batched=parallel"],  # one 10-step episode per env per batch
    "ppo.py": ["collector.frames_per_batch=40", "loss.mini_batch_size=20", "loss.ppo_epochs=2", "env.batched=serial"],
}


def rl_common():
    """The examples' helper module, loaded from its file as the scripts run it (``python examples/a2c.py``)."""
    spec = importlib.util.spec_from_file_location("rl_common", EXAMPLES / "rl_common.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def logged_frames(videos: Path, name: str, step: int):
    """The frames ``[T, H, W, 3]`` of a belief animation the csv logger got (torchrl_swb.viz.log_pictures:
    a GIF, or an mp4 where torchcodec is installed, whose frames are then not read: ``None``)."""
    import imageio.v3 as iio

    if (videos / f"{name}_{step}.mp4").exists():
        return None
    return iio.imread(videos / f"{name}_{step}.gif", index=None)


def run(script, *overrides, cwd):
    cmd = [sys.executable, str(EXAMPLES / script), *overrides]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("script", sorted(PER_SCRIPT))
def test_rl_example_smoke(script, tmp_path):
    res = run(script, *TINY, *PER_SCRIPT[script], f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert "UNTRAINED" in res.stderr  # the random-init warning is loud
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert {"frames", "eval_rewards", "train_reward_curve"} <= set(summary)
    assert summary["frames"] == 200
    # evaluation before training, at the first batch past every 100 frames, greedy episodes, finite rewards
    frames_per_batch = int(PER_SCRIPT[script][0].split("=")[1])
    expected = {"a2c.py": [0, 100, 200], "ppo.py": [0, 120, 200]}[script]  # ppo: batches of 40 end at 120
    assert [e["frames"] for e in summary["eval_rewards"]] == expected
    for e in summary["eval_rewards"]:
        assert len(e["episodes"]) == 2 and all(math.isfinite(r) for r in e["episodes"])
        assert e["mean"] == pytest.approx(sum(e["episodes"]) / 2)
    # every batch holds ended episodes (10-step episodes), so the training curve has one point per batch
    assert [p["frames"] for p in summary["train_reward_curve"]] == list(range(frames_per_batch, 201, frames_per_batch))
    assert len(summary["losses"]) == 200 // frames_per_batch
    for losses in summary["losses"]:
        assert {"loss_objective", "loss_critic", "loss_entropy", "grad_norm"} <= set(losses)
        assert all(math.isfinite(v) for v in losses.values()), losses
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["frames"] == 200 and {"actor", "critic", "optimizer"} <= set(ckpt)
    assert SWBConfig.from_dict(ckpt["world_model_config"]) == SWBConfig.tiny()
    assert not list(out.glob(".*.tmp-*"))  # atomic writes leave no temporary file
    assert list((out / "logs").rglob("*.csv"))  # the TorchRL csv logger wrote its scalars
    # ... and the belief picture of the first evaluation episode at every evaluation (10 steps, 32 px x 2)
    videos = out / "logs" / f"{script[:-3]}_swb" / "videos" / "eval"
    for frames in expected:
        animation = logged_frames(videos, "belief", frames)
        assert animation is None or animation.shape == (10, 2 * 32 * 2 + 2, 32 * 2, 3)
        assert (videos / f"belief_strip_{frames}.png").exists() or (videos / f"belief_strip_{frames}.mp4").exists()


def test_missing_world_model_is_a_clear_error(tmp_path):
    res = run("a2c.py", f"world_model.checkpoint={tmp_path}/missing.pt", f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode != 0
    assert "world_model.checkpoint=" in res.stderr and "missing.pt" in res.stderr
    assert "python examples/pretrain.py" in res.stderr and "random_init" in res.stderr
    assert not (tmp_path / "run" / "summary.json").exists()


def test_load_world_model_errors_name_the_setting(tmp_path):
    rl = rl_common()
    with pytest.raises(FileNotFoundError, match=r"world_model.pretrained='no_such_model'.*examples/pretrain.py"):
        rl.load_world_model(pretrained="no_such_model")
    with pytest.raises(FileNotFoundError, match="neither world_model.checkpoint nor world_model.pretrained"):
        rl.load_world_model()
    with pytest.raises(ValueError, match="random_init_preset"):
        rl.load_world_model(random_init=True, random_init_preset="maze")
    path = SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "m.pt")
    assert rl.load_world_model(checkpoint=str(path), pretrained="no_such_model").config == SWBConfig.tiny()


def test_make_env_refuses_another_image_size():
    rl = rl_common()
    model = SWBWorldModel(SWBConfig.tiny())
    with pytest.raises(ValueError, match=r"env.image_size=64 .* 32x32"):
        rl.make_env(GAME, model, num_envs=1, batched="serial", image_size=64)
    with pytest.raises(ValueError, match="env.batched"):
        rl.make_env(GAME, model, num_envs=1, batched="threads")


@pytest.mark.parametrize("name", ["a2c", "ppo"])
def test_shipped_configs_have_consistent_batch_sizes(name):
    cfg = OmegaConf.load(EXAMPLES / f"{name}.yaml")
    rl_common().check_batch_sizes(frames_per_batch=cfg.collector.frames_per_batch, num_envs=cfg.env.num_envs,
                                  total_frames=cfg.collector.total_frames)
    if name == "ppo":
        assert cfg.collector.frames_per_batch % cfg.loss.mini_batch_size == 0
    assert cfg.world_model.num_particles == 10 and cfg.env.id == GAME


def test_a2c_trains_the_actor_through_the_belief_embedding():
    """Stock Collector + GAE + A2CLoss on the fully observable game: the policy-gradient term alone
    (entropy off; the critic has its own encoder) moves every actor parameter, the belief encoder's
    included, while the frozen world model and the belief tensors carry no gradient."""
    rl = rl_common()
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny())
    model_before = {k: v.clone() for k, v in model.state_dict().items()}
    env = rl.make_env(GAME, model, num_envs=2, batched="serial", num_particles=3, max_steps=30, observable=True)
    actor, critic = rl.make_actor_critic(model.config, env.action_spec.n, env.action_spec, embedding_dim=16,
                                         hidden_dim=32)
    actor_before = {k: v.clone() for k, v in actor.named_parameters()}
    advantage = GAE(gamma=0.9, lmbda=0.95, value_network=critic, average_gae=True)
    loss_module = A2CLoss(actor_network=actor, critic_network=critic, entropy_bonus=False, entropy_coeff=0.0,
                          loss_critic_type="l2")
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=1e-2)
    collector = Collector(env, actor, frames_per_batch=40, total_frames=120, auto_register_policy_transforms=False)
    for batch in collector:
        assert not batch["belief", "files", "what"].requires_grad  # gradients stop at the belief
        with torch.no_grad():
            batch = advantage(batch)
        losses = rl.gradient_step(loss_module, optimizer, batch.reshape(-1), max_grad_norm=10.0)
        assert all(math.isfinite(v) for v in losses.values()), losses
        assert "loss_entropy" not in losses  # only loss_objective reaches the actor's parameters
    collector.shutdown()
    unchanged = [k for k, v in actor.named_parameters() if torch.equal(v, actor_before[k])]
    assert not unchanged, f"actor parameters the loss did not move: {unchanged}"
    assert any("file_mlp" in k for k in actor_before)  # the belief encoder's first layer is among them
    assert all(torch.equal(v, model_before[k]) for k, v in model.state_dict().items())  # frozen world model


def test_a2c_resume_continues_the_run(tmp_path):
    """100 frames, then ``resume=true`` up to 200: the curves of the first part are kept, Adam's step
    count goes on from the checkpoint's (10 updates in all), and another setting is refused by name."""
    base = [*TINY, *PER_SCRIPT["a2c.py"], "env.batched=serial", f"logger.out={tmp_path}/run"]
    first = run("a2c.py", *base, "collector.total_frames=100", cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    out = tmp_path / "run"
    part = json.loads((out / "summary.json").read_text())
    assert [e["frames"] for e in part["eval_rewards"]] == [0, 100]
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["frames"] == 100 and len(ckpt["record"]["losses"]) == 5

    changed = run("a2c.py", *base, "resume=true", "loss.gamma=0.5", cwd=tmp_path)
    assert changed.returncode != 0 and "['loss.gamma']" in changed.stderr, changed.stderr[-3000:]

    second = run("a2c.py", *base, "resume=true", cwd=tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resumed at 100 frames" in second.stdout
    whole = json.loads((out / "summary.json").read_text())
    assert whole["frames"] == 200
    assert [e["frames"] for e in whole["eval_rewards"]] == [0, 100, 200]
    assert whole["eval_rewards"][:2] == part["eval_rewards"]  # the first part's evaluations kept
    assert whole["wall_s"] > part["wall_s"]  # the wall clock adds up over the two parts
    assert whole["losses"][:5] == part["losses"] and len(whole["losses"]) == 10
    assert [p["frames"] for p in whole["train_reward_curve"]] == list(range(20, 201, 20))
    final = torch.load(out / "checkpoint.pt", weights_only=True)
    steps = {float(s["step"]) for s in final["optimizer"]["state"].values()}
    assert steps == {10.0}  # Adam went on from its 5 steps


def test_resume_without_a_checkpoint_is_a_clear_error(tmp_path):
    res = run("a2c.py", *TINY, *PER_SCRIPT["a2c.py"], "env.batched=serial", "resume=true",
              f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode != 0
    assert "resume=true but there is no checkpoint at" in res.stderr, res.stderr[-3000:]


def test_checkpoint_clock_by_frames_and_by_time(monkeypatch):
    rc = rl_common()
    now = [1000.0]
    monkeypatch.setattr(rc.time, "time", lambda: now[0])
    clock = rc.CheckpointClock(100, minutes=10)
    assert not clock.due(0, 80) and clock.due(80, 160) and not clock.due(160, 180)  # past 100 frames
    now[0] += 599
    assert not clock.due(180, 190)
    now[0] += 1
    assert clock.due(190, 195)  # 10 minutes after the last write
    assert not clock.due(195, 199)  # the clock restarted at that write
    never = rc.CheckpointClock(0, minutes=0)
    now[0] += 1e6
    assert not never.due(0, 10_000)


def test_close_run_closes_everything_even_when_a_step_fails():
    """The RL scripts' ``finally``: the collector shut down, every env not yet closed closed (None
    skipped), and the first error raised only after all of them."""
    rc = rl_common()
    calls = []

    class Env:
        def __init__(self, name, closed=False, fails=False):
            self.name, self.is_closed, self.fails = name, closed, fails

        def close(self):
            calls.append(self.name)
            self.is_closed = True
            if self.fails:
                raise RuntimeError(f"{self.name} failed")

    class Collector:
        def shutdown(self):
            calls.append("collector")
            raise OSError("pipe closed")

    with pytest.raises(OSError, match="pipe closed"):
        rc.close_run(Collector(), Env("train", fails=True), None, Env("eval"), Env("done", closed=True))
    assert calls == ["collector", "train", "eval"]
    rc.close_run(None, Env("again"))
    assert calls[-1] == "again"


def test_an_evaluation_logs_the_belief_picture_of_its_first_episode(tmp_path):
    """RunRecord.evaluate: the greedy episodes' rewards, and env 0's episode (5 steps) filtered again
    with the world model, as eval/belief (every step) and eval/belief_strip into the csv logger."""
    rc = rl_common()
    model = SWBWorldModel(SWBConfig.tiny())
    env = rc.make_env(GAME, model, num_envs=2, batched="serial", num_particles=2, max_steps=5)
    actor, _ = rc.make_actor_critic(model.config, env.action_spec.n, env.action_spec, embedding_dim=8, hidden_dim=8)
    try:
        record = rc.RunRecord(tmp_path, backend="csv", exp_name="run", belief_model=model, num_particles=2)
        mean = record.evaluate(40, actor, env, max_steps=5)
        silent = rc.RunRecord(tmp_path / "off", backend="csv", exp_name="run")  # no belief_model: no pictures
        silent.evaluate(40, actor, env, max_steps=5)
    finally:
        rc.close_run(None, env)
    assert record.eval_rewards == [{"frames": 40, "mean": mean, "episodes": record.eval_rewards[0]["episodes"]}]
    videos = tmp_path / "logs" / "run" / "videos" / "eval"
    animation = logged_frames(videos, "belief", 40)
    assert animation is None or animation.shape == (5, 2 * 32 * 2 + 2, 32 * 2, 3)
    assert sorted(p.name for p in videos.iterdir()) in (["belief_40.gif", "belief_strip_40.png"],
                                                        ["belief_40.mp4", "belief_strip_40.mp4"])
    assert not any((tmp_path / "off" / "logs" / "run" / "videos").iterdir())
    assert env.is_closed


@pytest.fixture(scope="module")
def truth_cache(tmp_path_factory):
    """A 10-step cache of the true state and the frames (no world model), partially observable."""
    from torchrl_swb.game import record_belief_cache

    return record_belief_cache(tmp_path_factory.mktemp("cache") / "truth", None, num_episodes=4, num_envs=2,
                               max_steps=10, pixels=True, progress=False)


CACHED = ["env.num_envs=2", "env.max_steps=10", "collector.frames_per_batch=20", "collector.total_frames=40",
          "logger.num_test_episodes=2", "logger.test_interval=20", "logger.progress=false", "threads=1",
          "model.embedding_dim=16", "model.hidden_dim=16"]


@pytest.mark.parametrize("agent", ["oracle", "lstm"])
def test_a2c_on_a_cache_without_world_model(agent, truth_cache, tmp_path):
    """The oracle row (true-state features) and the pixel LSTM train on a cache and evaluate live."""
    res = run("a2c.py", f"agent.input={agent}", f"env.cache={truth_cache}", *CACHED, f"logger.out={tmp_path}/run",
              cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 40 and [e["frames"] for e in summary["eval_rewards"]] == [0, 20, 40]
    assert all(math.isfinite(v) for losses in summary["losses"] for v in losses.values())
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["world_model_config"] is None  # no world model in these rows


def test_a2c_refuses_a_cache_of_other_settings(truth_cache, tmp_path):
    res = run("a2c.py", "agent.input=oracle", f"env.cache={truth_cache}", *CACHED, "env.observable=true",
              f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode != 0
    assert "env.cache=" in res.stderr and "observable" in res.stderr
    res = run("a2c.py", "agent.input=bogus", *CACHED, f"logger.out={tmp_path}/run2", cwd=tmp_path)
    assert res.returncode != 0 and "agent.input must be one of" in res.stderr
