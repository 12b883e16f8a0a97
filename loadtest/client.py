"""`hvwatch loadtest`: play the CAVs of a live SUMO simulation (or of a replayed run) against the service.

Every 0.1 s of simulated time every CAV shares its own position and the HVs it perceives
(`loadtest.perception.perceive`, noise of the chosen level, `object_id` = the SUMO vehicle id), as
one `POST /v1/shares` per CAV (bodies built from `api.schemas`), or with `--gateway` as one
`POST /v1/shares:batch` per region group and step (a roadside gateway; one group per replica). The
client subscribes to `WS /v1/alarms` (resuming with `since` after a reconnect), and at the end scores
the alarms against the ground truth with `services.metrics.score_detection` (PROTOCOL §4).

Time. Step i of the run is sent with `t = start_t + i * 0.1`, `start_t` on the service's 10 Hz grid
(`step = round(t * 10)`), so the service's step of sample i is `round(start_t * 10) + i` and every
alarm maps back to a simulation step exactly.

Pacing (`Pacer`):
- `realtime`: open loop. Step i is due at wall time `start_t + i * 0.1` whatever the replies; each
  request records its lateness (actual send - due), so a slow service shows up as lateness and
  latency, never as a silently slower schedule (no coordinated omission). `t` equals the due time.
- `max`: as fast as the service keeps up, step by step: step i + 1 is due the moment every request of
  step i is acknowledged (the service processes a region step when a later step of it arrives, so a
  step must be complete before the next one starts). Simulated time then runs ahead of the wall
  clock: run the service with `HVWATCH_MAX_CLOCK_SKEW_S=0` (skew check off); the load test refuses
  to start against one that checks it (below). Lateness is still measured (time a request waited
  for a free connection).

The service's limits. Before sending, `GET /v1/status` (with the subscriber token) says what the
service accepts (`serving`, `api.schemas.Serving`). A run it would refuse message by message is
refused at start instead, with what to set (exit status 2): `--rate max` against a service that checks
the clock (`max_clock_skew_s` > 0) dates its messages ahead of the server clock, by up to the run's
simulated length, past `max_clock_ahead_s` (before, ~100 % of them came back 422 and the run exited
0). A lane width of the run other than the service's `HVWATCH_LANE_WIDTH_M` (the neighbour
rule's) is a warning. A status that cannot be read (no subscriber token, an older service) is a
warning too, and the run goes on. The run's exit status is 1 when more than half of its requests
failed (the summary shows the first failure's reason) or when none was sent (no CAV on the roads in
the simulated minutes: its figures would read as a clean run).

Measures (`LiveReport`, JSON with `--json`):
- observation-to-alarm latency (`obs_to_alarm_ms`): alarm arrival (client wall clock) minus the time
  the alarm's step was due to leave (its observation time), so a request waiting in the client for a
  free connection counts (no coordinated omission in the latency either); p50/p95/p99/max ms. At
  `max` rate the due time is when the step's sending began (a closed loop: a throughput run, its
  latency is no service-level figure). Also from the send of the last request of that step that
  carried the target (`sent_to_alarm_ms`), and the service's own share: `emitted_ms - obs_ms`.
- requests/s and observations/s over the sending period, HTTP errors by status (4xx/5xx) and
  transport errors (no reply: refused, timed out, dropped) apart.
- alarms: received, unique, `duplicate_ids` (the same alarm id delivered twice), `duplicate_steps`
  (distinct alarm ids for the same (target, step): the service alarmed twice), `lost` (alarms the
  service's stream holds for this run, read back at the end with a fresh subscription from the run's
  start, that the live subscription never delivered; None when the read-back failed), and
  `trimmed_before_read` (hello frames saying alarms after `since` were trimmed before they were read).
- detection: PROTOCOL §4 over this run's HVs: abnormal = switched during the steps sent, normal =
  designated normal with at least `MIN_NORMAL_SAMPLES` rows (as
  `services.errors.detection_vehicle_sets`, no split).

Stopping early. From the CLI, the first Ctrl-C (SIGINT), SIGTERM or SIGHUP (the terminal closed)
stops the sending (or, once it is over, cuts the drain short); the steps sent are then scored and
reported as a shorter run would be (`interrupted` names the signal, `steps` of `steps_planned`), and
the exit status is 130 (143 for SIGTERM, 129 for SIGHUP). One that comes while the report is being
made is only noted (the run was whole). A second signal aborts without a report, but a SIGHUP never
does (a closed terminal sends more than one); after a SIGHUP, stdout and stderr that were the
terminal that hung up write to /dev/null (`detach_hung_up_terminal`).

Rate limits. Messages a 202 batch refused as `rate_limited` (the service's
`HVWATCH_CAV_MAX_MESSAGES_PER_S`) are counted in `rate_limited_messages`; a refused single share is
its HTTP 429. Messages a 202 batch did not store as `conflicts` (a (cav_id, seq) applied before with
other content) or `duplicates` are counted in `conflict_messages` and `duplicate_messages`.

Sequence numbers. Each CAV's seq starts at the client's start time in microseconds, so a second
run against the same service (its replay guards live `HVWATCH_REPLAY_TTL_S`, 120 s) never reuses a
(cav_id, seq) of the first: when every run started at 0, a run soon after another had its batches'
messages refused as conflicts, silently (2,464 then 1,970 alarms instead of 3,016, helper-39). The
detector states of reused vehicle ids still carry over for the forget window (60 s): runs of the
same recording meant to compare want that long between them, or a fresh Redis.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from api.schemas import STEP_HZ, STEP_S, OwnState, SensedObject, ShareBatch, ShareMessage, step_of
from loadtest.replay import StepTruth
from services import heap
from services.errors import MIN_NORMAL_SAMPLES, PERCEPTION_SEED  # the offline protocol's, draw for draw
from services.files import write_json

ALARMS_PATH = "/v1/alarms"
STATUS_PATH = "/v1/status"
SERVING_KEYS = ("max_clock_skew_s", "max_clock_ahead_s", "lane_width_m")  # of `serving` the checks read
LATE_IN_ACK = re.compile(rb'"late_samples":[1-9]')  # an ack (single, or a batch's total) with late samples
FAILED_SHARE_LIMIT = 0.5  # more than this share of the requests failed: the run's exit status is 1
LIVE_MINUTES = 5.0  # simulated minutes of a live run unless --minutes says otherwise
SHARES_PATH = "/v1/shares"
BATCH_PATH = "/v1/shares:batch"


# ---------------------------------------------------------------------------------------------
# pure parts: time mapping, pacing, statistics, alarm bookkeeping


def grid_start_t(now_s: float, lead_s: float = 0.5) -> float:
    """The first instant of the 10 Hz grid at least `lead_s` after `now_s` (unix seconds)."""
    return math.ceil((now_s + lead_s) * STEP_HZ) / STEP_HZ


def share_t(start_t: float, i: int) -> float:
    """Unix time of sample i: exactly on the 10 Hz grid (`round(t * 10)` is `round(start_t*10) + i`)."""
    return round(start_t + i * STEP_S, 1)


def grid_step(t: float) -> int:
    """The service's 10 Hz grid step of a share time (`api.schemas.step_of`: one definition)."""
    return step_of(t)


DRAIN_PROBES = 32  # targets of the last step polled until processed (one per request, the first ones)


class Pacer:
    """When step i is due, for `rate` realtime (fixed schedule) or max (after the previous step's acks)."""

    def __init__(self, rate: str, start_wall_s: float) -> None:
        if rate not in ("realtime", "max"):
            raise ValueError(f"rate must be 'realtime' or 'max', got {rate!r}")
        self.rate = rate
        self.start_wall_s = start_wall_s

    def due_wall_s(self, i: int, previous_done_wall_s: float | None) -> float:
        if self.rate == "realtime":
            return self.start_wall_s + i * STEP_S
        return self.start_wall_s if previous_done_wall_s is None else previous_done_wall_s

    @property
    def waits_for_acks(self) -> bool:
        return self.rate == "max"


def latency_summary_ms(values_s: Iterable[float] | np.ndarray) -> dict[str, float | int | None]:
    """n, mean, p50, p95, p99, max of durations given in seconds, reported in milliseconds."""
    v = np.asarray(list(values_s) if not isinstance(values_s, np.ndarray) else values_s, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean_ms": None, "p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
    p50, p95, p99 = np.percentile(v, [50, 95, 99]) * 1e3
    return {"n": int(v.size), "mean_ms": round(float(v.mean() * 1e3), 3), "p50_ms": round(float(p50), 3),
            "p95_ms": round(float(p95), 3), "p99_ms": round(float(p99), 3),
            "max_ms": round(float(v.max() * 1e3), 3)}


@dataclass
class ReceivedAlarm:
    alarm_id: str
    target_id: str
    grid_step: int
    arrival_wall_s: float
    obs_ms: int
    emitted_ms: int
    threshold: float
    detector: str


class AlarmLog:
    """Alarms as delivered: keeps the first delivery of each id, counts repeated ids and repeated steps."""

    def __init__(self) -> None:
        self.by_id: dict[str, ReceivedAlarm] = {}
        self.deliveries = 0
        self.duplicate_ids = 0
        self.last_id: str | None = None

    def add(self, alarm: ReceivedAlarm) -> None:
        self.deliveries += 1
        if alarm.alarm_id in self.by_id:
            self.duplicate_ids += 1
            return
        self.by_id[alarm.alarm_id] = alarm
        if self.last_id is None or stream_id_key(alarm.alarm_id) > stream_id_key(self.last_id):
            self.last_id = alarm.alarm_id

    def unique(self) -> list[ReceivedAlarm]:
        return sorted(self.by_id.values(), key=lambda a: stream_id_key(a.alarm_id))

    def duplicate_steps(self) -> int:
        """Distinct alarm ids for one (target, step): the service published the same alarm twice."""
        counts = Counter((a.target_id, a.grid_step) for a in self.by_id.values())
        return int(sum(c - 1 for c in counts.values() if c > 1))


def stream_id_key(alarm_id: str) -> tuple[int, int]:
    """Order of Redis stream ids 'ms-seq'."""
    ms, _, seq = alarm_id.partition("-")
    return int(ms), int(seq or 0)


def _payload(text: str | bytes) -> dict | None:
    """A frame's JSON object, None for anything else."""
    try:
        payload = json.loads(text)
    except (TypeError, ValueError):
        return None
    return payload if isinstance(payload, dict) else None


def _is_gap(payload: dict | None) -> bool:
    return payload is not None and payload.get("type") == "hello" and payload.get("gap") is True


def _alarm_of(payload: dict | None, arrival_wall_s: float) -> ReceivedAlarm | None:
    """An `api.schemas.Alarm` frame's object -> ReceivedAlarm; None for frames that are not alarms."""
    from api.schemas import Alarm

    if payload is None or "target_id" not in payload:
        return None
    a = Alarm.model_validate(payload)
    return ReceivedAlarm(alarm_id=a.id, target_id=a.target_id, grid_step=a.step,
                         arrival_wall_s=arrival_wall_s, obs_ms=a.obs_ms, emitted_ms=a.emitted_ms,
                         threshold=a.threshold, detector=a.detector)


def read_frame(text: str | bytes, arrival_wall_s: float, raw: RawRun) -> ReceivedAlarm | None:
    """One received frame, decoded once: a hello's trimmed gap is counted in `raw`, an alarm returned."""
    payload = _payload(text)
    raw.alarm_gaps += _is_gap(payload)
    return _alarm_of(payload, arrival_wall_s)


class ObservationClock:
    """Per (step, target): the send time of the last request of that step that carried the target."""

    def __init__(self) -> None:
        self._by_step: dict[int, dict[str, float]] = defaultdict(dict)

    def record(self, i: int, targets: Iterable[str], sent_wall_s: float) -> None:
        d = self._by_step[i]
        for t in targets:
            if d.get(t, -math.inf) < sent_wall_s:
                d[t] = sent_wall_s

    def sent_at(self, i: int, target: str) -> float | None:
        return self._by_step.get(i, {}).get(target)


def scoring_population(row_counts: dict[str, int], switch_steps: dict[str, int],
                       kinds: dict[str, int]) -> dict[str, int | None]:
    """Scored HVs: switched abnormal HVs -> switch step, normal HVs with enough rows -> None.

    As `services.errors.detection_vehicle_sets`: normal means designated normal (kind 0). An HV
    designated abnormal that did not switch within the steps sent (a run cut short, or one ending
    before its switch point) is neither, and not scored."""
    out: dict[str, int | None] = {}
    for vid, n_rows in row_counts.items():
        if vid in switch_steps:
            out[vid] = int(switch_steps[vid])
        elif kinds.get(vid, 0) == 0 and n_rows >= MIN_NORMAL_SAMPLES:
            out[vid] = None
    return out


# ---------------------------------------------------------------------------------------------
# messages


@dataclass
class OutgoingRequest:
    path: str
    body: bytes
    targets: tuple[str, ...]  # HV object ids it carries (for the observation clock)
    n_observations: int       # own position + sensed objects


def truth_from_snapshot(snap: Any) -> StepTruth:
    """A live `loadtest.simulate.Snapshot` as a `StepTruth`, rows sorted by vehicle id.

    The row order is the recorded run's (trajectories are sorted by (step, vid)), so the perception
    noise drawn live is the noise `observe_run` draws offline for the same run and seed.
    """
    vid = snap.vid
    order = np.argsort(vid.astype(str), kind="stable")
    edge = snap.edge
    return StepTruth(step=int(snap.step), vid=vid[order], x_m=snap.x_m[order], y_m=snap.y_m[order],
                     lon=snap.lon[order], lat=snap.lat[order], speed_mps=snap.speed_mps[order],
                     lane=snap.lane[order], edge=edge[order], heading_rad=snap.heading_rad[order],
                     kind=snap.kind[order], switched=snap.switched[order])


class MessageBuilder:
    """Per step: perception on the ground truth, then one ShareMessage per CAV (bodies from api.schemas)."""

    def __init__(self, noise_level: int, origin_lon: float, origin_lat: float, gateway: bool,
                 group_of: Callable[[str], str] | None = None, seed: int = PERCEPTION_SEED,
                 max_batch_messages: int = 5000) -> None:
        from loadtest.perception import NOISE_LEVELS_M, PerceptionParams

        self.params = PerceptionParams(noise_level=noise_level, share=True)
        # observe_run's stream: default_rng([seed, noise_level, 7]) drawn step after step
        self.rng = np.random.default_rng([seed, noise_level, 7])
        self.sd_m = float(NOISE_LEVELS_M[noise_level][1])
        self.origin_lon, self.origin_lat = origin_lon, origin_lat
        self.gateway = gateway
        self.group_of = group_of or (lambda vid: "all")
        self.max_batch_messages = max_batch_messages
        first_seq = time.time_ns() // 1000  # module docstring, "Sequence numbers"
        self.seq: dict[str, int] = defaultdict(lambda: first_seq)

    def build(self, truth: StepTruth, t: float) -> list[OutgoingRequest]:
        from loadtest.perception import perceive
        from services.geo import local_m_to_lonlat

        obs = perceive(truth, self.params, self.rng)
        is_cav = truth.is_cav
        hv_report = ~is_cav[obs.target] & (obs.observer != obs.target)
        observer, target = obs.observer[hv_report], obs.target[hv_report]
        rep_lon, rep_lat = local_m_to_lonlat(obs.x_m[hv_report], obs.y_m[hv_report],
                                             self.origin_lon, self.origin_lat)
        order = np.argsort(observer, kind="stable")
        observer, target, rep_lon, rep_lat = observer[order], target[order], rep_lon[order], rep_lat[order]
        cav_rows = np.flatnonzero(is_cav)
        lo = np.searchsorted(observer, cav_rows, side="left").tolist()
        hi = np.searchsorted(observer, cav_rows, side="right").tolist()
        vid = truth.vid.tolist()
        target_ids = [vid[j] for j in target.tolist()]
        rep_lat_l, rep_lon_l = rep_lat.tolist(), rep_lon.tolist()
        lon, lat = truth.lon.tolist(), truth.lat.tolist()
        sd = self.sd_m
        # Plain dicts keyed by the schema's own field names (checked in `_wire_keys`), serialised by orjson:
        # pydantic models per object cost ~20 us each, too slow for thousands of targets at 10 Hz.
        # One message per step is validated against `api.schemas.ShareMessage` below.
        messages: list[tuple[str, dict, tuple[str, ...]]] = []
        for row, a, b in zip(cav_rows.tolist(), lo, hi, strict=True):
            cav_id = vid[row]
            ids = tuple(target_ids[a:b])
            sensed = [{K_OBJECT_ID: oid, K_LAT: la, K_LON: lo_, K_SD: sd}
                      for oid, la, lo_ in zip(ids, rep_lat_l[a:b], rep_lon_l[a:b], strict=True)]
            seq = self.seq[cav_id]
            self.seq[cav_id] = seq + 1
            msg = {K_CAV_ID: cav_id, K_SEQ: seq, K_T: t, K_OWN: {K_LAT: lat[row], K_LON: lon[row]},
                   K_SENSED: sensed}
            messages.append((cav_id, msg, ids))
        if messages:
            ShareMessage.model_validate(messages[0][1])
        out: list[OutgoingRequest] = []
        if not self.gateway:
            for _cav, msg, ids in messages:
                out.append(OutgoingRequest(SHARES_PATH, orjson.dumps(msg), ids, 1 + len(ids)))
            return out
        groups: dict[str, list[tuple[dict, tuple[str, ...]]]] = defaultdict(list)
        for cav_id, msg, ids in messages:
            groups[self.group_of(cav_id)].append((msg, ids))
        for _g, items in sorted(groups.items()):
            for c in range(0, len(items), self.max_batch_messages):
                chunk = items[c:c + self.max_batch_messages]
                body = orjson.dumps({K_MESSAGES: [m for m, _ in chunk]})
                ids = tuple(i for _, ids_ in chunk for i in ids_)
                out.append(OutgoingRequest(BATCH_PATH, body, ids, sum(1 + len(ids_) for _, ids_ in chunk)))
        return out


def _wire_keys() -> tuple[str, ...]:
    """The field names the builder writes, each checked against the api.schemas model it belongs to."""
    names = {ShareMessage: ("cav_id", "seq", "t", "own", "sensed"), OwnState: ("lat", "lon"),
             SensedObject: ("object_id", "lat", "lon", "sd_m"), ShareBatch: ("messages",)}
    for model, fields in names.items():
        missing = [f for f in fields if f not in model.model_fields]
        if missing:
            raise RuntimeError(f"api.schemas.{model.__name__} lacks {missing}: update loadtest.client")
    return ("cav_id", "seq", "t", "own", "sensed", "lat", "lon", "object_id", "sd_m", "messages")


K_CAV_ID, K_SEQ, K_T, K_OWN, K_SENSED, K_LAT, K_LON, K_OBJECT_ID, K_SD, K_MESSAGES = _wire_keys()


def replica_group(vehicle_id: str) -> str:
    """Gateway group of a replayed vehicle: its replica (one gateway per replica)."""
    head, sep, _ = vehicle_id.partition("-")
    return head if sep else "all"


# ---------------------------------------------------------------------------------------------
# the run


@dataclass
class LoadConfig:
    url: str = "http://127.0.0.1:8000"
    cav_token: str | None = None
    sub_token: str | None = None
    rate: str = "max"
    noise_level: int = 0
    gateway: bool = False
    connections: int = 32
    drain_timeout_s: float = 30.0
    quiet_s: float = 1.0
    progress: bool = True
    request_timeout_s: float = 30.0
    # called with each step's index i as it is due, and with n (the steps sent) once every request is
    # done: a benchmark brackets its CPU readings with it (`loadtest.bench_e2e`)
    on_step: Callable[[int], None] | None = None


@dataclass
class StepSource:
    """What the driver needs from a world: steps of ground truth, the geo origin, and ground truth."""

    steps: Iterable[StepTruth]
    n_steps: int
    origin_lon: float
    origin_lat: float
    switch_steps: Callable[[], dict[str, int]]  # vid -> switch step, asked after the run
    group_of: Callable[[str], str] | None = None
    description: dict[str, Any] = field(default_factory=dict)
    lane_width_m: float | None = None  # the roads' lane width, checked against the service's
    close: Callable[[], None] | None = None  # ends what the source holds (a live run's libsumo)


@dataclass
class RawRun:
    """Everything measured during a run, before it is summarised."""

    start_t: float
    first_sim_step: int
    n_steps_sent: int
    sim_steps: list[int]
    req_due: list[float] = field(default_factory=list)
    req_sent: list[float] = field(default_factory=list)
    req_done: list[float] = field(default_factory=list)
    req_status: list[int] = field(default_factory=list)  # 0: transport error
    req_obs: list[int] = field(default_factory=list)
    step_due: list[float] = field(default_factory=list)  # when step i was due to leave (its observation time)
    transport_errors: Counter = field(default_factory=Counter)
    error_samples: list[str] = field(default_factory=list)
    alarms: AlarmLog = field(default_factory=AlarmLog)
    replayed_alarms: dict[str, ReceivedAlarm] = field(default_factory=dict)
    read_back_ok: bool = True
    alarm_gaps: int = 0  # hello frames saying alarms after `since` were trimmed before we read them
    ws_connects: int = 0
    fatal: str | None = None  # a refusal that makes the run meaningless (bad token)
    ws_closes: list[str] = field(default_factory=list)
    clock: ObservationClock = field(default_factory=ObservationClock)
    row_counts: Counter = field(default_factory=Counter)
    hv_ids: set[str] = field(default_factory=set)
    kinds: dict[str, int] = field(default_factory=dict)
    drained: bool = False
    drain_s: float = 0.0
    send_wall_s: float = 0.0
    interrupted: str | None = None  # the signal that cut the run short
    rate_limited: int = 0  # messages a 202 batch refused (`rate_limited`): sent, not stored
    conflicts: int = 0  # messages a 202 batch did not store: (cav_id, seq) used before, other content
    duplicates: int = 0  # messages a 202 batch had stored before (a retry)
    late_samples: int = 0  # samples the service stored after their step's detection (`ShareAck`)


def _ws_url(http_url: str, since: str | None) -> str:
    from urllib.parse import urlencode

    base = http_url.rstrip("/")
    if base.startswith("https://"):
        base = "wss://" + base[len("https://"):]
    elif base.startswith("http://"):
        base = "ws://" + base[len("http://"):]
    return base + ALARMS_PATH + (("?" + urlencode({"since": since})) if since else "")


def _ws_headers(token: str | None) -> dict[str, str]:
    """The subscriber token in a header, not the URL (access logs keep URLs; a service may refuse it
    there, `HVWATCH_WS_QUERY_TOKEN=0`)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


async def _subscribe(cfg: LoadConfig, raw: RawRun, connected: asyncio.Event, stop: asyncio.Event,
                     since: str) -> None:
    """Collect alarms until `stop`; on a dropped connection, reconnect with `since` = last id seen."""
    import websockets

    while not stop.is_set():
        resume = raw.alarms.last_id or since
        try:
            async with websockets.connect(_ws_url(cfg.url, resume), max_queue=None,
                                          additional_headers=_ws_headers(cfg.sub_token),
                                          open_timeout=10, ping_interval=20) as ws:
                raw.ws_connects += 1
                if not connected.is_set():
                    # the service's hello frame, or its refusal (a close: raised by recv)
                    try:
                        first = await asyncio.wait_for(ws.recv(), timeout=10)
                    except websockets.ConnectionClosed as exc:
                        code = exc.rcvd.code if exc.rcvd is not None else None
                        if code in (4401, 4403):
                            raw.fatal = (f"--sub-token: the alarm subscription was refused "
                                         f"({code}: {exc.rcvd.reason})")
                            connected.set()
                            return
                        raise
                    alarm = read_frame(first, time.time(), raw)
                    if alarm is not None:
                        raw.alarms.add(alarm)
                connected.set()
                while not stop.is_set():
                    recv = asyncio.ensure_future(ws.recv())
                    stopper = asyncio.ensure_future(stop.wait())
                    done, _ = await asyncio.wait({recv, stopper}, return_when=asyncio.FIRST_COMPLETED)
                    if recv not in done:
                        recv.cancel()
                        with contextlib.suppress(asyncio.CancelledError, Exception):
                            await recv
                        break
                    stopper.cancel()
                    alarm = read_frame(recv.result(), time.time(), raw)  # a reconnect's hello counts too
                    if alarm is not None:
                        raw.alarms.add(alarm)
        except (TimeoutError, OSError) as exc:
            raw.ws_closes.append(f"{type(exc).__name__}: {exc}")
            if not connected.is_set() and raw.ws_connects == 0 and len(raw.ws_closes) > 20:
                raise
            await asyncio.sleep(0.2)
        except Exception as exc:  # websockets' ConnectionClosed and friends: resume
            raw.ws_closes.append(f"{type(exc).__name__}: {exc}")
            await asyncio.sleep(0.2)


async def _read_back_alarms(cfg: LoadConfig, since: str, raw: RawRun, idle_s: float = 1.0,
                            timeout_s: float = 30.0) -> dict[str, ReceivedAlarm]:
    """Every alarm the service's stream holds after `since`: a fresh subscription read until idle."""
    import websockets

    out: dict[str, ReceivedAlarm] = {}
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(_ws_url(cfg.url, since), max_queue=None,
                                  additional_headers=_ws_headers(cfg.sub_token)) as ws:
        while time.monotonic() < deadline:
            try:
                text = await asyncio.wait_for(ws.recv(), timeout=idle_s)
            except TimeoutError:
                break
            alarm = read_frame(text, time.time(), raw)
            if alarm is not None:
                out[alarm.alarm_id] = alarm
    return out


@dataclass
class PreparedStep:
    """One step ready to send: its simulation step, the HVs present (for scoring) and the requests."""

    sim_step: int
    hv_ids: list[str]
    hv_kinds: list[int]
    requests: list[OutgoingRequest]


@dataclass
class Timeline:
    """`start_t`: unix time of sample 0 on the 10 Hz grid, fixed when the first step is built."""

    start_t: float | None = None


def prepare_steps(source: StepSource, builder: MessageBuilder, timeline: Timeline) -> Iterator[PreparedStep]:
    """Perception and bodies step by step (lazily: a live simulation advances as the client sends)."""
    for i, truth in enumerate(source.steps):
        if timeline.start_t is None:
            timeline.start_t = grid_start_t(time.time(), lead_s=0.3)
        hv = truth.kind != 2
        yield PreparedStep(truth.step, truth.vid[hv].tolist(), truth.kind[hv].tolist(),
                           builder.build(truth, share_t(timeline.start_t, i)))


def _say(message: str) -> None:
    """One line on stderr, written straight to the descriptor: a signal handler may run while the
    main thread is inside a write to sys.stderr (the progress bar), where print would raise."""
    with contextlib.suppress(OSError):
        os.write(2, (message + "\n").encode())


LOADTEST_NOTICES = {  # what the first signal does, by phase of a load test
    "sending": "stopping; the steps sent so far are drained, scored and reported",
    "draining": "the drain is cut short; the steps sent are scored and reported",
    "reporting": "finishing the report first",
}


def exit_status(signal_name: str) -> int:
    """The status of a run a signal cut short, as the shell reports one the signal killed (130, 143, 129)."""
    import signal

    return 128 + signal.Signals[signal_name]


def detach_hung_up_terminal() -> None:
    """Point stdout and stderr at /dev/null where they are a terminal that hung up (the SIGHUP of a
    closed terminal window or a dropped ssh session): every write there fails with EIO, so the summary
    printed beside the report, a progress line or the exit's flush would end the run with a traceback
    instead of its report. A terminal still there (a `kill -HUP`), a file or a pipe is kept."""
    import errno
    import termios

    for fd in (1, 2):
        try:
            termios.tcgetattr(fd)
        except termios.error as exc:
            # a hung-up terminal answers EIO; a file or a pipe ENOTTY, a closed descriptor EBADF
            if exc.args[0] != errno.EIO:
                continue
        else:
            continue  # the terminal is still there
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, fd)
        finally:
            os.close(devnull)


@dataclass
class StopRequest:
    """The SIGINT, SIGTERM and SIGHUP of one CLI run, counted over all its phases: the first sets
    `requested` (and, in phase "draining", `drain_cut`) and says what it does (`notices[phase]`); the
    second aborts as the signal would. A load test's first stops the sending, cuts the drain short or,
    while the report is made, is only noted; bench-e2e's ends its ramp after the level being run.
    SIGHUP (the terminal closed) acts as SIGTERM but never aborts: a closed terminal sends it twice
    (the shell passes its own on to its jobs, and the kernel sends the foreground job another when
    the shell exits), and nobody is left at the terminal to ask for an abort; it also points the
    hung-up terminal's stdout and stderr at /dev/null (`detach_hung_up_terminal`).
    `python_handlers` installs it for the whole run, `loop_handlers` inside an event loop (asyncio's
    own signal handling would else replace it)."""

    program: str = "loadtest"
    notices: dict[str, str] = field(default_factory=lambda: dict(LOADTEST_NOTICES))
    signal: str | None = None  # the first signal's name
    count: int = 0
    phase: str = "sending"
    # unbound to a loop until awaited: set outside one (a signal before it starts) holds
    requested: asyncio.Event = field(default_factory=asyncio.Event)
    drain_cut: asyncio.Event = field(default_factory=asyncio.Event)

    def on_signal(self, signum: int) -> None:
        import signal

        if signum == signal.SIGHUP:
            detach_hung_up_terminal()
            if self.count:  # the same closed terminal again, or one closed after a Ctrl-C: no abort
                return
        self.count += 1
        if self.count > 1:
            raise KeyboardInterrupt if signum == signal.SIGINT else SystemExit(128 + signum)
        self.signal = signal.Signals(signum).name
        self.requested.set()
        if self.phase == "draining":
            self.drain_cut.set()
        _say(f"{self.program}: {self.signal}: {self.notices[self.phase]} (again to abort)")

    @staticmethod
    def _caught() -> list[int]:
        """SIGINT, SIGTERM and SIGHUP, but one that whoever started us ignores (a script's background
        job, `nohup`)."""
        import signal

        return [sig for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
                if signal.getsignal(sig) is not signal.SIG_IGN]

    @contextlib.contextmanager
    def python_handlers(self) -> Iterator[StopRequest]:
        """While open: the signals come here (outside an event loop; main thread only)."""
        import signal
        import threading

        caught = self._caught() if threading.current_thread() is threading.main_thread() else []
        previous = {sig: signal.signal(sig, lambda signum, _frame: self.on_signal(signum)) for sig in caught}
        try:
            yield self
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @contextlib.contextmanager
    def loop_handlers(self) -> Iterator[StopRequest]:
        """While open, in the running event loop: the signals come here as loop callbacks (the
        loop's own handling would else replace ours)."""
        import signal

        loop = asyncio.get_running_loop()
        previous = {sig: signal.getsignal(sig) for sig in self._caught()}
        for sig in previous:
            loop.add_signal_handler(sig, self.on_signal, sig)
        try:
            yield self
        finally:
            for sig, handler in previous.items():
                loop.remove_signal_handler(sig)
                signal.signal(sig, handler)  # the loop leaves the default, not the handler before it


async def _drive(cfg: LoadConfig, steps: Iterable[PreparedStep], n_steps: int, timeline: Timeline,
                 signals: StopRequest | None = None) -> RawRun:
    """`_send_and_collect` with this process's heap frozen meanwhile (`services.heap`): a full
    collection of the prepared steps would stall the sending and the alarm clock for tens of ms."""
    with heap.frozen_heap(), signals.loop_handlers() if signals else contextlib.nullcontext():
        return await _send_and_collect(cfg, steps, n_steps, timeline, signals or StopRequest())


async def _send_and_collect(cfg: LoadConfig, steps: Iterable[PreparedStep], n_steps: int,
                            timeline: Timeline, interrupt: StopRequest) -> RawRun:
    """Send the steps on the pacer's schedule while subscribed to alarms; drain; read the stream back.

    HTTP through aiohttp: its client costs about a tenth of httpx's CPU per request (0.09 against
    1.3 ms for a 15 kB body, measured here), and the client shares the machine with the service it
    measures, so its own overhead would show in the service's latency.
    """
    import aiohttp
    from tqdm import tqdm

    headers = {"content-type": "application/json"}
    if cfg.cav_token:
        headers["authorization"] = f"Bearer {cfg.cav_token}"
    raw = RawRun(start_t=math.nan, first_sim_step=-1, n_steps_sent=0, sim_steps=[])
    since = f"{int(time.time() * 1000) - 1}-0"  # the stream position just before this run
    stop = asyncio.Event()
    connected = asyncio.Event()
    sub = asyncio.create_task(_subscribe(cfg, raw, connected, stop, since))
    try:
        await asyncio.wait_for(connected.wait(), timeout=15)
    except TimeoutError:
        stop.set()
        sub.cancel()
        raise RuntimeError(f"could not subscribe to {_ws_url(cfg.url, None)}: "
                           f"{raw.ws_closes[-1] if raw.ws_closes else 'timeout'}") from None
    if raw.fatal:
        raise RuntimeError(raw.fatal)
    base_url = cfg.url.rstrip("/")
    semaphore = asyncio.Semaphore(cfg.connections)
    pending: set[asyncio.Task] = set()
    last_targets: tuple[str, ...] = ()

    async def post(http: aiohttp.ClientSession, req: OutgoingRequest, i: int, due: float) -> None:
        async with semaphore:
            sent = time.time()
            raw.clock.record(i, req.targets, sent)
            try:
                async with http.post(base_url + req.path, data=req.body) as resp:
                    status = resp.status
                    reply = await resp.read()  # read to the end: the connection goes back to the pool
                if status != 202 and len(raw.error_samples) < 10:
                    raw.error_samples.append(f"{status}: {reply[:300].decode(errors='replace')}")
                elif status == 202 and (LATE_IN_ACK.search(reply) or (
                        reply.startswith(b'{"accepted":')
                        and b'"duplicates":0,"conflicts":0,"rate_limited":0,' not in reply)):
                    # a batch stored all but these, or samples came after their step's detection
                    # (api.schemas.BatchAck, ShareAck: the bytes tests spare the parse of a clean reply)
                    ack = orjson.loads(reply)
                    raw.rate_limited += int(ack.get("rate_limited", 0))
                    raw.conflicts += int(ack.get("conflicts", 0))
                    raw.duplicates += int(ack.get("duplicates", 0))
                    raw.late_samples += int(ack.get("late_samples", 0))
            except Exception as exc:  # noqa: BLE001 - any failure is a failed request, counted, never lost
                status = 0
                raw.transport_errors[type(exc).__name__] += 1
                if len(raw.error_samples) < 10:
                    raw.error_samples.append(f"{type(exc).__name__}: {exc}")
            raw.req_due.append(due)
            raw.req_sent.append(sent)
            raw.req_done.append(time.time())
            raw.req_status.append(status)
            raw.req_obs.append(req.n_observations)

    pacer: Pacer | None = None
    t_send0 = time.time()
    connector = aiohttp.TCPConnector(limit=cfg.connections)
    async with aiohttp.ClientSession(headers=headers, connector=connector,
                                     timeout=aiohttp.ClientTimeout(total=cfg.request_timeout_s)) as http:
        bar = tqdm(total=n_steps, unit="step", desc="loadtest", disable=not cfg.progress, mininterval=1.0)
        previous_done: float | None = None
        for i, prepared in enumerate(steps):
            if pacer is None:
                assert timeline.start_t is not None
                raw.start_t = timeline.start_t
                raw.first_sim_step = prepared.sim_step
                # realtime: sample i is due when its t comes (or now, for steps built ahead of time)
                pacer = Pacer(cfg.rate, max(timeline.start_t, time.time()))
                t_send0 = time.time()
            due = pacer.due_wall_s(i, previous_done)
            delay = due - time.time()
            if delay > 0 and not interrupt.requested.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(interrupt.requested.wait(), timeout=delay)
            if interrupt.requested.is_set():  # this step is not sent, nor counted
                break
            raw.sim_steps.append(prepared.sim_step)
            for v, k in zip(prepared.hv_ids, prepared.hv_kinds, strict=True):
                raw.row_counts[v] += 1
                raw.kinds[v] = k
            requests = prepared.requests
            raw.step_due.append(due)
            if cfg.on_step is not None:
                cfg.on_step(i)
            step_tasks = [asyncio.create_task(post(http, r, i, due)) for r in requests]
            if requests:
                # one target of each request (a replica's gateway, or a CAV), not the first few by
                # name (all of one replica): the drain check then covers the regions of every sender
                last_targets = tuple(dict.fromkeys(min(r.targets) for r in requests if r.targets))
            if pacer.waits_for_acks:
                if step_tasks:
                    await asyncio.gather(*step_tasks)
                previous_done = time.time()
            else:
                pending.update(step_tasks)
                for task in step_tasks:
                    task.add_done_callback(pending.discard)
                await asyncio.sleep(0)
            raw.n_steps_sent = i + 1
            bar.update(1)
            refused = [c for c in raw.req_status[:50] if c in (401, 403)]
            if refused:  # every request would be refused: stop at once with the reason
                stop.set()
                raise RuntimeError(f"--token: the service refused the CAV token (HTTP {refused[0]})")
        bar.close()
        if pending:
            await asyncio.gather(*list(pending))
        if cfg.on_step is not None:
            cfg.on_step(raw.n_steps_sent)
        raw.send_wall_s = time.time() - t_send0
        # drain: the service has processed the last step when targets of that step report it
        interrupt.phase = "draining"
        t_drain = time.time()
        if raw.n_steps_sent:
            last_step = grid_step(share_t(raw.start_t, raw.n_steps_sent - 1))
            raw.drained = await _wait_processed(http, base_url, cfg, last_targets[:DRAIN_PROBES], last_step,
                                                stop=interrupt.drain_cut)
        # then let alarms in flight arrive: quiet for `quiet_s` (a signal meanwhile cuts it short)
        seen = -1
        while (time.time() - t_drain < cfg.drain_timeout_s and seen != raw.alarms.deliveries
               and not interrupt.drain_cut.is_set()):
            seen = raw.alarms.deliveries
            await asyncio.sleep(cfg.quiet_s)
        raw.drain_s = time.time() - t_drain
    stop.set()
    with contextlib.suppress(Exception):
        await asyncio.wait_for(sub, timeout=5)
    try:
        raw.replayed_alarms = await _read_back_alarms(cfg, since, raw)
    except Exception as exc:  # noqa: BLE001 - reported, the run's figures still stand
        raw.read_back_ok = False  # lost alarms unknown, not zero
        raw.ws_closes.append(f"read-back failed: {type(exc).__name__}: {exc}")
    raw.interrupted = interrupt.signal  # in any phase up to here: the run was cut short
    return raw


async def _wait_processed(http: Any, base_url: str, cfg: LoadConfig, targets: tuple[str, ...],
                          last_grid_step: int, stop: asyncio.Event) -> bool:
    """Poll GET /v1/targets/{id} until the given targets were processed at the last step (or timeout,
    or `stop`)."""
    if not targets:
        return True
    headers = {"authorization": f"Bearer {cfg.sub_token}"} if cfg.sub_token else {}
    deadline = time.time() + cfg.drain_timeout_s
    remaining = set(targets)
    while remaining and time.time() < deadline and not stop.is_set():
        for target in list(remaining):
            try:
                async with http.get(f"{base_url}/v1/targets/{target}", headers=headers) as resp:
                    status = resp.status
                    body = orjson.loads(await resp.read()) if status == 200 else {}
            except Exception:  # noqa: BLE001 - keep polling until the deadline
                continue
            if status == 200 and int(body.get("step", -1)) >= last_grid_step:
                remaining.discard(target)
        if remaining:
            await asyncio.sleep(0.1)
    return not remaining


# ---------------------------------------------------------------------------------------------
# summary


def summarise(raw: RawRun, source: StepSource, cfg: LoadConfig) -> dict[str, Any]:
    from services.metrics import score_detection
    from services.settings import load_settings

    start_step = grid_step(raw.start_t)
    sim_of_index = np.asarray(raw.sim_steps, dtype=np.int64)
    sent = np.asarray(raw.req_sent)
    done = np.asarray(raw.req_done)
    status = np.asarray(raw.req_status, dtype=np.int64)
    lateness = sent - np.asarray(raw.req_due)
    window_s = float(done.max() - sent.min()) if sent.size else 0.0
    alarms = raw.alarms.unique()
    latencies, sent_latencies, server_latencies, pairs = [], [], [], []
    out_of_run = 0
    for a in alarms:
        i = a.grid_step - start_step
        if not 0 <= i < raw.n_steps_sent:
            out_of_run += 1
            continue
        pairs.append((a.target_id, int(sim_of_index[i])))
        # from when the observation was due to leave the CAV: a request waiting for a connection
        # in the client is latency too (measured from the send, it would be coordinated omission)
        latencies.append(a.arrival_wall_s - raw.step_due[i])
        sent_at = raw.clock.sent_at(i, a.target_id)
        if sent_at is not None:
            sent_latencies.append(a.arrival_wall_s - sent_at)
        server_latencies.append((a.emitted_ms - a.obs_ms) / 1e3)
    ours = {aid for aid, a in raw.replayed_alarms.items() if 0 <= a.grid_step - start_step < raw.n_steps_sent}
    lost = sorted(ours - set(raw.alarms.by_id))
    # switches after the last step sent (a run cut short) cannot be detected in it: not scored
    last_sim_step = raw.sim_steps[-1] if raw.sim_steps else -1
    switches = {v: s for v, s in source.switch_steps().items() if s <= last_sim_step}
    population = scoring_population(dict(raw.row_counts), switches, raw.kinds)
    settings = load_settings()
    threshold = alarms[0].threshold if alarms else float("nan")
    detection = score_detection(pairs, population, alpha=settings.alpha, threshold=threshold)
    # status 0 is a transport error, counted in transport_errors (not twice)
    failed = status[(status != 202) & (status != 0)]
    http_errors = {str(s): int(c) for s, c in sorted(Counter(failed.tolist()).items())}
    report = {
        "world": source.description,
        "rate": cfg.rate,
        "mode": "gateway" if cfg.gateway else "per-cav",
        "noise_level": cfg.noise_level,
        "url": cfg.url,
        "steps": raw.n_steps_sent,
        "steps_planned": source.n_steps,
        # the signal that stopped the sending early (the figures are of the steps sent), or None
        "interrupted": raw.interrupted,
        "simulated_s": round(raw.n_steps_sent * STEP_S, 1),
        "send_wall_s": round(raw.send_wall_s, 3),
        "speedup_vs_realtime": (round(raw.n_steps_sent * STEP_S / raw.send_wall_s, 2)
                                if raw.send_wall_s else None),
        "hvs": len(raw.row_counts),
        "requests": int(status.size),
        "observations": int(np.sum(raw.req_obs)) if raw.req_obs else 0,
        "requests_per_s": round(status.size / window_s, 1) if window_s else None,
        "observations_per_s": round(float(np.sum(raw.req_obs)) / window_s, 1) if window_s else None,
        "http_errors": http_errors,
        "rate_limited_messages": raw.rate_limited,
        "conflict_messages": raw.conflicts,
        "duplicate_messages": raw.duplicates,
        "late_samples": raw.late_samples,
        "transport_errors": dict(raw.transport_errors),
        "error_samples": raw.error_samples,
        "lateness_ms": latency_summary_ms(lateness),
        "request_ms": latency_summary_ms(done - sent),
        "obs_to_alarm_ms": latency_summary_ms(np.asarray(latencies)),
        "sent_to_alarm_ms": latency_summary_ms(np.asarray(sent_latencies)),
        "service_obs_to_emit_ms": latency_summary_ms(np.asarray(server_latencies)),
        "alarms": {
            "deliveries": raw.alarms.deliveries,
            "unique": len(alarms),
            "outside_run": out_of_run,
            "duplicate_ids": raw.alarms.duplicate_ids,
            "duplicate_steps": raw.alarms.duplicate_steps(),
            "in_stream": len(ours),
            # None: the stream could not be read back, or the service had not caught up when the run
            # stopped listening (alarms still being published are not lost)
            "lost": len(lost) if raw.read_back_ok and raw.drained else None,
            "not_received": len(lost),
            "lost_ids": lost[:20],
            "trimmed_before_read": raw.alarm_gaps,
            "alarmed_targets": len({p[0] for p in pairs}),
        },
        "detection": detection,
        "detector": alarms[0].detector if alarms else settings.detector,
        "drained": raw.drained,
        "drain_s": round(raw.drain_s, 2),
        "ws_connects": raw.ws_connects,
        "ws_closes": raw.ws_closes[:10],
        "first_alarms": {v: s for v, s in sorted(_first_alarms(pairs).items())},
    }
    return report


def _first_alarms(pairs: list[tuple[str, int]]) -> dict[str, int]:
    first: dict[str, int] = {}
    for vid, step in pairs:
        if vid not in first or step < first[vid]:
            first[vid] = step
    return first


def error_reason(sample: str) -> str:
    """An error sample ("422: {body}" or "ExceptionName: text") as one short line: an HTTP error's
    first reason (a 422's first `msg`, else its `detail`), else the text, cut to 200 characters."""
    status, _, body = sample.partition(": ")
    if not status.isdigit():
        return sample[:200]
    reason = body
    # by pattern, not by parsing: the sample keeps the reply's first 300 bytes only
    for key in ("msg", "detail"):
        found = re.search(rf'"{key}"\s*:\s*"((?:[^"\\]|\\.)*)', body)  # to its end, or the cut
        if found:
            reason = found.group(1)
            with contextlib.suppress(ValueError):  # an escape cut in two: the text as it is
                reason = json.loads(f'"{reason}"')
            break
    return f"HTTP {status}: {reason}"[:200]


def format_summary(report: dict[str, Any]) -> str:
    """A small table a person reads at the end of a run."""
    d = report["detection"]
    lat = report["obs_to_alarm_ms"]
    al = report["alarms"]

    def fmt(v: Any, spec: str = "") -> str:
        return "-" if v is None else format(v, spec)

    cut = (f" (interrupted by {report['interrupted']}: {report['steps']} of {report['steps_planned']} steps)"
           if report.get("interrupted") else "")
    rows = [
        ("simulated", f"{report['simulated_s']:g} s{cut} in {report['send_wall_s']:.1f} s wall "
                      f"({fmt(report['speedup_vs_realtime'])}x realtime, "
                      f"{report['rate']}, {report['mode']})"),
        ("HVs seen / CAV requests", f"{report['hvs']} / {report['requests']} "
                                    f"({fmt(report['requests_per_s'])} req/s, "
                                    f"{fmt(report['observations_per_s'])} obs/s)"),
        ("HTTP errors (incl. transport)",
         f"{sum(report['http_errors'].values()) + sum(report['transport_errors'].values())}"
         + _errors_by_kind(report)
         + "".join(f" (and {report[key]} messages {what} in batches)"
                   for key, what in (("rate_limited_messages", "rate-limited"),
                                     ("conflict_messages", "refused as conflicts"),
                                     ("duplicate_messages", "duplicates"))
                   if report.get(key))),
        *([("first error", error_reason(report["error_samples"][0]))] if report.get("error_samples") else []),
        *([("late samples", f"{report['late_samples']} (stored after their step's detection, not scored)")]
          if report.get("late_samples") else []),
        ("alarms (unique / dup / lost)", f"{al['unique']} / {al['duplicate_ids'] + al['duplicate_steps']} / "
                                         f"{fmt(al['lost'])}"),
        *([("not drained", f"the service had not processed the last step after {report['drain_s']:g} s "
                           f"(--drain-s): {al.get('not_received', 0)} alarms of the stream not received "
                           "yet, the figures below miss those still to come")]
          if report.get("drained") is False else []),
        ("abnormal HVs detected", f"{d['detected']} of {d['n_abnormal']} "
                                  f"(rate {fmt(d['detection_rate'], '.3f')})"),
        ("false alarms (abnormal / normal)", f"{d['false_alarms']} ({d['fa_abnormal']} / {d['fa_normal']} "
                                             f"of {d['n_normal']} normal)"),
        ("ADD", f"{fmt(d['add_samples'], '.1f')} samples"),
        ("obs-to-alarm latency p50/p95/p99", f"{fmt(lat['p50_ms'], '.1f')} / {fmt(lat['p95_ms'], '.1f')} / "
                                             f"{fmt(lat['p99_ms'], '.1f')} ms (n={lat['n']})"),
        ("send lateness p99", f"{fmt(report['lateness_ms']['p99_ms'], '.1f')} ms"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)


def _errors_by_kind(report: dict[str, Any]) -> str:
    """' (401: 600, ClientConnectorError: 18)', most first; '' without errors. The first error alone
    misled: a connection error at an API restart named, 600 refused tokens after it not."""
    kinds = Counter({**report["http_errors"], **report["transport_errors"]})
    return f" ({', '.join(f'{kind}: {n}' for kind, n in kinds.most_common())})" if kinds else ""


def event_loop_runner() -> Callable[[Any], Any]:
    try:
        import uvloop

        return uvloop.run
    except ImportError:  # pragma: no cover - uvloop ships with uvicorn[standard]
        return asyncio.run


def message_builder(source: StepSource, cfg: LoadConfig) -> MessageBuilder:
    """The builder of a run's bodies: sensed positions go from the source's local frame to lon/lat
    around its origin (that of the CAVs' own fixes)."""
    return MessageBuilder(cfg.noise_level, source.origin_lon, source.origin_lat, cfg.gateway,
                          group_of=source.group_of)


def run_load(source: StepSource, cfg: LoadConfig, signals: StopRequest | None = None) -> dict[str, Any]:
    """Drive a source against the service and summarise (blocking). With `signals` (the CLI's, its
    handlers installed by the caller), a signal stops the run as `StopRequest` says."""
    builder = message_builder(source, cfg)
    timeline = Timeline()
    try:
        raw = event_loop_runner()(_drive(cfg, prepare_steps(source, builder, timeline), source.n_steps,
                                         timeline, signals))
    finally:
        if source.close is not None:  # a live SUMO run started by `live_source`, even if never sent
            source.close()
    if signals is not None:
        signals.phase = "reporting"  # the run is over: its report is finished first
    return summarise(raw, source, cfg)


# ---------------------------------------------------------------------------------------------
# sources


def live_source(world: Any, minutes: float, seed: int) -> StepSource:
    """A live SUMO run of `world`. SUMO is started here, with the first step: a geo-referenced network's
    origin is fitted from SUMO's projection only then (`Simulation.steps`), and the sensed objects must
    be placed around that origin, as the CAVs' own fixes are (around the world's default origin they
    lay thousands of km from the CAV, and the service refused every message)."""
    from loadtest.simulate import Simulation

    sim = Simulation(world, minutes, seed)
    snapshots = sim.steps()
    first = next(snapshots, None)
    fitted = sim.world

    def steps() -> Iterator[StepTruth]:
        if first is None:
            return
        yield truth_from_snapshot(first)
        for snap in snapshots:
            yield truth_from_snapshot(snap)

    description: dict[str, Any] = {"source": "sumo", "world": world.name, "minutes": minutes, "seed": seed}
    if not world.builtin:  # the user's files, absolute (`loadtest.scenarios.custom_world`)
        description.update(net=str(world.net_file), routes=str(world.routes_file))
    return StepSource(steps=steps(), n_steps=sim.n_steps, origin_lon=fitted.origin_lon,
                      origin_lat=fitted.origin_lat,
                      switch_steps=lambda: dict(sim.switch_step),
                      description=description, lane_width_m=fitted.lane_width_m, close=snapshots.close)


def replay_source(path: str | Path, replicas: int, shift_m: tuple[float, float] = (0.0, 0.0),
                  minutes: float | None = None) -> StepSource:
    """A recorded run, `replicas` times; with `minutes`, only its first minutes (a switch after the
    last step sent is not scored, as in a run cut short)."""
    from itertools import islice

    from loadtest.replay import ReplicatedRun, replicated_abnormal
    from loadtest.simulate import load_run

    run = load_run(path)
    columns = {"step": run.step, "vid": run.vid, "x_m": run.x_m, "y_m": run.y_m, "lon": run.lon,
               "lat": run.lat, "speed_mps": run.speed_mps, "lane": run.lane, "edge": run.edge,
               "heading_rad": run.heading_rad, "kind": run.kind, "switched": run.switched}
    rep = ReplicatedRun(columns, float(run.meta["origin_lon"]), float(run.meta["origin_lat"]), replicas,
                        shift_m=shift_m)
    switch = {a["id"]: a["switch_step"] for a in replicated_abnormal(run.meta.get("abnormal", []), replicas)}
    n_steps = len(rep) if minutes is None else min(len(rep), round(minutes * 60 / STEP_S))
    return StepSource(steps=islice(iter(rep), n_steps), n_steps=n_steps, origin_lon=rep.origin_lon,
                      origin_lat=rep.origin_lat, switch_steps=lambda: switch, group_of=replica_group,
                      lane_width_m=float(run.meta["lane_width_m"]),
                      description={"source": "replay", "path": str(path), "replicas": replicas,
                                   "shift_m": list(shift_m), "minutes": minutes,
                                   "scenario": run.meta.get("scenario"), "seed": run.meta.get("seed")})


def read_serving(url: str, sub_token: str | None,
                 timeout_s: float = 5.0) -> tuple[dict[str, Any] | None, str]:
    """The service's `serving` (GET /v1/status, `api.schemas.Serving`), or None and why it could not
    be read."""
    import httpx

    if not sub_token:
        return None, "no --sub-token (or --token) to read it with"
    try:
        resp = httpx.get(url.rstrip("/") + STATUS_PATH, headers={"authorization": f"Bearer {sub_token}"},
                         timeout=timeout_s)
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"
    if resp.status_code != 200:
        hint = ": is --sub-token a subscriber token?" if resp.status_code in (401, 403) else ""
        return None, f"HTTP {resp.status_code}{hint}"
    try:
        body = resp.json()
    except ValueError:
        return None, "the reply is not JSON"
    serving = body.get("serving") if isinstance(body, dict) else None
    if not isinstance(serving, dict):
        return None, "it has no `serving` (a service older than this load test)"
    bad = [k for k in SERVING_KEYS
           if not isinstance(serving.get(k), int | float) or isinstance(serving.get(k), bool)]
    if bad:
        return None, f"its `serving` lacks {', '.join(bad)}"
    return serving, ""


def check_serving(serving: dict[str, Any], rate: str, simulated_s: float,
                  lane_width_m: float | None) -> list[str]:
    """Refuse (CliError) a run the service would refuse message by message; the warnings, one line each.

    `--rate max` dates step i `i * 0.1` s after the start however fast it sends, so against a service
    that checks the clock its messages run ahead of the server clock, up to the run's simulated length,
    and every one past `max_clock_ahead_s` is a 422."""
    from models.runtime import LANE_WIDTH_TOLERANCE_M
    from services.cli import CliError

    skew_s, ahead_s = float(serving["max_clock_skew_s"]), float(serving["max_clock_ahead_s"])
    if rate == "max" and skew_s > 0 and simulated_s > ahead_s:
        raise CliError(f"--rate max: runs simulated time ahead of the wall clock (up to {simulated_s:g} s "
                       f"here), and the service refuses a t more than {ahead_s:g} s ahead of its clock: "
                       "start the service with HVWATCH_MAX_CLOCK_SKEW_S=0, or use --rate realtime")
    warnings = []
    served_m = float(serving["lane_width_m"])
    if lane_width_m is not None and abs(lane_width_m - served_m) > LANE_WIDTH_TOLERANCE_M:
        width = f"{round(lane_width_m, 3):g}"
        warnings.append(f"the roads' lane width is {width} m, the service's {served_m:g} m (its neighbour "
                        f"rule): start the service with HVWATCH_LANE_WIDTH_M={width} for figures that mean "
                        "what they would offline")
    return warnings


def _check_service(cfg: LoadConfig, simulated_s: float, lane_width_m: float | None) -> dict[str, Any] | None:
    """Read the service's limits and check the run against them (module docstring, "The service's
    limits"); the `serving` read, or None."""
    serving, why = read_serving(cfg.url, cfg.sub_token)
    if serving is None:
        print(f"hvwatch loadtest: warning: could not read the service's limits from {STATUS_PATH} ({why}); "
              "sending unchecked", file=sys.stderr)
        return None
    for line in check_serving(serving, cfg.rate, simulated_s, lane_width_m):
        print(f"hvwatch loadtest: warning: {line}", file=sys.stderr)
    return serving


def failed_requests(report: dict[str, Any]) -> int:
    """Requests that failed: HTTP errors and transport errors (no reply)."""
    return sum(report["http_errors"].values()) + sum(report["transport_errors"].values())


def run_error(report: dict[str, Any]) -> str | None:
    """Why a finished run's figures are no measurement of the service (its exit status is then 1), or
    None: nothing sent, mostly refusals, or a service not caught up with when the run stopped
    listening. They would read as a clean run (0 false alarms, nothing lost): a script must not take
    them for one."""
    failed = failed_requests(report)
    if report["requests"] == 0:
        return (f"no request was sent in the {report['simulated_s']:g} s simulated: no CAV was on the "
                "roads (do the routes' vehicles depart after --minutes, or is none of them a CAV?)")
    if failed > FAILED_SHARE_LIMIT * report["requests"]:
        # its figures measure the refusals, not the service
        first = f": first: {error_reason(report['error_samples'][0])}" if report["error_samples"] else ""
        return f"{failed} of {report['requests']} requests failed (more than half){first}"
    if report.get("drained") is False and not report.get("interrupted"):
        return (f"the service had not processed the last step {report['drain_s']:g} s after the sending "
                "ended (--drain-s): its alarms were still coming, the figures are incomplete")
    return None


def run(args: Any) -> int:
    from services.cli import CliError

    replicas = int(getattr(args, "replicas", 1) or 1)
    if replicas < 1:
        raise CliError(f"--replicas must be at least 1, got {replicas}")
    cfg = LoadConfig(url=args.url, cav_token=args.token,
                     sub_token=getattr(args, "sub_token", None) or args.token,
                     rate=args.rate, noise_level=args.noise, gateway=bool(getattr(args, "gateway", False)),
                     connections=int(getattr(args, "connections", 32) or 32),
                     drain_timeout_s=float(getattr(args, "drain_s", None) or LoadConfig.drain_timeout_s))
    if getattr(args, "replay", None):
        if not (Path(args.replay) / "meta.json").is_file():
            raise CliError(f"--replay: {args.replay} is not an `hvwatch simulate` folder (no meta.json)")
        given = [flag for flag, value in (("--scenario", getattr(args, "scenario", None)),
                                          ("--net", getattr(args, "net", None)),
                                          ("--routes", getattr(args, "routes", None))) if value]
        if given:  # silently ignored before: the recorded run decides all of them
            raise CliError(f"{given[0]}: not with --replay (the recorded run decides its world)")
        source = replay_source(args.replay, replicas, minutes=getattr(args, "minutes", None))
        serving = _check_service(cfg, source.n_steps * STEP_S, source.lane_width_m)
    else:
        if replicas != 1:
            raise CliError("--replicas: only with --replay")
        from loadtest.scenarios import resolve_world
        from loadtest.simulate import DEFAULT_CAV_SHARE, print_notices

        minutes = LIVE_MINUTES if getattr(args, "minutes", None) is None else args.minutes
        world = resolve_world(args)
        print_notices("loadtest", world, DEFAULT_CAV_SHARE)
        # before SUMO starts: a run the service would refuse is refused at once
        serving = _check_service(cfg, minutes * 60.0, world.lane_width_m)
        source = live_source(world, minutes, args.seed)
    # one count of signals from here to the report's last byte (`StopRequest`)
    with StopRequest().python_handlers() as signals:
        try:
            report = run_load(source, cfg, signals)
        except OSError as exc:
            raise CliError(f"--url: {args.url}: {exc}") from exc
        except RuntimeError as exc:
            raise CliError(str(exc)) from exc
        report["serving"] = serving  # what the service said it accepts (None: not read)
        # the file first: a stdout that fails (a closed pipe) must not cost the report
        if getattr(args, "json", None):
            write_json(args.json, report, default=_json_default)
        print(format_summary(report))
        if getattr(args, "json", None):
            print(f"report: {args.json}")
    if report["interrupted"]:  # the report stands for the steps sent; the exit says the run was cut
        return exit_status(report["interrupted"])
    error = run_error(report)
    if error:
        print(f"hvwatch loadtest: error: {error}", file=sys.stderr)
        return 1
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "__dataclass_fields__"):
        return asdict(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


if __name__ == "__main__":  # pragma: no cover
    from services.cli import main

    sys.exit(main(["loadtest", *sys.argv[1:]]))
