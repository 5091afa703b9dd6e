"""Automatic initialisation: key points and their body parts without a key-point file.

The paper picks the key points of the first centre-view frame by hand and names their body
parts; its outlook asks for an automatic start. :func:`auto_keypoints` does it from the images
and the calibration alone, in four steps.

1. **Foreground** of the centre view in frame 0 (:func:`background`,
   :func:`foreground_mask`). A plain temporal median is no background here: a walker covers
   many pixels for most of a short sequence, so the median shows the walker's ghost. Instead the
   background of a pixel is the mean of its values in the frames where it is *static* (the
   9x9 median of the absolute difference to the frame about 1/25 s later below 3 grey levels):
   a moving textured body never looks static, the background does whenever it is uncovered.
   A pixel of frame 0 is foreground where it differs from that background by more than 12 grey
   levels (9x9 median again: a median, unlike a mean, does not spread a moving edge), or where
   it was never static; then an opening, a closing and the largest connected blob. All the
   given frames serve the background. (Weakly textured clothing or skin that moves slowly
   looks static and is missed: the mask then covers less of the body, never more.)
2. **Textured points** in the blob (:func:`textured_points`): local maxima of the Shi-Tomasi
   corner measure (smaller eigenvalue of the structure tensor), inside the blob eroded by a few
   pixels (the patch should not straddle the silhouette), at least ``quality`` times the best,
   taken greedily by strength at a minimum distance from each other (spread over the body).
   Twice ``n_points`` are taken: the tracker loses some within the first frames.
3. **3-D motion**: the points are tracked over the first ``frames`` frames with
   :class:`encoder.tracker.Tracker`, whose part labels are all ``"unknown"``; each point gets
   a 3-D trajectory (NaN where the tracker lost it). Points not triangulated in frame 0 or
   tracked in fewer than half of the frames are not used.
4. **Body parts from the motion.** Points that move *rigidly together* are clustered
   (:func:`rigid_clusters`): for each pair the RMS change of their 3-D distance over the
   frames both are tracked in (distance preservation), then average-linkage agglomerative
   clustering (scipy) cut at ``rigid_tol`` metres or three times the tracking noise (the
   median over points of the smallest such RMS to any other point), whichever is larger.
   Over a fraction of a second much of the body moves nearly rigidly (a stance leg, an arm at
   the turn of its swing), so the cut is tight (5 mm) and a cluster may still span a joint
   that did not move.

   The default H-Anim skeleton (:data:`shared.skeleton.DEFAULT_CENTRES` with the capsules of
   :func:`shared.body.body_segments`) is placed in the scene: scaled so that its height
   matches the foreground's (the blob's top and bottom rows back-projected at the points'
   median depth), standing on the blob's bottom, at the points' horizontal median moved one
   torso radius along the line of sight (visible points lie on the near surface), "up" the
   centre camera's image up, facing the points' median horizontal motion (the walking
   direction). Each point is moved one radius of a segment along its line of sight before its
   distance to that segment's axis is measured, and, since walking swings the limbs in the
   sagittal plane, the forward-backward part of that distance counts half for limb segments.
   Left and right are folded together (the lateral coordinate mirrored), so the nearest
   segment is side-less. The placement is done twice, the second time centred on the points
   the first found nearest a trunk segment.

   Then each cluster is labelled by the chain most of its points are nearest: the trunk
   (pelvis, torso, shoulders, neck, head, which move almost rigidly together in walking), an
   arm (upper_arm, forearm, hand) or a leg (thigh, shank, foot). Each point takes the nearest
   segment of its cluster's chain; for an arm or a leg the side, ``l_`` or ``r_``, comes from
   the sign of the cluster's median lateral offset (after the line-of-sight shift) from the
   trunk axis, relative to the walking direction (H-Anim: +X is the body's left).

   Only confident points are returned: in a cluster of at least two points with a majority
   chain, nearest that chain themselves, within ``max_distance`` (default-body metres) of the
   segment's axis, at least ``margin`` nearer it than the next segment of the chain (points
   at a joint are left out) and, for limbs, with the cluster at least ``side_margin`` to one
   side. At most ``n_points``, the most completely tracked first.

Measured on the studio (12 frames, the procedural gait, 10 tracked; seven variants of seed,
gait, size and a CMU walk): 34 to 48 of 48 points returned, all on the body, 84 to 95 % with
the right segment judged by the true segment under the pixel (a rasterised body mesh); a
judge that takes the nearest of the studio's key points (three a segment) agrees with 68 to
80 %. The tracker loses about half of the textured points within the ten frames; the others
give the clusters.

Limits: the walker must move (no heading otherwise: then only trunk points are returned, with
the camera's viewing direction taken as the facing); one person; a static camera; the centre
camera upright (its image up near the world's up).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from shared.body import body_segments
from shared.camera import Rig
from shared.skeleton import DEFAULT_CENTRES

__all__ = [
    "LIMB_SEGMENTS",
    "TRUNK_SEGMENTS",
    "AutoInit",
    "auto_init",
    "auto_keypoints",
    "background",
    "foreground_mask",
    "rigid_clusters",
    "textured_points",
]

log = logging.getLogger(__name__)

#: Segments that move (almost) rigidly together in walking; labelled point by point.
TRUNK_SEGMENTS: tuple[str, ...] = ("pelvis", "torso", "shoulders", "neck", "head")
#: Side-less limb segments; a limb cluster takes one of these plus ``l_`` or ``r_``.
LIMB_SEGMENTS: tuple[str, ...] = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")
#: Textured points tracked per point sought (the tracker loses some in the first frames).
_OVERSAMPLE = 2
#: Chains whose clusters are labelled together (a cluster may span a joint that did not move).
_GROUPS: dict[str, tuple[str, ...]] = {"trunk": TRUNK_SEGMENTS,
                                       "arm": ("upper_arm", "forearm", "hand"),
                                       "leg": ("thigh", "shank", "foot")}
#: Weight of the forward-backward component of the distance to a limb segment (the swing).
_SWING_WEIGHT = 0.5


# ---------------------------------------------------------------------------------------------
# 1. Foreground


def background(frames: np.ndarray, *, static_thr: float = 3.0, box: int = 9, gap: int = 1
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel background of a static camera's grey frames (T, H, W).

    The background of a pixel is the mean of its values in the frames where it is static: the
    median over ``box`` x ``box`` pixels of the absolute difference to the frame ``gap``
    later is below ``static_thr`` grey levels (a larger gap at a high frame rate: a slowly
    moving, weakly textured body changes little from one frame to the next).

    Returns
    -------
    background : ndarray of shape (H, W), float32
        NaN where the pixel was never static (a moving body covered it throughout).
    count : ndarray of shape (H, W), int
        Static frames per pixel.
    """
    frames = _check_frames(frames)
    T = len(frames)
    if isinstance(gap, bool) or not isinstance(gap, (int, np.integer)) or not 1 <= gap < T:
        raise ValueError(f"gap must be an int in [1, {T - 1}], got {gap!r}")
    acc = np.zeros(frames.shape[1:], np.float64)
    count = np.zeros(frames.shape[1:], np.int32)
    for k in range(T - gap):
        a = frames[k].astype(np.float32)
        static = _median_abs(frames[k + gap].astype(np.float32) - a, box) < static_thr
        acc[static] += a[static]
        count += static
    bg = np.full(frames.shape[1:], np.nan, np.float32)
    seen = count > 0
    bg[seen] = acc[seen] / count[seen]
    return bg, count


def foreground_mask(frames: np.ndarray, ref: int = 0, *, static_thr: float = 3.0,
                    fg_thr: float = 12.0, box: int = 9, close: int = 9, gap: int = 1,
                    bg: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The largest moving blob of frame ``ref`` of grey frames (T, H, W), uint8 0/1 (H, W).

    Foreground where frame ``ref`` differs from :func:`background` by more than ``fg_thr``
    grey levels (median over ``box`` x ``box``) or where the pixel was never static; then an
    opening (3x3), a closing (``close`` px disc) and the largest 8-connected component.
    ``gap`` as :func:`background`; ``bg`` passes a background already computed. An empty mask
    (all zeros) when nothing moves.
    """
    frames = _check_frames(frames)
    if not 0 <= ref < len(frames):
        raise ValueError(f"ref must index one of the {len(frames)} frames, got {ref}")
    if bg is None:
        bg_img, count = background(frames, static_thr=static_thr, box=box, gap=gap)
    else:
        bg_img, count = bg
    img = frames[ref].astype(np.float32)
    diff = _median_abs(img - np.where(count > 0, bg_img, 0.0).astype(np.float32), box)
    fg = ((diff > fg_thr) | (count == 0)).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    if close > 1:
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close, close)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return np.zeros_like(fg)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return (labels == biggest).astype(np.uint8)


def _median_abs(diff: np.ndarray, box: int) -> np.ndarray:
    """``box`` x ``box`` median of |diff| (grey levels, clipped to 255): unlike a mean it does
    not spread a moving edge into the static pixels beside it."""
    if isinstance(box, bool) or not isinstance(box, (int, np.integer)) or box < 3 or box % 2 == 0:
        raise ValueError(f"box must be an odd int of at least 3, got {box!r}")
    return cv2.medianBlur(np.clip(np.abs(diff), 0, 255).astype(np.uint8), box)


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.shape[0] < 2 or min(frames.shape[1:]) < 8:
        raise ValueError(f"frames must have shape (T, H, W) with T >= 2, got {frames.shape}")
    if frames.dtype.kind not in "uif":
        raise ValueError(f"frames must be real grey images, got dtype {frames.dtype}")
    return frames


# ---------------------------------------------------------------------------------------------
# 2. Textured points


def textured_points(image: np.ndarray, mask: np.ndarray, n: int, *, min_distance: float = 10.0,
                    erode: int = 3, block: int = 7, quality: float = 0.01,
                    seed: int = 0) -> np.ndarray:
    """Up to ``n`` well-textured, spread-out points (K, 2) ``(x, y)`` of a grey image in a mask.

    Local maxima of the Shi-Tomasi measure (``cv2.cornerMinEigenVal``, ``block`` px window)
    inside ``mask`` eroded by ``erode`` px and at least ``block`` px from the image border,
    scoring at least ``quality`` times the best of them, taken strongest first at least
    ``min_distance`` px from every point already taken. ``seed`` breaks ties.
    """
    image = np.asarray(image)
    mask = np.asarray(mask)
    if image.ndim != 2 or mask.shape != image.shape:
        raise ValueError(f"image must be 2-D and mask of its shape, got {image.shape} and "
                         f"{mask.shape}")
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    score = cv2.cornerMinEigenVal(image.astype(np.float32), block, 3)
    m = (mask > 0).astype(np.uint8)
    if erode > 0:
        m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                   (2 * erode + 1, 2 * erode + 1)))
    b = block
    m[:b], m[-b:], m[:, :b], m[:, -b:] = 0, 0, 0, 0
    peaks = (score >= cv2.dilate(score, np.ones((3, 3), np.uint8))) & (m > 0) & (score > 0)
    ys, xs = np.nonzero(peaks)
    if xs.size == 0:
        return np.empty((0, 2))
    s = score[ys, xs].astype(np.float64)
    keep = s >= quality * s.max()
    xs, ys, s = xs[keep], ys[keep], s[keep]
    rng = np.random.default_rng(seed)
    order = np.lexsort((rng.random(s.size), -s))
    taken: list[int] = []
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    d2 = min_distance * min_distance
    for i in order:
        if len(taken) == n:
            break
        if taken and np.min(np.sum((pts[taken] - pts[i]) ** 2, axis=1)) < d2:
            continue
        taken.append(int(i))
    return pts[taken]


# ---------------------------------------------------------------------------------------------
# 4. Rigid clusters and body parts


def rigid_clusters(trajectories: np.ndarray, *, tol: float = 0.005, min_common: int = 3
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Clusters of points that move rigidly together.

    Parameters
    ----------
    trajectories : ndarray of shape (F, N, 3)
        3-D positions per frame, NaN where a point is not tracked.
    tol : float
        Cut of the average-linkage dendrogram: the RMS change of pairwise distance (same unit
        as the trajectories) within a cluster.
    min_common : int
        Least frames two points must share to be compared; pairs with fewer never join.

    Returns
    -------
    labels : ndarray of shape (N,), int
        Cluster label per point, 0..K-1 (largest cluster first); -1 for points tracked in fewer
        than ``min_common`` frames.
    rigidity : ndarray of shape (N, N)
        The pairwise RMS distance change (inf where not comparable).
    """
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    X = np.asarray(trajectories, dtype=float)
    if X.ndim != 3 or X.shape[2] != 3:
        raise ValueError(f"trajectories must have shape (F, N, 3), got {X.shape}")
    _F, N, _ = X.shape
    ok = np.all(np.isfinite(X), axis=2)  # (F, N)
    D = np.linalg.norm(X[:, :, None, :] - X[:, None, :, :], axis=3)  # (F, N, N), NaN if missing
    both = ok[:, :, None] & ok[:, None, :]
    common = both.sum(axis=0)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: not comparable
        med = np.nanmedian(np.where(both, D, np.nan), axis=0)
        rms = np.sqrt(np.nanmean(np.where(both, (D - med) ** 2, np.nan), axis=0))
    rigidity = np.where(common >= min_common, rms, np.inf)
    np.fill_diagonal(rigidity, 0.0)
    labels = np.full(N, -1)
    usable = np.flatnonzero(ok.sum(axis=0) >= min_common)
    if usable.size == 1:
        labels[usable] = 0
    elif usable.size > 1:
        R = rigidity[np.ix_(usable, usable)]
        big = 100.0 * max(tol, 1e-9)
        R = np.where(np.isfinite(R), np.minimum(R, big), big)
        R = 0.5 * (R + R.T)
        np.fill_diagonal(R, 0.0)
        Z = linkage(squareform(R, checks=False), method="average")
        raw = fcluster(Z, t=tol, criterion="distance")
        # Relabel, largest first.
        ids, counts = np.unique(raw, return_counts=True)
        rank = {int(i): r for r, i in enumerate(ids[np.argsort(-counts, kind="stable")])}
        labels[usable] = [rank[int(r)] for r in raw]
    return labels, rigidity


@dataclass(frozen=True)
class _Seg:
    name: str  # side-less
    start: np.ndarray
    end: np.ndarray
    r_start: float
    r_end: float
    limb: bool


def _model_segments() -> tuple[tuple[_Seg, ...], float, float]:
    """Side-less segments of the default body (left side for limbs), its floor and top."""
    segs = body_segments(DEFAULT_CENTRES)
    out = []
    for s in segs:
        if s.name.startswith("r_"):
            continue
        name = s.name.removeprefix("l_")
        out.append(_Seg(name, s.start, s.end, s.r_start, s.r_end, name in LIMB_SEGMENTS))
    bottom = min(min(s.start[1] - s.r_start, s.end[1] - s.r_end) for s in segs)
    top = max(max(s.start[1] + s.r_start, s.end[1] + s.r_end) for s in segs)
    return tuple(out), float(bottom), float(top)


def _segment_costs(q: np.ndarray, view: np.ndarray, segs) -> tuple[np.ndarray, np.ndarray]:
    """Distances (N, S) of body-frame points q (N, 3) to each side-less segment axis, after
    moving each point one segment radius along its line of sight ``view`` (N, 3); and the
    lateral coordinate (N, S) of the moved points (before mirroring)."""
    N = len(q)
    cost = np.empty((N, len(segs)))
    lateral = np.empty((N, len(segs)))
    for j, s in enumerate(segs):
        axis = s.end - s.start
        L2 = float(axis @ axis)
        # Radius at the closest axis point of the unmoved (mirrored) point, then move.
        qm = q.copy()
        qm[:, 0] = np.abs(qm[:, 0])
        t = np.clip((qm - s.start) @ axis / L2, 0.0, 1.0)
        r = s.r_start + (s.r_end - s.r_start) * t
        moved = q + r[:, None] * view
        lateral[:, j] = moved[:, 0]
        mm = moved.copy()
        mm[:, 0] = np.abs(mm[:, 0])
        t = np.clip((mm - s.start) @ axis / L2, 0.0, 1.0)
        w = mm - (s.start + t[:, None] * axis)
        if s.limb:
            w[:, 2] *= _SWING_WEIGHT
        cost[:, j] = np.linalg.norm(w, axis=1)
    return cost, lateral


@dataclass(frozen=True)
class AutoInit:
    """The full result of :func:`auto_init`.

    Attributes
    ----------
    points : ndarray of shape (K, 2)
        Confident key points, centre view, frame 0.
    parts : list of K str
        Their H-Anim segment names.
    candidates : ndarray of shape (N, 2)
        All textured points that were tracked.
    candidate_parts : list of N str or None
        The label of every candidate (None where none was found).
    confident : ndarray of shape (N,), bool
        Which candidates are returned.
    clusters : ndarray of shape (N,), int
        Rigid-motion cluster of each candidate (-1: too little track).
    trajectories : ndarray of shape (F, N, 3)
        3-D tracks over the first frames (NaN where lost).
    mask : ndarray of shape (H, W), uint8
        The foreground of frame 0 of the centre view.
    heading : ndarray of shape (3,) or None
        Unit walking direction (world), None when the points did not move.
    scale : float
        Body size relative to the default skeleton.
    """

    points: np.ndarray
    parts: list[str]
    candidates: np.ndarray
    candidate_parts: list[str | None]
    confident: np.ndarray
    clusters: np.ndarray
    trajectories: np.ndarray
    mask: np.ndarray
    heading: np.ndarray | None
    scale: float


def _check_inputs(images, rig, n_points, frames) -> np.ndarray:
    if not isinstance(rig, Rig):
        raise TypeError(f"rig must be a shared.camera.Rig, got {type(rig).__name__}")
    images = np.asarray(images)
    if images.ndim != 4:
        raise ValueError(f"images must have shape (T, C, H, W), got {images.shape}")
    T, C, H, W = images.shape
    if C != len(rig):
        raise ValueError(f"images have {C} views but the rig has {len(rig)} cameras")
    if images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 grey frames, got dtype {images.dtype}")
    for cam in rig.cameras:
        if tuple(cam.size) != (W, H):
            raise ValueError(f"images are {W}x{H} but camera {cam.name!r} is "
                             f"{cam.size[0]}x{cam.size[1]}")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 3:
        raise ValueError(f"frames must be an int of at least 3, got {frames!r}")
    if T < frames:
        raise ValueError(f"too few frames: {T} given, the motion needs frames={frames}")
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 6:
        raise ValueError(f"n_points must be an int of at least 6, got {n_points!r}")
    return images


def auto_init(images: np.ndarray, rig: Rig, *, n_points: int = 48, frames: int = 10,
              seed: int = 0, fps: float = 25.0, min_distance: float | None = None,
              rigid_tol: float = 0.005, max_distance: float = 0.15,
              side_margin: float = 0.03, margin: float = 0.01) -> AutoInit:
    """Key points and body parts from the images alone; see the module docstring.

    Parameters as :func:`auto_keypoints`, plus: ``fps`` (the tracker's velocity limits),
    ``min_distance`` (px between chosen points; default from the blob's area),
    ``rigid_tol`` (m, the least clustering cut; raised to three times the tracking noise, the
    median over points of the smallest RMS distance change to another point),
    ``max_distance``, ``side_margin`` and ``margin`` (default-body metres, the confidence
    limits: distance to the segment's axis, lateral offset of a limb, and how much nearer the
    chosen segment must be than the next one of its chain).
    """
    from encoder.tracker import Tracker

    images = _check_inputs(images, rig, n_points, frames)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    cam = rig.cameras[rig.centre]
    centre_frames = images[:, rig.centre]
    # The static test compares frames about 1/25 s apart (one frame at the studio's 25 fps).
    gap = int(min(len(images) - 1, max(1, round(fps / 25.0))))
    mask = foreground_mask(centre_frames, 0, gap=gap)
    area = int(mask.sum())
    if area == 0:
        raise ValueError("no moving foreground in the centre view: nothing to initialise")
    n_cand = _OVERSAMPLE * n_points
    if min_distance is None:
        min_distance = max(4.0, 0.45 * np.sqrt(area / n_cand))
    cand = textured_points(centre_frames[0], mask, n_cand, min_distance=min_distance,
                           seed=seed)
    N = len(cand)
    log.info("auto-init: foreground %d px, %d textured points", area, N)
    traj = np.full((frames, N, 3), np.nan)
    if N >= 2:
        tracker = Tracker(rig, cand, ["unknown"] * N, fps=fps)
        traj[0] = tracker.start(images[0]).points
        for i in range(1, frames):
            traj[i] = tracker.step(images[i]).points
    min_frames = max(3, (frames + 1) // 2)
    n_tracked = np.all(np.isfinite(traj), axis=2).sum(axis=0)
    usable = np.all(np.isfinite(traj[0]), axis=1) & (n_tracked >= min_frames)
    traj_use = np.where(usable[None, :, None], traj, np.nan)
    clusters = np.full(N, -1)
    if usable.sum() >= 2:
        _, rig_pairs = rigid_clusters(traj_use, tol=rigid_tol, min_common=min_frames)
        off = rig_pairs[np.ix_(usable, usable)] + np.diag(np.full(usable.sum(), np.inf))
        noise = float(np.median(np.min(off, axis=1)))
        tol = max(rigid_tol, 3.0 * noise) if np.isfinite(noise) else rigid_tol
        clusters, _ = rigid_clusters(traj_use, tol=tol, min_common=min_frames)
    parts: list[str | None] = [None] * N
    confident = np.zeros(N, bool)
    heading, scale = None, 1.0
    if usable.sum() >= 2:
        heading, scale = _label(traj_use, usable, clusters, mask, cam, fps, parts, confident,
                                max_distance, side_margin, margin)
    # At most n_points: the most completely tracked first, then the most textured (the
    # candidates come strongest first).
    keep = np.flatnonzero(confident)
    keep = keep[np.argsort(-n_tracked[keep], kind="stable")][:n_points]
    keep.sort()
    confident = np.zeros(N, bool)
    confident[keep] = True
    log.info("auto-init: %d of %d points confident (%d clusters)", keep.size, N,
             int(clusters.max()) + 1 if N else 0)
    return AutoInit(cand[keep], [parts[k] for k in keep], cand, parts, confident, clusters,
                    traj, mask, heading, scale)


def _label(traj, usable, clusters, mask, cam, fps, parts, confident, max_distance,
           side_margin, margin) -> tuple[np.ndarray | None, float]:
    """Fill ``parts`` and ``confident`` (per candidate) from the 3-D tracks; returns the
    heading (None when the points did not move) and the body scale."""
    N = traj.shape[1]
    P0 = traj[0]
    # Body axes: up from the centre camera (image up), front from the median horizontal motion.
    up = -cam.R[1] / np.linalg.norm(cam.R[1])
    vel = np.full((N, 3), np.nan)
    for k in np.flatnonzero(usable):
        idx = np.flatnonzero(np.isfinite(traj[:, k, 0]))
        vel[k] = (traj[idx[-1], k] - traj[idx[0], k]) / (idx[-1] - idx[0]) * fps
    v_med = np.median(vel[usable], axis=0)
    v_h = v_med - (v_med @ up) * up
    speed = float(np.linalg.norm(v_h))
    moving = speed > 0.1  # m/s
    if moving:
        front = v_h / speed
    else:  # no walking direction: face the camera, and name no sides
        front = cam.centre - np.median(P0[usable], axis=0)
        front -= (front @ up) * up
        front /= np.linalg.norm(front)
    E = np.stack([np.cross(up, front), up, front])  # world -> body rows: left, up, front

    # Scale from the silhouette's height at the points' median depth.
    segs, floor_y, top_y = _model_segments()
    depth = float(np.median(cam.to_camera(P0[usable])[:, 2]))
    rows = np.flatnonzero(mask.any(axis=1))
    v_top, v_bot = rows[0], rows[-1]
    ends = np.array([[np.flatnonzero(mask[v_top]).mean(), v_top - 0.5],
                     [np.flatnonzero(mask[v_bot]).mean(), v_bot + 0.5]])
    ends = cam.undistort_points(ends)
    rays = np.linalg.solve(cam.K, np.c_[ends, np.ones(2)].T).T  # camera coordinates, z = 1
    world = (rays * depth - cam.t) @ cam.R  # R^T (x - t)
    h_top, h_bot = world @ up
    scale = float((h_top - h_bot) / (top_y - floor_y))
    if not scale > 0:
        return (front if moving else None), 1.0
    view = P0 - cam.centre
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    view_b = np.nan_to_num(view @ E.T)  # line of sight in body axes

    names = [s.name for s in segs]
    trunk_idx = [names.index(n) for n in TRUNK_SEGMENTS]
    torso_r = segs[names.index("torso")].r_start

    def costs(members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment costs with the skeleton's axis through the members' median, moved one
        torso radius along the (horizontal) line of sight, its feet on the blob's bottom."""
        centre = np.median(P0[members], axis=0)
        look = centre - cam.centre
        look -= (look @ up) * up
        look /= np.linalg.norm(look)
        axis_pt = centre + torso_r * scale * look
        origin = axis_pt - (axis_pt @ up) * up + (h_bot - floor_y * scale) * up
        q = np.nan_to_num((P0 - origin) @ E.T / scale)
        return _segment_costs(q, view_b, segs)

    cost, lateral = costs(usable)
    nearest = np.argmin(cost, axis=1)
    trunkish = usable & np.isin(nearest, trunk_idx)
    if trunkish.sum() >= 3:
        cost, lateral = costs(trunkish)
        nearest = np.argmin(cost, axis=1)
    group_of = {names.index(n): g for g, members in _GROUPS.items() for n in members}
    near_group = np.array([group_of[int(j)] for j in nearest])
    for lab in range(int(clusters.max()) + 1):
        members = np.flatnonzero((clusters == lab) & usable)
        if members.size < 2:
            continue
        groups, votes = np.unique(near_group[members], return_counts=True)
        if votes.max() * 2 <= members.size:
            continue  # no majority: not one body part
        g = groups[int(np.argmax(votes))]
        agree = members[near_group[members] == g]
        in_group = [names.index(n) for n in _GROUPS[g]]
        if g == "trunk":
            side, sure_side = "", True
        else:  # the side from the agreeing points' lateral offsets at their own segments
            lat = float(np.median(lateral[agree, nearest[agree]]))
            side = "l_" if lat > 0 else "r_"
            sure_side = moving and abs(lat) >= side_margin
        for k in members:
            ck = cost[k, in_group]
            order = np.argsort(ck)
            j = in_group[int(order[0])]
            clear = len(order) < 2 or ck[order[1]] - ck[order[0]] >= margin
            parts[k] = side + names[j]
            confident[k] = (sure_side and near_group[k] == g and cost[k, j] <= max_distance
                            and clear)
    return (front if moving else None), scale


MIN_KEYPOINTS = 6
"""Fewest confident points :func:`auto_keypoints` returns (a key-point file needs as many)."""


def auto_keypoints(images: np.ndarray, rig: Rig, *, n_points: int = 48, frames: int = 10,
                   seed: int = 0, fps: float = 25.0) -> tuple[np.ndarray, list[str]]:
    """Key points of frame 0 (centre view) and their body parts, found automatically.

    Parameters
    ----------
    images : ndarray of shape (T, C, H, W), uint8
        Grey frames of every view in rig order; T >= ``frames``. All T frames serve the
        background, the first ``frames`` the motion.
    rig : Rig
        The calibrated cameras (three, as the tracker needs); ``rig.centre`` is the template.
    n_points : int
        Textured points to try (at least 6); fewer come back, only the confident ones.
    frames : int
        Frames tracked to see the 3-D motion (at least 3).
    seed : int
        Breaks ties between equally textured points.
    fps : float
        Frame rate, for the tracker's velocity limits.

    Returns
    -------
    points : ndarray of shape (K, 2)
        Centre-view pixels ``(x, y)`` in frame 0.
    parts : list of K str
        H-Anim segment names (:func:`shared.body.body_segments`).

    Raises
    ------
    ValueError
        Wrong shapes or dtype, images that do not fit the rig, too few frames, no moving
        foreground, or fewer than :data:`MIN_KEYPOINTS` confident points.
    """
    res = auto_init(images, rig, n_points=n_points, frames=frames, seed=seed, fps=fps)
    if len(res.points) < MIN_KEYPOINTS:
        placed = int(np.isfinite(res.trajectories[..., 0]).any(axis=0).sum())
        raise ValueError(
            f"{len(res.points)} of {len(res.candidates)} textured points on the moving "
            f"foreground came out confident, {MIN_KEYPOINTS} are needed; {placed} of them were "
            "matched between the views at all (patch matching needs cameras that see the "
            "body alike: a row a few tens of centimetres apart, not a ring around the room)")
    return res.points, res.parts
