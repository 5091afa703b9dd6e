"""`bapcast bench sequences`: the encoder path judged on several studio sequences."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from benchmarks import BENCHES
from benchmarks.sequences import HELD_OUT, QUICK, SEQUENCES, SETS, TUNED, _sequences, evaluate


def test_evaluate_measures_the_encoder_path_against_the_truth(studio16):
    """On the 16-frame gait: every measure present and plausible; the tracked share counts
    pairs seen in two views (a share, at most 1), the fit within a few centimetres."""
    r = evaluate(studio16)
    assert r["frames"] == 16 and r["keypoints"] >= 20
    assert 0.5 < r["tracked"] <= 1.0
    assert 0.8 < r["reachable"] <= 1.0 and 0.5 < r["tracked_of_reachable"] <= 1.0
    assert 0 < r["rms_mm"] <= r["worst_mm"] < 500
    assert 0 < r["median_mm"] < r["worst_mm"]
    assert 0 < r["mpjpe_mm"] < 60 and 0 < r["angle_deg"] < 45


def test_the_sequences_are_ten_clips_and_seeds_or_the_given_clip():
    assert "sequences" in BENCHES
    assert len(SEQUENCES) == len(set(SEQUENCES)) == 10 and set(QUICK) <= set(SEQUENCES)
    args = SimpleNamespace(bvh="walk.bvh", quick=False, seed=0)
    assert _sequences(args) == ([("walk.bvh", 0), ("walk.bvh", 1)], [])
    chosen, notes = _sequences(SimpleNamespace(bvh=None, quick=True, seed=0))
    assert len(chosen) + len(notes) == len(QUICK)
    assert (None, 0) in chosen  # the procedural gait needs no data
    assert all(isinstance(c, str) and c.endswith(".bvh") for c, _ in chosen if c is not None)
    assert np.all([s >= 0 for _c, s in chosen])


def test_the_tuned_and_held_out_sets():
    """`--set`: the 18 sequences changes were tuned on (the ten among them) and 12 others,
    none in both."""
    assert len(set(TUNED)) == 18 and set(SEQUENCES) <= set(TUNED)
    assert len(set(HELD_OUT)) == 12 and not set(TUNED) & set(HELD_OUT)
    assert SETS["ten"] == SEQUENCES
    chosen, notes = _sequences(SimpleNamespace(bvh=None, quick=False, seed=0, set="held-out"))
    assert len(chosen) + len(notes) == 12
    assert [s for c, s in chosen if c is None] == [7, 8, 9]
    # The fresh set: the tuned clips, seeds 10 above, in neither of the others.
    fresh = SETS["fresh"]
    assert len(set(fresh)) == 18 and not set(fresh) & (set(TUNED) | set(HELD_OUT))
    assert sorted(c or "" for c, _ in fresh) == sorted(c or "" for c, _ in TUNED)
