"""The encoder process on the studio: every fitted frame is sent, the smoother's last ones too."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from encoder.service import EncoderSettings, MotionPipeline, prepare_source, run_encoder
from encoder.smoothing import SMOOTH_LAG
from protocol.codec import BapDecoder, parse_stream_headers
from protocol.keys import bap_key
from shared.cli import default_cache_dir
from shared.transport import open_session


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _receive(settings: EncoderSettings, n: int, summary: dict | None = None) -> list[bytes]:
    got: list[bytes] = []
    summary = {} if summary is None else summary
    with open_session(listen=settings.connect) as session:
        sub = session.declare_subscriber(bap_key(settings.stream),
                                         lambda sample: got.append(bytes(sample.payload)))
        worker = threading.Thread(target=lambda: summary.update(
            run_encoder(settings, threading.Event())), daemon=True)
        worker.start()
        worker.join(timeout=120)
        deadline = time.monotonic() + 5.0
        while len(got) < n and time.monotonic() < deadline:  # the last packets in flight
            time.sleep(0.02)
        sub.undeclare()
    assert not worker.is_alive()
    return got


def _settings(**kw) -> EncoderSettings:
    return EncoderSettings(connect=[_endpoint()], frames=16, window=6, quant=0, fps=100.0,
                           cache_dir=default_cache_dir(), **kw)


@pytest.mark.parametrize("refine_process", [False, True])
def test_the_encoder_sends_every_frame_the_smoother_held_at_the_end(refine_process):
    """A 16-frame studio clip played once: all 16 frames arrive, the SMOOTH_LAG the smoother
    still held when the clip ended included, with the values the pipeline gives (smoothed);
    the same with the silhouettes' refinement on a worker process (the last frame's
    refinement pending at the end too)."""
    settings = _settings(loop=False, stream=f"smooth-once-{int(refine_process)}",
                         refine_process=refine_process)
    summary: dict = {}
    got = _receive(settings, 16, summary)
    # The summary counts the packets and the BDP (with its texture) apart.
    assert summary["frames"] == 16 and summary["bdp_bytes"] > 1000
    assert summary["bytes"] == sum(len(p) for p in got) + summary["bdp_bytes"]
    assert 0 < summary["packet_kbit_per_s"] < summary["kbit_per_s"]
    dec = BapDecoder()
    frames = [f for p in got for f in dec.decode(p)]
    assert [f.pts for f in frames] == [round(k * 1e4) for k in range(16)]
    images, rig, kp, parts, start, plates = prepare_source(settings)
    assert plates is not None and plates.shape == images.shape[1:]  # the studio's empty set
    pipe = MotionPipeline(rig, kp, parts, fps=settings.fps, window=6, start_frames=start,
                          background=plates)
    want = []
    for i in range(len(images)):
        want += pipe.process(i, images[i])
    assert [i for i, _v, _m in want] == list(range(16 - SMOOTH_LAG))
    want += pipe.flush()
    for f, (_i, v, m) in zip(frames, want, strict=True):
        assert np.array_equal(f.mask, m)
        np.testing.assert_array_equal(f.values[m], np.rint(v[m]).astype(np.int32))


def test_a_loop_restart_is_intra_and_max_frames_is_exact():
    """Played twice, 20 frames: the restart's first frame (seq 16, emitted late by the
    smoother) is intra, and no frame beyond the 20th is sent."""
    got = _receive(_settings(loop=True, max_frames=20, stream="smooth-loop"), 20)
    headers = parse_stream_headers(got)
    assert [h.seq for h in headers] == list(range(20))
    assert [h.seq for h in headers if h.is_intra] == [0, 16]


def test_the_texture_is_on_by_default_and_off_by_flag_or_config():
    """``encode`` sends the subject's texture unless ``--no-texture`` (or ``texture = false``
    in the ``[encoder]`` table, which the flag overrides only towards off)."""
    from shared.cli import _encoder_settings, _parser

    parse = _parser().parse_args
    assert _encoder_settings(parse(["encode"]), {}).texture is True
    assert _encoder_settings(parse(["encode", "--no-texture"]), {}).texture is False
    assert _encoder_settings(parse(["encode"]), {"texture": False}).texture is False


def test_the_refinement_runs_inline_unless_asked_onto_a_worker_process():
    from shared.cli import _encoder_settings, _parser

    parse = _parser().parse_args
    assert _encoder_settings(parse(["encode"]), {}).refine_process is False
    assert _encoder_settings(parse(["encode", "--refine-process"]), {}).refine_process is True
    assert _encoder_settings(parse(["encode"]), {"refine_process": True}).refine_process is True
