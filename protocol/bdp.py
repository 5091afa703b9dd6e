"""Body Definition Parameters (BDP): the body a stream's BAPs animate, as one binary message.

MPEG-4 carries body dimensions as the H-Anim joint centres of the body's scene graph; bapcast
sends just those: each joint's name and rest-pose centre, plus an optional height, a name, and
optional girths (per body segment, a multiplier of the generic body's radii).

Byte layout (big-endian)
------------------------
==========  =========  ====================================================================
size        field      meaning
==========  =========  ====================================================================
4           magic      ``b"BDP"`` and the version byte, 1
1           flags      bit 0: height present; bit 1: girths present; other bits zero
1 + n       name       length n (0..255), then n bytes of UTF-8
8           height     float64 metres, only with flag bit 0
2           J          number of joints, 1..256
J x (1+k)   joints     per joint: length k (1..64), then k ASCII bytes
J x 24      centres    J x 3 float64 metres (x, y, z per joint)
1           G          number of girths, 1..64 (only with flag bit 1)
G x (1+k+4) girths     per segment: length k (1..64), k ASCII bytes of its name, float32
                       multiplier (finite, 0.1..10)
2           crc        CRC-16/CCITT (``binascii.crc_hqx``, initial 0xFFFF) of all bytes before
==========  =========  ====================================================================
"""

from __future__ import annotations

import binascii
import math
import re
import struct
from dataclasses import dataclass

import numpy as np

from shared.errors import BitstreamError

MAGIC = b"BDP"
VERSION = 1
MAX_JOINTS = 256
MAX_JOINT_NAME = 64
MAX_NAME_BYTES = 255
MAX_BDP_BYTES = (4 + 1 + 1 + MAX_NAME_BYTES + 8 + 2 + MAX_JOINTS * (1 + MAX_JOINT_NAME + 24)
                 + 1 + 64 * (1 + MAX_JOINT_NAME + 4) + 2)

_FLAG_HEIGHT = 0x01
_FLAG_GIRTHS = 0x02
MAX_GIRTHS = 64
_JOINT_NAME = re.compile(r"[A-Za-z0-9_]{1,64}")


@dataclass(frozen=True, slots=True, eq=False)
class Bdp:
    """A body definition.

    Parameters
    ----------
    joint_names : tuple of str, length J
        H-Anim joint names (``"HumanoidRoot"``, ``"l_hip"``, ...), unique, 1..64 characters of
        ``A-Z a-z 0-9 _``; 1 <= J <= 256.
    centres : ndarray of shape (J, 3)
        Rest-pose joint centres in metres, H-Anim frame (+X the body's left, +Y up, +Z front).
        Stored as a read-only float64 copy.
    height : float or None
        Body height in metres, if known.
    name : str
        Free name of the body (at most 255 bytes of UTF-8).
    girths : mapping of str to float, or None
        Per body segment (``shared.body`` segment names), the multiplier of the generic body's
        radii; segments not named keep 1. Stored as a sorted tuple of (name, float32 value).
    """

    joint_names: tuple[str, ...]
    centres: np.ndarray
    height: float | None = None
    name: str = ""
    girths: object = None

    def __post_init__(self) -> None:
        names = self.joint_names
        if isinstance(names, str) or not all(isinstance(n, str) for n in names):
            raise ValueError("joint_names must be a sequence of str")
        names = tuple(names)
        if not 1 <= len(names) <= MAX_JOINTS:
            raise ValueError(f"joint_names must hold 1..{MAX_JOINTS} names, got {len(names)}")
        bad = [n for n in names if not _JOINT_NAME.fullmatch(n)]
        if bad:
            raise ValueError(f"joint_names must be 1-64 characters of A-Z a-z 0-9 _, got {bad[0]!r}")
        if len(set(names)) != len(names):
            raise ValueError("joint_names must be unique")
        centres = np.array(self.centres, dtype=np.float64)
        if centres.shape != (len(names), 3):
            raise ValueError(f"centres must have shape ({len(names)}, 3), got {centres.shape}")
        if not np.all(np.isfinite(centres)):
            raise ValueError("centres must be finite")
        centres.setflags(write=False)
        height = self.height
        if height is not None:
            if isinstance(height, bool) or not isinstance(height, (int, float, np.floating,
                                                                   np.integer)):
                raise ValueError(f"height must be a float or None, got {type(height).__name__}")
            height = float(height)
            if not math.isfinite(height) or height <= 0:
                raise ValueError(f"height must be finite and positive, got {height}")
        if not isinstance(self.name, str):
            raise TypeError(f"name must be a str, got {type(self.name).__name__}")
        if len(self.name.encode("utf-8")) > MAX_NAME_BYTES:
            raise ValueError(f"name must be at most {MAX_NAME_BYTES} bytes of UTF-8")
        girths = self.girths
        if girths is not None:
            items = sorted(dict(girths).items())
            if not 1 <= len(items) <= MAX_GIRTHS:
                raise ValueError(f"girths must name 1..{MAX_GIRTHS} segments, got {len(items)}")
            checked = []
            for seg, g in items:
                if not isinstance(seg, str) or not _JOINT_NAME.fullmatch(seg):
                    raise ValueError(f"girths: bad segment name {seg!r}")
                g = float(np.float32(g))
                if not (math.isfinite(g) and 0.1 <= g <= 10):
                    raise ValueError(f"girths[{seg!r}] must be within 0.1..10, got {g}")
                checked.append((seg, g))
            girths = tuple(checked)
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "height", height)
        object.__setattr__(self, "girths", girths)

    def girth_map(self) -> dict[str, float] | None:
        """The girths as a dict (segment -> multiplier), or None when the BDP has none."""
        return None if self.girths is None else dict(self.girths)

    def centre(self, joint: str) -> np.ndarray:
        """Centre of one joint, ndarray of shape (3,); ``ValueError`` if the joint is absent."""
        try:
            return self.centres[self.joint_names.index(joint)]
        except ValueError:
            raise ValueError(f"joint {joint!r} is not in this BDP") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Bdp):
            return NotImplemented
        return (self.joint_names == other.joint_names and self.height == other.height
                and self.name == other.name and np.array_equal(self.centres, other.centres)
                and self.girths == other.girths)

    def __hash__(self) -> int:
        return hash((self.joint_names, self.height, self.name, self.centres.tobytes(),
                     self.girths))

    def to_bytes(self) -> bytes:
        """The message; see the module docstring for its layout."""
        out = bytearray(MAGIC)
        out.append(VERSION)
        out.append((_FLAG_HEIGHT if self.height is not None else 0)
                   | (_FLAG_GIRTHS if self.girths is not None else 0))
        name = self.name.encode("utf-8")
        out.append(len(name))
        out += name
        if self.height is not None:
            out += struct.pack(">d", self.height)
        out += struct.pack(">H", len(self.joint_names))
        for joint in self.joint_names:
            raw = joint.encode("ascii")
            out.append(len(raw))
            out += raw
        out += self.centres.astype(">f8").tobytes()
        if self.girths is not None:
            out.append(len(self.girths))
            for seg, g in self.girths:
                raw = seg.encode("ascii")
                out.append(len(raw))
                out += raw
                out += struct.pack(">f", g)
        out += binascii.crc_hqx(bytes(out), 0xFFFF).to_bytes(2, "big")
        return bytes(out)

    @classmethod
    def from_bytes(cls, data: bytes) -> Bdp:
        """Read a message; any malformed input raises ``BitstreamError``."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise BitstreamError(f"BDP must be bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) > MAX_BDP_BYTES:
            raise BitstreamError(f"BDP of {len(data)} bytes exceeds {MAX_BDP_BYTES}")
        if len(data) < 4 + 1 + 1 + 2 + 2:
            raise BitstreamError(f"BDP of {len(data)} bytes is too short")
        if data[:3] != MAGIC:
            raise BitstreamError("not a BDP message")
        if data[3] != VERSION:
            raise BitstreamError(f"unsupported BDP version {data[3]}")
        end = len(data) - 2
        if binascii.crc_hqx(data[:end], 0xFFFF) != int.from_bytes(data[end:], "big"):
            raise BitstreamError("BDP checksum mismatch")
        reader = _Reader(data, 4, end)
        flags = reader.byte()
        if flags & ~(_FLAG_HEIGHT | _FLAG_GIRTHS):
            raise BitstreamError("reserved BDP flag bits are set")
        try:
            name = reader.take(reader.byte()).decode("utf-8")
        except UnicodeDecodeError:
            raise BitstreamError("BDP name is not UTF-8") from None
        height = struct.unpack(">d", reader.take(8))[0] if flags & _FLAG_HEIGHT else None
        count = int.from_bytes(reader.take(2), "big")
        if not 1 <= count <= MAX_JOINTS:
            raise BitstreamError(f"BDP joint count {count} out of 1..{MAX_JOINTS}")
        joints = []
        for _ in range(count):
            raw = reader.take(reader.byte())
            joint = raw.decode("ascii", errors="replace")
            if not _JOINT_NAME.fullmatch(joint):
                raise BitstreamError(f"bad BDP joint name {raw!r}")
            joints.append(joint)
        centres = np.frombuffer(reader.take(count * 24), dtype=">f8").reshape(count, 3)
        girths = None
        if flags & _FLAG_GIRTHS:
            n = reader.byte()
            if not 1 <= n <= MAX_GIRTHS:
                raise BitstreamError(f"BDP girth count {n} out of 1..{MAX_GIRTHS}")
            girths = {}
            for _ in range(n):
                raw = reader.take(reader.byte())
                seg = raw.decode("ascii", errors="replace")
                if not _JOINT_NAME.fullmatch(seg) or seg in girths:
                    raise BitstreamError(f"bad BDP girth segment {raw!r}")
                girths[seg] = struct.unpack(">f", reader.take(4))[0]
        if reader.pos != end:
            raise BitstreamError(f"{end - reader.pos} unexpected bytes after the BDP centres")
        try:
            return cls(tuple(joints), centres.astype(np.float64), height, name, girths)
        except ValueError as exc:  # duplicates, non-finite values, bad height
            raise BitstreamError(f"invalid BDP: {exc}") from None


class _Reader:
    __slots__ = ("data", "end", "pos")

    def __init__(self, data: bytes, pos: int, end: int) -> None:
        self.data, self.pos, self.end = data, pos, end

    def take(self, n: int) -> bytes:
        if self.end - self.pos < n:
            raise BitstreamError("truncated BDP")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def byte(self) -> int:
        return self.take(1)[0]
