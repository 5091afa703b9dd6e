"""End to end: the encoder and the decoder as real OS processes over Zenoh on loopback."""

import os
import signal
import socket
import subprocess
import sys
import time

import cv2
import httpx
import numpy as np
import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


@pytest.fixture
def processes(tmp_path):
    zport, hport = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    py = [sys.executable, "-m", "shared.cli"]
    enc = subprocess.Popen(py + ["encode", "--listen", endpoint, "--frames", "24", "--cache-dir",
                                 str(tmp_path / "cache"), "--window", "6"], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    dec = subprocess.Popen(py + ["decode", "--connect", endpoint, "--http",
                                 f"127.0.0.1:{hport}"], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    yield f"http://127.0.0.1:{hport}", enc, dec
    for p in (enc, dec):
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in (enc, dec):
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _get(url):
    try:
        return httpx.get(url, timeout=2.0)
    except httpx.HTTPError:
        return None


def test_encoder_and_decoder_processes(processes):
    url, enc, dec = processes

    def frame():
        r = _get(url + "/frame.jpg")
        return r.content if r is not None and r.status_code == 200 else None

    first = _wait(frame, 240, "a decoded frame")
    img = cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480, 640, 3)
    assert img.std() > 5  # not uniform
    _wait(lambda: (f := frame()) is not None and f != first, 30, "a new frame")
    stats = _wait(lambda: (r := _get(url + "/stats")) is not None and
                  (s := r.json())["frames_decoded"] >= 5 and s["bitrate_kbps"] > 0 and s, 60,
                  "stats with decoded frames and a bitrate")
    assert stats["bdp_received"] is True and stats["packets_corrupt"] == 0
    assert stats["bdp_texture"] is True  # the subject's appearance, taken by the encoder
    page = _get(url + "/")
    assert page.status_code == 200 and "video.mjpg" in page.text
    # Ctrl-C stops both processes cleanly: exit code 0 and no traceback.
    for p in (enc, dec):
        p.send_signal(signal.SIGINT)
    for p in (enc, dec):
        out, _ = p.communicate(timeout=20)
        assert p.returncode == 0, out.decode(errors="replace")[-2000:]
        assert b"Traceback" not in out
