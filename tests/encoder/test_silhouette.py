"""Known answers for the silhouette refinement of held limbs (encoder/silhouette.py)."""

from __future__ import annotations

import numpy as np
import pytest

from encoder.fit import FIT_BAPS, Body, PoseFitter
from encoder.silhouette import HeldLimbRefiner, foreground, signed_distance
from shared.skeleton import JOINT_INDEX, baps_to_pose_batch, forward_kinematics

LEFT_ARM = ("l_upper_arm", "l_forearm", "l_hand")
LEFT_LEG = ("l_thigh", "l_shank", "l_foot")


def test_foreground_finds_a_disc_and_drops_specks():
    rng = np.random.default_rng(0)
    plate = rng.normal(120.0, 2.0, (120, 160)).clip(0, 255).astype(np.uint8)
    image = plate.copy()
    yy, xx = np.mgrid[:120, :160]
    disc = (xx - 80) ** 2 + (yy - 60) ** 2 <= 25 ** 2
    image[disc] = 60
    image[5, 5] = 250  # a speck: far smaller than a blob
    fg = foreground(image, plate).astype(bool)
    assert (fg & disc).sum() / (fg | disc).sum() > 0.97
    assert not fg[5, 5]


def test_signed_distance_of_a_square():
    mask = np.zeros((50, 50), np.uint8)
    mask[10:31, 10:31] = 1  # 21 px square
    sdf = signed_distance(mask)
    assert sdf[20, 20] == pytest.approx(11.0, abs=0.5)  # 11 px to the nearest pixel outside
    assert sdf[20, 40] == pytest.approx(-10.0, abs=0.5)  # 10 px to the nearest inside
    assert sdf[0, 0] < 0 < sdf[12, 12]
    assert np.all(signed_distance(np.zeros((4, 4))) < 0)


def _truth_fitter(seq, f: int):
    """A fitter whose body is the studio's truth (centres, every point's true offset)."""
    rots, trans = baps_to_pose_batch(seq.bap_values[f:f + 1])
    pos, glob = forward_kinematics(rots, trans, seq.centres)
    pj = np.array([JOINT_INDEX[j] for j in seq.point_joints])
    off = np.einsum("kba,kb->ka", glob[0, pj], seq.points[f] - pos[0, pj])
    body = Body(seq.centres, pj, off, 1.0, None, np.ones(len(pj), bool))
    fitter = PoseFitter(body, fps=seq.fps, gait_half_period=None)
    fitter.reset(seq.bap_values[f - 1, np.array(FIT_BAPS) - 1])
    return fitter


def _joint_error_mm(seq, f: int, params: np.ndarray, joints) -> float:
    from encoder.fit import params_to_values

    rots, trans = baps_to_pose_batch(params_to_values(params)[None])
    pos, _ = forward_kinematics(rots, trans, seq.centres)
    j = [JOINT_INDEX[n] for n in joints]
    return 1000 * float(np.linalg.norm(pos[0, j] - seq.joint_positions[f, j], axis=-1).mean())


def _held(seq, f: int, parts, bap_id: int, turn: float):
    """A truth fitter of frame f with the points of ``parts`` hidden, its result turned by
    ``turn`` rad at BAP ``bap_id`` (and amended so): (fitter, fitted, turned)."""
    fitter = _truth_fitter(seq, f)
    points = seq.points[f].copy()
    points[np.isin(np.asarray(seq.point_parts), parts)] = np.nan
    fitted = fitter.fit(points)
    turned = fitted.copy()
    turned[FIT_BAPS.index(bap_id)] += turn
    fitter.amend(turned)
    return fitter, fitted, turned


@pytest.mark.parametrize(("f", "turn"), [(8, -0.4), (12, 0.4)])
def test_a_held_leg_turned_away_is_pulled_back_into_its_outline(studio16, f, turn):
    """The left leg's points hidden from the fit, which holds the leg, then turned 0.4 rad at
    the hip: in the images the leg's outline is foreground the rest of the (true) body does
    not explain, and the refinement brings knee and ankle most of the way back (frame 8:
    322 -> 48 mm; frame 12: 246 -> 44; the fit itself 74 and 20)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, f, LEFT_LEG, 4, turn)  # BAP 4: l_hip_flexion
    dofs, joints = fitter.held_limbs()
    assert {"l_hip", "l_knee"} <= joints
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    out = refiner.refine(fitter, turned, seq.images[f])
    before = _joint_error_mm(seq, f, turned, ("l_knee", "l_ankle"))
    after = _joint_error_mm(seq, f, out, ("l_knee", "l_ankle"))
    assert before > 200
    assert after < 0.3 * before, (before, after)
    assert refiner.frames_moved == 1
    # Only held limb rotations moved, and the fitter goes on from the refined pose.
    assert set(np.flatnonzero(out != turned)) <= set(dofs)
    assert np.array_equal(fitter._prev, out)


def test_a_held_arm_inside_the_body_outline_is_left_alone(studio16):
    """The gait's left arm hangs behind the torso in every view: turned 0.5 rad at the
    shoulder it still projects inside what the placed body covers, no foreground is left
    unexplained near it, and the refinement leaves the pose as it is (a limb the cameras do
    not show apart from the body is not guessed at)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, 8, LEFT_ARM, 32, 0.5)  # BAP 32: l_shoulder_flexion
    assert {"l_shoulder", "l_elbow"} <= fitter.held_limbs()[1]
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    assert np.array_equal(refiner.refine(fitter, turned, seq.images[8]), turned)
    assert refiner.frames_moved == 0


def test_nothing_held_nothing_moved(studio16):
    seq = studio16
    f = 8
    fitter = _truth_fitter(seq, f)
    fitted = fitter.fit(seq.points[f])
    assert fitter.held_limbs()[0].size == 0
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    assert np.array_equal(refiner.refine(fitter, fitted, seq.images[f]), fitted)
    assert refiner.frames_moved == 0


def test_refiner_checks_its_plates(studio16):
    with pytest.raises(ValueError, match="one plate per camera"):
        HeldLimbRefiner(studio16.rig, studio16.background[:2])


def test_amend_replaces_the_last_result(studio16):
    seq = studio16
    fitter = _truth_fitter(seq, 8)
    with pytest.raises(ValueError):
        fitter.amend(np.zeros(3))
    fitted = fitter.fit(seq.points[8])
    fitter.amend(fitted + 0.01)
    assert np.allclose(fitter._prev, fitted + 0.01)
