"""Fuzzing the BAP decoder: mutated real packets and random bytes, all three coding modes.

Real packets come from a motion clip (``--bvh``, default CMU 07_01 retargeted onto the H-Anim
body; the procedural smooth motion where the clip is missing), coded in ``mpeg4`` mode, in
``bapcast`` mode (one and five frames per packet) and in ``bapcast-dct`` mode (blocks of five
frames, an intra and an inter block per intra period, and of ten) at quantisers 2 and 12, intra
period 10.
Each trial decodes one packet with a decoder of its mode that is synchronised (it decodes the
intra packet before the trial's packet whenever an error lost it its state), so inter packets
reach the payload decoders; the packet is, by a seeded draw:

- a real packet mutated: 1-8 bit flips, truncation, insertion or deletion of 1-4 bytes, a
  splice of two real packets, or a run of random bytes written over it; half of the mutated
  packets get their checksum fixed up so the parsers behind it are reached;
- random bytes (0-200), or a real header with a random payload and a valid checksum.

Targets (issue 7): no exception other than ``BitstreamError`` (``exceptions``), no hang (the
longest single decode in CPU time of the decoding thread, ``max_decode_ms`` <= 200, so that
a loaded machine's scheduling pauses do not count; the wall time is reported beside it: a
packet's code is bounded by
``protocol.codec.MAX_PACKET_BINS``, about 60 ms of pure-Python decoding on one core, and the
rest is room for a loaded machine), memory flat (RSS growth after the first tenth of the
trials, ``rss_growth_mb`` <= 20). 1,000,000 trials (``--quick``: 20,000), split evenly
between the modes.
"""

from __future__ import annotations

import binascii
import logging
import time
import traceback
from pathlib import Path

import numpy as np

from benchmarks.common import BenchReport, data_dir

DESCRIPTION = "decoder fuzzing: 1e6 mutated/random packets, only BitstreamError, no hang, flat RSS"

log = logging.getLogger(__name__)

TRIALS = 1_000_000
QUICK_TRIALS = 20_000
MUTATIONS = ("flip", "truncate", "insert", "delete", "splice", "overwrite", "random",
             "random_payload")


def _rss_mb() -> float:
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        import os

        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _motion(bvh: str | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """BAP values (T, 296) and mask of a clip, or smooth random motion."""
    from protocol.bap_table import NUM_BAPS

    path = bvh
    if path is None:
        d = data_dir()
        if d is not None and (d / "mocap" / "07_01.bvh").exists():
            path = str(d / "mocap" / "07_01.bvh")
    if path is not None:
        from shared.bvh import read_bvh, retarget_to_hanim
        from shared.skeleton import pose_to_baps

        m = retarget_to_hanim(read_bvh(path), fps=25)
        out = [pose_to_baps(r, t) for r, t in zip(m.local_rotations, m.root_translation)]
        return np.array([v for v, _ in out]), out[0][1]
    rng = np.random.default_rng(seed)
    t = np.arange(60)[:, None] / 25
    values = 40000 * np.sin(2 * np.pi * rng.uniform(0.2, 2, NUM_BAPS) * t
                            + rng.uniform(0, 6, NUM_BAPS))
    mask = np.zeros(NUM_BAPS, bool)
    mask[:50] = True
    return values, mask


def real_streams(values: np.ndarray, mask: np.ndarray
                 ) -> dict[str, list[tuple[bytes, bytes, tuple[int, int, int]]]]:
    """Per mode, triples (intra packet before, packet, its context): what a decoder sees in
    order; the context is (stream id, the stream's flags byte, sequence number), what a short
    inter packet's checksum covers beside its bytes."""
    from protocol.codec import BapEncoder

    streams: dict[str, list[tuple[bytes, bytes, tuple[int, int, int]]]] = {
        "mpeg4": [], "bapcast": [],
                                                     "bapcast-dct": []}
    for mode, fpp in (("mpeg4", 1), ("bapcast", 1), ("bapcast", 5), ("bapcast-dct", 5),
                      ("bapcast-dct", 10)):
        for quant in (2, 12):
            enc = BapEncoder(mode=mode, quant=quant, intra_period=10, frames_per_packet=fpp)
            packets = []
            for i, v in enumerate(values):
                packets += enc.encode_values(v, mask, i * 40000)
            packets += enc.flush()
            intra = None
            for p in packets:
                if p.is_keyframe:
                    intra = p.data
                context = (enc.stream_id, enc._stream_flags(), p.seq)
                streams[mode].append((intra if not p.is_keyframe else b"", p.data, context))
    return streams


def fix_crc(data: bytes, context: tuple[int, int, int] | None = None) -> bytes:
    """``data`` with its checksum made to hold: over the bytes, and for a short inter packet
    also over its ``context`` (stream id, flags, sequence number) where given."""
    from protocol.codec import MAGIC_SHORT, _short_crc

    if len(data) < 3:
        return data
    crc = binascii.crc_hqx(data[:-2], 0xFFFF)
    if context is not None and data[0] == MAGIC_SHORT:
        stream_id, flags, seq = context
        crc = _short_crc(crc, stream_id, flags, seq >> 8)
    return data[:-2] + crc.to_bytes(2, "big")


def mutate(rng: np.random.Generator, packet: bytes, other: bytes,
           context: tuple[int, int, int] | None = None) -> tuple[str, bytes]:
    """One seeded mutation of ``packet`` (``other``: a second real packet, for splices;
    ``context``: the packet's, for the checksum of a short inter packet)."""
    kind = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    data = bytearray(packet)
    if kind == "flip":
        for _ in range(int(rng.integers(1, 9))):
            bit = int(rng.integers(len(data) * 8))
            data[bit // 8] ^= 0x80 >> (bit % 8)
    elif kind == "truncate":
        data = data[:int(rng.integers(len(data)))]
    elif kind == "insert":
        at = int(rng.integers(len(data) + 1))
        data[at:at] = rng.bytes(int(rng.integers(1, 5)))
    elif kind == "delete":
        at = int(rng.integers(len(data)))
        del data[at:at + int(rng.integers(1, 5))]
    elif kind == "splice":
        data = data[:int(rng.integers(len(data) + 1))] + other[int(rng.integers(len(other) + 1)):]
    elif kind == "overwrite":
        at = int(rng.integers(len(data)))
        n = int(rng.integers(1, 9))
        data[at:at + n] = rng.bytes(n)
    elif kind == "random":
        return kind, rng.bytes(int(rng.integers(0, 201)))
    else:  # random_payload
        return kind, fix_crc(bytes(data[:8]) + rng.bytes(int(rng.integers(0, 120))) + b"\0\0",
                              context)
    if rng.random() < 0.5:
        kind += "+crc"
        data = bytearray(fix_crc(bytes(data), context))
    return kind, bytes(data)


def fuzz(streams: dict[str, list[tuple[bytes, bytes, tuple[int, int, int]]]], trials: int,
         seed: int) -> dict:
    """Decode ``trials`` mutated packets, split evenly between the modes; the tallies."""
    from protocol.codec import BapDecoder
    from shared.errors import BitstreamError

    rng = np.random.default_rng(seed)
    out = {"trials": 0, "raised": 0, "decoded": 0, "frames": 0, "exceptions": 0,
           "max_decode_ms": 0.0, "max_decode_wall_ms": 0.0, "slowest": "", "examples": [], "by_kind": {}}
    decoders = {mode: BapDecoder() for mode in streams}
    modes = list(streams)
    warm = max(1, trials // 10)
    rss0 = None
    for k in range(trials):
        if k == warm:
            rss0 = _rss_mb()
        mode = modes[k % len(modes)]
        pairs = streams[mode]
        before, packet, context = pairs[int(rng.integers(len(pairs)))]
        other = pairs[int(rng.integers(len(pairs)))][1]
        kind, data = mutate(rng, packet, other, context)
        dec = decoders[mode]
        if before and not dec.synchronised:
            dec.decode(before)  # synchronised again (on the intra packet before this one)
        # Harness: every trial is "the next packet", whatever its seq (the packet before it
        # was the last seen, for a short packet's sequence number).
        dec._last_seq = (context[2] - 1) & 0xFFFF
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            frames = dec.decode(data)
        except BitstreamError:
            out["raised"] += 1
            tally = "raised"
        except Exception as exc:  # noqa: BLE001 - counting what must not happen
            out["exceptions"] += 1
            tally = "exception"
            if len(out["examples"]) < 5:
                out["examples"].append(f"{mode} {kind}: {type(exc).__name__}: {exc} "
                                       f"({data.hex()[:80]}) "
                                       + traceback.format_exc(limit=-1).strip().splitlines()[-2])
            decoders[mode] = BapDecoder()
        else:
            out["decoded"] += 1
            out["frames"] += len(frames)
            tally = "decoded"
        cpu = (time.thread_time() - c0) * 1000
        wall = (time.perf_counter() - t0) * 1000
        if cpu > out["max_decode_ms"]:
            out["max_decode_ms"] = cpu
            out["slowest"] = f"{mode} {kind} {len(data)} bytes"
        out["max_decode_wall_ms"] = max(out["max_decode_wall_ms"], wall)
        by = out["by_kind"].setdefault(kind.split("+")[0], {"raised": 0, "decoded": 0,
                                                            "exception": 0})
        by[tally] += 1
        out["trials"] += 1
    out["rss_growth_mb"] = _rss_mb() - rss0 if rss0 is not None else 0.0
    return out


def run(args) -> BenchReport:
    rep = BenchReport("fuzz")
    trials = QUICK_TRIALS if args.quick else TRIALS
    values, mask = _motion(args.bvh, args.seed)
    streams = real_streams(values, mask)
    t0 = time.monotonic()
    r = fuzz(streams, trials, args.seed)
    seconds = time.monotonic() - t0
    rep.target("exceptions", r["exceptions"], "", "<= 0")
    rep.target("max_decode_ms", r["max_decode_ms"], "ms", "<= 200")
    rep.target("rss_growth_mb", r["rss_growth_mb"], "MB", "<= 20")
    rep.measure("max_decode_wall_ms", r["max_decode_wall_ms"], "ms")
    rep.measure("trials", r["trials"], "packets")
    rep.measure("raised_bitstream_error", r["raised"], "packets")
    rep.measure("decoded", r["decoded"], "packets")
    rep.measure("frames_decoded", r["frames"], "frames")
    rep.measure("decodes_per_second", r["trials"] / seconds if seconds else None, "1/s")
    rep.measure("real_packets", sum(len(v) for v in streams.values()), "packets")
    rep.extra["by_kind"] = r["by_kind"]
    rep.notes += r["examples"]
    rep.notes.append(f"slowest decode (CPU time): {r['slowest']}; wall time includes the "
                     "scheduler's pauses on a shared machine")
    if args.quick:
        rep.notes.append(f"--quick: {QUICK_TRIALS} trials; the full run does {TRIALS}")
    return rep
