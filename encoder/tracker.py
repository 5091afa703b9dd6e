"""The paper's spatio-temporal tracker: LSM in space (centre view against left and right) and in
time (frame i against i+1), accepted when both agree, then triangulation and trajectory filters.

Per frame i -> i+1, for every key point:

1. prediction: each view's position moved by its last image velocity;
2. temporal LSM in each view (template: frame i around the point; search: frame i+1);
3. spatial LSM in frame i+1, centre view as template, into left and right, started at the
   temporal results; a side view is accepted when spatial and temporal agree (``agree_px``),
   else retried once with a larger patch from a modified start, else marked lost in that view;
4. triangulation from the views that remain (at least two), dropping a view whose residual is
   too large;
5. filters: a velocity limit and the local uniformity of the velocity field within the point's
   body-part cluster (the paper's surfaces).

Lost points are re-acquired where a skeleton-based prediction (``predicted_points``) says they
are: by spatial LSM from the centre view, or by LSM from the last patch seen in that view.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np

from encoder.lsm import LsmStatus, lsm_match
from encoder.matching import fundamental_from_projections, match_three_views
from shared.camera import Rig

log = logging.getLogger(__name__)


class TrackStatus(enum.IntEnum):
    OK = 0
    LOST = 1  # LSM failed or the view is not usable
    REJECTED = 2  # spatial and temporal disagreed, or a trajectory filter rejected it
    REACQUIRED = 3  # found again where the skeleton predicted it


@dataclass(frozen=True)
class TrackFrame:
    """One frame of tracking: ``pixels`` (C, N, 2) NaN where lost, ``points`` (N, 3) NaN where
    fewer than two views remain, ``residuals`` (C, N) px, ``status`` (C, N) TrackStatus."""

    index: int
    pixels: np.ndarray
    points: np.ndarray
    residuals: np.ndarray
    status: np.ndarray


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
    prediction, refined to sub-pixel by a parabola; the prediction where no peak is found."""
    import cv2

    out = np.asarray(predicted, dtype=float).copy()
    H, W = search.shape
    th, tw = template.shape
    t32 = np.asarray(template, np.float32)
    s32 = np.asarray(search, np.float32)
    for k, ((tx, ty), (px, py)) in enumerate(zip(template_pts, predicted)):
        tx0, ty0 = round(tx) - half_size, round(ty) - half_size
        sx0, sy0 = round(px) - half_size - radius, round(py) - half_size - radius
        size = 2 * half_size + 1
        if (tx0 < 0 or ty0 < 0 or tx0 + size > tw or ty0 + size > th or sx0 < 0 or sy0 < 0 or
                sx0 + size + 2 * radius > W or sy0 + size + 2 * radius > H):
            continue
        patch = t32[ty0:ty0 + size, tx0:tx0 + size]
        area = s32[sy0:sy0 + size + 2 * radius, sx0:sx0 + size + 2 * radius]
        score = cv2.matchTemplate(area, patch, cv2.TM_CCOEFF_NORMED)
        iy, ix = np.unravel_index(np.argmax(score), score.shape)
        if score[iy, ix] < min_ncc:
            continue
        dx = dy = 0.0
        if 0 < ix < score.shape[1] - 1:
            a, b, c = score[iy, ix - 1], score[iy, ix], score[iy, ix + 1]
            dx = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
        if 0 < iy < score.shape[0] - 1:
            a, b, c = score[iy - 1, ix], score[iy, ix], score[iy + 1, ix]
            dy = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
        # Patch top-left at (sx0 + ix, sy0 + iy) matches the template's top-left (tx0, ty0).
        out[k] = (sx0 + ix + dx + (tx - tx0), sy0 + iy + dy + (ty - ty0))
    return out


class Tracker:
    """Tracks key points through a three-view sequence.

    Parameters
    ----------
    rig : Rig
        The calibrated cameras; ``rig.centre`` is the template view.
    keypoints : ndarray of shape (N, 2)
        Centre-view pixel positions of the key points in the first frame.
    parts : sequence of N str
        Body-part label of each point (its cluster for the velocity-field filter).
    fps : float
        Frame rate, for the velocity limits.
    """

    def __init__(self, rig: Rig, keypoints: np.ndarray, parts, *, fps: float = 25.0,
                 half_size: int = 7, agree_px: float = 0.6, epipolar_px: float = 1.5,
                 max_residual_px: float = 2.0, max_speed: float = 8.0,
                 cluster_tolerance: float = 1.5, search_radius: int = 12) -> None:
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.ndim != 2 or keypoints.shape[1] != 2:
            raise ValueError(f"keypoints must have shape (N, 2), got {keypoints.shape}")
        if len(parts) != len(keypoints):
            raise ValueError("parts must give one body part per key point")
        self.rig = rig
        self.keypoints = keypoints
        self.parts = np.asarray(parts)
        self.fps = fps
        self.half_size = half_size
        self.agree_px = agree_px
        self.epipolar_px = epipolar_px
        self.max_residual_px = max_residual_px
        self.max_speed = max_speed
        self.cluster_tolerance = cluster_tolerance
        self.search_radius = search_radius
        c = rig.centre
        self._sides = [v for v in range(len(rig)) if v != c]
        self._F = {v: fundamental_from_projections(rig.cameras[c].P, rig.cameras[v].P)
                   for v in self._sides}
        self._images: np.ndarray | None = None
        self._pixels: np.ndarray | None = None
        self._velocity: np.ndarray | None = None
        self._points: np.ndarray | None = None
        self._last_patch: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.index = -1

    # -- first frame ---------------------------------------------------------------------------
    def start(self, images: np.ndarray) -> TrackFrame:
        """Initial correspondences in the first frame: NCC along epipolar lines, checked against
        the third view, refined by LSM."""
        images = self._check(images)
        c = self.rig.centre
        left, right = self._sides[0], self._sides[1] if len(self._sides) > 1 else None
        if right is None:
            raise ValueError("rig: the tracker needs three cameras")
        cams = self.rig.cameras
        m = match_three_views(images[c], images[left], images[right], self.keypoints,
                              cams[c].P, cams[left].P, cams[right].P, half_size=self.half_size)
        C, N = len(self.rig), len(self.keypoints)
        pixels = np.full((C, N, 2), np.nan)
        pixels[c] = self.keypoints
        pixels[left] = m.left
        pixels[right] = m.right
        pixels[:, ~np.asarray(m.ok)] = np.nan
        pixels[c, ~np.asarray(m.ok)] = self.keypoints[~np.asarray(m.ok)]
        status = np.where(np.all(np.isfinite(pixels), axis=-1), TrackStatus.OK, TrackStatus.LOST)
        log.info("initial correspondences: %d of %d points in all three views",
                 int(np.asarray(m.ok).sum()), N)
        self.index = 0
        return self._finish(images, pixels, status)

    # -- every later frame ---------------------------------------------------------------------
    def step(self, images: np.ndarray, predicted_points: np.ndarray | None = None) -> TrackFrame:
        """Track from the previous frame into ``images`` (C, H, W)."""
        if self._images is None:
            raise RuntimeError("Tracker.step called before Tracker.start")
        images = self._check(images)
        prev_img, prev_px = self._images, self._pixels
        C, N = prev_px.shape[:2]
        c = self.rig.centre
        hs = self.half_size
        pixels = np.full((C, N, 2), np.nan)
        status = np.full((C, N), TrackStatus.LOST, dtype=int)
        temporal = np.full((C, N, 2), np.nan)
        # 1-2: prediction and temporal LSM per view.
        for v in range(C):
            ok = np.all(np.isfinite(prev_px[v]), axis=-1)
            if not ok.any():
                continue
            pred = prev_px[v] + np.nan_to_num(self._velocity[v])
            # Coarse start by NCC around the prediction (LSM's pull-in range is a few pixels).
            start = ncc_search(prev_img[v], images[v], prev_px[v][ok], pred[ok], half_size=hs,
                               radius=self.search_radius)
            res = lsm_match(prev_img[v], images[v], prev_px[v][ok], start, half_size=hs,
                            max_shift=3 * hs)
            good = res.status == LsmStatus.CONVERGED
            idx = np.flatnonzero(ok)[good]
            temporal[v, idx] = res.points[good]
        # 3: spatial LSM in the new frame, centre as template, compared with the temporal result.
        cen_ok = np.all(np.isfinite(temporal[c]), axis=-1)
        pixels[c, cen_ok] = temporal[c, cen_ok]
        status[c, cen_ok] = TrackStatus.OK
        for v in self._sides:
            both = cen_ok & np.all(np.isfinite(temporal[v]), axis=-1)
            if both.any():
                spatial = self._spatial(images, v, temporal[c, both], temporal[v, both], hs)
                agree = np.linalg.norm(spatial - temporal[v, both], axis=1) < self.agree_px
                idx = np.flatnonzero(both)
                pixels[v, idx[agree]] = spatial[agree]
                status[v, idx[agree]] = TrackStatus.OK
                # Retry the disagreeing ones with a larger patch from the previous side position
                # moved by the centre view's motion.
                retry = idx[~agree]
                if retry.size:
                    start = np.where(np.all(np.isfinite(prev_px[v, retry]), axis=-1)[:, None],
                                     prev_px[v, retry] + (temporal[c, retry] - prev_px[c, retry]),
                                     temporal[v, retry])
                    start = np.where(np.isfinite(start), start, temporal[v, retry])
                    sp2 = self._spatial(images, v, temporal[c, retry], start, hs + 3)
                    agree2 = np.all(np.isfinite(sp2), axis=-1) & (
                        np.linalg.norm(sp2 - temporal[v, retry], axis=1) < 2 * self.agree_px)
                    pixels[v, retry[agree2]] = sp2[agree2]
                    status[v, retry[agree2]] = TrackStatus.OK
                    status[v, retry[~agree2]] = TrackStatus.REJECTED
            # A side view seen while the centre is lost keeps its temporal result.
            side_only = ~cen_ok & np.all(np.isfinite(temporal[v]), axis=-1)
            pixels[v, side_only] = temporal[v, side_only]
            status[v, side_only] = TrackStatus.OK
        # Re-acquisition of lost views where the skeleton predicts the point.
        if predicted_points is not None:
            self._reacquire(images, pixels, status, np.asarray(predicted_points, float))
        self.index += 1
        return self._finish(images, pixels, status)

    def _spatial(self, images, v, centre_px, start_px, hs) -> np.ndarray:
        """Spatial LSM centre -> view v; NaN where it fails or leaves the epipolar band."""
        c = self.rig.centre
        res = lsm_match(images[c], images[v], centre_px, start_px, half_size=hs,
                        max_shift=3 * hs)
        out = np.where((res.status == LsmStatus.CONVERGED)[:, None], res.points, np.nan)
        ok = np.all(np.isfinite(out), axis=-1)
        if ok.any():
            d = _epipolar_distance(self._F[v], centre_px[ok], out[ok])
            bad = np.flatnonzero(ok)[d > self.epipolar_px]
            out[bad] = np.nan
        return out

    def _reacquire(self, images, pixels, status, predicted) -> None:
        c = self.rig.centre
        _C, _N = status.shape
        lost = ~np.all(np.isfinite(pixels), axis=-1) & np.all(np.isfinite(predicted), axis=-1)
        if not lost.any():
            return
        proj = self.rig.project(predicted)  # (C, N, 2)
        # Centre view first: LSM from the last patch seen there.
        for v in [c] + self._sides:
            for k in np.flatnonzero(lost[v]):
                found = None
                if v != c and np.all(np.isfinite(pixels[c, k])):
                    found = self._spatial(images, v, pixels[c, k][None], proj[v, k][None],
                                          self.half_size)[0]
                elif (v, k) in self._last_patch:
                    patch, at = self._last_patch[(v, k)]
                    try:
                        res = lsm_match(patch, images[v], at[None], proj[v, k][None],
                                        half_size=self.half_size, max_shift=2 * self.half_size)
                    except ValueError:
                        continue
                    if res.status[0] == LsmStatus.CONVERGED:
                        found = res.points[0]
                if found is not None and np.all(np.isfinite(found)):
                    pixels[v, k] = found
                    status[v, k] = TrackStatus.REACQUIRED

    def _finish(self, images, pixels, status) -> TrackFrame:
        _C, _N = status.shape
        points, residuals = self.rig.triangulate(pixels)
        # Drop the worst view where the reprojection residual is too large, and re-triangulate.
        bad = np.nanmax(np.where(np.isfinite(residuals), residuals, -1), axis=0) > self.max_residual_px
        if bad.any():
            worst = np.nanargmax(np.where(np.isfinite(residuals), residuals, -1), axis=0)
            for k in np.flatnonzero(bad):
                pixels[worst[k], k] = np.nan
                status[worst[k], k] = TrackStatus.REJECTED
            points, residuals = self.rig.triangulate(pixels)
        # Trajectory filters: velocity limit and per-part uniformity of the velocity field.
        if self._points is not None:
            vel = (points - self._points) * self.fps
            speed = np.linalg.norm(vel, axis=1)
            reject = speed > self.max_speed
            for part in np.unique(self.parts):
                members = np.flatnonzero((self.parts == part) & np.isfinite(speed))
                if members.size >= 3:
                    med = np.median(vel[members], axis=0)
                    dev = np.linalg.norm(vel[members] - med, axis=1)
                    reject[members[dev > self.cluster_tolerance + 3 * np.median(dev)]] = True
            if reject.any():
                points[reject] = np.nan
                status[:, reject] = np.where(status[:, reject] == TrackStatus.LOST,
                                             TrackStatus.LOST, TrackStatus.REJECTED)
                pixels[:, reject] = np.nan
        prev = self._pixels
        self._velocity = (np.zeros_like(pixels) if prev is None
                          else np.where(np.isfinite(pixels - prev), pixels - prev, 0.0))
        self._images, self._pixels = images, pixels
        self._points = np.where(np.isfinite(points), points,
                                self._points if self._points is not None else np.nan)
        self._remember_patches(images, pixels)
        return TrackFrame(self.index, pixels.copy(), points, residuals, status.copy())

    def _remember_patches(self, images, pixels) -> None:
        r = 3 * self.half_size
        H, W = images.shape[1:]
        C, _N = pixels.shape[:2]
        for v in range(C):
            for k in np.flatnonzero(np.all(np.isfinite(pixels[v]), axis=-1)):
                x, y = pixels[v, k]
                x0, y0 = int(x) - r, int(y) - r
                if x0 < 0 or y0 < 0 or x0 + 2 * r + 1 > W or y0 + 2 * r + 1 > H:
                    continue
                patch = images[v, y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1].copy()
                self._last_patch[(v, k)] = (patch, np.array([x - x0, y - y0]))

    def _check(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.ndim != 3 or images.shape[0] != len(self.rig):
            raise ValueError(f"images must have shape ({len(self.rig)}, H, W), got {images.shape}")
        return images
