"""Self-occlusion from the skeleton: hand-worked rays, and the studio's rendered truth."""

from __future__ import annotations

import numpy as np
import pytest

from encoder.occlusion import BodySpheres, occluded_views, segment_index
from shared.body import SEGMENT_NAMES
from shared.camera import Camera
from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX, forward_kinematics


def _camera_at(z: float) -> Camera:
    """A camera on the z axis at ``z`` looking towards the origin (down -z)."""
    R = np.diag([-1.0, 1.0, -1.0])  # x flips so that R stays a rotation
    return Camera("c", np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]]), np.zeros(5), R,
                  -R @ np.array([0.0, 0.0, z]), (640, 480))


def _rest():
    spheres = BodySpheres.build(DEFAULT_CENTRES)
    J = len(DEFAULT_CENTRES)
    pos, glob = forward_kinematics(np.tile(np.eye(3), (J, 1, 1)), np.zeros(3), DEFAULT_CENTRES)
    return spheres, spheres.posed(pos, glob)


def test_spheres_cover_each_capsule_at_its_radius():
    spheres, centres = _rest()
    assert set(spheres.segment.tolist()) == set(range(len(SEGMENT_NAMES)))
    thigh = SEGMENT_NAMES.index("l_thigh")
    sel = spheres.segment == thigh
    hip, knee = DEFAULT_CENTRES[JOINT_INDEX["l_hip"]], DEFAULT_CENTRES[JOINT_INDEX["l_knee"]]
    assert np.allclose(centres[sel][0], hip) and np.allclose(centres[sel][-1], knee)
    gaps = np.linalg.norm(np.diff(centres[sel], axis=0), axis=1)
    assert gaps.max() <= 0.25 * spheres.radii[sel].min() + 1e-12
    # Unposed (identity rotations, no translation) the posed centres are the rest ones.
    assert np.allclose(centres, spheres.centres)


def test_a_point_behind_the_thigh_is_hidden_and_one_in_front_is_not():
    spheres, centres = _rest()
    knee = DEFAULT_CENTRES[JOINT_INDEX["l_knee"]]
    hip = DEFAULT_CENTRES[JOINT_INDEX["l_hip"]]
    mid = 0.5 * (knee + hip)
    cam = _camera_at(4.0)  # in front of the body (+z)
    behind = mid + [0, 0, -0.2]  # 20 cm behind the thigh's axis
    in_front = mid + [0, 0, 0.2]
    beside = mid + [0.3, 0, -0.2]  # off to the side: the ray misses the thigh
    pts = np.array([behind, in_front, beside, [np.nan] * 3])
    own = segment_index(["r_hand", "r_hand", "r_hand", "r_hand"])
    occ = occluded_views([cam], pts, own, spheres, centres)
    assert occ.tolist() == [[True, False, False, False]]
    # Seen from behind, the hidden one is the point in front.
    back = Camera("b", cam.K, cam.dist, np.diag([1.0, 1.0, 1.0]),
                  -np.array([0.0, 0.0, -4.0]), cam.size)
    assert occluded_views([back], pts, own, spheres, centres).tolist() == [
        [False, True, False, False]]


def test_own_segment_located_and_margin_rules():
    spheres, centres = _rest()
    knee = DEFAULT_CENTRES[JOINT_INDEX["l_knee"]]
    hip = DEFAULT_CENTRES[JOINT_INDEX["l_hip"]]
    mid = 0.5 * (knee + hip)
    cam = _camera_at(4.0)
    # A point on the back of the thigh's surface, labelled as a thigh point.
    r = spheres.radii[spheres.segment == SEGMENT_NAMES.index("l_thigh")].mean()
    back = mid + [0, 0, -r]
    own = segment_index(["l_thigh"])
    assert not occluded_views([cam], back[None], own, spheres, centres)[0, 0]
    assert occluded_views([cam], back[None], own, spheres, centres, own_hides=True)[0, 0]
    # A point just inside the surface's front is not hidden (the margin).
    front = mid + [0, 0, r - 0.01]
    other = segment_index(["r_hand"])
    assert not occluded_views([cam], front[None], other, spheres, centres)[0, 0]
    # A segment placed by priors alone hides nothing.
    located = np.ones(len(DEFAULT_CENTRES), bool)
    located[JOINT_INDEX["l_hip"]] = False
    pts = (mid + [0, 0, -0.2])[None]
    assert occluded_views([cam], pts, other, spheres, centres)[0, 0]
    assert not occluded_views([cam], pts, other, spheres, centres, located=located)[0, 0]


def test_segment_index_of_unknown_parts():
    assert segment_index(["l_thigh", "unknown", "head"]).tolist() == [
        SEGMENT_NAMES.index("l_thigh"), -1, SEGMENT_NAMES.index("head")]


def test_the_true_pose_predicts_the_studios_rendered_visibility(studio16):
    """With the studio's true pose and body, the model's hidden views agree with the
    renderer's depth test: most hidden in-image views found, few seen ones called hidden."""
    seq = studio16
    _, glob = forward_kinematics(seq.joint_rotations, np.zeros((len(seq.images), 3)),
                                 seq.centres)
    spheres = BodySpheres.build(seq.centres)
    own = segment_index(seq.point_parts)
    found = hidden = wrong = seen = 0
    for i in range(len(seq.images)):
        occ = occluded_views(seq.rig.cameras, seq.points[i], own, spheres,
                             spheres.posed(seq.joint_positions[i], glob[i]), own_hides=True)
        uv = seq.projections[i]
        inside = np.stack([(uv[c, :, 0] >= 2) & (uv[c, :, 0] < cam.size[0] - 2)
                           & (uv[c, :, 1] >= 2) & (uv[c, :, 1] < cam.size[1] - 2)
                           for c, cam in enumerate(seq.rig.cameras)])
        h = inside & ~seq.visible[i]
        found += (occ & h).sum()
        hidden += h.sum()
        wrong += (occ & inside & seq.visible[i]).sum()
        seen += (inside & seq.visible[i]).sum()
    assert hidden > 100
    assert found / hidden > 0.95  # 699 of 700
    assert wrong / seen < 0.08  # 5.4 %: grazing views the renderer's 2 cm depth test keeps


def test_bad_shapes_raise():
    spheres, _ = _rest()
    with pytest.raises(ValueError):
        spheres.posed(np.zeros((3, 3)), np.zeros((3, 3, 3)))
