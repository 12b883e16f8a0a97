"""One format for the service processes' log lines (stderr): UTC time to the ms, component, message.

An operator reading a log must see when something began and ended (an outage, a restart), and
which process said it; the processes log transitions, not every retry.
"""

from __future__ import annotations

import os
import sys
import time


def log(component: str, message: str) -> None:
    now = time.time()
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now * 1000) % 1000:03d}Z"
    print(f"{stamp} [{component} {os.getpid()}] {message}", file=sys.stderr, flush=True)
