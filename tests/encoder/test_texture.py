"""The BDP's texture taken from the cameras: known atlases rendered and taken back, occlusion,
and the studio's own texture found again from its views."""

import numpy as np
import pytest

from encoder.texture import (
    TEXTURE_SIZE,
    TextureAccumulator,
    atlas_map,
    capture_texture,
    encode_texture,
)
from protocol.bdp import decode_texture
from shared.body import build_body, noise_texture, skin, vertex_normals
from shared.camera import look_at
from shared.skeleton import DEFAULT_CENTRES, forward_kinematics

K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])


def _rest(body):
    J = len(DEFAULT_CENTRES)
    rots = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    pos, glob = forward_kinematics(rots, np.zeros(3), DEFAULT_CENTRES)
    return skin(body, pos, glob)


def _render_flat(atlas: np.ndarray, body, vertices, camera) -> np.ndarray:
    """The body wearing ``atlas``, drawn unlit (the texture's own grey values), over black."""
    from shared.render import Renderer, to_grey

    w, h = camera.size
    with Renderer(w, h, np.stack([atlas] * 3, -1)) as r:
        n = vertex_normals(vertices, body.faces, body.merge)
        r.set_body(vertices, body.faces, body.uv, n, np.ones((len(vertices), 4), np.float32))
        colour, depth = r.render(camera, flat=True)
    return np.where(depth > 0, to_grey(colour), 0).astype(np.uint8)


@pytest.fixture(scope="module")
def rest_body():
    body = build_body(DEFAULT_CENTRES)
    return body, _rest(body)


def test_atlas_map_covers_every_segment_tile(rest_body):
    """Each segment's tile holds texels (all 25 tiles minus the unused ones), barycentric
    coordinates are convex, and a texel's surface point lies on its segment's capsule: at the
    segment's radius from its axis."""
    body, _ = rest_body
    am = atlas_map(body, 160)
    assert set(np.unique(am.segment[am.covered])) == set(range(len(body.segments)))
    b = am.bary[am.covered]
    assert np.all(b >= 0) and np.allclose(b.sum(-1), 1)
    acc = TextureAccumulator(body, atlas=am)
    p, n = acc.texel_points(body.vertices)
    seg = am.segment[acc._rows, acc._cols]
    for k, s in enumerate(body.segments):
        if s.r_start != s.r_end:
            continue
        a = (s.end - s.start) / np.linalg.norm(s.end - s.start)
        q = p[seg == k] - s.start
        t = q @ a
        mid = (t > 0.1 * np.linalg.norm(s.end - s.start)) & (t < 0.9 * np.linalg.norm(s.end -
                                                                                     s.start))
        r = np.linalg.norm(q[mid] - t[mid, None] * a, axis=1)
        assert np.allclose(r, s.r_start, rtol=0.03), s.name  # chords of a 20-gon: < 1.3 %
    assert np.allclose(np.linalg.norm(n, axis=1), 1)


def test_a_rendered_atlas_is_taken_back(rest_body):
    """Render the body wearing a known atlas (unlit), take the texture back from the render
    with the same pose: the texels the camera saw are the atlas's (resampled twice)."""
    body, v = rest_body
    truth = noise_texture(TEXTURE_SIZE, seed=5, scales=(3.0, 6.0))
    cam = look_at("front", (0.0, 1.0, 3.6), (0.0, 0.9, 0.0), K=K, size=(640, 480))
    img = _render_flat(truth, body, v, cam)
    acc = TextureAccumulator(body)
    acc.add(v, [cam], [img])
    got = acc.image()
    seen = np.zeros(got.shape, bool)
    seen[acc._rows[acc.weight > 0], acc._cols[acc.weight > 0]] = True
    assert 0.2 < acc.seen_share < 0.5  # the front, not the back
    d = got[seen].astype(float) - truth[seen]
    assert np.median(np.abs(d)) < 4
    assert np.corrcoef(got[seen].astype(float), truth[seen].astype(float))[0, 1] > 0.9
    flipped = truth[::-1]  # the atlas's v runs up: the other way round matches nothing
    assert abs(np.corrcoef(got[seen].astype(float), flipped[seen].astype(float))[0, 1]) < 0.2
    # Unseen texels are filled (from seen neighbours, else their segment's mean), not black.
    filled = got[acc.atlas.covered & ~seen]
    assert filled.min() > 0 and abs(filled.mean() - truth.mean()) < 15
    # The margins between tiles carry the tiles' edges on (the renderer filters across).
    import cv2

    covered = acc.atlas.covered.astype(np.uint8)
    ring = (cv2.dilate(covered, np.ones((3, 3), np.uint8)) > 0) & ~acc.atlas.covered
    edge = cv2.dilate(got * covered, np.ones((3, 3), np.uint8))  # a covered neighbour's grey
    assert ring.sum() > 1000
    assert np.median(np.abs(got[ring].astype(int) - edge[ring])) < 25
    assert got[ring].std() > 10  # not one constant fill


def test_what_the_body_hides_is_not_sampled(rest_body):
    """Seen from the body's left, the right upper arm's inner side faces the camera but lies
    behind the torso: the depth test keeps it out; the left upper arm's outer side is seen."""
    body, v = rest_body
    cam = look_at("side", (3.0, 1.2, 0.0), (0.0, 1.1, 0.0), K=K, size=(640, 480))
    img = np.full((480, 640), 99, np.uint8)
    acc = TextureAccumulator(body)
    p, n = acc.texel_points(v)
    ray = cam.centre - p
    facing = np.einsum("ij,ij->i", n, ray) / np.linalg.norm(ray, axis=1) > 0.5
    acc.add(v, [cam], [img])
    seg = acc.atlas.segment[acc._rows, acc._cols]
    names = [s.name for s in body.segments]
    seen = acc.weight > 0
    left = (seg == names.index("l_upper_arm")) & facing
    right = (seg == names.index("r_upper_arm")) & facing
    assert left.sum() > 50 and right.sum() > 50
    assert seen[left].mean() > 0.9
    assert seen[right].mean() < 0.1
    got = acc.image()
    assert np.all(got[acc.atlas.covered] == 99)  # the grey seen, and filled in from it


def test_a_view_that_sees_the_body_in_part_or_not_at_all(rest_body):
    """The front buffer is worked out on the texels' box: a view that shows the body only at
    its image edge samples only what lands inside, and one that looks away samples nothing
    (and leaves the sums as they were)."""
    body, v = rest_body
    img = np.full((480, 640), 77, np.uint8)
    acc = TextureAccumulator(body)
    away = look_at("away", (0.0, 1.0, 3.0), (0.0, 1.0, 6.0), K=K, size=(640, 480))
    assert acc.add(v, [away], [img]) == 0 and not acc.weight.any()
    # The body 1.3 m to the side of the optical axis at 3 m: part of it in the image.
    edge = look_at("edge", (1.3, 1.0, 3.0), (1.3, 1.0, 0.0), K=K, size=(640, 480))
    n = acc.add(v, [edge], [img])
    p, _ = acc.texel_points(v)
    iu, iv = np.round(edge.project(p)).astype(int).T  # the pixel a texel lands on
    in_view = (iu >= 0) & (iu < 640) & (iv >= 0) & (iv < 480)
    assert 0 < n < in_view.sum()  # only front texels, and only those in the image
    assert not (acc.weight[~in_view] > 0).any()
    assert np.all(acc.image()[acc.atlas.covered] == 77)
    # The same as the front buffer over the whole image (the definition, spelled out).
    ref = _WholeImageFront(body, atlas=acc.atlas)
    box = TextureAccumulator(body, atlas=acc.atlas)
    shots = [(edge, img), (look_at("front", (0.2, 1.1, 3.5), (0.0, 1.0, 0.0), K=K,
                                   size=(640, 480)), noise_texture(640, seed=3)[:480])]
    for cam, im in shots:
        assert ref.add(v, [cam], [im]) == box.add(v, [cam], [im])
    assert np.array_equal(ref.weight, box.weight) and np.array_equal(ref.total, box.total)


class _WholeImageFront(TextureAccumulator):
    """The front buffer worked out over the whole image, pixel by splat offset."""

    def _front(self, camera, iu, iv, z, seg):
        from encoder.texture import SPLAT_PX

        w, h = camera.size
        zbuf = np.full((h, w), np.inf)
        np.minimum.at(zbuf, (iv, iu), z)
        sbuf = np.full((h, w), -1, np.int64)
        nearest = z <= zbuf[iv, iu]
        sbuf[iv[nearest], iu[nearest]] = seg[nearest]
        r = SPLAT_PX
        zp = np.pad(zbuf, r, constant_values=np.inf)
        sp = np.pad(sbuf, r, constant_values=-1)
        zf, sf = zbuf.copy(), sbuf.copy()
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if (dy or dx) and dy * dy + dx * dx <= r * r + r:
                    zs = zp[r + dy:r + dy + h, r + dx:r + dx + w]
                    closer = zs < zf
                    zf[closer] = zs[closer]
                    sf[closer] = sp[r + dy:r + dy + h, r + dx:r + dx + w][closer]
        return zf, sf, 0, 0


def test_the_studio_texture_is_found_from_its_views(studio16):
    """The studio's three views of the body in its true poses give back the studio's own
    texture (shaded by its lights) on the texels they saw."""
    import cv2

    from shared.skeleton import baps_to_pose_batch

    seq = studio16
    body = build_body(seq.centres)
    rots, trans = baps_to_pose_batch(seq.bap_values[:4])
    pos, glob = forward_kinematics(rots, trans * seq.config.subject_scale, seq.centres)
    assert np.allclose(pos, seq.joint_positions[:4])
    verts = [skin(body, pos[i], glob[i]) for i in range(4)]
    atlas, seen_share = capture_texture(body, verts, seq.rig.cameras, list(seq.images[:4]))
    truth = cv2.resize(noise_texture(1280, seed=seq.config.seed + 1), (TEXTURE_SIZE,) * 2,
                       interpolation=cv2.INTER_AREA)
    acc = TextureAccumulator(body)
    for vv, imgs in zip(verts, seq.images[:4]):
        acc.add(vv, seq.rig.cameras, imgs)
    seen = np.zeros(atlas.shape, bool)
    seen[acc._rows[acc.weight > 0], acc._cols[acc.weight > 0]] = True
    assert np.array_equal(acc.image(), atlas) and abs(acc.seen_share - seen_share) < 1e-12
    assert 0.2 < seen_share < 0.7
    corr = np.corrcoef(atlas[seen].astype(float), truth[seen].astype(float))[0, 1]
    assert corr > 0.7  # 0.82 (shading and the views' resolution blur the 1280 px texture)


@pytest.mark.parametrize("fmt, magic", [("webp", b"RIFF"), ("jpeg", b"\xff\xd8")])
def test_texture_round_trip_and_bad_input(rest_body, fmt, magic):
    atlas = noise_texture(64, seed=2)
    data = encode_texture(atlas, 90, fmt)
    assert data[:len(magic)] == magic
    back = decode_texture(data)
    assert back.shape == (64, 64) and np.abs(back.astype(int) - atlas).mean() < 3
    with pytest.raises(ValueError, match="uint8"):
        encode_texture(atlas.astype(float))
    with pytest.raises(ValueError, match="format"):
        encode_texture(atlas, 90, "png")
    with pytest.raises(ValueError, match="quality"):
        encode_texture(atlas, 0, fmt)
    with pytest.raises(ValueError, match="poses"):
        capture_texture(rest_body[0], [rest_body[1]], [], [])
