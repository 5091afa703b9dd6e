"""Calibration against known truth: per-camera errors of an estimated rig.

Both rigs are expressed in the frame of the estimated rig's reference camera before comparing,
so a calibration whose world is the centre camera can be checked against a studio rig whose
world is the floor.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from shared.camera import Rig


def _to(T_ref: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) re-expressed with the reference camera's frame as the world."""
    R2 = R @ T_ref[:3, :3].T
    return R2, t - R2 @ T_ref[:3, 3]


def rig_errors(estimated: Rig, truth: Rig) -> list[dict]:
    """Per camera (matched by name): focal error (%, worst of fx and fy), principal point error
    (px), camera centre error (mm) and rotation error (degrees), in the reference camera's
    frame; also the distortion coefficients' differences."""
    ref = estimated.cameras[estimated.centre].name
    by_name = {c.name: c for c in truth.cameras}
    if set(by_name) != set(estimated.names):
        raise ValueError(f"rigs name different cameras: {sorted(by_name)} vs "
                         f"{sorted(estimated.names)}")

    def frame(rig, name):
        cam = {c.name: c for c in rig.cameras}[name]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cam.R, cam.t
        return T

    Te, Tt = frame(estimated, ref), frame(truth, ref)
    out = []
    for est in estimated.cameras:
        tru = by_name[est.name]
        Re, te = _to(Te, est.R, est.t)
        Rt, tt = _to(Tt, tru.R, tru.t)
        focal = max(abs(est.K[0, 0] / tru.K[0, 0] - 1), abs(est.K[1, 1] / tru.K[1, 1] - 1))
        out.append({"camera": est.name,
                    "focal_pct": 100 * focal,
                    "principal_point_px": float(np.linalg.norm(est.K[:2, 2] - tru.K[:2, 2])),
                    "centre_mm": 1000 * float(np.linalg.norm(-Re.T @ te + Rt.T @ tt)),
                    "rotation_deg": float(np.degrees(
                        Rotation.from_matrix(Re @ Rt.T).magnitude())),
                    "distortion_diff": (est.dist - tru.dist).tolist()})
    return out
