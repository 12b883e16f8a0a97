"""Simulation to 10 Hz ground truth: `hvwatch simulate`, `hvwatch bench-sim`, and the stepping API.

`Simulation(world, minutes, seed, cav_share).steps()` runs libsumo (one instance per process) and
yields one `Snapshot` per 0.1 s step with every vehicle in the network (from when it enters to when it
leaves; no warm-up: the road starts empty and fills during the first ~40 s). Vehicle states come from
libsumo variable subscriptions. Abnormal vehicles switch when they have driven their drawn fraction of
their route: `setType` to the abnormal type *and* every Table 3 parameter set on the vehicle itself
(SUMO keeps a vehicle's speedFactor and lane-change parameters across `setType`).

Positions are SUMO's vehicle position (front-bumper centre) in the world's local east/north frame.
Step n is simulated time n * 0.1 s; the first recorded step is 1. For an abnormal vehicle, `switch_step`
is the first step simulated with the abnormal parameters (its row has `switched` true).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from api.schemas import STEP_S
from loadtest.scenarios import (
    ABNORMAL_PER_HOUR,
    LC_PARAMS,
    SWITCH_FRACTION_RANGE,
    VTYPE_ABNORMAL_FAST,
    VTYPE_ABNORMAL_SLOW,
    VTYPE_CAV,
    VTYPE_NORMAL,
    World,
    builtin_world,
    make_demand,
    placement_notice,
    repo_label,
    resolve_world,
    write_routes,
)
from services.cli import CliError
from services.files import write_json
from services.geo import local_m_to_lonlat
from services.paths import CACHE_DIR

RUN_CACHE = CACHE_DIR / "runs"
STANDARD_MINUTES = 60.0
STANDARD_SEED = 0
DEFAULT_CAV_SHARE = 0.3
LATERAL_RESOLUTION_M = 0.8  # sublane model: lane changes are continuous lateral movements

KIND_NORMAL, KIND_ABNORMAL, KIND_CAV = 0, 1, 2

_active = False  # libsumo is one simulation per process


@dataclass
class Snapshot:
    """One step's ground truth over the vehicles in the network (arrays aligned, one entry per vehicle)."""

    step: int
    vcode: np.ndarray  # int32 index into `vehicle_ids`
    x_m: np.ndarray
    y_m: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    speed_mps: np.ndarray  # float32
    lane: np.ndarray  # int16, 0 = the outermost (rightmost; leftmost in a left-hand net)
    edge_code: np.ndarray  # int32 index into `edge_names`
    heading_rad: np.ndarray  # float32, counter-clockwise from east
    kind: np.ndarray  # int8: 0 normal HV, 1 abnormal HV (designated, switched or not yet), 2 CAV
    switched: np.ndarray  # bool
    vehicle_ids: list[str] = field(repr=False)
    edge_names: list[str] = field(repr=False)

    @property
    def vid(self) -> np.ndarray:
        return np.asarray(self.vehicle_ids + [""], dtype=object)[self.vcode]

    @property
    def edge(self) -> np.ndarray:
        return np.asarray(self.edge_names + [""], dtype=object)[self.edge_code]

    @property
    def is_cav(self) -> np.ndarray:
        return self.kind == KIND_CAV

    def __len__(self) -> int:
        return len(self.vcode)


def _sumo_binary() -> str:
    found = shutil.which("sumo")
    if found:
        return found
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


def _validate(minutes: float, cav_share: float) -> None:
    if not (isinstance(minutes, int | float) and minutes > 0):
        raise CliError(f"--minutes must be positive, got {minutes!r}")
    if not 0.0 <= cav_share <= 1.0:
        raise CliError(f"--cav-share must be in [0, 1], got {cav_share!r}")


def custom_abnormal_share(cav_share: float) -> float:
    """The chance that a human-driven vehicle of the user's routes is designated abnormal: the built-in
    scenarios' 1000 abnormal vehicles an hour among the human drivers of an 8000 veh/h road (its CAVs
    taken out), whatever the user's demand (~18 % at 30 % CAVs)."""
    return min(1.0, ABNORMAL_PER_HOUR / (8000.0 * max(1e-9, 1.0 - cav_share)))


def own_routes_notice(world: World, cav_share: float) -> str:
    """The line that says how the vehicles of the user's routes are treated (printed at start)."""
    slow, fast = world.max_speed_abnormal_mps
    return (f"--routes: vehicles keep the vTypes of {world.routes_file} (SUMO's default car where none "
            f"is named), not Table 3's normal type; {cav_share:.0%} are drawn as CAVs and "
            f"{custom_abnormal_share(cav_share):.1%} of the others turn abnormal part-way along their route "
            f"(Table 3's abnormal parameters set on the vehicle, maxSpeed {slow:g} or {fast:g} m/s)")


def start_notices(world: World, cav_share: float) -> list[str]:
    """What a run of the user's own network and routes does that they may not expect, one line each."""
    if world.builtin:
        return []
    placed = placement_notice(world)
    return ([placed] if placed else []) + [own_routes_notice(world, cav_share)]


def print_notices(command: str, world: World, cav_share: float) -> None:
    """`start_notices` on stderr (stdout is the command's result), one line each."""
    for line in start_notices(world, cav_share):
        print(f"hvwatch {command}: note: {line}", file=sys.stderr)


def _vtype_params(vtype: str) -> dict[str, float | str]:
    """A vehicle type's parameters as SUMO runs it (the Table 3 names where SUMO has them)."""
    import libsumo

    t = libsumo.vehicletype
    return {"accel": t.getAccel(vtype), "decel": t.getDecel(vtype), "minGap": t.getMinGap(vtype),
            "sigma": t.getImperfection(vtype), "speedFactor": t.getSpeedFactor(vtype),
            "speedDev": t.getSpeedDeviation(vtype), "maxSpeed": t.getMaxSpeed(vtype),
            "length": t.getLength(vtype), "vClass": t.getVehicleClass(vtype)}


def _fit_geo(world: World) -> World:
    """A geo-referenced network: origin at its centre, SUMO x/y -> local east/north fitted (affine,
    least squares on a grid of points converted by SUMO's own projection), so that grid convergence
    and scale of the projection are honoured."""
    from dataclasses import replace

    import libsumo

    from services.geo import lonlat_to_local_m

    cx, cy = world.net_center_xy
    origin_lon, origin_lat = libsumo.simulation.convertGeo(cx, cy)
    gx, gy = np.meshgrid(np.linspace(-1000.0, 1000.0, 5) + cx, np.linspace(-1000.0, 1000.0, 5) + cy)
    points = zip(gx.ravel(), gy.ravel(), strict=True)
    lonlat = np.array([libsumo.simulation.convertGeo(float(x), float(y)) for x, y in points])
    east, north = lonlat_to_local_m(lonlat[:, 0], lonlat[:, 1], origin_lon, origin_lat)
    design = np.column_stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    (a, b, c), *_ = np.linalg.lstsq(design, east, rcond=None)
    (d, e, f), *_ = np.linalg.lstsq(design, north, rcond=None)
    return replace(world, origin_lon=float(origin_lon), origin_lat=float(origin_lat),
                   xy_to_local=(float(a), float(b), float(c), float(d), float(e), float(f)),
                   geo_pending=False)


class Simulation:
    """A seeded libsumo run of a world; iterate `steps()` for per-step `Snapshot`s.

    After (or during) the run: `vehicle_ids`, `kind_of_code` (designated kind per vehicle code),
    `switch_step` (vid -> step), `cavs`, `abnormal_variant` (vid -> "fast"/"slow").
    """

    VARS = None  # filled lazily (libsumo constants)

    def __init__(self, world: World, minutes: float, seed: int, cav_share: float = DEFAULT_CAV_SHARE,
                 lateral_resolution_m: float = LATERAL_RESOLUTION_M) -> None:
        _validate(minutes, cav_share)
        self.world = world
        self.minutes = float(minutes)
        self.seed = int(seed)
        self.cav_share = float(cav_share)
        self.lateral_resolution_m = lateral_resolution_m
        self.n_steps = int(round(self.minutes * 60.0 / STEP_S))
        self.vehicle_ids: list[str] = []
        self.code_of: dict[str, int] = {}
        self.kind_of_code = np.zeros(0, dtype=np.int8)
        self.switched_of_code = np.zeros(0, dtype=bool)
        self.edge_names: list[str] = []
        self._edge_code: dict[str, int] = {}
        self.switch_step: dict[str, int] = {}
        self.abnormal_variant: dict[str, str] = {}
        self._pending_switch_m: dict[str, float] = {}  # abnormal, not yet switched: switch distance
        self._rng = np.random.default_rng([self.seed, 2])
        self._demand = None
        self._demand_index: dict[str, int] = {}
        self._route_length_m: dict[tuple[str, ...], float] = {}
        self._sumolib_net = None
        # the user's routes: the vTypes the vehicles really had (what meta.json records), by first use
        self.vtypes_used: dict[str, dict[str, float | str]] = {}

    # -- set-up -------------------------------------------------------------------------------

    def _command(self, routes: Path) -> list[str]:
        end_s = self.n_steps * STEP_S + 1.0
        return [
            _sumo_binary(), "-n", str(self.world.net_file), "-r", str(routes),
            "--step-length", f"{STEP_S}", "--seed", str(self.seed), "--begin", "0", "--end", f"{end_s:.1f}",
            "--lateral-resolution", f"{self.lateral_resolution_m}",
            "--time-to-teleport", "-1", "--collision.action", "warn", "--collision.check-junctions", "false",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
            "--max-depart-delay", "-1", *self.world.sumo_options,
        ]

    def _register(self, vid: str) -> int:
        code = len(self.vehicle_ids)
        self.vehicle_ids.append(vid)
        self.code_of[vid] = code
        if self._demand is not None:
            i = self._demand_index[vid]
            kind = int(self._demand.kind[i])
            if kind == KIND_ABNORMAL:
                self._pending_switch_m[vid] = float(self._demand.switch_fraction[i]) * self._route_length(vid)
                self.abnormal_variant[vid] = "fast" if self._demand.abnormal_fast[i] else "slow"
        else:
            # the user's routes: kinds drawn on departure (departure order is deterministic for a seed)
            u = self._rng.random(3)
            p_abnormal = custom_abnormal_share(self.cav_share)
            if u[0] < self.cav_share:
                kind = KIND_CAV
            elif u[1] < p_abnormal:
                kind = KIND_ABNORMAL
                lo, hi = SWITCH_FRACTION_RANGE
                self._pending_switch_m[vid] = (lo + (hi - lo) * u[2]) * self._route_length(vid)
                self.abnormal_variant[vid] = "fast" if self._rng.random() < 0.5 else "slow"
            else:
                kind = KIND_NORMAL
        if code >= self.kind_of_code.size:
            grow = max(1024, self.kind_of_code.size)
            self.kind_of_code = np.concatenate([self.kind_of_code, np.zeros(grow, np.int8)])
            self.switched_of_code = np.concatenate([self.switched_of_code, np.zeros(grow, bool)])
        self.kind_of_code[code] = kind
        return code

    def _route_length(self, vid: str) -> float:
        import libsumo

        route = tuple(libsumo.vehicle.getRoute(vid))
        if route not in self._route_length_m:
            if self._sumolib_net is None:
                import sumolib

                self._sumolib_net = sumolib.net.readNet(str(self.world.net_file), withInternal=True)
            self._route_length_m[route] = float(sum(self._sumolib_net.getEdge(e).getLength() for e in route))
        return self._route_length_m[route]

    def _switch(self, vid: str, step: int) -> None:
        """Turn a running vehicle abnormal: new type and every Table 3 parameter set on the vehicle."""
        import libsumo

        fast = self.abnormal_variant[vid] == "fast"
        vtype = VTYPE_ABNORMAL_FAST if fast else VTYPE_ABNORMAL_SLOW
        params = self.world.vtypes()[vtype]
        v = libsumo.vehicle
        v.setType(vid, vtype)
        v.setSpeedFactor(vid, params["speedFactor"])
        v.setAccel(vid, params["accel"])
        v.setDecel(vid, params["decel"])
        v.setMinGap(vid, params["minGap"])
        v.setImperfection(vid, params["sigma"])
        v.setMaxSpeed(vid, params["maxSpeed"])
        for name in LC_PARAMS:
            v.setParameter(vid, f"laneChangeModel.{name}", f"{params[name]:g}")
        if not self.world.builtin and vtype not in self.vtypes_used:
            # the Table 3 parameters are the vehicle's own now; the rest (length, class) the type's
            self.vtypes_used[vtype] = {**params, "length": libsumo.vehicletype.getLength(vtype),
                                       "vClass": libsumo.vehicletype.getVehicleClass(vtype)}
        self.switch_step[vid] = step + 1  # the next step is the first simulated with these parameters
        self.switched_of_code[self.code_of[vid]] = True
        del self._pending_switch_m[vid]

    def _record_own_vtype(self, vid: str) -> None:
        """The user's routes: the type a departing vehicle has, read from SUMO at its first use."""
        import libsumo

        vtype = libsumo.vehicle.getTypeID(vid)
        if vtype in self.vtypes_used:
            return
        params = _vtype_params(vtype)
        for name in LC_PARAMS:  # lane-change parameters are readable from a vehicle, not from its type
            try:
                params[name] = float(libsumo.vehicle.getParameter(vid, f"laneChangeModel.{name}"))
            except (libsumo.TraCIException, ValueError):  # the type's model has no such parameter
                continue
        self.vtypes_used[vtype] = params

    def _ensure_custom_vtypes(self) -> None:
        import libsumo

        existing = set(libsumo.vehicletype.getIDList())
        for vtype, params in self.world.vtypes().items():
            if vtype in existing or vtype in (VTYPE_NORMAL, VTYPE_CAV):
                continue
            libsumo.vehicletype.copy("DEFAULT_VEHTYPE", vtype)
            libsumo.vehicletype.setAccel(vtype, params["accel"])
            libsumo.vehicletype.setDecel(vtype, params["decel"])
            libsumo.vehicletype.setMinGap(vtype, params["minGap"])
            libsumo.vehicletype.setImperfection(vtype, params["sigma"])
            libsumo.vehicletype.setMaxSpeed(vtype, params["maxSpeed"])
            libsumo.vehicletype.setSpeedFactor(vtype, params["speedFactor"])

    # -- the run ------------------------------------------------------------------------------

    def steps(self) -> Iterator[Snapshot]:
        global _active
        import libsumo
        from libsumo import constants as tc

        if _active:
            raise RuntimeError("one libsumo simulation per process: finish the running one first")
        var_pos, var_speed, var_angle = tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ANGLE
        var_lane, var_road, var_dist = tc.VAR_LANE_INDEX, tc.VAR_ROAD_ID, tc.VAR_DISTANCE
        sub_vars = [var_pos, var_speed, var_angle, var_lane, var_road, var_dist]
        w = self.world
        with tempfile.TemporaryDirectory(prefix="hvwatch-sim-") as tmp:
            if w.builtin:
                demand, placed = make_demand(w, self.minutes, self.seed, self.cav_share)
                self._demand = demand
                self._demand_index = {vid: i for i, vid in enumerate(demand.ids)}
                routes = Path(tmp) / "run.rou.xml"
                write_routes(w, demand, placed, routes)
            else:
                routes = w.routes_file
            _active = True
            try:
                self._sumo_call(libsumo.start, self._command(routes))
                if not w.builtin:
                    self._ensure_custom_vtypes()
                if w.geo_pending:
                    w = self.world = _fit_geo(w)
                heading_offset = w.heading_offset_rad
                libsumo.simulation.subscribe([tc.VAR_DEPARTED_VEHICLES_IDS])
                for _ in range(self.n_steps):
                    self._sumo_call(libsumo.simulationStep)  # SUMO reads routes as it goes
                    step = int(round(libsumo.simulation.getTime() / STEP_S))
                    departed = libsumo.simulation.getSubscriptionResults()[tc.VAR_DEPARTED_VEHICLES_IDS]
                    for vid in departed:
                        libsumo.vehicle.subscribe(vid, sub_vars)
                        self._register(vid)
                        if not w.builtin:
                            self._record_own_vtype(vid)
                    res = libsumo.vehicle.getAllSubscriptionResults()
                    n = len(res)
                    codes = np.fromiter((self.code_of[v] for v in res), dtype=np.int32, count=n)
                    vals = list(res.values())
                    num = np.array([(r[var_pos][0], r[var_pos][1], r[var_speed], r[var_angle], r[var_lane])
                                    for r in vals], dtype=np.float64).reshape(n, 5)
                    edge_code = np.fromiter((self._edge(r[var_road]) for r in vals), dtype=np.int32, count=n)
                    # kinds/switch flags as they were when this step's state was produced
                    switched = self.switched_of_code[codes].copy()
                    if self._pending_switch_m:
                        for vid in [v for v in self._pending_switch_m if v in res]:
                            if res[vid][var_dist] >= self._pending_switch_m[vid]:
                                self._switch(vid, step)
                    x_m, y_m = w.to_local(num[:, 0], num[:, 1])
                    lon, lat = local_m_to_lonlat(x_m, y_m, w.origin_lon, w.origin_lat)
                    heading = np.radians(90.0 - num[:, 3]) + heading_offset
                    heading = (heading + np.pi) % (2 * np.pi) - np.pi
                    yield Snapshot(
                        step=step, vcode=codes, x_m=x_m, y_m=y_m, lon=lon, lat=lat,
                        speed_mps=num[:, 2].astype(np.float32), lane=num[:, 4].astype(np.int16),
                        edge_code=edge_code, heading_rad=heading.astype(np.float32),
                        kind=self.kind_of_code[codes], switched=switched,
                        vehicle_ids=self.vehicle_ids, edge_names=self.edge_names,
                    )
            finally:
                libsumo.close()
                _active = False

    def _sumo_call(self, call, *args) -> None:
        """`call(*args)`; SUMO rejecting the user's net or routes (malformed XML, an unknown edge) is a
        CliError naming the file's option. For a built-in world it is a bug and propagates as is."""
        import libsumo

        try:
            call(*args)
        except libsumo.TraCIException as exc:
            if self.world.builtin:
                raise
            detail = " ".join(str(exc).split())  # SUMO's message spans lines; the CLI prints one
            net = str(self.world.net_file)
            if net in detail and str(self.world.routes_file) not in detail:
                raise CliError(f"--net: SUMO cannot load {net}: {detail}") from None
            raise CliError(f"--routes: SUMO cannot load {self.world.routes_file}: {detail}") from None

    def _edge(self, name: str) -> int:
        code = self._edge_code.get(name)
        if code is None:
            code = self._edge_code[name] = len(self.edge_names)
            self.edge_names.append(name)
        return code

    @property
    def cavs(self) -> list[str]:
        return [v for i, v in enumerate(self.vehicle_ids) if self.kind_of_code[i] == KIND_CAV]


# ----------------------------------------------------------------------------------------------
# recorded runs


_COLUMNS = ("step", "vid", "x_m", "y_m", "lon", "lat", "speed_mps", "lane", "edge", "heading_rad", "kind",
            "switched")
_DICTIONARY_COLUMNS = ("vid", "edge")
# the meta.json keys readers of a run rely on (replay, windows, training, reports), with their types
_META_TYPES: dict[str, type | tuple[type, ...]] = {
    "scenario": str, "seed": int, "minutes": (int, float), "step_s": (int, float), "n_rows": int,
    "origin_lon": (int, float), "origin_lat": (int, float), "lane_width_m": (int, float), "cavs": list,
    "abnormal": list,
}
_RUN_FILES = {"meta.json", "trajectories.parquet"}


class RunFormatError(ValueError):
    """A simulate output folder whose meta.json or trajectories.parquet is unreadable, incomplete or
    inconsistent; the message names the folder and what is wrong."""


@dataclass
class Run:
    """A recorded run: the columns of trajectories.parquet as numpy arrays (rows sorted by step, vid)."""

    path: Path
    meta: dict
    step: np.ndarray  # int32
    vid_code: np.ndarray  # int32 index into vehicle_ids
    vehicle_ids: np.ndarray  # str (object)
    x_m: np.ndarray
    y_m: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    speed_mps: np.ndarray
    lane: np.ndarray
    edge_code: np.ndarray  # int32 index into edge_names
    edge_names: np.ndarray
    heading_rad: np.ndarray
    kind: np.ndarray
    switched: np.ndarray

    @property
    def label(self) -> str:
        """The run's folder as reports and artifacts name it (`loadtest.scenarios.repo_label`)."""
        return repo_label(self.path)

    @cached_property
    def vid(self) -> np.ndarray:
        return self.vehicle_ids[self.vid_code]

    @cached_property
    def edge(self) -> np.ndarray:
        return self.edge_names[self.edge_code]

    @property
    def n_rows(self) -> int:
        return int(self.step.size)

    @cached_property
    def step_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(steps, start row of each step) plus a final end: rows of steps[i] are starts[i]:starts[i+1]."""
        steps, starts = np.unique(self.step, return_index=True)
        return steps, np.append(starts, self.step.size)


def _atomic_dir(out: Path) -> Path:
    """A fresh hidden sibling of `out` to write into (`_publish` renames it into place). It is named
    after this process, and those left by processes that no longer run (killed with SIGKILL, which
    no clean-up survives) are removed first."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        pid = stale.name.removeprefix(f".{out.name}.tmp-").split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    tmp.chmod(0o755)  # mkdtemp makes it private; the published folder is an ordinary one
    return tmp


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _out_problem(out: Path) -> str | None:
    """Why `out` must not be replaced by a new run, or None: absent, empty, or exactly an earlier
    simulate output (any other file in it is the user's and would be deleted with the folder)."""
    if not out.exists() and not out.is_symlink():
        return None
    if out.is_symlink() or not out.is_dir():
        return "it is not a folder"
    names = {p.name for p in out.iterdir()}
    if not names:
        return None
    if names - _RUN_FILES:
        return f"it holds other files: {', '.join(sorted(names - _RUN_FILES)[:3])}"
    if not (out / "trajectories.parquet").is_file() or not (out / "meta.json").is_file():
        return "it lacks meta.json or trajectories.parquet"
    try:
        _read_meta(out)
    except RunFormatError as exc:
        return str(exc).removeprefix(f"{out}: ")
    return None


def _check_out(out: Path) -> None:
    problem = _out_problem(out)
    if problem:
        raise CliError(f"--out: {out} is not an `hvwatch simulate` folder ({problem}); not overwriting it")


def _publish(tmp: Path, out: Path) -> None:
    """Move a finished output folder into place without ever leaving a half-written `out`."""
    _check_out(out)  # again: files may have appeared in it while the simulation ran
    if out.exists():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)


def write_run(sim: Simulation, parts: dict[str, list[np.ndarray]], out_tmp: Path, scenario: str) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in parts.items()}
    ids = np.asarray(sim.vehicle_ids, dtype=object)
    order_ids = np.argsort(ids.astype(str), kind="stable")
    rank = np.empty(ids.size, dtype=np.int32)
    rank[order_ids] = np.arange(ids.size, dtype=np.int32)
    code = rank[cols["vcode"]] if ids.size else cols["vcode"].astype(np.int32)
    order = np.lexsort((code, cols["step"]))
    # kind on disk: a designated abnormal vehicle that never reached its switch point drove normally
    kind_by_code = sim.kind_of_code[: ids.size].copy()
    never = (kind_by_code == KIND_ABNORMAL) & ~sim.switched_of_code[: ids.size]
    kind_by_code[never] = KIND_NORMAL
    kind = kind_by_code[cols["vcode"]][order]
    table = pa.table({
        "step": pa.array(cols["step"][order].astype(np.int32)),
        "vid": pa.DictionaryArray.from_arrays(pa.array(code[order], pa.int32()),
                                              pa.array(ids[order_ids].tolist(), pa.string())),
        "x_m": pa.array(cols["x_m"][order]),
        "y_m": pa.array(cols["y_m"][order]),
        "lon": pa.array(cols["lon"][order]),
        "lat": pa.array(cols["lat"][order]),
        "speed_mps": pa.array(cols["speed_mps"][order].astype(np.float32)),
        "lane": pa.array(cols["lane"][order].astype(np.int16)),
        "edge": pa.DictionaryArray.from_arrays(pa.array(cols["edge_code"][order], pa.int32()),
                                               pa.array(list(sim.edge_names), pa.string())),
        "heading_rad": pa.array(cols["heading_rad"][order].astype(np.float32)),
        "kind": pa.array(kind.astype(np.int8)),
        "switched": pa.array(cols["switched"][order].astype(bool)),
    })
    pq.write_table(table, out_tmp / "trajectories.parquet", compression="zstd", row_group_size=1_000_000)
    abnormal = sorted(({"id": v, "switch_step": s, "variant": sim.abnormal_variant[v]}
                       for v, s in sim.switch_step.items()), key=lambda a: a["id"])
    cavs = sorted(sim.cavs)
    n_abn_vehicles = len(abnormal)
    meta: dict = {
        "scenario": scenario,
        "seed": sim.seed,
        "minutes": sim.minutes,
        "step_s": STEP_S,
        "n_rows": int(table.num_rows),
        "n_steps": sim.n_steps,
        "n_vehicles": int(ids.size),
        "counts": {"normal": int(ids.size) - len(cavs) - n_abn_vehicles, "abnormal": n_abn_vehicles,
                   "cav": len(cavs)},
        "cav_share": sim.cav_share,
        # built-in: the Table 3 types of its routes; the user's routes: the types their vehicles had
        "vtypes": sim.world.vtypes() if sim.world.builtin else sim.vtypes_used,
        "cavs": cavs,
        "abnormal": abnormal,
        "origin_lon": sim.world.origin_lon,
        "origin_lat": sim.world.origin_lat,
        "lane_width_m": sim.world.lane_width_m,
        "net_file": str(sim.world.net_file),
        "routes_file": str(sim.world.routes_file) if sim.world.routes_file else None,
        "warmup_s": 0.0,
        "lane_change": f"SL2015 sublane model, lateral resolution {sim.lateral_resolution_m} m",
        "position": "front-bumper centre, local east/north metres of (origin_lon, origin_lat)",
    }
    if not sim.world.builtin:
        meta["vtypes_note"] = ("the route file's vTypes as SUMO ran them (maxSpeed etc. from SUMO); "
                               "abnormal_*: Table 3's parameters, set on each vehicle at its switch")
    (out_tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def simulate(world: World, minutes: float, seed: int, out: str | Path, cav_share: float = DEFAULT_CAV_SHARE,
             progress: bool = True) -> dict:
    """Run a world and write DIR/trajectories.parquet + DIR/meta.json (atomically). Returns meta."""
    from tqdm import tqdm

    _validate(minutes, cav_share)
    out = Path(out)
    _check_out(out)
    sim = Simulation(world, minutes, seed, cav_share)
    names = ("step", "vcode", "x_m", "y_m", "lon", "lat", "speed_mps", "lane", "edge_code", "heading_rad",
             "switched")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in names}
    tmp = _atomic_dir(out)
    try:
        with tqdm(total=sim.n_steps, unit="step", desc=f"simulate {world.name}", disable=not progress,
                  mininterval=1.0) as bar:
            for snap in sim.steps():
                if len(snap):
                    parts["step"].append(np.full(len(snap), snap.step, np.int32))
                    for k in names[1:]:
                        parts[k].append(getattr(snap, k))
                if snap.step % 100 == 0:
                    bar.update(100)
        if not sim.vehicle_ids:
            # an empty run is of no use to any reader (and has no rows to write)
            none = f"no vehicle entered the network in {minutes:g} minutes"
            if world.builtin:
                raise CliError(f"--minutes: {none} (simulate longer)")
            raise CliError(f"--routes: {none} ({world.routes_file} defines no vehicle or flow departing "
                           "in that time on that network)")
        meta = write_run(sim, parts, tmp, world.name)
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def _read_meta(folder: Path) -> dict:
    """A run's meta.json, checked for the keys (and their types) that readers of a run use."""
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or not UTF-8
        raise RunFormatError(f"{folder}: meta.json is not readable JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RunFormatError(f"{folder}: meta.json is not a JSON object")
    missing = [k for k in _META_TYPES if k not in meta]
    if missing:
        raise RunFormatError(f"{folder}: meta.json lacks {', '.join(missing)} (not a simulate meta.json)")
    for key, kind in _META_TYPES.items():
        if isinstance(meta[key], bool) or not isinstance(meta[key], kind):
            raise RunFormatError(f"{folder}: meta.json {key} has the wrong type ({meta[key]!r})")
    for item in meta["abnormal"]:
        if not (isinstance(item, dict) and "id" in item and isinstance(item.get("switch_step"), int | None)):
            raise RunFormatError(f"{folder}: meta.json abnormal entry {item!r} needs an id and a switch_step")
    # the numbers the readers compute with (a NaN or a zero gave empty windows or a traceback later)
    for key in ("minutes", "step_s", "lane_width_m"):
        if not (math.isfinite(meta[key]) and meta[key] > 0):
            raise RunFormatError(f"{folder}: meta.json {key} must be a positive number, got {meta[key]!r}")
    if meta["n_rows"] < 0:
        raise RunFormatError(f"{folder}: meta.json n_rows must be >= 0, got {meta['n_rows']!r}")
    if not (-180 <= meta["origin_lon"] <= 180 and -90 <= meta["origin_lat"] <= 90):
        raise RunFormatError(f"{folder}: meta.json origin_lon, origin_lat ({meta['origin_lon']!r}, "
                             f"{meta['origin_lat']!r}) is no longitude, latitude")
    return meta


def _read_trajectories(folder: Path, n_rows: int):
    """trajectories.parquet as a table, checked for every column `Run` needs, without nulls."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    traj_path = folder / "trajectories.parquet"
    try:
        table = pq.read_table(traj_path).unify_dictionaries()
    except (pa.ArrowException, OSError) as exc:  # truncated or not parquet at all
        raise RunFormatError(f"{folder}: trajectories.parquet is not readable ({exc})") from None
    missing = [c for c in _COLUMNS if c not in table.column_names]
    if missing:
        raise RunFormatError(f"{folder}: trajectories.parquet lacks column(s) {', '.join(missing)}")
    for name in _COLUMNS:
        col_type = table.schema.field(name).type
        if name in _DICTIONARY_COLUMNS:
            ok = pa.types.is_dictionary(col_type) or pa.types.is_string(col_type)
        else:
            numeric = (pa.types.is_integer, pa.types.is_floating, pa.types.is_boolean)
            ok = any(test(col_type) for test in numeric)
        if not ok or table.column(name).null_count:
            raise RunFormatError(f"{folder}: trajectories.parquet column {name} has the wrong type "
                                 f"({col_type}) or missing values")
        # a NaN or infinite position made the windows allocate arrays of billions of rows
        if pa.types.is_floating(col_type) and pc.any(pc.invert(pc.is_finite(table.column(name)))).as_py():
            raise RunFormatError(f"{folder}: trajectories.parquet column {name} has a value that is not a "
                                 "finite number")
    if table.num_rows != n_rows:
        raise RunFormatError(f"{folder}: trajectories.parquet has {table.num_rows} rows, meta.json n_rows "
                             f"says {n_rows} (files from different runs?)")
    return table


def load_run(path: str | Path) -> Run:
    """A simulate output folder. Raises CliError (naming --data) when it is not one at all, and
    `RunFormatError` when its files are corrupt, incomplete or disagree."""
    import pyarrow as pa

    path = Path(path)
    meta_path, traj_path = path / "meta.json", path / "trajectories.parquet"
    if not meta_path.is_file() or not traj_path.is_file():
        raise CliError(f"--data: {path} is not a simulate folder (needs meta.json, trajectories.parquet)")
    meta = _read_meta(path)
    table = _read_trajectories(path, meta["n_rows"])

    def dictionary(name: str) -> tuple[np.ndarray, np.ndarray]:
        arr = table.column(name).combine_chunks()
        if not pa.types.is_dictionary(arr.type):  # plain strings (a run written by other tools)
            arr = arr.dictionary_encode()
        return (arr.indices.to_numpy(zero_copy_only=False).astype(np.int32),
                np.asarray(arr.dictionary.to_pylist(), dtype=object))

    def num(name: str) -> np.ndarray:
        return table.column(name).to_numpy()

    vid_code, vehicle_ids = dictionary("vid")
    edge_code, edge_names = dictionary("edge")
    step = num("step")
    if step.size and np.any(np.diff(step) < 0):  # `Run.step_bounds` and the windows rely on the order
        raise RunFormatError(f"{path}: trajectories.parquet rows are not sorted by step")
    # a vehicle's track spans its first to its last step: a step outside the run sized it by billions
    n_steps = round(meta["minutes"] * 60.0 / meta["step_s"])
    if step.size and (step[0] < 0 or step[-1] > n_steps):
        raise RunFormatError(f"{path}: trajectories.parquet steps {step[0]}..{step[-1]} are outside "
                             f"0..{n_steps} (meta.json minutes / step_s)")
    return Run(path=path, meta=meta, step=step, vid_code=vid_code, vehicle_ids=vehicle_ids,
               x_m=num("x_m"), y_m=num("y_m"), lon=num("lon"), lat=num("lat"), speed_mps=num("speed_mps"),
               lane=num("lane"), edge_code=edge_code, edge_names=edge_names, heading_rad=num("heading_rad"),
               kind=num("kind"), switched=num("switched"))


def standard_run(scenario: str, cache_dir: Path = RUN_CACHE, progress: bool = True) -> Path:
    """The scenario's standard run (60 simulated minutes, seed 0, 30 % CAVs), simulated when missing."""
    out = cache_dir / f"{scenario}-seed{STANDARD_SEED}"
    if (out / "meta.json").is_file():
        return out
    world = builtin_world(scenario)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / f".{out.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be making it: wait for it
        if not (out / "meta.json").is_file():
            simulate(world, STANDARD_MINUTES, STANDARD_SEED, out, DEFAULT_CAV_SHARE, progress=progress)
    return out


# ----------------------------------------------------------------------------------------------
# CLI


def run(args) -> int:
    minutes = getattr(args, "minutes", None)
    if minutes is None or minutes <= 0:
        raise CliError(f"--minutes must be positive, got {minutes!r}")
    world = resolve_world(args)
    cav_share = getattr(args, "cav_share", DEFAULT_CAV_SHARE)
    print_notices("simulate", world, cav_share)
    meta = simulate(world, minutes, args.seed, args.out, cav_share)
    c = meta["counts"]
    print(f"{args.out}: {meta['n_rows']} rows, {meta['n_vehicles']} vehicles "
          f"({c['normal']} normal HVs, {c['abnormal']} abnormal, {c['cav']} CAVs), "
          f"{meta['minutes']:g} min simulated")
    return 0


def run_bench(args) -> int:
    minutes = getattr(args, "minutes", None)
    if minutes is None or minutes <= 0:
        raise CliError(f"--minutes must be positive, got {minutes!r}")
    world = resolve_world(args)
    print_notices("bench-sim", world, DEFAULT_CAV_SHARE)
    with tempfile.TemporaryDirectory(prefix="hvwatch-bench-") as tmp:
        t0 = time.perf_counter()
        meta = simulate(world, minutes, args.seed, Path(tmp) / "run", progress=True)
        wall_s = time.perf_counter() - t0
    figures = {
        "scenario": world.name,
        "minutes": minutes,
        "seed": args.seed,
        "steps": meta["n_steps"],
        "vehicle_steps": meta["n_rows"],
        "vehicles": meta["n_vehicles"],
        "wall_s": round(wall_s, 2),
        "steps_per_s": round(meta["n_steps"] / wall_s, 1),
        "vehicle_steps_per_s": round(meta["n_rows"] / wall_s, 1),
        "wall_s_per_simulated_hour": round(wall_s * 60.0 / minutes, 1),
    }
    for key, value in figures.items():
        print(f"{key}: {value}")
    if getattr(args, "json", None):
        write_json(args.json, figures)
    return 0
