"""Known answers for the BDP message and the Zenoh key expressions."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from numpy.testing import assert_allclose

from protocol.bdp import MAX_JOINTS, Bdp
from protocol.keys import (
    all_bap_keys,
    all_bdp_keys,
    bap_key,
    bdp_key,
    parse_key,
    validate_stream,
)
from shared.errors import BitstreamError
from tests.protocol.streams import refix_crc

# A few H-Anim 200x LOA3 default centres (metres), right side mirrored.
JOINTS = ("HumanoidRoot", "sacroiliac", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee",
          "r_ankle", "vl5", "vt1", "skullbase", "l_shoulder", "l_elbow", "l_wrist")
CENTRES = np.array([
    [0.0, 0.824, 0.0277], [0.0, 0.9149, 0.0016], [0.0961, 0.9124, -0.0001],
    [0.104, 0.4867, 0.0308], [0.1101, 0.0656, -0.0736], [-0.0961, 0.9124, -0.0001],
    [-0.104, 0.4867, 0.0308], [-0.1101, 0.0656, -0.0736], [0.0028, 1.0568, -0.0776],
    [0.0065, 1.4951, -0.0387], [0.0044, 1.6209, 0.0236], [0.2029, 1.4376, -0.0387],
    [0.2014, 1.1357, -0.0682], [0.1984, 0.8663, -0.0583],
])


@pytest.mark.parametrize(("height", "name"), [(1.7504, "H-Anim default"), (None, ""),
                                              (1.62, "Zoë ✓")])
def test_bdp_round_trip(height, name):
    bdp = Bdp(JOINTS, CENTRES, height=height, name=name)
    data = bdp.to_bytes()
    assert data[:4] == b"BDP\x01"
    back = Bdp.from_bytes(data)
    assert back == bdp
    assert back.joint_names == JOINTS and back.height == height and back.name == name
    assert_allclose(back.centres, CENTRES, rtol=0, atol=1e-12)
    assert_allclose(back.centre("l_knee"), [0.104, 0.4867, 0.0308], rtol=0, atol=1e-12)


def test_bdp_size_known_answer():
    bdp = Bdp(("HumanoidRoot",), [[0.0, 0.824, 0.0277]], height=1.75, name="ab")
    # magic+version 4, flags 1, name 1+2, height 8, count 2, joint 1+12, centres 24, crc 2
    assert len(bdp.to_bytes()) == 4 + 1 + 3 + 8 + 2 + 13 + 24 + 2


def test_bdp_validation():
    with pytest.raises(ValueError, match="centres"):
        Bdp(JOINTS, CENTRES[:-1])
    with pytest.raises(ValueError, match="centres"):
        Bdp(JOINTS, np.full_like(CENTRES, np.nan))
    with pytest.raises(ValueError, match="joint_names"):
        Bdp(("l_hip", "l_hip"), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="joint_names"):
        Bdp(("bad name",), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="joint_names"):
        Bdp((), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="joint_names"):
        Bdp(tuple(f"j{i}" for i in range(MAX_JOINTS + 1)), np.zeros((MAX_JOINTS + 1, 3)))
    with pytest.raises(ValueError, match="height"):
        Bdp(JOINTS, CENTRES, height=-1.0)
    with pytest.raises(ValueError, match="name"):
        Bdp(JOINTS, CENTRES, name="x" * 300)
    with pytest.raises(ValueError, match="joint"):
        Bdp(JOINTS, CENTRES).centre("l_pinky3")


def test_bdp_corrupt_input_raises_only_bitstream_error():
    rng = np.random.default_rng(0)
    data = Bdp(JOINTS, CENTRES, height=1.75, name="body").to_bytes()
    raised = 0
    cases = 2000
    for k in range(cases):
        kind = k % 4
        if kind == 0:
            bad = bytearray(data)
            bit = rng.integers(len(bad) * 8)
            bad[bit // 8] ^= 1 << (bit % 8)
        elif kind == 1:
            bad = data[:rng.integers(len(data))]
        elif kind == 2:
            bad = rng.bytes(int(rng.integers(0, 200)))
        else:  # checksum fixed up: the parser itself must hold
            bad = bytearray(data)
            for bit in rng.integers(32, len(bad) * 8 - 16, size=2):
                bad[bit // 8] ^= 1 << (bit % 8)
            bad = refix_crc(bytes(bad))
        try:
            Bdp.from_bytes(bytes(bad))
        except BitstreamError:
            raised += 1
    assert raised > cases * 0.7
    with pytest.raises(BitstreamError):
        Bdp.from_bytes(b"BDP\x02" + data[4:])
    with pytest.raises(BitstreamError):
        Bdp.from_bytes(bytes(10**6))
    with pytest.raises(BitstreamError):
        Bdp.from_bytes("BDP")  # type: ignore[arg-type]


def test_bdp_girths_round_trip_and_known_layout():
    plain = Bdp(JOINTS, CENTRES, height=1.75, name="body")
    with_g = Bdp(JOINTS, CENTRES, height=1.75, name="body",
                 girths={"l_thigh": 1.25, "head": 0.9})
    data = with_g.to_bytes()
    back = Bdp.from_bytes(data)
    assert back == with_g and back != plain
    # Sorted by segment name, stored as float32.
    assert back.girths == (("head", float(np.float32(0.9))), ("l_thigh", 1.25))
    assert back.girth_map() == {"head": float(np.float32(0.9)), "l_thigh": 1.25}
    # Flag bit 1; after the centres: count, then per segment its name and a float32.
    assert data[4] == 0x03
    tail = bytes([2, 4]) + b"head" + struct.pack(">f", 0.9) + bytes([7]) + b"l_thigh" \
        + struct.pack(">f", 1.25)
    assert data[-2 - len(tail):-2] == tail
    assert len(data) == len(plain.to_bytes()) + len(tail)
    # A message without girths reads as before (None), and corrupt girths are bitstream errors.
    assert Bdp.from_bytes(plain.to_bytes()).girths is None
    bad = bytearray(data)
    bad[-2 - len(tail)] = 0  # zero girths
    with pytest.raises(BitstreamError, match="girth count"):
        Bdp.from_bytes(refix_crc(bytes(bad)))
    with pytest.raises(ValueError, match="0.1..10"):
        Bdp(JOINTS, CENTRES, girths={"head": 50.0})
    with pytest.raises(ValueError, match="segment name"):
        Bdp(JOINTS, CENTRES, girths={"bad name": 1.0})


def test_decoder_body_takes_the_bdp_girths():
    from decoder.view import BodyPoser
    from shared.skeleton import DEFAULT_CENTRES, JOINT_NAMES

    def radius(poser, seg):
        return next(s for s in poser.body.segments if s.name == seg).r_start

    generic = BodyPoser(Bdp(tuple(JOINT_NAMES), DEFAULT_CENTRES))
    thick = BodyPoser(Bdp(tuple(JOINT_NAMES), DEFAULT_CENTRES, girths={"l_thigh": 1.5,
                                                                        "not_a_segment": 2.0}))
    assert radius(thick, "l_thigh") == pytest.approx(1.5 * radius(generic, "l_thigh"))
    assert radius(thick, "r_thigh") == pytest.approx(radius(generic, "r_thigh"))


# --- Zenoh key expressions -------------------------------------------------------------------

def test_keys_known_answers():
    assert bap_key("studio") == "bapcast/studio/bap"
    assert bdp_key("cam-rig_2.a") == "bapcast/cam-rig_2.a/bdp"
    assert all_bap_keys() == "bapcast/*/bap" and all_bdp_keys() == "bapcast/*/bdp"
    assert parse_key("bapcast/studio/bap") == ("studio", "bap")
    assert parse_key(bdp_key("x1")) == ("x1", "bdp")
    assert validate_stream("A9") == "A9"


@pytest.mark.parametrize("stream", ["", "a/b", "*", "a*", "$x", "-lead", "x" * 65, "a b", 3])
def test_keys_reject_bad_stream(stream):
    with pytest.raises(ValueError, match="stream"):
        bap_key(stream)


@pytest.mark.parametrize("key", ["bapcast/studio", "other/studio/bap", "bapcast/*/bap",
                                 "bapcast/studio/video", "bapcast/a/b/bap"])
def test_parse_key_rejects_foreign_keys(key):
    with pytest.raises(ValueError, match="key"):
        parse_key(key)


def _jpeg(width: int = 48, height: int = 32) -> bytes:
    import cv2

    img = (np.arange(width * height) % 251).astype(np.uint8).reshape(height, width)
    ok, data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return data.tobytes()


def test_bdp_texture_round_trip_and_known_layout():
    """Flag bit 2, then after the girths: format 1 (JPEG), a 4-byte length, the JPEG."""
    from protocol.bdp import MAX_TEXTURE_BYTES, decode_texture

    jpg = _jpeg()
    plain = Bdp(JOINTS, CENTRES, height=1.75, name="body", girths={"head": 0.9})
    tex = Bdp(JOINTS, CENTRES, height=1.75, name="body", girths={"head": 0.9}, texture=jpg)
    data = tex.to_bytes()
    back = Bdp.from_bytes(data)
    assert back == tex and back != plain and hash(back) == hash(tex)
    assert data[4] == 0x07
    tail = bytes([1]) + struct.pack(">I", len(jpg)) + jpg
    assert data[-2 - len(tail):-2] == tail
    assert len(data) == len(plain.to_bytes()) + len(tail)
    assert back.texture_image().shape == (32, 48) and plain.texture_image() is None
    assert np.array_equal(back.texture_image(), decode_texture(jpg))
    # Malformed textures: in the constructor ValueError, on the wire BitstreamError.
    with pytest.raises(ValueError, match="not a WebP or a JPEG"):
        Bdp(JOINTS, CENTRES, texture=b"PNG\x00" * 10)
    with pytest.raises(TypeError, match="WebP or JPEG bytes"):
        Bdp(JOINTS, CENTRES, texture="x")  # type: ignore[arg-type]
    start = len(data) - 2 - len(tail)
    for offset, value, match in ((0, b"\x02", "texture format"),
                                 (1, bytes(4), "texture of 0 bytes"),
                                 (1 + 4 + 2, b"\x00", "frame header")):
        bad = bytearray(data)
        bad[start + offset:start + offset + len(value)] = value
        with pytest.raises(BitstreamError, match=match):
            Bdp.from_bytes(refix_crc(bytes(bad)))
    bad = bytearray(data)
    bad[start + 1:start + 5] = struct.pack(">I", MAX_TEXTURE_BYTES + 1)
    with pytest.raises(BitstreamError, match="texture of"):
        Bdp.from_bytes(refix_crc(bytes(bad)))
    # A JPEG whose frame header declares 9000 px is refused before it is decoded.
    import cv2

    huge = bytearray(jpg)
    sof = next(i for i in range(2, len(huge) - 1) if huge[i] == 0xFF and huge[i + 1] == 0xC0)
    huge[sof + 5:sof + 7] = (9000).to_bytes(2, "big")
    with pytest.raises(BitstreamError, match="9000"):
        decode_texture(bytes(huge))
    assert cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE) is not None


def _webp(width: int = 48, height: int = 32, quality: int = 70) -> bytes:
    import cv2

    img = (np.arange(width * height) % 251).astype(np.uint8).reshape(height, width)
    ok, data = cv2.imencode(".webp", img, [cv2.IMWRITE_WEBP_QUALITY, quality])
    assert ok
    return data.tobytes()


def test_bdp_webp_texture_round_trip_known_layout_and_bad_headers():
    """Format 2: a lossy WebP file (RIFF, one VP8 key frame), its size read from the frame
    header before it is decoded; the format byte must match the bytes."""
    from protocol.bdp import TEXTURE_WEBP, decode_texture, texture_format

    webp = _webp()
    assert texture_format(webp) == TEXTURE_WEBP and texture_format(_jpeg()) == 1
    tex = Bdp(JOINTS, CENTRES, name="body", texture=webp)
    data = tex.to_bytes()
    back = Bdp.from_bytes(data)
    assert back == tex and back.texture == webp
    tail = bytes([2]) + struct.pack(">I", len(webp)) + webp
    assert data[-2 - len(tail):-2] == tail
    img = back.texture_image()
    ramp = (np.arange(48 * 32) % 251).reshape(32, 48)
    assert img.shape == (32, 48) and np.abs(img.astype(int) - ramp).mean() < 8
    # The format byte says JPEG but the bytes are a WebP (and the reverse).
    start = len(data) - 2 - len(tail)
    bad = bytearray(data)
    bad[start] = 1
    with pytest.raises(BitstreamError, match="format 1 does not match"):
        Bdp.from_bytes(refix_crc(bytes(bad)))
    jpg_data = Bdp(JOINTS, CENTRES, name="body", texture=_jpeg()).to_bytes()
    bad = bytearray(jpg_data)
    bad[len(jpg_data) - 2 - len(_jpeg()) - 5] = 2
    with pytest.raises(BitstreamError, match="format 2 does not match"):
        Bdp.from_bytes(refix_crc(bytes(bad)))

    def broken(offset: int, value: bytes) -> bytes:
        out = bytearray(webp)
        out[offset:offset + len(value)] = value
        return bytes(out)

    for blob, match in ((webp[:20], "too short"),
                        (webp + b"\x00\x00", "RIFF size"),
                        (broken(12, b"VP8L"), "not a lossy VP8"),
                        (broken(16, (len(webp)).to_bytes(4, "little")), "does not fit"),
                        (broken(20, bytes([webp[20] | 1])), "key frame"),
                        (broken(23, b"\x00\x00\x00"), "key frame"),
                        (broken(26, (9000).to_bytes(2, "little")), "9000x32"),
                        (broken(28, (4).to_bytes(2, "little")), "48x4")):
        with pytest.raises(BitstreamError, match=match):
            decode_texture(blob)


@pytest.mark.parametrize("fmt", ["jpeg", "webp"])
def test_bdp_with_texture_corrupt_input_raises_only_bitstream_error(fmt):
    rng = np.random.default_rng(1)
    texture = _jpeg() if fmt == "jpeg" else _webp(64, 64)
    data = Bdp(JOINTS, CENTRES, name="body", texture=texture).to_bytes()
    for k in range(600):
        bad = bytearray(data)
        if k % 2:
            bad = bad[:rng.integers(len(bad))]
        else:  # checksum fixed up: the texture's own checks must hold
            for bit in rng.integers(8 * (len(bad) - 400), len(bad) * 8 - 16, size=3):
                bad[bit // 8] ^= 1 << (bit % 8)
            bad = bytearray(refix_crc(bytes(bad)))
        try:
            Bdp.from_bytes(bytes(bad))
        except BitstreamError:
            pass
