"""The worker's binary codec (services.blobs): arrays and meta round trip, damaged values are refused."""

from __future__ import annotations

import numpy as np
import pytest

from services.blobs import pack, unpack


def sample_arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(5)
    return {
        "xy": rng.normal(size=(3, 31, 2)),
        "valid": rng.random((3, 31)) > 0.5,
        "ids": np.array([7, -2, 2**40], dtype=np.int64),
        "count": np.array([1, 2, 3], dtype="<i4"),
        "score": rng.random(4).astype(np.float32),
        "empty": np.zeros((0, 5)),
        "transposed": np.arange(12.0).reshape(3, 4).T,  # not C-contiguous
        "scalar": np.array(2.5),  # 0-d: stays 0-d (ascontiguousarray alone made it shape (1,))
    }


def test_arrays_and_meta_round_trip() -> None:
    meta = {"region": "836_-1446", "step": 17656000003, "ids": ["o5", "cav-17"], "nested": {"a": None}}
    arrays = sample_arrays()
    back_meta, back = unpack(pack(meta, arrays))
    assert back_meta == meta
    assert back.keys() == arrays.keys() and list(back) == list(arrays)
    for name, arr in arrays.items():
        assert back[name].dtype == arr.dtype, name
        assert back[name].shape == arr.shape, name
        np.testing.assert_array_equal(back[name], arr)
    assert back["xy"].flags.writeable  # a copy, not a view into the blob


def test_empty_meta_and_no_arrays_round_trip() -> None:
    assert unpack(pack({}, {})) == ({}, {})


@pytest.mark.parametrize("cut", [1, 8, 100])
def test_a_truncated_blob_raises(cut: int) -> None:
    blob = pack({"k": 1}, sample_arrays())
    with pytest.raises(ValueError, match="inside array"):
        unpack(blob[:-cut])


def test_a_blob_with_trailing_bytes_raises() -> None:
    blob = pack({"k": 1}, sample_arrays())
    with pytest.raises(ValueError, match="1 trailing bytes"):
        unpack(blob + b"\0")


def test_a_blob_cut_inside_its_header_raises() -> None:
    blob = pack({"k": 1}, {"a": np.zeros(2)})
    with pytest.raises(ValueError, match="header length"):
        unpack(blob[:3])
    with pytest.raises(ValueError, match="inside its header"):
        unpack(blob[:10])
