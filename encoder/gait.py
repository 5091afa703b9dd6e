"""A procedural walking gait on the H-Anim skeleton, expressed as BAP values.

Joint angles follow the textbook shape of normal gait over one stride (hip flexion a near-sine
of ±20°, a knee with its loading bump and ~60° swing peak, ankle rocker, counter-swinging arms,
pelvis turning and the torso counter-turning), the right side half a stride behind the left.
The walker heads along +X at ``speed`` across the studio, centred on the origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.bap_table import BAP_BY_NAME, NUM_BAPS


@dataclass(frozen=True, slots=True)
class GaitParams:
    speed: float = 0.8  # m/s
    stride_time: float = 1.1  # s, one full gait cycle
    path_length: float = 2.0  # m, centred on x = 0
    arm_swing_deg: float = 18.0
    seed: int = 0  # varies the phase and small per-stride differences


def _bump(phi: np.ndarray, centre: float, width: float) -> np.ndarray:
    d = (phi - centre + 0.5) % 1.0 - 0.5
    return np.exp(-(d / width) ** 2)


def _set(values: np.ndarray, name: str, radians_or_metres: np.ndarray) -> None:
    values[:, BAP_BY_NAME[name].id - 1] = radians_or_metres


def walk(n_frames: int, fps: float, params: GaitParams = GaitParams()) -> np.ndarray:
    """BAP values (n_frames, 296) in SI units (radians, metres) of a walk along +X."""
    if n_frames <= 0:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    rng = np.random.default_rng(params.seed)
    phase0 = rng.uniform(0, 1)
    t = np.arange(n_frames) / fps
    values = np.zeros((n_frames, NUM_BAPS))
    deg = np.pi / 180
    for side, offset in (("l_", 0.0), ("r_", 0.5)):
        phi = (t / params.stride_time + phase0 + offset) % 1.0
        hip = 20 * np.cos(2 * np.pi * phi) + 5
        knee = 5 + 14 * _bump(phi, 0.12, 0.08) + 55 * _bump(phi, 0.72, 0.11)
        ankle = 8 * np.sin(2 * np.pi * (phi - 0.05)) - 6 * _bump(phi, 0.6, 0.06)
        _set(values, side + "hip_flexion", hip * deg)
        _set(values, side + "hip_abduct", (3 + 2 * np.cos(2 * np.pi * phi)) * deg)
        _set(values, side + "knee_flexion", knee * deg)
        _set(values, side + "ankle_flexion", ankle * deg)
        # Arms swing against the leg of the same side.
        _set(values, side + "shoulder_flexion",
             -params.arm_swing_deg * np.cos(2 * np.pi * phi) * deg)
        _set(values, side + "shoulder_abduct", 9 * deg * np.ones_like(phi))
        _set(values, side + "elbow_flexion", (22 - 10 * np.cos(2 * np.pi * phi)) * deg)
    phi_l = (t / params.stride_time + phase0) % 1.0
    # Root: heading +X, bobbing twice a stride, pelvis turning with the legs.
    _set(values, "HumanoidRoot_rt_body_turn", np.pi / 2 + 4 * deg * np.cos(2 * np.pi * phi_l))
    _set(values, "HumanoidRoot_rt_body_roll", 2 * deg * np.sin(2 * np.pi * phi_l))
    _set(values, "HumanoidRoot_rt_body_tilt", 3 * deg * np.ones_like(t))
    _set(values, "vl5torsion", -6 * deg * np.cos(2 * np.pi * phi_l))
    _set(values, "vl5tilt", 2 * deg * np.ones_like(t))
    _set(values, "vt1roll", -1.5 * deg * np.sin(2 * np.pi * phi_l))
    _set(values, "skullbase_torsion", 2 * deg * np.cos(2 * np.pi * phi_l))
    _set(values, "skullbase_tilt", -3 * deg * np.ones_like(t))
    x = -params.path_length / 2 + params.speed * t
    # World +X is the walker's lateral BAP axis only at zero turn; translation BAPs are world axes.
    _set(values, "HumanoidRoot_tr_lateral", x)
    _set(values, "HumanoidRoot_tr_vertical", -0.02 + 0.015 * np.cos(4 * np.pi * phi_l))
    _set(values, "HumanoidRoot_tr_frontal", np.zeros_like(t))
    return values
