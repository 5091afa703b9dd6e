"""Train the ``bapcast-dct`` coder's starting context probabilities
(``protocol/data/dct_contexts.txt``, :func:`protocol.codec.trained_contexts`).

The training motion is CMU motion capture from ``../shared/data/mocap`` that ``bench rd``
does not use (its default clip is 07_01): the walks 02_01 and 08_01 and the runs 02_03 and
09_01, retargeted onto the H-Anim skeleton at 25 fps (as ``bapcast encode --bvh`` sends them),
limited to the BAPs the encoder's fit determines, cut into the 25-frame blocks of the default
intra period and coded at quantisers 4..15 (the range bench rd's 2..20 mm codec MPJPE spans).
Each block is coded from fresh contexts, as an intra packet starts; every context's bins are
counted over all blocks and its probability of a one is ``(ones + 1/2) / (bins + 1)`` in the
coder's 1/65536 units (clamped to its limits). Contexts no block used are written ``-`` (they
start at 1/2).

Run ``python -m benchmarks.train_contexts`` (``--out PATH`` to write elsewhere); it prints the
bins counted and, as a check on a clip it did not train on, the bits of 07_01's mocap blocks
with the table against flat contexts.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.common import data_dir

TRAIN_CLIPS = ("02_01", "02_03", "08_01", "09_01")
CHECK_CLIP = "07_01"
QUANTS = (4, 6, 8, 10, 12, 15)
BLOCK = 25
FPS = 25.0


def clip_values(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A clip's BAP values (T, 296) at :data:`FPS` and the mask the fit determines of them."""
    from encoder.fit import fit_mask
    from encoder.service import MocapPipeline

    m = MocapPipeline(str(path), FPS)
    mask = m.mask & fit_mask()
    return m.values * mask, mask


def block_bins(block: np.ndarray, ids: np.ndarray, quant: int, ctx) -> tuple[list, list]:
    """The contexts and bins a ``bapcast-dct`` intra block (n, m) codes, starting at ``ctx``
    (the encoder's own choice of coefficients, ``codec._dct_bins``)."""
    from protocol import codec

    steps = codec.quantiser_steps(quant, lever=True)[ids].astype(float)
    return codec._dct_bins(block, np.zeros(len(ids)), steps, ctx.copy())[1]


def blocks(values: np.ndarray, mask: np.ndarray):
    ids = np.flatnonzero(mask)
    for s in range(0, len(values) - BLOCK + 1, BLOCK):
        yield values[s:s + BLOCK][:, ids], ids


def train(paths) -> tuple[np.ndarray, np.ndarray]:
    """Ones and bins (per context) over every block of ``paths`` at :data:`QUANTS`."""
    from protocol import codec

    ones = np.zeros(codec._NUM_CTX)
    total = np.zeros(codec._NUM_CTX)
    for path in paths:
        values, mask = clip_values(path)
        for block, ids in blocks(values, mask):
            for quant in QUANTS:
                ctxs, bits = block_bins(block, ids, quant, codec._Contexts(codec._NUM_CTX))
                c = np.asarray(ctxs)
                b = np.asarray(bits)
                coded = c >= 0
                np.add.at(total, c[coded], 1)
                np.add.at(ones, c[coded], b[coded])
    return ones, total


def coded_bits(ctxs, bits, ctx) -> float:
    """Ideal code length (bits) of the bins under the adaptive contexts ``ctx`` (updated)."""
    from protocol import codec

    out = 0.0
    for k, b in zip(ctxs, bits, strict=True):
        out += codec._bin_bits(ctx.p, k, b)
        if k >= 0:
            ctx.update(k, b)
    return float(out)


def main(argv=None) -> int:
    from protocol import codec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(codec.__file__).parent / "data" / codec.CONTEXTS_FILE
    ap.add_argument("--out", type=Path, default=default)
    data = data_dir()
    ap.add_argument("--mocap", type=Path, default=None if data is None else data / "mocap",
                    help="the CMU clips (default ../shared/data/mocap)")
    args = ap.parse_args(argv)
    if args.mocap is None:
        raise SystemExit("no ../shared/data beside the checkout: give --mocap")
    paths = [args.mocap / f"{c}.bvh" for c in TRAIN_CLIPS]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise SystemExit(f"training clips missing: {', '.join(missing)}")
    ones, total = train(paths)
    p = np.clip(np.rint((ones + 0.5) / (total + 1.0) * codec._ONE), codec._P_MIN, codec._P_MAX)
    head = (f"# bapcast-dct starting context probabilities (P(1) in 1/{codec._ONE}), one "
            "line per context; '-' untrained.")
    source = (f"# Written by python -m benchmarks.train_contexts from {', '.join(TRAIN_CLIPS)} "
              f"(CMU), quantisers {QUANTS}, {BLOCK}-frame blocks; {int(total.sum())} bins.")
    lines = [head, source]
    lines += [str(int(v)) if n else "-" for v, n in zip(p, total)]
    args.out.write_text("\n".join(lines) + "\n", encoding="ascii")
    print(f"{int(total.sum())} bins in {int((total > 0).sum())} of {codec._NUM_CTX} contexts "
          f"-> {args.out}")
    check = args.mocap / f"{CHECK_CLIP}.bvh"
    if check.exists():
        codec._trained_table.cache_clear()
        values, mask = clip_values(check)
        for quant in (6, 8, 10):
            flat = trained = 0.0
            for block, ids in blocks(values, mask):
                c, b = block_bins(block, ids, quant, codec._Contexts(codec._NUM_CTX))
                flat += coded_bits(c, b, codec._Contexts(codec._NUM_CTX))
                c, b = block_bins(block, ids, quant, codec.trained_contexts())
                trained += coded_bits(c, b, codec.trained_contexts())
            print(f"{CHECK_CLIP} (not trained on), quant {quant}: {flat:.0f} bits flat, "
                  f"{trained:.0f} trained ({100 * (trained / flat - 1):+.1f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
