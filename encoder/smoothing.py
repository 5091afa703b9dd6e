"""Fixed-lag smoothing of the fitted BAP values before they are coded.

The per-frame fit is causal: it sees frame i and the frames before it. Its BAPs carry the
tracker's frame-to-frame jitter (on the studio's walks the second difference of most fitted
BAPs is as large as their first difference: noise, not motion), which costs the coder bits and
carries no information. :class:`FixedLagSmoother` holds each frame back ``lag`` frames and
emits, for each BAP, the value at that frame of a parabola fitted by weighted least squares
to the frames up to ``lag`` either side (Gaussian weights of ``sigma`` frames, by default
half the lag): local
polynomial regression, a Savitzky-Golay filter with Gaussian weights. It is zero-phase, keeps
a steady acceleration exactly (a plain weighted mean flattens the peaks of a swing and the
turns of a foot), and at the ends of a run, where the window is one-sided, it neither leads
nor lags.

Measured on ten studio sequences (07_01, 02_01, 08_01 with two texture seeds, gait seeds 0-3;
50 frames through the whole encoder path), the defaults (``lag=3``, ``sigma=1.5``, degree 2)
lowered the fit's MPJPE against the truth on all ten (mean 52.1 -> 51.6 mm; 07_01 42.6 ->
42.0, 02_01 26.7 -> 26.5, 08_01 103.0 -> 101.8). In ``bapcast bench rd`` (07_01) the own
mode's bitrate at 5 mm codec MPJPE fell 3.20 -> 2.60 kbit/s with a packet a second (4.82 ->
4.23 with one a frame), the system MPJPE 43.0 -> 42.3 mm. A Gaussian mean (degree 0) of
``sigma=0.8`` over 2 frames did as well on tracked points and in bits, but blurs real motion
more: on clean points (the fitting bench's fit of every studio point) it took the MPJPE 0.90
-> 2.69 mm, the parabola 0.90 -> 1.85. Trained initial probabilities for the coder's contexts
(H.264's init tables) were the other way to save bits tried: even trained on the clip itself
they saved only 2-3 % of its bits. Later, on the 30 sequences of ``bapcast bench
sequences`` (fit MPJPE, tuned / held-out) and the rd bench (07_01's full body at 5 mm codec
MPJPE, the block mode): ``lag=3, sigma=1.5`` 20.30 / 22.17 mm and 2.06 kbit/s (a packet a
second 2.88, system MPJPE 17.56 mm); ``lag=4, sigma=2`` (the default now, 40 ms more latency)
20.30 / 22.13 mm, joint angles 9.94 / 9.69 -> 9.87 / 9.64 degrees, and 1.87 kbit/s (2.67;
17.38 mm); ``lag=6, sigma=3`` 1.71 kbit/s but 21.07 / 22.85 mm, every tuned sequence worse:
it flattens real motion.

Rotations are fitted as differences from the emitted frame's value wrapped into
(-pi, pi], so a root turn crossing +-pi is not averaged through zero. A BAP is smoothed over
the frames whose mask carries it; the emitted mask is the frame's own. Frames are runs of
consecutive indices: an index that does not follow the last (a loop restart, a dropped frame)
first emits what is held, smoothed over the frames of its own run, and starts a new run.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from protocol.bap_table import BAPS, NUM_BAPS, ROTATION_UNIT

__all__ = ["GUESSED_WEIGHT", "SMOOTH_LAG", "SMOOTH_ORDER", "FixedLagSmoother", "smooth_values"]

SMOOTH_LAG = 4
"""Frames each frame is held back (and the reach of the kernel either side): 160 ms at 25 fps.
The Gaussian weights' standard deviation is half of it (2 frames) unless given."""
SMOOTH_ORDER = 2
"""Degree of the local polynomial: 2 keeps accelerations (0 would be the kernel's mean)."""
GUESSED_WEIGHT = 0.1
"""Weight, against 1, of a frame's BAP that nothing in its images placed (a limb the fit holds
and whose outline no view shows apart from the body: :class:`encoder.silhouette.
HeldLimbRefiner`'s ``last_unseen``): the frames around it that saw the limb decide its value."""

_HALF_TURN = np.pi / ROTATION_UNIT  # pi in BAP units
_ROTATION = np.array([b.kind == "rotation" for b in BAPS])

Frame = tuple[int, np.ndarray, np.ndarray]
_Held = tuple[int, np.ndarray, np.ndarray, np.ndarray]  # a frame and its guessed BAPs


class FixedLagSmoother:
    """Frames ``(index, values (296,), mask (296,) bool)`` in, the same frames out ``lag``
    frames later, each the value at its own frame of a polynomial of degree ``order`` fitted
    to the frames up to ``lag`` either side by weighted least squares (Gaussian weights of
    ``sigma`` frames, half the lag where not given). ``lag=0`` passes frames through
    unchanged."""

    def __init__(self, lag: int = SMOOTH_LAG, sigma: float | None = None,
                 order: int = SMOOTH_ORDER) -> None:
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag must be an int >= 0, got {lag!r}")
        if sigma is None:
            sigma = max(lag, 1) / 2
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be a positive number, got {sigma!r}")
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
        self.lag = int(lag)
        self.sigma = float(sigma)
        self.order = order
        d = np.arange(-self.lag, self.lag + 1)
        self._kernel = np.exp(-0.5 * (d / self.sigma) ** 2)
        # The run's recent frames: up to `lag` already emitted (their values still count for
        # their successors) and the ones not yet emitted.
        self._frames: deque[_Held] = deque()
        self._pending = 0  # frames at the end of _frames not yet emitted

    def push(self, index: int, values: np.ndarray, mask: np.ndarray,
             guessed: np.ndarray | None = None) -> list[Frame]:
        """Take frame ``index``; returns the frames now due (a run's frame ``lag`` back, and
        the rest of the previous run where ``index`` does not follow the last frame).
        ``guessed`` (296,) bool marks the BAPs nothing in the frame's images placed: they
        weigh :data:`GUESSED_WEIGHT` in every fit they enter, their own frame's included."""
        values = np.asarray(values, dtype=float)
        mask = np.asarray(mask, dtype=bool)
        guessed = (np.zeros(NUM_BAPS, bool) if guessed is None
                   else np.asarray(guessed, dtype=bool))
        if values.shape != (NUM_BAPS,) or mask.shape != (NUM_BAPS,) \
                or guessed.shape != (NUM_BAPS,):
            raise ValueError(f"values, mask and guessed must have shape ({NUM_BAPS},), got "
                             f"{values.shape}, {mask.shape} and {guessed.shape}")
        if self.lag == 0:
            return [(index, values, mask)]
        out = []
        if self._frames and index != self._frames[-1][0] + 1:
            out = self.flush()
        self._frames.append((int(index), values, mask, guessed))
        self._pending += 1
        if self._pending > self.lag:
            out.append(self._emit())
        return out

    def flush(self) -> list[Frame]:
        """Every frame still held, smoothed over the frames of its run (the end of a stream
        or of a run); the smoother then starts afresh."""
        out = [self._emit() for _ in range(self._pending)]
        self._frames.clear()
        return out

    def _emit(self) -> Frame:
        """The oldest frame not yet emitted, smoothed over its neighbours in the run."""
        n = len(self._frames)
        at = n - self._pending  # its place in _frames
        self._pending -= 1
        index, centre, mask, _ = self._frames[at]
        lo, hi = max(0, at - self.lag), min(n, at + self.lag + 1)
        window = [self._frames[k] for k in range(lo, hi)]
        vals = np.stack([f[1] for f in window])
        carried = np.stack([f[2] for f in window]) & mask
        guessed = np.stack([f[3] for f in window])
        diff = vals - centre
        diff[:, _ROTATION] = (diff[:, _ROTATION] + _HALF_TURN) % (2 * _HALF_TURN) - _HALF_TURN
        # A parabola fitted by weighted least squares to the frames around it that carry the
        # BAP, read at the frame (a line or a mean where fewer frames carry it): a steady
        # acceleration is kept, and a one-sided window at the ends of a run neither leads nor
        # lags.
        d = np.arange(lo - at, hi - at, dtype=float)
        kern = self._kernel[lo - at + self.lag:hi - at + self.lag]
        shift = np.zeros(NUM_BAPS)
        bits = 1 << np.arange(len(window))[:, None]
        code = (carried * bits).sum(axis=0) + ((guessed & carried) * bits).sum(axis=0) \
            * (1 << len(window))
        for pattern in np.unique(code[mask]):
            cols = np.flatnonzero(mask & (code == pattern))
            rows = np.flatnonzero(carried[:, cols[0]])  # the frame itself always among them
            weight = kern[rows] * np.where(guessed[rows, cols[0]], GUESSED_WEIGHT, 1.0)
            root = np.sqrt(weight)[:, None]
            A = np.vander(d[rows], min(self.order, rows.size - 1) + 1, increasing=True)
            coef = np.linalg.lstsq(A * root, diff[np.ix_(rows, cols)] * root, rcond=None)[0]
            shift[cols] = coef[0]
        smoothed = centre + shift  # BAPs outside the mask keep their value (shift 0)
        # Frames further back than `lag` before the next one to emit are no longer needed.
        while len(self._frames) - self._pending > self.lag:
            self._frames.popleft()
        return index, smoothed, mask


def smooth_values(values: np.ndarray, mask: np.ndarray, lag: int = SMOOTH_LAG,
                  sigma: float | None = None, order: int = SMOOTH_ORDER) -> np.ndarray:
    """A whole run of frames (T, 296) at once, as :class:`FixedLagSmoother` emits them;
    ``mask`` (296,) or (T, 296) the BAPs each frame carries."""
    values = np.asarray(values, dtype=float)
    masks = np.broadcast_to(np.asarray(mask, dtype=bool), values.shape)
    sm = FixedLagSmoother(lag, sigma, order)
    out = []
    for k in range(len(values)):
        out += sm.push(k, values[k], masks[k])
    out += sm.flush()
    return np.stack([v for _, v, _ in out]) if out else values.copy()
