"""The ``mpeg4`` BAP coding mode: ISO/IEC 14496-2 FBA predictive coding of BAPs.

This is the standard's method as its reference software does it (the MPEG-4 FBA coder
distributed with visage|SDK, ``FBAEncoder.cpp``/``FBADecoder.cpp``: the syntax of
``fba_object_plane`` for a BAP-only stream, ``code_ibap``/``code_pbap``, ``AR_Encode``,
``decode_a_symbol``, ``bap_update``); it is written here from that description, not copied.
Where a detail is the project's choice it says so (and docs/bap.md, section "mode mpeg4").

Quantiser
---------
BAP ``i`` at ``bap_quant`` ``Q`` has step ``BQP[i] * SCALE[Q]`` (intra and predicted alike:
the reference's IBQP equals BQP); ``Q = 0`` means unquantised (step 1). ``quant(v, step)`` is
``sign(v) * ((|v| + step // 2) // step)``, and 0 when ``|v| <= step // 2`` (ties go to zero).
Intra frames code ``quant(v)``; predicted frames code ``quant(v - prev)``, ``prev`` the value the
decoder rebuilt for the frame before (closed loop), and rebuild ``prev + q * step``.

Symbols and ranges
------------------
Each coded integer ``q`` becomes the symbol ``q - min`` of a per-BAP alphabet ``min..max``. The
ranges are sent in units of ``RANGE_DELTA`` = 60 (5 bits each, 0..31) and divided by
``SCALE[Q]``: ``max = m * 60 // SCALE[Q]``, ``min = -(m * 60 // SCALE[Q])``. Unsent, both
sides use the reference's default 1859, i.e. ``m = 31``, ``max = 1860 // SCALE[Q]``. The first
intra frame of a stream sends none (nothing is known yet); every later one sends the predicted
frames' max and min (``is_p_new_max``, ``is_p_new_min``; the intra ranges stay the default):
for each BAP the least ``m`` that covers :data:`RANGE_HEADROOM` times the largest |symbol| its
predicted frames wanted since the intra frame before, plus one (:func:`range_units`; project
choice: the reference software sends its defaults, and the standard leaves the choice to the
encoder). A predicted model then starts uniform over tens of symbols instead of thousands.
Values outside the range are clamped (project choice: the reference encoder stops with an
error), and the closed loop catches up over the following frames.

Adaptive arithmetic coder
-------------------------
The H.263 Annex E style coder on 16-bit registers (top 65535, quarter points 16384, 32768,
49152). Every BAP has two frequency models, intra and predicted, each a table of counts over
its alphabet, all 1 at every intra frame; ``cumul[k]`` is the sum of the counts of symbols
``k..n-1`` (``cumul[0]`` the total, ``cumul[n] = 0``). Coding symbol ``s`` maps
``[low, high]`` onto ``high = low - 1 + L * cumul[s] // cumul[0]``,
``low = low + L * cumul[s + 1] // cumul[0]`` (``L = high - low + 1``), then renormalises
(Witten-Neal-Cleary, with pending opposite bits). After a predicted symbol its count goes up by
one; when ``cumul[0]`` has reached 16383 all counts are first halved (``(f + 1) // 2``). The
intra model is used once per intra frame and starts uniform each time. A frame's symbols, in
the standard's group order (group 1's BAPs, then group 2's, ..., each group's BAPs in id order),
form one arithmetic code, ended by ``encoder_flush`` (the pending bits plus two). The coder
avoids start-code emulation by stuffing a 1 after 22 zeros in a row of its output.

Payload byte layout (``fba_object_plane`` of a BAP-only stream, MSB first)
-------------------------------------------------------------------------
=====================  =====  ==============================================================
field                  bits   value written here
=====================  =====  ==============================================================
is_intra               1      1 intra, 0 predicted (must equal the packet header's flag)
fba_paramset_mask      2      2 (BAPs only)
*intra only:*
is_frame_rate          1      0 (the packet header carries timestamps); if 1, 8+4+1 follow
is_time_code           1      0; if 1, 5+6+1+6 follow
*always:*
skip_frames            1      0; if 1, 4-bit chunks follow, 15 meaning "and more"
*intra only:*
bap_quant              5      the quantiser (must equal the packet header's)
24 x group             3+     marker 1, bap_mask_type 2 (0 none, 1 a bit per member in
                              group order follows, 3 all; 2 is invalid)
suggested_gender       1      0
coding_type            1      0 (predictive; 1, DCT, is not supported)
is_i_new_max/min,      4      0 0 0 0; a set flag is followed, per group, by a marker bit
is_p_new_max/min              before every 4th member and 5 bits per masked member
*always:*
arithmetic code        ...    the masked BAPs' symbols, bit-stuffed, flushed
padding                0..7   1 bits up to the byte boundary (project choice: ones never
                              complete a run of zeros)
=====================  =====  ==============================================================

The decoder reads zeros past the end of the payload inside the arithmetic code (the flush makes
any continuation decode alike) and raises :class:`~shared.errors.BitstreamError` on anything
malformed: a missing marker, mask type 2, DCT coding, a stuffing bit that is not 1, a header
field past the end, a quantiser or intra flag that disagrees with the packet header.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from protocol.bap_table import BAPS, NUM_BAPS, NUM_GROUPS, group_members
from shared.errors import BitstreamError

SCALE: tuple[int, ...] = (0, 1, 2, 3, 5, 7, 9, 11, 14, 17, 20, 23, 27, 31, 35, 39, 43, 47, 52, 57,
                          62, 67, 72, 77, 82, 88, 94, 100, 106, 113, 120, 127)
"""The standard's BAP quantiser scale table (``bap_pred_scale``), indexed by ``bap_quant``."""

Q1, Q2, Q3, TOP = 16384, 32768, 49152, 65535
MAX_FREQUENCY = 16383
RANGE_DELTA = 60
DEFAULT_RANGE = 31  # the reference's 1859, rounded up to RANGE_DELTA units: 1860
RANGE_HEADROOM = 1.25
"""Predicted-symbol ranges sent at an intra frame cover this many times the largest
|symbol| of the intra period before (:func:`range_units`)."""
STUFF_RUN = 22
PARAMSET_BAP = 2
_INT32_MAX = 2**31 - 1


# ---------------------------------------------------------------------------------------------
# Tables


@cache
def coding_order() -> np.ndarray:
    """BAP indices (0-based) in the standard's coding order: group by group, id order within."""
    out = np.concatenate([np.array(group_members(g), dtype=np.int64) - 1
                          for g in range(1, NUM_GROUPS + 1)])
    out.setflags(write=False)
    return out


@cache
def _groups() -> tuple[np.ndarray, ...]:
    return tuple(np.array(group_members(g), dtype=np.int64) - 1 for g in range(1, NUM_GROUPS + 1))


@cache
def _bqp() -> np.ndarray:
    out = np.array([b.step for b in BAPS], dtype=np.int64)
    out.setflags(write=False)
    return out


def steps(quant: int) -> np.ndarray:
    """Quantiser steps ``BQP * SCALE[quant]`` of all BAPs, shape (296,); 1 where ``quant == 0``."""
    return _bqp() * SCALE[quant] if quant else np.ones(NUM_BAPS, dtype=np.int64)


def default_range(quant: int) -> int:
    """Largest symbol magnitude of the default range at ``quant``: ``1860 // SCALE[quant]``."""
    return DEFAULT_RANGE * RANGE_DELTA // (SCALE[quant] if quant else 1)


def quant(values: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The reference's quantiser on integers: round to nearest, ties (and ``|v| <= step // 2``)
    towards zero. ``values`` and ``step`` int64 arrays of one shape."""
    mag = np.abs(values)
    half = step // 2
    level = np.where(mag <= half, 0, (mag + half) // step)
    return np.sign(values) * level


# ---------------------------------------------------------------------------------------------
# Frequency models


class FrequencyModel:
    """An adaptive count table over ``n`` symbols; ``cumul`` (n + 1,) as the standard keeps it.

    ``cumul[k]`` is the total count of symbols ``k..n-1``; all counts start at 1.
    """

    __slots__ = ("cumul", "freq", "n")

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n = n
        self.freq = np.ones(n, dtype=np.int64)
        self.cumul = np.arange(n, -1, -1, dtype=np.int64)

    def update(self, symbol: int) -> None:
        """Count one more ``symbol``, halving every count first once the total is 16383."""
        if self.cumul[0] == MAX_FREQUENCY:
            self.freq = (self.freq + 1) // 2
            self.cumul[:-1] = np.cumsum(self.freq[::-1])[::-1]
        self.freq[symbol] += 1
        self.cumul[:symbol + 1] += 1

    def find(self, cum: int) -> int:
        """The symbol ``s`` with ``cumul[s + 1] <= cum < cumul[s]`` (``0 <= cum < cumul[0]``)."""
        return self.n - int(np.searchsorted(self.cumul[::-1], cum, side="right"))


# ---------------------------------------------------------------------------------------------
# Bit writer and reader


class BitWriter:
    """MSB-first bits: fixed-length fields with :meth:`put`, the arithmetic code through
    :class:`SacEncoder` (which stuffs)."""

    __slots__ = ("bits",)

    def __init__(self) -> None:
        self.bits: list[int] = []

    def put(self, n: int, value: int) -> None:
        for i in range(n - 1, -1, -1):
            self.bits.append((value >> i) & 1)

    def to_bytes(self) -> bytes:
        """The bits padded with ones to a byte boundary."""
        bits = self.bits + [1] * (-len(self.bits) % 8)
        if not bits:
            return b""
        return np.packbits(np.array(bits, dtype=np.uint8)).tobytes()


class BitReader:
    """MSB-first reader of a payload; fields past the end raise ``BitstreamError``."""

    __slots__ = ("data", "limit", "pos")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.limit = len(data) * 8
        self.pos = 0

    def get(self, n: int, what: str) -> int:
        if self.pos + n > self.limit:
            raise BitstreamError(f"truncated {what}")
        v = 0
        data, pos = self.data, self.pos
        for p in range(pos, pos + n):
            v = (v << 1) | ((data[p >> 3] >> (7 - (p & 7))) & 1)
        self.pos = pos + n
        return v

    def bit_or_zero(self) -> tuple[int, bool]:
        """The next bit, or 0 past the end; the flag says whether it was real."""
        p = self.pos
        self.pos = p + 1
        if p >= self.limit:
            return 0, False
        return (self.data[p >> 3] >> (7 - (p & 7))) & 1, True


# ---------------------------------------------------------------------------------------------
# Arithmetic coder


class SacEncoder:
    """The FBA arithmetic encoder (16-bit registers, pending opposite bits, zero-run stuffing)."""

    __slots__ = ("high", "low", "opposite", "out", "zerorun")

    def __init__(self, out: BitWriter) -> None:
        self.out = out
        self.low, self.high, self.opposite, self.zerorun = 0, TOP, 0, 0

    def _bit(self, bit: int) -> None:
        bits = self.out.bits
        if self.zerorun == STUFF_RUN:
            bits.append(1)
            self.zerorun = 0
        bits.append(bit)
        self.zerorun = 0 if bit else self.zerorun + 1

    def _bit_plus_opposite(self, bit: int) -> None:
        self._bit(bit)
        for _ in range(self.opposite):
            self._bit(bit ^ 1)
        self.opposite = 0

    def encode(self, symbol: int, cumul: np.ndarray) -> None:
        """Code ``symbol`` (0..n-1) with the table ``cumul`` (n + 1,)."""
        low, high = self.low, self.high
        length = high - low + 1
        total = int(cumul[0])
        high = low - 1 + length * int(cumul[symbol]) // total
        low = low + length * int(cumul[symbol + 1]) // total
        while True:
            if high < Q2:
                self.low, self.high = low, high
                self._bit_plus_opposite(0)
            elif low >= Q2:
                self.low, self.high = low, high
                self._bit_plus_opposite(1)
                low -= Q2
                high -= Q2
            elif low >= Q1 and high < Q3:
                self.opposite += 1
                low -= Q1
                high -= Q1
            else:
                break
            low <<= 1
            high = (high << 1) | 1
        self.low, self.high = low, high

    def flush(self) -> None:
        """End the code: one more pending bit, then the bit that selects the final quarter."""
        self.opposite += 1
        self._bit_plus_opposite(0 if self.low < Q1 else 1)
        self.low, self.high, self.zerorun = 0, TOP, 0


class SacDecoder:
    """The FBA arithmetic decoder; reads zeros past the end of the data, never errs on values
    (any bits decode to some symbols), only on a stuffing bit that is not 1."""

    __slots__ = ("code", "high", "low", "reader", "zerorun")

    def __init__(self, reader: BitReader) -> None:
        self.reader = reader
        self.low, self.high, self.zerorun, self.code = 0, TOP, 0, 0
        code = 0
        for _ in range(16):
            code = (code << 1) | self._bit()
        self.code = code

    def _bit(self) -> int:
        bit, real = self.reader.bit_or_zero()
        if not real:
            return 0
        if self.zerorun == STUFF_RUN:
            if not bit:
                raise BitstreamError("arithmetic code: stuffing bit is not 1")
            bit, real = self.reader.bit_or_zero()
            self.zerorun = 0
            if not real:
                return 0
        self.zerorun = 0 if bit else self.zerorun + 1
        return bit

    def decode(self, model: FrequencyModel) -> int:
        low, high, code = self.low, self.high, self.code
        cumul = model.cumul
        total = int(cumul[0])
        length = high - low + 1
        cum = ((code - low + 1) * total - 1) // length
        symbol = model.find(cum)
        high = low - 1 + length * int(cumul[symbol]) // total
        low = low + length * int(cumul[symbol + 1]) // total
        if not low <= code <= high:  # cannot happen for any input; kept as a bound
            raise BitstreamError("arithmetic code out of its interval")
        while True:
            if high < Q2:
                pass
            elif low >= Q2:
                code -= Q2
                low -= Q2
                high -= Q2
            elif low >= Q1 and high < Q3:
                code -= Q1
                low -= Q1
                high -= Q1
            else:
                break
            low <<= 1
            high = (high << 1) | 1
            code = (code << 1) | self._bit()
        self.low, self.high, self.code = low, high, code
        return symbol


# ---------------------------------------------------------------------------------------------
# Stream state shared by encoder and decoder


class Mpeg4State:
    """What both sides hold after an intra frame: mask, quantiser, ranges, rebuilt values and
    the per-BAP predicted-frame models (the intra models are built when used)."""

    __slots__ = ("ids", "imax", "imin", "mask", "models", "peak", "pmax", "pmin", "prev",
                 "quant", "steps")

    def __init__(self, quant_: int, mask: np.ndarray, imax: np.ndarray | None = None,
                 imin: np.ndarray | None = None, pmax: np.ndarray | None = None,
                 pmin: np.ndarray | None = None) -> None:
        self.quant = quant_
        self.mask = mask
        order = coding_order()
        self.ids = order[mask[order]]
        n = self.ids.size
        r = default_range(quant_)
        self.imax = np.full(n, r, np.int64) if imax is None else imax
        self.imin = np.full(n, -r, np.int64) if imin is None else imin
        self.pmax = np.full(n, r, np.int64) if pmax is None else pmax
        self.pmin = np.full(n, -r, np.int64) if pmin is None else pmin
        self.steps = steps(quant_)[self.ids]
        self.prev = np.zeros(n, dtype=np.int64)
        self.models = [FrequencyModel(int(hi - lo + 1)) for hi, lo in zip(self.pmax, self.pmin)]
        # Encoder only: each BAP's largest |predicted symbol| wanted since the intra frame
        # (before clamping to the range), for the next intra frame's ranges.
        self.peak = np.zeros(n, dtype=np.int64)


def _put_header(w: BitWriter, intra: bool) -> None:
    w.put(1, int(intra))
    w.put(2, PARAMSET_BAP)
    if intra:
        w.put(1, 0)  # is_frame_rate
        w.put(1, 0)  # is_time_code
    w.put(1, 0)  # skip_frames


def range_units(peak: np.ndarray, quant_: int) -> np.ndarray:
    """Range values (5-bit units of :data:`RANGE_DELTA`, 1..31) whose predicted-symbol range
    ``m * 60 // SCALE[quant]`` covers :data:`RANGE_HEADROOM` times ``peak`` (the largest
    |symbol| per BAP of the last intra period) plus one."""
    scaler = SCALE[quant_] if quant_ else 1
    need = np.ceil(RANGE_HEADROOM * np.asarray(peak, float)) + 1
    m = np.ceil(need * scaler / RANGE_DELTA)
    # m * 60 // scaler must reach need: ceil above can fall a unit short after the floor.
    m = np.where((m * RANGE_DELTA) // scaler < need, m + 1, m)
    return np.clip(m, 1, DEFAULT_RANGE).astype(np.int64)


def _put_ranges(w: BitWriter, mask: np.ndarray, units: np.ndarray) -> None:
    """One range field (``units`` (296,), read where ``mask``): per group, a marker bit before
    every 4th member and 5 bits per masked member."""
    for members in _groups():
        for j, idx in enumerate(members.tolist()):
            if not j & 3:
                w.put(1, 1)
            if mask[idx]:
                w.put(5, int(units[idx]))


def _put_intra_fields(w: BitWriter, quant_: int, mask: np.ndarray,
                      p_units: np.ndarray | None = None) -> None:
    w.put(5, quant_)
    for members in _groups():
        w.put(1, 1)  # marker
        sub = mask[members]
        if not sub.any():
            w.put(2, 0)
        elif sub.all():
            w.put(2, 3)
        else:
            w.put(2, 1)
            for b in sub:
                w.put(1, int(b))
    w.put(1, 0)  # suggested_gender
    w.put(1, 0)  # coding_type: predictive
    if p_units is None:
        w.put(4, 0)  # no new min/max: the defaults
        return
    w.put(2, 0)  # is_i_new_max, is_i_new_min: the defaults
    w.put(2, 3)  # is_p_new_max, is_p_new_min: sent
    _put_ranges(w, mask, p_units)  # p max
    _put_ranges(w, mask, p_units)  # p min (its magnitude)


def encode_plane(state: Mpeg4State | None, values: np.ndarray, mask: np.ndarray, quant_: int,
                 intra: bool, *, ranges: bool = True) -> tuple[Mpeg4State, bytes]:
    """Code one frame; returns the state after it and the payload.

    Parameters
    ----------
    state : Mpeg4State or None
        The state after the previous frame (ignored, and may be None, when ``intra``).
    values : ndarray of shape (296,) int64
        BAP values (only the masked ones are read).
    mask : ndarray of shape (296,) bool
    quant_ : int
        ``bap_quant``, 0..31.
    intra : bool
    ranges : bool
        At an intra frame, send each BAP's predicted-symbol range (:func:`range_units`) from
        the peaks of the intra period before it (``state``, with the same mask; peaks at
        another quantiser are scaled by the ratio of the two scales), rather than leave the
        default (1860 // SCALE[quant]) in force; the first intra frame, one whose mask changed
        and the lossless quantiser 0 keep the default.
    """
    w = BitWriter()
    _put_header(w, intra)
    if intra:
        p_units = None
        if (ranges and state is not None and quant_ and state.quant
                and np.array_equal(state.mask, mask)):
            peak = -(-state.peak * SCALE[state.quant] // SCALE[quant_])  # ceil
            units = range_units(peak, quant_)  # coding order: the mask is the same
            r = units * RANGE_DELTA // SCALE[quant_]
            state = Mpeg4State(quant_, mask.copy(), pmax=r, pmin=-r)
            p_units = np.zeros(NUM_BAPS, dtype=np.int64)
            p_units[state.ids] = units
        else:
            state = Mpeg4State(quant_, mask.copy())
        _put_intra_fields(w, quant_, mask, p_units)
    sac = SacEncoder(w)
    v = values[state.ids].astype(np.int64)
    st = state.steps
    if intra:
        q = np.clip(quant(v, st), state.imin, state.imax)
        q = np.clip(q, -(_INT32_MAX // st), _INT32_MAX // st)
        sym = (q - state.imin).tolist()
        for s, hi, lo in zip(sym, state.imax.tolist(), state.imin.tolist()):
            n = hi - lo + 1
            sac.encode(s, np.arange(n, -1, -1, dtype=np.int64))
        state.prev = q * st
    else:
        prev = state.prev
        wanted = quant(v - prev, st)
        np.maximum(state.peak, np.abs(wanted), out=state.peak)
        q = np.clip(wanted, state.pmin, state.pmax)
        # keep the rebuilt value in int32
        q = np.clip(q, -((_INT32_MAX + prev) // st), (_INT32_MAX - prev) // st)
        sym = (q - state.pmin).tolist()
        for s, model in zip(sym, state.models):
            sac.encode(s, model.cumul)
            model.update(s)
        state.prev = prev + q * st
    sac.flush()
    return state, w.to_bytes()


def _read_ranges(r: BitReader, mask: np.ndarray, scaler: int, sign: int) -> np.ndarray:
    out = np.zeros(NUM_BAPS, dtype=np.int64)
    for members in _groups():
        for j, idx in enumerate(members.tolist()):
            if not j & 3 and r.get(1, "range marker") != 1:
                raise BitstreamError("range marker bit is not 1")
            if mask[idx]:
                out[idx] = sign * (r.get(5, "range") * RANGE_DELTA // scaler)
    return out


def decode_plane(state: Mpeg4State | None, payload: bytes, intra: bool, quant_: int | None
                 ) -> tuple[Mpeg4State, np.ndarray, np.ndarray]:
    """Decode one frame's payload; returns the state, the values (296,) int64 and the mask.

    ``state`` is the state after the previous frame (None only when ``intra``); ``quant_`` is
    the packet header's quantiser (intra). Raises only ``BitstreamError``.
    """
    r = BitReader(payload)
    if r.get(1, "is_intra") != int(intra):
        raise BitstreamError("is_intra disagrees with the packet header")
    if r.get(2, "fba_paramset_mask") != PARAMSET_BAP:
        raise BitstreamError("fba_paramset_mask is not BAPs only")
    if intra:
        if r.get(1, "is_frame_rate"):
            r.get(13, "frame rate")
        if r.get(1, "is_time_code"):
            r.get(18, "time code")
    if r.get(1, "skip_frames"):
        while r.get(4, "skip frames") == 15:
            pass
    if intra:
        q_ = r.get(5, "bap_quant")
        if q_ != quant_:
            raise BitstreamError(f"bap_quant {q_} disagrees with the packet header's {quant_}")
        mask = np.zeros(NUM_BAPS, dtype=bool)
        for members in _groups():
            if r.get(1, "mask marker") != 1:
                raise BitstreamError("mask marker bit is not 1")
            kind = r.get(2, "bap_mask_type")
            if kind == 1:
                for idx in members.tolist():
                    mask[idx] = bool(r.get(1, "group mask"))
            elif kind == 3:
                mask[members] = True
            elif kind == 2:
                raise BitstreamError("bap_mask_type 2 is invalid")
        r.get(1, "suggested_gender")
        if r.get(1, "coding_type"):
            raise BitstreamError("DCT coding is not supported")
        flags = [r.get(1, "new min/max flag") for _ in range(4)]
        scaler = SCALE[q_] if q_ else 1
        state = Mpeg4State(q_, mask)
        order = state.ids
        for k, (flag, sign) in enumerate(zip(flags, (1, -1, 1, -1))):
            if flag:
                got = _read_ranges(r, mask, scaler, sign)[order]
                if k == 0:
                    state.imax = got
                elif k == 1:
                    state.imin = got
                elif k == 2:
                    state.pmax = got
                else:
                    state.pmin = got
        if flags[2] or flags[3]:
            state.models = [FrequencyModel(int(hi - lo + 1))
                            for hi, lo in zip(state.pmax, state.pmin)]
    elif state is None:
        raise BitstreamError("predicted frame without an intra frame")
    sac = SacDecoder(r)
    st = state.steps
    n = state.ids.size
    q = np.zeros(n, dtype=np.int64)
    if intra:
        for k, (hi, lo) in enumerate(zip(state.imax.tolist(), state.imin.tolist())):
            m = FrequencyModel(hi - lo + 1)
            q[k] = sac.decode(m) + lo
        rebuilt = q * st
    else:
        for k, (model, lo) in enumerate(zip(state.models, state.pmin.tolist())):
            s = sac.decode(model)
            model.update(s)
            q[k] = s + lo
        rebuilt = state.prev + q * st
    if np.any(np.abs(rebuilt) > _INT32_MAX):
        raise BitstreamError("decoded value out of range")
    state.prev = rebuilt
    values = np.zeros(NUM_BAPS, dtype=np.int64)
    values[state.ids] = rebuilt
    return state, values, state.mask
