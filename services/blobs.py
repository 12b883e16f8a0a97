"""A small binary codec for the worker's Redis values: a JSON header plus raw numpy arrays.

Layout: 4-byte little-endian header length, the orjson header `{"meta": {...}, "arrays": [[name,
dtype, shape], ...]}`, then each array's bytes in order. Decoding checks the lengths, so a
truncated or foreign value raises ValueError instead of producing garbage.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import orjson

_LEN = struct.Struct("<I")


def pack(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    specs = []
    parts = []
    for name, arr in arrays.items():
        shape = np.shape(arr)  # before ascontiguousarray, which makes a 0-d array 1-d
        arr = np.ascontiguousarray(arr)
        specs.append([name, arr.dtype.str, list(shape)])
        parts.append(arr.tobytes())
    header = orjson.dumps({"meta": meta, "arrays": specs}, option=orjson.OPT_SERIALIZE_NUMPY)
    return b"".join([_LEN.pack(len(header)), header, *parts])


def unpack(blob: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if len(blob) < _LEN.size:
        raise ValueError("blob too short for its header length")
    (n,) = _LEN.unpack_from(blob)
    if _LEN.size + n > len(blob):
        raise ValueError("blob ends inside its header")
    header = orjson.loads(blob[_LEN.size : _LEN.size + n])
    offset = _LEN.size + n
    arrays: dict[str, np.ndarray] = {}
    for name, dtype, shape in header["arrays"]:
        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        size = count * dt.itemsize
        if offset + size > len(blob):
            raise ValueError(f"blob ends inside array {name!r}")
        arrays[name] = np.frombuffer(blob, dtype=dt, count=count, offset=offset).reshape(shape).copy()
        offset += size
    if offset != len(blob):
        raise ValueError(f"blob has {len(blob) - offset} trailing bytes")
    return header["meta"], arrays
