"""The encoder process answers keyframe requests (rate-limited) and stamps its stream id."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

from encoder.service import EncoderSettings, run_encoder
from protocol.codec import parse_stream_headers
from protocol.keys import bap_key, keyframe_key
from shared.transport import open_session

CLIP = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "07_01.bvh"


@pytest.mark.skipif(not CLIP.exists(), reason="../shared/data/mocap is not present")
def test_keyframe_requests_force_intra_frames_at_most_every_five_frames():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    settings = EncoderSettings(connect=[endpoint], mocap=str(CLIP), max_frames=70, loop=True,
                               stream="kf", intra_period=25, keyframe_min_interval=5,
                               stream_id=9)
    packets = []
    stop = threading.Event()
    with open_session(listen=[endpoint]) as session:
        sub = session.declare_subscriber(
            bap_key("kf"), lambda sample: packets.append(bytes(sample.payload)))
        worker = threading.Thread(target=run_encoder, args=(settings, stop), daemon=True)
        worker.start()

        def wait_for(n):
            deadline = time.monotonic() + 20
            while len(packets) < n and time.monotonic() < deadline:
                time.sleep(0.005)

        wait_for(8)
        asked = [len(packets)]
        session.put(keyframe_key("kf"), b"k")
        wait_for(asked[0] + 2)  # one request answered at once...
        asked.append(len(packets))
        for _ in range(3):  # ...a burst of requests right after it: one more intra, 5 later
            session.put(keyframe_key("kf"), b"k")
        worker.join(timeout=30)
        deadline = time.monotonic() + 3
        while len(packets) < 70 and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    stop.set()
    headers = parse_stream_headers(packets)  # short inter packets read in their context
    assert len(headers) == 70 and [h.seq for h in headers] == list(range(70))
    assert {h.stream_id for h in headers} == {9}
    intra = [h.seq for h in headers if h.is_intra]
    # 0: the first frame; f1: the first request; f2: the burst's one intra frame, held back to
    # five frames after f1; then periodic again, 25 frames from the last intra, until the
    # clip loops at 66 (its first frame is intra).
    assert intra[0] == 0 and 66 in intra
    f1, f2 = intra[1], intra[2]
    assert asked[0] <= f1 <= asked[0] + 3, intra
    assert 5 <= f2 - f1 <= 8, intra
    assert intra[3:] == [*range(f2 + 25, 66, 25), 66], intra
