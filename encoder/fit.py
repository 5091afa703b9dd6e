"""Stick-man fitting: from tracked 3-D key points to H-Anim joint angles (BAPs) and a BDP.

Each key point is rigidly attached to its segment's joint: ``X_k = p_j + G_j o_k`` with ``o_k``
its offset in the joint's rest-aligned frame. The parameters are the BAP values (SI units) of
the degrees of freedom the points observe (:data:`FIT_BAPS`); hinge twists, fingers and other
vertebrae are masked out, not invented.

1. :func:`estimate_body` (the thin BDP estimator): over a window of frames, one nonlinear least
   squares solve of every frame's pose, every point's offset and the body's scale (the BDP is the
   H-Anim default skeleton scaled), with a weak neutral-pose prior fixing the gauge of end segments.
2. :class:`PoseFitter`: per frame, nonlinear least squares over the pose with the body fixed,
   joint limits as bounds, a temporal smoothness prior, warm-started from the previous frame,
   tolerant of missing points (NaN).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from protocol.bap_table import BAP_BY_NAME, NUM_BAPS
from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX, baps_to_pose_batch, forward_kinematics

log = logging.getLogger(__name__)

_DEG = np.pi / 180

# (BAP name, lower, upper) in degrees or metres; the fitted degrees of freedom.
_FIT = [
    ("HumanoidRoot_tr_lateral", -50, 50), ("HumanoidRoot_tr_vertical", -2, 2),
    ("HumanoidRoot_tr_frontal", -50, 50),
    ("HumanoidRoot_rt_body_turn", -720, 720), ("HumanoidRoot_rt_body_tilt", -90, 90),
    ("HumanoidRoot_rt_body_roll", -90, 90),
    ("vl5tilt", -45, 45), ("vl5torsion", -45, 45), ("vl5roll", -45, 45),
    ("vt1tilt", -30, 30), ("vt1torsion", -30, 30), ("vt1roll", -30, 30),
    ("skullbase_tilt", -60, 60), ("skullbase_torsion", -80, 80), ("skullbase_roll", -45, 45),
]
for _s in ("l_", "r_"):
    _FIT += [
        (_s + "hip_flexion", -40, 130), (_s + "hip_abduct", -30, 60), (_s + "hip_twisting", -45, 45),
        (_s + "knee_flexion", -5, 150), (_s + "ankle_flexion", -50, 40),
        (_s + "shoulder_flexion", -70, 180), (_s + "shoulder_abduct", -30, 180),
        (_s + "shoulder_twisting", -90, 90), (_s + "elbow_flexion", -5, 150),
        (_s + "wrist_flexion", -80, 80), (_s + "wrist_pivot", -30, 30),
    ]

FIT_BAPS: tuple[int, ...] = tuple(BAP_BY_NAME[n].id for n, _, _ in _FIT)
"""BAP ids the fit determines, in parameter order."""
_IS_TRANSLATION = np.array([BAP_BY_NAME[n].kind == "translation" for n, _, _ in _FIT])
_LOWER = np.array([lo if t else lo * _DEG for (_, lo, _), t in zip(_FIT, _IS_TRANSLATION)])
_UPPER = np.array([hi if t else hi * _DEG for (_, _, hi), t in zip(_FIT, _IS_TRANSLATION)])
_TURN = FIT_BAPS.index(BAP_BY_NAME["HumanoidRoot_rt_body_turn"].id)
P = len(FIT_BAPS)


def fit_mask() -> np.ndarray:
    """The BAP mask (296,) bool of the fitted degrees of freedom."""
    mask = np.zeros(NUM_BAPS, bool)
    mask[np.array(FIT_BAPS) - 1] = True
    return mask


def params_to_values(params: np.ndarray) -> np.ndarray:
    """BAP values (..., 296) in SI units from fit parameters (..., P)."""
    params = np.asarray(params, dtype=float)
    values = np.zeros(params.shape[:-1] + (NUM_BAPS,))
    values[..., np.array(FIT_BAPS) - 1] = params
    return values


@dataclass(frozen=True)
class Body:
    """The subject as the encoder estimated it: rest joint centres (the BDP) and the key points'
    offsets ``offsets`` (K, 3) from their joints ``point_joint`` (K,) indices."""

    centres: np.ndarray
    point_joint: np.ndarray
    offsets: np.ndarray
    scale: float


def model_points(params: np.ndarray, centres: np.ndarray, point_joint: np.ndarray,
                 offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Key points (..., K, 3) and joint positions (..., J, 3) of poses ``params`` (..., P)."""
    rots, trans = baps_to_pose_batch(params_to_values(params))
    pos, glob = forward_kinematics(rots, trans, centres)
    pts = pos[..., point_joint, :] + np.einsum("...kab,kb->...ka", glob[..., point_joint, :, :],
                                               offsets)
    return pts, pos


def initial_heading(points: np.ndarray) -> float:
    """Body turn (rad) facing the direction the point cloud's centroid moves in (T, K, 3)."""
    c = np.nanmean(points, axis=1)
    ok = np.all(np.isfinite(c), axis=1)
    if ok.sum() < 2:
        return 0.0
    d = c[ok][-1] - c[ok][0]
    if np.hypot(d[0], d[2]) < 0.05:
        return 0.0
    return float(np.arctan2(d[0], d[2]))


def _surface_distance(rest_points: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                      r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Signed distance (K,) of rest-pose points from their segments' capsule surfaces."""
    axis = ends - starts
    length2 = np.einsum("ka,ka->k", axis, axis)
    t = np.clip(np.einsum("ka,ka->k", rest_points - starts, axis) / length2, 0, 1)
    foot = starts + t[:, None] * axis
    return np.linalg.norm(rest_points - foot, axis=1) - (r0 + (r1 - r0) * t)


def estimate_body(points: np.ndarray, point_joints, point_parts=None, *, prior: float = 0.02,
                  surface: float = 0.5, max_nfev: int = 80) -> tuple[Body, np.ndarray]:
    """Estimate the body (scale, point offsets) and the poses of a window of frames.

    Parameters
    ----------
    points : ndarray of shape (W, K, 3)
        Triangulated key points, NaN where missing.
    point_joints : sequence of K joint names (the joint each point's segment hangs from).
    point_parts : sequence of K segment names, optional
        With them, a generic body model (``shared.body.body_segments``) keeps each point near
        its segment's surface (weight ``surface``), which fixes where the bones lie inside
        the point clouds.
    prior : float
        Weight (metres per radian) of the neutral-pose prior fixing end segments' gauge.

    Returns
    -------
    body : Body
    params : ndarray of shape (W, P)
    """
    points = np.asarray(points, dtype=float)
    W, K, _ = points.shape
    pj = np.array([JOINT_INDEX[j] for j in point_joints])
    seen = np.all(np.isfinite(points), axis=-1)
    if seen[0].sum() < 6:
        raise ValueError(f"points: too few key points seen in the first frame ({seen[0].sum()})")
    # Initial guess: neutral pose at the heading of travel, root under the point cloud.
    params0 = np.zeros((W, P))
    params0[:, _TURN] = initial_heading(points)
    rest_pts, _ = model_points(np.zeros(P), DEFAULT_CENTRES, pj, np.zeros((K, 3)))
    for w in range(W):
        shift = np.nanmean(points[w] - rest_pts, axis=0)
        params0[w, :3] = np.where(np.isfinite(shift), shift, 0.0)[[0, 1, 2]]
    # Offsets from frame 0 in the initial pose.
    _, pos0 = model_points(params0[0], DEFAULT_CENTRES, pj, np.zeros((K, 3)))
    rots0, _ = baps_to_pose_batch(params_to_values(params0[0]))
    _, glob0 = forward_kinematics(rots0, params0[0, :3], DEFAULT_CENTRES)
    first = np.where(seen[0], 0, np.argmax(seen, axis=0))
    ref = points[first, np.arange(K)]
    offsets0 = np.einsum("kba,kb->ka", glob0[pj], ref - pos0[pj])
    offsets0[~np.isfinite(offsets0)] = 0.0
    x0 = np.concatenate([params0.ravel(), offsets0.ravel(), [1.0]])
    lo = np.concatenate([np.tile(_LOWER, W), np.full(3 * K, -0.5), [0.5]])
    hi = np.concatenate([np.tile(_UPPER, W), np.full(3 * K, 0.5), [1.5]])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    obs = np.flatnonzero(seen.ravel())  # observed (w, k) pairs
    prior_w = np.where(_IS_TRANSLATION, 0.0, prior)
    if point_parts is not None:
        from shared.body import body_segments

        segs = {sg.name: sg for sg in body_segments(DEFAULT_CENTRES)}
        try:
            chosen = [segs[p] for p in point_parts]
        except KeyError as exc:
            raise ValueError(f"point_parts: unknown body part {exc.args[0]!r}") from None
        seg_start = np.array([sg.start for sg in chosen])
        seg_end = np.array([sg.end for sg in chosen])
        seg_r0 = np.array([sg.r_start for sg in chosen])
        seg_r1 = np.array([sg.r_end for sg in chosen])

    def unpack(x):
        return (x[:W * P].reshape(W, P), x[W * P:W * P + 3 * K].reshape(K, 3), x[-1])

    def fun(x):
        params, offsets, scale = unpack(x)
        pts, _ = model_points(params, DEFAULT_CENTRES * scale, pj, offsets)
        r_pts = (pts - points).reshape(W * K, 3)[obs].ravel()
        parts = [r_pts, (params * prior_w).ravel()]
        if point_parts is not None:
            rest = DEFAULT_CENTRES[pj] + offsets / scale
            parts.append(surface * scale * _surface_distance(rest, seg_start, seg_end, seg_r0,
                                                             seg_r1))
        return np.concatenate(parts)

    n_res = 3 * obs.size + W * P + (K if point_parts is not None else 0)
    S = lil_matrix((n_res, x0.size), dtype=int)
    for r, wk in enumerate(obs):
        w, k = divmod(int(wk), K)
        rows = slice(3 * r, 3 * r + 3)
        S[rows, w * P:(w + 1) * P] = 1
        S[rows, W * P + 3 * k:W * P + 3 * k + 3] = 1
        S[rows, x0.size - 1] = 1
    for i in range(W * P):
        S[3 * obs.size + i, i] = 1
    if point_parts is not None:
        for k in range(K):
            S[3 * obs.size + W * P + k, W * P + 3 * k:W * P + 3 * k + 3] = 1
            S[3 * obs.size + W * P + k, x0.size - 1] = 1
    sol = least_squares(fun, x0, bounds=(lo, hi), jac_sparsity=S.tocsr(), method="trf",
                        x_scale="jac", max_nfev=max_nfev)
    params, offsets, scale = unpack(sol.x)
    rms = np.sqrt(np.mean(sol.fun[:3 * obs.size] ** 2)) if obs.size else np.nan
    log.info("body estimate: scale %.4f, point RMS %.1f mm over %d frames (%s)", scale,
             rms * 1e3, W, sol.message)
    return Body(DEFAULT_CENTRES * scale, pj, offsets, float(scale)), params


class PoseFitter:
    """Per-frame pose fit with the body fixed, warm-started and smoothed over time."""

    def __init__(self, body: Body, *, smooth: float = 0.01, smooth_translation: float = 0.3,
                 prior: float = 0.002, max_nfev: int = 12) -> None:
        self.body = body
        self._w_smooth = np.where(_IS_TRANSLATION, smooth_translation, smooth)
        self._w_prior = np.where(_IS_TRANSLATION, 0.0, prior)
        self._max_nfev = max_nfev
        self._prev: np.ndarray | None = None
        self._prev2: np.ndarray | None = None
        self.last_rms = np.nan

    def reset(self, params: np.ndarray | None = None) -> None:
        self._prev = None if params is None else np.asarray(params, float).copy()
        self._prev2 = None

    def predict(self) -> np.ndarray | None:
        """Constant-velocity prediction of the next pose (P,) or None before the first fit."""
        if self._prev is None:
            return None
        if self._prev2 is None:
            return self._prev.copy()
        return self._prev + (self._prev - self._prev2)

    def predicted_points(self) -> np.ndarray | None:
        """Key points (K, 3) of the predicted next pose (for re-acquiring lost points)."""
        pred = self.predict()
        if pred is None:
            return None
        pts, _ = model_points(pred, self.body.centres, self.body.point_joint, self.body.offsets)
        return pts

    def fit(self, points: np.ndarray) -> np.ndarray:
        """Pose parameters (P,) for one frame of key points (K, 3), NaN = missing."""
        points = np.asarray(points, dtype=float)
        seen = np.all(np.isfinite(points), axis=-1)
        x_pred = self.predict()
        if x_pred is None:
            raise RuntimeError("PoseFitter.fit needs reset(params) with an initial pose first")
        anchor = self._prev
        x0 = np.clip(x_pred, _LOWER + 1e-9, _UPPER - 1e-9)
        if seen.sum() < 3:
            log.debug("only %d points seen: holding the predicted pose", seen.sum())
            result = x0
        else:
            b = self.body
            target = points[seen]
            pj, off = b.point_joint[seen], b.offsets[seen]

            def residuals(X):  # X (B, P) -> (B, R)
                pts, _ = model_points(X, b.centres, pj, off)
                r = (pts - target).reshape(X.shape[0], -1)
                return np.concatenate([r, (X - anchor) * self._w_smooth, X * self._w_prior],
                                      axis=1)

            h = 1e-6

            def fun(x):
                return residuals(x[None])[0]

            def jac(x):
                X = np.vstack([x, x + h * np.eye(P)])
                R = residuals(X)
                return ((R[1:] - R[0]) / h).T

            sol = least_squares(fun, x0, jac=jac, bounds=(_LOWER, _UPPER), method="trf",
                                max_nfev=self._max_nfev, x_scale=1.0)
            result = sol.x
            n = 3 * int(seen.sum())
            self.last_rms = float(np.sqrt(np.mean(sol.fun[:n] ** 2)))
        self._prev2, self._prev = self._prev, result.copy()
        return result
