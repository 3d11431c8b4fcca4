"""Does the belief know what colour each object is, visible and hidden?

An appearance benchmark of the world model's belief, beside the tracking figures of
:mod:`torchrl_swb.tracking` and with the same particle weights, ancestors and file <-> object
matching (:class:`torchrl_swb.tracking._Episode`, :func:`~torchrl_swb.tracking.match_files`):

1. :func:`snap_to_palette` — a colour to the nearest colour of the env's ``PALETTE``;
2. :func:`appearance_figures` — per episode, the weighted fraction of visible object-steps whose
   matched file has the object's colour (``visible_colour_match``), and of hidden object-steps
   whose *remembered* file (the id the object was last matched to, followed through resampling
   as :func:`~torchrl_swb.tracking.imagination_hit_rate` does) has the object's current colour
   (``hidden_colour_match``), with honest references (chance, the last-seen colour);
3. :func:`frame_colour_match` — the oracle: the snapped mean colour of each visible object's own
   frame pixels against ``gt_color``; checks that the snapping rule is right on that world;
4. :func:`aggregate` pools episodes; :func:`colour_figures` runs a model over held-out episodes
   (:func:`torchrl_swb.evaluate.heldout_episodes`) and returns the pooled figures.

A file's colour is the alpha-weighted mean RGB of its decoded glimpse
(:func:`torchrl_swb.evaluate.file_colours`, ``filter_episodes(..., colours=True)``), computed for
every file, visible or not.

The snapping rule
    Default ``"chromaticity"``: nearest palette colour in chromaticity ``rgb / (r + g + b)``
    (Euclidean). Chromaticity is unchanged when a colour is scaled by a factor, so a darker or
    brighter shade of a palette colour (the lit, shaded objects of 3D Food Chase, or a decoder
    whose glimpse colour is dimmed by soft alpha) snaps to that colour, where nearest-in-RGB
    snaps a dark red to whatever palette colour is darkest. Grey (r = g = b) snaps to the
    palette colour nearest to (1/3, 1/3, 1/3) (magenta for the sprites palette), so a decoder
    that draws every object grey scores the share of that colour, about chance. White light
    added on top of a dark shade (a specular or ambient term) desaturates it towards grey and
    can move it to that colour too. ``"max"`` (``rgb / max(r, g, b)``) is scale-invariant as
    well; ``"hue"`` (the hue angle alone) is blind to added white too, but reads any faint tint
    of a grey as a full colour; ``"rgb"`` is the plain nearest colour. On the frames of all three
    worlds the oracle (:func:`frame_colour_match`) scores 1.0 with ``"chromaticity"``, ``"max"``
    and ``"hue"``, and below 1 with ``"rgb"`` on Food Chase (1 miss in 4034 object-steps of 30
    episodes; a lit object's pixels are 0.4 to 1.1 times as bright as its palette colour, its
    mean colour about 0.9 times). ``benchmarks/appearance.py`` scores every rule
    (``frame_oracle_by_rule`` and ``by_rule`` in ``benchmarks/results/appearance.json``).

Chance
    ``*_chance`` is the score of the best constant guess: the share of the most common
    ground-truth colour among the scored object-steps (pooled over episodes). It is at least
    ``1 / P`` and higher when colours are unbalanced (in Food Chase each object has a fixed
    colour, so it is the share of the object seen most). ``hidden_last_seen_rate`` is the rate of
    a perfect memory of the last colour seen: the share of hidden object-steps whose current
    colour equals the colour at the object's last visible step (1 where colours never change; in
    Branching Sprites colours alternate every 5 steps, also while hidden, so remembering is not
    enough there).

Shapes (T steps, K particles, N files, J objects, P palette colours), one episode: ``belief``
holds ``log_weights [T, K]``, ``ids`` / ``visible [T, K, N]``, ``position [T, K, N, 2]``,
``ancestors [T, K]`` (as in :mod:`torchrl_swb.tracking`) and ``colour`` float ``[T, K, N, 3]`` in
[0, 1]; ``gt`` holds ``gt_position [T, J, 2]``, ``gt_visible`` / ``gt_present [T, J]`` and
``gt_color`` int ``[T, J]`` (palette index, -1 while absent).
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np

from .tracking import MAX_DISTANCE, _Episode, _ratio, remembered_ids

__all__ = [
    "RULES",
    "BARS",
    "RATIOS",
    "snap_to_palette",
    "appearance_figures",
    "frame_colour_match",
    "aggregate",
    "meets_bar",
    "colour_figures",
]

#: snapping rules of :func:`snap_to_palette` (see the module docstring).
RULES = ("chromaticity", "max", "hue", "rgb")
#: figure -> (comparison, threshold) of the appearance bar.
BARS = {"visible_colour_match": (">=", 0.9), "hidden_colour_match": (">=", 0.7)}
#: ratio -> (numerator, denominator) that :func:`aggregate` pools.
RATIOS = {
    "visible_colour_match": ("visible_colour_hits", "num_visible_object_steps"),
    "hidden_colour_match": ("hidden_colour_hits", "num_hidden_object_steps"),
    "hidden_file_found": ("hidden_found", "num_hidden_object_steps"),
    "hidden_colour_match_when_found": ("hidden_colour_hits", "hidden_found"),
    "hidden_last_seen_rate": ("hidden_last_seen_hits", "num_hidden_object_steps"),
    "frame_colour_match": ("frame_colour_hits", "num_frame_object_steps"),
}
#: per-colour count vector -> the chance figure :func:`aggregate` derives from it.
CHANCES = {"visible_colour_counts": "visible_chance", "hidden_colour_counts": "hidden_chance"}
_EPS = 1e-6


def _normalise(rgb: np.ndarray, rule: str) -> np.ndarray:
    if rule == "hue":  # the unit vector of the hue angle (opponent axes r - (g + b) / 2, (g - b) √3 / 2)
        r, g, b = np.moveaxis(rgb, -1, 0)
        v = np.stack((r - (g + b) / 2, (g - b) * np.sqrt(3) / 2), -1)
        return v / (np.linalg.norm(v, axis=-1, keepdims=True) + _EPS)
    if rule == "chromaticity":
        return rgb / (rgb.sum(-1, keepdims=True) + _EPS)
    if rule == "max":
        return rgb / (rgb.max(-1, keepdims=True) + _EPS)
    if rule == "rgb":
        return rgb
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def snap_to_palette(rgb, palette, *, rule: str = "chromaticity") -> np.ndarray:
    """Index of the nearest palette colour of each colour.

    Args:
        rgb: ``[..., 3]`` floats in [0, 1] (numpy or torch).
        palette: ``[P, 3]`` uint8 (the env module's ``PALETTE``).

    Keyword Args:
        rule: ``"chromaticity"`` (default: nearest in ``rgb / (r + g + b)``, blind to shading),
            ``"max"`` (nearest in ``rgb / max``), ``"hue"`` (nearest hue angle) or ``"rgb"``
            (plain nearest); see the module docstring for the choice.

    Returns:
        int64 ``[...]`` in ``[0, P)``; -1 where a colour is not finite.

    Raises:
        ValueError: for an unknown rule or shapes that are not ``[..., 3]`` / ``[P, 3]``.

    Example: palette colours snap to themselves, and so do their shades under the default
    rule; in plain RGB the darker magenta and yellow are nearer to red, the darkest colour.

    >>> from torchrl_swb.envs.foodchase3d import PALETTE      # red, blue, magenta, yellow
    >>> snap_to_palette(PALETTE / 255.0, PALETTE).tolist()
    [0, 1, 2, 3]
    >>> shaded = 0.4 * PALETTE / 255.0                         # the palette at 40 % brightness
    >>> snap_to_palette(shaded, PALETTE).tolist(), snap_to_palette(shaded, PALETTE, rule="rgb").tolist()
    ([0, 1, 2, 3], [0, 1, 0, 0])
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    palette = np.asarray(palette)
    if rgb.shape[-1:] != (3,) or palette.ndim != 2 or palette.shape[1] != 3:
        raise ValueError(f"need rgb [..., 3] and palette [P, 3], got {rgb.shape} and {palette.shape}")
    ref = _normalise(palette.astype(np.float64) / 255.0, rule)  # [P, 3]
    x = _normalise(np.clip(rgb, 0.0, None), rule)  # [..., 3]
    distance = ((x[..., None, :] - ref) ** 2).sum(-1)  # [..., P]
    finite = np.isfinite(rgb).all(-1)
    return np.where(finite, np.argmin(np.where(finite[..., None], distance, 0.0), -1), -1).astype(np.int64)


def _counts(colours: np.ndarray, P: int) -> list[int]:
    return np.bincount(colours, minlength=P)[:P].astype(int).tolist()


def appearance_figures(
    belief: Mapping, gt: Mapping, palette, *, rule: str = "chromaticity", max_distance: float = MAX_DISTANCE,
) -> dict:
    """The colour figures of one episode, weighted by the particle weights.

    * visible: per visible object-step ``(t, j)``, ``Σ_k w_t^k 1[snap(colour of the file matched
      to j in k) = gt_color[t, j]]``; the matching is that of
      :func:`~torchrl_swb.tracking.visible_position_error` (present objects to active files,
      visible or not, Hungarian within ``max_distance``); an unmatched object is a miss.
    * hidden: per hidden object-step (present, invisible, visible before), the same with the file
      of particle k whose id is the one remembered for j (matched to j at its last visible step
      in k's ancestor, see :func:`~torchrl_swb.tracking.imagination_hit_rate`) against j's
      *current* colour; no such file (forgotten, deleted, or never matched) is a miss.

    Args:
        belief: ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors`` (as
            :mod:`torchrl_swb.tracking`) and ``colour`` float ``[T, K, N, 3]``.
        gt: ``gt_position``, ``gt_visible``, ``gt_present`` and ``gt_color`` int ``[T, J]``.
        palette: ``[P, 3]`` uint8, what ``gt_color`` indexes.

    Keyword Args:
        rule: the rule of :func:`snap_to_palette`.
        max_distance: as :func:`~torchrl_swb.tracking.match_files`.

    Returns:
        ``visible_colour_match`` (NaN without visible objects), ``visible_colour_hits`` (weighted
        sum), ``num_visible_object_steps``, ``visible_colour_counts`` (gt colour histogram ``[P]``
        of those steps), ``visible_chance``; ``hidden_colour_match``, ``hidden_colour_hits``,
        ``num_hidden_object_steps``, ``hidden_found`` / ``hidden_file_found`` (weighted count /
        share of hidden steps where the remembered file exists), ``hidden_colour_match_when_found``,
        ``hidden_last_seen_hits`` / ``hidden_last_seen_rate``, ``hidden_colour_counts``,
        ``hidden_chance``.

    Raises:
        ValueError: for shapes that do not fit (:mod:`torchrl_swb.tracking`'s checks) or a
            ``colour`` / ``gt_color`` of another shape.

    Example: two particles with weights 0.75 / 0.25, one file each on one object; particle 0's
    file is red, particle 1's blue. The object is red, visible at t = 0, hidden at t = 1 (when it
    turns blue), and particle 0 then descends from particle 1 (``ancestors[1] = [1, 1]``).

    >>> palette = np.array([[230, 40, 40], [50, 90, 240]], dtype=np.uint8)   # red, blue
    >>> red, blue = palette / 255.0
    >>> belief = dict(log_weights=np.log([[0.75, 0.25], [0.75, 0.25]]),
    ...               ids=np.array([[[1], [2]], [[2], [2]]]), visible=np.ones((2, 2, 1), bool),
    ...               position=np.zeros((2, 2, 1, 2)), ancestors=np.array([[0, 1], [1, 1]]),
    ...               colour=np.array([[[red], [blue]], [[blue], [blue]]]))
    >>> gt = dict(gt_position=np.zeros((2, 1, 2)), gt_visible=np.array([[True], [False]]),
    ...           gt_present=np.ones((2, 1), bool), gt_color=np.array([[0], [1]]))
    >>> f = appearance_figures(belief, gt, palette)
    >>> round(f["visible_colour_match"], 6), f["num_visible_object_steps"]   # particle 0 only
    (0.75, 1)
    >>> round(f["hidden_colour_match"], 6), f["num_hidden_object_steps"]     # both remember id 2, blue
    (1.0, 1)
    >>> f["hidden_last_seen_rate"], f["visible_chance"]     # it was red when last seen
    (0.0, 1.0)
    """
    ep = _Episode(belief, gt, max_distance)
    T, K, N = ep.ids.shape
    J = ep.gt_present.shape[1]
    colour = np.asarray(belief["colour"], dtype=np.float64)
    gt_color = np.asarray(gt["gt_color"])
    if colour.shape != (T, K, N, 3) or gt_color.shape != (T, J):
        raise ValueError(f"need colour [T, K, N, 3] = {(T, K, N, 3)} and gt_color [T, J] = {(T, J)}, "
                         f"got {colour.shape} and {gt_color.shape}")
    palette = np.asarray(palette)
    P = palette.shape[0]
    snapped = snap_to_palette(colour, palette, rule=rule)  # [T, K, N]

    # visible: the matched file's colour
    match = ep.matching[0]  # [T, K, J]
    file_colour = np.take_along_axis(snapped, np.maximum(match, 0), -1)  # [T, K, J]
    hit = (match >= 0) & (file_colour == gt_color[:, None, :])
    per_object = np.einsum("tk,tkj->tj", ep.weights, hit.astype(np.float64))  # [T, J]
    vis = ep.gt_visible
    v_hits, v_count = float(per_object[vis].sum()), int(vis.sum())
    v_counts = _counts(gt_color[vis], P)

    # hidden: the remembered file's colour against the current one
    last_colour = np.full(J, -1, dtype=np.int64)
    h_hits, h_found, h_last, h_count, h_colours = 0.0, 0.0, 0, 0, []
    memory = remembered_ids(ep)
    pending = next(memory, None)
    for t in range(T):
        if pending is not None and pending[0] == t:
            _, remembered, query = pending
            same = (ep.ids[t][:, None, :] == remembered[:, :, None]) & (remembered[:, :, None] > 0)  # [K, J, N]
            found = same.any(-1)  # [K, J] (ids are unique within a particle)
            its_colour = np.take_along_axis(snapped[t], same.argmax(-1), -1)  # [K, J]
            right = found & (its_colour == gt_color[t][None, :])
            h_hits += float((ep.weights[t] @ right[:, query]).sum())
            h_found += float((ep.weights[t] @ found[:, query]).sum())
            h_last += int((last_colour[query] == gt_color[t, query]).sum())
            h_count += int(query.sum())
            h_colours.append(gt_color[t, query])
            pending = next(memory, None)
        last_colour = np.where(vis[t], gt_color[t], last_colour)
    h_counts = _counts(np.concatenate(h_colours) if h_colours else np.zeros(0, np.int64), P)
    out = {
        "visible_colour_hits": v_hits, "num_visible_object_steps": v_count, "visible_colour_counts": v_counts,
        "hidden_colour_hits": h_hits, "hidden_found": h_found, "hidden_last_seen_hits": h_last,
        "num_hidden_object_steps": h_count, "hidden_colour_counts": h_counts,
    }
    return _with_ratios(out)


def _with_ratios(sums: dict) -> dict:
    out = dict(sums)
    for name, (num, den) in RATIOS.items():
        if num in sums and den in sums:
            out[name] = _ratio(sums[num], sums[den])
    for counts, name in CHANCES.items():
        if counts in sums:
            out[name] = _ratio(max(sums[counts], default=0), sum(sums[counts]))
    return out


def frame_colour_match(pixels, gt_segments, gt_visible, gt_color, palette, *, rule: str = "chromaticity") -> dict:
    """Oracle: does the snapped mean colour of each visible object's own frame pixels give ``gt_color``?

    An object's own pixels: lit in its ``gt_segments`` mask (the object drawn alone) and in no
    other visible object's mask, so a pixel where objects overlap, whichever is in front, is not
    used. Their mean frame colour is snapped (:func:`snap_to_palette`). An object-step with no
    own pixel (fully overlapped, or outside the image) is not scored (``num_frame_skipped``).
    Scores the snapping rule, not the model: near 1 when the rule reads the world's colours.

    Args:
        pixels: uint8 ``[..., H, W, 3]`` frames (any leading dims, e.g. ``[E, T]``).
        gt_segments: uint8 ``[..., J, H, W, 3]`` (``heldout_episodes(..., segments=True)``).
        gt_visible: bool ``[..., J]``.
        gt_color: int ``[..., J]`` palette indices (-1 = absent, never scored).
        palette: ``[P, 3]`` uint8.

    Keyword Args:
        rule: the rule of :func:`snap_to_palette`.

    Returns:
        ``frame_colour_match`` (NaN when nothing is scored), ``frame_colour_hits``,
        ``num_frame_object_steps``, ``num_frame_skipped``.

    Example: a red and a blue square that overlap on a 4 x 4 frame (blue in front), the blue one
    shaded to half brightness.

    >>> palette = np.array([[230, 40, 40], [50, 90, 240]], dtype=np.uint8)
    >>> seg = np.zeros((2, 4, 4, 3), np.uint8)
    >>> seg[0, :2, :2], seg[1, 1:3, 1:3] = palette[0], palette[1]
    >>> frame = seg[0].copy(); frame[1:3, 1:3] = palette[1] // 2
    >>> f = frame_colour_match(frame, seg, np.array([True, True]), np.array([0, 1]), palette)
    >>> f["frame_colour_match"], f["num_frame_object_steps"]
    (1.0, 2)
    """
    pixels, seg = np.asarray(pixels), np.asarray(gt_segments)
    gt_visible, gt_color = np.asarray(gt_visible, bool), np.asarray(gt_color)
    lead = pixels.shape[:-3]
    if seg.shape[:-4] != lead or seg.shape[-3:] != pixels.shape[-3:] or gt_visible.shape != seg.shape[:-3] \
            or gt_color.shape != gt_visible.shape:
        raise ValueError(f"shapes do not fit: pixels {pixels.shape}, gt_segments {seg.shape}, "
                         f"gt_visible {gt_visible.shape}, gt_color {gt_color.shape}")
    scored = gt_visible & (gt_color >= 0)  # [..., J]
    lit = (seg.max(-1) > 0) & scored[..., None, None]  # [..., J, H, W]
    own = lit & (lit.sum(-3, keepdims=True) == 1)
    n = own.sum((-1, -2))  # [..., J]
    total = np.einsum("...jhw,...hwc->...jc", own.astype(np.float64), pixels.astype(np.float64) / 255.0)
    mean = total / np.maximum(n, 1)[..., None]
    ok = scored & (n > 0)
    hits = int((snap_to_palette(mean, palette, rule=rule) == gt_color)[ok].sum())
    count = int(ok.sum())
    return {"frame_colour_match": _ratio(hits, count), "frame_colour_hits": hits,
            "num_frame_object_steps": count, "num_frame_skipped": int((scored & (n == 0)).sum())}


def aggregate(episodes: Sequence[Mapping]) -> dict:
    """Pool episodes: sum numerators, denominators and colour histograms, then divide.

    Args:
        episodes: dicts of :func:`appearance_figures` and/or :func:`frame_colour_match`.

    Returns:
        The pooled sums, counts, histograms, ratios of :data:`RATIOS` and chances (the share of
        the most common colour of the pooled histogram).

    Raises:
        ValueError: for no episodes.

    >>> a = dict(visible_colour_hits=1.0, num_visible_object_steps=1, visible_colour_counts=[1, 0])
    >>> b = dict(visible_colour_hits=0.0, num_visible_object_steps=3, visible_colour_counts=[0, 3])
    >>> f = aggregate([a, b])
    >>> f["visible_colour_match"], f["visible_chance"]   # 1/4 (not the mean of 1 and 0); 3/4
    (0.25, 0.75)
    """
    if not episodes:
        raise ValueError("aggregate needs at least one episode")
    sums = {}
    for key, value in episodes[0].items():
        if key in RATIOS or key in CHANCES.values():
            continue
        if isinstance(value, list):
            sums[key] = np.sum([e[key] for e in episodes], 0).astype(int).tolist()
        else:
            sums[key] = sum(e[key] for e in episodes)
    return _with_ratios(sums)


def meets_bar(figures: Mapping) -> dict:
    """Which figures of :data:`BARS` ``figures`` meets (a NaN figure does not).

    >>> meets_bar({"visible_colour_match": 0.95, "hidden_colour_match": float("nan")})
    {'visible_colour_match': True, 'hidden_colour_match': False}
    """
    return {name: bool(figures[name] >= bar) for name, (_, bar) in BARS.items() if name in figures}


def colour_figures(model, episodes, palette, *, num_particles: int = 10, num_files: int | None = None,
                   seed: int = 0, chunk: int = 5, rule: str = "chromaticity", other_rules: Sequence[str] = (),
                   progress: bool = False, desc: str | None = None) -> dict:
    """The pooled colour figures of ``model`` on ``episodes`` (:func:`~torchrl_swb.evaluate.heldout_episodes`).

    Filters ``chunk`` episodes at a time (seeds ``seed + start``, as
    :func:`~torchrl_swb.evaluate.belief_metrics`) with ``colours=True``; recorded actions are fed
    only to a model with actions (``model.config.num_actions > 0``, as ``tracking_figures``).
    With ``gt_segments`` in ``episodes`` the frame oracle (:func:`frame_colour_match`) is added.

    Args:
        model: an :class:`~torchrl_swb.model.SWBWorldModel`.
        episodes: TensorDict ``[E, T]`` with ``pixels``, ``action``, ``gt_*`` and ``gt_color``.
        palette: ``[P, 3]`` uint8.

    Keyword Args:
        num_particles, num_files, seed: as :func:`~torchrl_swb.evaluate.filter_episodes`.
        chunk: episodes filtered together.
        rule: the rule of :func:`snap_to_palette`.
        other_rules: rules also scored on the same filter run, under ``by_rule`` (the visible,
            hidden and frame-oracle rates of each).
        progress: a tqdm bar over the episodes (``desc`` its label).

    Returns:
        :func:`aggregate`'s dict for ``rule``, ``by_rule`` when ``other_rules`` are given, and
        ``seconds``.
    """
    from tqdm.auto import tqdm

    from .evaluate import filter_episodes

    t0 = time.time()
    rules = list(dict.fromkeys((rule, *other_rules)))
    per_episode = {r: [] for r in rules}
    E = episodes.shape[0]
    has_actions = "action" in episodes.keys()
    segments = "gt_segments" in episodes.keys()
    with tqdm(total=E, disable=not progress, desc=desc, unit="episode", leave=False) as bar:
        for start in range(0, E, chunk):
            part = episodes[start:start + chunk]
            traj = filter_episodes(model, part["pixels"], part["action"] if has_actions else None,
                                   num_particles=num_particles, num_files=num_files, seed=seed + start, colours=True)
            for e in range(part.shape[0]):
                belief = {k: traj[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors",
                                                          "colour")}
                gt = {k: part[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present", "gt_color")}
                for r in rules:
                    fig = appearance_figures(belief, gt, palette, rule=r)
                    if segments:
                        fig.update(frame_colour_match(part["pixels"][e].numpy(), part["gt_segments"][e].numpy(),
                                                      gt["gt_visible"] & gt["gt_present"], gt["gt_color"], palette,
                                                      rule=r))
                    per_episode[r].append(fig)
            bar.update(part.shape[0])
    out = aggregate(per_episode[rule])
    if other_rules:
        names = ("visible_colour_match", "hidden_colour_match", "frame_colour_match")
        pooled = {r: aggregate(per_episode[r]) for r in rules}
        out["by_rule"] = {r: {k: f[k] for k in names if k in f} for r, f in pooled.items()}
    out["seconds"] = round(time.time() - t0, 1)
    return out
