"""Fitting: the skeleton fitted by the full encoder path against the studio's truth.

Targets (issue 5), on the studio driven by 02_01.bvh and 07_01.bvh (25 fps, three views, the
full encoder path from images): MPJPE <= 15 mm (mean over joints and frames) and its 95th
percentile <= 30 mm; mean absolute joint-angle error <= 2 degrees over hips, knees, ankles,
shoulders and elbows; BDP segment lengths within 1 % of the truth. The same figures are printed
for the fit given the true 3-D key points (the key-point file's points, every frame: tracking
error apart from fitting error), and given every point the studio placed (also those no
key-point file holds: the fit's own accuracy where every segment carries points).

Beside each angle target, ``joint_angle_err_keypointed`` (a measure) averages only the joints
whose own segment (the thigh for a hip, the forearm for an elbow) holds at least
:data:`KEYPOINTED_MIN` key points: a joint the key-point file gives no points to turn (02_01's
left upper arm and forearm, never seen in two views) is the gait prior's guess, not the fit's
error, and this shows how much of the angle error that is. ``gait_prior_bound_<clip>``
(a measure) is what the best such guess could reach there: the studio's true motion with the
limb taken from its counterpart's true angles half a stride before (the gait prior's own
rule, :data:`encoder.fit.GAIT_HALF_PERIOD_S`), its mean angle error over those joints
against the truth.

``*_true_where_tracked`` (measures) split the tracked line's error in two: the same fit given
the *true* 3-D key points at exactly the (point, frame) pairs the tracker placed, and nothing
where it lost them. What separates it from the tracked line is the tracker's precision (and
its gross errors); what separates it from ``true_keypoints`` is its coverage, the pairs it
lost. On 07_01 (seed 0) the tracked fit is 23.3 mm, the true points where tracked 16.6 mm, the
true key points 2.6 mm: most of the error is coverage, mostly the far-side (left) arm, which
the tracker keeps in 3-5 of the 12-21 frames it could be matched in (given exactly there too,
11.7 mm).

The tracked line is what the encoder sends: the per-frame fit through its fixed-lag smoother
(:mod:`encoder.smoothing`). The two true-point lines are the per-frame fit of ``bapcast fit``
(its default): smoothing clean points only blurs them (all points 0.90 -> 1.85 mm).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from benchmarks.common import BenchReport, data_dir

DESCRIPTION = "skeleton fit (MPJPE, joint angles, BDP lengths) vs the studio truth"

log = logging.getLogger(__name__)

CLIPS = ("02_01", "07_01")
# The fit of tracked key points; of the key points' true positions; of every studio point's.
SOURCES = ("tracked", "true_keypoints", "all_true_points")
ANGLE_JOINTS = ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_shoulder",
                "r_shoulder", "l_elbow", "r_elbow")
#: Key points a joint's own segment needs for the joint to count as keypointed.
KEYPOINTED_MIN = 2


def run(args) -> BenchReport:
    rep = BenchReport("fitting")
    data = data_dir()
    clips = [args.bvh] if args.bvh else [
        str(data / "mocap" / f"{c}.bvh") for c in CLIPS
        if data is not None and (data / "mocap" / f"{c}.bvh").exists()]
    if not clips:
        rep.notes.append("no BVH clips (../shared/data/mocap missing): the procedural gait")
        clips = [None]
    frames = 20 if args.quick else 50
    per_clip = {}
    for clip in clips:
        per_clip[clip or "gait"] = _clip(clip, frames, args.seed)
    for source in SOURCES:
        rows = [m[source] for m in per_clip.values()]
        err = np.concatenate([r["joint_err"] for r in rows])
        ang = np.concatenate([r["angle_err"] for r in rows])
        seg = np.concatenate([r["segment_err"] for r in rows])
        tag = "" if source == "tracked" else f"_{source}"
        rep.target(f"mpjpe{tag}", 1000 * float(np.mean(err)), "mm", "<= 15")
        rep.target(f"mpjpe_p95{tag}", 1000 * float(np.percentile(err, 95)), "mm", "<= 30")
        rep.target(f"joint_angle_err{tag}", float(np.mean(ang)), "deg", "<= 2")
        rep.target(f"bdp_segment_err{tag}", 100 * float(np.max(seg)), "%", "<= 1")
        if source == "tracked":
            # The tracker's coverage apart from its precision (see the module).
            where = [m["true_where_tracked"] for m in per_clip.values()]
            e = np.concatenate([r["joint_err"] for r in where])
            rep.measure("mpjpe_true_where_tracked", 1000 * float(np.mean(e)), "mm")
            rep.measure("mpjpe_p95_true_where_tracked", 1000 * float(np.percentile(e, 95)),
                        "mm")
            rep.measure("joint_angle_err_true_where_tracked",
                        float(np.mean(np.concatenate([r["angle_err"] for r in where]))), "deg")
        if source != "all_true_points":  # there every segment carries points
            # angle_err is joint-major: a row of frames per joint of ANGLE_JOINTS.
            kept = np.concatenate([m[source]["angle_err"].reshape(len(ANGLE_JOINTS), -1)[
                m["keypointed"]].ravel() for m in per_clip.values()])
            rep.measure(f"joint_angle_err_keypointed{tag}",
                        float(np.mean(kept)) if kept.size else None, "deg")
    # Per clip through tracking: the figures above mix clips whose unseen limbs differ.
    for name, v in per_clip.items():
        short = Path(name).stem if name != "gait" else name
        rep.measure(f"mpjpe_{short}", 1000 * float(np.mean(v["tracked"]["joint_err"])), "mm")
        rep.measure(f"mpjpe_true_where_tracked_{short}",
                    1000 * float(np.mean(v["true_where_tracked"]["joint_err"])), "mm")
        rep.measure(f"mpjpe_true_keypoints_{short}",
                    1000 * float(np.mean(v["true_keypoints"]["joint_err"])), "mm")
        rep.measure(f"bdp_segment_err_{short}", 100 * float(np.max(v["tracked"]["segment_err"])),
                    "%")
    rep.extra["clips"] = {k: {s: {"mpjpe_mm": 1000 * float(np.mean(v[s]["joint_err"])),
                                  "angle_deg": float(np.mean(v[s]["angle_err"]))}
                              for s in (*SOURCES, "true_where_tracked")}
                          for k, v in per_clip.items()}
    for k, v in per_clip.items():
        rep.extra["clips"][k]["joints_not_keypointed"] = [
            j for j, ok in zip(ANGLE_JOINTS, v["keypointed"]) if not ok]
        if v["gait_bound"] is not None:
            short = Path(k).stem if k != "gait" else k
            rep.measure(f"gait_prior_bound_{short}", v["gait_bound"], "deg")
            rep.extra["clips"][k]["gait_prior_bound_per_joint"] = v["gait_bound_joints"]
    if args.quick:
        rep.notes.append("--quick: 20 frames per clip; the targets are for the full run")
    return rep


def _clip(clip, frames: int, seed: int) -> dict:
    from encoder.fitting import fit_points
    from encoder.service import MotionPipeline
    from encoder.studio import StudioConfig, load_or_render
    from shared.cli import default_cache_dir

    seq = load_or_render(StudioConfig(frames=frames, bvh=clip, seed=seed), default_cache_dir())
    kp, ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, fps=seq.fps, window=10, start_frames=start,
                          texture=False,  # the BDP's texture does not enter the fit
                          background=seq.background)
    values = {}
    placed = np.zeros((len(seq.images), len(ids)), bool)  # the tracker's 3-D points
    for i in range(len(seq.images)):
        for index, v, _mask in pipe.process(i, seq.images[i]):
            values[index] = v
        placed[i] = pipe.last_track.tracked
    for index, v, _mask in pipe.flush():  # the frames the smoother still held
        values[index] = v
    idx = np.array(sorted(values))
    tracked = _errors(seq, idx, np.stack([values[i] for i in idx]) * 1e-5, pipe.body.centres)
    # From the key-point file's frame (most of the walker in view) on, as the encoder.
    everything = np.arange(pipe.first_frame, len(seq.images))
    out = {"tracked": tracked, "keypointed": keypointed_joints(parts)}
    missing = [j for j, ok in zip(ANGLE_JOINTS, out["keypointed"]) if not ok]
    per_joint = gait_prior_bound(seq, missing)
    out["gait_bound_joints"] = per_joint
    out["gait_bound"] = float(np.mean(list(per_joint.values()))) if per_joint else None
    # The true key points as the encoder knows them: each from the frame it was picked in.
    true_kp = seq.points[:, ids].copy()
    true_kp[np.arange(len(true_kp))[:, None] < start[None, :]] = np.nan
    # The key points face the cameras (the encoder's body estimate starts from that); every
    # point lies all round the body.
    where_tracked = np.where(placed[:, :, None], seq.points[:, ids], np.nan)
    for source, pts, pts_parts, seen_from in (
            ("true_where_tracked", where_tracked[everything], parts, seq.rig.viewpoint),
            ("true_keypoints", true_kp[everything], parts, seq.rig.viewpoint),
            ("all_true_points", seq.points[everything], list(seq.point_parts), None)):
        truth_fit = fit_points(pts, pts_parts, seq.fps, window=10, viewpoint=seen_from)
        out[source] = _errors(seq, everything, truth_fit.bap_values * 1e-5, truth_fit.centres)
    return out


def gait_prior_bound(seq, joints) -> dict[str, float]:
    """Per joint of ``joints`` (names of :data:`ANGLE_JOINTS`), the mean angle error (deg)
    against the truth of the gait prior's rule applied to the true motion: each fitted BAP of
    the joint's limb taken from its counterpart on the other side
    :data:`encoder.fit.GAIT_HALF_PERIOD_S` before (the frames with such a past only)."""
    from scipy.spatial.transform import Rotation

    from encoder.fit import _MIRROR, FIT_BAPS, GAIT_HALF_PERIOD_S
    from shared.skeleton import JOINT_INDEX, baps_to_pose_batch

    d = round(GAIT_HALF_PERIOD_S * seq.fps)
    if not joints or len(seq.bap_values) <= d:
        return {}
    ids = np.array(FIT_BAPS) - 1
    params = seq.bap_values[:, ids]
    limb = _MIRROR >= 0
    guess = seq.bap_values[d:].copy()
    guess[:, ids[limb]] = params[:-d][:, _MIRROR[limb]]
    rots, _ = baps_to_pose_batch(guess)
    out = {}
    for name in joints:
        j = JOINT_INDEX[name]
        rel = Rotation.from_matrix(np.einsum("tji,tjk->tik", rots[:, j],
                                             seq.joint_rotations[d:, j]))
        out[name] = float(np.degrees(rel.magnitude()).mean())
    return out


def keypointed_joints(parts) -> np.ndarray:
    """Which of :data:`ANGLE_JOINTS` (bool per joint) have at least :data:`KEYPOINTED_MIN` of
    the points of body parts ``parts`` on their own segment."""
    from encoder.service import part_joints

    owners = part_joints(list(parts))
    return np.array([owners.count(j) >= KEYPOINTED_MIN for j in ANGLE_JOINTS])


def _errors(seq, idx: np.ndarray, values_si: np.ndarray, centres: np.ndarray) -> dict:
    """Joint position errors (m), joint angle errors (deg) and segment length errors (ratio)."""
    from scipy.spatial.transform import Rotation

    from shared.skeleton import JOINT_INDEX, PARENTS, baps_to_pose_batch, forward_kinematics

    rots, trans = baps_to_pose_batch(values_si)
    pos, _glob = forward_kinematics(rots, trans, centres)
    joint_err = np.linalg.norm(pos - seq.joint_positions[idx], axis=-1).ravel()
    ang = []
    for name in ANGLE_JOINTS:
        j = JOINT_INDEX[name]
        # R_fit^T R_true per frame: the angle between the fitted and the true local rotation.
        rel = Rotation.from_matrix(np.einsum("tji,tjk->tik", rots[:, j],
                                             seq.joint_rotations[idx, j]))
        ang.append(np.degrees(rel.magnitude()))
    seg = []
    for j, parent in enumerate(PARENTS):
        if parent < 0:
            continue
        true_len = np.linalg.norm(seq.centres[j] - seq.centres[parent])
        if true_len > 1e-6:
            seg.append(abs(np.linalg.norm(centres[j] - centres[parent]) / true_len - 1))
    return {"joint_err": joint_err, "angle_err": np.concatenate(ang),
            "segment_err": np.array(seg)}
