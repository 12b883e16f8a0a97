"""The per-region state core (`services.regions`) without servers: blobs, calibration identity, views."""

from __future__ import annotations

import numpy as np
import pytest

from services import blobs
from services.detectors import GLRT, CuSum
from services.regions import PredBlob, RegionState, TrackState, UnreadableBlob, target_view

# as the worker tests' calibration (constant velocity on exact positions)
DETECTOR = CuSum(threshold=6.908, mu0=0.05, sigma0=0.05, mu1=1.0, sigma1=0.5)


def two_target_state(detector) -> RegionState:
    """Targets a and b with CuSum sums 0.5 and 1.5 (b alarmed at step 11)."""
    st = RegionState.empty(detector)
    st.ids = ["a", "b"]
    st.det = detector.init(2)
    st.det["w"][:] = [0.5, 1.5]
    st.last_step = np.array([10, 11])
    st.first_step = np.array([1, 2])
    st.last_alarm = np.array([-1, 11])
    st.z_lon = np.array([1.0, 2.0])
    st.z_lat = np.array([3.0, 4.0])
    return st


def test_region_state_blob_round_trip() -> None:
    detector = DETECTOR
    st = two_target_state(detector)
    back, meta = RegionState.from_blob(11, st.to_blob(detector, "r"), detector)
    assert back.ids == ["a", "b"] and meta["threshold"] == detector.threshold
    np.testing.assert_array_equal(back.det["w"], [0.5, 1.5])
    np.testing.assert_array_equal(back.last_alarm, [-1, 11])
    assert not meta["restarted"]


def test_a_state_summed_under_another_calibration_restarts_at_zero() -> None:
    """A worker redeployed with a new calibration (other f and g, or another detector kind) must not
    add its log-likelihood ratios to a sum made with the old ones, nor crash on a foreign state: the
    statistics restart, the targets' other fields (ids, alarms, positions) are kept."""
    detector = DETECTOR
    st = two_target_state(detector)
    blob = st.to_blob(detector, "r")
    same_meaning = type(detector)(**{**detector.__dict__, "threshold": detector.threshold + 1.0})
    kept, meta = RegionState.from_blob(11, blob, same_meaning)
    assert not meta["restarted"]
    np.testing.assert_array_equal(kept.det["w"], [0.5, 1.5])
    recalibrated = CuSum(threshold=detector.threshold, mu0=0.1, sigma0=0.2, mu1=0.9, sigma1=0.5)
    other_kind = GLRT(threshold=detector.threshold, mu0=0.1, sigma0=0.2, nu_m=0.3, delta_m=0.1, window=8)
    for new in (recalibrated, other_kind):
        back, meta = RegionState.from_blob(11, blob, new)
        assert meta["restarted"] and back.ids == ["a", "b"]
        for name, value in back.det.items():
            np.testing.assert_array_equal(value, new.init(2)[name])
        np.testing.assert_array_equal(back.last_alarm, [-1, 11])
        np.testing.assert_array_equal(back.z_lat, [3.0, 4.0])
        assert new.state_from_bytes(new.state_to_bytes(back.det))["stat"].shape == (2,)


def test_target_view_reads_mode_alarm_and_prediction_from_the_blobs() -> None:
    """GET /v1/targets/{id}'s fields from a region's committed blobs: the mode rule (warming until the
    first error, 'alarm' for alarm_mode_steps after an alarm, else normal), the last alarm, the
    prediction (its step is the window's + 2, the detector's horizon) and the fused position."""
    detector = DETECTOR
    st = RegionState.empty(detector)
    st.ids = ["new", "alarmed", "quiet", "long-ago"]
    st.det = detector.init(4)
    st.det["stat"][:] = [0.0, 7.5, 0.2, 0.1]
    st.det["n_updates"][:] = [0, 40, 40, 400]
    st.last_step = np.array([105, 200, 200, 200])
    st.first_step = np.array([100, 100, 100, 100])
    st.last_alarm = np.array([-1, 190, -1, 100])
    st.z_lon = np.array([-72.1, -72.2, -72.3, -72.4])
    st.z_lat = np.array([41.1, 41.2, 41.3, 41.4])
    blob = st.to_blob(detector, "r")
    tr = TrackState(["alarmed"], np.array([0.5]), np.array([199]), np.array([[-72.19, 41.21, 0.3, 0.4, 0.1]]))
    views = {name: target_view("r", 200, blob, tr.to_blob(), name, alarm_mode_steps=30) for name in st.ids}
    assert {n: v["mode"] for n, v in views.items()} == {
        "new": "warming", "alarmed": "alarm", "quiet": "normal", "long-ago": "normal"}
    assert [views[n]["last_alarm_step"] for n in st.ids] == [None, 190, None, 100]
    alarmed = views["alarmed"]
    assert (alarmed["lon"], alarmed["lat"]) == (-72.2, 41.2)
    assert (alarmed["statistic"], alarmed["n_samples"]) == (7.5, 40)
    assert alarmed["threshold"] == detector.threshold and alarmed["step"] == 200 and alarmed["t"] == 20.0
    assert alarmed["prediction"] == {"step": 201, "lat": 41.21, "lon": -72.19, "sigma_x_m": 0.3,
                                     "sigma_y_m": 0.4, "rho": pytest.approx(0.1)}
    assert views["quiet"]["prediction"] is None  # no track row
    assert target_view("r", 200, blob, None, "nobody") is None


def test_every_way_a_blob_can_be_malformed_is_one_unreadable_blob_error() -> None:
    """Truncated, foreign, structurally wrong or inconsistent bytes all raise `UnreadableBlob` (the
    worker restarts such a region, the API passes it over), never a KeyError or IndexError deep
    inside, and never a state whose arrays disagree with its ids."""
    good = two_target_state(DETECTOR).to_blob(DETECTOR, "r")
    track = TrackState(["a"], np.zeros(1), np.zeros(1, np.int64), np.zeros((1, 5))).to_blob()
    pred = PredBlob(["a"], np.zeros(1), np.zeros(1), np.zeros(1), np.zeros((1, 5), np.float32)).to_blob()
    no_ids = blobs.pack({"region": "r"}, {"heading": np.zeros(1)})
    rows = {"heading": np.zeros(1), "window_step": np.zeros(2, np.int64), "pred": np.zeros((2, 5))}
    short_rows = blobs.pack({"ids": ["a", "b"]}, rows)
    bad = [b"", b"\x07", good[:-3], good[:4] + b"{", b"\x02\x00\x00\x00[]", no_ids]
    for blob in bad:
        for decode in (lambda b: RegionState.from_blob(1, b, DETECTOR), TrackState.from_blob,
                       PredBlob.from_blob):
            with pytest.raises(UnreadableBlob):
                decode(blob)
    with pytest.raises(UnreadableBlob, match="rows"):
        TrackState.from_blob(short_rows)
    floats = {"heading": np.zeros(2), "window_step": np.zeros(2), "pred": np.zeros((2, 5))}
    with pytest.raises(UnreadableBlob, match="window_step.*not i"):  # steps as floats
        TrackState.from_blob(blobs.pack({"ids": ["a", "b"]}, floats))
    with pytest.raises(UnreadableBlob):
        RegionState.from_blob(1, track, DETECTOR)  # another kind of blob
    assert TrackState.from_blob(track).ids == ["a"] and PredBlob.from_blob(pred).ids == ["a"]


def test_target_index_writes_an_entry_when_its_region_changes_or_it_is_old() -> None:
    """GET /v1/targets' index (`TargetIndex`): a target seen in its partition's region is written
    once, again when it is seen in another region of the partition (at once) or once the entry is
    `refresh_ms` old; forgotten when the partition is given up; old entries swept once per lifetime."""
    from services.regions import TargetIndex

    index = TargetIndex(refresh_ms=1000)
    assert index.ttl_ms(5000) == 6000
    assert index.due(3, "r1", ["a", "b"], 0) == ["a", "b"]
    index.wrote(3, "r1", ["a", "b"], 0, 5000)
    assert index.due(3, "r1", ["a", "b"], 999) == []
    assert index.due(3, "r2", ["a"], 999) == ["a"]  # moved to another region of the partition
    assert index.due(4, "r9", ["a"], 999) == ["a"]  # another partition has its own entry
    assert index.due(3, "r1", ["a", "b"], 1000) == ["a", "b"]
    index.wrote(3, "r2", ["a"], 500, 5000)
    assert index.due(3, "r1", ["a", "b"], 600) == ["a"]  # a's entry names r2 now
    index.wrote(3, "r1", ["c"], 7000, 5000)  # a lifetime after the first write: a and b expired
    assert index._written[3] == {"c": ("r1", 7000)}
    index.drop(3)
    assert index.due(3, "r1", ["c"], 7001) == ["c"]


def test_a_compacted_interner_keeps_the_codes_in_use_in_their_order() -> None:
    """`Interner.compacted`: the ids in use, renumbered in their old order (so a FusedStep's codes,
    sorted, stay sorted after the remap), the others gone; new ids are numbered after them."""
    import numpy as np

    from services.regions import Interner

    interner = Interner()
    codes = interner.codes_of([f"v{i}" for i in range(10)])
    fresh, table = interner.compacted(np.array([7, 2, 7, 5]))
    assert fresh.names == ["v2", "v5", "v7"] and table.tolist() == [-1, -1, 0, -1, -1, 1, -1, 2, -1, -1]
    assert fresh.names_of(table[codes[[2, 5, 7]]]) == ["v2", "v5", "v7"]
    assert fresh.codes_of(["v5", "new"]).tolist() == [1, 3]
    assert interner.compacted(np.zeros(0, np.int64))[0].names == []
