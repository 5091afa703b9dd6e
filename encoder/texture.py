"""The subject's appearance for the BDP: a texture atlas of the fitted body, taken from the cameras.

The decoder draws the body the BDP describes; without an appearance it paints its own cloth
on it. The encoder knows better: it has the fitted body in the frames of the body estimate
and the images those frames came from. :func:`capture_texture` projects every texel of the
body's atlas (``shared.body.build_body``'s uv layout: a tile per segment) into each view
where the posed body shows it, and averages the grey values it lands on over views and
frames, weighted by how squarely the surface faces the camera. What is in front comes from
the texel points themselves, splatted into a depth and segment buffer per view (no OpenGL in
the encoder): a texel within ``DEPTH_TOLERANCE`` of the nearest surface there is seen, within
``OTHER_TOLERANCE`` where another segment is nearest (the capsules overlap at the joints).
Texels no view saw grow from seen neighbours of their tile, then take their segment's mean
(the body's mean where a segment was never seen). The lighting is baked in: the decoder draws
a captured texture unlit.

:func:`encode_texture` / ``protocol.bdp.decode_texture`` put it on the wire (lossy WebP;
baseline JPEG reads too).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.body import BodyMesh, body_normals
from shared.camera import Camera

TEXTURE_SIZE = 320  # atlas pixels a side (64 per segment tile; the studio's views give ~1 px)
TEXTURE_FORMAT = "webp"
TEXTURE_QUALITY = 70
"""The texture on the wire: lossy WebP at quality 70. On 07_01's atlas (320 px a side) it
takes 5,384 bytes at 38.96 dB PSNR against the atlas where baseline JPEG at quality 70 took
8,158 at 38.80 (AVIF: 6,438 at 39.74, quality 60)."""
DEPTH_TOLERANCE = 0.02  # m: a texel behind the nearest surface point by more is hidden
OTHER_TOLERANCE = 0.003  # m: the same where another segment is in front (joints overlap)
SPLAT_PX = 2  # radius of the texel points' splats in the depth buffer
MIN_FACING = 0.25  # cosine of the view angle below which a texel is not sampled (grazing)
FACING_POWER = 2  # samples weigh by the cosine of their view angle to this power
FILL_DILATE = 3  # unseen texels next to seen ones take the seen neighbours' mean first


@dataclass(frozen=True)
class AtlasMap:
    """Where each texel of a ``size`` x ``size`` atlas lies on the mesh: ``face`` (size, size)
    index into ``body.faces`` (-1 outside every face) and ``bary`` (size, size, 3) its
    barycentric coordinates; ``segment`` (size, size) the segment of that face (-1 none)."""

    size: int
    face: np.ndarray
    bary: np.ndarray
    segment: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        return self.face >= 0


def atlas_map(body: BodyMesh, size: int = TEXTURE_SIZE) -> AtlasMap:
    """Rasterise ``body``'s faces in texture space (texel centres at ``(k + 0.5) / size``; row
    0 is v = 1, as the renderer samples the atlas)."""
    import cv2

    if size < 8:
        raise ValueError(f"texture size must be at least 8, got {size}")
    uv = np.asarray(body.uv, float) * size
    uv[:, 1] = size - uv[:, 1]  # the renderer's v runs up the image: v = 0 is the last row
    faces = body.faces
    ids = np.full((size, size), -1, np.int32)
    shift = 4
    corners = np.round((uv[faces] - 0.5) * (1 << shift)).astype(np.int32)  # (F, 3, 2)
    e1, e2 = uv[faces[:, 1]] - uv[faces[:, 0]], uv[faces[:, 2]] - uv[faces[:, 0]]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    for f in np.flatnonzero(area > 1e-9):  # the pole fans are degenerate in uv: no texels
        cv2.fillConvexPoly(ids, corners[f], int(f), lineType=cv2.LINE_8, shift=shift)
    rows, cols = np.nonzero(ids >= 0)
    f = ids[rows, cols]
    p = np.stack([cols + 0.5, rows + 0.5], -1)
    a, b, c = uv[faces[f, 0]], uv[faces[f, 1]], uv[faces[f, 2]]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    bary = np.zeros((size, size, 3))
    bary[rows, cols] = np.clip(np.stack([1 - w1 - w2, w1, w2], -1), 0, 1)
    bary[rows, cols] /= bary[rows, cols].sum(-1, keepdims=True)
    segment = np.full((size, size), -1, np.int32)
    segment[rows, cols] = body.segment[faces[f, 0]]
    return AtlasMap(size, ids, bary, segment)


class TextureAccumulator:
    """Weighted sums of the grey values each texel was seen with, over views and frames."""

    def __init__(self, body: BodyMesh, size: int = TEXTURE_SIZE, *,
                 atlas: AtlasMap | None = None) -> None:
        self.body = body
        self.atlas = atlas if atlas is not None else atlas_map(body, size)
        self._rows, self._cols = np.nonzero(self.atlas.covered)
        f = self.atlas.face[self._rows, self._cols]
        self._corners = body.faces[f]  # (N, 3) vertices of each covered texel's face
        self._bary = self.atlas.bary[self._rows, self._cols]  # (N, 3)
        self._segment = self.atlas.segment[self._rows, self._cols]  # (N,)
        self.total = np.zeros(len(f))
        self.weight = np.zeros(len(f))

    def texel_points(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface points (N, 3) and unit normals (N, 3) of the covered texels on a posed body."""
        normals = body_normals(self.body, vertices)
        c, b = self._corners, self._bary
        # Corner by corner, summed in the order np.sum over the corners would take.
        p = vertices[c[:, 0]] * b[:, :1] + vertices[c[:, 1]] * b[:, 1:2] \
            + vertices[c[:, 2]] * b[:, 2:]
        n = normals[c[:, 0]] * b[:, :1] + normals[c[:, 1]] * b[:, 1:2] \
            + normals[c[:, 2]] * b[:, 2:]
        return p, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def _front(self, camera: Camera, iu: np.ndarray, iv: np.ndarray, z: np.ndarray,
               seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        """The surface in front, from the texel points themselves: per pixel the nearest
        point's depth and segment among those landing within ``SPLAT_PX`` (the points lie up
        to about 3 px apart on the torso; inf and -1 where none is near), on the points'
        bounding box grown by the splat and clipped to the image (the body covers a sixth of
        a view; no pixel outside has a point near): ``(depth, segment, x0, y0)``, the box's
        pixel (x, y) at ``[y - y0, x - x0]``."""
        w, h = camera.size
        r = SPLAT_PX
        if not len(z):
            return np.full((0, 0), np.inf), np.full((0, 0), -1, np.int64), 0, 0
        x0, y0 = max(int(iu.min()) - r, 0), max(int(iv.min()) - r, 0)
        x1, y1 = min(int(iu.max()) + r + 1, w), min(int(iv.max()) + r + 1, h)
        bw, bh = x1 - x0, y1 - y0
        idx = (iv - y0) * bw + (iu - x0)
        zbuf = np.full(bh * bw, np.inf)
        np.minimum.at(zbuf, idx, z)
        sbuf = np.full(bh * bw, -1, np.int64)
        nearest = z <= zbuf[idx]
        sbuf[idx[nearest]] = seg[nearest]
        zp = np.pad(zbuf.reshape(bh, bw), r, constant_values=np.inf)
        sp = np.pad(sbuf.reshape(bh, bw), r, constant_values=-1)
        zb, sb = zp[r:r + bh, r:r + bw].copy(), sp[r:r + bh, r:r + bw].copy()
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if (dy or dx) and dy * dy + dx * dx <= r * r + r:
                    zs = zp[r + dy:r + dy + bh, r + dx:r + dx + bw]
                    closer = zs < zb
                    zb[closer] = zs[closer]
                    sb[closer] = sp[r + dy:r + dy + bh, r + dx:r + dx + bw][closer]
        return zb, sb, x0, y0

    def add(self, vertices: np.ndarray, cameras: Sequence[Camera],
            images: Sequence[np.ndarray]) -> int:
        """Sample one frame: the body posed at ``vertices`` (V, 3) (as the fit places it) seen
        by ``cameras`` in grey ``images`` (H, W) uint8. Returns the texels sampled."""
        vertices = np.asarray(vertices, float)
        p, n = self.texel_points(vertices)
        seen = 0
        for cam, img in zip(cameras, images, strict=True):
            img = np.asarray(img)
            if img.ndim != 2:
                raise ValueError(f"images must be grey (H, W), got shape {img.shape}")
            w, h = cam.size
            if img.shape != (h, w):
                raise ValueError(f"camera {cam.name!r} is {w}x{h}, its image {img.shape[::-1]}")
            ray = cam.centre - p
            dist = np.linalg.norm(ray, axis=1)
            facing = np.einsum("ij,ij->i", n, ray) / np.maximum(dist, 1e-9)
            uv = cam.project(p)
            z = cam.to_camera(p)[:, 2]
            iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            front = (z > 0) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)  # hidden or not
            inside = front & (facing > MIN_FACING)
            ok = np.zeros(len(p), bool)
            zf, sf, x0, y0 = self._front(cam, iu[front], iv[front], z[front],
                                         self._segment[front])
            # every point inside is in front: within the box
            zi, si = zf[iv[inside] - y0, iu[inside] - x0], sf[iv[inside] - y0, iu[inside] - x0]
            mine = si == self._segment[inside]
            ok[inside] = z[inside] < zi + np.where(mine, DEPTH_TOLERANCE, OTHER_TOLERANCE)
            if not ok.any():
                continue
            grey = _bilinear(img, uv[ok])
            wgt = facing[ok] ** FACING_POWER
            self.total[ok] += wgt * grey
            self.weight[ok] += wgt
            seen += int(ok.sum())
        return seen

    @property
    def seen_share(self) -> float:
        """Share of the atlas's covered texels seen at least once."""
        return float(np.mean(self.weight > 0)) if len(self.weight) else 0.0

    def image(self) -> np.ndarray:
        """The atlas (size, size) uint8: seen texels their weighted mean, unseen ones filled
        from seen neighbours in their tile, then their segment's mean, then the body's; the
        margins between tiles carry the tiles' edges on."""
        import cv2

        size = self.atlas.size
        seen = self.weight > 0
        body_mean = float(np.sum(self.total) / np.sum(self.weight)) if seen.any() else 128.0
        value = np.zeros((size, size))
        have = np.zeros((size, size), bool)
        r, c = self._rows[seen], self._cols[seen]
        value[r, c] = self.total[seen] / self.weight[seen]
        have[r, c] = True
        seg = self.atlas.segment
        kernel = np.ones((3, 3), np.float32)
        for s_id in np.unique(seg[seg >= 0]):
            tile = seg == s_id
            # Grow seen values into unseen texels of the same segment, a ring at a time.
            for _ in range(FILL_DILATE):
                mine = have & tile
                s = cv2.filter2D(value * mine, -1, kernel, borderType=cv2.BORDER_CONSTANT)
                k = cv2.filter2D(mine.astype(np.float64), -1, kernel,
                                 borderType=cv2.BORDER_CONSTANT)
                grow = tile & ~have & (k > 0)
                if not grow.any():
                    break
                value[grow] = s[grow] / k[grow]
                have = have | grow
            known = tile & have
            value[tile & ~have] = float(value[known].mean()) if known.any() else body_mean
        # Between the tiles: the tiles' edges carried on a few texels (the renderer's
        # filtering and mipmaps reach there), the body's mean beyond.
        have = seg >= 0
        for _ in range(FILL_DILATE):
            s = cv2.filter2D(value * have, -1, kernel, borderType=cv2.BORDER_CONSTANT)
            k = cv2.filter2D(have.astype(np.float64), -1, kernel, borderType=cv2.BORDER_CONSTANT)
            grow = ~have & (k > 0)
            value[grow] = s[grow] / k[grow]
            have = have | grow
        value[~have] = body_mean
        return np.clip(np.round(value), 0, 255).astype(np.uint8)


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Grey values (N,) of ``img`` (H, W) at pixel positions ``uv`` (N, 2), bilinear, edges
    clamped."""
    h, w = img.shape
    x = np.clip(uv[:, 0], 0, w - 1)
    y = np.clip(uv[:, 1], 0, h - 1)
    x0 = np.minimum(x.astype(int), w - 2)
    y0 = np.minimum(y.astype(int), h - 2)
    fx, fy = x - x0, y - y0
    f = img.astype(np.float64)
    top = f[y0, x0] * (1 - fx) + f[y0, x0 + 1] * fx
    bottom = f[y0 + 1, x0] * (1 - fx) + f[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def capture_texture(body: BodyMesh, vertices: Sequence[np.ndarray], cameras: Sequence[Camera],
                    images: Sequence[Sequence[np.ndarray]], *, size: int = TEXTURE_SIZE
                    ) -> tuple[np.ndarray, float]:
    """The atlas (size, size) uint8 of ``body`` from frames of posed ``vertices`` (each (V, 3))
    and their ``images`` (per frame, one grey image per camera), and the share of texels seen."""
    if len(vertices) != len(images):
        raise ValueError(f"{len(vertices)} poses but {len(images)} frames of images")
    if not len(vertices):
        raise ValueError("capture_texture needs at least one frame")
    acc = TextureAccumulator(body, size)
    for v, imgs in zip(vertices, images, strict=True):
        acc.add(v, cameras, imgs)
    return acc.image(), acc.seen_share


def encode_texture(atlas: np.ndarray, quality: int = TEXTURE_QUALITY,
                   fmt: str = TEXTURE_FORMAT) -> bytes:
    """The atlas as texture bytes for the BDP: ``fmt`` "webp" (lossy) or "jpeg" (baseline),
    grey, at ``quality`` (1..100)."""
    import cv2

    atlas = np.asarray(atlas)
    if atlas.dtype != np.uint8 or atlas.ndim != 2:
        raise ValueError(f"atlas must be (H, W) uint8, got {atlas.dtype} {atlas.shape}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"quality must be within 1..100, got {quality}")
    params = {"webp": (".webp", cv2.IMWRITE_WEBP_QUALITY),
              "jpeg": (".jpg", cv2.IMWRITE_JPEG_QUALITY)}
    if fmt not in params:
        raise ValueError(f"texture format must be one of {sorted(params)}, got {fmt!r}")
    ext, key = params[fmt]
    ok, data = cv2.imencode(ext, atlas, [key, int(quality)])
    if not ok:
        raise RuntimeError(f"{fmt} encoding of the texture failed")
    return data.tobytes()
