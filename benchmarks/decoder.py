"""Decoder speed: render + JPEG throughput at 640x480, and end-to-end latency over HTTP.

Targets (issue 7):

- ``pipeline_fps`` >= 50: frames per second the decoder's :class:`decoder.view.FramePipeline`
  publishes at 640x480 (posing in the caller, rendering and JPEG in their own threads, newest
  only between stages), fed a BVH clip's BAP frames as fast as it takes them. The baseline,
  measured in the same run, is the previous decoder's serial path: pose, a new mesh per
  frame, the whole lit scene rendered, JPEG, one after the other in one thread (with today's
  renderer, i.e. already without pyrender's per-frame shader recompilation on OSMesa, which
  made the old decoder slower still and leaked ~1 MB a frame).
- ``latency_p95`` <= 100 ms: capture → frame received over HTTP, 95th percentile: a real
  encoder process (``encode --mocap``, 25 frames/s, the capture time in every packet's
  attachment) and a real decoder process over Zenoh on loopback; an MJPEG client here reads
  every part's ``X-Capture-Time`` and subtracts it from its own receipt time (one clock).
"""

from __future__ import annotations

import asyncio
import logging
import os
import time

import numpy as np

from benchmarks.common import BenchReport
from benchmarks.load import ClientTally, ProcessPair, default_bvh, mjpeg_viewer

DESCRIPTION = "decoder render+JPEG frames/s at 640x480 and capture->HTTP latency p95"

log = logging.getLogger(__name__)

W, H = 640, 480


def _motion(args, frames: int) -> np.ndarray:
    """BAP values (T, 296) of the bench's clip (or a synthetic arm swing without one)."""
    bvh = default_bvh(args)
    if bvh is not None:
        from encoder.service import MocapPipeline

        values = MocapPipeline(bvh, 25.0).values
    else:
        from protocol.bap_table import BAP_BY_NAME

        values = np.zeros((100, 296))
        t = np.arange(100) / 25.0
        for name in ("l_shoulder_flexion", "r_shoulder_flexion"):
            values[:, BAP_BY_NAME[name].id - 1] = 60_000 * np.sin(2 * np.pi * t)
    reps = -(-frames // len(values))
    return np.tile(values, (reps, 1))[:frames]


def _serial_baseline(values: np.ndarray) -> float:
    """Frames/s of the previous decoder: per frame a new body mesh, the whole lit scene
    rendered, then JPEG, all in this thread."""
    import cv2

    from decoder.view import BodyPoser, body_textures, default_rig
    from shared.body import vertex_normals
    from shared.render import Renderer

    tex, floor, wall = body_textures()
    cam = default_rig(W, H).cameras[1]
    poser = BodyPoser()
    with Renderer(W, H, tex, background_textures=(floor, wall), ambient=0.45) as r:
        def one(v):
            verts, _ = poser.pose(v)
            r.set_body(verts, poser.body.faces, poser.body.uv,
                       vertex_normals(verts, poser.body.faces, poser.body.merge))
            colour, _ = r.render(cam, depth=False)
            _, jpg = cv2.imencode(".jpg", cv2.cvtColor(colour, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 85])
            return jpg

        for v in values[:5]:
            one(v)
        t0 = time.perf_counter()
        for v in values:
            one(v)
        return len(values) / (time.perf_counter() - t0)


def _pipeline(values: np.ndarray, seconds: float) -> dict:
    from decoder.hub import FrameHub
    from decoder.view import FramePipeline, ViewSelector, default_rig

    hub = FrameHub(record_seconds=0)
    views = ViewSelector(default_rig(W, H), W, H)
    with FramePipeline(hub.publish, views) as pipe:
        for i in range(10):  # warm-up: shaders, caches
            pipe.submit(values[i], frame_index=i, pts_us=i)
            hub.wait_next_blocking(hub.seq, timeout=2.0)
        c0 = pipe.counters()
        t0 = time.perf_counter()
        i = 0
        while time.perf_counter() - t0 < seconds:
            pipe.submit(values[i % len(values)], frame_index=i, pts_us=i * 40_000)
            i += 1
            # At most one pose ahead of the renderer, as a decoder with a backlog would: the
            # next pose is made while this one renders.
            pipe.wait_taken(0.05)
        elapsed = time.perf_counter() - t0
        c1 = pipe.counters()
        render_ms = float(np.median(pipe.render_ms))
        jpeg_ms = float(np.median(pipe.jpeg_ms))
    rate = {k: (c1[k] - c0[k]) / elapsed for k in c1}
    return {"fps": rate["published"], "submitted_per_s": rate["submitted"],
            "dropped_per_s": rate["dropped_before_render"] + rate["dropped_before_jpeg"],
            "render_ms": render_ms, "jpeg_ms": jpeg_ms}


def _pose_ms(values: np.ndarray) -> float:
    from decoder.view import BodyPoser

    poser = BodyPoser()
    poser.pose(values[0])
    t0 = time.perf_counter()
    for v in values[:50]:
        poser.pose(v)
    return (time.perf_counter() - t0) / min(len(values), 50) * 1000


def _latency(args, seconds: float) -> tuple[list[float], dict, int]:
    bvh = default_bvh(args)
    with ProcessPair(bvh) as pair:
        time.sleep(2.0)  # the decoder's first second (BDP query, warm caches) is not measured
        tally = ClientTally()
        asyncio.run(mjpeg_viewer(pair.http_port, pair.token, time.monotonic() + seconds,
                                 tally, latency=True))
        stats = pair.stats()
    if tally.errors:
        raise RuntimeError(f"latency client failed: {tally.errors[:3]}")
    return tally.latencies_ms, stats, tally.frames


def run(args) -> BenchReport:
    rep = BenchReport("decoder")
    quick = bool(args.quick)
    values = _motion(args, 300)
    base = _serial_baseline(values[: 30 if quick else 120])
    pipe = _pipeline(values, 3.0 if quick else 10.0)
    rep.target("pipeline_fps", pipe["fps"], "frames/s", ">= 50")
    rep.measure("serial_baseline_fps", base, "frames/s")
    rep.measure("speedup_vs_serial", pipe["fps"] / base, "x")
    rep.measure("pose_ms", _pose_ms(values), "ms")
    rep.measure("render_ms_median", pipe["render_ms"], "ms")
    rep.measure("composite_jpeg_ms_median", pipe["jpeg_ms"], "ms")
    rep.measure("poses_dropped_per_s", pipe["dropped_per_s"], "1/s")
    if default_bvh(args) is None:
        rep.notes.append("no BVH (--bvh or ../shared/data/mocap): synthetic arm swing; the "
                         "latency target needs a clip for the encoder and was not run")
        rep.target("latency_p95", None, "ms", "<= 100")
    else:
        lat, stats, _ = _latency(args, 5.0 if quick else 20.0)
        rep.target("latency_p95", float(np.percentile(lat, 95)) if lat else None, "ms",
                   "<= 100")
        rep.measure("latency_median", float(np.median(lat)) if lat else None, "ms")
        rep.measure("latency_max", float(np.max(lat)) if lat else None, "ms")
        rep.measure("latency_samples", len(lat), "frames")
        rep.measure("decoder_latency_p95_at_publish", stats.get("latency_p95_ms"), "ms")
        rep.measure("decoder_fps_live", stats.get("fps"), "frames/s")
        rep.extra["latency_ms"] = [round(x, 2) for x in lat]
    rep.notes.append(f"{os.cpu_count()} cores, OSMesa llvmpipe; the pipeline lights the body "
                     "per vertex (Gouraud, on the CPU) and composites it over a background "
                     "rendered once per view; the serial baseline renders the whole scene with "
                     "pyrender's per-pixel PBR shader every frame")
    if quick:
        rep.notes.append("--quick: 3 s of pipeline, 30 baseline frames, 5 s of latency")
    return rep
