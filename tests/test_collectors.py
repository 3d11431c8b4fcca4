"""Collector worker processes of the RL examples (``collector.num_workers``, ``collector.sync``;
examples/rl_common.py ``make_collector``): 2-worker smoke runs of examples/a2c.py and examples/dvrl.py,
an update reaching the workers' policy and DVRL world model (and a batch collected before the
weights were sent caught), the workers' seeds, and clear refusals naming the key."""
import functools
import importlib.util
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
from torchrl_swb.baselines.dvrl import refilter
from torchrl_swb.config import SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.transform import env_seeds

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
GAME = "swb/BranchingSpritesGame-v0"

#: examples/a2c.py's smoke run (its docstring), with two collector workers of one env each
A2C_SMOKE = [
    "world_model.random_init=true", "world_model.random_init_preset=tiny", "env.batched=serial", "env.num_envs=2",
    "env.max_steps=10", "collector.frames_per_batch=20", "collector.total_frames=200", "logger.num_test_episodes=2",
    "logger.progress=false", "threads=1",
]
#: examples/dvrl.py's smoke run (tests/test_dvrl.py's TINY)
DVRL_SMOKE = [
    "model.preset=tiny", "model.num_particles=3", "env.num_envs=2", "env.batched=serial", "env.max_steps=10",
    "collector.frames_per_batch=20", "collector.total_frames=200", "agent.embedding_dim=16", "agent.hidden_dim=32",
    "logger.num_test_episodes=2", "logger.test_interval=100", "logger.checkpoint_interval=100",
    "logger.progress=false", "threads=1",
]


def example(name: str):
    """examples/<name>.py loaded from its file, as ``python examples/<name>.py`` runs it (it imports
    rl_common from examples/ on sys.path: ``module.rl`` is that rl_common)."""
    if str(EXAMPLES) not in sys.path:
        sys.path.insert(0, str(EXAMPLES))
    spec = importlib.util.spec_from_file_location(f"{name}_example", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(script, *overrides, cwd):
    cmd = [sys.executable, str(EXAMPLES / script), *overrides]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


# ------------------------------------------------------------------------------------ smoke runs
def test_a2c_with_two_collector_workers(tmp_path):
    """MultiSyncCollector of 2 worker processes (1 env each, the SWB transform in each): the run ends
    (the workers end with it: a worker left running would keep the interpreter alive past the
    timeout), with every frame counted and a batch of 20 frames (10 steps of each worker's env)."""
    res = run("a2c.py", *A2C_SMOKE, "collector.num_workers=2", f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 200
    assert [e["frames"] for e in summary["eval_rewards"]] == [0, 200]
    # every batch holds both workers' ended 10-step episodes: one point and one update per 20 frames
    assert [p["frames"] for p in summary["train_reward_curve"]] == list(range(20, 201, 20))
    assert len(summary["losses"]) == 10
    assert all(math.isfinite(v) for losses in summary["losses"] for v in losses.values())
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["frames"] == 200 and ckpt["settings"]["collector"]["num_workers"] == 2


def test_dvrl_with_two_collector_workers(tmp_path):
    """DVRL with 2 workers: every batch is checked (check_worker_weights) to come from workers that
    filtered with the trainer's world model, and re-filtered with each worker's own draws; the run
    stops otherwise. So the run ending, with the world model trained, means every update reached them."""
    res = run("dvrl.py", *DVRL_SMOKE, "collector.num_workers=2", f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 200
    assert [e["frames"] for e in summary["eval_rewards"]] == [0, 100, 200]
    assert [p["frames"] for p in summary["train_reward_curve"]] == list(range(20, 201, 20))
    assert len(summary["losses"]) == 10
    for losses in summary["losses"]:
        assert {"loss_objective", "loss_elbo", "elbo", "world_model_grad_norm"} <= set(losses)
        assert all(math.isfinite(v) for v in losses.values()), losses
    trained = AESMCWorldModel.load(out / "world_model.pt")
    torch.manual_seed(0)  # the script seeds with env.seed = 0 before it builds the model
    initial = AESMCWorldModel(AESMCConfig.tiny()).state_dict()
    assert not any(torch.equal(v, initial[k]) for k, v in trained.state_dict().items())  # the world model trained


# ------------------------------------------------------------------------------------- weights
def test_an_update_reaches_the_workers_policy_and_world_model():
    """Two DVRL workers: the first batch is filtered with the trainer's world model and acted with its
    actor; after one update (joint_step), a batch collected before the weights are sent still carries
    the old weights (checksum, beliefs, log-probs), which check_worker_weights refuses; after
    ``update_policy_weights_(weights_dict=...)`` the workers' world model and actor are the trainer's:
    the checksums match and the trainer re-filters the workers' beliefs, with their draws, exactly."""
    dv = example("dvrl")
    rl = dv.rl
    torch.manual_seed(0)
    model = dv.build_world_model(preset="tiny")
    kwargs = dict(num_particles=2, max_steps=5)
    envs = rl.worker_env_factories(dv.make_worker_env, num_envs=2, num_workers=2, seed=0, env_id=GAME, model=model,
                                   batched="serial", **kwargs)
    eval_env, _ = dv.make_env(GAME, model, num_envs=1, batched="serial", record_draws=False, **kwargs)
    actor, critic = dv.make_actor_critic(model, eval_env.action_spec.n, eval_env.action_spec, embedding_dim=8,
                                         hidden_dim=8)
    a2c = A2CLoss(actor_network=actor, critic_network=critic)
    loss = dv.WorkerDVRLLoss(a2c, model, num_workers=2, value_estimator=GAE(gamma=0.9, lmbda=0.9, value_network=critic))
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)

    def replayed(batch) -> bool:  # the trainer's re-filter of each worker's rows equals the workers' beliefs
        return all(torch.allclose(refilter(model, rows, draw_states=dv.worker_draw_states(rows)).batch[
            "next", "belief", "latent"], rows["next", "belief", "latent"], atol=1e-5) for rows in batch.chunk(2, 0))

    def log_prob_gap(batch) -> float:  # the trainer's actor against the log-probs the workers' actors wrote
        with torch.no_grad():
            return float((actor.get_dist(batch.clone()).log_prob(batch["action"]) - batch["action_log_prob"]).abs().max())

    collector = None
    try:
        collector = rl.make_collector(envs, actor, frames_per_batch=10, total_frames=30, seed=0,
                                      worker_models={dv.WORLD_MODEL_ID: model})
        batches = iter(collector)
        first = next(batches)
        assert first.batch_size == (2, 5)  # worker 0's env, then worker 1's
        dv.check_worker_weights(first, model, num_workers=2, frames=10)
        assert replayed(first) and log_prob_gap(first) < 1e-5
        before = int(dv.model_checksum(model))
        with torch.no_grad():
            actor_before = [p.clone() for p in actor.parameters()]
        dv.joint_step(loss, optimizer, first, None, agent_params=list(a2c.parameters()),
                      world_model_params=list(model.parameters()), max_grad_norm=1.0, world_model_max_grad_norm=10.0)
        assert int(dv.model_checksum(model)) != before
        assert not all(torch.equal(a, b) for a, b in zip(actor_before, actor.parameters()))

        stale = next(batches)  # collected before the update was sent: the old weights, and the check says so
        assert set(stale["next", dv.WORLD_MODEL_CHECKSUM].reshape(-1).tolist()) == {before}
        with pytest.raises(RuntimeError, match=r"collector worker 0 filtered .* other world-model weights"):
            dv.check_worker_weights(stale, model, num_workers=2, frames=20)
        assert not replayed(stale) and log_prob_gap(stale) > 1e-4

        collector.update_policy_weights_(weights_dict={"policy": None, dv.WORLD_MODEL_ID: None})
        fresh = next(batches)
        dv.check_worker_weights(fresh, model, num_workers=2, frames=30)
        assert replayed(fresh) and log_prob_gap(fresh) < 1e-5
    finally:
        rl.close_run(collector, eval_env)


def test_model_checksum_is_exact():
    dv = example("dvrl")
    a, b = AESMCWorldModel(AESMCConfig.tiny()), AESMCWorldModel(AESMCConfig.tiny())
    b.load_state_dict(a.state_dict())
    assert dv.model_checksum(a).dtype == torch.int64 and int(dv.model_checksum(a)) == int(dv.model_checksum(b))
    with torch.no_grad():
        next(b.parameters()).view(-1)[0] += 1e-3  # one weight
    assert int(dv.model_checksum(a)) != int(dv.model_checksum(b))


# -------------------------------------------------------------------------------- seeds, settings
def test_worker_envs_get_the_seeds_of_a_one_process_run():
    """Worker w's env is seeded as env w * (num_envs // W) of a one-process SerialEnv; its set_seed
    returns the next worker's seed, which is how collector.set_seed chains the workers (the same seeds)."""
    rl = example("a2c").rl
    model = SWBWorldModel(SWBConfig.tiny())
    envs = rl.worker_env_factories(functools.partial(rl.make_env, GAME, model, num_particles=2, max_steps=5),
                                   num_envs=4, num_workers=2, seed=3, batched="serial")
    seeds = [f.keywords["seed"] for f in envs.factories]
    assert len(envs) == 2 and envs.envs_per_worker == 2 and envs.is_closed
    assert seeds == env_seeds(3, 4)[::2] and len(set(seeds)) == 2
    env = envs.factories[0]()
    try:
        assert tuple(env.batch_size) == (2,)
        assert env.set_seed(seeds[0]) == seeds[1]
    finally:
        env.close()


@pytest.mark.parametrize("name", ["a2c", "ppo", "dvrl", "a2c_minigrid"])
def test_shipped_configs_collect_in_this_process(name):
    rl = example("a2c").rl
    cfg = OmegaConf.load(EXAMPLES / f"{name}.yaml")
    if name == "a2c_minigrid":  # its defaults are a2c.yaml's
        cfg = OmegaConf.merge(OmegaConf.load(EXAMPLES / "a2c.yaml"), cfg)
    assert rl.collector_settings(cfg) == (1, True)
    del cfg.collector.num_workers, cfg.collector.sync  # a config of before these keys: the same
    assert rl.collector_settings(cfg) == (1, True)


@pytest.mark.parametrize("changes, message", [
    ({"collector.num_workers": 3}, "collector.num_workers=3 must divide env.num_envs=4"),
    ({"collector.num_workers": 8}, "collector.num_workers=8 must divide env.num_envs=4"),
    ({"collector.num_workers": 0}, "collector.num_workers must be a positive int (1: collect in this process), got 0"),
    ({"collector.num_workers": True}, "collector.num_workers must be a positive int"),
    ({"collector.num_workers": 2.0}, "collector.num_workers must be a positive int"),
    ({"collector.sync": "no"}, "collector.sync must be true or false, got 'no'"),
    ({"collector.num_workers": 2, "env.cache": "outputs/cache"}, "env.cache replays a recorded belief"),
])
def test_collector_settings_refuse_bad_values(changes, message):
    rl = example("a2c").rl
    cfg = OmegaConf.load(EXAMPLES / "a2c.yaml")
    for key, value in changes.items():
        OmegaConf.update(cfg, key, value)
    with pytest.raises(ValueError, match=re.escape(message)):
        rl.collector_settings(cfg)


def test_a2c_refuses_a_bad_num_workers_before_building_anything(tmp_path):
    res = run("a2c.py", *A2C_SMOKE, "collector.num_workers=3", f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode != 0
    assert "collector.num_workers=3 must divide env.num_envs=2" in res.stderr, res.stderr[-3000:]
    assert "UNTRAINED" not in res.stderr  # refused before the world model was built
    assert not (tmp_path / "run" / "summary.json").exists()


def test_dvrl_refuses_an_asynchronous_collector():
    dv = example("dvrl")
    cfg = OmegaConf.merge(OmegaConf.load(EXAMPLES / "dvrl.yaml"),
                          OmegaConf.from_dotlist(["collector.num_workers=2", "collector.sync=false"]))
    with pytest.raises(ValueError, match=r"collector.sync=false is refused by dvrl"):
        dv.check_settings(cfg)
    cfg.collector.sync = True
    dv.check_settings(cfg)  # 2 synchronous workers of 2 envs each: fine


def test_resume_of_a_checkpoint_from_before_the_collector_keys(tmp_path):
    """A checkpoint whose settings lack collector.num_workers / collector.sync ran with 1 / true: it
    resumes with them, and with more workers (a resumable change), but not asynchronously."""
    rl = example("a2c").rl
    actor, critic = nn.Linear(2, 2), nn.Linear(2, 1)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()])
    old = {"env": {"num_envs": 4}, "collector": {"frames_per_batch": 40, "total_frames": 100}}
    record = rl.RunRecord(tmp_path, backend="none", exp_name="run")
    rl.save_checkpoint(tmp_path / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer, frames=40,
                       world_model_config=None, settings=old, record=record)

    def resume(**collector):
        new = {"env": {"num_envs": 4}, "collector": {"frames_per_batch": 40, "total_frames": 100, **collector}}
        return rl.resume_run(tmp_path / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer,
                             record=rl.RunRecord(tmp_path, backend="none", exp_name="run", resume=True), settings=new)

    assert resume(num_workers=1, sync=True) == 40
    assert resume(num_workers=2, sync=True) == 40
    with pytest.raises(ValueError, match=re.escape("['collector.sync']")):
        resume(num_workers=1, sync=False)


def test_collector_throughput_reports_frames_per_second():
    rl = example("a2c").rl
    out = rl.collector_throughput(1, frames=40, overrides=[*A2C_SMOKE, "world_model.num_particles=2",
                                                           "model.embedding_dim=8", "model.hidden_dim=8"])
    assert out["frames"] == 40 and out["batches"] == 2 and out["num_workers"] == 1 and out["sync"]
    assert out["fps"] > 0 and out["startup_s"] > 0 and out["collect_s"] > 0
