"""Which views of the key points the body itself hides: self-occlusion from the fitted skeleton.

A template tracker cannot tell a point's patch from the arm or leg that passes in front of it:
the reference match converges on the occluder's texture and the point slides with it (on the
studio's 07_01 walk a thigh point seen by two views followed the swinging hand 230 mm off
before any filter noticed; its part had no other tracked point to contradict it). The fitted
skeleton knows where every segment will be, so it can say beforehand which lines of sight the
body blocks.

The body is the decoder's own surface model (:func:`shared.body.body_segments`, the tapered
capsules with the estimated girths) on the estimated skeleton, each capsule approximated by a
chain of overlapping spheres (spacing a quarter of the smaller radius: the scallops between
them are under 1 % of the radius deep). A point's view is occluded when the ray from the
camera centre to the point enters a sphere of another segment at least ``margin`` in front of
the point: points near a joint may sit slightly inside the neighbouring capsule; by default
the segment the point belongs to does not hide it. ``pad`` widens (or, negative, narrows) every
sphere: the tracker's patch covers a neighbourhood of the point, not only its ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.body import SEGMENT_NAMES, body_segments
from shared.skeleton import JOINT_INDEX

__all__ = ["BodySpheres", "occluded_views"]

#: Sphere spacing along a capsule's axis, as a fraction of its smaller radius.
SPACING = 0.25
#: Metres in front of a point the line of sight must enter another segment to hide it.
MARGIN_M = 0.02


@dataclass(frozen=True)
class BodySpheres:
    """The body's capsules as spheres in the rest pose: ``centres`` (M, 3), ``radii`` (M,),
    ``joint`` (M,) index of the joint each moves with, ``segment`` (M,) index into
    :data:`shared.body.SEGMENT_NAMES`; ``rest_joints`` (J, 3) the skeleton they were built on."""

    centres: np.ndarray
    radii: np.ndarray
    joint: np.ndarray
    segment: np.ndarray
    rest_joints: np.ndarray

    @classmethod
    def build(cls, joint_centres: np.ndarray, girths: dict | None = None) -> BodySpheres:
        """Spheres of the capsules of a skeleton with rest joint centres (J, 3) and girths."""
        cs, rs, js, ss = [], [], [], []
        for s, seg in enumerate(body_segments(joint_centres, girths)):
            length = float(np.linalg.norm(seg.end - seg.start))
            n = max(2, int(np.ceil(length / (SPACING * min(seg.r_start, seg.r_end)))) + 1)
            t = np.linspace(0.0, 1.0, n)
            cs.append(seg.start + t[:, None] * (seg.end - seg.start))
            rs.append(seg.r_start + t * (seg.r_end - seg.r_start))
            js.append(np.full(n, JOINT_INDEX[seg.joint]))
            ss.append(np.full(n, s))
        return cls(np.concatenate(cs), np.concatenate(rs), np.concatenate(js),
                   np.concatenate(ss), np.asarray(joint_centres, float).copy())

    def posed(self, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """Sphere centres (M, 3) for world joint ``positions`` (J, 3) and ``rotations``
        (J, 3, 3)."""
        J = len(self.rest_joints)
        positions = np.asarray(positions, float)
        rotations = np.asarray(rotations, float)
        if positions.shape != (J, 3) or rotations.shape != (J, 3, 3):
            raise ValueError(f"positions and rotations must have shapes ({J}, 3) and ({J}, 3, "
                             f"3), got {positions.shape} and {rotations.shape}")
        j = self.joint
        local = self.centres - self.rest_joints[j]
        return positions[j] + np.einsum("mab,mb->ma", rotations[j], local)


def segment_index(parts) -> np.ndarray:
    """Index into :data:`shared.body.SEGMENT_NAMES` of each part label (-1: no segment)."""
    lookup = {name: i for i, name in enumerate(SEGMENT_NAMES)}
    return np.array([lookup.get(str(p), -1) for p in parts], dtype=np.int64)


def occluded_views(cameras, points: np.ndarray, own_segment: np.ndarray,
                   spheres: BodySpheres, centres: np.ndarray, *, margin: float = MARGIN_M,
                   pad: float = 0.0, located: np.ndarray | None = None,
                   own_hides: bool = False) -> np.ndarray:
    """(C, N) bool: where the body hides point n from camera c.

    Parameters
    ----------
    cameras : sequence of :class:`shared.camera.Camera`
    points : ndarray of shape (N, 3)
        World positions of the points (NaN: unknown, never occluded).
    own_segment : ndarray of shape (N,)
        Each point's segment index (:func:`segment_index`; -1 for none).
    spheres : BodySpheres
        The body, whose posed sphere centres are ``centres`` (M, 3) (:meth:`BodySpheres.posed`).
    margin : float
        Metres in front of the point the ray must enter another segment.
    pad : float
        Metres added to every sphere's radius (negative: the occluders shrink; +1 cm cost
        tracked pairs on the studio, -1 cm missed hidden views).
    located : ndarray of shape (J,), optional
        Which joints' segments are where the skeleton puts them (seen); the others, placed by
        priors alone, hide nothing.
    own_hides : bool
        The point's own segment hides it too (its far side, turned away from the camera).
        With the studio's true pose and body this finds 98 % of the hidden views of its
        07_01 walk against 81 % without; from the fitted skeleton's prediction, where the
        estimated offsets put points a centimetre or two off the capsules, it wrongly hid
        enough seen views to cost tracked pairs on four of five sequences, so it is off.
    """
    points = np.asarray(points, float)
    own_segment = np.asarray(own_segment)
    N = len(points)
    out = np.zeros((len(cameras), N), bool)
    ok = np.isfinite(points).all(axis=1)
    if not ok.any():
        return out
    idx = np.flatnonzero(ok)
    X = points[idx]
    use = np.ones(len(spheres.radii), bool) if located is None else np.asarray(located)[
        spheres.joint]
    if not use.any():
        return out
    r = np.maximum(spheres.radii[use] + pad, 0.0)
    centres = centres[use]
    other = (np.ones((len(idx), int(use.sum())), bool) if own_hides
             else spheres.segment[None, use] != own_segment[idx, None])  # (n, M)
    for c, cam in enumerate(cameras):
        o = cam.centre
        ray = X - o
        dist = np.linalg.norm(ray, axis=1)
        u = ray / dist[:, None]
        rel = centres - o  # (M, 3)
        along = u @ rel.T  # (n, M): distance along each ray to each sphere's closest point
        d2 = np.sum(rel * rel, axis=1)[None, :] - along * along
        chord = r[None, :] ** 2 - d2
        with np.errstate(invalid="ignore"):
            entry = along - np.sqrt(np.where(chord > 0, chord, np.nan))
        hit = (chord > 0) & other & (entry > 0) & (entry < dist[:, None] - margin)
        out[c, idx] = hit.any(axis=1)
    return out
