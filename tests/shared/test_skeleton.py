"""Forward kinematics, BAP <-> rotation conversions and skinning against hand-worked poses."""

import numpy as np
import trimesh
from numpy.testing import assert_allclose

from protocol.bap_table import BAP_BY_NAME, BAPS, NUM_BAPS
from shared.body import build_body, skin
from shared.skeleton import (
    DEFAULT_CENTRES,
    END_SITES,
    JOINT_INDEX,
    SKELETON_BAP_IDS,
    baps_to_pose,
    baps_to_pose_batch,
    end_site_positions,
    forward_kinematics,
    pose_to_baps,
)


def _pose(**angles_deg):
    v = np.zeros(NUM_BAPS)
    for name, deg in angles_deg.items():
        v[BAP_BY_NAME[name].id - 1] = np.radians(deg) / 1e-5
    return baps_to_pose(v)


def _pos(rots, trans, joint):
    pos, _ = forward_kinematics(rots, trans)
    return pos[JOINT_INDEX[joint]]


def test_bap_table_has_296_baps_in_24_groups():
    assert len(BAPS) == 296 and [b.id for b in BAPS] == list(range(1, 297))
    assert BAPS[0].name == "sacroiliac_tilt" and BAPS[185].name == "HumanoidRoot_rt_body_tilt"
    assert {b.group for b in BAPS} == set(range(1, 25))
    assert BAP_BY_NAME["l_shoulder_flexion"].step == 64 and BAP_BY_NAME["l_hip_twisting"].step == 256


def test_rest_pose_reproduces_centres():
    rots = np.tile(np.eye(3), (len(DEFAULT_CENTRES), 1, 1))
    pos, _glob = forward_kinematics(rots, np.zeros(3))
    assert_allclose(pos, DEFAULT_CENTRES, atol=1e-12)


def test_knee_flexion_90_degrees_moves_ankle_behind_knee():
    rots, t = _pose(l_knee_flexion=90)
    knee, ankle = _pos(rots, t, "l_knee"), _pos(rots, t, "l_ankle")
    shank = np.linalg.norm(DEFAULT_CENTRES[JOINT_INDEX["l_ankle"]] - DEFAULT_CENTRES[JOINT_INDEX["l_knee"]])
    # Hand-worked: a +90 deg rotation about X maps the rest shank (dx, dy, dz) to (dx, -dz, dy),
    # so the shank that hung down now points backwards (-Z).
    rest = DEFAULT_CENTRES[JOINT_INDEX["l_ankle"]] - DEFAULT_CENTRES[JOINT_INDEX["l_knee"]]
    d = ankle - knee
    assert_allclose(d, [rest[0], -rest[2], rest[1]], atol=1e-12)
    assert d[2] < -0.4 and abs(np.linalg.norm(d) - shank) < 1e-12


def test_end_sites_at_rest_and_with_their_joints():
    """At rest the end sites are END_SITES' points; a 90-degree knee flexion swings the toe
    with the ankle (hand-worked as the ankle above), and a body carries them with its
    joints' centres."""
    rots = np.tile(np.eye(3), (len(DEFAULT_CENTRES), 1, 1))
    pos, glob = forward_kinematics(rots, np.zeros(3))
    assert_allclose(end_site_positions(pos, glob), [p for _, p in END_SITES.values()],
                    atol=1e-12)
    rots, t = _pose(l_knee_flexion=90)
    pos, glob = forward_kinematics(rots, t)
    toe = end_site_positions(pos, glob)[list(END_SITES).index("l_toe")]
    knee = DEFAULT_CENTRES[JOINT_INDEX["l_knee"]]
    rest = np.asarray(END_SITES["l_toe"][1]) - knee
    assert_allclose(toe - knee, [rest[0], -rest[2], rest[1]], atol=1e-12)
    moved = DEFAULT_CENTRES + [0.0, 0.1, 0.0]  # the whole body 10 cm higher
    pos, glob = forward_kinematics(np.tile(np.eye(3), (len(moved), 1, 1)), np.zeros(3), moved)
    batch = end_site_positions(pos[None].repeat(2, 0), glob[None].repeat(2, 0))
    assert batch.shape == (2, 5, 3)
    assert_allclose(batch[1], [np.add(p, [0, 0.1, 0]) for _, p in END_SITES.values()],
                    atol=1e-12)


def test_hip_abduction_moves_each_leg_outwards():
    for side, sign in (("l_", 1), ("r_", -1)):
        rots, t = _pose(**{side + "hip_abduct": 30})
        hip, knee = _pos(rots, t, side + "hip"), _pos(rots, t, side + "knee")
        rest = DEFAULT_CENTRES[JOINT_INDEX[side + "knee"]] - DEFAULT_CENTRES[JOINT_INDEX[side + "hip"]]
        assert sign * ((knee - hip)[0] - rest[0]) > 0.15


def test_root_turn_90_degrees_faces_plus_x():
    rots, t = _pose(HumanoidRoot_rt_body_turn=90)
    # The left hip (at +X) swings to -Z; the body's front (+Z) turns to +X.
    lhip = _pos(rots, t, "l_hip") - DEFAULT_CENTRES[0]
    rest = DEFAULT_CENTRES[JOINT_INDEX["l_hip"]] - DEFAULT_CENTRES[0]
    assert_allclose(lhip, [rest[2], rest[1], -rest[0]], atol=1e-12)


def test_bap_pose_round_trip_random_poses():
    rng = np.random.default_rng(3)
    ids = np.array(SKELETON_BAP_IDS) - 1
    for _ in range(20):
        v = np.zeros(NUM_BAPS)
        v[ids] = rng.uniform(-0.6, 0.6, ids.size) / 1e-5
        rots, t = baps_to_pose(v)
        v2, mask = pose_to_baps(rots, t)
        assert_allclose(v2[mask], v[mask], atol=1e-6)
        rb, _tb = baps_to_pose_batch(v[None] * 1e-5)
        assert_allclose(rb[0], rots, atol=1e-12)


def test_body_mesh_is_closed_and_skins_rigidly():
    body = build_body()
    mesh = trimesh.Trimesh(body.vertices, body.merge[body.faces], process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0.05
    assert_allclose(body.weights.sum(axis=1), 1.0, atol=1e-12)
    # A whole-body rotation and translation moves every vertex rigidly.
    rots, t = _pose(HumanoidRoot_rt_body_turn=40)
    t = t + [0.3, 0.0, -0.2]
    pos, glob = forward_kinematics(rots, t)
    v = skin(body, pos, glob)
    R = rots[0]
    expected = (body.vertices - DEFAULT_CENTRES[0]) @ R.T + DEFAULT_CENTRES[0] + t
    assert_allclose(v, expected, atol=1e-12)


def test_skinning_hand_computed_elbow():
    body = build_body()
    rots, t = _pose(l_elbow_flexion=90)
    pos, glob = forward_kinematics(rots, t)
    v = skin(body, pos, glob)
    # A vertex skinned only to l_elbow rotates about the elbow centre by the elbow's rotation.
    j = JOINT_INDEX["l_elbow"]
    only = np.flatnonzero(body.weights[:, j] > 0.999999)
    c = DEFAULT_CENTRES[j]
    expected = (body.vertices[only] - c) @ glob[j].T + pos[j]
    assert_allclose(v[only], expected, atol=1e-12)
    assert np.all(v[only, 2] - pos[j, 2] > -0.05)  # the forearm now points forwards
