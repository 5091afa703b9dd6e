"""Loss handling in-process: gaps, concealment, late joins, encoder restarts, loss injection."""

from __future__ import annotations

import time

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from decoder.service import Concealment, KeyframeRequester, LossAwareDecoder, Playout, Pose
from protocol.codec import BapDecoder, BapEncoder
from shared.errors import BitstreamError, TransportError
from shared.transport import LossInjector, open_session

MASK = np.zeros(296, bool)
MASK[[0, 1, 2, 3, 9, 180, 181, 182]] = True


def _stream(n: int, *, stream_id: int = 7, intra_period: int = 10, phase: float = 0.0):
    """n packets of a smooth synthetic motion and the lossless decode of each."""
    enc = BapEncoder(quant=2, intra_period=intra_period, stream_id=stream_id)
    ref = BapDecoder()
    t = np.arange(n)[:, None]
    values = np.where(MASK, 30000 * np.sin(0.1 * t + phase + np.arange(296)), 0.0)
    packets = [enc.encode_values(values[i], MASK, i * 40000)[0] for i in range(n)]
    decoded = [ref.decode(p.data)[0].values for p in packets]
    return [p.data for p in packets], decoded, [p.is_keyframe for p in packets]


def test_a_gap_is_counted_concealed_and_resynchronised_at_the_next_intra_frame():
    packets, lossless, intra = _stream(30)
    assert intra[0] and intra[10] and intra[20] and not any(intra[11:20])
    dec = LossAwareDecoder()
    poses = {}
    for i, data in enumerate(packets):
        if i in (4, 5):
            continue
        poses[i] = dec.push(data)
    assert dec.packets_lost == 2 and dec.decoder.packets_lost == 2
    for i in range(4):
        assert not poses[i].concealed
        assert_array_equal(poses[i].values, lossless[i])
    for i in range(6, 10):  # inter frames after the gap: concealed, not decoded
        assert poses[i].concealed
        assert poses[i].pts == i * 40000
    assert dec.frames_concealed == 4
    for i in range(10, 30):  # the intra frame gives the lossless decode back, exactly
        assert not poses[i].concealed
        assert_array_equal(poses[i].values, lossless[i])
    assert dec.synchronised and dec.restarts == 0


def test_extrapolation_beats_holding_on_smooth_motion():
    packets, lossless, _ = _stream(30)
    err = {}
    for mode in Concealment.MODES:
        dec = LossAwareDecoder(conceal=mode)
        out = [dec.push(d) for i, d in enumerate(packets) if i != 13]
        concealed = [(p.seq, p.values) for p in out if p.concealed]
        assert [s for s, _ in concealed] == [14, 15, 16, 17, 18, 19]
        err[mode] = np.mean([np.abs(v - lossless[s]).max() for s, v in concealed])
    assert err["extrapolate"] < 0.6 * err["hold"]


def test_concealment_known_answers():
    c = Concealment("extrapolate", damping=0.5)
    with pytest.raises(ValueError, match="no decoded frame"):
        c.conceal(1)
    v0 = np.zeros(296)
    v1 = v0.copy()
    v1[0], v1[1] = 100.0, 200000.0  # BAP 1 jumps by more than max_step: held, not continued
    c.decoded(v0, 0, 0)
    c.decoded(v1, 1, 40000)
    values, pts = c.conceal(3)  # two frames on: 100 * (0.5 + 0.25)
    assert values[0] == 175 and values[1] == 200000 and pts == 120000
    h = Concealment("hold")
    h.decoded(v0, 0, 0)
    h.decoded(v1, 1, 40000)
    assert_array_equal(h.conceal(5)[0], np.rint(v1))
    with pytest.raises(ValueError, match="conceal"):
        Concealment("freeze")


def test_a_decoder_joining_mid_stream_shows_the_right_pose_at_the_next_intra_frame():
    packets, lossless, _ = _stream(25)
    dec = LossAwareDecoder()
    out = [dec.push(d) for d in packets[13:]]
    assert out[:7] == [None] * 7  # inter frames before any intra frame: nothing to show
    assert out[7] is not None and out[7].seq == 20 and not out[7].concealed
    assert_array_equal(out[7].values, lossless[20])
    for k in range(8, 12):
        assert_array_equal(out[k].values, lossless[13 + k])


def test_an_encoder_restart_is_recognised_by_its_stream_id_and_followed():
    old, _, _ = _stream(40, stream_id=1)
    new, new_lossless, _ = _stream(15, stream_id=2, phase=1.0)
    dec = LossAwareDecoder()
    for data in old:
        dec.push(data)
    assert dec.stream_id == 1 and not dec.restarted
    out = [dec.push(d) for d in new]
    assert dec.restarts == 1 and dec.restarted and dec.stream_id == 2
    assert dec.packets_lost == 0  # sequence numbers start again: not a gap
    for k in range(15):
        assert not out[k].concealed
        assert_array_equal(out[k].values, new_lossless[k])


def test_a_restarted_encoder_whose_first_packets_are_lost_is_followed_at_its_intra_frame():
    old, _, _ = _stream(40, stream_id=1)
    new, new_lossless, _ = _stream(15, stream_id=2, phase=1.0)
    dec = LossAwareDecoder()
    for data in old:
        dec.push(data)
    # Its short inter packets fail their checksum under the old stream's context (they
    # leave the stream id out): counted corrupt, and the old stream is followed no more.
    for d in new[3:10]:
        with pytest.raises(BitstreamError, match="short packet checksum"):
            dec.push(d)
    assert dec.packets_corrupt == 7 and not dec.synchronised  # keyframe requests go out
    out = [dec.push(d) for d in new[10:]]
    assert_array_equal(out[0].values, new_lossless[10])
    assert dec.restarts == 1


def test_a_corrupt_packet_raises_is_counted_and_decoding_recovers():
    packets, lossless, _ = _stream(22)
    dec = LossAwareDecoder()
    for data in packets[:5]:
        dec.push(data)
    bad = bytearray(packets[5])
    bad[len(bad) // 2] ^= 0x55
    with pytest.raises(BitstreamError):
        dec.push(bytes(bad))
    assert dec.packets_corrupt == 1
    out = [dec.push(d) for d in packets[6:]]
    assert out[0].concealed  # the gap the corrupt packet left
    assert_array_equal(out[4].values, lossless[10])


def test_keyframe_requests_at_once_on_a_new_loss_then_rate_limited():
    r = KeyframeRequester(interval=0.25)
    assert not r.due(0.0, True, 0)
    assert r.due(1.0, False, 1)  # a loss: at once
    assert not r.due(1.1, False, 1)
    assert r.due(1.15, False, 3)  # another loss: at once
    assert not r.due(1.3, False, 3)
    assert r.due(1.41, False, 3)  # still out of sync after the interval
    assert not r.due(1.5, True, 3)
    assert r.requests == 3


def test_loss_injector_rates_bursts_and_seeds():
    inj = LossInjector(0.1, 1, seed=3)
    drops = np.array([inj.drop() for _ in range(20000)])
    assert abs(drops.mean() - 0.1) < 0.01 and inj.dropped == drops.sum()
    again = LossInjector(0.1, 1, seed=3)
    assert_array_equal(drops, [again.drop() for _ in range(20000)])
    burst = LossInjector(0.1, 4, seed=1)
    d = np.array([burst.drop() for _ in range(40000)])
    assert abs(d.mean() - 0.1) < 0.015
    edges = np.flatnonzero(np.diff(np.r_[0, d.astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    assert np.all(runs % 4 == 0)
    assert not any(LossInjector(0.0).drop() for _ in range(100))
    with pytest.raises(ValueError, match="rate"):
        LossInjector(1.0)
    with pytest.raises(ValueError, match="burst"):
        LossInjector(0.1, 0)


def test_an_unreachable_endpoint_is_retried_then_one_clear_line():
    t0 = time.monotonic()
    with pytest.raises(TransportError) as info:
        open_session(connect=["tcp/127.0.0.1:9"], retries=2, retry_delay=0.1,
                     connect_timeout_ms=300)
    took = time.monotonic() - t0
    msg = str(info.value)
    assert "\n" not in msg and ".rs:" not in msg
    assert msg.startswith("cannot reach Zenoh endpoint tcp/127.0.0.1:9 after 2 attempts")
    assert took >= 0.1
    with pytest.raises(ValueError, match="endpoint"):
        open_session(connect=["127.0.0.1:7447"])


def test_every_frame_of_a_several_frame_packet_is_a_pose_played_at_its_pace():
    t = np.arange(50)[:, None]
    values = np.where(MASK, 30000 * np.sin(0.1 * t + np.arange(296)), 0.0)
    for mode in ("bapcast", "bapcast-dct"):
        enc = BapEncoder(quant=2, mode=mode, frames_per_packet=25)
        packets = [p for i in range(50) for p in enc.encode_values(values[i], MASK, i * 40000)]
        assert len(packets) == 2
        dec = LossAwareDecoder()
        poses = dec.push_all(packets[0].data)
        assert [p.pts for p in poses] == [i * 40000 for i in range(25)]
        assert not any(p.concealed for p in poses) and dec.frames_decoded == 25
        assert dec.push(packets[1].data).pts == 49 * 40000  # push: the newest only
        play = Playout()
        play.add(poses, capture_time=100.0, now=10.0)
        assert play.wait(10.0) == 0.0
        first = play.take(10.0)
        assert first[0].pts == 0 and first[1] == pytest.approx(100.0 - 24 * 0.04)
        assert play.take(10.039) is None and play.wait(10.02) == pytest.approx(0.02)
        second = play.take(10.041)
        assert second[0].pts == 40000 and second[1] == pytest.approx(100.0 - 23 * 0.04)
        late = play.take(10.0 + 10 * 0.04 + 0.001)  # frames 2..9 skipped, 10 shown
        assert late[0].pts == 10 * 40000 and play.dropped == 8
        play.add(poses[:3], capture_time=None, now=11.0)  # replaces frames 11..24
        assert play.dropped == 8 + 14
        assert play.take(11.0) == (poses[0], None)
        assert play.take(12.0)[0].pts == 2 * 40000 and play.dropped == 23
        assert play.take(12.0) is None and play.wait(12.0) is None


def test_playout_bounds_a_hostile_pts_step():
    pose = Pose(np.zeros(296, np.int32), 0, False, 0)
    far = Pose(np.zeros(296, np.int32), 10**12, False, 0)
    play = Playout()
    play.add([pose, far], None, now=0.0)
    play.take(0.0)
    assert play.wait(0.0) == Playout.MAX_OFFSET_S
