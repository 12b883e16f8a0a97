"""Model inputs for many targets at t0: history sampling, gap fill, target frame, neighbour slots.

The ONE place that turns observed 10 Hz tracks into the tensors the predictors take; used offline
(`models.dataset`, `models.ngsim`) and online (the service worker). Pure numpy, vectorised over
targets, no I/O.

Conventions (PROTOCOL §2-3, ARCHITECTURE "Model inputs"):

- A *track* is a vehicle's observed world positions (east/north metres of the local frame) at
  consecutive 10 Hz samples, oldest first, with a validity mask (False = not observed then).
  A history track has `HIST_SAMPLES = 31` samples, n-30 ... n, the last one being t0 = n.
  A future track has `FUTURE_SAMPLES = 50` samples, n+1 ... n+50.
- Model history: the 16 points n-30, n-28, ..., n (5 Hz), oldest first, so `target_hist[:, -1]`
  is t0, which is (0, 0) for the target. Future: the 25 points n+2, n+4, ..., n+50.
- Target frame at t0 (`services.geo.to_target_frame`): origin at the target's observed position at
  t0, y along its heading, x lateral (positive to the right of the direction of travel).
- Heading (`estimate_heading`): the direction from the mean of the first `HEADING_AVG_SAMPLES`
  gap-filled history samples to the mean of the last ones (averaging tames observation noise: at
  noise level 4 a single-point displacement of a stopped car exceeds 1 m one time in five, the
  5-sample mean about one time in 2500). When that displacement is under
  `HEADING_MIN_DISPLACEMENT_M` (a stopped or crawling car) the caller's fallback heading is used
  (e.g. the vehicle's previous heading, or the road direction), else 0 (east).
- Gap fill (`fill_gaps`, at 10 Hz, before taking every second sample): a missing sample between
  two observed ones is linearly interpolated; one before the first (after the last) observed
  sample holds the first (last) observed position. Targets and neighbours must be observed at t0
  (the worker only knows where a vehicle is if it was seen now).
- Glitches (`plausible_samples`, the service's guard; the protocol's data never trips it): a
  sample reached from the one before faster than `MAX_PLAUSIBLE_SPEED_MPS`, or more than
  `MAX_STEP_DEVIATION_M` from where the two before it put it, is a glitch (a GPS jump of the
  observing CAV, a mis-associated id). One after which the track goes on with the motion from
  before it is a spike and dropped (the gap is filled); a jump that lasts restarts the track there
  (the samples before it are dropped), so no window spans a discontinuity.
- Neighbour slots (`select_neighbours`): every other vehicle observed at t0 with |y| <= 30 m and
  |x| <= 1.5 lane widths (own or adjacent lanes) in the target frame. Slot order is fixed: nearest
  first by Euclidean distance at t0; ties broken by y (ahead first), then by candidate index. The
  nearest `N_MAX = 8` are kept, so the cap drops the farthest. Empty slots are all-zero with mask 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from api.schemas import STEP_HZ
from services.geo import to_target_frame

STEP_STRIDE = 2  # 10 Hz samples per 5 Hz model point
MODEL_STEP_S = STEP_STRIDE / STEP_HZ  # 0.2 s between model points
HIST_POINTS = 16  # 3 s at 5 Hz, t0 included
FUTURE_POINTS = 25  # 5 s at 5 Hz
HIST_SAMPLES = (HIST_POINTS - 1) * STEP_STRIDE + 1  # 31 samples at 10 Hz, n-30 ... n
FUTURE_SAMPLES = FUTURE_POINTS * STEP_STRIDE  # 50 samples at 10 Hz, n+1 ... n+50
# the detector's prediction is its first point (h = 1 model step, 0.2 s): made at t0 = n - 2 for n
HORIZON_STEPS = STEP_STRIDE
N_MAX = 8
NEIGHBOUR_ALONG_M = 30.0
NEIGHBOUR_LATERAL_LANES = 1.5
HEADING_MIN_DISPLACEMENT_M = 1.0
HEADING_AVG_SAMPLES = 5
MAX_PLAUSIBLE_SPEED_MPS = 80.0  # 288 km/h: faster implied motion is no vehicle's, it is a glitch
# a sample this far from where its two predecessors' motion puts it is a glitch too: 0.1 s after
# them that is 500 m/s^2 of acceleration (a hard stop is 10); the protocol's noise (level 4, SD
# 0.4 m per coordinate) makes it a 5-sigma event, and a GNSS jump of 5-15 m at road speed passes
# the speed test (a 6 m lateral one at 25 m/s moves 6.5 m in 0.1 s)
MAX_STEP_DEVIATION_M = 5.0


def neighbour_radius_m(lane_width_m: float) -> float:
    """Distance within which every possible neighbour lies, whatever the target's heading."""
    return float(np.hypot(NEIGHBOUR_ALONG_M, NEIGHBOUR_LATERAL_LANES * lane_width_m))


def fill_gaps(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill unobserved samples of tracks `xy` [..., L, 2] given `valid` [..., L].

    Interior gaps are interpolated linearly, leading/trailing gaps hold the nearest observed sample;
    tracks with no observed sample come back as zeros.
    """
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if xy.shape[:-1] != valid.shape or xy.shape[-1] != 2:
        raise ValueError(f"valid must have shape {xy.shape[:-1]} for xy of shape {xy.shape}")
    full = valid.all(axis=-1)
    if full.all():
        return xy.copy()
    partial = ~full & valid.any(axis=-1)
    out = np.where(full[..., None, None], xy, 0.0)  # fully observed tracks as they are, unobserved ones 0
    if partial.any():  # interpolate only the tracks with gaps (the rare case: keeps the worker fast)
        out[partial] = _fill_partial(xy[partial], valid[partial])
    return out


def _fill_partial(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """`fill_gaps` on [R, L, 2] tracks that each have at least one observed sample."""
    length = valid.shape[-1]
    idx = np.arange(length)
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=-1)
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(valid, idx, length), axis=-1), axis=-1), axis=-1)
    lo = np.where(prev >= 0, prev, nxt)  # no earlier sample: hold the next one
    hi = np.where(nxt < length, nxt, prev)  # no later sample: hold the previous one
    lo = np.clip(lo, 0, length - 1)
    hi = np.clip(hi, 0, length - 1)
    x_lo = np.take_along_axis(xy, lo[..., None], axis=-2)
    x_hi = np.take_along_axis(xy, hi[..., None], axis=-2)
    span = (hi - lo).astype(np.float64)
    weight = np.divide(idx - lo, span, out=np.zeros_like(span), where=span > 0)
    return x_lo + weight[..., None] * (x_hi - x_lo)


def plausible_samples(
    xy: np.ndarray, valid: np.ndarray, max_speed_mps: float = MAX_PLAUSIBLE_SPEED_MPS
) -> np.ndarray:
    """`valid` [M, L] of 10 Hz tracks `xy` [M, L, 2] less their glitches: a spike (a sample reached
    from the previous observed one and left to the next faster than `max_speed_mps`) is dropped; a
    track that still jumps keeps only the samples from its last jump on. Unchanged where nothing
    jumps (the common case, a track with no gap and no fast step, costs one pass over its steps)."""
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    step = np.diff(xy, axis=-2)
    fast = (np.hypot(step[..., 0], step[..., 1]) > max_speed_mps / STEP_HZ) & valid[..., 1:] & valid[..., :-1]
    bend = np.diff(step, axis=-2)  # second differences: off where the motion before put it
    odd = (np.hypot(bend[..., 0], bend[..., 1]) > MAX_STEP_DEVIATION_M) & valid[..., 2:] & valid[..., 1:-1] \
        & valid[..., :-2]
    suspect = fast.any(axis=-1) | odd.any(axis=-1)
    if not valid.all():
        # a gap inside a track (not before its first sample or after its last, as for a vehicle just
        # seen) puts observed samples apart that the adjacent-pair check does not compare
        length = valid.shape[-1]
        first = np.argmax(valid, axis=-1)
        last = length - 1 - np.argmax(valid[..., ::-1], axis=-1)
        suspect |= (valid.sum(axis=-1) < last - first + 1) & valid.any(axis=-1)
    if not suspect.any():
        return valid
    out = valid.copy()
    out[suspect] = _without_glitches(xy[suspect], valid[suspect], max_speed_mps)
    return out


def _without_glitches(xy: np.ndarray, valid: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """`plausible_samples` of tracks that may have gaps or jumps (observed samples not adjacent)."""
    jump_in = _jumps_in(xy, valid, max_speed_mps)
    if not jump_in.any():
        return valid
    length = valid.shape[-1]
    jump_out = np.zeros_like(jump_in)  # sample i jumps out iff the next observed one jumps in
    nxt = _next_observed(valid)
    has_next = nxt < length
    jump_out[has_next] = np.take_along_axis(jump_in, np.minimum(nxt, length - 1), axis=-1)[has_next]
    # a spike's next sample goes on with the motion from before it; after a jump that lasts it does
    # not (and "jumps out" too, by the deviation test, measured from the jumped sample)
    prev, prev2 = _two_previous_observed(valid)
    judged = (prev >= 0) & (prev2 >= 0) & has_next & (nxt - prev <= 3 * (prev - prev2))
    resumes = _off_path_m(xy, nxt, prev, prev2) <= MAX_STEP_DEVIATION_M
    kept = valid & ~(jump_in & np.where(judged, resumes, jump_out))
    jump_in = _jumps_in(xy, kept, max_speed_mps)
    # the track restarts at its last jump: the first of the last run of flagged samples (the one
    # after a jump is flagged too, its motion measured from the jumped sample)
    prev = _previous_observed(kept)
    follows = np.take_along_axis(jump_in, np.maximum(prev, 0), axis=-1) & (prev >= 0)
    starts = jump_in & ~follows
    last_jump = np.max(np.where(starts, np.arange(length), -1), axis=-1, keepdims=True)
    return kept & (np.arange(length) >= last_jump)


def _previous_observed(valid: np.ndarray) -> np.ndarray:
    """Index of the observed sample before each one (-1: none)."""
    idx = np.arange(valid.shape[-1])
    upto = np.maximum.accumulate(np.where(valid, idx, -1), axis=-1)
    return np.concatenate([np.full(valid.shape[:-1] + (1,), -1), upto[..., :-1]], axis=-1)


def _two_previous_observed(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two observed samples before each one (-1: none), the nearer first."""
    prev = _previous_observed(valid)
    return prev, np.take_along_axis(prev, np.maximum(prev, 0), axis=-1)


def _off_path_m(xy: np.ndarray, at: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """[M, L]: how far sample `at` lies from where samples p2 then p1 put it, going on at their
    velocity (indices [M, L]; where one is out of range the figure is meaningless, masked by the
    caller)."""
    length = xy.shape[-2]

    def sample(i: np.ndarray) -> np.ndarray:
        return np.take_along_axis(xy, np.clip(i, 0, length - 1)[..., None], axis=-2)

    apart = p1 - p2
    ratio = np.divide(at - p1, apart, out=np.zeros(apart.shape), where=apart > 0)[..., None]
    miss = sample(at) - (sample(p1) + (sample(p1) - sample(p2)) * ratio)
    return np.hypot(miss[..., 0], miss[..., 1])


def _next_observed(valid: np.ndarray) -> np.ndarray:
    """Index of the observed sample after each one (L: none)."""
    length = valid.shape[-1]
    idx = np.arange(length)
    reversed_ = np.flip(np.where(valid, idx, length), axis=-1)
    fromhere = np.flip(np.minimum.accumulate(reversed_, axis=-1), axis=-1)
    return np.concatenate([fromhere[..., 1:], np.full(valid.shape[:-1] + (1,), length)], axis=-1)


def _jumps_in(xy: np.ndarray, valid: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """[M, L]: an observed sample reached from the previous observed one faster than max_speed_mps,
    or farther than MAX_STEP_DEVIATION_M from where the two observed before it put it (extrapolated
    no farther than 2 samples, nor farther than their own distance apart: beyond that the
    extrapolation's noise grows past the threshold)."""
    xy = np.asarray(xy, dtype=np.float64)
    idx = np.broadcast_to(np.arange(valid.shape[-1]), valid.shape)
    prev, prev2 = _two_previous_observed(valid)
    d = xy - np.take_along_axis(xy, np.maximum(prev, 0)[..., None], axis=-2)
    dt_s = (idx - prev) / STEP_HZ
    too_fast = (prev >= 0) & (np.hypot(d[..., 0], d[..., 1]) > max_speed_mps * dt_s)
    ahead, apart = idx - prev, prev - prev2
    near = (prev >= 0) & (prev2 >= 0) & (ahead <= 2) & (ahead <= apart)
    bent = near & (_off_path_m(xy, idx, prev, prev2) > MAX_STEP_DEVIATION_M)
    return valid & (too_fast | bent)


def estimate_heading(
    track_xy: np.ndarray,
    valid: np.ndarray,
    fallback_heading_rad: np.ndarray | float | None = None,
    min_displacement_m: float = HEADING_MIN_DISPLACEMENT_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Heading [K] (rad, counter-clockwise from east) from each target's own observed track [K, L, 2].

    Returns (heading_rad, from_history): `from_history` is False where the displacement was below
    `min_displacement_m` and the fallback (or 0) was used.
    """
    filled = fill_gaps(track_xy, valid)
    k = min(HEADING_AVG_SAMPLES, max(1, filled.shape[-2] // 2))
    start = filled[..., :k, :].mean(axis=-2)
    end = filled[..., -k:, :].mean(axis=-2)
    d = end - start
    moved = np.hypot(d[..., 0], d[..., 1]) >= min_displacement_m
    moved &= np.asarray(valid, dtype=bool).any(axis=-1)
    heading = np.arctan2(d[..., 1], d[..., 0])
    fallback = np.zeros(heading.shape) if fallback_heading_rad is None else fallback_heading_rad
    fallback = np.broadcast_to(np.asarray(fallback, dtype=np.float64), heading.shape)
    return np.where(moved, heading, fallback), moved


def neighbour_candidates(
    target_xy: np.ndarray,
    all_xy: np.ndarray,
    all_valid: np.ndarray | None = None,
    *,
    target_group: np.ndarray | None = None,
    all_group: np.ndarray | None = None,
    exclude: np.ndarray | None = None,
    radius_m: float,
) -> np.ndarray:
    """Indices into `all_xy` [M, 2] of the vehicles within `radius_m` of each target [K, 2].

    Returns int64 [K, C], padded with -1 (C = the largest count). `exclude` [K] drops one index per
    target (the target itself); `target_group` [K] / `all_group` [M] (e.g. the 10 Hz step) restrict
    candidates to the same group, so many time steps can be searched in one call. Vectorised: the
    vehicles are sorted by (group, east) and each target scans only its east band.
    """
    target_xy = np.asarray(target_xy, dtype=np.float64).reshape(-1, 2)
    all_xy = np.asarray(all_xy, dtype=np.float64).reshape(-1, 2)
    k, m = len(target_xy), len(all_xy)
    radius = float(radius_m)
    ok = np.ones(m, dtype=bool) if all_valid is None else np.asarray(all_valid, dtype=bool)
    tg = np.zeros(k, dtype=np.int64) if target_group is None else np.asarray(target_group, dtype=np.int64)
    ag = np.zeros(m, dtype=np.int64) if all_group is None else np.asarray(all_group, dtype=np.int64)
    keep = np.flatnonzero(ok & np.isfinite(all_xy).all(axis=1))
    if k == 0 or len(keep) == 0:
        return np.full((k, 0), -1, dtype=np.int64)
    order = keep[np.lexsort((all_xy[keep, 0], ag[keep]))]
    # One sorted key (group rank, east) with groups spaced further apart than any search band, so a
    # single searchsorted finds each target's east band inside its own group.
    groups = np.unique(ag[order])
    t_rank = np.minimum(np.searchsorted(groups, tg), len(groups) - 1)
    in_groups = groups[t_rank] == tg
    east_min = min(all_xy[order, 0].min(), target_xy[:, 0].min())
    span = max(all_xy[order, 0].max(), target_xy[:, 0].max()) - east_min + 4.0 * radius + 1.0
    key = np.searchsorted(groups, ag[order]) * span + (all_xy[order, 0] - east_min)
    t_key = t_rank * span + (target_xy[:, 0] - east_min)
    lo = np.searchsorted(key, t_key - radius, side="left")
    hi = np.where(in_groups, np.searchsorted(key, t_key + radius, side="right"), lo)
    width = int((hi - lo).max()) if k else 0
    if width == 0:
        return np.full((k, 0), -1, dtype=np.int64)
    pos = lo[:, None] + np.arange(width)[None, :]
    inside = pos < hi[:, None]
    cand = order[np.minimum(pos, len(order) - 1)]
    d = all_xy[cand] - target_xy[:, None, :]
    inside &= np.hypot(d[..., 0], d[..., 1]) <= radius
    if exclude is not None:
        inside &= cand != np.asarray(exclude, dtype=np.int64)[:, None]
    # compact: the kept candidates first, in their east order
    rank = np.argsort(~inside, axis=1, kind="stable")
    cand = np.take_along_axis(np.where(inside, cand, -1), rank, axis=1)
    width = int(inside.sum(axis=1).max())
    return cand[:, :width]


def select_neighbours(
    origin_xy: np.ndarray,
    heading_rad: np.ndarray,
    cand_xy: np.ndarray,
    cand_valid: np.ndarray,
    *,
    lane_width_m: float,
    n_max: int = N_MAX,
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour slots of each target among its candidates' t0 positions `cand_xy` [K, C, 2].

    Returns (slot_index [K, n_max] into axis 1 of `cand_xy`, -1 for an empty slot; slot_mask bool
    [K, n_max]). Order: nearest first (Euclidean, target frame), then ahead first, then index.
    """
    origin_xy = np.asarray(origin_xy, dtype=np.float64)
    heading_rad = np.asarray(heading_rad, dtype=np.float64)
    cand_xy = np.asarray(cand_xy, dtype=np.float64)
    cand_valid = np.asarray(cand_valid, dtype=bool)
    k, c = cand_valid.shape
    if c == 0:
        return np.full((k, n_max), -1, dtype=np.int64), np.zeros((k, n_max), dtype=bool)
    lat, along = to_target_frame(
        cand_xy[..., 0], cand_xy[..., 1], origin_xy[:, 0:1], origin_xy[:, 1:2], heading_rad[:, None]
    )
    ok = cand_valid & np.isfinite(lat) & np.isfinite(along)
    ok &= (np.abs(along) <= NEIGHBOUR_ALONG_M) & (np.abs(lat) <= NEIGHBOUR_LATERAL_LANES * lane_width_m)
    dist = np.where(ok, np.hypot(lat, along), np.inf)
    along_key = np.where(ok, -along, np.inf)
    index_key = np.broadcast_to(np.arange(c), (k, c))
    order = np.lexsort((index_key, along_key, dist), axis=1)[:, :n_max]
    chosen_ok = np.take_along_axis(ok, order, axis=1)
    slot = np.where(chosen_ok, order, -1)
    if slot.shape[1] < n_max:
        pad = n_max - slot.shape[1]
        slot = np.pad(slot, ((0, 0), (0, pad)), constant_values=-1)
        chosen_ok = np.pad(chosen_ok, ((0, 0), (0, pad)), constant_values=False)
    return slot, chosen_ok


def track_in_frame(
    track_xy: np.ndarray, origin_xy: np.ndarray, heading_rad: np.ndarray
) -> np.ndarray:
    """World tracks [K, ..., 2] -> target frame (x lateral, y along) of each target k."""
    track_xy = np.asarray(track_xy, dtype=np.float64)
    extra = (1,) * (track_xy.ndim - 2)
    ox = np.asarray(origin_xy, dtype=np.float64)[:, 0].reshape(-1, *extra)
    oy = np.asarray(origin_xy, dtype=np.float64)[:, 1].reshape(-1, *extra)
    h = np.asarray(heading_rad, dtype=np.float64).reshape(-1, *extra)
    lat, along = to_target_frame(track_xy[..., 0], track_xy[..., 1], ox, oy, h)
    return np.stack([lat, along], axis=-1)


def history_points(track_xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Gap-filled 10 Hz history tracks [..., 31, 2] -> the 16 model points n-30, n-28, ..., n."""
    if track_xy.shape[-2] != HIST_SAMPLES:
        raise ValueError(f"history tracks must have {HIST_SAMPLES} samples, got {track_xy.shape[-2]}")
    return fill_gaps(track_xy, valid)[..., ::STEP_STRIDE, :]


def future_points(
    future_xy: np.ndarray, future_valid: np.ndarray, origin_xy: np.ndarray, heading_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """10 Hz future tracks [K, 50, 2] (n+1 ... n+50) -> (future [K, 25, 2] float32 in the target frame,
    future_valid [K, 25]) at n+2, n+4, ..., n+50. Not gap-filled: a missing point is a masked target."""
    if future_xy.shape[-2] != FUTURE_SAMPLES:
        raise ValueError(f"future tracks must have {FUTURE_SAMPLES} samples, got {future_xy.shape[-2]}")
    pts = np.asarray(future_xy)[:, STEP_STRIDE - 1 :: STEP_STRIDE]
    ok = np.asarray(future_valid, dtype=bool)[:, STEP_STRIDE - 1 :: STEP_STRIDE]
    fut = track_in_frame(pts, origin_xy, heading_rad)
    return np.where(ok[..., None], fut, 0.0).astype(np.float32), ok


@dataclass(frozen=True)
class ModelInputs:
    """Predictor inputs for K targets at t0, plus how to map predictions back to the world."""

    target_hist: np.ndarray  # float32 [K, 16, 2], target frame, oldest first, [:, -1] = (0, 0)
    nbr_hist: np.ndarray  # float32 [K, N_MAX, 16, 2], same frame, zeros in empty slots
    nbr_mask: np.ndarray  # float32 [K, N_MAX], 1 = slot holds a neighbour
    origin_xy: np.ndarray  # float64 [K, 2], the target's observed world position at t0
    heading_rad: np.ndarray  # float64 [K], frame heading, counter-clockwise from east
    heading_from_history: np.ndarray  # bool [K], False where the fallback heading was used
    nbr_index: np.ndarray  # int64 [K, N_MAX], the neighbour's index in the caller's vehicle array, -1 empty


def inputs_from_tracks(
    target_track: np.ndarray,
    target_valid: np.ndarray,
    slot_track: np.ndarray,
    slot_valid: np.ndarray,
    slot_mask: np.ndarray,
    origin_xy: np.ndarray,
    heading_rad: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assemble the model tensors from 10 Hz world tracks already gathered per slot.

    target_track [K, 31, 2], slot_track [K, S, 31, 2] with their masks; slot_mask [K, S].
    """
    target_hist = track_in_frame(history_points(target_track, target_valid), origin_xy, heading_rad)
    slot_mask = np.asarray(slot_mask, dtype=bool) & np.asarray(slot_valid, dtype=bool).any(axis=-1)
    # only the occupied slots (2 of 8 on average) are gap-filled and turned into the target frame;
    # each track is treated on its own, so the numbers are those of doing every slot
    nbr_hist = np.zeros((*slot_mask.shape, HIST_POINTS, 2), dtype=np.float32)
    k, s = np.nonzero(slot_mask)
    if len(k):
        points = history_points(np.asarray(slot_track)[k, s], np.asarray(slot_valid, dtype=bool)[k, s])
        origin, heading = np.asarray(origin_xy, dtype=np.float64), np.asarray(heading_rad, dtype=np.float64)
        nbr_hist[k, s] = track_in_frame(points, origin[k], heading[k])
    return target_hist.astype(np.float32), nbr_hist, slot_mask.astype(np.float32)


def build_region_inputs(
    tracks_xy: np.ndarray,
    tracks_valid: np.ndarray,
    target_rows: np.ndarray,
    *,
    fallback_heading_rad: np.ndarray | float | None = None,
    lane_width_m: float,
    n_max: int = N_MAX,
) -> ModelInputs:
    """Model inputs for the targets `target_rows` [K] among M vehicles of one region at one t0.

    `tracks_xy` [M, 31, 2] / `tracks_valid` [M, 31]: every vehicle's observed world positions at
    n-30 ... n (what the worker keeps per vehicle). Every vehicle seen at t0 is a candidate
    neighbour. The targets must be seen at t0 (ValueError otherwise).
    """
    rows = np.asarray(target_rows, dtype=np.int64)
    if fallback_heading_rad is not None:
        fallback_heading_rad = np.broadcast_to(np.asarray(fallback_heading_rad, dtype=np.float64), rows.shape)
    return build_inputs_of_regions(
        [RegionTracks(tracks_xy, tracks_valid, rows, fallback_heading_rad)], lane_width_m=lane_width_m,
        n_max=n_max,
    )[0]


@dataclass(frozen=True)
class RegionTracks:
    """One region's vehicles at one t0, for `build_inputs_of_regions` (`build_region_inputs`' arguments)."""

    tracks_xy: np.ndarray  # [M, 31, 2]
    tracks_valid: np.ndarray  # [M, 31]
    target_rows: np.ndarray  # [K]
    fallback_heading_rad: np.ndarray | None = None  # [K]


def build_inputs_of_regions(
    regions: list[RegionTracks], *, lane_width_m: float, n_max: int = N_MAX
) -> list[ModelInputs]:
    """`build_region_inputs` of many regions (a worker's wave) in one pass: the same numbers, each
    region's vehicles its own candidates only (their frames differ), a fixed cost paid once (numpy's
    per-call overhead was about 0.5 ms per region step, whatever its size)."""
    if not regions:
        return []
    xys, valids, rowss, fallbacks, groups = [], [], [], [], []
    offset = 0
    for g, region in enumerate(regions):
        xy = np.asarray(region.tracks_xy, dtype=np.float64)
        valid = np.asarray(region.tracks_valid, dtype=bool)
        if xy.ndim != 3 or xy.shape[1:] != (HIST_SAMPLES, 2):
            raise ValueError(f"tracks_xy must have shape [M, {HIST_SAMPLES}, 2], got {xy.shape}")
        if valid.shape != xy.shape[:2]:
            raise ValueError(f"tracks_valid must have shape {xy.shape[:2]}, got {valid.shape}")
        rows = np.asarray(region.target_rows, dtype=np.int64)
        if not valid[rows, -1].all():
            raise ValueError("target_rows: every target must be observed at t0 (last sample)")
        xys.append(xy)
        valids.append(valid)
        rowss.append(rows + offset)
        groups.append(np.full(len(xy), g, dtype=np.int64))
        if region.fallback_heading_rad is not None:
            fallbacks.append(np.asarray(region.fallback_heading_rad, dtype=np.float64))
        offset += len(xy)
    if fallbacks and len(fallbacks) != len(regions):
        raise ValueError("fallback_heading_rad: give it for every region or for none")
    tracks_xy, tracks_valid = np.concatenate(xys), np.concatenate(valids)
    rows, group = np.concatenate(rowss), np.concatenate(groups)
    fallback = np.concatenate(fallbacks) if fallbacks else None
    t0_xy, t0_ok = tracks_xy[:, -1], tracks_valid[:, -1]
    origin = t0_xy[rows]
    # every vehicle's track gap-filled once: targets and neighbours are the same vehicles, and a
    # filled track is fully "observed" below (each track is filled on its own: same numbers)
    filled = fill_gaps(tracks_xy, tracks_valid)
    seen = np.ones(tracks_valid.shape, dtype=bool)
    heading, from_history = estimate_heading(filled[rows], seen[rows], fallback)
    cand = neighbour_candidates(origin, t0_xy, t0_ok, target_group=group[rows], all_group=group,
                                exclude=rows, radius_m=neighbour_radius_m(lane_width_m))
    if cand.shape[1] == 0:  # keep one (empty) column so the gathers below have something to index
        cand = np.full((len(rows), 1), -1, dtype=np.int64)
    cand_ok = cand >= 0
    slot, slot_mask = select_neighbours(
        origin, heading, t0_xy[np.maximum(cand, 0)], cand_ok, lane_width_m=lane_width_m, n_max=n_max
    )
    nbr_index = np.where(slot_mask, np.take_along_axis(cand, np.maximum(slot, 0), axis=1), -1)
    gather = np.maximum(nbr_index, 0)
    target_hist, nbr_hist, nbr_mask = inputs_from_tracks(
        filled[rows], seen[rows], filled[gather], seen[gather] & slot_mask[..., None], slot_mask,
        origin, heading,
    )
    out, start, vehicles = [], 0, 0
    for region, xy in zip(regions, xys, strict=True):
        k = len(region.target_rows)
        own = slice(start, start + k)
        out.append(ModelInputs(
            target_hist=target_hist[own], nbr_hist=nbr_hist[own], nbr_mask=nbr_mask[own],
            origin_xy=origin[own], heading_rad=heading[own], heading_from_history=from_history[own],
            nbr_index=np.where(nbr_index[own] >= 0, nbr_index[own] - vehicles, -1).astype(np.int64),
        ))
        start, vehicles = start + k, vehicles + len(xy)
    return out
