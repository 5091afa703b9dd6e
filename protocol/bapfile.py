"""MPEG-4 BAP text files (``.bap``, versions 3.1 and 3.2): reading, writing, one-line errors.

The format, as the players and writers that handle it show (VRENG ``src/model/bap.cpp``, the
visage|SDK encoder, GRETA's ``AnimationParametersFrame``; see ``../shared/research/bba.md``
section 2), is line based, tokens separated by blanks:

- line 1, the header: ``<version> <name> <fps> <nframes>``, e.g. ``3.2 sit.bap 10 19``;
- then two lines per frame: a **mask line** of 0/1 flags, flag ``k`` (1-based) for BAP id ``k``,
  and a **values line**: the frame number followed by one integer per set flag, in id order.
- Lines whose first non-blank character is ``#`` are comments (VRENG's ``pivot.bap`` starts with
  one).

Versions 3.1 and 3.2 share the layout; VRENG (``bap.hpp``) reads both with 186 flags and
differs only in the unit of the rotation values: 3.1 is 1e-5 rad (``BAPV31_DIV 1745``, i.e.
pi*1e5/180 per degree), 3.2 is 1e5 = 180 degrees (``BAPV32_DIV 555``), i.e. pi*1e-5 rad per
unit; translations (BAPs 181-183) are read unscaled in both. That reading of 3.2 is VRENG's and
was not checked against the standard's text, but it fits VRENG's own files: ``sit.bap`` (3.2)
ends at hip and knee flexion 50000 (90 degrees, sitting), ``no.bap`` (3.1) shakes the head by
vc1 torsion 63000 (0.63 rad, 36 degrees). **This module does not convert**: frame values are
the integers of the file, and :attr:`BapFile.rotation_unit` gives their unit, so a 3.2 file
reads and writes back unchanged.

Mask lines hold 186 flags in VRENG's files (the standard BAPs only), 295 in GRETA's
(ids 1-295) and 296 in visage|SDK's (all BAPs); all three are read. Every mask line of a file
must have the same count. The writer writes 186 flags when no frame uses an extension BAP
(187-296), as VRENG reads no more, and 296 otherwise, unless :attr:`BapFile.num_flags` says
otherwise (the reader sets it to the file's count, so a file read and written keeps its layout).

Decisions:

- Timing: a frame's ``pts`` is ``round(i * 1e6 / fps)`` microseconds for the ``i``-th frame of
  the file (0-based). Frame numbers must be integers but are not used for timing, so they may
  start anywhere; numbers that do not count up by one from the first are accepted with a
  :class:`BapFileWarning` (``strict=True``: an error). The writer numbers frames 0, 1, 2, ...
  and does not store ``pts``: what reads back is the index-based ``pts``.
- Header frame count: a file holding more or fewer frames than its header declares is read
  with a :class:`BapFileWarning` (``strict=True``: an error). GRETA's ``BAPFileWriter`` appends
  frames to an existing file without rewriting the header, and VRENG uses the count only to
  stop playing, so real files may disagree with it. A file that ends between a mask line and
  its values line is always an error (truncated).
- Tolerated, as real files have them: CRLF or CR line ends, a UTF-8 byte-order mark, tabs,
  leading and trailing blanks, blank and comment lines anywhere (blank lines are not a frame
  boundary: lines pair up as mask, values in order), ``-0`` and ``+5``.
- Errors: :class:`~shared.errors.InputError`, one line: ``<file>, line <n>: <what is wrong>``,
  for a bad header, an unknown version (anything but 3.1 and 3.2, e.g. GRETA's 2.1), a mask
  line with a wrong number of flags or a flag other than 0/1, a values line whose count does
  not match its mask, a non-integer value or frame number, a value outside int32, a truncated
  file.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.bap_table import NUM_BAPS, NUM_STANDARD_BAPS
from protocol.frames import BapFrame
from shared.errors import InputError

VERSIONS: tuple[str, ...] = ("3.1", "3.2")
"""The versions read and written."""

FLAG_COUNTS: tuple[int, ...] = (NUM_STANDARD_BAPS, NUM_BAPS - 1, NUM_BAPS)
"""Mask line lengths read: 186 (VRENG), 295 (GRETA), 296 (visage|SDK)."""

ROTATION_UNITS: dict[str, float] = {"3.1": 1e-5, "3.2": math.pi * 1e-5}
"""Radians per value unit of the rotation BAPs, per version, as VRENG reads them (module doc)."""

_INT = re.compile(r"[+-]?[0-9]+")
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1


class BapFileWarning(UserWarning):
    """A .bap file was read although it disagrees with itself (frame count, frame numbers)."""


@dataclass(frozen=True)
class BapFile:
    """One .bap file.

    Parameters
    ----------
    version : str
        ``"3.1"`` or ``"3.2"``; it sets the unit of the rotation values (:attr:`rotation_unit`).
    name : str
        The header's name field (VRENG's files give their file name); no blanks.
    fps : float
        Frames per second, finite and positive.
    frames : list of BapFrame
        In file order; values are the file's integers, ``pts`` is ``round(i * 1e6 / fps)``.
    num_flags : int or None
        Mask line length to write (186, 295 or 296); None picks 186 when every mask lies within
        the standard BAPs, else 296. The reader sets the file's count. Not compared by ``==``.
    """

    version: str
    name: str
    fps: float
    frames: list[BapFrame]
    num_flags: int | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.version not in VERSIONS:
            raise ValueError(f"version must be one of {', '.join(VERSIONS)}, got {self.version!r}")
        if not isinstance(self.name, str) or not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f"name must be a non-empty string without blanks, got {self.name!r}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, (int, float, np.number)) \
                or not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a finite positive number, got {self.fps!r}")
        object.__setattr__(self, "fps", float(self.fps))
        frames = list(self.frames)
        for i, frame in enumerate(frames):
            if not isinstance(frame, BapFrame):
                raise TypeError(f"frames[{i}] must be a BapFrame, got {type(frame).__name__}")
        object.__setattr__(self, "frames", frames)
        if self.num_flags is not None and self.num_flags not in FLAG_COUNTS:
            raise ValueError(f"num_flags must be None or one of "
                             f"{', '.join(map(str, FLAG_COUNTS))}, got {self.num_flags!r}")

    @property
    def rotation_unit(self) -> float:
        """Radians per value unit of the rotation BAPs: 1e-5 for 3.1, pi*1e-5 for 3.2 (VRENG's
        reading; translations and extension BAPs are not scaled by version)."""
        return ROTATION_UNITS[self.version]


def frame_pts(index: int, fps: float) -> int:
    """Presentation time in microseconds of the ``index``-th frame (0-based) at ``fps``."""
    return round(index * 1_000_000 / fps)


# --------------------------------------------------------------------------------------------
# Reading


def read_bap(path_or_text: str | os.PathLike | bytes, *, strict: bool = False) -> BapFile:
    """Read a .bap file.

    Parameters
    ----------
    path_or_text : str, PathLike or bytes
        A path (a ``PathLike``, or a ``str`` without line breaks), the file's text (a ``str``
        with a line break) or its bytes (UTF-8).
    strict : bool
        Turn the :class:`BapFileWarning` cases (frame count or frame numbers disagreeing with
        the header) into errors.

    Raises
    ------
    InputError
        The file cannot be read, is not UTF-8 text or is malformed (one line: file, line, what).
    """
    if isinstance(path_or_text, (bytes, bytearray, memoryview)):
        return parse_bap(_decode(bytes(path_or_text), "<bytes>"), source="<bytes>", strict=strict)
    if isinstance(path_or_text, str) and ("\n" in path_or_text or "\r" in path_or_text):
        return parse_bap(path_or_text, strict=strict)
    if not isinstance(path_or_text, (str, os.PathLike)):
        raise TypeError(f"path_or_text must be a path, str or bytes, "
                        f"got {type(path_or_text).__name__}")
    path = Path(path_or_text)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the .bap file ({exc.strerror or exc})") from None
    return parse_bap(_decode(data, str(path)), source=str(path), strict=strict)


def _decode(data: bytes, source: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: not a text file (byte {exc.start} is not UTF-8)") from None


def parse_bap(text: str, *, source: str = "<text>", strict: bool = False) -> BapFile:
    """Parse the text of a .bap file; ``source`` names it in messages. See :func:`read_bap`."""
    lines = [(n, line.split()) for n, line in enumerate(text.lstrip("\ufeff").splitlines(), 1)]
    lines = [(n, toks) for n, toks in lines if toks and not toks[0].startswith("#")]

    def error(line: int, message: str) -> InputError:
        return InputError(f"{source}, line {line}: {message}")

    def warn(line: int, message: str) -> None:
        if strict:
            raise error(line, message)
        warnings.warn(f"{source}, line {line}: {message}", BapFileWarning, stacklevel=3)

    if not lines:
        raise InputError(f"{source}, line 1: bad header: the file is empty, expected "
                         f"'<version> <name> <fps> <nframes>'")
    header_line, header = lines[0]
    version, name, fps, declared = _parse_header(header, header_line, error)

    frames: list[BapFrame] = []
    num_flags: int | None = None
    flags_line = 0
    renumbered = False
    first_number = 0
    for k in range(1, len(lines), 2):
        mask_line, flags = lines[k]
        if num_flags is None:
            if len(flags) not in FLAG_COUNTS:
                raise error(mask_line, f"mask line has {len(flags)} flags, expected "
                                       f"{', '.join(map(str, FLAG_COUNTS[:-1]))} or "
                                       f"{FLAG_COUNTS[-1]} (one per BAP id)")
            num_flags, flags_line = len(flags), mask_line
        elif len(flags) != num_flags:
            raise error(mask_line, f"mask line has {len(flags)} flags, expected {num_flags} "
                                   f"as on line {flags_line}")
        for j, flag in enumerate(flags):
            if flag not in ("0", "1"):
                raise error(mask_line, f"mask flag {j + 1} is '{flag[:20]}', expected 0 or 1")
        if k + 1 >= len(lines):
            raise error(mask_line, f"the file ends after the mask line of frame {len(frames)}, "
                                   f"its values line is missing (truncated file?)")
        values_line, toks = lines[k + 1]
        ids = [j for j, flag in enumerate(flags) if flag == "1"]
        if len(toks) - 1 != len(ids):
            hint = ""
            if len(toks) == num_flags and all(t in ("0", "1") for t in toks):
                hint = " (a mask line where the values line should be?)"
            raise error(values_line, f"frame {len(frames)} has {len(toks) - 1} values after its "
                                     f"frame number, its mask (line {mask_line}) sets "
                                     f"{len(ids)}{hint}")
        if not _INT.fullmatch(toks[0]):
            raise error(values_line, f"frame number '{toks[0][:20]}' is not an integer")
        number = int(toks[0])
        if not frames:
            first_number = number
        elif not renumbered and number != first_number + len(frames):
            renumbered = True
            warn(values_line, f"frame number {number} where {first_number + len(frames)} was "
                              f"expected; frames are timed by their order, not their numbers")
        values = np.zeros(NUM_BAPS, dtype=np.int32)
        mask = np.zeros(NUM_BAPS, dtype=bool)
        for j, tok in zip(ids, toks[1:]):
            if not _INT.fullmatch(tok):
                raise error(values_line, f"value '{tok[:20]}' of BAP {j + 1} is not an integer")
            value = int(tok)
            if not _INT32_MIN <= value <= _INT32_MAX:
                raise error(values_line, f"value {tok[:20]} of BAP {j + 1} is outside int32")
            values[j] = value
        mask[ids] = True
        frames.append(BapFrame(values, mask, frame_pts(len(frames), fps)))

    if len(frames) != declared:
        hint = " (truncated file?)" if len(frames) < declared else ""
        warn(header_line, f"the header declares {declared} frames, the file holds "
                          f"{len(frames)}{hint}")
    return BapFile(version, name, fps, frames, num_flags)


def _parse_header(toks: list[str], line: int, error) -> tuple[str, str, float, int]:
    if len(toks) != 4:
        raise error(line, f"bad header: expected '<version> <name> <fps> <nframes>', got "
                          f"{len(toks)} fields ('{' '.join(toks)[:40]}')")
    version, name, fps_text, count_text = toks
    if version not in VERSIONS:
        raise error(line, f"unknown .bap version '{version[:20]}', expected "
                          f"{' or '.join(VERSIONS)}")
    try:
        fps = float(fps_text)
    except ValueError:
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        raise error(line, f"bad header: fps must be a positive number, got '{fps_text[:20]}'")
    if not count_text.isascii() or not count_text.isdigit():
        raise error(line, f"bad header: the frame count must be a non-negative integer, got "
                          f"'{count_text[:20]}'")
    return version, name, fps, int(count_text)


# --------------------------------------------------------------------------------------------
# Writing


def format_bap(bapfile: BapFile) -> str:
    """The text of ``bapfile`` as a .bap file (LF line ends, frames numbered from 0).

    Values outside a frame's mask are not written (they read back as 0); ``pts`` is not written
    (it reads back as ``round(i * 1e6 / fps)``).

    Raises
    ------
    ValueError
        A frame sets a mask bit beyond ``bapfile.num_flags``.
    """
    used = max((int(np.flatnonzero(f.mask)[-1]) + 1 for f in bapfile.frames if f.mask.any()),
               default=0)
    num_flags = bapfile.num_flags
    if num_flags is None:
        num_flags = NUM_STANDARD_BAPS if used <= NUM_STANDARD_BAPS else NUM_BAPS
    elif used > num_flags:
        raise ValueError(f"a frame uses BAP {used}, beyond the {num_flags} mask flags the file "
                         f"is to have (num_flags)")
    fps = bapfile.fps
    fps_text = str(int(fps)) if fps.is_integer() and abs(fps) < 2**53 else repr(fps)
    out = [f"{bapfile.version} {bapfile.name} {fps_text} {len(bapfile.frames)}"]
    for i, frame in enumerate(bapfile.frames):
        mask = frame.mask[:num_flags]
        out.append(" ".join("1" if bit else "0" for bit in mask))
        out.append(" ".join([str(i), *map(str, frame.values[:num_flags][mask].tolist())]))
    return "\n".join(out) + "\n"


def write_bap(bapfile: BapFile, path: str | os.PathLike) -> None:
    """Write ``bapfile`` to ``path`` (:func:`format_bap`), atomically: a temporary file in the
    same folder, then a rename over ``path``."""
    text = format_bap(bapfile)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
