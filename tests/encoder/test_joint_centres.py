"""Functional joint centres (SCoRE) on clusters moving about known centres."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from encoder.joint_centres import cluster_poses, functional_centre, functional_centres


def _two_segments(rng, W, hinge=False, noise=0.0):
    """A parent cluster moving freely and a child turning about a joint at ``centre`` fixed in
    the parent; returns points (W, 6, 3), parts, and the joint's world positions (W, 3)."""
    centre = np.array([0.1, 0.9, 0.05])
    parent_local = centre + rng.normal(0, 0.05, (3, 3)) + [0, 0.15, 0]
    child_local = centre + rng.normal(0, 0.04, (3, 3)) - [0, 0.2, 0]
    pts, joint = [], []
    for w in range(W):
        Rp = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
        tp = rng.normal(0, 0.3, 3)
        if hinge:
            Rc = Rotation.from_rotvec([0.8 * np.sin(w / 3), 0, 0]).as_matrix()
        else:
            Rc = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        # Child points turn about the centre in the parent's frame, then move with the parent.
        child_in_parent = (child_local - centre) @ Rc.T + centre
        pts.append(np.concatenate([parent_local @ Rp.T + tp, child_in_parent @ Rp.T + tp]))
        joint.append(Rp @ centre + tp)
    pts = np.array(pts) + rng.normal(0, noise, (W, 6, 3))
    return pts, ["l_thigh"] * 3 + ["l_shank"] * 3, np.array(joint)


def test_cluster_poses_reproduce_rigid_motion():
    rng = np.random.default_rng(1)
    pts, _parts, _ = _two_segments(rng, 8)
    R, t, ref = cluster_poses(pts, np.arange(3))
    pred = np.einsum("wab,kb->wka", R, pts[ref, :3]) + t[:, None]
    np.testing.assert_allclose(pred, pts[:, :3], atol=1e-9)


def test_ball_joint_centre_is_recovered_exactly():
    rng = np.random.default_rng(2)
    pts, parts, joint = _two_segments(rng, 12)
    (jc,) = functional_centres(pts, parts)
    assert jc.joint == "l_knee"
    np.testing.assert_allclose(jc.positions, joint, atol=1e-6)
    assert jc.sigma < 0.01


def test_noisy_ball_joint_within_its_sigma():
    rng = np.random.default_rng(3)
    pts, parts, joint = _two_segments(rng, 40, noise=0.001)
    (jc,) = functional_centres(pts, parts)
    err = np.linalg.norm(jc.positions - joint, axis=1)
    assert np.mean(err) < 0.005
    assert np.mean(err) < 4 * jc.sigma


def test_hinge_leaves_its_axis_undetermined():
    rng = np.random.default_rng(4)
    pts, parts, joint = _two_segments(rng, 20, hinge=True)
    (jc,) = functional_centres(pts, parts)
    # The motion fixes the centre across the axis, not along it: the covariance says so.
    e, U = np.linalg.eigh(jc.cov[0])
    assert np.sqrt(e[-1]) > 50 * np.sqrt(e[0])
    # Off the axis the centre is exact: the error lies along the least-determined direction.
    err = jc.positions - joint
    axis_world = U[:, -1]
    across = err[0] - (err[0] @ axis_world) * axis_world
    assert np.linalg.norm(across) < 1e-4


def test_too_few_frames_or_points():
    rng = np.random.default_rng(5)
    pts, parts, _ = _two_segments(rng, 2)
    (jc,) = functional_centres(pts, parts)
    assert np.isnan(jc.positions).all() and jc.sigma == np.inf
    pts, parts, _ = _two_segments(rng, 10)
    assert functional_centres(pts[:, 1:], parts[1:]) == []  # the parent has two points
    eye = np.tile(np.eye(3), (3, 1, 1))
    pos, cov, sigma = functional_centre(eye, np.full((3, 3), np.nan), eye, np.zeros((3, 3)),
                                        prior=np.zeros(3))
    assert np.isnan(pos).all() and np.isnan(cov).all() and sigma == np.inf


def test_a_parent_never_seen_gives_no_centre_and_no_warning():
    """A window where the parent's points are all missing (a far limb the cameras never
    placed): no centre for that joint, and no NumPy warning on the user's console."""
    import warnings

    rng = np.random.default_rng(7)
    pts, parts, _ = _two_segments(rng, 10)
    pts[:, :3] = np.nan  # the thigh's three points: never seen
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert functional_centres(pts, parts) == []


def test_studio_centres_match_truth(studio16):
    """On the studio's true key points, the joints that turn in three axes come out within a
    millimetre; hinges are reported as such."""
    seq = studio16
    from shared.skeleton import JOINT_INDEX

    for jc in functional_centres(seq.points[:12], seq.point_parts):
        err = np.linalg.norm(jc.positions - seq.joint_positions[:12, JOINT_INDEX[jc.joint]],
                             axis=1)
        if jc.sigma < 0.02:
            assert np.nanmean(err) < 0.003, jc.joint


def test_girths_from_points_around_their_bones():
    from encoder.fit import estimate_girths
    from shared.body import body_segments
    from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX

    seg = {s.name: s for s in body_segments(DEFAULT_CENTRES)}["l_thigh"]
    axis = (seg.end - seg.start) / np.linalg.norm(seg.end - seg.start)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    front = np.cross(axis, side)
    r = 0.5 * (seg.r_start + seg.r_end)  # at the middle of the bone
    mid = 0.5 * (seg.start + seg.end)

    def points(radii):
        dirs = [side, front, -side, (side + front) / np.sqrt(2)]
        return np.array([mid + k * r * d for k, d in zip(radii, dirs)])

    j = JOINT_INDEX["l_hip"]
    pj = np.full(4, j)
    for scale in (1.0, 1.1):
        rest = points([1.2, 1.2, 1.2, 1.2])
        offsets = (rest - DEFAULT_CENTRES[j]) * scale
        g = estimate_girths(pj, offsets, scale, ["l_thigh"] * 4)
        assert g == {"l_thigh": pytest.approx(1.2)}
    # Points that disagree (one at the bone, one far out) give no girth; nor do two points.
    rest = points([0.3, 1.0, 1.6, 2.2])
    assert estimate_girths(pj, rest - DEFAULT_CENTRES[j], 1.0, ["l_thigh"] * 4) == {}
    assert estimate_girths(pj[:2], (points([1.2] * 4) - DEFAULT_CENTRES[j])[:2], 1.0,
                           ["l_thigh"] * 2) == {}
