"""The decoder's picture: BDP body, in-place re-skinning, layered rendering, views, pipeline."""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from decoder.hub import FrameHub
from decoder.view import (
    ORBIT,
    BodyPoser,
    FramePipeline,
    Viewpoint,
    ViewSelector,
    body_textures,
    default_rig,
    fit_camera,
    orbit_camera,
)
from protocol.bap_table import BAP_BY_NAME, BAPS
from protocol.bdp import Bdp
from shared.body import SEGMENT_NAMES, body_normals, build_body, vertex_normals
from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX, JOINT_NAMES

TIMEOUT = 10.0
W, H = 320, 240


def _values(**named: float) -> np.ndarray:
    """BAP values (296,) in BAP units with the named ones set (radians are 1e-5 units)."""
    v = np.zeros(len(BAPS), np.int64)
    for name, value in named.items():
        v[BAP_BY_NAME[name].id - 1] = value
    return v


@pytest.fixture(scope="module")
def renderer():
    from shared.render import Renderer

    tex, floor, wall = body_textures()
    r = Renderer(W, H, tex, background_textures=(floor, wall), ambient=0.45)
    yield r
    r.close()


@pytest.fixture(scope="module")
def views() -> ViewSelector:
    return ViewSelector(default_rig(W, H), W, H)


# -- the body ------------------------------------------------------------------------------------


def test_bdp_sets_segment_lengths_of_one_mesh() -> None:
    """A BDP with 10 cm longer shanks: same topology, feet 10 cm lower relative to the knees."""
    centres = DEFAULT_CENTRES.copy()
    for side in ("l_", "r_"):
        centres[JOINT_INDEX[side + "ankle"], 1] -= 0.10
    bdp = Bdp(JOINT_NAMES, centres, height=1.8, name="tall shanks")
    default, custom = BodyPoser(), BodyPoser(bdp)
    assert np.array_equal(custom.body.faces, default.body.faces)  # one mesh, same topology
    assert custom.body.vertices.shape == default.body.vertices.shape
    seg = {s.name: k for k, s in enumerate(default.body.segments)}
    for body, drop in ((default.body, 0.0), (custom.body, 0.10)):
        shank = body.vertices[body.segment == seg["l_shank"]]
        knee = body.centres[JOINT_INDEX["l_knee"], 1]
        assert_allclose(knee - shank[:, 1].min(),
                        knee - DEFAULT_CENTRES[JOINT_INDEX["l_ankle"], 1] + drop
                        + default.body.segments[seg["l_shank"]].r_end, atol=2e-3)
    v, n = custom.pose(np.zeros(len(BAPS), np.int64))
    assert v.dtype == np.float32 and v.shape == custom.body.vertices.shape
    assert_allclose(v, custom.body.vertices, atol=1e-5)  # the rest pose
    assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_girths_scale_segment_radii() -> None:
    plain = build_body()
    thick = build_body(girths={"l_thigh": 1.5, "torso": 0.8})
    by_name = {s.name: s for s in plain.segments}
    for s in thick.segments:
        g = {"l_thigh": 1.5, "torso": 0.8}.get(s.name, 1.0)
        assert_allclose([s.r_start, s.r_end], [by_name[s.name].r_start * g,
                                               by_name[s.name].r_end * g])
    assert tuple(s.name for s in plain.segments) == SEGMENT_NAMES
    with pytest.raises(ValueError, match="unknown segment"):
        build_body(girths={"tail": 2.0})
    with pytest.raises(ValueError, match="girths"):
        build_body(girths={"head": 0.0})


def test_body_normals_equal_vertex_normals() -> None:
    body = build_body()
    rng = np.random.default_rng(3)
    v = body.vertices + rng.normal(0, 0.005, body.vertices.shape)
    assert_allclose(body_normals(body, v), vertex_normals(v, body.faces, body.merge), atol=1e-12)


# -- rendering: in place, layered, vertex-lit ----------------------------------------------------


def test_layers_composite_equal_one_pass_render(renderer, views) -> None:
    from shared.render import composite

    poser = BodyPoser()
    v, n = poser.pose(_values(l_shoulder_flexion=80_000, r_knee_flexion=60_000))
    renderer.set_body(v, poser.body.faces, poser.body.uv, n)
    for name in ("centre", "left"):
        views.select(name)
        cam = views.camera()
        one_pass, _ = renderer.render(cam, depth=False)
        layers = renderer.render_layers(cam)
        assert (layers[1] > 0).mean() > 0.02  # the body is in view
        assert np.array_equal(composite(*layers), one_pass)  # pixel for pixel
    views.select("centre")


def test_update_body_in_place_equals_set_body(renderer, views) -> None:
    poser = BodyPoser()
    cam = views.camera()
    v0, n0 = poser.pose(_values())
    v1, n1 = poser.pose(_values(l_elbow_flexion=120_000, sacroiliac_tilt=20_000))
    renderer.set_body(v0, poser.body.faces, poser.body.uv, n0)
    renderer.render(cam, depth=False)  # uploads the buffer
    buffer = renderer._body_prim._buffers[0]
    renderer.update_body(v1, n1)
    moved, _ = renderer.render(cam, depth=False)
    assert renderer._body_prim._buffers[0] == buffer  # the same buffer, rewritten
    meshes = [n for n in renderer.scene.mesh_nodes]
    assert len(meshes) == 3  # one body node (no node per segment), the floor and the wall
    renderer.set_body(v1, poser.body.faces, poser.body.uv, n1)
    fresh, _ = renderer.render(cam, depth=False)
    assert np.array_equal(moved, fresh)
    renderer.set_body(v0, poser.body.faces, poser.body.uv, n0)
    still, _ = renderer.render(cam, depth=False)
    assert np.abs(still.astype(int) - moved.astype(int)).max() > 50  # the pose did change
    with pytest.raises(ValueError, match="vertices"):
        renderer.update_body(v1[:10], n1[:10])


def test_vertex_lighting_matches_pbr_shader(renderer, views) -> None:
    from shared.render import composite

    poser = BodyPoser()
    v, n = poser.pose(_values(r_shoulder_abduct=50_000))
    cam = views.camera()
    renderer.set_body(v, poser.body.faces, poser.body.uv, n)
    pbr, _ = renderer.render(cam, depth=False)
    renderer.set_body(v, poser.body.faces, poser.body.uv, n, renderer.vertex_shade(n))
    layers = renderer.render_layers(cam, flat_body=True)
    lit = composite(*layers)
    body = layers[1] > 0
    diff = lit.astype(float) - pbr.astype(float)
    assert abs(diff[body].mean()) < 2.0  # grey levels, on the body
    assert np.abs(diff[body]).mean() < 3.0
    assert np.array_equal(lit[~body], pbr[~body])  # the background is untouched


# -- views ---------------------------------------------------------------------------------------


def test_default_rig_is_the_studios() -> None:
    from encoder.studio import StudioConfig, make_rig

    studio = make_rig(StudioConfig())
    ours = default_rig(640, 480)
    assert [c.name for c in ours.cameras] == [c.name for c in studio.cameras]
    for a, b in zip(ours.cameras, studio.cameras, strict=True):
        assert_allclose(a.K, b.K)
        assert_allclose(a.R, b.R, atol=1e-12)
        assert_allclose(a.t, b.t, atol=1e-12)


def test_fit_camera_scales_pixels() -> None:
    cam = default_rig(640, 480).cameras[0]
    half = fit_camera(cam, 320, 240)
    pts = np.array([[0.1, 1.2, 0.3], [-0.4, 0.2, -0.5]])
    # pixel centres at integers: x' = (x + 0.5) / 2 - 0.5
    assert_allclose(half.project(pts), (cam.project(pts) + 0.5) / 2 - 0.5, atol=1e-9)


def test_orbit_camera_geometry() -> None:
    front = orbit_camera(0, 0, 4, width=W, height=H)
    assert_allclose(front.centre, [0, 0.9, 4], atol=1e-12)
    assert_allclose(front.project(np.array([[0.0, 0.9, 0.0]])), [[(W - 1) / 2, (H - 1) / 2]],
                    atol=1e-9)
    side = orbit_camera(90, 30, 2, width=W, height=H)
    assert_allclose(side.centre, [2 * np.cos(np.radians(30)), 0.9 + 1.0, 0], atol=1e-12)


def test_view_selector(views) -> None:
    assert views.names == ("left", "centre", "right", ORBIT)
    assert views.current == Viewpoint("centre")
    views.select("right")
    assert views.camera().name == "right" and views.camera().size == (W, H)
    views.select(ORBIT, azimuth_deg=180, elevation_deg=0, distance_m=3)
    assert_allclose(views.camera().centre, [0, 0.9, -3], atol=1e-12)
    with pytest.raises(ValueError, match="view must be one of"):
        views.select("top")
    with pytest.raises(ValueError, match="elevation_deg"):
        views.select(ORBIT, elevation_deg=90.5)
    assert views.current.name == ORBIT  # unchanged
    views.select("centre")
    with pytest.raises(ValueError, match="view must be"):
        ViewSelector(default_rig(W, H), W, H, initial="nope")


# -- the pipeline --------------------------------------------------------------------------------


def _decode(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


def test_pipeline_renders_off_thread_and_follows_the_view(views) -> None:
    hub = FrameHub()
    threads = []

    def publish(jpeg, **kw):
        threads.append(threading.current_thread().name)
        return hub.publish(jpeg, **kw)

    views.select("centre")
    with FramePipeline(publish, views) as pipe:
        pose = _values(l_shoulder_abduct=60_000)
        got = {}
        for name in ("left", "right", ORBIT):
            if name == ORBIT:
                views.select(ORBIT, azimuth_deg=180, elevation_deg=5, distance_m=4)
            else:
                views.select(name)
            seq = hub.seq
            assert pipe.submit(pose, frame_index=len(got), pts_us=0, capture_time=time.time())
            frame = hub.wait_next_blocking(seq, timeout=TIMEOUT)
            assert frame is not None and frame.capture_time is not None
            got[name] = _decode(frame.jpeg)
            assert got[name].shape == (H, W, 3)
    assert set(threads) == {"decoder-jpeg"}  # JPEG off the caller's and the render thread
    d = {k: np.abs(got[k].astype(int) - got["left"].astype(int)).mean() for k in got}
    assert d["right"] > 3 and d[ORBIT] > 3  # every view is a different picture
    # From behind (orbit azimuth 180) there is no back wall: the top rows are empty (black).
    assert got[ORBIT][:20].mean() < 5 and got["left"][:20].mean() > 40
    views.select("centre")


def test_pipeline_drops_frames_a_slow_stage_cannot_take(views) -> None:
    """While the JPEG stage is blocked, poses are dropped (only the newest is kept), never
    queued; once it is free again the newest pose is the one published. (Of the poses sent
    while it was blocked, at most the two in flight, one rendered and one rendering, are
    published; how many copies of the last pose the loop below sends before the hub shows it
    depends on the machine's speed, so those are not counted.)"""
    hub = FrameHub()
    gate = threading.Event()
    entered = threading.Event()
    published: list[int] = []

    def publish(jpeg, **kw):
        entered.set()
        gate.wait(TIMEOUT)
        published.append(kw["frame_index"])
        return hub.publish(jpeg, **kw)

    with FramePipeline(publish, views) as pipe:
        pipe.submit(_values(), frame_index=0, pts_us=0)
        assert entered.wait(TIMEOUT)  # the JPEG thread is now stuck in publish
        for i in range(1, 31):
            pipe.submit(_values(l_elbow_flexion=i * 3000), frame_index=i, pts_us=i)
        deadline = time.monotonic() + TIMEOUT
        while pipe.counters()["rendered"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        gate.set()
        while hub.latest() is None or hub.latest().frame_index != 30:
            assert time.monotonic() < deadline, pipe.counters()
            pipe.submit(_values(l_elbow_flexion=90_000), frame_index=30, pts_us=30)
            hub.wait_next_blocking(hub.seq, timeout=0.5)
    # Read after close has joined the threads: the JPEG thread counts a frame only after the
    # hub has it, so a read inside the block can fall between the two.
    counters = pipe.counters()
    assert published[0] == 0 and published.count(30) >= 1
    assert len([i for i in published if 0 < i < 30]) <= 2  # of the 29 sent while blocked
    assert counters["published"] == len(published)
    assert counters["dropped_before_render"] + counters["dropped_before_jpeg"] >= 25
    assert hub.stats.snapshot()["frames_published"] == counters["published"]


def test_pipeline_validates(views) -> None:
    with pytest.raises(TypeError, match="views"):
        FramePipeline(print, object())
    with pytest.raises(ValueError, match="jpeg_quality"):
        FramePipeline(print, views, jpeg_quality=0)
    with pytest.raises(ValueError, match="lighting"):
        FramePipeline(print, views, lighting="raytraced")


def test_pipeline_takes_a_new_body_and_texture(views) -> None:
    """set_bdp mid-stream: a 15 % taller body with thicker thighs and a red texture; the
    renderer swaps mesh (new uv) and texture between two frames. Known answer: the red
    silhouette's top row is where the camera projects the new body's highest vertex."""
    hub = FrameHub()
    views.select("centre")
    cam = views.camera()

    def frame(pipe, i):
        seq = hub.seq
        pipe.submit(_values(), frame_index=i, pts_us=i)
        got = hub.wait_next_blocking(seq, timeout=TIMEOUT)
        assert got is not None and got.frame_index == i
        return _decode(got.jpeg)

    def top_row(body) -> float:
        return cam.project(body.vertices[[np.argmax(body.vertices[:, 1])]])[0, 1]

    centres = DEFAULT_CENTRES.copy()
    centres[:, 1] *= 1.15
    tall = Bdp(JOINT_NAMES, centres)
    red = np.zeros((64, 64, 3), np.uint8)
    red[..., 0] = 230
    with FramePipeline(hub.publish, views) as pipe:
        frame(pipe, 0)
        pipe.set_bdp(tall, girths={"l_thigh": 1.6}, texture=red)
        after = frame(pipe, 1).astype(int)
    redness = after[..., 2] - np.maximum(after[..., 1], after[..., 0])  # BGR
    rows = np.flatnonzero((redness > 60).any(axis=1))
    assert rows.size > 50
    new_top, old_top = top_row(BodyPoser(tall).body), top_row(BodyPoser().body)
    assert old_top - new_top > 15  # the test can tell the two bodies apart
    assert abs(rows.min() - new_top) <= 3


def test_background_layers_are_kept_per_camera_and_follow_the_planes(renderer, views) -> None:
    """The background layer is cached per camera (the studio alternates three) and drawn again
    when a plane is added, moved or removed: the composite stays the one-pass render."""
    from shared.render import composite

    poser = BodyPoser()
    v, n = poser.pose(_values(r_knee_flexion=30_000))
    renderer.set_body(v, poser.body.faces, poser.body.uv, n)
    cams = []
    for name in ("centre", "left", "right"):
        views.select(name)
        cams.append(views.camera())
    views.select("centre")
    plain = [renderer.render_layers(cam)[2].copy() for cam in cams]
    for cam in cams[::-1] + cams:  # from the cache, in any order
        assert np.array_equal(composite(*renderer.render_layers(cam)),
                              renderer.render(cam, depth=False)[0])
    pose = np.eye(4)
    pose[:3, 3] = (0.4, 0.6, 0.6)  # beside the body, nearer the cameras
    board = np.tile(np.array([[0, 255], [255, 0]], np.uint8).repeat(8, 0).repeat(8, 1), (4, 4))
    renderer.set_plane("board", board, (0.0, 0.0, 0.4, 0.4), pose)
    try:
        for step in range(2):
            layers = renderer.render_layers(cams[0])
            assert not np.array_equal(layers[2], plain[0])  # the plane is in the background
            assert np.array_equal(composite(*layers), renderer.render(cams[0], depth=False)[0])
            pose[:3, 3] += (0.1, 0.0, 0.0)
            renderer.set_plane("board", pose=pose)  # moved
    finally:
        renderer.remove_plane("board")
    assert np.array_equal(renderer.render_layers(cams[0])[2], plain[0])


def test_shader_programs_are_compiled_once(renderer, views) -> None:
    """pyrender's program cache missed on every draw on OSMesa (a program compiled and leaked
    per primitive per frame); the renderer's stable cache compiles each program once."""
    poser = BodyPoser()
    v, n = poser.pose(_values())
    renderer.set_body(v, poser.body.faces, poser.body.uv, n)
    cache = renderer._renderer._renderer._program_cache._program_cache
    renderer.render(views.camera())
    renderer.render_layers(views.camera())
    compiled = len(cache)
    for _ in range(10):
        renderer.render(views.camera())
        renderer.render_layers(views.camera())
    assert len(cache) == compiled <= 4


def test_pipeline_draws_a_bdp_texture_unlit(views) -> None:
    """A BDP carrying a texture (taken from cameras, the light in it) is drawn unlit: a
    uniform grey atlas comes out that grey on every body pixel, shaded side or not. A later
    BDP without one gives the decoder's own cloth back, lit (its pixels vary and are tinted)."""
    hub = FrameHub()
    views.select("centre")
    _ok, jpg = cv2.imencode(".jpg", np.full((64, 64), 200, np.uint8),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
    textured = Bdp(JOINT_NAMES, DEFAULT_CENTRES, texture=jpg.tobytes())
    plain = Bdp(JOINT_NAMES, DEFAULT_CENTRES)

    def frame(pipe, i):
        seq = hub.seq
        pipe.submit(_values(), frame_index=i, pts_us=i)
        got = hub.wait_next_blocking(seq, timeout=TIMEOUT)
        assert got is not None and got.frame_index == i
        return _decode(got.jpeg).astype(int)

    with FramePipeline(hub.publish, views, jpeg_quality=95) as pipe:
        before = frame(pipe, 0)
        pipe.set_bdp(textured)
        grey = frame(pipe, 1)
        pipe.set_bdp(plain)
        after = frame(pipe, 2)
    body = np.abs(grey - before).sum(axis=2) > 30  # where the body changed colour
    assert body.sum() > 2000
    inner = cv2.erode(body.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    px = grey[inner]
    assert np.median(np.abs(px - 200)) <= 2 and np.percentile(np.abs(px - 200), 95) <= 6
    assert np.abs(px[:, 0] - px[:, 2]).max() <= 6  # grey, not the cloth's tint
    assert np.abs(after - before).mean() < 0.5  # the decoder's cloth again
