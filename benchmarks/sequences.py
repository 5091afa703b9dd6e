"""Sequences: the whole encoder path on ten studio sequences, the figures changes are judged by.

One clip is not enough to judge a change of the tracker or the fit: the tracker-fit loop is
chaotic (a small change moves a single run by several millimetres), and the same clip with
another texture seed moves by about 10 mm (07_01: 42.6 and 50.2 mm). This bench runs
``MotionPipeline`` (the encoder without its transport: tracking, the body estimate, the fit,
the fixed-lag smoother) on ten studio sequences of 50 frames at 25 fps and reports, for each
and on average:

- ``mpjpe``: the fitted skeleton (the BAPs the encoder would code, on the body it estimated)
  against the studio's joints, mean over joints and frames (mm);
- ``angle``: the mean joint-angle error over hips, knees, ankles, shoulders and elbows (deg);
- ``tracked``: the share of (point, frame) pairs visible in two or more views (from the
  point's key-point frame on) that the tracker placed in 3-D;
- ``reachable``: the share of those pairs frame-to-frame LSM could follow from an exact
  prediction (:mod:`benchmarks.reachable`: a ceiling on ``tracked`` for a patch tracker with the
  tracker's settings), and ``tracked_of_reachable``: the share of those the tracker kept;
- ``rms``, ``median`` and ``worst``: the 3-D error of the tracked points (mm); the median is
  the steadiest of the figures (a change of the tracker's precision shows in it on every
  sequence, where the fit's MPJPE moves with the chaos of a few).

The sequences: the CMU walks 07_01, 02_01 and 08_01 (``../shared/data/mocap``) with texture
seeds 0 and 1, and the procedural gait with seeds 0-3 (without the data: the gait alone).
``--bvh FILE`` runs that clip with seeds 0 and 1 instead; ``--seed N`` adds N to every seed
(these ten were the tuning set of many changes, and their mean flatters: 12 other seeds of the
same clips (07_01 and 02_01 with seeds 4-6, 08_01 with 3-5, the gait with 7-9) averaged 36.3 mm where
these ten gave 26.5, so judge a change on a fresh ``--seed`` too);
``--set tuned`` runs those ten and eight more seeds of the same clips (the 18 the tracker's
changes were tuned on), ``--set held-out`` twelve others (07_01 and 02_01 seeds 4-6, 08_01
3-5, the gait 7-9), ``--set fresh`` the tuned set's clips at seeds 10 above (18 on which no
change was chosen: judge a change there too); ``--set runs`` the CMU runs 02_03 and 09_01 with seeds 0-3, which are
not yet followed well (fit MPJPE 61-122 mm); ``--jobs 2`` runs two sequences at a time (both cores:
about 3.5 minutes for both walking sets); ``--no-background`` tracks without the studio's
empty-set plates.
``--quick`` runs two sequences (07_01 and the gait, seed 0) of 16 frames. There are no targets:
the issues' targets are on single clips (``bapcast bench tracking``, ``fitting``); these are
the measures behind their notes.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from benchmarks.common import BenchReport, data_dir
from benchmarks.fitting import _errors
from benchmarks.reachable import lsm_reachable, tracker_settings

DESCRIPTION = "the encoder path on ten studio sequences (fit MPJPE, tracked share, 3-D error)"

log = logging.getLogger(__name__)

#: (clip, texture seed): None is the procedural gait.
SEQUENCES = (("07_01", 0), ("02_01", 0), (None, 0), (None, 1), (None, 2),
             ("07_01", 1), ("02_01", 1), ("08_01", 0), ("08_01", 1), (None, 3))
#: The sets the tracker's changes are judged on (``--set``): "tuned", the ten and eight more
#: of the same clips that changes were tuned on; "held-out", twelve that none was tuned on.
TUNED = SEQUENCES + (("07_01", 2), ("07_01", 3), ("02_01", 2), ("02_01", 3), ("08_01", 2),
                     (None, 4), (None, 5), (None, 6))
HELD_OUT = (("07_01", 4), ("07_01", 5), ("07_01", 6), ("02_01", 4), ("02_01", 5), ("02_01", 6),
            ("08_01", 3), ("08_01", 4), ("08_01", 5), (None, 7), (None, 8), (None, 9))
#: "runs": the CMU runs (about 3.5 m/s; 36 and 31 frames at 25 fps), which the tracker does
#: not yet follow (docs/ARCHITECTURE.md, "What is thin"): a change meant for them is judged
#: here, and on the two walking sets for what it costs the walks.
RUNS = tuple((clip, seed) for clip in ("02_03", "09_01") for seed in range(4))
#: "fresh": the tuned set's clips at seeds 10 above (18 sequences no change was chosen on):
#: the tuned set flatters (15.90 mm fit MPJPE where these give 20.40, the held-out 17.41).
FRESH = tuple((clip, seed + 10) for clip, seed in TUNED)
SETS = {"ten": SEQUENCES, "tuned": TUNED, "held-out": HELD_OUT, "fresh": FRESH, "runs": RUNS}
QUICK = (("07_01", 0), (None, 0))
FRAMES, FRAMES_QUICK = 50, 16
WINDOW = 10


def evaluate(seq, *, window: int = WINDOW, background: bool = True) -> dict:
    """The encoder path on one studio sequence against its truth (see the module); with
    ``background``, the tracker has the studio's empty-set plates (as the encoder does)."""
    from encoder.service import MotionPipeline

    kp, ids, parts, start = seq.keypoints()
    T = len(seq.images)
    pipe = MotionPipeline(seq.rig, kp, parts, fps=seq.fps, window=min(window, T - 2),
                          start_frames=start, texture=False,  # no BDP texture: the fit alone
                          background=seq.background if background else None)
    values, points = {}, []
    for i in range(T):
        for index, v, _mask in pipe.process(i, seq.images[i]):
            values[index] = v
        points.append(pipe.last_track.points)
    for index, v, _mask in pipe.flush():
        values[index] = v
    if not values:
        raise RuntimeError("the encoder path gave no BAP frames (no body estimate)")
    idx = np.array(sorted(values))
    err = _errors(seq, idx, np.stack([values[i] for i in idx]) * 1e-5, pipe.body.centres)
    P = np.stack(points)
    eligible = ((seq.visible[:, :, ids].sum(axis=1) >= 2)
                & (np.arange(T)[:, None] >= start[None, :]))
    tracked = np.isfinite(P[..., 0])
    e3 = np.linalg.norm(P - seq.points[:, ids], axis=-1)[tracked] * 1000
    reach = lsm_reachable(seq, ids, start, **tracker_settings(pipe.tracker))
    return {"mpjpe_mm": 1000 * float(np.mean(err["joint_err"])),
            "angle_deg": float(np.mean(err["angle_err"])),
            "tracked": float((tracked & eligible).sum() / max(eligible.sum(), 1)),
            "reachable": float(reach.sum() / max(eligible.sum(), 1)),
            "tracked_of_reachable": float((tracked & reach).sum() / max(reach.sum(), 1)),
            "rms_mm": float(np.sqrt(np.mean(e3 ** 2))) if e3.size else None,
            "median_mm": float(np.median(e3)) if e3.size else None,
            "worst_mm": float(e3.max()) if e3.size else None,
            "frames": T, "keypoints": len(ids)}


def _sequences(args) -> tuple[list[tuple[str | None, int]], list[str]]:
    notes = []
    if args.bvh:
        return [(args.bvh, 0), (args.bvh, 1)], notes
    data = data_dir()
    chosen = []
    for clip, seed in (QUICK if args.quick else SETS[getattr(args, "set", None) or "ten"]):
        if clip is None:
            chosen.append((None, seed))
        elif data is not None and (data / "mocap" / f"{clip}.bvh").exists():
            chosen.append((str(data / "mocap" / f"{clip}.bvh"), seed))
        else:
            notes.append(f"../shared/data/mocap/{clip}.bvh missing: {clip} seed {seed} not run")
    return chosen, notes


def _one(clip: str | None, seed: int, frames: int, background: bool) -> dict:
    """One sequence rendered (or loaded from the cache) and evaluated."""
    from encoder.studio import StudioConfig, load_or_render
    from shared.cli import default_cache_dir

    t0 = time.perf_counter()
    seq = load_or_render(StudioConfig(frames=frames, bvh=clip, seed=seed), default_cache_dir())
    row = evaluate(seq, background=background)
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def run(args) -> BenchReport:
    from shared.cli import Progress

    rep = BenchReport("sequences")
    chosen, notes = _sequences(args)
    rep.notes += notes
    frames = FRAMES_QUICK if args.quick else FRAMES
    background = getattr(args, "use_background", None) is not False
    jobs = max(1, int(getattr(args, "jobs", None) or 1))
    progress = Progress("sequences")
    todo = [(f"{Path(clip).stem if clip else 'gait'}_s{seed + args.seed}",
             (clip, seed + args.seed, frames, background)) for clip, seed in chosen]
    results: dict[str, dict] = {}
    if jobs == 1:
        for name, job in todo:
            results[name] = _one(*job)
            log.info("%s: %s", name, results[name])
            progress(len(results), len(todo))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # Fresh interpreters (spawn): each worker opens its own OSMesa context.
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_one, *job): name for name, job in todo}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                log.info("%s: %s", futures[fut], results[futures[fut]])
                progress(len(results), len(todo))
    rows = {name: results[name] for name, _job in todo}  # in the set's order
    for key, unit in (("mpjpe_mm", "mm"), ("angle_deg", "deg"), ("tracked", ""),
                      ("reachable", ""), ("tracked_of_reachable", ""), ("rms_mm", "mm"),
                      ("median_mm", "mm"), ("worst_mm", "mm")):
        vals = [r[key] for r in rows.values() if r[key] is not None]
        short = key.rsplit("_", 1)[0] if unit else key
        rep.measure(f"mean_{short}", float(np.mean(vals)) if vals else None, unit)
    for name, r in rows.items():
        rep.measure(f"mpjpe_{name}", r["mpjpe_mm"], "mm")
        rep.measure(f"tracked_{name}", r["tracked"], "")
    rep.extra["sequences"] = rows
    rep.notes.append(f"{len(rows)} sequences of {frames} frames at 25 fps, window {WINDOW}; "
                     "the mean is over sequences"
                     + ("" if background else "; without the studio's background plates"))
    if args.quick:
        rep.notes.append(f"--quick: {len(rows)} sequences of {frames} frames; the figures of "
                         "the notes are for the full run")
    return rep
