"""The training loop (torchrl_swb/train.py): curriculum, checkpoints, exact resume."""
import pytest
import torch

from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.data import load_dataset, record_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import SequenceSampler, TrainConfig, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "ds"
    record_dataset("swb/BranchingSprites-NoSpawn2-v0", path, num_episodes=3, max_steps=8, num_envs=1,
                   env_kwargs={"image_size": 32}, progress=False)
    return load_dataset(path)


def small(**kw):
    base = dict(iterations=6, space_iterations=2, batch_size=2, seq_len=3, space_batch=3, num_particles=2,
                log_every=1, checkpoint_every_s=1e9)
    return TrainConfig(**{**base, **kw})


def test_resume_continues_exactly(dataset, tmp_path):
    torch.manual_seed(0)
    straight = SWBWorldModel(SWBConfig.tiny())
    init = {k: v.clone() for k, v in straight.state_dict().items()}
    hist_straight = train(straight, dataset, small(), progress=False)

    torch.manual_seed(0)
    part = SWBWorldModel(SWBConfig.tiny())
    part.load_state_dict(init)
    train(part, dataset, small(iterations=4), state_path=tmp_path / "state.pt", progress=False)
    resumed = SWBWorldModel(SWBConfig.tiny())
    hist = train(resumed, dataset, small(), state_path=tmp_path / "state.pt", resume=True, progress=False)

    assert [r["iteration"] for r in hist] == list(range(1, 7))
    assert [r["phase"] for r in hist] == ["space"] * 2 + ["elbo"] * 4
    for (name, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, msg=name)
    assert hist[-1]["objective"] == pytest.approx(hist_straight[-1]["objective"])


def test_resume_without_state_is_refused(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="resume"):
        train(SWBWorldModel(SWBConfig.tiny()), dataset, small(), state_path=tmp_path / "none.pt", resume=True,
              progress=False)


def test_sampler_windows_stay_inside_episodes(dataset):
    s = SequenceSampler(dataset, 3, 16, torch.Generator().manual_seed(0))
    batch = s.sample()
    assert batch.batch_size == (16, 3)
    # windows are contiguous steps of one episode: compare with the dataset rows they came from
    for b in range(16):
        matches = [
            (e, t) for e in range(3) for t in range(6)
            if torch.equal(dataset["pixels"][e, t : t + 3], batch["pixels"][b])
        ]
        assert matches
    with pytest.raises(ValueError, match="seq_len"):
        SequenceSampler(dataset, 9, 2, torch.Generator())


def test_sampler_gives_the_action_that_led_to_each_frame(tmp_path):
    """Frame t comes with a_{t-1} (the dataset stores a_t beside x_t), and 0 at an episode's start."""
    path = record_dataset("swb/Maze-v0", tmp_path / "maze", num_episodes=2, max_steps=12, num_envs=1,
                          env_kwargs={"image_size": 32}, progress=False, seed=3)
    data = load_dataset(path)
    assert data["action"].unique().numel() > 1
    s = SequenceSampler(data, 4, 64, torch.Generator().manual_seed(0))
    batch = s.sample()
    seen_start = False
    for b in range(64):
        (e, t), = [(e, t) for e in range(2) for t in range(9)
                   if torch.equal(data["pixels"][e, t : t + 4], batch["pixels"][b])][:1]
        expected = torch.cat([data["action"][e, t - 1 : t] if t > 0 else torch.zeros(1, dtype=data["action"].dtype),
                              data["action"][e, t : t + 3]])
        assert torch.equal(batch["action"][b], expected), (e, t)
        seen_start |= t == 0
    assert seen_start


def test_episode_medians_are_the_static_background():
    """A static scene with one square that moves every step: the per-pixel temporal median of the
    episode is the scene without the square (the warm-up's target)."""
    from tensordict import TensorDict

    E, T, S = 2, 7, 16
    static = torch.randint(0, 255, (E, S, S, 3), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    scene = static[:, None].expand(E, T, S, S, 3).clone()
    for t in range(T):
        scene[:, t, 2:4, 2 * t : 2 * t + 2] = 255  # the mover covers a pixel at most once in T = 7 steps
    ds = TensorDict({"pixels": scene, "valid": torch.ones(E, T, dtype=torch.bool)}, batch_size=[E, T])
    sampler = SequenceSampler(ds, 3, 2, torch.Generator().manual_seed(0))
    assert torch.equal(sampler.episode_medians(), static)
    frames, medians = sampler.frames(5, with_median=True)
    for f, m in zip(frames, medians):  # each frame comes with its own episode's median
        assert any(torch.equal(m, static[e]) for e in range(E))
        assert 0 < (f != m).any(-1).sum() <= 4  # they differ exactly on the 2 x 2 square


def test_background_warmup_trains_the_background_alone(dataset):
    """space_background_iterations: the first curriculum steps move only the background's
    parameters (no foreground cell is drawn), the later SPACE steps the encoder too."""
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(background=True))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    hist = train(model, dataset, small(iterations=2, space_iterations=2, space_background_iterations=2), progress=False)
    assert [r["phase"] for r in hist] == ["space", "space"]
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("background.") for k in changed), sorted(changed)[:5]
    assert any(k.startswith("background.render") for k in changed)
    train(model, dataset, small(iterations=3, space_iterations=3, space_background_iterations=2), progress=False)
    assert any(k.startswith("encoder.") and not torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_space_loss_background_only_scores_the_target():
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(background=True))
    x, target = torch.rand(3, 3, 32, 32), torch.rand(3, 3, 32, 32)
    out = model.space_loss(x, foreground=False, target=target, generator=torch.Generator().manual_seed(0))
    from torchrl_swb.nn.renderer import gaussian_log_likelihood
    assert torch.allclose(out.log_likelihood, gaussian_log_likelihood(target, out.reconstruction, model.config.sigma).mean())
    assert out.kl_pres == 0 and out.kl_what == 0
    full = model.space_loss(x, generator=torch.Generator().manual_seed(0))
    assert full.kl_pres > 0  # with the cells


def test_space_curriculum_trains_the_background_transition():
    """The curriculum's background takes two steps on each frame, so the prior's weights on
    z^bg_{t-1} get a gradient (with one step from z^bg_{-1} = 0 they got none, and the untrained
    transition cost -1.45e6 nats at the second frame of Food Chase episodes)."""
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(background=True))
    for foreground in (True, False):
        model.zero_grad()
        model.space_loss(torch.rand(3, 3, 32, 32), foreground=foreground).loss.backward()
        first = model.background.prior_mlp[0].weight.grad  # the layer that reads z^bg_{t-1}
        assert first is not None and first.abs().sum() > 0


def test_visibility_warmup_ties_visibility_to_the_match_for_the_first_elbo_steps(dataset):
    """visibility_warmup_iterations: the first ELBO steps run with FilterConfig.visibility_from_match
    (every file's visibility is its match), the later ones with the paper's filter, passed to
    elbo(); the model's own configs are never changed (nor what it saves)."""
    from torchrl_swb.train import TRAIN_FILTER, WARMUP_FILTER

    assert WARMUP_FILTER == FilterConfig(visibility_from_match=True) and TRAIN_FILTER == FilterConfig()
    torch.manual_seed(0)
    own = FilterConfig(wrap_x=True, hidden_lineage="own")  # the model's inference settings: not the trainer's
    model = SWBWorldModel(SWBConfig.tiny(), own)
    original = model.config
    seen = []
    elbo = model.elbo

    def spy(*args, **kwargs):
        out = elbo(*args, **kwargs)
        seen.append(kwargs.get("filter_config"))
        assert model.filter_config is own
        return out

    model.elbo = spy
    train(model, dataset, small(iterations=5, space_iterations=2, visibility_warmup_iterations=2), progress=False)
    assert [fc.visibility_from_match for fc in seen] == [True, True, False]
    assert seen == [WARMUP_FILTER, WARMUP_FILTER, TRAIN_FILTER]
    assert model.config is original and model.filter_config is own


def test_visibility_warmup_leaves_the_configs_alone_after_an_error(dataset):
    model = SWBWorldModel(SWBConfig.tiny())
    original, original_filter = model.config, model.filter_config

    def broken(*args, **kwargs):
        assert kwargs["filter_config"].visibility_from_match
        raise RuntimeError("boom")

    model.elbo = broken
    with pytest.raises(RuntimeError, match="boom"):
        train(model, dataset, small(iterations=3, space_iterations=1, visibility_warmup_iterations=5), progress=False)
    assert model.config is original and model.filter_config is original_filter


def test_space_kl_warmup_ramps_the_cells_kl_weight_after_the_background_warmup(dataset):
    """space_kl_warmup_iterations W: the j-th foreground curriculum step uses β = (j + 1) / W, then 1;
    the background-only steps before it are not weighted."""
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(background=True))
    calls = []
    space_loss = model.space_loss

    def spy(x, **kwargs):
        calls.append((kwargs.get("foreground", True), kwargs.get("kl_weight", 1.0)))
        return space_loss(x, **kwargs)

    model.space_loss = spy
    train(model, dataset, small(iterations=5, space_iterations=5, space_background_iterations=1,
                                space_kl_warmup_iterations=3), progress=False)
    assert calls == [(False, 1.0), (True, 1 / 3), (True, 2 / 3), (True, 1.0), (True, 1.0)]


def test_set_aside_logs_keeps_every_previous_run_and_leaves_a_fresh_folder(tmp_path):
    from torchrl_swb.train import set_aside_logs

    assert set_aside_logs(tmp_path, "pretrain") is None  # nothing there yet
    for run in (1, 2):
        scalars = tmp_path / "pretrain" / "scalars"
        scalars.mkdir(parents=True)
        (scalars / "elbo.csv").write_text(f"run {run}\n")
        moved = set_aside_logs(tmp_path, "pretrain")
        assert moved == tmp_path / f"pretrain.old{run}"
        assert not (tmp_path / "pretrain").exists()
    assert (tmp_path / "pretrain.old1" / "scalars" / "elbo.csv").read_text() == "run 1\n"
    assert (tmp_path / "pretrain.old2" / "scalars" / "elbo.csv").read_text() == "run 2\n"
