"""Fusion of one 10 Hz step's observations into one position per vehicle (pure numpy).

The rule is `loadtest.perception.fuse` with sharing: a vehicle's fused position is the mean of the
reports of the CAVs that see it. (Perception's rule takes the reports of every CAV within
`comm_range_m` = 300 m of the vehicle's ego; a CAV only reports vehicles within its
`sensor_range_m` = 60 m, so any two reporters of one vehicle are within 120 m of each other and the
rule is "every report".) A CAV's own fix counts as its report of itself, exact as in perception.

Idempotent under replays: a CAV that reports the same vehicle twice at one step (a retried message,
or a past sample repeated in a later message) counts once, with its latest report.

Reports that disagree (farther apart than `gate`, more than any sensor's error: a CAV whose clock
is off, whose GNSS jumped, or an id mis-associated) do not average into a position nobody saw: a
report farther than half the gate from the vehicle's median is outvoted when the rest are a strict
majority; otherwise (e.g. two reports apart) the vehicle is left out of the step, a gap like any
other. A CAV's own fix is its vehicle's reference instead of the median: what others sense of it
far from it is dropped, and a CAV is never left out.

The same reports give the same mean, bit for bit, whatever their order: each worker numbers the
CAVs itself, so two workers sum a vehicle's reports in different orders, and a float sum of three
or more terms can differ in its last bit; on a tile border that bit decides which region owns the
target (both, or neither). The sum is taken on a grid of `SUM_GRID` (in the positions' unit: the
worker fuses degrees, 2^-32 degree = 26 µm), where float64 adds exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUM_GRID = 2.0**-32  # |position| / SUM_GRID * reports must stay under 2^53 (degrees: 5,800 reports)


@dataclass(frozen=True)
class FusedStep:
    vehicle: np.ndarray  # int64 [V] vehicle codes, sorted ascending
    x_m: np.ndarray  # float64 [V]
    y_m: np.ndarray  # float64 [V]
    is_cav: np.ndarray  # bool [V]: some CAV reported this vehicle as itself
    n_reports: np.ndarray  # int64 [V]


def empty_step() -> FusedStep:
    return FusedStep(
        np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int64)
    )


def fuse_step(
    vehicle: np.ndarray,
    observer: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    own: np.ndarray,
    gate: tuple[float, float] | None = None,
) -> FusedStep:
    """Reports (vehicle code, observer code, position, own fix?) in arrival order -> one row per vehicle.

    `gate` (x, y in the positions' unit; None: every report counts): how far apart two reports of one
    vehicle may be; past it, those beyond half of it from the median are outvoted or, with no
    majority left, the vehicle is left out."""
    vehicle = np.asarray(vehicle, dtype=np.int64)
    observer = np.asarray(observer, dtype=np.int64)
    if vehicle.size == 0:
        return empty_step()
    # last report of each (vehicle, observer) pair: unique over the reversed arrival order
    pair = vehicle * (int(observer.max()) + 1) + observer
    _, first_in_reversed = np.unique(pair[::-1], return_index=True)
    keep = vehicle.size - 1 - first_in_reversed  # sorted by vehicle
    if gate is not None:
        keep = _agreeing(keep, vehicle[keep], np.asarray(x_m, dtype=np.float64)[keep],
                         np.asarray(y_m, dtype=np.float64)[keep], np.asarray(own, dtype=bool)[keep], gate)
        if keep.size == 0:
            return empty_step()
    v = vehicle[keep]
    codes, inverse = np.unique(v, return_inverse=True)
    count = np.bincount(inverse, minlength=codes.size)
    # sums of whole multiples of SUM_GRID, exact in float64: independent of the reports' order
    gx = np.rint(np.asarray(x_m, dtype=np.float64)[keep] / SUM_GRID)
    gy = np.rint(np.asarray(y_m, dtype=np.float64)[keep] / SUM_GRID)
    sx = np.bincount(inverse, weights=gx, minlength=codes.size)
    sy = np.bincount(inverse, weights=gy, minlength=codes.size)
    cav = np.bincount(inverse, weights=np.asarray(own, dtype=np.float64)[keep], minlength=codes.size) > 0
    return FusedStep(
        vehicle=codes, x_m=sx / count * SUM_GRID, y_m=sy / count * SUM_GRID, is_cav=cav,
        n_reports=count.astype(np.int64),
    )


def _agreeing(keep: np.ndarray, v: np.ndarray, x: np.ndarray, y: np.ndarray, own: np.ndarray,
              gate: tuple[float, float]) -> np.ndarray:
    """`keep` (report indices, sorted by vehicle `v`) less the reports outvoted or left without a
    majority. A CAV's own fix (GNSS, exact in the protocol) is the reference of its vehicle instead
    of the median: what others sense of it far from it is dropped, the CAV is never left out."""
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
    spread_x = np.maximum.reduceat(x, starts) - np.minimum.reduceat(x, starts)
    spread_y = np.maximum.reduceat(y, starts) - np.minimum.reduceat(y, starts)
    disputed = np.flatnonzero((spread_x > gate[0]) | (spread_y > gate[1]))
    if disputed.size == 0:
        return keep  # the common case: every vehicle's reports within the gate of each other
    ends = np.r_[starts[1:], v.size]
    ok = np.ones(v.size, dtype=bool)
    for g in disputed:  # rare: a loop over the disputed vehicles only
        a, b = starts[g], ends[g]
        fix = np.flatnonzero(own[a:b])
        cx, cy = (x[a + fix[0]], y[a + fix[0]]) if fix.size else (np.median(x[a:b]), np.median(y[a:b]))
        dx = (x[a:b] - cx) / (gate[0] / 2)
        dy = (y[a:b] - cy) / (gate[1] / 2)
        inlier = dx * dx + dy * dy <= 1.0
        ok[a:b] = inlier if fix.size or 2 * inlier.sum() > b - a else False
    return keep[ok]


def tracks_of(vehicles: np.ndarray, steps: list[FusedStep]) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's fused positions over consecutive steps: (xy [M, L, 2], valid [M, L]); 0 and
    False where a vehicle was not seen at a step. `vehicles` [M] are codes; every step's are sorted.

    One sorted search over all L steps at once (key = step index * span + code), not L searches."""
    vehicles = np.asarray(vehicles, dtype=np.int64)
    m, length = vehicles.size, len(steps)
    xy = np.zeros((m, length, 2))
    sizes = [f.vehicle.size for f in steps]
    if m == 0 or sum(sizes) == 0:
        return xy, np.zeros((m, length), dtype=bool)
    span = int(max(vehicles.max(), *(f.vehicle.max() for f in steps if f.vehicle.size))) + 1
    keys = np.repeat(np.arange(length, dtype=np.int64), sizes) * span \
        + np.concatenate([f.vehicle for f in steps])                         # ascending
    wanted = np.arange(length, dtype=np.int64)[None, :] * span + vehicles[:, None]  # [M, L]
    pos = np.minimum(np.searchsorted(keys, wanted), keys.size - 1)
    valid = keys[pos] == wanted
    xy[..., 0] = np.where(valid, np.concatenate([f.x_m for f in steps])[pos], 0.0)
    xy[..., 1] = np.where(valid, np.concatenate([f.y_m for f in steps])[pos], 0.0)
    return xy, valid
