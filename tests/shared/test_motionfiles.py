"""BVH, CSV and TRC writers of shared.motionfiles: round trips, hand-worked values, an independent
BVH parser, the TRC layout and bad input."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.spatial.transform import Rotation

from shared.bvh import bvh_forward_kinematics, bvh_local_rotations, read_bvh
from shared.errors import InputError
from shared.motionfiles import (
    BVH_JOINT_ORDER,
    ROTATION_ORDERS,
    UNITS_PER_METRE,
    bvh_channel_values,
    read_points_csv,
    read_trc,
    write_bvh,
    write_bvh_from_baps,
    write_points_csv,
    write_trc,
)
from shared.skeleton import (
    DEFAULT_CENTRES,
    END_SITES,
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    SKELETON_BAP_IDS,
    baps_to_pose_batch,
    forward_kinematics,
)

J = len(JOINT_NAMES)


def _elementary(axis: str, deg: float) -> np.ndarray:
    """Rotation about one axis by ``deg`` degrees, written out by hand (not scipy)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "X":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "Y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _random_motion(seed: int, frames: int = 12, max_deg: float = 60.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (random axes, angles within +-max_deg) and a random root path."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(frames, J, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.radians(rng.uniform(-max_deg, max_deg, size=(frames, J, 1)))
    rots = Rotation.from_rotvec((axes * angles).reshape(-1, 3)).as_matrix().reshape(frames, J,
                                                                                     3, 3)
    path = np.cumsum(rng.normal(scale=0.05, size=(frames, 3)), axis=0) + rng.uniform(-2, 2, 3)
    return rots, path


def _identity(frames: int) -> np.ndarray:
    return np.broadcast_to(np.eye(3), (frames, J, 3, 3)).copy()


def _column(bvh, joint: str, channel: str) -> int:
    j = bvh.index(joint)
    return int(bvh.channel_starts[j] + bvh.channels[j].index(channel))


def _by_hanim(bvh, per_joint: np.ndarray) -> np.ndarray:
    """Reorder a (F, Jb, ...) array of a read BVH into JOINT_NAMES order."""
    return per_joint[:, [bvh.index(n) for n in JOINT_NAMES]]


# --------------------------------------------------------------------------------------------
# BVH through our reader


@pytest.mark.parametrize("units", ["cm", "m", "mm"])
@pytest.mark.parametrize("order", ROTATION_ORDERS)
def test_bvh_round_trip_random_poses_through_our_reader(tmp_path, units, order):
    rots, path = _random_motion(seed=ROTATION_ORDERS.index(order) * 7 + len(units))
    centres = DEFAULT_CENTRES * 1.07 + np.random.default_rng(3).normal(scale=0.01, size=(J, 3))
    out = write_bvh(tmp_path / "m.bvh", rots, path, 30.0, centres=centres, units=units,
                    rotation_order=order)
    bvh = read_bvh(out)
    scale = UNITS_PER_METRE[units]

    assert set(bvh.joint_names) == set(JOINT_NAMES)
    assert bvh.joint_names == BVH_JOINT_ORDER
    assert bvh.num_frames == len(rots)
    assert bvh.frame_time == pytest.approx(1 / 30.0, rel=1e-9)
    expect_chans = tuple(f"{a}rotation" for a in order)
    assert bvh.channels[bvh.index("HumanoidRoot")] == (
        "Xposition", "Yposition", "Zposition") + expect_chans
    assert all(bvh.channels[bvh.index(n)] == expect_chans for n in JOINT_NAMES[1:])
    for n in JOINT_NAMES[1:]:
        assert bvh.joint_names[bvh.parents[bvh.index(n)]] == JOINT_NAMES[PARENTS[JOINT_INDEX[n]]]

    pos, glob = bvh_forward_kinematics(bvh)
    want_pos, want_glob = forward_kinematics(rots, path, centres)
    assert_allclose(_by_hanim(bvh, pos) / scale, want_pos, atol=1e-6, rtol=0)
    assert_allclose(_by_hanim(bvh, glob), want_glob, atol=1e-6, rtol=0)
    assert_allclose(_by_hanim(bvh, bvh_local_rotations(bvh)), rots, atol=1e-6, rtol=0)

    # End sites: one per leaf, at the END_SITES points relative to their joints.
    for joint, point in END_SITES.values():
        e = np.flatnonzero(bvh.end_parents == bvh.index(joint))
        assert e.size == 1
        assert_allclose(bvh.end_offsets[e[0]] / scale,
                        np.asarray(point) - DEFAULT_CENTRES[JOINT_INDEX[joint]], atol=1e-7)


def test_bvh_rest_pose_root_offset_zero_and_position_absolute(tmp_path):
    trans = np.array([[0.0, 0.0, 0.0], [0.5, -0.1, 2.0]])
    bvh = read_bvh(write_bvh(tmp_path / "r.bvh", _identity(2), trans, 25.0))
    root = bvh.index("HumanoidRoot")
    assert_array_equal(bvh.offsets[root], [0, 0, 0])
    assert_allclose(bvh.motion[:, :3], (DEFAULT_CENTRES[0] + trans) * 100, atol=1e-6)
    assert_allclose(bvh.offsets[bvh.index("l_knee")],
                    (DEFAULT_CENTRES[JOINT_INDEX["l_knee"]] - DEFAULT_CENTRES[JOINT_INDEX["l_hip"]])
                    * 100, atol=1e-6)
    assert bvh.frame_time == 0.04


def test_bvh_hand_worked_ninety_degrees(tmp_path):
    rots = _identity(1)
    rots[0, JOINT_INDEX["l_elbow"]] = _elementary("X", 90)
    rots[0, JOINT_INDEX["r_shoulder"]] = _elementary("Y", 90)
    rots[0, JOINT_INDEX["skullbase"]] = _elementary("Z", -90)
    bvh = read_bvh(write_bvh(tmp_path / "h.bvh", rots, np.zeros((1, 3)), 25.0))
    expect = np.zeros(bvh.num_channels)
    expect[:3] = DEFAULT_CENTRES[0] * 100
    expect[_column(bvh, "l_elbow", "Xrotation")] = 90.0
    expect[_column(bvh, "r_shoulder", "Yrotation")] = 90.0
    expect[_column(bvh, "skullbase", "Zrotation")] = -90.0
    assert_allclose(bvh.motion[0], expect, atol=1e-6)
    # The file text: l_elbow's three values, in "Zrotation Xrotation Yrotation" order.
    line = (tmp_path / "h.bvh").read_text().splitlines()[-1].split()
    k = _column(bvh, "l_elbow", "Zrotation")
    assert line[k:k + 3] == ["0.000000", "90.000000", "0.000000"]


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_bvh_channels_compose_intrinsically_in_listed_order(tmp_path, order):
    # R = R_first @ R_second @ R_third, the channel values being 30, 40, 50 in listed order.
    rots = _identity(1)
    values = (30.0, 40.0, 50.0)
    R = np.eye(3)
    for axis, deg in zip(order, values):
        R = R @ _elementary(axis, deg)
    rots[0, JOINT_INDEX["l_hip"]] = R
    motion = bvh_channel_values(rots, np.zeros((1, 3)), rotation_order=order)
    k = 3 + 3 * BVH_JOINT_ORDER.index("l_hip")  # after the root's position
    assert_allclose(motion[0, k:k + 3], values, atol=1e-9)
    bvh = read_bvh(write_bvh(tmp_path / "o.bvh", rots, np.zeros((1, 3)), 25.0,
                             rotation_order=order))
    assert_allclose([bvh.motion[0, _column(bvh, "l_hip", f"{a}rotation")] for a in order],
                    values, atol=1e-6)


def test_bvh_gimbal_lock_is_exact_and_silent(tmp_path):
    rots = _identity(2)
    rots[:, JOINT_INDEX["l_shoulder"]] = _elementary("Z", 20) @ _elementary("X", 90) @ \
        _elementary("Y", 35)
    rots[1, JOINT_INDEX["vl5"]] = _elementary("X", -90) @ _elementary("Y", 10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bvh = read_bvh(write_bvh(tmp_path / "g.bvh", rots, np.zeros((2, 3)), 25.0))
    assert_allclose(_by_hanim(bvh, bvh_local_rotations(bvh)), rots, atol=1e-7)


def test_bvh_angles_are_unwrapped_over_time(tmp_path):
    # The root turns two full turns about +Y in 5-degree steps.
    frames = 145
    rots = _identity(frames)
    rots[:, 0] = Rotation.from_euler("y", np.arange(frames)[:, None] * 5.0, degrees=True).as_matrix()
    path = np.zeros((frames, 3))
    bvh = read_bvh(write_bvh(tmp_path / "spin.bvh", rots, path, 25.0))
    y = bvh.motion[:, _column(bvh, "HumanoidRoot", "Yrotation")]
    assert np.abs(np.diff(bvh.motion, axis=0)).max() < 10.0
    assert y[-1] == pytest.approx(720.0, abs=1e-6)
    pos, _ = bvh_forward_kinematics(bvh)
    assert_allclose(_by_hanim(bvh, pos) / 100, forward_kinematics(rots, path)[0], atol=1e-6)


def test_bvh_from_baps(tmp_path):
    rng = np.random.default_rng(11)
    values = np.zeros((6, 296))
    ids = np.array(SKELETON_BAP_IDS) - 1
    values[:, ids] = rng.uniform(-1.0, 1.0, size=(6, ids.size))  # radians, metres
    centres = DEFAULT_CENTRES * 0.93
    bvh = read_bvh(write_bvh_from_baps(tmp_path / "b.bvh", values, 50.0, centres=centres))
    rots, trans = baps_to_pose_batch(values)
    pos, _ = bvh_forward_kinematics(bvh)
    assert_allclose(_by_hanim(bvh, pos) / 100, forward_kinematics(rots, trans, centres)[0],
                    atol=1e-6)
    assert bvh.frame_time == pytest.approx(0.02)


def test_bvh_zero_frames(tmp_path):
    bvh = read_bvh(write_bvh(tmp_path / "z.bvh", np.zeros((0, J, 3, 3)), np.zeros((0, 3)), 25))
    assert bvh.num_frames == 0 and bvh.num_joints == J


# --------------------------------------------------------------------------------------------
# BVH through an independent parser (PyPI "bvh")


def test_bvh_loads_in_independent_parser(tmp_path):
    bvh_mod = pytest.importorskip("bvh")
    rots, path = _random_motion(seed=5, frames=7)
    rots[3, JOINT_INDEX["l_elbow"]] = _elementary("X", 90)
    out = write_bvh(tmp_path / "ind.bvh", rots, path, 24.0)
    mocap = bvh_mod.Bvh(out.read_text())

    names = mocap.get_joints_names()
    assert names[0] == "HumanoidRoot" and sorted(names) == sorted(JOINT_NAMES)
    assert mocap.nframes == 7 and len(mocap.frames) == 7
    assert mocap.frame_time == pytest.approx(1 / 24.0)
    assert mocap.joint_channels("HumanoidRoot") == [
        "Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    for n in JOINT_NAMES[1:]:
        assert mocap.joint_channels(n) == ["Zrotation", "Xrotation", "Yrotation"]
        assert mocap.joint_parent(n).name == JOINT_NAMES[PARENTS[JOINT_INDEX[n]]]
        assert len(mocap.frames[0]) == 6 + 3 * (J - 1)
    assert mocap.frame_joint_channel(3, "l_elbow", "Xrotation") == pytest.approx(90.0)
    assert mocap.frame_joint_channel(3, "l_elbow", "Zrotation") == pytest.approx(0.0, abs=1e-6)
    assert mocap.frame_joint_channel(2, "HumanoidRoot", "Yposition") == pytest.approx(
        (DEFAULT_CENTRES[0, 1] + path[2, 1]) * 100, abs=1e-5)

    # Forward kinematics from the independent parse, composed by hand in channel order.
    for t in range(7):
        pos = {}
        glob = {}
        for n in names:
            chans = mocap.joint_channels(n)
            vals = mocap.frame_joint_channels(t, n, chans)
            R = np.eye(3)
            for c, v in zip(chans, vals):
                if c.endswith("rotation"):
                    R = R @ _elementary(c[0], v)
            offset = np.array(mocap.joint_offset(n))
            parent = mocap.joint_parent(n)
            if parent is None:
                glob[n] = R
                pos[n] = offset + np.array(vals[:3])
            else:
                glob[n] = glob[parent.name] @ R
                pos[n] = pos[parent.name] + glob[parent.name] @ offset
        want, _ = forward_kinematics(rots[t], path[t])
        assert_allclose(np.array([pos[n] for n in JOINT_NAMES]) / 100, want, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Points: CSV and TRC


def _points(seed: int = 2, frames: int = 9, n: int = 4) -> tuple[np.ndarray, list[str]]:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2.0, 2.0, size=(frames, n, 3))
    pts[1 % frames, n // 2] = np.nan  # a whole point missing
    pts[4 % frames, 0, 1] = np.nan  # one coordinate missing
    pts[6 % frames, n - 1] = np.nan  # the last point missing (end of the row)
    return pts, [f"p{k}_mark" for k in range(n)]


def test_csv_round_trip_with_nan(tmp_path):
    pts, names = _points()
    out = write_points_csv(tmp_path / "p.csv", pts, names, 30.0)
    lines = out.read_text().splitlines()
    assert lines[0] == "frame,time," + ",".join(f"{n}_{a}" for n in names for a in "xyz")
    assert lines[2].split(",")[:2] == ["1", f"{1 / 30:.10g}"]
    assert lines[2].split(",")[2 + 6:2 + 9] == ["", "", ""]
    back = read_points_csv(out)
    assert back.names == tuple(names)
    assert_array_equal(np.isnan(back.points), np.isnan(pts))
    assert_allclose(back.points, pts, atol=5e-7, equal_nan=True)
    assert_array_equal(back.frames, np.arange(9))
    assert_allclose(back.times, np.arange(9) / 30.0, atol=1e-9)
    assert back.fps == pytest.approx(30.0, rel=1e-8)
    assert back.units == "m"


def test_csv_fps_with_one_frame(tmp_path):
    out = write_points_csv(tmp_path / "one.csv", np.zeros((1, 1, 3)), ["a"], 25)
    assert math.isnan(read_points_csv(out).fps)
    assert read_points_csv(out, fps=25).fps == 25.0


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_trc_round_trip_with_nan(tmp_path, units):
    pts, names = _points(seed=len(units))
    out = write_trc(tmp_path / "p.trc", pts, names, 60.0, units=units)
    back = read_trc(out)
    assert back.names == tuple(names) and back.units == units and back.fps == 60.0
    assert_array_equal(np.isnan(back.points), np.isnan(pts))
    assert_allclose(back.points, pts, atol=1e-7, equal_nan=True)
    assert_array_equal(back.frames, np.arange(1, 10))
    assert_allclose(back.times, np.arange(9) / 60.0, atol=1e-9)


def test_trc_header_fields_and_layout(tmp_path):
    pts, _ = _points(frames=3, n=2)
    pts[:] = [[[0.1, 0.2, 0.3], [1.0, -1.0, 0.5]]] * 3
    pts[1, 1] = np.nan
    out = write_trc(tmp_path / "walk.trc", pts, ["A", "B"], 30.0)
    lines = out.read_text().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\twalk.trc"
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
                                    "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["30", "30", "3", "2", "mm", "30", "1", "3"]
    assert lines[3] == "Frame#\tTime\tA\t\t\tB\t\t"
    assert lines[4] == "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t"
    assert lines[5] == ""
    assert lines[6] == "1\t0\t100.0000\t200.0000\t300.0000\t1000.0000\t-1000.0000\t500.0000\t"
    # A missing last marker keeps the row's 2 + 3N cells (each cell ends with a tab).
    assert lines[7] == f"2\t{1 / 30:.10g}\t100.0000\t200.0000\t300.0000\t\t\t\t"
    assert lines[8].startswith("3\t") and lines[9] == "" and len(lines) == 10


def test_read_foreign_trc_crlf_nan_and_spaces(tmp_path):
    text = ("PathFileType  4\t(X/Y/Z)\tsubject01_walk1.trc\r\n"
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
            "OrigDataStartFrame\tOrigNumFrames\r\n"
            "60.00\t60.00\t2\t2\tm\t60.00\t1\t2\r\n"
            "Frame#\tTime\tR.ASIS\t\t\tL.ASIS\t\t\t\r\n"
            "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\r\n"
            "\r\n"
            "1\t0.000\t1.0\t2.0\t3.0\tNaN\tNaN\tNaN\r\n"
            "2 0.0167 1.5 2.5 3.5 4 5 6\r\n")
    path = tmp_path / "foreign.trc"
    path.write_bytes(text.encode())
    back = read_trc(path)
    assert back.names == ("R.ASIS", "L.ASIS") and back.fps == 60.0
    assert_allclose(back.points, [[[1, 2, 3], [np.nan] * 3], [[1.5, 2.5, 3.5], [4, 5, 6]]],
                    equal_nan=True)


# --------------------------------------------------------------------------------------------
# Bad input


def _good():
    pts, names = _points(frames=3, n=2)
    return pts, names


BAD_WRITES = {
    "bvh rotations shape": lambda p: write_bvh(p, np.zeros((3, J - 1, 3, 3)), np.zeros((3, 3)), 25),
    "bvh frames mismatched": lambda p: write_bvh(p, _identity(3), np.zeros((2, 3)), 25),
    "bvh not a rotation": lambda p: write_bvh(p, _identity(2) * 2, np.zeros((2, 3)), 25),
    "bvh reflection": lambda p: write_bvh(p, -_identity(1), np.zeros((1, 3)), 25),
    "bvh nan translation": lambda p: write_bvh(p, _identity(1), np.full((1, 3), np.nan), 25),
    "bvh fps nan": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), float("nan")),
    "bvh fps zero": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), 0),
    "bvh fps text": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), "fast"),
    "bvh units": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), 25, units="inch"),
    "bvh order": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), 25, rotation_order="XXY"),
    "bvh centres": lambda p: write_bvh(p, _identity(1), np.zeros((1, 3)), 25,
                                       centres=np.zeros((3, 3))),
    "baps shape": lambda p: write_bvh_from_baps(p, np.zeros((2, 295)), 25),
    "baps inf": lambda p: write_bvh_from_baps(p, np.full((2, 296), np.inf), 25),
    "csv names count": lambda p: write_points_csv(p, _good()[0], ["a"], 25),
    "csv duplicate names": lambda p: write_points_csv(p, _good()[0], ["a", "a"], 25),
    "csv name with space": lambda p: write_points_csv(p, _good()[0], ["a b", "c"], 25),
    "csv name with comma": lambda p: write_points_csv(p, _good()[0], ["a,b", "c"], 25),
    "csv empty name": lambda p: write_points_csv(p, _good()[0], ["", "c"], 25),
    "csv points shape": lambda p: write_points_csv(p, np.zeros((3, 2, 2)), ["a", "b"], 25),
    "csv inf": lambda p: write_points_csv(p, np.full((3, 2, 3), np.inf), ["a", "b"], 25),
    "csv fps inf": lambda p: write_points_csv(p, _good()[0], _good()[1], float("inf")),
    "trc units": lambda p: write_trc(p, _good()[0], _good()[1], 25, units="ft"),
    "trc names count": lambda p: write_trc(p, _good()[0], ["a", "b", "c"], 25),
    "trc duplicate names": lambda p: write_trc(p, _good()[0], ["a", "a"], 25),
    "trc fps negative": lambda p: write_trc(p, _good()[0], _good()[1], -30),
    "trc names a string": lambda p: write_trc(p, _good()[0], "ab", 25),
}


@pytest.mark.parametrize("case", sorted(BAD_WRITES))
def test_bad_write_arguments_raise_one_line_input_error_naming_the_file(tmp_path, case):
    target = tmp_path / "out.file"
    target.write_text("old")
    with pytest.raises(InputError) as info:
        BAD_WRITES[case](target)
    msg = str(info.value)
    assert msg.startswith(str(target)) and "\n" not in msg
    assert target.read_text() == "old"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.file"]  # no temporary left


def test_unwritable_path_raises_input_error(tmp_path):
    target = tmp_path / "missing" / "x.trc"
    with pytest.raises(InputError, match="cannot write"):
        write_trc(target, *_good(), 25)


def test_successful_write_leaves_no_temporary_and_replaces(tmp_path):
    target = tmp_path / "x.csv"
    target.write_text("old")
    write_points_csv(target, *_good(), 25)
    assert target.read_text().startswith("frame,time,")
    assert [p.name for p in tmp_path.iterdir()] == ["x.csv"]


_TRC_GOOD = ("PathFileType\t4\t(X/Y/Z)\tx.trc\n"
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
             "OrigDataStartFrame\tOrigNumFrames\n"
             "25\t25\t2\t1\tmm\t25\t1\t2\n"
             "Frame#\tTime\tA\t\t\n"
             "\t\tX1\tY1\tZ1\t\n"
             "\n"
             "1\t0\t1\t2\t3\t\n"
             "2\t0.04\t1\t2\t3\t\n")

BAD_TRC = {
    "no PathFileType": (("PathFileType", "PathType"), 1),
    "bad DataRate": (("25\t25\t2", "x\t25\t2"), 3),
    "zero DataRate": (("25\t25\t2", "0\t25\t2"), 3),
    "unknown units": (("\tmm\t", "\tyd\t"), 3),
    "missing key": (("\tUnits", "\tUnitz"), 2),
    "value count": (("\t1\t2\n", "\t1\n"), 3),
    "names count": (("Time\tA\t\t\n", "Time\tA\tB\n"), 4),
    "duplicate names": (("Time\tA\t\t\n", "Time\tA\tA\n"), 4),
    "no Frame#": (("Frame#", "Frame"), 4),
    "xyz count": (("\t\tX1\tY1\tZ1", "\t\tX1\tY1"), 5),
    "short row": (("2\t0.04\t1\t2\t3\t\n", "2\t0.04\t1\t2\n"), 8),
    "long row": (("2\t0.04\t1\t2\t3\t\n", "2\t0.04\t1\t2\t3\t4\n"), 8),
    "bad number": (("2\t0.04\t1\t2\t3", "2\t0.04\t1\tabc\t3"), 8),
    "inf value": (("2\t0.04\t1\t2\t3", "2\t0.04\t1\tinf\t3"), 8),
    "bad frame": (("2\t0.04", "2.5\t0.04"), 8),
    "frame count": (("2\t0.04\t1\t2\t3\t\n", ""), 7),
    "truncated header": ((_TRC_GOOD, "PathFileType\t4\n"), 1),
}


@pytest.mark.parametrize("case", sorted(BAD_TRC))
def test_malformed_trc_raises_input_error_with_line(tmp_path, case):
    (old, new), line = BAD_TRC[case]
    assert old in _TRC_GOOD
    path = tmp_path / "bad.trc"
    path.write_text(_TRC_GOOD.replace(old, new, 1))
    with pytest.raises(InputError) as info:
        read_trc(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}, line {line}:") and "\n" not in msg, msg


def test_good_trc_fixture_reads(tmp_path):
    path = tmp_path / "good.trc"
    path.write_text(_TRC_GOOD)
    assert_allclose(read_trc(path).points, [[[0.001, 0.002, 0.003]]] * 2)


_CSV_GOOD = "frame,time,a_x,a_y,a_z\n0,0,1,2,3\n1,0.04,1,,3\n"

BAD_CSV = {
    "header start": (("frame,time", "frame,t"), 1),
    "header triple": (("a_x,a_y,a_z", "a_x,a_y,b_z"), 1),
    "header count": (("a_x,a_y,a_z", "a_x,a_y"), 1),
    "duplicate names": (("a_x,a_y,a_z\n", "a_x,a_y,a_z,a_x,a_y,a_z\n"), 1),
    "row length": (("1,0.04,1,,3", "1,0.04,1,3"), 3),
    "bad number": (("0,0,1,2,3", "0,0,1,two,3"), 2),
    "bad frame": (("1,0.04", "one,0.04"), 3),
    "bad time": (("1,0.04", "1,"), 3),
    "inf value": (("0,0,1,2,3", "0,0,1,-inf,3"), 2),
}


@pytest.mark.parametrize("case", sorted(BAD_CSV))
def test_malformed_csv_raises_input_error_with_line(tmp_path, case):
    (old, new), line = BAD_CSV[case]
    assert old in _CSV_GOOD
    path = tmp_path / "bad.csv"
    path.write_text(_CSV_GOOD.replace(old, new, 1))
    with pytest.raises(InputError) as info:
        read_points_csv(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}, line {line}:") and "\n" not in msg, msg


def test_good_csv_fixture_reads(tmp_path):
    path = tmp_path / "good.csv"
    path.write_text(_CSV_GOOD)
    back = read_points_csv(path)
    assert_allclose(back.points, [[[1, 2, 3]], [[1, np.nan, 3]]], equal_nan=True)
    assert back.fps == pytest.approx(25.0)


@pytest.mark.parametrize("reader", [read_trc, read_points_csv])
def test_missing_and_empty_files(tmp_path, reader):
    with pytest.raises(InputError, match="not found"):
        reader(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.write_text("")
    with pytest.raises(InputError, match=r"line 1"):
        reader(empty)


def test_written_paths_are_returned(tmp_path):
    assert write_trc(str(tmp_path / "a.trc"), *_good(), 25) == Path(tmp_path / "a.trc")
