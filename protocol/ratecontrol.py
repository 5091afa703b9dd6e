"""Rate control: choose the quantiser of each intra period for a bit rate or a codec error.

The encoder changes its quantiser only at intra frames (a new quantiser forces one), so the
controller decides once per intra period: :meth:`RateController.next_quant` is called when an
intra frame is due, with the quantiser in use, and returns the next one. The encoder reports
every packet it sends with :meth:`RateController.record` (bits, frames carried).

- **Bit rate** (``target_kbps``): the rate over the last ``window_s`` seconds of frames
  (everything sent: headers, payload, checksums) is held near the target. Model: the bit rate
  falls by about one bit per BAP and frame when the step doubles, so the relative rate
  changes more slowly than the step; the controller moves the step (``SCALE[quant]``) by the
  ratio of measured to target rate raised to ``gain`` (2 by default), and at most
  ``max_change`` quantiser levels per decision, with a 5 % dead band.
- **Codec error** (``target_error_mm``): the largest quantiser whose modelled MPJPE stays at or
  below the target. Model: with uniform rounding the joint error grows in proportion to the
  step, ``error = mm_per_scale * SCALE[quant]``; ``mm_per_scale`` is 0.365 for the ``bapcast``
  lever steps, 0.41 for the standard's steps and 0.355 for ``bapcast-dct`` (lever steps, one
  block a second, the encoder's rate-distortion choice of coefficients; measured on the CMU
  walks 07_01, 02_01 and 08_01 retargeted onto the H-Anim body, quantisers 4-12: 0.30-0.42,
  mean 0.354; 0.315 with the dead zone alone). A caller that measures the real
  error (forward kinematics of original and decoded BAPs) passes it to
  :meth:`RateController.record_error`, and the model's factor follows it (running mean over
  the window).

Both targets may be given: the result is the coarser of the two choices,
``max(quant for the rate, quant for the error)``, so the error target is met while the rate
allows it and the rate wins when both cannot hold (the link is the harder limit).
"""

from __future__ import annotations

import math
from collections import deque

from protocol.mpeg4 import SCALE

MM_PER_SCALE = {"lever": 0.365, "standard": 0.41, "dct": 0.355}
"""Modelled codec MPJPE (mm) per unit of ``SCALE[quant]``, by step table."""


class RateController:
    """Choose the quantiser per intra period for a target bit rate and/or codec error.

    Parameters
    ----------
    target_kbps : float, optional
        Bit rate to hold over the window, kbit/s (> 0).
    target_error_mm : float, optional
        Codec MPJPE not to exceed, mm (> 0).
    fps : float
        Frame rate the encoder runs at (> 0).
    window_s : float
        Sliding window of the rate measure, seconds (> 0; default 1).
    steps : {"lever", "standard", "dct"}
        The encoder's step table, or ``"dct"`` for mode ``bapcast-dct`` (selects the error
        model).
    min_quant, max_quant : int
        Bounds of the chosen quantiser (1..31).
    gain : float
        Exponent of the rate correction (> 0).
    max_change : int
        Largest change of the quantiser per decision (>= 1).
    """

    def __init__(self, *, target_kbps: float | None = None, target_error_mm: float | None = None,
                 fps: float = 25.0, window_s: float = 1.0, steps: str = "lever",
                 min_quant: int = 1, max_quant: int = 31, gain: float = 2.0,
                 max_change: int = 4) -> None:
        if target_kbps is None and target_error_mm is None:
            raise ValueError("give target_kbps or target_error_mm (or both)")
        for name, v in (("target_kbps", target_kbps), ("target_error_mm", target_error_mm)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name, v in (("fps", fps), ("window_s", window_s), ("gain", gain)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if steps not in MM_PER_SCALE:
            raise ValueError(f"steps must be one of {tuple(MM_PER_SCALE)}, got {steps!r}")
        if not (isinstance(min_quant, int) and isinstance(max_quant, int)
                and 1 <= min_quant <= max_quant <= 31):
            raise ValueError(f"need 1 <= min_quant <= max_quant <= 31, got {min_quant}, "
                             f"{max_quant}")
        if not isinstance(max_change, int) or max_change < 1:
            raise ValueError(f"max_change must be an int >= 1, got {max_change!r}")
        self.target_kbps = None if target_kbps is None else float(target_kbps)
        self.target_error_mm = None if target_error_mm is None else float(target_error_mm)
        self.fps = float(fps)
        self.window_s = float(window_s)
        self.min_quant, self.max_quant = min_quant, max_quant
        self.gain = float(gain)
        self.max_change = max_change
        self.mm_per_scale = MM_PER_SCALE[steps]
        self._window_frames = max(1, round(self.window_s * self.fps))
        self._packets: deque[tuple[int, int]] = deque()
        self._frames = 0
        self._bits = 0
        self._errors: deque[float] = deque(maxlen=self._window_frames)
        self.decisions: list[int] = []

    # -- measures ---------------------------------------------------------------------------

    def record(self, bits: int, frames: int = 1) -> None:
        """One packet sent: its size in bits and the frames it carries."""
        self._packets.append((int(bits), int(frames)))
        self._bits += int(bits)
        self._frames += int(frames)
        while self._packets and self._frames - self._packets[0][1] >= self._window_frames:
            b, f = self._packets.popleft()
            self._bits -= b
            self._frames -= f

    def record_error(self, error_mm: float, quant: int) -> None:
        """A measured codec error (mm) of a frame coded at ``quant``: corrects the model."""
        if quant >= 1 and math.isfinite(error_mm) and error_mm >= 0:
            self._errors.append(error_mm / SCALE[quant])

    @property
    def rate_kbps(self) -> float | None:
        """Bit rate over the window, kbit/s (None before the first packet)."""
        if not self._frames:
            return None
        return self._bits / (self._frames / self.fps) / 1000.0

    def model_error_mm(self, quant: int) -> float:
        """Modelled codec MPJPE at ``quant``."""
        k = sum(self._errors) / len(self._errors) if self._errors else self.mm_per_scale
        return k * SCALE[quant]

    # -- decision ---------------------------------------------------------------------------

    def _nearest(self, scale: float) -> int:
        best = min(range(self.min_quant, self.max_quant + 1),
                   key=lambda q: abs(math.log(SCALE[q]) - math.log(scale)))
        return best

    def quant_for_error(self) -> int:
        """The largest quantiser whose modelled error meets ``target_error_mm``."""
        ok = [q for q in range(self.min_quant, self.max_quant + 1)
              if self.model_error_mm(q) <= self.target_error_mm]
        return max(ok) if ok else self.min_quant

    def next_quant(self, current: int) -> int:
        """The quantiser for the next intra period, given the one in use."""
        current = min(max(int(current), self.min_quant), self.max_quant)
        candidates = []
        if self.target_error_mm is not None:
            candidates.append(self.quant_for_error())
        if self.target_kbps is not None:
            rate = self.rate_kbps
            q = current
            if rate is not None and abs(rate / self.target_kbps - 1) > 0.05:
                scale = SCALE[current] * (rate / self.target_kbps) ** self.gain
                q = self._nearest(scale)
                q = min(max(q, current - self.max_change), current + self.max_change)
            candidates.append(q)
        q = min(max(max(candidates), self.min_quant), self.max_quant)
        self.decisions.append(q)
        return q


def from_targets(rate_kbps: float | None, target_error_mm: float | None, fps: float,
                 steps: str = "lever") -> RateController | None:
    """A controller for the given targets, or None when neither is set (fixed quantiser)."""
    if rate_kbps is None and target_error_mm is None:
        return None
    return RateController(target_kbps=rate_kbps, target_error_mm=target_error_mm, fps=fps,
                          steps=steps)
