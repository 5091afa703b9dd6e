"""The decoder's HTTP service: a viewer page, the live MJPEG stream, the latest frame and stats.

``create_app(hub, settings)`` builds the FastAPI app (nothing is built at import time); the hub
and the per-app resources (client slots, the shutdown event) are put on ``app.state`` by the
lifespan. One router per resource:

========================  ==========================================================
``GET /``                 viewer page (MJPEG ``<img>`` and a stats panel polling ``/stats``)
``GET /video.mjpg``       ``multipart/x-mixed-replace; boundary=frame`` stream, 503 past
                          ``max_clients``
``GET /frame.jpg``        the latest frame, 503 before the first
``GET /stats``            :meth:`decoder.hub.Stats.snapshot` plus ``mjpeg_clients``
``GET /health``           ``{"status": "ok"}``
========================  ==========================================================

:class:`HttpServer` runs uvicorn in a background thread without touching signal handlers (the
decoder's main thread owns SIGINT/SIGTERM), binds the socket itself so a taken port fails at once
with :class:`PortInUseError`, and stops within about two seconds even with MJPEG clients
connected: :func:`request_shutdown` ends every stream before uvicorn waits for connections.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import logging
import math
import socket
import threading
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from importlib import resources
from typing import Annotated, Any, Self

import uvicorn
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from starlette.types import Receive, Scope, Send

from decoder.hub import Frame, FrameHub
from shared.errors import TransportError
from shared.net import PortInUseError, listen_socket

logger = logging.getLogger(__name__)

__all__ = [
    "BOUNDARY",
    "HttpServer",
    "HttpSettings",
    "PortInUseError",
    "create_app",
    "request_shutdown",
    "serve",
]

BOUNDARY = "frame"
MJPEG_MEDIA_TYPE = f"multipart/x-mixed-replace; boundary={BOUNDARY}"
_NO_STORE = {"Cache-Control": "no-store, no-cache, must-revalidate", "Pragma": "no-cache"}
# How often an idle MJPEG stream wakes to check for shutdown when no frames come (seconds).
_STREAM_POLL_S = 1.0


@dataclass(frozen=True)
class HttpSettings:
    """Settings of the decoder's HTTP service.

    Attributes
    ----------
    host : str
        Interface to listen on; loopback by default (use ``0.0.0.0`` in a container).
    port : int
        TCP port, 0 to 65535; 0 picks a free port (see :attr:`HttpServer.port`).
    title : str
        Title of the viewer page and of the OpenAPI docs.
    max_clients : int
        Most simultaneous ``/video.mjpg`` clients; more get 503.
    shutdown_timeout_s : float
        Longest uvicorn waits for open connections on stop before cancelling them.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    title: str = "bapcast decoder"
    max_clients: int = 16
    shutdown_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host must be a non-empty str, got {self.host!r}")
        if (
            not isinstance(self.port, int)
            or isinstance(self.port, bool)
            or not 0 <= self.port <= 65535
        ):
            raise ValueError(f"port must be an int in 0..65535, got {self.port!r}")
        if not isinstance(self.title, str) or not self.title.strip():
            raise ValueError(f"title must be a non-empty str, got {self.title!r}")
        if (
            not isinstance(self.max_clients, int)
            or isinstance(self.max_clients, bool)
            or self.max_clients < 1
        ):
            raise ValueError(f"max_clients must be an int >= 1, got {self.max_clients!r}")
        if (
            not isinstance(self.shutdown_timeout_s, int | float)
            or not math.isfinite(self.shutdown_timeout_s)
            or self.shutdown_timeout_s < 0
        ):
            raise ValueError(
                f"shutdown_timeout_s must be a finite number >= 0, got {self.shutdown_timeout_s!r}"
            )


class _ClientSlots:
    """Counts MJPEG clients; used from the server's event loop only."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.active = 0

    def try_acquire(self) -> bool:
        if self.active >= self.limit:
            return False
        self.active += 1
        return True

    def release(self) -> None:
        self.active = max(self.active - 1, 0)


def _viewer_html(title: str) -> str:
    template = (
        resources.files("decoder").joinpath("static", "viewer.html").read_text(encoding="utf-8")
    )
    return template.replace("{{title}}", html.escape(title))


def request_shutdown(app: FastAPI) -> None:
    """Ask every MJPEG stream of ``app`` to end now. Safe from any thread; no-op before startup."""
    loop: asyncio.AbstractEventLoop | None = getattr(app.state, "loop", None)
    stopping: asyncio.Event | None = getattr(app.state, "stopping", None)
    if loop is None or stopping is None or loop.is_closed():
        return
    try:
        loop.call_soon_threadsafe(stopping.set)
    except RuntimeError:  # the loop closed in between
        logger.debug("request_shutdown: event loop already closed")


# -- dependencies --------------------------------------------------------------------------------


def _hub(request: Request) -> FrameHub:
    return request.app.state.hub


HubDep = Annotated[FrameHub, Depends(_hub)]


# -- routers, one per resource -------------------------------------------------------------------

viewer_router = APIRouter(tags=["viewer"])
video_router = APIRouter(tags=["video"])
stats_router = APIRouter(tags=["stats"])
health_router = APIRouter(tags=["health"])


@viewer_router.get("/", response_class=HTMLResponse, summary="Viewer page")
async def viewer(request: Request) -> HTMLResponse:
    """The live MJPEG stream and a stats panel polling ``/stats`` once a second."""
    return HTMLResponse(request.app.state.viewer_html, headers={"Cache-Control": "no-cache"})


def _part(frame: Frame) -> bytes:
    header = (
        f"--{BOUNDARY}\r\n"
        "Content-Type: image/jpeg\r\n"
        f"Content-Length: {frame.size}\r\n"
        f"X-Frame-Index: {frame.frame_index}\r\n"
        f"X-Pts-Us: {frame.pts_us}\r\n"
        "\r\n"
    ).encode("ascii")
    return header + frame.jpeg + b"\r\n"


async def _mjpeg_parts(hub: FrameHub, stopping: asyncio.Event) -> AsyncIterator[bytes]:
    """Yield one multipart part per new frame until shutdown or hub close.

    A client disconnect cancels this generator (Starlette listens for ``http.disconnect``) or
    makes the next send fail; either way it ends.
    """
    stop_task = asyncio.ensure_future(stopping.wait())
    seq = 0
    try:
        while not stopping.is_set():
            next_task = asyncio.ensure_future(hub.wait_next(seq, timeout=_STREAM_POLL_S))
            try:
                await asyncio.wait({next_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                if not next_task.done():
                    next_task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await next_task
            if stopping.is_set():
                return
            frame = next_task.result()
            if frame is None:
                if hub.closed:
                    return
                continue
            seq = frame.seq
            yield _part(frame)
    finally:
        stop_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stop_task


class _MjpegResponse(StreamingResponse):
    """A StreamingResponse that releases its client slot however the stream ends."""

    def __init__(self, content: AsyncIterator[bytes], slots: _ClientSlots) -> None:
        super().__init__(content, media_type=MJPEG_MEDIA_TYPE, headers=_NO_STORE)
        self._slots = slots

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._slots.release()
            logger.debug("MJPEG client left (%d active)", self._slots.active)


@video_router.get(
    "/video.mjpg",
    summary="Live MJPEG stream",
    response_class=StreamingResponse,
    responses={
        200: {"content": {MJPEG_MEDIA_TYPE: {}}, "description": "One JPEG part per new frame."},
        503: {"description": "Too many MJPEG clients, or the server is stopping."},
    },
)
async def video_mjpg(request: Request, hub: HubDep) -> StreamingResponse:
    """``multipart/x-mixed-replace`` stream of the decoded video, one part per new frame."""
    state = request.app.state
    if state.stopping.is_set():
        raise HTTPException(status_code=503, detail="server is stopping")
    slots: _ClientSlots = state.clients
    if not slots.try_acquire():
        raise HTTPException(
            status_code=503,
            detail=f"too many MJPEG clients (max {slots.limit})",
            headers={"Retry-After": "5"},
        )
    logger.debug("MJPEG client joined (%d active)", slots.active)
    return _MjpegResponse(_mjpeg_parts(hub, state.stopping), slots)


@video_router.get(
    "/frame.jpg",
    summary="Latest frame",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "The latest decoded frame."},
        503: {"description": "No frame decoded yet."},
    },
)
async def frame_jpg(hub: HubDep) -> Response:
    """The latest decoded frame as a JPEG (503 with a JSON detail before the first)."""
    frame = hub.latest()
    if frame is None:
        raise HTTPException(status_code=503, detail="no frame decoded yet", headers=_NO_STORE)
    headers = {
        **_NO_STORE,
        "X-Frame-Seq": str(frame.seq),
        "X-Frame-Index": str(frame.frame_index),
        "X-Pts-Us": str(frame.pts_us),
    }
    return Response(frame.jpeg, media_type="image/jpeg", headers=headers)


@stats_router.get("/stats", summary="Decoder statistics")
async def stats(request: Request, hub: HubDep) -> dict[str, Any]:
    """Counters, bit rate (kbit/s), frame rate and latency over the sliding window."""
    snapshot = hub.stats.snapshot()
    snapshot["mjpeg_clients"] = request.app.state.clients.active
    return snapshot


@health_router.get("/health", summary="Liveness")
async def health() -> dict[str, str]:
    """Always ``{"status": "ok"}`` while the server answers."""
    return {"status": "ok"}


# -- the app -------------------------------------------------------------------------------------


def create_app(hub: FrameHub, settings: HttpSettings) -> FastAPI:
    """Build the decoder's FastAPI app serving ``hub``.

    Parameters
    ----------
    hub : FrameHub
        Where the decoder publishes frames and statistics.
    settings : HttpSettings
        Title and client limit (host and port are :class:`HttpServer`'s).
    """
    if not isinstance(hub, FrameHub):
        raise TypeError(f"hub must be a FrameHub, got {type(hub).__name__}")
    if not isinstance(settings, HttpSettings):
        raise TypeError(f"settings must be an HttpSettings, got {type(settings).__name__}")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.hub = hub
        app.state.settings = settings
        app.state.viewer_html = _viewer_html(settings.title)
        app.state.clients = _ClientSlots(settings.max_clients)
        app.state.stopping = asyncio.Event()
        app.state.loop = asyncio.get_running_loop()
        try:
            yield
        finally:
            app.state.stopping.set()

    app = FastAPI(
        title=settings.title,
        summary="Live video of the decoded bapcast body-animation stream.",
        lifespan=lifespan,
    )
    app.include_router(viewer_router)
    app.include_router(video_router)
    app.include_router(stats_router)
    app.include_router(health_router)
    return app


# -- running it ----------------------------------------------------------------------------------


class _BackgroundServer(uvicorn.Server):
    """A uvicorn server that leaves signal handling to the main thread."""

    def install_signal_handlers(self) -> None:  # uvicorn < 0.29
        return

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:  # uvicorn >= 0.29
        yield


def _bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; PortInUseError or TransportError on failure."""
    return listen_socket(host, port)


class HttpServer:
    """Runs ``app`` under uvicorn in a background thread.

    Parameters
    ----------
    app : FastAPI
        From :func:`create_app`.
    settings : HttpSettings
        Host, port and shutdown timeout.

    Examples
    --------
    ::

        with HttpServer(create_app(hub, settings), settings) as server:
            logger.info("viewer at %s", server.url)
            stop_event.wait()
    """

    def __init__(self, app: FastAPI, settings: HttpSettings) -> None:
        if not isinstance(settings, HttpSettings):
            raise TypeError(f"settings must be an HttpSettings, got {type(settings).__name__}")
        self._app = app
        self._settings = settings
        self._server: _BackgroundServer | None = None
        self._thread: threading.Thread | None = None
        self._port: int | None = None
        self._error: BaseException | None = None

    @property
    def port(self) -> int:
        """The port listened on (the one picked when ``settings.port`` is 0)."""
        if self._port is None:
            raise RuntimeError("HTTP server not started")
        return self._port

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:8080``."""
        host = self._settings.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    @property
    def running(self) -> bool:
        """True between a successful :meth:`start` and :meth:`stop`."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, timeout: float = 5.0) -> None:
        """Bind, start serving in a background thread and return once it is serving.

        Raises
        ------
        PortInUseError
            The port is taken (also an ``OSError`` with ``errno.EADDRINUSE``).
        TransportError
            The socket cannot be bound otherwise, or the app did not start within ``timeout``.
        """
        if not isinstance(timeout, int | float) or not timeout > 0:
            raise ValueError(f"timeout must be a number > 0, got {timeout!r}")
        if self._thread is not None:
            raise RuntimeError("HTTP server already started")
        sock = _bind(self._settings.host, self._settings.port)
        self._port = sock.getsockname()[1]
        config = uvicorn.Config(
            self._app,
            log_config=None,  # logging is the application's to configure
            access_log=False,
            lifespan="on",
            timeout_graceful_shutdown=self._settings.shutdown_timeout_s,
        )
        server = _BackgroundServer(config)
        self._server = server
        self._error = None
        thread = threading.Thread(
            target=self._run, args=(server, sock), name=f"http-{self._port}", daemon=True
        )
        self._thread = thread
        thread.start()
        deadline = time.monotonic() + timeout
        while not server.started:
            if not thread.is_alive():
                self._thread = None
                raise TransportError(
                    f"HTTP server on port {self._port} failed to start: {self._error!r}"
                ) from self._error
            if time.monotonic() > deadline:
                self.stop()
                raise TransportError(
                    f"HTTP server on port {self._port} did not start in {timeout} s"
                )
            thread.join(0.01)
        logger.info("HTTP server listening on %s", self.url)

    def _run(self, server: uvicorn.Server, sock: socket.socket) -> None:
        try:
            server.run(sockets=[sock])
        except SystemExit as exc:  # uvicorn's way to fail at startup (lifespan failure)
            self._error = exc
            logger.error("HTTP server exited: %r", exc)
        except BaseException as exc:
            self._error = exc
            raise
        finally:
            sock.close()

    def stop(self, timeout: float = 2.0) -> None:
        """End every stream and stop the server; returns within about ``timeout`` seconds."""
        thread, server = self._thread, self._server
        if thread is None or server is None:
            return
        request_shutdown(self._app)
        server.should_exit = True
        thread.join(timeout)
        if thread.is_alive():
            logger.warning("HTTP server did not stop in %.1f s: forcing", timeout)
            server.force_exit = True
            thread.join(1.0)
        if thread.is_alive():
            logger.error("HTTP server thread still alive after stop")
        else:
            logger.info("HTTP server on port %d stopped", self._port)
        self._thread = None
        self._server = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def serve(app: FastAPI, settings: HttpSettings, *, stop_event: threading.Event) -> None:
    """Serve ``app`` until ``stop_event`` is set (e.g. by the main thread's SIGINT handler).

    Blocks the calling thread; the server itself runs in a background thread, so signal handlers
    stay the caller's. A KeyboardInterrupt while waiting stops the server too.
    """
    if not isinstance(stop_event, threading.Event):
        raise TypeError(f"stop_event must be a threading.Event, got {type(stop_event).__name__}")
    with HttpServer(app, settings):
        stop_event.wait()
