"""The garbage collector of the long-running processes (API, worker, load-test client).

CPython's full (generation 2) collection scans every container object the process holds, and these
processes start with several hundred thousand that live as long as they do (FastAPI's routes and
schemas, pydantic's validators, the modules of numpy, onnxruntime and redis). Measured under
`hvwatch bench-e2e` at 482 targets: the API ran a full collection every 1.5 s, 34 ms on average and up
to 58 ms, each a stall of every request in flight, which made the tail of the p99 latency.
`freeze_startup_heap` moves what exists once start-up is done into the permanent generation, which
the collector no longer scans; those objects are still freed by reference counting when dropped.
`frozen_heap` does the same for a bounded stretch of a process that goes on (a load-test run), and
thaws after it, so that what the stretch left in reference cycles is collected again.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


def freeze_startup_heap() -> None:
    """Collect once, then exclude every surviving object from later collections (`gc.freeze`)."""
    gc.collect()
    gc.freeze()


@contextmanager
def frozen_heap() -> Iterator[None]:
    """`freeze_startup_heap` for the duration of the block, `gc.unfreeze` after it."""
    freeze_startup_heap()
    try:
        yield
    finally:
        gc.unfreeze()
