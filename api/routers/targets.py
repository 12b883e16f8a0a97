"""GET /v1/targets/{id}: a target's latest fused position, last prediction, detector statistic and mode.

The target may be in more than one region's state (the last it was seen in, and those it left before
the forget window). The worker's commits keep an index, one entry per partition naming the region of
that partition that last saw the target (`keys.target_region`, `services.regions.TargetIndex`): the
lookup reads those entries (one GET per partition, pipelined), then only the states they name, and of
those only a state whose bytes hold the id (as its JSON string: the ids list of the blob's header,
`RegionState.to_blob`) is decoded; the freshest one answers, with its region's track blob. Before the
index every region's state was read: megabytes per request at a city's hundreds of regions.
With `HVWATCH_TARGETS_LOOKUP=alarmed` only a target with an alarm since it was first seen is shown;
any other is the same 404 as an unknown id, so a subscriber cannot tell a tracked HV from none.
"""

from __future__ import annotations

from typing import Annotated

import orjson
from fastapi import APIRouter, HTTPException, Path

from api.deps import RedisDep, SettingsDep, SubscriberToken
from api.schemas import ID_MAX_LENGTH, ID_PATTERN, STEP_HZ, TargetView
from services import keys
from services.regions import UnreadableBlob, target_prediction, target_view

router = APIRouter(prefix="/v1", tags=["targets"])


@router.get(
    # `:path`: an id may hold '/' (printable ASCII, `api.schemas.ID_CHARS`), which the server decodes
    # from %2F before routing; without it such a target got the router's bare 404
    "/targets/{target_id:path}",
    response_model=TargetView,
    responses={
        401: {"description": "no bearer token"},
        403: {"description": "not a subscriber token"},
        404: {"description": "no such target in any active region (with HVWATCH_TARGETS_LOOKUP=alarmed: "
                             "or none with an alarm)"},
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
    for partition in range(settings.partitions):
        pipe.get(keys.target_region(partition, target_id))
    regions = [(p, r.decode()) for p, r in enumerate(await pipe.execute()) if r is not None]
    pipe = client.pipeline(transaction=False)
    for partition, region in regions:
        pipe.hmget(keys.region_state(partition, region), ["step", "blob"])
    states = await pipe.execute() if regions else []
    alarm_mode_steps = round(settings.alarm_mode_s * STEP_HZ)
    needle = orjson.dumps(target_id)  # exactly as the blob's header spells the id (escapes included)
    best, best_partition = None, 0
    for (partition, region), (step, blob) in zip(regions, states, strict=True):
        if blob is None or needle not in blob:
            continue
        try:
            view = target_view(region, int(step), blob, None, target_id, alarm_mode_steps)
        except UnreadableBlob:
            continue  # a corrupt or foreign state (the worker restarts it at its next step): not a 500
        if view is not None and (best is None or view["step"] > best["step"]):
            best, best_partition = view, partition
    if best is not None and settings.targets_lookup == "alarmed" and best["last_alarm_step"] is None:
        best = None
    if best is None:
        which = "" if settings.targets_lookup == "all" else " with an alarm"
        raise HTTPException(404, detail=f"target {target_id!r} is not tracked{which} in any active region")
    track_blob = await client.get(keys.region_track(best_partition, best["region"]))
    if track_blob is not None:
        try:
            best["prediction"] = target_prediction(track_blob, target_id)
        except UnreadableBlob:
            pass  # no prediction to show, the rest of the view stands
    return TargetView(**best)

