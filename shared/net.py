"""Listening sockets for the project's HTTP services (the decoder's viewer, ``bapcast pick``)."""

from __future__ import annotations

import errno
import os
import socket

from shared.errors import TransportError


class PortInUseError(TransportError, OSError):
    """The port is already taken (``errno`` is ``EADDRINUSE``)."""


def listen_socket(host: str, port: int, *, backlog: int = 2048) -> socket.socket:
    """A listening TCP socket on ``host:port``; PortInUseError or TransportError on failure.

    ``SO_REUSEADDR`` (``SO_EXCLUSIVEADDRUSE`` on Windows) allows re-use of a port in TIME_WAIT,
    never a second listener.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise TransportError(f"cannot resolve host {host!r}: {exc}") from exc
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        if os.name == "nt":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_EXCLUSIVEADDRUSE, 1)
        else:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(backlog)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            error = PortInUseError(f"port {port} in use on {host}")
            error.errno = errno.EADDRINUSE
            raise error from exc
        raise TransportError(f"cannot listen on {host}:{port}: {exc}") from exc
    return sock
