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
    with pytest.raises(ValueError, match="cameras must name the three views' cameras"):
        EncoderSettings(cameras=["a", "b", "c"])  # no views
    with pytest.raises(ValueError, match="cameras must name"):
        EncoderSettings(views=["a", "b", "c"], cameras=["a", "b"])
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


def test_a_rig_of_more_cameras_gives_the_views_theirs_by_name(rig):
    from dataclasses import replace

    four = replace(rig, cameras=(*rig.cameras, replace(rig.cameras[0], name="extra")))
    names = [c.name for c in rig.cameras]
    got = four.select(["extra", names[2], names[0]])
    assert [c.name for c in got.cameras] == ["extra", names[2], names[0]]
    assert got.centre == 1 and got.cameras[1] is rig.cameras[2]
    with pytest.raises(InputError, match=r"no camera 'cam9' in the rig \(its cameras: .*extra"):
        four.select(["cam9", names[1], names[2]])
    with pytest.raises(InputError, match="twice"):
        four.select([names[0], names[0], names[1]])


def _calibrated(size=(400, 200)):
    from shared.camera import look_at

    K = np.array([[300.0, 0, size[0] / 2 - 0.5], [0, 300.0, size[1] / 2 - 0.5], [0, 0, 1]])
    return look_at("cam", [0.0, 1.0, 4.0], [0.0, 1.0, 0.0], K=K, size=size)


def _letterbox(image: np.ndarray, width: int) -> np.ndarray:
    """``image`` scaled to ``width`` and padded with black bands top and bottom to its height."""
    h, w = image.shape
    small = cv2.resize(image, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
    out = np.zeros((h, width), np.uint8)
    top = (h - small.shape[0]) // 2
    out[top:top + small.shape[0]] = small
    return out


def test_a_letterboxed_video_gets_its_camera_fitted():
    """Qualisys's way: the calibrated 400x200 image scaled to 392 px wide (s = 0.98) with
    2-px black bands top and bottom; a world point the calibration puts at (x, y) is then at
    (s (x + 0.5) - 0.5, s (y + 0.5) - 0.5 + 2). A frame without black bands is no letterbox."""
    from encoder.capture import letterboxed_camera

    cam = _calibrated()
    rng = np.random.default_rng(2)
    picture = rng.integers(40, 220, (200, 400)).astype(np.uint8)
    fitted = letterboxed_camera(cam, _letterbox(picture, 392))
    assert fitted is not None and fitted.size == (392, 200)
    X = np.array([[0.3, 1.2, 0.4], [-0.5, 0.9, -0.6]])
    s = 392 / 400
    assert_px = (cam.project(X) + 0.5) * s - 0.5 + [0.0, 2.0]
    np.testing.assert_allclose(fitted.project(X), assert_px, atol=1e-9)
    assert letterboxed_camera(cam, picture[:, :392]) is None  # cropped, not letterboxed
    assert letterboxed_camera(cam, picture) is None  # the calibrated size itself


def test_views_of_other_sizes_are_fitted_and_padded(tmp_path):
    """The centre view letterboxed (392x200) against a 400x200 calibration: its camera is
    fitted and its frames padded with black to the others' 400 px; a view of any other size
    is a one-line error naming it; a rig of more cameras than views says to choose."""
    from dataclasses import replace

    from encoder.capture import letterboxed_camera, load_views
    from shared.camera import Rig

    cam = _calibrated()
    rig = Rig((replace(cam, name="a"), replace(cam, name="b"), replace(cam, name="c")))
    rng = np.random.default_rng(4)
    pictures = rng.integers(40, 220, (3, 2, 200, 400)).astype(np.uint8)  # view, frame
    paths = []
    for v, name in enumerate("abc"):
        d = tmp_path / name
        d.mkdir()
        for t in range(2):
            img = _letterbox(pictures[v, t], 392) if name == "b" else pictures[v, t]
            cv2.imwrite(str(d / f"{t}.png"), img)
        paths.append(d)
    frames, got = load_views(paths, rig)
    assert frames.shape == (2, 3, 200, 400)
    assert np.array_equal(frames[:, 0], pictures[0]) and not frames[:, 1, :, 392:].any()
    assert all(c.size == (400, 200) for c in got.cameras)  # the padded frames'
    np.testing.assert_array_equal(got.cameras[0].K, cam.K)
    np.testing.assert_allclose(got.cameras[1].K, letterboxed_camera(cam, frames[0, 1, :, :392]).K)
    np.testing.assert_allclose(got.cameras[1].K[0, 0], 300.0 * 392 / 400)
    cv2.imwrite(str(paths[2] / "0.png"), pictures[2, 0, :, :380])
    cv2.imwrite(str(paths[2] / "1.png"), pictures[2, 1, :, :380])
    with pytest.raises(InputError, match=r"c: frames are 380x200 but rig camera 'c' is 400x200"):
        load_views(paths, rig)
    four = Rig((*rig.cameras, replace(cam, name="d")))
    with pytest.raises(InputError, match=r"rig has 4 cameras; choose 3 of them with --cameras "
                                         r"\(a, b, c, d\)"):
        load_views(paths, four)
