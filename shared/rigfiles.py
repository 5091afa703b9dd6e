"""Rig files that other tools read and write: import and export of calibrated cameras.

Formats (``fmt``):

``"bapcast"``
    Our own TOML (``format = "bapcast-rig"``, version 1; see :mod:`shared.camera`). Metres.
``"anipose"``
    The ``calibration.toml`` of Anipose (aniposelib's ``CameraGroup.dump``), also written by
    Caliscope, FreeMoCap and Pose2Sim: one table per camera, ``[cam_0]``, ``[cam_1]``, ... (Pose2Sim
    names the tables after the cameras; any table with a ``matrix`` is read as a camera), each
    with ``name``, ``size = [w, h]``, ``matrix`` (3x3), ``distortions`` (``k1, k2, p1, p2, k3``; 4
    or fewer are padded with zeros), ``rotation`` (Rodrigues vector, world to camera; a 3x3 matrix
    is accepted too) and ``translation``; an optional ``[metadata]`` (``adjusted``, ``error``).
    Tables ``cam_N`` are taken in the order of N (aniposelib sorts them as strings, which puts
    ``cam_10`` before ``cam_2``). A camera with ``fisheye = true`` is refused. The translation is in
    whatever unit the calibration board was measured in, often millimetres: see ``units``.
``"opencv"``
    An OpenCV ``FileStorage`` file (YAML or XML), read with ``cv2.FileStorage``: a single-camera
    intrinsics file (``camera_matrix``, ``distortion_coefficients``, ``image_width`` and
    ``image_height`` when present; OpenCV's calibration sample writes these) or a stereo file with
    ``M1, D1, M2, D2`` (OpenCV's stereo sample), optionally ``R, T`` (the second camera relative to
    the first: ``X2 = R X1 + T``) and an image size (``image_width``/``image_height`` or
    ``image_size``). Cameras without extrinsics get ``R = I``, ``t = 0``: the first (or only)
    camera defines the world frame. Without an image size in the file the ``size`` argument is
    used; failing that the size is estimated as ``(2 cx + 1, 2 cy + 1)`` and a warning is logged.
    Cameras are named after the file (single camera) or ``cam1``, ``cam2`` (stereo).
``"qualisys"``
    A Qualisys QTM calibration export (``.qca.txt``, XML). See :func:`_read_qualisys` for the
    conversion; positions are in millimetres.

Every world unit of a :class:`~shared.camera.Camera` is the metre. Every unreadable or inconsistent
file raises :class:`~shared.errors.InputError` with one line naming the file and the field.
"""

from __future__ import annotations

import logging
import math
import os
import re
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np

from shared.camera import RIG_FORMAT, RIG_VERSION, Camera, Rig
from shared.errors import ConfigError, InputError

log = logging.getLogger(__name__)

FORMATS: tuple[str, ...] = ("bapcast", "anipose", "opencv", "qualisys")
WRITABLE_FORMATS: tuple[str, ...] = ("bapcast", "anipose")
UNIT_SCALES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per file unit
MM_GUESS_ABOVE = 20.0  # units="auto": median camera spacing (file units) above which we guess mm
ROTATION_TOL = 1e-4  # largest |R R^T - I| accepted for a rotation matrix (then re-orthonormalised)
QUALISYS_SUBPIXELS = 64  # QTM intrinsics are in 1/64 pixel

_CAM_TABLE = re.compile(r"cam_(\d+)")


# --------------------------------------------------------------------------------------------
# Public API


def detect_format(path: str | Path) -> str:
    """The format of a rig file, from its extension and, where that is ambiguous, its content.

    ``.toml``: ``"bapcast"`` when it says ``format = "bapcast-rig"``, ``"anipose"`` when it has
    camera tables (``[cam_*]``); ``.yml``, ``.yaml``: ``"opencv"``; ``.xml``: ``"opencv"`` for an
    ``<opencv_storage>`` root, ``"qualisys"`` for a ``<calibration>`` or ``<cameras>`` root;
    ``.qca.txt`` (or another ``.txt`` holding such XML): ``"qualisys"``.
    """
    path = Path(path)
    return _detect(path, _read_bytes(path))


def read_cameras(path: str | Path, *, fmt: str | None = None, units: str = "auto",
                 size: tuple[int, int] | None = None) -> list[Camera]:
    """All cameras of a rig file, world units metres.

    In the file's order, except Anipose ``cam_N`` tables (by N) and Qualisys cameras (by serial).

    Parameters
    ----------
    path : str or Path
        The file.
    fmt : {"bapcast", "anipose", "opencv", "qualisys"}, optional
        The format; None detects it (see :func:`detect_format`).
    units : {"auto", "m", "cm", "mm"}
        Unit of the translations in formats that do not fix one (anipose, opencv). ``"auto"``
        takes the unit an anipose ``[metadata]`` declares (``units = "mm"``, as :func:`save_rig`
        writes it), else guesses millimetres when the median distance between camera centres
        exceeds 20 (and logs a warning naming the guess), else metres. Ignored for bapcast
        (metres) and qualisys (millimetres).
    size : (width, height), optional
        Image size for cameras whose file gives none (OpenCV intrinsics files often don't).

    Raises
    ------
    InputError
        The file is missing, unreadable or inconsistent; the one-line message names the file and
        the field.
    """
    return _read(Path(path), fmt, units, size)[0]


def load_rig(path: str | Path, *, fmt: str | None = None, units: str = "auto",
             centre: int | str | None = None, size: tuple[int, int] | None = None) -> Rig:
    """A :class:`~shared.camera.Rig` from a rig file of any supported format.

    ``centre`` picks the template camera by index or name; None takes the file's (bapcast) or the
    middle camera. The rig's metadata is the file's (bapcast, anipose ``[metadata]``) plus, for
    imported formats, ``source`` (format and file name) and ``source_units``. Other parameters as
    :func:`read_cameras`; a file with fewer than two cameras raises InputError.
    """
    path = Path(path)
    cams, metadata, file_centre = _read(path, fmt, units, size)
    if len(cams) < 2:
        raise InputError(f"{path}: a rig needs at least two cameras, the file has {len(cams)}")
    if centre is None:
        index = file_centre if file_centre is not None else len(cams) // 2
    elif isinstance(centre, str):
        names = [c.name for c in cams]
        if centre not in names:
            raise ConfigError(f"centre: no camera named {centre!r} in {path} (cameras: "
                              f"{', '.join(names)})")
        index = names.index(centre)
    elif isinstance(centre, int) and not isinstance(centre, bool) and 0 <= centre < len(cams):
        index = centre
    else:
        raise ConfigError(f"centre: must index one of the {len(cams)} cameras of {path}, "
                          f"got {centre!r}")
    return Rig(tuple(cams), index, metadata)


def save_rig(rig: Rig, path: str | Path, *, fmt: str = "bapcast", units: str = "m") -> None:
    """Write a rig file, atomically (a temporary file in the same folder, then a rename).

    ``fmt="bapcast"`` writes our format (:meth:`Rig.save`, metres; ``units`` must be ``"m"``).
    ``fmt="anipose"`` writes an Anipose ``calibration.toml`` with translations in ``units``
    (``"m"``, ``"cm"`` or ``"mm"``) and a ``[metadata]`` table: ``adjusted`` (from
    ``rig.metadata``, default false), ``error`` (when ``rig.metadata`` has a number for it) and
    ``units`` (ignored by Anipose, read back by :func:`read_cameras`).
    """
    path = Path(path)
    if fmt not in WRITABLE_FORMATS:
        raise ConfigError(f"fmt: can write {', '.join(WRITABLE_FORMATS)}, not {fmt!r}")
    if units not in UNIT_SCALES:
        raise ConfigError(f"units: must be one of {', '.join(UNIT_SCALES)}, got {units!r}")
    if fmt == "bapcast":
        if units != "m":
            raise ConfigError(f"units: bapcast rig files are in metres, got {units!r}")
        rig.save(path)
        return
    import tomli_w

    scale = UNIT_SCALES[units]
    doc: dict = {}
    for i, cam in enumerate(rig.cameras):
        d = cam.to_dict()
        d["size"] = [int(v) for v in cam.size]
        d["translation"] = (cam.t / scale).tolist()
        doc[f"cam_{i}"] = d
    metadata: dict = {"adjusted": bool(rig.metadata.get("adjusted", False))}
    error = rig.metadata.get("error")
    if isinstance(error, (int, float)) and not isinstance(error, bool) and math.isfinite(error):
        metadata["error"] = float(error)
    metadata["units"] = units
    doc["metadata"] = metadata
    _write_atomic(path, tomli_w.dumps(doc))


# --------------------------------------------------------------------------------------------
# Reading: dispatch


def _read(path: Path, fmt: str | None, units: str,
          size: tuple[int, int] | None) -> tuple[list[Camera], dict, int | None]:
    """(cameras, rig metadata, centre index or None) of a rig file."""
    if fmt is not None and fmt not in FORMATS:
        raise ConfigError(f"fmt: must be one of {', '.join(FORMATS)} or None, got {fmt!r}")
    if units != "auto" and units not in UNIT_SCALES:
        raise ConfigError(f"units: must be 'auto' or one of {', '.join(UNIT_SCALES)}, "
                          f"got {units!r}")
    if size is not None:
        try:
            w, h = size
            ok = all(float(v) == int(v) > 0 for v in (w, h))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"size: must be (width, height) in whole pixels, got {size!r}")
        size = (int(w), int(h))
    data = _read_bytes(path)
    if fmt is None:
        fmt = _detect(path, data)
    src = str(path)
    if fmt == "bapcast":
        cams, metadata, centre = _read_bapcast(src, _toml(src, data))
        return cams, metadata, centre
    if fmt == "anipose":
        cams, metadata = _read_anipose(src, _toml(src, data), units, size)
    elif fmt == "opencv":
        cams, metadata = _read_opencv(src, path, data, units, size)
    else:
        cams, metadata = _read_qualisys(src, _xml(src, data))
    return cams, {**metadata, "source": f"{fmt} {path.name}"}, None


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: rig file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a rig file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read rig file ({_one_line(exc.strerror or exc)})") from None


def _detect(path: Path, data: bytes) -> str:
    src = str(path)
    name = path.name.lower()
    suffix = path.suffix.lower()
    if name.endswith(".qca.txt"):
        return "qualisys"
    if suffix == ".toml":
        doc = _toml(src, data)
        if "format" in doc:
            if doc["format"] == RIG_FORMAT:
                return "bapcast"
            raise InputError(f"{src}: field 'format' is {doc['format']!r}, expected "
                             f"{RIG_FORMAT!r} (or no 'format' and [cam_N] tables for Anipose)")
        if _camera_tables(doc):
            return "anipose"
        raise InputError(f"{src}: no cameras: neither format = {RIG_FORMAT!r} nor [cam_N] tables")
    if suffix in (".yml", ".yaml"):
        return "opencv"
    if suffix in (".xml", ".txt"):
        root = _xml(src, data)
        if root.tag in ("calibration", "cameras"):
            return "qualisys"
        if root.tag == "opencv_storage" and suffix == ".xml":
            return "opencv"
        raise InputError(f"{src}: XML root <{root.tag}> is neither an OpenCV FileStorage "
                         "(<opencv_storage>) nor a Qualisys calibration (<calibration>)")
    raise InputError(f"{src}: unknown rig file type {path.suffix or '(no extension)'!r}; expected "
                     ".toml, .yml, .yaml, .xml or .qca.txt, or pass fmt")


def _toml(src: str, data: bytes) -> dict:
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{src}: not UTF-8 text, so not TOML") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{src}: not valid TOML ({_one_line(exc)})") from None


def _xml(src: str, data: bytes) -> ET.Element:
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise InputError(f"{src}: XML with a DOCTYPE or entities is not accepted")
    try:
        return ET.fromstring(data)
    except ET.ParseError as exc:
        raise InputError(f"{src}: not valid XML ({_one_line(exc)})") from None


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------------------------
# Field checks shared by the readers. ``where`` locates the camera ("[cam_1]", "cameras[0]",
# "camera 'cam01'"), or is empty for file-level fields.


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _fail(src: str, where: str, message: str) -> InputError:
    return InputError(f"{src}: {where + ' ' if where else ''}{_one_line(message)}")


def _shape_text(a: np.ndarray) -> str:
    if a.ndim == 0:
        return "a single number"
    if a.ndim == 1:
        return f"{a.shape[0]} value{'s' if a.shape[0] != 1 else ''}"
    return "x".join(str(n) for n in a.shape)


def _numbers(value, src: str, where: str, field: str, expect: str) -> np.ndarray:
    """``value`` as a finite float array; ``expect`` words the wanted shape for messages."""
    if isinstance(value, (str, bytes, dict)):
        raise _fail(src, where, f"field {field!r} must be {expect} of numbers, "
                                f"got {type(value).__name__}")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _fail(src, where, f"field {field!r} must be {expect} of numbers") from None
    if not np.all(np.isfinite(a)):
        raise _fail(src, where, f"field {field!r} has non-finite values")
    return a


def _flat(a: np.ndarray) -> np.ndarray:
    """A row or column (1xN, Nx1) as a vector; anything else unchanged."""
    return a.ravel() if a.ndim == 2 and 1 in a.shape else a


def _intrinsic_matrix(value, src: str, where: str, field: str) -> np.ndarray:
    K = _numbers(value, src, where, field, "a 3x3 array")
    if K.shape != (3, 3):
        raise _fail(src, where, f"field {field!r} must be 3x3, got {_shape_text(K)}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise _fail(src, where, f"field {field!r} must have positive focal lengths, "
                                f"got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if abs(K[1, 0]) > 1e-9 or not np.allclose(K[2], (0.0, 0.0, 1.0), rtol=0, atol=1e-9):
        raise _fail(src, where, f"field {field!r} is not an intrinsic matrix "
                                "(expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]])")
    return K


def _distortion(value, src: str, where: str, field: str) -> np.ndarray:
    d = _flat(_numbers(value, src, where, field, "a list"))
    if d.ndim != 1:
        raise _fail(src, where, f"field {field!r} must be a list of up to 5 numbers, "
                                f"got {_shape_text(d)}")
    if d.size > 5 and np.any(d[5:] != 0):
        raise _fail(src, where, f"field {field!r} has {d.size} terms (OpenCV's rational, "
                                "thin-prism or tilted model); only the 5-term model "
                                "(k1, k2, p1, p2, k3) is supported")
    return np.concatenate([d[:5], np.zeros(5 - min(d.size, 5))])


def _rotation(value, src: str, where: str, field: str) -> np.ndarray:
    """World-to-camera rotation matrix from a Rodrigues vector or a 3x3 matrix."""
    a = _flat(_numbers(value, src, where, field, "a Rodrigues 3-vector or a 3x3 matrix"))
    if a.shape == (3,):
        return cv2.Rodrigues(a)[0]
    if a.shape != (3, 3):
        raise _fail(src, where, f"field {field!r} must be a Rodrigues 3-vector or a 3x3 matrix, "
                                f"got {_shape_text(a)}")
    return _orthonormal(a, src, where, field)


def _orthonormal(R: np.ndarray, src: str, where: str, field: str) -> np.ndarray:
    off = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if off > ROTATION_TOL or det <= 0:
        raise _fail(src, where, f"field {field!r} is not a rotation matrix "
                                f"(max |R R^T - I| = {off:.3g}, det = {det:.6g})")
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def _vector3(value, src: str, where: str, field: str) -> np.ndarray:
    v = _flat(_numbers(value, src, where, field, "a list of 3"))
    if v.shape != (3,):
        raise _fail(src, where, f"field {field!r} must have 3 values, got {_shape_text(v)}")
    return v


def _image_size(value, src: str, where: str, field: str) -> tuple[int, int]:
    s = _flat(_numbers(value, src, where, field, "[width, height]"))
    if s.shape != (2,):
        raise _fail(src, where, f"field {field!r} must be [width, height], got {_shape_text(s)}")
    if np.any(s != np.round(s)) or np.any(s <= 0):
        raise _fail(src, where, f"field {field!r} must be two positive whole numbers, "
                                f"got {s.tolist()}")
    return int(s[0]), int(s[1])


def _camera(src: str, where: str, name: str, K, dist, R, t, size) -> Camera:
    try:
        return Camera(name, K, dist, R, t, size)
    except ValueError as exc:
        raise _fail(src, where, str(exc)) from None


def _check_names(src: str, cams: list[Camera], wheres: list[str]) -> None:
    if not cams:
        raise InputError(f"{src}: the file has no cameras")
    seen: dict[str, str] = {}
    for cam, where in zip(cams, wheres):
        if cam.name in seen:
            raise InputError(f"{src}: duplicate camera name {cam.name!r} ({seen[cam.name]} and "
                             f"{where}), field 'name'")
        seen[cam.name] = where


def _unit_scale(src: str, units: str, centres: list[np.ndarray],
                declared: str | None = None) -> tuple[float, str]:
    """(metres per file unit, unit name) for translations in an unknown unit."""
    if units != "auto":
        return UNIT_SCALES[units], units
    if declared is not None:
        return UNIT_SCALES[declared], declared
    gaps = [float(np.linalg.norm(a - b)) for i, a in enumerate(centres) for b in centres[i + 1:]]
    if gaps and float(np.median(gaps)) > MM_GUESS_ABOVE:
        log.warning("%s: camera centres are a median %.4g units apart; guessing the "
                    "translations are in millimetres (pass units='m' or 'cm' to override)",
                    src, float(np.median(gaps)))
        return UNIT_SCALES["mm"], "mm"
    return 1.0, "m"


# --------------------------------------------------------------------------------------------
# TOML: bapcast and Anipose camera tables (the same fields)


def _camera_tables(doc: dict) -> list[tuple[str, object]]:
    """The camera tables of an Anipose-style document: ``cam_N`` by N, then others in file order."""
    keyed = []
    for i, (key, value) in enumerate(doc.items()):
        if key == "metadata":
            continue
        m = _CAM_TABLE.fullmatch(key)
        if m:
            keyed.append(((0, int(m.group(1)), i), key, value))
        elif isinstance(value, dict) and "matrix" in value:
            keyed.append(((1, 0, i), key, value))
    return [(key, value) for _, key, value in sorted(keyed, key=lambda k: k[0])]


def _table_camera(src: str, where: str, table, default_name: str,
                  size: tuple[int, int] | None) -> tuple[str, np.ndarray, np.ndarray, np.ndarray,
                                                         np.ndarray, tuple[int, int]]:
    """(name, K, dist, R, t in file units, size) of one camera table."""
    if not isinstance(table, dict):
        raise _fail(src, where, f"must be a table, got {type(table).__name__}")
    name = table.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise _fail(src, where, f"field 'name' must be a non-empty string, got {name!r}")
    if table.get("fisheye", False) is True:
        raise _fail(src, where, "field 'fisheye' is true; only the pinhole model with "
                                "(k1, k2, p1, p2, k3) distortion is supported")
    for key in ("matrix", "rotation", "translation") + (("size",) if size is None else ()):
        if key not in table:
            raise _fail(src, where, f"lacks field {key!r}")
    K = _intrinsic_matrix(table["matrix"], src, where, "matrix")
    dist = (_distortion(table["distortions"], src, where, "distortions")
            if "distortions" in table else np.zeros(5))
    R = _rotation(table["rotation"], src, where, "rotation")
    t = _vector3(table["translation"], src, where, "translation")
    wh = _image_size(table["size"], src, where, "size") if "size" in table else size
    return name, K, dist, R, t, wh


def _read_bapcast(src: str, doc: dict) -> tuple[list[Camera], dict, int | None]:
    if doc.get("format") != RIG_FORMAT:
        raise InputError(f"{src}: field 'format' is {doc.get('format')!r}, expected {RIG_FORMAT!r}")
    if doc.get("version") != RIG_VERSION:
        raise InputError(f"{src}: field 'version' is {doc.get('version')!r}; this reader knows "
                         f"version {RIG_VERSION}")
    tables = doc.get("cameras")
    if not isinstance(tables, list):
        raise InputError(f"{src}: field 'cameras' must be a list of [[cameras]] tables")
    cams, wheres = [], []
    for i, table in enumerate(tables):
        where = f"cameras[{i}]"
        name, K, dist, R, t, wh = _table_camera(src, where, table, f"camera{i}", None)
        cams.append(_camera(src, where, name, K, dist, R, t, wh))
        wheres.append(where)
    _check_names(src, cams, wheres)
    centre = doc.get("centre")
    if centre is not None and (not isinstance(centre, int) or isinstance(centre, bool)
                               or not 0 <= centre < len(cams)):
        raise InputError(f"{src}: field 'centre' must index a camera, got {centre!r}")
    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputError(f"{src}: field 'metadata' must be a table")
    return cams, dict(metadata), centre


def _read_anipose(src: str, doc: dict, units: str,
                  size: tuple[int, int] | None) -> tuple[list[Camera], dict]:
    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputError(f"{src}: [metadata] must be a table")
    declared = metadata.get("units")
    if declared is not None and declared not in UNIT_SCALES:
        raise InputError(f"{src}: [metadata] field 'units' must be one of "
                         f"{', '.join(UNIT_SCALES)}, got {declared!r}")
    tables = _camera_tables(doc)
    if not tables:
        raise InputError(f"{src}: the file has no cameras ([cam_N] tables)")
    raw = [_table_camera(src, f"[{key}]", table, key, size) for key, table in tables]
    scale, unit = _unit_scale(src, units, [-R.T @ t for _, _, _, R, t, _ in raw], declared)
    wheres = [f"[{key}]" for key, _ in tables]
    cams = [_camera(src, where, name, K, dist, R, t * scale, wh)
            for where, (name, K, dist, R, t, wh) in zip(wheres, raw)]
    _check_names(src, cams, wheres)
    meta = {k: v for k, v in metadata.items() if k != "units"}
    return cams, {**meta, "source_units": unit}


# --------------------------------------------------------------------------------------------
# OpenCV FileStorage


def _read_opencv(src: str, path: Path, data: bytes, units: str,
                 size: tuple[int, int] | None) -> tuple[list[Camera], dict]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{src}: not UTF-8 text, so not an OpenCV FileStorage file") from None
    if not text.strip():
        raise InputError(f"{src}: the file is empty")
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        ok = fs.isOpened() and fs.root().isMap()
    except (cv2.error, SystemError) as exc:
        reason = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ else exc
        message = _one_line(reason).split(" error: ", 1)[-1]
        raise InputError(f"{src}: not a valid OpenCV FileStorage file ({message})") from None
    if not ok:
        raise InputError(f"{src}: not a valid OpenCV FileStorage file (no top-level map)")
    try:
        keys = set(fs.root().keys())
        if "M1" in keys or "M2" in keys:
            return _opencv_stereo(src, fs, keys, units, size)
        if "camera_matrix" in keys:
            return _opencv_single(src, path, fs, keys, size)
        raise InputError(f"{src}: the file has no cameras (no field 'camera_matrix' or 'M1')")
    finally:
        fs.release()


def _fs_value(src: str, fs, key: str):
    """A FileStorage node as a number, a nested list or an ndarray (None if absent)."""
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    return _node_value(src, node, key)


def _node_value(src: str, node, key: str):
    if node.isInt() or node.isReal():
        return node.real()
    if node.isSeq():
        return [_node_value(src, node.at(i), key) for i in range(node.size())]
    if node.isMap():
        try:
            m = node.mat()
        except cv2.error as exc:
            raise InputError(f"{src}: field {key!r} is not a valid matrix "
                             f"({_one_line(exc).split(' error: ', 1)[-1]})") from None
        if m is None:
            raise InputError(f"{src}: field {key!r} is a map, expected a matrix")
        return np.asarray(m, dtype=float)
    if node.isString():
        return node.string()
    raise InputError(f"{src}: field {key!r} has an unreadable value")


def _opencv_size(src: str, fs, keys: set[str], size: tuple[int, int] | None,
                 K: np.ndarray, where: str) -> tuple[int, int]:
    if "image_width" in keys or "image_height" in keys:
        for key in ("image_width", "image_height"):
            if key not in keys:
                raise _fail(src, "", f"has 'image_width' or 'image_height' but lacks field {key!r}")
        return _image_size([_fs_value(src, fs, "image_width"), _fs_value(src, fs, "image_height")],
                           src, "", "image_width/image_height")
    for key in ("image_size", "imageSize"):
        if key in keys:
            return _image_size(_fs_value(src, fs, key), src, "", key)
    if size is not None:
        return size
    w, h = (round(float(2 * K[i, 2] + 1)) for i in (0, 1))
    log.warning("%s: no image size in the file or given; estimating %s as %dx%d from the "
                "principal point (pass size=(w, h) to set it)", src, where, w, h)
    return w, h


def _opencv_single(src: str, path: Path, fs, keys: set[str],
                   size: tuple[int, int] | None) -> tuple[list[Camera], dict]:
    if "distortion_coefficients" not in keys:
        raise _fail(src, "", "lacks field 'distortion_coefficients'")
    K = _intrinsic_matrix(_fs_value(src, fs, "camera_matrix"), src, "", "camera_matrix")
    dist = _distortion(_fs_value(src, fs, "distortion_coefficients"), src, "",
                       "distortion_coefficients")
    name = path.name.split(".")[0] or "cam"
    wh = _opencv_size(src, fs, keys, size, K, f"camera {name!r}")
    return [_camera(src, "", name, K, dist, np.eye(3), np.zeros(3), wh)], {}


def _opencv_stereo(src: str, fs, keys: set[str], units: str,
                   size: tuple[int, int] | None) -> tuple[list[Camera], dict]:
    for key in ("M1", "D1", "M2", "D2"):
        if key not in keys:
            raise _fail(src, "", f"lacks field {key!r} (a stereo file needs M1, D1, M2, D2)")
    if ("R" in keys) != ("T" in keys):
        raise _fail(src, "", f"lacks field {'T' if 'R' in keys else 'R'!r} (R and T go together)")
    Ks = [_intrinsic_matrix(_fs_value(src, fs, f"M{i}"), src, "", f"M{i}") for i in (1, 2)]
    dists = [_distortion(_fs_value(src, fs, f"D{i}"), src, "", f"D{i}") for i in (1, 2)]
    R2, t2, unit = np.eye(3), np.zeros(3), None
    if "R" in keys:
        R2 = _rotation(_fs_value(src, fs, "R"), src, "", "R")
        t2 = _vector3(_fs_value(src, fs, "T"), src, "", "T")
        scale, unit = _unit_scale(src, units, [np.zeros(3), -R2.T @ t2])
        t2 = t2 * scale
    cams = []
    for i, (K, dist, R, t) in enumerate(zip(Ks, dists, (np.eye(3), R2), (np.zeros(3), t2)), 1):
        wh = _opencv_size(src, fs, keys, size, K, f"camera 'cam{i}'")
        cams.append(_camera(src, "", f"cam{i}", K, dist, R, t, wh))
    return cams, ({} if unit is None else {"source_units": unit})


# --------------------------------------------------------------------------------------------
# Qualisys QTM


def _natural_key(text: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def _attr(src: str, where: str, el: ET.Element, name: str, default: float | None = None) -> float:
    raw = el.get(name)
    if raw is None:
        if default is not None:
            return default
        raise _fail(src, where, f"<{el.tag}> lacks attribute {name!r}")
    try:
        value = float(raw)
    except ValueError:
        raise _fail(src, where, f"<{el.tag}> attribute {name!r} must be a number, "
                                f"got {raw!r}") from None
    if not math.isfinite(value):
        raise _fail(src, where, f"<{el.tag}> attribute {name!r} is not finite ({raw!r})")
    return value


def _child(src: str, where: str, el: ET.Element, tag: str) -> ET.Element:
    child = el.find(tag)
    if child is None:
        raise _fail(src, where, f"lacks element <{tag}>")
    return child


def _read_qualisys(src: str, root: ET.Element) -> tuple[list[Camera], dict]:
    """Cameras of a Qualisys QTM calibration export (``.qca.txt``).

    Conventions, as Pose2Sim's ``calibration.py`` (``read_qca`` and ``calib_qca_fun``, the
    ``convert_from = 'qualisys'`` path, binning factor 1) converts them:

    - ``<transform>``: ``x, y, z`` is the camera centre in the world, millimetres. With
      ``M = [[r11, r12, r13], [r21, r22, r23], [r31, r32, r33]]`` the rows of M are the Qualisys
      camera axes in world coordinates, so M is world to (Qualisys) camera. The Qualisys camera
      looks down its -z with y up; OpenCV's looks down +z with y down: a half turn about x,
      ``R = diag(1, -1, -1) @ M``, ``t = -R @ centre``.
    - ``<intrinsic>``: focal lengths and principal point are in 1/64 pixel of the sensor;
      ``fx = focalLengthU / 64``, ``cx = centerPointU / 64 - fov_video.left`` (and v, top): the
      principal point moves with the video window that crops the sensor.
    - Image size: the ``<fov_video>`` window, bounds inclusive, ``(right - left + 1, bottom - top
      + 1)``. For Pose2Sim's demo (``Calib.qca.txt``) that is 1088x1920 (portrait), the size of
      its cam03/cam04 videos (cam01/cam02 are 1080x1920).
    - Distortion ``(k1, k2, p1, p2, k3) = (radialDistortion1, radialDistortion2,
      tangentalDistortion1, tangentalDistortion2, radialDistortion3)``, taken as they are, in
      OpenCV's normalised-coordinate units. Here we differ from Pose2Sim, which divides all four
      by 64: a uniform factor cannot convert coefficients of r^2, r^4 and of first-order terms
      alike, and on the demo's checkerboard images (calibration/intrinsics) the unscaled
      coefficients straighten the board's rows while the divided ones are indistinguishable from
      no distortion (see tests/shared/test_rigfiles.py).
    - Cameras whose ``model`` names no video camera (marker-only cameras) and inactive ones
      (``active="0"``) are skipped; cameras are sorted by ``serial`` in natural order, like
      Pose2Sim, and named after it. ``viewrotation`` and ``skew`` are ignored (with a warning when
      non-zero).

    The world frame is the QTM lab frame, usually Z up (bapcast's own is Y up).
    """
    if root.tag == "calibration":
        cameras_el = root.find("cameras")
        if cameras_el is None:
            raise InputError(f"{src}: <calibration> lacks element <cameras>")
    elif root.tag == "cameras":
        cameras_el = root
    else:
        raise InputError(f"{src}: XML root <{root.tag}> is not a Qualisys <calibration>")
    found: list[tuple[str, Camera]] = []
    for i, el in enumerate(cameras_el.findall("camera")):
        serial = el.get("serial")
        if not serial:
            raise _fail(src, f"camera #{i + 1}", "<camera> lacks attribute 'serial'")
        where = f"camera {serial!r}"
        model = (el.get("model") or "none").strip().lower()
        if "video" not in model and model != "none":
            log.info("%s: skipping %s, model %r is not a video camera", src, where, model)
            continue
        if el.get("active", "1").strip() == "0":
            log.info("%s: skipping %s, not active", src, where)
            continue
        if _attr(src, where, el, "viewrotation", 0.0) != 0:
            log.warning("%s: %s has viewrotation=%s, which is ignored", src, where,
                        el.get("viewrotation"))
        fov = _child(src, where, el, "fov_video")
        left, right, top, bottom = (_attr(src, where, fov, k) for k in
                                    ("left", "right", "top", "bottom"))
        w, h = right - left + 1, bottom - top + 1
        if w != round(w) or h != round(h) or w <= 0 or h <= 0:
            raise _fail(src, where, f"<fov_video> window left={left:g} right={right:g} "
                                    f"top={top:g} bottom={bottom:g} is not a valid pixel window")
        tr = _child(src, where, el, "transform")
        centre = np.array([_attr(src, where, tr, k) for k in "xyz"]) / 1000.0
        M = np.array([[_attr(src, where, tr, f"r{r}{c}") for c in (1, 2, 3)] for r in (1, 2, 3)])
        M = _orthonormal(M, src, where, "<transform> r11..r33")
        intr = _child(src, where, el, "intrinsic")
        fx, fy, cu, cv = (_attr(src, where, intr, k) / QUALISYS_SUBPIXELS for k in
                          ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV"))
        if fx <= 0 or fy <= 0:
            raise _fail(src, where, f"<intrinsic> focal lengths must be positive, got "
                                    f"focalLengthU={fx * 64:g}, focalLengthV={fy * 64:g}")
        if _attr(src, where, intr, "skew", 0.0) != 0:
            log.warning("%s: %s has skew=%s, which is ignored", src, where, intr.get("skew"))
        K = np.array([[fx, 0.0, cu - left], [0.0, fy, cv - top], [0.0, 0.0, 1.0]])
        dist = np.array([_attr(src, where, intr, "radialDistortion1"),
                         _attr(src, where, intr, "radialDistortion2"),
                         _attr(src, where, intr, "tangentalDistortion1"),
                         _attr(src, where, intr, "tangentalDistortion2"),
                         _attr(src, where, intr, "radialDistortion3", 0.0)])
        R = np.diag([1.0, -1.0, -1.0]) @ M
        found.append((where, _camera(src, where, serial, K, dist, R, -R @ centre,
                                     (int(w), int(h)))))
    found.sort(key=lambda wc: _natural_key(wc[1].name))
    cams = [c for _, c in found]
    if not cams:
        raise InputError(f"{src}: the file has no (active video) cameras in <cameras>")
    _check_names(src, cams, [w for w, _ in found])
    return cams, {"source_units": "mm"}
