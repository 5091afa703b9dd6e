"""The real-video benchmark (benchmarks.tracking_real): its camera fitting and its report."""

import numpy as np
import pytest

from benchmarks.common import BenchReport, data_dir
from benchmarks.tracking_real import DEMO, fit_to_video, run_real
from shared.camera import look_at

K = np.array([[1680.0, 0, 533.0], [0, 1680.0, 948.0], [0, 0, 1]])


def _cam():
    return look_at("cam01", (0.0, 1.0, 4.0), (0.0, 1.0, 0.0), K=K, size=(1088, 1920),
                   dist=np.array([-0.05, 0.14, 0.0006, 0.0007, 0.0]))


def test_letterboxed_video_scales_the_camera(tmp_path):
    frame = np.full((1920, 1080), 120, np.uint8)
    frame[:7] = frame[-7:] = 2  # 1088x1920 scaled to 1080 wide, 7 px black bands
    rep = BenchReport("x")
    cam = _cam()
    fitted = fit_to_video(cam, frame, rep, tmp_path)
    assert fitted.size == (1080, 1920)
    s = 1080 / 1088
    pad = (1920 - s * 1920) / 2
    X = np.array([[0.3, 1.4, 0.2], [-0.4, 0.3, -0.1]])
    expect = s * (cam.project(X) + 0.5) - 0.5 + [0, pad]
    assert np.allclose(fitted.project(X), expect, atol=1e-9)
    assert "letterboxed" in rep.notes[-1]


def test_unbanded_video_is_taken_as_a_crop(tmp_path):
    frame = np.full((1920, 1080), 120, np.uint8)
    rep = BenchReport("x")
    cam = _cam()
    fitted = fit_to_video(cam, frame, rep, tmp_path)
    assert np.allclose(fitted.K, cam.K) and fitted.size == (1080, 1920)
    assert "cropped" in rep.notes[-1]
    same = np.full((1920, 1088), 120, np.uint8)
    assert fit_to_video(cam, same, rep, tmp_path) is cam


def test_missing_data_gives_empty_targets(tmp_path, monkeypatch):
    monkeypatch.setenv("BAPCAST_DATA", str(tmp_path))
    rep = BenchReport("x")
    run_real(rep, quick=True)
    assert [t["name"] for t in rep.targets] == ["real_temporal_kept"]
    assert rep.targets[0]["value"] is None and not rep.targets[0]["holds"]
    assert {m["name"] for m in rep.measures} >= {"real_lk_kept", "real_spatial_match_rate"}
    assert "missing" in rep.notes[0]


@pytest.mark.skipif(data_dir() is None or not (data_dir() / DEMO).is_dir(),
                    reason="../shared/data/multiview/pose2sim_Demo_SinglePerson is missing")
def test_quick_run_on_the_demo():
    rep = BenchReport("x")
    run_real(rep, quick=True)
    values = {t["name"]: t["value"] for t in rep.targets}
    values |= {m["name"]: m["value"] for m in rep.measures}
    for name in ("real_temporal_kept", "real_lk_kept", "real_spatial_match_rate"):
        assert 0.0 <= values[name] <= 1.0
    assert len(rep.extra["real_kept_curve"][0]) == 30
    assert any("30 points" in n for n in rep.notes)



def test_flow_spread_tells_a_straddling_patch_from_one_on_a_surface():
    import cv2

    from benchmarks.tracking_real import patch_flow_spread

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (160, 240)), (0, 0), 2.0).astype(np.uint8)
    frames = []
    for k in range(4):  # the left half moves 1 px a frame to the right, the right half stays
        img = texture.copy()
        img[:, :120] = np.roll(texture, k, axis=1)[:, :120]
        frames.append(img)
    spread = patch_flow_spread(np.stack(frames), np.array([[60.0, 80.0], [180.0, 80.0],
                                                            [120.0, 80.0], [3.0, 3.0]]), 10)
    assert spread[0] < 0.3 and spread[1] < 0.3  # inside the moving and inside the still half
    assert spread[2] > 1.0  # half on each (the moving half went 3 px; the flow smooths the edge)
    assert np.isnan(spread[3])  # the patch leaves the image
