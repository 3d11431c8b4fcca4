"""SWBTransform against TorchRL's transform contract, and BeliefEncoder's invariances."""
import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv, check_env_specs

from torchrl_swb import keys
from torchrl_swb.agent import BeliefEncoder
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.transform import SWBTransform

GAME = "swb/BranchingSpritesGame-v0"
K = 3


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny())


def env_factory(max_steps=6):
    return functools.partial(make_torchrl_env, GAME, image_size=32, max_steps=max_steps)


def transformed_env(path, max_steps=6):
    """Picklable factory of an env with the transform inside (for ParallelEnv workers)."""
    return TransformedEnv(env_factory(max_steps)(), SWBTransform(SWBWorldModel.load(path), num_particles=K, seed=0))


def test_optional_file_fields_are_in_the_specs():
    """A config that adds belief entries (the spatial background, velocity_smooth) gets them into
    the specs too: check_env_specs passes and the rollout carries them."""
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(background=True, background_grid=4, background_dim=32),
                      FilterConfig(velocity_smoothing=0.8, imagination_velocity_std=0.02))
    env = TransformedEnv(env_factory()(), SWBTransform(m, num_particles=K, seed=0))
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["belief", "files", "velocity_smooth"].shape == (4, K, 3, 3)
    assert td["belief", "background"].shape == (4, K, 32)
    clock = SWBWorldModel(SWBConfig.tiny(appearance_clock_dim=5))  # the appearance clock's state
    env = TransformedEnv(env_factory()(), SWBTransform(clock, num_particles=K, seed=0))
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["belief", "files", "appearance_clock"].shape == (4, K, 3, 5)
    assert td["belief", "files", "appearance_clock"].abs().sum() > 0  # it runs
    motion = SWBWorldModel(SWBConfig.tiny(branch_motion=3, branch_motion_dim=4))  # the branch motion's state
    env = TransformedEnv(env_factory()(), SWBTransform(motion, num_particles=K, seed=0))
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td["belief", "files", "branch_motion"].shape == (4, K, 3, 3, 4 + 3)
    assert td["belief", "files", "branch_motion"].abs().sum() > 0


def test_single_env_specs_and_rollout(model):
    env = TransformedEnv(env_factory()(), SWBTransform(model, num_particles=K, seed=0))
    check_env_specs(env)
    td = env.rollout(8, break_when_any_done=False)
    assert td["belief", "files", "id"].shape == (8, K, 3)
    # the belief is carried: next belief of step t is the belief of step t + 1 (no reset between)
    done = td["next", "done"].squeeze(-1)
    for t in range(7):
        if not done[t]:
            assert (td["next", "belief"][t] == td["belief"][t + 1]).all()


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_outside_batched_envs(model, batched):
    base = batched(2, env_factory())
    env = TransformedEnv(base, SWBTransform(model, num_particles=K, seed=0))
    try:
        check_env_specs(env)
        td = env.rollout(5)
        assert td["belief", "log_weights"].shape == (2, 5, K)
    finally:
        env.close()


def test_inside_parallel_env(model, tmp_path):
    path = model.save(tmp_path / "m.pt")
    env = ParallelEnv(2, functools.partial(transformed_env, str(path)))
    try:
        check_env_specs(env)
        td = env.rollout(4)
        assert td["next", "belief", "files", "position"].shape == (2, 4, K, 3, 2)
    finally:
        env.close()


def test_compose_with_usual_transforms(model):
    env = TransformedEnv(env_factory()(), Compose(StepCounter(), SWBTransform(model, num_particles=K), RewardSum()))
    check_env_specs(env)
    td = env.rollout(4)
    assert "episode_reward" in td["next"].keys() and "step_count" in td.keys()


def test_belief_equals_filter_step_calls_with_the_same_seed(model):
    env = TransformedEnv(env_factory(max_steps=20)(), SWBTransform(model, num_particles=K, seed=7))
    td = env.rollout(5, break_when_any_done=False)
    g = torch.Generator().manual_seed(7)
    belief = model.init_belief((), K)
    belief, _ = model.filter_step(belief, td["pixels"][0], generator=g, alpha=1.0)
    assert (belief == td["belief"][0]).all()
    for t in range(5):
        belief, _ = model.filter_step(belief, td["next", "pixels"][t], generator=g, alpha=1.0)
        assert (belief == td["next", "belief"][t]).all()


#: a filter config whose settings change the beliefs of the tiny model on the game's frames
OTHER_FILTER = FilterConfig(match_distance_scale=0.05, match_distance_scale_hidden=(0.1, 0.3), wrap_x=True,
                            hidden_lineage="own", imagination_velocity_std=0.02)


def _filter_steps(model, td, seed, **kw):
    """The beliefs of model.filter_step over a rollout's frames, with the transform's seed and alpha."""
    g = torch.Generator().manual_seed(seed)
    belief, _ = model.filter_step(model.init_belief((), K, **kw), td["pixels"][0], generator=g, alpha=1.0, **kw)
    out = [belief]
    for t in range(td.shape[0]):
        belief, _ = model.filter_step(belief, td["next", "pixels"][t], generator=g, alpha=1.0, **kw)
        out.append(belief)
    return out


def test_transform_filter_config_is_the_filter_steps(model):
    """SWBTransform(filter_config=fc): its beliefs are filter_step's with fc (the same seed), not the
    model's own filter's; the model's filter_config is left as it was."""
    before = model.filter_config
    env = TransformedEnv(env_factory(max_steps=20)(), SWBTransform(model, num_particles=K, seed=7,
                                                                   filter_config=OTHER_FILTER))
    td = env.rollout(5, break_when_any_done=False)
    assert model.filter_config is before
    want = _filter_steps(model, td, 7, filter_config=OTHER_FILTER)
    assert (want[0] == td["belief"][0]).all()
    for t in range(5):
        assert (want[t + 1] == td["next", "belief"][t]).all()
    default = _filter_steps(model, td, 7)  # the model's own (default) filter on the same frames differs
    assert not all(torch.equal(a["files", keys.POSITION], b["files", keys.POSITION]) for a, b in zip(default, want))


def test_transform_filter_config_reaches_the_specs():
    """A filter config that adds a belief entry (velocity_smooth) on a model whose own does not:
    the transform's init_belief and specs carry it."""
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny())
    fc = FilterConfig(velocity_smoothing=0.8, imagination_velocity_std=0.02)
    env = TransformedEnv(env_factory()(), SWBTransform(m, num_particles=K, seed=0, filter_config=fc))
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td["belief", "files", "velocity_smooth"].shape == (3, K, 3, 3)
    assert "velocity_smooth" not in TransformedEnv(env_factory()(), SWBTransform(m, num_particles=K)).rollout(2)[
        "belief", "files"].keys()


def test_transform_refuses_a_bad_filter_config_at_construction(model):
    with pytest.raises(ValueError, match="match_carried_first"):  # needs a model trained with match_exclusive
        SWBTransform(model, filter_config=FilterConfig(match_carried_first=True))
    with pytest.raises(TypeError, match="FilterConfig"):
        SWBTransform(model, filter_config={"wrap_x": True})
    exclusive = SWBWorldModel(SWBConfig.tiny(match_exclusive=True))
    SWBTransform(exclusive, filter_config=FilterConfig(match_carried_first=True))  # that model can run it


def test_partial_reset_clears_only_that_env(model):
    # env 0 ends after 3 steps, env 1 after 50: one ParallelEnv, one belief per env
    factories = [env_factory(3), env_factory(50)]
    env = TransformedEnv(ParallelEnv(2, factories), SWBTransform(model, num_particles=K, seed=0))
    try:
        td = env.rollout(6, break_when_any_done=False)
    finally:
        env.close()
    done = td["next", "done"].squeeze(-1)
    assert done[0, 2] and not done[1].any()
    # env 1 keeps its belief across env 0's reset
    for t in range(5):
        assert (td["next", "belief"][1, t] == td["belief"][1, t + 1]).all()
    # env 0 starts a fresh belief after its reset: ids restart from the first frame
    assert not (td["next", "belief"][0, 2] == td["belief"][0, 3]).all()
    assert int(td["belief", keys.NEXT_ID][0, 3].max()) <= 1 + 3  # at most N ids after one frame


def test_replay_buffer_round_trip(model):
    env = TransformedEnv(env_factory()(), SWBTransform(model, num_particles=K, seed=0))
    td = env.rollout(6, break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(td)
    sample = rb[torch.arange(6)]
    assert (sample["belief"] == td["belief"]).all()
    assert (sample["next", "belief"] == td["next", "belief"]).all()


def test_collector_runs_with_the_transform(model):
    env = TransformedEnv(env_factory()(), SWBTransform(model, num_particles=K, seed=0))
    collector = Collector(env, policy=None, frames_per_batch=4, total_frames=8, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["belief", "log_weights"].shape == (4, K)


def test_forward_outside_an_env_explains(model):
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        SWBTransform(model)(TensorDict({"pixels": torch.zeros(32, 32, 3, dtype=torch.uint8)}, []))


def test_bad_inputs_are_refused(model):
    with pytest.raises(ValueError, match="image_size"):
        TransformedEnv(make_torchrl_env(GAME, max_steps=4), SWBTransform(model)).observation_spec
    with pytest.raises(ValueError, match="pixel key"):
        TransformedEnv(env_factory()(), SWBTransform(model, in_keys=["rgb"])).observation_spec
    with pytest.raises(TypeError, match="SWBWorldModel"):
        SWBTransform(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="num_particles"):
        SWBTransform(model, num_particles=0)


def test_model_is_frozen_by_default(model):
    SWBTransform(model)
    assert not model.training and not any(p.requires_grad for p in model.parameters())


# ------------------------------------------------------------------------------ BeliefEncoder
def _belief(model, steps=3, seed=0):
    env = TransformedEnv(env_factory(20)(), SWBTransform(model, num_particles=4, seed=seed))
    return env.rollout(steps)["next", "belief"][-1]


def test_encoder_is_permutation_invariant(model):
    belief = _belief(model)
    enc = BeliefEncoder(model.config, out_features=8)
    ref = enc.encode(belief)
    files_perm = belief.clone()
    files_perm["files"] = belief["files"][:, torch.tensor([2, 0, 1])]
    torch.testing.assert_close(enc.encode(files_perm), ref)
    particles_perm = belief[torch.tensor([3, 1, 0, 2])]
    torch.testing.assert_close(enc.encode(particles_perm), ref)


def test_encoder_ignores_inactive_files_and_sees_weights(model):
    belief = _belief(model)
    enc = BeliefEncoder(model.config, out_features=8)
    ref = enc.encode(belief)
    changed = belief.clone()
    inactive = changed["files", keys.ID] == 0
    changed["files", keys.POSITION][inactive] += 5.0
    torch.testing.assert_close(enc.encode(changed), ref)
    reweighted = belief.clone()
    reweighted[keys.LOG_WEIGHTS] = torch.log(torch.tensor([0.97, 0.01, 0.01, 0.01]))
    assert not torch.allclose(enc.encode(reweighted), ref)


def test_encoder_as_first_module_of_a_flat_agent(model):
    td = TensorDict({"belief": _belief(model)}, []).unsqueeze(0)
    enc = BeliefEncoder(model.config, out_features=8)
    agent = TensorDictModule(torch.nn.Linear(8, 9), in_keys=["belief_embedding"], out_keys=["logits"])
    out = TensorDictSequential(enc, agent)(td)
    assert out["logits"].shape == (1, 9)
    out["logits"].sum().backward()
    assert enc.file_mlp[0].weight.grad is not None


def test_aesmc_belief_through_the_transform_equals_filter_steps():
    """The unstructured baseline's belief is carried like SWB's: specs pass and the rolled-out
    beliefs are the model's own filter_step with the transform's seed."""
    from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel

    torch.manual_seed(0)
    aesmc = AESMCWorldModel(AESMCConfig.tiny())
    env = TransformedEnv(env_factory()(), SWBTransform(aesmc, num_particles=K, seed=3))
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(4, break_when_any_done=False)
    assert td["belief", "latent"].shape == (4, K, aesmc.config.latent_dim)
    g = torch.Generator().manual_seed(3)
    env2 = TransformedEnv(env_factory()(), SWBTransform(aesmc, num_particles=K, seed=3))
    env2.set_seed(0)
    td2 = env2.rollout(4, break_when_any_done=False)  # a fresh transform: check_env_specs drew from env's
    belief = aesmc.init_belief([], K)
    with torch.no_grad():
        for t in range(4):
            belief, _ = aesmc.filter_step(belief, td2["pixels"][t], alpha=1.0, generator=g)
            torch.testing.assert_close(belief["latent"], td2["belief", "latent"][t])
    with pytest.raises(ValueError, match="num_files"):
        SWBTransform(aesmc, num_files=4)
    with pytest.raises(ValueError, match="filter_config"):
        SWBTransform(aesmc, filter_config=FilterConfig())


# ------------------------------------------------------------------ attaching: a missing pixel key
def test_a_missing_pixel_key_is_refused_when_attached(model):
    """Not 'NoneType' object has no attribute 'to' at reset: the specs are computed lazily (reset
    reads none), so the transform checks the env when it is attached, directly, in a Compose, or
    appended later; the message names the key and lists the env's observation keys."""
    match = r"the env has no pixel key 'rgb' \(observation keys: \['pixels', .*\]\); set in_keys"
    with pytest.raises(ValueError, match=match):
        TransformedEnv(env_factory()(), SWBTransform(model, in_keys=["rgb"]))
    with pytest.raises(ValueError, match=match):
        TransformedEnv(env_factory()(), Compose(StepCounter(), SWBTransform(model, in_keys=["rgb"])))
    env = TransformedEnv(env_factory()(), StepCounter())
    with pytest.raises(ValueError, match=match):
        env.append_transform(SWBTransform(model, in_keys=[("rgb",)]))


# ---------------------------------------------------------------------------- seeding
def _seeded_rollout(env, seed, steps=5):
    env.set_seed(seed)
    return env.rollout(steps, break_when_any_done=False)


def test_set_seed_reseeds_the_transform(model):
    """env.set_seed(s) re-seeds the transform's generator with seed + s: the same seed twice gives
    the same beliefs (and pixels); another env seed, or another transform seed, other beliefs."""
    env = TransformedEnv(env_factory(max_steps=20)(), SWBTransform(model, num_particles=K, seed=7))
    a, b, c = _seeded_rollout(env, 0), _seeded_rollout(env, 0), _seeded_rollout(env, 1)
    assert (a["pixels"] == b["pixels"]).all()
    assert (a["belief"] == b["belief"]).all() and (a["next", "belief"] == b["next", "belief"]).all()
    assert not (a["belief", "log_weights"] == c["belief", "log_weights"]).all()
    # the rule: the generator restarts at seed + s (here 7 + 3), as filter_step calls with that seed show
    d = _seeded_rollout(env, 3)
    want = _filter_steps(model, d, 7 + 3)
    assert (want[0] == d["belief"][0]).all() and all((want[t + 1] == d["next", "belief"][t]).all() for t in range(5))
    other = TransformedEnv(env_factory(max_steps=20)(), SWBTransform(model, num_particles=K, seed=8))
    e = _seeded_rollout(other, 0)
    assert (e["pixels"] == a["pixels"]).all() and not (e["belief", "log_weights"] == a["belief", "log_weights"]).all()


def test_set_seed_of_a_batched_env_reseeds_the_transform(model):
    """Also without a transform seed (then seed 0 + s), and inside a Compose (as the RL examples)."""
    env = TransformedEnv(SerialEnv(2, [env_factory(3), env_factory(20)]),
                         Compose(SWBTransform(model, num_particles=K), RewardSum(), StepCounter()))
    try:
        a, b = _seeded_rollout(env, 4), _seeded_rollout(env, 4)
    finally:
        env.close()
    assert (a["pixels"] == b["pixels"]).all() and (a["next", "belief"] == b["next", "belief"]).all()
