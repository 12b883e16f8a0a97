"""Files written whole or not at all: a temporary sibling, flushed, then renamed over the target.

Every output another command reads back (model cards, detector calibrations, the report stores that
`--update-*` merges into, JSON reports) goes through here, so an interrupted write (a crash, SIGTERM,
a full disk) leaves the previous version in place, never half of a new one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_atomic(path: Path | str, data: str | bytes) -> Path:
    """Replace `path` with `data` (str as UTF-8) in one rename; its folder is created if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would make a shared report private
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def write_json(path: Path | str, doc: Any, indent: int | None = 1, **dumps_kwargs: Any) -> Path:
    """`doc` as JSON (a trailing newline), written atomically."""
    return write_atomic(path, json.dumps(doc, indent=indent, **dumps_kwargs) + "\n")
