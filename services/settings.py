"""Every knob of the service, in ONE pydantic-settings object read from `HVWATCH_*` environment variables.

`Settings()` reads the environment (and nothing else); `get_settings()` caches one instance per process.
Lists (`HVWATCH_CAV_TOKENS`, `HVWATCH_SUBSCRIBER_TOKENS`) are comma-separated. An empty
`HVWATCH_REDIS_URL` means "none given": `hvwatch up` then starts its own redis-server child.

A CAV token may be bound to the cav_ids it may post as: `token@cav-id|cav-id|prefix*`. The part
after the first `@` is a `|`-separated list of cav_ids (`api.schemas.Id` syntax), each either exact
or ending in one `*`, a prefix (`fleet-a/*`: every cav_id that starts with `fleet-a/`). A bare token
may post as any cav_id (the original form). So a token cannot contain `@` (RFC 6750 bearer tokens
never do), and a bound cav_id cannot contain `,`, `|` or `*`. Example:
`HVWATCH_CAV_TOKENS="tokA@cav-1|cav-2,tokB@fleet-a/*,tokC"` (`tok@*` is the same as the bare
`tok`). A bad entry is refused at start-up, named by its position (never echoed: it holds a
token). A token given twice must have the same cav_ids. A message posted with a bound token as
another cav_id is refused (403) before anything is written (`api.routers.shares`).

`repr(settings)` leaves out the secrets (the Redis URL may hold a password, and the token lists).

Time on the wire is unix seconds; the service works on the global 10 Hz grid `step = round(t * 10)`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from api.schemas import ID_CHARS, ID_MAX_LENGTH, STEP_HZ
from services import keys
from services.paths import ARTIFACTS_DIR

CommaList = Annotated[tuple[str, ...], NoDecode]

CAV_TOKEN_SYNTAX = "token, or token@cav-id|cav-id|prefix* (e.g. tok@cav-1|fleet-a/*)"
MIN_CAV_MESSAGES_PER_S = 1 / 60  # a per-CAV rate limit below one message a minute is refused
_CAV_ID = re.compile(f"{ID_CHARS}{{1,{ID_MAX_LENGTH}}}\\Z")  # api.schemas.Id; `\Z`: no trailing newline


@dataclass(frozen=True)
class CavIds:
    """The cav_ids a bound CAV token may post as: exact ids and prefixes (O(1) per message)."""

    exact: frozenset[str]
    prefixes: tuple[str, ...]

    def allows(self, cav_id: str) -> bool:
        return cav_id in self.exact or cav_id.startswith(self.prefixes)


def parse_cav_tokens(entries: tuple[str, ...]) -> dict[str, CavIds | None]:
    """Each CAV token with the cav_ids it may post as (None: any, a bare token), or ValueError.

    The reasons name an entry and a cav-id by position only: a malformed entry may hold a token
    (a wrong separator puts the next token among the cav_ids), and errors end up in logs."""
    tokens: dict[str, CavIds | None] = {}
    for n, entry in enumerate(entries, start=1):
        token, bound, patterns = entry.partition("@")
        where = f"non-empty entry {n} of the comma-separated list"
        if not token:
            raise ValueError(f"{where} has no token before '@' (syntax: {CAV_TOKEN_SYNTAX})")
        ids: CavIds | None = None
        if bound:
            if token != token.rstrip():  # "tok @cav-1": a token no client sends
                raise ValueError(f"{where} has white space before '@' (syntax: {CAV_TOKEN_SYNTAX})")
            exact: set[str] = set()
            prefixes: set[str] = set()
            for k, pattern in enumerate(patterns.split("|"), start=1):
                what = f"{where}: cav-id {k} after '@'"
                if not pattern:
                    raise ValueError(f"{what} is empty (syntax: {CAV_TOKEN_SYNTAX})")
                stem = pattern.removesuffix("*")
                if "*" in stem:
                    raise ValueError(f"{what} has a '*' before its end (a '*' may only end a prefix)")
                if stem and not _CAV_ID.match(stem):
                    raise ValueError(f"{what} is no cav_id: printable ASCII without spaces or commas, "
                                     f"at most {ID_MAX_LENGTH} characters")
                (prefixes if pattern.endswith("*") else exact).add(stem)
            ids = CavIds(frozenset(exact), tuple(sorted(prefixes)))
        if token in tokens and tokens[token] != ids:
            # two bindings of one token: which one was meant cannot be guessed
            raise ValueError(f"{where} lists a token again with other cav_ids (give each token once)")
        tokens[token] = ids
    return tokens


@lru_cache(maxsize=16)
def _parsed_cav_tokens(entries: tuple[str, ...]) -> dict[str, CavIds | None]:
    """`parse_cav_tokens`, once per token list (every request asks; keyed by the list itself, so a
    copy of the settings with other tokens never reads a stale parse)."""
    return parse_cav_tokens(entries)


class Settings(BaseSettings):
    # hide_input_in_errors: a ValidationError's text (a traceback of a bare `Settings()`) must not
    # echo a secret variable; `load_settings` shows the inputs of the others. allow_inf_nan=False:
    # an `inf` TTL or wait passed `gt=0` and failed later, at every request (int(inf * 1000))
    model_config = SettingsConfigDict(
        env_prefix="HVWATCH_", extra="ignore", frozen=True, hide_input_in_errors=True, allow_inf_nan=False
    )

    # --- Redis and partitioning -------------------------------------------------------------------
    # repr=False on the secrets: a URL may hold a password, and settings get printed and logged
    redis_url: str = Field(
        "", repr=False, description="redis://host:port/db; empty: `hvwatch up` starts its own"
    )
    redis_cluster: bool = Field(
        False, description="redis_url names one node of a Redis Cluster: keys are routed to their slot's node"
    )
    redis_max_connections: int = Field(
        100, ge=1, le=10_000, description="Redis connections an API process opens at most (per node); "
        "a request beyond them waits for one (up to redis_pool_wait_s) instead of failing"
    )
    redis_pool_wait_s: float = Field(
        5.0, gt=0.0, description="how long a request waits for a free Redis connection before its 503"
    )
    redis_timeout_s: float = Field(
        5.0, ge=2.0, le=600.0, description="a Redis command unanswered this long fails as Redis away (a "
        "hung node: the API answers 503 with Retry-After, the worker waits and retries); above the "
        "blocking reads' 1 s (the alarm feed's) and worker_block_ms"
    )
    max_sense_range_m: float = Field(
        300.0, gt=0.0, description="a sensed object (or past sample's) farther than this from the CAV's own "
        "fix is refused (422): no sensor sees that far, and each far object costs a region tile step"
    )
    partitions: int = Field(16, ge=1, le=4096, description="due-work streams; a region maps to exactly one")
    region_deg: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="side of a region tile in degrees of lat and lon (~5.5 km N-S); must divide 360",
    )

    # --- auth ------------------------------------------------------------------------------------
    cav_tokens: CommaList = Field(
        (), repr=False, description="bearer tokens allowed to POST shares, each as written: a bare token "
        "(any cav_id) or token@cav-id|prefix* (only those cav_ids; see the module docstring)"
    )
    subscriber_tokens: CommaList = Field(
        (), repr=False, description="bearer tokens allowed to read alarms and targets"
    )

    # --- ingestion limits ------------------------------------------------------------------------
    max_body_bytes: int = Field(
        4 * 1024 * 1024, ge=1024, description="413 above this, checked before parsing"
    )
    max_clock_skew_s: float = Field(
        30.0, ge=0.0, description="422 when |t - server clock| exceeds this; 0 disables (replays at max "
        "rate), and with it `max_clock_ahead_s` and the workers' wait for a step dated ahead"
    )
    max_clock_ahead_s: float = Field(
        1.0, ge=0.0, description="422 when t is more than this ahead of the server clock (a CAV clock "
        "running fast; GPS or NTP time is within milliseconds). A step dated ahead within it waits "
        "in the worker for its time"
    )
    t_grid_tolerance_s: float = Field(
        0.02, ge=0.0, le=0.05, description="a sample's t farther than this from the 10 Hz grid (tenths of a "
        "second) is refused (422): put on the nearest step, two samples 0.1 s apart half a step off the "
        "grid fall on one step and leave the next empty. 0.05 (half a step) accepts any t"
    )
    max_objects: int = Field(64, ge=1, le=1024, description="sensed objects per sample")
    max_past_samples: int = Field(31, ge=0, le=64, description="past samples a message may carry")
    max_batch_messages: int = Field(5000, ge=1, le=100_000, description="messages per /v1/shares:batch")
    max_region_steps_per_request: int = Field(
        256, ge=1, le=1_000_000, description="422 when one request's positions fall on more (region tile, "
        "10 Hz step) pairs than this: each is a unit of the workers' work. One fleet step of a gateway "
        "touches a few, a CAV's first report with 31 past samples 32 (more at a tile border)"
    )
    cav_max_messages_per_s: float = Field(
        0.0, ge=0.0, description="messages per second one cav_id may post to one API process, sustained "
        "(beyond: 429, or status rate_limited in a batch; nothing of it stored); 0: no limit. A CAV "
        "shares at 10 Hz: 30 leaves room for retries. Per process: `api.rate_limit`"
    )
    cav_burst_messages: int = Field(
        20, ge=1, le=100_000,
        description="messages one cav_id may post at once before cav_max_messages_per_s applies"
    )
    replay_ttl_s: float = Field(
        120.0, gt=0.0, description="how long a (cav_id, seq) is remembered, at least (its bucket of 64 "
        "seqs lives this long after its newest seq, so up to 64 send intervals longer: "
        "`services.keys.replay_guard`)"
    )

    # --- windows in Redis ------------------------------------------------------------------------
    obs_ttl_s: float = Field(
        15.0, gt=0.0, description="raw observations of a region step live this long (3.2 s needed)"
    )
    state_ttl_s: float = Field(
        600.0, gt=0.0, description="a region's detector state expires when idle this long (its "
        "per-target rows no later than the forget window: `region_data_ttl_s`)"
    )
    target_forget_steps: int = Field(
        600,
        ge=1,
        description="a target unseen for this many 10 Hz steps leaves its region (its detector "
        "state and last position are dropped). Offline evaluation keeps a target's statistic "
        "across any gap, so live alarms equal offline ones for gaps shorter than this; 60 s also "
        "covers a vehicle hidden from every CAV for a stretch of road",
    )

    # --- worker ----------------------------------------------------------------------------------
    due_grace_ms: int = Field(
        30,
        ge=0,
        description="a region step is due this long after its first observation arrived, "
        "or as soon as a later step of the region arrives",
    )
    reorder_wait_ms: int = Field(
        250,
        ge=0,
        description="a region step whose predecessor has not arrived waits this long for it "
        "(requests applied out of order under load)",
    )
    worker_batch_max: int = Field(256, ge=1, description="due entries read per XREADGROUP")
    worker_block_ms: int = Field(100, ge=1, description="XREADGROUP block time when nothing is waiting")
    lease_ttl_ms: int = Field(3000, ge=200, description="a partition's owner must renew its lease this often")
    handoff_wait_ms: int = Field(
        5000,
        ge=0,
        description="a region step waits at most this long for a lagging neighbour region "
        "(a target may cross from it)",
    )
    worker_defer_predictions: bool = Field(
        True,
        description="a detected wave's predictions (needed two steps later) wait while other region "
        "steps are due, so every due step is detected first; off: each wave predicts at once",
    )
    worker_max_lag_s: float = Field(
        0.0,
        ge=0.0,
        description="overload shedding: a region step whose first observation arrived longer ago than "
        "this is committed as it stands, neither detected nor predicted (its targets get no error at "
        "that step nor two steps later), counted in hvwatch_worker_shed_steps, so an overloaded worker "
        "catches up to real time instead of raising later and later alarms; 0: never shed (every "
        "step is detected however late; past obs_ttl_s its observations have expired and it is seen "
        "empty, counted in hvwatch_worker_expired_steps)",
    )
    worker_fault_pause_s: float = Field(
        0.0,
        ge=0.0,
        description="fault-injection hook for tests: sleep between committing detector state "
        "and acknowledging the batch (0 in production)",
    )

    # --- models ----------------------------------------------------------------------------------
    artifacts_dir: Path = Field(ARTIFACTS_DIR, description="ONNX, model cards and detector JSON")
    scenario: Literal["highway", "urban"] = Field(
        "highway", description="which scenario's shipped predictor and detector calibration to serve"
    )
    lane_width_m: float = Field(
        3.5,
        gt=0.0,
        le=10.0,
        description="lane width of the roads served: the neighbour rule keeps the own and adjacent "
        "lanes (|x| <= 1.5 lane widths), as in the predictor's training windows (the built-in "
        "scenarios' 3.5 m; the model card records its data's, and the worker warns on a mismatch)",
    )
    fusion_gate_m: float = Field(
        5.0, ge=0.0, description="two CAVs' reports of one vehicle at one step farther apart than this "
        "(east or north) disagree: beyond any sensor's error (PROTOCOL's noise: SD 0.4 m), it is a CAV "
        "whose clock is off, whose GNSS jumped, or a mis-associated id. The reports far from the "
        "vehicle's median (a CAV's: from its own fix) are outvoted, or with no majority (two reports) "
        "the vehicle is left out of that step, rather than averaged into a place nobody saw. 0: every "
        "report averaged"
    )
    predictor: Literal["cv", "cslstm", "meatp-noshare", "meatp"] = Field(
        "meatp", description="the trajectory predictor whose errors feed the detector (cv: constant velocity)"
    )
    detector: Literal["cusum", "mcusum", "glrt"] = Field(
        "cusum", description="the quickest-change detector (PROTOCOL §4)"
    )
    alpha: float = Field(
        1e-3, gt=0.0, lt=1.0, description="false-alarm level: threshold |log alpha| (CuSum, GLRT), "
        "log(M / alpha) (MCuSum)"
    )
    noise_level: int = Field(0, ge=0, le=4, description="which detector calibration (PROTOCOL §2 levels)")
    onnx_threads: int = Field(
        1,
        ge=1,
        le=64,
        description="single-threaded onnxruntime sessions per worker, running a batch's chunks in "
        "parallel (`models.runtime`); 1 leaves the other core to the API and Redis",
    )

    # --- alarms ----------------------------------------------------------------------------------
    alarms_maxlen: int = Field(
        100_000, ge=100, description="the capped alarm stream keeps about this many (~200 bytes each in "
        "Redis); whichever of this and alarms_ttl_s comes first bounds how far a `since` resume reaches"
    )
    alarms_ttl_s: float = Field(
        3600.0, gt=0.0, description="alarms (a target id and its position) leave the stream after this "
        "long, however few there are; a `since` resume reaches back at most this far"
    )
    ws_queue_max: int = Field(1000, ge=1, description="alarms buffered per subscriber before it is closed "
                              "(a hub read is up to 1000 alarms: below that, one burst can close even "
                              "a fast subscriber)")
    ws_query_token: bool = Field(
        True, description="accept the subscriber token as ?token= on WS /v1/alarms; URLs end up in "
        "access logs (uvicorn's, a proxy's), so a deployment can refuse it (close 4401) and take it only "
        "as Authorization: Bearer or the subprotocol bearer.<token>"
    )
    ws_max_subscribers: int = Field(
        1000, ge=1, description="WebSocket subscribers per API process; one more is closed with 1013 (the "
        "fan-out costs every alarm a filter check per subscriber)"
    )
    alarm_mode_s: float = Field(
        3.0, ge=0.0, description="a target reads mode 'alarm' this long after an alarm"
    )
    alarm_episode_gap_s: float = Field(
        0.0, ge=0.0, le=3600.0, description="publish one alarm per episode: a target's alarm less than "
        "this long after its previous alarm is counted (statistic reset, last_alarm_step, mode) but not "
        "published; 0 publishes every alarm (a target alarms at every step its statistic stays over "
        "the threshold). A vehicle's first alarm is always published, so detections and false alarms "
        "counted per vehicle do not change"
    )
    targets_lookup: Literal["all", "alarmed"] = Field(
        "all", description="which targets GET /v1/targets/{id} shows a subscriber: 'all' tracked (the "
        "latest position of any HV seen within the forget window), or only those 'alarmed' since "
        "they were first seen (data minimisation: any other id is 404, as an unknown one)"
    )

    @field_validator("cav_tokens", "subscriber_tokens", mode="before")
    @classmethod
    def _split_commas(cls, value: object) -> object:
        if isinstance(value, str):
            return tuple(token.strip() for token in value.split(",") if token.strip())
        return value

    @field_validator("worker_block_ms")
    @classmethod
    def _block_below_the_timeout(cls, value: int, info: ValidationInfo) -> int:
        timeout_s = info.data.get("redis_timeout_s")
        if timeout_s is not None and value >= timeout_s * 1000:
            raise ValueError(f"must be below redis_timeout_s ({timeout_s:g} s): every idle read would "
                             "time out and count as Redis away")
        return value

    @field_validator("replay_ttl_s")
    @classmethod
    def _guards_outlive_the_skew(cls, value: float, info: ValidationInfo) -> float:
        # a message dated up to max_clock_ahead_s ahead is accepted now, and a retry of it until its t
        # is max_clock_skew_s old: its guard must live that long
        skew_s, ahead_s = info.data.get("max_clock_skew_s"), info.data.get("max_clock_ahead_s") or 0.0
        if skew_s and value < skew_s + min(ahead_s, skew_s):
            raise ValueError(f"must be at least max_clock_skew_s + max_clock_ahead_s "
                             f"({skew_s + min(ahead_s, skew_s):g} s): a retry sent after its guard "
                             "expired but still within the clock limits would be applied twice")
        return value

    @field_validator("cav_tokens")
    @classmethod
    def _cav_token_syntax(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        _parsed_cav_tokens(value)  # refused here, at start-up, rather than on the first request
        return value

    @field_validator("redis_url")
    @classmethod
    def _redis_scheme(cls, value: str) -> str:
        # checked here, once, so every command says which variable is wrong (redis-py's own error
        # came as a traceback from the worker, and the API's from uvicorn)
        if value and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("must be a redis://, rediss:// or unix:// URL (empty: `hvwatch up` starts one)")
        if value:
            from redis.connection import parse_url

            try:  # redis-py's own parser: a bad port, host or db was its traceback in the worker
                parse_url(value)
            except ValueError:
                # not the parser's message: for a password holding '/', '#' or '?' it quotes the
                # password's first characters as the "port"
                raise ValueError("is not a valid Redis URL (check the host, port and db; '/', '#', '?' "
                                 "or '@' in a password must be percent-encoded)") from None
        return value

    @field_validator("worker_max_lag_s")
    @classmethod
    def _shed_before_expiry(cls, value: float, info: ValidationInfo) -> float:
        obs_ttl_s = info.data.get("obs_ttl_s")
        if value > 0 and obs_ttl_s is not None and value >= obs_ttl_s:
            raise ValueError(f"must be below obs_ttl_s ({obs_ttl_s:g} s): a step is seen empty once its "
                             "observations have expired, shedding it later would change nothing")
        return value

    @field_validator("cav_max_messages_per_s")
    @classmethod
    def _a_rate_a_cav_can_live_with(cls, value: float) -> float:
        # below one message a minute a refused CAV's Retry-After runs to days (and at 5e-324, past
        # what a header can say)
        if 0 < value < MIN_CAV_MESSAGES_PER_S:
            raise ValueError("must be 0 (no limit) or at least one message a minute "
                             f"({MIN_CAV_MESSAGES_PER_S:.4f} per second)")
        return value

    @field_validator("region_deg")
    @classmethod
    def _tiles_close_around_the_globe(cls, value: float) -> float:
        # the tiles of a circle of latitude must meet at the antimeridian
        if abs(keys.lon_tiles(value) * value - 360.0) > 1e-9:
            raise ValueError(f"region_deg must divide 360 exactly (360 / {value} = {360.0 / value:.6g})")
        return value

    @property
    def region_data_ttl_s(self) -> float:
        """How long a region's per-target data (detector state, tracks: ids, positions, statistics)
        outlives the region's last commit: `state_ttl_s`, but never past the forget window, after
        which the next commit would drop every one of its targets anyway (privacy: an idle region's
        last positions must not outlive the forget rule)."""
        return min(self.state_ttl_s, self.target_forget_steps / STEP_HZ)

    @property
    def cav_token_ids(self) -> dict[str, CavIds | None]:
        """Each CAV token (bare, without its `@...`) and the cav_ids it may post as (None: any)."""
        return _parsed_cav_tokens(self.cav_tokens)

    @property
    def cav_token_set(self) -> frozenset[str]:
        return frozenset(self.cav_token_ids)

    @property
    def subscriber_token_set(self) -> frozenset[str]:
        return frozenset(self.subscriber_tokens)


class SettingsError(ValueError):
    """HVWATCH_* variables that do not validate: one reason per variable, named as it is set."""


SECRET_VARIABLES = frozenset({"HVWATCH_REDIS_URL", "HVWATCH_CAV_TOKENS", "HVWATCH_SUBSCRIBER_TOKENS"})


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment (and `overrides`), or SettingsError naming each bad variable."""
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        reasons = []
        for err in exc.errors():
            name = "HVWATCH_" + "_".join(str(part) for part in err["loc"]).upper()
            shown = err.get("input")
            if name in SECRET_VARIABLES:  # a URL may hold a password, a token list is secret
                shown = "<hidden>"
            reasons.append(f"{name}: {err['msg']} (got {shown!r})")
        raise SettingsError("; ".join(reasons)) from None


def artifacts_dir() -> Path:
    """The artifacts folder (graphs, cards, calibrations) this process reads and writes:
    HVWATCH_ARTIFACTS_DIR, by default the repository's models/artifacts. The service and every
    offline command read it from here, now (a test or a wrapper that sets the variable is followed)."""
    return Path(load_settings().artifacts_dir)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read once from the environment."""
    return load_settings()


# HVWATCH_* variables that are not settings of the service: docker-compose reads them (its load
# test's tokens, its Redis's memory cap)
OTHER_VARIABLES = ("HVWATCH_LOADTEST_CAV_TOKEN", "HVWATCH_LOADTEST_SUB_TOKEN", "HVWATCH_REDIS_MAXMEMORY")


def unknown_variables(environ: Mapping[str, str]) -> list[str]:
    """The HVWATCH_* variables set that name no setting (HVWATCH_CAV_TOKEN for HVWATCH_CAV_TOKENS is
    silently ignored otherwise: the service then runs without the tokens meant for it)."""
    known = {f"HVWATCH_{name.upper()}" for name in Settings.model_fields} | set(OTHER_VARIABLES)
    return sorted(v for v in environ if v.startswith("HVWATCH_") and v not in known)


def describe(settings: Settings, environ: Mapping[str, str]) -> list[dict[str, str]]:
    """One row per setting: its variable, its value here (secrets only as set / unset), where the
    value comes from, its default and what it means (the field's description)."""
    def shown(value: object) -> str:  # a comma list as the variable spells it
        return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)

    rows = []
    for name, field in Settings.model_fields.items():
        variable = f"HVWATCH_{name.upper()}"
        value = getattr(settings, name)
        secret = variable in SECRET_VARIABLES
        rows.append({
            "variable": variable,
            "value": ("<set>" if value else "<unset>") if secret else shown(value),
            "source": "environment" if variable in environ else "default",
            "default": "" if secret else shown(field.default),
            "meaning": " ".join((field.description or "").split()),
        })
    return rows


def run_show(args: Any) -> int:
    """`hvwatch settings`: every HVWATCH_* variable with its value here, its default and its meaning."""
    import sys

    rows = describe(get_settings(), os.environ)
    try:
        _print_settings(rows, args.markdown)
    except BrokenPipeError:  # `hvwatch settings | head`: the reader left; exit as a killed writer would
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 141
    return 0


def _print_settings(rows: list[dict[str, str]], markdown: bool) -> None:
    if markdown:
        print("| variable | default | meaning |\n|---|---|---|")
        for r in rows:
            default = f"`{r['default']}`" if r["default"] else "-"  # `` is no markdown
            print(f"| `{r['variable']}` | {default} | {r['meaning'].replace('|', '/')} |")
        return
    width = max(len(r["variable"]) for r in rows)
    for r in rows:
        mark = "*" if r["source"] == "environment" else " "
        print(f"{r['variable']:<{width}} {mark} {r['value']}")
        if r["meaning"]:
            print(f"{'':<{width}}     {r['meaning']} (default {r['default'] or '-'})")
    print("\n* set in the environment; the others are defaults")
    for variable in unknown_variables(os.environ):
        print(f"{variable}: not a setting (a typo?); ignored")
