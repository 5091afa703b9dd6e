"""The spatio-temporal tracker against the studio's truth: initial matching, tracking,
occlusion and re-acquisition, trajectories on disk, bad input."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from encoder.track import Trajectories, track_sequence
from encoder.tracker import Tracker, TrackStatus, _kabsch

WALK_02_01 = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "02_01.bvh"


def _keypoints(seq):
    """The key points of the first frame (kp, ids, parts); the tests of points picked later
    take them from ``seq.keypoints()`` themselves."""
    kp, ids, parts, start = seq.keypoints()
    first = start == 0
    return kp[first], ids[first], [p for p, f in zip(parts, first) if f]


def _tracked_through(seq, last: int, **kwargs):
    """A tracker started on frame 0 and stepped through frame ``last``; (tracker, ids, its
    result for ``last``)."""
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts, **kwargs)
    frame = tr.start(seq.images[0])
    for i in range(1, last + 1):
        frame = tr.step(seq.images[i])
    return tr, ids, frame


def test_first_frame_correspondences_match_the_truth(studio16):
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    frame = Tracker(seq.rig, kp, parts).start(seq.images[0])
    seen2 = np.isfinite(frame.pixels[..., 0]).sum(axis=0) >= 2
    assert seen2.mean() > 0.8
    px_err = np.linalg.norm(frame.pixels - seq.projections[0][:, ids], axis=-1)
    assert np.nanmedian(px_err) < 0.3
    err = np.linalg.norm(frame.points - seq.points[0, ids], axis=1)
    assert np.nanmedian(err) < 0.01  # 1 cm
    assert np.nanmax(err) < 0.05  # and no gross mismatch


@pytest.fixture(scope="module")
def walk_02_01():
    from encoder.studio import StudioConfig, render_sequence

    if not WALK_02_01.exists():
        pytest.skip("../shared/data/mocap/02_01.bvh missing")
    return render_sequence(StudioConfig(frames=50, bvh=str(WALK_02_01)))


def test_first_frame_has_no_gross_mismatch_on_a_cmu_walk(walk_02_01):
    """02_01's first frame has a hand point whose two side views, each matched alone (NCC
    0.8), fail the third-view test by 1.45 px: 0.4 m behind the hand. The two-view fallback
    must not accept it; every point the first frame gives is within 7 cm of the truth."""
    seq = walk_02_01
    kp, ids, parts = _keypoints(seq)
    frame = Tracker(seq.rig, kp, parts).start(seq.images[0])
    err = np.linalg.norm(frame.points - seq.points[0, ids], axis=1)
    assert np.isfinite(err).sum() >= 45
    assert np.nanmax(err) < 0.07  # 69 mm worst (a torso point); 399 mm before


def test_a_start_match_whose_patch_core_disagrees_is_not_started(walk_02_01, monkeypatch):
    """With the plates (as the encoder matches), 02_01's one left-hand key point, over the
    hip as the centre view sees it, matches the hip behind it in both side views (7 px off,
    0.39 m from the truth) and passes the third-view test; the patch's 9x9 core puts it 9 px
    away. The core check leaves that point unstarted, and every other start as it was."""
    import encoder.tracker as tracker_module

    seq = walk_02_01
    kp, ids, parts = _keypoints(seq)

    def start(core):
        monkeypatch.setattr(tracker_module, "CORE_AGREE_PX", core)
        tr = Tracker(seq.rig, kp, parts, background=seq.background)
        f = tr.start(seq.images[0])
        return np.linalg.norm(f.points - seq.points[0, ids], axis=1)

    plain, checked = start(None), start(3.0)
    hand = [k for k, p in enumerate(parts) if p == "l_hand"]
    assert len(hand) == 1 and plain[hand[0]] > 0.3
    assert np.isnan(checked[hand[0]])
    others = np.arange(len(ids)) != hand[0]
    assert_allclose(checked[others], plain[others])  # NaN where both are
    assert np.nanmax(checked) < 0.07
    # Matched again later from its centre pixel alone (_match_again), it is refused as well.
    for core, matched in ((None, True), (3.0, False)):
        monkeypatch.setattr(tracker_module, "CORE_AGREE_PX", core)
        tr = Tracker(seq.rig, kp, parts, background=seq.background)
        tr.start(seq.images[0])
        pixels = np.full((3, len(ids), 2), np.nan)
        pixels[seq.rig.centre, hand[0]] = kp[hand[0]]
        status = np.zeros((3, len(ids)), int)
        only = np.zeros(len(ids), bool)
        only[hand[0]] = True
        got = tr._match_again(tr._check(seq.images[0]), pixels, status, only)
        assert (hand[0] in got) == matched


@pytest.mark.parametrize(("lsm_sigma", "plates"), [(4.0, False), (None, False), (4.0, True)])
def test_tracking_follows_the_truth(studio16, lsm_sigma, plates):
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts, lsm_sigma=lsm_sigma,
                 background=seq.background if plates else None)
    frames = [tr.start(seq.images[0])] + [tr.step(seq.images[i]) for i in range(1, 12)]
    P = np.stack([f.points for f in frames])
    eligible = seq.visible[:12, :, ids].sum(axis=1) >= 2
    tracked = np.isfinite(P[..., 0])
    assert (tracked & eligible).sum() / eligible.sum() > 0.5
    err = np.linalg.norm(P - seq.points[:12, ids], axis=-1)[tracked]
    assert np.median(err) < 0.015
    assert frames[5].tracked.sum() == tracked[5].sum()


def test_occluded_view_is_lost_then_reacquired(studio16):
    seq = studio16
    tr, ids, before = _tracked_through(seq, 4)
    alive = np.flatnonzero(np.isfinite(before.pixels[:, :, 0]).all(axis=0))
    assert alive.size >= 5
    # The right camera is blinded (a uniform grey frame) for two frames.
    for i in (5, 6):
        imgs = seq.images[i].copy()
        imgs[2] = 128
        f = tr.step(imgs)
        assert np.all(f.status[2, alive] != TrackStatus.OK)
        # Still triangulated from left and centre.
        assert np.isfinite(f.points[alive, 0]).mean() > 0.6
    back = tr.step(seq.images[7])
    re = alive[back.status[2, alive] == TrackStatus.REACQUIRED]
    assert re.size >= 0.5 * alive.size
    err = np.linalg.norm(back.pixels[2, re] - seq.projections[7, 2, ids[re]], axis=1)
    assert np.median(err) < 0.5


def test_a_view_tracked_alone_that_jumps_off_its_parts_motion_is_rejected(studio16):
    """A point with no 3-D position, tracked in one view alone, is checked against its part's
    image motion there: a step more than LONE_JUMP_PX off the part's median is rejected (it
    slid onto a like texture), one within it is kept, and so is a point placed in 3-D (its
    checks are in 3-D)."""
    from encoder.tracker import LONE_JUMP_PX

    seq = studio16
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts)
    tr.start(seq.images[0])
    parts = np.asarray(parts)
    seen3 = np.isfinite(tr._pixels[..., 0]).all(axis=0)
    # Two points of a part with at least four points seen in every view.
    part = next(p for p in np.unique(parts) if (seen3 & (parts == p)).sum() >= 4)
    lone, placed = np.flatnonzero(seen3 & (parts == part))[:2]
    occluded = np.zeros((3, len(ids)), bool)
    occluded[[0, 2], lone] = True  # the side views hide it: the centre tracks it alone
    frame = tr.step(seq.images[1], occluded=occluded)
    assert not np.isfinite(frame.points[lone, 0]) and np.isfinite(frame.pixels[1, lone, 0])
    assert np.isfinite(frame.points[placed, 0])
    moved = tr._pixels + np.array([3.0, -2.0])  # the body's motion in the next frame
    for extra, rejected in ((LONE_JUMP_PX + 4, True), (LONE_JUMP_PX - 2, False)):
        temporal = moved.copy()
        temporal[1, lone] += (0.0, extra)
        temporal[1, placed] += (0.0, extra)
        jumped = tr._lone_jumps(temporal)
        assert jumped[1, lone] == rejected
        assert not jumped[1, placed]
        assert jumped.sum() == int(rejected)


@pytest.mark.parametrize("turns", [True, False])
def test_a_patch_that_turned_and_moved_far_is_followed_from_its_turned_reference(studio16,
                                                                                 monkeypatch,
                                                                                 turns):
    """A swinging hand moves 25-35 px and turns between frames, and its first step has no
    velocity to predict by: the next image here is the first turned by 40 degrees about a key
    point and moved 18 px. The pyramid's flow and the plain NCC lose it; the reference turned
    by TEMPORAL_ROTATIONS finds it, and LSM from that turn puts it within 0.2 px (without
    the turns it is lost)."""
    import encoder.tracker as tracker_mod

    if not turns:
        monkeypatch.setattr(tracker_mod, "TEMPORAL_ROTATIONS", ())
    seq = studio16
    kp, _ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts)
    tr.start(seq.images[0])
    v = seq.rig.centre
    k = int(np.flatnonzero(np.isfinite(tr._pixels[v, :, 0]))[0])
    at = tr._pixels[v, k]
    M = cv2.getRotationMatrix2D((float(at[0]), float(at[1])), 40.0, 1.0)
    M[:, 2] += (18.0, 0.0)
    img = seq.images[0, v]
    moved = cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
    images = seq.images[0].copy()
    images[v] = moved
    out = tr._temporal(images, v, None)
    truth = M @ np.r_[at, 1.0]
    if turns:
        assert np.linalg.norm(out[k] - truth) < 0.2
    else:
        assert not np.linalg.norm(out[k] - truth) < 1.0


def test_a_point_found_again_in_one_view_alone_stays_lost_until_two_see_it(studio16):
    """A point lost in every view is searched for with its reference patches where a
    prediction puts it; found in one view only, it has no 3-D position to check against the
    prediction, so it stays lost (a view kept so goes on unchecked: 07_01 seed 0's foot slid
    150 px that way). Found in two views, it is triangulated and kept."""
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts, coast_frames=0)  # no coasting: the reference search only
    tr.start(seq.images[0])
    for i in (1, 2, 3):
        tr.step(seq.images[i])
    blind = np.full_like(seq.images[4], 128)
    lost = tr.step(blind)
    assert not np.isfinite(lost.pixels).any()
    one = seq.images[5].copy()
    one[[0, 2]] = 128  # the side views stay blind: the centre view alone sees the body
    frame = tr.step(one, predicted_points=seq.points[5, ids])
    assert not np.isfinite(frame.points).any()
    assert not np.isfinite(frame.pixels).any()
    assert not np.any(frame.status == TrackStatus.REACQUIRED)
    back = tr.step(seq.images[6], predicted_points=seq.points[6, ids])
    found = np.isfinite(back.points[:, 0])
    assert found.mean() > 0.5
    assert np.all(back.status[:, found][np.isfinite(back.pixels[:, found, 0])]
                  == TrackStatus.REACQUIRED)
    err = np.linalg.norm(back.points[found] - seq.points[6, ids[found]], axis=1)
    assert np.median(err) < 0.01


def test_views_the_body_hides_are_lost_not_followed(studio16):
    """Views marked occluded (by the skeleton's prediction) are lost in that frame, are not
    re-acquired there, and come back once no longer marked."""
    seq = studio16
    tr, ids, before = _tracked_through(seq, 4)
    alive = np.flatnonzero(np.isfinite(before.pixels[:, :, 0]).all(axis=0))
    assert alive.size >= 5
    hide = np.zeros((3, len(ids)), bool)
    hide[0, alive[::2]] = True
    f = tr.step(seq.images[5], predicted_points=seq.points[5, ids], occluded=hide)
    assert np.all(f.status[0, alive[::2]] == TrackStatus.LOST)
    assert np.all(np.isnan(f.pixels[0, alive[::2]]))
    # The others views still see them: triangulated from those.
    assert np.isfinite(f.points[alive[::2], 0]).mean() > 0.6
    assert (f.status[0, alive[1::2]] == TrackStatus.OK).mean() > 0.6
    back = tr.step(seq.images[6], predicted_points=seq.points[6, ids])
    again = alive[::2][np.isfinite(back.pixels[0, alive[::2], 0])]
    assert again.size >= 0.6 * alive[::2].size
    err = np.linalg.norm(back.pixels[0, again] - seq.projections[6, 0, ids[again]], axis=1)
    assert np.median(err) < 0.5
    with pytest.raises(ValueError, match="occluded"):
        tr.step(seq.images[7], occluded=np.zeros((3, 2), bool))


def test_a_view_lost_is_found_along_its_epipolar_line(studio16):
    """A point seen in the centre view only, predicted 4 cm off (7 px, beyond LSM's pull-in
    from the projected prediction): NCC along the stretch of epipolar line within
    ``epipolar_depth_m`` of the prediction finds the side views, and LSM refines them."""
    seq = studio16
    tr, ids, _ = _tracked_through(seq, 4)
    i, c = 5, seq.rig.centre
    N = len(ids)
    k = np.flatnonzero(seq.visible[i][:, ids].all(axis=0))[:24]
    assert k.size >= 15
    off = np.random.default_rng(0).normal(size=(k.size, 3))
    off *= 0.04 / np.linalg.norm(off, axis=1, keepdims=True)
    found = {}
    for depth in (0.08, 0.0):
        tr.epipolar_depth_m = depth
        pixels = np.full((3, N, 2), np.nan)
        pixels[c, k] = seq.projections[i, c, ids[k]]
        status = np.full((3, N), TrackStatus.LOST)
        predicted = np.full((N, 3), np.nan)
        predicted[k] = seq.points[i, ids[k]] + off
        tr._reacquire(seq.images[i], pixels, status, np.full((N, 3), np.nan), predicted)
        side = [v for v in range(3) if v != c]
        ok = np.isfinite(pixels[side][:, k, 0])
        found[depth] = ok.mean()
        if depth:
            err = np.linalg.norm(pixels[side][:, k][ok] - seq.projections[i][side][:, ids[k]][ok],
                                 axis=-1)
            assert np.median(err) < 0.3
            assert np.all(status[side][:, k][ok] == TrackStatus.REACQUIRED)
    assert found[0.08] > 0.6
    assert found[0.08] > found[0.0] + 0.3


def test_a_point_only_guessed_is_matched_again_or_found_along_its_epipolar_line(studio16):
    """Points seen in the centre view alone that only a rough guess places (their offsets
    unknown to the body estimate): matched into both side views again by trinocular matching
    (``_match_again``), or found along the epipolar line over GUESS_DEPTH_M around the guess
    (12 cm off in depth: found; 30 cm: out of reach). Others are not touched."""
    from encoder.tracker import GUESS_DEPTH_M

    seq = studio16
    tr, ids, _ = _tracked_through(seq, 4)
    i, c = 5, seq.rig.centre
    N = len(ids)
    side = [v for v in range(3) if v != c]
    k = np.flatnonzero(seq.visible[i][:, ids].all(axis=0))[:24]
    assert k.size >= 15
    rough = np.zeros(N, bool)
    rough[k[::2]] = True
    pixels = np.full((3, N, 2), np.nan)
    pixels[c, k] = seq.projections[i, c, ids[k]]
    status = np.full((3, N), TrackStatus.LOST)
    tr._occluded = np.zeros((3, N), bool)
    got = tr._match_again(seq.images[i], pixels, status, rough)
    assert set(got) <= set(k[::2]) and got.size >= 0.6 * k[::2].size
    err = np.linalg.norm(pixels[side][:, got] - seq.projections[i][side][:, ids[got]], axis=-1)
    assert np.median(err) < 0.3
    assert np.all(status[side][:, got] == TrackStatus.REACQUIRED)
    assert np.isnan(pixels[side][:, k[1::2]]).all()  # not rough: left alone

    # Guesses deeper along the centre camera's ray: 12 cm (within GUESS_DEPTH_M) and 30 cm
    ray = seq.points[i, ids[k]] - seq.rig.cameras[c].centre
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    assert 0.12 < GUESS_DEPTH_M < 0.3 - 0.05
    rough = np.zeros(N, bool)
    rough[k] = True
    found = {}
    for depth in (0.12, 0.3):
        pixels = np.full((3, N, 2), np.nan)
        pixels[c, k] = seq.projections[i, c, ids[k]]
        status = np.full((3, N), TrackStatus.LOST)
        guess = np.full((N, 3), np.nan)
        guess[k] = seq.points[i, ids[k]] + depth * ray
        tr._reacquire(seq.images[i], pixels, status, np.full((N, 3), np.nan), guess, rough)
        ok = np.isfinite(pixels[side][:, k, 0])
        found[depth] = ok.mean()
        err = np.linalg.norm(pixels[side][:, k][ok] - seq.projections[i][side][:, ids[k]][ok],
                             axis=-1)
        assert not ok.any() or np.median(err) < 0.3
    assert found[0.12] > 0.6
    assert found[0.3] < found[0.12] - 0.4


def _lose_a_part(seq, off_m=0.1, **kwargs):
    """Track four frames, then drop every point of the best-tracked limb (not the torso or
    pelvis): the tracker, the key points' ids, the limb's members and which points the fourth
    frame had tracked; the skeleton's prediction for frame 5 puts the limb ``off_m`` off."""
    tr, ids, before = _tracked_through(seq, 4, **kwargs)
    parts = np.asarray(_keypoints(seq)[2])
    tracked = np.isfinite(before.points[:, 0])
    part = max(set(parts[tracked]) - {"torso", "pelvis"},
               key=lambda p: (tracked & (parts == p)).sum())
    members = np.flatnonzero(parts == part)
    assert tracked[members].sum() >= 3
    tr.reject(members)
    pred = seq.points[5, ids].copy()
    pred[members] += (off_m, 0.0, 0.0)
    return tr, ids, members, tracked, pred


@pytest.mark.parametrize("redetect_px", [70, 0])
def test_a_part_lost_in_every_view_is_redetected_as_a_whole(studio16, redetect_px):
    """Every point of one body part lost in all views, the skeleton's prediction 10 cm off
    (20 px, beyond the reference search and the 5 cm re-acquisition gate): the wide search,
    verified by three views and the part's rigid shape, finds the part again, close to the
    truth; with the re-detection off it stays lost."""
    seq = studio16
    tr, ids, members, _tracked, pred = _lose_a_part(seq, redetect_px=redetect_px)
    tr.part_shape = seq.points[5, ids]  # the points' rigid places (only distances matter)
    f = tr.step(seq.images[5], predicted_points=pred)
    back = members[np.isfinite(f.points[members, 0])]
    if redetect_px:
        assert back.size >= 3
        assert np.all(f.status[:, back] == TrackStatus.REACQUIRED)
        err = np.linalg.norm(f.points[back] - seq.points[5, ids[back]], axis=1)
        assert err.max() < 0.015
    else:
        assert back.size == 0


@pytest.mark.parametrize("redetect_px", [70, 40])
def test_the_default_search_finds_a_part_predicted_a_quarter_metre_off(studio16, redetect_px):
    """A limb the fit has lost is predicted 10-35 cm off (07_01's far arm and leg): the default
    radius (70 px, 37 cm at 4 m) finds a part 25 cm (48 px) off; the former 40 px did not."""
    seq = studio16
    tr, ids, members, _tracked, pred = _lose_a_part(seq, off_m=0.25, redetect_px=redetect_px)
    tr.part_shape = seq.points[5, ids]
    f = tr.step(seq.images[5], predicted_points=pred)
    back = members[np.isfinite(f.points[members, 0])]
    if redetect_px == 70:
        assert back.size >= 3
        err = np.linalg.norm(f.points[back] - seq.points[5, ids[back]], axis=1)
        assert err.max() < 0.015
    else:
        assert back.size == 0


def test_a_part_with_two_known_places_is_redetected_and_one_is_not(studio16):
    """A lost part of which the body estimate placed only two members (a far foot seen in too
    few frames of its window) is still searched for: both members are found again, in three
    views, close to the truth (REDETECT_MEMBERS); with one known place the part stays lost."""
    from encoder.tracker import REDETECT_MEMBERS

    assert REDETECT_MEMBERS == 2
    seq = studio16
    found = {}
    for known in (2, 1):
        tr, ids, members, tracked, pred = _lose_a_part(seq)
        shape = seq.points[5, ids].copy()
        chosen = members[tracked[members]][:known]
        shape[np.setdiff1d(members, chosen)] = np.nan  # the others' places unknown
        tr.part_shape = shape
        f = tr.step(seq.images[5], predicted_points=pred)
        found[known] = members[np.isfinite(f.points[members, 0])]
        if known == 2:
            back = found[2]
            assert set(back) == set(chosen)
            assert np.all(f.status[:, back] == TrackStatus.REACQUIRED)
            err = np.linalg.norm(f.points[back] - seq.points[5, ids[back]], axis=1)
            assert err.max() < 0.015
    assert found[1].size == 0


def test_a_part_seen_in_single_views_only_is_redetected(studio16, monkeypatch):
    """A part whose points the temporal step keeps in one view each (so none is placed in
    3-D) is lost as a whole: the re-detection searches it (it used to skip any part seen in
    some view) and places it in all three views again."""
    seq = studio16
    tr, ids, members, _tracked, pred = _lose_a_part(seq)
    tr.part_shape = seq.points[5, ids]
    left = seq.rig.names.index("left")
    temporal = Tracker._temporal

    def one_view(self, images, v, pred3):
        out = temporal(self, images, v, pred3)
        out[members] = seq.projections[5, v, ids[members]] if v == left else np.nan
        return out

    monkeypatch.setattr(Tracker, "_temporal", one_view)
    f = tr.step(seq.images[5], predicted_points=pred)
    back = members[np.isfinite(f.points[members, 0])]
    assert back.size >= 3
    assert np.isfinite(f.pixels[:, back, 0]).all()
    err = np.linalg.norm(f.points[back] - seq.points[5, ids[back]], axis=1)
    assert err.max() < 0.015


def test_a_part_missed_again_and_again_is_searched_for_less_often(studio16, monkeypatch):
    """A lost part the re-detection misses REDETECT_BACKOFF times in a row is then searched
    for only every REDETECT_SLOW_EVERY frames (with the turned references each time); once
    found, it is searched for every frame again."""
    import encoder.tracker as T

    seq = studio16
    tr, ids, members, _tracked, _pred = _lose_a_part(seq)
    tr.part_shape = seq.points[5, ids]
    part = tr.parts[members[0]]
    searched = []
    peaks = T.rotated_ncc_peaks

    def counting(*a, **k):
        searched.append(tr.index)
        return peaks(*a, **k)

    monkeypatch.setattr(T, "rotated_ncc_peaks", counting)
    N = len(ids)
    placed = np.ones(N, bool)  # every other part placed: only this one is searched for
    placed[members] = False
    images = seq.images[5]

    def search(index, where):
        tr.index = index
        pixels = np.full((len(seq.rig), N, 2), np.nan)
        status = np.full((len(seq.rig), N), TrackStatus.LOST)
        searched.clear()
        found = tr._redetect_parts(images, pixels, status, where, placed)
        return bool(searched), found

    near = seq.points[5, ids]
    # Predicted 3 m off (out of every view): searched for, and missed, frame after frame.
    frames = range(10, 10 + T.REDETECT_BACKOFF + 2 * T.REDETECT_SLOW_EVERY)
    tried = [search(i, _off_image(near, members))[0] for i in frames]
    assert tried[:T.REDETECT_BACKOFF] == [True] * T.REDETECT_BACKOFF
    assert tried[T.REDETECT_BACKOFF:] == [i % T.REDETECT_SLOW_EVERY == 0
                                          for i in frames[T.REDETECT_BACKOFF:]]
    assert tr._redetect_misses[part] >= T.REDETECT_BACKOFF
    # Found on a frame it is searched on: every frame again.
    i = next(i for i in range(30, 40) if i % T.REDETECT_SLOW_EVERY == 0)
    tried, found = search(i, near)
    assert tried and set(found) & set(members)
    assert part not in tr._redetect_misses
    assert search(i + 1, _off_image(near, members))[0]


def _off_image(points, members):
    """``points`` with ``members`` moved 3 m up, out of every view."""
    out = points.copy()
    out[members] += (0.0, 3.0, 0.0)
    return out


def test_rigid_subset_keeps_the_candidates_that_keep_the_shape():
    from encoder.tracker import _rigid_subset

    shape = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.2]], float)
    pix = np.zeros((3, 2))
    moved = shape @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]).T + (1.0, 2.0, 3.0)
    options = {0: [(moved[0] + 0.3, pix), (moved[0], pix)],  # a wrong candidate first
               1: [(moved[1], pix)],
               2: [(moved[2] + (0.05, 0, 0), pix), (moved[2], pix)],
               3: [(moved[3] + (0, 0.2, 0), pix)]}  # only a wrong one
    chosen = _rigid_subset(options, shape, 0.01)
    assert sorted(chosen) == [0, 1, 2]
    for k in (0, 1, 2):
        assert np.allclose(chosen[k][0], moved[k])
    assert _rigid_subset({}, shape, 0.01) == {}


def test_ncc_peaks_are_spread_best_first():
    from encoder.tracker import ncc_peaks

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.5)
    shifted = np.roll(img, (6, -11), axis=(0, 1))  # (80, 60) -> (69, 66)
    peaks = ncc_peaks(img, shifted, np.array([80.0, 60.0]), np.array([75.0, 60.0]),
                      radius=20, min_ncc=0.2, n=3)
    assert np.allclose(peaks[0], (69, 66))
    assert all(np.abs(p - q).max() > 4 for i, p in enumerate(peaks) for q in peaks[:i])
    assert ncc_peaks(img, shifted, np.array([80.0, 60.0]), np.array([75.0, 60.0]),
                     radius=20, min_ncc=1.01) == []
    assert ncc_peaks(img, shifted, np.array([1.0, 1.0]), np.array([75.0, 60.0])) == []


def test_turned_ncc_peaks_find_a_patch_that_turned():
    """A texture turned by 40 degrees about a point: the reference patch as it is scores low
    there, the turned search finds it with the turn's linear map (an LSM start), and a patch
    on the template's edge is still searched (its crop padded, not refused)."""
    from encoder.tracker import ncc_peaks, rotated_ncc_peaks

    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    M = cv2.getRotationMatrix2D((80.0, 60.0), 40.0, 1.0)
    M[:, 2] += (9.0, -5.0)  # the point (80, 60) lands at (89, 55)
    turned = cv2.warpAffine(img, M, (160, 120), flags=cv2.INTER_LINEAR)
    at, near = np.array([80.0, 60.0]), np.array([84.0, 58.0])
    assert not ncc_peaks(img, turned, at, near, radius=20, min_ncc=0.8)
    peaks = rotated_ncc_peaks(img, turned, at, near, rotations=(-40.0, 0.0, 40.0),
                              radius=20, min_ncc=0.8, n=1)
    assert peaks and np.allclose(peaks[0][0], (89, 55)) and peaks[0][1] > 0.9
    np.testing.assert_allclose(peaks[0][2], M[:, :2].ravel())
    assert [p[1] for p in peaks] == sorted((p[1] for p in peaks), reverse=True)
    # A reference crop of the tracker's (21x21, the point in the middle): the turned search's
    # crop reaches past its edge.
    tile = img[50:71, 70:91].copy()
    edge = rotated_ncc_peaks(tile, turned, np.array([10.0, 10.0]), near,
                             rotations=(40.0,), radius=20, min_ncc=0.8, n=1)
    assert edge and np.allclose(edge[0][0], (89, 55))


def test_ncc_along_segment_finds_the_peak_and_refuses_bad_input():
    from encoder.tracker import ncc_along_segment

    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 1.5)
    shifted = np.roll(img, (4, 9), axis=(0, 1))  # the point at (60, 50) is at (69, 54)
    ends = np.array([[40.0, 49.0], [100.0, 59.0]])  # a stretch of line through (69, 53.8)
    best = ncc_along_segment(img, shifted, np.array([60.0, 50.0]), ends, band=1.5)
    assert np.allclose(best, (69, 54))
    far = np.array([[40.0, 80.0], [100.0, 90.0]])  # the line misses the point by 30 px
    assert np.isnan(ncc_along_segment(img, shifted, np.array([60.0, 50.0]), far)).all()
    assert np.isnan(ncc_along_segment(img, shifted, np.array([2.0, 2.0]), ends)).all()
    assert np.isnan(ncc_along_segment(img, shifted, np.array([60.0, 50.0]),
                                      np.full((2, 2), np.nan))).all()
    flat = np.full_like(img, 100.0)
    assert np.isnan(ncc_along_segment(img, flat, np.array([60.0, 50.0]), ends)).all()


def test_a_point_whose_coarse_flow_slides_off_is_found_from_its_prediction(studio16,
                                                                            monkeypatch):
    """The pyramid's flow lands 6 px off (beyond LSM's pull-in) for every point: the temporal
    step's reference match from the constant-velocity prediction still tracks most of them."""
    import encoder.tracker as tracker_mod

    seq = studio16
    tr, ids, _ = _tracked_through(seq, 3)
    before = np.isfinite(tr._pixels[seq.rig.centre, :, 0])
    real = tracker_mod._coarse_flow

    def sliding(prev, cur, pts, pred, half_size, max_fb=1.0):
        return real(prev, cur, pts, pred, half_size, max_fb) + (6.0, 0.0)

    monkeypatch.setattr(tracker_mod, "_coarse_flow", sliding)
    c = seq.rig.centre
    temporal = tr._temporal(seq.images[4], c, None)  # the temporal step alone
    kept = np.isfinite(temporal[:, 0]) & before
    assert before.sum() >= 10
    assert kept.sum() >= 0.6 * before.sum()  # 35 of 48; without the retry 5
    err = np.linalg.norm(temporal[kept] - seq.projections[4, c, ids[kept]], axis=1)
    assert np.median(err) < 0.3


def test_a_point_whose_flow_and_prediction_both_miss_is_found_by_ncc(studio16, monkeypatch):
    """Flow 6 px off and the constant-velocity prediction 5 px off (both beyond LSM's
    pull-in): the reference patch's NCC peak near the prediction still leads LSM there."""
    import encoder.tracker as tracker_mod

    seq = studio16
    tr, ids, _ = _tracked_through(seq, 3)
    c = seq.rig.centre
    before = np.isfinite(tr._pixels[c, :, 0])
    real = tracker_mod._coarse_flow
    monkeypatch.setattr(tracker_mod, "_coarse_flow",
                        lambda *a, **k: real(*a, **k) + (6.0, 0.0))
    tr._velocity[c] += (-5.0, 0.0)
    temporal = tr._temporal(seq.images[4], c, None)
    kept = np.isfinite(temporal[:, 0]) & before
    assert kept.sum() >= 0.6 * before.sum()
    err = np.linalg.norm(temporal[kept] - seq.projections[4, c, ids[kept]], axis=1)
    assert np.median(err) < 0.3


@pytest.mark.parametrize("reliable", [False, True])
def test_rejected_points_are_dropped_and_searched_for_again(studio16, reliable):
    """Points the caller finds mistracked (the fit's outliers) are REJECTED in the frame and
    lost in the tracker's state; the next steps find some of them again from the skeleton's
    prediction (here the truth) and their reference patches."""
    seq = studio16
    tr, ids, f = _tracked_through(seq, 3)
    drop = np.flatnonzero(np.isfinite(f.points[:, 0]))[:6]
    tr.reject(drop, f)
    assert np.isnan(f.points[drop]).all() and np.isnan(f.pixels[:, drop]).all()
    assert (f.status[:, drop] == TrackStatus.REJECTED).any(axis=0).all()
    g = tr.step(seq.images[4], predicted_points=seq.points[4, ids],
                predicted_reliable=np.full(len(ids), reliable))
    back = drop[np.isfinite(g.points[drop, 0])]
    assert back.size >= 3
    assert (g.status[:, back] == TrackStatus.REACQUIRED).any(axis=0).all()
    err = np.linalg.norm(g.points[back] - seq.points[4, ids[back]], axis=1)
    # A view found again may lie reacquire_px (3 px) from where the others place it: 23 mm
    # worst here, the others within 3.1 mm.
    assert np.median(err) < 0.005 and err.max() < 0.03


def _picked_later(seq, frame: int, part: str = "r_shank"):
    """The first frame's key points, but those of ``part`` picked in ``frame`` instead (as for
    a part the first frame hides): (kp, ids, parts, start_frames), the late ones last."""
    kp, ids, parts = _keypoints(seq)
    c = seq.rig.centre
    mine = np.array([p == part for p in parts])
    late = ids[mine]
    late = late[seq.visible[frame, c, late]]
    assert len(late) >= 4
    keep = ~mine
    kp = np.vstack([kp[keep], seq.projections[frame, c, late]])
    parts = [p for p, k in zip(parts, keep) if k] + [part] * len(late)
    start = np.r_[np.zeros(keep.sum(), int), np.full(len(late), frame)]
    return kp, np.r_[ids[keep], late], parts, start


def test_points_picked_later_are_tracked_from_their_frame(studio16):
    """A key point picked in frame 5 (a part the first frame hides) is neither tracked nor
    predicted before it; there it is matched into the side views as the first frame's points
    are, counts as a new point (not re-acquired), and is tracked on."""
    seq = studio16
    kp, ids, parts, start = _picked_later(seq, 5)
    late = np.flatnonzero(start)
    tr = Tracker(seq.rig, kp, parts, start_frames=start)
    frames = [tr.start(seq.images[0])]
    for i in range(1, 12):
        # The truth as the prediction: nothing may be searched for before its frame.
        frames.append(tr.step(seq.images[i], predicted_points=seq.points[i, ids]))
        if i < 5:
            assert np.all(np.isnan(tr.expected_points()[late]))
    for f in frames[:5]:
        assert np.all(np.isnan(f.pixels[:, late]))
        assert np.all(f.status[:, late] == TrackStatus.LOST)
    at = frames[5]
    px_err = np.linalg.norm(at.pixels[:, late] - seq.projections[5][:, ids[late]], axis=-1)
    assert (np.isfinite(px_err).sum(axis=0) >= 2).mean() >= 0.75
    assert np.nanmedian(px_err) < 0.3
    seen = np.isfinite(at.pixels[:, late, 0])
    assert seen.any() and np.all(at.status[:, late][seen] == TrackStatus.OK)
    P = np.stack([f.points for f in frames[5:]])[:, late]
    err = np.linalg.norm(P - seq.points[5:12, ids[late]], axis=-1)
    assert np.isfinite(err).mean() > 0.7
    assert np.nanmedian(err) < 0.01 and np.nanmax(err) < 0.03


def test_trajectories_written_as_csv_and_npz(studio16, tmp_path):
    seq = studio16
    kp, _ids, parts = _keypoints(seq)
    traj = track_sequence(seq.images[:6], seq.rig, kp, parts, fit=False)
    csv_path, npz = traj.save(tmp_path / "run")
    rows = list(csv.DictReader(csv_path.open()))
    assert len(rows) == 6 * len(kp)
    r = next(r for r in rows if r["status"] == "tracked")
    t, k = int(r["frame"]), int(r["point"])
    assert float(r["x"]) == pytest.approx(traj.points[t, k, 0], abs=1e-6)
    assert r["part"] == parts[k] and "residual_centre" in r
    with np.load(npz) as z:
        assert z["points"].shape == (6, len(kp), 3) and z["status"].shape == (6, 3, len(kp))
        assert list(z["views"]) == list(seq.rig.names)
    assert isinstance(traj, Trajectories)


@pytest.mark.parametrize("fit", [False, True])
def test_trajectories_start_at_the_key_points_frame(studio16, fit):
    """Key points picked in frame 2: the trajectories keep the video's frame numbers, frames
    0-1 all lost, the points tracked from frame 2 on where the truth is."""
    from shared.errors import InputError

    seq = studio16
    kp, ids, parts = _keypoints(seq)
    c = seq.rig.centre
    keep = seq.visible[2, c, ids]
    kp, ids = seq.projections[2, c, ids[keep]], ids[keep]
    parts = [p for p, k in zip(parts, keep) if k]
    start = np.full(len(kp), 2)
    traj = track_sequence(seq.images[:8], seq.rig, kp, parts, fit=fit, window=4,
                          start_frames=start)
    assert traj.points.shape[0] == 8
    assert np.isnan(traj.points[:2]).all() and (traj.status[:2] == TrackStatus.LOST).all()
    err = np.linalg.norm(traj.points[2:] - seq.points[2:8, ids], axis=-1)
    seen2 = seq.visible[2:8][:, :, ids].sum(axis=1) >= 2
    assert np.isfinite(err[seen2]).mean() > 0.6 and np.nanmedian(err) < 0.01
    with pytest.raises(InputError, match="frame 7"):
        track_sequence(seq.images[:8], seq.rig, kp, parts, fit=fit, start_frames=start + 5)


def test_refined_side_views_place_the_points_nearer_the_truth(studio16):
    """The spatial step's refinement with narrower weights (refine_sigma) moves accepted side
    views by less than REFINE_PX and brings the tracked points nearer the truth: on the
    studio's first 12 frames, the median 3-D error of the pairs both runs track is lower with
    it, and the two runs track nearly the same pairs."""
    from encoder.tracker import REFINE_PX

    seq = studio16
    kp, ids, parts = _keypoints(seq)
    runs = {}
    for sigma in (None, 2.0):
        tr = Tracker(seq.rig, kp, parts, refine_sigma=sigma)
        frames = [tr.start(seq.images[0])] + [tr.step(seq.images[i]) for i in range(1, 12)]
        runs[sigma] = (np.stack([f.points for f in frames]), np.stack([f.pixels for f in frames]))
    (p0, px0), (p1, px1) = runs[None], runs[2.0]
    both = np.isfinite(p0[..., 0]) & np.isfinite(p1[..., 0])
    assert both.sum() > 0.95 * max(np.isfinite(p0[..., 0]).sum(), np.isfinite(p1[..., 0]).sum())
    e0 = np.linalg.norm(p0 - seq.points[:12, ids], axis=-1)[both]
    e1 = np.linalg.norm(p1 - seq.points[:12, ids], axis=-1)[both]
    assert np.median(e1) < 0.9 * np.median(e0)
    # The first frame is matched as before; in the next the centre view (the template) stays
    # where it was, and the side views move by less than REFINE_PX (all but those the step
    # the step's later stages placed again from the refined points).
    assert_allclose(px1[0], px0[0], equal_nan=True)
    c = seq.rig.centre
    moved = np.linalg.norm(px1[1] - px0[1], axis=-1)
    assert np.nanmedian(moved[c]) == 0 and np.nanmax(moved[c]) < 1e-3
    sides = np.delete(moved, c, axis=0)
    assert np.nanpercentile(sides, 90) < REFINE_PX and np.nanmedian(sides) > 0.01
    with pytest.raises(ValueError, match="refine_sigma"):
        Tracker(seq.rig, kp, parts, refine_sigma=-1.0)


def test_background_plates_mask_the_reference_patches(studio16):
    """With each view's empty-set plate, a reference patch keeps the foreground mask of its
    frame: the pixels where the frame differs from the plate. The reference matches weigh the
    backdrop out of the patches that straddle the silhouette and keep the plain Gaussian
    where too little of the patch is on the body."""
    from encoder.tracker import MIN_FOREGROUND_WEIGHT

    seq = studio16
    kp, _ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts, background=seq.background)
    tr.start(seq.images[0])
    r, hs = tr._r, tr.half_size
    base = tr._weights(hs)
    straddling = 0
    for v in range(len(seq.rig)):
        idx = np.flatnonzero(np.isfinite(tr._ref_at[v, :, 0]))
        assert idx.size > 20
        # The whole image's mask (the studio renders without noise: the 3 grey-level floor).
        differs = np.abs(seq.images[0, v].astype(int) - seq.background[v]) > 3
        whole = cv2.morphologyEx(differs.astype(np.uint8), cv2.MORPH_CLOSE,
                                 np.ones((3, 3), np.uint8)).astype(bool)
        for k in idx:
            x0, y0 = (np.round(tr._pixels[v, k]) - r).astype(int)
            crop = np.s_[y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1]
            fg = tr._ref_fg[v, k].astype(bool)
            assert np.array_equal(fg, whole[crop])  # the crop's mask is the image's
            # Every differing pixel is foreground; the backdrop is where the frame is the
            # plate (body pixels of the plate's grey, a pixel wide, are closed in).
            assert np.all(fg[differs[crop]])
        weights = tr._reference_weights(v, idx)
        assert weights.shape == (idx.size, 2 * hs + 1, 2 * hs + 1)
        fg = tr._ref_fg[v, idx, r - hs:r + hs + 1, r - hs:r + hs + 1]
        masked = (base * fg).sum(axis=(1, 2)) >= MIN_FOREGROUND_WEIGHT * base.sum()
        assert_allclose(weights[masked], (base * fg)[masked] + 1e-6)
        assert_allclose(weights[~masked], np.broadcast_to(base, weights[~masked].shape))
        straddling += int(np.sum(masked & (fg.min(axis=(1, 2)) == 0)))
    assert straddling >= 40  # patches that reach over the silhouette: 87 of the 172 here
    # Without plates, the plain weights for every point.
    plain = Tracker(seq.rig, kp, parts)
    assert plain._reference_weights(0, np.arange(3)) is plain._weights(hs)


def test_background_plates_match_the_first_frame_on_the_foreground(studio16):
    """With plates, the first frame's matching compares each key point's patch on its
    foreground alone (the backdrop behind a silhouette moves with parallax between views):
    it places more of the points in 3-D, and as close to the truth. The masks and weights are
    the crop's foreground and the Gaussian times it (plain where the body holds too little)."""
    from encoder.tracker import MIN_FOREGROUND_WEIGHT

    seq = studio16
    kp, ids, parts = _keypoints(seq)
    placed = {}
    for plates in (None, seq.background):
        frame = Tracker(seq.rig, kp, parts, background=plates).start(seq.images[0])
        ok = np.isfinite(frame.points[:, 0])
        err = np.linalg.norm(frame.points[ok] - seq.points[0, ids[ok]], axis=1)
        assert np.max(err) < 0.05
        placed[plates is None] = ok
    assert placed[False].sum() >= placed[True].sum() + 3  # measured 56 -> 60 of 63
    tr = Tracker(seq.rig, kp, parts, background=seq.background)
    hs = tr.half_size
    masks, weights = tr._template_masks(seq.images[0], 1, kp)
    base = tr._weights(hs)
    differs = np.abs(seq.images[0, 1].astype(int) - seq.background[1]) > 3
    whole = cv2.morphologyEx(differs.astype(np.uint8), cv2.MORPH_CLOSE,
                             np.ones((3, 3), np.uint8))
    kept = 0
    for j, (x, y) in enumerate(np.round(kp).astype(int)):
        fg = whole[y - hs:y + hs + 1, x - hs:x + hs + 1]
        if (base * fg).sum() >= MIN_FOREGROUND_WEIGHT * base.sum():
            kept += 1
            assert np.array_equal(masks[j], fg)
            assert_allclose(weights[j], base * fg + 1e-6)
        else:
            assert np.all(masks[j] == 1) and np.allclose(weights[j], base)
    assert kept == len(kp)
    masks, weights = Tracker(seq.rig, kp, parts)._template_masks(seq.images[0], 1, kp)
    assert masks is None and np.array_equal(weights, base)  # no plates: the plain Gaussian


def test_foreground_masks_hold_under_camera_noise(studio16):
    """Real cameras are noisy: with noise of 2 grey levels on every frame and a plate that is
    the median of nine noisy empty frames, the threshold rises with the difference's noise
    (measured 11.9 grey levels against the floor of 3) and the reference patches' masks agree
    with the noise-free ones on 98 % of their pixels (the worst patch 92 %)."""
    seq = studio16
    kp, _ids, parts = _keypoints(seq)
    rng = np.random.default_rng(1)

    def noisy(img):
        return np.clip(img + rng.normal(0.0, 2.0, img.shape), 0, 255).round().astype(np.uint8)

    plate = np.median(np.stack([noisy(seq.background) for _ in range(9)]), axis=0)
    tr = Tracker(seq.rig, kp, parts, background=plate.round().astype(np.uint8))
    tr.start(noisy(seq.images[0]))
    assert all(6 < thr < 16 for _frame, thr in tr._fg_frame.values())
    r, agree = tr._r, []
    for v in range(len(seq.rig)):
        differs = np.abs(seq.images[0, v].astype(int) - seq.background[v]) > 3
        clean = cv2.morphologyEx(differs.astype(np.uint8), cv2.MORPH_CLOSE,
                                 np.ones((3, 3), np.uint8)).astype(bool)
        for k in np.flatnonzero(np.isfinite(tr._ref_at[v, :, 0])):
            x0, y0 = (np.round(tr._pixels[v, k]) - r).astype(int)
            crop = clean[y0:y0 + 2 * r + 1, x0:x0 + 2 * r + 1]
            agree.append(np.mean(tr._ref_fg[v, k].astype(bool) == crop))
    assert np.mean(agree) > 0.97 and np.min(agree) > 0.85


def test_bad_input(studio16):
    seq = studio16
    kp, _ids, parts = _keypoints(seq)
    with pytest.raises(ValueError, match="keypoints"):
        Tracker(seq.rig, kp[:, :1], parts)
    with pytest.raises(ValueError, match="parts"):
        Tracker(seq.rig, kp, parts[:-1])
    with pytest.raises(ValueError, match="lsm_sigma"):
        Tracker(seq.rig, kp, parts, lsm_sigma=0.0)
    with pytest.raises(ValueError, match="background"):
        Tracker(seq.rig, kp, parts, background=seq.background[:2])
    with pytest.raises(ValueError, match="background"):
        Tracker(seq.rig, kp, parts, background=seq.background[:, :100])
    with pytest.raises(ValueError, match="foreground_threshold"):
        Tracker(seq.rig, kp, parts, background=seq.background, foreground_threshold=0.0)
    for bad in (np.full(len(kp) - 1, 0), np.full(len(kp), -1), np.full(len(kp), 0.5)):
        with pytest.raises(ValueError, match="start_frames"):
            Tracker(seq.rig, kp, parts, start_frames=bad)
    tr = Tracker(seq.rig, kp, parts)
    with pytest.raises(RuntimeError, match="before"):
        tr.step(seq.images[1])
    with pytest.raises(ValueError, match="images"):
        tr.start(seq.images[0, :2])
    tr.start(seq.images[0])
    with pytest.raises(ValueError, match="predicted_points"):
        tr.step(seq.images[1], predicted_points=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="predicted_reliable"):
        tr.step(seq.images[1], predicted_points=np.zeros((len(kp), 3)),
                predicted_reliable=np.ones(len(kp)))


def test_tracking_bench_quick_reports_every_target(tmp_path, monkeypatch):
    import json

    from shared.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = tmp_path / "bench.json"
    assert main(["-q", "bench", "tracking", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    names = {t["name"] for t in doc["targets"]}
    assert {"lsm_speedup_vs_ecc", "studio_tracked_fraction", "studio_rms_3d_err",
            "studio_max_3d_err", "pipeline_throughput", "real_temporal_kept"} <= names
    for t in doc["targets"]:
        assert set(t) == {"name", "value", "unit", "target", "holds"}
    measures = {m["name"]: m["value"] for m in doc["measures"]}
    assert "pyrlk_temporal_only_throughput" in measures
    # The throughput target is for 40 key points; the run with all of them is beside it.
    assert measures["pipeline_throughput_keypoints"] == 40
    assert measures["pipeline_throughput_all_keypoints"] > 0
    assert measures["pipeline_throughput_refine_process"] > 0  # the worker's, beside it
    # The ceiling beside the tracked share: a share, and the tracked share of it.
    tracked = next(t["value"] for t in doc["targets"] if t["name"] == "studio_tracked_fraction")
    reach = measures["studio_lsm_reachable_fraction"]
    kept = measures["studio_tracked_of_reachable"]
    assert 0.5 < reach <= 1.0 and 0.0 < kept <= 1.0
    assert kept * reach <= tracked + 1e-9  # the kept reachable pairs are tracked pairs


@pytest.mark.parametrize("reseat", [True, False])
def test_a_point_off_its_parts_shape_is_found_again_where_the_shape_puts_it(studio16,
                                                                             monkeypatch,
                                                                             reseat):
    """One point of a well tracked part slides 25 mm (its temporal matches in all three views
    land where that place projects, so it triangulates cleanly): the rigid-shape filter turns
    it down and, with ``reseat``, its reference patches find it again where the shape fitted
    to the part's other points puts it, within a few millimetres of the truth; without, it is
    lost in that frame."""
    seq = studio16
    tr, ids, f5 = _tracked_through(seq, 5, reseat=reseat)
    parts = tr.parts
    placed = f5.tracked & np.isfinite(tr._shape[:, 0]) & np.isfinite(f5.pixels[..., 0]).all(0)
    part = max(tr._rigid_parts, key=lambda p: int((placed & (parts == p)).sum()))
    members = np.flatnonzero(placed & (parts == part))
    assert members.size >= 5
    k = int(members[0])
    slid = seq.points[6, ids[k]] + np.array([0.025, 0.0, 0.0])
    temporal = Tracker._temporal

    def sliding(self, images, v, pred3):
        out = temporal(self, images, v, pred3)
        out[k] = self.rig.cameras[v].project(slid[None])[0]
        return out

    monkeypatch.setattr(Tracker, "_temporal", sliding)
    spatial = Tracker._spatial

    def spatial_keeps_the_slide(self, images, a, b, a_px, start_px, hs, sigma=None):
        out = spatial(self, images, a, b, a_px, start_px, hs, sigma)
        mine = np.flatnonzero(np.all(np.abs(a_px - self.rig.cameras[a].project(slid[None])[0])
                                     < 1e-9, axis=1))
        out[mine] = start_px[mine]  # the side views agree with the slid centre view
        return out

    monkeypatch.setattr(Tracker, "_spatial", spatial_keeps_the_slide)
    f6 = tr.step(seq.images[6])
    if reseat:
        assert f6.tracked[k]
        assert np.linalg.norm(f6.points[k] - seq.points[6, ids[k]]) < 0.006
        assert (f6.status[:, k] == TrackStatus.REACQUIRED).sum() >= 2
    else:
        assert not f6.tracked[k]
        assert (f6.status[:, k] == TrackStatus.REJECTED).all()


def test_the_rigid_shape_takes_its_members_places_from_the_body_estimate(studio16):
    """A part's rigid shape learned from one frame's triangulation keeps that frame's error:
    a member first placed 25 mm off is turned down where it is later tracked exactly. Given
    the members' places in their part's own frame (``part_shape``, the body estimate's
    offsets; here the truth of another frame, turned and moved), the shape takes them, the
    exact point is kept and a slid one still rejected; a member without a place keeps its
    first sight."""
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    probe = Tracker(seq.rig, kp, parts)
    counts = {p: int((probe.parts == p).sum()) for p in probe._rigid_parts}
    part = max(counts, key=counts.get)
    members = np.flatnonzero(probe.parts == part)
    assert members.size >= 6
    k, unplaced = int(members[0]), int(members[-1])
    truth = seq.points[:, ids]
    # The part is rigid in the studio (skinned by its one joint): the premise of the test.
    R0, c0, c8 = _kabsch(truth[0, members], truth[8, members])
    assert np.abs((truth[0, members] - c0) @ R0.T + c8 - truth[8, members]).max() < 1e-3
    first = np.full_like(truth[0], np.nan)
    first[members] = truth[0, members]
    first[k] += [0.025, 0.0, 0.0]
    now = np.full_like(truth[8], np.nan)
    now[members] = truth[8, members]
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    places = np.full_like(truth[3], np.nan)
    places[members] = (truth[3, members] - truth[3, members].mean(0)) @ turn.T + [1.0, 2.0, 3.0]
    places[unplaced] = np.nan
    for given in (None, places):
        tr = Tracker(seq.rig, kp, parts)
        assert tr._rigid_outliers(first.copy()).size == 0  # the shape starts here
        tr.part_shape = given
        out = tr._rigid_outliers(now.copy())
        if given is None:
            assert k in out
        else:
            assert out.size == 0
            assert_allclose(tr._shape[unplaced], first[unplaced])  # its first sight
            slid = now.copy()
            slid[k] += [0.0, 0.02, 0.0]
            assert tr._rigid_outliers(slid).tolist() == [k]


def test_keypoint_subset_takes_every_part_in_turn():
    from benchmarks.tracking import keypoint_subset

    parts = ["torso"] * 5 + ["head"] * 3 + ["l_hand"] * 1 + ["pelvis"] * 4
    sub = keypoint_subset(parts, 7)
    assert sub.tolist() == sorted(sub.tolist()) and len(set(sub.tolist())) == 7
    chosen = [parts[k] for k in sub]
    # two rounds over the four parts, the hand's one point only once: 2 + 2 + 1 + 2
    assert {p: chosen.count(p) for p in set(chosen)} == {"torso": 2, "head": 2, "l_hand": 1,
                                                         "pelvis": 2}
    assert sub.tolist() == [0, 1, 5, 6, 8, 9, 10]  # the first of each part, in file order
    assert keypoint_subset(parts, 40).tolist() == list(range(len(parts)))


def test_a_view_that_alone_follows_a_point_is_dropped_where_its_ray_misses_the_target(
        studio16):
    # A patch at the silhouette that slid onto the static backdrop stays "tracked" in one view
    # (07_01: 137 (point, frame) pairs more than 10 px off) and keeps the point from being
    # searched for by its reference patches. Its ray must pass within the tolerance of where
    # the part's motion, the skeleton or a guess places the point.
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts)
    C, N = len(seq.rig), len(kp)
    target = seq.points[0, ids].copy()
    pixels = np.full((C, N, 2), np.nan)
    status = np.full((C, N), TrackStatus.OK)
    on, off, both = 0, 1, 2
    pixels[1, on] = seq.rig.cameras[1].project(target[on])  # its ray through the target
    shifted = target[off] + np.array([0.0, 0.2, 0.0])  # 20 cm off the target
    pixels[1, off] = seq.rig.cameras[1].project(shifted)
    pixels[:2, both] = seq.rig.cameras[1].project(shifted)  # two views: not judged here
    tol = np.full(N, 0.05)
    had3d = np.zeros(N, bool)
    had3d[both] = True
    tr._drop_stray_views(pixels, status, target, tol, had3d)
    assert np.isfinite(pixels[1, on]).all() and status[1, on] == TrackStatus.OK
    assert np.isnan(pixels[1, off]).all() and status[1, off] == TrackStatus.REJECTED
    assert np.isfinite(pixels[:2, both]).all()
    # Within a looser tolerance (a rough guess's) the same track is kept.
    pixels[1, off] = seq.rig.cameras[1].project(shifted)
    status[1, off] = TrackStatus.OK
    tol[off] = 0.25
    tr._drop_stray_views(pixels, status, target, tol, had3d)
    assert status[1, off] == TrackStatus.OK


def test_a_lost_point_whose_patch_turned_is_found_by_its_turned_reference(studio16,
                                                                         monkeypatch):
    # A limb that swung while lost shows its reference patches turned (07_01's left shank:
    # NCC 0.3 at the truth as they are, 0.8-0.9 turned by 50-70 degrees): the search around
    # the target also tries the references turned, and LSM refines from that turn.
    import encoder.tracker as T

    seq = studio16
    tr, ids, f = _tracked_through(seq, 3)
    C, N = len(seq.rig), len(ids)
    k = int(np.flatnonzero(np.isfinite(f.pixels[..., 0]).all(axis=0))[0])
    for v in range(C):  # its references as they would look turned by -40 degrees
        M = cv2.getRotationMatrix2D(tuple(tr._ref_at[v, k]), -40.0, 1.0)
        tr._ref[v, k] = cv2.warpAffine(tr._ref[v, k], M, tr._ref[v, k].shape[::-1],
                                       flags=cv2.INTER_CUBIC)
        tr._lin[v, k] = (1.0, 0.0, 0.0, 1.0)
    truth = seq.projections[3, :, ids[k]]
    target = np.full((N, 3), np.nan)
    target[k] = seq.points[3, ids[k]] + 0.01  # a prediction 17 mm off
    pixels = f.pixels.copy()
    pixels[:, k] = np.nan
    status = f.status.copy()

    def search():
        px, st = pixels.copy(), status.copy()
        return tr._search_references(seq.images[3], px, st, target), px, st

    found, px, st = search()
    assert found.tolist() == [k] and (st[:, k] == TrackStatus.REACQUIRED).all()
    # Within half a pixel of the truth (the references were taken in frame 0: the tracked
    # pixels themselves are up to 0.3 px off here).
    assert np.abs(px[:, k] - truth).max() < 0.5
    # Without the turns the references score too low there (and an untrusted target is not
    # tried from itself).
    # The turned references are kept until the point is anchored again.
    assert all((v, k) in tr._turned for v in range(C))
    tr._anchor(seq.images[3], 0, [k], px[0])
    assert (0, k) not in tr._turned and (1, k) in tr._turned
    M = cv2.getRotationMatrix2D(tuple(tr._ref_at[0, k]), -40.0, 1.0)  # turned again
    tr._ref[0, k] = cv2.warpAffine(tr._ref[0, k], M, tr._ref[0, k].shape[::-1],
                                   flags=cv2.INTER_CUBIC)
    monkeypatch.setattr(T, "SEARCH_ROTATIONS", ())
    tr._turned.clear()
    found, px, _ = search()
    assert not found.size and np.isnan(px[:, k]).all()


@pytest.mark.parametrize("pred_off_m, kept", [(0.1, True), (0.3, False)])
def test_a_point_back_from_coasting_views_must_land_near_its_prediction(studio16, pred_off_m,
                                                                        kept):
    # A point lost in every view for a frame comes back by its views coasting on: kept where
    # the skeleton's prediction lies within COASTED_REACH_M (15 cm) of it, rejected where the
    # prediction is farther (a forearm point of the procedural gait came back 276 mm off).
    seq = studio16
    kp, ids, parts = _keypoints(seq)
    tr = Tracker(seq.rig, kp, parts)
    tr.start(seq.images[0])
    for i in (1, 2):
        tr.step(seq.images[i])
    C, N = len(seq.rig), len(kp)
    tracked = tr.step(seq.images[3]).tracked
    k = int(np.flatnonzero(tracked & (np.array(parts) == "torso"))[0])
    hidden = np.zeros((C, N), bool)
    hidden[:, k] = True
    pred = seq.points[4, ids].copy()
    frame = tr.step(seq.images[4], predicted_points=pred, occluded=hidden)
    assert not np.isfinite(frame.points[k]).any()
    pred = seq.points[5, ids].copy()
    pred[k, 1] += pred_off_m
    frame = tr.step(seq.images[5], predicted_points=pred)
    if kept:
        assert np.linalg.norm(frame.points[k] - seq.points[5, ids[k]]) < 0.01
    else:
        assert not np.isfinite(frame.points[k]).any()
        assert (frame.status[:, k] == TrackStatus.REJECTED).any()


def _bar_frames(shift: int):
    """A textured bar 9 px wide (a forearm) over a textured static backdrop, before and after
    moving ``shift`` px to the right: (plate, previous frame, current frame, points on the
    bar in the previous frame)."""
    rng = np.random.default_rng(3)

    def texture(h, w):
        return cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.2)

    plate = texture(120, 200).astype(np.uint8)
    bar = texture(80, 9)
    bar = ((bar - bar.mean()) * 1.5 + 128).clip(0, 255).astype(np.uint8)

    def frame(x):
        img = plate.copy()
        img[20:100, x:x + 9] = bar
        return img

    pts = np.array([[64.0, y] for y in range(30, 95, 6)])
    return plate, frame(60), frame(60 + shift), pts


def _bare_tracker(plate, pixels, velocity):
    """Just the state :meth:`Tracker._coarse_start` reads: one view, its plate, the points'
    pixels and velocities in the previous frame."""
    from types import MethodType, SimpleNamespace

    t = SimpleNamespace(background=plate[None], foreground_threshold=3.0, _blanked={},
                        half_size=7, index=0, _pixels=pixels[None], _velocity=velocity[None])
    t._blank = MethodType(Tracker._blank, t)
    t._blanked_flow = MethodType(Tracker._blanked_flow, t)
    return t


def test_the_coarse_start_follows_a_thin_limb_over_a_textured_backdrop():
    """The bar moves 10 px and pyramidal LK starts from its old place (a point's first step
    has no velocity). On the plain frames the pyramid's coarse levels, whose window is mostly
    backdrop, hold the points still (measured: 0 of 11 within 1 px); with the backdrop
    blanked against its plate they follow the bar (10 of 11)."""
    from encoder.tracker import _coarse_flow

    plate, prev, cur, pts = _bar_frames(10)
    truth = pts + [10.0, 0.0]
    t = _bare_tracker(plate, pts, np.zeros_like(pts))
    blanked = [t._blank(img, 0, f) for f, img in enumerate((prev, cur))]
    assert blanked[0][50, 10] == 0 and np.array_equal(blanked[0][20:100, 60:69], prev[20:100, 60:69])
    assert t._blank(prev, 0, 1) is blanked[1]  # frame 1's, kept for the next step
    with np.errstate(invalid="ignore"):
        plain = np.linalg.norm(_coarse_flow(prev, cur, pts, pts, 7) - truth, axis=1) < 1
        masked = np.linalg.norm(_coarse_flow(*blanked, pts, pts, 7) - truth, axis=1) < 1
    assert plain.sum() <= 2 and masked.sum() >= 9, (plain.sum(), masked.sum())


@pytest.mark.parametrize("shift, velocity, fast", [
    (10, 0.0, False),  # a first step of a walk's speed: measured on the blanked starts
    (20, 0.0, True),  # ... of a run's (LK from no motion follows this bar up to ~20 px)
    (10, 9.0, False),  # later steps: the points' own last motion decides
    (26, 23.0, True),
])
def test_only_a_fast_body_takes_its_coarse_start_on_the_blanked_frames(shift, velocity, fast):
    """:data:`encoder.tracker.FAST_BODY_PX` splits the studio's walks (6-13 px a frame) from
    its runs (21-28): a slow view keeps the plain frames' start, a fast one gets the blanked
    frames', and the fast view's points follow the bar there."""
    from encoder.tracker import FAST_BODY_PX, _coarse_flow

    plate, prev, cur, pts = _bar_frames(shift)
    vel = np.tile([velocity, 0.0], (len(pts), 1))
    t = _bare_tracker(plate, pts, vel)
    pred = pts + vel
    with np.errstate(invalid="ignore"):
        got, got_pred = Tracker._coarse_start(t, 0, prev, cur, np.arange(len(pts)), pred)
        plain = _coarse_flow(prev, cur, pts, pred, 7)
        blanked = _coarse_flow(t._blank(prev, 0, 0), t._blank(cur, 0, 1), pts, pred, 7)
    assert (velocity > FAST_BODY_PX) == (fast and velocity > 0)
    assert_allclose(got, blanked if fast else plain, equal_nan=True)
    assert_allclose(got_pred, pred)  # every point has moved (or none has): as predicted
    if fast:
        found = np.isfinite(got[:, 0])  # the rest go on to the NCC search
        assert found.sum() >= (9 if velocity else 5)
        assert (np.linalg.norm(got[found] - (pts[found] + [shift, 0.0]), axis=1) < 1).all()
    else:
        t_none = _bare_tracker(plate, pts, vel)
        t_none.background = None  # without plates, always the plain frames
        assert_allclose(Tracker._coarse_start(t_none, 0, prev, cur, np.arange(len(pts)),
                                              pred)[0], plain, equal_nan=True)


def test_in_a_fast_view_points_that_have_not_moved_yet_move_with_the_body():
    """Three of the bar's points were found this step (no motion yet) while the others moved
    23 px last step: in a fast view they are predicted 23 px on too, and their blanked coarse
    starts follow the bar from there; in a slow one (9 px) they keep standing."""

    for shift, velocity, fast in ((26, 23.0, True), (10, 9.0, False)):
        plate, prev, cur, pts = _bar_frames(shift)
        vel = np.tile([velocity, 0.0], (len(pts), 1))
        new = np.array([1, 5, 9])
        vel[new] = 0.0
        t = _bare_tracker(plate, pts, vel)
        with np.errstate(invalid="ignore"):
            got, pred = Tracker._coarse_start(t, 0, prev, cur, np.arange(len(pts)), pts + vel)
        want = pts + vel
        if fast:
            want[new] = pts[new] + [velocity, 0.0]
            found = np.isfinite(got[new, 0])
            assert found.all()
            assert (np.linalg.norm(got[new] - (pts[new] + [shift, 0.0]), axis=1) < 1).all()
        assert_allclose(pred, want)


def test_a_track_frame_marks_rejected_points_in_the_views_that_placed_them():
    from encoder.tracker import TrackFrame, TrackStatus

    f = TrackFrame.lost(3, 4)
    f.pixels[:, 1] = [[10.0, 20.0], [np.nan, np.nan], [12.0, 20.0]]
    f.status[:, 1] = [TrackStatus.OK, TrackStatus.LOST, TrackStatus.REACQUIRED]
    f.points[1] = (0.1, 1.0, 0.2)
    f.pixels[:, 2] = 5.0
    f.status[:, 2] = TrackStatus.OK
    f.points[2] = (0.0, 1.0, 0.0)
    f.reject([1])
    assert f.status[:, 1].tolist() == [TrackStatus.REJECTED, TrackStatus.LOST,
                                       TrackStatus.REJECTED]
    assert np.isnan(f.pixels[:, 1]).all() and np.isnan(f.points[1]).all()
    assert f.tracked.tolist() == [False, False, True, False]  # the others as they were
    f.reject([3], views=np.array([[False], [True], [False]]))  # a view the caller names
    assert f.status[:, 3].tolist() == [TrackStatus.LOST, TrackStatus.REJECTED, TrackStatus.LOST]
    f.reject([])
    assert f.tracked[2]
