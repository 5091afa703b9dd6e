"""LSM precision and speed against OpenCV's ECC on warped, noisy patches (issue 4; part of
``bapcast bench tracking``, which calls :func:`run_lsm`).

Patches come from two textures: the studio's body texture (:func:`shared.body.noise_texture`)
and OpenCV's real photograph ``calib/left01.jpg`` under :func:`benchmarks.common.data_dir`
(skipped with a note when the data are missing). Each patch gets its own random affine map --
shifts within ±3 px, scales within ±10 %, shears within ±5 % -- about its centre. The template
tile is the texture around the centre; the search tile is the warped texture (Lanczos
resampling, so that the truth carries no bilinear or cubic interpolation bias) with Gaussian
noise of σ = 2 grey levels; both are rounded to uint8 like camera images. Both methods match
the same 15x15 patches from the same start, the template point's own position (so up to 3 px
off in x and in y):

- :func:`encoder.lsm.lsm_match` in one call for all patches (the template tiles as a per-point
  stack, the search tiles side by side in one mosaic image);
- ``cv2.findTransformECC`` (MOTION_AFFINE, ``gaussFiltSize=1``: its default 5 blurs a 15x15
  patch and is several times less precise) per patch, on the search tile around the start.

A caller keeps a match whose residual RMS is within ``SIGMA0_FACTOR`` times the median of its
set (LSM: ``sigma0``; ECC: from its correlation coefficient); both methods are screened that
way. The LSM RMS is over all kept LSM matches, gross errors included; the precision ratio
compares the methods on the patches both kept where neither is off by more than ``GROSS_PX``
(the gross-error rates are reported beside it).

Real patches: the chessboard photograph is mostly flat squares and straight edges. On a patch
whose structure is a straight edge or a corner, the scale across an edge is fixed only by the
edge's blur, so an affine match (LSM or ECC) trades blur for scale and moves an off-centre
corner by the scale error times its distance: such patches cannot be matched to 0.03 px with
a free affine shape whatever the method. The targets therefore use *trackable* real patches
-- at least the studio texture's median gradient (``REAL_MIN_TEXTURE``) in the weakest
direction and an affine shape that the template determines (``lsm_match`` holds no shape
parameter) -- the features a tracker would pick; the ``real_any`` measures report every patch
with that texture, shape-ambiguous or not. The ``*_noisy_template`` measures add the same noise
to the template tiles too (frame-to-frame tracking, where both images are noisy): that doubles
the noise variance and moves both methods to about 0.03 px RMS on the studio texture, their
common Cramér-Rao floor for 15x15 patches (the LSM's predicted shift std says as much).

Targets: RMS shift error (the length of the position error) of kept LSM matches <= 0.03 px on
each texture, LSM RMS / ECC RMS <= 1 there, and ECC time per match / LSM time per match >= 5
(both timed in this run on the target patches, best of a few repeats, numba warmed up first).
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from benchmarks.common import BenchReport, data_dir

log = logging.getLogger(__name__)

HALF = 7  # 15x15 patches, as the tracker uses
TILE_HALF = 20  # tiles of 41x41 px: room for a ±3 px shift, ±10 % scale and the gradient border
NOISE = 2.0
MAX_SHIFT = 3.0
MAX_SCALE = 0.10
MAX_SHEAR = 0.05
ECC_MARGIN = 8  # ECC's search region: the 15x15 patch plus this many pixels each side
#: Weakest-direction RMS gradient (grey levels / px) a real-image patch needs to count as
#: textured: the studio texture's median (it is textured everywhere, 5 % of it below 7.8).
REAL_MIN_TEXTURE = 10.0
#: A trackable real patch determines every affine shape parameter with at least this RMS
#: extent of structure (px; lsm_match's ``min_shape_extent``): twice the extent below which
#: lsm_match holds a parameter by default.
TRACKABLE_SHAPE_EXTENT = 2.0
#: Matches whose residual RMS exceeds this many times the median of their set are rejected, as
#: a caller of either method would: good matches stay within about 1.5 times the median, a
#: wrong local minimum (periodic structure such as the keyboard) shows several times it.
SIGMA0_FACTOR = 2.0
#: Position errors above this (px) count as gross errors.
GROSS_PX = 0.5


def run_lsm(rep: BenchReport, *, seed: int, quick: bool) -> None:
    """Add the LSM-vs-ECC targets and measures to ``rep``."""
    from encoder.lsm import compile_kernels
    from shared.body import noise_texture

    n = 80 if quick else 400
    rng = np.random.default_rng(seed)
    rep.measure("lsm_first_call", compile_kernels(), "s")
    timing = _Timing()
    studio = noise_texture(1024, seed=seed).astype(np.float64)
    centres = _random_centres(studio, n, rng)
    _one_set(rep, "studio", make_patches(studio, centres, rng), timing, target=True)
    _one_set(rep, "studio_noisy_template",
             make_patches(studio, centres, rng, template_noise=True), None, target=False)
    data = data_dir()
    real_path = None if data is None else data / "calib" / "left01.jpg"
    if real_path is None or not real_path.exists():
        rep.notes.append("../shared/data/calib/left01.jpg is missing: the real-image LSM targets "
                         "were not run")
        rep.target("lsm_rms_shift_err_real", None, "px", "<= 0.03")
        rep.target("lsm_vs_ecc_precision_ratio_real", None, "", "<= 1")
    else:
        real = cv2.imread(str(real_path), cv2.IMREAD_GRAYSCALE).astype(np.float64)
        trackable, textured = _real_centres(real, n, rng)
        _one_set(rep, "real", make_patches(real, trackable, rng), timing, target=True)
        _one_set(rep, "real_noisy_template",
                 make_patches(real, trackable, rng, template_noise=True), None, target=False)
        _one_set(rep, "real_any", make_patches(real, textured, rng), None, target=False)
    rep.target("lsm_speedup_vs_ecc", timing.ecc_us() / timing.lsm_us(), "x", ">= 5")
    rep.measure("lsm_us_per_match", timing.lsm_us(), "us")
    rep.measure("ecc_us_per_match", timing.ecc_us(), "us")
    _scaling(rep, make_patches(studio, _random_centres(studio, 200, rng), rng))
    if quick:
        rep.notes.append(f"--quick: {n} LSM/ECC patches per set; the full run uses 400")


class _Timing:
    """Best-of-repeats times of both methods on the same patch sets, summed over the sets."""

    def __init__(self) -> None:
        self.lsm = 0.0
        self.ecc = 0.0
        self.n = 0

    def add(self, t_lsm: float, t_ecc: float, n: int) -> None:
        self.lsm += t_lsm
        self.ecc += t_ecc
        self.n += n

    def lsm_us(self) -> float:
        return 1e6 * self.lsm / self.n

    def ecc_us(self) -> float:
        return 1e6 * self.ecc / self.n


def _texture_strength(image: np.ndarray, half: int) -> np.ndarray:
    """Square root of the smaller eigenvalue of the mean structure tensor over each
    (2 half + 1)² window (central differences): the RMS gradient in the weakest direction."""
    gx = np.zeros_like(image)
    gy = np.zeros_like(image)
    gx[:, 1:-1] = 0.5 * (image[:, 2:] - image[:, :-2])
    gy[1:-1] = 0.5 * (image[2:] - image[:-2])
    k = (2 * half + 1, 2 * half + 1)
    sxx = cv2.blur(gx * gx, k)
    syy = cv2.blur(gy * gy, k)
    sxy = cv2.blur(gx * gy, k)
    min_eig = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    return np.sqrt(np.maximum(min_eig, 0.0))


def _random_centres(image: np.ndarray, n: int, rng: np.random.Generator,
                    min_texture: float = 0.0) -> np.ndarray:
    """n random integer patch centres (x, y) whose tiles fit and whose 15x15 patch has at
    least ``min_texture`` RMS gradient in its weakest direction."""
    border = TILE_HALF + 4
    strength = _texture_strength(image, HALF)
    ys, xs = np.nonzero(strength[border:-border, border:-border] >= min_texture)
    pick = rng.choice(len(xs), size=n, replace=len(xs) < n)
    return np.column_stack([xs[pick] + border, ys[pick] + border]).astype(np.float64)


def _real_centres(image: np.ndarray, n: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Centres on the real image: ``n`` trackable ones (``REAL_MIN_TEXTURE`` in the weakest
    direction and an affine shape the template determines) and ``n`` textured ones."""
    from encoder.lsm import lsm_match

    textured = _random_centres(image, 20 * n, rng, REAL_MIN_TEXTURE)
    # lsm_match decides from the template alone, before iterating, which shape parameters
    # it holds.
    check = lsm_match(image, image, textured, textured, half_size=HALF, max_iter=1,
                      min_shape_extent=TRACKABLE_SHAPE_EXTENT)
    trackable = textured[~check.shape_held.any(axis=1)]
    return trackable[:n], textured[:n]


def make_patches(image: np.ndarray, centres: np.ndarray, rng: np.random.Generator, *,
                 template_noise: bool = False) -> dict:
    """Template tiles (N, T, T), the search mosaic, start points and true matches (uint8).

    Tile ``i`` of the mosaic (T x T, row-major in a grid of ``cols`` columns) holds the texture
    warped by ``x_s = A_i (x - c_i) + q_i``, with ``q_i`` the tile centre plus the random shift;
    the template point is the tile centre ``(R, R)`` of template tile ``i`` (texture point
    ``c_i``).
    """
    n = len(centres)
    r = TILE_HALF
    side = 2 * r + 1
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    templates = np.empty((n, side, side), dtype=np.uint8)
    mosaic = np.zeros((rows * side, cols * side), dtype=np.uint8)
    truth = np.empty((n, 2))
    start = np.empty((n, 2))
    for i, c in enumerate(centres):
        scale = 1.0 + rng.uniform(-MAX_SCALE, MAX_SCALE, 2)
        shear = rng.uniform(-MAX_SHEAR, MAX_SHEAR, 2)
        a = np.array([[scale[0], shear[0]], [shear[1], scale[1]]])
        q = r + rng.uniform(-MAX_SHIFT, MAX_SHIFT, 2)
        matrix = np.hstack([a, (q - a @ c)[:, None]])
        search_tile = cv2.warpAffine(image, matrix, (side, side), flags=cv2.INTER_LANCZOS4,
                                     borderMode=cv2.BORDER_REFLECT)
        x0, y0 = int(c[0]) - r, int(c[1]) - r
        templates[i] = _camera(image[y0:y0 + side, x0:x0 + side], rng,
                               NOISE if template_noise else 0.0)
        oy, ox = (i // cols) * side, (i % cols) * side
        mosaic[oy:oy + side, ox:ox + side] = _camera(search_tile, rng, NOISE)
        truth[i] = q + (ox, oy)
        start[i] = (r + ox, r + oy)
    return {"templates": templates, "mosaic": mosaic, "template_pts": np.full((n, 2), float(r)),
            "start": start, "truth": truth}


def _camera(image: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    if noise > 0:
        image = image + rng.normal(0.0, noise, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def lsm_all(p: dict):
    """lsm_match on all patches of ``p`` in one call."""
    from encoder.lsm import lsm_match

    return lsm_match(p["templates"], p["mosaic"], p["template_pts"], p["start"], half_size=HALF)


def ecc_all(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """cv2.findTransformECC (affine) per patch from the same start: the matched points (NaN
    rows where it fails) and its final correlation coefficients."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-6)
    r = TILE_HALF
    out = np.full((len(p["start"]), 2), np.nan)
    rho = np.full(len(p["start"]), np.nan)
    mosaic = p["mosaic"]
    for i, (sx, sy) in enumerate(p["start"]):
        patch = p["templates"][i, r - HALF:r + HALF + 1, r - HALF:r + HALF + 1]
        ix, iy = int(sx), int(sy)
        x0, y0 = ix - HALF - ECC_MARGIN, iy - HALF - ECC_MARGIN
        region = mosaic[y0:iy + HALF + ECC_MARGIN + 1, x0:ix + HALF + ECC_MARGIN + 1]
        warp = np.array([[1, 0, ECC_MARGIN + sx - ix], [0, 1, ECC_MARGIN + sy - iy]], np.float32)
        try:
            rho[i], warp = cv2.findTransformECC(patch, region, warp, cv2.MOTION_AFFINE, criteria,
                                                None, 1)
        except cv2.error:
            continue
        out[i] = warp @ np.array([HALF, HALF, 1.0]) + (x0, y0)
    return out, rho


def _best_time(fn, repeats: int):
    best = np.inf
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return result, best


def _rms(err: np.ndarray) -> float:
    """RMS of position error lengths."""
    return float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")


def _accepted(ok: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """Matches a caller would keep: converged, residual RMS within SIGMA0_FACTOR times the
    set's median."""
    if not ok.any():
        return ok
    return ok & (residual <= SIGMA0_FACTOR * np.median(residual[ok]))


def _one_set(rep: BenchReport, label: str, p: dict, timing: _Timing | None, *,
             target: bool) -> None:
    n = len(p["start"])
    lsm, t_lsm = _best_time(lambda: lsm_all(p), 5)
    (ecc, rho), t_ecc = _best_time(lambda: ecc_all(p), 2)
    if timing is not None:
        timing.add(t_lsm, t_ecc, n)
    # The same screen for both: LSM's sigma0, and ECC's residual RMS from its correlation
    # coefficient (for zero-mean patches scaled to unit norm |e|² = 2 (1 - rho), times the
    # template patch's variance).
    r = TILE_HALF
    t_std = p["templates"][:, r - HALF:r + HALF + 1, r - HALF:r + HALF + 1].std(axis=(1, 2))
    ecc_ok = np.isfinite(ecc).all(axis=1)
    ecc_resid = np.where(ecc_ok, t_std * np.sqrt(2.0 * np.maximum(1.0 - rho, 0.0)), np.inf)
    lsm_keep = _accepted(lsm.ok, np.where(lsm.ok, lsm.sigma0, np.inf))
    ecc_keep = _accepted(ecc_ok, ecc_resid)
    lsm_err = np.hypot(*(lsm.points - p["truth"]).T)
    ecc_err = np.hypot(*(ecc - p["truth"]).T)
    # Precision on equal terms: the patches both kept, less gross errors of either (counted
    # on their own below).
    both = lsm_keep & ecc_keep & (lsm_err <= GROSS_PX) & (ecc_err <= GROSS_PX)
    rms_lsm = _rms(lsm_err[lsm_keep])
    rms_ecc = _rms(ecc_err[ecc_keep])
    ratio = _rms(lsm_err[both]) / _rms(ecc_err[both])
    if target:
        rep.target(f"lsm_rms_shift_err_{label}", rms_lsm, "px", "<= 0.03")
        rep.target(f"lsm_vs_ecc_precision_ratio_{label}", ratio, "", "<= 1")
    else:
        rep.measure(f"lsm_rms_shift_err_{label}", rms_lsm, "px")
        rep.measure(f"lsm_vs_ecc_precision_ratio_{label}", ratio, "")
    rep.measure(f"ecc_rms_shift_err_{label}", rms_ecc, "px")
    rep.measure(f"lsm_converged_{label}", lsm.ok.mean(), "fraction")
    rep.measure(f"lsm_kept_{label}", lsm_keep.mean(), "fraction")
    rep.measure(f"ecc_converged_{label}", ecc_ok.mean(), "fraction")
    rep.measure(f"ecc_kept_{label}", ecc_keep.mean(), "fraction")
    rep.measure(f"lsm_gross_errors_{label}", np.mean(lsm_keep & (lsm_err > GROSS_PX)), "fraction")
    rep.measure(f"ecc_gross_errors_{label}", np.mean(ecc_keep & (ecc_err > GROSS_PX)), "fraction")
    rep.measure(f"lsm_patches_{label}", n, "patches")
    rep.measure(f"lsm_median_err_{label}", float(np.median(lsm_err[lsm_keep])), "px")
    rep.measure(f"lsm_predicted_shift_std_{label}",
                float(np.sqrt(np.mean(np.trace(lsm.cov_shift[lsm_keep], axis1=1, axis2=2)))),
                "px")
    rep.measure(f"lsm_shape_held_{label}", lsm.shape_held.any(axis=1).mean(), "fraction")
    rep.measure(f"lsm_mean_iterations_{label}", float(lsm.iterations[lsm.ok].mean()), "")
    log.info("%s: LSM %.1f us/match, ECC %.1f us/match, LSM RMS %.4f px, ECC RMS %.4f px, "
             "ratio on common %.3f", label, 1e6 * t_lsm / n, 1e6 * t_ecc / n, rms_lsm,
             rms_ecc, ratio)


def _scaling(rep: BenchReport, p: dict) -> None:
    """LSM time per match for calls of 1..200 points (the tracker makes ~200 a frame)."""
    for n in (1, 40, 100, 200):
        sub = {k: v if k == "mosaic" else v[:n] for k, v in p.items()}
        _, t = _best_time(lambda sub=sub: lsm_all(sub), 200 if n == 1 else 10)
        rep.measure(f"lsm_us_per_match_n{n}", 1e6 * t / n, "us")
