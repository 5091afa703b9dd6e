"""BVH motion capture files: reading, forward kinematics and retargeting onto the H-Anim skeleton.

A BVH file has two sections. ``HIERARCHY`` defines the skeleton: ``ROOT`` and ``JOINT`` blocks
with an ``OFFSET`` (the joint's position relative to its parent in the rest pose, file units) and
``CHANNELS`` (any of ``Xposition Yposition Zposition Xrotation Yrotation Zrotation`` in any
order), and ``End Site`` blocks that only carry an ``OFFSET``. ``MOTION`` gives ``Frames:``,
``Frame Time:`` (seconds) and one line of channel values per frame, in the order the channels
were declared (depth first). Rotations are in degrees.

Conventions (Biovision's, as every common reader uses them):

- A joint's local transform is ``T(offset + p) . R`` where ``p`` collects its position channels
  (zero where absent) and ``R`` composes its rotation channels in the listed order, intrinsically:
  ``Zrotation Xrotation Yrotation`` means ``R = Rz(z) @ Rx(x) @ Ry(y)``.
- In the rest pose (all channels zero) every joint frame is parallel to the world frame, the
  same convention as :mod:`shared.skeleton`.

The CMU clips (cgspeed's MotionBuilder-friendly release) are Y-up, face +Z in their T-pose and
name the subject's own left ``Left``; the subject's left is then +X, so their axes are H-Anim's
(+X left, +Y up, +Z front). Their unit is the CMU unit (about 0.0564 m), 120 frames a second,
frame 0 a synthetic T-pose.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from shared.errors import InputError
from shared.skeleton import (
    DEFAULT_CENTRES,
    END_SITES,
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    forward_kinematics,
    project_to_bap_space,
)

logger = logging.getLogger(__name__)

POSITION_CHANNELS: tuple[str, ...] = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS: tuple[str, ...] = ("Xrotation", "Yrotation", "Zrotation")
_CHANNEL_NAMES = {c.lower(): c for c in POSITION_CHANNELS + ROTATION_CHANNELS}
END_SITE_SUFFIX = "/End Site"  # names the end site of a joint in a point reference, as "Head/End Site"


# --------------------------------------------------------------------------------------------
# The file model


@dataclass(frozen=True, eq=False)
class BvhFile:
    """One BVH file: the skeleton and its motion, in file units.

    Attributes
    ----------
    path : str
        Where it was read from (or a label).
    joint_names : tuple of str, length Jb
        Joints in file order (depth first); every parent precedes its children.
    parents : ndarray of shape (Jb,), int
        Index of each joint's parent, -1 for a root.
    offsets : ndarray of shape (Jb, 3)
        Each joint's rest position relative to its parent (a root's: relative to the origin).
    channels : tuple of tuple of str, length Jb
        Each joint's channels in file order, e.g. ``("Zrotation", "Yrotation", "Xrotation")``.
    end_parents : ndarray of shape (E,), int
        The joint each ``End Site`` belongs to.
    end_offsets : ndarray of shape (E, 3)
        Each end site's offset from its joint.
    frame_time : float
        Seconds per frame.
    motion : ndarray of shape (F, C)
        Channel values per frame, ``C = sum(len(c) for c in channels)``; rotations in degrees.
    """

    path: str
    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_parents: np.ndarray
    end_offsets: np.ndarray
    frame_time: float
    motion: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        parents = np.asarray(self.parents, dtype=int).reshape(-1)
        offsets = np.asarray(self.offsets, dtype=float)
        end_parents = np.asarray(self.end_parents, dtype=int).reshape(-1)
        end_offsets = np.asarray(self.end_offsets, dtype=float).reshape(-1, 3)
        motion = np.asarray(self.motion, dtype=float)
        if parents.shape != (n,) or np.any(parents >= np.arange(n)) or np.any(parents < -1):
            raise ValueError("parents must have one entry per joint, each -1 or an earlier joint")
        if offsets.shape != (n, 3):
            raise ValueError(f"offsets must have shape ({n}, 3), got {offsets.shape}")
        if len(self.channels) != n:
            raise ValueError(f"channels must list {n} joints, got {len(self.channels)}")
        for chans in self.channels:
            if any(c not in POSITION_CHANNELS + ROTATION_CHANNELS for c in chans) or \
                    len(set(chans)) != len(chans):
                raise ValueError(f"channels holds an invalid or repeated channel: {chans}")
        if end_parents.shape[0] != end_offsets.shape[0] or \
                np.any((end_parents < 0) | (end_parents >= n)):
            raise ValueError("end_parents and end_offsets must pair each end site with a joint")
        num_channels = sum(len(c) for c in self.channels)
        if motion.ndim != 2 or motion.shape[1] != num_channels:
            raise ValueError(f"motion must have shape (F, {num_channels}), got {motion.shape}")
        if not (math.isfinite(self.frame_time) and self.frame_time > 0):
            raise ValueError(f"frame_time must be positive, got {self.frame_time}")
        for name, value in (("parents", parents), ("offsets", offsets),
                            ("end_parents", end_parents), ("end_offsets", end_offsets),
                            ("motion", motion)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "channels", tuple(tuple(c) for c in self.channels))
        object.__setattr__(self, "frame_time", float(self.frame_time))

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def channel_starts(self) -> np.ndarray:
        """Column of each joint's first channel in ``motion``, shape (Jb,)."""
        counts = np.array([len(c) for c in self.channels], dtype=int)
        return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)

    def index(self, name: str) -> int:
        """Index of a joint by name; ``KeyError`` if absent."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(name) from None

    def rest_positions(self) -> np.ndarray:
        """Joint positions in the rest pose (all channels zero), shape (Jb, 3), file units."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos


# --------------------------------------------------------------------------------------------
# Reading


class _Tokens:
    """Whitespace-separated tokens with their 1-based line numbers."""

    def __init__(self, path: str, lines: list[str], start: int, stop: int) -> None:
        self.path = path
        self.items: list[tuple[str, int]] = [
            (tok, n + 1) for n in range(start, stop) for tok in lines[n].split()]
        self.pos = 0
        self.last_line = stop

    def error(self, message: str, line: int | None = None) -> InputError:
        if line is None:
            line = self.items[self.pos][1] if self.pos < len(self.items) else self.last_line
        return InputError(f"{self.path}, line {line}: {message}")

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of file, expected {what} (truncated file?)")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(f"'{word}'")
        if tok.upper() != word.upper():
            raise self.error(f"expected '{word}', got '{tok}'", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(f"expected {what}, got '{tok}'", line) from None
        if not math.isfinite(value):
            raise self.error(f"{what} is not finite: '{tok}'", line)
        return value

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            out.append(self.items[self.pos][0])
            self.pos += 1
        return out


def _parse_hierarchy(tokens: _Tokens) -> dict:
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_parents: list[int] = []
    end_offsets: list[list[float]] = []

    def offset() -> list[float]:
        tokens.expect("OFFSET")
        return [tokens.number("an OFFSET coordinate") for _ in range(3)]

    def block(parent: int, keyword_line: int) -> None:
        name_tokens = tokens.rest_of_line(keyword_line)
        brace_on_line = bool(name_tokens) and name_tokens[-1] == "{"
        if brace_on_line:
            name_tokens = name_tokens[:-1]
        if not name_tokens:
            raise tokens.error("joint has no name", keyword_line)
        name = " ".join(name_tokens)
        if name in names:
            raise tokens.error(f"joint '{name}' is defined twice", keyword_line)
        if not brace_on_line:
            tokens.expect("{")
        j = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(offset())
        chan_line = tokens.expect("CHANNELS")
        count_tok, count_line = tokens.next("a channel count")
        if not count_tok.isdigit():
            raise tokens.error(f"expected a channel count, got '{count_tok}'", count_line)
        count = int(count_tok)
        listed: list[str] = []
        while (tok := tokens.peek()) is not None and tok.lower() in _CHANNEL_NAMES:
            listed.append(_CHANNEL_NAMES[tok.lower()])
            tokens.pos += 1
        if len(listed) != count:
            raise tokens.error(f"CHANNELS of '{name}' declares {count} channels but lists "
                               f"{len(listed)}", chan_line)
        if len(set(listed)) != len(listed):
            raise tokens.error(f"CHANNELS of '{name}' repeats a channel", chan_line)
        channels.append(tuple(listed))
        while True:
            tok, line = tokens.next(f"JOINT, End Site or '}}' closing '{name}'")
            word = tok.upper()
            if word == "JOINT":
                block(j, line)
            elif word == "END":
                tokens.expect("Site")
                tokens.expect("{")
                end_parents.append(j)
                end_offsets.append(offset())
                tokens.expect("}")
            elif word == "}":
                return
            else:
                raise tokens.error(f"expected JOINT, End Site or '}}' in '{name}', got '{tok}'",
                                   line)

    tokens.expect("HIERARCHY")
    while tokens.peek() is not None:
        tok, line = tokens.next("ROOT")
        if tok.upper() != "ROOT":
            raise tokens.error(f"expected ROOT, got '{tok}'", line)
        block(-1, line)
    if not names:
        raise tokens.error("HIERARCHY defines no joint")
    return {"joint_names": tuple(names), "parents": np.array(parents, dtype=int),
            "offsets": np.array(offsets, dtype=float), "channels": tuple(channels),
            "end_parents": np.array(end_parents, dtype=int),
            "end_offsets": np.array(end_offsets, dtype=float).reshape(-1, 3)}


def _parse_motion(path: str, lines: list[str], start: int, num_channels: int
                  ) -> tuple[float, np.ndarray]:
    """Parse from the line after ``MOTION``; ``start`` is its 0-based index."""
    n = start
    header: dict[str, tuple[str, int]] = {}
    for key in ("frames", "frame time"):
        while n < len(lines) and not lines[n].strip():
            n += 1
        if n >= len(lines):
            raise InputError(f"{path}, line {len(lines)}: unexpected end of file, expected "
                             f"'{key.title()}:' (truncated file?)")
        label, colon, value = lines[n].partition(":")
        if not colon or " ".join(label.split()).lower() != key:
            raise InputError(f"{path}, line {n + 1}: expected '{key.title()}: ...', "
                             f"got '{lines[n].strip()[:40]}'")
        header[key] = (value.strip(), n + 1)
        n += 1
    text, line = header["frames"]
    if not text.isdigit():
        raise InputError(f"{path}, line {line}: Frames must be a non-negative integer, "
                         f"got '{text}'")
    num_frames = int(text)
    text, line = header["frame time"]
    try:
        frame_time = float(text)
    except ValueError:
        raise InputError(f"{path}, line {line}: Frame Time must be a number, got '{text}'"
                         ) from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise InputError(f"{path}, line {line}: Frame Time must be positive, got '{text}'")

    rows: list[list[str]] = []
    row_lines: list[int] = []
    for m in range(n, len(lines)):
        toks = lines[m].split()
        if not toks:
            continue
        if len(toks) != num_channels:
            raise InputError(f"{path}, line {m + 1}: frame {len(rows)} has {len(toks)} values, "
                             f"expected {num_channels}")
        rows.append(toks)
        row_lines.append(m + 1)
    if len(rows) != num_frames:
        at = row_lines[-1] if rows else len(lines)
        hint = " (truncated file?)" if len(rows) < num_frames else ""
        raise InputError(f"{path}, line {at}: Frames declares {num_frames} frames, "
                         f"the file holds {len(rows)}{hint}")
    try:
        motion = np.array(rows, dtype=float).reshape(num_frames, num_channels)
    except ValueError:
        motion = None
    if motion is None or not np.all(np.isfinite(motion)):
        for toks, line in zip(rows, row_lines):
            for tok in toks:
                try:
                    ok = math.isfinite(float(tok))
                except ValueError:
                    ok = False
                if not ok:
                    raise InputError(f"{path}, line {line}: not a finite number: '{tok[:40]}'")
    return frame_time, motion


def read_bvh(path: str | os.PathLike) -> BvhFile:
    """Read a BVH file.

    Tolerates CRLF, LF and CR line endings mixed in one file, tabs, blank lines and any case of
    keywords and channel names.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    BvhFile

    Raises
    ------
    InputError
        The file is missing or unreadable, or malformed; the one-line message names the file
        and the line (bad channel counts, a wrong number of values in a frame, a truncated file).
    """
    label = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise InputError(f"{label}: cannot read BVH file: {e.strerror or e}") from None
    text = raw.decode("utf-8-sig", errors="replace")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    motion_at = next((n for n, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise InputError(f"{label}, line {len(lines)}: no MOTION section (truncated file?)")
    tokens = _Tokens(label, lines, 0, motion_at)
    try:
        skeleton = _parse_hierarchy(tokens)
    except RecursionError:
        raise tokens.error("joints nested too deeply") from None
    num_channels = sum(len(c) for c in skeleton["channels"])
    frame_time, motion = _parse_motion(label, lines, motion_at + 1, num_channels)
    bvh = BvhFile(path=label, frame_time=frame_time, motion=motion, **skeleton)
    logger.debug("read %s: %d joints, %d channels, %d frames at %.6g s", label, bvh.num_joints,
                 bvh.num_channels, bvh.num_frames, frame_time)
    return bvh


# --------------------------------------------------------------------------------------------
# Forward kinematics


def bvh_local_rotations(bvh: BvhFile) -> np.ndarray:
    """Each joint's local rotation per frame from its rotation channels, in their listed order.

    Parameters
    ----------
    bvh : BvhFile

    Returns
    -------
    ndarray of shape (F, Jb, 3, 3)
        ``Zrotation Xrotation Yrotation`` gives ``Rz @ Rx @ Ry`` (intrinsic Z, X', Y'').
    """
    num_frames = bvh.num_frames
    out = np.broadcast_to(np.eye(3), (num_frames, bvh.num_joints, 3, 3)).copy()
    for j, (chans, start) in enumerate(zip(bvh.channels, bvh.channel_starts)):
        cols = [start + k for k, c in enumerate(chans) if c in ROTATION_CHANNELS]
        if not cols or num_frames == 0:
            continue
        order = "".join(c[0] for c in chans if c in ROTATION_CHANNELS)  # upper case: intrinsic
        out[:, j] = Rotation.from_euler(order, bvh.motion[:, cols], degrees=True).as_matrix()
    return out


def bvh_forward_kinematics(bvh: BvhFile) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions and rotations of every frame.

    Parameters
    ----------
    bvh : BvhFile

    Returns
    -------
    positions : ndarray of shape (F, Jb, 3)
        File units, file axes.
    global_rotations : ndarray of shape (F, Jb, 3, 3)
        Joint frame to world; identity for every joint in the rest pose.
    """
    local = bvh_local_rotations(bvh)
    num_frames = bvh.num_frames
    translation = np.broadcast_to(bvh.offsets, (num_frames, bvh.num_joints, 3)).copy()
    for j, (chans, start) in enumerate(zip(bvh.channels, bvh.channel_starts)):
        for k, c in enumerate(chans):
            if c in POSITION_CHANNELS:
                translation[:, j, POSITION_CHANNELS.index(c)] += bvh.motion[:, start + k]
    glob = np.empty_like(local)
    pos = np.empty((num_frames, bvh.num_joints, 3))
    for j, p in enumerate(bvh.parents):
        if p < 0:
            glob[:, j] = local[:, j]
            pos[:, j] = translation[:, j]
        else:
            glob[:, j] = glob[:, p] @ local[:, j]
            pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", glob[:, p], translation[:, j])
    return pos, glob


# --------------------------------------------------------------------------------------------
# Retargeting onto the H-Anim skeleton


@dataclass(frozen=True, slots=True)
class BoneMap:
    """How one H-Anim joint follows the source skeleton.

    The H-Anim joint's world orientation is the ``source`` joint's global rotation times a
    constant rest correction that turns the H-Anim bone (from the joint's centre to
    ``hanim_end``, an H-Anim joint or ``END_SITES`` key) onto the source bone (from ``start``
    to ``end`` in the source rest pose). Without ``axis`` the correction is the smallest such
    rotation. With ``axis`` it also turns ``hanim_axis`` onto ``axis`` (a direction in the
    source's rest frame; both are taken perpendicular to their bones and as lines, the sign
    nearer the smallest rotation being used), e.g. the source's elbow hinge onto H-Anim's
    flexion axis X, so that a hinge stays a hinge: the BAPs have no knee or elbow abduction
    to absorb a misaligned one. With ``swing`` the bone is further turned, per frame, by the
    smallest rotation onto the measured ``start`` -> ``end`` direction, for an H-Anim bone that
    spans several source bones (the lumbar spine; the foot, whose H-Anim bone ends at the toe
    tip). ``start``/``end`` name source joints, or an end site as ``"Head/End Site"``; without
    them (root and pelvis) the frames are taken as aligned and the correction is identity.
    """

    hanim: str
    source: str
    start: str | None = None
    end: str | None = None
    hanim_end: str | None = None
    swing: bool = False
    axis: tuple[float, float, float] | None = None
    hanim_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)


# Hinge axes of the cgspeed CMU skeleton in its rest frames (left side; the right side mirrors,
# an axis (x, y, z) becoming (x, -y, -z)): the knee turns about a line perpendicular to the
# splayed shank, the elbow about one tilted 30 degrees from vertical (the arm lies along X).
# Fitted to the elbow and knee rotations of all five clips (one singular value, the rest 0).
_CMU_KNEE_AXIS = (0.9397, 0.3420, 0.0)
_CMU_ELBOW_AXIS = (0.0, 0.8660, -0.5)


def _mirror_axis(a: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[0], -a[1], -a[2])


def _side_maps(h: str, c: str) -> tuple[BoneMap, ...]:
    knee, elbow = _CMU_KNEE_AXIS, _CMU_ELBOW_AXIS
    if h == "r_":
        knee, elbow = _mirror_axis(knee), _mirror_axis(elbow)
    return (
        BoneMap(f"{h}hip", f"{c}UpLeg", f"{c}UpLeg", f"{c}Leg", f"{h}knee", axis=knee),
        BoneMap(f"{h}knee", f"{c}Leg", f"{c}Leg", f"{c}Foot", f"{h}ankle", axis=knee),
        BoneMap(f"{h}ankle", f"{c}Foot", f"{c}Foot", f"{c}ToeBase" + END_SITE_SUFFIX, f"{h}toe",
                axis=knee, swing=True),
        BoneMap(f"{h}shoulder", f"{c}Arm", f"{c}Arm", f"{c}ForeArm", f"{h}elbow", axis=elbow),
        BoneMap(f"{h}elbow", f"{c}ForeArm", f"{c}ForeArm", f"{c}Hand", f"{h}wrist", axis=elbow),
        BoneMap(f"{h}wrist", f"{c}FingerBase", f"{c}FingerBase", f"{c}HandIndex1", f"{h}hand_tip",
                axis=elbow),
    )


CMU_MAPPING: tuple[BoneMap, ...] = (
    BoneMap("HumanoidRoot", "Hips"),
    BoneMap("sacroiliac", "Hips"),
    # vl5..vt1 spans CMU's LowerBack and Spine: oriented by Spine, bone direction measured.
    BoneMap("vl5", "Spine", "LowerBack", "Spine1", "vt1", swing=True),
    # vt1 carries the shoulders, so it follows the upper thorax (Spine1), not the neck's bend.
    BoneMap("vt1", "Spine1", "Spine1", "Head", "skullbase"),
    BoneMap("skullbase", "Head", "Head", "Head" + END_SITE_SUFFIX, "head_top"),
    *_side_maps("l_", "Left"),
    *_side_maps("r_", "Right"),
)
"""CMU (cgspeed) joints driving each H-Anim joint of :mod:`shared.skeleton`."""


@dataclass(frozen=True, eq=False)
class Motion:
    """A motion of the H-Anim skeleton of :mod:`shared.skeleton`.

    Attributes
    ----------
    local_rotations : ndarray of shape (T, J, 3, 3)
        Each joint's rotation relative to its parent, about its centre, in rest-pose axes.
    root_translation : ndarray of shape (T, 3)
        Displacement of HumanoidRoot from its rest centre, metres, H-Anim frame.
    fps : float
        Frames per second.
    source : str
        Where the motion came from (the BVH path).
    """

    local_rotations: np.ndarray
    root_translation: np.ndarray
    fps: float
    source: str = ""

    def __post_init__(self) -> None:
        rots = np.asarray(self.local_rotations, dtype=float)
        trans = np.asarray(self.root_translation, dtype=float)
        if rots.ndim != 4 or rots.shape[1:] != (len(JOINT_NAMES), 3, 3):
            raise ValueError(f"local_rotations must have shape (T, {len(JOINT_NAMES)}, 3, 3), "
                             f"got {rots.shape}")
        if trans.shape != (rots.shape[0], 3):
            raise ValueError(f"root_translation must have shape ({rots.shape[0]}, 3), "
                             f"got {trans.shape}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        for name, value in (("local_rotations", rots), ("root_translation", trans)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return max(self.num_frames - 1, 0) / self.fps


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotations turning directions ``a`` onto ``b``, shape (..., 3, 3)."""
    a, b = np.broadcast_arrays(_unit(np.asarray(a, float)), _unit(np.asarray(b, float)))
    cross = np.cross(a, b)
    sin = np.linalg.norm(cross, axis=-1)
    cos = np.einsum("...i,...i->...", a, b)
    angle = np.arctan2(sin, cos)
    # Opposite directions: any axis perpendicular to a (through the least aligned basis vector).
    basis = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
    perp = _unit(np.cross(a, basis))
    axis = np.where((sin > 1e-12)[..., None], cross / np.where(sin > 1e-12, sin, 1.0)[..., None],
                    perp)
    rotvec = axis * angle[..., None]
    shape = rotvec.shape[:-1]
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))


def _rest_correction(bone_h: np.ndarray, bone_c: np.ndarray,
                     axis_h: tuple[float, float, float],
                     axis_c: tuple[float, float, float] | None) -> np.ndarray:
    """Constant rotation (3, 3) taking the H-Anim rest bone onto the source rest bone (and the
    H-Anim axis onto the source axis, when given); see :class:`BoneMap`."""
    smallest = _align(bone_h, bone_c)
    if axis_c is None:
        return smallest

    def frame(bone: np.ndarray, axis: np.ndarray) -> np.ndarray:
        d = _unit(bone)
        n = axis - np.dot(axis, d) * d
        if np.linalg.norm(n) < 1e-6:
            raise ValueError(f"mapping axis {tuple(axis)} is parallel to its bone")
        n = _unit(n)
        return np.stack([d, n, np.cross(d, n)], axis=-1)

    f_h = frame(bone_h, np.asarray(axis_h, dtype=float))
    n_c = np.asarray(axis_c, dtype=float)
    if np.dot(smallest @ f_h[:, 1], n_c) < 0:
        n_c = -n_c
    return frame(bone_c, n_c) @ f_h.T


def _hanim_point(name: str, centres: np.ndarray) -> np.ndarray:
    """Rest position of an H-Anim joint centre or end site (an ``END_SITES`` key; it moves with
    its joint's centre when the centres are not the default ones), shape (3,)."""
    if name in JOINT_INDEX:
        return centres[JOINT_INDEX[name]]
    if name in END_SITES:
        joint, point = END_SITES[name]
        j = JOINT_INDEX[joint]
        return centres[j] + (np.asarray(point) - DEFAULT_CENTRES[j])
    raise ValueError(f"mapping names an unknown H-Anim joint or end site: {name!r}")


def _source_points(bvh: BvhFile, name: str, pos: np.ndarray | None, glob: np.ndarray | None,
                   ) -> np.ndarray:
    """Positions of a source joint or end site, (3,) in the rest pose or (F, 3) per frame."""
    if name.endswith(END_SITE_SUFFIX):
        joint = name[: -len(END_SITE_SUFFIX)]
        j = bvh.index(joint)
        ends = np.flatnonzero(bvh.end_parents == j)
        if ends.size == 0:
            raise KeyError(name)
        off = bvh.end_offsets[ends[0]]
        if pos is None:
            return bvh.rest_positions()[j] + off
        return pos[:, j] + np.einsum("fab,b->fa", glob[:, j], off)
    j = bvh.index(name)
    return bvh.rest_positions()[j] if pos is None else pos[:, j]


def _resample_times(num_frames: int, frame_time: float, fps: float) -> np.ndarray | None:
    """Output sample times, or None where the rates agree and no resampling is needed."""
    if abs(fps * frame_time - 1.0) < 1e-4:
        return None
    duration = (num_frames - 1) * frame_time
    count = math.floor(duration * fps + 1e-6) + 1
    return np.minimum(np.arange(count) / fps, duration)


def retarget_to_hanim(bvh: BvhFile, *, fps: float = 25.0, centres: np.ndarray = DEFAULT_CENTRES,
                      skip_tpose: bool = True, scale: float | None = None,
                      mapping: tuple[BoneMap, ...] = CMU_MAPPING) -> Motion:
    """Retarget a BVH motion (CMU skeleton by default) onto the H-Anim skeleton.

    For each H-Anim joint ``j`` driven by source joint ``c`` the world orientation is
    ``G_h(t) = S(t) @ G_c(t) @ C_j``: ``C_j`` is the constant smallest rotation taking the H-Anim
    rest bone direction onto the source rest bone direction, so bone directions match and the
    source's twist about the bone carries over; ``S(t)`` is identity except for bones marked
    ``swing`` (see :class:`BoneMap`). Local rotations follow as ``G_parent^T @ G_j``. The root
    translation places the mid-point of the H-Anim hip joints on the source's mid-hip point,
    scaled by ``scale`` (default: H-Anim leg length over the source's, hip to knee to ankle),
    so the source's floor (y = 0) stays the floor. Source axes are kept (CMU's are H-Anim's).
    Rotations are resampled by slerp, translations linearly, then every pose is projected
    onto the BAP degrees of freedom (:func:`shared.skeleton.project_to_bap_space`), so the
    motion is exactly expressible in BAPs (a knee's, elbow's or ankle's abduction is dropped).

    Parameters
    ----------
    bvh : BvhFile
    fps : float
        Output frame rate; the source's own rate (within 1e-4) keeps its frames unchanged.
    centres : ndarray of shape (J, 3)
        Rest-pose joint centres of the target body, metres.
    skip_tpose : bool
        Drop source frame 0 (the T-pose of cgspeed's CMU files).
    scale : float, optional
        Metres per source unit; by default from the leg lengths.
    mapping : tuple of BoneMap
        One entry per H-Anim joint.

    Returns
    -------
    Motion
        ``T = floor((F' - 1) * frame_time * fps) + 1`` frames, ``F'`` the source frames used.

    Raises
    ------
    InputError
        The BVH lacks a joint the mapping needs, or has no frame to retarget.
    ValueError
        An argument is invalid.
    """
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"fps must be a positive number, got {fps!r}") from None
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    centres = np.asarray(centres, dtype=float)
    if centres.shape != (len(JOINT_NAMES), 3):
        raise ValueError(f"centres must have shape ({len(JOINT_NAMES)}, 3), got {centres.shape}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale!r}")
    by_joint = {m.hanim: m for m in mapping}
    if set(by_joint) != set(JOINT_NAMES) or len(mapping) != len(JOINT_NAMES):
        raise ValueError(f"mapping must give each of {JOINT_NAMES} exactly once")

    first = 1 if skip_tpose else 0
    if bvh.num_frames <= first:
        raise InputError(f"{bvh.path}: no frame to retarget ({bvh.num_frames} frames, "
                         f"skip_tpose={skip_tpose})")
    clip = dataclasses.replace(bvh, motion=bvh.motion[first:])
    pos_c, glob_c = bvh_forward_kinematics(clip)

    def source(name: str, per_frame: bool) -> np.ndarray:
        try:
            return _source_points(clip, name, pos_c if per_frame else None, glob_c)
        except KeyError:
            raise InputError(f"{bvh.path}: the skeleton has no joint or end site {name!r} "
                             "that the retargeting mapping needs") from None

    # Scale: H-Anim leg length (hip, knee, ankle) over the source's.
    legs_h, legs_c = [], []
    for side in ("l_", "r_"):
        chain = [by_joint[side + b] for b in ("hip", "knee")]
        legs_h.append(sum(np.linalg.norm(_hanim_point(m.hanim_end, centres) -
                                         centres[JOINT_INDEX[m.hanim]]) for m in chain))
        legs_c.append(sum(np.linalg.norm(source(m.end, False) - source(m.start, False))
                          for m in chain))
    if scale is None:
        scale = float(np.mean(legs_h) / np.mean(legs_c))
    logger.debug("retarget %s: %.6g m per source unit", bvh.path, scale)

    # World orientations of the H-Anim joints.
    num_src = clip.num_frames
    glob_h = np.empty((num_src, len(JOINT_NAMES), 3, 3))
    for j, name in enumerate(JOINT_NAMES):
        m = by_joint[name]
        try:
            g = glob_c[:, clip.index(m.source)]
        except KeyError:
            raise InputError(f"{bvh.path}: the skeleton has no joint {m.source!r} that the "
                             "retargeting mapping needs") from None
        if m.start is None or m.end is None or m.hanim_end is None:
            glob_h[:, j] = g
            continue
        rest_c = source(m.end, False) - source(m.start, False)
        rest_h = _hanim_point(m.hanim_end, centres) - centres[j]
        g = g @ _rest_correction(rest_h, rest_c, m.hanim_axis, m.axis)
        if m.swing:
            measured = source(m.end, True) - source(m.start, True)
            g = _align(np.einsum("fab,b->fa", g, rest_h), measured) @ g
        glob_h[:, j] = g
    local = np.empty_like(glob_h)
    local[:, 0] = glob_h[:, 0]
    for j in range(1, len(JOINT_NAMES)):
        local[:, j] = np.swapaxes(glob_h[:, PARENTS[j]], -1, -2) @ glob_h[:, j]

    # The source's mid-hip point, metres.
    hip_maps = (by_joint["l_hip"], by_joint["r_hip"])
    mid_hip = scale * 0.5 * (source(hip_maps[0].start, True) + source(hip_maps[1].start, True))

    times = _resample_times(num_src, clip.frame_time, fps)
    if times is not None:
        src_times = np.arange(num_src) * clip.frame_time
        if num_src == 1:
            local = local[:1]
            mid_hip = mid_hip[:1]
        else:
            out = np.empty((times.size,) + local.shape[1:])
            for j in range(local.shape[1]):
                out[:, j] = Slerp(src_times, Rotation.from_matrix(local[:, j]))(times).as_matrix()
            local = out
            mid_hip = np.stack([np.interp(times, src_times, mid_hip[:, k]) for k in range(3)],
                               axis=-1)

    zero = np.zeros(3)
    local = np.stack([project_to_bap_space(pose, zero) for pose in local])

    pos_h, _ = forward_kinematics(local, np.zeros((local.shape[0], 3)), centres)
    hips = [JOINT_INDEX["l_hip"], JOINT_INDEX["r_hip"]]
    root_translation = mid_hip - pos_h[:, hips].mean(axis=1)
    motion = Motion(local, root_translation, float(fps), bvh.path)
    logger.info("retargeted %s: %d source frames -> %d frames at %g fps", bvh.path, num_src,
                motion.num_frames, fps)
    return motion


def place_motion(motion: Motion, *, centre: tuple[float, float] = (0.0, 0.0),
                 heading: float = 0.0, centres: np.ndarray = DEFAULT_CENTRES) -> Motion:
    """Turn and shift a motion horizontally so its path is centred and runs along ``heading``.

    The path direction is the root's net horizontal displacement from the first to the last
    frame (no turn when it is shorter than 1 mm); the turn is about the vertical (+Y) axis and
    also turns the root's orientation, so the whole body moves rigidly. Heights are unchanged.

    Parameters
    ----------
    motion : Motion
    centre : (float, float)
        Where the mid-point of the path's first and last root positions goes, (x, z) metres.
    heading : float
        Direction of the path after the turn, radians about +Y from +X: 0 is +X (the studio's
        walk along X seen by cameras looking along -Z), pi/2 is -Z.
    centres : ndarray of shape (J, 3)
        The rest-pose joint centres the motion is played on (only HumanoidRoot's is used).

    Returns
    -------
    Motion
    """
    centre_arr = np.asarray(centre, dtype=float)
    if centre_arr.shape != (2,) or not np.all(np.isfinite(centre_arr)):
        raise ValueError(f"centre must be two finite numbers (x, z), got {centre!r}")
    if not math.isfinite(heading):
        raise ValueError(f"heading must be finite, got {heading!r}")
    centres = np.asarray(centres, dtype=float)
    if centres.shape != (len(JOINT_NAMES), 3):
        raise ValueError(f"centres must have shape ({len(JOINT_NAMES)}, 3), got {centres.shape}")
    if motion.num_frames == 0:
        return motion
    root_centre = centres[0]
    root = root_centre + motion.root_translation  # world position of HumanoidRoot
    delta = root[-1] - root[0]
    if math.hypot(delta[0], delta[2]) > 1e-3:
        current = math.atan2(-delta[2], delta[0])  # angle about +Y from +X
    else:
        current = heading
    turn = Rotation.from_rotvec([0.0, heading - current, 0.0]).as_matrix()
    turned = root @ turn.T
    mid = 0.5 * (turned[0] + turned[-1])
    shift = np.array([centre_arr[0] - mid[0], 0.0, centre_arr[1] - mid[2]])
    rots = motion.local_rotations.copy()
    rots[:, 0] = turn @ rots[:, 0]
    return Motion(rots, turned + shift - root_centre, motion.fps, motion.source)
