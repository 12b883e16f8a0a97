"""Training: the loss goes down, resume continues exactly, and `hvwatch train` ships a real run's model."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from models.train import (
    EXPORT_RESERVE_S,
    DataSplits,
    ResumeMismatch,
    Tensors,
    TrainSettings,
    decoder_truth,
    load_checkpoint,
    train,
)


def synthetic(n: int, seed: int) -> Tensors:
    """Vehicles at random speeds with a little lateral drift, neighbours ahead: futures continue them."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(5, 30, (n, 1, 1))
    drift = rng.normal(0, 0.3, (n, 1, 1))
    t_hist = (np.arange(16) - 15)[None, :, None] * 0.2
    t_fut = np.arange(1, 26)[None, :, None] * 0.2
    # a gentle acceleration the constant-velocity prior does not know, visible in the history
    acc = rng.normal(0, 1.0, (n, 1, 1))
    hist = np.concatenate([drift * t_hist, v * t_hist + 0.5 * acc * t_hist**2], -1)
    fut = np.concatenate([drift * t_fut, v * t_fut + 0.5 * acc * t_fut**2], -1)
    nbr = hist[:, None] + np.array([0.0, 15.0])[None, None, None, :]
    nbr = np.repeat(nbr, 8, axis=1)
    mask = np.zeros((n, 8), np.float32)
    mask[:, 0] = 1
    return Tensors(torch.tensor(hist, dtype=torch.float32), torch.tensor(nbr, dtype=torch.float32),
                   torch.from_numpy(mask), torch.tensor(fut, dtype=torch.float32),
                   torch.ones(n, 25, dtype=torch.bool))


def data() -> DataSplits:
    return DataSplits(synthetic(512, 0), synthetic(128, 1), synthetic(128, 2), info={"lane_width_m": 3.2})


SETTINGS = TrainSettings(epochs=3, batch_size=64, warmup_steps=5, val_windows=128, eval_batch=128,
                         patience=10, threads=1, scheduled_sampling=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["meatp", "cslstm"])
def test_a_tiny_training_run_reduces_the_loss(tmp_path: Path, name: str) -> None:
    torch.set_num_threads(1)
    _, state = train(name, data(), SETTINGS, tmp_path / "ckpt.pt", progress=False, log=lambda m: None)
    history = state["history"]
    assert len(history) == 3
    assert history[-1]["train_loss"] < history[0]["train_loss"]


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    settings = replace(SETTINGS, epochs=2, samples_per_epoch=128)
    straight, _ = train("meatp", data(), settings, tmp_path / "a.pt", progress=False, log=lambda m: None)
    # stop after one epoch (same schedule: epochs=2), then resume for the second
    train("meatp", data(), replace(settings, max_minutes=1e-9), tmp_path / "b.pt", progress=False,
          log=lambda m: None)
    first = load_checkpoint(tmp_path / "b.pt")
    assert first["state"]["epoch"] == 1
    resumed, state = train("meatp", data(), settings, tmp_path / "b.pt", resume=True, progress=False,
                           log=lambda m: None)
    assert state["epoch"] == 2
    for (k, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_resume_refuses_other_settings_or_data(tmp_path: Path) -> None:
    """A resume with another batch size, seed, epoch count or dataset would continue another run
    (another LR schedule, a best score from another validation set): refused, naming what differs.
    The time budget and the threads may change."""
    torch.set_num_threads(1)
    settings = replace(SETTINGS, epochs=2, samples_per_epoch=128)
    ckpt = tmp_path / "c.pt"
    train("meatp", data(), replace(settings, max_minutes=1e-9), ckpt, progress=False, log=lambda m: None)
    with pytest.raises(ResumeMismatch, match="batch_size: 64 -> 128"):
        train("meatp", data(), replace(settings, batch_size=128), ckpt, resume=True, progress=False,
              log=lambda m: None)
    base = data()
    other = DataSplits(base.train, base.val, base.test, info={"lane_width_m": 3.5})
    with pytest.raises(ResumeMismatch, match="data lane_width_m"):
        train("meatp", other, settings, ckpt, resume=True, progress=False, log=lambda m: None)
    _, state = train("meatp", data(), replace(settings, threads=2, max_minutes=None), ckpt, resume=True,
                     progress=False, log=lambda m: None)
    assert state["epoch"] == 2


@pytest.mark.slow
def test_the_time_budget_keeps_room_for_the_finish(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    quiet = {"progress": False, "log": lambda m: None}
    # 10 minutes: the three tiny epochs and their finish fit
    _, state = train("meatp", data(), replace(SETTINGS, max_minutes=10.0), tmp_path / "a.pt", **quiet)
    assert (state["epoch"], state["stopped"]) == (3, "epochs")
    # 1 minute since the command began: the first epoch always runs, but a second one would eat
    # into the export's reserve, so the loop stops there
    _, state = train("meatp", data(), replace(SETTINGS, max_minutes=1.0), tmp_path / "b.pt",
                     started=time.monotonic(), **quiet)
    assert (state["epoch"], state["stopped"]) == (1, "time budget")
    assert EXPORT_RESERVE_S >= 30.0


@pytest.mark.slow
def test_early_stopping_waits_for_min_epochs(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    quiet = {"progress": False, "log": lambda m: None}
    # learning rate 0: every epoch after the first is no better, so patience 1 would stop at epoch 2
    frozen = replace(SETTINGS, epochs=5, samples_per_epoch=64, lr=0.0, patience=1)
    _, state = train("meatp", data(), replace(frozen, min_epochs=0), tmp_path / "a.pt", **quiet)
    assert (state["epoch"], state["stopped"]) == (2, "early stopping")
    _, state = train("meatp", data(), replace(frozen, min_epochs=4), tmp_path / "b.pt", **quiet)
    assert (state["epoch"], state["stopped"]) == (4, "early stopping")


def test_scheduled_sampling_feeds_own_means_to_a_share_of_the_batch() -> None:
    from models.meatp import MEATP, MEATPConfig

    torch.manual_seed(0)
    model = MEATP(MEATPConfig())
    batch = synthetic(10, 3)
    s = replace(SETTINGS, scheduled_sampling=0.5, scheduled_sampling_from_epoch=2)
    assert torch.equal(decoder_truth(model, batch, 1, s), batch.future)  # first epoch: teacher forcing
    fed = decoder_truth(model, batch, 2, s)
    assert torch.equal(fed[5:], batch.future[5:])
    with torch.no_grad():
        assert torch.allclose(fed[:5], model.decode(*batch.take(slice(0, 5)).inputs())[..., :2])


@pytest.mark.slow
def test_hvwatch_train_ships_onnx_and_card_from_a_real_run(tmp_path: Path) -> None:
    """A short real SUMO run, one quick epoch, then export with parity on its real windows."""
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate
    from services.cli import main

    run_dir = tmp_path / "run"
    simulate(builtin_world("highway"), 3.0, seed=3, out=run_dir, progress=False)
    out = tmp_path / "artifacts"
    argv = ["train", "--model", "meatp", "--scenario", "highway", "--data", str(run_dir), "--out", str(out),
            "--epochs", "1", "--samples-per-epoch", "256", "--threads", "1",
            "--ckpt-dir", str(tmp_path / "ck")]
    assert main(argv) == 0
    card = json.loads((out / "highway-meatp.card.json").read_text())
    assert card["data"]["scenario"] == "highway" and card["data"]["minutes"] == 3.0
    assert card["epochs"] == 1 and card["seed"] == 0
    assert set(card["onnx"]) == {"highway-meatp.onnx", "highway-meatp.h1.onnx"}
    for name, checks in card["parity_max_abs"].items():
        assert checks["real"] < 1e-4 and checks["random"] < 1e-4, name
    assert len(card["test"]["rmse_m"]) == 5 and card["test"]["n_samples"] > 0
    assert card["validation"]["ade_m"] > 0
    # wrong scenario for the data is a clear error
    bad = ["train", "--model", "cslstm", "--scenario", "urban", "--data", str(run_dir), "--out", str(out),
           "--epochs", "1", "--samples-per-epoch", "64", "--threads", "1", "--ckpt-dir", str(tmp_path / "ck")]
    assert main(bad) == 2
