"""The ``bapcast`` command line: demo, encode, decode, router, synth, calibrate, pick, track, fit,
export, rig, bench.

The encoder and decoder packages are imported lazily inside their subcommands, so neither side
imports the other; this module is the only place that knows both.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared.config import build, load_toml
from shared.errors import BapcastError

log = logging.getLogger("bapcast")


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "bapcast")


class Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal, else sparse lines)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.tty = sys.stderr.isatty()
        self._last = -1

    def __call__(self, done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if self.tty:
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{self.label} [{bar:<25}] {done}/{total}")
            if done >= total:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif pct // 25 != self._last // 25 or done >= total:
            sys.stderr.write(f"{self.label}: {done}/{total}\n")
        self._last = pct


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _add_zenoh(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--stream", help="stream name (key bapcast/<stream>/...), default studio")
    p.add_argument("--connect-retries", type=int, metavar="N",
                   help="attempts to reach the endpoints at start, 2 s each (default 5)")


def _add_studio(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, help="studio sequence length in frames (default 60)")
    p.add_argument("--seed", type=int, help="studio seed (default 0)")
    p.add_argument("--bvh", help="drive the studio by this BVH clip instead of the gait")
    p.add_argument("--fps", type=float, help="frame rate (default 25)")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bapcast", description=(
        "Markerless trinocular motion capture sent as MPEG-4 BAPs over Zenoh, decoded to video."))
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    ap.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="run encoder and decoder as two processes on loopback",
                       description="Render the studio once (cached), start the encoder and the "
                                   "decoder as two processes talking over Zenoh on loopback, "
                                   "and print the URL of the decoded video. Ctrl-C stops both.")
    p.add_argument("--config", help="TOML file with [encoder] and [decoder] tables")
    p.add_argument("--http", help="decoder HTTP address HOST:PORT (default 127.0.0.1:8080)")
    p.add_argument("--zenoh-port", type=int, default=None,
                   help="loopback TCP port of the encoder's Zenoh endpoint (default: a free one)")
    p.add_argument("--quant", type=int, help="BAP quantiser 1..31 (default 2)")
    p.add_argument("--cache-dir", help=f"studio cache (default {default_cache_dir()})")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: never)")
    _add_studio(p)

    p = sub.add_parser("encode", help="capture, track, fit and publish BAP packets",
                       description="Run the encoder: capture (the studio by default, or three "
                                   "views with --views, --rig and --keypoints), track key points "
                                   "by LSM, fit the skeleton, publish BAP packets over Zenoh and "
                                   "answer BDP queries.")
    p.add_argument("--config", help="TOML file with an [encoder] table")
    _add_zenoh(p)
    p.add_argument("--quant", type=int, help="BAP quantiser 1..31 (default 2)")
    p.add_argument("--intra-period", type=int, help="frames between intra frames (default 25)")
    p.add_argument("--mode", choices=("bapcast", "bapcast-dct", "mpeg4"),
                   help="BAP coding: the project's own predictive mode (default), its block "
                        "mode (a DCT along time over each packet: fewer bits, a packet's "
                        "frames of latency) or the standard's predictive mode with its "
                        "arithmetic coder")
    p.add_argument("--frames-per-packet", type=int, metavar="N",
                   help="frames per packet 1..64 (default 1; bapcast-dct: the intra period): "
                        "less overhead, N-1 frames more latency")
    p.add_argument("--rate-kbps", type=float, metavar="KBPS",
                   help="rate control: hold this bitrate over a sliding 1 s window")
    p.add_argument("--target-error-mm", type=float, metavar="MM",
                   help="rate control: the coarsest quantiser whose modelled error stays "
                        "within this (mm)")
    p.add_argument("--smooth-lag", type=int, metavar="FRAMES",
                   help="smooth the fitted BAPs over this many frames either side, at as many "
                        "frames of latency (default 4; 0 sends the per-frame fit)")
    p.add_argument("--gait-prior", type=float, metavar="SECONDS", dest="gait_prior_s",
                   help="a limb no tracked point moves takes the other side's pose of this "
                        "long before: half a stride of a walk (default 0.52; 0 lets it relax "
                        "to the rest pose instead)")
    p.add_argument("--no-texture", action="store_false", dest="texture", default=None,
                   help="send the body without the subject's appearance (the BDP's texture, "
                        "taken from the cameras; about 9 KB once per stream): the decoder "
                        "draws its own cloth")
    p.add_argument("--refine-process", action="store_true", default=None,
                   help="refine each frame's limbs by the silhouettes on a second process "
                        "while the next frame is tracked: the same BAPs, one frame more "
                        "latency (for a host with a core to spare)")
    p.add_argument("--stream-id", type=int, metavar="ID",
                   help="stream id 0..255 in every packet (default: random per start, so "
                        "decoders recognise a restart)")
    p.add_argument("--views", nargs=3, metavar=("LEFT", "CENTRE", "RIGHT"),
                   help="three videos or image folders in rig order")
    p.add_argument("--rig", help="rig file of the three cameras (bapcast or Anipose TOML, "
                                 "OpenCV YAML/XML, Qualisys .qca.txt)")
    from encoder.track import add_background_arguments, add_camera_argument

    add_camera_argument(p)
    add_background_arguments(p)
    p.add_argument("--keypoints", help="key-point file (JSON) of the first centre-view frame "
                                       "(`bapcast pick` writes one; without it, found "
                                       "automatically)")
    p.add_argument("--auto-keypoints", action="store_const", const=True,
                   help="find key points automatically even when a file or the studio has them")
    p.add_argument("--no-loop", dest="loop", action="store_const", const=False,
                   help="stop at the end of the source instead of looping")
    p.add_argument("--window", type=int, help="frames of the body estimate (default 10)")
    p.add_argument("--cache-dir", help=f"studio cache (default {default_cache_dir()})")
    p.add_argument("--max-frames", type=int, help="stop after sending this many frames")
    p.add_argument("--mocap", metavar="BVH",
                   help="send this BVH clip's motion as BAPs directly (no cameras, no tracking)")
    _add_studio(p)

    p = sub.add_parser("decode", help="receive BAP packets, render the body, serve video over HTTP",
                       description="Run the decoder: subscribe to BAP packets, query the BDP, "
                                   "render the body off-screen and serve / (viewer), "
                                   "/video.mjpg, /frame.jpg and /stats.")
    p.add_argument("--config", help="TOML file with a [decoder] table")
    _add_zenoh(p)
    p.add_argument("--http", help="HTTP address HOST:PORT (default 127.0.0.1:8080)")
    p.add_argument("--jpeg-quality", type=int, help="JPEG quality 1..100 (default 85)")
    p.add_argument("--token", help="HTTP bearer token every route but /health requires "
                                   "(browsers: open /?token=TOKEN); default none")
    p.add_argument("--rig", help="rig file whose cameras are the views (default: the studio's)")
    p.add_argument("--view", help="first view: a rig camera name or 'orbit' (default: centre)")
    p.add_argument("--record-seconds", type=float,
                   help="seconds of video kept for /recording.mp4 (default 30)")
    p.add_argument("--max-clients", type=int, help="most MJPEG viewers at once (default 16)")
    p.add_argument("--conceal", choices=("extrapolate", "hold"),
                   help="pose shown while frames cannot be decoded (default extrapolate)")
    p.add_argument("--no-keyframe-requests", dest="keyframe_requests", action="store_const",
                   const=False, help="never ask the encoder for an intra frame after a loss")
    p.add_argument("--drop-rate", type=float, metavar="FRACTION",
                   help="testing: drop this fraction of the packets received (0..1)")
    p.add_argument("--drop-burst", type=int, metavar="N",
                   help="testing: packets dropped per loss event (default 1)")
    p.add_argument("--drop-seed", type=int, help="testing: seed of --drop-rate")

    p = sub.add_parser("router", help="run a Zenoh router for fan-out between hosts",
                       description="A Zenoh router (router mode, multicast scouting off) on "
                                   "explicit endpoints: encoders and decoders --connect to it. "
                                   "Ctrl-C or SIGTERM stops it.")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")

    p = sub.add_parser("synth", help="render a studio sequence to disk",
                       description="Render a studio sequence: one PNG folder per view, "
                                   "truth.npz/truth.json, rig.toml and keypoints.json.")
    p.add_argument("out", help="output folder")
    p.add_argument("--config", help="TOML file with a [studio] table")
    _add_studio(p)
    p.add_argument("--board", choices=("charuco", "chessboard"),
                   help="render a calibration board moving in front of the cameras instead of "
                        "the person (writes the true rig and a calibration.toml beside it)")
    p.add_argument("--poses", type=int, help="board poses (default 48)")
    p.add_argument("--distortion", metavar="K1,K2,P1,P2,K3",
                   help="lens distortion rendered into every camera (board only; write "
                        "--distortion=-0.2,0.05,0,0,0 when K1 is negative)")

    p = sub.add_parser("calibrate", help="calibrate the cameras from views of a board",
                       description="Zhang's method per camera, then one bundle adjustment of "
                                   "the rig. Writes the rig file and a JSON report.")
    from encoder.calibration import command as calibrate_command

    calibrate_command.add_arguments(p)

    p = sub.add_parser("pick", help="click the key points of a centre-view frame in a browser",
                       description="Serve one frame of the centre camera on a local page: click "
                                   "the key points, name each one's body part; Save writes the "
                                   "key-point file that `encode --keypoints` reads. Done or "
                                   "Ctrl-C stops.")
    from encoder import pick as pick_command

    pick_command.add_arguments(p)

    p = sub.add_parser("track", help="track key points in 3-D and write the trajectories",
                       description="Run the spatio-temporal LSM tracker (with the skeleton fit "
                                   "predicting lost points) over the studio or three views and "
                                   "write OUT.csv and OUT.npz: point, part, frame, xyz, status, "
                                   "per-view residuals and pixels.")
    p.add_argument("--config", help="TOML file with an [encoder] table")
    from encoder import track as track_command

    track_command.add_arguments(p)
    _add_studio(p)

    p = sub.add_parser("fit", help="fit the skeleton to 3-D key points: BAPs and the BDP",
                       description="Estimate the body (BDP) on the first frames of the "
                                   "trajectories `bapcast track` wrote, fit every frame, and "
                                   "write a fit NPZ (BAP values, mask, joint positions, BDP).")
    from encoder import fitting as fitting_command

    fitting_command.add_fit_arguments(p)

    p = sub.add_parser("export", help="export a fit to BVH, .bap, CSV or TRC",
                       description="Write a fit as BVH (H-Anim joint names; Blender imports "
                                   "it), an MPEG-4 .bap text file, or the 3-D points as CSV or "
                                   "TRC (OpenSim, Mokka).")
    fitting_command.add_export_arguments(p)

    p = sub.add_parser("rig", help="show or convert rig files (bapcast, Anipose, OpenCV, Qualisys)",
                       description="Read a rig file of any supported format and print it, or "
                                   "convert it (bapcast TOML and Anipose calibration.toml out).")
    p.add_argument("action", choices=("show", "convert"))
    p.add_argument("input", help="rig file: bapcast/Anipose .toml, OpenCV .yml/.xml, "
                                 "Qualisys .qca.txt")
    p.add_argument("output", nargs="?", help="file to write (convert)")
    p.add_argument("--from", dest="fmt_in", choices=("bapcast", "anipose", "opencv", "qualisys"),
                   help="input format (default: detected)")
    p.add_argument("--to", dest="fmt_out", choices=("bapcast", "anipose"), default="bapcast",
                   help="output format (default bapcast)")
    p.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto",
                   help="length unit of Anipose files (default: guessed on input, m on output)")

    p = sub.add_parser("bench", help="run a benchmark: a table, and JSON with --json",
                       description="Benchmarks with targets; speed is a ratio against a baseline "
                                   "run alongside, accuracy is against the studio's truth.")
    p.add_argument("name", nargs="?", help="benchmark (omit to list them)")
    p.add_argument("--json", help="write the result as JSON here")
    p.add_argument("--bvh", help="motion to drive the studio (default: the bench's own)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--quick", action="store_true", help="a smaller run (CI's smoke test)")
    p.add_argument("--minutes", type=float,
                   help="length of a soak (bench loss: default 10, --quick 0.5)")
    p.add_argument("--plot-dir",
                   help="bench rd: write its PNG plots here (default: beside --json, else "
                        "./bench-rd/)")
    p.add_argument("--set", choices=("ten", "tuned", "held-out", "fresh", "runs"),
                   help="bench sequences: which studio sequences (default ten; tuned: the 18 "
                        "changes were tuned on; held-out: 12 others; fresh: the tuned clips "
                        "at seeds 10 above; runs: the CMU runs)")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="bench sequences: sequences run at a time (default 1)")
    p.add_argument("--no-background", dest="use_background", action="store_const",
                   const=False, help="bench sequences: track without the studio's plates")
    return ap


def _encoder_settings(args, table):
    from encoder.service import EncoderSettings

    over = {k: getattr(args, k, None) for k in ("listen", "connect", "stream", "quant", "fps",
                                               "loop", "rig", "keypoints", "window", "frames",
                                               "seed", "bvh", "cache_dir", "max_frames",
                                               "auto_keypoints", "mocap")}
    over["intra_period"] = getattr(args, "intra_period", None)
    for k in ("mode", "frames_per_packet", "rate_kbps", "target_error_mm", "smooth_lag",
              "gait_prior_s", "texture", "refine_process"):
        over[k] = getattr(args, k, None)
    over["stream_id"] = getattr(args, "stream_id", None)
    over["connect_retries"] = getattr(args, "connect_retries", None)
    over["views"] = getattr(args, "views", None)
    over["cameras"] = getattr(args, "cameras", None)
    over["background"] = getattr(args, "background", None)
    over["use_background"] = getattr(args, "use_background", None)
    over["background_median"] = getattr(args, "background_median", None)
    s = build(EncoderSettings, table, over, source="[encoder]")
    if s.cache_dir is None:
        s.cache_dir = default_cache_dir()
    return s


def cmd_encode(args) -> int:
    from encoder.service import run_encoder

    s = _encoder_settings(args, load_toml(args.config).get("encoder", {}))
    if not s.listen and not s.connect:
        s.listen = ["tcp/127.0.0.1:7447"]
    stop = _stop_on_signals()
    summary = run_encoder(s, stop, progress=Progress("rendering studio"))
    log.info("encoder stopped: %d frames, BAP packets %.2f kbit/s, BDP %d bytes (%.2f kbit/s "
             "with it)", summary["frames"], summary["packet_kbit_per_s"], summary["bdp_bytes"],
             summary["kbit_per_s"])
    return 0


def cmd_decode(args) -> int:
    from decoder.service import DecoderSettings, run_decoder

    table = load_toml(args.config).get("decoder", {})
    over = {k: getattr(args, k, None) for k in ("listen", "connect", "stream", "http",
                                               "jpeg_quality", "conceal", "keyframe_requests",
                                               "drop_rate", "drop_burst", "drop_seed",
                                               "connect_retries",
                                               "token", "rig", "view", "record_seconds",
                                               "max_clients")}
    s = build(DecoderSettings, table, over, source="[decoder]")
    if not s.listen and not s.connect:
        s.connect = ["tcp/127.0.0.1:7447"]
    stop = _stop_on_signals()

    def ready(url: str) -> None:
        print(f"decoded video at {url}", flush=True)

    summary = run_decoder(s, stop, on_ready=ready)
    log.info("decoder stopped: %d frames rendered", summary["frames_rendered"])
    return 0


def cmd_router(args) -> int:
    from shared.transport import run_router

    listen = args.listen or ["tcp/0.0.0.0:7447"]
    stop = _stop_on_signals()

    def ready() -> None:
        print(f"zenoh router listening on {', '.join(listen)}", flush=True)

    run_router(listen, args.connect or [], stop, on_ready=ready)
    return 0


def cmd_synth(args) -> int:
    from encoder.studio import StudioConfig, render_sequence, save_sequence

    if args.board or args.poses is not None or args.distortion:
        return _synth_board(args)
    table = load_toml(args.config).get("studio", {})
    over = {k: getattr(args, k, None) for k in ("frames", "seed", "bvh", "fps")}
    cfg = build(StudioConfig, table, over, source="[studio]")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise BapcastError(f"{out}: output folder exists and is not empty")
    seq = render_sequence(cfg, Progress("rendering"))
    save_sequence(seq, out, progress=Progress("writing"))
    print(f"wrote {len(seq.images)} frames x {len(seq.rig)} views, truth and rig to {out}")
    return 0


def _synth_board(args) -> int:
    from encoder.calibration.board_studio import (
        BoardStudioConfig,
        render_board_sequence,
        save_board_sequence,
    )

    table = dict(load_toml(args.config).get("board_studio", {}))
    over = {"board": args.board, "poses": args.poses, "seed": args.seed}
    if args.distortion:
        try:
            d = tuple(float(v) for v in args.distortion.split(","))
        except ValueError:
            d = ()
        if len(d) != 5:
            raise BapcastError(f"--distortion: give five numbers K1,K2,P1,P2,K3, got "
                               f"{args.distortion!r}")
        over["distortion"] = d
    cfg = build(BoardStudioConfig, table, over, source="[board_studio]")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise BapcastError(f"{out}: output folder exists and is not empty")
    seq = render_board_sequence(cfg, Progress("rendering board"))
    save_board_sequence(seq, out, progress=Progress("writing"))
    print(f"wrote {len(seq.images)} board poses x {len(seq.rig)} views, the true rig "
          f"({out / 'rig_truth.toml'}) and {out / 'calibration.toml'}; calibrate with:\n"
          f"  bapcast calibrate --config {out / 'calibration.toml'}")
    return 0


def cmd_calibrate(args) -> int:
    from encoder.calibration import command

    return command.run(args, Progress)


def cmd_fit(args) -> int:
    from encoder import fitting

    return fitting.run_fit(args, Progress)


def cmd_export(args) -> int:
    from encoder import fitting

    return fitting.run_export(args)


def cmd_pick(args) -> int:
    from encoder import pick

    return pick.run(args)


def cmd_track(args) -> int:
    from encoder import track

    s = _encoder_settings(args, load_toml(args.config).get("encoder", {}))
    return track.run(args, Progress, s)


def cmd_rig(args) -> int:
    from shared.rigfiles import load_rig, read_cameras, save_rig

    if args.action == "show":
        cams = read_cameras(args.input, fmt=args.fmt_in, units=args.units)
        for cam in cams:
            K = cam.K
            c = cam.centre
            print(f"{cam.name}: {cam.size[0]}x{cam.size[1]} fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} "
                  f"cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} k {' '.join(f'{v:.4g}' for v in cam.dist)}"
                  f"  centre ({c[0]:+.4f}, {c[1]:+.4f}, {c[2]:+.4f}) m")
        return 0
    if not args.output:
        raise BapcastError("rig convert: give the output file")
    rig = load_rig(args.input, fmt=args.fmt_in, units=args.units)
    units = "m" if args.units == "auto" else args.units
    save_rig(rig, args.output, fmt=args.fmt_out, units=units)
    print(f"wrote {len(rig)} cameras to {args.output} ({args.fmt_out})")
    return 0


def cmd_bench(args) -> int:
    import importlib

    from benchmarks import BENCHES
    from benchmarks.common import write_json

    if not args.name:
        for name, mod in BENCHES.items():
            print(f"{name:<14} {importlib.import_module(mod).DESCRIPTION}")
        return 0
    if args.name not in BENCHES:
        raise BapcastError(f"unknown bench {args.name!r} (known: {', '.join(BENCHES)})")
    module = importlib.import_module(BENCHES[args.name])
    t0 = time.monotonic()
    report = module.run(args)
    doc = report.to_dict({"seed": args.seed, "quick": args.quick, "bvh": args.bvh},
                         time.monotonic() - t0)
    print(report.table())
    if args.json:
        write_json(doc, args.json)
        print(f"wrote {args.json}")
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cmd_demo(args) -> int:
    """Encoder and decoder as two OS processes over Zenoh on loopback."""
    import urllib.request

    from encoder.studio import StudioConfig, load_or_render

    config = load_toml(args.config)
    enc = _encoder_settings(args, config.get("encoder", {}))
    http = args.http or config.get("decoder", {}).get("http", "127.0.0.1:8080")
    from decoder.service import parse_http

    host, port = parse_http(http)
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            raise BapcastError(f"HTTP port {host}:{port} is in use; pick another with --http") from None
    # Render the studio here once, so the encoder starts from the cache.
    load_or_render(StudioConfig(frames=enc.frames, fps=enc.fps, seed=enc.seed, bvh=enc.bvh),
                   enc.cache_dir, Progress("rendering studio (once, then cached)"))
    zport = args.zenoh_port or _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    py = [sys.executable, "-m", "shared.cli"]
    enc_cmd = py + ["encode", "--listen", endpoint, "--cache-dir", enc.cache_dir,
                    "--quant", str(enc.quant), "--frames", str(enc.frames), "--seed",
                    str(enc.seed), "--fps", str(enc.fps)] + (["--bvh", enc.bvh] if enc.bvh else [])
    dec_cmd = py + ["-q", "decode", "--connect", endpoint, "--http", http]
    if args.config:
        enc_cmd += ["--config", args.config]
        dec_cmd += ["--config", args.config]
    stop = _stop_on_signals()
    procs = [subprocess.Popen(enc_cmd), subprocess.Popen(dec_cmd)]
    url = f"http://{host}:{port}/"
    print(f"bapcast demo: encoder pid {procs[0].pid}, decoder pid {procs[1].pid}, "
          f"Zenoh {endpoint}", flush=True)
    print(f"decoded video at {url}  (Ctrl-C stops both)", flush=True)
    deadline = time.monotonic() + args.seconds if args.seconds else None
    try:
        while not stop.is_set():
            if any(p.poll() is not None for p in procs):
                log.error("a child process exited (encoder %s, decoder %s)", procs[0].poll(),
                          procs[1].poll())
                break
            if deadline is not None and time.monotonic() > deadline:
                break
            stop.wait(5.0)
            try:
                with urllib.request.urlopen(url + "stats", timeout=2) as r:
                    st = json.loads(r.read())
                print(f"decoder: {st.get('frames_decoded', 0)} frames decoded, "
                      f"{st.get('bitrate_kbps', 0):.2f} kbit/s received, "
                      f"{st.get('fps', 0):.1f} frames/s, "
                      f"{st.get('packets_lost', 0)} lost, latency "
                      f"{st.get('latency_mean_ms') or 0:.0f} ms", flush=True)
            except (OSError, ValueError):
                pass
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    print("bapcast demo stopped", flush=True)
    return 0 if all(p.returncode in (0, -signal.SIGINT) for p in procs) else 1


COMMANDS = {"demo": cmd_demo, "encode": cmd_encode, "decode": cmd_decode, "router": cmd_router,
            "synth": cmd_synth,
            "calibrate": cmd_calibrate, "rig": cmd_rig, "bench": cmd_bench, "track": cmd_track,
            "pick": cmd_pick, "fit": cmd_fit, "export": cmd_export}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        stream=sys.stderr)
    try:
        return COMMANDS[args.command](args)
    except BapcastError as exc:
        print(f"bapcast {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
