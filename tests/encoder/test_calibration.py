"""Zhang intrinsics and the rig bundle adjustment against known answers.

Exact board projections (plus seeded noise) of a known rig test the solver alone; rendered
boards (tests/encoder/test_boards.py has the detection side) and the real OpenCV images test
the whole chain.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from encoder.calibration.boards import Detection, make_board
from encoder.calibration.evaluate import rig_errors
from encoder.calibration.report import format_report, report_dict, write_report
from encoder.calibration.solve import (
    CalibrationSettings,
    Observations,
    calibrate_intrinsics,
    calibrate_rig,
)
from encoder.calibration.sources import detect_board, open_source, synchronise
from encoder.studio import StudioConfig, make_rig
from shared.camera import Camera, Rig
from shared.errors import ConfigError, InputError

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "calib" / "left01.jpg").exists(),
                                reason="../shared/data/calib (OpenCV's images) is not present")


def _true_rig(dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Rig:
    rig = make_rig(StudioConfig())
    return Rig(tuple(Camera(c.name, c.K, np.array(dist), c.R, c.t, c.size) for c in rig.cameras),
               rig.centre)


def _observe(rig: Rig, board, n_poses: int, *, noise: float, seed: int,
             seen_by=None) -> Observations:
    """Exact projections of random board poses that every camera in ``seen_by(f)`` sees."""
    rng = np.random.default_rng(seed)
    dets = [{} for _ in rig.cameras]
    X0 = board.object_points
    centre = X0.mean(axis=0)
    for f in range(n_poses):
        cams = range(len(rig)) if seen_by is None else seen_by(f)
        for _ in range(1000):
            pos = np.array([rng.uniform(-0.7, 0.7), rng.uniform(0.4, 1.5), rng.uniform(1.2, 2.6)])
            R = Rotation.from_euler("xyz", [rng.uniform(-50, 50), rng.uniform(-50, 50),
                                            rng.uniform(-30, 30)], degrees=True).as_matrix()
            X = (X0 - centre) @ R.T + pos
            uv = [rig.cameras[c].project(X) for c in cams]
            if all(np.all((p > 4) & (p < np.array(rig.cameras[c].size) - 4))
                   for c, p in zip(cams, uv)):
                break
        for c, p in zip(cams, uv):
            dets[c][f"{f:03d}"] = Detection(np.arange(len(X)), p + rng.normal(0, noise, p.shape))
    return Observations(list(rig.names), [c.size for c in rig.cameras], dets,
                        [n_poses] * len(rig))


@pytest.fixture(scope="module")
def board():
    return make_board("charuco", 10, 7, 0.08)


@pytest.mark.parametrize("dist", [(0, 0, 0, 0, 0), (-0.25, 0.08, 0, 0, 0)])
def test_rig_recovered_from_exact_projections(board, dist):
    truth = _true_rig(dist)
    obs = _observe(truth, board, 30, noise=0.02, seed=3)
    cal = calibrate_rig(board, obs)
    assert cal.ba_cost[1] < 0.035  # noise 0.02 px per coordinate is 0.028 px per corner
    for e in rig_errors(cal.rig, truth):
        assert e["focal_pct"] < 0.1, e
        assert e["principal_point_px"] < 0.5, e
        assert e["centre_mm"] < 2.0, e
        assert e["rotation_deg"] < 0.05, e
    assert np.allclose([c.dist[0] for c in cal.rig.cameras], dist[0], atol=0.01)
    assert cal.rig.names == truth.names and cal.rig.centre == 1
    assert np.allclose(cal.rig.cameras[1].centre, 0, atol=1e-9)  # world = centre camera
    assert not [w for w in cal.warnings if "RMS" in w]


def test_outlier_view_is_dropped_with_reason(board):
    truth = _true_rig()
    obs = _observe(truth, board, 14, noise=0.05, seed=4)
    bad = dict(obs.detections[0])
    d = bad["005"]
    bad["005"] = Detection(d.ids, d.corners + np.random.default_rng(1).normal(0, 3, d.corners.shape))
    r = calibrate_intrinsics(board, bad, obs.sizes[0], name="left")
    assert list(r.dropped) == ["005"]
    assert "outlier" in r.dropped["005"]
    assert r.rms < 0.1
    kept = calibrate_intrinsics(board, bad, obs.sizes[0], name="left",
                                settings=CalibrationSettings(reject_outliers=False))
    assert kept.rms > 0.5 and not kept.dropped


def test_robust_loss_survives_a_mislabelled_corner(board):
    truth = _true_rig()
    obs = _observe(truth, board, 20, noise=0.03, seed=5)
    d = obs.detections[2]["007"]
    corners = d.corners.copy()
    corners[[3, 4]] = corners[[4, 3]]  # two corners swapped: a few-pixel blunder
    obs.detections[2]["007"] = Detection(d.ids, corners)
    cal = calibrate_rig(board, obs, settings=CalibrationSettings(reject_outliers=False))
    for e in rig_errors(cal.rig, truth):
        assert e["centre_mm"] < 2.0 and e["rotation_deg"] < 0.05, e


def test_origin_board_puts_the_first_board_pose_at_the_origin(board):
    truth = _true_rig()
    obs = _observe(truth, board, 16, noise=0.02, seed=6)
    cal = calibrate_rig(board, obs, settings=CalibrationSettings(origin="board"))
    first = min(cal.board_poses)
    assert np.allclose(cal.board_poses[first], np.eye(4), atol=1e-9)
    # Same relative geometry as with the camera origin.
    for e in rig_errors(cal.rig, truth):
        assert e["centre_mm"] < 2.0, e


def test_report_lists_graph_dropped_views_and_warnings(board, tmp_path):
    truth = _true_rig()
    # Camera "right" only shares 3 views with the others: a weak tie, and few views.
    obs = _observe(truth, board, 12, noise=0.03, seed=7,
                   seen_by=lambda f: (0, 1, 2) if f < 3 else (0, 1))
    cal = calibrate_rig(board, obs)
    rep = report_dict(cal)
    graph = {tuple(g["cameras"]): g["shared_views"] for g in rep["graph"]}
    assert graph == {("left", "centre"): 12, ("left", "right"): 3, ("centre", "right"): 3}
    assert any("share only 3" in w for w in rep["warnings"])
    assert any("'right': only 3 usable" in w for w in rep["warnings"])
    assert set(rep["cameras"][0]["per_image_rms_px"]) == {f"{f:03d}" for f in range(12)}
    text = format_report(cal)
    assert "left -- right: 3" in text and "warning:" in text
    path = write_report(cal, tmp_path / "r.json")
    assert json.loads(path.read_text())["format"] == "bapcast-calibration-report"


def test_unconnected_camera_is_an_error_with_a_remedy(board):
    truth = _true_rig()
    obs = _observe(truth, board, 10, noise=0.03, seed=8,
                   seen_by=lambda f: (0, 1) if f < 5 else (2,))
    with pytest.raises(InputError, match=r"'right' share no board view.*at the same time"):
        calibrate_rig(board, obs)


def test_board_never_found_and_too_few_views(board):
    truth = _true_rig()
    obs = _observe(truth, board, 6, noise=0.03, seed=9)
    obs.detections[1] = {}
    with pytest.raises(InputError, match="'centre': the board was never found"):
        calibrate_rig(board, obs)
    two = dict(list(_observe(truth, board, 2, noise=0.03, seed=9).detections[0].items()))
    with pytest.raises(InputError, match="found in 2 image"):
        calibrate_intrinsics(board, two, (640, 480), name="left")


def test_symmetric_chessboard_refused_for_a_rig():
    sym = make_board("chessboard", 7, 5, 0.05)  # 8 x 6 squares: 180-degree symmetric
    assert sym.symmetric
    obs = Observations(["a", "b"], [(640, 480)] * 2, [{}, {}], [0, 0])
    with pytest.raises(ConfigError, match="symmetric"):
        calibrate_rig(sym, obs)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="loss"):
        CalibrationSettings(loss="l3")
    with pytest.raises(ValueError, match="origin"):
        CalibrationSettings(origin="floor")


# ---------------------------------------------------------------------------------------------
# Sources


def _write_images(folder: Path, names: list[str], img: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(folder / n), img)


def test_sources_are_synchronised_by_frame_number(tmp_path):
    img = np.zeros((8, 8), np.uint8)
    _write_images(tmp_path / "a", ["cam1_0001.png", "cam1_0002.png", "cam1_0004.png"], img)
    _write_images(tmp_path / "b", ["x2.png", "x4.png"], img)
    srcs = [open_source(tmp_path / "a"), open_source(tmp_path / "b")]
    synchronise(srcs)
    assert srcs[0].labels == ["1", "2", "4"] and srcs[1].labels == ["2", "4"]
    assert srcs[1].items["4"].endswith("x4.png")


def test_sources_fall_back_to_sorted_position(tmp_path):
    img = np.zeros((8, 8), np.uint8)
    _write_images(tmp_path / "a", ["p.png", "q.png"], img)
    _write_images(tmp_path / "b", ["r.png", "s.png"], img)
    srcs = [open_source(tmp_path / "a"), open_source(tmp_path / "b")]
    synchronise(srcs)
    assert srcs[0].labels == srcs[1].labels == ["0", "1"]


def test_missing_and_empty_sources(tmp_path, board):
    with pytest.raises(InputError, match="no such folder or video"):
        open_source(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no images"):
        open_source(tmp_path / "empty")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="neither an image folder nor a video"):
        open_source(tmp_path / "notes.txt")
    _write_images(tmp_path / "a", ["1.png", "2.png"], np.zeros((8, 8), np.uint8))
    _write_images(tmp_path / "a", ["3.png"], np.zeros((9, 8), np.uint8))
    with pytest.raises(InputError, match="3.png: image is 8x9"):
        detect_board(board, [str(tmp_path / "a")], ["a"])
    with pytest.raises(InputError, match="names must differ"):
        detect_board(board, [str(tmp_path / "a")] * 2, ["a", "a"])


# ---------------------------------------------------------------------------------------------
# Real images


@needs_data
def test_opencv_left_images_match_the_published_calibration():
    board = make_board("chessboard", 9, 6, 1.0)
    obs = detect_board(board, [str(DATA / "calib" / "left*.jpg")], ["left"])
    assert len(obs.detections[0]) == 13
    r = calibrate_intrinsics(board, obs.detections[0], obs.sizes[0],
                             settings=CalibrationSettings(reject_outliers=False))
    assert r.rms == pytest.approx(0.196334638034, rel=0.02)
    K = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
    assert np.abs(r.K - K).max() < 0.5
    # The default outlier rule keeps every one of these good views.
    assert not calibrate_intrinsics(board, obs.detections[0], obs.sizes[0]).dropped


@needs_data
def test_opencv_stereo_pair_calibrates_as_a_rig():
    board = make_board("chessboard", 9, 6, 0.025)
    obs = detect_board(board, [str(DATA / "calib" / "left*.jpg"),
                               str(DATA / "calib" / "right*.jpg")], ["left", "right"])
    cal = calibrate_rig(board, obs, settings=CalibrationSettings(reference="left"))
    assert cal.graph[("left", "right")] == 13
    assert cal.ba_cost[1] < 0.3
    base = np.linalg.norm(cal.rig.cameras[1].centre - cal.rig.cameras[0].centre)
    # OpenCV's stereo_calib sample on the same pairs: |T| = 3.336 squares.
    assert base / 0.025 == pytest.approx(3.336, rel=0.01)
