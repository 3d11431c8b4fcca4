"""Isolation: in a batched env wrapped by one SWBTransform, each env's beliefs are those of a
single-env run of the same env and seed (bit for bit), through the resets of the other envs.

Each env draws from its own generator, seeded from the transform's seed plus the seed TorchRL
gives that env (SWBTransform's "Seeding"), and only the envs that reset draw at a reset."""
import functools

import pytest
import torch
from torchrl._utils import seed_generator
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

from torchrl_swb.config import SWBConfig
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.transform import SWBTransform

GAME = "swb/BranchingSpritesGame-v0"
K, T = 3, 9
MAX_STEPS = (3, 12, 4)  # env 0 is done after steps 3, 6 and 9, env 2 after 4 and 8, env 1 never (within T)
SEED, TRANSFORM_SEED = 5, 11


def env_seeds(seed, n):
    """The seeds SerialEnv / ParallelEnv give their n envs on set_seed(seed) (TorchRL's chain)."""
    seeds = [seed]
    for _ in range(n - 1):
        seeds.append(seed_generator(seeds[-1]))
    return seeds


def factory(max_steps):
    return functools.partial(make_torchrl_env, GAME, ground_truth=False, image_size=32, max_steps=max_steps)


def policy(td):
    """A deterministic policy of each env's own frame (the same in a single env and in a batch)."""
    return td.set("action", td["pixels"].flatten(-3).long().sum(-1) % 9)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny(num_actions=9))


def _single(model, i, seed):
    env = TransformedEnv(factory(MAX_STEPS[i])(), SWBTransform(model, num_particles=K, seed=TRANSFORM_SEED))
    env.set_seed(seed)
    return env.rollout(T, policy, break_when_any_done=False)


@pytest.mark.parametrize("batched, n", [(SerialEnv, 3), (ParallelEnv, 2)])  # 2 workers: spawning is slow
def test_each_env_of_a_batch_is_its_single_env_run(model, batched, n):
    env = TransformedEnv(batched(n, [factory(m) for m in MAX_STEPS[:n]]),
                         SWBTransform(model, num_particles=K, seed=TRANSFORM_SEED))
    try:
        env.set_seed(SEED)
        td = env.rollout(T, policy, break_when_any_done=False)
    finally:
        env.close()
    done = td["next", "done"].squeeze(-1)
    assert done[0].sum() == 3 and not done[1].any() and (n < 3 or done[2].sum() == 2)  # partial resets happened
    for i, seed in enumerate(env_seeds(SEED, n)):
        single = _single(model, i, seed)
        assert (single["pixels"] == td["pixels"][i]).all()  # the same env and seed
        assert (single["belief"] == td["belief"][i]).all(), i
        assert (single["next", "belief"] == td["next", "belief"][i]).all(), i


def test_an_env_does_not_depend_on_the_batch_around_it(model):
    """Env 1 (seed s_1) in a batch of 3 and in a batch of 2 with other envs beside it: the same."""
    seeds = env_seeds(SEED, 3)
    runs = []
    for lengths in ((3, 12, 4), (5, 12)):
        env = TransformedEnv(SerialEnv(len(lengths), [factory(m) for m in lengths]),
                             SWBTransform(model, num_particles=K, seed=TRANSFORM_SEED))
        try:
            env.set_seed(SEED)
            runs.append(env.rollout(T, policy, break_when_any_done=False)[1])
        finally:
            env.close()
    assert (runs[0]["belief"] == runs[1]["belief"]).all()
    assert (runs[0]["belief"] == _single(model, 1, seeds[1])["belief"]).all()


def test_isolated_false_is_one_batched_filter_step_with_one_generator(model):
    """The faster opt-out: one shared generator seeded seed + s and one batched filter_step per step
    (env i's draws then depend on the batch: equal to a single-env run in distribution only)."""
    env = TransformedEnv(SerialEnv(2, [factory(20), factory(20)]),
                         SWBTransform(model, num_particles=K, seed=TRANSFORM_SEED, isolated=False))
    try:
        env.set_seed(SEED)
        td = env.rollout(3, policy, break_when_any_done=False)
    finally:
        env.close()
    g = torch.Generator().manual_seed(TRANSFORM_SEED + SEED)
    with torch.no_grad():
        belief, _ = model.filter_step(model.init_belief((2,), K), td["pixels"][:, 0], torch.zeros(2, dtype=torch.long),
                                      generator=g, alpha=1.0)
        assert (belief == td["belief"][:, 0]).all()
        for t in range(3):
            belief, _ = model.filter_step(belief, td["next", "pixels"][:, t], td["action"][:, t], generator=g, alpha=1.0)
            assert (belief == td["next", "belief"][:, t]).all()
