"""The studio and the encoder pipeline against the studio's truth (a short sequence)."""

import numpy as np
import pytest

from encoder.fit import PoseFitter, estimate_body, model_points
from encoder.service import MotionPipeline
from encoder.smoothing import SMOOTH_LAG


@pytest.fixture(scope="module")
def seq(studio16):
    return studio16


def test_studio_truth_is_consistent(seq):
    T, C, H, W = seq.images.shape
    assert (T, C, H, W) == (16, 3, 480, 640) and seq.images.std() > 20
    # Projections of the truth points equal the rig's projection; visible points lie in the image.
    assert np.allclose(seq.projections[3], seq.rig.project(seq.points[3]))
    vis = seq.visible[0]
    assert vis.sum() > 0.6 * vis.size
    uv = seq.projections[0][vis]
    assert np.all((uv >= 0) & (uv < [W, H]))
    kf = seq.keypoint_file()
    parts = {p["part"] for p in kf["points"]}
    assert len(kf["points"]) >= 20 and {"r_thigh", "r_shank", "torso", "head"} <= parts
    # Frames differ over time (the body walks).
    assert np.abs(seq.images[0].astype(int) - seq.images[8]).mean() > 1


def test_studio_background_is_its_empty_set(seq, tmp_path):
    """The studio's plates are its frames without the person: equal to every frame away from
    the body (the truth's points lie where they differ), the same as rendered on their own,
    and kept in (and restored from) the studio's cache."""
    from encoder.studio import load_or_render, render_background

    bg = seq.background
    assert bg.shape == seq.images.shape[1:] and bg.dtype == np.uint8
    for i in (0, 9):
        differs = np.abs(seq.images[i].astype(int) - bg) > 3
        assert 0.01 < differs.mean() < 0.15  # the person covers a few percent of each view
        uv = np.round(seq.projections[i][seq.visible[i]]).astype(int)
        views = np.nonzero(seq.visible[i])[0]
        assert differs[views, uv[:, 1], uv[:, 0]].mean() > 0.9  # key points are on the body
    assert np.array_equal(render_background(seq.config, seq.rig.cameras), bg)
    cfg = seq.config.__class__(frames=2)
    first = load_or_render(cfg, tmp_path)
    again = load_or_render(cfg, tmp_path)  # from the cache
    assert np.array_equal(first.background, again.background)
    assert np.array_equal(first.background, bg)  # the same empty studio


def test_studio_draws_the_rigid_feet_whole_in_front_of_the_floor(seq):
    """The studio's rigid foot dips up to 5 cm below the floor in this gait (frame 5; a real
    foot rolls over its toes there). It is drawn whole, as the truth's points say it is: the
    vertices under the floor show the body in every view, not the floor over them (measured:
    83-94 % of them; the rest round to a pixel at the silhouette's edge. Drawn behind the floor,
    0-6 %)."""
    from shared.body import build_body, skin
    from shared.skeleton import baps_to_pose_batch, forward_kinematics

    rots, trans = baps_to_pose_batch(seq.bap_values)
    pos, glob = forward_kinematics(rots, trans * seq.config.subject_scale, seq.centres)
    verts = skin(build_body(seq.centres), pos[5], glob[5])
    under = verts[verts[:, 1] < -0.03]
    assert len(under) >= 5  # the premise: the foot is well below the floor
    for c, cam in enumerate(seq.rig.cameras):
        uv = np.round(cam.project(under)).astype(int)
        differs = np.abs(seq.images[5, c].astype(int) - seq.background[c]) > 3
        assert differs[uv[:, 1], uv[:, 0]].mean() > 0.75, cam.name


def test_studio_key_points_keep_off_the_image_edge():
    """The studio's picker clicks no point within 12 px of the centre view's edge, where the
    matching window and the side views' search leave the image: with the cameras at 2.6 m the
    body fills the frame, and points 6.6 and 10.7 px from the edge were picked before."""
    from encoder.studio import KEYPOINT_MARGIN_PX, StudioConfig, render_sequence

    assert KEYPOINT_MARGIN_PX == 12
    seq = render_sequence(StudioConfig(frames=2, supersample=1, distance=2.6))
    kp, _ids, parts, _start = seq.keypoints()
    H, W = seq.images.shape[-2:]
    edge = np.minimum.reduce([kp[:, 0], W - 1 - kp[:, 0], kp[:, 1], H - 1 - kp[:, 1]])
    assert len(kp) >= 40 and len(set(parts)) >= 10
    assert edge.min() > KEYPOINT_MARGIN_PX - 0.01  # key-point files keep two decimals


def test_fit_on_true_points_recovers_joints(seq):
    body, params = estimate_body(seq.points[:8], seq.point_joints, seq.point_parts)
    assert abs(body.scale - 1.0) < 0.03
    fitter = PoseFitter(body)
    fitter.reset(params[-1])
    err = []
    for i in range(8, 16):
        x = fitter.fit(seq.points[i])
        _, joints = model_points(x, body.centres, body.point_joint, body.offsets)
        err.append(np.linalg.norm(joints - seq.joint_positions[i], axis=1).mean())
    assert np.mean(err) < 0.08  # thin fit; issue 5 sets the real target


def test_pipeline_tracks_and_emits_baps(seq):
    kp, ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, window=6, start_frames=start)
    out = []
    errs = []
    marked = hidden = 0
    for i in range(16):
        out += pipe.process(i, seq.images[i])
        e = np.linalg.norm(pipe.last_track.points - seq.points[i, ids], axis=1)
        errs.append(np.nanmedian(e))
        if i < 6:
            assert pipe.last_occluded is None  # no skeleton yet to predict occlusion
        elif i > 6:
            occ = pipe.last_occluded
            marked += occ.sum()
            hidden += (occ & ~seq.visible[i][:, ids]).sum()
    # The smoother holds the last SMOOTH_LAG frames until the stream ends.
    assert [o[0] for o in out] == list(range(16 - SMOOTH_LAG))
    out += pipe.flush()
    assert [o[0] for o in out] == list(range(16)) and not pipe.flush()
    assert np.all(np.isfinite(out[-1][1][out[-1][2]]))
    assert np.median(errs) < 0.02  # median 3-D key-point error below 2 cm
    assert pipe.bdp() is not None
    # The BDP carries the subject's texture, taken from the window's frames as fitted: it
    # correlates with the studio's own texture (the v-flipped atlas does not).
    import cv2

    from encoder.texture import TEXTURE_SIZE, atlas_map
    from shared.body import build_body, noise_texture

    atlas = pipe.bdp().texture_image()
    assert atlas.shape == (TEXTURE_SIZE, TEXTURE_SIZE) and pipe.texture_frames == list(range(6))
    assert 0.2 < pipe.texture_seen < 0.8
    truth = cv2.resize(noise_texture(1280, seed=seq.config.seed + 1), atlas.shape,
                       interpolation=cv2.INTER_AREA)
    covered = atlas_map(build_body(seq.centres)).covered
    corr = [np.corrcoef(atlas[covered].astype(float), t[covered].astype(float))[0, 1]
            for t in (truth, truth[::-1])]
    assert corr[0] > 0.1 and abs(corr[1]) < 0.05, corr  # 0.17 and -0.002 (unseen: means)
    # The views the fitted skeleton says the body hides are mostly truly hidden.
    assert marked >= 10
    assert hidden / marked > 0.7  # 81 of 90


def test_studio_picks_a_part_the_first_frame_hides_where_it_shows(seq):
    """A part frame 0 shows no point of is picked in the first frame where three of its points
    show in the centre view and keep showing for two more frames; those points carry that
    frame, the others none."""
    import dataclasses

    from encoder.studio import LATE_KEYPOINT_FRAMES

    c = seq.rig.centre
    shank = np.array([p == "r_shank" for p in seq.point_parts])
    vis = seq.visible.copy()
    vis[:3, c, shank] = False  # hidden in frames 0-2
    vis[4, c, shank] = False  # and out again in frame 4: frame 3 shows them for one frame only
    hidden = dataclasses.replace(seq, visible=vis)
    doc = hidden.keypoint_file()
    late = [p for p in doc["points"] if "frame" in p]
    assert late and {p["part"] for p in late} == {"r_shank"}
    assert {p["frame"] for p in late} == {5}
    assert {p["id"] for p in late} == set(np.flatnonzero(shank & vis[5, c]).tolist())
    assert len(late) >= 3
    for p in late:
        np.testing.assert_allclose([p["x"], p["y"]], seq.projections[5, c, p["id"]], atol=0.006)
    _kp, ids, _parts, start = hidden.keypoints()
    assert list(start[[i for i, k in enumerate(ids) if shank[k]]]) == [5] * len(late)
    assert not start[[i for i, k in enumerate(ids) if not shank[k]]].any()
    # Not shown within LATE_KEYPOINT_FRAMES: not picked at all.
    vis[: LATE_KEYPOINT_FRAMES + 3, c, shank] = False
    never = dataclasses.replace(seq, visible=vis).keypoint_file()
    assert not any(p["part"] == "r_shank" for p in never["points"])


def test_studio_picks_where_most_of_the_body_is_in_view(seq):
    """A walker entering the centre view (08_01's shows 3 of 17 joints in frame 0) is picked
    in the first frame that shows at least half of its joints 12 px inside it: the file's
    frame, and the frame of every point the encoder reads."""
    import dataclasses

    from encoder.studio import KEYPOINT_VIEW_SHARE

    c = seq.rig.centre
    assert seq.keypoint_file()["frame"] == 0  # the procedural walker starts in view
    pos = seq.joint_positions.copy()
    J = pos.shape[1]
    out = int(np.floor((1 - KEYPOINT_VIEW_SHARE) * J)) + 1  # one more than may be out
    # One joint out of view in frames 0-4 (it is still picked in frame 0) ...
    pos[:5, 10] += seq.rig.cameras[c].R[0] * 5.0
    assert dataclasses.replace(seq, joint_positions=pos).keypoint_file()["frame"] == 0
    # ... and more than half of them in frames 0-2: 5 m to the side.
    pos[:3, :out] += seq.rig.cameras[c].R[0] * 5.0
    late = dataclasses.replace(seq, joint_positions=pos)
    doc = late.keypoint_file()
    assert doc["frame"] == 3
    kp, ids, _parts, start = late.keypoints()
    assert set(start) == {3}
    np.testing.assert_allclose(kp, seq.projections[3, c, ids], atol=0.006)
    assert set(ids) == set(np.flatnonzero(seq.visible[3, c]).tolist()) & set(ids)


def test_pipeline_starts_at_the_key_points_frame(seq, monkeypatch):
    """Key points picked in frame 3 (a key-point file's ``frame``): frames 0-2 give nothing
    (all lost), tracking starts in frame 3 and the BAPs from the window's end on."""
    kp, ids, parts, _start = seq.keypoints()
    c = seq.rig.centre
    keep = seq.visible[3, c, ids]
    kp, ids = seq.projections[3, c, ids[keep]], ids[keep]
    parts = [p for p, k in zip(parts, keep) if k]
    pipe = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=np.full(len(kp), 3),
                          smooth_lag=0)
    assert pipe.first_frame == 3
    got = []
    for i in range(12):
        got.append(pipe.process(i, seq.images[i]))
        if i < 3:
            assert not got[-1] and not pipe.last_track.tracked.any()
            assert (pipe.last_track.status == 1).all()  # LOST
    assert [o[0] for o in got[6]] == [3, 4, 5, 6] and [o[0] for o in got[7]] == [7]
    e = np.linalg.norm(pipe.last_track.points - seq.points[11, ids], axis=1)
    assert np.nanmedian(e) < 0.02 and pipe.last_track.tracked.mean() > 0.5
    assert pipe.bdp().texture is not None and pipe.texture_frames == [3, 4, 5, 6]
    # The frames after the estimate add to the texture every TEXTURE_REFINE_EVERY frames;
    # at the end of the refinement the BDP changes where they showed more of the body by
    # TEXTURE_REFINE_GAIN (one more frame of this short gait shows 1 % more: the gain set
    # under and over that).
    from encoder import service

    every = service.TEXTURE_REFINE_EVERY
    for gain, changes in ((0.005, True), (0.05, False)):
        monkeypatch.setattr(service, "TEXTURE_REFINE_GAIN", gain)
        refine = MotionPipeline(seq.rig, kp, parts, window=4,
                                start_frames=np.full(len(kp), 3), smooth_lag=0,
                                texture_refine_frames=every)
        for i in range(6 + every + 1):
            refine.process(i, seq.images[i])
            if i == 6:
                first, seen0 = refine.bdp(), refine.texture_seen
        assert refine._texture_acc is None  # the refinement is over
        assert refine._texture_pool is None and not refine._texture_jobs  # its worker too
        if changes:
            assert refine.texture_frames == [3, 4, 5, 6, 6 + every]
            assert refine.texture_seen >= seen0 + gain
            assert refine.bdp_version == 1 and refine.bdp() != first
            assert refine.bdp().texture != first.texture
            assert np.array_equal(refine.bdp().centres, first.centres)
        else:
            assert refine.texture_frames == [3, 4, 5, 6] and refine.texture_seen == seen0
            assert refine.bdp_version == 0 and refine.bdp() == first
    off = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=np.full(len(kp), 3),
                         smooth_lag=0, texture=False)
    for i in range(8):
        off.process(i, seq.images[i])
    assert off.bdp() is not None and off.bdp().texture is None and not off.texture_frames


def test_a_failed_refining_frame_raises_at_the_end_of_the_refinement(seq, monkeypatch):
    """The texture's refining frames run on a worker thread: an error there is raised by the
    frame that ends the refinement (not lost with the thread), and the worker is stopped."""
    from encoder import service, texture

    kp, ids, parts, _start = seq.keypoints()
    c = seq.rig.centre
    keep = seq.visible[3, c, ids]
    kp, parts = seq.projections[3, c, ids[keep]], [p for p, k in zip(parts, keep) if k]
    every = 3  # (the 16-frame gait is too short for the default's two refining frames)
    monkeypatch.setattr(service, "TEXTURE_REFINE_EVERY", every)
    pipe = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=np.full(len(kp), 3),
                          smooth_lag=0, texture_refine_frames=2 * every)
    for i in range(7):  # through the body estimate (frame 6), whose texture is taken here
        pipe.process(i, seq.images[i])
    assert pipe._texture_acc is not None

    def broken(self, vertices, cameras, images):
        raise RuntimeError("texel sampling failed")

    monkeypatch.setattr(texture.TextureAccumulator, "add", broken)
    for i in range(7, 6 + 2 * every):  # a refining frame queued, nothing raised yet
        pipe.process(i, seq.images[i])
    assert len(pipe._texture_jobs) == 1 and pipe._texture_pool is not None
    with pytest.raises(RuntimeError, match="texel sampling failed"):
        pipe.process(6 + 2 * every, seq.images[6 + 2 * every])
    assert pipe._texture_pool is None and not pipe._texture_jobs


def test_body_estimate_waits_for_a_point_picked_after_the_window(seq):
    """With a key point picked in frame 8 and a 4-frame window, the body estimate waits until
    it has been tracked for LATE_POINT_FRAMES frames (frames 8-10), then gives the BAPs of
    every frame since the start at once, and the body places that point from what it saw."""
    from encoder.service import LATE_POINT_FRAMES

    kp, ids, parts, start = seq.keypoints()
    c = seq.rig.centre
    k = next(i for i, (p, pid) in enumerate(zip(parts, ids))
             if p == "r_shank" and seq.visible[8:12, :, pid].all())
    kp = kp.copy()
    kp[k] = seq.projections[8, c, ids[k]]
    start = start.copy()
    start[k] = 8
    pipe = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=start, smooth_lag=0)
    got = [pipe.process(i, seq.images[i]) for i in range(13)]
    ready = 8 + LATE_POINT_FRAMES - 1
    assert all(not g for g in got[:ready])
    assert [o[0] for o in got[ready]] == list(range(ready + 1))
    assert [o[0] for o in got[ready + 1]] == [ready + 1]
    assert np.isfinite(pipe.last_track.points[k]).all()
    assert pipe.body.known is None or pipe.body.known[k]
    # The texture comes from the last TEXTURE_FRAMES frames of the window only.
    from encoder.service import TEXTURE_FRAMES

    assert pipe.texture_frames == list(range(ready + 1 - TEXTURE_FRAMES, ready + 1))
    with pytest.raises(ValueError, match="start_frames"):
        MotionPipeline(seq.rig, kp, parts, start_frames=start[:-1])


def test_body_estimate_needs_a_share_of_the_window_per_point():
    """A point takes part in the body estimate when the window placed it in 30 % of its
    frames, at least two, never more than a late-picked point is given (LATE_POINT_FRAMES)."""
    from encoder.service import LATE_POINT_FRAMES, _min_window_frames

    assert [_min_window_frames(w) for w in (3, 4, 6, 7, 10)] == [2, 2, 2, 3, 3]
    assert all(_min_window_frames(w) <= LATE_POINT_FRAMES for w in range(3, 200))


def test_points_without_an_offset_are_rejected_off_their_segments_surface(seq):
    """A point whose offset the body estimate did not learn is checked against its segment's
    capsule in the fitted pose: at its true place (on the body's surface) it stays, 12 cm off
    the surface it is rejected, and a point with a known offset is left to the fit."""
    from dataclasses import replace

    from encoder.service import SURFACE_GATE_M

    kp, ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, window=6, start_frames=start, texture=False)
    for i in range(9):
        pipe.process(i, seq.images[i])
    params = pipe.fitter.fit(pipe.last_track.points)
    located = pipe.fitter.joints_located()
    on = np.flatnonzero(located[pipe.body.point_joint] & pipe.body.known
                        & np.array([p in ("r_thigh", "l_thigh", "torso") for p in parts]))
    assert on.size >= 3
    truth = seq.points[8, ids]
    assert SURFACE_GATE_M is not None and SURFACE_GATE_M < 0.12
    pipe.fitter.body = replace(pipe.fitter.body, known=pipe.body.known.copy())
    pipe.fitter.body.known[on] = False  # as if the body estimate had not learned them
    assert pipe._off_surface(truth, params).size == 0
    # 12 cm out, away from the axis of the segment's capsule in the fitted pose.
    from encoder.fit import params_to_values
    from shared.body import body_segments
    from shared.skeleton import JOINT_INDEX, baps_to_pose_batch, forward_kinematics

    rots, trans = baps_to_pose_batch(params_to_values(params))
    pos, glob = forward_kinematics(rots, trans, pipe.body.centres)
    segs = {sg.name: sg for sg in body_segments(pipe.body.centres, pipe.body.girths)}
    moved = truth.copy()
    for k in on:
        sg = segs[parts[k]]
        j = JOINT_INDEX[sg.joint]
        a = pos[j] + glob[j] @ (sg.start - pipe.body.centres[j])
        b = pos[j] + glob[j] @ (sg.end - pipe.body.centres[j])
        t = np.clip((truth[k] - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        away = truth[k] - (a + t * (b - a))
        moved[k] += 0.12 * away / np.linalg.norm(away)
    assert set(pipe._off_surface(moved, params).tolist()) == set(on.tolist())
    pipe.fitter.body.known[on] = True  # known: the fit's own outlier test, not this one
    assert pipe._off_surface(moved, params).size == 0


def test_the_windows_frames_have_their_limbs_refined(seq, monkeypatch):
    """The body estimate's own frames come out with their held and seen limbs refined as
    every later frame's are (the studio's plates known): with no key point on the right arm
    the window's poses guess it, and what comes out moves only limb rotations, bringing the
    arm nearer the truth (elbow and wrist 93 -> 56 mm in the first frame, 93 -> 82 over the
    six; less than without the hold along the body's left-right axis, which keeps the guess's
    lateral place: see ``encoder.silhouette.LATERAL_WEIGHT``)."""
    from encoder import service
    from encoder.fit import params_to_values
    from protocol.bap_table import BAPS, ROTATION_UNIT
    from shared.skeleton import JOINT_INDEX, bap_units_to_si, baps_to_pose_batch, forward_kinematics

    estimated = {}
    estimate = service.estimate_body

    def recording(*args, **kwargs):
        body, params = estimate(*args, **kwargs)
        estimated["params"] = params.copy()
        return body, params

    monkeypatch.setattr(service, "estimate_body", recording)
    kp, _ids, parts, start = seq.keypoints()
    keep = np.array([p not in ("r_upper_arm", "r_forearm", "r_hand") for p in parts])
    pipe = MotionPipeline(seq.rig, kp[keep], [p for p, k in zip(parts, keep) if k], window=6,
                          start_frames=start[keep], smooth_lag=0, texture=False,
                          background=seq.background)
    out = []
    for i in range(6):
        out += pipe.process(i, seq.images[i])
    assert [o[0] for o in out] == list(range(6))
    guessed = np.array([params_to_values(p) / ROTATION_UNIT for p in estimated["params"]])
    refined = np.array([v for _, v, _ in out])
    changed = np.flatnonzero(np.any(np.abs(refined - guessed) > 1e-6, axis=0))
    assert changed.size
    moved = {BAPS[i].joint for i in changed}
    assert moved <= {f"{side}_{j}" for side in "lr"
                     for j in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")}
    # The held arm, and the seen legs (the second pass: their points hold them).
    assert {"r_shoulder", "r_elbow"} & moved and {"l_knee", "r_knee"} & moved
    arm = [JOINT_INDEX["r_elbow"], JOINT_INDEX["r_wrist"]]

    def error_mm(values):
        pos, _ = forward_kinematics(*baps_to_pose_batch(bap_units_to_si(values)),
                                    pipe.body.centres)
        return 1000 * np.linalg.norm(pos[:, arm] - seq.joint_positions[:6, arm], axis=-1
                                     ).mean(axis=1)

    assert error_mm(refined)[0] < 0.85 * error_mm(guessed)[0]
    assert error_mm(refined).mean() < 0.95 * error_mm(guessed).mean()


@pytest.mark.parametrize(("outline", "process"), [(True, False), (False, False), (True, True)])
def test_the_limbs_points_take_their_offsets_from_the_refined_poses(seq, monkeypatch,
                                                                    outline, process):
    """With ``OUTLINE_OFFSETS`` the limbs' points leave the window with the offsets the
    refined window poses give them (the fit's and the tracker's part shapes alike), the
    other points with the body estimate's, and every ``OUTLINE_EVERY`` frames after it they
    take them again from the refined poses and the fit's points of every frame so far;
    without it every point keeps the estimate's. Refined on a worker process, each frame one
    frame later, the frame after an update is tracked with it all the same."""
    from encoder import service
    from encoder.fit import FIT_BAPS, LIMB_OF_JOINT, offsets_in_poses
    from protocol.bap_table import ROTATION_UNIT
    from shared.skeleton import JOINT_INDEX

    estimated = {}
    estimate = service.estimate_body

    def recording(points, *args, **kwargs):
        body, params = estimate(points, *args, **kwargs)
        estimated.update(points=points.copy(), body=body)
        return body, params

    monkeypatch.setattr(service, "estimate_body", recording)
    monkeypatch.setattr(service, "OUTLINE_OFFSETS", outline)
    kp, _ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, window=6, start_frames=start, smooth_lag=0,
                          texture=False, background=seq.background, refine_process=process)
    shapes = []  # the part shapes each frame was tracked with
    step = service.Tracker.step

    def tracked(self, *args, **kwargs):
        shapes.append(None if self.part_shape is None else self.part_shape.copy())
        return step(self, *args, **kwargs)

    monkeypatch.setattr(service.Tracker, "step", tracked)
    out, used, offsets = [], [], {}
    late = int(process)  # on the worker a frame's refinement is collected when the next comes
    try:
        for i in range(6 + service.OUTLINE_EVERY + late):
            out += pipe.process(i, seq.images[i])
            if i >= 6:  # the points each fitted frame used
                kept = pipe.fitter.last_kept
                used.append(np.where(kept[:, None], pipe.fitter.last_points, np.nan))
            if pipe.fitter is not None:
                offsets[i] = pipe.fitter.body.offsets.copy()
    finally:
        pipe.close()
    assert len(out) == 6 + service.OUTLINE_EVERY  # on the worker the last frame's pending
    body = estimated["body"]
    limb = np.isin(body.point_joint, [JOINT_INDEX[j] for j in LIMB_OF_JOINT]) & body.known_mask
    assert limb.sum() >= 6 and (~limb & body.known_mask).sum() >= 6
    last = offsets[5 + service.OUTLINE_EVERY + late]
    assert np.array_equal(last[~limb], body.offsets[~limb])
    assert np.array_equal(pipe._part_shape[body.known_mask], last[body.known_mask])
    if process:  # the frame after the update was tracked with it (collected before)
        assert np.array_equal(shapes[-1][body.known_mask], last[body.known_mask])
    if not outline:
        assert np.array_equal(last, body.offsets)
        return
    refined = np.array([v for _, v, _ in out])[:, np.array(FIT_BAPS) - 1] * ROTATION_UNIT
    which = np.flatnonzero(limb)
    points = np.concatenate([estimated["points"], np.array(used)])

    def expected(n):
        return offsets_in_poses(refined[:n], points[:n, which], body.centres,
                                body.point_joint[which])

    window = expected(6)
    assert np.abs(window - body.offsets[which]).max() > 1e-4  # the outline moved some
    for i in range(5, 5 + service.OUTLINE_EVERY + late):  # from the window to the update
        np.testing.assert_allclose(offsets[i][which], window, atol=1e-6)
    np.testing.assert_allclose(shapes[-1 - late][which], window, atol=1e-6)
    np.testing.assert_allclose(last[which], expected(6 + service.OUTLINE_EVERY), atol=1e-6)
    assert np.abs(last[which] - window).max() > 1e-5


def test_the_silhouettes_moves_do_not_reach_the_tracker(seq, monkeypatch):
    """The refined pose is the frame's output only: the surface gate that drops mistracked
    points judges them against the fit's own pose, whatever the refinement made of it."""
    from encoder.fit import params_to_values
    from protocol.bap_table import ROTATION_UNIT

    kp, _ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=start, smooth_lag=0,
                          texture=False, background=seq.background)
    judged = []
    gate = pipe._off_surface
    monkeypatch.setattr(pipe, "_off_surface", lambda pts, params: judged.append(params.copy())
                        or gate(pts, params))

    def turned(job, images):  # a refinement that moves the whole pose
        return job.params + 0.3

    monkeypatch.setattr(pipe.limbs, "run", turned)
    for i in range(7):
        out = pipe.process(i, seq.images[i])
        if i >= 5:  # frames fitted one by one, after the body estimate's window
            assert np.array_equal(judged[-1], pipe.fitter._prev)
            assert [o[0] for o in out] == [i]
            assert not np.allclose(out[0][1], params_to_values(pipe.fitter._prev)
                                   / ROTATION_UNIT)


def _window_tracks(seq, kp, parts, start, frames: int):
    """A pipeline (6-frame window, no smoother lag) run over the first ``frames`` frames,
    and the tracks of its body estimate's window frames (as the estimate left them)."""
    pipe = MotionPipeline(seq.rig, kp, parts, window=6, start_frames=start, texture=False,
                          smooth_lag=0)
    window = []
    for i in range(frames):
        before = pipe.body is None
        pipe.process(i, seq.images[i])
        if before:  # a frame of the body estimate's window
            window.append(pipe.last_track)
    assert pipe.body is not None
    return pipe, window


def test_a_key_point_named_for_the_wrong_part_is_left_out_of_the_body(seq):
    """A torso key point named as the right forearm's (a slip in ``bapcast pick``) is tracked
    where it is, on the torso, so the body estimate can only put it far off the forearm: it is
    left out (estimated again without it), rejected in the window's tracks, and neither
    known nor predicted after. Named for its own part, the same point is known."""
    from encoder.fit import OFF_SURFACE_M, offsets_off_surface
    from encoder.tracker import TrackStatus

    kp, ids, parts, start = seq.keypoints()
    k = next(i for i, (p, pid) in enumerate(zip(parts, ids))
             if p == "torso" and seq.visible[:8, :, pid].all())
    wrong = list(parts)
    wrong[k] = "r_forearm"
    for names, slip in ((parts, False), (wrong, True)):
        pipe, window = _window_tracks(seq, kp, names, start, 8)
        assert len(window) >= 6
        known = pipe.body.known_mask
        assert known[k] != slip
        assert offsets_off_surface(pipe.body, names, OFF_SURFACE_M).size == 0
        tracked = np.array([np.isfinite(t.points[k, 0]) for t in window])
        if slip:
            assert not tracked.any()
            assert all((t.status[:, k] == TrackStatus.REJECTED).any() for t in window)
            assert not pipe.fitter.provisional[k]
            assert not np.isfinite(pipe.fitter.predicted_body()[0][k]).any()
        else:
            assert tracked.all()


def test_offsets_off_surface_judges_offsets_against_their_capsules():
    """Points on their segments' capsule surfaces, 3 cm out and 8 cm out: only the last is
    off (limit 5 cm); an unknown point is judged only when its offset is given, NaN rows never,
    and a limit of None judges none."""
    from encoder.fit import DEFAULT_CENTRES, Body, offsets_off_surface
    from shared.body import body_segments
    from shared.skeleton import JOINT_INDEX

    segs = {sg.name: sg for sg in body_segments(DEFAULT_CENTRES)}
    names = ["r_forearm", "torso", "l_thigh", "r_forearm", "torso", "l_shank"]
    out_m = [0.0, 0.0, 0.03, 0.08, 0.08, 0.08]
    pj, rest = [], []
    for name, out in zip(names, out_m):
        sg = segs[name]
        axis = (sg.end - sg.start) / np.linalg.norm(sg.end - sg.start)
        side = np.cross(axis, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        r = 0.5 * (sg.r_start + sg.r_end)  # the radius halfway along
        rest.append(0.5 * (sg.start + sg.end) + (r + out) * side)
        pj.append(JOINT_INDEX[sg.joint])
    pj = np.array(pj)
    offsets = np.array(rest) - DEFAULT_CENTRES[pj]
    known = np.array([True, True, True, True, True, False])
    body = Body(DEFAULT_CENTRES, pj, offsets, 1.0, None, known)
    assert offsets_off_surface(body, names, 0.05).tolist() == [3, 4]
    assert offsets_off_surface(body, names, 0.10).size == 0
    assert offsets_off_surface(body, names, None).size == 0
    given = np.where(np.arange(6)[:, None] >= 4, offsets, np.nan)  # only the last two judged
    assert offsets_off_surface(body, names, 0.05, given).tolist() == [4, 5]
    # A point of no segment (a part the body model lacks) is not judged.
    assert offsets_off_surface(body, names[:4] + ["unknown", "l_shank"], 0.05).tolist() == [3]


@pytest.mark.parametrize("judged", [True, False])
def test_a_point_mistracked_in_a_window_frame_is_rejected_there(seq, monkeypatch, judged):
    """A thigh point put 20 cm off in the output of one frame of the body estimate's window
    (a mistrack the estimate's robust loss lets be): the estimate judges the window's frames
    as the fit judges later ones, so that frame's track rejects it and the others keep it.
    Without the judgement (the test's control) it stays."""
    from encoder import service
    from encoder.tracker import Tracker, TrackStatus

    kp, ids, parts, start = seq.keypoints()
    k = next(i for i, (p, pid) in enumerate(zip(parts, ids))
             if p == "r_thigh" and seq.visible[:8, :, pid].all())
    step = Tracker.step
    moved = []

    def mistracked(self, *args, **kwargs):
        frame = step(self, *args, **kwargs)
        if not moved and self.index >= 2 and frame.tracked[k]:
            frame.points[k] += (0.0, 0.0, 0.2)
            moved.append(self.index)
        return frame

    monkeypatch.setattr(Tracker, "step", mistracked)
    if not judged:
        monkeypatch.setattr(service.MotionPipeline, "_judge_window", lambda *a: None)
    pipe, window = _window_tracks(seq, kp, parts, start, 7)
    assert pipe.body.known_mask[k]
    assert moved and moved[0] < len(window) - 1
    off = window[moved[0]]
    if judged:
        assert not off.tracked[k]
        assert (off.status[:, k] == TrackStatus.REJECTED).sum() >= 2
        assert sum(t.tracked[k] for t in window) >= 2  # its other frames keep it
    else:
        assert np.linalg.norm(off.points[k] - seq.points[moved[0], ids[k]]) > 0.15
