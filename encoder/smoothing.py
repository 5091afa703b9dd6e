"""Fixed-lag smoothing of the fitted BAP values before they are coded.

The per-frame fit is causal: it sees frame i and the frames before it. Its BAPs carry the
tracker's frame-to-frame jitter (on the studio's walks the second difference of most fitted
BAPs is as large as their first difference: noise, not motion), which costs the coder bits and
carries no information. :class:`FixedLagSmoother` holds each frame back ``lag`` frames and
emits it as a weighted mean over the frames up to ``lag`` either side of it (a Gaussian of
``sigma`` frames, truncated there): a zero-phase low-pass filter of the motion at ``lag``
frames of latency. Where the window is cut short (the first and last frames of a run) the
value is that of a line fitted to the frames there by the same weights, so a steady motion
is kept exactly (a one-sided mean would lead or lag it).

Measured on ten studio sequences (07_01, 02_01, 08_01 with two texture seeds, gait seeds 0-3;
50 frames through the whole encoder path), ``lag=2, sigma=0.8`` lowered the fit's MPJPE
against the truth on all ten, by 0.1-0.9 mm (mean 52.1 -> 51.8 mm), and the own mode's bitrate
at 5 mm codec MPJPE on 07_01 by about a sixth (1 s packets: 3.18 -> 2.6 kbit/s). Wider
kernels (sigma 1.3) smooth real motion away: 02_01 went 26.7 -> 27.5 mm.

Rotations are averaged as differences from the emitted frame's value wrapped into
(-pi, pi], so a root turn crossing +-pi is not averaged through zero. A BAP is smoothed over
the frames whose mask carries it; the emitted mask is the frame's own. Frames are runs of
consecutive indices: an index that does not follow the last (a loop restart, a dropped frame)
first emits what is held, smoothed over the frames of its own run, and starts a new run.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from protocol.bap_table import BAPS, NUM_BAPS, ROTATION_UNIT

__all__ = ["SMOOTH_LAG", "SMOOTH_SIGMA", "FixedLagSmoother"]

SMOOTH_LAG = 2
"""Frames each frame is held back (and the reach of the kernel either side): 80 ms at 25 fps."""
SMOOTH_SIGMA = 0.8
"""Standard deviation (frames) of the Gaussian kernel (0.6-1.0 measured alike; see the module)."""

_HALF_TURN = np.pi / ROTATION_UNIT  # pi in BAP units
_ROTATION = np.array([b.kind == "rotation" for b in BAPS])

Frame = tuple[int, np.ndarray, np.ndarray]


class FixedLagSmoother:
    """Frames ``(index, values (296,), mask (296,) bool)`` in, the same frames out ``lag``
    frames later, smoothed over up to ``lag`` frames either side. ``lag=0`` passes frames
    through unchanged."""

    def __init__(self, lag: int = SMOOTH_LAG, sigma: float = SMOOTH_SIGMA) -> None:
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag must be an int >= 0, got {lag!r}")
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be a positive number, got {sigma!r}")
        self.lag = int(lag)
        self.sigma = float(sigma)
        d = np.arange(-self.lag, self.lag + 1)
        self._kernel = np.exp(-0.5 * (d / self.sigma) ** 2)
        # The run's recent frames: up to `lag` already emitted (their values still count for
        # their successors) and the ones not yet emitted.
        self._frames: deque[Frame] = deque()
        self._pending = 0  # frames at the end of _frames not yet emitted

    def push(self, index: int, values: np.ndarray, mask: np.ndarray) -> list[Frame]:
        """Take frame ``index``; returns the frames now due (a run's frame ``lag`` back, and
        the rest of the previous run where ``index`` does not follow the last frame)."""
        values = np.asarray(values, dtype=float)
        mask = np.asarray(mask, dtype=bool)
        if values.shape != (NUM_BAPS,) or mask.shape != (NUM_BAPS,):
            raise ValueError(f"values and mask must have shape ({NUM_BAPS},), got "
                             f"{values.shape} and {mask.shape}")
        if self.lag == 0:
            return [(index, values, mask)]
        out = []
        if self._frames and index != self._frames[-1][0] + 1:
            out = self.flush()
        self._frames.append((int(index), values, mask))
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
        index, centre, mask = self._frames[at]
        lo, hi = max(0, at - self.lag), min(n, at + self.lag + 1)
        window = [self._frames[k] for k in range(lo, hi)]
        vals = np.stack([v for _, v, _ in window])
        carried = np.stack([m for _, _, m in window]) & mask
        diff = vals - centre
        diff[:, _ROTATION] = (diff[:, _ROTATION] + _HALF_TURN) % (2 * _HALF_TURN) - _HALF_TURN
        # A line fitted by weighted least squares to the run's frames around it, read at the
        # frame: the kernel's mean where the window is whole (its odd moment vanishes), and
        # no lead or lag from a one-sided window at the ends of a run.
        d = np.arange(lo - at, hi - at, dtype=float)[:, None]
        w = self._kernel[lo - at + self.lag:hi - at + self.lag, None] * carried
        s0, s1, s2 = w.sum(axis=0), (w * d).sum(axis=0), (w * d * d).sum(axis=0)
        t0, t1 = (w * diff).sum(axis=0), (w * d * diff).sum(axis=0)
        det = s0 * s2 - s1 * s1
        line = det > 1e-9 * np.maximum(s0 * s2, 1e-300)
        with np.errstate(invalid="ignore", divide="ignore"):
            shift = np.where(line, (s2 * t0 - s1 * t1) / det, t0 / s0)
        smoothed = centre + np.where(s0 > 0, shift, 0.0)
        smoothed = np.where(mask, smoothed, centre)
        # Frames further back than `lag` before the next one to emit are no longer needed.
        while len(self._frames) - self._pending > self.lag:
            self._frames.popleft()
        return index, smoothed, mask
