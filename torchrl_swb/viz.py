"""Pictures of episodes: a strip of frames and a GIF, with ground truth overlaid.

Each object gets a marker in its own colour (by ground-truth id) at its true position: a filled
dot while it is visible, a hollow ring while it is hidden (its true position is still known).
Absent objects are not drawn. Everything is numpy, so a GIF of 100 frames takes well under a
second.

Belief pictures (observations above the belief trails of every particle) are drawn by
:func:`belief_panels` / :func:`belief_figure_from_model`, and logged through a TorchRL logger
(TensorBoard, W&B, CSV) at a training run's evaluations by :func:`log_belief`.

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

    Padding steps (``valid`` False) are dropped. Without ground truth (a foreign env recorded
    without a reader) the frames are drawn alone, upscaled.

    Returns:
        the paths of the PNG and the GIF.
    """
    import imageio.v3 as iio

    valid = _as_numpy(episode["valid"]) if "valid" in episode.keys() else slice(None)
    pixels = _as_numpy(episode["pixels"])[valid]
    if "gt_position" in episode.keys():
        frames = overlay_ground_truth(
            pixels,
            _as_numpy(episode["gt_position"])[valid],
            _as_numpy(episode["gt_visible"])[valid],
            _as_numpy(episode["gt_present"])[valid],
            ids=_as_numpy(episode["gt_id"])[valid] if "gt_id" in episode.keys() else None,
            scale=scale,
        )
    else:
        frames = pixels.repeat(scale, axis=-3).repeat(scale, axis=-2)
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


# ------------------------------------------------------------------------------------------------
# Belief pictures (paper Fig. "Comparison between K=1 and K=10 for Belief Tracking and Generation")
# ------------------------------------------------------------------------------------------------
#: colour of the ground-truth crosses on belief pictures (not an ID_COLORS entry)
GT_COLOR = np.array([0, 230, 255], dtype=np.uint8)
_GAP_GREY = 80


def _relative_weights(log_weights: np.ndarray) -> np.ndarray:
    """``[T, K]`` log-weights -> weights normalised per step, divided by the step's largest (in (0, 1])."""
    lw = np.asarray(log_weights, dtype=np.float64)
    top = lw.max(-1, keepdims=True)
    if not np.isfinite(top).all():
        bad = np.flatnonzero(~np.isfinite(top[:, 0]))
        raise ValueError(f"log_weights must have a finite entry at every step; steps {bad.tolist()} have none")
    return np.exp(lw - top)  # w_k / max_k w_k, never exponentiating the unnormalised weights themselves


def _stamp(radius: int, filled: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pixel offsets ``(dy, dx)`` of a disc (filled) or a ring (hollow, centre left empty)."""
    R = radius + 1
    dy, dx = np.mgrid[-R : R + 1, -R : R + 1]
    d = np.hypot(dy, dx)
    mask = d <= radius + 0.25 if filled else np.abs(d - radius) <= max(0.5, 0.15 * radius)
    return dy[mask], dx[mask]


def _trail_markers(positions, ids, visible, rel_w, columns, history, ancestors):
    """Every marker of the trail panels of ``columns``, flattened over (column, lag, particle, file).

    With ``ancestors`` the trail of particle k at step t follows its lineage (the files its
    ancestors held); without, a past step draws the particles it had then (the paper's picture).
    """
    T, K, N = ids.shape
    C = len(columns)
    lag = np.arange(history)  # [L]
    s = columns[:, None] - lag[None]  # [C, L] step of each lag
    ok = s >= 0
    s_ = np.clip(s, 0, None)
    idx = np.broadcast_to(np.arange(K), (C, history, K)).copy()  # particle index at step s
    if ancestors is not None:
        for l in range(1, history):  # a loop over lags only, vectorised over columns and particles
            step = np.clip(columns - l + 1, 0, T - 1)  # ancestors[t][k] = parent (at t - 1) of particle k
            idx[:, l] = np.take_along_axis(ancestors[step], idx[:, l - 1], axis=1)
        w = np.broadcast_to(rel_w[columns][:, None, :], (C, history, K))  # the descendant's weight
    else:
        w = rel_w[s_[..., None], idx]  # [C, L, K]
    sk = (s_[..., None], idx)  # index [C, L, K] into [T, K, ...]
    marker_ids = ids[sk]  # [C, L, K, N]
    draw = (marker_ids > 0) & ok[..., None, None]
    col = np.broadcast_to(np.arange(C)[:, None, None, None], draw.shape)[draw]
    age = np.broadcast_to(lag[None, :, None, None], draw.shape)[draw]
    weight = np.broadcast_to(w[..., None], draw.shape)[draw]
    return col, positions[sk][draw], marker_ids[draw], visible[sk][draw], weight, age


def _paint(panels: np.ndarray, col, cy, cx, colour, alpha, priority, radius, filled) -> None:
    """Alpha-blend markers into ``panels [C, H, W, 3]`` (float) in place; per pixel the top priority wins."""
    C, H, W, _ = panels.shape
    pix, src = [], []
    for r in np.unique(radius):
        for f in (False, True):
            sel = np.flatnonzero((radius == r) & (filled == f))
            if sel.size == 0:
                continue
            dy, dx = _stamp(int(r), f)
            ys, xs = cy[sel, None] + dy, cx[sel, None] + dx  # [S, P]
            inside = (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
            rows = np.broadcast_to(sel[:, None], ys.shape)[inside]
            pix.append((col[rows] * H + ys[inside]) * W + xs[inside])
            src.append(rows)
    if not pix:
        return
    pix, src = np.concatenate(pix), np.concatenate(src)
    order = np.lexsort((src, priority[src], pix))  # by pixel, then priority, then marker
    pix, src = pix[order], src[order]
    last = np.r_[pix[1:] != pix[:-1], True]  # the top marker of every covered pixel
    pix, src = pix[last], src[last]
    flat = panels.reshape(-1, 3)
    a = alpha[src, None]
    flat[pix] = (1 - a) * flat[pix] + a * colour[src]


def _mark_ground_truth(panels, columns, gt, radius: float) -> None:
    """A ``+`` at every present object's true position (``x`` while it is hidden), step t of column t."""
    pos, vis, present = (_as_numpy(gt[k]) for k in ("gt_position", "gt_visible", "gt_present"))
    C, H, W, _ = panels.shape
    arm = max(2, int(round(1.5 * radius)))
    a = np.arange(-arm, arm + 1)
    for c, t in enumerate(columns):  # a handful of objects per frame
        for j in np.flatnonzero(present[t]):
            cx, cy = np.rint((pos[t, j].astype(np.float64) + 1.0) / 2.0 * np.array([W, H]) - 0.5).astype(int)
            if vis[t, j]:  # +
                ys, xs = np.r_[cy + a, np.full_like(a, cy)], np.r_[np.full_like(a, cx), cx + a]
            else:  # x
                ys, xs = np.r_[cy + a, cy + a], np.r_[cx + a, cx - a]
            keep = (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
            panels[c, ys[keep], xs[keep]] = GT_COLOR


def _check_belief_arrays(frames, positions, ids, visible, log_weights, ancestors):
    frames, positions, ids, visible, log_weights = (
        _as_numpy(a) for a in (frames, positions, ids, visible, log_weights))
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    T = frames.shape[0]
    if ids.ndim != 3 or ids.shape[0] != T:
        raise ValueError(f"ids must be [T={T}, K, N], got {ids.shape}")
    K, N = ids.shape[1:]
    for name, a, shape in (("positions", positions, (T, K, N, 2)), ("visible", visible, (T, K, N)),
                           ("log_weights", log_weights, (T, K))):
        if a.shape != shape:
            raise ValueError(f"{name} must be {list(shape)} (T, K, N from frames and ids), got {list(a.shape)}")
    if ancestors is not None:
        ancestors = _as_numpy(ancestors).astype(np.int64)
        if ancestors.shape != (T, K) or (ancestors < 0).any() or (ancestors >= K).any():
            raise ValueError(f"ancestors must be [T={T}, K={K}] indices in [0, K), got {ancestors.shape}")
    return frames, positions.astype(np.float64), ids.astype(np.int64), visible.astype(bool), log_weights, ancestors


def belief_panels(frames, positions, ids, visible, log_weights, *, history: int = 8, scale: int = 4, gt=None,
                  ancestors=None, columns=None, radius: float | None = None, backdrop: float = 0.3,
                  gap: int = 2) -> np.ndarray:
    """One picture per step: the observation above the belief trails (paper Fig. "K=1 and K=10").

    The trail panel of step t shows, for every particle k and every active file n (id > 0), the
    positions of the last ``history`` steps (t - history + 1 .. t), coloured by id
    (:data:`ID_COLORS`, id 1 -> first row), a filled disc where the file was visible and a hollow
    ring where it was not (imagination). Heavier particles draw bigger and more opaque markers
    (size and alpha grow with w_k / max_k w_k of the step); older positions fade. Inactive files
    (id 0) are not drawn. The panel's backdrop is the observation dimmed by ``backdrop``.

    Args:
        frames: uint8 observations ``[T, H, W, 3]``.
        positions: file positions ``[T, K, N, 2]`` in image coordinates [-1, 1] (x right, y down).
        ids: long ``[T, K, N]`` (0 = inactive). visible: bool ``[T, K, N]``.
        log_weights: ``[T, K]`` particle log-weights (normalised or not; a step with no finite
            entry is an error).

    Keyword Args:
        history: positions per trail (the paper's 8).
        scale: integer upscaling (nearest neighbour) of observations and panels.
        gt: optional mapping with ``gt_position [T, J, 2]``, ``gt_visible``, ``gt_present [T, J]``
            (an episode of :func:`~torchrl_swb.evaluate.heldout_episodes`): a :data:`GT_COLOR`
            ``+`` at each true position (``x`` while hidden).
        ancestors: ``[T, K]`` resampling indices (``filter_episodes``): trails then follow each
            particle's lineage and take its current weight; without, step s draws its own particles.
        columns: the steps to draw (default all).
        radius: marker radius of the heaviest particle in output pixels (default 2 % of the width).
        backdrop: brightness of the observation behind the trails (0 = black).
        gap: grey rows between the observation and the panel.

    Returns:
        uint8 ``[C, 2 * H * scale + gap, W * scale, 3]`` (C = number of columns).

    Raises:
        ValueError: for inconsistent shapes, naming the argument, or a step with no finite weight.

    Example:
        >>> import numpy as np
        >>> from torchrl_swb.viz import ID_COLORS, belief_panels
        >>> T, K, N = 2, 1, 1
        >>> frames = np.zeros((T, 16, 16, 3), np.uint8)
        >>> pos, ids = np.zeros((T, K, N, 2)), np.ones((T, K, N), int)        # file id 1 at the centre
        >>> out = belief_panels(frames, pos, ids, np.ones((T, K, N), bool), np.zeros((T, K)))
        >>> out.shape, bool((out[1, 64 + 2 + 32, 32] == ID_COLORS[0]).all())  # [T, 2 H + gap, W, 3]
        ((2, 130, 64, 3), True)
    """
    frames, positions, ids, visible, log_weights, ancestors = _check_belief_arrays(
        frames, positions, ids, visible, log_weights, ancestors)
    if not isinstance(history, int) or history < 1:
        raise ValueError(f"history must be a positive int, got {history!r}")
    T, H, W, _ = frames.shape
    columns = np.arange(T) if columns is None else np.asarray(columns, dtype=np.int64)
    up = frames[columns].repeat(scale, axis=1).repeat(scale, axis=2)  # [C, Ho, Wo, 3]
    C, Ho, Wo, _ = up.shape
    r0 = radius if radius is not None else max(2.0, 0.02 * Wo)
    panels = up.astype(np.float32) * backdrop
    col, pos, mid, vis, w, age = _trail_markers(positions, ids, visible, _relative_weights(log_weights), columns,
                                                history, ancestors)
    centre = np.rint((pos + 1.0) / 2.0 * np.array([Wo, Ho]) - 0.5).astype(np.int64)  # [Q, 2] (x, y)
    fade = 1.0 - 0.5 * age / history
    _paint(panels, col, centre[:, 1], centre[:, 0], ID_COLORS[(mid - 1) % len(ID_COLORS)].astype(np.float32),
           ((0.25 + 0.75 * w) * fade).astype(np.float32), (history - age) * 1024 + np.rint(1000 * w).astype(np.int64),
           np.maximum(1, np.rint(r0 * (0.5 + 0.5 * w))).astype(np.int64), vis)
    if gt is not None:
        _mark_ground_truth(panels, columns, gt, r0)
    sep = np.full((C, gap, Wo, 3), _GAP_GREY, np.uint8)
    return np.concatenate((up, sep, np.clip(np.rint(panels), 0, 255).astype(np.uint8)), axis=1)


def belief_trails(frames, positions, ids, visible, log_weights, *, history: int = 8, scale: int = 4, gt=None,
                  ancestors=None, every: int = 1, max_frames: int | None = None, gap: int = 2, **kwargs) -> np.ndarray:
    """The paper's belief figure as one image: observations on top, belief trails below, one column a step.

    Arguments as :func:`belief_panels` (``kwargs`` go there: ``radius``, ``backdrop``); the
    columns are every ``every``-th step (at most ``max_frames``), each trail still drawing its full
    ``history``. Returns uint8 ``[2 * H * scale + gap, C * (W * scale + gap) - gap, 3]``.
    """
    T = _as_numpy(frames).shape[0]
    columns = np.arange(0, T, every)[:max_frames]
    panels = belief_panels(frames, positions, ids, visible, log_weights, history=history, scale=scale, gt=gt,
                           ancestors=ancestors, columns=columns, gap=gap, **kwargs)
    return episode_strip(panels, every=1, max_frames=len(panels), gap=gap)


def save_belief_figure(out, frames, positions, ids, visible, log_weights, *, every: int = 5, max_frames: int = 12,
                       fps: int = 5, segments=None, **kwargs) -> tuple[Path, Path]:
    """Write ``OUT.png`` (:func:`belief_trails`, every ``every``-th step) and ``OUT.gif`` (every step).

    ``kwargs`` go to :func:`belief_panels` (``history``, ``scale``, ``gt``, ``ancestors``, ...).
    ``segments``: optional uint8 ``[T, h, W * scale, 3]`` rows (:func:`segment_row`) added under
    each panel. Returns the paths of the PNG and the GIF (T frames).
    """
    import imageio.v3 as iio

    panels = belief_panels(frames, positions, ids, visible, log_weights, **kwargs)  # [T, Hp, Wp, 3]
    if segments is not None:
        gap = kwargs.get("gap", 2)
        sep = np.full((panels.shape[0], gap, panels.shape[2], 3), _GAP_GREY, np.uint8)
        panels = np.concatenate((panels, sep, _as_numpy(segments)), axis=1)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    png, gif = out.with_suffix(".png"), out.with_suffix(".gif")
    iio.imwrite(png, episode_strip(panels, every=every, max_frames=max_frames))
    iio.imwrite(gif, panels, duration=1000 / fps, loop=0)
    return png, gif


def file_segments(model, belief, *, particle: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each active file of one particle rendered alone (``model.renderer``, one file in the mask).

    Args:
        model: an :class:`~torchrl_swb.model.SWBWorldModel`.
        belief: a belief TensorDict of one env, batch ``[K]``.

    Keyword Args:
        particle: which particle (default: the heaviest).

    Returns:
        ``(images uint8 [N, S, S, 3], ids [N])``; an inactive file's image is black. Hidden files
        are rendered too (their imagined appearance at their believed position).
    """
    import torch

    from . import keys

    if belief.batch_dims != 1:
        raise ValueError(f"belief must have batch [K] (one env), got {list(belief.batch_size)}")
    k = int(belief[keys.LOG_WEIGHTS].argmax()) if particle is None else int(particle)
    files = belief[keys.FILES][k]  # [N]
    N = files.batch_size[0]
    where = torch.cat((files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH]), -1)  # [N, 5]
    alone = torch.eye(N, dtype=torch.bool) & (files[keys.ID] > 0)[None]  # [N (image), N (file)]
    with torch.no_grad():
        img = model.renderer(files[keys.WHAT].expand(N, N, -1), where.expand(N, N, 5), alone)  # [N, 3, S, S]
    images = (img.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return images, files[keys.ID].numpy()


def segment_row(images: np.ndarray, ids: np.ndarray, visible: np.ndarray, *, width: int) -> np.ndarray:
    """Tile one step's file images ``[N, S, S, 3]`` into a row ``width`` wide, framed by id colour.

    A hidden file's tile is shown at half brightness; an inactive file's frame is grey.
    Returns uint8 ``[h, width, 3]``: square tiles of side h, a whole multiple of S when
    ``width >= N * S``, else ``width // N`` (nearest-neighbour subsampling).
    """
    N, S = images.shape[:2]
    side = (width // (N * S)) * S if width >= N * S else width // N
    pick = np.arange(side) * S // side  # nearest-neighbour resampling S -> side
    row = np.full((side, width, 3), 30, np.uint8)
    for n in range(N):  # N tiles (a handful)
        tile = images[n][pick][:, pick]
        if not visible[n]:
            tile = tile // 2
        frame = ID_COLORS[(int(ids[n]) - 1) % len(ID_COLORS)] if ids[n] > 0 else np.array([_GAP_GREY] * 3, np.uint8)
        tile[[0, -1], :], tile[:, [0, -1]] = frame, frame
        row[:, n * side : (n + 1) * side] = tile
    return row


def belief_figure_from_model(model, episode, num_particles: int = 10, path="outputs/belief", *, seed: int = 0,
                             lineage: bool = True, show_gt: bool = True, segments: bool = False,
                             **kwargs) -> tuple[Path, Path]:
    """Filter one episode (:func:`~torchrl_swb.evaluate.filter_episodes`) and write its belief figure.

    Args:
        model: an :class:`~torchrl_swb.model.SWBWorldModel`.
        episode: a TensorDict ``[T]`` with ``pixels`` (and ``gt_*``, ``action`` when present), e.g.
            ``heldout_episodes(...)[e]`` (``action`` a_{t-1} beside x_t) or a dataset episode (``action``
            a_t beside x_t, shifted here; padding steps, ``valid`` False, dropped).
        num_particles: K. path: output prefix (``PATH.png``, ``PATH.gif``).

    Keyword Args:
        seed: the filter's seed. lineage: trails follow each particle's ancestors.
        show_gt: mark the ground truth when the episode has it.
        segments: add a row per step with each file of the heaviest particle rendered alone
            (:func:`file_segments`; a second filtering pass with the same seed, so the same beliefs).
        kwargs: to :func:`save_belief_figure` / :func:`belief_panels` (``history``, ``scale``, ``every``, ...).

    Returns:
        the paths of the PNG and the GIF.
    """
    from .evaluate import filter_episodes

    pixels, actions, valid = _episode_inputs(episode)
    traj = filter_episodes(model, pixels[None], actions, num_particles=num_particles, seed=seed)
    traj = {k: v[0].numpy() for k, v in traj.items()}
    gt = _episode_ground_truth(episode, valid) if show_gt else None
    rows = None
    if segments:
        width = model.config.image_size * kwargs.get("scale", 4)
        rows = np.stack([segment_row(img, ids, vis, width=width)
                         for img, ids, vis in _segments_per_step(model, pixels, actions, num_particles, seed)])
    return save_belief_figure(path, _as_numpy(pixels), traj["position"], traj["ids"], traj["visible"],
                              traj["log_weights"], gt=gt, ancestors=traj["ancestors"] if lineage else None,
                              segments=rows, **kwargs)


def _episode_inputs(episode):
    """``(pixels [T, S, S, 3], actions [1, T] or None, valid)`` of an episode for the filter.

    A dataset episode (it has ``valid``) stores a_t beside x_t: its actions are shifted to the
    a_{t-1} the filter reads and its padding steps dropped; any other episode (``heldout_episodes``,
    :func:`episode_from_rollout`) already holds a_{t-1}.
    """
    import torch

    valid = torch.as_tensor(_as_numpy(episode["valid"])).bool() if "valid" in episode.keys() else slice(None)
    pixels = torch.as_tensor(_as_numpy(episode["pixels"]))[valid]
    actions = None
    if "action" in episode.keys():
        actions = torch.as_tensor(_as_numpy(episode["action"]))
        if "valid" in episode.keys():  # a dataset episode stores a_t beside x_t; the filter reads a_{t-1}
            actions = torch.cat([torch.zeros_like(actions[:1]), actions[:-1]])
        actions = actions[valid][None]
    return pixels, actions, valid


def _episode_ground_truth(episode, valid):
    """The ``gt_*`` arrays :func:`belief_panels` marks, or ``None`` when the episode has none."""
    if "gt_position" not in episode.keys():
        return None
    return {k: _as_numpy(episode[k])[_as_numpy(valid) if not isinstance(valid, slice) else valid]
            for k in ("gt_position", "gt_visible", "gt_present")}


def _segments_per_step(model, pixels, actions, num_particles: int, seed: int):
    """Yield ``(images [N, S, S, 3], ids [N], visible [N])`` of the heaviest particle at every step.

    Replays :func:`~torchrl_swb.evaluate.filter_episodes` (eval mode, the same generator and calls).
    """
    import torch

    from . import keys

    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    belief = model.init_belief([1], num_particles)
    try:
        with torch.no_grad():
            for t in range(pixels.shape[0]):  # a loop over time only
                a = None if actions is None or model.config.num_actions == 0 else actions[:, t]
                belief, _ = model.filter_step(belief, pixels[t][None], a, generator=g)
                images, ids = file_segments(model, belief[0])
                k = int(belief[keys.LOG_WEIGHTS][0].argmax())
                yield images, ids, belief[keys.FILES, keys.VISIBLE][0, k].numpy()
    finally:
        model.train(was_training)



# ------------------------------------------------------------------------------------------------
# Belief pictures in a TorchRL logger (TensorBoard, W&B, CSV), at every evaluation of a run
# ------------------------------------------------------------------------------------------------
def _is_aesmc(model) -> bool:
    from .baselines.aesmc import AESMCWorldModel

    return isinstance(model, AESMCWorldModel)


def reconstruction_panels(model, pixels, actions=None, *, num_particles: int = 10, seed: int = 0, scale: int = 4,
                          gap: int = 2) -> np.ndarray:
    """The picture of an unstructured (AESMC) belief: each observation above the belief's reconstruction.

    The reconstruction of step t is the weight-averaged decoded mean of the K particles just
    filtered with x_t (:class:`~torchrl_swb.baselines.aesmc.AESMCStepOutput` ``rendered``, weighted
    by the new normalised weights): what the belief holds of the frame, with no object to mark.

    Args:
        model: an :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` (eval mode while filtering).
        pixels: uint8 ``[T, S, S, 3]``. actions: ``[1, T]`` (a_{t-1} beside x_t) or ``None``.

    Returns:
        uint8 ``[T, 2 * S * scale + gap, S * scale, 3]``, the layout of :func:`belief_panels`.
    """
    import torch

    from . import keys

    pixels = torch.as_tensor(_as_numpy(pixels))
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    belief = model.init_belief([1], num_particles)
    out = []
    try:
        with torch.no_grad():
            for t in range(pixels.shape[0]):  # a loop over time only
                a = None if actions is None or model.config.num_actions == 0 else actions[:, t]
                belief, step = model.filter_step(belief, pixels[t][None], a, generator=g)
                w = belief[keys.LOG_WEIGHTS].exp()[..., None, None, None]  # [1, K, 1, 1, 1]
                out.append((w * step.rendered).sum(-4)[0])  # [3, S, S]
    finally:
        model.train(was_training)
    recon = (torch.stack(out).clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    up = lambda f: f.repeat(scale, axis=1).repeat(scale, axis=2)  # noqa: E731
    obs = up(_as_numpy(pixels))
    sep = np.full((obs.shape[0], gap, obs.shape[2], 3), _GAP_GREY, np.uint8)
    return np.concatenate((obs, sep, up(recon)), axis=1)


def belief_frames(model, episode, *, num_particles: int = 10, seed: int = 0, lineage: bool = True,
                  show_gt: bool = True, **kwargs) -> np.ndarray:
    """Filter one episode with ``model`` and draw its belief, one panel per step.

    An :class:`~torchrl_swb.model.SWBWorldModel` gives :func:`belief_panels` (the belief trails of
    :func:`belief_figure_from_model`, without the segment rows); an
    :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` gives :func:`reconstruction_panels`.

    Args:
        model: the world model. episode: a TensorDict / mapping ``[T]`` with ``pixels`` (and
            ``action``, ``gt_*``, ``valid`` when present) as :func:`belief_figure_from_model` takes.

    Keyword Args:
        num_particles: K. seed: the filter's seed. lineage: trails follow each particle's ancestors.
        show_gt: mark the ground truth when the episode has it.
        kwargs: to :func:`belief_panels` (``history``, ``scale``, ``radius``, ...); an AESMC model
            takes only ``scale`` and ``gap``.

    Returns:
        uint8 ``[T, H, W, 3]``.
    """
    from .evaluate import filter_episodes

    pixels, actions, valid = _episode_inputs(episode)
    if _is_aesmc(model):
        return reconstruction_panels(model, pixels, actions, num_particles=num_particles, seed=seed,
                                     **{k: kwargs[k] for k in ("scale", "gap") if k in kwargs})
    traj = filter_episodes(model, pixels[None], actions, num_particles=num_particles, seed=seed)
    traj = {k: v[0].numpy() for k, v in traj.items()}
    return belief_panels(_as_numpy(pixels), traj["position"], traj["ids"], traj["visible"], traj["log_weights"],
                         gt=_episode_ground_truth(episode, valid) if show_gt else None,
                         ancestors=traj["ancestors"] if lineage else None, **kwargs)


def episode_from_rollout(rollout, index: int = 0, *, pixels_key="pixels", action_key="action") -> dict:
    """The first episode of env ``index`` in a TorchRL rollout ``[E, T]`` (or ``[T]``), as the
    filter reads it: ``{"pixels": x_{0:n}, "action": a_{t-1} (0 at t = 0)}``.

    The episode ends at the first ``("next", "done")`` (the whole rollout when none). A one-hot
    action becomes its index.
    """
    import torch

    row = rollout[index] if rollout.batch_dims > 1 else rollout
    T = row.batch_size[0]
    done = row["next", "done"].reshape(T, -1).any(-1)
    n = int(done.nonzero()[0, 0]) + 1 if bool(done.any()) else T
    action = row[action_key][:n]
    if action.dim() > 1:  # one-hot [n, A]
        action = action.long().argmax(-1)
    action = action.long()
    return {"pixels": row[pixels_key][:n], "action": torch.cat([torch.zeros_like(action[:1]), action[:-1]])}


def _even(frames: np.ndarray) -> np.ndarray:
    """``[..., H, W, 3]`` padded (grey) to an even height and width: the H.264 encoder needs them."""
    H, W = frames.shape[-3:-1]
    if H % 2 == 0 and W % 2 == 0:
        return frames
    pad = [(0, 0)] * (frames.ndim - 3) + [(0, H % 2), (0, W % 2), (0, 0)]
    return np.pad(frames, pad, constant_values=_GAP_GREY)


def _video_tensor(frames: np.ndarray):
    """uint8 ``[T, H, W, 3]`` -> the ``[1, T, 3, H, W]`` tensor ``Logger.log_video`` takes."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)[None]


def _gif_bytes(frames: np.ndarray, fps: int) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", frames, extension=".gif", duration=1000 / fps, loop=0)


def log_pictures(logger, frames: np.ndarray, strip: np.ndarray, *, step: int, name: str = "belief",
                 fps: int = 5) -> dict:
    """Write an animation ``frames`` (uint8 ``[T, H, W, 3]``) and a picture ``strip`` (uint8
    ``[h, w, 3]``) to a TorchRL logger, as ``name`` and ``name + "_strip"`` at ``step``.

    What each logger gets:

    - ``TensorboardLogger``: the animation as an animated GIF image summary (what
      ``SummaryWriter.add_video`` writes, encoded here with imageio, so moviepy is not needed) and
      the strip through ``add_image``: both in TensorBoard's Images tab.
    - ``WandbLogger``: ``wandb.Video`` of a GIF (written under the run's folder) and
      ``wandb.Image`` of the strip, in one ``log`` call at ``step``.
    - ``CSVLogger``: ``log_video`` of ``[1, T, 3, H, W]`` and of the strip as a 1-frame video
      ``[1, 1, 3, h, w]`` (the CSV logger has no images): ``<exp>/videos/NAME_STEP.pt`` (or
      ``.mp4``, ``.memmap``, by its ``video_format``). ``get_logger("csv")`` asks for mp4, which needs
      torchcodec; without it the two files are written as ``<exp>/videos/NAME_STEP.gif`` and
      ``<exp>/videos/NAME_strip_STEP.png`` instead.
    - any other logger: ``log_video`` of both, as for CSV.

    Videos are padded (grey) to an even height and width. ``logger=None`` writes nothing.

    Returns:
        ``{"frames": T, "size": (H, W), "video": where, "strip": where}``, ``where`` a path for
        the CSV logger and the tag otherwise (``{}`` for ``logger=None``).
    """
    import importlib.util

    from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

    if logger is None:
        return {}
    frames, strip = np.asarray(frames, np.uint8), np.asarray(strip, np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or strip.ndim != 3 or strip.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3] and strip [h, w, 3], got {frames.shape} and {strip.shape}")
    info = {"frames": int(frames.shape[0]), "size": tuple(int(d) for d in frames.shape[1:3]),
            "video": name, "strip": f"{name}_strip"}
    step = int(step)
    if isinstance(logger, TensorboardLogger):
        from tensorboard.compat.proto.summary_pb2 import Summary

        writer = logger.experiment
        T, H, W, C = frames.shape
        image = Summary.Image(height=H, width=W, colorspace=C, encoded_image_string=_gif_bytes(frames, fps))
        writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=name, image=image)]), step)
        writer.add_image(f"{name}_strip", strip, global_step=step, dataformats="HWC")
        writer.flush()
        return info
    if isinstance(logger, WandbLogger):
        import wandb

        run = logger.experiment
        gif = Path(run.dir) / "belief_gifs" / f"{name.replace('/', '_')}_{step}.gif"
        gif.parent.mkdir(parents=True, exist_ok=True)
        gif.write_bytes(_gif_bytes(frames, fps))
        payload = {name: wandb.Video(str(gif), fps=fps, format="gif"), f"{name}_strip": wandb.Image(strip)}
        log = getattr(logger, "_log_payload", None)  # TorchRL's per-group step bookkeeping, as log_scalar
        log(payload, step=step) if log is not None else run.log(payload, step=step)
        return info
    if isinstance(logger, CSVLogger):
        exp = logger.experiment
        videos = Path(exp.log_dir) / "videos"
        if exp.video_format == "mp4" and importlib.util.find_spec("torchcodec") is None:
            import imageio.v3 as iio

            gif, png = videos / f"{name}_{step}.gif", videos / f"{name}_strip_{step}.png"
            gif.parent.mkdir(parents=True, exist_ok=True)
            gif.write_bytes(_gif_bytes(frames, fps))
            iio.imwrite(png, strip)
            return {**info, "video": gif, "strip": png}
        ext = {"pt": ".pt", "memmap": ".memmap", "mp4": ".mp4"}.get(exp.video_format, "")
        kwargs = {"fps": fps} if exp.video_format == "mp4" else {}
        logger.log_video(name, _video_tensor(_even(frames)), step=step, **kwargs)
        logger.log_video(f"{name}_strip", _video_tensor(_even(strip[None])), step=step, **kwargs)
        return {**info, "video": videos / f"{name}_{step}{ext}", "strip": videos / f"{name}_strip_{step}{ext}"}
    logger.log_video(name, _video_tensor(_even(frames)), step=step)
    logger.log_video(f"{name}_strip", _video_tensor(_even(strip[None])), step=step)
    return info


def log_belief(logger, model, episode, *, step: int, num_particles: int = 10, name: str = "belief", seed: int = 0,
               every: int = 5, max_frames: int = 12, fps: int = 5, scale: int = 2, **kwargs) -> dict:
    """Filter one episode and log its belief picture through a TorchRL logger (:func:`log_pictures`).

    The animation is :func:`belief_frames` (every step: the observation above the belief trails,
    or above an AESMC model's reconstruction); the strip is every ``every``-th of its panels (at
    most ``max_frames``), the PNG of :func:`save_belief_figure`. The global torch RNG is left as it
    was (the filter draws from its own generator), so a run's random stream does not depend on
    whether it logs pictures.

    Args:
        logger: a TorchRL ``Logger`` (``CSVLogger``, ``TensorboardLogger``, ``WandbLogger``, ...) or
            ``None`` (nothing is filtered or written).
        model: the world model. episode: a TensorDict / mapping ``[T]`` (:func:`belief_frames`), e.g.
            ``heldout_episodes(...)[0]`` or :func:`episode_from_rollout` of an evaluation rollout.

    Keyword Args:
        step: the logger's step (iteration, frames). num_particles: K. name: the tag.
        seed, kwargs: to :func:`belief_frames` (``lineage``, ``show_gt``, ``history``, ...).
        every, max_frames: the strip's columns. fps: the animation's speed. scale: upscaling.

    Returns:
        what :func:`log_pictures` returns.

    Example:
        >>> import tempfile
        >>> from torchrl.record.loggers import CSVLogger
        >>> from torchrl_swb import SWBConfig, SWBWorldModel
        >>> from torchrl_swb.evaluate import heldout_episodes
        >>> from torchrl_swb.viz import log_belief
        >>> episode = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=1, steps=3, image_size=32)[0]
        >>> logger = CSVLogger("run", log_dir=tempfile.mkdtemp(), video_format="pt")
        >>> out = log_belief(logger, SWBWorldModel(SWBConfig.tiny()), episode, step=7, num_particles=2)
        >>> out["frames"], out["size"], out["video"].name                  # [T, 2 * 32 * 2 + 2, 32 * 2]
        (3, (130, 64), 'belief_7.pt')
    """
    import torch

    if logger is None:
        return {}
    with torch.random.fork_rng(devices=[]):
        frames = belief_frames(model, episode, num_particles=num_particles, seed=seed, scale=scale, **kwargs)
    strip = episode_strip(frames, every=every, max_frames=max_frames)
    return log_pictures(logger, frames, strip, step=step, name=name, fps=fps)


if __name__ == "__main__":
    main()


def futures_overlay(frame, positions, active, *, chosen=None, first=None, scale: int = 4, radius: int = 1) -> np.ndarray:
    """A planner's imagined futures drawn over an observation (``examples/plan.py``'s GIF).

    Args:
        frame: uint8 observation ``[H, W, 3]``.
        positions: imagined file positions ``[F, D, N, 2]`` (futures, depth, files; image
            coordinates [-1, 1], x right, y down), e.g. ``planner.last_futures[1]``.
        active: bool ``[F, D, N]``: files that exist in that future.

    Keyword Args:
        chosen, first: the chosen first action and each future's first action ``[F]``: futures that
            start with ``chosen`` are drawn bright, the others faint.
        scale: integer upscaling of the frame. radius: marker radius in upscaled pixels.

    Returns:
        uint8 ``[H * scale, W * scale, 3]``: file slot n of every future coloured by
        :data:`ID_COLORS` ``[n]``, later steps of a future fainter.

    Example:
        >>> frame = np.zeros((8, 8, 3), np.uint8)
        >>> pos = np.zeros((2, 3, 1, 2)); act = np.ones((2, 3, 1), bool)
        >>> futures_overlay(frame, pos, act, scale=2).shape
        (16, 16, 3)
    """
    frame, positions, active = _as_numpy(frame), _as_numpy(positions).astype(float), _as_numpy(active).astype(bool)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"frame must be uint8 [H, W, 3], got shape {frame.shape}")
    if positions.ndim != 4 or positions.shape[-1] != 2 or active.shape != positions.shape[:-1]:
        raise ValueError(f"positions must be [F, D, N, 2] and active [F, D, N], got {positions.shape} and {active.shape}")
    H, W = frame.shape[:2]
    img = np.kron(frame, np.ones((scale, scale, 1), dtype=np.uint8)).astype(np.float64)[None]  # [1, H s, W s, 3]
    F, D, N = active.shape
    bright = np.ones(F, bool) if chosen is None or first is None else (_as_numpy(first) == chosen)
    f, d, n = np.nonzero(active)
    cx = np.clip(((positions[f, d, n, 0] + 1) / 2 * W * scale).astype(int), 0, W * scale - 1)
    cy = np.clip(((positions[f, d, n, 1] + 1) / 2 * H * scale).astype(int), 0, H * scale - 1)
    alpha = np.where(bright[f], 0.9, 0.25) * (1 - 0.6 * d / max(D - 1, 1))
    colour = ID_COLORS[n % len(ID_COLORS)].astype(np.float64)
    _paint(img, np.zeros_like(f), cy, cx, colour, alpha, bright[f].astype(int) * D - d, np.full(len(f), radius),
           np.ones(len(f), bool))
    return np.clip(img[0], 0, 255).astype(np.uint8)
