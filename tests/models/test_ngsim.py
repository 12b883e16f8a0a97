"""NGSIM loader on small files written here in the public format: units, frames, recording keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.ngsim import COLUMNS, FT_M, NgsimFormatError, ngsim_windows, read_ngsim

SPEED_FTPS = 60.0


def ngsim_rows(
    vehicle_id: int, frames: range, local_x_ft: float, y0_ft: float, start_ms: int
) -> list[list[float]]:
    rows = []
    for f in frames:
        t_s = f * 0.1
        rows.append(
            [
                vehicle_id,
                f,
                len(frames),
                start_ms + 100 * f,
                local_x_ft,
                y0_ft + SPEED_FTPS * t_s,
                6_000_000.0,
                2_000_000.0,
                15.0,
                6.0,
                2,
                SPEED_FTPS,
                0.0,
                1 + int(local_x_ft // 12),
                0,
                0,
                0.0,
                0.0,
            ]
        )
    return rows


def recordings() -> list[list[float]]:
    # Recording A (starts at t = 1_118_846_980 s): vehicle 1 in lane 1, vehicle 2 one lane right, 20 ft ahead.
    # Recording B starts 15 min later with the same ids, overlapping frames and positions: it must not mix.
    a0, b0 = 1_118_846_980_000, 1_118_846_980_000 + 900_000
    rows = ngsim_rows(1, range(10, 120), 6.0, 100.0, a0) + ngsim_rows(2, range(10, 120), 18.0, 120.0, a0)
    rows += ngsim_rows(1, range(10, 120), 6.0, 110.0, b0)
    return rows


def write_txt(path: Path, rows: list[list[float]]) -> Path:
    with open(path, "w") as f:
        for r in rows:
            f.write("   ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in r) + "\n")
    return path


def test_read_converts_feet_and_keys_recordings(tmp_path: Path) -> None:
    rows = read_ngsim(write_txt(tmp_path / "trajectories-0750am-0805am.txt", recordings()))
    assert len(rows.frame) == 330
    assert set(rows.recording) == {
        "trajectories-0750am-0805am@1118846980",
        "trajectories-0750am-0805am@1118847880",
    }
    keys = set(rows.track_key)
    assert len(keys) == 3
    first = np.flatnonzero((rows.vehicle_id == 2) & (rows.frame == 10))[0]
    assert rows.east_m[first] == pytest.approx((120.0 + 60.0) * FT_M)
    assert rows.north_m[first] == pytest.approx(-18.0 * FT_M)
    assert rows.lane[first] == 2


def test_windows_in_metres_with_lateral_to_the_right(tmp_path: Path) -> None:
    w = ngsim_windows(write_txt(tmp_path / "t.txt", recordings()), stride=10)
    one_a = np.flatnonzero(w.vid == "t@1118846980:1")
    # frames 10..119: t0 from 40 (3 s of history) to 69 (5 s of future), on the grid
    assert w.t0_step[one_a].tolist() == [40, 50, 60]
    hist_m = SPEED_FTPS * FT_M * 3.0
    np.testing.assert_allclose(w.target_hist[one_a[0], :, 1], np.linspace(-hist_m, 0.0, 16), atol=1e-4)
    np.testing.assert_allclose(w.target_hist[one_a[0], :, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(w.future[one_a[0], -1], [0.0, SPEED_FTPS * FT_M * 5.0], atol=1e-4)
    assert w.heading_rad[one_a[0]] == pytest.approx(0.0, abs=1e-9)
    # vehicle 2 of the same recording, 12 ft right and 20 ft ahead, is the only neighbour
    assert w.nbr_mask[one_a].sum(axis=1).tolist() == [1, 1, 1]
    np.testing.assert_allclose(w.nbr_hist[one_a[0], 0, -1], [12 * FT_M, 20 * FT_M], atol=1e-4)
    # vehicle 1 of recording B is 10 ft ahead of A's vehicle 1 at the same frames: never its neighbour
    one_b = np.flatnonzero(w.vid == "t@1118847880:1")
    assert len(one_b) == 3 and w.nbr_mask[one_b].sum() == 0


def test_csv_with_header_and_location(tmp_path: Path) -> None:
    header = list(COLUMNS) + ["Location"]
    path = tmp_path / "ngsim.csv"
    with open(path, "w") as f:
        f.write(",".join(h.lower() if h == "v_Length" else h for h in header) + "\n")
        for r in recordings():
            f.write(",".join(str(v) for v in r) + ",us-101\n")
    rows = read_ngsim(path)
    assert set(rows.recording) == {"us-101@1118846980", "us-101@1118847880"}
    w = ngsim_windows(path)
    assert len(w) == 9


def test_bad_files_name_the_field(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("Vehicle_ID,Frame_ID,Local_X\n1,2,3\n")
    with pytest.raises(NgsimFormatError, match="Global_Time"):
        read_ngsim(path)
    short = tmp_path / "short.txt"
    short.write_text("1 2 3\n")
    with pytest.raises(NgsimFormatError, match="18 columns"):
        read_ngsim(short)
    dup = write_txt(tmp_path / "dup.txt", recordings()[:5] + recordings()[:1])
    with pytest.raises(NgsimFormatError, match="Frame_ID"):
        ngsim_windows(dup)


HEADER = ",".join(COLUMNS)
ROW = "1,10,100,1118846981000,6,100,6000000,2000000,15,6,2,60,0,1,0,0,0,0"


def _csv(*rows: str) -> str:
    return "\n".join([HEADER, *rows]) + "\n"


def _txt(*rows: str) -> str:
    return "\n".join(r.replace(",", " ") for r in rows) + "\n"


LANE_A = ROW.replace(",1,0,0,0,0", ",a,0,0,0,0")


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("ragged.csv", _csv(ROW, "1,11,100"), "not a valid CSV.*Expected 18 columns"),
        ("frame.csv", _csv(ROW, ROW.replace("1,10,", "1,x,", 1)), "column Frame_ID, row 2: 'x'"),
        ("lane.csv", _csv(ROW, LANE_A), "column Lane_ID, row 2: 'a'"),
        ("neg_vehicle.csv", _csv(ROW.replace("1,10,", "-5,10,", 1)), "column Vehicle_ID, row 1: -5"),
        ("neg_frame.txt", _txt(ROW.replace("1,10,", "1,-10,", 1)), "column Frame_ID, row 1"),
        ("half_frame.csv", _csv(ROW.replace("1,10,", "1,10.5,", 1)), "Frame_ID.*whole number"),
        ("empty_cell.csv", _csv(ROW.replace("1,10,", "1,,", 1)), "Frame_ID, row 1: an empty cell"),
        ("word.txt", _txt(ROW, LANE_A), "column Lane_ID, row 2: 'a' is not a number"),
    ],
)
def test_malformed_values_name_file_column_and_row(tmp_path: Path, name: str, text: str, match: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(NgsimFormatError, match=match) as err:
        ngsim_windows(path)
    assert str(path) in str(err.value)


def test_non_utf8_bytes_are_a_format_error(tmp_path: Path) -> None:
    txt = tmp_path / "latin.txt"
    txt.write_bytes(ROW.replace(",", " ").encode() + b"\n1 10\xff 3\n")
    with pytest.raises(NgsimFormatError, match="line 2 is not UTF-8"):
        read_ngsim(txt)
    csv = tmp_path / "latin.csv"
    csv.write_bytes(f"{HEADER}\n".encode() + ROW.encode().replace(b"1,10,", b"\xff\xfe,10,", 1) + b"\n")
    with pytest.raises(NgsimFormatError, match="column Vehicle_ID, row 1"):
        read_ngsim(csv)


@pytest.mark.parametrize("text", [f"{HEADER}\n", f"{HEADER}\n{ROW}\n", ROW.replace(",", " ") + "\n"])
def test_too_short_files_give_no_windows(tmp_path: Path, text: str) -> None:
    # eval-predict turns an empty result into "has no track with 3 s of history"
    path = tmp_path / "short.csv"
    path.write_text(text)
    assert len(ngsim_windows(path)) == 0


def test_eval_predict_names_the_bad_ngsim_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from services.cli import main

    path = tmp_path / "one.csv"
    path.write_text(f"{HEADER}\n{ROW}\n")
    assert main(["eval-predict", "--scenario", "highway", "--ngsim", str(path)]) == 2
    assert "no track with 3 s of history" in capsys.readouterr().err
    path.write_text(f"{HEADER}\n{ROW.replace('1,10,', '1,x,', 1)}\n")
    assert main(["eval-predict", "--scenario", "highway", "--ngsim", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "Frame_ID" in err and str(path) in err and "\n" not in err
