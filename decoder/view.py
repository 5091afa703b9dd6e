"""The decoder's picture: the BDP body posed by BAP values, seen from a chosen view, as JPEG.

Three stages in three threads, each handing only its newest result to the next (a stage that
is busy makes the one before it drop, never queue):

1. the caller (the decoder thread) poses the body — BAP values → FK → linear blend skinning of
   the one BDP-customised mesh → vertex normals — and :meth:`FramePipeline.submit`\\ s it;
2. the render thread owns the OpenGL (OSMesa) context: it writes the posed vertices into the
   body's vertex buffer in place and renders the body alone (unlit, Gouraud-shaded by
   :meth:`shared.render.Renderer.vertex_shade`) next to the cached background of the current
   view (:meth:`shared.render.Renderer.render_layers`);
3. the JPEG thread composites the layers by depth (:func:`shared.render.composite`), encodes
   with ``cv2.imencode`` and publishes to the :class:`decoder.hub.FrameHub`, whose HTTP clients
   again only ever get the latest frame.

The view is any camera of the rig (``--rig``; by default the studio's three cameras, 0.4 m
apart at 4 m) or a free orbit around the body (azimuth, elevation, distance), chosen at run time
through :class:`ViewSelector` (``GET/POST /view``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any, Self

import numpy as np

from protocol.bdp import Bdp
from shared.camera import Camera, Rig, look_at

log = logging.getLogger(__name__)

__all__ = [
    "ORBIT",
    "BodyPoser",
    "FramePipeline",
    "ViewSelector",
    "Viewpoint",
    "body_textures",
    "default_rig",
    "fit_camera",
    "orbit_camera",
]

ORBIT = "orbit"
"""Name of the free-orbit view (every other view is a rig camera)."""

ORBIT_TARGET = (0.0, 0.9, 0.0)  # metres: the middle of the body standing at the origin
ORBIT_LIMITS = {"azimuth_deg": (-180.0, 180.0), "elevation_deg": (-10.0, 80.0),
                "distance_m": (1.0, 12.0)}


def default_rig(width: int = 640, height: int = 480) -> Rig:
    """The studio's trinocular rig (``left``, ``centre``, ``right``: 0.4 m apart, 1 m high,
    4 m from the walk path, looking at (0, 0.9, 0); focal length 760 px at 640 wide)."""
    f = 760.0 * width / 640.0
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    cams = tuple(look_at(name, (dx * 0.4, 1.0, 4.0), ORBIT_TARGET, K=K, size=(width, height))
                 for name, dx in (("left", -1.0), ("centre", 0.0), ("right", 1.0)))
    return Rig(cams, centre=1, metadata={"source": "bapcast studio (decoder default)"})


def fit_camera(camera: Camera, width: int, height: int) -> Camera:
    """``camera`` resampled to a ``width`` x ``height`` image (K scaled per axis, pixel centres
    kept at integers; distortion dropped: the renderer draws a pinhole)."""
    w, h = camera.size
    sx, sy = width / w, height / h
    K = camera.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Camera(camera.name, K, np.zeros(5), camera.R, camera.t, (width, height))


def orbit_camera(azimuth_deg: float, elevation_deg: float, distance_m: float, *,
                 width: int, height: int, target=ORBIT_TARGET) -> Camera:
    """A camera on a sphere around ``target``: azimuth 0 in front of the body (+Z), positive
    towards the body's left (+X), elevation up from the horizon; focal length 760 px at 640."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    target = np.asarray(target, dtype=float)
    position = target + distance_m * np.array([math.sin(az) * math.cos(el), math.sin(el),
                                               math.cos(az) * math.cos(el)])
    f = 760.0 * width / 640.0
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return look_at(ORBIT, position, target, K=K, size=(width, height))


@dataclass(frozen=True)
class Viewpoint:
    """A chosen view: a rig camera by ``name``, or ``name == "orbit"`` with its angles."""

    name: str
    azimuth_deg: float = 0.0
    elevation_deg: float = 10.0
    distance_m: float = 4.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty str, got {self.name!r}")
        for key, (lo, hi) in ORBIT_LIMITS.items():
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value) or not lo <= value <= hi:
                raise ValueError(f"{key} must be a number in [{lo}, {hi}], got {value!r}")
            object.__setattr__(self, key, float(value))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ViewSelector:
    """The current view of the decoder, chosen by HTTP clients, read by the render thread.

    Parameters
    ----------
    rig : Rig
        The cameras offered as views (rendered at ``width`` x ``height`` whatever their size).
    width, height : int
        The rendered image size.
    initial : str or None
        Name of the first view (default: the rig's centre camera).
    """

    def __init__(self, rig: Rig, width: int, height: int, *, initial: str | None = None) -> None:
        if not isinstance(rig, Rig):
            raise TypeError(f"rig must be a Rig, got {type(rig).__name__}")
        self.width, self.height = int(width), int(height)
        self._cameras = {c.name: fit_camera(c, self.width, self.height) for c in rig.cameras}
        if ORBIT in self._cameras:
            raise ValueError(f"a rig camera may not be called {ORBIT!r}")
        self._lock = threading.Lock()
        self._version = 0
        first = rig.cameras[rig.centre].name if initial is None else initial
        self._current = self._check(Viewpoint(first))
        self._camera = self._make(self._current)

    @property
    def names(self) -> tuple[str, ...]:
        """Every view: the rig's cameras in rig order, then ``"orbit"``."""
        return (*self._cameras, ORBIT)

    def _check(self, view: Viewpoint) -> Viewpoint:
        if view.name not in self.names:
            raise ValueError(f"view must be one of {list(self.names)}, got {view.name!r}")
        return view

    def _make(self, view: Viewpoint) -> Camera:
        if view.name == ORBIT:
            return orbit_camera(view.azimuth_deg, view.elevation_deg, view.distance_m,
                                width=self.width, height=self.height)
        return self._cameras[view.name]

    def select(self, name: str, **orbit: float) -> Viewpoint:
        """Make ``name`` the current view (orbit angles as keyword arguments for ``"orbit"``);
        ``ValueError`` naming the argument when it is not a view or out of range."""
        view = self._check(Viewpoint(name, **orbit))
        camera = self._make(view)
        with self._lock:
            self._current, self._camera = view, camera
            self._version += 1
        log.info("view: %s", view)
        return view

    @property
    def current(self) -> Viewpoint:
        with self._lock:
            return self._current

    def camera(self) -> Camera:
        """The camera of the current view (``width`` x ``height``)."""
        with self._lock:
            return self._camera

    def describe(self) -> dict[str, Any]:
        """What ``GET /view`` serves: the current view, every view and the orbit's limits."""
        with self._lock:
            current = self._current.to_dict()
        return {"current": current,
                "views": [{"name": n, "kind": "orbit" if n == ORBIT else "rig"}
                          for n in self.names],
                "orbit_limits": {k: list(v) for k, v in ORBIT_LIMITS.items()},
                "size": [self.width, self.height]}


def body_textures(seed: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The decoder's default body atlas (clothing-like tint), floor and wall textures, uint8."""
    from shared.body import noise_texture

    grey = noise_texture(1280, seed=seed, scales=(2.0, 6.0), contrast=0.35)
    tex = np.stack([grey * 0.55 + 40, grey * 0.75 + 30, grey * 0.95 + 20], -1)
    floor = np.stack([noise_texture(256, seed=seed + 1, contrast=0.2)] * 3, -1) * [0.8, 0.78, 0.72]
    wall = np.stack([noise_texture(256, seed=seed + 2, contrast=0.15)] * 3, -1) * [0.55, 0.6, 0.7]
    return (np.clip(tex, 0, 255).astype(np.uint8), floor.astype(np.uint8),
            wall.astype(np.uint8))


class BodyPoser:
    """The BDP-customised body mesh and its posing (no OpenGL; safe in any one thread).

    Segment lengths come from the BDP's joint centres; girths scale with the skeleton's size
    and by the BDP's girths (per segment, see :func:`shared.body.body_segments`), or by
    ``girths`` where given (which wins). Segments the girths do not name (or unknown to this
    body) keep the generic radii.
    """

    def __init__(self, bdp: Bdp | None = None, *, girths: Mapping[str, float] | None = None
                 ) -> None:
        self.set_bdp(bdp, girths=girths)

    def set_bdp(self, bdp: Bdp | None, *, girths: Mapping[str, float] | None = None) -> None:
        from shared.body import build_body
        from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX

        centres = DEFAULT_CENTRES.copy()
        if bdp is not None:
            for name, c in zip(bdp.joint_names, bdp.centres, strict=True):
                if name in JOINT_INDEX:
                    centres[JOINT_INDEX[name]] = c
        if girths is None and bdp is not None and bdp.girths is not None:
            from shared.body import SEGMENT_NAMES

            girths = {k: v for k, v in bdp.girths if k in SEGMENT_NAMES}
        self.centres = centres
        self.body = build_body(centres, girths=girths or None)

    def pose(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posed vertices (V, 3) and unit normals (V, 3), float32, from BAP values (296,) in BAP
        units."""
        from shared.body import body_normals, skin
        from shared.skeleton import bap_units_to_si, baps_to_pose_batch, forward_kinematics

        rots, trans = baps_to_pose_batch(bap_units_to_si(np.asarray(values)))
        pos, glob = forward_kinematics(rots, trans, self.centres)
        v = skin(self.body, pos, glob).astype(np.float32)
        return v, body_normals(self.body, v).astype(np.float32)


@dataclass
class _Job:
    frame_index: int
    pts_us: int
    capture_time: float | None
    submitted: float
    vertices: np.ndarray | None = None
    normals: np.ndarray | None = None
    body: Any = None  # the BodyMesh posed (a new one after set_bdp: new uv)
    layers: tuple | None = None


class _Slot:
    """A one-item mailbox: ``put`` replaces what is there (returns True when it dropped one)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: _Job | None = None
        self._closed = False

    def put(self, item: _Job) -> bool:
        with self._cond:
            dropped = self._item is not None
            self._item = item
            self._cond.notify()
            return dropped

    def take(self, timeout: float = 0.2) -> _Job | None:
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            self._cond.notify_all()  # wakes wait_empty()
            return item

    def wait_empty(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._item is None or self._closed, timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class FramePipeline:
    """Pose → render → JPEG in three threads, newest-only between stages (see the module doc).

    Parameters
    ----------
    publish : callable
        ``publish(jpeg, frame_index=..., pts_us=..., capture_time=...)``, e.g.
        :meth:`decoder.hub.FrameHub.publish`; called from the JPEG thread.
    views : ViewSelector
        Where the render thread reads the current camera each frame.
    jpeg_quality : int
        1..100.
    lighting : str
        ``"vertex"`` (default: Gouraud shading on the CPU, the body rendered unlit; mean
        difference from the PBR shader under one grey level) or ``"pbr"`` (pyrender's per-pixel
        shader, about 3x slower on llvmpipe).
    """

    def __init__(self, publish: Callable[..., Any], views: ViewSelector, *,
                 jpeg_quality: int = 85, lighting: str = "vertex",
                 textures: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        if not isinstance(views, ViewSelector):
            raise TypeError(f"views must be a ViewSelector, got {type(views).__name__}")
        if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int) \
                or not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an int in 1..100, got {jpeg_quality!r}")
        if lighting not in ("vertex", "pbr"):
            raise ValueError(f"lighting must be 'vertex' or 'pbr', got {lighting!r}")
        self._publish = publish
        self.views = views
        self.quality = jpeg_quality
        self.lighting = lighting
        self._textures = textures
        self.poser = BodyPoser()
        # (atlas, baked) for the render thread to apply; a baked atlas (taken from cameras,
        # the lighting in it) is drawn unlit.
        self._pending_texture: tuple[np.ndarray, bool] | None = None
        self._custom_texture = False
        self._poser_lock = threading.Lock()
        self._to_render = _Slot()
        self._to_jpeg = _Slot()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._count_lock = threading.Lock()
        self.submitted = 0
        self.rendered = 0
        self.published = 0
        self.dropped_before_render = 0
        self.dropped_before_jpeg = 0
        self.render_ms: list[float] = []  # the last few hundred, for the bench
        self.jpeg_ms: list[float] = []
        self._threads = [threading.Thread(target=self._guard, args=(self._render_loop,),
                                          name="decoder-render", daemon=True),
                         threading.Thread(target=self._guard, args=(self._jpeg_loop,),
                                          name="decoder-jpeg", daemon=True)]

    # -- control ---------------------------------------------------------------------------------

    def start(self, timeout: float = 30.0) -> Self:
        """Start both threads; returns once the renderer is built (RuntimeError if it fails)."""
        for t in self._threads:
            t.start()
        if not self._ready.wait(timeout) or self._error is not None:
            self.close()
            raise RuntimeError(f"decoder renderer failed to start: {self._error!r}")
        return self

    def set_bdp(self, bdp: Bdp | None, *, girths: Mapping[str, float] | None = None,
                texture: np.ndarray | None = None) -> None:
        """Customise the body: segment lengths from the BDP's centres, its girths (``girths``
        wins) and its texture. A texture the BDP carries was taken from the cameras with the
        light in it and is drawn unlit; ``texture`` (H, W[, 3]) uint8 is a cloth the decoder's
        lights shade, and wins over the BDP's. With neither, a body that had a texture gets
        the decoder's own cloth back."""
        poser = BodyPoser(bdp, girths=girths)
        pending = None
        if texture is not None:
            pending = (np.asarray(texture, dtype=np.uint8), False)
        elif bdp is not None and bdp.texture is not None:
            pending = (bdp.texture_image(), True)
        with self._poser_lock:
            self.poser = poser
            if pending is not None:
                self._pending_texture = pending
                self._custom_texture = True
            elif self._custom_texture:
                self._pending_texture = ((self._textures or body_textures())[0], False)
                self._custom_texture = False

    def submit(self, values: np.ndarray, *, frame_index: int, pts_us: int,
               capture_time: float | None = None) -> bool:
        """Pose the body by BAP ``values`` here and hand it to the render thread.

        Returns False when the render thread had not taken the previous pose yet (that one is
        dropped: only the newest pose is rendered).
        """
        if self._error is not None:
            raise RuntimeError(f"decoder pipeline failed: {self._error!r}") from self._error
        t0 = time.monotonic()
        with self._poser_lock:
            poser = self.poser
        v, n = poser.pose(values)
        job = _Job(frame_index, int(pts_us), capture_time, t0, v, n, poser.body)
        dropped = self._to_render.put(job)
        with self._count_lock:
            self.submitted += 1
            self.dropped_before_render += dropped
        return not dropped

    def wait_taken(self, timeout: float = 1.0) -> bool:
        """Block until the render thread has taken the last submitted pose (for a producer
        that would rather wait than have its poses dropped, e.g. a benchmark)."""
        return self._to_render.wait_empty(timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Stop both threads (the renderer is deleted in its own thread)."""
        self._stop.set()
        self._to_render.close()
        self._to_jpeg.close()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def counters(self) -> dict[str, int]:
        with self._count_lock:
            return {"submitted": self.submitted, "rendered": self.rendered,
                    "published": self.published,
                    "dropped_before_render": self.dropped_before_render,
                    "dropped_before_jpeg": self.dropped_before_jpeg}

    # -- threads ---------------------------------------------------------------------------------

    def _guard(self, loop: Callable[[], None]) -> None:
        try:
            loop()
        except BaseException as exc:
            self._error = exc
            log.exception("decoder pipeline thread failed")
            self._ready.set()
            self._stop.set()

    def _render_loop(self) -> None:
        from shared.render import Renderer

        body_tex, floor, wall = self._textures or body_textures()
        renderer = Renderer(self.views.width, self.views.height, body_tex,
                            background_textures=(floor, wall), ambient=0.45)
        flat = self.lighting == "vertex"
        baked = False  # the body's atlas has the light in it: drawn unlit, white vertices
        try:
            with self._poser_lock:
                body = self.poser.body
            n0 = np.zeros_like(body.vertices, dtype=np.float32)
            n0[:, 1] = 1.0
            renderer.set_body(body.vertices, body.faces, body.uv, n0,
                              renderer.vertex_shade(n0) if flat else None)
            self._ready.set()
            current = body
            while not self._stop.is_set():
                job = self._to_render.take()
                if job is None:
                    continue
                t0 = time.monotonic()
                with self._poser_lock:
                    texture, self._pending_texture = self._pending_texture, None
                if texture is not None:
                    renderer.set_body_texture(texture[0])
                    if texture[1] != baked:  # the vertex colours come and go: a new mesh
                        baked, current = texture[1], None
                if baked:
                    colours = np.ones((len(job.vertices), 4), np.float32)
                else:
                    colours = renderer.vertex_shade(job.normals) if flat else None
                if job.body is current:  # the usual case: rewrite the vertex buffer in place
                    renderer.update_body(job.vertices, job.normals, colours)
                else:  # a new BDP: same faces, new proportions and texture coordinates
                    current = job.body
                    renderer.set_body(job.vertices, current.faces, current.uv, job.normals,
                                      colours)
                job.layers = renderer.render_layers(self.views.camera(), flat_body=flat or baked)
                job.vertices = job.normals = job.body = None
                _keep(self.render_ms, (time.monotonic() - t0) * 1000)
                dropped = self._to_jpeg.put(job)
                with self._count_lock:
                    self.rendered += 1
                    self.dropped_before_jpeg += dropped
        finally:
            renderer.close()

    def _jpeg_loop(self) -> None:
        import cv2

        from shared.render import composite

        out = None
        params = [cv2.IMWRITE_JPEG_QUALITY, self.quality]
        while not self._stop.is_set():
            job = self._to_jpeg.take()
            if job is None:
                continue
            t0 = time.monotonic()
            body, depth, bg, bg_depth = job.layers
            job.layers = None
            if out is None or out.shape != bg.shape:
                out = np.empty_like(bg)
            composite(body, depth, bg, bg_depth, out=out)
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), params)
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            _keep(self.jpeg_ms, (time.monotonic() - t0) * 1000)
            self._publish(jpg.tobytes(), frame_index=job.frame_index, pts_us=job.pts_us,
                          capture_time=job.capture_time)
            with self._count_lock:
                self.published += 1


def _keep(window: list[float], value: float, size: int = 500) -> None:
    window.append(value)
    if len(window) > size:
        del window[: len(window) - size]
