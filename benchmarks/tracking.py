"""Tracking: LSM precision and speed, the tracker on the studio, throughput, real video.

Targets (issue 4):

- LSM precision on warped noisy patches (studio texture and a real image crop): RMS shift error
  <= 0.03 px and no worse than cv2.findTransformECC; LSM >= 5x faster than ECC per match
  (:mod:`benchmarks.tracking_lsm`);
- the tracker on the studio driven by 07_01.bvh (25 fps, 640x480, three views, >= 40 key
  points): >= 95 % of (point, frame) pairs visible in two or more views tracked, 3-D RMS error
  of tracked points <= 3 mm, none further than 20 mm from the truth; beside them the share of
  those pairs frame-to-frame LSM could follow from an exact prediction
  (:mod:`benchmarks.reachable`), a ceiling on the tracked share of a patch tracker;
- throughput of the whole encoder path after capture (tracking, triangulation, filtering, fit,
  coding) >= 100 frame triplets/s for 40 key points (the key-point file's, one of every part
  in turn: :func:`keypoint_subset`; ``pipeline_throughput_all_keypoints`` is the run with all
  of them), printed beside cv2.calcOpticalFlowPyrLK doing the temporal step alone on the same
  frames;
- real video (Pose2Sim demo): temporal LSM keeps >= 80 % of 30 points on the person through the
  100 frames; spatial matching cam01 -> cam02 reported (:mod:`benchmarks.tracking_real`).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from benchmarks.common import BenchReport, data_dir
from benchmarks.reachable import REACH_PX, lsm_reachable, spatial_floor, tracker_settings

DESCRIPTION = "LSM vs ECC, the tracker vs the studio truth, throughput vs pyramidal LK, real video"

log = logging.getLogger(__name__)


def run(args) -> BenchReport:
    from benchmarks.tracking_lsm import run_lsm
    from benchmarks.tracking_real import run_real

    rep = BenchReport("tracking")
    run_lsm(rep, seed=args.seed, quick=args.quick)
    _studio(rep, args)
    run_real(rep, quick=args.quick)
    if args.quick:
        rep.notes.append("--quick: shorter sequences and fewer patches; targets are for the "
                         "full run")
    return rep


#: Key points of the throughput target (issue 4: "for 40 key points").
THROUGHPUT_KEYPOINTS = 40


def keypoint_subset(parts, n: int) -> np.ndarray:
    """Indices (sorted) of ``n`` of the key points of body parts ``parts``: one of every part
    in turn (in the file's order within a part), so every part keeps points; all of them
    where there are at most ``n``."""
    by_part: dict[str, list[int]] = {}
    for k, p in enumerate(parts):
        by_part.setdefault(p, []).append(k)
    queues = list(by_part.values())
    out: list[int] = []
    while len(out) < min(n, len(parts)):
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return np.array(sorted(out), int)


def _run_pipeline(seq, kp, parts, start, fps: float, window: int,
                  refine_process: bool = False):
    """The encoder path after capture (tracking, fit, coding) over the sequence, as the
    encoder runs it (with ``refine_process``, the silhouettes' refinement on a worker
    process, as ``encode --refine-process``): the pipeline, the seconds (T,) each frame took
    and each frame's track."""
    from encoder.service import MotionPipeline
    from protocol.codec import BapEncoder

    pipe = MotionPipeline(seq.rig, kp, parts, fps=fps, window=window, start_frames=start,
                          background=seq.background, refine_process=refine_process)
    coder = BapEncoder(quant=2)
    times, tracks = [], []
    try:
        for i in range(len(seq.images)):
            t0 = time.perf_counter()
            for index, values, mask in pipe.process(i, seq.images[i]):
                coder.encode_values(values, mask, int(index * 1e6 / fps))
            times.append(time.perf_counter() - t0)
            tracks.append(pipe.last_track)
        for index, values, mask in pipe.flush():
            coder.encode_values(values, mask, int(index * 1e6 / fps))
    finally:
        pipe.close()
    return pipe, np.array(times), tracks


def _studio(rep: BenchReport, args) -> None:
    import cv2

    from encoder.studio import StudioConfig, load_or_render
    from shared.cli import default_cache_dir

    bvh = args.bvh
    if bvh is None:
        data = data_dir()
        cand = data / "mocap" / "07_01.bvh" if data else None
        if cand is not None and cand.exists():
            bvh = str(cand)
        else:
            rep.notes.append("../shared/data/mocap/07_01.bvh missing: the studio runs the "
                             "procedural gait instead")
    frames = 24 if args.quick else 50  # 2 s: the walk stays in all three views
    cfg = StudioConfig(frames=frames, bvh=bvh, seed=args.seed)
    seq = load_or_render(cfg, default_cache_dir())
    kp, ids, parts, start = seq.keypoints()
    T = len(seq.images)
    window = 10
    pipe, times, tracks = _run_pipeline(seq, kp, parts, start, cfg.fps, window)
    P = np.stack([t.points for t in tracks])
    truth = seq.points[:, ids]
    # A key point picked in a later frame (a part the first frame hides) counts from there.
    eligible = ((seq.visible[:, :, ids].sum(axis=1) >= 2)
                & (np.arange(T)[:, None] >= start[None, :]))
    tracked = np.isfinite(P[..., 0])
    err = np.linalg.norm(P - truth, axis=-1) * 1000
    e = err[tracked]
    rep.target("studio_keypoints", len(ids), "points", ">= 40")
    first = pipe.first_frame  # the key-point file's frame (most of the walker in view)
    rep.measure("studio_keypoints_picked_later", int((start > first).sum()), "points")
    rep.measure("studio_keypoint_frame", first, "")
    rep.target("studio_tracked_fraction", (tracked & eligible).sum() / max(eligible.sum(), 1),
               "", ">= 0.95")
    rep.target("studio_rms_3d_err", float(np.sqrt(np.mean(e ** 2))) if e.size else None, "mm",
               "<= 3")
    rep.target("studio_max_3d_err", float(e.max()) if e.size else None, "mm", "<= 20")
    rep.measure("studio_median_3d_err", float(np.median(e)) if e.size else None, "mm")
    # The same over the pairs the truth sees in two or more views. The tracker follows some
    # points the truth calls hidden: on 07_01 seed 0, 58 pairs at 30.6 mm RMS, 13 of them a
    # foot's sole under the studio's floor (its rigid feet roll through it, while the patch
    # around the point, on the foot, is followed: half their squared error), the rest on the
    # right arm and the shoulders.
    seen2 = seq.visible[:, :, ids].sum(axis=1) >= 2
    ev = err[tracked & seen2]
    rep.measure("studio_rms_3d_err_visible", float(np.sqrt(np.mean(ev ** 2))) if ev.size
                else None, "mm")
    rep.measure("studio_max_3d_err_visible", float(ev.max()) if ev.size else None, "mm")
    rep.measure("studio_tracked_pairs_hidden", int((tracked & ~seen2).sum()), "pairs")
    # What frame-to-frame LSM could follow with an exact prediction: a ceiling on the tracked
    # share of a patch tracker with these settings (benchmarks.reachable).
    reach = lsm_reachable(seq, ids, start, **tracker_settings(pipe.tracker))
    rep.measure("studio_lsm_reachable_fraction", reach.sum() / max(eligible.sum(), 1), "")
    rep.measure("studio_tracked_of_reachable",
                (tracked & reach).sum() / max(reach.sum(), 1), "")
    rep.notes.append(
        "studio reachable: the share of the visible pairs that the tracker's own LSM (15x15, "
        "its weights and sigma0 limit) carries from the truth in the last frame that saw the "
        f"point into the truth's neighbourhood ({REACH_PX:g} px) in two or more views, i.e. "
        "what frame-to-frame matching could track with an exact prediction; "
        "studio_tracked_of_reachable is the share of those the tracker kept")
    # The spatial matching's own precision from the true centre pixel (benchmarks.reachable).
    from encoder.tracker import REFINE_PX

    tr = pipe.tracker
    floor = spatial_floor(seq, ids, half_size=tr.half_size, lsm_sigma=tr.lsm_sigma,
                          refine_sigma=tr.refine_sigma, refine_px=REFINE_PX,
                          max_sigma0=tr.max_sigma0)
    rep.measure("studio_spatial_floor_rms_3d_err", floor["rms_mm"], "mm")
    rep.measure("studio_spatial_floor_median_3d_err", floor["median_mm"], "mm")
    rep.measure("studio_spatial_disparity_rms", floor["disparity_rms_px"], "px")
    rep.measure("studio_depth_per_disparity_px", floor["depth_per_px_mm"], "mm")
    rep.notes.append(
        "studio spatial floor: every second frame, each key point all three views see matched "
        "from its true centre pixel into both side views by the tracker's spatial LSM (started "
        "within 1 px of the true side pixel) and triangulated, no temporal step or filter: "
        f"{floor['matches']} of {floor['tried']} triangulated, {floor['rms_mm']:.1f} mm RMS "
        f"(median {floor['median_mm']:.1f}); the side views {floor['disparity_rms_px']:.2f} px "
        "RMS off along the epipolar line, and one pixel of disparity between the centre and a "
        f"side camera is {floor['depth_per_px_mm']:.0f} mm of depth here, so the 3-mm RMS "
        "target needs the disparity right to about a tenth of a pixel on a curved, "
        "foreshortened limb: the rig's short baselines, not the tracker, set this floor")
    rep.measure("studio_frames", T, "frames")
    # Steady state: after the body estimate of the first `window` frames (a one-off).
    steady = times[first + window + 1:]
    rep.measure("pipeline_throughput_all_keypoints",
                1.0 / steady.mean() if steady.size else None, "triplets/s")
    rep.measure("pipeline_body_estimate", times[first + window - 1], "s")
    # The target's own case: the same path for 40 key points (a subset of the file's, every
    # part kept), its own run.
    sub = keypoint_subset(parts, THROUGHPUT_KEYPOINTS)
    _, times40, _ = _run_pipeline(seq, kp[sub], [parts[k] for k in sub], start[sub], cfg.fps,
                                  window)
    steady40 = times40[first + window + 1:]
    rep.target("pipeline_throughput", 1.0 / steady40.mean() if steady40.size else None,
               "triplets/s", ">= 100")
    rep.measure("pipeline_throughput_keypoints", len(sub), "points")
    # The same with the silhouettes' refinement on a worker process (encode --refine-process,
    # encoder.refine_worker; the same output): what it gains on this machine, this hour (a
    # single pair of runs).
    _, proc40, _ = _run_pipeline(seq, kp[sub], [parts[k] for k in sub], start[sub], cfg.fps,
                                 window, refine_process=True)
    steady_proc = proc40[first + window + 1:]
    rep.measure("pipeline_throughput_refine_process",
                1.0 / steady_proc.mean() if steady_proc.size else None, "triplets/s")
    # Baseline: pyramidal Lucas-Kanade doing the temporal step alone, three views.
    pts = [seq.projections[0, c, ids].astype(np.float32).reshape(-1, 1, 2) for c in range(3)]
    t0 = time.perf_counter()
    for i in range(1, T):
        for c in range(3):
            nxt, _st, _err = cv2.calcOpticalFlowPyrLK(seq.images[i - 1, c], seq.images[i, c],
                                                     pts[c], None, winSize=(15, 15), maxLevel=3)
            pts[c] = nxt
    rep.measure("pyrlk_temporal_only_throughput", (T - 1) / (time.perf_counter() - t0),
                "triplets/s")
    rep.extra["studio"] = {"bvh": bvh, "frames": T, "keypoints": len(ids),
                           "tracked_per_frame": tracked.sum(axis=1).tolist(),
                           "eligible_per_frame": eligible.sum(axis=1).tolist()}
