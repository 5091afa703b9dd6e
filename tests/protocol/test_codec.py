"""Known answers for the bapcast BAP codec: quantiser, round trips, loss, masks, corruption, rate."""

from __future__ import annotations

import binascii

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from protocol.bap_table import BAPS, NUM_BAPS
from protocol.codec import (
    MAGIC_SHORT,
    MAGIC_VERSION,
    SCALE,
    BapDecoder,
    BapEncoder,
    dequantise,
    is_short_packet,
    parse_header,
    parse_short_header,
    parse_stream_headers,
    quantise,
    quantiser_step,
    quantiser_steps,
)
from protocol.frames import BapFrame, BapPacket
from shared.errors import BitstreamError
from tests.protocol.streams import refix_crc

FPS = 25
FRAME_US = 1_000_000 // FPS

# A walking body's BAPs: pelvis, legs, feet, arms, shoulders, spine, root.
BODY_IDS = np.array([b.id for b in BAPS if b.group in (1, 2, 3, 4, 5, 6, 7, 8, 9, 19)][:40])


def body_mask(ids: np.ndarray = BODY_IDS) -> np.ndarray:
    mask = np.zeros(NUM_BAPS, dtype=bool)
    mask[np.asarray(ids) - 1] = True
    return mask


def smooth_trajectories(n_frames: int, seed: int, noise: float = 0.0) -> np.ndarray:
    """Random smooth BAP trajectories, shape (n_frames, 296), float BAP units (1e-5 rad / m).

    Three sinusoids per BAP (0.2-2 Hz, up to 0.5 rad in all) and the root walking forwards at
    1.2 m/s, sampled at 25 fps.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / FPS
    amp = rng.uniform(0.0, 1.0, (3, NUM_BAPS)) * np.array([30000.0, 15000.0, 5000.0])[:, None]
    freq = rng.uniform(0.2, 2.0, (3, NUM_BAPS))
    phase = rng.uniform(0.0, 2 * np.pi, (3, NUM_BAPS))
    values = np.einsum("kb,tkb->tb", amp, np.sin(2 * np.pi * freq[None] * t[:, None, None]
                                               + phase[None]))
    values[:, 182] += 120000.0 * t  # BAP 183, tr_frontal: 1.2 m/s
    return values + rng.normal(0.0, noise, values.shape)


def encode_all(encoder: BapEncoder, values: np.ndarray, mask: np.ndarray) -> list[BapPacket]:
    packets = []
    for i, v in enumerate(values):
        out = encoder.encode_values(v, mask, i * FRAME_US)
        assert len(out) == 1
        packets += out
    return packets


# --- quantiser -------------------------------------------------------------------------------

def test_quantiser_step_known_answers():
    assert quantiser_step(1, 1) == 64        # sacroiliac tilt, BQP 64
    assert quantiser_step(4, 2) == 128 * 2   # l_hip flexion, BQP 128
    assert quantiser_step(8, 4) == 256 * 5   # l_hip twisting, BQP 256
    assert quantiser_step(123, 31) == 512 * 127
    assert quantiser_step(200, 7) == 11      # extension BAP, BQP 1
    assert quantiser_step(33, 0) == 1        # quant 0: lossless
    assert len(SCALE) == 32 and SCALE[31] == 127
    steps = quantiser_steps(3)
    assert steps.shape == (NUM_BAPS,)
    assert_array_equal(steps, [b.step * 3 for b in BAPS])


@pytest.mark.parametrize("args", [(0, 1), (297, 1), (1, 32), (1, -1), (1, 1.5), (True, 1)])
def test_quantiser_step_rejects_bad_arguments(args):
    with pytest.raises(ValueError, match="bap_id|quant"):
        quantiser_step(*args)


def test_quantise_dequantise_within_half_step():
    rng = np.random.default_rng(3)
    values = rng.uniform(-3e5, 3e5, NUM_BAPS)
    for quant in (0, 1, 5, 31):
        rebuilt = dequantise(quantise(values, quant), quant)
        assert rebuilt.dtype == np.int32
        steps = quantiser_steps(quant)
        tolerance = np.maximum(steps / 2, 0.5) + 1e-9
        assert np.all(np.abs(rebuilt - values) <= tolerance)


# --- frames and packets ----------------------------------------------------------------------

def test_frame_validates_and_freezes():
    frame = BapFrame(np.arange(NUM_BAPS), np.ones(NUM_BAPS, dtype=bool), 7)
    assert frame.values.dtype == np.int32 and not frame.values.flags.writeable
    assert frame == BapFrame(np.arange(NUM_BAPS, dtype=np.int32), np.ones(NUM_BAPS, bool), 7)
    with pytest.raises(ValueError, match="values"):
        BapFrame(np.zeros(295, dtype=np.int32), np.ones(NUM_BAPS, bool), 0)
    with pytest.raises(ValueError, match="values"):
        BapFrame(np.zeros(NUM_BAPS), np.ones(NUM_BAPS, bool), 0)  # floats: quantise first
    with pytest.raises(ValueError, match="values"):
        BapFrame(np.full(NUM_BAPS, 2**40), np.ones(NUM_BAPS, bool), 0)
    with pytest.raises(ValueError, match="mask"):
        BapFrame(np.zeros(NUM_BAPS, np.int32), np.ones(NUM_BAPS, np.int8), 0)
    with pytest.raises(ValueError, match="pts"):
        BapFrame(np.zeros(NUM_BAPS, np.int32), np.ones(NUM_BAPS, bool), 1.5)
    with pytest.raises(ValueError, match="seq"):
        BapPacket(b"x", 0, 70000, True)
    with pytest.raises(TypeError, match="data"):
        BapPacket("x", 0, 0, True)
    assert bytes(BapPacket(bytearray(b"ab"), 0, 1, False)) == b"ab"


def test_encoder_rejects_bad_arguments():
    with pytest.raises(ValueError, match="quant"):
        BapEncoder(quant=32)
    with pytest.raises(ValueError, match="intra_period"):
        BapEncoder(intra_period=0)
    with pytest.raises(ValueError, match="stream_id"):
        BapEncoder(stream_id=256)
    with pytest.raises(ValueError, match="prediction"):
        BapEncoder(prediction="cubic")
    encoder = BapEncoder()
    with pytest.raises(ValueError, match="values"):
        encoder.encode_values(np.full(NUM_BAPS, np.inf), np.ones(NUM_BAPS, bool), 0)
    with pytest.raises(ValueError, match="mask"):
        encoder.encode_values(np.zeros(NUM_BAPS), np.ones(10, bool), 0)


# --- round trips -----------------------------------------------------------------------------

@pytest.mark.parametrize(("quant", "prediction"), [(1, "adaptive"), (2, "adaptive"),
                                                   (8, "adaptive"), (2, "previous")])
def test_round_trip_within_half_step(quant, prediction, monkeypatch):
    """Without the encoder's rate-distortion choice every value rounds to its nearest index:
    the decoded values lie within half a step of the input."""
    from protocol import codec

    monkeypatch.setattr(codec, "PRED_RDO_LAMBDA", 0.0)
    values = smooth_trajectories(100, seed=quant, noise=50.0)
    mask = body_mask()
    encoder = BapEncoder(quant=quant, intra_period=25, stream_id=3, prediction=prediction)
    decoder = BapDecoder(stream_id=3)
    packets = encode_all(encoder, values, mask)
    assert [p.is_keyframe for p in packets] == [i % 25 == 0 for i in range(100)]
    assert [p.seq for p in packets] == list(range(100))
    steps = quantiser_steps(quant, lever=True)  # the encoder's default step table
    for i, packet in enumerate(packets):
        (frame,) = decoder.decode(packet.data)
        assert frame.pts == i * FRAME_US == packet.pts
        assert_array_equal(frame.mask, mask)
        assert_array_equal(frame.values[~mask], 0)
        assert_allclose(frame.values[mask], values[i, mask], rtol=0,
                        atol=float(steps[mask].max()) / 2)
        err = np.abs(frame.values[mask] - values[i, mask])
        assert np.all(err <= steps[mask] / 2 + 1e-9)
    assert decoder.frames_decoded == 100
    assert decoder.packets_lost == decoder.corrupt_packets == 0
    assert decoder.bytes_received == encoder.bytes_sent == sum(len(p) for p in packets)


def test_rate_distortion_choice_of_residuals():
    """``_rdo_residuals`` keeps to its three candidates (the rounded residual, one step nearer
    zero, zero), is plain rounding without a rate weight, zeroes a residual whose value lies
    barely past half a step once bits weigh enough, and keeps a large one."""
    from protocol.codec import _CTX_PER_CLASS, _NUM_CTX, _Contexts, _rdo_residuals

    rng = np.random.default_rng(4)
    n = 200
    pred = rng.integers(-50, 50, n)
    x = pred + rng.normal(0.0, 2.0, n)
    r = np.rint(x).astype(np.int64) - pred
    bases = [3 * _CTX_PER_CLASS] * n
    signs = [0] * n
    assert_array_equal(_rdo_residuals(x, pred, r, bases, signs, _Contexts(_NUM_CTX), 0.0), r)
    got = _rdo_residuals(x, pred, r, bases, signs, _Contexts(_NUM_CTX), 0.05)
    assert np.all((got == r) | (got == r - np.sign(r)) | (got == 0))
    assert (got == 0).sum() > (r == 0).sum()
    assert np.all(np.abs(x - pred - got) <= 1.0)
    # Worked by hand: a value 0.52 steps past its prediction rounds to a residual of 1 (bins:
    # zero flag, sign, exponent stop: 3 bits at probability 1/2, 0.2304 of squared error);
    # zero costs one bin (1 bit) and 0.2704. With lam = 0.05: 0.2304 + 0.15 > 0.2704 + 0.05,
    # with lam = 0.01 0.2604 < 0.2804. At 0.55 the two tie (0.3525) and rounding is kept.
    for x, lam, want in ((0.52, 0.05, 0), (0.52, 0.01, 1), (0.55, 0.05, 1)):
        one = _rdo_residuals(np.array([x]), np.array([0]), np.array([1]), [0], [0],
                             _Contexts(_NUM_CTX), lam)
        assert one.tolist() == [want], (x, lam)
    far = _rdo_residuals(np.array([3.2]), np.array([0]), np.array([3]), [0], [0],
                         _Contexts(_NUM_CTX), 0.05)
    assert far.tolist() == [3]


def test_rate_distortion_choice_needs_fewer_bits_at_equal_error_on_a_cmu_walk(monkeypatch):
    """On 07_01 (retargeted), the predictive mode's bytes at 5 mm of codec MPJPE (interpolated
    in log-rate over quantisers 2-18) are lower with the residuals' rate-distortion choice
    than with every value rounded (1.2 % here; 3-5 % at the coarse end on the studio's fitted
    07_01 and 02_01), and the decoder rebuilds exactly what the encoder says it sent."""
    from protocol import codec
    from tests.protocol.test_dct import cmu_values, joint_error_mm

    values, mask = cmu_values()

    def rate_at_5mm(lam: float) -> float:
        monkeypatch.setattr(codec, "PRED_RDO_LAMBDA", lam)
        err, rate = [], []
        for quant in (2, 4, 6, 8, 10, 12, 15, 18):
            encoder, decoder = BapEncoder(quant=quant), BapDecoder()
            packets = encode_all(encoder, values, mask)
            frames = [f for p in packets for f in decoder.decode(p.data)]
            got = np.array([f.values for f in frames], dtype=float)
            assert_array_equal(got[-1], encoder.reconstructed)
            err.append(joint_error_mm(got, values))
            rate.append(np.log(sum(len(p.data) for p in packets)))
        order = np.argsort(err)
        return float(np.exp(np.interp(5.0, np.array(err)[order], np.array(rate)[order])))

    with_rdo, plain = rate_at_5mm(codec.PRED_RDO_LAMBDA), rate_at_5mm(0.0)
    assert with_rdo < 0.995 * plain, (with_rdo, plain)


def test_encode_int_frames_matches_encode_values():
    values = smooth_trajectories(30, seed=9)
    mask = body_mask()
    a, b = BapEncoder(quant=3), BapEncoder(quant=3)
    decoder = BapDecoder()
    for i, v in enumerate(values):
        frame = BapFrame(np.rint(v).astype(np.int32), mask, i * FRAME_US)
        (pa,) = a.encode(frame)
        (pb,) = b.encode_values(np.rint(v), mask, i * FRAME_US)
        assert pa == pb
        (out,) = decoder.decode(pa)  # a BapPacket is accepted as well as bytes
        assert_array_equal(out.values, a.reconstructed)
        # Within half a step at intra frames (rounded), a step at inter frames (the residuals'
        # rate-distortion choice).
        assert_allclose(out.values[mask], frame.values[mask], rtol=0,
                        atol=float(quantiser_steps(3, lever=True)[mask].max())
                        * (0.5 if pa.is_keyframe else 1.0))
    assert a.encode(None) == [] and decoder.decode(None) == []


def test_lossless_and_extreme_values():
    rng = np.random.default_rng(5)
    encoder = BapEncoder(quant=0, intra_period=4)
    decoder = BapDecoder()
    full = np.ones(NUM_BAPS, dtype=bool)
    for i in range(8):
        values = rng.integers(-(2**31) + 1, 2**31, NUM_BAPS).astype(np.int32)
        if i == 2:
            values[:] = 2**31 - 1
        (packet,) = encoder.encode(BapFrame(values, full, i))
        (frame,) = decoder.decode(packet)
        assert_array_equal(frame.values, values)
    empty = np.zeros(NUM_BAPS, dtype=bool)
    (packet,) = encoder.encode(BapFrame(np.zeros(NUM_BAPS, np.int32), empty, 8))
    assert packet.is_keyframe
    (frame,) = decoder.decode(packet)
    assert frame.num_masked == 0 and frame.pts == 8


# --- header ----------------------------------------------------------------------------------

def test_header_layout_known_answer():
    mask = body_mask()
    encoder = BapEncoder(quant=2, stream_id=7)
    values = np.zeros(NUM_BAPS)
    intra, inter, steady = (encoder.encode_values(values, mask, pts)[0]
                            for pts in (1000, 41000, 81000))
    assert intra.data[0] == MAGIC_VERSION == 0xB1
    assert intra.data[1] == 0x01 | 0x08 | 0x20  # bapcast, intra, adaptive prediction
    assert intra.data[2] == 7
    assert intra.data[3:5] == b"\x00\x00" and inter.data[3:5] == b"\x00\x01"
    assert intra.data[5:7] == bytes([0xD0, 0x0F])  # zigzag varint of 1000
    assert intra.data[7] == 2 | 0x20  # quantiser 2, lever steps
    assert inter.data[1] == 0x01 | 0x20
    assert inter.data[5:8] == bytes([0x80, 0xF1, 0x04])  # the first step, 40000, zigzag
    assert parse_header(inter.data).pts_field == 40000
    assert int.from_bytes(intra.data[-2:], "big") == binascii.crc_hqx(intra.data[:-2], 0xFFFF)
    header = parse_header(intra.data)
    assert header.is_intra and header.quant == 2 and header.seq == 0 and header.pts_field == 1000
    assert_array_equal(header.mask, mask)
    # The steady inter frame: the short header, MAGIC_SHORT and the sequence number's low
    # byte, its checksum continued over the stream id, the flags byte and the high byte.
    assert steady.data[:2] == bytes([MAGIC_SHORT, 2]) and MAGIC_SHORT == 0xB2
    crc = binascii.crc_hqx(bytes([7, 0x01 | 0x20, 0]), binascii.crc_hqx(steady.data[:-2], 0xFFFF))
    assert int.from_bytes(steady.data[-2:], "big") == crc
    with pytest.raises(BitstreamError, match="short inter packet"):
        parse_header(steady.data)
    short = parse_short_header(steady.data, 7, 0x01 | 0x20, 1)
    assert (short.seq, short.mode, short.adaptive, short.is_intra) == (2, 1, True, False)
    # An inter frame with nothing to code is the bare overhead: 10 bytes with the full header
    # (a change of step, a 3-byte varint), 4 with the short one.
    empty = np.zeros(NUM_BAPS, dtype=bool)
    encoder.encode_values(values, empty, 0)
    (stepped,) = encoder.encode_values(values, empty, 40000)
    before = encoder.header_bytes_sent
    (bare,) = encoder.encode_values(values, empty, 80000)
    assert (len(stepped), len(bare), encoder.header_bytes_sent - before) == (10, 4, 4)


# --- short inter packets --------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["bapcast", "mpeg4"])
def test_short_headers_decode_as_full_ones_four_bytes_fewer(mode):
    values = smooth_trajectories(60, seed=31, noise=10.0)
    mask = body_mask()
    short = encode_stream(BapEncoder(mode=mode, quant=4), values, mask)
    full = encode_stream(BapEncoder(mode=mode, quant=4, short_headers=False), values, mask)
    kinds = [p.data[0] for p in short]
    # Intra frames (0, 25, 50) and the first step after each are full; the rest short.
    assert [k == MAGIC_SHORT for k in kinds] == [i % 25 > 1 for i in range(60)]
    assert [len(a.data) + (4 if a.data[0] == MAGIC_SHORT else 0) for a in short] \
        == [len(b.data) for b in full]
    dec_short, dec_full = BapDecoder(stream_id=0), BapDecoder()
    got = [f for p in short for f in dec_short.decode(p)]
    assert got == [f for p in full for f in dec_full.decode(p)] and len(got) == 60
    assert [h.seq for h in parse_stream_headers(short)] == list(range(60))


def test_short_packets_find_their_sequence_number_across_long_gaps_and_wraps():
    values = smooth_trajectories(700, seed=32)
    mask = body_mask()
    enc = BapEncoder(quant=4, intra_period=1000)
    enc._seq = 0xFF00  # the 16-bit sequence number wraps inside the stream
    packets = encode_stream(enc, values, mask)
    assert all(is_short_packet(p.data) for p in packets[2:])
    for gap in (1, 127, 255, 256, 300, 511):
        dec = BapDecoder()
        for p in packets[:3]:
            dec.decode(p)
        late = packets[3 + gap]
        assert dec.decode(late) == []  # a gap: inter frames wait for an intra frame
        assert dec.packets_lost == gap and not dec.synchronised
        assert dec._last_seq == (0xFF00 + 3 + gap) & 0xFFFF
        assert dec.corrupt_packets == 0
    # In order again after the loss: the numbers keep counting through the wrap.
    assert [h.seq for h in parse_stream_headers(packets)][250:260] == [
        (0xFF00 + i) & 0xFFFF for i in range(250, 260)]


def test_short_packets_late_foreign_unprimed_and_flipped():
    values = smooth_trajectories(8, seed=33)
    mask = body_mask()
    packets = [p.data for p in encode_stream(BapEncoder(quant=4, stream_id=3), values, mask)]
    other = [p.data for p in encode_stream(BapEncoder(quant=4, stream_id=4), values, mask)]
    assert is_short_packet(packets[4]) and is_short_packet(other[4])
    # Before any full-header packet a short one cannot be read: dropped, not an error.
    dec = BapDecoder()
    assert dec.decode(packets[4]) == [] and dec.frames_dropped == 1
    # A late (repeated) one is ignored; one of another stream fails its checksum.
    dec = BapDecoder()
    for p in packets[:5]:
        dec.decode(p)
    assert dec.decode(packets[3]) == [] and dec.packets_late == 1
    with pytest.raises(BitstreamError, match="short packet checksum"):
        dec.decode(other[5])
    assert dec.corrupt_packets == 1
    # Every single-bit flip of a short packet raises or (a flip in the sequence byte that
    # still checks out under another high byte) is taken for a gap: never a wrong frame.
    for bit in range(len(packets[5]) * 8):
        flipped = bytearray(packets[5])
        flipped[bit // 8] ^= 0x80 >> (bit % 8)
        dec = BapDecoder()
        for p in packets[:5]:
            dec.decode(p)
        try:
            assert dec.decode(bytes(flipped)) == []
        except BitstreamError:
            pass
    with pytest.raises(BitstreamError, match="before any full-header"):
        parse_stream_headers(packets[4:])


def test_full_mask_used_when_smaller():
    rng = np.random.default_rng(6)
    mask = rng.random(NUM_BAPS) < 0.5  # scattered: group mask would be longer than 37 bytes
    encoder, decoder = BapEncoder(), BapDecoder()
    (packet,) = encoder.encode_values(np.zeros(NUM_BAPS), mask, 0)
    assert packet.data[1] & 0x10
    (frame,) = decoder.decode(packet)
    assert_array_equal(frame.mask, mask)



def test_mask_presets_are_the_encoders_masks():
    """The presets are the masks the encoder's two sources send: the fit's and the skeleton's
    (retargeted motion capture)."""
    from encoder.fit import fit_mask
    from protocol.bap_table import MASK_PRESETS
    from protocol.codec import mask_preset
    from shared.skeleton import SKELETON_BAP_IDS

    assert MASK_PRESETS[0] == tuple(np.flatnonzero(fit_mask()) + 1)
    assert MASK_PRESETS[1] == SKELETON_BAP_IDS
    assert (mask_preset(fit_mask()), mask_preset(body_mask(SKELETON_BAP_IDS))) == (0, 1)
    assert mask_preset(body_mask()) is None and mask_preset(np.zeros(NUM_BAPS, bool)) is None


@pytest.mark.parametrize("mode", ["bapcast", "bapcast-dct"])
@pytest.mark.parametrize("preset", [0, 1])
def test_a_preset_mask_is_named_not_sent(mode, preset):
    """An intra packet at a preset mask sets bit 7 of its quantiser byte (the full-mask flag
    picks preset 1) and carries no mask bytes: the group mask's bytes fewer than with the
    presets off, the same frames decoded."""
    from protocol.bap_table import MASK_PRESETS
    from protocol.codec import _group_mask_bytes

    mask = body_mask(MASK_PRESETS[preset])
    values = smooth_trajectories(30, seed=12, noise=5.0)
    named = encode_stream(BapEncoder(mode=mode, quant=6), values, mask)
    sent = encode_stream(BapEncoder(mode=mode, quant=6, mask_presets=False), values, mask)
    intra = [i for i, p in enumerate(named) if p.is_keyframe]
    assert intra == [i for i, p in enumerate(sent) if p.is_keyframe] and len(intra) == 2
    saved = len(_group_mask_bytes(mask))
    assert saved >= 10
    for i, (a, b) in enumerate(zip(named, sent, strict=True)):
        assert len(b.data) - len(a.data) == (saved if i in intra else 0)
    for i in intra:
        h = parse_header(named[i].data)
        assert bool(named[i].data[1] & 0x10) == (preset == 1)
        assert_array_equal(h.mask, mask)
        assert not parse_header(sent[i].data).quant & 0x80 and h.quant == 6
    dec_a, dec_b = BapDecoder(), BapDecoder()
    got = [f for p in named for f in dec_a.decode(p)]
    assert got == [f for p in sent for f in dec_b.decode(p)] and len(got) == 30
    assert all(np.array_equal(f.mask, mask) for f in got)


def test_the_preset_bit_is_refused_in_mpeg4():
    """Bit 7 of the quantiser byte names a preset in the own modes only: in an mpeg4 packet
    the quantiser is out of range."""
    enc = BapEncoder(mode="mpeg4", quant=5)
    data = bytearray(enc.encode_values(smooth_trajectories(1, seed=2)[0], body_mask(), 0)[0].data)
    pos = 5 + 1  # the timestamp 0 is one varint byte
    assert data[pos] == 5
    data[pos] |= 0x80
    with pytest.raises(BitstreamError, match="quantiser"):
        parse_header(refix_crc(bytes(data)))


# --- loss, masks, keyframes ------------------------------------------------------------------

def test_gap_drops_until_next_intra_then_exact():
    values = smooth_trajectories(100, seed=11)
    mask = body_mask()
    packets = encode_all(BapEncoder(quant=2, intra_period=25), values, mask)
    ref_decoder = BapDecoder()
    reference = [ref_decoder.decode(p)[0] for p in packets]
    decoder = BapDecoder()
    out = {}
    for i, packet in enumerate(packets):
        if i in (30, 31, 60):
            continue  # lost
        frames = decoder.decode(packet.data)
        if frames:
            out[i] = frames[0]
    assert sorted(out) == list(range(30)) + list(range(50, 60)) + list(range(75, 100))
    for i, frame in out.items():
        assert frame == reference[i]
    assert decoder.packets_lost == 3
    assert decoder.frames_dropped == (49 - 31) + (74 - 60)
    assert decoder.frames_decoded == len(out)


def test_late_and_duplicate_packets_are_ignored():
    values = smooth_trajectories(10, seed=12)
    packets = encode_all(BapEncoder(), values, body_mask())
    decoder = BapDecoder()
    for p in packets[:5]:
        decoder.decode(p)
    assert decoder.decode(packets[4]) == [] and decoder.decode(packets[2]) == []
    assert decoder.packets_late == 2
    (frame,) = decoder.decode(packets[5])
    assert frame.pts == 5 * FRAME_US and decoder.packets_lost == 0


def test_inter_before_first_intra_is_dropped():
    packets = encode_all(BapEncoder(), smooth_trajectories(30, seed=13), body_mask())
    decoder = BapDecoder()
    assert all(decoder.decode(p) == [] for p in packets[3:25])  # joined late
    assert decoder.frames_dropped == 22 and decoder.packets_lost == 0
    (frame,) = decoder.decode(packets[25])
    assert frame.pts == 25 * FRAME_US


def test_sequence_number_wraps():
    values = smooth_trajectories(6, seed=14)
    encoder = BapEncoder()
    encoder._seq = 65534  # start just before the wrap
    packets = encode_all(encoder, values, body_mask())
    assert [p.seq for p in packets] == [65534, 65535, 0, 1, 2, 3]
    decoder = BapDecoder()
    assert all(len(decoder.decode(p)) == 1 for p in packets)
    assert decoder.packets_lost == 0


def test_mask_change_forces_intra():
    values = smooth_trajectories(40, seed=15)
    mask_a = body_mask()
    mask_b = body_mask(BODY_IDS[:30])
    encoder, decoder = BapEncoder(quant=2, intra_period=100), BapDecoder()
    steps = quantiser_steps(2, lever=True)
    for i, v in enumerate(values):
        mask = mask_a if i < 10 or i >= 20 else mask_b
        (packet,) = encoder.encode_values(v, mask, i * FRAME_US)
        assert packet.is_keyframe == (i in (0, 10, 20))
        (frame,) = decoder.decode(packet)
        assert_array_equal(frame.mask, mask)
        assert_array_equal(frame.values, encoder.reconstructed)
        # Intra frames round; inter frames' rate-distortion choice stays within a step.
        bound = 0.5 if packet.is_keyframe else 1.0
        assert np.all(np.abs(frame.values[mask] - v[mask]) <= bound * steps[mask] + 1e-9)


def test_keyframe_on_request():
    values = smooth_trajectories(6, seed=16)
    encoder = BapEncoder(intra_period=100)
    mask = body_mask()
    flags = [encoder.encode_values(values[0], mask, 0)[0].is_keyframe,
             encoder.encode_values(values[1], mask, 1)[0].is_keyframe]
    encoder.request_keyframe()
    flags.append(encoder.encode_values(values[2], mask, 2)[0].is_keyframe)
    flags.append(encoder.encode_values(values[3], mask, 3, keyframe=True)[0].is_keyframe)
    flags.append(encoder.encode_values(values[4], mask, 4)[0].is_keyframe)
    assert flags == [True, False, True, True, False]


def test_stream_id_filter():
    (packet,) = BapEncoder(stream_id=1).encode_values(np.zeros(NUM_BAPS), body_mask(), 0)
    decoder = BapDecoder(stream_id=2)
    with pytest.raises(BitstreamError, match="stream id"):
        decoder.decode(packet)
    assert decoder.corrupt_packets == 1


# --- corruption ------------------------------------------------------------------------------

def test_corrupt_input_raises_only_bitstream_error():
    rng = np.random.default_rng(17)
    values = smooth_trajectories(12, seed=17)
    mask = body_mask(BODY_IDS[:20])
    packets = [p.data for p in encode_all(BapEncoder(quant=2, intra_period=4), values, mask)]
    raised = 0
    cases = 3000
    for k in range(cases):
        base = packets[rng.integers(len(packets))]
        kind = k % 5
        if kind == 0:  # one bit flipped
            data = bytearray(base)
            bit = rng.integers(len(data) * 8)
            data[bit // 8] ^= 1 << (bit % 8)
        elif kind == 1:  # truncated
            data = base[:rng.integers(len(base))]
        elif kind == 2:  # random bytes
            data = rng.bytes(int(rng.integers(0, 64)))
        elif kind == 3:  # payload garbage behind a valid header and checksum
            data = refix_crc(base[:8] + rng.bytes(int(rng.integers(0, 40))) + b"\0\0")
        else:  # flipped bits with the checksum fixed up: the parser itself must hold
            data = bytearray(base)
            for bit in rng.integers(0, len(data) * 8 - 16, size=3):
                data[bit // 8] ^= 1 << (bit % 8)
            data = refix_crc(bytes(data))
        decoder = BapDecoder()
        decoder.decode(packets[0])  # synchronised, so inter packets are decoded too
        try:
            frames = decoder.decode(bytes(data))
        except BitstreamError:
            raised += 1
            assert decoder.corrupt_packets == 1
        else:
            assert all(isinstance(f, BapFrame) for f in frames)
    assert raised > cases * 0.6
    with pytest.raises(BitstreamError):
        BapDecoder().decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(BitstreamError, match="exceeds"):
        BapDecoder().decode(bytes(5000))


def test_decoder_recovers_after_corrupt_packet():
    values = smooth_trajectories(30, seed=18)
    packets = encode_all(BapEncoder(intra_period=10), values, body_mask())
    decoder = BapDecoder()
    for p in packets[:5]:
        decoder.decode(p)
    with pytest.raises(BitstreamError):
        decoder.decode(packets[5].data[:-1] + bytes([packets[5].data[-1] ^ 1]))
    assert [len(decoder.decode(p)) for p in packets[6:12]] == [0, 0, 0, 0, 1, 1]
    assert decoder.corrupt_packets == 1 and decoder.packets_lost == 1


# --- bit rate --------------------------------------------------------------------------------

def test_smooth_walk_costs_far_less_than_raw():
    values = smooth_trajectories(100, seed=19, noise=30.0)
    mask = body_mask()
    assert mask.sum() == 40
    packets = encode_all(BapEncoder(quant=2, intra_period=25), values, mask)
    bits_per_frame = 8 * sum(len(p) for p in packets) / len(packets)
    kbps = bits_per_frame * FPS / 1000
    raw_bits_per_frame = 40 * 32  # 40 int32 values, no header
    assert bits_per_frame < raw_bits_per_frame / 4, kbps
    assert kbps < 8.0, kbps
    previous = encode_all(BapEncoder(quant=2, intra_period=25, prediction="previous"), values,
                          mask)
    assert sum(len(p) for p in packets) < sum(len(p) for p in previous)


# --- lever steps -----------------------------------------------------------------------------

def test_lever_steps_known_answers():
    lever = quantiser_steps(1, lever=True)
    # SCALE[1] * 128 * 250 mm / lever, rounded: hip flexion 279 mm, knee 137, wrist 40 (floor),
    # root translation 1000; a finger BAP keeps its BQP (512).
    assert lever[4 - 1] == (32000 + 139) // 279 == 115
    assert lever[10 - 1] == 234 and lever[42 - 1] == 800 and lever[183 - 1] == 32
    assert lever[123 - 1] == 512
    assert quantiser_steps(8, lever=True)[4 - 1] == (14 * 32000 + 139) // 279
    assert np.all(quantiser_steps(0, lever=True) == 1)
    (p,) = BapEncoder(quant=3, steps="standard").encode_values(np.zeros(NUM_BAPS), body_mask(), 0)
    assert p.data[6] == 3 and not parse_header(p.data).lever  # pts 0: a one-byte varint
    (p,) = BapEncoder(quant=3).encode_values(np.zeros(NUM_BAPS), body_mask(), 0)
    assert p.data[6] == 3 | 0x20 and parse_header(p.data).lever


# --- several frames per packet ---------------------------------------------------------------

def encode_stream(encoder: BapEncoder, values: np.ndarray, mask: np.ndarray, pts=None):
    packets = []
    for i, v in enumerate(values):
        packets += encoder.encode_values(v, mask, i * FRAME_US if pts is None else pts[i])
    return packets + encoder.flush()


def test_frames_per_packet_round_trip_matches_one_frame_packets():
    values = smooth_trajectories(60, seed=21, noise=20.0)
    mask = body_mask()
    one, many = BapEncoder(quant=3), BapEncoder(quant=3, frames_per_packet=8)
    d1, d8 = BapDecoder(), BapDecoder()
    ref = [f for p in encode_stream(one, values, mask) for f in d1.decode(p)]
    packets = encode_stream(many, values, mask)
    # intra every 25 frames: 0-7, 8-15, 16-23, 24 (cut: 25 is intra), 25-32, ..., 50-57, 58-59
    counts = [h.frames for h in parse_stream_headers(packets)]
    assert counts == [8, 8, 8, 1, 8, 8, 8, 1, 8, 2]
    assert [p.is_keyframe for p in packets] == [c in (0, 4, 8) for c in range(10)]
    got = [f for p in packets for f in d8.decode(p)]
    assert got == ref
    assert d8.frames_decoded == 60
    header = parse_header(packets[1].data)
    assert packets[1].data[1] & 0x40 and not packets[1].data[1] & 0x80
    assert header.pts_step is None and header.pts_steps == (0,) * 7  # steady: nothing sent
    assert packets[1].data[6] == 8  # frame count after the one-byte timestamp field
    intra = parse_header(packets[0].data)  # an intra packet sends the step (joiners need it)
    assert intra.pts_step == FRAME_US
    # pts 0 (1 byte), count 8, step: zigzag varint of 40000, then the quantiser
    assert packets[0].data[6:11] == bytes([8, 0x80, 0xF1, 0x04, 3 | 0x20])
    assert sum(map(len, packets)) < sum(map(len, encode_stream(BapEncoder(quant=3), values,
                                                                mask)))
    assert many.header_bytes_sent < one.header_bytes_sent


def test_frames_per_packet_irregular_timing_and_loss():
    values = smooth_trajectories(20, seed=22)
    mask = body_mask()
    pts = np.cumsum([0] + [40000 + (i % 3) * 100 for i in range(19)])
    packets = encode_stream(BapEncoder(quant=2, frames_per_packet=5, intra_period=10), values,
                            mask, pts)
    assert [parse_header(p.data).frames for p in packets] == [5, 5, 5, 5]
    assert packets[0].data[1] & 0x80  # irregular timing: one varint per further frame
    dec = BapDecoder()
    frames = [f for p in packets for f in dec.decode(p)]
    assert [f.pts for f in frames] == pts.tolist()
    lossy = BapDecoder()
    out = [f for k, p in enumerate(packets) if k != 0 for f in lossy.decode(p)]
    assert [f.pts for f in out] == pts[10:].tolist()  # packet 1 dropped until the intra
    assert lossy.frames_dropped == 5


def test_one_decoder_follows_both_modes():
    values = smooth_trajectories(30, seed=23)
    mask = body_mask()
    dec = BapDecoder()
    for mode in ("mpeg4", "bapcast", "mpeg4"):
        enc = BapEncoder(mode=mode, quant=5)
        for i, v in enumerate(values[:10]):
            (p,) = enc.encode_values(v, mask, i * FRAME_US)
            (f,) = dec.decode(p)
            assert_array_equal(f.values, enc.reconstructed)


def test_mode_arguments_and_flags_validated():
    with pytest.raises(ValueError, match="mode"):
        BapEncoder(mode="h264")
    with pytest.raises(ValueError, match="frames_per_packet"):
        BapEncoder(frames_per_packet=0)
    with pytest.raises(ValueError, match="frames_per_packet"):
        BapEncoder(frames_per_packet=65)
    with pytest.raises(ValueError, match="frames_per_packet"):
        BapEncoder(mode="mpeg4", frames_per_packet=2)
    with pytest.raises(ValueError, match="steps"):
        BapEncoder(steps="coarse")
    (p,) = BapEncoder(mode="mpeg4").encode_values(np.zeros(NUM_BAPS), body_mask(), 0)
    for flags, what in ((0x08 | 0x20, "bapcast-only"), (0x01 | 0x80, "irregular"),
                        (0x03, "unknown coding mode")):
        data = bytearray(p.data)
        data[1] = flags
        with pytest.raises(BitstreamError, match=what):
            parse_header(refix_crc(bytes(data)))
    assert BapEncoder(frames_per_packet=2).encode_values(np.zeros(NUM_BAPS), body_mask(), 0) == []
    data = bytearray(refix_crc(b"\xb1\x41\x00\x00\x00\x00\x01" + b"\0\0"))
    with pytest.raises(BitstreamError, match="frame count"):
        parse_header(bytes(data))


# --- rate control ----------------------------------------------------------------------------

def test_rate_controller_known_answers():
    from protocol.ratecontrol import RateController

    with pytest.raises(ValueError, match="target"):
        RateController()
    with pytest.raises(ValueError, match="target_kbps"):
        RateController(target_kbps=-1)
    # Error target: 0.365 mm per SCALE unit; SCALE[7] = 11 -> 4.0 mm, SCALE[8] = 14 -> 5.1 mm.
    assert RateController(target_error_mm=5.0).next_quant(2) == 7
    assert RateController(target_error_mm=5.0, steps="standard").next_quant(2) == 7
    assert RateController(target_error_mm=0.1).next_quant(9) == 1
    # Rate target: measured 2x the target -> step x 2**2 = 56 ~ SCALE[19] = 57, limited to +4.
    rc = RateController(target_kbps=2.0, fps=25)
    for _ in range(25):
        rc.record(160, 1)  # 160 bits a frame at 25 fps: 4 kbit/s
    assert rc.rate_kbps == pytest.approx(4.0)
    assert rc.next_quant(8) == 12
    assert RateController(target_kbps=4.1, fps=25).next_quant(8) == 8  # no packet yet
    rc = RateController(target_kbps=4.1, fps=25)
    rc.record(160 * 25, 25)
    assert rc.next_quant(8) == 8  # within the 5 % dead band
    rc.record(8000, 25)  # the window keeps the last second only
    assert rc.rate_kbps == pytest.approx(8.0)


def test_encoder_holds_target_rate():
    values = smooth_trajectories(300, seed=24, noise=40.0)
    mask = body_mask()
    enc = BapEncoder(quant=2, rate_kbps=4.0)  # quant 2 gives 5.3 kbit/s here
    sizes = [len(p) for i, v in enumerate(values) for p in enc.encode_values(v, mask,
                                                                            i * FRAME_US)]
    late = sum(sizes[150:]) * 8 * FPS / 150 / 1000
    assert 4.0 * 0.85 <= late <= 4.0 * 1.15, late
    assert enc.rate_control.decisions[0] != 2  # moved away from the first quantiser


# --- the bapcast binary arithmetic coder, worked by hand ----------------------------------------

def test_binary_coder_hand_worked_sequence():
    from protocol.codec import _BitDecoder, _BitEncoder, _Contexts

    # Two bypass bins (P(1) = 1/2), 1 then 0, on 32-bit registers low = 0, high = 2**32 - 1.
    # Bin 1: split = 2**32 * 32768 >> 16 = 2**31; a one takes the lower part: high = 2**31 - 1
    #   < 2**31: emit 0, double: low 0, high 2**32 - 1.                         bits: 0
    # Bin 0: the upper part: low = 2**31 >= 2**31: emit 1, low 0, high 2**31 - 1, double:
    #   low 0, high 2**32 - 1.                                                  bits: 01
    # Finish: one pending bit; low = 0 < 2**30: emit 0 and the pending 1.       bits: 0101
    # Padded with zeros to 0101 0000 = 0x50 (trailing zero bytes are dropped: none here).
    enc = _BitEncoder(_Contexts(4))
    enc.bypass(1)
    enc.bypass(0)
    assert enc.finish() == b"\x50"
    # Decoder: value = 0x50000000 < low + split = 2**31: a one; doubled, 0xA0000000 >= 2**31:
    # a zero.
    dec = _BitDecoder(_Contexts(4), b"\x50")
    assert dec.value == 0x50000000
    assert [dec.bypass(), dec.bypass()] == [1, 0]
    # An adaptive context moves P(1) from 1/2 by 1/2 of the distance after its first one
    # (shift 1), then by 1/4 (shift 2): 32768 -> 49152 -> 53248.
    ctx = _Contexts(1)
    ctx.update(0, 1)
    assert ctx.p[0] == 49152
    ctx.update(0, 1)
    assert ctx.p[0] == 53248
