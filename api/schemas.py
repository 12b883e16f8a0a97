"""The wire format of the service: the single source of truth for every body that crosses HTTP or WebSocket.

pydantic v2 models; the load-test client and any CAV or gateway build their bodies from these.
Rules checked here need no configuration (finite numbers, lat/lon ranges, id syntax, repeated object
ids, past samples before `t`); rules that depend on settings (clock skew, object and batch limits)
are checked by `services.ingest.check_limits`, which reports in the same 422 format.

Time `t` is unix seconds; the service maps it onto the global 10 Hz grid, `step_of(t)` = round(t * 10),
half up (the one definition: the past-sample rule here and the store use it alike).
Positions are WGS84 degrees. `heading_deg` (compass, clockwise from north) and `speed_mps` are
optional and validated, but the predictors estimate heading from the observed history, as the
paper does, so they are not used yet.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

# Hard caps of the wire format; the operational limits in `services.settings` are at most these.
MAX_SENSED_WIRE = 1024
MAX_PAST_WIRE = 64
MAX_BATCH_WIRE = 100_000
PAST_MAX_AGE_S = 10.0  # a past sample older than this before `t` is no history anyone needs

# an id's syntax, also of the WebSocket's targets filter and of GET /v1/targets/{id}
# printable ASCII but the space and the comma: the comma separates the ids of the WebSocket's
# `targets=` filter (and of HVWATCH_CAV_TOKENS's bound ids), so an id holding one could be stored and
# read but never subscribed to
ID_CHARS = "[!-+\\--~]"
ID_PATTERN = f"^{ID_CHARS}+$"
ID_MAX_LENGTH = 64
Id = Annotated[
    str,
    Field(
        min_length=1,
        max_length=ID_MAX_LENGTH,
        pattern=ID_PATTERN,
        description="printable ASCII without spaces or commas, at most 64 characters",
    ),
]
Lat = Annotated[float, Field(ge=-90.0, le=90.0, description="WGS84 latitude, degrees")]
Lon = Annotated[float, Field(ge=-180.0, le=180.0, description="WGS84 longitude, degrees")]
UnixTime = Annotated[float, Field(gt=0.0, lt=1e10, description="unix seconds (UTC)")]


STEP_HZ = 10  # the service's one time grid: every CAV shares at 10 Hz, a step is 0.1 s
STEP_MS = 1000 // STEP_HZ
STEP_S = 1 / STEP_HZ  # 0.1, the same float as the literal


def step_of(t_s: float) -> int:
    """The global 10 Hz grid: round(t * 10), half up (step n spans [n - 0.5, n + 0.5) tenths)."""
    return math.floor(t_s * STEP_HZ + 0.5)


class _Strict(BaseModel):
    # NaN and infinity are rejected everywhere; unknown fields are refused so typos surface; strict
    # types: `true` or `"41.8"` is no coordinate and `"12"` no seq (lax mode would coerce and store them)
    model_config = ConfigDict(allow_inf_nan=False, extra="forbid", strict=True)


def _field_error(loc: tuple[Any, ...], msg: str, value: Any) -> InitErrorDetails:
    return InitErrorDetails(type=PydanticCustomError("value_error", msg), loc=loc, input=value)


def _raise_if(errors: list[InitErrorDetails], model: str) -> None:
    """A model rule's reasons, each at its field's `loc` (a plain ValueError would point at the body)."""
    if errors:
        raise ValidationError.from_exception_data(model, errors)


class OwnState(_Strict):
    """The sharing CAV's own GPS fix (exact: PROTOCOL §2 adds no noise to a CAV's own position)."""

    lat: Lat
    lon: Lon
    heading_deg: float | None = Field(None, ge=0.0, lt=360.0, description="compass heading, optional")
    speed_mps: float | None = Field(None, ge=0.0, le=100.0, description="optional")


class SensedObject(_Strict):
    """One vehicle the CAV perceives. `object_id` is the CAV's id for it (today: the global vehicle id)."""

    object_id: Id
    lat: Lat
    lon: Lon
    sd_m: float | None = Field(None, ge=0.0, le=100.0, description="position standard deviation, optional")
    heading_deg: float | None = Field(None, ge=0.0, lt=360.0)
    speed_mps: float | None = Field(None, ge=0.0, le=100.0)


def _object_errors(sensed: list[SensedObject], cav_id: str | None,
                   loc: tuple[Any, ...] = ()) -> list[InitErrorDetails]:
    """Each object once per sample, and never the sharing CAV itself (its own fix is `own`: fusion
    would take a sensed copy of it for a human-driven vehicle at that position)."""
    ids = {obj.object_id for obj in sensed}
    if len(ids) == len(sensed) and cav_id not in ids:
        return []  # the hot path: no reason built
    errors, seen = [], set()
    for k, obj in enumerate(sensed):
        where = (*loc, "sensed", k, "object_id")
        if obj.object_id in seen:
            errors.append(_field_error(where, f"repeated object_id {obj.object_id!r} in sensed",
                                       obj.object_id))
        elif obj.object_id == cav_id:
            errors.append(_field_error(where, f"object_id {obj.object_id!r} is the sharing CAV itself "
                                              "(its position goes in own)", obj.object_id))
        seen.add(obj.object_id)
    return errors


class PastSample(_Strict):
    """An earlier sample of the same CAV: a first report may carry its history window."""

    t: UnixTime
    own: OwnState
    sensed: list[SensedObject] = Field(default_factory=list, max_length=MAX_SENSED_WIRE, fail_fast=True)
    # its objects' rule (each once, never the CAV itself) is checked by ShareMessage, which knows the CAV


class ShareMessage(_Strict):
    """What one CAV shares at one time: its own fix, what it senses, optionally past samples."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "cav_id": "cav-17",
                    "seq": 812,
                    "t": 1765600000.3,
                    "own": {"lat": 41.8077, "lon": -72.2540},
                    "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538, "sd_m": 0.3}],
                }
            ]
        }
    )

    cav_id: Id
    seq: int = Field(
        ge=0, lt=2**63, description="increases per CAV; a replayed (cav_id, seq) is not applied twice"
    )
    t: UnixTime
    own: OwnState
    sensed: list[SensedObject] = Field(default_factory=list, max_length=MAX_SENSED_WIRE, fail_fast=True)
    past: list[PastSample] = Field(
        default_factory=list,
        max_length=MAX_PAST_WIRE,
        fail_fast=True,
        description="earlier samples, each strictly before t and on its own 10 Hz step",
    )

    @model_validator(mode="after")
    def _consistent(self) -> ShareMessage:
        errors = _object_errors(self.sensed, self.cav_id)
        steps = {step_of(self.t)}
        for index, sample in enumerate(self.past):
            errors += _object_errors(sample.sensed, self.cav_id, ("past", index))
            step = step_of(sample.t)
            if not sample.t < self.t:
                reason = f"past[{index}].t must be before t"
            elif self.t - sample.t > PAST_MAX_AGE_S:
                reason = f"past[{index}].t is more than {PAST_MAX_AGE_S:g} s before t"
            elif step in steps:
                reason = f"past[{index}] falls on a 10 Hz step already in this message"
            else:
                reason = ""
            if reason:
                errors.append(_field_error(("past", index, "t"), reason, sample.t))
            steps.add(step)
        _raise_if(errors, "ShareMessage")
        return self

    def samples(self) -> list[tuple[float, OwnState, list[SensedObject]]]:
        """(t, own, sensed) of the message's own sample and its past samples."""
        return [(self.t, self.own, self.sensed)] + [(p.t, p.own, p.sensed) for p in self.past]


class ShareBatch(_Strict):
    """Many CAV messages in one body, e.g. from a roadside gateway or a load-test client (one per step)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "messages": [
                        {
                            "cav_id": "cav-17",
                            "seq": 812,
                            "t": 1765600000.3,
                            "own": {"lat": 41.8077, "lon": -72.2540},
                            "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538}],
                        }
                    ]
                }
            ]
        }
    )

    # fail_fast on every list: validation stops at the first bad element, so a body of 100,000
    # empty objects is one reason, not 400,000 built and sent back while the event loop waits
    messages: list[ShareMessage] = Field(min_length=1, max_length=MAX_BATCH_WIRE, fail_fast=True)

    @model_validator(mode="after")
    def _each_message_once(self) -> ShareBatch:
        # a (cav_id, seq) names one message: twice in a body is a sender's bug, whichever copy
        # would be applied (a retry sends the whole body again, which the replay guards absorb)
        first: dict[tuple[str, int], int] = {}
        errors = []
        for i, m in enumerate(self.messages):
            j = first.setdefault((m.cav_id, m.seq), i)
            if j != i:
                errors.append(_field_error(("messages", i, "seq"), f"messages[{i}] repeats (cav_id, seq) = "
                                           f"({m.cav_id!r}, {m.seq}) of messages[{j}]", m.seq))
        _raise_if(errors, "ShareBatch")
        return self


class ShareAck(BaseModel):
    """What was done with one message."""

    cav_id: str
    seq: int
    status: Literal["accepted", "duplicate", "conflict", "rate_limited"] = Field(
        description="duplicate: this (cav_id, seq) was applied before with the same content and was "
        "not applied again; conflict: it was applied before with OTHER content, so this one was "
        "refused (a seq must not be reused; `observations` counts what was stored anyway, in a "
        "region the first message did not touch); rate_limited (in a batch): its cav_id was over "
        "HVWATCH_CAV_MAX_MESSAGES_PER_S, nothing of it was stored: send it again after Retry-After"
    )
    observations: int = Field(description="positions stored (own and sensed, all samples)")
    late_samples: int = Field(0, description="of this message's samples (t and past), those on a 10 Hz "
                              "step whose region was already detected when they came (a backlog sent "
                              "after being offline, a reply slower than the due grace): stored for the "
                              "history of later predictions, but that step's detection is not redone")


class BatchAck(BaseModel):
    accepted: int
    duplicates: int
    conflicts: int
    rate_limited: int = Field(0, description="messages refused by the per-CAV rate limit (not stored)")
    observations: int
    late_samples: int = Field(0, description="the messages' late samples (ShareAck.late_samples)")
    results: list[ShareAck]


class Prediction(BaseModel):
    """The first predicted point (0.2 s ahead) of the latest prediction for a target."""

    step: int = Field(description="10 Hz step the prediction is for")
    lat: float
    lon: float
    sigma_x_m: float = Field(description="lateral standard deviation in the target frame")
    sigma_y_m: float = Field(description="longitudinal standard deviation in the target frame")
    rho: float


class TargetView(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "target_id": "o5",
                    "region": "836_-1446",
                    "step": 17656000003,
                    "t": 1765600000.3,
                    "lat": 41.8079,
                    "lon": -72.2538,
                    "statistic": 0.4,
                    "threshold": 6.91,
                    "mode": "normal",
                    "n_samples": 120,
                    "last_alarm_step": None,
                    "prediction": {
                        "step": 17656000005,
                        "lat": 41.80791,
                        "lon": -72.25372,
                        "sigma_x_m": 0.2,
                        "sigma_y_m": 0.3,
                        "rho": 0.01,
                    },
                }
            ]
        }
    )

    target_id: str
    region: str
    step: int = Field(description="last 10 Hz step the target was processed at")
    t: float
    lat: float = Field(description="latest fused position")
    lon: float
    statistic: float = Field(description="the detector's statistic W_n")
    threshold: float
    mode: Literal["warming", "normal", "alarm"] = Field(
        description="warming: under 3 s of history; alarm: an alarm within the last alarm_mode_s"
    )
    n_samples: int = Field(description="prediction errors counted by the detector so far")
    last_alarm_step: int | None
    prediction: Prediction | None


class Alarm(BaseModel):
    """One alarm, as sent over `WS /v1/alarms` (one JSON text frame each)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "type": "alarm",
                    "id": "1765600000412-0",
                    "target_id": "o5",
                    "step": 17656000003,
                    "t": 1765600000.3,
                    "lat": 41.8079,
                    "lon": -72.2538,
                    "statistic": 7.2,
                    "threshold": 6.91,
                    "detector": "cusum",
                    "predictor": "meatp",
                    "region": "836_-1446",
                    "obs_ms": 1765600000350,
                    "emitted_ms": 1765600000390,
                }
            ]
        }
    )

    type: Literal["alarm"] = "alarm"
    id: str = Field(description="alarm stream id; pass it as `since` to resume after it")
    target_id: str
    step: int
    t: float
    lat: float
    lon: float
    statistic: float
    threshold: float
    detector: str
    predictor: str
    region: str
    obs_ms: int = Field(description="Redis's clock (ms) when the step could be detected: its first "
                        "observation's arrival, or, when that came before the step's time (a CAV clock "
                        "running fast), the step's time + HVWATCH_T_GRID_TOLERANCE_S (the wait for the "
                        "step's own time is not latency)")
    emitted_ms: int = Field(description="Redis's clock (ms, as the worker keeps it) when the alarm was "
                            "published")


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    redis: bool
    models: bool
    detail: str


class Serving(BaseModel):
    """What this service serves and accepts: a client checks its input against them. The model fields
    (scenario, predictor, detector, lane width) are the live workers' where they all agree (a worker
    applies them), else this API's settings; the limits are this API's."""

    scenario: str = Field(description="whose shipped predictor and calibration (HVWATCH_SCENARIO)")
    predictor: str = Field(description="HVWATCH_PREDICTOR")
    detector: str = Field(description="HVWATCH_DETECTOR")
    lane_width_m: float = Field(description="the neighbour rule's lane width (HVWATCH_LANE_WIDTH_M): "
                                "that of the roads served")
    max_clock_skew_s: float = Field(description="t at most this far behind the server clock (0: no check)")
    max_clock_ahead_s: float = Field(description="t at most this far ahead (capped by max_clock_skew_s)")
    t_grid_tolerance_s: float = Field(description="t at most this far from the 10 Hz grid (0.05: any)")


class WorkerConfig(BaseModel):
    """A live worker and its configuration (`services.deployment.worker_config`): one deployment's agree."""

    name: str
    joined_ms: int = Field(description="when it joined the live workers (Redis's clock, ms since the epoch)")
    config: dict[str, str | float | int | bool | None] = Field(
        description="every setting that changes what it computes (HVWATCH_<NAME>), its predictor graph's "
        "sha256 (first 16 hex digits; none for cv), its calibration's digest and threshold")


class ServiceStatus(BaseModel):
    """`GET /v1/status`: whether alarms are timely (the operator page's status line), and what is served."""

    redis: bool = Field(description="the workers' figures could be read from Redis (within 2 s)")
    redis_full: bool = Field(description="Redis is over its maxmemory and refuses writes (shares get 503, "
                             "the workers wait) until the TTLs free memory; false when Redis is unreachable")
    workers_alive: int = Field(description="workers with a fresh heartbeat")
    lag_s: float = Field(description="age of the oldest due work not yet acknowledged, over all partitions")
    backlog: int = Field(description="due region steps not yet acknowledged (delivered or not)")
    shed_steps: int = Field(description="region steps shed for lateness since the counters began "
                            "(HVWATCH_WORKER_MAX_LAG_S)")
    expired_steps: int = Field(description="region steps detected after their observations expired")
    alarms_retained: int = Field(description="alarms in the capped stream (a `since` reaches them)")
    serving: Serving
    workers: list[WorkerConfig] = Field(default_factory=list, description="the live workers' configurations")
    workers_agree: bool = Field(True, description="every live worker runs one configuration (a worker of "
                                "another one refuses to start, or stops: `services.deployment`)")
    layout_conflict: str | None = Field(None, description="why this API refuses shares: its layout "
                                        "(HVWATCH_REGION_DEG, HVWATCH_PARTITIONS) is not the workers'; "
                                        "null when they agree or none is alive")
