"""What the codec tests share: the data folder, the frame period, a body's BAP mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.bap_table import BAPS, NUM_BAPS

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
FRAME_US = 40_000
#: Forty BAPs of the body's groups (spine, limbs, root).
BODY_IDS = np.array([b.id for b in BAPS if b.group in (1, 2, 3, 4, 5, 6, 7, 8, 9, 19)][:40])


def body_mask(ids=BODY_IDS) -> np.ndarray:
    """The mask (296,) bool of BAPs ``ids``."""
    mask = np.zeros(NUM_BAPS, dtype=bool)
    mask[np.asarray(ids) - 1] = True
    return mask


def refix_crc(data: bytes, context: tuple[int, int, int] | None = None) -> bytes:
    """``data`` with its last two bytes set to the CRC of the rest (a packet's checksum); for
    a short inter packet, continued over its ``context`` (stream id, flags, sequence number)
    where given (:func:`benchmarks.fuzz.fix_crc`)."""
    from benchmarks.fuzz import fix_crc

    return fix_crc(data, context)


def assert_only_bitstream_errors(packets: list[bytes], header_bytes: int) -> None:
    """Every prefix, every single-bit flip (with the checksum as sent and refixed) and random
    tails and bytes of the intra packet ``packets[0]``, the inter packet ``packets[1]`` and
    the first short inter packet (if any; each after the packets before it) either decode or
    raise ``BitstreamError``, nothing else; both outcomes occur."""
    from protocol.codec import BapDecoder, is_short_packet, parse_stream_headers
    from shared.errors import BitstreamError

    outcomes = {"raised": 0, "decoded": 0}
    targets = [0, 1] + [k for k, p in enumerate(packets) if is_short_packet(p)][:1]

    def attempt(data: bytes, prime: int) -> None:
        dec = BapDecoder()
        for before in packets[:prime]:
            dec.decode(before)
        try:
            frames = dec.decode(data)
        except BitstreamError:
            outcomes["raised"] += 1
        else:
            outcomes["decoded"] += 1
            assert all(f.values.shape == (NUM_BAPS,) for f in frames)

    for k in targets:
        p, prime = packets[k], k
        h = parse_stream_headers(packets[:k + 1])[-1]
        context = (*h.context, h.seq)
        for n in range(len(p)):
            attempt(p[:n], prime)
            attempt(refix_crc(p[:n] + b"\0\0", context) if n >= 1 else p[:n], prime)
        for bit in range(len(p) * 8):
            flipped = bytearray(p)
            flipped[bit // 8] ^= 0x80 >> (bit % 8)
            attempt(bytes(flipped), prime)  # the checksum catches every single flip
            attempt(refix_crc(bytes(flipped), context), prime)  # the parser itself must hold
    rng = np.random.default_rng(7)
    for _ in range(300):
        attempt(refix_crc(packets[0][:header_bytes] + rng.bytes(int(rng.integers(0, 60)))
                          + b"\0\0"), 1)
        attempt(rng.bytes(int(rng.integers(0, 80))), 1)
    assert outcomes["raised"] > 0 and outcomes["decoded"] > 0
