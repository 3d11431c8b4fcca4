"""Pictures of episodes: a strip of frames and a GIF, with ground truth overlaid.

Each object gets a marker in its own colour (by ground-truth id) at its true position: a filled
dot while it is visible, a hollow ring while it is hidden (its true position is still known).
Absent objects are not drawn. Everything is numpy, so a GIF of 100 frames takes well under a
second.

Command line::

    swb-viz DATASET --episode 0 --out outputs/episode0      # writes episode0.png and .gif
    python -m torchrl_swb.viz DATASET --episode 0 --out outputs/episode0

Example:
    >>> import numpy as np
    >>> from torchrl_swb.viz import overlay_ground_truth
    >>> frames = np.zeros((3, 16, 16, 3), np.uint8)
    >>> pos = np.zeros((3, 1, 2), np.float32)
    >>> out = overlay_ground_truth(frames, pos, visible=np.array([[True], [False], [True]]),
    ...                            present=np.ones((3, 1), bool), scale=4)
    >>> out.shape, bool(out[0, 32, 32].any()), bool(out[1, 32, 32].any())   # dot vs ring centre
    ((3, 64, 64, 3), True, False)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

#: marker colours by ground-truth id (id 1 -> first row), distinct from the sprites' palette
ID_COLORS = np.array(
    [
        [255, 255, 255],
        [255, 150, 0],
        [255, 120, 200],
        [160, 255, 80],
        [120, 160, 255],
        [255, 255, 140],
        [190, 120, 255],
        [0, 200, 140],
    ],
    dtype=np.uint8,
)


def _as_numpy(x):
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)


def overlay_ground_truth(
    frames,
    position,
    visible,
    present,
    *,
    ids=None,
    scale: int = 4,
    radius: float | None = None,
) -> np.ndarray:
    """Upscale frames and draw the ground truth of every object on them.

    Args:
        frames: uint8 ``[T, H, W, 3]``.
        position: ``[T, J, 2]`` in image coordinates [-1, 1] (x right, y down).
        visible: bool ``[T, J]``: visible objects get a filled dot, hidden ones a hollow ring.
        present: bool ``[T, J]``: absent objects are skipped.

    Keyword Args:
        ids: int ``[T, J]`` ground-truth ids choosing the colours (default: j + 1).
        scale: integer upscaling factor (nearest neighbour).
        radius: ring radius in output pixels (default: 0.09 of the output width).

    Returns:
        uint8 ``[T, H * scale, W * scale, 3]``.

    Raises:
        ValueError: for inconsistent shapes, naming the argument.
    """
    frames = _as_numpy(frames)
    position, visible, present = (_as_numpy(a) for a in (position, visible, present))
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    T, H, W, _ = frames.shape
    if position.ndim != 3 or position.shape[0] != T or position.shape[-1] != 2:
        raise ValueError(f"position must be [T={T}, J, 2], got {position.shape}")
    J = position.shape[1]
    for name, a in (("visible", visible), ("present", present)):
        if a.shape != (T, J):
            raise ValueError(f"{name} must be [T={T}, J={J}], got {a.shape}")
    ids = np.broadcast_to(np.arange(1, J + 1), (T, J)) if ids is None else _as_numpy(ids)
    out = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    Ho, Wo = H * scale, W * scale
    r = radius if radius is not None else 0.09 * Wo
    yy, xx = np.mgrid[:Ho, :Wo]
    centre = (position.astype(np.float64) + 1.0) / 2.0 * np.array([Wo, Ho]) - 0.5  # [T, J, 2]
    for t in range(T):
        for j in np.flatnonzero(present[t]):  # a handful of objects per frame
            d = np.hypot(xx - centre[t, j, 0], yy - centre[t, j, 1])
            mask = d <= 0.25 * r if visible[t, j] else np.abs(d - r) <= max(1.0, 0.12 * r)
            out[t][mask] = ID_COLORS[(int(ids[t, j]) - 1) % len(ID_COLORS)]
    return out


def episode_strip(frames: np.ndarray, *, every: int = 5, max_frames: int = 12, gap: int = 2) -> np.ndarray:
    """Frames ``[T, H, W, 3]`` side by side (every ``every``-th, at most ``max_frames``)."""
    picked = frames[::every][:max_frames]
    T, H, W, C = picked.shape
    strip = np.full((H, T * W + (T - 1) * gap, C), 80, dtype=np.uint8)
    for i, f in enumerate(picked):
        strip[:, i * (W + gap) : i * (W + gap) + W] = f
    return strip


def save_episode(episode, out: str | Path, *, every: int = 5, scale: int = 4, fps: int = 10) -> tuple[Path, Path]:
    """Write ``OUT.png`` (strip) and ``OUT.gif`` of one dataset episode (a TensorDict ``[T]``).

    Padding steps (``valid`` False) are dropped.

    Returns:
        the paths of the PNG and the GIF.
    """
    import imageio.v3 as iio

    valid = _as_numpy(episode["valid"]) if "valid" in episode.keys() else slice(None)
    frames = overlay_ground_truth(
        _as_numpy(episode["pixels"])[valid],
        _as_numpy(episode["gt_position"])[valid],
        _as_numpy(episode["gt_visible"])[valid],
        _as_numpy(episode["gt_present"])[valid],
        ids=_as_numpy(episode["gt_id"])[valid],
        scale=scale,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    png, gif = out.with_suffix(".png"), out.with_suffix(".gif")
    iio.imwrite(png, episode_strip(frames, every=every))
    iio.imwrite(gif, frames, duration=1000 / fps, loop=0)
    return png, gif


def main(argv=None) -> None:
    """``swb-viz DATASET --episode E --out PREFIX``: strip PNG and GIF of one episode."""
    from .data import load_dataset

    parser = argparse.ArgumentParser(prog="swb-viz", description=main.__doc__)
    parser.add_argument("dataset", help="a dataset folder written by examples/record.py")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--out", default=None, help="output prefix (default: DATASET/episodeE)")
    parser.add_argument("--every", type=int, default=5, help="strip: every n-th frame")
    parser.add_argument("--scale", type=int, default=4)
    args = parser.parse_args(argv)
    td = load_dataset(args.dataset)
    if not 0 <= args.episode < td.shape[0]:
        parser.error(f"--episode must be in [0, {td.shape[0] - 1}], got {args.episode}")
    out = args.out or str(Path(args.dataset) / f"episode{args.episode}")
    png, gif = save_episode(td[args.episode], out, every=args.every, scale=args.scale)
    print(f"wrote {png} and {gif}")


if __name__ == "__main__":
    main()
