"""The appearance (colour) benchmark (torchrl_swb.appearance) against hand-built beliefs with
known answers, the tracking bookkeeping it reuses, real frames, and a tiny model's glimpses."""
import numpy as np
import pytest
import torch

from torchrl_swb import keys
from torchrl_swb.appearance import (
    RULES,
    aggregate,
    appearance_figures,
    colour_figures,
    frame_colour_match,
    meets_bar,
    snap_to_palette,
)
from torchrl_swb.config import SWBConfig
from torchrl_swb.envs import branching_sprites, foodchase3d, maze
from torchrl_swb.evaluate import filter_episodes, heldout_episodes
from torchrl_swb.model import SWBWorldModel

PALETTES = {"sprites": branching_sprites.PALETTE, "maze": maze.PALETTE, "foodchase": foodchase3d.PALETTE}
SPRITES = branching_sprites.PALETTE  # red, green, blue, yellow, magenta, cyan
RGB = SPRITES / 255.0


# ---------------------------------------------------------------------------- snapping ---
@pytest.mark.parametrize("world", sorted(PALETTES))
@pytest.mark.parametrize("rule", RULES)
def test_palette_colours_snap_to_themselves(world, rule):
    palette = PALETTES[world]
    assert snap_to_palette(palette / 255.0, palette, rule=rule).tolist() == list(range(len(palette)))
    assert snap_to_palette(torch.as_tensor(palette / 255.0), palette, rule=rule).tolist() == list(range(len(palette)))


@pytest.mark.parametrize("world", sorted(PALETTES))
@pytest.mark.parametrize("gain", [0.15, 0.3, 0.5, 0.8, 1.15])
def test_shaded_palette_colours_snap_to_themselves_by_chromaticity(world, gain):
    palette = PALETTES[world]
    shaded = np.clip(gain * palette / 255.0, 0, 1)  # darker (or brighter, clipped) by lighting
    assert snap_to_palette(shaded, palette).tolist() == list(range(len(palette)))
    assert snap_to_palette(shaded, palette, rule="max").tolist() == list(range(len(palette)))
    # white light on top (a specular or ambient term) desaturates: chromaticity keeps the colour
    # for mid to bright shades, hue for any
    if gain >= 0.5:
        assert snap_to_palette(0.9 * shaded + 0.1, palette).tolist() == list(range(len(palette)))
    assert snap_to_palette(0.8 * shaded + 0.2, palette, rule="hue").tolist() == list(range(len(palette)))


def test_grey_snaps_to_the_palette_colour_nearest_grey_by_chromaticity():
    greys = np.linspace(0.2, 0.9, 5)[:, None].repeat(3, 1)
    assert (snap_to_palette(greys, SPRITES) == 4).all()  # magenta: (0.45, 0.10, 0.45) is nearest (1/3, 1/3, 1/3)


def test_plain_rgb_fails_on_dark_shades_where_chromaticity_does_not():
    shaded = 0.4 * foodchase3d.PALETTE / 255.0
    assert snap_to_palette(shaded, foodchase3d.PALETTE, rule="rgb").tolist() == [0, 1, 0, 0]  # all to red
    assert snap_to_palette(shaded, foodchase3d.PALETTE, rule="chromaticity").tolist() == [0, 1, 2, 3]


def test_snap_shapes_nan_and_bad_input():
    x = np.broadcast_to(RGB[2], (2, 3, 4, 3))
    out = snap_to_palette(x, SPRITES)
    assert out.shape == (2, 3, 4) and out.dtype == np.int64 and (out == 2).all()
    assert snap_to_palette(np.array([[np.nan, 0.1, 0.1], RGB[5]]), SPRITES).tolist() == [-1, 5]
    with pytest.raises(ValueError, match="rule"):
        snap_to_palette(RGB, SPRITES, rule="hsv")
    with pytest.raises(ValueError, match="palette"):
        snap_to_palette(RGB[:, :2], SPRITES)


# ------------------------------------------------------------------- synthetic beliefs ---
def belief_of(ids, colour_index, weights, position=None, ancestors=None, visible=None):
    """A belief ``[T, K, N]`` with file colours given as palette indices (exact palette RGB)."""
    ids = np.asarray(ids)
    T, K, N = ids.shape
    return dict(
        log_weights=np.log(np.broadcast_to(np.asarray(weights, float), (T, K))),
        ids=ids,
        visible=np.ones((T, K, N), bool) if visible is None else visible,
        position=np.zeros((T, K, N, 2)) if position is None else position,
        ancestors=np.broadcast_to(np.arange(K), (T, K)).copy() if ancestors is None else np.asarray(ancestors),
        colour=RGB[np.asarray(colour_index)],
    )


def gt_of(gt_color, gt_visible, gt_position=None):
    gt_color = np.asarray(gt_color)
    T, J = gt_color.shape
    return dict(gt_position=np.zeros((T, J, 2)) if gt_position is None else gt_position,
                gt_visible=np.asarray(gt_visible, bool), gt_present=gt_color >= 0, gt_color=gt_color)


W = [0.5, 0.3, 0.2]  # particle weights, not uniform


def two_objects():
    """One step, J = 2 objects at x = -0.5 (red) and +0.5 (green), K = 3, N = 2 files on them."""
    position = np.zeros((1, 3, 2, 2))
    position[..., 0, 0], position[..., 1, 0] = -0.5, 0.5  # file 0 on object 0, file 1 on object 1
    gt_position = np.array([[[-0.5, 0.0], [0.5, 0.0]]])
    ids = np.array([[[1, 2]] * 3])
    return position, gt_position, ids


@pytest.mark.parametrize("right, expected", [("all", 1.0), ("none", 0.0)])
def test_visible_colour_match_one_and_zero(right, expected):
    position, gt_position, ids = two_objects()
    colours = np.array([[[0, 1]] * 3]) if right == "all" else np.array([[[3, 4]] * 3])
    f = appearance_figures(belief_of(ids, colours, W, position), gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx(expected)
    assert f["num_visible_object_steps"] == 2 and f["num_hidden_object_steps"] == 0
    assert np.isnan(f["hidden_colour_match"])


def test_visible_colour_match_is_the_weighted_fraction():
    position, gt_position, ids = two_objects()
    # object 0 (red): right in particles 0 and 2 (0.5 + 0.2); object 1 (green): right in particle 1 (0.3)
    colours = np.array([[[0, 3], [2, 1], [0, 0]]])
    f = appearance_figures(belief_of(ids, colours, W, position), gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_hits"] == pytest.approx(0.7 + 0.3)
    assert f["visible_colour_match"] == pytest.approx(0.5)
    # weighted, not counted: move object 1's right colour to particle 0 (still 3 right pairs of 6)
    # -> object 1 scores 0.5
    colours = np.array([[[0, 1], [2, 3], [0, 0]]])
    f = appearance_figures(belief_of(ids, colours, W, position), gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx((0.7 + 0.5) / 2)


def test_an_unmatched_visible_object_is_a_miss_and_the_matching_is_trackings():
    position, gt_position, ids = two_objects()
    position[0, 1, 0] = [-0.5, 0.9]  # particle 1's file 0 is far from object 0 (> MAX_DISTANCE)
    colours = np.array([[[0, 1]] * 3])  # every colour right
    f = appearance_figures(belief_of(ids, colours, W, position), gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx((0.7 + 1.0) / 2)
    # any active file counts, visible or not (as visible_position_error); an inactive file does not
    hidden_files = np.zeros((1, 3, 2), bool)
    f = appearance_figures(belief_of(ids, colours, W, position, visible=hidden_files),
                           gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx((0.7 + 1.0) / 2)
    ids = ids.copy()
    ids[0, 0, 1] = 0  # particle 0's file on object 1 inactive
    f = appearance_figures(belief_of(ids, colours, W, position), gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx((0.7 + 0.5) / 2)


def test_shaded_file_colours_count_as_their_palette_colour():
    position, gt_position, ids = two_objects()
    b = belief_of(ids, np.array([[[0, 1]] * 3]), W, position)
    b["colour"] = 0.35 * b["colour"]
    f = appearance_figures(b, gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    assert f["visible_colour_match"] == pytest.approx(1.0)


def test_hidden_colour_follows_the_remembered_id_through_resampling():
    # one object, visible at t = 0, hidden at t = 1, 2; K = 3, N = 2.
    # t = 0: particle k's file 0 (id 10 (k + 1)) is on the object; file 1 (id 99) elsewhere.
    # t = 1: resampled by the permutation ancestors = [2, 0, 1]: particle k descends from
    # ancestors[k], so it remembers id 30, 10, 20. Its files: particle 0 holds ids 30 (blue) and 10
    # (red, the object's colour: a trap that a memory not following the lineage would hit);
    # particle 1 holds 10 (red); particle 2 lost its file (ids 20 gone): a miss.
    # t = 2: no resampling; the object turned green; particle 0's id 30 now green, particle 1's 10 red.
    ids = np.array([[[10, 99], [20, 99], [30, 99]],
                    [[30, 10], [10, 99], [77, 99]],
                    [[30, 10], [10, 99], [77, 99]]])
    colours = np.array([[[0, 5], [0, 5], [0, 5]],
                        [[2, 0], [0, 5], [0, 0]],
                        [[1, 0], [0, 5], [1, 1]]])
    position = np.zeros((3, 3, 2, 2))
    position[0, :, 1] = 0.9  # file 1 far from the object at t = 0
    ancestors = [[0, 1, 2], [2, 0, 1], [0, 1, 2]]
    gt = gt_of([[0], [0], [1]], [[True], [False], [False]])
    f = appearance_figures(belief_of(ids, colours, W, position, ancestors), gt, SPRITES)
    assert f["num_visible_object_steps"] == 1 and f["visible_colour_match"] == pytest.approx(1.0)
    assert f["num_hidden_object_steps"] == 2
    # t = 1: particle 1 only (0.3); t = 2: particle 0 only (0.5)
    assert f["hidden_colour_hits"] == pytest.approx(0.3 + 0.5)
    assert f["hidden_colour_match"] == pytest.approx(0.4)
    assert f["hidden_file_found"] == pytest.approx((0.8 + 0.8) / 2)  # particle 2 lost it both times
    assert f["hidden_colour_match_when_found"] == pytest.approx(0.8 / 1.6)
    assert f["hidden_last_seen_rate"] == pytest.approx(0.5)  # red when last seen; green at t = 2
    assert f["hidden_colour_counts"][:2] == [1, 1] and f["hidden_chance"] == pytest.approx(0.5)
    # without resampling (identity ancestors) particle 0 would remember id 10 and hit at t = 1
    f0 = appearance_figures(belief_of(ids, colours, W, position), gt, SPRITES)
    assert f0["hidden_colour_hits"] == pytest.approx(0.5)  # (and particle 1's id 20 is gone)


def test_chance_is_the_most_common_colour_and_aggregate_pools():
    position, gt_position, ids = two_objects()
    a = appearance_figures(belief_of(ids, np.array([[[0, 1]] * 3]), W, position),
                           gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)
    b = appearance_figures(belief_of(ids, np.array([[[3, 3]] * 3]), W, position),
                           gt_of([[1, 1]], [[True, True]], gt_position), SPRITES)
    assert a["visible_chance"] == pytest.approx(0.5) and b["visible_chance"] == pytest.approx(1.0)
    pooled = aggregate([a, b])
    assert pooled["visible_colour_counts"] == [1, 3, 0, 0, 0, 0]
    assert pooled["visible_chance"] == pytest.approx(0.75)  # green, 3 of 4
    assert pooled["visible_colour_match"] == pytest.approx(0.5)  # 2 of 4 object-steps, not a mean of rates
    assert pooled["num_visible_object_steps"] == 4
    assert meets_bar(pooled) == {"visible_colour_match": False, "hidden_colour_match": False}


def test_bad_colour_shapes_are_refused():
    position, gt_position, ids = two_objects()
    b = belief_of(ids, np.array([[[0, 1]] * 3]), W, position)
    b["colour"] = b["colour"][..., :1, :]
    with pytest.raises(ValueError, match="colour"):
        appearance_figures(b, gt_of([[0, 1]], [[True, True]], gt_position), SPRITES)


# ------------------------------------------------------------------------- frame oracle ---
def test_frame_oracle_on_sprites_frames_is_one_and_catches_wrong_colours():
    eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=2, steps=12, image_size=32, segments=True)
    args = eps["pixels"].numpy(), eps["gt_segments"].numpy(), (eps["gt_visible"] & eps["gt_present"]).numpy()
    color = eps["gt_color"].numpy()
    f = frame_colour_match(*args, color, SPRITES)
    assert f["frame_colour_match"] == 1.0 and f["num_frame_object_steps"] > 20
    wrong = np.where(color >= 0, (color + 1) % 6, -1)
    assert frame_colour_match(*args, wrong, SPRITES)["frame_colour_match"] == 0.0
    # the colour alternates within its pair every 5 steps, also while hidden
    present = eps["gt_present"].numpy()
    assert (color[present] >= 0).all() and (color[~present] == -1).all()
    assert all(len(np.unique(color[e, present[e, :, j], j])) == 2 for e in range(2) for j in range(2))


def test_frame_oracle_uses_only_an_objects_own_pixels():
    seg = np.zeros((2, 4, 4, 3), np.uint8)
    seg[0, :3, :3] = SPRITES[0]  # red 3 x 3, mostly covered by the green one in front
    seg[1, 1:4, 1:4] = SPRITES[1]
    frame = seg[0].copy()
    frame[1:4, 1:4] = SPRITES[1]
    f = frame_colour_match(frame, seg, np.array([True, True]), np.array([0, 1]), SPRITES)
    assert (f["frame_colour_match"], f["num_frame_object_steps"], f["num_frame_skipped"]) == (1.0, 2, 0)
    # an invisible object is not scored, and then its pixels do not count as overlap
    f = frame_colour_match(seg[1], seg, np.array([False, True]), np.array([0, 1]), SPRITES)
    assert (f["frame_colour_match"], f["num_frame_object_steps"]) == (1.0, 1)
    # an object with no own pixel is skipped
    seg[0] = seg[1]
    f = frame_colour_match(frame, seg, np.array([True, True]), np.array([0, 1]), SPRITES)
    assert (f["num_frame_object_steps"], f["num_frame_skipped"]) == (0, 2) and np.isnan(f["frame_colour_match"])


# -------------------------------------------------------------------- the model's colours ---
@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny())


@pytest.fixture(scope="module")
def episodes():
    return heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=2, steps=4, image_size=32, segments=True)


def test_filter_episodes_colours_are_the_alpha_weighted_glimpse_means(tiny, episodes):
    K, seed = 3, 7
    traj = filter_episodes(tiny, episodes["pixels"], num_particles=K, seed=seed, colours=True)
    E, T = episodes.shape
    assert traj["colour"].shape == (E, T, K, tiny.config.num_files, 3)
    # the same filter by hand (same generator), the colours from the files' what
    tiny.eval()
    g = torch.Generator().manual_seed(seed)
    belief = tiny.init_belief([E], K)
    with torch.no_grad():
        for t in range(T):
            belief, _ = tiny.filter_step(belief, episodes["pixels"][:, t], None, generator=g)
            files = belief[keys.FILES]
            torch.testing.assert_close(traj["ids"][:, t], files[keys.ID])
            glimpse = tiny.decoder(files[keys.WHAT])  # [E, K, N, 4, g, g]
            rgb, alpha = glimpse[..., :3, :, :], glimpse[..., 3, :, :]
            by_hand = torch.einsum("ekncij,eknij->eknc", rgb, alpha) / alpha.sum((-1, -2))[..., None]
            torch.testing.assert_close(traj["colour"][:, t], by_hand, rtol=1e-5, atol=1e-6)
    tiny.train()
    # every file has one, hidden ones included; colours not asked for are not returned
    assert torch.isfinite(traj["colour"]).all() and ((traj["colour"] > 0) & (traj["colour"] < 1)).all()
    assert "colour" not in filter_episodes(tiny, episodes["pixels"][:, :2], num_particles=2)
    with pytest.raises(ValueError, match="colours"):
        filter_episodes(tiny, episodes["pixels"], num_particles=2, colours=True, files_of=lambda b: b[keys.FILES])


def test_heldout_episodes_carry_gt_color(episodes):
    c = episodes["gt_color"]
    assert c.shape == episodes["gt_visible"].shape and c.dtype == torch.int64
    assert ((c >= 0) == episodes["gt_present"]).all() and (c < len(SPRITES)).all()


def test_colour_figures_run_a_model_end_to_end(tiny, episodes):
    f = colour_figures(tiny, episodes, SPRITES, num_particles=2, chunk=1)
    assert f["num_visible_object_steps"] == int((episodes["gt_visible"] & episodes["gt_present"]).sum())
    assert 0.0 <= f["visible_colour_match"] <= 1.0 and f["frame_colour_match"] == 1.0
    assert sum(f["visible_colour_counts"]) == f["num_visible_object_steps"] and "seconds" in f
