"""services.heap: start-up objects leave the collector's scans; new garbage is still collected."""

from __future__ import annotations

import gc
import weakref

from services.heap import freeze_startup_heap


class Node:
    def __init__(self) -> None:
        self.other: Node | None = None


def test_freeze_excludes_survivors_and_keeps_collecting_new_cycles() -> None:
    survivor = Node()
    try:
        freeze_startup_heap()
        assert gc.get_freeze_count() > 0
        assert gc.isenabled()
        assert not any(obj is survivor for obj in gc.get_objects())  # frozen: not in any generation
        a, b = Node(), Node()
        a.other, b.other = b, a  # a cycle made after the freeze: reference counting cannot free it
        gone = weakref.ref(a)
        del a, b
        gc.collect()
        assert gone() is None
    finally:
        gc.unfreeze()  # leave the test process as it was


def test_frozen_heap_thaws_after_the_block() -> None:
    from services.heap import frozen_heap

    before = gc.get_freeze_count()
    with frozen_heap():
        assert gc.get_freeze_count() > before
    assert gc.get_freeze_count() == 0
