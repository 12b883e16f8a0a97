"""Association of CAV-local object ids to targets: identity today (object ids are global ids)."""

from services.association import target_ids


def test_identity_keeps_order_and_length() -> None:
    assert target_ids("cav-1", ["o5", "o2", "o9"]) == ["o5", "o2", "o9"]
    assert target_ids("cav-2", []) == []
