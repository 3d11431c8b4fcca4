"""The game's RL pieces: true-state features, the reward rule, the computed rows, the belief cache."""
import functools

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_swb import SWBConfig, SWBWorldModel, keys
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.envs.branching_sprites import REWARD_TABLE, BranchingSpritesEnv
from torchrl_swb.game import (
    ACTION_REWARDS,
    CACHED_FILE_FIELDS,
    GAME_ID,
    ORACLE,
    CachedGameEnv,
    GameTruthTransform,
    GreedyOraclePolicy,
    UniformRandomPolicy,
    greedy_posterior_rewards,
    load_belief_cache,
    make_game_env,
    oracle_pieces,
    play,
    posterior_action_values,
    record_belief_cache,
    truth_episodes,
)


def _rule_by_loop(info) -> np.ndarray:
    """The game's rule written out sprite by sprite (the module docstring's words)."""
    r = np.zeros(9)
    for j in range(len(info["gt_present"])):
        if info["gt_present"][j] and not info["gt_visible"][j] and info["gt_edge"][j] >= 0:
            r[1 + info["gt_edge"][j]] += REWARD_TABLE[info["gt_color"][j]]
    return r


def test_reward_vector_is_the_rule_and_the_env_pays_it():
    env = BranchingSpritesEnv("game", max_steps=300)
    _, info = env.reset(seed=5)
    rng = np.random.default_rng(0)
    nonzero = 0
    for _ in range(300):
        from torchrl_swb.envs.branching_sprites import reward_vector

        rv = reward_vector(info["gt_visible"], info["gt_present"], info["gt_edge"], info["gt_color"])
        np.testing.assert_array_equal(rv, _rule_by_loop(info))
        a = int(rng.integers(9))
        _, reward, _, _, info = env.step(a)
        assert reward == rv[a]
        nonzero += int(np.any(rv != 0))
    assert nonzero > 50  # hidden sprites on the leaves are common: the check is not vacuous


def _live_steps(env, steps, policy):
    return env.rollout(steps, policy, auto_reset=True, break_when_any_done=False)


def test_oracle_features_hold_every_actions_reward():
    """The reward of action a >= 1 is sum_j present (1 - visible) sign e_j[a - 1], read off the features."""
    env = make_game_env(None, num_envs=2, seed=3, max_steps=120)
    try:
        td = _live_steps(env, 120, UniformRandomPolicy(seed=1))
    finally:
        env.close()
    f = td[ORACLE].reshape(*td.shape, 3, 14)
    visible, present, sign, edge = f[..., 2], f[..., 3], f[..., 4], f[..., 5:13]
    from_features = ((present * (1 - visible) * sign).unsqueeze(-1) * edge).sum(-2)  # [B, T, 8]
    torch.testing.assert_close(from_features, td[ACTION_REWARDS][..., 1:], rtol=0, atol=0)
    assert (td[ACTION_REWARDS][..., 0] == 0).all()
    # the env paid the stored reward of the action taken
    paid = td[ACTION_REWARDS].gather(-1, td["action"].unsqueeze(-1))
    torch.testing.assert_close(paid, td["next", "reward"], rtol=0, atol=0)


def test_greedy_ceiling_and_random_floor():
    """Greedy on the true rewards: >= 0 every episode, mean far above the uniform policy's (which
    is ~0: every colour pair pays +1 / -1 equally often). 8 episodes of 100 steps each."""
    env = make_game_env(None, num_envs=8, seed=11, max_steps=100)
    try:
        greedy = play(GreedyOraclePolicy(), env, max_steps=100)
        random = play(UniformRandomPolicy(seed=0), env, max_steps=100)
    finally:
        env.close()
    assert min(greedy) >= 0
    assert np.mean(greedy) > 8.0  # measured +17.9 +- 6.7 over 200 episodes
    assert abs(np.mean(random)) < 3.0  # measured +0.09 +- 2.07 over 200 episodes: 8 episodes' se ~0.73


def test_truth_transform_refuses_an_env_without_ground_truth():
    factory = functools.partial(make_torchrl_env, GAME_ID, ground_truth=False, max_steps=5)
    with pytest.raises(KeyError, match="ground_truth=True"):
        env = TransformedEnv(SerialEnv(1, factory), GameTruthTransform())
        try:
            env.reset()
        finally:
            env.close()


class _FixedActions(TensorDictModuleBase):
    """Plays a fixed [B, T] action table, one column per call."""

    def __init__(self, actions):
        super().__init__()
        self.in_keys, self.out_keys, self.actions, self.t = [], ["action"], actions, 0

    def forward(self, td):
        td.set("action", self.actions[:, self.t % self.actions.shape[1]].clone())
        self.t += 1
        return td


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny()).eval()


def test_cache_replays_the_live_env_bit_for_bit(tiny_model, tmp_path):
    B, T, K, seed = 2, 30, 3, 7  # T = 30: sprites hide after 15-30 visible steps, so some steps pay
    path = record_belief_cache(tmp_path / "cache", tiny_model, num_episodes=2 * B, num_particles=K, seed=seed,
                               num_envs=B, max_steps=T, pixels=True, progress=False)
    actions = torch.randint(9, (B, T), generator=torch.Generator().manual_seed(0))
    live = make_game_env(tiny_model, num_envs=B, num_particles=K, seed=seed, max_steps=T)
    replay = CachedGameEnv(path, num_envs=B, order="sequential")
    paying = 0
    try:
        for _ in range(2):  # two episodes per env: the second starts after a reset in both
            a = _live_steps(live, T, _FixedActions(actions))
            b = _live_steps(replay, T, _FixedActions(actions))
            for key in CACHED_FILE_FIELDS:
                for where in ((), ("next",)):
                    assert torch.equal(a.get((*where, keys.BELIEF, keys.FILES, key)),
                                       b.get((*where, keys.BELIEF, keys.FILES, key))), key
            assert torch.equal(a["next", keys.BELIEF, keys.LOG_WEIGHTS], b["next", keys.BELIEF, keys.LOG_WEIGHTS])
            assert torch.equal(a["next", "pixels"], b["next", "pixels"])
            assert torch.equal(a["next", "reward"], b["next", "reward"])
            assert torch.equal(a[ACTION_REWARDS], b[ACTION_REWARDS])
            paying += int((a[ACTION_REWARDS] != 0).sum())
            assert torch.equal(a["next", "truncated"], b["next", "truncated"])
            assert bool(b["next", "truncated"][:, -1].all()) and not bool(b["next", "truncated"][:, :-1].any())
            actions = actions.roll(1, 1)
    finally:
        live.close()
    assert paying > 0  # the reward comparison is not over zeros only (the game is seeded: the same on any CPU)
    check_env_specs(replay)


def test_cache_random_order_is_a_permutation_and_refusals(tmp_path):
    path = record_belief_cache(tmp_path / "c", None, num_episodes=5, num_envs=2, max_steps=3, progress=False)
    data = load_belief_cache(path)
    assert data.batch_size == torch.Size([5, 4]) and ORACLE in data.keys() and keys.BELIEF not in data.keys()
    env = CachedGameEnv(data, num_envs=1, order="random", seed=4)
    seen = [int(env.episode[0]) for _ in range(5) if env.reset() is not None]
    assert sorted(seen) == list(range(5))  # every episode once before any repeats
    with pytest.raises(ValueError, match="num_envs=6"):
        CachedGameEnv(data, num_envs=6)
    with pytest.raises(ValueError, match="exists"):
        record_belief_cache(path, None, num_episodes=2, num_envs=2, max_steps=3, progress=False)
    (path / "cache.json").unlink()
    with pytest.raises(FileNotFoundError, match="no complete belief cache"):
        load_belief_cache(path)
    with pytest.raises(ValueError, match="order must be"):
        CachedGameEnv(data, order="shuffled")


# ---------------------------------------------------------------- the posterior of the frames
@pytest.fixture(scope="module")
def game_episodes():
    return truth_episodes(60, seed=7000)


def test_posterior_values_are_the_expected_reward(game_episodes):
    """v_t(a) = E[r_t(a) | frames 0..t]: the true reward minus v has mean 0 given any value of v
    (each bucket within 4 standard errors), and where v is +-1 (position and colour both certain)
    the reward is exactly v. 60 episodes of 100 steps (measured on 200: 20,599 nonzero cells)."""
    g = game_episodes
    v = posterior_action_values(g["position"], g["visible"], g["present"], g["sign"])
    r = g["reward"]
    assert v.shape == r.shape
    nonzero = v[..., 1:] != 0
    assert nonzero.sum() > 3000  # hidden sprites on the leaves are common: not vacuous
    d = (r - v)[..., 1:][nonzero]
    assert abs(d.mean()) < 4 * d.std() / np.sqrt(d.size)
    checked = 0
    for value in (-0.5, -0.25, -0.125, 0.125, 0.25, 0.5):  # 1, 2 or 3 splits unseen
        cell = np.isclose(v[..., 1:], value)
        if cell.sum() < 200:
            continue
        err = r[..., 1:][cell] - value
        assert abs(err.mean()) < 4 * err.std() / np.sqrt(err.size) + 1e-9, value
        checked += 1
    assert checked >= 4
    certain = np.isclose(np.abs(v[..., 1:]), 1.0)
    assert certain.sum() > 100
    np.testing.assert_array_equal(r[..., 1:][certain], v[..., 1:][certain])
    # no expected reward where nothing hidden sits on the leaves
    assert (v[..., 0] == 0).all()


def test_posterior_reads_only_past_frames_and_seen_sprites(game_episodes):
    """Changing what the frames do not show (hidden sprites' positions and colours, the future)
    changes no value up to that point."""
    g = {k: v[:6] for k, v in game_episodes.items()}
    v = posterior_action_values(g["position"], g["visible"], g["present"], g["sign"])
    rng = np.random.default_rng(0)
    hidden = ~g["visible"]
    pos, sign = g["position"].copy(), g["sign"].copy()
    pos[hidden] = rng.uniform(-1, 1, size=pos[hidden].shape)
    sign[hidden] = -sign[hidden]
    np.testing.assert_allclose(posterior_action_values(pos, g["visible"], g["present"], sign), v, rtol=0, atol=1e-12)
    t = 40  # the future after t: anything
    pos, sign, vis = g["position"].copy(), g["sign"].copy(), g["visible"].copy()
    pos[:, t + 1:] = rng.uniform(-1, 1, size=pos[:, t + 1:].shape)
    sign[:, t + 1:] = rng.choice([-1.0, 1.0], size=sign[:, t + 1:].shape)
    vis[:, t + 1:] = rng.random(vis[:, t + 1:].shape) < 0.5
    np.testing.assert_allclose(posterior_action_values(pos, vis, g["present"], sign)[:, : t + 1], v[:, : t + 1],
                               rtol=0, atol=1e-12)


def test_greedy_posterior_between_the_floor_and_the_ceiling():
    """On the TorchRL env: the oracle features hold the posterior's inputs exactly; the greedy
    posterior never beats the greedy oracle on an episode, and collects far more than random.
    Measured over 200 episodes: greedy-oracle +18.52, greedy-posterior +9.39, random -0.04."""
    env = make_game_env(None, num_envs=8, seed=21, max_steps=100)
    try:
        td = _live_steps(env, 100, GreedyOraclePolicy())
    finally:
        env.close()
    position, visible, present, sign = oracle_pieces(td[ORACLE])
    np.testing.assert_allclose(position, td["gt_position"].numpy(), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(visible, td["gt_visible"].numpy())
    np.testing.assert_array_equal(present, td["gt_present"].numpy())
    np.testing.assert_array_equal(sign, REWARD_TABLE[td["gt_color"].numpy()])
    posterior = greedy_posterior_rewards(td[ORACLE], td[ACTION_REWARDS])
    greedy = td[ACTION_REWARDS].max(-1).values.sum(-1).numpy()
    assert (posterior <= greedy + 1e-6).all()
    assert posterior.mean() > 4.0  # 8 episodes' se ~2.2 around +9.4


def test_posterior_refuses_bad_input():
    pos, vis = np.zeros((5, 3, 2)), np.ones((5, 3), bool)
    with pytest.raises(ValueError, match="visible must have shape"):
        posterior_action_values(pos, vis[:, :2], vis, np.ones((5, 3)))
    with pytest.raises(ValueError, match=r"position must be \[\.\.\., T, J, 2\]"):
        posterior_action_values(np.zeros((5, 3)), vis, vis, np.ones((5, 3)))
    absent = vis.copy()
    absent[0, 1] = False
    with pytest.raises(ValueError, match="present is False"):
        posterior_action_values(pos, vis, absent, np.ones((5, 3)))
