"""Off-screen rendering of the studio (body, floor, back wall) with pyrender on OSMesa.

One merged body mesh per frame (pyrender's cost is per node), re-uploaded after CPU skinning;
cameras are :class:`shared.camera.Camera` objects in OpenCV convention, converted to pyrender's
OpenGL camera frame here. OSMesa is selected when the renderer is built (never at import).

Pixel convention: OpenCV puts pixel centres at integer coordinates, OpenGL's viewport at +0.5;
the principal point handed to pyrender is shifted by +0.5 px in x and y so that a world point
is drawn at exactly ``camera.project(point)`` (pinhole part; distortion is not rendered).
Textured planes (:meth:`Renderer.set_plane`, e.g. a calibration board) can be added and moved.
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
        self.scene = pr.Scene(ambient_light=np.full(3, ambient), bg_color=np.zeros(4))
        self._body_material = pr.MetallicRoughnessMaterial(
            baseColorTexture=pr.Texture(source=_rgb(body_texture), source_channels="RGB",
                                        sampler=pr.Sampler(wrapS=33071, wrapT=33071)),
            metallicFactor=0.0, roughnessFactor=1.0)
        self._body_node = None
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
            self.scene.add(pr.Mesh.from_trimesh(mesh, material=mat, smooth=False))

    def set_body(self, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                 normals: np.ndarray) -> None:
        """Replace the body by a posed mesh (one node, re-uploaded on the next render)."""
        pr = self._pr
        prim = pr.Primitive(positions=np.asarray(vertices, dtype=np.float32),
                            normals=np.asarray(normals, dtype=np.float32),
                            texcoord_0=np.asarray(uv, dtype=np.float32),
                            indices=np.asarray(faces, dtype=np.uint32),
                            material=self._body_material)
        mesh = pr.Mesh([prim])
        if self._body_node is None:
            self._body_node = self.scene.add(mesh)
        else:
            self._body_node.mesh = mesh  # the old mesh's buffers are freed on the next render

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
            if node is None:
                self._planes[key] = self.scene.add(mesh, pose=pose)
                return
            node.mesh = mesh
        self.scene.set_pose(node, pose)

    def remove_plane(self, key: str) -> None:
        """Remove the plane added under ``key`` (no error when there is none)."""
        node = self._planes.pop(key, None)
        if node is not None:
            self.scene.remove_node(node)

    def render(self, camera: Camera, *, depth: bool = True, flat: bool = False
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """Colour (H, W, 3) uint8 and, if asked, depth (H, W) float32 (0 where empty) of the
        scene seen by ``camera``; ``flat`` renders unlit texture colours (no lights, no
        shading: textures come out exactly as given)."""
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
        flags = pr.RenderFlags.FLAT if flat else pr.RenderFlags.NONE
        colour, z = self._renderer.render(self.scene, flags=flags)
        return colour, (z if depth else None)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
