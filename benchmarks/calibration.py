"""Calibration accuracy: OpenCV's real chessboard images and the synthetic studio rig.

Targets (issue 3):

- real images: on OpenCV's 13 left images (9x6, square 1, flags 0, its sub-pixel recipe) the
  RMS equals OpenCV's published 0.196334638034 px within 2 %, and fx, fy, cx, cy are within
  0.5 px of its published matrix; the left/right pair calibrates as a rig (RMS and baseline
  reported);
- synthetic rig: over three seeds, focal lengths within 0.1 %, principal points within 0.5 px,
  camera centres within 2 mm and rotations within 0.05 degrees of the truth (worst camera, worst
  seed), for the pinhole studio and for one with lens distortion rendered in.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from benchmarks.common import BenchReport, data_dir

DESCRIPTION = "Zhang + rig bundle adjustment vs OpenCV's published result and the studio truth"

log = logging.getLogger(__name__)

# modules/python/test/test_calibration.py (opencv/opencv @ 20a13ea7a2ba)
OPENCV_RMS = 0.196334638034
OPENCV_K = np.array([[532.80992189, 0.0, 342.4952186], [0.0, 532.93346422, 233.8879292],
                     [0.0, 0.0, 1.0]])
DISTORTED = (-0.22, 0.06, 0.0, 0.0, 0.0)


def run(args) -> BenchReport:
    rep = BenchReport("calibration")
    if args.bvh:
        rep.notes.append("--bvh ignored: calibration uses a board, no motion")
    _real(rep)
    seeds = [args.seed] if args.quick else [args.seed, args.seed + 1, args.seed + 2]
    poses = 16 if args.quick else None
    _synthetic(rep, seeds, poses, distortion=(0.0,) * 5, label="pinhole")
    _synthetic(rep, seeds, poses, distortion=DISTORTED, label="distorted")
    if args.quick:
        rep.notes.append("--quick: one seed and 16 board poses; the targets are for the full run")
    return rep


def _real(rep: BenchReport) -> None:
    from encoder.calibration.boards import make_board
    from encoder.calibration.solve import CalibrationSettings, calibrate_intrinsics, calibrate_rig
    from encoder.calibration.sources import detect_board

    data = data_dir()
    if data is None or not (data / "calib" / "left01.jpg").exists():
        rep.notes.append("../shared/data/calib is missing: the real-image targets were not run")
        for name in ("opencv_rms_rel_err", "opencv_fx_err", "opencv_fy_err", "opencv_cx_err",
                     "opencv_cy_err"):
            rep.target(name, None, "", "<= 0")
        return
    calib = data / "calib"
    board = make_board("chessboard", 9, 6, 1.0)
    obs = detect_board(board, [str(calib / "left*.jpg")], ["left"])
    dets = obs.detections[0]
    rep.measure("opencv_left_boards_found", len(dets), "of 13")
    r = calibrate_intrinsics(board, dets, obs.sizes[0], name="left",
                             settings=CalibrationSettings(reject_outliers=False))
    rep.measure("opencv_left_rms", r.rms, "px")
    rep.target("opencv_rms_rel_err", abs(r.rms / OPENCV_RMS - 1), "", "<= 0.02")
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
        rep.target(f"opencv_{name}_err", abs(r.K[i, j] - OPENCV_K[i, j]), "px", "<= 0.5")
    # The stereo pair as a two-camera rig (square 25 mm as in OpenCV's left_intrinsics.yml).
    board = make_board("chessboard", 9, 6, 0.025)
    obs = detect_board(board, [str(calib / "left*.jpg"), str(calib / "right*.jpg")],
                       ["left", "right"])
    cal = calibrate_rig(board, obs, settings=CalibrationSettings(reference="left"))
    base = float(np.linalg.norm(cal.rig.cameras[1].centre - cal.rig.cameras[0].centre))
    rep.measure("stereo_pairs_used", cal.graph[("left", "right")], "pairs")
    rep.measure("stereo_rms", cal.ba_cost[1], "px")
    rep.measure("stereo_baseline", 1000 * base, "mm")
    rep.measure("stereo_baseline_squares", base / 0.025, "squares")
    rep.extra["stereo_warnings"] = cal.warnings


def _synthetic(rep: BenchReport, seeds, poses, *, distortion, label: str) -> None:
    from encoder.calibration.board_studio import BoardStudioConfig, render_board_sequence
    from encoder.calibration.evaluate import rig_errors
    from encoder.calibration.solve import calibrate_rig
    from encoder.calibration.sources import detect_in_images

    worst = {"focal_pct": 0.0, "principal_point_px": 0.0, "centre_mm": 0.0, "rotation_deg": 0.0}
    per_seed = []
    rms = []
    for seed in seeds:
        kw = {"seed": seed, "distortion": tuple(distortion)}
        if poses:
            kw["poses"] = poses
        cfg = BoardStudioConfig(**kw)
        t0 = time.monotonic()
        seq = render_board_sequence(cfg)
        t1 = time.monotonic()
        obs = detect_in_images(seq.board, seq.images, list(seq.rig.names))
        cal = calibrate_rig(seq.board, obs)
        t2 = time.monotonic()
        errs = rig_errors(cal.rig, seq.rig)
        for e in errs:
            for k, v in worst.items():
                worst[k] = max(v, e[k])
        rms.append(cal.ba_cost[1])
        per_seed.append({"seed": seed, "render_s": round(t1 - t0, 2),
                         "calibrate_s": round(t2 - t1, 2), "rms_px": cal.ba_cost[1],
                         "cameras": errs, "warnings": cal.warnings})
        log.info("%s seed %d: %s", label, seed, errs)
    rep.target(f"{label}_focal_err", worst["focal_pct"], "%", "<= 0.1")
    rep.target(f"{label}_principal_point_err", worst["principal_point_px"], "px", "<= 0.5")
    rep.target(f"{label}_centre_err", worst["centre_mm"], "mm", "<= 2")
    rep.target(f"{label}_rotation_err", worst["rotation_deg"], "deg", "<= 0.05")
    rep.measure(f"{label}_rms", max(rms), "px")
    rep.extra.setdefault("synthetic", {})[label] = {"distortion": list(distortion),
                                                    "seeds": per_seed}
