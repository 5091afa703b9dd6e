"""Body Definition Parameters (BDP): the body a stream's BAPs animate, as one binary message.

MPEG-4 carries body dimensions as the H-Anim joint centres of the body's scene graph; bapcast
sends just those: each joint's name and rest-pose centre, plus an optional height, a name,
optional girths (per body segment, a multiplier of the generic body's radii) and an optional
texture: the subject's appearance as a grey atlas in ``shared.body.build_body``'s uv layout
(lossy WebP or baseline JPEG), taken from the cameras with the lighting baked in
(``encoder.texture``).

Byte layout (big-endian)
------------------------
==========  =========  ====================================================================
size        field      meaning
==========  =========  ====================================================================
4           magic      ``b"BDP"`` and the version byte, 1
1           flags      bit 0: height present; bit 1: girths present; bit 2: texture present;
                       other bits zero
1 + n       name       length n (0..255), then n bytes of UTF-8
8           height     float64 metres, only with flag bit 0
2           J          number of joints, 1..256
J x (1+k)   joints     per joint: length k (1..64), then k ASCII bytes
J x 24      centres    J x 3 float64 metres (x, y, z per joint)
1           G          number of girths, 1..64 (only with flag bit 1)
G x (1+k+4) girths     per segment: length k (1..64), k ASCII bytes of its name, float32
                       multiplier (finite, 0.1..10)
1           format     texture format (only with flag bit 2): 1 = baseline JPEG, 2 = lossy
                       WebP (RIFF, one ``VP8 `` key frame)
4           n          texture bytes, 1..``MAX_TEXTURE_BYTES``
n           texture    the JPEG (SOI to EOI) or the WebP file, an atlas of 8..4096 px a side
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
MAX_TEXTURE_BYTES = 1 << 20
TEXTURE_JPEG = 1
TEXTURE_WEBP = 2
MAX_BDP_BYTES = (4 + 1 + 1 + MAX_NAME_BYTES + 8 + 2 + MAX_JOINTS * (1 + MAX_JOINT_NAME + 24)
                 + 1 + 64 * (1 + MAX_JOINT_NAME + 4) + 1 + 4 + MAX_TEXTURE_BYTES + 2)

_FLAG_HEIGHT = 0x01
_FLAG_GIRTHS = 0x02
_FLAG_TEXTURE = 0x04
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
    texture : bytes or None
        The subject's texture atlas as a lossy WebP or a baseline JPEG file (see
        :func:`decode_texture`), or None.
    """

    joint_names: tuple[str, ...]
    centres: np.ndarray
    height: float | None = None
    name: str = ""
    girths: object = None
    texture: bytes | None = None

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
        texture = self.texture
        if texture is not None:
            if not isinstance(texture, (bytes, bytearray, memoryview)):
                raise TypeError(f"texture must be WebP or JPEG bytes, got "
                                f"{type(texture).__name__}")
            texture = bytes(texture)
            try:
                decode_texture(texture)
            except BitstreamError as exc:
                raise ValueError(f"texture: {exc}") from None
        object.__setattr__(self, "texture", texture)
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
                and self.girths == other.girths and self.texture == other.texture)

    def __hash__(self) -> int:
        return hash((self.joint_names, self.height, self.name, self.centres.tobytes(),
                     self.girths, self.texture))

    def texture_image(self) -> np.ndarray | None:
        """The texture atlas (H, W) uint8, or None when the BDP carries none."""
        return None if self.texture is None else decode_texture(self.texture)

    def to_bytes(self) -> bytes:
        """The message; see the module docstring for its layout."""
        out = bytearray(MAGIC)
        out.append(VERSION)
        out.append((_FLAG_HEIGHT if self.height is not None else 0)
                   | (_FLAG_GIRTHS if self.girths is not None else 0)
                   | (_FLAG_TEXTURE if self.texture is not None else 0))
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
        if self.texture is not None:
            out.append(texture_format(self.texture))
            out += struct.pack(">I", len(self.texture))
            out += self.texture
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
        if flags & ~(_FLAG_HEIGHT | _FLAG_GIRTHS | _FLAG_TEXTURE):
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
        texture = None
        if flags & _FLAG_TEXTURE:
            fmt = reader.byte()
            if fmt not in (TEXTURE_JPEG, TEXTURE_WEBP):
                raise BitstreamError(f"unknown BDP texture format {fmt}")
            n = int.from_bytes(reader.take(4), "big")
            if not 1 <= n <= MAX_TEXTURE_BYTES:
                raise BitstreamError(f"BDP texture of {n} bytes out of 1..{MAX_TEXTURE_BYTES}")
            texture = reader.take(n)  # checked by decode_texture in __post_init__
            if texture_format(texture) != fmt:
                raise BitstreamError(f"BDP texture format {fmt} does not match its bytes")
        if reader.pos != end:
            raise BitstreamError(f"{end - reader.pos} unexpected bytes after the BDP centres")
        try:
            return cls(tuple(joints), centres.astype(np.float64), height, name, girths,
                       texture)
        except ValueError as exc:  # duplicates, non-finite values, bad height
            raise BitstreamError(f"invalid BDP: {exc}") from None


MIN_TEXTURE_SIDE = 8
MAX_TEXTURE_SIDE = 4096


def texture_format(data: bytes) -> int:
    """The BDP texture format of ``data`` by its signature: :data:`TEXTURE_WEBP` for a RIFF
    WebP file, :data:`TEXTURE_JPEG` otherwise (:func:`decode_texture` checks the rest)."""
    data = bytes(data[:12])
    return TEXTURE_WEBP if data[:4] == b"RIFF" and data[8:12] == b"WEBP" else TEXTURE_JPEG


def decode_texture(data: bytes) -> np.ndarray:
    """A BDP texture (lossy WebP or baseline JPEG bytes) as a grey atlas (H, W) uint8;
    anything that is not such a file of 8..4096 px a side raises ``BitstreamError`` (the
    size is read from the header before decoding: a tiny file may declare a huge image)."""
    import cv2

    data = bytes(data)
    if len(data) > MAX_TEXTURE_BYTES:
        raise BitstreamError(f"texture of {len(data)} bytes exceeds {MAX_TEXTURE_BYTES}")
    if texture_format(data) == TEXTURE_WEBP:
        kind = "WebP"
        width, height = _webp_size(data)
    else:
        kind = "JPEG"
        if len(data) < 4 or data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
            raise BitstreamError("texture is not a WebP or a JPEG (no JPEG start or end "
                                 "marker)")
        width, height = _jpeg_size(data)
    if not all(MIN_TEXTURE_SIDE <= n <= MAX_TEXTURE_SIDE for n in (width, height)):
        raise BitstreamError(f"texture of {width}x{height} px is out of "
                             f"{MIN_TEXTURE_SIDE}..{MAX_TEXTURE_SIDE} a side")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != (height, width):
        raise BitstreamError(f"texture {kind} does not decode")
    return img


def _webp_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a lossy WebP file's VP8 key frame header (``BitstreamError`` for
    anything else: another chunk first, sizes that disagree with the data, no key frame)."""
    if len(data) < 30:
        raise BitstreamError(f"texture WebP of {len(data)} bytes is too short")
    riff = int.from_bytes(data[4:8], "little")
    if riff + 8 != len(data):
        raise BitstreamError(f"texture WebP's RIFF size {riff} does not match its "
                             f"{len(data)} bytes")
    if data[12:16] != b"VP8 ":
        raise BitstreamError(f"texture WebP chunk {data[12:16]!r} is not a lossy VP8 frame")
    chunk = int.from_bytes(data[16:20], "little")
    if not chunk <= len(data) - 20 <= chunk + 1:  # chunks are padded to an even size
        raise BitstreamError(f"texture WebP's VP8 chunk of {chunk} bytes does not fit")
    if data[20] & 1 or data[23:26] != b"\x9d\x01\x2a":
        raise BitstreamError("texture WebP does not start with a VP8 key frame")
    return (int.from_bytes(data[26:28], "little") & 0x3FFF,
            int.from_bytes(data[28:30], "little") & 0x3FFF)


_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame segment (``BitstreamError`` if none)."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            break
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2:
            break
        if marker in _SOF:
            if length < 7 or pos + 9 > len(data):
                break
            return (int.from_bytes(data[pos + 7:pos + 9], "big"),
                    int.from_bytes(data[pos + 5:pos + 7], "big"))
        if marker == 0xDA:  # start of scan before any frame header
            break
        pos += 2 + length
    raise BitstreamError("texture JPEG has no frame header")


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
