"""The decoder service takes the BDPs the encoder puts: the first, and a later one that
changed (the texture refined), over a real Zenoh session."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
import urllib.request

import cv2
import numpy as np

from decoder.service import DecoderSettings, run_decoder
from protocol.bdp import Bdp
from protocol.keys import bdp_key
from shared.skeleton import DEFAULT_CENTRES, JOINT_NAMES
from shared.transport import open_session


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _stats(url: str) -> dict:
    with urllib.request.urlopen(url + "stats", timeout=5) as r:
        return json.loads(r.read())


def test_the_decoder_takes_a_changed_bdp_the_encoder_puts(caplog):
    endpoint = _endpoint()
    s = DecoderSettings(listen=[endpoint], http="127.0.0.1:0", stream="bdpupdate")
    stop = threading.Event()
    urls: list[str] = []
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(run_decoder(s, stop,
                                                                       on_ready=urls.append)),
                              daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while not urls and time.monotonic() < deadline:
            time.sleep(0.05)
        assert urls, "the decoder never came up"
        url = urls[0] if urls[0].endswith("/") else urls[0] + "/"
        _ok, jpg = cv2.imencode(".jpg", np.full((32, 32), 180, np.uint8))
        plain = Bdp(JOINT_NAMES, DEFAULT_CENTRES, name="first")
        textured = Bdp(JOINT_NAMES, DEFAULT_CENTRES, name="refined", texture=jpg.tobytes())
        with open_session(connect=[endpoint]) as session:
            for bdp, want in ((plain, False), (textured, True)):
                deadline = time.monotonic() + 30
                seen = None
                while time.monotonic() < deadline:
                    session.put(bdp_key(s.stream), bdp.to_bytes())
                    seen = _stats(url)
                    if seen["bdp_received"] and seen["bdp_texture"] is want:
                        break
                    time.sleep(0.2)
                assert seen is not None and seen["bdp_received"] and seen["bdp_texture"] is want
            # A malformed sample is skipped (the decoder says so); it keeps the body it has.
            caplog.set_level(logging.WARNING, logger="decoder.service")
            deadline = time.monotonic() + 30
            while "bad BDP sample ignored" not in caplog.text and time.monotonic() < deadline:
                session.put(bdp_key(s.stream), b"BDP\x01garbage")
                time.sleep(0.1)
            assert "bad BDP sample ignored" in caplog.text
            assert _stats(url)["bdp_texture"] is True
    finally:
        stop.set()
        thread.join(20)
    assert not thread.is_alive() and "frames_decoded" in result
