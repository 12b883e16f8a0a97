"""How fast and how quiet this machine is right now, recorded beside every speed figure.

The development machine's speed drifts by up to 2x between days and by 40-90 % within minutes (two
vCPUs on a shared host), so a benchmark's JSON carries two readings: `reference_work_ms`, the time
of a fixed CPU workload in the service's mix (interpreted Python and small numpy arrays), taken when
it starts and ends, which compares runs taken at different times; and (bench-e2e) the
`scheduling_jitter_ms` before it starts, how late an idle process wakes from short sleeps, which
tells whether latency can be measured at all.
"""

from __future__ import annotations

import time

import numpy as np


def _reference_work(tracks: np.ndarray) -> float:
    counts: dict[int, int] = {}
    for i in range(60_000):
        counts[i % 977] = counts.get(i % 977, 0) + i
    total = float(sum(counts.values()))
    for _ in range(300):
        path = np.cumsum(tracks, axis=1)
        order = np.argsort(path[..., 0], axis=1)
        total += float(np.hypot(path[..., 0], path[..., 1]).sum()) + float(order[0, 0])
    return total


def reference_work_ms(rounds: int = 7) -> float:
    """Median wall time (ms) of the fixed workload over `rounds` runs, after one warm-up run."""
    tracks = np.random.default_rng(0).random((64, 31, 2))
    _reference_work(tracks)
    times = []
    for _ in range(rounds):
        started = time.perf_counter()
        _reference_work(tracks)
        times.append(time.perf_counter() - started)
    return round(float(np.median(times)) * 1000.0, 1)


def scheduling_jitter_ms(seconds: float = 5.0, nap_s: float = 0.005) -> dict[str, float]:
    """How late this idle process wakes from short sleeps (p50 / p99 / max overshoot, ms).

    On a quiet machine the p99 is well under a millisecond; where the host is oversubscribed it
    reaches tens of ms, and then no level of bench-e2e can meet a 100 ms p99 whatever the service does."""
    overshoot = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t = time.monotonic()
        time.sleep(nap_s)
        overshoot.append((time.monotonic() - t - nap_s) * 1000.0)
    q = np.percentile(overshoot, [50, 99])
    return {"p50_ms": round(float(q[0]), 2), "p99_ms": round(float(q[1]), 2),
            "max_ms": round(float(max(overshoot)), 2), "sleep_ms": nap_s * 1000.0, "n": len(overshoot)}
