"""`bapcast synth --board` then `bapcast calibrate --config`, end to end through the CLI, and
the calibration bench's smoke run; bad input gives one line on stderr and exit status 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from encoder.calibration.evaluate import rig_errors
from shared.cli import main
from shared.rigfiles import load_rig


@pytest.fixture(scope="module")
def board_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("board") / "studio"
    assert main(["-q", "synth", str(out), "--board", "charuco", "--poses", "20",
                 "--distortion=-0.2,0.05,0,0,0", "--seed", "3"]) == 0
    return out


def test_synth_then_calibrate_recovers_the_true_rig(board_folder, capsys):
    rig_path = board_folder / "calibrated.toml"
    capsys.readouterr()
    assert main(["-q", "calibrate", "--config", str(board_folder / "calibration.toml"),
                 "--out", str(rig_path), "--format", "anipose"]) == 0
    text = capsys.readouterr().out
    assert "camera graph" in text and "left -- right" in text
    est, truth = load_rig(rig_path), load_rig(board_folder / "rig_truth.toml")
    for e in rig_errors(est, truth):
        # 20 poses (the bench uses 48): looser than the bench's targets, still tight.
        assert e["focal_pct"] < 0.2 and e["principal_point_px"] < 1.0, e
        assert e["centre_mm"] < 2.0 and e["rotation_deg"] < 0.05, e
    assert np.allclose([c.dist[0] for c in est.cameras], -0.2, atol=0.01)
    report = json.loads(rig_path.with_suffix(".report.json").read_text())
    assert report["rms_px"] < 0.1
    assert [c["name"] for c in report["cameras"]] == ["left", "centre", "right"]
    assert all(c["views_used"] >= 15 for c in report["cameras"])


def test_intrinsics_only(board_folder, tmp_path, capsys):
    capsys.readouterr()
    report = tmp_path / "intr.json"
    assert main(["-q", "calibrate", str(board_folder / "centre"), "--board", "charuco",
                 "--cols", "7", "--rows", "5", "--square", "0.1", "--report", str(report)]) == 0
    doc = json.loads(report.read_text())
    (cam,) = doc["cameras"]
    assert cam["matrix"][0][0] == pytest.approx(760.0, rel=2e-3)
    assert cam["distortions"][0] == pytest.approx(-0.2, abs=0.02)


@pytest.mark.parametrize("argv, message", [
    (["calibrate", "/no/such/folder", "/no/other", "--board", "charuco", "--cols", "7",
      "--rows", "5", "--square", "0.1"], "no such folder or video"),
    (["calibrate", "a", "b"], "board: give --board, --cols, --rows, --square"),
    (["calibrate", "a", "b", "--board", "charuco", "--cols", "1", "--rows", "5",
      "--square", "0.1"], "board"),
    (["rig", "show", "/no/rig.toml"], "rig file not found"),
    (["synth", "/tmp/x", "--board", "charuco", "--distortion", "1,2"], "five numbers"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0], err


def test_board_never_found_names_the_camera(board_folder, tmp_path, capsys):
    import cv2

    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(4):
        cv2.imwrite(str(blank / f"{i:06d}.png"), np.full((480, 640), 128, np.uint8))
    assert main(["-q", "calibrate", str(board_folder / "left"), str(blank), "--board",
                 "charuco", "--cols", "7", "--rows", "5", "--square", "0.1", "--out",
                 str(tmp_path / "r.toml")]) == 2
    assert "'blank': the board was never found" in capsys.readouterr().err


def test_rig_convert_round_trip(board_folder, tmp_path):
    out = tmp_path / "anipose.toml"
    assert main(["rig", "convert", str(board_folder / "rig_truth.toml"), str(out), "--to",
                 "anipose", "--units", "mm"]) == 0
    a, b = load_rig(out), load_rig(board_folder / "rig_truth.toml")
    for ca, cb in zip(a.cameras, b.cameras):
        assert np.allclose(ca.K, cb.K) and np.allclose(ca.centre, cb.centre, atol=1e-9)


def test_calibration_bench_quick_writes_the_shared_schema(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert main(["-q", "bench", "calibration", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert doc["bench"] == "calibration" and doc["machine"]["cores"] >= 1
    names = {t["name"] for t in doc["targets"]}
    assert {"pinhole_focal_err", "distorted_centre_err"} <= names
    for t in doc["targets"]:
        assert set(t) == {"name", "value", "unit", "target", "holds"}
        assert t["target"].split()[0] in ("<=", ">=", "<", ">")
    assert "targets hold" in capsys.readouterr().out
