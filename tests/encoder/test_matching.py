"""Epipolar NCC and trinocular matching on a textured plane seen by synthetic pinhole cameras."""

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.ndimage import gaussian_filter

from encoder.lsm import LsmStatus
from encoder.matching import (
    ThreeViewMatch,
    fundamental_from_projections,
    match_three_views,
    ncc_along_epipolar,
)

WIDTH, HEIGHT = 640, 480
NOISE = 2.0
K = np.array([[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]])
TEXTURE_SIZE = 1024
TEXTURE_PX = 0.004  # metres per texture pixel: about one image pixel at 3 m


def texture(rng: np.random.Generator, shape=(TEXTURE_SIZE, TEXTURE_SIZE)) -> np.ndarray:
    """Non-repeating texture: Gaussian-smoothed noise at several scales, mean 128."""
    image = np.zeros(shape)
    for sigma, weight in ((1.5, 1.0), (3.0, 1.0), (6.0, 0.5)):
        layer = gaussian_filter(rng.standard_normal(shape), sigma)
        image += weight * layer / layer.std()
    return np.clip(128.0 + 40.0 * image / image.std(), 0.0, 255.0)


def stripes(
    rng: np.random.Generator, period=12.0, shape=(TEXTURE_SIZE, TEXTURE_SIZE)
) -> np.ndarray:
    """Periodic along x, random along y: repeats along horizontal epipolar lines."""
    x = np.arange(shape[1])
    rows = gaussian_filter(rng.standard_normal(shape[0]), 2.0)
    rows = 30.0 * rows / rows.std()
    return 128.0 + 40.0 * np.sin(2 * np.pi * x / period)[None, :] + rows[:, None]


def look_at(centre, target, roll=0.0):
    """Rotation and translation (world to camera, OpenCV axes) of a camera at centre."""
    centre = np.asarray(centre, float)
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.stack([x, y, z])
    return R, -R @ centre


def projection(centre, target=(0.0, 0.0, 0.0), roll=0.0) -> np.ndarray:
    R, t = look_at(centre, target, roll)
    return K @ np.hstack([R, t[:, None]])


def render_plane(image: np.ndarray, P: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """View of the plane Z = 0 wearing the texture (centred on the origin), plus noise."""
    half = (TEXTURE_SIZE - 1) / 2
    texture_to_plane = np.array(
        [[TEXTURE_PX, 0, -TEXTURE_PX * half], [0, TEXTURE_PX, -TEXTURE_PX * half], [0, 0, 1]]
    )
    H = P[:, [0, 1, 3]] @ texture_to_plane
    view = cv2.warpPerspective(image.astype(np.float32), H, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
    return view.astype(np.float64) + rng.normal(0.0, NOISE, (HEIGHT, WIDTH))


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = np.hstack([X, np.ones((len(X), 1))]) @ P.T
    return x[:, :2] / x[:, 2:]


def plane_points(rng: np.random.Generator, n=50, half_width=0.8, half_height=0.6) -> np.ndarray:
    return np.column_stack(
        [
            rng.uniform(-half_width, half_width, n),
            rng.uniform(-half_height, half_height, n),
            np.zeros(n),
        ]
    )


@pytest.fixture(scope="module")
def rig():
    """Three close, slightly converging, non-collinear cameras 3 m from the plane."""
    return {
        "center": projection([0.0, 0.0, -3.0]),
        "left": projection([-0.3, 0.05, -3.0], [0.05, 0.0, 0.0], roll=0.02),
        "right": projection([0.3, -0.04, -2.9], [-0.05, 0.02, 0.0], roll=-0.03),
    }


@pytest.fixture(scope="module")
def views(rig):
    rng = np.random.default_rng(4242)
    tex = texture(rng)
    return {name: render_plane(tex, P, rng) for name, P in rig.items()}


def test_fundamental_matrix_satisfies_the_epipolar_constraint(rig):
    rng = np.random.default_rng(1)
    X = rng.uniform(-1.0, 1.0, (20, 3)) + [0.0, 0.0, 1.0]
    F = fundamental_from_projections(rig["center"], rig["left"])
    x_a = np.hstack([project(rig["center"], X), np.ones((20, 1))])
    x_b = np.hstack([project(rig["left"], X), np.ones((20, 1))])
    lines = x_a @ F.T
    distances = np.abs(np.sum(lines * x_b, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert_allclose(distances, 0.0, atol=1e-9)
    assert np.linalg.matrix_rank(F, tol=1e-9) == 2
    assert_allclose(np.linalg.norm(F), 1.0)
    F_back = fundamental_from_projections(rig["left"], rig["center"])
    assert_allclose(np.abs(np.sum(F_back * F.T)), 1.0, atol=1e-9)  # F_ba = ±F_ab^T


def test_fundamental_matrix_rejects_bad_projections(rig):
    with pytest.raises(ValueError, match="P_a"):
        fundamental_from_projections(np.eye(3), rig["left"])
    with pytest.raises(ValueError, match="same camera centre"):
        fundamental_from_projections(rig["center"], 2.0 * rig["center"])


def test_ncc_along_epipolar_finds_known_projections(rig, views):
    rng = np.random.default_rng(2)
    X = plane_points(rng)
    x_c, x_l = project(rig["center"], X), project(rig["left"], X)
    F = fundamental_from_projections(rig["center"], rig["left"])

    best, score, ok = ncc_along_epipolar(views["center"], views["left"], x_c, F)

    assert best.shape == (50, 2) and score.shape == (50,) and ok.dtype == bool
    assert ok.sum() >= 45
    # Sub-pixel NCC: within a few tenths of a pixel, and never a wrong peak.
    assert np.all(np.linalg.norm(best[ok] - x_l[ok], axis=1) < 0.5)
    assert np.isnan(best[~ok]).all()
    assert np.all(score[ok] > 0.9)


def test_ncc_search_range_restricts_the_search(rig, views):
    rng = np.random.default_rng(3)
    X = plane_points(rng, n=10)
    x_c, x_l = project(rig["center"], X), project(rig["left"], X)
    F = fundamental_from_projections(rig["center"], rig["left"])
    # A segment of the epipolar line 20-40 px away from the true match: whatever it finds (a
    # weaker peak may pass min_ncc), it lies on that segment.
    lines = np.hstack([x_c, np.ones((10, 1))]) @ F.T
    direction = (
        np.column_stack([-lines[:, 1], lines[:, 0]]) / np.hypot(lines[:, 0], lines[:, 1])[:, None]
    )
    segment = np.stack([x_l + 20 * direction, x_l + 40 * direction], axis=1)
    best, score, ok = ncc_along_epipolar(
        views["center"], views["left"], x_c, F, search_range=segment
    )
    along = np.sum((best - x_l) * direction, axis=1)[ok]
    assert np.all((along > 16.0) & (along < 44.0))  # sub-pixel climbing may go 3 px beyond
    assert np.all(score < 0.95)
    # A segment around it finds it.
    segment = np.stack([x_l - 10 * direction, x_l + 10 * direction], axis=1)
    best, score, ok = ncc_along_epipolar(
        views["center"], views["left"], x_c, F, search_range=segment
    )
    assert ok.all()
    assert np.all(np.linalg.norm(best - x_l, axis=1) < 0.5)


def test_ncc_rejects_periodic_texture_as_ambiguous():
    """A rectified pair over stripes: every period along the line matches equally well."""
    rng = np.random.default_rng(5)
    image = stripes(rng)[:HEIGHT, :WIDTH]
    disparity = 7.0
    search = np.roll(image, -int(disparity), axis=1)
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = K @ np.hstack([np.eye(3), [[-0.1], [0.0], [0.0]]])
    F = fundamental_from_projections(P_a, P_b)
    pts = np.array([[320.0, 240.0], [200.0, 100.0], [450.0, 400.0]])
    noisy = (image + rng.normal(0, NOISE, image.shape), search + rng.normal(0, NOISE, image.shape))

    best, score, ok = ncc_along_epipolar(*noisy, pts, F)
    assert not ok.any()
    assert np.isnan(best).all()
    assert np.all(score > 0.9)  # a good peak, rejected only for its twins

    # Restricted to less than one period around the true match, it is unambiguous.
    segment = np.stack([pts - [disparity + 4.0, 0.0], pts - [disparity - 4.0, 0.0]], axis=1)
    best, score, ok = ncc_along_epipolar(*noisy, pts, F, search_range=segment)
    assert ok.all()
    assert_allclose(best, pts - [disparity, 0.0], atol=0.3)


def _silhouette_pair(rng, fg_shift: int, bg_shift: int, edge: int = 326):
    """A rectified pair: a textured body (columns left of ``edge``) over a textured backdrop,
    the body ``fg_shift`` px further left in the search image than the backdrop's
    ``bg_shift`` (parallax); and each image's body mask."""
    body = texture(rng, shape=(HEIGHT, WIDTH + 40))
    back = texture(np.random.default_rng(77), shape=(HEIGHT, WIDTH + 40))
    cols = np.arange(WIDTH)
    images, masks = [], []
    for fs, bs in ((0, 0), (fg_shift, bg_shift)):
        on = (cols + fs) < edge
        img = np.where(on[None, :], body[:, 20 + fs:20 + fs + WIDTH], back[:, 20 + bs:20 + bs + WIDTH])
        images.append(img)
        masks.append(np.broadcast_to(on, (HEIGHT, WIDTH)))
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = K @ np.hstack([np.eye(3), [[-0.1], [0.0], [0.0]]])
    return images, masks, fundamental_from_projections(P_a, P_b)


def test_masked_ncc_matches_a_patch_on_a_silhouette_by_its_foreground_alone():
    """A patch a third of which is backdrop, which the other view sees shifted by parallax:
    the plain NCC scores under 0.9 and loses three of four points (ambiguous or too low), the
    NCC over the template's foreground finds every one (1.0); all-ones masks give the plain
    NCC."""
    rng = np.random.default_rng(8)
    (a, b), (mask_a, _), F = _silhouette_pair(rng, fg_shift=6, bg_shift=-3)
    hs = 7
    pts = np.array([[323.0, y] for y in (120.0, 200.0, 280.0, 360.0)])  # columns 316-330
    masks = np.stack([mask_a[int(y) - hs:int(y) + hs + 1, int(x) - hs:int(x) + hs + 1]
                      for x, y in pts]).astype(float)
    assert np.allclose(masks.mean(axis=(1, 2)), 10 / 15)  # 5 of 15 columns are backdrop
    truth = pts - [6.0, 0.0]
    best, score, ok = ncc_along_epipolar(a, b, pts, F, masks=masks)
    assert ok.all() and np.all(score > 0.99)
    assert_allclose(best, truth, atol=0.25)  # whole pixels and a parabola (LSM refines)
    _, plain_score, plain_ok = ncc_along_epipolar(a, b, pts, F)
    assert np.all(plain_score < 0.9) and plain_ok.sum() <= 1  # measured 0.65-0.89, 1 of 4
    _, ones_score, ones_ok = ncc_along_epipolar(a, b, pts, F, masks=np.ones_like(masks))
    assert_allclose(ones_score, plain_score, atol=1e-9)
    assert np.array_equal(ones_ok, plain_ok)


@pytest.mark.parametrize("masks, message", [
    (np.ones((2, 15, 15)), "shape"),
    (-np.ones((3, 15, 15)), "non-negative"),
    (np.zeros((3, 15, 15)), "not all zero"),
    (np.full((3, 15, 15), np.nan), "finite"),
])
def test_ncc_masks_are_checked(rig, views, masks, message):
    F = fundamental_from_projections(rig["center"], rig["left"])
    pts = np.array([[320.0, 240.0], [200.0, 100.0], [450.0, 400.0]])
    with pytest.raises(ValueError, match=message):
        ncc_along_epipolar(views["center"], views["left"], pts, F, masks=masks)
    with pytest.raises(ValueError, match=message):
        match_three_views(views["center"], views["left"], views["right"], pts, rig["center"],
                          rig["left"], rig["right"], masks=masks)


def test_ncc_rejects_low_scores(rig, views):
    rng = np.random.default_rng(6)
    unrelated = texture(np.random.default_rng(99), shape=(HEIGHT, WIDTH))
    x_c = project(rig["center"], plane_points(rng, n=10))
    F = fundamental_from_projections(rig["center"], rig["left"])
    best, score, ok = ncc_along_epipolar(views["center"], unrelated, x_c, F, min_ncc=0.9)
    assert not ok.any()
    assert np.isnan(best).all()
    assert np.all(score < 0.9)


def test_match_three_views_recovers_known_projections(rig, views):
    rng = np.random.default_rng(7)
    X = plane_points(rng)
    x_c, x_l, x_r = (project(rig[name], X) for name in ("center", "left", "right"))

    match = match_three_views(
        views["center"],
        views["left"],
        views["right"],
        x_c,
        rig["center"],
        rig["left"],
        rig["right"],
    )

    assert isinstance(match, ThreeViewMatch)
    assert match.ok.all(), [r for r in match.reasons if r != "ok"]
    assert set(match.reasons) == {"ok"}
    assert np.all(np.linalg.norm(match.left - x_l, axis=1) < 0.1)
    assert np.all(np.linalg.norm(match.right - x_r, axis=1) < 0.1)
    assert np.all(match.epipolar_error < 0.5)
    assert np.all(match.ncc > 0.7)
    assert np.all(match.lsm_left.status == LsmStatus.CONVERGED)
    assert np.all(match.lsm_right.status == LsmStatus.CONVERGED)


def test_match_three_views_reports_failures_without_guessing(rig, views):
    rng = np.random.default_rng(8)
    X = plane_points(rng, n=4)
    x_c = project(rig["center"], X)
    pts = np.vstack([x_c, [[np.nan, np.nan], [3.0, 240.0]]])
    # The last good point: hide its surroundings in the right view only.
    right = views["right"].copy()
    x_r = project(rig["right"], X[-1:])[0]
    cx, cy = np.round(x_r).astype(int)
    right[cy - 20 : cy + 21, cx - 20 : cx + 21] = 128.0

    match = match_three_views(
        views["center"], views["left"], right, pts, rig["center"], rig["left"], rig["right"]
    )

    assert match.ok.tolist() == [True, True, True, False, False, False]
    assert np.isnan(match.left[3:]).all() and np.isnan(match.right[3:]).all()
    assert "missing" in match.reasons[4]
    assert "outside" in match.reasons[5]
    assert match.reasons[3] != "ok"


def test_match_three_views_rejects_periodic_texture_on_a_collinear_rig():
    """Equal baselines on one line: every period in the left view has a consistent twin."""
    rng = np.random.default_rng(9)
    tex = stripes(rng)
    rig = {
        name: projection([x, 0.0, -3.0], [x, 0.0, 0.0])
        for name, x in (("center", 0.0), ("left", -0.25), ("right", 0.25))
    }
    views = {name: render_plane(tex, P, rng) for name, P in rig.items()}
    X = plane_points(rng, n=10, half_width=0.5, half_height=0.4)
    x_c, _x_l, _x_r = (project(rig[name], X) for name in ("center", "left", "right"))

    match = match_three_views(
        views["center"],
        views["left"],
        views["right"],
        x_c,
        rig["center"],
        rig["left"],
        rig["right"],
    )

    assert not match.ok.any()
    assert all("ambiguous" in reason for reason in match.reasons)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"pts": np.zeros((4, 3))}, "pts"),
        ({"F": np.eye(4)}, "F"),
        ({"half_size": -1}, "half_size"),
        ({"band": -1.0}, "band"),
        ({"step": 0.0}, "step"),
        ({"min_ncc": 2.0}, "min_ncc"),
        ({"ambiguity": 0.0}, "ambiguity"),
        ({"search_range": np.zeros((3, 2))}, "search_range"),
        ({"search": np.zeros((5, 5))}, "search"),
    ],
)
def test_ncc_bad_arguments_raise_value_error_naming_them(kwargs, name):
    args = {
        "template": np.zeros((50, 50)),
        "search": np.zeros((50, 50)),
        "pts": np.full((2, 2), 25.0),
        "F": np.eye(3),
    }
    args.update(kwargs)
    positional = [args.pop(k) for k in ("template", "search", "pts", "F")]
    with pytest.raises(ValueError, match=name):
        ncc_along_epipolar(*positional, **args)


def test_match_three_views_bad_arguments(rig, views):
    images = (views["center"], views["left"], views["right"])
    with pytest.raises(ValueError, match="P_right"):
        match_three_views(*images, np.zeros((1, 2)), rig["center"], rig["left"], np.eye(3))
    with pytest.raises(ValueError, match="n_candidates"):
        match_three_views(
            *images, np.zeros((1, 2)), rig["center"], rig["left"], rig["right"], n_candidates=0
        )
    with pytest.raises(ValueError, match="center"):
        match_three_views(
            np.zeros((4, 4)),
            *images[1:],
            np.zeros((1, 2)),
            rig["center"],
            rig["left"],
            rig["right"],
        )


def _plane_pair(angle_deg: float):
    """A textured plane (z = 0, facing +z) seen by camera a head-on from 3 m and by camera b
    from ``angle_deg`` to the side: the two images, the cameras and texture points of a."""
    import cv2

    from shared.camera import look_at

    rng = np.random.default_rng(7)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (600, 600)), (0, 0), 2.5)
    tex = cv2.normalize(tex, None, 20, 235, cv2.NORM_MINMAX).astype(np.uint8)
    K = np.array([[700.0, 0, 319.5], [0, 700.0, 239.5], [0, 0, 1]])
    a = np.radians(angle_deg)
    cams = [look_at("a", (0.0, 0.0, 3.0), (0, 0, 0), K=K, size=(640, 480)),
            look_at("b", (3.0 * np.sin(a), 0.0, 3.0 * np.cos(a)), (0, 0, 0), K=K,
                    size=(640, 480))]
    # Texture pixel (u, v) <-> plane point (x, y) = ((u - 299.5) / 200, (v - 299.5) / 200) m.
    tex_to_plane = np.array([[1 / 200, 0, -299.5 / 200], [0, 1 / 200, -299.5 / 200], [0, 0, 1]])
    images = []
    for c in cams:
        H = c.K @ np.c_[c.R[:, :2], c.t] @ tex_to_plane
        images.append(cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR))
    g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.4, 0.4, 4)),
                 axis=-1).reshape(-1, 2)
    X = np.c_[g, np.zeros(len(g))]
    return images, cams, X


def test_plane_sweep_matches_across_a_wide_baseline_where_a_square_patch_fails():
    """Camera b 55 degrees to the side sees the plane compressed to 0.57 of its width: the
    plane sweep's warped patches find the matches (within half a pixel, at the right depth);
    a square patch along the same epipolar line finds few."""
    from encoder.matching import fundamental_from_projections, ncc_along_epipolar, ncc_plane_sweep
    from shared.camera import relative_pose

    (img_a, img_b), (ca, cb), X = _plane_pair(55.0)
    pa, pb = ca.project(X), cb.project(X)
    R_ab, t_ab = relative_pose(ca, cb)
    res = ncc_plane_sweep(img_a, img_b, pa, ca.K, cb.K, R_ab, t_ab, (2.0, 5.0), half_size=10)
    err = np.linalg.norm(res.points - pb, axis=1)
    assert res.ok.mean() >= 0.9
    assert np.median(err[res.ok]) < 0.5 and err[res.ok].max() < 1.5
    depth_true = ca.to_camera(X)[:, 2]
    assert np.allclose(res.depth[res.ok], depth_true[res.ok], rtol=0.02)
    # The winning plane's local affine: b sees the plane's x axis compressed.
    assert np.all(np.abs(res.linear[res.ok, 0]) < 0.75)
    F = fundamental_from_projections(ca.P, cb.P)
    best, _score, ok = ncc_along_epipolar(img_a, img_b, pa, F, half_size=10, band=1.0)
    square = ok & (np.linalg.norm(best - pb, axis=1) < 1.5)
    assert square.sum() < 0.5 * (res.ok & (err < 1.5)).sum()


def test_plane_sweep_rejects_bad_arguments():
    from encoder.matching import ncc_plane_sweep

    img = np.zeros((50, 50), np.uint8)
    K = np.eye(3)
    with pytest.raises(ValueError, match="depth_range"):
        ncc_plane_sweep(img, img, np.zeros((1, 2)), K, K, np.eye(3), np.zeros(3), (2.0, 1.0))
    with pytest.raises(ValueError, match="3x3"):
        ncc_plane_sweep(img, img, np.zeros((1, 2)), K, np.eye(4), np.eye(3), np.zeros(3),
                        (1.0, 2.0))
