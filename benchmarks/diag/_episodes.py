"""Shared by the diagnostics: each filtered held-out episode as the tracking metrics see it."""
from torchrl_swb.tracking import _Episode

BELIEF_KEYS = ("log_weights", "ids", "visible", "position", "ancestors")
GT_KEYS = ("gt_position", "gt_visible", "gt_present")


def episodes(tr, eps, max_distance: float = 0.3):
    """Yield ``(e, belief, gt, _Episode)`` per episode of ``filter_episodes`` output ``tr``."""
    for e in range(eps["pixels"].shape[0]):
        belief = {k: tr[k][e].numpy() for k in BELIEF_KEYS}
        gt = {k: eps[k][e].numpy() for k in GT_KEYS}
        yield e, belief, gt, _Episode(belief, gt, max_distance)
