"""Known answers for the silhouette refinement of held limbs (encoder/silhouette.py)."""

from __future__ import annotations

import numpy as np
import pytest

from encoder.fit import FIT_BAPS, Body, PoseFitter, offsets_in_poses, params_to_values
from encoder.silhouette import (
    LATERAL_WEIGHT,
    HeldLimbRefiner,
    _to_segments,
    _view_residuals,
    foreground,
    signed_distance,
)
from protocol.bap_table import BAPS
from shared.camera import Camera
from shared.skeleton import JOINT_INDEX, baps_to_pose_batch, forward_kinematics

LEFT_ARM = ("l_upper_arm", "l_forearm", "l_hand")
LEFT_LEG = ("l_thigh", "l_shank", "l_foot")
RIGHT_ARM = ("r_upper_arm", "r_forearm", "r_hand")
FIT_BAP_JOINT = [BAPS[i - 1].joint for i in FIT_BAPS]  # each pose parameter's joint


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
    # A crop, with the whole image's threshold taken before (as the refiner does once a frame).
    from encoder.tracker import foreground_threshold

    box = (40, 20, 120, 100)
    crop = foreground(image, plate, box=box)
    assert np.array_equal(crop, fg[20:100, 40:120])
    assert np.array_equal(foreground(image, plate, box=box,
                                     least=foreground_threshold(image, plate, 3.0)), crop)


def test_the_refiner_takes_each_views_threshold_once_a_frame(studio16, monkeypatch):
    """Every limb's pass of a frame crops the same views: their thresholds are taken once,
    again for the next frame's images, even in the same (reused) array."""
    from encoder import silhouette

    calls = []
    real = silhouette.foreground_threshold
    monkeypatch.setattr(silhouette, "foreground_threshold",
                        lambda *a: calls.append(1) or real(*a))
    ref = HeldLimbRefiner(studio16.rig, studio16.background)
    images = studio16.images[3].copy()
    first = [ref._threshold(images, v) for v in (0, 1, 2, 0, 1)]
    assert len(calls) == 3 and first[:2] == first[3:]
    images[:] = studio16.images[9]  # the buffer reused for another frame
    ref._thresholds = None  # as HeldLimbRefiner.run starts each frame
    again = [ref._threshold(images, v) for v in (0, 1, 2)]
    assert len(calls) == 6
    assert again == [real(studio16.images[9, v], studio16.background[v], 3.0) for v in range(3)]


def test_signed_distance_of_a_square():
    mask = np.zeros((50, 50), np.uint8)
    mask[10:31, 10:31] = 1  # 21 px square
    sdf = signed_distance(mask)
    assert sdf[20, 20] == pytest.approx(11.0, abs=0.5)  # 11 px to the nearest pixel outside
    assert sdf[20, 40] == pytest.approx(-10.0, abs=0.5)  # 10 px to the nearest inside
    assert sdf[0, 0] < 0 < sdf[12, 12]
    assert np.all(signed_distance(np.zeros((4, 4))) < 0)


def test_pixels_against_capsules_worked_by_hand():
    # Two capsules: (0, 0)-(10, 0) of radius 1 and (20, 0)-(20, 10) of radius 2.
    A = np.array([[0.0, 0.0], [20.0, 0.0]])
    B = np.array([[10.0, 0.0], [20.0, 10.0]])
    R = np.array([1.0, 2.0])
    P = np.array([[5.0, 3.0],     # above the first's middle: 3 - 1
                  [-3.0, 4.0],    # beyond its start: a 3-4-5 triangle, 5 - 1
                  [23.0, 8.0],    # beside the second, near its end: 3 - 2
                  [5.0, 0.5]])    # inside the first
    assert _to_segments(P, A, B, R) == pytest.approx([2.0, 4.0, 1.0, -0.5])


def _camera():
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    a = 0.2  # turned about y, so that depth and image axes mix
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return Camera("c", K, np.zeros(5), R, np.array([0.1, -0.05, 3.0]), (320, 240))


def test_view_residuals_worked_by_hand_and_their_derivatives():
    """One view's two residuals: a bone sample outside the silhouette costs its distance in
    metres at its depth, a remainder pixel its distance outside the limb's nearest capsule;
    their derivatives by the parameters (through the points') against central differences."""
    cam = _camera()
    yy, xx = np.mgrid[:240, :320].astype(np.float32)
    sdf = 15.0 - np.hypot(xx - 160, yy - 120)  # a disc of 15 px about the image centre
    # By hand, on a camera looking straight on: a sample 25 px right of the centre at 3 m
    # depth lies 10 px outside, 10 * 3 / 500 = 0.06 m; a pixel 9 px from a capsule of
    # radius 4 between two points 2 m deep is 5 px outside it.
    straight = Camera("s", np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]]),
                      np.zeros(5), np.eye(3), np.zeros(3), (320, 240))
    X = np.array([[25 * 3 / 500, 0.0, 3.0], [0.0, -0.1, 2.0], [0.0, 0.1, 2.0]])
    r, _ = _view_residuals(straight, sdf, np.zeros(2), np.array([[169.0, 120.0]]),
                           np.array([4.0]), X, np.zeros((3, 3, 1)), 1, 2.0)
    assert r == pytest.approx([0.06, 10.0])
    # Derivatives: points moved by parameters, off-axis and turned.
    rng = np.random.default_rng(3)
    n = 4
    X0 = np.array([[0.2, 0.1, 0.0], [0.0, -0.2, 0.0], [0.05, 0.2, 0.1], [0.05, 0.2, 0.1],
                   [0.3, 0.3, 0.0]])
    M = rng.normal(0, 0.05, (5, 3, n))  # d points / d parameters
    near = np.array([[150.0, 60.0], [230.0, 200.0], [120.0, 150.0], [260.0, 120.0]])
    r_px = np.array([6.0, 4.0])
    z0 = rng.normal(0, 0.5, n)

    def residuals(z):
        return _view_residuals(cam, sdf, np.zeros(2), near, r_px, X0 + M @ z, M, 1, 0.3)

    r, dr = residuals(z0)
    assert np.all(r > 0)  # every term active
    num = np.stack([(residuals(z0 + e)[0] - residuals(z0 - e)[0]) / 2e-6
                    for e in 1e-6 * np.eye(n)], axis=1)
    assert dr == pytest.approx(num, rel=1e-3, abs=1e-6)


def _truth_fitter(seq, f: int, known=None):
    """A fitter whose body is the studio's truth (centres, every point's true offset; only
    the points ``known`` (K,) bool where given)."""
    rots, trans = baps_to_pose_batch(seq.bap_values[f:f + 1])
    pos, glob = forward_kinematics(rots, trans, seq.centres)
    pj = np.array([JOINT_INDEX[j] for j in seq.point_joints])
    off = np.einsum("kba,kb->ka", glob[0, pj], seq.points[f] - pos[0, pj])
    body = Body(seq.centres, pj, off, 1.0, None,
                np.ones(len(pj), bool) if known is None else known)
    fitter = PoseFitter(body, fps=seq.fps, gait_half_period=None)
    fitter.reset(seq.bap_values[f - 1, np.array(FIT_BAPS) - 1])
    return fitter


def _joint_error_mm(seq, f: int, params: np.ndarray, joints) -> float:
    rots, trans = baps_to_pose_batch(params_to_values(params)[None])
    pos, _ = forward_kinematics(rots, trans, seq.centres)
    j = [JOINT_INDEX[n] for n in joints]
    return 1000 * float(np.linalg.norm(pos[0, j] - seq.joint_positions[f, j], axis=-1).mean())


def _held(seq, f: int, parts, bap_id: int, turn: float):
    """A truth fitter of frame f with the points of ``parts`` hidden, its result turned by
    ``turn`` rad at BAP ``bap_id``: (fitter, fitted, turned)."""
    fitter = _truth_fitter(seq, f)
    points = seq.points[f].copy()
    points[np.isin(np.asarray(seq.point_parts), parts)] = np.nan
    fitted = fitter.fit(points)
    turned = fitted.copy()
    turned[FIT_BAPS.index(bap_id)] += turn
    return fitter, fitted, turned


@pytest.mark.parametrize(("f", "turn"), [(8, -0.25), (12, 0.4)])
def test_a_held_leg_turned_away_is_pulled_back_into_its_outline(studio16, f, turn):
    """The left leg's points hidden from the fit, which holds the leg, then turned at the hip:
    in the images the leg's outline is foreground the rest of the (true) body does not
    explain, and the refinement brings knee and ankle back over it (frame 8, 0.25 rad: 230 ->
    12 mm; frame 12, 0.4 rad: 246 -> 13; frame 8, 0.4 rad: 322 -> 15; the fit itself 74 and
    20)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, f, LEFT_LEG, 4, turn)  # BAP 4: l_hip_flexion
    dofs, joints = fitter.held_limbs()
    assert {"l_hip", "l_knee"} <= joints
    refiner = HeldLimbRefiner(seq.rig, seq.background, point_weight=None)  # held limbs only
    out = refiner.refine(fitter, turned, seq.images[f])
    before = _joint_error_mm(seq, f, turned, ("l_knee", "l_ankle"))
    after = _joint_error_mm(seq, f, out, ("l_knee", "l_ankle"))
    assert before > 200
    assert after < 0.3 * before, (before, after)
    assert refiner.frames_moved == 1
    leg = [d for d in dofs if FIT_BAP_JOINT[d] in ("l_hip", "l_knee", "l_ankle")]
    assert leg and not set(leg) & set(refiner.last_unseen)  # the images placed it
    # Only held limb rotations moved; the fitter goes on from its own fit.
    assert set(np.flatnonzero(out != turned)) <= set(dofs)
    assert np.array_equal(fitter._prev, _fitted)


@pytest.mark.parametrize("turn", [-0.25, 0.4])
def test_a_held_near_arm_turned_away_is_brought_back(studio16, turn):
    """The right (near) arm's points hidden from the fit, which holds it, then turned at the
    shoulder: its capsules are moved back over the arm the cameras see beside the body (elbow
    and wrist 147 -> 22 mm at -0.25 rad, 126 -> 26 at 0.4, frame 8; the fit itself 43)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, 8, RIGHT_ARM, 33, turn)  # BAP 33: r_shoulder_flexion
    assert {"r_shoulder", "r_elbow"} <= fitter.held_limbs()[1]
    out = HeldLimbRefiner(seq.rig, seq.background).refine(fitter, turned, seq.images[8])
    before = _joint_error_mm(seq, 8, turned, ("r_elbow", "r_wrist"))
    after = _joint_error_mm(seq, 8, out, ("r_elbow", "r_wrist"))
    assert before > 100
    assert after < 0.3 * before, (before, after)


def test_a_held_arm_keeps_its_place_along_the_body_left_right_axis(studio16):
    """The right arm hidden and turned at the shoulder, as above: the refinement brings it
    back (elbow and wrist moved 86 and 189 mm) while holding its ends at their place along
    the body's left-right axis, which a row of cameras seeing the walker from the side hardly
    tells (moved 1 and 2 mm; 9 and 16 mm without the hold)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, 8, RIGHT_ARM, 33, -0.25)

    def ends(params):
        rots, trans = baps_to_pose_batch(params_to_values(params)[None])
        pos, glob = forward_kinematics(rots, trans, seq.centres)
        return pos[0, [JOINT_INDEX["r_elbow"], JOINT_INDEX["r_wrist"]]], glob[0, 0][:, 0]

    start, lateral = ends(turned)
    moves = {}
    for weight in (0.0, LATERAL_WEIGHT):
        out = HeldLimbRefiner(seq.rig, seq.background, lateral_weight=weight).refine(
            fitter, turned, seq.images[8])
        moved = ends(out)[0] - start
        assert np.all(np.linalg.norm(moved, axis=1) > 0.05)
        moves[weight] = np.abs(moved @ lateral)
    assert np.all(moves[LATERAL_WEIGHT] < 0.003), moves
    assert np.all(moves[LATERAL_WEIGHT] < moves[0.0]), moves


def test_a_held_arm_inside_the_body_outline_is_left_alone(studio16):
    """The gait's left arm hangs behind the torso in every view: turned 0.5 rad at the
    shoulder it still projects inside what the placed body covers, no foreground is left
    unexplained near it, and the refinement leaves the pose as it is (a limb the cameras do
    not show apart from the body is not guessed at)."""
    seq = studio16
    fitter, _fitted, turned = _held(seq, 8, LEFT_ARM, 32, 0.5)  # BAP 32: l_shoulder_flexion
    assert {"l_shoulder", "l_elbow"} <= fitter.held_limbs()[1]
    refiner = HeldLimbRefiner(seq.rig, seq.background, point_weight=None)  # held limbs only
    assert np.array_equal(refiner.refine(fitter, turned, seq.images[8]), turned)
    assert refiner.frames_moved == 0
    # Nothing in the images placed the arm: its held rotations are reported unseen (the
    # smoother weighs them down).
    dofs, _joints = fitter.held_limbs()
    arm = [d for d in dofs if FIT_BAP_JOINT[d].startswith("l_") and FIT_BAP_JOINT[d][2:] in
           ("shoulder", "elbow", "wrist")]
    assert arm and set(arm) <= set(refiner.last_unseen)


LIMB_ENDS = ("l_elbow", "l_wrist", "r_elbow", "r_wrist", "l_knee", "l_ankle", "r_knee", "r_ankle")


def test_nothing_held_nothing_moved_and_a_true_pose_stays(studio16):
    """Every point seen on the true body: no limb is held, and the second pass over the seen
    limbs leaves the (right) pose where it is (0.13 mm at elbows, wrists, knees and ankles
    before and after)."""
    seq = studio16
    f = 8
    fitter = _truth_fitter(seq, f)
    fitted = fitter.fit(seq.points[f])
    assert fitter.held_limbs()[0].size == 0
    refiner = HeldLimbRefiner(seq.rig, seq.background, point_weight=None)
    assert np.array_equal(refiner.refine(fitter, fitted, seq.images[f]), fitted)
    assert refiner.frames_moved == 0
    out = HeldLimbRefiner(seq.rig, seq.background).refine(fitter, fitted, seq.images[f])
    assert _joint_error_mm(seq, f, out, LIMB_ENDS) < _joint_error_mm(seq, f, fitted,
                                                                     LIMB_ENDS) + 0.5


def _turned_forearm(seq, f: int, turn: float):
    """A fitter of frame f on the true body with the right forearm's offsets turned ``turn``
    rad about the body's left-right axis, and its fit: (fitter, fitted)."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    body = _truth_fitter(seq, f).body
    on = np.asarray(seq.point_parts) == "r_forearm"
    offsets = body.offsets.copy()
    offsets[on] = offsets[on] @ Rotation.from_rotvec([turn, 0.0, 0.0]).as_matrix().T
    fitter = PoseFitter(replace(body, offsets=offsets), fps=seq.fps, gait_half_period=None)
    fitter.reset(seq.bap_values[f - 1, np.array(FIT_BAPS) - 1])
    return fitter, fitter.fit(seq.points[f])


@pytest.mark.parametrize("turn", [0.2, -0.2])
def test_a_seen_forearm_with_turned_offsets_is_brought_towards_its_outline(studio16, turn):
    """The right forearm's three points given offsets turned 0.2 rad about the body's
    left-right axis (the body estimate's basin: offsets turned about the bone, the joint angle
    turned back): the fit follows its points and puts the wrist 38 mm (32 at -0.2) off; the
    second pass, the points held at their places, moves the forearm towards its outline
    (10 and 9 mm)."""
    seq = studio16
    f = 8
    fitter, fitted = _turned_forearm(seq, f, turn)
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    out = refiner.refine(fitter, fitted, seq.images[f])
    before = _joint_error_mm(seq, f, fitted, ("r_wrist",))
    after = _joint_error_mm(seq, f, out, ("r_wrist",))
    assert before > 25
    assert after < 0.5 * before, (before, after)
    assert refiner.seen_moved >= 1 and refiner.frames_moved == 0
    changed = np.flatnonzero(out != fitted)
    assert {FIT_BAP_JOINT[d][2:] for d in changed} <= {"shoulder", "elbow", "wrist", "hip",
                                                       "knee", "ankle"}


@pytest.mark.parametrize("turn", [0.2, -0.2])
def test_offsets_taken_from_refined_poses_carry_the_outline_into_later_fits(studio16, turn):
    """The encoder's window (``encoder.service.OUTLINE_OFFSETS``): the right forearm's points
    given offsets turned 0.2 rad about the body's left-right axis (16-32 mm off), eight
    frames' poses refined onto the outline with those points held, and the points' places in
    those poses taken as their offsets: 7-11 mm off. A later frame fitted with them, before any
    refinement, puts the wrist 12 mm off instead of 38 (32 at -0.2)."""
    seq = studio16
    on = np.flatnonzero(np.asarray(seq.point_parts) == "r_forearm")
    poses = []
    for f in range(4, 12):
        fitter, fitted = _turned_forearm(seq, f, turn)
        poses.append(HeldLimbRefiner(seq.rig, seq.background).refine(fitter, fitted,
                                                                      seq.images[f]))
    truth = _truth_fitter(seq, 8).body.offsets[on]
    turned = fitter.body.offsets[on]
    taken = offsets_in_poses(np.array(poses), seq.points[4:12, on], fitter.centres,
                             fitter.body.point_joint[on])
    before = np.linalg.norm(turned - truth, axis=1)
    after = np.linalg.norm(taken - truth, axis=1)
    assert before.max() > 0.03 and after.max() < 0.5 * before.max(), (before, after)
    f = 13
    fitter, fitted = _turned_forearm(seq, f, turn)
    wrist_before = _joint_error_mm(seq, f, fitted, ("r_wrist",))
    fitter.reset(seq.bap_values[f - 1, np.array(FIT_BAPS) - 1])
    fitter.set_offsets(on, taken)
    wrist_after = _joint_error_mm(seq, f, fitter.fit(seq.points[f]), ("r_wrist",))
    assert wrist_before > 25 and wrist_after < 0.5 * wrist_before, (wrist_before, wrist_after)


def test_the_seen_pass_on_given_points_is_the_frames_own(studio16):
    """The body estimate's window frames have no fitter of their own: their seen limbs are
    refined from the points the estimate used (:meth:`HeldLimbRefiner.refine_seen`), the same
    pass a fitted frame gets from its fitter's kept points. Given the fitter's, it gives the
    fitter's result; a limb no point lies on is left alone."""
    seq = studio16
    f = 8
    fitter, fitted = _turned_forearm(seq, f, 0.2)
    body = fitter.body
    offsets = body.offsets
    assert fitter.held_limbs()[0].size == 0
    expected = HeldLimbRefiner(seq.rig, seq.background).refine(fitter, fitted, seq.images[f])
    kept = fitter.last_kept
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    args = (seq.images[f], set(), body.point_joint[kept], offsets[kept],
            fitter.last_points[kept], fitter.centres, body.girths, fitter.bounds)
    out = refiner.refine_seen(fitted, *args)
    assert np.array_equal(out, expected)
    assert _joint_error_mm(seq, f, out, ("r_wrist",)) < 0.5 * _joint_error_mm(
        seq, f, fitted, ("r_wrist",))
    # No point on the arm: it is not a seen limb, and nothing moves there.
    off_arm = kept & ~np.isin(np.asarray(seq.point_parts), RIGHT_ARM)
    out = HeldLimbRefiner(seq.rig, seq.background).refine_seen(
        fitted, seq.images[f], set(), body.point_joint[off_arm], offsets[off_arm],
        fitter.last_points[off_arm], fitter.centres, body.girths, fitter.bounds)
    arm = [d for d, j in enumerate(FIT_BAP_JOINT) if j in ("r_shoulder", "r_elbow", "r_wrist")]
    assert np.array_equal(out[arm], fitted[arm])
    # Held limbs are not the seen pass's.
    held = {"r_shoulder", "r_elbow", "r_wrist"}
    out = HeldLimbRefiner(seq.rig, seq.background).refine_seen(fitted, *(args[:1] + (held,)
                                                                         + args[2:]))
    assert np.array_equal(out[arm], fitted[arm])


def test_refiner_checks_its_plates(studio16):
    with pytest.raises(ValueError, match="one plate per camera"):
        HeldLimbRefiner(studio16.rig, studio16.background[:2])


def test_held_limbs_include_limbs_without_key_points(studio16):
    """A limb the key-point file gives no points (its offsets unknown) is held like one whose
    points are lost, and offered to the refinement all the same."""
    seq = studio16
    arm = np.isin(np.asarray(seq.point_parts), LEFT_ARM)
    fitter = _truth_fitter(seq, 8, known=~arm)
    fitter.fit(np.where(arm[:, None], np.nan, seq.points[8]))
    dofs, joints = fitter.held_limbs()
    assert joints == {"l_shoulder", "l_elbow", "l_wrist"}
    assert dofs.size >= 4  # the shoulder's three turns and the elbow's flexion at least


def test_a_seen_arm_is_not_pulled_off_its_points_by_foreground_beside_it(studio16,
                                                                          monkeypatch):
    """Frame 8 fitted on the true body and points (the right wrist where the truth has it),
    with a disc of foreground (9 cm across) painted 8 cm in front of the wrist in every view:
    the second pass would pull the arm over it, its wrist about 10 cm off, had
    :data:`~encoder.silhouette.SEEN_POINT_TOL_M` not stopped a move that takes the limb's
    points more than 3 cm (RMS) from where they were tracked."""
    import cv2

    from encoder import silhouette

    seq = studio16
    f = 8
    fitter = _truth_fitter(seq, f)
    fitted = fitter.fit(seq.points[f])
    rots, trans = baps_to_pose_batch(params_to_values(fitted)[None])
    pos, glob = forward_kinematics(rots, trans, seq.centres)
    centre = pos[0, JOINT_INDEX["r_wrist"]] + 0.08 * glob[0, 0][:, 2]  # ahead of the body
    images = seq.images[f].copy()
    for img, cam, plate in zip(images, seq.rig.cameras, seq.background, strict=True):
        u = cam.project(np.array([centre, centre + 0.09 * glob[0, 0][:, 1]]))
        x, y = (int(v) for v in u[0])
        cv2.circle(img, (x, y), int(np.linalg.norm(u[1] - u[0])), int(255 - plate[y, x] // 2),
                   -1)
    assert _joint_error_mm(seq, f, fitted, ("r_wrist",)) < 1
    refiner = HeldLimbRefiner(seq.rig, seq.background)
    out = refiner.refine(fitter, fitted, images)
    assert refiner.seen_rejected >= 1
    assert _joint_error_mm(seq, f, out, ("r_wrist",)) < 1
    monkeypatch.setattr(silhouette, "SEEN_POINT_TOL_M", None)
    out = HeldLimbRefiner(seq.rig, seq.background).refine(fitter, fitted, images)
    assert _joint_error_mm(seq, f, out, ("r_wrist",)) > 60
