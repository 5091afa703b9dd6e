"""``bapcast track``: run the tracker over a sequence and write the 3-D trajectories.

Outputs (``OUT.csv`` and ``OUT.npz`` from ``--out OUT``):

- CSV, one row per (frame, point): ``frame, point, part, x, y, z, status,
  residual_<view>... , u_<view>, v_<view>...`` with x, y, z in metres (empty where the point
  has no 3-D position), ``status`` ``tracked`` or ``lost``, per-view reprojection residuals
  (px) and pixels;
- NPZ: ``points`` (T, N, 3), ``pixels`` (T, C, N, 2), ``residuals`` (T, C, N), ``status``
  (T, C, N) (:class:`encoder.tracker.TrackStatus`), ``parts`` (N,), ``views`` (C,), ``fps``.

The skeleton fit runs alongside (as in the encoder) so that lost points are searched for where
the fitted body predicts them; ``--no-fit`` tracks without it.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoder.tracker import Tracker, TrackFrame, check_start_frames, first_start_frame
from shared.camera import Rig
from shared.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class Trajectories:
    points: np.ndarray  # (T, N, 3)
    pixels: np.ndarray  # (T, C, N, 2)
    residuals: np.ndarray  # (T, C, N)
    status: np.ndarray  # (T, C, N)
    parts: tuple[str, ...]
    views: tuple[str, ...]
    fps: float

    @classmethod
    def from_frames(cls, frames: list[TrackFrame], parts, views, fps) -> Trajectories:
        return cls(np.stack([f.points for f in frames]), np.stack([f.pixels for f in frames]),
                   np.stack([f.residuals for f in frames]), np.stack([f.status for f in frames]),
                   tuple(parts), tuple(views), float(fps))

    def save(self, out: str | Path) -> tuple[Path, Path]:
        out = Path(out)
        base = out.with_suffix("") if out.suffix in (".csv", ".npz") else out
        base.parent.mkdir(parents=True, exist_ok=True)
        npz, csv_path = base.with_suffix(".npz"), base.with_suffix(".csv")
        tmp = base.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, points=self.points, pixels=self.pixels,
                            residuals=self.residuals, status=self.status,
                            parts=np.array(self.parts), views=np.array(self.views),
                            fps=self.fps)
        tmp.replace(npz)
        tmp = base.with_suffix(".tmp.csv")
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "point", "part", "x", "y", "z", "status"]
                       + [f"residual_{v}" for v in self.views]
                       + [f"{a}_{v}" for v in self.views for a in ("u", "v")])
            T, N = self.points.shape[:2]
            for t in range(T):
                for k in range(N):
                    p = self.points[t, k]
                    ok = bool(np.all(np.isfinite(p)))
                    row = [t, k, self.parts[k]] + ([f"{x:.6f}" for x in p] if ok else ["", "", ""])
                    row.append("tracked" if ok else "lost")
                    row += [f"{r:.4f}" if np.isfinite(r) else "" for r in self.residuals[t, :, k]]
                    for c in range(len(self.views)):
                        row += [f"{x:.3f}" if np.isfinite(x) else "" for x in self.pixels[t, c, k]]
                    w.writerow(row)
        tmp.replace(csv_path)
        return csv_path, npz


def track_sequence(frames: np.ndarray, rig: Rig, keypoints: np.ndarray, parts, *,
                   fps: float = 25.0, fit: bool = True, window: int = 10,
                   start_frames=None, background: np.ndarray | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Trajectories:
    """Track ``frames`` (T, C, H, W); with ``fit`` the skeleton predicts lost points;
    ``start_frames`` (N,) the frame each key point's pixel belongs to (default 0): tracking
    starts at the earliest, and the frames before it are all lost; ``background`` (C, H, W)
    each view's plate of the empty set (``Tracker(background=)``)."""
    from encoder.service import MotionPipeline

    T = len(frames)
    if T < 2:
        raise InputError(f"tracking needs at least two frames, got {T}")
    start = check_start_frames(start_frames, len(keypoints))
    first = first_start_frame(start)
    if first > T - 2:
        raise InputError(f"the key points' frame {first} leaves fewer than two of the {T} "
                         "frames to track")
    out: list[TrackFrame] = []
    if fit:
        pipe = MotionPipeline(rig, keypoints, parts, fps=fps, window=min(window, T - first),
                              start_frames=start, texture=False,  # trajectories: no BDP
                              background=background, refine_process=True)
        try:
            for i in range(T):
                pipe.process(i, frames[i])
                out.append(pipe.last_track)
                if progress:
                    progress(i + 1, T)
        finally:
            pipe.close()
    else:
        out += [TrackFrame.lost(len(rig), len(keypoints))] * first  # before the key points
        tracker = Tracker(rig, keypoints, parts, fps=fps, start_frames=start - first,
                          background=background)
        out.append(tracker.start(frames[first]))
        if progress:
            progress(first + 1, T)
        for i in range(first + 1, T):
            out.append(tracker.step(frames[i]))
            if progress:
                progress(i + 1, T)
    return Trajectories.from_frames(out, parts, rig.names, fps)


def add_background_arguments(p) -> None:
    p.add_argument("--background", nargs=3, metavar=("LEFT", "CENTRE", "RIGHT"),
                   help="each view's plate of the empty set, rig order: an image, or a folder "
                        "or video of the empty set (its median); the studio renders its own")
    p.add_argument("--background-median", action="store_const", const=True,
                   help="take each view's plate from the per-pixel median of its own frames "
                        "(recorded video of a subject who moves across the set)")
    p.add_argument("--no-background", dest="use_background", action="store_const",
                   const=False, help="track without background plates (the studio's included)")


def add_camera_argument(p) -> None:
    p.add_argument("--cameras", nargs=3, metavar=("LEFT", "CENTRE", "RIGHT"),
                   help="the rig's cameras the views are, by name, in the views' order (a rig "
                        "of more than three cameras; default: the rig's own three)")


def add_arguments(p) -> None:
    p.add_argument("--out", "-o", required=True, help="output base name (writes OUT.csv, OUT.npz)")
    p.add_argument("--views", nargs=3, metavar=("LEFT", "CENTRE", "RIGHT"),
                   help="three videos or image folders in rig order (default: the studio)")
    p.add_argument("--rig", help="rig file (bapcast/Anipose TOML, OpenCV YAML/XML, Qualisys)")
    add_camera_argument(p)
    add_background_arguments(p)
    p.add_argument("--keypoints", help="key-point file of the first centre-view frame "
                                       "(`bapcast pick` writes one)")
    p.add_argument("--auto-keypoints", action="store_const", const=True,
                   help="find key points automatically (see encoder.autoinit)")
    p.add_argument("--no-fit", dest="fit", action="store_false",
                   help="track without the skeleton's predictions")
    p.add_argument("--window", type=int, default=10, help="frames of the body estimate")
    p.add_argument("--cache-dir", help="studio cache")


def run(args, progress_factory, encoder_settings) -> int:
    from encoder.service import prepare_source

    s = encoder_settings
    frames, rig, kp, parts, start_frames, plates = prepare_source(
        s, progress_factory("rendering studio"))
    traj = track_sequence(frames, rig, kp, parts, start_frames=start_frames, fps=s.fps,
                          fit=args.fit, window=args.window, background=plates,
                          progress=progress_factory("tracking"))
    csv_path, npz = traj.save(args.out)
    tracked = np.isfinite(traj.points[..., 0])
    print(f"tracked {int(tracked.sum())} of {tracked.size} (point, frame) pairs "
          f"({100 * tracked.mean():.1f}%), {len(parts)} points x {len(frames)} frames")
    print(f"wrote {csv_path} and {npz}")
    return 0
