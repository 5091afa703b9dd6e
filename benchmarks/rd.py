"""Rate-distortion: the BAP stream at a sweep of quantisers, both modes, against video codecs.

The encoder path runs once (studio -> tracker -> fit -> fixed-lag smoother, as the encoder
sends it and as :mod:`benchmarks.fitting` measures it) on the
studio driven by ``07_01.bvh`` (25 fps, the whole clip up to 250 frames; ``--bvh`` any motion).
Its fitted BAP frames are then coded at each quantiser by ``protocol.codec.BapEncoder`` in the
own predictive mode (``bapcast``: a packet a frame, and ``bapcast-1s``: a packet a second), the
own block mode (``bapcast-dct``: a DCT along time over each second's packet) and the
standard's (``mpeg4``: every intra frame after the first sends each BAP's predicted-symbol
range, sized from the second before; ``mpeg4-ref``: the reference software's default range
throughout, as it encodes unless told otherwise), published through a real Zenoh session
pair on loopback and decoded from the bytes the subscriber received.

What is counted
---------------
* ``bitrate`` (the measure of docs/ARCHITECTURE.md): the Zenoh payloads the subscriber
  received (the codec's packets, their headers and CRCs included) plus the BDP once, amortised
  over the sequence, at the stated frame rate.
* ``wire``: what Zenoh itself wrote on its TCP link for the same samples, counted by a relay
  between the two sessions (the Zenoh frames and message headers around each payload; one
  express publication per packet, as a 25 fps stream sends them). IPv4+TCP headers are not seen
  by a relay: they are estimated as 52 bytes per packet (one segment each, timestamps on).
* image bitrate: ``bitrate`` plus the static background (the empty studio seen by the centre
  camera, sent once as an AVIF still, :data:`BACKGROUND_AVIF_QUALITY`), amortised over the
  sequence.

Distortion
----------
Codec MPJPE: decoded skeleton (decoded BAPs on the BDP's joint centres) against the encoder's
fit; system MPJPE: the same against the studio's truth; angle errors over hips, knees, ankles,
shoulders and elbows. Images: the decoder's body as ``decoder.view.FramePipeline`` draws it
(``BodyPoser`` on the received BDP; the texture the BDP carries, taken from the cameras by the
encoder, drawn unlit), posed by the decoded BAPs, rendered from the centre camera over the
received background, against the studio's centre-view source frame: PSNR and SSIM (Gaussian
11x11, sigma 1.5) on the grey levels (the studio's views are grey), averaged over frames. The
fit's render on the decoder's own cloth (its lights, the BDP's texture left out) is reported
beside it.

Video codecs (PyAV): the same centre-view frames as yuv420p (Y = the grey frame, neutral chroma),
libx264 (preset medium), libx265 (preset fast) and SVT-AV1 (preset 8), each at average-bitrate
targets log-spaced from the BAP stream's bitrate to 1 Mbit/s; bitrate = the elementary-stream
packets' bytes, PSNR/SSIM on the decoded Y plane. Each codec's bitrate at the render's PSNR is
interpolated in log-rate.

Targets: full body (the fitted BAPs) <= 1.0 kbit/s at codec MPJPE <= 5 mm; the own mode at
most half the bits of ``mpeg4`` (the stronger of the two standard encoders) at equal codec
MPJPE over 2..20 mm; the best video codec needs
at least 50x the BAP stream's (image) bitrate to reach the decoded render's PSNR.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Self

import numpy as np

from benchmarks.common import BenchReport, _fmt, data_dir
from benchmarks.fitting import ANGLE_JOINTS

DESCRIPTION = "rate-distortion: BAP modes vs x264/x265/SVT-AV1 (kbit/s, MPJPE, PSNR/SSIM)"

log = logging.getLogger(__name__)

CLIP = "07_01"
STREAM = "rd"
# "bapcast-1s": the own mode with a packet per second (frames_per_packet 25: one header and
# one arithmetic code per second, a second more latency); "bapcast-dct": the own block mode,
# a DCT along time over each second (one packet a second, as bapcast-1s); the others one
# frame per packet.
MODES = ("bapcast", "bapcast-1s", "bapcast-dct", "mpeg4", "mpeg4-ref")
OWN_MODES = ("bapcast", "bapcast-1s", "bapcast-dct")
QUANTS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 18, 22, 26, 31)
QUANTS_QUICK = (2, 8, 24)
# 07_01 is 66 frames at 25 fps; played whole, the walk starts 1.9 m left of the centre, partly
# out of the centre view, where the tracker keeps 13 key points and the fit drifts by metres.
# Its first 50 frames (the fitting bench's) keep the person in view.
FRAMES, FRAMES_QUICK = 50, 20
WINDOW = 10  # frames of the encoder's body estimate (as the encoder's default)
BACKGROUND_AVIF_QUALITY = 66
"""The background's AVIF quality (OpenCV's libavif: AV1 intra, the still-image form of the
best video codec compared): on 07_01's centre view 33.5 KB at 41.19 dB PSNR, where JPEG at
quality 75, used before, took 46.7 KB at 41.13 dB; the render's PSNR is unchanged."""
BACKGROUND_JPEG_QUALITY = 75  # where OpenCV cannot write AVIF (the run's notes say so)
TCPIP_HEADER_BYTES = 52  # IPv4 20 + TCP 20 + timestamps 12, one segment per packet (estimate)
VIDEO_CODECS = (  # (name, encoder, decoder, options, options of its lowest quality)
    ("x264", "libx264", "h264", {"preset": "medium"}, {"crf": "51"}),
    ("x265", "libx265", "hevc", {"preset": "fast", "x265-params": "log-level=error"},
     {"crf": "51"}),
    ("SVT-AV1", "libsvtav1", "libdav1d", {"preset": "8"}, {"crf": "63"}),
)
VIDEO_RATES, VIDEO_RATES_QUICK = 7, 2
VIDEO_MAX_BPS = 1e6
MPJPE_RANGE_MM = (2.0, 20.0)
STEADY_FROM = 25  # frames: the steady-state measures start after the first intra period


class RdReport(BenchReport):
    """The common report with the rate-distortion points appended to its table."""

    def table(self) -> str:
        rows = [("mode", "q", "kbit/s", "+bg kbit/s", "wire kbit/s", "codec mm", "ends mm",
                 "system mm", "codec deg", "PSNR dB", "SSIM")]
        for p in self.extra.get("points", []):
            rows.append((p["mode"], str(p["quant"]), _fmt(p["bitrate_bps"] / 1e3),
                         _fmt(p["image_bitrate_bps"] / 1e3), _fmt(_kbps(p["wire_bitrate_bps"])),
                         _fmt(p["mpjpe_codec_mm"]), _fmt(p.get("end_site_codec_mm")),
                         _fmt(p["mpjpe_system_mm"]), _fmt(p["angle_codec_deg"]),
                         _fmt(p["psnr_db"]), _fmt(p["ssim"])))
        for v in self.extra.get("video", []):
            rows.append((v["codec"], "", _fmt(v["bitrate_bps"] / 1e3), "", "", "", "", "", "",
                         _fmt(v["psnr_db"]), _fmt(v["ssim"])))
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        line = "  ".join(f"{{:<{w}}}" for w in widths)
        out = [line.format(*rows[0]), line.format(*("-" * w for w in widths))]
        out += [line.format(*r) for r in rows[1:]]
        return super().table() + "\n\nrate-distortion points\n" + "\n".join(out)


def _kbps(v):
    return None if v is None else v / 1e3


def run(args) -> BenchReport:
    import importlib.util

    from shared.errors import BapcastError

    lacking = [m for m in ("av", "matplotlib") if importlib.util.find_spec(m) is None]
    if lacking:
        raise BapcastError(f"bench rd needs {' and '.join(lacking)}: pip install "
                           "'bapcast[bench]'")
    rep = RdReport("rd")
    quick = bool(getattr(args, "quick", False))
    clip = getattr(args, "bvh", None)
    if not clip:
        data = data_dir()
        path = None if data is None else data / "mocap" / f"{CLIP}.bvh"
        if path is not None and path.exists():
            clip = str(path)
        else:
            rep.notes.append(f"no {CLIP}.bvh (../shared/data/mocap missing): the procedural gait")
    seed = int(getattr(args, "seed", 0) or 0)
    t0 = time.monotonic()
    enc = encoder_path(clip, FRAMES_QUICK if quick else FRAMES, seed)
    t_enc = time.monotonic() - t0
    T, fps = len(enc.index), enc.fps
    seconds = T / fps
    scene = _Scene(enc)
    # The fit itself on the decoder's body: with the texture the BDP carries, and on the
    # decoder's own cloth (what the render gains by the subject's appearance).
    from protocol.bdp import Bdp

    bdp_sent = Bdp.from_bytes(enc.bdp_bytes)
    fit_render = scene.compare(enc.values, bdp_sent)
    fit_render_cloth = scene.compare(enc.values, bdp_sent, own_cloth=True)
    points: list[dict] = []
    missing: list[str] = []
    t0 = time.monotonic()
    with _Link() as link:
        for mode in MODES:
            for q in QUANTS_QUICK if quick else QUANTS:
                try:
                    coder = _encoder(mode, q)
                except (TypeError, NotImplementedError) as exc:
                    missing.append(f"{mode}: {exc}")
                    break
                try:
                    points.append(_point(mode, q, coder, enc, link, scene))
                except _Missing as exc:
                    missing.append(f"{mode} q={q}: {exc}")
                    break
    t_sweep = time.monotonic() - t0
    scene.close()
    for m in missing:
        rep.notes.append(f"mode missing, its points are not reported: {m}")

    own = [p for p in points if p["mode"] == "bapcast"]
    ref = _reference(own)
    t0 = time.monotonic()
    ladder_lo = ref["bitrate_bps"] if ref else 1e3
    n_rates = VIDEO_RATES_QUICK if quick else VIDEO_RATES
    rates = np.geomspace(ladder_lo, VIDEO_MAX_BPS, n_rates)
    video = []
    frames = enc.images_centre
    for name, encoder_name, decoder_name, opts, lowest in VIDEO_CODECS:
        try:
            pts = [_video_point(name, encoder_name, decoder_name, opts, frames, fps, r)
                   for r in rates]
            if ref is not None and min(pts, key=lambda v: v["bitrate_bps"])["psnr_db"] \
                    >= ref["psnr_db"]:
                # Its rate control stops above the crossing: add its lowest quality setting.
                pts.append(_video_point(name, encoder_name, decoder_name, {**opts, **lowest},
                                        frames, fps, 0))
            video += pts
        except Exception as exc:  # noqa: BLE001 - a codec PyAV lacks is reported, not fatal
            rep.notes.append(f"{name}: {type(exc).__name__}: {exc}")
    t_video = time.monotonic() - t0

    # --- targets ---------------------------------------------------------------------------
    # The stream's steady cost: the BAP packets (headers, payload, CRC) Zenoh delivered; the
    # BDP goes once per stream and is reported beside it, amortised over this short run.
    stream = {m: [{**p, "bitrate_bps": p["payload_bitrate_bps"]} for p in points
                  if p["mode"] == m] for m in OWN_MODES}
    rate5_by = {m: _rate_at(v, 5.0) for m, v in stream.items()}
    known5 = [r for r in rate5_by.values() if r is not None]
    rate5 = min(known5) if known5 else None
    rep.target("full_body_kbps_at_codec_mpjpe_5mm", _kbps(rate5), "kbit/s", "<= 1.0")
    for m, r in rate5_by.items():
        rep.measure(f"{m}_stream_kbps_at_codec_mpjpe_5mm", _kbps(r), "kbit/s")
    rep.measure("own_with_bdp_amortised_kbps_at_codec_mpjpe_5mm",
                _kbps(min((r for r in (_rate_at([p for p in points if p["mode"] == m], 5.0)
                                       for m in OWN_MODES) if r is not None), default=None)),
                "kbit/s")
    mpeg4 = [p for p in points if p["mode"] == "mpeg4"]

    def packets(pts):  # rated by the packets alone (the same BDP would add to both)
        return [{**p, "bitrate_bps": p["payload_bitrate_bps"]} for p in pts]

    def steady(pts):  # after the first intra period (see _point)
        return [{**p, "bitrate_bps": p["steady_payload_bitrate_bps"],
                 "mpjpe_codec_mm": p["steady_mpjpe_codec_mm"]} for p in pts
                if p.get("steady_payload_bitrate_bps")]

    # Both at one frame per packet.
    ratio, cover = _mode_ratio(packets(own), packets(mpeg4))
    rep.target("own_vs_mpeg4_bits_at_equal_mpjpe_max", ratio, "ratio", "<= 0.5")
    with_bdp_ratio, _ = _mode_ratio(own, mpeg4)
    ref_ranges = [p for p in points if p["mode"] == "mpeg4-ref"]
    rep.measure("own_vs_mpeg4_default_ranges_bits_at_equal_mpjpe_max",
                _mode_ratio(packets(own), packets(ref_ranges))[0], "ratio")
    rep.measure("mpeg4_sent_ranges_vs_default_bits_at_equal_mpjpe_max",
                _mode_ratio(packets(mpeg4), packets(ref_ranges))[0], "ratio")
    for name, other in (("mpeg4", mpeg4), ("mpeg4_default_ranges", ref_ranges)):
        r, _ = _mode_ratio(steady(own), steady(other))
        rep.measure(f"own_vs_{name}_bits_at_equal_mpjpe_max_after_first_second", r, "ratio")
    for mode in MODES:
        pts = [p for p in points if p["mode"] == mode]
        if ratio is None and pts:
            e = [p["mpjpe_codec_mm"] for p in pts]
            rep.notes.append(f"own vs mpeg4: {mode}'s points span codec MPJPE {min(e):.2f}.."
                             f"{max(e):.2f} mm")
    if ratio is not None and cover is not None and (cover[0] > MPJPE_RANGE_MM[0] + 1e-9
                                                   or cover[1] < MPJPE_RANGE_MM[1] - 1e-9):
        rep.notes.append(f"own vs mpeg4: the two curves cover codec MPJPE {cover[0]:.2f}.."
                         f"{cover[1]:.2f} mm only of {MPJPE_RANGE_MM[0]}..{MPJPE_RANGE_MM[1]}")
    crossings = {}
    best = None
    if ref is not None:
        for name, *_ in VIDEO_CODECS:
            pts = [v for v in video if v["codec"] == name]
            if pts:
                crossings[name] = _crossing(pts, ref["psnr_db"])
        known = [(c["bitrate_bps"], n, c["bound"]) for n, c in crossings.items()
                 if c["bitrate_bps"] is not None]
        if known:
            best = min(known)
    video_ratio = None if best is None else best[0] / ref["image_bitrate_bps"]
    rep.target("best_video_codec_bits_over_bap_image_bits_at_render_psnr", video_ratio, "x",
               ">= 50")
    if best is not None and best[2] != "=":
        rep.notes.append(f"{best[1]}'s bitrate at the render's PSNR is a bound ({best[2]} "
                         f"{best[0] / 1e3:.1f} kbit/s): the ladder did not bracket it")

    # --- measures --------------------------------------------------------------------------
    if ref is not None:
        rep.measure("reference_quant", ref["quant"], "")
        rep.measure("reference_bitrate_kbps", ref["bitrate_bps"] / 1e3, "kbit/s")
        rep.measure("reference_payload_only_kbps", ref["payload_bitrate_bps"] / 1e3, "kbit/s")
        rep.measure("reference_wire_kbps", _kbps(ref["wire_bitrate_bps"]), "kbit/s")
        rep.measure("reference_wire_tcpip_est_kbps", _kbps(ref["wire_tcpip_bitrate_bps"]),
                    "kbit/s")
        rep.measure("reference_image_bitrate_kbps", ref["image_bitrate_bps"] / 1e3, "kbit/s")
        rep.measure("reference_mpjpe_codec", ref["mpjpe_codec_mm"], "mm")
        rep.measure("reference_end_site_codec", ref["end_site_codec_mm"], "mm")
        rep.measure("reference_mpjpe_system", ref["mpjpe_system_mm"], "mm")
        rep.measure("reference_angle_codec", ref["angle_codec_deg"], "deg")
        rep.measure("reference_angle_system", ref["angle_system_deg"], "deg")
        rep.measure("reference_render_psnr", ref["psnr_db"], "dB")
        rep.measure("reference_render_ssim", ref["ssim"], "")
        if best is not None:
            rep.measure("best_video_codec_bits_over_bap_bits_no_background",
                        best[0] / ref["bitrate_bps"], "x")
            # A long session: the background and the BDP, sent once, amortise to nothing.
            rep.measure("best_video_codec_bits_over_bap_packets_alone",
                        best[0] / ref["payload_bitrate_bps"], "x")
        for name, c in crossings.items():
            rep.measure(f"{name}_kbps_at_render_psnr", _kbps(c["bitrate_bps"]), "kbit/s")
    rep.measure("own_vs_mpeg4_bits_with_bdp_at_equal_mpjpe_max", with_bdp_ratio, "ratio")
    rep.measure("fit_render_psnr", fit_render[0], "dB")
    rep.measure("fit_render_psnr_decoder_cloth", fit_render_cloth[0], "dB")
    rep.measure("fit_render_ssim", fit_render[1], "")
    rep.measure("fit_render_ssim_decoder_cloth", fit_render_cloth[1], "")
    rep.measure("bdp_texture_bytes", len(bdp_sent.texture or b""), "B")
    rep.measure("bdp_texture_seen_share", enc.texture_seen, "")
    rep.measure("background_bytes", scene.background_bytes, "B")
    rep.measure("background_only_psnr", scene.background_psnr, "dB")
    rep.measure("background_only_ssim", scene.background_ssim, "")
    rep.measure("bdp_bytes", len(enc.bdp_bytes), "B")
    rep.measure("frames", T, "")
    rep.measure("encoder_path_seconds", t_enc, "s")
    rep.measure("sweep_seconds", t_sweep, "s")
    rep.measure("video_seconds", t_video, "s")

    rep.notes.append(
        f"{T} frames at {fps:g} fps ({seconds:.2f} s) of "
        f"{Path(clip).name if clip else 'the procedural gait'} (frames {enc.index[0]}.."
        f"{enc.index[-1]}); the full-body target counts the BAP packets Zenoh delivered "
        "(headers and CRC included; the BDP, sent once per stream, is reported beside it); "
        "bitrate in the table = packets + BDP once, amortised over the run; image bitrate adds "
        f"the background ({scene.background_format}, q{scene.background_quality}) once; "
        "wire = bytes Zenoh wrote on TCP (relay count), "
        f"+tcpip adds an estimated {TCPIP_HEADER_BYTES} B per packet")
    rep.notes.append("PSNR/SSIM on grey levels (the studio's views are grey), mean of per-frame "
                     "values; the decoded body is the decoder's (the BDP's joint centres and "
                     "girths) wearing the texture the encoder took from the cameras (sent in "
                     "the BDP, counted in its bytes), drawn unlit at 1x without supersampling")
    if ref is not None:
        rep.notes.append(f"reference point (render PSNR, video comparison): own mode q="
                         f"{ref['quant']}, the coarsest with codec MPJPE <= 5 mm (else q=2)")
        if ref["psnr_db"] <= scene.background_psnr:
            rep.notes.append("the decoded render's PSNR is no better than the background "
                             f"alone ({scene.background_psnr:.2f} dB): the decoder's body, "
                             "placed with the system's error, costs as much where it is drawn "
                             "as it gains where it belongs")
    if quick:
        rep.notes.append(f"--quick: {T} frames, quantisers {QUANTS_QUICK}, {n_rates} video "
                         "bitrates; the targets are for the full run")
    rep.extra["points"] = points
    rep.extra["video"] = video
    rep.extra["crossings"] = crossings
    rep.extra["reference"] = None if ref is None else {k: ref[k] for k in ("mode", "quant")}
    rep.extra["plots"] = [str(p) for p in _plots(args, points, video, ref)]
    return rep


# ---------------------------------------------------------------------------------------------
# The encoder path, once


@dataclass
class EncoderRun:
    """What the encoder path gave: fitted BAPs of consecutive frames and the truth beside."""

    index: np.ndarray  # (T,) studio frame indices
    values: np.ndarray  # (T, 296) fitted BAP values, BAP units (float)
    mask: np.ndarray  # (296,) bool
    centres: np.ndarray  # (J, 3) the fitted body's joint centres
    bdp_bytes: bytes
    texture_seen: float | None  # share of the BDP texture's atlas the cameras saw
    truth_positions: np.ndarray  # (T, J, 3)
    truth_rotations: np.ndarray  # (T, J, 3, 3)
    images_centre: np.ndarray  # (T, H, W) uint8, the source frames of the centre view
    camera: object  # the centre camera
    config: object  # the StudioConfig
    fps: float
    background_centre: np.ndarray  # (H, W) uint8, the centre view of the empty studio


def encoder_path(clip: str | None, frames: int, seed: int) -> EncoderRun:
    """Studio -> tracker -> fit (``MotionPipeline``), as the encoder process runs it."""
    from encoder.service import MotionPipeline
    from encoder.studio import StudioConfig, load_or_render
    from shared.cli import default_cache_dir

    seq = load_or_render(StudioConfig(frames=frames, bvh=clip, seed=seed), default_cache_dir())
    kp, _ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, fps=seq.fps, window=WINDOW, start_frames=start,
                          background=seq.background)
    values = {}
    for i in range(len(seq.images)):
        for index, v, _mask in pipe.process(i, seq.images[i]):
            values[index] = v
    for index, v, _mask in pipe.flush():  # the frames the smoother still held
        values[index] = v
    if not values:
        raise RuntimeError("the encoder path gave no BAP frames (no body estimate)")
    idx = np.array(sorted(values))
    c = seq.rig.centre
    return EncoderRun(idx, np.stack([values[i] for i in idx]), pipe.mask.copy(),
                      pipe.body.centres.copy(), pipe.bdp().to_bytes(), pipe.texture_seen,
                      seq.joint_positions[idx], seq.joint_rotations[idx], seq.images[idx, c],
                      seq.rig.cameras[c], seq.config, seq.fps, seq.background[c])


# ---------------------------------------------------------------------------------------------
# Zenoh on loopback, through a counting relay


class _Relay:
    """A TCP relay on loopback that counts the bytes it forwards each way."""

    def __init__(self, target_port: int) -> None:
        self._target = ("127.0.0.1", target_port)
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._lock = threading.Lock()
        self.up = 0  # client (publisher) -> target (subscriber)
        self.down = 0
        self.connections = 0
        self._socks: list[socket.socket] = []
        self._closed = False
        threading.Thread(target=self._accept, daemon=True, name="rd-relay").start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            target = socket.create_connection(self._target)
            for s in (client, target):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._socks += [client, target]
                self.connections += 1
            threading.Thread(target=self._pump, args=(client, target, "up"), daemon=True).start()
            threading.Thread(target=self._pump, args=(target, client, "down"),
                             daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, way: str) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                with self._lock:
                    setattr(self, way, getattr(self, way) + len(data))
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return self.up, self.down

    def close(self) -> None:
        self._closed = True
        self._server.close()
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.close()
            except OSError:
                pass


class _Link:
    """A subscriber session listening on loopback and a publisher session connected to it
    through :class:`_Relay`; ``send`` publishes packets and returns what the subscriber got."""

    def __enter__(self) -> Self:
        import zenoh

        from protocol.keys import ROOT, bap_key, bdp_key
        from shared.transport import open_session

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self._bap, self._bdp = bap_key(STREAM), bdp_key(STREAM)
        self._cond = threading.Condition()
        self._got: list[tuple[str, bytes]] = []
        # No shared memory: on one host Zenoh would hand the BDP (9 KB with its texture)
        # past the relay, which counts what two hosts would put on the link.
        self.sub_session = open_session(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False)
        self.relay = _Relay(port)
        self.pub_session = open_session(connect=[f"tcp/127.0.0.1:{self.relay.port}"],
                                        shared_memory=False)
        self.sub = self.sub_session.declare_subscriber(f"{ROOT}/{STREAM}/*", self._on_sample)
        # Express: every put leaves at once in its own batch, as at a 25 fps pace; the burst
        # blocks rather than drops when the queue is full (the encoder's pace never fills it).
        block = zenoh.CongestionControl.BLOCK
        self.pub = self.pub_session.declare_publisher(self._bap, express=True,
                                                      congestion_control=block)
        self.pub_bdp = self.pub_session.declare_publisher(self._bdp, express=True,
                                                          congestion_control=block)
        # Until the subscriber's declaration has reached the publisher, puts are dropped.
        deadline = time.monotonic() + 15.0
        while not self._wait(1, 0.1):
            if time.monotonic() > deadline:
                self.__exit__(None, None, None)
                raise RuntimeError("Zenoh loopback: the subscriber never received a probe")
            self.pub_bdp.put(b"probe")
        self._drain()
        return self

    def _on_sample(self, sample) -> None:
        with self._cond:
            self._got.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))
            self._cond.notify_all()

    def _wait(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self._got) >= n, timeout)

    def _drain(self) -> None:
        """Send a fence and wait for it: everything in flight before it has arrived."""
        fence = b"fence-%d" % time.monotonic_ns()
        with self._cond:
            self._got.clear()
        self.pub_bdp.put(fence)
        deadline = time.monotonic() + 10.0
        with self._cond:
            while not any(p == fence for _, p in self._got):
                if not self._cond.wait(max(0.0, deadline - time.monotonic())):
                    raise RuntimeError("Zenoh loopback: the fence never arrived")
            self._got.clear()

    def send(self, bdp: bytes, packets: list[bytes]) -> tuple[bytes | None, list[bytes], int]:
        """Publish the BDP once and the packets; (BDP got, packets got, relay bytes up)."""
        self._drain()
        up0, _ = self.relay.counts()
        self.pub_bdp.put(bdp)
        for p in packets:
            self.pub.put(p)
        if not self._wait(len(packets) + 1, 30.0):
            log.warning("Zenoh loopback: %d of %d samples arrived", len(self._got),
                        len(packets) + 1)
        up1, _ = self.relay.counts()
        with self._cond:
            got = list(self._got)
            self._got.clear()
        bdp_got = next((p for k, p in got if k == self._bdp), None)
        return bdp_got, [p for k, p in got if k == self._bap], up1 - up0

    def __exit__(self, *exc) -> None:
        for ent in ("pub", "pub_bdp", "sub"):
            obj = getattr(self, ent, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception as err:  # noqa: BLE001 - zenoh's own errors on closing
                    log.debug("undeclare %s: %s", ent, err)
        for ent in ("pub_session", "sub_session"):
            obj = getattr(self, ent, None)
            if obj is not None:
                obj.close()
        if getattr(self, "relay", None) is not None:
            self.relay.close()


# ---------------------------------------------------------------------------------------------
# One rate-distortion point


class _Missing(Exception):
    """A mode the codec cannot code or decode (yet)."""


def _encoder(mode: str, quant: int):
    from protocol.codec import BapEncoder

    if mode == "bapcast":
        return BapEncoder(quant=quant)
    if mode == "bapcast-1s":
        return BapEncoder(quant=quant, frames_per_packet=25)
    if mode == "mpeg4-ref":  # the standard's coding with the reference's default ranges
        return BapEncoder(quant=quant, mode="mpeg4", mpeg4_ranges=False)
    # bapcast-dct: one block per intra period (25 frames), its default
    return BapEncoder(quant=quant, mode=mode)


def _point(mode: str, quant: int, coder, enc: EncoderRun, link: _Link, scene) -> dict:
    from protocol.bdp import Bdp
    from protocol.codec import BapDecoder
    from shared.errors import BitstreamError

    step = round(1e6 / enc.fps)
    packets = []
    for k, i in enumerate(enc.index):
        for pkt in coder.encode_values(enc.values[k], enc.mask, int(i) * step):
            packets.append(bytes(pkt.data))
    packets += [bytes(pkt.data) for pkt in coder.flush()]
    bdp_got, got, wire = link.send(enc.bdp_bytes, packets)
    if bdp_got is None or len(got) != len(packets):
        raise RuntimeError(f"{mode} q={quant}: {len(got)} of {len(packets)} packets arrived")
    bdp = Bdp.from_bytes(bdp_got)
    dec = BapDecoder()
    frames = []
    try:
        for data in got:
            frames += dec.decode(data)
    except BitstreamError as exc:
        raise _Missing(f"the decoder rejects its packets ({exc})") from None
    if len(frames) != len(enc.index):
        raise RuntimeError(f"{mode} q={quant}: {len(frames)} of {len(enc.index)} frames "
                           "decoded")
    decoded = np.stack([f.values for f in frames]).astype(float)
    centres = scene.poser(bdp).centres  # as the decoder's BodyPoser places the joints
    pos_d, rot_d, ends_d = _skeleton(decoded, centres)
    pos_f, rot_f, ends_f = _skeleton(enc.values, enc.centres)
    seconds = len(enc.index) / enc.fps
    payload = sum(len(p) for p in got)
    bits = 8 * (payload + len(bdp_got))
    wire_ok = wire >= payload + len(bdp_got)  # else the samples did not go through the relay
    psnr, ssim = scene.compare(decoded, bdp)
    # After the first intra period (a packet a frame only): a long stream's steady state,
    # where mpeg4's sent ranges are in force.
    steady_rate = steady_mpjpe = None
    if len(got) == len(frames) > STEADY_FROM:
        steady_rate = 8 * sum(len(p) for p in got[STEADY_FROM:]) * enc.fps / (
            len(frames) - STEADY_FROM)
        steady_mpjpe = 1000 * float(np.mean(np.linalg.norm(
            pos_d[STEADY_FROM:] - pos_f[STEADY_FROM:], axis=-1)))
    return {
        "mode": mode, "quant": quant, "frames": len(frames), "packets": len(got),
        "steady_payload_bitrate_bps": steady_rate, "steady_mpjpe_codec_mm": steady_mpjpe,
        "payload_bytes": payload, "bdp_bytes": len(bdp_got),
        "wire_bytes": wire if wire_ok else None,
        "payload_bitrate_bps": 8 * payload / seconds,
        "bitrate_bps": bits / seconds,
        "image_bitrate_bps": (bits + 8 * scene.background_bytes) / seconds,
        "wire_bitrate_bps": 8 * wire / seconds if wire_ok else None,
        "wire_tcpip_bitrate_bps": (8 * (wire + TCPIP_HEADER_BYTES * (len(got) + 1)) / seconds
                                   if wire_ok else None),
        "mpjpe_codec_mm": 1000 * float(np.mean(np.linalg.norm(pos_d - pos_f, axis=-1))),
        # The hand tips, toes and head top, which the wrists', ankles' and skull base's BAPs
        # move and the 17 joint centres of the MPJPE do not.
        "end_site_codec_mm": 1000 * float(np.mean(np.linalg.norm(ends_d - ends_f, axis=-1))),
        "mpjpe_system_mm": 1000 * float(np.mean(np.linalg.norm(pos_d - enc.truth_positions,
                                                               axis=-1))),
        "angle_codec_deg": _angle_error(rot_d, rot_f),
        "angle_system_deg": _angle_error(rot_d, enc.truth_rotations),
        "psnr_db": psnr, "ssim": ssim,
    }


def _skeleton(values_bap: np.ndarray, centres: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions (T, J, 3), local rotations (T, J, 3, 3) and the end sites' positions
    (T, 5, 3: hand tips, toes, head top) of BAP values (T, 296)."""
    from shared.skeleton import (
        bap_units_to_si,
        baps_to_pose_batch,
        end_site_positions,
        forward_kinematics,
    )

    rots, trans = baps_to_pose_batch(bap_units_to_si(values_bap))
    pos, glob = forward_kinematics(rots, trans, centres)
    return pos, rots, end_site_positions(pos, glob)


def _angle_error(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Mean angle (deg) of R_a^T R_b over frames and :data:`ANGLE_JOINTS`."""
    from scipy.spatial.transform import Rotation

    from shared.skeleton import JOINT_INDEX

    j = [JOINT_INDEX[n] for n in ANGLE_JOINTS]
    rel = np.einsum("tjik,tjil->tjkl", rot_a[:, j], rot_b[:, j]).reshape(-1, 3, 3)
    return float(np.degrees(np.mean(Rotation.from_matrix(rel).magnitude())))


# ---------------------------------------------------------------------------------------------
# Images: the decoder's render over the background, and the metrics


class _Scene:
    """The centre view's background (sent once) and the decoder's body renderer."""

    def __init__(self, enc: EncoderRun) -> None:
        import cv2

        self.enc = enc
        bg = enc.background_centre
        self.background_format, self.background_quality = "AVIF", BACKGROUND_AVIF_QUALITY
        try:
            ok, still = cv2.imencode(".avif", bg, [cv2.IMWRITE_AVIF_QUALITY,
                                                   BACKGROUND_AVIF_QUALITY])
        except cv2.error:  # an OpenCV built without libavif
            ok = False
        if not ok:
            self.background_format, self.background_quality = "JPEG", BACKGROUND_JPEG_QUALITY
            ok, still = cv2.imencode(".jpg", bg, [cv2.IMWRITE_JPEG_QUALITY,
                                                  BACKGROUND_JPEG_QUALITY])
        if not ok:
            raise RuntimeError("encoding the background failed")
        self.background_bytes = len(still)
        self.background = cv2.imdecode(still, cv2.IMREAD_GRAYSCALE)
        src = enc.images_centre
        self.background_psnr = float(np.mean([psnr(self.background, s) for s in src]))
        self.background_ssim = float(np.mean([ssim(self.background, s) for s in src]))
        self._renderer = None
        self._posers: dict[bytes, object] = {}

    def poser(self, bdp):
        """The decoder's ``BodyPoser`` of ``bdp`` (built once per BDP: every point of the sweep
        receives the same one)."""
        from decoder.view import BodyPoser

        key = bdp.to_bytes()
        if key not in self._posers:
            self._posers[key] = BodyPoser(bdp)
        return self._posers[key]

    def compare(self, values_bap: np.ndarray, bdp, *, own_cloth: bool = False
                ) -> tuple[float, float]:
        """Mean PSNR (dB) and SSIM of the decoded renders (T frames) against the source: the
        body of ``bdp`` posed by ``values_bap`` (T, 296), drawn as the decoder draws it (its
        texture unlit; ``own_cloth`` or a BDP without one: the decoder's cloth, lit)."""
        from decoder.view import body_textures
        from shared.render import Renderer, to_grey

        poser = self.poser(bdp)
        if self._renderer is None:
            w, h = self.enc.camera.size
            self._renderer = Renderer(w, h, None, ambient=0.45)
        renderer = self._renderer
        baked = bdp.texture is not None and not own_cloth
        renderer.set_body_texture(bdp.texture_image() if baked else body_textures()[0])
        ps, ss = [], []
        for t in range(len(values_bap)):
            v, n = poser.pose(values_bap[t])
            colours = np.ones((len(v), 4), np.float32) if baked else renderer.vertex_shade(n)
            renderer.set_body(v, poser.body.faces, poser.body.uv, n, colours)
            colour, depth = renderer.render(self.enc.camera, flat=True)
            img = np.where(depth > 0, to_grey(colour), self.background)
            ps.append(psnr(img, self.enc.images_centre[t]))
            ss.append(ssim(img, self.enc.images_centre[t]))
        return float(np.mean(ps)), float(np.mean(ss))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB, peak 255) of two uint8 images of the same shape."""
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window 11x11, sigma 1.5, K1 0.01, K2 0.03, L 255)
    of two grey images (H, W), over the whole image (borders reflected)."""
    import cv2

    x, y = a.astype(np.float64), b.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z):
        return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())


# ---------------------------------------------------------------------------------------------
# Video codecs


def _video_point(name: str, encoder_name: str, decoder_name: str, options: dict,
                 frames: np.ndarray, fps: float, bitrate: float) -> dict:
    """Encode grey frames (T, H, W) at an average-bitrate target (0: the codec's own rate
    control as ``options`` set it); measure what came out."""
    import av

    # SVT-AV1 prints two dozen lines of banner and settings per encoder on stderr unless
    # told otherwise (its log level: 1, errors only); a caller's own setting wins.
    os.environ.setdefault("SVT_LOG", "1")
    T, H, W = frames.shape
    rate = Fraction(fps).limit_denominator(1001)
    ctx = av.CodecContext.create(encoder_name, "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "yuv420p"
    ctx.time_base = 1 / rate
    ctx.framerate = rate
    if bitrate:
        ctx.bit_rate = int(bitrate)
    ctx.thread_count = 2
    ctx.options = dict(options)
    chroma = np.full((H // 2, W), 128, np.uint8)  # U and V planes, (H/4, W) each, stacked
    packets = []
    for t in range(T):
        vf = av.VideoFrame.from_ndarray(np.vstack([frames[t], chroma]), format="yuv420p")
        vf.pts = t
        packets += ctx.encode(vf)
    packets += ctx.encode(None)
    nbytes = sum(p.size for p in packets)
    dec = av.CodecContext.create(decoder_name, "r")
    out = []
    for p in packets:
        out += [f.to_ndarray(format="yuv420p")[:H] for f in dec.decode(p)]
    out += [f.to_ndarray(format="yuv420p")[:H] for f in dec.decode(None)]
    if len(out) != T:
        raise RuntimeError(f"{name}: {len(out)} of {T} frames decoded")
    return {"codec": name, "target_bps": float(bitrate) if bitrate else None,
            "options": {k: v for k, v in options.items() if k != "x265-params"},
            "bitrate_bps": 8 * nbytes * fps / T,
            "bytes": nbytes, "psnr_db": float(np.mean([psnr(o, s) for o, s in zip(out, frames)])),
            "ssim": float(np.mean([ssim(o, s) for o, s in zip(out, frames)]))}


def _crossing(points: list[dict], target_psnr: float) -> dict:
    """A codec's bitrate where its PSNR first reaches ``target_psnr``, interpolated in
    log-rate; ``bound`` is ``"="``, ``"<="`` (reached at its lowest rate) or ``">"`` (never)."""
    pts = sorted(points, key=lambda p: p["bitrate_bps"])
    r = np.array([p["bitrate_bps"] for p in pts])
    q = np.array([p["psnr_db"] for p in pts])
    above = np.flatnonzero(q >= target_psnr)
    if not len(above):
        return {"bitrate_bps": float(r[-1]), "bound": ">"}
    k = int(above[0])
    if k == 0:
        return {"bitrate_bps": float(r[0]), "bound": "<="}
    f = (target_psnr - q[k - 1]) / (q[k] - q[k - 1])
    return {"bitrate_bps": float(np.exp(np.log(r[k - 1]) + f * (np.log(r[k]) - np.log(r[k - 1])))),
            "bound": "="}


# ---------------------------------------------------------------------------------------------
# Curves


def _curve(points: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(codec MPJPE mm, log bitrate) sorted by MPJPE, rate made non-increasing in MPJPE."""
    pts = sorted(points, key=lambda p: p["mpjpe_codec_mm"])
    e = np.array([p["mpjpe_codec_mm"] for p in pts])
    lr = np.minimum.accumulate(np.log(np.array([p["bitrate_bps"] for p in pts])))
    keep = np.concatenate([[True], np.diff(e) > 1e-9])
    return e[keep], lr[keep]


def _rate_at(points: list[dict], mpjpe_mm: float) -> float | None:
    """Bitrate (bit/s) at a codec MPJPE, interpolated in log-rate; the cheapest measured point
    below it when the curve does not reach it; None when no point is that good."""
    if not points:
        return None
    e, lr = _curve(points)
    if e[0] > mpjpe_mm:
        return None
    if e[-1] < mpjpe_mm:
        return float(np.exp(lr[-1]))
    return float(np.exp(np.interp(mpjpe_mm, e, lr)))


def _mode_ratio(own: list[dict], mpeg4: list[dict]):
    """Max over codec MPJPE in :data:`MPJPE_RANGE_MM` (where both curves reach) of
    rate_own / rate_mpeg4, and the range covered; (None, None) without both curves."""
    if len(own) < 2 or len(mpeg4) < 2:
        return None, None
    e1, l1 = _curve(own)
    e2, l2 = _curve(mpeg4)
    lo = max(MPJPE_RANGE_MM[0], e1[0], e2[0])
    hi = min(MPJPE_RANGE_MM[1], e1[-1], e2[-1])
    if hi <= lo:
        return None, None
    grid = np.geomspace(lo, hi, 64)
    ratio = np.exp(np.interp(grid, e1, l1) - np.interp(grid, e2, l2))
    return float(ratio.max()), (float(lo), float(hi))


def _reference(own: list[dict]) -> dict | None:
    """The own mode's operating point: the coarsest quantiser with codec MPJPE <= 5 mm."""
    good = [p for p in own if p["mpjpe_codec_mm"] <= 5.0]
    if good:
        return max(good, key=lambda p: p["quant"])
    q2 = [p for p in own if p["quant"] == 2]
    return q2[0] if q2 else (own[0] if own else None)


def _plots(args, points: list[dict], video: list[dict], ref: dict | None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = getattr(args, "plot_dir", None)
    if out is None:
        js = getattr(args, "json", None)
        out = Path(js).parent if js else Path("bench-rd")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for mode, style, colour in (("bapcast", "o-", "C0"), ("mpeg4", "s--", "C1")):
        pts = sorted((p for p in points if p["mode"] == mode), key=lambda p: p["bitrate_bps"])
        if pts:
            ax.plot([p["image_bitrate_bps"] / 1e3 for p in pts], [p["psnr_db"] for p in pts],
                    style, color=colour, label=f"BAP {mode} render (+ background once)")
    for (name, *_), colour in zip(VIDEO_CODECS, ("C2", "C3", "C4")):
        pts = sorted((v for v in video if v["codec"] == name), key=lambda v: v["bitrate_bps"])
        if pts:
            ax.plot([v["bitrate_bps"] / 1e3 for v in pts], [v["psnr_db"] for v in pts], "^-",
                    color=colour, label=name)
    if ref is not None:
        ax.axhline(ref["psnr_db"], color="grey", lw=0.8, ls=":",
                   label=f"render PSNR (q={ref['quant']})")
    paths.append(_save_plot(plt, fig, ax, out / "rd_psnr.png", "bitrate (kbit/s)",
                            "PSNR, centre view, grey (dB)",
                            "rate-distortion: BAP render vs video codecs"))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for mode, style, colour in (("bapcast", "-", "C0"), ("bapcast-1s", ":", "C2"),
                                ("bapcast-dct", "-.", "C3"), ("mpeg4", "--", "C1"),
                                ("mpeg4-ref", ":", "C5")):
        pts = sorted((p for p in points if p["mode"] == mode),
                     key=lambda p: p["payload_bitrate_bps"])
        if pts:
            r = [p["payload_bitrate_bps"] / 1e3 for p in pts]
            ax.plot(r, [p["mpjpe_codec_mm"] for p in pts], "o" + style, color=colour,
                    label=f"{mode} codec (vs the fit)")
            ax.plot(r, [p["mpjpe_system_mm"] for p in pts], "x" + style, color=colour,
                    alpha=0.6, label=f"{mode} system (vs the truth)")
    ax.set_yscale("log")
    paths.append(_save_plot(plt, fig, ax, out / "rd_mpjpe.png",
                            "bitrate (kbit/s: the BAP packets Zenoh delivered; the BDP goes once)",
                            "MPJPE (mm)", "rate-distortion: joint positions"))
    return paths


def _save_plot(plt, fig, ax, path: Path, xlabel: str, ylabel: str, title: str) -> Path:
    """Log bitrate axis, labels, grid and legend; write ``path`` (120 dpi) and close."""
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

