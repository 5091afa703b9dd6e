"""Initial correspondences: normalised cross-correlation along epipolar lines, checked by a
third view and refined by least squares matching.

The centre view is the template, the left and right views are searched (the paper's
trinocular set-up). Images must be undistorted: epipolar lines are straight lines here.
Pixel coordinates follow OpenCV: ``(x, y)`` = (column, row), pixel centres at integers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from encoder.lsm import LsmResult, LsmStatus, _check_points, lsm_match, sample_bilinear

__all__ = [
    "SweepMatch",
    "ThreeViewMatch",
    "fundamental_from_projections",
    "match_three_views",
    "ncc_along_epipolar",
    "ncc_plane_sweep",
]

logger = logging.getLogger(__name__)

#: Two NCC peaks closer than this (px) are one peak.
_PEAK_SEPARATION = 3.0
#: Template patches with a grey-value standard deviation below this have no NCC.
_MIN_TEMPLATE_STD = 1e-6
#: Peaks on the sampled band this far below the score threshold may still climb above it.
_SCORE_MARGIN = 0.05
#: Most hill-climbing steps from a peak on the sampled band to the local NCC maximum.
_MAX_CLIMB = 3
#: Depths of :func:`ncc_plane_sweep` warped and scored at once.
_SWEEP_CHUNK = 256


def _check_projection(P: np.ndarray, name: str) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4):
        raise ValueError(f"{name} must be a 3x4 projection matrix, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError(f"{name} must be finite")
    if np.linalg.matrix_rank(P[:, :3]) < 3:
        raise ValueError(f"{name} must have a non-singular left 3x3 block (a finite camera)")
    return P


def _check_image(image: np.ndarray, name: str, half_size: int) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"{name} must be a 2-D grey image, got shape {image.shape}")
    if image.dtype.kind not in "uif":
        raise ValueError(f"{name} must have a real numeric dtype, got {image.dtype}")
    side = 2 * half_size + 1
    if image.shape[0] < side or image.shape[1] < side:
        raise ValueError(f"{name} of shape {image.shape} is smaller than one {side}x{side} patch")
    return image


def _check_half_size(half_size: int) -> int:
    if isinstance(half_size, bool) or not isinstance(half_size, (int, np.integer)) or half_size < 1:
        raise ValueError(f"half_size must be a positive int, got {half_size!r}")
    return int(half_size)


def _check_ncc_options(band: float, step: float, min_ncc: float, ambiguity: float) -> None:
    if not np.isfinite(band) or band < 0:
        raise ValueError(f"band must be a non-negative number, got {band!r}")
    if not np.isfinite(step) or step <= 0:
        raise ValueError(f"step must be a positive number, got {step!r}")
    if not -1.0 <= min_ncc <= 1.0:
        raise ValueError(f"min_ncc must lie in [-1, 1], got {min_ncc!r}")
    if not 0.0 < ambiguity <= 1.0:
        raise ValueError(f"ambiguity must lie in (0, 1], got {ambiguity!r}")


def fundamental_from_projections(P_a: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """Fundamental matrix of two finite cameras from their projection matrices.

    ``F = [e_b]_x P_b P_a^+`` with the epipole ``e_b = P_b C_a`` (Hartley & Zisserman, 9.2.2).

    Parameters
    ----------
    P_a, P_b : ndarray of shape (3, 4)
        Projection matrices ``K [R | t]`` of views a and b.

    Returns
    -------
    F : ndarray of shape (3, 3)
        Rank-2 fundamental matrix with ``x_b^T F x_a = 0`` for homogeneous pixels ``x_a, x_b``
        of one world point, scaled to unit Frobenius norm; ``F @ x_a`` is the epipolar line of
        ``x_a`` in view b.

    Raises
    ------
    ValueError
        If a matrix is not 3x4 and finite, or the two camera centres coincide.
    """
    P_a = _check_projection(P_a, "P_a")
    P_b = _check_projection(P_b, "P_b")
    centre_a = np.append(-np.linalg.solve(P_a[:, :3], P_a[:, 3]), 1.0)
    centre_b = -np.linalg.solve(P_b[:, :3], P_b[:, 3])
    baseline = np.linalg.norm(centre_a[:3] - centre_b)
    if baseline <= 1e-12 * max(1.0, np.linalg.norm(centre_b)):
        raise ValueError("P_a and P_b have the same camera centre; there is no epipolar geometry")
    e_b = P_b @ centre_a
    cross = np.array([[0.0, -e_b[2], e_b[1]], [e_b[2], 0.0, -e_b[0]], [-e_b[1], e_b[0], 0.0]])
    F = cross @ P_b @ np.linalg.pinv(P_a)
    return F / np.linalg.norm(F)


def _line_distance(lines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distances (px) of points (..., 2) from lines (..., 3); NaN for degenerate lines."""
    norm = np.hypot(lines[..., 0], lines[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = (
            np.abs(lines[..., 0] * points[..., 0] + lines[..., 1] * points[..., 1] + lines[..., 2])
            / norm
        )
    return np.where(norm > 0, dist, np.nan)


def _homogeneous(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)


def _transfer(
    P_1: np.ndarray, P_2: np.ndarray, P_3: np.ndarray, x_1: np.ndarray, x_2: np.ndarray
) -> np.ndarray:
    """Triangulate (DLT) pixels x_1 (..., 2) in view 1 and x_2 in view 2 and project into view 3."""
    shape = np.broadcast_shapes(x_1.shape, x_2.shape)
    x_1 = np.broadcast_to(x_1, shape).reshape(-1, 2)
    x_2 = np.broadcast_to(x_2, shape).reshape(-1, 2)
    rows = np.stack(
        [
            x_1[:, 0, None] * P_1[2] - P_1[0],
            x_1[:, 1, None] * P_1[2] - P_1[1],
            x_2[:, 0, None] * P_2[2] - P_2[0],
            x_2[:, 1, None] * P_2[2] - P_2[1],
        ],
        axis=1,
    )
    out = np.full((x_1.shape[0], 2), np.nan)
    finite = np.isfinite(rows).all(axis=(1, 2))
    if finite.any():
        world = np.linalg.svd(rows[finite])[2][:, -1]
        proj = world @ P_3.T
        with np.errstate(invalid="ignore", divide="ignore"):
            out[finite] = proj[:, :2] / proj[:, 2:3]
    return out.reshape(shape)


@dataclass(frozen=True)
class _Candidates:
    """NCC peaks along each point's epipolar line, best first; NaN-padded.

    The best peak is always kept, further ones while they score at least ``min_score``;
    ``saturated`` marks points with more such peaks than room for them.
    """

    points: np.ndarray  # (N, K, 2)
    scores: np.ndarray  # (N, K)
    saturated: np.ndarray  # (N,) bool
    reasons: tuple[str, ...]  # "" where the search ran


def _template_patches(
    template: np.ndarray, pts: np.ndarray, half_size: int, masks: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-mean, unit-norm template patches (N, M), and flags (N,): inside, textured.

    With ``masks`` (N, M) (weights >= 0 per pixel, e.g. the template's foreground), mean and
    norm are the masked ones and each patch comes out multiplied by its mask, so that its dot
    product with a window is the masked covariance (see :meth:`_Correlator.ncc`)."""
    r = np.arange(-half_size, half_size + 1, dtype=np.float64)
    v, u = np.meshgrid(r, r, indexing="ij")
    values, inside = sample_bilinear(template, pts[:, 0, None, None] + u, pts[:, 1, None, None] + v)
    values = values.reshape(len(pts), -1)
    inside = inside.reshape(len(pts), -1).all(axis=1)
    values = np.where(inside[:, None], values, 0.0)
    if masks is not None:
        total = masks.sum(axis=1)
        values = values - (masks * values).sum(axis=1, keepdims=True) / total[:, None]
        norm = np.sqrt((masks * values * values).sum(axis=1))
        textured = inside & (norm > _MIN_TEMPLATE_STD * np.sqrt(total))
        with np.errstate(invalid="ignore", divide="ignore"):
            values = np.where(textured[:, None], masks * values / norm[:, None], 0.0)
        return values, inside, textured
    values = values - values.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(values, axis=1)
    textured = inside & (norm > _MIN_TEMPLATE_STD * np.sqrt(values.shape[1]))
    with np.errstate(invalid="ignore", divide="ignore"):
        values = np.where(textured[:, None], values / norm[:, None], 0.0)
    return values, inside, textured


class _Correlator:
    """NCC of template patches with search patches at integer centres of one search image."""

    def __init__(self, search: np.ndarray, half_size: int) -> None:
        self.half = half_size
        side = 2 * half_size + 1
        image = np.ascontiguousarray(search, dtype=np.float32)
        self.windows = np.lib.stride_tricks.sliding_window_view(image, (side, side))
        self.height, self.width = image.shape

    def _norms(self, windows: np.ndarray) -> np.ndarray:
        """Window norms about the window mean (K,), from the windows' sums in float64 (exact
        for integer grey levels): only where a search looks, not over the whole image."""
        wide = windows.astype(np.float64)
        sums = wide.sum(axis=1)
        squares = np.einsum("ij,ij->i", wide, wide)
        return np.sqrt(np.maximum(squares - sums * sums / windows.shape[1], 0.0))

    def valid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        h = self.half
        return (xs >= h) & (xs <= self.width - 1 - h) & (ys >= h) & (ys <= self.height - 1 - h)

    def ncc(self, patch: np.ndarray, xs: np.ndarray, ys: np.ndarray,
            mask: np.ndarray | None = None) -> np.ndarray:
        """NCC (K,) at integer centres (K,) that :meth:`valid` accepted.

        ``patch`` (M,) is zero-mean and unit-norm, so the window mean drops out of the dot product.
        With ``mask`` (M,), the NCC over the masked pixels (weighted by it): ``patch`` is the
        masked template of :func:`_template_patches`, and the window's masked mean and norm
        are taken here.
        """
        h = self.half
        windows = self.windows[ys - h, xs - h].reshape(len(xs), -1)
        dots = windows @ patch.astype(np.float32)
        if mask is None:
            norm = self._norms(windows)
        else:
            wide = windows.astype(np.float64)
            sums = wide @ mask
            norm = np.sqrt(np.maximum((wide * wide) @ mask - sums * sums / mask.sum(), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            score = dots / norm
        return np.where(norm > 1e-6, score, 0.0)

    def refine(self, patch: np.ndarray, x: int, y: int, mask: np.ndarray | None = None
               ) -> tuple[float, float, float]:
        """Climb to the local NCC maximum near (x, y) and interpolate it to sub-pixel."""
        dy, dx = np.mgrid[-1:2, -1:2]
        for _ in range(_MAX_CLIMB + 1):
            gx, gy = x + dx, y + dy
            ok = self.valid(gx, gy)
            grid = np.full((3, 3), -np.inf)
            grid[ok] = self.ncc(patch, gx[ok], gy[ok], mask)
            row, col = np.unravel_index(np.argmax(grid), grid.shape)
            if (row, col) == (1, 1):
                break
            x, y = x + int(col) - 1, y + int(row) - 1
        sub_x = x + _parabola(grid[1, 0], grid[1, 1], grid[1, 2])
        sub_y = y + _parabola(grid[0, 1], grid[1, 1], grid[2, 1])
        return sub_x, sub_y, float(grid[1, 1])


def _parabola(left: float, centre: float, right: float) -> float:
    """Vertex offset of the parabola through three equally spaced samples, within ±0.5."""
    if not (np.isfinite(left) and np.isfinite(right)):
        return 0.0
    curvature = left - 2.0 * centre + right
    if curvature >= 0.0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))


def _line_range(
    line: np.ndarray, width: int, height: int, margin: float
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Foot point, direction and parameter interval of a unit line within an inset rectangle."""
    normal = line[:2]
    foot = -line[2] * normal
    direction = np.array([-normal[1], normal[0]])
    t_lo, t_hi = -np.inf, np.inf
    for axis, size in ((0, width), (1, height)):
        lo, hi = margin, size - 1 - margin
        if abs(direction[axis]) < 1e-12:
            if not lo <= foot[axis] <= hi:
                return foot, direction, 1.0, 0.0
            continue
        a, b = (lo - foot[axis]) / direction[axis], (hi - foot[axis]) / direction[axis]
        t_lo, t_hi = max(t_lo, min(a, b)), min(t_hi, max(a, b))
    return foot, direction, t_lo, t_hi


def _epipolar_candidates(
    template: np.ndarray,
    search: np.ndarray,
    pts: np.ndarray,
    F: np.ndarray,
    *,
    half_size: int,
    band: float,
    step: float,
    search_range: np.ndarray | None,
    n_candidates: int,
    min_score: float,
    masks: np.ndarray | None = None,
) -> _Candidates:
    n = len(pts)
    cand = np.full((n, n_candidates, 2), np.nan)
    scores = np.full((n, n_candidates), np.nan)
    saturated = np.zeros(n, dtype=bool)
    reasons = [""] * n
    patches, inside, textured = _template_patches(template, pts, half_size, masks)
    corr = _Correlator(search, half_size)
    offsets = np.arange(-band, band + 0.5 * step, step) if band > 0 else np.zeros(1)
    offsets = offsets[np.abs(offsets) <= band + 1e-9]
    lines = _homogeneous(pts) @ F.T
    for i in range(n):
        if not np.isfinite(pts[i]).all():
            reasons[i] = "missing point"
            continue
        if not inside[i]:
            reasons[i] = "template patch outside the template image"
            continue
        if not textured[i]:
            reasons[i] = "flat template patch"
            continue
        norm = np.hypot(lines[i, 0], lines[i, 1])
        if not norm > 0:
            reasons[i] = "no epipolar line (point at the epipole)"
            continue
        line = lines[i] / norm
        foot, direction, t_lo, t_hi = _line_range(line, corr.width, corr.height, half_size - band)
        if search_range is not None and np.isfinite(search_range[i]).all():
            ends = (search_range[i] - foot) @ direction
            t_lo, t_hi = max(t_lo, ends.min()), min(t_hi, ends.max())
        if not t_hi >= t_lo:
            reasons[i] = "epipolar line misses the search image"
            continue
        t = np.arange(t_lo, t_hi + 0.5 * step, step)
        t = t[t <= t_hi + 1e-9]
        xy = foot + t[:, None, None] * direction + offsets[None, :, None] * line[:2]
        xs = np.rint(xy[..., 0]).astype(np.intp)
        ys = np.rint(xy[..., 1]).astype(np.intp)
        valid = corr.valid(xs, ys)
        if not valid.any():
            reasons[i] = "epipolar line misses the search image"
            continue
        flat = ys[valid] * corr.width + xs[valid]
        unique, inverse = np.unique(flat, return_inverse=True)
        grid = np.full(xs.shape, -np.inf)
        mask = None if masks is None else masks[i]
        grid[valid] = corr.ncc(patches[i], unique % corr.width, unique // corr.width,
                               mask)[inverse]
        profile_arg = np.argmax(grid, axis=1)
        profile = grid[np.arange(len(t)), profile_arg]
        padded = np.concatenate([[-np.inf], profile, [-np.inf]])
        peaks = np.flatnonzero(
            (profile > -np.inf) & (profile >= padded[:-2]) & (profile >= padded[2:])
        )
        order = peaks[np.argsort(-profile[peaks], kind="stable")]
        chosen: list[tuple[float, float, float]] = []
        for k in order:
            if chosen and profile[k] < min_score - _SCORE_MARGIN:
                break
            x0, y0 = int(xs[k, profile_arg[k]]), int(ys[k, profile_arg[k]])
            if any(np.hypot(x0 - cx, y0 - cy) < _PEAK_SEPARATION for cx, cy, _ in chosen):
                continue
            if len(chosen) == n_candidates:
                saturated[i] = True
                break
            chosen.append(corr.refine(patches[i], x0, y0, mask))
        # Climbing to the local maximum may merge peaks or reorder them.
        chosen.sort(key=lambda c: -c[2])
        merged: list[tuple[float, float, float]] = []
        for c in chosen:
            if all(np.hypot(c[0] - m[0], c[1] - m[1]) >= _PEAK_SEPARATION for m in merged):
                merged.append(c)
        for j, (cx, cy, score) in enumerate(merged):
            if j > 0 and score < min_score:
                break
            cand[i, j] = cx, cy
            scores[i, j] = score
    return _Candidates(points=cand, scores=scores, saturated=saturated, reasons=tuple(reasons))


def _check_masks(masks: np.ndarray | None, n: int, half_size: int) -> np.ndarray | None:
    """Template masks (N, S, S) as (N, S*S) float64; ValueError naming what is wrong."""
    if masks is None:
        return None
    side = 2 * half_size + 1
    m = np.asarray(masks, dtype=np.float64)
    if m.shape != (n, side, side):
        raise ValueError(f"masks must have shape ({n}, {side}, {side}), got {m.shape}")
    m = m.reshape(n, -1)
    if not np.all(np.isfinite(m)) or np.any(m < 0) or np.any(m.sum(axis=1) <= 0):
        raise ValueError("masks must be finite, non-negative, and not all zero for a point")
    return m


def _check_search_range(search_range: np.ndarray | None, n: int) -> np.ndarray | None:
    if search_range is None:
        return None
    rng = np.asarray(search_range, dtype=np.float64)
    if rng.shape == (2, 2):
        rng = np.broadcast_to(rng, (n, 2, 2))
    if rng.shape != (n, 2, 2):
        raise ValueError(f"search_range must have shape (N, 2, 2) or (2, 2), got {rng.shape}")
    return rng


def ncc_along_epipolar(
    template: np.ndarray,
    search: np.ndarray,
    pts: np.ndarray,
    F: np.ndarray,
    *,
    half_size: int = 7,
    band: float = 2.0,
    step: float = 1.0,
    min_ncc: float = 0.7,
    ambiguity: float = 0.9,
    search_range: np.ndarray | None = None,
    masks: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match points by normalised cross-correlation along their epipolar lines.

    The template patch around each point is correlated with search patches centred on the
    pixels within ``band`` px of the point's epipolar line ``F @ x`` (sampled every ``step`` px
    along and across it), wherever the patch fits the search image. The best peak is refined
    to sub-pixel by a parabola through the 3x3 NCC values around it.

    Parameters
    ----------
    template, search : ndarray of shape (H, W) and (H', W')
        Grey, undistorted images.
    pts : ndarray of shape (N, 2)
        ``(x, y)`` points in the template (sub-pixel allowed; NaN = missing).
    F : ndarray of shape (3, 3)
        Fundamental matrix with ``x_search^T F x_template = 0``.
    half_size : int
        Patch half size (patches are ``2 * half_size + 1`` square).
    band : float
        Half width (px) of the searched band around the epipolar line.
    step : float
        Sampling step (px) along and across the line.
    min_ncc : float
        Least NCC of an accepted match.
    ambiguity : float
        A match is ambiguous, and rejected, when a second peak at least 3 px from the best
        scores more than ``ambiguity`` times the best.
    search_range : ndarray of shape (N, 2, 2) or (2, 2), optional
        Two endpoints ``(x, y)`` per point: only the part of the epipolar line between their
        projections onto it is searched. NaN rows search the whole line.
    masks : ndarray of shape (N, S, S), optional
        Per-point weights of the template patch's pixels (S = ``2 * half_size + 1``), e.g.
        its foreground against a background plate: the NCC is taken over the masked pixels,
        so that a patch straddling a silhouette is not compared on the backdrop, which the
        other view sees shifted by parallax.

    Returns
    -------
    best : ndarray of shape (N, 2)
        Sub-pixel position of the best NCC peak; NaN where ``ok`` is False.
    score : ndarray of shape (N,)
        NCC of the best peak (also where it was rejected); NaN where none was found.
    ok : ndarray of shape (N,), bool
        True where the best peak is unambiguous and scores at least ``min_ncc``.

    Raises
    ------
    ValueError
        If an argument has the wrong shape, type or range.
    """
    half_size = _check_half_size(half_size)
    template = _check_image(template, "template", half_size)
    search = _check_image(search, "search", half_size)
    pts = _check_points(pts, "pts")
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (3, 3) or not np.isfinite(F).all():
        raise ValueError(f"F must be a finite 3x3 matrix, got shape {F.shape}")
    _check_ncc_options(band, step, min_ncc, ambiguity)
    search_range = _check_search_range(search_range, len(pts))
    masks = _check_masks(masks, len(pts), half_size)
    cands = _epipolar_candidates(
        template,
        search,
        pts,
        F,
        half_size=half_size,
        band=band,
        step=step,
        search_range=search_range,
        n_candidates=3,  # the second may merge into the best when refined
        min_score=ambiguity * min_ncc,
        masks=masks,
    )
    score = cands.scores[:, 0]
    second = np.where(np.isnan(cands.scores[:, 1]), -np.inf, cands.scores[:, 1])
    with np.errstate(invalid="ignore"):
        ok = (score >= min_ncc) & ~(second > ambiguity * score)
    best = np.where(ok[:, None], cands.points[:, 0], np.nan)
    logger.debug("ncc_along_epipolar: %d of %d points matched", int(ok.sum()), len(pts))
    return best, score, ok


@dataclass(frozen=True)
class ThreeViewMatch:
    """Correspondences of centre-view points in the left and right views.

    Attributes
    ----------
    left, right : ndarray of shape (N, 2)
        LSM-refined positions in the left and right views; NaN where ``ok`` is False.
    ok : ndarray of shape (N,), bool
        True where both views matched and passed every check.
    reasons : tuple of str, length N
        ``"ok"`` or why the point failed.
    ncc : ndarray of shape (N, 2)
        NCC scores (left, right) of the chosen candidate pair; NaN where there was none.
    epipolar_error : ndarray of shape (N,)
        Largest epipolar-line distance or point-transfer error (px) of the refined points
        among the three view pairs; NaN where there was no refinement.
    lsm_left, lsm_right : LsmResult
        The refinements (centre as template); points without a candidate pair have a NaN
        start and therefore OUT_OF_IMAGE.
    """

    left: np.ndarray
    right: np.ndarray
    ok: np.ndarray
    reasons: tuple[str, ...]
    ncc: np.ndarray
    epipolar_error: np.ndarray
    lsm_left: LsmResult
    lsm_right: LsmResult


def _geometric_error(
    x_c: np.ndarray,
    x_l: np.ndarray,
    x_r: np.ndarray,
    P_c: np.ndarray,
    P_l: np.ndarray,
    P_r: np.ndarray,
    F_cl: np.ndarray,
    F_cr: np.ndarray,
    F_lr: np.ndarray,
) -> np.ndarray:
    """Largest epipolar distance and transfer error (px) of point triples (..., 2)."""
    h_c, h_l, h_r = _homogeneous(x_c), _homogeneous(x_l), _homogeneous(x_r)
    errors = [
        _line_distance(h_c @ F_cl.T, x_l),
        _line_distance(h_c @ F_cr.T, x_r),
        _line_distance(h_l @ F_lr.T, x_r),
        _line_distance(h_r @ F_lr, x_l),
        # Point transfer also constrains positions along the lines (needed for collinear rigs).
        np.linalg.norm(_transfer(P_c, P_l, P_r, x_c, x_l) - x_r, axis=-1),
        np.linalg.norm(_transfer(P_c, P_r, P_l, x_c, x_r) - x_l, axis=-1),
    ]
    stacked = np.stack(np.broadcast_arrays(*errors), axis=0)
    out = np.max(stacked, axis=0)
    return np.where(np.isnan(stacked).any(axis=0), np.inf, out)


def match_three_views(
    center: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    P_center: np.ndarray,
    P_left: np.ndarray,
    P_right: np.ndarray,
    *,
    half_size: int = 7,
    band: float = 2.0,
    step: float = 1.0,
    min_ncc: float = 0.7,
    ambiguity: float = 0.9,
    n_candidates: int = 32,
    epipolar_tol: float = 2.0,
    refined_tol: float = 0.5,
    max_shift: float = 3.0,
    radiometric: bool = True,
    max_iter: int = 30,
    weights: np.ndarray | None = None,
    masks: np.ndarray | None = None,
) -> ThreeViewMatch:
    """Find the left and right correspondences of centre-view points (trinocular matching).

    1. NCC along the epipolar lines centre→left and centre→right keeps every peak (3 px apart)
       scoring at least ``min_ncc`` in each view; a view with more than ``n_candidates``
       such peaks makes the point ambiguous.
    2. Of all left/right candidate pairs, those consistent with the third view (left↔right
       epipolar distances and the point transfer centre+left→right and centre+right→left
       within ``epipolar_tol`` px) are kept; the pair with the highest summed NCC wins unless
       another consistent pair at least 3 px away scores more than ``ambiguity`` times it.
    3. Both positions are refined by :func:`encoder.lsm.lsm_match` with the centre as template,
       and the refined triple is checked again (all errors within ``refined_tol`` px).

    Parameters
    ----------
    center, left, right : ndarray of shape (H, W)
        Grey, undistorted images of one synchronised frame triplet.
    pts : ndarray of shape (N, 2)
        ``(x, y)`` points in the centre image (NaN = missing).
    P_center, P_left, P_right : ndarray of shape (3, 4)
        Projection matrices of the three views.
    half_size, band, step, min_ncc, ambiguity
        As in :func:`ncc_along_epipolar`.
    n_candidates : int
        Most NCC peaks kept per view (periodic texture gives many).
    epipolar_tol : float
        Largest third-view error (px) of a consistent NCC candidate pair.
    refined_tol : float
        Largest epipolar/transfer error (px) of the refined points.
    max_shift : float
        Largest move (px) of LSM from the NCC candidate.
    radiometric, max_iter, weights
        Passed to :func:`encoder.lsm.lsm_match` (``weights`` (S, S), or (N, S, S) per point).
    masks : ndarray of shape (N, S, S), optional
        Per-point weights of the centre patch's pixels for the NCC search, as in
        :func:`ncc_along_epipolar` (the LSM refinement weighs by ``weights`` alone).

    Returns
    -------
    ThreeViewMatch
        Positions, flags and reasons; failed points are NaN, never guessed.

    Raises
    ------
    ValueError
        If an argument has the wrong shape, type or range.
    """
    half_size = _check_half_size(half_size)
    center = _check_image(center, "center", half_size)
    left = _check_image(left, "left", half_size)
    right = _check_image(right, "right", half_size)
    pts = _check_points(pts, "pts")
    P_c = _check_projection(P_center, "P_center")
    P_l = _check_projection(P_left, "P_left")
    P_r = _check_projection(P_right, "P_right")
    _check_ncc_options(band, step, min_ncc, ambiguity)
    if (
        isinstance(n_candidates, bool)
        or not isinstance(n_candidates, (int, np.integer))
        or n_candidates < 1
    ):
        raise ValueError(f"n_candidates must be a positive int, got {n_candidates!r}")
    for name, value in (
        ("epipolar_tol", epipolar_tol),
        ("refined_tol", refined_tol),
        ("max_shift", max_shift),
    ):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive number, got {value!r}")

    F_cl = fundamental_from_projections(P_c, P_l)
    F_cr = fundamental_from_projections(P_c, P_r)
    F_lr = fundamental_from_projections(P_l, P_r)
    options = {
        "half_size": half_size,
        "band": band,
        "step": step,
        "search_range": None,
        "n_candidates": int(n_candidates),
        "min_score": min_ncc,
        "masks": _check_masks(masks, len(pts), half_size),
    }
    cand_l = _epipolar_candidates(center, left, pts, F_cl, **options)
    cand_r = _epipolar_candidates(center, right, pts, F_cr, **options)

    n = len(pts)
    reasons = list(cand_l.reasons)
    start_l = np.full((n, 2), np.nan)
    start_r = np.full((n, 2), np.nan)
    ncc = np.full((n, 2), np.nan)
    for i in range(n):
        if reasons[i]:
            continue
        if cand_r.reasons[i]:
            reasons[i] = cand_r.reasons[i] + " (right)"
            continue
        if cand_l.saturated[i] or cand_r.saturated[i]:
            side = "left" if cand_l.saturated[i] else "right"
            reasons[i] = f"ambiguous: more than {n_candidates} NCC peaks in the {side} view"
            continue
        keep_l = cand_l.scores[i] >= min_ncc
        keep_r = cand_r.scores[i] >= min_ncc
        if not keep_l.any() or not keep_r.any():
            side = "left" if not keep_l.any() else "right"
            best = np.nanmax((cand_l if side == "left" else cand_r).scores[i])
            reasons[i] = f"no NCC peak of at least {min_ncc:g} in the {side} view (best {best:.2f})"
            continue
        x_l = cand_l.points[i][keep_l]
        x_r = cand_r.points[i][keep_r]
        s_l = cand_l.scores[i][keep_l]
        s_r = cand_r.scores[i][keep_r]
        error = _geometric_error(
            pts[i], x_l[:, None, :], x_r[None, :, :], P_c, P_l, P_r, F_cl, F_cr, F_lr
        )
        consistent = error < epipolar_tol
        if not consistent.any():
            reasons[i] = (
                f"no candidate pair consistent with the third view (least error {np.min(error):.2f} px)"
            )
            continue
        total = np.where(consistent, s_l[:, None] + s_r[None, :], -np.inf)
        bi, bj = np.unravel_index(np.argmax(total), total.shape)
        far = (np.linalg.norm(x_l - x_l[bi], axis=1)[:, None] >= _PEAK_SEPARATION) | (
            np.linalg.norm(x_r - x_r[bj], axis=1)[None, :] >= _PEAK_SEPARATION
        )
        if np.any(consistent & far & (total > ambiguity * total[bi, bj])):
            reasons[i] = "ambiguous: several candidate pairs are consistent with all three views"
            continue
        start_l[i] = x_l[bi]
        start_r[i] = x_r[bj]
        ncc[i] = s_l[bi], s_r[bj]

    lsm_options = {
        "half_size": half_size,
        "radiometric": radiometric,
        "max_iter": max_iter,
        "max_shift": max_shift,
        "weights": weights,
    }
    res_l = lsm_match(center, left, pts, start_l, **lsm_options)
    res_r = lsm_match(center, right, pts, start_r, **lsm_options)
    error = _geometric_error(pts, res_l.points, res_r.points, P_c, P_l, P_r, F_cl, F_cr, F_lr)
    error = np.where(np.isfinite(start_l).all(axis=1), error, np.nan)
    ok = np.zeros(n, dtype=bool)
    for i in range(n):
        if reasons[i]:
            continue
        failed = [
            f"LSM {side}: {LsmStatus(int(res.status[i])).name}"
            for side, res in (("left", res_l), ("right", res_r))
            if res.status[i] != LsmStatus.CONVERGED
        ]
        if failed:
            reasons[i] = ", ".join(failed)
        elif not error[i] <= refined_tol:
            reasons[i] = f"refined points violate the epipolar constraints ({error[i]:.2f} px)"
        else:
            reasons[i] = "ok"
            ok[i] = True
    left_pts = np.where(ok[:, None], res_l.points, np.nan)
    right_pts = np.where(ok[:, None], res_r.points, np.nan)
    logger.debug("match_three_views: %d of %d points matched", int(ok.sum()), n)
    return ThreeViewMatch(
        left=left_pts,
        right=right_pts,
        ok=ok,
        reasons=tuple(reasons),
        ncc=ncc,
        epipolar_error=error,
        lsm_left=res_l,
        lsm_right=res_r,
    )


@dataclass(frozen=True)
class SweepMatch:
    """Result of :func:`ncc_plane_sweep` for N points.

    Attributes
    ----------
    points : ndarray of shape (N, 2)
        Best match in the search image (NaN where ``ok`` is False).
    linear : ndarray of shape (N, 4)
        The local affine map ``(a1, a2, b1, b2)`` of the winning plane's homography at the
        point (template patch offsets to search pixels): a start for LSM's shape.
    depth : ndarray of shape (N,)
        Depth (along the template camera's z axis) of the winning plane's point.
    score : ndarray of shape (N,)
        Best NCC.
    ok : ndarray of shape (N,)
        Best NCC at least ``min_ncc`` and the best peak elsewhere on the line below
        ``ambiguity`` times it.
    """

    points: np.ndarray
    linear: np.ndarray
    depth: np.ndarray
    score: np.ndarray
    ok: np.ndarray


def _plane_normals(ray: np.ndarray, to_b: np.ndarray, turns: tuple[float, ...]) -> np.ndarray:
    """Candidate plane normals (D, K, 3) in camera a's frame at D points of one ray (``to_b``
    (D, 3): from each point to camera b): facing camera a (against its ray), facing camera b,
    their bisector, and the bisector turned by ``turns`` degrees about the vertical (the y
    axis, where a person's surfaces turn as he turns)."""
    face_a = np.broadcast_to(-ray / np.linalg.norm(ray), to_b.shape)
    face_b = to_b / np.linalg.norm(to_b, axis=1, keepdims=True)
    mid = face_a + face_b
    mid = mid / np.linalg.norm(mid, axis=1, keepdims=True)
    out = [face_a, face_b, mid]
    for deg in turns:
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        out.append(np.stack([c * mid[:, 0] + s * mid[:, 2], mid[:, 1],
                             -s * mid[:, 0] + c * mid[:, 2]], axis=1))
    return np.stack(out, axis=1)


def ncc_plane_sweep(
    template: np.ndarray,
    search: np.ndarray,
    pts: np.ndarray,
    K_a: np.ndarray,
    K_b: np.ndarray,
    R_ab: np.ndarray,
    t_ab: np.ndarray,
    depth_range: tuple[float, float],
    *,
    half_size: int = 10,
    step_px: float = 0.5,
    turns: tuple[float, ...] = (-30.0, 30.0),
    min_ncc: float = 0.7,
    ambiguity: float = 0.9,
) -> SweepMatch:
    """Wide-baseline matching along the epipolar line: for each template point, the point's
    ray is swept over ``depth_range`` (metres along camera a's z axis, in steps that move the
    match about ``step_px`` in the search image) and, at every depth, the template patch is
    compared (NCC) with the search image warped by the homography of a small plane there.

    Between cameras far apart (tens of degrees), a square patch looks sheared, scaled and
    turned in the other view, so a square search patch (:func:`ncc_along_epipolar`) finds the
    right place only by luck; the plane's homography ``H = K_b (R_ab + t_ab n^T / d) K_a^-1``
    (``n . Y = d`` the plane in camera a's frame) undoes that where the surface is about
    plane over the patch. The plane's orientation is not known: each depth tries the normals
    of :func:`_plane_normals`, and the best counts.

    Parameters
    ----------
    template, search : ndarray (H, W) and (H', W')
        Grey, undistorted images of cameras a and b.
    pts : ndarray of shape (N, 2)
        Template points (sub-pixel; NaN = missing).
    K_a, K_b : ndarray of shape (3, 3)
        Intrinsics of the undistorted images.
    R_ab, t_ab : ndarray (3, 3) and (3,)
        Camera b's frame from camera a's: ``Y_b = R_ab Y_a + t_ab``.
    depth_range : (near, far)
        Depths (m) searched, ``0 < near < far``.
    half_size : int
        Patch half size.
    step_px : float
        Sweep step: about this many search-image pixels between depths.
    turns : tuple of float
        Extra plane normals: the bisector turned by these degrees about the vertical.
    min_ncc, ambiguity : float
        As :func:`ncc_along_epipolar`: the best NCC must reach ``min_ncc`` and the best peak
        more than 3 px away along the line must stay below ``ambiguity`` times it.
    """
    half_size = _check_half_size(half_size)
    template = _check_image(template, "template", half_size)
    search = _check_image(search, "search", half_size)
    pts = _check_points(pts, "pts")
    _check_ncc_options(0.0, step_px, min_ncc, ambiguity)
    K_a, K_b, R_ab = (np.asarray(m, float) for m in (K_a, K_b, R_ab))
    t_ab = np.asarray(t_ab, float).reshape(3)
    if K_a.shape != (3, 3) or K_b.shape != (3, 3) or R_ab.shape != (3, 3):
        raise ValueError("K_a, K_b and R_ab must be 3x3 matrices")
    near, far = (float(v) for v in depth_range)
    if not 0 < near < far:
        raise ValueError(f"depth_range must be 0 < near < far, got {depth_range!r}")
    n = len(pts)
    out = SweepMatch(np.full((n, 2), np.nan), np.full((n, 4), np.nan), np.full(n, np.nan),
                     np.full(n, np.nan), np.zeros(n, bool))
    patches, _inside, textured = _template_patches(template, pts, half_size)
    r = np.arange(-half_size, half_size + 1, dtype=np.float64)
    dv, du = np.meshgrid(r, r, indexing="ij")
    offsets = np.stack([du.ravel(), dv.ravel(), np.zeros(du.size)], axis=1)  # (M, 3)
    K_a_inv = np.linalg.inv(K_a)
    c_b = -R_ab.T @ t_ab  # camera b's centre in camera a's frame
    img_b = np.ascontiguousarray(search, dtype=np.float32)
    Hb, Wb = img_b.shape
    for k in np.flatnonzero(textured):
        ray = K_a_inv @ np.array([pts[k, 0], pts[k, 1], 1.0])  # z = 1
        ends = []
        for z in (near, far):
            yb = R_ab @ (ray * z) + t_ab
            ends.append(K_b @ yb / yb[2] if yb[2] > 0 else np.full(3, np.nan))
        length = np.linalg.norm(ends[1][:2] - ends[0][:2])
        if not np.isfinite(length):
            continue
        count = int(min(max(np.ceil(length / step_px), 2), 4000))
        depths = 1.0 / np.linspace(1.0 / near, 1.0 / far, count)  # even steps on the line
        X = ray[None, :] * depths[:, None]  # (D, 3) in camera a's frame
        src = (offsets + [pts[k, 0], pts[k, 1], 1.0]) @ K_a_inv.T  # (M, 3) rays of the patch
        best = np.full(count, -np.inf)
        best_lin = np.full((count, 4), np.nan)
        centre = np.full((count, 2), np.nan)
        m0 = half_size * (2 * half_size + 1) + half_size  # the patch centre's index
        row = 2 * half_size + 1
        for lo in range(0, count, _SWEEP_CHUNK):
            Xc = X[lo:lo + _SWEEP_CHUNK]  # (D, 3)
            normals = _plane_normals(ray, c_b - Xc, turns)  # (D, K, 3)
            d = np.einsum("dka,da->dk", normals, Xc)
            # Each plane's homography K_b (R + t n^T / d), applied to the patch rays (a plane
            # seen edge-on, d ~ 0, maps the patch off the image and is not scored).
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                A = R_ab[None, None] + t_ab[None, None, :, None] * (normals / d[..., None])[
                    :, :, None, :]
                yb = np.swapaxes(np.matmul(K_b @ A, src.T), 2, 3)  # (D, K, M, 3)
                xy = yb[..., :2] / yb[..., 2:3]
            D, Kn, M = xy.shape[:3]
            with np.errstate(invalid="ignore"):
                inside = (np.all(yb[..., 2] > 0, axis=2) & np.all(xy[..., 0] >= 0, axis=2)
                          & np.all(xy[..., 1] >= 0, axis=2)
                          & np.all(xy[..., 0] <= Wb - 1, axis=2)
                          & np.all(xy[..., 1] <= Hb - 1, axis=2))  # (D, K)
            maps = np.where(inside[..., None, None], xy, 0.0).reshape(D * Kn, M, 2)
            vals = cv2.remap(img_b, maps[..., 0].astype(np.float32),
                             maps[..., 1].astype(np.float32), cv2.INTER_LINEAR)
            vals = vals.astype(np.float64).reshape(D, Kn, M)
            vals -= vals.mean(axis=2, keepdims=True)
            norm = np.linalg.norm(vals, axis=2)
            with np.errstate(invalid="ignore", divide="ignore"):
                score = np.where(inside & (norm > 1e-6), vals @ patches[k] / norm, -np.inf)
            j = np.argmax(score, axis=1)  # the best plane per depth
            sel = np.arange(D)
            best[lo:lo + D] = score[sel, j]
            pick = xy[sel, j]  # (D, M, 2)
            centre[lo:lo + D] = pick[:, m0]
            # The homography's local affine at the centre: central differences over one px.
            dx = (pick[:, m0 + 1] - pick[:, m0 - 1]) / 2
            dy = (pick[:, m0 + row] - pick[:, m0 - row]) / 2
            best_lin[lo:lo + D] = np.stack([dx[:, 0], dy[:, 0], dx[:, 1], dy[:, 1]], axis=1)
        if not np.isfinite(best).any():
            continue
        i = int(np.argmax(best))
        far_off = np.linalg.norm(centre - centre[i], axis=1) > _PEAK_SEPARATION
        # The second peak: the best score away from the winner that is a local maximum.
        local = np.r_[False, (best[1:-1] >= best[:-2]) & (best[1:-1] >= best[2:]), False]
        rival = best[far_off & local]
        second = rival.max() if rival.size else -np.inf
        out.points[k] = centre[i]
        out.linear[k] = best_lin[i]
        out.depth[k] = depths[i]
        out.score[k] = best[i]
        out.ok[k] = best[i] >= min_ncc and second < ambiguity * best[i]
    return out
