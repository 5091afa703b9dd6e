"""Loss: recovery of the decoded pose after packet loss, and a soak of the real processes.

Targets (issue 7):

- with 10 % of the packets lost at random (and, separately, in bursts of 4), the decoded pose
  is back (the decoder resynchronised, within 5 mm MPJPE of the lossless decode) within one
  intra period (25 frames) after every loss event. Measured in-process: the clip's BAPs through
  :class:`protocol.codec.BapEncoder`, :class:`shared.transport.LossInjector` and the decoder's
  own :class:`decoder.service.LossAwareDecoder` and :class:`~decoder.service.KeyframeRequester`
  (keyframe requests reach the encoder ``RTT_FRAMES`` frames later), against a
  :class:`~protocol.codec.BapDecoder` that sees every packet; MPJPE by forward kinematics of
  the H-Anim skeleton. A frame whose packet was lost shows the last pose (as the decoder's
  video does).
- never a stall or a crash over ``--minutes`` (default 10) of the real processes: ``bapcast
  encode --mocap`` and ``bapcast decode --drop-rate 0.1`` over Zenoh on loopback, ``/stats``
  polled four times a second; a stall is more than 1 s without a new frame.

The same figures without keyframe requests (periodic intra frames only) and with the ``hold``
concealment are reported as measures, to show what each part buys.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from benchmarks.common import BenchReport, data_dir

DESCRIPTION = "loss: pose recovery after 10 % packet loss, and a soak of the real processes"

log = logging.getLogger(__name__)

CLIP = "07_01"
FPS = 25.0
INTRA_PERIOD = 25
RTT_FRAMES = 2  # a keyframe request reaches the encoder two frames (80 ms) later
RECOVERED_MM = 5.0
STALL_S = 1.0


def joints_mm(values: np.ndarray) -> np.ndarray:
    """World joint positions (T, J, 3) in mm of BAP values (T, 296) in BAP units."""
    from shared.skeleton import bap_units_to_si, baps_to_pose_batch, forward_kinematics

    rots, trans = baps_to_pose_batch(bap_units_to_si(np.asarray(values, dtype=float)))
    pos, _ = forward_kinematics(rots, trans)
    return 1000.0 * pos


def simulate(values: np.ndarray, mask: np.ndarray, *, frames: int, rate: float, burst: int,
             seed: int, keyframe_requests: bool = True, conceal: str = "extrapolate",
             rtt_frames: int = RTT_FRAMES, quant: int = 2, min_interval: int = 5) -> dict:
    """Encode ``frames`` frames of the clip (looped), lose packets, decode; the figures.

    Parameters
    ----------
    values : ndarray of shape (T, 296)
        The clip's BAP values (BAP units); mask : ndarray of shape (296,) bool.
    """
    from decoder.service import KeyframeRequester, LossAwareDecoder
    from protocol.codec import BapDecoder, BapEncoder
    from shared.transport import LossInjector

    enc = BapEncoder(quant=quant, intra_period=INTRA_PERIOD)
    ref = BapDecoder()
    dec = LossAwareDecoder(conceal=conceal)
    requester = KeyframeRequester()
    loss = LossInjector(rate, burst, seed)
    T = len(values)
    shown = np.full((frames, values.shape[1]), np.nan)
    reference = np.zeros_like(shown)
    dropped = np.zeros(frames, bool)
    decoded = np.zeros(frames, bool)  # the shown pose is a decoded (not concealed) frame
    arrivals: list[int] = []  # frames at which keyframe requests reach the encoder
    last_intra = -(10**9)
    nbytes = 0
    last = None
    for i in range(frames):
        if arrivals and arrivals[0] <= i:
            while arrivals and arrivals[0] <= i:
                arrivals.pop(0)
            if i - last_intra >= min_interval:
                enc.request_keyframe()
            else:
                arrivals.insert(0, last_intra + min_interval)
        (packet,) = enc.encode_values(values[i % T], mask, round(i * 1e6 / FPS),
                                      keyframe=(i % T == 0))
        if packet.is_keyframe:
            last_intra = i
        nbytes += len(packet.data)
        (frame,) = ref.decode(packet.data)
        reference[i] = frame.values
        if loss.drop():
            dropped[i] = True
            if last is not None:
                shown[i] = last  # nothing arrived: the video holds the last image
            continue
        pose = dec.push(packet.data)
        if pose is not None:
            shown[i] = last = pose.values
            decoded[i] = not pose.concealed
        elif last is not None:
            shown[i] = last
        if keyframe_requests and requester.due(i / FPS, dec.synchronised, dec.packets_lost):
            arrivals.append(i + rtt_frames)
    valid = ~np.isnan(shown[:, 0])
    err = np.full(frames, np.nan)
    err[valid] = np.linalg.norm(joints_mm(shown[valid]) - joints_mm(reference[valid]),
                                axis=-1).mean(-1)
    starts = np.flatnonzero(dropped & ~np.r_[False, dropped[:-1]])
    good = decoded & (err <= RECOVERED_MM)
    good_idx = np.flatnonzero(good)
    k = np.searchsorted(good_idx, starts)
    recovered = k < good_idx.size
    recovery = np.where(recovered, good_idx[np.minimum(k, good_idx.size - 1)] - starts, np.inf)
    if starts.size:  # the last events may not have recovered before the end: leave them out
        tail = starts >= frames - 2 * INTRA_PERIOD
        recovery = recovery[~tail | recovered]
    concealed = valid & ~decoded & ~dropped  # poses the concealment made
    held = valid & dropped  # slots whose packet was lost: the last pose stays on screen
    return {
        "frames": frames, "loss_ratio": float(dropped.mean()), "loss_events": int(starts.size),
        "recovery_frames": recovery,
        "recovery_max": float(recovery.max()) if recovery.size else 0.0,
        "recovery_p95": float(np.percentile(recovery, 95)) if recovery.size else 0.0,
        "recovery_mean": float(recovery.mean()) if recovery.size else 0.0,
        "within_period": float(np.mean(recovery <= INTRA_PERIOD)) if recovery.size else 1.0,
        "err_at_recovery_mm": float(np.max(err[good])) if good.any() else float("nan"),
        "concealed_mpjpe_mm": float(np.nanmean(err[concealed])) if concealed.any() else 0.0,
        "concealed_median_mm": float(np.nanmedian(err[concealed])) if concealed.any() else 0.0,
        "concealed_p95_mm": float(np.nanpercentile(err[concealed], 95))
        if concealed.any() else 0.0,
        "lost_slot_mpjpe_mm": float(np.nanmean(err[held])) if held.any() else 0.0,
        "kbit_per_s": nbytes * 8 / (frames / FPS) / 1e3,
        "keyframe_requests": requester.requests,
        "stream_restarts": dec.restarts,
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(url: str) -> dict | None:
    try:
        with urllib.request.urlopen(url + "/stats", timeout=1.0) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return None


def _rss_mb(pid: int) -> float | None:
    """Resident memory of a process in MiB (Linux), None when unknown."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def soak(clip: str, seconds: float, *, rate: float, burst: int, seed: int) -> dict:
    """The real encoder and decoder processes for ``seconds``, the decoder dropping packets."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    hport = _free_port()
    url = f"http://127.0.0.1:{hport}"
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    py = [sys.executable, "-m", "shared.cli", "-q"]
    logs = Path(tempfile.mkdtemp(prefix="bapcast-soak-"))
    enc_cmd = py + ["encode", "--listen", endpoint, "--mocap", clip, "--stream", "soak"]
    dec_cmd = py + ["decode", "--connect", endpoint, "--stream", "soak", "--http",
                    f"127.0.0.1:{hport}", "--drop-rate", str(rate), "--drop-burst", str(burst),
                    "--drop-seed", str(seed)]
    out = {}
    with open(logs / "encoder.log", "wb") as elog, open(logs / "decoder.log", "wb") as dlog:
        procs = {"encoder": subprocess.Popen(enc_cmd, env=env, stdout=elog, stderr=elog),
                 "decoder": subprocess.Popen(dec_cmd, env=env, stdout=dlog, stderr=dlog)}
        try:
            deadline = time.monotonic() + 120
            first = None
            while first is None and time.monotonic() < deadline:
                if any(p.poll() is not None for p in procs.values()):
                    break
                st = _stats(url)
                if st and st["frames_published"] > 0:
                    first = st
                time.sleep(0.25)
            if first is None:
                raise RuntimeError(f"no decoded frame within 120 s (logs in {logs})")
            t0 = time.monotonic()
            max_gap, last_new, last_count, polls, failed = 0.0, t0, first["frames_published"], 0, 0
            crashed = []
            st = first
            rss0 = _rss_mb(procs["decoder"].pid)
            rss = rss0
            while time.monotonic() - t0 < seconds:
                time.sleep(0.25)
                crashed = [n for n, p in procs.items() if p.poll() is not None]
                if crashed:
                    break
                now_st = _stats(url)
                now = time.monotonic()
                polls += 1
                if now_st is None:
                    failed += 1
                    continue
                st = now_st
                rss = _rss_mb(procs["decoder"].pid) or rss
                if st["frames_published"] > last_count:
                    last_count, last_new = st["frames_published"], now
                max_gap = max(max_gap, now - last_new, st.get("last_frame_age_s") or 0.0)
            took = time.monotonic() - t0
            out.update(seconds=took, max_frame_gap_s=max_gap, polls=polls,
                       failed_polls=failed, stats=st, crashed=crashed,
                       decoder_rss_start_mb=rss0, decoder_rss_end_mb=rss,
                       decoder_rss_growth_mb_per_min=(rss - rss0) / (took / 60)
                       if rss0 is not None and rss is not None and took > 0 else None)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            codes = {}
            for name, p in procs.items():
                try:
                    codes[name] = p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = p.wait()
    text = (logs / "encoder.log").read_text(errors="replace") + \
        (logs / "decoder.log").read_text(errors="replace")
    out["exit_codes"] = codes
    out["tracebacks"] = text.count("Traceback")
    out["logs"] = str(logs)
    return out


def run(args) -> BenchReport:
    from encoder.service import MocapPipeline

    rep = BenchReport("loss")
    data = data_dir()
    clip = args.bvh or (str(data / "mocap" / f"{CLIP}.bvh") if data is not None else None)
    if clip is None or not Path(clip).exists():
        raise FileNotFoundError("bench loss needs a BVH clip: --bvh, or ../shared/data/mocap")
    minutes = getattr(args, "minutes", None) or (0.5 if args.quick else 10.0)
    pipe = MocapPipeline(clip, FPS)
    values, mask = pipe.values, pipe.mask
    frames = int(minutes * 60 * FPS)
    rate = 0.10
    runs = {
        "random": simulate(values, mask, frames=frames, rate=rate, burst=1, seed=args.seed),
        "burst4": simulate(values, mask, frames=frames, rate=rate, burst=4, seed=args.seed),
        "random_no_requests": simulate(values, mask, frames=frames, rate=rate, burst=1,
                                       seed=args.seed, keyframe_requests=False),
        "random_hold": simulate(values, mask, frames=frames, rate=rate, burst=1,
                                seed=args.seed, conceal="hold"),
        "lossless": simulate(values, mask, frames=frames, rate=0.0, burst=1, seed=args.seed),
    }
    for name in ("random", "burst4"):
        r = runs[name]
        rep.target(f"{name}_recovery_max", r["recovery_max"], "frames", f"<= {INTRA_PERIOD}")
        rep.target(f"{name}_losses_recovered_within_period", r["within_period"], "fraction",
                   ">= 1")
        rep.target(f"{name}_error_when_recovered", r["err_at_recovery_mm"], "mm",
                   f"<= {RECOVERED_MM:g}")
        rep.measure(f"{name}_loss_ratio", r["loss_ratio"], "fraction")
        rep.measure(f"{name}_loss_events", r["loss_events"], "count")
        rep.measure(f"{name}_recovery_mean", r["recovery_mean"], "frames")
        rep.measure(f"{name}_recovery_p95", r["recovery_p95"], "frames")
        rep.measure(f"{name}_concealed_mpjpe", r["concealed_mpjpe_mm"], "mm")
        rep.measure(f"{name}_concealed_mpjpe_median", r["concealed_median_mm"], "mm")
        rep.measure(f"{name}_lost_slot_mpjpe", r["lost_slot_mpjpe_mm"], "mm")
        rep.measure(f"{name}_kbit_per_s", r["kbit_per_s"], "kbit/s")
    nr, hold = runs["random_no_requests"], runs["random_hold"]
    rep.measure("no_requests_recovery_max", nr["recovery_max"], "frames")
    rep.measure("no_requests_within_period", nr["within_period"], "fraction")
    rep.measure("no_requests_recovery_mean", nr["recovery_mean"], "frames")
    rep.measure("no_requests_concealed_mpjpe", nr["concealed_mpjpe_mm"], "mm")
    rep.measure("no_requests_kbit_per_s", nr["kbit_per_s"], "kbit/s")
    rep.measure("hold_concealed_mpjpe", hold["concealed_mpjpe_mm"], "mm")
    rep.measure("hold_concealed_mpjpe_median", hold["concealed_median_mm"], "mm")
    rep.measure("lossless_kbit_per_s", runs["lossless"]["kbit_per_s"], "kbit/s")

    s = soak(clip, minutes * 60, rate=rate, burst=1, seed=args.seed)
    st = s["stats"]
    crashes = len(s["crashed"]) + s["tracebacks"] + sum(
        1 for c in s["exit_codes"].values() if c not in (0, -signal.SIGINT))
    rep.target("soak_longest_without_new_frame", s["max_frame_gap_s"], "s", f"<= {STALL_S:g}")
    rep.target("soak_crashes", crashes, "count", "<= 0")
    rep.target("soak_failed_stats_polls", s["failed_polls"], "count", "<= 0")
    rep.measure("soak_seconds", s["seconds"], "s")
    rep.measure("soak_decoder_rss_end", s["decoder_rss_end_mb"], "MiB")
    rep.measure("soak_decoder_rss_growth", s["decoder_rss_growth_mb_per_min"], "MiB/min")
    rep.measure("soak_frames_rendered", st.get("frames_published"), "count")
    rep.measure("soak_frames_decoded", st.get("frames_decoded"), "count")
    rep.measure("soak_frames_concealed", st.get("frames_concealed"), "count")
    rep.measure("soak_loss_ratio", st.get("loss_ratio"), "fraction")
    rep.measure("soak_keyframe_requests", st.get("keyframe_requests"), "count")
    rep.measure("soak_packets_corrupt", st.get("packets_corrupt"), "count")
    rep.measure("soak_fps", st.get("fps"), "frames/s")
    rep.measure("soak_bitrate_kbps", st.get("bitrate_kbps"), "kbit/s")
    rep.measure("soak_latency_mean", st.get("latency_mean_ms"), "ms")
    rep.extra["simulation"] = {k: {m: v for m, v in r.items() if m != "recovery_frames"}
                               for k, r in runs.items()}
    rep.extra["soak"] = {k: v for k, v in s.items() if k != "stats"} | {"stats": st}
    rep.notes.append(f"{Path(clip).name} looped, {frames} frames in-process per run, "
                     f"intra period {INTRA_PERIOD}, keyframe requests {RTT_FRAMES} frames late; "
                     f"soak {minutes:g} min of real processes on loopback, 10 % random loss")
    if args.quick:
        rep.notes.append("--quick: a short run; the targets are for --minutes 10")
    return rep
