"""benchmarks.reachable: what frame-to-frame LSM could follow from an exact prediction."""

from __future__ import annotations

import dataclasses

import numpy as np

from benchmarks.reachable import lsm_reachable, tracker_settings
from encoder.studio import StudioConfig, make_rig
from encoder.tracker import Tracker


def _eligible(seq, ids, start):
    T = len(seq.images)
    return (seq.visible[:, :, ids].sum(axis=1) >= 2) & (np.arange(T)[:, None] >= start[None])


def test_most_visible_pairs_of_the_gait_are_reachable_and_only_visible_ones(studio16):
    _kp, ids, _parts, start = studio16.keypoints()
    reach = lsm_reachable(studio16, ids, start)
    eligible = _eligible(studio16, ids, start)
    assert reach.shape == eligible.shape
    assert not (reach & ~eligible).any()  # a pair must be visible in two views to count
    share = reach.sum() / eligible.sum()
    assert 0.8 < share < 1.0  # some visible pairs are not followable even from the truth
    # In its start frame every visible pair counts (matched in space, not in time).
    first = np.arange(len(studio16.images))[:, None] == start[None]
    assert np.array_equal(reach[first], eligible[first])


def test_frozen_images_leave_only_the_start_frames_reachable(studio16):
    """With every frame the first one while the truth moves on, LSM started at the true pixel
    finds the old texture there, not the point: later pairs are out of reach (but those of a
    point that stands still)."""
    _kp, ids, _parts, start = studio16.keypoints()
    frozen = dataclasses.replace(
        studio16, images=np.repeat(studio16.images[:1], len(studio16.images), axis=0))
    reach = lsm_reachable(frozen, ids, start)
    later = np.arange(len(studio16.images))[:, None] > start[None]
    eligible = _eligible(studio16, ids, start)
    moved = np.linalg.norm(studio16.projections[:, 1, ids] - studio16.projections[0, 1, ids],
                           axis=-1) > 2.0
    assert (reach & later & moved).sum() < 0.05 * (eligible & later & moved).sum()
    assert np.array_equal(reach[~later], eligible[~later])


def test_no_view_reachable_under_a_zero_sigma0_limit(studio16):
    _kp, ids, _parts, start = studio16.keypoints()
    reach = lsm_reachable(studio16, ids, start, max_sigma0=0.0)
    later = np.arange(len(studio16.images))[:, None] > start[None]
    assert not reach[later].any()


def test_the_settings_are_the_trackers():
    """The ceiling matches as the tracker it is reported beside (its own settings, not
    copies of the defaults)."""
    rig = make_rig(StudioConfig())
    tracker = Tracker(rig, np.array([[320.0, 240.0]]), ["torso"], half_size=9, lsm_sigma=None,
                      max_sigma0=18.0)
    assert tracker_settings(tracker) == {"half_size": 9, "lsm_sigma": None, "max_sigma0": 18.0}


def test_spatial_floor_against_the_truth(studio16):
    """From the true centre pixel, the spatial matches triangulate within a few millimetres of
    the truth (the refinement with narrower weights nearer still); with the side views'
    starts 1 px off the truth the matches are what moves, and the depth per pixel of
    disparity is the rig's Z^2 / (f B)."""
    from benchmarks.reachable import spatial_floor

    _kp, ids, _parts, _start = studio16.keypoints()
    refined = spatial_floor(studio16, ids)
    plain = spatial_floor(studio16, ids, refine_sigma=None)
    assert refined["matches"] > 0.9 * refined["tried"] > 0
    assert refined["median_mm"] < 6 and refined["disparity_median_px"] < 0.2
    assert refined["median_mm"] < plain["median_mm"]
    assert refined["disparity_rms_px"] < plain["disparity_rms_px"]
    cams = studio16.rig.cameras
    c = studio16.rig.centre
    z = np.median((cams[c].R @ studio16.points[:, ids].reshape(-1, 3).T)[2] + cams[c].t[2])
    baseline = np.linalg.norm(cams[0].centre - cams[c].centre)
    assert abs(refined["depth_per_px_mm"] / (1000 * z ** 2 / (cams[c].K[0, 0] * baseline))
               - 1) < 0.05
