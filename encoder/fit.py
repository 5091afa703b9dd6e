"""Stick-man fitting: from tracked 3-D key points to H-Anim joint angles (BAPs) and a BDP.

Each key point is rigidly attached to its segment's joint: ``X_k = p_j + G_j o_k`` with ``o_k``
its offset in the joint's rest-aligned frame. The parameters are the BAP values (SI units) of
the degrees of freedom the points observe (:data:`FIT_BAPS`); hinge twists, fingers and other
vertebrae are masked out, not invented.

1. :func:`estimate_body` (the thin BDP estimator): over a window of frames, one nonlinear least
   squares solve of every frame's pose, every point's offset and the body's scale (the BDP is the
   H-Anim default skeleton scaled), with a weak neutral-pose prior fixing the gauge of end segments.
2. :class:`PoseFitter`: per frame, nonlinear least squares over the pose with the body fixed,
   joint limits as bounds, a temporal smoothness prior, warm-started from the previous frame,
   tolerant of missing points (NaN); a limb no seen point moves takes its counterpart's pose of
   half a stride before (the gait prior, :data:`GAIT_HALF_PERIOD_S`) or relaxes to rest.

Both use the analytic Jacobian of the key points (:func:`model_jacobian`), computed with the
forward kinematics by a numba-compiled kernel; the per-frame solve is a compiled bounded
Levenberg-Marquardt (a fraction of a millisecond per frame), the window solve SciPy's
trust-region reflective method on the sparse Jacobian.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numba
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from encoder.lsm import _cholesky, _cholesky_solve
from protocol.bap_table import BAP_BY_NAME, NUM_BAPS
from protocol.bdp import Bdp
from shared.skeleton import (
    _JOINT_BAPS,
    _ROOT_TRANSLATION_BAPS,
    DEFAULT_CENTRES,
    DEFAULT_HEIGHT,
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    baps_to_pose_batch,
    forward_kinematics,
)

log = logging.getLogger(__name__)

def _jit(f):
    """Compile ``f`` with numba (cached on disk where a cache directory is writable)."""
    try:
        return numba.njit(cache=True, nogil=True)(f)
    except RuntimeError:  # no writable cache location: compile on first use in every process
        return numba.njit(nogil=True)(f)

_DEG = np.pi / 180

# (BAP name, lower, upper) in degrees or metres; the fitted degrees of freedom.
_FIT = [
    ("HumanoidRoot_tr_lateral", -50, 50), ("HumanoidRoot_tr_vertical", -2, 2),
    ("HumanoidRoot_tr_frontal", -50, 50),
    ("HumanoidRoot_rt_body_turn", -720, 720), ("HumanoidRoot_rt_body_tilt", -90, 90),
    ("HumanoidRoot_rt_body_roll", -90, 90),
    ("vl5tilt", -45, 45), ("vl5torsion", -45, 45), ("vl5roll", -45, 45),
    ("vt1tilt", -30, 30), ("vt1torsion", -30, 30), ("vt1roll", -30, 30),
    ("skullbase_tilt", -60, 60), ("skullbase_torsion", -80, 80), ("skullbase_roll", -45, 45),
]
for _s in ("l_", "r_"):
    _FIT += [
        (_s + "hip_flexion", -40, 130), (_s + "hip_abduct", -30, 60), (_s + "hip_twisting", -45, 45),
        (_s + "knee_flexion", -20, 150), (_s + "ankle_flexion", -50, 40),
        (_s + "ankle_twisting", -45, 45),
        (_s + "shoulder_flexion", -70, 180), (_s + "shoulder_abduct", -30, 180),
        (_s + "shoulder_twisting", -90, 90), (_s + "elbow_flexion", -5, 150),
        (_s + "wrist_flexion", -80, 80), (_s + "wrist_pivot", -30, 30),
        (_s + "wrist_twisting", -90, 90),
    ]

FIT_BAPS: tuple[int, ...] = tuple(BAP_BY_NAME[n].id for n, _, _ in _FIT)
"""BAP ids the fit determines, in parameter order."""
# Each limb parameter's counterpart on the other side (-1: root, spine, head); BAPs mean the
# same anatomical motion on both sides, so a mirrored pose has the same values swapped.
_NAMES = [n for n, _, _ in _FIT]
_HIPS = np.array([_NAMES.index(f"{s}_hip_flexion") for s in "lr"])
_MIRROR = np.array([_NAMES.index(("r_" + n[2:]) if n.startswith("l_") else "l_" + n[2:])
                    if n.startswith(("l_", "r_")) else -1 for n in _NAMES])
GAIT_HALF_PERIOD_S = 0.52
"""The gait prior's delay: half a stride of a walk (a step, about 115 steps a minute). A limb
no seen point moves takes, in :class:`PoseFitter`, the pose its counterpart on the other side
had this long before (where the counterpart was seen then), as a walk's limbs repeat each
other half a stride apart; without it the limb relaxes towards the rest pose. On the CMU walks
02_01, 07_01 and 08_01 (truth, 25 fps) a left limb angle differs from its right counterpart's
of 13 frames before by 3-9 degrees on average (hip and shoulder flexion; 17-36 without the
delay), and 12-14 frames fit best. On the ten studio sequences of ``bapcast bench sequences``
(through tracking) the fit's MPJPE went 51.6 -> 43.7 mm, every sequence lower (02_01 26.5 ->
20.8, 07_01 42.0 -> 36.6, 08_01 101.8 -> 85.1, the gait seeds 8-10 mm lower); 0.48 and 0.56 s
gave 44.5 and 43.6 mm."""
GAIT_ADAPT = True
"""The gait prior's delay learned from the subject: the zero crossings of the fitted hips'
flexion difference (left minus right, a walk's or a run's legs swinging in turn, both legs
seen, beyond :data:`GAIT_PHASE_MIN` either side) are half a stride apart; from the second
crossing on, their median spacing (the last five), within :data:`GAIT_HALF_PERIOD_MIN_S` ..
:data:`GAIT_HALF_PERIOD_MAX_S`, replaces :data:`GAIT_HALF_PERIOD_S` where it differs by more
than :data:`GAIT_ADAPT_MIN_S` (a clearly other gait: the walks' own estimates, noisy, moved
the tuned set 15.85 -> 16.30 mm when taken as they came). The CMU runs' half stride is 9
frames at 25 fps against the walks' 13: ``bapcast bench sequences --set runs`` 84.5 -> 79.0
mm (the same runs at a fixed 0.36 s: 76.1), the walking sets unchanged to the last digit."""
GAIT_HALF_PERIOD_MIN_S, GAIT_HALF_PERIOD_MAX_S = 0.25, 0.75
GAIT_PHASE_MIN = np.radians(3.0)
GAIT_ADAPT_MIN_S = 0.1
_IS_TRANSLATION = np.array([BAP_BY_NAME[n].kind == "translation" for n, _, _ in _FIT])
_LOWER = np.array([lo if t else lo * _DEG for (_, lo, _), t in zip(_FIT, _IS_TRANSLATION)])
_UPPER = np.array([hi if t else hi * _DEG for (_, _, hi), t in zip(_FIT, _IS_TRANSLATION)])
_KNEES = np.array([n.endswith("knee_flexion") for n, _, _ in _FIT])
WINDOW_KNEE_MIN_DEG = -5.0
"""Lower bound of the knee flexion in the body estimate's window solve (the per-frame fit's is
-20 degrees: the CMU walks, retargeted, straighten the knee to -18, and a fit held at -5 bent
the hip and ankle twists to make up for it, up to 25 degrees on every studio point of 07_01).
In the window a shank whose foot carries few points is an end segment, and its offsets and the
knee angle trade: with -20 there, 07_01's late-picked left shank settled hyperextended and the
fit through tracking went 43 -> 61 mm (left ankle 57 -> 225 mm)."""
_WINDOW_LOWER = np.where(_KNEES, WINDOW_KNEE_MIN_DEG * _DEG, _LOWER)
_TURN = FIT_BAPS.index(BAP_BY_NAME["HumanoidRoot_rt_body_turn"].id)
_PARAM_JOINT = [BAP_BY_NAME[n].joint for n, _, _ in _FIT]
# The limb joints whose held rotations the silhouettes refine, each with its limb
# (encoder/silhouette.py; the wrists and ankles too: sets 21.02 / 22.67 -> 20.87 / 22.41 mm).
LIMB_OF_JOINT = {f"{side}_{joint}": f"{side}_{limb}" for side in "lr"
                 for limb, joints in (("arm", ("shoulder", "elbow", "wrist")),
                                      ("leg", ("hip", "knee", "ankle")))
                 for joint in joints}
P = len(FIT_BAPS)
_SPINE = np.array([n.startswith(("vl5", "vt1")) for n, _, _ in _FIT])
# The shoulders' flexions, and the tilts they make up for to hang an arm straight down: all
# turns about the body's left-right axis, the root's by +tilt, vl5's and vt1's by -tilt, the
# shoulder's by -flexion (shared.skeleton's axes and signs).
_FLEX = np.array([_NAMES.index(f"{s}_shoulder_flexion") for s in "lr"])
_ELBOWS = np.array([_NAMES.index(f"{s}_elbow_flexion") for s in "lr"])
_TILTS = np.array([_NAMES.index(n) for n in ("HumanoidRoot_rt_body_tilt", "vl5tilt",
                                                  "vt1tilt")])
_TILT_SIGNS = np.array([1.0, -1.0, -1.0])
HANGING_ARMS = True
"""The rest an arm relaxes to, where no point holds it, hangs it straight down
(:func:`hanging_rest`), in the body estimate's window (its neutral-pose prior on the shoulders'
flexion) and the per-frame fit (a held arm's decay and its prior), instead of along the torso.
The CMU walks lean their upper spine forward 17-18 degrees (vt1, retargeted) and their arms
hang: their shoulders' mean flexion makes up for the lean (02_01: the spine and root tilt by
-20.7 degrees, the shoulders flex by 23.8 and 19.5). An arm at rest along a leaning torso
swings forward with it: 02_01's far arm, which no camera pair sees, went 33 -> 57 mm at the
elbow once the fit bent the spine as far as the truth (:data:`POSTURE_PRIOR`). Sets (fit
MPJPE tuned / held-out, joint angles), from 19.34 / 21.03 mm, 8.37 / 8.89 degrees: alone
19.22 / 19.74 mm, 8.26 / 8.36 degrees; with the posture priors 16.95 / 17.98 mm, 7.50 / 8.04
degrees, 17.14 / 18.67 without :data:`encoder.silhouette.SEEN_POINT_TOL_M`."""


def hanging_rest(x: np.ndarray) -> np.ndarray:
    """The rest pose (P,) the held limbs of pose ``x`` relax to: zero but for the shoulders'
    flexion, which hangs the arms straight down under ``x``'s root and spine tilts
    (:data:`HANGING_ARMS`; all zero without)."""
    rest = np.zeros(P)
    if HANGING_ARMS:
        rest[_FLEX] = _TILT_SIGNS @ np.asarray(x, float)[_TILTS]
    return rest


# The spine's tilts, whose neutral is the subject's posture, not the rest pose.
_POSTURE = np.array([n in ("vl5tilt", "vt1tilt") for n in _NAMES])
_PELVIS_JOINTS = np.array([JOINT_INDEX["HumanoidRoot"], JOINT_INDEX["sacroiliac"]])
SPINE_PRIOR = 0.06
"""Weight (metres per radian) of the neutral-pose prior on the lumbar and thoracic joints
(vl5, vt1) in a frame that sees fewer than :data:`PELVIS_POINTS` points on the pelvis, for the
body estimate and the per-frame fit alike: thirty times the other joints'. Without the pelvis's
points the spine and the root trade tilts (the root turns the pelvis, vl5 turns the torso
back), and only the legs' hip centres tell them apart: on the procedural gait seed 2, whose
pelvis the tracker keeps 0-2 of 7 points of, the window's fit put the root 80-100 mm off with
the torso right. On five studio sequences (07_01, 02_01, gait seeds 0-2; 50 frames, through
tracking) the fit's MPJPE went 51.0 -> 35.7 mm with it in every frame (gait seed 2: 102 -> 37
mm; 20, 50 and 100 times gave 39.4, 36.4 and 38.2 mm, 10 times 56.5: the tracker-fit loop is
chaotic); in every frame it also held back the fit on all true points (a spine that does
bend: 1.46 -> 2.85 mm MPJPE, 1.42 -> 2.32 degrees on 02_01 and 07_01), hence only where the
pelvis is not seen (38.8 mm on the five; the all-true-points fit as without it)."""
POSTURE_PRIOR = True
"""The per-frame fit's neutral-pose prior on the spine's tilts (vl5, vt1; :data:`SPINE_PRIOR`
where the pelvis is not seen) pulls towards the body estimate's window's mean tilts, the
subject's posture (:meth:`PoseFitter.reset` with ``history``), not the rest pose. With the
window's posture ties (:data:`WINDOW_POSTURE`): the rest pose's pull had left the fitted vt1
bent 8-10 degrees less than the truth on every clip (-6.6 against -16.7 on 02_01, -10.5
against -18.2 on 07_01, the shoulders' angles carrying the difference), the head 15-25 less;
through tracking in 02_01 32 of the 40 frames after the window and in 07_01 11 see fewer
than :data:`PELVIS_POINTS` pelvis points. Fitted open loop (``fit_points``) to the true points
at the pairs the tracker placed, vt1 comes out at -16.8 and -18.0 degrees instead of -8.2 and
-13.7, and to the same points with 5 mm of noise at -12 to -18 instead of -4 to -11 (the fit
15.2 instead of 17.7 mm on 02_01, 22.6 instead of 23.8 on 07_01, three noise seeds). Not
without :data:`HANGING_ARMS`: alone the two priors took the sets from 19.34 / 21.03 to
19.16 / 20.14 mm but 02_01 worse on five of its six seeds (its far arm swung forward with the
torso)."""
WINDOW_POSTURE = True
"""The body estimate's window solved once more, from its solution, with its spine's tilts in
the frames that see too few pelvis points tied to the window's mean tilts (at
:data:`SPINE_PRIOR`) instead of pulled to the rest pose: the posture, which the points of
every frame decide together, while each frame's root and spine still cannot trade tilts. The
other spine angles keep the rest pose's prior (tied too, the root rolled 3-5 degrees on
07_01, 14.9 -> 19.3 mm). The scale is held at the solution's: solved free the re-solve shrank
the tracked windows' bodies (07_01 0.9937 -> 0.9895, `bench fitting`'s BDP 0.63 -> 1.04 %;
clean windows unchanged); the sets gave 16.94 / 18.06 mm and 7.33 / 7.57 degrees that way,
16.95 / 17.98 and 7.50 / 8.04 held. Solved so from the neutral start instead, 02_01's
tracked window fell into another basin (its right ankle 5 -> 85 mm). A window without such
frames is solved on as it was (exact steps from where the evaluation cap stopped it): `bench
fitting`'s fit of every true point, 1.56 -> 1.20 degrees (skipping it there changed none of
the sets' sequences, whose windows all have loose frames)."""
PELVIS_POINTS = 5
"""Seen points on the pelvis (the root's rigid body) below which a frame's spine gets
:data:`SPINE_PRIOR` (3 and 4 gave 39.9 and 40.7 mm on the five sequences)."""


def fit_mask() -> np.ndarray:
    """The BAP mask (296,) bool of the fitted degrees of freedom."""
    mask = np.zeros(NUM_BAPS, bool)
    mask[np.array(FIT_BAPS) - 1] = True
    return mask


def params_to_values(params: np.ndarray) -> np.ndarray:
    """BAP values (..., 296) in SI units from fit parameters (..., P)."""
    params = np.asarray(params, dtype=float)
    values = np.zeros(params.shape[:-1] + (NUM_BAPS,))
    values[..., np.array(FIT_BAPS) - 1] = params
    return values


@dataclass(frozen=True)
class Body:
    """The subject as the encoder estimated it: rest joint centres (the BDP) and the key points'
    offsets ``offsets`` (K, 3) from their joints ``point_joint`` (K,) indices."""

    centres: np.ndarray
    point_joint: np.ndarray
    offsets: np.ndarray
    scale: float
    girths: dict | None = None  # segment -> multiplier of the generic radii (>= 3 points)
    known: np.ndarray | None = None  # (K,) bool: offsets estimated from data (None: all)

    @property
    def known_mask(self) -> np.ndarray:
        """(K,) bool: which points' offsets are known (:attr:`known`, or all)."""
        return np.ones(len(self.offsets), bool) if self.known is None \
            else np.asarray(self.known, bool)

    def bdp(self, name: str = "bapcast subject", *, texture: bytes | None = None) -> Bdp:
        """The BDP message of this body (its joint centres, standing height and girths, and
        ``texture``, a WebP or JPEG atlas, where given)."""
        return Bdp(tuple(JOINT_NAMES), self.centres, height=float(self.scale * DEFAULT_HEIGHT),
                   name=name, girths=self.girths or None, texture=texture)


def model_points(params: np.ndarray, centres: np.ndarray, point_joint: np.ndarray,
                 offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Key points (..., K, 3) and joint positions (..., J, 3) of poses ``params`` (..., P)."""
    rots, trans = baps_to_pose_batch(params_to_values(params))
    pos, glob = forward_kinematics(rots, trans, centres)
    pts = pos[..., point_joint, :] + np.einsum("...kab,kb->...ka", glob[..., point_joint, :, :],
                                               offsets)
    return pts, pos


# ---------------------------------------------------------------------------------------------
# Compiled forward kinematics with its analytic Jacobian, and the per-frame bounded solver.
#
# A key point X_k = p_j + G_j o_k moves, under a rotation DOF d of an ancestor (or its own)
# joint a, about the world axis w_d = sign_d * (G_a,partial e_axis) through the joint centre p_a:
# dX_k / dtheta_d = w_d x (X_k - p_a), where G_a,partial is the joint's global rotation composed
# up to (and excluding) that DOF's elementary rotation. Root translations move every point by
# their axis. Non-fitted BAPs are zero, so their elementary rotations are the identity and are
# skipped.


def _kinematic_tables():
    """Index tables of the fitted DOFs for the compiled kernels (see :func:`_forward`)."""
    n = len(JOINT_NAMES)
    if not np.all(PARENTS[1:] < np.arange(1, n)) or PARENTS[0] != -1:
        raise AssertionError("skeleton joints must be ordered parents first")
    fit_index = {idx: p for p, idx in enumerate(np.array(FIT_BAPS) - 1)}
    dof_joint, dof_param, dof_axis, dof_sign, start = [], [], [], [], [0]
    for j, (jj, _order, dofs) in enumerate(_JOINT_BAPS):
        assert j == jj
        for axis, idx, sign in dofs:  # in the joint's composition (Euler) order
            if idx in fit_index:
                dof_joint.append(j)
                dof_param.append(fit_index[idx])
                dof_axis.append(axis)
                dof_sign.append(float(sign))
        start.append(len(dof_joint))
    trans_param = np.zeros(3, np.int64)
    trans_sign = np.zeros(3)
    for axis, idx, sign in _ROOT_TRANSLATION_BAPS:
        trans_param[axis] = fit_index[idx]
        trans_sign[axis] = sign
    covered = sorted(dof_param + list(trans_param))
    if covered != list(range(len(FIT_BAPS))):
        raise AssertionError("every fitted BAP must be a DOF of the skeleton")
    anc = np.zeros((n, n), np.bool_)  # anc[j, a]: a is j or one of its ancestors
    for j in range(n):
        a = j
        while a >= 0:
            anc[j, a] = True
            a = PARENTS[a]
    # cols[j, :ncols[j]]: the parameters that move points of joint j, ascending.
    cols = np.full((n, len(FIT_BAPS)), -1, np.int64)
    ncols = np.zeros(n, np.int64)
    for j in range(n):
        c = sorted(list(trans_param) + [p for d, p in enumerate(dof_param) if anc[j, dof_joint[d]]])
        cols[j, :len(c)] = c
        ncols[j] = len(c)
    return (PARENTS.astype(np.int64), np.array(start, np.int64), np.array(dof_joint, np.int64),
            np.array(dof_param, np.int64), np.array(dof_axis, np.int64), np.array(dof_sign),
            trans_param, trans_sign, anc, cols, ncols)


_TABLES = _kinematic_tables()


def _above_table() -> np.ndarray:
    """``[j, p]``: fitted parameter p moves joint j's points and is not a DOF of joint j itself
    (the skeleton above the segment, root translation included)."""
    start, dof_param, cols, ncols = _TABLES[1], _TABLES[3], _TABLES[9], _TABLES[10]
    out = np.zeros((len(JOINT_NAMES), len(FIT_BAPS)), bool)
    for j in range(len(JOINT_NAMES)):
        out[j, cols[j, :ncols[j]]] = True
        out[j, dof_param[start[j]:start[j + 1]]] = False
    return out


_ABOVE = _above_table()


@_jit
def _forward(x, centres, pj, off, parents, dof_start, dof_joint, dof_param, dof_axis, dof_sign,
             trans_param, trans_sign, anc, pts, pos, glob, jac):
    """Key points ``pts`` (K, 3), joint positions ``pos`` (J, 3) and rotations ``glob``
    (J, 3, 3) of pose ``x`` (P,); with ``jac`` of shape (K, 3, P) (not (0, 0, 0)) also
    d pts / d x (only the entries of ``cols`` are written: the rest must be zero)."""
    n = centres.shape[0]
    nd = dof_param.shape[0]
    axes = np.empty((nd, 3))
    G = np.empty((3, 3))
    for j in range(n):
        p = parents[j]
        if p < 0:
            for a in range(3):
                pos[j, a] = centres[j, a] + trans_sign[a] * x[trans_param[a]]
                for b in range(3):
                    G[a, b] = 1.0 if a == b else 0.0
        else:
            for a in range(3):
                s = pos[p, a]
                for b in range(3):
                    s += glob[p, a, b] * (centres[j, b] - centres[p, b])
                    G[a, b] = glob[p, a, b]
                pos[j, a] = s
        for d in range(dof_start[j], dof_start[j + 1]):
            ax = dof_axis[d]
            sg = dof_sign[d]
            for a in range(3):
                axes[d, a] = sg * G[a, ax]
            th = sg * x[dof_param[d]]
            c = np.cos(th)
            s = np.sin(th)
            b1 = (ax + 1) % 3
            b2 = (ax + 2) % 3
            for a in range(3):  # G <- G @ E(ax, th)
                g1 = G[a, b1]
                g2 = G[a, b2]
                G[a, b1] = c * g1 + s * g2
                G[a, b2] = c * g2 - s * g1
        for a in range(3):
            for b in range(3):
                glob[j, a, b] = G[a, b]
    for k in range(pj.shape[0]):
        j = pj[k]
        for a in range(3):
            s = pos[j, a]
            for b in range(3):
                s += glob[j, a, b] * off[k, b]
            pts[k, a] = s
    if jac.shape[0] == 0:
        return
    for k in range(pj.shape[0]):
        j = pj[k]
        for a in range(3):
            jac[k, a, trans_param[a]] = trans_sign[a]
        for d in range(nd):
            i = dof_joint[d]
            if anc[j, i]:
                v0 = pts[k, 0] - pos[i, 0]
                v1 = pts[k, 1] - pos[i, 1]
                v2 = pts[k, 2] - pos[i, 2]
                q = dof_param[d]
                jac[k, 0, q] = axes[d, 1] * v2 - axes[d, 2] * v1
                jac[k, 1, q] = axes[d, 2] * v0 - axes[d, 0] * v2
                jac[k, 2, q] = axes[d, 0] * v1 - axes[d, 1] * v0


@_jit
def _normal_equations(x, anchor, ws2, wp2, target, centres, pj, off, parents, dof_start,
                      dof_joint, dof_param, dof_axis, dof_sign, trans_param, trans_sign, anc,
                      cols, ncols, pts, pos, glob, jac, H, g):
    """Cost 0.5 |r|^2 of the per-frame problem at ``x``, its Gauss-Newton matrix ``H`` and
    gradient ``g``, and the sum of squared point residuals."""
    _forward(x, centres, pj, off, parents, dof_start, dof_joint, dof_param, dof_axis, dof_sign,
             trans_param, trans_sign, anc, pts, pos, glob, jac)
    P = x.shape[0]
    ssq = 0.0
    for i in range(P):
        dx = x[i] - anchor[i]
        g[i] = ws2[i] * dx + wp2[i] * x[i]
        for m in range(P):
            H[i, m] = 0.0
        H[i, i] = ws2[i] + wp2[i]
    reg = 0.0
    for i in range(P):
        dx = x[i] - anchor[i]
        reg += ws2[i] * dx * dx + wp2[i] * x[i] * x[i]
    for k in range(pj.shape[0]):
        j = pj[k]
        nc = ncols[j]
        for a in range(3):
            r = pts[k, a] - target[k, a]
            ssq += r * r
            for u in range(nc):
                cu = cols[j, u]
                ju = jac[k, a, cu]
                g[cu] += ju * r
                for v in range(u, nc):
                    cv = cols[j, v]
                    H[cu, cv] += ju * jac[k, a, cv]
    for i in range(P):  # symmetrise (the loops above fill one triangle per point's columns)
        for m in range(i + 1, P):
            s = H[i, m] + H[m, i]
            H[i, m] = s
            H[m, i] = s
    return 0.5 * (ssq + reg), ssq


@_jit
def _bounded_step(x, H, g, lo, hi, lam, step):
    """Levenberg-Marquardt step ``step`` (P,) of the model ``g.h + h.H.h / 2`` damped by
    ``lam diag(H)`` within the box: variables on a bound whose gradient points out are held,
    and a variable the step would carry across a bound is set onto it and held, the rest
    solved again, until the step stays inside. Returns False if the system is not positive
    definite."""
    P = x.shape[0]
    held = np.zeros(P, np.bool_)
    for i in range(P):
        step[i] = 0.0
        held[i] = (x[i] <= lo[i] and g[i] > 0.0) or (x[i] >= hi[i] and g[i] < 0.0)
    free = np.empty(P, np.int64)
    for _ in range(P):
        m = 0
        for i in range(P):
            if not held[i]:
                free[m] = i
                m += 1
        if m == 0:
            return True
        A = np.empty((m, m))
        b = np.empty(m)
        for u in range(m):
            i = free[u]
            for v in range(m):
                A[u, v] = H[i, free[v]]
            A[u, u] += lam * (H[i, i] + 1e-12)
            s = -g[i]
            for j in range(P):
                if held[j]:
                    s -= H[i, j] * step[j]
            b[u] = s
        L = np.empty((m, m))
        if not _cholesky(A, m, L):
            return False
        h = np.empty(m)
        _cholesky_solve(L, m, b, h)
        crossed = False
        for u in range(m):
            i = free[u]
            if x[i] + h[u] < lo[i]:
                step[i] = lo[i] - x[i]
                held[i] = True
                crossed = True
            elif x[i] + h[u] > hi[i]:
                step[i] = hi[i] - x[i]
                held[i] = True
                crossed = True
        if not crossed:
            for u in range(m):
                step[free[u]] = h[u]
            return True
    return True


@_jit
def _solve_pose(x0, anchor, ws2, wp2, lo, hi, target, centres, pj, off, parents, dof_start,
                dof_joint, dof_param, dof_axis, dof_sign, trans_param, trans_sign, anc, cols,
                ncols, max_eval, xtol, ftol):
    """Bounded Levenberg-Marquardt (:func:`_bounded_step`, Nielsen's damping update) of
    0.5 (|pts(x) - target|^2 + |ws (x - anchor)|^2 + |wp x|^2), lo <= x <= hi.

    Stops after ``max_eval`` evaluations, or once an accepted step moves no parameter by more
    than ``xtol`` or lowers the cost by at most ``ftol`` times the cost. Returns x, the sum of
    squared point residuals at x, and the number of evaluations."""
    P = x0.shape[0]
    K = pj.shape[0]
    pts = np.empty((K, 3))
    pos = np.empty((centres.shape[0], 3))
    glob = np.empty((centres.shape[0], 3, 3))
    jac = np.zeros((K, 3, P))
    H = np.empty((P, P))
    g = np.empty(P)
    H1 = np.empty((P, P))
    g1 = np.empty(P)
    step = np.empty(P)
    x = np.minimum(np.maximum(x0, lo), hi)
    x1 = np.empty(P)
    cost, ssq = _normal_equations(x, anchor, ws2, wp2, target, centres, pj, off, parents,
                                  dof_start, dof_joint, dof_param, dof_axis, dof_sign,
                                  trans_param, trans_sign, anc, cols, ncols, pts, pos, glob,
                                  jac, H, g)
    n_eval = 1
    lam = 1e-4
    nu = 2.0
    while n_eval < max_eval:
        if not _bounded_step(x, H, g, lo, hi, lam, step):
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                break
            continue
        predicted = 0.0  # decrease the undamped quadratic model predicts
        moved = 0.0
        for i in range(P):
            s = g[i]
            for j in range(P):
                s += 0.5 * H[i, j] * step[j]
            predicted -= s * step[i]
            x1[i] = min(max(x[i] + step[i], lo[i]), hi[i])
            moved = max(moved, abs(step[i]))
        if moved == 0.0:
            break
        cost1, ssq1 = _normal_equations(x1, anchor, ws2, wp2, target, centres, pj, off,
                                        parents, dof_start, dof_joint, dof_param, dof_axis,
                                        dof_sign, trans_param, trans_sign, anc, cols, ncols,
                                        pts, pos, glob, jac, H1, g1)
        n_eval += 1
        if cost1 <= cost:
            for i in range(P):
                x[i] = x1[i]
                g[i] = g1[i]
                for v in range(P):
                    H[i, v] = H1[i, v]
            decrease = cost - cost1
            cost = cost1
            ssq = ssq1
            rho = decrease / predicted if predicted > 0.0 else 0.0
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            lam = max(lam, 1e-12)
            nu = 2.0
            if moved <= xtol or decrease <= ftol * cost:
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                break
    return x, ssq, n_eval


_KIN = _TABLES[:9]


def model_jacobian(params: np.ndarray, centres: np.ndarray, point_joint: np.ndarray,
                   offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Key points (K, 3) of one pose ``params`` (P,) and their analytic Jacobian (K, 3, P)."""
    pts, _, _, jac = _kinematics(params, centres, point_joint, offsets, True)
    return pts, jac


def _kinematics(x, centres, pj, off, with_jac=False):
    """Compiled :func:`model_points` of one pose: points, joint positions, joint rotations and
    (``with_jac``) the points' Jacobian."""
    x = np.ascontiguousarray(x, dtype=float)
    centres = np.ascontiguousarray(centres, dtype=float)
    pj = np.ascontiguousarray(pj, dtype=np.int64)
    off = np.ascontiguousarray(off, dtype=float)
    K, J = pj.shape[0], centres.shape[0]
    pts, pos, glob = np.empty((K, 3)), np.empty((J, 3)), np.empty((J, 3, 3))
    jac = np.zeros((K, 3, x.shape[0]) if with_jac else (0, 0, 0))
    _forward(x, centres, pj, off, *_KIN, pts, pos, glob, jac)
    return pts, pos, glob, jac


def initial_heading(points: np.ndarray) -> float:
    """Body turn (rad) facing the direction the point cloud's centroid moves in (T, K, 3)."""
    c = np.nanmean(points, axis=1)
    ok = np.all(np.isfinite(c), axis=1)
    if ok.sum() < 2:
        return 0.0
    d = c[ok][-1] - c[ok][0]
    if np.hypot(d[0], d[2]) < 0.05:
        return 0.0
    return float(np.arctan2(d[0], d[2]))


def surface_distance(rest_points: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                      r0: np.ndarray, r1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (K,) of rest-pose points from their segments' capsule surfaces, and its
    gradient (K, 3) with respect to the points."""
    axis = ends - starts
    length2 = np.einsum("ka,ka->k", axis, axis)
    t_raw = np.einsum("ka,ka->k", rest_points - starts, axis) / length2
    t = np.clip(t_raw, 0, 1)
    e = rest_points - (starts + t[:, None] * axis)
    norm = np.linalg.norm(e, axis=1)
    # Within the segment's span e is normal to the axis, so d|e| = e / |e| there as at the caps;
    # the radius varies along the axis only within the span.
    grad = e / np.maximum(norm, 1e-12)[:, None]
    inside = (t_raw > 0) & (t_raw < 1)
    grad -= (inside * (r1 - r0) / length2)[:, None] * axis
    return norm - (r0 + (r1 - r0) * t), grad


@dataclass(frozen=True)
class _BodyProblem:
    """The least squares problem of :func:`estimate_body`: unknowns ``x`` = (W poses, K offsets,
    scale) within ``lo``..``hi``, residuals (3 per observed point, the neutral-pose prior, the
    surface distances) and their sparse Jacobian from :meth:`evaluate`."""

    W: int
    K: int
    x0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    evaluate: object  # x -> (residuals, Jacobian as csr_matrix)
    n_point_residuals: int

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        W, K = self.W, self.K
        return x[:W * P].reshape(W, P), x[W * P:W * P + 3 * K].reshape(K, 3), x[-1]


def _body_problem(points: np.ndarray, pj: np.ndarray, point_parts, prior: float,
                  surface: float, centre_obs=(), spine_prior: float = SPINE_PRIOR,
                  viewpoint: np.ndarray | None = None, tie: bool = False) -> _BodyProblem:
    """``centre_obs``: (joint index, positions (W, 3), whitening (W, 3, 3)) of functional joint
    centres; each adds the residual ``whitening @ (joint position - centre)`` per frame.
    ``viewpoint`` (3,): where the cameras are (see :func:`estimate_body`)."""
    W, K, _ = points.shape
    seen = np.all(np.isfinite(points), axis=-1)
    # Initial guess: neutral pose at the heading of travel, root under the point cloud (behind
    # it, away from the cameras, with a viewpoint).
    params0 = np.zeros((W, P))
    params0[:, _TURN] = initial_heading(points)
    rest_pts, _ = model_points(np.zeros(P), DEFAULT_CENTRES, pj, np.zeros((K, 3)))
    if point_parts is not None:
        from shared.body import body_segments

        segs = {sg.name: sg for sg in body_segments(DEFAULT_CENTRES)}
        try:
            chosen = [segs[p] for p in point_parts]
        except KeyError as exc:
            raise ValueError(f"point_parts: unknown body part {exc.args[0]!r}") from None
    near = np.zeros((W, K, 3))
    if viewpoint is not None and point_parts is not None:
        # The cameras see the body's near side: each point lies about its segment's radius
        # from its bone towards them, so the cloud's mean is that far in front of the joints.
        r_k = np.array([0.5 * (sg.r_start + sg.r_end) for sg in chosen])
        towards = np.asarray(viewpoint, float) - points
        near = r_k[None, :, None] * towards / np.linalg.norm(towards, axis=-1, keepdims=True)
    for w in range(W):
        shift = np.nanmean(points[w] - near[w] - rest_pts, axis=0)
        params0[w, :3] = np.where(np.isfinite(shift), shift, 0.0)[[0, 1, 2]]
    # Offsets from frame 0 in the initial pose.
    _, pos0 = model_points(params0[0], DEFAULT_CENTRES, pj, np.zeros((K, 3)))
    rots0, _ = baps_to_pose_batch(params_to_values(params0[0]))
    _, glob0 = forward_kinematics(rots0, params0[0, :3], DEFAULT_CENTRES)
    first = np.where(seen[0], 0, np.argmax(seen, axis=0))
    ref = points[first, np.arange(K)]
    offsets0 = np.einsum("kba,kb->ka", glob0[pj], ref - pos0[pj])
    offsets0[~np.isfinite(offsets0)] = 0.0
    x0 = np.concatenate([params0.ravel(), offsets0.ravel(), [1.0]])
    n = x0.size
    lo = np.concatenate([np.tile(_WINDOW_LOWER, W), np.full(3 * K, -0.5), [0.5]])
    hi = np.concatenate([np.tile(_UPPER, W), np.full(3 * K, 0.5), [1.5]])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    obs = np.flatnonzero(seen.ravel())  # observed (w, k) pairs
    # The neutral-pose prior: weak where at least three points (seen in any frame) hang below
    # a degree of freedom, ten times stronger where fewer do (a limb the centre view did not
    # show at the start has next to nothing to go on, and must not swing freely).
    below = np.sum([observed_dofs([j]) for j in pj[seen.any(axis=0)]], axis=0)
    prior_w = np.where(_IS_TRANSLATION, 0.0, np.where(below >= 3, prior, 10 * prior))
    # Per frame: the spine stiffer where the pelvis is not seen (SPINE_PRIOR).
    loose = (seen & np.isin(pj, _PELVIS_JOINTS)[None, :]).sum(axis=1) < PELVIS_POINTS
    base_w = prior_w
    prior_w = np.where(loose[:, None] & _SPINE[None, :], np.maximum(base_w, spine_prior),
                       base_w[None, :])
    ties = []  # (frame, parameter): held to the window's mean at spine_prior
    if tie:
        # The posture ties: each loose frame's spine tilts held to the window's mean (its
        # posture, which the points of every frame decide together) instead of pulled to rest.
        at = loose[:, None] & _POSTURE[None, :]
        prior_w[at] = np.broadcast_to(base_w, (W, P))[at]
        ties = [(w, q) for w, q in zip(*np.nonzero(at))]
    if point_parts is not None:
        seg_start = np.array([sg.start for sg in chosen])
        seg_end = np.array([sg.end for sg in chosen])
        seg_r0 = np.array([sg.r_start for sg in chosen])
        seg_r1 = np.array([sg.r_end for sg in chosen])

    # The Jacobian's sparsity: a point's residuals depend on the parameters of its frame that
    # move its joint, on its offset and on the scale; a prior residual on one parameter; a
    # surface distance on the point's offset and the scale.
    cols, ncols = _TABLES[9], _TABLES[10]
    trans_param, trans_sign = _TABLES[6], _TABLES[7]
    # Surface distances of the points the window saw only: an unseen point's offset has no
    # data, and it starts on its joint's axis, where the distance's gradient vanishes, so its
    # distance stayed at minus the radius, a residual of ``surface * scale * radius`` that
    # pulled the scale down (08_01, whose far limbs the first frames hide: 0.89-0.91 of the
    # true scale, 1.00 on the same points without them).
    surf_k = np.flatnonzero(seen.any(axis=0)) if point_parts is not None else np.zeros(0, int)
    n_surf = surf_k.size
    n_res = 3 * obs.size + W * P + n_surf
    block = P + 4  # per frame and point row: [d pts / d params, d pts / d offset, d pts / d scale]
    row_cols, gather = [], []
    for w, k in zip(*np.divmod(obs, K)):
        moving = cols[pj[k], :ncols[pj[k]]]
        c = np.concatenate([w * P + moving, W * P + 3 * k + np.arange(3), [n - 1]])
        sel = np.concatenate([moving, P + np.arange(4)])
        for a in range(3):
            row_cols.append(c)
            gather.append(((w * K + k) * 3 + a) * block + sel)
    # The neutral-pose prior's rows: one parameter each, a shoulder's flexion with the tilts
    # its hanging rest makes up for (HANGING_ARMS).
    hang = HANGING_ARMS
    for w in range(W):
        for i in range(P):
            if hang and i in _FLEX:
                row_cols.append(w * P + np.concatenate([[i], _TILTS]))
            else:
                row_cols.append(np.array([w * P + i]))
    row_cols += [np.array([W * P + 3 * k, W * P + 3 * k + 1, W * P + 3 * k + 2, n - 1])
                 for k in surf_k]
    # Functional joint centres: virtual points at the joints (offset 0, not unknowns).
    vj = np.array([j for j, _, _ in centre_obs], dtype=np.int64)
    V = vj.size
    c_pos = np.stack([c for _, c, _ in centre_obs], axis=1) if V else np.zeros((W, 0, 3))
    c_wht = np.stack([m for _, _, m in centre_obs], axis=1) if V else np.zeros((W, 0, 3, 3))
    c_obs = np.flatnonzero(np.all(np.isfinite(c_pos), axis=-1).ravel())  # (w, v) pairs
    c_gather = []
    for w, v in zip(*np.divmod(c_obs, max(V, 1))):
        moving = cols[vj[v], :ncols[vj[v]]]
        c = np.concatenate([w * P + moving, [n - 1]])
        sel = np.concatenate([moving, [P]])
        for a in range(3):
            row_cols.append(c)
            c_gather.append(((w * V + v) * 3 + a) * (P + 1) + sel)
    c_gather = np.concatenate(c_gather) if c_gather else np.zeros(0, np.int64)
    n_res += 3 * c_obs.size
    for _w, q in ties:
        row_cols.append(np.arange(W) * P + q)
    tie_w = np.array([w for w, _ in ties], dtype=np.int64)
    tie_q = np.array([q for _, q in ties], dtype=np.int64)
    tie_jac = (spine_prior * (np.eye(W)[tie_w] - 1.0 / W)).ravel()
    n_res += len(ties)
    pj_all = np.concatenate([pj, vj])
    zero_off = np.zeros((V, 3))
    indptr = np.concatenate([[0], np.cumsum([len(c) for c in row_cols])]).astype(np.int64)
    indices = np.concatenate(row_cols).astype(np.int64)
    gather = np.concatenate(gather) if gather else np.zeros(0, np.int64)
    if hang:
        prior_jac = np.concatenate([
            prior_w[w, i] * np.concatenate([[1.0], -_TILT_SIGNS]) if i in _FLEX
            else [prior_w[w, i]] for w in range(W) for i in range(P)])
    else:
        prior_jac = prior_w.ravel()
    last: list = [None, None, None]  # x, residuals, Jacobian of the latest evaluation

    def evaluate(x: np.ndarray) -> tuple[np.ndarray, csr_matrix]:
        if last[0] is not None and np.array_equal(last[0], x):
            return last[1], last[2]
        params, offsets = x[:W * P].reshape(W, P), x[W * P:W * P + 3 * K].reshape(K, 3)
        scale = x[-1]
        centres = DEFAULT_CENTRES * scale
        local = np.empty((W, K, 3, block))
        pts = np.empty((W, K, 3))
        c_local = np.empty((W, V, 3, P + 1))
        c_res = np.empty((W, V, 3))
        off_all = np.concatenate([offsets, zero_off])
        for w in range(W):
            allpts, pos, glob, jac = _kinematics(params[w], centres, pj_all, off_all, True)
            pts[w] = allpts[:K]
            local[w, :, :, :P] = jac[:K]
            local[w, :, :, P:P + 3] = glob[pj]
            # Joints lie at t + scale * (rest-shape terms), so d pos / d scale = (pos - t) / s.
            t = trans_sign * params[w, trans_param]
            local[w, :, :, P + 3] = (pos[pj] - t) / scale
            if V:
                d_scale = (pos[vj] - t) / scale
                cj = np.concatenate([jac[K:], d_scale[:, :, None]], axis=2)  # (V, 3, P+1)
                c_local[w] = np.einsum("vab,vbc->vac", c_wht[w], cj)
                c_res[w] = np.einsum("vab,vb->va", c_wht[w], allpts[K:] - c_pos[w])
        prior_res = params * prior_w
        if hang:  # the shoulders' flexion against the hanging rest
            prior_res[:, _FLEX] = prior_w[:, _FLEX] * (
                params[:, _FLEX] - (params[:, _TILTS] @ _TILT_SIGNS)[:, None])
        residuals = [(pts - points).reshape(W * K, 3)[obs].ravel(), prior_res.ravel()]
        values = [local.ravel()[gather], prior_jac]
        if point_parts is not None:
            off_s = offsets[surf_k]
            rest = DEFAULT_CENTRES[pj[surf_k]] + off_s / scale
            dist, grad = surface_distance(rest, seg_start[surf_k], seg_end[surf_k],
                                           seg_r0[surf_k], seg_r1[surf_k])
            residuals.append(surface * scale * dist)
            d_scale = surface * (dist - np.einsum("ka,ka->k", grad, off_s) / scale)
            values.append(np.column_stack([surface * grad, d_scale]).ravel())
        if V:
            residuals.append(c_res.reshape(W * V, 3)[c_obs].ravel())
            values.append(c_local.ravel()[c_gather])
        if ties:
            residuals.append(spine_prior * (params[tie_w, tie_q]
                                            - params[:, tie_q].mean(axis=0)))
            values.append(tie_jac)
        r = np.concatenate(residuals)
        J = csr_matrix((np.concatenate(values), indices, indptr), shape=(n_res, n))
        last[:] = [x.copy(), r, J]
        return r, J

    return _BodyProblem(W, K, x0, lo, hi, evaluate, 3 * obs.size)


OFF_SURFACE_M: float | None = 0.05
"""A key point whose offset the body estimate puts farther than this from its segment's
capsule surface (the estimated body's, at rest) was mismatched in the window, consistently
(:func:`offsets_off_surface`): the surface prior holds well-tracked points within 3 cm of it.
On seven studio sequences (390 known points) one was farther than 3 cm: 02_01 seed 2's right
forearm point, 175 mm off, matched onto the pelvis behind the forearm in all three views
(window error 236 mm); none of the others was over 50 mm off the truth in its window."""


def offsets_off_surface(body: Body, point_parts, limit: float | None,
                        offsets: np.ndarray | None = None) -> np.ndarray:
    """Indices of the key points whose offsets put them farther than ``limit`` metres from
    the surface of their segment's capsule (``point_parts``: each point's segment name; those
    of no segment are not judged) in the rest pose of ``body`` (its centres and girths): the
    known points' offsets, or ``offsets`` (K, 3; NaN rows not judged, e.g. provisional ones);
    none with ``limit`` None."""
    from shared.body import body_segments

    if limit is None:
        return np.zeros(0, np.int64)
    if offsets is None:
        offsets = np.where(body.known_mask[:, None], body.offsets, np.nan)
    segs = {sg.name: sg for sg in body_segments(body.centres, body.girths)}
    parts = list(point_parts)
    idx = np.array([k for k in np.flatnonzero(np.all(np.isfinite(offsets), axis=1))
                    if parts[k] in segs], np.int64)
    if not idx.size:
        return idx
    dist = capsule_distance(body.centres[body.point_joint[idx]] + offsets[idx],
                            [segs[parts[k]] for k in idx])
    return idx[np.abs(dist) > limit]


def capsule_distance(rest_points: np.ndarray, segments) -> np.ndarray:
    """Signed distance (K,) of rest-pose points (K, 3) from the surfaces of their
    ``segments`` (K ``shared.body`` segments: capsules of two radii)."""
    return surface_distance(rest_points, np.array([sg.start for sg in segments]),
                            np.array([sg.end for sg in segments]),
                            np.array([sg.r_start for sg in segments]),
                            np.array([sg.r_end for sg in segments]))[0]


def estimate_girths(pj: np.ndarray, offsets: np.ndarray, scale: float, point_parts, *,
                    min_points: int = 3, max_spread: float = 0.1,
                    limits: tuple[float, float] = (0.7, 1.4)) -> dict[str, float]:
    """Per segment with ``min_points`` or more key points, the median ratio of the points'
    distance from the bone to the generic body's radius there (in the rest pose, the body
    scaled out), where the points agree on it (median absolute deviation of the ratios at
    most ``max_spread``) and within ``limits``; other segments keep the generic girth (a guess
    from a few noisy points would deform the decoded body more than the generic one does).
    The body-surface prior of :func:`estimate_body` pulls points towards the generic surface,
    so these err towards 1."""
    from shared.body import body_segments

    segs = {sg.name: sg for sg in body_segments(DEFAULT_CENTRES)}
    parts = np.asarray(list(point_parts))
    rest = DEFAULT_CENTRES[pj] + offsets / scale
    out = {}
    for name in np.unique(parts):
        sel = np.flatnonzero(parts == name)
        if sel.size < min_points or name not in segs:
            continue
        sg = segs[name]
        axis = sg.end - sg.start
        t = np.clip((rest[sel] - sg.start) @ axis / (axis @ axis), 0, 1)
        d = np.linalg.norm(rest[sel] - (sg.start + t[:, None] * axis), axis=1)
        r = sg.r_start + (sg.r_end - sg.r_start) * t
        ratio = d / r
        g = float(np.median(ratio))
        if np.median(np.abs(ratio - g)) <= max_spread and limits[0] <= g <= limits[1]:
            out[str(name)] = g
    return out


def centre_observations(points: np.ndarray, point_parts, sigma: float) -> list:
    """Functional joint centres (:mod:`encoder.joint_centres`) of a window as the residual
    terms of :func:`_body_problem`: (joint index, positions, whitening), the whitening scaled
    so that a centre known to one standard deviation weighs like a point off by ``sigma``
    (the weight goes with ``sigma`` squared: a smaller ``sigma`` is a weaker centre)."""
    return _weighted(_centre_terms(points, point_parts), sigma)


def _centre_terms(points: np.ndarray, point_parts) -> list:
    """:func:`centre_observations` at ``sigma`` 1 (the functional centres, worked out once
    for any weight)."""
    from encoder.joint_centres import functional_centres

    out = []
    for jc in functional_centres(points, point_parts):
        ok = np.all(np.isfinite(jc.positions), axis=1)
        if ok.sum() < 3:
            continue
        unit = np.zeros(jc.cov.shape)
        e, U = np.linalg.eigh(jc.cov[ok])
        unit[ok] = np.einsum("wa,wba->wab", 1 / np.sqrt(np.maximum(e, 1e-12)), U)
        out.append((JOINT_INDEX[jc.joint], jc.positions, unit))
    return out


def _weighted(terms: list, sigma: float) -> list:
    """Centre terms of :func:`_centre_terms` with their whitening scaled by ``sigma``."""
    return [(j, pos, sigma * unit) for j, pos, unit in terms]


NOISY_POINT_RMS_M = 0.0012
"""Point RMS residual (m) of the body estimate's solution above which its window counts as
noisy (``estimate_body(noisy_centre_sigma=)``): tracked windows of the studio give 1.8 mm or
more, its true points 0.6 mm or less."""
NOISY_CENTRE_SIGMA = 0.0007
"""``estimate_body``'s joint-centre weight (m) for a noisy window (its ``noisy_centre_sigma``;
weaker than its ``centre_sigma`` of 2 mm: the weight goes with the square)."""
EXPLORE_LSMR_ITER: int | None = 30
"""Inner (LSMR) iterations of each trust-region step while :func:`estimate_body` explores its
starts; the winner is then converged with exact steps (None: exact steps throughout). The
truncated steps are cheaper and, damped, reach the better basin more often: on five studio
sequences (true key points) the window's MPJPE went 16.3 -> 10.3 mm (exact steps for every
start: 16.3 mm at about the same time)."""
START_NFEV = 20
"""Residual evaluations of each extra start's first solve (see ``estimate_body(starts=)``)."""


FAR_SIDE_COS = -0.3
"""A limb segment whose key points the body estimate puts behind their bone as the cameras
see it (the median over its points of the cosine between a point's offset across the bone and
its line of sight to the cameras, each the median over the window frames that saw it, below
this) is solved again mirrored (see :func:`far_side_segments`)."""
FLIP_HOLD_M = 0.01
"""Half width of the box that holds a mirrored segment's offsets in the first solve after the
mirror (then released)."""
FLIP_COST_TOL = 0.1
"""Largest relative increase of the window's cost that a mirrored solution may bring."""
_LIMB_JOINTS = tuple(JOINT_INDEX[s + j] for s in ("l_", "r_")
                     for j in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist"))


def far_side_segments(params: np.ndarray, offsets: np.ndarray, scale: float, pj: np.ndarray,
                      seen: np.ndarray, viewpoint: np.ndarray) -> dict[int, np.ndarray]:
    """Limb segments whose points lie on the far side of their bone from the cameras.

    The cameras see a limb's near side, so a point's offset from its segment's axis should
    point towards them; a window solution can put the bone on the other side of the points
    instead (the points and the surface prior alike are satisfied with the bone mirrored
    along the line of sight: 07_01's forearm, the gait's shanks, 4-9 cm off). For each limb
    segment (the thigh of the hip, ... the hand of the wrist) with seen points: the median
    over its points of the median over the frames that saw each of the cosine between the
    point's offset across the axis of the segment's capsule (``shared.body.body_segments``
    at the body's scale; heel to toe for a foot) and its line of sight to ``viewpoint``
    across that axis, both in the joint's frame. Returns joint index -> the unit direction
    (joint frame, across the axis) of the mean line of sight, for the segments below
    :data:`FAR_SIDE_COS`.
    """
    rots, trans = baps_to_pose_batch(params_to_values(params))
    centres = DEFAULT_CENTRES * scale
    pos, glob = forward_kinematics(rots, trans, centres)
    pts = pos[:, pj] + np.einsum("wkab,kb->wka", glob[:, pj], offsets)
    sight = np.asarray(viewpoint, float) - pts
    sight /= np.maximum(np.linalg.norm(sight, axis=-1, keepdims=True), 1e-12)
    sight_local = np.einsum("wkba,wkb->wka", glob[:, pj], sight)  # G^T s
    capsule = _joint_capsules(scale)
    out = {}
    for j in _LIMB_JOINTS:
        ks = np.flatnonzero((pj == j) & seen.any(axis=0))
        if not ks.size:
            continue
        sg = capsule[j]
        axis = (sg.end - sg.start) / np.linalg.norm(sg.end - sg.start)
        cos, dirs = [], []
        for k in ks:
            rest = centres[j] + offsets[k] - sg.start  # joint frames are the world's at rest
            d = rest - (rest @ axis) * axis
            u = sight_local[seen[:, k], k]
            u = u - np.outer(u @ axis, axis)
            dn, un = np.linalg.norm(d), np.linalg.norm(u, axis=1)
            ok = un > 1e-6
            if dn < 1e-6 or not ok.any():
                continue
            cos.append(np.median((u[ok] @ d) / (dn * un[ok])))
            dirs.append((u[ok] / un[ok, None]).mean(axis=0))
        if cos and np.median(cos) < FAR_SIDE_COS:
            m = np.mean(dirs, axis=0)
            m -= (m @ axis) * axis
            out[int(j)] = m / np.linalg.norm(m)
    return out


def _mirrored_offsets(offsets: np.ndarray, scale: float, pj: np.ndarray, joint: int,
                      direction: np.ndarray) -> np.ndarray:
    """The offsets (n, 3) of ``joint``'s points mirrored along ``direction`` (unit, across
    the axis of the segment's capsule) about the plane through that axis."""
    sg = _joint_capsules(scale)[joint]
    o = offsets[pj == joint]
    across = (DEFAULT_CENTRES[joint] * scale + o - sg.start) @ direction
    return o - 2 * across[:, None] * direction[None, :]


def _joint_capsules(scale: float) -> dict:
    """Joint index -> the capsule (``shared.body.body_segments``) of the segment it moves, on
    the default body at ``scale``."""
    from shared.body import body_segments

    return {JOINT_INDEX[sg.joint]: sg for sg in body_segments(DEFAULT_CENTRES * scale)}


def estimate_body(points: np.ndarray, point_joints, point_parts=None, *, prior: float = 0.002,
                  spine_prior: float = SPINE_PRIOR, surface: float = 2.0, max_nfev: int = 80,
                  robust_scale: float | None = 0.01,
                  centre_sigma: float | None = 0.002,
                  noisy_centre_sigma: float | None = NOISY_CENTRE_SIGMA,
                  starts: tuple[float, ...] = (8.0, 128.0),
                  viewpoint: np.ndarray | None = None,
                  fps: float | None = None) -> tuple[Body, np.ndarray]:
    """Estimate the body (scale, point offsets) and the poses of a window of frames.

    Parameters
    ----------
    points : ndarray of shape (W, K, 3)
        Triangulated key points, NaN where missing.
    point_joints : sequence of K joint names (the joint each point's segment hangs from).
    point_parts : sequence of K segment names, optional
        With them, a generic body model (``shared.body.body_segments``) keeps each point near
        its segment's surface (weight ``surface``), which fixes where the bones lie inside
        the point clouds.
    prior : float
        Weight (metres per radian) of the neutral-pose prior fixing end segments' gauge.
    spine_prior : float
        The same prior's weight on the spine (:data:`SPINE_PRIOR`).
    max_nfev : int
        Most residual evaluations of the solve (SciPy's trust-region reflective method, with
        the analytic sparse Jacobian).
    robust_scale : float or None
        Metres beyond which residuals are down-weighted (SciPy's ``soft_l1`` loss), so a few
        mistracked points do not bend the body; None solves plain least squares. 1 cm, about
        twice the tracked points' median 3-D error: against 2 cm the window's MPJPE on eight
        tracked studio windows went 40.1 -> 36.4 mm (0.75 cm: 35.5; 1.5 cm: 39.2), and the
        fit through tracking on ten sequences 36.8 -> 36.4 mm, on eight more 46.8 -> 39.9
        (0.75 cm: 38.0 on the ten). Redescending losses (Cauchy, arctan) and Huber's stall
        far from the truth (about 180 mm): they weigh the priors' residuals too; soft_l1 on
        the points' residuals alone (the priors', surface distances' and joint centres'
        squared) put three of the eight windows 120-170 mm off. On the studio's true points
        the 1 cm scale reaches the surface distances of points near the joints (skinning
        blends them), and the fit on every true point has 1.74 degrees of joint-angle error
        against 0.75 with 2 cm (MPJPE 0.89 mm either way).
    centre_sigma : float or None
        With ``point_parts``, the functional joint centres of neighbouring segments' point
        clusters (SCoRE, :mod:`encoder.joint_centres`) join the solve, each weighed by its
        covariance so that a centre known to one standard deviation counts like a point off by
        ``centre_sigma`` metres: they fix where the bones lie, which the points alone leave
        loosely determined over a short window. None leaves them out. The points alone leave
        each segment free to turn about its joint with the offsets turning back (a constant
        angle the window's motion cannot tell from the offsets): from 07_01's tracked window
        the fitted hip twist came out 14 degrees off and the shoulder flexion 16, so the right
        ankle sat 62 mm from the truth in every later frame, even fitted to the true
        points (1 mm with a body estimated from the true positions of the same tracked
        points, 6 mm fitting the tracked points themselves: the window's body, not the
        per-frame fit, is most of the error there; 39.2 -> 26.3 mm MPJPE over the frames
        after the window, open loop). The weight goes with ``centre_sigma`` squared (the
        residual of a centre one standard deviation off is ``centre_sigma`` metres): a smaller
        value is a weaker centre.
        Weaker centres everywhere were measured and not adopted: at 1 mm the fit through tracking on
        18 studio sequences went 37.8 -> 36.0 mm (14 of 18 better, 02_01 seed 3 28 -> 46;
        1.5 mm: 36.3, 0.7 mm: 37.5, 0.5 mm: 36.9) and ``bench fitting``'s tracked line
        29.8 -> 26.6 mm (BDP 1.35 -> 0.90 %), but its fit of the true key points went 4.6 ->
        9.1 mm and of every true point 0.9 -> 4.2 mm (1.5 mm: 8.3 and 1.0). The centres
        from tracked points are 2-40 cm off, 5-17 of their standard deviations (the cluster
        poses' errors are larger than their spread says); on clean points the skinned
        mesh's blending near the joints biases them.
    noisy_centre_sigma : float or None
        Where the solution's point RMS exceeds :data:`NOISY_POINT_RMS_M` (tracked points:
        1.8-14 mm on 18 studio sequences; true points 0.1-0.6 mm), the joint centres at this
        weight instead of ``centre_sigma`` (0.7 mm against 2: about an eighth of the weight)
        and the problem solved again from the solution (exact steps, ``max_nfev``): the
        centres from noisy points are far off (07_01's window: four of seven 5-12 of their
        standard deviations from the first solution), those from clean points close, so the
        clean fit needs them at full weight and the tracked one less. The fit through
        tracking on the 18
        sequences went 37.8 -> 33.7 mm on average (15 of 18 better; 0.6, 0.85, 1.0, 1.5 mm:
        34.8, 34.3, 35.7, 35.8; 0.5 and 0.3 mm put 08_01's seeds 0 and 2 at 86-107 mm) and
        ``bench fitting``'s tracked line 29.6 -> 22.8 mm, BDP 1.35 -> 0.54 %, while the fits
        of true points stay as they were (at 1 mm throughout they had gone 4.6 -> 9.1 mm on
        the key points). Solved from the starts again instead of from the solution, 1 mm gave
        36.0 mm; dropping the centres the first solution puts over 3 or 6 standard deviations
        off, 34.5 and 33.7. None: never.
    starts : tuple of float
        The solve falls into local minima: from its neutral-pose start, offsets absorb a bent
        knee or elbow (on the studio's gait, true key points: 30 mm MPJPE at a cost 90 times
        the truth's, which a start at the truth keeps at 0.4 mm). With ``point_parts``, every
        weight here gives one more start: a short solve (:data:`START_NFEV` evaluations) with
        the surface prior that much stronger, which puts the points on their segments and so
        the bones where the clouds say, then the full solve from there; the lowest cost wins.
        On five studio sequences (true key points) the two defaults, explored with truncated
        steps (:data:`EXPLORE_LSMR_ITER`), take the window's MPJPE from 28.9 to 10.3 mm on
        average (most of the rest: 07_01's segments without key points), at about twice the
        time of the neutral start alone (8.0 s against 3.6 s on a tracked gait window here).
    fps : float, optional
        The window's frame rate. With it, a runner's window (the solution's root faster than
        :data:`RUN_SPEED_M_S` in the median) bends each elbow no point of a frame moves to
        :data:`RUN_ELBOW_DEG` there, as :class:`PoseFitter` relaxes a runner's held elbow
        (nothing but the neutral-pose prior placed it: the bend is the run's neutral).
    viewpoint : ndarray of shape (3,), optional
        Where the cameras that saw the points stand (the encoder passes its rig's
        ``viewpoint``, the mean of its cameras' centres). They see the body's near side, so each point lies about its
        segment's radius from its bone towards them, and the start's root goes that far
        behind the cloud (with ``point_parts``; None: under the cloud's mean, right for points
        from all round the body). The cloud's mean put the start's root 100-160 mm in front of
        the true root on seven studio sequences (true key points), with the radius 50-90 mm.
        The tracked windows fall into fewer basins of offsets that absorb a misplaced root:
        started from the true poses, 02_01 seed 3's window reaches a lower cost than its own
        solution (0.0038 against 0.0064) and 21 mm instead of 47; from the true root
        translation alone, 26 mm at a lower cost too. The fit through tracking on the 18
        studio sequences went 33.7 -> 31.9 mm on average (11 better, 3 worse by 0.7-11 mm);
        2/pi of the radius (the mean depth of a visible half-cylinder's points): 32.3.
        With it, too, a limb segment the solution puts behind its own points
        (:func:`far_side_segments`) is solved again with its offsets mirrored along the line
        of sight, and the mirror kept where the segment then lies on the near side at a cost
        at most :data:`FLIP_COST_TOL` higher: the points and the surface prior are as happy
        with the bone on either side of them, and the window had settled on the far side for
        07_01's left forearm (elbow 78 mm off), 02_01 seed 2's right foot (ankle 87 mm), the
        gait seed 3's left shank and foot (knee 93 mm). Through tracking, MPJPE 29.96 ->
        28.88 mm on the 18 studio sequences the tracker was tuned on and 36.90 -> 34.66 on 12
        others (07_01 seeds 4-6, 02_01 seeds 4-6, 08_01 seeds 3-5, gait seeds 7-9): 10 of the
        30 changed, 8 for the better (07_01 seed 5 47.6 -> 29.6, seed 3 45.1 -> 35.4, 02_01
        seed 2 23.0 -> 18.2, gait seed 3 26.1 -> 19.9), two worse (07_01 seed 2 27.4 -> 29.9:
        its right forearm fixed, the left arm, held by the gait prior, further off; 08_01 seed
        0 by 0.1). Measured with the axis through the joint and its child instead of the
        capsule's (a foot's from the heel to the toe): 29.54 and 35.45 mm.

    Returns
    -------
    body : Body
    params : ndarray of shape (W, P)
    """
    points = np.asarray(points, dtype=float)
    pj = np.array([JOINT_INDEX[j] for j in point_joints], dtype=np.int64)
    seen = np.all(np.isfinite(points), axis=-1)
    if seen[0].sum() < 6:
        raise ValueError(f"points: too few key points seen in the first frame ({seen[0].sum()})")

    def solve(pr, x_start, nfev=max_nfev, inner=EXPLORE_LSMR_ITER):
        return least_squares(lambda x: pr.evaluate(x)[0], x_start,
                             jac=lambda x: pr.evaluate(x)[1], bounds=(pr.lo, pr.hi),
                             method="trf", x_scale="jac", max_nfev=nfev,
                             tr_options={} if inner is None else {"maxiter": inner},
                             loss="linear" if robust_scale is None else "soft_l1",
                             f_scale=1.0 if robust_scale is None else robust_scale)

    terms = [] if point_parts is None or centre_sigma is None else \
        _centre_terms(points, point_parts)

    def solve_all(sigma, x0=None):
        """The problem with the joint centres at ``sigma``, its solution (from the starts,
        or converged from ``x0``) and the points' RMS residual."""
        obs = _weighted(terms, sigma)
        prob = _body_problem(points, pj, point_parts, prior, surface, obs, spine_prior,
                             viewpoint)
        if x0 is not None:
            sol = solve(prob, x0, inner=None)
        else:
            sol = solve(prob, prob.x0)
            for w_surf in starts if point_parts is not None else ():
                pre = solve(_body_problem(points, pj, point_parts, prior, w_surf, obs,
                                          spine_prior, viewpoint), prob.x0, START_NFEV)
                alt = solve(prob, pre.x)
                log.debug("body estimate: start with surface weight %g: cost %.3g (best %.3g)",
                          w_surf, alt.cost, sol.cost)
                if alt.cost < sol.cost:
                    sol = alt
            if EXPLORE_LSMR_ITER is not None:
                sol = solve(prob, sol.x, inner=None)  # converge the winner with exact steps
        n_pts = prob.n_point_residuals
        rms = np.sqrt(np.mean(sol.fun[:n_pts] ** 2)) if n_pts else np.nan
        return prob, sol, rms

    prob, sol, rms = solve_all(centre_sigma)
    sigma = centre_sigma
    if noisy_centre_sigma is not None and centre_sigma is not None and rms > NOISY_POINT_RMS_M:
        # Centres from noisy points are far off: solved again with them weaker, from the
        # solution (see noisy_centre_sigma).
        log.info("body estimate: points %.1f mm RMS off (noisy: over %.1f mm); solved again "
                 "with the joint centres at %.1f mm", rms * 1e3, NOISY_POINT_RMS_M * 1e3,
                 noisy_centre_sigma * 1e3)
        prob, sol, rms = solve_all(noisy_centre_sigma, sol.x)
        sigma = noisy_centre_sigma
    if viewpoint is not None and point_parts is not None:
        sol, rms = _mirror_far_sides(prob, sol, rms, pj, seen, viewpoint, solve)
    if WINDOW_POSTURE:
        prob = _body_problem(points, pj, point_parts, prior, surface, _weighted(terms, sigma),
                             spine_prior, viewpoint, tie=True)
        lo, hi = prob.lo.copy(), prob.hi.copy()
        lo[-1], hi[-1] = sol.x[-1] - 1e-6, sol.x[-1] + 1e-6  # the scale held
        sol = solve(replace(prob, lo=lo, hi=hi), sol.x, inner=None)
        n_pts = prob.n_point_residuals
        rms = np.sqrt(np.mean(sol.fun[:n_pts] ** 2)) if n_pts else np.nan
    params, offsets, scale = prob.unpack(sol.x)
    if fps is not None:
        params = _bend_runners_elbows(params, pj, seen, fps)
    # The evaluation cap is the usual end (more evaluations changed nothing: tracked
    # windows of 07_01, 02_01, 08_01 at 80, 200 and 400 gave the same fit within 1 mm).
    how = (f"stopped at its {max_nfev} evaluations" if sol.status == 0
           else "converged")
    log.info("body estimate: scale %.4f, point RMS %.1f mm over %d frames (%s)", scale,
             rms * 1e3, prob.W, how)
    # A point the window never saw keeps the offset it started from (none: it sits at its
    # joint): it is not known, so the fit neither uses nor predicts it, and it says nothing of
    # its segment's girth.
    known = seen.any(axis=0)
    girths = None if point_parts is None else estimate_girths(
        pj[known], offsets[known], scale, np.asarray(list(point_parts))[known])
    if not known.all():
        log.info("body estimate: %d of %d key points never seen in the window; the fit "
                 "leaves them out", int((~known).sum()), len(known))
    return Body(DEFAULT_CENTRES * scale, pj, offsets, float(scale), girths, known), params


def _bend_runners_elbows(params: np.ndarray, pj: np.ndarray, seen: np.ndarray, fps: float
                         ) -> np.ndarray:
    """The window's poses (W, P) with, if the root runs (its median speed above
    :data:`RUN_SPEED_M_S`), each frame's elbows that none of its seen points (``seen`` (W, K)
    on joints ``pj``) moves bent to :data:`RUN_ELBOW_DEG`."""
    if RUN_ELBOW_DEG is None or not runs(params[:, _IS_TRANSLATION], fps):
        return params
    out = params.copy()
    for w in range(len(params)):
        free = _ELBOWS[~observed_dofs(pj[seen[w]])[_ELBOWS]]
        out[w, free] = np.radians(RUN_ELBOW_DEG)
    if not np.array_equal(out, params):
        log.info("body estimate: a runner: elbows no point moves bent to %.0f degrees",
                 RUN_ELBOW_DEG)
    return out


def runs(roots: np.ndarray, fps: float) -> bool:
    """Whether root translations (n, 3) of consecutive frames at ``fps`` are a runner's: their
    median speed above :data:`RUN_SPEED_M_S` (three frames at least)."""
    roots = np.asarray(roots, dtype=float)
    if len(roots) < 3:
        return False
    step = np.linalg.norm(np.diff(roots, axis=0), axis=1)
    return bool(np.median(step) * fps > RUN_SPEED_M_S)


def _mirror_far_sides(prob, sol, rms, pj, seen, viewpoint, solve):
    """The window's solution with the segments :func:`far_side_segments` finds solved again
    with their offsets mirrored along the line of sight (held within :data:`FLIP_HOLD_M` of the
    mirror for :data:`START_NFEV` evaluations, then released); taken where those segments then
    lie on the near side at a cost at most :data:`FLIP_COST_TOL` higher."""
    params, offsets, scale = prob.unpack(sol.x)
    far = far_side_segments(params, offsets, scale, pj, seen, viewpoint)
    if not far:
        return sol, rms
    W = prob.W
    x, lo, hi = sol.x.copy(), prob.lo.copy(), prob.hi.copy()
    for j, u in far.items():
        for k, o in zip(np.flatnonzero(pj == j), _mirrored_offsets(offsets, scale, pj, j, u),
                        strict=True):
            at = slice(W * P + 3 * k, W * P + 3 * k + 3)
            x[at] = o
            lo[at] = np.maximum(o - FLIP_HOLD_M, prob.lo[at])
            hi[at] = np.minimum(o + FLIP_HOLD_M, prob.hi[at])
    x = np.clip(x, lo + 1e-9, hi - 1e-9)
    pre = solve(replace(prob, lo=lo, hi=hi), x, START_NFEV)
    alt = solve(prob, np.clip(pre.x, prob.lo + 1e-9, prob.hi - 1e-9), inner=None)
    a_params, a_offsets, a_scale = prob.unpack(alt.x)
    still = far_side_segments(a_params, a_offsets, a_scale, pj, seen, viewpoint)
    names = ", ".join(JOINT_NAMES[j] for j in far)
    if any(j in still for j in far) or alt.cost > sol.cost * (1 + FLIP_COST_TOL):
        log.info("body estimate: %s behind their bones; mirrored, cost %.3g against %.3g, %s: "
                 "kept", names, alt.cost, sol.cost,
                 "still behind" if any(j in still for j in far) else "dearer")
        return sol, rms
    n_pts = prob.n_point_residuals
    a_rms = np.sqrt(np.mean(alt.fun[:n_pts] ** 2)) if n_pts else np.nan
    log.info("body estimate: %s behind their bones; solved again mirrored (cost %.3g against "
             "%.3g, point RMS %.1f -> %.1f mm)", names, alt.cost, sol.cost, rms * 1e3,
             a_rms * 1e3)
    return alt, a_rms


def observed_dofs(point_joint: np.ndarray) -> np.ndarray:
    """Which fitted degrees of freedom (P,) bool move at least one point hanging from
    ``point_joint`` (joint indices of the points seen)."""
    cols, ncols = _TABLES[9], _TABLES[10]
    observed = np.zeros(P, bool)
    for j in np.unique(np.asarray(point_joint, dtype=np.int64)):
        observed[cols[j, :ncols[j]]] = True
    return observed


def held_limbs(observed: np.ndarray) -> tuple[np.ndarray, set[str]]:
    """A pose's held limbs given its observed degrees of freedom (P,) bool
    (:func:`observed_dofs`): the indices (n,) into the pose parameters of every limb rotation
    no seen point moves, and the names of the limb joints (shoulders to wrists, hips to ankles)
    among their joints; none (empty, empty) where no such joint is held."""
    held = np.flatnonzero(~observed & ~_IS_TRANSLATION & (_MIRROR >= 0))
    joints = {_PARAM_JOINT[i] for i in held} & LIMB_OF_JOINT.keys()
    return (held, joints) if joints else (np.zeros(0, np.int64), set())


def offsets_in_poses(poses: np.ndarray, points: np.ndarray, centres: np.ndarray,
                     point_joint: np.ndarray) -> np.ndarray:
    """Each key point's offset (K, 3) from its joint as poses ``poses`` (W, P) on joint
    ``centres`` put it: the median over the frames of ``points`` (W, K, 3) that place it of
    ``G_j^T (X - p_j)``, its place in its joint's frame; NaN for a point no frame places."""
    poses = np.asarray(poses, float)
    points = np.asarray(points, float)
    if poses.ndim != 2 or poses.shape[1] != P or points.shape != (len(poses), len(point_joint), 3):
        raise ValueError(f"poses must be (W, {P}) and points (W, {len(point_joint)}, 3), got "
                         f"{poses.shape} and {points.shape}")
    seen = np.all(np.isfinite(points), axis=-1)  # (W, K)
    out = np.full((len(point_joint), 3), np.nan)
    idx = np.flatnonzero(seen.any(axis=0))
    if not idx.size:
        return out
    rots, trans = baps_to_pose_batch(params_to_values(poses))
    pos, glob = forward_kinematics(rots, trans, centres)
    j = np.asarray(point_joint)[idx]
    offs = np.einsum("wkba,wkb->wka", glob[:, j], points[:, idx] - pos[:, j])  # G^T (X - p)
    offs[~seen[:, idx]] = np.nan
    out[idx] = np.nanmedian(offs, axis=0)
    return out


LEARN_FRAMES = 3
LEARN_SPREAD_M = 0.01
LEARN_REACH_M = 0.15
"""A key point the body estimate never saw (``Body.known`` False) gets its offset once
:class:`PoseFitter` has seen it in :data:`LEARN_FRAMES` frames whose fits placed its segment
from other points, with the offsets of those frames within :data:`LEARN_SPREAD_M` of their
median and the median within :data:`LEARN_REACH_M` of its joint, where the body estimate left
it (the tracker's ``GUESS_DEPTH_M``); the median is taken, and from then on the fit
uses and predicts the point."""

HELD_DECAY = 0.9
"""Per-frame factor by which :class:`PoseFitter` relaxes a rotation no seen point moves
towards the rest pose (where the gait prior, :data:`GAIT_HALF_PERIOD_S`, has nothing seen to
mirror); with the rest-pose prior against the smoothness (defaults) it is
0.865 a frame, a half-life of about 5 frames (0.19 s at 25 fps; the prior alone, as before,
gave 0.96). On five studio sequences: fit MPJPE 46.7 -> 43.6 mm on 02_01, 62.0 -> 60.8 on a
gait, the others within 0.1 mm."""
RUN_ELBOW_DEG: float | None = 85.0
"""Where the subject runs (the fitted root's median speed over the last
:data:`RUN_SPEED_FRAMES` frames above :data:`RUN_SPEED_M_S`), a held elbow (no seen point moves
its flexion) relaxes towards this flexion instead of the straight rest arm: runners carry
their arms bent (the CMU runs 02_03 and 09_01: 80-103 degrees on average, 8-13 either way,
against the walks' 14-30), and a lost forearm held straight drops the hand by a forearm's
length (02_03's wrists about 300 mm off, the elbows 40-230). None: always straight."""
RUN_SPEED_M_S = 2.4
"""Root speed above which :func:`runs` takes the subject to run (:class:`PoseFitter` over its
last :data:`RUN_SPEED_FRAMES` fits, :func:`estimate_body` over its window): the studio's walks
move at 1.2-1.7 m/s in the median (at most 2.1), its runs at 2.8-3.7 (at least 2.2); people
change from walking to running at about 2 m/s."""
RUN_SPEED_FRAMES = 6
"""Fits over which :meth:`PoseFitter.running` takes the root's median speed."""
SMOOTH_TRANSLATION = 0.1
"""Weight of the per-frame fit's smoothness term on the root's translation (against 1 on a
point's metres), now that it pulls towards the constant-velocity prediction
(:data:`ROOT_MOVES_ON`), against acceleration. From 0.3 (``bapcast bench sequences``): the
walking sets 16.43 / 17.96 -> 15.85 / 17.64 mm (without 08_01 -0.00 / -0.20), joint angles
7.51 / 7.97 -> 7.46 / 7.83 degrees, the tracking's 3-D RMS 12.96 / 14.39 -> 11.62 / 13.40 mm;
the runs 89.7 -> 84.5 mm (angles 27.5 -> 28.3). At 0.03 the held-out set went to 19.39 mm, the
runs to 85.5; at 1.0 the runs to 138."""
ROOT_MOVES_ON = True
"""The per-frame fit's smoothness term holds the root's translation to its constant-velocity
prediction (a pull against acceleration) rather than to the last frame's place (a pull against
motion, which held a body back wherever its points were few: 09_01's runner, 14 cm a frame,
stopped 0.65 m short as it left the view, the fit's root moving 56 mm where the truth moved
149 with 14 points seen). The joint angles keep their pull to the last frame (the pull to
their prediction as well: the runs 92.7 mm, and with the root's turn and tilts 91.6).
``bapcast bench sequences``: the runs 112.3 -> 89.7 mm (every one of the eight better), the
walking sets 16.77 / 18.10 -> 16.43 / 17.96 mm (14 and 8 better, 3 and 4 worse; without 08_01
-0.54 / -0.29), joint angles 7.46 / 8.06 -> 7.51 / 7.97 degrees; the tracking's 3-D RMS 12.08 /
13.37 -> 12.96 / 14.39 mm, a few gross points (07_01 seed 4's worst 95 -> 562 mm) that the
fit's outlier test drops."""


class PoseFitter:
    """Per-frame pose fit with the body fixed, warm-started and smoothed over time.

    Each frame minimises ``|pts(x) - points|^2 + |smooth (x - x_prev)|^2 + |prior x|^2`` (seen
    points only; no prior on translations; the root's translation smoothed towards its
    constant-velocity prediction instead of ``x_prev``, :data:`ROOT_MOVES_ON`) over the joint
    limits, by a bounded (projected)
    Levenberg-Marquardt with the analytic Jacobian, started from the constant-velocity
    prediction. ``max_nfev`` caps the evaluations (of residuals with the Jacobian) per frame;
    the solve stops earlier once a step moves no parameter by more than ``xtol`` (rad or m)
    or lowers the cost by less than ``ftol`` relative. Parameters no seen point moves are
    held: a limb's take its counterpart's fitted value of ``gait_half_period`` seconds before
    (``fps`` frames a second) where the counterpart was seen then, else they relax towards the
    rest pose (:data:`HELD_DECAY`; a runner's elbows towards :data:`RUN_ELBOW_DEG`, see
    :meth:`running`); ``gait_half_period=None`` turns the gait prior off.
    """

    def __init__(self, body: Body, *, smooth: float = 0.01,
                 smooth_translation: float = SMOOTH_TRANSLATION,
                 prior: float = 0.002, spine_prior: float = SPINE_PRIOR, max_nfev: int = 12,
                 xtol: float = 1e-7, ftol: float = 1e-10,
                 outlier_m: float | None = 0.03, fps: float = 25.0,
                 gait_half_period: float | None = GAIT_HALF_PERIOD_S) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps!r}")
        if gait_half_period is not None and not gait_half_period > 0:
            raise ValueError(f"gait_half_period must be positive or None, got "
                             f"{gait_half_period!r}")
        self.body = body
        # Frames of the gait prior's delay (0: off; see GAIT_HALF_PERIOD_S).
        self._half = (0 if gait_half_period is None
                      else max(1, round(gait_half_period * fps)))
        self._fps = float(fps)
        self._half_default = self._half
        self._hist: list[tuple[np.ndarray, np.ndarray]] = []  # (params, observed), oldest first
        # The subject's own half stride (GAIT_ADAPT): frames fitted, the hips' flexion
        # difference's last confident sample (frame, value) and its zero crossings (frames).
        self._frames_fitted = 0
        self._phase_last: tuple[int, float] | None = None
        self._crossings: list[float] = []
        self._roots: list[np.ndarray] = []  # the last fitted root translations (RUN_SPEED_*)
        self.outlier_m = outlier_m  # refit without points the body misses by more (m)
        self._w_smooth = np.where(_IS_TRANSLATION, smooth_translation, smooth)
        self._w_prior = np.where(_IS_TRANSLATION, 0.0, prior)
        # Where the pelvis is not seen, the spine stiffer (SPINE_PRIOR).
        self._w_prior_loose = np.where(_SPINE, max(spine_prior, prior), self._w_prior)
        self._on_pelvis = np.isin(body.point_joint, _PELVIS_JOINTS)
        self._max_nfev = int(max_nfev)
        self._xtol = float(xtol)
        self._ftol = float(ftol)
        self._centres = np.ascontiguousarray(body.centres, dtype=float)
        self._pj = np.ascontiguousarray(body.point_joint, dtype=np.int64)
        self._off = np.array(body.offsets, dtype=float)  # own copies: learned points change them
        self._known = body.known_mask.copy()
        self._prev: np.ndarray | None = None
        self._prev2: np.ndarray | None = None
        # The spine's posture (P,; zero but for the vl5 and vt1 tilts) its prior pulls
        # towards: the body estimate's window's mean (reset(history=)), else the rest pose
        # (None).
        self._posture: np.ndarray | None = None
        self._learning: dict[int, list[np.ndarray]] = {}  # unknown point -> offsets seen
        # Provisional offsets of unknown points (place_provisional; NaN: none): predicted,
        # not fitted.
        self._prov_off = np.full((len(self._pj), 3), np.nan)
        self.last_learned = np.zeros(0, dtype=np.int64)  # points the last fit learned
        self.last_rms = np.nan
        self.last_nfev = 0
        self.last_outliers = np.zeros(0, dtype=np.int64)  # points the last fit left out
        # The last fit's points (K, 3) and those it used (K,) bool (seen, known, not outliers).
        self.last_points: np.ndarray | None = None
        self.last_kept: np.ndarray | None = None
        self._observed: np.ndarray | None = None  # DOFs the last fit's seen points moved
        self._joint_points = np.zeros(len(JOINT_NAMES), dtype=np.int64)  # per joint, last fit

    def reset(self, params: np.ndarray | None = None, *,
              history: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Start again from pose ``params`` (P,), e.g. the body estimate's last frame; with
        ``history`` = (poses (W, P), key points (W, K, 3)) of the frames that led to it (the
        body estimate's window, oldest first), the gait prior can draw on them at once."""
        self._prev = None if params is None else np.asarray(params, float).copy()
        self._prev2 = None
        self._hist = []
        self._roots = []
        self._phase_last, self._crossings = None, []  # the half stride learned so far stays
        if history is None:
            return
        poses, points = (np.asarray(h, float) for h in history)
        if poses.ndim != 2 or poses.shape[1] != P or points.shape[:1] != poses.shape[:1]:
            raise ValueError(f"history must be poses (W, {P}) and points (W, K, 3) of "
                             f"the same W frames, got {poses.shape} and {points.shape}")
        if POSTURE_PRIOR:
            self._posture = np.where(_POSTURE, poses.mean(axis=0), 0.0)
        self._roots = [x[_IS_TRANSLATION] for x in poses[-RUN_SPEED_FRAMES:]]
        if not self._half:
            return
        for x, pts in zip(poses, points):
            seen = np.all(np.isfinite(pts), axis=-1) & self._known
            observed = observed_dofs(self._pj[seen])
            self._note_gait(x, observed)
            self._hist.append((x.copy(), observed))
        del self._hist[:-self._hist_len()]

    def running(self) -> bool:
        """Whether the subject runs: the fitted root's median speed over the last
        :data:`RUN_SPEED_FRAMES` frames above :data:`RUN_SPEED_M_S`."""
        return runs(np.array(self._roots).reshape(-1, 3), self._fps)

    def _hist_len(self) -> int:
        """Frames of history the gait prior keeps: its longest delay."""
        return max(self._half, round(GAIT_HALF_PERIOD_MAX_S * self._fps)) if GAIT_ADAPT \
            else self._half

    def _note_gait(self, x: np.ndarray, observed: np.ndarray) -> None:
        """Follow the subject's half stride (:data:`GAIT_ADAPT`) from a fitted pose ``x`` whose
        observed degrees of freedom are ``observed``."""
        t = self._frames_fitted
        self._frames_fitted += 1
        if not GAIT_ADAPT or not observed[_HIPS].all():
            return
        d = float(x[_HIPS[0]] - x[_HIPS[1]])
        if abs(d) < GAIT_PHASE_MIN:
            return
        last = self._phase_last
        self._phase_last = (t, d)
        if last is None or (last[1] > 0) == (d > 0):
            return
        t0, d0 = last
        self._crossings.append(t0 + (t - t0) * d0 / (d0 - d))
        if len(self._crossings) >= 2:
            half = float(np.median(np.diff(self._crossings[-5:])))
            lo, hi = GAIT_HALF_PERIOD_MIN_S * self._fps, GAIT_HALF_PERIOD_MAX_S * self._fps
            half = min(max(half, lo), hi)
            # Only a clearly other gait (a run) moves it off the walk's default.
            far = abs(half - self._half_default) > GAIT_ADAPT_MIN_S * self._fps
            self._half = max(1, round(half)) if far else self._half_default

    def predict(self) -> np.ndarray | None:
        """Constant-velocity prediction of the next pose (P,) or None before the first fit."""
        if self._prev is None:
            return None
        if self._prev2 is None:
            return self._prev.copy()
        return self._prev + (self._prev - self._prev2)

    def predicted_points(self) -> np.ndarray | None:
        """Key points (K, 3) of the predicted next pose (for re-acquiring lost points)."""
        state = self.predicted_body()
        return None if state is None else state[0]

    def predicted_body(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The predicted next pose's key points (K, 3; NaN where the offset is unknown),
        world joint positions (J, 3) and rotations (J, 3, 3); None before the first fit."""
        pred = self.predict()
        if pred is None:
            return None
        pts, pos, glob, _ = _kinematics(pred, self._centres, self._pj, self._off)
        prov = np.flatnonzero(self.provisional)
        if prov.size:
            j = self._pj[prov]
            pts[prov] = pos[j] + np.einsum("kab,kb->ka", glob[j], self._prov_off[prov])
        pts[~(self._known | self.provisional)] = np.nan  # no offset: no place to predict
        return pts, pos, glob

    def guessed_points(self) -> np.ndarray | None:
        """Rough places (K, 3) in the predicted next pose of the points whose offsets are not
        known (at their joints, where the body estimate left them; NaN for the others), for
        the tracker to search for them (``Tracker.step(guessed_points=)``); None before the
        first fit."""
        pred = self.predict()
        if pred is None:
            return None
        pts = _kinematics(pred, self._centres, self._pj, self._off)[0]
        pts[self._known | self.provisional] = np.nan
        return pts

    @property
    def provisional(self) -> np.ndarray:
        """Which key points (K,) bool have a provisional offset (:meth:`place_provisional`)
        and no learned one yet."""
        return np.isfinite(self._prov_off[:, 0]) & ~self._known

    def drop_provisional(self, which) -> None:
        """Take the provisional offsets of points ``which`` (indices) back (e.g. off their
        segment's surface: :func:`offsets_off_surface`): they are not predicted until learned."""
        self._prov_off[np.asarray(which, dtype=np.int64)] = np.nan

    def place_provisional(self, poses: np.ndarray, points: np.ndarray, which) -> np.ndarray:
        """Provisional offsets for the unknown points ``which`` (K,) bool: each the median, over
        the frames of ``poses`` (W, P) and ``points`` (W, K, 3) that placed it, of its place in
        its joint's frame. Such a point was seen too seldom for the body estimate (a hand
        matched in the frame it was picked in and lost in the next: 08_01's hands were then
        never predicted, so never searched for): :meth:`predicted_body` predicts it from
        then on, and the fit still leaves it out until it has learned its offset
        (:data:`LEARN_FRAMES`). Returns the indices placed."""
        poses = np.asarray(poses, float)
        points = np.asarray(points, float)
        if poses.ndim != 2 or poses.shape[1] != P or points.shape != (len(poses), len(self._pj), 3):
            raise ValueError(f"poses must be (W, {P}) and points (W, {len(self._pj)}, 3), got "
                             f"{poses.shape} and {points.shape}")
        which = np.asarray(which, bool) & ~self._known
        seen = np.all(np.isfinite(points), axis=-1)  # (W, K)
        idx = np.flatnonzero(which & seen.any(axis=0))
        if not idx.size:
            return idx
        self._prov_off[idx] = offsets_in_poses(poses, points[:, idx], self._centres,
                                               self._pj[idx])
        return idx

    def set_offsets(self, which: np.ndarray, offsets: np.ndarray) -> None:
        """Give the known key points ``which`` (indices) the offsets ``offsets`` (n, 3): the
        fit, its predictions and :attr:`body` use them from the next frame on."""
        which = np.asarray(which, dtype=np.int64)
        offsets = np.asarray(offsets, float)
        if offsets.shape != (which.size, 3) or not np.isfinite(offsets).all():
            raise ValueError(f"offsets must be finite, ({which.size}, 3), got {offsets.shape}")
        if not self._known[which].all():
            raise ValueError("set_offsets: only known points' offsets are set (the others "
                             "are learned: place_provisional, LEARN_FRAMES)")
        self._off[which] = offsets
        self.body = replace(self.body, offsets=self._off.copy())

    @property
    def provisional_offsets(self) -> np.ndarray:
        """The provisional offsets (K, 3) of :attr:`provisional` points (NaN elsewhere)."""
        return np.where(self.provisional[:, None], self._prov_off, np.nan)

    def prediction_reliable(self) -> np.ndarray:
        """Which key points' predictions (K,) bool rest on a seen skeleton: every degree of
        freedom that moves the point, but those of its own segment's joint, was determined by
        seen points in the last fit (a lost foot on a tracked shank: its place is known up to
        the ankle's turn). False for all before the first fit."""
        if self._observed is None:
            return np.zeros(len(self._pj), bool)
        return ~(_ABOVE[self._pj] & ~self._observed).any(axis=1) & self._known

    def joints_located(self, min_points: int = 0) -> np.ndarray:
        """Which joints' segments (J,) bool the last fit placed from seen points: every degree
        of freedom that moves the segment, its own joint's included, was observed (by points
        on it or below it), and at least ``min_points`` of the segment's own points with a
        known offset were seen and kept (one leaves a foot's turn about it open). False for
        all before the first fit."""
        if self._observed is None:
            return np.zeros(len(JOINT_NAMES), bool)
        cols, ncols = _TABLES[9], _TABLES[10]
        located = np.array([self._observed[cols[j, :ncols[j]]].all() for j in range(len(cols))])
        return located & (self._joint_points >= min_points)

    @property
    def centres(self) -> np.ndarray:
        """The body's joint centres (J, 3) the fit poses."""
        return self._centres

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint limits (P,) each: lower and upper bounds of the pose parameters."""
        return _LOWER, _UPPER

    def held_limbs(self) -> tuple[np.ndarray, set[str]]:
        """The last fit's held limbs (:func:`held_limbs`); none before the first fit."""
        if self._observed is None:
            return np.zeros(0, np.int64), set()
        return held_limbs(self._observed)

    def fit(self, points: np.ndarray) -> np.ndarray:
        """Pose parameters (P,) for one frame of key points (K, 3), NaN = missing."""
        points = np.asarray(points, dtype=float)
        seen = np.all(np.isfinite(points), axis=-1) & self._known
        x_pred = self.predict()
        if x_pred is None:
            raise RuntimeError("PoseFitter.fit needs reset(params) with an initial pose first")
        # Degrees of freedom no seen point depends on are not extrapolated (the
        # constant-velocity prediction would swing an unseen limb further every frame): they
        # relax from the last pose towards the rest pose by HELD_DECAY a frame (solve and
        # smoothness anchor alike), so a limb unseen for long stands as at rest rather than
        # frozen mid-swing.
        self._observed = observed_dofs(self._pj[seen])
        unseen = ~self._observed
        held = unseen & ~_IS_TRANSLATION
        rest = hanging_rest(self._prev)
        bent = np.zeros(P, bool)  # the rest's elbows bent: a run's arms are carried so
        if RUN_ELBOW_DEG is not None and self.running():
            bent[_ELBOWS] = True
            rest[_ELBOWS] = np.radians(RUN_ELBOW_DEG)
        x_pred = np.where(held, rest + HELD_DECAY * (self._prev - rest),
                          np.where(unseen, self._prev, x_pred))  # an unseen root stays
        # The gait prior: a held limb parameter takes its counterpart's value of half a stride
        # before, where that was seen (GAIT_HALF_PERIOD_S).
        if self._half and len(self._hist) >= self._half:
            past, past_seen = self._hist[-self._half]
            limb = held & (_MIRROR >= 0)
            m = np.where(limb, _MIRROR, 0)
            x_pred = np.where(limb & past_seen[m], past[m], x_pred)
        x0 = np.clip(x_pred, _LOWER, _UPPER)
        n_seen = int(seen.sum())
        self.last_outliers = np.zeros(0, dtype=np.int64)
        if n_seen < 3:
            log.debug("only %d points seen: holding the predicted pose", n_seen)
            result = x0
            self.last_nfev = 0
        else:
            moving = held | (_IS_TRANSLATION & ROOT_MOVES_ON)
            anchor = np.ascontiguousarray(np.where(moving, x_pred, self._prev), dtype=float)
            pelvis = int((seen & self._on_pelvis).sum())
            w_prior = self._w_prior if pelvis >= PELVIS_POINTS else self._w_prior_loose

            ws2, wp2 = self._w_smooth ** 2, w_prior ** 2
            target = rest.copy()
            towards = np.zeros(P, bool)
            towards[_FLEX] = HANGING_ARMS
            towards |= bent & held  # a held elbow's prior towards a run's bent arm
            if self._posture is not None:
                target[_POSTURE] = self._posture[_POSTURE]
                towards |= _POSTURE
            towards &= wp2 > 0
            if towards.any():
                # The prior towards a posture (the spine's, the hanging arms') folded into the
                # smoothness term (ws2 (x - a)^2 + wp2 (x - t)^2 = (ws2 + wp2) (x - a')^2 + c).
                a2 = np.where(towards, (ws2 * anchor + wp2 * target) / (ws2 + wp2), anchor)
                anchor = np.ascontiguousarray(a2)
                ws2 = np.where(towards, ws2 + wp2, ws2)
                wp2 = np.where(towards, 0.0, wp2)

            def solve(use):
                return _solve_pose(
                    x0, anchor, ws2, wp2, _LOWER, _UPPER,
                    np.ascontiguousarray(points[use]), self._centres, self._pj[use],
                    self._off[use], *_TABLES, self._max_nfev, self._xtol, self._ftol)

            result, ssq, self.last_nfev = solve(seen)
            if self.outlier_m is not None:
                # Points the fitted body misses by far are mistracked: fit again without them;
                # then points the new fit reaches (a gross outlier had bent the first fit
                # away from its neighbours too) come back, once.
                keep = seen
                for _ in range(2):
                    model = _kinematics(result, self._centres, self._pj, self._off)[0]
                    miss = np.linalg.norm(model - points, axis=1)
                    limit = max(self.outlier_m, 3.0 * float(np.median(miss[keep])))
                    new_keep = seen & ~(miss > limit)
                    if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
                        break
                    keep = new_keep
                    result, ssq, nfev = solve(keep)
                    self.last_nfev += nfev
                n_seen = int(keep.sum())
                self.last_outliers = np.flatnonzero(seen & ~keep)
            self.last_rms = float(np.sqrt(ssq / (3 * n_seen)))
        self._prev2, self._prev = self._prev, result.copy()
        self._roots = [*self._roots[1 - RUN_SPEED_FRAMES:], result[_IS_TRANSLATION]]
        if self._half:
            self._note_gait(result, self._observed)
            self._hist.append((result.copy(), self._observed.copy()))
            del self._hist[:-self._hist_len()]
        self._learn(points, result)
        # Each segment's seen points with a known offset (learned ones included), outliers
        # left out: for joints_located(min_points).
        kept = np.all(np.isfinite(points), axis=-1) & self._known
        kept[self.last_outliers] = False
        self._joint_points = np.bincount(self._pj[kept], minlength=len(JOINT_NAMES))
        self.last_points, self.last_kept = points, kept
        return result

    def _learn(self, points: np.ndarray, params: np.ndarray) -> None:
        """Offsets of unknown points seen in this frame, where the fit placed their segment
        from other points; adopted per :data:`LEARN_FRAMES`, :data:`LEARN_SPREAD_M` and
        :data:`LEARN_REACH_M`."""
        self.last_learned = np.zeros(0, dtype=np.int64)
        new = np.flatnonzero(np.all(np.isfinite(points), axis=1) & ~self._known)
        if not new.size or self._observed is None:
            return
        new = new[self.joints_located()[self._pj[new]]]
        if not new.size:
            return
        _, pos, glob, _ = _kinematics(params, self._centres, self._pj, self._off)
        j = self._pj[new]
        offs = np.einsum("kba,kb->ka", glob[j], points[new] - pos[j])  # G_j^T (X - p_j)
        learned = []
        for k, off in zip(new.tolist(), offs):
            seen = self._learning.setdefault(k, [])
            seen.append(off)
            del seen[:-LEARN_FRAMES]
            if len(seen) < LEARN_FRAMES:
                continue
            med = np.median(seen, axis=0)
            if (np.linalg.norm(np.asarray(seen) - med, axis=1).max() <= LEARN_SPREAD_M
                    and np.linalg.norm(med - self._off[k]) <= LEARN_REACH_M):
                self._off[k] = med
                self._known[k] = True
                learned.append(k)
                del self._learning[k]
        if learned:
            self.last_learned = np.array(learned, dtype=np.int64)
            self.body = replace(self.body, offsets=self._off.copy(), known=self._known.copy())
            log.info("learned the offsets of %d key point(s) the body estimate had not seen",
                     len(learned))
