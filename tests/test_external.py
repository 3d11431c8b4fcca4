"""A user's own env (tests/foreign_env.py, nothing of the package in it) through record -> pretrain ->
SWBTransform: frame conversion, flicker, the ground-truth reader protocol, refusals."""
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import foreign_env
from torchrl_swb.external import (Flicker, GroundTruthInfo, ModelFrames, PixelObservation, make_pixel_env,
                                  make_pixel_gym, model_frames, resolve)

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
SQUARES = {"_target_": "foreign_env.MovingSquares"}
READER = {"_target_": "foreign_env.SquaresReader"}


# ------------------------------------------------------------------------------ model_frames
def test_area_resize_averages_each_block_exactly():
    """Shrinking by an integer factor f: every output pixel is the rounded mean of its f x f block."""
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (2, 64, 48, 3), generator=g, dtype=torch.uint8)
    out = model_frames(x[:, :48], 16)  # 48 x 48 -> 16 x 16: blocks of 3 x 3
    blocks = x[:, :48].double().reshape(2, 16, 3, 16, 3, 3).mean((2, 4))
    assert out.shape == (2, 16, 16, 3) and out.dtype == torch.uint8
    assert (out.double() - blocks).abs().max() <= 0.5 + 1e-6  # rounding to the nearest integer only


def test_non_integer_shrink_keeps_the_mean_and_a_small_object():
    """A one-pixel dot in a 210 x 160 frame shrunk to 64 x 64 keeps its light (dimmed, not dropped)."""
    x = np.zeros((210, 160, 3), np.uint8)
    x[100, 80] = 255
    out = model_frames(x, 64).double()
    r, c = np.unravel_index(out[..., 0].argmax().item(), (64, 64))
    assert abs(r - 100 * 64 / 210) <= 1 and abs(c - 80 * 64 / 160) <= 1
    # an output pixel is the mean of a window of at most ceil(210 / 64) + 1 = 5 rows by 4 columns
    assert out[..., 0].max().item() >= round(255 / 20)


def test_layouts_dtypes_channels_and_crop_agree():
    g = torch.Generator().manual_seed(1)
    x = torch.randint(0, 256, (3, 40, 40, 3), generator=g, dtype=torch.uint8)
    ref = model_frames(x, 20)
    chw_float = model_frames(x.permute(0, 3, 1, 2).float() / 255, 20, layout="chw")
    assert (chw_float.int() - ref.int()).abs().max() <= 1
    assert torch.equal(model_frames(x.permute(0, 3, 1, 2).float() / 255, 40, layout="chw"), x)  # no resize: exact
    grey = model_frames(x[..., :1], 40)
    assert torch.equal(grey, x[..., :1].expand(-1, -1, -1, 3))
    rgba = torch.cat((x, torch.zeros_like(x[..., :1])), -1)
    assert torch.equal(model_frames(rgba, 20), ref)
    assert torch.equal(model_frames(x, 10, crop=(10, 20, 10, 10)), x[:, 10:20, 20:30])


@pytest.mark.parametrize("kwargs, match", [
    (dict(frames=np.zeros((8, 8, 2), np.uint8), image_size=4), "1, 3 or 4 channels"),
    (dict(frames=np.zeros((8, 8), np.uint8), image_size=4), "at least 3 dimensions"),
    (dict(frames=np.zeros((8, 8, 3), np.int32), image_size=4), "uint8 .* or floating"),
    (dict(frames=np.zeros((8, 8, 3), np.uint8), image_size=0), "image_size"),
    (dict(frames=np.zeros((8, 8, 3), np.uint8), image_size=4, layout="whc"), "layout"),
    (dict(frames=np.zeros((8, 8, 3), np.uint8), image_size=4, crop=(4, 4, 8, 2)), "does not fit"),
])
def test_model_frames_refusals(kwargs, match):
    with pytest.raises(ValueError, match=match):
        model_frames(**kwargs)


# ------------------------------------------------------------------------------ wrappers
def test_pixel_observation_reads_a_dict_key_or_render_and_refuses_an_env_without_pixels():
    env = PixelObservation(foreign_env.MovingSquares(), 24)  # "auto": the dict's "image"
    assert env.source == "image"
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels"} and obs["pixels"].shape == (24, 24, 3)
    rendered = PixelObservation(foreign_env.MovingSquares(vector_only=True, render_mode="rgb_array"), 24)
    assert rendered.source == "render"
    obs2, _ = rendered.reset(seed=0)
    np.testing.assert_array_equal(obs2["pixels"], obs["pixels"])  # the same frame either way
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        PixelObservation(foreign_env.MovingSquares(vector_only=True), 24)
    with pytest.raises(ValueError, match="not a key of the observation"):
        PixelObservation(foreign_env.MovingSquares(), 24, source="frames")
    with pytest.raises(ValueError, match="not an image"):
        PixelObservation(foreign_env.MovingSquares(), 24, source="speed")


def test_flicker_blanks_at_its_rate_and_repeats_by_seed():
    env = Flicker(PixelObservation(foreign_env.MovingSquares(), 16), 0.3)
    flags = []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        ep = [info["flickered"]]
        assert (obs["pixels"] == 0).all() == info["flickered"] or not info["flickered"]
        for _ in range(49):
            obs, _, _, _, info = env.step(0)
            ep.append(info["flickered"])
            if info["flickered"]:
                assert (obs["pixels"] == 0).all()
        flags.append(ep)
    rate = np.mean(flags)
    assert abs(rate - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 1000)  # 1,000 draws: within 4 standard errors
    _, info = env.reset(seed=7)
    again = [info["flickered"]] + [env.step(0)[4]["flickered"] for _ in range(49)]
    assert again == flags[7]
    with pytest.raises(ValueError, match="flicker probability"):
        Flicker(env, 1.5)


def test_ground_truth_reader_protocol_positions_match_the_frames_and_flicker_hides_all():
    env = make_pixel_gym(SQUARES, image_size=48, pixels="image", ground_truth=READER, flicker=0.5)
    checked = blanked = 0
    obs, info = env.reset(seed=3)
    for _ in range(60):
        if info["flickered"]:
            assert not info["gt_visible"].any() and info["gt_present"].all()
            blanked += 1
        else:
            assert info["gt_visible"].all()
            pos = info["gt_position"]
            apart = np.abs(pos[0] - pos[1]).max() > 0.4  # the squares do not overlap
            for j in range(2 if apart else 0):  # j = 0 red, 1 green
                col, row = ((pos[j] + 1) / 2 * 48).astype(int)  # 48 x 40 frames drawn at 48 x 48
                px = obs["pixels"][row, col].astype(int)
                assert px[j] > 200 and px[1 - j] < 60, (j, px)
                checked += 1
        obs, _, _, _, info = env.step(1)
    assert checked > 20 and blanked > 10
    env.close()
    with pytest.raises(ValueError, match=r"gt_position of shape \(1, 2\); expected \(2, 2\)"):
        make_pixel_gym(SQUARES, image_size=16, ground_truth={"_target_": "foreign_env.BadReader"}).reset(seed=0)
    with pytest.raises(ValueError, match="num_objects"):
        GroundTruthInfo(foreign_env.MovingSquares(), lambda env: {})


def test_resolve_imports_by_name_and_refuses_what_is_not_importable():
    assert resolve("foreign_env.MovingSquares") is foreign_env.MovingSquares
    assert resolve("foreign_env:SquaresReader") is foreign_env.SquaresReader
    with pytest.raises(ValueError, match="cannot import"):
        resolve("no_such_module_xyz.Env")
    with pytest.raises(ValueError, match="has no attribute"):
        resolve("foreign_env.NoSuchEnv")
    with pytest.raises(ValueError, match="not a registered gymnasium id"):
        make_pixel_gym("NoSuchEnv-v9")
    with pytest.raises(ValueError, match="_target_"):
        make_pixel_gym({"tile_size": 8})


# ------------------------------------------------------------------------------ TorchRL side
def test_make_pixel_env_and_model_frames_pass_check_env_specs():
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    env = make_pixel_env(SQUARES, image_size=32, max_steps=6, ground_truth=READER, flicker=0.5)
    try:
        check_env_specs(env)
        td = env.rollout(6)
        assert td["pixels"].shape == (6, 32, 32, 3) and td["next", "gt_position"].shape == (6, 2, 2)
        assert td["next", "truncated"][-1].item()  # max_steps
    finally:
        env.close()
    env = TransformedEnv(make_pixel_env(SQUARES, image_size=48, max_steps=4), ModelFrames(16))
    try:
        check_env_specs(env)
        assert env.rollout(3)["pixels"].shape == (3, 16, 16, 3)
    finally:
        env.close()


def _native_env(max_steps=8):
    """The user's env as TorchRL sees it natively: 48 x 40 frames under "pixels" (no conversion)."""
    from torchrl.envs import GymWrapper

    class Native(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Dict({"pixels": env.observation_space["image"]})

        def observation(self, obs):
            return {"pixels": obs["image"]}

    return GymWrapper(gym.wrappers.TimeLimit(Native(foreign_env.MovingSquares()), max_steps),
                      categorical_action_encoding=True)


def test_swb_transform_resizes_foreign_frames_as_the_recording_did():
    """SWBTransform(resize=True) on 48 x 40 frames gives the beliefs of filtering model_frames(frames)."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from torchrl_swb import SWBConfig, SWBTransform, SWBWorldModel

    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(num_actions=2)).eval()
    with pytest.raises(ValueError, match="pass resize=True"):
        TransformedEnv(_native_env(), SWBTransform(model, num_particles=3))
    env = TransformedEnv(_native_env(), SWBTransform(model, num_particles=3, seed=5, resize=True))
    try:
        check_env_specs(env)
        env.set_seed(11)
        td = env.rollout(5, break_when_any_done=False)
    finally:
        env.close()
    frames = model_frames(td["pixels"], 32)  # [T, 32, 32, 3]
    g = torch.Generator().manual_seed(5 + 11)
    with torch.no_grad():
        belief = model.init_belief((), 3)
        belief, _ = model.filter_step(belief, frames[0], torch.tensor(0), generator=g)
        assert torch.allclose(belief["log_weights"], td["belief", "log_weights"][0], atol=1e-5)
        for t in range(1, 5):
            belief, _ = model.filter_step(belief, frames[t], td["action"][t - 1], generator=g)
            torch.testing.assert_close(belief["files", "position"], td["belief", "files", "position"][t],
                                       atol=1e-4, rtol=0)


def test_swb_transform_reads_chw_float_frames_like_uint8_ones():
    from torchrl.envs import Compose, ToTensorImage, TransformedEnv

    from torchrl_swb import SWBConfig, SWBTransform, SWBWorldModel

    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(num_actions=2)).eval()
    beliefs, frames = [], []
    for chw in (False, True):
        base = make_pixel_env(SQUARES, image_size=32, max_steps=6)
        swb = SWBTransform(model, num_particles=2, seed=1, layout="chw" if chw else "hwc")
        env = TransformedEnv(base, Compose(ToTensorImage(in_keys=["pixels"]), swb) if chw else swb)
        try:
            env.set_seed(4)
            torch.manual_seed(2)  # the random actions
            td = env.rollout(4)
            beliefs.append(td["belief", "files", "position"])
            frames.append(model_frames(td["pixels"], 32, layout="chw" if chw else "hwc"))
        finally:
            env.close()
    assert torch.equal(frames[0], frames[1])  # the filter reads the same uint8 frames
    # ... through tensors of other memory layouts (the convolutions may pick other kernels): close, not equal
    torch.testing.assert_close(beliefs[0], beliefs[1], atol=1e-4, rtol=0)


# ------------------------------------------------------------------------------ record -> pretrain
def _run_example(script, *overrides, cwd):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, str(ROOT / "examples" / script), *overrides], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    return res.stdout


def test_record_and_pretrain_a_foreign_env_with_and_without_ground_truth(tmp_path):
    """The user's env goes through record.py (2 ParallelEnv workers, flicker, reader) and pretrain.py
    (tiny preset): tracking figures with the reader, fit figures (ELBO, reconstruction) without."""
    from torchrl_swb.data import load_dataset
    from torchrl_swb.model import SWBWorldModel

    ext = "env.external={pixels: image, flicker: 0.5, ground_truth: {_target_: foreign_env.SquaresReader}}"
    out = _run_example("record.py", "env.id={_target_: foreign_env.MovingSquares}", "env.image_size=32",
                       "env.max_steps=8", "env.num_envs=2", "record.num_episodes=4", f"record.out={tmp_path}/ds",
                       f"viz.out={tmp_path}/ep", "record.progress=false", f"hydra.run.dir={tmp_path}/h",
                       ext, cwd=tmp_path)
    assert "(4, 8) [episodes, T]" in out
    ds = load_dataset(tmp_path / "ds")
    assert ds["pixels"].shape == (4, 8, 32, 32, 3) and ds["gt_position"].shape == (4, 8, 2, 2)
    blank = (ds["pixels"] == 0).flatten(2).all(-1)  # blanked frames hide every object
    assert blank.any() and not ds["gt_visible"][blank].any() and ds["gt_visible"][~blank].all()
    assert (tmp_path / "ep.gif").exists()
    common = ["model.preset=tiny", "+model.overrides.num_actions=2", "data.num_episodes=4", "data.max_steps=8",
              "data.num_envs=1", "train.iterations=4", "train.space_iterations=2", "train.batch_size=2",
              "train.seq_len=4", "train.num_particles=2", "refit.iterations=2", "refit.episodes=2",
              "eval.episodes=2", "eval.steps=6", "eval.progress_episodes=0", "progress=false", "logger=none",
              "data.env_id={_target_: foreign_env.MovingSquares}", f"hydra.run.dir={tmp_path}/h2"]
    out = _run_example("pretrain.py", *common, f"data.path={tmp_path}/ds", f"out={tmp_path}/gt",
                       "data.external={pixels: image, flicker: 0.5, ground_truth: {_target_: foreign_env.SquaresReader}}",
                       cwd=tmp_path)
    figures = json.loads((tmp_path / "gt" / "eval.json").read_text())
    assert "visible_position_error" in figures and "held-out: visible_position_error" in out
    SWBWorldModel.load(tmp_path / "gt" / "model.pt")
    out = _run_example("pretrain.py", *common, f"data.path={tmp_path}/ds2", f"out={tmp_path}/nogt",
                       "data.external={pixels: image}", cwd=tmp_path)
    figures = json.loads((tmp_path / "nogt" / "eval.json").read_text())
    assert figures["num_frames"] == 12 and 0 < figures["reconstruction_mse"] < 1
    assert np.isfinite(figures["elbo_per_frame"]) and "held-out: elbo_per_frame" in out
    assert "gt_position" not in load_dataset(tmp_path / "ds2").keys()


@pytest.mark.parametrize("name, config", [("minigrid_dynamic_obstacles", "pretrain_minigrid"),
                                          ("pong_flicker", "pretrain_pong")])
def test_worked_example_recipes_match_their_pretraining_configs(name, config):
    """The env a shipped model of a worked example is used with is the env its config pretrained on."""
    from omegaconf import OmegaConf

    from torchrl_swb.external import EXAMPLE_ENVS

    cfg = OmegaConf.load(ROOT / "examples" / f"{config}.yaml")
    recipe = dict(EXAMPLE_ENVS[name])
    assert recipe.pop("env") == cfg.data.env_id
    assert recipe == OmegaConf.to_container(cfg.data.external)


@pytest.mark.parametrize("agent", ["belief", "lstm"])
def test_a2c_example_trains_on_a_foreign_env(tmp_path, agent):
    """examples/a2c.py on the user's env (env.id a _target_, env.external its options): both rows run."""
    out = _run_example("a2c.py", "env.id={_target_: foreign_env.MovingSquares}", "env.external={pixels: image}",
                       f"agent.input={agent}", "world_model.random_init=true", "world_model.random_init_preset=tiny",
                       "env.image_size=32", "env.batched=serial", "env.num_envs=2", "env.max_steps=6",
                       "collector.frames_per_batch=12", "collector.total_frames=24", "logger.num_test_episodes=2",
                       "logger.test_interval=12", "logger.pictures=false", "logger.progress=false",
                       f"logger.out={tmp_path}/run", "threads=1", cwd=tmp_path)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert "24 frames" in out and len(summary["eval_rewards"]) >= 2


def test_record_example_draws_an_episode_without_ground_truth(tmp_path):
    """record.py on a foreign env with no reader: the dataset has no gt_*, the picture shows the frames."""
    import imageio.v3 as iio

    from torchrl_swb.data import load_dataset

    out = _run_example("record.py", "env.id={_target_: foreign_env.MovingSquares}", "env.image_size=32",
                       "env.max_steps=6", "env.num_envs=1", "record.num_episodes=2", f"record.out={tmp_path}/ds",
                       f"viz.out={tmp_path}/ep", "viz.every=1", "record.progress=false", f"hydra.run.dir={tmp_path}/h",
                       "env.external={pixels: image}", cwd=tmp_path)
    ds = load_dataset(tmp_path / "ds")
    assert "(2, 6) [episodes, T]" in out and not any(k.startswith("gt_") for k in ds.keys())
    strip = iio.imread(tmp_path / "ep.png")
    assert strip.shape[0] == 32 * 4 and strip.max() > 200  # the frames, upscaled 4x, with the squares drawn
