"""The recurrent pixel baseline (CNN -> LSTMModule -> actor / critic): memory, resets, step mode vs
recurrent mode, learning a memory task with A2C, bad inputs, and a Collector + GAE + A2C smoke."""
import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import LSTMModule, set_recurrent_mode
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from torchrl_swb.baselines.pixel_lstm import (
    IS_INIT,
    LOGITS,
    LSTM_EMBEDDING,
    PIXEL_EMBEDDING,
    PIXELS,
    RECURRENT_C,
    RECURRENT_H,
    PixelEncoder,
    PixelLSTMConfig,
    make_lstm_actor_critic,
    recurrent_advantage,
    recurrent_loss,
)

S = 16  # side of the synthetic frames
TINY = PixelLSTMConfig(image_size=S, channels=(4,), embedding_dim=16, lstm_hidden=16, head_hidden=16)
OUTPUTS = ("action", "action_log_prob", LOGITS, LSTM_EMBEDDING, PIXEL_EMBEDDING, "state_value", "next")


def _lstm_of(module) -> LSTMModule:
    return next(m for m in module.modules() if isinstance(m, LSTMModule))


def _step_rollout(actor, frames, is_init, hidden=TINY.lstm_hidden):
    """Runs ``actor`` step by step (step mode) over frames [B, T, S, S, 3], as a collector does.

    The state fed to step t is the LSTM's ("next", state) of step t-1; where ``is_init`` it is
    zeroed first, as the TensorDictPrimer does on reset, so the stored root states of the returned
    [B, T] tensordict are exactly those a collected batch holds.
    """
    B, T = frames.shape[:2]
    h = torch.zeros(B, 1, hidden)
    c = torch.zeros(B, 1, hidden)
    steps = []
    for t in range(T):
        init = is_init[:, t]
        h = torch.where(init[:, :, None], 0.0, h)
        c = torch.where(init[:, :, None], 0.0, c)
        td = TensorDict({PIXELS: frames[:, t], IS_INIT: init, RECURRENT_H: h, RECURRENT_C: c}, [B])
        actor(td)
        h, c = td["next", RECURRENT_H], td["next", RECURRENT_C]
        steps.append(td)
    return torch.stack(steps, 1)


def _random_frames(B, T, generator=None):
    return torch.randint(0, 256, (B, T, S, S, 3), dtype=torch.uint8, generator=generator)


def _init_at(B, T, *steps):
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    for t in steps:
        is_init[:, t] = True
    return is_init


# --------------------------------------------------------------------------- 1. memory and resets
def test_state_carries_an_earlier_frame():
    actor, _, _ = make_lstm_actor_critic(3, config=TINY)
    frames = _random_frames(2, 5)
    perturbed = frames.clone()
    perturbed[:, 0] = 255 - perturbed[:, 0]
    is_init = _init_at(2, 5)
    with torch.no_grad():
        a = _step_rollout(actor, frames, is_init)
        b = _step_rollout(actor, perturbed, is_init)
    # step 3 sees the same frame, so its CNN embedding is unchanged ...
    torch.testing.assert_close(a[PIXEL_EMBEDDING][:, 3], b[PIXEL_EMBEDDING][:, 3], rtol=0, atol=0)
    # ... but its LSTM output differs: the change of frame 0 reached it through the state
    assert (a[LSTM_EMBEDDING][:, 3] - b[LSTM_EMBEDDING][:, 3]).abs().amax(-1).min() > 1e-4
    assert (a[LOGITS][:, 3] - b[LOGITS][:, 3]).abs().amax(-1).min() > 1e-6


@pytest.mark.parametrize("mode", ["step", "recurrent"])
def test_is_init_resets_the_state(mode):
    actor, _, _ = make_lstm_actor_critic(3, config=TINY)
    T, k = 7, 3
    g = torch.Generator().manual_seed(1)
    frames = _random_frames(2, T, g)
    frames[1, k:] = frames[0, k:]  # different prefixes, the same frames from k on
    is_init = _init_at(2, T, k)
    with torch.no_grad():
        out = _step_rollout(actor, frames, is_init)
        if mode == "recurrent":
            with set_recurrent_mode(True):
                out = actor(out.exclude(*OUTPUTS))
    emb, logits = out[LSTM_EMBEDDING], out[LOGITS]
    # the prefixes differ, so do the outputs before the reset
    assert (emb[0, :k] - emb[1, :k]).abs().amax(-1).min() > 1e-4
    # from the reset on: identical (tolerance 1e-6, float32 rounding only)
    torch.testing.assert_close(emb[0, k:], emb[1, k:], rtol=0, atol=1e-6)
    torch.testing.assert_close(logits[0, k:], logits[1, k:], rtol=0, atol=1e-6)


# --------------------------------------------------------------------- 2. step mode == recurrent
def test_step_mode_equals_recurrent_mode():
    actor, critic, _ = make_lstm_actor_critic(4, config=TINY)
    B, T = 3, 8
    frames = _random_frames(B, T)
    is_init = _init_at(B, T)
    is_init[0, 3] = is_init[1, 5] = is_init[1, 6] = True  # resets mid-sequence (row 2: none)
    with torch.no_grad():
        stepped = _step_rollout(actor, frames, is_init)
        batch = stepped.exclude(*OUTPUTS)
        with set_recurrent_mode(True):
            replayed = actor(batch.clone())
            values_rec = critic(batch.clone())["state_value"]
        values_step = critic(batch.clone())["state_value"]  # step mode, from the stored states
    torch.testing.assert_close(replayed[LOGITS], stepped[LOGITS], rtol=0, atol=1e-5)
    torch.testing.assert_close(replayed[LSTM_EMBEDDING], stepped[LSTM_EMBEDDING], rtol=0, atol=1e-5)
    torch.testing.assert_close(values_rec, values_step, rtol=0, atol=1e-5)
    # recurrent mode really replays from the first stored state: with the stored states of the
    # later steps zeroed it gives the same logits (step mode, which reads them, does not)
    blanked = batch.clone()
    blanked[RECURRENT_H][:, 1:] = 0
    blanked[RECURRENT_C][:, 1:] = 0
    with torch.no_grad():
        with set_recurrent_mode(True):
            torch.testing.assert_close(actor(blanked.clone())[LOGITS], stepped[LOGITS], rtol=0, atol=1e-5)
        assert (actor(blanked.clone())[LOGITS] - stepped[LOGITS]).abs().max() > 1e-4


# ------------------------------------------------------------- 3. learning a memory task (A2C)
T_TASK = 4


def _cue_frames(cues):
    """Frame 0: the left half white (cue 0) or the right half (cue 1); every later frame blank."""
    frames = torch.zeros(cues.shape[0], T_TASK, S, S, 3, dtype=torch.uint8)
    frames[cues == 0, 0, :, : S // 2] = 255
    frames[cues == 1, 0, :, S // 2 :] = 255
    return frames


def _task_batch(actor, cues, memoryless):
    """One collected [B, T] batch of the cue task: reward 1 at the last step iff action == cue."""
    B = cues.shape[0]
    frames = _cue_frames(cues)
    is_init = torch.ones(B, T_TASK, 1, dtype=torch.bool) if memoryless else _init_at(B, T_TASK)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        batch = _step_rollout(actor, frames, is_init)
    done = torch.zeros(B, T_TASK, 1, dtype=torch.bool)
    done[:, -1] = True
    reward = torch.zeros(B, T_TASK, 1)
    reward[:, -1, 0] = (batch["action"][:, -1] == cues).float()
    batch["next"].update(
        {
            PIXELS: torch.cat([frames[:, 1:], torch.zeros_like(frames[:, :1])], 1),
            IS_INIT: torch.zeros_like(is_init),
            "reward": reward,
            "done": done,
            "terminated": done.clone(),
            "truncated": torch.zeros_like(done),
        }
    )
    return batch


def _greedy_accuracy(actor, memoryless, n=256):
    cues = torch.arange(n) % 2  # balanced
    batch = _task_batch(actor, cues, memoryless)
    return (batch[LOGITS][:, -1].argmax(-1) == cues).float().mean().item()


def _train_a2c(memoryless, iters=200, batch_size=64, seed=0):
    torch.manual_seed(seed)
    actor, critic, _ = make_lstm_actor_critic(2, config=TINY)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, deactivate_vmap=True)
    loss_module = A2CLoss(actor, critic, entropy_coeff=0.01)
    optim = torch.optim.Adam(loss_module.parameters(), lr=3e-3)
    for _ in range(iters):
        batch = _task_batch(actor, torch.randint(0, 2, (batch_size,)), memoryless)
        recurrent_advantage(gae, batch)
        losses = recurrent_loss(loss_module, batch)
        total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
        optim.zero_grad()
        total.backward()
        optim.step()
    return _greedy_accuracy(actor, memoryless)


def test_a2c_learns_the_memory_task_only_with_memory():
    # With the state carried (is_init only at t=0) A2C solves the cue task: seeds 0-3 all reach
    # greedy accuracy 1.0 by ~100 updates; the bar is 0.9.
    assert _train_a2c(memoryless=False) > 0.9
    # With the state reset at every step the last step sees a blank frame from a zero state, so
    # its logits are the same for both cues: on the balanced evaluation set the accuracy is
    # exactly 0.5 whatever was learned (tolerance 0.05).
    assert abs(_train_a2c(memoryless=True) - 0.5) <= 0.05


# ------------------------------------------------------------------------------- shared trunk
def test_actor_and_critic_share_the_trunk_in_a2c():
    actor, critic, _ = make_lstm_actor_critic(3, config=TINY)
    lstm = _lstm_of(actor)
    assert _lstm_of(critic) is lstm
    shared = {id(p) for p in actor.parameters()} & {id(p) for p in critic.parameters()}
    assert {id(p) for p in lstm.parameters()} <= shared
    loss_module = A2CLoss(actor, critic)  # separate_losses=False (the default)
    union = {id(p) for p in actor.parameters()} | {id(p) for p in critic.parameters()}
    assert [id(p) for p in loss_module.parameters()] and {id(p) for p in loss_module.parameters()} == union
    assert len(list(loss_module.parameters())) == len(union)  # each shared parameter once
    # the critic's loss alone trains the shared LSTM
    B, T = 2, 3
    with torch.no_grad():
        batch = _step_rollout(actor, _random_frames(B, T), _init_at(B, T))
    batch.set("value_target", torch.randn(B, T, 1))
    batch.set("advantage", torch.randn(B, T, 1))
    recurrent_loss(loss_module, batch)["loss_critic"].backward()
    assert lstm.lstm.weight_hh_l0.grad is not None and lstm.lstm.weight_hh_l0.grad.abs().sum() > 0


# ------------------------------------------------------------------------------ 4. bad inputs
def test_num_actions_below_two_raises():
    with pytest.raises(ValueError, match="num_actions"):
        make_lstm_actor_critic(1, config=TINY)
    with pytest.raises(ValueError, match="num_actions"):
        make_lstm_actor_critic(True, config=TINY)


@pytest.mark.parametrize(
    "field, value",
    [
        ("image_size", 0),
        ("image_size", 32.0),
        ("channels", ()),
        ("channels", (4, 0)),
        ("channels", 8),
        ("embedding_dim", 0),
        ("lstm_hidden", -1),
        ("head_hidden", True),
    ],
)
def test_bad_config_field_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        PixelLSTMConfig(**{field: value})


def test_config_is_frozen_and_normalises_channels():
    config = PixelLSTMConfig(image_size=32, channels=[4, 8])
    assert config.channels == (4, 8) and config.feature_side == 8
    with pytest.raises(AttributeError):
        config.image_size = 16


def test_bad_arguments_and_inputs_raise():
    from torchrl.data import Categorical

    with pytest.raises(ValueError, match="action_spec"):
        make_lstm_actor_critic(3, action_spec=Categorical(4), config=TINY)
    with pytest.raises(ValueError, match="config"):
        make_lstm_actor_critic(3, config={"image_size": 16})
    with pytest.raises(ValueError, match="pixels"):
        PixelEncoder(TINY)(torch.zeros(2, S + 1, S + 1, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="pixels"):
        PixelEncoder(TINY)(torch.zeros(2, 3, S, S, dtype=torch.uint8))  # CHW, not HWC
    actor, critic, _ = make_lstm_actor_critic(3, config=TINY)
    with torch.no_grad():
        batch = _step_rollout(actor, _random_frames(2, 3), _init_at(2, 3))
    with pytest.raises(ValueError, match="deactivate_vmap"):
        recurrent_advantage(GAE(gamma=0.9, lmbda=0.9, value_network=critic), batch)
    with pytest.raises(ValueError, match="is_init"):
        recurrent_loss(A2CLoss(actor, critic), batch.exclude(IS_INIT))


def test_encoder_scales_uint8_and_accepts_any_batch_dims():
    encoder = PixelEncoder(TINY)
    frames = _random_frames(2, 3)
    out = encoder(frames)
    assert out.shape == (2, 3, TINY.embedding_dim)
    torch.testing.assert_close(encoder(frames.float() / 255), out)
    torch.testing.assert_close(encoder(frames[1, 2]), out[1, 2])


# ---------------------------------------------------------------- 5. Collector + GAE + A2C smoke
def test_collector_gae_a2c_smoke():
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, SerialEnv, TransformedEnv

    from torchrl_swb.envs import make_torchrl_env

    config = PixelLSTMConfig(image_size=32, channels=(4, 8), embedding_dim=16, lstm_hidden=16, head_hidden=16)
    actor, critic, transforms = make_lstm_actor_critic(9, config=config)
    # max_steps=3, so that every batch of 5 steps per env holds a reset after its first step
    factory = functools.partial(
        make_torchrl_env, "swb/BranchingSpritesGame-v0", ground_truth=False, image_size=32, max_steps=3
    )
    env = TransformedEnv(SerialEnv(2, factory), Compose(*transforms))
    collector = None
    try:
        env.set_seed(0)
        collector = Collector(env, actor, frames_per_batch=10, total_frames=20)
        gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, deactivate_vmap=True)
        loss_module = A2CLoss(actor, critic)
        optim = torch.optim.Adam(loss_module.parameters(), lr=1e-3)
        weight = _lstm_of(actor).lstm.weight_ih_l0
        batches = 0
        for batch in collector:
            batches += 1
            assert batch.batch_size == (2, 5)
            assert batch[IS_INIT][:, 1:].any()  # a reset inside the batch
            # step mode (collection) == recurrent mode (replay) on the env's own data
            with torch.no_grad(), set_recurrent_mode(True):
                replayed = actor(batch.exclude(*OUTPUTS).clone())
            torch.testing.assert_close(replayed[LOGITS], batch[LOGITS], rtol=0, atol=1e-5)
            recurrent_advantage(gae, batch)
            assert torch.isfinite(batch["advantage"]).all() and torch.isfinite(batch["value_target"]).all()
            losses = recurrent_loss(loss_module, batch)
            for key in ("loss_objective", "loss_critic", "loss_entropy"):
                assert torch.isfinite(losses[key]), key
            before = weight.detach().clone()
            optim.zero_grad()
            (losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]).backward()
            assert weight.grad is not None and weight.grad.abs().sum() > 0
            optim.step()
            assert not torch.equal(weight.detach(), before)  # the LSTM was trained
        assert batches == 2
    finally:
        if collector is not None:
            collector.shutdown(close_env=False)
        # the Collector itself closes its env once total_frames are collected
        if not env.is_closed:
            env.close()
    assert env.is_closed
