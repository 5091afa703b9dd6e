""".bap text files: VRENG's real files, round trips in both versions, one-line errors."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from protocol.bap_table import NUM_BAPS
from protocol.bapfile import (
    BapFile,
    BapFileWarning,
    format_bap,
    frame_pts,
    parse_bap,
    read_bap,
    write_bap,
)
from protocol.frames import BapFrame
from shared.errors import InputError

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "no.bap").is_file(),
                                reason=f"VRENG's .bap files not found in {DATA}")
REAL = ("no.bap", "sit.bap", "pivot.bap")


def _frame(pairs: dict[int, int], pts: int = 0) -> BapFrame:
    """A frame carrying BAP id -> value ``pairs``."""
    values = np.zeros(NUM_BAPS, dtype=np.int32)
    mask = np.zeros(NUM_BAPS, dtype=bool)
    for bap_id, value in pairs.items():
        values[bap_id - 1] = value
        mask[bap_id - 1] = True
    return BapFrame(values, mask, pts)


def _mask_line(ids, count: int = 186) -> str:
    return " ".join("1" if k in ids else "0" for k in range(1, count + 1))


def _text(*rows: str, header: str = "3.1 t.bap 10 2") -> str:
    """A small file: the header, then ``rows``; ``M<ids>`` expands to a 186-flag mask line."""
    out = [header]
    for row in rows:
        if row.startswith("M"):
            ids = [int(x) for x in row[1:].split(",") if x]
            out.append(_mask_line(ids))
        else:
            out.append(row)
    return "\n".join(out) + "\n"


GOOD = _text("M1,52", "0 10 -20", "M1,52", "1 30 40")


# --------------------------------------------------------------------------------------------
# The real files (philippedax/vreng data/bap, see shared/data/SOURCES.md)


@needs_data
def test_no_bap() -> None:
    bap = read_bap(DATA / "no.bap")
    assert (bap.version, bap.name, bap.fps, bap.num_flags) == ("3.1", "no.bap", 10.0, 186)
    assert bap.rotation_unit == 1e-5
    assert len(bap.frames) == 4
    for frame in bap.frames:
        assert np.flatnonzero(frame.mask).tolist() == [51]  # BAP 52, vc1torsion
    assert [int(f.values[51]) for f in bap.frames] == [-63000, 0, 63000, 0]
    assert [f.pts for f in bap.frames] == [0, 100_000, 200_000, 300_000]
    assert all(int(np.count_nonzero(f.values)) <= 1 for f in bap.frames)


@needs_data
def test_sit_bap() -> None:
    bap = read_bap(DATA / "sit.bap")
    assert (bap.version, bap.name, bap.fps, bap.num_flags) == ("3.2", "sit.bap", 10.0, 186)
    assert len(bap.frames) == 19
    ids = [4, 5, 10, 11, 181, 182]  # hip and knee flexions, tr_vertical, tr_lateral
    for frame in bap.frames:
        assert (np.flatnonzero(frame.mask) + 1).tolist() == ids
        assert frame.num_masked == 6
    assert bap.frames[0].values.tolist() == [0] * NUM_BAPS  # "-0 -0" in the file
    assert bap.frames[1].values[np.array(ids) - 1].tolist() == [-2777, -2777, 2777, 2777, -5, 5]
    assert bap.frames[18].values[np.array(ids) - 1].tolist() == [-50000, -50000, 50000, 50000,
                                                                 -90, 90]
    assert bap.frames[18].pts == 1_800_000


@needs_data
def test_pivot_bap() -> None:
    bap = read_bap(DATA / "pivot.bap")  # starts with a '#' comment line
    assert (bap.version, bap.name, bap.fps, bap.num_flags) == ("3.2", "pivot.bap", 10.0, 186)
    assert len(bap.frames) == 19
    for frame in bap.frames:
        assert np.flatnonzero(frame.mask).tolist() == [183]  # BAP 184, rt_body_turn
    turn = [int(f.values[183]) for f in bap.frames]
    assert turn[:5] == [0, 2777, 5555, 8333, 11111]
    assert turn[-1] == 50000
    assert set(np.diff(turn).tolist()) <= {2777, 2778}


@needs_data
@pytest.mark.parametrize("name", REAL)
def test_real_file_round_trip(name: str, tmp_path: Path) -> None:
    bap = read_bap(DATA / name)
    write_bap(bap, tmp_path / name)
    back = read_bap(tmp_path / name)
    assert back == bap
    assert back.num_flags == bap.num_flags == 186
    assert all(a == b for a, b in zip(back.frames, bap.frames, strict=True))
    assert parse_bap(format_bap(bap)) == bap
    # Our text is VRENG's, token for token, but for "-0" and comment lines.
    ours = format_bap(bap).split()
    theirs = [t if t != "-0" else "0" for line in (DATA / name).read_text().splitlines()
              if not line.startswith("#") for t in line.split()]
    assert ours == theirs


@needs_data
def test_no_bap_written_byte_for_byte() -> None:
    assert format_bap(read_bap(DATA / "no.bap")) == (DATA / "no.bap").read_text()


# --------------------------------------------------------------------------------------------
# Synthetic round trips


def _synthetic(version: str, fps: float, *, extension: bool, seed: int) -> BapFile:
    rng = np.random.default_rng(seed)
    top = NUM_BAPS if extension else 186
    frames = []
    for i in range(25):
        mask = np.zeros(NUM_BAPS, dtype=bool)
        if i % 7 != 3:  # some frames carry nothing
            mask[:top] = rng.random(top) < 0.3
        values = np.where(mask, rng.integers(-(2**31), 2**31, NUM_BAPS), 0).astype(np.int32)
        values[mask & (rng.random(NUM_BAPS) < 0.1)] = 0
        frames.append(BapFrame(values, mask, frame_pts(i, fps)))
    frames[0] = _frame({1: -(2**31), 186: 2**31 - 1, **({296: 7, 187: -1} if extension else {})})
    return BapFile(version, f"synthetic_{version}", fps, frames)


@pytest.mark.parametrize("version", ["3.1", "3.2"])
@pytest.mark.parametrize(("fps", "extension", "flags"), [(25.0, False, 186), (29.97, True, 296),
                                                         (1 / 3, True, 296)])
def test_synthetic_round_trip(version: str, fps: float, extension: bool, flags: int,
                              tmp_path: Path) -> None:
    bap = _synthetic(version, fps, extension=extension, seed=len(version) + int(fps))
    path = tmp_path / "out.bap"
    write_bap(bap, path)
    back = read_bap(path)
    assert back == bap
    assert (back.version, back.name, back.fps) == (version, bap.name, fps)
    assert back.num_flags == flags
    assert all(len(line.split()) == flags for line in path.read_text().splitlines()[1::2])
    assert sum(f.num_masked for f in back.frames) == sum(f.num_masked for f in bap.frames) > 0
    assert back.rotation_unit == (1e-5 if version == "3.1" else np.pi * 1e-5)


def test_explicit_flag_count_and_unmasked_values() -> None:
    frame = BapFrame(np.arange(NUM_BAPS, dtype=np.int32), np.arange(NUM_BAPS) % 50 == 0, 0)
    bap = BapFile("3.1", "x", 10, [frame], num_flags=295)  # ids 1, 51, ..., 251
    back = parse_bap(format_bap(bap))
    assert back.num_flags == 295
    assert np.array_equal(back.frames[0].mask, frame.mask)
    assert back.frames[0].values.tolist() == np.where(frame.mask, frame.values, 0).tolist()
    with pytest.raises(ValueError, match="BAP 251"):
        format_bap(BapFile("3.1", "x", 10, [frame], num_flags=186))


def test_write_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "a.bap"
    path.write_text("old")
    bap = parse_bap(GOOD)

    def fail(*args) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_bap(bap, path)
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["a.bap"]
    monkeypatch.undo()
    write_bap(bap, path)
    assert read_bap(path) == bap
    assert os.listdir(tmp_path) == ["a.bap"]


def test_bapfile_checks() -> None:
    for kwargs, match in [({"version": "2.1"}, "version"), ({"name": "a b"}, "name"),
                          ({"name": ""}, "name"), ({"fps": 0}, "fps"),
                          ({"fps": float("inf")}, "fps"), ({"num_flags": 200}, "num_flags")]:
        args = {"version": "3.1", "name": "x", "fps": 10.0, "frames": [], **kwargs}
        with pytest.raises(ValueError, match=match):
            BapFile(**args)


# --------------------------------------------------------------------------------------------
# Tolerance


def test_tolerated_layout() -> None:
    messy = ("\ufeff# a comment\r\n\r\n  3.1   t.bap\t10 2  \r\n" + _mask_line([1, 52]) + " \t\r\n"
             "\r\n   # another\r\n0 +10 -20   \r\n" + _mask_line([1, 52]) + "\r\n1 30 40")
    assert parse_bap(messy) == parse_bap(GOOD)
    assert parse_bap(messy.replace("\r\n", "\r")) == parse_bap(GOOD)


def test_frame_numbers_need_not_start_at_zero() -> None:
    text = GOOD.replace("\n0 10", "\n5 10").replace("\n1 30", "\n6 30")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bap = parse_bap(text, strict=True)
    assert bap == parse_bap(GOOD)
    assert [f.pts for f in bap.frames] == [0, 100_000]


def test_frame_number_gap_warns() -> None:
    text = GOOD.replace("\n1 30", "\n4 30")
    with pytest.warns(BapFileWarning, match=r"<text>, line 5: frame number 4 where 1"):
        bap = parse_bap(text)
    assert bap == parse_bap(GOOD)
    with pytest.raises(InputError, match="line 5: frame number 4"):
        parse_bap(text, strict=True)


def test_read_bap_inputs(tmp_path: Path) -> None:
    path = tmp_path / "t.bap"
    path.write_text(GOOD)
    want = parse_bap(GOOD)
    assert read_bap(path) == read_bap(str(path)) == read_bap(GOOD) == read_bap(GOOD.encode())
    assert read_bap(path) == want
    with pytest.raises(InputError, match=r"missing\.bap: cannot read"):
        read_bap(tmp_path / "missing.bap")
    path.write_bytes(b"3.1 t.bap 10 0\n\xff\n")
    with pytest.raises(InputError, match=r"t\.bap: not a text file \(byte 15"):
        read_bap(path)


# --------------------------------------------------------------------------------------------
# Malformed files: one-line InputError naming the file, the line and the fault


def _fails(text: str, line: int, match: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.bap"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_bap(path, strict=True)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}, line {line}: "), message
    assert match in message, message


@pytest.mark.parametrize(("text", "line", "match"), [
    ("", 1, "bad header: the file is empty"),
    ("# only a comment\n\n", 1, "bad header: the file is empty"),
    ("3.1 t.bap 10\n", 1, "bad header: expected '<version> <name> <fps> <nframes>', got 3"),
    ("\n3.1 my file.bap 10 2\n", 2, "bad header: expected '<version> <name> <fps> <nframes>'"),
    (_mask_line([1]) + "\n0 5\n", 1, "bad header: expected"),
    ("3.1 t.bap ten 2\n", 1, "bad header: fps must be a positive number, got 'ten'"),
    ("3.1 t.bap -25 2\n", 1, "bad header: fps must be a positive number"),
    ("3.1 t.bap nan 2\n", 1, "bad header: fps must be a positive number"),
    ("3.1 t.bap 10 -2\n", 1, "bad header: the frame count must be a non-negative integer"),
    ("3.1 t.bap 10 2.5\n", 1, "bad header: the frame count must be a non-negative integer"),
])
def test_bad_header(text: str, line: int, match: str, tmp_path: Path) -> None:
    _fails(text, line, match, tmp_path)


@pytest.mark.parametrize("version", ["2.1", "3.0", "3.3", "v3.1"])
def test_unknown_version(version: str, tmp_path: Path) -> None:
    _fails(GOOD.replace("3.1", version, 1), 1, f"unknown .bap version '{version}', expected 3.1 "
                                                f"or 3.2", tmp_path)


def test_wrong_number_of_mask_flags(tmp_path: Path) -> None:
    short = _mask_line([1, 52], 185)
    _fails(_text(short, "0 10 -20", "M1,52", "1 30 40"), 2,
           "mask line has 185 flags, expected 186, 295 or 296", tmp_path)
    _fails(_text("M1,52", "0 10 -20", _mask_line([1, 52], 296), "1 30 40"), 4,
           "mask line has 296 flags, expected 186 as on line 2", tmp_path)
    bad_flag = _mask_line([1, 52])[:-1] + "2"
    _fails(_text("M1,52", "0 10 -20", bad_flag, "1 30 40"), 4,
           "mask flag 186 is '2', expected 0 or 1", tmp_path)


def test_value_count_not_matching_mask(tmp_path: Path) -> None:
    _fails(_text("M1,52", "0 10 -20", "M1,52", "1 30"), 5,
           "frame 1 has 1 values after its frame number, its mask (line 4) sets 2", tmp_path)
    _fails(_text("M1,52", "0 10 -20 7", "M1,52", "1 30 40"), 3,
           "frame 0 has 3 values after its frame number, its mask (line 2) sets 2", tmp_path)
    _fails(_text("M1,52", "M1,52", "1 30 40"), 3,
           "(a mask line where the values line should be?)", tmp_path)


@pytest.mark.parametrize(("row", "match"), [
    ("1 30 40.5", "value '40.5' of BAP 52 is not an integer"),
    ("1 3e4 40", "value '3e4' of BAP 1 is not an integer"),
    ("1 30 forty", "value 'forty' of BAP 52 is not an integer"),
    ("1 30 2147483648", "value 2147483648 of BAP 52 is outside int32"),
    ("1.0 30 40", "frame number '1.0' is not an integer"),
])
def test_non_integer_values(row: str, match: str, tmp_path: Path) -> None:
    _fails(_text("M1,52", "0 10 -20", "M1,52", row), 5, match, tmp_path)


def test_truncated_file(tmp_path: Path) -> None:
    _fails(_text("M1,52", "0 10 -20", "M1,52"), 4,
           "the file ends after the mask line of frame 1, its values line is missing "
           "(truncated file?)", tmp_path)
    cut = GOOD[:GOOD.index("\n1 30") - 40]  # inside the second mask line
    _fails(cut, 4, "mask line has 166 flags", tmp_path)


@pytest.mark.parametrize(("declared", "hint"), [(3, " (truncated file?)"), (1, "")])
def test_frame_count_mismatch_warns(declared: int, hint: str, tmp_path: Path) -> None:
    text = GOOD.replace("10 2\n", f"10 {declared}\n", 1)
    message = f"<text>, line 1: the header declares {declared} frames, the file holds 2{hint}"
    with pytest.warns(BapFileWarning) as record:
        bap = parse_bap(text)
    assert [str(w.message) for w in record] == [message]
    assert len(bap.frames) == 2 and bap.frames == parse_bap(GOOD).frames
    _fails(text, 1, f"the header declares {declared} frames, the file holds 2{hint}", tmp_path)
