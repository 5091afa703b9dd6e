"""Least squares matching against known affine warps of a synthetic texture."""

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.ndimage import gaussian_filter

from encoder.lsm import LsmResult, LsmStatus, gaussian_weights, lsm_match, sample_bilinear

SIZE = 400
NOISE = 2.0
CENTRE = np.array([(SIZE - 1) / 2, (SIZE - 1) / 2])


def texture(rng: np.random.Generator, shape=(SIZE, SIZE), contrast=40.0) -> np.ndarray:
    """Non-repeating texture: Gaussian-smoothed noise at several scales, mean 128."""
    image = np.zeros(shape)
    for sigma, weight in ((1.0, 0.5), (2.0, 1.0), (4.0, 1.0), (8.0, 0.5)):
        layer = gaussian_filter(rng.standard_normal(shape), sigma)
        image += weight * layer / layer.std()
    return np.clip(128.0 + contrast * image / image.std(), 0.0, 255.0)


def warp(image: np.ndarray, linear: np.ndarray, shift) -> tuple[np.ndarray, np.ndarray]:
    """Warp with dst = linear @ (src - CENTRE) + CENTRE + shift; return the image and the 2x3 map."""
    offset = CENTRE + np.asarray(shift, float) - linear @ CENTRE
    matrix = np.hstack([linear, offset[:, None]])
    out = cv2.warpAffine(
        image.astype(np.float32), matrix, image.shape[::-1], flags=cv2.INTER_LINEAR
    )
    return out.astype(np.float64), matrix


def grid_points(n_side=7, lo=80.0, hi=320.0) -> np.ndarray:
    g = np.linspace(lo, hi, n_side)
    return np.array([(x, y) for y in g for x in g])


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:, :2].T + matrix[:, 2]


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(20240501)
    return texture(rng), rng


WARPS = [
    # (a11, a12, a21, a22), shift: scales ±10 %, shears ±5 %, shifts ±3 px
    ((1.10, 0.05, -0.03, 0.95), (3.0, -2.0)),
    ((0.90, -0.05, 0.05, 1.05), (-3.0, 1.5)),
    ((1.00, 0.00, 0.00, 1.00), (0.4, -0.7)),
    ((0.95, 0.03, 0.05, 1.10), (-1.3, 3.0)),
]


@pytest.mark.parametrize(("linear", "shift"), WARPS)
def test_recovers_known_affine_warp(scene, linear, shift):
    image, _ = scene
    rng = np.random.default_rng(7)
    linear = np.array(linear).reshape(2, 2)
    warped, matrix = warp(image, linear, shift)
    template = image + rng.normal(0, NOISE, image.shape)
    search = warped + rng.normal(0, NOISE, image.shape)
    pts = grid_points()
    truth = apply(matrix, pts)
    start = truth + rng.uniform(-2.0, 2.0, truth.shape)

    result = lsm_match(template, search, pts, start)

    assert isinstance(result, LsmResult)
    assert np.all(result.status == LsmStatus.CONVERGED)
    assert result.ok.all()
    assert rms(result.points - truth) < 0.05
    assert_allclose(result.affine[:, [0, 3]], result.points)
    linear_fit = result.affine[:, [1, 2, 4, 5]]
    assert_allclose(linear_fit, np.tile(linear.ravel(), (len(pts), 1)), atol=0.06)
    assert_allclose(np.median(linear_fit, axis=0), linear.ravel(), atol=0.01)
    # No brightness change: r1 ~ 1 (a little above: resampling smooths the search image) and
    # each patch's mean grey value maps to itself.
    r0, r1 = result.radiometric.T
    assert np.all((r1 > 0.9) & (r1 < 1.25))
    means = np.array(
        [template[int(y) - 7 : int(y) + 8, int(x) - 7 : int(x) + 8].mean() for x, y in pts]
    )
    assert_allclose(r0 + r1 * means, means, atol=2.0)
    # sigma0: noise of both images (the resampled search noise is partly averaged away).
    assert np.all((result.sigma0 > 1.0) & (result.sigma0 < 6.0))
    assert result.cov_shift.shape == (len(pts), 2, 2)
    assert np.all(np.linalg.eigvalsh(result.cov_shift) > 0)
    assert np.all(result.iterations <= 15)


def test_recovers_radiometric_gain_and_offset(scene):
    image, _ = scene
    rng = np.random.default_rng(8)
    warped, matrix = warp(image, np.array([[1.05, 0.02], [-0.02, 0.97]]), (2.0, -1.0))
    template = image + rng.normal(0, NOISE, image.shape)
    search = 0.8 * warped + 20.0 + rng.normal(0, NOISE, image.shape)
    pts = grid_points()
    truth = apply(matrix, pts)

    result = lsm_match(template, search, pts, truth + rng.uniform(-1.5, 1.5, truth.shape))

    assert np.all(result.status == LsmStatus.CONVERGED)
    assert rms(result.points - truth) < 0.05
    # template = r0 + r1 * search  =>  r1 = 1 / 0.8 (a little more: resampling smooths the
    # search image) and a patch's mean m maps back from 0.8 m + 20 to m.
    r0, r1 = result.radiometric.T
    assert 1.25 < np.median(r1) < 1.40
    assert np.all((r1 > 1.1) & (r1 < 1.55))
    means = np.array(
        [template[int(y) - 7 : int(y) + 8, int(x) - 7 : int(x) + 8].mean() for x, y in pts]
    )
    assert_allclose(r0 + r1 * (0.8 * means + 20.0), means, atol=3.0)


def test_without_radiometric_parameters(scene):
    image, _ = scene
    rng = np.random.default_rng(9)
    warped, matrix = warp(image, np.array([[0.95, 0.0], [0.0, 1.05]]), (-2.0, 2.0))
    pts = grid_points()
    truth = apply(matrix, pts)
    result = lsm_match(
        image + rng.normal(0, NOISE, image.shape),
        warped + rng.normal(0, NOISE, image.shape),
        pts,
        truth + 1.0,
        radiometric=False,
    )
    assert np.all(result.status == LsmStatus.CONVERGED)
    assert rms(result.points - truth) < 0.05
    assert_allclose(result.radiometric, np.tile([0.0, 1.0], (len(pts), 1)))


def test_uint8_and_different_image_sizes(scene):
    image, _ = scene
    rng = np.random.default_rng(10)
    warped, matrix = warp(image, np.eye(2), (1.5, -0.5))
    template = np.clip(image + rng.normal(0, NOISE, image.shape), 0, 255).astype(np.uint8)
    noisy = np.clip(warped + rng.normal(0, NOISE, image.shape), 0, 255).astype(np.uint8)
    search = noisy[30:, 50:]  # a crop: coordinates shift by (-50, -30)
    pts = grid_points(lo=100.0, hi=320.0)
    truth = apply(matrix, pts) - [50.0, 30.0]
    result = lsm_match(template, search, pts, np.round(truth))
    assert np.all(result.status == LsmStatus.CONVERGED)
    assert rms(result.points - truth) < 0.05


def test_flat_and_noise_only_patches_are_low_texture(scene):
    image, _ = scene
    rng = np.random.default_rng(11)
    template = image.copy()
    template[20:80, 20:80] = 128.0
    template[100:160, 20:80] = 128.0 + rng.normal(0, NOISE, (60, 60))
    pts = np.array([[50.0, 50.0], [50.0, 130.0], [200.0, 200.0]])
    result = lsm_match(template, image, pts, pts + 0.5)
    assert result.status.tolist() == [
        LsmStatus.LOW_TEXTURE,
        LsmStatus.LOW_TEXTURE,
        LsmStatus.CONVERGED,
    ]
    assert_allclose(result.iterations[:2], 0)
    assert np.isnan(result.points[:2]).all()
    assert np.isnan(result.cov_shift[:2]).all()


def test_one_dimensional_texture_is_low_texture():
    """Stripes constrain only the shift across them: the aperture problem."""
    rng = np.random.default_rng(12)
    x = np.arange(SIZE)
    stripes = np.tile(128.0 + 40.0 * np.sin(2 * np.pi * x / 9.0), (SIZE, 1))
    pts = grid_points(n_side=3)
    result = lsm_match(stripes + rng.normal(0, NOISE, stripes.shape), stripes, pts, pts + 1.0)
    assert np.all(result.status == LsmStatus.LOW_TEXTURE)


def test_patches_leaving_the_images_are_out_of_image(scene):
    image, _ = scene
    pts = np.array([[3.0, 200.0], [200.0, 200.0], [200.0, 200.0], [np.nan, 200.0], [150.0, 150.0]])
    start = np.array([[3.0, 200.0], [200.0, 396.0], [200.0, 200.0], [200.0, 200.0], [np.nan, 1.0]])
    result = lsm_match(image, image, pts, start)
    assert result.status.tolist() == [
        LsmStatus.OUT_OF_IMAGE,  # template patch crosses the left border
        LsmStatus.OUT_OF_IMAGE,  # search patch crosses the bottom border
        LsmStatus.CONVERGED,
        LsmStatus.OUT_OF_IMAGE,  # missing template point
        LsmStatus.OUT_OF_IMAGE,  # missing start
    ]
    assert_allclose(result.points[2], [200.0, 200.0], atol=1e-6)


def test_patch_drifting_out_of_the_search_image_is_out_of_image(scene):
    image, _ = scene
    search = image[:, :200]  # the 15x15 patch (and its gradient border) fits up to x = 191
    result = lsm_match(image, search, [[192.5, 200.0]], [[190.0, 200.0]])
    assert result.status.tolist() == [LsmStatus.OUT_OF_IMAGE]


def test_start_far_off_is_not_accepted_as_a_good_match(scene):
    image, _ = scene
    rng = np.random.default_rng(13)
    warped, matrix = warp(image, np.eye(2), (1.0, 1.0))
    template = image + rng.normal(0, NOISE, image.shape)
    search = warped + rng.normal(0, NOISE, image.shape)
    pts = grid_points()
    truth = apply(matrix, pts)
    angles = rng.uniform(0, 2 * np.pi, len(pts))
    start = truth + 20.0 * np.column_stack([np.cos(angles), np.sin(angles)])

    good = lsm_match(template, search, pts, truth + 0.5)
    far = lsm_match(template, search, pts, start)

    assert np.all(good.status == LsmStatus.CONVERGED)
    flagged_by_sigma0 = far.sigma0 > 3.0 * np.median(good.sigma0)
    assert np.all((far.status != LsmStatus.CONVERGED) | flagged_by_sigma0)
    assert np.sum(far.status == LsmStatus.DIVERGED) > len(pts) // 2
    # A tighter max_shift rejects even more.
    tight = lsm_match(template, search, pts, start, max_shift=2.0)
    assert np.sum(tight.status == LsmStatus.CONVERGED) <= np.sum(far.status == LsmStatus.CONVERGED)


def test_covariance_shrinks_with_more_texture():
    rng = np.random.default_rng(14)
    pts = grid_points()
    traces = []
    for contrast in (10.0, 40.0):
        image = texture(np.random.default_rng(15), contrast=contrast)
        warped, matrix = warp(image, np.eye(2), (0.5, 0.25))
        result = lsm_match(
            image + rng.normal(0, NOISE, image.shape),
            warped + rng.normal(0, NOISE, image.shape),
            pts,
            apply(matrix, pts) + 1.0,
        )
        assert np.all(result.status == LsmStatus.CONVERGED)
        traces.append(np.trace(result.cov_shift, axis1=1, axis2=2))
        # The covariance predicts the actual scatter (within interpolation bias).
        ratio = rms(result.points - apply(matrix, pts)) / np.sqrt(np.mean(traces[-1]))
        assert 0.5 < ratio < 3.0
    # Four times the contrast, same noise: a sixteenth of the variance from noise alone; less
    # in practice, as the interpolation error in sigma0 grows with the contrast.
    assert np.median(traces[1]) < np.median(traces[0]) / 4.0


def test_initial_affine_speeds_up_convergence(scene):
    image, _ = scene
    rng = np.random.default_rng(16)
    linear = np.array([[1.15, 0.08], [-0.06, 0.88]])
    warped, matrix = warp(image, linear, (2.0, 1.0))
    pts = grid_points()
    truth = apply(matrix, pts)
    template = image + rng.normal(0, NOISE, image.shape)
    search = warped + rng.normal(0, NOISE, image.shape)
    prior = np.array([0.0, *linear[0], 0.0, *linear[1]])
    plain = lsm_match(template, search, pts, truth + 1.0)
    primed = lsm_match(template, search, pts, truth + 1.0, initial_affine=prior)
    assert np.all(primed.status == LsmStatus.CONVERGED)
    assert rms(primed.points - truth) < 0.05
    assert primed.iterations.mean() < plain.iterations.mean()


def test_sample_bilinear_matches_linear_function():
    yy, xx = np.mgrid[0:20, 0:30]
    image = 3.0 * xx + 2.0 * yy + 1.0
    x = np.array([0.0, 0.5, 28.75, 29.0, -0.1, np.nan])
    y = np.array([0.0, 3.25, 19.0, 0.5, 1.0, 1.0])
    values, inside = sample_bilinear(image, x, y)
    assert inside.tolist() == [True, True, True, True, False, False]
    assert_allclose(values[:4], 3.0 * x[:4] + 2.0 * y[:4] + 1.0)
    assert np.isnan(values[4:]).all()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"template": np.zeros((5, 5, 3))}, "template"),
        ({"search": np.zeros(10)}, "search"),
        ({"template_pts": np.zeros((3, 3))}, "template_pts"),
        ({"initial_pts": np.zeros((2, 2))}, "initial_pts"),
        ({"half_size": 0}, "half_size"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": 0.0}, "tol"),
        ({"max_shift": -1.0}, "max_shift"),
        ({"initial_affine": np.zeros((3, 4))}, "initial_affine"),
        ({"weights": np.ones((5, 5))}, "weights"),
        ({"weights": -np.ones((15, 15))}, "weights"),
        ({"weights": np.full((15, 15), np.nan)}, "weights"),
        ({"weights": np.zeros((15, 15))}, "weights"),
        ({"weights": np.ones((2, 15, 15))}, "weights"),  # three points, two patches
        ({"weights": np.stack([np.ones((15, 15))] * 2 + [np.zeros((15, 15))])}, "weights"),
        ({"epipolar": np.zeros((2, 3)), "epipolar_weight": 1.0}, "epipolar"),
        ({"epipolar_weight": -1.0}, "epipolar_weight"),
        ({"epipolar_weight": np.nan}, "epipolar_weight"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, name):
    args = {
        "template": np.zeros((50, 50)),
        "search": np.zeros((50, 50)),
        "template_pts": np.full((3, 2), 25.0),
        "initial_pts": np.full((3, 2), 25.0),
    }
    args.update(kwargs)
    positional = [args.pop(k) for k in ("template", "search", "template_pts", "initial_pts")]
    with pytest.raises(ValueError, match=name):
        lsm_match(*positional, **args)


# -- per-point template stacks -----------------------------------------------------------------


def _tiles(image: np.ndarray, pts: np.ndarray, half: int = 20):
    """Crops (N, 2 half + 1, 2 half + 1) around the rounded points, and the points in each
    crop's own coordinates."""
    corners = np.round(pts).astype(int) - half
    stack = np.stack([image[y : y + 2 * half + 1, x : x + 2 * half + 1] for x, y in corners])
    return stack, pts - corners


@pytest.mark.parametrize("dtype", [np.float64, np.uint8])
def test_template_stack_gives_the_answers_of_separate_calls(scene, dtype):
    image, _ = scene
    rng = np.random.default_rng(21)
    warped, matrix = warp(image, np.array([[1.04, 0.03], [-0.02, 0.97]]), (1.5, -2.0))
    template = np.clip(image + rng.normal(0, NOISE, image.shape), 0, 255).astype(dtype)
    search = np.clip(warped + rng.normal(0, NOISE, image.shape), 0, 255).astype(dtype)
    # Whole-pixel and sub-pixel template points (the latter are resampled).
    pts = grid_points(n_side=5) + np.repeat([[0.0, 0.0], [0.3, -0.45]], [13, 12], axis=0)
    start = apply(matrix, pts) + rng.uniform(-1.5, 1.5, pts.shape)
    stack, local = _tiles(template, pts)

    together = lsm_match(stack, search, local, start)
    separate = [lsm_match(template, search, pts[i : i + 1], start[i : i + 1]) for i in range(25)]

    assert np.all(together.status == LsmStatus.CONVERGED)
    for name in ("points", "affine", "radiometric", "sigma0", "cov_shift", "status",
                 "iterations", "shape_held"):
        want = np.concatenate([getattr(r, name) for r in separate])
        assert_allclose(getattr(together, name), want, rtol=1e-9, atol=1e-9, err_msg=name)
    assert rms(together.points - apply(matrix, pts)) < 0.05


def test_template_stack_tiles_of_different_sources(scene):
    """Each point's template comes from its own image: here patches of two unrelated textures
    matched into a search image that holds both."""
    image, _ = scene
    other = texture(np.random.default_rng(22))
    rng = np.random.default_rng(23)
    search = np.hstack([image[:, :200], other[:, 200:]]) + rng.normal(0, NOISE, (SIZE, SIZE))
    pts = np.array([[60.0, 100.0], [150.0, 300.0], [260.0, 120.0], [330.0, 280.0]])
    sources = [image, image, other, other]
    stack = np.stack([s[int(y) - 20 : int(y) + 21, int(x) - 20 : int(x) + 21]
                      for s, (x, y) in zip(sources, pts, strict=True)])
    result = lsm_match(stack, search, np.full((4, 2), 20.0), pts + [1.2, -0.8])
    assert np.all(result.status == LsmStatus.CONVERGED)
    assert_allclose(result.points, pts, atol=0.1)


def test_template_stack_must_have_one_image_per_point():
    stack = np.zeros((3, 41, 41))
    with pytest.raises(ValueError, match="template"):
        lsm_match(stack, np.zeros((50, 50)), np.full((2, 2), 20.0), np.full((2, 2), 25.0))
    with pytest.raises(ValueError, match="template"):
        lsm_match(np.zeros((3, 1, 41)), np.zeros((50, 50)), np.full((3, 2), 0.0),
                  np.full((3, 2), 25.0))


# -- precision on randomly warped noisy texture --------------------------------------------------


def _warped_patches(image, n, rng, *, template_noise):
    """n patches of ``image``, each warped by its own random affine map (shifts ±3 px, scales
    ±10 %, shears ±5 %, Lanczos resampling) into its own tile of a mosaic, with noise of
    NOISE grey levels; template tiles as a stack; starts at the unwarped position."""
    half, side = 20, 41
    cols = int(np.ceil(np.sqrt(n)))
    mosaic = np.zeros((cols * side, cols * side))
    stack = np.empty((n, side, side))
    truth = np.empty((n, 2))
    start = np.empty((n, 2))
    centres = rng.integers(40, image.shape[0] - 40, (n, 2)).astype(float)
    for i, c in enumerate(centres):
        a = np.diag(1.0 + rng.uniform(-0.1, 0.1, 2)) + np.fliplr(np.diag(rng.uniform(-0.05, 0.05, 2)))
        q = half + rng.uniform(-3.0, 3.0, 2)
        tile = cv2.warpAffine(image, np.hstack([a, (q - a @ c)[:, None]]), (side, side),
                              flags=cv2.INTER_LANCZOS4)
        oy, ox = (i // cols) * side, (i % cols) * side
        mosaic[oy : oy + side, ox : ox + side] = tile + rng.normal(0, NOISE, tile.shape)
        x0, y0 = int(c[0]) - half, int(c[1]) - half
        stack[i] = image[y0 : y0 + side, x0 : x0 + side]
        if template_noise:
            stack[i] += rng.normal(0, NOISE, (side, side))
        truth[i] = q + (ox, oy)
        start[i] = (half + ox, half + oy)
    return stack, mosaic, np.full((n, 2), float(half)), start, truth


@pytest.mark.parametrize(("template_noise", "limit"), [(False, 0.03), (True, 0.04)])
def test_precision_on_randomly_warped_noisy_texture(template_noise, limit):
    from shared.body import noise_texture

    image = noise_texture(512, seed=3).astype(np.float64)
    rng = np.random.default_rng(24)
    stack, mosaic, local, start, truth = _warped_patches(image, 150, rng,
                                                         template_noise=template_noise)
    result = lsm_match(stack, mosaic, local, start)
    ok = result.ok
    assert ok.mean() > 0.97
    err = np.hypot(*(result.points[ok] - truth[ok]).T)
    assert np.sqrt(np.mean(err**2)) < limit
    assert err.max() < 0.2
    # The predicted shift std matches the scatter (noise-limited, little interpolation bias).
    predicted = np.sqrt(np.mean(np.trace(result.cov_shift[ok], axis1=1, axis2=2)))
    assert 0.7 < np.sqrt(np.mean(err**2)) / predicted < 1.4


# -- each status for its cause ---------------------------------------------------------------------


def test_each_status_appears_for_its_cause(scene):
    image, _ = scene
    rng = np.random.default_rng(25)
    template = image + rng.normal(0, NOISE, image.shape)
    template[20:80, 20:80] = 128.0  # flat
    search = image + rng.normal(0, NOISE, image.shape)
    pts = np.array([
        [200.0, 200.0],  # converged
        [200.0, 200.0],  # diverged: degenerate start shape (see initial_affine)
        [150.0, 250.0],  # diverged: started far off, walks beyond max_shift
        [50.0, 50.0],  # low texture
        [4.0, 200.0],  # out of image: template patch crosses the border
        [300.0, 300.0],  # out of image: search patch crosses the border
        [np.nan, 100.0],  # out of image: missing
    ])
    start = pts + [[0.7, -0.4], [0.5, 0.5], [6.0, 6.0], [0.5, 0.5], [0.5, 0.5], [0.0, 0.0],
                   [0.0, 0.0]]
    start[5] = (396.5, 300.0)
    init = np.full((7, 6), np.nan)
    init[1] = (0.0, 1.0, 1.0, 0.0, 1.0, 1.0)  # singular linear part
    result = lsm_match(template, search, pts, start, initial_affine=init, max_shift=3.0)
    assert result.status.tolist() == [
        LsmStatus.CONVERGED,
        LsmStatus.DIVERGED,
        LsmStatus.DIVERGED,
        LsmStatus.LOW_TEXTURE,
        LsmStatus.OUT_OF_IMAGE,
        LsmStatus.OUT_OF_IMAGE,
        LsmStatus.OUT_OF_IMAGE,
    ]
    assert_allclose(result.points[0], pts[0], atol=0.1)
    assert np.isnan(result.points[1:]).all()
    assert np.isnan(result.sigma0[1:]).all()
    assert result.iterations[3:5].tolist() == [0, 0]
    # The iteration cap: the first iteration adjusts only the shifts, so it cannot converge.
    capped = lsm_match(template, search, pts[:1], start[:1], max_iter=1)
    assert capped.status.tolist() == [LsmStatus.MAX_ITER]
    assert capped.iterations.tolist() == [1]
    assert np.isnan(capped.points).all()


def test_float32_uint8_and_float64_search_images_agree(scene):
    image, _ = scene
    rng = np.random.default_rng(26)
    warped, matrix = warp(image, np.array([[1.03, 0.0], [0.02, 0.98]]), (0.7, 1.2))
    template = np.rint(np.clip(image + rng.normal(0, NOISE, image.shape), 0, 255))
    search = np.rint(np.clip(warped + rng.normal(0, NOISE, image.shape), 0, 255))
    pts = grid_points(n_side=6)
    start = apply(matrix, pts) + 0.8
    want = lsm_match(template, search, pts, start)
    for t_dtype, s_dtype in [(np.uint8, np.uint8), (np.float32, np.float32), (np.int16, np.uint8)]:
        got = lsm_match(template.astype(t_dtype), search.astype(s_dtype), pts, start)
        assert_allclose(got.points, want.points, atol=1e-9)
        assert got.status.tolist() == want.status.tolist()
        # A single point (no float64 conversion of the search image) gives the same answer.
        one = lsm_match(template.astype(t_dtype), search.astype(s_dtype), pts[:1], start[:1])
        assert_allclose(one.points, want.points[:1], atol=1e-9)


# -- shape parameters the template does not determine ---------------------------------------------


def test_scale_across_straight_edges_is_held():
    """A corner of flat regions (an X-junction here, off the patch centre) fixes each edge's
    position and direction but the scale across it only through the edge's blur."""
    yy, xx = np.mgrid[0:120, 0:120].astype(float)
    board = 60.0 + 140.0 * ((xx < 63.3) ^ (yy < 57.6))
    board = gaussian_filter(board, 0.8)
    rng = np.random.default_rng(27)
    template = board + rng.normal(0, NOISE, board.shape)
    # The same board, shifted, with a different blur: a fitted scale would absorb the blur
    # difference and move the patch centre, 3 px from the corner.
    search = gaussian_filter(np.roll(board, (2, -1), axis=(0, 1)), 0.9)
    search += rng.normal(0, NOISE, board.shape)
    pts = np.array([[60.0, 60.0]])
    held = lsm_match(template, search, pts, pts + [-0.5, 1.5])
    assert held.shape_held.tolist() == [[True, False, False, True]]  # a1, b2: across the edges
    assert held.status.tolist() == [LsmStatus.CONVERGED]
    assert_allclose(held.affine[0, [1, 5]], [1.0, 1.0])
    assert_allclose(held.points[0], pts[0] + [-1.0, 2.0], atol=0.05)
    # Fitting them instead trades the blur for a large scale, and the point goes astray.
    free = lsm_match(template, search, pts, pts + [-0.5, 1.5], min_shape_extent=0.0)
    assert not free.shape_held.any()
    assert np.all(free.affine[0, [1, 5]] > 1.2)
    assert np.hypot(*(free.points[0] - pts[0] - [-1.0, 2.0])) > 1.0


def test_texture_holds_no_shape_parameter(scene):
    image, _ = scene
    pts = grid_points()
    result = lsm_match(image, image, pts, pts + 0.5)
    assert not result.shape_held.any()
    assert result.shape_held.shape == (len(pts), 4)


def test_min_shape_extent_must_be_non_negative():
    with pytest.raises(ValueError, match="min_shape_extent"):
        lsm_match(np.zeros((50, 50)), np.zeros((50, 50)), [[25.0, 25.0]], [[25.0, 25.0]],
                  min_shape_extent=-1.0)


def test_tracking_lsm_bench_reports_its_targets():
    """The bench `bapcast bench tracking` runs (quick): every issue-4 LSM target is reported."""
    from benchmarks.common import BenchReport
    from benchmarks.tracking_lsm import run_lsm

    rep = BenchReport("tracking")
    run_lsm(rep, seed=0, quick=True)
    names = {t["name"] for t in rep.targets}
    assert names == {
        "lsm_rms_shift_err_studio",
        "lsm_rms_shift_err_real",
        "lsm_vs_ecc_precision_ratio_studio",
        "lsm_vs_ecc_precision_ratio_real",
        "lsm_speedup_vs_ecc",
    }
    measures = {m["name"]: m["value"] for m in rep.measures}
    assert measures["lsm_patches_studio"] == 80
    assert all(f"lsm_us_per_match_n{n}" in measures for n in (1, 40, 100, 200))
    studio = next(t for t in rep.targets if t["name"] == "lsm_rms_shift_err_studio")
    assert studio["value"] < 0.05


# -- observation weights -----------------------------------------------------------------------


def test_unit_weights_give_the_unweighted_answer(scene):
    image, _ = scene
    moved, matrix = warp(image, np.array([[1.04, 0.02], [-0.03, 0.97]]), (1.2, -0.8))
    pts = grid_points()
    plain = lsm_match(image, moved, pts, apply(matrix, pts))
    for w in (np.ones((15, 15)), np.full((15, 15), 3.0)):
        weighted = lsm_match(image, moved, pts, apply(matrix, pts), weights=w)
        assert_allclose(weighted.points, plain.points, atol=1e-9)
        assert_allclose(weighted.sigma0, plain.sigma0, atol=1e-9)
        assert_allclose(weighted.cov_shift, plain.cov_shift, rtol=1e-9, atol=1e-15)


def test_weights_follow_the_surface_they_favour(scene):
    """A patch across the border of two surfaces: left of the point the texture moved by
    (+1.5, 0), right of it not (measured: 1.53 px weighted, 0.98 unweighted). Weight on the left half only recovers the left surface's
    shift; unit weights land between the two."""
    image, _ = scene
    moved, _ = warp(image, np.eye(2), (1.5, 0.0))
    search = image.copy()
    x0 = int(CENTRE[0])
    search[:, : x0 + 3] = moved[:, : x0 + 3]  # the left surface moved (and covers 1.5 px)
    pt = np.array([[CENTRE[0] - 0.0, CENTRE[1]]])
    left = np.zeros((15, 15))
    left[:, :7] = 1.0  # u < 0: left of the point
    w = lsm_match(image, search, pt, pt + (1.5, 0.0), weights=left, max_shift=4.0)
    plain = lsm_match(image, search, pt, pt + (0.7, 0.0), max_shift=4.0)
    assert w.status[0] == LsmStatus.CONVERGED
    assert abs(w.points[0, 0] - (pt[0, 0] + 1.5)) < 0.05
    assert abs(plain.points[0, 0] - (pt[0, 0] + 1.5)) > 0.3  # 0.98 px


def test_per_point_weights_give_the_answers_of_separate_calls(scene):
    """A stack of weights, one patch per point, answers as one call per point with its own
    weights (each patch scaled to mean 1 on its own)."""
    image, _ = scene
    moved, matrix = warp(image, np.array([[1.03, -0.02], [0.02, 0.98]]), (0.7, -1.1))
    pts = grid_points(5)
    rng = np.random.default_rng(3)
    stack = rng.uniform(0.0, 4.0, (len(pts), 15, 15))
    stack[1] = gaussian_weights(7, 3.0)
    stack[2, :, :7] = 0.0  # half a patch
    together = lsm_match(image, moved, pts, apply(matrix, pts), weights=stack)
    for k, p in enumerate(pts):
        alone = lsm_match(image, moved, p[None], apply(matrix, p[None]), weights=stack[k] * 5)
        assert together.status[k] == alone.status[0] == LsmStatus.CONVERGED
        assert_allclose(together.points[k], alone.points[0], atol=1e-9)
        assert_allclose(together.sigma0[k], alone.sigma0[0], rtol=1e-9)


def test_foreground_weights_follow_a_limb_over_a_still_backdrop(scene):
    """What the tracker's background plates are for: a textured limb covers the left of each
    patch (up to half a pixel right of the point) and moves by (2, -0.7) px over a textured
    backdrop that stays. Weights masked to the limb's pixels recover its shift (measured
    0.02 px); the same Gaussian weights without the mask are pulled towards the still
    backdrop (0.38-0.59 px)."""
    image, rng = scene
    backdrop = cv2.GaussianBlur(rng.uniform(0, 255, image.shape), (0, 0), 1.5)
    shift = np.array([2.0, -0.7])
    x = 200
    moved, _ = warp(image, np.eye(2), tuple(shift))
    frame0, frame1 = backdrop.copy(), backdrop.copy()
    frame0[:, : x + 1] = image[:, : x + 1]
    frame1[:, : x + 3] = moved[:, : x + 3]
    pts = np.array([[x, 120.0], [x, 200.0], [x, 280.0]])
    base = gaussian_weights(7, 4.0)
    mask = np.zeros((15, 15))
    mask[:, : 7 + 1] = 1.0  # the limb's pixels of frame 0's patch
    start = pts + shift * 0.5
    masked = lsm_match(frame0, frame1, pts, start, weights=np.stack([base * mask] * 3),
                       max_shift=4.0)
    plain = lsm_match(frame0, frame1, pts, start, weights=base, max_shift=4.0)
    assert np.all(masked.status == LsmStatus.CONVERGED)
    assert np.all(np.linalg.norm(masked.points - (pts + shift), axis=1) < 0.06)
    assert np.all(np.linalg.norm(plain.points - (pts + shift), axis=1) > 0.25)


def test_weighted_sigma0_estimates_the_noise(scene):
    """sigma0 is per unit weight: Gaussian-weighted matches of a noisy copy still estimate the
    noise's standard deviation (weights scaled to mean 1)."""
    image, rng = scene
    noisy = image + rng.normal(0.0, NOISE, image.shape)
    pts = grid_points(9)
    res = lsm_match(image, noisy, pts, pts + 0.3, weights=gaussian_weights(7, 3.0))
    assert np.all(res.status == LsmStatus.CONVERGED)
    assert 0.8 * NOISE < np.median(res.sigma0) < 1.2 * NOISE
    err = np.linalg.norm(res.points - pts, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.05


def test_gaussian_weights():
    g = gaussian_weights(7, 3.0)
    assert g.shape == (15, 15) and g[7, 7] == 1.0
    assert_allclose(g, g.T)
    assert g[7, 0] == pytest.approx(np.exp(-0.5 * (7 / 3.0) ** 2))
    for bad in ((0, 3.0), (7, 0.0), (7, np.nan)):
        with pytest.raises(ValueError):
            gaussian_weights(*bad)


def test_compile_kernels_compiles_the_one_specialisation_the_matcher_uses():
    # `make setup` compiles the kernel into numba's cache in a process of its own, so every
    # later process runs the same (cached) machine code; the matcher's inputs always reach it
    # as the same types, so one specialisation serves every call.
    from encoder.lsm import _lsm_kernel, compile_kernels, lsm_match

    seconds = compile_kernels()
    assert seconds >= 0 and len(_lsm_kernel.signatures) == 1
    img = np.random.default_rng(3).integers(0, 255, (60, 80), dtype=np.uint8)
    lsm_match(img.astype(np.float32), img, [[30.0, 30.0]], [[30.5, 29.5]])  # other dtypes
    lsm_match(img[None], img, [[30.0, 30.0]], [[30.5, 29.5]], weights=np.ones((15, 15)))
    assert len(_lsm_kernel.signatures) == 1


# -- the epipolar line as an observation -------------------------------------------------------


def _rows(points: np.ndarray) -> np.ndarray:
    """Lines (N, 3) ``0 x + 1 y - y_i = 0``: the image row through each point (the epipolar
    lines of a rig whose cameras stand in a row), scaled to show that any scale does."""
    return np.c_[np.zeros(len(points)), np.full(len(points), 3.0), -3.0 * points[:, 1]]


def test_epipolar_line_pins_the_shift_along_an_oblique_edge():
    """A patch whose texture runs along a 40-degree edge fixes the shift across the edge
    well and the shift along it poorly (the aperture problem): unconstrained, the match slides
    along the edge and so off in x; with the row it must lie on as an observation, the
    crossing of the edge and the row fixes it."""
    rng = np.random.default_rng(21)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(float)
    theta = np.deg2rad(40.0)
    across = xx * np.cos(theta) - yy * np.sin(theta)
    along = xx * np.sin(theta) + yy * np.cos(theta)
    # Strong structure across the edge, weak along it (just enough to pass the texture test).
    image = (128.0 + 50.0 * np.tanh(np.sin(2 * np.pi * across / 23.0) * 3.0)
             + 12.0 * np.sin(2 * np.pi * along / 31.0))
    shift = np.array([1.7, 0.0])  # along the row: a disparity
    search = cv2.warpAffine(image.astype(np.float32), np.float32([[1, 0, shift[0]], [0, 1, 0]]),
                            image.shape[::-1], flags=cv2.INTER_CUBIC).astype(float)
    template = image + rng.normal(0, NOISE, image.shape)
    search = search + rng.normal(0, NOISE, image.shape)
    pts = grid_points(n_side=6)
    start = pts + shift + rng.uniform(-1.0, 1.0, pts.shape)
    free = lsm_match(template, search, pts, start, radiometric=False)
    pinned = lsm_match(template, search, pts, start, radiometric=False,
                       epipolar=_rows(pts), epipolar_weight=1e6)
    assert free.ok.all() and pinned.ok.all()
    err_free = free.points - (pts + shift)
    err_pinned = pinned.points - (pts + shift)
    assert_allclose(pinned.points[:, 1], pts[:, 1], atol=1e-3)  # on the row
    assert np.sqrt(np.mean(err_pinned[:, 0] ** 2)) < 0.06
    # The free match slides along the edge, so it errs in x about as much as in y.
    assert np.sqrt(np.mean(err_free[:, 0] ** 2)) > 2 * np.sqrt(np.mean(err_pinned[:, 0] ** 2))
    # The shift's variance across the line shrinks to the constraint's (y), not along it.
    assert np.all(pinned.cov_shift[:, 1, 1] < 0.01 * free.cov_shift[:, 1, 1])


def test_epipolar_weight_sets_how_far_a_line_pulls_the_match(scene):
    """A line 0.5 px off the true match: a negligible weight leaves the image's answer, more
    weight pulls the match towards the line, and a strong one puts it there."""
    image, _ = scene
    shift = np.array([1.2, -0.8])
    search = warp(image, np.eye(2), shift)[0]
    pts = grid_points(n_side=4)
    true = pts + shift
    lines = _rows(true + [0.0, 0.5])
    start = true + 0.3
    free = lsm_match(image, search, pts, start)
    assert_allclose(free.points, true, atol=0.05)
    off = []
    for weight in (1e-3, 1e3, 1e5, 1e9):
        r = lsm_match(image, search, pts, start, epipolar=lines, epipolar_weight=weight)
        assert r.ok.all()
        off.append(float(np.mean(np.abs(r.points[:, 1] - (true[:, 1] + 0.5)))))
        if weight == 1e-3:
            # (The start goes onto the line: within the convergence tolerance of the free
            # match.)
            assert_allclose(r.points, free.points, atol=0.02)
    assert off[0] > 0.45 and off[-1] < 1e-4
    assert off[0] > off[1] > off[2] > off[3]
    # Held 0.5 px off the image's match, the patch no longer fits: sigma0 says so.
    assert np.all(r.sigma0 > 3 * free.sigma0)


def test_no_line_or_no_weight_is_the_unconstrained_match(scene):
    image, _ = scene
    search = warp(image, np.array([[1.05, 0.02], [-0.03, 0.97]]), (1.1, -2.0))[0]
    pts = grid_points(n_side=4)
    start = pts + (1.0, -1.5)
    free = lsm_match(image, search, pts, start)
    lines = _rows(pts)
    lines[::2] = np.nan  # every other point unconstrained
    for kwargs in ({"epipolar": lines, "epipolar_weight": 0.0},
                   {"epipolar": None, "epipolar_weight": 1e6}):
        same = lsm_match(image, search, pts, start, **kwargs)
        assert np.array_equal(same.affine, free.affine, equal_nan=True)
        assert np.array_equal(same.sigma0, free.sigma0, equal_nan=True)
    mixed = lsm_match(image, search, pts, start, epipolar=lines, epipolar_weight=1e6)
    assert np.array_equal(mixed.affine[::2], free.affine[::2], equal_nan=True)
    assert not np.allclose(mixed.points[1::2], free.points[1::2])
