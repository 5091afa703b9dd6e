"""Capture inputs: the background plates of the empty set (an image, or the median of a
folder's or a video's frames), checked against the rig."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from encoder.capture import load_background
from encoder.service import EncoderSettings, prepare_source
from encoder.studio import StudioConfig, make_rig
from shared.errors import InputError


@pytest.fixture(scope="module")
def rig():
    return make_rig(StudioConfig(width=64, height=48))


def test_a_plate_is_an_image_or_the_median_of_a_folder_or_video(rig, tmp_path):
    rng = np.random.default_rng(5)
    clean = rng.integers(20, 230, (3, 48, 64)).astype(np.uint8)
    # Left: one image. Centre: a folder of noisy frames, one with a person-sized blob walking
    # through. Right: a video (lossless) of the same.
    cv2.imwrite(str(tmp_path / "left.png"), clean[0])
    folder = tmp_path / "centre"
    folder.mkdir()
    frames = []
    for i in range(9):
        f = np.clip(clean[1] + rng.normal(0, 2, clean[1].shape), 0, 255).astype(np.uint8)
        if i < 3:
            f[10:30, 5 + 10 * i:20 + 10 * i] = 255  # someone passing, in a third of the frames
        frames.append(f)
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    video = tmp_path / "right.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 25, (64, 48), False)
    for f in frames:
        out.write(np.clip(clean[2].astype(int) + (f.astype(int) - clean[1]), 0, 255)
                  .astype(np.uint8))
    out.release()
    plates = load_background([tmp_path / "left.png", folder, video], rig)
    assert plates.shape == (3, 48, 64) and plates.dtype == np.uint8
    assert np.array_equal(plates[0], clean[0])
    for v in (1, 2):
        diff = np.abs(plates[v].astype(int) - clean[v])
        assert diff.max() <= 5 and diff.mean() < 1.2  # the median: noise and passer-by gone


def test_bad_plates_are_input_errors_naming_the_file(rig, tmp_path):
    img = np.zeros((48, 64), np.uint8)
    cv2.imwrite(str(tmp_path / "ok.png"), img)
    cv2.imwrite(str(tmp_path / "small.png"), img[:40])
    (tmp_path / "bad.png").write_bytes(b"not an image")
    ok = tmp_path / "ok.png"
    with pytest.raises(InputError, match="3 cameras"):
        load_background([ok, ok], rig)
    with pytest.raises(InputError, match="small.png.*64x40"):
        load_background([ok, tmp_path / "small.png", ok], rig)
    with pytest.raises(InputError, match="bad.png"):
        load_background([ok, ok, tmp_path / "bad.png"], rig)
    with pytest.raises(InputError, match="missing: no such background"):
        load_background([ok, ok, tmp_path / "missing"], rig)


def test_plates_go_with_views_and_the_studio_brings_its_own(tmp_path):
    with pytest.raises(ValueError, match="background"):
        EncoderSettings(background=["a.png", "b.png", "c.png"])  # no views
    with pytest.raises(ValueError, match="three"):
        EncoderSettings(views=["a", "b", "c"], background=["a.png"])
    s = EncoderSettings(frames=3, cache_dir=str(tmp_path))
    frames, _rig, *_kp, plates = prepare_source(s)
    assert plates is not None and plates.shape == frames.shape[1:]
    off = EncoderSettings(frames=3, cache_dir=str(tmp_path), use_background=False)
    assert prepare_source(off)[-1] is None


def test_median_plate_takes_odd_evenly_spaced_frames_in_bands():
    from encoder.capture import median_plate

    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (120, 30, 20)).astype(np.uint8)
    got = median_plate(frames, max_frames=10)  # 9 frames: no two middle values
    pick = frames[np.linspace(0, 119, 9).round().astype(int)]
    assert np.array_equal(got, np.median(pick, axis=0).astype(np.uint8))
    assert np.array_equal(median_plate(frames[:5]), np.median(frames[:5], axis=0).round())
    with pytest.raises(ValueError, match="frames"):
        median_plate(frames[0])


def test_plates_from_the_views_own_frames(rig, tmp_path):
    """`--background-median`: each view's plate is the median of its own frames."""
    import json

    from encoder.capture import median_plate

    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (7, 3, 48, 64)).astype(np.uint8)
    views = []
    for c, name in enumerate(rig.names):
        (tmp_path / name).mkdir()
        for i, f in enumerate(frames[:, c]):
            cv2.imwrite(str(tmp_path / name / f"{i:03d}.png"), f)
        views.append(str(tmp_path / name))
    rig.save(tmp_path / "rig.toml")
    kp = {"format": "bapcast-keypoints", "points": [
        {"x": 10.0 + 5 * i, "y": 20.0, "part": "torso"} for i in range(6)]}
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    s = EncoderSettings(views=views, rig=str(tmp_path / "rig.toml"),
                        keypoints=str(tmp_path / "kp.json"), background_median=True)
    got, *_rest, plates = prepare_source(s)
    assert np.array_equal(got, frames)
    for c in range(3):
        assert np.array_equal(plates[c], median_plate(frames[:, c]))
    with pytest.raises(ValueError, match="not both"):
        EncoderSettings(views=views, background=views, background_median=True)
    s.use_background = False
    assert prepare_source(s)[-1] is None
