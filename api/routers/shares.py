"""POST /v1/shares and /v1/shares:batch: CAV messages in, 202 with what was accepted.

Order of checks: body size (413, `api.app.BodyLimit`, before anything is parsed), bearer token
(401 none, 403 not a CAV token), content type (415 unless `application/json`), wire schema (422,
`api.schemas`, strict types; for a batch also its `max_batch_messages`), the token's cav_ids (403
when the token is bound, `token@cav-id|prefix*` in HVWATCH_CAV_TOKENS, and a message's cav_id is
not among them: for a batch, one such message refuses the whole batch), settings limits (422,
`services.ingest.check_limits`), the per-CAV rate limit when one is set (`api.rate_limit`: 429 with
Retry-After; in a batch only the messages over it are refused, with status `rate_limited`).
Only then is anything written; see `services.ingest` for replay idempotency and what a partition
write does.
Both endpoints parse their own body (pydantic's JSON parser, no dict stage), so a body too deep or a
number too long for it is a 422 with the parser's reason, checked after the token like any other.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import TypeVar

import orjson
from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from api.deps import CavAuth, CavRateDep, SettingsDep, StoreDep
from api.rate_limit import CavRateLimit
from api.schemas import BatchAck, ShareAck, ShareBatch, ShareMessage
from services.ingest import RegionStepLimit, ShareStore, check_limits
from services.settings import CavIds

router = APIRouter(prefix="/v1", tags=["shares"])

_ERRORS = {
    401: {"description": "no bearer token"},
    403: {"description": "the token is not a CAV token, or is bound to cav_ids and a message's cav_id "
                         "is not one of them (a batch is then refused whole: nothing is stored)"},
    409: {"description": "(/v1/shares) this (cav_id, seq) was applied before with other content"},
    413: {"description": "body over the size limit (checked before parsing)"},
    415: {"description": "the body is not declared `application/json`"},
    422: {"description": "invalid message: the reason names the field"},
    429: {"description": "(/v1/shares) the message's cav_id is over HVWATCH_CAV_MAX_MESSAGES_PER_S: "
                         "nothing was stored; send it again after `Retry-After` seconds"},
    503: {"description": "storage unavailable: retry the same request (`Retry-After`), it is applied once"},
}


Body = TypeVar("Body", bound=BaseModel)


def _documented(schema: str) -> dict:
    """The OpenAPI request body of an endpoint that parses its own (the schema is added to the
    components in api.app)."""
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": f"#/components/schemas/{schema}"}}}}}


async def _parse(request: Request, model: type[Body]) -> Body:
    """The body as `model`, or 415 (not JSON) / 422 (the parser's or the schema's reasons, `loc` from
    "body")."""
    declared = request.headers.get("content-type", "")
    if declared.split(";", 1)[0].strip().lower() != "application/json":
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            detail=f"content-type must be application/json, got {declared or 'none'!r}")
    body = await request.body()  # api.app.BodyLimit counts the bytes as they stream in
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise RequestValidationError(
            [{**err, "loc": ("body", *err["loc"])} for err in exc.errors(include_url=False)]
        ) from None


def _refuse_foreign_cav_ids(allowed: CavIds | None, messages: list[ShareMessage], batch: bool) -> None:
    """403 naming the first cav_id the token may not post as (never the token), before any write.

    A batch is refused whole: storing its other messages would leave the sender to work out which
    were applied, and one foreign cav_id means the token is misused or the gateway misconfigured."""
    if allowed is None:
        return  # a bare token: any cav_id (the original form)
    foreign = [k for k, m in enumerate(messages) if not allowed.allows(m.cav_id)]
    if not foreign:
        return
    first = foreign[0]
    refused = f"this token may not post as cav_id {messages[first].cav_id!r}"
    if batch:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        detail = f"messages[{first}]{more}: {refused}; nothing of the batch was stored"
    else:
        detail = f"{refused}; nothing was stored"
    raise HTTPException(status.HTTP_403_FORBIDDEN, detail=detail)


async def _apply(store: ShareStore, messages: list[ShareMessage]) -> list[dict]:
    """store.apply, with a request spread over too many region steps a 422 (nothing written)."""
    try:
        return await store.apply(messages)
    except RegionStepLimit as exc:
        raise RequestValidationError([{"type": "value_error", "loc": ("body",), "msg": str(exc),
                                       "input": exc.n_region_steps}]) from None


async def _admit(
    rate: CavRateLimit, store: ShareStore, messages: list[ShareMessage]
) -> tuple[list[bool], float]:
    """The rate limit over a batch (which messages go to the store, and the Retry-After), where a
    message applied before costs no token: when some are refused, the messages of those cav_ids
    that were applied before (a resent batch) give their tokens back or pass untaxed, and the
    refused ones are admitted again with what that frees."""
    now_s = time.monotonic()
    admitted, wait_s = rate.admit([m.cav_id for m in messages], now_s)
    if all(admitted):
        return admitted, wait_s
    over = {m.cav_id for m, ok in zip(messages, admitted, strict=True) if not ok}
    ask = [i for i, m in enumerate(messages) if m.cav_id in over]
    before = {i for i, done in zip(ask, await store.already_applied([messages[i] for i in ask]), strict=True)
              if done}
    now_s = time.monotonic()  # after the round trip: a bucket's clock never runs back (`refund`)
    rate.refund([messages[i].cav_id for i in before if admitted[i]], now_s)
    again = [i for i in ask if not admitted[i] and i not in before]
    readmitted, wait_s = rate.admit([messages[i].cav_id for i in again], now_s)
    for i in before:
        admitted[i] = True  # to the store, which answers `duplicate` and stores nothing
    for i, ok in zip(again, readmitted, strict=True):
        admitted[i] = ok
    return admitted, wait_s


def _retry_after(wait_s: float) -> str:
    return str(max(1, math.ceil(wait_s)))  # whole seconds, as the header takes them


def _count(request: Request, acks: list[dict]) -> Counter[str]:
    """The messages' outcomes and positions stored (requests are counted by status in `api.app`);
    the outcomes' counts."""
    metrics = request.app.state.metrics
    counts = Counter(a["status"] for a in acks)
    for outcome in ("accepted", "duplicate", "conflict", "rate_limited"):
        metrics.messages.labels(outcome).inc(counts[outcome])
    metrics.observations.inc(sum(a["observations"] for a in acks))
    metrics.late_samples.inc(sum(a.get("late_samples", 0) for a in acks))
    return counts


@router.post(
    "/shares",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ShareAck,
    responses=_ERRORS,
    summary="share one CAV message",
    openapi_extra=_documented("ShareMessage"),
)
async def post_share(request: Request, allowed: CavAuth, settings: SettingsDep, store: StoreDep,
                     rate: CavRateDep) -> ShareAck:
    started = time.perf_counter()
    message = await _parse(request, ShareMessage)
    _refuse_foreign_cav_ids(allowed, [message], batch=False)
    errors = check_limits([message], settings, store.clock.now_ms() / 1000.0)  # Redis's clock
    if errors:
        raise RequestValidationError(errors)
    if rate is not None:
        (admitted,), wait_s = rate.admit([message.cav_id], time.monotonic())
        if not admitted and not (await store.already_applied([message]))[0]:  # a retry is a duplicate
            _count(request, [{"status": "rate_limited", "observations": 0}])
            raise HTTPException(
                status.HTTP_429_TOO_MANY_REQUESTS, headers={"Retry-After": _retry_after(wait_s)},
                detail=(f"cav_id {message.cav_id!r} is over {settings.cav_max_messages_per_s:g} messages "
                        f"per second (burst {settings.cav_burst_messages}); nothing was stored"))
    acks = await _apply(store, [message])
    if acks[0]["status"] == "conflict":
        _count(request, acks)
        stored = acks[0]["observations"]
        partly = (f"; {stored} of its positions, in a region the first did not touch, were stored"
                  if stored else "")
        raise HTTPException(status.HTTP_409_CONFLICT, detail=(
            f"seq {message.seq} of {message.cav_id!r} was applied before with other content, so this "
            f"message was not applied (a seq must not be reused){partly}"))
    _count(request, acks)
    request.app.state.metrics.ingest_seconds.observe(time.perf_counter() - started)
    return ShareAck(**acks[0])


@router.post(
    "/shares:batch",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=BatchAck,
    responses=_ERRORS,
    summary="share many CAV messages at once (a gateway, or one 10 Hz step of a fleet)",
    openapi_extra=_documented("ShareBatch"),
)
async def post_share_batch(
    request: Request, allowed: CavAuth, settings: SettingsDep, store: StoreDep, rate: CavRateDep
) -> Response:
    started = time.perf_counter()
    batch = await _parse(request, ShareBatch)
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
    _refuse_foreign_cav_ids(allowed, batch.messages, batch=True)
    errors = check_limits(
        batch.messages, settings, store.clock.now_ms() / 1000.0, loc_prefix=("body", "messages"),
        indexed=True
    )
    if errors:
        raise RequestValidationError(errors)
    wait_s = 0.0
    if rate is None:
        acks = await _apply(store, batch.messages)
    else:
        admitted, wait_s = await _admit(rate, store, batch.messages)
        kept = [m for m, ok in zip(batch.messages, admitted, strict=True) if ok]
        stored = iter(await _apply(store, kept) if kept else [])
        # in the batch's order: a message over the rate limit stored nothing
        acks = [next(stored) if ok else
                {"cav_id": m.cav_id, "seq": m.seq, "status": "rate_limited", "observations": 0,
                 "late_samples": 0}
                for m, ok in zip(batch.messages, admitted, strict=True)]
    counts = _count(request, acks)
    reply = orjson.dumps(
        {
            "accepted": counts["accepted"],
            "duplicates": counts["duplicate"],
            "conflicts": counts["conflict"],
            "rate_limited": counts["rate_limited"],
            "observations": sum(a["observations"] for a in acks),
            "late_samples": sum(a.get("late_samples", 0) for a in acks),
            "results": acks,
        }
    )
    request.app.state.metrics.ingest_seconds.observe(time.perf_counter() - started)
    headers = {"Retry-After": _retry_after(wait_s)} if counts["rate_limited"] else None
    return Response(reply, status_code=status.HTTP_202_ACCEPTED, media_type="application/json",
                    headers=headers)
