"""Zhang intrinsics per camera, then one bundle adjustment of the whole rig.

The paper's calibration: a planar board seen in several orientations; a closed-form solution and
a nonlinear maximum-likelihood refinement per camera (OpenCV's ``calibrateCamera`` is Zhang's
method), giving focal lengths, principal point and distortion ``(k1, k2, p1, p2, k3)``. Views
whose reprojection error is an outlier are dropped and the camera is calibrated again.

The rig: frames where two or more cameras see the board at once tie cameras together. Relative
poses are initialised along a maximum spanning tree of the camera graph (edges weighted by shared
views, each edge a robust average over its shared views), board poses from the camera that
explains them best; then one sparse least-squares problem over all camera extrinsics, optionally
all intrinsics, and all board poses, with a robust loss (``scipy.optimize.least_squares``). The
reference camera (the centre camera by default) or the first board pose it sees defines the
world frame; the board's square length in metres gives the scale.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from encoder.calibration.boards import Board, Detection
from shared.camera import Camera, Rig
from shared.errors import ConfigError, InputError

log = logging.getLogger(__name__)

MIN_VIEWS = 3  # below this a camera cannot be calibrated at all
GOOD_VIEWS = 10  # below this the result is poorly conditioned: warn
GOOD_SHARED = 5  # shared views per camera pair below which the pair is weakly tied: warn
HIGH_RMS = 1.0  # pixels: warn above this


@dataclass
class Observations:
    """Board detections of a synchronised multi-camera recording.

    ``detections[c][label]`` is camera ``c``'s detection in the frame called ``label`` (the same
    label in every camera means the same instant); frames where the board was not found are
    absent. ``frames[c]`` counts the frames read per camera.
    """

    names: list[str]
    sizes: list[tuple[int, int]]
    detections: list[dict[str, Detection]]
    frames: list[int] = field(default_factory=list)

    def labels(self) -> list[str]:
        """Every frame label with a detection in any camera, in first-seen order."""
        seen: dict[str, None] = {}
        for d in self.detections:
            for k in d:
                seen.setdefault(k, None)
        return list(seen)


@dataclass
class IntrinsicsResult:
    """One camera's Zhang calibration."""

    name: str
    size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    rms: float
    std: dict[str, float]  # standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3
    per_view: dict[str, float]  # label -> RMS px, views used
    poses: dict[str, tuple[np.ndarray, np.ndarray]]  # label -> (rvec, tvec) board to camera
    dropped: dict[str, str]  # label -> reason
    views_found: int


@dataclass
class CalibrationSettings:
    """Options of :func:`calibrate_rig` (the ``[calibration]`` TOML table mirrors them)."""

    refine_intrinsics: bool = True  # intrinsics free in the bundle adjustment
    fix_k3: bool = False
    fix_tangential: bool = False
    zero_distortion: bool = False  # pinhole cameras (k1..k3, p1, p2 all zero)
    reject_outliers: bool = True
    outlier_factor: float = 3.0  # a view is an outlier above factor * median view RMS...
    outlier_floor: float = 0.5  # ...and above this many pixels
    loss: str = "soft_l1"  # scipy least_squares loss
    loss_scale: float = 1.0  # pixels: residuals above this are down-weighted
    reference: str | None = None  # camera defining the world frame; None = the middle one
    origin: str = "camera"  # "camera": reference camera at the origin; "board": first board pose

    def __post_init__(self) -> None:
        if self.loss not in ("linear", "huber", "soft_l1", "cauchy", "arctan"):
            raise ValueError(f"loss must be one of linear, huber, soft_l1, cauchy, arctan, got "
                             f"{self.loss!r}")
        if self.origin not in ("camera", "board"):
            raise ValueError(f"origin must be 'camera' or 'board', got {self.origin!r}")
        if self.outlier_factor <= 1 or self.loss_scale <= 0 or self.outlier_floor < 0:
            raise ValueError("outlier_factor must exceed 1, loss_scale must be positive and "
                             "outlier_floor non-negative")

    def cv_flags(self) -> int:
        flags = 0
        if self.fix_k3 or self.zero_distortion:
            flags |= cv2.CALIB_FIX_K3
        if self.fix_tangential or self.zero_distortion:
            flags |= cv2.CALIB_ZERO_TANGENT_DIST
        if self.zero_distortion:
            flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
        return flags

    def free_intrinsics(self) -> np.ndarray:
        """Mask over (fx, fy, cx, cy, k1, k2, p1, p2, k3) of what the bundle adjustment moves."""
        free = np.ones(9, bool)
        if self.zero_distortion:
            free[4:] = False
        if self.fix_k3:
            free[8] = False
        if self.fix_tangential:
            free[6:8] = False
        return free


INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


# ---------------------------------------------------------------------------------------------
# Per camera


def calibrate_intrinsics(board: Board, detections: dict[str, Detection], size: tuple[int, int],
                         *, name: str = "camera",
                         settings: CalibrationSettings | None = None) -> IntrinsicsResult:
    """Zhang's method on one camera's views, dropping views whose error is an outlier.

    Raises InputError when fewer than :data:`MIN_VIEWS` usable views remain.
    """
    s = settings or CalibrationSettings()
    usable = {k: d for k, d in detections.items() if len(d.ids) >= max(board.min_corners, 4)}
    found = len(detections)
    dropped: dict[str, str] = {}
    for k in detections.keys() - usable.keys():
        dropped[k] = f"only {len(detections[k].ids)} corners"
    if len(usable) < MIN_VIEWS:
        raise InputError(f"camera {name!r}: the board was found in {len(usable)} image(s); "
                         f"calibration needs at least {MIN_VIEWS} (better {GOOD_VIEWS}+), with "
                         f"the board tilted in different directions")
    labels = sorted(usable)
    for _round in range(4):
        result = _zhang(board, [usable[k] for k in labels], size, s.cv_flags())
        rms, K, dist, rvecs, tvecs, std, per_view = result
        if not s.reject_outliers or len(labels) <= MIN_VIEWS:
            break
        med = float(np.median(per_view))
        limit = max(s.outlier_factor * med, s.outlier_floor)
        bad = [i for i in np.argsort(-per_view) if per_view[i] > limit]
        # Never drop more than a quarter of the views per round, nor below MIN_VIEWS in all.
        bad = bad[:max(1, len(labels) // 4)][:len(labels) - MIN_VIEWS]
        if not bad:
            break
        for i in bad:
            dropped[labels[i]] = (f"reprojection error {per_view[i]:.2f} px is an outlier "
                                  f"(> {limit:.2f} px: {s.outlier_factor:g} x median "
                                  f"{med:.2f} px)")
            log.info("camera %s: dropped view %s (%s)", name, labels[i], dropped[labels[i]])
        keep = set(range(len(labels))) - set(bad)
        labels = [labels[i] for i in sorted(keep)]
    return IntrinsicsResult(
        name=name, size=tuple(size), K=K, dist=dist, rms=float(rms),
        std={n: float(v) for n, v in zip(INTRINSIC_NAMES, std)},
        per_view={k: float(e) for k, e in zip(labels, per_view)},
        poses={k: (r.ravel(), t.ravel()) for k, r, t in zip(labels, rvecs, tvecs)},
        dropped=dropped, views_found=found)


def _zhang(board: Board, dets: list[Detection], size, flags: int):
    obj = [board.object_points[d.ids].astype(np.float32) for d in dets]
    img = [d.corners.reshape(-1, 1, 2).astype(np.float32) for d in dets]
    K0 = None
    if any(len(d.ids) < len(board.object_points) for d in dets):
        # Partial (ChArUco) views: OpenCV's closed-form start needs whole boards, so start from
        # a homography-based guess instead.
        K0 = _initial_K(board, dets, size)
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    try:
        rms, K, dist, rvecs, tvecs, std_i, _std_e, per_view = cv2.calibrateCameraExtended(
            obj, img, tuple(int(v) for v in size), K0, None, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    except cv2.error as exc:
        raise InputError(f"calibration failed in OpenCV: {exc.err}") from None
    dist = np.asarray(dist, float).ravel()[:5]
    dist = np.pad(dist, (0, 5 - len(dist)))
    std = np.asarray(std_i, float).ravel()
    std = np.concatenate([std[:4], std[4:9], np.zeros(max(0, 9 - len(std)))])[:9]
    return rms, np.asarray(K, float), dist, rvecs, tvecs, std, np.asarray(per_view).ravel()


def _initial_K(board: Board, dets: list[Detection], size) -> np.ndarray:
    obj = [board.object_points[d.ids, :2].astype(np.float32) for d in dets if len(d.ids) >= 6]
    img = [d.corners.astype(np.float32) for d in dets if len(d.ids) >= 6]
    try:
        K = cv2.initCameraMatrix2D([np.hstack([o, np.zeros((len(o), 1), np.float32)])
                                    for o in obj], img, tuple(int(v) for v in size))
    except cv2.error:
        w, h = size
        K = np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]], float)
    return np.asarray(K, float)


# ---------------------------------------------------------------------------------------------
# Rig


@dataclass
class RigCalibration:
    """The calibrated rig and everything the report needs."""

    rig: Rig
    intrinsics: list[IntrinsicsResult]
    graph: dict[tuple[str, str], int]  # camera pair -> shared views
    per_camera_rms: dict[str, float]  # after bundle adjustment
    per_image_rms: dict[str, dict[str, float]]  # camera -> label -> RMS px
    board_poses: dict[str, np.ndarray]  # label -> 4x4 board-to-world
    ba_cost: tuple[float, float]  # initial and final RMS over all observations, px
    ba_iterations: int
    warnings: list[str]
    coverage: dict[str, float]  # camera -> fraction of the image area the corners cover


def calibrate_rig(board: Board, obs: Observations, *,
                  settings: CalibrationSettings | None = None,
                  progress: Callable[[str], None] | None = None) -> RigCalibration:
    """Calibrate every camera, tie them together and bundle-adjust the rig.

    Raises InputError (bad input) or ConfigError (symmetric board used for several cameras)
    with a remedy in the message.
    """
    s = settings or CalibrationSettings()
    C = len(obs.names)
    if C < 2:
        raise InputError("a rig needs at least two cameras")
    if getattr(board, "symmetric", False):
        raise ConfigError(f"the {board.kind} board is 180-degree symmetric, so cameras cannot "
                          "agree on its corner order; use a ChArUco board or a chessboard with "
                          "an odd and an even number of squares per side")
    warnings: list[str] = []
    for c in range(C):
        if not obs.detections[c]:
            raise InputError(f"camera {obs.names[c]!r}: the board was never found in "
                             f"{obs.frames[c] if obs.frames else 'its'} frames; check the board "
                             "options (kind, cols, rows) and that the board is in view and sharp")
    intr = []
    for c in range(C):
        if progress:
            progress(f"intrinsics of {obs.names[c]}")
        intr.append(calibrate_intrinsics(board, obs.detections[c], obs.sizes[c],
                                         name=obs.names[c], settings=s))
    used = [set(r.poses) for r in intr]
    graph = {}
    for a in range(C):
        for b in range(a + 1, C):
            graph[(obs.names[a], obs.names[b])] = len(used[a] & used[b])
    ref = _reference_index(obs.names, s.reference)
    # Extrinsics by a maximum spanning tree of the camera graph, rooted at the reference.
    T = [None] * C  # world (= reference camera) to camera c, 4x4
    T[ref] = np.eye(4)
    tree_edges = []
    while True:
        best = None
        for a in range(C):
            if T[a] is None:
                continue
            for b in range(C):
                if T[b] is not None:
                    continue
                n = len(used[a] & used[b])
                if n > 0 and (best is None or n > best[2]):
                    best = (a, b, n)
        if best is None:
            break
        a, b, n = best
        T[b] = _relative_pose(intr[a], intr[b], used[a] & used[b]) @ T[a]
        tree_edges.append((obs.names[a], obs.names[b], n))
    lonely = [obs.names[c] for c in range(C) if T[c] is None]
    if lonely:
        raise InputError(f"camera(s) {', '.join(map(repr, lonely))} share no board view with "
                         "the others, so the rig cannot be tied together; record frames where "
                         "the board is seen by such a camera and a neighbour at the same time")
    for (na, nb), n in graph.items():
        if 0 < n < GOOD_SHARED:
            warnings.append(f"cameras {na!r} and {nb!r} share only {n} view(s) of the board; "
                            f"show it to both at once in {GOOD_SHARED}+ poses for a firm tie")
    for r in intr:
        if len(r.poses) < GOOD_VIEWS:
            warnings.append(f"camera {r.name!r}: only {len(r.poses)} usable view(s); use "
                            f"{GOOD_VIEWS}+ with the board tilted and near the image corners")
    # Board poses in the world frame: per frame, the camera whose pose explains all views best.
    labels = [k for k in obs.labels() if any(k in u for u in used)]
    poses = {}
    for k in labels:
        cands = [np.linalg.inv(T[c]) @ _rt_to_T(*intr[c].poses[k]) for c in range(C)
                 if k in used[c]]
        errs = [_frame_error(board, obs, intr, T, used, k, P) for P in cands]
        poses[k] = cands[int(np.argmin(errs))]
    if progress:
        progress("bundle adjustment")
    Ks = [r.K.copy() for r in intr]
    dists = [r.dist.copy() for r in intr]
    T, poses, Ks, dists, ba = _bundle_adjust(board, obs, used, T, poses, Ks, dists, ref, s)
    if s.origin == "board":
        first = next(k for k in labels if k in used[ref])
        W = poses[first]  # board-to-(old)world: the board frame becomes the world
        T = [t @ W for t in T]
        Winv = np.linalg.inv(W)
        poses = {k: Winv @ p for k, p in poses.items()}
    cams = tuple(Camera(obs.names[c], Ks[c], dists[c], T[c][:3, :3], T[c][:3, 3], obs.sizes[c])
                 for c in range(C))
    per_image = {obs.names[c]: {} for c in range(C)}
    per_cam = {}
    for c in range(C):
        sq, n = 0.0, 0
        for k in sorted(used[c]):
            det = obs.detections[c][k]
            proj = cams[c].project(_apply(poses[k], board.object_points[det.ids]))
            err2 = np.sum((proj - det.corners) ** 2, axis=1)
            per_image[obs.names[c]][k] = float(np.sqrt(np.mean(err2)))
            sq += float(err2.sum())
            n += len(det.ids)
        per_cam[obs.names[c]] = float(np.sqrt(sq / max(n, 1)))
        if per_cam[obs.names[c]] > HIGH_RMS:
            warnings.append(f"camera {obs.names[c]!r}: RMS reprojection error "
                            f"{per_cam[obs.names[c]]:.2f} px is high; check the square length, "
                            "that the board is flat and in focus, and drop blurred images")
    coverage = {}
    for c in range(C):
        coverage[obs.names[c]] = _coverage(obs, c, used[c])
        if coverage[obs.names[c]] < 0.5:
            warnings.append(f"camera {obs.names[c]!r}: board corners cover only "
                            f"{100 * coverage[obs.names[c]]:.0f}% of the image; distortion is "
                            "poorly known near the borders: show the board near the corners")
    if not ba["success"]:
        warnings.append(f"bundle adjustment stopped without converging ({ba['message']})")
    metadata = {"source": "bapcast calibrate", "board": board.to_dict(),
                "rms_px": float(ba["final_rms"]), "reference": obs.names[ref],
                "origin": s.origin, "tree": [list(e) for e in tree_edges]}
    rig = Rig(cams, centre=ref, metadata=metadata)
    return RigCalibration(rig, intr, graph, per_cam, per_image, poses,
                          (ba["initial_rms"], ba["final_rms"]), ba["nfev"], warnings, coverage)


def _reference_index(names: list[str], reference: str | None) -> int:
    if reference is None:
        return (len(names) - 1) // 2 if len(names) % 2 else len(names) // 2 - 1
    if reference not in names:
        raise ConfigError(f"reference camera {reference!r} is not one of {', '.join(names)}")
    return names.index(reference)


def _rt_to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def _apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def _relative_pose(a: IntrinsicsResult, b: IntrinsicsResult, shared: set[str]) -> np.ndarray:
    """Camera a to camera b, a robust average over the views both see."""
    cands = [_rt_to_T(*b.poses[k]) @ np.linalg.inv(_rt_to_T(*a.poses[k])) for k in shared]
    rots = Rotation.from_matrix(np.stack([c[:3, :3] for c in cands]))
    trans = np.stack([c[:3, 3] for c in cands])
    # Medoid, then the mean of the candidates near it (planar PnP flips and blurred views out).
    ang = np.array([[(rots[i].inv() * rots[j]).magnitude() for j in range(len(cands))]
                    for i in range(len(cands))])
    dist = np.linalg.norm(trans[:, None] - trans[None], axis=-1)
    scale = max(np.median(np.linalg.norm(trans, axis=1)), 1e-9)
    score = ang.sum(axis=1) + (dist / scale).sum(axis=1)
    m = int(np.argmin(score))
    near = (ang[m] < np.radians(2.0)) & (dist[m] < 0.05 * scale)
    T = np.eye(4)
    T[:3, :3] = rots[near].mean().as_matrix()
    T[:3, 3] = np.median(trans[near], axis=0)
    return T


def _frame_error(board, obs, intr, T, used, k, P) -> float:
    errs = []
    for c in range(len(T)):
        if k not in used[c]:
            continue
        det = obs.detections[c][k]
        cam = Camera("c", intr[c].K, intr[c].dist, T[c][:3, :3], T[c][:3, 3], obs.sizes[c])
        errs.append(np.sum((cam.project(_apply(P, board.object_points[det.ids]))
                            - det.corners) ** 2, axis=1))
    return float(np.median(np.concatenate(errs)))


def _coverage(obs: Observations, c: int, labels: set[str]) -> float:
    """Fraction of a 10x10 grid over the image that holds at least one detected corner."""
    w, h = obs.sizes[c]
    grid = np.zeros((10, 10), bool)
    for k in labels:
        uv = obs.detections[c][k].corners
        gx = np.clip((uv[:, 0] / w * 10).astype(int), 0, 9)
        gy = np.clip((uv[:, 1] / h * 10).astype(int), 0, 9)
        grid[gy, gx] = True
    return float(grid.mean())


# ---------------------------------------------------------------------------------------------
# Bundle adjustment


def _project(X, rot_c, t_c, intr):
    """Pixels (M, 2) of camera points: world points X (M, 3), camera rotations (M, 3, 3)..."""
    pc = np.einsum("mij,mj->mi", rot_c, X) + t_c
    x = pc[:, 0] / pc[:, 2]
    y = pc[:, 1] / pc[:, 2]
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=1)


def _bundle_adjust(board, obs, used, T, poses, Ks, dists, ref, s: CalibrationSettings):
    C = len(T)
    labels = sorted(poses)
    fidx = {k: i for i, k in enumerate(labels)}
    F = len(labels)
    cam_of, frame_of, X, uv = [], [], [], []
    for c in range(C):
        for k in used[c]:
            det = obs.detections[c][k]
            cam_of.append(np.full(len(det.ids), c))
            frame_of.append(np.full(len(det.ids), fidx[k]))
            X.append(board.object_points[det.ids])
            uv.append(det.corners)
    cam_of = np.concatenate(cam_of)
    frame_of = np.concatenate(frame_of)
    X = np.concatenate(X).astype(float)
    uv = np.concatenate(uv).astype(float)
    M = len(uv)
    free_cams = [c for c in range(C) if c != ref]
    free_intr = s.free_intrinsics() if s.refine_intrinsics else np.zeros(9, bool)
    n_fi = int(free_intr.sum())
    # Parameter layout: [free camera extrinsics (6 each)] [intrinsics (n_fi each)] [boards (6)]
    o_int = 6 * len(free_cams)
    o_brd = o_int + n_fi * C

    def pack(T, Ks, dists, poses):
        p = []
        for c in free_cams:
            p += list(cv2.Rodrigues(T[c][:3, :3])[0].ravel()) + list(T[c][:3, 3])
        for c in range(C):
            p += list(_intr_vector(Ks[c], dists[c])[free_intr])
        for k in labels:
            P = poses[k]
            p += list(cv2.Rodrigues(P[:3, :3])[0].ravel()) + list(P[:3, 3])
        return np.array(p, float)

    base_intr = np.stack([_intr_vector(Ks[c], dists[c]) for c in range(C)])

    def unpack(p):
        rc = np.zeros((C, 3))
        tc = np.zeros((C, 3))
        rc[ref] = cv2.Rodrigues(T[ref][:3, :3])[0].ravel()
        tc[ref] = T[ref][:3, 3]
        for i, c in enumerate(free_cams):
            rc[c] = p[6 * i:6 * i + 3]
            tc[c] = p[6 * i + 3:6 * i + 6]
        intr = base_intr.copy()
        if n_fi:
            intr[:, free_intr] = p[o_int:o_brd].reshape(C, n_fi)
        b = p[o_brd:].reshape(F, 6)
        return rc, tc, intr, b

    def residuals(p):
        rc, tc, intr, b = unpack(p)
        Rb = Rotation.from_rotvec(b[:, :3]).as_matrix()
        Rc = Rotation.from_rotvec(rc).as_matrix()
        Xw = np.einsum("mij,mj->mi", Rb[frame_of], X) + b[frame_of, 3:]
        proj = _project(Xw, Rc[cam_of], tc[cam_of], intr[cam_of])
        return (proj - uv).ravel()

    n_par = o_brd + 6 * F
    # Column groups for finite differences: parameters of different cameras (or of different
    # board poses) touch disjoint observations, so one perturbation serves a whole group.
    owner = np.full(n_par, -1)  # per column: 0 camera-owned, 1 frame-owned
    slot = np.zeros(n_par, int)  # index of the camera / frame owning the column
    group = np.zeros(n_par, int)
    for i, c in enumerate(free_cams):
        owner[6 * i:6 * i + 6], slot[6 * i:6 * i + 6] = 0, c
        group[6 * i:6 * i + 6] = np.arange(6)
    for c in range(C):
        cols = slice(o_int + n_fi * c, o_int + n_fi * (c + 1))
        owner[cols], slot[cols], group[cols] = 0, c, 6 + np.arange(n_fi)
    for f in range(F):
        cols = slice(o_brd + 6 * f, o_brd + 6 * f + 6)
        owner[cols], slot[cols], group[cols] = 1, f, 6 + n_fi + np.arange(6)
    obs_of = (cam_of, frame_of)
    dense = n_par <= 800

    def jacobian(p):
        J = np.zeros((2 * M, n_par)) if dense else lil_matrix((2 * M, n_par))
        for g in range(group.max() + 1):
            cols = np.flatnonzero(group == g)
            h = 1e-6 * np.maximum(1.0, np.abs(p[cols]))
            dp = np.zeros(n_par)
            dp[cols] = h
            diff = (residuals(p + dp) - residuals(p - dp)).reshape(M, 2)
            for col, step in zip(cols, h):
                sel = np.flatnonzero(obs_of[owner[col]] == slot[col])
                J[2 * sel, col] = diff[sel, 0] / (2 * step)
                J[2 * sel + 1, col] = diff[sel, 1] / (2 * step)
        return J if dense else J.tocsr()

    p0 = pack(T, Ks, dists, poses)
    r0 = residuals(p0)
    sol = least_squares(residuals, p0, jac=jacobian, loss=s.loss, f_scale=s.loss_scale,
                        x_scale="jac", method="trf", tr_solver="exact" if dense else "lsmr",
                        xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100)
    rc, tc, intr, b = unpack(sol.x)
    T_out = []
    for c in range(C):
        Tc = np.eye(4)
        Tc[:3, :3] = cv2.Rodrigues(rc[c])[0]
        Tc[:3, 3] = tc[c]
        T_out.append(Tc)
    poses_out = {}
    for k in labels:
        P = np.eye(4)
        P[:3, :3] = cv2.Rodrigues(b[fidx[k], :3])[0]
        P[:3, 3] = b[fidx[k], 3:]
        poses_out[k] = P
    Ks_out, dists_out = [], []
    for c in range(C):
        fx, fy, cx, cy = intr[c, :4]
        Ks_out.append(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))
        dists_out.append(intr[c, 4:].copy())
    info = {"initial_rms": float(np.sqrt(np.mean(r0.reshape(-1, 2) ** 2) * 2)),
            "final_rms": float(np.sqrt(np.mean(sol.fun.reshape(-1, 2) ** 2) * 2)),
            "nfev": int(sol.nfev), "success": bool(sol.success), "message": sol.message}
    log.info("bundle adjustment: %d observations, %d parameters, RMS %.4f -> %.4f px (%d "
             "evaluations)", M, n_par, info["initial_rms"], info["final_rms"], sol.nfev)
    return T_out, poses_out, Ks_out, dists_out, info


def _intr_vector(K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist[:5]], float)
