"""BAP packets and the coding modes: ``bapcast`` and ``bapcast-dct`` (the project's) and ``mpeg4``
(the standard's).

The packet header is the project's for every mode; the payload is the mode's. :class:`BapEncoder`
codes one mode (``mode="bapcast"``, ``"bapcast-dct"`` or ``"mpeg4"``); :class:`BapDecoder`
decodes any, as each packet's header says. The ``mpeg4`` payload is described in
:mod:`protocol.mpeg4`, the ``bapcast-dct`` payload (each packet's frames as one block, a DCT
along time per BAP, with the ``bapcast`` steps, binarisation and arithmetic coder) in
:mod:`protocol.dct`; this module holds the header and the ``bapcast`` mode.

Quantiser (``bapcast``)
-----------------------
BAP ``i`` at quantiser ``quant`` (1..31) has a step in BAP units from MPEG-4's 32-entry scale
table ``SCALE``; ``quant = 0`` means lossless (step 1). With the standard's steps it is
``BQP[i] * SCALE[quant]`` (``protocol.bap_table``). With the **lever** steps (the default) a
skeleton BAP's step is ``SCALE[quant] * 128 * 250 mm / lever_i`` instead, ``lever_i`` the RMS
displacement of the H-Anim body's joints and end sites per radian of that BAP (1000 mm for a
translation; see :data:`LEVER_REFERENCE_MM`): every step then moves the joints about equally,
which is what the codec error (MPJPE) measures; at equal MPJPE it needs about a quarter fewer
payload bits than the standard's steps on CMU walks. A value ``v`` becomes the index
``q = rint(v / step)``, clamped so that ``q * step`` fits in int32, and is rebuilt as
``q * step``: the error is at most half a step.

Prediction (closed loop)
------------------------
Intra frames code the indices ``q`` themselves. Inter frames code ``q - p``, where ``p`` is
predicted from the indices the decoder rebuilt from earlier frames since the last intra frame, so
encoder and decoder hold the same state and nothing drifts. With the ``adaptive`` flag, ``p``
is, per BAP, whichever of ``q1`` (previous), ``2 q1 - q2`` (linear), ``q1 + (q1 - q2) // 2``
(damped) and ``3 q1 - 3 q2 + q3`` (quadratic) has had the smallest decaying sum of absolute
errors, a choice both sides make from decoded data alone (``q1, q2, q3`` are the last three
rebuilt indices; an intra frame sets all three); without it ``p = q1``, the standard's
predictive mode.

Entropy coding
--------------
Each residual is binarised (zero flag, sign, Elias-gamma exponent in unary, mantissa) and every
bin is coded by a binary arithmetic coder (32-bit, Witten-Neal-Cleary renormalisation) with
adaptive probabilities. The context of a BAP's bins is its class, the bit length of a running
mean of its own past absolute residuals, and the sign of its previous residual, so statistics
are shared between BAPs that move alike. All models restart at every intra frame, which a
decoder can therefore join at. Trailing zero bytes of the arithmetic code are not sent: the
decoder reads zeros past the end. The frames of a packet share one arithmetic code; a packet
holds at most :data:`MAX_PACKET_BINS` coded bins (the encoder starts a new packet first), so a
decoder given hostile bytes stops there.

Several frames per packet (``bapcast``)
---------------------------------------
``frames_per_packet = n`` puts up to ``n`` frames (2..64) behind one header and one checksum, at
``n - 1`` frames of latency: at 25 fps the 4 bytes of a short inter packet's overhead cost
0.8 kbit/s with one frame a packet; 9 bytes a packet cost 0.36 with five, 0.072 with 25. Only
a packet's first frame may be intra (an intra frame that falls due closes the packet being
filled). Timing: the first frame's field as below; then,
at a steady rate, nothing more for an inter packet (every further frame keeps the step) and
one varint, the pts step of the further frames, for an intra packet (a decoder that joins there
knows no step yet); with the irregular timing flag, one varint per further frame, its change of
the pts step.

Packet byte layout (big-endian, both modes)
-------------------------------------------
=========  ============  =====================================================================
offset     size          field
=========  ============  =====================================================================
0          1             magic/version: ``0xB1`` (magic nibble ``0xB``, version 1)
1          1             flags: bits 0-2 mode (0 = mpeg4, 1 = bapcast, 2 = bapcast-dct;
                         others invalid), bit 3 intra; ``bapcast`` and ``bapcast-dct`` only
                         (0 in ``mpeg4``): bit 4 full mask (intra only), bit 5 adaptive
                         prediction (``bapcast`` only), bit 6 several frames, bit 7
                         irregular timing (only with bit 6)
2          1             stream id, 0..255
3          2             sequence number (of packets), uint16, wraps
5          1..10         first frame's timestamp, zigzag LEB128 varint: intra the pts
                         (microseconds), inter the change of the pts step
                         (``(pts - pts1) - (pts1 - pts2)``, 0 for a steady frame rate; the step
                         before an intra frame's successor is 0)
bit 6      1             frame count, 2..64
bit 6      0..10 each    bit 7 clear: intra, one varint, the pts step of frames 2..n; inter,
                         none (steady). Bit 7 set: one varint per frame 2..n, its change of the
                         pts step
intra      1             quantiser: bits 0-4 ``quant`` 0..31; bit 5 lever steps (``bapcast``,
                         ``bapcast-dct``); bit 6 trained context probabilities
                         (``bapcast-dct`` only; :func:`trained_contexts`); bit 7 a mask
                         preset (both own modes; zero in ``mpeg4``)
bapcast    0, 37, 3..43  intra only (both own modes): mask. Preset (quantiser bit 7): none,
                         the mask is ``MASK_PRESETS[1]`` when the full-mask flag is set, else
                         ``MASK_PRESETS[0]`` (:data:`protocol.bap_table.MASK_PRESETS`: the
                         fit's 41 BAPs, the 17-joint skeleton's 48). Full: 296 bits, MSB
                         first, BAP id order. Group mask: 24 bits, one per BAP group present;
                         per present group one bit "all members", and when 0 one bit per
                         member (id order); zero-padded to a byte
...        rest          payload. ``bapcast``: the arithmetic-coded indices/residuals of the
                         masked BAPs (id order), frame after frame; inter frames use the last
                         intra frame's mask and quantiser. ``bapcast-dct``: the block's
                         coefficients, BAP after BAP (:mod:`protocol.dct`); inter packets use
                         the last intra packet's. ``mpeg4``: one ``fba_object_plane``
                         of the standard (its own mask, quantiser and arithmetic code; see
                         :mod:`protocol.mpeg4`)
last 2     2             CRC-16/CCITT (``binascii.crc_hqx``, initial 0xFFFF) of all bytes before
=========  ============  =====================================================================

A one-frame inter packet whose pts step changed costs 8 bytes of overhead or more (header 6,
checksum 2); an ``n``-frame inter packet 9 (header 6, count 1, checksum 2) for all ``n`` (an
intra one 3 more for the step, then quantiser and mask). A packet
holds at most :data:`MAX_PACKET_BYTES` bytes. :attr:`BapEncoder.header_bytes_sent` counts the
header and checksum bytes apart from the payload.

Short inter packets (all modes)
-------------------------------
A one-frame inter packet at a steady rate (its pts step unchanged: the timestamp field 0) is
sent with a 2-byte header instead (``BapEncoder(short_headers=False)`` keeps the full one):

=========  ============  =====================================================================
offset     size          field
=========  ============  =====================================================================
0          1             ``0xB2`` (:data:`MAGIC_SHORT`: magic nibble ``0xB``, kind 2)
1          1             the sequence number's low byte
2          rest          payload, as in a full packet of the stream's mode
last 2     2             CRC-16/CCITT of all bytes before, continued over three bytes the
                         header leaves out: the stream id, the flags byte's mode and
                         prediction bits (bits 0-2 and 5, as the stream's packets have them)
                         and the sequence number's high byte
=========  ============  =====================================================================

Everything else the full header says is the stream's already: an inter frame decodes only
after the intra frame before it, whose packet has the stream id, mode, quantiser and mask. The
decoder reads a short packet against the last full-header packet it accepted and the last
sequence number it saw: of the numbers after that one with the packet's low byte, the first
(1 to 65536 packets on, wrapping) whose high byte makes the checksum hold is the packet's,
as ROHC (RFC 3095) checks its compressed sequence numbers by a CRC over the header they stand
for. So a loss of any length is seen as the gap it is, and a packet of another stream or a
corrupt one fails its checksum. A short packet that arrives before any full one of its
stream cannot be read and is dropped (:attr:`BapDecoder.frames_dropped`). The overhead of a
steady stream's frame falls from 8 bytes to 4 (1.6 to 0.8 kbit/s at 25 fps).
"""

from __future__ import annotations

import binascii
import logging
from dataclasses import dataclass
from functools import cache

import numpy as np

from protocol import dct, mpeg4
from protocol.bap_table import BAPS, MASK_PRESETS, NUM_BAPS, NUM_GROUPS, group_members
from protocol.frames import BapFrame, BapPacket
from shared.errors import BitstreamError

logger = logging.getLogger(__name__)

SCALE: tuple[int, ...] = mpeg4.SCALE
"""MPEG-4's BAP quantiser scale table (``fba_cooondef_bap_pred_scale``), indexed by quant."""

MAGIC_VERSION = 0xB1
MAGIC_SHORT = 0xB2
"""First byte of a short inter packet (magic nibble ``0xB``, kind 2; see the module)."""
MODE_MPEG4 = 0
MODE_BAPCAST = 1
MODE_DCT = 2
MAX_QUANT = 31
DEFAULT_QUANT = 2
MAX_PACKET_BYTES = 4096

_FLAG_MODE = 0x07
_FLAG_INTRA = 0x08
_FLAG_FULL_MASK = 0x10
_FLAG_ADAPTIVE = 0x20
_FLAG_MULTI = 0x40
_QUANT_LEVER = 0x20
_QUANT_TRAINED = 0x40
_QUANT_PRESET = 0x80
_FLAG_IRREGULAR = 0x80
_FIXED_HEADER = 5
_CRC_BYTES = 2
_SHORT_HEADER = 2  # MAGIC_SHORT, the sequence number's low byte
_MASK_BYTES = (NUM_BAPS + 7) // 8
_INT32_MAX = 2**31 - 1
_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
_PREDICTIONS = ("previous", "adaptive")
_MODES = {"mpeg4": MODE_MPEG4, "bapcast": MODE_BAPCAST, "bapcast-dct": MODE_DCT}
MODES = ("bapcast", "bapcast-dct", "mpeg4")
"""The coding modes' names (``BapEncoder(mode=)``), the default first."""
_OWN = (MODE_BAPCAST, MODE_DCT)
MAX_FRAMES_PER_PACKET = 64
MAX_PACKET_BINS = NUM_BAPS * 69
"""Most binary decisions one packet's arithmetic code holds: a frame of 296 BAPs has at most 69
each (zero, sign, 34 exponent, 34 mantissa), and the encoder starts a new packet rather than
pass it, so a decoder can stop there (hostile input cannot keep it busy)."""
_EARLY_FINISH_BYTES = 512


# ---------------------------------------------------------------------------------------------
# Quantiser


@cache
def _bqp() -> np.ndarray:
    out = np.array([b.step for b in BAPS], dtype=np.int64)
    out.setflags(write=False)
    return out


def _check_quant(quant: int) -> int:
    if isinstance(quant, bool) or not isinstance(quant, (int, np.integer)) \
            or not 0 <= quant <= MAX_QUANT:
        raise ValueError(f"quant must be an int in 0..{MAX_QUANT}, got {quant!r}")
    return int(quant)


# Lever arms (mm) of the skeleton's BAPs: the RMS displacement per radian of the H-Anim default
# body's 17 joint centres and 5 end sites (hand 80 mm below the wrist, toe 130 mm before and
# 50 mm below the ankle, head top 150 mm above the skull base) when the BAP turns at the rest
# pose, floored at 40 mm (a twist about the bone moves nothing at rest but does in motion);
# translations 1000 (a unit moves every joint by a unit). Computed once from shared.skeleton's
# DEFAULT_CENTRES; fixed here because it is part of the wire format.
_LEVER_MM = {1: 396, 2: 69, 3: 400, 4: 279, 5: 279, 6: 278, 7: 278, 8: 40, 9: 40, 10: 137,
             11: 137, 12: 40, 13: 40, 14: 40, 15: 40, 16: 40, 17: 40, 32: 196, 33: 196, 34: 196,
             35: 196, 36: 40, 37: 40, 38: 94, 39: 94, 40: 40, 41: 40, 42: 40, 43: 40, 44: 40,
             45: 40, 46: 40, 47: 40, 48: 40, 49: 40, 50: 40, 72: 335, 73: 123, 74: 314, 120: 291,
             121: 126, 122: 267, 181: 1000, 182: 1000, 183: 1000, 184: 152, 185: 527, 186: 513}
LEVER_REFERENCE_MM = 250
"""Lever steps: ``SCALE[quant] * 128 * LEVER_REFERENCE_MM / lever`` (a BAP with a 250 mm lever
gets the step of a BQP-128 BAP); BAPs without a lever (fingers, other vertebrae, extension
BAPs) keep ``BQP * SCALE[quant]``."""


@cache
def _steps(quant: int, lever: bool = False) -> np.ndarray:
    if not quant:
        out = np.ones(NUM_BAPS, dtype=np.int64)
    else:
        out = _bqp() * SCALE[quant]
        if lever:
            for bap_id, mm in _LEVER_MM.items():
                num = SCALE[quant] * 128 * LEVER_REFERENCE_MM
                out[bap_id - 1] = max(1, (num + mm // 2) // mm)
    out.setflags(write=False)
    return out


def quantiser_step(bap_id: int, quant: int) -> int:
    """Quantiser step of one BAP, in BAP units.

    Parameters
    ----------
    bap_id : int
        BAP id, 1..296.
    quant : int
        Quantiser, 1..31 (``BQP * SCALE[quant]``); 0 is lossless (step 1).
    """
    if isinstance(bap_id, bool) or not isinstance(bap_id, (int, np.integer)) \
            or not 1 <= bap_id <= NUM_BAPS:
        raise ValueError(f"bap_id must be in 1..{NUM_BAPS}, got {bap_id!r}")
    return int(_steps(_check_quant(quant))[int(bap_id) - 1])


def quantiser_steps(quant: int, *, lever: bool = False) -> np.ndarray:
    """Quantiser steps of all BAPs, ndarray of shape (296,) int64 (read-only); ``lever``: the
    ``bapcast`` lever steps (see :data:`LEVER_REFERENCE_MM`) instead of the standard's."""
    return _steps(_check_quant(quant), bool(lever))


def quantise(values: np.ndarray, quant: int, *, lever: bool = False) -> np.ndarray:
    """Quantiser indices of BAP values.

    Parameters
    ----------
    values : array_like of shape (296,)
        BAP values in BAP units, int or float, finite.
    quant : int
        Quantiser, 0..31.
    lever : bool
        Lever steps instead of the standard's.

    Returns
    -------
    ndarray of shape (296,) int64
        ``rint(values / step)``, clamped so that ``index * step`` fits in int32.
    """
    steps = _steps(_check_quant(quant), bool(lever))
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (NUM_BAPS,):
        raise ValueError(f"values must have shape ({NUM_BAPS},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("values must be finite")
    limit = _INT32_MAX // steps
    return np.clip(np.rint(v / steps), -limit, limit).astype(np.int64)


def dequantise(indices: np.ndarray, quant: int, *, lever: bool = False) -> np.ndarray:
    """BAP values of quantiser indices: ndarray of shape (296,) int32, ``indices * step``."""
    steps = _steps(_check_quant(quant), bool(lever))
    q = np.asarray(indices)
    if q.shape != (NUM_BAPS,) or not np.issubdtype(q.dtype, np.integer):
        raise ValueError(f"indices must be integers of shape ({NUM_BAPS},), got {q.dtype} {q.shape}")
    out = q.astype(np.int64) * steps
    if np.any(np.abs(out) > _INT32_MAX):
        raise ValueError("indices * step must fit in int32")
    return out.astype(np.int32)


# ---------------------------------------------------------------------------------------------
# Binary arithmetic coder (Witten, Neal, Cleary 1987, on 32-bit integers) with adaptive bits

_PREC = 16  # probability bits
_ONE = 1 << _PREC
_HALF_P = _ONE >> 1
_P_MIN = 64
_P_MAX = _ONE - 64
_TOP = (1 << 32) - 1
_HALF = 1 << 31
_Q1 = 1 << 30
_Q3 = 3 << 30
# Adaptation shift by how often a context was seen: fast (counting-like) first, then 1/32.
_RATES = (1, 2, 2, 3, 3, 3, 4, 4, 4, 4, 4, 4, 5)
_RATE_LAST = len(_RATES) - 1


class _Contexts:
    """Adaptive bit probabilities: ``p[k]`` is P(bit = 1) of context ``k`` in 1/65536."""

    __slots__ = ("n", "p")

    def __init__(self, size: int) -> None:
        self.p = [_HALF_P] * size
        self.n = [0] * size

    def copy(self) -> _Contexts:
        out = _Contexts(0)
        out.p, out.n = self.p.copy(), self.n.copy()
        return out

    def update(self, ctx: int, bit: int) -> None:
        n = self.n[ctx]
        shift = _RATES[min(n, _RATE_LAST)]
        p = self.p[ctx]
        p = p + ((_ONE - p) >> shift) if bit else p - (p >> shift)
        self.p[ctx] = max(_P_MIN, min(p, _P_MAX))
        self.n[ctx] = n + 1


class _BitEncoder:
    __slots__ = ("coded", "ctx", "cur", "high", "low", "nbits", "out", "pending")

    def __init__(self, ctx: _Contexts) -> None:
        self.ctx = ctx
        self.low, self.high, self.pending = 0, _TOP, 0
        self.out = bytearray()
        self.cur = 0
        self.nbits = 0
        self.coded = 0

    def _emit(self, bit: int) -> None:
        self.cur = (self.cur << 1) | bit
        self.nbits += 1
        if self.nbits == 8:
            self.out.append(self.cur)
            self.cur = 0
            self.nbits = 0

    def _emit_with_pending(self, bit: int) -> None:
        self._emit(bit)
        for _ in range(self.pending):
            self._emit(bit ^ 1)
        self.pending = 0

    def _code(self, bit: int, p1: int) -> None:
        low, high = self.low, self.high
        split = ((high - low + 1) * p1) >> _PREC
        if bit:
            high = low + split - 1
        else:
            low = low + split
        while True:
            if high < _HALF:
                self._emit_with_pending(0)
            elif low >= _HALF:
                self._emit_with_pending(1)
                low -= _HALF
                high -= _HALF
            elif low >= _Q1 and high < _Q3:
                self.pending += 1
                low -= _Q1
                high -= _Q1
            else:
                break
            low <<= 1
            high = (high << 1) | 1
        self.low, self.high = low, high
        self.coded += 1

    def bit(self, ctx: int, bit: int) -> int:
        bit = 1 if bit else 0
        self._code(bit, self.ctx.p[ctx])
        self.ctx.update(ctx, bit)
        return bit

    def bypass(self, bit: int) -> int:
        bit = 1 if bit else 0
        self._code(bit, _HALF_P)
        return bit

    def code_bins(self, ctxs: list[int], bits: list[int]) -> None:
        """Code bins ``bits`` (0 or 1) in contexts ``ctxs`` (-1: bypass) in order: the code of
        ``bit``/``bypass`` called bin by bin, with the arithmetic coder and the context model
        inlined (the encoder's hot loop)."""
        p, n = self.ctx.p, self.ctx.n
        low, high, pending = self.low, self.high, self.pending
        cur, nbits, out = self.cur, self.nbits, self.out
        for ctx, bit in zip(ctxs, bits, strict=True):
            split = ((high - low + 1) * (p[ctx] if ctx >= 0 else _HALF_P)) >> _PREC
            if bit:
                high = low + split - 1
            else:
                low += split
            while True:
                if high < _HALF:
                    b = 0
                elif low >= _HALF:
                    b = 1
                    low -= _HALF
                    high -= _HALF
                elif low >= _Q1 and high < _Q3:
                    pending += 1
                    low = (low - _Q1) << 1
                    high = ((high - _Q1) << 1) | 1
                    continue
                else:
                    break
                cur = (cur << 1) | b  # emit b, then the pending opposite bits
                nbits += 1
                if nbits == 8:
                    out.append(cur)
                    cur = nbits = 0
                if pending:
                    b ^= 1
                    for _ in range(pending):
                        cur = (cur << 1) | b
                        nbits += 1
                        if nbits == 8:
                            out.append(cur)
                            cur = nbits = 0
                    pending = 0
                low <<= 1
                high = (high << 1) | 1
            if ctx >= 0:  # _Contexts.update
                count = n[ctx]
                shift = _RATES[count] if count < _RATE_LAST else _RATES[_RATE_LAST]
                q = p[ctx]
                if bit:  # p stays within [_P_MIN, _P_MAX]: a one only raises it, a zero lowers
                    q += (_ONE - q) >> shift
                    p[ctx] = min(q, _P_MAX)
                else:
                    q -= q >> shift
                    p[ctx] = max(q, _P_MIN)
                n[ctx] = count + 1
        self.low, self.high, self.pending = low, high, pending
        self.cur, self.nbits = cur, nbits
        self.coded += len(ctxs)

    def finish(self) -> bytes:
        """The code, without trailing zero bytes (the decoder reads zeros past the end)."""
        if not self.coded:
            return b""
        self.pending += 1
        self._emit_with_pending(0 if self.low < _Q1 else 1)
        if self.nbits:
            self.out.append(self.cur << (8 - self.nbits))
            self.cur = 0
            self.nbits = 0
        return bytes(self.out).rstrip(b"\x00")


class _BitDecoder:
    __slots__ = ("bins", "ctx", "data", "high", "limit", "low", "pos", "value")

    def __init__(self, ctx: _Contexts, data: bytes) -> None:
        self.ctx = ctx
        self.data = data
        self.bins = 0
        self.limit = len(data) * 8
        self.low, self.high = 0, _TOP
        self.pos = 0
        value = 0
        for _ in range(32):
            value = (value << 1) | self._next()
        self.value = value

    def _next(self) -> int:
        pos = self.pos
        self.pos = pos + 1
        if pos >= self.limit:
            return 0
        return (self.data[pos >> 3] >> (7 - (pos & 7))) & 1

    def _code(self, p1: int) -> int:
        self.bins += 1
        if self.bins > MAX_PACKET_BINS:
            raise BitstreamError(f"more than {MAX_PACKET_BINS} coded bins in a packet")
        low, high, value = self.low, self.high, self.value
        split = ((high - low + 1) * p1) >> _PREC
        if value < low + split:
            bit = 1
            high = low + split - 1
        else:
            bit = 0
            low = low + split
        while True:
            if high < _HALF:
                pass
            elif low >= _HALF:
                low -= _HALF
                high -= _HALF
                value -= _HALF
            elif low >= _Q1 and high < _Q3:
                low -= _Q1
                high -= _Q1
                value -= _Q1
            else:
                break
            low <<= 1
            high = (high << 1) | 1
            value = (value << 1) | self._next()
        self.low, self.high, self.value = low, high, value
        return bit

    def bit(self, ctx: int, _bit: int = 0) -> int:
        bit = self._code(self.ctx.p[ctx])
        self.ctx.update(ctx, bit)
        return bit

    def bypass(self, _bit: int = 0) -> int:
        return self._code(_HALF_P)


# ---------------------------------------------------------------------------------------------
# Binarisation and context layout

_NUM_CLASSES = 10  # inter classes; class _NUM_CLASSES is the intra class
_NUM_EXP_CTX = 12
_NUM_MANT_CTX = 16
_MAX_EXP = 33  # |value| < 2**34 covers every residual of int32-bounded indices
_CTX_ZERO = 0
_CTX_SIGN = 1  # 3 contexts: previous residual zero, positive, negative
_CTX_EXP = 4
_CTX_MANT = _CTX_EXP + _NUM_EXP_CTX
_CTX_PER_CLASS = _CTX_MANT + _NUM_MANT_CTX
_NUM_CTX = (_NUM_CLASSES + 1) * _CTX_PER_CLASS
_MAG_INIT = 64  # running mean |residual| in 1/16, as for a mean of 4 steps
_COST_DECAY = 2  # predictor costs and magnitudes forget with weight 1 - 2**-2 per frame
# Class of a BAP: how many of 1, 2, 4, ... its running mean |residual| (in 1/4) reaches.
_CLASS_THRESHOLDS = np.left_shift(1, np.arange(_NUM_CLASSES - 1, dtype=np.int64))


def _code_int(coder: _BitEncoder | _BitDecoder, base: int, sign_ctx: int, value: int) -> int:
    """Code (encoder) or decode (decoder, ``value`` ignored) one signed integer."""
    if coder.bit(base + _CTX_ZERO, value == 0):
        return 0
    negative = coder.bit(base + _CTX_SIGN + sign_ctx, value < 0)
    magnitude = -value if value < 0 else value
    exponent = magnitude.bit_length() - 1  # decoder: value is 0, exponent -1 (unused)
    e = 0
    while e < _MAX_EXP and coder.bit(base + _CTX_EXP + min(e, _NUM_EXP_CTX - 1), e < exponent):
        e += 1
    result = 1
    if e:
        top = coder.bit(base + _CTX_MANT + min(e, _NUM_MANT_CTX - 1), (magnitude >> (e - 1)) & 1)
        result = (result << 1) | top
        for i in range(e - 2, -1, -1):
            result = (result << 1) | coder.bypass((magnitude >> i) & 1)
    return -result if negative else result


# ---------------------------------------------------------------------------------------------
# Model state shared, step for step, by encoder and decoder


class _State:
    """What both sides know after the last frame: rebuilt indices, predictor costs, contexts."""

    __slots__ = ("cost", "ctx", "ids", "lever", "limit", "mag", "mask", "pts1", "pts_step", "q1",
                 "q2", "q3", "quant", "sign")

    def __init__(self, quant: int, mask: np.ndarray, q: np.ndarray, pts: int,
                 lever: bool = False) -> None:
        self.quant = quant
        self.lever = lever
        self.mask = mask
        self.ids = np.flatnonzero(mask)
        self.limit = (_INT32_MAX // _steps(quant, lever))[self.ids]
        n = self.ids.size
        self.q1 = q[self.ids].astype(np.int64)
        self.q2 = self.q1.copy()
        self.q3 = self.q1.copy()
        self.cost = np.zeros((4, n), dtype=np.int64)
        self.mag = np.full(n, _MAG_INIT, dtype=np.int64)
        self.sign = np.zeros(n, dtype=np.int64)
        self.ctx = _Contexts(_NUM_CTX)
        self.pts1 = pts
        self.pts_step = 0

    def predictions(self) -> np.ndarray:
        """Candidate predictions, shape (4, n): linear, damped, quadratic, previous; clamped."""
        d = self.q1 - self.q2
        cand = np.stack([self.q1 + d, self.q1 + (d >> 1), 3 * d + self.q3, self.q1])
        return np.clip(cand, -self.limit, self.limit)

    def predict(self, adaptive: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Prediction, context class and sign context of each masked BAP, shape (n,) each."""
        cand = self.predictions()
        pred = cand[np.argmin(self.cost, axis=0), np.arange(self.ids.size)] if adaptive else cand[-1]
        cls = np.count_nonzero((self.mag >> 2)[:, None] >= _CLASS_THRESHOLDS, axis=1)
        return pred, cls, self.sign

    def update(self, q: np.ndarray, pred: np.ndarray) -> None:
        """Take in the rebuilt indices ``q`` (n,) of an inter frame coded against ``pred``."""
        err = np.abs(self.predictions() - q)
        self.cost += err - (self.cost >> _COST_DECAY)
        r = q - pred
        self.mag += ((np.abs(r) << 4) - self.mag) >> _COST_DECAY
        self.sign = np.where(r > 0, 1, np.where(r < 0, 2, 0))
        self.q3 = self.q2
        self.q2 = self.q1
        self.q1 = q


def _code_intra(coder: _BitEncoder | _BitDecoder, q: list[int]) -> list[int]:
    base = _NUM_CLASSES * _CTX_PER_CLASS
    return [_code_int(coder, base, 0, v) for v in q]


def _code_inter(coder: _BitEncoder | _BitDecoder, cls: np.ndarray, sign: np.ndarray,
                r: list[int]) -> list[int]:
    return [_code_int(coder, c * _CTX_PER_CLASS, s, v)
            for c, s, v in zip(cls.tolist(), sign.tolist(), r, strict=True)]


_EXP_ONES = tuple([1] * e for e in range(_MAX_EXP + 1))


def _binarise(bases: list[int], sign_ctxs: list[int], values: list[int]
              ) -> tuple[list[int], list[int]]:
    """The contexts (-1: bypass) and bins :func:`_code_int` codes for each value, in order."""
    ctxs: list[int] = []
    bits: list[int] = []
    add_ctx, add_bit = ctxs.append, bits.append
    last_exp = _NUM_EXP_CTX - 1
    for base, sign_ctx, value in zip(bases, sign_ctxs, values, strict=True):
        if value == 0:
            add_ctx(base + _CTX_ZERO)
            add_bit(1)
            continue
        add_ctx(base + _CTX_ZERO)
        add_bit(0)
        add_ctx(base + _CTX_SIGN + sign_ctx)
        if value < 0:
            add_bit(1)
            magnitude = -value
        else:
            add_bit(0)
            magnitude = value
        e = min(magnitude.bit_length() - 1, _MAX_EXP)
        exp_base = base + _CTX_EXP
        # Unary exponent: e ones (contexts saturating at the last), then a zero unless at the
        # maximum.
        if e <= last_exp:
            ctxs.extend(range(exp_base, exp_base + e))
        else:
            ctxs.extend(range(exp_base, exp_base + last_exp))
            ctxs.extend([exp_base + last_exp] * (e - last_exp))
        bits.extend(_EXP_ONES[e])
        if e < _MAX_EXP:
            add_ctx(exp_base + min(e, last_exp))
            add_bit(0)
        if e:
            add_ctx(base + _CTX_MANT + min(e, _NUM_MANT_CTX - 1))
            add_bit((magnitude >> (e - 1)) & 1)
            for i in range(e - 2, -1, -1):
                add_ctx(-1)
                add_bit((magnitude >> i) & 1)
    return ctxs, bits


def _encode_intra(coder: _BitEncoder, q: list[int]) -> None:
    """:func:`_code_intra` for the encoder, fast."""
    coder.code_bins(*_binarise([_NUM_CLASSES * _CTX_PER_CLASS] * len(q), [0] * len(q), q))



# ---------------------------------------------------------------------------------------------
# Header fields


def _zigzag(v: int) -> int:
    return (v << 1) if v >= 0 else ((-v << 1) - 1)


def _unzigzag(u: int) -> int:
    return (u >> 1) if not u & 1 else -((u + 1) >> 1)


def _put_varint(out: bytearray, v: int) -> None:
    u = _zigzag(v)
    while True:
        byte = u & 0x7F
        u >>= 7
        if u:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return


def _get_varint(data: bytes, pos: int, end: int) -> tuple[int, int]:
    u = 0
    for i in range(10):
        if pos >= end:
            raise BitstreamError("truncated timestamp")
        byte = data[pos]
        pos += 1
        u |= (byte & 0x7F) << (7 * i)
        if not byte & 0x80:
            return _unzigzag(u), pos
    raise BitstreamError("timestamp varint too long")


@cache
def _groups() -> tuple[np.ndarray, ...]:
    return tuple(np.array(group_members(g), dtype=np.int64) - 1 for g in range(1, NUM_GROUPS + 1))


def _pack_bits(bits: list[int]) -> bytes:
    if not bits:
        return b""
    return np.packbits(np.array(bits, dtype=np.uint8)).tobytes()


def _group_mask_bytes(mask: np.ndarray) -> bytes:
    bits = [int(mask[m].any()) for m in _groups()]
    for present, members in zip(list(bits), _groups(), strict=True):
        if present:
            sub = mask[members]
            if sub.all():
                bits.append(1)
            else:
                bits.append(0)
                bits.extend(int(b) for b in sub)
    return _pack_bits(bits)


@cache
def _preset_masks() -> tuple[np.ndarray, ...]:
    out = []
    for ids in MASK_PRESETS:
        m = np.zeros(NUM_BAPS, dtype=bool)
        m[np.array(ids) - 1] = True
        m.setflags(write=False)
        out.append(m)
    return tuple(out)


def mask_preset(mask: np.ndarray) -> int | None:
    """The index in :data:`protocol.bap_table.MASK_PRESETS` of the preset equal to ``mask``
    (296,) bool, or ``None``."""
    for k, m in enumerate(_preset_masks()):
        if np.array_equal(m, mask):
            return k
    return None


def _read_group_mask(data: bytes, pos: int, end: int) -> tuple[np.ndarray, int]:
    avail = end - pos
    if avail < 3:
        raise BitstreamError("truncated group mask")
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8, count=min(avail, 43), offset=pos))
    mask = np.zeros(NUM_BAPS, dtype=bool)
    k = NUM_GROUPS
    for g, members in enumerate(_groups()):
        if not bits[g]:
            continue
        if k >= bits.size:
            raise BitstreamError("truncated group mask")
        k += 1
        if bits[k - 1]:
            mask[members] = True
        else:
            if k + members.size > bits.size:
                raise BitstreamError("truncated group mask")
            mask[members] = bits[k:k + members.size].astype(bool)
            k += members.size
    nbytes = (k + 7) // 8
    if bits[k:nbytes * 8].any():
        raise BitstreamError("group mask padding is not zero")
    return mask, pos + nbytes


@dataclass(frozen=True, slots=True)
class PacketHeader:
    """What a packet says about itself before its payload; see the module docstring.

    ``pts_field`` is the first frame's pts (intra) or change of the pts step (inter);
    ``pts_step`` the constant pts step of the further frames of a regular several-frame intra
    packet (``None`` otherwise); ``pts_steps`` the change of the pts step of each further frame
    of other several-frame packets (``frames - 1`` of them, zeros when regular; else empty);
    ``quant`` is ``None`` in inter packets; ``mask`` (ndarray of shape (296,) bool) is
    ``None`` in inter packets and in ``mpeg4`` packets (whose payload carries the standard's
    mask); ``payload`` is the coded frames (checksum removed).
    """

    version: int
    mode: int
    is_intra: bool
    adaptive: bool
    stream_id: int
    seq: int
    pts_field: int
    quant: int | None
    mask: np.ndarray | None
    payload: bytes
    frames: int = 1
    pts_steps: tuple[int, ...] = ()
    lever: bool = False
    pts_step: int | None = None
    trained: bool = False

    @property
    def context(self) -> tuple[int, int]:
        """What a short inter packet of the stream leaves out: (stream id, the flags byte's
        mode and prediction bits)."""
        return self.stream_id, self.mode | (_FLAG_ADAPTIVE if self.adaptive else 0)


def _packet_bytes(data, least: int) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise BitstreamError(f"packet must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_PACKET_BYTES:
        raise BitstreamError(f"packet of {len(data)} bytes exceeds {MAX_PACKET_BYTES}")
    if len(data) < least:
        raise BitstreamError(f"packet of {len(data)} bytes is too short")
    return data


def is_short_packet(data) -> bool:
    """Whether ``data`` starts as a short inter packet (:data:`MAGIC_SHORT`), whose header
    only :func:`parse_short_header` (given its stream's context) can read."""
    return isinstance(data, (bytes, bytearray, memoryview)) and len(data) > 0 \
        and data[0] == MAGIC_SHORT


def _short_crc(crc: int, stream_id: int, flags: int, seq_high: int) -> int:
    """A short packet's checksum: the CRC of its bytes continued over the header fields it
    leaves out (stream id, the stream's flags byte, the sequence number's high byte)."""
    return binascii.crc_hqx(bytes((stream_id, flags, seq_high)), crc)


def parse_short_header(data: bytes, stream_id: int, flags: int, last_seq: int) -> PacketHeader:
    """Read a short inter packet against its stream's context: ``stream_id`` and ``flags``
    (mode and prediction bits) of the stream's last full-header packet, ``last_seq`` the
    last sequence number seen. The sequence number is the first after ``last_seq`` (any
    number of packets later, wrapping) with the packet's low byte whose high byte makes the
    checksum hold; raises ``BitstreamError`` where none does (a corrupt packet, or one of
    another stream)."""
    data = _packet_bytes(data, _SHORT_HEADER + _CRC_BYTES)
    if data[0] != MAGIC_SHORT:
        raise BitstreamError(f"not a short bapcast packet (first byte 0x{data[0]:02x})")
    end = len(data) - _CRC_BYTES
    stored = int.from_bytes(data[end:], "big")
    base = binascii.crc_hqx(data[:end], 0xFFFF)
    ahead = ((data[1] - last_seq - 1) & 0xFF) + 1  # 1..256 packets on, then whole wraps
    for wraps in range(256):
        seq = (last_seq + ahead + 256 * wraps) & 0xFFFF
        if _short_crc(base, stream_id, flags, seq >> 8) == stored:
            break
    else:
        raise BitstreamError("short packet checksum mismatch (corrupt, or not of this stream)")
    return PacketHeader(MAGIC_SHORT & 0x0F, flags & _FLAG_MODE, False,
                        bool(flags & _FLAG_ADAPTIVE), stream_id, seq, 0, None, None,
                        data[_SHORT_HEADER:end])


def parse_stream_headers(packets) -> list[PacketHeader]:
    """The headers of one stream's packets (bytes or :class:`BapPacket`), in order, as a
    decoder reads them: each short inter packet against the full-header packet before it
    and the last sequence number; raises ``BitstreamError`` (also for a short packet before
    any full one)."""
    out: list[PacketHeader] = []
    context = None
    for packet in packets:
        data = packet.data if isinstance(packet, BapPacket) else packet
        if is_short_packet(data):
            if context is None:
                raise BitstreamError("a short inter packet before any full-header packet")
            h = parse_short_header(data, *context, out[-1].seq)
        else:
            h = parse_header(data)
            context = h.context
        out.append(h)
    return out


def parse_header(data: bytes) -> PacketHeader:
    """Check a packet's size and checksum and read its header; raises ``BitstreamError``
    (also for a short inter packet, which only :func:`parse_short_header` can read)."""
    if is_short_packet(data):
        raise BitstreamError("a short inter packet: its header is read against its stream's "
                             "context (BapDecoder)")
    data = _packet_bytes(data, _FIXED_HEADER + 1 + _CRC_BYTES)
    end = len(data) - _CRC_BYTES
    if binascii.crc_hqx(data[:end], 0xFFFF) != int.from_bytes(data[end:], "big"):
        raise BitstreamError("packet checksum mismatch")
    if data[0] >> 4 != MAGIC_VERSION >> 4:
        raise BitstreamError(f"not a bapcast packet (first byte 0x{data[0]:02x})")
    version = data[0] & 0x0F
    if version != MAGIC_VERSION & 0x0F:
        raise BitstreamError(f"unsupported packet version {version}")
    flags = data[1]
    mode = flags & _FLAG_MODE
    if mode not in _MODES.values():
        raise BitstreamError(f"unknown coding mode {mode}")
    intra = bool(flags & _FLAG_INTRA)
    full = bool(flags & _FLAG_FULL_MASK)
    multi = bool(flags & _FLAG_MULTI)
    irregular = bool(flags & _FLAG_IRREGULAR)
    if mode == MODE_MPEG4 and flags & (_FLAG_FULL_MASK | _FLAG_ADAPTIVE | _FLAG_MULTI
                                       | _FLAG_IRREGULAR):
        raise BitstreamError("bapcast-only flags in an mpeg4 packet")
    if mode == MODE_DCT and flags & _FLAG_ADAPTIVE:
        raise BitstreamError("adaptive-prediction flag in a bapcast-dct packet")
    if full and not intra:
        raise BitstreamError("full-mask flag in an inter packet")
    if irregular and not multi:
        raise BitstreamError("irregular-timing flag in a one-frame packet")
    stream_id = data[2]
    seq = int.from_bytes(data[3:5], "big")
    pts_field, pos = _get_varint(data, _FIXED_HEADER, end)
    frames = 1
    pts_steps: tuple[int, ...] = ()
    pts_step = None
    if multi:
        if pos >= end:
            raise BitstreamError("truncated frame count")
        frames = data[pos]
        pos += 1
        if not 2 <= frames <= MAX_FRAMES_PER_PACKET:
            raise BitstreamError(f"frame count {frames} out of range")
        if irregular:
            steps = []
            for _ in range(frames - 1):
                v, pos = _get_varint(data, pos, end)
                steps.append(v)
            pts_steps = tuple(steps)
        elif intra:
            pts_step, pos = _get_varint(data, pos, end)
        else:
            pts_steps = (0,) * (frames - 1)
    quant = mask = None
    lever = trained = False
    if intra:
        if not _INT64_MIN <= pts_field <= _INT64_MAX:
            raise BitstreamError("timestamp out of range")
        if pos >= end:
            raise BitstreamError("truncated quantiser")
        quant = data[pos]
        pos += 1
        if mode in _OWN:
            lever = bool(quant & _QUANT_LEVER)
            quant &= ~_QUANT_LEVER
        if mode == MODE_DCT:
            trained = bool(quant & _QUANT_TRAINED)
            quant &= ~_QUANT_TRAINED
        preset = mode in _OWN and bool(quant & _QUANT_PRESET)
        if preset:
            quant &= ~_QUANT_PRESET
        if quant > MAX_QUANT:
            raise BitstreamError(f"quantiser {quant} out of range")
        if preset:
            mask = _preset_masks()[1 if full else 0].copy()
        elif mode in _OWN:
            if full:
                if end - pos < _MASK_BYTES:
                    raise BitstreamError("truncated mask")
                raw = np.frombuffer(data, dtype=np.uint8, count=_MASK_BYTES, offset=pos)
                mask = np.unpackbits(raw)[:NUM_BAPS].astype(bool)
                pos += _MASK_BYTES
            else:
                mask, pos = _read_group_mask(data, pos, end)
    return PacketHeader(version, mode, intra, bool(flags & _FLAG_ADAPTIVE), stream_id, seq,
                        pts_field, quant, mask, data[pos:end], frames, pts_steps, lever,
                        pts_step, trained)


# ---------------------------------------------------------------------------------------------
# Encoder and decoder


def _check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo \
            or (hi is not None and value > hi):
        rng = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an int {rng}, got {value!r}")
    return int(value)


class BapEncoder:
    """Encode BAP frames into packets of one coding mode.

    Parameters
    ----------
    quant : int
        Quantiser, 1..31 (0 = lossless in ``bapcast``, unquantised in ``mpeg4``).
    intra_period : int
        An intra frame at least every ``intra_period`` frames (1 = all intra; default 25,
        one second at 25 fps).
    stream_id : int
        0..255, written into every packet.
    prediction : {"adaptive", "previous"}
        ``bapcast`` inter prediction; ``"previous"`` is the standard's (difference from the
        last frame). Ignored by ``mpeg4``.
    mode : {"bapcast", "bapcast-dct", "mpeg4"}
        ``"mpeg4"``: the standard's predictive coding (:mod:`protocol.mpeg4`), one frame per
        packet. ``"bapcast-dct"``: each packet's frames coded as one block by a DCT along time
        (:mod:`protocol.dct`; quantiser 1..31).
    frames_per_packet : int, optional
        ``bapcast`` and ``bapcast-dct``: frames carried by one packet (1..64). More frames
        share one header and one arithmetic code, at ``frames_per_packet - 1`` frames of extra
        latency; a packet is also sent early when the next frame must be intra and on
        :meth:`flush`, and in ``bapcast`` when its code passes 512 bytes (``bapcast-dct``
        splits a block whose code would not fit a packet). Default: 1, and for
        ``bapcast-dct`` one block per intra period (``min(intra_period, 64)``).
    steps : {"lever", "standard"}
        ``bapcast`` quantiser steps: ``"standard"`` is ``BQP * SCALE[quant]``; ``"lever"``
        scales each skeleton BAP's step by its lever arm (:data:`LEVER_REFERENCE_MM`), so every
        BAP moves the joints about equally per step. Ignored by ``mpeg4`` (always standard).
    rate_kbps, target_error_mm : float, optional
        Rate control (:mod:`protocol.ratecontrol`): hold this bit rate (kbit/s, over a 1 s
        window) and/or keep the modelled codec error at or below this (mm), choosing the
        quantiser of each intra period; ``quant`` is the first one.
    fps : float
        Frame rate, for rate control (default 25).
    rate_control : protocol.ratecontrol.RateController, optional
        A controller of one's own (instead of ``rate_kbps``/``target_error_mm``).
    trained_contexts : bool
        ``bapcast-dct``: start each intra packet's contexts from the trained table
        (:func:`trained_contexts`, flagged in the packet; the default) rather than at 1/2.
        Ignored by the other modes.
    mpeg4_ranges : bool
        ``mpeg4``: send each BAP's predicted-symbol range at every intra frame after the
        first, sized from the intra period before (:func:`protocol.mpeg4.encode_plane`; the
        default), rather than keep the reference software's default range (1860 //
        SCALE[quant] symbols a side, the alphabet every predicted model starts uniform over).
        Ignored by the other modes.
    mask_presets : bool
        ``bapcast`` and ``bapcast-dct``: an intra packet whose mask is one of
        :data:`protocol.bap_table.MASK_PRESETS` names it (no mask bytes; the default) rather
        than sending it.

    Attributes
    ----------
    reconstructed : ndarray of shape (296,) int32
        The values a decoder rebuilds for the last frame encoded (0 outside the mask); in
        ``bapcast-dct``, for the last frame of the last packet sent.
    frames_encoded, keyframes_encoded, bytes_sent, header_bytes_sent : int
        Counters; ``header_bytes_sent`` is the header and checksum part of ``bytes_sent``.
    """

    def __init__(self, *, quant: int = DEFAULT_QUANT, intra_period: int = 25, stream_id: int = 0,
                 prediction: str = "adaptive", mode: str = "bapcast",
                 frames_per_packet: int | None = None, steps: str = "lever",
                 rate_kbps: float | None = None, target_error_mm: float | None = None,
                 fps: float = 25.0, rate_control=None, trained_contexts: bool = True,
                 mpeg4_ranges: bool = True, short_headers: bool = True,
                 mask_presets: bool = True) -> None:
        self.quant = _check_quant(quant)
        self.intra_period = _check_int("intra_period", intra_period, 1)
        self.stream_id = _check_int("stream_id", stream_id, 0, 255)
        if prediction not in _PREDICTIONS:
            raise ValueError(f"prediction must be one of {_PREDICTIONS}, got {prediction!r}")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {tuple(_MODES)}, got {mode!r}")
        if frames_per_packet is None:
            frames_per_packet = (min(self.intra_period, MAX_FRAMES_PER_PACKET)
                                 if mode == "bapcast-dct" else 1)
        self.frames_per_packet = _check_int("frames_per_packet", frames_per_packet, 1,
                                            MAX_FRAMES_PER_PACKET)
        if mode == "mpeg4" and self.frames_per_packet != 1:
            raise ValueError("frames_per_packet must be 1 in mode mpeg4 (one plane per packet)")
        if mode == "bapcast-dct" and not self.quant:
            raise ValueError("quant must be 1..31 in mode bapcast-dct (it has no lossless "
                             "quantiser)")
        if steps not in ("lever", "standard"):
            raise ValueError(f"steps must be 'lever' or 'standard', got {steps!r}")
        self.prediction = prediction
        self.mode = mode
        self.steps = steps
        self.trained_contexts = bool(trained_contexts)
        self.mpeg4_ranges = bool(mpeg4_ranges)
        self.short_headers = bool(short_headers)
        self.mask_presets = bool(mask_presets)
        self._lever = steps == "lever" and mode != "mpeg4"
        self._dct = mode == "bapcast-dct"
        if rate_control is None and (rate_kbps is not None or target_error_mm is not None):
            from protocol.ratecontrol import RateController

            rate_control = RateController(
                target_kbps=rate_kbps, target_error_mm=target_error_mm, fps=fps,
                steps="dct" if mode == "bapcast-dct" else "lever" if self._lever
                else "standard")
        self.rate_control = rate_control
        self._state = None  # _State (bapcast) or mpeg4.Mpeg4State
        self._mask: np.ndarray | None = None
        self._state_quant: int | None = None
        self._pts1 = 0
        self._pts_step = 0
        self._since_intra = 0
        self._seq = 0
        self._force = False
        self._pending: _Pending | None = None
        self.reconstructed = np.zeros(NUM_BAPS, dtype=np.int32)
        self.frames_encoded = 0
        self.keyframes_encoded = 0
        self.bytes_sent = 0
        self.header_bytes_sent = 0

    def request_keyframe(self) -> None:
        """Make the next frame an intra frame (e.g. when a decoder joins)."""
        self._force = True

    def encode(self, frame: BapFrame | None, *, keyframe: bool = False) -> list[BapPacket]:
        """Encode one frame (its int32 values); ``None`` flushes (the packet being filled)."""
        if frame is None:
            return self.flush()
        if not isinstance(frame, BapFrame):
            raise TypeError(f"frame must be a BapFrame, got {type(frame).__name__}")
        return self.encode_values(frame.values, frame.mask, frame.pts, keyframe=keyframe)

    def flush(self) -> list[BapPacket]:
        """The packet being filled, if any (``frames_per_packet > 1``), as a list."""
        return self._finish() if self._pending is not None else []

    def encode_values(self, values: np.ndarray, mask: np.ndarray, pts: int, *,
                      keyframe: bool = False) -> list[BapPacket]:
        """Encode one frame given as BAP values (float or int, quantised here).

        Parameters
        ----------
        values : array_like of shape (296,)
            BAP values in BAP units; only the masked ones are read (others may be NaN).
        mask : array_like of shape (296,) bool
            Which BAPs to send.
        pts : int
            Presentation timestamp, microseconds.
        keyframe : bool
            Force an intra frame.

        Returns
        -------
        list of BapPacket
            The packets completed by this frame: exactly one with ``frames_per_packet == 1``;
            otherwise zero, one, or (rarely) two.
        """
        m = np.asarray(mask)
        if m.shape != (NUM_BAPS,) or m.dtype != np.bool_:
            raise ValueError(f"mask must be a bool array of shape ({NUM_BAPS},)")
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (NUM_BAPS,):
            raise ValueError(f"values must have shape ({NUM_BAPS},), got {v.shape}")
        v = np.where(m, v, 0.0)
        if not np.all(np.isfinite(v)):
            raise ValueError("values must be finite")
        if isinstance(pts, bool) or not isinstance(pts, (int, np.integer)) \
                or not _INT64_MIN <= pts <= _INT64_MAX:
            raise ValueError(f"pts must be an int64 (microseconds), got {pts!r}")
        pts = int(pts)
        out: list[BapPacket] = []
        due = self._state is None or self._since_intra >= self.intra_period
        if due and self.rate_control is not None and self._state is not None:
            self.quant = _check_quant(self.rate_control.next_quant(self.quant))
            if self._dct:
                self.quant = max(self.quant, 1)
        intra = (keyframe or self._force or due or not np.array_equal(self._mask, m)
                 or self._state_quant != self.quant)
        step = 0
        if not intra:
            step = pts - self._pts1
            intra = not (_INT64_MIN <= step <= _INT64_MAX
                         and _INT64_MIN <= step - self._pts_step <= _INT64_MAX)
        if intra and self._pending is not None:
            out += self._finish()
        pre = None
        if self.mode == "bapcast" and not intra:
            state = self._state
            qm = quantise(v, self.quant, lever=self._lever)[state.ids]
            pred, cls, sign = state.predict(self.prediction == "adaptive")
            bases = (cls * _CTX_PER_CLASS).tolist()
            if PRED_RDO_LAMBDA > 0:
                x = v[state.ids] / _steps(self.quant, self._lever)[state.ids]
                qm = pred + _rdo_residuals(x, pred, qm - pred, bases, sign.tolist(),
                                           state.ctx, PRED_RDO_LAMBDA)
            pre = (qm, pred, *_binarise(bases, sign.tolist(), (qm - pred).tolist()))
            if self._pending is not None and \
                    self._pending.coder.coded + len(pre[3]) > MAX_PACKET_BINS:
                out += self._finish()
        if intra:
            self._mask = m.copy()
            self._state_quant = self.quant
            pts_field = pts
            self._pts_step = 0
            self._since_intra = 1
        else:
            pts_field = step - self._pts_step
            self._pts_step = step
            self._since_intra += 1
        self._pts1 = pts
        if self._pending is None:
            self._pending = _Pending(intra, pts, pts_field, self.quant, m.copy())
            if self.mode == "bapcast" and intra:
                self._state = _State(self.quant, m.copy(),
                                     quantise(v, self.quant, lever=self._lever), pts, self._lever)
            elif self._dct and intra:
                self._state = _DctState(self.quant, m.copy(), self._lever,
                                        self.trained_contexts)
            if self.mode == "bapcast":
                self._pending.coder = _BitEncoder(self._state.ctx)
        else:
            self._pending.pts_steps.append(pts_field)
            self._pending.pts_list.append(pts)
        self._code_frame(v, intra, pre)
        self._pending.count += 1
        self._force = False
        self.frames_encoded += 1
        self.keyframes_encoded += int(intra)
        p = self._pending
        if p.count >= self.frames_per_packet or (p.coder is not None
                                                 and len(p.coder.out) > _EARLY_FINISH_BYTES):
            out += self._finish()
        return out

    def _code_frame(self, v: np.ndarray, intra: bool, pre) -> None:
        p = self._pending
        rebuilt = np.zeros(NUM_BAPS, dtype=np.int64)
        if self._dct:  # coded as a block when the packet is finished
            p.values.append(np.clip(v[self._state.ids], -_INT32_MAX, _INT32_MAX))
            return
        if self.mode == "mpeg4":
            iv = np.rint(np.clip(v, -_INT32_MAX, _INT32_MAX)).astype(np.int64)
            self._state, p.payload = mpeg4.encode_plane(self._state, iv, self._mask, self.quant,
                                                        intra, ranges=self.mpeg4_ranges)
            rebuilt[self._state.ids] = self._state.prev
        else:
            state = self._state
            if intra:
                _encode_intra(p.coder, state.q1.tolist())
            else:
                qm, pred, ctxs, bits = pre
                p.coder.code_bins(ctxs, bits)
                state.update(qm, pred)
            rebuilt[state.ids] = state.q1 * _steps(self.quant, self._lever)[state.ids]
        self.reconstructed = rebuilt.astype(np.int32)

    def _finish(self) -> list[BapPacket]:
        p = self._pending
        self._pending = None
        if self._dct:
            return self._finish_dct(p)
        return [self._send(p, self._header(p), p.payload if self.mode == "mpeg4"
                           else p.coder.finish())]

    def _stream_flags(self) -> int:
        """The flags byte's mode and prediction bits, as every packet of the stream has them."""
        return _MODES[self.mode] | (_FLAG_ADAPTIVE if self.mode == "bapcast"
                                    and self.prediction == "adaptive" else 0)

    def _header(self, p: _Pending) -> bytearray:
        if self.short_headers and not p.intra and p.count == 1 and p.pts_field == 0:
            return bytearray((MAGIC_SHORT, self._seq & 0xFF))
        mpeg = self.mode == "mpeg4"
        flags = self._stream_flags()
        out = bytearray((MAGIC_VERSION, 0, self.stream_id)) + self._seq.to_bytes(2, "big")
        _put_varint(out, p.pts_field)
        if p.count > 1:
            flags |= _FLAG_MULTI
            out.append(p.count)
            diffs = {b - a for a, b in zip(p.pts_list, p.pts_list[1:])}
            if p.intra and len(diffs) == 1:
                _put_varint(out, diffs.pop())
            elif not p.intra and not any(p.pts_steps):
                pass  # a steady rate: every further frame's step is the one before
            else:
                flags |= _FLAG_IRREGULAR
                for s in p.pts_steps:
                    _put_varint(out, s)
        if p.intra:
            flags |= _FLAG_INTRA
            preset = None if mpeg or not self.mask_presets else mask_preset(p.mask)
            out.append(p.quant | (_QUANT_LEVER if self._lever else 0)
                       | (_QUANT_TRAINED if self._dct and self.trained_contexts else 0)
                       | (_QUANT_PRESET if preset is not None else 0))
            if preset is not None:
                if preset == 1:
                    flags |= _FLAG_FULL_MASK
            elif not mpeg:
                group = _group_mask_bytes(p.mask)
                if len(group) < _MASK_BYTES:
                    out += group
                else:
                    flags |= _FLAG_FULL_MASK
                    out += _pack_bits(p.mask.astype(np.uint8).tolist())
        out[1] = flags
        return out

    def _send(self, p: _Pending, head: bytearray, payload: bytes) -> BapPacket:
        header = len(head) + _CRC_BYTES
        out = head + payload
        crc = binascii.crc_hqx(bytes(out), 0xFFFF)
        if head[0] == MAGIC_SHORT:  # the header's context goes into its checksum
            crc = _short_crc(crc, self.stream_id, self._stream_flags(), self._seq >> 8)
        out += crc.to_bytes(2, "big")
        if len(out) > MAX_PACKET_BYTES:  # cannot happen: see _EARLY_FINISH_BYTES
            raise RuntimeError(f"packet of {len(out)} bytes exceeds {MAX_PACKET_BYTES}")
        packet = BapPacket(bytes(out), p.pts, self._seq, p.intra)
        self._seq = (self._seq + 1) & 0xFFFF
        self.bytes_sent += len(out)
        self.header_bytes_sent += header
        if self.rate_control is not None:
            self.rate_control.record(len(out) * 8, p.count)
        return packet

    def _finish_dct(self, p: _Pending) -> list[BapPacket]:
        """Code the held frames as one block, or, where its code would pass a packet's bins or
        bytes, as the fewest blocks (halving) that fit; blocks after the first are inter."""
        state = self._state
        values = np.stack(p.values) if p.values else np.zeros((0, state.ids.size))
        out = []
        while len(values):
            n = len(values)
            while True:
                part = p if n == len(values) else p.head(n)
                head = self._header(part)
                ctx = state.ctx.copy()
                pred = np.zeros(state.ids.size) if part.intra else state.last
                q, bins = _dct_bins(values[:n], pred, state.steps, ctx)
                fits = len(bins[0]) <= MAX_PACKET_BINS
                if fits:
                    coder = _BitEncoder(ctx)
                    coder.code_bins(*bins)
                    payload = coder.finish()
                    fits = len(head) + len(payload) + _CRC_BYTES <= MAX_PACKET_BYTES
                if fits or n == 1:
                    break
                n = (n + 1) // 2
            state.ctx = ctx
            rebuilt = dct.rebuild(q, pred, state.steps)
            state.last = rebuilt[-1].astype(np.float64)
            self.reconstructed = np.zeros(NUM_BAPS, dtype=np.int32)
            self.reconstructed[state.ids] = rebuilt[-1]
            out.append(self._send(part, head, payload))
            values = values[n:]
            if len(values):
                p = p.tail(n)
        return out


RDO_LAMBDA = 0.2
"""``bapcast-dct``: the rate-distortion trade of the encoder's coefficient choice, in squared
quantiser steps per bit (0: the plain dead-zone quantiser, :func:`protocol.dct.quantise`).
See :func:`_rdo_quantise`."""

_LOG2 = np.log2(np.arange(1, _ONE + 1, dtype=np.float64) / _ONE)  # log2(k / 65536), k >= 1


def _bin_bits(p, k: int, bit: int) -> float:
    """Ideal code length (bits) of one bin under context probabilities ``p`` (P(1) in
    1/65536 per context); a bypass bin (``k < 0``) costs one bit."""
    if k < 0:
        return 1.0
    return -_LOG2[(p[k] if bit else _ONE - p[k]) - 1]


def _rdo_quantise(values: np.ndarray, pred: np.ndarray, steps: np.ndarray, ctx: _Contexts,
                  lam: float) -> np.ndarray:
    """Coefficients (n, m) of a ``bapcast-dct`` block chosen for distortion plus ``lam`` times
    their estimated bits, in the order they are coded (BAP by BAP, frequency by frequency).

    For each coefficient ``c`` (in steps) the candidates are ``round(c)``, one step nearer
    zero and zero; each is priced at ``(c - q)^2 + lam * bits``, the bits those of its bins
    under the adaptive probabilities as the arithmetic coder would hold them there (copied
    from ``ctx`` and updated with every bin chosen, so the estimate follows the block; bypass
    bins one bit). The decoder is not involved: any coefficients are a valid block."""
    c = dct.basis(len(values)) @ ((np.asarray(values, float) - pred) / steps)
    n, m = c.shape
    sim = ctx.copy()  # the coder's probabilities as they will evolve through the block
    p = sim.p
    intra_base = _NUM_CLASSES * _CTX_PER_CLASS
    out = np.zeros((n, m), dtype=np.int64)

    def bits(ctxs: list[int], bins: list[int]) -> float:
        return sum(_bin_bits(p, k, bit) for k, bit in zip(ctxs, bins, strict=True))

    for j in range(m):
        a1 = a2 = 0
        for k in range(n):
            base = intra_base if k == 0 else dct.next_class(a1, a2 if k > 1 else a1) \
                * _CTX_PER_CLASS
            x = float(c[k, j])
            r = int(np.clip(np.rint(x), -dct.MAX_COEFFICIENT, dct.MAX_COEFFICIENT))
            best = None
            for v in {r, 0, r - 1 if r > 0 else r + 1 if r < 0 else 0}:
                ctxs, bins = _binarise([base], [0], [v])
                cost = (x - v) ** 2 + lam * bits(ctxs, bins)
                if best is None or cost < best[0]:
                    best = (cost, v, ctxs, bins)
            _, v, ctxs, bins = best
            out[k, j] = v
            for kk, bit in zip(ctxs, bins, strict=True):
                if kk >= 0:
                    sim.update(kk, bit)
            a2, a1 = a1, abs(v)
    return out


PRED_RDO_LAMBDA = 0.05
"""``bapcast`` (predictive): the rate-distortion trade of the encoder's choice of each inter
residual, in squared quantiser steps per bit (0: every value rounded to its nearest index).
See :func:`_rdo_residuals`."""


def _rdo_residuals(x: np.ndarray, pred: np.ndarray, r: np.ndarray, bases: list[int],
                   sign_ctxs: list[int], ctx: _Contexts, lam: float) -> np.ndarray:
    """Residuals (n,) int64 of one ``bapcast`` inter frame chosen for distortion plus ``lam``
    times their estimated bits, in coding order.

    ``x`` (n,) are the frame's values in quantiser steps, ``pred`` (n,) their predictions and
    ``r`` (n,) the residuals of the rounded values (``rint(x) - pred``). Each BAP's candidates
    are ``r``, one step nearer zero and zero, each priced at ``(x - pred - c)^2 + lam * bits``,
    the bits those of its bins (:func:`_binarise`, contexts ``bases`` and ``sign_ctxs``) under
    the coder's probabilities as they will stand there (copied from ``ctx`` and updated with
    every bin chosen). The rebuilt index ``pred + c`` lies between the prediction and the
    rounded value, so it stays within the clamp; the decoder is not involved."""
    sim = ctx.copy()
    p = sim.p
    out = np.empty(len(r), dtype=np.int64)
    for j, (xj, pj, rj, base, sc) in enumerate(zip(x.tolist(), pred.tolist(), r.tolist(),
                                                    bases, sign_ctxs, strict=True)):
        best = None
        # Ties keep the candidate first in this order (the rounded residual first).
        for c in dict.fromkeys((rj, rj - 1 if rj > 0 else rj + 1 if rj < 0 else 0, 0)):
            ctxs, bins = _binarise([base], [sc], [c])
            cost = (xj - pj - c) ** 2 + lam * sum(_bin_bits(p, k, b) for k, b in
                                                  zip(ctxs, bins, strict=True))
            if best is None or cost < best[0]:
                best = (cost, c, ctxs, bins)
        _, c, ctxs, bins = best
        out[j] = c
        for k, b in zip(ctxs, bins, strict=True):
            if k >= 0:
                sim.update(k, b)
    return out


def _dct_bins(values: np.ndarray, pred: np.ndarray, steps: np.ndarray, ctx: _Contexts
              ) -> tuple[np.ndarray, tuple[list[int], list[int]]]:
    """Quantised coefficients (n, m) of a ``bapcast-dct`` block and its bins (contexts, bits);
    with :data:`RDO_LAMBDA`, chosen by :func:`_rdo_quantise` under the coder's contexts
    ``ctx``."""
    q = _rdo_quantise(values, pred, steps, ctx, RDO_LAMBDA) if RDO_LAMBDA > 0 \
        else dct.quantise(values, pred, steps)
    cls = dct.classes(q, _NUM_CLASSES)
    flat = q.T.ravel().tolist()
    return q, _binarise((cls.T.ravel() * _CTX_PER_CLASS).tolist(), [0] * len(flat), flat)


TRAINED_COUNT = 8
"""Updates a trained context counts as having seen already (:func:`trained_contexts`): its
adaptation starts at the rate of a context eight bins old (a shift of 4, :data:`_RATES`)
rather than at the fast rate of an untrained one, which would throw the trained estimate away
on the first few bins. On the studio's fitted 07_01 stream (bench rd's, not trained on) the
table saves this share of the coefficients' bits at quantiser 8: 0.3 % counted as 0 bins old,
4.1 % as 2, 4.8 % as 4, 5.6 % as 6, 5.9 % as 8 and as 12."""
CONTEXTS_FILE = "dct_contexts.txt"


@cache
def _trained_table() -> tuple[tuple[int, ...], tuple[bool, ...]]:
    from importlib.resources import files

    text = files("protocol").joinpath("data", CONTEXTS_FILE).read_text(encoding="ascii")
    rows = [line.split("#")[0].strip() for line in text.splitlines()]
    rows = [r for r in rows if r]
    if len(rows) != _NUM_CTX:
        raise RuntimeError(f"{CONTEXTS_FILE}: {len(rows)} contexts, the coder has {_NUM_CTX}")
    p, known = [], []
    for r in rows:
        known.append(r != "-")
        v = int(r) if r != "-" else _HALF_P
        if not _P_MIN <= v <= _P_MAX:
            raise RuntimeError(f"{CONTEXTS_FILE}: probability {v} out of range")
        p.append(v)
    return tuple(p), tuple(known)


def trained_contexts() -> _Contexts:
    """The ``bapcast-dct`` coder's contexts as an intra packet with the trained flag starts
    them: each context's probability of a one from ``protocol/data/dct_contexts.txt``, the bins
    of 25-frame blocks of CMU walks and runs that bench rd does not use (02_01, 02_03, 08_01,
    09_01; ``python -m benchmarks.train_contexts`` writes it), counted as :data:`TRAINED_COUNT`
    updates old; contexts the training never used start at 1/2, as untrained ones. A fixed
    start both sides know (as H.264's CABAC initialises its contexts from tables), not sent."""
    p, known = _trained_table()
    ctx = _Contexts(_NUM_CTX)
    ctx.p = list(p)
    ctx.n = [TRAINED_COUNT if k else 0 for k in known]
    return ctx


class _DctState:
    """What both sides know in ``bapcast-dct``: quantiser, mask, contexts, the last values."""

    __slots__ = ("ctx", "ids", "last", "lever", "mask", "quant", "steps")

    def __init__(self, quant: int, mask: np.ndarray, lever: bool, trained: bool = False
                 ) -> None:
        self.quant, self.mask, self.lever = quant, mask, lever
        self.ids = np.flatnonzero(mask)
        self.steps = _steps(quant, lever)[self.ids].astype(np.float64)
        self.ctx = trained_contexts() if trained else _Contexts(_NUM_CTX)
        self.last = np.zeros(self.ids.size)


class _Pending:
    """The packet being filled: its first frame's header fields, the coder, the frame count."""

    __slots__ = ("coder", "count", "intra", "mask", "payload", "pts", "pts_field", "pts_list",
                 "pts_steps", "quant", "values")

    def __init__(self, intra: bool, pts: int, pts_field: int, quant: int, mask: np.ndarray
                 ) -> None:
        self.intra, self.pts, self.pts_field, self.quant, self.mask = intra, pts, pts_field, \
            quant, mask
        self.pts_steps: list[int] = []
        self.pts_list: list[int] = [pts]
        self.coder: _BitEncoder | None = None
        self.payload = b""
        self.count = 0
        self.values: list[np.ndarray] = []  # bapcast-dct: the held frames' masked values

    def head(self, n: int) -> _Pending:
        """The first ``n`` frames as a packet of their own (``bapcast-dct`` splits)."""
        out = _Pending(self.intra, self.pts, self.pts_field, self.quant, self.mask)
        out.pts_list, out.pts_steps, out.count = self.pts_list[:n], self.pts_steps[:n - 1], n
        return out

    def tail(self, n: int) -> _Pending:
        """The frames after the first ``n``, as the inter packet that follows them."""
        out = _Pending(False, self.pts_list[n], self.pts_steps[n - 1], self.quant, self.mask)
        out.pts_list, out.pts_steps = self.pts_list[n:], self.pts_steps[n:]
        out.count = self.count - n
        return out


class BapDecoder:
    """Decode packets of either coding mode (as each header says) into BAP frames, aware of loss.

    After a sequence gap (or a corrupt packet) inter frames are dropped, and counted in
    ``frames_dropped``, until the next intra frame. A packet with a sequence number at or
    before the last one is ignored (``packets_late``) unless it is intra: an intra frame
    always restarts decoding (an encoder may have restarted).

    Parameters
    ----------
    stream_id : int or None
        Accept only packets of this stream id (others raise ``BitstreamError``); ``None``
        accepts any.

    Attributes
    ----------
    frames_decoded, packets_lost, corrupt_packets, bytes_received, frames_dropped,
    packets_late : int
        Counters since construction.
    """

    def __init__(self, *, stream_id: int | None = None) -> None:
        if stream_id is not None and (isinstance(stream_id, bool)
                                      or not isinstance(stream_id, (int, np.integer))
                                      or not 0 <= stream_id <= 255):
            raise ValueError(f"stream_id must be None or in 0..255, got {stream_id!r}")
        self.stream_id = stream_id
        self._state = None
        self._mode: int | None = None
        self._pts1 = 0
        self._pts_step = 0
        self._last_seq: int | None = None
        self._context: tuple[int, int] | None = None  # stream id, flags: for short packets
        self.frames_decoded = 0
        self.packets_lost = 0
        self.corrupt_packets = 0
        self.bytes_received = 0
        self.frames_dropped = 0
        self.packets_late = 0

    @property
    def synchronised(self) -> bool:
        """True when the next inter frame can be decoded (an intra frame was seen, no gap)."""
        return self._state is not None

    def header(self, packet: bytes | BapPacket) -> PacketHeader | None:
        """The header of ``packet`` as this decoder reads it, without decoding or counting
        anything: a short inter packet against the stream's last full-header packet and the
        last sequence number seen (None where there is none yet); raises ``BitstreamError``."""
        data = packet.data if isinstance(packet, BapPacket) else packet
        if is_short_packet(data):
            if self._context is None or self._last_seq is None:
                return None
            return parse_short_header(data, *self._context, self._last_seq)
        return parse_header(data)

    def decode(self, packet: bytes | BapPacket | None) -> list[BapFrame]:
        """Decode one packet into its frames (zero or more); raises only ``BitstreamError`` on
        bad input. ``None`` flushes and gives ``[]``.
        """
        if packet is None:
            return []
        data = packet.data if isinstance(packet, BapPacket) else packet
        if isinstance(data, (bytes, bytearray, memoryview)):
            self.bytes_received += len(data)
        try:
            header = self.header(data)
            if header is None:  # a short packet before any full one of its stream
                self.frames_dropped += 1
                return []
            if not is_short_packet(data):
                if self.stream_id is not None and header.stream_id != self.stream_id:
                    raise BitstreamError(f"stream id {header.stream_id}, expected "
                                         f"{self.stream_id}")
                self._context = header.context
        except BitstreamError:
            self.corrupt_packets += 1
            if is_short_packet(data):
                # Corrupt, or of a stream this decoder has no full packet of (an encoder
                # restarted, its first packets lost): either way the frames stop here.
                self._state = None
            raise
        seq = header.seq
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFF
            if gap >= 0x8000 and not header.is_intra:
                self.packets_late += 1
                return []
            if 0 < gap < 0x8000:
                self.packets_lost += gap
                self._state = None
                logger.debug("sequence gap of %d before packet %d", gap, seq)
        self._last_seq = seq
        if not header.is_intra and (self._state is None or self._mode != header.mode):
            self._state = None
            self.frames_dropped += header.frames
            return []
        try:
            frames = self._decode(header)
        except BitstreamError:
            self._state = None
            self.corrupt_packets += 1
            raise
        self.frames_decoded += len(frames)
        return frames

    def _next_pts(self, change: int) -> int:
        step = self._pts_step + change
        pts = self._pts1 + step
        if not (_INT64_MIN <= pts <= _INT64_MAX and _INT64_MIN <= step <= _INT64_MAX
                and _INT64_MIN <= change <= _INT64_MAX):
            raise BitstreamError("timestamp out of range")
        self._pts_step, self._pts1 = step, pts
        return pts

    def _frame_pts(self, h: PacketHeader, k: int) -> int:
        """The pts of frame ``k`` of packet ``h`` (an intra packet's first restarts the
        timeline), in order: each call moves the timeline on."""
        if k == 0 and h.is_intra:
            self._pts1, self._pts_step = h.pts_field, 0
            return h.pts_field
        if k == 0:
            return self._next_pts(h.pts_field)
        if h.pts_step is None:
            return self._next_pts(h.pts_steps[k - 1])
        return self._next_pts(h.pts_step - self._pts_step)

    def _decode(self, h: PacketHeader) -> list[BapFrame]:
        if h.mode == MODE_MPEG4:
            return [self._decode_mpeg4(h)]
        if h.mode == MODE_DCT:
            return self._decode_dct(h)
        frames = []
        state = self._state
        if h.is_intra:
            state = _State(h.quant, h.mask, np.zeros(NUM_BAPS, dtype=np.int64), h.pts_field,
                           h.lever)
        coder = _BitDecoder(state.ctx, h.payload)
        steps = _steps(state.quant, state.lever)[state.ids]
        for k in range(h.frames):
            if k == 0 and h.is_intra:
                q = np.array(_code_intra(coder, [0] * state.ids.size), dtype=np.int64)
                if np.any(np.abs(q) > state.limit):
                    raise BitstreamError("decoded value out of range")
                state.q1 = q
                state.q2 = q.copy()
                state.q3 = q.copy()
                pts = self._frame_pts(h, k)
                self._state, self._mode = state, MODE_BAPCAST
            else:
                pts = self._frame_pts(h, k)
                pred, cls, sign = state.predict(h.adaptive)
                r = np.array(_code_inter(coder, cls, sign, [0] * state.ids.size), dtype=np.int64)
                if np.any(np.abs(r) > 2 * state.limit):
                    raise BitstreamError("decoded residual out of range")
                q = pred + r
                if np.any(np.abs(q) > state.limit):
                    raise BitstreamError("decoded value out of range")
                state.update(q, pred)
            values = np.zeros(NUM_BAPS, dtype=np.int64)
            values[state.ids] = q * steps
            frames.append(BapFrame(values.astype(np.int32), state.mask, pts))
        return frames

    def _decode_dct(self, h: PacketHeader) -> list[BapFrame]:
        state = _DctState(h.quant, h.mask, h.lever, h.trained) if h.is_intra else self._state
        pred = np.zeros(state.ids.size) if h.is_intra else state.last
        ctx = state.ctx.copy()  # a corrupt packet must leave the state as it was
        coder = _BitDecoder(ctx, h.payload)
        n, m = h.frames, state.ids.size
        q = np.zeros((n, m), dtype=np.int64)
        intra_base = _NUM_CLASSES * _CTX_PER_CLASS
        for j in range(m):
            a1 = a2 = 0
            for k in range(n):
                base = intra_base if k == 0 else dct.next_class(a1, a2 if k > 1 else a1) \
                    * _CTX_PER_CLASS
                v = _code_int(coder, base, 0, 0)
                if v > dct.MAX_COEFFICIENT or v < -dct.MAX_COEFFICIENT:
                    raise BitstreamError("decoded coefficient out of range")
                q[k, j] = v
                a2, a1 = a1, abs(v)
        rebuilt = dct.rebuild(q, pred, state.steps)
        frames = []
        for k in range(n):
            pts = self._frame_pts(h, k)
            values = np.zeros(NUM_BAPS, dtype=np.int64)
            values[state.ids] = rebuilt[k]
            frames.append(BapFrame(values.astype(np.int32), state.mask, pts))
        state.ctx = ctx
        state.last = rebuilt[-1].astype(np.float64)
        self._state, self._mode = state, MODE_DCT
        return frames

    def _decode_mpeg4(self, h: PacketHeader) -> BapFrame:
        state, values, mask = mpeg4.decode_plane(None if h.is_intra else self._state, h.payload,
                                                 h.is_intra, h.quant)
        if h.is_intra:
            pts = h.pts_field
            self._pts1, self._pts_step = pts, 0
        else:
            pts = self._next_pts(h.pts_field)
        self._state, self._mode = state, MODE_MPEG4
        return BapFrame(values.astype(np.int32), mask, pts)
