"""Real video: temporal LSM on a person, and spatial matching between two real cameras.

Data: Pose2Sim's ``Demo_SinglePerson`` (``../shared/data/multiview/pose2sim_Demo_SinglePerson``):
four Qualisys video cameras, 100 frames at 60 fps, portrait 1080x1920 (cam01, cam02) and
1088x1920 (cam03, cam04), heavily compressed; a shirtless participant lunges, turns and swings
his arms next to a force-plate walkway while an onlooker stands in the back; calibration
``Calib.qca.txt`` (Qualisys, with distortion).

Targets (issue 4):

- ``real_temporal_kept`` >= 0.8: temporal LSM keeps at least 80 % of 30 textured points on the
  person (cam01) through the 100 frames. Each frame i -> i+1: pyramidal LK gives the coarse
  start (LSM's pull-in range is a few pixels and the person moves up to tens of pixels a
  frame), ``lsm_match(frame i, frame i+1, points, start)`` refines it, and the point is kept
  while the match converges, its sigma0 stays below :data:`MAX_SIGMA0` grey levels and LSM
  from frame i+1 back to frame i returns within :data:`FB_PX` of where it started (the
  forward-backward check). A point that fails is retried once with modified parameters, as
  the paper's tracker does: a larger patch (:data:`RETRY_HALF_SIZE`) with the shape held
  (shift and radiometry only), which survives the motion blur and the foreshortening that make
  the affine shape run away on a small patch. A point lost once stays lost. Pyramidal LK alone
  under the same forward-backward check is measured beside it (``real_lk_kept``).

  Where the points go (cam01, looked at frame by frame): the hand's points in frames 10-18, the
  legs' and feet's in frames 56-81, when the other leg swings across them or the thigh turns
  at the shorts' edge; the torso's points stay. Re-acquisition was measured and not adopted:
  a lost point searched for in later frames with its last good patch (NCC >= 0.8 and
  unambiguous within a window around its constant-velocity place or its tracked neighbours'
  motion, then LSM with the forward-backward check against that frame) kept 53 -> 62-67 of
  the 120 points of all four cameras (cam01 12 -> 14-16), but of cam01's eight re-acquisitions
  three were the same surface and the others on the shorts' edge or the skin of another place
  (up to 340 px away): this compressed skin passes NCC 0.8 where it should not, and there is
  no truth to tell the good ones. Bridging gaps of up to 5 frames alone added one point.
- ``real_spatial_match_rate`` (measure): the fraction of the same 30 points of frame 0 for
  which a plane sweep along the epipolar line in cam02 (both images undistorted; the template
  compared with cam02 warped by the homography of a small plane at each depth, as the
  cameras stand 49 degrees apart: :func:`encoder.matching.ncc_plane_sweep`) finds an
  unambiguous peak that LSM then refines within :data:`EPI_BAND_PX` px of the line;
  ``real_spatial_epipolar_px`` is the median epipolar distance of those matches.

The points are chosen automatically in frame 0 of cam01: the moving foreground
(:func:`encoder.autoinit.foreground_mask`: background from the frames where each pixel is
static, the largest blob), the Shi-Tomasi corner measure inside it
(:func:`encoder.autoinit.textured_points`), then only points whose patch LSM accepts as
textured (:data:`MIN_TEXTURE`), that *move* (more than :data:`MIN_MOTION_PX` over the first
:data:`SELECT_FRAMES` frames, with LK forward-backward consistent there) and whose whole patch
moves as one (the dense optical flow over those frames varies across the patch by less than
:data:`FLOW_SPREAD_PX` a frame: this drops the static background the mask wrongly holds, and
the patches that straddle the silhouette, half person and half background, which no patch
matcher can follow), spread at least :data:`MIN_SPACING_PX` apart, strongest first.

Tracking runs at half resolution (:data:`WORK_SCALE`, the first pyramid level): at about
4 kB per 1080p frame the codec leaves no detail at full resolution that a patch could
use, and half the motion is easier to pull in. All pixel numbers reported are full-resolution
pixels.

Run: ``.venv/bin/python -m benchmarks.tracking_real`` (prints the table) or through
``bapcast bench tracking``.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import BenchReport, data_dir

log = logging.getLogger(__name__)

DEMO = Path("multiview") / "pose2sim_Demo_SinglePerson"
N_POINTS = 30
FRAMES_FULL = 100
FRAMES_QUICK = 30
#: Working scale of the temporal tracking (0.5: half resolution).
WORK_SCALE = 0.5
#: LSM patch half size for temporal tracking (working resolution: 21x21 px, 42 full-res px).
HALF_SIZE = 10
#: The retry's patch half size (its shape is held: shift and radiometry only).
RETRY_HALF_SIZE = 14
#: LSM's texture floor (RMS gradient, grey levels per px, in the weakest direction). The
#: video's compression leaves almost no noise (so LSM's default of 2, meant for sensor noise
#: of about 3 grey levels, rejects the smooth skin it can still match).
MIN_TEXTURE = 1.0
#: A ``min_shape_extent`` no patch reaches: LSM then holds every shape parameter.
_HOLD_SHAPE = 1e9
#: Largest distance (working px) LSM may move a point from LK's start.
MAX_SHIFT = 6.0
#: Largest spread of the dense flow across a chosen point's patch (full-res px per frame over
#: the selection frames: the 90th percentile distance from the patch's median flow). Kept of
#: 30 through the 100 frames: 12 (LK alone 7); without this test 5; 2 px: 5; 0.5 px leaves
#: only 8 points to choose (6 kept). Also measured, each alone: a 15x15 patch (HALF_SIZE 7) 7,
#: LSM's default texture floor of 2 grey levels 6. One clip chose these: a second would tell
#: how far they carry.
FLOW_SPREAD_PX = 1.0
#: Forward-backward limit (full-resolution px) for LSM and LK alike.
FB_PX = 2.0
#: Largest LSM sigma0 (grey levels) of a kept point.
MAX_SIGMA0 = 20.0
#: Frames over which candidate points must move and be LK-consistent to be chosen.
SELECT_FRAMES = 5
#: Least motion (full-resolution px) of a chosen point over those frames.
MIN_MOTION_PX = 3.0
#: Person mask: frame gap of the static test, the first frame of the "differs from most
#: later frames" test, and its threshold (grey levels).
STATIC_GAP = 3
FAR_FRAME = 10
DIFF_THR = 20.0
#: Least distance (full-resolution px) between chosen points.
MIN_SPACING_PX = 24.0
#: Spatial matching: epipolar band (full-res px), depth range of the searched part of the
#: line (metres in front of cam01).
EPI_BAND_PX = 3.0
DEPTH_RANGE_M = (1.0, 10.0)
_LK = {"winSize": (21, 21), "maxLevel": 4,
       "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}

_TARGETS = (("real_temporal_kept", "", ">= 0.8"),)
_MEASURES = (("real_lk_kept", ""), ("real_spatial_match_rate", ""),
             ("real_spatial_epipolar_px", "px"))


def run_real(rep: BenchReport, *, quick: bool) -> None:
    """Add the real-video targets and measures to ``rep`` (values None when data is missing)."""
    d = data_dir()
    root = d / DEMO if d is not None else None
    videos = [root / "videos" / f"{c}.mp4" for c in ("cam01", "cam02")] if root else []
    calib = root / "calibration" / "Calib.qca.txt" if root else None
    if root is None or not all(p.exists() for p in videos) or not calib.exists():
        rep.notes.append(f"real video: ../shared/data/{DEMO.as_posix()} (videos/cam01.mp4, "
                         "cam02.mp4, calibration/Calib.qca.txt) is missing: not run")
        for name, unit, target in _TARGETS:
            rep.target(name, None, unit, target)
        for name, unit in _MEASURES:
            rep.measure(name, None, unit)
        return
    t0 = time.perf_counter()
    n_frames = FRAMES_QUICK if quick else FRAMES_FULL
    cam01 = read_grey(videos[0], FRAMES_FULL)  # all of them for the person mask
    cam02_0 = read_grey(videos[1], 1)[0]
    if quick:
        rep.notes.append(f"real video --quick: {n_frames} frames tracked; the target is for "
                         f"{FRAMES_FULL}")
    from shared.rigfiles import load_rig

    rig = load_rig(calib)
    by_name = {c.name: c for c in rig.cameras}
    c1 = fit_to_video(by_name["cam01"], cam01[0], rep, root)
    c2 = fit_to_video(by_name["cam02"], cam02_0, rep, root)

    pts0, how = choose_points(cam01)
    rep.notes.append(how)
    kept_lsm, kept_lk, curve = track_temporal(cam01[:n_frames], pts0)
    T = n_frames
    rep.target("real_temporal_kept", kept_lsm[-1].sum() / N_POINTS, "", ">= 0.8")
    rep.measure("real_lk_kept", kept_lk[-1].sum() / N_POINTS, "")
    for f in (10, 30, 60):
        if f < T - 1:
            rep.measure(f"real_temporal_kept_at_{f}", kept_lsm[f].sum() / N_POINTS, "")
            rep.measure(f"real_lk_kept_at_{f}", kept_lk[f].sum() / N_POINTS, "")
    rep.extra["real_kept_curve"] = curve
    rep.notes.append(
        f"real temporal: cam01, {len(pts0)} points through {T} frames at {WORK_SCALE:g}x "
        f"resolution; kept = LSM ({2 * HALF_SIZE + 1}x{2 * HALF_SIZE + 1} working px, "
        f"coarse start by pyramidal LK; a failed point retried with a "
        f"{2 * RETRY_HALF_SIZE + 1}x{2 * RETRY_HALF_SIZE + 1} patch, shape held) converged, "
        f"sigma0 < {MAX_SIGMA0:g}, forward-backward < {FB_PX:g} px, every frame; LSM kept "
        f"{int(kept_lsm[-1].sum())}, LK alone "
        f"{int(kept_lk[-1].sum())} of {N_POINTS}. The participant lunges and turns, so much "
        "of his front turns away or is covered by his arm; the selection's LK check over "
        f"frames 0-{SELECT_FRAMES} favours LK there.")

    rate, epi, n_sweep, geometry = match_spatial(c1, c2, cam01[0], cam02_0, pts0)
    rep.measure("real_spatial_match_rate", rate, "")
    rep.measure("real_spatial_epipolar_px", epi, "px")
    rep.measure("real_spatial_ncc_rate", n_sweep / N_POINTS, "")
    rep.notes.append(
        f"real spatial: cam01 -> cam02, frame 0, undistorted, {WORK_SCALE:g}x resolution; "
        f"{geometry}; NCC of the template with cam02 warped by a small plane's homography "
        f"at each depth of the ray ({DEPTH_RANGE_M[0]:g}-{DEPTH_RANGE_M[1]:g} m, five plane "
        f"orientations, {2 * HALF_SIZE + 1}x{2 * HALF_SIZE + 1} working px, NCC >= 0.7, "
        f"second peak < 0.9 x best) accepted {n_sweep} of {N_POINTS}; LSM from the plane's "
        f"affine refined {round(rate * N_POINTS)} within the band ({EPI_BAND_PX:g} px). "
        "Unverified: there is no 3-D truth.")
    rep.measure("real_seconds", time.perf_counter() - t0, "s")


# ---------------------------------------------------------------------------------------------
# Data


def read_grey(path: Path, n: int) -> np.ndarray:
    """The first ``n`` frames (T, H, W) uint8 grey of a video."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while len(frames) < n:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
    finally:
        cap.release()
    if not frames:
        raise RuntimeError(f"{path}: no frames could be read")
    return np.stack(frames)


def fit_to_video(cam, frame: np.ndarray, rep: BenchReport, root: Path):
    """The camera for frames of another size than its calibration (cam01, cam02: 1080x1920
    video, 1088x1920 calibration): the calibrated image scaled and letterboxed where the frame
    has black bands (:func:`encoder.capture.letterboxed_camera`, as ``bapcast encode`` and
    ``track`` take such videos), else a crop at the top-left corner (K unchanged; an
    assumption). Checked, where the calibration's scene image
    (``calibration/extrinsics/<cam>_ext.png``) exists, by the NCC of the frame with that image
    mapped by either model."""
    from dataclasses import replace

    from encoder.capture import letterboxed_camera

    H, W = frame.shape
    wc, hc = cam.size
    if (W, H) == (wc, hc):
        return cam
    s = W / wc
    pad = (H - s * hc) / 2
    band = int(np.floor(pad))
    fitted = letterboxed_camera(cam, frame)
    if fitted is not None:
        model = f"scaled by {W}/{wc} and letterboxed ({pad:.2f} px bands, black)"
    else:
        fitted = replace(cam, size=(W, H))
        model = "cropped at the top-left corner (an assumption: no black bands)"
    check = ""
    scene = root / "calibration" / "extrinsics" / f"{cam.name}_ext.png"
    img = cv2.imread(str(scene), cv2.IMREAD_GRAYSCALE) if scene.exists() else None
    if img is not None and img.shape == (hc, wc):
        scores = {}
        boxed = letterboxed_camera(cam, np.zeros((H, W), np.uint8))  # the model, bands or not
        for label, c in (("scale+letterbox", boxed), ("crop", cam)):
            if c is None:
                continue
            M = (c.K @ np.linalg.inv(cam.K))[:2]  # calibrated pixel -> video pixel
            warped = cv2.warpAffine(img, M, (W, H), flags=cv2.INTER_AREA)
            scores[label] = _ncc(warped[max(band, 1) + 8:H - band - 8, 8:W - 8],
                                 frame[max(band, 1) + 8:H - band - 8, 8:W - 8])
        check = (" (NCC with the calibration's scene image: " +
                 ", ".join(f"{k} {v:.3f}" for k, v in scores.items()) + ")")
    rep.notes.append(f"{cam.name}: video {W}x{H}, calibration {wc}x{hc}: frames taken as "
                     f"{model}{check}")
    return fitted


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = cv2.GaussianBlur(a.astype(np.float32), (0, 0), 2.0)
    b = cv2.GaussianBlur(b.astype(np.float32), (0, 0), 2.0)
    a -= a.mean()
    b -= b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


# ---------------------------------------------------------------------------------------------
# Temporal


def _work(frames: np.ndarray) -> np.ndarray:
    if WORK_SCALE == 1:
        return frames
    return np.stack([cv2.resize(f, None, fx=WORK_SCALE, fy=WORK_SCALE,
                                interpolation=cv2.INTER_AREA) for f in frames])


def _to_work(pts: np.ndarray) -> np.ndarray:
    return (np.asarray(pts, float) + 0.5) * WORK_SCALE - 0.5


def _work_camera(cam):
    """``cam`` undistorted and seen at the working scale (its pixels mapped as :func:`_to_work`
    maps them)."""
    from dataclasses import replace

    s = WORK_SCALE
    S = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1.0]])
    return replace(cam, K=S @ cam.K, dist=np.zeros(5))


def _to_full(pts: np.ndarray) -> np.ndarray:
    return (np.asarray(pts, float) + 0.5) / WORK_SCALE - 0.5


def person_mask(work: np.ndarray) -> np.ndarray:
    """The moving person in frame 0 (uint8 0/1): the union of two motion cues, then the
    largest blob. (a) :func:`encoder.autoinit.foreground_mask`, the difference from a background
    built where pixels are static (gap :data:`STATIC_GAP` frames); it misses uniform skin and
    the black shorts, which look static while they move. (b) Pixels where frame 0 differs (9x9
    mean absolute difference above :data:`DIFF_THR`) from at least 80 % of the frames from
    :data:`FAR_FRAME` on: the person has moved away from most of his frame-0 pixels by then;
    this also marks background he covers later, which the motion test of
    :func:`choose_points` removes."""
    from encoder.autoinit import foreground_mask

    a = foreground_mask(work, 0, gap=STATIC_GAP)
    ref = work[0].astype(np.float32)
    far = range(min(FAR_FRAME, len(work) - 1), len(work), 2)
    diffs = np.stack([cv2.blur(np.abs(ref - work[k].astype(np.float32)), (9, 9)) for k in far])
    b = (np.quantile(diffs, 0.2, axis=0) > DIFF_THR).astype(np.uint8)
    m = cv2.morphologyEx(a | b, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                                       (15, 15)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros_like(m)
    return (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)


def choose_points(frames: np.ndarray) -> tuple[np.ndarray, str]:
    """Up to :data:`N_POINTS` textured, moving points on the person in frame 0 (full-res px),
    and a note saying how they were chosen."""
    from encoder.autoinit import textured_points
    from encoder.lsm import LsmStatus, lsm_match

    work = _work(frames)
    mask = person_mask(work)
    cand = textured_points(work[0], mask, 20 * N_POINTS, min_distance=3.0, erode=4,
                           quality=0.001)
    textured = lsm_match(work[0], work[0], cand, cand, half_size=HALF_SIZE,
                         min_texture=MIN_TEXTURE).status != LsmStatus.LOW_TEXTURE
    p = cand.astype(np.float32)
    ok = textured.copy()
    k_end = min(SELECT_FRAMES, len(work) - 1)
    for k in range(k_end):
        f, s1, _ = cv2.calcOpticalFlowPyrLK(work[k], work[k + 1], p, None, **_LK)
        b, s2, _ = cv2.calcOpticalFlowPyrLK(work[k + 1], work[k], f, None, **_LK)
        ok &= ((s1.ravel() == 1) & (s2.ravel() == 1)
               & (np.linalg.norm(b - p, axis=1) < FB_PX * WORK_SCALE))
        p = np.where(ok[:, None], f, p)
    moved = np.linalg.norm(p - cand, axis=1) / WORK_SCALE
    moving = ok & (moved > MIN_MOTION_PX)
    spread = patch_flow_spread(work[:k_end + 1], cand, HALF_SIZE) / WORK_SCALE
    as_one = spread < FLOW_SPREAD_PX * k_end
    good = np.flatnonzero(moving & as_one)
    full = _to_full(cand)
    chosen: list[int] = []
    for i in good:  # candidates come strongest first
        if len(chosen) == N_POINTS:
            break
        if chosen and np.min(np.linalg.norm(full[chosen] - full[i], axis=1)) < MIN_SPACING_PX:
            continue
        chosen.append(int(i))
    pts = full[chosen]
    how = (f"real points: moving person in cam01 frame 0 ({int(mask.sum() / WORK_SCALE ** 2)} "
           "px: difference from a background of static pixels, or from most frames >= "
           f"{FAR_FRAME}, largest blob), {len(cand)} Shi-Tomasi corners in it, "
           f"{int(textured.sum())} textured for LSM, {int(moving.sum())} of those moving > "
           f"{MIN_MOTION_PX:g} px over frames 0-{k_end} with LK forward-backward < {FB_PX:g} px, "
           f"{good.size} of those with their whole patch moving as one (dense flow spread < "
           f"{FLOW_SPREAD_PX:g} px a frame: drops the static background the mask holds and "
           f"silhouette-straddling patches), then the {len(pts)} strongest at least "
           f"{MIN_SPACING_PX:g} px apart")
    return pts, how


def patch_flow_spread(frames: np.ndarray, pts: np.ndarray, half: int) -> np.ndarray:
    """How unevenly each point's patch moves from the first to the last of ``frames``: the 90th
    percentile distance (px) of the dense optical flow (Farneback, chained frame to frame) over
    the ``2 half + 1`` square patch from the patch's median flow. 0 for a patch on one rigidly
    moving surface; about the motion itself for one half on a moving person and half on the
    still background. NaN where the patch leaves the image."""
    H, W = frames[0].shape
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mx, my = gx.copy(), gy.copy()
    for k in range(len(frames) - 1):
        flow = cv2.calcOpticalFlowFarneback(frames[k], frames[k + 1], None, 0.5, 4, 15, 3, 5,
                                            1.1, 0)
        mx = mx + cv2.remap(flow[..., 0], mx, my, cv2.INTER_LINEAR)
        my = my + cv2.remap(flow[..., 1], mx, my, cv2.INTER_LINEAR)
    dx, dy = mx - gx, my - gy
    out = np.full(len(pts), np.nan)
    for j, (x, y) in enumerate(np.rint(np.asarray(pts)).astype(int)):
        if not (half <= x < W - half and half <= y < H - half):
            continue
        px = dx[y - half:y + half + 1, x - half:x + half + 1]
        py = dy[y - half:y + half + 1, x - half:x + half + 1]
        d = np.hypot(px - np.median(px), py - np.median(py))
        out[j] = np.quantile(d, 0.9)
    return out


def _lsm_fb(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, start: np.ndarray,
            **kw) -> tuple[np.ndarray, np.ndarray]:
    """LSM from ``prev`` to ``cur`` and back: (kept mask, matched points)."""
    from encoder.lsm import LsmStatus, lsm_match

    kw = {"max_shift": MAX_SHIFT, "min_texture": MIN_TEXTURE} | kw
    fwd = lsm_match(prev, cur, pts, start, **kw)
    conv = fwd.status == LsmStatus.CONVERGED
    bwd = lsm_match(cur, prev, np.where(conv[:, None], fwd.points, pts), pts, **kw)
    fb = np.linalg.norm(bwd.points - pts, axis=1)
    with np.errstate(invalid="ignore"):
        good = (conv & (bwd.status == LsmStatus.CONVERGED) & (fb < FB_PX * WORK_SCALE)
                & (fwd.sigma0 < MAX_SIGMA0))
    return good, fwd.points


def track_temporal(frames: np.ndarray, pts0: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, list[list[int]]]:
    """Kept masks (T, N) of temporal LSM and of LK alone; and the kept counts per frame."""
    work = _work(frames)
    T, N = len(work), len(pts0)
    fb_max = FB_PX * WORK_SCALE
    kept_lsm = np.zeros((T, N), bool)
    kept_lk = np.zeros((T, N), bool)
    kept_lsm[0] = kept_lk[0] = True
    p_lsm = _to_work(pts0)
    p_lk = p_lsm.astype(np.float32)
    for i in range(T - 1):
        prev, cur = work[i], work[i + 1]
        alive = np.flatnonzero(kept_lsm[i])
        if alive.size:
            start, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p_lsm[alive].astype(np.float32),
                                                    None, **_LK)
            start = np.where((st.ravel() == 1)[:, None], start, p_lsm[alive]).astype(float)
            good, found = _lsm_fb(prev, cur, p_lsm[alive], start, half_size=HALF_SIZE)
            retry = np.flatnonzero(~good)
            if retry.size:
                ok2, found2 = _lsm_fb(prev, cur, p_lsm[alive[retry]], start[retry],
                                      half_size=RETRY_HALF_SIZE, min_shape_extent=_HOLD_SHAPE)
                good[retry[ok2]] = True
                found[retry[ok2]] = found2[ok2]
            kept_lsm[i + 1, alive[good]] = True
            p_lsm[alive[good]] = found[good]
        alive = np.flatnonzero(kept_lk[i])
        if alive.size:
            f, s1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p_lk[alive], None, **_LK)
            b, s2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, f, None, **_LK)
            good = ((s1.ravel() == 1) & (s2.ravel() == 1)
                    & (np.linalg.norm(b - p_lk[alive], axis=1) < fb_max))
            kept_lk[i + 1, alive[good]] = True
            p_lk[alive[good]] = f[good]
    curve = [kept_lsm.sum(axis=1).tolist(), kept_lk.sum(axis=1).tolist()]
    return kept_lsm, kept_lk, curve


# ---------------------------------------------------------------------------------------------
# Spatial


def match_spatial(c1, c2, img1: np.ndarray, img2: np.ndarray, pts: np.ndarray
                  ) -> tuple[float, float | None, int, str]:
    """Match rate, median epipolar distance (full-res px), plane-sweep acceptances and a line
    on the geometry for points ``pts`` (full-res, distorted) of cam01 into cam02.

    The cameras stand 49 degrees apart: a square patch along the epipolar line
    (:func:`encoder.matching.ncc_along_epipolar`, 21 px at full resolution) accepted 5 of
    these 30 points and LSM refined none into the band. Here :func:`encoder.matching.ncc_plane_sweep` compares the template with
    cam02 warped by the homography of a small plane at each depth of the ray (a few plane
    orientations), at the working resolution; LSM refines the winner from the plane's local
    affine map."""
    from encoder.lsm import LsmStatus, lsm_match, start_affine
    from encoder.matching import fundamental_from_projections, ncc_plane_sweep
    from shared.camera import relative_pose

    u1 = _work(cv2.undistort(img1, c1.K, c1.dist, None, c1.K)[None])[0]
    u2 = _work(cv2.undistort(img2, c2.K, c2.dist, None, c2.K)[None])[0]
    p1 = _to_work(c1.undistort_points(pts))
    w1, w2 = _work_camera(c1), _work_camera(c2)
    sweep = ncc_plane_sweep(u1, u2, p1, w1.K, w2.K, *relative_pose(w1, w2), DEPTH_RANGE_M,
                            half_size=HALF_SIZE, min_ncc=0.7, ambiguity=0.9)
    F = fundamental_from_projections(w1.P, w2.P)
    n_sweep = int(sweep.ok.sum())
    matched = np.zeros(len(p1), bool)
    dist = np.full(len(p1), np.nan)
    idx = np.flatnonzero(sweep.ok)
    if idx.size:
        res = lsm_match(u1, u2, p1[idx], sweep.points[idx], half_size=HALF_SIZE,
                        max_shift=3.0, initial_affine=start_affine(sweep.linear[idx]),
                        min_texture=MIN_TEXTURE)
        conv = res.status == LsmStatus.CONVERGED
        lines = np.c_[p1[idx], np.ones(idx.size)] @ F.T
        with np.errstate(invalid="ignore"):
            d = (np.abs(np.sum(lines * np.c_[res.points, np.ones(idx.size)], axis=1))
                 / np.hypot(lines[:, 0], lines[:, 1]) / WORK_SCALE)
            good = conv & (d <= EPI_BAND_PX) & (res.sigma0 < MAX_SIGMA0)
        matched[idx[good]] = True
        dist[idx[good]] = d[good]
    rate = matched.sum() / N_POINTS
    epi = float(np.median(dist[matched])) if matched.any() else None
    angle = np.degrees(np.arccos(np.clip(c1.R[2] @ c2.R[2], -1, 1)))
    base = np.linalg.norm(c1.centre - c2.centre)
    depth = (f", median depth of the matches {np.median(sweep.depth[matched]):.2f} m"
             if matched.any() else "")
    geometry = f"baseline {base:.2f} m, {angle:.0f} deg between the optical axes{depth}"
    return float(rate), epi, n_sweep, geometry


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    quick = "--quick" in sys.argv[1:]
    rep = BenchReport("tracking_real")
    t0 = time.perf_counter()
    run_real(rep, quick=quick)
    sys.stdout.write(rep.table() + f"\n{time.perf_counter() - t0:.1f} s\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
