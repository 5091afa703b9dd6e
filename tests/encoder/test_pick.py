"""`bapcast pick`: the frame, the checks and the key-point file of the picking server (FastAPI's
TestClient), bad inputs, and one real server on loopback stopped by Done and one by SIGINT."""

from __future__ import annotations

import argparse
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

with warnings.catch_warnings():  # starlette 1.x would rather have httpx2 under TestClient
    warnings.filterwarnings("ignore", message=".*httpx2", category=UserWarning)
    from fastapi.testclient import TestClient

from encoder import pick
from encoder.capture import read_keypoints
from shared.body import body_segments
from shared.errors import ConfigError, InputError

W, H = 96, 64
PARTS = [s.name for s in body_segments()]
TIMEOUT = 10.0


def frames(n: int = 3) -> list[np.ndarray]:
    """Distinct grey frames: noise with a bright block whose place depends on the index."""
    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        img = rng.integers(0, 120, (H, W), dtype=np.uint8)
        img[10:30, 10 + 20 * i:30 + 20 * i] = 250
        out.append(img)
    return out


@pytest.fixture
def folder(tmp_path) -> Path:
    d = tmp_path / "centre"
    d.mkdir()
    for i, img in enumerate(frames()):
        assert cv2.imwrite(str(d / f"{i:06d}.png"), img)
    return d


def make_args(view, out, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    pick.add_arguments(p)
    argv = [str(view), "--out", str(out)]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def client_for(view, out, **kw) -> tuple[TestClient, pick.PickSession, threading.Event]:
    session = pick.prepare(make_args(view, out, **kw))
    quit_event = threading.Event()
    return TestClient(pick.create_app(session, quit_event)), session, quit_event


def some_points(n: int = 7) -> list[dict]:
    return [{"part": PARTS[i % len(PARTS)], "x": 3.14159 + 11.3 * i, "y": 60.996 - 7.2 * i}
            for i in range(n)]


# -- the API --------------------------------------------------------------------------------------


def test_info_gives_the_size_the_parts_and_no_points(folder, tmp_path):
    client, _, _ = client_for(folder, tmp_path / "kp.json", frame=1)
    d = client.get("/api/info").json()
    assert (d["width"], d["height"]) == (W, H)
    assert d["parts"] == PARTS and "l_forearm" in d["parts"]
    assert d["points"] == []
    assert d["view"] == "centre" and d["frame"] == 1
    assert d["min_points"] == 6


def test_page_is_self_contained(folder, tmp_path):
    client, _, _ = client_for(folder, tmp_path / "kp.json")
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    page = r.text
    assert "<canvas" in page and "api/points" in page and "api/quit" in page
    assert "bapcast pick: centre frame 0" in page  # the title is filled in
    # Nothing fetched from elsewhere: no external scripts, styles, fonts or images.
    assert "http://" not in page and "https://" not in page and "//cdn" not in page
    assert "<script src" not in page and "<link" not in page


@pytest.mark.parametrize("index", [0, 2])
def test_frame_png_decodes_to_the_source_frame_of_a_folder(folder, tmp_path, index):
    client, _, _ = client_for(folder, tmp_path / "kp.json", frame=index)
    r = client.get("/frame.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, frames()[index])


def test_frame_png_of_a_colour_image_keeps_the_colour(tmp_path):
    colour = np.dstack([frames()[0], frames()[1], frames()[2]])
    path = tmp_path / "shot.png"
    cv2.imwrite(str(path), colour)
    client, session, _ = client_for(path, tmp_path / "kp.json")
    img = cv2.imdecode(np.frombuffer(client.get("/frame.png").content, np.uint8),
                       cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, colour)
    assert session.view == "shot"


def test_frame_of_a_video_is_the_indexed_frame(tmp_path):
    path = tmp_path / "centre.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (W, H))
    assert writer.isOpened()
    src = frames(5)
    for img in src:
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    cap = cv2.VideoCapture(str(path))
    decoded = [cap.read()[1] for _ in range(5)]
    cap.release()
    img, name = pick.load_frame(path, 3)
    assert name == "centre"
    grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(grey, cv2.cvtColor(decoded[3], cv2.COLOR_BGR2GRAY))
    errors = [np.abs(grey.astype(int) - s).mean() for s in src]
    assert int(np.argmin(errors)) == 3 and errors[3] < 8
    with pytest.raises(InputError, match=r"centre\.avi: frame 5 is beyond the end \(5 frames\)"):
        pick.load_frame(path, 5)


def test_saved_points_read_back_with_read_keypoints(folder, tmp_path):
    out = tmp_path / "kp.json"
    client, session, _ = client_for(folder, out, frame=2)
    pts = some_points(7)
    r = client.post("/api/points", json={"points": pts})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["count"] == 7 and Path(d["path"]) == out.resolve() and "warning" not in d
    xy, parts, frames = read_keypoints(out, (W, H))
    assert (frames == 2).all()  # all picked in the file's frame, frame 2 of the video
    np.testing.assert_allclose(xy, [(p["x"], p["y"]) for p in pts], atol=0.005)
    assert parts == [p["part"] for p in pts]
    doc = json.loads(out.read_text())
    assert doc["format"] == "bapcast-keypoints" and doc["version"] == 1
    assert doc["view"] == "centre" and doc["frame"] == 2
    assert [p["id"] for p in doc["points"]] == list(range(7))
    assert doc["points"][0]["x"] == 3.14 and doc["points"][0]["y"] == 61.0  # 0.01 px
    assert not list(tmp_path.glob(".kp.json.*"))  # no temporary file left over
    (tmp_path / "plain.txt").write_text("")  # the usual permissions, not mkstemp's 0600
    assert out.stat().st_mode & 0o777 == (tmp_path / "plain.txt").stat().st_mode & 0o777
    # The page reloads what was saved.
    assert client.get("/api/info").json()["points"] == doc["points"]
    assert session.saved == 7


def test_fewer_points_than_the_encoder_needs_save_with_a_warning(folder, tmp_path):
    client, _, _ = client_for(folder, tmp_path / "kp.json")
    d = client.post("/api/points", json={"points": some_points(2)}).json()
    assert d["count"] == 2 and "at least 6" in d["warning"]


@pytest.mark.parametrize(("points", "message"), [
    ([{"part": "head", "x": W, "y": 5}], r"point 0 \(96.00, 5.00\) lies outside the 96x64 image"),
    ([{"part": "head", "x": 5, "y": 5}, {"part": "head", "x": 5, "y": -0.5}],
     "point 1 .* lies outside"),
    ([{"part": "head", "x": 95.996, "y": 5}], "outside"),  # rounds to 96.00
    ([{"part": "head", "x": 5, "y": H + 3}], "outside"),
    ([{"part": "tail", "x": 5, "y": 5}], r"point 0: unknown body part 'tail' \(known: pelvis"),
    ([{"part": None, "x": 5, "y": 5}], "unknown body part None"),
    ([{"part": "head", "x": "5", "y": 5}], "point 0 needs numeric 'x' and 'y'"),
    ([{"part": "head", "x": True, "y": 5}], "numeric"),
    ([{"part": "head", "y": 5}], "numeric"),
    ([], "no key points"),
    (None, "send"),
    ("head", "must be a list"),
    ([[1, 2]], "point 0 must be an object"),
])
def test_bad_points_are_refused_with_a_clear_message(folder, tmp_path, points, message):
    out = tmp_path / "kp.json"
    client, _, _ = client_for(folder, out)
    r = client.post("/api/points", json={"points": points})
    assert r.status_code == 422, r.text
    assert re.search(message, r.json()["detail"]), r.json()["detail"]
    assert not out.exists()


def test_non_finite_and_non_json_bodies_are_refused(folder, tmp_path):
    out = tmp_path / "kp.json"
    client, _, quit_event = client_for(folder, out)
    r = client.post("/api/points", content=b'{"points": [{"part": "head", "x": NaN, "y": 1}]}',
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "non-finite" in r.json()["detail"]
    r = client.post("/api/points", content=b"{not json", headers={"Content-Type":
                                                                  "application/json"})
    assert r.status_code == 400 and "not JSON" in r.json()["detail"]
    # A form post (what another web site could send the loopback server) is refused.
    r = client.post("/api/points", content=b"points=1",
                    headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert r.status_code == 415
    r = client.post("/api/quit", content=b"{}", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415 and not quit_event.is_set()
    assert not out.exists()


def test_quit_sets_the_stop_event(folder, tmp_path):
    client, _, quit_event = client_for(folder, tmp_path / "kp.json")
    r = client.post("/api/quit", json={})
    assert r.status_code == 200 and r.json() == {"stopping": True, "saved": None}
    assert quit_event.is_set()


def test_existing_file_round_trip(folder, tmp_path):
    first = tmp_path / "first.json"
    client, _, _ = client_for(folder, first, frame=1)
    assert client.post("/api/points", json={"points": some_points(8)}).status_code == 200
    saved = json.loads(first.read_text())["points"]
    # Edit it: the frame comes from the file when --frame is not given.
    second = tmp_path / "second.json"
    client, session, _ = client_for(folder, second, existing=first)
    assert session.frame == 1
    info = client.get("/api/info").json()
    assert info["points"] == saved and info["frame"] == 1
    edited = [dict(p) for p in info["points"][1:]]
    edited[0]["part"] = "head"
    assert client.post("/api/points", json={"points": edited}).status_code == 200
    doc = json.loads(second.read_text())
    assert doc["frame"] == 1 and [p["id"] for p in doc["points"]] == list(range(7))
    assert doc["points"][0] == {"id": 0, "part": "head", "x": saved[1]["x"], "y": saved[1]["y"]}
    # Editing in place: --existing and --out the same file.
    client, _, _ = client_for(folder, second, existing=second)
    assert client.get("/api/info").json()["points"] == doc["points"]
    # The studio's own key-point file (ids not 0..n-1) loads too, renumbered.
    studio = {"format": "bapcast-keypoints", "version": 1, "view": "centre", "frame": 0,
              "points": [{"id": 40 + i, "part": "torso", "x": 10.0 + i, "y": 20.0}
                         for i in range(6)]}
    (tmp_path / "studio.json").write_text(json.dumps(studio))
    client, _, _ = client_for(folder, tmp_path / "third.json", existing=tmp_path / "studio.json")
    assert [p["id"] for p in client.get("/api/info").json()["points"]] == list(range(6))
    # A file with points picked in another frame (the studio's, for parts frame 0 hides) is
    # not edited as if they were this frame's.
    studio["points"][5]["frame"] = 4
    (tmp_path / "late.json").write_text(json.dumps(studio))
    with pytest.raises(InputError, match="point 5 was picked in frame 4"):
        client_for(folder, tmp_path / "fourth.json", existing=tmp_path / "late.json")


def test_read_keypoints_gives_each_point_its_frame(tmp_path):
    """Each point's frame is the file's or its own ``frame`` (a frame of the video, where the
    encoder starts tracking it); one before the file's frame, or not an integer, is refused
    with the point named."""
    doc = {"format": "bapcast-keypoints", "version": 1, "view": "centre", "frame": 2,
           "points": [{"part": "torso", "x": 10.0 + i, "y": 20.0} for i in range(7)]}
    doc["points"][5]["frame"] = 6
    doc["points"][6]["frame"] = 2
    path = tmp_path / "kp.json"
    path.write_text(json.dumps(doc))
    xy, parts, frames = read_keypoints(path, (W, H))
    assert list(frames) == [2, 2, 2, 2, 2, 6, 2] and len(xy) == 7 and parts == ["torso"] * 7
    for bad in (1, 2.5, "3", True):
        doc["points"][6]["frame"] = bad
        path.write_text(json.dumps(doc))
        with pytest.raises(InputError, match="point 6: 'frame'"):
            read_keypoints(path, (W, H))


def test_refine_snaps_to_the_nearest_corner(tmp_path):
    img = np.full((H, W), 30, np.uint8)
    img[20:40, 30:50] = 220  # corners between pixels: (29.5, 19.5), (49.5, 19.5), ...
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    path = tmp_path / "corner.png"
    cv2.imwrite(str(path), img)
    client, _, _ = client_for(path, tmp_path / "kp.json")
    d = client.get("/api/refine", params={"x": 31.7, "y": 21.2}).json()
    assert d["found"] and abs(d["x"] - 29.5) < 0.3 and abs(d["y"] - 19.5) < 0.3, d
    assert d["method"] == "cornerSubPix"
    d = client.get("/api/refine", params={"x": 47.2, "y": 38.1}).json()
    assert d["found"] and abs(d["x"] - 49.5) < 0.3 and abs(d["y"] - 39.5) < 0.3, d
    assert client.get("/api/refine", params={"x": 80, "y": 55}).json()["found"] is False  # flat
    assert client.get("/api/refine", params={"x": W + 1, "y": 5}).status_code == 422
    assert client.get("/api/refine", params={"x": "a", "y": 5}).status_code == 422


def test_refine_on_texture_stays_near_the_click(folder, tmp_path):
    """Noise has no true corners: the hint is a nearby peak of the corner measure."""
    grey = frames()[0]
    client, _, _ = client_for(folder, tmp_path / "kp.json")
    eig = cv2.cornerMinEigenVal(grey.astype(np.float32), 5, 3)
    for x, y in [(50.3, 45.6), (70.0, 50.2), (5.0, 60.0)]:
        d = client.get("/api/refine", params={"x": x, "y": y, "radius": 5}).json()
        assert d["found"] and np.hypot(d["x"] - x, d["y"] - y) <= 5.5, d
        ix, iy = round(d["x"]), round(d["y"])
        window = eig[max(iy - 1, 0):iy + 2, max(ix - 1, 0):ix + 2]
        assert window.max() >= 0.3 * eig[max(round(y) - 5, 0):round(y) + 6,
                                          max(round(x) - 5, 0):round(x) + 6].max()


# -- bad inputs -----------------------------------------------------------------------------------


def test_bad_inputs_raise_one_line_errors_naming_the_file(folder, tmp_path):
    out = tmp_path / "kp.json"

    def fails(exc, match, view, **kw):
        with pytest.raises(exc, match=match) as info:
            pick.prepare(make_args(view, out, **kw))
        assert "\n" not in str(info.value)

    fails(InputError, r"nothere\.mp4: no such video", tmp_path / "nothere.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"this is not a video" * 100)
    fails(InputError, r"junk\.mp4: unreadable video", tmp_path / "junk.mp4")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    fails(InputError, r"junk\.png: unreadable image", tmp_path / "junk.png")
    fails(InputError, r"centre: frame 3 is beyond the end \(3 images\)", folder, frame=3)
    fails(InputError, r"000000\.png: frame 1 is beyond the end \(a single image\)",
          folder / "000000.png", frame=1)
    fails(ConfigError, "--frame must be 0 or more", folder, frame=-1)
    (tmp_path / "empty").mkdir()
    fails(InputError, "empty: the folder holds no images", tmp_path / "empty")
    with pytest.raises(ConfigError, match="does not exist"):
        pick.prepare(make_args(folder, tmp_path / "no" / "kp.json"))
    with pytest.raises(ConfigError, match="is a folder"):
        pick.prepare(make_args(folder, tmp_path))

    bad = tmp_path / "bad.json"
    cases = [
        ("{not json", r"bad\.json: not a readable JSON key-point file"),
        (json.dumps({"format": "other"}), r"bad\.json: not a bapcast key-point file"),
        (json.dumps({"format": "bapcast-keypoints", "version": 9, "points": []}), "version 9"),
        (json.dumps({"format": "bapcast-keypoints", "points": {}}), "must be a list"),
        (json.dumps({"format": "bapcast-keypoints", "frame": -2, "points": []}), "'frame'"),
        (json.dumps({"format": "bapcast-keypoints", "points": [{"part": "wing", "x": 1,
                                                                 "y": 1}]}),
         r"bad\.json: point 0: unknown body part 'wing'"),
        (json.dumps({"format": "bapcast-keypoints", "points": [{"part": "head", "x": 1,
                                                                 "y": 500}]}),
         r"bad\.json: point 0 \(1.00, 500.00\) lies outside the 96x64 image"),
    ]
    for text, match in cases:
        bad.write_text(text)
        fails(InputError, match, folder, existing=bad)
    fails(InputError, r"missing\.json: key-point file not found", folder,
          existing=tmp_path / "missing.json")


def test_bad_http_address_and_port_in_use(folder, tmp_path):
    with pytest.raises(ConfigError, match="--http must be HOST:PORT"):
        pick.run(make_args(folder, tmp_path / "kp.json", http="localhost"))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"--http 127.0.0.1:{port}: port in use"):
            pick.run(make_args(folder, tmp_path / "kp.json", http=f"127.0.0.1:{port}"))


# -- the real server ------------------------------------------------------------------------------


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=TIMEOUT) as r:
        return json.loads(r.read())


def test_real_server_serves_saves_and_stops_on_done(folder, tmp_path, capsys):
    out = tmp_path / "kp.json"
    ready: list[str] = []
    ready_event = threading.Event()
    result: list[int] = []

    def on_ready(url: str) -> None:
        ready.append(url)
        ready_event.set()

    args = make_args(folder, out, http="127.0.0.1:0")
    thread = threading.Thread(target=lambda: result.append(pick.run(args, on_ready=on_ready)),
                              daemon=True)
    thread.start()
    assert ready_event.wait(TIMEOUT), "the server did not start"
    url = ready[0]
    assert url.startswith("http://127.0.0.1:") and url.endswith("/")
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    with urllib.request.urlopen(url, timeout=TIMEOUT) as r:
        assert r.status == 200 and b"<canvas" in r.read()
    with urllib.request.urlopen(url + "frame.png", timeout=TIMEOUT) as r:
        png = r.read()
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(png, np.uint8),
                                               cv2.IMREAD_UNCHANGED), frames()[0])
    # A page of another site reaching the loopback server by DNS rebinding names its own host.
    req = urllib.request.Request(url + "api/info", headers={"Host": f"evil.example:{port}"})
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(req, timeout=TIMEOUT)
    assert refused.value.code == 400
    saved = _post(url + "api/points", {"points": some_points(6)})
    assert saved["count"] == 6
    assert _post(url + "api/quit", {})["saved"] == 6
    thread.join(TIMEOUT)
    assert not thread.is_alive() and result == [0]
    xy, parts, picked_in = read_keypoints(out, (W, H))
    assert not picked_in.any()  # all picked in the file's frame
    assert len(xy) == 6 and parts == [p["part"] for p in some_points(6)]
    text = capsys.readouterr().out
    assert url in text and f"6 key points saved to {out}" in text


def test_sigint_stops_the_command_with_status_0(folder, tmp_path):
    code = ("import argparse, sys; from encoder import pick; p = argparse.ArgumentParser(); "
            "pick.add_arguments(p); sys.exit(pick.run(p.parse_args(sys.argv[1:])))")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder), "--out",
                             str(tmp_path / "kp.json"), "--http", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    try:
        line = proc.stdout.readline()
        assert "http://127.0.0.1:" in line, (line, proc.stderr.read() if proc.poll() else "")
        url = line.split(" at ")[1].split()[0]
        with urllib.request.urlopen(url + "api/info", timeout=TIMEOUT) as r:
            assert json.loads(r.read())["width"] == W
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rest = proc.stdout.read()
    assert rc == 0, proc.stderr.read()
    assert "nothing saved" in rest
