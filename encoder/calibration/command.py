"""The ``bapcast calibrate`` command: detect the board, calibrate, write the rig and the report.

Settings come from the ``[calibration]`` table of ``--config`` (keys: ``sources``, ``names``,
``board = {kind, cols, rows, square, marker, dictionary}``, ``every``, ``subpix_window``,
``out``, ``format``, ``report`` and every field of
:class:`encoder.calibration.solve.CalibrationSettings`), then from the command line, which wins.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from shared.config import build, load_toml
from shared.errors import ConfigError

log = logging.getLogger(__name__)

_RUN_KEYS = ("sources", "names", "board", "every", "subpix_window", "out", "format", "report",
             "intrinsics_only")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="*", metavar="SOURCE",
                   help="per camera a video, an image folder or a quoted glob of images, in rig "
                        "order (or `sources` in the config)")
    p.add_argument("--config", help="TOML file with a [calibration] table")
    p.add_argument("--names", help="camera names, comma-separated (default from the sources)")
    b = p.add_argument_group("board")
    b.add_argument("--board", choices=("charuco", "chessboard"), help="board kind")
    b.add_argument("--cols", type=int, help="chessboard: inner corners across; charuco: squares")
    b.add_argument("--rows", type=int, help="chessboard: inner corners down; charuco: squares")
    b.add_argument("--square", type=float, help="square side in metres (sets the rig's scale)")
    b.add_argument("--marker", type=float, help="charuco: marker side in metres (default 0.75 "
                                                "of the square)")
    b.add_argument("--dictionary", help="charuco: ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--every", type=int, help="use every N-th frame of videos and folders")
    p.add_argument("--subpix-window", type=int, help="corner refinement half-window, px (default 5, "
                                                  "OpenCV's recipe)")
    p.add_argument("--out", "-o", help="rig file to write (default rig.toml)")
    p.add_argument("--format", choices=("bapcast", "anipose"), help="rig file format")
    p.add_argument("--report", help="JSON report (default: beside the rig, .report.json)")
    p.add_argument("--intrinsics-only", action="store_const", const=True,
                   help="calibrate each camera alone (no rig, no extrinsics)")
    s = p.add_argument_group("solver")
    s.add_argument("--fix-k3", action="store_const", const=True, help="keep k3 at zero")
    s.add_argument("--fix-tangential", action="store_const", const=True,
                   help="keep p1, p2 at zero")
    s.add_argument("--zero-distortion", action="store_const", const=True,
                   help="pinhole cameras (no distortion)")
    s.add_argument("--no-refine-intrinsics", dest="refine_intrinsics", action="store_const",
                   const=False, help="keep each camera's Zhang intrinsics in the rig adjustment")
    s.add_argument("--no-reject", dest="reject_outliers", action="store_const", const=False,
                   help="keep views whose error is an outlier")
    s.add_argument("--loss", help="robust loss: linear, huber, soft_l1 (default), cauchy, arctan")
    s.add_argument("--loss-scale", type=float, help="pixels beyond which residuals are "
                                                    "down-weighted (default 1)")
    s.add_argument("--reference", help="camera defining the world frame (default: the middle)")
    s.add_argument("--origin", choices=("camera", "board"),
                   help="world origin: the reference camera (default) or the first board pose")


def run(args, progress_factory) -> int:
    from encoder.calibration.boards import Board, make_board
    from encoder.calibration.report import format_report, write_report
    from encoder.calibration.solve import (
        CalibrationSettings,
        calibrate_intrinsics,
        calibrate_rig,
    )
    from encoder.calibration.sources import detect_board

    table = dict(load_toml(args.config).get("calibration", {}))
    base = Path(args.config).parent if args.config else Path(".")
    run_table = {k: table.pop(k) for k in _RUN_KEYS if k in table}
    over = {k: getattr(args, k, None) for k in ("fix_k3", "fix_tangential", "zero_distortion",
                                                 "refine_intrinsics", "reject_outliers", "loss",
                                                 "loss_scale", "reference", "origin")}
    settings = build(CalibrationSettings, table, over, source="[calibration]")
    sources = args.sources or [str(base / s) for s in run_table.get("sources", [])]
    if not sources:
        raise ConfigError("give one source per camera (videos, image folders or globs), on the "
                          "command line or as `sources` in the [calibration] table")
    names = args.names.split(",") if args.names else run_table.get("names")
    bd = dict(run_table.get("board", {}))
    for key, val in (("kind", args.board), ("cols", args.cols), ("rows", args.rows),
                     ("square", args.square), ("marker", args.marker),
                     ("dictionary", args.dictionary)):
        if val is not None:
            bd[key] = val
    missing = [k for k in ("kind", "cols", "rows", "square") if k not in bd]
    if missing:
        raise ConfigError(f"board: give {', '.join('--' + ('board' if k == 'kind' else k) for k in missing)}"
                          " (or a [calibration.board] table)")
    try:
        board: Board = make_board(str(bd["kind"]), int(bd["cols"]), int(bd["rows"]),
                                  float(bd["square"]), marker=bd.get("marker"),
                                  dictionary=str(bd.get("dictionary", "DICT_4X4_50")))
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"board: {exc}") from None
    every = args.every or int(run_table.get("every", 1))
    window = args.subpix_window or int(run_table.get("subpix_window", 5))
    obs = detect_board(board, sources, names, every=every, subpix_window=window,
                       progress=progress_factory("detecting corners"))
    for name, d, n in zip(obs.names, obs.detections, obs.frames):
        print(f"{name}: board found in {len(d)} of {n} frames", file=sys.stderr)
    intr_only = args.intrinsics_only or bool(run_table.get("intrinsics_only", False))
    out = Path(args.out or run_table.get("out", "rig.toml"))
    report_path = Path(args.report or run_table.get("report") or out.with_suffix(".report.json"))
    if intr_only or len(sources) == 1:
        import json

        doc = {"format": "bapcast-intrinsics-report", "version": 1, "cameras": []}
        for c, name in enumerate(obs.names):
            r = calibrate_intrinsics(board, obs.detections[c], obs.sizes[c], name=name,
                                     settings=settings)
            K = r.K
            print(f"{name}: RMS {r.rms:.4f} px over {len(r.poses)} views, fx {K[0, 0]:.3f} "
                  f"fy {K[1, 1]:.3f} cx {K[0, 2]:.3f} cy {K[1, 2]:.3f} dist "
                  f"{' '.join(f'{v:.5f}' for v in r.dist)}")
            for label, why in sorted(r.dropped.items()):
                print(f"dropped {name} view {label}: {why}")
            doc["cameras"].append({"name": name, "size": list(r.size), "rms_px": r.rms,
                                   "views_found": r.views_found, "views_used": len(r.poses),
                                   "matrix": K.tolist(), "distortions": r.dist.tolist(),
                                   "std": r.std, "per_image_rms_px": r.per_view,
                                   "dropped": r.dropped})
        report_path.write_text(json.dumps(doc, indent=1))
        print(f"report: {report_path}")
        return 0
    cal = calibrate_rig(board, obs, settings=settings,
                        progress=lambda what: print(f"calibrating: {what}", file=sys.stderr))
    print(format_report(cal))
    from shared.rigfiles import save_rig

    save_rig(cal.rig, out, fmt=args.format or run_table.get("format", "bapcast"))
    write_report(cal, report_path)
    print(f"rig: {out}\nreport: {report_path}")
    return 0
