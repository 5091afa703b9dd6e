"""The ``bapcast-dct`` payload: a packet's frames coded as one block by a DCT along time.

A packet of ``n`` frames (a block) carries, for each masked BAP, the orthonormal DCT-II of its
``n`` values along time, quantised and arithmetic-coded. Where the predictive ``bapcast`` mode
codes every frame's residual (some 2.5 bits per BAP and frame at 5 mm codec MPJPE on the
studio's walks), a block lets the coder spend its bits where the motion's energy is: a walk's
joint angles over one second are a handful of low-frequency coefficients, and the rest round
to zero and cost a fraction of a bit each.

Block
-----
For BAP ``i`` with step ``s_i`` (the ``bapcast`` lever steps at the packet's quantiser) and
prediction ``p_i``, the block's values ``v_i[t]`` (t = 0..n-1) become
``y_i[t] = (v_i[t] - p_i) / s_i`` and ``c_i = B y_i`` with ``B`` the orthonormal DCT-II matrix
of size ``n`` (``B[k, t] = sqrt((1 + (k > 0)) / n) cos(pi (2 t + 1) k / (2 n))``). The encoder
chooses each ``q`` among ``round(c)``, one step nearer zero and zero for the least squared
error plus :data:`protocol.codec.RDO_LAMBDA` (0.2 step^2) times its bits under the arithmetic
coder's adaptive probabilities (:func:`protocol.codec._rdo_quantise`; against the plain dead
zone below, 4-5 % fewer bits at 5 mm codec MPJPE on the studio's fitted 07_01 and 02_01, 6 %
on 07_01's mocap; lambda 0.1: 2-3 %, 0.3: 3-4 %); with ``RDO_LAMBDA = 0`` it quantises
``q = sign(c) floor(|c| + ROUNDING)`` (a dead zone: :data:`ROUNDING` < 0.5). Both
sides rebuild ``v_i[t] = rint(p_i + s_i (B^T q_i)[t])``, clamped to int32, in float64 with the
same matrix. Because ``B`` is orthonormal the squared error of the values is that of the
coefficients, so one step per BAP serves every frequency.

Prediction: an intra packet predicts 0 (its block is decodable alone: every packet is intra at
the default of one block per intra period); an inter packet predicts each BAP's last rebuilt
value of the packet before, so its first coefficient codes the change, not the level.

Entropy coding
--------------
Coefficients are coded BAP by BAP (id order), frequency by frequency, each binarised as in the
``bapcast`` mode (zero flag, sign, Elias-gamma exponent in unary, mantissa; see
:func:`protocol.codec._binarise`) with the same adaptive binary arithmetic coder. The context
class of coefficient ``k`` is the intra class for ``k = 0``, else the bit length of
``|q[k-1]| + |q[k-2]|`` (of ``2 |q[0]|`` at ``k = 1``), at most 9: a walk's spectrum falls
smoothly, so the last two coefficients tell the size of the next. Contexts restart at every
intra packet and run on through the inter packets after it; an intra packet whose quantiser
byte has bit 6 set (the encoder's default) starts them from the trained table
(:func:`protocol.codec.trained_contexts`), else at 1/2.
"""

from __future__ import annotations

from functools import cache

import numpy as np

ROUNDING = 0.4
"""Quantiser rounding offset: ``|c|`` rounds up only past a fraction of 0.6. On 07_01 through
the studio's encoder path the dead zone saves about 5 % at 5 mm codec MPJPE against plain
rounding (0.5); 0.3 and 0.2 save less."""
MAX_CLASS = 9
"""Largest context class of a coefficient after the first (bit length of the neighbours' sum)."""
MAX_COEFFICIENT = (1 << 33) - 1
"""Largest magnitude of a quantised coefficient (the binarisation covers ``< 2**34``)."""
_INT32_MAX = 2**31 - 1


@cache
def basis(n: int) -> np.ndarray:
    """The orthonormal DCT-II matrix of size ``n`` (read-only, float64)."""
    k = np.arange(n)[:, None]
    t = np.arange(n)[None, :]
    b = np.cos(np.pi * (2 * t + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
    b[0] /= np.sqrt(2.0)
    b.setflags(write=False)
    return b


def quantise(values: np.ndarray, pred: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Quantised coefficients (n, m) int64 of a block of values (n, m) (float, BAP units)."""
    c = basis(len(values)) @ ((np.asarray(values, float) - pred) / steps)
    q = np.sign(c) * np.floor(np.abs(c) + ROUNDING)
    return np.clip(q, -MAX_COEFFICIENT, MAX_COEFFICIENT).astype(np.int64)


def rebuild(q: np.ndarray, pred: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The values (n, m) int64 both sides rebuild from coefficients ``q`` (n, m)."""
    y = basis(len(q)).T @ q.astype(np.float64)
    v = np.rint(pred + y * steps)
    return np.clip(v, -_INT32_MAX, _INT32_MAX).astype(np.int64)


def classes(q: np.ndarray, intra_class: int) -> np.ndarray:
    """Context class (n, m) of every coefficient of ``q`` (n, m) (see the module)."""
    a = np.abs(q)
    prev1 = np.vstack([np.zeros((1, q.shape[1]), np.int64), a[:-1]])
    prev2 = np.vstack([np.zeros((1, q.shape[1]), np.int64), prev1[:-1]])
    if len(q) > 1:
        prev2[1] = a[0]
    s = prev1 + prev2
    cls = np.minimum(np.frexp(s.astype(np.float64))[1], MAX_CLASS).astype(np.int64)  # bit length
    cls[0] = intra_class
    return cls


def next_class(prev1: int, prev2: int) -> int:
    """:func:`classes` for one coefficient after the first, from the magnitudes of the two
    before it (at ``k = 1`` both are ``|q[0]|``)."""
    return min((prev1 + prev2).bit_length(), MAX_CLASS)
