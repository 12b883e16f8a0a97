"""Replay offsetting: K rigid copies of a run, far apart, with distinct ids and faithful lon/lat."""

from __future__ import annotations

import numpy as np
import pytest

from loadtest.replay import (
    REPLICA_SPACING_M,
    ReplicatedRun,
    replica_offsets_m,
    replicated_abnormal,
    strip_replica_prefix,
)
from services.geo import local_m_to_lonlat, lonlat_to_local_m

LON0, LAT0 = -72.2540, 41.8077


def _columns() -> dict[str, np.ndarray]:
    # 3 steps; vehicles a (HV), b (CAV) every step, c (abnormal) from step 2
    step = np.array([1, 1, 2, 2, 2, 3, 3, 3], dtype=np.int32)
    vid = np.array(["a", "b", "a", "b", "c", "a", "b", "c"], dtype=object)
    x = np.array([0.0, 10.0, 3.0, 13.0, 50.0, 6.0, 16.0, 52.5])
    y = np.array([0.0, 3.5, 0.0, 3.5, 7.0, 0.0, 3.5, 7.0])
    lon, lat = local_m_to_lonlat(x, y, LON0, LAT0)
    return {"step": step, "vid": vid, "x_m": x, "y_m": y, "lon": lon, "lat": lat,
            "speed_mps": np.full(8, 30.0, np.float32), "lane": np.array([0, 1, 0, 1, 2, 0, 1, 2], np.int16),
            "edge": np.array(["hw"] * 8, dtype=object), "heading_rad": np.zeros(8, np.float32),
            "kind": np.array([0, 2, 0, 2, 1, 0, 2, 1], np.int8),
            "switched": np.array([False] * 7 + [True])}


def test_offsets_form_a_grid_far_apart() -> None:
    off = replica_offsets_m(5)
    assert off.shape == (5, 2)
    assert np.allclose(off[0], 0.0)
    d = np.hypot(off[:, None, 0] - off[None, :, 0], off[:, None, 1] - off[None, :, 1])
    assert d[~np.eye(5, dtype=bool)].min() == pytest.approx(REPLICA_SPACING_M)
    with pytest.raises(ValueError):
        replica_offsets_m(0)


def test_replicas_never_share_a_region_tile_nor_a_place_across_batches() -> None:
    """Each replica of a 1 km run lies on region tiles of its own (a shared tile's step would come
    from two gateways), and a later batch (`first`) never reuses an earlier batch's places."""
    from services.keys import regions_of
    from services.settings import Settings

    region_deg = Settings().region_deg
    batches = [replica_offsets_m(9), replica_offsets_m(10, first=9), replica_offsets_m(40, first=19)]
    offsets = np.concatenate(batches)
    assert len({tuple(o) for o in offsets}) == len(offsets)
    tiles = []
    for east, north in offsets:  # the run's corners: 1 km of road, 20 m across
        lon, lat = local_m_to_lonlat(east + np.array([0.0, 1000.0, 0.0, 1000.0]),
                                     north + np.array([0.0, 0.0, 20.0, 20.0]), LON0, LAT0)
        tiles.append(set(regions_of(list(lat), list(lon), region_deg)))
    for i in range(len(tiles)):
        for j in range(i):
            assert not tiles[i] & tiles[j], (i, j)


def test_replicas_are_rigid_copies_with_prefixed_ids() -> None:
    cols = _columns()
    rep = ReplicatedRun(cols, LON0, LAT0, replicas=3)
    assert len(rep) == 3
    truth = rep.step_truth(1)  # step 2: a, b, c
    assert truth.step == 2
    assert truth.vid.tolist() == ["r0-a", "r0-b", "r0-c", "r1-a", "r1-b", "r1-c", "r2-a", "r2-b", "r2-c"]
    assert truth.edge.tolist()[:3] == ["r0-hw"] * 3 and truth.edge.tolist()[3] == "r1-hw"
    off = replica_offsets_m(3)
    for k in range(3):
        sl = slice(3 * k, 3 * k + 3)
        assert np.allclose(truth.x_m[sl] - off[k, 0], cols["x_m"][2:5])
        assert np.allclose(truth.y_m[sl] - off[k, 1], cols["y_m"][2:5])
        # lon/lat are the shifted local positions on the Earth, to well under a millimetre
        east, north = lonlat_to_local_m(truth.lon[sl], truth.lat[sl], LON0, LAT0)
        assert np.allclose(east, truth.x_m[sl], atol=1e-4) and np.allclose(north, truth.y_m[sl], atol=1e-4)
        assert truth.kind[sl].tolist() == [0, 2, 1]
    # replica 0 is the run itself, bit for bit
    assert np.array_equal(truth.lon[:3], cols["lon"][2:5]) and np.array_equal(truth.lat[:3], cols["lat"][2:5])
    assert truth.is_cav.tolist() == [False, True, False] * 3


def test_ids_and_ground_truth_per_replica() -> None:
    assert strip_replica_prefix("r12-v000031") == (12, "v000031")
    with pytest.raises(ValueError):
        strip_replica_prefix("v000031")
    ab = replicated_abnormal([{"id": "c", "switch_step": 3}], 2)
    assert ab == [{"id": "r0-c", "switch_step": 3}, {"id": "r1-c", "switch_step": 3}]


def test_unsorted_rows_are_refused() -> None:
    cols = _columns()
    cols["step"] = cols["step"][::-1].copy()
    with pytest.raises(ValueError):
        ReplicatedRun(cols, LON0, LAT0, replicas=1)


def test_replica_perception_matches_the_run_draw_for_draw() -> None:
    """With one replica, perceiving the replayed steps draws exactly what observe_run draws offline."""
    from loadtest.perception import PerceptionParams, perceive, perceive_rows

    cols = _columns()
    rep = ReplicatedRun(cols, LON0, LAT0, replicas=1)
    params = PerceptionParams(noise_level=2)
    rng = np.random.default_rng([0, 2, 7])
    live = [perceive(t, params, rng) for t in rep]
    rng = np.random.default_rng([0, 2, 7])
    offline = perceive_rows(cols["step"], cols["x_m"], cols["y_m"], cols["lane"], cols["edge"],
                            cols["heading_rad"], cols["kind"] == 2, params, rng)
    starts = np.searchsorted(cols["step"], [1, 2, 3, 4])
    got_x = np.concatenate([o.x_m for o in live])
    got_target = np.concatenate([o.target + starts[i] for i, o in enumerate(live)])
    order = np.lexsort((offline.observer, offline.target))
    got_obs = np.concatenate([o.observer + starts[i] for i, o in enumerate(live)])
    order_live = np.lexsort((got_obs, got_target))
    assert np.array_equal(got_target[order_live], offline.target[order])
    assert np.array_equal(got_x[order_live], offline.x_m[order])


def test_a_later_batch_of_replicas_gets_new_ids_and_new_places() -> None:
    first = ReplicatedRun(_columns(), LON0, LAT0, replicas=2)
    later = ReplicatedRun(_columns(), LON0, LAT0, replicas=2, first_replica=2)
    a, b = first.step_truth(0), later.step_truth(0)
    assert set(a.vid.tolist()).isdisjoint(b.vid.tolist()) and b.vid[0] == "r2-a"
    places_a = {(round(x), round(y)) for x, y in zip(a.x_m, a.y_m, strict=True)}
    places_b = {(round(x), round(y)) for x, y in zip(b.x_m, b.y_m, strict=True)}
    assert places_a.isdisjoint(places_b)
