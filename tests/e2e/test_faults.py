"""Faults with real processes on loopback: packet loss (random and in bursts), and killing and
restarting the encoder, the decoder and the router mid-stream while the others carry on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import cv2
import numpy as np

from tests.e2e.procs import (
    CLIP,
    REPO,
    free_port,
    http_get,
    needs_clip,
    stats,
    wait_for,
)


def _st(url):
    return stats(url) or {}


@needs_clip
def test_loss_and_restarts_of_encoder_decoder_and_router(procs):
    zport = free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    router = ["router", "--listen", ep]
    encode = ["encode", "--connect", ep, "--mocap", str(CLIP), "--stream", "faults"]
    url = f"http://127.0.0.1:{free_port()}"

    def decode(http_url):
        return ["decode", "--connect", ep, "--stream", "faults", "--http",
                http_url.removeprefix("http://"), "--drop-rate", "0.1", "--drop-burst", "2",
                "--drop-seed", "5"]

    r1 = procs.start("router1", *router)
    e1 = procs.start("encoder1", *encode, "--stream-id", "1")
    d1 = procs.start("decoder1", *decode(url))

    # 10 % loss in bursts of two: gaps counted, concealed, intra frames asked for; no stall.
    st = wait_for(lambda: (s := _st(url)).get("packets_received", 0) >= 150 and s, 60,
                  "150 packets at the decoder")
    assert st["stream_id"] == 1 and st["bdp_received"] and st["packets_corrupt"] == 0
    assert 0.04 <= st["loss_ratio"] <= 0.2, st
    assert st["frames_concealed"] > 0 and st["keyframe_requests"] > 0
    img = cv2.imdecode(np.frombuffer(http_get(url + "/frame.jpg"), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480, 640, 3) and img.std() > 5
    published = st["frames_published"]
    wait_for(lambda: _st(url).get("frames_published", 0) >= published + 20, 20,
             "frames to keep coming under loss")

    # The encoder dies and a new one starts (new stream id): the decoder follows it.
    e1.kill()
    e1.wait()
    wait_for(lambda: (_st(url).get("last_packet_age_s") or 0) > 1.0, 10, "the stream to stop")
    decoded = _st(url)["frames_decoded"]
    procs.start("encoder2", *encode, "--stream-id", "2")
    st = wait_for(lambda: (s := _st(url)).get("stream_id") == 2
                  and s["frames_decoded"] >= decoded + 25 and s["bdp_received"] and s, 30,
                  "the decoder to follow the restarted encoder")
    assert st["stream_restarts"] == 1

    # The decoder dies; a new one joins mid-stream: BDP by query, a pose at the next intra.
    d1.kill()
    d1.wait()
    url2 = f"http://127.0.0.1:{free_port()}"
    d2 = procs.start("decoder2", *decode(url2))
    st = wait_for(lambda: (s := _st(url2)).get("frames_decoded", 0) >= 10
                  and s["bdp_received"] and s, 60, "the restarted decoder's frames")
    assert st["stream_id"] == 2 and st["stream_restarts"] == 0

    # The router dies and comes back on the same endpoint: encoder and decoder reconnect.
    r1.kill()
    r1.wait()
    wait_for(lambda: (_st(url2).get("last_packet_age_s") or 0) > 1.0, 10,
             "the stream to stop with the router")
    decoded = _st(url2)["frames_decoded"]
    r2 = procs.start("router2", *router)
    st = wait_for(lambda: (s := _st(url2)).get("frames_decoded", 0) >= decoded + 25 and s, 40,
                  "frames through the restarted router")
    assert st["stream_restarts"] == 0 and st["packets_corrupt"] == 0

    # Everything that is left stops cleanly.
    for p in (d2, r2):
        assert procs.stop(p, signal.SIGTERM if p is r2 else signal.SIGINT) == 0
        assert "Traceback" not in procs.log(p)
    for name, p in procs.procs:
        if name == "encoder2":
            assert procs.stop(p) == 0
            assert "Traceback" not in procs.log(p)


def test_an_unreachable_endpoint_exits_non_zero_with_one_line():
    port = free_port()  # nothing listens there
    r = subprocess.run([sys.executable, "-m", "shared.cli", "-q", "decode", "--connect",
                        f"tcp/127.0.0.1:{port}", "--connect-retries", "2", "--http",
                        f"127.0.0.1:{free_port()}"], capture_output=True, text=True,
                       timeout=60, cwd=REPO, env=dict(os.environ, PYOPENGL_PLATFORM="osmesa"),
                       check=False)
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"bapcast decode: error: cannot reach Zenoh endpoint "
                           f"tcp/127.0.0.1:{port} after 2 attempts over "), line
    assert line.endswith(" s (is the encoder or router running and reachable there?)"), line
