"""Least squares matching (LSM, Ackermann 1984; Gruen 1985), vectorised over many points.

A square patch of the template image around each point is matched into the search image by a
six-parameter affine map of patch-local coordinates ``(u, v)``::

    x' = a0 + a1 u + a2 v
    y' = b0 + b1 u + b2 v

and, optionally, a radiometric shift and scale, ``f(u, v) - e(u, v) = r0 + r1 g(x', y')``.
The observation equations are linearised with the gradients of the resampled search patch and
solved as a Gauss-Markov model (unit weights, or per-pixel observation weights) for the
parameter updates; the search image is
resampled (cubic convolution once the shape is adjusted) and the linearisation repeated until
the shift update vanishes. ``(a0, b0)`` is then the position of the template point in the
search image. Shape parameters the template patch cannot determine (the scale across a
straight edge) are held at their start values.

The template is one image shared by all points or a stack with one image per point (e.g.
reference patches kept by a tracker). The iterations run point by point in a compiled kernel
(numba, cached on disk): each point's patch is resampled, differentiated, adjusted and tested
for convergence in a few microseconds, with no per-iteration array traffic; the points of one
call share nothing but the images.

Pixel coordinates follow OpenCV: ``(x, y)`` = (column, row), pixel centres at integers.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["LsmResult", "LsmStatus", "gaussian_weights", "lsm_match", "sample_bilinear",
           "start_affine"]

logger = logging.getLogger(__name__)

#: Smallest and largest singular value of the affine map's linear part before a match is
#: declared diverged (the patch shrank or grew by more than a factor of two).
_MIN_SCALE = 0.5
_MAX_SCALE = 2.0
#: Shift step (px) below which the affine shape parameters join the adjustment.
_RELEASE_STEP = 0.5
#: Consecutive growing shift updates (each above one pixel) that count as divergence.
_MAX_GROWING_STEPS = 3
#: Floating-point licences for the kernel: reassociation lets LLVM vectorise the sums over a
#: patch; NaN and infinity semantics are kept (the status tests rely on them).
_FASTMATH = {"reassoc", "contract", "nsz"}


class LsmStatus(enum.IntEnum):
    """Outcome of one point's least squares match."""

    CONVERGED = 0
    """The shift update fell below ``tol``; the result is valid."""
    DIVERGED = 1
    """Shift updates grew, the point moved farther than ``max_shift``, the affine map
    degenerated, or the normal equations were singular."""
    MAX_ITER = 2
    """``max_iter`` iterations passed without convergence."""
    LOW_TEXTURE = 3
    """The template patch has too little grey-value structure (checked before iterating)."""
    OUT_OF_IMAGE = 4
    """The patch (or its one-pixel gradient border, or the pixels its interpolation reads) left
    the template or the search image, or the point was missing (NaN)."""


@dataclass(frozen=True)
class LsmResult:
    """Result of :func:`lsm_match` for N points. Rows of points that did not converge are NaN.

    Attributes
    ----------
    points : ndarray of shape (N, 2)
        Matched positions ``(x, y)`` of the template points in the search image, NaN where the
        status is not CONVERGED.
    affine : ndarray of shape (N, 6)
        ``(a0, a1, a2, b0, b1, b2)`` of the affine map from patch-local template coordinates to
        search-image coordinates; ``(a0, b0)`` equals ``points``.
    radiometric : ndarray of shape (N, 2)
        ``(r0, r1)``, template = r0 + r1 * search; ``(0, 1)`` when radiometric correction is off.
    sigma0 : ndarray of shape (N,)
        A-posteriori standard deviation of unit weight (grey levels): the RMS residual corrected
        for the degrees of freedom.
    cov_shift : ndarray of shape (N, 2, 2)
        Covariance of ``(a0, b0)`` in px², ``sigma0**2`` times the shift block of the inverse
        normal matrix.
    status : ndarray of shape (N,)
        :class:`LsmStatus` values (ints).
    iterations : ndarray of shape (N,)
        Gauss-Markov iterations spent on each point.
    shape_held : ndarray of shape (N, 4), bool
        Which of ``(a1, a2, b1, b2)`` were held at their start values because the template
        patch does not determine them (see ``min_shape_extent`` of :func:`lsm_match`).
    """

    points: np.ndarray
    affine: np.ndarray
    radiometric: np.ndarray
    sigma0: np.ndarray
    cov_shift: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    shape_held: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """ndarray of shape (N,), bool: True where the status is CONVERGED."""
        return self.status == LsmStatus.CONVERGED


def sample_bilinear(
    image: np.ndarray, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a grey image bilinearly at sub-pixel positions.

    Parameters
    ----------
    image : ndarray of shape (H, W)
        Grey image, any real dtype; H, W >= 2.
    x, y : ndarray of shape S
        Column and row coordinates (broadcast together), pixel centres at integers.

    Returns
    -------
    values : ndarray of shape S, float64
        Interpolated grey values; NaN outside ``[0, W-1] x [0, H-1]`` and at NaN coordinates.
    inside : ndarray of shape S, bool
        True where the position lies inside the image.
    """
    image = np.asarray(image)
    if image.ndim != 2 or image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(
            f"image must be a 2-D array of at least 2x2 pixels, got shape {image.shape}"
        )
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    height, width = image.shape
    inside = (x >= 0.0) & (x <= width - 1) & (y >= 0.0) & (y <= height - 1)
    all_inside = bool(inside.all())
    if not all_inside:
        x = np.where(inside, x, 0.0)
        y = np.where(inside, y, 0.0)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    xi = x0.astype(np.intp)
    yi = y0.astype(np.intp)
    # On the last column or row, interpolate from the cell before it with weight 1.
    last_x = xi >= width - 1
    if last_x.any():
        xi = np.where(last_x, width - 2, xi)
        fx = np.where(last_x, 1.0, fx)
    last_y = yi >= height - 1
    if last_y.any():
        yi = np.where(last_y, height - 2, yi)
        fy = np.where(last_y, 1.0, fy)
    flat = image.ravel()
    i00 = yi * width + xi
    v00 = flat[i00].astype(np.float64, copy=False)
    v01 = flat[i00 + 1].astype(np.float64, copy=False)
    v10 = flat[i00 + width].astype(np.float64, copy=False)
    v11 = flat[i00 + width + 1].astype(np.float64, copy=False)
    top = v00 + (v01 - v00) * fx
    bottom = v10 + (v11 - v10) * fx
    values = top + (bottom - top) * fy
    if not all_inside:
        values = np.where(inside, values, np.nan)
    return values, inside


def _check_image(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"{name} must be a 2-D grey image, got shape {image.shape}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got shape {image.shape}")
    if image.dtype.kind not in "uif":
        raise ValueError(f"{name} must have a real numeric dtype, got {image.dtype}")
    return image


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {points.shape}")
    return points



# Status codes as plain ints for the kernel (the values of LsmStatus).
_CONVERGED = 0
_DIVERGED = 1
_MAX_ITER = 2
_LOW_TEXTURE = 3
_OUT_OF_IMAGE = 4


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _sample_patch(images, t, a0, a1, a2, b0, b1, b2, half, out):  # pragma: no cover - numba
    """Sample ``images[t]`` bilinearly on the affinely mapped patch grid with a one-pixel border
    (``out`` is (2 half + 3)²); False if a sample falls outside the image (as
    :func:`sample_bilinear`: ``[0, W-1] x [0, H-1]``, the last row and column interpolated from
    the cell before them)."""
    height = images.shape[1]
    width = images.shape[2]
    ext = 2 * half + 3
    # The grid's extremes are its corners: when they keep clear of the last row and column, no
    # sample needs a bounds test, the last-cell rule or floor() (truncation is floor there).
    reach_x = abs(a1) * (half + 1.0) + abs(a2) * (half + 1.0)
    reach_y = abs(b1) * (half + 1.0) + abs(b2) * (half + 1.0)
    margin = 1e-6
    if (
        a0 - reach_x >= margin
        and a0 + reach_x <= width - 1 - margin
        and b0 - reach_y >= margin
        and b0 + reach_y <= height - 1 - margin
    ):
        for r in range(ext):
            v = r - half - 1.0
            row_x = a0 + a2 * v
            row_y = b0 + b2 * v
            for c in range(ext):
                u = c - half - 1.0
                x = row_x + a1 * u
                y = row_y + b1 * u
                xi = int(x)
                yi = int(y)
                fx = x - xi
                fy = y - yi
                v00 = float(images[t, yi, xi])
                v01 = float(images[t, yi, xi + 1])
                v10 = float(images[t, yi + 1, xi])
                v11 = float(images[t, yi + 1, xi + 1])
                top = v00 + (v01 - v00) * fx
                bottom = v10 + (v11 - v10) * fx
                out[r, c] = top + (bottom - top) * fy
        return True
    for r in range(ext):
        v = r - half - 1.0
        row_x = a0 + a2 * v
        row_y = b0 + b2 * v
        for c in range(ext):
            u = c - half - 1.0
            x = row_x + a1 * u
            y = row_y + b1 * u
            if not (x >= 0.0 and x <= width - 1 and y >= 0.0 and y <= height - 1):
                return False
            xf = np.floor(x)
            yf = np.floor(y)
            fx = x - xf
            fy = y - yf
            xi = int(xf)
            yi = int(yf)
            if xi >= width - 1:
                xi = width - 2
                fx = 1.0
            if yi >= height - 1:
                yi = height - 2
                fy = 1.0
            v00 = float(images[t, yi, xi])
            v01 = float(images[t, yi, xi + 1])
            v10 = float(images[t, yi + 1, xi])
            v11 = float(images[t, yi + 1, xi + 1])
            top = v00 + (v01 - v00) * fx
            bottom = v10 + (v11 - v10) * fx
            out[r, c] = top + (bottom - top) * fy
    return True


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _cubic_at(img, xi, yi, tx, ty):  # pragma: no cover - numba
    """Keys' cubic convolution (a = -1/2) of ``img`` at ``(xi + tx, yi + ty)``, 0 <= t <= 1,
    from the 4x4 pixels ``xi-1..xi+2`` x ``yi-1..yi+2`` (weights doubled, hence the 1/4)."""
    tx2 = tx * tx
    tx3 = tx2 * tx
    ty2 = ty * ty
    ty3 = ty2 * ty
    wx0 = 2.0 * tx2 - tx3 - tx
    wx1 = 3.0 * tx3 - 5.0 * tx2 + 2.0
    wx2 = 4.0 * tx2 - 3.0 * tx3 + tx
    wx3 = tx3 - tx2
    wy0 = 2.0 * ty2 - ty3 - ty
    wy1 = 3.0 * ty3 - 5.0 * ty2 + 2.0
    wy2 = 4.0 * ty2 - 3.0 * ty3 + ty
    wy3 = ty3 - ty2
    x0 = xi - 1
    y0 = yi - 1
    line0 = (
        wx0 * float(img[y0, x0])
        + wx1 * float(img[y0, x0 + 1])
        + wx2 * float(img[y0, x0 + 2])
        + wx3 * float(img[y0, x0 + 3])
    )
    line1 = (
        wx0 * float(img[y0 + 1, x0])
        + wx1 * float(img[y0 + 1, x0 + 1])
        + wx2 * float(img[y0 + 1, x0 + 2])
        + wx3 * float(img[y0 + 1, x0 + 3])
    )
    line2 = (
        wx0 * float(img[y0 + 2, x0])
        + wx1 * float(img[y0 + 2, x0 + 1])
        + wx2 * float(img[y0 + 2, x0 + 2])
        + wx3 * float(img[y0 + 2, x0 + 3])
    )
    line3 = (
        wx0 * float(img[y0 + 3, x0])
        + wx1 * float(img[y0 + 3, x0 + 1])
        + wx2 * float(img[y0 + 3, x0 + 2])
        + wx3 * float(img[y0 + 3, x0 + 3])
    )
    return 0.25 * (wy0 * line0 + wy1 * line1 + wy2 * line2 + wy3 * line3)


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _sample_patch_cubic(images, t, a0, a1, a2, b0, b1, b2, half, out):  # pragma: no cover
    """Sample ``images[t]`` by cubic convolution on the affinely mapped patch grid with a
    one-pixel border (``out`` is (2 half + 3)²); False if a sample falls outside
    ``[1, W-2] x [1, H-2]``, where the 4x4 neighbourhood exists (on the last row or column
    inside, the cell before it is used with t = 1)."""
    height = images.shape[1]
    width = images.shape[2]
    img = images[t]
    ext = 2 * half + 3
    # The grid's extremes are its corners: when they keep clear of the limits, no sample needs
    # a bounds test, the last-cell rule or floor() (truncation is floor there).
    reach_x = (abs(a1) + abs(a2)) * (half + 1.0)
    reach_y = (abs(b1) + abs(b2)) * (half + 1.0)
    margin = 1e-6
    if (
        a0 - reach_x >= 1.0 + margin
        and a0 + reach_x <= width - 2 - margin
        and b0 - reach_y >= 1.0 + margin
        and b0 + reach_y <= height - 2 - margin
    ):
        for r in range(ext):
            v = r - half - 1.0
            row_x = a0 + a2 * v
            row_y = b0 + b2 * v
            for c in range(ext):
                u = c - half - 1.0
                x = row_x + a1 * u
                y = row_y + b1 * u
                xi = int(x)
                yi = int(y)
                out[r, c] = _cubic_at(img, xi, yi, x - xi, y - yi)
        return True
    for r in range(ext):
        v = r - half - 1.0
        row_x = a0 + a2 * v
        row_y = b0 + b2 * v
        for c in range(ext):
            u = c - half - 1.0
            x = row_x + a1 * u
            y = row_y + b1 * u
            if not (x >= 1.0 and x <= width - 2 and y >= 1.0 and y <= height - 2):
                return False
            xi = int(np.floor(x))
            yi = int(np.floor(y))
            tx = x - xi
            ty = y - yi
            if xi >= width - 2:
                xi = width - 3
                tx = 1.0
            if yi >= height - 2:
                yi = height - 3
                ty = 1.0
            out[r, c] = _cubic_at(img, xi, yi, tx, ty)
    return True


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _sample_template(images, t, tx, ty, half, out):  # pragma: no cover - numba
    """The template patch (with its border) around ``(tx, ty)`` of ``images[t]``: copied at a
    whole-pixel position, else by cubic convolution; False if it leaves the image."""
    xi = int(np.floor(tx))
    yi = int(np.floor(ty))
    if xi != tx or yi != ty:
        return _sample_patch_cubic(images, t, tx, 1.0, 0.0, ty, 0.0, 1.0, half, out)
    ext = 2 * half + 3
    # Whole pixels need no neighbours: the patch must lie within [0, W-1] x [0, H-1].
    if xi - half - 1 < 0 or yi - half - 1 < 0:
        return False
    if xi + half + 1 > images.shape[2] - 1 or yi + half + 1 > images.shape[1] - 1:
        return False
    for r in range(ext):
        for c in range(ext):
            out[r, c] = float(images[t, yi - half - 1 + r, xi - half - 1 + c])
    return True


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _gradients(patch_ext, centre, grad_u, grad_v):  # pragma: no cover - numba
    """Centre values and central-difference gradients (flattened, row-major) of a patch sampled
    with a one-pixel border."""
    side = patch_ext.shape[0] - 2
    for r in range(side):
        for c in range(side):
            p = r * side + c
            centre[p] = patch_ext[r + 1, c + 1]
            grad_u[p] = 0.5 * (patch_ext[r + 1, c + 2] - patch_ext[r + 1, c])
            grad_v[p] = 0.5 * (patch_ext[r + 2, c + 1] - patch_ext[r, c + 1])


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _fill_design(design, g0, gx, gy, r1, uu, vv, radiometric):  # pragma: no cover - numba
    """Transposed design matrix (rows da0, da1, da2, db0, db1, db2[, dr0, dr1]) of one patch."""
    for p in range(uu.shape[0]):
        sx = r1 * gx[p]
        sy = r1 * gy[p]
        design[0, p] = sx
        design[1, p] = sx * uu[p]
        design[2, p] = sx * vv[p]
        design[3, p] = sy
        design[4, p] = sy * uu[p]
        design[5, p] = sy * vv[p]
        if radiometric:
            design[6, p] = 1.0
            design[7, p] = g0[p]


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _normal_equations(design, n_par, resid, normal, rhs, weights, weighted):  # pragma: no cover
    """``normal = A P Aᵀ`` and ``rhs = A P resid`` for the first ``n_par`` rows of ``design``,
    ``P`` the diagonal of ``weights`` where ``weighted`` (else the identity)."""
    m = design.shape[1]
    if weighted:
        for j in range(n_par):
            for k in range(j, n_par):
                s = 0.0
                for p in range(m):
                    s += design[j, p] * design[k, p] * weights[p]
                normal[j, k] = s
                normal[k, j] = s
            s = 0.0
            for p in range(m):
                s += design[j, p] * resid[p] * weights[p]
            rhs[j] = s
        return
    for j in range(n_par):
        for k in range(j, n_par):
            s = 0.0
            for p in range(m):
                s += design[j, p] * design[k, p]
            normal[j, k] = s
            normal[k, j] = s
        s = 0.0
        for p in range(m):
            s += design[j, p] * resid[p]
        rhs[j] = s


@njit(cache=True, nogil=True, error_model="numpy")
def _cholesky(a, n, low):  # pragma: no cover - numba
    """Cholesky factor of the leading n x n block of ``a`` into ``low``; False unless positive
    definite (a singular normal matrix)."""
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        low[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = s / d
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _cholesky_solve(low, n, b, x):  # pragma: no cover - numba
    """Solve ``L Lᵀ x = b`` for the leading n entries."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= low[i, k] * x[k]
        x[i] = s / low[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= low[k, i] * x[k]
        x[i] = s / low[i, i]


@njit(cache=True, nogil=True, error_model="numpy")
def _jacobi_condition(work, n):  # pragma: no cover - numba
    """Condition number of the symmetric n x n matrix ``work`` (destroyed) from its cyclic
    Jacobi eigenvalues; inf unless it is positive definite."""
    for _sweep in range(60):
        off = 0.0
        total = 0.0
        for j in range(n):
            total += work[j, j] * work[j, j]
            for k in range(j + 1, n):
                off += work[j, k] * work[j, k]
        if off <= 1e-34 * total:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = work[p, q]
                if apq == 0.0:
                    continue
                theta = (work[q, q] - work[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    if k != p and k != q:
                        akp = work[k, p]
                        akq = work[k, q]
                        work[k, p] = c * akp - s * akq
                        work[p, k] = work[k, p]
                        work[k, q] = s * akp + c * akq
                        work[q, k] = work[k, q]
                work[p, p] -= t * apq
                work[q, q] += t * apq
                work[p, q] = 0.0
                work[q, p] = 0.0
    lo = np.inf
    hi = -np.inf
    for j in range(n):
        lo = min(lo, work[j, j])
        hi = max(hi, work[j, j])
    if not lo > 0.0:
        return np.inf
    return hi / lo


@njit(cache=True, nogil=True, error_model="numpy")
def _condition(normal, n, limit, work, low, z):  # pragma: no cover - numba
    """Condition number of the column-equilibrated symmetric n x n matrix, or a bound of it that
    settles the comparison with ``limit``; inf where a diagonal entry is not positive.

    With unit diagonal, 1 <= lambda_max <= n and trace(A^-1) / n <= 1 / lambda_min <=
    trace(A^-1), so ``trace(A^-1)`` (from the Cholesky factor) brackets the condition number
    within a factor n²; only inside that bracket (or without a factor) Jacobi decides.
    """
    for j in range(n):
        if not normal[j, j] > 0.0:
            return np.inf
    for j in range(n):
        for k in range(n):
            work[j, k] = normal[j, k] / np.sqrt(normal[j, j] * normal[k, k])
            if not np.isfinite(work[j, k]):
                return np.inf
    if _cholesky(work, n, low):
        # trace(A^-1) = ||L^-1||_F^2, column by column of L^-1.
        trace_inv = 0.0
        for j in range(n):
            for i in range(j, n):
                s = 1.0 if i == j else 0.0
                for k in range(j, i):
                    s -= low[i, k] * z[k]
                z[i] = s / low[i, i]
                trace_inv += z[i] * z[i]
        upper = n * trace_inv
        lower = trace_inv / n
        if upper <= limit:
            return upper
        if lower > limit:
            return lower
    return _jacobi_condition(work, n)


@njit(cache=True, nogil=True, error_model="numpy")
def _add_line(normal, rhs, la, lb, weight, resid):  # pragma: no cover
    """Add to the normal equations the observation ``la da0 + lb db0 = resid`` of ``weight``
    (a match's distance from its epipolar line, the shifts at indices 0 and 3)."""
    normal[0, 0] += weight * la * la
    normal[0, 3] += weight * la * lb
    normal[3, 0] += weight * la * lb
    normal[3, 3] += weight * lb * lb
    rhs[0] += weight * la * resid
    rhs[3] += weight * lb * resid


#: Shape parameters (a1, a2, b1, b2) in the parameter vector, and the shift each belongs to.
_SHAPE = (1, 2, 4, 5)
_SHAPE_SHIFT = (0, 0, 3, 3)


@njit(cache=True, nogil=True, error_model="numpy")
def _hold_shape(normal, n_par, min_extent, work, low, unit, col, free):  # pragma: no cover
    """Mark in ``free`` the parameters to adjust; return their number.

    A shape parameter is held (not adjusted) when the template determines it only through the
    profiles of its edges: its information conditional on all other parameters, divided by the
    information of its shift, is the mean square distance (px²) of the gradient energy from
    where the other parameters explain it -- for texture a good part of the patch's variance
    of u or v (19 px² for a 15x15 patch; 5-15 px² on the studio texture), but only an edge's
    blur width squared (< 1 px²) for the scale across a straight edge, where a scale would
    stand in for a difference in blur (and move the patch centre of an off-centre corner by the
    scale error times its distance).
    """
    for j in range(8):
        free[j] = j < n_par
    if not min_extent > 0.0:
        return n_par
    for j in range(n_par):
        for k in range(n_par):
            work[j, k] = normal[j, k] / np.sqrt(normal[j, j] * normal[k, k])
    held = 0
    if not _cholesky(work, n_par, low):
        for j in _SHAPE:
            free[j] = False
        return n_par - 4
    for s in range(4):
        j = _SHAPE[s]
        for k in range(n_par):
            unit[k] = 0.0
        unit[j] = 1.0
        _cholesky_solve(low, n_par, unit, col)
        # 1 / Q_jj = N_jj / Qs_jj with Qs the inverse of the equilibrated matrix.
        spread = normal[j, j] / (col[j] * normal[_SHAPE_SHIFT[s], _SHAPE_SHIFT[s]])
        if not spread >= min_extent * min_extent:
            free[j] = False
            held += 1
    return n_par - held


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _lsm_kernel(
    templates,
    per_point,
    template_offset,
    search,
    search_offset,
    search_shape,
    template_pts,
    initial_pts,
    init_linear,
    half,
    radiometric,
    max_iter,
    tol,
    max_shift,
    min_texture,
    max_condition,
    min_shape_extent,
    weight_rows,
    weighted,
    lines,
    line_weight,
    out_affine,
    out_radio,
    out_sigma0,
    out_cov,
    out_held,
    status,
    iterations,
):  # pragma: no cover - numba
    """All points of one :func:`lsm_match` call, one after the other (see its Notes)."""
    n = template_pts.shape[0]
    side = 2 * half + 1
    ext = side + 2
    m = side * side
    n_par = 8 if radiometric else 6
    # The images may be crops: offsets (x, y) of their first pixel, and the full search image's
    # (height, width) for the test of the matched point.
    tox = template_offset[0]
    toy = template_offset[1]
    sox = search_offset[0]
    soy = search_offset[1]
    s_height = search_shape[0]
    s_width = search_shape[1]
    uu = np.empty(m)
    vv = np.empty(m)
    for p in range(m):
        uu[p] = p % side - half
        vv[p] = p // side - half
    patch_ext = np.empty((ext, ext))
    f = np.empty(m)
    g0 = np.empty(m)
    gx = np.empty(m)
    gy = np.empty(m)
    resid = np.empty(m)
    design = np.zeros((8, m))
    normal = np.zeros((8, 8))
    low = np.zeros((8, 8))
    work = np.zeros((8, 8))
    rhs = np.zeros(8)
    dx = np.zeros(8)
    unit = np.zeros(8)
    col = np.zeros(8)
    free = np.ones(8, dtype=np.bool_)
    for i in range(n):
        status[i] = -1
        iterations[i] = 0
        t = i if per_point else 0
        # One row of weights for all points, or one per point.
        weights = weight_rows[i if weight_rows.shape[0] > 1 else 0]
        tx = template_pts[i, 0]
        ty = template_pts[i, 1]
        x0 = initial_pts[i, 0]
        y0 = initial_pts[i, 1]
        if not (np.isfinite(tx) and np.isfinite(ty) and np.isfinite(x0) and np.isfinite(y0)):
            status[i] = _OUT_OF_IMAGE
            continue
        if not _sample_template(templates, t, tx - tox, ty - toy, half, patch_ext):
            status[i] = _OUT_OF_IMAGE
            continue

        # Texture test on the template patch: weakest gradient direction, then the condition
        # of the normal matrix the template alone would give.
        _gradients(patch_ext, f, gx, gy)
        sxx = 0.0
        syy = 0.0
        sxy = 0.0
        f_mean = 0.0
        for p in range(m):
            sxx += gx[p] * gx[p]
            syy += gy[p] * gy[p]
            sxy += gx[p] * gy[p]
            f_mean += f[p]
        sxx /= m
        syy /= m
        sxy /= m
        f_mean /= m
        min_eig = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
        if np.sqrt(max(min_eig, 0.0)) < min_texture:
            status[i] = _LOW_TEXTURE
            continue
        _fill_design(design, f, gx, gy, 1.0, uu, vv, radiometric)
        _normal_equations(design, n_par, f, normal, rhs, weights, weighted)
        if _condition(normal, n_par, max_condition, work, low, col) > max_condition:
            status[i] = _LOW_TEXTURE
            continue
        f_var = 0.0
        for p in range(m):
            f_var += (f[p] - f_mean) ** 2
        f_std = np.sqrt(f_var / m)
        n_free = _hold_shape(normal, n_par, min_shape_extent, work, low, unit, col, free)
        for j in range(4):
            out_held[i, j] = not free[_SHAPE[j]]

        # The geometric constraint: the match's distance from its line (la x + lb y + lc = 0,
        # la^2 + lb^2 = 1) is one more observation, of weight line_weight; the start goes onto
        # the line.
        la = lines[i, 0]
        lb = lines[i, 1]
        lc = lines[i, 2]
        constrained = line_weight > 0.0 and np.isfinite(la) and np.isfinite(lb) \
            and np.isfinite(lc)
        if constrained:
            off_line = la * x0 + lb * y0 + lc
            x0 -= off_line * la
            y0 -= off_line * lb
        a0 = x0
        a1 = init_linear[i, 0]
        a2 = init_linear[i, 1]
        b0 = y0
        b1 = init_linear[i, 2]
        b2 = init_linear[i, 3]
        r0 = 0.0
        r1 = 1.0
        prev_step = np.inf
        prev_dx0 = 0.0
        prev_dx1 = 0.0
        growing = 0
        released = False
        result = -1
        for _it in range(max_iter):
            # Bilinear resampling while only the shifts move (it is cheaper, and its kinks are
            # tamed by the step halving), cubic convolution for the full adjustment.
            if released or prev_step < _RELEASE_STEP:
                inside = _sample_patch_cubic(
                    search, 0, a0 - sox, a1, a2, b0 - soy, b1, b2, half, patch_ext
                )
            else:
                inside = _sample_patch(
                    search, 0, a0 - sox, a1, a2, b0 - soy, b1, b2, half, patch_ext
                )
            if not inside:
                result = _OUT_OF_IMAGE
                break
            _gradients(patch_ext, g0, gx, gy)
            # [gx, gy] = [gu, gv] J^-1 with J = [[a1, a2], [b1, b2]].
            det = a1 * b2 - a2 * b1
            inv00 = b2 / det
            inv01 = -a2 / det
            inv10 = -b1 / det
            inv11 = a1 / det
            for p in range(m):
                gu = gx[p]
                gv = gy[p]
                gx[p] = gu * inv00 + gv * inv10
                gy[p] = gu * inv01 + gv * inv11
            # Far from the match only the shifts are adjusted, the radiometry set by matching
            # grey-value means and spreads; all parameters once a shift step is small.
            if prev_step < _RELEASE_STEP:
                released = True
            if radiometric and not released:
                g_mean = 0.0
                for p in range(m):
                    g_mean += g0[p]
                g_mean /= m
                g_var = 0.0
                for p in range(m):
                    g_var += (g0[p] - g_mean) ** 2
                spread = np.sqrt(g_var / m)
                r1 = f_std / spread if spread > 0.0 else 1.0
                r0 = f_mean - r1 * g_mean
            for p in range(m):
                resid[p] = f[p] - (r0 + r1 * g0[p])
            for j in range(8):
                dx[j] = 0.0
            solved = True
            if released:
                _fill_design(design, g0, gx, gy, r1, uu, vv, radiometric)
                _normal_equations(design, n_par, resid, normal, rhs, weights, weighted)
                for j in range(n_par):
                    if not free[j]:
                        for k in range(n_par):
                            normal[j, k] = 0.0
                            normal[k, j] = 0.0
                        normal[j, j] = 1.0
                        rhs[j] = 0.0
                if constrained:
                    _add_line(normal, rhs, la, lb, line_weight, -(la * a0 + lb * b0 + lc))
                solved = _cholesky(normal, n_par, low)
                if solved:
                    _cholesky_solve(low, n_par, rhs, dx)
            else:
                n00 = 0.0
                n01 = 0.0
                n11 = 0.0
                c0 = 0.0
                c1 = 0.0
                for p in range(m):
                    sx = r1 * gx[p]
                    sy = r1 * gy[p]
                    wp = weights[p] if weighted else 1.0
                    n00 += wp * sx * sx
                    n01 += wp * sx * sy
                    n11 += wp * sy * sy
                    c0 += wp * sx * resid[p]
                    c1 += wp * sy * resid[p]
                if constrained:
                    r_line = -(la * a0 + lb * b0 + lc)
                    n00 += line_weight * la * la
                    n01 += line_weight * la * lb
                    n11 += line_weight * lb * lb
                    c0 += line_weight * la * r_line
                    c1 += line_weight * lb * r_line
                det_n = n00 * n11 - n01 * n01
                solved = n00 > 0.0 and det_n > 0.0
                if solved:
                    dx[0] = (n11 * c0 - n01 * c1) / det_n
                    dx[3] = (n00 * c1 - n01 * c0) / det_n
            iterations[i] += 1

            bad = not solved
            for j in range(n_par):
                if not np.isfinite(dx[j]):
                    bad = True
            if bad:
                for j in range(8):
                    dx[j] = 0.0
            # Bilinear resampling kinks the cost at whole-pixel shifts, where Gauss-Newton
            # overshoots and alternates: halve a step that reverses the previous shift step.
            if dx[0] * prev_dx0 + dx[3] * prev_dx1 < 0.0:
                for j in range(8):
                    dx[j] *= 0.5
            prev_dx0 = dx[0]
            prev_dx1 = dx[3]
            a0 += dx[0]
            a1 += dx[1]
            a2 += dx[2]
            b0 += dx[3]
            b1 += dx[4]
            b2 += dx[5]
            if radiometric:
                r0 += dx[6]
                r1 += dx[7]
            step = np.hypot(dx[0], dx[3])
            moved = np.hypot(a0 - x0, b0 - y0)
            sq = a1 * a1 + a2 * a2 + b1 * b1 + b2 * b2
            det_new = a1 * b2 - a2 * b1
            root = np.sqrt(max(sq * sq - 4.0 * det_new * det_new, 0.0))
            s_min = np.sqrt(max(0.5 * (sq - root), 0.0))
            s_max = np.sqrt(0.5 * (sq + root))
            if step > prev_step and step > 1.0:
                growing += 1
            else:
                growing = 0
            prev_step = step
            if not bad and (a0 < 0.0 or a0 > s_width - 1 or b0 < 0.0 or b0 > s_height - 1):
                result = _OUT_OF_IMAGE
                break
            if (
                bad
                or moved > max_shift
                or det_new <= 0.0
                or s_min < _MIN_SCALE
                or s_max > _MAX_SCALE
                or growing >= _MAX_GROWING_STEPS
            ):
                result = _DIVERGED
                break
            if released and step < tol:
                # Residuals after the last update, sigma0 and the shift block of N^-1.
                ssq = 0.0
                for p in range(m):
                    e = resid[p]
                    for j in range(n_par):
                        e -= dx[j] * design[j, p]
                    ssq += (weights[p] if weighted else 1.0) * e * e
                redundancy = m - n_free
                if constrained:
                    # The line's residual after the last update (a0, b0 include it).
                    e = la * a0 + lb * b0 + lc
                    ssq += line_weight * e * e
                    redundancy += 1
                sigma0_sq = ssq / redundancy
                for j in range(n_par):
                    unit[j] = 0.0
                unit[0] = 1.0
                _cholesky_solve(low, n_par, unit, col)
                q00 = col[0]
                q01 = col[3]
                unit[0] = 0.0
                unit[3] = 1.0
                _cholesky_solve(low, n_par, unit, col)
                q11 = col[3]
                out_affine[i, 0] = a0
                out_affine[i, 1] = a1
                out_affine[i, 2] = a2
                out_affine[i, 3] = b0
                out_affine[i, 4] = b1
                out_affine[i, 5] = b2
                out_radio[i, 0] = r0
                out_radio[i, 1] = r1
                out_sigma0[i] = np.sqrt(sigma0_sq)
                out_cov[i, 0, 0] = sigma0_sq * q00
                out_cov[i, 0, 1] = sigma0_sq * q01
                out_cov[i, 1, 0] = sigma0_sq * q01
                out_cov[i, 1, 1] = sigma0_sq * q11
                result = _CONVERGED
                break
        status[i] = _MAX_ITER if result < 0 else result


def _crop(image: np.ndarray, pts: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``image`` within ``margin`` px of the finite ``pts`` as C-contiguous float64,
    and the (x, y) offset of its first pixel. Its borders are the image's wherever a patch can
    reach them, so tests against the crop are tests against the image."""
    height, width = image.shape
    if len(pts) == 1:
        x, y = float(pts[0, 0]), float(pts[0, 1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return np.zeros((2, 2)), np.zeros(2, dtype=np.int64)
        lo_x, lo_y, hi_x, hi_y = x - margin, y - margin, x + margin, y + margin
    else:
        good = pts[np.isfinite(pts).all(axis=1)]
        if not len(good):
            return np.zeros((2, 2)), np.zeros(2, dtype=np.int64)
        lo_x, lo_y = (good.min(axis=0) - margin).tolist()
        hi_x, hi_y = (good.max(axis=0) + margin).tolist()
    x0 = min(max(math.floor(max(lo_x, -1.0)), 0), width - 2)
    y0 = min(max(math.floor(max(lo_y, -1.0)), 0), height - 2)
    x1 = max(min(math.ceil(min(hi_x, width)), width - 1), x0 + 1)
    y1 = max(min(math.ceil(min(hi_y, height)), height - 1), y0 + 1)
    crop = np.ascontiguousarray(image[y0 : y1 + 1, x0 : x1 + 1], dtype=np.float64)
    return crop, np.array([x0, y0], dtype=np.int64)


def start_affine(linear: np.ndarray) -> np.ndarray:
    """``initial_affine`` rows (N, 6) ``(a0, a1, a2, b0, b1, b2)`` for :func:`lsm_match` from
    linear parts (N, 4) ``(a1, a2, b1, b2)`` (the shift comes from ``initial_pts``)."""
    linear = np.asarray(linear, dtype=float)
    out = np.zeros((len(linear), 6))
    out[:, [1, 2, 4, 5]] = linear
    return out


def gaussian_weights(half_size: int, sigma: float) -> np.ndarray:
    """Observation weights for :func:`lsm_match`: a Gaussian of ``sigma`` px around the patch
    centre, shape ``(2 half_size + 1,) * 2``, peak 1."""
    if isinstance(half_size, bool) or not isinstance(half_size, (int, np.integer)) \
            or half_size < 1:
        raise ValueError(f"half_size must be a positive int, got {half_size!r}")
    if not np.isfinite(sigma) or sigma <= 0:
        raise ValueError(f"sigma must be a positive number, got {sigma!r}")
    u = np.arange(-half_size, half_size + 1, dtype=float)
    g = np.exp(-0.5 * (u / sigma) ** 2)
    return np.outer(g, g)


def compile_kernels() -> float:
    """Compile the LSM kernels (or load them from numba's cache) with one small match; the
    seconds it took. ``make setup`` runs it in a process of its own, so that every later
    process loads the same machine code from the cache: a kernel compiled in the process that
    runs it gives results differing in the last bit from the cached one (``fastmath``'s
    reassociation; on one of 07_01's matches, 1.8e-15 px), which the tracker's feedback from
    the fit amplifies into different tracks, so a first run after a fresh checkout would not
    repeat."""
    import time

    t0 = time.perf_counter()
    tile = np.random.default_rng(0).integers(0, 255, (1, 41, 41), dtype=np.uint8)
    lsm_match(tile, tile[0], [[20.0, 20.0]], [[20.0, 20.0]])
    seconds = time.perf_counter() - t0
    logger.info("lsm_match first call (numba compile or cache load): %.2f s", seconds)
    return seconds


def lsm_match(
    template: np.ndarray,
    search: np.ndarray,
    template_pts: np.ndarray,
    initial_pts: np.ndarray,
    *,
    half_size: int = 7,
    radiometric: bool = True,
    max_iter: int = 30,
    tol: float = 0.01,
    max_shift: float | None = None,
    initial_affine: np.ndarray | None = None,
    min_texture: float = 2.0,
    max_condition: float = 1e8,
    min_shape_extent: float = 1.0,
    weights: np.ndarray | None = None,
    epipolar: np.ndarray | None = None,
    epipolar_weight: float = 0.0,
) -> LsmResult:
    """Match template patches into a search image by least squares matching.

    Parameters
    ----------
    template : ndarray of shape (H, W) or (N, h, w)
        Grey template image (uint8 or float), or a stack of N grey images, one per point (e.g.
        reference patches); each point's patch is then taken from its own image.
    search : ndarray of shape (H', W')
        Grey search image (it may differ from the template in size and dtype).
    template_pts : ndarray of shape (N, 2)
        ``(x, y)`` centres of the patches in the template, or with a stack in each point's own
        template image (sub-pixel allowed; the template is then resampled by cubic
        convolution). NaN rows are missing points and get OUT_OF_IMAGE.
    initial_pts : ndarray of shape (N, 2)
        Start positions of the template points in the search image.
    half_size : int
        Patch half size; the patch is ``2 * half_size + 1`` pixels square (15x15 by default).
    radiometric : bool
        Estimate the radiometric shift and scale ``(r0, r1)`` as well.
    max_iter : int
        Most Gauss-Markov iterations per point.
    tol : float
        Convergence threshold (px) on the length of the shift update ``(da0, db0)``.
    max_shift : float, optional
        Largest distance (px) a point may move from its start before it is declared DIVERGED;
        defaults to ``half_size``.
    initial_affine : ndarray of shape (N, 6) or (6,), optional
        Start values ``(a0, a1, a2, b0, b1, b2)``, e.g. ``LsmResult.affine`` of a previous match.
        Only the linear part ``(a1, a2, b1, b2)`` is used (the shift comes from
        ``initial_pts``); NaN rows start from the identity.
    min_texture : float
        Least RMS template gradient (grey levels per px) in the weakest direction (the square
        root of the structure tensor's smaller eigenvalue); below it the point is LOW_TEXTURE.
        Image noise of standard deviation s alone gives about ``s / sqrt(2)``.
    max_condition : float
        Largest condition number of the (column-equilibrated) normal matrix built from the
        template before the point is LOW_TEXTURE.
    min_shape_extent : float
        Least RMS extent (px) of the template structure that determines a shape parameter
        ``a1, a2, b1, b2``: the square root of the parameter's information, conditional on
        all others, over that of its shift. Texture filling a 15x15 patch gives about 3-4 px;
        the scale across a straight edge only its blur width (well under 1 px): such a
        parameter is held at its start value (``LsmResult.shape_held``), as fitting it would
        trade a difference in blur for a scale and, with the structure off the patch centre,
        move the matched point. 0 adjusts every shape parameter.
    weights : ndarray of shape (2 half_size + 1, 2 half_size + 1) or (N, ...), optional
        Weights of the patch's observations (the diagonal weight matrix ``P`` of the
        Gauss-Markov model: ``N = A^T P A``, ``sigma0^2 = v^T P v / r``), e.g.
        :func:`gaussian_weights` to let the centre of the patch, where the point is, count
        more than its rim, which may lie on another surface; one patch for all points, or a
        stack of N, one per point (e.g. a foreground mask times the Gaussian). Non-negative
        and finite, each patch scaled to mean 1 (so ``sigma0`` stays in grey levels per unit
        weight); None is unit weights.
    epipolar : ndarray of shape (N, 3), optional
        A line ``(a, b, c)`` per point, ``a x + b y + c = 0`` in the search image (any scale;
        e.g. ``F @ (x, y, 1)`` of the template point, its epipolar line): the match's
        distance from it is one more observation (Gruen and Baltsavias' geometrically
        constrained matching), of weight ``epipolar_weight``; the start goes onto the line.
        NaN rows are unconstrained.
    epipolar_weight : float
        The line's weight in the units of the patch weights (grey levels² per px²):
        ``(s_g / s_e)²`` states the line to be known to ``s_e`` px when the grey values are to
        ``s_g``; 0 (default) leaves the match unconstrained, and a large value (1e6 against
        a studio patch's 1e4-1e5 of shift information) holds it on the line. ``sigma0`` and
        ``cov_shift`` include the line (its residual, and one more observation).

    Returns
    -------
    LsmResult
        Matched points, parameters, precision and a status per point. Failures are reported
        in ``status``, never raised.

    Raises
    ------
    ValueError
        If an argument has the wrong shape, type or range.

    Notes
    -----
    Each iteration resamples the search image on the warped patch grid (with a one-pixel
    border), takes central differences there and turns them into image-axis gradients through
    the inverse of the affine map's linear part, builds the design matrix and
    solves the (weighted) normal equations (Cholesky). Until a point's shift step falls below 0.5 px only
    its shifts are adjusted, with the radiometry set by matching patch means and spreads (far
    from the match a fitted gain collapses and the affine shape is poorly linearised), on a
    bilinear resampling; then all parameters are released and the search image is resampled by
    cubic convolution (Keys, a = -1/2), whose smaller interpolation error halves the bias of
    the match (bilinear resampling blurs by an amount that varies with the sub-pixel phase).
    A sub-pixel template point is resampled the same way; at whole pixels the patch is read as
    it is. A shift step that reverses the previous one is halved (resampling kinks the cost at
    whole-pixel shifts, where Gauss-Newton would alternate). A point DIVERGES when its normal
    equations are singular, it moves more than ``max_shift``, the affine map flips or scales by
    more than a factor of two, or its shift steps (above 1 px) grow three times running.

    Before iterating, the template patch's own normal matrix decides which shape parameters
    are determinable (``min_shape_extent``; Gruen's test of parameter determinability): on a
    straight edge or a corner of flat regions the scale across an edge is fixed only by the
    edge's blur, and a fitted scale would absorb any difference in blur between the images
    (resampling, focus, motion), moving an off-centre corner by the scale error times its
    distance. Held parameters keep their start values and leave the adjustment; ``sigma0``
    counts only the adjusted ones. ``cov_shift`` is conditional on the held ones.

    A start far from the true match can converge to a wrong local minimum; such a match shows a
    ``sigma0`` well above that of good matches (a few times the image noise), which callers
    should threshold.

    The points are processed by a numba kernel, compiled once for float64 images and cached on
    disk, so only the very first call on a machine pays the compilation (several seconds). The
    images are converted to float64 as far as the points can reach (a patch's reach around
    them, plus ``max_shift`` in the search image), so any real dtype costs the same. The kernel
    releases the GIL: separate calls can run in threads.
    """
    template = np.asarray(template)
    stacked = template.ndim == 3
    if stacked:
        if template.shape[1] < 2 or template.shape[2] < 2:
            raise ValueError(
                f"template stack images must be at least 2x2 pixels, got shape {template.shape}"
            )
        if template.dtype.kind not in "uif":
            raise ValueError(f"template must have a real numeric dtype, got {template.dtype}")
    else:
        template = _check_image(template, "template")
    search = _check_image(search, "search")
    template_pts = _check_points(template_pts, "template_pts")
    initial_pts = _check_points(initial_pts, "initial_pts")
    if initial_pts.shape != template_pts.shape:
        raise ValueError(
            f"initial_pts must have the shape of template_pts {template_pts.shape}, got {initial_pts.shape}"
        )
    if stacked and template.shape[0] != template_pts.shape[0]:
        raise ValueError(
            f"a template stack needs one image per point: {template.shape[0]} images for "
            f"{template_pts.shape[0]} template_pts"
        )
    if isinstance(half_size, bool) or not isinstance(half_size, (int, np.integer)) or half_size < 1:
        raise ValueError(f"half_size must be a positive int, got {half_size!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    if not np.isfinite(tol) or tol <= 0:
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    if max_shift is None:
        max_shift = float(half_size)
    elif not np.isfinite(max_shift) or max_shift <= 0:
        raise ValueError(f"max_shift must be a positive number or None, got {max_shift!r}")
    if not np.isfinite(min_texture) or min_texture < 0:
        raise ValueError(f"min_texture must be a non-negative number, got {min_texture!r}")
    if not max_condition > 1:
        raise ValueError(f"max_condition must be a number above 1, got {max_condition!r}")
    if not np.isfinite(min_shape_extent) or min_shape_extent < 0:
        raise ValueError(
            f"min_shape_extent must be a non-negative number, got {min_shape_extent!r}"
        )

    n = template_pts.shape[0]
    if not np.isfinite(epipolar_weight) or epipolar_weight < 0:
        raise ValueError(f"epipolar_weight must be a non-negative number, got "
                         f"{epipolar_weight!r}")
    if epipolar is None or epipolar_weight == 0:
        line_rows = np.full((n, 3), np.nan)
    else:
        line_rows = np.array(epipolar, dtype=np.float64)
        if line_rows.shape != (n, 3):
            raise ValueError(f"epipolar must have shape ({n}, 3), got {line_rows.shape}")
        norm = np.hypot(line_rows[:, 0], line_rows[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            line_rows = np.where((norm > 0)[:, None], line_rows / norm[:, None], np.nan)
    n_par = 8 if radiometric else 6
    half_size = int(half_size)
    side = 2 * half_size + 1
    if side * side <= n_par:
        raise ValueError(f"half_size={half_size} gives too few pixels for {n_par} parameters")
    weighted = weights is not None
    if weighted:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (side, side) and w.shape != (n, side, side):
            raise ValueError(f"weights must have shape ({side}, {side}) or ({n}, {side}, {side}) "
                             f"for half_size={half_size} and {n} points, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights must be finite and non-negative")
        w = w.reshape(-1, side * side)
        if w.size and np.count_nonzero(w, axis=1).min() <= n_par:
            raise ValueError(f"weights: more than {n_par} pixels must have weight"
                             + (" in every point's patch" if len(w) > 1 else ""))
        w = np.ascontiguousarray(w / w.mean(axis=1, keepdims=True))
    else:
        w = np.ones((1, side * side))

    linear = np.empty((n, 4))
    linear[:] = (1.0, 0.0, 0.0, 1.0)
    if initial_affine is not None:
        init = np.asarray(initial_affine, dtype=np.float64)
        if init.shape == (6,):
            init = np.broadcast_to(init, (n, 6))
        if init.shape != (n, 6):
            raise ValueError(f"initial_affine must have shape (N, 6) or (6,), got {init.shape}")
        given = init[:, [1, 2, 4, 5]]
        ok = np.isfinite(given).all(axis=1)
        linear[ok] = given[ok]

    out_affine = np.full((n, 6), np.nan)
    out_radio = np.full((n, 2), np.nan)
    out_sigma0 = np.full(n, np.nan)
    out_cov = np.full((n, 2, 2), np.nan)
    out_held = np.zeros((n, 4), dtype=bool)
    status = np.empty(n, dtype=np.int8)
    iterations = np.zeros(n, dtype=np.int32)
    # The kernel reads float64 only (one compiled signature, and no conversion on each of the
    # 16 cubic taps): the images are converted, cropped to what the points can reach.
    if stacked:
        templates = np.ascontiguousarray(template, dtype=np.float64)
        template_offset = np.zeros(2, dtype=np.int64)
    else:
        crop, template_offset = _crop(template, template_pts, half_size + 4)
        templates = crop[None]
    # Samples of an iteration that is not yet diverged lie within max_shift of the start and
    # within the patch's reach under a linear part of singular values up to _MAX_SCALE (or the
    # start's), plus the interpolation's neighbours.
    spread = math.sqrt(2.0) * _MAX_SCALE
    if initial_affine is not None and n:
        spread = max(spread, float(np.abs(linear).reshape(n, 2, 2).sum(axis=2).max()))
    reach = (half_size + 1) * spread
    search_crop, search_offset = _crop(search, initial_pts, float(max_shift) + reach + 3.0)
    _lsm_kernel(
        templates,
        stacked,
        template_offset,
        search_crop[None],
        search_offset,
        np.array(search.shape, dtype=np.int64),
        np.ascontiguousarray(template_pts),
        np.ascontiguousarray(initial_pts),
        linear,
        half_size,
        bool(radiometric),
        int(max_iter),
        float(tol),
        float(max_shift),
        float(min_texture),
        float(max_condition),
        float(min_shape_extent),
        w,
        weighted,
        line_rows,
        float(epipolar_weight),
        out_affine,
        out_radio,
        out_sigma0,
        out_cov,
        out_held,
        status,
        iterations,
    )
    if logger.isEnabledFor(logging.DEBUG):
        counts = {s.name: int(np.sum(status == s)) for s in LsmStatus}
        logger.debug("lsm_match: %d points, %s", n, counts)
    return LsmResult(
        points=out_affine[:, [0, 3]],
        affine=out_affine,
        radiometric=out_radio,
        sigma0=out_sigma0,
        cov_shift=out_cov,
        status=status,
        iterations=iterations,
        shape_held=out_held,
    )
