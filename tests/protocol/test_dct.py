"""Known answers for the bapcast-dct coding mode: the transform, the dead zone, bit-exact round
trips on random and real motion, block splitting, inter blocks, loss and hostile input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from protocol import dct
from protocol.bap_table import NUM_BAPS
from protocol.codec import (
    MAX_PACKET_BYTES,
    MODE_DCT,
    BapDecoder,
    BapEncoder,
    parse_header,
    quantiser_steps,
)
from shared.errors import BitstreamError
from tests.protocol.streams import (
    BODY_IDS,
    DATA,
    FRAME_US,
    assert_only_bitstream_errors,
    body_mask,
    refix_crc,
)


@pytest.fixture
def dead_zone(monkeypatch):
    """The encoder's plain dead-zone quantiser (no rate-distortion choice): its blocks are the
    documented formulas' to the last unit."""
    from protocol import codec

    monkeypatch.setattr(codec, "RDO_LAMBDA", 0.0)


def smooth(n_frames: int, seed: int, noise: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None] / 25
    v = 30000 * np.sin(2 * np.pi * rng.uniform(0.2, 2, NUM_BAPS) * t + rng.uniform(0, 6, NUM_BAPS))
    v[:, 182] += 120000.0 * t[:, 0]  # the root walks forwards at 1.2 m/s
    return v + rng.normal(0.0, noise, v.shape)


def code(values: np.ndarray, mask: np.ndarray, pts=None, **kw):
    """(packets, decoded frames, decoder) of a whole stream in mode bapcast-dct."""
    enc, dec = BapEncoder(mode="bapcast-dct", **kw), BapDecoder()
    packets = []
    for i, v in enumerate(values):
        packets += enc.encode_values(v, mask, i * FRAME_US if pts is None else int(pts[i]))
    packets += enc.flush()
    frames = [f for p in packets for f in dec.decode(p.data)]
    return packets, frames, dec, enc


def expected_block(values: np.ndarray, pred: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """What a block rebuilds to, by the documented formulas (not the codec's own path)."""
    n = len(values)
    t = np.arange(n)
    B = np.array([np.sqrt((1 + (k > 0)) / n) * np.cos(np.pi * (2 * t + 1) * k / (2 * n))
                  for k in range(n)])
    c = B @ ((values - pred) / steps)
    q = np.sign(c) * np.floor(np.abs(c) + dct.ROUNDING)
    return np.rint(pred + (B.T @ q) * steps)


# --- the transform -----------------------------------------------------------------------------

def test_basis_is_orthonormal_with_known_rows():
    for n in (1, 2, 5, 25, 64):
        B = dct.basis(n)
        assert_allclose(B @ B.T, np.eye(n), atol=1e-12)
    assert_allclose(dct.basis(2), np.array([[1, 1], [1, -1]]) / np.sqrt(2))
    assert_allclose(dct.basis(4)[0], [0.5] * 4)
    # A constant block is one coefficient: sqrt(n) times the value.
    q = dct.quantise(np.full((25, 1), 700.0), np.zeros(1), np.array([100.0]))
    assert q[0, 0] == 35 and not q[1:].any()  # 7 * sqrt(25)


def test_dead_zone_rounds_up_only_past_point_six():
    steps, pred = np.ones(1), np.zeros(1)
    # n = 1: the coefficient is the value itself.
    got = [int(dct.quantise(np.array([[v]]), pred, steps)[0, 0])
           for v in (0.59, 0.61, -0.59, -0.61, 2.55, 2.65)]
    assert got == [0, 1, 0, -1, 2, 3]


def test_context_classes_follow_the_two_coefficients_before():
    q = np.array([[40], [-3], [1], [0], [0], [0]])
    cls = dct.classes(q, 10)[:, 0].tolist()
    # k=0 intra class; k=1: bit length of 2*40=80 -> 7; k=2: 3+40=43 -> 6; k=3: 1+3=4 -> 3;
    # k=4: 0+1 -> 1; k=5: 0
    assert cls == [10, 7, 6, 3, 1, 0]
    assert [dct.next_class(3, 40), dct.next_class(0, 1), dct.next_class(0, 0)] == [6, 1, 0]
    assert dct.classes(np.array([[1 << 33]]).repeat(3, 0), 10)[2, 0] == dct.MAX_CLASS


# --- round trips --------------------------------------------------------------------------------

@pytest.mark.parametrize("quant", [1, 4, 12, 31])
def test_round_trip_bit_exact_and_within_the_dead_zone(quant, dead_zone):
    values = smooth(60, seed=quant, noise=40.0)
    mask = body_mask()
    packets, frames, _, enc = code(values, mask, quant=quant)
    # One block per intra period: frames 0-24, 25-49, 50-59, each intra.
    assert [parse_header(p.data).frames for p in packets] == [25, 25, 10]
    assert all(p.is_keyframe for p in packets)
    assert all(parse_header(p.data).mode == MODE_DCT for p in packets)
    got = np.array([f.values for f in frames])
    assert [f.pts for f in frames] == [i * FRAME_US for i in range(60)]
    steps = quantiser_steps(quant, lever=True)[mask].astype(float)
    ids = np.flatnonzero(mask)
    for a, b in ((0, 25), (25, 50), (50, 60)):
        want = expected_block(values[a:b, ids], np.zeros(ids.size), steps)
        assert_array_equal(got[a:b, ids], want)
        # Each coefficient is off by at most 0.6 step, so each BAP's RMS error over the block
        # is too (orthonormal), plus the half unit of the final rounding.
        rms = np.sqrt(np.mean((got[a:b, ids] - values[a:b, ids]) ** 2, axis=0))
        assert np.all(rms <= 0.6 * steps + 0.5)
    assert not got[:, ~mask].any()
    assert_array_equal(enc.reconstructed, got[-1])


def test_inter_blocks_predict_from_the_last_frame_before(dead_zone):
    values = smooth(30, seed=5)
    mask = body_mask()
    packets, frames, _, _ = code(values, mask, quant=6, frames_per_packet=5, intra_period=15)
    assert [p.is_keyframe for p in packets] == [True, False, False] * 2
    got = np.array([f.values for f in frames])
    ids = np.flatnonzero(mask)
    steps = quantiser_steps(6, lever=True)[mask].astype(float)
    pred = np.zeros(ids.size)
    for a in range(0, 30, 5):
        if a % 15 == 0:
            pred = np.zeros(ids.size)
        assert_array_equal(got[a:a + 5, ids], expected_block(values[a:a + 5, ids], pred, steps))
        pred = got[a + 4, ids].astype(float)
    # An inter block's first coefficient codes the change from that frame, not the level.
    assert sum(map(len, (p.data for p in packets[1:3]))) < 2 * len(packets[0].data)


def test_round_trip_real_bap_files(dead_zone):
    from protocol.bapfile import read_bap

    for name in ("no.bap", "sit.bap", "pivot.bap"):
        if not (DATA / name).is_file():
            pytest.skip(f"{DATA / name} not found")
        bf = read_bap(DATA / name)
        values = np.array([f.values for f in bf.frames], dtype=float)
        mask = bf.frames[0].mask
        assert all(np.array_equal(f.mask, mask) for f in bf.frames)
        packets, frames, _, _ = code(values, mask, quant=1)
        got = np.array([f.values for f in frames])
        assert len(got) == len(values)
        steps = quantiser_steps(1, lever=True)[mask].astype(float)
        ids = np.flatnonzero(mask)
        for k, p in enumerate(packets):
            a = 25 * k
            b = a + parse_header(p.data).frames
            assert_array_equal(got[a:b, ids],
                               expected_block(values[a:b, ids], np.zeros(ids.size), steps))


def cmu_values():
    from shared.bvh import read_bvh, retarget_to_hanim
    from shared.skeleton import pose_to_baps

    path = DATA / "mocap" / "07_01.bvh"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    motion = retarget_to_hanim(read_bvh(path), fps=25)
    values = np.array([pose_to_baps(r, t)[0] for r, t in zip(motion.local_rotations,
                                                              motion.root_translation)])
    mask = pose_to_baps(motion.local_rotations[0], motion.root_translation[0])[1]
    return values.astype(float), mask


def joint_error_mm(a: np.ndarray, b: np.ndarray) -> float:
    from shared.skeleton import (
        DEFAULT_CENTRES,
        bap_units_to_si,
        baps_to_pose_batch,
        forward_kinematics,
    )

    pos = [forward_kinematics(*baps_to_pose_batch(bap_units_to_si(v)), DEFAULT_CENTRES)[0]
           for v in (a, b)]
    return 1000 * float(np.mean(np.linalg.norm(pos[0] - pos[1], axis=-1)))


def test_cmu_clip_fewer_bits_and_less_error_than_predictive_blocks():
    values, mask = cmu_values()
    packets, frames, _, _ = code(values, mask, quant=8)
    got = np.array([f.values for f in frames], dtype=float)
    pred_enc, pred_dec = BapEncoder(quant=8, frames_per_packet=25), BapDecoder()
    pk = []
    for i, v in enumerate(values):
        pk += pred_enc.encode_values(v, mask, i * FRAME_US)
    pk += pred_enc.flush()
    ref = np.array([f.values for p in pk for f in pred_dec.decode(p)], dtype=float)
    dct_bytes, pred_bytes = sum(len(p.data) for p in packets), sum(len(p.data) for p in pk)
    e_dct, e_pred = joint_error_mm(got, values), joint_error_mm(ref, values)
    # Same quantiser, same packets per second: the block costs about 15 % fewer bytes here
    # and its error is no larger.
    assert dct_bytes < 0.92 * pred_bytes, (dct_bytes, pred_bytes)
    assert e_dct <= e_pred * 1.05, (e_dct, e_pred)


# --- packets ---------------------------------------------------------------------------------

def test_rate_distortion_choice_is_rounding_one_step_nearer_zero_or_zero():
    """The encoder's coefficient choice (``_rdo_quantise``) keeps to its three candidates,
    zeroes more of the small coefficients than the dead zone, and the decoder rebuilds what
    the encoder says it sent."""
    from protocol.codec import _NUM_CTX, RDO_LAMBDA, _Contexts, _rdo_quantise

    assert RDO_LAMBDA > 0  # on by default
    values = smooth(25, seed=3, noise=300.0)
    ids = np.flatnonzero(body_mask())
    steps = quantiser_steps(8, lever=True)[ids].astype(float)
    block = values[:, ids]
    c = dct.basis(25) @ (block / steps)
    q = _rdo_quantise(block, np.zeros(ids.size), steps, _Contexts(_NUM_CTX), RDO_LAMBDA)
    r = np.rint(c)
    assert np.all((q == r) | (q == r - np.sign(r)) | (q == 0))
    dz = dct.quantise(block, np.zeros(ids.size), steps)
    assert (q == 0).sum() > (dz == 0).sum()
    assert_array_equal(_rdo_quantise(block, np.zeros(ids.size), steps, _Contexts(_NUM_CTX),
                                     0.0), r)  # no rate weight: plain rounding
    _, frames, _, enc = code(values, body_mask(), quant=8)
    got = np.array([f.values for f in frames])
    assert_array_equal(enc.reconstructed, got[-1])
    rms = np.sqrt(np.mean((got[:, ids] - block) ** 2, axis=0))
    assert np.all(rms <= 2 * steps + 0.5)


def test_rate_distortion_choice_needs_fewer_bits_at_equal_error_on_a_cmu_walk(monkeypatch):
    """On 07_01 (retargeted), the bit rate at 5 mm of codec MPJPE (interpolated in log-rate
    over quantisers 4-12) is lower with the rate-distortion choice than with the dead zone
    alone (6 % here; 4-5 % on the studio's fitted 07_01 and 02_01)."""
    from protocol import codec

    values, mask = cmu_values()

    def rate_at_5mm(lam: float) -> float:
        monkeypatch.setattr(codec, "RDO_LAMBDA", lam)
        err, rate = [], []
        for quant in (4, 6, 8, 10, 12):
            packets, frames, _, _ = code(values, mask, quant=quant)
            got = np.array([f.values for f in frames], dtype=float)
            err.append(joint_error_mm(got, values))
            rate.append(np.log(sum(len(p.data) for p in packets)))
        order = np.argsort(err)
        return float(np.exp(np.interp(5.0, np.array(err)[order], np.array(rate)[order])))

    with_rdo, plain = rate_at_5mm(0.2), rate_at_5mm(0.0)
    assert with_rdo < 0.99 * plain, (with_rdo, plain)


def test_a_block_too_big_for_a_packet_is_split_into_blocks_that_fit():
    rng = np.random.default_rng(1)
    # White noise over the int32 range: each of 24 frames needs a packet of its own (64
    # frames took 95 s of the suite: every halving codes its frames again).
    values = rng.uniform(-2e9, 2e9, (24, NUM_BAPS))
    mask = np.ones(NUM_BAPS, dtype=bool)
    pts = np.cumsum([0] + [40000 + 7 * (i % 3) for i in range(23)])
    packets, frames, _, _ = code(values, mask, pts=pts, quant=1, frames_per_packet=24,
                                   intra_period=24)
    assert len(packets) > 1 and all(len(p.data) <= MAX_PACKET_BYTES for p in packets)
    assert [p.is_keyframe for p in packets] == [True] + [False] * (len(packets) - 1)
    assert sum(parse_header(p.data).frames for p in packets) == 24
    assert [f.pts for f in frames] == pts.tolist()
    got = np.array([f.values for f in frames], dtype=float)
    steps = quantiser_steps(1, lever=True).astype(float)
    a = 0
    for p in packets:
        b = a + parse_header(p.data).frames
        rms = np.sqrt(np.mean((got[a:b] - values[a:b]) ** 2, axis=0))
        assert np.all(rms <= 0.6 * steps + 0.5)
        a = b


def test_loss_of_an_inter_block_drops_until_the_next_intra():
    values = smooth(30, seed=8)
    packets, _, _, _ = code(values, body_mask(), quant=4, frames_per_packet=5, intra_period=10)
    assert [p.is_keyframe for p in packets] == [True, False] * 3
    dec = BapDecoder()
    got = [len(dec.decode(p.data)) for k, p in enumerate(packets) if k != 1]
    assert got == [5] * 5 and dec.frames_dropped == 0  # the lost block's successor is intra
    dec = BapDecoder()
    got = [len(dec.decode(p.data)) for k, p in enumerate(packets) if k != 2]
    assert got == [5, 5, 0, 5, 5] and dec.frames_dropped == 5  # block 3 follows a lost intra


def test_arguments_and_header_flags_validated():
    with pytest.raises(ValueError, match="quant"):
        BapEncoder(mode="bapcast-dct", quant=0)
    assert BapEncoder(mode="bapcast-dct").frames_per_packet == 25
    assert BapEncoder(mode="bapcast-dct", intra_period=100).frames_per_packet == 64
    assert BapEncoder(mode="bapcast-dct", frames_per_packet=3).frames_per_packet == 3
    packets, _, _, _ = code(smooth(3, seed=2), body_mask(), quant=3)
    data = bytearray(packets[0].data)
    assert data[1] & 0x07 == MODE_DCT and not data[1] & 0x20
    data[1] |= 0x20
    with pytest.raises(BitstreamError, match="adaptive"):
        parse_header(refix_crc(bytes(data)))


def test_trained_contexts_flagged_decodable_and_cheaper_on_a_clip_not_trained_on():
    """Intra packets say whether their contexts start from the trained table (quantiser byte
    bit 6, the default) or flat; both decode bit-exactly to the same kind of values, and on
    07_01 (not among the training clips) the trained start needs fewer bytes at equal
    quantiser, with no more error."""
    from protocol.codec import _NUM_CTX, _P_MAX, _P_MIN, TRAINED_COUNT, trained_contexts

    ctx = trained_contexts()
    assert len(ctx.p) == _NUM_CTX and all(_P_MIN <= p <= _P_MAX for p in ctx.p)
    assert set(ctx.n) == {0, TRAINED_COUNT}  # trained contexts, and the untrained ones
    # The zero flag of a high-frequency coefficient after two zeros is mostly one.
    from protocol.codec import _CTX_PER_CLASS, _CTX_ZERO
    assert ctx.p[0 * _CTX_PER_CLASS + _CTX_ZERO] > 0.9 * 65536
    values, mask = cmu_values()
    got = {}
    for trained in (True, False):
        packets, frames, _, enc = code(values, mask, quant=8, trained_contexts=trained)
        heads = [parse_header(p.data) for p in packets]
        assert all(h.trained == trained for h in heads if h.is_intra)
        for p, h in zip(packets, heads):
            if h.is_intra:
                assert bool(p.data[_quant_pos(p.data)] & 0x40) == trained
        out = np.array([f.values for f in frames], dtype=float)
        assert_array_equal(enc.reconstructed, out[-1])
        got[trained] = (sum(len(p.data) for p in packets), joint_error_mm(out, values))
    assert got[True][0] < 0.98 * got[False][0], got
    assert got[True][1] <= 1.05 * got[False][1], got


def test_the_trained_flag_is_refused_outside_the_block_mode():
    """Bit 6 of the quantiser byte means trained contexts in bapcast-dct only: in the
    predictive mode it makes the quantiser out of range."""
    enc = BapEncoder(quant=3)
    data = bytearray(enc.encode_values(smooth(1, seed=4)[0], body_mask(), 0)[0].data)
    pos = _quant_pos(bytes(data))
    assert data[pos] & 0x1F == 3
    data[pos] |= 0x40
    with pytest.raises(BitstreamError, match="quantiser"):
        parse_header(refix_crc(bytes(data)))


def _quant_pos(data: bytes) -> int:
    """Where the quantiser byte of intra packet ``data`` (of the default encoder) is: before
    its (group) mask, which comes before the payload and the 2-byte checksum; a preset mask
    takes no bytes."""
    from protocol.codec import _group_mask_bytes, mask_preset

    h = parse_header(data)
    mask_bytes = 0 if mask_preset(h.mask) is not None else len(_group_mask_bytes(h.mask))
    return len(data) - 2 - len(h.payload) - mask_bytes - 1


# --- hostile input --------------------------------------------------------------------------------

def test_every_prefix_and_bit_flip_raises_only_bitstream_error():
    packets, _, _, _ = code(smooth(8, seed=99), body_mask(BODY_IDS[:12]), quant=6,
                            frames_per_packet=4, intra_period=8)
    assert len(packets) == 2  # an intra and an inter block
    assert_only_bitstream_errors([p.data for p in packets], header_bytes=12)


def test_every_prefix_and_bit_flip_of_a_preset_mask_packet_raises_only_bitstream_error():
    """An intra packet naming a mask preset (no mask bytes) and the inter one after it."""
    from protocol.bap_table import MASK_PRESETS

    packets, _, _, _ = code(smooth(8, seed=98), body_mask(np.array(MASK_PRESETS[0])),
                            quant=12, frames_per_packet=4, intra_period=8)
    assert len(packets) == 2
    assert packets[0].data[_quant_pos(packets[0].data)] & 0x80  # the preset bit
    assert_only_bitstream_errors([p.data for p in packets], header_bytes=12)


# --- rate control -----------------------------------------------------------------------------

def test_rate_control_holds_a_target_in_the_block_mode():
    values = smooth(400, seed=24, noise=40.0)
    mask = body_mask()
    enc = BapEncoder(mode="bapcast-dct", quant=2, rate_kbps=2.5)
    packets = [p for i, v in enumerate(values) for p in enc.encode_values(v, mask, i * FRAME_US)]
    assert all(parse_header(p.data).frames == 25 for p in packets)
    late = sum(len(p.data) for p in packets[6:]) * 8 / (len(packets[6:]) * 25 / 25) / 1000
    assert 2.5 * 0.85 <= late <= 2.5 * 1.15, late
    enc = BapEncoder(mode="bapcast-dct", quant=2, target_error_mm=5.0)
    for i, v in enumerate(values[:60]):
        enc.encode_values(v, mask, i * FRAME_US)
    # The coarsest with 0.315 mm x SCALE[quant] <= 5 mm: SCALE[8] = 14 (4.4 mm; 17 gives 5.4).
    assert enc.quant == 8
