"""CAV perception (PROTOCOL §2): who sees whom, with what noise, and how the fleet fuses it.

One pure, vectorised core, `perceive_rows`, works on many vehicles of many steps at once (rows grouped
by a `frame` key); `perceive` is that core on one step's snapshot (the live load-test client posts its
result per CAV), and `observe_run` applies it to every step of a recorded run (dataset building).

Rules:
- A CAV perceives a vehicle within `sensor_range_m` (Euclidean) unless it is occluded: the CAV and the
  vehicle are in the same lane of the same edge and another vehicle of that lane is strictly between
  them (so along a lane a CAV sees only its immediate leader and follower).
- Every CAV knows its own position exactly (GPS). Reported positions of HVs carry noise of the level:
  Gaussian per coordinate per observation with the given mean and SD (mean applied as given, i.e. a
  bias of +mean metres on x and on y); positions of CAVs are exact.
- The ego of a vehicle is the CAV nearest to it (a CAV is its own ego). With sharing, the fused
  position is the mean over the reports of every CAV within `comm_range_m` of the ego; without, the
  ego's own report only. A vehicle is seen when at least one of those reports exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOISE_LEVELS_M: dict[int, tuple[float, float]] = {  # level: (mean, SD), metres, per coordinate
    0: (0.0, 0.0),
    1: (0.3, 0.2),
    2: (0.3, 0.4),
    3: (0.6, 0.2),
    4: (0.6, 0.4),
}
CHUNK_STEPS = 3000


@dataclass(frozen=True)
class PerceptionParams:
    sensor_range_m: float = 60.0
    comm_range_m: float = 300.0
    noise_level: int = 0
    share: bool = True

    def __post_init__(self) -> None:
        if self.noise_level not in NOISE_LEVELS_M:
            raise ValueError(f"noise_level must be one of {sorted(NOISE_LEVELS_M)}, got {self.noise_level!r}")
        if not self.sensor_range_m > 0 or not self.comm_range_m >= 0:
            raise ValueError("sensor_range_m must be positive and comm_range_m non-negative")


@dataclass
class Observations:
    """Every CAV's reports of one batch of rows (one step, or many steps keyed by frame).

    Per report (observer CAV row, observed vehicle row, reported position). Per vehicle row: its ego
    (row of the nearest CAV within sensor range, -1 if none) and, for CAV rows, the exact position.
    """

    observer: np.ndarray  # int64 row of the reporting CAV
    target: np.ndarray  # int64 row of the reported vehicle
    x_m: np.ndarray  # reported position (noisy for HVs, exact for CAVs)
    y_m: np.ndarray
    ego: np.ndarray  # per row: nearest CAV row within sensor range, -1 if none
    cav_x_m: np.ndarray  # per row: exact position (NaN for HVs): the CAVs share theirs
    cav_y_m: np.ndarray
    n_rows: int


@dataclass
class Fused:
    x_m: np.ndarray  # per row, NaN where not seen
    y_m: np.ndarray
    seen: np.ndarray  # bool


def _edge_codes(edge: np.ndarray) -> np.ndarray:
    edge = np.asarray(edge)
    if edge.dtype.kind in "iu":
        return edge.astype(np.int64)
    return np.unique(edge.astype(str), return_inverse=True)[1].astype(np.int64)


def _lane_ranks(frame: np.ndarray, edge: np.ndarray, lane: np.ndarray, x: np.ndarray, y: np.ndarray,
                heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: a (frame, edge, lane) group id and the rank of the row along that lane."""
    n = frame.size
    # direction of each (frame, edge): the mean heading of the vehicles on it (edges are near-straight)
    fe_order = np.lexsort((edge, frame))
    fe_new = np.ones(n, dtype=bool)
    fe_new[1:] = (frame[fe_order][1:] != frame[fe_order][:-1]) | (edge[fe_order][1:] != edge[fe_order][:-1])
    fe_id = np.empty(n, dtype=np.int64)
    fe_id[fe_order] = np.cumsum(fe_new) - 1
    cx = np.bincount(fe_id, weights=np.cos(heading))
    cy = np.bincount(fe_id, weights=np.sin(heading))
    norm = np.hypot(cx, cy)
    norm[norm == 0] = 1.0
    along = x * (cx / norm)[fe_id] + y * (cy / norm)[fe_id]
    order = np.lexsort((along, lane, edge, frame))
    new = np.ones(n, dtype=bool)
    new[1:] = ((frame[order][1:] != frame[order][:-1]) | (edge[order][1:] != edge[order][:-1])
               | (lane[order][1:] != lane[order][:-1]))
    group_sorted = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    rank_sorted = np.arange(n) - starts[group_sorted]
    group = np.empty(n, dtype=np.int64)
    rank = np.empty(n, dtype=np.int64)
    group[order] = group_sorted
    rank[order] = rank_sorted
    return group, rank


def _pairs_within(frame: np.ndarray, x: np.ndarray, y: np.ndarray, is_cav: np.ndarray,
                  range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(CAV row, vehicle row, squared distance) for every pair of the same frame within range_m (self
    included). Rows are sorted by (frame, x) once; each CAV's candidates are a contiguous run of that
    order, so the gathers stay cache-friendly."""
    n = frame.size
    if n == 0 or not is_cav.any():
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    x_rel = x - x.min()
    span = x_rel.max() + 4.0 * range_m + 1.0
    key = frame.astype(np.float64) * span + x_rel  # frames never overlap in key space
    order = np.argsort(key, kind="stable").astype(np.int32)
    key_s, x_s, y_s, cav_s = key[order], x[order], y[order], is_cav[order]
    cav_pos = np.flatnonzero(cav_s).astype(np.int32)  # CAVs as positions in the sorted order
    lo = np.searchsorted(key_s, key_s[cav_pos] - range_m, side="left").astype(np.int32)
    hi = np.searchsorted(key_s, key_s[cav_pos] + range_m, side="right").astype(np.int32)
    counts = hi - lo
    total = int(counts.sum())
    starts = np.cumsum(counts, dtype=np.int64) - counts
    obs_s = np.repeat(cav_pos, counts)
    tgt_s = (np.arange(total, dtype=np.int64) + np.repeat(lo - starts, counts)).astype(np.int32)
    dx = x_s[tgt_s] - x_s[obs_s]
    dy = y_s[tgt_s] - y_s[obs_s]
    d2 = dx * dx + dy * dy
    keep = d2 <= range_m * range_m
    return order[obs_s[keep]].astype(np.int64), order[tgt_s[keep]].astype(np.int64), d2[keep]


def perceive_rows(frame: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, lane: np.ndarray, edge: np.ndarray,
                  heading_rad: np.ndarray, is_cav: np.ndarray, params: PerceptionParams,
                  rng: np.random.Generator) -> Observations:
    """The perception core over rows of many frames (steps); pairs only form within a frame."""
    frame = np.asarray(frame, dtype=np.int64)
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    lane = np.asarray(lane, dtype=np.int64)
    edge = _edge_codes(edge)
    heading = np.asarray(heading_rad, dtype=np.float64)
    is_cav = np.asarray(is_cav, dtype=bool)
    n = frame.size
    obs, tgt, d2 = _pairs_within(frame, x, y, is_cav, params.sensor_range_m)
    # ego: the nearest CAV in range (ties: lowest row); candidates include occluded pairs
    nearest_d2 = np.full(n, np.inf)
    np.minimum.at(nearest_d2, tgt, d2)
    best = d2 == nearest_d2[tgt]
    ego = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(ego, tgt[best], obs[best])
    ego[ego == np.iinfo(np.int64).max] = -1
    group, rank = _lane_ranks(frame, edge, lane, x, y, heading)
    occluded = (group[obs] == group[tgt]) & (np.abs(rank[obs] - rank[tgt]) > 1)
    obs, tgt = obs[~occluded], tgt[~occluded]
    rx, ry = x[tgt].copy(), y[tgt].copy()
    mean, sd = NOISE_LEVELS_M[params.noise_level]
    if mean or sd:
        hv = ~is_cav[tgt]
        noise = rng.normal(mean, sd, size=(int(hv.sum()), 2))
        rx[hv] += noise[:, 0]
        ry[hv] += noise[:, 1]
    cav_x = np.where(is_cav, x, np.nan)
    cav_y = np.where(is_cav, y, np.nan)
    return Observations(observer=obs, target=tgt, x_m=rx, y_m=ry, ego=ego, cav_x_m=cav_x, cav_y_m=cav_y,
                        n_rows=n)


def perceive(snapshot, params: PerceptionParams, rng: np.random.Generator) -> Observations:
    """One step. `snapshot` has arrays x_m, y_m, lane, edge (or edge_code), heading_rad, is_cav (or kind)."""
    is_cav = getattr(snapshot, "is_cav", None)
    if is_cav is None:
        is_cav = np.asarray(snapshot.kind) == 2
    edge = getattr(snapshot, "edge_code", None)
    if edge is None:
        edge = snapshot.edge
    n = len(snapshot.x_m)
    return perceive_rows(np.zeros(n, np.int64), snapshot.x_m, snapshot.y_m, snapshot.lane, edge,
                         snapshot.heading_rad, is_cav, params, rng)


def fuse(observations: Observations, share: bool = True, comm_range_m: float = 300.0) -> Fused:
    """Per vehicle row: the mean of the reports the ego may use (see module doc), and the seen mask."""
    o = observations
    ego = o.ego[o.target]
    valid = ego >= 0
    if share:
        d = np.hypot(o.cav_x_m[o.observer] - o.cav_x_m[np.maximum(ego, 0)],
                     o.cav_y_m[o.observer] - o.cav_y_m[np.maximum(ego, 0)])
        use = valid & (d <= comm_range_m)
    else:
        use = valid & (o.observer == ego)
    t = o.target[use]
    count = np.bincount(t, minlength=o.n_rows)
    sx = np.bincount(t, weights=o.x_m[use], minlength=o.n_rows)
    sy = np.bincount(t, weights=o.y_m[use], minlength=o.n_rows)
    seen = count > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        fx = np.where(seen, sx / np.maximum(count, 1), np.nan)
        fy = np.where(seen, sy / np.maximum(count, 1), np.nan)
    # a CAV's own shared GPS position, bit for bit (a mean of equal reports may round)
    cav = ~np.isnan(o.cav_x_m)
    fx[cav], fy[cav], seen[cav] = o.cav_x_m[cav], o.cav_y_m[cav], True
    return Fused(x_m=fx, y_m=fy, seen=seen)


@dataclass
class ObservedRun:
    """Per row of a Run: the fleet's fused observed position and whether the vehicle was seen."""

    obs_x_m: np.ndarray
    obs_y_m: np.ndarray
    seen: np.ndarray
    noise_level: int
    share: bool
    seed: int


def observe_run(run, noise_level: int = 0, share: bool = True, seed: int = 0,
                params: PerceptionParams | None = None, progress: bool = False) -> ObservedRun:
    """Perception + fusion at every step of a recorded run (chunks of steps, reproducible from seed)."""
    params = params or PerceptionParams(noise_level=noise_level, share=share)
    if params.noise_level != noise_level or params.share != share:
        params = PerceptionParams(params.sensor_range_m, params.comm_range_m, noise_level, share)
    rng = np.random.default_rng([seed, noise_level, 7])
    n = run.step.size
    out_x = np.full(n, np.nan)
    out_y = np.full(n, np.nan)
    seen = np.zeros(n, dtype=bool)
    steps, bounds = run.step_bounds
    is_cav = run.kind == 2
    chunk_starts = list(range(0, steps.size, CHUNK_STEPS))
    iterator = chunk_starts
    if progress:
        from tqdm import tqdm

        iterator = tqdm(chunk_starts, unit="chunk", desc="perception")
    for c in iterator:
        a, b = bounds[c], bounds[min(c + CHUNK_STEPS, steps.size)]
        sl = slice(a, b)
        obs = perceive_rows(run.step[sl], run.x_m[sl], run.y_m[sl], run.lane[sl], run.edge_code[sl],
                            run.heading_rad[sl], is_cav[sl], params, rng)
        fused = fuse(obs, share=share, comm_range_m=params.comm_range_m)
        out_x[sl], out_y[sl], seen[sl] = fused.x_m, fused.y_m, fused.seen
    return ObservedRun(obs_x_m=out_x, obs_y_m=out_y, seen=seen, noise_level=noise_level, share=share,
                       seed=seed)
