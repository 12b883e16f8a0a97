"""The repository's folders, defined once: every module that names one imports it from here.

Standard library only, so that anything (the settings, the CLI, the tests) can import it.

- `REPO_ROOT`: the checkout (this file is `services/paths.py`).
- `ARTIFACTS_DIR`: the shipped models, model cards and detector calibrations: the default of the
  settings' `artifacts_dir` (`HVWATCH_ARTIFACTS_DIR`), which the service and every offline command
  read through `services.settings.artifacts_dir()` (one folder for what is loaded, fingerprinted,
  calibrated and checked).
- `REPORTS_DIR`: the shipped reports the evaluation commands write by default.
- `CACHE_DIR`: regenerable data (runs, networks, datasets, error series, checkpoints, logs), one
  sub-folder per kind, each named by the module that owns it.
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS_DIR = REPO_ROOT / "models" / "artifacts"
REPORTS_DIR = REPO_ROOT / "reports"
CACHE_DIR = REPO_ROOT / ".cache"
