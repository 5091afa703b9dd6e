"""Calibration input: per camera a video, an image folder or a glob pattern of images.

Frames of different cameras are matched by a sync key: the trailing number of each image's
file name when every name has one (``left07.jpg`` and ``right07.jpg`` are the same instant, as
are ``cam1/000007.png`` and ``cam2/000007.png``), else the whole file stem, else the position in
sorted order (with a warning when the counts differ); video frames by their index.
"""

from __future__ import annotations

import glob
import logging
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from encoder.calibration.boards import Board
from encoder.calibration.solve import Observations
from shared.errors import InputError

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
_TRAILING = re.compile(r"(\d+)\D*$")


@dataclass
class Source:
    """One camera's frames: ``items`` maps a sync label to a file (images) or frame index."""

    path: str
    kind: str  # "images" | "video"
    labels: list[str]
    items: dict[str, str | int]


def open_source(spec: str | os.PathLike, *, every: int = 1) -> Source:
    """A folder of images, a glob pattern of images, or a video file (every ``every``-th frame)."""
    spec = str(spec)
    path = Path(spec)
    if path.is_dir():
        files = sorted(str(p) for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise InputError(f"{spec}: folder holds no images ({', '.join(IMAGE_EXTENSIONS)})")
        files = files[::every]
        return Source(spec, "images", [], {f: f for f in files})
    if path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS:
        cap = cv2.VideoCapture(spec)
        if not cap.isOpened():
            raise InputError(f"{spec}: cannot open the video")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        if n <= 0:
            raise InputError(f"{spec}: the video has no frames")
        idx = list(range(0, n, every))
        return Source(spec, "video", [str(i) for i in idx], {str(i): i for i in idx})
    if path.is_file():
        raise InputError(f"{spec}: neither an image folder nor a video "
                         f"({', '.join(VIDEO_EXTENSIONS)})")
    files = sorted(f for f in glob.glob(spec) if Path(f).suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise InputError(f"{spec}: no such folder or video, and no images match it as a pattern")
    files = files[::every]
    return Source(spec, "images", [], {f: f for f in files})


def synchronise(sources: list[Source]) -> None:
    """Give every image source's frames labels shared across cameras (in place)."""
    img = [s for s in sources if s.kind == "images"]
    if not img:
        return
    stems = [[Path(f).stem for f in s.items] for s in img]
    nums = [[_TRAILING.search(st) for st in ss] for ss in stems]
    if all(all(nums_s) for nums_s in nums) and all(
            len({int(m.group(1)) for m in ms}) == len(ms) for ms in nums):
        keys = [[str(int(m.group(1))) for m in ms] for ms in nums]
    elif all(len(set(ss)) == len(ss) for ss in stems) and len(img) > 1 and all(
            set(ss) & set(stems[0]) for ss in stems[1:]):
        keys = stems
    else:
        counts = {len(s.items) for s in img}
        if len(counts) > 1:
            log.warning("image sources hold different numbers of images (%s) and their names "
                        "carry no frame numbers; matching them by sorted position",
                        ", ".join(str(len(s.items)) for s in img))
        keys = [[str(i) for i in range(len(s.items))] for s in img]
    for s, ks in zip(img, keys):
        files = list(s.items.values())
        s.items = dict(zip(ks, files))
        s.labels = list(ks)


def _read(source: Source, label: str) -> np.ndarray:
    item = source.items[label]
    if source.kind == "images":
        im = cv2.imread(str(item), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise InputError(f"{item}: not a readable image")
        return im
    raise AssertionError("videos are read sequentially")


def _video_frames(source: Source):
    cap = cv2.VideoCapture(source.path)
    wanted = {v: k for k, v in source.items.items()}
    last = max(wanted)
    i = 0
    try:
        while i <= last:
            if i in wanted:
                ok, frame = cap.read()
                if not ok:
                    break
                grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                yield wanted[i], grey
            elif not cap.grab():
                break
            i += 1
    finally:
        cap.release()


def detect_board(board: Board, specs: list[str], names: list[str] | None = None, *,
                 every: int = 1, subpix_window: int = 5,
                 progress: Callable[[int, int], None] | None = None,
                 workers: int | None = None) -> Observations:
    """Detect the board in every frame of every camera; ``progress(done, total)`` per frame."""
    if every < 1:
        raise InputError(f"every must be at least 1, got {every}")
    names = list(names) if names else [_name(s, i) for i, s in enumerate(specs)]
    if len(names) != len(specs):
        raise InputError(f"{len(names)} camera names for {len(specs)} sources")
    if len(set(names)) != len(names):
        raise InputError(f"camera names must differ, got {', '.join(names)}")
    sources = [open_source(s, every=every) for s in specs]
    synchronise(sources)
    total = sum(len(s.items) for s in sources)
    done = 0
    dets: list[dict] = []
    sizes: list[tuple[int, int]] = []
    frames: list[int] = []
    workers = workers or min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        for src, name in zip(sources, names):
            if src.kind == "images":
                frames_iter = ((k, _read(src, k)) for k in src.labels)
            else:
                frames_iter = _video_frames(src)
            found: dict = {}
            size = None
            futures = []
            for label, grey in frames_iter:
                h, w = grey.shape[:2]
                if size is None:
                    size = (w, h)
                elif size != (w, h):
                    where = src.items[label] if src.kind == "images" else f"{src.path} #{label}"
                    raise InputError(f"{where}: image is {w}x{h}, the camera's others are "
                                     f"{size[0]}x{size[1]}")
                futures.append((label, pool.submit(board.detect, grey,
                                                   subpix_window=subpix_window)))
                if len(futures) >= 2 * workers:
                    done = _collect(futures, found, done, total, progress)
            done = _collect(futures, found, done, total, progress)
            if size is None:
                raise InputError(f"{src.path}: no frames could be read")
            n = len(src.items)
            log.info("camera %s: board found in %d of %d frames", name, len(found), n)
            dets.append(found)
            sizes.append(size)
            frames.append(n)
    if progress is not None and done < total:
        progress(total, total)
    return Observations(names, sizes, dets, frames)


def _collect(futures, found, done, total, progress) -> int:
    for label, fut in futures:
        det = fut.result()
        if det is not None:
            found[label] = det
        done += 1
        if progress is not None:
            progress(done, total)
    futures.clear()
    return done


def _name(spec: str, i: int) -> str:
    p = Path(spec)
    if p.is_dir() or p.suffix.lower() in VIDEO_EXTENSIONS:
        return p.stem if p.name else f"cam{i}"
    stem = Path(spec).stem.rstrip("*?[]0123456789_-")
    return stem or f"cam{i}"


def detect_in_images(board: Board, images: np.ndarray, names: list[str], *,
                     subpix_window: int = 5,
                     progress: Callable[[int, int], None] | None = None,
                     workers: int | None = None) -> Observations:
    """Detect the board in in-memory frames ``images`` (T, C, H, W); labels are frame numbers."""
    T, C = images.shape[:2]
    if len(names) != C:
        raise InputError(f"{len(names)} camera names for {C} views")
    workers = workers or min(4, os.cpu_count() or 1)
    jobs = [(t, c) for c in range(C) for t in range(T)]
    with ThreadPoolExecutor(workers) as pool:
        futs = [pool.submit(board.detect, images[t, c], subpix_window=subpix_window)
                for t, c in jobs]
        dets: list[dict] = [{} for _ in range(C)]
        for i, ((t, c), fut) in enumerate(zip(jobs, futs)):
            d = fut.result()
            if d is not None:
                dets[c][str(t)] = d
            if progress is not None:
                progress(i + 1, len(jobs))
    size = (images.shape[3], images.shape[2])
    return Observations(list(names), [size] * C, dets, [T] * C)
