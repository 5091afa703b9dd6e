"""Hand-over of rendered frames from the decoder thread to HTTP clients, and the decoder's statistics.

The decoder thread is the producer: it renders a frame, encodes it as JPEG and calls
:meth:`FrameHub.publish`. HTTP handlers are asyncio consumers: they await
:meth:`FrameHub.wait_next`, which never blocks the event loop. A waiter registers an
``asyncio.Future`` on its own loop; ``publish`` wakes every registered loop with
``loop.call_soon_threadsafe``, once per loop, however many clients that loop serves. Only the
latest frame is kept: a slow client skips frames rather than queueing them (the latest-frame
channel).

The hub also keeps a bounded ring of the most recent frames for ``GET /recording.mp4`` (by
default the last 30 s, at most 48 MiB of JPEG: about 22 MB for 30 s of 640x480 at 25 frames/s
and quality 85, 29 KB a frame measured); :meth:`FrameHub.recent` hands out the last N seconds.

:class:`Stats` counts what the decoder sees (packets, bytes, losses, corrupt packets, frames) and
keeps sliding windows (default 2 s) for bit rate, frame rate and latency; ``snapshot()`` is what
``GET /stats`` serves.
"""

from __future__ import annotations

import asyncio
import logging
import math
import operator
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger(__name__)

_JPEG_SOI = b"\xff\xd8"

__all__ = ["Frame", "FrameHub", "Stats"]


@dataclass(frozen=True)
class Frame:
    """One published JPEG frame.

    Attributes
    ----------
    seq : int
        Hub sequence number, 1 for the first frame published, +1 per frame; consumers pass the
        last ``seq`` they saw to :meth:`FrameHub.wait_next`.
    jpeg : bytes
        The encoded image.
    frame_index : int
        The decoder's frame index (from the BAP stream).
    pts_us : int
        Presentation timestamp of the frame, microseconds.
    capture_time : float or None
        Wall-clock time (``time.time()``, seconds) at which the encoder captured the frame, when
        the stream carries it.
    published_at : float
        ``time.monotonic()`` when the frame was published (for ages).
    published_wall : float
        ``time.time()`` when the frame was published.
    """

    seq: int
    jpeg: bytes = field(repr=False)
    frame_index: int
    pts_us: int
    capture_time: float | None
    published_at: float
    published_wall: float

    @property
    def size(self) -> int:
        """Size of the JPEG in bytes."""
        return len(self.jpeg)


def _percentile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated percentile (as ``numpy.percentile``'s default) of sorted values."""
    if not sorted_values:
        raise ValueError("sorted_values must not be empty")
    pos = (len(sorted_values) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = math.ceil(pos)
    if lo == hi:
        return sorted_values[lo]
    frac = pos - lo
    return sorted_values[lo] * (1.0 - frac) + sorted_values[hi] * frac


def _count(value: int, name: str) -> int:
    try:
        count = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if count < 0:
        raise ValueError(f"{name} must be >= 0, got {count}")
    return count


class Stats:
    """Thread-safe decoder statistics with sliding-window rates.

    The decoder calls :meth:`record_packet` for every packet received (corrupt ones too, then
    :meth:`record_corrupt`), :meth:`record_lost` for packets found missing (sequence gaps),
    :meth:`record_decoded` for every BAP frame decoded; :meth:`FrameHub.publish` calls
    :meth:`record_frame` for every rendered frame made available, which feeds the frame rate and
    the latency.

    Parameters
    ----------
    stream : str
        Name of the stream (its Zenoh key or a human name), shown by the viewer.
    window_s : float
        Length of the sliding window for bit rate, frame rate and latency, seconds (> 0).
    clock : callable
        Monotonic clock in seconds (``time.monotonic``); injectable for tests.
    wall_clock : callable
        Wall clock in seconds (``time.time``), the clock of ``capture_time``; injectable for tests.
    """

    def __init__(
        self,
        *,
        stream: str = "",
        window_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not isinstance(stream, str):
            raise TypeError(f"stream must be a str, got {type(stream).__name__}")
        if not (isinstance(window_s, int | float) and math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be a finite number > 0, got {window_s!r}")
        self._lock = threading.Lock()
        self._clock = clock
        self._wall_clock = wall_clock
        self._window_s = float(window_s)
        self._stream = stream
        self._connected = False
        self._bdp_received = False
        self._bdp_texture = False
        self.reset()

    # -- flags ---------------------------------------------------------------------------------

    @property
    def window_s(self) -> float:
        """Length of the sliding window, seconds."""
        return self._window_s

    @property
    def stream(self) -> str:
        """Name of the stream being decoded."""
        with self._lock:
            return self._stream

    def set_stream(self, name: str) -> None:
        """Set the name of the stream being decoded."""
        if not isinstance(name, str):
            raise TypeError(f"name must be a str, got {type(name).__name__}")
        with self._lock:
            self._stream = name

    @property
    def connected(self) -> bool:
        """Whether the decoder's transport session is up and subscribed."""
        with self._lock:
            return self._connected

    def set_connected(self, connected: bool) -> None:
        """Mark the transport as connected (subscribed) or not."""
        with self._lock:
            self._connected = bool(connected)

    @property
    def bdp_received(self) -> bool:
        """Whether the stream's Body Definition Parameters have been received."""
        with self._lock:
            return self._bdp_received

    def set_bdp_received(self, received: bool = True, *, texture: bool = False) -> None:
        """Mark the BDP as received (or not, e.g. after the stream changed), and whether it
        carries the subject's texture."""
        with self._lock:
            self._bdp_received = bool(received)
            self._bdp_texture = bool(received and texture)

    # -- counters ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Zero every counter and window (flags and stream name are kept)."""
        with self._lock:
            self._started = self._clock()
            self.frames_decoded = 0
            self.frames_published = 0
            self.packets_received = 0
            self.packets_lost = 0
            self.packets_corrupt = 0
            self.bytes_received = 0
            self._last_packet_at: float | None = None
            self._last_frame_at: float | None = None
            self._packet_window: deque[tuple[float, int]] = deque()
            self._window_bytes = 0
            self._frame_window: deque[float] = deque()
            self._latency_window: deque[tuple[float, float]] = deque()

    def record_packet(self, nbytes: int) -> None:
        """Count one packet of ``nbytes`` bytes received from the transport (header included)."""
        nbytes = _count(nbytes, "nbytes")
        with self._lock:
            now = self._clock()
            self.packets_received += 1
            self.bytes_received += nbytes
            self._last_packet_at = now
            self._packet_window.append((now, nbytes))
            self._window_bytes += nbytes
            self._prune(now)

    def record_lost(self, count: int = 1) -> None:
        """Count ``count`` packets found missing (a sequence-number gap)."""
        count = _count(count, "count")
        with self._lock:
            self.packets_lost += count

    def record_corrupt(self, count: int = 1) -> None:
        """Count ``count`` received packets that failed to decode (``BitstreamError``)."""
        count = _count(count, "count")
        with self._lock:
            self.packets_corrupt += count

    def record_decoded(self, count: int = 1) -> None:
        """Count ``count`` BAP frames decoded."""
        count = _count(count, "count")
        with self._lock:
            self.frames_decoded += count

    def record_frame(self, *, capture_time: float | None = None) -> None:
        """Count one rendered frame made available to clients (called by ``FrameHub.publish``).

        Parameters
        ----------
        capture_time : float or None
            Wall-clock capture time of the frame (``time.time()`` on the encoder, seconds); when
            given, capture → available latency enters the latency window. Clocks of two hosts
            may disagree: the latency is only as good as their synchronisation.
        """
        latency_ms = None
        if capture_time is not None:
            capture_time = float(capture_time)
            if math.isfinite(capture_time):
                latency_ms = (self._wall_clock() - capture_time) * 1000.0
        with self._lock:
            now = self._clock()
            self.frames_published += 1
            self._last_frame_at = now
            self._frame_window.append(now)
            if latency_ms is not None:
                self._latency_window.append((now, latency_ms))
            self._prune(now)

    def _prune(self, now: float) -> None:
        """Drop window entries older than the window (lock held)."""
        horizon = now - self._window_s
        packets = self._packet_window
        while packets and packets[0][0] < horizon:
            self._window_bytes -= packets.popleft()[1]
        frames = self._frame_window
        while frames and frames[0] < horizon:
            frames.popleft()
        latencies = self._latency_window
        while latencies and latencies[0][0] < horizon:
            latencies.popleft()

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready dict of every counter and the windowed rates.

        Rates are averaged over the window, or over the time since construction / ``reset()``
        while that is shorter. Latencies are ``None`` while the window holds no sample.

        Returns
        -------
        dict
            ``stream``, ``connected``, ``bdp_received``, ``bdp_texture`` (the BDP carries
            the subject's texture), ``uptime_s``, ``window_s``,
            ``frames_decoded``, ``frames_published``, ``packets_received``, ``packets_lost``,
            ``packets_corrupt``, ``bytes_received``, ``loss_ratio``, ``bitrate_kbps``
            (kbit/s), ``fps``, ``latency_mean_ms``, ``latency_p95_ms``, ``latency_samples``,
            ``last_packet_age_s``, ``last_frame_age_s``.
        """
        with self._lock:
            now = self._clock()
            self._prune(now)
            uptime = max(now - self._started, 0.0)
            span = min(self._window_s, uptime)
            if span > 0:
                bitrate_kbps = self._window_bytes * 8.0 / 1000.0 / span
                fps = len(self._frame_window) / span
            else:
                bitrate_kbps = 0.0
                fps = 0.0
            latencies = sorted(ms for _, ms in self._latency_window)
            expected = self.packets_received + self.packets_lost
            return {
                "stream": self._stream,
                "connected": self._connected,
                "bdp_received": self._bdp_received,
                "bdp_texture": self._bdp_texture,
                "uptime_s": round(uptime, 3),
                "window_s": self._window_s,
                "frames_decoded": self.frames_decoded,
                "frames_published": self.frames_published,
                "packets_received": self.packets_received,
                "packets_lost": self.packets_lost,
                "packets_corrupt": self.packets_corrupt,
                "bytes_received": self.bytes_received,
                "loss_ratio": self.packets_lost / expected if expected else 0.0,
                "bitrate_kbps": bitrate_kbps,
                "fps": fps,
                "latency_mean_ms": sum(latencies) / len(latencies) if latencies else None,
                "latency_p95_ms": _percentile(latencies, 95.0) if latencies else None,
                "latency_samples": len(latencies),
                "last_packet_age_s": (
                    None if self._last_packet_at is None else now - self._last_packet_at
                ),
                "last_frame_age_s": None
                if self._last_frame_at is None
                else now - self._last_frame_at,
            }


def _wake(futures: list[asyncio.Future[None]]) -> None:
    """Resolve waiters' futures (runs on their loop)."""
    for fut in futures:
        if not fut.done():
            fut.set_result(None)


class FrameHub:
    """Latest-frame hand-over from one producer thread to many threads or asyncio tasks.

    Parameters
    ----------
    stats : Stats or None
        The statistics the decoder updates and ``GET /stats`` serves; a fresh :class:`Stats`
        when omitted.
    record_seconds : float
        Span of the recording ring (0 records nothing).
    record_bytes : int
        Most JPEG bytes the ring holds (the oldest frames go first).
    clock : callable
        Monotonic clock of ``Frame.published_at`` and the ring (injectable for tests).

    Examples
    --------
    Decoder thread::

        hub.publish(jpeg, frame_index=i, pts_us=pts, capture_time=t)

    asyncio handler::

        frame = await hub.wait_next(last_seq, timeout=1.0)
    """

    def __init__(self, *, stats: Stats | None = None, record_seconds: float = 30.0,
                 record_bytes: int = 48 << 20,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if stats is not None and not isinstance(stats, Stats):
            raise TypeError(f"stats must be a Stats or None, got {type(stats).__name__}")
        if not (isinstance(record_seconds, int | float) and math.isfinite(record_seconds)
                and record_seconds >= 0):
            raise ValueError(f"record_seconds must be a finite number >= 0, got "
                             f"{record_seconds!r}")
        self.record_seconds = float(record_seconds)
        self.record_bytes = _count(record_bytes, "record_bytes")
        self._clock = clock
        self._ring: deque[Frame] = deque()
        self._ring_bytes = 0
        self.stats = stats if stats is not None else Stats()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._frame: Frame | None = None
        self._seq = 0
        self._closed = False
        self._waiters: dict[asyncio.AbstractEventLoop, set[asyncio.Future[None]]] = {}

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        with self._lock:
            return self._closed

    @property
    def seq(self) -> int:
        """Sequence number of the latest frame (0 before the first)."""
        with self._lock:
            return self._seq

    def publish(
        self,
        jpeg: bytes,
        *,
        frame_index: int,
        pts_us: int,
        capture_time: float | None = None,
    ) -> Frame | None:
        """Store ``jpeg`` as the latest frame and wake every waiter. Safe from any thread.

        Parameters
        ----------
        jpeg : bytes
            A JPEG image (must start with the SOI marker ``FF D8``).
        frame_index : int
            The decoder's frame index (>= 0).
        pts_us : int
            Presentation timestamp, microseconds.
        capture_time : float or None
            Encoder's wall-clock capture time (``time.time()``), for the latency statistics.

        Returns
        -------
        Frame or None
            The stored frame, or None when the hub is closed (the frame is dropped).
        """
        if not isinstance(jpeg, bytes | bytearray | memoryview):
            raise TypeError(f"jpeg must be bytes, got {type(jpeg).__name__}")
        jpeg = bytes(jpeg)
        if not jpeg.startswith(_JPEG_SOI):
            raise ValueError("jpeg must be a JPEG image (starting with FF D8)")
        frame_index = _count(frame_index, "frame_index")
        try:
            pts_us = operator.index(pts_us)
        except TypeError:
            raise ValueError(f"pts_us must be an integer, got {pts_us!r}") from None
        if capture_time is not None:
            if not isinstance(capture_time, int | float) or not math.isfinite(capture_time):
                raise ValueError(
                    f"capture_time must be a finite number or None, got {capture_time!r}"
                )
            capture_time = float(capture_time)

        with self._cond:
            if self._closed:
                logger.debug("frame %d published after close: dropped", frame_index)
                return None
            self._seq += 1
            frame = Frame(
                seq=self._seq,
                jpeg=jpeg,
                frame_index=frame_index,
                pts_us=pts_us,
                capture_time=capture_time,
                published_at=self._clock(),
                published_wall=time.time(),
            )
            self._frame = frame
            self._record(frame)
            waiters = self._waiters
            self._waiters = {}
            self._cond.notify_all()
        self.stats.record_frame(capture_time=capture_time)
        self._wake_loops(waiters)
        return frame

    def _record(self, frame: Frame) -> None:
        """Append to the ring and drop what is too old or over the byte budget (lock held)."""
        if self.record_seconds <= 0 or self.record_bytes <= 0:
            return
        ring = self._ring
        ring.append(frame)
        self._ring_bytes += frame.size
        horizon = frame.published_at - self.record_seconds
        while ring and (ring[0].published_at < horizon or self._ring_bytes > self.record_bytes):
            self._ring_bytes -= ring.popleft().size

    def recent(self, seconds: float) -> list[Frame]:
        """The recorded frames of the last ``seconds`` (oldest first; at most the ring's span).

        Parameters
        ----------
        seconds : float
            > 0; counted back from now (``time.monotonic()``).
        """
        if not (isinstance(seconds, int | float) and math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"seconds must be a finite number > 0, got {seconds!r}")
        horizon = self._clock() - seconds
        with self._lock:
            return [f for f in self._ring if f.published_at >= horizon]

    def recording_info(self) -> dict[str, Any]:
        """``frames``, ``bytes``, ``span_s`` (oldest to newest) of the ring, and its limits."""
        with self._lock:
            ring = self._ring
            span = ring[-1].published_at - ring[0].published_at if ring else 0.0
            return {"frames": len(ring), "bytes": self._ring_bytes, "span_s": span,
                    "max_seconds": self.record_seconds, "max_bytes": self.record_bytes}

    def latest(self) -> Frame | None:
        """The latest frame, or None before the first."""
        with self._lock:
            return self._frame

    def close(self) -> None:
        """Wake every waiter for good: ``wait_next`` returns None at once from now on."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            waiters = self._waiters
            self._waiters = {}
            self._cond.notify_all()
        self._wake_loops(waiters)

    @staticmethod
    def _wake_loops(waiters: dict[asyncio.AbstractEventLoop, set[asyncio.Future[None]]]) -> None:
        for loop, futures in waiters.items():
            try:
                loop.call_soon_threadsafe(_wake, list(futures))
            except RuntimeError:  # the loop was closed while its waiters were registered
                logger.debug("waiters on a closed event loop dropped")

    @staticmethod
    def _check_timeout(timeout: float | None) -> float | None:
        if timeout is None:
            return None
        if not isinstance(timeout, int | float) or math.isnan(timeout) or timeout < 0:
            raise ValueError(f"timeout must be a number >= 0 or None, got {timeout!r}")
        return float(timeout)

    def _ready(self, after_seq: int) -> Frame | None:
        """The latest frame if newer than ``after_seq`` (lock held)."""
        frame = self._frame
        if frame is not None and frame.seq > after_seq:
            return frame
        return None

    async def wait_next(self, after_seq: int = 0, timeout: float | None = None) -> Frame | None:
        """Wait, without blocking the event loop, for a frame newer than ``after_seq``.

        Parameters
        ----------
        after_seq : int
            ``seq`` of the last frame the caller has; 0 returns the latest frame at once when
            there is one.
        timeout : float or None
            Seconds to wait at most; None waits until a frame comes or the hub closes.

        Returns
        -------
        Frame or None
            The latest frame (frames in between are skipped), or None on timeout or close.
        """
        after_seq = _count(after_seq, "after_seq")
        timeout = self._check_timeout(timeout)
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            with self._lock:
                frame = self._ready(after_seq)
                if frame is not None:
                    return frame
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - loop.time()
                if remaining is not None and remaining <= 0:
                    return None
                fut: asyncio.Future[None] = loop.create_future()
                self._waiters.setdefault(loop, set()).add(fut)
            try:
                if remaining is None:
                    await fut
                else:
                    await asyncio.wait_for(fut, remaining)
            except TimeoutError:
                pass  # checked once more under the lock, then None
            finally:
                with self._lock:
                    futures = self._waiters.get(loop)
                    if futures is not None:
                        futures.discard(fut)
                        if not futures:
                            del self._waiters[loop]

    def wait_next_blocking(self, after_seq: int = 0, timeout: float | None = None) -> Frame | None:
        """Thread version of :meth:`wait_next` (blocks the calling thread; never use it in a loop)."""
        after_seq = _count(after_seq, "after_seq")
        timeout = self._check_timeout(timeout)
        with self._cond:
            self._cond.wait_for(lambda: self._closed or self._ready(after_seq) is not None, timeout)
            return self._ready(after_seq)
