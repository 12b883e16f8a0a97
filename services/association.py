"""Association: which target a CAV's sensed object is (the seam for position gating).

Today CAVs report global vehicle ids (`object_id` is the target id), so association is the identity
and needs no state. The seam: a gating associator would map (cav_id, object_id, position, step) to a
target id by nearest fused track within a gate, keeping per-CAV id maps; it plugs in here without
changing the store or the worker, which only ever see target ids.
"""

from __future__ import annotations

from collections.abc import Sequence


def target_ids(cav_id: str, object_ids: Sequence[str]) -> list[str]:
    """Target id of each object a CAV reports (identity: object ids are global vehicle ids)."""
    del cav_id  # a gating associator keys its per-CAV id map by it
    return list(object_ids)
