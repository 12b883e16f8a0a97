"""Model-input windows on hand-built trajectories: frame, heading, gap fill, neighbour slots, future."""

from __future__ import annotations

import numpy as np
import pytest

from services.windows import (
    FUTURE_SAMPLES,
    HIST_SAMPLES,
    N_MAX,
    build_region_inputs,
    estimate_heading,
    fill_gaps,
    future_points,
    neighbour_candidates,
    neighbour_radius_m,
    select_neighbours,
)

LANE_WIDTH_M = 3.2  # these tests' roads (SUMO's default lane width); the service passes its setting


def build(*args, lane_width_m: float = LANE_WIDTH_M, **kwargs):
    return build_region_inputs(*args, lane_width_m=lane_width_m, **kwargs)


T_HIST_S = (np.arange(HIST_SAMPLES) - (HIST_SAMPLES - 1)) * 0.1  # -3.0 ... 0.0 s


def straight_tracks(start_xy: list[tuple[float, float]], speed_mps: list[float], heading_rad: float = 0.0):
    """Constant-velocity 10 Hz histories [M, 31, 2] ending at t0 at `start_xy`, all moving along heading."""
    p0 = np.asarray(start_xy, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    u = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    return p0[:, None, :] + (v[:, None, None] * T_HIST_S[None, :, None]) * u[None, None, :]


def rotate(xy: np.ndarray, angle_rad: float, shift=(0.0, 0.0)) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    rot = np.array([[c, -s], [s, c]])
    return xy @ rot.T + np.asarray(shift)


def test_fill_gaps_interpolates_inside_and_holds_at_the_edges() -> None:
    xy = np.array([[[0.0, 0.0], [9.0, 9.0], [2.0, 4.0], [9.0, 9.0], [9.0, 9.0], [8.0, 10.0], [9.0, 9.0]]])
    valid = np.array([[False, False, True, False, False, True, False]])
    out = fill_gaps(xy, valid)
    expected = [[2, 4], [2, 4], [2, 4], [4, 6], [6, 8], [8, 10], [8, 10]]
    np.testing.assert_allclose(out[0], expected)


def test_fill_gaps_without_any_observation_gives_zeros() -> None:
    out = fill_gaps(np.ones((2, 5, 2)), np.array([[False] * 5, [True] * 5]))
    np.testing.assert_array_equal(out[0], 0.0)
    np.testing.assert_array_equal(out[1], 1.0)


def test_heading_from_history_on_straight_and_rotated_roads() -> None:
    for angle in (0.0, np.pi / 6, -2.0, np.pi):
        tracks = straight_tracks([(5.0, -3.0)], [12.0], heading_rad=angle)
        heading, from_history = estimate_heading(tracks, np.ones((1, HIST_SAMPLES), dtype=bool))
        assert from_history[0]
        assert np.angle(np.exp(1j * (heading[0] - angle))) == pytest.approx(0.0, abs=1e-9)


def test_heading_falls_back_when_the_target_barely_moves() -> None:
    tracks = straight_tracks([(0.0, 0.0), (0.0, 0.0)], [0.1, 0.0], heading_rad=1.0)  # 0.3 m in 3 s
    valid = np.ones((2, HIST_SAMPLES), dtype=bool)
    heading, from_history = estimate_heading(tracks, valid, fallback_heading_rad=np.array([0.7, -0.2]))
    np.testing.assert_allclose(heading, [0.7, -0.2])
    assert not from_history.any()
    heading, _ = estimate_heading(tracks, valid)
    np.testing.assert_array_equal(heading, 0.0)


def test_heading_is_robust_to_noise_on_a_stopped_car() -> None:
    rng = np.random.default_rng(0)
    tracks = rng.normal(0.6, 0.4, size=(2000, HIST_SAMPLES, 2))  # noise level 4 on a parked car
    _, from_history = estimate_heading(tracks, np.ones((2000, HIST_SAMPLES), dtype=bool), 0.0)
    assert from_history.mean() < 0.01


def test_straight_road_target_frame() -> None:
    # target at (100, 0) heading east at 20 m/s; a neighbour one lane to its left (north), 10 m ahead
    tracks = straight_tracks([(100.0, 0.0), (110.0, 3.2)], [20.0, 20.0])
    inp = build(tracks, np.ones((2, HIST_SAMPLES), dtype=bool), np.array([0]))
    assert inp.target_hist.shape == (1, 16, 2) and inp.target_hist.dtype == np.float32
    assert inp.nbr_hist.shape == (1, N_MAX, 16, 2) and inp.nbr_mask.shape == (1, N_MAX)
    np.testing.assert_allclose(inp.target_hist[0, -1], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(inp.target_hist[0, 0], [0.0, -60.0], atol=1e-4)
    np.testing.assert_allclose(inp.target_hist[0, :, 1], np.linspace(-60.0, 0.0, 16), atol=1e-4)
    np.testing.assert_allclose(inp.origin_xy[0], [100.0, 0.0])
    assert inp.heading_rad[0] == pytest.approx(0.0, abs=1e-9)
    assert inp.nbr_mask[0].tolist() == [1.0] + [0.0] * (N_MAX - 1)
    assert inp.nbr_index[0, 0] == 1 and (inp.nbr_index[0, 1:] == -1).all()
    # left of the direction of travel is negative x
    np.testing.assert_allclose(inp.nbr_hist[0, 0, -1], [-3.2, 10.0], atol=1e-5)
    np.testing.assert_allclose(inp.nbr_hist[0, 0, 0], [-3.2, -50.0], atol=1e-4)
    np.testing.assert_array_equal(inp.nbr_hist[0, 1:], 0.0)


def test_rotated_and_shifted_road_gives_the_same_inputs() -> None:
    rng = np.random.default_rng(1)
    starts = [(0.0, 0.0), (12.0, 0.0), (-20.0, -3.2), (5.0, 3.3), (25.0, 6.5), (-8.0, 0.0)]
    base = straight_tracks(starts, [20.0, 18.0, 22.0, 19.0, 21.0, 20.5])
    base = base + rng.normal(0, 0.05, base.shape)
    valid = np.ones(base.shape[:2], dtype=bool)
    ref = build(base, valid, np.array([0, 1]))
    angle, shift = 2.3, (1234.5, -987.0)
    rot = build(rotate(base, angle, shift), valid, np.array([0, 1]))
    np.testing.assert_allclose(rot.target_hist, ref.target_hist, atol=1e-4)
    np.testing.assert_allclose(rot.nbr_hist, ref.nbr_hist, atol=1e-4)
    np.testing.assert_array_equal(rot.nbr_mask, ref.nbr_mask)
    np.testing.assert_array_equal(rot.nbr_index, ref.nbr_index)
    assert np.angle(np.exp(1j * (rot.heading_rad - ref.heading_rad - angle))) == pytest.approx(0.0, abs=1e-3)


def test_neighbour_window_lanes_and_slot_order() -> None:
    # along / lateral (north is left = negative x) offsets of candidates around a target heading east
    offsets = {
        1: (10.0, 0.0),  # same lane ahead, 10 m
        2: (-5.0, 0.0),  # same lane behind, 5 m      -> nearest
        3: (29.5, -3.2),  # right lane, inside the y window
        4: (30.5, 0.0),  # just beyond +30 m: out
        5: (-31.0, 0.0),  # beyond -30 m: out
        6: (0.0, 3.2),  # left lane alongside       -> second nearest
        7: (3.0, 6.4),  # two lanes left: |x| > 1.5 lane widths: out
        8: (-10.0, 3.2),  # left lane behind, tie in distance with 1: ahead first
    }
    starts = [(0.0, 0.0)] + [(a, lat) for a, lat in offsets.values()]
    tracks = straight_tracks(starts, [20.0] * len(starts))
    inp = build(tracks, np.ones(tracks.shape[:2], dtype=bool), np.array([0]))
    # distances: 2:5, 6:3.2, 1:10, 8:10.5, 3:29.67
    assert inp.nbr_index[0].tolist() == [6, 2, 1, 8, 3, -1, -1, -1]
    assert inp.nbr_mask[0].tolist() == [1, 1, 1, 1, 1, 0, 0, 0]
    np.testing.assert_allclose(inp.nbr_hist[0, 4, -1], [3.2, 29.5], atol=1e-5)


def test_ties_in_distance_put_the_vehicle_ahead_first() -> None:
    tracks = straight_tracks([(0.0, 0.0), (-10.0, 0.0), (10.0, 0.0)], [15.0] * 3)
    inp = build(tracks, np.ones(tracks.shape[:2], dtype=bool), np.array([0]))
    assert inp.nbr_index[0, :2].tolist() == [2, 1]


def test_neighbour_cap_keeps_the_nearest_n_max() -> None:
    alongs = np.array([2.0, -4.0, 6.0, -8.0, 10.0, -12.0, 14.0, -16.0, 18.0, -20.0, 22.0])
    starts = [(0.0, 0.0)] + [(a, 0.0) for a in alongs]
    tracks = straight_tracks(starts, [25.0] * len(starts))
    inp = build(tracks, np.ones(tracks.shape[:2], dtype=bool), np.array([0]))
    assert inp.nbr_index[0].tolist() == list(range(1, N_MAX + 1))
    assert inp.nbr_mask.sum() == N_MAX


def test_neighbours_must_be_seen_at_t0_and_the_target_too() -> None:
    tracks = straight_tracks([(0.0, 0.0), (5.0, 0.0), (-5.0, 0.0)], [20.0] * 3)
    valid = np.ones(tracks.shape[:2], dtype=bool)
    valid[1, -1] = False  # vehicle 1 not seen now
    inp = build(tracks, valid, np.array([0]))
    assert inp.nbr_index[0].tolist() == [2] + [-1] * (N_MAX - 1)
    with pytest.raises(ValueError, match="target_rows"):
        build(tracks, valid, np.array([1]))


def test_gap_filled_history_of_a_constant_velocity_car_is_exact() -> None:
    tracks = straight_tracks([(0.0, 0.0), (8.0, -3.1)], [20.0, 17.0], heading_rad=0.4)
    full = build(tracks, np.ones(tracks.shape[:2], dtype=bool), np.array([0]))
    valid = np.ones(tracks.shape[:2], dtype=bool)
    valid[0, [3, 4, 5, 6, 7, 20, 25]] = False  # interior gaps of the target
    valid[1, 10:14] = False  # and of the neighbour
    holed = build(tracks, valid, np.array([0]))
    np.testing.assert_allclose(holed.target_hist, full.target_hist, atol=1e-4)
    np.testing.assert_allclose(holed.nbr_hist, full.nbr_hist, atol=1e-4)
    # a leading gap holds the first observed position
    valid = np.ones(tracks.shape[:2], dtype=bool)
    valid[0, :10] = False
    lead = build(tracks, valid, np.array([0]))
    first_seen = np.repeat(full.target_hist[0, 5:6], 5, axis=0)
    np.testing.assert_allclose(lead.target_hist[0, :5], first_seen, atol=1e-4)


def test_future_points_are_every_second_sample_in_the_frame() -> None:
    t = np.arange(1, FUTURE_SAMPLES + 1) * 0.1
    angle = 1.1
    fut_world = np.stack([3 + 20 * t * np.cos(angle), 4 + 20 * t * np.sin(angle)], axis=-1)[None]
    valid = np.ones((1, FUTURE_SAMPLES), dtype=bool)
    valid[0, 9] = False  # n+10 = point 5
    fut, ok = future_points(fut_world, valid, np.array([[3.0, 4.0]]), np.array([angle]))
    assert fut.shape == (1, 25, 2) and ok.shape == (1, 25)
    expected_y = 20 * 0.2 * np.arange(1, 26)
    np.testing.assert_allclose(fut[0, ok[0], 1], expected_y[ok[0]], atol=1e-4)
    np.testing.assert_allclose(fut[0, :, 0], 0.0, atol=1e-4)
    assert ok[0].tolist() == [i != 4 for i in range(25)]


def test_candidates_match_brute_force_with_groups_and_exclusion() -> None:
    rng = np.random.default_rng(7)
    m = 400
    all_xy = rng.uniform(-200, 200, size=(m, 2))
    group = rng.integers(0, 5, size=m)
    valid = rng.random(m) > 0.1
    rows = rng.choice(m, size=60, replace=False)
    radius = neighbour_radius_m(LANE_WIDTH_M)
    cand = neighbour_candidates(all_xy[rows], all_xy, valid, target_group=group[rows], all_group=group,
                                exclude=rows, radius_m=radius)
    for i, r in enumerate(rows):
        d = np.hypot(*(all_xy - all_xy[r]).T)
        expected = set(np.flatnonzero((d <= radius) & valid & (group == group[r]) & (np.arange(m) != r)))
        got = cand[i][cand[i] >= 0]
        assert len(set(got)) == len(got)
        assert set(got) == expected


def test_select_neighbours_handles_no_candidates() -> None:
    slot, mask = select_neighbours(np.zeros((3, 2)), np.zeros(3), np.zeros((3, 0, 2)), np.zeros((3, 0), bool),
                                   lane_width_m=LANE_WIDTH_M)
    assert slot.shape == (3, N_MAX) and (slot == -1).all() and not mask.any()
    tracks = straight_tracks([(0.0, 0.0)], [20.0])
    inp = build(tracks, np.ones((1, HIST_SAMPLES), dtype=bool), np.array([0]))
    assert inp.nbr_mask.sum() == 0 and (inp.nbr_index == -1).all()


def test_lateral_window_follows_the_lane_width_parameter() -> None:
    """|x| <= 1.5 lane widths with the caller's lane width: 5 m to the side is inside at 3.5 m lanes
    (5.25 m) and outside at 3.2 m lanes (4.8 m)."""
    origin, heading = np.zeros((1, 2)), np.zeros(1)  # heading east: 5 m north is 5 m to the left
    cand = np.array([[[4.0, 5.0], [0.0, -5.0]]])
    ok = np.ones((1, 2), dtype=bool)
    slot, mask = select_neighbours(origin, heading, cand, ok, lane_width_m=3.5)
    assert slot[0, :2].tolist() == [1, 0] and mask[0].sum() == 2  # nearest first: 5 m, then 6.4 m
    slot, mask = select_neighbours(origin, heading, cand, ok, lane_width_m=3.2)
    assert not mask.any() and (slot == -1).all()
    # and through build_region_inputs, which passes its lane width on
    tracks = straight_tracks([(0.0, 0.0), (0.0, 5.0)], [20.0, 20.0])
    valid = np.ones(tracks.shape[:2], dtype=bool)
    assert build(tracks, valid, np.array([0]), lane_width_m=3.5).nbr_index[0, 0] == 1
    assert build(tracks, valid, np.array([0]), lane_width_m=3.2).nbr_index[0, 0] == -1


def test_a_target_whose_group_has_no_vehicles_gets_no_candidates() -> None:
    """Groups 0 and 2 hold vehicles at the target's position; targets of groups -1, 1 and 3 (before,
    between and after them) must not borrow a neighbouring group's vehicles."""
    all_xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 2.0]])
    all_group = np.array([0, 0, 2, 2])
    target_xy = np.zeros((4, 2))
    cand = neighbour_candidates(target_xy, all_xy, target_group=np.array([0, -1, 1, 3]), all_group=all_group,
                                radius_m=neighbour_radius_m(LANE_WIDTH_M))
    assert sorted(cand[0][cand[0] >= 0].tolist()) == [0, 1]
    assert (cand[1:] == -1).all()
    # with only empty groups asked for, there is nothing at all
    cand = neighbour_candidates(target_xy[:2], all_xy, target_group=np.array([1, 5]), all_group=all_group,
                                radius_m=neighbour_radius_m(LANE_WIDTH_M))
    assert cand.shape == (2, 0)


def test_inputs_of_many_regions_in_one_pass_are_those_of_one_region_at_a_time() -> None:
    """`build_inputs_of_regions` (a worker's wave in one pass) gives each region exactly what
    `build_region_inputs` gives it alone: the regions' vehicles overlap in space (their frames are
    different tiles'), yet none becomes another region's neighbour; a region may have no targets."""
    from services.windows import HIST_SAMPLES, RegionTracks, build_inputs_of_regions

    rng = np.random.default_rng(7)
    regions = []
    for m, k in [(40, 15), (12, 0), (1, 1), (60, 30), (25, 9)]:
        x0, lane = rng.uniform(0.0, 300.0, m), rng.integers(0, 4, m)
        t_s = (np.arange(HIST_SAMPLES) - (HIST_SAMPLES - 1)) * 0.1
        speed = rng.uniform(0.0, 30.0, m)  # some standing: their heading falls back
        speed[: m // 5] = 0.0
        east = x0[:, None] + speed[:, None] * t_s
        xy = np.stack([east, np.repeat(lane[:, None] * 3.5, HIST_SAMPLES, 1)], -1)
        xy = xy + rng.normal(0.0, 0.05, xy.shape)
        valid = rng.random((m, HIST_SAMPLES)) > 0.2
        valid[:, -1] = True
        rows = rng.choice(m, size=k, replace=False)
        regions.append(RegionTracks(xy, valid, rows, rng.uniform(-np.pi, np.pi, k)))
    together = build_inputs_of_regions(regions, lane_width_m=3.5)
    assert len(together) == len(regions)
    for region, joint in zip(regions, together, strict=True):
        alone = build(region.tracks_xy, region.tracks_valid, region.target_rows,
                      fallback_heading_rad=region.fallback_heading_rad, lane_width_m=3.5)
        for name in ("target_hist", "nbr_hist", "nbr_mask", "origin_xy", "heading_rad",
                     "heading_from_history", "nbr_index"):
            np.testing.assert_array_equal(getattr(joint, name), getattr(alone, name), err_msg=name)
    assert together[3].nbr_mask.sum() > 0 and together[1].target_hist.shape == (0, 16, 2)
    with pytest.raises(ValueError, match="every region or for none"):
        build_inputs_of_regions([regions[0], RegionTracks(regions[3].tracks_xy, regions[3].tracks_valid,
                                                          regions[3].target_rows)], lane_width_m=3.5)


def test_plausible_samples_drop_spikes_and_restart_a_track_after_a_jump() -> None:
    from services.windows import plausible_samples

    t_s = np.arange(HIST_SAMPLES) / 10
    xy = np.zeros((6, HIST_SAMPLES, 2))
    xy[..., 0] = 25.0 * t_s
    seen = np.ones((6, HIST_SAMPLES), dtype=bool)
    seen[0, 5:8] = False               # 0: a gap, nothing fast
    xy[1, 10, 1] += 1000.0             # 1: one sample 1 km off, back at the next: dropped
    xy[2, 10:20, 1] += 1000.0          # 2: 1 s off then back: only the samples after the return
    xy[3, 25:, 1] += 1000.0            # 3: a jump that stays: the track restarts at it
    xy[4, -1, 1] += 1000.0             # 4: a jump at t0: t0 alone
    seen[5, 5:8] = False               # 5: 0.4 s unseen, going on at 25 m/s: nothing dropped
    got = plausible_samples(xy, seen)
    want = seen.copy()
    want[1, 10] = False
    want[2, :20] = False
    want[3, :25] = False
    want[4, :-1] = False
    np.testing.assert_array_equal(got, want)
    # GNSS jumps of a few metres pass any speed test at road speed (25 m/s moves 2.5 m per sample),
    # not the motion test: a 6 m lateral spike, a 6 m lateral jump that lasts, 10 m back for 1 s
    small = np.repeat(xy[:1], 3, axis=0)
    small[0, 10, 1] += 6.0
    small[1, 10:, 1] += 6.0
    small[2, 10:20, 0] -= 10.0
    got = plausible_samples(small, np.ones(small.shape[:2], dtype=bool))
    assert got[0].tolist() == [i != 10 for i in range(HIST_SAMPLES)]
    assert got[1].tolist() == [i >= 10 for i in range(HIST_SAMPLES)]
    assert got[2].tolist() == [i >= 20 for i in range(HIST_SAMPLES)]
    # a violent but real manoeuvre is no glitch: 35 m/s, braking at 8 m/s^2, a 3.5 m lane change in 1 s
    t_s = np.arange(HIST_SAMPLES) / 10
    hard = np.stack([35.0 * t_s - 4.0 * np.maximum(t_s - 1.0, 0) ** 2,
                     3.5 * np.sin(np.clip(t_s - 1.0, 0, 1) * np.pi / 2)], axis=-1)[None]
    assert plausible_samples(hard, np.ones((1, HIST_SAMPLES), dtype=bool)).all()
    # nor is the protocol's noise (level 4: mean 0.6 m, SD 0.4 m per coordinate) on 5,000 tracks
    rng = np.random.default_rng(5)
    noisy = np.repeat(xy[:1], 5000, axis=0) + rng.normal(0.6, 0.4, (5000, HIST_SAMPLES, 2))
    assert plausible_samples(noisy, np.ones((5000, HIST_SAMPLES), dtype=bool)).all()
    # the neighbours' tracks of real traffic go through unchanged, and the input is not modified
    assert plausible_samples(xy[[0, 5]], seen[[0, 5]]).tolist() == seen[[0, 5]].tolist()
    assert seen[1, 10]
