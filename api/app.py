"""The FastAPI application: one router per resource, state on `app.state`, built by `create_app`.

- `routers/shares.py`: POST /v1/shares, /v1/shares:batch (ingestion).
- `routers/alarms.py`: WS /v1/alarms (the alarm fan-out hub lives there).
- `routers/targets.py`: GET /v1/targets/{id}.
- `routers/ops.py`: /healthz, /readyz, /metrics.
- `routers/operator.py`: GET /operator, the live alarm page (`api/static/`).

Body size (`BodyLimit`): 413 from the Content-Length header before a byte of the body is read, and a
body without one (chunked) is counted as it streams in, 413 as soon as the count passes the limit;
so no oversized body is ever parsed or buffered whole. Either way the reply is JSON like every other
error, with the limit (FastAPI's own `max_body_size` answered "Content Too Large" in plain text or
in JSON, depending on the case, and never said the limit).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import redis
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from redis.exceptions import RedisClusterException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.metrics import ApiMetrics
from api.rate_limit import CavRateLimit
from api.routers import alarms, operator, ops, shares, targets
from api.schemas import ShareBatch, ShareMessage
from services import heap, logs, redis_client
from services.deployment import DeploymentConflict
from services.ingest import ShareStore
from services.settings import Settings, get_settings

API_VERSION = "1.0.0"


def _clean_input(value: Any) -> Any:
    """A JSON-safe, short echo of the offending value (whole messages are not echoed back)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if value is None or isinstance(value, bool | int | float):
        return value
    if isinstance(value, str):
        return value[:100]
    return None


MAX_REASONS = 50  # a 422 lists at most this many reasons, then says how many more there were


async def validation_error(_request: Request, exc: Exception) -> JSONResponse:
    """422 with one reason per problem: where (`loc`), what (`msg`), and the bad scalar if short; at
    most `MAX_REASONS` of them (a body with 300,000 unknown keys is 300,000 reasons)."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    detail = []
    for err in errors[:MAX_REASONS]:
        item: dict[str, Any] = {
            "type": err.get("type", "value_error"),
            "loc": list(err.get("loc", ())),
            "msg": str(err.get("msg", "")),
        }
        echo = _clean_input(err.get("input"))
        if echo is not None:
            item["input"] = echo
        detail.append(item)
    if len(errors) > MAX_REASONS:
        detail.append({"type": "too_many_errors", "loc": [],
                       "msg": f"and {len(errors) - MAX_REASONS} more problems not listed"})
    return JSONResponse({"detail": detail}, status_code=422)


class BodyLimit:
    """413 for a request body over `max_bytes`: declared (Content-Length) before reading, or counted
    as it streams in (raised from `receive`, inside the endpoint: FastAPI's handler answers JSON)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.detail = f"request body over the limit of {max_bytes} bytes (HVWATCH_MAX_BODY_BYTES)"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            # and close: the client would otherwise send the whole body for the server to discard
            response = JSONResponse({"detail": self.detail}, status_code=413, headers={"connection": "close"})
            await response(scope, receive, send)
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise HTTPException(413, detail=self.detail)
            return message

        await self.app(scope, counted, send)


OUTAGE_QUIET_S = 5.0  # an outage ends at the first share stored this long after its last 503


class RedisOutage:
    """Log lines for Redis outages seen by the API: one when the first 503 of an outage is answered,
    one when a share is stored again `OUTAGE_QUIET_S` after the last 503 (with how many there were).
    A partial outage (one cluster node down, a full pool) alternates 503s and 202s: that is one
    outage until it is quiet, not a pair of lines per request."""

    def __init__(self) -> None:
        self.since: float | None = None  # monotonic time of the outage's first 503
        self.last = 0.0  # of its latest 503
        self.back: float | None = None  # of the first share stored after its latest 503
        self.count = 0

    def failed(self, exc: Exception) -> None:
        now = time.monotonic()
        if self.since is None:
            self.since, self.count = now, 0
            logs.log("api", f"redis unavailable ({type(exc).__name__}: {exc}); answering 503 until back")
        self.last, self.back, self.count = now, None, self.count + 1

    def answered(self) -> None:
        if self.since is None:
            return
        now = time.monotonic()
        if self.back is None:
            self.back = now
        if now - self.last >= OUTAGE_QUIET_S:
            # from the first 503 to the first share stored again (the latest 503 alone said 0.0 s for
            # a Redis hung 12 s: one request waited out the timeout, the next went in)
            logs.log("api", f"redis reachable again: the outage lasted {self.back - self.since:.1f} s, "
                     f"{self.count} requests answered 503")
            self.since = None


class ShareRequestCount:
    """`hvwatch_ingest_requests{endpoint, code}` for every answer of the share endpoints (but an
    unhandled 500, which Starlette's outermost error middleware makes), refusals
    included (401/403/413/415/422/503 were raised before the endpoint counted, so a fleet with a
    revoked token or a Redis outage only showed ingestion falling to zero)."""

    ENDPOINTS = {"/v1/shares": "shares", "/v1/shares:batch": "shares:batch"}

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app = app
        self.requests = metrics.requests

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        endpoint = self.ENDPOINTS.get(scope.get("path", "")) if scope["type"] == "http" else None
        if endpoint is None:
            await self.app(scope, receive, send)
            return

        async def counted(message: Message) -> None:
            if message["type"] == "http.response.start":
                status = message["status"]
                self.requests.labels(endpoint, str(status)).inc()
                if status in (202, 409):  # Redis answered: the end of an outage, once it is quiet
                    scope["app"].state.redis_outage.answered()
            await send(message)

        await self.app(scope, receive, counted)


def _models_check(settings: Settings) -> tuple[bool, str]:
    """Load the configured predictor and detector once, as a worker would (readiness)."""
    try:
        from services.worker import load_models

        predictor, detector = load_models(settings)
    except Exception as exc:  # any failure means "not ready"
        # the whole reason (it names files) goes to the log; /readyz, open to anyone, says its kind
        logs.log("api", f"models not loadable: {type(exc).__name__}: {exc}")
        return False, f"models not loadable: {type(exc).__name__} (the API's log says why)"
    return (
        True,
        f"{settings.scenario}-{settings.predictor} with {detector.kind} (b = {detector.threshold:.3f})",
    )


async def storage_unavailable(request: Request, exc: Exception) -> JSONResponse:
    """503 when Redis cannot be reached (or a cluster node is down): nothing of the request is lost
    by retrying it as it was, since a message is applied once per partition (its replay guard). The
    first of an outage is logged; the next share stored logs its end (`ShareRequestCount`)."""
    request.app.state.redis_outage.failed(exc)
    return JSONResponse(
        {"detail": f"storage unavailable ({type(exc).__name__}); retry the same request"},
        status_code=503,
        headers={"Retry-After": "1"},
    )


async def deployment_conflict(request: Request, exc: Exception) -> JSONResponse:
    """503 with the reason when this API runs another layout than the processes on its Redis
    (`services.deployment`): nothing of the request was written; retry once the layouts agree."""
    return JSONResponse({"detail": f"not accepting shares: {exc}"}, status_code=503,
                        headers={"Retry-After": "10"})


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        client = redis_client.async_client(settings, health_check_interval=10)
        app.state.redis = client
        app.state.store = ShareStore(client, settings)
        app.state.hub = alarms.AlarmHub(client, settings, app.state.metrics)
        app.state.models = await asyncio.to_thread(_models_check, settings)
        heap.freeze_startup_heap()  # start-up's objects out of the collector's full scans
        logs.log("api", f"serving; models: {app.state.models[1]}; {settings.partitions} partitions")
        try:
            yield
        finally:
            await app.state.hub.stop()
            await client.aclose()
            logs.log("api", "stopped")

    app = FastAPI(
        title="hvwatch",
        version=API_VERSION,
        description="CAVs share GPS tracks of the vehicles around them; the service predicts every "
        "human-driven vehicle's next position and raises an alarm when one turns dangerous.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = ApiMetrics()
    app.state.redis_outage = RedisOutage()
    app.state.cav_rate = (CavRateLimit(settings.cav_max_messages_per_s, settings.cav_burst_messages)
                          if settings.cav_max_messages_per_s > 0 else None)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(ShareRequestCount, metrics=app.state.metrics)  # outermost: sees the 413s too
    app.add_exception_handler(RequestValidationError, validation_error)
    for error in (redis.RedisError, RedisClusterException):
        app.add_exception_handler(error, storage_unavailable)
    app.add_exception_handler(DeploymentConflict, deployment_conflict)
    for module in (shares, alarms, targets, ops, operator):
        app.include_router(module.router)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            # the share endpoints parse their own bodies: add their schemas (and what they refer to)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in (ShareMessage, ShareBatch):
                body = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, definition in body.pop("$defs", {}).items():
                    components.setdefault(name, definition)
                components[model.__name__] = body
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def app_factory() -> Any:
    """uvicorn --factory entry point (settings from the environment)."""
    return create_app()
