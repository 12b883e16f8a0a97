"""A hand-built fleet for service tests: straight multi-lane road, HVs and CAVs, one HV that swerves.

Pure numpy. Positions in a local metric frame (east, north) around `origin` (default
`ORIGIN_LON/LAT`), converted to lon/lat with `services.geo` like a real CAV's GPS. Every CAV
reports every HV within 60 m (no occlusion: the service, not perception, is under test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services import keys
from services.geo import local_m_to_lonlat

ORIGIN_LON, ORIGIN_LAT = -72.2540, 41.8077
LANE_WIDTH_M = 3.2
SENSOR_RANGE_M = 60.0


@dataclass
class Fleet:
    ids: list[str]
    is_cav: np.ndarray  # bool [V]
    x_m: np.ndarray  # [S, V]
    y_m: np.ndarray  # [S, V]
    lon: np.ndarray
    lat: np.ndarray
    abnormal: str | None
    switch_step: int | None  # index into the steps axis
    noise_m: np.ndarray | None = None  # [S, V observer, V observed, 2] report noise (metres), None = exact
    origin: tuple[float, float] = (ORIGIN_LON, ORIGIN_LAT)  # (lon, lat) of the local frame's origin


def build_fleet(
    n_hv: int = 12,
    n_cav: int = 4,
    steps: int = 120,
    speed_mps: float = 25.0,
    abnormal_at: int | None = 70,
    seed: int = 0,
    noise_mean_m: float = 0.0,
    noise_sd_m: float = 0.0,
    origin: tuple[float, float] = (ORIGIN_LON, ORIGIN_LAT),
    heading_deg: float = 0.0,
) -> Fleet:
    """HVs and CAVs (every 4th vehicle) over 3 lanes heading east, or `heading_deg` north of east;
    hv-0 turns abnormal at `abnormal_at`.

    The abnormal driver brakes hard and swerves across a lane and back (the kind of sudden change
    the detector is for); everyone else drives at constant speed with a little speed jitter.
    """
    rng = np.random.default_rng(seed)
    n = n_hv + n_cav
    lane = np.arange(n) % 3
    x0 = np.linspace(0.0, 12.0 * n, n) + rng.uniform(-2.0, 2.0, n)
    y0 = lane * LANE_WIDTH_M
    v = speed_mps + rng.uniform(-1.0, 1.0, n)
    t = np.arange(steps) * 0.1
    x = x0[None, :] + v[None, :] * t[:, None]
    y = np.repeat(y0[None, :], steps, axis=0).astype(np.float64)
    if abnormal_at is not None:
        k = np.arange(steps) - abnormal_at
        after = k >= 0
        ks = np.where(after, k, 0) * 0.1
        # hard braking (-7 m/s^2 for 1.5 s) and a 3.2 m lateral swerve over ~1 s
        brake = np.where(
            after, -0.5 * 7.0 * np.minimum(ks, 1.5) ** 2 - 7.0 * 1.5 * np.maximum(ks - 1.5, 0), 0
        )
        x[:, 0] += brake
        y[:, 0] += np.where(after, LANE_WIDTH_M * np.sin(np.minimum(ks, 1.0) * np.pi / 2.0), 0.0)
    if heading_deg:
        c, s_ = np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))
        x, y = c * x - s_ * y, s_ * x + c * y
    lon, lat = local_m_to_lonlat(x, y, *origin)
    is_cav = np.zeros(n, dtype=bool)
    is_cav[np.linspace(1, n - 1, n_cav).round().astype(int)] = True
    hv_rank = np.cumsum(~is_cav) - 1
    cav_rank = np.cumsum(is_cav) - 1
    ids = [f"cav-{cav_rank[i]}" if is_cav[i] else f"hv-{hv_rank[i]}" for i in range(n)]
    noise = None
    if noise_sd_m or noise_mean_m:  # PROTOCOL §2: Gaussian per coordinate per observation
        noise = rng.normal(noise_mean_m, noise_sd_m, size=(steps, n, n, 2))
    return Fleet(ids, is_cav, x, y, lon, lat, "hv-0" if abnormal_at is not None else None, abnormal_at, noise,
                 origin)


def report_m(fleet: Fleet, s: int, cav: int, hv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What CAV `cav` reports of the HVs `hv` at step s, metres (true position plus its noise)."""
    x, y = fleet.x_m[s, hv].copy(), fleet.y_m[s, hv].copy()
    if fleet.noise_m is not None:
        x += fleet.noise_m[s, cav, hv, 0]
        y += fleet.noise_m[s, cav, hv, 1]
    return x, y


def messages_at(fleet: Fleet, s: int, t0_s: float, seq_base: int = 0) -> list[dict]:
    """Every CAV's share at step index s (t = t0 + s/10), as wire dicts (api.schemas.ShareMessage)."""
    out = []
    hv = np.flatnonzero(~fleet.is_cav)
    for c in np.flatnonzero(fleet.is_cav):
        d = np.hypot(fleet.x_m[s, hv] - fleet.x_m[s, c], fleet.y_m[s, hv] - fleet.y_m[s, c])
        seen = hv[d <= SENSOR_RANGE_M]
        rx, ry = report_m(fleet, s, c, seen)
        lon, lat = local_m_to_lonlat(rx, ry, *fleet.origin)
        sensed = [
            {"object_id": fleet.ids[i], "lat": float(la), "lon": float(lo)}
            for i, la, lo in zip(seen, lat, lon, strict=True)
        ]
        out.append(
            {
                "cav_id": fleet.ids[c],
                "seq": seq_base + s,
                "t": round(t0_s + s * 0.1, 1),
                "own": {"lat": float(fleet.lat[s, c]), "lon": float(fleet.lon[s, c])},
                "sensed": sensed,
            }
        )
    return out


def offline_reference(fleet: Fleet, predictor, detector, *, lane_width_m: float | None = None
                      ) -> tuple[set[tuple[str, int]], dict[str, int]]:
    """What the service must find, computed the offline way in one pass over the whole fleet.

    `lane_width_m`: the neighbour rule's, as the service under test has it (default: the settings'
    default, `HVWATCH_LANE_WIDTH_M` unset), not the fleet's road (`LANE_WIDTH_M`).

    Fused position = the mean of the reports (`messages_at`'s, noise included; CAVs their own fix);
    model inputs from `services.windows.build_region_inputs` over every seen vehicle at each t0, for
    targets seen at t0 and t0 - 30; errors with `services.windows.future_points` and
    `services.errors.point_errors_m` (the offline code path); the detector run over each
    target's steps. Returns ({(target id, step index) of every alarm}, {target id: n_updates}).
    """
    from services import errors as offline_errors
    from services.settings import Settings
    from services.windows import HIST_SAMPLES, build_region_inputs, future_points

    if lane_width_m is None:
        lane_width_m = Settings.model_fields["lane_width_m"].default

    steps, n = fleet.x_m.shape
    hv = np.flatnonzero(~fleet.is_cav)
    seen = np.zeros((steps, n), dtype=bool)
    seen[:, fleet.is_cav] = True
    xy = np.stack([fleet.x_m, fleet.y_m], axis=-1)
    for s in range(steps):
        total = np.zeros((n, 2))
        count = np.zeros(n)
        for c in np.flatnonzero(fleet.is_cav):
            d = np.hypot(fleet.x_m[s, hv] - fleet.x_m[s, c], fleet.y_m[s, hv] - fleet.y_m[s, c])
            rows = hv[d <= SENSOR_RANGE_M]
            rx, ry = report_m(fleet, s, c, rows)
            total[rows, 0] += rx
            total[rows, 1] += ry
            count[rows] += 1
        seen[s, hv[count[hv] > 0]] = True
        fused = count > 0
        xy[s, fused] = total[fused] / count[fused, None]
    errors = np.full((steps, n), np.nan)
    preds: dict[int, tuple] = {}
    fallback = np.zeros(n)
    for s in range(HIST_SAMPLES - 1, steps):
        if s - 2 in preds:
            rows, origin, heading, pred = preds.pop(s - 2)
            ok = seen[s, rows]
            fut = np.zeros((len(rows), 50, 2))
            fut_valid = np.zeros((len(rows), 50), dtype=bool)
            fut[:, 1] = xy[s, rows]
            fut_valid[:, 1] = ok
            future, future_valid = future_points(fut, fut_valid, origin, heading)
            e, valid = offline_errors.point_errors_m(pred, future, future_valid, 1)
            errors[s, rows[valid]] = e[valid]
        present = np.flatnonzero(seen[s])
        targets = np.flatnonzero(~fleet.is_cav[present] & seen[s - HIST_SAMPLES + 1, present])
        if targets.size == 0:
            continue
        tracks = np.transpose(xy[s - HIST_SAMPLES + 1 : s + 1, present], (1, 0, 2))
        valid = seen[s - HIST_SAMPLES + 1 : s + 1, present].T
        inputs = build_region_inputs(tracks, valid, targets, fallback_heading_rad=fallback[present[targets]],
                                     lane_width_m=lane_width_m)
        rows = present[targets]
        fallback[rows] = np.where(inputs.heading_from_history, inputs.heading_rad, fallback[rows])
        pred = predictor.predict(inputs.target_hist, inputs.nbr_hist, inputs.nbr_mask)
        preds[s] = (rows, inputs.origin_xy, inputs.heading_rad, pred)
    offline_reference.last_errors = errors  # for debugging a disagreement
    stats, alarms = detector.run(errors.T, np.isfinite(errors.T))
    found = {(fleet.ids[v], int(s)) for v, s in zip(*np.nonzero(alarms), strict=True)}
    counts = {fleet.ids[v]: int(np.isfinite(errors[:, v]).sum()) for v in hv}
    return found, counts


def committed_regions(client, partitions: int) -> dict[str, int]:
    """Every region in the partitions' indexes, with its last committed step."""
    pipe = client.pipeline(transaction=False)
    for index in keys.region_indexes(partitions):
        pipe.zrange(index, 0, -1, withscores=True)
    return {r.decode(): int(s) for members in pipe.execute() for r, s in members}
