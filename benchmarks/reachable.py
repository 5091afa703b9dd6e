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

:func:`spatial_floor` is the same kind of ceiling for precision: the 3-D error that the
tracker's spatial matching alone leaves when it starts from the true centre pixel.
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


def spatial_floor(seq, ids: np.ndarray, *, half_size: int = 7, lsm_sigma: float | None = 4.0,
                  refine_sigma: float | None = 2.0, refine_px: float = 0.5,
                  max_sigma0: float = 24.0, every: int = 2, seed: int = 0) -> dict:
    """How precisely the tracker's spatial matching alone places points on a studio sequence.

    In every ``every``-th frame, each key point ``ids`` visible in all three views is matched
    from its *true* centre pixel into both side views by ``lsm_match`` (the tracker's half
    size, Gaussian weights, 3 px pull-in and sigma0 limit; then, as the tracker's spatial
    step does, refined with ``refine_sigma`` weights where that stays within ``refine_px``),
    started within 1 px of the true side pixel (uniform, seeded), and triangulated from the
    three views. No temporal step, prediction or filter: the 3-D error left is the spatial
    match's own, a floor under the tracker's (its drift and gross errors come on top).

    Returns ``rms_mm``, ``median_mm`` and ``p95_mm`` of the triangulated points against the
    truth, ``disparity_rms_px`` and ``disparity_median_px`` (the side views' error along
    x, the studio rig's epipolar direction), ``depth_per_px_mm`` (the depth change per pixel
    of disparity between the centre and a side camera at the points' median depth:
    ``Z^2 / (f B)``), ``matches`` (points triangulated) and ``tried``.
    """
    from encoder.lsm import gaussian_weights, lsm_match
    from shared.camera import triangulate

    cams = seq.rig.cameras
    c = seq.rig.centre
    sides = [v for v in range(len(cams)) if v != c]
    rng = np.random.default_rng(seed)
    w = None if lsm_sigma is None else gaussian_weights(half_size, lsm_sigma)
    w_fine = None if refine_sigma is None else gaussian_weights(half_size, refine_sigma)
    errs, disp, depths, tried = [], [], [], 0
    for t in range(0, len(seq.images), every):
        k = ids[seq.visible[t][:, ids].all(axis=0)]
        if not k.size:
            continue
        tried += k.size
        centre = seq.projections[t, c, k]
        px = np.full((len(cams), k.size, 2), np.nan)
        px[c] = centre
        for v in sides:
            true = seq.projections[t, v, k]
            r = lsm_match(seq.images[t, c], seq.images[t, v], centre,
                          true + rng.uniform(-1, 1, true.shape), half_size=half_size,
                          max_shift=3.0, weights=w)
            ok = r.ok & (r.sigma0 < max_sigma0)
            found = np.where(ok[:, None], r.points, np.nan)
            if w_fine is not None and ok.any():
                f = lsm_match(seq.images[t, c], seq.images[t, v], centre[ok], found[ok],
                              half_size=half_size, max_shift=3.0, weights=w_fine)
                near = (f.ok & (f.sigma0 < max_sigma0)
                        & (np.linalg.norm(f.points - found[ok], axis=1) < refine_px))
                idx = np.flatnonzero(ok)[near]
                found[idx] = f.points[near]
            px[v] = found
            d = found[:, 0] - true[:, 0]
            disp.append(d[np.isfinite(d)])
        both = np.all(np.isfinite(px), axis=(0, 2))
        if both.any():
            X, _ = triangulate(cams, px[:, both])
            errs.append(np.linalg.norm(X - seq.points[t, k[both]], axis=1))
            depths.append((cams[c].R @ seq.points[t, k[both]].T).T[:, 2] + cams[c].t[2])
    e = np.concatenate(errs) * 1000 if errs else np.zeros(0)
    d = np.concatenate(disp) if disp else np.zeros(0)
    z = float(np.median(np.concatenate(depths))) if depths else float("nan")
    centres = [cam.centre for cam in cams]
    baseline = float(np.mean([np.linalg.norm(centres[v] - centres[c]) for v in sides]))
    return {"rms_mm": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
            "median_mm": float(np.median(e)) if e.size else None,
            "p95_mm": float(np.percentile(e, 95)) if e.size else None,
            "disparity_rms_px": float(np.sqrt(np.mean(d ** 2))) if d.size else None,
            "disparity_median_px": float(np.median(np.abs(d))) if d.size else None,
            "depth_per_px_mm": 1000 * z ** 2 / (cams[c].K[0, 0] * baseline),
            "matches": int(e.size), "tried": tried}
