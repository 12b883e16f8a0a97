"""`hvwatch train`: train a learnt predictor on a simulated run's windows, export it, write its card.

    hvwatch train --model meatp|meatp-noshare|cslstm --scenario S --data DIR --out DIR
                  [--epochs N] [--samples-per-epoch N] [--max-minutes M] [--resume]

Data (`models.dataset`, PROTOCOL §3): the run's windows at noise level 0 (stride 10 = one window per
target per second), with shared information for `meatp` and `cslstm` and without it (the target's
ego CAV's own perception) for `meatp-noshare`. Normal vehicles only; the PROTOCOL split by vehicle
id: train / validation / test. Windows whose future is not fully observed are left out of training
(teacher forcing feeds the true previous point to the decoder), and of validation.

Optimisation (choices the paper leaves open are here): Adam at the paper's 0.01 for MEATP (CS-LSTM:
0.001, the rate of Deo & Trivedi's code), linear warm-up over `warmup_steps` then cosine decay to
`min_lr_ratio` of it, gradient norm clipped at `grad_clip`, batch `batch_size`. Loss
`models.meatp.trajectory_loss` (NLL weight 0.1, L2 weight 1.0). MEATP trains with teacher forcing
(decoder input k = true point k-1); from epoch `scheduled_sampling_from_epoch` on, a share
`scheduled_sampling` of each batch is instead fed the model's own autoregressive means (decoded
without gradient, then one parallel pass: two-pass scheduled sampling, Mihaylova & Martins 2019), so
the decoder learns to correct its own drift, the way it is used. Each epoch draws
`samples_per_epoch` training windows (default 80,000, about the highway run's whole training set, so
an epoch costs the same on every scenario: the urban run has three times the windows) in a seeded
order. `max_minutes` (default 60) is the wall-time budget of the whole command, data loading, final
evaluation and export included: before each epoch the loop stops if that epoch (timed as the last
one) and the finish (the final evaluation, timed from the last validation, and the export) would not
fit. After each epoch: the
validation ADE of the autoregressive 25-point decoding on a fixed subset (`val_windows`), which
picks the best epoch and stops early after `patience` epochs without improvement, but not before
epoch `min_epochs` (15): while the learning rate is high and scheduled sampling has just begun the
validation ADE jumps by 0.3 m from epoch to epoch (the urban MEATP's default run stopped at epoch 8,
its best still that of epoch 2; the highway runs stopped after 23-27 epochs either way); a checkpoint
(model, optimiser, schedule, RNG, history) is written every epoch, so `--resume` continues a run
that was stopped or hit `--max-minutes`. Seeded: torch, numpy, the epoch orders.

At the end the best epoch is exported (`models.export`: `<scenario>-<model>.onnx` and `.h1.onnx`,
parity-checked on random and real windows) and the model card `<scenario>-<model>.card.json` written:
data, seed, epochs, settings, the command line, validation and test metrics, sha256 of the graphs.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models.cslstm import CSLSTM, CSLSTMConfig
from models.export import artifact_paths, export_predictor
from models.meatp import MEATP, MEATPConfig, trajectory_loss
from services.cli import LEARNT_PREDICTORS
from services.files import write_json
from services.paths import CACHE_DIR
from services.windows import FUTURE_POINTS

DEFAULT_CKPT_DIR = CACHE_DIR / "train"


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 40
    samples_per_epoch: int | None = 80_000  # None: every training window each epoch
    batch_size: int = 256
    lr: float | None = None             # None: the model's default (LEARNING_RATES)
    warmup_steps: int = 200
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    nll_weight: float = 0.1
    l2_weight: float = 1.0
    scheduled_sampling: float = 0.5     # share of a batch decoded from the model's own means (MEATP)
    scheduled_sampling_from_epoch: int = 2
    patience: int = 6
    min_epochs: int = 15                # no early stop before: see the module docstring
    val_windows: int = 4000
    eval_batch: int = 2048
    max_minutes: float | None = 60.0    # the whole command's wall time; None: no budget
    seed: int = 0
    threads: int = 0                    # 0: all cores
    stride: int = 10
    noise_level: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


LEARNING_RATES = {"meatp": 0.01, "meatp-noshare": 0.01, "cslstm": 0.001}
PARITY_REAL_WINDOWS = 64  # test windows drawn for the export's parity check on real inputs
# what a resumed run may change: the time budget and the threads (neither changes what is learnt;
# anything else, the data, the seed, the epochs of the LR schedule, would make the resumed run
# another run than the one checkpointed, its best score compared with another validation set)
RESUME_MAY_CHANGE = frozenset({"max_minutes", "threads"})


class ResumeMismatch(ValueError):
    """--resume against a checkpoint of another model, other data or other settings."""


def resume_mismatch(ckpt: dict, settings: TrainSettings, data_info: dict) -> list[str]:
    """'name: checkpoint's -> now's' for each training setting and data field that differs."""
    out = []
    saved, now = ckpt.get("settings", {}), settings.to_dict()
    for key in sorted(set(saved) | set(now)):
        if key not in RESUME_MAY_CHANGE and saved.get(key) != now.get(key):
            out.append(f"{key}: {saved.get(key)!r} -> {now.get(key)!r}")
    saved_data = ckpt.get("data", {})
    for key in sorted(set(saved_data) | set(data_info)):
        if saved_data.get(key) != data_info.get(key):
            out.append(f"data {key}: {saved_data.get(key)!r} -> {data_info.get(key)!r}")
    return out


def build_model(name: str, config: dict | None = None, lane_width_m: float | None = None) -> nn.Module:
    """A fresh network for a learnt predictor (its config may be given, e.g. from a checkpoint)."""
    if name in ("meatp", "meatp-noshare"):
        return MEATP(MEATPConfig(**config) if config else MEATPConfig())
    if name == "cslstm":
        if config:
            return CSLSTM(CSLSTMConfig(**config))
        if lane_width_m is None:
            raise ValueError("a fresh CS-LSTM needs the lane width of its training roads (lane_width_m)")
        return CSLSTM(CSLSTMConfig(lane_width_m=lane_width_m))
    raise ValueError(f"model must be one of {', '.join(LEARNT_PREDICTORS)}, got {name!r}")


def lr_at(step: int, total_steps: int, base_lr: float, s: TrainSettings) -> float:
    if step < s.warmup_steps:
        return base_lr * (step + 1) / s.warmup_steps
    progress = min(1.0, (step - s.warmup_steps) / max(1, total_steps - s.warmup_steps))
    return base_lr * (s.min_lr_ratio + (1 - s.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


# ------------------------------------------------------------------------------------------ data


@dataclass
class Tensors:
    """Windows as torch tensors: the model inputs and the (fully observed) future."""

    target_hist: torch.Tensor
    nbr_hist: torch.Tensor
    nbr_mask: torch.Tensor
    future: torch.Tensor
    future_valid: torch.Tensor

    def __len__(self) -> int:
        return self.target_hist.shape[0]

    def take(self, idx: torch.Tensor | np.ndarray | slice) -> Tensors:
        if isinstance(idx, np.ndarray):
            idx = torch.from_numpy(idx)
        return Tensors(self.target_hist[idx], self.nbr_hist[idx], self.nbr_mask[idx], self.future[idx],
                       self.future_valid[idx])

    def inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.target_hist, self.nbr_hist, self.nbr_mask

    @staticmethod
    def from_windows(w) -> Tensors:
        return Tensors(torch.from_numpy(np.ascontiguousarray(w.target_hist, dtype=np.float32)),
                       torch.from_numpy(np.ascontiguousarray(w.nbr_hist, dtype=np.float32)),
                       torch.from_numpy(np.ascontiguousarray(w.nbr_mask, dtype=np.float32)),
                       torch.from_numpy(np.ascontiguousarray(w.future, dtype=np.float32)),
                       torch.from_numpy(np.ascontiguousarray(w.future_valid, dtype=bool)))


@dataclass
class DataSplits:
    train: Tensors
    val: Tensors
    test: Tensors
    info: dict = field(default_factory=dict)


def load_splits(data_dir: Path, model: str, settings: TrainSettings, progress: bool = True) -> DataSplits:
    """Normal-vehicle windows of the run, split by vehicle id (PROTOCOL §3)."""
    from loadtest.simulate import load_run
    from models.dataset import load_windows, run_split

    run = load_run(data_dir)
    share = model != "meatp-noshare"
    windows = load_windows(run, noise_level=settings.noise_level, share=share, stride=settings.stride,
                           progress=progress)
    split = run_split(run, seed=0)
    normal = windows.select(windows.kind == 0)
    full_future = normal.future_valid.all(axis=1)
    parts = {}
    for name in ("train", "val", "test"):
        part = normal.of_vehicles(getattr(split, name))
        if name != "test":
            part = part.select(part.future_valid.all(axis=1))
        parts[name] = part
    meta = run.meta
    info = {
        "run": str(Path(data_dir)),
        "scenario": meta.get("scenario"), "seed": meta.get("seed"), "minutes": meta.get("minutes"),
        "lane_width_m": float(meta["lane_width_m"]),  # required and checked by read_run
        "share": share, "noise_level": settings.noise_level, "stride": settings.stride,
        "windows_normal": int(len(normal)), "windows_full_future": int(full_future.sum()),
        "windows_train": len(parts["train"]), "windows_val": len(parts["val"]),
        "windows_test": len(parts["test"]),
        "vehicles_train": len(split.train), "vehicles_val": len(split.val), "vehicles_test": len(split.test),
    }
    return DataSplits(*(Tensors.from_windows(parts[n]) for n in ("train", "val", "test")), info=info)


# ------------------------------------------------------------------------------------- evaluation


@torch.no_grad()
def predict(model: nn.Module, data: Tensors, batch: int, horizon_points: int = FUTURE_POINTS) -> np.ndarray:
    model.eval()
    out = [model.decode(*data.take(slice(lo, lo + batch)).inputs(), horizon_points).numpy()
           for lo in range(0, len(data), batch)]
    return np.concatenate(out) if out else np.zeros((0, horizon_points, 5), np.float32)


def evaluate(model: nn.Module, data: Tensors, batch: int) -> dict:
    """PROTOCOL metrics of the autoregressive decoding, plus the mean NLL over valid points."""
    from models.meatp import bivariate_nll
    from services.metrics import prediction_metrics

    pred = predict(model, data, batch)
    fut, valid = data.future.numpy(), data.future_valid.numpy()
    metrics = prediction_metrics(pred, fut, valid)
    nll = bivariate_nll(torch.from_numpy(pred), torch.from_numpy(fut)).numpy()
    metrics["nll"] = float(nll[valid].mean()) if valid.any() else float("nan")
    metrics["h1_error_m"] = float(np.hypot(*(pred[:, 0, :2] - fut[:, 0]).T)[valid[:, 0]].mean())
    return metrics


def decoder_truth(model: nn.Module, batch: Tensors, epoch: int, settings: TrainSettings) -> torch.Tensor:
    """What the decoder is fed as the previous points: the true future, or (scheduled sampling, a
    share of the rows) the model's own autoregressive means. The loss is always against the truth."""
    share = settings.scheduled_sampling if epoch >= settings.scheduled_sampling_from_epoch else 0.0
    n_own = int(round(share * len(batch)))
    if not isinstance(model, MEATP) or n_own == 0:
        return batch.future
    with torch.no_grad():
        own = model.decode(*batch.take(slice(0, n_own)).inputs())[..., 0:2]
    return torch.cat([own, batch.future[n_own:]], dim=0)


# ------------------------------------------------------------------------------------ checkpoints


def save_checkpoint(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # atomic: an interrupted save never leaves half a checkpoint


def load_checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


# ---------------------------------------------------------------------------------------- training


EXPORT_RESERVE_S = 60.0  # the export's parity checks and the card, kept free of the time budget


def checkpoint_path(ckpt_dir: Path | str, scenario: str, model_name: str) -> Path:
    return Path(ckpt_dir) / f"{scenario}-{model_name}.ckpt.pt"


def train(model_name: str, data: DataSplits, settings: TrainSettings, ckpt_path: Path, resume: bool = False,
          progress: bool = True, log=print, started: float | None = None) -> tuple[nn.Module, dict]:
    """Train with validation each epoch, early stopping and checkpoints; returns the best model.

    `started` (time.monotonic() when the command began, default now) is where `max_minutes` counts from."""
    from tqdm import tqdm

    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed)
    ckpt = load_checkpoint(ckpt_path) if resume and ckpt_path.is_file() else None
    # a resumed model keeps its checkpoint's config (defaults may have changed since)
    model = build_model(model_name, ckpt["config"] if ckpt else None,
                        lane_width_m=data.info.get("lane_width_m"))
    base_lr = settings.lr if settings.lr is not None else LEARNING_RATES[model_name]
    optimiser = torch.optim.Adam(model.parameters(), lr=base_lr)
    n_train = len(data.train)
    if n_train == 0:
        raise ValueError("no training windows")
    per_epoch = min(n_train, settings.samples_per_epoch or n_train)
    steps_per_epoch = math.ceil(per_epoch / settings.batch_size)
    total_steps = steps_per_epoch * settings.epochs
    val = data.val.take(np.random.default_rng([settings.seed, 7]).permutation(len(data.val))[
        : settings.val_windows]) if len(data.val) else data.val

    state = {"epoch": 0, "step": 0, "best_score": float("inf"), "best_epoch": 0, "best_state": None,
             "bad_epochs": 0, "history": [], "train_seconds": 0.0}
    if ckpt is not None:
        if ckpt["model_name"] != model_name:
            raise ResumeMismatch(f"checkpoint {ckpt_path} is of {ckpt['model_name']}, not {model_name}")
        differ = resume_mismatch(ckpt, settings, data.info)
        if differ:
            raise ResumeMismatch(f"checkpoint {ckpt_path} was trained with other " + "; ".join(differ)
                                 + ": resume with the same data and settings, or drop --resume")
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimiser"])
        state = ckpt["state"]
        torch.set_rng_state(ckpt["torch_rng"])
        log(f"train: resumed {ckpt_path} after epoch {state['epoch']}")

    started = time.monotonic() if started is None else started
    deadline = None if settings.max_minutes is None else started + settings.max_minutes * 60.0
    stopped = "epochs"
    epochs_this_call = 0
    last_epoch_s = finish_s = 0.0
    while state["epoch"] < settings.epochs:
        if state["bad_epochs"] >= settings.patience and state["epoch"] >= settings.min_epochs:
            stopped = "early stopping"
            break
        if deadline is not None and epochs_this_call > 0 and \
                time.monotonic() + last_epoch_s + finish_s > deadline:
            stopped = "time budget"  # every epoch is a whole one, and the finish fits the budget
            break
        epoch = state["epoch"] + 1
        epochs_this_call += 1
        model.train()
        order = np.random.default_rng([settings.seed, epoch]).permutation(n_train)[:per_epoch]
        sums = {"loss": 0.0, "nll": 0.0, "l2_m": 0.0}
        bar = tqdm(range(steps_per_epoch), desc=f"{model_name} epoch {epoch}", unit="batch",
                   disable=not progress, leave=False)
        t_epoch = time.monotonic()
        for i in bar:
            batch = data.train.take(order[i * settings.batch_size:(i + 1) * settings.batch_size])
            for group in optimiser.param_groups:
                group["lr"] = lr_at(state["step"], total_steps, base_lr, settings)
            pred = model(*batch.inputs(), decoder_truth(model, batch, epoch, settings))
            loss, parts = trajectory_loss(pred, batch.future, settings.nll_weight, settings.l2_weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
            optimiser.step()
            state["step"] += 1
            sums["loss"] += float(loss.detach())
            sums["nll"] += parts["nll"]
            sums["l2_m"] += parts["l2_m"]
            if i % 20 == 0:
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}", l2=f"{parts['l2_m']:.2f}m")
        n_steps = steps_per_epoch
        t_val = time.monotonic()
        val_metrics = evaluate(model, val, settings.eval_batch) if len(val) else {}
        # the finish evaluates the whole validation and test splits the way `val` was just evaluated
        finish_s = (time.monotonic() - t_val) * (len(data.val) + len(data.test)) / max(1, len(val)) \
            + EXPORT_RESERVE_S
        score = val_metrics.get("ade_m", float("nan"))
        row = {"epoch": epoch, "lr": optimiser.param_groups[0]["lr"], "steps": n_steps,
               **{f"train_{k}": v / n_steps for k, v in sums.items()},
               **{f"val_{k}": v for k, v in val_metrics.items()},
               "epoch_seconds": round(time.monotonic() - t_epoch, 1)}
        state["history"].append(row)
        if math.isfinite(score) and score < state["best_score"]:
            state.update(best_score=score, best_epoch=epoch, bad_epochs=0,
                         best_state={k: v.clone() for k, v in model.state_dict().items()})
        else:
            state["bad_epochs"] += 1
        state["epoch"] = epoch
        last_epoch_s = time.monotonic() - t_epoch
        state["train_seconds"] += last_epoch_s
        save_checkpoint(ckpt_path, {"model_name": model_name, "config": model.cfg.to_dict(),
                                    "model": model.state_dict(), "optimiser": optimiser.state_dict(),
                                    "state": state, "torch_rng": torch.get_rng_state(),
                                    "settings": settings.to_dict(), "data": data.info})
        rmse = "/".join(f"{r:.2f}" for r in val_metrics.get("rmse_m", []))
        log(f"train: {model_name} epoch {epoch}: train loss {row['train_loss']:.3f} "
            f"(L2 {row['train_l2_m']:.2f} m) | val ADE {score:.3f} m, RMSE 1-5 s {rmse}, "
            f"h1 {val_metrics.get('h1_error_m', float('nan')):.3f} m | {row['epoch_seconds']} s")
    if state["best_state"] is not None:
        model.load_state_dict(state["best_state"])
    model.eval()
    state["stopped"] = stopped if state["epoch"] < settings.epochs else "epochs"
    return model, state


# ------------------------------------------------------------------------------------------- card


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def write_card(path: Path, card: dict) -> None:
    write_json(path, _clean(card))


def train_and_ship(model_name: str, scenario: str, data_dir: Path, out_dir: Path, settings: TrainSettings,
                   ckpt_dir: Path = DEFAULT_CKPT_DIR, resume: bool = False, progress: bool = True,
                   command: str | None = None, log=print) -> dict:
    """Train, export both graphs, write the model card; returns the card."""
    started = time.monotonic()  # the time budget covers loading, training, evaluation and export
    threads = settings.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    data = load_splits(data_dir, model_name, settings, progress=progress)
    log(f"train: {model_name} on {scenario}: {data.info['windows_train']} train / {data.info['windows_val']} "
        f"val / {data.info['windows_test']} test windows, {threads} thread(s)")
    ckpt_path = checkpoint_path(ckpt_dir, scenario, model_name)
    model, state = train(model_name, data, settings, ckpt_path, resume=resume, progress=progress, log=log,
                         started=started)
    val_metrics = evaluate(model, data.val, settings.eval_batch) if len(data.val) else {}
    test_metrics = evaluate(model, data.test, settings.eval_batch) if len(data.test) else {}
    # real windows for the parity check: 64 drawn across the test split (its first 64 were the first
    # seconds of the run, a few vehicles on an emptier road)
    inputs = data.test.inputs()
    rows = np.random.default_rng([settings.seed, 11]).permutation(len(data.test))[:PARITY_REAL_WINDOWS]
    real = tuple(t[np.sort(rows)].numpy() for t in inputs)
    export = export_predictor(model, out_dir, scenario, model_name, real_inputs=real)
    card = {
        "predictor": model_name, "scenario": scenario,
        "architecture": type(model).__name__, "config": model.cfg.to_dict(),
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "data": data.info,
        "seed": settings.seed,
        "epochs": state["epoch"], "best_epoch": state["best_epoch"], "stopped_by": state["stopped"],
        "training": {**settings.to_dict(), "lr": settings.lr or LEARNING_RATES[model_name],
                     "optimiser": "Adam", "schedule": "linear warm-up, cosine decay",
                     "loss": f"{settings.nll_weight} * bivariate NLL + {settings.l2_weight} * L2 (Euclidean)",
                     "threads": threads, "train_seconds": round(state["train_seconds"], 1),
                     "wall_seconds": round(time.monotonic() - started, 1)},
        "command": command,
        "validation": val_metrics, "test": test_metrics,
        "history": state["history"],
        "onnx": export["files"], "parity_max_abs": export["parity_max_abs"],
        "inputs": {"target_hist": "[B,16,2]", "nbr_hist": "[B,8,16,2]", "nbr_mask": "[B,8]"},
        "output": {"pred": "[B,T,5] (mu_x, mu_y, sigma_x, sigma_y, rho), metres, target frame"},
        "software": {"torch": torch.__version__, "python": platform.python_version()},
    }
    write_card(artifact_paths(out_dir, scenario, model_name)["card"], card)
    log(f"train: wrote {', '.join(export['files'])} and the card to {out_dir}; test ADE "
        f"{test_metrics.get('ade_m', float('nan')):.3f} m, RMSE 1-5 s "
        f"{'/'.join(f'{r:.2f}' for r in test_metrics.get('rmse_m', []))}")
    return card


def run(args) -> int:
    from services.cli import SCENARIOS, CliError

    data_dir = Path(args.data)
    if not (data_dir / "meta.json").is_file():
        raise CliError(f"--data: {data_dir} is not an `hvwatch simulate` folder (no meta.json)")
    run_scenario = json.loads((data_dir / "meta.json").read_text()).get("scenario")
    # another built-in scenario's run is a mistake; a run of the user's own network ("custom") is what
    # --data is for, as for calibrate and export
    if run_scenario in SCENARIOS and run_scenario != args.scenario:
        raise CliError(f"--data: {data_dir} is a {run_scenario} run, not --scenario {args.scenario}")
    overrides = {}
    for name in ("epochs", "samples_per_epoch", "batch_size", "max_minutes", "threads", "stride", "lr"):
        value = getattr(args, name, None)
        if value is not None:
            if value <= 0 if name != "threads" else value < 0:
                raise CliError(f"--{name.replace('_', '-')} must be positive, got {value}")
            overrides[name] = value
    settings = replace(TrainSettings(seed=args.seed), **overrides)
    ckpt_dir = Path(getattr(args, "ckpt_dir", None) or DEFAULT_CKPT_DIR)
    ckpt = checkpoint_path(ckpt_dir, args.scenario, args.model)
    if args.resume and not ckpt.is_file():  # trained from scratch, silently, before
        raise CliError(f"--resume: no checkpoint {ckpt} (--ckpt-dir {ckpt_dir}); drop --resume to start anew")
    command = "hvwatch " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else None
    try:
        train_and_ship(args.model, args.scenario, data_dir, Path(args.out), settings,
                       ckpt_dir=ckpt_dir, resume=args.resume,
                       command=command, log=lambda m: print(m, file=sys.stderr))
    except ResumeMismatch as exc:
        raise CliError(f"--resume: {exc}") from None
    return 0
