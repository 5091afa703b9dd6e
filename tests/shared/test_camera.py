"""Projection and triangulation of known points; rig files."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.camera import Rig, look_at
from shared.errors import InputError


def _rig(dist=None):
    K = np.array([[760.0, 0, 319.5], [0, 760.0, 239.5], [0, 0, 1]])
    cams = tuple(look_at(n, (x, 1.0, 4.0), (0, 0.9, 0), K=K, size=(640, 480), dist=dist)
                 for n, x in (("left", -0.4), ("centre", 0.0), ("right", 0.4)))
    return Rig(cams, centre=1)


def test_projection_of_target_is_image_centre():
    rig = _rig()
    assert_allclose(rig.cameras[1].project(np.array([0, 0.9, 0.0])), [319.5, 239.5], atol=1e-9)


@pytest.mark.parametrize("dist", [None, np.array([-0.2, 0.05, 0.001, -0.001, 0.0])])
def test_triangulation_recovers_known_points(dist):
    rig = _rig(dist)
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, 0, -0.5], [1, 1.8, 0.5], (50, 3))
    px = rig.project(X)
    pts, res = rig.triangulate(px)
    assert_allclose(pts, X, atol=1e-6)
    assert np.nanmax(res) < 1e-5
    # Noisy pixels: error grows with the noise but stays at millimetres.
    pts_n, _ = rig.triangulate(px + rng.normal(0, 0.1, px.shape))
    assert np.median(np.linalg.norm(pts_n - X, axis=1)) < 0.005


def test_triangulation_with_missing_views():
    rig = _rig()
    X = np.array([[0.1, 1.2, 0.1], [0.0, 0.5, 0.0]])
    px = rig.project(X)
    px[0, 0] = np.nan  # point 0 unseen in the left view
    px[:2, 1] = np.nan  # point 1 seen only by the right view
    pts, res = rig.triangulate(px)
    assert_allclose(pts[0], X[0], atol=1e-6)
    assert np.all(np.isnan(pts[1])) and np.isnan(res[0, 0])


def test_rig_file_round_trip_and_errors(tmp_path):
    rig = _rig()
    rig.save(tmp_path / "rig.toml")
    back = Rig.load(tmp_path / "rig.toml")
    for a, b in zip(rig.cameras, back.cameras):
        assert_allclose(a.P, b.P, atol=1e-9)
    (tmp_path / "bad.toml").write_text('format = "bapcast-rig"\nversion = 1\n'
                                       '[[cameras]]\nname = "a"\n[[cameras]]\nname = "b"\n')
    with pytest.raises(InputError, match="lacks field 'matrix'"):
        Rig.load(tmp_path / "bad.toml")
    with pytest.raises(InputError, match="not found"):
        Rig.load(tmp_path / "missing.toml")


def test_rays_through_projected_points_pass_through_them():
    K = np.array([[760.0, 0, 319.5], [0, 760.0, 239.5], [0, 0, 1]])
    cam = look_at("c", (0.4, 1.0, 4.0), (0.0, 0.9, 0.0), K=K, size=(640, 480))
    pts = np.array([[0.0, 0.9, 0.0], [-1.2, 1.6, 0.3], [0.5, 0.1, -0.4]])
    d = cam.rays(cam.project(pts))
    assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    rel = pts - cam.centre
    assert_allclose(np.cross(rel, d), 0.0, atol=1e-9)  # along the ray
    assert np.all(np.einsum("ka,ka->k", rel, d) > 0)  # in front
    assert cam.rays(cam.project(pts)[None]).shape == (1, 3, 3)
