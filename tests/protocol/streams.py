"""What the codec tests share: the data folder, the frame period, a body's BAP mask."""

from __future__ import annotations

import binascii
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


def refix_crc(data: bytes) -> bytes:
    """``data`` with its last two bytes set to the CRC of the rest (a packet's checksum)."""
    return data[:-2] + binascii.crc_hqx(data[:-2], 0xFFFF).to_bytes(2, "big")


def assert_only_bitstream_errors(packets: list[bytes], header_bytes: int) -> None:
    """Every prefix, every single-bit flip (with the checksum as sent and refixed) and random
    tails and bytes of the intra packet ``packets[0]`` and the inter packet ``packets[1]``
    either decode or raise ``BitstreamError``, nothing else; both outcomes occur."""
    from protocol.codec import BapDecoder
    from shared.errors import BitstreamError

    outcomes = {"raised": 0, "decoded": 0}

    def attempt(data: bytes, prime: bool) -> None:
        dec = BapDecoder()
        if prime:
            dec.decode(packets[0])
        try:
            frames = dec.decode(data)
        except BitstreamError:
            outcomes["raised"] += 1
        else:
            outcomes["decoded"] += 1
            assert all(f.values.shape == (NUM_BAPS,) for f in frames)

    for k, p in enumerate(packets[:2]):
        prime = k == 1
        for n in range(len(p)):
            attempt(p[:n], prime)
            attempt(refix_crc(p[:n] + b"\0\0") if n >= 1 else p[:n], prime)
        for bit in range(len(p) * 8):
            flipped = bytearray(p)
            flipped[bit // 8] ^= 0x80 >> (bit % 8)
            attempt(bytes(flipped), prime)  # the checksum catches every single flip
            attempt(refix_crc(bytes(flipped)), prime)  # the parser itself must hold
    rng = np.random.default_rng(7)
    for _ in range(300):
        attempt(refix_crc(packets[0][:header_bytes] + rng.bytes(int(rng.integers(0, 60)))
                          + b"\0\0"), True)
        attempt(rng.bytes(int(rng.integers(0, 80))), True)
    assert outcomes["raised"] > 0 and outcomes["decoded"] > 0
