"""`hvwatch eval-predict`: RMSE at 1-5 s, ADE and FDE of every predictor (PROTOCOL §3).

On a simulated run (default: the scenario's standard run) the windows are those of the TEST
normal vehicles (`models.dataset.run_split`), t0 every `EVAL_STRIDE` samples, inputs observed at
the requested noise level: with sharing for `cv`, `cslstm`, `meatp`; without sharing (the ego
CAV's own perception) for `meatp-noshare`. The future is the fleet's fused observation.
On an NGSIM file (`--ngsim`) every vehicle's windows are used by every predictor (NGSIM has no
CAVs, so `meatp-noshare` gets the same full windows).

Learnt predictors come from `models.runtime.load_predictor(scenario, name, horizon_points=25)`;
one whose artifact is missing is skipped with a message, never estimated. Output: a JSON object
keyed by predictor, each {rmse_m: [5], ade_m, fde_m, n_samples}, and a markdown table in
`reports/prediction-<scenario>.md` (or `prediction-ngsim.md`) beside the paper's Table 1, from the
sections kept in `reports/prediction-<scenario>.sections.json`.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from models.cv import ConstantVelocity
from models.dataset import Windows, load_windows, run_split
from services.cli import LEARNT_PREDICTORS, PREDICTORS, CliError
from services.files import write_atomic, write_json
from services.metrics import prediction_metrics
from services.paths import REPORTS_DIR
from services.settings import artifacts_dir
from services.windows import FUTURE_POINTS

EVAL_STRIDE = 10
BATCH = 2048
# PROTOCOL §5: the paper's Table 1, RMSE (m) at 1..5 s on NGSIM
PAPER_TABLE1_NGSIM = {
    "meatp": [0.51, 0.76, 0.85, 1.05, 1.36],
    "meatp-noshare": [0.70, 1.03, 1.26, 1.59, 2.17],
    "cslstm": [0.61, 1.27, 2.09, 3.10, 4.37],
}
LABELS = {"cv": "Constant velocity", "cslstm": "CS-LSTM", "meatp-noshare": "MEATP without sharing",
          "meatp": "MEATP with sharing"}  # fmt: skip


def predict_batched(predict: Callable, w: Windows, batch: int = BATCH) -> np.ndarray:
    """Predictions [W, 25, 5] in batches (bounded memory, the ONNX sessions like moderate batches)."""
    out = []
    for lo in range(0, len(w), batch):
        sl = slice(lo, lo + batch)
        out.append(np.asarray(predict(w.target_hist[sl], w.nbr_hist[sl], w.nbr_mask[sl]), dtype=np.float32))
    return np.concatenate(out) if out else np.zeros((0, FUTURE_POINTS, 5), np.float32)


def load_learnt(scenario: str, name: str) -> tuple[object | None, str]:
    """(predictor, '') or (None, why it is skipped)."""
    onnx = artifacts_dir() / f"{scenario}-{name}.onnx"
    if not onnx.is_file():
        from loadtest.scenarios import repo_label

        return None, f"no artifact {repo_label(onnx)} (train and export it first)"
    try:
        from models.runtime import load_predictor
    except ImportError as exc:
        return None, f"models.runtime is not available ({exc})"
    try:
        return load_predictor(scenario, name, horizon_points=FUTURE_POINTS), ""
    except (FileNotFoundError, OSError) as exc:
        return None, f"could not load {name}: {exc}"


def evaluate(
    scenario: str,
    windows_for: Callable[[str], Windows],
    names: tuple[str, ...] = PREDICTORS,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> dict[str, dict]:
    """Metrics per available predictor; `windows_for(name)` gives the windows that predictor sees."""
    results: dict[str, dict] = {}
    for name in names:
        if name == "cv":
            predictor, why = ConstantVelocity(horizon_points=FUTURE_POINTS), ""
        else:
            predictor, why = load_learnt(scenario, name)
        if predictor is None:
            log(f"eval-predict: skipping {name}: {why}")
            continue
        w = windows_for(name)
        pred = predict_batched(predictor.predict, w)
        results[name] = _finite(prediction_metrics(pred, w.future, w.future_valid))
        m = results[name]
        rmse = " / ".join(_fmt(r) for r in m["rmse_m"])
        log(f"eval-predict: {name:14s} n={m['n_samples']:7d} RMSE 1-5 s {rmse}  ADE {_fmt(m['ade_m'])}  "
            f"FDE {_fmt(m['fde_m'])}")  # fmt: skip
    return results


def _finite(m: dict) -> dict:
    """NaN (no valid point) -> None, so that the JSON is valid."""
    fix = lambda x: None if x is None or (isinstance(x, float) and math.isnan(x)) else x  # noqa: E731
    return {k: [fix(x) for x in v] if isinstance(v, list) else fix(v) for k, v in m.items()}


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def markdown_report(title: str, sections: dict[str, dict[str, dict]], note: str) -> str:
    """One table per section (e.g. per noise level): ours beside the paper's NGSIM Table 1."""
    lines = [f"# {title}", "", note, ""]
    for section, results in sections.items():
        lines += [f"## {section}", "",
                  "| predictor | source | RMSE 1 s | 2 s | 3 s | 4 s | 5 s | ADE | FDE | samples |",
                  "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name in PREDICTORS:
            if name in PAPER_TABLE1_NGSIM:
                paper = " | ".join(f"{x:.2f}" for x in PAPER_TABLE1_NGSIM[name])
                lines.append(f"| {LABELS[name]} | theirs NGSIM (paper Table 1) | {paper} | | | |")
            if name in results:
                m = results[name]
                rmse = " | ".join(_fmt(x) for x in m["rmse_m"])
                ade, fde = _fmt(m["ade_m"]), _fmt(m["fde_m"])
                lines.append(
                    f"| {LABELS[name]} | ours {section} | {rmse} | {ade} | {fde} | {m['n_samples']} |"
                )
            else:
                lines.append(
                    f"| {LABELS[name]} | ours {section} | not evaluated (no artifact) | | | | | | | |"
                )
        lines.append("")
    return "\n".join(lines)


def write_report(
    key: str, section: str, results: dict[str, dict], note: str, reports: Path | None = None
) -> Path:
    """Merge this section into reports/prediction-<key>.sections.json and rewrite the markdown from it.

    (Not prediction-<key>.json: that is where the README's command writes `--json`, one section's
    object keyed by predictor, which a merge would then mistake for sections.)"""
    reports = REPORTS_DIR if reports is None else reports
    reports.mkdir(parents=True, exist_ok=True)
    store = reports / f"prediction-{key}.sections.json"
    sections = json.loads(store.read_text()) if store.is_file() else {}
    sections[section] = results
    sections = dict(sorted(sections.items()))
    write_json(store, sections, indent=2)
    md = reports / f"prediction-{key}.md"
    write_atomic(md, markdown_report(f"Trajectory prediction: {key}", sections, note) + "\n")
    return md


def _report_dir(args) -> Path:
    """Where the markdown report of the standard run (or of NGSIM) goes: beside --json (the README's
    command puts it in reports/, so the shipped report is updated), reports/ without one. An
    evaluation written elsewhere leaves the shipped report alone."""
    return Path(args.json).parent if args.json else REPORTS_DIR


def run(args) -> int:
    names = PREDICTORS
    if args.ngsim and args.data:
        raise CliError("--ngsim and --data are exclusive: evaluate on one of them")
    if args.ngsim:
        from models.ngsim import NgsimFormatError, ngsim_windows

        if args.noise:
            raise CliError("--noise applies to simulated runs only (NGSIM positions are used as recorded)")

        try:
            w = ngsim_windows(args.ngsim, stride=EVAL_STRIDE, progress=True)
        except NgsimFormatError as exc:  # its message names the file; the flag named it
            raise CliError(f"--ngsim: {exc}") from None
        if len(w) == 0:
            raise CliError(f"--ngsim: {args.ngsim} has no track with 3 s of history and 5 s of future")
        results = evaluate(args.scenario, lambda _name: w, names)
        section = f"NGSIM {Path(args.ngsim).name} (models trained on SUMO {args.scenario})"
        note = ("Windows of every NGSIM vehicle, t0 every 1 s; NGSIM has no CAVs, so MEATP without sharing "
                "gets the full windows too. RMSE/ADE/FDE in metres (PROTOCOL §3).")  # fmt: skip
        md = write_report("ngsim", section, results, note, _report_dir(args))
    else:
        from services.calibrate import resolve_run

        run_ = resolve_run(args.scenario, args.data)
        split = run_split(run_)
        kind = np.full(len(run_.vehicle_ids), -1)
        kind[run_.vid_code] = run_.kind
        ids = np.asarray(run_.vehicle_ids).astype(str)
        test_normal = np.intersect1d(split.test, ids[kind == 0])
        cache: dict[bool, Windows] = {}

        def windows_for(name: str) -> Windows:
            share = name != "meatp-noshare"
            if share not in cache:
                w = load_windows(
                    run_, noise_level=args.noise, share=share, stride=EVAL_STRIDE, vehicles=test_normal
                )
                cache[share] = w.select(w.kind == 0)
            return cache[share]

        results = evaluate(args.scenario, windows_for, names)
        section = f"SUMO {args.scenario}, noise level {args.noise}"
        note = (f"Ours: SUMO {args.scenario} run `{Path(run_.path).name}`, test normal vehicles "
                f"({len(test_normal)}), t0 every 1 s, observed inputs and futures (PROTOCOL §2-3). "
                "Theirs: the paper's Table 1, on NGSIM. RMSE/ADE/FDE in metres.")  # fmt: skip
        if args.data is None:
            md = write_report(args.scenario, section, results, note, _report_dir(args))
        else:
            # another run's figures: beside --json, or only printed; the shipped report (the standard
            # run's, same section names) is not overwritten
            md = None if not args.json else write_report(args.scenario, section, results, note,
                                                         Path(args.json).parent)
    missing = [n for n in names if n not in results and n in LEARNT_PREDICTORS]
    if missing:
        print(f"eval-predict: not evaluated (missing artifacts): {', '.join(missing)}", file=sys.stderr)
    text = json.dumps(results, indent=2)
    if args.json:
        write_atomic(args.json, text + "\n")
    print(text)
    if md is not None:
        print(f"eval-predict: wrote {md}", file=sys.stderr)
    return 0
