"""Every Redis key and stream name of the service, and nothing else names one.

Layout. The world is cut into region tiles of `region_deg` x `region_deg` degrees (lat, lon), named by
their lat and lon indices; lon indices run over [-n/2, n/2) with n = 360 / region_deg tiles around
a circle of latitude, so the tiles meet at the antimeridian (`neighbour_regions` stitches them). A region
maps to exactly one of `partitions` due-work streams by a stable hash (crc32), and every key holding
a region's data carries that partition's hash tag `{p<k>}`, so under Redis Cluster a partition's keys
(its due stream, its regions' observations, state, predictions and index entries, its replay guards)
share one slot. The alarm stream and its publication marks share the tag `{g}`; worker heartbeats,
their configurations and the stats hash are one key each.

Cluster slot discipline: every Lua script and every multi-key command touches keys of one slot (the
ingest script one partition's, the worker's commit script a region's state and its partition's region
index, the publish script the alarm stream and its marks), and the worker reads the due streams one
slot at a time when Redis runs in cluster mode. With `HVWATCH_REDIS_CLUSTER=1` the clients route every
key to its slot's node (`services.redis_client`). Tested on a three-node Redis Cluster and on a
one-node one, which refuses a cross-slot request (CROSSSLOT) as any cluster does
(`tests/services/test_cluster.py`).

| key | type | holds | lifetime |
|---|---|---|---|
| `hv:{p<k>}:due` | stream | an entry per (region, step) at its first report | `state_ttl_s` (stream too) * |
| `hv:{p<k>}:obs:<region>:<step>` | list | raw observation chunks of a 10 Hz step | `obs_ttl_s` (1st chunk) |
| `hv:{p<k>}:mark:<region>:<step>` | string | first-arrival time (ms) of a region step | `obs_ttl_s` |
| `hv:{p<k>}:guards:<cav>:<seq // 64>` | hash | replay guards: seq -> digest of its writes | `replay_ttl_s` |
| `hv:{p<k>}:state:<region>` | hash | `step` (last committed), `blob` (detector state) | `region_data_ttl_s` |
| `hv:{p<k>}:track:<region>` | string | heading chain and latest prediction per target | `region_data_ttl_s` |
| `hv:{p<k>}:pred:<region>:<step>` | string | targets' next point, position, heading at `step` | `obs_ttl_s` |
| `hv:{p<k>}:lease` | string | the consumer that owns the partition | `lease_ttl_ms` |
| `hv:{p<k>}:regions` | zset | its regions -> last committed step (-1: no commit yet) | `region_data_ttl_s` |
| `hv:{p<k>}:where:<target>` | string | its region that last saw the target | `region_data_ttl_s` + 10 s |
| `hv:{g}:alarms` | stream | alarms | ~`alarms_maxlen`; `alarms_ttl_s` * |
| `hv:{g}:published:<region>` | string | its newest step whose alarms are in the stream | `state_ttl_s` |
| `hv:workers` | zset | consumer name -> last heartbeat (ms) | pruned |
| `hv:workers:configs` | hash | consumer name -> its configuration (`services.deployment`) | pruned |
| `hv:stats` | hash | counters the workers add to (batches, inference time, histograms) | forever |

`region_data_ttl_s` (`services.settings`) is `state_ttl_s`, but at most the forget window
(`target_forget_steps`): an idle region's targets (ids, statistics, last positions) go when the next
commit would have dropped them anyway. Lifetimes count from a key's last write, except the raw
chunks' (from the step's first chunk: a late sample does not keep the others alive).
* The streams' entries are trimmed by age at each entry added, and by the workers every 10 s (the
alarm stream by each worker, a due stream by its owner), so that a stream gone quiet keeps none
longer (`Worker._trim_by_age`).
"""

from __future__ import annotations

import math
import zlib
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    import numpy as np

LonIndex = TypeVar("LonIndex", int, "np.ndarray")

PREFIX = "hv"
GROUP = "workers"  # the one consumer group on every due stream

# How far beyond its tile a worker reads (`services.worker`'s halo): 3.1 s of history at 60 m/s plus
# a neighbour radius. A tile must be at least this wide east-west for its 3 x 3 halo to hold it.
HALO_MARGIN_M = 250.0
M_PER_DEG = 111_320.0

GLOBAL_TAG = "{g}"  # the one slot of the alarm stream and its publication marks
ALARMS = f"{PREFIX}:{GLOBAL_TAG}:alarms"
WORKERS = f"{PREFIX}:workers"
WORKER_CONFIGS = f"{PREFIX}:workers:configs"
STATS = f"{PREFIX}:stats"


def lon_tiles(region_deg: float) -> int:
    """Tiles around a circle of latitude (`Settings` requires region_deg to divide 360 exactly)."""
    return round(360.0 / region_deg)


def wrap_lon_index(lon_index: LonIndex, n_lon: int) -> LonIndex:
    """A tile's lon index (an int or a numpy array of them) into [-n/2, n/2): across the antimeridian,
    tile n/2 is tile -n/2."""
    return (lon_index + n_lon // 2) % n_lon - n_lon // 2


def region_of(lat_deg: float, lon_deg: float, region_deg: float) -> str:
    """The region tile holding a position: "<lat index>_<lon index>" (lon 180 is lon -180's tile)."""
    return regions_of([lat_deg], [lon_deg], region_deg)[0]


def regions_of(lats_deg: list[float], lons_deg: list[float], region_deg: float) -> list[str]:
    """`region_of` of many positions (the ingest path: plain floats, no numpy per message)."""
    floor, n_lon = math.floor, lon_tiles(region_deg)
    return [f"{floor(la / region_deg)}_{wrap_lon_index(floor(lo / region_deg), n_lon)}"
            for la, lo in zip(lats_deg, lons_deg, strict=True)]


def covered_lat_deg(region_deg: float) -> float:
    """The service covers latitudes up to this (either side): poleward of it a tile is narrower
    east-west than `HALO_MARGIN_M` (87.4 degrees at the default 0.05-degree tiles, 77.0 at 0.01)."""
    return math.degrees(math.acos(min(1.0, HALO_MARGIN_M / (region_deg * M_PER_DEG))))


def region_indices(region: str) -> tuple[int, int]:
    lat_index, lon_index = region.split("_")
    return int(lat_index), int(lon_index)


def region_name(lat_index: int, lon_index: int) -> str:
    return f"{lat_index}_{lon_index}"


def region_centre(region: str, region_deg: float) -> tuple[float, float]:
    """(lon, lat) of a region tile's centre: the origin of its local metric frame."""
    lat_index, lon_index = region_indices(region)
    lon = (lon_index + 0.5) * region_deg
    lat = (lat_index + 0.5) * region_deg
    return (lon + 180.0) % 360.0 - 180.0, lat


def neighbour_regions(region: str, region_deg: float) -> list[str]:
    """The 3 x 3 block of tiles around a region, itself first (the worker's halo), stitched across
    the antimeridian (the tiles east of lon index n/2 - 1 are those of -n/2)."""
    lat_index, lon_index = region_indices(region)
    n_lon = lon_tiles(region_deg)
    around = [region]
    for dlat in (-1, 0, 1):
        for dlon in (-1, 0, 1):
            if dlat or dlon:
                around.append(region_name(lat_index + dlat, wrap_lon_index(lon_index + dlon, n_lon)))
    return around


def partition_of(region: str, partitions: int) -> int:
    """Stable across processes and machines (crc32, not Python's salted hash)."""
    return zlib.crc32(region.encode()) % partitions


def tag(partition: int) -> str:
    return f"{{p{partition}}}"


def due_stream(partition: int) -> str:
    return f"{PREFIX}:{tag(partition)}:due"


def obs_list(partition: int, region: str, step: int) -> str:
    return f"{PREFIX}:{tag(partition)}:obs:{region}:{step}"


def step_mark(partition: int, region: str, step: int) -> str:
    return f"{PREFIX}:{tag(partition)}:mark:{region}:{step}"


REPLAY_BUCKET_SEQS = 64  # seqs per replay-guard hash


def replay_guard(partition: int, cav_id: str, seq: int) -> tuple[str, str]:
    """(key, field) of a (cav_id, seq)'s guard: one small hash per 64 consecutive seqs of a CAV. A key
    per message cost 150 bytes of Redis memory (key, value, expiry entry; Redis 7.0's used_memory)
    for replay_ttl_s, ~1.8 GB for 10,000 CAVs at 10 Hz; a hash of 64 fields (listpack) 21 per seq."""
    # not `seen:`, the string keys of one guard per message before: an upgrade without a flush must
    # not meet a string where it expects a hash (WRONGTYPE)
    return f"{PREFIX}:{tag(partition)}:guards:{cav_id}:{seq // REPLAY_BUCKET_SEQS}", str(seq)


def region_state(partition: int, region: str) -> str:
    return f"{PREFIX}:{tag(partition)}:state:{region}"


def region_track(partition: int, region: str) -> str:
    return f"{PREFIX}:{tag(partition)}:track:{region}"


def region_pred(partition: int, region: str, step: int) -> str:
    return f"{PREFIX}:{tag(partition)}:pred:{region}:{step}"


def lease(partition: int) -> str:
    return f"{PREFIX}:{tag(partition)}:lease"


def region_index(partition: int) -> str:
    return f"{PREFIX}:{tag(partition)}:regions"


def target_region(partition: int, target_id: str) -> str:
    """The region of `partition` whose commit last saw the target (`services.regions.TargetIndex`)."""
    return f"{PREFIX}:{tag(partition)}:where:{target_id}"


def published_mark(region: str) -> str:
    """The region's publication mark (the worker's alarm publication): in the alarm stream's slot."""
    return f"{PREFIX}:{GLOBAL_TAG}:published:{region}"


def region_indexes(partitions: int) -> list[str]:
    """Every partition's region index: together, every region with its last committed step."""
    return [region_index(p) for p in range(partitions)]
