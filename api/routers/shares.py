"""POST /v1/shares and /v1/shares:batch: CAV messages in, 202 with what was accepted.

Order of checks: body size (413, FastAPI's `max_body_size`, before anything is parsed), bearer token
(401 none, 403 not a CAV token), wire schema (422, `api.schemas`), settings limits (422,
`services.ingest.check_limits`). Only then is anything written; see `services.ingest` for replay
idempotency and what a partition write does.
"""

from __future__ import annotations

import time

import orjson
from fastapi import APIRouter, Request, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from api.deps import CavToken, SettingsDep, StoreDep
from api.schemas import BatchAck, ShareAck, ShareBatch, ShareMessage
from services.ingest import check_limits

router = APIRouter(prefix="/v1", tags=["shares"])

_ERRORS = {
    401: {"description": "no bearer token"},
    403: {"description": "the token is not a CAV token"},
    413: {"description": "body over the size limit (checked before parsing)"},
    422: {"description": "invalid message: the reason names the field"},
    503: {"description": "storage unavailable: retry the same request (`Retry-After`), it is applied once"},
}


def _count(request: Request, endpoint: str, code: int, acks: list[dict]) -> None:
    metrics = request.app.state.metrics
    metrics.requests.labels(endpoint, str(code)).inc()
    accepted = sum(a["status"] == "accepted" for a in acks)
    metrics.messages.labels("accepted").inc(accepted)
    metrics.messages.labels("duplicate").inc(len(acks) - accepted)
    metrics.observations.inc(sum(a["observations"] for a in acks))


@router.post(
    "/shares",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ShareAck,
    responses=_ERRORS,
    summary="share one CAV message",
)
async def post_share(
    message: ShareMessage, request: Request, _token: CavToken, settings: SettingsDep, store: StoreDep
) -> ShareAck:
    started = time.perf_counter()
    errors = check_limits([message], settings, time.time())
    if errors:
        raise RequestValidationError(errors)
    acks = await store.apply([message])
    _count(request, "shares", 202, acks)
    request.app.state.metrics.ingest_seconds.observe(time.perf_counter() - started)
    return ShareAck(**acks[0])


@router.post(
    "/shares:batch",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=BatchAck,
    responses=_ERRORS,
    summary="share many CAV messages at once (a gateway, or one 10 Hz step of a fleet)",
    # the body is parsed here (pydantic's JSON parser, no dict stage: the hot path), so it is
    # documented by hand; the schema itself is added to the components in api.app
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ShareBatch"}}},
        }
    },
)
async def post_share_batch(
    request: Request, _token: CavToken, settings: SettingsDep, store: StoreDep
) -> Response:
    started = time.perf_counter()
    body = await request.body()  # FastAPI's max_body_size counts the bytes as they stream in
    try:
        batch = ShareBatch.model_validate_json(body)
    except ValidationError as exc:
        raise RequestValidationError(
            [{**err, "loc": ("body", *err["loc"])} for err in exc.errors(include_url=False)]
        ) from None
    if len(batch.messages) > settings.max_batch_messages:
        raise RequestValidationError(
            [
                {
                    "type": "value_error",
                    "loc": ("body", "messages"),
                    "input": len(batch.messages),
                    "msg": f"{len(batch.messages)} messages, at most {settings.max_batch_messages} allowed",
                }
            ]
        )
    errors = check_limits(
        batch.messages, settings, time.time(), loc_prefix=("body", "messages"), indexed=True
    )
    if errors:
        raise RequestValidationError(errors)
    acks = await store.apply(batch.messages)
    _count(request, "shares:batch", 202, acks)
    accepted = sum(a["status"] == "accepted" for a in acks)
    reply = orjson.dumps(
        {
            "accepted": accepted,
            "duplicates": len(acks) - accepted,
            "observations": sum(a["observations"] for a in acks),
            "results": acks,
        }
    )
    request.app.state.metrics.ingest_seconds.observe(time.perf_counter() - started)
    return Response(reply, status_code=status.HTTP_202_ACCEPTED, media_type="application/json")
