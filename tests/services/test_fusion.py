"""Fusion of one step's reports: the perception module's rule, and idempotent under replays."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from loadtest.perception import PerceptionParams, fuse, perceive
from services.fusion import fuse_step


def test_mean_of_reports_and_cav_flag() -> None:
    f = fuse_step(
        vehicle=[5, 5, 7, 3],
        observer=[1, 2, 1, 3],
        x_m=[1.0, 3.0, 10.0, 4.0],
        y_m=[0.0, 2.0, 1.0, 4.0],
        own=[0, 0, 0, 1],
    )
    np.testing.assert_array_equal(f.vehicle, [3, 5, 7])
    np.testing.assert_allclose(f.x_m, [4.0, 2.0, 10.0])
    np.testing.assert_allclose(f.y_m, [4.0, 1.0, 1.0])
    np.testing.assert_array_equal(f.is_cav, [True, False, False])
    np.testing.assert_array_equal(f.n_reports, [1, 2, 1])


def test_a_repeated_report_counts_once_with_its_latest_value() -> None:
    once = fuse_step([5, 5], [1, 2], [1.0, 3.0], [0.0, 0.0], [0, 0])
    twice = fuse_step([5, 5, 5], [1, 2, 1], [9.0, 3.0, 1.0], [0.0, 0.0, 0.0], [0, 0, 0])
    np.testing.assert_allclose(twice.x_m, once.x_m)
    assert twice.n_reports[0] == 2


def test_empty() -> None:
    assert fuse_step([], [], [], [], []).vehicle.size == 0


def test_same_as_perception_fuse_with_sharing() -> None:
    """The service fuses the reports the CAVs post exactly as `loadtest.perception.fuse` does."""
    rng = np.random.default_rng(4)
    n = 400
    snap = SimpleNamespace(
        x_m=rng.uniform(0, 1000, n),
        y_m=rng.choice([0.0, 3.2, 6.4, 9.6, 12.8], n),
        lane=rng.integers(0, 5, n),
        edge=np.zeros(n, dtype=int),
        heading_rad=np.zeros(n),
        is_cav=rng.random(n) < 0.3,
    )
    snap.lane = np.round(snap.y_m / 3.2).astype(int)
    for level in (0, 2, 4):
        obs = perceive(snap, PerceptionParams(noise_level=level), np.random.default_rng(level))
        offline = fuse(obs, share=True)
        # what the CAVs post: every report, plus each CAV's own fix
        cavs = np.flatnonzero(snap.is_cav)
        vehicle = np.concatenate([obs.target, cavs])
        observer = np.concatenate([obs.observer, cavs])
        x = np.concatenate([obs.x_m, snap.x_m[cavs]])
        y = np.concatenate([obs.y_m, snap.y_m[cavs]])
        own = np.concatenate([np.zeros(obs.target.size, bool), np.ones(cavs.size, bool)])
        live = fuse_step(vehicle, observer, x, y, own)
        assert set(live.vehicle.tolist()) == set(np.flatnonzero(offline.seen).tolist())
        np.testing.assert_allclose(live.x_m, offline.x_m[live.vehicle], atol=1e-9)
        np.testing.assert_allclose(live.y_m, offline.y_m[live.vehicle], atol=1e-9)


def test_tracks_of_equals_a_search_per_step() -> None:
    from services.fusion import FusedStep, empty_step, tracks_of

    rng = np.random.default_rng(3)
    steps = []
    for j in range(31):
        if j == 7:
            steps.append(empty_step())  # a step where nothing was seen
            continue
        v = np.sort(rng.choice(200, size=rng.integers(1, 60), replace=False)).astype(np.int64)
        steps.append(FusedStep(v, rng.normal(size=v.size), rng.normal(size=v.size), np.zeros(v.size, bool),
                               np.ones(v.size, np.int64)))
    vehicles = np.sort(rng.choice(250, size=40, replace=False)).astype(np.int64)  # some never seen
    xy, valid = tracks_of(vehicles, steps)
    for i, code in enumerate(vehicles):
        for j, f in enumerate(steps):
            hit = np.flatnonzero(f.vehicle == code)
            assert valid[i, j] == (hit.size == 1)
            want = (f.x_m[hit[0]], f.y_m[hit[0]]) if hit.size else (0.0, 0.0)
            assert tuple(xy[i, j]) == want
    assert tracks_of(vehicles[:0], steps)[0].shape == (0, 31, 2)
    assert not tracks_of(vehicles, [empty_step()] * 3)[1].any()


def test_the_mean_does_not_depend_on_how_a_worker_numbers_the_cavs() -> None:
    """Two workers number the CAVs each in its own order; a vehicle's fused position must be the
    same bits in both, or one on a tile border is owned by both regions or by neither."""
    rng = np.random.default_rng(7)
    n_vehicles, n_reports = 500, 4
    vehicle = np.repeat(np.arange(n_vehicles), n_reports)
    observer = np.tile(np.arange(n_reports), n_vehicles)
    lat = 45.0 + rng.uniform(-2e-6, 2e-6, vehicle.size)  # straddling a 0.05-degree border
    lon = -72.25 + rng.uniform(-2e-6, 2e-6, vehicle.size)
    own = np.zeros(vehicle.size, bool)
    first = fuse_step(vehicle, observer, lon, lat, own)
    renumbered = np.tile(rng.permutation(n_reports), n_vehicles)  # the other worker's codes
    second = fuse_step(vehicle, renumbered, lon, lat, own)
    np.testing.assert_array_equal(first.y_m, second.y_m)
    np.testing.assert_array_equal(first.x_m, second.x_m)
    np.testing.assert_allclose(first.y_m, lat.reshape(-1, n_reports).mean(axis=1), rtol=0, atol=1e-9)


def test_reports_that_disagree_are_outvoted_or_leave_the_vehicle_out() -> None:
    """A CAV whose clock is off or whose GNSS jumped puts a vehicle metres from where the others
    see it: the mean of the two would be a place nobody saw."""
    gate = (5.0, 5.0)
    f = fuse_step(
        vehicle=[1, 1, 1, 2, 2, 3, 3],
        observer=[1, 2, 3, 1, 2, 1, 2],
        x_m=[10.0, 10.4, 17.5, 50.0, 57.5, 80.0, 80.6],
        y_m=[0.0, 0.2, 0.0, 0.0, 0.0, 3.0, 3.3],
        own=[0, 0, 0, 0, 0, 0, 0],
        gate=gate,
    )
    # 1: the 7.5 m-off report outvoted by the two that agree; 2: two reports apart, no majority:
    # left out; 3: within the gate (sensor noise), averaged as ever
    np.testing.assert_array_equal(f.vehicle, [1, 3])
    np.testing.assert_allclose(f.x_m, [10.2, 80.3])
    np.testing.assert_array_equal(f.n_reports, [2, 2])
    assert fuse_step([2, 2], [1, 2], [50.0, 57.5], [0.0, 0.0], [0, 0], gate=gate).vehicle.size == 0
    # no gate: every report counts
    assert fuse_step([2, 2], [1, 2], [50.0, 57.5], [0.0, 0.0], [0, 0]).x_m.tolist() == [53.75]


def test_the_gate_never_drops_a_report_at_the_protocols_noise() -> None:
    rng = np.random.default_rng(11)
    n_vehicles, n_reports = 2000, 6
    vehicle = np.repeat(np.arange(n_vehicles), n_reports)
    observer = np.tile(np.arange(n_reports), n_vehicles)
    x = rng.normal(0.6, 0.4, vehicle.size)  # PROTOCOL noise level 4, per coordinate
    y = rng.normal(0.6, 0.4, vehicle.size)
    own = np.zeros(vehicle.size, bool)
    gated = fuse_step(vehicle, observer, x, y, own, gate=(5.0, 5.0))
    np.testing.assert_array_equal(gated.n_reports, np.full(n_vehicles, n_reports))


def test_a_cavs_own_fix_outvotes_what_others_sense_of_it() -> None:
    """A CAV seen by one other CAV 7.5 m off (its clock slow, say): the CAV's own GNSS fix stands,
    the other's report goes; two reports apart would otherwise leave the CAV out of the step."""
    f = fuse_step([4, 4], [4, 9], [100.0, 107.5], [0.0, 0.0], [1, 0], gate=(5.0, 5.0))
    np.testing.assert_array_equal(f.vehicle, [4])
    np.testing.assert_allclose(f.x_m, [100.0])
    assert f.is_cav[0] and f.n_reports[0] == 1
