"""The body surface: one skinned, closed mesh built on the skeleton, its texture, and skinning.

The body is a union of closed tapered capsules, one per segment, concatenated into a single mesh
(every edge is shared by exactly two faces once seam vertices are merged, so it is watertight).
Each vertex is skinned to its segment's joint and, near the segment ends, blended with the
neighbouring joint (linear blend skinning). Texture coordinates wrap each capsule
cylindrically into its own tile of a grey-value atlas of band-pass noise, so the surface carries
non-repeating structure for least squares matching, as clothing and skin give a real camera.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from shared.skeleton import DEFAULT_CENTRES, END_SITES, JOINT_INDEX, JOINT_NAMES, PARENTS


@dataclass(frozen=True, slots=True)
class Segment:
    """A capsule from ``start`` to ``end`` (rest pose, metres) owned by ``joint``."""

    name: str
    joint: str
    start: np.ndarray
    end: np.ndarray
    r_start: float
    r_end: float
    blend_start: str | None  # joint blended in near the start (the parent side)
    blend_end: str | None  # joint blended in near the end (the child side)


def _c(centres: np.ndarray, joint: str) -> np.ndarray:
    return centres[JOINT_INDEX[joint]]


SEGMENT_NAMES = ("pelvis", "torso", "shoulders", "neck", "head",
                 *(side + part for side in ("l_", "r_")
                   for part in ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")))
"""The body's 17 segments in mesh order (one capsule and one atlas tile each)."""


def body_segments(centres: np.ndarray = DEFAULT_CENTRES,
                  girths: Mapping[str, float] | None = None) -> tuple[Segment, ...]:
    """The body's capsules for a skeleton with rest joint centres ``centres`` (J, 3).

    Segment lengths follow the centres. Girths (capsule radii) scale with the skeleton's size
    relative to the default body, times ``girths[segment]`` where given (a multiplier per
    segment name of :data:`SEGMENT_NAMES`, > 0; missing names keep 1). End sites (head top,
    hand tips, toes) move with the joint they end, scaled by the skeleton's size.
    """
    centres = np.asarray(centres, dtype=float)
    girths = dict(girths or {})
    unknown = sorted(set(girths) - set(SEGMENT_NAMES))
    if unknown:
        raise ValueError(f"girths: unknown segment(s) {unknown}; known: {list(SEGMENT_NAMES)}")
    for name, g in girths.items():
        if not (isinstance(g, int | float | np.floating) and np.isfinite(g) and g > 0):
            raise ValueError(f"girths[{name!r}] must be a finite number > 0, got {g!r}")
    scale = (np.linalg.norm(_c(centres, "skullbase") - _c(centres, "l_ankle")) /
             np.linalg.norm(_c(DEFAULT_CENTRES, "skullbase") - _c(DEFAULT_CENTRES, "l_ankle")))

    def site(name: str) -> np.ndarray:
        joint, pos = END_SITES[name]
        return _c(centres, joint) + scale * (np.asarray(pos) - _c(DEFAULT_CENTRES, joint))

    s = scale
    segs = []
    lhip, rhip = _c(centres, "l_hip"), _c(centres, "r_hip")
    segs.append(Segment("pelvis", "sacroiliac", rhip + [0.02 * s, 0.01 * s, 0.0],
                        lhip + [-0.02 * s, 0.01 * s, 0.0], 0.105 * s, 0.105 * s, None, None))
    vl5, vt1, skull = _c(centres, "vl5"), _c(centres, "vt1"), _c(centres, "skullbase")
    segs.append(Segment("torso", "vl5", vl5 + [0, -0.08 * s, 0.07 * s], vt1 + [0, -0.06 * s, 0.03 * s],
                        0.125 * s, 0.135 * s, "HumanoidRoot", "vt1"))
    ls, rs = _c(centres, "l_shoulder"), _c(centres, "r_shoulder")
    segs.append(Segment("shoulders", "vt1", rs + [0.03 * s, 0.0, 0.0], ls + [-0.03 * s, 0.0, 0.0],
                        0.065 * s, 0.065 * s, None, None))
    segs.append(Segment("neck", "vt1", vt1, skull, 0.05 * s, 0.045 * s, None, "skullbase"))
    top = site("head_top")
    segs.append(Segment("head", "skullbase", skull + (top - skull) * 0.35, top - (top - skull) * 0.38,
                        0.09 * s, 0.085 * s, None, None))
    for side in ("l_", "r_"):
        segs.append(Segment(side + "upper_arm", side + "shoulder", _c(centres, side + "shoulder"),
                            _c(centres, side + "elbow"), 0.047 * s, 0.038 * s, "vt1", side + "elbow"))
        segs.append(Segment(side + "forearm", side + "elbow", _c(centres, side + "elbow"),
                            _c(centres, side + "wrist"), 0.038 * s, 0.03 * s, side + "shoulder",
                            side + "wrist"))
        segs.append(Segment(side + "hand", side + "wrist", _c(centres, side + "wrist"),
                            site(side + "hand_tip"), 0.032 * s, 0.022 * s, side + "elbow", None))
        segs.append(Segment(side + "thigh", side + "hip", _c(centres, side + "hip"),
                            _c(centres, side + "knee"), 0.075 * s, 0.05 * s, "sacroiliac",
                            side + "knee"))
        segs.append(Segment(side + "shank", side + "knee", _c(centres, side + "knee"),
                            _c(centres, side + "ankle"), 0.05 * s, 0.035 * s, side + "hip",
                            side + "ankle"))
        ankle, toe = _c(centres, side + "ankle"), site(side + "toe")
        heel = np.array([ankle[0], 0.045 * s, ankle[2] - 0.05 * s])
        segs.append(Segment(side + "foot", side + "ankle", heel, toe, 0.042 * s, 0.03 * s,
                            None, None))
    if girths:
        segs = [Segment(g.name, g.joint, g.start, g.end, g.r_start * girths.get(g.name, 1.0),
                        g.r_end * girths.get(g.name, 1.0), g.blend_start, g.blend_end)
                for g in segs]
    return tuple(segs)


@dataclass(frozen=True)
class BodyMesh:
    """A skinnable mesh: rest ``vertices`` (V, 3), ``faces`` (F, 3), ``uv`` (V, 2),
    ``weights`` (V, J) summing to 1, ``segment`` (V,) index into ``segments``,
    ``merge`` (V,) index of the first vertex at the same rest position (seams)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    weights: np.ndarray
    segment: np.ndarray
    merge: np.ndarray
    segments: tuple[Segment, ...]
    centres: np.ndarray

    @cached_property
    def sparse_weights(self):
        """``weights`` as a sparse (V, J) matrix (at most three joints per vertex): skinning
        without BLAS, whose threads cost 30x when the cores are busy (measured)."""
        from scipy import sparse

        return sparse.csr_matrix(self.weights)

    @cached_property
    def normal_matrix(self):
        """Sparse (V, F) matrix summing each face's normal into its (seam-merged) vertices:
        ``normal_matrix @ face_normals`` are :func:`vertex_normals` before normalising."""
        from scipy import sparse

        idx = self.merge[self.faces]  # (F, 3) merged vertex of each corner
        n_faces = len(self.faces)
        summed = sparse.csr_matrix((np.ones(idx.size), (idx.ravel(), np.repeat(
            np.arange(n_faces), 3))), shape=(len(self.vertices), n_faces))
        return summed[self.merge]  # every vertex takes its merged twin's sum


def _capsule(seg: Segment, n_around: int, n_along: int, n_cap: int):
    """Vertices (rest), uv in [0,1]^2, axial parameter t in [0,1], faces of one closed capsule."""
    axis = seg.end - seg.start
    length = np.linalg.norm(axis)
    a = axis / length
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    # Profile: (axial position along the axis, radius, t for skin weights), pole to pole.
    prof = []
    for k in range(n_cap, 0, -1):  # start cap (k = n_cap is nearest the pole)
        phi = k / (n_cap + 1) * np.pi / 2
        prof.append((-seg.r_start * np.sin(phi), seg.r_start * np.cos(phi), 0.0))
    for k in range(n_along + 1):
        t = k / n_along
        prof.append((t * length, seg.r_start + (seg.r_end - seg.r_start) * t, t))
    for k in range(1, n_cap + 1):
        phi = k / (n_cap + 1) * np.pi / 2
        prof.append((length + seg.r_end * np.sin(phi), seg.r_end * np.cos(phi), 1.0))
    prof = np.array(prof)
    rings = len(prof)
    theta = np.linspace(0, 2 * np.pi, n_around + 1)  # last column duplicates the first (seam)
    ct, st = np.cos(theta), np.sin(theta)
    radial = ct[None, :, None] * e1 + st[None, :, None] * e2  # (1, A+1, 3)
    verts = (seg.start + prof[:, 0, None, None] * a + prof[:, 1, None, None] * radial)
    verts = verts.reshape(-1, 3)
    total = prof[-1, 0] - prof[0, 0]
    vcoord = (prof[:, 0] - prof[0, 0]) / total
    uv = np.stack(np.broadcast_arrays(theta[None, :] / (2 * np.pi), vcoord[:, None]), -1).reshape(-1, 2)
    tpar = np.repeat(prof[:, 2], n_around + 1)
    cols = n_around + 1
    faces = []
    for r in range(rings - 1):
        for c in range(n_around):
            i0, i1 = r * cols + c, r * cols + c + 1
            j0, j1 = i0 + cols, i1 + cols
            faces.append((i0, j0, i1))
            faces.append((i1, j0, j1))
    # Close the poles with fans around a pole vertex each.
    pole0 = len(verts)
    pole1 = pole0 + 1
    poles = np.array([seg.start - seg.r_start * a, seg.end + seg.r_end * a])
    for c in range(n_around):
        faces.append((pole0, c, c + 1))
        last = (rings - 1) * cols
        faces.append((pole1, last + c + 1, last + c))
    verts = np.vstack([verts, poles])
    uv = np.vstack([uv, [[0.5, 0.0], [0.5, 1.0]]])
    tpar = np.append(tpar, [0.0, 1.0])
    faces = np.array(faces, dtype=np.int64)
    # Orient faces outwards (normals pointing away from the axis).
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(axis=1)
    foot = seg.start + np.clip((centre - seg.start) @ a, 0, length)[:, None] * a
    flip = np.einsum("ij,ij->i", n, centre - foot) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, uv, tpar, faces


ATLAS_TILES = 5  # the atlas is ATLAS_TILES x ATLAS_TILES tiles, one per segment
_BLEND = 0.25  # fraction of a segment near each end that blends into the neighbouring joint


def build_body(centres: np.ndarray = DEFAULT_CENTRES, *, n_around: int = 20, n_along: int = 10,
               n_cap: int = 4, girths: Mapping[str, float] | None = None) -> BodyMesh:
    """The skinned body mesh for a skeleton with rest joint centres ``centres`` (J, 3) and
    per-segment girth multipliers ``girths`` (see :func:`body_segments`). The topology (faces,
    uv, vertex count) depends only on ``n_around``, ``n_along`` and ``n_cap``, so bodies of
    different BDPs can share one vertex buffer."""
    centres = np.asarray(centres, dtype=float)
    segs = body_segments(centres, girths)
    if len(segs) > ATLAS_TILES ** 2:
        raise ValueError("more segments than atlas tiles")
    vs, uvs, ws, fs, sid = [], [], [], [], []
    offset = 0
    J = len(JOINT_NAMES)
    margin = 0.04
    for k, seg in enumerate(segs):
        v, uv, t, f = _capsule(seg, n_around, n_along, n_cap)
        tx, ty = k % ATLAS_TILES, k // ATLAS_TILES
        tile_uv = np.stack([(tx + margin + uv[:, 0] * (1 - 2 * margin)) / ATLAS_TILES,
                            (ty + margin + uv[:, 1] * (1 - 2 * margin)) / ATLAS_TILES], axis=1)
        w = np.zeros((len(v), J))
        own = JOINT_INDEX[seg.joint]
        w_start = np.zeros(len(v))
        w_end = np.zeros(len(v))
        if seg.blend_start is not None:
            w_start = 0.5 * np.clip(1 - t / _BLEND, 0, 1)
            w[:, JOINT_INDEX[seg.blend_start]] += w_start
        if seg.blend_end is not None:
            w_end = 0.5 * np.clip(1 - (1 - t) / _BLEND, 0, 1)
            w[:, JOINT_INDEX[seg.blend_end]] += w_end
        w[:, own] += 1 - w_start - w_end
        vs.append(v)
        uvs.append(tile_uv)
        ws.append(w)
        fs.append(f + offset)
        sid.append(np.full(len(v), k))
        offset += len(v)
    vertices = np.vstack(vs)
    # Seam vertices: the duplicated column of each capsule; map each to its twin for merging.
    _, first, inverse = np.unique(np.round(vertices, 9), axis=0, return_index=True,
                                  return_inverse=True)
    merge = first[inverse.ravel()]
    return BodyMesh(vertices, np.vstack(fs), np.vstack(uvs), np.vstack(ws),
                    np.concatenate(sid), merge, segs, centres)


def joint_transforms(positions: np.ndarray, global_rotations: np.ndarray,
                     centres: np.ndarray) -> np.ndarray:
    """Skinning transforms (..., J, 3, 4): ``x -> G_j (x - c_j) + p_j`` for each joint."""
    t = positions - np.einsum("...jab,jb->...ja", global_rotations, centres)
    return np.concatenate([global_rotations, t[..., None]], axis=-1)


def skin(body: BodyMesh, positions: np.ndarray, global_rotations: np.ndarray) -> np.ndarray:
    """Linear blend skinning: posed vertices (V, 3) from FK ``positions`` (J, 3) and
    ``global_rotations`` (J, 3, 3) of a skeleton with the body's rest centres."""
    T = joint_transforms(positions, global_rotations, body.centres)  # (J, 3, 4)
    blended = (body.sparse_weights @ T.reshape(len(T), 12)).reshape(-1, 3, 4)
    return np.einsum("vab,vb->va", blended[:, :, :3], body.vertices) + blended[:, :, 3]


def body_normals(body: BodyMesh, vertices: np.ndarray) -> np.ndarray:
    """:func:`vertex_normals` of the posed ``vertices`` (V, 3) of ``body`` through its cached
    sparse :attr:`BodyMesh.normal_matrix` (about 10x faster than ``np.add.at``)."""
    f = body.faces
    p0 = vertices[f[:, 0]]
    a = vertices[f[:, 1]] - p0
    b = vertices[f[:, 2]] - p0
    fn = np.empty_like(a)
    fn[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    fn[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    fn[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    n = body.normal_matrix @ fn
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, merge: np.ndarray | None = None
                   ) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); ``merge`` shares normals across seams."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = faces if merge is None else merge[faces]
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, idx[:, k], fn)
    if merge is not None:
        n = n[merge]
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def noise_texture(size: int = 1024, *, seed: int = 0, scales=(1.5, 3.0, 6.0, 12.0),
                  contrast: float = 1.0) -> np.ndarray:
    """A non-repeating grey-value texture (size, size) uint8: band-pass noise over several scales
    (Gaussian-smoothed white noise), stretched to roughly 30..225."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size))
    for s in scales:
        layer = cv2.GaussianBlur(rng.standard_normal((size, size)), (0, 0), s)
        acc += layer / layer.std()
    acc /= acc.std()
    img = 128 + 48 * contrast * acc
    return np.clip(img, 30, 225).astype(np.uint8)


def parent_of(joint: str) -> str | None:
    p = PARENTS[JOINT_INDEX[joint]]
    return None if p < 0 else JOINT_NAMES[p]
