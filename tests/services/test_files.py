"""Atomic writes (services.files): the old file stays whole when a write fails, no temporary is left."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from services.files import write_atomic, write_json


def test_writes_replace_the_file_whole(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "report.json"
    write_json(path, {"a": 1})
    write_json(path, {"a": 2, "b": [1, 2]})
    assert json.loads(path.read_text()) == {"a": 2, "b": [1, 2]} and path.read_text().endswith("\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    write_atomic(path, b"\x00raw")
    assert path.read_bytes() == b"\x00raw"
    assert [p.name for p in path.parent.iterdir()] == ["report.json"]


def test_a_failed_write_keeps_the_previous_file(tmp_path: Path) -> None:
    path = tmp_path / "card.json"
    write_json(path, {"version": 1})

    with pytest.raises(TypeError):
        write_json(path, {"version": 2, "bad": object()})  # not JSON: fails before any byte is written
    with pytest.raises(TypeError):
        write_atomic(path, 12345)  # type: ignore[arg-type]  # fails while writing the temporary
    assert json.loads(path.read_text()) == {"version": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["card.json"]
