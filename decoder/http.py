"""The decoder's HTTP service: a viewer page, the live MJPEG stream, the latest frame and stats.

``create_app(hub, settings, views)`` builds the FastAPI app (nothing is built at import time);
the hub, the view selector and the per-app resources (client slots, the shutdown event, the
recording lock) are put on ``app.state`` by the lifespan. One router per resource:

===========================  =======================================================
``GET /``                    viewer page (MJPEG ``<img>``, stats panel polling ``/stats``,
                             the view chooser)
``GET /video.mjpg``          ``multipart/x-mixed-replace; boundary=frame`` stream, 503 past
                             ``max_clients``
``GET /frame.jpg``           the latest frame, 503 before the first
``GET /recording.mp4``       ``?seconds=N``: the last N seconds as H.264 MP4 (PyAV, libx264)
``GET|POST /view``           the current view and the views offered; choose one
``GET /stats``               :meth:`decoder.hub.Stats.snapshot`, ``mjpeg_clients``, ``recording``
``GET /health``              ``{"status": "ok"}`` (never needs the token)
``GET /docs``                OpenAPI docs (``/openapi.json``)
===========================  =======================================================

Access: when ``HttpSettings.token`` is set every route but ``/health`` needs it, as
``Authorization: Bearer <token>`` or as a ``?token=<token>`` query parameter (what a browser
can do: open ``/?token=<token>`` and the viewer page passes it on to its own requests, the
docs page to ``/openapi.json``); 401 otherwise. Every frame carries ``X-Capture-Time`` (the
encoder's wall-clock capture time) for latency measurement.

Limits: ``max_clients`` MJPEG streams (503 past it), ``max_connections`` concurrent
connections in all (uvicorn's ``limit_concurrency``, 503 past it), request bodies of at most
``max_body_bytes`` (413), request headers of at most 16 KiB (h11's default), one recording
encode at a time (429 while one runs), recordings no longer than the hub's ring.

:class:`HttpServer` runs uvicorn in a background thread without touching signal handlers (the
decoder's main thread owns SIGINT/SIGTERM), binds the socket itself so a taken port fails at once
with :class:`PortInUseError`, and stops within about two seconds even with MJPEG clients
connected: :func:`request_shutdown` ends every stream before uvicorn waits for connections.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import html
import io
import logging
import math
import socket
import threading
import time
from collections.abc import AsyncIterator, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from importlib import resources
from typing import Annotated, Any, Self
from urllib.parse import parse_qs, quote

import uvicorn
from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Query, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from decoder.hub import Frame, FrameHub
from decoder.view import ViewSelector
from shared.errors import TransportError
from shared.net import PortInUseError, listen_socket

logger = logging.getLogger(__name__)

__all__ = [
    "BOUNDARY",
    "HttpServer",
    "HttpSettings",
    "PortInUseError",
    "create_app",
    "encode_mp4",
    "request_shutdown",
    "serve",
]

BOUNDARY = "frame"
MJPEG_MEDIA_TYPE = f"multipart/x-mixed-replace; boundary={BOUNDARY}"
_DELIMITER = f"\r\n--{BOUNDARY}\r\n".encode("ascii")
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
    token : str or None
        Bearer token every route but ``/health`` requires when set (8..256 printable ASCII
        characters without spaces).
    max_connections : int
        Most concurrent connections (uvicorn's ``limit_concurrency``); more get 503.
    max_body_bytes : int
        Largest request body accepted (413 past it).
    """

    host: str = "127.0.0.1"
    port: int = 8080
    title: str = "bapcast decoder"
    max_clients: int = 16
    shutdown_timeout_s: float = 1.0
    token: str | None = None
    max_connections: int = 256
    max_body_bytes: int = 16384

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
        if self.token is not None and (
            not isinstance(self.token, str)
            or not 8 <= len(self.token) <= 256
            or not all(33 <= ord(c) <= 126 for c in self.token)
        ):
            raise ValueError("token must be 8..256 printable ASCII characters without spaces")
        for name in ("max_connections", "max_body_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.max_connections <= self.max_clients:
            raise ValueError(
                f"max_connections ({self.max_connections}) must exceed max_clients "
                f"({self.max_clients})"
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


_OPEN_PATHS = frozenset({"/health"})


def _token_ok(scope: Scope, token: str) -> bool:
    """Whether the request carries ``token`` (Bearer header or ``token`` query parameter)."""
    expected = token.encode("ascii")
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, given = value.partition(b" ")
            if scheme.lower() == b"bearer" and hmac.compare_digest(given.strip(), expected):
                return True
    query = scope.get("query_string", b"").decode("latin-1")
    if "token=" in query:
        for given in parse_qs(query).get("token", ()):
            if hmac.compare_digest(given.encode("latin-1", "replace"), expected):
                return True
    return False


class _Guard:
    """ASGI middleware: the bearer token (every path but ``/health``) and the body size limit."""

    def __init__(self, app: ASGIApp, token: str | None, max_body_bytes: int) -> None:
        self.app = app
        self.token = token
        self.max_body = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.token is not None and scope["path"] not in _OPEN_PATHS \
                and not _token_ok(scope, self.token):
            await JSONResponse(
                {"detail": "missing or wrong token"}, status_code=401,
                headers={"WWW-Authenticate": 'Bearer realm="bapcast"'},
            )(scope, receive, send)
            return
        length = None
        chunked = False
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                length = int(value) if value.isdigit() else -1
            elif name == b"transfer-encoding":
                chunked = b"chunked" in value.lower()
        if length is not None and (length < 0 or length > self.max_body):
            await self._too_large(scope, receive, send)
            return
        if chunked:  # no length given: read it here, bounded, and replay it
            body = bytearray()
            while True:
                message = await receive()
                if message["type"] != "http.request":
                    return
                body += message.get("body", b"")
                if len(body) > self.max_body:
                    await self._too_large(scope, receive, send)
                    return
                if not message.get("more_body", False):
                    break
            replayed = False

            async def replay() -> Message:
                nonlocal replayed
                if not replayed:
                    replayed = True
                    return {"type": "http.request", "body": bytes(body), "more_body": False}
                return await receive()

            await self.app(scope, replay, send)
            return
        await self.app(scope, receive, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        await JSONResponse(
            {"detail": f"request body larger than {self.max_body} bytes"}, status_code=413
        )(scope, receive, send)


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


def _views(request: Request) -> ViewSelector:
    views = request.app.state.views
    if views is None:
        raise HTTPException(status_code=404, detail="this decoder offers no view choice")
    return views


HubDep = Annotated[FrameHub, Depends(_hub)]
ViewsDep = Annotated[ViewSelector, Depends(_views)]


# -- routers, one per resource -------------------------------------------------------------------

viewer_router = APIRouter(tags=["viewer"])
video_router = APIRouter(tags=["video"])
recording_router = APIRouter(tags=["recording"])
view_router = APIRouter(tags=["view"])
stats_router = APIRouter(tags=["stats"])
health_router = APIRouter(tags=["health"])
docs_router = APIRouter(include_in_schema=False)


@viewer_router.get("/", response_class=HTMLResponse, summary="Viewer page")
async def viewer(request: Request) -> HTMLResponse:
    """The live MJPEG stream and a stats panel polling ``/stats`` once a second."""
    return HTMLResponse(request.app.state.viewer_html, headers={"Cache-Control": "no-cache"})


def _capture(frame: Frame) -> str:
    return "" if frame.capture_time is None else f"{frame.capture_time:.6f}"


def _part(frame: Frame) -> bytes:
    """One part: headers, the JPEG, then the next part's delimiter at once (a browser shows a
    part when it sees the delimiter after it; sent later, every frame would wait for the next).
    """
    header = (
        "Content-Type: image/jpeg\r\n"
        f"Content-Length: {frame.size}\r\n"
        f"X-Frame-Index: {frame.frame_index}\r\n"
        f"X-Pts-Us: {frame.pts_us}\r\n"
        f"X-Capture-Time: {_capture(frame)}\r\n"
        "\r\n"
    ).encode("ascii")
    return header + frame.jpeg + _DELIMITER


class _PartCache:
    """The latest frame's multipart part, built once for every MJPEG client (event loop only)."""

    def __init__(self) -> None:
        self.seq = -1
        self.part = b""

    def get(self, frame: Frame) -> bytes:
        if frame.seq != self.seq:
            self.seq, self.part = frame.seq, _part(frame)
        return self.part


async def _mjpeg_parts(
    hub: FrameHub, stopping: asyncio.Event, parts: _PartCache | None = None
) -> AsyncIterator[bytes]:
    """Yield one multipart part per new frame until shutdown or hub close.

    A client disconnect cancels this generator (Starlette listens for ``http.disconnect``) or
    makes the next send fail; either way it ends.
    """
    stop_task = asyncio.ensure_future(stopping.wait())
    seq = 0
    yield _DELIMITER[2:]  # the first delimiter; every part ends with the next one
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
            yield _part(frame) if parts is None else parts.get(frame)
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
    return _MjpegResponse(_mjpeg_parts(hub, state.stopping, state.parts), slots)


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
        "X-Capture-Time": _capture(frame),
    }
    return Response(frame.jpeg, media_type="image/jpeg", headers=headers)


def encode_mp4(frames: Sequence[Frame], *, crf: int = 23, preset: str = "veryfast") -> bytes:
    """H.264 MP4 of JPEG ``frames`` (oldest first) timed by when they were published.

    Frames of another size than the newest are skipped; odd sizes are cropped to even ones
    (yuv420p). Timestamps are milliseconds since the first frame, strictly increasing.
    """
    import av
    import cv2
    import numpy as np

    if not frames:
        raise ValueError("frames must not be empty")
    images = []
    for frame in frames:
        image = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is not None:
            images.append((frame.published_at, image))
    if not images:
        raise ValueError("no frame could be decoded")
    height, width = images[-1][1].shape[:2]
    images = [(t, im) for t, im in images if im.shape[:2] == (height, width)]
    width, height = width - width % 2, height - height % 2
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as container:
        span = images[-1][0] - images[0][0]
        rate = round((len(images) - 1) / span) if span > 0 else 25
        stream = container.add_stream("libx264", rate=max(1, min(rate, 120)))
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = Fraction(1, 1000)
        stream.options = {"crf": str(crf), "preset": preset, "threads": "2"}
        t0, last = images[0][0], -1
        for t, image in images:
            pts = max(round((t - t0) * 1000), last + 1)
            last = pts
            video = av.VideoFrame.from_ndarray(image[:height, :width], format="bgr24")
            video.pts = pts
            video.time_base = stream.codec_context.time_base
            for packet in stream.encode(video):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return buf.getvalue()


@recording_router.get(
    "/recording.mp4",
    summary="Recent video as MP4",
    response_class=Response,
    responses={
        200: {"content": {"video/mp4": {}}, "description": "The last N seconds, H.264 in MP4."},
        429: {"description": "Another recording is being encoded."},
        503: {"description": "Nothing recorded yet."},
    },
)
async def recording_mp4(
    request: Request,
    hub: HubDep,
    seconds: Annotated[float, Query(gt=0, le=3600, description="How many seconds back")] = 10.0,
) -> Response:
    """The last ``seconds`` of decoded video (at most the ring's span) as H.264 MP4."""
    limit = hub.record_seconds
    if seconds > limit:
        raise HTTPException(
            status_code=422, detail=f"seconds must be at most {limit:g} (the recording ring)"
        )
    frames = hub.recent(seconds)
    if not frames:
        raise HTTPException(status_code=503, detail="nothing recorded yet", headers=_NO_STORE)
    lock: asyncio.Lock = request.app.state.recording_lock
    if lock.locked():
        raise HTTPException(
            status_code=429, detail="a recording is being encoded", headers={"Retry-After": "2"}
        )
    async with lock:
        data = await asyncio.to_thread(encode_mp4, frames)
    headers = {
        **_NO_STORE,
        "Content-Disposition": 'inline; filename="recording.mp4"',
        "X-Frames": str(len(frames)),
        "X-Duration-S": f"{frames[-1].published_at - frames[0].published_at:.3f}",
    }
    return Response(data, media_type="video/mp4", headers=headers)


@view_router.get("/view", summary="Views")
async def get_view(views: ViewsDep) -> dict[str, Any]:
    """The current view, every view offered (the rig's cameras and ``orbit``) and the orbit's
    limits."""
    return views.describe()


@view_router.post(
    "/view",
    summary="Choose the view",
    responses={422: {"description": "Not a view, or an orbit parameter out of range."}},
)
async def post_view(
    views: ViewsDep,
    choice: Annotated[
        dict[str, Any],
        Body(
            examples=[{"name": "left"},
                      {"name": "orbit", "azimuth_deg": 45, "elevation_deg": 20,
                       "distance_m": 4}],
        ),
    ],
) -> dict[str, Any]:
    """Render from ``name`` from now on (for every viewer); for ``orbit`` also
    ``azimuth_deg``, ``elevation_deg`` and ``distance_m``."""
    allowed = {"name", "azimuth_deg", "elevation_deg", "distance_m"}
    unknown = sorted(set(choice) - allowed)
    if unknown or "name" not in choice:
        raise HTTPException(
            status_code=422, detail=f"give name and optionally {sorted(allowed - {'name'})}; "
                                    f"unknown {unknown}"
        )
    try:
        views.select(**choice)
    except (TypeError, ValueError) as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    return views.describe()


@stats_router.get("/stats", summary="Decoder statistics")
async def stats(request: Request, hub: HubDep) -> dict[str, Any]:
    """Counters, bit rate (kbit/s), frame rate and latency over the sliding window."""
    snapshot = hub.stats.snapshot()
    snapshot["mjpeg_clients"] = request.app.state.clients.active
    snapshot["recording"] = hub.recording_info()
    views = request.app.state.views
    snapshot["view"] = None if views is None else views.current.name
    return snapshot


@health_router.get("/health", summary="Liveness")
async def health() -> dict[str, str]:
    """Always ``{"status": "ok"}`` while the server answers."""
    return {"status": "ok"}


@docs_router.get("/docs")
async def docs(request: Request) -> HTMLResponse:
    """Swagger UI, pointed at ``/openapi.json`` with the request's token passed on."""
    token = request.query_params.get("token")
    url = "openapi.json" + (f"?token={quote(token, safe='')}" if token else "")
    return get_swagger_ui_html(openapi_url=url, title=f"{request.app.title} - API docs")


# -- the app -------------------------------------------------------------------------------------


def create_app(
    hub: FrameHub, settings: HttpSettings, views: ViewSelector | None = None
) -> FastAPI:
    """Build the decoder's FastAPI app serving ``hub``.

    Parameters
    ----------
    hub : FrameHub
        Where the decoder publishes frames and statistics.
    settings : HttpSettings
        Title, token and limits (host and port are :class:`HttpServer`'s).
    views : ViewSelector or None
        The views ``/view`` offers and chooses (None: ``/view`` answers 404).
    """
    if not isinstance(hub, FrameHub):
        raise TypeError(f"hub must be a FrameHub, got {type(hub).__name__}")
    if not isinstance(settings, HttpSettings):
        raise TypeError(f"settings must be an HttpSettings, got {type(settings).__name__}")
    if views is not None and not isinstance(views, ViewSelector):
        raise TypeError(f"views must be a ViewSelector or None, got {type(views).__name__}")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.hub = hub
        app.state.settings = settings
        app.state.viewer_html = _viewer_html(settings.title)
        app.state.clients = _ClientSlots(settings.max_clients)
        app.state.views = views
        app.state.recording_lock = asyncio.Lock()
        app.state.parts = _PartCache()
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
        docs_url=None,  # docs_router's, which passes the token on
        redoc_url=None,
    )
    app.include_router(viewer_router)
    app.include_router(video_router)
    app.include_router(recording_router)
    app.include_router(view_router)
    app.include_router(stats_router)
    app.include_router(health_router)
    app.include_router(docs_router)
    app.add_middleware(_Guard, token=settings.token, max_body_bytes=settings.max_body_bytes)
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
            limit_concurrency=self._settings.max_connections,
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
