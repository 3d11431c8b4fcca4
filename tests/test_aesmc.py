"""Behaviour and maths of the AESMC baseline (torchrl_swb/baselines/aesmc.py) on the tiny config."""
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import torchrl_swb  # noqa: F401  (registers the envs)
from torchrl_swb.baselines import AESMCConfig, AESMCWorldModel, PositionProbe, fit_probe, parameter_count
from torchrl_swb.baselines.aesmc import LATENT
from torchrl_swb.belief import gather_particles, normalize_log_weights, soft_resample
from torchrl_swb.config import SWBConfig
from torchrl_swb.model import ElboOutput, SWBWorldModel, as_image
from torchrl_swb.nn.renderer import gaussian_log_likelihood

torch.set_num_threads(1)
CFG = AESMCConfig.tiny()


def sprite_episodes(T=6, seed=0, n=2):
    """uint8 frames [n, T, 32, 32, 3] of Branching Sprites and their gt_position / gt_visible."""
    env = gym.make("swb/BranchingSprites-NoSpawn2-v0", image_size=32, max_steps=T + 1)
    frames, pos, vis = [], [], []
    for e in range(n):
        obs, info = env.reset(seed=seed + e)
        f, p, v = [obs], [info["gt_position"]], [info["gt_visible"]]
        for _ in range(T - 1):
            obs, _, _, _, info = env.step(0)
            f.append(obs), p.append(info["gt_position"]), v.append(info["gt_visible"])
        frames.append(np.stack(f)), pos.append(np.stack(p)), vis.append(np.stack(v))
    return (torch.as_tensor(np.stack(frames)), torch.as_tensor(np.stack(pos)).float(),
            torch.as_tensor(np.stack(vis)).bool())


def sprite_frames(T=6, seed=0, n=2):
    return sprite_episodes(T, seed, n)[0]


def gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return AESMCWorldModel(CFG)


def _normal_log_prob(z, loc, std):
    return torch.distributions.Normal(loc, std).log_prob(z).sum(-1)


def test_increment_is_the_sum_of_its_named_terms_and_each_term_is_its_density(model):
    """Δ = log p(x|z,h) + log p(z|h) - log q(z|h,x), each term recomputed from the networks."""
    px = sprite_frames(3)
    belief = model.init_belief([2], 3)
    for t in range(3):
        new, out = model.filter_step(belief, px[:, t], generator=gen(t))
        torch.testing.assert_close(out.log_increment, out.log_likelihood + out.log_prior - out.log_proposal)
        h_prev = gather_particles(belief["hidden"], out.ancestors)
        z = new[LATENT]
        x = as_image(px[:, t], 32)
        loc, std = model.prior(h_prev)
        torch.testing.assert_close(out.log_prior, _normal_log_prob(z, loc, std))
        e = model.encoder(x).unsqueeze(-2).expand(2, 3, CFG.embed_dim)
        loc, std = model.proposal(torch.cat((h_prev, e), -1))
        torch.testing.assert_close(out.log_proposal, _normal_log_prob(z, loc, std))
        rendered = model.decoder(torch.cat((z, h_prev), -1))
        torch.testing.assert_close(out.rendered, rendered)
        torch.testing.assert_close(out.log_likelihood, gaussian_log_likelihood(x.unsqueeze(-4), rendered, CFG.sigma))
        # the ELBO term, the new weights and the RNN update
        torch.testing.assert_close(out.elbo_term, torch.logsumexp(out.log_weights_prev + out.log_increment, -1))
        torch.testing.assert_close(new["log_weights"], normalize_log_weights(out.log_weights_prev + out.log_increment))
        torch.testing.assert_close(new["hidden"], model.rnn(z.reshape(6, -1), h_prev.reshape(6, -1)).view(2, 3, -1))
        belief = new


def test_determinism_by_seed(model):
    px = sprite_frames(3)
    runs = []
    for seed in (123, 123, 7):
        g = gen(seed)
        belief = model.init_belief([2], 3)
        for t in range(3):
            belief, _ = model.filter_step(belief, px[:, t], generator=g)
        runs.append(belief)
    assert (runs[0] == runs[1]).all()
    assert not torch.equal(runs[0][LATENT], runs[2][LATENT])
    a = model.elbo(px, num_particles=3, generator=gen(5)).elbo
    b = model.elbo(px, num_particles=3, generator=gen(5)).elbo
    assert torch.equal(a, b)


def test_elbo_improves_on_a_fixed_batch():
    torch.manual_seed(0)
    m = AESMCWorldModel(CFG)
    px = sprite_frames(4, n=2)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    with torch.no_grad():
        first = m.elbo(px, num_particles=3, generator=gen(0))
    for _ in range(30):
        loss = m.elbo(px, num_particles=3, generator=gen(0)).loss  # common random numbers
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = m.elbo(px, num_particles=3, generator=gen(0))
    before, after = first.elbo.mean().item(), last.elbo.mean().item()
    # the untrained decoder draws grey (about -1.5e5 nats per frame at sigma 0.05); 30 steps reached
    # +182 / -399 / +613 for torch seeds 0 / 1 / 2
    assert after > before + 1e5 and after > -5e3, (before, after)
    assert isinstance(last, ElboOutput)
    torch.testing.assert_close(last.loss, -last.elbo.mean())
    torch.testing.assert_close(last.elbo, last.terms.mean(-1))


@pytest.mark.parametrize("num_actions", [0, 3])
def test_every_parameter_gets_gradient_from_the_elbo(num_actions):
    torch.manual_seed(0)
    m = AESMCWorldModel(CFG.replace(num_actions=num_actions))
    px = sprite_frames(3)
    actions = torch.tensor([[0, 1, 2], [2, 0, 1]]) if num_actions else None
    m.elbo(px, actions, num_particles=3, generator=gen(0)).loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, f"no gradient reaches {name}"


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_arbitrary_batch_dims(model, batch):
    px = torch.randint(0, 256, (*batch, 32, 32, 3), dtype=torch.uint8)
    belief = model.init_belief(batch, 2)
    belief, out = model.filter_step(belief, px)
    assert belief.batch_size == (*batch, 2) and belief[LATENT].shape == (*batch, 2, CFG.latent_dim)
    assert out.elbo_term.shape == batch and out.rendered.shape == (*batch, 2, 3, 32, 32)
    future, frames = model.generate(belief, 2)
    assert future.batch_size == (*batch, 2, 2) and frames.shape == (*batch, 2, 2, 3, 32, 32)
    seq = torch.randint(0, 256, (*batch, 2, 32, 32, 3), dtype=torch.uint8)
    assert model.elbo(seq, num_particles=2).terms.shape == (*batch, 2)


def test_batch_dims_are_only_a_layout(model):
    """Filtering [2, 3] envs is filtering the same 6 envs flat, draw for draw."""
    px = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    b2, o2 = model.filter_step(model.init_belief([2, 3], 4), px, generator=gen(1))
    b1, o1 = model.filter_step(model.init_belief([6], 4), px.reshape(6, 32, 32, 3), generator=gen(1))
    torch.testing.assert_close(b2[LATENT].reshape(6, 4, -1), b1[LATENT])
    torch.testing.assert_close(o2.elbo_term.reshape(6), o1.elbo_term)


@pytest.mark.parametrize(
    "pixels, match",
    [
        (torch.zeros(2, 32, 32, 4, dtype=torch.uint8), "shape"),
        (torch.zeros(2, 64, 64, 3, dtype=torch.uint8), "shape"),
        (torch.zeros(2, 3, 32, 32, dtype=torch.int32), "dtype"),
        (torch.full((2, 3, 32, 32), float("nan")), "NaN"),
        (torch.full((2, 3, 32, 32), 2.0), r"\[0, 1\]"),
        (torch.zeros(3, 32, 32, 3, dtype=torch.uint8), "batch"),
    ],
)
def test_bad_pixels_are_refused_and_the_belief_is_untouched(model, pixels, match):
    belief, _ = model.filter_step(model.init_belief([2], 3), sprite_frames(1)[:, 0])
    before = belief.clone()
    with pytest.raises((ValueError, TypeError), match=match):
        model.filter_step(belief, pixels)
    assert (belief == before).all()


def test_actions_are_required_when_configured_and_reach_the_prior():
    torch.manual_seed(0)
    m = AESMCWorldModel(CFG.replace(num_actions=4))
    belief = m.init_belief([2], 2)
    px = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    with pytest.raises(ValueError, match="action is required"):
        m.filter_step(belief, px)
    with pytest.raises(ValueError, match=r"action must be in \[0, 4\)"):
        m.filter_step(belief, px, torch.tensor([1, 4]))
    _, a = m.filter_step(belief, px, torch.tensor([1, 3]), generator=gen(0))
    _, b = m.filter_step(belief, px, torch.nn.functional.one_hot(torch.tensor([1, 3]), 4).float(), generator=gen(0))
    _, c = m.filter_step(belief, px, torch.tensor([0, 0]), generator=gen(0))
    torch.testing.assert_close(a.log_increment, b.log_increment)  # int and one-hot agree
    assert not torch.allclose(a.log_prior, c.log_prior)


def test_plain_resampling_is_smc_soft_resample(model):
    """alpha = 1 (and the eval-mode default): the ancestors and weights are soft_resample's, draw for draw."""
    px = sprite_frames(2)
    belief, _ = model.filter_step(model.init_belief([2], 5), px[:, 0], generator=gen(0))
    assert not torch.allclose(belief["log_weights"], torch.full((2, 5), -math.log(5)))  # non-uniform
    anc, lw = soft_resample(belief["log_weights"], 1.0, gen(3))
    new, out = model.filter_step(belief, px[:, 1], alpha=1.0, generator=gen(3))
    assert torch.equal(out.ancestors, anc)
    torch.testing.assert_close(out.log_weights_prev, lw)
    torch.testing.assert_close(out.log_weights_prev, torch.full((2, 5), -math.log(5)))
    torch.testing.assert_close(new["log_weights"], normalize_log_weights(lw + out.log_increment))
    # training mode defaults to config.alpha, eval mode to 1
    anc6, lw6 = soft_resample(belief["log_weights"], CFG.alpha, gen(3))
    _, out6 = model.train().filter_step(belief, px[:, 1], generator=gen(3))
    assert torch.equal(out6.ancestors, anc6)
    torch.testing.assert_close(out6.log_weights_prev, lw6)
    _, out_eval = model.eval().filter_step(belief, px[:, 1], generator=gen(3))
    model.train()
    assert torch.equal(out_eval.ancestors, anc)
    # a belief with all its weight on particle 2: every particle descends from it
    degenerate = belief.clone()
    degenerate["log_weights"] = torch.log(torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])).expand(2, 5).clone()
    new, out = model.filter_step(degenerate, px[:, 1], alpha=1.0, generator=gen(4))
    assert torch.all(out.ancestors == 2)
    torch.testing.assert_close(out.log_weights_prev, torch.full((2, 5), -math.log(5)))
    # every particle proposed from particle 2's h: its prior scores every new latent
    loc, std = model.prior(degenerate["hidden"][:, 2:3].expand(2, 5, -1))
    torch.testing.assert_close(out.log_prior, _normal_log_prob(new[LATENT], loc, std))


def test_generate_rolls_the_prior_and_keeps_the_weights(model):
    px = sprite_frames(2)
    belief, _ = model.filter_step(model.init_belief([2], 3), px[:, 0], generator=gen(0))
    future, frames = model.generate(belief, 3, generator=gen(1))
    assert torch.equal(future["log_weights"], belief["log_weights"].unsqueeze(1).expand(2, 3, 3))
    # step 0: frame = decoder(z_1, h_0) and h_1 = GRU(z_1, h_0)
    z1, h0 = future[:, 0][LATENT], belief["hidden"]
    with torch.no_grad():
        torch.testing.assert_close(frames[:, 0], model.decoder(torch.cat((z1, h0), -1)))
        torch.testing.assert_close(future[:, 0]["hidden"], model.rnn(z1.reshape(6, -1), h0.reshape(6, -1)).view(2, 3, -1))
    again, frames2 = model.generate(belief, 3, generator=gen(1))
    assert torch.equal(frames, frames2)
    with pytest.raises(ValueError, match="steps"):
        model.generate(belief, 0)


def test_save_load_round_trip_and_refusals(tmp_path, model):
    path = model.save(tmp_path / "a.pt")
    loaded = AESMCWorldModel.load(path)
    assert loaded.config == model.config
    for (n, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), n
    px = sprite_frames(2)
    assert torch.equal(model.elbo(px, num_particles=2, generator=gen(0)).elbo,
                       loaded.elbo(px, num_particles=2, generator=gen(0)).elbo)
    with pytest.raises(ValueError, match="another config"):
        AESMCWorldModel.load(path, config=CFG.replace(latent_dim=9))
    SWBWorldModel(SWBConfig.tiny()).save(tmp_path / "swb.pt")
    with pytest.raises(ValueError, match="SWBWorldModel checkpoint, not an AESMCWorldModel"):
        AESMCWorldModel.load(tmp_path / "swb.pt")
    with pytest.raises(ValueError, match="not a torchrl_swb SWBWorldModel checkpoint"):
        SWBWorldModel.load(path)
    torch.save({"format": "torchrl_swb.AESMCWorldModel", "version": 99, "config": {}, "state_dict": {}}, tmp_path / "v.pt")
    with pytest.raises(ValueError, match="version"):
        AESMCWorldModel.load(tmp_path / "v.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a torchrl_swb AESMCWorldModel checkpoint"):
        AESMCWorldModel.load(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a torchrl_swb checkpoint"):
        AESMCWorldModel.load(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        AESMCWorldModel.load(tmp_path / "missing.pt")


def test_config_round_trip_and_refusals():
    cfg = AESMCConfig.sprites()
    assert AESMCConfig.from_dict(cfg.to_dict()) == cfg
    assert AESMCConfig.from_dict({**cfg.to_dict(), "encoder_channels": [4, 8, 8, 8]}).encoder_channels == (4, 8, 8, 8)
    with pytest.raises(ValueError, match="unknown AESMCConfig fields"):
        AESMCConfig.from_dict({"num_files": 4})
    with pytest.raises(ValueError, match="divisible by 2"):
        CFG.replace(encoder_channels=(8,) * 6)
    with pytest.raises(ValueError, match="alpha"):
        CFG.replace(alpha=0.0)
    with pytest.raises(ValueError, match="latent_dim"):
        CFG.replace(latent_dim=0)
    with pytest.raises(TypeError, match="AESMCConfig"):
        AESMCWorldModel(SWBConfig.tiny())
    with pytest.raises(ValueError, match="no object files"):
        AESMCWorldModel(CFG).init_belief([2], 3, 4)


@pytest.mark.parametrize("preset", ["sprites", "tiny"])
def test_matched_to_is_within_25_percent_of_swb(preset):
    swb = getattr(SWBConfig, preset)()
    cfg = AESMCConfig.matched_to(swb)
    n_swb = sum(p.numel() for p in SWBWorldModel(swb).parameters())
    n_aesmc = sum(p.numel() for p in AESMCWorldModel(cfg).parameters())
    assert abs(n_aesmc - n_swb) <= 0.25 * n_swb, (n_swb, n_aesmc)
    assert (cfg.image_size, cfg.sigma, cfg.num_particles, cfg.alpha) == (swb.image_size, swb.sigma, swb.num_particles, swb.alpha)
    if preset == "sprites":  # the preset is the matched config, and the docstring's counts hold
        assert cfg == AESMCConfig.sprites()
        assert (n_swb, n_aesmc) == (642_966, 643_855)
        assert parameter_count(AESMCWorldModel(CFG)) == 26_771


def test_probe_learns_and_the_model_is_frozen():
    torch.manual_seed(0)
    m = AESMCWorldModel(CFG)
    px, pos, vis = sprite_episodes(T=5, n=3)
    before = {n: p.detach().clone() for n, p in m.named_parameters()}
    m.train()
    fit = fit_probe(m, px, pos, vis, iterations=150, lr=3e-3, generator=gen(0), num_particles=3)
    assert fit.loss.shape == (150,)
    torch.testing.assert_close(fit.loss, fit.position_loss + fit.visibility_loss)
    # a tiny set of 15 (episode, step) pairs: the probe fits it well
    assert fit.loss[-10:].mean() < 0.2 * fit.loss[:5].mean(), (fit.loss[:5], fit.loss[-10:])
    assert fit.position_loss[-1] < 0.1
    for n, p in m.named_parameters():
        assert p.grad is None, n
        assert torch.equal(p, before[n]), n
    assert m.training  # the model's mode is restored
    # the probe's loss does not reach the model even from a belief built with gradients on
    belief, _ = m.filter_step(m.init_belief([3], 3), px[:, 0])
    assert belief[LATENT].requires_grad
    fit.probe.loss(belief, pos[:, 0], vis[:, 0]).loss.backward()
    assert all(p.grad is None for p in m.parameters())
    assert all(p.grad is not None for p in fit.probe.parameters())
    # per-particle read-outs for the KDE metrics
    positions = fit.probe.particle_positions(belief)
    assert positions.shape == (3, 3, 2, 2)
    files = fit.probe.as_files(belief)
    assert files.batch_size == (3, 3, 2) and torch.equal(files["id"][0, 0], torch.tensor([1, 2]))


def test_probe_loss_weighs_particles_and_masks_objects():
    """MSE weighted by the particle weights, over present (or visible) objects only; BCE over present ones."""
    probe = PositionProbe(2, 3, num_objects=2, width=8)
    belief = TensorDict({"log_weights": torch.log(torch.tensor([[0.75, 0.25]])), LATENT: torch.zeros(1, 2, 2),
                         "hidden": torch.zeros(1, 2, 3)}, [1, 2])
    out = probe(belief)
    gt = torch.tensor([[[0.5, -0.5], [0.1, 0.2]]])
    vis = torch.tensor([[True, False]])
    sq = (out.position - gt.unsqueeze(1)).square().sum(-1)  # [1, K, J]
    w = torch.tensor([0.75, 0.25])
    loss_all = probe.loss(belief, gt, vis)
    torch.testing.assert_close(loss_all.position, (w[:, None] * sq[0]).sum() / 2)
    loss_vis = probe.loss(belief, gt, vis, position_on="visible")
    torch.testing.assert_close(loss_vis.position, (w * sq[0, :, 0]).sum())
    absent = probe.loss(belief, gt, vis, torch.tensor([[True, False]]))
    torch.testing.assert_close(absent.position, loss_vis.position)
    with pytest.raises(ValueError, match="gt_visible must be a bool"):
        probe.loss(belief, gt, vis.float())
    with pytest.raises(ValueError, match="gt_position must be"):
        probe.loss(belief, gt[..., :1], vis)


def test_the_training_loop_trains_aesmc():
    """torchrl_swb.train.train takes the AESMC model (without the SPACE curriculum)."""
    from torchrl_swb.train import TrainConfig, train

    torch.manual_seed(0)
    m = AESMCWorldModel(CFG)
    data = TensorDict({"pixels": sprite_frames(4, n=2)}, [2, 4])
    log = train(m, data, TrainConfig(iterations=2, space_iterations=0, batch_size=2, seq_len=3, num_particles=2,
                                     log_every=1), progress=False)
    assert [row["phase"] for row in log] == ["elbo", "elbo"]
    with pytest.raises(RuntimeError, match="space_iterations=0"):
        train(m, data, TrainConfig(iterations=1, space_iterations=1, batch_size=2, seq_len=3), progress=False)
