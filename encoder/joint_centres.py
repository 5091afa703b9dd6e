"""Functional joint centres: where two neighbouring segments' point clusters turn about.

Each segment's key points move (nearly) rigidly. Over a window of frames, a cluster's pose
``(R_t, t_t)`` relative to a reference frame comes from the Kabsch fit of the points seen in
both frames. A joint centre is the point fixed in both of its segments, so in the reference
frame's coordinates ``a`` (in the parent's cluster) and ``b`` (in the child's) satisfy

    R_A,t a + t_A,t = R_B,t b + t_B,t     for every frame t,

linear least squares in ``(a, b)`` (the symmetrical centre of rotation estimation, SCoRE, of
Ehrig et al., J. Biomech. 2006). The window's motion decides how well each direction is
determined: a hinge (knee, elbow) leaves its axis direction free, a joint that barely moved
leaves all three. A weak ridge towards a prior position (the middle of the two clusters, or a
model's guess) fixes those directions, and the returned standard deviation of each centre,
from the residual and the normal matrix, says how far to trust it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from encoder.tracker import _kabsch

# (joint, parent segment, child segment): the joints whose two segments move relative to
# each other. The pelvis moves with the root (the sacroiliac is not fitted), so the root and
# the sacroiliac have no functional centre.
JOINT_SEGMENTS: tuple[tuple[str, str, str], ...] = (
    ("vl5", "pelvis", "torso"),
    ("skullbase", "neck", "head"),
    ("l_hip", "pelvis", "l_thigh"), ("r_hip", "pelvis", "r_thigh"),
    ("l_knee", "l_thigh", "l_shank"), ("r_knee", "r_thigh", "r_shank"),
    ("l_ankle", "l_shank", "l_foot"), ("r_ankle", "r_shank", "r_foot"),
    ("l_shoulder", "shoulders", "l_upper_arm"), ("r_shoulder", "shoulders", "r_upper_arm"),
    ("l_elbow", "l_upper_arm", "l_forearm"), ("r_elbow", "r_upper_arm", "r_forearm"),
    ("l_wrist", "l_forearm", "l_hand"), ("r_wrist", "r_forearm", "r_hand"),
)

# Segments that move as one rigid cluster (the shoulder girdle and the neck both hang from vt1).
_RIGID_GROUPS = {"neck": ("neck", "shoulders"), "shoulders": ("neck", "shoulders")}


@dataclass(frozen=True)
class JointCentre:
    """A functional joint centre over a window: ``positions`` (W, 3) in world coordinates
    (NaN where a cluster's pose is unknown), ``cov`` (W, 3, 3) their covariance (m^2; huge
    along directions the motion did not determine), and ``sigma`` (m), the standard deviation
    of the least-determined direction."""

    joint: str
    positions: np.ndarray
    cov: np.ndarray
    sigma: float


def cluster_poses(points: np.ndarray, members: np.ndarray, *, min_points: int = 3
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid poses of one cluster over a window relative to its reference frame.

    ``points`` (W, K, 3) with NaN where missing; ``members`` the cluster's point indices.
    Returns rotations (W, 3, 3), translations (W, 3) mapping reference-frame coordinates to
    frame t (NaN where fewer than ``min_points`` points are shared with the reference), and the
    reference frame's index (the one seeing most of the cluster).
    """
    pts = points[:, members]
    seen = np.all(np.isfinite(pts), axis=-1)
    W = pts.shape[0]
    ref = int(np.argmax(seen.sum(axis=1)))
    shape = pts[ref].copy()  # the cluster's shape, in frame ``ref``'s world coordinates
    known = seen[ref].copy()
    R = np.full((W, 3, 3), np.nan)
    t = np.full((W, 3), np.nan)
    for _round in range(3):
        # Poses against the current shape, then the shape as the mean of the frames mapped
        # back (generalised Procrustes): one noisy frame no longer defines every pose.
        R[:] = np.nan
        t[:] = np.nan
        for w in range(W):
            common = seen[w] & known
            if common.sum() < min_points:
                continue
            src, dst = shape[common], pts[w, common]
            if np.linalg.matrix_rank(src - src.mean(axis=0), tol=1e-4) < 2:
                continue  # collinear points do not fix a rotation
            Rw, ca, cb = _kabsch(src, dst)
            R[w], t[w] = Rw, cb - Rw @ ca
        ok = np.all(np.isfinite(t), axis=1)
        if not ok.any():
            break
        back = np.einsum("wba,wkb->wka", R[ok], pts[ok] - t[ok, None])  # R^T (X - t)
        count = seen[ok].sum(axis=0)
        new_shape = np.where(seen[ok, :, None], back, 0.0).sum(axis=0) / np.maximum(count, 1)[:, None]
        new_shape[count == 0] = np.nan
        # Keep the gauge of frame ``ref``: align the mean shape onto the old one.
        have = np.all(np.isfinite(new_shape), axis=1) & known
        if have.sum() >= min_points:
            Rg, ca, cb = _kabsch(new_shape[have], shape[have])
            new_shape = (new_shape - ca) @ Rg.T + cb
        known = np.all(np.isfinite(new_shape), axis=1)
        shape = np.where(known[:, None], new_shape, shape)
    return R, t, ref


def functional_centre(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray,
                      prior: np.ndarray, *, ridge: float = 1e-6, noise_floor: float = 1e-3
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """SCoRE: the centre fixed in two clusters whose poses (W frames) are (Ra, ta), (Rb, tb),
    both mapping one reference frame's world coordinates to frame t.

    ``prior`` (3,) is the ridge's target for the centre at the reference frame; ``ridge`` is
    relative to the normal matrix's mean eigenvalue, so it only decides the directions the
    motion leaves (nearly) free. The residual's RMS, floored at ``noise_floor`` (m), scales
    the covariance. Returns the per-frame centres (W, 3), their covariances (W, 3, 3) and the
    least-determined direction's standard deviation."""
    ok = np.all(np.isfinite(ta), axis=1) & np.all(np.isfinite(tb), axis=1)
    W = ta.shape[0]
    out = np.full((W, 3), np.nan)
    cov_out = np.full((W, 3, 3), np.nan)
    n = int(ok.sum())
    if n < 3:
        return out, cov_out, np.inf
    A = np.concatenate([Ra[ok], -Rb[ok]], axis=2).reshape(3 * n, 6)
    b = (tb[ok] - ta[ok]).reshape(3 * n)
    x0 = np.concatenate([prior, prior])
    AtA = A.T @ A
    lam = ridge * np.trace(AtA) / 6
    N = AtA + lam * np.eye(6)
    x = x0 + np.linalg.solve(N, A.T @ (b - A @ x0))
    resid = A @ x - b
    s2 = max(float(resid @ resid) / max(3 * n - 6, 1), noise_floor ** 2)
    cov_x = s2 * np.linalg.inv(N)
    M = 0.5 * np.concatenate([Ra[ok], Rb[ok]], axis=2)  # world centre = M x + (ta + tb) / 2
    out[ok] = np.einsum("wab,b->wa", M, x) + 0.5 * (ta[ok] + tb[ok])
    # Each frame's poses are noisy too: the two clusters' versions of the centre disagree by
    # about twice what their mean is off, per coordinate sqrt(mean |ca - cb|^2 / 12).
    gap = resid.reshape(n, 3)
    frame_var = max(float(np.mean(np.sum(gap ** 2, axis=1))) / 12, noise_floor ** 2 / 3)
    cov_out[ok] = np.einsum("wab,bc,wdc->wad", M, cov_x, M) + frame_var * np.eye(3)
    sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(cov_out[ok][0]))))
    return out, cov_out, sigma


def functional_centres(points: np.ndarray, parts, *, ridge: float = 1e-6,
                       min_points: int = 3) -> list[JointCentre]:
    """The functional joint centres of :data:`JOINT_SEGMENTS` a window of key points
    ``points`` (W, K, 3) of body parts ``parts`` (K segment names) determines."""
    points = np.asarray(points, dtype=float)
    parts = np.asarray(list(parts))
    poses: dict[str, tuple] = {}

    def pose(seg: str):
        if seg not in poses:
            group = _RIGID_GROUPS.get(seg, (seg,))
            members = np.flatnonzero(np.isin(parts, group))
            if members.size < min_points:
                poses[seg] = None
            else:
                R, t, ref = cluster_poses(points, members, min_points=min_points)
                # World poses: reference-frame coordinates are the world at frame ``ref``.
                poses[seg] = (R, t, ref, members)
        return poses[seg]

    out = []
    for joint, parent, child in JOINT_SEGMENTS:
        pa, pb = pose(parent), pose(child)
        if pa is None or pb is None:
            continue
        Ra, ta, ref_a, ma = pa
        Rb, tb, ref_b, mb = pb
        # Each cluster's poses map the world at its own reference frame to frame t; re-base the
        # child's on the parent's frame ref_a: X_t = Rb Rr^T (X - tr) + tb, (Rr, tr) its pose
        # at ref_a.
        if ref_a != ref_b:
            if not np.all(np.isfinite(tb[ref_a])):
                continue
            Rr, tr = Rb[ref_a], tb[ref_a]
            Rb = np.einsum("wab,cb->wac", Rb, Rr)
            tb = tb - np.einsum("wab,b->wa", Rb, tr)
        # The ridge's target: midway between the two clusters at frame ref_a. Where none of
        # the parent's points is seen there, no centre (it could only come out NaN).
        parent_seen = np.isfinite(points[ref_a, ma]).all(axis=-1)
        if not parent_seen.any():
            continue
        ca = points[ref_a, ma[parent_seen]].mean(axis=0)
        child_seen = np.isfinite(points[ref_a, mb]).all(axis=-1)
        prior = 0.5 * (ca + points[ref_a, mb[child_seen]].mean(axis=0)) if child_seen.any() \
            else ca
        pos, cov, sigma = functional_centre(Ra, ta, Rb, tb, prior, ridge=ridge)
        out.append(JointCentre(joint, pos, cov, sigma))
    return out
