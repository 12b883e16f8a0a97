"""GET /v1/targets/{id}: a target's latest fused position, last prediction, detector statistic and mode."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path

from api.deps import RedisDep, SettingsDep, SubscriberToken
from api.schemas import ID_MAX_LENGTH, ID_PATTERN, TargetView
from services import keys
from services.worker import target_view

router = APIRouter(prefix="/v1", tags=["targets"])


@router.get(
    # `:path`: an id may hold '/' (printable ASCII, `api.schemas.ID_CHARS`), which the server decodes
    # from %2F before routing; without it such a target got the router's bare 404
    "/targets/{target_id:path}",
    response_model=TargetView,
    responses={
        401: {"description": "no bearer token"},
        403: {"description": "not a subscriber token"},
        404: {"description": "no such target in any active region"},
    },
    summary="what the service currently knows about one target",
)
async def get_target(
    target_id: Annotated[str, Path(min_length=1, max_length=ID_MAX_LENGTH, pattern=ID_PATTERN)],
    _token: SubscriberToken,
    client: RedisDep,
    settings: SettingsDep,
) -> TargetView:
    pipe = client.pipeline(transaction=False)
    for index in keys.region_indexes(settings.partitions):
        pipe.zrange(index, 0, -1)
    regions = [r.decode() for members in await pipe.execute() for r in members]
    pipe = client.pipeline(transaction=False)
    for region in regions:
        p = keys.partition_of(region, settings.partitions)
        pipe.hmget(keys.region_state(p, region), ["step", "blob"])
        pipe.get(keys.region_track(p, region))
    replies = await pipe.execute() if regions else []
    best = None
    alarm_mode_steps = round(settings.alarm_mode_s * 10)
    for i, region in enumerate(regions):
        (step, blob), track_blob = replies[2 * i], replies[2 * i + 1]
        if blob is None:
            continue
        view = target_view(region, int(step), blob, track_blob, target_id, alarm_mode_steps)
        if view is not None and (best is None or view["step"] > best["step"]):
            best = view
    if best is None:
        raise HTTPException(404, detail=f"target {target_id!r} is not tracked in any active region")
    return TargetView(**best)
