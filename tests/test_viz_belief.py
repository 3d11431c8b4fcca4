"""Belief pictures (torchrl_swb/viz.py: belief_panels, belief_trails, save_belief_figure, ...) and
the model-speed benchmark's quick run."""
import json
import math
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from torchrl_swb import SWBConfig, SWBWorldModel, keys
from torchrl_swb.evaluate import filter_episodes, heldout_episodes
from torchrl_swb.viz import (
    GT_COLOR,
    ID_COLORS,
    belief_figure_from_model,
    belief_panels,
    belief_trails,
    file_segments,
    save_belief_figure,
)

ROOT = Path(__file__).resolve().parents[1]
S, SCALE, GAP = 16, 4, 2
HO = S * SCALE  # panel side in output pixels; the trail panel starts at row HO + GAP


def pixel_of(pos):
    """(row, col) in a panel of the position (x, y) in [-1, 1]."""
    x, y = pos
    return int(np.rint((y + 1) / 2 * HO - 0.5)), int(np.rint((x + 1) / 2 * HO - 0.5))


def trail(panels, t):
    """The trail panel of column t (below the observation)."""
    return panels[t, HO + GAP :].astype(int)


def one_file(T, positions, *, ids=1, visible=True, K=1):
    """Arrays for K particles with one file each (N = 1)."""
    pos = np.zeros((T, K, 1, 2))
    pos[:] = np.asarray(positions, float).reshape(T, -1, 1, 2)
    return (np.zeros((T, S, S, 3), np.uint8), pos, np.full((T, K, 1), ids), np.full((T, K, 1), visible),
            np.zeros((T, K)))


def test_trail_shows_the_last_history_positions_in_the_id_colour():
    T, history = 10, 4
    xs = np.linspace(-0.8, 0.8, T)
    frames, pos, ids, vis, lw = one_file(T, [[x, 0.0] for x in xs], ids=3)
    panels = belief_panels(frames, pos, ids, vis, lw, history=history, scale=SCALE, radius=2)
    panel = trail(panels, T - 1)
    colour = ID_COLORS[2].astype(float)
    brightness = []
    for s in range(T):
        px = panel[pixel_of(pos[s, 0, 0])]
        if s <= T - 1 - history:  # older than the history: not drawn
            assert not px.any(), s
        else:  # the id colour, dimmer the older
            assert px.any(), s
            np.testing.assert_allclose(px / px.max(), colour / colour.max(), atol=0.02)
            brightness.append(px.sum())
    np.testing.assert_array_equal(panel[pixel_of(pos[-1, 0, 0])], ID_COLORS[2])  # newest: the full colour
    assert np.all(np.diff(brightness) > 0)


def test_visible_files_filled_and_invisible_hollow():
    T = 2
    frames, pos, ids, vis, lw = one_file(T, [[-0.5, -0.5], [0.5, 0.5]], ids=2)
    vis[:, 0, 0] = [True, False]
    panels = belief_panels(frames, pos, ids, vis, lw, history=1, scale=SCALE, radius=6)
    for t, filled in ((0, True), (1, False)):
        r, c = pixel_of(pos[t, 0, 0])
        panel = trail(panels, t)
        if filled:
            np.testing.assert_array_equal(panel[r, c], ID_COLORS[1])
            np.testing.assert_array_equal(panel[r, c + 3], ID_COLORS[1])  # inside the disc
        else:
            assert not panel[r, c].any() and not panel[r, c + 3].any()  # empty inside the ring
            np.testing.assert_array_equal(panel[r, c + 6], ID_COLORS[1])  # on the ring
            np.testing.assert_array_equal(panel[r - 6, c], ID_COLORS[1])


def test_heavier_particles_draw_bigger_more_opaque_markers():
    T, K = 1, 2
    frames, pos, ids, vis, lw = one_file(T, [[-0.5, 0.0], [0.5, 0.0]], ids=1, K=K)
    lw[0] = np.log([0.9, 0.1])
    panel = trail(belief_panels(frames, pos, ids, vis, lw, history=1, scale=SCALE, radius=6), 0)
    heavy, light = (panel[:, : HO // 2], panel[:, HO // 2 :])
    assert (heavy.any(-1)).sum() > (light.any(-1)).sum() > 0  # bigger
    assert heavy.max() == 255 and 0 < light.max() < 255  # more opaque (white id colour on black)
    # unnormalised log-weights give the same picture
    again = trail(belief_panels(frames, pos, ids, vis, lw + 50.0, history=1, scale=SCALE, radius=6), 0)
    np.testing.assert_array_equal(again, panel)


def test_inactive_files_are_not_drawn():
    T = 3
    frames, pos, ids, vis, lw = one_file(T, [[0.1, 0.2]] * T, ids=0)  # id 0, even though "visible"
    assert not trail(belief_panels(frames, pos, ids, vis, lw, scale=SCALE), T - 1).any()
    # beside an active file (N = 2): only the active one shows
    pos2 = np.concatenate((pos, np.full_like(pos, -0.5)), 2)  # [T, 1, 2, 2]
    ids2 = np.concatenate((ids, np.full_like(ids, 4)), 2)
    panel = trail(belief_panels(frames, pos2, ids2, np.concatenate((vis, vis), 2), lw, scale=SCALE), T - 1)
    assert not panel[pixel_of([0.1, 0.2])].any()
    np.testing.assert_array_equal(panel[pixel_of([-0.5, -0.5])], ID_COLORS[3])


def test_lineage_follows_the_ancestors():
    # t = 0: particle 0 at A, particle 1 at B; t = 1 both descend from particle 0, at C and D
    A, B, C, D = [-0.6, -0.6], [0.6, -0.6], [-0.6, 0.6], [0.6, 0.6]
    frames, pos, ids, vis, lw = one_file(2, [[A, B], [C, D]], ids=1, K=2)
    ancestors = np.array([[0, 1], [0, 0]])
    with_lineage = trail(belief_panels(frames, pos, ids, vis, lw, ancestors=ancestors, scale=SCALE), 1)
    without = trail(belief_panels(frames, pos, ids, vis, lw, scale=SCALE), 1)
    for p in (A, C, D):
        assert with_lineage[pixel_of(p)].any() and without[pixel_of(p)].any()
    assert not with_lineage[pixel_of(B)].any() and without[pixel_of(B)].any()  # B has no descendant


def test_ground_truth_marked_and_observation_on_top():
    T = 2
    frames, pos, ids, vis, lw = one_file(T, [[-0.5, -0.5]] * T, ids=1)
    frames[:, 3:6, 3:6] = 200
    gt = {"gt_position": np.array([[[0.5, 0.5]], [[0.5, 0.5]]]), "gt_visible": np.array([[True], [False]]),
          "gt_present": np.array([[True], [True]])}
    panels = belief_panels(frames, pos, ids, vis, lw, scale=SCALE, gt=gt)
    np.testing.assert_array_equal(panels[:, :HO], frames.repeat(SCALE, 1).repeat(SCALE, 2))
    r, c = pixel_of([0.5, 0.5])
    np.testing.assert_array_equal(trail(panels, 0)[r, c + 3], GT_COLOR)  # + while visible
    np.testing.assert_array_equal(trail(panels, 1)[r + 3, c + 3], GT_COLOR)  # x while hidden
    assert not trail(panels, 1)[r, c + 3].any()


def test_bad_inputs_raise():
    frames, pos, ids, vis, lw = one_file(2, [[0, 0]] * 2)
    with pytest.raises(ValueError, match="positions"):
        belief_panels(frames, pos[:, :, :, :1], ids, vis, lw)
    with pytest.raises(ValueError, match="log_weights"):
        belief_panels(frames, pos, ids, vis, np.full((2, 1), -np.inf))


def test_strip_and_files(tmp_path):
    T = 7
    frames, pos, ids, vis, lw = one_file(T, [[0.1 * t - 0.3, 0.0] for t in range(T)], ids=1)
    strip = belief_trails(frames, pos, ids, vis, lw, scale=SCALE, every=3)  # columns 0, 3, 6
    assert strip.shape == (2 * HO + GAP, 3 * (HO + GAP) - GAP, 3)
    last = belief_panels(frames, pos, ids, vis, lw, scale=SCALE)[6]
    np.testing.assert_array_equal(strip[:, 2 * (HO + GAP) :], last)
    png, gif = save_belief_figure(tmp_path / "b", frames, pos, ids, vis, lw, scale=SCALE, every=3)
    assert iio.imread(gif, index=None).shape[0] == T  # one GIF frame per step
    np.testing.assert_array_equal(iio.imread(png)[..., :3], strip)


def test_file_segments_render_one_file_each():
    model = SWBWorldModel(SWBConfig.tiny()).eval()
    belief = model.init_belief([], num_particles=2)  # [K], N = 3
    files = belief[keys.FILES]
    files[keys.ID][1] = torch.tensor([1, 0, 2])
    files[keys.VISIBLE][1] = torch.tensor([True, False, False])
    files[keys.POSITION][1] = torch.tensor([[-0.5, -0.5], [0.0, 0.0], [0.5, 0.5]])
    files[keys.SCALE][1] = 0.25
    files[keys.WHAT][1] = torch.randn(3, model.config.what_dim)
    belief[keys.LOG_WEIGHTS] = torch.tensor([math.log(0.2), math.log(0.8)])
    images, ids = file_segments(model, belief)  # the heaviest particle: 1
    np.testing.assert_array_equal(ids, [1, 0, 2])
    assert images.shape == (3, 32, 32, 3)
    assert images[0].any() and images[2].any()  # a hidden active file shows its imagined look
    assert not images[1].any()  # the inactive one is empty
    assert not images[0][16:, 16:].any() and not images[2][:16, :16].any()  # each only at its box


def test_belief_figure_from_model_tiny(tmp_path):
    T = 5
    eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=1, steps=T, image_size=32)
    model = SWBWorldModel(SWBConfig.tiny())
    png, gif = belief_figure_from_model(model, eps[0], num_particles=3, path=tmp_path / "fig", scale=2,
                                        segments=True, every=2)
    assert iio.imread(gif, index=None).shape[0] == T and model.training  # one frame a step; mode restored
    traj = filter_episodes(model, eps["pixels"], num_particles=3)  # the beliefs the figure must show
    traj = {k: v[0].numpy() for k, v in traj.items()}
    expected = belief_trails(eps["pixels"][0].numpy(), traj["position"], traj["ids"], traj["visible"],
                             traj["log_weights"], scale=2, every=2, gt=eps[0], ancestors=traj["ancestors"])
    picture = iio.imread(png)[..., :3]
    assert expected.shape == (2 * 64 + GAP, 3 * (64 + GAP) - GAP, 3)  # steps 0, 2, 4
    np.testing.assert_array_equal(picture[: expected.shape[0]], expected)
    assert picture.shape[0] > expected.shape[0]  # + the row of file segments


def test_model_speed_quick(tmp_path):
    out = tmp_path / "speed.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "model_speed.py"), "--quick", "--threads", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-4000:]
    r = json.loads(out.read_text())
    assert r["mode"] == "quick" and r["num_threads"] == 1 and r["torch_version"] == torch.__version__
    assert r["weights"].startswith("untrained")
    assert r["matmul_peak"]["gflops"] > 0 and r["matmul_peak"]["repeats"] >= 3
    for key in ("filter_step", "filter_step_K30", "train_iteration"):
        fig = r[key]
        assert fig["median_s"] > 0 and fig["gflop"] > 0 and 0 < fig["fraction_of_peak"] < 2, key
        assert len(fig["times_s"]) == fig["repeats"]
    assert r["filter_step"]["num_particles"] == 10 and r["filter_step_K30"]["num_particles"] == 30
    assert r["filter_step_K30"]["gflop"] > r["filter_step"]["gflop"]  # 3x the particles, more FLOPs
    assert r["time_ratio_K30_over_K10"] > 0
    assert "GFLOP/s" in res.stdout
    # the roofline table: per op class, the time and what bounds it; convolutions carry FLOPs
    assert r["copy_bandwidth"]["gbps"] > 0
    for name, rf in r["roofline"].items():
        classes = {row["class"]: row for row in rf["classes"]}
        if not name.startswith("imagination"):  # imagination: no glimpse, no frame, so no convolution
            assert "convolution" in classes and classes["convolution"]["gflop"] > 0, name
        assert sum(row["gflop"] for row in rf["classes"]) > 0, name
        assert abs(sum(row["share"] for row in rf["classes"]) - 1) < 1e-6
        assert all(row["bound_ms"] >= 0 and row["calls"] > 0 for row in rf["classes"]), name
    assert {k.split("_B")[0] for k in r["roofline"]} == {"filter_step", "imagination_step", "train_iteration"}
    assert [row["num_envs"] for row in r["throughput_by_envs"]] == [1, 2]
    assert [row["num_particles"] for row in r["throughput_by_particles"]] == [1, 10]
    assert r["targets"]["imagination_over_filter_per_particle_B32_K10"] > 1  # no glimpses, no rendering
    assert "roofline filter_step" in res.stdout
