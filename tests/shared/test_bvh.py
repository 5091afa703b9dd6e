"""BVH reading, forward kinematics and retargeting onto H-Anim: known answers and real CMU clips."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from shared.bvh import (
    BvhFile,
    Motion,
    bvh_forward_kinematics,
    bvh_local_rotations,
    place_motion,
    read_bvh,
    retarget_to_hanim,
)
from shared.errors import InputError
from shared.skeleton import (
    DEFAULT_CENTRES,
    END_SITES,
    JOINT_INDEX,
    JOINT_NAMES,
    forward_kinematics,
    project_to_bap_space,
)

MOCAP = Path(os.environ.get("BAPCAST_MOCAP_DIR",
                            Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap"))
WALK = MOCAP / "02_01.bvh"
needs_walk = pytest.mark.skipif(not WALK.is_file(), reason=f"CMU clip {WALK} not present")

# A tiny file with known answers: root with positions and Z-X-Y rotations, a child with
# X-Y-Z rotations, a grandchild with one rotation channel, and an end site.
TINY = """\
HIERARCHY
ROOT root
{
\tOFFSET 1 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT a
\t{
\t\tOFFSET 0 1 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT b
\t\t{
\t\t\tOFFSET 0 0 2
\t\t\tCHANNELS 1 Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 1 0 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0
10 20 30 90 0 0 0 0 0 0
0 0 0 90 90 0 90 0 0 90
"""


def _rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _write(tmp_path: Path, text: str, name: str = "tiny.bvh") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode())
    return path


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


# --------------------------------------------------------------------------------------------
# Parsing and FK on the tiny file


def test_tiny_file_structure(tmp_path):
    bvh = read_bvh(_write(tmp_path, TINY))
    assert bvh.joint_names == ("root", "a", "b")
    assert_array_equal(bvh.parents, [-1, 0, 1])
    assert_array_equal(bvh.offsets, [[1, 0, 0], [0, 1, 0], [0, 0, 2]])
    assert bvh.channels[0] == ("Xposition", "Yposition", "Zposition",
                               "Zrotation", "Xrotation", "Yrotation")
    assert bvh.channels[2] == ("Yrotation",)
    assert_array_equal(bvh.channel_starts, [0, 6, 9])
    assert_array_equal(bvh.end_parents, [2])
    assert_array_equal(bvh.end_offsets, [[1, 0, 0]])
    assert bvh.num_frames == 3 and bvh.num_channels == 10
    assert bvh.frame_time == pytest.approx(0.04) and bvh.fps == pytest.approx(25.0)


def test_tiny_file_forward_kinematics_by_hand(tmp_path):
    pos, glob = bvh_forward_kinematics(read_bvh(_write(tmp_path, TINY)))
    # Frame 0, rest pose: offsets add up, frames parallel to the world.
    assert_allclose(pos[0], [[1, 0, 0], [1, 1, 0], [1, 1, 2]], atol=1e-12)
    assert_allclose(glob[0], np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    # Frame 1: root moved by (10, 20, 30) on top of its offset, turned 90 deg about Z:
    # a = root + Rz(90) (0, 1, 0) = root + (-1, 0, 0); b = a + Rz(90) (0, 0, 2).
    assert_allclose(pos[1], [[11, 20, 30], [10, 20, 30], [10, 20, 32]], atol=1e-12)
    # Frame 2: root Z=90 then X=90, intrinsic: R = Rz Rx, so a = root + Rz Rx (0, 1, 0)
    # = root + (0, 0, 1) (the other order, Rx Rz, would give root + (-1, 0, 0)).
    # a turns X=90: G_a = Rz Rx Rx, b = a + G_a (0, 0, 2) = a + (0, 0, -2).
    assert_allclose(pos[2], [[1, 0, 0], [1, 0, 1], [1, 0, -1]], atol=1e-12)
    assert_allclose(glob[2, 0], _rz(90) @ _rx(90), atol=1e-12)
    assert_allclose(glob[2, 2], _rz(90) @ _rx(180) @ _ry(90), atol=1e-12)
    # The end site's direction, G_b (1, 0, 0), is +Z.
    assert_allclose(glob[2, 2] @ [1, 0, 0], [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_rotation_channels_compose_in_listed_order_intrinsically(tmp_path, order):
    chans = " ".join(f"{ax}rotation" for ax in order)
    text = (f"HIERARCHY\nROOT r\n{{\nOFFSET 0 0 0\nCHANNELS 3 {chans}\n"
            "End Site\n{\nOFFSET 0 1 0\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.01\n"
            "30 -50 70\n")
    rot = bvh_local_rotations(read_bvh(_write(tmp_path, text)))[0, 0]
    basic = {"X": _rx, "Y": _ry, "Z": _rz}
    expected = basic[order[0]](30) @ basic[order[1]](-50) @ basic[order[2]](70)
    assert_allclose(rot, expected, atol=1e-12)


def test_position_channels_may_come_in_any_order(tmp_path):
    rng = np.random.default_rng(0)
    values = rng.uniform(-40, 40, size=(4, 10))
    rows = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in values)
    base = read_bvh(_write(tmp_path, TINY.split("MOTION")[0] +
                           f"MOTION\nFrames: 4\nFrame Time: 0.04\n{rows}\n"))
    # Interleave positions among the rotations (rotation order kept), permuting the columns.
    perm = [3, 0, 4, 2, 5, 1]  # Zrot Xpos Xrot Zpos Yrot Ypos
    header = TINY.split("MOTION")[0].replace(
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        "CHANNELS 6 Zrotation Xposition Xrotation Zposition Yrotation Yposition")
    shuffled = np.concatenate([values[:, perm], values[:, 6:]], axis=1)
    rows = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in shuffled)
    other = read_bvh(_write(tmp_path, header + f"MOTION\nFrames: 4\nFrame Time: 0.04\n{rows}\n",
                            "shuffled.bvh"))
    for a, b in zip(bvh_forward_kinematics(base), bvh_forward_kinematics(other)):
        assert_allclose(a, b, atol=1e-12)


def test_keywords_and_layout_are_tolerated(tmp_path):
    # Braces on the keyword's line, upper-case keywords, spaces, blank lines, CR-only endings.
    text = ("HIERARCHY\r\rROOT   root {\r  OFFSET 1 0 0\r"
            "  CHANNELS 6 XPOSITION Yposition zposition Zrotation Xrotation Yrotation\r"
            "  JOINT a {\r OFFSET 0 1 0\r CHANNELS 3 Xrotation Yrotation Zrotation\r"
            "  JOINT b\r{\rOFFSET 0 0 2\rCHANNELS 1 Yrotation\rEnd Site\r{\rOFFSET 1 0 0\r}\r}\r}\r"
            "}\r\rMOTION\rFrames:\t3\rFrame  Time:   0.04\r" +
            "\r".join(TINY.splitlines()[-3:]) + "\r\r")
    a = read_bvh(_write(tmp_path, text))
    b = read_bvh(_write(tmp_path, TINY, "plain.bvh"))
    assert a.joint_names == b.joint_names and a.channels == b.channels
    assert_array_equal(a.offsets, b.offsets)
    assert_array_equal(a.motion, b.motion)


# --------------------------------------------------------------------------------------------
# Malformed input


def _replace_line(lines: list[str], old: str, new: str | None) -> tuple[str, int]:
    n = next(i for i, ln in enumerate(lines) if ln.strip() == old)
    out = lines[:n] + ([new] if new is not None else []) + lines[n + 1:]
    return "\n".join(out) + "\n", n + 1


MALFORMED = {
    "channel count": ("CHANNELS 3 Xrotation Yrotation Zrotation",
                      "\t\tCHANNELS 3 Xrotation Yrotation", "declares 3 channels but lists 2"),
    "values per frame": ("10 20 30 90 0 0 0 0 0 0", "10 20 30 90 0 0 0 0 0",
                         "has 9 values, expected 10"),
    "bad number": ("10 20 30 90 0 0 0 0 0 0", "10 20 30 90 0 zero 0 0 0 0", "'zero'"),
    "non-finite": ("10 20 30 90 0 0 0 0 0 0", "10 20 30 90 0 nan 0 0 0 0", "'nan'"),
    "bad offset": ("OFFSET 0 0 2", "\t\t\tOFFSET 0 x 2", "OFFSET coordinate"),
    "unknown keyword": ("JOINT b", "\t\tJIONT b", "'JIONT'"),
    "frame time": ("Frame Time: 0.04", "Frame Time: fast", "Frame Time"),
    "frames": ("Frames: 3", "Frames: three", "Frames"),
    "missing frames line": ("Frames: 3", None, "Frames"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_raise_input_error_naming_file_and_line(tmp_path, case):
    old, new, what = MALFORMED[case]
    text, line = _replace_line(TINY.splitlines(), old, new)
    path = _write(tmp_path, text, "broken.bvh")
    with pytest.raises(InputError) as info:
        read_bvh(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    assert what in message
    if new is not None:
        assert f"line {line}:" in message


def test_wrong_line_is_named_for_a_short_frame(tmp_path):
    lines = TINY.splitlines()
    lines[-1] = lines[-1].rsplit(" ", 1)[0]  # last frame loses a value: line 26
    path = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"tiny\.bvh, line 26: frame 2 has 9 values"):
        read_bvh(path)


def test_truncated_motion_names_the_declared_frame_count(tmp_path):
    lines = TINY.splitlines()[:-1]  # two frames of three
    path = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"line 25: Frames declares 3 frames, the file holds 2 "
                                         r"\(truncated file\?\)"):
        read_bvh(path)


def test_extra_frames_are_an_error(tmp_path):
    path = _write(tmp_path, TINY + "0 0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"line 27: Frames declares 3 frames, the file holds 4"):
        read_bvh(path)


@pytest.mark.parametrize("cut", [1, 5, 12, 20])
def test_truncated_hierarchy_raises_input_error(tmp_path, cut):
    path = _write(tmp_path, "\n".join(TINY.splitlines()[:cut]))
    with pytest.raises(InputError, match=r"tiny\.bvh, line \d+: .*truncated file"):
        read_bvh(path)


def test_unclosed_joint_before_motion(tmp_path):
    text, _ = _replace_line(TINY.splitlines(), "}", None)  # drop the end site's closing brace
    with pytest.raises(InputError, match=r"line \d+: unexpected end of file"):
        read_bvh(_write(tmp_path, text))


def test_missing_file_raises_input_error(tmp_path):
    path = tmp_path / "nowhere.bvh"
    with pytest.raises(InputError, match=r"nowhere\.bvh: cannot read BVH file"):
        read_bvh(path)


def test_input_error_is_a_value_error(tmp_path):
    with pytest.raises(ValueError):
        read_bvh(tmp_path / "nowhere.bvh")


# --------------------------------------------------------------------------------------------
# The CMU walk


@pytest.fixture(scope="module")
def walk() -> BvhFile:
    return read_bvh(WALK)


@pytest.fixture(scope="module")
def walk_fk(walk):
    return bvh_forward_kinematics(walk)


@pytest.fixture(scope="module")
def motion120(walk) -> Motion:
    return retarget_to_hanim(walk, fps=120.0)


@pytest.fixture(scope="module")
def motion25(walk) -> Motion:
    return retarget_to_hanim(walk)


@needs_walk
def test_cmu_walk_header(walk):
    text = WALK.read_bytes().decode()
    frames = int(re.search(r"Frames:\s*(\d+)", text).group(1))
    assert frames == 344
    assert walk.num_frames == frames
    assert walk.num_joints == 31 and walk.num_channels == 96
    assert len(walk.end_parents) == 7
    assert walk.frame_time == pytest.approx(0.0083333)
    assert walk.joint_names[:3] == ("Hips", "LHipJoint", "LeftUpLeg")
    assert walk.channels[0] == ("Xposition", "Yposition", "Zposition",
                                "Zrotation", "Yrotation", "Xrotation")
    assert all(c == ("Zrotation", "Yrotation", "Xrotation") for c in walk.channels[1:])
    assert_allclose(walk.motion[0, :3], [10.4194, 16.7048, -30.1003])
    assert walk.motion[0, 9] == -21.0  # the T-pose's LeftUpLeg Z
    assert walk.offsets[walk.index("LeftUpLeg"), 0] > 0  # CMU "Left" lies on +X


@needs_walk
def test_cmu_walk_line_endings_do_not_matter(tmp_path, walk):
    raw = WALK.read_bytes()
    assert b"\r\n" in raw and re.search(rb"[^\r]\n", raw)  # the original mixes CRLF and LF
    lf = raw.replace(b"\r\n", b"\n")
    lines = lf.split(b"\n")
    mixed = b"".join(ln + (b"\r\n", b"\n", b"\r")[i % 3] for i, ln in enumerate(lines))
    variants = {"lf": lf, "crlf": lf.replace(b"\n", b"\r\n"), "cr": lf.replace(b"\n", b"\r"),
                "mixed": mixed, "spaces": lf.replace(b"\t", b"  ").replace(b"\n", b" \n\n")}
    for name, data in variants.items():
        path = tmp_path / f"{name}.bvh"
        path.write_bytes(data)
        other = read_bvh(path)
        assert other.joint_names == walk.joint_names, name
        assert other.channels == walk.channels, name
        assert_array_equal(other.parents, walk.parents)
        assert_array_equal(other.offsets, walk.offsets)
        assert_array_equal(other.end_offsets, walk.end_offsets)
        assert other.frame_time == walk.frame_time
        assert_array_equal(other.motion, walk.motion)


@needs_walk
def test_cmu_walk_forward_kinematics_is_plausible(walk, walk_fk):
    pos, glob = walk_fk
    assert pos.shape == (344, 31, 3) and glob.shape == (344, 31, 3, 3)
    assert_allclose(np.swapaxes(glob, -1, -2) @ glob, np.broadcast_to(np.eye(3), glob.shape),
                    atol=1e-12)
    assert_allclose(pos[:, 0], walk.motion[:, :3], atol=1e-12)  # Hips offset is zero
    # Bone lengths are kept: |LeftLeg - LeftUpLeg| is the LeftLeg offset's length.
    i, j = walk.index("LeftUpLeg"), walk.index("LeftLeg")
    assert_allclose(np.linalg.norm(pos[:, j] - pos[:, i], axis=-1),
                    np.linalg.norm(walk.offsets[j]), rtol=1e-12)
    # The toes touch the floor (y = 0) and the walk goes along +Z.
    assert np.min(pos[1:, walk.index("LeftToeBase"), 1]) < 1.0
    assert pos[-1, 0, 2] - pos[1, 0, 2] > 30.0


# --------------------------------------------------------------------------------------------
# Retargeting


def _hanim_points(motion: Motion) -> dict[str, np.ndarray]:
    pos, glob = forward_kinematics(motion.local_rotations, motion.root_translation)
    points = {name: pos[:, j] for name, j in JOINT_INDEX.items()}
    for name, (joint, point) in END_SITES.items():
        j = JOINT_INDEX[joint]
        points[name] = pos[:, j] + np.einsum("fab,b->fa", glob[:, j],
                                             np.asarray(point) - DEFAULT_CENTRES[j])
    return points


def _cmu_points(walk: BvhFile, walk_fk, frames: slice | np.ndarray) -> dict[str, np.ndarray]:
    pos, glob = walk_fk
    points = {name: pos[frames, j] for j, name in enumerate(walk.joint_names)}
    for e, j in enumerate(walk.end_parents):
        points[walk.joint_names[j] + "/End"] = pos[frames, j] + np.einsum(
            "fab,b->fa", glob[frames, j], walk.end_offsets[e])
    return points


# (H-Anim start, end), (CMU start, end), mean and max angle tolerance in degrees. Thighs and
# upper arms are exact; the BAP projection drops knee, elbow and ankle abduction, which costs
# the shank, forearm and foot a fraction of a degree once the hinges are aligned.
BONES = {
    "l_thigh": (("l_hip", "l_knee"), ("LeftUpLeg", "LeftLeg"), 0.05, 0.1),
    "r_thigh": (("r_hip", "r_knee"), ("RightUpLeg", "RightLeg"), 0.05, 0.1),
    "l_shank": (("l_knee", "l_ankle"), ("LeftLeg", "LeftFoot"), 1.0, 2.0),
    "r_shank": (("r_knee", "r_ankle"), ("RightLeg", "RightFoot"), 1.0, 2.0),
    "l_foot": (("l_ankle", "l_toe"), ("LeftFoot", "LeftToeBase/End"), 1.5, 4.0),
    "r_foot": (("r_ankle", "r_toe"), ("RightFoot", "RightToeBase/End"), 1.5, 4.0),
    "l_upper_arm": (("l_shoulder", "l_elbow"), ("LeftArm", "LeftForeArm"), 0.05, 0.1),
    "r_upper_arm": (("r_shoulder", "r_elbow"), ("RightArm", "RightForeArm"), 0.05, 0.1),
    "l_forearm": (("l_elbow", "l_wrist"), ("LeftForeArm", "LeftHand"), 1.0, 2.0),
    "r_forearm": (("r_elbow", "r_wrist"), ("RightForeArm", "RightHand"), 1.0, 2.0),
    "l_hand": (("l_wrist", "l_hand_tip"), ("LeftHand", "LeftHandIndex1"), 1.0, 2.0),
    "r_hand": (("r_wrist", "r_hand_tip"), ("RightHand", "RightHandIndex1"), 1.0, 2.0),
    "spine": (("vl5", "vt1"), ("LowerBack", "Spine1"), 0.05, 0.1),
    "head": (("skullbase", "head_top"), ("Head", "Head/End"), 0.05, 0.1),
}


@needs_walk
@pytest.mark.parametrize("bone", sorted(BONES))
def test_retargeted_bone_directions_follow_cmu(walk, walk_fk, motion120, bone):
    (h0, h1), (c0, c1), mean_tol, max_tol = BONES[bone]
    hanim = _hanim_points(motion120)
    cmu = _cmu_points(walk, walk_fk, slice(1, None))  # T-pose dropped, 120 fps kept
    error = _angle_deg(hanim[h1] - hanim[h0], cmu[c1] - cmu[c0])
    assert error.mean() < mean_tol and error.max() < max_tol, (error.mean(), error.max())


@needs_walk
def test_retargeted_left_is_cmu_left_and_hips_coincide(walk, walk_fk, motion120):
    hanim = _hanim_points(motion120)
    cmu = _cmu_points(walk, walk_fk, slice(1, None))
    rest = walk.rest_positions()
    leg = np.mean([np.linalg.norm(DEFAULT_CENTRES[JOINT_INDEX[s + "knee"]] -
                                  DEFAULT_CENTRES[JOINT_INDEX[s + "hip"]]) +
                   np.linalg.norm(DEFAULT_CENTRES[JOINT_INDEX[s + "ankle"]] -
                                  DEFAULT_CENTRES[JOINT_INDEX[s + "knee"]]) for s in ("l_", "r_")])
    cmu_leg = np.mean([np.linalg.norm(rest[walk.index(s + "Leg")] - rest[walk.index(s + "UpLeg")])
                       + np.linalg.norm(rest[walk.index(s + "Foot")] - rest[walk.index(s + "Leg")])
                       for s in ("Left", "Right")])
    scale = leg / cmu_leg
    assert 0.05 < scale < 0.065  # about the CMU unit, 0.0564 m
    for h, c in (("l_hip", "LeftUpLeg"), ("r_hip", "RightUpLeg")):
        assert np.max(np.linalg.norm(hanim[h] - scale * cmu[c], axis=-1)) < 0.03


@needs_walk
def test_retargeted_motion_is_expressible_in_baps(motion25):
    for t in range(0, motion25.num_frames, 7):
        pose = motion25.local_rotations[t]
        assert_allclose(project_to_bap_space(pose, motion25.root_translation[t]), pose,
                        atol=1e-9)
    rots = motion25.local_rotations
    assert_allclose(np.swapaxes(rots, -1, -2) @ rots, np.broadcast_to(np.eye(3), rots.shape),
                    atol=1e-12)


@needs_walk
def test_resampling_to_25_fps(walk, motion25, motion120):
    expected = math.floor((walk.num_frames - 2) * walk.frame_time * 25.0) + 1
    assert expected == 72
    assert motion25.num_frames == expected and motion25.fps == 25.0
    assert motion25.local_rotations.shape == (72, len(JOINT_NAMES), 3, 3)
    assert motion25.root_translation.shape == (72, 3)
    assert motion120.num_frames == walk.num_frames - 1
    assert motion25.source == str(WALK)
    # Every 5th frame at 25 fps falls on every 24th source frame: same pose.
    a = _hanim_points(motion25)
    b = _hanim_points(motion120)
    for name in ("l_ankle", "r_wrist", "skullbase", "HumanoidRoot"):
        assert_allclose(a[name][::5], b[name][::24][: len(a[name][::5])], atol=2e-3)


@needs_walk
def test_the_walk_is_a_walk(motion25):
    points = _hanim_points(motion25)
    root = points["HumanoidRoot"]
    horizontal = np.linalg.norm((root[-1] - root[0])[[0, 2]])
    assert horizontal > 1.0  # 02_01 covers about 3.4 m
    speed = horizontal / motion25.duration
    assert 0.8 < speed < 1.6  # SOURCES.md: 1.18 m/s
    assert np.all((root[:, 1] > 0.65) & (root[:, 1] < 0.95))
    feet = np.stack([points[n][:, 1] for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")], axis=1)
    lowest = feet.min(axis=1)  # one foot is always on the floor in a walk
    assert np.all((lowest > -0.05) & (lowest < 0.08)), (lowest.min(), lowest.max())
    assert feet.max() < 0.35  # and no foot goes higher than a step lifts it
    ankles = feet[:, :2]
    assert 0.02 < ankles.min() < 0.10


def test_retarget_rejects_bad_arguments(tmp_path):
    bvh = read_bvh(_write(tmp_path, TINY))
    with pytest.raises(ValueError, match="fps"):
        retarget_to_hanim(bvh, fps=0.0)
    with pytest.raises(ValueError, match="centres"):
        retarget_to_hanim(bvh, centres=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="scale"):
        retarget_to_hanim(bvh, scale=-1.0)
    with pytest.raises(InputError, match="tiny.bvh: the skeleton has no joint"):  # not CMU
        retarget_to_hanim(bvh)


# --------------------------------------------------------------------------------------------
# Placing


@needs_walk
def test_place_motion_centres_the_walk_along_x(motion25):
    placed = place_motion(motion25)
    root = DEFAULT_CENTRES[0] + placed.root_translation
    assert_allclose(0.5 * (root[0] + root[-1])[[0, 2]], [0.0, 0.0], atol=1e-12)
    delta = root[-1] - root[0]
    assert delta[0] > 3.0 and abs(delta[2]) < 1e-9
    assert_allclose(root[:, 1], DEFAULT_CENTRES[0, 1] + motion25.root_translation[:, 1],
                    atol=1e-12)
    # A rigid turn and shift: distances between joints unchanged, only the root rotation moves.
    before = _hanim_points(motion25)
    after = _hanim_points(placed)
    d0 = before["l_ankle"] - before["r_wrist"]
    d1 = after["l_ankle"] - after["r_wrist"]
    assert_allclose(np.linalg.norm(d0, axis=-1), np.linalg.norm(d1, axis=-1), atol=1e-12)
    assert_allclose(placed.local_rotations[:, 1:], motion25.local_rotations[:, 1:])
    # The walker faces along the path, +X: the body's front (+Z at rest) turns onto +X.
    front = placed.local_rotations[:, 0] @ np.array([0.0, 0.0, 1.0])
    assert np.mean(front[:, 0]) > 0.9


@needs_walk
def test_place_motion_heading_and_centre(motion25):
    placed = place_motion(motion25, centre=(1.0, -2.0), heading=math.pi / 2)
    root = DEFAULT_CENTRES[0] + placed.root_translation
    assert_allclose(0.5 * (root[0] + root[-1])[[0, 2]], [1.0, -2.0], atol=1e-12)
    delta = root[-1] - root[0]
    assert delta[2] < -3.0 and abs(delta[0]) < 1e-9  # heading pi/2 runs along -Z
    with pytest.raises(ValueError, match="centre"):
        place_motion(motion25, centre=(0.0,))
    with pytest.raises(ValueError, match="heading"):
        place_motion(motion25, heading=math.nan)
