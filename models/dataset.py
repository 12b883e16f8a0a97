"""Dataset windows for training and evaluation, built from a simulated run and its perception. Cached.

One window = one target HV at one t0: the model inputs of `services.windows` (history, neighbour
slots, target frame) plus the 25 future points and labels. Choices (PROTOCOL §2-3):

- Inputs AND future targets are OBSERVED positions: `loadtest.perception.observe_run(run,
  noise_level, share, seed)` gives each row's fused position and whether any CAV saw it; the system
  never sees ground truth. A future point the CAVs did not see is masked (`future_valid`).
  With `share=False` (MEATP without shared information) every INPUT is what the target's ego
  CAV (the CAV nearest the target at t0) perceives itself: the target's history, which neighbours
  exist and their histories (`iter_ego_windows`, from `perception.perceive_rows`). Per-vehicle
  fusion without sharing (`observe_run(share=False)`: each vehicle as its own nearest CAV sees it)
  would let every neighbour be seen by a different CAV, i.e. still share. The future is always the
  fleet's fused observation, the Z the detector is shown.
- Targets are HVs (kind != 2). A window exists at t0 = n when the target is in the run at n-30 and
  (with `need_future`) at n+50, and it was observed at n (t0) and at n-30 (so the system has
  watched it for the whole 3 s; gaps inside are filled per `services.windows`). t0 is on the global
  step grid `n % stride == 0` (stride 10 = 1 s for training, to reduce correlation; 1 for detection).
- Neighbours: every vehicle (HV or CAV) observed at t0, selected by `services.windows`. The
  lane width is the run's `meta["lane_width_m"]`.
- Heading: from the target's own observed history; when it barely moved, the heading of its most
  recent earlier window that had one, else 0 (east, the built-in roads' direction).
- Training default: noise level 0 with sharing for `meatp`/`cslstm`, noise 0 without sharing for
  `meatp-noshare` (the networks learn driving, the detector's calibration absorbs the noise per
  level, PROTOCOL §4); evaluation builds windows at the requested noise level.
- Split (`split_vehicles`): by vehicle id, stratified by kind so that the test split holds 30 % of
  the abnormal vehicles too (PROTOCOL §4 needs 300 of them): within each kind, ids sorted, permuted
  by seed, 30 % test, the rest train, of which 10 % validation.

Cache: `.cache/datasets/<hash>.npz`, the hash over the run's meta.json and file stamp plus every
build parameter and `DATASET_VERSION`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from services.paths import CACHE_DIR
from services.windows import (
    FUTURE_SAMPLES,
    HIST_POINTS,
    HIST_SAMPLES,
    N_MAX,
    estimate_heading,
    future_points,
    inputs_from_tracks,
    neighbour_candidates,
    neighbour_radius_m,
    select_neighbours,
)

DATASET_CACHE = CACHE_DIR / "datasets"
DATASET_VERSION = 1
TRAIN_STRIDE = 10
CHUNK_WINDOWS = 20_000
TEST_SHARE = 0.3
VAL_SHARE_OF_TRAIN = 0.1
CAV_KIND = 2


class NoWindowsError(ValueError):
    """A run (or its chosen vehicles) gives no window: no HV was watched for 3 s of history (and,
    when the future is needed, 5 s after); the message names the run."""


# ------------------------------------------------------------------------------------------- split


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # vehicle ids (str), sorted
    val: np.ndarray
    test: np.ndarray

    def of(self, ids: np.ndarray) -> np.ndarray:
        """Per id: 'train' / 'val' / 'test' (or '' for an id in none)."""
        out = np.full(len(ids), "", dtype=object)
        for name in ("train", "val", "test"):
            out[np.isin(ids, getattr(self, name))] = name
        return out


def split_vehicles(ids: np.ndarray | list[str], seed: int = 0, strata: np.ndarray | None = None) -> Split:
    """Split vehicle ids 70 % train / 30 % test, 10 % of train validation, deterministically by seed.

    With `strata` (one label per id, e.g. kind) each stratum is split on its own. Pure: the result
    depends only on the set of (id, stratum) pairs and the seed, not on their order.
    """
    ids = np.asarray(ids, dtype=object).astype(str)
    labels = np.zeros(len(ids), dtype=np.int64) if strata is None else np.asarray(strata, dtype=np.int64)
    if labels.shape != ids.shape:
        raise ValueError(f"strata must have one label per id ({len(ids)}), got {labels.shape}")
    if len(np.unique(ids)) != len(ids):
        raise ValueError("ids must be unique")
    parts: dict[str, list[np.ndarray]] = {"train": [], "val": [], "test": []}
    for label in np.unique(labels):
        group = np.sort(ids[labels == label])
        rng = np.random.default_rng([seed, int(label) + 1_000])
        group = group[rng.permutation(len(group))]
        n_test = int(round(TEST_SHARE * len(group)))
        n_val = int(round(VAL_SHARE_OF_TRAIN * (len(group) - n_test)))
        parts["test"].append(group[:n_test])
        parts["val"].append(group[n_test : n_test + n_val])
        parts["train"].append(group[n_test + n_val :])
    return Split(
        **{k: np.sort(np.concatenate(v)) if v else np.array([], dtype=str) for k, v in parts.items()}
    )


def run_split(run, seed: int = 0) -> Split:
    """The PROTOCOL split of a run's HVs (CAVs are never targets), stratified by kind."""
    kind = _vehicle_kind(run)
    hv = np.flatnonzero(kind != CAV_KIND)
    return split_vehicles(np.asarray(run.vehicle_ids)[hv], seed=seed, strata=kind[hv])


def _vehicle_kind(run) -> np.ndarray:
    kind = np.full(len(run.vehicle_ids), -1, dtype=np.int64)
    kind[run.vid_code] = run.kind
    return kind


# ----------------------------------------------------------------------------------------- windows


@dataclass(frozen=True)
class Windows:
    """Arrays over W windows (one target at one t0). `vehicle` indexes `vehicle_ids`."""

    target_hist: np.ndarray  # float32 [W, 16, 2]
    nbr_hist: np.ndarray  # float32 [W, 8, 16, 2]
    nbr_mask: np.ndarray  # float32 [W, 8]
    future: np.ndarray  # float32 [W, 25, 2] observed future in the target frame (0 where invalid)
    future_valid: np.ndarray  # bool [W, 25]
    vehicle: np.ndarray  # int32 [W]
    t0_step: np.ndarray  # int32 [W]
    origin_xy: np.ndarray  # float64 [W, 2]
    heading_rad: np.ndarray  # float64 [W]
    kind: np.ndarray  # int8 [W] 0 normal, 1 abnormal
    switched: np.ndarray  # bool [W] the abnormal target had switched by t0 (ground-truth label)
    switch_step: np.ndarray  # int32 [W] the target's switch step, -1 for a normal vehicle
    vehicle_ids: np.ndarray  # str [V]

    def __len__(self) -> int:
        return len(self.t0_step)

    @property
    def vid(self) -> np.ndarray:
        return self.vehicle_ids[self.vehicle]

    def select(self, rows: np.ndarray) -> Windows:
        """The windows at `rows` (a bool mask or indices)."""
        return Windows(
            **{
                f.name: (getattr(self, f.name) if f.name == "vehicle_ids" else getattr(self, f.name)[rows])
                for f in fields(self)
            }
        )

    def of_vehicles(self, ids: np.ndarray) -> Windows:
        return self.select(np.isin(self.vid, np.asarray(ids).astype(str)))

    @staticmethod
    def concatenate(parts: list[Windows], vehicle_ids: np.ndarray) -> Windows:
        return Windows(
            **{
                f.name: vehicle_ids
                if f.name == "vehicle_ids"
                else np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(Windows)
            }
        )

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        arrays["vehicle_ids"] = np.asarray(self.vehicle_ids).astype(str)
        np.savez(tmp, **arrays)
        tmp.replace(path)  # atomic: a reader never sees half a file

    @staticmethod
    def load(path: Path) -> Windows:
        with np.load(path, allow_pickle=False) as z:
            return Windows(**{f.name: z[f.name] for f in fields(Windows)})


@dataclass(frozen=True)
class Tracks:
    """Every vehicle's 10 Hz samples in one flat array: vehicle v's step s is at offset[v] + s - start[v]."""

    start: np.ndarray  # int64 [V] first step, -1 for a vehicle with no row
    length: np.ndarray  # int64 [V]
    offset: np.ndarray  # int64 [V]
    xy: np.ndarray  # float64 [N, 2] observed positions
    seen: np.ndarray  # bool [N] observed at that sample
    present: np.ndarray  # bool [N] the vehicle is in the run at that sample

    @staticmethod
    def from_rows(
        step: np.ndarray, vehicle: np.ndarray, obs_xy: np.ndarray, seen: np.ndarray, n_vehicles: int
    ) -> Tracks:
        step = np.asarray(step, dtype=np.int64)
        vehicle = np.asarray(vehicle, dtype=np.int64)
        if len(vehicle) and (vehicle.min() < 0 or vehicle.max() >= n_vehicles):
            raise ValueError(f"vehicle codes are in [0, {n_vehicles}), got {vehicle.min()}...{vehicle.max()}")
        first = np.full(n_vehicles, np.iinfo(np.int64).max)
        last = np.full(n_vehicles, np.iinfo(np.int64).min)
        np.minimum.at(first, vehicle, step)
        np.maximum.at(last, vehicle, step)
        has = np.bincount(vehicle, minlength=n_vehicles) > 0  # (steps may be negative)
        start = np.where(has, first, -1)
        length = np.where(has, last - first + 1, 0)
        offset = np.concatenate([[0], np.cumsum(length)[:-1]])
        n = int(length.sum())
        flat = offset[vehicle] + step - start[vehicle]
        xy = np.zeros((n, 2))
        xy[flat] = np.where(np.asarray(seen, dtype=bool)[:, None], obs_xy, 0.0)  # unseen rows may be NaN
        seen_flat = np.zeros(n, dtype=bool)
        seen_flat[flat] = seen
        present = np.zeros(n, dtype=bool)
        present[flat] = True
        return Tracks(start=start, length=length, offset=offset, xy=xy, seen=seen_flat, present=present)

    def step_of(self, flat: np.ndarray) -> np.ndarray:
        vehicle = np.searchsorted(self.offset, flat, side="right") - 1
        # vehicles without rows share an offset with the next one: take the last with that offset
        return self.start[vehicle] + flat - self.offset[vehicle]

    def gather(self, vehicle: np.ndarray, step: np.ndarray, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [..., R, 2] and seen mask of `vehicle` at `step + rel` (unseen outside its life)."""
        s = step[..., None] + rel
        inside = (s >= self.start[vehicle][..., None]) & (s < (self.start + self.length)[vehicle][..., None])
        flat = np.where(inside, self.offset[vehicle][..., None] + s - self.start[vehicle][..., None], 0)
        return self.xy[flat], self.seen[flat] & inside


def window_starts(
    tracks: Tracks, targets: np.ndarray, stride: int, need_future: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(vehicle, t0 step) of every window of the `targets` vehicles, sorted by (t0, vehicle)."""
    targets = np.asarray(targets, dtype=np.int64)
    targets = targets[tracks.length[targets] > 0]
    first = tracks.start[targets] + HIST_SAMPLES - 1
    first = first + (-first) % stride  # onto the global grid n % stride == 0
    last = tracks.start[targets] + tracks.length[targets] - 1 - (FUTURE_SAMPLES if need_future else 0)
    count = np.maximum((last - first) // stride + 1, 0)
    vehicle = np.repeat(targets, count)
    within = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    t0 = np.repeat(first, count) + within * stride
    # observed at t0 and at the start of the history
    at_t0 = tracks.offset[vehicle] + t0 - tracks.start[vehicle]
    keep = tracks.seen[at_t0] & tracks.seen[at_t0 - (HIST_SAMPLES - 1)]
    vehicle, t0 = vehicle[keep], t0[keep]
    order = np.lexsort((vehicle, t0))
    return vehicle[order], t0[order]


def _fallback_headings(
    vehicle: np.ndarray,
    t0: np.ndarray,
    heading: np.ndarray,
    moved: np.ndarray,
    initial: np.ndarray | None = None,
) -> np.ndarray:
    """Each window's most recent earlier heading of the same vehicle that came from motion, else
    `initial` (default 0, east)."""
    if len(vehicle) == 0:  # no window at all (a run or file too short for 3 s of history)
        return np.zeros(0)
    order = np.lexsort((t0, vehicle))
    v, h, m = vehicle[order], heading[order], moved[order]
    idx = np.maximum.accumulate(np.where(m, np.arange(len(v)), -1))
    prev = np.concatenate([[-1], idx[:-1]])  # the previous moving window, strictly earlier
    ok = (prev >= 0) & (v[np.maximum(prev, 0)] == v)
    init = np.zeros(len(v)) if initial is None else np.asarray(initial, dtype=np.float64)[order]
    out = np.empty(len(v))
    out[order] = np.where(ok, h[np.maximum(prev, 0)], init)
    return out


def iter_windows(
    tracks: Tracks,
    vehicle: np.ndarray,
    t0: np.ndarray,
    *,
    lane_width_m: float,
    chunk: int = CHUNK_WINDOWS,
    progress: bool = False,
) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Model inputs and futures for windows (vehicle, t0) sorted by t0, `chunk` at a time.

    Yields (rows into the given arrays, arrays). Memory stays bounded whatever the number of windows
    (stride-1 detection sets of a whole run do not fit in memory at once).
    """
    rel_hist = np.arange(-(HIST_SAMPLES - 1), 1)
    rel_future = np.arange(1, FUTURE_SAMPLES + 1)
    hist_xy, hist_seen = tracks.gather(vehicle, t0, rel_hist)
    heading, moved = estimate_heading(hist_xy, hist_seen)
    heading = np.where(moved, heading, _fallback_headings(vehicle, t0, heading, moved))
    del hist_xy, hist_seen

    # candidates: every sample observed at a step that has windows, searched per step group
    seen_flat = np.flatnonzero(tracks.seen)
    cand_step = tracks.step_of(seen_flat)
    steps = np.unique(t0)
    on_grid = np.isin(cand_step, steps)
    seen_flat, cand_step = seen_flat[on_grid], cand_step[on_grid]
    by_step = np.argsort(cand_step, kind="stable")
    seen_flat, cand_step = seen_flat[by_step], cand_step[by_step]
    radius = neighbour_radius_m(lane_width_m)

    bounds = list(range(0, len(t0), chunk)) + [len(t0)]
    iterator = zip(bounds[:-1], bounds[1:], strict=True)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(list(iterator), desc="windows", unit="chunk")
    for lo, hi in iterator:
        v, n, h = vehicle[lo:hi], t0[lo:hi], heading[lo:hi]
        t_xy, t_seen = tracks.gather(v, n, rel_hist)
        origin = t_xy[:, -1]
        c_lo, c_hi = np.searchsorted(cand_step, [n[0], n[-1] + 1])
        c_flat = seen_flat[c_lo:c_hi]
        self_flat = tracks.offset[v] + n - tracks.start[v]
        cand = neighbour_candidates(
            origin, tracks.xy[c_flat], None, target_group=n, all_group=cand_step[c_lo:c_hi], radius_m=radius
        )
        cand_ok = cand >= 0
        cand_flat = np.where(cand_ok, c_flat[np.maximum(cand, 0)], -1)
        cand_ok &= cand_flat != self_flat[:, None]
        if cand.shape[1] == 0:
            cand_flat = np.full((len(v), 1), -1, dtype=np.int64)
            cand_ok = np.zeros((len(v), 1), dtype=bool)
        slot, slot_mask = select_neighbours(
            origin, h, tracks.xy[np.maximum(cand_flat, 0)], cand_ok, lane_width_m=lane_width_m, n_max=N_MAX
        )
        slot_flat = np.where(slot_mask, np.take_along_axis(cand_flat, np.maximum(slot, 0), axis=1), 0)
        slot_vehicle = np.searchsorted(tracks.offset, slot_flat, side="right") - 1
        s_xy, s_seen = tracks.gather(slot_vehicle, np.broadcast_to(n[:, None], slot.shape), rel_hist)
        target_hist, nbr_hist, nbr_mask = inputs_from_tracks(
            t_xy, t_seen, s_xy, s_seen & slot_mask[..., None], slot_mask, origin, h
        )
        f_xy, f_seen = tracks.gather(v, n, rel_future)
        future, future_valid = future_points(f_xy, f_seen, origin, h)
        yield (
            np.arange(lo, hi),
            {
                "target_hist": target_hist,
                "nbr_hist": nbr_hist,
                "nbr_mask": nbr_mask,
                "future": future,
                "future_valid": future_valid,
                "origin_xy": origin,
                "heading_rad": h,
            },
        )


class EgoReports:
    """What each CAV itself perceives over a span of steps: (observer, observed vehicle, step) -> position.

    Built with `loadtest.perception.perceive_rows` (range, occlusion, noise; a CAV's report of
    itself is its exact position). The key of a report is (observer * V + observed) * S + step - a.
    """

    def __init__(self, run, lo_step: int, hi_step: int, noise_level: int, rng: np.random.Generator) -> None:
        from loadtest.perception import PerceptionParams, perceive_rows

        a, b = np.searchsorted(run.step, [lo_step, hi_step + 1])
        sl = slice(int(a), int(b))
        obs = perceive_rows(
            run.step[sl],
            run.x_m[sl],
            run.y_m[sl],
            run.lane[sl],
            run.edge_code[sl],
            run.heading_rad[sl],
            run.kind[sl] == CAV_KIND,
            PerceptionParams(noise_level=noise_level, share=False),
            rng,
        )
        vid = run.vid_code[sl].astype(np.int64)
        row_step = run.step[sl].astype(np.int64)
        self.n_vehicles = len(run.vehicle_ids)
        self.lo_step, self.span = lo_step, hi_step - lo_step + 1
        self.observer = vid[obs.observer]
        self.observed = vid[obs.target]
        self.step = row_step[obs.target]
        self.xy = np.stack([obs.x_m, obs.y_m], axis=-1)
        key = self._key(self.observer, self.observed, self.step)
        order = np.argsort(key, kind="stable")
        self.key = key[order]
        self.observer, self.observed, self.step, self.xy = (
            self.observer[order],
            self.observed[order],
            self.step[order],
            self.xy[order],
        )
        # each row's ego (nearest CAV in sensor range), keyed by (vehicle, step)
        ego_rows = obs.ego
        self.row_key = vid * self.span + (row_step - lo_step)
        row_order = np.argsort(self.row_key)
        self.row_key = self.row_key[row_order]
        self.row_ego = np.where(ego_rows >= 0, vid[np.maximum(ego_rows, 0)], -1)[row_order]

    def _key(self, observer: np.ndarray, observed: np.ndarray, step: np.ndarray) -> np.ndarray:
        return (observer * self.n_vehicles + observed) * self.span + (step - self.lo_step)

    def ego_of(self, vehicle: np.ndarray, step: np.ndarray) -> np.ndarray:
        """The ego CAV (vehicle code) of each vehicle at its step, -1 if none."""
        key = vehicle * self.span + (step - self.lo_step)
        i = np.minimum(np.searchsorted(self.row_key, key), len(self.row_key) - 1)
        return np.where(self.row_key[i] == key, self.row_ego[i], -1)

    def lookup(
        self, observer: np.ndarray, observed: np.ndarray, step: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Positions [..., 2] the `observer` reported of `observed` at `step`, and whether it did."""
        inside = (
            (step >= self.lo_step) & (step < self.lo_step + self.span) & (observer >= 0) & (observed >= 0)
        )
        key = self._key(observer, observed, np.clip(step, self.lo_step, self.lo_step + self.span - 1))
        i = np.minimum(np.searchsorted(self.key, key), len(self.key) - 1)
        found = inside & (self.key[i] == key) if len(self.key) else np.zeros(key.shape, dtype=bool)
        return np.where(found[..., None], self.xy[i], 0.0), found


def iter_ego_windows(
    run,
    shared: Tracks,
    vehicle: np.ndarray,
    t0: np.ndarray,
    *,
    noise_level: int,
    seed: int,
    lane_width_m: float,
    chunk: int = CHUNK_WINDOWS,
    progress: bool = False,
) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Windows WITHOUT sharing: every input is what the target's ego CAV (nearest at t0) perceives.

    The target's history, the neighbour candidates (the vehicles the ego sees at t0, and the ego
    itself) and their histories all come from the ego's own reports; a window needs the ego to
    see the target at t0 and at n-30. The future is the fleet's fused observation (`shared`), the
    same Z the detector is shown, expressed in this window's frame. Yields (kept rows, arrays).
    """
    rel_hist = np.arange(-(HIST_SAMPLES - 1), 1)
    rel_future = np.arange(1, FUTURE_SAMPLES + 1)
    radius = neighbour_radius_m(lane_width_m)
    bounds = list(range(0, len(t0), chunk)) + [len(t0)]
    iterator = list(enumerate(zip(bounds[:-1], bounds[1:], strict=True)))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="ego windows", unit="chunk")
    previous: dict[int, float] = {}  # last heading from motion per vehicle, across chunks
    for index, (lo, hi) in iterator:
        v, n = vehicle[lo:hi].astype(np.int64), t0[lo:hi].astype(np.int64)
        rng = np.random.default_rng([seed, noise_level, 11, index])
        rep = EgoReports(run, int(n.min()) - (HIST_SAMPLES - 1), int(n.max()), noise_level, rng)
        ego = rep.ego_of(v, n)
        t_xy, t_seen = rep.lookup(ego[:, None], v[:, None], n[:, None] + rel_hist)
        keep = t_seen[:, -1] & t_seen[:, 0]
        rows = np.arange(lo, hi)[keep]
        v, n, ego, t_xy, t_seen = v[keep], n[keep], ego[keep], t_xy[keep], t_seen[keep]
        if len(v) == 0:
            continue
        origin = t_xy[:, -1]
        heading, moved = estimate_heading(t_xy, t_seen)
        initial = np.array([previous.get(int(x), 0.0) for x in v])
        fallback = _fallback_headings(v, n, heading, moved, initial)
        heading = np.where(moved, heading, fallback)
        for x, h in zip(v[moved], heading[moved], strict=True):
            previous[int(x)] = float(h)
        # candidates: the ego's reports at t0 (grouped by (observer, step)), minus the target itself
        at_t0 = np.isin(rep.step, np.unique(n)) & np.isin(rep.observer, np.unique(ego))
        r_idx = np.flatnonzero(at_t0)
        r_group = rep.observer[r_idx] * rep.span + (rep.step[r_idx] - rep.lo_step)
        cand = neighbour_candidates(
            origin,
            rep.xy[r_idx],
            None,
            target_group=ego * rep.span + (n - rep.lo_step),
            all_group=r_group,
            radius_m=radius,
        )
        cand_ok = cand >= 0
        cand_r = np.where(cand_ok, r_idx[np.maximum(cand, 0)] if len(r_idx) else -1, -1)
        if cand.shape[1] == 0:
            cand_r = np.full((len(v), 1), -1, dtype=np.int64)
            cand_ok = np.zeros((len(v), 1), dtype=bool)
        cand_vid = np.where(cand_ok, rep.observed[np.maximum(cand_r, 0)], -1)
        cand_ok &= cand_vid != v[:, None]
        slot, slot_mask = select_neighbours(
            origin, heading, rep.xy[np.maximum(cand_r, 0)], cand_ok, lane_width_m=lane_width_m, n_max=N_MAX
        )
        slot_vid = np.where(slot_mask, np.take_along_axis(cand_vid, np.maximum(slot, 0), axis=1), -1)
        s_xy, s_seen = rep.lookup(ego[:, None, None], slot_vid[..., None], n[:, None, None] + rel_hist)
        target_hist, nbr_hist, nbr_mask = inputs_from_tracks(
            t_xy, t_seen, s_xy, s_seen & slot_mask[..., None], slot_mask, origin, heading
        )
        f_xy, f_seen = shared.gather(v, n, rel_future)
        future, future_valid = future_points(f_xy, f_seen, origin, heading)
        yield (
            rows,
            {
                "target_hist": target_hist,
                "nbr_hist": nbr_hist,
                "nbr_mask": nbr_mask,
                "future": future,
                "future_valid": future_valid,
                "origin_xy": origin,
                "heading_rad": heading,
            },
        )


def iter_run_windows(
    run,
    tracks: Tracks,
    vehicle: np.ndarray,
    t0: np.ndarray,
    *,
    share: bool,
    noise_level: int,
    perception_seed: int = 0,
    lane_width_m: float,
    chunk: int = CHUNK_WINDOWS,
    progress: bool = False,
) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """The one way to stream a run's windows with or without sharing (as `load_windows` builds them).

    `tracks` must be the fused view WITH sharing (`tracks_of_run(run, noise_level, True, seed)`):
    it gives the future Z, and the inputs too when `share`; without sharing the inputs are the
    target's ego CAV's own perception and windows it cannot make are left out of the yielded rows.
    """
    if share:
        return iter_windows(tracks, vehicle, t0, lane_width_m=lane_width_m, chunk=chunk, progress=progress)
    return iter_ego_windows(
        run,
        tracks,
        vehicle,
        t0,
        noise_level=noise_level,
        seed=perception_seed,
        lane_width_m=lane_width_m,
        chunk=chunk,
        progress=progress,
    )


def build_windows(
    tracks: Tracks,
    vehicle_ids: np.ndarray,
    vehicle_kind: np.ndarray,
    switch_step: np.ndarray,
    targets: np.ndarray,
    *,
    stride: int,
    need_future: bool,
    lane_width_m: float,
    progress: bool = False,
    ego_run=None,
    ego_noise_level: int = 0,
    ego_seed: int = 0,
) -> Windows:
    """All windows of the `targets` vehicles (indices into `vehicle_ids`), in memory.

    `tracks` are the fleet's fused observations. With `ego_run` (the Run) the inputs are built
    without sharing (`iter_ego_windows`, perception at `ego_noise_level`, `ego_seed`)."""
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    vehicle, t0 = window_starts(tracks, targets, stride, need_future)
    chunks = iter_run_windows(
        ego_run,
        tracks,
        vehicle,
        t0,
        share=ego_run is None,
        noise_level=ego_noise_level,
        perception_seed=ego_seed,
        lane_width_m=lane_width_m,
        progress=progress,
    )
    kept, parts = [], []
    for rows, arrays in chunks:
        kept.append(rows)
        parts.append(arrays)
    keep = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    vehicle, t0 = vehicle[keep], t0[keep]
    if parts:
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    else:
        merged = _empty_arrays()
    sw = np.asarray(switch_step, dtype=np.int64)[vehicle]
    return Windows(
        **merged,
        vehicle=vehicle.astype(np.int32),
        t0_step=t0.astype(np.int32),
        kind=np.asarray(vehicle_kind)[vehicle].astype(np.int8),
        switched=(sw >= 0) & (t0 >= sw),
        switch_step=sw.astype(np.int32),
        vehicle_ids=np.asarray(vehicle_ids).astype(str),
    )


def _empty_arrays() -> dict[str, np.ndarray]:
    return {
        "target_hist": np.zeros((0, 16, 2), np.float32),
        "nbr_hist": np.zeros((0, N_MAX, HIST_POINTS, 2), np.float32),
        "nbr_mask": np.zeros((0, N_MAX), np.float32),
        "future": np.zeros((0, 25, 2), np.float32),
        "future_valid": np.zeros((0, 25), bool),
        "origin_xy": np.zeros((0, 2)),
        "heading_rad": np.zeros(0),
    }


# ------------------------------------------------------------------------------------- from a run


def switch_steps(run) -> np.ndarray:
    """Per vehicle code: its switch step, -1 for a vehicle that never switches."""
    out = np.full(len(run.vehicle_ids), -1, dtype=np.int64)
    index = {str(v): i for i, v in enumerate(run.vehicle_ids)}
    for item in run.meta.get("abnormal", []):
        if str(item["id"]) in index and item.get("switch_step") is not None:
            out[index[str(item["id"])]] = int(item["switch_step"])
    return out


def observed_rows(run, noise_level: int, share: bool, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of the run: the fused observed position [N, 2] and whether it was seen [N]."""
    from loadtest.perception import observe_run

    obs = observe_run(run, noise_level, share, seed)
    return _obs_xy(obs), _obs_seen(obs)


def _obs_xy(obs) -> np.ndarray:
    return np.stack(
        [np.asarray(obs.obs_x_m, dtype=np.float64), np.asarray(obs.obs_y_m, dtype=np.float64)], axis=-1
    )


def _obs_seen(obs) -> np.ndarray:
    return np.asarray(obs.seen, dtype=bool)


def tracks_of_run(run, noise_level: int, share: bool, seed: int = 0) -> Tracks:
    """Per-vehicle tracks of `observe_run`'s fused positions. For windows use `share=True` and pass
    the sharing choice to `iter_run_windows` (per-vehicle fusion without sharing is not what the
    no-sharing predictor sees)."""
    obs_xy, seen = observed_rows(run, noise_level, share, seed)
    return Tracks.from_rows(run.step, run.vid_code, obs_xy, seen, len(run.vehicle_ids))


def _run_stamp(run) -> dict:
    path = Path(run.path)
    traj = path / "trajectories.parquet"
    st = traj.stat()
    return {"meta": run.meta, "path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def dataset_key(run, **params) -> str:
    blob = json.dumps(
        {"version": DATASET_VERSION, "run": _run_stamp(run), **params}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def load_windows(
    run,
    *,
    noise_level: int = 0,
    share: bool = True,
    stride: int = TRAIN_STRIDE,
    need_future: bool = True,
    perception_seed: int = 0,
    vehicles: np.ndarray | None = None,
    cache_dir: Path | None = DATASET_CACHE,
    progress: bool = True,
) -> Windows:
    """Windows of every HV of `run` (or of the HVs `vehicles`, ids), cached on disk.

    `run` is a `loadtest.simulate.Run` or a simulate folder. Abnormal vehicles are included (with
    `kind`, `switched`, `switch_step`): select normal ones for training with `windows.kind == 0`.
    """
    if not hasattr(run, "vid_code"):
        from loadtest.simulate import load_run

        run = load_run(run)
    kind = _vehicle_kind(run)
    targets = np.flatnonzero((kind >= 0) & (kind != CAV_KIND))
    wanted = None
    if vehicles is not None:
        wanted = np.sort(np.asarray(vehicles).astype(str))
        targets = targets[np.isin(np.asarray(run.vehicle_ids)[targets].astype(str), wanted)]
    lane_width_m = float(run.meta["lane_width_m"])  # required and checked by read_run
    params = {
        "noise_level": int(noise_level),
        "share": bool(share),
        "stride": int(stride),
        "need_future": bool(need_future),
        "perception_seed": int(perception_seed),
        "vehicles": None if wanted is None else hashlib.sha256("\n".join(wanted).encode()).hexdigest(),
        "lane_width_m": lane_width_m,
    }
    path = None if cache_dir is None else Path(cache_dir) / f"{dataset_key(run, **params)}.npz"
    if path is not None and path.is_file():
        return Windows.load(path)
    # the fleet's fused view (with sharing) always gives the future Z; without sharing the inputs
    # come from the target's ego CAV alone
    tracks = tracks_of_run(run, noise_level, True, perception_seed)
    windows = build_windows(
        tracks,
        np.asarray(run.vehicle_ids),
        kind,
        switch_steps(run),
        targets,
        stride=stride,
        need_future=need_future,
        lane_width_m=lane_width_m,
        progress=progress,
        ego_run=None if share else run,
        ego_noise_level=noise_level,
        ego_seed=perception_seed,
    )
    if len(windows) == 0:
        # say so here rather than let every caller fail on empty arrays (and cache nothing)
        whose = "none of the chosen vehicles" if vehicles is not None else "no vehicle"
        future = " and 5 s of future" if need_future else ""
        raise NoWindowsError(f"{run.path}: no window: {whose} has 3 s of observed history{future} "
                             "(simulate longer or with more traffic)")
    if path is not None:
        windows.save(path)
    return windows


def sample_inputs(run, n: int, *, share: bool = True, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model inputs (target_hist, nbr_hist, nbr_mask), float32, of up to n windows of `run` drawn at
    random (seeded): the real mix of neighbours, for benchmarks and parity checks."""
    w = load_windows(run, share=share, progress=False)
    rows = np.random.default_rng(seed).choice(len(w), size=min(n, len(w)), replace=False)
    return tuple(np.ascontiguousarray(a[rows], dtype=np.float32)  # type: ignore[return-value]
                 for a in (w.target_hist, w.nbr_hist, w.nbr_mask))
