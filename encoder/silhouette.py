"""Silhouettes for the per-frame fit: a lost limb moved to explain the foreground the rest of
the body leaves unexplained.

A limb none of whose key points the tracker places this frame is the fit's guess (held, or
its counterpart's pose half a stride before: :data:`encoder.fit.GAIT_HALF_PERIOD_S`), and a
far-side arm lost for a while is guessed 10-45 cm off. The cameras still see it wherever it
swings clear of the torso, and against a static background (the studio's plates, or
``encode --background``) that is foreground no placed segment covers.
:class:`HeldLimbRefiner` draws the body's placed segments into each view (capsules as thick
lines), takes what foreground they leave near the limb, and moves the lost limb's rotations,
from the fit's pose and held near it by a prior, so that its capsules (upper and lower limb,
hand or foot) cover that remainder while samples along its bones stay inside the silhouette.
Its joints stay near the fit's place along the body's left-right axis (:data:`LATERAL_WEIGHT`):
a walker's limbs swing in the sagittal plane, and seen from the side the outline hardly tells
a limb's place across it.
A sample over the placed body is not held against the limb (it may be hidden behind it); one
over the backdrop is. A limb hidden behind the torso in every view leaves no remainder and is
left alone. A second pass moves each limb the fit's points do place the same way, those
points held at their tracked places (:data:`POINT_WEIGHT`): the outline corrects the turn
about the bone that the body estimate's offsets can carry. The moved pose is the frame's
output only: fed back to the fitter, the moved limb's predictions let the tracker find lost
points again on wrong places. What the encoder feeds back is the seen limbs' points' offsets,
medians of their places in the moved poses over many frames
(``encoder.service.OUTLINE_OFFSETS``).

Measured on the sets of ``bapcast bench sequences`` (50 frames, through tracking): see
:data:`ANCHOR` and docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from encoder.fit import _PARAM_JOINT, LIMB_OF_JOINT, PoseFitter, _jit, _kinematics
from encoder.tracker import abs_diff, foreground_threshold
from shared.body import body_segments
from shared.camera import Rig
from shared.skeleton import JOINT_INDEX

__all__ = ["ANCHOR", "LATERAL_WEIGHT", "POINT_WEIGHT", "HeldLimbRefiner", "RefineJob",
           "foreground", "signed_distance"]

MIN_BLOB_PX = 40
"""Least area (px) of a foreground blob :func:`foreground` keeps (a leg the image border cuts
off the body is a blob of its own)."""
ANCHOR = 0.2
"""Weight (metres per radian) holding each moved rotation near the fit's value: a rotation
moved by 0.1 rad costs as much as a bone sample 2 cm outside the silhouette. On the sets (fit
MPJPE, tuned / held-out): 0.2 21.36 / 23.15 mm, 0.1 21.29 / 23.13 (the cover's weight 1,
SciPy's solver); with the remainder itself as the samples' target and the pose fed back,
0.2 22.74 / 24.33, 0.5 22.82 / 24.53."""
NEAR_PX = 40.0
"""Unexplained foreground within this many pixels of the limb's capsules (as the fit placed
it) is the limb's to explain; farther, it is something else (another limb's leftover)."""
COVER_STRIDE_PX = 2
"""The remainder is taken on a grid of this pitch (px)."""
COVER_PIXELS = 150
"""Most remainder pixels a view contributes (evenly thinned beyond)."""
COVER_WEIGHT = 16.0
"""Weight of the remainder's cover against the bone samples': each view's remainder pixels
together weigh sixteen times the samples, whatever their number. On the sets (fit MPJPE, tuned /
held-out): 1 21.35 / 23.14 mm, 2 21.29 / 23.01, 0.5 21.60 / 23.36 (the solver before); with
the lateral hold, the guessed BAPs and the smoother's lag at 4, 2 20.30 / 22.13, 4 20.20 /
22.00; with the seen limbs' pass too, 2 20.12 / 22.00 mm and 9.42 / 9.35 degrees, 4 19.91 /
21.78 mm and 9.18 / 9.25 degrees, 8 19.68 / 21.63 mm and 8.98 / 9.16 degrees, 16 19.48 /
21.43 mm and 8.80 / 9.12 degrees, 32 19.55 / 21.51 mm and 8.70 / 9.17 degrees."""
DILATE_PX = 3
"""Pixels each placed segment's drawn outline is widened by (the model's girths and the
segments' places are not exact)."""
SAMPLES = (0.3, 0.6, 0.9)
"""Where along each moved segment's axis (start 0, end 1) its bone is sampled (kept inside
the silhouette)."""
ROI_MARGIN_PX = 80
"""Pixels around the limb's projected samples each view's silhouette is worked out in (the
remainder it may cover lies within NEAR_PX of it). Sets (fit MPJPE, tuned / held-out): 80
21.02 / 22.67 mm, 120 21.03 / 22.66, the crop's area and cost about 0.6 times."""
LATERAL_WEIGHT = 0.5
"""Weight (per metre) holding each moved segment's ends at their place along the body's
left-right axis (the root's) as the fit put them. A walker's limbs swing in the sagittal
plane, so their lateral place is what the fit's guess knows best (the points, the gait
prior's mirrored counterpart), and seen from the side, as the studio's row of cameras sees a
walker crossing the view, it is their depth, which the outlines hardly tell (one pixel of
disparity between the outer cameras is 26 mm): without it the cover moved 07_01's far wrist
40 -> 61 mm RMS in depth. On the sets (fit MPJPE, tuned / held-out): none 20.87 / 22.41 mm;
0.5 20.48 / 22.22; held along the centre camera's axis instead (here nearly the same
direction), 0.25 20.63 / 22.18, 0.5 20.59 / 22.23, 1 20.61 / 22.34, 2 20.63 / 22.39; along
the mean of the cameras' rays to the limb (14 degrees off it where the walker is), 0.5 20.79 /
22.36."""
SEEN_POINT_TOL_M = 0.03
"""A seen limb's move in :meth:`HeldLimbRefiner.refine`'s second pass is not kept where it
takes the limb's points further than this RMS (m) from their tracked places: the fit keeps
only points it reaches within 3 cm, and an outline that pulls them further is not the limb's.
Once the fit bent the spine as the truth does (:data:`encoder.fit.POSTURE_PRIOR`), 07_01's
near arm, fitted within 2-6 mm at the elbow with 6-8 points, was moved 72-121 mm off in the
five frames after the window: its capsules pulled over foreground the leaning torso's capsules
leave uncovered. Sets (fit MPJPE tuned / held-out, with the posture priors and
:data:`encoder.fit.HANGING_ARMS`): 17.14 / 18.67 mm without, 16.95 / 17.98 with. Alone, on the
fit before those (the spine pulled to the rest pose), it cost: 19.34 / 21.03 -> 19.70 / 21.39.
At 2 cm: 16.87 / 18.72 mm; at 5 cm: 17.16 / 18.32."""
POINT_WEIGHT = 3.0
"""Weight (per metre) of a seen limb's tracked points against their places on the moved limb,
in :meth:`HeldLimbRefiner.refine`'s second pass (limbs a point places, their rotations moved
to cover their outline as a held limb's are, the points holding them): the body estimate's
offsets of a limb's points can sit turned about the bone with the joint angle turned back
(02_01's near wrist 27 mm off in every frame, its joint centres within 1 mm), which the
outline, across the bone, pins. On the sets (fit MPJPE, tuned / held-out): without the pass
20.30 / 22.13 mm, joint angles 9.87 / 9.64 degrees; at 3 20.12 / 22.00 mm, 9.42 / 9.35
degrees; `bench fitting`'s path at 1: 02_01 15.86 mm (its ankles 10 -> 14 mm), 07_01 15.51;
at 3: 15.60, 15.68 (07_01's left ankle 33 -> 25 mm, near wrist 17 -> 16)."""
MAX_NFEV = 12
"""Most residual evaluations of a frame's refinement (sets: 6 21.38 / 23.19 mm, 12 21.36 /
23.15, 24 21.36 / 23.14, with SciPy's solver)."""

# Each moved joint's limb (the fit's): the limb's segments are moved, and left out of the
# explained foreground.
_LIMB = LIMB_OF_JOINT
_LIMB_JOINTS = {limb: {j for j, name in _LIMB.items() if name == limb}
                for limb in sorted(set(_LIMB.values()))}  # each limb's joints


def _limb_dofs(joints: set[str]) -> np.ndarray:
    """The pose parameters (indices) that turn the limb joints ``joints``."""
    return np.array([i for i, j in enumerate(_PARAM_JOINT) if j in joints], np.int64)


FOREGROUND_LEAST = 3.0
"""Grey levels a foreground pixel differs from its plate by at least (:func:`foreground`)."""


def foreground(image: np.ndarray, plate: np.ndarray, threshold: float = FOREGROUND_LEAST,
               box: tuple[int, int, int, int] | None = None,
               least: float | None = None) -> np.ndarray:
    """The body's silhouette (H, W) uint8 0/1 against a background plate: pixels differing by
    more than :func:`encoder.tracker.foreground_threshold` of the whole image (at least
    ``threshold`` grey levels; the tracker's patch masks use the same; ``least`` if given,
    that threshold already taken), gaps of a pixel closed, specks opened away, blobs of
    :data:`MIN_BLOB_PX` or more kept; with ``box`` (x0, y0, x1, y1), of that crop only."""
    image, plate = np.asarray(image), np.asarray(plate)
    if least is None:
        least = foreground_threshold(image, plate, threshold)
    if box is not None:
        x0, y0, x1, y1 = box
        image, plate = image[y0:y1, x0:x1], plate[y0:y1, x0:x1]
    fg = (abs_diff(image, plate) > least).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    keep = (stats[:, cv2.CC_STAT_AREA] >= MIN_BLOB_PX).astype(np.uint8)
    keep[0] = 0  # the background label
    return keep[labels]


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance (H, W) float32, px, of a 0/1 mask: positive inside (to the nearest
    pixel outside), negative outside; an empty mask is far outside everywhere."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if not m.any():
        return np.full(m.shape, -float(max(m.shape)), np.float32)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    return (inside - outside).astype(np.float32)


def _to_segments(P: np.ndarray, A: np.ndarray, B: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Each pixel's distance (N,) px outside the nearest of the capsules drawn from ``A`` to
    ``B`` (K, 2) with radii ``R`` (K,) px (negative inside), for pixels ``P`` (N, 2)."""
    AB = B - A
    t = np.einsum("nka,ka->nk", P[:, None, :] - A[None], AB)
    t = np.clip(t / np.maximum(np.einsum("ka,ka->k", AB, AB), 1e-9), 0.0, 1.0)
    E = A[None] + t[..., None] * AB[None] - P[:, None, :]
    return (np.linalg.norm(E, axis=2) - R[None]).min(axis=1)


@_jit
def _view_kernel(u, Xc, fx, fy, R, dX, S, sdf, at, near, r_px, w_cover, res, jac):
    """The residuals of one view (see :func:`_view_residuals`) into ``res`` (S + N,) and
    ``jac`` (S + N, n): ``u`` (M, 2) the points' pixels, ``Xc`` (M, 3) their camera
    coordinates, ``dX`` (M, 3, n) their derivatives."""
    M, n = dX.shape[0], dX.shape[2]
    H, W = sdf.shape
    # Each point's pixel derivatives by the parameters (pinhole through the rotation).
    dU = np.zeros((M, 2, n))
    for j in range(M):
        z = Xc[j, 2] if Xc[j, 2] > 1e-6 else 1.0
        for a in range(3):
            px = (fx / z) * R[0, a] - fx * Xc[j, 0] / (z * z) * R[2, a]
            py = (fy / z) * R[1, a] - fy * Xc[j, 1] / (z * z) * R[2, a]
            for m in range(n):
                dU[j, 0, m] += px * dX[j, a, m]
                dU[j, 1, m] += py * dX[j, a, m]
    # Bone samples outside the silhouette, metres at their depth.
    for s in range(S):
        res[s] = 0.0
        for m in range(n):
            jac[s, m] = 0.0
        z = Xc[s, 2]
        x, y = u[s, 0] - at[0], u[s, 1] - at[1]
        if not (z > 1e-6 and 0.0 <= x <= W - 1 and 0.0 <= y <= H - 1):
            continue
        x = min(x, W - 1.001)
        y = min(y, H - 1.001)
        x0, y0 = int(x), int(y)
        fx_, fy_ = x - x0, y - y0
        a, b = sdf[y0, x0], sdf[y0, x0 + 1]
        c, d_ = sdf[y0 + 1, x0], sdf[y0 + 1, x0 + 1]
        d = (1 - fy_) * ((1 - fx_) * a + fx_ * b) + fy_ * ((1 - fx_) * c + fx_ * d_)
        if d >= 0:
            continue
        gx = (1 - fy_) * (b - a) + fy_ * (d_ - c)
        gy = (1 - fx_) * (c - a) + fx_ * (d_ - b)
        res[s] = -d * z / fx
        for m in range(n):
            dz = R[2, 0] * dX[s, 0, m] + R[2, 1] * dX[s, 1, m] + R[2, 2] * dX[s, 2, m]
            jac[s, m] = -(z / fx) * (gx * dU[s, 0, m] + gy * dU[s, 1, m]) - (d / fx) * dz
    # Remainder pixels outside the limb's nearest capsule.
    K = (M - S) // 2
    for i in range(near.shape[0]):
        r = S + i
        res[r] = 0.0
        for m in range(n):
            jac[r, m] = 0.0
        best, bk, bt, ex, ey = 1e300, 0, 0.0, 0.0, 0.0
        for k in range(K):
            ia, ib = S + 2 * k, S + 2 * k + 1
            ax, ay = u[ia, 0] - at[0], u[ia, 1] - at[1]
            abx, aby = u[ib, 0] - u[ia, 0], u[ib, 1] - u[ia, 1]
            t = ((near[i, 0] - ax) * abx + (near[i, 1] - ay) * aby) / max(abx * abx + aby * aby,
                                                                        1e-9)
            t = min(max(t, 0.0), 1.0)
            qx, qy = ax + t * abx - near[i, 0], ay + t * aby - near[i, 1]
            dist = np.sqrt(qx * qx + qy * qy) - r_px[k]
            if dist < best:
                best, bk, bt, ex, ey = dist, k, t, qx, qy
        if best <= 0:
            continue
        norm = max(np.sqrt(ex * ex + ey * ey), 1e-9)
        ex, ey = ex / norm, ey / norm
        ia, ib = S + 2 * bk, S + 2 * bk + 1
        res[r] = w_cover * best
        for m in range(n):
            jac[r, m] = w_cover * (ex * ((1 - bt) * dU[ia, 0, m] + bt * dU[ib, 0, m])
                                   + ey * ((1 - bt) * dU[ia, 1, m] + bt * dU[ib, 1, m]))


def _view_residuals(cam, sdf: np.ndarray, at: np.ndarray, near: np.ndarray, r_px: np.ndarray,
                    X: np.ndarray, dX: np.ndarray, S: int, w_cover: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """One view's residuals (S + N,) and their derivatives (S + N, n), for world points ``X``
    (M, 3), the first ``S`` bone samples and then each moved segment's two ends, whose
    derivatives by the parameters are ``dX`` (M, 3, n); the view a crop of camera ``cam``'s
    image whose top-left pixel is ``at`` (2,):

    - each sample's distance outside the silhouette whose signed distance (px) is ``sdf``,
      in metres at its depth (zero inside, behind the camera or off the crop);
    - each remainder pixel of ``near`` (N, 2) its distance (px) outside the nearest of the
      segments' capsules (radii ``r_px``, K), times ``w_cover`` (zero inside).

    The derivatives take the pinhole's (the rig's cameras have no distortion to speak of at
    a limb's scale); the pixels are the camera's own projection."""
    X = np.ascontiguousarray(X, dtype=float)
    u = np.ascontiguousarray(cam.project(X), dtype=float)
    Xc = np.ascontiguousarray(cam.to_camera(X), dtype=float)
    res = np.empty(S + len(near))
    jac = np.empty((S + len(near), dX.shape[2]))
    _view_kernel(u, Xc, float(cam.K[0, 0]), float(cam.K[1, 1]),
                 np.ascontiguousarray(cam.R, dtype=float), np.ascontiguousarray(dX, dtype=float),
                 int(S), np.ascontiguousarray(sdf, dtype=np.float32),
                 np.ascontiguousarray(at, dtype=float),
                 np.ascontiguousarray(near, dtype=float).reshape(-1, 2),
                 np.ascontiguousarray(r_px, dtype=float), float(w_cover), res, jac)
    return res, jac


def _levenberg_marquardt(evaluate, start: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                         evaluations: int) -> tuple[np.ndarray, float, float]:
    """A bounded Levenberg-Marquardt of ``evaluate(z) -> (residuals, Jacobian)`` from
    ``start`` (clipped into [lo, hi]), each step clipped into the bounds and kept where it
    lowers the cost, within ``evaluations`` evaluations: (solution, start cost, cost), costs
    as sums of squares. (SciPy's trust-region solver took three quarters of the refinement's
    solve in its own overhead at this size: 6-26 parameters, 12 evaluations.)"""
    z = np.clip(start, lo, hi)
    r, J = evaluate(z)
    cost0 = cost = float(r @ r)
    damping = 1e-3
    for _ in range(evaluations - 1):
        H = J.T @ J
        diag = np.maximum(np.diag(H), 1e-12)
        try:
            step = np.linalg.solve(H + damping * np.diag(diag), -(J.T @ r))
        except np.linalg.LinAlgError:
            break
        trial = np.clip(z + step, lo, hi)
        r_t, J_t = evaluate(trial)
        c_t = float(r_t @ r_t)
        if c_t < cost:
            z, r, J, cost = trial, r_t, J_t, c_t
            damping = max(damping * 0.3, 1e-9)
        else:
            damping *= 10.0
            if damping > 1e8:
                break
    return z, cost0, cost


@dataclass(frozen=True)
class RefineJob:
    """What :meth:`HeldLimbRefiner.refine` takes of a frame's fit, copied off the fitter (the
    fitter goes on to the next frame while a worker refines this one:
    :mod:`encoder.refine_worker`): the fitted pose ``params`` (P,), the held limbs' rotations
    ``dofs`` and joints ``joints`` (:meth:`PoseFitter.held_limbs`), the body's joint
    ``centres`` (J, 3) and ``girths``, the pose's ``bounds`` (lower, upper), and ``seen``:
    the points the fit kept (their joints (k,), offsets (k, 3) and tracked places (k, 3)), or
    None before the fit has seen any."""

    params: np.ndarray
    dofs: np.ndarray
    joints: frozenset[str]
    centres: np.ndarray
    girths: dict | None
    bounds: tuple[np.ndarray, np.ndarray]
    seen: tuple[np.ndarray, np.ndarray, np.ndarray] | None

    @classmethod
    def of(cls, fitter: PoseFitter, params: np.ndarray) -> RefineJob:
        dofs, joints = fitter.held_limbs()
        body = fitter.body
        seen = None
        if fitter.last_points is not None:
            kept = fitter.last_kept
            seen = (body.point_joint[kept].copy(), body.offsets[kept].copy(),
                    fitter.last_points[kept].copy())
        lo, hi = fitter.bounds
        return cls(np.array(params, float), np.array(dofs), frozenset(joints),
                   np.array(fitter.centres), None if body.girths is None else dict(body.girths),
                   (np.array(lo), np.array(hi)), seen)


class HeldLimbRefiner:
    """Moves the rotations of limbs the last fit held (no seen point moved them) into the
    foreground the placed body leaves unexplained, then those of the limbs its points place
    onto their outline, the points held (see the module). ``rig`` and ``background``
    (C, H, W), one grey plate per camera, as the tracker takes them."""

    def __init__(self, rig: Rig, background: np.ndarray, *, anchor: float = ANCHOR,
                 near_px: float = NEAR_PX, dilate_px: int = DILATE_PX,
                 max_nfev: int = MAX_NFEV, lateral_weight: float = LATERAL_WEIGHT,
                 point_weight: float | None = POINT_WEIGHT) -> None:
        self.rig = rig
        self.background = np.asarray(background)
        if self.background.shape[0] != len(rig):
            raise ValueError(f"background must hold one plate per camera ({len(rig)}), got "
                             f"{self.background.shape}")
        self.anchor, self.near_px, self.dilate_px = float(anchor), float(near_px), int(dilate_px)
        self.max_nfev = int(max_nfev)
        self.lateral_weight = float(lateral_weight)
        # None: seen limbs are left as the fit put them (no second pass).
        self.point_weight = None if point_weight is None else float(point_weight)
        self.frames_moved = 0  # frames whose held limbs the refinement moved
        self.seen_moved = 0  # seen limbs the second pass moved
        self.seen_rejected = 0  # seen limbs whose move took their points too far
        # The last call's held rotations (indices into the pose) of limbs no view showed
        # apart from the body: nothing in the images placed them.
        self.last_unseen = np.zeros(0, np.int64)
        # The frame's images and their views' foreground thresholds (_threshold).
        self._thresholds: tuple[np.ndarray, dict[int, float]] | None = None

    def refine(self, fitter: PoseFitter, params: np.ndarray, images: np.ndarray
               ) -> np.ndarray:
        """The fit's pose ``params`` (P,) of this frame with its held limbs moved to explain
        the unexplained foreground of ``images`` (C, H, W); ``params`` where nothing is held,
        no view shows such foreground near the limb, or the move does not lower the cost.
        Then each limb the fit's points place (one or more it used) is moved the same way,
        its points held at their tracked places (:data:`POINT_WEIGHT`). The moved pose is the
        frame's output only: ``fitter`` goes on from its own fit."""
        return self.run(RefineJob.of(fitter, params), images)

    def run(self, job: RefineJob, images: np.ndarray) -> np.ndarray:
        """:meth:`refine` of the frame ``job`` took off its fitter."""
        if np.shape(images) != self.background.shape:
            raise ValueError(f"images must be one frame per camera like the plates "
                             f"{self.background.shape}, got {np.shape(images)}")
        self._thresholds = None  # a new frame (its array may be a reused buffer)
        out = self.refine_limbs(job.params, images, job.dofs, job.joints, job.centres,
                                job.girths, job.bounds)
        if job.seen is None:
            return out
        return self.refine_seen(out, images, job.joints, *job.seen, job.centres, job.girths,
                                job.bounds)

    def refine_seen(self, params: np.ndarray, images: np.ndarray, held: set[str],
                    point_joint: np.ndarray, offsets: np.ndarray, points: np.ndarray,
                    centres: np.ndarray, girths: dict | None,
                    bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The second pass of :meth:`refine`: each limb none of whose joints is in ``held``
        and that one or more of the placed ``points`` (k, 3; on joints ``point_joint`` (k,) at
        ``offsets`` (k, 3)) lie on, moved to cover its outline with those points held at their
        places (:data:`POINT_WEIGHT`). ``last_unseen`` is left as the held limbs' pass set it.
        """
        if self.point_weight is None:
            return params
        unseen = self.last_unseen  # the held limbs', for the smoother
        out = params
        skip = {_LIMB[j] for j in held}
        for limb, limb_joints in _LIMB_JOINTS.items():
            if limb in skip:
                continue
            on = np.isin(point_joint, [JOINT_INDEX[j] for j in limb_joints])
            if not on.any():
                continue
            out = self.refine_limbs(out, images, _limb_dofs(limb_joints), limb_joints,
                                    centres, girths, bounds,
                                    (point_joint[on], offsets[on], points[on]))
        self.last_unseen = unseen
        return out

    def refine_limbs(self, params: np.ndarray, images: np.ndarray, dofs: np.ndarray,
                     joints: set[str], centres: np.ndarray, girths: dict | None,
                     bounds: tuple[np.ndarray, np.ndarray],
                     points: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                     ) -> np.ndarray:
        """:meth:`refine` of a pose ``params`` whose held limb rotations are ``dofs`` (n,),
        with its held limb joints ``joints`` (:func:`encoder.fit.
        held_limbs`), on the body of joint ``centres`` (J, 3) and ``girths``, within the
        pose parameters' ``bounds`` (lower, upper). With ``points`` (joint indices (k,),
        offsets (k, 3), tracked places (k, 3)), the limb is a seen one and those points are
        held at their places (:data:`POINT_WEIGHT`)."""
        self.last_unseen = np.zeros(0, np.int64)
        if not dofs.size:
            return params
        segs = body_segments(centres, girths)
        limbs = {_LIMB[j] for j in joints}
        moved = [sg for sg in segs if _LIMB.get(sg.joint) in limbs]
        placed = [sg for sg in segs if _LIMB.get(sg.joint) not in limbs]
        # The kinematic points: the bone samples (S), then each moved segment's two ends.
        S = len(moved) * len(SAMPLES)
        pj = np.array([JOINT_INDEX[sg.joint] for sg in moved for _ in SAMPLES]
                      + [JOINT_INDEX[sg.joint] for sg in moved for _ in range(2)], np.int64)
        off = np.array([sg.start + t * (sg.end - sg.start) for sg in moved for t in SAMPLES]
                       + [p for sg in moved for p in (sg.start, sg.end)]) - centres[pj]
        radius = np.array([max(sg.r_start, sg.r_end) for sg in moved])
        pts, pos, glob, _ = _kinematics(params, centres, pj, off)
        samples, ends = pts[:S], pts[S:]
        of_limb = {limb: np.array([_LIMB[sg.joint] == limb for sg in moved]) for limb in limbs}
        views, seen = [], set()
        for v, (cam, img, plate) in enumerate(zip(self.rig.cameras, images, self.background,
                                                  strict=True)):
            H, W = img.shape
            u = cam.project(samples)
            on = (np.all(np.isfinite(u), axis=1) & (u[:, 0] > 0) & (u[:, 0] < W - 1)
                  & (u[:, 1] > 0) & (u[:, 1] < H - 1))
            if not on.any():
                continue
            # Only the limb's neighbourhood: the crop around its samples (ROI_MARGIN_PX).
            lo = np.floor(u[on].min(axis=0) - ROI_MARGIN_PX).astype(int)
            hi = np.ceil(u[on].max(axis=0) + ROI_MARGIN_PX).astype(int)
            box = (max(lo[0], 0), max(lo[1], 0), min(hi[0], W), min(hi[1], H))
            at = np.array(box[:2], float)
            fg = foreground(img, plate, box=box, least=self._threshold(images, v))
            remainder = fg & (1 - self._drawn(cam, placed, pos, glob, centres, fg.shape,
                                              box[:2]))
            remainder = cv2.morphologyEx(remainder, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
            # The remainder near the limb, in pixels of the crop, and the limb's radii there.
            m_px = float(np.median(cam.to_camera(samples)[:, 2])) / cam.K[0, 0]
            r_px = radius / m_px
            ys, xs = np.nonzero(remainder[::COVER_STRIDE_PX, ::COVER_STRIDE_PX])
            near = np.stack([xs, ys], axis=1).astype(float) * COVER_STRIDE_PX
            if len(near):
                e = cam.project(ends) - at
                gap = np.stack([_to_segments(near, e[0::2][k], e[1::2][k], r_px[k])
                                for k in of_limb.values()])  # (limbs, N)
                seen |= {limb for limb, g in zip(of_limb, gap) if g.min() < self.near_px}
                near = near[gap.min(axis=0) < self.near_px]
            if len(near) > COVER_PIXELS:
                near = near[np.linspace(0, len(near) - 1, COVER_PIXELS).astype(int)]
            sdf = cv2.GaussianBlur(signed_distance(fg), (0, 0), 2.0)
            views.append((cam, sdf, at, near, r_px, m_px))
        self.last_unseen = np.array([d for d in dofs if _LIMB[_PARAM_JOINT[d]] not in seen],
                                    np.int64)
        if not seen:
            return params
        start = params[dofs].copy()
        n = dofs.size
        # The body's left-right axis, and the ends' places along it as the fit put them.
        axis = glob[JOINT_INDEX["HumanoidRoot"]][:, 0]
        lateral0 = ends @ axis

        def evaluate(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = params.copy()
            x[dofs] = z
            X, _pos, _glob, dX = _kinematics(x, centres, pj, off, True)
            dX = dX[:, :, dofs]  # (S + 2 segments, 3, n)
            wl = self.lateral_weight
            res = [self.anchor * (z - start), wl * (X[S:] @ axis - lateral0)]
            jac = [self.anchor * np.eye(n), wl * np.einsum("a,man->mn", axis, dX[S:])]
            if points is not None:
                Xp, _pos, _glob, dXp = _kinematics(x, centres, points[0], points[1], True)
                res.append(self.point_weight * (Xp - points[2]).ravel())
                jac.append(self.point_weight * dXp[:, :, dofs].reshape(-1, n))
            for cam, sdf, at, near, r_px, m_px in views:
                w = COVER_WEIGHT * np.sqrt(S / len(near)) * m_px if len(near) else 0.0
                r, dr = _view_residuals(cam, sdf, at, near, r_px, X, dX, S, w)
                res.append(r)
                jac.append(dr)
            return np.concatenate(res), np.concatenate(jac)

        lo, hi = bounds
        z, cost0, cost = _levenberg_marquardt(evaluate, start, lo[dofs], hi[dofs], self.max_nfev)
        if not cost < cost0 - 1e-12:
            return params
        out = params.copy()
        out[dofs] = z
        if points is not None and SEEN_POINT_TOL_M is not None:
            Xp = _kinematics(out, centres, points[0], points[1])[0]
            if np.sqrt(np.mean(np.sum((Xp - points[2]) ** 2, axis=1))) > SEEN_POINT_TOL_M:
                self.seen_rejected += 1
                return params
        if points is None:
            self.frames_moved += 1
        else:
            self.seen_moved += 1
        return out

    def _threshold(self, images: np.ndarray, v: int) -> float:
        """View v's foreground threshold in ``images`` (:func:`foreground`), taken once for
        the frame: each limb's pass of a frame crops the same views."""
        if self._thresholds is None or self._thresholds[0] is not images:
            self._thresholds = (images, {})
        cache = self._thresholds[1]
        if v not in cache:
            cache[v] = foreground_threshold(np.asarray(images[v]), np.asarray(self.background[v]),
                                            FOREGROUND_LEAST)
        return cache[v]

    def _drawn(self, cam, segs, pos, glob, centres, shape, at=(0, 0)) -> np.ndarray:
        """The segments ``segs`` posed (joint positions ``pos``, global rotations ``glob``)
        drawn into the crop of camera ``cam``'s image of ``shape`` whose top-left pixel is
        ``at`` as capsules: lines as thick as their larger diameter plus :data:`DILATE_PX`
        either side, round at the ends."""
        out = np.zeros(shape, np.uint8)
        if not segs:
            return out
        j = np.array([JOINT_INDEX[sg.joint] for sg in segs])
        local = np.stack([np.stack([sg.start, sg.end]) for sg in segs]) - centres[j][:, None]
        ends = pos[j][:, None] + np.einsum("sab,seb->sea", glob[j], local)  # (segments, 2, 3)
        depth = cam.to_camera(ends)[..., 2]
        u = cam.project(ends) - np.asarray(at, float)
        for sg, z, uv in zip(segs, depth, u, strict=True):
            if not (np.all(z > 0.1) and np.all(np.isfinite(uv))):
                continue
            r_px = max(sg.r_start, sg.r_end) * cam.K[0, 0] / float(z.mean())
            width = max(1, round(2 * r_px) + 2 * self.dilate_px)
            a, b = (tuple(int(c) for c in np.rint(p)) for p in uv)
            cv2.line(out, a, b, 1, width)
            cv2.circle(out, a, width // 2, 1, -1)
            cv2.circle(out, b, width // 2, 1, -1)
        return out
