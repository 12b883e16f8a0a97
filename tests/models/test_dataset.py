"""Dataset windows from hand-built 10 Hz rows, and the vehicle split."""

from __future__ import annotations

import numpy as np
import pytest

from models.dataset import Tracks, Windows, build_windows, split_vehicles, window_starts


def rows_of(vehicles: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows (step, vehicle, xy, seen) of constant-velocity vehicles moving east, shuffled."""
    step, veh, xy, seen = [], [], [], []
    for i, v in enumerate(vehicles):
        s = np.arange(v["first"], v["last"] + 1)
        step.append(s)
        veh.append(np.full(len(s), i))
        xy.append(np.stack([v["x0"] + v["speed"] * 0.1 * s, np.full(len(s), v["y"])], axis=-1))
        ok = np.ones(len(s), dtype=bool)
        for unseen in v.get("unseen", []):
            ok[s == unseen] = False
        seen.append(ok)
    order = np.random.default_rng(0).permutation(sum(len(s) for s in step))
    return (
        np.concatenate(step)[order],
        np.concatenate(veh)[order],
        np.concatenate(xy)[order],
        np.concatenate(seen)[order],
    )


VEHICLES = [
    {"first": 0, "last": 199, "x0": 10.0, "speed": 20.0, "y": 0.0, "kind": 0},  # A, a normal HV
    {"first": 0, "last": 199, "x0": 20.0, "speed": 20.0, "y": 3.2, "kind": 2},  # B, a CAV to A's left
    {"first": 40, "last": 239, "x0": -200.0, "speed": 25.0, "y": -3.2, "kind": 1},  # C, abnormal
    {"first": 0, "last": 199, "x0": 500.0, "speed": 20.0, "y": 0.0, "kind": 0, "unseen": [60, 120]},  # D
]


def make(stride: int = 10, need_future: bool = True) -> Windows:
    step, veh, xy, seen = rows_of(VEHICLES)
    tracks = Tracks.from_rows(step, veh, xy, seen, len(VEHICLES))
    kind = np.array([v["kind"] for v in VEHICLES])
    switch = np.array([-1, -1, 150, -1])
    return build_windows(
        tracks,
        np.array(["A", "B", "C", "D"]),
        kind,
        switch,
        np.flatnonzero(kind != 2),
        stride=stride,
        need_future=need_future,
        lane_width_m=3.2,
    )


def test_tracks_from_shuffled_rows() -> None:
    step, veh, xy, seen = rows_of(VEHICLES)
    tracks = Tracks.from_rows(step, veh, xy, seen, len(VEHICLES) + 1)  # one vehicle without rows
    assert tracks.start.tolist() == [0, 0, 40, 0, -1] and tracks.length.tolist() == [200, 200, 200, 200, 0]
    got, ok = tracks.gather(np.array([2]), np.array([40]), np.arange(-1, 2))
    assert ok.tolist() == [[False, True, True]]
    np.testing.assert_allclose(got[0, 1:], [[-100.0, -3.2], [-97.5, -3.2]])
    assert tracks.step_of(np.array([0, 199, 200, 799])).tolist() == [0, 199, 0, 199]


def test_window_grid_history_and_future_requirements() -> None:
    step, veh, xy, seen = rows_of(VEHICLES)
    tracks = Tracks.from_rows(step, veh, xy, seen, len(VEHICLES))
    vehicle, t0 = window_starts(tracks, np.array([0, 2, 3]), 10, need_future=True)
    assert sorted(t0[vehicle == 0].tolist()) == list(range(30, 150, 10))
    assert sorted(t0[vehicle == 2].tolist()) == list(range(70, 190, 10))
    # D is unseen at 60 (a t0) and at 120 (the start of t0 = 150's history, but 150 needs a future past 199)
    assert 60 not in t0[vehicle == 3] and 90 not in t0[vehicle == 3] and 50 in t0[vehicle == 3]
    assert (np.diff(t0) >= 0).all()
    vehicle, t0 = window_starts(tracks, np.array([0]), 1, need_future=False)
    assert t0.tolist() == list(range(30, 200))


def test_window_contents_on_constant_velocity_traffic() -> None:
    w = make()
    a = np.flatnonzero(w.vid == "A")
    assert len(a) == 12
    np.testing.assert_allclose(w.target_hist[a, :, 1], np.tile(np.linspace(-60, 0, 16), (12, 1)), atol=1e-4)
    np.testing.assert_allclose(w.target_hist[a, :, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(w.future[a, :, 1], np.tile(4.0 * np.arange(1, 26), (12, 1)), atol=1e-4)
    assert w.future_valid[a].all()
    np.testing.assert_allclose(w.heading_rad[a], 0.0, atol=1e-9)
    # B (the CAV, 10 m ahead one lane left) fills slot 0 of every A window; nothing else is near
    np.testing.assert_allclose(w.nbr_mask[a], np.tile([1, 0, 0, 0, 0, 0, 0, 0], (12, 1)))
    np.testing.assert_allclose(w.nbr_hist[a, 0, -1], np.tile([-3.2, 10.0], (12, 1)), atol=1e-4)
    np.testing.assert_allclose(w.origin_xy[a, 0], 10 + 2.0 * w.t0_step[a])
    assert (w.vid != "B").all(), "CAVs are never targets"


def test_labels_kind_switch_and_select() -> None:
    w = make()
    c = w.vid == "C"
    assert (w.kind[c] == 1).all() and (w.kind[~c] == 0).all()
    assert (w.switch_step[c] == 150).all() and (w.switch_step[~c] == -1).all()
    np.testing.assert_array_equal(w.switched[c], w.t0_step[c] >= 150)
    normal = w.select(w.kind == 0)
    assert len(normal) == int((w.kind == 0).sum()) and set(normal.vid) == {"A", "D"}
    assert set(w.of_vehicles(np.array(["D"])).vid) == {"D"}


def test_future_mask_and_detection_windows_without_future() -> None:
    w = make(stride=1, need_future=False)
    d = np.flatnonzero((w.vid == "D") & (w.t0_step == 100))
    # D unseen at step 120 = future point 10 of the window at t0 = 100
    assert w.future_valid[d[0]].tolist() == [i != 9 for i in range(25)]
    a_last = np.flatnonzero((w.vid == "A") & (w.t0_step == 199))
    assert not w.future_valid[a_last].any()


def test_save_and_load_roundtrip(tmp_path) -> None:
    w = make()
    w.save(tmp_path / "w.npz")
    back = Windows.load(tmp_path / "w.npz")
    for name in ("target_hist", "nbr_hist", "future_valid", "t0_step", "switch_step"):
        np.testing.assert_array_equal(getattr(back, name), getattr(w, name))
    assert back.vid.tolist() == w.vid.tolist()


def test_split_is_deterministic_disjoint_and_sized() -> None:
    ids = np.array([f"veh{i}" for i in range(1000)])
    kind = (np.arange(1000) % 10 == 0).astype(int)  # 100 abnormal
    s = split_vehicles(ids, seed=0, strata=kind)
    again = split_vehicles(ids[::-1], seed=0, strata=kind[::-1])
    for name in ("train", "val", "test"):
        np.testing.assert_array_equal(getattr(s, name), getattr(again, name))
    assert not set(s.train) & set(s.test) and not set(s.train) & set(s.val) and not set(s.val) & set(s.test)
    assert len(s.train) + len(s.val) + len(s.test) == 1000
    assert len(s.test) == 300 and len(s.val) == 70 and len(s.train) == 630
    abnormal = set(ids[kind == 1])
    assert len(abnormal & set(s.test)) == 30 and len(abnormal & set(s.val)) == 7
    other = split_vehicles(ids, seed=1, strata=kind)
    assert set(other.test) != set(s.test)
    assert s.of(np.array(["veh0", "nobody"])).tolist()[1] == ""


def test_split_rejects_duplicates() -> None:
    with pytest.raises(ValueError, match="unique"):
        split_vehicles(["a", "a"])


@pytest.mark.slow
def test_windows_of_a_short_simulation_with_and_without_sharing(tmp_path) -> None:
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import load_run, simulate
    from models.dataset import load_windows, run_split

    simulate(builtin_world("highway"), 1.5, 5, tmp_path / "run", progress=False)
    run = load_run(tmp_path / "run")
    cache = tmp_path / "cache"
    shared = load_windows(run, noise_level=0, share=True, cache_dir=cache, progress=False)
    ego = load_windows(run, noise_level=0, share=False, cache_dir=cache, progress=False)
    assert len(shared) > 100 and 0.5 * len(shared) < len(ego) <= len(shared)
    assert len(list(cache.glob("*.npz"))) == 2
    again = load_windows(run, noise_level=0, share=True, cache_dir=cache, progress=False)
    np.testing.assert_array_equal(again.nbr_hist, shared.nbr_hist)
    # CAVs are never targets; at noise 0 both views agree on where the target is and on its future
    kind_of = dict(zip(np.asarray(run.vehicle_ids).astype(str), np.zeros(len(run.vehicle_ids)), strict=True))
    for code, k in zip(run.vid_code, run.kind, strict=True):
        kind_of[str(run.vehicle_ids[code])] = k
    assert all(kind_of[v] != 2 for v in set(shared.vid))
    key_s = {(v, t): i for i, (v, t) in enumerate(zip(shared.vid, shared.t0_step, strict=True))}
    both = [
        (key_s[(v, t)], j)
        for j, (v, t) in enumerate(zip(ego.vid, ego.t0_step, strict=True))
        if (v, t) in key_s
    ]
    assert len(both) == len(ego)
    i, j = np.array(both).T
    np.testing.assert_allclose(ego.origin_xy[j], shared.origin_xy[i], atol=1e-9)
    np.testing.assert_allclose(ego.future[j], shared.future[i], atol=1e-4)
    # the ego sees a subset of what the fleet sees: never more neighbours, and sometimes fewer
    assert (ego.nbr_mask[j].sum(1) <= shared.nbr_mask[i].sum(1)).all()
    assert (ego.nbr_mask[j].sum(1) < shared.nbr_mask[i].sum(1)).any()
    assert (shared.target_hist[:, -1] == 0).all() and np.abs(shared.target_hist[:, 0, 1]).mean() > 10
    split = run_split(run)
    assert not set(split.test) & set(split.train)


def test_no_window_is_empty_not_an_index_error() -> None:
    # one vehicle seen for 1 s only: no 3 s history, so no window (build_windows used to fail on this)
    step, veh, xy, seen = rows_of([{"first": 0, "last": 9, "x0": 0.0, "speed": 20.0, "y": 0.0}])
    tracks = Tracks.from_rows(step, veh, xy, seen, 1)
    w = build_windows(tracks, np.array(["A"]), np.zeros(1), np.full(1, -1), np.arange(1), stride=1,
                      need_future=False, lane_width_m=3.2)
    assert len(w) == 0 and w.target_hist.shape == (0, 16, 2)


def test_tracks_accept_negative_steps_and_reject_bad_vehicle_codes() -> None:
    tracks = Tracks.from_rows(np.array([-3, -2]), np.array([0, 0]), np.zeros((2, 2)), np.ones(2, bool), 1)
    assert tracks.start.tolist() == [-3] and tracks.length.tolist() == [2]
    with pytest.raises(ValueError, match="vehicle codes"):
        Tracks.from_rows(np.array([1]), np.array([-1]), np.zeros((1, 2)), np.ones(1, bool), 1)


@pytest.mark.slow
def test_a_run_without_windows_says_so(tmp_path) -> None:
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate
    from models.dataset import NoWindowsError, load_windows, sample_inputs

    simulate(builtin_world("highway"), 0.01, 0, tmp_path / "run", progress=False)  # 1 vehicle, 0.6 s
    cache = tmp_path / "cache"
    with pytest.raises(NoWindowsError, match="no window.*3 s of observed history"):
        load_windows(tmp_path / "run", cache_dir=cache, progress=False)
    assert not cache.exists() or not list(cache.iterdir())  # nothing cached
    with pytest.raises(NoWindowsError, match=str(tmp_path / "run")):
        sample_inputs(tmp_path / "run", 8)  # what `export --data` and `bench-infer` read
