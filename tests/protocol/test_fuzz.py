"""A short seeded fuzz of the decoder, all three modes (the full one: ``bapcast bench fuzz``)."""

from __future__ import annotations

import numpy as np

from benchmarks.fuzz import MUTATIONS, fuzz, mutate, real_streams
from protocol.bap_table import NUM_BAPS


def small_streams():
    rng = np.random.default_rng(3)
    t = np.arange(30)[:, None] / 25
    values = 30000 * np.sin(2 * np.pi * rng.uniform(0.2, 2, NUM_BAPS) * t
                            + rng.uniform(0, 6, NUM_BAPS))
    mask = np.zeros(NUM_BAPS, dtype=bool)
    mask[[0, 3, 4, 9, 10, 31, 32, 37, 38, 180, 181, 182, 183, 184, 185]] = True
    return real_streams(values, mask)


def test_mutations_are_seeded_and_cover_every_kind():
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    packet, other = b"\xb1\x09\x00\x00\x00\x00\x02" + bytes(range(20)), b"\xb1" + bytes(30)
    a = [mutate(rng_a, packet, other) for _ in range(400)]
    assert a == [mutate(rng_b, packet, other) for _ in range(400)]
    assert {k.split("+")[0] for k, _ in a} == set(MUTATIONS)
    assert any(k.endswith("+crc") for k, _ in a)


def test_fuzz_raises_only_bitstream_errors():
    streams = small_streams()
    assert {len(v) > 0 for v in streams.values()} == {True}
    r = fuzz(streams, 4000, seed=11)
    assert r["exceptions"] == 0, r["examples"]
    assert r["trials"] == 4000
    assert r["raised"] > 1000 and r["decoded"] > 200  # both paths were exercised
    assert r["by_kind"]["flip"]["raised"] > 0 and r["by_kind"]["random_payload"]["decoded"] >= 0
    assert r["max_decode_ms"] < 1000
