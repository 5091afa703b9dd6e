"""The H-Anim skeleton: joints, default centres, forward kinematics and BAP <-> rotation conversion.

Frame: H-Anim's, +X the humanoid's left, +Y up, +Z front, metres. In the rest pose every joint's
frame is parallel to the world frame (H-Anim's convention), so a joint's local rotation acts about
the joint centre in axes aligned with the rest pose. Arrays with a leading ``...`` hold any number
of poses (frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from protocol.bap_table import BAPS, NUM_BAPS, ROTATION_UNIT, TRANSLATION_UNIT, baps_of_joint


@dataclass(frozen=True, slots=True)
class Joint:
    name: str
    parent: str | None
    centre: tuple[float, float, float]


def _mirror(c: tuple[float, float, float]) -> tuple[float, float, float]:
    return (-c[0], c[1], c[2])


# Default centres: H-Anim 200x LOA3 (Beitler after Badler), height 1.75 m; right side mirrored.
_LEFT = {
    "hip": ("sacroiliac", (0.0961, 0.9124, -0.0001)),
    "knee": ("hip", (0.1040, 0.4867, 0.0308)),
    "ankle": ("knee", (0.1101, 0.0656, -0.0736)),
    "shoulder": ("vt1", (0.2029, 1.4376, -0.0387)),
    "elbow": ("shoulder", (0.2014, 1.1357, -0.0682)),
    "wrist": ("elbow", (0.1984, 0.8663, -0.0583)),
}


def _default_joints() -> tuple[Joint, ...]:
    joints = [
        Joint("HumanoidRoot", None, (0.0, 0.824, 0.0277)),
        Joint("sacroiliac", "HumanoidRoot", (0.0, 0.9149, 0.0016)),
        Joint("vl5", "HumanoidRoot", (0.0028, 1.0568, -0.0776)),
        Joint("vt1", "vl5", (0.0065, 1.4951, -0.0387)),
        Joint("skullbase", "vt1", (0.0044, 1.6209, 0.0236)),
    ]
    for side in ("l_", "r_"):
        for base, (parent, centre) in _LEFT.items():
            parent_name = parent if parent in ("sacroiliac", "vt1") else side + parent
            joints.append(Joint(side + base, parent_name,
                                centre if side == "l_" else _mirror(centre)))
    return tuple(joints)


JOINTS: tuple[Joint, ...] = _default_joints()
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}
PARENTS: np.ndarray = np.array([-1 if j.parent is None else JOINT_INDEX[j.parent] for j in JOINTS])
DEFAULT_CENTRES: np.ndarray = np.array([j.centre for j in JOINTS], dtype=float)

# End sites for the body surface (rest pose), attached to the joint whose segment they end.
END_SITES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "head_top": ("skullbase", (0.0044, 1.7504, 0.0100)),
    "l_hand_tip": ("l_wrist", (0.1984, 0.6900, -0.0500)),
    "r_hand_tip": ("r_wrist", (-0.1984, 0.6900, -0.0500)),
    "l_toe": ("l_ankle", (0.1086, 0.0300, 0.1400)),
    "r_toe": ("r_ankle", (-0.1086, 0.0300, 0.1400)),
}

#: Standing height (m) of the default body: the top of the head in the rest pose.
DEFAULT_HEIGHT: float = END_SITES["head_top"][1][1]

_EULER_ROOT = "YXZ"  # body turn, then tilt, then roll
_EULER_JOINT = "XZY"  # flexion/tilt, then abduction/roll, then twisting/torsion (about the bone)


def _euler_order(joint: str) -> str:
    return _EULER_ROOT if joint == "HumanoidRoot" else _EULER_JOINT


def forward_kinematics(local_rotations: np.ndarray, root_translation: np.ndarray,
                       centres: np.ndarray = DEFAULT_CENTRES) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions and rotations.

    Parameters
    ----------
    local_rotations : ndarray of shape (..., J, 3, 3)
        Each joint's rotation relative to its parent, about its centre, in rest-pose axes.
    root_translation : ndarray of shape (..., 3)
        Displacement of HumanoidRoot from its rest centre, metres.
    centres : ndarray of shape (J, 3)
        Rest-pose joint centres (the body's BDP).

    Returns
    -------
    positions : ndarray of shape (..., J, 3)
    global_rotations : ndarray of shape (..., J, 3, 3)
    """
    local_rotations = np.asarray(local_rotations, dtype=float)
    n = len(JOINTS)
    if local_rotations.shape[-3:] != (n, 3, 3):
        raise ValueError(f"local_rotations must have shape (..., {n}, 3, 3), "
                         f"got {local_rotations.shape}")
    centres = np.asarray(centres, dtype=float)
    glob = np.empty_like(local_rotations)
    pos = np.empty(local_rotations.shape[:-3] + (n, 3))
    glob[..., 0, :, :] = local_rotations[..., 0, :, :]
    pos[..., 0, :] = centres[0] + np.asarray(root_translation, dtype=float)
    for j in range(1, n):
        p = PARENTS[j]
        glob[..., j, :, :] = glob[..., p, :, :] @ local_rotations[..., j, :, :]
        pos[..., j, :] = pos[..., p, :] + np.einsum("...ab,b->...a", glob[..., p, :, :],
                                                    centres[j] - centres[p])
    return pos, glob


def pose_to_baps(local_rotations: np.ndarray, root_translation: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """BAP values (float, BAP units) and the mask of BAPs this skeleton sets.

    Parameters
    ----------
    local_rotations : ndarray of shape (J, 3, 3)
    root_translation : ndarray of shape (3,)

    Returns
    -------
    values : ndarray of shape (296,), float, in BAP units (1e-5 rad, 1e-5 m)
    mask : ndarray of shape (296,), bool
    """
    values = np.zeros(NUM_BAPS)
    mask = np.zeros(NUM_BAPS, dtype=bool)
    for j, name in enumerate(JOINT_NAMES):
        order = _euler_order(name)
        angles = Rotation.from_matrix(local_rotations[j]).as_euler(order)
        per_axis = {"XYZ".index(ax): a for ax, a in zip(order, angles)}
        for b in baps_of_joint(name):
            if b.kind == "rotation":
                values[b.id - 1] = per_axis[b.axis] * b.sign / ROTATION_UNIT
                mask[b.id - 1] = True
            elif b.kind == "translation":
                values[b.id - 1] = root_translation[b.axis] * b.sign / TRANSLATION_UNIT
                mask[b.id - 1] = True
    return values, mask


def baps_to_pose(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (J, 3, 3) and root translation (3,) from BAP values (296,) in BAP units.

    BAPs of joints this skeleton lacks (fingers, vertebrae other than vl5 and vt1) are ignored.
    """
    values = np.asarray(values, dtype=float)
    if values.shape != (NUM_BAPS,):
        raise ValueError(f"values must have shape ({NUM_BAPS},), got {values.shape}")
    rots = np.empty((len(JOINTS), 3, 3))
    translation = np.zeros(3)
    for j, name in enumerate(JOINT_NAMES):
        order = _euler_order(name)
        per_axis = [0.0, 0.0, 0.0]
        for b in baps_of_joint(name):
            if b.kind == "rotation":
                per_axis[b.axis] = values[b.id - 1] * b.sign * ROTATION_UNIT
            elif b.kind == "translation":
                translation[b.axis] = values[b.id - 1] * b.sign * TRANSLATION_UNIT
        rots[j] = Rotation.from_euler(order, [per_axis["XYZ".index(ax)]
                                              for ax in order]).as_matrix()
    return rots, translation


def joint_dof_axes(joint: str) -> tuple[int, ...]:
    """Rotation axes (0 X, 1 Y, 2 Z) the BAP set gives one joint, in its Euler order."""
    axes = {b.axis for b in baps_of_joint(joint) if b.kind == "rotation"}
    return tuple("XYZ".index(ax) for ax in _euler_order(joint) if "XYZ".index(ax) in axes)


def euler_to_rotation(joint: str, angles_xyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of one joint from its angles about X, Y, Z (radians), composed in
    the joint's Euler order."""
    order = _euler_order(joint)
    return Rotation.from_euler(order, [angles_xyz["XYZ".index(ax)] for ax in order]).as_matrix()


def project_to_bap_space(local_rotations: np.ndarray, root_translation: np.ndarray
                         ) -> np.ndarray:
    """The nearest pose the BAP set can express (drops e.g. a knee's abduction)."""
    values, _ = pose_to_baps(local_rotations, root_translation)
    rots, _ = baps_to_pose(values)
    return rots


# The BAP ids this skeleton can carry.
SKELETON_BAP_IDS: tuple[int, ...] = tuple(
    b.id for b in BAPS if b.joint in JOINT_INDEX and b.kind in ("rotation", "translation"))


def _elementary(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about one coordinate axis by ``angle`` (...) radians."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _joint_bap_table() -> list[tuple[int, str, list[tuple[int, int, int]]]]:
    """Per joint: index, Euler order and [(axis, bap index, sign)] in that order."""
    table = []
    for j, name in enumerate(JOINT_NAMES):
        by_axis = {b.axis: (b.id - 1, b.sign) for b in baps_of_joint(name) if b.kind == "rotation"}
        order = _euler_order(name)
        table.append((j, order, [(ax, *by_axis["XYZ".index(a)]) for a in order
                                 if (ax := "XYZ".index(a)) in by_axis]))
    return table


_JOINT_BAPS = _joint_bap_table()
_ROOT_TRANSLATION_BAPS = tuple((b.axis, b.id - 1, b.sign) for b in baps_of_joint("HumanoidRoot")
                               if b.kind == "translation")


def baps_to_pose_batch(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`baps_to_pose` for values (..., 296) in SI units (radians, metres), not
    BAP units: local rotations (..., J, 3, 3) and root translation (..., 3)."""
    values = np.asarray(values, dtype=float)
    lead = values.shape[:-1]
    rots = np.broadcast_to(np.eye(3), lead + (len(JOINTS), 3, 3)).copy()
    for j, _order, dofs in _JOINT_BAPS:
        R = None
        for axis, idx, sign in dofs:
            E = _elementary(axis, sign * values[..., idx])
            R = E if R is None else R @ E
        if R is not None:
            rots[..., j, :, :] = R
    trans = np.zeros(lead + (3,))
    for axis, idx, sign in _ROOT_TRANSLATION_BAPS:
        trans[..., axis] = sign * values[..., idx]
    return rots, trans


def bap_units_to_si(values: np.ndarray) -> np.ndarray:
    """BAP units (1e-5 rad, 1e-5 m) to radians and metres (same shape)."""
    return np.asarray(values, dtype=float) * ROTATION_UNIT  # both units are 1e-5


def end_site_positions(positions: np.ndarray, global_rotations: np.ndarray) -> np.ndarray:
    """World positions (..., 5, 3) of the :data:`END_SITES` (in their order) from
    :func:`forward_kinematics`' output (whatever body's centres it was given): each end site
    at its default offset from its joint's centre, turned with the joint."""
    out = []
    for joint, point in END_SITES.values():
        j = JOINT_INDEX[joint]
        off = np.asarray(point, dtype=float) - DEFAULT_CENTRES[j]
        out.append(positions[..., j, :] + np.einsum("...ab,b->...a",
                                                    global_rotations[..., j, :, :], off))
    return np.stack(out, axis=-2)
