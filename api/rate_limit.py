"""Per-CAV message rate limit of one API process: a token bucket per cav_id (pure, time passed in).

A CAV shares at 10 Hz; one whose software runs away would otherwise have every message stored and
every region step it touches worked on. With `HVWATCH_CAV_MAX_MESSAGES_PER_S` > 0 each cav_id may
post that many messages per second sustained and `HVWATCH_CAV_BURST_MESSAGES` at once (a CAV
flushing what it buffered through a short outage); a message beyond is refused before anything is
stored (POST /v1/shares: 429; a batch: that message's status `rate_limited`, the others stored),
with Retry-After the time until the refused messages of that cav_id could all be admitted (as
many as a burst: beyond that, the rest get a Retry-After of their own when sent again). A message
the limit refuses takes no token (one admitted and then refused by the store, a 503, has taken its),
and a message applied before (a retry, answered `duplicate`) costs none: `api.routers.shares` finds
those among a cav_id's messages when some are refused, and gives their tokens back.
The buckets are this process's: behind a balancer over N API processes a CAV gets up to N times
the rate. It bounds a cav_id, not a token: a flood under one token spread over many cav_ids is for
bound tokens (`token@cav-id`) or a limit per client in front of the API to stop.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    at_s: float

    def tokens_at(self, now_s: float, rate_per_s: float, burst: float) -> float:
        elapsed = max(0.0, now_s - self.at_s)  # a clock stepped back refills nothing
        return min(burst, self.tokens + elapsed * rate_per_s)


class CavRateLimit:
    """Token buckets per cav_id: `rate_per_s` messages per second, at most `burst` at once. At most
    `max_cavs` buckets are kept: past it the refilled ones go (the same as none), then the least
    recently used, down to half, so a flood of new cav_ids costs one scan per `max_cavs` / 2."""

    def __init__(self, rate_per_s: float, burst: int, max_cavs: int = 100_000) -> None:
        if rate_per_s <= 0 or burst < 1:
            raise ValueError(f"rate_per_s must be > 0 and burst >= 1, got {rate_per_s} and {burst}")
        self.rate_per_s, self.burst, self.max_cavs = float(rate_per_s), float(burst), max_cavs
        self._buckets: dict[str, _Bucket] = {}  # least recently used first

    def admit(self, cav_ids: Sequence[str], now_s: float) -> tuple[list[bool], float]:
        """Take one token per message, in order (a cav_id may come several times): whether each is
        admitted, and the seconds until the refused ones could be, up to a burst of them per cav_id
        (0 when none was refused)."""
        admitted: list[bool] = []
        refused: Counter[str] = Counter()
        for cav_id in cav_ids:
            bucket = self._buckets.pop(cav_id, None)
            if bucket is None:
                bucket = _Bucket(self.burst, now_s)
            else:
                bucket.tokens, bucket.at_s = bucket.tokens_at(now_s, self.rate_per_s, self.burst), now_s
            self._buckets[cav_id] = bucket  # to the end: the most recently used
            if bucket.tokens >= 1.0 - 1e-9:  # a token refilled over 0.1 s is 0.99999... in floats
                bucket.tokens -= 1.0
                admitted.append(True)
            else:
                admitted.append(False)
                refused[cav_id] += 1
        # k refused: min(k, burst) of them can come back at once, when that many tokens have refilled
        # (the bucket holds under 1 now); more than a burst take a second Retry-After
        wait_s = max((min(k, self.burst) - self._buckets[c].tokens for c, k in refused.items()),
                     default=0.0) / self.rate_per_s
        if len(self._buckets) > self.max_cavs:
            self._forget(now_s)
        return admitted, wait_s

    def refund(self, cav_ids: Sequence[str], now_s: float) -> None:
        """Give back a token per message that was admitted and then stored nothing because it had
        been applied before (a retry): resending a batch must not spend the tokens its refused
        messages need (before: the retried messages took them, and the refused ones were refused
        again, every time)."""
        for cav_id in cav_ids:
            bucket = self._buckets.get(cav_id)
            if bucket is not None:
                bucket.tokens = min(self.burst, bucket.tokens_at(now_s, self.rate_per_s, self.burst) + 1.0)
                # never back: a request admitted meanwhile moved it on, and its refill is counted
                bucket.at_s = max(bucket.at_s, now_s)

    def _forget(self, now_s: float) -> None:
        rate, burst = self.rate_per_s, self.burst
        for key in [k for k, b in self._buckets.items() if b.tokens_at(now_s, rate, burst) >= burst]:
            del self._buckets[key]
        if len(self._buckets) > self.max_cavs // 2:
            for key in list(self._buckets)[: len(self._buckets) - self.max_cavs // 2]:
                del self._buckets[key]

    def __len__(self) -> int:
        return len(self._buckets)
