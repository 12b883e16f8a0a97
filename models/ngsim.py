"""NGSIM vehicle trajectories (US-101 / I-80 format) -> the same windows as the simulated runs, in metres.

Format: the public NGSIM columns Vehicle_ID, Frame_ID, Total_Frames, Global_Time, Local_X, Local_Y,
Global_X, Global_Y, v_Length, v_Width, v_Class, v_Vel, v_Acc, Lane_ID, Preceding, Following,
Space_Headway, Time_Headway (feet, 10 Hz, Global_Time in ms). Accepted as:
- whitespace-separated without a header, those 18 columns in that order (the original .txt files);
- CSV (comma) with a header naming at least Vehicle_ID, Frame_ID, Global_Time, Local_X, Local_Y
  (case-insensitive; extra columns such as Location, O_Zone, Direction are allowed).

Frames: Local_Y (along the road, direction of travel) becomes east and Local_X (lateral, growing to
the right of travel) becomes south, both in metres; so the direction of travel is heading 0 (the
windows' fallback heading) and the target frame's x (lateral, positive right) grows with Local_X.

Recordings: vehicle ids repeat across recordings, so a track is keyed by (recording, Vehicle_ID).
A recording is (the Location column if present, else the file name; and the recording's start
time). The start time is Global_Time − 100 ms × Frame_ID, rounded to the second: it is constant
within one recording (Frame_ID counts 10 Hz frames from its start) and differs between the
15-minute periods even though their Global_Times are contiguous. The step is Frame_ID.
Neighbour lane width: NGSIM's 12 ft lanes (3.66 m). Every vehicle is a target (no CAVs; kind 0).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from models.dataset import TRAIN_STRIDE, Tracks, Windows, build_windows

FT_M = 0.3048
NGSIM_LANE_WIDTH_M = 12 * FT_M
FRAME_MS = 100
COLUMNS = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following",
    "Space_Headway", "Time_Headway",
)  # fmt: skip
REQUIRED = ("Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y")
RECORDING_STEP_SPACING = 1_000_000  # recordings' steps are kept this far apart (a multiple of the strides)


class NgsimFormatError(ValueError):
    """The file is not in the NGSIM trajectory format; the message names the bad field."""


@dataclass(frozen=True)
class NgsimRows:
    """One row per (vehicle, frame), in metres, with its recording."""

    recording: np.ndarray  # str [N], e.g. "us-101@1118846980"
    vehicle_id: np.ndarray  # int64 [N]
    frame: np.ndarray  # int64 [N]
    east_m: np.ndarray  # float64 [N] = Local_Y in metres
    north_m: np.ndarray  # float64 [N] = -Local_X in metres
    lane: np.ndarray  # int64 [N] Lane_ID (-1 when absent)

    @property
    def track_key(self) -> np.ndarray:
        return np.char.add(np.char.add(self.recording.astype(str), ":"), self.vehicle_id.astype(str))


def _first_line(path: Path) -> str:
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.strip():
                return line
    raise NgsimFormatError(f"{path}: the file is empty")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _to_float(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def _numbers(path: Path, name: str, values: np.ndarray, *, whole: bool = False) -> np.ndarray:
    """Column `name` as float64. A value that is missing, not a number or (`whole`) not a whole number
    >= 0 is an NgsimFormatError naming the file, the column and the first bad row (1 = the first
    row after any header)."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):  # text in a numeric column (pyarrow kept it as strings)
        arr = np.array([_to_float(v) for v in values], dtype=np.float64)
    bad = ~np.isfinite(arr)
    if whole:
        bad |= (arr != np.round(arr)) | (arr < 0)
    if bad.any():
        i = int(np.argmax(bad))
        what = "a whole number >= 0" if whole else "a number"
        value = values[i].item() if isinstance(values[i], np.generic) else values[i]
        shown = "an empty cell" if value is None else repr(value)
        raise NgsimFormatError(f"{path}: column {name}, row {i + 1}: {shown} is not {what}")
    return arr


def read_ngsim(path: str | Path) -> NgsimRows:
    """Read an NGSIM trajectory file (see the module docstring for the accepted layouts)."""
    path = Path(path)
    if not path.is_file():
        raise NgsimFormatError(f"{path} is not a file")
    first = _first_line(path)
    columns: dict[str, np.ndarray]
    location: np.ndarray | None = None
    if "," in first and not _is_number(first.split(",")[0].strip()):
        import pyarrow as pa
        import pyarrow.csv as pacsv

        try:
            table = pacsv.read_csv(path)
        except pa.ArrowInvalid as exc:  # a ragged row, a bad quote
            raise NgsimFormatError(f"{path}: not a valid CSV file ({exc})") from None
        names = {n.strip().lower(): n for n in table.column_names}
        for need in REQUIRED:
            if need.lower() not in names:
                raise NgsimFormatError(f"{path}: missing column {need}")
        columns = {}
        for col in COLUMNS:
            if col.lower() in names:
                columns[col] = np.asarray(table.column(names[col.lower()]).to_numpy(zero_copy_only=False))
        if "location" in names:
            location = np.asarray(table.column(names["location"]).to_pylist(), dtype=object).astype(str)
    else:
        sep = "," if "," in first else None
        data = path.read_bytes()
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = data.count(b"\n", 0, exc.start) + 1
            raise NgsimFormatError(f"{path}: line {line} is not UTF-8 text (byte {exc.start})") from None
        tokens = text.replace(",", " ").split() if sep else text.split()
        try:
            values = np.array(tokens, dtype=np.float64)
        except ValueError:
            i = next(i for i, t in enumerate(tokens) if not _is_number(t))  # only on error: name it
            row, col = divmod(i, len(COLUMNS))
            where = f"column {COLUMNS[col]}, row {row + 1}"
            raise NgsimFormatError(f"{path}: {where}: {tokens[i]!r} is not a number") from None
        if len(values) % len(COLUMNS):
            raise NgsimFormatError(f"{path}: expected {len(COLUMNS)} columns per row ({', '.join(COLUMNS)})")
        table_values = values.reshape(-1, len(COLUMNS))
        columns = {c: table_values[:, i] for i, c in enumerate(COLUMNS)}
    # every value used must be a number (ids and frames whole and >= 0) before any cast to int
    for need in REQUIRED:
        columns[need] = _numbers(path, need, columns[need], whole=need in ("Vehicle_ID", "Frame_ID"))
    if "Lane_ID" in columns:
        columns["Lane_ID"] = _numbers(path, "Lane_ID", columns["Lane_ID"], whole=True)
    frame = columns["Frame_ID"].astype(np.int64)
    if frame.max(initial=0) >= RECORDING_STEP_SPACING:
        row = int(np.argmax(frame >= RECORDING_STEP_SPACING))
        raise NgsimFormatError(f"{path}: column Frame_ID, row {row + 1}: not below {RECORDING_STEP_SPACING}")
    global_ms = columns["Global_Time"]
    start_s = np.round((global_ms - FRAME_MS * frame) / 1000.0).astype(np.int64)
    source = location if location is not None else np.full(len(frame), path.stem, dtype=object).astype(str)
    recording = np.char.add(np.char.add(source.astype(str), "@"), start_s.astype(str))
    lane = np.asarray(columns["Lane_ID"], dtype=np.int64) if "Lane_ID" in columns else np.full(len(frame), -1)
    return NgsimRows(
        recording=recording,
        vehicle_id=np.asarray(columns["Vehicle_ID"], dtype=np.int64),
        frame=frame,
        east_m=np.asarray(columns["Local_Y"], dtype=np.float64) * FT_M,
        north_m=-np.asarray(columns["Local_X"], dtype=np.float64) * FT_M,
        lane=lane,
    )


def ngsim_tracks(rows: NgsimRows) -> tuple[Tracks, np.ndarray]:
    """(Tracks over every (recording, vehicle) track, their keys "recording:vehicle_id")."""
    keys, code = np.unique(rows.track_key, return_inverse=True)
    recordings, rec_code = np.unique(rows.recording, return_inverse=True)
    if rows.frame.max(initial=0) >= RECORDING_STEP_SPACING:
        raise NgsimFormatError(f"Frame_ID must be below {RECORDING_STEP_SPACING}")
    step = rec_code.astype(np.int64) * RECORDING_STEP_SPACING + rows.frame
    order = np.lexsort((step, code))
    dup = (np.diff(code[order]) == 0) & (np.diff(step[order]) == 0)
    if dup.any():
        k = keys[code[order][1:][dup][0]]
        raise NgsimFormatError(f"Frame_ID: track {k} has two rows for one frame")
    xy = np.stack([rows.east_m, rows.north_m], axis=-1)
    tracks = Tracks.from_rows(step, code, xy, np.ones(len(step), dtype=bool), len(keys))
    return tracks, keys


def ngsim_windows(
    path: str | Path, *, stride: int = TRAIN_STRIDE, need_future: bool = True, progress: bool = False
) -> Windows:
    """Windows (as `models.dataset`) of every vehicle of an NGSIM file; t0_step is the frame."""
    rows = read_ngsim(path)
    try:
        tracks, keys = ngsim_tracks(rows)
    except NgsimFormatError as exc:
        raise NgsimFormatError(f"{path}: {exc}") from None
    n = len(keys)
    w = build_windows(
        tracks,
        keys,
        np.zeros(n, dtype=np.int64),
        np.full(n, -1),
        np.arange(n),
        stride=stride,
        need_future=need_future,
        lane_width_m=NGSIM_LANE_WIDTH_M,
        progress=progress,
    )
    return replace(w, t0_step=(w.t0_step % RECORDING_STEP_SPACING).astype(np.int32))
