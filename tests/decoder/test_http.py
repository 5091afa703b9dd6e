"""The decoder's frame hub, statistics and HTTP service (a real uvicorn server on loopback)."""

from __future__ import annotations

import asyncio
import errno
import io
import socket
import threading
import time
from collections.abc import Iterator
from typing import Self

import cv2
import httpx
import numpy as np
import pytest
from numpy.testing import assert_allclose

from decoder.http import (
    BOUNDARY,
    HttpServer,
    HttpSettings,
    PortInUseError,
    create_app,
    serve,
)
from decoder.hub import FrameHub, Stats
from shared.errors import TransportError

TIMEOUT = 5.0  # seconds: every wait in these tests has a deadline


def make_jpeg(value: int, shape: tuple[int, int] = (48, 64)) -> bytes:
    """A small synthetic JPEG: a grey ramp offset by ``value``, so each frame differs."""
    ramp = np.add.outer(np.arange(shape[0]), np.arange(shape[1])).astype(np.int64)
    image = ((ramp + value * 17) % 256).astype(np.uint8)
    image = np.dstack([image, np.roll(image, value, axis=1), 255 - image])
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    return buf.tobytes()


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Publisher:
    """Publishes a synthetic JPEG every ``period`` seconds from a thread, as the decoder does."""

    def __init__(self, hub: FrameHub, period: float = 0.01) -> None:
        self.hub = hub
        self.period = period
        self.stop_event = threading.Event()
        self.frames = [make_jpeg(i) for i in range(8)]
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        i = 0
        while not self.stop_event.is_set():
            self.hub.publish(
                self.frames[i % len(self.frames)],
                frame_index=i,
                pts_us=i * 40_000,
                capture_time=time.time(),
            )
            i += 1
            self.stop_event.wait(self.period)

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop_event.set()
        self.thread.join(TIMEOUT)


def read_parts(chunks: Iterator[bytes], count: int) -> list[tuple[dict[str, str], bytes]]:
    """Parse ``count`` multipart parts (headers, body) from an MJPEG body's chunk iterator.

    Assumes parts start at a chunk boundary (the server sends one part per chunk).
    """
    buffer = b""
    parts: list[tuple[dict[str, str], bytes]] = []
    delimiter = f"--{BOUNDARY}\r\n".encode()
    while len(parts) < count:
        head_end = buffer.find(b"\r\n\r\n")
        if buffer.startswith(delimiter) and head_end >= 0:
            lines = buffer[len(delimiter) : head_end].decode("ascii").split("\r\n")
            headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines)}
            length = int(headers["content-length"])
            body_end = head_end + 4 + length
            if len(buffer) >= body_end + 2:
                assert buffer[body_end : body_end + 2] == b"\r\n"
                parts.append((headers, buffer[head_end + 4 : body_end]))
                buffer = buffer[body_end + 2 :]
                continue
        elif len(buffer) >= len(delimiter):
            assert buffer.startswith(delimiter), buffer[:40]
        buffer += next(chunks)
    return parts


def wait_until(predicate, timeout: float = TIMEOUT, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


@pytest.fixture
def hub() -> FrameHub:
    return FrameHub(stats=Stats(stream="bapcast/test/bap"))


@pytest.fixture
def server(hub: FrameHub) -> Iterator[HttpServer]:
    settings = HttpSettings(port=0, max_clients=2, title="bapcast <test>")
    http_server = HttpServer(create_app(hub, settings), settings)
    http_server.start()
    try:
        yield http_server
    finally:
        http_server.stop()


@pytest.fixture
def client(server: HttpServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=TIMEOUT) as http_client:
        yield http_client


# -- FrameHub ------------------------------------------------------------------------------------


def test_hub_latest_and_sequence() -> None:
    hub = FrameHub()
    assert hub.latest() is None
    assert hub.seq == 0
    a, b = make_jpeg(1), make_jpeg(2)
    first = hub.publish(a, frame_index=10, pts_us=400_000, capture_time=None)
    second = hub.publish(b, frame_index=11, pts_us=440_000, capture_time=123.5)
    assert (first.seq, second.seq) == (1, 2)
    latest = hub.latest()
    assert latest is second
    assert latest.jpeg == b
    assert (latest.frame_index, latest.pts_us, latest.capture_time) == (11, 440_000, 123.5)
    assert hub.stats.snapshot()["frames_published"] == 2


def test_hub_wait_next_wakes_on_publish_from_thread() -> None:
    hub = FrameHub()
    jpeg = make_jpeg(3)

    async def main() -> tuple[object, float]:
        loop = asyncio.get_running_loop()
        ticks = 0

        async def ticker() -> None:  # proves the loop is not blocked while waiting
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.005)

        tick_task = asyncio.create_task(ticker())
        timer = threading.Timer(
            0.1, hub.publish, args=(jpeg,), kwargs={"frame_index": 0, "pts_us": 0}
        )
        started = loop.time()
        timer.start()
        try:
            frame = await hub.wait_next(0, timeout=TIMEOUT)
        finally:
            timer.join(TIMEOUT)
            tick_task.cancel()
        assert ticks >= 5
        return frame, loop.time() - started

    frame, elapsed = asyncio.run(main())
    assert frame is not None and frame.jpeg == jpeg and frame.seq == 1
    assert elapsed < 2.0


def test_hub_wait_next_returns_at_once_when_newer_and_times_out_otherwise() -> None:
    hub = FrameHub()
    hub.publish(make_jpeg(0), frame_index=0, pts_us=0)

    async def main() -> tuple[object, object, float]:
        immediate = await hub.wait_next(0, timeout=0)
        started = time.monotonic()
        timed_out = await hub.wait_next(1, timeout=0.05)
        return immediate, timed_out, time.monotonic() - started

    immediate, timed_out, elapsed = asyncio.run(main())
    assert immediate is not None and immediate.seq == 1
    assert timed_out is None
    assert 0.04 <= elapsed < 1.0
    assert not hub._waiters  # unregistered after the timeout


def test_hub_close_wakes_waiters() -> None:
    hub = FrameHub()

    async def main() -> object:
        threading.Timer(0.05, hub.close).start()
        return await hub.wait_next(0, timeout=TIMEOUT)

    assert asyncio.run(main()) is None
    assert hub.closed
    assert hub.publish(make_jpeg(0), frame_index=0, pts_us=0) is None  # dropped after close


def test_hub_wait_next_blocking() -> None:
    hub = FrameHub()
    timer = threading.Timer(
        0.05, hub.publish, args=(make_jpeg(4),), kwargs={"frame_index": 4, "pts_us": 0}
    )
    timer.start()
    frame = hub.wait_next_blocking(0, timeout=TIMEOUT)
    timer.join(TIMEOUT)
    assert frame is not None and frame.frame_index == 4
    assert hub.wait_next_blocking(frame.seq, timeout=0.01) is None


def test_hub_many_async_waiters_one_loop() -> None:
    hub = FrameHub()

    async def main() -> list[object]:
        waiters = [asyncio.create_task(hub.wait_next(0, timeout=TIMEOUT)) for _ in range(20)]
        await asyncio.sleep(0.01)
        threading.Thread(
            target=hub.publish, args=(make_jpeg(5),), kwargs={"frame_index": 5, "pts_us": 0}
        ).start()
        return await asyncio.gather(*waiters)

    frames = asyncio.run(main())
    assert all(f is not None and f.frame_index == 5 for f in frames)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"jpeg": b"not a jpeg"}, "jpeg"),
        ({"frame_index": -1}, "frame_index"),
        ({"frame_index": 1.5}, "frame_index"),
        ({"pts_us": "0"}, "pts_us"),
        ({"capture_time": float("nan")}, "capture_time"),
    ],
)
def test_hub_publish_validates(kwargs: dict, name: str) -> None:
    args = {"jpeg": make_jpeg(0), "frame_index": 0, "pts_us": 0, "capture_time": None, **kwargs}
    jpeg = args.pop("jpeg")
    with pytest.raises(ValueError, match=name):
        FrameHub().publish(jpeg, **args)


def test_hub_wait_next_validates() -> None:
    hub = FrameHub()
    with pytest.raises(ValueError, match="timeout"):
        asyncio.run(hub.wait_next(0, timeout=-1))
    with pytest.raises(ValueError, match="after_seq"):
        asyncio.run(hub.wait_next(-1, timeout=0))


# -- Stats ---------------------------------------------------------------------------------------


def test_stats_windowed_rates_known_answer() -> None:
    clock, wall = FakeClock(1000.0), FakeClock(5000.0)
    stats = Stats(stream="s", window_s=2.0, clock=clock, wall_clock=wall)
    # 4 s of a 25 frame/s stream: one 50-byte packet and one frame every 40 ms, rendered
    # 30 ms after capture for even frames and 50 ms for odd ones.
    for i in range(100):
        clock.t = 1000.0 + (i + 1) * 0.04
        wall.t = 5000.0 + (i + 1) * 0.04
        stats.record_packet(50)
        stats.record_decoded()
        stats.record_frame(capture_time=wall.t - (0.030 if i % 2 == 0 else 0.050))
    stats.record_lost(3)
    stats.record_corrupt()
    snap = stats.snapshot()
    assert snap["packets_received"] == 100
    assert snap["bytes_received"] == 5000
    assert snap["frames_decoded"] == 100
    assert snap["frames_published"] == 100
    assert snap["packets_lost"] == 3
    assert snap["packets_corrupt"] == 1
    assert_allclose(snap["loss_ratio"], 3 / 103)
    # The 2 s window [2.0, 4.0] holds 51 packets (both ends): 51 * 50 * 8 bit / 2 s.
    assert_allclose(snap["bitrate_kbps"], 51 * 50 * 8 / 1000 / 2.0, rtol=1e-9)
    assert_allclose(snap["fps"], 51 / 2.0, rtol=1e-9)
    assert snap["latency_samples"] == 51
    assert_allclose(snap["latency_mean_ms"], (26 * 50 + 25 * 30) / 51, atol=1e-6)
    assert_allclose(snap["latency_p95_ms"], 50.0, atol=1e-6)
    assert snap["stream"] == "s"
    # Nothing for longer than the window: the rates fall to zero, the counters stay.
    clock.t += 10.0
    snap = stats.snapshot()
    assert snap["bitrate_kbps"] == 0.0
    assert snap["fps"] == 0.0
    assert snap["latency_mean_ms"] is None and snap["latency_p95_ms"] is None
    assert snap["packets_received"] == 100
    assert_allclose(snap["last_packet_age_s"], 10.0)


def test_stats_short_uptime_uses_elapsed_time() -> None:
    clock = FakeClock(0.0)
    stats = Stats(window_s=2.0, clock=clock)
    clock.t = 0.5
    stats.record_packet(1000)
    snap = stats.snapshot()
    assert_allclose(snap["bitrate_kbps"], 1000 * 8 / 1000 / 0.5)


def test_stats_flags_and_validation() -> None:
    stats = Stats()
    assert not stats.connected and not stats.bdp_received
    stats.set_connected(True)
    stats.set_bdp_received()
    stats.set_stream("bapcast/alice/bap")
    snap = stats.snapshot()
    assert snap["connected"] and snap["bdp_received"] and snap["stream"] == "bapcast/alice/bap"
    assert snap["bdp_texture"] is False
    stats.set_bdp_received(True, texture=True)
    assert stats.snapshot()["bdp_texture"] is True
    stats.set_bdp_received(False, texture=True)  # no BDP, so no texture either
    assert stats.snapshot()["bdp_received"] is False and stats.snapshot()["bdp_texture"] is False
    with pytest.raises(ValueError, match="window_s"):
        Stats(window_s=0)
    with pytest.raises(ValueError, match="nbytes"):
        stats.record_packet(-1)
    with pytest.raises(ValueError, match="count"):
        stats.record_lost(-2)
    with pytest.raises(TypeError, match="stats"):
        FrameHub(stats=object())
    with pytest.raises(TypeError, match="stream"):
        Stats(stream=1)
    with pytest.raises(TypeError, match="jpeg"):
        FrameHub().publish("text", frame_index=0, pts_us=0)


# -- settings and app ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"port": 70000}, "port"),
        ({"port": -1}, "port"),
        ({"host": ""}, "host"),
        ({"title": " "}, "title"),
        ({"max_clients": 0}, "max_clients"),
        ({"shutdown_timeout_s": -1.0}, "shutdown_timeout_s"),
    ],
)
def test_settings_validate(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        HttpSettings(**kwargs)


def test_create_app_validates() -> None:
    with pytest.raises(TypeError, match="hub"):
        create_app(object(), HttpSettings())
    with pytest.raises(TypeError, match="settings"):
        create_app(FrameHub(), object())


def test_docs_and_viewer(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    assert {"/", "/video.mjpg", "/frame.jpg", "/recording.mp4", "/view", "/stats",
            "/health"} <= set(spec["paths"])
    assert spec["info"]["title"] == "bapcast <test>"
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "<title>bapcast &lt;test&gt;</title>" in page.text  # title escaped
    assert 'video.src = withToken("video.mjpg")' in page.text
    assert 'fetch(withToken("stats")' in page.text
    # nothing downloaded from elsewhere: no absolute URLs in the page
    assert "http://" not in page.text and "https://" not in page.text and "//cdn" not in page.text


# -- a real server -------------------------------------------------------------------------------


def test_health(client: httpx.Client) -> None:
    response = client.get("/health")
    assert response.status_code == 200
    assert response.json() == {"status": "ok"}


def test_frame_503_before_first_frame(client: httpx.Client) -> None:
    response = client.get("/frame.jpg")
    assert response.status_code == 503
    assert response.json() == {"detail": "no frame decoded yet"}
    assert "no-store" in response.headers["cache-control"]


def test_frame_returns_latest(hub: FrameHub, client: httpx.Client) -> None:
    frames = [make_jpeg(i) for i in range(5)]

    def produce() -> None:
        for i, jpeg in enumerate(frames):
            hub.publish(jpeg, frame_index=100 + i, pts_us=i * 40_000, capture_time=time.time())

    producer = threading.Thread(target=produce)
    producer.start()
    producer.join(TIMEOUT)
    response = client.get("/frame.jpg")
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/jpeg"
    assert "no-store" in response.headers["cache-control"]
    assert response.content == frames[-1]
    assert response.headers["x-frame-index"] == "104"
    image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (48, 64, 3)


def test_mjpeg_stream_parts(hub: FrameHub, server: HttpServer) -> None:
    with (
        Publisher(hub) as publisher,
        httpx.Client(base_url=server.url, timeout=TIMEOUT) as c,
        c.stream("GET", "/video.mjpg") as response,
    ):
        assert response.status_code == 200
        assert response.headers["content-type"] == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
        assert "no-store" in response.headers["cache-control"]
        parts = read_parts(response.iter_bytes(), 4)
    indices = []
    for headers, body in parts:
        assert headers["content-type"] == "image/jpeg"
        assert int(headers["content-length"]) == len(body)
        assert body in publisher.frames
        indices.append(int(headers["x-frame-index"]))
        image = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (48, 64, 3)
    assert indices == sorted(indices) and len(set(indices)) == len(indices)  # new frames only


def test_mjpeg_max_clients(hub: FrameHub, server: HttpServer) -> None:
    hub.publish(make_jpeg(0), frame_index=0, pts_us=0)
    with httpx.Client(base_url=server.url, timeout=TIMEOUT) as c:
        with c.stream("GET", "/video.mjpg") as first, c.stream("GET", "/video.mjpg") as second:
            assert first.status_code == second.status_code == 200
            assert c.get("/stats").json()["mjpeg_clients"] == 2
            refused = c.get("/video.mjpg")
            assert refused.status_code == 503
            assert "max 2" in refused.json()["detail"]
        # Both streams closed: the slots come back once the server sees the disconnects.
        assert wait_until(lambda: c.get("/stats").json()["mjpeg_clients"] == 0)
        with c.stream("GET", "/video.mjpg") as again:
            assert again.status_code == 200
            assert len(read_parts(again.iter_bytes(), 1)) == 1


def test_stats_endpoint(hub: FrameHub, client: httpx.Client) -> None:
    stats = hub.stats
    stats.set_connected(True)
    stats.set_bdp_received()

    def decode() -> None:  # what the decoder thread does per packet
        for i in range(20):
            stats.record_packet(40)
            stats.record_decoded()
            hub.publish(
                make_jpeg(i), frame_index=i, pts_us=i * 40_000, capture_time=time.time() - 0.02
            )
        stats.record_lost(2)
        stats.record_corrupt()

    worker = threading.Thread(target=decode)
    worker.start()
    worker.join(TIMEOUT)
    response = client.get("/stats")
    assert response.status_code == 200
    snap = response.json()
    assert snap["packets_received"] == 20
    assert snap["bytes_received"] == 800
    assert snap["frames_decoded"] == 20
    assert snap["frames_published"] == 20
    assert snap["packets_lost"] == 2
    assert snap["packets_corrupt"] == 1
    assert snap["bitrate_kbps"] > 0
    assert snap["fps"] > 0
    assert (
        snap["latency_mean_ms"] >= 19.0 and snap["latency_p95_ms"] >= snap["latency_mean_ms"] - 1e-9
    )
    assert snap["connected"] is True and snap["bdp_received"] is True
    assert snap["stream"] == "bapcast/test/bap"
    assert snap["mjpeg_clients"] == 0


def test_stop_with_mjpeg_client_connected(hub: FrameHub) -> None:
    settings = HttpSettings(port=0)
    server = HttpServer(create_app(hub, settings), settings)
    server.start()
    got_part = threading.Event()
    client_done = threading.Event()
    errors: list[BaseException] = []

    def watch() -> None:
        try:
            with httpx.stream("GET", f"{server.url}/video.mjpg", timeout=TIMEOUT) as response:
                chunks = response.iter_bytes()
                read_parts(chunks, 1)
                got_part.set()
                for _ in chunks:
                    pass  # until the server ends the stream
        except httpx.HTTPError as exc:
            errors.append(exc)
        finally:
            client_done.set()

    watcher = threading.Thread(target=watch, daemon=True)
    with Publisher(hub, period=0.02):
        watcher.start()
        assert got_part.wait(TIMEOUT)
        started = time.monotonic()
        server.stop()
        elapsed = time.monotonic() - started
    assert elapsed < 3.0
    assert not server.running
    assert client_done.wait(TIMEOUT)
    watcher.join(TIMEOUT)
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{server.port}/health", timeout=1.0)


def test_stop_with_idle_mjpeg_client(hub: FrameHub) -> None:
    """A client waiting for a first frame that never comes does not hold the server up either."""
    settings = HttpSettings(port=0)
    server = HttpServer(create_app(hub, settings), settings)
    server.start()
    with (
        httpx.Client(base_url=server.url, timeout=TIMEOUT) as c,
        c.stream("GET", "/video.mjpg") as response,
    ):
        assert response.status_code == 200
        started = time.monotonic()
        server.stop()
        assert time.monotonic() - started < 3.0


def test_port_in_use() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        settings = HttpSettings(port=port)
        server = HttpServer(create_app(FrameHub(), settings), settings)
        with pytest.raises(PortInUseError, match=f"port {port} in use") as info:
            server.start()
    assert isinstance(info.value, OSError) and isinstance(info.value, TransportError)
    assert info.value.errno == errno.EADDRINUSE
    assert not server.running


def test_serve_until_stop_event(hub: FrameHub) -> None:
    with socket.socket() as probe:  # a free port for serve(), which has no way to report one
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    settings = HttpSettings(port=port)
    stop_event = threading.Event()
    runner = threading.Thread(
        target=serve, args=(create_app(hub, settings), settings), kwargs={"stop_event": stop_event}
    )
    runner.start()

    def healthy() -> bool:
        try:
            return httpx.get(f"http://127.0.0.1:{port}/health", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        assert wait_until(healthy)
    finally:
        stop_event.set()
        runner.join(TIMEOUT)
    assert not runner.is_alive()


# -- issue 7: token, recording, views, limits ----------------------------------------------------

TOKEN = "s3cret-token"


@pytest.fixture
def views():
    from decoder.view import ViewSelector, default_rig

    return ViewSelector(default_rig(640, 480), 640, 480)


@pytest.fixture
def guarded(hub: FrameHub, views) -> Iterator[HttpServer]:
    settings = HttpSettings(port=0, token=TOKEN, max_body_bytes=256)
    http_server = HttpServer(create_app(hub, settings, views), settings)
    http_server.start()
    try:
        yield http_server
    finally:
        http_server.stop()


def test_token_required_everywhere_but_health(hub: FrameHub, guarded: HttpServer) -> None:
    hub.publish(make_jpeg(1), frame_index=1, pts_us=0, capture_time=1234.5)
    with httpx.Client(base_url=guarded.url, timeout=TIMEOUT) as c:
        assert c.get("/health").json() == {"status": "ok"}
        for path in ("/", "/stats", "/frame.jpg", "/view", "/openapi.json", "/docs",
                     "/recording.mp4?seconds=1", "/video.mjpg"):
            refused = c.get(path)
            assert refused.status_code == 401, path
            assert refused.headers["www-authenticate"].startswith("Bearer")
        assert c.get("/stats", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
        assert c.get("/stats", params={"token": "wrong-token"}).status_code == 401
        ok = c.get("/frame.jpg", headers={"Authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 200 and ok.content == make_jpeg(1)
        assert ok.headers["x-capture-time"] == "1234.500000"
        assert c.get("/stats", params={"token": TOKEN}).json()["frames_published"] == 1
        page = c.get("/", params={"token": TOKEN})
        assert page.status_code == 200 and "withToken" in page.text
        docs = c.get("/docs", params={"token": TOKEN})
        assert docs.status_code == 200 and f"openapi.json?token={TOKEN}" in docs.text
        spec = c.get("/openapi.json", params={"token": TOKEN}).json()
        assert "/recording.mp4" in spec["paths"]


def test_body_size_limit(guarded: HttpServer) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=guarded.url, timeout=TIMEOUT, headers=auth) as c:
        big = c.post("/view", content=b"{" + b" " * 300 + b"}",
                     headers={"Content-Type": "application/json"})
        assert big.status_code == 413
        chunked = c.post("/view", content=iter([b'{"name": ', b" " * 300, b'"left"}']),
                         headers={"Content-Type": "application/json"})
        assert chunked.status_code == 413
        small = c.post("/view", content=iter([b'{"name": ', b'"left"}']),
                       headers={"Content-Type": "application/json"})
        assert small.status_code == 200 and small.json()["current"]["name"] == "left"


def test_view_routes(hub: FrameHub, views, guarded: HttpServer) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=guarded.url, timeout=TIMEOUT, headers=auth) as c:
        got = c.get("/view").json()
        assert [v["name"] for v in got["views"]] == ["left", "centre", "right", "orbit"]
        assert got["current"]["name"] == "centre"
        r = c.post("/view", json={"name": "orbit", "azimuth_deg": 90, "elevation_deg": 20,
                                  "distance_m": 5})
        assert r.status_code == 200
        assert views.current.name == "orbit" and views.current.azimuth_deg == 90.0
        assert_allclose(views.camera().centre, [5 * np.cos(np.radians(20)), 0.9
                                                + 5 * np.sin(np.radians(20)), 0], atol=1e-9)
        assert c.get("/stats").json()["view"] == "orbit"
        for bad in ({"name": "top"}, {"name": "orbit", "elevation_deg": 95},
                    {"name": "left", "zoom": 2}, {"azimuth_deg": 3}):
            refused = c.post("/view", json=bad)
            assert refused.status_code == 422, bad
        assert views.current.name == "orbit"  # unchanged by the refused requests


def test_view_404_without_selector(client: httpx.Client) -> None:
    assert client.get("/view").status_code == 404


def test_recording_mp4_known_frames() -> None:
    import av

    clock = FakeClock(100.0)
    hub = FrameHub(record_seconds=4.0, clock=clock)
    settings = HttpSettings(port=0)
    levels = []
    for i in range(150):  # 6 s at 25 frames/s of flat grey frames, level i
        clock.t = 100.0 + i * 0.04
        level = (i * 7) % 200 + 20
        levels.append(level)
        _, buf = cv2.imencode(".jpg", np.full((96, 128, 3), level, np.uint8))
        hub.publish(buf.tobytes(), frame_index=i, pts_us=i * 40_000)
    info = hub.recording_info()
    assert info["frames"] == 101  # 4 s at 25 frames/s, both ends
    assert_allclose(info["span_s"], 4.0, atol=1e-6)
    with HttpServer(create_app(hub, settings), settings) as server, \
            httpx.Client(base_url=server.url, timeout=TIMEOUT * 4) as c:
        r = c.get("/recording.mp4", params={"seconds": 2})
        assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"
        assert r.headers["x-frames"] == "51"  # frames within 2 s of the clock, both ends
        with av.open(io.BytesIO(r.content)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name == "h264"
            assert (stream.width, stream.height) == (128, 96)
            frames = [f.to_ndarray(format="gray") for f in container.decode(video=0)]
            assert_allclose(float(stream.duration * stream.time_base), 2.04, atol=0.05)
        assert len(frames) == 51
        assert_allclose([f.mean() for f in frames], levels[-51:], atol=3.0)
        too_long = c.get("/recording.mp4", params={"seconds": 5})
        assert too_long.status_code == 422 and "at most 4" in too_long.json()["detail"]
        assert c.get("/recording.mp4", params={"seconds": 0}).status_code == 422


def test_recording_503_when_empty(client: httpx.Client) -> None:
    r = client.get("/recording.mp4", params={"seconds": 1})
    assert r.status_code == 503 and r.json() == {"detail": "nothing recorded yet"}


def test_hub_ring_is_bounded_by_bytes_and_time() -> None:
    clock = FakeClock(0.0)
    jpeg = make_jpeg(0)
    hub = FrameHub(record_seconds=10.0, record_bytes=10 * len(jpeg), clock=clock)
    for i in range(50):
        clock.t = i * 0.04
        hub.publish(jpeg, frame_index=i, pts_us=0)
    info = hub.recording_info()
    assert info["frames"] == 10 and info["bytes"] == 10 * len(jpeg)  # the byte budget
    assert [f.frame_index for f in hub.recent(100)] == list(range(40, 50))
    clock.t = 100.0
    hub.publish(jpeg, frame_index=50, pts_us=0)
    assert [f.frame_index for f in hub.recent(5)] == [50]  # the old ones aged out
    off = FrameHub(record_seconds=0)
    off.publish(jpeg, frame_index=0, pts_us=0)
    assert off.recording_info()["frames"] == 0
    with pytest.raises(ValueError, match="record_seconds"):
        FrameHub(record_seconds=-1)
    with pytest.raises(ValueError, match="seconds"):
        hub.recent(0)


def test_slow_viewer_gets_latest_not_backlog(hub: FrameHub, server: HttpServer) -> None:
    """A viewer that stops reading gets newer frames when it resumes, not a queue of old ones."""
    big = [make_jpeg(i, shape=(240, 320)) for i in range(4)]
    with socket.create_connection(("127.0.0.1", server.port), timeout=TIMEOUT) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.sendall(b"GET /video.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")
        hub.publish(big[0], frame_index=0, pts_us=0)
        assert wait_until(lambda: hub.stats.snapshot()["frames_published"] == 1)
        for i in range(1, 400):  # the viewer reads nothing meanwhile
            hub.publish(big[i % 4], frame_index=i, pts_us=0)
        hub.publish(make_jpeg(99), frame_index=1000, pts_us=0)
        data = b""
        deadline = time.monotonic() + TIMEOUT
        while b"X-Frame-Index: 1000" not in data and time.monotonic() < deadline:
            data += sock.recv(65536)
    indices = [int(line.split(b":")[1]) for line in data.split(b"\r\n")
               if line.startswith(b"X-Frame-Index")]
    assert indices[-1] == 1000
    assert len(indices) < 20  # of 401 frames published: the rest were dropped, not queued


def test_settings_validate_issue7() -> None:
    with pytest.raises(ValueError, match="token"):
        HttpSettings(token="short")
    with pytest.raises(ValueError, match="token"):
        HttpSettings(token="has spaces in it")
    with pytest.raises(ValueError, match="max_connections"):
        HttpSettings(max_clients=16, max_connections=16)
    with pytest.raises(ValueError, match="max_body_bytes"):
        HttpSettings(max_body_bytes=0)
    assert HttpSettings().host == "127.0.0.1"  # loopback by default
