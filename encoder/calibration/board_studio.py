"""The synthetic calibration studio: a board held in front of the studio rig, with known truth.

The rig is the person studio's (:func:`encoder.studio.make_rig`), optionally with lens
distortion; a chessboard or ChArUco board (its printable image as the texture of a rectangle
placed exactly by :meth:`Board.image_extent`) is rendered unlit with pyrender/OSMesa in front of
the studio's floor and wall, in seeded random poses chosen for a good calibration: most poses
show the whole board to all three cameras, tilted up to about 50 degrees, 1.5-3.5 m away, spread
so the corners cover the images up to their borders; a few poses show it whole to only one or
two cameras. The truth is the rig, the board poses and every corner's projection.

Rendering is supersampled (``supersample`` x the image size, averaged down). Distortion is
rendered by warping a pinhole render of a larger canvas with ``cv2.remap``: every output pixel
takes the pinhole image at its undistorted position (Newton iterations, converged to < 1e-4 px),
so a world point appears at exactly :meth:`shared.camera.Camera.project` of it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Self

import cv2
import numpy as np

from encoder.calibration.boards import Board, make_board
from shared.camera import Camera, Rig
from shared.errors import ConfigError

log = logging.getLogger(__name__)

#: Default board sizes (cols, rows, square in metres): ChArUco squares, chessboard inner corners.
CHARUCO_SIZE = (7, 5, 0.10)
CHESSBOARD_SIZE = (9, 6, 0.08)
#: Board texture resolution (texels per square side; a power of two keeps mipmaps aligned).
TEXTURE_PIXELS_PER_SQUARE = 128
#: Board texture grey levels of black and white (a printed board, not a perfect one).
BLACK, WHITE = 25, 230
#: Largest angle between the board normal and the view ray of a camera meant to see it (deg).
MAX_OBLIQUITY = 65.0
#: Corners count as visible this far (px) inside the image border.
EDGE_MARGIN = 3.0
#: Fewest pixels between neighbouring corners in a camera meant to see the whole board (smaller
#: ChArUco markers stop decoding).
MIN_SQUARE_PX = 14.0
#: A partial pose hides at least 1 - PARTIAL_SHARE of the corners from some camera.
PARTIAL_SHARE = 0.75
#: Image coverage is counted in this many cells (across, down) per camera.
GRID_CELLS = (8, 6)
#: Candidates drawn per pose, the best of which (image coverage) is kept.
CANDIDATES = 24


@dataclass(frozen=True)
class BoardStudioConfig:
    """Everything that determines a board sequence.

    ``board``, ``cols``, ``rows``, ``square`` (metres), ``marker``, ``dictionary``: the board
    as for :func:`~encoder.calibration.boards.make_board` (chessboard: inner corners; ChArUco:
    squares); ``board="chessboard"`` with the ChArUco default size (7, 5, 0.10) means the
    9 x 6 inner-corner chessboard of 0.08 m squares. ``poses`` frames, ``partial`` of them (default
    ``poses // 6``) whole in only one or two cameras. ``distortion`` (k1, k2, p1, p2, k3) is
    rendered into all cameras. ``width`` ... ``camera_height`` as
    :class:`encoder.studio.StudioConfig`. ``min_distance``/``max_distance``: board depth in
    metres from the centre camera; ``max_tilt``: tilt range in degrees about each board axis.
    """

    board: str = "charuco"
    cols: int = 7
    rows: int = 5
    square: float = 0.10
    marker: float | None = None
    dictionary: str = "DICT_4X4_50"
    poses: int = 48
    partial: int | None = None
    seed: int = 0
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    width: int = 640
    height: int = 480
    focal: float = 760.0
    baseline: float = 0.4
    distance: float = 4.0
    camera_height: float = 1.0
    supersample: int = 2
    min_distance: float = 1.5
    max_distance: float = 3.5
    max_tilt: float = 50.0
    background: bool = True

    def __post_init__(self) -> None:
        if self.board == "chessboard" and (self.cols, self.rows, self.square) == CHARUCO_SIZE:
            # The ChArUco defaults as chessboard inner corners would be a 180-degree symmetric
            # board (useless for a rig): take the usual asymmetric chessboard instead.
            for name, value in zip(("cols", "rows", "square"), CHESSBOARD_SIZE):
                object.__setattr__(self, name, value)
        dist = tuple(float(v) for v in self.distortion)
        if len(dist) == 4:
            dist += (0.0,)
        if len(dist) != 5 or not all(np.isfinite(dist)):
            raise ConfigError(f"distortion must be 5 numbers (k1, k2, p1, p2, k3), got "
                              f"{self.distortion!r}")
        object.__setattr__(self, "distortion", dist)
        for name in ("poses", "width", "height", "supersample"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if self.supersample > 4:
            raise ConfigError(f"supersample must be 1..4, got {self.supersample}")
        for name in ("focal", "baseline", "distance", "min_distance", "max_tilt"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self.max_distance > self.min_distance:
            raise ConfigError(f"max_distance ({self.max_distance}) must exceed min_distance "
                              f"({self.min_distance})")
        if not self.max_tilt < 80:
            raise ConfigError(f"max_tilt must be below 80 degrees, got {self.max_tilt}")
        if self.partial is not None and not 0 <= self.partial <= self.poses:
            raise ConfigError(f"partial must be 0..poses ({self.poses}), got {self.partial}")
        self.make_board()  # validates the board

    @property
    def n_partial(self) -> int:
        return self.poses // 6 if self.partial is None else int(self.partial)

    def make_board(self) -> Board:
        if self.board == "charuco":
            return make_board("charuco", self.cols, self.rows, self.square, marker=self.marker,
                              dictionary=self.dictionary)
        return make_board(self.board, self.cols, self.rows, self.square, marker=self.marker)

    def make_rig(self) -> Rig:
        """The studio rig (:func:`encoder.studio.make_rig`) with ``distortion`` in every camera."""
        from encoder.studio import StudioConfig, make_rig

        rig = make_rig(StudioConfig(width=self.width, height=self.height, focal=self.focal,
                                    baseline=self.baseline, distance=self.distance,
                                    camera_height=self.camera_height))
        dist = np.asarray(self.distortion, dtype=float)
        cams = tuple(Camera(c.name, c.K, dist, c.R, c.t, c.size) for c in rig.cameras)
        return Rig(cams, rig.centre, {"source": "bapcast board studio"})


@dataclass
class BoardSequence:
    """A rendered board sequence and its truth.

    images : (T, C, H, W) uint8 grey, views in rig order (left, centre, right)
    board_poses : (T, 4, 4) board-to-world transforms (board frame as in ``boards``, metres)
    corners : (T, C, N, 2) true projections of every board corner, with distortion
    visible : (T, C, N) bool: in front of and facing the camera, inside the image by a margin
    all_views : (T,) bool: every camera sees the whole board (inside its image with the
        margin, not too oblique, squares not too small: see :func:`sample_board_poses`)
    tilts : (T, 2) degrees: the board's tilt about its x and y axes seen from the centre
        camera (angle of the view direction from the board normal, per axis)
    """

    config: BoardStudioConfig
    board: Board
    rig: Rig
    images: np.ndarray
    board_poses: np.ndarray
    corners: np.ndarray
    visible: np.ndarray
    all_views: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    tilts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


# -- poses -----------------------------------------------------------------------------------

def _rot(axis: int, deg) -> np.ndarray:
    """Rotations (..., 3, 3) by ``deg`` (...) degrees about axis 0 (x), 1 (y) or 2 (z)."""
    a = np.radians(np.asarray(deg, dtype=float))
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.broadcast_to(np.eye(3), a.shape + (3, 3)).copy()
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def _fold_radius(dist: np.ndarray) -> float:
    """Normalised radius beyond which the radial distortion stops increasing (inf if never)."""
    k1, k2, _, _, k3 = dist
    r = np.linspace(0.0, 3.0, 3001)
    r2 = r * r
    deriv = 1 + 3 * k1 * r2 + 5 * k2 * r2 ** 2 + 7 * k3 * r2 ** 3
    bad = np.flatnonzero(deriv <= 0.05)
    return float(r[bad[0]]) if len(bad) else np.inf


def _outline(board: Board, n: int = 9) -> np.ndarray:
    """Points (4n, 3) along the edges of the board's image extent (board frame)."""
    x0, y0, x1, y1 = board.image_extent(pixels_per_square=TEXTURE_PIXELS_PER_SQUARE)
    t = np.linspace(0, 1, n, endpoint=False)
    xs, ys = x0 + (x1 - x0) * t, y0 + (y1 - y0) * t
    pts = np.concatenate([np.stack([xs, np.full(n, y0)], 1), np.stack([np.full(n, x1), ys], 1),
                          np.stack([xs[::-1] + (x1 - x0) / n, np.full(n, y1)], 1),
                          np.stack([np.full(n, x0), ys[::-1] + (y1 - y0) / n], 1)])
    return np.hstack([pts, np.zeros((len(pts), 1))])


def _view_angles(cam: Camera, R: np.ndarray, centre_w: np.ndarray) -> np.ndarray:
    """(..., 3) degrees: obliquity, tilt about board x, tilt about board y of boards with
    rotations ``R`` (..., 3, 3) and centres ``centre_w`` (..., 3) seen by ``cam``; obliquity is
    the angle between the board's front normal and the ray to the camera (> 90: its back)."""
    d = np.einsum("...ji,...j->...i", R, cam.centre - centre_w)  # towards the camera, board frame
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.degrees(np.stack([np.arccos(np.clip(-d[..., 2], -1, 1)),
                                np.arctan2(d[..., 1], -d[..., 2]),
                                np.arctan2(d[..., 0], -d[..., 2])], axis=-1))


def _in_image(cam: Camera, points_w: np.ndarray, fold: float, margin: float) -> np.ndarray:
    """Per point (...): in front, within the undistorted fold radius and inside the image by
    ``margin`` px."""
    pc = cam.to_camera(points_w)
    z = pc[..., 2]
    ok = z > 0.05
    xy = pc[..., :2] / np.where(ok, z, 1.0)[..., None]
    ok &= np.hypot(xy[..., 0], xy[..., 1]) < fold
    uv = cam.project(points_w)
    w, h = cam.size
    ok &= (uv[..., 0] >= margin) & (uv[..., 0] <= w - 1 - margin)
    ok &= (uv[..., 1] >= margin) & (uv[..., 1] <= h - 1 - margin)
    return ok


def sample_board_poses(cfg: BoardStudioConfig, rig: Rig | None = None,
                       board: Board | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seeded board poses (T, 4, 4) board-to-world and whether each is whole in all cameras (T,).

    A camera sees a pose "whole" when the board with its margin is inside its image, at most
    :data:`MAX_OBLIQUITY` off the board normal, with neighbouring corners at least
    :data:`MIN_SQUARE_PX` apart. Kinds of pose: "all" (whole in every camera), every third of
    them "steep" (tilted more than 30 degrees about both board axes, seen from the centre
    camera), and ``cfg.n_partial`` "partial" poses (whole in one or two cameras, some other
    camera seeing at most :data:`PARTIAL_SHARE` of the corners), spread through the sequence.
    No camera ever sees the board's back.

    Image coverage is counted in :data:`GRID_CELLS` cells per camera. Per pose the least covered
    cell (of any camera) is the target: up to :data:`CANDIDATES` random poses (depth, tilts,
    in-plane rotation) of the pose's kind that put an outer corner of the board into that cell
    are drawn, and the one adding most coverage (rarely covered cells weigh more) is kept; a
    cell that cannot be reached is given up. Partial poses are placed close to the cameras, at
    the outer border of an end camera, where the other cameras see the board cut.
    """
    rig = cfg.make_rig() if rig is None else rig
    board = cfg.make_board() if board is None else board
    rng = np.random.default_rng(cfg.seed)
    T, C = cfg.poses, len(rig)
    n_partial = cfg.n_partial
    partial_at = set(np.round(np.linspace(0, T - 1, n_partial + 2)[1:-1]).astype(int)
                     if n_partial else [])
    if n_partial and len(partial_at) < n_partial:
        partial_at = set(range(T - n_partial, T))
    kinds, n_all = [], 0
    for i in range(T):
        if i in partial_at:
            kinds.append("partial")
        else:
            kinds.append("steep" if n_all % 3 == 1 else "all")
            n_all += 1
    ref = rig.cameras[rig.centre]
    folds = [_fold_radius(cam.dist) for cam in rig.cameras]
    outline = _outline(board)
    corners_b = board.object_points
    xy = corners_b[:, :2]
    extremes = np.unique([np.argmin(xy.sum(1)), np.argmax(xy.sum(1)),
                          np.argmin(xy[:, 0] - xy[:, 1]), np.argmax(xy[:, 0] - xy[:, 1])])
    x0, y0, x1, y1 = board.image_extent(pixels_per_square=TEXTURE_PIXELS_PER_SQUARE)
    centre_b = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    gx, gy = GRID_CELLS
    w, h = ref.size
    coverage = np.zeros((C, gy, gx))
    given_up = np.zeros((C, gy, gx), bool)
    poses = np.zeros((T, 4, 4))
    whole = np.zeros(T, bool)
    batch = 256
    # Per camera: are the other cameras to its right (+) or left (-) in its image?
    towards = np.array([np.mean([(cam.R @ (o.centre - cam.centre))[0] for o in rig.cameras
                                 if o is not cam]) for cam in rig.cameras])
    order = np.argsort([(ref.R @ cam.centre)[0] for cam in rig.cameras])
    sides, n_side = [int(order[0]), int(order[-1])], 0
    for i, kind in enumerate(kinds):
        if kind == "partial":
            # Near the outer border of an end camera, close: the others see it cut.
            s = sides[n_side % len(sides)]
            n_side += 1
            target = (s, int(rng.integers(0, gy)), 0 if towards[s] > 0 else gx - 1)
        else:
            cov = coverage + given_up * 1e6 + 0.1 * rng.random(coverage.shape)
            target = np.unravel_index(np.argmin(cov), cov.shape)
        chosen: list[tuple[np.ndarray, np.ndarray]] = []  # (pose, full per camera)
        for attempt in range(200):
            if target is not None and kind != "partial" and attempt == 6 and not chosen:
                given_up[target] = True  # unreachable by this kind of pose: draw freely
                target = None
            chosen += _candidates(cfg, rig, board, kind, target, batch, rng,
                                  corners_b[extremes], centre_b, outline, folds)
            if len(chosen) >= CANDIDATES or (attempt >= 7 and chosen):
                break
        if not chosen:
            raise ConfigError(f"cannot place the {board.kind} board ({kind} pose {i}): board "
                              "too large for the images or the distances")
        best, best_score, best_cells = None, -1.0, []
        for pose, full in chosen[:CANDIDATES]:
            pts_w = corners_b @ pose[:3, :3].T + pose[:3, 3]
            score, cells = 0.0, []
            for c in np.flatnonzero(full):
                uv = rig.cameras[c].project(pts_w)
                cx = np.clip((uv[:, 0] / w * gx).astype(int), 0, gx - 1)
                cy = np.clip((uv[:, 1] / h * gy).astype(int), 0, gy - 1)
                cell = np.unique(cy * gx + cx)
                score += np.sum(1.0 / (1.0 + coverage[c].ravel()[cell]))
                cells.append((c, cell))
            if score > best_score:
                best, best_score, best_cells, best_full = pose, score, cells, full
        poses[i] = best
        whole[i] = best_full.all()
        for c, cell in best_cells:
            coverage[c].ravel()[cell] += 1
    return poses, whole


def _candidates(cfg: BoardStudioConfig, rig: Rig, board: Board, kind: str, target, n: int,
                rng: np.random.Generator, anchors_b: np.ndarray, centre_b: np.ndarray,
                outline: np.ndarray, folds: list[float]
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``n`` random board poses of ``kind``, as (pose (4, 4), whole-in-camera (C,))."""
    ref = rig.cameras[rig.centre]
    w, h = ref.size
    corners_b = board.object_points
    far = cfg.max_distance if kind != "partial" else \
        cfg.min_distance + 0.4 * (cfg.max_distance - cfg.min_distance)
    depth = rng.uniform(cfg.min_distance, far, n)
    if kind == "steep":
        lo = min(32.0, cfg.max_tilt * 0.8)
        hi = max(lo + 1.0, min(45.0, cfg.max_tilt))
        tilt = rng.uniform(lo, hi, (n, 2)) * rng.choice([-1.0, 1.0], (n, 2))
    else:
        tilt = rng.uniform(-cfg.max_tilt, cfg.max_tilt, (n, 2))
    roll = rng.uniform(-180.0, 180.0, n)
    # Facing the centre camera, rotated in plane, then tilted about the board's own axes.
    R = ref.R.T @ _rot(2, roll) @ _rot(0, tilt[:, 0]) @ _rot(1, tilt[:, 1])
    if target is not None:
        # An outer corner of the board at a random pixel of the target cell.
        c_t, cy_t, cx_t = target
        cam = rig.cameras[c_t]
        gx, gy = GRID_CELLS
        uv = np.stack([(cx_t + rng.random(n)) * w / gx - 0.5,
                       (cy_t + rng.random(n)) * h / gy - 0.5], 1)
        anchor_b = anchors_b[rng.integers(0, len(anchors_b), n)]
    else:
        cam = ref
        uv = np.stack([rng.uniform(0, w, n), rng.uniform(0, h, n)], 1)
        anchor_b = np.broadcast_to(centre_b, (n, 3))
    pin = cam.undistort_points(uv) if target is not None else uv
    rays = np.hstack([pin, np.ones((n, 1))]) @ np.linalg.inv(cam.K).T
    anchor_w = cam.centre + (depth[:, None] * rays) @ cam.R
    t = anchor_w - np.einsum("nij,nj->ni", R, anchor_b)
    centre_w = R @ centre_b + t
    z = ref.to_camera(centre_w)[:, 2]
    ok = (z >= cfg.min_distance - 0.2) & (z <= cfg.max_distance + 0.2)
    out_w = np.einsum("nij,mj->nmi", R, outline) + t[:, None]
    ok &= out_w[..., 1].min(1) >= 0.03  # above the floor
    oblique = np.stack([_view_angles(c, R, centre_w)[:, 0] for c in rig.cameras], 1)
    ok &= np.all(oblique <= 85.0, 1)  # no camera sees the board's back
    full = np.stack([_in_image(c, out_w, f, 1.0).all(1) for c, f in zip(rig.cameras, folds)],
                    1)
    full &= oblique <= MAX_OBLIQUITY
    corners_w = np.einsum("nij,mj->nmi", R, corners_b) + t[:, None]
    rows, cols = board.grid
    for c, cam in enumerate(rig.cameras):
        uv = cam.project(corners_w).reshape(n, rows, cols, 2)
        spacing = np.minimum(np.linalg.norm(np.diff(uv, axis=1), axis=-1).min((1, 2)),
                             np.linalg.norm(np.diff(uv, axis=2), axis=-1).min((1, 2)))
        full[:, c] &= spacing >= MIN_SQUARE_PX
    n_full = full.sum(1)
    if kind == "partial":
        seen = np.stack([_in_image(c, corners_w, f, EDGE_MARGIN).mean(1)
                         for c, f in zip(rig.cameras, folds)], 1)
        ok &= (n_full >= 1) & (n_full < len(rig))
        ok &= np.any(~full & (seen <= PARTIAL_SHARE), axis=1)
    else:
        ok &= n_full == len(rig)
    if kind == "steep":
        angles = _view_angles(ref, R, centre_w)
        ok &= (np.abs(angles[:, 1]) > 31) & (np.abs(angles[:, 2]) > 31)
    out = []
    for k in np.flatnonzero(ok):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R[k], t[k]
        out.append((pose, full[k]))
    return out


# -- rendering -------------------------------------------------------------------------------

def _undistort_pixels(cam: Camera, uv: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Pinhole pixels (N, 2) that ``cam`` distorts onto ``uv`` (N, 2), and whether each
    converged (re-distorted within 1e-4 px). Newton iterations from OpenCV's estimate."""
    K, dist = cam.K, cam.dist
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K, dist,
                             criteria=crit).reshape(-1, 2)
    ty = (uv[:, 1] - cy) / fy
    target = np.stack([(uv[:, 0] - cx - skew * ty) / fx, ty], 1)
    k1, k2, p1, p2, k3 = dist
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    for _ in range(8):
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        drad = k1 + 2 * k2 * r2 + 3 * k3 * r2 ** 2  # d rad / d r2
        fxv = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - target[:, 0]
        fyv = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - target[:, 1]
        a = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        c = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        d = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x = x - (d * fxv - b * fyv) / det
        y = y - (a * fyv - c * fxv) / det
        if max(np.abs(fxv).max() * fx, np.abs(fyv).max() * fy) < tol:
            break
    pinhole = np.stack([fx * x + skew * y + cx, fy * y + cy], 1)
    back = Camera(cam.name, K, dist, np.eye(3), np.zeros(3), cam.size).project(
        np.stack([x, y, np.ones_like(x)], 1))
    ok = np.all(np.isfinite(back), 1) & (np.linalg.norm(back - uv, axis=1) < 1e-4)
    ok &= np.hypot(x, y) < _fold_radius(dist)
    return pinhole, ok


class _ViewRenderer:
    """Renders the board in a scene for cameras that share K, distortion and size."""

    def __init__(self, cam: Camera, texture: np.ndarray,
                 extent: tuple[float, float, float, float], supersample: int,
                 background: tuple[np.ndarray, np.ndarray] | None) -> None:
        from shared.render import Renderer

        S = supersample
        w, h = cam.size
        self.S, self.size = S, (w, h)
        K = cam.K.copy()
        self.maps = None
        ox = oy = 0
        cw, ch = w, h
        if cam.has_distortion:
            # Every supersampled output pixel's position in low-resolution pixels, undistorted.
            jj, ii = np.mgrid[0:h * S, 0:w * S]
            uv = np.stack([(ii.ravel() + 0.5) / S - 0.5, (jj.ravel() + 0.5) / S - 0.5], 1)
            pin, ok = _undistort_pixels(cam, uv)
            bad = int((~ok).sum())
            if bad:
                log.warning("distortion: %d output pixels have no undistorted position", bad)
            lo = np.floor(pin[ok].min(0)) - 3
            hi = np.ceil(pin[ok].max(0)) + 3
            ox, oy = int(-lo[0]), int(-lo[1])
            cw, ch = int(hi[0]) + ox + 1, int(hi[1]) + oy + 1
            mx = S * (pin[:, 0] + ox + 0.5) - 0.5
            my = S * (pin[:, 1] + oy + 0.5) - 0.5
            mx[~ok], my[~ok] = -10.0, -10.0
            self.maps = (mx.reshape(h * S, w * S).astype(np.float32),
                         my.reshape(h * S, w * S).astype(np.float32))
        K[0, 0] *= S
        K[1, 1] *= S
        K[0, 2] = S * (K[0, 2] + ox + 0.5) - 0.5
        K[1, 2] = S * (K[1, 2] + oy + 0.5) - 0.5
        self.K = K
        self.canvas = (cw * S, ch * S)
        self.renderer = Renderer(*self.canvas, background_textures=background)
        self.renderer.set_plane("board", texture, extent)

    def render(self, cam: Camera, pose: np.ndarray) -> np.ndarray:
        from shared.render import to_grey

        self.renderer.set_plane("board", pose=pose)
        canvas_cam = Camera(cam.name, self.K, np.zeros(5), cam.R, cam.t, self.canvas)
        colour, _ = self.renderer.render(canvas_cam, depth=False, flat=True)
        grey = to_grey(colour)
        if self.maps is not None:
            grey = cv2.remap(grey, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)
        if self.S > 1:
            grey = cv2.resize(grey, self.size, interpolation=cv2.INTER_AREA)
        return grey

    def close(self) -> None:
        self.renderer.close()


def board_truth(rig: Rig, board: Board, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True corner projections (T, C, N, 2) and visibility (T, C, N) of board poses (T, 4, 4)."""
    T, C, N = len(poses), len(rig), board.n_corners
    corners = np.zeros((T, C, N, 2))
    visible = np.zeros((T, C, N), bool)
    x0, y0, x1, y1 = board.image_extent(pixels_per_square=TEXTURE_PIXELS_PER_SQUARE)
    centre_b = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    for i, pose in enumerate(poses):
        pts = board.object_points @ pose[:3, :3].T + pose[:3, 3]
        centre_w = pose[:3, :3] @ centre_b + pose[:3, 3]
        for c, cam in enumerate(rig.cameras):
            corners[i, c] = cam.project(pts)
            facing = _view_angles(cam, pose[:3, :3], centre_w)[0] < 90
            visible[i, c] = facing & _in_image(cam, pts, _fold_radius(cam.dist), EDGE_MARGIN)
    return corners, visible


class BoardRenderer:
    """Renders a board in any pose for any cameras (with their distortion), unlit, in front of
    the studio's floor and wall (``background``) or black; a context manager.

    Each rendered grey image (H, W) uint8 shows a board point at exactly
    ``camera.project(point)``. ``supersample``: render at that many times the image size and
    average down (anti-aliasing).
    """

    def __init__(self, board: Board, *, supersample: int = 2, background: bool = True,
                 seed: int = 0) -> None:
        if isinstance(supersample, bool) or int(supersample) != supersample \
                or not 1 <= supersample <= 4:
            raise ConfigError(f"supersample must be 1..4, got {supersample!r}")
        self.board = board
        self.supersample = int(supersample)
        img = board.image(TEXTURE_PIXELS_PER_SQUARE)
        self.texture = (BLACK + img.astype(np.float64) * ((WHITE - BLACK) / 255.0)).round() \
            .astype(np.uint8)
        self.extent = board.image_extent(pixels_per_square=TEXTURE_PIXELS_PER_SQUARE)
        self.background = None
        if background:
            from shared.body import noise_texture

            self.background = (noise_texture(512, seed=seed + 2, scales=(2.0, 5.0, 14.0),
                                             contrast=0.6),
                               noise_texture(512, seed=seed + 3, scales=(3.0, 8.0, 20.0),
                                             contrast=0.5))
        self._views: dict[tuple, _ViewRenderer] = {}

    def render(self, camera: Camera, pose: np.ndarray) -> np.ndarray:
        """Grey image (H, W) uint8 of the board with board-to-world ``pose`` (4, 4)."""
        key = (camera.K.tobytes(), camera.dist.tobytes(), tuple(camera.size))
        view = self._views.get(key)
        if view is None:
            view = self._views[key] = _ViewRenderer(camera, self.texture, self.extent,
                                                    self.supersample, self.background)
        return view.render(camera, np.asarray(pose, dtype=float))

    def close(self) -> None:
        for view in self._views.values():
            view.close()
        self._views.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render_board_sequence(cfg: BoardStudioConfig = BoardStudioConfig(),
                          progress: Callable[[int, int], None] | None = None) -> BoardSequence:
    """Render a board sequence and its truth; ``progress(done, total)`` is called per pose."""
    rig = cfg.make_rig()
    board = cfg.make_board()
    poses, whole = sample_board_poses(cfg, rig, board)
    corners, visible = board_truth(rig, board, poses)
    T, C = len(poses), len(rig)
    images = np.zeros((T, C, cfg.height, cfg.width), np.uint8)
    x0, y0, x1, y1 = board.image_extent(pixels_per_square=TEXTURE_PIXELS_PER_SQUARE)
    centre_b = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    tilts = _view_angles(rig.cameras[rig.centre], poses[:, :3, :3],
                         poses[:, :3, :3] @ centre_b + poses[:, :3, 3])[:, 1:]
    with BoardRenderer(board, supersample=cfg.supersample, background=cfg.background,
                       seed=cfg.seed) as renderer:
        for i, pose in enumerate(poses):
            for c, cam in enumerate(rig.cameras):
                images[i, c] = renderer.render(cam, pose)
            if progress is not None:
                progress(i + 1, T)
    return BoardSequence(cfg, board, rig, images, poses, corners, visible, whole, tilts)


def save_board_sequence(seq: BoardSequence, out: str | Path, *,
                        progress: Callable[[int, int], None] | None = None) -> Path:
    """Write a board sequence as a calibration input with its truth; returns ``out``.

    ``out/<view>/000000.png`` ... per camera (view names from the rig), ``out/rig_truth.toml``
    (the true rig), ``out/truth.npz`` (board_poses, corners, visible, all_views, tilts,
    object_points, and the config as JSON) and ``out/calibration.toml``, the input of
    ``bapcast calibrate --config``: a ``[calibration]`` table with ``sources`` (the view
    folders, relative to the TOML file's folder), ``names`` (the cameras) and
    ``[calibration.board]``.
    """
    import tomli_w

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    T = len(seq.images)
    names = seq.rig.names
    for name in names:
        (out / name).mkdir(exist_ok=True)
    for i in range(T):
        for c, name in enumerate(names):
            path = out / name / f"{i:06d}.png"
            if not cv2.imwrite(str(path), seq.images[i, c]):
                raise OSError(f"{path}: cannot write the image")
        if progress is not None:
            progress(i + 1, T)
    seq.rig.save(out / "rig_truth.toml")
    np.savez(out / "truth.npz", board_poses=seq.board_poses, corners=seq.corners,
             visible=seq.visible, all_views=seq.all_views, tilts=seq.tilts,
             object_points=seq.board.object_points,
             config=np.array(json.dumps(asdict(seq.config), sort_keys=True)))
    config = {"calibration": {"sources": list(names), "names": list(names),
                              "board": seq.board.to_dict()}}
    (out / "calibration.toml").write_text(tomli_w.dumps(config), encoding="utf-8")
    return out
