"""`bapcast fit` and `bapcast export` on the studio's true key points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from encoder.fit import FIT_BAPS
from encoder.fitting import FitResult, fit_points
from protocol.bap_table import BAPS
from protocol.bdp import Bdp
from shared.errors import InputError


@pytest.fixture(scope="module")
def fitted(studio16):
    seq = studio16
    return fit_points(seq.points, list(seq.point_parts), seq.fps, window=8)


def test_fit_of_true_points_follows_the_joints(studio16, fitted):
    err = np.linalg.norm(fitted.joint_positions - studio16.joint_positions, axis=-1)
    # 23 mm here (8-frame window of the procedural gait; `bapcast bench fitting` measures the
    # CMU clips: 2.3 and 0.8 mm).
    assert np.mean(err) < 0.03
    assert fitted.bap_values.shape == (16, 296) and fitted.mask.sum() == len(FIT_BAPS) == 41
    assert not fitted.bap_values[:, ~fitted.mask].any()
    bdp = Bdp.from_bytes(fitted.bdp)
    assert np.allclose(bdp.centres, fitted.centres)


def test_fit_file_round_trip(fitted, tmp_path):
    path = fitted.save(tmp_path / "fit")
    back = FitResult.load(path)
    assert np.array_equal(back.bap_values, fitted.bap_values)
    assert np.array_equal(back.mask, fitted.mask) and back.bdp == fitted.bdp
    assert back.parts == fitted.parts and back.fps == fitted.fps


def test_fit_bad_input(tmp_path):
    with pytest.raises(InputError, match="shape"):
        fit_points(np.zeros((4, 3)), ["torso"] * 3, 25.0)
    with pytest.raises(InputError, match="part names"):
        fit_points(np.zeros((4, 3, 3)), ["torso"] * 2, 25.0)
    with pytest.raises(InputError, match="six or more"):
        fit_points(np.full((4, 8, 3), np.nan), ["torso"] * 8, 25.0)
    with pytest.raises(InputError, match="not found"):
        FitResult.load(tmp_path / "nope.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="not a bapcast fit file"):
        FitResult.load(tmp_path / "other.npz")


@pytest.mark.parametrize("fmt", ["bvh", "bap", "csv", "trc"])
def test_export_writes_files_that_read_back(fitted, tmp_path, fmt, capsys):
    from protocol.bapfile import read_bap
    from shared.bvh import bvh_forward_kinematics, read_bvh
    from shared.cli import main
    from shared.motionfiles import read_points_csv, read_trc

    fit = fitted.save(tmp_path / "fit")
    out = tmp_path / f"out.{fmt}"
    assert main(["export", str(fit), "--to", fmt, "--out", str(out)]) == 0
    if fmt == "bvh":
        bvh = read_bvh(out)
        assert bvh.num_frames == 16
        pos = bvh_forward_kinematics(bvh)[0] / 100.0  # cm -> m, joints in file order
        names = list(bvh.joint_names)
        from shared.skeleton import JOINT_NAMES

        for j, name in enumerate(JOINT_NAMES):  # the BVH poses the fitted skeleton
            assert np.allclose(pos[:, names.index(name)], fitted.joint_positions[:, j],
                               atol=1e-4), name
    elif fmt == "bap":
        bap = read_bap(out)
        assert bap.version == "3.2" and len(bap.frames) == 16 and bap.fps == fitted.fps
        # 3.2 counts rotations in pi * 1e-5 rad, we in 1e-5 rad.
        i = int(np.flatnonzero(fitted.mask)[5])
        assert bap.frames[7].values[i] == pytest.approx(fitted.bap_values[7, i] / np.pi, abs=1)
    else:
        series = read_points_csv(out) if fmt == "csv" else read_trc(out)
        assert np.allclose(series.points, fitted.points, atol=1e-5, equal_nan=True)


def test_fitting_bench_quick_reports_its_targets(tmp_path, monkeypatch):
    import json

    from shared.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = tmp_path / "bench.json"
    # One clip keeps the smoke test short (the bench's default runs two).
    walk = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "02_01.bvh"
    clip = ["--bvh", str(walk)] if walk.exists() else []
    assert main(["-q", "bench", "fitting", "--quick", *clip, "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    targets = {t["name"]: t for t in doc["targets"]}
    assert {"mpjpe", "mpjpe_p95", "joint_angle_err", "bdp_segment_err",
            "mpjpe_true_keypoints", "mpjpe_all_true_points"} <= set(targets)
    # The true key points fit at least as well as the tracked ones, and every studio point (a
    # superset of the key points) at least as well as the key points.
    mpjpe = {k: targets[k]["value"] for k in ("mpjpe", "mpjpe_true_keypoints",
                                              "mpjpe_all_true_points")}
    assert mpjpe["mpjpe_true_keypoints"] <= mpjpe["mpjpe"] + 1
    assert mpjpe["mpjpe_all_true_points"] <= mpjpe["mpjpe_true_keypoints"] + 1
    measures = {m["name"]: m["value"] for m in doc["measures"]}
    for name in ("joint_angle_err_keypointed", "joint_angle_err_keypointed_true_keypoints",
                 "joint_angle_err_true_where_tracked"):
        assert 0 <= measures[name] < 90
    # The true points where the tracker placed its own: the tracker's coverage without its
    # error. Exact points fit better than tracked ones on the same pairs, and all of the
    # key points' true positions at least as well as those where tracked.
    where = measures["mpjpe_true_where_tracked"]
    assert mpjpe["mpjpe_true_keypoints"] <= where + 1
    assert where <= mpjpe["mpjpe"] + 1


def test_keypointed_joints_need_two_points_on_their_own_segment():
    from benchmarks.fitting import ANGLE_JOINTS, keypointed_joints

    parts = (["l_thigh"] * 2 + ["l_shank"] + ["r_forearm"] * 3 + ["l_hand"] * 4
             + ["torso"] * 5)
    got = dict(zip(ANGLE_JOINTS, keypointed_joints(parts)))
    assert got["l_hip"] and got["r_elbow"]  # two thigh points, three forearm points
    assert not got["l_knee"]  # one shank point
    # Hand points do not make the shoulder or elbow keypointed: they hang from the wrist.
    assert not got["l_shoulder"] and not got["l_elbow"] and not got["r_shoulder"]


def test_gait_prior_bound_is_zero_for_a_mirrored_walk():
    """The bound of the gait prior's rule: zero for a left limb that repeats the right one's
    true angles half a stride later, tens of degrees for one that moves on its own."""
    from types import SimpleNamespace

    from benchmarks.fitting import gait_prior_bound
    from encoder.fit import _MIRROR, FIT_BAPS, GAIT_HALF_PERIOD_S
    from shared.skeleton import baps_to_pose_batch

    fps, T = 25.0, 60
    d = round(GAIT_HALF_PERIOD_S * fps)
    rng = np.random.default_rng(3)
    ids = np.array(FIT_BAPS) - 1
    t = np.arange(T)[:, None]
    values = np.zeros((T, 296))
    values[:, ids] = 0.4 * np.sin(2 * np.pi * t / 27 + rng.uniform(0, 6, len(ids)))
    left = np.array([BAPS[i].name.startswith("l_") for i in ids])
    mirrored = values.copy()
    src = ids[_MIRROR[left]]  # each left BAP's right counterpart
    mirrored[d:, ids[left]] = values[:-d, src]
    for vals, expect_zero in ((mirrored, True), (values, False)):
        rots, _ = baps_to_pose_batch(vals)
        seq = SimpleNamespace(bap_values=vals, joint_rotations=rots, fps=fps)
        got = gait_prior_bound(seq, ["l_elbow", "l_knee", "l_shoulder"])
        assert set(got) == {"l_elbow", "l_knee", "l_shoulder"}
        if expect_zero:
            assert max(got.values()) < 1e-6
        else:
            assert min(got.values()) > 5
    assert gait_prior_bound(seq, []) == {}


def test_fit_smooths_as_the_encoder_does_when_asked(studio16, fitted):
    """`bapcast fit` gives the per-frame fit by default; with the encoder's lag, the per-frame
    fits smoothed by the encoder's smoother (the same values as smoothing the unsmoothed
    fit), joint positions from those values."""
    from encoder.smoothing import SMOOTH_LAG, smooth_values

    seq = studio16
    raw = fitted  # the default: the per-frame fit
    smooth = fit_points(seq.points, list(seq.point_parts), seq.fps, window=8,
                        smooth_lag=SMOOTH_LAG)
    want = np.round(smooth_values(raw.bap_values, raw.mask)).astype(np.int64)
    assert np.abs(smooth.bap_values - want).max() <= 1  # raw was rounded before smoothing
    assert not np.array_equal(smooth.bap_values, raw.bap_values)
    err = np.linalg.norm(smooth.joint_positions - raw.joint_positions, axis=-1)
    assert 0 < err.mean() < 0.005
    with pytest.raises(InputError, match="smooth_lag"):
        fit_points(seq.points, list(seq.point_parts), seq.fps, smooth_lag=-1)


def test_fit_gait_prior_fills_a_hidden_limb_and_can_be_turned_off(studio16):
    """The gait prior acts only on limbs no point moves: with every studio point seen it
    changes nothing; with the left arm's points hidden after the window it takes the right
    arm's fitted pose of half a stride before (and 0 turns it off, back to the rest pose).
    The option's default is the fit's constant, and bad values are refused."""
    from encoder.fit import FIT_BAPS, GAIT_HALF_PERIOD_S
    from protocol.bap_table import BAP_BY_NAME
    from shared.cli import _parser

    seq = studio16
    parts = list(seq.point_parts)
    # A short window keeps this quick (the body estimate is most of a fit's time).
    off = fit_points(seq.points, parts, seq.fps, window=5, gait_prior_s=0)
    default = fit_points(seq.points, parts, seq.fps, window=5)
    assert np.array_equal(off.bap_values, default.bap_values)  # nothing unseen: no change
    hidden = seq.points.copy()
    arm = np.isin(parts, ["l_upper_arm", "l_forearm", "l_hand"])
    hidden[8:, arm] = np.nan
    on = fit_points(hidden, parts, seq.fps, window=5)
    plain = fit_points(hidden, parts, seq.fps, window=5, gait_prior_s=0)
    elbow = BAP_BY_NAME["l_elbow_flexion"].id - 1
    r_elbow = BAP_BY_NAME["r_elbow_flexion"].id - 1
    assert elbow + 1 in FIT_BAPS
    half = round(GAIT_HALF_PERIOD_S * seq.fps)
    t = np.arange(half, len(seq.points))  # hidden, and half a stride of history behind
    assert t.size >= 3
    # The right elbow's value of half a stride before, drawn slightly towards rest (< 5 %).
    assert np.allclose(on.bap_values[t, elbow], on.bap_values[t - half, r_elbow], rtol=0.05,
                       atol=200)
    assert not np.allclose(plain.bap_values[t, elbow], on.bap_values[t, elbow], atol=200)
    # Before half a stride of history (window included) has gathered, nothing to draw on.
    assert np.array_equal(plain.bap_values[:half], on.bap_values[:half])
    with pytest.raises(InputError, match="gait_prior_s"):
        fit_points(seq.points, parts, seq.fps, gait_prior_s=5)
    for cmd in ("fit", "encode"):
        sub = _parser()._subparsers._group_actions[0].choices[cmd]
        helps = {a.dest: a.help for a in sub._actions}
        key = "gait_prior" if cmd == "fit" else "gait_prior_s"
        assert f"default {GAIT_HALF_PERIOD_S}" in helps[key]
