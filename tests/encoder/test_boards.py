"""Calibration boards (detection, ids, images) and the synthetic board studio (truth)."""

from __future__ import annotations

import pickle
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from encoder.calibration.board_studio import (
    BoardRenderer,
    BoardStudioConfig,
    board_truth,
    render_board_sequence,
    sample_board_poses,
    save_board_sequence,
)
from encoder.calibration.boards import Board, Detection, make_board
from shared.camera import Rig, look_at

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
K = np.array([[760.0, 0, 319.5], [0, 760.0, 239.5], [0, 0, 1]])
DISTORTION = (-0.25, 0.08, 0.0, 0.0, 0.0)

# Board frame facing cameras on the +z side: x along world x, y down, z away from the viewers.
FACING = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])


def _pose(board: Board, centre, R=FACING) -> np.ndarray:
    """Board-to-world transform putting the board's printed centre at ``centre``."""
    x0, y0, x1, y1 = board.image_extent()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre, float) - R @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0])
    return T


def _truth(cam, board: Board, pose: np.ndarray) -> np.ndarray:
    return cam.project(board.object_points @ pose[:3, :3].T + pose[:3, 3])


# -- the OpenCV recipe -----------------------------------------------------------------------

def test_opencv_calibration_recipe_on_13_real_images():
    files = sorted((DATA / "calib").glob("left*.jpg"))
    if len(files) != 13:
        pytest.skip(f"the 13 OpenCV sample images left*.jpg are not in {DATA / 'calib'}")
    board = make_board("chessboard", 9, 6, 1.0)
    obj, img = [], []
    for f in files:
        det = board.detect(cv2.imread(str(f)))  # colour in: converted to grey
        assert det is not None, f.name
        assert len(det) == 54
        obj.append(board.object_points[det.ids].astype(np.float32))
        img.append(det.corners.astype(np.float32))
    rms, Kc, _, _, _ = cv2.calibrateCamera(obj, img, (640, 480), None, None, flags=0)
    assert rms == pytest.approx(0.1962, abs=0.002)
    assert Kc[0, 0] == pytest.approx(532.79, abs=0.5)
    assert Kc[1, 1] == pytest.approx(532.91, abs=0.5)
    assert Kc[0, 2] == pytest.approx(342.48, abs=0.5)
    assert Kc[1, 2] == pytest.approx(233.91, abs=0.5)


# -- rendering convention -----------------------------------------------------------------------

@pytest.mark.parametrize("supersample", [1, 3])
def test_rendered_points_land_at_camera_project(supersample):
    """OpenGL's pixel centres are at +0.5, OpenCV's at 0: the renderer must make up for it."""
    board = make_board("chessboard", 9, 6, 0.08)
    errors = []
    with BoardRenderer(board, supersample=supersample, background=False) as r:
        for k, position in enumerate([(0.0, 1.0, 4.0), (0.4, 1.3, 3.9), (-0.5, 0.7, 4.1)]):
            cam = look_at("c", position, (0.05 * k, 1.0, 1.0), K=K, size=(640, 480))
            pose = _pose(board, (0.0, 1.0, 1.0),
                         FACING @ cv2.Rodrigues(np.array([0.3, -0.2 * k, 0.1]))[0])
            det = board.detect(r.render(cam, pose))
            errors.append(det.corners - _truth(cam, board, pose)[det.ids])
    e = np.concatenate(errors)
    assert np.all(np.abs(e.mean(axis=0)) < 0.03), e.mean(axis=0)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.1


# -- chessboard ids ----------------------------------------------------------------------------

def test_chessboard_ids_are_the_same_physical_corners_in_every_view():
    board = make_board("chessboard", 9, 6, 0.08)
    assert not board.symmetric
    pose = _pose(board, (0.0, 1.0, 1.0))
    target = (0.0, 1.0, 1.0)
    cams = [look_at("upright", (0.0, 1.0, 4.0), target, K=K, size=(640, 480)),
            look_at("upside-down", (0.3, 1.2, 4.0), target, K=K, size=(640, 480),
                    up=(0.0, -1.0, 0.0)),
            look_at("quarter", (-0.5, 0.8, 3.8), target, K=K, size=(640, 480),
                    up=(1.0, 0.0, 0.0)),
            look_at("oblique-tilted", (1.6, 1.9, 3.6), target, K=K, size=(640, 480),
                    up=(-0.7, -0.7, 0.0))]
    with BoardRenderer(board, background=False) as r:
        for cam in cams:
            grey = r.render(cam, pose)
            det = board.detect(grey)
            assert det is not None, cam.name
            truth = _truth(cam, board, pose)
            err = np.linalg.norm(det.corners - truth[det.ids], axis=1)
            assert err.max() < 0.5, (cam.name, err.max())
            # OpenCV 5 already orders this board canonically; other versions need not (they
            # may return it reversed or mirrored): every such order is put right.
            grid = det.corners.reshape(6, 9, 2)
            for wrong in (grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]):
                fixed = board._canonical(grey, wrong.copy())
                assert np.allclose(fixed.reshape(-1, 2), det.corners), cam.name


def test_symmetric_chessboard_is_flagged_and_still_detected():
    board = make_board("chessboard", 8, 6, 0.08)  # 9 x 7 squares: 180-degree symmetric
    assert board.symmetric
    assert make_board("chessboard", 9, 7, 0.08).symmetric
    assert not make_board("chessboard", 7, 6, 0.08).symmetric
    cam = look_at("c", (0.0, 1.0, 4.0), (0.0, 1.0, 1.0), K=K, size=(640, 480))
    pose = _pose(board, (0.0, 1.0, 1.0))
    with BoardRenderer(board, background=False) as r:
        det = board.detect(r.render(cam, pose))
    assert det is not None and len(det) == 48
    truth = _truth(cam, board, pose)
    err = np.minimum(np.linalg.norm(det.corners - truth, axis=1),
                     np.linalg.norm(det.corners - truth[::-1], axis=1))  # up to 180 degrees
    assert err.max() < 0.5


# -- ChArUco -----------------------------------------------------------------------------------

def test_charuco_partial_view_gives_correct_ids():
    board = make_board("charuco", 7, 5, 0.10)
    cam = look_at("c", (0.0, 1.0, 4.0), (0.0, 1.0, 1.0), K=K, size=(640, 480))
    # Board 2.5 m from the camera with its centre near the right image border: half outside.
    pose = _pose(board, (0.97, 1.05, 1.5), FACING @ cv2.Rodrigues(np.array([0.2, 0.3, 0.4]))[0])
    truth = _truth(cam, board, pose)
    inside = (truth[:, 0] > 0) & (truth[:, 0] < 639)
    assert 6 <= inside.sum() <= 0.7 * board.n_corners
    with BoardRenderer(board) as r:
        det = board.detect(r.render(cam, pose))
    assert det is not None
    assert board.min_corners <= len(det) < board.n_corners
    assert np.all(inside[det.ids])
    err = np.linalg.norm(det.corners - truth[det.ids], axis=1)
    assert err.max() < 0.5


def test_board_images_cover_their_extent():
    for board in (make_board("charuco", 7, 5, 0.10), make_board("chessboard", 9, 6, 0.08)):
        for pps, margin in ((100, 0.5), (64, 1.0), (128, 0.0)):
            img = board.image(pps, margin)
            x0, y0, x1, y1 = board.image_extent(margin, pixels_per_square=pps)
            assert img.dtype == np.uint8 and img.ndim == 2
            assert img.shape[1] == pytest.approx((x1 - x0) / board.square * pps)
            assert img.shape[0] == pytest.approx((y1 - y0) / board.square * pps)
            if margin:
                assert img[0].min() == 255 and img[:, 0].min() == 255  # white margin
            # The square diagonal to corner 0 (outer for a chessboard) is black.
            p0 = board.object_points[0, :2]
            u, v = ((p0 - 0.5 * board.square - (x0, y0)) / board.square * pps).astype(int)
            assert img[v, u] == 0
    assert make_board("chessboard", 9, 6, 0.08).object_points[10].tolist() == \
        pytest.approx([0.08, 0.08, 0.0])


# -- the board studio --------------------------------------------------------------------------

@pytest.mark.parametrize("kind, distortion", [("charuco", None), ("charuco", DISTORTION),
                                              ("chessboard", None), ("chessboard", DISTORTION)])
def test_board_studio_detections_match_truth(kind, distortion):
    """Detected corners vs the true projections: RMS <= 0.1 px, no bias > 0.03 px."""
    board = {"board": "charuco", "cols": 7, "rows": 5, "square": 0.10} if kind == "charuco" \
        else {"board": "chessboard", "cols": 9, "rows": 6, "square": 0.08}
    cfg = BoardStudioConfig(**board, poses=8, seed=3,
                            distortion=distortion or (0.0, 0.0, 0.0, 0.0, 0.0))
    seq = render_board_sequence(cfg)
    errors, found = [], 0
    for i in range(cfg.poses):
        for c in range(len(seq.rig)):
            det = seq.board.detect(seq.images[i, c])
            if seq.all_views[i]:
                assert det is not None and len(det) == seq.board.n_corners, (i, c)
            if det is None:
                continue
            found += 1
            assert seq.visible[i, c, det.ids].all()
            errors.append(det.corners - seq.corners[i, c, det.ids])
    e = np.concatenate(errors)
    rms = np.sqrt(np.mean(np.sum(e ** 2, axis=1)))
    assert found >= 3 * seq.all_views.sum()
    assert np.abs(e).max() < 0.6  # no wrong ids
    assert rms <= 0.1, rms
    assert np.all(np.abs(e.mean(axis=0)) <= 0.03), e.mean(axis=0)


def test_board_studio_poses_make_a_good_calibration():
    cfg = BoardStudioConfig()
    rig, board = cfg.make_rig(), cfg.make_board()
    poses, whole = sample_board_poses(cfg, rig, board)
    assert poses.shape == (48, 4, 4)
    assert whole.sum() >= 15
    assert 1 <= (~whole).sum() <= 12  # a few poses whole in only one or two cameras
    corners, visible = board_truth(rig, board, poses)
    assert visible[whole].all()
    for i in np.flatnonzero(~whole):  # whole in one camera at least, cut in another
        assert visible[i].all(axis=1).any() and visible[i].mean(axis=1).min() <= 0.75
    # Board distances from the centre camera, and tilts about both board axes.
    ref = rig.cameras[rig.centre]
    z = ref.to_camera(poses[:, :3, 3] + np.einsum("tij,j->ti", poses[:, :3, :3],
                                                  board.object_points.mean(0)))[:, 2]
    assert z.min() > 1.2 and z.max() < 3.8
    seq_tilts = _tilts(ref, poses, board)
    assert np.sum((np.abs(seq_tilts[:, 0]) > 30) & (np.abs(seq_tilts[:, 1]) > 30)) >= 3
    # No camera meant to see the whole board sees it more than 65 degrees off its normal.
    centre = poses[:, :3, 3] + np.einsum("tij,j->ti", poses[:, :3, :3],
                                         board.object_points.mean(0))
    for cam in rig.cameras:
        ray = cam.centre - centre
        cos = -np.einsum("ti,ti->t", poses[:, :3, 2], ray) / np.linalg.norm(ray, axis=1)
        assert np.degrees(np.arccos(cos[whole])).max() <= 65.5
        assert cos.min() > 0  # never the board's back
    # Corners reach near every image border in every camera.
    for c in range(len(rig)):
        uv = corners[:, c][visible[:, c]]
        assert uv[:, 0].min() < 60 and uv[:, 0].max() > 579, c
        assert uv[:, 1].min() < 70 and uv[:, 1].max() > 409, c


def _tilts(cam, poses, board):
    centre = poses[:, :3, 3] + np.einsum("tij,j->ti", poses[:, :3, :3],
                                         board.object_points.mean(0))
    d = np.einsum("tji,tj->ti", poses[:, :3, :3], cam.centre - centre)
    return np.degrees(np.stack([np.arctan2(d[:, 1], -d[:, 2]),
                                np.arctan2(d[:, 0], -d[:, 2])], axis=1))


def test_board_studio_is_seeded():
    a = render_board_sequence(BoardStudioConfig(poses=2, seed=5))
    b = render_board_sequence(BoardStudioConfig(poses=2, seed=5))
    c = render_board_sequence(BoardStudioConfig(poses=2, seed=6))
    assert np.array_equal(a.images, b.images)
    assert np.array_equal(a.board_poses, b.board_poses)
    assert not np.array_equal(a.board_poses, c.board_poses)
    assert a.images.shape == (2, 3, 480, 640) and a.images.dtype == np.uint8


def test_save_board_sequence_writes_a_calibration_input(tmp_path):
    seq = render_board_sequence(BoardStudioConfig(poses=2, distortion=DISTORTION))
    out = save_board_sequence(seq, tmp_path / "boards")
    for c, name in enumerate(("left", "centre", "right")):
        files = sorted((out / name).glob("*.png"))
        assert [f.name for f in files] == ["000000.png", "000001.png"]
        assert np.array_equal(cv2.imread(str(files[1]), cv2.IMREAD_GRAYSCALE), seq.images[1, c])
    rig = Rig.load(out / "rig_truth.toml")
    assert rig.names == seq.rig.names
    for got, want in zip(rig.cameras, seq.rig.cameras):
        assert np.allclose(got.K, want.K) and np.allclose(got.dist, DISTORTION)
        assert np.allclose(got.R, want.R) and np.allclose(got.t, want.t)
    with np.load(out / "truth.npz") as z:
        assert np.array_equal(z["board_poses"], seq.board_poses)
        assert np.array_equal(z["corners"], seq.corners)
        assert np.array_equal(z["visible"], seq.visible)
    cfg = tomllib.loads((out / "calibration.toml").read_text())["calibration"]
    assert cfg["sources"] == cfg["names"] == ["left", "centre", "right"]
    assert Board.from_dict(cfg["board"]) == seq.board


# -- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("args, kwargs, match", [
    (("circles", 9, 6, 0.08), {}, "unknown kind"),
    (("charuco", 7, 5, 0.1), {"dictionary": "DICT_9X9_1"}, "unknown dictionary"),
    (("charuco", 7, 5, 0.1), {"dictionary": 3}, "unknown dictionary"),
    (("charuco", 20, 20, 0.1), {"dictionary": "DICT_4X4_50"}, "need 200 markers"),
    (("charuco", 7, 5, 0.1), {"marker": 0.1}, "marker"),
    (("charuco", 7, 5, 0.1), {"marker": -0.01}, "marker"),
    (("charuco", 2, 5, 0.1), {}, "at least 3 x 3"),
    (("chessboard", 9, 6, 0.0), {}, "square"),
    (("chessboard", 9, 6, -1.0), {}, "square"),
    (("chessboard", 2, 6, 0.08), {}, "at least 3 x 3"),
    (("chessboard", 9.5, 6, 0.08), {}, "integer"),
    (("chessboard", 9, 6, 0.08), {"marker": 0.05}, "charuco boards only"),
])
def test_bad_boards_raise(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_board(*args, **kwargs)


def test_bad_input_elsewhere_raises():
    board = make_board("charuco", 7, 5, 0.1)
    with pytest.raises(ValueError, match="missing"):
        Board.from_dict({"kind": "charuco", "cols": 7})
    with pytest.raises(ValueError, match="unknown key"):
        Board.from_dict({**board.to_dict(), "colour": "red"})
    with pytest.raises(ValueError, match="integer"):
        Board.from_dict({**board.to_dict(), "cols": "seven"})
    with pytest.raises(ValueError, match="subpix_window"):
        board.detect(np.zeros((48, 64), np.uint8), subpix_window=0)
    with pytest.raises(ValueError, match="grey"):
        board.detect(np.zeros((4, 48, 64), np.uint8))
    with pytest.raises(ValueError, match="pixels_per_square"):
        board.image(pixels_per_square=2)
    with pytest.raises(ValueError, match="distortion"):
        BoardStudioConfig(distortion=(0.1, 0.2))
    with pytest.raises(ValueError, match="poses"):
        BoardStudioConfig(poses=0)
    with pytest.raises(ValueError, match="unknown kind"):
        BoardStudioConfig(board="circles")


def test_boards_round_trip_and_detect_nothing_in_empty_images():
    for board in (make_board("charuco", 5, 7, 0.04, marker=0.03, dictionary="DICT_5X5_100"),
                  make_board("chessboard", 9, 6, 0.025)):
        assert Board.from_dict(board.to_dict()) == board
        clone = pickle.loads(pickle.dumps(board))
        assert clone == board and hash(clone) == hash(board)
        assert np.array_equal(clone.object_points, board.object_points)
        noise = np.random.default_rng(0).integers(0, 256, (240, 320), dtype=np.uint8)
        assert board.detect(noise) is None
        assert board.detect(np.full((240, 320, 3), 128, np.uint8)) is None
    charuco = make_board("charuco", 7, 5, 0.1)
    assert charuco.marker == pytest.approx(0.075)
    assert charuco.n_corners == 24 and charuco.min_corners == 6
    assert charuco.object_points[0].tolist() == pytest.approx([0.1, 0.1, 0.0])
    assert charuco.object_points[23].tolist() == pytest.approx([0.6, 0.4, 0.0])
    det = Detection([1, 2], [[1.0, 2.0], [3.0, 4.0]])
    assert det.corners.dtype == np.float64 and len(det) == 2
