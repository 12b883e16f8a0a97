"""CAV perception on hand-built snapshots: range, same-lane occlusion, sharing, comm range, noise."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from loadtest.perception import (
    NOISE_LEVELS_M,
    PerceptionParams,
    fuse,
    observe_run,
    perceive,
    perceive_rows,
)


@dataclass
class Snap:
    """A one-step snapshot on an eastbound road: (x, lane, kind) per vehicle; lanes 3.5 m apart."""

    vehicles: list[tuple[float, int, int]]
    edges: list[str] | None = None
    x_m: np.ndarray = field(init=False)
    y_m: np.ndarray = field(init=False)
    lane: np.ndarray = field(init=False)
    edge: np.ndarray = field(init=False)
    heading_rad: np.ndarray = field(init=False)
    kind: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.x_m = np.array([v[0] for v in self.vehicles], dtype=float)
        self.lane = np.array([v[1] for v in self.vehicles])
        self.y_m = 3.5 * self.lane.astype(float)
        self.kind = np.array([v[2] for v in self.vehicles], dtype=np.int8)
        self.edge = np.array(self.edges or ["road"] * len(self.vehicles), dtype=object)
        self.heading_rad = np.zeros(len(self.vehicles))


CAV, HV = 2, 0
RNG = np.random.default_rng(0)


def seen_by(snap: Snap, observer: int, params: PerceptionParams | None = None) -> set[int]:
    obs = perceive(snap, params or PerceptionParams(), RNG)
    return set(obs.target[obs.observer == observer].tolist())


def test_sensor_range() -> None:
    snap = Snap([(0.0, 0, CAV), (59.0, 1, HV), (61.0, 2, HV), (-59.5, 1, HV)])
    assert seen_by(snap, 0) == {0, 1, 3}  # itself, and the two within 60 m
    assert seen_by(snap, 0, PerceptionParams(sensor_range_m=70.0)) == {0, 1, 2, 3}


def test_same_lane_occlusion_ahead_and_behind() -> None:
    snap = Snap([(0.0, 0, CAV), (20.0, 0, HV), (40.0, 0, HV), (-10.0, 0, HV), (-30.0, 0, HV), (40.0, 1, HV)])
    # along its lane the CAV sees only its leader (1) and follower (3); 2 and 4 are hidden behind them;
    # the adjacent lane is not occluded
    assert seen_by(snap, 0) == {0, 1, 3, 5}


def test_occlusion_needs_same_edge_and_lane() -> None:
    # same lane index but the blocker is on another edge: no occlusion
    snap = Snap([(0.0, 0, CAV), (20.0, 0, HV), (40.0, 0, HV)], edges=["a", "b", "a"])
    assert seen_by(snap, 0) == {0, 1, 2}
    # blocker in the other lane: no occlusion
    snap = Snap([(0.0, 0, CAV), (20.0, 1, HV), (40.0, 0, HV)])
    assert seen_by(snap, 0) == {0, 1, 2}
    # a vehicle beyond the target does not occlude it
    snap = Snap([(0.0, 0, CAV), (20.0, 0, HV), (40.0, 0, HV), (50.0, 1, HV)])
    assert seen_by(snap, 0) == {0, 1, 3}


def test_occlusion_on_a_diagonal_road() -> None:
    angle = np.radians(30.0)
    snap = Snap([(0.0, 0, CAV), (20.0, 0, HV), (40.0, 0, HV)])
    along = snap.x_m.copy()
    snap.x_m, snap.y_m = along * np.cos(angle), along * np.sin(angle)
    snap.heading_rad = np.full(3, angle)
    assert seen_by(snap, 0) == {0, 1}


def _sharing_scene() -> Snap:
    # CAV 0 is nearest to HV 2 (25 m) but HV 1 hides it; CAV 3 in the next lane (35 m away) sees it
    return Snap([(0.0, 0, CAV), (10.0, 0, HV), (25.0, 0, HV), (60.0, 1, CAV)])


def test_sharing_reveals_occluded_vehicle() -> None:
    snap = _sharing_scene()
    obs = perceive(snap, PerceptionParams(), RNG)
    assert obs.ego.tolist() == [0, 0, 0, 3]
    shared = fuse(obs, share=True)
    alone = fuse(obs, share=False)
    assert shared.seen.tolist() == [True, True, True, True]
    assert alone.seen.tolist() == [True, True, False, True]
    assert shared.x_m[2] == pytest.approx(25.0) and np.isnan(alone.x_m[2])
    # CAV 3 is 60 m from the ego: out of a 50 m communication range, its report is not used
    assert fuse(obs, share=True, comm_range_m=50.0).seen.tolist() == [True, True, False, True]


def test_no_cav_in_range_means_unseen() -> None:
    snap = Snap([(0.0, 0, CAV), (100.0, 0, HV), (130.0, 1, HV)])
    obs = perceive(snap, PerceptionParams(), RNG)
    assert obs.ego.tolist() == [0, -1, -1]
    assert fuse(obs, share=True).seen.tolist() == [True, False, False]


def test_fused_position_is_mean_of_reports() -> None:
    snap = Snap([(0.0, 0, CAV), (10.0, 1, HV), (20.0, 2, CAV)])
    obs = perceive(snap, PerceptionParams(noise_level=4), np.random.default_rng(1))
    reports = obs.target == 1
    assert reports.sum() == 2  # both CAVs see it
    fused = fuse(obs, share=True)
    assert fused.x_m[1] == pytest.approx(obs.x_m[reports].mean())
    assert fused.y_m[1] == pytest.approx(obs.y_m[reports].mean())
    ego_only = fuse(obs, share=False)  # ego: CAV 0 (10.6 m) is nearer than CAV 2 (11.2 m)
    ego_report = reports & (obs.observer == 0)
    assert ego_only.x_m[1] == pytest.approx(obs.x_m[ego_report][0])
    # CAV positions are exact whatever the noise
    assert fused.x_m[[0, 2]] == pytest.approx([0.0, 20.0]) and fused.y_m[[0, 2]] == pytest.approx([0.0, 7.0])


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_noise_statistics(level: int) -> None:
    # one CAV per HV, side by side 20 m apart per pair; pairs 1 km apart so only own CAV sees each HV
    n = 4000
    x = np.repeat(np.arange(n) * 1000.0, 2)
    lane = np.tile([0, 1], n)
    kind = np.tile([CAV, HV], n)
    obs = perceive_rows(np.zeros(2 * n), x, 3.5 * lane, lane, np.zeros(2 * n, int), np.zeros(2 * n),
                        kind == CAV, PerceptionParams(noise_level=level), np.random.default_rng(level))
    hv_reports = kind[obs.target] == HV
    assert hv_reports.sum() == n
    ex = obs.x_m[hv_reports] - x[obs.target[hv_reports]]
    ey = obs.y_m[hv_reports] - 3.5 * lane[obs.target[hv_reports]]
    mean, sd = NOISE_LEVELS_M[level]
    for err in (ex, ey):
        assert err.mean() == pytest.approx(mean, abs=0.02)
        assert err.std() == pytest.approx(sd, abs=0.02)
    if sd:  # independent per coordinate
        assert np.corrcoef(ex, ey)[0, 1] == pytest.approx(0.0, abs=0.06)
    cav_reports = ~hv_reports
    assert np.array_equal(obs.x_m[cav_reports], x[obs.target[cav_reports]])


def test_sharing_averages_noise_down() -> None:
    # each HV seen by 3 CAVs: sharing keeps the bias and divides the SD by ~sqrt(3)
    n = 3000
    x, lane, kind = [], [], []
    for k in range(n):
        base = k * 1000.0
        x += [base, base - 5.0, base + 5.0, base]
        lane += [1, 0, 0, 2]
        kind += [HV, CAV, CAV, CAV]
    x, lane, kind = np.array(x), np.array(lane), np.array(kind)
    obs = perceive_rows(np.zeros(x.size), x, 3.5 * lane, lane, np.zeros(x.size, int), np.zeros(x.size),
                        kind == CAV, PerceptionParams(noise_level=2), np.random.default_rng(5))
    hv = kind == HV
    shared, alone = fuse(obs, share=True), fuse(obs, share=False)
    assert shared.seen[hv].all() and alone.seen[hv].all()
    e_shared = shared.x_m[hv] - x[hv]
    e_alone = alone.x_m[hv] - x[hv]
    assert e_shared.mean() == pytest.approx(0.3, abs=0.03) and e_alone.mean() == pytest.approx(0.3, abs=0.03)
    assert e_shared.std() == pytest.approx(0.4 / np.sqrt(3), abs=0.02)
    assert e_alone.std() == pytest.approx(0.4, abs=0.03)


def test_pairs_never_cross_steps() -> None:
    # step 0 has a CAV, step 1 has an HV at the same place: nobody sees it
    zeros = np.zeros(2, int)
    obs = perceive_rows(np.array([0, 1]), np.array([0.0, 1.0]), np.zeros(2), zeros, zeros, np.zeros(2),
                        np.array([True, False]), PerceptionParams(), RNG)
    assert obs.target.tolist() == [0] and obs.ego.tolist() == [0, -1]


def test_bad_params() -> None:
    with pytest.raises(ValueError, match="noise_level"):
        PerceptionParams(noise_level=5)
    with pytest.raises(ValueError, match="sensor_range_m"):
        PerceptionParams(sensor_range_m=0)


@dataclass
class FakeRun:
    """The Run columns observe_run reads, for many steps of a moving platoon."""

    step: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    lane: np.ndarray
    edge_code: np.ndarray
    heading_rad: np.ndarray
    kind: np.ndarray

    @property
    def step_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        steps, starts = np.unique(self.step, return_index=True)
        return steps, np.append(starts, self.step.size)


def _platoon_run(n_steps: int = 7000) -> FakeRun:
    # per step: CAV, HV, HV in lane 0 (10 m apart, the last occluded) and an HV in lane 1
    per = np.array([0.0, 10.0, 20.0, 15.0])
    steps = np.repeat(np.arange(1, n_steps + 1), 4)
    x = np.tile(per, n_steps) + 3.0 * (steps - 1) * 0.1
    lane = np.tile([0, 0, 0, 1], n_steps)
    return FakeRun(step=steps.astype(np.int32), x_m=x, y_m=3.5 * lane, lane=lane.astype(np.int16),
                   edge_code=np.zeros(x.size, np.int32), heading_rad=np.zeros(x.size, np.float32),
                   kind=np.tile(np.array([CAV, HV, HV, HV], np.int8), n_steps))


def test_observe_run_is_aligned_and_reproducible() -> None:
    run = _platoon_run()
    a = observe_run(run, noise_level=1, share=True, seed=3)
    b = observe_run(run, noise_level=1, share=True, seed=3)
    c = observe_run(run, noise_level=1, share=True, seed=4)
    assert a.obs_x_m.shape == run.x_m.shape
    assert np.array_equal(a.obs_x_m, b.obs_x_m, equal_nan=True) and np.array_equal(a.seen, b.seen)
    assert not np.array_equal(a.obs_x_m, c.obs_x_m, equal_nan=True)
    assert a.seen.tolist()[:4] == [True, True, False, True] and a.seen.sum() == 3 * len(np.unique(run.step))
    assert np.array_equal(a.obs_x_m[run.kind == CAV], run.x_m[run.kind == CAV])
    err = (a.obs_x_m - run.x_m)[a.seen & (run.kind == HV)]
    assert err.mean() == pytest.approx(0.3, abs=0.01)
    exact = observe_run(run, noise_level=0, share=False, seed=0)
    assert np.array_equal(exact.obs_x_m[exact.seen], run.x_m[exact.seen])
