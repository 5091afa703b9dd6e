"""Off-screen rendering of the studio (body, floor, back wall) with pyrender on OSMesa.

One merged body mesh per frame (pyrender's cost is per node), re-uploaded after CPU skinning;
cameras are :class:`shared.camera.Camera` objects in OpenCV convention, converted to pyrender's
OpenGL camera frame here. OSMesa is selected when the renderer is built (never at import).

Pixel convention: OpenCV puts pixel centres at integer coordinates, OpenGL's viewport at +0.5;
the principal point handed to pyrender is shifted by +0.5 px in x and y so that a world point
is drawn at exactly ``camera.project(point)`` (pinhole part; distortion is not rendered).
Textured planes (:meth:`Renderer.set_plane`, e.g. a calibration board) can be added and moved.

The decoder's fast path (:meth:`Renderer.update_body`, :meth:`Renderer.render_layers`,
:func:`composite`): the body's vertex buffer is overwritten in place (``glBufferSubData``; no new
mesh, VAO or node per frame), and the static background (floor, wall) is rendered once per
camera and cached with its depth, so a frame renders only the body (with its
depth) and is composited over the cached background by depth. The lights are directional,
there are no shadows and OSMesa renders without multisampling, so the composite is the
one-pass render pixel for pixel (ties of equal depth aside).
"""

from __future__ import annotations

import logging
import os
from typing import Self

import numpy as np

from shared.camera import Camera

log = logging.getLogger(__name__)

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

# Studio geometry (metres, H-Anim world frame: +Y up, cameras on the +Z side).
FLOOR_EXTENT = ((-5.0, 5.0), (-1.5, 6.0))  # x range, z range
WALL_Z = -1.5
WALL_HEIGHT = 3.0
# Principal-point shift (px) from OpenCV's pixel convention to OpenGL's (see module docstring).
PIXEL_SHIFT = 0.5
# Cameras whose background layer :meth:`Renderer.render_layers` keeps.
BACKGROUND_CACHE_SIZE = 4


def _pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import pyrender

    return pyrender


def _quad(corners: np.ndarray, uv: np.ndarray):
    import trimesh

    faces = np.array([[0, 1, 2], [0, 2, 3]])
    mesh = trimesh.Trimesh(corners, faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


class Renderer:
    """Renders the studio from any camera of a fixed image size.

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    body_texture : ndarray of shape (H, W) or (H, W, 3), uint8, optional
        The body's texture atlas (None: plain grey, for scenes without a body).
    background_textures : tuple of two ndarrays (floor, wall), uint8, optional
        Grey or colour textures of the floor and back wall; None renders no floor and wall.
    ambient : float
        Ambient light level (0..1).
    """

    def __init__(self, width: int, height: int, body_texture: np.ndarray | None = None, *,
                 background_textures: tuple[np.ndarray, np.ndarray] | None = None,
                 ambient: float = 0.55, light: float = 2.2, znear: float = 0.05,
                 zfar: float = 30.0) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive, got {width}x{height}")
        pr = _pyrender()
        self._pr = pr
        if body_texture is None:
            body_texture = np.full((4, 4), 128, np.uint8)
        self.width, self.height = int(width), int(height)
        self._znear, self._zfar = znear, zfar
        self._renderer = pr.OffscreenRenderer(self.width, self.height)
        _stable_program_cache(self._renderer._renderer._program_cache)
        self.scene = pr.Scene(ambient_light=np.full(3, ambient), bg_color=np.zeros(4))
        self._body_material = pr.MetallicRoughnessMaterial(
            baseColorTexture=pr.Texture(source=_rgb(body_texture), source_channels="RGB",
                                        sampler=pr.Sampler(wrapS=33071, wrapT=33071)),
            metallicFactor=0.0, roughnessFactor=1.0)
        self._body_node = None
        self._body_prim = None
        self._body_upload: np.ndarray | None = None  # (V, 8) float32: position, normal, uv
        self._background_nodes: list = []
        # Per camera (key: K, R, t, size), the background layer and its window depth; the
        # most recent BACKGROUND_CACHE_SIZE cameras are kept (a studio has three, a viewer
        # one or two).
        self._background_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._planes: dict[str, object] = {}
        if background_textures is not None:
            self._add_background(*background_textures)
        # A key light from above the cameras and a fill light, both directional.
        key = np.eye(4)
        key[:3, :3] = _rot_towards(np.array([0.3, -0.8, -0.6]))
        self.scene.add(pr.DirectionalLight(color=np.ones(3), intensity=light), pose=key)
        fill = np.eye(4)
        fill[:3, :3] = _rot_towards(np.array([-0.5, -0.3, -0.8]))
        self.scene.add(pr.DirectionalLight(color=np.ones(3), intensity=light * 0.35), pose=fill)
        # (unit direction towards the light, intensity) per light, for vertex_shade().
        self._lights = [(key[:3, 2].copy(), light), (fill[:3, 2].copy(), light * 0.35)]
        self._ambient = float(ambient)
        self._cam_node = self.scene.add(pr.IntrinsicsCamera(500, 500, width / 2, height / 2,
                                                            znear, zfar))

    def _add_background(self, floor_tex: np.ndarray, wall_tex: np.ndarray) -> None:
        pr = self._pr
        (x0, x1), (z0, z1) = FLOOR_EXTENT
        rep = 0.5  # texture repeats per metre
        floor = _quad(np.array([[x0, 0, z1], [x1, 0, z1], [x1, 0, z0], [x0, 0, z0]]),
                      np.array([[x0, z1], [x1, z1], [x1, z0], [x0, z0]]) * rep)
        wall = _quad(np.array([[x0, 0, WALL_Z], [x1, 0, WALL_Z], [x1, WALL_HEIGHT, WALL_Z],
                               [x0, WALL_HEIGHT, WALL_Z]]),
                     np.array([[x0, 0], [x1, 0], [x1, WALL_HEIGHT], [x0, WALL_HEIGHT]]) * rep)
        for mesh, tex in ((floor, floor_tex), (wall, wall_tex)):
            mat = pr.MetallicRoughnessMaterial(
                baseColorTexture=pr.Texture(source=_rgb(tex), source_channels="RGB"),
                metallicFactor=0.0, roughnessFactor=1.0)
            self._background_nodes.append(
                self.scene.add(pr.Mesh.from_trimesh(mesh, material=mat, smooth=False)))

    def vertex_shade(self, normals: np.ndarray) -> np.ndarray:
        """Per-vertex colour multipliers (V, 4) float32 that light the body like the scene's
        lights do (Lambert term of the diffuse BRDF plus ambient, gamma 2.2), for a body
        rendered unlit (``flat``): Gouraud shading computed on the CPU, about 3x cheaper on
        llvmpipe than the per-pixel PBR shader. ``normals`` (V, 3) are unit vertex normals."""
        normals = np.asarray(normals, dtype=np.float32)
        s = np.full(len(normals), self._ambient, np.float32)
        for towards, intensity in self._lights:
            tx, ty, tz = (np.float32(c) for c in towards)  # no BLAS: its threads cost here
            lambert = normals[:, 0] * tx + normals[:, 1] * ty + normals[:, 2] * tz
            s += np.float32(intensity * 0.96 / np.pi) * np.maximum(lambert, 0)
        out = np.ones((len(normals), 4), np.float32)
        out[:, :3] = (s ** np.float32(1 / 2.2))[:, None]
        return out

    def set_body(self, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                 normals: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Replace the body by a posed mesh (one node, re-uploaded on the next render);
        ``colors`` (V, 4) multiply the texture (see :meth:`vertex_shade`)."""
        pr = self._pr
        prim = pr.Primitive(positions=np.asarray(vertices, dtype=np.float32),
                            normals=np.asarray(normals, dtype=np.float32),
                            texcoord_0=np.asarray(uv, dtype=np.float32),
                            color_0=None if colors is None else np.asarray(colors, np.float32),
                            indices=np.asarray(faces, dtype=np.uint32),
                            material=self._body_material)
        mesh = pr.Mesh([prim])
        if self._body_node is None:
            self._body_node = self.scene.add(mesh)
        else:
            self._body_node.mesh = mesh  # the old mesh's buffers are freed on the next render
        self._body_prim = prim
        self._body_upload = None

    def set_body_texture(self, texture: np.ndarray) -> None:
        """Replace the body's texture atlas (H, W) or (H, W, 3) uint8 (e.g. one a BDP carries).

        Takes effect on the next :meth:`set_body` / :meth:`update_body`: the material is shared
        by every later body mesh.
        """
        pr = self._pr
        self._body_material = pr.MetallicRoughnessMaterial(
            baseColorTexture=pr.Texture(source=_rgb(texture), source_channels="RGB",
                                        sampler=pr.Sampler(wrapS=33071, wrapT=33071)),
            metallicFactor=0.0, roughnessFactor=1.0)
        prim = self._body_prim
        if prim is not None:
            self.set_body(prim.positions, prim.indices, prim.texcoord_0, prim.normals,
                          prim.color_0)

    def update_body(self, vertices: np.ndarray, normals: np.ndarray,
                    colors: np.ndarray | None = None) -> None:
        """Move the body's vertices (V, 3), normals (V, 3) and, when :meth:`set_body` had them,
        colours (V, 4) in place: same faces and uv as the last :meth:`set_body`, written into
        its vertex buffer (``glBufferSubData``) on this thread, which must be the one that
        renders. Before the first render (no buffer yet) the primitive's arrays are replaced."""
        prim = self._body_prim
        if prim is None:
            raise RuntimeError("update_body before set_body")
        vertices = np.asarray(vertices, dtype=np.float32)
        normals = np.asarray(normals, dtype=np.float32)
        n = len(prim.positions)
        if vertices.shape != (n, 3) or normals.shape != (n, 3):
            raise ValueError(f"vertices and normals must be ({n}, 3), got {vertices.shape} and "
                             f"{normals.shape}")
        has_colors = prim.color_0 is not None
        if has_colors and colors is None:
            raise ValueError("colors must be given: the body was set with colours")
        if prim._vaid is None:  # not uploaded yet: pyrender uploads these on the next render
            prim.positions = vertices
            prim.normals = normals
            if has_colors:
                prim.color_0 = np.asarray(colors, np.float32)
            return
        from OpenGL import GL as gl

        buf = self._body_upload
        if buf is None:  # pyrender's interleaved layout: position, normal, uv[, colour]
            buf = np.empty((n, 12 if has_colors else 8), np.float32)
            buf[:, 6:8] = prim.texcoord_0
            self._body_upload = buf
        buf[:, :3] = vertices
        buf[:, 3:6] = normals
        if has_colors:
            buf[:, 8:12] = colors
        self._renderer._platform.make_current()
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, prim._buffers[0])
        gl.glBufferSubData(gl.GL_ARRAY_BUFFER, 0, buf.nbytes, buf)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, 0)

    def render_layers(self, camera: Camera, *, flat_body: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The body alone and the static background seen by ``camera``, for :func:`composite`;
        ``flat_body`` draws the body unlit (its vertex colours light it, see
        :meth:`vertex_shade`), the background is always lit.

        Returns
        -------
        body : ndarray of shape (H, W, 3), uint8
            The body over black.
        body_depth : ndarray of shape (H, W), float32
            The body's window depth in [0, 1] (1 where empty; not linear: only compared).
        background : ndarray of shape (H, W, 3), uint8
            Floor, wall and planes without the body: rendered once per camera and cached.
        background_depth : ndarray of shape (H, W), float32
            Its window depth (1 where empty).
        """
        key = _camera_key(camera)
        body_mesh = None if self._body_node is None else self._body_node.mesh
        cached = self._background_cache.get(key)
        if cached is None:
            if body_mesh is not None:
                body_mesh.is_visible = False
            try:
                self._set_camera(camera)
                cached = self._draw(flat=False, depth=True)
            finally:
                if body_mesh is not None:
                    body_mesh.is_visible = True
            while len(self._background_cache) >= BACKGROUND_CACHE_SIZE:
                self._background_cache.pop(next(iter(self._background_cache)))
            self._background_cache[key] = cached
        others = [node.mesh for node in self._background_nodes]
        others += [node.mesh for node in self._planes.values()]
        for mesh in others:
            mesh.is_visible = False
        try:
            self._set_camera(camera)
            body, depth = self._draw(flat=flat_body, depth=True)
        finally:
            for mesh in others:
                mesh.is_visible = True
        return body, depth, cached[0], cached[1]

    def linear_depth(self, window_depth: np.ndarray) -> np.ndarray:
        """Camera-frame depth (m, float32, 0 where empty) of a window depth in [0, 1] as
        :meth:`render_layers` returns it (1 where empty)."""
        z = np.zeros(window_depth.shape, np.float32)
        hit = window_depth < 1.0
        ndc = 2.0 * window_depth[hit] - 1.0
        zn, zf = self._znear, self._zfar
        z[hit] = 2.0 * zn * zf / (zf + zn - ndc * (zf - zn))
        return z

    def set_plane(self, key: str, texture: np.ndarray | None = None,
                  extent: tuple[float, float, float, float] | None = None,
                  pose: np.ndarray | None = None) -> None:
        """Add, re-texture or move a textured rectangle (one node per ``key``).

        The rectangle spans ``extent`` = (x0, y0, x1, y1) metres on the z = 0 plane of its own
        frame, with the texture's top-left pixel corner at (x0, y0) and its bottom-right pixel
        corner at (x1, y1) (image x along +x, image rows along +y); ``pose`` (4, 4) maps that
        frame to the world. Both faces are drawn (the back one mirrored). The first call for a
        key needs ``texture`` and ``extent``; later calls may give only a new ``pose``.
        """
        pr = self._pr
        node = self._planes.get(key)
        if node is None and (texture is None or extent is None):
            raise ValueError(f"plane {key!r}: the first call needs a texture and an extent")
        pose = np.eye(4) if pose is None else np.asarray(pose, dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f"plane {key!r}: pose must be (4, 4), got {pose.shape}")
        if texture is not None or extent is not None:
            if texture is None or extent is None:
                raise ValueError(f"plane {key!r}: give texture and extent together")
            x0, y0, x1, y1 = (float(v) for v in extent)
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"plane {key!r}: extent must have x1 > x0 and y1 > y0, "
                                 f"got {extent}")
            positions = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
                                 np.float32)
            # pyrender uploads texture rows bottom-up: image row 0 is at v = 1.
            uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
            normals = np.tile(np.array([0, 0, -1], np.float32), (4, 1))
            mat = pr.MetallicRoughnessMaterial(
                baseColorTexture=pr.Texture(source=_rgb(texture), source_channels="RGB",
                                            sampler=pr.Sampler(wrapS=33071, wrapT=33071)),
                metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
            prim = pr.Primitive(positions=positions, normals=normals, texcoord_0=uv,
                                indices=np.array([[0, 2, 1], [0, 3, 2]], np.uint32),
                                material=mat)
            mesh = pr.Mesh([prim])
            self._background_cache.clear()  # planes are part of the background layer
            if node is None:
                self._planes[key] = self.scene.add(mesh, pose=pose)
                return
            node.mesh = mesh
        self._background_cache.clear()
        self.scene.set_pose(node, pose)

    def remove_plane(self, key: str) -> None:
        """Remove the plane added under ``key`` (no error when there is none)."""
        node = self._planes.pop(key, None)
        if node is not None:
            self._background_cache.clear()
            self.scene.remove_node(node)

    def render(self, camera: Camera, *, depth: bool = True, flat: bool = False
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """Colour (H, W, 3) uint8 and, if asked, depth (H, W) float32 (0 where empty) of the
        scene seen by ``camera``; ``flat`` renders unlit texture colours (no lights, no
        shading: textures come out exactly as given)."""
        self._set_camera(camera)
        colour, raw = self._draw(flat=flat, depth=depth)
        if not depth:
            return colour, None
        return colour, self.linear_depth(raw)

    def _draw(self, *, flat: bool, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Draw the scene (camera already set) and read colour (H, W, 3) uint8 and, if asked,
        window depth (H, W) float32 in [0, 1] (1 where empty), both top row first.

        pyrender's own read-back (``OffscreenRenderer.render`` on OSMesa) goes through
        PyOpenGL's ``glReadPixels`` wrapper, which leaks its output buffers (about 1 MB per
        640x480 frame, measured); this reads with the raw entry point into numpy arrays.
        """
        import ctypes

        from OpenGL import GL as gl
        from OpenGL.raw.GL.VERSION.GL_1_0 import glReadPixels as raw_read_pixels

        pr = self._pr
        off = self._renderer
        off._platform.make_current()
        inner = off._renderer
        inner.viewport_width, inner.viewport_height = self.width, self.height
        inner.point_size = off.point_size
        inner.render(self.scene, pr.RenderFlags.FLAT if flat else pr.RenderFlags.NONE)
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, 0)
        gl.glReadBuffer(gl.GL_FRONT)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        w, h = self.width, self.height
        colour = np.empty((h, w, 3), np.uint8)
        raw_read_pixels(0, 0, w, h, gl.GL_RGB, gl.GL_UNSIGNED_BYTE,
                        colour.ctypes.data_as(ctypes.c_void_p))
        raw = None
        if depth:
            raw = np.empty((h, w), np.float32)
            raw_read_pixels(0, 0, w, h, gl.GL_DEPTH_COMPONENT, gl.GL_FLOAT,
                            raw.ctypes.data_as(ctypes.c_void_p))
            raw = raw[::-1]
        return colour[::-1], raw

    def _set_camera(self, camera: Camera) -> None:
        pr = self._pr
        w, h = camera.size
        if (w, h) != (self.width, self.height):
            raise ValueError(f"camera {camera.name!r} is {w}x{h}, renderer is "
                             f"{self.width}x{self.height}")
        K = camera.K
        # OpenGL pixel centres are at +0.5 (OpenCV's at 0): shift the principal point so the
        # rendered image agrees with camera.project (see the module docstring).
        self._cam_node.camera = pr.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + PIXEL_SHIFT,
                                                    K[1, 2] + PIXEL_SHIFT, self._znear,
                                                    self._zfar)
        pose = np.eye(4)
        pose[:3, :3] = camera.R.T
        pose[:3, 3] = camera.centre
        self.scene.set_pose(self._cam_node, pose @ _CV_TO_GL)

    def close(self) -> None:
        self._background_cache.clear()
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _stable_program_cache(cache) -> None:
    """Make pyrender's shader-program cache hit on OSMesa.

    pyrender keys its cache by ``OpenGL.contextdata.getContext()``, which on OSMesa is a new
    ``OSMesaContext_pointer`` per call that never compares equal to the last one: every draw of
    every primitive compiled and linked a new program (about 2 ms and 1 MB, never freed, per
    primitive per frame; measured). One renderer has one context, so this instance's programs
    are keyed by shaders and defines alone.
    """
    original = cache.get_program
    programs: dict = {}

    def get_program(vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        key = (vertex_shader, fragment_shader, geometry_shader,
               tuple(sorted((defines or {}).items())))
        program = programs.get(key)
        if program is None:
            program = programs[key] = original(vertex_shader, fragment_shader,
                                               geometry_shader, defines)
        return program

    cache.get_program = get_program


def _camera_key(camera: Camera) -> bytes:
    return b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes()
                    for a in (camera.K, camera.R, camera.t)) + repr(camera.size).encode()


def composite(body: np.ndarray, body_depth: np.ndarray, background: np.ndarray,
              background_depth: np.ndarray, out: np.ndarray | None = None, *,
              body_in_front: bool = False) -> np.ndarray:
    """The body layer over the background by depth: colour (H, W, 3) uint8.

    A pixel shows the body where the body is drawn (``body_depth < 1``) and the background is
    empty or farther; else the background. OSMesa renders without multisampling, so this is
    the z-buffer test of a one-pass render, pixel for pixel. Only the body's bounding box is
    tested, so the cost follows the body's size on screen. ``body_in_front`` shows the body
    wherever it is drawn: the set never hides it (the studio's rigid feet dip below the floor
    where a real foot would bend; see :func:`encoder.studio.render_sequence`).

    Parameters
    ----------
    body, background : ndarray of shape (H, W, 3), uint8
    body_depth, background_depth : ndarray of shape (H, W), float32
        Window depths from :meth:`Renderer.render_layers`, 1 where empty.
    out : ndarray of shape (H, W, 3), uint8, optional
        Written and returned (a fresh array otherwise).
    """
    if out is None:
        out = background.copy()
    else:
        np.copyto(out, background)
    drawn = body_depth < 1.0
    rows = np.flatnonzero(drawn.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(drawn[rows[0]:rows[-1] + 1].any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    front = drawn[box]
    if not body_in_front:
        front &= body_depth[box] <= background_depth[box]
    out[box][front] = body[box][front]
    return out


def _rgb(tex: np.ndarray) -> np.ndarray:
    tex = np.asarray(tex, dtype=np.uint8)
    return np.repeat(tex[..., None], 3, axis=2) if tex.ndim == 2 else tex


def _rot_towards(direction: np.ndarray) -> np.ndarray:
    """A rotation whose -Z axis points along ``direction`` (pyrender lights shine along -Z)."""
    z = -direction / np.linalg.norm(direction)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def supersampled(camera: Camera, factor: int) -> Camera:
    """The camera rendering ``factor`` x the image size such that averaging each
    ``factor x factor`` block (``cv2.resize(..., INTER_AREA)``) gives ``camera``'s image:
    ``K' = diag(f, f, 1) K`` with the principal point at ``f * c + (f - 1) / 2`` (pixel centres
    at integers, as in OpenCV)."""
    f = int(factor)
    K = camera.K.copy()
    K[:2, :] *= f
    K[0, 2] = f * camera.K[0, 2] + (f - 1) / 2
    K[1, 2] = f * camera.K[1, 2] + (f - 1) / 2
    w, h = camera.size
    return Camera(camera.name, K, camera.dist, camera.R, camera.t, (w * f, h * f))


def to_grey(colour: np.ndarray) -> np.ndarray:
    """Grey-level image (H, W) uint8 of a colour render (ITU-R BT.601 weights)."""
    import cv2

    return cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY)
