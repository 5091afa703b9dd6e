"""`bapcast encode --mocap FILE`: a BVH clip sent as BAPs over a real Zenoh session."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from encoder.service import EncoderSettings, MocapPipeline, run_encoder
from protocol.codec import BapDecoder, dequantise, quantise, quantiser_steps
from protocol.keys import bap_key
from shared.transport import open_session

CLIP = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "07_01.bvh"
needs_clip = pytest.mark.skipif(not CLIP.exists(), reason="../shared/data/mocap is not present")


@needs_clip
def test_mocap_pipeline_gives_the_clips_baps():
    from shared.bvh import read_bvh, retarget_to_hanim
    from shared.skeleton import pose_to_baps

    pipe = MocapPipeline(str(CLIP), 25.0)
    motion = retarget_to_hanim(read_bvh(CLIP), fps=25.0)
    assert len(pipe) == len(motion.local_rotations)
    v, mask = pose_to_baps(motion.local_rotations[7], motion.root_translation[7])
    (index, values, m), = pipe.process(7, None)
    assert index == 7 and np.array_equal(values, v) and np.array_equal(m, mask)
    assert pipe.bdp().joint_names[0] == "HumanoidRoot"


def _receive(stream: str, want: int, **settings_kw) -> list[bytes]:
    """The packets of a 30-frame run of the mocap encoder (``settings_kw``) over a real Zenoh
    session: the test listens, the encoder connects, so the subscriber exists before anything
    is sent; waits up to 5 s after the encoder ends for ``want`` packets (the last in flight)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    settings = EncoderSettings(connect=[endpoint], mocap=str(CLIP), max_frames=30, loop=False,
                               stream=stream, **settings_kw)
    got: list[bytes] = []
    stop = threading.Event()
    with open_session(listen=[endpoint]) as session:
        sub = session.declare_subscriber(bap_key(stream),
                                         lambda sample: got.append(bytes(sample.payload)))
        worker = threading.Thread(target=run_encoder, args=(settings, stop), daemon=True)
        worker.start()
        worker.join(timeout=30)
        deadline = time.monotonic() + 5.0
        while len(got) < want and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    stop.set()
    return got


@needs_clip
def test_encode_mocap_sends_the_clip_over_zenoh():
    got = _receive("mocaptest", 25, quant=2)
    assert got, "no packets arrived"
    dec = BapDecoder()
    frames = [f for data in got for f in dec.decode(data)]
    assert frames
    pipe = MocapPipeline(str(CLIP), 25.0)
    last = frames[-1]
    k = round(last.pts * 25.0 / 1e6)
    mask = pipe.mask
    # The decoded values equal the clip's BAPs up to the quantiser (closed-loop coding).
    # The encoder codes with the own mode's lever steps (its default).
    expected = dequantise(quantise(pipe.values[k], 2, lever=True), 2, lever=True)
    assert np.array_equal(last.mask, mask)
    err = np.abs(last.values[mask].astype(int) - expected[mask])
    assert np.all(err <= quantiser_steps(2, lever=True)[mask])


@needs_clip
def test_encode_mocap_in_the_block_mode_sends_every_frame_over_zenoh():
    got = _receive("mocapdct", 2, quant=4, mode="bapcast-dct")
    # One block per second: frames 0-24, then the 5 the encoder flushes at its end.
    assert len(got) == 2
    dec = BapDecoder()
    frames = [f for data in got for f in dec.decode(data)]
    assert [round(f.pts * 25.0 / 1e6) for f in frames] == list(range(30))
    pipe = MocapPipeline(str(CLIP), 25.0)
    mask = pipe.mask
    steps = quantiser_steps(4, lever=True)[mask]
    for a, b in ((0, 25), (25, 30)):
        sent = np.array([pipe.values[k][mask] for k in range(a, b)])
        err = np.array([f.values[mask] for f in frames[a:b]]) - sent
        assert np.all(np.sqrt(np.mean(err ** 2, axis=0)) <= 0.6 * steps + 0.5)
