"""`hvwatch bench-detect`: target-updates per second of each detector on one core.

Kept apart from `services.detectors`, which is the pure detector core (no I/O, no timing).

One core without any setting: the detectors' updates are numpy element-wise ufuncs and reductions,
which run on the calling thread; none of them calls BLAS (no dot, matmul or linalg), so a BLAS
thread pool (OMP_NUM_THREADS and the like) would not change the figures. To keep other processes
off the measured core, pin the command itself: `taskset -c 0 hvwatch bench-detect`.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from services.detectors import GLRT, GLRT_DEFAULT_WINDOW, KINDS, build_detector
from services.files import write_json

BENCH_PARAMS: dict[str, Any] = {
    "cusum": {"mu0": 0.3, "sigma0": 0.2, "mu1": 1.0, "sigma1": 0.6},
    "mcusum": {"mu0": 0.3, "sigma0": 0.2,
               "candidates": [[0.8, 0.5], [1.2, 0.5], [0.8, 0.7], [1.2, 0.7]]},
    "glrt": {"mu0": 0.3, "sigma0": 0.2, "nu_m": 0.35, "delta_m": 0.2, "window": GLRT_DEFAULT_WINDOW},
}


def bench(targets: int, steps: int, alpha: float = 1e-3, seed: int = 0) -> dict[str, Any]:
    """Target-updates per second of each detector on this (single) thread."""
    rng = np.random.default_rng(seed)
    errors = np.abs(rng.normal(0.35, 0.3, size=(steps, targets)))
    valid = np.ones(targets, dtype=bool)
    figures: dict[str, Any] = {"targets": targets, "steps": steps, "alpha": alpha, "detectors": {}}
    for kind in KINDS:
        det = build_detector(kind, BENCH_PARAMS[kind], alpha)
        state = det.init(targets)
        state, _ = det.update(state, errors[0], valid)  # warm-up
        n_alarms = 0
        step_s = []
        for n in range(steps):
            t0 = time.perf_counter()
            state, alarms = det.update(state, errors[n], valid)
            step_s.append(time.perf_counter() - t0)
            n_alarms += int(alarms.sum())
        step_s = np.asarray(step_s)
        elapsed = float(step_s.sum())
        blob = det.state_to_bytes(state)
        t1 = time.perf_counter()
        det.state_from_bytes(blob)
        load_s = time.perf_counter() - t1
        figures["detectors"][kind] = {
            "target_updates_per_s": targets * steps / elapsed,
            # the machine is shared: the best step shows the detector's own speed, the mean includes
            # whatever else ran at the time
            "target_updates_per_s_best_step": targets / float(step_s.min()),
            "target_updates_per_s_median_step": targets / float(np.median(step_s)),
            "seconds": elapsed,
            "alarms": n_alarms,
            "state_bytes_per_target": len(blob) / targets,
            "state_from_bytes_s": load_s,
            **({"window": det.window} if isinstance(det, GLRT) else {}),
        }
    return figures


def run_bench(args: argparse.Namespace) -> int:
    """`hvwatch bench-detect`: prints target-updates/s per detector (goal >= 1,000,000 on one core)."""
    from services.cli import CliError

    # the CLI's types refuse these already; this guards a caller that builds its own namespace
    if args.targets < 1 or args.steps < 1:
        raise CliError("--targets and --steps must be >= 1")
    figures = bench(args.targets, args.steps)
    print(f"detector updates on one core, {args.targets} targets x {args.steps} steps (goal >= 1,000,000/s):")
    for kind, fig in figures["detectors"].items():
        extra = f", window m={fig['window']}" if "window" in fig else ""
        print(f"  {kind:7s} {fig['target_updates_per_s']:>14,.0f} target-updates/s mean, "
              f"{fig['target_updates_per_s_best_step']:>14,.0f} best step "
              f"({fig['state_bytes_per_target']:.0f} state bytes/target{extra})")
    if args.json:
        # atomic, its folder made: a report another tool reads is never half written
        write_json(args.json, figures, indent=2)
        print(f"wrote {args.json}")
    return 0
