"""Bad input to `bapcast track` and `bapcast encode`: a one-line error naming the problem, a
non-zero exit status, and no output file half-written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import pytest

from shared.cli import main


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    """Three views of three studio frames on disk, with their rig and key-point files."""
    out = tmp_path_factory.mktemp("views")
    assert main(["-q", "synth", str(out / "seq"), "--frames", "3"]) == 0
    return out / "seq"


def _copy(views: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(views, dst)
    return dst


def _track(seq: Path, tmp_path: Path, *extra: str, views=None) -> list[str]:
    v = views or [str(seq / n) for n in ("left", "centre", "right")]
    return ["-q", "track", "--out", str(tmp_path / "out" / "traj"), "--views", *v,
            "--rig", str(seq / "rig.toml"), "--keypoints", str(seq / "keypoints.json"), *extra]


def _fails(argv: list[str], capsys, pattern: str, tmp_path: Path) -> None:
    import re

    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert err, "no error message"
    assert len(err) == 1, err  # one line
    assert re.search(pattern, err[-1]), err[-1]
    written = list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else []
    assert written == [], f"half-written output: {written}"


def test_missing_video(views, tmp_path, capsys):
    argv = _track(views, tmp_path, views=[str(tmp_path / "nope.mp4"), str(views / "centre"),
                                          str(views / "right")])
    _fails(argv, capsys, r"nope\.mp4: no such video or image folder", tmp_path)


def test_unreadable_video(views, tmp_path, capsys):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    argv = _track(views, tmp_path, views=[str(junk), str(views / "centre"),
                                          str(views / "right")])
    _fails(argv, capsys, r"junk\.mp4: unreadable video", tmp_path)


def test_views_of_different_lengths(views, tmp_path, capsys):
    seq = _copy(views, tmp_path)
    (seq / "right" / "000002.png").unlink()
    _fails(_track(seq, tmp_path), capsys, r"views of different lengths", tmp_path)


def test_views_of_different_frame_sizes(views, tmp_path, capsys):
    seq = _copy(views, tmp_path)
    for f in (seq / "left").glob("*.png"):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), cv2.resize(img, (320, 240)))
    _fails(_track(seq, tmp_path), capsys, r"left: frames are 320x240 but rig camera 'left'",
           tmp_path)


def test_rig_that_does_not_match_the_videos(views, tmp_path, capsys):
    seq = _copy(views, tmp_path)
    rig = (seq / "rig.toml").read_text()
    (seq / "rig.toml").write_text(rig.replace("640,\n    480,", "1280,\n    720,", 1))
    _fails(_track(seq, tmp_path), capsys, r"frames are 640x480 but rig camera 'left' is 1280x720",
           tmp_path)


def test_keypoint_outside_the_image(views, tmp_path, capsys):
    seq = _copy(views, tmp_path)
    doc = json.loads((seq / "keypoints.json").read_text())
    doc["points"][3]["x"] = 900.0
    (seq / "keypoints.json").write_text(json.dumps(doc))
    _fails(_track(seq, tmp_path), capsys, r"keypoints\.json: point 3 .* lies outside the "
           r"640x480 image", tmp_path)


def test_invalid_config_value(views, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[encoder]\nquant = "high"\n')
    _fails(_track(views, tmp_path, "--config", str(cfg)), capsys,
           r"quant must be an integer, got 'high'", tmp_path)
    cfg.write_text("[encoder]\nquant = 99\n")
    _fails(["-q", "encode", "--config", str(cfg), "--max-frames", "1"], capsys,
           r"quant must be 0..31, got 99", tmp_path)
    _fails(["-q", "encode", "--smooth-lag", "-1", "--max-frames", "1"], capsys,
           r"smooth_lag must be 0..25, got -1", tmp_path)
    _fails(["-q", "encode", "--gait-prior", "-1", "--max-frames", "1"], capsys,
           r"gait_prior_s must be 0..2 \(0: off\), got -1.0", tmp_path)


def test_unknown_config_option(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[encoder]\nqant = 3\n")
    _fails(["-q", "encode", "--config", str(cfg), "--max-frames", "1"], capsys,
           r"unknown option\(s\) \['qant'\]", tmp_path)


def test_port_in_use(tmp_path, capsys):
    from shared.net import listen_socket

    sock = listen_socket("127.0.0.1", 0)
    try:
        port = sock.getsockname()[1]
        _fails(["-q", "decode", "--http", f"127.0.0.1:{port}", "--listen",
                "tcp/127.0.0.1:0"], capsys, rf"port {port} in use on 127\.0\.0\.1", tmp_path)
    finally:
        sock.close()


def test_background_plates_from_files(views, tmp_path, capsys):
    """`track --background` reads each view's plate (synth writes the studio's): the
    trajectories are those of the in-process tracker given the studio's plates; a missing or
    wrongly sized plate is a one-line error naming it."""
    import numpy as np

    from encoder.capture import load_views, read_keypoints
    from encoder.track import track_sequence
    from shared.rigfiles import load_rig

    plates = [str(views / "background" / f"{n}.png") for n in ("left", "centre", "right")]
    assert main(_track(views, tmp_path, "--no-fit", "--background", *plates)) == 0
    capsys.readouterr()
    got = np.load(tmp_path / "out" / "traj.npz")
    rig = load_rig(views / "rig.toml")
    frames, rig = load_views([views / n for n in ("left", "centre", "right")], rig)
    kp, parts, start = read_keypoints(views / "keypoints.json", rig.cameras[rig.centre].size)
    bg = np.stack([cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in plates])
    want = track_sequence(frames, rig, kp, parts, start_frames=start, background=bg, fit=False)
    np.testing.assert_array_equal(got["points"], want.points)
    shutil.rmtree(tmp_path / "out")
    argv = _track(views, tmp_path, "--background", plates[0], str(tmp_path / "none.png"),
                  plates[2])
    _fails(argv, capsys, r"none\.png: no such background image", tmp_path)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(plates[1], cv2.IMREAD_GRAYSCALE)[:100])
    argv = _track(views, tmp_path, "--background", plates[0], str(small), plates[2])
    _fails(argv, capsys, r"small\.png: the background is 640x100", tmp_path)


def test_a_rig_of_more_cameras_is_tracked_with_the_three_named(views, tmp_path, capsys):
    """A rig file of four cameras (the studio's three and one more): `track` asks for
    --cameras, and with them tracks as with the three-camera rig."""
    from dataclasses import replace

    import numpy as np

    from shared.camera import Rig
    from shared.rigfiles import load_rig

    rig = load_rig(views / "rig.toml")
    names = list(rig.names)
    four = Rig((replace(rig.cameras[0], name="spare"), *rig.cameras), centre=2)
    seq = _copy(views, tmp_path)
    four.save(seq / "rig.toml")
    _fails(_track(seq, tmp_path, "--no-fit"), capsys,
           r"3 views given but the rig has 4 cameras; choose 3 of them with --cameras "
           r"\(spare, " + ", ".join(names) + r"\)", tmp_path)
    assert main(_track(seq, tmp_path, "--no-fit", "--cameras", *names)) == 0
    got = np.load(tmp_path / "out" / "traj.npz")["points"]
    shutil.rmtree(tmp_path / "out")
    assert main(_track(views, tmp_path, "--no-fit")) == 0
    want = np.load(tmp_path / "out" / "traj.npz")["points"]
    capsys.readouterr()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)  # the rig file's floats: 1e-14
    shutil.rmtree(tmp_path / "out")
    _fails(_track(seq, tmp_path, "--no-fit", "--cameras", names[0], "nope", names[2]), capsys,
           r"no camera 'nope' in the rig", tmp_path)
