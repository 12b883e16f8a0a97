"""SUMO worlds: the built-in scenarios of PROTOCOL §1 (built from code with netconvert) and the user's own.

A `World` is everything a simulation needs besides its seed and length: the network, how demand is
made (generated routes for the built-ins, the user's route file otherwise), the driver types of
Table 3 and the geo-reference (SUMO x/y -> local east/north metres of an origin -> lon/lat).

Built-in geometry (x east, y north, metres; the local frame is SUMO's own frame, origin (0, 0)):
- highway: one edge `hw` from (0, 0) to (1000, 0), 5 lanes, one direction (east).
- urban: a 5-lane one-way street (east) from (0, 0) to (1000, 0), cut by signalised intersections
  J1 at x = 300 m and J2 at x = 600 m; each intersection has a north and a south branch road of
  200 m with 2 lanes per direction (4 lanes). Main road green 96 s of the 120 s cycle (80 %):
  main green 96 s, main yellow 3 s, branch green 18 s, branch yellow 3 s.
Lane speed limits equal the fast abnormal maxSpeed (45 m/s highway, 25 m/s urban) so that every
maxSpeed of Table 3 is the binding one: normal drivers travel at their maxSpeed (30 / 16 m/s).
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.cli import SCENARIOS, CliError
from services.paths import CACHE_DIR, REPO_ROOT

NET_CACHE = CACHE_DIR / "nets"
NET_VERSION = "v1"  # bump when a builder changes: cached networks are rebuilt

LANE_WIDTH_M = 3.5
# Near UConn (Connecticut, where the paper was written): the built-in scenarios' geo-origin. It is the
# centre of the service's default 0.05-degree region tile there (services.keys.region_centre), so the
# service's local metric frame is the simulation's own frame: live and offline errors then agree to the
# last bit (around any other origin the east scale cos(lat0) differs by ~1e-4 relative).
DEFAULT_ORIGIN_LON = -72.275
DEFAULT_ORIGIN_LAT = 41.825

ABNORMAL_PER_HOUR = 1000
# An abnormal vehicle switches at a uniformly random point of its route between these fractions of its
# length, so that it has several seconds of history before and of abnormal driving after the switch.
SWITCH_FRACTION_RANGE = (0.1, 0.7)

# Table 3. maxSpeed is per scenario (below); speedFactor is exact (no per-vehicle spread).
NORMAL_PARAMS: dict[str, float] = {
    "accel": 2.6, "decel": 4.5, "minGap": 2.5, "sigma": 0.1, "speedFactor": 1.0,
    "lcCooperative": 1.0, "lcSpeedGain": 1.0, "lcSigma": 0.1,
}
ABNORMAL_PARAMS: dict[str, float] = {
    "accel": 7.0, "decel": 8.0, "minGap": 1.0, "sigma": 0.8, "speedFactor": 1.2,
    "lcCooperative": 0.1, "lcSpeedGain": 5.0, "lcSigma": 0.8,
}
MAX_SPEED_MPS: dict[str, tuple[float, tuple[float, float]]] = {
    # scenario: (normal, (abnormal slow, abnormal fast))
    "highway": (30.0, (20.0, 45.0)),
    "urban": (16.0, (7.0, 25.0)),
}
LC_PARAMS = ("lcCooperative", "lcSpeedGain", "lcSigma")

# vType ids used in every world
VTYPE_NORMAL = "normal"
VTYPE_CAV = "cav"
VTYPE_ABNORMAL_SLOW = "abnormal_slow"
VTYPE_ABNORMAL_FAST = "abnormal_fast"


def repo_label(path: Path | str) -> str:
    """`path` as reports and artifacts name it: relative to the repository when inside it, so no
    machine's absolute paths are shipped; as given otherwise."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


@dataclass(frozen=True)
class Stream:
    """A demand stream of a built-in scenario: vehicles per hour on one route, spread over lanes."""

    name: str
    edges: tuple[str, ...]
    veh_per_hour: float
    depart_lanes: tuple[int, ...]


@dataclass(frozen=True)
class World:
    name: str  # "highway", "urban", or "custom" for the user's network
    net_file: Path
    routes_file: Path | None  # the user's routes; None: generated from `streams`
    streams: tuple[Stream, ...] = ()
    origin_lon: float = DEFAULT_ORIGIN_LON
    origin_lat: float = DEFAULT_ORIGIN_LAT
    # SUMO x/y -> local east/north: east = a*x + b*y + c, north = d*x + e*y + f
    xy_to_local: tuple[float, float, float, float, float, float] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    # a geo-referenced user network: origin and `xy_to_local` are fitted from SUMO's own projection
    # (libsumo) when the simulation starts
    geo_pending: bool = False
    net_center_xy: tuple[float, float] = (0.0, 0.0)
    lane_width_m: float = LANE_WIDTH_M
    max_speed_normal_mps: float = 30.0
    max_speed_abnormal_mps: tuple[float, float] = (20.0, 45.0)
    sumo_options: tuple[str, ...] = field(default_factory=tuple)

    @property
    def builtin(self) -> bool:
        return self.routes_file is None

    def to_local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b, c, d, e, f = self.xy_to_local
        return a * x + b * y + c, d * x + e * y + f

    @property
    def heading_offset_rad(self) -> float:
        """Angle from SUMO's x axis to local east (grid convergence of a projected user network)."""
        a, _b, _c, d, _e, _f = self.xy_to_local
        return float(np.arctan2(d, a))

    def vtypes(self) -> dict[str, dict[str, float]]:
        """The driver types of Table 3 for this world (what meta.json records)."""
        slow, fast = self.max_speed_abnormal_mps
        normal = {**NORMAL_PARAMS, "maxSpeed": self.max_speed_normal_mps}
        return {
            VTYPE_NORMAL: normal,
            VTYPE_CAV: dict(normal),
            VTYPE_ABNORMAL_SLOW: {**ABNORMAL_PARAMS, "maxSpeed": slow},
            VTYPE_ABNORMAL_FAST: {**ABNORMAL_PARAMS, "maxSpeed": fast},
        }


# ----------------------------------------------------------------------------------------------
# network building


def _netconvert() -> str:
    found = shutil.which("netconvert")
    if found:
        return found
    import sumo  # the eclipse-sumo wheel ships the binaries

    candidate = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    if candidate.exists():
        return str(candidate)
    venv_bin = REPO_ROOT / ".venv" / "bin" / "netconvert"
    if venv_bin.exists():
        return str(venv_bin)
    raise CliError("netconvert not found: install the 'sim' extra (eclipse-sumo)")


def _run_netconvert(args: list[str]) -> None:
    proc = subprocess.run([_netconvert(), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"netconvert failed: {proc.stderr.strip()[-2000:]}")


def _write_xml(path: Path, root: ET.Element) -> None:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def _plain_files(tmp: Path, nodes: list[dict], edges: list[dict]) -> tuple[Path, Path]:
    nod = ET.Element("nodes")
    for n in nodes:
        ET.SubElement(nod, "node", {k: str(v) for k, v in n.items()})
    edg = ET.Element("edges")
    for e in edges:
        ET.SubElement(edg, "edge", {k: str(v) for k, v in e.items()})
    nod_path, edg_path = tmp / "net.nod.xml", tmp / "net.edg.xml"
    _write_xml(nod_path, nod)
    _write_xml(edg_path, edg)
    return nod_path, edg_path


_NETCONVERT_COMMON = [
    "--offset.disable-normalization", "true",  # keep our coordinates: SUMO x/y = local east/north
    "--no-turnarounds", "true",
    "--default.lanewidth", str(LANE_WIDTH_M),
    "--junctions.corner-detail", "0",
]


def _build_highway(out: Path, tmp: Path) -> None:
    nodes = [{"id": "W", "x": 0, "y": 0}, {"id": "E", "x": 1000, "y": 0}]
    edges = [{"id": "hw", "from": "W", "to": "E", "numLanes": 5, "speed": MAX_SPEED_MPS["highway"][1][1],
              "width": LANE_WIDTH_M, "spreadType": "center"}]
    nod, edg = _plain_files(tmp, nodes, edges)
    _run_netconvert(["-n", str(nod), "-e", str(edg), "-o", str(out), *_NETCONVERT_COMMON])


URBAN_JUNCTIONS_X_M = (300.0, 600.0)
URBAN_BRANCH_LENGTH_M = 200.0
URBAN_BRANCH_SPEED_MPS = 13.89
URBAN_CYCLE_S = 120.0
URBAN_PHASES_S = (96.0, 3.0, 18.0, 3.0)  # main green, main yellow, branch green, branch yellow


def _build_urban(out: Path, tmp: Path) -> None:
    main_speed = MAX_SPEED_MPS["urban"][1][1]
    nodes: list[dict] = [{"id": "W", "x": 0, "y": 0}, {"id": "E", "x": 1000, "y": 0}]
    edges: list[dict] = []
    chain = ["W"]
    for k, jx in enumerate(URBAN_JUNCTIONS_X_M, start=1):
        j = f"J{k}"
        nodes.append({"id": j, "x": jx, "y": 0, "type": "traffic_light"})
        nodes.append({"id": f"N{k}", "x": jx, "y": URBAN_BRANCH_LENGTH_M})
        nodes.append({"id": f"S{k}", "x": jx, "y": -URBAN_BRANCH_LENGTH_M})
        chain.append(j)
        for arm in ("N", "S"):
            common = {"numLanes": 2, "speed": URBAN_BRANCH_SPEED_MPS, "width": LANE_WIDTH_M}
            edges.append({"id": f"{arm.lower()}{k}in", "from": f"{arm}{k}", "to": j, **common})
            edges.append({"id": f"{arm.lower()}{k}out", "from": j, "to": f"{arm}{k}", **common})
    chain.append("E")
    for k in range(len(chain) - 1):
        edges.append({"id": f"main{k}", "from": chain[k], "to": chain[k + 1], "numLanes": 5,
                      "speed": main_speed, "width": LANE_WIDTH_M, "priority": 2,
                      "spreadType": "center"})
    nod, edg = _plain_files(tmp, nodes, edges)
    draft = tmp / "draft.net.xml"
    _run_netconvert(["-n", str(nod), "-e", str(edg), "-o", str(draft), *_NETCONVERT_COMMON,
                     "--tls.default-type", "static"])
    # Replace netconvert's guessed signal programs with the protocol's plan, link by link.
    root = ET.parse(draft).getroot()
    link_from_main: dict[str, dict[int, bool]] = {}
    link_straight: dict[str, dict[int, bool]] = {}
    for c in root.iter("connection"):
        tl = c.get("tl")
        if tl is None:
            continue
        idx = int(c.get("linkIndex"))
        link_from_main.setdefault(tl, {})[idx] = c.get("from", "").startswith("main")
        link_straight.setdefault(tl, {})[idx] = c.get("dir") == "s"
    tll = ET.Element("additional")
    g_main, y_main, g_branch, y_branch = URBAN_PHASES_S
    for tl, from_main in link_from_main.items():
        n_links = max(from_main) + 1
        main_green = "".join("G" if from_main[i] else "r" for i in range(n_links))
        main_yellow = "".join("y" if from_main[i] else "r" for i in range(n_links))
        # branch turns yield to the opposite branch's straight traffic (lower-case g)
        branch_green = "".join(
            "r" if from_main[i] else ("G" if link_straight[tl][i] else "g") for i in range(n_links))
        branch_yellow = "".join("r" if from_main[i] else "y" for i in range(n_links))
        logic = ET.SubElement(tll, "tlLogic", {"id": tl, "type": "static", "programID": "0",
                                               "offset": "0"})
        for dur, state in ((g_main, main_green), (y_main, main_yellow), (g_branch, branch_green),
                           (y_branch, branch_yellow)):
            ET.SubElement(logic, "phase", {"duration": f"{dur:g}", "state": state})
    tll_path = tmp / "protocol.tll.xml"
    _write_xml(tll_path, tll)
    _run_netconvert(["-s", str(draft), "-i", str(tll_path), "-o", str(out), *_NETCONVERT_COMMON])


_BUILDERS = {"highway": _build_highway, "urban": _build_urban}


def build_net(scenario: str, cache_dir: Path = NET_CACHE) -> Path:
    """The scenario's network in the cache, built (atomically) when missing."""
    if scenario not in _BUILDERS:
        raise CliError(f"--scenario: unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
    out = cache_dir / f"{scenario}-{NET_VERSION}.net.xml"
    if out.exists():
        return out
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp_name:
        tmp = Path(tmp_name)
        part = tmp / "out.net.xml"
        _BUILDERS[scenario](part, tmp)
        part.replace(out)
    return out


def _streams(scenario: str) -> tuple[Stream, ...]:
    if scenario == "highway":
        # 8000 veh/h spread evenly over the 5 lanes (1600 veh/h per lane)
        return tuple(Stream(f"hw{lane}", ("hw",), 8000 / 5, (lane,)) for lane in range(5))
    main = ("main0", "main1", "main2")
    streams = [Stream(f"main{lane}", main, 7000 / 5, (lane,)) for lane in range(5)]
    # 200 veh/h into each of the four branch arms: half go straight across, half turn onto the main road
    for k in (1, 2):
        for arm, across in (("n", "s"), ("s", "n")):
            streams.append(Stream(f"{arm}{k}x", (f"{arm}{k}in", f"{across}{k}out"), 100, (0, 1)))
            streams.append(Stream(f"{arm}{k}t", (f"{arm}{k}in", *main[k:]), 100, (0, 1)))
    return tuple(streams)


def builtin_world(scenario: str) -> World:
    net = build_net(scenario)
    normal, abnormal = MAX_SPEED_MPS[scenario]
    return World(name=scenario, net_file=net, routes_file=None, streams=_streams(scenario),
                 max_speed_normal_mps=normal, max_speed_abnormal_mps=abnormal)


CAR_VCLASS = "passenger"  # the vehicle class a lane must allow to count for the lane width
ROUTE_VEHICLE_TAGS = ("vehicle", "flow", "trip")  # the route-file elements that put a vehicle on the road


def _input_file(option: str, path: Path) -> None:
    """`path` is a file the option can read, else a one-line CliError naming the option."""
    if path.is_dir():
        raise CliError(f"{option}: {path} is a folder (give the file itself)")
    if not path.is_file():
        raise CliError(f"{option}: file not found: {path}")


def _has_vehicles(routes_path: Path) -> bool:
    """Whether a route file defines at least one vehicle, flow or trip. Read until the first one (a
    large file is not parsed whole); a file that is no XML (or unreadable) counts as having them:
    SUMO's own message on loading it says more (`Simulation._sumo_call`)."""
    try:
        with open(routes_path, "rb") as stream:  # closed on the early return too
            for _event, elem in ET.iterparse(stream, events=("start",)):
                if elem.tag.rsplit("}", 1)[-1] in ROUTE_VEHICLE_TAGS:
                    return True
    except (ET.ParseError, OSError):
        return True
    return False


def car_lane_width_m(net) -> float | None:
    """Lane width of a sumolib network as vehicles see it: the length-weighted median width over the
    lanes that allow passenger cars (sidewalks and bike lanes, which allow only pedestrians or
    bicycles, would pull it down: a 3.0 m grid with 2.0 m sidewalks read 2.5 m); None when no lane
    allows cars."""
    lanes = [lane for edge in net.getEdges() for lane in edge.getLanes() if lane.allows(CAR_VCLASS)]
    if not lanes:
        return None
    widths_m = np.array([lane.getWidth() for lane in lanes], dtype=np.float64)
    lengths_m = np.array([lane.getLength() for lane in lanes], dtype=np.float64)
    order = np.argsort(widths_m, kind="stable")
    widths_m, lengths_m = widths_m[order], lengths_m[order]
    half = np.searchsorted(np.cumsum(lengths_m), 0.5 * lengths_m.sum())
    return float(widths_m[half])


def custom_world(net_file: str | Path, routes_file: str | Path) -> World:
    """The user's own network and routes. lon/lat from the net's <location> when it is geo-referenced.

    The paths are kept absolute (meta.json and the load test's report record them): a run stays
    traceable to its files from wherever it is read."""
    net_path, routes_path = Path(net_file).absolute(), Path(routes_file).absolute()
    _input_file("--net", net_path)
    _input_file("--routes", routes_path)
    # refused before SUMO runs: an empty route file was found out only after simulating every step
    if not _has_vehicles(routes_path):
        raise CliError(f"--routes: no vehicles, flows or trips in {routes_path}")
    import sumolib

    try:
        net = sumolib.net.readNet(str(net_path))
    except Exception as exc:  # noqa: BLE001 - any parse failure is the user's file
        raise CliError(f"--net: not a SUMO network ({net_path}): {exc}") from None
    try:
        xmin, ymin, xmax, ymax = net.getBoundary()
    except KeyError:  # valid XML without a <location> (a route file given as --net, say)
        raise CliError(f"--net: not a SUMO network (no <location>): {net_path}") from None
    lane_width_m = car_lane_width_m(net)
    if lane_width_m is None:
        raise CliError(f"--net: has no lanes for cars ({net_path}: no lane allows vClass {CAR_VCLASS})")
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    # Geo-referenced (a real projection in <location>): the local frame is centred on the network and
    # fitted to SUMO's projection at start (see Simulation); otherwise SUMO's x/y around a default origin.
    geo = net.hasGeoProj()
    return World(name="custom", net_file=net_path, routes_file=routes_path,
                 geo_pending=bool(geo), net_center_xy=(float(cx), float(cy)),
                 lane_width_m=lane_width_m,
                 max_speed_normal_mps=MAX_SPEED_MPS["highway"][0],
                 max_speed_abnormal_mps=MAX_SPEED_MPS["highway"][1])


def placement_notice(world: World) -> str | None:
    """The line that says where a user's network that is not geo-referenced is placed (its SUMO x/y
    as metres around the default origin), None for any other world."""
    if world.builtin or world.geo_pending:
        return None
    return (f"--net: {world.net_file} is not geo-referenced (its <location> has no projParameter): placed "
            f"with SUMO x/y as metres east/north of lon {world.origin_lon:g}, lat {world.origin_lat:g} "
            "(near UConn, Connecticut); a projParameter in the net places it where it really is")


def resolve_world(args) -> World:
    """The world named by CLI arguments: `--scenario NAME`, or `--net FILE --routes FILE`."""
    scenario = getattr(args, "scenario", None)
    net = getattr(args, "net", None)
    routes = getattr(args, "routes", None)
    if net or routes:
        if scenario:
            raise CliError("--scenario: give either --scenario or --net/--routes, not both")
        if not net:
            raise CliError("--net: required with --routes")
        if not routes:
            raise CliError("--routes: required with --net")
        return custom_world(net, routes)
    if not scenario:
        raise CliError("--scenario: required (or --net FILE --routes FILE)")
    if scenario not in _BUILDERS:
        raise CliError(f"--scenario: unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
    return builtin_world(scenario)


# ----------------------------------------------------------------------------------------------
# demand for the built-in worlds


@dataclass(frozen=True)
class Demand:
    """The generated vehicles of a built-in run, in departure order (ids v000000, v000001, ...)."""

    ids: list[str]
    depart_s: np.ndarray
    kind: np.ndarray  # int8: 0 normal HV, 1 abnormal HV (designated), 2 CAV
    abnormal_fast: np.ndarray  # bool: abnormal vehicle takes the fast maxSpeed variant
    switch_fraction: np.ndarray  # float: fraction of its route length where it switches (abnormal only)


def make_demand(world: World, minutes: float, seed: int, cav_share: float,
                abnormal_per_hour: float = ABNORMAL_PER_HOUR) -> tuple[Demand, list[tuple[str, Stream, int]]]:
    """Vehicles of the built-in streams over the run: evenly spaced departures per stream, random phase.

    CAVs: exactly round(cav_share * N) vehicles drawn by seed. Abnormal: round(1000 * minutes / 60)
    drawn by seed among the HVs that depart early enough to reach their switch point before the end;
    half of them (rounded) take the fast maxSpeed, the rest the slow one.
    """
    rng = np.random.default_rng([seed, 1])
    duration_s = minutes * 60.0
    rows: list[tuple[float, str, int]] = []
    for k, stream in enumerate(world.streams):
        headway = 3600.0 / stream.veh_per_hour
        t = rng.uniform(0.0, headway)
        n = 0
        while t < duration_s:
            lane = stream.depart_lanes[n % len(stream.depart_lanes)]
            rows.append((round(t, 1), stream.name, k * 100 + lane))
            t += headway
            n += 1
    rows.sort(key=lambda r: (r[0], r[2]))
    n_veh = len(rows)
    depart = np.array([r[0] for r in rows], dtype=np.float64)
    kind = np.zeros(n_veh, dtype=np.int8)
    n_cav = int(round(cav_share * n_veh))
    kind[rng.choice(n_veh, size=n_cav, replace=False)] = 2
    # Eligible: an HV that reaches 70 % of a 1 km road at normal speed (plus a margin) before the end
    # (for short runs: one that departs in the first half).
    margin_s = min(1.5 * 1000.0 / world.max_speed_normal_mps + 20.0, 0.5 * duration_s)
    eligible = np.flatnonzero((kind == 0) & (depart <= duration_s - margin_s))
    n_abn = min(int(round(abnormal_per_hour * minutes / 60.0)), eligible.size)
    chosen = rng.choice(eligible, size=n_abn, replace=False)
    kind[chosen] = 1
    fast = np.zeros(n_veh, dtype=bool)
    fast[rng.permutation(chosen)[: (n_abn + 1) // 2]] = True
    frac = np.zeros(n_veh, dtype=np.float64)
    frac[chosen] = rng.uniform(*SWITCH_FRACTION_RANGE, size=n_abn)
    ids = [f"v{i:06d}" for i in range(n_veh)]
    streams_by_name = {s.name: s for s in world.streams}
    placed = [(ids[i], streams_by_name[rows[i][1]], rows[i][2] % 100) for i in range(n_veh)]
    return Demand(ids, depart, kind, fast, frac), placed


def _vtype_element(parent: ET.Element, vtype_id: str, params: dict[str, float]) -> None:
    attrs = {"id": vtype_id, "carFollowModel": "Krauss", "laneChangeModel": "SL2015", "length": "5",
             "speedDev": "0"}
    for key, value in params.items():
        attrs[key] = f"{value:g}"
    ET.SubElement(parent, "vType", attrs)


def write_routes(world: World, demand: Demand, placed: list[tuple[str, Stream, int]], path: Path) -> None:
    root = ET.Element("routes")
    for vtype_id, params in world.vtypes().items():
        _vtype_element(root, vtype_id, params)
    for stream in world.streams:
        ET.SubElement(root, "route", {"id": f"r_{stream.name}", "edges": " ".join(stream.edges)})
    for i, (vid, stream, lane) in enumerate(placed):
        vtype = VTYPE_CAV if demand.kind[i] == 2 else VTYPE_NORMAL
        ET.SubElement(root, "vehicle", {
            "id": vid, "type": vtype, "route": f"r_{stream.name}", "depart": f"{demand.depart_s[i]:.1f}",
            "departLane": str(lane), "departSpeed": "max", "departPos": "base",
        })
    _write_xml(path, root)
