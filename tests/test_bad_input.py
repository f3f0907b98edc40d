"""Bad input for every reader: the error names file, row and column; skip_bad_tracks."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio

from cotdrive_jax.data import validate as V
from cotdrive_jax.data.readers import cslstm_mat as C
from cotdrive_jax.data.readers import (
    read_apolloscape,
    read_commonroad,
    read_cslstm_mat,
    read_highd,
    read_ngsim,
)
from cotdrive_jax.data.tracks import TrackError
from tests import fixtures as F


@dataclasses.dataclass
class Spec:
    """How to write, edit and read one text format for the generic bad-input cases."""

    name: str
    write: Callable[[Path], Path]
    read: Callable[..., object]
    header: bool
    sep: str
    id_field: int
    frame_field: int
    num_field: int
    num_column: str
    frame_column: str
    rows: int  # rows per track in file order (tracks are contiguous) or None
    line_of: Callable[[int, int], int]  # (track index, row within track) -> line
    track_ids: tuple[int, ...]


HIGHD = Spec("highd", lambda d: F.write_highd(d), read_highd, True, ",", 1, 0, 2, "x",
             "frame", 50, lambda k, r: 2 + 50 * k + r, (1, 2, 3))
NGSIM_TXT = Spec("ngsim_txt", lambda d: F.write_ngsim_txt(d / "trajectories-1.txt"),
                 read_ngsim, False, " ", 0, 1, 5, "Local_Y", "Frame_ID", 60,
                 lambda k, r: 1 + 60 * k + r, (1, 2, 3))
NGSIM_CSV = Spec("ngsim_csv", lambda d: F.write_ngsim_csv(d / "ngsim.csv"), read_ngsim, True,
                 ",", 0, 1, 5, "Local_Y", "Frame_ID", 60, lambda k, r: 2 + 60 * k + r,
                 (1, 2, 3))
APOLLO = Spec("apolloscape", lambda d: F.write_apollo(d / "result_1.txt"), read_apolloscape,
              False, " ", 1, 0, 3, "x", "frame_id", 8, lambda k, r: 1 + 4 * r + k,
              (1, 2, 3, 4))
SPECS = [HIGHD, NGSIM_TXT, NGSIM_CSV, APOLLO]
ids = [s.name for s in SPECS]


def _field(spec: Spec, path: Path, line: int, field: int) -> str:
    text = path.read_text().splitlines()[line - 1]
    parts = text.split(",") if spec.sep == "," else text.split()
    return parts[field]


def _check(err: TrackError, path: Path, row: int | None, column: str | None, text: str):
    msg = str(err)
    assert str(path) in msg, msg
    assert err.path is not None and Path(err.path).name == path.name
    if row is not None:
        assert err.row == row and f"row {row}" in msg, msg
    if column is not None:
        assert err.column == column and f"column {column!r}" in msg, msg
    assert text in msg, msg


def _skipped(spec: Spec, path: Path, bad_track: int):
    t = spec.read(path, skip_bad_tracks=True)
    assert t.meta["skipped_tracks"] == 1
    assert len(t.meta["skipped_track_reasons"]) >= 1
    kept = set(np.unique(t["agent"]).tolist())
    assert kept == set(spec.track_ids) - {spec.track_ids[bad_track]}
    return t


@pytest.mark.parametrize("spec", SPECS, ids=ids)
@pytest.mark.parametrize("value,text", [("nan", "NaN"), ("inf", "infinite"),
                                        ("abc", "not a number")])
def test_bad_values(tmp_path, spec, value, text):
    path = spec.write(tmp_path)
    line = spec.line_of(1, 4)
    F.replace_field(path, line, spec.num_field, value, spec.sep)
    with pytest.raises(TrackError) as e:
        spec.read(path)
    _check(e.value, path, line, spec.num_column, text)
    _skipped(spec, path, 1)


@pytest.mark.parametrize("spec", SPECS, ids=ids)
def test_duplicate_frame(tmp_path, spec):
    path = spec.write(tmp_path)
    line = spec.line_of(2, 5)
    prev = _field(spec, path, spec.line_of(2, 4), spec.frame_field)
    F.replace_field(path, line, spec.frame_field, prev, spec.sep)
    with pytest.raises(TrackError) as e:
        spec.read(path)
    _check(e.value, path, line, spec.frame_column, "duplicate frame")
    _skipped(spec, path, 2)


@pytest.mark.parametrize("spec", SPECS, ids=ids)
def test_frames_going_backwards(tmp_path, spec):
    path = spec.write(tmp_path)
    line = spec.line_of(0, 6)
    first = _field(spec, path, spec.line_of(0, 0), spec.frame_field)
    F.replace_field(path, line, spec.frame_field, str(int(float(first)) - 5), spec.sep)
    with pytest.raises(TrackError) as e:
        spec.read(path)
    _check(e.value, path, line, spec.frame_column, "not increasing")
    _skipped(spec, path, 0)


@pytest.mark.parametrize("spec", SPECS, ids=ids)
def test_truncated_last_line(tmp_path, spec):
    path = spec.write(tmp_path)
    last = len(path.read_text().splitlines())
    F.truncate_last_line(path, 0.35)
    nfields = len(path.read_text().splitlines()[-1].split(spec.sep if spec.sep == ","
                                                           else None))
    with pytest.raises(TrackError) as e:
        spec.read(path)
    names = e.value.column
    _check(e.value, path, last, None, "wrong number of fields")
    assert names is not None and f"line has {nfields} fields" in str(e.value)
    bad_track = len(spec.track_ids) - 1
    t = _skipped(spec, path, bad_track)
    assert t.num_tracks() == len(spec.track_ids) - 1


@pytest.mark.parametrize("spec", SPECS, ids=ids)
def test_line_with_a_missing_field_mid_file(tmp_path, spec):
    path = spec.write(tmp_path)
    line = spec.line_of(1, 7)

    def drop(lines):
        parts = lines[line - 1].split(spec.sep) if spec.sep == "," else lines[line - 1].split()
        del parts[-1]
        lines[line - 1] = (spec.sep if spec.sep == "," else " ").join(parts)
        return lines

    F.edit_lines(path, drop)
    with pytest.raises(TrackError) as e:
        spec.read(path)
    _check(e.value, path, line, None, "wrong number of fields")
    _skipped(spec, path, 1)


@pytest.mark.parametrize("spec", SPECS, ids=ids)
def test_empty_file_raises_even_when_skipping(tmp_path, spec):
    path = spec.write(tmp_path)
    path.write_text("")
    for skip in (False, True):
        with pytest.raises(TrackError) as e:
            spec.read(path, skip_bad_tracks=skip)
        _check(e.value, path, 1, None, "empty file")


@pytest.mark.parametrize("spec", [s for s in SPECS if s.header], ids=lambda s: s.name)
def test_missing_column_raises_even_when_skipping(tmp_path, spec):
    path = spec.write(tmp_path)
    df = F.pd.read_csv(path).drop(columns=[spec.num_column])
    df.to_csv(path, index=False)
    for skip in (False, True):
        with pytest.raises(TrackError) as e:
            spec.read(path, skip_bad_tracks=skip)
        _check(e.value, path, 1, spec.num_column, "missing column")


@pytest.mark.parametrize("spec", [s for s in SPECS if s.header], ids=lambda s: s.name)
def test_truncated_header_and_header_only(tmp_path, spec):
    path = spec.write(tmp_path)
    header = path.read_text().splitlines()[0]
    path.write_text(header[: len(header) // 3])
    with pytest.raises(TrackError) as e:
        spec.read(path, skip_bad_tracks=True)
    _check(e.value, path, 1, None, "missing column")
    path.write_text(header + "\n")
    with pytest.raises(TrackError) as e:
        spec.read(path, skip_bad_tracks=True)
    _check(e.value, path, 2, None, "no data rows")


@pytest.mark.parametrize("spec", [s for s in SPECS if not s.header], ids=lambda s: s.name)
def test_headerless_file_with_a_column_missing_everywhere(tmp_path, spec):
    path = spec.write(tmp_path)
    F.edit_lines(path, lambda lines: [" ".join(ln.split()[:-1]) for ln in lines])
    with pytest.raises(TrackError) as e:
        spec.read(path, skip_bad_tracks=True)
    _check(e.value, path, 1, None, "every data line has the wrong number of fields")


def test_skipping_everything_still_raises(tmp_path):
    path = HIGHD.write(tmp_path)
    for k in range(3):
        F.replace_field(path, HIGHD.line_of(k, 3), 2, "nan")
    with pytest.raises(TrackError, match="no usable tracks"):
        read_highd(path, skip_bad_tracks=True)


def test_skip_report_lists_several_tracks(tmp_path, caplog):
    path = NGSIM_TXT.write(tmp_path)
    F.replace_field(path, NGSIM_TXT.line_of(0, 3), 5, "nan", " ")
    F.replace_field(path, NGSIM_TXT.line_of(2, 3), 4, "inf", " ")
    with caplog.at_level("WARNING"):
        t = read_ngsim(path, skip_bad_tracks=True)
    assert t.meta["skipped_tracks"] == 2
    reasons = " ".join(t.meta["skipped_track_reasons"])
    assert "'Local_Y'" in reasons and "'Local_X'" in reasons
    assert "skipped 2 bad track" in caplog.text
    assert set(np.unique(t["agent"]).tolist()) == {2}


# ------------------------------------------------------------------ highD specific


def test_highd_unknown_driving_direction_names_tracks_meta(tmp_path):
    path = F.write_highd(tmp_path)
    F.replace_field(tmp_path / "01_tracksMeta.csv", 3, 7, "3")  # vehicle 2
    with pytest.raises(TrackError) as e:
        read_highd(path)
    _check(e.value, tmp_path / "01_tracksMeta.csv", 3, "drivingDirection", "1 or 2")
    t = read_highd(path, skip_bad_tracks=True)
    assert set(np.unique(t["agent"]).tolist()) == {1, 3}


def test_highd_track_without_meta_row(tmp_path):
    path = F.write_highd(tmp_path)
    F.edit_lines(tmp_path / "01_tracksMeta.csv", lambda lines: lines[:3])  # drop id 3
    with pytest.raises(TrackError) as e:
        read_highd(path)
    _check(e.value, path, HIGHD.line_of(2, 0), "id", "no row in 01_tracksMeta.csv")


@pytest.mark.parametrize("value", ["abc", "", "2.5"])
def test_highd_bad_id_in_tracks_meta_names_tracks_meta(tmp_path, value):
    path = F.write_highd(tmp_path)
    meta = tmp_path / "01_tracksMeta.csv"
    F.replace_field(meta, 3, 0, value)  # vehicle 2's meta row
    with pytest.raises(TrackError) as e:
        read_highd(path)
    _check(e.value, meta, 3, "id", "track id must be an integer")
    t = read_highd(path, skip_bad_tracks=True)
    assert set(np.unique(t["agent"]).tolist()) == {1, 3}
    assert t.meta["skipped_tracks"] == 1  # vehicle 2, counted once
    reasons = t.meta["skipped_track_reasons"]
    assert "01_tracksMeta.csv, row 3, column 'id'" in reasons[0]


def test_highd_truncated_tracks_meta_line_names_tracks_meta(tmp_path):
    path = F.write_highd(tmp_path)
    meta = tmp_path / "01_tracksMeta.csv"
    F.truncate_last_line(meta)  # vehicle 3's meta row, cut mid-line
    with pytest.raises(TrackError) as e:
        read_highd(path)
    _check(e.value, meta, 4, None, "wrong number of fields")
    t = read_highd(path, skip_bad_tracks=True)
    assert set(np.unique(t["agent"]).tolist()) == {1, 2}
    assert t.meta["skipped_tracks"] == 1


def test_highd_bad_recording_meta(tmp_path):
    path = F.write_highd(tmp_path)
    F.replace_field(tmp_path / "01_recordingMeta.csv", 2, 1, "-1")
    with pytest.raises(TrackError) as e:
        read_highd(path, skip_bad_tracks=True)
    _check(e.value, tmp_path / "01_recordingMeta.csv", 2, "frameRate", "positive")


# ------------------------------------------------------------------ NGSIM specific


def test_ngsim_speed_units_wrong(tmp_path):
    vs = F.default_ngsim_vehicles()
    for v in vs:
        v["v_Vel"] *= 0.3048  # m/s written where ft/s belongs
    path = F.write_ngsim_txt(tmp_path / "t.txt", vs)
    with pytest.raises(TrackError) as e:
        read_ngsim(path, skip_bad_tracks=True)
    _check(e.value, path, 1, "v_Vel", "looks like m/s")


def test_ngsim_speeds_too_high_for_feet(tmp_path):
    vs = F.default_ngsim_vehicles()
    for v in vs:
        v["v_Vel"] *= 10.0
    path = F.write_ngsim_txt(tmp_path / "t.txt", vs)
    with pytest.raises(TrackError) as e:
        read_ngsim(path, check_units=False)
    _check(e.value, path, 1, "v_Vel", "implausible speed")
    with pytest.raises(TrackError, match="no usable tracks"):
        read_ngsim(path, skip_bad_tracks=True, check_units=False)


# -------------------------------------------------------------- CommonRoad specific


def _cr(tmp_path):
    return F.write_commonroad_2020a(tmp_path / "s.xml")


def _edit_state(path: Path, obstacle: int, k: int, pattern: str, repl: str) -> int:
    """re.sub(pattern, repl) once inside state k (0 = initialState) of an obstacle.

    Returns the source line of that state element.
    """
    text = path.read_text()
    pos = text.index("<initialState>", text.index(f'id="{obstacle}"'))
    for _ in range(k):
        pos = text.index("<state>", pos + 1)
    end = text.index("</state>" if k else "</initialState>", pos)
    seg = re.sub(pattern, repl, text[pos:end], count=1)
    path.write_text(text[:pos] + seg + text[end:])
    return text.count("\n", 0, pos) + 1


@pytest.mark.parametrize("engine", ["auto", "commonroad-io", "xml"])
def test_commonroad_nan_position(tmp_path, engine):
    path = _cr(tmp_path)
    line = _edit_state(path, 102, 3, r"<x>[^<]*</x>", "<x>nan</x>")
    with pytest.raises(TrackError) as e:
        read_commonroad(path, engine=engine)
    _check(e.value, path, line, "x", "NaN")
    t = read_commonroad(path, engine=engine, skip_bad_tracks=True)
    assert set(np.unique(t["agent"]).tolist()) == {101} and t.meta["skipped_tracks"] == 1


@pytest.mark.parametrize("engine", ["commonroad-io", "xml"])
def test_commonroad_duplicate_and_backwards_time_steps(tmp_path, engine):
    path = _cr(tmp_path)
    line = _edit_state(path, 101, 3, r"<time><exact>3</exact>", "<time><exact>2</exact>")
    with pytest.raises(TrackError) as e:
        read_commonroad(path, engine=engine)
    _check(e.value, path, line, "time", "duplicate frame")
    path = _cr(tmp_path)
    line = _edit_state(path, 101, 4, r"<time><exact>4</exact>", "<time><exact>1</exact>")
    with pytest.raises(TrackError) as e:
        read_commonroad(path, engine=engine)
    _check(e.value, path, line, "time", "not increasing")
    t = read_commonroad(path, engine=engine, skip_bad_tracks=True)
    assert set(np.unique(t["agent"]).tolist()) == {102}


def test_commonroad_empty_and_truncated_files(tmp_path):
    path = _cr(tmp_path)
    text = path.read_text()
    path.write_text("")
    with pytest.raises(TrackError, match="empty file"):
        read_commonroad(path, skip_bad_tracks=True)
    path.write_text(text[: len(text) // 2])
    with pytest.raises(TrackError) as e:
        read_commonroad(path, skip_bad_tracks=True)
    assert "s.xml" in str(e.value) and "not a readable XML file" in str(e.value)
    assert "line" in str(e.value)


# ---------------------------------------------------------------- CS-LSTM specific


def _mat(tmp_path):
    from tests.track_builders import synthetic_table

    C.export_cslstm_mat(synthetic_table(), tmp_path / "mat", seed=0)
    return tmp_path / "mat"


def test_cslstm_nan_in_traj_and_tracks(tmp_path):
    d = _mat(tmp_path)
    m = sio.loadmat(str(d / "TrainSet.mat"))
    traj = m["traj"].copy()
    traj[4, 4] = np.nan
    sio.savemat(str(d / "TrainSet.mat"), {"traj": traj, "tracks": m["tracks"]})
    with pytest.raises(TrackError) as e:
        read_cslstm_mat(d)
    _check(e.value, d / "TrainSet.mat", 5, "localY", "non-finite")
    t = read_cslstm_mat(d, skip_bad_tracks=True)
    assert t.meta["skipped_tracks"] == 1
    veh = int(traj[4, 1])
    assert veh not in set(np.unique(t["agent"]).tolist())

    d2 = _mat(tmp_path / "b")
    m = sio.loadmat(str(d2 / "TestSet.mat"))
    tracks = m["tracks"]
    cell = next(c for c in tracks.flat if c.size)
    cell[1, 9] = np.inf
    sio.savemat(str(d2 / "TestSet.mat"), {"traj": m["traj"], "tracks": tracks})
    with pytest.raises(TrackError) as e:
        read_cslstm_mat(d2)
    _check(e.value, d2 / "TestSet.mat", 10, "localX", "non-finite")


def test_cslstm_duplicate_frames_in_a_track(tmp_path):
    d = _mat(tmp_path)
    m = sio.loadmat(str(d / "TrainSet.mat"))
    tracks = m["tracks"]
    cell = next(c for c in tracks.flat if c.size)
    cell[0, 6] = cell[0, 5]
    sio.savemat(str(d / "TrainSet.mat"), {"traj": m["traj"], "tracks": tracks})
    with pytest.raises(TrackError) as e:
        read_cslstm_mat(d)
    _check(e.value, d / "TrainSet.mat", 7, "frame", "duplicate frame")


def test_cslstm_empty_truncated_and_missing_variable(tmp_path):
    d = _mat(tmp_path)
    p = d / "ValSet.mat"
    data = p.read_bytes()
    p.write_bytes(b"")
    with pytest.raises(TrackError, match="empty file"):
        read_cslstm_mat(d, skip_bad_tracks=True)
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(TrackError, match="ValSet.mat.*not a readable .mat file"):
        read_cslstm_mat(d, skip_bad_tracks=True)
    sio.savemat(str(p), {"traj": np.zeros((0, 47))})
    with pytest.raises(TrackError) as e:
        read_cslstm_mat(d, skip_bad_tracks=True)
    _check(e.value, p, None, "tracks", "missing variable")
    sio.savemat(str(p), {"traj": np.zeros((3, 5)), "tracks": np.empty((0, 0), object)})
    with pytest.raises(TrackError, match="at least 8 columns"):
        read_cslstm_mat(d)


# ------------------------------------------------------------------- validate unit


def test_read_text_table_line_numbers_with_blank_lines_and_crlf(tmp_path):
    p = tmp_path / "x.csv"
    p.write_bytes(b"a,b\r\n1,2\r\n\r\n3,4\r\n5\r\n6,7")
    tt = V.read_text_table(p, whitespace=False, header=True, required=("a", "b"))
    assert tt.lines.tolist() == [2, 4, 6]
    assert tt.frame["b"].tolist() == [2, 4, 7]
    assert tt.bad_lines.tolist() == [5] and tt.bad_nfields.tolist() == [1]
    assert tt.bad["a"].tolist() == ["5"]


def test_missing_final_newline_warns_with_the_last_line(tmp_path, caplog):
    path = F.write_ngsim_txt(tmp_path / "cut.txt")
    n_lines = len(path.read_text().splitlines())
    # A cut right after a complete field still parses; only the warning tells.
    path.write_bytes(path.read_bytes().rstrip(b"\r\n"))
    with caplog.at_level("WARNING"):
        assert len(read_ngsim(path)) == n_lines
    assert any("cut.txt" in r.getMessage() and f"({n_lines})" in r.getMessage()
               for r in caplog.records)
