"""Planning on the belief: true-simulator copies, the reward head, the imagination env and the planners.

The planners are checked on worlds whose best first action is known in closed form: a learned
world model whose reward head pays by action only, a maze whose agent stands next to the goal, and
a two-step "trap" world where only a tree over two action levels finds the better plan.
"""
import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv, check_env_specs

import torchrl_swb  # noqa: F401  (registers the envs)
from torchrl_swb import SWBConfig, SWBWorldModel, keys
from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
from torchrl_swb.imagination import ImaginationEnv
from torchrl_swb.planner import BeliefSimulator, MCTSPlanner, RandomShootingPlanner, TrueSimulator
from torchrl_swb.reward import (FileSet, RewardHead, belief_features, fit_reward_head, load_reward_head,
                                reward_transitions, save_reward_head)

A = 3


class ActionReward(RewardHead):
    """A reward head that pays ``values[a]`` whatever the belief: the expected return of a plan is closed form."""

    def __init__(self, model, values):
        d, c = belief_features(model, model.init_belief((1,), 1)).x.shape[-1], 0
        super().__init__(d, c, len(values))
        self.values = torch.tensor(values, dtype=torch.float32)

    def forward(self, now, action, nxt):
        return (action.float() * self.values).sum(-1)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny(num_actions=A)).eval()


# ------------------------------------------------------------------------------ true simulator
@pytest.mark.parametrize("env_id", ["swb/Maze-v0", "swb/FoodChase3D-v0"])
def test_simulation_copy_follows_the_env_rule_and_leaves_the_env_alone(env_id):
    env = gym.make(env_id, max_steps=40, image_size=32)
    try:
        env.reset(seed=4)
        core = env.unwrapped
        before = core.__dict__.copy()
        actions = np.random.default_rng(0).integers(core.action_space.n, size=30)
        sim = core.simulation(seed=11)
        sim_rewards = [sim.step(int(a)) for a in actions]
        # the env itself, given the same generator, pays the same rewards step by step (the copy is its rule)
        core._np_random = np.random.default_rng(11)
        core.timer.rng = core._np_random
        env_rewards = []
        for a in actions:
            _, r, term, trunc, _ = env.step(int(a))
            env_rewards.append((r, term, trunc))
        assert sim_rewards == env_rewards
        assert before["t"] == 0 and core.t == 30  # the copy did not advance the env
        with pytest.raises(ValueError, match="action"):
            sim.step(core.action_space.n)
    finally:
        env.close()


def test_true_simulator_planners_step_into_an_adjacent_goal():
    env = gym.make("swb/Maze-v0", max_steps=100)
    try:
        env.reset(seed=0)
        core = env.unwrapped
        goal = int(core.goals[0])
        into = [a for a in range(1, 5) if core.moves[goal, a] != goal]  # open neighbours of the goal
        a_in = into[0]
        reverse = {1: 2, 2: 1, 3: 4, 4: 3}[a_in]
        core.cell[0] = core.moves[goal, a_in]  # the agent one step from the goal; reverse walks in
        far = np.argsort(-np.abs(np.arange(core.maze_size ** 2) - goal))
        core.cell[1:] = [c for c in far if c not in (goal, core.cell[0])][:2]
        for planner in (RandomShootingPlanner(TrueSimulator(env), num_actions=5, num_futures=50, depth=3, seed=0),
                        MCTSPlanner(TrueSimulator(env), num_actions=5, num_futures=50, depth=3, seed=0)):
            assert planner.plan(None) == reverse
    finally:
        env.close()


class TrapWorld:
    """Two actions. Action 0 first pays 0.5, then nothing. Action 1 first pays 0, then action 1 pays
    +2 and action 0 pays -1. Random shooting scores a0 = 0 with 0.5 and a0 = 1 with gamma (2 - 1) / 2
    = 0.45 at gamma = 0.9 and picks 0; the best plan is (1, 1): 1.8."""

    class action_space:
        n = 2

    def simulation(self, seed=None):
        world = self

        class Sim:
            t, first = 0, None

            def step(self, a):
                self.t += 1
                if self.t == 1:
                    self.first = a
                    return (0.5 if a == 0 else 0.0), False, False
                if self.t == 2 and self.first == 1:
                    return (2.0 if a == 1 else -1.0), False, False
                return 0.0, False, False

        assert world is not None
        return Sim()


def test_mcts_finds_the_two_step_plan_random_shooting_cannot():
    rs = RandomShootingPlanner(TrueSimulator(TrapWorld()), num_actions=2, num_futures=4000, depth=2, gamma=0.9, seed=0)
    assert rs.plan(None) == 0
    assert rs.last_scores[0] == pytest.approx(0.5, abs=1e-6)
    assert rs.last_scores[1] == pytest.approx(0.45, abs=0.06)  # 2000 futures: std of the mean 0.02
    mcts = MCTSPlanner(TrueSimulator(TrapWorld()), num_actions=2, num_futures=64, depth=2, gamma=0.9, tree_depth=2,
                       wave=4, seed=0)
    assert mcts.plan(None) == 1


# ------------------------------------------------------------------------------ imagination env
def test_imagination_env_specs_and_first_step_equal_generate(tiny):
    head = RewardHead.for_model(tiny, A)
    env = ImaginationEnv(tiny, head, num_actions=A, num_particles=3, seed=0)
    check_env_specs(env)
    # a belief that has seen frames, with several leading dims
    g = torch.Generator().manual_seed(1)
    b = tiny.init_belief((2, 3), 4)
    for _ in range(3):
        px = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8, generator=g)
        b, _ = tiny.filter_step(b, px, torch.zeros(2, 3, dtype=torch.long), generator=g)
    a = torch.randint(A, (2, 3), generator=g)
    env.set_seed(7)
    td = env.reset(TensorDict({"belief": b}, batch_size=[2, 3]))
    td["action"] = a
    out = env.step(td)["next"]
    ref, _ = tiny.generate(b, 1, a.unsqueeze(-1), generator=torch.Generator().manual_seed(7))
    ref = ref[:, :, 0]
    for key in (keys.POSITION, keys.WHAT, keys.VELOCITY, keys.HIDDEN):
        torch.testing.assert_close(out["belief", keys.FILES, key], ref[keys.FILES][key])
    w = torch.softmax(b[keys.LOG_WEIGHTS], -1)
    expected = (w * head.predict(tiny, b, a, ref)).sum(-1, keepdim=True)
    torch.testing.assert_close(out["reward"], expected)


def test_generate_without_frames_gives_the_same_beliefs(tiny):
    b = tiny.init_belief((2,), 3)
    a = torch.randint(A, (2, 4))
    x, frames = tiny.generate(b, 4, a, generator=torch.Generator().manual_seed(3))
    y, none = tiny.generate(b, 4, a, generator=torch.Generator().manual_seed(3), render=False)
    assert none is None and frames.shape[:3] == (2, 4, 3)
    torch.testing.assert_close(x[keys.FILES][keys.POSITION], y[keys.FILES][keys.POSITION])
    aesmc = AESMCWorldModel(AESMCConfig.tiny(num_actions=A)).eval()
    ab = aesmc.init_belief((2,), 3)
    x, _ = aesmc.generate(ab, 4, a, generator=torch.Generator().manual_seed(3))
    y, none = aesmc.generate(ab, 4, a, generator=torch.Generator().manual_seed(3), render=False)
    assert none is None
    torch.testing.assert_close(x["latent"], y["latent"])


def test_imagination_env_refuses_mismatched_actions(tiny):
    with pytest.raises(ValueError, match="num_actions"):
        ImaginationEnv(tiny, RewardHead.for_model(tiny, A), num_actions=A + 1)
    with pytest.raises(ValueError, match="num_actions"):
        ImaginationEnv(tiny, RewardHead.for_model(tiny, A), num_actions=0)


# ------------------------------------------------------------------------------ planners on the learned model
@pytest.mark.parametrize("cls", [RandomShootingPlanner, MCTSPlanner])
def test_planners_pick_the_best_action_of_a_closed_form_reward(tiny, cls):
    values = [0.1, 1.0, -0.5]  # the first action's reward decides: every later step pays mean(values) in expectation
    env = ImaginationEnv(tiny, ActionReward(tiny, values), num_actions=A, seed=0)
    planner = cls(BeliefSimulator(env), num_actions=A, num_futures=60, depth=3, seed=0)
    td = TensorDict({"belief": tiny.init_belief((2,), 5)}, batch_size=[2])
    assert planner(td)["action"].tolist() == [1, 1]
    if cls is RandomShootingPlanner:  # closed form: values[a] + sum_d gamma^d E[values of uniform actions]
        mean = float(np.mean(values))
        for a in range(A):
            sd = np.std(values) * np.sqrt(sum(planner.gamma ** (2 * d) for d in (1, 2)) / 20)  # 20 futures per action
            assert float(planner.last_scores[a]) == pytest.approx(values[a] + mean * (0.95 + 0.95 ** 2), abs=4 * sd)


@pytest.mark.parametrize("K", [1, 10])
def test_every_k_simulates_the_same_number_of_futures(tiny, K):
    env = ImaginationEnv(tiny, ActionReward(tiny, [0.0, 1.0, 0.0]), num_actions=A, seed=0)
    sim = BeliefSimulator(env)
    seen = []
    step = sim.step
    sim.step = lambda state, actions: (seen.append(actions.shape[0]), step(state, actions))[1]
    for cls in (RandomShootingPlanner, MCTSPlanner):
        seen.clear()
        cls(sim, num_actions=A, num_futures=30, depth=4, seed=0).plan(tiny.init_belief((), K))
        assert sum(seen) == 30 * 4  # 30 futures of 4 steps, whatever K


def test_futures_start_from_particles_drawn_by_weight(tiny):
    env = ImaginationEnv(tiny, ActionReward(tiny, [0.0] * A), num_actions=A, seed=0)
    b = tiny.init_belief((), 4)
    b[keys.FILES][keys.POSITION] = torch.arange(4.0).view(4, 1, 1).expand(4, b[keys.FILES].shape[-1], 2).clone()
    b[keys.LOG_WEIGHTS] = torch.tensor([0.1, 0.6, 0.3, 0.0]).log()
    state = BeliefSimulator(env).start(b, 20000, torch.Generator().manual_seed(0))
    drawn = state["belief", keys.FILES, keys.POSITION][:, 0, 0, 0].long()
    share = torch.bincount(drawn, minlength=4).float() / 20000
    torch.testing.assert_close(share, torch.tensor([0.1, 0.6, 0.3, 0.0]), atol=0.015, rtol=0)  # 4.5 sd of a share


def test_planner_is_a_policy_a_rollout_runs(tiny):
    from torchrl_swb.envs import make_torchrl_env
    from torchrl_swb.transform import SWBTransform

    model = SWBWorldModel(SWBConfig.tiny(num_actions=5)).eval()
    imagine = ImaginationEnv(model, ActionReward(model, [0.0, 1.0, 0.0, 0.0, 0.0]), num_actions=5, seed=0)
    env = TransformedEnv(make_torchrl_env("swb/Maze-v0", image_size=32, max_steps=6),
                         SWBTransform(model, num_particles=2, seed=0))
    try:
        td = env.rollout(4, RandomShootingPlanner(BeliefSimulator(imagine), num_actions=5, num_futures=10, depth=2))
        assert (td["action"].argmax(-1) if td["action"].dim() > 1 else td["action"]).eq(1).all()
    finally:
        env.close()


def test_planner_arguments_are_checked(tiny):
    env = ImaginationEnv(tiny, RewardHead.for_model(tiny, A), num_actions=A)
    with pytest.raises(ValueError, match="num_futures"):
        RandomShootingPlanner(BeliefSimulator(env), num_actions=A, num_futures=2)
    with pytest.raises(ValueError, match="num_actions"):
        RandomShootingPlanner(BeliefSimulator(env), num_actions=A + 1)
    with pytest.raises(ValueError, match="tree_depth"):
        MCTSPlanner(BeliefSimulator(env), num_actions=A, depth=2, tree_depth=3)
    with pytest.raises(TypeError, match="simulator"):
        MCTSPlanner(env, num_actions=A)
    with pytest.raises(KeyError, match="belief"):
        RandomShootingPlanner(BeliefSimulator(env), num_actions=A)(TensorDict({}, batch_size=[]))


# ------------------------------------------------------------------------------ reward head
def _synthetic(n, D=6, N=3, A=3, seed=0):
    """Transitions whose reward is closed form: +1 when action 1 is taken and the first file's next x > 0,
    -1 when two active files are within 0.3 (a pair term), else 0."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, N, D, generator=g) * 2 - 1
    nx = x + 0.1 * torch.randn(n, N, D, generator=g)
    mask = torch.rand(n, N, generator=g) > 0.2
    a = torch.randint(A, (n,), generator=g)
    d = (nx[:, :, None, :2] - nx[:, None, :, :2]).norm(dim=-1) + torch.eye(N) * 9
    close = ((d < 0.3) & mask[:, :, None] & mask[:, None, :]).flatten(1).any(-1)
    r = torch.where(close, -1.0, torch.where((a == 1) & (nx[:, 0, 0] > 0) & mask[:, 0], 1.0, 0.0))
    ctx = torch.zeros(n, 0)
    return TensorDict({"now": {"x": x, "mask": mask, "context": ctx}, "next": {"x": nx, "mask": mask, "context": ctx},
                       "action": torch.nn.functional.one_hot(a, A).float(), "reward": r,
                       "episode": torch.arange(n) // 50}, batch_size=[n])


def test_reward_head_learns_a_closed_form_reward_far_better_than_a_constant(tmp_path):
    torch.manual_seed(0)
    data = _synthetic(12000)
    head = RewardHead(6, 0, 3, width=32)
    report = fit_reward_head(head, data, iterations=800, batch_size=256, lr=2e-3, progress=False)
    # the constant predictor's error is the reward's variance (0.23 here); measured 0.09 for the head (R2 0.61)
    assert report["mse"] < 0.6 * report["constant_mse"], report
    assert report["r2"] > 0.3
    assert report["test_transitions"] + report["train_transitions"] + report["validation_transitions"] == 12000
    path = save_reward_head(head, tmp_path / "head.pt", world="synthetic")
    loaded, meta = load_reward_head(path)
    assert meta == {"world": "synthetic"}
    b = data[:10]
    sets = lambda w: FileSet(b[w, "x"], b[w, "mask"], b[w, "context"])  # noqa: E731
    torch.testing.assert_close(loaded(sets("now"), b["action"], sets("next")), head(sets("now"), b["action"], sets("next")))


def test_reward_transitions_pair_each_step_with_its_action_and_reward(tiny):
    E, T = 2, 5
    px = torch.randint(0, 256, (E, T, 32, 32, 3), dtype=torch.uint8)
    act = torch.randint(A, (E, T))
    rew = torch.arange(E * T, dtype=torch.float32).view(E, T)
    valid = torch.ones(E, T, dtype=torch.bool)
    valid[1, 3:] = False  # an episode that ended early
    data = reward_transitions(tiny, px, act, rew, valid, num_actions=A, num_particles=2, progress=False)
    # steps 0..T-2 of episode 0 (4) and 0..2 of episode 1 (3), each for 2 particles
    assert len(data) == (4 + 3) * 2
    got = sorted(set(zip(data["reward"].tolist(), data["action"].argmax(-1).tolist())))
    want = sorted({(float(rew[e, t]), int(act[e, t])) for e in range(E) for t in range(T - 1) if valid[e, t]})
    assert got == want
    with pytest.raises(ValueError, match="actions"):
        reward_transitions(tiny, px, act[:, :2], rew, num_actions=A, progress=False)


def test_load_reward_head_refuses_another_file(tiny, tmp_path):
    tiny.save(tmp_path / "model.pt")
    with pytest.raises(ValueError, match="not a reward head file"):
        load_reward_head(tmp_path / "model.pt")


def test_imagination_env_runs_a_model_with_an_appearance_clock():
    """The clock's state is part of the belief the imagination env carries: its specs pass and the
    rollout holds the state."""
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(num_actions=A, appearance_clock_dim=4)).eval()
    env = ImaginationEnv(model, RewardHead.for_model(model, A), num_actions=A, num_particles=2, seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "belief", keys.FILES, keys.APPEARANCE_CLOCK].shape[-1] == 4


def test_imagination_env_runs_a_model_with_a_branch_motion_prior():
    """The branch motion's state is part of the belief the imagination env carries."""
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(num_actions=A, branch_motion=2, branch_motion_dim=3)).eval()
    env = ImaginationEnv(model, RewardHead.for_model(model, A), num_actions=A, num_particles=2, seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "belief", keys.FILES, keys.BRANCH_MOTION].shape[-2:] == (2, 3 + 3)
