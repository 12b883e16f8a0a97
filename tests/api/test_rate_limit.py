"""The per-CAV token buckets (`api.rate_limit`), with the time passed in: no server."""

from __future__ import annotations

import pytest

from api.rate_limit import CavRateLimit


def test_a_burst_then_the_sustained_rate() -> None:
    limit = CavRateLimit(rate_per_s=10.0, burst=3)
    admitted, wait_s = limit.admit(["a"] * 5, now_s=100.0)
    assert admitted == [True, True, True, False, False]
    assert wait_s == pytest.approx(0.2)  # a token every 0.1 s: both refused ones in 0.2 s
    assert limit.admit(["a"], now_s=100.05) == ([False], pytest.approx(0.05))
    assert limit.admit(["a", "a"], now_s=100.1) == ([True, False], pytest.approx(0.1))
    # a refused message takes no token: the bucket refills from where the last admitted one left it
    assert limit.admit(["a"] * 4, now_s=101.0)[0] == [True, True, True, False]  # refilled only to the burst


def test_retry_after_is_the_wait_for_every_refused_message_up_to_a_burst() -> None:
    """A CAV flushing five buffered messages into a bucket of two (found by the review: the wait was
    one token's, so most of the refused ones were refused again)."""
    limit = CavRateLimit(rate_per_s=1.0, burst=2)
    admitted, wait_s = limit.admit(["a"] * 3, now_s=0.0)
    assert admitted == [True, True, False] and wait_s == pytest.approx(1.0)
    assert limit.admit(["a"], now_s=1.0) == ([True], 0.0)
    admitted, wait_s = limit.admit(["a"] * 5, now_s=10.0)
    assert admitted.count(False) == 3 and wait_s == pytest.approx(2.0)  # a burst of them: 2 tokens
    assert limit.admit(["a"] * 3, now_s=12.0) == ([True, True, False], pytest.approx(1.0))


def test_each_cav_has_its_own_bucket() -> None:
    limit = CavRateLimit(rate_per_s=1.0, burst=1)
    assert limit.admit(["a", "b", "a", "c", "b"], now_s=0.0) == ([True, True, False, True, False],
                                                                  pytest.approx(1.0))
    assert limit.admit(["c"], now_s=0.5) == ([False], pytest.approx(0.5))


def test_a_clock_stepping_back_refills_nothing() -> None:
    limit = CavRateLimit(rate_per_s=10.0, burst=1)
    assert limit.admit(["a"], now_s=50.0)[0] == [True]
    assert limit.admit(["a"], now_s=10.0)[0] == [False]
    assert limit.admit(["a"], now_s=10.1)[0] == [True]


def test_memory_is_bounded_forgetting_refilled_then_least_recently_used_buckets() -> None:
    limit = CavRateLimit(rate_per_s=1.0, burst=2, max_cavs=100)
    limit.admit([f"old-{i}" for i in range(60)], now_s=0.0)
    limit.admit([f"busy-{i}" for i in range(45)] * 2, now_s=1.5)  # empty buckets: over the cap
    assert len(limit) == 45  # the refilled ones (the same as none) forgotten, the busy ones kept
    assert limit.admit(["busy-0"], now_s=1.5)[0] == [False]
    # over the cap again: down to half of it, the least recently used first; busy-0, which posts
    # on through the flood, is kept (still empty), busy-1 is forgotten (full again)
    limit.admit([*(f"new-{i}" for i in range(60)), "busy-0"], now_s=1.5)
    assert len(limit) == 50
    assert limit.admit(["busy-0"], now_s=1.5)[0] == [False]
    assert limit.admit(["busy-1"], now_s=1.5)[0] == [True]


@pytest.mark.parametrize(("rate", "burst"), [(0.0, 1), (-1.0, 1), (1.0, 0)])
def test_a_meaningless_limit_is_refused(rate: float, burst: int) -> None:
    with pytest.raises(ValueError, match="rate_per_s"):
        CavRateLimit(rate, burst)


def test_a_refund_gives_back_what_a_retry_took_up_to_the_burst() -> None:
    limit = CavRateLimit(rate_per_s=1.0, burst=2)
    assert limit.admit(["a", "a", "a"], now_s=0.0)[0] == [True, True, False]
    limit.refund(["a", "a"], now_s=0.0)  # both were applied before: they stored nothing
    assert limit.admit(["a", "a", "a"], now_s=0.0)[0] == [True, True, False]
    limit.refund(["a"] * 5, now_s=0.5)  # never above the burst, and refills are counted first
    assert limit.admit(["a"] * 3, now_s=0.5)[0] == [True, True, False]
    limit.refund(["unknown"], now_s=0.5)  # a cav_id without a bucket has nothing to give back
    assert len(limit) == 1
