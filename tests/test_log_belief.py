"""Belief pictures through the TorchRL loggers (torchrl_swb/viz.py: log_belief, log_pictures,
episode_from_rollout): what each logger gets, with the expected frame count and size."""
import importlib.util
import sys
import types

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.record.loggers import CSVLogger, get_logger

from torchrl_swb import SWBConfig, SWBWorldModel
from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
from torchrl_swb.evaluate import heldout_episodes
from torchrl_swb.viz import belief_frames, episode_from_rollout, log_belief, log_pictures

T, S, SCALE, GAP = 4, 32, 2, 2
PANEL = (2 * S * SCALE + GAP, S * SCALE)  # observation above the belief, one panel per step
HAS_TORCHCODEC = importlib.util.find_spec("torchcodec") is not None


@pytest.fixture(scope="module")
def episode():
    return heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=1, steps=T, image_size=S)[0]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny())


def test_csv_logger_writes_the_video_and_the_strip_as_a_one_frame_video(tmp_path, episode, model):
    logger = CSVLogger("run", log_dir=str(tmp_path), video_format="pt")
    out = log_belief(logger, model, episode, step=7, num_particles=3, name="heldout/belief", every=2)
    videos = tmp_path / "run" / "videos" / "heldout"
    assert out["video"] == videos / "belief_7.pt" and out["strip"] == videos / "belief_strip_7.pt"
    assert out["frames"] == T and out["size"] == PANEL
    video = torch.load(out["video"], weights_only=True)
    assert video.dtype == torch.uint8 and video.shape == (1, T, 3, *PANEL)  # [B, T, C, H, W], what log_video takes
    strip = torch.load(out["strip"], weights_only=True)  # the CSV logger has no images: a 1-frame video
    assert strip.shape == (1, 1, 3, PANEL[0], 2 * PANEL[1] + GAP)  # steps 0 and 2 side by side
    # the strip's columns are the video's frames 0 and 2
    assert torch.equal(strip[0, 0, :, :, : PANEL[1]], video[0, 0]) and torch.equal(strip[0, 0, :, :, -PANEL[1]:], video[0, 2])


def test_csv_logger_of_get_logger_without_torchcodec_gets_a_gif_and_a_png(tmp_path, episode, model):
    """get_logger("csv") asks for mp4 (torchcodec): without it the same two files come as GIF and PNG."""
    logger = get_logger("csv", logger_name=str(tmp_path), experiment_name="pretrain")
    out = log_belief(logger, model, episode, step=3, num_particles=3, name="heldout/belief")
    videos = tmp_path / "pretrain" / "videos" / "heldout"
    if HAS_TORCHCODEC:
        assert out["video"] == videos / "belief_3.mp4" and out["video"].stat().st_size > 0
        return
    assert out["video"] == videos / "belief_3.gif" and out["strip"] == videos / "belief_strip_3.png"
    gif = iio.imread(out["video"], index=None)
    assert gif.shape == (T, *PANEL, 3)
    assert iio.imread(out["strip"]).shape == (*PANEL, 3)  # every 5th step of 4: one column


def test_log_belief_does_not_touch_the_global_rng_and_none_writes_nothing(tmp_path, episode, model):
    assert log_belief(None, model, episode, step=0) == {}
    state = torch.get_rng_state()
    log_belief(CSVLogger("r", log_dir=str(tmp_path), video_format="pt"), model, episode, step=0, num_particles=2)
    assert torch.equal(torch.get_rng_state(), state)


def test_aesmc_belief_is_the_observation_above_the_reconstruction(tmp_path, episode):
    torch.manual_seed(0)
    aesmc = AESMCWorldModel(AESMCConfig.tiny()).train()
    frames = belief_frames(aesmc, episode, num_particles=3, scale=SCALE)
    assert frames.shape == (T, *PANEL, 3) and frames.dtype == np.uint8
    obs = episode["pixels"].numpy().repeat(SCALE, 1).repeat(SCALE, 2)
    assert np.array_equal(frames[:, : S * SCALE], obs)  # the top half is the observation
    assert aesmc.training  # filtered in eval mode, then put back
    out = log_belief(CSVLogger("r", log_dir=str(tmp_path), video_format="pt"), aesmc, episode, step=1, num_particles=3)
    assert torch.load(out["video"], weights_only=True).shape == (1, T, 3, *PANEL)


def test_tensorboard_logger_gets_an_animated_gif_and_the_strip_image(tmp_path, episode, model):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = get_logger("tensorboard", logger_name=str(tmp_path), experiment_name="tb")
    log_belief(logger, model, episode, step=5, num_particles=3, name="eval/belief")
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert set(acc.Tags()["images"]) == {"eval/belief", "eval/belief_strip"}
    (video,), (strip,) = acc.Images("eval/belief"), acc.Images("eval/belief_strip")
    assert video.step == strip.step == 5
    gif = iio.imread(video.encoded_image_string, extension=".gif", index=None)
    assert gif.shape == (T, *PANEL, 3) and (video.height, video.width) == PANEL
    assert iio.imread(strip.encoded_image_string, extension=".png").shape == (*PANEL, 3)


def test_wandb_logger_gets_a_video_of_a_gif_and_an_image(tmp_path, monkeypatch):
    """wandb is not a dependency: a stub module and run check what log_pictures hands them."""
    from torchrl.record.loggers import WandbLogger

    stub = types.SimpleNamespace(Video=lambda path, fps, format: ("video", path, format),
                                 Image=lambda array: ("image", array.shape))
    monkeypatch.setitem(sys.modules, "wandb", stub)
    logger = object.__new__(WandbLogger)
    logged = []
    logger.experiment = types.SimpleNamespace(dir=str(tmp_path))
    logger._log_payload = lambda payload, step: logged.append((payload, step))
    frames = np.arange(3, dtype=np.uint8)[:, None, None, None] * np.full((3, 10, 12, 3), 60, np.uint8)  # 3 distinct
    log_pictures(logger, frames, np.zeros((10, 30, 3), np.uint8), step=9, name="eval/belief")
    ((payload, step),) = logged
    assert step == 9 and payload["eval/belief_strip"] == ("image", (10, 30, 3))
    kind, path, fmt = payload["eval/belief"]
    assert kind == "video" and fmt == "gif" and iio.imread(path, index=None).shape == (3, 10, 12, 3)


def test_generic_logger_gets_two_videos_padded_to_even_sizes():
    calls = []
    logger = types.SimpleNamespace(log_video=lambda name, video, step: calls.append((name, tuple(video.shape), step)))
    log_pictures(logger, np.zeros((3, 9, 11, 3), np.uint8), np.zeros((9, 5, 3), np.uint8), step=2, name="b")
    assert calls == [("b", (1, 3, 3, 10, 12), 2), ("b_strip", (1, 1, 3, 10, 6), 2)]
    with pytest.raises(ValueError, match="frames must be"):
        log_pictures(logger, np.zeros((9, 11, 3), np.uint8), np.zeros((9, 5, 3), np.uint8), step=2)


def test_episode_from_rollout_cuts_the_first_episode_and_shifts_the_actions():
    E, L = 2, 6
    done = torch.zeros(E, L, 1, dtype=torch.bool)
    done[0, 3] = True  # env 0's first episode ends at step 3
    rollout = TensorDict({"pixels": torch.arange(E * L).reshape(E, L, 1, 1, 1).expand(E, L, 2, 2, 3).to(torch.uint8),
                          "action": torch.arange(E * L).reshape(E, L) + 1, "next": {"done": done}}, batch_size=[E, L])
    ep = episode_from_rollout(rollout)
    assert ep["pixels"].shape == (4, 2, 2, 3) and ep["pixels"][:, 0, 0, 0].tolist() == [0, 1, 2, 3]
    assert ep["action"].tolist() == [0, 1, 2, 3]  # a_{t-1} beside x_t, 0 at t = 0
    ep1 = episode_from_rollout(rollout, 1)  # no done: the whole rollout
    assert ep1["pixels"].shape[0] == L and ep1["action"].tolist() == [0, 7, 8, 9, 10, 11]
    one_hot = rollout.clone()
    one_hot["action"] = torch.nn.functional.one_hot(rollout["action"] % 3, 3)
    assert episode_from_rollout(one_hot)["action"].tolist() == [0, 1, 2, 0]
