"""Known answers for the compiled pose fit (analytic Jacobian, bounded Levenberg-Marquardt), the
body estimate's analytic sparse Jacobian and the codec's fast encoding path. No timings."""

import logging
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.optimize import least_squares

from encoder.fit import (
    _IS_TRANSLATION,
    _LOWER,
    _SPINE,
    _UPPER,
    _WINDOW_LOWER,
    FIT_BAPS,
    GAIT_HALF_PERIOD_S,
    HELD_DECAY,
    PELVIS_POINTS,
    SMOOTH_TRANSLATION,
    SPINE_PRIOR,
    WINDOW_KNEE_MIN_DEG,
    Body,
    P,
    PoseFitter,
    _body_problem,
    estimate_body,
    hanging_rest,
    model_jacobian,
    model_points,
    observed_dofs,
    offsets_in_poses,
)
from protocol import codec
from protocol.bap_table import BAP_BY_NAME, BAPS
from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX, JOINT_NAMES

SCALE = 1.03
PER_JOINT = 3
KNEE = FIT_BAPS.index(BAP_BY_NAME["l_knee_flexion"].id)
KNEES = [FIT_BAPS.index(BAP_BY_NAME[f"{s}_knee_flexion"].id) for s in "lr"]
TURN = FIT_BAPS.index(BAP_BY_NAME["HumanoidRoot_rt_body_turn"].id)


def synthetic_body(seed: int = 0) -> Body:
    """The default skeleton scaled, three points on every joint's segment (offsets <= 8 cm)."""
    rng = np.random.default_rng(seed)
    point_joint = np.repeat(np.arange(len(JOINT_NAMES)), PER_JOINT)
    offsets = rng.uniform(-0.08, 0.08, (point_joint.size, 3))
    return Body(DEFAULT_CENTRES * SCALE, point_joint, offsets, SCALE)


def random_pose(rng: np.random.Generator, spread: float = 0.6) -> np.ndarray:
    """A pose within the joint limits (the middle ``spread`` of each range; turn within ±1)."""
    mid, half = (_LOWER + _UPPER) / 2, (_UPPER - _LOWER) / 2
    x = mid + spread * half * rng.uniform(-1, 1, P)
    x[_IS_TRANSLATION] = rng.uniform(-0.5, 0.5, 3)
    x[TURN] = rng.uniform(-1, 1)
    return x


def walk(n: int, seed: int = 1) -> np.ndarray:
    """A smooth pose trajectory (n, P) within the joint limits, 25 fps."""
    rng = np.random.default_rng(seed)
    a, b = random_pose(rng, 0.4), random_pose(rng, 0.4)
    phase = rng.uniform(0, 2 * np.pi, P)
    t = np.arange(n)[:, None] / 25.0
    x = (a + b) / 2 + (b - a) / 2 * np.sin(2 * np.pi * 0.8 * t + phase)
    x[:, 2] = 1.2 * t[:, 0]  # walking forwards
    return np.clip(x, _LOWER, _UPPER)


def joint_errors(params: np.ndarray, truth: np.ndarray, body: Body) -> np.ndarray:
    _, joints = model_points(params, body.centres, body.point_joint, body.offsets)
    _, joints_true = model_points(truth, body.centres, body.point_joint, body.offsets)
    return np.linalg.norm(joints - joints_true, axis=-1).mean(axis=-1)


def fit_sequence(body: Body, points: np.ndarray, start: np.ndarray, **kwargs) -> np.ndarray:
    fitter = PoseFitter(body, **kwargs)
    fitter.reset(start)
    return np.array([fitter.fit(p) for p in points])


# ---------------------------------------------------------------------------------------------
# Kinematics and Jacobians


def test_compiled_points_match_model_points():
    body = synthetic_body()
    rng = np.random.default_rng(2)
    for _ in range(5):
        x = random_pose(rng, 0.9)
        pts, _ = model_jacobian(x, body.centres, body.point_joint, body.offsets)
        ref, _ = model_points(x, body.centres, body.point_joint, body.offsets)
        assert_allclose(pts, ref, atol=1e-12)


def test_analytic_jacobian_matches_finite_differences():
    body = synthetic_body()
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(5):
        x = random_pose(rng, 0.9)
        _, jac = model_jacobian(x, body.centres, body.point_joint, body.offsets)
        assert jac.shape == (body.point_joint.size, 3, P)
        fd = np.empty_like(jac)
        for i in range(P):
            e = np.zeros(P)
            e[i] = h
            plus, _ = model_points(x + e, body.centres, body.point_joint, body.offsets)
            minus, _ = model_points(x - e, body.centres, body.point_joint, body.offsets)
            fd[:, :, i] = (plus - minus) / (2 * h)
        assert_allclose(jac, fd, atol=1e-6)


def test_body_problem_jacobian_matches_finite_differences():
    body = synthetic_body()
    rng = np.random.default_rng(4)
    poses = walk(3)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    points[1, [4, 20]] = np.nan  # missing observations drop their rows
    joints = [JOINT_NAMES[j] for j in body.point_joint]
    parts = {"HumanoidRoot": "pelvis", "sacroiliac": "pelvis", "vl5": "torso", "vt1": "neck",
             "skullbase": "head", "hip": "thigh", "knee": "shank", "ankle": "foot",
             "shoulder": "upper_arm", "elbow": "forearm", "wrist": "hand"}
    point_parts = [parts.get(j, (j[:2] + parts.get(j[2:], ""))) for j in joints]
    prob = _body_problem(points, body.point_joint, point_parts, 0.02, 0.5)
    x = np.clip(prob.x0 + rng.normal(0, 0.05, prob.x0.size), prob.lo, prob.hi)
    r, J = prob.evaluate(x)
    assert J.shape == (r.size, x.size) and prob.n_point_residuals == 3 * (points.shape[0] *
                                                                         points.shape[1] - 2)
    h = 1e-7
    fd = np.empty((r.size, x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        fd[:, i] = (prob.evaluate(x + e)[0] - prob.evaluate(x - e)[0]) / (2 * h)
    assert_allclose(J.toarray(), fd, atol=1e-6)
    # The neutral-pose prior's rows: the spine's weight is SPINE_PRIOR in the frame that sees
    # too few pelvis points (frame 2: none), the plain prior elsewhere.
    pelvis = np.isin(body.point_joint, [JOINT_INDEX["HumanoidRoot"], JOINT_INDEX["sacroiliac"]])
    points[2, pelvis] = np.nan
    prob = _body_problem(points, body.point_joint, point_parts, 0.002, 0.5)
    params = np.ones(points.shape[0] * P)
    x = np.concatenate([params, np.zeros(prob.x0.size - params.size - 1), [1.0]])
    r, _ = prob.evaluate(x)
    n = prob.n_point_residuals
    prior = r[n:n + params.size].reshape(-1, P)
    assert_allclose(prior[:, _SPINE], [[0.002] * 6, [0.002] * 6, [SPINE_PRIOR] * 6])
    assert_allclose(prior[:, _IS_TRANSLATION], 0.0)


# ---------------------------------------------------------------------------------------------
# The per-frame fit


def test_fit_recovers_exact_poses():
    body = synthetic_body()
    poses = walk(30)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    # Without the priors the solve is exact.
    fitted = fit_sequence(body, points[1:], poses[0], smooth=0.0, smooth_translation=0.0,
                          prior=0.0, spine_prior=0.0)
    assert_allclose(fitted, poses[1:], atol=1e-7)
    assert joint_errors(fitted, poses[1:], body).max() < 1e-7
    # With them (the defaults), the smoothness towards the last frame lags a little: measured
    # 0.18 mm mean, 0.22 mm worst.
    err = joint_errors(fit_sequence(body, points[1:], poses[0]), poses[1:], body)
    assert err.mean() < 4e-4 and err.max() < 6e-4


def test_fit_with_noise_and_missing_points():
    body = synthetic_body()
    rng = np.random.default_rng(5)
    poses = walk(30)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    points = points + rng.normal(0, 0.001, points.shape)
    K = points.shape[1]
    for p in points:  # a third of the points lost in every frame
        p[rng.choice(K, K // 3, replace=False)] = np.nan
    fitted = fit_sequence(body, points[1:], poses[0])
    err = joint_errors(fitted, poses[1:], body)
    # Measured 1.1 mm mean, 1.8 mm worst.
    assert err.mean() < 0.003 and err.max() < 0.006


def test_fit_reports_the_points_it_left_out():
    """A point moved 20 cm off its segment is left out of the fit and reported; the pose
    stays where the others put it."""
    body = synthetic_body()
    poses = walk(3)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    fitter = PoseFitter(body)
    fitter.reset(poses[0])
    fitter.fit(points[1])
    assert fitter.last_outliers.size == 0
    bad = points[2].copy()
    bad[7] += (0.2, 0.0, 0.0)
    x = fitter.fit(bad)
    assert_array_equal(fitter.last_outliers, [7])
    assert joint_errors(x[None], poses[2][None], body)[0] < 0.002


def test_fit_matches_scipy_reference_cost():
    """The compiled solver reaches the cost of SciPy's trust-region reflective solve of the same
    objective (or a lower one)."""
    body = synthetic_body()
    rng = np.random.default_rng(6)
    poses = walk(8)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    points = points + rng.normal(0, 0.002, points.shape)
    points[3, :10] = np.nan
    fitter = PoseFitter(body)
    fitter.reset(poses[0])
    w_s = np.where(_IS_TRANSLATION, SMOOTH_TRANSLATION, 0.01)
    pelvis = np.isin(body.point_joint, [JOINT_INDEX["HumanoidRoot"], JOINT_INDEX["sacroiliac"]])
    points[2, pelvis] = np.nan  # a frame without the pelvis: the spine's prior is SPINE_PRIOR
    for p in points[1:]:
        # The root's translation held to its constant-velocity prediction (ROOT_MOVES_ON),
        # the angles to the last pose.
        anchor = np.where(_IS_TRANSLATION, fitter.predict(), fitter._prev)
        x0 = np.clip(fitter.predict(), _LOWER, _UPPER)
        seen = np.all(np.isfinite(p), axis=1)
        loose = (seen & pelvis).sum() < PELVIS_POINTS
        w_p = np.where(_IS_TRANSLATION, 0.0, np.where(_SPINE & loose, SPINE_PRIOR, 0.002))
        rest = hanging_rest(anchor)  # the shoulders' prior hangs the arms (HANGING_ARMS)

        def residuals(x, seen=seen, p=p, anchor=anchor, w_p=w_p, rest=rest):
            pts, _ = model_points(x, body.centres, body.point_joint[seen], body.offsets[seen])
            return np.concatenate([(pts - p[seen]).ravel(), (x - anchor) * w_s,
                                   (x - rest) * w_p])

        ref = least_squares(residuals, np.clip(x0, _LOWER + 1e-9, _UPPER - 1e-9),
                            bounds=(_LOWER, _UPPER), method="trf", xtol=1e-12, ftol=1e-12,
                            gtol=1e-12)
        x = fitter.fit(p)
        cost, ref_cost = 0.5 * np.sum(residuals(x) ** 2), 0.5 * np.sum(ref.fun ** 2)
        assert cost <= ref_cost * (1 + 1e-6)
        n = 3 * seen.sum()
        assert fitter.last_rms == pytest.approx(np.sqrt(np.mean(residuals(x)[:n] ** 2)))
        assert 1 <= fitter.last_nfev <= 12


def test_fit_follows_a_knee_straightened_as_far_as_the_cmu_walks_do():
    # The CMU walks, retargeted, straighten the knee to -18 degrees: the per-frame fit follows
    # (a -5 degree bound made the hip and ankle twists make up for it, up to 25 degrees; the
    # smoothness prior lags it by 0.06).
    body = synthetic_body()
    poses = walk(10)
    poses[:, KNEE] = np.deg2rad(np.linspace(10, -18, 10))
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    fitted = fit_sequence(body, points[1:], poses[0])
    assert_allclose(np.rad2deg(fitted[:, KNEE]), np.rad2deg(poses[1:, KNEE]), atol=0.2)
    # The window's solve keeps the knee at -5 degrees or more (WINDOW_KNEE_MIN_DEG): there a
    # shank whose foot carries few points trades its offsets against the knee angle.
    assert _WINDOW_LOWER[KNEE] == pytest.approx(np.deg2rad(WINDOW_KNEE_MIN_DEG))
    assert WINDOW_KNEE_MIN_DEG > np.rad2deg(_LOWER[KNEE])
    assert np.array_equal(np.delete(_WINDOW_LOWER, KNEES), np.delete(_LOWER, KNEES))


def test_fit_respects_joint_limits():
    body = synthetic_body()
    poses = walk(10)
    beyond = poses.copy()
    beyond[:, KNEE] = np.deg2rad(-30)  # a hyperextended knee, beyond the -20 degree limit
    points, _ = model_points(beyond, body.centres, body.point_joint, body.offsets)
    start = poses[0].copy()
    start[KNEE] = _LOWER[KNEE]
    fitted = fit_sequence(body, points[1:], start)
    assert np.all(fitted >= _LOWER) and np.all(fitted <= _UPPER)
    assert_allclose(fitted[:, KNEE], _LOWER[KNEE])  # held on the bound
    # Far outside the limits, the prediction is clipped onto them and the fit stays inside.
    fitter = PoseFitter(body)
    wild = poses[0] + 10.0
    fitter.reset(wild)
    x = fitter.fit(points[1])
    assert np.all(x >= _LOWER) and np.all(x <= _UPPER)


def test_fit_holds_prediction_with_too_few_points():
    body = synthetic_body()
    poses = walk(4)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    fitter = PoseFitter(body)
    fitter.reset(poses[0])
    x1 = fitter.fit(points[1])
    lost = np.full_like(points[2], np.nan)
    lost[:2] = points[2, :2]  # two points seen: not enough
    x2 = fitter.fit(lost)
    # Constant velocity for what the two points see; the rest relaxes from the last pose
    # towards the rest pose (rotations; the arms' hanging under the torso's tilts) or stays
    # (the root).
    seen_dofs = observed_dofs(body.point_joint[:2])
    assert seen_dofs.any() and not seen_dofs.all()
    rest = hanging_rest(x1)
    assert np.count_nonzero(rest) == 2
    unseen = np.where(_IS_TRANSLATION, x1, rest + HELD_DECAY * (x1 - rest))
    assert_allclose(x2, np.clip(np.where(seen_dofs, 2 * x1 - poses[0], unseen), _LOWER, _UPPER))
    assert fitter.last_nfev == 0
    pred = fitter.predicted_points()
    ref, _ = model_points(fitter.predict(), body.centres, body.point_joint, body.offsets)
    assert_allclose(pred, ref, atol=1e-12)


def test_unseen_limb_relaxes_towards_rest():
    """Without the gait prior, a knee whose shank and foot points are all lost relaxes from
    its last flexion towards the rest pose (by HELD_DECAY a frame, and the rest-pose prior),
    while the seen rest of the body follows its points."""
    body = synthetic_body()
    poses = walk(25)
    poses[:, KNEE] = 0.6
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    below = observed_dofs(np.array([JOINT_NAMES.index("l_knee")]))
    assert below[KNEE]
    hidden = np.flatnonzero([observed_dofs(np.array([j]))[KNEE] for j in body.point_joint])
    fitter = PoseFitter(body, gait_half_period=None)
    fitter.reset(poses[0])
    fitter.fit(points[1])
    for t in range(2, 22):
        p = points[t].copy()
        p[hidden] = np.nan
        x = fitter.fit(p)
    # Each frame: the decay, then the rest-pose prior against the smoothness to the decayed
    # pose (defaults 0.002 and 0.01 m/rad): x = a s^2 / (s^2 + p^2).
    rate = HELD_DECAY * 0.01 ** 2 / (0.01 ** 2 + 0.002 ** 2)
    assert x[KNEE] == pytest.approx(0.6 * rate ** 20, rel=0.02)
    assert joint_errors(x[None], poses[21][None], body)[0] < 0.2  # the knee alone is off


GAIN = 0.01 ** 2 / (0.01 ** 2 + 0.002 ** 2)
"""What the rest-pose prior against the smoothness (defaults 0.002 and 0.01 m/rad) leaves of
a held parameter's value each frame."""


def _points_of(body: Body, *joints: str) -> np.ndarray:
    """Indices of the points on the segments of ``joints``."""
    return np.flatnonzero(np.isin(body.point_joint, [JOINT_NAMES.index(j) for j in joints]))


def _fit_hiding(body: Body, poses: np.ndarray, points: np.ndarray, hidden: np.ndarray,
                since: int, **kwargs) -> np.ndarray:
    """Fits (T, P) of every frame after the first (which is the first pose), the points
    ``hidden`` lost from frame ``since`` on."""
    fitter = PoseFitter(body, **kwargs)
    fitter.reset(poses[0])
    fitted = [poses[0]]
    for t in range(1, len(points)):
        p = points[t].copy()
        if t >= since:
            p[hidden] = np.nan
        fitted.append(fitter.fit(p))
    return np.array(fitted)


def _symmetric_walk(n: int, half: int) -> np.ndarray:
    """A walk (n, P) whose left limbs repeat the right ones ``half`` frames later (a stride
    of 2 * half frames), as a walk's limbs do half a stride apart."""
    x = walk(n + half)
    names = [BAPS[b - 1].name for b in FIT_BAPS]
    t = np.arange(n + half) / half
    for i, name in enumerate(names):  # a periodic swing on every right limb parameter
        if not name.startswith("r_"):
            continue
        mid, amp = (_LOWER[i] + _UPPER[i]) / 2, 0.25 * (_UPPER[i] - _LOWER[i])
        x[:, i] = mid + amp * np.sin(np.pi * t + i)
        x[half:, names.index("l_" + name[2:])] = x[:-half, i]
    return x[half:]


def test_unseen_limb_follows_its_counterpart_half_a_stride_before():
    """The gait prior: with its shank and foot lost, the left knee (and ankle) take the right
    ones' values of half a stride before (the fitter's own fits of them), so the limb keeps
    walking; a gap shorter than the history is bridged from the first frame."""
    half = 13  # GAIT_HALF_PERIOD_S at 25 fps
    assert round(GAIT_HALF_PERIOD_S * 25) == half
    body = synthetic_body()
    poses = _symmetric_walk(60, half)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    hidden = _points_of(body, "l_knee", "l_ankle")
    fitted = _fit_hiding(body, poses, points, hidden, 30)
    ankle = FIT_BAPS.index(BAP_BY_NAME["l_ankle_flexion"].id)
    r_knee = FIT_BAPS.index(BAP_BY_NAME["r_knee_flexion"].id)
    # The right knee's own fit of half a stride before, drawn towards the rest pose by the
    # prior against the smoothness, as a held limb is.
    assert_allclose(fitted[30:, KNEE], GAIN * fitted[30 - half:60 - half, r_knee], rtol=1e-3)
    for i in (KNEE, ankle):
        assert_allclose(fitted[30:, i], poses[30:, i], atol=0.08)  # it keeps walking
    assert joint_errors(fitted[30:], poses[30:], body).max() < 0.01
    # Without the prior the same gap relaxes towards the rest pose: metres of knee error.
    plain = _fit_hiding(body, poses, points, hidden, 30, gait_half_period=None)
    assert np.abs(plain[30:, KNEE] - poses[30:, KNEE]).max() > 0.3


def test_gait_prior_needs_the_counterpart_seen_and_can_start_from_a_window():
    """With both shanks lost for more than half a stride the prior has nothing seen to
    mirror: the knees then relax towards the rest pose as without it; a history given to
    reset() is drawn on from the first fitted frame; bad settings and a history of the wrong
    shape are refused."""
    half = 13
    body = synthetic_body()
    poses = _symmetric_walk(45, half)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    legs = _points_of(body, "l_knee", "l_ankle", "r_knee", "r_ankle")
    knees = _fit_hiding(body, poses, points, legs, 20)[:, KNEES]
    rate = HELD_DECAY * GAIN
    later = np.arange(20 + half, 45)  # frames whose half-stride source was lost too
    assert_allclose(knees[later], rate * knees[later - 1], rtol=1e-3)
    # A window's history: the left knee lost from the first frame after it still follows.
    hidden = _points_of(body, "l_knee", "l_ankle")
    fitter = PoseFitter(body)
    fitter.reset(poses[half - 1], history=(poses[:half], points[:half]))
    p = points[half].copy()
    p[hidden] = np.nan
    x = fitter.fit(p)
    assert x[KNEE] == pytest.approx(GAIN * poses[0, KNEES[1]], rel=1e-3)  # right, 13 before
    fitter.reset(poses[half - 1])  # no history: the knee relaxes from its last value
    assert fitter.fit(p)[KNEE] == pytest.approx(rate * poses[half - 1, KNEE], rel=1e-3)
    with pytest.raises(ValueError, match="history"):
        fitter.reset(poses[0], history=(poses[:3, :5], points[:3]))
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="gait_half_period"):
            PoseFitter(body, gait_half_period=bad)
    with pytest.raises(ValueError, match="fps"):
        PoseFitter(body, fps=0)


def test_prediction_reliable_where_the_skeleton_above_is_seen():
    """A lost foot hanging from a seen shank is predicted reliably (only the ankle's own turn
    is unknown); with the shank lost too it is not; seen points are."""
    body = synthetic_body()
    poses = walk(3)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    fitter = PoseFitter(body)
    assert not fitter.prediction_reliable().any()  # nothing fitted yet
    fitter.reset(poses[0])
    ankle, knee = JOINT_NAMES.index("l_ankle"), JOINT_NAMES.index("l_knee")
    foot = np.flatnonzero(body.point_joint == ankle)
    shank = np.flatnonzero(body.point_joint == knee)
    p = points[1].copy()
    p[foot] = np.nan
    fitter.fit(p)
    rel = fitter.prediction_reliable()
    assert rel[foot].all() and rel[shank].all()
    p = points[2].copy()
    p[np.r_[foot, shank]] = np.nan
    fitter.fit(p)
    rel = fitter.prediction_reliable()
    assert not rel[foot].any()
    assert rel[shank].all()  # the thigh is seen: only the knee's own turn is unknown
    assert rel.sum() == len(rel) - len(foot)


def test_points_of_unknown_offset_are_neither_fitted_nor_predicted():
    """A point whose offset no frame of the body estimate saw (``Body.known`` False) has a
    made-up offset: the fit leaves it out wherever it is tracked later (here 0.3 m off, as a
    late match on the other leg was on 02_01), and it gets no predicted place."""
    from dataclasses import replace

    body = synthetic_body()
    poses = walk(4)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    ankle = JOINT_NAMES.index("l_ankle")
    odd = int(np.flatnonzero(body.point_joint == ankle)[0])
    known = np.ones(len(body.point_joint), bool)
    known[odd] = False
    partial = replace(body, known=known)
    runs = {}
    for name, b, off in (("all known", body, 0.0), ("one unknown", partial, 0.3)):
        fitter = PoseFitter(b)
        fitter.reset(poses[0])
        xs = []
        for t in range(1, 4):
            p = points[t].copy()
            if name == "all known":
                p[odd] = np.nan  # the reference: that point simply not tracked
            else:
                p[odd] += off
            xs.append(fitter.fit(p))
        runs[name] = (np.array(xs), fitter.predicted_points(), fitter.prediction_reliable(),
                      fitter.last_outliers)
    assert_allclose(runs["one unknown"][0], runs["all known"][0], atol=1e-12)
    pred, rel, outliers = runs["one unknown"][1:]
    assert np.isnan(pred[odd]).all() and np.isfinite(np.delete(pred, odd, axis=0)).all()
    assert not rel[odd] and odd not in outliers


def test_body_estimate_marks_points_the_window_never_saw():
    body0 = synthetic_body()
    poses = walk(6)
    points, _ = model_points(poses, body0.centres, body0.point_joint, body0.offsets)
    points[:, [4, 10]] = np.nan  # never seen in the window
    points[:3, 20] = np.nan  # seen from frame 3 on: known
    joints = [JOINT_NAMES[j] for j in body0.point_joint]
    body, _params = estimate_body(points, joints)
    expected = np.ones(len(joints), bool)
    expected[[4, 10]] = False
    assert_array_equal(body.known, expected)


def test_fit_needs_reset():
    fitter = PoseFitter(synthetic_body())
    assert fitter.predicted_points() is None
    with pytest.raises(RuntimeError):
        fitter.fit(np.zeros((PER_JOINT * len(JOINT_NAMES), 3)))


# ---------------------------------------------------------------------------------------------
# The body estimate and the fit on the studio's true points


@pytest.fixture(scope="module")
def studio(pytestconfig):
    from encoder.studio import StudioConfig, load_or_render

    # Cached between runs under pytest's cache directory (keyed by the studio's config).
    return load_or_render(StudioConfig(frames=16), pytestconfig.cache.mkdir("bapcast-studio"))


def test_body_estimate_starts_escape_a_local_minimum(studio, monkeypatch):
    """On the studio's first ten frames of true key points the neutral-pose start alone, with
    exact steps, ends in a local minimum (a bent limb absorbed by the offsets, 10.3 mm MPJPE;
    17 mm on the key points of studio version 10); the extra starts, explored with truncated
    steps, find a body much closer to the truth (1.2 mm)."""
    from encoder import fit
    from encoder.service import part_joints

    _kp, ids, parts, _start = studio.keypoints()
    pts = studio.points[:10, ids]

    def error(**kw):
        body, params = estimate_body(pts, part_joints(parts), parts, **kw)
        _, joints = model_points(params, body.centres, body.point_joint, body.offsets)
        return np.linalg.norm(joints - studio.joint_positions[:10], axis=-1).mean()

    default = error()
    monkeypatch.setattr(fit, "EXPLORE_LSMR_ITER", None)
    single = error(starts=())
    assert single > 0.008
    assert default < 0.3 * single


def test_body_estimate_solves_a_noisy_window_again_with_weaker_centres(studio, caplog):
    """Points with 3 mm of noise (tracked windows: 1.8-14 mm RMS) are solved again with the
    joint centres at NOISY_CENTRE_SIGMA, which places the joints better; clean points (0.2 mm)
    are solved once. The solve stops at its evaluation cap, so its result moves with the
    machine's floating point: noise seeds 0, 1, 2 measured 7.2 -> 3.7, 15.1 -> 12.6, 9.7 -> 4.9
    mm over the window on one machine (the mean 0.66 of the plain solve's), 14.4 -> 11.4,
    15.1 -> 12.5, 9.5 -> 4.7 on an AMD EPYC (0.73); each seed must gain, the mean by 20 %."""
    from encoder.service import part_joints

    _kp, ids, parts, _start = studio.keypoints()
    joints_of = part_joints(parts)

    def error(pts, **kw):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="encoder.fit"):
            body, params = estimate_body(pts, joints_of, parts, **kw)
        _, joints = model_points(params, body.centres, body.point_joint, body.offsets)
        again = any("solved again" in r.getMessage() for r in caplog.records)
        return np.linalg.norm(joints - studio.joint_positions[:10], axis=-1).mean(), again

    clean = studio.points[:10, ids]
    assert not error(clean)[1]
    got = []
    for seed in range(3):
        noisy = clean + np.random.default_rng(seed).normal(0, 0.003, clean.shape)
        stronger, again = error(noisy)
        plain, again_off = error(noisy, noisy_centre_sigma=None)
        assert again and not again_off
        got.append((stronger, plain))
    stronger, plain = np.array(got).T
    assert np.all(stronger < plain) and stronger.mean() < 0.8 * plain.mean()


def test_body_estimate_starts_the_root_behind_the_points_it_sees(studio):
    """The cameras see the body's near side: with the viewpoint, the start's root moves a
    segment radius behind each point, away from the cameras (measured: 142 -> 87 mm from the
    true root on the gait's true key points, the error towards the cameras 138 -> 76 mm);
    without it, under the cloud's mean as before."""
    from encoder.service import part_joints

    _kp, ids, parts, _start = studio.keypoints()
    pj = np.array([JOINT_INDEX[j] for j in part_joints(parts)])
    pts = studio.points[:10, ids]
    cameras = studio.rig.viewpoint
    true = studio.bap_values[:10][:, np.array(FIT_BAPS[:3]) - 1]

    def start(viewpoint):
        prob = _body_problem(pts, pj, parts, 0.002, 2.0, (), SPINE_PRIOR, viewpoint)
        return prob.x0[:10 * P].reshape(10, P)[:, :3]

    plain, seen = start(None), start(cameras)
    assert_allclose(plain, start(None))
    towards = (cameras - pts.mean(axis=(0, 1)))[[0, 2]]  # the cameras' side, on the floor
    towards /= np.linalg.norm(towards)
    assert np.mean((plain - true)[:, [0, 2]] @ towards) > 0.1  # in front of the root
    err = [np.linalg.norm(t - true, axis=1).mean() for t in (plain, seen)]
    assert err[1] < 0.7 * err[0]
    assert np.mean((seen - plain)[:, [0, 2]] @ towards) < -0.04  # moved away from them


@pytest.mark.filterwarnings("ignore:Mean of empty slice")
def test_body_estimate_scale_is_not_pulled_by_points_the_window_never_saw(studio):
    # The left side and the right arm hidden for the whole window (08_01's first frames hide
    # the far limbs alike): their offsets have no data, and their surface distances once
    # pulled the scale down (0.960 here; 0.89-0.91 on 08_01 through tracking).
    pts = studio.points[:8].copy()
    hidden = np.array([p.startswith(("l_", "r_upper", "r_fore", "r_hand"))
                       for p in studio.point_parts])
    pts[:, hidden] = np.nan
    body, _ = estimate_body(pts, studio.point_joints, studio.point_parts)
    assert abs(body.scale - 1.0) < 0.01
    assert_array_equal(body.known, ~hidden)


def test_body_estimate_girths_come_from_the_points_the_window_saw(studio):
    # Half the torso's points and one of the right thigh's three never seen: the torso's girth
    # from the other four (the unseen sat on the bone, ratio 0, and spoilt the median's
    # spread), the thigh's not estimated from two (it was, with the unseen one counted).
    pts = studio.points[:8].copy()
    parts = np.array(studio.point_parts)
    torso, thigh = np.flatnonzero(parts == "torso"), np.flatnonzero(parts == "r_thigh")
    assert torso.size == 8 and thigh.size == 3
    pts[:, torso[:4]] = np.nan
    pts[:, thigh[:1]] = np.nan
    body, _ = estimate_body(pts, studio.point_joints, studio.point_parts)
    assert abs(body.girths["torso"] - 1.0) < 0.02
    assert "r_thigh" not in body.girths


def _true_window(studio, frames: int = 8):
    """The body estimate's problem on the studio's true key points where two or more views see
    them (with the viewpoint), its solution and what :func:`encoder.fit._mirror_far_sides` needs beside them."""
    from encoder.service import part_joints

    _kp, ids, parts, _start = studio.keypoints()
    pts = studio.points[:frames, ids].copy()
    pts[studio.visible[:frames, :, ids].sum(axis=1) < 2] = np.nan  # as tracking sees them
    pj = np.array([JOINT_INDEX[j] for j in part_joints(parts)])
    seen = np.all(np.isfinite(pts), axis=-1)
    prob = _body_problem(pts, pj, parts, 0.002, 2.0, (), SPINE_PRIOR, studio.rig.viewpoint)

    def solve(pr, x, nfev=80, inner=None):
        return least_squares(lambda v: pr.evaluate(v)[0], x, jac=lambda v: pr.evaluate(v)[1],
                             bounds=(pr.lo, pr.hi), method="trf", x_scale="jac",
                             max_nfev=nfev, loss="soft_l1", f_scale=0.01)

    return prob, solve(prob, prob.x0), pj, seen, solve


def _behind(offsets, pj, joint):
    """``offsets`` with those of ``joint``'s segment turned half a turn about its bone: the
    points then lie across the bone from where they were."""
    from shared.skeleton import PARENTS

    a = DEFAULT_CENTRES[np.flatnonzero(PARENTS == joint)[0]] - DEFAULT_CENTRES[joint]
    a /= np.linalg.norm(a)
    out = offsets.copy()
    k = pj == joint
    out[k] = 2 * np.outer(out[k] @ a, a) - out[k]
    return out


def test_far_side_segments_finds_points_behind_their_bone(studio):
    """The studio's true key points lie on the near side of their limbs as the cameras see
    them; the same solution with the left shank's points turned half a turn about its bone
    puts them behind it, and that segment alone is found, with a direction across the bone
    towards the cameras."""
    from encoder.fit import far_side_segments
    from shared.skeleton import PARENTS

    prob, sol, pj, seen, _solve = _true_window(studio)
    params, offsets, scale = prob.unpack(sol.x)
    view = studio.rig.viewpoint
    assert far_side_segments(params, offsets, scale, pj, seen, view) == {}
    knee = JOINT_INDEX["l_knee"]
    far = far_side_segments(params, _behind(offsets, pj, knee), scale, pj, seen, view)
    assert list(far) == [knee]
    bone = DEFAULT_CENTRES[np.flatnonzero(PARENTS == knee)[0]] - DEFAULT_CENTRES[knee]
    assert abs(far[knee] @ bone) < 1e-9 and abs(np.linalg.norm(far[knee]) - 1) < 1e-9
    # In the knee's frame, the direction points from the shank's points towards the cameras.
    from encoder.fit import params_to_values
    from shared.skeleton import baps_to_pose_batch, forward_kinematics

    rots, trans = baps_to_pose_batch(params_to_values(params[0]))
    pos, glob = forward_kinematics(rots, trans, DEFAULT_CENTRES * scale)
    towards = glob[knee].T @ (view - pos[knee])
    assert far[knee] @ towards > 0


def test_body_estimate_mirrors_a_segment_found_behind_its_bone(studio):
    """A window solution with the left shank's points behind their bone (the ambiguity the
    studio's tracked windows fell into: 02_01's and the gait's shanks and forearms, 4-9 cm
    off) is solved again from its mirror and comes back to the near side, the offsets within
    1 cm of the true solution's and the cost no higher."""
    from encoder.fit import _mirror_far_sides, far_side_segments

    prob, sol, pj, seen, solve = _true_window(studio)
    _params, offsets, _scale = prob.unpack(sol.x)
    knee = JOINT_INDEX["l_knee"]
    x = sol.x.copy()
    x[prob.W * P:prob.W * P + 3 * prob.K] = _behind(offsets, pj, knee).ravel()
    bad = solve(prob, np.clip(x, prob.lo + 1e-9, prob.hi - 1e-9), nfev=5)
    b_params, b_offsets, b_scale = prob.unpack(bad.x)
    assert knee in far_side_segments(b_params, b_offsets, b_scale, pj, seen,
                                     studio.rig.viewpoint)
    fixed, _rms = _mirror_far_sides(prob, bad, 0.0, pj, seen, studio.rig.viewpoint, solve)
    f_params, f_offsets, f_scale = prob.unpack(fixed.x)
    assert far_side_segments(f_params, f_offsets, f_scale, pj, seen, studio.rig.viewpoint) == {}
    assert fixed.cost <= bad.cost
    shank = pj == knee
    assert np.abs(f_offsets[shank] - offsets[shank]).max() < 0.01
    # A solution on the near side is returned as it is.
    same, _ = _mirror_far_sides(prob, sol, 0.0, pj, seen, studio.rig.viewpoint, solve)
    assert same is sol


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_fit_on_studio_points(studio, noise):
    body, params = estimate_body(studio.points[:8], studio.point_joints, studio.point_parts)
    assert abs(body.scale - 1.0) < 0.03
    rng = np.random.default_rng(7)
    fitter = PoseFitter(body)
    fitter.reset(params[-1])
    err = []
    for i in range(8, 16):
        p = studio.points[i] + rng.normal(0, noise, studio.points[i].shape)
        if i % 2:
            p[rng.choice(p.shape[0], p.shape[0] // 4, replace=False)] = np.nan
        x = fitter.fit(p)
        assert np.all(x >= _LOWER) and np.all(x <= _UPPER)
        _, joints = model_points(x, body.centres, body.point_joint, body.offsets)
        err.append(np.linalg.norm(joints - studio.joint_positions[i], axis=1).mean())
    # Measured 24.4 mm with and without the noise, as with the former SciPy fit (24.4 mm):
    # the error is the body model's (joint centres inside the point clouds), not the solver's.
    assert np.mean(err) < 0.030


# ---------------------------------------------------------------------------------------------
# The codec's fast encoding path


def _reference_code(values, bases, signs) -> bytes:
    coder = codec._BitEncoder(codec._Contexts(codec._NUM_CTX))
    for b, s, v in zip(bases, signs, values, strict=True):
        codec._code_int(coder, b, s, v)
    return coder.finish()


def test_codec_fast_path_is_bit_identical():
    rng = np.random.default_rng(8)
    top = (1 << 34) - 1
    for trial in range(40):
        n = int(rng.integers(1, 300))
        e = rng.integers(0, 35, n)  # every exponent, up to the maximum (33) and the shared ctx
        values = [int(rng.integers(0, 1 << int(k))) * int(rng.choice([-1, 1])) for k in e]
        values[: n // 5] = [0] * (n // 5)
        if trial == 0:
            values[:4] = [top, -top, 1, -1]
        rng.shuffle(values)
        bases = (rng.integers(0, codec._NUM_CLASSES + 1, n) * codec._CTX_PER_CLASS).tolist()
        signs = rng.integers(0, 3, n).tolist()
        fast = codec._BitEncoder(codec._Contexts(codec._NUM_CTX))
        fast.code_bins(*codec._binarise(bases, signs, values))
        assert fast.finish() == _reference_code(values, bases, signs)


def test_codec_fast_path_round_trips():
    rng = np.random.default_rng(9)
    mask = np.zeros(296, bool)
    mask[np.array(FIT_BAPS) - 1] = True
    values = np.cumsum(rng.normal(0, 3000, (30, 296)), axis=0)
    enc, dec = codec.BapEncoder(quant=0, intra_period=10), codec.BapDecoder()
    for i, v in enumerate(values):
        (packet,) = enc.encode_values(v, mask, i * 40000)
        (frame,) = dec.decode(packet)
        assert_array_equal(frame.values[mask], np.rint(v[mask]).astype(np.int64))


def test_points_the_body_estimate_missed_are_learned_once_seen_consistently():
    """An unknown point tracked later on a segment the fit places from other points gets its
    offset after LEARN_FRAMES frames that agree (the true one, within what the priors bend), and from
    then on it is fitted and predicted; one tracked 0.3 m off its segment never is."""
    from dataclasses import replace

    from encoder.fit import LEARN_FRAMES

    body = synthetic_body()
    poses = walk(LEARN_FRAMES + 3)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    ankle = JOINT_NAMES.index("l_ankle")
    odd, other = np.flatnonzero(body.point_joint == ankle)[:2]
    known = np.ones(len(body.point_joint), bool)
    known[[odd, other]] = False
    made_up = body.offsets.copy()
    made_up[[odd, other]] += 0.05  # the surface prior's place, 5 cm off
    fitter = PoseFitter(replace(body, offsets=made_up, known=known))
    fitter.reset(poses[0])
    learned_at = None
    for t in range(1, len(poses)):
        p = points[t].copy()
        p[other] += 0.3  # a mismatch on something else
        fitter.fit(p)
        if fitter.last_learned.size:
            assert learned_at is None
            learned_at = t
            assert_array_equal(fitter.last_learned, [odd])
    assert learned_at == LEARN_FRAMES
    assert fitter.body.known[odd] and not fitter.body.known[other]
    # within 1 mm: the smoothness and rest-pose priors bend the exact poses a little
    assert_allclose(fitter.body.offsets[odd], body.offsets[odd], atol=1e-3)
    pred = fitter.predicted_points()
    assert np.isfinite(pred[odd]).all() and np.isnan(pred[other]).all()
    guess = fitter.guessed_points()
    assert np.isfinite(guess[other]).all() and np.isnan(np.delete(guess, other, axis=0)).all()


def test_a_point_the_window_placed_once_is_predicted_from_then_on_but_not_fitted():
    """place_provisional: an unknown point the body estimate's window placed in one frame only
    is predicted where its offset from that frame puts it (near its true place, the window's
    poses being exact), not guessed at its joint; the fit leaves it out (a point on it 0.2 m off
    moves nothing) and learns its offset from the frames it is tracked in, as before."""
    from dataclasses import replace

    from encoder.fit import LEARN_FRAMES

    body = synthetic_body()
    poses = walk(LEARN_FRAMES + 6)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    ankle = JOINT_NAMES.index("l_ankle")
    k = np.flatnonzero(body.point_joint == ankle)[0]  # its foot placed by the others
    known = np.ones(len(body.point_joint), bool)
    known[k] = False
    where = body.offsets.copy()
    where[k] = 0.0  # the body estimate left it at its joint
    window = points[:4].copy()
    window[[0, 2, 3], k] = np.nan  # placed in the window's second frame alone
    fitter = PoseFitter(replace(body, offsets=where, known=known))
    guessed = PoseFitter(replace(body, offsets=where, known=known))
    assert_array_equal(fitter.place_provisional(poses[:4], window, ~known), [k])
    assert_array_equal(fitter.provisional, ~known)
    assert_allclose(fitter.provisional_offsets[k], body.offsets[k], atol=1e-9)
    assert not fitter.body.known[k]
    for f in (fitter, guessed):
        f.reset(poses[3])
    for t in (4, 5):
        p = points[t].copy()
        off = p.copy()
        off[k] += 0.2
        a, b = fitter.fit(off), guessed.fit(p)
        assert_allclose(a, b, atol=1e-12)  # the provisional point is not fitted
        pred, true_next = fitter.predicted_points(), points[t + 1]
        assert np.linalg.norm(pred[k] - true_next[k]) < 0.01
        assert np.isnan(fitter.guessed_points()[k]).all()
        assert np.isnan(guessed.predicted_points()[k]).all()
        assert np.isfinite(guessed.guessed_points()[k]).all()
    for t in range(6, 6 + LEARN_FRAMES):
        fitter.fit(points[t])
    assert fitter.body.known[k] and not fitter.provisional[k]
    assert_allclose(fitter.body.offsets[k], body.offsets[k], atol=1e-3)
    with pytest.raises(ValueError, match="poses must be"):
        fitter.place_provisional(poses[:4], window[:3], ~known)


def test_offsets_in_poses_are_the_points_places_in_their_joints_frames():
    """offsets_in_poses: exact poses and the points they put give back the offsets; frames
    that miss a point leave it to the others, a point no frame places is NaN, and a third of
    the frames 5 cm off moves nothing (the median)."""
    body = synthetic_body()
    poses = walk(6)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    gappy = points.copy()
    gappy[[0, 3], 4] = np.nan
    gappy[:, 7] = np.nan
    gappy[[1, 5], 9] += 0.05
    got = offsets_in_poses(poses, gappy, body.centres, body.point_joint)
    placed = np.ones(len(body.point_joint), bool)
    placed[7] = False
    assert_allclose(got[placed], body.offsets[placed], atol=1e-9)
    assert np.isnan(got[7]).all()
    with pytest.raises(ValueError, match="poses must be"):
        offsets_in_poses(poses[:3], points, body.centres, body.point_joint)


def test_set_offsets_moves_the_fit_and_its_predictions():
    """PoseFitter.set_offsets: the known points' new offsets are what the next fit and the
    predictions use (a body given the wrong offsets fits its points back to the truth once
    they are set right); only known points, finite and of the right shape, are taken."""
    from dataclasses import replace

    body = synthetic_body()
    poses = walk(4)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    ankle = JOINT_NAMES.index("l_ankle")
    foot = np.flatnonzero(body.point_joint == ankle)
    wrong = body.offsets.copy()
    wrong[foot] += 0.03
    fitter = PoseFitter(replace(body, offsets=wrong))
    fitter.reset(poses[0])
    fitter.set_offsets(foot, body.offsets[foot])
    assert_allclose(fitter.body.offsets, body.offsets)
    fitter.fit(points[1])
    expected, _ = model_points(fitter.predict(), body.centres, body.point_joint, body.offsets)
    assert_allclose(fitter.predicted_points(), expected, atol=1e-9)
    fitted = fitter.fit(points[2])
    model, _ = model_points(fitted, body.centres, body.point_joint, body.offsets)
    assert np.linalg.norm(model - points[2], axis=1).max() < 2e-3
    with pytest.raises(ValueError, match="finite"):
        fitter.set_offsets(foot, np.full((foot.size, 3), np.nan))
    with pytest.raises(ValueError, match="finite"):
        fitter.set_offsets(foot, body.offsets[foot][:1])
    unknown = np.ones(len(body.point_joint), bool)
    unknown[foot[0]] = False
    other = PoseFitter(replace(body, known=unknown))
    with pytest.raises(ValueError, match="only known"):
        other.set_offsets(foot[:1], body.offsets[foot[:1]])


def test_a_segment_seen_by_one_point_is_located_but_not_placed_by_two():
    """joints_located(min_points): a foot whose ankle angles one foot point observes is
    located (every degree of freedom observed), but not with two of its own points asked for
    (its turn about that point is open); with all its points seen it is both."""
    body = synthetic_body()
    poses = walk(3)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    ankle = JOINT_NAMES.index("l_ankle")
    foot = _points_of(body, "l_ankle")
    assert foot.size >= 2
    fitter = PoseFitter(body)
    assert not fitter.joints_located(min_points=2).any()  # nothing fitted yet
    fitter.reset(poses[0])
    fitter.fit(points[1])
    assert fitter.joints_located()[ankle] and fitter.joints_located(min_points=2)[ankle]
    p = points[2].copy()
    p[foot[1:]] = np.nan
    fitter.fit(p)
    assert fitter.joints_located()[ankle] and fitter.joints_located(min_points=1)[ankle]
    assert not fitter.joints_located(min_points=2)[ankle]


# ---------------------------------------------------------------------------------------------
# The subject's posture: a leaning spine, and arms that hang


def _tilts(root: float, vl5: float, vt1: float) -> np.ndarray:
    x = np.zeros(P)
    for name, v in (("HumanoidRoot_rt_body_tilt", root), ("vl5tilt", vl5), ("vt1tilt", vt1)):
        x[FIT_BAPS.index(BAP_BY_NAME[name].id)] = v
    return x


def test_the_hanging_rest_keeps_the_upper_arms_as_they_hang_unleaning():
    """Root, lumbar and thoracic tilts of a leaning walker: with the shoulders at zero the
    upper arms lean with the torso, turned by the lean from the way they hang in the rest
    pose; at the hanging rest they hang as in the rest pose (straight down, as far as the
    H-Anim rest pose holds them so); other parameters rest at zero."""
    def upper_arms(pose):
        _, joints = model_points(pose, DEFAULT_CENTRES, np.zeros(0, np.int64), np.zeros((0, 3)))
        bones = [joints[JOINT_INDEX[f"{s}_elbow"]] - joints[JOINT_INDEX[f"{s}_shoulder"]]
                 for s in "lr"]
        return [b / np.linalg.norm(b) for b in bones]

    upright = upper_arms(np.zeros(P))
    flex = [FIT_BAPS.index(BAP_BY_NAME[f"{s}_shoulder_flexion"].id) for s in "lr"]
    for root, vl5, vt1 in ((0.0, 0.0, 0.3), (0.1, -0.15, 0.3), (-0.2, 0.1, -0.1)):
        x = _tilts(root, vl5, vt1)
        rest = hanging_rest(x)
        assert np.count_nonzero(np.delete(rest, flex)) == 0
        for a, b in zip(upper_arms(x + rest), upright, strict=True):
            assert_allclose(a, b, atol=1e-9)
        for a, b in zip(upper_arms(x), upright, strict=True):
            assert np.arccos(np.clip(a @ b, -1, 1)) == pytest.approx(abs(root - vl5 - vt1),
                                                                     abs=1e-4)


def test_a_held_arm_relaxes_to_hang_under_a_leaning_torso():
    """A walker leaning 0.3 rad at vt1 whose right arm's points are lost (no gait prior): the
    held shoulder relaxes from its last flexion towards the hanging rest (-0.3), not towards
    zero (along the torso)."""
    body = synthetic_body()
    poses = walk(25)
    lean = _tilts(0.0, 0.0, 0.3)
    tilt = np.flatnonzero(lean)
    poses[:, FIT_BAPS.index(BAP_BY_NAME["HumanoidRoot_rt_body_tilt"].id)] = 0.0
    poses[:, FIT_BAPS.index(BAP_BY_NAME["vl5tilt"].id)] = 0.0
    poses[:, tilt] = 0.3
    flex = FIT_BAPS.index(BAP_BY_NAME["r_shoulder_flexion"].id)
    poses[:, flex] = 0.5
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    hidden = _points_of(body, "r_shoulder", "r_elbow", "r_wrist")
    fitted = _fit_hiding(body, poses, points, hidden, 2, gait_half_period=None)
    rest = hanging_rest(fitted[-1])[flex]
    assert rest == pytest.approx(-0.3, abs=0.01)  # the fit keeps the lean it sees
    assert abs(fitted[-1, flex] - rest) < 0.15 * (0.5 - rest)
    assert fitted[-1, flex] < -0.2


@pytest.fixture(scope="module")
def walk_02_01(pytestconfig):
    from encoder.studio import StudioConfig, load_or_render

    clip = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "02_01.bvh"
    if not clip.exists():
        pytest.skip("../shared/data/mocap/02_01.bvh missing")
    return load_or_render(StudioConfig(frames=16, bvh=str(clip)),
                          pytestconfig.cache.mkdir("bapcast-studio"))


def test_the_body_estimate_and_the_fit_keep_the_subjects_lean(walk_02_01, monkeypatch):
    """02_01's subject leans 16 degrees at vt1 (the CMU walks, retargeted, 17-18). Its true
    key points with every pelvis point hidden (the spine then gets SPINE_PRIOR, lest root and
    spine trade tilts): the window's posture ties and the fit's prior towards the window's
    posture keep the lean (window 18.7 degrees, the next six frames 17.7, against 16.0 and
    15.4), where the rest pose's pull took it to 4.4 and 3.7."""
    from encoder import fit
    from encoder.service import part_joints

    seq = walk_02_01
    _kp, ids, parts, _start = seq.keypoints()
    pts = seq.points[:, ids].copy()
    joints = part_joints(parts)
    pj = np.array([JOINT_INDEX[j] for j in joints])
    pts[:, np.isin(pj, [JOINT_INDEX["HumanoidRoot"], JOINT_INDEX["sacroiliac"]])] = np.nan
    vt1 = FIT_BAPS.index(BAP_BY_NAME["vt1tilt"].id)
    true = np.degrees(seq.bap_values[:, BAP_BY_NAME["vt1tilt"].id - 1])

    def lean():
        body, params = estimate_body(pts[:10], joints, parts, viewpoint=seq.rig.viewpoint)
        fitter = PoseFitter(body, fps=seq.fps)
        fitter.reset(params[-1], history=(params, pts[:10]))
        later = np.array([fitter.fit(pts[t]) for t in range(10, 16)])
        return (np.degrees(params[:, vt1].mean()) - true[:10].mean(),
                np.degrees(later[:, vt1].mean()) - true[10:16].mean())

    assert true.mean() > 14
    window, later = lean()
    assert abs(window) < 4 and abs(later) < 4, (window, later)
    monkeypatch.setattr(fit, "WINDOW_POSTURE", False)
    monkeypatch.setattr(fit, "POSTURE_PRIOR", False)
    window, later = lean()
    assert window < -8 and later < -8, (window, later)


@pytest.mark.parametrize("moves_on", [True, False])
def test_a_runner_seen_by_a_few_points_is_not_held_back(monkeypatch, moves_on):
    """A body running at 3.5 m/s (14 cm a frame at 25 fps) and seen by three points on its
    pelvis and torso: the smoothness term holds the root's translation to its constant-velocity
    prediction (:data:`encoder.fit.ROOT_MOVES_ON`), so the fit keeps up with it (measured:
    the root 0.13 mm off at worst); held to the last frame's place instead it lags behind by
    the share of the step the smoothness weighs against three points' data (4.6 mm; through
    tracking, with noisy points the fit's outlier test thins, 09_01's runner fell 0.65 m
    behind as it left the view)."""
    import encoder.fit as fit_module

    monkeypatch.setattr(fit_module, "ROOT_MOVES_ON", moves_on)
    body = synthetic_body()
    poses = np.tile(walk(1)[0], (12, 1))
    poses[:, 2] = 0.14 * np.arange(12)  # forwards, 14 cm a frame
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    few = np.flatnonzero(np.isin(body.point_joint, [JOINT_INDEX["HumanoidRoot"],
                                                    JOINT_INDEX["vl5"]]))[:3]
    # The smoothness as strong as before SMOOTH_TRANSLATION (0.3), so the lag shows plainly.
    fitter = PoseFitter(body, smooth_translation=0.3)
    fitter.reset(poses[0])
    fitter.fit(points[1])  # every point: the velocity is known from here on
    lag = []
    for p, x_true in zip(points[2:], poses[2:]):
        seen = np.full_like(p, np.nan)
        seen[few] = p[few]
        x = fitter.fit(seen)
        lag.append(abs(x[2] - x_true[2]))
    if moves_on:
        assert max(lag) < 0.001
    else:
        assert max(lag) > 0.003


@pytest.mark.parametrize("half", [9, 16])
def test_the_gait_prior_learns_the_subjects_half_stride(half):
    """A run's half stride is shorter than a walk's (the CMU runs: 9 frames at 25 fps against
    13): from the zero crossings of the hips' flexion difference while both legs are seen,
    the gait prior's delay becomes the subject's (:data:`encoder.fit.GAIT_ADAPT`), and a left
    knee lost afterwards takes the right knee's value of that many frames before."""
    body = synthetic_body()
    poses = _symmetric_walk(60, half)
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    legs = _points_of(body, "l_knee", "l_ankle")
    lost = 45
    knees = _fit_hiding(body, poses, points, legs, lost)[:, KNEES]
    fitter = PoseFitter(body)
    fitter.reset(poses[0])
    for p in points[1:lost]:
        fitter.fit(p)
    assert fitter._half == half
    t = np.arange(lost + 2, 60)  # a frame or two after the loss, the prior holds the knee
    assert_allclose(knees[t, 0], GAIN * knees[t - half, 1], atol=0.02)


@pytest.mark.parametrize("speed, bent", [(3.5, True), (1.4, False)])
def test_a_runners_held_elbow_relaxes_bent(speed, bent):
    """A body moving forwards at ``speed`` m/s whose right forearm's and hand's points are lost
    (no gait prior): running (the root's median speed over the last frames above
    :data:`encoder.fit.RUN_SPEED_M_S`) the held elbow relaxes towards
    :data:`encoder.fit.RUN_ELBOW_DEG`, as a runner carries the arm; walking, towards the
    straight rest arm as before."""
    from encoder.fit import RUN_ELBOW_DEG, RUN_SPEED_M_S

    body = synthetic_body()
    poses = walk(30)
    poses[:, 2] = speed * np.arange(30) / 25.0
    elbow = FIT_BAPS.index(BAP_BY_NAME["r_elbow_flexion"].id)
    poses[:, elbow] = 0.8
    points, _ = model_points(poses, body.centres, body.point_joint, body.offsets)
    hidden = _points_of(body, "r_elbow", "r_wrist")
    assert hidden.size
    fitter = PoseFitter(body, gait_half_period=None)
    fitter.reset(poses[0])
    assert not fitter.running()  # nothing fitted yet: no speed
    for t in range(1, 30):
        p = points[t].copy()
        if t >= 4:
            p[hidden] = np.nan
        x = fitter.fit(p)
    assert fitter.running() == (speed > RUN_SPEED_M_S) == bent
    target = np.radians(RUN_ELBOW_DEG) if bent else 0.0
    assert abs(x[elbow] - target) < 0.1 * abs(0.8 - target)  # 25 frames held: nearly there
    # The window's poses tell it at once.
    again = PoseFitter(body, gait_half_period=None)
    again.reset(poses[9], history=(poses[:10], points[:10]))
    assert again.running() == bent


def test_a_runners_window_bends_the_elbows_no_point_moves():
    """The body estimate's window of a runner (root 3.5 m/s): in the frames where no seen
    point moves the right elbow (its forearm's and hand's points unseen) that elbow is bent to
    RUN_ELBOW_DEG, in the frames that see them it is left as solved, and the left elbow, seen
    throughout, too; a walker's window (1.4 m/s) is left as it is."""
    from encoder.fit import RUN_ELBOW_DEG, _bend_runners_elbows

    body = synthetic_body()
    W = 8
    r_elbow = FIT_BAPS.index(BAP_BY_NAME["r_elbow_flexion"].id)
    l_elbow = FIT_BAPS.index(BAP_BY_NAME["l_elbow_flexion"].id)
    forearm = np.isin(body.point_joint, [JOINT_INDEX["r_elbow"], JOINT_INDEX["r_wrist"]])
    assert forearm.any()
    seen = np.ones((W, len(body.point_joint)), bool)
    seen[:5, forearm] = False  # the first five frames do not see the right forearm
    for speed, bent in ((3.5, True), (1.4, False)):
        params = walk(W)
        params[:, 2] = speed * np.arange(W) / 25.0
        out = _bend_runners_elbows(params, body.point_joint, seen, 25.0)
        if bent:
            assert_allclose(out[:5, r_elbow], np.radians(RUN_ELBOW_DEG))
            assert_array_equal(out[5:], params[5:])
            assert_array_equal(np.delete(out, r_elbow, axis=1), np.delete(params, r_elbow, axis=1))
            assert_array_equal(out[:, l_elbow], params[:, l_elbow])
        else:
            assert_array_equal(out, params)
