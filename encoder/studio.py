"""The synthetic studio: a textured walking body seen by three close cameras, with its truth.

The studio is the embedded default input of the encoder and the ground truth of the tests and
benchmarks. A procedural gait (or a BVH clip) drives the H-Anim skeleton; the skinned, textured
body is rendered with pyrender/OSMesa into three 640x480 grey views at 25 fps; every frame's
truth is written beside the images: cameras, joint positions and rotations, BAP values, and the
key points (surface points on each segment) with their 3-D positions, projections and per-view
visibility from the depth buffer. Seeded: the same arguments give the same frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from encoder.gait import GaitParams, walk
from shared.body import BodyMesh, build_body, noise_texture, skin, vertex_normals
from shared.camera import Rig, look_at
from shared.errors import InputError
from shared.skeleton import (
    DEFAULT_CENTRES,
    JOINT_NAMES,
    baps_to_pose_batch,
    forward_kinematics,
    pose_to_baps,
)

log = logging.getLogger(__name__)

# Cache version. 2: OpenCV pixel centres; 3: the played part of a clip is centred; 4: key points
# whose matching window lies on the body, 4 per segment; 5: rendered 2x supersampled; 6: quota
# by segment area, only points whose window lies on the body; 7: at most two best-covered
# points on segments too thin for a window; 8: 5 points per median segment; 9: at least 3 per
# segment, trackable ones first; 10: the three are reached on small segments too (closer
# spacing when 10 px leaves fewer), not on one line; 11: the body drawn in front of the floor
# (its rigid feet dip below it).
STUDIO_VERSION = 11
VIEW_NAMES = ("left", "centre", "right")
KEYPOINT_MARGIN_PX = 12
"""Nearest a key point of the studio's key-point file lies to the centre view's edge (px)."""
KEYPOINT_VIEW_SHARE = 0.5
"""Share of the body's joints the frame the studio's key points are picked in shows at least
(inside the centre view by :data:`KEYPOINT_MARGIN_PX`). On 08_01, whose walker enters the view,
picking in frame 0 (3 of 17 joints) gave a fit through tracking of 135 and 199 mm MPJPE on two
texture seeds, this share (frame 2) 103 and 108 mm, the whole body (frame 8) 90 and 97 mm; but
the whole body starts 07_01 at frame 4, where its left arm, seen in frames 0-3, is hidden: 43
-> 51 mm through tracking and 2.6 -> 17 mm on the true key points."""
LATE_KEYPOINT_FRAMES = 7
"""Frames after the first in which the studio's key-point file picks the points of body parts the
first frame hides (a person would pick them where they show)."""


@dataclass(frozen=True)
class StudioConfig:
    """Everything that determines a studio sequence (hashable into a cache key)."""

    frames: int = 60
    fps: float = 25.0
    width: int = 640
    height: int = 480
    focal: float = 760.0  # pixels
    baseline: float = 0.4  # metres between neighbouring cameras
    distance: float = 4.0  # metres from the walk path to the centre camera
    camera_height: float = 1.0
    subject_scale: float = 1.0  # body size relative to the 1.75 m H-Anim default
    points_per_segment: int = 5
    supersample: int = 2  # render at 2x and average down (a camera integrates over its pixels)
    seed: int = 0
    bvh: str | None = None
    gait: GaitParams = field(default_factory=GaitParams)

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"frames must be at least 2, got {self.frames}")
        if not 1 <= self.supersample <= 4:
            raise ValueError(f"supersample must be 1..4, got {self.supersample}")
        for name in ("fps", "focal", "baseline", "distance", "subject_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")

    def key(self) -> str:
        d = asdict(self)
        if self.bvh:
            d["bvh_sha"] = hashlib.sha256(Path(self.bvh).read_bytes()).hexdigest()
        d["version"] = STUDIO_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class StudioSequence:
    """A rendered sequence and its truth.

    images : (T, C, H, W) uint8 grey frames, views in rig order (left, centre, right)
    bap_values : (T, 296) float, SI units (rad, m)
    joint_positions : (T, J, 3); joint_rotations : (T, J, 3, 3) local rotations
    points : (T, K, 3) key points; point_parts : (K,) segment names; point_joints : (K,)
    projections : (T, C, K, 2); visible : (T, C, K) bool
    keypoints0 : (K,) bool, the points a person would click in frame 0 of the centre view
    background : (C, H, W) uint8, each view of the empty studio (the clean plate a studio
    shoots before the subject walks in; :func:`render_background`)
    """

    config: StudioConfig
    rig: Rig
    images: np.ndarray
    bap_values: np.ndarray
    joint_positions: np.ndarray
    joint_rotations: np.ndarray
    points: np.ndarray
    point_vertices: np.ndarray
    point_parts: tuple[str, ...]
    point_joints: tuple[str, ...]
    projections: np.ndarray
    visible: np.ndarray
    centres: np.ndarray
    background: np.ndarray | None = None

    @property
    def fps(self) -> float:
        return self.config.fps

    def keypoint_file(self) -> dict:
        """The key-point file (centre view), as a person clicking them would write. It is
        picked in the first frame that shows most of the body: at least
        :data:`KEYPOINT_VIEW_SHARE` of its joints :data:`KEYPOINT_MARGIN_PX` inside the
        centre view (frame 0 but for a walker entering the view: 08_01's shows 3 of 17 joints
        in frame 0, 10 in frame 2). There: the points visible, and for each body part that
        frame shows none of, its points visible in the first of the next
        :data:`LATE_KEYPOINT_FRAMES` frames where at least three show and keep showing for
        two more frames (each such point carries its ``frame``; on 07_01 the first frame
        hides the left shank and foot and the right arm, which show by frame 4). No point
        lies within :data:`KEYPOINT_MARGIN_PX` of the image's edge, where the matching window
        and the side views' search leave the image."""
        c = self.rig.centre
        W, H = self.rig.cameras[c].size
        m = KEYPOINT_MARGIN_PX

        def inside(uv):
            return (uv[..., 0] > m) & (uv[..., 0] < W - 1 - m) & (uv[..., 1] > m) \
                & (uv[..., 1] < H - 1 - m)

        T = len(self.projections)
        cam = self.rig.cameras[c]
        joints_in = inside(cam.project(self.joint_positions)).sum(axis=1)
        # The first frame that shows at least half of the body (KEYPOINT_VIEW_SHARE).
        f0 = int(np.argmax(joints_in >= KEYPOINT_VIEW_SHARE * self.joint_positions.shape[1]))
        f0 = min(f0, max(T - 2, 0))
        last = min(f0 + LATE_KEYPOINT_FRAMES + 2, T - 1)
        shown = self.visible[:, c] & inside(self.projections[:, c])

        def entry(f: int, k: int) -> dict:
            x, y = self.projections[f, c, k]
            e = {"id": int(k), "part": self.point_parts[k], "x": round(float(x), 2),
                 "y": round(float(y), 2)}
            return e if f == f0 else {**e, "frame": f}

        first = shown[f0]
        pts = [entry(f0, k) for k in np.flatnonzero(first)]
        parts = np.asarray(self.point_parts)
        for part in sorted(set(self.point_parts) - set(parts[first])):
            own = parts == part
            for f in range(f0 + 1, min(f0 + LATE_KEYPOINT_FRAMES + 1, T)):
                # A part coming out from behind another: picked where three of its points
                # show, and keep showing for the next two frames (not on the occluder's rim).
                steady = own & shown[f] & shown[min(f + 1, last)] & shown[min(f + 2, last)]
                if steady.sum() >= 3:
                    pts += [entry(f, k) for k in np.flatnonzero(own & shown[f])]
                    break
        return {"format": "bapcast-keypoints", "version": 1, "view": self.rig.names[c],
                "frame": f0, "points": pts}

    def keypoints(self) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
        """The key-point file's points as the encoder reads them: centre-view pixels (N, 2),
        their indices into the truth arrays (N,), their body parts and the frame each pixel
        belongs to (N,) (the tracker's ``start_frames``)."""
        doc = self.keypoint_file()
        pts = doc["points"]
        return (np.array([[p["x"], p["y"]] for p in pts]), np.array([p["id"] for p in pts]),
                [p["part"] for p in pts],
                np.array([p.get("frame", doc["frame"]) for p in pts], int))


def make_rig(cfg: StudioConfig) -> Rig:
    """Three cameras in a row, ``baseline`` apart, looking at the middle of the walk path."""
    K = np.array([[cfg.focal, 0, (cfg.width - 1) / 2], [0, cfg.focal, (cfg.height - 1) / 2],
                  [0, 0, 1.0]])
    target = (0.0, 0.9 * cfg.subject_scale, 0.0)
    cams = tuple(look_at(name, (dx * cfg.baseline, cfg.camera_height, cfg.distance), target,
                         K=K, size=(cfg.width, cfg.height))
                 for name, dx in zip(VIEW_NAMES, (-1.0, 0.0, 1.0)))
    return Rig(cams, centre=1, metadata={"source": "bapcast studio"})


def motion_values(cfg: StudioConfig) -> np.ndarray:
    """BAP values (T, 296) in SI units driving the studio: the gait, or the BVH clip."""
    if cfg.bvh is None:
        return walk(cfg.frames, cfg.fps, cfg.gait)
    from shared.bvh import Motion, place_motion, read_bvh, retarget_to_hanim

    motion = retarget_to_hanim(read_bvh(cfg.bvh), fps=cfg.fps)
    n = min(cfg.frames, len(motion.local_rotations))
    if n < 2:
        raise InputError(f"{cfg.bvh}: too few frames after resampling to {cfg.fps} fps")
    # Centre the part that is played (not the whole clip) in front of the cameras.
    motion = place_motion(Motion(motion.local_rotations[:n], motion.root_translation[:n],
                                 motion.fps, motion.source))
    values = np.zeros((n, 296))
    for i in range(n):
        v, _ = pose_to_baps(motion.local_rotations[i], motion.root_translation[i])
        values[i] = v * 1e-5
    return values


def render_sequence(cfg: StudioConfig = StudioConfig(),
                    progress: Callable[[int, int], None] | None = None) -> StudioSequence:
    """Render a studio sequence and its truth; ``progress(done, total)`` is called per frame."""
    from shared.render import Renderer, supersampled

    rig = make_rig(cfg)
    centres = DEFAULT_CENTRES * cfg.subject_scale
    values = motion_values(cfg)
    T = len(values)
    rots, trans = baps_to_pose_batch(values)
    trans = trans * cfg.subject_scale
    pos, glob = forward_kinematics(rots, trans, centres)
    body = build_body(centres)
    tex = noise_texture(1280, seed=cfg.seed + 1)
    floor, wall = _backdrop_textures(cfg)
    C, H, W = len(rig), cfg.height, cfg.width
    images = np.empty((T, C, H, W), np.uint8)
    depths0 = None
    verts = np.empty((T,) + body.vertices.shape)
    point_vertices = None
    vis_all = []
    S = cfg.supersample
    hi_cams = [supersampled(cam, S) for cam in rig.cameras]
    background = np.empty((C, H, W), np.uint8)
    with Renderer(W * S, H * S, tex, background_textures=(floor, wall)) as renderer:
        for i in range(T):
            v = skin(body, pos[i], glob[i])
            verts[i] = v
            normals = vertex_normals(v, body.faces, body.merge)
            renderer.set_body(v, body.faces, body.uv, normals)
            depths = []
            for c, cam in enumerate(hi_cams):
                grey, depth, plate = _body_view(renderer, cam, S)
                images[i, c] = grey
                depths.append(depth)
                if i == 0:
                    background[c] = plate
            if i == 0:
                depths0 = depths
                point_vertices = _choose_points(body, v, normals, rig, depths0, images[0],
                                                cfg.points_per_segment,
                                                np.random.default_rng(cfg.seed))
            vis_all.append(np.stack([_visible(cam, v[point_vertices], d)
                                     for cam, d in zip(rig.cameras, depths)]))
            if progress is not None:
                progress(i + 1, T)
    points = verts[:, point_vertices]
    seg_of = body.segment[point_vertices]
    parts = tuple(body.segments[s].name for s in seg_of)
    joints = tuple(body.segments[s].joint for s in seg_of)
    projections = np.stack([cam.project(points) for cam in rig.cameras], axis=1)
    return StudioSequence(cfg, rig, images, values, pos, rots, points, point_vertices, parts,
                          joints, projections, np.stack(vis_all), centres, background)


def _body_view(renderer, hi_cam, S: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view of the body in front of the set, rendered at ``S`` times the size and averaged
    down: the grey frame (H, W) uint8, the body's depth (H, W) in metres at the pixel centres
    (0 off the body) and the grey plate of the empty set (H, W) uint8.

    The body is drawn in front of the floor and wall wherever it is drawn. Its feet are rigid:
    where a real foot rolls over its toes, the studio's heel or toes dip below the floor (by up
    to 12 cm in the CMU walks), and a one-pass render would cut them off at the floor line
    while the truth still holds their points. Drawn whole, they stay what the truth says:
    points in front of the cameras, hidden only by the body itself.
    """
    from shared.render import composite, to_grey

    body, body_depth, plate, plate_depth = renderer.render_layers(hi_cam)
    colour = composite(body, body_depth, plate, plate_depth, body_in_front=True)
    depth = renderer.linear_depth(body_depth)
    return (_downsample(to_grey(colour), S), depth[S // 2::S, S // 2::S],
            _downsample(to_grey(plate), S))


def _downsample(grey: np.ndarray, S: int) -> np.ndarray:
    """A grey image rendered at ``S`` times the size, averaged down (area interpolation)."""
    import cv2

    if S == 1:
        return grey
    return cv2.resize(grey, (grey.shape[1] // S, grey.shape[0] // S),
                      interpolation=cv2.INTER_AREA)


def render_background(cfg: StudioConfig, cameras) -> np.ndarray:
    """The empty studio (floor and wall, no person) seen by each of ``cameras``: (C, H, W)
    uint8, rendered as :func:`render_sequence` renders its views (same textures,
    supersampled)."""
    from shared.render import Renderer, supersampled, to_grey

    floor, wall = _backdrop_textures(cfg)
    S = cfg.supersample
    w, h = cameras[0].size
    with Renderer(w * S, h * S, None, background_textures=(floor, wall)) as r:
        return np.stack([_downsample(to_grey(r.render(supersampled(cam, S), depth=False)[0]), S)
                         for cam in cameras])


def _backdrop_textures(cfg: StudioConfig) -> tuple[np.ndarray, np.ndarray]:
    """The floor's and the wall's textures of a studio sequence."""
    floor = noise_texture(512, seed=cfg.seed + 2, scales=(2.0, 5.0, 14.0), contrast=0.6)
    wall = noise_texture(512, seed=cfg.seed + 3, scales=(3.0, 8.0, 20.0), contrast=0.5)
    return floor, wall


def _visible(cam, points: np.ndarray, depth: np.ndarray, tol: float = 0.02) -> np.ndarray:
    """Per point: inside the image and not hidden (depth test against the rendered depth)."""
    uv = cam.project(points)
    z = cam.to_camera(points)[:, 2]
    w, h = cam.size
    out = np.zeros(len(points), bool)
    for k, ((u, v), zk) in enumerate(zip(uv, z)):
        iu, iv = round(u), round(v)
        if not (1 <= iu < w - 1 and 1 <= iv < h - 1):
            continue
        win = depth[iv - 1:iv + 2, iu - 1:iu + 2]
        win = win[win > 0]
        out[k] = win.size > 0 and np.min(np.abs(win - zk)) < tol
    return out


MIN_POINTS_PER_SEGMENT = 3  # the fit needs three points to know a segment's rotation


def _window_on_body(cam, points: np.ndarray, depth: np.ndarray, half: int,
                    tol: float = 0.12) -> np.ndarray:
    """Per point: the fraction of the (2*half+1)^2 window around its projection whose depth is
    within ``tol`` m of the point's (0 where the window leaves the image)."""
    uv = cam.project(points)
    z = cam.to_camera(points)[:, 2]
    h, w = depth.shape
    out = np.zeros(len(points))
    for k, ((u, v), zk) in enumerate(zip(uv, z)):
        iu, iv = round(u), round(v)
        if not (half <= iu < w - half and half <= iv < h - half):
            continue
        win = depth[iv - half:iv + half + 1, iu - half:iu + half + 1]
        out[k] = np.mean(np.abs(win - zk) < tol)
    return out


def _spread(points: np.ndarray) -> float:
    """How far (m) points (M, 3) are from lying on one line: their second singular value."""
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(sv[1]) if sv.size > 1 else 0.0


def _choose_points(body: BodyMesh, verts: np.ndarray, normals: np.ndarray, rig: Rig,
                   depths, images0: np.ndarray, per_segment: int, rng) -> np.ndarray:
    """Vertex indices of the key points: per segment (as many as its area warrants), rigidly
    attached surface points facing the centre camera whose matching window lies on the body,
    seen by all views where possible, well textured, spread apart; at least three per segment
    (the best covered make up the number on segments too thin for a window)."""
    import cv2

    centre = rig.cameras[rig.centre]
    img = images0[rig.centre].astype(np.float32)
    # Shi-Tomasi corner measure of the centre view.
    corner = cv2.cornerMinEigenVal(img, 7, 3)
    rigid = body.weights.max(axis=1) > 0.999
    view_dir = centre.centre - verts
    view_dir /= np.linalg.norm(view_dir, axis=1, keepdims=True)
    facing = np.einsum("ij,ij->i", normals, view_dir)
    chosen = []
    margin = 12
    half = 7  # the tracker's LSM window half size
    # Quota per segment from its surface area (the torso holds more points than a hand).
    tri = verts[body.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    seg_area = np.array([area[body.segment[body.faces[:, 0]] == s].sum()
                         for s in range(len(body.segments))])
    quota = np.clip(np.round(per_segment * np.sqrt(seg_area / np.median(seg_area))), 1,
                    2 * per_segment).astype(int)
    for s in range(len(body.segments)):
        cand = np.flatnonzero((body.segment == s) & rigid & (facing > 0.35))
        if cand.size == 0:
            continue
        vis = np.all(np.stack([_visible(cam, verts[cand], d) for cam, d in
                               zip(rig.cameras, depths)]), axis=0)
        uv = centre.project(verts[cand])
        # A careful picker clicks points whose matching window lies on the body in the centre
        # view and at least one side view (a window straddling the silhouette sees the
        # background move differently): the others are not trackable to sub-pixel precision.
        cover = np.stack([_window_on_body(cam, verts[cand], d, half)
                          for cam, d in zip(rig.cameras, depths)])
        others = np.delete(cover, rig.centre, axis=0).max(axis=0)
        keep = (cover[rig.centre] >= 0.98) & (others >= 0.98)
        # Every segment needs three points for the fit to know its rotation: where too few
        # windows lie on the body (a hand, a forearm, a leg seen edge-on) the best-covered
        # others make up the number, picked after the trackable ones.
        per_segment_here = max(int(quota[s]), MIN_POINTS_PER_SEGMENT)
        inside = ((uv[:, 0] > margin) & (uv[:, 0] < centre.size[0] - margin) &
                  (uv[:, 1] > margin) & (uv[:, 1] < centre.size[1] - margin))
        score = np.zeros(len(cand))
        ok = inside
        iu = np.clip(np.round(uv[:, 0]).astype(int), 0, centre.size[0] - 1)
        iv = np.clip(np.round(uv[:, 1]).astype(int), 0, centre.size[1] - 1)
        score[ok] = corner[iv[ok], iu[ok]]
        score = score * (1 + 2 * vis) + 1e-9 * rng.random(len(cand))
        if keep.sum() >= per_segment_here:
            cand, vis, uv, score = cand[keep], vis[keep], uv[keep], score[keep]
        else:
            # Trackable first (by texture), then the rest by how much of their window is body.
            both = np.minimum(cover[rig.centre], others)
            score = np.where(keep, 10.0 + score / (score.max() + 1e-12), both)
        order = np.argsort(-score)
        p3 = verts[cand]
        picked: list[int] = []
        # Spread 10 px apart; a segment small in the image that holds fewer at that spacing
        # is filled up to the minimum at closer spacings (its windows overlap, which LSM
        # tolerates; a segment with fewer than three points leaves its rotation unknown).
        for spacing, wanted in ((10.0, per_segment_here), (5.0, MIN_POINTS_PER_SEGMENT),
                                (2.5, MIN_POINTS_PER_SEGMENT)):
            for idx in order:
                if len(picked) >= wanted:
                    break
                if idx in picked or (picked and np.min(
                        np.linalg.norm(uv[picked] - uv[idx], axis=1)) < spacing):
                    continue
                if len(picked) >= 2 and _spread(p3[picked]) < 0.01 and \
                        _spread(p3[picked + [idx]]) < 0.01:
                    continue  # points on one line leave the rotation about it unknown
                picked.append(idx)
        chosen.extend(cand[picked])
    return np.array(chosen, dtype=int)


# ---------------------------------------------------------------------------------------------
# Files


def save_sequence(seq: StudioSequence, out: str | Path, *, progress=None) -> Path:
    """Write images (one PNG folder per view), truth.npz, truth.json, rig.toml, keypoints.json
    and each view's plate of the empty studio (background/VIEW.png, for ``--background``)."""
    import cv2

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if seq.background is not None:
        (out / "background").mkdir(exist_ok=True)
        for name, plate in zip(seq.rig.names, seq.background):
            if not cv2.imwrite(str(out / "background" / f"{name}.png"), plate):
                raise InputError(f"{out / 'background'}: cannot write images")
    T = len(seq.images)
    for c, name in enumerate(seq.rig.names):
        (out / name).mkdir(exist_ok=True)
    for i in range(T):
        for c, name in enumerate(seq.rig.names):
            if not cv2.imwrite(str(out / name / f"{i:06d}.png"), seq.images[i, c]):
                raise InputError(f"{out / name}: cannot write images")
        if progress is not None:
            progress(i + 1, T)
    seq.rig.save(out / "rig.toml")
    np.savez_compressed(out / "truth.npz", bap_values=seq.bap_values,
                        joint_positions=seq.joint_positions, joint_rotations=seq.joint_rotations,
                        points=seq.points, projections=seq.projections, visible=seq.visible,
                        point_vertices=seq.point_vertices, centres=seq.centres)
    truth = {"format": "bapcast-studio-truth", "version": STUDIO_VERSION, "fps": seq.fps,
             "frames": T, "views": list(seq.rig.names), "joints": list(JOINT_NAMES),
             "point_parts": list(seq.point_parts), "point_joints": list(seq.point_joints),
             "config": {k: v for k, v in asdict(seq.config).items()},
             "arrays": "truth.npz"}
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    (out / "keypoints.json").write_text(json.dumps(seq.keypoint_file(), indent=1))
    return out


def cache_path(cfg: StudioConfig, cache_dir: str | Path) -> Path:
    return Path(cache_dir) / f"studio-{cfg.key()}.npz"


def load_or_render(cfg: StudioConfig, cache_dir: str | Path | None, progress=None
                   ) -> StudioSequence:
    """Render once and cache (images and truth) under ``cache_dir``; later calls load it."""
    if cache_dir is not None:
        path = cache_path(cfg, cache_dir)
        if path.exists():
            try:
                return _load_cache(cfg, path)
            except (OSError, ValueError, KeyError) as exc:
                log.warning("studio cache %s unreadable (%s); rendering again", path, exc)
    seq = render_sequence(cfg, progress)
    if cache_dir is not None:
        path = cache_path(cfg, cache_dir)
        path.parent.mkdir(parents=True, exist_ok=True)
        # A name of its own per process, so that two renders of one sequence at once (two
        # users, or parallel test workers) never write into each other's file.
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, images=seq.images, bap_values=seq.bap_values,
                 joint_positions=seq.joint_positions, joint_rotations=seq.joint_rotations,
                 points=seq.points, point_vertices=seq.point_vertices,
                 projections=seq.projections, visible=seq.visible, centres=seq.centres,
                 parts=np.array(seq.point_parts), joints=np.array(seq.point_joints),
                 background=seq.background)
        tmp.replace(path)
    return seq


def _load_cache(cfg: StudioConfig, path: Path) -> StudioSequence:
    rig = make_rig(cfg)
    with np.load(path) as z:
        # Caches written before the studio kept its empty plate render it now (a second).
        background = (z["background"] if "background" in z.files
                      else render_background(cfg, rig.cameras))
        return StudioSequence(cfg, rig, z["images"], z["bap_values"],
                              z["joint_positions"], z["joint_rotations"], z["points"],
                              z["point_vertices"], tuple(str(s) for s in z["parts"]),
                              tuple(str(s) for s in z["joints"]), z["projections"],
                              z["visible"], z["centres"], background)
