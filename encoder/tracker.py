"""The paper's spatio-temporal tracker: LSM in space (centre view against left and right) and in
time (frame i against i+1), accepted when both agree, then triangulation and trajectory filters.

Per frame i -> i+1, for every key point and view:

1. prediction: the view's position moved by its last image velocity; a coarse start by
   pyramidal Lucas-Kanade from the prediction, NCC of the previous frame's patch around it
   where that fails (LSM's pull-in range is a few pixels);
2. temporal LSM against the point's *reference patch* in that view (the patch where the view
   acquired the point), started from the accumulated affine shape, so positions do not drift
   frame by frame; where it fails, from the prediction itself, from the reference's NCC peak
   near it, and from the best NCC peak of the reference turned by a few angles over a wider
   window (a hand that swung and turned); optionally frame-to-frame LSM (previous frame as
   template) with the reference re-anchored there. The reference is also re-anchored when
   its accumulated shape has changed too much (foreshortening of a turning limb);
3. spatial LSM in frame i+1, centre view as template, into left and right, started at the
   temporal results; a side view is accepted when spatial and temporal agree (``agree_px``),
   else retried once with a larger patch, else rejected in that view;
4. triangulation from the views that remain (at least two), dropping a view whose residual
   is above ``max_residual_px``;
5. trajectory filters: a velocity and an acceleration limit, and the local uniformity of the
   velocity field within the point's body-part cluster (the paper's surfaces); a point off
   its part's rigid shape is searched for again where the shape puts it (``reseat``).

Occlusion and re-acquisition: a view that fails is lost in that view only; the point lives on
in the others. A point seen in two views predicts where it is in the third: there spatial LSM
from a view that sees it re-acquires it (it must land within ``reacquire_px`` of the
prediction), or, where the prediction is further off, NCC along the stretch of that pixel's
epipolar line near the prediction finds it (``epipolar_depth_m``). A point lost in all views
but one, or in all, coasts on its last velocity for up to ``coast_frames`` frames and is
searched for with its reference patches where the fitted skeleton (``predicted_points``) or
the coasting predicts it (a point back in 3-D from coasting views must land within
``COASTED_REACH_M`` of the skeleton's prediction); a body part lost in every view is searched
for as a whole, wider,
and accepted only where three views and the part's rigid shape agree (``redetect_px``).
Views the caller marks ``occluded`` (the body hides them, by the fitted skeleton:
:mod:`encoder.occlusion`) are lost and not searched.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from encoder.lsm import gaussian_weights, lsm_match, start_affine
from encoder.matching import fundamental_from_projections, match_three_views, ncc_along_epipolar
from shared.camera import Rig

log = logging.getLogger(__name__)


UNKNOWN_PART = "unknown"
MIN_FOREGROUND_WEIGHT = 0.3
"""Least share of a reference patch's Gaussian weight its foreground mask must keep for the
mask to weigh the match (``Tracker(background=)``); a patch mostly off the body keeps its plain
weights. Fit MPJPE on the 18 tuned / 12 held-out studio sequences: 0.3 27.73 / 32.37 mm, 0.15
27.68 / 33.01, 0.5 28.30 / 34.59."""
FOREGROUND_NOISE_FACTOR = 4.0
"""A foreground pixel differs from the background plate by this many times the difference
image's robust noise (its median absolute value over 0.6745), at least by
``Tracker.foreground_threshold``."""


def foreground_threshold(image: np.ndarray, plate: np.ndarray, least: float) -> float:
    """Grey levels by which a foreground pixel of ``image`` differs from its background
    ``plate``: :data:`FOREGROUND_NOISE_FACTOR` times the difference's robust noise (its median
    absolute value over 0.6745, from a subsample: most of an image is backdrop), at least
    ``least``."""
    sub = np.abs(image[::4, ::4].astype(np.float32) - plate[::4, ::4].astype(np.float32))
    return max(least, FOREGROUND_NOISE_FACTOR * 1.4826 * float(np.median(sub)))


REFINE_PX = 0.5
"""Farthest (px) the per-frame spatial step's refinement (``Tracker(refine_sigma=)``) may move
an accepted side view; beyond it the first match stands."""
LONE_JUMP_PX = 6.0
"""Largest difference (px) between the frame's image motion of a point tracked in a view
without a 3-D position and the median motion of its part's other points there
(:meth:`Tracker._lone_jumps`). Measured on 14 studio sequences: of such views' frame-to-frame
steps from under 3 px off the truth, 593 stayed within 5 px, of which 4 moved more than 6 px
off their part's median motion (at most 22); 11 of the 16 that jumped beyond 5 px did. The
fit's MPJPE on the 18 tuned / 12 held-out studio sequences 28.74 / 33.65 -> 27.79 / 33.43 mm,
3-D RMS 14.5 / 11.9 -> 12.5 / 12.0 mm, worst 149 / 117 -> 131 / 117 mm (gait seed 4: 34.3 ->
20.4 mm)."""


class TrackStatus(enum.IntEnum):
    OK = 0
    LOST = 1  # LSM failed, the view is occluded or the point left the image
    REJECTED = 2  # spatial and temporal disagreed, or a residual or trajectory filter said no
    REACQUIRED = 3  # found again where the other views or the skeleton predicted it


@dataclass(frozen=True)
class TrackFrame:
    """One frame of tracking: ``pixels`` (C, N, 2) NaN where lost, ``points`` (N, 3) NaN where
    fewer than two views remain, ``residuals`` (C, N) px, ``status`` (C, N) TrackStatus."""

    index: int
    pixels: np.ndarray
    points: np.ndarray
    residuals: np.ndarray
    status: np.ndarray

    @property
    def tracked(self) -> np.ndarray:
        """(N,) bool: the point has a 3-D position in this frame."""
        return np.all(np.isfinite(self.points), axis=1)

    def reject(self, idx, views: np.ndarray | None = None) -> None:
        """Mark points ``idx`` mistracked in this frame: REJECTED in the views that placed
        them (and in ``views`` (C, n) bool, where given), no pixels, no 3-D position."""
        idx = np.asarray(idx, dtype=np.int64)
        if not idx.size:
            return
        st = self.status[:, idx]
        placed = np.isfinite(self.pixels[:, idx, 0])
        st[placed if views is None else placed | views] = TrackStatus.REJECTED
        self.status[:, idx] = st
        self.pixels[:, idx] = np.nan
        self.points[idx] = np.nan

    @classmethod
    def lost(cls, views: int, points: int) -> TrackFrame:
        """A frame with nothing tracked (index -1): before the key points' frame."""
        return cls(-1, np.full((views, points, 2), np.nan), np.full((points, 3), np.nan),
                   np.full((views, points), np.nan),
                   np.full((views, points), TrackStatus.LOST, dtype=int))


def _epipolar_distance(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Distance (N,) of xb from the epipolar lines of xa (x_b^T F x_a = 0)."""
    ha = np.c_[xa, np.ones(len(xa))]
    hb = np.c_[xb, np.ones(len(xb))]
    lines = ha @ F.T
    return np.abs(np.einsum("ij,ij->i", lines, hb)) / np.hypot(lines[:, 0], lines[:, 1])


def ncc_search(template: np.ndarray, search: np.ndarray, template_pts: np.ndarray,
               predicted: np.ndarray, *, half_size: int = 7, radius: int = 12,
               min_ncc: float = 0.5) -> np.ndarray:
    """Integer-pixel NCC peak (N, 2) of each template patch within ``radius`` px of its
    prediction, refined to sub-pixel by a parabola; NaN where no peak reaches ``min_ncc`` or
    the windows leave the images."""
    out = np.full((len(predicted), 2), np.nan)
    size = 2 * half_size + 1
    for k, ((tx, ty), (px, py)) in enumerate(zip(template_pts, predicted)):
        if not (np.isfinite(tx) and np.isfinite(ty) and np.isfinite(px) and np.isfinite(py)):
            continue
        sx0, sy0 = round(px) - half_size - radius, round(py) - half_size - radius
        window = _ncc_window(template, search, tx, ty, half_size,
                             (sx0, sy0, sx0 + size + 2 * radius, sy0 + size + 2 * radius))
        if window is None:
            continue
        score, ax0, ay0, (fx, fy) = window
        iy, ix = np.unravel_index(np.argmax(score), score.shape)
        if not score[iy, ix] >= min_ncc:
            continue
        dx = dy = 0.0
        if 0 < ix < score.shape[1] - 1:
            a, b, c = score[iy, ix - 1], score[iy, ix], score[iy, ix + 1]
            dx = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
        if 0 < iy < score.shape[0] - 1:
            a, b, c = score[iy - 1, ix], score[iy, ix], score[iy + 1, ix]
            dy = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
        # Patch top-left at (ax0 + ix, ay0 + iy) matches the template's top-left.
        out[k] = (ax0 + ix + dx + fx, ay0 + iy + dy + fy)
    return out


def _ncc_window(template: np.ndarray, search: np.ndarray, tx: float, ty: float,
                half_size: int, box: tuple[int, int, int, int]):
    """NCC (``cv2.matchTemplate``) of the template patch around ``(tx, ty)`` over the search
    window ``box`` = (x0, y0, x1, y1), clipped to the image (a point near the border keeps a
    smaller area): ``(score, ax0, ay0, (fx, fy))``, where score[i, j] puts the template point
    at search pixel ``(ax0 + j + fx, ay0 + i + fy)``; None where a window leaves an image.
    Only the windows are converted (the images are whole frames)."""
    size = 2 * half_size + 1
    th, tw = template.shape
    tx0, ty0 = round(tx) - half_size, round(ty) - half_size
    if tx0 < 0 or ty0 < 0 or tx0 + size > tw or ty0 + size > th:
        return None
    H, W = search.shape
    ax0, ay0 = max(box[0], 0), max(box[1], 0)
    ax1, ay1 = min(box[2], W), min(box[3], H)
    if ax1 - ax0 < size or ay1 - ay0 < size:
        return None
    patch = np.asarray(template[ty0:ty0 + size, tx0:tx0 + size], np.float32)
    area = np.asarray(search[ay0:ay1, ax0:ax1], np.float32)
    return (cv2.matchTemplate(area, patch, cv2.TM_CCOEFF_NORMED), ax0, ay0,
            (tx - tx0, ty - ty0))


def ncc_along_segment(template: np.ndarray, search: np.ndarray, pt: np.ndarray,
                      ends: np.ndarray, *, half_size: int = 7, band: float = 1.5,
                      min_ncc: float = 0.8, ambiguity: float = 0.85) -> np.ndarray:
    """The integer-pixel NCC peak (2,) of the template patch at ``pt`` among search pixels
    within ``band`` px of the segment ``ends`` (2, 2) (a stretch of epipolar line); NaN where
    no peak reaches ``min_ncc``, where another at least 3 px away scores more than
    ``ambiguity`` times it, or where the windows leave the images. One
    ``cv2.matchTemplate`` over the segment's bounding box."""
    out = np.full(2, np.nan)
    if not (np.all(np.isfinite(pt)) and np.all(np.isfinite(ends))):
        return out
    m = half_size + int(np.ceil(band)) + 1
    lo = np.floor(ends.min(axis=0)).astype(int) - m
    hi = np.ceil(ends.max(axis=0)).astype(int) + m + 1
    window = _ncc_window(template, search, pt[0], pt[1], half_size,
                         (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])))
    if window is None:
        return out
    score, ax0, ay0, (fx, fy) = window
    cy, cx = np.mgrid[0:score.shape[0], 0:score.shape[1]].astype(float)
    cx += ax0 + fx
    cy += ay0 + fy
    d = ends[1] - ends[0]
    L2 = float(d @ d)
    t = np.clip(((cx - ends[0, 0]) * d[0] + (cy - ends[0, 1]) * d[1]) / max(L2, 1e-12), 0, 1)
    dist = np.hypot(cx - (ends[0, 0] + t * d[0]), cy - (ends[0, 1] + t * d[1]))
    score = np.where(dist <= band, score, -np.inf)
    iy, ix = np.unravel_index(np.argmax(score), score.shape)
    top = score[iy, ix]
    if not top >= min_ncc:
        return out
    away = np.hypot(cx - cx[iy, ix], cy - cy[iy, ix]) >= 3.0
    if np.any(away) and score[away].max() > ambiguity * top:
        return out
    return np.array([cx[iy, ix], cy[iy, ix]])


def ncc_peaks(template: np.ndarray, search: np.ndarray, template_pt: np.ndarray,
              predicted: np.ndarray, *, half_size: int = 7, radius: int = 40,
              min_ncc: float = 0.75, n: int = 3, spacing: int = 4) -> list[np.ndarray]:
    """Up to ``n`` integer-pixel NCC peaks (each (2,), best first, at least ``spacing`` px
    apart) of the template patch at ``template_pt`` within ``radius`` px of ``predicted``
    that reach ``min_ncc``."""
    return [pt for pt, _ncc, _lin in rotated_ncc_peaks(
        template, search, template_pt, predicted, rotations=(0.0,), half_size=half_size,
        radius=radius, min_ncc=min_ncc, n=n, spacing=spacing)]


def turned_patches(template: np.ndarray, template_pt: np.ndarray, rotations, half_size: int
                   ) -> tuple[np.ndarray, np.ndarray, tuple[float, float]] | None:
    """The ``2 half_size + 1`` square patch of ``template`` around ``template_pt`` turned by each
    of ``rotations`` (degrees, counter-clockwise on screen) about the point: ``(patches (R, s,
    s) float32, lins (R, 4), (fx, fy))``, ``lins`` the row-major 2x2 linear parts of the turns
    (template to search pixels), ``(fx, fy)`` the point's place in a patch; None where the
    patch leaves the template. The turns resample a crop around the point large enough for
    the patch at any turn (zero where it passes the template's edge: a turned patch keeps
    within its own circle)."""
    th, tw = template.shape
    h0, w0 = round(template_pt[1]) - half_size, round(template_pt[0]) - half_size
    if h0 < 0 or w0 < 0 or h0 + 2 * half_size + 1 > th or w0 + 2 * half_size + 1 > tw:
        return None
    c = int(np.ceil(half_size * np.sqrt(2))) + 2
    tx0, ty0 = round(template_pt[0]) - c, round(template_pt[1]) - c
    crop = np.zeros((2 * c + 1, 2 * c + 1), np.float32)
    ya, xa = max(ty0, 0), max(tx0, 0)
    yb, xb = min(ty0 + 2 * c + 1, th), min(tx0 + 2 * c + 1, tw)
    crop[ya - ty0:yb - ty0, xa - tx0:xb - tx0] = template[ya:yb, xa:xb]
    at = (float(template_pt[0] - tx0), float(template_pt[1] - ty0))
    size = 2 * half_size + 1
    px0, py0 = round(at[0]) - half_size, round(at[1]) - half_size  # the patch in the crop
    patches = np.empty((len(rotations), size, size), np.float32)
    lins = np.empty((len(rotations), 4))
    for i, angle in enumerate(rotations):
        M = cv2.getRotationMatrix2D(at, float(angle), 1.0)
        turned = crop if angle == 0 else cv2.warpAffine(crop, M, crop.shape[::-1],
                                                        flags=cv2.INTER_LINEAR)
        patches[i] = turned[py0:py0 + size, px0:px0 + size]
        lins[i] = M[:, :2].ravel()
    return patches, lins, (at[0] - px0, at[1] - py0)


def turned_ncc_peaks(turned: tuple[np.ndarray, np.ndarray, tuple[float, float]],
                     search: np.ndarray, predicted: np.ndarray, *, radius: int,
                     min_ncc: float, n: int = 1, spacing: int = 4
                     ) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Up to ``n`` NCC peaks per turn of :func:`turned_patches`' ``turned`` within ``radius``
    px of ``predicted`` that reach ``min_ncc``, at least ``spacing`` px apart: ``(pixel (2,),
    ncc, lin (4,))`` each, all turns' together, best first; none where the window leaves
    ``search``."""
    patches, lins, (fx, fy) = turned
    if not np.all(np.isfinite(predicted)):
        return []
    size = patches.shape[-1]
    half_size = size // 2
    px, py = round(predicted[0]), round(predicted[1])
    r = half_size + radius
    H, W = search.shape
    ax0, ay0 = max(px - r, 0), max(py - r, 0)
    ax1, ay1 = min(px + r + 1, W), min(py + r + 1, H)
    if ax1 - ax0 < size or ay1 - ay0 < size:
        return []
    area = np.asarray(search[ay0:ay1, ax0:ax1], np.float32)
    out = []
    for patch, lin in zip(patches, lins):
        score = cv2.matchTemplate(area, patch, cv2.TM_CCOEFF_NORMED)
        for _ in range(n):
            iy, ix = np.unravel_index(np.argmax(score), score.shape)
            if not score[iy, ix] >= min_ncc:
                break
            out.append((np.array([ax0 + ix + fx, ay0 + iy + fy]), float(score[iy, ix]), lin))
            score[max(iy - spacing, 0):iy + spacing + 1,
                  max(ix - spacing, 0):ix + spacing + 1] = -1
    out.sort(key=lambda p: -p[1])
    return out


def rotated_ncc_peaks(template: np.ndarray, search: np.ndarray, template_pt: np.ndarray,
                      predicted: np.ndarray, *, rotations=(0.0,), half_size: int = 7,
                      radius: int = 40, min_ncc: float = 0.75, n: int = 3,
                      spacing: int = 4) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """As :func:`ncc_peaks`, for the template patch turned by each of ``rotations``
    (degrees, counter-clockwise on screen) about ``template_pt``: up to ``n`` peaks per turn,
    each ``(pixel (2,), ncc, lin (4,))``, ``lin`` the row-major 2x2 linear part of the map
    from template to search pixels (an LSM start), all turns' peaks together, best first. A
    limb that swung while lost turns in the image by tens of degrees (07_01's lost left
    shank: NCC 0.3 at the truth with its reference patch, 0.8-0.9 turned by 40-60 degrees)."""
    if not (np.all(np.isfinite(template_pt)) and np.all(np.isfinite(predicted))):
        return []
    turned = turned_patches(template, template_pt, rotations, half_size)
    if turned is None:
        return []
    return turned_ncc_peaks(turned, search, predicted, radius=radius, min_ncc=min_ncc, n=n,
                            spacing=spacing)


def check_start_frames(start_frames, n: int) -> np.ndarray:
    """Each of ``n`` key points' start frame as an int array (N,): zeros for None; ValueError
    unless one integer >= 0 per point."""
    if start_frames is None:
        return np.zeros(n, int)
    start_frames = np.asarray(start_frames)
    if start_frames.shape != (n,) or start_frames.dtype.kind not in "iu" \
            or (start_frames.size and start_frames.min() < 0):
        raise ValueError("start_frames must give one frame number >= 0 per key point")
    return start_frames.astype(int)


def first_start_frame(start_frames: np.ndarray) -> int:
    """The frame tracking starts at: the earliest of the key points' (0 for none)."""
    return int(start_frames.min()) if len(start_frames) else 0


def _rigid_subset(options: dict, shape: np.ndarray, tol: float) -> dict:
    """The largest choice of one candidate per point (``options``: point -> list of (X, pixels))
    whose pairwise 3-D distances all match those of the points' rigid ``shape`` (N, 3) within
    ``tol``; greedy from every seed candidate, ties to the first found."""
    keys = list(options)
    best: dict = {}
    for i in keys:
        for seed in options[i]:
            chosen = {i: seed}
            for j in keys:
                if j == i:
                    continue
                for cand in options[j]:
                    if all(abs(np.linalg.norm(cand[0] - x[0])
                               - np.linalg.norm(shape[j] - shape[m])) <= tol
                           for m, x in chosen.items()):
                        chosen[j] = cand
                        break
            if len(chosen) > len(best):
                best = chosen
    return best


def abs_diff(img: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """|img - plate| per pixel (uint8 where both are, else float32)."""
    if img.dtype == plate.dtype == np.uint8:
        return cv2.absdiff(img, plate)
    return np.abs(img.astype(np.float32) - plate.astype(np.float32))


def _coarse_flow(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, pred: np.ndarray,
                 half_size: int, max_fb: float | None = 1.0) -> np.ndarray:
    """Coarse temporal start (N, 2) by pyramidal Lucas-Kanade from the prediction, NaN where
    it fails (or, with ``max_fb``, where the forward-backward error exceeds it; the LSM
    against the reference patch that follows is the real check). (LSM's pull-in range is a
    few pixels; a swinging foot moves 30 px between frames at 25 fps.)"""
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(pred, np.float32).reshape(-1, 1, 2)
    win = (2 * half_size + 1, 2 * half_size + 1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
    fwd, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, p1.copy(), winSize=win, maxLevel=3,
                                          criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    ok = st.ravel() == 1
    if max_fb is not None:
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, fwd, p0.copy(), winSize=win,
                                                maxLevel=3, criteria=crit,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok &= (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < max_fb)
    out = fwd.reshape(-1, 2).astype(float)
    out[~ok] = np.nan
    return out


FAST_BODY_PX = 18.0
"""A view's body moving faster than this (px a frame: the median motion of its tracked points
over the last step, or, while none of them has moved yet, of their coarse starts) takes the
temporal step's coarse start (pyramidal Lucas-Kanade, :func:`_coarse_flow`) on both frames
with their background blanked against the view's plate (:meth:`Tracker._blank`): the pyramid's
coarse levels, whose window at level 3 takes in 120 px of mostly static backdrop around a limb
a few pixels wide, then follow the body, not the backdrop; and its points that have not moved
yet (found again, or picked in a later frame) are predicted to move with the others (their
median motion) rather than to stand. Only with plates (``Tracker(background=)``). The CMU runs move 21-28 px a frame at 25 fps in the studio's
centre view, the walks 6-13 (``bapcast bench sequences --set runs``: 152.2 -> 112.3 mm fit
MPJPE, tracked 0.424 -> 0.541): 09_01 (texture seeds 0-3) 246, 228, 187, 145 -> 111, 114,
106, 130 mm; 02_03, whose points begin slower, 97, 133, 97, 84 -> 101, 138, 99, 99 (worse on
average, 103 -> 109: the gate opens there only from the tenth frame or so, the body
estimate's window half blanked and half not; the blanked start alone, without the moving
prediction, gave 124.3 mm on the runs); of the 30 sequences of the two walking sets only
three 08_01 ones change (the walker entering the view: 41.1 -> 37.6, 36.7 -> 38.0, 25.4 ->
25.6 mm). Blanked for every view and step instead, the runs gain as much (02_03 81 mm) but
the walks lose (sets 16.95 / 17.98 -> 18.09 / 19.17 mm); at 15 px 08_01 swings both ways
(24 -> 29, 41 -> 32 mm)."""
_REFERENCE_SEARCH_PX = 8
"""Half width (px) of the window a lost point's reference patch is searched in around its
predicted projection."""
MATCH_AGAIN_EVERY = 3
"""Frames between two trinocular matchings of points never placed in 3-D (``_match_again``:
along the whole epipolar lines, 36 ms a frame on 07_01 when run every frame)."""
PART_REACH_M = 0.25
"""How far (m) from the median of its part's tracked points a point matched again without any
guess of its place may be (a segment's reach)."""
GUESS_DEPTH_M = 0.15
"""How far (m) a guessed place (``Tracker.step(guessed_points=)``) may be from the point: the
stretch of the epipolar line searched either side of it, and the 3-D check of what is found."""
#: Part re-detection (``redetect_px``): NCC peaks kept per point, and the metres of ray
#: around the prediction's depth searched in the side views.
REDETECT_PEAKS = 3
REDETECT_DEPTH_M = 0.3
REDETECT_NCC = 0.6
"""Least NCC of a re-detection peak (each is then refined by LSM, matched in three views and
checked against the part's shape). With :data:`REDETECT_MEMBERS`, 0.6 instead of 0.75 took the
ten studio sequences' fit MPJPE 43.7 -> 41.7 mm (08_01 85.1 -> 69.2, no sequence more than
0.2 mm worse; tracked share 0.640 -> 0.647); alone, 43.4. A lost limb's references were taken
in another phase of its swing: at the truth they score 0.4-0.8 (07_01's left foot in stance).
The more peaks cost time: the re-detection went from about 7 to 15 ms a frame on 07_01 (19
before its peaks were matched once each and the second side view only after the first)."""
REDETECT_MEMBERS = 2
"""Fewest members with a known place (``part_shape``) a part needs to be re-detected: parts
with three or more need three found that keep the shape, parts with two need both (one
distance to keep, besides the three views and the prediction's neighbourhood). The body
estimate often knows only two of a far foot's points (the rest were seen in too few frames of
its window): with three required such a foot was never searched for (07_01's left foot, lost
while it stood still in all three views for ten frames). With 0.75 alone: 43.7 -> 43.0 mm."""
REDETECT_ROTATIONS = (-60.0, -40.0, -20.0, 20.0, 40.0, 60.0)
"""Turns (degrees) of the reference patches the whole-part re-detection also tries (every
:data:`REDETECT_TURN_EVERY` frames). On five studio sequences (07_01, 02_01, gait seeds 0-2)
the turns took the fit's MPJPE 60.1 -> 51.0 mm (07_01: 80 -> 49; its lost left shank and foot
are found again); eight turns (+-15..60) every frame gave 51.0 mm at 36 ms a frame on 07_01,
six every second frame 39.3 against 38.8 mm (with the spine prior) at about a third of that."""
REDETECT_TURN_EVERY = 2
REDETECT_BACKOFF = 3
REDETECT_SLOW_EVERY = 4
"""A part the re-detection has missed :data:`REDETECT_BACKOFF` times in a row is then searched
for only in every :data:`REDETECT_SLOW_EVERY`-th frame (turned references included), until it is
found or placed again. On the 30 studio sequences (18 tuned, 12 held out; 50 frames) the
searches found 2 parts in 643 tries on four of them, and with the back-off 29 sequences came
out the same to the last digit; the one that changed, 07_01 seed 0 (bench tracking's), went
24.30 -> 24.07 mm fit MPJPE with its tracked points' 3-D RMS 9.26 -> 9.65 mm (same share,
same worst). The encoder path at 40 points went from a median 56.2 to 53.9 ms a frame (three
interleaved runs each, 07_01)."""
SEARCH_ROTATIONS = (-60.0, -40.0, -20.0, 20.0, 40.0, 60.0)
"""Turns (degrees) of a lost point's reference patch that the search around its target also
tries where the patch as it is finds no NCC peak (07_01's left shank, lost while the leg swung:
0.3 at the truth as it is, 0.8-0.9 turned by 50-70 degrees, its prediction 2-5 px off)."""

TEMPORAL_ROTATIONS = (-40.0, -20.0, 0.0, 20.0, 40.0)
"""Turns (degrees) of the reference patch tried, over twice ``search_radius`` around the
prediction, where every other temporal start of a point tracked in the last frame led nowhere
(:meth:`Tracker._turned_temporal`). A key point's first step has no velocity to predict by,
and a swinging hand moves 25-35 px and turns between frames at 25 fps: on 08_01 the hands were
matched to 3-5 mm in their first frame, then lost in most views in the next and never found
again (tracked in 2 % of the pairs that two or more views see, against 80-90 % that LSM from
the true place follows), as NCC with the unturned patch scores 0.2-0.6 at the truth. On the
18 tuned / 12 held-out studio sequences the fit's MPJPE went 26.07 / 26.85 -> 23.94 / 25.62 mm
(20 sequences better, 4 worse), tracked share 0.743 / 0.727 -> 0.771 / 0.752, 3-D RMS 12.7 /
12.0 -> 12.6 / 11.3 mm, worst 172 / 162 -> 162 / 142 mm, for about 6 % more time a frame. The
empty tuple turns it off."""
TEMPORAL_TURN_NCC = 0.6
"""Least NCC of a turned reference's peak that :data:`TEMPORAL_ROTATIONS` starts LSM from."""

COASTED_REACH_M = 0.15
"""How far (m) a point that comes back in 3-D from views that coasted while it was lost may be
from where the skeleton (or a guess) places it. Within ``reacquire_m`` (5 cm), as is asked of
one found again by the searches, turned away more good returns than bad (fit MPJPE on the
tuned / held-out studio sets 23.84 / 25.46 -> 27.82 / 30.54 mm): the prediction of a limb lost
for a while is that far off. At 15 cm it turns away the blunders (a forearm point of the
procedural gait, seed 3, back 276 mm off; the sets' mean worst error 175.9 -> 163.5 mm
tuned) and little else (MPJPE 23.84 / 25.46 -> 23.83 / 25.35 mm)."""

CORE_HALF_SIZE = 4
"""Half size (px) of the core patch that checks each start-frame match (:data:`CORE_AGREE_PX`)."""
CORE_AGREE_PX = 3.0
"""How far (px) the core of a key point's patch (its 9x9 centre, :data:`CORE_HALF_SIZE`) may
put a start-frame side-view match, by NCC along the epipolar line within 12 px of it, from
where the whole patch put it, where the core matches there at all (NCC at least
:data:`CORE_MIN_NCC`); farther, the patch spans two depths and the point's start matches are
dropped (ambiguous: rejected, not guessed). A hand passing over the body shows the body behind
it around it: on 02_01 the one left-hand key point's whole patch matched the hip behind the
hand in both side views, 7 px off, 0.39 m behind the truth, and the body estimate bent the arm
to reach it; its core disagreed by 9.4 px (NCC 0.84). Of the 533 trinocular start matches of
12 studio sequences (02_01, 07_01, 08_01, seeds 0-3), no match within 10 mm of the truth
disagreed by over 2 px, one of the 60 at 10-50 mm did. On the tuned / held-out studio sets
the fit's MPJPE went 23.38 / 26.01 -> 23.26 / 26.01 mm (02_01 seed 0 20.12 -> 17.46), 3-D RMS
12.68 -> 12.02 mm tuned, worst 158 -> 141 mm; without the core's NCC bar, cores that matched
poorly (NCC 0.75-0.80) also dropped a forearm point 7 mm off and an upper arm point 38 mm off
started in frame 2 of 07_01 seeds 1 and 3, and those sequences' fits moved 22.45 -> 27.35 and
28.10 -> 30.56 mm (tuned 23.67). The trinocular re-match of points tracked in the centre
view alone (:meth:`Tracker._match_again`) is checked the same way: tuned 23.26 -> 23.21 mm
(the gait seed 1 16.62 -> 15.70), held-out unchanged. ``None`` turns the check off."""
CORE_MIN_NCC = 0.8
"""Least NCC of a patch core's match for it to overrule the whole patch's (:data:`CORE_AGREE_PX`;
the two-view fallback's bar)."""

_IDENTITY = np.array([1.0, 0.0, 0.0, 1.0])  # (a1, a2, b1, b2)


def _linear(affine: np.ndarray) -> np.ndarray:
    return np.asarray(affine)[:, [1, 2, 4, 5]]


def _compose(step: np.ndarray, lin: np.ndarray) -> np.ndarray:
    """Linear parts (N, 4) of step @ lin (both row-major 2x2)."""
    a = step.reshape(-1, 2, 2)
    b = lin.reshape(-1, 2, 2)
    return (a @ b).reshape(-1, 4)


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rotation R and centroids (ca, cb) of the rigid motion x -> (x - ca) R^T + cb that
    best maps points a (M, 3) onto b (M, 3) (Kabsch, no reflection)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _s, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T, ca, cb


def _masked_weights(base: np.ndarray, fg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LSM weights (N, S, S) of patches with foreground masks ``fg`` (N, S, S): ``base`` (the
    Gaussian) times the mask where it keeps :data:`MIN_FOREGROUND_WEIGHT` of the Gaussian's
    weight, else ``base``; and those flags (N,)."""
    masked = base * fg
    keep = masked.sum(axis=(1, 2)) >= MIN_FOREGROUND_WEIGHT * base.sum()
    # A tiny weight on the backdrop keeps every pixel an observation (LSM's count check).
    return np.where(keep[:, None, None], masked + 1e-6, base), keep


def _reject(idx: np.ndarray, pixels: np.ndarray, status: np.ndarray,
            points: np.ndarray) -> None:
    """Points ``idx`` rejected (in place): REJECTED in every view that saw them, no pixels and
    no 3-D position this frame."""
    if not len(idx):
        return
    st = status[:, idx]
    st[np.isfinite(pixels[:, idx, 0])] = TrackStatus.REJECTED
    status[:, idx] = st
    pixels[:, idx] = np.nan
    points[idx] = np.nan


class Tracker:
    """Tracks key points through a three-view sequence.

    Parameters
    ----------
    rig : Rig
        The calibrated cameras; ``rig.centre`` is the template view.
    keypoints : ndarray of shape (N, 2)
        Centre-view pixel positions of the key points, each in its start frame (the first).
    parts : sequence of N str
        Body-part label of each point (its cluster for the velocity-field filter).
    fps : float
        Frame rate, for the velocity and acceleration limits.
    half_size : int
        LSM patch half size (15x15 patches by default).
    agree_px : float
        Largest distance between the spatial and the temporal match of a side view.
    max_residual_px : float
        Largest triangulation residual of a view before it is dropped.
    max_speed, max_accel : float
        Trajectory limits, m/s and m/s^2.
    cluster_tolerance : float
        m/s a point's velocity may differ from its part's median velocity (plus three median
        deviations) before it is rejected.
    search_radius : int
        Pixels around the prediction an NCC search covers where the pyramid's flow fails
        (twice this) and for a coasting point.
    retry_radius : int
        Pixels around the constant-velocity prediction the reference patch is searched by NCC
        where neither the flow's start nor the prediction itself leads LSM to a match (3 px
        found a third fewer of these on 07_01 than 7; 14 no more than 7).
    reacquire_px : float
        Largest distance of a re-acquired view from where the other views predict it (the
        spatial match must also keep to the epipolar band). 3 px against 1 kept 0.3-2.7 % more
        of the visible pairs on five studio sequences (07_01, 02_01, three gait seeds), at
        0.3-0.8 mm more 3-D RMS on four of them.
    coast_frames : int
        Frames a lost view keeps being searched for from its last motion.
    lsm_sigma : float or None
        Every LSM match weighs its patch by a Gaussian of this many pixels around the point
        (scaled with a larger retry patch), so that the rim, which may lie on the background or
        another limb, counts less than where the point is; None gives unit weights. Measured on
        the studio's walks and gait (50 frames): 4 px against unit weights kept 1-8 % more of
        the visible pairs, with lower 3-D RMS on all three and the worst error halved on two.
    refine_sigma : float or None
        Each frame's spatial step, once a side view agrees with its temporal result, matches
        it again from there with the Gaussian weights narrowed to this many pixels and takes
        that match where it lies within :data:`REFINE_PX`; None skips it. A 15x15 patch spans
        8 cm of body at the studio's 4 m, where a limb's surface curves away and the disparity
        varies across the patch by up to a pixel, which the affine map does not follow: from
        the true centre pixel, spatial LSM into the side views misses the true side pixel by
        0.31 px RMS along the epipolar line with ``lsm_sigma`` 4 and 0.21 with 2, and the
        triangulated point by 12.7 against 8.3 mm RMS (median 4.9 against 2.6; 07_01, 25
        frames). Every decision (agreement, retry, rejection) stays with ``lsm_sigma``: sigma 2
        there, or in every spatial match, kept more gross errors (on the 18 studio sequences
        3-D RMS 15.4 -> 17.0-20.4 mm). Measured through the encoder path: the median 3-D
        error of tracked points 5.9 -> 4.2 mm on the 18 studio sequences and 6.5 -> 4.7 on 12
        others, lower on each of the 30.
    max_sigma0 : float
        Largest LSM sigma0 (grey levels) of an accepted match; a match whose sigma0 more than
        doubles from the point's last one (an arm passing in front) is lost, not followed.
        With the Gaussian weights, 24 against 30 kept more pairs on 07_01, 02_01 and the gait
        (0.546 -> 0.581, 0.539 -> 0.558, 0.603 -> 0.640) at lower 3-D RMS and fit MPJPE; 20
        gave lower worst errors but fewer pairs and a worse fit on 07_01.
    reanchor_sigma0 : float
        sigma0 above which the reference patch is renewed from the current frame.
    initial_sigma0 : float
        Largest sigma0 of a first-frame spatial match: the match anchors the whole track, so
        it must be clearly good (on the procedural gait the one match above 20.2 grey levels
        among 56, at 25.7, was 1.3 px off along the epipolar line, 77 mm in depth; on the CMU
        walks 23 keeps every match 30 would, 20 lost 3 % of the tracked pairs).
    reacquire_m : float
        Metres a point found again from a prediction (its part's rigid motion, or the
        skeleton) may land from it.
    body_radius : float
        Metres a point may lie from the median of all tracked points (one person).
    redetect_px : int
        Pixels around the skeleton's prediction a body part lost in every view is searched
        for as a whole (see :meth:`_redetect_parts`: NCC peaks of each member's reference
        patch, three-view matching, and the part's rigid shape, ``part_shape`` or the one the
        tracker learned, as the check). On the procedural gait seed 2, whose left leg the
        tracker loses in its first frames, it found the foot's four points again (2-8 mm off
        the truth) and took the fit's MPJPE 132 -> 109 mm; the other four studio sequences
        did not change. 70 px (37 cm at 4 m) against 40: the fit MPJPE of the ten sequences
        of ``bapcast bench sequences`` 36.4 -> 35.7 mm, of eight more 39.9 -> 38.8 (55 px:
        36.3 and 39.1; 85: 36.1 and 38.8; 100: 36.2), none worse, for 7 % more time: a limb
        the fit has lost is predicted 10-35 cm off. 0 turns it off.
    epipolar_depth_m : float
        Where a view a point is seen in cannot lead LSM to it in a lost view from the
        projected prediction (off by more than LSM's pull-in), NCC searches the lost view along
        the epipolar line of the seen pixel, over the stretch of ray within this many metres of
        the prediction (:func:`ncc_along_segment`; unambiguous peaks of NCC >= 0.8 only), and
        LSM refines the peak. On five studio sequences (07_01, 02_01, gait seeds 0-2; 50
        frames) 0.08 m raised the tracked share of visible pairs 0.660 -> 0.684, with 3-D RMS
        11.9 -> 11.3 mm and fit MPJPE 68.6 -> 66.4 mm (0.15 m: 0.688, 11.4 mm, 66.3 mm);
        about 9 ms a frame. 0 turns it off.
    rigid_tol : float
        Metres a point may be off its body part's rigid shape (fitted to the part's other
        tracked points) before it is rejected; parts need four tracked points to be judged.
        With the shapes taken from the body estimate (:meth:`_shape_from_body`), on the 18
        tuned / 12 held-out studio sequences: 8 mm 26.31 / 29.71 mm fit MPJPE, 10 mm 26.07 /
        26.85 (13 sequences better than 12 mm, 5 worse; tracked share 0.753 / 0.740 ->
        0.743 / 0.727, 3-D RMS 14.4 / 12.2 -> 12.7 / 12.0 mm), 12 mm 26.82 / 27.27, 15 mm
        27.67 / 31.19. (With first-sight shapes 12 mm had been the best; 20 mm was mixed.)
    reseat : bool
        Search a point rejected off its part's rigid shape for again where the shape puts
        it (its reference patches, LSM), and keep it where it lands within ``rigid_tol``.
    start_frames : array_like of N int, optional
        The frame (0 = the one :meth:`start` is given, 1 the next ``step``'s, ...) each key
        point's centre-view pixel belongs to; default all 0. A point with a later frame is
        a key point picked where its body part first shows (07_01's first frame hides the
        left shank and foot and the right arm): it is not tracked, predicted or searched for
        before that frame, and is matched into the side views there as :meth:`start` matches
        the first frame's points.
    background : ndarray of shape (C, H, W), optional
        Each camera's view of the empty set (a clean plate, e.g. the median of frames taken
        before the subject walks in; rig order). Where given, each reference patch keeps the
        foreground mask of the frame it was taken from (pixels differing from the plate by
        more than :attr:`foreground_threshold`) and the temporal matches against it weigh the
        backdrop by zero: a limb's patch is half backdrop, which stays where the limb leaves.
        A patch with under :data:`MIN_FOREGROUND_WEIGHT` of its weight on the foreground
        keeps its plain weights. On the studio (its own empty render as the plate) the fit's
        MPJPE went 28.8 -> 27.7 mm over the 18 sequences the tracker was tuned on and
        36.3 -> 32.4 over 12 others, the tracked points' 3-D RMS 15.6 -> 13.3 and 19.5 -> 13.1
        mm, the worst 180 -> 124 and 214 -> 113 mm (17 sequences better, 13 worse: 07_01 seed 0
        24.1 -> 25.9). The first matches of the key points between the views compare their
        centre patches on the foreground too (:meth:`_template_masks`); the same masks in each
        frame's spatial matches gained under 1 mm; a background
        learnt online from the frames so far did not hold the gain (the median of a recording's
        frames, :func:`encoder.capture.median_plate`, is the studio's empty set exactly).
    foreground_threshold : float
        Least grey-level difference from the background plate of a foreground pixel (the
        studio renders without noise; real cameras' noise raises it, see
        :data:`FOREGROUND_NOISE_FACTOR`).
    fallback : bool
        Where the reference match fails, accept a frame-to-frame match and re-anchor there.
        Off by default: measured on the studio (07_01.bvh, 50 frames) it mostly followed
        occluders (3-D RMS 31 mm, worst 169 mm; off: 15 mm, worst 91 mm, same tracked share).
    """

    def __init__(self, rig: Rig, keypoints: np.ndarray, parts, *, fps: float = 25.0,
                 half_size: int = 7, agree_px: float = 0.6, epipolar_px: float = 1.5,
                 max_residual_px: float = 1.0, max_speed: float = 8.0,
                 max_accel: float = 250.0, cluster_tolerance: float = 1.5,
                 search_radius: int = 14, retry_radius: int = 7, reacquire_px: float = 3.0,
                 coast_frames: int = 12, lsm_sigma: float | None = 4.0,
                 refine_sigma: float | None = 2.0,
                 reanchor_scale: float = 0.15, max_sigma0: float = 24.0,
                 reanchor_sigma0: float = 12.0, initial_sigma0: float = 23.0,
                 rigid_tol: float = 0.010,
                 reacquire_m: float = 0.05, body_radius: float = 1.3,
                 epipolar_depth_m: float = 0.08, redetect_px: int = 70,
                 start_frames=None, fallback: bool = False, reseat: bool = True,
                 background: np.ndarray | None = None,
                 foreground_threshold: float = 3.0) -> None:
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.ndim != 2 or keypoints.shape[1] != 2:
            raise ValueError(f"keypoints must have shape (N, 2), got {keypoints.shape}")
        if len(parts) != len(keypoints):
            raise ValueError("parts must give one body part per key point")
        self.start_frames = check_start_frames(start_frames, len(keypoints))
        if len(rig) != 3:
            raise ValueError(f"rig: the tracker needs three cameras, got {len(rig)}")
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.rig = rig
        self.keypoints = keypoints
        self.parts = np.asarray(parts)
        # Parts whose points move rigidly together ("unknown" is no part: auto-initialisation
        # tracks unlabelled points first).
        self._rigid_parts = [p for p in np.unique(self.parts) if p != UNKNOWN_PART]
        self.fps = fps
        self.half_size = half_size
        self.agree_px = agree_px
        self.epipolar_px = epipolar_px
        self.max_residual_px = max_residual_px
        self.max_speed = max_speed
        self.max_accel = max_accel
        self.cluster_tolerance = cluster_tolerance
        self.search_radius = search_radius
        self.retry_radius = retry_radius
        if lsm_sigma is not None and not lsm_sigma > 0:
            raise ValueError(f"lsm_sigma must be positive or None, got {lsm_sigma!r}")
        self.lsm_sigma = lsm_sigma
        if refine_sigma is not None and not refine_sigma > 0:
            raise ValueError(f"refine_sigma must be positive or None, got {refine_sigma!r}")
        self.refine_sigma = refine_sigma
        self._weight_cache: dict[tuple[int, float | None], np.ndarray | None] = {}
        self.reacquire_px = reacquire_px
        self.coast_frames = coast_frames
        self.reanchor_scale = reanchor_scale
        self.max_sigma0 = max_sigma0
        self.fallback = fallback
        self.reanchor_sigma0 = reanchor_sigma0
        self.initial_sigma0 = initial_sigma0
        self.rigid_tol = rigid_tol
        self.reseat = reseat
        self.reacquire_m = reacquire_m
        self.body_radius = body_radius
        self.epipolar_depth_m = epipolar_depth_m
        self.redetect_px = redetect_px
        c = rig.centre
        self._sides = [v for v in range(len(rig)) if v != c]
        self._F = {(a, b): fundamental_from_projections(rig.cameras[a].P, rig.cameras[b].P)
                   for a in range(len(rig)) for b in range(len(rig)) if a != b}
        C, N = len(rig), len(keypoints)
        self._r = half_size + 3  # reference crops: (2r+1)^2, enough for the warped patch
        S = 2 * self._r + 1
        self._ref = np.zeros((C, N, S, S), np.float32)
        if not foreground_threshold > 0:
            raise ValueError(f"foreground_threshold must be positive, got {foreground_threshold!r}")
        self.foreground_threshold = foreground_threshold
        self.background = None if background is None else self._check_background(background)
        self._ref_fg = np.ones((C, N, S, S), np.float32)  # each reference's foreground mask
        self._fg_frame: dict[int, tuple[np.ndarray, float]] = {}  # view -> (frame, threshold)
        # View -> (frame, its image with the background blanked), for the coarse starts.
        self._blanked: dict[int, tuple[int, np.ndarray]] = {}
        self._ref_at = np.full((C, N, 2), np.nan)  # patch centre within the crop
        self._lin = np.tile(_IDENTITY, (C, N, 1))
        self._sigma = np.full((C, N), np.nan)  # last accepted reference-match sigma0
        self._images: np.ndarray | None = None
        self._pixels = np.full((C, N, 2), np.nan)
        self._last = np.full((C, N, 2), np.nan)  # last position seen, per view
        self._velocity = np.zeros((C, N, 2))
        self._lost_for = np.zeros((C, N), int)
        self._points: np.ndarray | None = None  # last 3-D position (NaN never seen)
        self._point_vel = np.full((N, 3), np.nan)
        self._point_age = np.zeros(N, int)  # frames since the 3-D position was last updated
        self._reanchor_next: dict[int, set] = {}  # view -> points to re-anchor after this frame
        self._turned: dict[tuple[int, int], dict] = {}  # (view, point) -> turns -> patches
        self._occluded = np.zeros((C, N), bool)  # views the body hides this frame
        self._history: list[np.ndarray] = []  # 3-D points of recent frames (cluster motion)
        self._shape = np.full((N, 3), np.nan)  # each point in its part's rigid shape
        self._ever3d = np.zeros(N, bool)  # placed in 3-D in some frame
        self._redetect_misses: dict[str, int] = {}  # part -> re-detections failed in a row
        # Each point's place in its part's rigid frame as the caller knows it (the body
        # estimate's offsets); where set, the part re-detection checks shapes against it and
        # the rigid-shape filter takes its members' places from it.
        self.part_shape: np.ndarray | None = None
        self.history_frames = 50
        self.index = -1

    # -- first frame ---------------------------------------------------------------------------
    def start(self, images: np.ndarray) -> TrackFrame:
        """Initial correspondences in the first frame: NCC along epipolar lines, checked against
        the third view, refined by LSM; points the third view cannot confirm (occluded there)
        are matched in the one side view where NCC is unambiguous; a match the patch's core
        puts elsewhere (:data:`CORE_AGREE_PX`: the patch spans two depths) is dropped."""
        images = self._check(images)
        C, N = len(self.rig), len(self.keypoints)
        pixels = np.full((C, N, 2), np.nan)
        first = np.flatnonzero(self.start_frames == 0)
        pixels[:, first] = self._initial_pixels(images, first)
        n2 = int((np.isfinite(pixels[:, :, 0]).sum(axis=0) >= 2).sum())
        log.info("initial correspondences: %d of %d points in three views, %d in two or more",
                 int(np.all(np.isfinite(pixels[:, :, 0]), axis=0).sum()), N, n2)
        status = np.where(np.all(np.isfinite(pixels), axis=-1), TrackStatus.OK, TrackStatus.LOST)
        self.index = 0
        self._images = images
        self._blanked = {}
        for v in range(C):
            self._anchor(images, v, np.flatnonzero(np.isfinite(pixels[v, :, 0])), pixels[v])
        return self._finish(images, pixels, status, None)

    def _trinocular(self, images: np.ndarray, centre_px: np.ndarray, masks, weights):
        """Trinocular matches (left (n, 2), right (n, 2), ok (n,)) of centre-view pixels,
        refined by LSM within ``initial_sigma0``; ``masks, weights`` those of
        :meth:`_template_masks` for ``centre_px``."""
        c = self.rig.centre
        left, right = self._sides
        cams = self.rig.cameras
        m = match_three_views(images[c], images[left], images[right], centre_px,
                              cams[c].P, cams[left].P, cams[right].P, half_size=self.half_size,
                              weights=weights, masks=masks)
        ok = (np.asarray(m.ok) & (m.lsm_left.sigma0 < self.initial_sigma0)
              & (m.lsm_right.sigma0 < self.initial_sigma0))
        return m.left, m.right, ok

    def _initial_pixels(self, images: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Pixels (C, len(idx), 2) of key points ``idx`` in every view of their start frame
        (NaN where unmatched): their centre-view pixels, and the side views' matches."""
        c = self.rig.centre
        left, right = self._sides
        kp = self.keypoints[idx]
        C, N = len(self.rig), len(kp)
        pixels = np.full((C, N, 2), np.nan)
        if not N:
            return pixels
        all_masks, all_weights = self._template_masks(images, c, kp)
        m_left, m_right, ok3 = self._trinocular(images, kp, all_masks, all_weights)
        pixels[c] = kp
        pixels[left, ok3] = m_left[ok3]
        pixels[right, ok3] = m_right[ok3]
        # Two-view fallback for the rest, one side at a time.
        rest = np.flatnonzero(~ok3 & np.all(np.isfinite(kp), axis=1))
        if rest.size:
            masks = None if all_masks is None else all_masks[rest]
            weights = all_weights if all_masks is None else all_weights[rest]
            for v in (left, right):
                best, _score, ok = ncc_along_epipolar(images[c], images[v], kp[rest],
                                                      self._F[(c, v)], half_size=self.half_size,
                                                      min_ncc=0.8, ambiguity=0.85, masks=masks)
                if not ok.any():
                    continue
                idx = rest[ok]
                res = lsm_match(images[c], images[v], kp[idx], best[ok],
                                half_size=self.half_size, max_shift=3.0,
                                weights=weights if masks is None else weights[ok])
                good = res.ok & (res.sigma0 < self.initial_sigma0)
                pixels[v, idx[good]] = res.points[good]
            # Matched in both side views one at a time, a point the trinocular matching turned
            # down must still pass its third-view test, else neither match is trusted (on
            # 02_01 both side matches of a hand point, each NCC 0.8 and 1.45 px apart in the
            # transfer, put it 0.4 m behind the hand, onto the backdrop).
            both = rest[np.isfinite(pixels[left, rest, 0]) & np.isfinite(pixels[right, rest, 0])]
            if both.size:
                worst = np.max([_epipolar_distance(self._F[(a, b)], pixels[a, both],
                                                   pixels[b, both])
                                for a, b in ((c, left), (c, right), (left, right))], axis=0)
                off = both[~(worst <= self.max_residual_px)]
                pixels[left, off] = np.nan
                pixels[right, off] = np.nan
        if CORE_AGREE_PX is not None:
            self._check_cores(images, kp, pixels, all_masks)
        return pixels

    def _check_cores(self, images: np.ndarray, kp: np.ndarray, pixels: np.ndarray,
                     masks: np.ndarray | None) -> None:
        """Drop (in place, NaN) the side-view matches ``pixels`` (C, N, 2) of centre-view
        points ``kp`` (N, 2) whose patch core disagrees with them (:data:`CORE_AGREE_PX`);
        ``masks`` the patches' foreground masks (:meth:`_template_masks`)."""
        c = self.rig.centre
        hs, core = self.half_size, CORE_HALF_SIZE
        bad = np.zeros(len(kp), bool)
        for v in self._sides:
            idx = np.flatnonzero(np.isfinite(pixels[v, :, 0]))
            if not idx.size:
                continue
            at = pixels[v, idx]
            sub = None if masks is None else masks[idx][:, hs - core:hs + core + 1,
                                                        hs - core:hs + core + 1]
            best, _score, _ok = ncc_along_epipolar(
                images[c], images[v], kp[idx], self._F[(c, v)], half_size=core,
                min_ncc=CORE_MIN_NCC, ambiguity=1.0,
                search_range=np.stack([at - 12.0, at + 12.0], axis=1), masks=sub)
            far = ~(np.linalg.norm(best - at, axis=1) <= CORE_AGREE_PX)
            bad[idx[far & np.isfinite(best[:, 0])]] = True
        if bad.any():
            log.info("%d point(s) whose patch core disagrees with its side-view matches "
                     "(two depths in the patch): not matched", int(bad.sum()))
            for v in self._sides:
                pixels[v, bad] = np.nan

    # -- every later frame ---------------------------------------------------------------------
    def step(self, images: np.ndarray, predicted_points: np.ndarray | None = None,
             predicted_reliable: np.ndarray | None = None,
             occluded: np.ndarray | None = None,
             guessed_points: np.ndarray | None = None) -> TrackFrame:
        """Track from the previous frame into ``images`` (C, H, W); ``predicted_points`` (N, 3),
        e.g. from the fitted skeleton, helps find lost points again. ``predicted_reliable``
        (N,) bool marks the predictions to trust without an NCC peak (the skeleton above the
        point's own joint seen, e.g. a lost foot on a tracked shank): there the reference
        match is also tried from the prediction itself. ``guessed_points`` (N, 3) are rough
        places (within :data:`GUESS_DEPTH_M`) of points with neither a 3-D track nor a
        prediction, e.g. on their segment's surface for points whose offset the body estimate
        could not learn: a point seen in one view is searched for along that pixel's epipolar
        line over that depth."""
        if self._images is None:
            raise RuntimeError("Tracker.step called before Tracker.start")
        images = self._check(images)
        C, N = self._pixels.shape[:2]
        c = self.rig.centre
        pred3 = None
        reliable = np.zeros(N, bool)
        if predicted_points is not None:
            pred3 = np.asarray(predicted_points, float)
            if pred3.shape != (N, 3):
                raise ValueError(f"predicted_points must have shape ({N}, 3), got {pred3.shape}")
            if predicted_reliable is not None:
                rel = np.asarray(predicted_reliable)
                if rel.shape != (N,) or rel.dtype != bool:
                    raise ValueError(f"predicted_reliable must be a bool array of shape ({N},), "
                                     f"got {rel.dtype} {rel.shape}")
                reliable = rel
        guess = None
        if guessed_points is not None:
            guess = np.asarray(guessed_points, float)
            if guess.shape != (N, 3):
                raise ValueError(f"guessed_points must have shape ({N}, 3), got {guess.shape}")
        # Points picked in a later frame are not predicted (nor searched for) before it.
        waiting = self.start_frames > self.index
        if waiting.any():
            if pred3 is not None:
                pred3 = pred3.copy()
                pred3[waiting] = np.nan
                reliable = reliable & ~waiting
            if guess is not None:
                guess = guess.copy()
                guess[waiting] = np.nan
        if occluded is None:
            occluded = np.zeros((C, N), bool)
        else:
            occluded = np.asarray(occluded)
            if occluded.shape != (C, N) or occluded.dtype != bool:
                raise ValueError(f"occluded must be a bool array of shape ({C}, {N}), got "
                                 f"{occluded.dtype} {occluded.shape}")
        self._occluded = occluded
        status = np.full((C, N), TrackStatus.LOST, dtype=int)
        temporal = np.full((C, N, 2), np.nan)
        for v in range(C):
            temporal[v] = self._temporal(images, v, pred3)
        temporal[occluded] = np.nan  # hidden by the body: lost there, not followed
        jumped = self._lone_jumps(temporal)
        temporal[jumped] = np.nan
        pixels = temporal.copy()
        status[np.isfinite(temporal[..., 0])] = TrackStatus.OK
        status[jumped] = TrackStatus.REJECTED
        # Spatial LSM in the new frame, centre as template, against the temporal results.
        cen_ok = np.isfinite(temporal[c, :, 0])
        for v in self._sides:
            both = np.flatnonzero(cen_ok & np.isfinite(temporal[v, :, 0]))
            if not both.size:
                continue
            spatial = self._spatial(images, c, v, temporal[c, both], temporal[v, both],
                                    self.half_size)
            agree = np.linalg.norm(spatial - temporal[v, both], axis=1) < self.agree_px
            pixels[v, both[agree]] = spatial[agree]
            retry = both[~agree]
            if retry.size:
                sp2 = self._spatial(images, c, v, temporal[c, retry], temporal[v, retry],
                                    self.half_size + 3)
                agree2 = np.linalg.norm(sp2 - temporal[v, retry], axis=1) < 2 * self.agree_px
                pixels[v, retry[agree2]] = sp2[agree2]
                pixels[v, retry[~agree2]] = np.nan
                status[v, retry[~agree2]] = TrackStatus.REJECTED
            if self.refine_sigma is not None:
                # The accepted side view refined with a narrower window (see refine_sigma).
                kept = both[np.isfinite(pixels[v, both, 0])]
                if kept.size:
                    fine = self._spatial(images, c, v, temporal[c, kept], pixels[v, kept],
                                         self.half_size, self.refine_sigma)
                    near = np.linalg.norm(fine - pixels[v, kept], axis=1) < REFINE_PX
                    pixels[v, kept[near]] = fine[near]
        self.index += 1
        started = np.flatnonzero(self.start_frames == self.index)
        if started.size:
            first = self._initial_pixels(images, started)
            pixels[:, started] = first
            status[:, started] = np.where(np.isfinite(first[..., 0]), TrackStatus.OK,
                                          TrackStatus.LOST)
        return self._finish(images, pixels, status, pred3, reliable, started, guess)

    def _lone_jumps(self, temporal: np.ndarray) -> np.ndarray:
        """(C, N) bool: temporal matches of points the last frame placed in no 3-D position
        (a view tracked alone, which no spatial match, triangulation or 3-D filter checks)
        whose image motion differs from the median motion of their part's other points in that
        view (at least two, tracked there in both frames) by more than :data:`LONE_JUMP_PX`.

        Such a view slid onto another place of like texture: a point the first frame's
        trinocular matching turned down, tracked in the centre view alone, that jumps 20 px
        along its forearm in the next frame is later matched into the side views from there,
        consistently and 10 cm off, for 44 frames (gait seed 4)."""
        C, N = temporal.shape[:2]
        out = np.zeros((C, N), bool)
        lone = ~np.isfinite(self._history[-1][:, 0]) if self._history else np.ones(N, bool)
        if not lone.any():
            return out
        for v in range(C):
            moved = np.isfinite(temporal[v, :, 0]) & np.isfinite(self._pixels[v, :, 0])
            disp = temporal[v] - self._pixels[v]
            for k in np.flatnonzero(moved & lone):
                mates = np.flatnonzero(moved & (self.parts == self.parts[k]))
                mates = mates[mates != k]
                if self.parts[k] == UNKNOWN_PART or mates.size < 2:
                    continue
                dev = np.linalg.norm(disp[k] - np.median(disp[mates], axis=0))
                out[v, k] = dev > LONE_JUMP_PX
        return out

    def expected_points(self) -> np.ndarray:
        """Where the points tracked in the last frame should be in the next (N, 3): their last
        3-D position moved on by their last velocity; NaN for the others."""
        N = len(self.keypoints)
        if self._points is None:
            return np.full((N, 3), np.nan)
        vel = np.where(np.isfinite(self._point_vel), self._point_vel, 0.0)
        out = self._points + vel / self.fps
        out[self._point_age > 0] = np.nan
        return out

    def reject(self, idx, frame: TrackFrame | None = None) -> None:
        """Drop points ``idx`` found mistracked after the step (e.g. far from the fitted
        skeleton): lost in every view from now on, with no last position to coast from or to
        judge speeds by, and no place in their part's rigid shape (learned again when they
        are found), so that they are searched for where the skeleton predicts them rather
        than followed. With ``frame`` (the step's result) they are also REJECTED there."""
        idx = np.asarray(idx, dtype=np.int64)
        if not idx.size:
            return
        seen = np.isfinite(self._pixels[:, idx, 0])
        self._pixels[:, idx] = np.nan
        self._last[:, idx] = np.nan
        self._velocity[:, idx] = 0.0
        if self._points is not None:
            self._points[idx] = np.nan
            self._point_vel[idx] = np.nan
        if self._history:
            self._history[-1][idx] = np.nan
        self._shape[idx] = np.nan
        if frame is not None:
            frame.reject(idx, seen)

    # -- the pieces ----------------------------------------------------------------------------
    def _temporal(self, images, v, pred3) -> np.ndarray:
        """Temporal matches (N, 2) in view v (NaN where lost)."""
        hs = self.half_size
        prev = self._images[v]
        cur = images[v]
        pos = self._pixels[v]
        tracked = np.isfinite(pos[:, 0])
        coast = (~tracked & np.isfinite(self._last[v, :, 0]) & np.isfinite(self._ref_at[v, :, 0])
                 & (self._lost_for[v] < self.coast_frames))

        out = np.full((len(pos), 2), np.nan)
        start = np.full((len(pos), 2), np.nan)
        idx_t = np.flatnonzero(tracked)
        predicted = np.full((len(pos), 2), np.nan)  # constant velocity
        predicted[idx_t] = pos[idx_t] + self._velocity[v, idx_t]
        if idx_t.size:
            pred = predicted[idx_t]
            start[idx_t], pred = self._coarse_start(v, prev, cur, idx_t, pred)
            predicted[idx_t] = pred
            miss = np.flatnonzero(~np.isfinite(start[idx_t, 0]))
            if miss.size:  # where the pyramid fails, NCC over a wide window
                start[idx_t[miss]] = ncc_search(prev, cur, pos[idx_t[miss]], pred[miss],
                                                half_size=hs, radius=2 * self.search_radius)
        idx_c = np.flatnonzero(coast)
        if idx_c.size:
            guess = self._last[v, idx_c] + self._velocity[v, idx_c] * (
                np.minimum(self._lost_for[v, idx_c], self.coast_frames) + 1)[:, None]
            mosaic, at = self._mosaic(v, idx_c)
            start[idx_c] = ncc_search(mosaic, cur, at, guess, half_size=hs,
                                      radius=self.search_radius, min_ncc=0.7)
        todo = np.flatnonzero(np.isfinite(start[:, 0]))
        sigma0 = np.full(len(pos), np.nan)
        self._reference_match(v, cur, todo, start, out, sigma0)
        # Retry from the plain prediction where the coarse start led nowhere: a point that
        # moved as it did (within LSM's pull-in range) while the pyramid's flow slid onto a
        # neighbour or an occluder, or found nothing (on the studio's walks, 58 of the 107
        # temporal losses of visible points whose flow was > 3 px off had a prediction
        # within 3 px); then from the reference patch's NCC peak near the prediction.
        retry = idx_t[~np.isfinite(out[idx_t, 0])]
        retry = retry[~(np.linalg.norm(start[retry] - predicted[retry], axis=1) < 1.0)]
        if retry.size:
            self._reference_match(v, cur, retry, predicted, out, sigma0)
            rest = retry[~np.isfinite(out[retry, 0])]
            if rest.size:
                mosaic, at = self._mosaic(v, rest)
                wide = np.full((len(pos), 2), np.nan)
                wide[rest] = ncc_search(mosaic, cur, at, predicted[rest], half_size=hs,
                                        radius=self.retry_radius, min_ncc=0.7)
                rest = rest[np.isfinite(wide[rest, 0])]
                self._reference_match(v, cur, rest, wide, out, sigma0)
        if TEMPORAL_ROTATIONS:
            self._turned_temporal(v, cur, idx_t, predicted, out, sigma0)
        ok_idx = np.flatnonzero(np.isfinite(out[:, 0]))
        # Frame to frame where the reference failed (appearance changed): re-anchor there.
        fail = todo[~np.isfinite(out[todo, 0]) & tracked[todo]] if self.fallback else todo[:0]
        if fail.size:
            r2 = lsm_match(prev, cur, pos[fail], start[fail], half_size=hs, max_shift=3.0,
                           weights=self._weights(hs))
            g2 = r2.ok & (r2.sigma0 < self.max_sigma0)
            out[fail[g2]] = r2.points[g2]
            self._reanchor_next.setdefault(v, set()).update(fail[g2].tolist())
        # Re-anchor where the accumulated shape strays from a similarity of scale ~1.
        lin = self._lin[v, ok_idx].reshape(-1, 2, 2)
        sv = np.linalg.svd(lin, compute_uv=False)
        far = (np.abs(sv - 1).max(axis=1) > self.reanchor_scale) | (
            sigma0[ok_idx] > self.reanchor_sigma0)
        self._reanchor_next.setdefault(v, set()).update(ok_idx[far].tolist())
        return out

    def _coarse_start(self, v: int, prev: np.ndarray, cur: np.ndarray, idx: np.ndarray,
                      pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coarse temporal starts (len(idx), 2) of view v's tracked points ``idx`` from their
        predictions ``pred``, and the predictions the later retries start from: on the plain
        frames, or where the view's body moves fast (:data:`FAST_BODY_PX`) on the blanked
        ones, with the points that have not moved yet predicted to move as the others."""
        pos = self._pixels[v, idx]
        if self.background is None:
            return _coarse_flow(prev, cur, pos, pred, self.half_size), pred
        vel = self._velocity[v, idx]
        known = np.any(vel != 0, axis=1)  # moved at least once since found
        blanked = None
        if known.sum() >= 3:
            speed = float(np.median(np.linalg.norm(vel[known], axis=1)))
        else:  # a first step: how far the body's own pixels carry the points
            blanked = self._blanked_flow(v, prev, cur, pos, pred)
            ok = np.isfinite(blanked[:, 0])
            speed = float(np.median(np.linalg.norm(blanked[ok] - pos[ok], axis=1))
                          ) if ok.sum() >= 3 else 0.0
        if speed <= FAST_BODY_PX:
            return _coarse_flow(prev, cur, pos, pred, self.half_size), pred
        if blanked is None:
            # Points that have not moved yet (found this step, or picked in a later frame)
            # move with the body: its median motion, not none.
            pred = np.where(known[:, None], pred, pos + np.median(vel[known], axis=0))
            blanked = self._blanked_flow(v, prev, cur, pos, pred)
        return blanked, pred

    def _blanked_flow(self, v: int, prev: np.ndarray, cur: np.ndarray, pos: np.ndarray,
                      pred: np.ndarray) -> np.ndarray:
        """:func:`_coarse_flow` of view v from ``pos`` to ``pred`` on the step's two frames
        with their background blanked (:meth:`_blank`)."""
        return _coarse_flow(self._blank(prev, v, self.index), self._blank(cur, v, self.index + 1),
                            pos, pred, self.half_size)

    def _turned_temporal(self, v: int, cur: np.ndarray, idx: np.ndarray,
                         predicted: np.ndarray, out: np.ndarray, sigma0: np.ndarray) -> None:
        """Points ``idx`` tracked in view v in the last frame whose temporal starts all led
        nowhere (``out`` NaN; not occluded): each one's reference patch turned by
        :data:`TEMPORAL_ROTATIONS`, its best NCC peak (at least :data:`TEMPORAL_TURN_NCC`)
        within twice ``search_radius`` of the ``predicted`` pixel, and the reference LSM
        started there with that turn as its shape (in place, as :meth:`_reference_match`;
        a point whose LSM fails keeps its shape)."""
        lost = idx[~np.isfinite(out[idx, 0]) & ~self._occluded[v, idx]
                   & np.isfinite(self._ref_at[v, idx, 0])]
        if not lost.size:
            return
        starts = np.full_like(out, np.nan)
        found, lins = [], []
        for k in lost:
            turns = self._turned_reference(v, int(k), TEMPORAL_ROTATIONS)
            peaks = [] if turns is None else turned_ncc_peaks(
                turns, cur, predicted[k], radius=2 * self.search_radius,
                min_ncc=TEMPORAL_TURN_NCC, n=1)
            if peaks:
                starts[k], _ncc, lin = peaks[0]
                found.append(int(k))
                lins.append(lin)
        if not found:
            return
        found = np.array(found)
        before = self._lin[v, found].copy()
        self._lin[v, found] = lins
        self._reference_match(v, cur, found, starts, out, sigma0)
        failed = ~np.isfinite(out[found, 0])
        self._lin[v, found[failed]] = before[failed]

    def _reference_match(self, v: int, cur: np.ndarray, idx: np.ndarray, start: np.ndarray,
                         out: np.ndarray, sigma0: np.ndarray) -> None:
        """LSM of points ``idx`` against their reference patches (drift-free), from the
        accumulated shape and ``start[idx]``; accepted matches go into ``out`` and ``sigma0``
        and update the shape."""
        if not idx.size:
            return
        mosaic, at = self._mosaic(v, idx)
        res = lsm_match(mosaic, cur, at, start[idx], half_size=self.half_size, max_shift=3.0,
                        initial_affine=start_affine(self._lin[v, idx]),
                        weights=self._reference_weights(v, idx))
        # sigma0 grows slowly as the appearance drifts from the reference, and jumps when
        # something covers the point: limit both.
        last = self._sigma[v, idx]
        jump = np.where(np.isfinite(last), res.sigma0 > 2.0 * last + 3.0, False)
        good = res.ok & (res.sigma0 < self.max_sigma0) & ~jump
        ok = idx[good]
        out[ok] = res.points[good]
        sigma0[ok] = res.sigma0[good]
        self._lin[v, ok] = _linear(res.affine[good])
        self._sigma[v, ok] = res.sigma0[good]

    def _template_masks(self, images: np.ndarray, v: int, pts: np.ndarray
                        ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """For matching the patches of view v around ``pts`` (N, 2) into other views (the
        key points' first matches): their foreground masks (N, S, S) for the NCC searches and
        LSM weights (N, S, S), the Gaussian times the mask, as :meth:`_reference_weights`
        weighs a reference (plain where the mask keeps under :data:`MIN_FOREGROUND_WEIGHT` of
        the Gaussian's weight, or the patch leaves the image); (None, the Gaussian) without a
        background.

        A key point's patch near a silhouette is partly backdrop, which each side view sees
        shifted by parallax: on 12 studio sequences the points the first frame could not
        match while all three views saw them had a median of 36 % backdrop in their centre
        patch, the matched ones 7 %. Compared on the foreground alone, 85 more of the 770
        start-frame matches came through, all within 0.4 px but one (7 px, a hand the right
        view does not see); the tuned / held-out studio sets went from 27.79 / 33.43 to 28.09
        / 29.11 mm fit MPJPE, tracked 0.713 / 0.685 -> 0.746 / 0.732, 3-D RMS 12.5 / 12.0 ->
        15.1 / 11.9 mm, worst 131 / 117 -> 222 / 155 mm (21 of 29 sequences better)."""
        hs = self.half_size
        base = self._weights(hs)
        if self.background is None:
            return None, base
        side = 2 * hs + 1
        base = np.ones((side, side)) if base is None else base
        H, W = images[v].shape
        fg = np.zeros((len(pts), side, side))
        for j, (x, y) in enumerate(pts):
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            x0, y0 = round(x) - hs, round(y) - hs
            if 0 <= x0 and 0 <= y0 and x0 + side <= W and y0 + side <= H:
                fg[j] = self._foreground(images, v, x0, y0, side)
        weights, keep = _masked_weights(base, fg)
        return np.where(keep[:, None, None], fg, 1.0), weights

    def _reference_weights(self, v: int, idx: np.ndarray) -> np.ndarray | None:
        """LSM weights of the reference patches of points ``idx`` in view v: the Gaussian
        (``lsm_sigma``), times each reference's foreground mask where a background is given
        and the mask keeps :data:`MIN_FOREGROUND_WEIGHT` of the Gaussian's weight. (The same
        weights in the searches for lost points, :meth:`_search_references` and the part
        re-detection, made the fit worse: 27.7 -> 28.6 / 32.4 -> 34.8 mm on the tuned and
        held-out studio sequences.)"""
        base = self._weights(self.half_size)
        if self.background is None:
            return base
        hs, r = self.half_size, self._r
        side = 2 * hs + 1
        base = np.ones((side, side)) if base is None else base
        # The patch is centred within half a pixel of the crop's centre (see _anchor).
        return _masked_weights(base, self._ref_fg[v, idx, r - hs:r + hs + 1, r - hs:r + hs + 1])[0]

    def _blank(self, img: np.ndarray, v: int, frame: int) -> np.ndarray:
        """View v's image ``img`` of ``frame`` with its background blanked to 0: the pixels
        within the foreground threshold of the plate (:func:`foreground_threshold`), the
        foreground grown by 2 px. Kept for the next step, whose previous frame it is."""
        cached = self._blanked.get(v)
        if cached is not None and cached[0] == frame:
            return cached[1]
        plate = self.background[v]
        thr = foreground_threshold(img, plate, self.foreground_threshold)
        fg = cv2.dilate((abs_diff(img, plate) > thr).astype(np.uint8), np.ones((5, 5), np.uint8))
        out = img * fg.astype(img.dtype)
        self._blanked[v] = (frame, out)
        return out

    def _foreground(self, images: np.ndarray, v: int, x0: int, y0: int, size: int
                    ) -> np.ndarray:
        """Foreground mask (size, size) float32 of the crop at (x0, y0) of view v of
        ``images`` against its background plate: pixels differing by more than
        :attr:`foreground_threshold` grey levels (and at least :data:`FOREGROUND_NOISE_FACTOR`
        times the difference image's robust noise, estimated once a frame), gaps of a pixel
        closed; the same as masking the whole image (the closing reaches two pixels, so the
        crop is taken with that margin)."""
        img, plate = images[v], self.background[v]
        cached = self._fg_frame.get(v)
        if cached is None or cached[0] is not images:
            self._fg_frame[v] = (images, foreground_threshold(img, plate,
                                                              self.foreground_threshold))
        thr = self._fg_frame[v][1]
        H, W = img.shape
        m = 2
        ya, yb, xa, xb = max(y0 - m, 0), min(y0 + size + m, H), max(x0 - m, 0), min(x0 + size + m, W)
        diff = abs_diff(img[ya:yb, xa:xb], plate[ya:yb, xa:xb])
        mask = cv2.morphologyEx((diff > thr).astype(np.uint8), cv2.MORPH_CLOSE,
                                np.ones((3, 3), np.uint8))
        return mask[y0 - ya:y0 - ya + size, x0 - xa:x0 - xa + size].astype(np.float32)

    def _check_background(self, background) -> np.ndarray:
        bg = np.asarray(background)
        shape = (len(self.rig),) + tuple(self.rig.cameras[0].size[::-1])
        if bg.shape != shape or bg.dtype.kind not in "uif":
            raise ValueError(f"background must be an array of shape {shape} (one grey image "
                             f"per camera), got {bg.dtype} {bg.shape}")
        if not np.all(np.isfinite(bg)):
            raise ValueError("background must be finite")
        return bg if bg.dtype == np.uint8 else bg.astype(np.float32)

    def _turned_reference(self, v: int, k: int, rotations=SEARCH_ROTATIONS):
        """Point k's reference patch of view v turned by ``rotations``
        (:func:`turned_patches`), kept until the point is anchored again."""
        turns = self._turned.setdefault((v, k), {})
        key = tuple(rotations)
        if key not in turns:
            turns[key] = turned_patches(self._ref[v, k], self._ref_at[v, k], rotations,
                                        self.half_size)
        return turns[key]

    def _weights(self, hs: int, sigma: float | None = None) -> np.ndarray | None:
        """LSM observation weights of a patch of half size ``hs``: a Gaussian of ``sigma``
        (default ``lsm_sigma``) px at the base patch size, scaled with ``hs``."""
        sigma = self.lsm_sigma if sigma is None else sigma
        if (hs, sigma) not in self._weight_cache:
            self._weight_cache[hs, sigma] = None if sigma is None else gaussian_weights(
                hs, sigma * hs / self.half_size)
        return self._weight_cache[hs, sigma]

    def _spatial(self, images, a, b, a_px, start_px, hs, sigma=None) -> np.ndarray:
        """Spatial LSM view a -> view b (weights of ``sigma``, default ``lsm_sigma``); NaN
        where it fails or leaves the epipolar band."""
        res = lsm_match(images[a], images[b], a_px, start_px, half_size=hs, max_shift=3.0,
                        weights=self._weights(hs, sigma))
        out = np.where((res.ok & (res.sigma0 < self.max_sigma0))[:, None], res.points, np.nan)
        ok = np.isfinite(out[:, 0])
        if ok.any():
            d = _epipolar_distance(self._F[(a, b)], a_px[ok], out[ok])
            out[np.flatnonzero(ok)[d > self.epipolar_px]] = np.nan
        return out

    def _mosaic(self, v: int, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference crops of points ``idx`` in view v tiled into one image, and each
        patch centre's position in it (one LSM call serves all points)."""
        S = self._ref.shape[-1]
        n = len(idx)
        cols = max(1, int(np.ceil(np.sqrt(n))))
        rows = int(np.ceil(n / cols))
        mosaic = np.zeros((rows * S, cols * S), np.float32)
        at = np.empty((n, 2))
        for j, k in enumerate(idx):
            r, q = divmod(j, cols)
            mosaic[r * S:(r + 1) * S, q * S:(q + 1) * S] = self._ref[v, k]
            at[j] = self._ref_at[v, k] + (q * S, r * S)
        return mosaic, at

    def _anchor(self, images, v: int, idx, pixels_v: np.ndarray) -> None:
        """New reference patches for points ``idx`` of view v at their current positions."""
        r = self._r
        img = images[v]
        H, W = img.shape
        for k in idx:
            x, y = pixels_v[k]
            x0, y0 = round(x) - r, round(y) - r
            self._turned.pop((v, k), None)
            if x0 < 0 or y0 < 0 or x0 + 2 * r + 1 > W or y0 + 2 * r + 1 > H:
                self._ref_at[v, k] = np.nan
                continue
            self._ref[v, k] = img[y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1]
            if self.background is not None:
                self._ref_fg[v, k] = self._foreground(images, v, x0, y0, 2 * r + 1)
            self._ref_at[v, k] = (x - x0, y - y0)
            self._lin[v, k] = _IDENTITY
            self._sigma[v, k] = np.nan

    def _reacquire(self, images, pixels, status, points, predicted,
                   rough=None) -> np.ndarray:
        """Views lost by points that the other views (or, without a 3-D position, ``predicted``)
        place: spatial LSM from a view that sees the point, started at the prediction. Points
        whose prediction is ``rough`` (N,) bool are searched for along the epipolar line only,
        over :data:`GUESS_DEPTH_M`. Returns the indices changed."""
        c = self.rig.centre
        C = len(self.rig)
        seen = np.isfinite(pixels[..., 0])
        target = np.where(np.isfinite(points[:, :1]), points, predicted)
        changed = set()
        for u in range(C):
            want = np.flatnonzero(~seen[u] & np.isfinite(target[:, 0]) & seen.any(axis=0)
                                  & ~self._occluded[u])
            if not want.size:
                continue
            proj = self.rig.cameras[u].project(target[want])
            W, H = self.rig.cameras[u].size
            m = self._r + 2
            inside = ((proj[:, 0] > m) & (proj[:, 0] < W - m) & (proj[:, 1] > m)
                      & (proj[:, 1] < H - m))
            want, proj = want[inside], proj[inside]
            for a in [c] + [s for s in range(C) if s != c]:
                if a == u or not want.size:
                    continue
                sel = seen[a, want]
                if not sel.any():
                    continue
                ks, pk = want[sel], proj[sel]
                loose = np.zeros(len(ks), bool) if rough is None else rough[ks]
                found = np.full((len(ks), 2), np.nan)
                near = np.zeros(len(ks), bool)
                tight = np.flatnonzero(~loose)
                if tight.size:
                    found[tight] = self._spatial(images, a, u, pixels[a, ks[tight]], pk[tight],
                                                 self.half_size)
                    near[tight] = (np.linalg.norm(found[tight] - pk[tight], axis=1)
                                   < self.reacquire_px)
                # Where LSM from the prediction fails (the prediction more than its pull-in
                # range off), or the place is only a rough guess: NCC along the epipolar line
                # of the seen pixel, over the depths within epipolar_depth_m of the prediction
                # (GUESS_DEPTH_M of a guess), then LSM.
                far = np.flatnonzero(~near & (loose | bool(self.epipolar_depth_m)))
                if far.size:
                    depth = np.where(loose[far], GUESS_DEPTH_M, self.epipolar_depth_m)
                    found[far] = self._epipolar_search(images, a, u, pixels[a, ks[far]],
                                                       target[ks[far]], depth)
                    near[far] = np.isfinite(found[far, 0])
                for k, p in zip(ks[near], found[near]):
                    pixels[u, k] = p
                    status[u, k] = TrackStatus.REACQUIRED
                    changed.add(int(k))
                want, proj = want[~sel], proj[~sel]
        return np.array(sorted(changed), int)

    def _match_again(self, images, pixels, status, candidates) -> np.ndarray:
        """``candidates`` (N,) bool tracked in the centre view alone — points the first
        frame's trinocular matching turned down (NCC 0.5-0.7 on a foreshortened side view, or
        LSM's refined triple off by 0.8-1.9 px) and nothing has placed in 3-D since — matched
        into both side views again, as in the first frame, from their centre pixel: as the
        body turns, a side view sees the patch better (on five studio sequences most such
        points match within a few frames, from the true centre pixel none wrongly). Only
        trinocular matches count: the two-view fallback, tried here, put a third of them
        30-300 mm off; and each is checked by its patch's core as a start match is
        (:data:`CORE_AGREE_PX`). Returns the indices matched."""
        c = self.rig.centre
        left, right = self._sides
        idx = np.flatnonzero(candidates & np.isfinite(pixels[c, :, 0])
                             & ~np.isfinite(pixels[[left, right], :, 0]).any(axis=0)
                             & ~self._occluded[[left, right]].any(axis=0))
        if not idx.size:
            return idx
        masks, weights = self._template_masks(images, c, pixels[c, idx])
        m_left, m_right, ok = self._trinocular(images, pixels[c, idx], masks, weights)
        if CORE_AGREE_PX is not None and ok.any():
            trial = np.full((len(self.rig), idx.size, 2), np.nan)
            trial[left, ok], trial[right, ok] = m_left[ok], m_right[ok]
            self._check_cores(images, pixels[c, idx], trial, masks)
            ok = ok & np.isfinite(trial[left, :, 0]) & np.isfinite(trial[right, :, 0])
        for v, px in ((left, m_left), (right, m_right)):
            pixels[v, idx[ok]] = px[ok]
            status[v, idx[ok]] = TrackStatus.REACQUIRED
        return idx[ok]

    def _epipolar_search(self, images, a: int, u: int, a_px: np.ndarray,
                         target: np.ndarray, depth=None) -> np.ndarray:
        """Pixels (n, 2) in view u of points seen at ``a_px`` in view a: NCC along the
        epipolar line over the part of a's ray within ``depth`` metres (a number or one per
        point; default ``epipolar_depth_m``) of ``target`` (n, 3), unambiguous peaks only,
        refined by spatial LSM; NaN where not found."""
        out = np.full((len(a_px), 2), np.nan)
        ca, cu = self.rig.cameras[a], self.rig.cameras[u]
        ray = ca.rays(a_px)
        o = ca.centre
        lam = np.sum((target - o) * ray, axis=1)  # the ray's point closest to the target
        depth = self.epipolar_depth_m if depth is None else depth
        ends = np.stack([cu.project(o + (lam + d)[:, None] * ray) for d in (-depth, depth)],
                        axis=1)
        ends[~(lam > depth)] = np.nan
        ok_range = np.all(np.isfinite(ends), axis=(1, 2))
        if not ok_range.any():
            return out
        best = np.full((len(a_px), 2), np.nan)
        for k in np.flatnonzero(ok_range):
            best[k] = ncc_along_segment(images[a], images[u], a_px[k], ends[k],
                                        half_size=self.half_size, band=self.epipolar_px,
                                        min_ncc=0.8, ambiguity=0.85)
        sel = np.flatnonzero(np.isfinite(best[:, 0]))
        if sel.size:
            out[sel] = self._spatial(images, a, u, a_px[sel], best[sel], self.half_size)
        return out

    def _redetect_parts(self, images, pixels, status, pred3, placed) -> np.ndarray:
        """Body parts none of whose points this frame's tracking placed in 3-D (``placed``,
        before the re-acquisitions: single views may still see some), searched for as a whole:
        each member's centre-view reference patch by NCC within ``redetect_px`` of where the
        skeleton predicts it, as it is and (every :data:`REDETECT_TURN_EVERY` frames) turned
        by :data:`REDETECT_ROTATIONS` (its best few peaks), each peak refined by LSM from its
        turn and matched into both side views along its epipolar line over
        :data:`REDETECT_DEPTH_M` around the prediction's depth and triangulated; then the
        largest set of at least three members (both, for a part with two known places:
        :data:`REDETECT_MEMBERS`) whose candidates keep the part's rigid shape (every pairwise
        distance within ``rigid_tol`` of the shape's) is taken. The skeleton's
        prediction of a limb lost for a while is far off (it is held, or relaxes to the rest
        pose, while the limb swings on), beyond what the other searches cover; the shape check
        is what makes the wide search safe. Returns the indices found."""
        c = self.rig.centre
        cam_c = self.rig.cameras[c]
        shape = self._shape if self.part_shape is None else self.part_shape
        out: list[int] = []
        for part in self._rigid_parts:
            members = np.flatnonzero(self.parts == part)
            if placed[members].any():
                self._redetect_misses.pop(part, None)
                continue
            misses = self._redetect_misses.get(part, 0)
            if misses >= REDETECT_BACKOFF and self.index % REDETECT_SLOW_EVERY:
                continue
            cand = members[np.isfinite(self._ref_at[c, members, 0])
                           & np.isfinite(pred3[members, 0]) & np.isfinite(shape[members, 0])
                           & ~self._occluded[c, members]]
            if cand.size < REDETECT_MEMBERS:
                continue
            self._redetect_misses[part] = misses + 1
            need = min(3, cand.size)
            proj = cam_c.project(pred3[cand])
            mosaic, at = self._mosaic(c, cand)
            options: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
            for j, k in enumerate(cand):
                # The reference patch as it is (its last seen shape) and, for a limb that
                # swung, turned: its best peaks, and the turned patches' best few.
                peaks = [(p, v, self._lin[c, k]) for p, v, _ in rotated_ncc_peaks(
                    mosaic, images[c], at[j], proj[j], half_size=self.half_size,
                    radius=self.redetect_px, min_ncc=REDETECT_NCC, n=REDETECT_PEAKS)]
                if REDETECT_ROTATIONS and (self.index % REDETECT_TURN_EVERY == 0
                                           or misses >= REDETECT_BACKOFF):
                    turns = self._turned_reference(c, int(k), REDETECT_ROTATIONS)
                    if turns is not None:
                        peaks += turned_ncc_peaks(turns, images[c], proj[j],
                                                  radius=self.redetect_px,
                                                  min_ncc=REDETECT_NCC)[:REDETECT_PEAKS]
                if not peaks:
                    continue
                # Each peak refined by LSM against the reference patch, from its turn.
                fine = lsm_match(mosaic, images[c], np.repeat(at[j:j + 1], len(peaks), axis=0),
                                 np.array([p for p, _, _ in peaks]), half_size=self.half_size,
                                 max_shift=3.0,
                                 initial_affine=start_affine(np.array([lin for _, _, lin in peaks])),
                                 weights=self._weights(self.half_size))
                tried: list[np.ndarray] = []
                for peak in fine.points[fine.ok & (fine.sigma0 < self.max_sigma0)]:
                    # Peaks of several turns often refine to the same place: matched once.
                    if any(np.abs(peak - t).max() < 0.5 for t in tried):
                        continue
                    tried.append(peak)
                    pix = np.full((len(self.rig), 2), np.nan)
                    pix[c] = peak
                    for u in self._sides:  # the second side view only if the first matched
                        pix[u] = self._epipolar_search(images, c, u, peak[None], pred3[k][None],
                                                       REDETECT_DEPTH_M)[0]
                        if not np.isfinite(pix[u, 0]):
                            break
                    if not np.isfinite(pix[:, 0]).all():
                        continue
                    X, resid = self.rig.triangulate(pix[:, None, :])
                    if np.isfinite(X[0, 0]) and np.nanmax(resid) <= self.max_residual_px:
                        options.setdefault(int(k), []).append((X[0], pix))
            chosen = _rigid_subset(options, shape, self.rigid_tol)
            if len(chosen) >= need:
                self._redetect_misses.pop(part, None)
                for k, (_X, pix) in chosen.items():
                    pixels[:, k] = pix
                    status[:, k] = TrackStatus.REACQUIRED
                    out.append(k)
        return np.array(sorted(out), int)

    def _rigid_outliers(self, points: np.ndarray, where: np.ndarray | None = None
                        ) -> np.ndarray:
        """Indices of points off their part's rigid shape by more than ``rigid_tol`` m; with
        ``where`` (N, 3), each one's place in the shape fitted to the others goes there.

        Each point's position in its part's shape (``self._shape``) is fixed the first time
        the part's motion is known with the point in it, and moved to its place in
        ``part_shape`` once the caller sets one (:meth:`_shape_from_body`); per frame the
        shape is fitted to the tracked members by Kabsch, the worst member dropped while it
        is off, and members without a shape position get one from the fit."""
        out: list[int] = []
        ok = np.isfinite(points[:, 0])
        self._shape_from_body()
        for part in self._rigid_parts:
            members = np.flatnonzero((self.parts == part) & ok)
            known = members[np.isfinite(self._shape[members, 0])]
            if known.size < 4:
                if known.size == 0 and members.size >= 4:
                    self._shape[members] = points[members]  # the part's shape starts here
                continue
            use = known.copy()
            while use.size >= 4:
                a, b = self._shape[use], points[use]
                R, ca, cb = _kabsch(a, b)
                res = np.linalg.norm((a - ca) @ R.T + cb - b, axis=1)
                worst = int(np.argmax(res))
                if res[worst] <= self.rigid_tol:
                    break
                out.append(int(use[worst]))
                use = np.delete(use, worst)
            else:
                continue  # too few consistent members left to judge
            if where is not None:
                off = np.setdiff1d(known, use)
                where[off] = (self._shape[off] - ca) @ R.T + cb
            # Members new to the shape join it where the fit puts them.
            new = members[~np.isfinite(self._shape[members, 0])]
            if new.size:
                self._shape[new] = (points[new] - cb) @ R + ca
        return np.array(sorted(out), int)

    def _shape_from_body(self) -> None:
        """The rigid shapes' members with a place in ``part_shape`` (the body estimate's
        offsets, a robust fit over its window) moved there, in the shape's own frame (Kabsch
        of those places onto the shape's, three or more members a part); the others keep
        their first sight.

        A shape taken from one frame's triangulation carries that frame's error: of the points
        the rigid check rejected within 10 mm of the truth, the true point itself lay a
        median 8-12 mm off the first-sight shape (fitted to the truth of the part's other
        members), a third to a half of them beyond the 12-mm tolerance of then. With the
        estimate's offsets, on the 30 studio sequences of ``bapcast bench sequences`` (tuned
        and held-out sets), the fit's MPJPE 26.47 / 28.93 -> 26.82 / 27.27 mm, 15 sequences
        better and 5 worse by more than 0.3 mm (a running mean of each member's fitted places
        instead: 27.68 / 28.38, 10 better, 14 worse); the tolerance then went to 10 mm
        (``rigid_tol``)."""
        if self.part_shape is None:
            return
        for part in self._rigid_parts:
            m = np.flatnonzero((self.parts == part) & np.isfinite(self._shape[:, 0])
                               & np.isfinite(self.part_shape[:, 0]))
            if m.size >= 3:
                R, ca, cb = _kabsch(self.part_shape[m], self._shape[m])
                self._shape[m] = (self.part_shape[m] - ca) @ R.T + cb

    def _cluster_targets(self, points: np.ndarray) -> np.ndarray:
        """Where points without a 3-D position now should be (N, 3), NaN where unknown: the
        rigid motion of their body part (the paper's surfaces), fitted by Kabsch to the part's
        points tracked both when the lost point was last seen and now, applied to it."""
        N = len(points)
        out = np.full((N, 3), np.nan)
        if not self._history:
            return out
        hist = np.stack(self._history)  # (t, N, 3), the frames before this one
        now_ok = np.isfinite(points[:, 0])
        for k in np.flatnonzero(~now_ok):
            seen_at = np.flatnonzero(np.isfinite(hist[:, k, 0]))
            if not seen_at.size:
                continue
            t = seen_at[-1]
            if self.parts[k] not in self._rigid_parts:
                continue
            mates = np.flatnonzero((self.parts == self.parts[k]) & now_ok
                                   & np.isfinite(hist[t, :, 0]))
            if mates.size < 3:
                continue
            a, b = hist[t, mates], points[mates]
            R, ca, cb = _kabsch(a, b)
            fit = np.sqrt(np.mean(np.sum(((a - ca) @ R.T + cb - b) ** 2, axis=1)))
            if fit < 0.01:  # the part moved rigidly (within 1 cm)
                out[k] = (hist[t, k] - ca) @ R.T + cb
        return out

    def _search_references(self, images, pixels, status, target, trusted=None) -> np.ndarray:
        """Points lost in every view searched for with their reference patches within
        :data:`_REFERENCE_SEARCH_PX` of where ``target`` (N, 3) projects (the match may land
        anywhere in that window: the 3-D check against ``reacquire_m`` judges it); returns the
        indices found in at least one view. Where the patch as it is finds no NCC peak, the
        reference turned by :data:`SEARCH_ROTATIONS` is tried (its best peak, LSM from that
        turn); where that finds none either and ``target`` is ``trusted`` (N,: the part's rigid
        motion, or a skeleton prediction the caller marks reliable), LSM starts from the
        projected target itself, allowed to move as far as the window."""
        hs = self.half_size
        lost = np.flatnonzero(~np.isfinite(pixels[..., 0]).any(axis=0)
                              & np.isfinite(target[:, 0]))
        found: set[int] = set()
        if not lost.size:
            return np.array([], int)
        for v in range(len(self.rig)):
            idx = lost[np.isfinite(self._ref_at[v, lost, 0]) & ~self._occluded[v, lost]]
            if not idx.size:
                continue
            proj = self.rig.cameras[v].project(target[idx])
            mosaic, at = self._mosaic(v, idx)
            start = ncc_search(mosaic, images[v], at, proj, half_size=hs,
                               radius=_REFERENCE_SEARCH_PX, min_ncc=0.7)
            ok = np.isfinite(start[:, 0])
            lin = self._lin[v, idx].copy()
            # The patch may have turned since it was taken (a limb that swung while lost):
            # the reference turned, its best peak, LSM from that turn.
            turned = np.zeros(len(idx), bool)
            if SEARCH_ROTATIONS:
                for j in np.flatnonzero(~ok):
                    turns = self._turned_reference(v, int(idx[j]))
                    peaks = [] if turns is None else turned_ncc_peaks(
                        turns, images[v], proj[j], radius=_REFERENCE_SEARCH_PX, min_ncc=0.7)
                    if peaks:
                        start[j], _ncc, lin[j] = peaks[0]
                        turned[j] = True
            direct = ~ok & ~turned & trusted[idx] if trusted is not None \
                else np.zeros(len(idx), bool)
            for sub, begin, shift in ((ok | turned, start, 3.0),
                                      (direct, proj, float(_REFERENCE_SEARCH_PX))):
                if not sub.any():
                    continue
                sel = idx[sub]
                res = lsm_match(mosaic, images[v], at[sub], begin[sub], half_size=hs,
                                max_shift=shift, initial_affine=start_affine(lin[sub]),
                                weights=self._weights(hs))
                good = (res.ok & (res.sigma0 < self.max_sigma0)
                        & (np.linalg.norm(res.points - proj[sub], axis=1)
                           < _REFERENCE_SEARCH_PX))
                for k, p in zip(sel[good], res.points[good]):
                    pixels[v, k] = p
                    status[v, k] = TrackStatus.REACQUIRED
                    found.add(int(k))
        return np.array(sorted(found), int)

    def _reseat(self, images, pixels, status, points, idx, seat) -> None:
        """Points ``idx`` just rejected off their part's rigid shape, searched for again with
        their reference patches where the shape fitted to their part's other points puts them
        (``seat`` (N, 3); as :meth:`_search_references` with the seat trusted), and kept where
        they then triangulate within ``rigid_tol`` of it (else rejected as before). Half of the
        rejected points are within 20 mm of the truth, slid a few pixels along the limb; only
        a third used to be found again in the next frame, a sixth never. A tenth are kept (the
        seats themselves are 15 mm off in the median: the first-sight shape's own error)."""
        idx = idx[np.isfinite(seat[idx, 0])]
        if not idx.size:
            return
        trusted = np.zeros(len(points), bool)
        trusted[idx] = True
        target = np.full_like(seat, np.nan)
        target[idx] = seat[idx]
        found = self._search_references(images, pixels, status, target, trusted)
        if not found.size:
            return
        sub_px, sub_st = pixels[:, found], status[:, found]
        X, _res = self._triangulate(sub_px, sub_st)  # drops views off by their residual
        pixels[:, found], status[:, found] = sub_px, sub_st
        ok = np.linalg.norm(X - seat[found], axis=1) < self.rigid_tol
        points[found[ok]] = X[ok]
        _reject(found[~ok], pixels, status, points)

    def _triangulate(self, pixels, status) -> tuple[np.ndarray, np.ndarray]:
        points, residuals = self.rig.triangulate(pixels)
        for _ in range(2):
            res = np.where(np.isfinite(residuals), residuals, -1.0)
            bad = res.max(axis=0) > self.max_residual_px
            if not bad.any():
                break
            worst = res.argmax(axis=0)
            for k in np.flatnonzero(bad):
                pixels[worst[k], k] = np.nan
                status[worst[k], k] = TrackStatus.REJECTED
            points, residuals = self.rig.triangulate(pixels)
        # In front of every camera that sees it.
        for v, cam in enumerate(self.rig.cameras):
            z = cam.to_camera(points)[:, 2]
            behind = np.isfinite(z) & (z <= 0.1)
            points[behind] = np.nan
        return points, residuals

    def _finish(self, images, pixels, status, pred3, reliable=None,
                started=None, guess=None) -> TrackFrame:
        C, N = status.shape
        points, residuals = self._triangulate(pixels, status)
        # Re-acquire lost views where the others (or the skeleton) place the point.
        if self.index > 0 or pred3 is not None:
            target = self._cluster_targets(points)
            # Trusted without an NCC peak: a part's rigid motion, and skeleton predictions the
            # caller marks reliable.
            trusted = np.isfinite(target[:, 0])
            if pred3 is not None:
                use = ~np.isfinite(target[:, 0]) & np.isfinite(pred3[:, 0])
                target[use] = pred3[use]
                if reliable is not None:
                    trusted |= use & reliable
            had3d = np.isfinite(points[:, 0])
            # Rough guesses where nothing better places a point: searched for over a longer
            # stretch of the epipolar line, and judged against that distance.
            rough = np.zeros(N, bool)
            tol = np.full(N, self.reacquire_m)
            if guess is not None:
                rough = ~np.isfinite(target[:, 0]) & np.isfinite(guess[:, 0])
                target[rough] = guess[rough]
                tol[rough] = GUESS_DEPTH_M
            # A point back in 3-D from views that coasted while it was lost (no 3-D position
            # last frame) must land within COASTED_REACH_M of where the skeleton or a guess
            # places it.
            if self._points is not None:
                new = np.zeros(N, bool) if started is None else np.isin(np.arange(N), started)
                coasted = np.flatnonzero(had3d & (self._point_age > 0) & ~new
                                         & np.isfinite(target[:, 0]))
                far = coasted[~(np.linalg.norm(points[coasted] - target[coasted], axis=1)
                                < COASTED_REACH_M)]
                _reject(far, pixels, status, points)
                had3d[far] = False
            # A view that alone follows a point (no 3-D position) is unverified: where the
            # part's motion, the skeleton or a guess places the point, the view's ray must pass
            # within the tolerance of that place, else the track slid onto the background or
            # a neighbour (a patch at the silhouette stuck on the static backdrop) and it
            # would keep the point from being searched for by its reference patches.
            self._drop_stray_views(pixels, status, target, tol, had3d)
            # Points never placed in 3-D and placed by nothing else (before the body estimate,
            # or only guessed after it): matched into the side views again, every few frames.
            matched = np.zeros(0, int)
            if self.index % MATCH_AGAIN_EVERY == 0:
                matched = self._match_again(images, pixels, status,
                                            rough | (~np.isfinite(target[:, 0]) & ~self._ever3d))
            found = self._search_references(images, pixels, status,
                                            np.where(rough[:, None], np.nan, target), trusted)
            changed = self._reacquire(images, pixels, status, points, target, rough)
            parts_found = (self._redetect_parts(images, pixels, status, pred3, had3d)
                           if pred3 is not None and self.redetect_px else np.zeros(0, int))
            if changed.size or found.size or parts_found.size or matched.size:
                points, residuals = self._triangulate(pixels, status)
                # A point found again from a prediction must land near it (but for those a
                # whole part's rigid shape vouches for).
                back = np.flatnonzero(~had3d & np.isfinite(points[:, 0]))
                # Trinocular matches nothing places: near their part's other points (with
                # fewer than two of those there is nothing to judge by: rejected).
                for k in matched[~np.isfinite(target[matched, 0])]:
                    mates = np.flatnonzero((self.parts == self.parts[k]) & had3d)
                    if mates.size >= 2:
                        target[k] = np.median(points[mates], axis=0)
                        tol[k] = PART_REACH_M
                back = back[~np.isin(back, parts_found)]
                far = back[~(np.linalg.norm(points[back] - target[back], axis=1)
                             < tol[back])]
                _reject(far, pixels, status, points)
                # A point lost everywhere that its reference patches found in one view alone
                # is not triangulated, so nothing above judged it: it stays lost (kept, that
                # view went on alone, unchecked: 07_01 seed 0's foot slid 150 px in the left
                # view over four frames and was then matched into the others 0.8 m off).
                alone = found[~np.isfinite(points[found, 0])]
                unverified = np.zeros_like(status, bool)
                unverified[:, alone] = status[:, alone] == TrackStatus.REACQUIRED
                pixels[unverified] = np.nan
                status[unverified] = TrackStatus.LOST
        # One body: a point far from the others' median is a mismatch (a person fits in a
        # sphere of ``body_radius`` around it).
        ok = np.isfinite(points[:, 0])
        if ok.sum() >= 6:
            far = ok & (np.linalg.norm(points - np.median(points[ok], axis=0), axis=1)
                        > self.body_radius)
            _reject(np.flatnonzero(far), pixels, status, points)
        # Rigid parts: each body part's points keep their shape (the paper's surfaces); a
        # point that strays from its part's rigid motion follows an occluder or slid.
        seat = np.full((N, 3), np.nan)
        off = self._rigid_outliers(points, seat)
        _reject(off, pixels, status, points)
        if self.reseat and off.size:
            self._reseat(images, pixels, status, points, off, seat)
        # Trajectory filters: velocity and acceleration limits, per-part velocity uniformity.
        if self._points is not None:
            dt = (self._point_age + 1) / self.fps
            vel = (points - self._points) / dt[:, None]
            speed = np.linalg.norm(vel, axis=1)
            reject = speed > self.max_speed
            acc = np.linalg.norm(vel - self._point_vel, axis=1) / dt
            reject |= np.isfinite(acc) & (acc > self.max_accel) & (self._point_age == 0)
            for part in self._rigid_parts:
                members = np.flatnonzero((self.parts == part) & np.isfinite(speed))
                if members.size >= 3:
                    med = np.median(vel[members], axis=0)
                    dev = np.linalg.norm(vel[members] - med, axis=1)
                    reject[members[dev > self.cluster_tolerance + 3 * np.median(dev)]] = True
            _reject(np.flatnonzero(reject), pixels, status, points)
        else:
            vel = np.full((N, 3), np.nan)
        # State for the next frame.
        prev = self._pixels
        moved = np.isfinite(pixels[..., 0]) & np.isfinite(prev[..., 0])
        self._velocity = np.where(moved[..., None], pixels - prev, self._velocity)
        seen = np.isfinite(pixels[..., 0])
        self._last = np.where(seen[..., None], pixels, self._last)
        self._lost_for = np.where(seen, 0, self._lost_for + 1)
        fresh = ((status == TrackStatus.REACQUIRED) & seen) | (seen & ~np.isfinite(prev[..., 0]))
        if self.index > 0:
            status[fresh] = TrackStatus.REACQUIRED  # a lost view found again (also by coasting)
            if started is not None:  # points picked in this frame: new, not found again
                status[:, started] = np.where(seen[:, started], TrackStatus.OK,
                                              status[:, started])
        reanchor = self._reanchor_next
        for v in range(C):
            idx = set(np.flatnonzero(fresh[v]).tolist()) | {k for k in reanchor.get(v, ())
                                                           if seen[v, k]}
            if self.index == 0:
                continue  # start() anchored them
            self._anchor(images, v, sorted(idx), pixels[v])
        self._reanchor_next = {}
        good = np.isfinite(points[:, 0])
        self._ever3d |= good
        if self._points is None:
            self._points = points.copy()
        else:
            upd = good & np.isfinite(self._points[:, 0])
            self._point_vel = np.where(upd[:, None], vel, np.where(good[:, None], np.nan,
                                                                   self._point_vel))
            self._points = np.where(good[:, None], points, self._points)
        self._point_age = np.where(good, 0, self._point_age + 1)
        self._images, self._pixels = images, pixels
        self._history.append(points.copy())
        del self._history[:-self.history_frames]
        return TrackFrame(self.index, pixels.copy(), points, residuals, status.copy())

    def _drop_stray_views(self, pixels, status, target, tol, had3d) -> None:
        """Points seen in one view only, without a 3-D position, whose ray in that view passes
        farther than ``tol`` (N,) from ``target`` (N, 3): that view rejected (in place)."""
        seen = np.isfinite(pixels[..., 0])
        alone = np.flatnonzero((seen.sum(axis=0) == 1) & ~had3d & np.isfinite(target[:, 0]))
        for v in range(len(self.rig)):
            ks = alone[seen[v, alone]]
            if not ks.size:
                continue
            cam = self.rig.cameras[v]
            off = np.linalg.norm(np.cross(target[ks] - cam.centre, cam.rays(pixels[v, ks])),
                                 axis=1)
            bad = ks[off > tol[ks]]
            pixels[v, bad] = np.nan
            status[v, bad] = TrackStatus.REJECTED

    def _check(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.ndim != 3 or images.shape[0] != len(self.rig):
            raise ValueError(f"images must have shape ({len(self.rig)}, H, W), got {images.shape}")
        return images
