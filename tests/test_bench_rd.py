"""`bapcast bench rd`: the smoke run's JSON schema, and known answers of its measures."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from benchmarks import rd


def test_psnr_and_ssim_known_answers():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (48, 64)).astype(np.uint8)
    assert rd.psnr(a, a) == math.inf
    assert_allclose(rd.ssim(a, a), 1.0, atol=1e-12)
    b = a.astype(int)
    b[::2] += 10  # half the pixels off by 10: MSE 50
    b = np.clip(b, 0, 255).astype(np.uint8)
    mse = np.mean((a.astype(float) - b) ** 2)
    assert_allclose(rd.psnr(a, b), 10 * np.log10(255**2 / mse), rtol=1e-12)
    flat = np.full_like(a, 128)
    assert rd.ssim(a, flat) < 0.1 < rd.ssim(a, b) < 1.0


def test_crossing_interpolates_in_log_rate_and_states_bounds():
    pts = [{"bitrate_bps": 1e4, "psnr_db": 20.0}, {"bitrate_bps": 1e6, "psnr_db": 40.0}]
    c = rd._crossing(pts, 30.0)
    assert c["bound"] == "=" and c["bitrate_bps"] == pytest.approx(1e5, rel=1e-9)
    assert rd._crossing(pts, 10.0) == {"bitrate_bps": 1e4, "bound": "<="}
    assert rd._crossing(pts, 50.0) == {"bitrate_bps": 1e6, "bound": ">"}


def test_mode_ratio_at_equal_mpjpe():
    own = [{"mpjpe_codec_mm": e, "bitrate_bps": 1000 / e} for e in (1.0, 5.0, 30.0)]
    half = [{"mpjpe_codec_mm": p["mpjpe_codec_mm"], "bitrate_bps": 2 * p["bitrate_bps"]}
            for p in own]
    ratio, cover = rd._mode_ratio(own, half)
    assert ratio == pytest.approx(0.5, rel=1e-9) and cover == (2.0, 20.0)
    assert rd._mode_ratio(own, []) == (None, None)
    assert rd._rate_at(own, 5.0) == pytest.approx(200.0)
    assert rd._rate_at(own, 0.5) is None


def test_rd_bench_quick_json(tmp_path, monkeypatch):
    from shared.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = tmp_path / "out" / "rd.json"
    assert main(["-q", "bench", "rd", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert doc["bench"] == "rd"
    targets = {t["name"]: t for t in doc["targets"]}
    assert set(targets) == {"full_body_kbps_at_codec_mpjpe_5mm",
                            "own_vs_mpeg4_bits_at_equal_mpjpe_max",
                            "best_video_codec_bits_over_bap_image_bits_at_render_psnr"}
    for t in targets.values():
        assert set(t) == {"name", "value", "unit", "target", "holds"}
    own = [p for p in doc["points"] if p["mode"] == "bapcast"]
    assert len(own) == len(rd.QUANTS_QUICK)
    assert {p["mode"] for p in doc["points"]} == set(rd.MODES)  # mpeg4-ref included
    for p in doc["points"]:
        if p["mode"] in ("bapcast-1s", "bapcast-dct"):  # up to 25 frames a packet (an intra
            # frame starts one)
            assert 0 < p["packets"] <= math.ceil(p["frames"] / 25) + 1 < p["frames"]
        else:
            assert p["packets"] == p["frames"] > 0
        assert 0 < p["payload_bitrate_bps"] < p["bitrate_bps"] < p["image_bitrate_bps"]
        # Zenoh's framing is counted on top of the payloads and the BDP: every byte passed
        # the relay (no shared memory on one host).
        assert p["wire_bitrate_bps"] > p["bitrate_bps"]
        for k in ("mpjpe_codec_mm", "end_site_codec_mm", "mpjpe_system_mm", "angle_codec_deg",
                  "angle_system_deg"):
            assert math.isfinite(p[k]) and p[k] >= 0
        assert p["mpjpe_codec_mm"] < p["mpjpe_system_mm"] + 50
        assert 10 < p["psnr_db"] < 60 and 0 < p["ssim"] <= 1
    # The subject's texture (in the BDP, counted) draws the fit closer to the source frames
    # than the decoder's own cloth does.
    m = {x["name"]: x["value"] for x in doc["measures"]}
    assert m["bdp_texture_bytes"] > 1000 and m["bdp_bytes"] > m["bdp_texture_bytes"]
    assert m["fit_render_psnr"] > m["fit_render_psnr_decoder_cloth"] + 1
    # Coarser quantisers cost fewer bits and lose more.
    own.sort(key=lambda p: p["quant"])
    assert own[0]["bitrate_bps"] > own[-1]["bitrate_bps"]
    assert own[0]["mpjpe_codec_mm"] < own[-1]["mpjpe_codec_mm"]
    assert own[0]["mpjpe_codec_mm"] < 5
    # The end sites hang off the chains' ends: the coarse end moves them further than the joints.
    assert own[0]["end_site_codec_mm"] < own[-1]["end_site_codec_mm"]
    assert own[-1]["end_site_codec_mm"] > own[-1]["mpjpe_codec_mm"]
    codecs = {v["codec"] for v in doc["video"]}
    assert codecs == {name for name, *_ in rd.VIDEO_CODECS}
    for v in doc["video"]:
        assert v["bitrate_bps"] > 0 and 10 < v["psnr_db"] < 60 and 0 < v["ssim"] <= 1
    assert len(doc["plots"]) == 2
    for p in doc["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
