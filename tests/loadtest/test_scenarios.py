"""Scenario builders (PROTOCOL §1): geometry, signal plan, demand, and the user's own networks."""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib

from loadtest.scenarios import (
    LANE_WIDTH_M,
    builtin_world,
    custom_world,
    make_demand,
    resolve_world,
)
from services.cli import CliError

# a route file needs a vehicle, flow or trip (an empty one is refused up front); its edges are checked
# only by SUMO, when a simulation starts
ONE_TRIP = '<routes><trip id="t" depart="0" from="hw" to="hw"/></routes>'


def _args(**kw) -> argparse.Namespace:
    base = {"scenario": None, "net": None, "routes": None}
    return argparse.Namespace(**{**base, **kw})


def test_highway_geometry() -> None:
    net = sumolib.net.readNet(str(builtin_world("highway").net_file))
    edges = net.getEdges()
    assert [e.getID() for e in edges] == ["hw"]  # one road, one direction
    hw = edges[0]
    assert hw.getLaneNumber() == 5
    assert hw.getLength() == pytest.approx(1000.0, abs=0.5)
    assert hw.getFromNode().getCoord() == pytest.approx((0.0, 0.0))
    assert hw.getToNode().getCoord() == pytest.approx((1000.0, 0.0))
    ys = sorted(lane.getShape()[0][1] for lane in hw.getLanes())
    assert np.diff(ys) == pytest.approx([LANE_WIDTH_M] * 4)
    assert hw.getSpeed() >= 45.0  # every maxSpeed of Table 3 is the binding limit


def test_urban_geometry() -> None:
    net = sumolib.net.readNet(str(builtin_world("urban").net_file))
    main = [net.getEdge(f"main{k}") for k in range(3)]
    assert all(e.getLaneNumber() == 5 for e in main)
    xs = [main[0].getFromNode().getCoord()[0]] + [e.getToNode().getCoord()[0] for e in main]
    assert xs == pytest.approx([0.0, 300.0, 600.0, 1000.0])  # intersections at 300 m and 600 m
    for k, jx in ((1, 300.0), (2, 600.0)):
        junction = net.getNode(f"J{k}")
        assert junction.getType() == "traffic_light"
        assert junction.getCoord() == pytest.approx((jx, 0.0))
        for arm in ("n", "s"):
            inbound, outbound = net.getEdge(f"{arm}{k}in"), net.getEdge(f"{arm}{k}out")
            # 4-lane branch road: 2 lanes per direction
            assert inbound.getLaneNumber() == 2 and outbound.getLaneNumber() == 2
            assert inbound.getToNode().getID() == f"J{k}" and outbound.getFromNode().getID() == f"J{k}"


def test_urban_signal_plan() -> None:
    root = ET.parse(builtin_world("urban").net_file).getroot()
    logics = root.findall("tlLogic")
    assert sorted(lg.get("id") for lg in logics) == ["J1", "J2"]  # one program per signal, no leftovers
    from_main = {}
    for c in root.iter("connection"):
        if c.get("tl"):
            from_main[(c.get("tl"), int(c.get("linkIndex")))] = c.get("from").startswith("main")
    for logic in logics:
        phases = logic.findall("phase")
        durations = [float(p.get("duration")) for p in phases]
        assert sum(durations) == pytest.approx(120.0)
        tl = logic.get("id")
        main_idx = [i for (t, i), m in from_main.items() if t == tl and m]
        branch_idx = [i for (t, i), m in from_main.items() if t == tl and not m]
        assert main_idx and branch_idx
        main_green_s = sum(d for d, p in zip(durations, phases, strict=True)
                           if all(p.get("state")[i] in "Gg" for i in main_idx))
        branch_green_s = sum(d for d, p in zip(durations, phases, strict=True)
                             if all(p.get("state")[i] in "Gg" for i in branch_idx))
        assert main_green_s == pytest.approx(96.0)  # 80 % of the 120 s cycle
        assert branch_green_s == pytest.approx(18.0)
        # never green for main and branch at once
        for p in phases:
            state = p.get("state")
            assert not (any(state[i] in "Gg" for i in main_idx) and any(state[i] in "Gg" for i in branch_idx))


@pytest.mark.parametrize("scenario", ["highway", "urban"])
def test_demand_one_hour(scenario: str) -> None:
    world = builtin_world(scenario)
    demand, placed = make_demand(world, 60.0, seed=0, cav_share=0.3)
    n = len(demand.ids)
    assert n == pytest.approx(8000 if scenario == "highway" else 7000 + 4 * 200, abs=10)
    if scenario == "urban":
        main = sum(1 for _vid, stream, _lane in placed if stream.name.startswith("main"))
        assert main == pytest.approx(7000, abs=5)
        for arm in ("n1", "s1", "n2", "s2"):
            per_arm = sum(1 for _vid, stream, _lane in placed if stream.name.startswith(arm))
            assert per_arm == pytest.approx(200, abs=2)
    assert np.all(np.diff(demand.depart_s) >= 0) and demand.depart_s.max() < 3600
    assert (demand.kind == 2).sum() == round(0.3 * n)
    abnormal = demand.kind == 1
    assert abnormal.sum() == 1000
    assert not np.any(abnormal & (demand.kind == 2))
    assert demand.abnormal_fast[abnormal].sum() == 500  # both maxSpeed variants, half each
    assert not demand.abnormal_fast[~abnormal].any()
    frac = demand.switch_fraction[abnormal]
    assert frac.min() >= 0.1 and frac.max() <= 0.7 and frac.std() > 0.1


def test_demand_is_seeded() -> None:
    world = builtin_world("highway")
    a, _ = make_demand(world, 10.0, seed=3, cav_share=0.3)
    b, _ = make_demand(world, 10.0, seed=3, cav_share=0.3)
    c, _ = make_demand(world, 10.0, seed=4, cav_share=0.3)
    assert np.array_equal(a.kind, b.kind) and np.array_equal(a.depart_s, b.depart_s)
    assert not np.array_equal(a.kind, c.kind)
    assert (a.kind == 1).sum() == round(1000 * 10 / 60)


def test_bad_world_arguments(tmp_path: Path) -> None:
    with pytest.raises(CliError, match="--scenario"):
        resolve_world(_args(scenario="nowhere"))
    with pytest.raises(CliError, match="--scenario"):
        resolve_world(_args())
    with pytest.raises(CliError, match="--net"):
        resolve_world(_args(net=str(tmp_path / "missing.net.xml"), routes=str(tmp_path / "r.rou.xml")))
    with pytest.raises(CliError, match="--net"):
        resolve_world(_args(routes=str(tmp_path / "r.rou.xml")))
    net = builtin_world("highway").net_file
    with pytest.raises(CliError, match="--routes"):
        resolve_world(_args(net=str(net)))
    with pytest.raises(CliError, match="--routes"):
        resolve_world(_args(net=str(net), routes=str(tmp_path / "missing.rou.xml")))
    bad = tmp_path / "bad.net.xml"
    bad.write_text("not xml at all")
    (tmp_path / "r.rou.xml").write_text(ONE_TRIP)
    with pytest.raises(CliError, match="--net"):
        resolve_world(_args(net=str(bad), routes=str(tmp_path / "r.rou.xml")))


def test_custom_world_without_geo_reference(tmp_path: Path) -> None:
    routes = tmp_path / "r.rou.xml"
    routes.write_text(ONE_TRIP)
    world = resolve_world(_args(net=str(builtin_world("highway").net_file), routes=str(routes)))
    assert world.name == "custom" and not world.builtin and not world.geo_pending
    assert world.lane_width_m == pytest.approx(LANE_WIDTH_M)


def test_custom_world_geo_referenced_is_flagged(tmp_path: Path, geo_net_file: Path) -> None:
    routes = tmp_path / "r.rou.xml"
    routes.write_text(ONE_TRIP)
    world = custom_world(geo_net_file, routes)
    assert world.geo_pending  # origin and frame fitted from SUMO's projection at simulation start
