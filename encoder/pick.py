"""The ``bapcast pick`` command: click the key points of one centre-view frame in a browser.

The paper picks the key points of the first centre-view frame by hand; this command serves that
frame on a local page (FastAPI + uvicorn, loopback by default) where a person clicks each point,
names its body part (the segment names of :func:`shared.body.body_segments`), zooms, moves,
deletes and undoes, and saves. The server checks the points and writes the key-point file
(``bapcast-keypoints`` version 1, as :func:`encoder.capture.read_keypoints` reads) atomically.

========================  ==========================================================
``GET /``                 the page (``encoder/static/pick.html``, self-contained)
``GET /frame.png``        the frame, lossless
``GET /api/info``         width, height, parts, the current points, view, frame, out
``GET /api/refine``       ``?x=&y=``: the nearest strong corner, sub-pixel (cornerSubPix)
``POST /api/points``      ``{"points": [{"part", "x", "y"}, ...]}``: check and write the file
``POST /api/quit``        stop the server; the command returns 0
========================  ==========================================================

POSTs must be ``application/json`` (so another web site cannot post to the loopback server
with a plain form). The encoder never imports the decoder: the small uvicorn-in-a-thread
pattern of ``decoder/http.py`` is repeated here.
"""

import argparse
import contextlib
import html
import json
import logging
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.errors import ConfigError, InputError, TransportError

if TYPE_CHECKING:  # numpy, OpenCV and FastAPI load when used: `bapcast --help` stays quick
    import numpy as np

log = logging.getLogger(__name__)

FORMAT = "bapcast-keypoints"
VERSION = 1
MIN_ENCODER_POINTS = 6  # encoder.capture.read_keypoints needs at least this many
DEFAULT_HTTP = "127.0.0.1:8090"
_NO_STORE = {"Cache-Control": "no-store"}


def part_names() -> tuple[str, ...]:
    """The body parts a key point can belong to: the body's segment names."""
    from shared.body import body_segments

    return tuple(s.name for s in body_segments())


# ---------------------------------------------------------------------------------------------
# Inputs


def load_frame(path: str | Path, index: int = 0) -> tuple["np.ndarray", str]:
    """Frame ``index`` of a video, an image folder (sorted, as the encoder reads it) or a single
    image: (H, W) grey or (H, W, 3) BGR uint8, and the view's name (the source's name)."""
    import cv2

    from encoder.capture import IMAGE_SUFFIXES

    path = Path(path)
    if index < 0:
        raise ConfigError(f"--frame must be 0 or more, got {index}")
    if not path.exists():
        raise InputError(f"{path}: no such video, image folder or image")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"{path}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        if index >= len(files):
            raise InputError(f"{path}: frame {index} is beyond the end ({len(files)} images)")
        img = _read_image(files[index])
        return img, path.name
    if path.suffix.lower() in IMAGE_SUFFIXES:
        if index != 0:
            raise InputError(f"{path}: frame {index} is beyond the end (a single image)")
        return _read_image(path), path.stem
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(f"{path}: unreadable video")
        # Grab (decode without converting) up to the frame: exact, unlike seeking by index.
        for i in range(index + 1):
            if not cap.grab():
                if i == 0:
                    raise InputError(f"{path}: unreadable video (no frames)")
                raise InputError(f"{path}: frame {index} is beyond the end ({i} frames)")
        ok, img = cap.retrieve()
    finally:
        cap.release()
    if not ok or img is None:
        raise InputError(f"{path}: unreadable video (frame {index} cannot be decoded)")
    return _squeeze(img), path.stem


def _read_image(path: Path) -> "np.ndarray":
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: unreadable image")
    return _squeeze(img)


def _squeeze(img: "np.ndarray") -> "np.ndarray":
    """Grey images as (H, W); colour as (H, W, 3) BGR, uint8."""
    import numpy as np

    if img.dtype != np.uint8:
        raise InputError(f"frame of type {img.dtype} (8-bit images only)")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        img = img[:, :, :3]
        if np.array_equal(img[:, :, 0], img[:, :, 1]) and np.array_equal(img[:, :, 0],
                                                                          img[:, :, 2]):
            img = img[:, :, 0]
    return np.ascontiguousarray(img)


class PointsError(ValueError):
    """Key points that cannot be written: the message names the point and what is wrong."""


def check_points(points: Any, size: tuple[int, int], parts) -> list[dict]:
    """The points as written: ids 0..n-1, x and y rounded to 0.01 px, inside the image, known
    parts. PointsError naming the point otherwise (the caller adds the source)."""
    if not isinstance(points, list):
        raise PointsError("'points' must be a list of {part, x, y}")
    w, h = size
    known = set(parts)
    out = []
    for i, p in enumerate(points):
        if not isinstance(p, dict):
            raise PointsError(f"point {i} must be an object with 'part', 'x' and 'y'")
        x, y, part = p.get("x"), p.get("y"), p.get("part")
        if isinstance(x, bool) or isinstance(y, bool) or not isinstance(x, int | float) \
                or not isinstance(y, int | float):
            raise PointsError(f"point {i} needs numeric 'x' and 'y'")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PointsError(f"point {i} has a non-finite coordinate")
        if not isinstance(part, str) or part not in known:
            raise PointsError(f"point {i}: unknown body part {part!r} "
                             f"(known: {', '.join(parts)})")
        x, y = round(float(x), 2), round(float(y), 2)
        if not (0 <= x < w and 0 <= y < h):
            raise PointsError(f"point {i} ({x:.2f}, {y:.2f}) lies outside the {w}x{h} image")
        out.append({"id": i, "part": part, "x": x, "y": y})
    return out


def read_existing(path: str | Path, size: tuple[int, int], parts) -> dict:
    """A key-point file to edit: its document with checked points (any number, even none)."""
    from encoder.capture import load_keypoint_document

    path = Path(path)
    d = load_keypoint_document(path)
    if d.get("version", VERSION) != VERSION:
        raise InputError(f"{path}: key-point file version {d.get('version')!r} (this bapcast "
                         f"reads version {VERSION})")
    frame = d.get("frame", 0)
    if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
        raise InputError(f"{path}: field 'frame' must be an integer 0 or more, got {frame!r}")
    raw = d.get("points")
    for i, p in enumerate(raw if isinstance(raw, list) else []):
        if isinstance(p, dict) and p.get("frame", frame) != frame:
            raise InputError(f"{path}: point {i} was picked in frame {p.get('frame')!r}, not the "
                             f"file's frame {frame}; bapcast pick edits the points of one frame")
    try:
        points = check_points(raw, size, parts)
    except PointsError as exc:
        raise InputError(f"{path}: {exc}") from None
    return {"view": d.get("view"), "frame": frame, "points": points}


def write_keypoints(path: str | Path, points: list[dict], *, view: str, frame: int) -> Path:
    """Write the key-point file atomically (a temporary file beside it, then a rename); the
    file gets the usual permissions (the umask's), unlike a mkstemp file's 0600."""
    path = Path(path)
    doc = {"format": FORMAT, "version": VERSION, "view": view, "frame": frame, "points": points}
    text = json.dumps(doc, indent=1) + "\n"
    tmp = path.parent / f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def refine_corner(grey: "np.ndarray", x: float, y: float, radius: int = 6
                  ) -> tuple[float, float, float, str] | None:
    """The nearest strong corner within ``radius`` px of (x, y), to sub-pixel: (x, y,
    strength, method), or None where the window is flat.

    Candidates are the local maxima of the Shi-Tomasi measure (the smaller eigenvalue of the
    structure tensor, 5x5) of at least 0.3 of the window's strongest. The nearest one is
    refined by ``cv2.cornerSubPix`` (method ``"cornerSubPix"``) where that settles within 2 px
    on a fixed point, as at a real corner; on texture it wanders or gives up, and the peak of
    the measure is interpolated by a parabola instead (method ``"peak"``).
    """
    import cv2
    import numpy as np

    h, w = grey.shape
    cx, cy = round(x), round(y)
    pad = radius + 4  # so the measure and its maxima are not cut at the window's edge
    x0, x1 = max(cx - pad, 0), min(cx + pad + 1, w)
    y0, y1 = max(cy - pad, 0), min(cy + pad + 1, h)
    if x1 - x0 < 7 or y1 - y0 < 7:
        return None
    eig = cv2.cornerMinEigenVal(np.ascontiguousarray(grey[y0:y1, x0:x1]).astype(np.float32), 5,
                                3)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    near = np.hypot(xx - x, yy - y) <= radius
    strongest = float(eig[near].max()) if near.any() else 0.0
    if strongest < 1e-2:  # flat: no corner to snap to
        return None
    peaks = (eig >= cv2.dilate(eig, np.ones((3, 3), np.uint8))) & near & \
        (eig >= 0.3 * strongest)
    py, px = np.nonzero(peaks)
    k = int(np.argmin(np.hypot(px + x0 - x, py + y0 - y)))
    px, py = int(px[k]), int(py[k])

    def vertex(a: float, b: float, c: float) -> float:  # the parabola's apex through 3 values
        d = a - 2 * b + c
        return float(np.clip(0.5 * (a - c) / d, -0.5, 0.5)) if d < 0 else 0.0

    ex = vertex(*eig[py, px - 1:px + 2]) if 0 < px < eig.shape[1] - 1 else 0.0
    ey = vertex(*eig[py - 1:py + 2, px]) if 0 < py < eig.shape[0] - 1 else 0.0
    peak = (px + x0 + ex, py + y0 + ey)
    pts = np.array([[[px + x0, py + y0]]], np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01)
    sub = cv2.cornerSubPix(grey, pts.copy(), (3, 3), (-1, -1), criteria)
    again = cv2.cornerSubPix(grey, sub.copy(), (3, 3), (-1, -1), criteria)
    moved = math.hypot(*(sub - pts).reshape(2))
    sub = sub.reshape(2)
    # A corner is a fixed point of the refinement; texture is not (it wanders or gives up).
    if 0 < moved <= 2.0 and math.hypot(*(again.reshape(2) - sub)) < 0.05 \
            and 0 <= sub[0] < w and 0 <= sub[1] < h:
        return float(sub[0]), float(sub[1]), float(eig[py, px]), "cornerSubPix"
    return peak[0], peak[1], float(eig[py, px]), "peak"


# ---------------------------------------------------------------------------------------------
# The app


@dataclass
class PickSession:
    """What the page edits: one frame, where it came from, and where the points go."""

    image: "np.ndarray"
    view: str
    frame: int
    source: Path
    out: Path
    points: list[dict] = field(default_factory=list)
    parts: tuple[str, ...] = field(default_factory=part_names)
    saved: int | None = None  # points in the last save, None before one

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]

    @property
    def grey(self) -> "np.ndarray":
        import cv2

        if self.image.ndim == 2:
            return self.image
        return cv2.cvtColor(self.image, cv2.COLOR_BGR2GRAY)


def _page(title: str) -> str:
    text = resources.files("encoder").joinpath("static", "pick.html").read_text(encoding="utf-8")
    return text.replace("{{title}}", html.escape(title))


def create_app(session: PickSession, quit_event: threading.Event | None = None, *,
               allowed_hosts: list[str] | None = None):
    """The FastAPI app of one picking session; ``quit_event`` is set by ``POST /api/quit``.
    With ``allowed_hosts``, requests naming another Host get 400 (against DNS rebinding)."""
    import cv2
    from fastapi import FastAPI, HTTPException, Query, Request
    from fastapi.responses import HTMLResponse, Response
    from starlette.middleware.trustedhost import TrustedHostMiddleware

    ok, png = cv2.imencode(".png", session.image)
    if not ok:
        raise InputError(f"{session.source}: cannot encode the frame as PNG")
    png_bytes = png.tobytes()
    grey = session.grey
    page = _page(f"bapcast pick: {session.view} frame {session.frame}")
    lock = threading.Lock()
    quit_event = quit_event if quit_event is not None else threading.Event()

    app = FastAPI(title="bapcast pick", summary="Pick the key points of one frame by hand.")
    app.state.session = session
    app.state.quit = quit_event
    if allowed_hosts:
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts)

    async def json_body(request: Request) -> Any:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise HTTPException(415, "send the body as application/json")
        try:
            return json.loads(await request.body())
        except ValueError as exc:
            raise HTTPException(400, f"the body is not JSON ({exc})") from None

    @app.get("/", response_class=HTMLResponse, summary="The picking page")
    async def index() -> HTMLResponse:
        return HTMLResponse(page, headers={"Cache-Control": "no-cache"})

    @app.get("/frame.png", summary="The frame", response_class=Response,
             responses={200: {"content": {"image/png": {}}}})
    async def frame_png() -> Response:
        return Response(png_bytes, media_type="image/png", headers=_NO_STORE)

    @app.get("/api/info", summary="Image size, body parts and the current points")
    async def info() -> dict[str, Any]:
        w, h = session.size
        with lock:
            points = [dict(p) for p in session.points]
        return {"width": w, "height": h, "parts": list(session.parts), "points": points,
                "view": session.view, "frame": session.frame, "source": str(session.source),
                "out": str(session.out), "min_points": MIN_ENCODER_POINTS}

    @app.get("/api/refine", summary="Nearest strong corner, sub-pixel")
    async def refine(x: float = Query(...), y: float = Query(...),
                     radius: int = Query(6, ge=2, le=20)) -> dict[str, Any]:
        w, h = session.size
        if not (math.isfinite(x) and math.isfinite(y) and 0 <= x < w and 0 <= y < h):
            raise HTTPException(422, f"({x}, {y}) lies outside the {w}x{h} image")
        found = refine_corner(grey, x, y, radius)
        if found is None:
            return {"found": False, "x": x, "y": y}
        rx, ry, strength, method = found
        return {"found": True, "x": round(rx, 2), "y": round(ry, 2),
                "strength": round(strength, 3), "method": method}

    @app.post("/api/points", summary="Check the points and write the key-point file")
    async def save(request: Request) -> dict[str, Any]:
        body = await json_body(request)
        raw = body.get("points") if isinstance(body, dict) else None
        if raw is None:
            raise HTTPException(422, "send {\"points\": [{\"part\", \"x\", \"y\"}, ...]}")
        try:
            points = check_points(raw, session.size, session.parts)
        except PointsError as exc:
            raise HTTPException(422, str(exc)) from None
        if not points:
            raise HTTPException(422, "no key points: click at least one before saving")
        with lock:
            try:
                path = write_keypoints(session.out, points, view=session.view,
                                       frame=session.frame)
            except OSError as exc:
                raise HTTPException(500, f"{session.out}: cannot write ({exc})") from None
            session.points = points
            session.saved = len(points)
        log.info("saved %d key points to %s", len(points), path)
        reply: dict[str, Any] = {"path": str(path.resolve()), "count": len(points)}
        if len(points) < MIN_ENCODER_POINTS:
            reply["warning"] = (f"the encoder needs at least {MIN_ENCODER_POINTS} key points; "
                                f"this file has {len(points)}")
        return reply

    @app.post("/api/quit", summary="Stop the server")
    async def quit_(request: Request) -> dict[str, Any]:
        await json_body(request)
        quit_event.set()
        return {"stopping": True, "saved": session.saved}

    return app


# ---------------------------------------------------------------------------------------------
# Running it (the pattern of decoder/http.py, repeated: the encoder never imports the decoder)


def parse_http(address: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ConfigError naming the option when malformed."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--http must be HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


def _bind(host: str, port: int) -> socket.socket:
    """A listening socket on host:port; ConfigError naming the address when it cannot be."""
    from shared.net import PortInUseError, listen_socket

    try:
        return listen_socket(host, port, backlog=64)
    except PortInUseError:
        raise ConfigError(f"--http {host}:{port}: port in use; pick another with "
                          f"--http") from None
    except TransportError as exc:
        raise ConfigError(f"--http {host}:{port}: {exc}") from None


def _server_class():
    import uvicorn

    class BackgroundServer(uvicorn.Server):
        """A uvicorn server that leaves signal handling to the main thread."""

        def install_signal_handlers(self) -> None:  # uvicorn < 0.29
            return

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:  # uvicorn >= 0.29
            yield

    return BackgroundServer


class _Server:
    """uvicorn serving ``app`` in a daemon thread on an already bound socket."""

    def __init__(self, app, sock: socket.socket) -> None:
        import uvicorn

        config = uvicorn.Config(app, log_config=None, access_log=False, lifespan="on",
                                timeout_graceful_shutdown=1.0)
        self.server = _server_class()(config)
        self.sock = sock
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="bapcast-pick-http", daemon=True)

    def _run(self) -> None:
        try:
            self.server.run(sockets=[self.sock])
        except SystemExit as exc:  # uvicorn's way to fail at startup
            self.error = exc
            log.error("HTTP server exited: %r", exc)
        except Exception as exc:
            self.error = exc
            log.exception("HTTP server failed")
        finally:
            self.sock.close()

    def start(self, timeout: float = 5.0) -> None:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive():
                raise ConfigError(f"HTTP server failed to start: {self.error!r}")
            if time.monotonic() > deadline:
                self.stop()
                raise ConfigError(f"HTTP server did not start in {timeout} s")
            self.thread.join(0.01)

    def stop(self, timeout: float = 3.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.server.force_exit = True
            self.thread.join(1.0)


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` while inside (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        stop.set()

    for s in previous:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


# ---------------------------------------------------------------------------------------------
# The command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("view", metavar="VIEW",
                   help="the centre camera: a video, an image folder or a single image")
    p.add_argument("--out", "-o", required=True,
                   help="key-point file (JSON) to write on Save")
    p.add_argument("--frame", type=int, default=None,
                   help="frame index to pick on (default: the --existing file's, else 0)")
    p.add_argument("--http", default=DEFAULT_HTTP,
                   help=f"address HOST:PORT to serve the page on (default {DEFAULT_HTTP})")
    p.add_argument("--existing", metavar="FILE",
                   help="key-point file to load and edit (e.g. the one --out names)")
    p.add_argument("--view-name", help="the file's 'view' field (default: the source's name)")


def prepare(args) -> PickSession:
    """The session of the command's arguments, every input checked (no server yet)."""
    parts = part_names()
    out = Path(args.out)
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the key-point file to write")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: the folder {out.parent} does not exist")
    existing = None
    frame = args.frame
    if getattr(args, "existing", None):
        # The frame is the file's unless --frame names one.
        peek = _peek_frame(args.existing) if frame is None else frame
        image, name = load_frame(args.view, peek)
        existing = read_existing(args.existing, (image.shape[1], image.shape[0]), parts)
        if existing["frame"] != peek:
            log.warning("%s: was picked on frame %d, now on frame %d", args.existing,
                        existing["frame"], peek)
        frame = peek
        if existing["view"] not in (None, name, getattr(args, "view_name", None)):
            log.warning("%s: was picked on view %r, now on %r", args.existing, existing["view"],
                        name)
    else:
        frame = 0 if frame is None else frame
        image, name = load_frame(args.view, frame)
    view = getattr(args, "view_name", None) or name
    return PickSession(image=image, view=view, frame=frame, source=Path(args.view), out=out,
                       points=existing["points"] if existing else [], parts=parts)


def _peek_frame(path: str | Path) -> int:
    """The 'frame' of a key-point file, 0 when it cannot tell (read_existing reports errors)."""
    try:
        frame = json.loads(Path(path).read_text(encoding="utf-8")).get("frame", 0)
    except (OSError, ValueError, AttributeError):
        return 0
    return frame if isinstance(frame, int) and not isinstance(frame, bool) and frame >= 0 else 0


def run(args, *, on_ready: Callable[[str], None] | None = None) -> int:
    """Serve the page until Done (``POST /api/quit``), SIGINT or SIGTERM; 0 then."""
    session = prepare(args)
    host, port = parse_http(args.http)
    stop = threading.Event()
    loopback = host in ("127.0.0.1", "localhost")
    app = create_app(session, stop, allowed_hosts=["127.0.0.1", "localhost"] if loopback else None)
    server = _Server(app, _bind(host, port))
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    shown = f"[{shown}]" if ":" in shown else shown
    url = f"http://{shown}:{server.sock.getsockname()[1]}/"
    w, h = session.size
    with _stop_on_signals(stop):
        server.start()
        print(f"pick key points of {session.source} frame {session.frame} ({w}x{h}) at {url}  "
              f"(Done in the page or Ctrl-C stops)", flush=True)
        if on_ready is not None:
            on_ready(url)
        try:
            while not stop.wait(0.2):
                if not server.thread.is_alive():
                    break
        except KeyboardInterrupt:  # a SIGINT outside the handler's reach (not the main thread)
            stop.set()
        finally:
            server.stop()
    if not stop.is_set():
        log.error("the HTTP server stopped unexpectedly: %r", server.error)
        return 1
    if session.saved is None:
        print(f"stopped; nothing saved to {session.out}", flush=True)
    else:
        print(f"stopped; {session.saved} key points saved to {session.out}", flush=True)
    return 0
