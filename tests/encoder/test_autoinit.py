"""Automatic initialisation (encoder.autoinit) against the studio's truth, and its pieces."""

import cv2
import numpy as np
import pytest

from encoder.autoinit import (
    auto_init,
    auto_keypoints,
    background,
    foreground_mask,
    rigid_clusters,
    textured_points,
)
from encoder.studio import StudioConfig, load_or_render
from shared.body import body_segments, build_body, skin
from shared.skeleton import forward_kinematics


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return load_or_render(StudioConfig(frames=12), tmp_path_factory.mktemp("studio"))


@pytest.fixture(scope="module")
def result(seq):
    return auto_init(seq.images, seq.rig)


def segment_map(seq, frame: int = 0) -> tuple[np.ndarray, list[str]]:
    """The true body-segment index of every centre-view pixel (-1: not the body), by drawing
    the posed body mesh's triangles far to near (painter's algorithm)."""
    cam = seq.rig.cameras[seq.rig.centre]
    body = build_body(seq.centres)
    trans = seq.joint_positions[frame, 0] - seq.centres[0]
    pos, glob = forward_kinematics(seq.joint_rotations[frame], trans, seq.centres)
    assert np.allclose(pos, seq.joint_positions[frame])
    verts = skin(body, pos, glob)
    uv = cam.project(verts)
    depth = cam.to_camera(verts)[:, 2][body.faces].mean(axis=1)
    seg = body.segment[body.faces[:, 0]]
    w, h = cam.size
    labels = np.full((h, w), -1, np.int32)
    for f in np.argsort(-depth):
        cv2.fillConvexPoly(labels, np.round(uv[body.faces[f]] * 256).astype(np.int32),
                           int(seg[f]), lineType=cv2.LINE_8, shift=8)
    return labels, [s.name for s in body.segments]


def test_segment_map_agrees_with_the_rendered_truth(seq):
    labels, names = segment_map(seq)
    c = seq.rig.centre
    vis = np.flatnonzero(seq.visible[0, c])
    uv = np.round(seq.projections[0, c, vis]).astype(int)
    found = [names[labels[y, x]] if labels[y, x] >= 0 else None for x, y in uv]
    same = np.mean([f == seq.point_parts[k] for f, k in zip(found, vis)])
    assert same >= 0.9  # key points near a joint may fall on the neighbouring capsule


def test_points_lie_on_the_body(seq, result):
    labels, _ = segment_map(seq)
    near_body = cv2.dilate((labels >= 0).astype(np.uint8),
                           cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))  # 2 px
    assert len(result.points) >= 30
    for x, y in result.points:
        assert near_body[round(y), round(x)], (x, y)


def test_parts_are_right_for_most_points(seq, result):
    labels, names = segment_map(seq)
    truth = [names[labels[round(y), round(x)]] if labels[round(y), round(x)] >= 0 else None
             for x, y in result.points]
    right = np.mean([t == p for t, p in zip(truth, result.parts)])
    assert right >= 0.8, list(zip(truth, result.parts))
    # The nearest true key point is a coarser judge (three key points a segment, none on the
    # forearms and hands, so a correct torso point beside the shoulder key points counts wrong).
    c = seq.rig.centre
    vis = np.flatnonzero(seq.visible[0, c])
    kp = seq.projections[0, c, vis]
    nearest = [seq.point_parts[vis[np.argmin(np.linalg.norm(kp - p, axis=1))]]
               for p in result.points]
    assert np.mean([n == p for n, p in zip(nearest, result.parts)]) >= 0.65
    # The walker heads along +X, seen from its right: no left arm or thigh is visible.
    assert result.heading is not None and result.heading[0] > 0.95
    assert not {"l_upper_arm", "l_forearm", "l_thigh"} & set(result.parts)
    assert 0.9 < result.scale < 1.1


def test_auto_keypoints_returns_the_confident_points(seq, result):
    pts, parts = auto_keypoints(seq.images, seq.rig)
    assert pts.shape == (len(parts), 2)
    assert np.allclose(pts, result.points) and parts == result.parts
    assert set(parts) <= {s.name for s in body_segments()}
    assert len(parts) <= 48


def test_bad_input_raises(seq):
    images, rig = seq.images, seq.rig
    with pytest.raises(ValueError, match="shape"):
        auto_keypoints(images[0], rig)
    with pytest.raises(ValueError, match="views"):
        auto_keypoints(images[:, :2], rig)
    with pytest.raises(ValueError, match="uint8"):
        auto_keypoints(images.astype(np.float32), rig)
    with pytest.raises(ValueError, match="too few frames"):
        auto_keypoints(images[:5], rig, frames=10)
    with pytest.raises(ValueError, match="frames"):
        auto_keypoints(images, rig, frames=2)
    with pytest.raises(ValueError, match="n_points"):
        auto_keypoints(images, rig, n_points=3)
    with pytest.raises(ValueError, match="camera"):
        auto_keypoints(images[:, :, :240], rig)
    with pytest.raises(TypeError):
        auto_keypoints(images, "rig.toml")
    still = np.repeat(images[:1], 10, axis=0)
    with pytest.raises(ValueError, match="no moving foreground"):
        auto_keypoints(still, rig)
    # Side views that do not show the body as the rig says (mirrored): nothing matches
    # between the views, and it says so rather than returning no key points.
    mirrored = images.copy()
    mirrored[:, [0, 2]] = images[:, [0, 2], :, ::-1]
    with pytest.raises(ValueError, match=r"0 of \d+ textured points .* confident, 6 are "
                                         r"needed; 0 of them were matched between the views"):
        auto_keypoints(mirrored, rig)


# -- the pieces -------------------------------------------------------------------------------


def _texture(shape, seed):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), 2.0)
    return np.clip(128 + 35 * img / img.std(), 0, 255).astype(np.uint8)


def test_foreground_of_a_moving_square():
    bg = _texture((120, 160), 1)
    square = _texture((40, 40), 2)
    frames = []
    for k in range(8):
        f = bg.copy()
        f[40:80, 20 + 12 * k:60 + 12 * k] = square
        frames.append(f)
    frames = np.stack(frames)
    est, count = background(frames)
    uncovered = count > 0
    # Exact but for pixels at the square's path edges (the 9x9 median's half-window).
    assert np.mean(np.abs(est[uncovered] - bg[uncovered]) < 1.0) > 0.98
    mask = foreground_mask(frames, 0)
    truth = np.zeros_like(mask)
    truth[40:80, 20:60] = 1
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.85
    pts = textured_points(frames[0], mask, 20, min_distance=6.0)
    assert 5 <= len(pts) <= 20
    assert np.all(truth[pts[:, 1].astype(int), pts[:, 0].astype(int)] == 1)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 6.0


def test_rigid_clusters_split_independent_motions():
    rng = np.random.default_rng(0)
    F = 8
    a = rng.normal(0, 0.1, (6, 3))
    b = rng.normal(0, 0.1, (5, 3)) + [0.5, 0, 0]
    traj = np.empty((F, 11, 3))
    for t in range(F):
        ang = 0.08 * t
        R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
        traj[t, :6] = a + [0.02 * t, 0, 0]  # translating
        traj[t, 6:] = (b - [0.5, 0, 0]) @ R.T + [0.5, 0, 0]  # rotating about its own centre
    traj[3, 2] = np.nan  # a missing frame does not matter
    traj[:, 6:] += [0.02, 0, 0] * np.arange(F)[:, None, None]
    labels, rigidity = rigid_clusters(traj, tol=0.005)
    assert len(set(labels[:6])) == 1 and len(set(labels[6:])) == 1
    assert labels[0] != labels[6]
    assert rigidity[0, 1] < 1e-9 and rigidity[0, 6] > 0.005
