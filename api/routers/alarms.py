"""WS /v1/alarms: alarms as they are published, filtered, resumable, and bounded per subscriber.

Query parameters: `token` (or header `Authorization: Bearer ...`, or the subprotocols
`hvwatch.v1, bearer.<token>`, which a browser can send and which keep the token out of URLs and
access logs): a subscriber token;
`targets=id1,id2` (only these targets); `bbox=min_lon,min_lat,max_lon,max_lat` (only alarms inside);
`since=<alarm id>`: first every retained alarm after that id, then live, with no gap and no
duplicate (the alarms live in the capped stream `hv:{g}:alarms`, `services.keys`).

Frames (JSON text): first `{"type": "hello", "since": ..., "oldest_id": ..., "resume_id": ..., "gap":
bool}` (`gap`: alarms after `since` may have been trimmed from the capped stream, or lost with a
restarted Redis: `alarms_lost_after`; `resume_id`: a `since` for the next connection while no alarm
has arrived on this one, so that one raised while disconnected is not missed), then one
`{"type": "alarm", ...api.schemas.Alarm}` per alarm.

Close codes: 4401 no token (or one in the URL where `HVWATCH_WS_QUERY_TOKEN=0` refuses that), 4403
not a subscriber token, 1008 a malformed filter (also an unknown or
repeated query parameter: a typo must not silently subscribe to every alarm), 1011 the alarm stream
is unavailable (Redis unreachable; reconnect), 1013 the process has `ws_max_subscribers` already, or
the subscriber fell `ws_queue_max` alarms
behind (reconnect with `since` = the last id received).

Fan-out: one `AlarmHub` task per API process XREADs the stream and puts each alarm on the bounded
queue of every matching subscriber without ever waiting (put_nowait): a full queue marks that
subscriber for closing, so a slow reader costs neither the hub, the other subscribers, nor the
ingestion requests anything.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket
from redis.asyncio.cluster import RedisCluster as AsyncRedisCluster
from redis.exceptions import ResponseError

from api.deps import token_allowed
from api.schemas import ID_CHARS, ID_MAX_LENGTH
from services import keys
from services.redis_client import AsyncClient, time_ms
from services.settings import Settings

router = APIRouter(tags=["alarms"])

SUBPROTOCOL = "hvwatch.v1"  # selected when offered; the token may ride beside it as `bearer.<token>`
TOKEN_PROTOCOL_PREFIX = "bearer."
CLOSE_NO_TOKEN = 4401
CLOSE_BAD_TOKEN = 4403
CLOSE_BAD_FILTER = 1008
SINCE_MIN_MS = 100_000_000_000  # 1973: an id before it was never made, it is a time in seconds
SINCE_MAX_AHEAD_MS = 60_000  # a since this far past Redis's clock would hold back every alarm for as long
CLOSE_TOO_SLOW = 1013
CLOSE_TRY_LATER = 1013  # also: the process has `ws_max_subscribers` subscribers already
MAX_FILTER_TARGETS = 10_000
HUB_START_TIMEOUT_S = 5.0
QUERY_PARAMETERS = ("token", "targets", "bbox", "since")
# ASCII digits only (\d takes any Unicode digit) and no trailing newline (`$` would allow one)
_ID = re.compile(r"[0-9]{1,20}(-[0-9]{1,20})?\Z")
# api.schemas.Id; `\Z`, not `$`, which Python's re lets match before a trailing newline
_TARGET = re.compile(f"{ID_CHARS}{{1,{ID_MAX_LENGTH}}}\\Z")
_NUMBER = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?\Z")  # no "1_0", no "inf"
U64_MAX = 2**64 - 1
_INT_FIELDS = ("step", "obs_ms", "emitted_ms")
_FLOAT_FIELDS = ("t", "lat", "lon", "statistic", "threshold")


def id_tuple(entry_id: str) -> tuple[int, int]:
    ms, _, seq = entry_id.partition("-")
    return int(ms), int(seq or 0)


def _on_node_of(client: AsyncClient, key: str) -> dict[str, Any]:
    """The options sending a keyless command (TIME, INFO) to the node holding `key` on a cluster."""
    return {"target_nodes": client.get_node_from_key(key)} if isinstance(client, AsyncRedisCluster) else {}


async def resume_id(client: AsyncClient, key: str, info: dict | None) -> str:
    """An id every alarm published after this subscription began is greater than (the subscriber is
    registered before this is read, so an alarm in between is sent live): the stream's last generated
    id, or with no stream yet, 1 ms under the clock of the server holding `key`, which the first
    XADD's id (that clock, in ms) cannot be under."""
    if info is not None:
        last = info["last-generated-id"]
        return last.decode() if isinstance(last, bytes) else str(last)
    return f"{await time_ms(client, **_on_node_of(client, key)) - 1}-0"


def alarms_lost_after(since: str, oldest_id: str | None, info: dict | None, started_ms: int) -> bool:
    """Whether alarms after `since` may be gone from the stream (`XINFO STREAM` reply `info`, None
    when there is no stream; `oldest_id` its first entry, None when it holds none), on Redis 7.0.

    What Redis records: XDEL moves `max-deleted-entry-id`; trimming (by length or age) does not
    (checked on 7.0.15), it leaves a stream that added more entries than it holds (`entries-added` >
    `length`), every trimmed one older than the first kept. So: an alarm after `since` was deleted,
    or some were trimmed and `since` is older than the oldest kept (conservative: Redis keeps no id
    of the trimmed ones, they may all have been at or before `since`). A stream never trimmed holds
    every alarm it was given, however old `since` (a subscriber's "from this moment", as the load
    test's). Unless that stream was made anew after `since`: a restarted Redis without persistence,
    as the service runs it, lost what the old one held after it (found in a browser: a page resumed
    across a restart said no gap). That is a `since` older than the server's start (`started_ms`),
    or newer than any id the stream made. `since` 0-0 ("everything kept") asks for nothing older."""
    def text(value: object) -> str:
        return value.decode() if isinstance(value, bytes) else str(value or "0-0")

    after = id_tuple(since)
    if info is not None:
        if id_tuple(text(info.get("max-deleted-entry-id"))) > after:
            return True
        if after > id_tuple(text(info.get("last-generated-id"))):
            return True
        if oldest_id is not None and after >= id_tuple(oldest_id):
            return False
        if int(info.get("entries-added") or 0) > int(info.get("length") or 0):
            return True  # trimmed (or emptied) and `since` is older than every entry kept
    return after != (0, 0) and after[0] < started_ms


async def server_started_ms(client: AsyncClient, key: str) -> int:
    """When the Redis server holding `key` started, on its clock (ms), rounded up to the second:
    INFO's `uptime_in_seconds` counts whole seconds, and a `since` in doubt is better said a gap."""
    info = await client.info("server", **_on_node_of(client, key))
    now_s = int(info["server_time_usec"]) // 1_000_000
    return (now_s - int(info["uptime_in_seconds"]) + 1) * 1000


def decode_alarm(entry_id: bytes | str, fields: dict[bytes, bytes]) -> dict[str, Any]:
    alarm: dict[str, Any] = {
        "type": "alarm",
        "id": entry_id.decode() if isinstance(entry_id, bytes) else entry_id,
    }
    for k, v in fields.items():
        name = k.decode()
        text = v.decode()
        if name in _INT_FIELDS:
            alarm[name] = int(float(text))
        elif name in _FLOAT_FIELDS:
            alarm[name] = float(text)
        else:
            alarm[name] = text
    return alarm


class Subscriber:
    def __init__(
        self, targets: frozenset[str] | None, bbox: tuple[float, float, float, float] | None, maxsize: int
    ) -> None:
        self.targets = targets
        self.bbox = bbox
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=maxsize)
        self.overflow = asyncio.Event()

    def matches(self, alarm: dict[str, Any]) -> bool:
        if self.targets is not None and alarm.get("target_id") not in self.targets:
            return False
        if self.bbox is not None:
            lon, lat = alarm.get("lon"), alarm.get("lat")
            min_lon, min_lat, max_lon, max_lat = self.bbox
            if lon is None or lat is None or not min_lat <= lat <= max_lat:
                return False
            # min_lon > max_lon: the box crosses the antimeridian (as in GeoJSON, RFC 7946 5.2)
            in_lon = min_lon <= lon <= max_lon if min_lon <= max_lon else lon >= min_lon or lon <= max_lon
            if not in_lon:
                return False
        return True


class AlarmHub:
    """One XREAD loop per process, fanning out to bounded subscriber queues."""

    def __init__(self, client: AsyncClient, settings: Settings, metrics: Any) -> None:
        self.client = client
        self.settings = settings
        self.metrics = metrics
        self.subscribers: set[Subscriber] = set()
        self._task: asyncio.Task[None] | None = None
        self._ready = asyncio.Event()
        self.last_id = "0-0"

    def join(self, sub: Subscriber, limit: int) -> bool:
        """Add `sub` to the fan-out unless `limit` subscribers are there already. No await between
        the count and the add: connections accepted at the same moment cannot all pass the count
        (12 concurrent ones all got in under a limit of 3 when the count came before an await)."""
        if len(self.subscribers) >= limit:
            return False
        self.subscribers.add(sub)
        self.metrics.subscribers.set(len(self.subscribers))
        return True

    async def start(self) -> None:
        """The XREAD loop running; ConnectionError when it cannot start (Redis unreachable)."""
        if self._task is None or self._task.done():
            self._ready.clear()
            self._task = asyncio.create_task(self._run())
        ready = asyncio.create_task(self._ready.wait())
        await asyncio.wait({ready, self._task}, timeout=HUB_START_TIMEOUT_S,
                           return_when=asyncio.FIRST_COMPLETED)
        if not self._ready.is_set():
            ready.cancel()
            failure = self._task.exception() if self._task.done() else None  # retrieved: no warning
            why = type(failure).__name__ if failure else f"no reply in {HUB_START_TIMEOUT_S:g} s"
            raise ConnectionError(f"alarm stream unavailable ({why})")

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)
        self.metrics.subscribers.set(len(self.subscribers))

    async def _run(self) -> None:
        latest = await self.client.xrevrange(keys.ALARMS, count=1)
        self.last_id = latest[0][0].decode() if latest else "0-0"
        self._ready.set()
        while True:
            try:
                reply = await self.client.xread({keys.ALARMS: self.last_id}, count=1000, block=1000)
            except asyncio.CancelledError:
                raise
            except Exception:  # Redis hiccup: retry shortly, subscribers keep their queues
                self.metrics.hub_read_errors.inc()
                await asyncio.sleep(0.5)
                continue
            for _stream, entries in reply or []:
                for entry_id, fields in entries:
                    alarm = decode_alarm(entry_id, fields)
                    self.last_id = alarm["id"]
                    for sub in list(self.subscribers):
                        if not sub.matches(alarm):
                            continue
                        try:
                            sub.queue.put_nowait(alarm)
                        except asyncio.QueueFull:
                            sub.overflow.set()
                            self.subscribers.discard(sub)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task


def _offered_protocols(websocket: WebSocket) -> list[str]:
    header = websocket.headers.get("sec-websocket-protocol", "")
    return [p.strip() for p in header.split(",") if p.strip()]


def _token_of(websocket: WebSocket, offered: list[str]) -> str | None:
    """The subscriber token: `token=` in the query, `Authorization: Bearer`, or (what a browser can
    send, and what keeps it out of URLs and access logs) the subprotocol `bearer.<token>` offered
    beside `hvwatch.v1`."""
    token = websocket.query_params.get("token")
    if token:
        return token
    auth = websocket.headers.get("authorization", "")
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    for protocol in offered:
        if protocol.startswith(TOKEN_PROTOCOL_PREFIX) and len(protocol) > len(TOKEN_PROTOCOL_PREFIX):
            return protocol[len(TOKEN_PROTOCOL_PREFIX):]
    return None


def parse_filters(
    params: Any,
) -> tuple[frozenset[str] | None, tuple[float, float, float, float] | None, str | None]:
    """(targets, bbox, since) from the query, ValueError naming the bad parameter."""
    for name in params.keys():
        if name not in QUERY_PARAMETERS:
            allowed = ", ".join(QUERY_PARAMETERS)
            raise ValueError(f"unknown query parameter {name[:40]!r} (allowed: {allowed})")
        if len(params.getlist(name)) > 1:
            raise ValueError(f"{name} is given more than once")
    targets = None
    if "targets" in params:
        names = [n for n in params["targets"].split(",") if n]  # "o5,o9," is o5 and o9
        if not names:
            raise ValueError("targets: no target id (omit the parameter for every target)")
        if len(names) > MAX_FILTER_TARGETS:
            raise ValueError(f"targets: at most {MAX_FILTER_TARGETS} ids")
        bad = next((n for n in names if not _TARGET.match(n)), None)
        if bad is not None:
            raise ValueError(f"targets: {bad[:40]!r} is no target id (1-64 printable ASCII, no spaces; "
                             "comma-separated)")
        targets = frozenset(names)
    bbox = None
    if "bbox" in params:
        texts = params["bbox"].split(",")
        if len(texts) != 4 or not all(_NUMBER.match(x) for x in texts):
            raise ValueError("bbox must be four finite numbers min_lon,min_lat,max_lon,max_lat")
        parts = [float(x) for x in texts]
        min_lon, min_lat, max_lon, max_lat = parts
        if not (-180 <= min_lon <= 180 and -180 <= max_lon <= 180 and -90 <= min_lat <= max_lat <= 90):
            raise ValueError(  # a close reason holds 123 bytes: this one is whole
                "bbox: need lons in [-180, 180], -90 <= min_lat <= max_lat <= 90 "
                "(min_lon > max_lon: across the antimeridian)"
            )
        bbox = (min_lon, min_lat, max_lon, max_lat)
    since = params.get("since")
    if since is not None:
        if not _ID.match(since) or max(id_tuple(since)) > U64_MAX or id_tuple(since) == (U64_MAX, U64_MAX):
            raise ValueError("since must be an alarm id like 1765600000412-0 (two 64-bit numbers, "
                             "not both the largest: nothing can follow it)")
        since = since if "-" in since else f"{since}-0"
        if 0 < id_tuple(since)[0] < SINCE_MIN_MS:
            raise ValueError(f"since {since} is an id of {id_tuple(since)[0] / 1000:.0f} s after 1970: alarm "
                             "ids are ms since the epoch (was it in seconds?)")
    return targets, bbox, since


async def _since_ahead(client: AsyncClient, since: str) -> str | None:
    """Why `since` cannot be an id of this stream, being ahead of Redis's clock (alarm ids are its ms)
    by more than SINCE_MAX_AHEAD_MS (a time in µs or ns, say), else None. Unchecked, it held back every
    alarm until the clock reached it, as no alarm up to `since` is sent. Redis away: None (the hub's
    start says so next)."""
    try:
        now_ms = await time_ms(client)
    except Exception:  # noqa: BLE001 - any failure here is the hub's to report
        return None
    ahead_ms = id_tuple(since)[0] - now_ms
    if ahead_ms <= SINCE_MAX_AHEAD_MS:
        return None
    return (f"since {since} is {ahead_ms / 1000:.1f} s ahead of the server's clock (limit "
            f"{SINCE_MAX_AHEAD_MS / 1000:g} s): alarm ids are ms since the epoch (in us or ns?)")


async def _send(websocket: WebSocket, frame: dict[str, Any]) -> None:
    await websocket.send_text(orjson.dumps(frame).decode())


@router.websocket("/v1/alarms")
async def alarms_ws(websocket: WebSocket) -> None:
    app = websocket.app
    settings: Settings = app.state.settings
    metrics = app.state.metrics
    offered = _offered_protocols(websocket)
    # a client that offers subprotocols must get one of them back, or the browser drops the socket
    await websocket.accept(subprotocol=SUBPROTOCOL if SUBPROTOCOL in offered else None)
    if not settings.ws_query_token and "token" in websocket.query_params:
        metrics.ws_refused.labels("query_token").inc()  # refused even when valid: it is in a URL now
        await websocket.close(CLOSE_NO_TOKEN, "no token in the URL here: send it as Authorization: "
                              "Bearer or the subprotocol bearer.<token>")
        return
    token = _token_of(websocket, offered)
    if not token:
        metrics.ws_refused.labels("no_token").inc()
        where = "Authorization: Bearer, the subprotocol bearer.<token>"
        where += ", or token=..." if settings.ws_query_token else ""
        await websocket.close(CLOSE_NO_TOKEN, f"a subscriber token is required ({where})")
        return
    if not token_allowed(token, settings.subscriber_token_set):
        metrics.ws_refused.labels("bad_token").inc()
        await websocket.close(CLOSE_BAD_TOKEN, "this token is not a subscriber token")
        return
    try:
        targets, bbox, since = parse_filters(websocket.query_params)
    except ValueError as exc:
        metrics.ws_refused.labels("bad_filter").inc()
        await websocket.close(CLOSE_BAD_FILTER, str(exc)[:120])
        return
    client: AsyncClient = app.state.redis
    if since is not None:
        reason = await _since_ahead(client, since)
        if reason:
            metrics.ws_refused.labels("bad_filter").inc()
            await websocket.close(CLOSE_BAD_FILTER, reason[:120])
            return
    hub: AlarmHub = app.state.hub
    sub = Subscriber(targets, bbox, settings.ws_queue_max)
    if not hub.join(sub, settings.ws_max_subscribers):
        metrics.ws_refused.labels("full").inc()
        await websocket.close(CLOSE_TRY_LATER, f"{settings.ws_max_subscribers} subscribers already "
                              "(HVWATCH_WS_MAX_SUBSCRIBERS); try again later")
        return
    try:
        await hub.start()
    except ConnectionError as exc:
        hub.unsubscribe(sub)
        metrics.ws_refused.labels("unavailable").inc()
        await websocket.close(1011, f"{exc}; reconnect"[:120])
        return
    except BaseException:  # cancelled while the hub started (a shutdown): the slot goes too
        hub.unsubscribe(sub)
        raise
    closed = asyncio.Event()

    async def watch_client() -> None:
        try:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    break
        except Exception:
            pass
        closed.set()

    async def pump() -> None:
        oldest = await client.xrange(keys.ALARMS, count=1)
        oldest_id = oldest[0][0].decode() if oldest else None
        try:
            info = await client.xinfo_stream(keys.ALARMS)
        except ResponseError:  # no stream (yet, or again: a restarted Redis before its first alarm)
            info = None
        gap = False
        if since is not None:
            gap = alarms_lost_after(since, oldest_id, info, await server_started_ms(client, keys.ALARMS))
        hello = {"type": "hello", "since": since, "oldest_id": oldest_id,
                 "resume_id": await resume_id(client, keys.ALARMS, info), "gap": gap}
        await _send(websocket, hello)
        # nothing up to `since` is sent: a live alarm below it (since a little ahead of the stream,
        # say) was delivered while a reconnect with the same since did not replay it
        last_sent = (0, 0) if since is None else id_tuple(since)
        if since is not None:
            cursor = since
            while True:
                page = await client.xrange(keys.ALARMS, min=f"({cursor}", max="+", count=500)
                if not page:
                    break
                for entry_id, fields in page:
                    alarm = decode_alarm(entry_id, fields)
                    cursor = alarm["id"]
                    last_sent = id_tuple(cursor)
                    if sub.matches(alarm):
                        await _send(websocket, alarm)
                        metrics.alarms_sent.inc()
        while True:
            alarm = await sub.queue.get()
            if id_tuple(alarm["id"]) > last_sent:  # already sent from the backlog otherwise
                last_sent = id_tuple(alarm["id"])
                await _send(websocket, alarm)
                metrics.alarms_sent.inc()

    tasks = [
        asyncio.create_task(watch_client()),
        asyncio.create_task(pump()),
        asyncio.create_task(sub.overflow.wait()),
    ]
    watcher, pumper, overflow = tasks
    try:
        done, _pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        if overflow in done and not closed.is_set():
            pumper.cancel()
            metrics.slow_closed.inc()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(
                    websocket.close(
                        CLOSE_TOO_SLOW,
                        f"subscriber fell {settings.ws_queue_max} alarms behind; resume with since",
                    ),
                    5.0,
                )
        elif pumper in done and pumper.exception() is not None and not closed.is_set():
            metrics.ws_refused.labels("unavailable").inc()
            with contextlib.suppress(Exception):
                await websocket.close(1011, "alarm stream unavailable")
    finally:
        hub.unsubscribe(sub)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
