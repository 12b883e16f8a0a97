"""`hvwatch bench-detect`: its figures, printed and written whole."""

from __future__ import annotations

import json
from pathlib import Path

from services.cli import main
from services.detectors import KINDS


def test_the_report_is_written_into_folders_it_makes(tmp_path: Path, capsys) -> None:
    """`--json` into a folder that does not exist yet was a FileNotFoundError traceback after the run."""
    out = tmp_path / "new" / "sub" / "bench.json"
    assert main(["bench-detect", "--targets", "10", "--steps", "2", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "detector updates on one core, 10 targets x 2 steps (goal >= 1,000,000/s):"
    assert [line.split()[0] for line in lines[1:-1]] == list(KINDS)
    assert lines[-1] == f"wrote {out}"
    figures = json.loads(out.read_text())
    assert (figures["targets"], figures["steps"]) == (10, 2)
    assert set(figures["detectors"]) == set(KINDS)
    assert all(fig["target_updates_per_s"] > 0 for fig in figures["detectors"].values())
    assert figures["detectors"]["glrt"]["window"] == 50
    assert [p.name for p in out.parent.iterdir()] == ["bench.json"]  # no temporary left beside it
