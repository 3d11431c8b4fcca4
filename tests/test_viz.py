"""Pictures of episodes (torchrl_swb/viz.py)."""
import imageio.v3 as iio
import numpy as np
import pytest

from torchrl_swb.data import load_dataset, record_dataset
from torchrl_swb.viz import ID_COLORS, main, overlay_ground_truth


def test_visible_filled_hidden_hollow_absent_not_drawn():
    frames = np.zeros((3, 16, 16, 3), np.uint8)
    pos = np.array([[[-0.5, -0.5], [0.5, 0.5]]] * 3, np.float32)
    visible = np.array([[True, False], [False, True], [True, True]])
    present = np.array([[True, True], [True, True], [True, False]])
    out = overlay_ground_truth(frames, pos, visible, present, scale=4, radius=8)
    centre = {0: (15, 15), 1: (47, 47)}  # (row, col) of each object's centre in the 64x64 output
    for t in range(3):
        for j in range(2):
            r, c = centre[j]
            at_centre = out[t, r, c]
            on_ring = out[t, r, c + 8]
            if not present[t, j]:
                assert not at_centre.any() and not on_ring.any()
            elif visible[t, j]:
                np.testing.assert_array_equal(at_centre, ID_COLORS[j])
                assert not on_ring.any()
            else:
                assert not at_centre.any()
                np.testing.assert_array_equal(on_ring, ID_COLORS[j])


def test_frames_are_upscaled_exactly():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (2, 8, 8, 3), dtype=np.uint8)
    out = overlay_ground_truth(frames, np.zeros((2, 0, 2)), np.zeros((2, 0), bool), np.zeros((2, 0), bool), scale=3)
    np.testing.assert_array_equal(out[:, ::3, ::3], frames)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="position"):
        overlay_ground_truth(np.zeros((2, 8, 8, 3), np.uint8), np.zeros((3, 1, 2)), np.zeros((2, 1), bool), np.zeros((2, 1), bool))
    with pytest.raises(ValueError, match="frames"):
        overlay_ground_truth(np.zeros((2, 8, 8, 3)), np.zeros((2, 1, 2)), np.zeros((2, 1), bool), np.zeros((2, 1), bool))


def test_cli_writes_strip_and_gif(tmp_path, capsys):
    path = record_dataset("swb/BranchingSprites-NoSpawn2-v0", tmp_path / "ds", num_episodes=2, max_steps=12,
                          num_envs=1, progress=False)
    main([str(path), "--episode", "1", "--out", str(tmp_path / "ep1"), "--every", "4"])
    assert "wrote" in capsys.readouterr().out
    gif = iio.imread(tmp_path / "ep1.gif")
    assert gif.shape[0] == 12 and gif.shape[1:3] == (256, 256)
    # GIF frames are palette-quantised: compare the first frame's lit pixels to the overlay
    expected = overlay_ground_truth(*(load_dataset(path)[1][k].numpy() for k in ("pixels", "gt_position", "gt_visible", "gt_present")))
    assert np.abs(gif[0][..., :3].astype(int) - expected[0].astype(int)).mean() < 2.0
    strip = iio.imread(tmp_path / "ep1.png")
    assert strip.shape == (256, 3 * 256 + 2 * 2, 3)  # frames 0, 4, 8
    with pytest.raises(SystemExit):
        main([str(path), "--episode", "5"])
