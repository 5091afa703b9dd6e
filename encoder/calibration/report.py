"""The calibration report: a JSON document and its terminal rendering.

JSON (format ``bapcast-calibration-report``, version 1)::

    {"format", "version", "board", "rms_px", "bundle_adjustment": {initial_rms_px, final_rms_px,
     evaluations}, "cameras": [{name, size, views_found, views_used, dropped: {label: reason},
     rms_px, zhang_rms_px, per_image_rms_px: {label: px}, coverage, intrinsics: {fx, fy, cx, cy,
     k1.., std: {..}}, centre_m, rotation_deg}], "graph": [{"cameras": [a, b], "shared_views"}],
     "warnings": [...]}
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from encoder.calibration.solve import RigCalibration

REPORT_FORMAT = "bapcast-calibration-report"
REPORT_VERSION = 1


def report_dict(cal: RigCalibration) -> dict:
    cams = []
    for cam, intr in zip(cal.rig.cameras, cal.intrinsics):
        K, d = cam.K, cam.dist
        cams.append({
            "name": cam.name, "size": list(cam.size),
            "views_found": intr.views_found, "views_used": len(intr.poses),
            "dropped": dict(sorted(intr.dropped.items())),
            "rms_px": round(cal.per_camera_rms[cam.name], 5),
            "zhang_rms_px": round(intr.rms, 5),
            "per_image_rms_px": {k: round(v, 5) for k, v in cal.per_image_rms[cam.name].items()},
            "coverage": round(cal.coverage[cam.name], 3),
            "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                           "k1": d[0], "k2": d[1], "p1": d[2], "p2": d[3], "k3": d[4],
                           "zhang_std": intr.std},
            "centre_m": cam.centre.tolist(),
            "rotation_deg": np.degrees(cv2.Rodrigues(cam.R)[0].ravel()).tolist(),
        })
    return {"format": REPORT_FORMAT, "version": REPORT_VERSION,
            "board": cal.rig.metadata.get("board"),
            "reference": cal.rig.metadata.get("reference"),
            "origin": cal.rig.metadata.get("origin"),
            "rms_px": round(cal.ba_cost[1], 5),
            "bundle_adjustment": {"initial_rms_px": round(cal.ba_cost[0], 5),
                                  "final_rms_px": round(cal.ba_cost[1], 5),
                                  "evaluations": cal.ba_iterations},
            "cameras": cams,
            "graph": [{"cameras": [a, b], "shared_views": n} for (a, b), n in cal.graph.items()],
            "warnings": list(cal.warnings)}


def write_report(cal: RigCalibration, path: str | Path) -> Path:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(report_dict(cal), indent=1, default=float), encoding="utf-8")
    tmp.replace(path)
    return path


def format_report(cal: RigCalibration) -> str:
    """A readable summary: one row per camera, the camera graph, dropped views and warnings."""
    rep = report_dict(cal)
    lines = [(f"rig RMS reprojection error {rep['rms_px']:.3f} px "
              f"(bundle adjustment from {rep['bundle_adjustment']['initial_rms_px']:.3f} px); "
              f"world frame: {rep['origin']} of {rep['reference']!r}"), ""]
    hdr = (f"{'camera':<10} {'views':>9} {'RMS px':>7} {'worst px':>9} {'fx':>9} {'fy':>9} "
           f"{'cx':>8} {'cy':>8} {'k1':>8} {'cover':>6} {'centre (m)':>24}")
    lines += [hdr, "-" * len(hdr)]
    for c in rep["cameras"]:
        i = c["intrinsics"]
        worst = max(c["per_image_rms_px"].values(), default=float("nan"))
        centre = "(" + ", ".join(f"{v:+.3f}" for v in c["centre_m"]) + ")"
        lines.append(f"{c['name']:<10} {c['views_used']:>4}/{c['views_found']:<4} "
                     f"{c['rms_px']:>7.3f} {worst:>9.3f} {i['fx']:>9.2f} {i['fy']:>9.2f} "
                     f"{i['cx']:>8.2f} {i['cy']:>8.2f} {i['k1']:>8.4f} "
                     f"{100 * c['coverage']:>5.0f}% {centre:>24}")
    lines += ["", "camera graph (shared board views):"]
    for g in rep["graph"]:
        a, b = g["cameras"]
        lines.append(f"  {a} -- {b}: {g['shared_views']}")
    for c in rep["cameras"]:
        for label, why in c["dropped"].items():
            lines.append(f"dropped {c['name']} view {label}: {why}")
    for w in rep["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
