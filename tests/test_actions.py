"""Actions are checked against the model: by the world models (filter_step), when SWBTransform is
attached to an env (the env's action space) and at each step, before the base env steps."""
import pytest
import torch
from torchrl.data import Bounded, Composite, MultiOneHot, OneHot
from torchrl.envs import Compose, GymEnv, StepCounter, TransformedEnv, check_env_specs

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
from torchrl_swb.config import SWBConfig
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.transform import SWBTransform

GAME = "swb/BranchingSpritesGame-v0"  # 9 actions (Categorical: int64 indices)
MAZE = "torchrl_swb.envs:swb/Maze-v0"  # 5 actions; GymEnv's default encoding is OneHot int64
A, B, K = 5, 2, 2


def swb(num_actions=A):
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny(num_actions=num_actions))


def aesmc(num_actions=A):
    torch.manual_seed(0)
    return AESMCWorldModel(AESMCConfig.tiny(num_actions=num_actions))


MODELS = {"swb": swb, "aesmc": aesmc}


def _step(model, action, seed=0):
    belief = model.init_belief((B,), K)
    pixels = torch.randint(0, 256, (B, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        return model.filter_step(belief, pixels, action, alpha=1.0, generator=torch.Generator().manual_seed(seed))[0]


def _onehot(index, dtype):
    return torch.nn.functional.one_hot(torch.as_tensor(index), A).to(dtype)


# ------------------------------------------------------------------------------ the world models
@pytest.mark.parametrize("name", MODELS)
def test_every_encoding_of_an_action_is_the_same_action(name):
    """Integer indices [*B] / [*B, 1] of any integer dtype and one-hots [*B, A] of any integer, bool
    or float dtype (float64 and TorchRL's int64 included) give the belief of the long index."""
    model = MODELS[name]()
    index = torch.tensor([3, 0])
    want = _step(model, index)
    encodings = [index.int(), index.to(torch.uint8), index.unsqueeze(-1), [3, 0]]
    encodings += [_onehot(index, dt) for dt in (torch.float32, torch.float64, torch.int64, torch.int32,
                                                 torch.uint8, torch.bool)]
    for action in encodings:
        got = _step(model, action)
        assert (got == want).all(), action


BAD_ONEHOTS = {
    "all zero": [[0, 0, 0, 0, 0], [1, 0, 0, 0, 0]],
    "two-hot": [[1, 1, 0, 0, 0], [1, 0, 0, 0, 0]],
    "x100": [[100, 0, 0, 0, 0], [1, 0, 0, 0, 0]],
    "negative": [[0, 0, 0, 0, 0], [-1, 0, 0, 0, 0]],
    "half": [[0.5, 0.5, 0, 0, 0], [1, 0, 0, 0, 0]],
    "nan": [[float("nan"), 0, 0, 0, 0], [1, 0, 0, 0, 0]],
}


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("kind, dtype", [(k, torch.float32) for k in BAD_ONEHOTS] +
                         [(k, torch.int64) for k in BAD_ONEHOTS if k not in ("half", "nan")])
def test_a_one_hot_that_is_not_one_1_and_zeros_is_refused(name, kind, dtype):
    model = MODELS[name]()
    action = torch.tensor(BAD_ONEHOTS[kind]).to(dtype)
    belief = model.init_belief((B,), K)
    before = belief.clone()
    with pytest.raises(ValueError, match=r"action must be .*one-hot \(2, 5\).*got torch\.(float32|int64) \(2, 5\) "
                                         r"whose row at batch index \(0,\) is") as err:
        model.filter_step(belief, torch.zeros(B, 32, 32, 3, dtype=torch.uint8), action)
    assert (belief == before).all()  # nothing was computed, the belief is unchanged
    assert str(action[0].tolist()) in str(err.value)  # the first offending row


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("index", [5, 7, -1])
def test_an_index_out_of_range_is_a_value_error(name, index):
    """Not torch's RuntimeError 'Class values must be smaller than num_classes': a ValueError that
    names the range and the offending value and where it is."""
    model = MODELS[name]()
    with pytest.raises(ValueError, match=rf"action must be in \[0, 5\) \(an int index .*\), got torch\.int64 \(2,\) "
                                         rf"with index {index} at batch index \(1,\)"):
        _step(model, torch.tensor([0, index]))


@pytest.mark.parametrize("name", MODELS)
def test_other_actions_are_refused_naming_what_came(name):
    model = MODELS[name]()
    with pytest.raises(ValueError, match=r"action must be .*got torch\.float32 \(2,\): a torch\.float32 index"):
        _step(model, torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match=r"got torch\.bool \(2,\)"):
        _step(model, torch.tensor([True, False]))
    with pytest.raises(ValueError, match=r"action must be an int index \(2,\) or \(2, 1\) in \[0, 5\), or a one-hot "
                                         r"\(2, 5\).*got torch\.int64 \(2, 3\)"):
        _step(model, torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="action is required"):
        _step(model, None)
    with pytest.raises(ValueError, match="action must be"):
        _step(model, "left")


def test_the_maze_models_action_is_torchrls_default_one_hot():
    """The self-contradicting 'must be int () or one-hot (5,), got torch.int64 (5,)' is gone."""
    model = swb()
    belief = model.init_belief((), K)
    model.filter_step(belief, torch.zeros(32, 32, 3, dtype=torch.uint8), torch.tensor([0, 0, 1, 0, 0]))


def test_one_action_models_read_index_0_and_one_hot_1():
    model = swb(num_actions=1)
    belief = model.init_belief((), K)
    px = torch.zeros(32, 32, 3, dtype=torch.uint8)
    for action in (torch.tensor(0), torch.tensor([0]), torch.tensor([1]), torch.tensor([1.0])):
        model.filter_step(belief, px, action, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"got torch\.int64 \(1,\) with 2 at \(0,\)"):
        model.filter_step(belief, px, torch.tensor([2]))


# ---------------------------------------------------------------------- the transform, attached
def test_a_model_of_another_action_count_is_refused_when_attached():
    """Today it attaches and check_env_specs dies with 'Class values must be smaller than num_classes'."""
    with pytest.raises(ValueError, match=r"the env has 9 actions .*Categorical with n=9.* num_actions=3"):
        TransformedEnv(make_torchrl_env(GAME, image_size=32), SWBTransform(swb(num_actions=3), num_particles=K))
    with pytest.raises(ValueError, match=r"the env has 5 actions .*OneHot with n=5.* num_actions=9"):
        TransformedEnv(GymEnv(MAZE, image_size=32), SWBTransform(swb(num_actions=9), num_particles=K))


def test_an_action_space_that_is_not_one_discrete_choice_is_refused():
    transform = SWBTransform(swb(), num_particles=K)
    for spec in (Bounded(-1.0, 1.0, (A,)), MultiOneHot(nvec=[2, 3]), Composite(other=OneHot(A))):
        with pytest.raises(ValueError, match=r"the model conditions on 5 actions but the env"):
            transform._check_action_spec(spec if isinstance(spec, Composite) else Composite(action=spec))
    transform._check_action_spec(Composite(action=OneHot(A)))  # fits


def test_a_model_without_actions_ignores_the_action_space():
    env = TransformedEnv(make_torchrl_env(GAME, image_size=32, max_steps=4), SWBTransform(swb(0), num_particles=K))
    check_env_specs(env)


def test_the_maze_model_on_the_one_hot_maze_env():
    env = TransformedEnv(GymEnv(MAZE, image_size=32, max_steps=4), SWBTransform(swb(), num_particles=K, seed=0))
    check_env_specs(env)
    assert env.rollout(5, break_when_any_done=False)["belief", "log_weights"].shape == (5, K)


# ----------------------------------------------------------------------- the transform, stepping
def _counting(base):
    """``base`` whose ``_step`` calls are counted (``base.step_calls``)."""
    base.step_calls = 0
    inner = base._step

    def counted(td):
        base.step_calls += 1
        return inner(td)

    base._step = counted
    return base


def _refused(env, base, action):
    td = env.reset()
    t0, belief = base._env.unwrapped.t, td["belief"].clone()
    td["action"] = action
    with pytest.raises(ValueError, match=r"SWBTransform refused the step \(the env did not step\): action must be"):
        env.step(td)
    assert base.step_calls == 0 and base._env.unwrapped.t == t0  # the base env did not step
    assert (td["belief"] == belief).all()


@pytest.mark.parametrize("action", [9, -1, 2.0])
def test_a_refused_index_leaves_the_base_env_unstepped(action):
    base = _counting(make_torchrl_env(GAME, image_size=32, max_steps=20))
    env = TransformedEnv(base, SWBTransform(swb(9), num_particles=K, seed=0))
    _refused(env, base, torch.tensor(action))
    td = env.reset()
    td["action"] = torch.tensor(8)
    env.step(td)  # a good one steps
    assert base.step_calls == 1 and base._env.unwrapped.t == 1


@pytest.mark.parametrize("kind", ["all zero", "two-hot", "x100", "negative"])
def test_a_refused_one_hot_leaves_the_base_env_unstepped(kind):
    base = _counting(GymEnv(MAZE, image_size=32, max_steps=20))
    transform = SWBTransform(swb(), num_particles=K, seed=0)
    env = TransformedEnv(base, Compose(StepCounter(), transform) if kind == "x100" else transform)
    _refused(env, base, torch.tensor(BAD_ONEHOTS[kind][0] if kind != "negative" else BAD_ONEHOTS[kind][1]))
