"""Simulation: the output contract, switched-parameter read-back, determinism, lane-change continuity,
user networks, bad input. Short runs (a minute or less of simulated time) keep this fast."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import libsumo
import numpy as np
import pyarrow.parquet as pq
import pytest

from loadtest.scenarios import builtin_world, custom_world
from loadtest.simulate import RunFormatError, Simulation, load_run, run, run_bench, simulate
from services.cli import CliError, main
from services.geo import local_m_to_lonlat

META_KEYS = {"scenario", "seed", "minutes", "step_s", "n_rows", "vtypes", "cavs", "abnormal", "origin_lon",
             "origin_lat", "lane_width_m"}


@pytest.fixture(scope="module")
def highway_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "hw"
    simulate(builtin_world("highway"), 1.5, seed=1, out=out, progress=False)
    return out


def _by_vehicle(r):
    """Rows ordered by (vehicle, step), with a mask of consecutive rows of the same vehicle."""
    o = np.lexsort((r.step, r.vid_code))
    same = r.vid_code[o][1:] == r.vid_code[o][:-1]
    return o, same


@pytest.mark.slow
def test_output_contract(highway_run: Path) -> None:
    table = pq.read_table(highway_run / "trajectories.parquet")
    types = {f.name: str(f.type) for f in table.schema}
    assert types == {
        "step": "int32", "vid": "dictionary<values=string, indices=int32, ordered=0>", "x_m": "double",
        "y_m": "double", "lon": "double", "lat": "double", "speed_mps": "float", "lane": "int16",
        "edge": "dictionary<values=string, indices=int32, ordered=0>", "heading_rad": "float", "kind": "int8",
        "switched": "bool",
    }
    meta = json.loads((highway_run / "meta.json").read_text())
    assert META_KEYS <= set(meta)
    r = load_run(highway_run)
    assert r.n_rows == meta["n_rows"] == table.num_rows
    assert meta["step_s"] == 0.1 and meta["scenario"] == "highway" and meta["seed"] == 1
    # sorted by (step, vid)
    key = list(zip(r.step.tolist(), r.vid.tolist(), strict=True))
    assert key == sorted(key) and len(set(key)) == len(key)
    assert r.step.min() >= 1 and r.step.max() == 900
    # each vehicle from entering to leaving, every step in between
    o, same = _by_vehicle(r)
    assert np.all(np.diff(r.step[o])[same] == 1)
    # lon/lat are the local frame through services.geo
    lon, lat = local_m_to_lonlat(r.x_m, r.y_m, meta["origin_lon"], meta["origin_lat"])
    assert np.allclose(lon, r.lon) and np.allclose(lat, r.lat)
    # on the highway everyone drives east on the 1000 m road, within the 5 lanes
    assert np.all(np.abs(r.heading_rad) < 0.3)
    assert r.x_m.min() >= 0 and r.x_m.max() <= 1000.5 and np.abs(r.y_m).max() <= 2.5 * meta["lane_width_m"]
    assert set(np.unique(r.lane)) <= set(range(5)) and set(np.unique(r.edge)) == {"hw"}
    # speed agrees with displacement
    step_move = np.hypot(np.diff(r.x_m[o]), np.diff(r.y_m[o]))[same]
    assert np.median(np.abs(step_move - 0.1 * r.speed_mps[o][1:][same])) < 0.05
    # kinds agree with meta; abnormal rows switch exactly at switch_step
    cavs = set(meta["cavs"])
    assert set(r.vid[r.kind == 2]) == cavs
    abnormal = {a["id"]: a["switch_step"] for a in meta["abnormal"]}
    assert abnormal and set(r.vid[r.kind == 1]) == set(abnormal) and not (cavs & set(abnormal))
    assert {a["variant"] for a in meta["abnormal"]} == {"fast", "slow"}
    switch_of_row = np.array([abnormal.get(v, 10**9) for v in r.vid])
    assert np.array_equal(r.switched, r.step >= switch_of_row)
    counts = meta["counts"]
    assert counts["cav"] == len(cavs) and counts["abnormal"] == len(abnormal)
    assert sum(counts.values()) == meta["n_vehicles"] == r.vehicle_ids.size


@pytest.mark.slow
def test_inserted_vehicles_match_demand(highway_run: Path) -> None:
    meta = json.loads((highway_run / "meta.json").read_text())
    # 8000 veh/h for 1.5 min = 200 vehicles, all inserted on time
    assert meta["n_vehicles"] == pytest.approx(200, abs=3)
    assert meta["counts"]["cav"] == pytest.approx(0.3 * meta["n_vehicles"], abs=1)
    assert meta["counts"]["abnormal"] == pytest.approx(1000 * 1.5 / 60, abs=3)


@pytest.mark.slow
def test_lane_changes_are_continuous(highway_run: Path) -> None:
    r = load_run(highway_run)
    o, same = _by_vehicle(r)
    lateral_step = np.abs(np.diff(r.y_m[o]))[same]
    lane_changed = (np.diff(r.lane[o]) != 0)[same]
    assert lane_changed.sum() >= 5  # there are lane changes ...
    assert lateral_step.max() < 1.0  # ... and none is a one-step jump to the next lane (3.5 m)
    assert np.percentile(lateral_step[lane_changed], 50) < 0.5


@pytest.mark.slow
def test_switched_vehicle_has_every_table3_parameter() -> None:
    world = builtin_world("urban")
    sim = Simulation(world, 1.0, seed=5)
    checked: dict[str, str] = {}
    v = libsumo.vehicle
    lc = ("lcCooperative", "lcSpeedGain", "lcSigma")
    for snap in sim.steps():
        present = set(v.getIDList())
        for vid, step in sim.switch_step.items():
            if vid in checked or vid not in present:
                continue
            variant = sim.abnormal_variant[vid]
            expected = world.vtypes()[f"abnormal_{variant}"]
            assert step == snap.step + 1
            assert v.getAccel(vid) == pytest.approx(7.0) == expected["accel"]
            assert v.getDecel(vid) == pytest.approx(8.0)
            assert v.getMinGap(vid) == pytest.approx(1.0)
            assert v.getImperfection(vid) == pytest.approx(0.8)
            assert v.getSpeedFactor(vid) == pytest.approx(1.2)
            assert v.getMaxSpeed(vid) == pytest.approx(25.0 if variant == "fast" else 7.0)
            assert [float(v.getParameter(vid, f"laneChangeModel.{p}")) for p in lc] == pytest.approx(
                [0.1, 5.0, 0.8])
            assert v.getTypeID(vid).startswith(f"abnormal_{variant}")
            checked[vid] = variant
        if len(set(checked.values())) == 2 and len(checked) >= 4:
            # a vehicle that never switched keeps the normal parameters
            normal = next(x for x in present if sim.kind_of_code[sim.code_of[x]] == 0)
            assert v.getAccel(normal) == pytest.approx(2.6) and v.getSpeedFactor(normal) == pytest.approx(1.0)
            assert v.getImperfection(normal) == pytest.approx(0.1)
            assert v.getMaxSpeed(normal) == pytest.approx(16.0)
            assert [float(v.getParameter(normal, f"laneChangeModel.{p}")) for p in lc] == pytest.approx(
                [1.0, 1.0, 0.1])
            break
    assert len(checked) >= 4 and set(checked.values()) == {"fast", "slow"}
    assert not any(sim.kind_of_code[sim.code_of[x]] == 2 for x in sim.switch_step)  # CAVs never abnormal


@pytest.mark.slow
def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    world = builtin_world("highway")
    for name, seed in (("a", 2), ("b", 2), ("c", 3)):
        simulate(world, 0.5, seed=seed, out=tmp_path / name, progress=False)
    ta, tb, tc = (pq.read_table(tmp_path / n / "trajectories.parquet") for n in "abc")
    assert ta.equals(tb)
    ma, mb = (json.loads((tmp_path / n / "meta.json").read_text()) for n in "ab")
    assert ma == mb
    assert not ta.equals(tc)


@pytest.mark.slow
def test_urban_run_has_signals_and_branches(tmp_path: Path) -> None:
    simulate(builtin_world("urban"), 2.5, seed=0, out=tmp_path / "u", progress=False)
    r = load_run(tmp_path / "u")
    edges = set(np.unique(r.edge))
    assert {"main0", "main1", "main2", "n1in", "s1in", "n2in", "s2in"} <= edges
    assert any(e.endswith("out") for e in edges)
    # vehicles queue at the red light (branch green starts at 99 s) just before J1
    stopped = (r.edge == "n1in") & (r.speed_mps < 0.1)
    assert stopped.any()
    heading_branch = r.heading_rad[r.edge == "n1in"]
    assert np.all(heading_branch < 0)  # southbound from the north arm
    assert np.percentile(np.abs(heading_branch + np.pi / 2), 99) < 0.1


@pytest.mark.slow
def test_user_network_geo_referenced(tmp_path: Path, geo_net_file: Path) -> None:
    net = geo_net_file
    routes = tmp_path / "g.rou.xml"
    routes.write_text('<routes><flow id="f" begin="0" end="60" vehsPerHour="1800" from="ab" to="ab" '
                      'departLane="random"/></routes>')
    meta = simulate(custom_world(net, routes), 1.0, seed=0, out=tmp_path / "out", progress=False)
    r = load_run(tmp_path / "out")
    assert meta["scenario"] == "custom" and r.n_rows > 0
    assert meta["origin_lon"] == pytest.approx(11.02, abs=0.005)
    assert meta["origin_lat"] == pytest.approx(48.10, abs=0.001)
    # positions lie on the true road: lon in [11.00, 11.04] at lat 48.10, heading east
    assert r.lon.min() > 10.999 and r.lon.max() < 11.041
    assert np.abs(r.lat - 48.10).max() < 1e-4
    assert np.all(np.abs(r.heading_rad) < 0.1)
    assert meta["counts"]["cav"] > 0


def _ns(**kw) -> argparse.Namespace:
    base = {"scenario": "highway", "net": None, "routes": None, "minutes": 1.0, "seed": 0, "cav_share": 0.3}
    return argparse.Namespace(**{**base, **kw})


def test_bad_input_is_one_line_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(CliError, match="--minutes"):
        run(_ns(minutes=-1.0, out=str(tmp_path / "x")))
    with pytest.raises(CliError, match="--cav-share"):
        run(_ns(cav_share=1.5, out=str(tmp_path / "x"), minutes=0.01))
    with pytest.raises(CliError, match="--data"):
        load_run(tmp_path / "nothing")
    not_a_run = tmp_path / "precious"
    not_a_run.mkdir()
    (not_a_run / "keep.txt").write_text("mine")
    with pytest.raises(CliError, match="--out"):
        run(_ns(minutes=0.01, out=str(not_a_run)))
    assert (not_a_run / "keep.txt").read_text() == "mine"
    rc = main(["simulate", "--net", str(tmp_path / "missing.net.xml"), "--routes", "r.rou.xml",
               "--out", str(tmp_path / "y")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--net" in err and "\n" not in err
    with pytest.raises(SystemExit):
        main(["simulate", "--scenario", "nowhere", "--out", str(tmp_path / "z")])
    assert "--scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate", "--scenario", "highway", "--minutes", "-5", "--out", str(tmp_path / "z")])
    assert "--minutes" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_prints_and_writes_figures(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bench.json"
    args = argparse.Namespace(scenario="highway", net=None, routes=None, minutes=0.3, seed=0, json=str(out))
    run_bench(args)
    figures = json.loads(out.read_text())
    assert figures["steps"] == 180 and figures["vehicle_steps"] > 0 and figures["steps_per_s"] > 0
    assert "vehicle_steps_per_s" in capsys.readouterr().out


@pytest.mark.slow
def test_live_snapshots_feed_perception() -> None:
    from loadtest.perception import PerceptionParams, fuse, perceive

    sim = Simulation(builtin_world("highway"), 0.5, seed=0)
    rng = np.random.default_rng(0)
    n_seen = 0
    for snap in sim.steps():
        if snap.step % 50 or not len(snap):
            continue
        assert snap.vid.tolist() == [sim.vehicle_ids[c] for c in snap.vcode]
        assert set(snap.edge.tolist()) == {"hw"}
        obs = perceive(snap, PerceptionParams(noise_level=1), rng)
        fused = fuse(obs, share=True)
        cav = snap.is_cav
        assert fused.seen[cav].all() and np.array_equal(fused.x_m[cav], snap.x_m[cav])
        assert np.all(snap.kind[obs.observer] == 2)
        n_seen += int(fused.seen[~cav].sum())
    assert n_seen > 0


@pytest.mark.slow
def test_a_run_is_labelled_relative_to_the_repository(highway_run: Path) -> None:
    from dataclasses import replace

    from services.paths import REPO_ROOT

    run = load_run(highway_run)
    assert run.label == str(highway_run)  # outside the repository: as given
    inside = replace(run, path=REPO_ROOT / ".cache" / "runs" / "highway-seed0")
    assert inside.label == ".cache/runs/highway-seed0"  # no machine's absolute path in artifacts


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "tiny"
    simulate(builtin_world("highway"), 0.01, seed=0, out=out, progress=False)  # 1 vehicle, 5 rows
    return out


def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("meta.json", "trajectories.parquet"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


@pytest.mark.slow
def test_corrupt_run_folders_are_a_run_format_error(tiny_run: Path, tmp_path: Path) -> None:
    table = pq.read_table(tiny_run / "trajectories.parquet")
    meta = json.loads((tiny_run / "meta.json").read_text())
    truncated = _copy_run(tiny_run, tmp_path / "truncated")
    data = (truncated / "trajectories.parquet").read_bytes()
    (truncated / "trajectories.parquet").write_bytes(data[: len(data) // 2])
    broken = _copy_run(tiny_run, tmp_path / "broken")
    (broken / "meta.json").write_text('{"scenario": ')
    empty = _copy_run(tiny_run, tmp_path / "empty")
    (empty / "meta.json").write_text("{}")
    no_lane = _copy_run(tiny_run, tmp_path / "no_lane")
    pq.write_table(table.drop(["lane"]), no_lane / "trajectories.parquet")
    other_rows = _copy_run(tiny_run, tmp_path / "other_rows")
    (other_rows / "meta.json").write_text(json.dumps({**meta, "n_rows": meta["n_rows"] + 1}))
    unsorted = _copy_run(tiny_run, tmp_path / "unsorted")
    pq.write_table(table.take(list(range(table.num_rows))[::-1]), unsorted / "trajectories.parquet")
    for folder, what in [(truncated, "trajectories.parquet is not readable"),
                         (broken, "meta.json is not readable JSON"), (empty, "meta.json lacks scenario"),
                         (no_lane, "lacks column.*lane"), (other_rows, "n_rows"), (unsorted, "not sorted")]:
        with pytest.raises(RunFormatError, match=what) as err:
            load_run(folder)
        assert str(folder) in str(err.value)
    assert load_run(tiny_run).n_rows == meta["n_rows"]


def test_out_with_other_files_is_refused_and_kept(tmp_path: Path) -> None:
    world = builtin_world("highway")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "meta.json").write_text('{"not": "a simulate meta"}')
    (mine / "notes.txt").write_text("mine")
    only_meta = tmp_path / "only_meta"
    only_meta.mkdir()
    (only_meta / "meta.json").write_text('{"not": "a simulate meta"}')
    for folder in (mine, only_meta):
        with pytest.raises(CliError, match=f"--out: {folder} is not an `hvwatch simulate` folder"):
            simulate(world, 0.01, 0, folder, progress=False)
    assert (mine / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "only_meta"]  # no temporary left


@pytest.mark.slow
def test_an_earlier_run_is_replaced_but_not_a_folder_with_a_fake_meta(tiny_run: Path, tmp_path: Path) -> None:
    world = builtin_world("highway")
    again = _copy_run(tiny_run, tmp_path / "again")
    simulate(world, 0.01, 1, again, progress=False)
    assert json.loads((again / "meta.json").read_text())["seed"] == 1
    fake = _copy_run(tiny_run, tmp_path / "fake")
    (fake / "meta.json").write_text('{"not": "a simulate meta"}')
    with pytest.raises(CliError, match="--out:.*meta.json lacks"):
        simulate(world, 0.01, 1, fake, progress=False)
    assert (fake / "meta.json").read_text() == '{"not": "a simulate meta"}'


@pytest.mark.slow
def test_runs_without_vehicles_and_bad_routes_name_the_field(tmp_path: Path, geo_net_file: Path,
                                                             capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(CliError, match="--minutes: no vehicle entered the network"):
        simulate(builtin_world("highway"), 1e-9, 0, tmp_path / "x", progress=False)
    late = tmp_path / "late.rou.xml"  # its one vehicle departs after the run's end
    late.write_text('<routes><vehicle id="v" depart="500"><route edges="ab"/></vehicle></routes>')
    with pytest.raises(CliError, match="--routes: no vehicle entered the network"):
        simulate(custom_world(geo_net_file, late), 0.1, 0, tmp_path / "x", progress=False)
    not_xml = tmp_path / "not.rou.xml"
    not_xml.write_text("hello\n")
    unknown_edge = tmp_path / "edge.rou.xml"
    unknown_edge.write_text('<routes><route id="r" edges="nosuchedge"/><vehicle id="v" route="r" depart="0"/>'
                            "</routes>")
    for routes, what in [(not_xml, "invalid document structure"), (unknown_edge, "nosuchedge")]:
        rc = main(["simulate", "--net", str(geo_net_file), "--routes", str(routes), "--minutes", "0.1",
                   "--out", str(tmp_path / "x")])
        err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
        assert rc == 2 and err.startswith(f"hvwatch simulate: error: --routes: SUMO cannot load {routes}")
        assert what in err
    assert not (tmp_path / "x").exists()
    # libsumo was closed after each failure: a good run still works in this process
    good = tmp_path / "good.rou.xml"
    good.write_text('<routes><flow id="f" begin="0" end="60" vehsPerHour="1800" from="ab" to="ab"/></routes>')
    meta = simulate(custom_world(geo_net_file, good), 0.1, 0, tmp_path / "x", progress=False)
    assert meta["n_vehicles"] > 0


def _hand_made_run(folder: Path, meta: dict | None = None, **columns: list) -> Path:
    """A two-vehicle, three-step run written directly (no SUMO), `columns` replacing its own."""
    import pyarrow as pa

    folder.mkdir()
    cols = {"step": pa.array([1, 1, 2, 2, 3, 3], pa.int32()), "vid": ["a", "b"] * 3,
            "x_m": [0.0, 5.0, 1.0, 6.0, 2.0, 7.0], "y_m": [0.0] * 6, "lon": [0.0] * 6, "lat": [0.0] * 6,
            "speed_mps": [10.0] * 6, "lane": [0] * 6, "edge": ["e"] * 6, "heading_rad": [0.0] * 6,
            "kind": [0] * 6, "switched": [False] * 6}
    pq.write_table(pa.table({**cols, **columns}), folder / "trajectories.parquet")
    doc = {"scenario": "mine", "seed": 0, "minutes": 0.005, "step_s": 0.1, "n_rows": 6, "origin_lon": 0.0,
           "origin_lat": 0.0, "lane_width_m": 3.5, "cavs": [], "abnormal": [], **(meta or {})}
    (folder / "meta.json").write_text(json.dumps(doc))
    return folder


@pytest.mark.parametrize(
    ("meta", "columns", "what"),
    [
        # found by an audit: each loaded, then an array of billions of rows (a MemoryError or the
        # OOM killer) or windows computed with a zero lane width
        ({}, {"x_m": [0.0, float("nan"), 1.0, 6.0, 2.0, 7.0]}, "column x_m has a value that is not a finite"),
        ({}, {"lat": [0.0, float("inf"), 0.0, 0.0, 0.0, 0.0]}, "column lat has a value that is not a finite"),
        ({}, {"step": [1, 1, 2, 2, 3, 2_000_000_000]}, r"steps 1\.\.2000000000 are outside 0\.\.3"),
        ({}, {"step": [-10**9, 1, 2, 2, 3, 3]}, "are outside 0..3"),
        ({"lane_width_m": 0}, {}, "lane_width_m must be a positive number"),
        ({"step_s": float("nan")}, {}, "step_s must be a positive number"),
        ({"n_rows": -1}, {}, "n_rows must be >= 0"),
        ({"origin_lat": 1e9}, {}, "is no longitude, latitude"),
    ],
)
def test_a_run_with_impossible_numbers_is_a_run_format_error(tmp_path: Path, meta: dict, columns: dict,
                                                            what: str) -> None:
    assert load_run(_hand_made_run(tmp_path / "good")).n_rows == 6
    bad = _hand_made_run(tmp_path / "bad", meta, **columns)
    with pytest.raises(RunFormatError, match=what) as err:
        load_run(bad)
    assert str(err.value).startswith(f"{bad}: ")
