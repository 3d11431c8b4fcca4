"""DVRL (torchrl_swb.baselines.dvrl, examples/dvrl.py): the AESMC belief encoder, re-filtering with
gradients (an exact replay of the collector's beliefs, episode boundaries included), the joint
task-aware loss (RL gradients reach every world-model parameter), a smoke run and clear errors."""
import functools
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import Compose, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
from torchrl_swb.baselines.dvrl import AESMCBeliefEncoder, DVRLLoss, DVRLTransform, refilter
from torchrl_swb.config import SWBConfig
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.model import SWBWorldModel

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
GAME = "swb/BranchingSpritesGame-v0"
K = 3
TINY = [
    "model.preset=tiny", f"model.num_particles={K}", "env.num_envs=2", "env.batched=serial", "env.max_steps=10",
    "collector.frames_per_batch=20", "collector.total_frames=200", "agent.embedding_dim=16", "agent.hidden_dim=32",
    "logger.num_test_episodes=2", "logger.test_interval=100", "logger.checkpoint_interval=100",
    "logger.progress=false", "threads=1",
]


def example():
    """examples/dvrl.py loaded from its file, as ``python examples/dvrl.py`` runs it (it then imports
    rl_common from examples/ on sys.path; installed, it is also ``torchrl_swb.examples.dvrl``)."""
    if str(EXAMPLES) not in sys.path:
        sys.path.insert(0, str(EXAMPLES))
    spec = importlib.util.spec_from_file_location("dvrl_example", EXAMPLES / "dvrl.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def random_belief(batch=(2,), k=5, model=None):
    c = (model or AESMCWorldModel(AESMCConfig.tiny())).config
    return TensorDict({"log_weights": torch.randn(*batch, k).log_softmax(-1),
                       "latent": torch.randn(*batch, k, c.latent_dim),
                       "hidden": torch.randn(*batch, k, c.hidden_dim)}, batch_size=(*batch, k))


def game_env(model, max_steps=(5, 7), seed=0):
    """A SerialEnv of the game with different episode lengths per env (resets fall apart) + DVRLTransform."""
    factories = [functools.partial(make_torchrl_env, GAME, ground_truth=False, image_size=32, max_steps=m)
                 for m in max_steps]
    transform = DVRLTransform(model, num_particles=K, seed=seed)
    env = TransformedEnv(SerialEnv(len(factories), factories), Compose(transform, RewardSum(), StepCounter()))
    env.set_seed(seed)
    return env, transform


def agent(model, env, aggregation="mean"):
    return example().make_actor_critic(model, env.action_spec.n, env.action_spec, embedding_dim=16, hidden_dim=32,
                                       aggregation=aggregation)


# ---------------------------------------------------------------------------------- encoder ---
@pytest.mark.parametrize("aggregation", ["mean", "weighted"])
def test_encoder_is_permutation_invariant_over_particles(aggregation):
    enc = AESMCBeliefEncoder.for_model(AESMCWorldModel(AESMCConfig.tiny()), 8, hidden=16, aggregation=aggregation)
    belief = random_belief((3,), k=6)
    perm = torch.randperm(6)
    permuted = belief[:, perm]  # every entry (weights, latent, hidden) moved together
    assert not torch.equal(permuted["latent"], belief["latent"])
    torch.testing.assert_close(enc.encode(permuted), enc.encode(belief))
    # one permutation per env (batched)
    per_env = torch.stack([belief[i, torch.randperm(6)] for i in range(3)])
    torch.testing.assert_close(enc.encode(per_env), enc.encode(belief))


@pytest.mark.parametrize("aggregation", ["mean", "weighted"])
def test_encoder_reads_the_weights(aggregation):
    enc = AESMCBeliefEncoder.for_model(AESMCWorldModel(AESMCConfig.tiny()), 8, hidden=16, aggregation=aggregation)
    belief = random_belief((2,), k=4)
    reweighted = belief.clone()
    reweighted["log_weights"] = belief["log_weights"][:, torch.tensor([1, 2, 3, 0])]  # same particles, other weights
    assert not torch.allclose(enc.encode(reweighted), enc.encode(belief), atol=1e-6)


def test_weighted_encoder_with_all_weight_on_one_particle_encodes_that_particle():
    """Closed form: Σ_k w_k g_k with w = one-hot(j) is g_j, i.e. the encoding of the K = 1 belief {particle j}."""
    enc = AESMCBeliefEncoder.for_model(AESMCWorldModel(AESMCConfig.tiny()), 8, hidden=16, aggregation="weighted")
    belief = random_belief((2,), k=5)
    belief["log_weights"] = torch.full((2, 5), -math.inf)
    belief["log_weights"][:, 3] = 0.0
    single = belief[:, 3:4].clone()
    torch.testing.assert_close(enc.encode(belief), enc.encode(single))


def test_encoder_errors_and_gradients():
    model = AESMCWorldModel(AESMCConfig.tiny())
    enc = AESMCBeliefEncoder.for_model(model, 8, hidden=16)
    with pytest.raises(TypeError, match="AESMC belief"):
        enc.encode(TensorDict({"files": torch.zeros(2, 3)}, [2, 3]))
    with pytest.raises(ValueError, match="latent / hidden sizes"):
        AESMCBeliefEncoder(5, 16).encode(random_belief(model=model))
    with pytest.raises(ValueError, match="aggregation"):
        AESMCBeliefEncoder(8, 16, aggregation="max")
    with pytest.raises(TypeError, match="AESMCWorldModel"):
        AESMCBeliefEncoder.for_model(SWBWorldModel(SWBConfig.tiny()))
    belief = random_belief(model=model).apply(lambda x: x.requires_grad_())
    enc.encode(belief).sum().backward()
    assert all(belief[k].grad is not None and belief[k].grad.abs().sum() > 0 for k in ("latent", "hidden", "log_weights"))


# -------------------------------------------------------------------------------- refilter ---
@pytest.mark.parametrize("num_actions", [0, 9])
def test_refilter_replays_the_collector_beliefs_with_gradients(num_actions):
    """With unchanged weights and the transform's recorded draws, re-filtering a Collector batch
    reproduces every stored belief (root and next, across episode boundaries that fall at different
    steps per env; with an action-conditioned model too), and the re-filtered beliefs carry
    gradients (except the detached first one)."""
    model = AESMCWorldModel(AESMCConfig.tiny(num_actions=num_actions))
    env, transform = game_env(model)
    collector = Collector(env, None, frames_per_batch=20, total_frames=60, auto_register_policy_transforms=False)
    transform.pop_draw_states()
    saw_partial_reset = False
    for batch in collector:
        states = transform.pop_draw_states()
        assert len(states) == batch.batch_size[-1] == 10
        assert not batch["belief", "latent"].requires_grad  # collection builds no graph
        out = refilter(model, batch, draw_states=states)
        for key in ("belief", ("next", "belief")):
            for leaf in ("log_weights", "latent", "hidden"):
                name = (key,) if isinstance(key, str) else key
                torch.testing.assert_close(out.batch[name + (leaf,)], batch[name + (leaf,)], rtol=1e-6, atol=1e-6)
        # episode boundaries: the steps after a done are the resets (step_count 0), step 0 is never re-filtered
        starts = batch["step_count"].squeeze(-1) == 0
        starts[:, 0] = False
        assert torch.equal(out.resets, starts)
        saw_partial_reset |= bool((out.resets[0] != out.resets[1]).any())
        assert out.elbo_terms.shape == (batch.numel() + int(out.resets.sum()),)
        torch.testing.assert_close(out.elbo, out.elbo_terms.mean())
        first = torch.autograd.grad(out.batch["belief", "latent"][:, 0].sum(), list(model.parameters()),
                                    allow_unused=True, retain_graph=True)
        assert all(g is None or not g.any() for g in first)  # b_0: the stored belief, detached
        assert out.batch["belief", "latent"].requires_grad and out.batch["next", "belief", "latent"].requires_grad
        assert not batch["belief", "latent"].requires_grad  # the input batch is not modified
    collector.shutdown()
    assert saw_partial_reset


def test_refilter_reset_step_is_a_fresh_filter_of_that_frame():
    """Without recorded draws (fresh ones): the belief at a reset step is filter_step(init_belief, frame)
    with the generator's state at that point, whatever the previous episode's belief was."""
    torch.manual_seed(0)
    model = AESMCWorldModel(AESMCConfig.tiny())
    env, transform = game_env(model, max_steps=(4,))
    with torch.no_grad():
        batch = env.rollout(6, break_when_any_done=False)  # reset after step 3
    g = torch.Generator().manual_seed(5)
    out = refilter(model, batch, generator=g)
    assert out.resets.tolist() == [[False, False, False, False, True, False]]
    g = torch.Generator().manual_seed(5)
    for t in range(4):  # the draws of steps 0..3, then the reset's
        model.filter_step(out.batch[:, t]["belief"], batch[:, t]["next", "pixels"], alpha=1.0, generator=g)
    fresh, _ = model.filter_step(model.init_belief([1], K), batch[:, 4]["pixels"], alpha=1.0, generator=g)
    for leaf in ("log_weights", "latent", "hidden"):
        torch.testing.assert_close(out.batch["belief", leaf][:, 4], fresh[leaf])
    # the old episode's last belief is not carried over
    assert not torch.allclose(out.batch["belief", "latent"][:, 4], out.batch["next", "belief", "latent"][:, 3])


def test_refilter_errors():
    model = AESMCWorldModel(AESMCConfig.tiny())
    env, transform = game_env(model, max_steps=(4,))
    transform.pop_draw_states()
    with torch.no_grad():
        batch = env.rollout(6, break_when_any_done=False)
    states = transform.pop_draw_states()
    with pytest.raises(ValueError, match="draw_states holds 5 generator states but the batch has T = 6"):
        refilter(model, batch, draw_states=states[:5])
    with pytest.raises(RuntimeError, match="out of step after step 1"):
        refilter(model, batch, draw_states=states[:2] + states[3:] + states[-1:])
    with pytest.raises(KeyError, match="'next', 'pixels'"):
        refilter(model, batch.exclude(("next", "pixels")), draw_states=states)
    with pytest.raises(TypeError, match="collected TensorDict"):
        refilter(model, {"pixels": 0})
    with pytest.raises(TypeError, match="AESMCWorldModel"):
        refilter(SWBWorldModel(SWBConfig.tiny()), batch)
    with pytest.raises(TypeError, match="DVRLTransform trains an AESMCWorldModel"):
        DVRLTransform(SWBWorldModel(SWBConfig.tiny()))
    with pytest.raises(ValueError, match="seed must be an int"):
        DVRLTransform(model, seed=None)


# ------------------------------------------------------------------------------------ loss ---
def make_loss(model, transform, actor, critic, elbo_coeff):
    a2c = A2CLoss(actor_network=actor, critic_network=critic, entropy_coeff=0.01, critic_coeff=0.5)
    gae = GAE(gamma=0.9, lmbda=0.95, value_network=critic, average_gae=True)
    return DVRLLoss(a2c, transform, elbo_coeff=elbo_coeff, value_estimator=gae)


def test_rl_loss_alone_trains_every_world_model_parameter_and_the_collector_follows():
    """Task-aware: with elbo_coeff = 0 the A2C loss alone gives every world-model parameter a gradient
    (through the re-filtered beliefs) and one Adam step changes all of them; the transform holds
    the very model, so the next batch is collected with the new weights (its replay with them is exact)."""
    torch.manual_seed(0)
    model = AESMCWorldModel(AESMCConfig.tiny())
    env, transform = game_env(model)
    actor, critic = agent(model, env)
    loss = make_loss(model, transform, actor, critic, elbo_coeff=0.0)
    optimizer = torch.optim.Adam(list(loss.parameters()), lr=1e-3)
    assert {id(p) for p in model.parameters()} <= {id(p) for p in loss.parameters()}
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    collector = Collector(env, actor, frames_per_batch=20, total_frames=40, auto_register_policy_transforms=False)
    transform.pop_draw_states()
    for i, batch in enumerate(collector):
        states = transform.pop_draw_states()
        if i == 1:  # collected after the update: the collector's filter used the updated weights
            replay = refilter(model, batch, draw_states=states)
            torch.testing.assert_close(replay.batch["next", "belief", "latent"], batch["next", "belief", "latent"],
                                       rtol=1e-6, atol=1e-6)
            break
        out = loss(batch, draw_states=states)
        assert float(out["loss_elbo"].detach()) == 0.0 and math.isfinite(float(out["elbo"]))
        optimizer.zero_grad()
        sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        no_grad = [k for k, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
        assert not no_grad, f"world-model parameters the RL loss does not reach: {no_grad}"
        optimizer.step()
        unchanged = [k for k, p in model.named_parameters() if torch.equal(p, before[k])]
        assert not unchanged, f"world-model parameters one update did not change: {unchanged}"
        assert transform.model is model and all(p.requires_grad for p in model.parameters())  # not frozen
    collector.shutdown()


def test_policy_gradient_alone_reaches_every_world_model_submodule():
    """The policy-gradient term by itself (no critic, no entropy, no ELBO) reaches the encoder,
    proposal, prior, decoder and GRU of the world model."""
    torch.manual_seed(0)
    model = AESMCWorldModel(AESMCConfig.tiny())
    env, transform = game_env(model)
    actor, critic = agent(model, env, aggregation="weighted")
    transform.pop_draw_states()
    with torch.no_grad():
        batch = env.rollout(10, actor, break_when_any_done=False)
    loss = make_loss(model, transform, actor, critic, elbo_coeff=0.0)
    out = loss(batch, draw_states=transform.pop_draw_states())
    out["loss_objective"].backward()
    for name in ("encoder", "proposal", "prior", "decoder", "rnn"):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0, name


def test_elbo_term_is_the_scaled_mean_filter_elbo():
    torch.manual_seed(0)
    model = AESMCWorldModel(AESMCConfig.tiny())
    env, transform = game_env(model)
    actor, critic = agent(model, env)
    transform.pop_draw_states()
    with torch.no_grad():
        batch = env.rollout(8, actor, break_when_any_done=False)
    states = transform.pop_draw_states()
    expected = refilter(model, batch, draw_states=states).elbo
    out = make_loss(model, transform, actor, critic, elbo_coeff=2.0)(batch, draw_states=states)
    torch.testing.assert_close(out["elbo"], expected.detach())
    torch.testing.assert_close(out["loss_elbo"], -2.0 * expected.detach() / (3 * 32 * 32))
    assert out["loss_elbo"].requires_grad
    with pytest.raises(ValueError, match="elbo_coeff"):
        DVRLLoss(out, transform, elbo_coeff=-1.0)
    with pytest.raises(TypeError, match="AESMCWorldModel or a DVRLTransform"):
        DVRLLoss(out, SWBWorldModel(SWBConfig.tiny()))


# ----------------------------------------------------------------------------------- script ---
def run(*overrides, cwd):
    cmd = [sys.executable, str(EXAMPLES / "dvrl.py"), *overrides]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_dvrl_example_smoke(tmp_path):
    res = run(*TINY, f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 200
    assert [e["frames"] for e in summary["eval_rewards"]] == [0, 100, 200]
    for e in summary["eval_rewards"]:
        assert len(e["episodes"]) == 2 and all(math.isfinite(r) for r in e["episodes"])
    assert [p["frames"] for p in summary["train_reward_curve"]] == list(range(20, 201, 20))
    assert len(summary["losses"]) == 10
    for losses in summary["losses"]:
        assert {"loss_objective", "loss_critic", "loss_entropy", "loss_elbo", "elbo", "grad_norm",
                "world_model_grad_norm"} <= set(losses)
        assert all(math.isfinite(v) for v in losses.values()), losses
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["frames"] == 200 and {"actor", "critic", "optimizer", "world_model"} <= set(ckpt)
    assert AESMCConfig.from_dict(ckpt["world_model_config"]) == AESMCConfig.tiny()
    trained = AESMCWorldModel.load(out / "world_model.pt")
    assert all(torch.equal(v, ckpt["world_model"][k]) for k, v in trained.state_dict().items())
    torch.manual_seed(0)  # the script seeds with env.seed = 0 before it builds the model
    initial = AESMCWorldModel(AESMCConfig.tiny()).state_dict()
    assert not any(torch.equal(v, initial[k]) for k, v in trained.state_dict().items())  # the world model trained
    assert not list(out.glob(".*.tmp-*"))  # atomic writes leave no temporary file
    assert list((out / "logs").rglob("*.csv"))
    # the belief picture of an evaluation episode (observations above the AESMC reconstruction) at each evaluation
    videos = out / "logs" / "dvrl" / "videos" / "eval"
    for frames in (0, 100, 200):
        gif, mp4 = videos / f"belief_{frames}.gif", videos / f"belief_{frames}.mp4"
        assert mp4.exists() or iio.imread(gif, index=None).shape == (10, 2 * 32 * 2 + 2, 32 * 2, 3)


@pytest.mark.parametrize("override, message", [
    ("model.preset=huge", "model.preset must be one of ('sprites', 'tiny'), got 'huge'"),
    ("loss.elbo_coeff=-1", "loss.elbo_coeff must be a finite number >= 0, got -1"),
])
def test_bad_config_value_is_a_clear_error(tmp_path, override, message):
    res = run(*TINY, override, f"logger.out={tmp_path}/run", cwd=tmp_path)
    assert res.returncode != 0
    assert message in res.stderr, res.stderr[-3000:]
    assert not (tmp_path / "run" / "summary.json").exists()


def test_build_world_model_errors_name_the_setting(tmp_path):
    ex = example()
    with pytest.raises(FileNotFoundError, match=r"model.checkpoint=.*missing.pt.*model.kind=aesmc"):
        ex.build_world_model(checkpoint=str(tmp_path / "missing.pt"))
    path = AESMCWorldModel(AESMCConfig.tiny()).save(tmp_path / "m.pt")
    assert ex.build_world_model(checkpoint=str(path)).config == AESMCConfig.tiny()
    with pytest.raises(ValueError, match="model.overrides"):
        ex.build_world_model(checkpoint=str(path), overrides={"latent_dim": 4})
    assert ex.build_world_model(preset="tiny", overrides={"num_actions": 9}).config.num_actions == 9
    assert ex.build_world_model(preset="sprites").config == AESMCConfig.matched_to(SWBConfig.sprites())
    with pytest.raises(ValueError, match=r"env.image_size=64 .* 32x32"):
        ex.make_env(GAME, AESMCWorldModel(AESMCConfig.tiny()), num_envs=1, batched="serial", image_size=64)


def test_shipped_config_is_consistent():
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(EXAMPLES / "dvrl.yaml")
    example().check_settings(cfg)
    a2c = OmegaConf.load(EXAMPLES / "a2c.yaml")
    # the same game and batches as a2c.py (whose belief caches DVRL cannot use: it trains its world model)
    a2c_env = {k: v for k, v in OmegaConf.to_container(a2c.env).items() if not k.startswith("cache")}
    assert OmegaConf.to_container(cfg.env) == a2c_env and cfg.collector == a2c.collector
    assert cfg.model.preset == "sprites" and cfg.model.num_particles == 10


def test_dvrl_resume_restores_the_world_model(tmp_path):
    """The jointly trained world model, the agent and the curves come back on ``resume=true``."""
    base = [*TINY, f"logger.out={tmp_path}/run"]
    first = run(*base, "collector.total_frames=100", cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    out = tmp_path / "run"
    part = json.loads((out / "summary.json").read_text())
    saved = torch.load(out / "checkpoint.pt", weights_only=True)["world_model"]
    # resumed with nothing left to do, the run writes back the world model it loaded (not a fresh one)
    same = run(*base, "collector.total_frames=100", "resume=true", cwd=tmp_path)
    assert same.returncode == 0, same.stderr[-3000:]
    rewritten = torch.load(out / "checkpoint.pt", weights_only=True)["world_model"]
    assert all(torch.equal(v, saved[k]) for k, v in rewritten.items())
    second = run(*base, "resume=true", cwd=tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resumed at 100 frames" in second.stdout
    whole = json.loads((out / "summary.json").read_text())
    assert whole["frames"] == 200 and whole["losses"][:5] == part["losses"] and len(whole["losses"]) == 10
    assert [e["frames"] for e in whole["eval_rewards"]] == [0, 100, 200]
    # the world model's Adam state went on from the checkpoint's 5 steps
    steps = {float(s["step"]) for s in torch.load(out / "checkpoint.pt", weights_only=True)["optimizer"]["state"].values()}
    assert steps == {10.0}
