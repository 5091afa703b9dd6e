"""Speed and precision of lsm_match against OpenCV's ECC (findTransformECC, MOTION_AFFINE).

Both match the same 100 patches (15x15) of a synthetic texture into an affinely warped, noisy
copy from the same start positions; the truth is the known warp. Run:

    .venv/bin/python -m benchmarks.lsm_speed
"""

from __future__ import annotations

import logging
import sys
import time

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from encoder.lsm import LsmStatus, lsm_match

logger = logging.getLogger(__name__)

SIZE = 512
HALF = 7
NOISE = 2.0
LINEAR = np.array([[1.05, 0.03], [-0.02, 0.96]])
SHIFT = np.array([2.3, -1.7])


def make_scene(seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Template, search image, 100 template points, start positions and true matches."""
    rng = np.random.default_rng(seed)
    image = np.zeros((SIZE, SIZE))
    for sigma, weight in ((1.0, 0.5), (2.0, 1.0), (4.0, 1.0), (8.0, 0.5)):
        layer = gaussian_filter(rng.standard_normal((SIZE, SIZE)), sigma)
        image += weight * layer / layer.std()
    image = np.clip(128.0 + 40.0 * image / image.std(), 0.0, 255.0)
    centre = np.full(2, (SIZE - 1) / 2)
    matrix = np.hstack([LINEAR, (centre + SHIFT - LINEAR @ centre)[:, None]])
    warped = cv2.warpAffine(image.astype(np.float32), matrix, (SIZE, SIZE), flags=cv2.INTER_LINEAR)
    template = image + rng.normal(0.0, NOISE, image.shape)
    search = warped.astype(np.float64) + rng.normal(0.0, NOISE, image.shape)
    grid = np.linspace(60.0, SIZE - 61.0, 10).round()
    pts = np.array([(x, y) for y in grid for x in grid])
    truth = pts @ matrix[:, :2].T + matrix[:, 2]
    start = truth + rng.uniform(-1.5, 1.5, truth.shape)
    return template, search, pts, start, truth


def ecc_match(template, search, pts, start, *, gauss_size=5, margin=8):
    """Match each patch with cv2.findTransformECC; NaN where it fails."""
    out = np.full(pts.shape, np.nan)
    templ_f = template.astype(np.float32)
    search_f = search.astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-6)
    for i, ((x, y), (sx, sy)) in enumerate(zip(pts.astype(int), start, strict=True)):
        patch = templ_f[y - HALF : y + HALF + 1, x - HALF : x + HALF + 1]
        ix, iy = round(float(sx)), round(float(sy))
        x0, y0 = ix - HALF - margin, iy - HALF - margin
        region = search_f[y0 : iy + HALF + margin + 1, x0 : ix + HALF + margin + 1]
        warp = np.array([[1, 0, margin + sx - ix], [0, 1, margin + sy - iy]], np.float32)
        try:
            _, warp = cv2.findTransformECC(
                patch, region, warp, cv2.MOTION_AFFINE, criteria, None, gauss_size
            )
        except cv2.error:
            continue
        out[i] = warp @ np.array([HALF, HALF, 1.0]) + (x0, y0)
    return out


def rms(errors: np.ndarray) -> float:
    ok = np.isfinite(errors).all(axis=1)
    return float(np.sqrt(np.mean(np.sum(errors[ok] ** 2, axis=1))))


def timed(fn, repeats: int):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return result, best


def main() -> None:
    template, search, pts, start, truth = make_scene()
    n = len(pts)
    lsm, t_lsm = timed(lambda: lsm_match(template, search, pts, start, half_size=HALF), 20)
    _, t_lsm_one = timed(
        lambda: [
            lsm_match(template, search, pts[i : i + 1], start[i : i + 1], half_size=HALF)
            for i in range(n)
        ],
        3,
    )
    ecc5, t_ecc5 = timed(lambda: ecc_match(template, search, pts, start, gauss_size=5), 3)
    ecc1, t_ecc1 = timed(lambda: ecc_match(template, search, pts, start, gauss_size=1), 3)
    converged = int(np.sum(lsm.status == LsmStatus.CONVERGED))
    rows = [
        ("lsm_match, 100 points in one call", t_lsm, lsm.points, f"{converged}/{n} converged"),
        ("lsm_match, one point per call", t_lsm_one, lsm.points, ""),
        (
            "cv2.findTransformECC affine, gaussFiltSize=5",
            t_ecc5,
            ecc5,
            f"{np.isfinite(ecc5[:, 0]).sum()}/{n} ok",
        ),
        (
            "cv2.findTransformECC affine, gaussFiltSize=1",
            t_ecc1,
            ecc1,
            f"{np.isfinite(ecc1[:, 0]).sum()}/{n} ok",
        ),
    ]
    logger.info(
        "%d patches %dx%d, noise sigma %.1f, start error up to 1.5 px",
        n,
        2 * HALF + 1,
        2 * HALF + 1,
        NOISE,
    )
    for name, seconds, points, note in rows:
        logger.info(
            "%-46s %8.1f us/match   RMS shift error %.4f px   %s",
            name,
            1e6 * seconds / n,
            rms(points - truth),
            note,
        )
    logger.info(
        "lsm_match: mean sigma0 %.2f grey levels, mean predicted shift std %.4f px, mean iterations %.1f",
        np.nanmean(lsm.sigma0),
        np.sqrt(np.nanmean(np.trace(lsm.cov_shift, axis1=1, axis2=2))),
        lsm.iterations.mean(),
    )
    logger.info("speed ratio (ECC gaussFiltSize=5 / batched LSM): %.1fx", t_ecc5 / t_lsm)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    main()
