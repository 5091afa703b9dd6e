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
