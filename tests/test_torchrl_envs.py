"""The package envs inside TorchRL: GymEnv, ParallelEnv (spawned workers), check_env_specs."""
import functools

import pytest
import torch
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, check_env_specs

import torchrl_swb  # noqa: F401
from torchrl_swb.envs import ENV_IDS, make_torchrl_env

SPRITES = [i for i in ENV_IDS if "BranchingSprites" in i]


@pytest.mark.parametrize("env_id", SPRITES)
def test_single_env_specs_with_ground_truth(env_id):
    env = make_torchrl_env(env_id, max_steps=12)
    check_env_specs(env)
    td = env.rollout(15, break_when_any_done=False)
    J = env._env.unwrapped.num_objects
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape == (15, 64, 64, 3)
    assert td["next", "gt_position"].shape == (15, J, 2)
    assert td["gt_present"].dtype == torch.bool
    # truncated exactly at max_steps, then auto-reset
    assert td["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [11]
    # the reset's ground truth is in the root of step 0 (read from the reset info)
    assert td[0]["gt_present"].any()


def test_plain_gymenv_module_prefix_form():
    env = GymEnv("torchrl_swb.envs:swb/BranchingSprites-NoSpawn2-v0", max_steps=5)
    assert env.rollout(3)["pixels"].shape == (3, 64, 64, 3)


def test_unknown_id_is_named():
    with pytest.raises(ValueError, match="env_id"):
        make_torchrl_env("swb/Nope-v0")


def test_parallel_env_spawned_workers_with_ground_truth():
    factory = functools.partial(make_torchrl_env, "swb/BranchingSpritesGame-v0", max_steps=10, segments=True)
    env = ParallelEnv(2, factory)
    try:
        env.set_seed(0)
        check_env_specs(env)
        td = env.rollout(12, break_when_any_done=False)
        assert td["next", "gt_segments"].shape == (2, 12, 3, 64, 64, 3)
        assert td["action"].dtype == torch.int64
        # the two workers are seeded differently
        assert not torch.equal(td["pixels"][0], td["pixels"][1])
    finally:
        env.close()


def test_serial_env_matches_single_envs():
    factory = functools.partial(make_torchrl_env, "swb/BranchingSprites-Spawn2-v0", max_steps=20)
    serial = SerialEnv(2, factory)
    serial.set_seed(3)
    torch.manual_seed(0)
    td = serial.rollout(8)
    serial.close()
    singles = [factory() for _ in range(2)]
    # SerialEnv seeds worker i with the seed the previous worker's set_seed returned
    seed = 3
    for i, e in enumerate(singles):
        seed = e.set_seed(seed)
    for i, e in enumerate(singles):
        actions = td["action"][i]
        r = e.reset()
        assert torch.equal(r["pixels"], td["pixels"][i, 0])
        for t in range(8):
            r["action"] = actions[t]
            r = e.step(r)
            assert torch.equal(r["next", "pixels"], td["next", "pixels"][i, t])
            r = r["next"]


def test_extra_info_keys_are_read():
    game = make_torchrl_env("swb/BranchingSpritesGame-v0", max_steps=6)
    td = game.rollout(4)
    assert td["next", "gt_edge"].shape == (4, 3) and td["gt_edge"].dtype == torch.int64
    reasoning = make_torchrl_env("swb/MazeReasoning-v0", max_steps=6)
    check_env_specs(reasoning)
    td = reasoning.rollout(4)
    base = reasoning._env.unwrapped
    assert td["next", "label"].shape == (4,)
    assert 0 <= int(td["next", "label"].min()) and int(td["next", "label"].max()) < base.num_classes
    assert int(td["next", "label"][-1]) == base.label()


def test_foodchase_and_billiards_extra_keys():
    for env_id, key in (("swb/FoodChase3D-v0", "gt_world_position"), ("swb/Billiards-v0", "gt_velocity")):
        env = make_torchrl_env(env_id, max_steps=5)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", key].shape == (3, env._env.unwrapped.num_objects, 2)
