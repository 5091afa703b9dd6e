"""Known answers for the mpeg4 coding mode: the FBA arithmetic coder, its models, the plane
syntax, bit-exact round trips on random and real motion, and hostile input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from protocol import mpeg4
from protocol.bap_table import BAPS, NUM_BAPS
from protocol.codec import MODE_MPEG4, BapDecoder, BapEncoder, parse_header, parse_stream_headers
from protocol.mpeg4 import (
    BitReader,
    BitWriter,
    FrequencyModel,
    SacDecoder,
    SacEncoder,
    coding_order,
    default_range,
    quant,
)
from shared.errors import BitstreamError
from tests.protocol.streams import (
    BODY_IDS,
    DATA,
    FRAME_US,
    assert_only_bitstream_errors,
    body_mask,
)


def smooth(n_frames: int, seed: int) -> np.ndarray:
    """Smooth random BAP trajectories (n_frames, 296), within the standard's default ranges."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 25
    amp = rng.uniform(0, 40000, NUM_BAPS)
    freq = rng.uniform(0.2, 2.0, NUM_BAPS)
    phase = rng.uniform(0, 2 * np.pi, NUM_BAPS)
    return amp * np.sin(2 * np.pi * freq * t[:, None] + phase) + rng.normal(0, 30, (n_frames,
                                                                                  NUM_BAPS))


def bits_of(data: bytes) -> str:
    return "".join(f"{b:08b}" for b in data)


# --- arithmetic coder, worked by hand ----------------------------------------------------------

def test_arithmetic_coder_hand_worked_sequence():
    # Model: 3 symbols, counts 1 1 1, so cumul = [3, 2, 1, 0] (cumul[k] = counts of k..2).
    # Code symbols 0 then 2 from low = 0, high = 65535.
    #
    # Symbol 0: L = 65536; high = 0 - 1 + 65536*3//3 = 65535; low = 0 + 65536*2//3 = 43690.
    #   low >= 32768: emit 1; low, high = 10922, 32767; double: 21844, 65535.
    #   Now low < 32768 <= high and high >= 49152: stop.          bits so far: 1
    # Symbol 2: L = 65535 - 21844 + 1 = 43692; high = 21843 + 43692*1//3 = 21843 + 14564 =
    #   36407; low = 21844 + 0 = 21844.
    #   16384 <= low and high < 49152: one pending bit; low, high = 5460, 20023; double:
    #   10920, 40047. Now low < 16384 and high >= 32768: stop.    bits so far: 1
    # Flush: pending 1 + 1 = 2; low = 10920 < 16384: emit 0 and the two pending opposites 1 1.
    #                                                               bits: 1 011
    # Padding with ones to a byte: 1011 1111 = 0xBF.
    cumul = np.array([3, 2, 1, 0])
    w = BitWriter()
    sac = SacEncoder(w)
    sac.encode(0, cumul)
    assert (sac.low, sac.high, sac.opposite) == (21844, 65535, 0)
    sac.encode(2, cumul)
    assert (sac.low, sac.high, sac.opposite) == (10920, 40047, 1)
    sac.flush()
    assert "".join(map(str, w.bits)) == "1011"
    assert w.to_bytes() == b"\xbf"
    # Decoder: code = 1011 1111 0000 0000 (zeros past the end) = 48896;
    # cum = ((48896 + 1) * 3 - 1) // 65536 = 2, and cumul[1] = 2 <= 2 < cumul[0] = 3: symbol 0.
    dec = SacDecoder(BitReader(b"\xbf"))
    assert dec.code == 48896
    model = FrequencyModel(3)
    assert dec.decode(model) == 0
    assert dec.decode(model) == 2


def test_frequency_model_updates_and_rescales_by_hand():
    m = FrequencyModel(3)
    assert_array_equal(m.cumul, [3, 2, 1, 0])
    m.update(1)  # counts 1 2 1
    assert_array_equal(m.freq, [1, 2, 1])
    assert_array_equal(m.cumul, [4, 3, 1, 0])
    assert [m.find(c) for c in range(4)] == [2, 1, 1, 0]
    # At the maximum total (16383) the counts are halved, (f + 1) // 2, before the increment:
    # counts 16382 1 -> 8191 1 -> symbol 1 counted: 8191 2, cumul [8193, 2, 0].
    m = FrequencyModel(2)
    m.freq = np.array([16382, 1])
    m.cumul = np.array([16383, 1, 0])
    m.update(1)
    assert_array_equal(m.freq, [8191, 2])
    assert_array_equal(m.cumul, [8193, 2, 0])


def test_stuffing_after_22_zeros_and_its_check():
    # Symbol 1 of counts [16382, 1] sits at the bottom of the interval: about 14 zeros each.
    cumul = np.array([16383, 1, 0])
    w = BitWriter()
    sac = SacEncoder(w)
    for _ in range(3):
        sac.encode(1, cumul)
    sac.flush()
    bits = "".join(map(str, w.bits))
    assert bits.startswith("0" * 22 + "1")  # the stuffed one
    data = w.to_bytes()
    dec = SacDecoder(BitReader(data))
    model = FrequencyModel(2)
    model.freq = np.array([16382, 1])
    model.cumul = cumul.copy()
    assert [dec.decode(model) for _ in range(3)] == [1, 1, 1]
    bad = bytearray(data)
    bad[2] ^= 0x80 >> (22 - 16)  # bit 22: the stuffed one becomes a zero
    with pytest.raises(BitstreamError, match="stuffing"):
        d = SacDecoder(BitReader(bytes(bad)))
        for _ in range(3):
            d.decode(model)


def test_quantiser_rounds_ties_to_zero():
    step = np.full(7, 128)
    v = np.array([0, 64, 65, -64, -65, 191, 192])
    assert_array_equal(quant(v, step), [0, 0, 1, 0, -1, 1, 2])
    assert default_range(1) == 1860 and default_range(31) == 14 and default_range(0) == 1860


def test_coding_order_is_group_by_group():
    order = coding_order() + 1
    assert list(order[:11]) == [1, 2, 3, 4, 6, 10, 14, 5, 7, 11, 15]
    assert sorted(order) == list(range(1, NUM_BAPS + 1))


# --- plane syntax --------------------------------------------------------------------------------

def test_intra_packet_layout_known_answer():
    mask = body_mask([1, 2, 3, 4])
    enc = BapEncoder(mode="mpeg4", quant=2, stream_id=5)
    (packet,) = enc.encode_values(np.zeros(NUM_BAPS), mask, 1000)
    d = packet.data
    assert d[1] == MODE_MPEG4 | 0x08  # mode 0, intra
    assert d[2] == 5 and d[5:7] == bytes([0xD0, 0x0F]) and d[7] == 2
    h = parse_header(d)
    assert h.mode == MODE_MPEG4 and h.mask is None and h.quant == 2
    bits = bits_of(h.payload)
    # is_intra 1, paramset 10, frame rate 0, time code 0, skip 0, bap_quant 00010;
    # group 1 (ids 1-3, all): marker 1, type 11; group 2 ({4, 6, 10, 14}, only 4): 1 01 1000;
    # groups 3..24 empty: 1 00 each; gender 0, coding type 0, no new min/max 0000.
    head = "1" + "10" + "0" + "0" + "0" + "00010" + "111" + "101" + "1000" + "100" * 22
    assert bits.startswith(head + "0" + "0" + "0000")
    # Then 4 symbols of the uniform intra model (3721 symbols at quant 2: +-930), about 11.9
    # bits each, and the flush.
    assert 4 * 11 <= len(bits) - len(head) - 6 <= 4 * 12 + 2 + 8 + 4
    (inter,) = enc.encode_values(np.zeros(NUM_BAPS), mask, 41000)
    hi = parse_header(inter.data)
    assert not hi.is_intra and bits_of(hi.payload).startswith("0" + "10" + "0")


def test_decoder_reads_ranges_sent_in_the_stream():
    # An intra plane with is_p_new_max/min set: P ranges of 1 * 60 // SCALE[1] = 60 symbols.
    mask = body_mask([4])
    w = BitWriter()
    w.put(1, 1), w.put(2, 2), w.put(3, 0), w.put(5, 1)
    for g in range(24):
        w.put(1, 1)
        w.put(2, 1 if g == 1 else 0)
        if g == 1:
            w.put(4, 0b1000)
    w.put(2, 0)
    w.put(4, 0b0011)  # no intra ranges; predicted max and min follow
    for _ in range(2):
        for g in range(24):
            members = [m for m in coding_order() if BAPS[m].group == g + 1]
            for j, idx in enumerate(members):
                if not j & 3:
                    w.put(1, 1)
                if mask[idx]:
                    w.put(5, 1)
    sac = SacEncoder(w)
    n = 2 * 1860 + 1
    sac.encode(1860 + 7, np.arange(n, -1, -1))  # intra value 7
    sac.flush()
    state, values, got_mask = mpeg4.decode_plane(None, w.to_bytes(), True, 1)
    assert_array_equal(got_mask, mask)
    assert values[3] == 7 * 128
    assert state.pmax.tolist() == [60] and state.pmin.tolist() == [-60]
    assert state.models[0].n == 121


def test_malformed_planes_raise_bitstream_error():
    good = mpeg4.encode_plane(None, np.zeros(NUM_BAPS, np.int64), body_mask(), 3, True)[1]
    with pytest.raises(BitstreamError, match="is_intra"):
        mpeg4.decode_plane(None, good, False, 3)
    with pytest.raises(BitstreamError, match="bap_quant"):
        mpeg4.decode_plane(None, good, True, 4)
    with pytest.raises(BitstreamError, match="without an intra"):
        mpeg4.decode_plane(None, b"\x40", False, None)
    for payload, what in ((b"\x80", "paramset"), (b"", "truncated"),
                          (bytes([0xC0, 0x40]), "marker")):
        with pytest.raises(BitstreamError, match=what):
            mpeg4.decode_plane(None, payload, True, 2)


# --- round trips ---------------------------------------------------------------------------------

def encode_decode(values: np.ndarray, mask: np.ndarray, **kw):
    enc = BapEncoder(mode="mpeg4", **kw)
    dec = BapDecoder()
    rebuilt, decoded, packets = [], [], []
    for i, v in enumerate(values):
        (p,) = enc.encode_values(v, mask, i * FRAME_US)
        rebuilt.append(enc.reconstructed.copy())
        packets.append(p)
        (f,) = dec.decode(p.data)
        assert f.pts == i * FRAME_US
        assert_array_equal(f.mask, mask)
        decoded.append(f.values)
    return np.array(rebuilt), np.array(decoded), packets


@pytest.mark.parametrize("q", [1, 4, 12, 31])
def test_round_trip_random_motion_bit_exact_within_half_step(q):
    values = smooth(60, seed=q)
    mask = body_mask()
    rebuilt, decoded, packets = encode_decode(values, mask, quant=q, intra_period=25)
    assert_array_equal(decoded, rebuilt)  # bit exact: the decoder holds the encoder's state
    steps = mpeg4.steps(q)
    err = np.abs(decoded[:, mask] - np.rint(values[:, mask]))
    assert np.all(err <= steps[mask] // 2)
    assert [p.is_keyframe for p in packets] == [i % 25 == 0 for i in range(60)]


@pytest.mark.parametrize("name", ["no.bap", "sit.bap", "pivot.bap"])
def test_round_trip_real_bap_files(name):
    from protocol.bapfile import read_bap

    bf = read_bap(DATA / name)
    assert bf.frames
    for mode, kw in (("mpeg4", {"quant": 1}), ("bapcast", {"quant": 0})):
        enc, dec = BapEncoder(mode=mode, **kw), BapDecoder()
        for i, frame in enumerate(bf.frames):
            v, mask = frame.values.astype(np.float64), frame.mask
            (p,) = enc.encode_values(v, mask, i * FRAME_US)
            (f,) = dec.decode(p)
            assert_array_equal(f.values, enc.reconstructed)
            if mode == "bapcast":
                assert_array_equal(f.values[mask], v[mask])  # lossless
            else:
                assert np.all(np.abs(f.values[mask] - v[mask]) <= mpeg4.steps(1)[mask] // 2)


def test_round_trip_cmu_clip_both_modes():
    from shared.bvh import read_bvh, retarget_to_hanim
    from shared.skeleton import pose_to_baps

    motion = retarget_to_hanim(read_bvh(DATA / "mocap" / "07_01.bvh"), fps=25)
    values = np.array([pose_to_baps(r, t)[0] for r, t in zip(motion.local_rotations,
                                                              motion.root_translation)])
    mask = pose_to_baps(motion.local_rotations[0], motion.root_translation[0])[1]
    rebuilt, decoded, _ = encode_decode(values, mask, quant=4)
    assert_array_equal(decoded, rebuilt)
    for kw in ({"quant": 4}, {"quant": 4, "frames_per_packet": 5}):
        enc, dec = BapEncoder(**kw), BapDecoder()
        pk, rb = [], []
        for i, v in enumerate(values):
            pk += enc.encode_values(v, mask, i * FRAME_US)
            rb.append(enc.reconstructed.copy())
        pk += enc.flush()
        out = [f.values for p in pk for f in dec.decode(p)]
        assert_array_equal(np.array(out), np.array(rb))


def test_out_of_range_values_saturate_then_catch_up():
    # The default intra range is +-1860 steps: root translation at quant 1 (step 64, 1e-5 m)
    # covers +-1.19 m. 1.5 m saturates in the intra frame; the next predicted frame catches up.
    mask = body_mask([183])
    v = np.zeros(NUM_BAPS)
    v[182] = 150_000
    enc, dec = BapEncoder(mode="mpeg4", quant=1), BapDecoder()
    got = [dec.decode(enc.encode_values(v, mask, i * FRAME_US)[0])[0].values[182]
           for i in range(3)]
    assert got == [1860 * 64, 150_016, 150_016]


def test_range_units_cover_the_peak_with_headroom():
    # Quant 8 (SCALE 14): a unit is 60 // 14 = 4 symbols. Peak 7 -> ceil(1.25 * 7) + 1 = 10
    # symbols -> 3 units (3 * 60 // 14 = 12 >= 10); peak 0 -> 1 unit (4 symbols);
    # a peak past the standard's largest range -> 31 units (1860 // 14 = 132).
    assert mpeg4.range_units(np.array([0, 7, 1000]), 8).tolist() == [1, 3, 31]
    for q in (1, 2, 8, 31):
        peak = np.arange(0, 400)
        units = mpeg4.range_units(peak, q)
        reach = units * mpeg4.RANGE_DELTA // mpeg4.SCALE[q]
        need = np.ceil(mpeg4.RANGE_HEADROOM * peak) + 1
        fits = units < mpeg4.DEFAULT_RANGE
        assert np.all(reach[fits] >= need[fits])
        assert np.all(((units[fits] - 1) * mpeg4.RANGE_DELTA // mpeg4.SCALE[q] < need[fits])
                      | (units[fits] == 1))  # the least that covers it


def _payload_flags(payload: bytes, mask: np.ndarray) -> str:
    """The four is_*_new_* flags of an intra plane (after quant, group masks, gender, type)."""
    bits = bits_of(payload)
    pos = 6 + 5
    for members in mpeg4._groups():
        kind = int(bits[pos + 1:pos + 3], 2)
        pos += 3 + (len(members) if kind == 1 else 0)
    return bits[pos + 2:pos + 6]


def test_later_intra_frames_send_predicted_ranges_and_save_bits():
    values = smooth(75, seed=3) * 0.05  # slow: deltas far inside the default range
    mask = body_mask()
    rebuilt, decoded, packets = encode_decode(values, mask, quant=8, intra_period=25)
    assert_array_equal(decoded, rebuilt)
    payloads = [h.payload for h in parse_stream_headers(packets)]
    assert _payload_flags(payloads[0], mask) == "0000"  # nothing seen yet: the defaults
    assert _payload_flags(payloads[25], mask) == "0011"  # predicted max and min sent
    # The decoder holds the ranges the encoder chose from the first second's deltas.
    dec = BapDecoder()
    for p in packets[:26]:
        dec.decode(p.data)
    enc = BapEncoder(mode="mpeg4", quant=8, intra_period=25)
    for i, v in enumerate(values[:26]):
        enc.encode_values(v, mask, i * FRAME_US)
    assert_array_equal(dec._state.pmax, enc._state.pmax)
    assert_array_equal(dec._state.pmin, -enc._state.pmax)
    assert enc._state.pmax.max() < default_range(8)
    _, plain_decoded, plain = encode_decode(values, mask, quant=8, intra_period=25,
                                            mpeg4_ranges=False)
    assert _payload_flags(parse_header(plain[25].data).payload, mask) == "0000"
    assert_array_equal(plain_decoded, decoded)  # same values: no delta reached a range
    inter = slice(26, 50)
    assert (sum(len(p.data) for p in packets[inter])
            < 0.8 * sum(len(p.data) for p in plain[inter]))


def test_a_delta_past_the_sent_range_saturates_and_catches_up():
    # One BAP still for a second (its range shrinks to 4 symbols), then a jump of 40 steps.
    mask = body_mask([4])
    step = int(mpeg4.steps(8)[3])
    values = np.zeros((32, NUM_BAPS))
    values[28:, 3] = 40 * step
    rebuilt, decoded, _ = encode_decode(values, mask, quant=8, intra_period=25)
    assert_array_equal(decoded, rebuilt)
    reach = int(mpeg4.range_units(np.array([0]), 8)[0]) * mpeg4.RANGE_DELTA // 14
    assert decoded[28, 3] == reach * step  # clamped to the range
    assert decoded[31, 3] == min(4 * reach, 40) * step  # the closed loop catches up


def test_ranges_carry_over_a_change_of_quantiser():
    # An intra plane at quant 4 after a period at quant 8: the peaks scale by 14 / 5 (the
    # SCALE entries), and the stream decodes bit-exactly.
    mask = body_mask()
    values = np.rint(smooth(30, seed=5) * 0.05).astype(np.int64)
    state = dstate = None
    for i, v in enumerate(values):
        q = 8 if i < 20 else 4
        state, payload = mpeg4.encode_plane(state, v, mask, q, i in (0, 20))
        dstate, got, _ = mpeg4.decode_plane(dstate, payload, i in (0, 20), q)
        assert_array_equal(got[state.ids], state.prev)
        if i == 19:
            peak = state.peak.copy()
        if i == 20:
            assert _payload_flags(payload, mask) == "0011"
            scaled = -(-peak * mpeg4.SCALE[8] // mpeg4.SCALE[4])
            units = mpeg4.range_units(scaled, 4)
            assert_array_equal(dstate.pmax, units * mpeg4.RANGE_DELTA // mpeg4.SCALE[4])


# --- hostile input ---------------------------------------------------------------------------------

def real_packets(mode: str) -> list[bytes]:
    values = smooth(6, seed=99)
    enc = BapEncoder(mode=mode, quant=6, intra_period=3)
    return [enc.encode_values(v, body_mask(BODY_IDS[:12]), i * FRAME_US)[0].data
            for i, v in enumerate(values)]


@pytest.mark.parametrize("mode", ["mpeg4", "bapcast"])
def test_every_prefix_and_bit_flip_raises_only_bitstream_error(mode):
    assert_only_bitstream_errors(real_packets(mode), header_bytes=8)
