"""Rig files of other tools: round trips, known answers from real files, one-line errors."""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.camera import Rig, look_at
from shared.errors import InputError
from shared.rigfiles import detect_format, load_rig, read_cameras, save_rig

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
QCA = DATA / "multiview" / "pose2sim_Demo_SinglePerson" / "calibration" / "Calib.qca.txt"
needs_data = pytest.mark.skipif(not DATA.is_dir(),
                                reason=f"real calibration files not found at {DATA}")


def _rig() -> Rig:
    cams = []
    for i, (name, x) in enumerate((("left", -0.6), ("centre", 0.05), ("right", 0.7))):
        K = np.array([[760.0 + 10 * i, 0.0, 319.5 + i], [0.0, 758.0 + 10 * i, 239.5 - i],
                      [0.0, 0.0, 1.0]])
        dist = np.array([-0.21 + 0.01 * i, 0.05, 0.001 * (i + 1), -0.0007, 0.002 * i])
        cams.append(look_at(name, (x, 1.1 + 0.1 * i, 3.5 + 0.2 * i), (0.0, 0.9, 0.0), K=K,
                            size=(640 + 2 * i, 480), dist=dist))
    return Rig(tuple(cams), centre=1, metadata={"adjusted": True, "error": 0.42})


def _assert_same_cameras(a, b, atol=1e-9):
    assert [c.name for c in a] == [c.name for c in b]
    for ca, cb in zip(a, b):
        assert ca.size == cb.size
        for attr in ("K", "dist", "R", "t"):
            assert_allclose(getattr(cb, attr), getattr(ca, attr), atol=atol, rtol=0,
                            err_msg=f"{ca.name}.{attr}")


def _fmt(a) -> str:
    """A TOML array of floats written with full precision."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return "[" + ", ".join(repr(float(v)) for v in a) + "]"
    return "[" + ", ".join(_fmt(row) for row in a) + "]"


def _anipose_text(rig: Rig, *, scale: float = 1.0, matrix_rotation: bool = False,
                  dist_terms: int = 5) -> str:
    """An Anipose calibration.toml written by hand (translations divided by ``scale``)."""
    out = []
    for i, c in enumerate(rig.cameras):
        rot = c.R if matrix_rotation else cv2.Rodrigues(c.R)[0].ravel()
        out += [f"[cam_{i}]", f'name = "{c.name}"', f"size = [{c.size[0]}, {c.size[1]}]",
                f"matrix = {_fmt(c.K)}", f"distortions = {_fmt(c.dist[:dist_terms])}",
                f"rotation = {_fmt(rot)}", f"translation = {_fmt(c.t / scale)}", ""]
    out += ["[metadata]", "adjusted = false", "error = 0.5", ""]
    return "\n".join(out)


def _raises_one_line(path: Path, field: str, fn, *args, **kwargs) -> str:
    with pytest.raises(InputError) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message, message
    assert str(path) in message, message
    assert field in message, message
    return message


# --------------------------------------------------------------------------------------------
# Round trips


def test_bapcast_round_trip(tmp_path):
    rig = _rig()
    save_rig(rig, tmp_path / "rig.toml")
    assert detect_format(tmp_path / "rig.toml") == "bapcast"
    back = load_rig(tmp_path / "rig.toml")
    _assert_same_cameras(rig.cameras, back.cameras)
    assert back.centre == 1 and back.metadata == rig.metadata
    _assert_same_cameras(rig.cameras, read_cameras(tmp_path / "rig.toml", fmt="bapcast"))
    assert load_rig(tmp_path / "rig.toml", centre="right").centre == 2


@pytest.mark.parametrize("units, factor", [("m", 1.0), ("mm", 1000.0), ("cm", 100.0)])
def test_anipose_round_trip(tmp_path, units, factor):
    rig = _rig()
    path = tmp_path / "calibration.toml"
    save_rig(rig, path, fmt="anipose", units=units)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.toml"]  # no temporary left
    doc = tomllib.loads(path.read_text())
    assert sorted(doc) == ["cam_0", "cam_1", "cam_2", "metadata"]
    assert_allclose(doc["cam_2"]["translation"], rig.cameras[2].t * factor, rtol=1e-12)
    assert doc["metadata"] == {"adjusted": True, "error": 0.42, "units": units}
    assert detect_format(path) == "anipose"
    back = load_rig(path)
    _assert_same_cameras(rig.cameras, back.cameras)
    assert back.metadata["adjusted"] is True and back.metadata["source_units"] == units
    _assert_same_cameras(rig.cameras, read_cameras(path, units=units))


def test_anipose_by_hand_with_rotation_matrices_and_four_term_distortion(tmp_path):
    rig = _rig()
    rig = Rig(tuple(look_at(c.name, c.centre, (0.0, 0.9, 0.0), K=c.K, size=c.size,
                            dist=np.append(c.dist[:4], 0.0)) for c in rig.cameras), centre=1)
    path = tmp_path / "calibration.toml"
    path.write_text(_anipose_text(rig, matrix_rotation=True, dist_terms=4))
    back = load_rig(path, units="m")
    _assert_same_cameras(rig.cameras, back.cameras)
    assert back.centre == 1 and back.metadata["error"] == 0.5


def test_anipose_units_auto_guesses_millimetres(tmp_path, caplog):
    rig = _rig()
    path = tmp_path / "calibration.toml"
    path.write_text(_anipose_text(rig, scale=0.001))  # no units in [metadata]
    with caplog.at_level(logging.WARNING, logger="shared.rigfiles"):
        back = read_cameras(path)
    _assert_same_cameras(rig.cameras, back)
    assert any("millimetres" in r.getMessage() and str(path) in r.getMessage()
               for r in caplog.records)
    assert_allclose(back[2].centre, rig.cameras[2].centre, atol=1e-9)  # metres again
    # Forced units win over the guess; metres stay metres without a warning.
    assert_allclose(read_cameras(path, units="m")[2].t, rig.cameras[2].t * 1000, rtol=1e-12)
    path.write_text(_anipose_text(rig))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="shared.rigfiles"):
        _assert_same_cameras(rig.cameras, read_cameras(path))
    assert not caplog.records


def test_anipose_tables_in_numeric_order(tmp_path):
    rig = _rig()
    text = _anipose_text(rig).replace("[cam_0]", "[cam_10]").replace("[cam_1]", "[cam_9]")
    (tmp_path / "c.toml").write_text(text)
    assert [c.name for c in read_cameras(tmp_path / "c.toml")] == ["right", "centre", "left"]


# --------------------------------------------------------------------------------------------
# OpenCV FileStorage


@needs_data
def test_opencv_single_camera_intrinsics_file():
    (cam,) = read_cameras(DATA / "calib" / "left_intrinsics.yml")
    assert cam.size == (640, 480)
    assert_allclose(cam.K, [[535.91573, 0, 342.28315], [0, 535.91573, 235.57083], [0, 0, 1]],
                    atol=1e-5)
    assert_allclose(cam.dist, [-0.266373, -0.0385889, 0.00178319, -0.000281221, 0.238392],
                    atol=1e-6)
    assert_allclose(cam.R, np.eye(3))
    assert_allclose(cam.t, 0)


@needs_data
def test_opencv_stereo_intrinsics_file(caplog):
    with caplog.at_level(logging.WARNING, logger="shared.rigfiles"):
        cams = read_cameras(DATA / "calib" / "intrinsics.yml")
    assert [c.name for c in cams] == ["cam1", "cam2"]
    assert_allclose(cams[0].K[[0, 0, 1], [0, 2, 2]], [534.803, 335.686, 240.662], atol=1e-3)
    assert_allclose(cams[1].K[[0, 1], [2, 2]], [334.557, 242.053], atol=1e-3)
    assert_allclose(cams[0].dist, [0.295894, -1.035466, 0, 0, 0], atol=1e-6)
    assert cams[0].size == (672, 482)  # estimated from the principal point, with a warning
    assert any("estimating" in r.getMessage() for r in caplog.records)
    rig = load_rig(DATA / "calib" / "intrinsics.yml", size=(640, 480))
    assert [c.size for c in rig.cameras] == [(640, 480), (640, 480)]
    assert_allclose(rig.cameras[1].R, np.eye(3))
    assert_allclose(rig.cameras[1].t, 0)


def test_opencv_xml_written_by_filestorage(tmp_path):
    K = np.array([[812.5, 0.0, 401.25], [0.0, 811.0, 299.5], [0.0, 0.0, 1.0]])
    dist = np.array([[-0.12, 0.03, 0.0005, -0.0002]])  # 1x4: padded with k3 = 0
    path = tmp_path / "cam_a.xml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 800)
    fs.write("image_height", 600)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.release()
    assert detect_format(path) == "opencv"
    (cam,) = read_cameras(path)
    assert cam.name == "cam_a" and cam.size == (800, 600)
    assert_allclose(cam.K, K, atol=1e-12)
    assert_allclose(cam.dist, [-0.12, 0.03, 0.0005, -0.0002, 0.0], atol=1e-12)


def test_opencv_stereo_with_extrinsics_in_millimetres(tmp_path):
    R = cv2.Rodrigues(np.array([0.02, -0.3, 0.01]))[0]
    T = np.array([-120.0, 2.0, 15.0])  # mm: guessed from |T| > 20
    path = tmp_path / "stereo.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for i in (1, 2):
        fs.write(f"M{i}", np.array([[700.0 + i, 0, 320], [0, 700.0 + i, 240], [0, 0, 1]]))
        fs.write(f"D{i}", np.zeros((1, 5)))
    fs.write("R", R)
    fs.write("T", T.reshape(3, 1))
    fs.write("image_size", np.array([[640, 480]]))
    fs.release()
    rig = load_rig(path)
    assert [c.size for c in rig.cameras] == [(640, 480), (640, 480)]
    assert_allclose(rig.cameras[1].R, R, atol=1e-12)
    assert_allclose(rig.cameras[1].t, T / 1000, atol=1e-12)
    assert rig.metadata["source_units"] == "mm"
    assert_allclose(np.linalg.norm(rig.cameras[1].centre), np.linalg.norm(T) / 1000)


# --------------------------------------------------------------------------------------------
# Qualisys


def _closest_point_to_axes(cams) -> np.ndarray:
    """Least-squares point nearest to every camera's optical axis."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cams:
        P = np.eye(3) - np.outer(c.R[2], c.R[2])
        A += P
        b += P @ c.centre
    return np.linalg.solve(A, b)


@needs_data
def test_qualisys_demo_calibration():
    assert detect_format(QCA) == "qualisys"
    rig = load_rig(QCA)
    cams = rig.cameras
    assert [c.name for c in cams] == ["cam01", "cam02", "cam03", "cam04"]
    for c in cams:
        assert c.size == (1088, 1920)
        assert 1670 < c.K[0, 0] < 1685 and 1670 < c.K[1, 1] < 1685
        assert 0 < c.K[0, 2] < c.size[0] and 0 < c.K[1, 2] < c.size[1]
        assert_allclose(c.K[:2, 2], np.array(c.size) / 2, atol=60)  # near the image centre
        assert 1.0 < c.centre[2] < 3.0  # heights (Z up), metres
        assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-9)
    assert_allclose(cams[0].centre, [1.4602324, -1.9091590, 1.8965059], atol=1e-6)
    assert_allclose(cams[0].dist, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])
    gaps = [np.linalg.norm(a.centre - b.centre) for i, a in enumerate(cams) for b in cams[i + 1:]]
    assert 2.0 < min(gaps) and max(gaps) < 10.0
    # The optical axes meet in front of every camera: wrong axis conventions (no half turn, a
    # transposed rotation, x y z read as t) put this point behind the cameras or metres away.
    p = _closest_point_to_axes(cams)
    for c in cams:
        depth = c.to_camera(p)[2]
        off_axis = np.linalg.norm(np.cross(p - c.centre, c.R[2]))
        assert depth > 1.0 and off_axis < 0.5, (c.name, depth, off_axis)
    assert 0.0 < p[2] < 2.0
    # Projected, the meeting point is near each image centre; and up in the world is up in the
    # (portrait) images.
    for c in cams:
        u, v = c.project(p)
        assert abs(u - c.size[0] / 2) < 300 and abs(v - c.size[1] / 2) < 500
        assert c.project(p + [0, 0, 0.5])[1] < v


def _board_rms(cam, corners, dist) -> float:
    """RMS (pixels) of the best homography from the board plane to undistorted corners."""
    sq = n = 0.0
    for c, obj in corners:
        und = cv2.undistortPoints(c, cam.K, dist, P=cam.K).reshape(-1, 2)
        H, _ = cv2.findHomography(obj, und, 0)
        fit = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
        sq += float(np.sum((fit - und) ** 2))
        n += len(obj)
    return float(np.sqrt(sq / n))


@needs_data
def test_qualisys_distortion_straightens_the_checkerboards():
    """The file's coefficients are in OpenCV units: scaled down (Pose2Sim divides them by 64)
    they barely differ from none, and then a larger multiple would fit the boards better."""
    folder = QCA.parent / "intrinsics"
    for cam in read_cameras(QCA):
        corners = []
        for image in sorted((folder / f"int_{cam.name}_img").glob("*.jpg")):
            grey = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
            found, c = cv2.findChessboardCorners(grey, (4, 7))
            if found:
                c = cv2.cornerSubPix(grey, c, (5, 5), (-1, -1),
                                     (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3))
                obj = np.array([[i, j] for j in range(7) for i in range(4)], dtype=float)
                corners.append((c, obj))
        assert len(corners) >= 4, cam.name
        rms = {s: _board_rms(cam, corners, s * cam.dist) for s in (0.0, 1.0, 3.0)}
        assert rms[1.0] < rms[0.0] - 0.01 and rms[1.0] < rms[3.0], (cam.name, rms)


# --------------------------------------------------------------------------------------------
# Bad input: one line naming the file and the field


def test_missing_file(tmp_path):
    _raises_one_line(tmp_path / "nope.toml", "not found", read_cameras, tmp_path / "nope.toml")


def test_corrupted_toml(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_text(_anipose_text(_rig())[:200] + "\nmatrix = [[1, 2\n")
    _raises_one_line(path, "TOML", read_cameras, path)


def test_missing_field(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_text(_anipose_text(_rig()).replace("translation = ", "translatio = ", 2))
    message = _raises_one_line(path, "'translation'", load_rig, path)
    assert "[cam_0]" in message


def test_wrong_matrix_shape(tmp_path):
    rig = _rig()
    path = tmp_path / "calib.toml"
    text = _anipose_text(rig)
    path.write_text(text.replace(f"matrix = {_fmt(rig.cameras[1].K)}",
                                 f"matrix = {_fmt(rig.cameras[1].K[:2])}"))
    message = _raises_one_line(path, "'matrix'", load_rig, path)
    assert message == f"{path}: [cam_1] field 'matrix' must be 3x3, got 2x3"


def test_non_rotation_matrix(tmp_path):
    rig = _rig()
    path = tmp_path / "calibration.toml"
    text = _anipose_text(rig, matrix_rotation=True)
    bad = rig.cameras[2].R * [[1.0], [1.0], [1.1]]  # one axis stretched
    path.write_text(text.replace(f"rotation = {_fmt(rig.cameras[2].R)}", f"rotation = {_fmt(bad)}"))
    message = _raises_one_line(path, "'rotation'", load_rig, path)
    assert "[cam_2]" in message and "not a rotation" in message
    reflection = rig.cameras[2].R * [[1.0], [1.0], [-1.0]]  # orthonormal, det -1
    path.write_text(text.replace(f"rotation = {_fmt(rig.cameras[2].R)}",
                                 f"rotation = {_fmt(reflection)}"))
    _raises_one_line(path, "'rotation'", load_rig, path)


def test_one_camera_file_is_no_rig(tmp_path):
    rig = _rig()
    path = tmp_path / "one.toml"
    path.write_text(_anipose_text(Rig(rig.cameras[:2])).split("[cam_1]")[0])
    assert len(read_cameras(path)) == 1
    message = _raises_one_line(path, "two cameras", load_rig, path)
    assert "has 1" in message


def test_unknown_extension(tmp_path):
    path = tmp_path / "rig.json"
    path.write_text("{}")
    _raises_one_line(path, "'.json'", read_cameras, path)


def test_rational_model_distortion(tmp_path):
    path = tmp_path / "rational.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.2, 0.1, 0, 0, 0.01, 0.3, 0.02, 0.001]]))
    fs.release()
    message = _raises_one_line(path, "'distortion_coefficients'", read_cameras, path)
    assert "(k1, k2, p1, p2, k3)" in message and "8 terms" in message


def test_non_finite_and_duplicate_names(tmp_path):
    rig = _rig()
    path = tmp_path / "calibration.toml"
    text = _anipose_text(rig)
    path.write_text(text.replace(f"translation = {_fmt(rig.cameras[0].t)}",
                                 "translation = [nan, 0.0, 1.0]"))
    _raises_one_line(path, "'translation'", read_cameras, path)
    path.write_text(text.replace('name = "right"', 'name = "left"'))
    message = _raises_one_line(path, "'left'", read_cameras, path)
    assert "duplicate" in message and "[cam_0]" in message and "[cam_2]" in message


@needs_data
def test_files_without_cameras(tmp_path):
    for name in ("stereo_calib.xml", "calibration.yml"):  # image lists, not calibrations
        _raises_one_line(DATA / "calib" / name, "camera_matrix", read_cameras,
                         DATA / "calib" / name)
    path = tmp_path / "calibration.toml"
    path.write_text("[metadata]\nadjusted = false\n")
    _raises_one_line(path, "[cam_N]", read_cameras, path)


def test_bad_yaml_and_xml(tmp_path):
    path = tmp_path / "broken.yml"
    path.write_text("%YAML:1.0\ncamera_matrix: [1, 2\n")
    _raises_one_line(path, "FileStorage", read_cameras, path)
    path = tmp_path / "broken.qca.txt"
    path.write_text("<calibration><cameras><camera serial='a'>")
    _raises_one_line(path, "XML", read_cameras, path)


@needs_data
def test_qualisys_missing_attribute(tmp_path):
    path = tmp_path / "Calib.qca.txt"
    path.write_text(QCA.read_text().replace('focalLengthU="107118.695313"', ""))
    message = _raises_one_line(path, "'focalLengthU'", read_cameras, path)
    assert "camera 'cam02'" in message and "<intrinsic>" in message
