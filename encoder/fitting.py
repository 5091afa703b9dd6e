"""``bapcast fit`` (3-D points -> BAPs and BDP) and ``bapcast export`` (-> BVH, .bap, CSV, TRC).

``fit`` reads the trajectories ``bapcast track`` writes (NPZ: ``points`` (T, N, 3), ``parts``,
``fps``), estimates the body on the first ``window`` frames and fits every frame (with
``--smooth-lag N`` smoothed over N frames either side, as the encoder smooths what it sends);
it writes an NPZ (format ``bapcast-fit`` v1): ``bap_values`` (T, 296) in BAP units (1e-5 rad / 1e-5 m),
``mask`` (296,) the BAPs the data determine, ``joint_positions`` (T, J, 3) metres, ``centres``
(J, 3) the subject's rest joint centres, ``bdp`` (the BDP message bytes), ``fps``, ``points``
and ``parts`` (the input, for exporting them).

``export`` turns a fit into BVH (H-Anim joint names), an MPEG-4 ``.bap`` text file, or the 3-D
points (the tracked key points, or with ``--joints`` the fitted joint centres) as CSV or TRC.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoder.smoothing import SMOOTH_LAG, smooth_values
from shared.errors import InputError

log = logging.getLogger(__name__)

FIT_FORMAT = "bapcast-fit"
FIT_VERSION = 1


@dataclass
class FitResult:
    bap_values: np.ndarray  # (T, 296) BAP units
    mask: np.ndarray  # (296,) bool
    joint_positions: np.ndarray  # (T, J, 3) m
    centres: np.ndarray  # (J, 3) m
    bdp: bytes
    fps: float
    points: np.ndarray  # (T, N, 3) the fitted points
    parts: tuple[str, ...]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, format=FIT_FORMAT, version=FIT_VERSION,
                            bap_values=self.bap_values, mask=self.mask,
                            joint_positions=self.joint_positions, centres=self.centres,
                            bdp=np.frombuffer(self.bdp, np.uint8), fps=self.fps,
                            points=self.points, parts=np.array(self.parts))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> FitResult:
        z = _load_npz(path)
        if str(z.get("format", "")) != FIT_FORMAT:
            raise InputError(f"{path}: not a bapcast fit file (run `bapcast fit` first)")
        try:
            return cls(z["bap_values"], z["mask"].astype(bool), z["joint_positions"],
                       z["centres"], z["bdp"].tobytes(), float(z["fps"]), z["points"],
                       tuple(str(p) for p in z["parts"]))
        except KeyError as exc:
            raise InputError(f"{path}: fit file lacks {exc.args[0]!r}") from None


def _load_npz(path) -> dict:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable NPZ file ({exc})") from None


def fit_points(points: np.ndarray, parts, fps: float, *, window: int = 10,
               progress: Callable[[int, int], None] | None = None,
               smooth_lag: int = 0, gait_prior_s: float | None = None,
               viewpoint=None) -> FitResult:
    """Fit the H-Anim skeleton to 3-D key points (T, N, 3) of body parts ``parts``. With
    ``smooth_lag`` > 0 the per-frame fits are smoothed over that many frames either side, as
    the encoder smooths what it sends (:mod:`encoder.smoothing`, ``SMOOTH_LAG``). 0 (the
    default) keeps the per-frame fit: on clean points smoothing only blurs (every studio
    point: 0.90 -> 1.85 mm MPJPE). ``gait_prior_s``: the fit's gait prior, half a stride in
    seconds (None: :data:`encoder.fit.GAIT_HALF_PERIOD_S`; 0 turns it off). ``viewpoint``
    (3,): where the cameras that saw the points stood, for the body estimate's start
    (``encoder.fit.estimate_body(viewpoint=)``); None for points from all round the body."""
    from encoder.fit import (
        GAIT_HALF_PERIOD_S,
        PoseFitter,
        estimate_body,
        fit_mask,
        params_to_values,
    )
    from encoder.service import part_joints
    from protocol.bap_table import ROTATION_UNIT
    from shared.skeleton import bap_units_to_si, baps_to_pose_batch, forward_kinematics

    if isinstance(smooth_lag, bool) or not isinstance(smooth_lag, int) or smooth_lag < 0:
        raise InputError(f"smooth_lag must be a whole number of frames >= 0, got {smooth_lag!r}")
    if gait_prior_s is None:
        gait_prior_s = GAIT_HALF_PERIOD_S
    if not 0 <= gait_prior_s <= 2:
        raise InputError(f"gait_prior_s must be 0..2 seconds (0: off), got {gait_prior_s!r}")
    points = np.asarray(points, float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise InputError(f"points must have shape (T, N, 3), got {points.shape}")
    T, N = points.shape[:2]
    if len(parts) != N:
        raise InputError(f"{len(parts)} part names for {N} points")
    joints = part_joints(list(parts))
    seen = np.isfinite(points[..., 0]).sum(axis=1)
    first = int(np.argmax(seen >= 6)) if (seen >= 6).any() else None
    if first is None:
        raise InputError("no frame has six or more points: nothing to fit")
    window = max(3, min(window, T - first))
    try:
        body, params = estimate_body(points[first:first + window], joints, list(parts),
                                     viewpoint=viewpoint, fps=fps)
    except ValueError as exc:
        raise InputError(f"the body estimate failed: {exc}") from None
    fitter = PoseFitter(body, fps=fps, gait_half_period=gait_prior_s or None)
    fitter.reset(params[-1], history=(params, points[first:first + window]))
    all_params = np.full((T, params.shape[1]), np.nan)
    all_params[first:first + window] = params
    done = first + window
    if progress:
        progress(done, T)
    for i in range(first + window, T):
        all_params[i] = fitter.fit(points[i])
        if progress:
            progress(i + 1, T)
    # Frames before the first usable one take its pose (nothing better is known).
    all_params[:first] = all_params[first]
    values = np.stack([params_to_values(p) / ROTATION_UNIT for p in all_params])
    values = np.round(smooth_values(values, fit_mask(), smooth_lag)).astype(np.int64)
    rots, trans = baps_to_pose_batch(bap_units_to_si(values))
    joint_pos = forward_kinematics(rots, trans, body.centres)[0]
    bdp = body.bdp().to_bytes()
    return FitResult(values, fit_mask(), joint_pos, body.centres,
                     bdp, float(fps), points, tuple(parts))


def add_fit_arguments(p) -> None:
    p.add_argument("input", help="trajectories NPZ from `bapcast track`")
    p.add_argument("--out", "-o", required=True, help="fit NPZ to write")
    p.add_argument("--window", type=int, default=10, help="frames of the body estimate")
    p.add_argument("--smooth-lag", type=int, default=0, metavar="FRAMES",
                   help="smooth the fitted BAPs over this many frames either side, as the "
                        f"encoder does with {SMOOTH_LAG} (default 0: the per-frame fit, best "
                        "for clean points)")
    p.add_argument("--gait-prior", type=float, metavar="SECONDS",
                   help="a limb no point moves takes the other side's pose of this long before "
                        "(default 0.52: half a stride of a walk; 0 lets it relax to the rest "
                        "pose)")


def run_fit(args, progress_factory) -> int:
    z = _load_npz(args.input)
    for key in ("points", "parts", "fps"):
        if key not in z:
            raise InputError(f"{args.input}: lacks {key!r}; give the NPZ `bapcast track` wrote")
    res = fit_points(z["points"], [str(p) for p in z["parts"]], float(z["fps"]),
                     window=args.window, progress=progress_factory("fitting"),
                     smooth_lag=args.smooth_lag, gait_prior_s=args.gait_prior)
    out = res.save(args.out)
    print(f"fitted {len(res.bap_values)} frames ({int(res.mask.sum())} BAPs determined); "
          f"wrote {out}")
    return 0


EXPORTS = ("bvh", "bap", "csv", "trc")


def add_export_arguments(p) -> None:
    p.add_argument("input", help="fit NPZ from `bapcast fit`")
    p.add_argument("--to", required=True, choices=EXPORTS, help="output format")
    p.add_argument("--out", "-o", required=True, help="file to write")
    p.add_argument("--joints", action="store_true",
                   help="csv/trc: the fitted joint centres instead of the tracked key points")
    p.add_argument("--bap-version", choices=("3.1", "3.2"), default="3.2",
                   help=".bap file version (default 3.2)")


def run_export(args) -> int:
    res = FitResult.load(args.input)
    out = Path(args.out)
    T = len(res.bap_values)
    if args.to == "bvh":
        from shared.motionfiles import write_bvh_from_baps

        write_bvh_from_baps(out, res.bap_values * 1e-5, res.fps, centres=res.centres)
    elif args.to == "bap":
        from protocol.bap_table import BAPS
        from protocol.bapfile import ROTATION_UNITS, BapFile, write_bap
        from protocol.frames import BapFrame

        # Our rotations are in 1e-5 rad; a 3.2 file counts them in pi * 1e-5 rad.
        rot = np.array([b.kind == "rotation" for b in BAPS])
        values = res.bap_values.astype(float)
        values[:, rot] *= 1e-5 / ROTATION_UNITS[args.bap_version]
        values = np.round(values).astype(np.int64)
        frames = [BapFrame(values[i].astype(np.int32), res.mask,
                           round(i * 1e6 / res.fps)) for i in range(T)]
        write_bap(BapFile(args.bap_version, out.name, res.fps, frames), out)
    else:
        from shared.skeleton import JOINT_NAMES

        if args.joints:
            pts, names = res.joint_positions, list(JOINT_NAMES)
        else:
            pts = res.points
            names = [f"{p}_{k}" for k, p in enumerate(res.parts)]
        if args.to == "csv":
            from shared.motionfiles import write_points_csv

            write_points_csv(out, pts, names, res.fps)
        else:
            from shared.motionfiles import write_trc

            write_trc(out, pts, names, res.fps)
    print(f"wrote {out} ({args.to}, {T} frames)")
    return 0
