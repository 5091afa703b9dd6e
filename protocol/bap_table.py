"""The MPEG-4 BAP table: 296 ids with name, H-Anim joint, rotation axis and sign, unit, group, step.

Names come from GPAC's BIFS BAP node (``protocol/data/bap_names.txt``, id order). Axes follow
the H-Anim frame (+X the humanoid's left, +Y up, +Z front) and visage|SDK's ``BAPRotationAxis``
table for the left side; right-side rotations about Y and Z carry the opposite sign, so that the
same value means the same anatomical motion on both sides (mirror symmetry about the X = 0
plane). Every flexion is anatomical: positive hip, shoulder and elbow flexion move the limb
forwards, positive knee flexion bends the knee, positive ankle flexion lifts the toes. Rotations are in 1e-5 rad; translations (BAPs 181-183) in 1e-5 m. See docs/bap.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources

NUM_BAPS = 296
NUM_STANDARD_BAPS = 186
NUM_GROUPS = 24
ROTATION_UNIT = 1e-5  # radians per BAP unit
TRANSLATION_UNIT = 1e-5  # metres per BAP unit


@dataclass(frozen=True, slots=True)
class BapDef:
    """One BAP: ``axis`` is 0, 1, 2 for X, Y, Z; ``kind`` is ``"rotation"``, ``"translation"``
    or ``"extension"``; ``sign`` maps the BAP value onto a right-handed rotation about ``axis``."""

    id: int
    name: str
    joint: str | None
    dof: str | None
    kind: str
    axis: int | None
    sign: int
    group: int
    step: int


# (axis, left-side sign) per DOF name; visage|SDK BAPs.h BAPRotationAxis[].
_DOF_AXIS = {
    "flexion": (0, -1),
    "tilt": (0, -1),
    "torsion": (1, 1),
    "roll": (2, 1),
    "abduct": (2, 1),
    "twisting": (1, -1),
    "rotate": (1, 1),
    "pivot": (2, 1),
}
_ROOT_DOFS = {
    "tr_vertical": ("translation", 1, 1),
    "tr_lateral": ("translation", 0, 1),
    "tr_frontal": ("translation", 2, 1),
    "rt_body_turn": ("rotation", 1, 1),
    "rt_body_roll": ("rotation", 2, 1),
    "rt_body_tilt": ("rotation", 0, 1),
}

# BAP groups (visage|SDK FBADecoder init / FBAEncoder initialize_fop), as lists of ids.
_SPINE_GROUPS = {
    10: ("skullbase", "vc4", "vt6", "vl3"),
    11: ("vc2", "vt1", "vt10", "vl1", "vl5"),
    12: ("vc3", "vc6", "vt4", "vt8", "vt12", "vl4"),
    13: ("vc5", "vc7", "vt2", "vt7", "vt11", "vl2"),
    14: ("vc1", "vt3", "vt5", "vt9"),
}
_STEP_256_SPINE = {"vc1", "vc3", "vc5", "vc6", "vc7", "vt2", "vt3", "vt4", "vt5", "vt7", "vt8",
                   "vt9", "vt11", "vt12", "vl2", "vl4"}


def _read_names() -> list[str]:
    text = resources.files("protocol").joinpath("data/bap_names.txt").read_text(encoding="utf-8")
    names = [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    if len(names) != NUM_BAPS:
        raise RuntimeError(f"bap_names.txt holds {len(names)} names, expected {NUM_BAPS}")
    return names


def _split(name: str) -> tuple[str, str]:
    """Joint and DOF of a standard BAP name (``vc1roll`` -> ``("vc1", "roll")``)."""
    if name.startswith("HumanoidRoot_"):
        return "HumanoidRoot", name[len("HumanoidRoot_"):]
    m = re.fullmatch(r"(v[clt]\d+)(roll|torsion|tilt)", name)
    if m:
        return m.group(1), m.group(2)
    joint, _, dof = name.rpartition("_")
    return joint, dof


def _group(bap_id: int, joint: str, dof: str) -> int:
    side = 0 if joint.startswith("l_") else 1
    base = joint[2:] if joint[:2] in ("l_", "r_") else joint
    if bap_id <= 3:
        return 1
    if base in ("hip", "knee", "ankle") and dof in ("flexion", "abduct"):
        return 2 + side
    if base in ("hip", "knee", "ankle", "subtalar", "midtarsal", "metatarsal"):
        return 4 + side
    if base in ("shoulder", "elbow", "wrist") and (dof in ("flexion", "abduct") or
                                                  (base == "shoulder" and dof == "twisting")):
        return 6 + side
    if base in ("sternoclavicular", "acromioclavicular", "elbow", "wrist"):
        return 8 + side
    for group, joints in _SPINE_GROUPS.items():
        if joint in joints:
            return group
    if joint == "HumanoidRoot":
        return 19
    finger = re.fullmatch(r"(pinky|ring|middle|index|thumb)(\d)", base)
    if finger:
        digit, seg = finger.group(1), int(finger.group(2))
        if digit == "thumb":
            primary = not (seg == 1 and dof == "twisting")
        else:
            primary = seg >= 1 and dof == "flexion"
        return (15 if primary else 17) + side
    raise RuntimeError(f"no BAP group for {joint}_{dof}")


def _step(bap_id: int, joint: str, dof: str) -> int:
    """The standard's BAP quantiser step (BQP) for one BAP."""
    base = joint[2:] if joint[:2] in ("l_", "r_") else joint
    if bap_id <= 3 or 32 <= bap_id <= 35 or bap_id in (38, 39) or 181 <= bap_id <= 186:
        return 64
    if bap_id in (123, 124):
        return 512
    if dof == "twisting" or 18 <= bap_id <= 23 or joint in _STEP_256_SPINE:
        return 256
    if base in ("ring0", "middle0", "index0") and dof == "flexion":
        return 256
    return 128


def _build() -> tuple[BapDef, ...]:
    table = []
    for bap_id, name in enumerate(_read_names(), start=1):
        if bap_id > NUM_STANDARD_BAPS:
            group = 20 + (bap_id - NUM_STANDARD_BAPS - 1) // 22
            table.append(BapDef(bap_id, name, None, None, "extension", None, 1, group, 1))
            continue
        joint, dof = _split(name)
        if joint == "HumanoidRoot":
            kind, axis, sign = _ROOT_DOFS[dof]
        else:
            kind = "rotation"
            axis, sign = _DOF_AXIS[dof]
            base = joint[2:] if joint[:2] in ("l_", "r_") else joint
            if base in ("subtalar", "midtarsal"):
                axis, sign = 2, 1
            elif base == "metatarsal":
                axis, sign = 0, -1
            elif base == "wrist" and dof == "flexion":
                axis, sign = 2, -1
            elif base == "wrist" and dof == "pivot":
                axis, sign = 0, -1
            elif dof == "pivot":
                axis, sign = 2, 1
            elif base == "knee" and dof == "flexion":
                axis, sign = 0, 1  # positive knee flexion bends the shank backwards
            if joint.startswith("r_") and axis in (1, 2):
                sign = -sign
        table.append(BapDef(bap_id, name, joint, dof, kind, axis, sign,
                            _group(bap_id, joint, dof), _step(bap_id, joint, dof)))
    return tuple(table)


BAPS: tuple[BapDef, ...] = _build()
"""All 296 BAPs; ``BAPS[i]`` has id ``i + 1``."""

BAP_BY_NAME: dict[str, BapDef] = {b.name: b for b in BAPS}


def baps_of_joint(joint: str) -> tuple[BapDef, ...]:
    """The standard BAPs acting on one H-Anim joint, in id order."""
    return tuple(b for b in BAPS if b.joint == joint)


def group_members(group: int) -> tuple[int, ...]:
    """BAP ids of one group (1..24)."""
    if not 1 <= group <= NUM_GROUPS:
        raise ValueError(f"group must be in 1..{NUM_GROUPS}, got {group}")
    return tuple(b.id for b in BAPS if b.group == group)


MASK_PRESETS: tuple[tuple[int, ...], ...] = (
    # 0: the degrees of freedom the encoder's skeleton fit determines (encoder.fit.FIT_BAPS):
    # the root's six, the spine's three joints (vl5, vt1, skull base) with their three
    # rotations each, hips and shoulders three, knees and elbows their flexion, ankles and
    # wrists flexion and twist (wrists also pivot).
    (4, 5, 6, 7, 8, 9, 10, 11, 14, 15, 16, 17, 32, 33, 34, 35, 36, 37, 38, 39, 42, 43, 44, 45,
     46, 47, 48, 49, 50, 72, 73, 74, 120, 121, 122, 181, 182, 183, 184, 185, 186),
    # 1: every rotation and translation of the 17-joint skeleton (shared.skeleton's
    # SKELETON_BAP_IDS: what motion capture retargeted to it sets).
    (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 32, 33, 34, 35, 36, 37, 38, 39,
     40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 72, 73, 74, 120, 121, 122, 181, 182, 183, 184,
     185, 186),
)
"""BAP masks an intra packet of the own modes names instead of sending (bit 7 of its quantiser
byte; the full-mask flag picks preset 1 over 0): the masks the encoder's two sources send, so
that their intra packets carry no mask bytes (11 of 25 header bytes of a ``bapcast-dct``
block at the fit's mask). Part of the wire format: fixed here, not derived."""
