"""The user's own SUMO networks and routes (`--net`, `--routes`) in simulate and loadtest, and the load
test's check of the service's limits (`GET /v1/status` `serving`) before it sends.

Found by a reviewer running hvwatch on their own networks: a geo-referenced net had every live message
refused (sensed objects placed around the default origin), `--rate max` against a default service had
every message refused as dated ahead (and exited 0), sidewalks pulled the lane width down, the user's
routes' vehicle types were misreported in meta.json, and a few bad inputs gave tracebacks or late errors.
"""

from __future__ import annotations

import json
import subprocess
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import orjson
import pytest

from api.schemas import ServiceStatus, Serving
from loadtest import client
from loadtest.client import (
    LoadConfig,
    StepSource,
    Timeline,
    check_serving,
    error_reason,
    format_summary,
    live_source,
    message_builder,
    prepare_steps,
    read_serving,
)
from loadtest.scenarios import (
    DEFAULT_ORIGIN_LAT,
    DEFAULT_ORIGIN_LON,
    _netconvert,
    builtin_world,
    custom_world,
    placement_notice,
)
from loadtest.simulate import simulate, start_notices
from services.cli import CliError, main
from services.geo import lonlat_to_local_m

FLOW_ROUTES = ('<routes><flow id="f" begin="0" end="60" vehsPerHour="1800" from="ab" to="ab" '
               'departLane="random"/></routes>')


def _routes(tmp_path: Path, text: str = FLOW_ROUTES, name: str = "r.rou.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _netgenerate() -> str:
    return str(Path(_netconvert()).with_name("netgenerate"))


def _plain_net(tmp_path: Path, edges: str, nodes: str, name: str = "p.net.xml") -> Path:
    """A network from plain nodes and edges (no projection: SUMO x/y around the default origin)."""
    (tmp_path / "p.nod.xml").write_text(f"<nodes>{nodes}</nodes>")
    (tmp_path / "p.edg.xml").write_text(f"<edges>{edges}</edges>")
    out = tmp_path / name
    subprocess.run([_netconvert(), "-n", str(tmp_path / "p.nod.xml"), "-e", str(tmp_path / "p.edg.xml"),
                    "-o", str(out)], check=True, capture_output=True)
    return out


# ---------------------------------------------------------------------------------------------
# defect 1: a geo-referenced net, live


@pytest.mark.slow
def test_live_messages_of_a_geo_referenced_net_sense_objects_near_the_own_fix(tmp_path: Path,
                                                                              geo_net_file: Path) -> None:
    """The bodies the live path sends (the builder `run_load` makes for a live source): every sensed
    object lies within the sensor range of its CAV's own fix. The sensed positions were placed around
    the default origin (Connecticut) while the fixes were in Bavaria: every message a 422 "more than
    300 m from the CAV's own fix"."""
    source = live_source(custom_world(geo_net_file, _routes(tmp_path)), 0.5, seed=0)
    builder = message_builder(source, LoadConfig(gateway=False))
    distances_m = []
    for prepared in prepare_steps(source, builder, Timeline()):
        for req in prepared.requests:
            msg = orjson.loads(req.body)
            for obj in msg["sensed"]:
                east, north = lonlat_to_local_m(np.array([obj["lon"]]), np.array([obj["lat"]]),
                                                msg["own"]["lon"], msg["own"]["lat"])
                distances_m.append(float(np.hypot(east, north)[0]))
    assert len(distances_m) > 50
    assert max(distances_m) <= 60.5  # PerceptionParams.sensor_range_m; the service refuses past 300 m
    assert source.origin_lon == pytest.approx(11.02, abs=0.005)  # the net's centre, not the default
    assert source.lane_width_m == pytest.approx(3.2)  # netconvert's default, checked against the service


# ---------------------------------------------------------------------------------------------
# defect 2: the service's limits, the first error, the exit status


def _serving(**kw: float) -> dict:
    base = {"scenario": "highway", "predictor": "cv", "detector": "cusum", "lane_width_m": 3.5,
            "max_clock_skew_s": 30.0, "max_clock_ahead_s": 1.0, "t_grid_tolerance_s": 0.02}
    return Serving(**{**base, **kw}).model_dump()


class _StatusStub:
    """A stand-in for the service's GET /v1/status: answers every GET with `status` and `body`."""

    def __init__(self) -> None:
        self.status = 200
        self.body: bytes = b""
        self.tokens: list[str | None] = []
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                stub.tokens.append(self.headers.get("authorization"))
                self.send_response(stub.status)
                self.send_header("content-type", "application/json")
                self.end_headers()
                self.wfile.write(stub.body)

            def log_message(self, *_args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def serve(self, serving: dict | None, status: int = 200) -> None:
        body = {"detail": "not found"}
        if serving is not None:
            body = ServiceStatus(redis=True, redis_full=False, workers_alive=1, lag_s=0.0, backlog=0,
                                 shed_steps=0, expired_steps=0, alarms_retained=0,
                                 serving=Serving(**serving)).model_dump()
        self.status, self.body = status, json.dumps(body).encode()


@pytest.fixture()
def status_stub() -> Iterator[_StatusStub]:
    stub = _StatusStub()
    yield stub
    stub.server.shutdown()
    stub.server.server_close()


def test_max_rate_against_a_service_that_checks_the_clock_is_refused() -> None:
    with pytest.raises(CliError, match="--rate max") as refused:
        check_serving(_serving(), "max", 300.0, 3.5)
    line = str(refused.value)
    assert "HVWATCH_MAX_CLOCK_SKEW_S=0" in line and "--rate realtime" in line and "\n" not in line
    assert check_serving(_serving(max_clock_skew_s=0.0), "max", 300.0, 3.5) == []  # skew check off
    assert check_serving(_serving(), "realtime", 300.0, 3.5) == []  # dated as sent
    assert check_serving(_serving(), "max", 0.5, 3.5) == []  # too short to run a second ahead


def test_a_lane_width_other_than_the_services_is_warned_of() -> None:
    (warning,) = check_serving(_serving(), "realtime", 60.0, 3.2)
    assert "HVWATCH_LANE_WIDTH_M=3.2" in warning and "3.5" in warning
    assert check_serving(_serving(), "realtime", 60.0, 3.505) == []  # within 1 cm
    assert check_serving(_serving(), "realtime", 60.0, None) == []  # not known


def test_the_services_limits_are_read_from_its_status(status_stub: _StatusStub) -> None:
    status_stub.serve(_serving(lane_width_m=3.2))
    serving, why = read_serving(status_stub.url, "sub")
    assert serving is not None and serving["lane_width_m"] == 3.2 and why == ""
    assert status_stub.tokens[-1] == "Bearer sub"
    status_stub.serve(None, status=403)
    serving, why = read_serving(status_stub.url, "cav")
    assert serving is None and "403" in why and "--sub-token" in why
    status_stub.serve(None)  # an older service: a status without `serving`
    serving, why = read_serving(status_stub.url, "sub")
    assert serving is None and "serving" in why
    assert read_serving(status_stub.url, None)[0] is None  # no token to read it with


def _loadtest_argv(url: str, *extra: str) -> list[str]:
    return ["loadtest", "--scenario", "highway", "--url", url, "--token", "cav", "--sub-token", "sub",
            "--minutes", "1", *extra]


def test_loadtest_refuses_max_rate_at_start_with_one_line(status_stub: _StatusStub,
                                                          capsys: pytest.CaptureFixture) -> None:
    """Refused before SUMO starts or anything is sent (before: ~100 % 422 "ahead of the server clock",
    exit status 0)."""
    status_stub.serve(_serving())
    assert main(_loadtest_argv(status_stub.url)) == 2  # --rate max is the default
    err = capsys.readouterr().err.strip()
    assert err.startswith("hvwatch loadtest: error: --rate max:") and "\n" not in err
    assert "HVWATCH_MAX_CLOCK_SKEW_S=0" in err and "--rate realtime" in err


def _report(requests: int, failed: int) -> dict:
    sample = ('422: {"detail":[{"type":"value_error","loc":["body","t"],"msg":"t is +1.123 s ahead of the '
              'server clock (limit +1 s, HVWATCH_MAX_CLOCK_AHEAD_S: is the CAV\'s clock running fast?)",'
              '"input":1765600000.5}]}')
    return {"simulated_s": 60.0, "send_wall_s": 20.0, "speedup_vs_realtime": 3.0, "rate": "max",
            "mode": "per-cav", "hvs": 120, "requests": requests, "requests_per_s": 650.0,
            "observations_per_s": 4000.0, "http_errors": {"422": failed} if failed else {},
            "transport_errors": {}, "error_samples": [sample] if failed else [], "interrupted": None,
            "alarms": {"unique": 0, "duplicate_ids": 0, "duplicate_steps": 0, "lost": 0},
            "detection": {"detected": 0, "n_abnormal": 8, "detection_rate": 0.0, "false_alarms": 0,
                          "fa_abnormal": 0, "fa_normal": 0, "n_normal": 100, "add_samples": None},
            "obs_to_alarm_ms": {"p50_ms": None, "p95_ms": None, "p99_ms": None, "n": 0},
            "lateness_ms": {"p99_ms": 1.0}}


def test_the_summary_names_the_first_errors_reason() -> None:
    (row,) = [r for r in format_summary(_report(100, 60)).splitlines() if "first error" in r]
    assert "HTTP 422: t is +1.123 s ahead of the server clock" in row
    assert "first error" not in format_summary(_report(100, 0))
    cut = '422: {"detail":[{"type":"value_error","loc":["body","t"],"msg":"sensed object is more th'
    assert error_reason(cut) == "HTTP 422: sensed object is more th"  # a sample keeps 300 bytes
    assert error_reason("ClientConnectorError: refused") == "ClientConnectorError: refused"


@pytest.mark.parametrize(("failed", "status"), [(51, 1), (50, 0)])
def test_loadtest_exits_1_when_more_than_half_of_the_requests_failed(
        status_stub: _StatusStub, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
        failed: int, status: int) -> None:
    status_stub.serve(_serving(max_clock_skew_s=0.0))
    empty = StepSource(steps=[], n_steps=0, origin_lon=0.0, origin_lat=0.0, switch_steps=dict)
    monkeypatch.setattr(client, "live_source", lambda *_a: empty)
    monkeypatch.setattr(client, "run_load", lambda *_a: _report(100, failed))
    assert main(_loadtest_argv(status_stub.url)) == status
    captured = capsys.readouterr()
    assert "first error" in captured.out
    if status:
        (line,) = captured.err.strip().splitlines()
        assert line.startswith(f"hvwatch loadtest: error: {failed} of 100 requests failed (more than half)")
        assert "ahead of the server clock" in line
    else:
        assert captured.err == ""


def test_a_run_that_sent_nothing_exits_1_naming_why(status_stub: _StatusStub, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture) -> None:
    """Every vehicle departing after --minutes (or no CAV among them): before, exit 0 and a summary
    of 0 false alarms, 0 lost, as a clean run reads."""
    status_stub.serve(_serving(max_clock_skew_s=0.0))
    empty = StepSource(steps=[], n_steps=0, origin_lon=0.0, origin_lat=0.0, switch_steps=dict)
    monkeypatch.setattr(client, "live_source", lambda *_a: empty)
    monkeypatch.setattr(client, "run_load", lambda *_a: _report(0, 0))
    assert main(_loadtest_argv(status_stub.url)) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("hvwatch loadtest: error: no request was sent in the 60 s simulated")
    assert "depart after --minutes" in line


def test_loadtest_goes_on_with_a_warning_when_the_status_cannot_be_read(
        status_stub: _StatusStub, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    status_stub.serve(None, status=404)  # a service older than /v1/status
    empty = StepSource(steps=[], n_steps=0, origin_lon=0.0, origin_lat=0.0, switch_steps=dict)
    monkeypatch.setattr(client, "live_source", lambda *_a: empty)
    monkeypatch.setattr(client, "run_load", lambda *_a: _report(100, 0))
    assert main(_loadtest_argv(status_stub.url)) == 0
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("hvwatch loadtest: warning: could not read the service's limits") and "404" in line


# ---------------------------------------------------------------------------------------------
# defect 3: lane width of the user's net


def test_lane_width_counts_only_lanes_for_cars(tmp_path: Path) -> None:
    """A 3.0 m grid with 2.0 m sidewalks: 3.0 m (the median over all lanes said 2.5 m)."""
    net = tmp_path / "sw.net.xml"
    subprocess.run([_netgenerate(), "--grid", "--grid.number", "2", "--grid.length", "200",
                    "--default.lanewidth", "3.0", "--sidewalks.guess", "true",
                    "--default.sidewalk-width", "2.0", "-o", str(net)], check=True, capture_output=True)
    routes = _routes(tmp_path, '<routes><trip id="t" depart="0" from="A0A1" to="A1B1"/></routes>')
    assert custom_world(net, routes).lane_width_m == pytest.approx(3.0)


def test_lane_width_is_weighted_by_lane_length(tmp_path: Path) -> None:
    """900 m of 3.2 m lanes and two 100 m lanes of 3.6 m: 3.2 m (by lane count it was 3.6 m)."""
    net = _plain_net(tmp_path, nodes='<node id="A" x="0" y="0"/><node id="B" x="900" y="0"/>'
                                     '<node id="C" x="1000" y="0"/>',
                     edges='<edge id="ab" from="A" to="B" numLanes="1" width="3.2"/>'
                           '<edge id="bc" from="B" to="C" numLanes="2" width="3.6"/>')
    routes = _routes(tmp_path, '<routes><trip id="t" depart="0" from="ab" to="bc"/></routes>')
    assert custom_world(net, routes).lane_width_m == pytest.approx(3.2)


def test_a_net_without_lanes_for_cars_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    net = _plain_net(tmp_path, nodes='<node id="A" x="0" y="0"/><node id="B" x="300" y="0"/>',
                     edges='<edge id="ab" from="A" to="B" numLanes="1" width="2.0" allow="pedestrian"/>')
    routes = _routes(tmp_path, '<routes><trip id="t" depart="0" from="ab" to="ab"/></routes>')
    for command in ("simulate", "loadtest"):
        rc = main([command, "--net", str(net), "--routes", str(routes), "--out", str(tmp_path / "o")]
                  if command == "simulate" else [command, "--net", str(net), "--routes", str(routes)])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith(f"hvwatch {command}: error: --net: has no lanes for cars")
        assert "\n" not in err


# ---------------------------------------------------------------------------------------------
# defect 4: where a net that is not geo-referenced is placed


def test_a_net_that_is_not_geo_referenced_is_said_to_be_placed_at_the_default_origin(
        tmp_path: Path, geo_net_file: Path) -> None:
    plain = custom_world(builtin_world("highway").net_file, _routes(tmp_path))
    line = placement_notice(plain)
    assert line is not None and "not geo-referenced" in line and "projParameter" in line
    assert f"lon {DEFAULT_ORIGIN_LON:g}, lat {DEFAULT_ORIGIN_LAT:g}" in line
    assert line in start_notices(plain, 0.3)
    assert placement_notice(custom_world(geo_net_file, _routes(tmp_path))) is None  # placed for real
    assert start_notices(builtin_world("highway"), 0.3) == []  # the built-in scenarios: nothing to say


# ---------------------------------------------------------------------------------------------
# defect 5: the user's routes' vehicle types, as used


@pytest.mark.slow
def test_meta_records_the_vtypes_the_users_vehicles_really_had(tmp_path: Path, geo_net_file: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    """meta.json said the scenario's normal type (maxSpeed 30, sigma 0.1) for vehicles that drove as
    the route file's types (here `mine`, and SUMO's default car for the flow naming none)."""
    routes = _routes(tmp_path, '<routes><vType id="mine" maxSpeed="25" sigma="0.3" accel="2.0"/>'
                               '<flow id="m" type="mine" begin="0" end="60" vehsPerHour="1800" from="ab" '
                               'to="ab"/><flow id="d" begin="0" end="60" vehsPerHour="1800" from="ab" '
                               'to="ab"/></routes>')
    assert main(["simulate", "--net", str(geo_net_file), "--routes", str(routes), "--minutes", "1",
                 "--out", str(tmp_path / "run")]) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
    (own,) = [line for line in notes if "--routes:" in line]
    assert "keep the vTypes" in own and "17.9%" in own and "30%" in own
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    vtypes = meta["vtypes"]
    assert {"mine", "DEFAULT_VEHTYPE"} <= set(vtypes) and not {"normal", "cav"} & set(vtypes)
    assert vtypes["mine"]["maxSpeed"] == 25.0 and vtypes["mine"]["sigma"] == 0.3
    assert vtypes["mine"]["accel"] == 2.0
    assert vtypes["DEFAULT_VEHTYPE"]["sigma"] == 0.5  # SUMO's default car, as it is
    switched = {a["variant"] for a in meta["abnormal"]}
    assert switched and {f"abnormal_{v}" for v in switched} <= set(vtypes)
    for variant in switched:
        assert vtypes[f"abnormal_{variant}"]["maxSpeed"] == (45.0 if variant == "fast" else 20.0)
    assert "vtypes_note" in meta


# ---------------------------------------------------------------------------------------------
# defect 6: bad inputs, refused up front in one line


@pytest.mark.parametrize("command", ["simulate", "loadtest"])
def test_bad_net_and_routes_are_one_line_up_front(tmp_path: Path, geo_net_file: Path, command: str,
                                                  capsys: pytest.CaptureFixture) -> None:
    routes = _routes(tmp_path)
    empty = _routes(tmp_path, "<routes/>", name="empty.rou.xml")
    out = ["--out", str(tmp_path / "o")] if command == "simulate" else ["--url", "http://127.0.0.1:9"]
    cases = [
        (routes, routes, "--net: not a SUMO network (no <location>)"),  # a route file as --net
        (tmp_path, routes, f"--net: {tmp_path} is a folder"),
        (geo_net_file, tmp_path, f"--routes: {tmp_path} is a folder"),
        (geo_net_file, empty, "--routes: no vehicles, flows or trips"),
        (geo_net_file, geo_net_file, "--routes: no vehicles, flows or trips"),  # a net as --routes
    ]
    for net, rou, expected in cases:
        rc = main([command, "--net", str(net), "--routes", str(rou), *out])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith(f"hvwatch {command}: error: {expected}"), err
        assert "\n" not in err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# defect 7: the user's files, absolute, in meta.json and in the load test's report


@pytest.mark.slow
def test_the_users_files_are_recorded_with_absolute_paths(tmp_path: Path, geo_net_file: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    _routes(tmp_path)
    monkeypatch.chdir(tmp_path)
    world = custom_world(Path(geo_net_file.name), Path("r.rou.xml"))  # as given on a command line
    meta = simulate(world, 0.2, 0, tmp_path / "run", progress=False)
    assert meta["net_file"] == str(geo_net_file) and meta["routes_file"] == str(tmp_path / "r.rou.xml")
    source = live_source(world, 0.05, seed=0)
    assert source.description["net"] == str(geo_net_file)
    assert source.description["routes"] == str(tmp_path / "r.rou.xml")
    list(source.steps)  # finish the run (libsumo is one simulation per process)
    builtin = live_source(builtin_world("highway"), 0.01, seed=0)
    list(builtin.steps)
    assert "net" not in builtin.description and "routes" not in builtin.description  # as before


@pytest.mark.slow
def test_a_live_run_that_fails_before_sending_frees_libsumo(monkeypatch: pytest.MonkeyPatch) -> None:
    """`live_source` starts SUMO (for the fitted origin); a run that fails before its first step (the
    subscription refused, say) ends it, so that this process can run another simulation."""
    async def refused(*_args: object) -> None:
        raise RuntimeError("could not subscribe")

    monkeypatch.setattr(client, "_drive", refused)
    source = live_source(builtin_world("highway"), 0.05, seed=0)
    with pytest.raises(RuntimeError, match="could not subscribe"):
        client.run_load(source, LoadConfig())
    again = live_source(builtin_world("highway"), 0.01, seed=0)  # refused while the first one held SUMO
    assert len(list(again.steps)) == again.n_steps
