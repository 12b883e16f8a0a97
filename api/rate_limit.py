"""Per-CAV message rate limit of one API process: a token bucket per cav_id (pure, time passed in).

A CAV shares at 10 Hz; one whose software runs away (or a forged cav_id flooding a shared token)
would otherwise have every message stored and every region step it touches worked on. With
`HVWATCH_CAV_MAX_MESSAGES_PER_S` > 0 each cav_id may post that many messages per second sustained
and `HVWATCH_CAV_BURST_MESSAGES` at once (a CAV flushing what it buffered through a short outage);
a message beyond is refused before anything is stored (POST /v1/shares: 429 with Retry-After; a
batch: that message's status `rate_limited`, the others stored). A refused message takes no token.
The buckets are this process's: behind a balancer over N API processes a CAV gets up to N times
the rate, so a deployment-wide limit, or one per client address, belongs in front of the API.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    at_s: float


class CavRateLimit:
    """Token buckets per cav_id: `rate_per_s` messages per second, at most `burst` at once."""

    def __init__(self, rate_per_s: float, burst: int, max_cavs: int = 100_000) -> None:
        if rate_per_s <= 0 or burst < 1:
            raise ValueError(f"rate_per_s must be > 0 and burst >= 1, got {rate_per_s} and {burst}")
        self.rate_per_s, self.burst, self.max_cavs = float(rate_per_s), float(burst), max_cavs
        self._buckets: dict[str, _Bucket] = {}

    def admit(self, cav_ids: Sequence[str], now_s: float) -> tuple[list[bool], float]:
        """Take one token per message, in order (a cav_id may come several times): whether each is
        admitted, and the seconds until every refused cav_id has a token again (0 when none was)."""
        admitted, wait_s = [], 0.0
        for cav_id in cav_ids:
            bucket = self._buckets.get(cav_id)
            if bucket is None:
                bucket = self._buckets[cav_id] = _Bucket(self.burst, now_s)
            else:
                elapsed = max(0.0, now_s - bucket.at_s)  # a clock stepped back refills nothing
                bucket.tokens = min(self.burst, bucket.tokens + elapsed * self.rate_per_s)
                bucket.at_s = now_s
            if bucket.tokens >= 1.0 - 1e-9:  # a token refilled over 0.1 s is 0.99999... in floats
                bucket.tokens -= 1.0
                admitted.append(True)
            else:
                admitted.append(False)
                wait_s = max(wait_s, (1.0 - bucket.tokens) / self.rate_per_s)
        if len(self._buckets) > self.max_cavs:
            self._forget_full(now_s)
        return admitted, wait_s

    def _forget_full(self, now_s: float) -> None:
        """Drop the buckets that have refilled (the same as none); if that is not enough (that many
        cav_ids at once), the first created, down to half the cap: a forgotten bucket starts full."""
        rate, burst = self.rate_per_s, self.burst
        for key in [k for k, b in self._buckets.items() if b.tokens + (now_s - b.at_s) * rate >= burst]:
            del self._buckets[key]
        if len(self._buckets) > self.max_cavs:
            for key in list(self._buckets)[: len(self._buckets) - self.max_cavs // 2]:
                del self._buckets[key]

    def __len__(self) -> int:
        return len(self._buckets)
