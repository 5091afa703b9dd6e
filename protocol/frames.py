"""BAP frames and packets: the values a codec takes and gives, and the bytes it puts on the wire.

The pair mirrors PyAV's ``VideoFrame``/``Packet``: an encoder turns a :class:`BapFrame` into a
list of :class:`BapPacket`, a decoder turns packet bytes back into a list of frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.bap_table import NUM_BAPS

_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1
_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1


def _frozen_copy(array: np.ndarray) -> np.ndarray:
    out = np.array(array, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class BapFrame:
    """One body pose as MPEG-4 BAP values.

    Parameters
    ----------
    values : ndarray of shape (296,), integer
        BAP values in BAP units (rotations in 1e-5 rad, translations in 1e-5 m); ``values[i]``
        belongs to BAP id ``i + 1``. Stored as a read-only int32 copy.
    mask : ndarray of shape (296,), bool
        Which BAPs the frame carries; values outside the mask mean nothing (decoders give 0).
        Stored as a read-only bool copy.
    pts : int
        Presentation timestamp in microseconds.
    """

    values: np.ndarray
    mask: np.ndarray
    pts: int

    def __post_init__(self) -> None:
        values = np.asarray(self.values)
        if values.shape != (NUM_BAPS,):
            raise ValueError(f"values must have shape ({NUM_BAPS},), got {values.shape}")
        if values.dtype != np.int32:
            if not np.issubdtype(values.dtype, np.integer):
                raise ValueError(f"values must be integers (BAP units), got dtype {values.dtype}")
            if values.size and (values.min() < _INT32_MIN or values.max() > _INT32_MAX):
                raise ValueError("values must fit in int32")
        mask = np.asarray(self.mask)
        if mask.shape != (NUM_BAPS,):
            raise ValueError(f"mask must have shape ({NUM_BAPS},), got {mask.shape}")
        if mask.dtype != np.bool_:
            raise ValueError(f"mask must be a bool array, got dtype {mask.dtype}")
        if isinstance(self.pts, bool) or not isinstance(self.pts, (int, np.integer)) \
                or not _INT64_MIN <= self.pts <= _INT64_MAX:
            raise ValueError(f"pts must be an int64 (microseconds), got {self.pts!r}")
        object.__setattr__(self, "values", _frozen_copy(values.astype(np.int32, copy=False)))
        object.__setattr__(self, "mask", _frozen_copy(mask))
        object.__setattr__(self, "pts", int(self.pts))

    @property
    def num_masked(self) -> int:
        """Number of BAPs the frame carries."""
        return int(np.count_nonzero(self.mask))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BapFrame):
            return NotImplemented
        return (self.pts == other.pts and np.array_equal(self.mask, other.mask)
                and np.array_equal(self.values, other.values))

    def __hash__(self) -> int:
        return hash((self.pts, self.mask.tobytes(), self.values.tobytes()))


@dataclass(frozen=True, slots=True)
class BapPacket:
    """One coded frame as it travels.

    Parameters
    ----------
    data : bytes
        The whole packet, header and checksum included (see ``protocol.codec``).
    pts : int
        Presentation timestamp of the frame it carries, microseconds.
    seq : int
        Sequence number as on the wire, 0..65535 (it wraps).
    is_keyframe : bool
        True for an intra frame, which a decoder can start from.
    """

    data: bytes
    pts: int
    seq: int
    is_keyframe: bool

    def __post_init__(self) -> None:
        if isinstance(self.data, (bytearray, memoryview)):
            object.__setattr__(self, "data", bytes(self.data))
        if not isinstance(self.data, bytes):
            raise TypeError(f"data must be bytes, got {type(self.data).__name__}")
        for name in ("pts", "seq"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or not _INT64_MIN <= value <= _INT64_MAX:
                raise ValueError(f"{name} must be an int64, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not 0 <= self.seq <= 0xFFFF:
            raise ValueError(f"seq must be in 0..65535, got {self.seq}")
        if not isinstance(self.is_keyframe, (bool, np.bool_)):
            raise TypeError(f"is_keyframe must be a bool, got {type(self.is_keyframe).__name__}")
        object.__setattr__(self, "is_keyframe", bool(self.is_keyframe))

    @property
    def size(self) -> int:
        """Packet size in bytes."""
        return len(self.data)

    def __bytes__(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)
