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
A sample over the placed body is not held against the limb (it may be hidden behind it); one
over the backdrop is. A limb hidden behind the torso in every view leaves no remainder and is
left alone. The moved pose is the frame's output only: fed back to the fitter, the moved
limb's predictions let the tracker find lost points again on wrong places.

Measured on the sets of ``bapcast bench sequences`` (50 frames, through tracking): see
:data:`ANCHOR` and docs/ARCHITECTURE.md.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares

from encoder.fit import PoseFitter, _kinematics
from encoder.tracker import foreground_threshold
from shared.body import body_segments
from shared.camera import Rig
from shared.skeleton import JOINT_INDEX

__all__ = ["ANCHOR", "HeldLimbRefiner", "foreground", "signed_distance"]

MIN_BLOB_PX = 40
"""Least area (px) of a foreground blob :func:`foreground` keeps (a leg the image border cuts
off the body is a blob of its own)."""
ANCHOR = 0.2
"""Weight (metres per radian) holding each moved rotation near the fit's value: a rotation
moved by 0.1 rad costs as much as a bone sample 2 cm outside the remainder. On the sets (fit
MPJPE, tuned / held-out, from 23.21 / 26.01 mm): 0.2 22.74 / 24.33, 0.5 22.82 / 24.53."""
NEAR_PX = 40.0
"""Unexplained foreground within this many pixels of the limb's capsules (as the fit placed
it) is the limb's to explain; farther, it is something else (another limb's leftover)."""
COVER_STRIDE_PX = 2
"""The remainder is taken on a grid of this pitch (px)."""
COVER_PIXELS = 150
"""Most remainder pixels a view contributes (evenly thinned beyond)."""
COVER_WEIGHT = 1.0
"""Weight of the remainder's cover against the bone samples' (each view's remainder pixels
together weigh as much as the samples, whatever their number)."""
DILATE_PX = 3
"""Pixels each placed segment's drawn outline is widened by (the model's girths and the
segments' places are not exact)."""
SAMPLES = (0.3, 0.6, 0.9)
"""Where along each moved segment's axis (start 0, end 1) its bone is sampled (kept inside
the silhouette)."""
ROI_MARGIN_PX = 120
"""Pixels around the limb's projected samples each view's silhouette is worked out in (a
limb the prior lets move that far is not there)."""
MAX_NFEV = 12
"""Most residual evaluations of a frame's refinement."""

# Each moved joint's limb; the limb's segments (those of the joints named) are left out of
# the explained foreground.
_LIMB = {"l_shoulder": "l_arm", "l_elbow": "l_arm", "l_wrist": "l_arm",
         "r_shoulder": "r_arm", "r_elbow": "r_arm", "r_wrist": "r_arm",
         "l_hip": "l_leg", "l_knee": "l_leg", "l_ankle": "l_leg",
         "r_hip": "r_leg", "r_knee": "r_leg", "r_ankle": "r_leg"}


def foreground(image: np.ndarray, plate: np.ndarray, threshold: float = 3.0,
               box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The body's silhouette (H, W) uint8 0/1 against a background plate: pixels differing by
    more than :func:`encoder.tracker.foreground_threshold` of the whole image (at least
    ``threshold`` grey levels; the tracker's patch masks use the same),
    gaps of a pixel closed, specks opened away, blobs of :data:`MIN_BLOB_PX` or more kept;
    with ``box`` (x0, y0, x1, y1), of that crop only."""
    image, plate = np.asarray(image), np.asarray(plate)
    least = foreground_threshold(image, plate, threshold)
    if box is not None:
        x0, y0, x1, y1 = box
        image, plate = image[y0:y1, x0:x1], plate[y0:y1, x0:x1]
    diff = cv2.absdiff(image.astype(np.float32), plate.astype(np.float32))
    fg = (diff > least).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= MIN_BLOB_PX)
    return np.isin(labels, keep[keep > 0]).astype(np.uint8)


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance (H, W) float32, px, of a 0/1 mask: positive inside (to the nearest
    pixel outside), negative outside; an empty mask is far outside everywhere."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if not m.any():
        return np.full(m.shape, -float(max(m.shape)), np.float32)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    return (inside - outside).astype(np.float32)


def _projection_jacobian(cam, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (N,) of world points ``X`` (N, 3) in camera ``cam`` (1 where behind it) and the
    derivatives (N, 2, 3) of their pixels with respect to ``X``: the pinhole's, through the
    camera's rotation (the rig's cameras have no distortion to speak of at a limb's scale)."""
    Xc = cam.to_camera(X)
    z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], 1.0)
    fx, fy = cam.K[0, 0], cam.K[1, 1]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * Xc[:, 0] / z ** 2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * Xc[:, 1] / z ** 2
    return z, J @ cam.R


def _outside(cam, sdf: np.ndarray, at: np.ndarray, X: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Metres (S,) by which points ``X`` (S, 3) lie outside the mask whose signed distance
    (px) is ``sdf``, a crop of camera ``cam``'s image whose top-left pixel is ``at`` (2,), at
    their depth (zero inside, behind the camera or off the crop), and their derivatives
    (S, 3) with respect to ``X``."""
    front = cam.to_camera(X)[:, 2] > 1e-6
    z, du = _projection_jacobian(cam, X)
    u = cam.project(X) - at
    H, W = sdf.shape
    ok = (front & np.all(np.isfinite(u), axis=1) & (u[:, 0] >= 0) & (u[:, 0] <= W - 1)
          & (u[:, 1] >= 0) & (u[:, 1] <= H - 1))
    res = np.zeros(len(X))
    jac = np.zeros((len(X), 3))
    if not ok.any():
        return res, jac
    d, gx, gy = _bilinear_grad(sdf, np.where(ok[:, None], u, 0.0))
    fx = cam.K[0, 0]
    on = ok & (d < 0)
    res[on] = -d[on] * z[on] / fx
    # -d z / fx: the distance's image gradient through the projection, and the depth's own
    # derivative (the camera's optical axis, the third row of its rotation).
    grad = -(z / fx)[:, None] * np.einsum("sb,sba->sa", np.stack([gx, gy], axis=1), du)
    grad -= (d / fx)[:, None] * cam.R[2]
    jac[on] = grad[on]
    return res, jac


def _to_segments(P: np.ndarray, A: np.ndarray, B: np.ndarray, R: np.ndarray):
    """Pixels ``P`` (N, 2) against capsules drawn from ``A`` to ``B`` (K, 2) with radii ``R``
    (K,) px: each pixel's distance outside its nearest capsule (N,; negative inside), that
    capsule's index (N,), where along it the pixel's foot lies (N,; 0 at A, 1 at B) and the
    unit direction (N, 2) from the pixel to the foot (the distance's derivative with respect
    to the foot's place)."""
    AB = B - A
    t = np.einsum("nka,ka->nk", P[:, None, :] - A[None], AB)
    t = np.clip(t / np.maximum(np.einsum("ka,ka->k", AB, AB), 1e-9), 0.0, 1.0)
    E = A[None] + t[..., None] * AB[None] - P[:, None, :]
    dist = np.linalg.norm(E, axis=2) - R[None]
    k = np.argmin(dist, axis=1)
    n = np.arange(len(P))
    e = E[n, k]
    return dist[n, k], k, t[n, k], e / np.maximum(np.linalg.norm(e, axis=1), 1e-9)[:, None]


def _cover(cam, at: np.ndarray, near: np.ndarray, r_px: np.ndarray, ends: np.ndarray,
           d_ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N,) by which the pixels ``near`` (N, 2) of a crop of camera ``cam``'s image whose
    top-left pixel is ``at`` lie outside the nearest of the capsules between consecutive pairs
    of ``ends`` (2K, 3), world points, with radii ``r_px`` (K,) px (zero inside), and their
    derivatives (N, n) given the ends' derivatives ``d_ends`` (2K, 3, n)."""
    _z, du = _projection_jacobian(cam, ends)
    du = np.einsum("eba,ean->ebn", du, d_ends)  # the ends' pixels by the parameters
    e = cam.project(ends) - at
    d, k, t, toward = _to_segments(near, e[0::2], e[1::2], r_px)
    out = d > 0
    foot = (1 - t)[:, None, None] * du[0::2][k] + t[:, None, None] * du[1::2][k]
    return np.where(out, d, 0.0), out[:, None] * np.einsum("nb,nbm->nm", toward, foot)


def _bilinear_grad(img: np.ndarray, u: np.ndarray):
    """The bilinear interpolant of ``img`` at pixels ``u`` (N, 2) and its x and y derivatives."""
    H, W = img.shape
    x = np.clip(u[:, 0], 0.0, W - 1.001)
    y = np.clip(u[:, 1], 0.0, H - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = x - x0, y - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    value = (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * d)
    return value, (1 - fy) * (b - a) + fy * (d - c), (1 - fx) * (c - a) + fx * (d - b)


class HeldLimbRefiner:
    """Moves the rotations of limbs the last fit held (no seen point moved them) into the
    foreground the placed body leaves unexplained (see the module). ``rig`` and ``background``
    (C, H, W), one grey plate per camera, as the tracker takes them."""

    def __init__(self, rig: Rig, background: np.ndarray, *, anchor: float = ANCHOR,
                 near_px: float = NEAR_PX, dilate_px: int = DILATE_PX,
                 max_nfev: int = MAX_NFEV) -> None:
        self.rig = rig
        self.background = np.asarray(background)
        if self.background.shape[0] != len(rig):
            raise ValueError(f"background must hold one plate per camera ({len(rig)}), got "
                             f"{self.background.shape}")
        self.anchor, self.near_px, self.dilate_px = float(anchor), float(near_px), int(dilate_px)
        self.max_nfev = int(max_nfev)
        self.frames_moved = 0  # frames whose held limbs the refinement moved

    def refine(self, fitter: PoseFitter, params: np.ndarray, images: np.ndarray
               ) -> np.ndarray:
        """The fit's pose ``params`` (P,) of this frame with its held limbs moved to explain
        the unexplained foreground of ``images`` (C, H, W); ``params`` where nothing is held,
        no view shows such foreground near the limb, or the move does not lower the cost. The
        moved pose is the frame's output only: ``fitter`` goes on from its own fit."""
        dofs, joints = fitter.held_limbs()
        if not dofs.size:
            return params
        centres = fitter.centres
        segs = body_segments(centres, fitter.body.girths)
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
        views, covered = [], False
        for cam, img, plate in zip(self.rig.cameras, images, self.background, strict=True):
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
            fg = foreground(img, plate, box=box)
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
                near = near[_to_segments(near, e[0::2], e[1::2], r_px)[0] < self.near_px]
            if len(near) > COVER_PIXELS:
                near = near[np.linspace(0, len(near) - 1, COVER_PIXELS).astype(int)]
            covered |= len(near) > 0
            sdf = cv2.GaussianBlur(signed_distance(fg), (0, 0), 2.0)
            views.append((cam, sdf, at, near, r_px, m_px))
        if not covered:
            return params
        start = params[dofs].copy()
        n = dofs.size
        cache: dict = {}

        def evaluate(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = z.tobytes()
            if key in cache:
                return cache[key]
            x = params.copy()
            x[dofs] = z
            X, _pos, _glob, dX = _kinematics(x, centres, pj, off, True)
            dX = dX[:, :, dofs]  # (S + 2 segments, 3, n)
            res, jac = [self.anchor * (z - start)], [self.anchor * np.eye(n)]
            for cam, sdf, at, near, r_px, m_px in views:
                r, dr = _outside(cam, sdf, at, X[:S])
                res.append(r)
                jac.append(np.einsum("sa,san->sn", dr, dX[:S]))
                if not len(near):
                    continue
                d, dd = _cover(cam, at, near, r_px, X[S:], dX[S:])
                w = COVER_WEIGHT * np.sqrt(S / len(near)) * m_px
                res.append(w * d)
                jac.append(w * dd)
            cache.clear()
            cache[key] = (np.concatenate(res), np.concatenate(jac))
            return cache[key]

        lo, hi = fitter.bounds
        lo, hi = lo[dofs], hi[dofs]
        z0 = np.clip(start, lo + 1e-9, hi - 1e-9)
        r0 = evaluate(z0)[0]
        sol = least_squares(lambda z: evaluate(z)[0], z0, jac=lambda z: evaluate(z)[1],
                            bounds=(lo, hi), method="trf", max_nfev=self.max_nfev)
        if not sol.cost < 0.5 * float(r0 @ r0) - 1e-12:
            return params
        out = params.copy()
        out[dofs] = sol.x
        self.frames_moved += 1
        return out

    def _drawn(self, cam, segs, pos, glob, centres, shape, at=(0, 0)) -> np.ndarray:
        """The segments ``segs`` posed (joint positions ``pos``, global rotations ``glob``)
        drawn into the crop of camera ``cam``'s image of ``shape`` whose top-left pixel is
        ``at`` as capsules: lines as thick as their larger diameter plus :data:`DILATE_PX`
        either side, round at the ends."""
        out = np.zeros(shape, np.uint8)
        for sg in segs:
            j = JOINT_INDEX[sg.joint]
            ends = pos[j] + (np.stack([sg.start, sg.end]) - centres[j]) @ glob[j].T
            depth = cam.to_camera(ends)[:, 2]
            if not np.all(depth > 0.1):
                continue
            u = cam.project(ends) - np.asarray(at, float)
            if not np.all(np.isfinite(u)):
                continue
            r_px = max(sg.r_start, sg.r_end) * cam.K[0, 0] / float(depth.mean())
            width = max(1, round(2 * r_px) + 2 * self.dilate_px)
            a, b = (tuple(int(c) for c in np.rint(p)) for p in u)
            cv2.line(out, a, b, 1, width)
            cv2.circle(out, a, width // 2, 1, -1)
            cv2.circle(out, b, width // 2, 1, -1)
        return out
