"""`hvwatch bench-service` end to end on a small fleet: real redis-server, API, worker and clients."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server not installed")


def test_bench_service_small_fleet_figures(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench-service", "--predictor", "cv", "--targets", "60",
         "--seconds", "8", "--ingest-requests", "5", "--json", str(out)],
        capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    figures = json.loads(out.read_text())
    ingest = figures["ingest"]
    assert ingest["batch"]["status_codes"] == {"202": 5}
    assert ingest["single"]["status_codes"] == {"202": ingest["single"]["requests"]}
    assert ingest["batch"]["requests_per_s"] > 0 and ingest["batch"]["observations_per_s"] > 0
    latency = figures["latency"]
    assert latency["status_codes"] == {"202": latency["steps"]}
    # the synthetic fleet's abnormal HVs brake and swerve within 8 s: their alarms come back over WebSocket
    assert latency["alarms"] > 0
    assert 0 < latency["obs_to_alarm_ms_p50"] <= latency["obs_to_alarm_ms_p99"]
    assert set(figures["inference"]) == {"64", "512", "2048"}
