"""Capture sources: three synchronised views from the studio, image folders or video files."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from shared.camera import Camera, Rig
from shared.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _read_view(path: Path) -> np.ndarray:
    """All frames (T, H, W) uint8 grey of one view: an image folder or a video file."""
    import cv2

    if not path.exists():
        raise InputError(f"{path}: no such video or image folder")
    frames = []
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"{path}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{f}: unreadable image")
            frames.append(img)
    else:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(f"{path}: unreadable video")
        while True:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
        cap.release()
        if not frames:
            raise InputError(f"{path}: the video has no frames")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise InputError(f"{path}: frames of different sizes {sorted(shapes)}")
    return np.stack(frames)


LETTERBOX_BLACK = 12.0
"""Mean grey level under which the bands at a frame's top and bottom count as black."""


def letterboxed_camera(cam: Camera, frame: np.ndarray) -> Camera | None:
    """``cam`` as it sees the frames of a video that is its calibrated image scaled to the
    frame's width and letterboxed (black bands top and bottom), or None where ``frame``
    (H, W) is not such a picture (bands under a pixel, a scale more than 5 % off 1, or bands
    not black: :data:`LETTERBOX_BLACK`). Qualisys exports its Miqus videos so: 1080x1920
    frames of a sensor calibrated at 1088x1920 (Pose2Sim's demo). With ``s = W / W_cal`` and
    ``pad = (H - s H_cal) / 2``, a calibrated pixel (x, y) lands at ``(s (x + 0.5) - 0.5,
    s (y + 0.5) - 0.5 + pad)``: K is scaled accordingly; the distortion, in normalised
    coordinates, is kept."""
    H, W = frame.shape[:2]
    wc, hc = cam.size
    s = W / wc
    pad = (H - s * hc) / 2
    band = int(np.floor(pad))
    if (W, H) == (wc, hc) or band < 1 or abs(s - 1) > 0.05:
        return None
    if not (frame[:band].mean() < LETTERBOX_BLACK and frame[H - band:].mean() < LETTERBOX_BLACK):
        return None
    A = np.array([[s, 0, 0.5 * (s - 1)], [0, s, 0.5 * (s - 1) + pad], [0, 0, 1.0]])
    return replace(cam, K=A @ cam.K, size=(W, H))


def load_views(paths, rig: Rig) -> tuple[np.ndarray, Rig]:
    """Frames (T, C, H, W) of three views (rig order), checked against each other and the
    rig, and the rig as they see it. A view whose frames are its camera's calibrated image
    letterboxed (:func:`letterboxed_camera`) gets its camera fitted to them (logged); any other
    size than the camera's is an error. Views of different sizes are padded with black at the
    right and bottom to the largest (their pixels' coordinates unchanged), which becomes every
    camera's size."""
    paths = [Path(p) for p in paths]
    if len(paths) != len(rig):
        hint = (f"; choose {len(paths)} of them with --cameras ({', '.join(rig.names)})"
                if len(rig) > len(paths) else "")
        raise InputError(f"{len(paths)} views given but the rig has {len(rig)} cameras{hint}")
    views = [_read_view(p) for p in paths]
    lengths = {len(v) for v in views}
    if len(lengths) != 1:
        raise InputError("views of different lengths: " +
                         ", ".join(f"{p}: {len(v)} frames" for p, v in zip(paths, views)))
    cams = []
    for p, v, cam in zip(paths, views, rig.cameras):
        h, w = v.shape[1:]
        if (w, h) != tuple(cam.size):
            fitted = letterboxed_camera(cam, v[0])
            if fitted is None:
                raise InputError(f"{p}: frames are {w}x{h} but rig camera {cam.name!r} is "
                                 f"{cam.size[0]}x{cam.size[1]}")
            log.warning("%s: frames are %dx%d, rig camera %r %dx%d: taken as its image scaled "
                        "by %.4f and letterboxed (black bands of %.2f px top and bottom)", p, w,
                        h, cam.name, *cam.size, w / cam.size[0],
                        (h - w / cam.size[0] * cam.size[1]) / 2)
            cam = fitted
        cams.append(cam)
    frames = pad_views(views)
    size = (frames.shape[-1], frames.shape[-2])
    return frames, replace(rig, cameras=tuple(replace(c, size=size) for c in cams))


def pad_views(views) -> np.ndarray:
    """Per-view frames (T, H_c, W_c) or images (H_c, W_c) stacked along a new second (first)
    axis, padded with black at the right and bottom to the largest size."""
    views = [np.asarray(v) for v in views]
    H = max(v.shape[-2] for v in views)
    W = max(v.shape[-1] for v in views)
    out = np.zeros((*views[0].shape[:-2], len(views), H, W), views[0].dtype)
    for c, v in enumerate(views):
        out[..., c, :v.shape[-2], :v.shape[-1]] = v
    return out


MEDIAN_FRAMES = 51
"""Most frames, evenly spaced, a plate is the per-pixel median of (:func:`median_plate`)."""


def median_plate(frames: np.ndarray, max_frames: int = MEDIAN_FRAMES) -> np.ndarray:
    """The per-pixel median (H, W) uint8 of one view's frames (T, H, W), of at most
    ``max_frames`` of them evenly spaced (an odd count where there are more: no two middle
    values to average): the empty set where each pixel shows it in most frames (a person
    walking across it), with the cameras' noise averaged down. Computed in bands of rows, so
    a long 1080p video needs no more memory than its frames."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or not len(frames):
        raise ValueError(f"frames must have shape (T, H, W), got {frames.shape}")
    T = len(frames)
    if T > max_frames:
        n = max_frames if max_frames % 2 else max_frames - 1
        frames = frames[np.linspace(0, T - 1, n).round().astype(int)]
    out = np.empty(frames.shape[1:], np.uint8)
    band = max(1, (1 << 24) // max(1, frames.shape[0] * frames.shape[2]))
    for y in range(0, out.shape[0], band):
        med = np.median(frames[:, y:y + band], axis=0)
        out[y:y + band] = np.clip(np.round(med), 0, 255)
    return out


def load_background(paths, rig: Rig) -> np.ndarray:
    """Each camera's plate of the empty set (C, H, W) uint8, rig order: from an image, or the
    per-pixel median of an image folder's or a video's frames (a few seconds of the empty set
    give a plate with little of the cameras' noise), checked against the rig (as
    :func:`load_views` returns it) and padded as :func:`load_views` pads the views."""
    import cv2

    paths = [Path(p) for p in paths]
    if len(paths) != len(rig):
        raise InputError(f"{len(paths)} background plates given but the rig has {len(rig)} "
                         "cameras")
    plates = []
    for p, cam in zip(paths, rig.cameras):
        if not p.exists():
            raise InputError(f"{p}: no such background image, image folder or video")
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{p}: unreadable image")
        else:
            img = median_plate(_read_view(p))
        h, w = img.shape
        if (w, h) != tuple(cam.size):
            raise InputError(f"{p}: the background is {w}x{h} but rig camera {cam.name!r} is "
                             f"{cam.size[0]}x{cam.size[1]}")
        plates.append(img)
    return pad_views(plates)


KEYPOINTS_FORMAT = "bapcast-keypoints"


def load_keypoint_document(path: str | Path) -> dict:
    """The JSON document of a key-point file (format ``bapcast-keypoints``), unchecked beyond
    its format; InputError naming the file when it is missing or not one."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: key-point file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable JSON key-point file ({exc})") from None
    if not isinstance(d, dict) or d.get("format") != KEYPOINTS_FORMAT:
        raise InputError(f"{path}: not a bapcast key-point file (field 'format')")
    return d


def read_keypoints(path: str | Path, image_size: tuple[int, int]
                   ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Centre-view key points (N, 2), their body-part labels and the frame of each (N,) int
    (a frame of the video, the ``start_frames`` of :class:`encoder.service.MotionPipeline`,
    which starts tracking at the earliest), from a key-point JSON file. Its points were
    picked in its ``frame``; a point may carry its own ``frame``, at or after the file's: a
    body part that frame hides is picked where it shows."""
    path = Path(path)
    d = load_keypoint_document(path)
    pts = d.get("points")
    if not isinstance(pts, list) or len(pts) < 6:
        raise InputError(f"{path}: field 'points' must list at least 6 key points")
    first = d.get("frame", 0)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise InputError(f"{path}: field 'frame' must be an integer 0 or more, got {first!r}")
    xy, parts, frames = [], [], []
    w, h = image_size
    for i, p in enumerate(pts):
        try:
            x, y, part = float(p["x"]), float(p["y"]), str(p["part"])
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: point {i} needs numeric 'x', 'y' and a 'part'") from None
        if not (0 <= x < w and 0 <= y < h):
            raise InputError(f"{path}: point {i} ({x:.1f}, {y:.1f}) lies outside the {w}x{h} image")
        f = p.get("frame", first)
        if isinstance(f, bool) or not isinstance(f, int) or f < first:
            raise InputError(f"{path}: point {i}: 'frame' must be an integer at or after the "
                             f"file's frame {first}, got {f!r}")
        xy.append((x, y))
        parts.append(part)
        frames.append(f)
    return np.array(xy), parts, np.array(frames, int)


def iterate(frames: np.ndarray, *, loop: bool) -> Iterator[tuple[int, np.ndarray]]:
    """(index within the sequence, frames (C, H, W)), once or looping forever."""
    while True:
        for i in range(len(frames)):
            yield i, frames[i]
        if not loop:
            return
