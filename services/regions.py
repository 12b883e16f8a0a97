"""Per-region state core of `hvwatch worker`: pure data pieces, no I/O.

A region's local metric frame, the raw reports of a tile step, the committed blobs (detector state,
track rows, predictions) and the rules that act on them (the prediction error, the tile hand-over),
and their readers for GET /v1/targets. Nothing here touches Redis, the settings or the logs:
`services.worker` is the I/O loop around them, and these pieces are tested without servers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import orjson

from api.schemas import STEP_HZ
from services import blobs, keys, windows
from services.detectors import Detector, State
from services.geo import local_m_to_lonlat, lonlat_to_local_m, to_target_frame

HIST = windows.HIST_SAMPLES  # 31 samples, n-30 ... n
WARM_STEPS = HIST - 1 + windows.HORIZON_STEPS  # a target's first error comes 3.2 s after it is first seen


# ---------------------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class RegionFrame:
    """A region tile and its local metric frame (origin at the tile centre)."""

    region: str
    lat_index: int
    lon_index: int
    lon0: float
    lat0: float
    deg: float

    @staticmethod
    def of(region: str, deg: float) -> RegionFrame:
        lat_index, lon_index = keys.region_indices(region)
        lon0, lat0 = keys.region_centre(region, deg)
        return RegionFrame(region, lat_index, lon_index, lon0, lat0, deg)

    def to_m(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        x, y = lonlat_to_local_m(lon, lat, self.lon0, self.lat0)
        return np.stack([x, y], axis=-1)

    def to_lonlat(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return local_m_to_lonlat(xy[..., 0], xy[..., 1], self.lon0, self.lat0)

    def degrees_of_m(self, length_m: float) -> tuple[float, float]:
        """(degrees of lon, degrees of lat) that `length_m` east and north span in this frame."""
        east, north = lonlat_to_local_m(self.lon0 + 1.0, self.lat0 + 1.0, self.lon0, self.lat0)
        return length_m / float(east), length_m / float(north)

    def unwrap_lon(self, lon: np.ndarray) -> np.ndarray:
        """lon within 180 degrees of the tile's centre (may pass +-180), so that means of reports
        straddling the antimeridian stay there; the identity (same floats) everywhere else."""
        far = np.abs(lon - self.lon0) > 180.0
        return np.where(far, lon - 360.0 * np.sign(lon - self.lon0), lon) if far.any() else lon

    def owns(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        lon_index = keys.wrap_lon_index(np.floor(lon / self.deg).astype(np.int64), keys.lon_tiles(self.deg))
        return (np.floor(lat / self.deg) == self.lat_index) & (lon_index == self.lon_index)

    def near(self, lon: np.ndarray, lat: np.ndarray, margin_m: float) -> np.ndarray:
        dlat = margin_m / keys.M_PER_DEG
        dlon = margin_m / (keys.M_PER_DEG * max(math.cos(math.radians(self.lat0)), 1e-6))
        lat_lo, lon_lo = self.lat_index * self.deg, self.lon_index * self.deg
        east_of_lo = (lon - lon_lo + 180.0) % 360.0 - 180.0  # degrees east of the tile's west edge
        return (
            (lat >= lat_lo - dlat)
            & (lat < lat_lo + self.deg + dlat)
            & (east_of_lo >= -dlon)
            & (east_of_lo < self.deg + dlon)
        )


# ------------------------------------------------------------------------------------ observations


class Interner:
    """Vehicle id strings <-> dense int codes, local to this process."""

    def __init__(self) -> None:
        self.codes: dict[str, int] = {}
        self.names: list[str] = []

    def code(self, name: str) -> int:
        c = self.codes.get(name)
        if c is None:
            c = self.codes[name] = len(self.names)
            self.names.append(name)
        return c

    def codes_of(self, names: list[str]) -> np.ndarray:
        get = self.codes.get
        out = np.empty(len(names), dtype=np.int64)
        for i, name in enumerate(names):
            c = get(name)
            if c is None:
                c = self.code(name)
            out[i] = c
        return out

    def names_of(self, codes: np.ndarray) -> list[str]:
        names = self.names
        return [names[c] for c in codes.tolist()]

    def compacted(self, in_use: np.ndarray) -> tuple[Interner, np.ndarray]:
        """A new interner of only the codes `in_use`, numbered in their old order (arrays sorted by
        code stay sorted), and the table old code -> new code (-1: dropped) to remap arrays with."""
        keep = np.unique(in_use)
        table = np.full(len(self.names), -1, np.int64)
        table[keep] = np.arange(keep.size)
        fresh = Interner()
        fresh.names = [self.names[c] for c in keep.tolist()]
        fresh.codes = {name: i for i, name in enumerate(fresh.names)}
        return fresh, table


@dataclass
class TileStep:
    """The raw reports of one tile at one step, in arrival order, as read so far."""

    n_chunks: int = 0
    vehicle: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    observer: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    lon: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    own: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def parse_chunks(elements: list[bytes], interner: Interner) -> tuple[np.ndarray, ...]:
    """Observation-list elements (each the chunks of one request, `services.ingest`) -> report arrays."""
    vehicles: list[str] = []
    observers: list[str] = []
    lons: list[float] = []
    lats: list[float] = []
    owns: list[int] = []
    for element in elements:
        for cav_id, vids, lon, lat, own in orjson.loads(element):
            vehicles.extend(vids)
            observers.extend([cav_id] * len(vids))
            lons.extend(lon)
            lats.extend(lat)
            owns.extend(own)
    return (
        interner.codes_of(vehicles),
        interner.codes_of(observers),
        np.asarray(lons, dtype=np.float64),
        np.asarray(lats, dtype=np.float64),
        np.asarray(owns, dtype=bool),
    )


# ------------------------------------------------------------------------------------------ states

T = TypeVar("T")


class UnreadableBlob(ValueError):
    """A stored value that does not decode (corrupt, truncated, foreign, or of another version)."""


def _decoded(what: str, decode: Callable[[], T]) -> T:
    """decode(), with any way a malformed blob can fail it raised as one `UnreadableBlob`."""
    try:
        return decode()
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
        raise UnreadableBlob(f"unreadable {what}: {type(exc).__name__}: {exc}") from exc


def _rows_agree(what: str, n: int, arrays: dict[str, np.ndarray], kinds: dict[str, str]) -> None:
    """Each array in `kinds` has one row per id and the kind of number it holds ('i' integers, 'f'
    floats): a blob with steps as floats or positions as booleans decodes, and fails later, inside."""
    for name, kind in kinds.items():
        if arrays[name].ndim == 0 or len(arrays[name]) != n:
            raise ValueError(f"{what} field {name!r} has {np.shape(arrays[name])} rows for {n} ids")
        if arrays[name].dtype.kind != kind:
            raise ValueError(f"{what} field {name!r} holds {arrays[name].dtype}, not {kind} numbers")


@dataclass
class RegionState:
    """What the detector keeps per target of a region (committed with `COMMIT_LUA`)."""

    step: int  # last committed step, -1 before the first commit
    ids: list[str]
    det: State
    last_step: np.ndarray  # int64: last step the target was processed at
    first_step: np.ndarray  # int64: first step it was seen by this service (for 'warming')
    last_alarm: np.ndarray  # int64, -1 none
    z_lon: np.ndarray
    z_lat: np.ndarray
    index: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.index = {name: i for i, name in enumerate(self.ids)}

    @staticmethod
    def empty(detector: Detector) -> RegionState:
        z = np.zeros(0, np.int64)
        return RegionState(-1, [], detector.init(0), z, z.copy(), z.copy(), np.zeros(0), np.zeros(0))

    def to_blob(self, detector: Detector, region: str) -> bytes:
        meta = {"ids": self.ids, "region": region, "detector": detector.kind, "threshold": detector.threshold,
                "detector_id": detector.identity()}
        det = np.frombuffer(detector.state_to_bytes(self.det), dtype=np.uint8)
        return blobs.pack(
            meta,
            {
                "det": det,
                "last_step": self.last_step,
                "first_step": self.first_step,
                "last_alarm": self.last_alarm,
                "z_lon": self.z_lon,
                "z_lat": self.z_lat,
            },
        )

    @staticmethod
    def from_blob(step: int, blob: bytes, detector: Detector | None) -> tuple[RegionState, dict[str, Any]]:
        """The committed state; with `detector`, statistics summed under another calibration (a
        redeployed worker: other kind, f or g) restart at zero, and `meta["restarted"]` says so.
        Raises `UnreadableBlob` for bytes that are not such a state."""
        return _decoded("region state", lambda: RegionState._from_blob(step, blob, detector))

    @staticmethod
    def _from_blob(step: int, blob: bytes, detector: Detector | None) -> tuple[RegionState, dict[str, Any]]:
        meta, arr = blobs.unpack(blob)
        ids = list(meta["ids"])
        rows = {"last_step": "i", "first_step": "i", "last_alarm": "i", "z_lon": "f", "z_lat": "f"}
        _rows_agree("region state", len(ids), arr, rows)
        meta["restarted"] = detector is not None and meta.get("detector_id") != detector.identity()
        if meta["restarted"]:
            det = detector.init(len(ids))
        elif detector is not None:
            det = detector.state_from_bytes(arr["det"].tobytes())
        else:
            from services.detectors import state_from_bytes

            det = state_from_bytes(arr["det"].tobytes())[1]
        if any(len(v) != len(ids) for v in det.values()):
            raise ValueError(f"region state's detector rows do not match its {len(ids)} ids")
        state = RegionState(
            step,
            ids,
            det,
            arr["last_step"],
            arr["first_step"],
            arr["last_alarm"],
            arr["z_lon"],
            arr["z_lat"],
        )
        return state, meta


@dataclass
class TrackState:
    """Per target of a region: the heading fallback chain and the latest prediction (for the API)."""

    ids: list[str]
    heading: np.ndarray  # last heading estimated from motion, NaN none
    window_step: np.ndarray  # int64: last step a window (prediction) was made at
    pred: np.ndarray  # float64 [K, 5]: lon, lat, sigma_x, sigma_y, rho of the latest first point
    index: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.index = {name: i for i, name in enumerate(self.ids)}

    @staticmethod
    def empty() -> TrackState:
        return TrackState([], np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 5)))

    def to_blob(self) -> bytes:
        return blobs.pack(
            {"ids": self.ids}, {"heading": self.heading, "window_step": self.window_step, "pred": self.pred}
        )

    @staticmethod
    def from_blob(blob: bytes) -> TrackState:
        """Raises `UnreadableBlob` for bytes that are not a track state."""

        def decode() -> TrackState:
            meta, arr = blobs.unpack(blob)
            ids = list(meta["ids"])
            _rows_agree("track state", len(ids), arr, {"heading": "f", "window_step": "i", "pred": "f"})
            return TrackState(ids, arr["heading"], arr["window_step"], arr["pred"].reshape(len(ids), 5))

        return _decoded("track state", decode)


@dataclass
class PredBlob:
    """First predicted point of every target predicted at one region step (for the error at +2)."""

    ids: list[str]
    origin_lon: np.ndarray
    origin_lat: np.ndarray
    heading: np.ndarray
    pred: np.ndarray  # float32 [K, 5], target frame of the prediction's t0
    index: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.index = {name: i for i, name in enumerate(self.ids)}

    @staticmethod
    def empty() -> PredBlob:
        """No target predicted at the step (none had 3 s of history, or the step was shed)."""
        return PredBlob([], np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 5), np.float32))

    def to_blob(self) -> bytes:
        return blobs.pack(
            {"ids": self.ids},
            {
                "origin_lon": self.origin_lon,
                "origin_lat": self.origin_lat,
                "heading": self.heading,
                "pred": self.pred,
            },
        )

    @staticmethod
    def from_blob(blob: bytes) -> PredBlob:
        """Raises `UnreadableBlob` for bytes that are not a prediction blob."""

        def decode() -> PredBlob:
            meta, arr = blobs.unpack(blob)
            ids = list(meta["ids"])
            _rows_agree("prediction blob", len(ids), arr,
                        {"origin_lon": "f", "origin_lat": "f", "heading": "f", "pred": "f"})
            pred = arr["pred"].reshape(len(ids), 5)
            return PredBlob(ids, arr["origin_lon"], arr["origin_lat"], arr["heading"], pred)

        return _decoded("prediction blob", decode)


def prediction_errors_m(
    pred_first: np.ndarray, origin_xy: np.ndarray, heading_rad: np.ndarray, z_xy: np.ndarray
) -> np.ndarray:
    """‖Z − μ‖ exactly as `services.errors` computes it offline: Z in the target frame of the
    prediction's t0, cast to float32 like the offline future points, minus μ (float32)."""
    lat, along = to_target_frame(z_xy[:, 0], z_xy[:, 1], origin_xy[:, 0], origin_xy[:, 1], heading_rad)
    z_frame = np.stack([lat, along], axis=-1).astype(np.float32).astype(np.float64)
    d = np.asarray(pred_first[:, :2], dtype=np.float32).astype(np.float64) - z_frame
    return np.hypot(d[:, 0], d[:, 1])


# --------------------------------------------------------------------------------------- track rows


def track_rows(tr: TrackState, names: list[str]) -> np.ndarray:
    """Row of each name in a region's track state, appending (NaN heading, no window) the new ones."""
    new = [n for n in dict.fromkeys(names) if n not in tr.index]
    if new:
        start = len(tr.ids)
        tr.ids.extend(new)
        for i, name in enumerate(new):
            tr.index[name] = start + i
        k = len(new)
        tr.heading = np.concatenate([tr.heading, np.full(k, np.nan)])
        tr.window_step = np.concatenate([tr.window_step, np.full(k, -1, np.int64)])
        tr.pred = np.concatenate([tr.pred, np.full((k, 5), np.nan)])
    index = tr.index
    return np.fromiter((index[n] for n in names), np.int64, len(names))


def fresher_rows(names: list[str], dst_index: dict[str, int], dst_step: np.ndarray,
                 src_index: dict[str, int], src_step: np.ndarray, before_step: int) -> list[tuple[str, int]]:
    """The hand-over rule: (name, row in the source) of each of `names` that the source holds at a
    later step than the destination, or that the destination lacks, and before `before_step` (the
    step being processed: a source region ahead in time, owned by a worker further on, holds rows of
    later steps, which must not be carried back into the past, where they would count twice)."""
    take = []
    for name in names:
        j = src_index.get(name)
        if j is None or src_step[j] >= before_step:
            continue
        i = dst_index.get(name)
        if i is None or dst_step[i] < src_step[j]:
            take.append((name, j))
    return take


def adopt_fresher_rows(dst: TrackState, src: TrackState, names: list[str], before_step: int) -> None:
    """Copy into `dst` the rows of `names` that `src` holds with a newer window step before
    `before_step` (a tile hand-over)."""
    for name, j in fresher_rows(names, dst.index, dst.window_step, src.index, src.window_step, before_step):
        _set_track_row(dst, name, src.heading[j], src.window_step[j], src.pred[j])


def _set_track_row(
    tr: TrackState, name: str, heading: float | None, window_step: int, pred: np.ndarray | None
) -> None:
    i = tr.index.get(name)
    if i is None:
        i = len(tr.ids)
        tr.ids.append(name)
        tr.index[name] = i
        tr.heading = np.append(tr.heading, np.nan)
        tr.window_step = np.append(tr.window_step, np.int64(-1))
        tr.pred = np.vstack([tr.pred, np.full((1, 5), np.nan)])
    if heading is not None:
        tr.heading[i] = heading
    tr.window_step[i] = max(int(tr.window_step[i]), int(window_step))
    if pred is not None:
        tr.pred[i] = pred


# ------------------------------------------------------------------------------ the target index


TARGET_INDEX_REFRESH_MS = 10_000  # a target's index entry is written again at most this often


class TargetIndex:
    """Which index entries (`keys.target_region`: target -> the region that last saw it, one per
    partition) a worker's commit must write, so GET /v1/targets reads one region per partition at
    most instead of every region's state.

    An entry is written when a target is seen in a region other than the one its partition's entry
    names, or when the entry is `refresh_ms` old; it lives `ttl_ms(data_ttl_ms)`, so it outlives by
    at most `refresh_ms` the region row it points to (that row goes with the forget window / region
    data TTL after the target's last sighting). One worker owns a partition, so its memory of what it
    wrote is the partition's truth; a worker taking a partition over starts empty and writes each
    target once more."""

    def __init__(self, refresh_ms: int = TARGET_INDEX_REFRESH_MS) -> None:
        self.refresh_ms = refresh_ms
        self._written: dict[int, dict[str, tuple[str, int]]] = {}
        self._swept_ms: dict[int, int] = {}  # when each partition's map was last cleared of expired entries

    def ttl_ms(self, data_ttl_ms: int) -> int:
        return data_ttl_ms + self.refresh_ms

    def due(self, partition: int, region: str, seen_ids: list[str], now_ms: int) -> list[str]:
        """Of the targets seen in `region` at its step being committed, those whose entry to write."""
        written = self._written.get(partition, {})
        out = []
        for target in seen_ids:
            last = written.get(target)
            if last is None or last[0] != region or now_ms - last[1] >= self.refresh_ms:
                out.append(target)
        return out

    def wrote(self, partition: int, region: str, target_ids: list[str], now_ms: int,
              data_ttl_ms: int) -> None:
        """Record entries the commit wrote; once per entry lifetime, forget those expired (a
        partition's map holds the targets it saw within about two lifetimes)."""
        written = self._written.setdefault(partition, {})
        for target in target_ids:
            written[target] = (region, now_ms)
        ttl_ms = self.ttl_ms(data_ttl_ms)
        swept_ms = self._swept_ms.setdefault(partition, now_ms)
        if now_ms - swept_ms >= ttl_ms:
            self._swept_ms[partition] = now_ms
            for target in [t for t, (_r, ms) in written.items() if ms < now_ms - ttl_ms]:
                del written[target]

    def drop(self, partition: int) -> None:
        """A partition given up: its next owner writes its own entries."""
        self._written.pop(partition, None)
        self._swept_ms.pop(partition, None)


# ------------------------------------------------------------------------------ reading for the API


def target_view(
    region: str, step: int, blob: bytes, track_blob: bytes | None, target_id: str, alarm_mode_steps: int = 30
) -> dict[str, Any] | None:
    """A target's view (`api.schemas.TargetView` fields) from its region's committed blobs, None if absent."""
    state, meta = RegionState.from_blob(step, blob, None)
    i = state.index.get(target_id)
    if i is None:
        return None
    stat = float(state.det["stat"][i])
    n_samples = int(state.det["n_updates"][i])
    last_step = int(state.last_step[i])
    last_alarm = int(state.last_alarm[i])
    if last_step - int(state.first_step[i]) < WARM_STEPS and n_samples == 0:
        mode = "warming"
    elif last_alarm >= 0 and last_step - last_alarm <= alarm_mode_steps:
        mode = "alarm"
    else:
        mode = "normal"
    return {
        "target_id": target_id,
        "region": region,
        "step": last_step,
        "t": round(last_step / STEP_HZ, 1),
        "lat": float(state.z_lat[i]),
        "lon": float(state.z_lon[i]),
        "statistic": stat,
        "threshold": float(meta["threshold"]),
        "mode": mode,
        "n_samples": n_samples,
        "last_alarm_step": None if last_alarm < 0 else last_alarm,
        "prediction": None if track_blob is None else target_prediction(track_blob, target_id),
    }


def target_prediction(track_blob: bytes, target_id: str) -> dict[str, Any] | None:
    """The latest first predicted point of a target (`api.schemas.TargetView.prediction`) from its
    region's track blob, None if it has none."""
    tr = TrackState.from_blob(track_blob)
    j = tr.index.get(target_id)
    if j is None or not np.isfinite(tr.pred[j]).all():
        return None
    lon, lat, sx, sy, rho = (float(x) for x in tr.pred[j])
    return {
        "step": int(tr.window_step[j]) + windows.HORIZON_STEPS,
        "lat": lat,
        "lon": lon,
        "sigma_x_m": sx,
        "sigma_y_m": sy,
        "rho": rho,
    }
