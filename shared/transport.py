"""Zenoh sessions with explicit endpoints (multicast scouting off), shared by both processes."""

from __future__ import annotations

import json
import logging
import re
import struct
import time

from shared.errors import TransportError

log = logging.getLogger(__name__)

CAPTURE_TIME = struct.Struct("<d")
"""The Zenoh attachment of a BAP packet: wall-clock capture time in seconds (for latency)."""

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/.+")


def check_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator (``tcp/127.0.0.1:7447``)."""
    if not isinstance(endpoint, str) or not _ENDPOINT.fullmatch(endpoint):
        raise ValueError(f"endpoint must look like tcp/HOST:PORT, got {endpoint!r}")
    return endpoint


def zenoh_config(*, listen=(), connect=(), mode: str = "peer", multicast: bool = False):
    """A zenoh.Config with explicit listen/connect endpoints and multicast scouting off."""
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    return conf


def open_session(*, listen=(), connect=(), mode: str = "peer", retries: int = 5,
                 retry_delay: float = 1.0):
    """Open a Zenoh session, retrying a few times; TransportError with the endpoints on failure."""
    import zenoh

    zenoh.init_log_from_env_or("error")
    last = None
    for attempt in range(1, retries + 1):
        try:
            return zenoh.open(zenoh_config(listen=listen, connect=connect, mode=mode))
        except zenoh.ZError as exc:
            last = exc
            log.warning("zenoh session failed (attempt %d/%d): %s", attempt, retries, exc)
            if attempt < retries:
                time.sleep(retry_delay)
    raise TransportError(f"cannot open a Zenoh session (listen {list(listen)}, connect "
                         f"{list(connect)}): {last}")
