"""`make demo` in small: the demo script end to end on a short live highway simulation.

It starts `hvwatch up` with its embedded redis-server (a private one on a unix socket, as the demo
does), plays 30 simulated seconds at max rate per CAV, prints the table and writes the report, and
stops everything.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.paths import REPO_ROOT

pytestmark = pytest.mark.slow


def test_demo_runs_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo.json"
    cmd = [sys.executable, "-m", "loadtest.demo", "--minutes", "0.5", "--json", str(out), "--quiet"]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    for needle in ("abnormal HVs detected", "false alarms", "ADD", "obs-to-alarm latency", "full report:",
                   "service stopped"):
        assert needle in proc.stdout, proc.stdout
    report = json.loads(out.read_text())
    assert report["steps"] == 300 and report["requests"] > 300
    assert report["http_errors"] == {} and report["transport_errors"] == {}
    assert report["drained"] and report["alarms"]["lost"] == 0
    assert set(report["detection"]) >= {"n_abnormal", "n_normal", "detected", "fa_abnormal", "fa_normal",
                                        "false_alarms", "add_samples", "detection_rate", "alpha", "threshold"}
    assert report["detection"]["n_normal"] > 0
    speed = report["machine"]["reference_work_ms"]  # the host's speed, beside the figures
    assert speed["start"] > 0 and speed["end"] > 0
