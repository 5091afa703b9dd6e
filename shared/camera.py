"""Pinhole cameras with radial/tangential distortion, rigs of them, rig files and triangulation.

Conventions are OpenCV's: world point X maps to camera coordinates ``R @ X + t`` (x right,
y down, z forward), pixels ``(u, v)`` with the origin at the centre of the top-left pixel.
Distortion ``(k1, k2, p1, p2, k3)``. Rig files are TOML (format ``bapcast-rig``, version 1).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.errors import InputError

RIG_FORMAT = "bapcast-rig"
RIG_VERSION = 1


@dataclass(frozen=True, slots=True)
class Camera:
    """One calibrated camera.

    ``K`` (3, 3) intrinsics, ``dist`` (5,) distortion, ``R`` (3, 3) and ``t`` (3,) world to
    camera, ``size`` (width, height) in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    def __post_init__(self) -> None:
        for attr, shape in (("K", (3, 3)), ("dist", (5,)), ("R", (3, 3)), ("t", (3,))):
            value = np.asarray(getattr(self, attr), dtype=float)
            if value.shape != shape:
                raise ValueError(f"camera {self.name!r}: {attr} must have shape {shape}, "
                                 f"got {value.shape}")
            object.__setattr__(self, attr, value)
        if abs(np.linalg.det(self.R) - 1.0) > 1e-6:
            raise ValueError(f"camera {self.name!r}: R is not a rotation (det {np.linalg.det(self.R):.6f})")

    @property
    def P(self) -> np.ndarray:
        """Projection matrix (3, 4) of the undistorted camera."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, shape (3,)."""
        return -self.R.T @ self.t

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit world directions (..., 3) of the rays through undistorted ``pixels`` (..., 2)
        (from :attr:`centre`)."""
        pixels = np.asarray(pixels, float)
        d = np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], axis=-1) \
            @ np.linalg.inv(self.K).T @ self.R
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) in camera coordinates (..., 3)."""
        return np.asarray(points, dtype=float) @ self.R.T + self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel positions (..., 2) of world points (..., 3), with distortion."""
        pc = self.to_camera(points)
        xy = pc[..., :2] / pc[..., 2:3]
        if self.has_distortion:
            k1, k2, p1, p2, k3 = self.dist
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            xy = np.stack([xd, yd], axis=-1)
        K = self.K
        return np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2],
                         K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)

    def undistort_points(self, pixels: np.ndarray) -> np.ndarray:
        """Distortion-free pixel positions (N, 2) of measured pixels (N, 2); NaN stays NaN."""
        pixels = np.asarray(pixels, dtype=float)
        if not self.has_distortion:
            return pixels.copy()
        out = np.full_like(pixels, np.nan)
        ok = np.all(np.isfinite(pixels), axis=-1)
        if ok.any():
            und = cv2.undistortPoints(pixels[ok].reshape(-1, 1, 2), self.K, self.dist, P=self.K)
            out[ok] = und.reshape(-1, 2)
        return out

    def to_dict(self) -> dict:
        return {"name": self.name, "size": list(self.size),
                "matrix": self.K.tolist(), "distortions": self.dist.tolist(),
                "rotation": cv2.Rodrigues(self.R)[0].ravel().tolist(),
                "translation": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "rig") -> Camera:
        """Camera from a rig-file table; InputError naming the field when it is bad."""
        name = str(d.get("name", "?"))
        try:
            K = np.asarray(d["matrix"], dtype=float)
            dist = np.asarray(d.get("distortions", [0.0] * 5), dtype=float)
            rvec = np.asarray(d["rotation"], dtype=float)
            t = np.asarray(d["translation"], dtype=float)
            w, h = (int(v) for v in d["size"])
        except KeyError as exc:
            raise InputError(f"{source}: camera {name!r} lacks field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{source}: camera {name!r} has a malformed field ({exc})") from None
        if rvec.shape != (3,):
            raise InputError(f"{source}: camera {name!r}: rotation must be a Rodrigues 3-vector")
        if dist.shape == (4,):
            dist = np.append(dist, 0.0)
        try:
            return cls(name, K, dist, cv2.Rodrigues(rvec)[0], t, (w, h))
        except ValueError as exc:
            raise InputError(f"{source}: {exc}") from None


def relative_pose(a: Camera, b: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera b's frame from camera a's: ``(R_ab, t_ab)`` with ``Y_b = R_ab Y_a + t_ab``."""
    R_ab = b.R @ a.R.T
    return R_ab, b.t - R_ab @ a.t


def look_at(name: str, position, target, *, K: np.ndarray, size: tuple[int, int],
            up=(0.0, 1.0, 0.0), dist=None) -> Camera:
    """A camera at ``position`` looking at ``target`` with world ``up`` pointing up in the image."""
    position = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Camera(name, K, np.zeros(5) if dist is None else dist, R, -R @ position, size)


@dataclass(frozen=True, slots=True)
class Rig:
    """Synchronised cameras; ``centre`` indexes the template (centre) camera."""

    cameras: tuple[Camera, ...]
    centre: int = 1
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.cameras) < 2:
            raise ValueError(f"cameras: a rig needs at least two cameras, got {len(self.cameras)}")
        if not 0 <= self.centre < len(self.cameras):
            raise ValueError(f"centre must index a camera, got {self.centre}")

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def viewpoint(self) -> np.ndarray:
        """Where the rig looks from (3,): the mean of its cameras' centres."""
        return np.mean([c.centre for c in self.cameras], axis=0)

    def select(self, names) -> Rig:
        """The rig of the cameras ``names`` (in that order: a rig of four or more cameras
        tracked with three of them, LEFT CENTRE RIGHT); the middle one is its centre.
        InputError for a name the rig lacks or one given twice."""
        names = [str(n) for n in names]
        by_name = {c.name: c for c in self.cameras}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise InputError(f"no camera {', '.join(map(repr, missing))} in the rig (its "
                             f"cameras: {', '.join(self.names)})")
        if len(set(names)) != len(names):
            raise InputError(f"cameras given twice: {', '.join(names)}")
        return Rig(tuple(by_name[n] for n in names), centre=len(names) // 2,
                   metadata=dict(self.metadata))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (C, ..., 2) of world points (..., 3) in every camera."""
        return np.stack([c.project(points) for c in self.cameras])

    def triangulate(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear (DLT) triangulation from every view that sees a point.

        Parameters
        ----------
        pixels : ndarray of shape (C, N, 2)
            Measured pixels per camera, NaN where a camera does not see the point.

        Returns
        -------
        points : ndarray of shape (N, 3)
            NaN where fewer than two views see the point.
        residuals : ndarray of shape (C, N)
            Reprojection error in pixels per view (NaN where not seen).
        """
        return triangulate(self.cameras, pixels)

    def to_dict(self) -> dict:
        return {"format": RIG_FORMAT, "version": RIG_VERSION, "centre": self.centre,
                "metadata": dict(self.metadata),
                "cameras": [c.to_dict() for c in self.cameras]}

    def save(self, path: str | Path) -> None:
        import tomli_w

        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(tomli_w.dumps(self.to_dict()), encoding="utf-8")
        tmp.replace(path)

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "rig") -> Rig:
        if d.get("format") != RIG_FORMAT:
            raise InputError(f"{source}: not a bapcast rig file (format = {d.get('format')!r})")
        if d.get("version") != RIG_VERSION:
            raise InputError(f"{source}: unsupported rig version {d.get('version')!r}")
        cams = d.get("cameras")
        if not isinstance(cams, list) or len(cams) < 2:
            raise InputError(f"{source}: field 'cameras' must list at least two cameras")
        centre = d.get("centre", len(cams) // 2)
        if not isinstance(centre, int) or not 0 <= centre < len(cams):
            raise InputError(f"{source}: field 'centre' must index a camera, got {centre!r}")
        return cls(tuple(Camera.from_dict(c, source=source) for c in cams), centre,
                   dict(d.get("metadata", {})))

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        path = Path(path)
        try:
            d = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{path}: rig file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read rig file ({exc})") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: not valid TOML ({exc})") from None
        return cls.from_dict(d, source=str(path))


def triangulate(cameras, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DLT triangulation over the views that see each point; see :meth:`Rig.triangulate`."""
    pixels = np.asarray(pixels, dtype=float)
    C = len(cameras)
    if pixels.ndim != 3 or pixels.shape[0] != C or pixels.shape[2] != 2:
        raise ValueError(f"pixels must have shape ({C}, N, 2), got {pixels.shape}")
    N = pixels.shape[1]
    und = np.stack([cam.undistort_points(pixels[c]) for c, cam in enumerate(cameras)])
    seen = np.all(np.isfinite(und), axis=-1)  # (C, N)
    Ps = np.stack([cam.P for cam in cameras])  # (C, 3, 4)
    # Rows u*P3 - P1 and v*P3 - P2 per view; unseen views contribute zero rows.
    u = np.where(seen, und[..., 0], 0.0)
    v = np.where(seen, und[..., 1], 0.0)
    rows_u = u[..., None] * Ps[:, None, 2, :] - Ps[:, None, 0, :]
    rows_v = v[..., None] * Ps[:, None, 2, :] - Ps[:, None, 1, :]
    A = np.concatenate([rows_u, rows_v], axis=0) * np.concatenate([seen, seen])[..., None]
    A = A.transpose(1, 0, 2)  # (N, 2C, 4)
    # Normalise rows so each view weighs alike.
    norms = np.linalg.norm(A, axis=-1, keepdims=True)
    A = np.divide(A, norms, out=np.zeros_like(A), where=norms > 0)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    points = X[:, :3] / X[:, 3:4]
    enough = seen.sum(axis=0) >= 2
    points[~enough] = np.nan
    residuals = np.full((C, N), np.nan)
    for c, cam in enumerate(cameras):
        proj = cam.project(points)
        r = np.linalg.norm(proj - pixels[c], axis=-1)
        residuals[c] = np.where(seen[c] & enough, r, np.nan)
    return points, residuals
