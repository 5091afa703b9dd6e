"""What frame-to-frame LSM can follow on a studio sequence given a perfect prediction.

The tracked-fraction target (issue 4) counts every (point, frame) pair the studio's depth test
calls visible in two or more views. Some of those a 15x15 patch cannot follow at all: a patch
at a grazing angle, on a limb that turns or is half covered, changes more between two frames
than LSM's affine model and its sigma0 limit allow. :func:`lsm_reachable` measures that share
directly, with the tracker's own matching: a pair is *reachable* when LSM could carry it from
the previous frame if the prediction were exact. It is a ceiling on the tracked share of any
tracker that follows patches frame to frame with these settings, and it says how much of what
is reachable a tracker keeps; it is not a bound on every method (a larger or adaptive patch, or
a model of the body's surface, could follow more).

Definition, per view and frame ``i`` after the point's start frame: the point is visible in
that view in frame ``i`` and ``lsm_match`` of its patch in the last earlier frame that view saw
it in (usually ``i - 1``; after an occlusion, the frame before it) at the true pixel into frame
``i``, started at the true pixel (with the tracker's half size, Gaussian weights and pull-in
limit), converges within :data:`REACH_PX` of the true pixel with sigma0 below the tracker's
``max_sigma0``. In its start frame every visible view counts (the
first frame is matched in space, not in time). A (point, frame) pair is reachable when it is
visible in two or more views and reachable in two or more.
"""

from __future__ import annotations

import numpy as np

REACH_PX = 1.0
"""How close (px) to the true pixel LSM started there must converge for a view to count."""


def lsm_reachable(seq, ids: np.ndarray, start: np.ndarray, *, half_size: int = 7,
                  lsm_sigma: float | None = 4.0, max_sigma0: float = 24.0,
                  max_shift: float = 3.0) -> np.ndarray:
    """Reachable (point, frame) pairs (T, K) bool of the key points ``ids`` (K,) of a studio
    sequence, each from its start frame ``start`` (K,) on; see the module for the definition.
    The defaults are the tracker's (``Tracker``'s ``half_size``, ``lsm_sigma``,
    ``max_sigma0``; its LSM calls use a pull-in of 3 px)."""
    from encoder.lsm import gaussian_weights, lsm_match

    ids = np.asarray(ids, dtype=np.int64)
    start = np.asarray(start, dtype=np.int64)
    T, C = seq.images.shape[:2]
    K = len(ids)
    weights = None if lsm_sigma is None else gaussian_weights(half_size, lsm_sigma)
    visible = seq.visible[:, :, ids]  # (T, C, K)
    px = seq.projections[:, :, ids]  # (T, C, K, 2)
    frames = np.arange(T)[:, None]
    views = visible & (frames >= start[None, :])[:, None, :]  # start frame: visible counts
    last = np.full((C, K), -1)  # the last frame each view saw the point in, from its start
    last[:, start == 0] = np.where(visible[0][:, start == 0], 0, -1)
    for i in range(1, T):
        for v in range(C):
            later = np.flatnonzero(views[i, v] & (i > start) & (last[v] >= 0))
            views[i, v, (i > start) & (last[v] < 0)] = False
            for j in np.unique(last[v, later]):
                sel = later[last[v, later] == j]
                res = lsm_match(seq.images[j, v], seq.images[i, v], px[j, v, sel],
                                px[i, v, sel], half_size=half_size, max_shift=max_shift,
                                weights=weights)
                with np.errstate(invalid="ignore"):
                    near = np.linalg.norm(res.points - px[i, v, sel], axis=1) < REACH_PX
                views[i, v, sel] = res.ok & (res.sigma0 < max_sigma0) & near
            last[v] = np.where(visible[i, v] & (i >= start), i, last[v])
    return (visible.sum(axis=1) >= 2) & (views.sum(axis=1) >= 2)


def tracker_settings(tracker) -> dict:
    """The keyword arguments of :func:`lsm_reachable` that a ``Tracker`` uses."""
    return {"half_size": tracker.half_size, "lsm_sigma": tracker.lsm_sigma,
            "max_sigma0": tracker.max_sigma0}
