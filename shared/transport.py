"""Zenoh sessions with explicit endpoints (multicast scouting off), shared by both processes.

:func:`open_session` opens a peer (or client, or router) session and fails, after a few tries,
with a one-line :class:`TransportError` when a ``connect`` endpoint cannot be reached or a
``listen`` endpoint cannot be bound. Once open, Zenoh itself reconnects to the ``connect``
endpoints when the other side goes away and comes back (an encoder, a decoder or a router
restarted). :func:`run_router` is ``bapcast router``; :class:`LossInjector` drops packets at
random and in bursts (``bapcast decode --drop-rate``, for tests and the loss bench).
"""

from __future__ import annotations

import json
import logging
import re
import struct
import threading
import time

import numpy as np

from shared.errors import TransportError

log = logging.getLogger(__name__)

CAPTURE_TIME = struct.Struct("<d")
"""The Zenoh attachment of a BAP packet: wall-clock capture time in seconds (for latency)."""

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/.+")
_ZENOH_SOURCE = re.compile(r"\s+at\s+\S+?\.rs:\d+\.?")

CONNECT_TIMEOUT_MS = 2000
"""How long one attempt waits for the ``connect`` endpoints at start (milliseconds)."""
RECONNECT_MAX_MS = 2000
"""Longest wait between Zenoh's reconnection attempts once a link is lost (milliseconds)."""


def check_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator (``tcp/127.0.0.1:7447``)."""
    if not isinstance(endpoint, str) or not _ENDPOINT.fullmatch(endpoint):
        raise ValueError(f"endpoint must look like tcp/HOST:PORT, got {endpoint!r}")
    return endpoint


def zenoh_config(*, listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                 connect_timeout_ms: int = CONNECT_TIMEOUT_MS, shared_memory: bool = True):
    """A zenoh.Config with explicit listen/connect endpoints and multicast scouting off.

    ``shared_memory=False`` keeps every payload on the network link: Zenoh otherwise hands
    large payloads to a peer on the same host through shared memory, past the socket (a 9 KB
    BDP with its texture did, from its second put on; a bench counting the bytes on the link
    must not allow that).

    Opening fails when no ``connect`` endpoint answers within ``connect_timeout_ms`` (Zenoh's
    peers would otherwise start alone and wait in silence); after a lost link Zenoh retries
    every 0.5 s to ``RECONNECT_MAX_MS``.
    """
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if not shared_memory:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if connect:
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
        conf.insert_json5("connect/retry", json.dumps({
            "period_init_ms": 500, "period_max_ms": RECONNECT_MAX_MS,
            "period_increase_factor": 2}))
    return conf


def _zenoh_message(exc: Exception) -> str:
    """Zenoh's error text without the Rust source location it ends with."""
    text = _ZENOH_SOURCE.sub("", str(exc)).replace("\n", " ").strip().rstrip(".!")
    return text or type(exc).__name__


def session_mode(listen=(), connect=()) -> str:
    """``peer`` for a session that listens, ``client`` for one that only connects.

    A node that only connects reaches the others through what it connects to (an encoder, or
    a router). Zenoh routers do not forward between peers that cannot reach each other, and
    a node without a listening endpoint cannot be reached, so such a node is a client.
    """
    return "client" if connect and not listen else "peer"


def open_session(*, listen=(), connect=(), mode: str = "auto", retries: int = 5,
                 retry_delay: float = 1.0, connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
                 shared_memory: bool = True):
    """Open a Zenoh session, trying ``retries`` times; one-line TransportError on failure.

    ``mode`` ``"auto"`` is :func:`session_mode`; else ``peer``, ``client`` or ``router``;
    ``shared_memory`` see :func:`zenoh_config`.

    The message names the endpoints and what to check, e.g. ``cannot reach Zenoh endpoint
    tcp/10.0.0.2:7447 after 5 attempts over 14 s (is the encoder or router running and
    reachable there?)``.
    """
    import zenoh

    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 1:
        raise ValueError(f"retries must be an int >= 1, got {retries!r}")
    listen, connect = list(listen), list(connect)
    if mode == "auto":
        mode = session_mode(listen, connect)
    conf_args = {"listen": listen, "connect": connect, "mode": mode,
                 "connect_timeout_ms": connect_timeout_ms, "shared_memory": shared_memory}
    zenoh_config(**conf_args)  # bad endpoints raise ValueError before any attempt
    zenoh.init_log_from_env_or("error")
    last = "unknown error"
    t0 = time.monotonic()
    for attempt in range(1, retries + 1):
        try:
            return zenoh.open(zenoh_config(**conf_args))
        except zenoh.ZError as exc:
            last = _zenoh_message(exc)
            log.info("zenoh session failed (attempt %d/%d): %s", attempt, retries, last)
            if attempt < retries:
                time.sleep(retry_delay)
    took = time.monotonic() - t0
    if connect and ("connect" in last.lower() or "timeout" in last.lower()):
        raise TransportError(
            f"cannot reach Zenoh endpoint{'s' if len(connect) > 1 else ''} {', '.join(connect)} "
            f"after {retries} attempts over {took:.0f} s (is the encoder or router running and "
            f"reachable there?)")
    raise TransportError(f"cannot open a Zenoh session (listen {', '.join(listen) or '-'}, "
                         f"connect {', '.join(connect) or '-'}) after {retries} "
                         f"attempt{'s' if retries > 1 else ''}: {last}")


def run_router(listen, connect=(), stop: threading.Event | None = None, *,
               on_ready=None) -> None:
    """Run a Zenoh router (``bapcast router``) until ``stop`` is set.

    Parameters
    ----------
    listen : sequence of str
        Endpoints to listen on (at least one), e.g. ``["tcp/0.0.0.0:7447"]``.
    connect : sequence of str
        Other routers to connect to (optional).
    stop : threading.Event
        Set it (a signal handler does) to close the router cleanly.
    on_ready : callable or None
        Called with no argument once the router listens.
    """
    listen = list(listen)
    if not listen:
        raise ValueError("listen must name at least one endpoint")
    stop = stop if stop is not None else threading.Event()
    with open_session(listen=listen, connect=connect, mode="router") as session:
        log.info("zenoh router %s listening on %s%s", session.zid(), ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "")
        if on_ready is not None:
            on_ready()
        while not stop.wait(0.5):
            pass
    log.info("zenoh router stopped")


class LossInjector:
    """Drop packets at random, singly or in bursts, to test loss handling.

    Each kept packet starts a loss burst with probability ``q``, chosen so that the long-run
    fraction of dropped packets is ``rate``; a burst drops ``burst`` packets in a row.

    Parameters
    ----------
    rate : float
        Long-run fraction of packets dropped, 0 <= rate < 1.
    burst : int
        Packets dropped per loss event (>= 1).
    seed : int or None
        Seed of the generator (the same seed drops the same packets).
    """

    def __init__(self, rate: float, burst: int = 1, seed: int | None = 0) -> None:
        if not isinstance(rate, (int, float)) or not 0.0 <= rate < 1.0:
            raise ValueError(f"rate must be in [0, 1), got {rate!r}")
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 1:
            raise ValueError(f"burst must be an int >= 1, got {burst!r}")
        self.rate = float(rate)
        self.burst = burst
        self.q = self.rate / (burst - self.rate * burst + self.rate) if rate > 0 else 0.0
        self._rng = np.random.default_rng(seed)
        self._left = 0
        self._lock = threading.Lock()
        self.seen = 0
        self.dropped = 0

    def drop(self) -> bool:
        """Whether to drop the next packet (thread-safe)."""
        with self._lock:
            self.seen += 1
            if self._left == 0 and self.q > 0 and self._rng.random() < self.q:
                self._left = self.burst
            if self._left > 0:
                self._left -= 1
                self.dropped += 1
                return True
            return False
