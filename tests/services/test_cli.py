"""The console script's argument checks: a bad value is refused before anything runs, naming the flag."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import main

TRAIN = ["train", "--model", "meatp", "--scenario", "highway", "--data", "d", "--out", "o"]


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["simulate", "--scenario", "highway", "--seed", "-3", "--out", "x"], "--seed"),
        (["simulate", "--scenario", "highway", "--minutes", "0", "--out", "x"], "--minutes"),
        (["simulate", "--scenario", "highway", "--cav-share", "1.5", "--out", "x"], "--cav-share"),
        ([*TRAIN, "--epochs", "0"], "--epochs"),
        ([*TRAIN, "--lr", "-1"], "--lr"),
        ([*TRAIN, "--threads", "x"], "--threads"),
        (["eval-detect", "--alpha", "1"], "--alpha"),
        (["eval-detect", "--all", "--horizons", "abc"], "--horizons"),
        (["eval-detect", "--all", "--horizons", "1,30"], "--horizons"),
        (["bench-e2e", "--targets", "500", "-5"], "--targets"),
        (["bench-e2e", "--budget-s", "0"], "--budget-s"),
        (["bench-e2e", "--measure-s", "90"], "--measure-s"),
        (["bench-detect", "--targets", "0"], "--targets"),
        (["loadtest", "--scenario", "highway", "--url", "notaurl"], "--url"),
        (["loadtest", "--scenario", "highway", "--replicas", "0"], "--replicas"),
        (["up", "--port", "70000"], "--port"),
        (["up", "--workers", "0"], "--workers"),
        # found by an audit: each of these started the work and ended in a traceback
        (["simulate", "--scenario", "highway", "--minutes", "inf", "--out", "x"], "--minutes"),
        (["simulate", "--scenario", "highway", "--seed", "2147483648", "--out", "x"], "--seed"),
        (["simulate", "--scenario", "highway", "--out", "/dev/null/run"], "--out"),
        (["bench-detect", "--targets", "1000000000000"], "--targets"),
        (["bench-detect", "--json", "/dev/null/x.json"], "--json"),  # its folder cannot be made
        (["eval-detect", "--json", "/"], "--json"),  # a folder, not a file
        (["bench-e2e", "--png", "/"], "--png"),
        ([*TRAIN[:-1], "/dev/null/o"], "--out"),  # not after an hour of training
    ],
)
def test_bad_values_are_refused_naming_the_flag(argv: list[str], flag: str, capsys, tmp_path,
                                                monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # nothing may be written anywhere, reports/ included
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and flag in err.splitlines()[-1]
    assert list(tmp_path.iterdir()) == []


def _fake_run(folder: Path, scenario: str) -> Path:
    folder.mkdir(parents=True)
    (folder / "meta.json").write_text(json.dumps({"scenario": scenario}))
    return folder


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["eval-detect", "--horizons", "3"], "--horizons"),  # was ignored without --all
        (["loadtest", "--replay", "{run}", "--minutes", "3"], "--minutes"),  # ignored: the run decides
        (["loadtest", "--replay", "{run}", "--scenario", "urban"], "--scenario"),
        # trained from scratch, silently, when the checkpoint was not there
        (["train", "--model", "cslstm", "--scenario", "highway", "--data", "{run}", "--out", "o", "--resume",
          "--ckpt-dir", "{tmp}/none"], "--resume"),
        (["export", "--scenario", "highway", "--model", "cslstm", "--out", "{tmp}"], "--out"),  # no card
    ],
)
def test_conflicting_or_missing_inputs_are_refused_before_any_work(argv: list[str], flag: str, capsys,
                                                                  tmp_path: Path, monkeypatch) -> None:
    run = _fake_run(tmp_path / "run", "highway")
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    code = main([a.format(run=run, tmp=tmp_path) for a in argv])
    assert code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch {argv[0]}: error: {flag}"), last
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize("command", [["calibrate", "--scenario", "highway", "--predictor", "cv", "--data"],
                                     ["eval-detect", "--data"], ["loadtest", "--replay"]])
def test_a_damaged_run_folder_is_one_line_naming_the_flag(command: list[str], tmp_path: Path, capsys) -> None:
    run = _fake_run(tmp_path / "run", "highway")  # a meta.json without the simulate keys
    (run / "trajectories.parquet").write_bytes(b"PAR1 truncated")
    assert main([*command, str(run)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch {command[0]}: error: {command[-1]}: {run}: meta.json"), last


def test_a_run_of_the_other_scenario_is_refused(short_highway_run, capsys) -> None:
    """calibrate, eval-detect and eval-predict filed another scenario's run under --scenario (and
    calibrate replaced the shipped urban calibration with it)."""
    for command in (["calibrate", "--predictor", "cv"], ["eval-detect"], ["eval-predict"]):
        assert main([*command, "--scenario", "urban", "--data", str(short_highway_run.path)]) == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert "--data" in last and "is a highway run, not --scenario urban" in last, last


@pytest.mark.slow
def test_sigterm_removes_a_half_written_run(tmp_path) -> None:
    """A terminated `hvwatch simulate` leaves neither its output folder nor its temporary one."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "simulate", "--scenario", "highway",
                             "--minutes", "60", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".run.tmp-*")) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert list(tmp_path.glob(".run.tmp-*")), "the simulation never started writing"
        time.sleep(2.0)  # well inside the SUMO loop
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 143
    finally:
        proc.kill()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_the_next_run_removes_what_a_killed_one_left(tmp_path) -> None:
    """SIGKILL leaves no chance to clean up: the next writer of the same folder removes the dead
    process's temporary folder, and never a live one's."""
    import shutil
    import subprocess
    import sys
    import time

    from loadtest.simulate import _atomic_dir

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "simulate", "--scenario", "highway",
                             "--minutes", "60", "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (left := list(tmp_path.glob(".run.tmp-*"))) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert left, "the simulation never started writing"
        live = _atomic_dir(out)  # while it runs: its folder is kept
        assert left[0].exists()
        shutil.rmtree(live)
    finally:
        proc.kill()
        proc.wait()
    assert left[0].exists()  # SIGKILL: nothing cleaned up
    mine = _atomic_dir(out)
    assert list(tmp_path.iterdir()) == [mine]
