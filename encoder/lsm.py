"""Least squares matching (LSM, Ackermann 1984; Gruen 1985), vectorised over many points.

A square patch of the template image around each point is matched into the search image by a
six-parameter affine map of patch-local coordinates ``(u, v)``::

    x' = a0 + a1 u + a2 v
    y' = b0 + b1 u + b2 v

and, optionally, a radiometric shift and scale, ``f(u, v) - e(u, v) = r0 + r1 g(x', y')``.
The observation equations are linearised with the gradients of the resampled search patch and
solved as a Gauss-Markov model (unit weights) for the parameter updates; the search image is
resampled bilinearly and the linearisation repeated until the shift update vanishes. ``(a0, b0)``
is then the position of the template point in the search image.

Pixel coordinates follow OpenCV: ``(x, y)`` = (column, row), pixel centres at integers.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["LsmResult", "LsmStatus", "lsm_match", "sample_bilinear"]

logger = logging.getLogger(__name__)

#: Smallest and largest singular value of the affine map's linear part before a match is
#: declared diverged (the patch shrank or grew by more than a factor of two).
_MIN_SCALE = 0.5
_MAX_SCALE = 2.0
#: Shift step (px) below which the affine shape parameters join the adjustment.
_RELEASE_STEP = 0.5
#: Consecutive growing shift updates (each above one pixel) that count as divergence.
_MAX_GROWING_STEPS = 3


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
    """The patch (or its one-pixel gradient border) left the template or the search image, or
    the point was missing (NaN)."""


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
    """

    points: np.ndarray
    affine: np.ndarray
    radiometric: np.ndarray
    sigma0: np.ndarray
    cov_shift: np.ndarray
    status: np.ndarray
    iterations: np.ndarray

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


def _gradients(patch_ext: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre values and central-difference gradients of patches sampled with a 1-px border."""
    centre = patch_ext[:, 1:-1, 1:-1]
    grad_u = 0.5 * (patch_ext[:, 1:-1, 2:] - patch_ext[:, 1:-1, :-2])
    grad_v = 0.5 * (patch_ext[:, 2:, 1:-1] - patch_ext[:, :-2, 1:-1])
    return centre, grad_u, grad_v


def _design(
    g0: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    r1: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    radiometric: bool,
) -> np.ndarray:
    """Transposed design matrices (n, 6 or 8, M): rows da0, da1, da2, db0, db1, db2[, dr0, dr1]."""
    n = g0.shape[0]
    n_par = 8 if radiometric else 6
    out = np.empty((n, n_par, u.size))
    sx = np.multiply(r1[:, None], gx.reshape(n, -1), out=out[:, 0])
    sy = np.multiply(r1[:, None], gy.reshape(n, -1), out=out[:, 3])
    uu = u.reshape(1, -1)
    vv = v.reshape(1, -1)
    np.multiply(sx, uu, out=out[:, 1])
    np.multiply(sx, vv, out=out[:, 2])
    np.multiply(sy, uu, out=out[:, 4])
    np.multiply(sy, vv, out=out[:, 5])
    if radiometric:
        out[:, 6] = 1.0
        out[:, 7] = g0.reshape(n, -1)
    return out


def _solve(normal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve batched normal equations; NaN rows where a matrix is singular."""
    try:
        return np.linalg.solve(normal, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(rhs.shape, np.nan)
        for i in range(normal.shape[0]):
            try:
                out[i] = np.linalg.solve(normal[i], rhs[i])
            except np.linalg.LinAlgError:
                continue
        return out


def _condition(normal: np.ndarray) -> np.ndarray:
    """Condition numbers of column-equilibrated symmetric matrices; inf where singular."""
    diag = np.einsum("nii->ni", normal)
    scale = 1.0 / np.sqrt(np.where(diag > 0.0, diag, np.inf))
    scaled = normal * scale[:, :, None] * scale[:, None, :]
    finite = np.isfinite(scaled).all(axis=(1, 2)) & (diag > 0.0).all(axis=1)
    cond = np.full(normal.shape[0], np.inf)
    if finite.any():
        eig = np.linalg.eigvalsh(scaled[finite])
        with np.errstate(divide="ignore"):
            cond[finite] = np.where(eig[:, 0] > 0.0, eig[:, -1] / eig[:, 0], np.inf)
    return cond


def _singular_values_2x2(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest singular value of [[a, b], [c, d]] elementwise."""
    s = a * a + b * b + c * c + d * d
    det = a * d - b * c
    root = np.sqrt(np.maximum(s * s - 4.0 * det * det, 0.0))
    return np.sqrt(np.maximum(0.5 * (s - root), 0.0)), np.sqrt(0.5 * (s + root))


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
) -> LsmResult:
    """Match template patches into a search image by least squares matching.

    Parameters
    ----------
    template, search : ndarray of shape (H, W) and (H', W')
        Grey images (uint8 or float; they may differ in size and dtype).
    template_pts : ndarray of shape (N, 2)
        ``(x, y)`` centres of the patches in the template (sub-pixel allowed; the template is
        resampled bilinearly). NaN rows are missing points and get OUT_OF_IMAGE.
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
    Each iteration resamples the search image bilinearly on the warped patch grid (with a
    one-pixel border), takes central differences there and turns them into image-axis gradients
    through the inverse of the affine map's linear part, builds the design matrix (unit weights)
    and solves the normal equations of all active points at once. Until a point's shift step
    falls below 0.5 px only its shifts are adjusted, with the radiometry set by matching patch
    means and spreads (far from the match a fitted gain collapses and the affine shape is
    poorly linearised); then all parameters are released. A shift step that reverses the
    previous one is halved (bilinear resampling kinks the cost at whole-pixel shifts, where
    Gauss-Newton would alternate). A point DIVERGES when its normal equations are singular, it
    moves more than ``max_shift``, the affine map flips or scales by more than a factor of two,
    or its shift steps (above 1 px) grow three times running.

    A start far from the true match can converge to a wrong local minimum; such a match shows a
    ``sigma0`` well above that of good matches (a few times the image noise), which callers
    should threshold.
    """
    template = _check_image(template, "template")
    search = _check_image(search, "search")
    template_pts = _check_points(template_pts, "template_pts")
    initial_pts = _check_points(initial_pts, "initial_pts")
    if initial_pts.shape != template_pts.shape:
        raise ValueError(
            f"initial_pts must have the shape of template_pts {template_pts.shape}, got {initial_pts.shape}"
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

    n = template_pts.shape[0]
    n_par = 8 if radiometric else 6
    half_size = int(half_size)
    side = 2 * half_size + 1
    n_obs = side * side
    if n_obs <= n_par:
        raise ValueError(f"half_size={half_size} gives too few pixels for {n_par} parameters")

    affine = np.empty((n, 6))
    affine[:, [0, 3]] = initial_pts
    affine[:, [1, 5]] = 1.0
    affine[:, [2, 4]] = 0.0
    if initial_affine is not None:
        init = np.asarray(initial_affine, dtype=np.float64)
        if init.shape == (6,):
            init = np.broadcast_to(init, (n, 6))
        if init.shape != (n, 6):
            raise ValueError(f"initial_affine must have shape (N, 6) or (6,), got {init.shape}")
        linear = init[:, [1, 2, 4, 5]]
        given = np.isfinite(linear).all(axis=1)
        affine[np.ix_(given, [1, 2, 4, 5])] = linear[given]
    radio = np.zeros((n, 2))
    radio[:, 1] = 1.0

    status = np.full(n, -1, dtype=np.int8)
    iterations = np.zeros(n, dtype=np.int32)
    out_points = np.full((n, 2), np.nan)
    out_affine = np.full((n, 6), np.nan)
    out_radio = np.full((n, 2), np.nan)
    out_sigma0 = np.full(n, np.nan)
    out_cov = np.full((n, 2, 2), np.nan)

    # Patch-local grid with a one-pixel border for central-difference gradients.
    r_ext = np.arange(-half_size - 1, half_size + 2, dtype=np.float64)
    v_ext, u_ext = np.meshgrid(r_ext, r_ext, indexing="ij")
    ext = side + 2
    basis = np.stack([np.ones(ext * ext), u_ext.ravel(), v_ext.ravel()])
    u_in = u_ext[1:-1, 1:-1]
    v_in = v_ext[1:-1, 1:-1]

    # Template patches and the texture test (before iterating).
    missing = ~np.isfinite(template_pts).all(axis=1) | ~np.isfinite(initial_pts).all(axis=1)
    f_ext, inside_t = sample_bilinear(
        template, template_pts[:, 0, None, None] + u_ext, template_pts[:, 1, None, None] + v_ext
    )
    outside = missing | ~inside_t.all(axis=(1, 2))
    status[outside] = LsmStatus.OUT_OF_IMAGE
    f, fu, fv = _gradients(np.where(np.isnan(f_ext), 0.0, f_ext))
    sxx = np.mean(fu * fu, axis=(1, 2))
    syy = np.mean(fv * fv, axis=(1, 2))
    sxy = np.mean(fu * fv, axis=(1, 2))
    min_eig = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    weak = np.sqrt(np.maximum(min_eig, 0.0)) < min_texture
    a_t = _design(f, fu, fv, np.ones(n), u_in, v_in, radiometric)
    normal_t = a_t @ a_t.transpose(0, 2, 1)
    weak |= _condition(normal_t) > max_condition
    status[weak & (status < 0)] = LsmStatus.LOW_TEXTURE
    f_flat = f.reshape(n, -1)
    f_mean = f_flat.mean(axis=1)
    f_std = f_flat.std(axis=1)

    prev_step = np.full(n, np.inf)
    prev_dx = np.zeros((n, 2))
    growing = np.zeros(n, dtype=np.int32)
    released = np.zeros(n, dtype=bool)
    height, width = search.shape
    for _ in range(max_iter):
        idx = np.flatnonzero(status < 0)
        if idx.size == 0:
            break
        a = affine[idx]
        xs = (a[:, 0:3] @ basis).reshape(-1, ext, ext)
        ys = (a[:, 3:6] @ basis).reshape(-1, ext, ext)
        g_ext, inside_s = sample_bilinear(search, xs, ys)
        left = ~inside_s.all(axis=(1, 2))
        if left.any():
            status[idx[left]] = LsmStatus.OUT_OF_IMAGE
            keep = ~left
            idx, a, g_ext = idx[keep], a[keep], g_ext[keep]
            if idx.size == 0:
                continue
        g0, gu, gv = _gradients(g_ext)
        det = a[:, 1] * a[:, 5] - a[:, 2] * a[:, 4]
        # [gx, gy] = [gu, gv] J^-1 with J = [[a1, a2], [b1, b2]].
        inv00 = a[:, 5] / det
        inv01 = -a[:, 2] / det
        inv10 = -a[:, 4] / det
        inv11 = a[:, 1] / det
        gx = gu * inv00[:, None, None] + gv * inv10[:, None, None]
        gy = gu * inv01[:, None, None] + gv * inv11[:, None, None]
        # Far from the match the affine shape and the radiometry are poorly linearised (a
        # misaligned patch correlates weakly, so a fitted r1 collapses): solve for the shifts
        # alone, with the radiometry set by matching grey-value means and spreads, until the
        # shift step is small; then release all parameters.
        released[idx] |= prev_step[idx] < _RELEASE_STEP
        fixed = np.flatnonzero(~released[idx])
        if radiometric and fixed.size:
            g_fixed = g0[fixed].reshape(fixed.size, -1)
            spread = g_fixed.std(axis=1)
            gain = np.where(spread > 0, f_std[idx[fixed]] / np.where(spread > 0, spread, 1.0), 1.0)
            radio[idx[fixed], 1] = gain
            radio[idx[fixed], 0] = f_mean[idx[fixed]] - gain * g_fixed.mean(axis=1)
        r = radio[idx]
        design = _design(g0, gx, gy, r[:, 1], u_in, v_in, radiometric)
        resid = f_flat[idx] - (r[:, 0, None] + r[:, 1, None] * g0.reshape(idx.size, -1))
        normal = design @ design.transpose(0, 2, 1)
        rhs = (design @ resid[:, :, None])[:, :, 0]
        if fixed.size:
            frozen = np.array([c for c in range(n_par) if c not in (0, 3)])
            normal[fixed[:, None], frozen, :] = 0.0
            normal[fixed[:, None], :, frozen] = 0.0
            normal[fixed[:, None], frozen, frozen] = 1.0
            rhs[fixed[:, None], frozen] = 0.0
        dx = _solve(normal, rhs)
        iterations[idx] += 1

        bad = ~np.isfinite(dx).all(axis=1)
        dx = np.where(bad[:, None], 0.0, dx)
        # Bilinear resampling makes the cost kinked at whole-pixel shifts, where Gauss-Newton
        # overshoots and alternates; halve a step that reverses the previous shift step.
        reverses = np.einsum("ni,ni->n", dx[:, [0, 3]], prev_dx[idx]) < 0.0
        dx[reverses] *= 0.5
        prev_dx[idx] = dx[:, [0, 3]]
        affine[idx] += dx[:, :6]
        if radiometric:
            radio[idx] += dx[:, 6:]
        step = np.hypot(dx[:, 0], dx[:, 3])
        a_new = affine[idx]
        moved = np.hypot(a_new[:, 0] - initial_pts[idx, 0], a_new[:, 3] - initial_pts[idx, 1])
        s_min, s_max = _singular_values_2x2(a_new[:, 1], a_new[:, 2], a_new[:, 4], a_new[:, 5])
        det_new = a_new[:, 1] * a_new[:, 5] - a_new[:, 2] * a_new[:, 4]
        grows = (step > prev_step[idx]) & (step > 1.0)
        growing[idx] = np.where(grows, growing[idx] + 1, 0)
        prev_step[idx] = step
        diverged = (
            bad
            | (moved > max_shift)
            | (det_new <= 0.0)
            | (s_min < _MIN_SCALE)
            | (s_max > _MAX_SCALE)
            | (growing[idx] >= _MAX_GROWING_STEPS)
        )
        left_image = ~bad & (
            (a_new[:, 0] < 0.0)
            | (a_new[:, 0] > width - 1)
            | (a_new[:, 3] < 0.0)
            | (a_new[:, 3] > height - 1)
        )
        status[idx[diverged]] = LsmStatus.DIVERGED
        status[idx[left_image]] = LsmStatus.OUT_OF_IMAGE
        diverged |= left_image

        done = ~diverged & released[idx] & (step < tol)
        if done.any():
            sel = idx[done]
            v = resid[done] - (dx[done][:, None, :] @ design[done])[:, 0, :]
            sigma0_sq = np.sum(v * v, axis=1) / (n_obs - n_par)
            q = np.linalg.inv(normal[done])
            out_points[sel] = affine[sel][:, [0, 3]]
            out_affine[sel] = affine[sel]
            out_radio[sel] = radio[sel]
            out_sigma0[sel] = np.sqrt(sigma0_sq)
            out_cov[sel] = sigma0_sq[:, None, None] * q[:, [0, 3]][:, :, [0, 3]]
            status[sel] = LsmStatus.CONVERGED

    status[status < 0] = LsmStatus.MAX_ITER
    if logger.isEnabledFor(logging.DEBUG):
        counts = {s.name: int(np.sum(status == s)) for s in LsmStatus}
        logger.debug("lsm_match: %d points, %s", n, counts)
    return LsmResult(
        points=out_points,
        affine=out_affine,
        radiometric=out_radio,
        sigma0=out_sigma0,
        cov_shift=out_cov,
        status=status,
        iterations=iterations,
    )
