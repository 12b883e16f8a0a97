"""`hvwatch bench-infer`: predictor throughput in target-steps per second.

A target-step is one target predicted at one time step (what the paper times at 4.8 ms on a server
GPU). Measured in one run, on this machine:
  * onnxruntime through `models.runtime` (the service's path), batched at 1, 64, 512 and 2048
    targets, for the h1 graph (the detector's decode length: the first point only) and for the
    full 25-point graph; also the raw session on the whole batch at once (no chunking);
  * torch eager, one target at a time (the paper's way), same two decode lengths, cycling through
    the first `EAGER_WINDOWS` of the same windows (one fixed window would set the baseline's cost by
    its own neighbour count).
Inputs: windows of the scenario's standard run when it is in `.cache/runs` (the real mix of
neighbour counts matters: MEATP's graphs encode the present neighbours only), else plausible random
windows (60 % of the slots present, a harder mix). The torch model is the trained checkpoint when
`.cache/train` has it, else a fresh one of the shipped config (the same cost); torch runs one
thread per target (a single target has nothing to spread over cores), onnxruntime all cores.
Also: the runtime's chunk size at batch 2048 (h1), to show the choice of `chunk_targets`.

The ratio to torch eager. The table's figures are taken one after another over a minute or two, and
this machine's speed drifts within minutes, so the headline ratio is measured A/B: `RATIO_ROUNDS`
rounds, each timing onnxruntime at the largest batch and then torch eager for `min_seconds` each,
the ratio of every round kept and their median reported (`ratio_vs_torch_eager`; the best table
figure over the separately timed eager one is kept as `ratio_best_over_eager`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from services.files import write_atomic
from services.host import reference_work_ms
from services.windows import FUTURE_POINTS

PAPER_MS_PER_TARGET_STEP = 4.8
BATCHES = (1, 64, 512, 2048)
CHUNKS = (64, 128, 256, 512, 2048)
GOAL_RATIO_VS_TORCH = 100.0
RATIO_ROUNDS = 5
EAGER_WINDOWS = 256  # windows torch eager cycles through, one target at a time
GOAL_H1_TARGET_STEPS_PER_S = 30_000.0


def _cpu_rate(fn, targets: int, min_seconds: float) -> float:
    """Target-steps per second of this process's CPU time (one thread: what one free core gives,
    whatever else the machine is running)."""
    fn()
    reps, started = 0, time.process_time()
    while time.process_time() - started < min_seconds or reps < 3:
        fn()
        reps += 1
    return targets * reps / (time.process_time() - started)


def _rate(fn, targets: int, min_seconds: float, min_reps: int = 3) -> float:
    """Target-steps per second of `fn` (one call = `targets` target-steps), after one warm-up call."""
    fn()
    reps, started = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        elapsed = time.perf_counter() - started
        if reps >= min_reps and elapsed >= min_seconds:
            return targets * reps / elapsed


def torch_model(scenario: str, predictor: str, directory: Path):
    import torch

    from models.train import DEFAULT_CKPT_DIR, build_model, checkpoint_path

    ckpt = checkpoint_path(DEFAULT_CKPT_DIR, scenario, predictor)
    if ckpt.is_file():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        model = build_model(predictor, state["config"])
        model.load_state_dict(state["state"]["best_state"] or state["model"])
        return model.eval(), str(ckpt)
    card = directory / f"{scenario}-{predictor}.card.json"
    config = json.loads(card.read_text()).get("config") if card.is_file() else None
    from loadtest.scenarios import LANE_WIDTH_M  # the built-in roads' (only a CS-LSTM reads it)

    return (build_model(predictor, config, lane_width_m=LANE_WIDTH_M).eval(),
            "fresh weights (no checkpoint here; same cost)")


def bench_inputs(scenario: str, n: int) -> tuple[tuple, str]:
    """Model inputs of n windows: the standard run's (random sample, seed 0) or random ones."""
    from loadtest.simulate import RUN_CACHE, STANDARD_SEED
    from models.export import random_inputs

    run_dir = RUN_CACHE / f"{scenario}-seed{STANDARD_SEED}"
    if (run_dir / "meta.json").is_file():
        from models.dataset import sample_inputs

        chosen = sample_inputs(run_dir, n)
        if len(chosen[0]) == n:
            return chosen, f"windows of {run_dir.name}"
    return random_inputs(n, seed=0), "random windows (60 % of the slots present)"


def bench(scenario: str, predictor: str = "meatp", min_seconds: float = 1.0, directory: Path | None = None,
          log=print) -> dict:
    import onnxruntime as ort
    import torch

    from models.export import onnx_session
    from models.runtime import DEFAULT_CHUNK_TARGETS, load_predictor, models_dir

    directory = models_dir(directory)
    cores = os.cpu_count() or 1
    inputs, inputs_source = bench_inputs(scenario, max(BATCHES))
    result: dict = {
        "scenario": scenario, "predictor": predictor, "cores": cores,
        "onnxruntime_version": ort.__version__, "torch_version": torch.__version__,
        "chunk_targets": DEFAULT_CHUNK_TARGETS, "inputs": inputs_source,
        "mean_neighbours": round(float(inputs[2].sum(axis=1).mean()), 2),
        "paper_ms_per_target_step": PAPER_MS_PER_TARGET_STEP,
        "paper_target_steps_per_s": round(1000.0 / PAPER_MS_PER_TARGET_STEP, 1),
        "onnxruntime": {}, "onnxruntime_one_pass": {}, "torch_eager_per_target": {},
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "reference_work_ms": {"start": reference_work_ms()},  # services.host: the host's speed now
    }
    log(f"bench-infer: {scenario}-{predictor}, {cores} cores; paper: {PAPER_MS_PER_TARGET_STEP} ms per "
        f"target-step = {result['paper_target_steps_per_s']} target-steps/s")
    for label, horizon in (("h1", 1), ("full", FUTURE_POINTS)):
        pred = load_predictor(scenario, predictor, horizon, directory=directory, threads=cores)
        session = onnx_session(pred.path, threads=cores)
        result["onnxruntime"][label], result["onnxruntime_one_pass"][label] = {}, {}
        for b in BATCHES:
            t, n, m = (a[:b] for a in inputs)
            feed = {"target_hist": t, "nbr_hist": n, "nbr_mask": m}
            rate = _rate(lambda p=pred, t=t, n=n, m=m: p.predict(t, n, m), b, min_seconds)
            one_pass = _rate(lambda s=session, feed=feed: s.run(["pred"], feed), b, min_seconds)
            result["onnxruntime"][label][str(b)] = round(rate, 1)
            result["onnxruntime_one_pass"][label][str(b)] = round(one_pass, 1)
            log(f"bench-infer: onnxruntime {label:4s} batch {b:5d}: {rate:10.0f} target-steps/s "
                f"({1000 / rate:.4f} ms per target-step; one pass {one_pass:.0f}/s)")
    t, n, m = inputs
    result["onnxruntime_h1_2048_by_chunk"] = {}
    for chunk in CHUNKS:
        pred = load_predictor(scenario, predictor, 1, directory=directory, threads=cores, chunk_targets=chunk)
        rate = _rate(lambda p=pred: p.predict(t, n, m), len(t), min_seconds)
        result["onnxruntime_h1_2048_by_chunk"][str(chunk)] = round(rate, 1)
        log(f"bench-infer: onnxruntime h1 batch 2048, chunks of {chunk:4d}: {rate:10.0f} target-steps/s")
    one = load_predictor(scenario, predictor, 1, directory=directory, threads=1)
    per_core = _cpu_rate(lambda: one.predict(t, n, m), len(t), min_seconds)
    result["onnxruntime_h1_2048_per_cpu_second_one_thread"] = round(per_core, 1)
    log(f"bench-infer: onnxruntime h1 batch 2048, one thread: {per_core:10.0f} target-steps per CPU second "
        f"(x {cores} cores = {per_core * cores:.0f}/s on an otherwise idle machine)")
    torch.set_num_threads(1)
    model, source = torch_model(scenario, predictor, directory)
    result["torch_model"] = source
    # one target at a time over the first EAGER_WINDOWS windows, so that torch sees the same mix of
    # neighbour counts as onnxruntime (its cost grows with the neighbours present, as the graphs' does)
    singles = [tuple(torch.from_numpy(a[i:i + 1]) for a in inputs) for i in range(min(EAGER_WINDOWS, len(t)))]
    result["torch_eager_windows"] = len(singles)
    result["torch_eager_mean_neighbours"] = round(float(m[:len(singles)].sum(axis=1).mean()), 2)

    def eager_one_by_one(horizon: int) -> None:
        for one_target in singles:
            model.decode(*one_target, horizon)

    for label, horizon in (("h1", 1), ("full", FUTURE_POINTS)):
        with torch.no_grad():
            rate = _rate(lambda horizon=horizon: eager_one_by_one(horizon), len(singles), min_seconds)
        result["torch_eager_per_target"][label] = round(rate, 1)
        log(f"bench-infer: torch eager {label:4s} one target at a time: {rate:8.0f} target-steps/s "
            f"({1000 / rate:.3f} ms per target-step)")
    best = {label: max(result["onnxruntime"][label].values()) for label in ("h1", "full")}
    result["best_onnxruntime"] = best
    eager = result["torch_eager_per_target"]
    result["ratio_best_over_eager"] = {k: round(best[k] / eager[k], 1) for k in best}
    result["ratio_rounds"] = {}
    for label, horizon in (("h1", 1), ("full", FUTURE_POINTS)):
        pred = load_predictor(scenario, predictor, horizon, directory=directory, threads=cores)
        rounds = []
        for _ in range(RATIO_ROUNDS):
            ort_rate = _rate(lambda p=pred: p.predict(t, n, m), len(t), min_seconds)
            with torch.no_grad():
                eager_rate = _rate(lambda h=horizon: eager_one_by_one(h), len(singles), min_seconds)
            rounds.append({"onnxruntime": round(ort_rate, 1), "torch_eager": round(eager_rate, 1),
                           "ratio": round(ort_rate / eager_rate, 1)})
        result["ratio_rounds"][label] = rounds
        log(f"bench-infer: A/B rounds {label}: ratios {[r['ratio'] for r in rounds]}")
    result["ratio_vs_torch_eager"] = {
        k: round(float(sorted(r["ratio"] for r in rounds)[len(rounds) // 2]), 1)
        for k, rounds in result["ratio_rounds"].items()}
    result["ratio_vs_paper"] = {k: round(best[k] / result["paper_target_steps_per_s"], 1) for k in best}
    result["goals"] = {
        "onnxruntime_vs_torch_eager_at_least_100x": all(v >= GOAL_RATIO_VS_TORCH
                                                        for v in result["ratio_vs_torch_eager"].values()),
        "h1_at_least_30000_target_steps_per_s": best["h1"] >= GOAL_H1_TARGET_STEPS_PER_S,
    }
    for k in best:
        log(f"bench-infer: best onnxruntime {k}: {best[k]:.0f} target-steps/s; "
            f"{result['ratio_vs_torch_eager'][k]}x torch eager per target (median of the A/B rounds), "
            f"{result['ratio_vs_paper'][k]}x the paper's {PAPER_MS_PER_TARGET_STEP} ms")
    result["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    result["reference_work_ms"]["end"] = reference_work_ms()
    log(f"bench-infer: goals {result['goals']} (load average {result['load_average_at_start']} -> "
        f"{result['load_average_at_end']}: other work on the machine lowers the wall-clock figures; "
        f"reference work {result['reference_work_ms']['start']} -> {result['reference_work_ms']['end']} ms)")
    return result


def run(args) -> int:
    from services.cli import CliError

    predictor = getattr(args, "predictor", None) or "meatp"
    seconds = getattr(args, "seconds", None) or 1.0
    try:
        result = bench(args.scenario, predictor, seconds, log=lambda m: print(m, file=sys.stderr))
    except FileNotFoundError as exc:
        raise CliError(f"--scenario {args.scenario}: {exc} (train and export it first)") from None
    text = json.dumps(result, indent=1)
    if args.json:
        write_atomic(args.json, text + "\n")
    else:
        print(text)
    return 0
