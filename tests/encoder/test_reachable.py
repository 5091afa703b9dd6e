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
