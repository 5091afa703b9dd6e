"""Load soak of the decoder's HTTP service: many MJPEG viewers and a stream of frame requests.

A real encoder process (``bapcast encode --mocap``) feeds a real decoder process
(``bapcast decode``) over Zenoh on loopback. After a warm-up that fills the decoder's recording
ring, the decoder's frame rate and resident memory are measured unloaded; then 50 MJPEG viewers
(``GET /video.mjpg``) and 200 requests/s on ``GET /frame.jpg`` run for 60 s (``--quick``: 10
viewers and 50 requests/s for about 5 s) from asyncio clients on raw sockets in this process.

Targets (issue 7): zero errors (any status but 200, a malformed response, a connection error or
a timeout counts), the decoder's frame rate under load within 20 % of the unloaded rate, and
resident memory growth under 10 % from the start of the load to its end.

The client helpers here (the process pair, the MJPEG reader) also serve
:mod:`benchmarks.decoder`'s end-to-end latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

from benchmarks.common import BenchReport, data_dir

DESCRIPTION = "decoder HTTP under 50 MJPEG viewers + 200 frame requests/s: errors, fps, memory"

log = logging.getLogger(__name__)

DEFAULT_CLIP = "07_01.bvh"
TOKEN = "bench-token-0123"  # the soak runs with the bearer token on, as a deployment would


def default_bvh(args) -> str | None:
    """``--bvh`` or the CMU walk beside the checkout; None when neither exists."""
    if getattr(args, "bvh", None):
        return args.bvh
    data = data_dir()
    if data is not None and (data / "mocap" / DEFAULT_CLIP).exists():
        return str(data / "mocap" / DEFAULT_CLIP)
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (Linux ``/proc``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


@dataclass
class ProcessPair:
    """``bapcast encode --mocap BVH`` and ``bapcast decode`` as two processes on loopback."""

    bvh: str
    decoder_args: list[str] = field(default_factory=list)
    token: str | None = TOKEN
    zenoh_port: int = field(default_factory=free_port)
    http_port: int = field(default_factory=free_port)
    procs: list[subprocess.Popen] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def decoder_pid(self) -> int:
        return self.procs[1].pid

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def start(self, timeout: float = 60.0) -> None:
        exe = [sys.executable, "-m", "shared.cli", "-q"]
        env = {**os.environ, "PYOPENGL_PLATFORM": "osmesa"}
        endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        enc = exe + ["encode", "--mocap", self.bvh, "--listen", endpoint]
        dec = exe + ["decode", "--connect", endpoint, "--http",
                     f"127.0.0.1:{self.http_port}", *self.decoder_args]
        if self.token:
            dec += ["--token", self.token]
        self.procs.append(subprocess.Popen(enc, env=env, stdout=subprocess.DEVNULL))
        time.sleep(1.0)  # the encoder listens before the decoder connects
        self.procs.append(subprocess.Popen(dec, env=env, stdout=subprocess.DEVNULL))
        deadline = time.monotonic() + timeout
        while True:
            for p in self.procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{p.args[3:5]} exited with {p.returncode}")
            try:
                if self.stats().get("frames_published", 0) > 0:
                    return
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"decoder at {self.url} published no frame in {timeout} s")
            time.sleep(0.2)

    def stats(self) -> dict:
        request = urllib.request.Request(self.url + "/stats", headers=self.auth())
        with urllib.request.urlopen(request, timeout=5) as r:
            return json.loads(r.read())

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.procs.clear()

    def __enter__(self) -> Self:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# -- raw asyncio HTTP clients --------------------------------------------------------------------


@dataclass
class ClientTally:
    requests: int = 0
    frames: int = 0
    bytes: int = 0
    errors: list[str] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)


def _auth_line(token: str | None) -> bytes:
    return f"Authorization: Bearer {token}\r\n".encode() if token else b""


async def _read_head(reader: asyncio.StreamReader) -> tuple[int, dict[str, str]]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    return status, headers


async def mjpeg_viewer(port: int, token: str | None, until: float, tally: ClientTally, *,
                       latency: bool = False, timeout: float = 5.0) -> None:
    """Read ``/video.mjpg`` (HTTP/1.0: the multipart body as sent) until ``until``
    (``time.monotonic()``); every part is checked; ``latency`` records wall-clock receipt minus
    the part's ``X-Capture-Time`` (ms)."""
    delimiter = b"\r\n--frame\r\n"
    try:
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection("127.0.0.1", port), timeout)
    except (OSError, TimeoutError) as exc:
        tally.errors.append(f"mjpeg connect: {exc!r}")
        return
    try:
        writer.write(b"GET /video.mjpg HTTP/1.0\r\nHost: bench\r\n" + _auth_line(token)
                     + b"\r\n")
        status, headers = await asyncio.wait_for(_read_head(reader), timeout)
        tally.requests += 1
        if status != 200 or not headers.get("content-type", "").startswith("multipart/"):
            tally.errors.append(f"mjpeg status {status}")
            return
        first = await asyncio.wait_for(reader.readexactly(len(delimiter) - 2), timeout)
        if first != delimiter[2:]:
            tally.errors.append(f"mjpeg: bad first delimiter {first!r}")
            return
        while time.monotonic() < until:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), timeout)
            fields = dict(line.split(": ", 1) for line in
                          head.decode("latin-1").strip().split("\r\n"))
            body = await asyncio.wait_for(reader.readexactly(int(fields["Content-Length"])),
                                          timeout)
            tail = await asyncio.wait_for(reader.readexactly(len(delimiter)), timeout)
            now = time.time()
            if tail != delimiter or not body.startswith(b"\xff\xd8"):
                tally.errors.append("mjpeg: malformed part")
                return
            tally.frames += 1
            tally.bytes += len(body)
            if latency and fields.get("X-Capture-Time"):
                tally.latencies_ms.append((now - float(fields["X-Capture-Time"])) * 1000.0)
    except (OSError, TimeoutError, asyncio.IncompleteReadError, ValueError, KeyError) as exc:
        tally.errors.append(f"mjpeg: {exc!r}")
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


async def frame_poller(port: int, token: str | None, rate: float, until: float,
                       tally: ClientTally, *, timeout: float = 5.0) -> None:
    """``GET /frame.jpg`` at ``rate`` requests/s on one keep-alive connection until ``until``."""
    try:
        reader, writer = await asyncio.wait_for(
            asyncio.open_connection("127.0.0.1", port), timeout)
    except (OSError, TimeoutError) as exc:
        tally.errors.append(f"frame connect: {exc!r}")
        return
    request = b"GET /frame.jpg HTTP/1.1\r\nHost: bench\r\n" + _auth_line(token) + b"\r\n"
    period = 1.0 / rate
    next_at = time.monotonic()
    try:
        while next_at < until:
            await asyncio.sleep(max(0.0, next_at - time.monotonic()))
            next_at += period
            writer.write(request)
            status, headers = await asyncio.wait_for(_read_head(reader), timeout)
            body = await asyncio.wait_for(reader.readexactly(int(headers["content-length"])),
                                          timeout)
            tally.requests += 1
            if status != 200 or not body.startswith(b"\xff\xd8"):
                tally.errors.append(f"frame status {status}")
                continue
            tally.bytes += len(body)
            if headers.get("connection", "").lower() == "close":
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except (OSError, TimeoutError, asyncio.IncompleteReadError, ValueError, KeyError) as exc:
        tally.errors.append(f"frame: {exc!r}")
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


async def _load(port: int, token: str | None, viewers: int, rate: float, pollers: int,
                seconds: float) -> tuple[ClientTally, ClientTally]:
    until = time.monotonic() + seconds
    mjpeg, frames = ClientTally(), ClientTally()
    tasks = [mjpeg_viewer(port, token, until, mjpeg) for _ in range(viewers)]
    tasks += [frame_poller(port, token, rate / pollers, until, frames) for _ in range(pollers)]
    await asyncio.gather(*tasks)
    return mjpeg, frames


def _fps_over(pair: ProcessPair, seconds: float) -> float:
    a = pair.stats()
    t0 = time.monotonic()
    time.sleep(seconds)
    b = pair.stats()
    return (b["frames_published"] - a["frames_published"]) / (time.monotonic() - t0)


def run(args) -> BenchReport:
    rep = BenchReport("load")
    bvh = default_bvh(args)
    if bvh is None:
        rep.notes.append("no BVH: give --bvh (the CMU clips live in ../shared/data/mocap)")
        for name in ("errors", "fps_ratio_loaded", "rss_growth"):
            rep.target(name, None, "", "<= 0")
        return rep
    quick = bool(args.quick)
    viewers, rate, pollers, seconds = (10, 50.0, 5, 5.0) if quick else (50, 200.0, 10, 60.0)
    record_s = 3.0  # filled during the warm-up, so the soak measures growth, not the ring
    with ProcessPair(bvh, ["--max-clients", str(viewers + 14), "--record-seconds",
                           str(record_s)]) as pair:
        warm_deadline = time.monotonic() + 30
        while pair.stats()["recording"]["span_s"] < record_s - 0.2:
            if time.monotonic() > warm_deadline:
                raise RuntimeError("the decoder's recording ring did not fill in 30 s")
            time.sleep(0.2)
        unloaded = _fps_over(pair, 3.0 if quick else 10.0)
        rss0 = rss_bytes(pair.decoder_pid)
        before = pair.stats()
        t0 = time.monotonic()
        rss_peak = rss0
        loop = asyncio.new_event_loop()
        try:
            task = loop.create_task(_load(pair.http_port, pair.token, viewers, rate, pollers,
                                          seconds))
            while not task.done():
                loop.run_until_complete(asyncio.wait([task], timeout=1.0))
                rss_peak = max(rss_peak, rss_bytes(pair.decoder_pid))
            mjpeg, frames = task.result()
        finally:
            loop.close()
        elapsed = time.monotonic() - t0
        after = pair.stats()
        rss1 = rss_bytes(pair.decoder_pid)
    loaded = (after["frames_published"] - before["frames_published"]) / elapsed
    errors = mjpeg.errors + frames.errors
    rep.target("errors", len(errors), "", "<= 0")
    rep.target("fps_ratio_loaded", loaded / unloaded if unloaded else None, "", ">= 0.8")
    rep.target("rss_growth", (rss1 - rss0) / rss0, "", "< 0.10")
    rep.measure("viewers", viewers, "MJPEG clients")
    rep.measure("frame_requests_per_s", frames.requests / elapsed, "req/s")
    rep.measure("frame_requests_target_per_s", rate, "req/s")
    rep.measure("decoder_fps_unloaded", unloaded, "frames/s")
    rep.measure("decoder_fps_loaded", loaded, "frames/s")
    rep.measure("mjpeg_frames_per_viewer_per_s", mjpeg.frames / max(viewers, 1) / elapsed,
                "frames/s")
    rep.measure("bytes_served", (mjpeg.bytes + frames.bytes) / elapsed / 1e6, "MB/s")
    rep.measure("rss_start", rss0 / 2**20, "MiB")
    rep.measure("rss_end", rss1 / 2**20, "MiB")
    rep.measure("rss_peak", rss_peak / 2**20, "MiB")
    rep.measure("load_seconds", elapsed, "s")
    rep.extra["errors"] = errors[:20]
    rep.extra["decoder_stats_after"] = after
    rep.notes.append(f"encoder and decoder are real processes over Zenoh on loopback; the "
                     f"clients are asyncio raw sockets in the bench process, on the same "
                     f"{os.cpu_count()} cores; the token is on; the recording ring is "
                     f"{record_s:g} s and full before the load starts")
    if quick:
        rep.notes.append("--quick: 10 viewers, 50 requests/s for 5 s; the targets are for the "
                         "full 50 viewers, 200 requests/s, 60 s")
    return rep
