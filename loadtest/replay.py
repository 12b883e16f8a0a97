"""Replay a recorded `hvwatch simulate` run K times, each copy offset in space with distinct ids.

K replicas load the service with K times the targets without K simulations. Each replica `k` gets the
id prefix `r{k}-` (vehicles and edges, so lanes of different copies are never confused) and a fixed
offset in the run's local metric frame. Replicas sit on a grid `REPLICA_SPACING_M` apart: far beyond
the communication range, so copies never see or fuse each other, and each on region tiles of its own
(about two tiles apart), so the service's tiles are exercised as a fleet spread over a country
would. Positions are re-projected to lon/lat from the shifted local coordinates around the run's own
origin, so every replica is a faithful rigid copy on the Earth.

Pure numpy over the run's columns; perception is applied later on each replayed step, exactly as on
a live simulation step.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from services.geo import local_m_to_lonlat

# Two region tiles apart at the default `region_deg` (0.05 degrees: 5.6 km north-south, 3.7-4.2 km
# east-west where runs are placed) plus a run's own extent (1 km): no two replicas ever share a tile,
# whose steps would then come from two gateways (the second request can miss the processed step).
# (5 km, before, put replicas of neighbouring rows in one tile about 10 % of the time.)
REPLICA_SPACING_M = 12_000.0
# a fixed grid width: replica k has one place whatever batch it comes in (a later bench level's
# fresh replicas never land on an earlier level's tiles, whose states would carry its targets)
REPLICA_COLUMNS = 16


def replica_offsets_m(replicas: int, spacing_m: float = REPLICA_SPACING_M, first: int = 0) -> np.ndarray:
    """[replicas, 2] east/north offsets of replicas first .. first + replicas - 1.

    Replica k sits at column k % REPLICA_COLUMNS, row k // REPLICA_COLUMNS.
    """
    if replicas < 1 or first < 0:
        raise ValueError(f"replicas must be >= 1 and first >= 0, got {replicas}, {first}")
    columns = REPLICA_COLUMNS
    k = first + np.arange(replicas)
    return np.stack([(k % columns) * spacing_m, (k // columns) * spacing_m], axis=1).astype(np.float64)


def replica_prefix(k: int) -> str:
    return f"r{k}-"


def strip_replica_prefix(vehicle_id: str) -> tuple[int, str]:
    """'r3-veh12' -> (3, 'veh12'); the inverse of the id a replica gives a vehicle."""
    head, sep, rest = vehicle_id.partition("-")
    if not sep or not head.startswith("r") or not head[1:].isdigit():
        raise ValueError(f"not a replica id: {vehicle_id!r}")
    return int(head[1:]), rest


@dataclass(frozen=True)
class StepTruth:
    """One 10 Hz step of ground truth over the vehicles present (all replicas together)."""

    step: int
    vid: np.ndarray          # object array of str
    x_m: np.ndarray          # float64, local frame of the run's origin (replica offset included)
    y_m: np.ndarray
    lon: np.ndarray          # float64
    lat: np.ndarray
    speed_mps: np.ndarray    # float32
    lane: np.ndarray         # int16
    edge: np.ndarray         # object array of str
    heading_rad: np.ndarray  # float32, counter-clockwise from east
    kind: np.ndarray         # int8: 0 normal HV, 1 abnormal HV, 2 CAV
    switched: np.ndarray     # bool

    @property
    def is_cav(self) -> np.ndarray:
        return self.kind == 2


class ReplicatedRun:
    """Steps of a recorded run, K copies side by side. `columns` holds the run's per-row arrays."""

    def __init__(self, columns: dict[str, np.ndarray], origin_lon: float, origin_lat: float,
                 replicas: int, spacing_m: float = REPLICA_SPACING_M, first_replica: int = 0,
                 shift_m: tuple[float, float] = (0.0, 0.0)) -> None:
        self.replicas = replicas
        self.first_replica = first_replica  # a later batch of copies: new ids, new places
        self.origin_lon, self.origin_lat = origin_lon, origin_lat
        # shift_m moves every copy (e.g. to keep a run inside one region tile)
        grid_m = replica_offsets_m(replicas, spacing_m, first_replica)
        self.offsets_m = grid_m + np.asarray(shift_m, dtype=np.float64)
        step = np.asarray(columns["step"])
        if step.size and np.any(np.diff(step) < 0):
            raise ValueError("run rows must be sorted by step")
        self._cols = {name: np.asarray(values) for name, values in columns.items()}
        self._step = step
        self.steps = np.unique(step)
        self._bounds = np.searchsorted(step, np.concatenate([self.steps, [step.max(initial=-1) + 1]]))
        # Intern ids once: per replica, one prefixed name per distinct vehicle / edge (not per row).
        self._vid_names, self._vid_index = np.unique(self._cols["vid"].astype(str), return_inverse=True)
        self._edge_names, self._edge_index = np.unique(self._cols["edge"].astype(str), return_inverse=True)
        ks = range(first_replica, first_replica + replicas)
        self._vid_by_replica = [np.array([replica_prefix(k) + v for v in self._vid_names], dtype=object)
                                for k in ks]
        self._edge_by_replica = [np.array([replica_prefix(k) + e for e in self._edge_names], dtype=object)
                                 for k in ks]

    def __len__(self) -> int:
        return int(self.steps.size)

    def step_truth(self, i: int) -> StepTruth:
        """The i-th recorded step (i indexes `self.steps`), all replicas concatenated."""
        lo, hi = int(self._bounds[i]), int(self._bounds[i + 1])
        c = self._cols
        n, k_count = hi - lo, self.replicas
        x = (c["x_m"][lo:hi][None, :] + self.offsets_m[:, :1]).reshape(-1)
        y = (c["y_m"][lo:hi][None, :] + self.offsets_m[:, 1:]).reshape(-1)
        lon, lat = local_m_to_lonlat(x, y, self.origin_lon, self.origin_lat)
        vid = np.concatenate([self._vid_by_replica[k][self._vid_index[lo:hi]] for k in range(k_count)]) \
            if n else np.empty(0, dtype=object)
        edge = np.concatenate([self._edge_by_replica[k][self._edge_index[lo:hi]] for k in range(k_count)]) \
            if n else np.empty(0, dtype=object)

        def tile(name: str) -> np.ndarray:
            return np.tile(c[name][lo:hi], k_count)

        return StepTruth(step=int(self.steps[i]), vid=vid, x_m=x, y_m=y, lon=lon, lat=lat,
                         speed_mps=tile("speed_mps"), lane=tile("lane"), edge=edge,
                         heading_rad=tile("heading_rad"), kind=tile("kind"), switched=tile("switched"))

    def __iter__(self) -> Iterator[StepTruth]:
        for i in range(len(self)):
            yield self.step_truth(i)


def replicated_abnormal(abnormal: list[dict], replicas: int) -> list[dict]:
    """meta.json's `abnormal` list ({id, switch_step}) for every replica, ids prefixed."""
    return [{"id": replica_prefix(k) + str(a["id"]), "switch_step": int(a["switch_step"])}
            for k in range(replicas) for a in abnormal]
