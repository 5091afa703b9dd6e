"""The encoder process: capture -> tracker -> fit -> BAP coder -> Zenoh, plus the BDP queryable."""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from encoder.fit import (
    _LIMB_JOINTS,
    FIT_BAPS,
    GAIT_HALF_PERIOD_S,
    OFF_SURFACE_M,
    Body,
    PoseFitter,
    capsule_distance,
    estimate_body,
    fit_mask,
    held_limbs,
    model_points,
    observed_dofs,
    offsets_in_poses,
    offsets_off_surface,
    params_to_values,
)
from encoder.occlusion import BodySpheres, occluded_views, segment_index
from encoder.refine_worker import RefineRunner
from encoder.silhouette import RefineJob
from encoder.smoothing import SMOOTH_LAG, FixedLagSmoother
from encoder.tracker import Tracker, TrackFrame, check_start_frames, first_start_frame
from protocol.bap_table import ROTATION_UNIT
from protocol.bdp import Bdp
from protocol.codec import MODES, BapEncoder
from protocol.keys import bap_key, bdp_key, keyframe_key
from shared.body import body_segments
from shared.camera import Rig
from shared.errors import InputError
from shared.rigfiles import load_rig
from shared.skeleton import JOINT_INDEX, JOINT_NAMES, baps_to_pose_batch, forward_kinematics
from shared.transport import CAPTURE_TIME

log = logging.getLogger(__name__)

LATE_POINT_FRAMES = 3
"""Frames a key point picked after the first frame is tracked before the body estimate (which
then covers every frame since the window's start) places it."""
PROVISIONAL_OFFSETS = True
"""Key points the body estimate's window placed in too few frames to take part (fewer than
:func:`_min_window_frames`) get provisional offsets from the frames that did place them
(:meth:`encoder.fit.PoseFitter.place_provisional`): the skeleton predicts them, so lost ones
are searched for (and their part re-detected) where it puts them; the fit uses them once it
has learned their offsets. 08_01's hands, matched in the frame they were picked in and lost
in the next, were otherwise never predicted again."""
OUTLINE_OFFSETS = True
"""With the silhouettes (:class:`HeldLimbRefiner`), the limbs' key points take their offsets
from the poses the refinement left (:meth:`MotionPipeline._offsets_from_outline`), not as the
body estimate solved them: the estimate's offsets can sit turned about a limb's bone with the
joint angle turned back (a basin the points alone cannot leave), the refinement turns each
limb onto its outline with its points held, and the points' places in those poses are the
offsets that agree with it. First from the estimate's window frames, then every
:data:`OUTLINE_EVERY` frames from the last :data:`OUTLINE_FRAMES` refined frames; the fit
and the tracker's predictions go on from the outline's limbs. On the sets (fit MPJPE, tuned
/ held-out; joint angles): 19.22 / 21.25 mm, 8.62 / 9.05 degrees -> 19.34 / 21.03 mm, 8.37 /
8.89 degrees; 07_01, 02_01 and the gait 0.59 / 0.33 mm better on average, 08_01 (a walker
entering the view, whose fit flips between basins under small changes) mixed; on 18 fresh
seeds (07_01, 02_01 7-9, 08_01 6-11) 49.0 -> 42.7 mm on 08_01, 21.0 -> 20.1 on 07_01, 16.3 ->
16.4 on 02_01, the joint angles better on all three. From the window's frames alone: 19.91 /
20.93 mm, 8.74 / 9.18 degrees (the fresh seeds 44.9, 20.4, 15.9 mm); every 10 frames: 19.68
/ 20.47 mm, 8.39 / 8.79 degrees; from the window, moved half way: 20.23 / 22.15 mm; with
the fit restarted from the refined last window frame: 20.51 / 21.67; the tracker's part
shapes left at the estimate's: 20.08 / 20.57; the ends (wrists and ankles) or the ankles left
out: 20.64 / 22.16 and 20.89 / 22.24; each point's move around the bone (the twist) taken
out: 07_01 and 02_01 15.03 and 15.36 mm instead of 14.44 and 14.64."""
OUTLINE_EVERY = 5
"""Frames between two updates of the limbs' offsets from the refined poses (sets: 5 19.34 /
21.03 mm, 2 19.79 / 20.95, 10 19.68 / 20.47; 07_01, 02_01 and the gait best at 5)."""
OUTLINE_FRAMES = 250
"""Most refined frames (the newest) the limbs' offsets are taken from: 10 s at 25 fps. On a
200-frame slow walk of the procedural gait (0.25 m/s, in view throughout) no drift: fit
MPJPE per second 17.5, 15.0, 14.0, 14.0, 13.3, 14.9, 14.1, 15.2 mm (15.10 mm over the clip
without the offsets taken from the outline, 14.75 with them; the last 50 frames only: 15.21)."""
SURFACE_GATE_M: float | None = 0.04
"""A tracked point whose offset the body estimate did not learn (the fit neither uses nor
checks it) is rejected where it lies farther than this from the surface of its segment's
capsule in the frame's fitted pose, if the fit placed that segment from seen points
(:meth:`MotionPipeline._off_surface`; None turns it off). Such points are matched again from a
single view or a guess at their joint and kept within 15-25 cm of it
(``encoder.tracker.GUESS_DEPTH_M``, ``PART_REACH_M``), where a match on a neighbouring surface
passes: 07_01's right forearm points picked in frame 2 were followed 10-16 cm off for up to 20
frames (the tracking bench's worst point, 115 mm). With it, 3-D RMS of tracked points 15.7 ->
15.5 mm on the 18 studio sequences, 20.0 -> 19.5 on 12 held-out ones, the tracked share the
same within 0.001 and the fit's MPJPE within 0.03 mm (the fit does not use such points); the
tracking bench's 07_01 10.4 -> 9.3 mm."""
TEXTURE_FRAMES = 10
"""The last frames of the body estimate's window that give the BDP's texture (their images
are kept until then; on 07_01 20 frames gave 0.2 dB more render PSNR, 5 frames 0.15 less)."""
TEXTURE_REFINE_FRAMES = 50
TEXTURE_REFINE_EVERY = 5
TEXTURE_REFINE_GAIN = 0.03
"""After the body estimate, every ``TEXTURE_REFINE_EVERY``-th of the next
``TEXTURE_REFINE_FRAMES`` frames adds to the texture (the walker turns, other sides show: on
07_01 seven frames of the 35 after the window took the share of the atlas seen from 34 to
42 %, and the fit's render PSNR from 30.0 to 30.3 dB, for 8.5 KB instead of 7.7); the BDP is
sent again with it where the share grew by ``TEXTURE_REFINE_GAIN``."""


@dataclass
class EncoderSettings:
    """Options of ``bapcast encode`` (every field is also a TOML key in ``[encoder]``)."""

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    stream: str = "studio"
    quant: int = 2
    intra_period: int = 25
    fps: float = 25.0
    loop: bool = True
    views: list[str] = field(default_factory=list)  # three videos / image folders, rig order
    # Each view's plate of the empty set (an image, or a folder / video whose median is taken),
    # rig order; the studio renders its own. The tracker weighs the backdrop out with it.
    background: list[str] = field(default_factory=list)
    use_background: bool = True  # False: track without the plates (the studio's or given)
    # The plates from the views' own frames (their per-pixel median): recorded video of a
    # subject who moves across the set, where no empty-set frames were shot.
    background_median: bool = False
    rig: str | None = None
    # The rig's cameras the views are, in their order (a rig of more cameras than views).
    cameras: list[str] = field(default_factory=list)
    keypoints: str | None = None
    window: int = 10  # frames of the body (BDP) estimate
    frames: int = 60  # studio sequence length
    seed: int = 0
    bvh: str | None = None  # drive the studio by a BVH clip
    cache_dir: str | None = None
    max_frames: int | None = None  # stop after this many frames (tests, benchmarks)
    auto_keypoints: bool = False  # find key points automatically (also when views lack a file)
    mocap: str | None = None  # send this BVH clip's motion as BAPs (no cameras, no tracking)
    keyframe_min_interval: int = 5  # frames between intra frames decoders ask for (0: ignore)
    stream_id: int | None = None  # 0..255 in every packet; None: random per start (restarts)
    connect_retries: int = 5  # attempts to reach the Zenoh endpoints at start
    mode: str = "bapcast"  # BAP coding mode (protocol.codec.MODES): own, own block, standard
    # Frames coded into one packet (less overhead, more latency); None: 1, and in bapcast-dct
    # one block per intra period.
    frames_per_packet: int | None = None
    rate_kbps: float | None = None  # rate control: hold this bitrate over a 1 s window
    target_error_mm: float | None = None  # rate control: coarsest quantiser within this error
    smooth_lag: int = SMOOTH_LAG  # frames the fitted BAPs are smoothed over either side (0: off)
    gait_prior_s: float = GAIT_HALF_PERIOD_S  # the fit's gait prior: half a stride (s); 0: off
    texture: bool = True  # send the subject's appearance (taken from the cameras) in the BDP
    # Refine each frame by the silhouettes on a worker process while the next is tracked
    # (encoder.refine_worker, which says what it gains): the same BAPs, a frame more latency.
    refine_process: bool = False

    def __post_init__(self) -> None:
        # Checked before anything starts (a bad value must not surface after the studio
        # has rendered); ValueError becomes a one-line ConfigError in shared.config.build.
        checks = [("quant", 0 <= self.quant <= 31, "0..31"),
                  ("intra_period", self.intra_period >= 1, "at least 1"),
                  ("fps", self.fps > 0, "positive"),
                  ("window", self.window >= 3, "at least 3"),
                  ("frames", self.frames >= 2, "at least 2"),
                  ("keyframe_min_interval", self.keyframe_min_interval >= 0, "0 or more"),
                  ("connect_retries", self.connect_retries >= 1, "at least 1"),
                  ("max_frames", self.max_frames is None or self.max_frames >= 1, "at least 1"),
                  ("stream_id", self.stream_id is None or 0 <= self.stream_id <= 255, "0..255"),
                  ("mode", self.mode in MODES,
                   ", ".join(map(repr, MODES[:-1])) + f" or {MODES[-1]!r}"),
                  ("frames_per_packet", self.frames_per_packet is None
                   or 1 <= self.frames_per_packet <= 64, "1..64"),
                  ("quant", self.mode != "bapcast-dct" or self.quant >= 1,
                   "1..31 in mode bapcast-dct"),
                  ("smooth_lag", 0 <= self.smooth_lag <= 25, "0..25"),
                  ("gait_prior_s", 0 <= self.gait_prior_s <= 2, "0..2 (0: off)"),
                  ("rate_kbps", self.rate_kbps is None or self.rate_kbps > 0, "positive"),
                  ("target_error_mm", self.target_error_mm is None or self.target_error_mm > 0,
                   "positive")]
        for name, ok, want in checks:
            if not ok:
                raise ValueError(f"[encoder] {name} must be {want}, got {getattr(self, name)!r}")
        if self.views and len(self.views) != 3:
            raise ValueError(f"[encoder] views must list three videos or folders, got "
                             f"{len(self.views)}")
        if self.cameras and (len(self.cameras) != 3 or not self.views):
            raise ValueError(f"[encoder] cameras must name the three views' cameras (with "
                             f"views), got {list(self.cameras)!r}")
        if self.background and len(self.background) != 3:
            raise ValueError(f"[encoder] background must list three plates (images, folders "
                             f"or videos), got {len(self.background)}")
        if (self.background or self.background_median) and not self.views:
            raise ValueError("[encoder] background plates go with views (the studio renders "
                             "its own)")
        if self.background and self.background_median:
            raise ValueError("[encoder] background and background_median: give plates or "
                             "take them from the views, not both")


def part_joints(parts) -> list[str]:
    """The joint each body part (segment name) hangs from; InputError for unknown parts."""
    owner = {s.name: s.joint for s in body_segments()}
    unknown = sorted({p for p in parts if p not in owner})
    if unknown:
        raise InputError(f"unknown body part(s) {unknown}; known: {sorted(owner)}")
    return [owner[p] for p in parts]


def _min_window_frames(window: int) -> int:
    """Frames of the body estimate's window a key point must be placed in to take part: 30 %
    of the configured ``window``, at least two and at most :data:`LATE_POINT_FRAMES` (what a
    point picked late is given). Three of the default ten: on 07_01 the BDP error 1.34 ->
    0.58 %; two of a six-frame window, where three left out points the studio's gait tracks
    well and the occlusion marks lost precision (0.92 -> 0.68)."""
    return min(LATE_POINT_FRAMES, max(2, int(np.ceil(0.3 * window))))


class MotionPipeline:
    """Frames of three views in, fitted BAP values out (the encoder without its transport).

    ``start_frames`` (N,) is the frame (``index``) each key point was picked in. Tracking
    starts at the earliest (:attr:`first_frame`, the key-point file's frame): earlier frames
    give nothing (``last_track`` all lost). ``process(index, images)`` returns a list of
    ``(index, values, mask)``: empty while the first ``window`` frames are gathered for the
    body estimate (longer where a key point's frame is later: until it has been tracked for
    :data:`LATE_POINT_FRAMES` frames), then one per frame. Index :attr:`first_frame` again
    (a loop restart) re-initialises tracking from the key points and keeps the body.

    The fit holds a limb no seen point moves at its counterpart's pose of ``gait_prior_s``
    seconds before (half a stride; :data:`encoder.fit.GAIT_HALF_PERIOD_S`; 0 or None: it
    relaxes to rest instead).

    The fitted values pass through a :class:`encoder.smoothing.FixedLagSmoother`
    (``smooth_lag`` frames, 0 turns it off): each frame comes out ``smooth_lag`` frames later
    (``process`` returns the frames now due, with their own indices), and :meth:`flush` gives
    the frames still held at the end of the stream.

    With ``texture`` (the default) the body estimate also takes the subject's appearance: the
    last :data:`TEXTURE_FRAMES` frames of its window, posed as fitted, give the BDP's texture
    atlas (:mod:`encoder.texture`; :attr:`texture_seen` the share of the atlas some view
    saw), so the decoder draws the subject rather than its own cloth. Frames of the next
    ``texture_refine_frames`` (:data:`TEXTURE_REFINE_FRAMES`; 0: none) add to it, and the BDP
    changes once more where they showed more of the body (:attr:`bdp_version`).

    ``background`` (C, H, W), each camera's view of the empty set (a clean plate), goes to the
    tracker, whose reference matches then weigh the backdrop out
    (:class:`encoder.tracker.Tracker`).

    Once the body is estimated, the fitted skeleton's prediction of the next frame tells the
    tracker which views the body hides (:mod:`encoder.occlusion`; ``occlusion=False`` turns
    this off): those views are lost there, not followed onto the occluder. Only segments the
    last fit placed from seen points hide anything, and only points tracked in the last frame
    (or whose own segment is placed) are tested. On five studio sequences (07_01, 02_01, gait
    seeds 0-2; 50 frames) the worst error fell 120 -> 93 mm on average (07_01: a thigh point
    that followed the swinging hand, 230 -> 91 mm); the tracked share of visible pairs
    (0.656 -> 0.660), the 3-D RMS (11.8 -> 11.9 mm) and the fit's MPJPE (67.8 -> 68.6 mm)
    moved within the run-to-run scatter of this feedback loop. Of the views it marks, 80 %
    are truly hidden on the procedural gait; on 07_01, whose fit places few segments, it
    marks few (24 over 50 frames).
    """

    def __init__(self, rig: Rig, keypoints: np.ndarray, parts, *, fps: float = 25.0,
                 window: int = 10, occlusion: bool = True, start_frames=None,
                 smooth_lag: int = SMOOTH_LAG,
                 gait_prior_s: float | None = GAIT_HALF_PERIOD_S, texture: bool = True,
                 texture_refine_frames: int = TEXTURE_REFINE_FRAMES,
                 background: np.ndarray | None = None, silhouettes: bool = True,
                 refine_process: bool = False) -> None:
        if window < 3:
            raise ValueError(f"window must be at least 3 frames, got {window}")
        self.rig = rig
        self.keypoints = np.asarray(keypoints, dtype=float)
        self.parts = list(parts)
        # Each key point's frame; tracking starts at the earliest, and the body estimate waits
        # until the latest has been tracked for LATE_POINT_FRAMES frames (it places them all).
        self.start_frames = check_start_frames(start_frames, len(self.keypoints))
        self.first_frame = first_start_frame(self.start_frames)
        self.joints = part_joints(self.parts)
        self.fps = fps
        self.window = window
        self.background = background  # (C, H, W) the empty set's plate (Tracker(background=))
        # Lost limbs moved into the foreground the placed body leaves (needs the plates); with
        # ``refine_process`` on a worker process, each fitted frame's collected when the next
        # frame comes (encoder.refine_worker), else in the frame's own turn: the same output.
        self._runner = RefineRunner(rig, background, process=refine_process) \
            if silhouettes and background is not None else None
        self.limbs = self._runner.refiner if self._runner is not None else None
        # The submitted frame's index, the points the fit kept (for the outline), its images
        # and the points whose offsets were known when it was fitted.
        self._refining: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.body: Body | None = None
        self.tracker: Tracker | None = None
        self.fitter: PoseFitter | None = None
        # (index, track, images or None) of the frames waiting for the body estimate.
        self._buffer: list[tuple[int, TrackFrame, np.ndarray | None]] = []
        self._window_images: dict[int, np.ndarray] = {}  # theirs, for the limbs' refinement
        self.texture = texture
        self._texture_bytes: bytes | None = None
        self.texture_seen: float | None = None
        self.texture_frames: list[int] = []  # the frames the BDP's texture was taken from
        self._refine_frames: list[int] = []  # frames added since, not yet in the BDP
        self.texture_refine_frames = int(texture_refine_frames)
        self._texture_acc = None  # open while the texture is refined
        # The refinement's frames are added on a worker thread (numpy releases the GIL: on
        # the second core, off the tracker's path), in order, and waited for at the end.
        self._texture_pool: ThreadPoolExecutor | None = None
        self._texture_jobs: list[Future] = []
        self._texture_mesh = None
        self._texture_from = 0
        self.bdp_version = 0  # counts the BDP's changes after the first (texture refined)
        self._first_pose: np.ndarray | None = None
        self.mask = fit_mask()
        self.last_track: TrackFrame | None = None
        self.occlusion = occlusion
        self.last_occluded: np.ndarray | None = None  # (C, N) views the body hid, last frame
        self._segment = segment_index(self.parts)
        self._spheres: BodySpheres | None = None
        self._capsules: dict = {}  # segment name -> the estimated body's capsule
        self._part_shape: np.ndarray | None = None
        self.smoother = FixedLagSmoother(smooth_lag)
        self.gait_prior_s = gait_prior_s or None  # PoseFitter's gait_half_period (0: off)
        # The refined poses (P,) and the points (K, 3) the fit used of the last frames, for
        # the limbs' offsets (OUTLINE_OFFSETS), and the frames since the last update.
        self._outline: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=OUTLINE_FRAMES)
        self._outline_due = 0

    def _values(self, params: np.ndarray) -> np.ndarray:
        return params_to_values(params) / ROTATION_UNIT  # SI -> BAP units (both 1e-5)

    @staticmethod
    def _guessed(unseen: np.ndarray) -> np.ndarray:
        """The BAPs (296,) bool of a refinement's limbs no view showed (``unseen``, their
        rotations; the smoother weighs them down: :data:`encoder.smoothing.GUESSED_WEIGHT`)."""
        flags = np.zeros(len(FIT_BAPS))
        flags[unseen] = 1.0
        return params_to_values(flags) > 0  # the pose parameters' own places among the BAPs

    def process(self, index: int, images: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        out = []
        for frame in self._process(index, images):
            out += self.smoother.push(*frame)
        return out

    def flush(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """The frames still held: the one being refined and the smoother's (call at the end
        of the stream)."""
        out = []
        for frame in self._collect():
            out += self.smoother.push(*frame)
        return out + self.smoother.flush()

    def close(self) -> None:
        """Stops the refinement's worker process, if any (after :meth:`flush`)."""
        if self._runner is not None:
            self._runner.close()

    def _collect(self) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
        """The frame refined since it was fitted (none pending: nothing), its refined pose
        taken into the limbs' offsets (:data:`OUTLINE_OFFSETS`) and the texture."""
        if self._refining is None:
            return []
        index, points, images, known = self._refining
        self._refining = None
        params, unseen = self._runner.result()
        if OUTLINE_OFFSETS:
            self._outline.append((params.copy(), points))
            self._outline_due += 1
            if self._outline_due >= OUTLINE_EVERY:
                self._offsets_from_outline(known)
        if self._texture_acc is not None:
            self._refine_texture(index, params, images)
        return [(index, self._values(params), self.mask, self._guessed(unseen))]

    def _renews_offsets(self) -> bool:
        """The pending refinement's pose completes the ``OUTLINE_EVERY`` that renew the limbs'
        offsets (:meth:`_offsets_from_outline`)."""
        return (self._refining is not None and OUTLINE_OFFSETS
                and self._outline_due + 1 >= OUTLINE_EVERY)

    def _process(self, index: int, images: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        early = []
        if index < self.first_frame:  # before the key points' frame: nobody to track yet
            self.last_track = TrackFrame.lost(len(self.rig), len(self.keypoints))
            self.last_occluded = None
            return []
        if index == self.first_frame or self.tracker is None:
            self.tracker = Tracker(self.rig, self.keypoints, self.parts, fps=self.fps,
                                   start_frames=self.start_frames - self.first_frame,
                                   background=self.background)
            track = self.tracker.start(images)
        else:
            # A refinement whose poses renew the limbs' offsets is collected before this
            # frame is tracked (the offsets shape the parts and the fit's prediction); the
            # others after, the worker refining while the tracker runs.
            if self._renews_offsets():
                early = self._collect()
            pred = rel = occluded = guess = None
            if self.fitter is not None:
                state = self.fitter.predicted_body()
                rel = self.fitter.prediction_reliable()
                guess = self.fitter.guessed_points()
                if state is not None:
                    pred, pos, glob = state
                    if self.occlusion:
                        # Rays to where the tracked points are going (closer than the
                        # skeleton's own prediction of them), else to the skeleton's where
                        # the point's own segment was placed from seen points (a lost
                        # thigh's prediction can be 20 cm off).
                        # Placed by at least two of the segment's own points (with one, a
                        # foot's turn about it is open: on the 16-frame gait a re-detected
                        # foot "hid" its own other points in all three views, 81 of 120
                        # marked views truly hidden against 81 of 90 so; the ten sequences
                        # 41.7 -> 42.9 mm, within the loop's scatter).
                        located = self.fitter.joints_located(min_points=2)
                        near = self.tracker.expected_points()
                        use = ~np.isfinite(near[:, 0]) & located[self.body.point_joint]
                        near[use] = pred[use]
                        occluded = occluded_views(self.rig.cameras, near, self._segment,
                                                  self._spheres,
                                                  self._spheres.posed(pos, glob),
                                                  located=located)
            self.tracker.part_shape = self._part_shape
            track = self.tracker.step(images, predicted_points=pred, predicted_reliable=rel,
                                      occluded=occluded, guessed_points=guess)
            self.last_occluded = occluded
        self.last_track = track
        if self.body is None:
            kept = np.array(images) if self.texture or self.limbs is not None else None
            self._buffer.append((index, track, kept if self.texture else None))
            if self.limbs is not None:
                self._window_images[index] = kept
            if len(self._buffer) > TEXTURE_FRAMES:  # only the latest frames give the texture
                i_old, t_old, _ = self._buffer[-TEXTURE_FRAMES - 1]
                self._buffer[-TEXTURE_FRAMES - 1] = (i_old, t_old, None)
            # The body estimate starts at a frame that sees enough points (after a bad start
            # the window slides on; those frames get no BAPs rather than stopping the encoder).
            while self._buffer and np.isfinite(self._buffer[0][1].points[:, 0]).sum() < 6:
                dropped, *_ = self._buffer.pop(0)
                self._window_images.pop(dropped, None)
                log.warning("frame %d: too few key points tracked for the body estimate; "
                            "skipped", dropped)
            last = int(self.start_frames.max(initial=0)) - self.first_frame + \
                LATE_POINT_FRAMES - 1
            if len(self._buffer) < self.window or self.tracker.index < last:
                return []
            pts = np.stack([t.points for _, t, _ in self._buffer])
            # A point the window placed in too few of its frames (four of 07_01's 68 in one or
            # two of ten, one of them 26 mm off: the BDP went from 0.6 to 1.3 %) is left to
            # the fit to learn, as the points it never saw are.
            least = _min_window_frames(self.window)
            few = np.isfinite(pts[..., 0]).sum(axis=0) < least
            placed = pts.copy()
            pts[:, few] = np.nan
            self.body, params = estimate_body(pts, self.joints, self.parts,
                                              viewpoint=self.rig.viewpoint, fps=self.fps)
            # A point the estimate puts off its segment's surface was mismatched throughout
            # the window: estimated again without it, rejected in the window's frames, and
            # left to the fit to learn as a point the window never saw.
            stray = offsets_off_surface(self.body, self.parts, OFF_SURFACE_M)
            if stray.size:
                pts[:, stray] = np.nan
                placed[:, stray] = np.nan
                self.body, params = estimate_body(pts, self.joints, self.parts,
                                                  viewpoint=self.rig.viewpoint, fps=self.fps)
            self.fitter = PoseFitter(self.body, fps=self.fps,
                                     gait_half_period=self.gait_prior_s)
            if PROVISIONAL_OFFSETS:
                self.fitter.place_provisional(params, placed, few)
                # The same test for the few frames that placed a point too seldom seen.
                far = offsets_off_surface(self.body, self.parts, OFF_SURFACE_M,
                                          self.fitter.provisional_offsets)
                self.fitter.drop_provisional(far)
                stray = np.union1d(stray, far)
            if stray.size:
                log.info("body estimate: key point(s) %s more than %.0f cm off their segments' "
                         "surfaces: mismatched in the window, left out",
                         ", ".join(map(str, stray.tolist())), 100 * OFF_SURFACE_M)
                for _, t, _ in self._buffer:  # no place in the window's tracks either
                    self.tracker.reject(stray, t)
            self._judge_window(params, pts)
            self._spheres = BodySpheres.build(self.body.centres, self.body.girths)
            self._capsules = {sg.name: sg for sg in body_segments(self.body.centres,
                                                                  self.body.girths)}
            # The points' places in their parts' rigid frames (their offsets; NaN unknown),
            # for the tracker's whole-part re-detection.
            self._part_shape = np.where(self.body.known_mask[:, None], self.body.offsets,
                                        self.fitter.provisional_offsets)
            self.fitter.reset(params[-1], history=(params, pts))
            self._first_pose = params[0]
            if self.texture:
                self._capture_texture(params)
            guessed = [None] * len(params)
            if self._runner is not None:  # refined as every later frame is
                params, guessed = self._refine_window(params, pts)
                if OUTLINE_OFFSETS:
                    self._outline.extend(zip(params, pts))
                    self._offsets_from_outline()
            out = [(i, self._values(p), self.mask, g)
                   for (i, *_), p, g in zip(self._buffer, params, guessed, strict=True)]
            self._buffer, self._window_images = [], {}
            return out
        out = early + self._collect()  # the last frame's, refined meanwhile
        if index == self.first_frame:
            self.fitter.reset(self._first_pose)
        fitted = self.fitter.fit(track.points)
        if self._runner is not None:
            kept = self.fitter.last_kept
            # (Points the fit learns this frame, below, take outline offsets from the renewal
            # after, whenever this frame's refinement is collected.)
            self._refining = (index, np.where(kept[:, None], self.fitter.last_points, np.nan),
                              images, self.body.known_mask.copy())
            self._runner.submit(RefineJob.of(self.fitter, fitted), images)
            if not self._runner.worker:  # refined already: the frame's own turn
                out += self._collect()
        else:
            out.append((index, self._values(fitted), self.mask, None))
            if self._texture_acc is not None:
                self._refine_texture(index, fitted, images)
        if self.fitter.last_learned.size:  # points the body estimate missed, placed now
            self.body = self.fitter.body
            learned = self.fitter.last_learned
            self._part_shape[learned] = self.body.offsets[learned]
        # Points the fitted body misses by far are mistracked (on the CMU walks 13 of the 15
        # the fit left out were > 50 mm off the truth, none < 20 mm): the tracker drops them
        # from this frame's output and its state, so they are searched for again where the
        # skeleton puts them instead of followed.
        # Judged against the fit's own pose: the silhouettes' moves are the output only, and
        # fed back here they dropped good points (a turned upper spine, 08_01 seed 2).
        off = self.fitter.last_outliers
        if SURFACE_GATE_M is not None:
            off = np.union1d(off, self._off_surface(track.points, fitted))
        if off.size:
            self.tracker.reject(off, track)
        return out

    def _judge_window(self, params: np.ndarray, points: np.ndarray) -> None:
        """Reject in the tracks of the body estimate's window (its poses ``params`` (W, P),
        the points it took ``points`` (W, K, 3)) the known points the estimated body misses by
        more than the per-frame fit's outlier limit in that frame (``PoseFitter.outlier_m``,
        or three times the frame's median miss), as the fit judges every later frame: the
        estimate's robust loss let them be, but they were mistracked there (07_01 seed 3's
        left foot point slid 72, 172 and 348 mm off over the window's last three frames).
        The tracker goes on from its own state; the next frame's fit judges it there."""
        limit_m = self.fitter.outlier_m
        if limit_m is None:
            return
        model, _ = model_points(params, self.body.centres, self.body.point_joint,
                                self.body.offsets)
        miss = np.linalg.norm(model - points, axis=-1)  # (W, K), NaN where not placed
        miss[:, ~self.body.known_mask] = np.nan
        for (_, track, _), m in zip(self._buffer, miss, strict=True):
            seen = np.isfinite(m)
            if seen.sum() < 3:
                continue
            limit = max(limit_m, 3.0 * float(np.median(m[seen])))
            track.reject(np.flatnonzero(seen & (m > limit)))

    def _refine_window(self, params: np.ndarray, points: np.ndarray
                       ) -> tuple[np.ndarray, list[np.ndarray]]:
        """The body estimate's poses (W, P) of the buffered frames, each frame's held limbs
        (those no point of ``points`` (W, K, 3) the estimate used moves) and seen limbs (one or
        more of them on it) refined as a fitted frame's are (:class:`HeldLimbRefiner`), and
        each frame's BAPs no view showed."""
        known = self.body.known_mask
        out, guessed = params.copy(), []
        for k, (i, *_) in enumerate(self._buffer):
            seen = np.isfinite(points[k][:, 0]) & known
            dofs, joints = held_limbs(observed_dofs(self.body.point_joint[seen]))
            images = self._window_images[i]
            out[k] = self.limbs.refine_limbs(params[k], images, dofs, joints,
                                             self.body.centres, self.body.girths,
                                             self.fitter.bounds)
            guessed.append(self._guessed(self.limbs.last_unseen))
            out[k] = self.limbs.refine_seen(out[k], images, joints, self.body.point_joint[seen],
                                            self.body.offsets[seen], points[k][seen],
                                            self.body.centres, self.body.girths,
                                            self.fitter.bounds)
        return out, guessed

    def _offsets_from_outline(self, known: np.ndarray | None = None) -> None:
        """The known limb points' offsets (:data:`OUTLINE_OFFSETS`; ``known`` (K,) bool, else
        the body's known points) taken from the refined poses and the points of the frames
        kept for it, for the fitter and the tracker's part shapes alike."""
        self._outline_due = 0
        known = self.body.known_mask if known is None else known
        which = np.flatnonzero(np.isin(self.body.point_joint, _LIMB_JOINTS) & known)
        if not which.size or not self._outline:
            return
        params = np.array([p for p, _ in self._outline])
        points = np.array([x for _, x in self._outline])
        new = offsets_in_poses(params, points[:, which], self.body.centres,
                               self.body.point_joint[which])
        ok = np.all(np.isfinite(new), axis=1)
        which, new = which[ok], new[ok]
        if not which.size:
            return
        moved = np.linalg.norm(new - self.body.offsets[which], axis=1)
        self.fitter.set_offsets(which, new)
        self.body = self.fitter.body
        self._part_shape[which] = new
        log.debug("limb points' offsets from %d refined frames: %d set, moved a median %.1f "
                  "mm, at most %.1f", len(params), which.size, 1e3 * np.median(moved),
                  1e3 * moved.max())

    def _off_surface(self, points: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Points without a known offset (the fit does not use them) whose tracked place lies
        farther than :data:`SURFACE_GATE_M` from the surface of their segment's capsule in the
        fitted pose ``params``, where every degree of freedom that moves the segment was
        observed (``PoseFitter.joints_located``)."""
        known = self.fitter.body.known
        if known is None:
            return np.zeros(0, np.int64)
        unknown = ~known & np.isfinite(points[:, 0])
        if not unknown.any():
            return np.zeros(0, np.int64)
        located = self.fitter.joints_located()  # the capsule's axis, whatever its turn
        idx = np.flatnonzero(unknown & located[self.body.point_joint])
        if not idx.size:
            return np.zeros(0, np.int64)
        rots, trans = baps_to_pose_batch(params_to_values(params))
        pos, glob = forward_kinematics(rots, trans, self.body.centres)
        chosen = [self._capsules[self.parts[k]] for k in idx]
        j = np.array([JOINT_INDEX[sg.joint] for sg in chosen])
        # Each point in its segment's rest frame (joint frames are the world's at rest).
        rest = self.body.centres[j] + np.einsum("kba,kb->ka", glob[j], points[idx] - pos[j])
        dist = capsule_distance(rest, chosen)
        out = idx[np.abs(dist) > SURFACE_GATE_M]
        if out.size:
            log.debug("%d point(s) without an offset off their segment's surface: rejected",
                      out.size)
        return out.astype(np.int64)

    def _pose_mesh(self, params: np.ndarray, centres: np.ndarray | None = None
                   ) -> list[np.ndarray]:
        """The texture mesh's vertices posed by each of ``params`` (n, P) on the body's joint
        ``centres`` (default the body's now)."""
        from shared.body import skin

        centres = self.body.centres if centres is None else centres
        rots, trans = baps_to_pose_batch(params_to_values(np.atleast_2d(params)))
        pos, glob = forward_kinematics(rots, trans, centres)
        return [skin(self._texture_mesh, pos[k], glob[k]) for k in range(len(pos))]

    def _capture_texture(self, params: np.ndarray) -> None:
        """The BDP's texture from the buffered frames that kept their images, posed by the
        body estimate's ``params`` (one per buffered frame); the accumulator stays open for
        :meth:`_refine_texture`."""
        from encoder.texture import TextureAccumulator, encode_texture
        from shared.body import build_body

        keep = [k for k, (_, _, imgs) in enumerate(self._buffer) if imgs is not None]
        if not keep:
            return
        self._texture_mesh = build_body(self.body.centres, girths=self.body.girths or None)
        acc = TextureAccumulator(self._texture_mesh)
        for k, verts in zip(keep, self._pose_mesh(params[keep]), strict=True):
            acc.add(verts, self.rig.cameras, self._buffer[k][2])
        self.texture_seen = acc.seen_share
        self._texture_bytes = encode_texture(acc.image())
        self.texture_frames = [self._buffer[k][0] for k in keep]
        self._texture_from = self.texture_frames[-1]
        self._texture_acc = acc if self.texture_refine_frames > 0 else None
        log.info("texture taken from %d frames: %.0f %% of the body seen, %d bytes",
                 len(keep), 100 * self.texture_seen, len(self._texture_bytes))

    def _refine_texture(self, index: int, params: np.ndarray, images: np.ndarray) -> None:
        """Every :data:`TEXTURE_REFINE_EVERY` frames of the ``texture_refine_frames`` after
        the body estimate, this frame (posed as fitted) adds to the texture; at their end (or
        at a loop restart) the BDP takes the new atlas if it shows at least
        :data:`TEXTURE_REFINE_GAIN` more of the body (:attr:`bdp_version` counts up)."""
        from encoder.texture import encode_texture

        age = index - self._texture_from
        acc = self._texture_acc
        if 0 < age <= self.texture_refine_frames and age % TEXTURE_REFINE_EVERY == 0:
            if self._texture_pool is None:
                self._texture_pool = ThreadPoolExecutor(1, thread_name_prefix="texture")
            pose, centres, frame = params.copy(), self.body.centres.copy(), np.array(images)
            self._texture_jobs.append(self._texture_pool.submit(
                lambda: acc.add(self._pose_mesh(pose, centres)[0], self.rig.cameras, frame)))
            self._refine_frames.append(index)
        if 0 <= age < self.texture_refine_frames:
            return
        self._texture_acc = None
        self._finish_texture_jobs()
        if acc.seen_share >= self.texture_seen + TEXTURE_REFINE_GAIN:
            log.info("texture refined with %d more frames: %.0f -> %.0f %% of the body seen",
                     len(self._refine_frames), 100 * self.texture_seen, 100 * acc.seen_share)
            self.texture_seen = acc.seen_share
            self._texture_bytes = encode_texture(acc.image())
            self.texture_frames += self._refine_frames
            self.bdp_version += 1

    def _finish_texture_jobs(self) -> None:
        """Waits for the refinement's frames on the worker (its errors raise here) and stops
        the worker."""
        jobs, self._texture_jobs = self._texture_jobs, []
        pool, self._texture_pool = self._texture_pool, None
        try:
            for job in jobs:
                job.result()
        finally:
            if pool is not None:
                pool.shutdown(wait=True)

    def bdp(self) -> Bdp | None:
        return None if self.body is None else self.body.bdp(texture=self._texture_bytes)


class MocapPipeline:
    """A BVH clip as a BAP stream: the :class:`MotionPipeline` interface without cameras.

    The clip is retargeted onto the H-Anim skeleton and resampled to the frame rate; every
    frame gives the BAPs of the skeleton's joints (root translation included), and the BDP is
    the H-Anim default body (the retargeting scales the motion to it)."""

    def __init__(self, path: str, fps: float) -> None:
        from shared.bvh import read_bvh, retarget_to_hanim
        from shared.skeleton import DEFAULT_CENTRES, DEFAULT_HEIGHT, pose_to_baps

        motion = retarget_to_hanim(read_bvh(path), fps=fps)
        T = len(motion.local_rotations)
        if T < 1:
            raise InputError(f"{path}: no frames after resampling to {fps} fps")
        self.values = np.zeros((T, 296))
        for i in range(T):
            self.values[i], self.mask = pose_to_baps(motion.local_rotations[i],
                                                     motion.root_translation[i])
        self._bdp = Bdp(tuple(JOINT_NAMES), DEFAULT_CENTRES, height=DEFAULT_HEIGHT,
                        name=f"H-Anim default ({path})")
        self.last_track = None
        self.first_frame = 0
        self.bdp_version = 0  # the BDP never changes

    def __len__(self) -> int:
        return len(self.values)

    def process(self, index: int, images) -> list[tuple[int, np.ndarray, np.ndarray]]:
        return [(index, self.values[index], self.mask)]

    def flush(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        return []  # motion capture is sent as it is: nothing held

    def close(self) -> None:
        """Nothing to stop: motion capture has no refinement worker."""

    def bdp(self) -> Bdp:
        return self._bdp


def prepare_source(s: EncoderSettings, progress=None):
    """Frames (T, C, H, W), the rig, key points (N, 2), their parts, their frames (N,) and the
    background plates (C, H, W) or None of the configured source."""
    from encoder.capture import (
        MEDIAN_FRAMES,
        load_background,
        load_views,
        median_plate,
        read_keypoints,
    )

    if s.views:
        if s.rig is None:
            raise InputError("views need a rig file (--rig)")
        rig = load_rig(s.rig)
        if s.cameras:
            rig = rig.select(s.cameras)
        frames, rig = load_views(s.views, rig)
        plates = None
        if s.use_background and s.background:
            plates = load_background(s.background, rig)
            log.info("background plates: %s", ", ".join(s.background))
        elif s.use_background and s.background_median:
            plates = np.stack([median_plate(frames[:, c]) for c in range(frames.shape[1])])
            log.info("background plates: the median of each view's frames (%d of them)",
                     min(len(frames), MEDIAN_FRAMES))
        if s.keypoints is not None and not s.auto_keypoints:
            return (frames, rig, *read_keypoints(s.keypoints, rig.cameras[rig.centre].size),
                    plates)
        return frames, rig, *_auto(frames, rig, s.fps), plates
    from encoder.studio import StudioConfig, load_or_render

    cfg = StudioConfig(frames=s.frames, fps=s.fps, seed=s.seed, bvh=s.bvh)
    seq = load_or_render(cfg, s.cache_dir, progress)
    plates = seq.background if s.use_background else None
    log.info("background plates: %s", "the empty studio" if plates is not None else "none")
    if s.auto_keypoints:
        return seq.images, seq.rig, *_auto(seq.images, seq.rig, s.fps), plates
    kp, _ids, parts, start_frames = seq.keypoints()
    return seq.images, seq.rig, kp, parts, start_frames, plates


def _auto(frames: np.ndarray, rig: Rig, fps: float):
    """Key points found automatically (no key-point file): see :mod:`encoder.autoinit`."""
    from encoder.autoinit import auto_keypoints

    try:
        kp, parts = auto_keypoints(frames, rig, fps=fps)
    except ValueError as exc:
        raise InputError(f"automatic key points failed ({exc}); give a key-point file "
                         "(`bapcast pick` writes one)") from None
    log.info("automatic initialisation: %d key points on %d parts", len(kp), len(set(parts)))
    return kp, list(parts), np.zeros(len(kp), int)


def run_encoder(s: EncoderSettings, stop: threading.Event, progress=None) -> dict:
    """Run the encoder until ``stop`` is set (or the source ends); returns a summary.

    The Zenoh session opens first (an unreachable endpoint fails before any rendering, and
    decoders can connect while the source is prepared). Every start draws a new stream id
    (unless ``s.stream_id`` is set), so decoders recognise a restarted encoder. Keyframe
    requests from decoders (``bapcast/<stream>/keyframe``) make the next frame intra, at most
    once per ``keyframe_min_interval`` frames.
    """
    from shared.transport import open_session

    with open_session(listen=s.listen, connect=s.connect, retries=s.connect_retries) as session:
        return _run_encoder(s, stop, session, progress)


def _run_encoder(s: EncoderSettings, stop: threading.Event, session, progress) -> dict:
    from encoder.capture import iterate

    if s.mocap:
        pipeline = MocapPipeline(s.mocap, s.fps)
        frames = np.zeros((len(pipeline), 1, 1, 1), np.uint8)  # no images: the clip's frames
        log.info("sending %s: %d frames of motion capture as BAPs", s.mocap, len(pipeline))
    else:
        frames, rig, kp, parts, start_frames, plates = prepare_source(s, progress)
        pipeline = MotionPipeline(rig, kp, parts, fps=s.fps, window=s.window,
                                  start_frames=start_frames, smooth_lag=s.smooth_lag,
                                  gait_prior_s=s.gait_prior_s, texture=s.texture,
                                  background=plates, refine_process=s.refine_process)
    coder = BapEncoder(quant=s.quant, intra_period=s.intra_period, fps=s.fps, mode=s.mode,
                       frames_per_packet=s.frames_per_packet, rate_kbps=s.rate_kbps,
                       target_error_mm=s.target_error_mm)
    stream_id = secrets.randbelow(256) if s.stream_id is None else s.stream_id
    if not 0 <= stream_id <= 255:
        raise ValueError(f"stream_id must be in 0..255, got {stream_id!r}")
    coder.stream_id = stream_id
    keyframe_asked = threading.Event()
    keyframe_requests = 0
    keyframes_forced = 0
    last_intra = -(10**9)
    bdp_lock = threading.Lock()
    bdp_bytes: list[bytes] = []  # the BDP published last (none yet: empty)
    bdp_version = 0
    sent_bytes = 0  # everything put: the BAP packets and the BDPs
    bdp_sent = 0
    sent = 0
    t_report = time.monotonic()
    bytes_report = 0
    sent_report = 0  # frames sent by the last report
    slow_warned = False

    def on_query(query) -> None:
        with bdp_lock:
            payload = bdp_bytes[0] if bdp_bytes else None
        if payload is not None:
            query.reply(bdp_key(s.stream), payload)

    def on_keyframe_request(sample) -> None:
        nonlocal keyframe_requests
        keyframe_requests += 1
        keyframe_asked.set()

    captured: dict[int, float] = {}  # capture time of each frame not yet sent

    def send(results) -> None:
        nonlocal keyframes_forced, last_intra, sent_bytes, bytes_report, pts, sent
        for frame_index, values, mask in results:
            capture_time = captured.pop(frame_index, time.time())
            if s.max_frames is not None and sent >= s.max_frames:
                continue
            forced = (keyframe_asked.is_set()
                      and sent - last_intra >= s.keyframe_min_interval)
            if forced:
                keyframe_asked.clear()
                coder.request_keyframe()
            # A loop restart's first frame (the smoother emits it late, by its own index).
            for packet in coder.encode_values(values, mask, pts,
                                              keyframe=(frame_index == pipeline.first_frame)):
                if packet.is_keyframe:
                    last_intra = sent
                    keyframes_forced += int(forced)
                pub.put(packet.data, attachment=CAPTURE_TIME.pack(capture_time))
                sent_bytes += len(packet.data)
                bytes_report += len(packet.data)
            pts += round(1e6 / s.fps)
            sent += 1

    pub = session.declare_publisher(bap_key(s.stream))
    queryable = session.declare_queryable(bdp_key(s.stream), on_query)
    keyframe_sub = (session.declare_subscriber(keyframe_key(s.stream), on_keyframe_request)
                    if s.keyframe_min_interval > 0 else None)
    log.info("encoder publishing on %s, stream id %d (listen %s, connect %s)",
             bap_key(s.stream), stream_id, s.listen, s.connect)
    period = 1.0 / s.fps
    next_t = time.monotonic()
    pts = 0
    try:
        for index, images in iterate(frames, loop=s.loop):
            if stop.is_set() or (s.max_frames is not None and sent >= s.max_frames):
                break
            captured[index] = time.time()
            results = pipeline.process(index, images)
            # The BDP once the body is estimated, and again where it changed (the texture
            # refined): put for subscribers, and the latest answers queries.
            bdp = pipeline.bdp() if not bdp_bytes or pipeline.bdp_version != bdp_version \
                else None
            if bdp is not None:
                data = bdp.to_bytes()
                first = not bdp_bytes
                with bdp_lock:
                    bdp_bytes[:] = [data]
                bdp_version = pipeline.bdp_version
                session.put(bdp_key(s.stream), data)
                sent_bytes += len(data)
                bdp_sent += len(data)
                if first:
                    log.info("body estimated (height %.3f m); BDP %d bytes published",
                             bdp.height, len(data))
                    next_t = time.monotonic()
                else:
                    log.info("BDP updated (the texture refined): %d bytes published",
                             len(data))
            send(results)
            # Frames that gave no BAPs (before the body estimate, or a previous loop's) are not
            # waited for.
            for old in [k for k in captured if k < index - 64 or k > index]:
                del captured[old]
            now = time.monotonic()
            if now - t_report >= 5.0:
                rate = (sent - sent_report) / (now - t_report)
                kbps = bytes_report * 8 / (now - t_report) / 1e3
                # Slower than the source, the link carries less per second than the stream
                # holds per second of video (the figure the stop line and the benches give).
                media = (f" ({bytes_report * 8 * s.fps / (sent - sent_report) / 1e3:.2f} per "
                         "second of video)" if sent > sent_report and rate < 0.9 * s.fps
                         else "")
                log.info("encoder: %d frames sent, %.2f kbit/s%s, %.1f frames/s over the last "
                         "%.0f s", sent, kbps, media, rate, now - t_report)
                if not slow_warned and sent_report and rate < 0.8 * s.fps:
                    slow_warned = True
                    log.warning("encoder: %.1f frames/s, under the source's %g: the decoded "
                                "motion plays slower than life (tracking is the slow part)",
                                rate, s.fps)
                t_report, bytes_report, sent_report = now, 0, sent
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()  # behind: do not try to catch up
    finally:
        try:
            send(pipeline.flush())  # the frames the smoother still holds
            for packet in coder.flush():  # the frames of a part-filled packet (N > 1)
                pub.put(packet.data, attachment=CAPTURE_TIME.pack(time.time()))
                sent_bytes += len(packet.data)
        finally:
            pipeline.close()
            if keyframe_sub is not None:
                keyframe_sub.undeclare()
            queryable.undeclare()
            pub.undeclare()
    seconds = sent / s.fps if sent else 0.0
    packet_bytes = sent_bytes - bdp_sent
    return {"frames": sent, "bytes": sent_bytes, "bdp_bytes": bdp_sent, "stream_id": stream_id,
            "keyframe_requests": keyframe_requests, "keyframes_forced": keyframes_forced,
            "kbit_per_s": (sent_bytes * 8 / seconds / 1e3) if seconds else 0.0,
            "packet_kbit_per_s": (packet_bytes * 8 / seconds / 1e3) if seconds else 0.0}
