"""Motion files other tools read: BVH of the H-Anim skeleton, and 3-D point trajectories as CSV
and TRC.

BVH (:func:`write_bvh`, :func:`write_bvh_from_baps`)
    The 17-joint H-Anim skeleton of :mod:`shared.skeleton` under its H-Anim joint names, in the
    layout every common BVH importer reads (Blender's included): ``ROOT HumanoidRoot`` with six
    channels ``Xposition Yposition Zposition`` then three rotations, every other joint three
    rotation channels, an ``End Site`` on each leaf (skullbase, wrists, ankles; offsets from
    :data:`~shared.skeleton.END_SITES`), each ``{`` and ``}`` on a line of its own, one line of
    channel values per frame, ``Frame Time`` = 1 / fps. Joints are written depth first.

    Conventions:

    - Axes are H-Anim's: +X the figure's left, +Y up, +Z the way it faces (as the CMU clips).
    - Lengths are in ``units`` (default centimetres; ``"m"`` and ``"mm"`` also). Blender's
      importer takes one file unit for one metre: import a ``"cm"`` file with scale 0.01.
    - ``OFFSET`` of a joint = its rest centre minus its parent's. The root's ``OFFSET`` is zero
      and its position channels hold its world position, rest centre + root translation: Blender
      (and most importers) take the root's position channels as absolute and ignore its offset,
      while :func:`shared.bvh.bvh_forward_kinematics` adds the two, so only a zero root offset
      reads the same in both.
    - Rotation channels are Euler angles in degrees in ``rotation_order`` (default ``"ZXY"``,
      the most common BVH order, as the CMU clips), the same order for every joint, and follow
      the Biovision convention: the channels compose in the order listed, intrinsically, so
      ``Zrotation Xrotation Yrotation`` with values ``z x y`` is the local rotation
      ``Rz(z) @ Rx(x) @ Ry(y)`` (a child offset ``v`` in the joint frame is ``R @ v`` in the
      parent frame). At gimbal lock (middle angle +-90 degrees) the last angle is set to 0; the
      rotation is still exact. Each channel is unwrapped over time (whole turns added), so an
      angle does not jump by 360 degrees between frames.

Points, CSV (:func:`write_points_csv`, :func:`read_points_csv`)
    A header ``frame,time,NAME_x,NAME_y,NAME_z,...`` then a row per frame: the frame number (from
    0), the time in seconds (frame / fps), and each point's coordinates in metres (6 decimals),
    an empty cell where a coordinate is missing (NaN).

Points, TRC (:func:`write_trc`, :func:`read_trc`)
    The Motion Analysis "track row column" file that OpenSim, Mokka, Pose2Sim and OpenCap read,
    tab separated: ``PathFileType 4 (X/Y/Z) FILE``; the header keys ``DataRate CameraRate
    NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames`` and their values
    (rates = fps, start frame 1); ``Frame# Time NAME1 (two empty cells) NAME2 ...``; ``X1 Y1 Z1
    X2 ...`` under the names; an empty line; then a row per frame: its number (from 1), its time
    ((frame - 1) / fps) and the coordinates in ``units`` (default mm), an empty cell where one is
    missing. Every cell of a row ends with a tab, as OpenSim writes them, so a row whose last
    marker is missing keeps its column count for OpenSim's reader.

Names of points must be non-empty and hold no whitespace and no comma (TRC readers split on
whitespace). Bad arguments and malformed files raise :class:`~shared.errors.InputError` with one
line naming the file (and, when reading, the line).
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import InputError
from shared.skeleton import (
    DEFAULT_CENTRES,
    END_SITES,
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    baps_to_pose_batch,
)

logger = logging.getLogger(__name__)

UNITS_PER_METRE: dict[str, float] = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
"""File units per metre, for ``units`` of the BVH and TRC writers."""

ROTATION_ORDERS: tuple[str, ...] = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
NUM_BAPS = 296
ROTATION_TOL = 1e-5  # largest |R^T R - I| accepted for a local rotation

# Decimals per unit so that a length is written to 1e-8 m (BVH) or 1e-7 m (TRC).
_BVH_DECIMALS = {"m": 8, "cm": 6, "mm": 5}
_TRC_DECIMALS = {"m": 7, "cm": 5, "mm": 4}
_ANGLE_DECIMALS = 6  # degrees
_CSV_DECIMALS = 6  # metres
_TRC_KEYS = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
             "OrigDataStartFrame", "OrigNumFrames")
_AXES = ("x", "y", "z")


# --------------------------------------------------------------------------------------------
# The H-Anim skeleton in BVH order


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {j: [] for j in range(len(JOINT_NAMES))}
    for j, p in enumerate(PARENTS):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


_CHILDREN = _children()


def _depth_first(j: int = 0) -> list[int]:
    out = [j]
    for c in _CHILDREN[j]:
        out += _depth_first(c)
    return out


BVH_JOINT_ORDER: tuple[str, ...] = tuple(JOINT_NAMES[j] for j in _depth_first())
"""The H-Anim joints in the order a written BVH lists them (and its channels run)."""

_BVH_INDEX = np.array([JOINT_INDEX[n] for n in BVH_JOINT_ORDER])
# Each leaf's end site offset from its joint (rest pose, metres); it does not depend on the
# centres (an end site moves with its joint's centre, as in shared.bvh).
_END_OFFSETS: dict[int, np.ndarray] = {
    JOINT_INDEX[joint]: np.asarray(point, dtype=float) - DEFAULT_CENTRES[JOINT_INDEX[joint]]
    for joint, point in END_SITES.values()}


# --------------------------------------------------------------------------------------------
# Argument checks


def _label(path: str | os.PathLike) -> str:
    return os.fspath(path)


def _check_fps(label: str, fps) -> float:
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise InputError(f"{label}: fps must be a positive number, got {fps!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{label}: fps must be a positive finite number, got {fps!r}")
    return value


def _check_units(label: str, units) -> str:
    if not isinstance(units, str) or units not in UNITS_PER_METRE:
        raise InputError(f"{label}: units must be one of {', '.join(UNITS_PER_METRE)}, "
                         f"got {units!r}")
    return units


def _array(label: str, what: str, value) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{label}: {what} must be an array of numbers") from None


def _check_centres(label: str, centres) -> np.ndarray:
    centres = _array(label, "centres", centres)
    if centres.shape != (len(JOINT_NAMES), 3):
        raise InputError(f"{label}: centres must have shape ({len(JOINT_NAMES)}, 3), "
                         f"got {centres.shape}")
    if not np.all(np.isfinite(centres)):
        raise InputError(f"{label}: centres hold a non-finite value")
    return centres


def _check_points(label: str, points, names) -> tuple[np.ndarray, tuple[str, ...]]:
    points = _array(label, "points", points)
    if points.ndim != 3 or points.shape[2] != 3:
        raise InputError(f"{label}: points must have shape (T, N, 3), got {points.shape}")
    if np.any(np.isinf(points)):
        raise InputError(f"{label}: points hold an infinite value (NaN marks a missing one)")
    if isinstance(names, str):
        raise InputError(f"{label}: names must be a sequence of strings, got one string")
    names = tuple(names)
    if len(names) != points.shape[1]:
        raise InputError(f"{label}: {len(names)} names for {points.shape[1]} points")
    for name in names:
        _check_name(label, name)
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise InputError(f"{label}: duplicate point name {name!r}")
        seen.add(name)
    return points, names


def _check_name(label: str, name) -> None:
    if not isinstance(name, str) or not name:
        raise InputError(f"{label}: point names must be non-empty strings, got {name!r}")
    if any(ch.isspace() for ch in name) or "," in name:
        raise InputError(f"{label}: point name {name!r} holds whitespace or a comma")


# --------------------------------------------------------------------------------------------
# Writing helpers


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it onto ``path``."""
    label = str(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"{label}: cannot write ({_one_line(exc.strerror or exc)})") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"{label}: cannot write ({_one_line(exc.strerror or exc)})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _fixed(values: np.ndarray, decimals: int) -> np.ndarray:
    """Strings of ``values`` with ``decimals`` decimals (no "-0"), "" where NaN."""
    values = np.asarray(values, dtype=float)
    clean = np.round(np.nan_to_num(values, nan=0.0), decimals) + 0.0  # -0.0 + 0.0 is 0.0
    out = np.char.mod(f"%.{decimals}f", clean)
    return np.where(np.isnan(values), "", out)


def _number(x: float) -> str:
    """A rate or a time, compactly, to 10 significant digits."""
    return format(float(x) + 0.0, ".10g")


# --------------------------------------------------------------------------------------------
# BVH


def bvh_channel_values(local_rotations: np.ndarray, root_translation: np.ndarray, *,
                       centres: np.ndarray = DEFAULT_CENTRES, units: str = "cm",
                       rotation_order: str = "ZXY") -> np.ndarray:
    """The MOTION values :func:`write_bvh` writes, before formatting.

    Returns
    -------
    ndarray of shape (T, 6 + 3 * (J - 1))
        Per frame, in :data:`BVH_JOINT_ORDER`: the root's position in ``units``, then each
        joint's angles in degrees in ``rotation_order``.
    """
    return _bvh_motion("bvh_channel_values", local_rotations, root_translation, centres, units,
                       rotation_order)[0]


def _check_order(label: str, rotation_order) -> str:
    if not isinstance(rotation_order, str) or rotation_order.upper() not in ROTATION_ORDERS:
        raise InputError(f"{label}: rotation_order must be one of {', '.join(ROTATION_ORDERS)}, "
                         f"got {rotation_order!r}")
    return rotation_order.upper()


def _bvh_motion(label: str, local_rotations, root_translation, centres, units, rotation_order
                ) -> tuple[np.ndarray, np.ndarray, str, str]:
    """(motion values, checked centres, units, order)."""
    units = _check_units(label, units)
    order = _check_order(label, rotation_order)
    centres = _check_centres(label, centres)
    rots = _array(label, "local_rotations", local_rotations)
    trans = _array(label, "root_translation", root_translation)
    num_joints = len(JOINT_NAMES)
    if rots.ndim != 4 or rots.shape[1:] != (num_joints, 3, 3):
        raise InputError(f"{label}: local_rotations must have shape (T, {num_joints}, 3, 3), "
                         f"got {rots.shape}")
    num_frames = rots.shape[0]
    if trans.shape != (num_frames, 3):
        raise InputError(f"{label}: root_translation must have shape ({num_frames}, 3) to match "
                         f"local_rotations, got {trans.shape}")
    if not (np.all(np.isfinite(rots)) and np.all(np.isfinite(trans))):
        raise InputError(f"{label}: local_rotations or root_translation hold a non-finite value")
    if num_frames:
        err = np.abs(np.swapaxes(rots, -1, -2) @ rots - np.eye(3)).max(axis=(-2, -1))
        bad = (err > ROTATION_TOL) | (np.linalg.det(rots) <= 0)
        if np.any(bad):
            t, j = (int(v) for v in np.argwhere(bad)[0])
            raise InputError(f"{label}: local_rotations[{t}, {j}] ({JOINT_NAMES[j]}) is not a "
                             "rotation matrix")
    scale = UNITS_PER_METRE[units]
    root = (centres[0] + trans) * scale
    ordered = rots[:, _BVH_INDEX].reshape(-1, 3, 3)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        angles = Rotation.from_matrix(ordered).as_euler(order, degrees=True) if num_frames \
            else np.zeros((0, 3))
    angles = angles.reshape(num_frames, num_joints * 3)
    if num_frames > 1:
        angles = np.unwrap(angles, period=360.0, axis=0)
    return np.concatenate([root, angles], axis=1), centres, units, order


def _bvh_hierarchy(centres: np.ndarray, scale: float, decimals: int, order: str) -> list[str]:
    rot_channels = " ".join(f"{axis}rotation" for axis in order)
    lines: list[str] = []

    def offset(v: np.ndarray) -> str:
        return " ".join(_fixed(np.asarray(v) * scale, decimals))

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        if j == 0:
            lines.append(f"ROOT {JOINT_NAMES[j]}")
            lines.append("{")
            lines.append(f"\tOFFSET {offset(np.zeros(3))}")
            lines.append(f"\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            lines.append(f"{pad}JOINT {JOINT_NAMES[j]}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}\tOFFSET {offset(centres[j] - centres[PARENTS[j]])}")
            lines.append(f"{pad}\tCHANNELS 3 {rot_channels}")
        for c in _CHILDREN[j]:
            joint(c, depth + 1)
        if not _CHILDREN[j]:
            end = _END_OFFSETS.get(j, np.zeros(3))
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {offset(end)}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    lines.append("HIERARCHY")
    joint(0, 0)
    return lines


def write_bvh(path: str | os.PathLike, local_rotations: np.ndarray, root_translation: np.ndarray,
              fps: float, *, centres: np.ndarray = DEFAULT_CENTRES, units: str = "cm",
              rotation_order: str = "ZXY") -> Path:
    """Write a motion of the H-Anim skeleton as a BVH file, atomically.

    See the module docstring for the layout and conventions: H-Anim joint names, HumanoidRoot
    with 6 channels and the others 3 rotations (the shape Blender's importer loads), offsets
    from ``centres``, root position = rest root centre + ``root_translation``, Euler angles in
    ``rotation_order`` composed intrinsically in the listed channel order. Read back with
    :func:`shared.bvh.read_bvh` and :func:`shared.bvh.bvh_forward_kinematics`, the joint
    positions are those of :func:`shared.skeleton.forward_kinematics` (to about 1e-8 m).

    Parameters
    ----------
    path : str or PathLike
    local_rotations : ndarray of shape (T, J, 3, 3)
        Each joint's rotation relative to its parent, in rest-pose axes (as
        :class:`shared.bvh.Motion`).
    root_translation : ndarray of shape (T, 3)
        Displacement of HumanoidRoot from its rest centre, metres.
    fps : float
        Frames per second; ``Frame Time`` is 1 / fps.
    centres : ndarray of shape (J, 3)
        Rest-pose joint centres, metres.
    units : {"cm", "m", "mm"}
        Length unit of the file.
    rotation_order : str
        A permutation of ``"XYZ"``, the order of every joint's rotation channels.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        A shape or value is wrong (mismatched frame counts, a non-rotation, non-finite values or
        fps, unknown units or order), or the file cannot be written.
    """
    label = _label(path)
    fps = _check_fps(label, fps)
    motion, centres, units, order = _bvh_motion(label, local_rotations, root_translation,
                                                centres, units, rotation_order)
    scale = UNITS_PER_METRE[units]
    decimals = _BVH_DECIMALS[units]
    lines = _bvh_hierarchy(centres, scale, decimals, order)
    lines += ["MOTION", f"Frames: {motion.shape[0]}", f"Frame Time: {_number(1.0 / fps)}"]
    if motion.shape[0]:
        text = np.concatenate([_fixed(motion[:, :3], decimals),
                               _fixed(motion[:, 3:], _ANGLE_DECIMALS)], axis=1)
        lines += [" ".join(row) for row in text]
    out = Path(path)
    _write_atomic(out, "\n".join(lines) + "\n")
    logger.debug("wrote %s: %d frames at %g fps, %s, %s", label, motion.shape[0], fps, units,
                 order)
    return out


def write_bvh_from_baps(path: str | os.PathLike, bap_values_si: np.ndarray, fps: float, *,
                        centres: np.ndarray = DEFAULT_CENTRES, units: str = "cm",
                        rotation_order: str = "ZXY") -> Path:
    """Write BAP frames as a BVH file: :func:`shared.skeleton.baps_to_pose_batch`, then
    :func:`write_bvh`.

    Parameters
    ----------
    bap_values_si : ndarray of shape (T, 296)
        BAP values in SI units (radians, metres), not BAP units (1e-5): multiply by 1e-5 first.
    """
    label = _label(path)
    values = _array(label, "bap_values_si", bap_values_si)
    if values.ndim != 2 or values.shape[1] != NUM_BAPS:
        raise InputError(f"{label}: bap_values_si must have shape (T, {NUM_BAPS}), "
                         f"got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise InputError(f"{label}: bap_values_si hold a non-finite value")
    rots, trans = baps_to_pose_batch(values)
    return write_bvh(path, rots, trans, fps, centres=centres, units=units,
                     rotation_order=rotation_order)


# --------------------------------------------------------------------------------------------
# Point trajectories


@dataclass(frozen=True, eq=False)
class PointSeries:
    """Point trajectories read from a CSV or TRC file.

    Attributes
    ----------
    points : ndarray of shape (T, N, 3)
        Metres (whatever the file's unit), NaN where a coordinate is missing.
    names : tuple of str, length N
    fps : float
        Frames per second (TRC: ``DataRate``; CSV: from the frame and time columns, NaN with
        fewer than two frames unless given).
    frames : ndarray of shape (T,), int
        Frame numbers as in the file (CSV from 0, TRC from 1).
    times : ndarray of shape (T,)
        Seconds, as in the file.
    units : str
        The file's length unit (``"m"`` for CSV).
    path : str
    """

    points: np.ndarray
    names: tuple[str, ...]
    fps: float
    frames: np.ndarray
    times: np.ndarray
    units: str
    path: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.points.shape[0])


def write_points_csv(path: str | os.PathLike, points: np.ndarray, names: Sequence[str],
                     fps: float) -> Path:
    """Write point trajectories as CSV (see the module docstring), atomically.

    Parameters
    ----------
    points : ndarray of shape (T, N, 3)
        Metres; NaN where missing (written as an empty cell).
    names : sequence of N str
        Unique, non-empty, without whitespace or commas.
    fps : float

    Returns
    -------
    Path
    """
    label = _label(path)
    fps = _check_fps(label, fps)
    points, names = _check_points(label, points, names)
    num_frames = points.shape[0]
    header = ["frame", "time"] + [f"{n}_{a}" for n in names for a in _AXES]
    lines = [",".join(header)]
    cells = _fixed(points.reshape(num_frames, -1), _CSV_DECIMALS)
    for t in range(num_frames):
        lines.append(",".join([str(t), _number(t / fps), *cells[t]]))
    out = Path(path)
    _write_atomic(out, "\n".join(lines) + "\n")
    return out


def write_trc(path: str | os.PathLike, points: np.ndarray, names: Sequence[str], fps: float,
              units: str = "mm") -> Path:
    """Write point trajectories as a TRC file (see the module docstring), atomically.

    Parameters
    ----------
    points : ndarray of shape (T, N, 3)
        Metres; NaN where missing (written as an empty cell).
    names : sequence of N str
        Marker names: unique, non-empty, without whitespace or commas.
    fps : float
        ``DataRate``, ``CameraRate`` and ``OrigDataRate``.
    units : {"mm", "cm", "m"}
        The file's unit (``Units``).

    Returns
    -------
    Path
    """
    label = _label(path)
    fps = _check_fps(label, fps)
    units = _check_units(label, units)
    points, names = _check_points(label, points, names)
    num_frames, num_points = points.shape[:2]
    rate = _number(fps)
    file_name = " ".join(Path(path).name.split())
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{file_name}",
        "\t".join(_TRC_KEYS),
        "\t".join([rate, rate, str(num_frames), str(num_points), units, rate, "1",
                   str(num_frames)]),
        "\t".join(["Frame#", "Time"] + [f"{n}\t\t" for n in names]),
        "\t".join(["", ""] + [f"{a}{k + 1}" for k in range(num_points) for a in "XYZ"]) + "\t",
        "",
    ]
    cells = _fixed(points.reshape(num_frames, -1) * UNITS_PER_METRE[units], _TRC_DECIMALS[units])
    for t in range(num_frames):
        lines.append("".join(c + "\t" for c in [str(t + 1), _number(t / fps), *cells[t]]))
    out = Path(path)
    _write_atomic(out, "\n".join(lines) + "\n")
    return out


# --------------------------------------------------------------------------------------------
# Reading point files


def _read_text(path: str | os.PathLike, what: str) -> tuple[str, str]:
    label = _label(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise InputError(f"{label}: {what} file not found") from None
    except IsADirectoryError:
        raise InputError(f"{label}: is a folder, not a {what} file") from None
    except OSError as exc:
        raise InputError(f"{label}: cannot read {what} file "
                         f"({_one_line(exc.strerror or exc)})") from None
    return label, raw.decode("utf-8-sig", errors="replace")


def _lines(text: str) -> list[str]:
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _coordinate(label: str, line: int, cell: str, what: str) -> float:
    """A coordinate cell: empty or NaN is missing (NaN); anything else a finite number."""
    cell = cell.strip()
    if not cell or cell.lower() == "nan":
        return math.nan
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"{label}, line {line}: {what} is not a number: {cell[:40]!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{label}, line {line}: {what} is not finite: {cell[:40]!r}")
    return value


def _finite(label: str, line: int, cell: str, what: str) -> float:
    cell = cell.strip()
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"{label}, line {line}: {what} must be a number, got {cell[:40]!r}"
                         ) from None
    if not math.isfinite(value):
        raise InputError(f"{label}, line {line}: {what} must be finite, got {cell[:40]!r}")
    return value


def _integer(label: str, line: int, cell: str, what: str) -> int:
    value = _finite(label, line, cell, what)
    if value != int(value):
        raise InputError(f"{label}, line {line}: {what} must be a whole number, got {cell!r}")
    return int(value)


def _unique_names(label: str, line: int, names: list[str]) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise InputError(f"{label}, line {line}: point name {name!r} appears twice")
        seen.add(name)


def read_points_csv(path: str | os.PathLike, *, fps: float | None = None) -> PointSeries:
    """Read a CSV file of :func:`write_points_csv`'s layout.

    Parameters
    ----------
    fps : float, optional
        Frames per second; by default ``(last frame - first frame) / (last time - first time)``
        (NaN with fewer than two frames).

    Raises
    ------
    InputError
        The file is missing or malformed (the line is named).
    """
    label, text = _read_text(path, "CSV")
    if fps is not None:
        fps = _check_fps(label, fps)
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    names: list[str] = []
    frames: list[int] = []
    times: list[float] = []
    rows: list[list[float]] = []
    try:
        for cells in reader:
            line = reader.line_num
            if not cells or all(not c.strip() for c in cells):
                continue
            cells = [c.strip() for c in cells]
            if header is None:
                header = cells
                names = _csv_names(label, line, header)
                continue
            if len(cells) != len(header):
                raise InputError(f"{label}, line {line}: {len(cells)} columns, the header has "
                                 f"{len(header)}")
            frames.append(_integer(label, line, cells[0], "frame"))
            times.append(_finite(label, line, cells[1], "time"))
            rows.append([_coordinate(label, line, c, f"column {header[k + 2]!r}")
                         for k, c in enumerate(cells[2:])])
    except csv.Error as exc:
        raise InputError(f"{label}, line {reader.line_num}: not valid CSV "
                         f"({_one_line(exc)})") from None
    if header is None:
        raise InputError(f"{label}, line 1: empty file, expected a header 'frame,time,...'")
    points = np.array(rows, dtype=float).reshape(len(rows), len(names), 3)
    frame_arr = np.array(frames, dtype=int)
    time_arr = np.array(times, dtype=float)
    if fps is None:
        fps = math.nan
        if len(rows) >= 2 and time_arr[-1] != time_arr[0]:
            fps = float((frame_arr[-1] - frame_arr[0]) / (time_arr[-1] - time_arr[0]))
    return PointSeries(points, tuple(names), float(fps), frame_arr, time_arr, "m", label)


def _csv_names(label: str, line: int, header: list[str]) -> list[str]:
    if len(header) < 2 or header[0].lower() != "frame" or header[1].lower() != "time":
        raise InputError(f"{label}, line {line}: the header must start 'frame,time', got "
                         f"{','.join(header[:2])[:40]!r}")
    coords = header[2:]
    if len(coords) % 3:
        raise InputError(f"{label}, line {line}: {len(coords)} coordinate columns, not three "
                         "per point")
    names = []
    for k in range(0, len(coords), 3):
        triple = coords[k:k + 3]
        name = triple[0][:-2]
        if not name or triple != [f"{name}_{a}" for a in _AXES]:
            raise InputError(f"{label}, line {line}: columns {k + 3}-{k + 5} must be "
                             f"NAME_x,NAME_y,NAME_z, got {','.join(triple)[:60]!r}")
        names.append(name)
    _unique_names(label, line, names)
    return names


def _cells(line: str) -> list[str]:
    """Tab-separated cells (kept empty ones), or whitespace-separated where there is no tab."""
    if "\t" in line:
        return [c.strip() for c in line.split("\t")]
    return line.split()


def read_trc(path: str | os.PathLike) -> PointSeries:
    """Read a TRC file (PathFileType 4, X/Y/Z); coordinates are returned in metres.

    Accepts tab-separated files (empty cells are missing coordinates, as are ``NaN``) and, where
    a line has no tab, whitespace-separated ones. Blank lines between the header and the data
    and after it are skipped.

    Raises
    ------
    InputError
        The file is missing or malformed: no ``PathFileType`` line, a missing or bad header
        value (``DataRate``, ``NumFrames``, ``NumMarkers``, ``Units``), marker names that do not
        match ``NumMarkers``, a row with the wrong number of cells, a bad number, or a frame
        count other than ``NumFrames``; the message names the line.
    """
    label, text = _read_text(path, "TRC")
    lines = _lines(text)
    while lines and not lines[-1].strip():
        lines.pop()
    if len(lines) < 5:
        raise InputError(f"{label}, line {max(len(lines), 1)}: truncated TRC header (it has 5 "
                         "lines: PathFileType, keys, values, names, X/Y/Z labels)")
    first = lines[0].split()
    if not first or first[0] != "PathFileType":
        raise InputError(f"{label}, line 1: expected 'PathFileType', got "
                         f"{lines[0].strip()[:40]!r}")
    keys = [c for c in _cells(lines[1]) if c]
    values = [c for c in _cells(lines[2]) if c]
    if len(keys) != len(values):
        raise InputError(f"{label}, line 3: {len(values)} header values for {len(keys)} keys")
    header = dict(zip(keys, values))
    for key in ("DataRate", "NumFrames", "NumMarkers", "Units"):
        if key not in header:
            raise InputError(f"{label}, line 2: header key {key!r} missing")
    fps = _finite(label, 3, header["DataRate"], "DataRate")
    if fps <= 0:
        raise InputError(f"{label}, line 3: DataRate must be positive, got {header['DataRate']!r}")
    num_frames = _integer(label, 3, header["NumFrames"], "NumFrames")
    num_markers = _integer(label, 3, header["NumMarkers"], "NumMarkers")
    if num_frames < 0 or num_markers < 0:
        raise InputError(f"{label}, line 3: NumFrames and NumMarkers must not be negative")
    units = header["Units"].lower()
    if units not in UNITS_PER_METRE:
        raise InputError(f"{label}, line 3: Units must be one of {', '.join(UNITS_PER_METRE)}, "
                         f"got {header['Units']!r}")

    labels = [c for c in _cells(lines[3]) if c]
    if len(labels) < 2 or labels[0] != "Frame#" or labels[1] != "Time":
        raise InputError(f"{label}, line 4: expected 'Frame#' and 'Time' first, got "
                         f"{' '.join(labels[:2])[:40]!r}")
    names = labels[2:]
    if len(names) != num_markers:
        raise InputError(f"{label}, line 4: {len(names)} marker names, NumMarkers is "
                         f"{num_markers}")
    _unique_names(label, 4, names)
    xyz = [c for c in _cells(lines[4]) if c]
    if len(xyz) != 3 * num_markers:
        raise InputError(f"{label}, line 5: {len(xyz)} X/Y/Z labels for {num_markers} markers")

    width = 2 + 3 * num_markers
    frames: list[int] = []
    times: list[float] = []
    rows: list[list[float]] = []
    last_line = 5
    for n in range(5, len(lines)):
        if not lines[n].strip():
            continue
        line = n + 1
        last_line = line
        cells = _cells(lines[n])
        while len(cells) > width and not cells[-1]:
            cells.pop()
        if len(cells) != width:
            raise InputError(f"{label}, line {line}: {len(cells)} cells, expected {width} "
                             f"(Frame#, Time and 3 per marker)")
        frames.append(_integer(label, line, cells[0], "Frame#"))
        times.append(_finite(label, line, cells[1], "Time"))
        rows.append([_coordinate(label, line, c, f"coordinate {k + 1} of the row")
                     for k, c in enumerate(cells[2:])])
    if len(rows) != num_frames:
        raise InputError(f"{label}, line {last_line}: NumFrames is {num_frames}, the file holds "
                         f"{len(rows)} frames")
    points = np.array(rows, dtype=float).reshape(len(rows), num_markers, 3)
    points /= UNITS_PER_METRE[units]
    return PointSeries(points, tuple(names), fps, np.array(frames, dtype=int),
                       np.array(times, dtype=float), units, label)
