"""The console script's argument checks: a bad value is refused before anything runs, naming the flag."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import main
from services.paths import REPO_ROOT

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
        # os.access is always true for root: these passed the check and failed after the work
        (["bench-detect", "--targets", "1", "--steps", "1", "--json", "/proc/nope/x.json"], "--json"),
        (["bench-detect", "--targets", "1", "--steps", "1", "--json", "/proc/x.json"], "--json"),
        ([*TRAIN[:-1], "/proc/hvwatch-o"], "--out"),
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


def test_the_output_checks_leave_nothing_behind(tmp_path: Path) -> None:
    """The writability check makes the missing folders and a probe file to prove it, then removes them:
    parsing the arguments writes nothing."""
    from services.cli import build_parser

    deep = tmp_path / "a" / "b" / "report.json"
    (tmp_path / "out").mkdir()
    args = build_parser().parse_args(["bench-detect", "--json", str(deep)])
    assert args.json == str(deep)
    build_parser().parse_args(["simulate", "--scenario", "highway", "--out", str(tmp_path / "run" / "x")])
    build_parser().parse_args(["simulate", "--scenario", "highway", "--out", str(tmp_path / "out")])
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["out"]


@pytest.mark.parametrize(("argv", "line"), [
    (["simulate", "--scenario", "highway", "--out", "{file}"],
     "hvwatch simulate: error: argument --out: '{file}' exists and is not a folder"),  # was --out: --out:
    (["bench-detect", "--json", "{file}/x.json"],
     "hvwatch bench-detect: error: argument --json: '{file}/x.json': '{file}' is not a folder"),
    (["worker", "--bogus"], "hvwatch worker: error: unrecognized arguments: --bogus"),  # was `hvwatch:`
    (["--bogus", "worker"], "hvwatch worker: error: unrecognized arguments: --bogus"),
])
def test_argument_errors_name_the_command_and_the_flag_once(argv: list[str], line: str, tmp_path: Path,
                                                            capsys) -> None:
    file = tmp_path / "file"
    file.write_text("")
    with pytest.raises(SystemExit) as info:
        main([a.format(file=file) for a in argv])
    assert info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == line.format(file=file)


def _fake_run(folder: Path, scenario: str) -> Path:
    folder.mkdir(parents=True)
    (folder / "meta.json").write_text(json.dumps({"scenario": scenario}))
    return folder


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["eval-detect", "--horizons", "3"], "--horizons"),  # was ignored without --all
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


def test_a_damaged_detector_calibration_is_named_not_blamed_on_noise(tmp_path: Path, monkeypatch,
                                                                    capsys) -> None:
    """A truncated detector JSON was reported as `--noise: Unterminated string ...` (no file named)."""
    import functools

    import services.eval_detect as eval_detect
    from services.calibrate import load_detector

    (tmp_path / "highway-cv.detector.json").write_text('{"schema": "hvwatch.detector/1", "noise')
    monkeypatch.setattr(eval_detect, "load_detector", functools.partial(load_detector, artifacts=tmp_path))
    assert main(["eval-detect", "--predictor", "cv", "--data", str(tmp_path / "unused")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch eval-detect: error: {tmp_path / 'highway-cv.detector.json'}: "), last


def test_a_worker_without_its_models_is_one_line(tmp_path: Path, monkeypatch, capsys, fresh_settings) -> None:
    """Missing or damaged artifacts were a FileNotFoundError / InvalidProtobuf traceback at start-up."""
    (tmp_path / "highway-meatp.h1.onnx").write_bytes(b"truncated")
    monkeypatch.setenv("HVWATCH_REDIS_URL", "redis://127.0.0.1:1/0")  # not listening: models come next
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(tmp_path))
    assert main(["worker"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"hvwatch worker: error: HVWATCH_ARTIFACTS_DIR ({tmp_path}): {tmp_path}/"), err
    assert "not a loadable ONNX graph" in err and "Traceback" not in err


@pytest.mark.parametrize("card", ['{"config": ', '{"no": "config"}'])
def test_export_refuses_a_damaged_card_naming_it(tmp_path: Path, card: str, capsys) -> None:
    """A card without its config was a KeyError traceback; a truncated one did not name the file."""
    (tmp_path / "highway-meatp.card.json").write_text(card)
    before = sorted(tmp_path.iterdir())
    assert main(["export", "--scenario", "highway", "--model", "meatp", "--out", str(tmp_path)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch export: error: --model meatp: {tmp_path / 'highway-meatp.card.json'} "
                           "is not a model card"), last
    assert sorted(tmp_path.iterdir()) == before


@pytest.mark.parametrize(("url", "reason"), [
    ("redis://:wrong@127.0.0.1:{port}/0", "the server refused the credentials"),
    ("redis://127.0.0.1:{port}/0", "the server refused the credentials"),  # no password at all
    ("redis://:sekret@127.0.0.1:{port}/99", "the server refused it (DB index is out of range)"),
])
def test_a_redis_that_refuses_the_url_stops_api_and_worker(tmp_path: Path, monkeypatch, capsys,
                                                           fresh_settings, url: str, reason: str) -> None:
    """A bad password or db index would be refused forever: the API served 503s and the worker crashed
    with redis-py's traceback (db) or waited for good (password). A Redis not up yet is still waited for."""
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path, "--requirepass", "sekret")
    try:
        for command in (["worker"], ["api", "--port", "1"]):
            monkeypatch.setenv("HVWATCH_REDIS_URL", url.format(port=port))
            fresh_settings()
            assert main(command) == 2
            err = capsys.readouterr().err.strip().splitlines()[-1]
            assert err.startswith(f"hvwatch {command[0]}: error: HVWATCH_REDIS_URL: {reason}"), err
            assert "sekret" not in err and "wrong" not in err
    finally:
        proc.terminate()
        proc.wait(10)


def test_a_bad_ngsim_file_is_one_line_naming_the_flag(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "trajectories.txt"
    bad.write_text("not an NGSIM file\n")
    assert main(["eval-predict", "--scenario", "highway", "--ngsim", str(bad),
                 "--json", str(tmp_path / "out.json")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch eval-predict: error: --ngsim: {bad}: "), last


@pytest.mark.slow
def test_a_run_without_calibration_vehicles_is_named_by_its_flag(tmp_path: Path, capsys, monkeypatch) -> None:
    import services.calibrate
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate

    # should the refusal ever fail, the shipped calibration is not the one replaced
    monkeypatch.setattr(services.calibrate, "detector_path", lambda s, p, *_: tmp_path / f"{s}-{p}.json")
    run = tmp_path / "short"
    simulate(builtin_world("highway"), 0.05, seed=3, out=run, progress=False)  # 3 s: no vehicle qualifies
    assert main(["calibrate", "--scenario", "highway", "--predictor", "cv", "--data", str(run)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hvwatch calibrate: error: --data: {run}: calibration needs"), last


@pytest.mark.parametrize(("argv", "flag"), [
    (["eval-detect", "--all", "--scenario", "urban"], "--scenario"),
    (["eval-detect", "--all", "--scenario", "highway"], "--scenario"),  # the default, given: still ignored
    (["eval-detect", "--all", "--predictor", "cv"], "--predictor"),
    (["eval-detect", "--all", "--detector", "glrt"], "--detector"),
    (["eval-detect", "--all", "--noise", "4"], "--noise"),
    (["eval-detect", "--all", "--update-scenario", "urban", "--predictor", "cv"], "--predictor"),
    (["diagnose-detect", "--all", "--scenario", "urban"], "--scenario"),
])
def test_a_flag_all_would_ignore_is_refused_at_once(argv: list[str], flag: str, tmp_path: Path) -> None:
    """Each of these was accepted and started the hours-long grid without the flag. A real process
    under a timeout: should the refusal regress, the test fails in a minute instead of running for hours."""
    import subprocess
    import sys
    import time

    out = tmp_path / "report.json"  # had the grid started, nothing of it lands in reports/
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "services.cli", *argv, "--json", str(out)],
                          capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert proc.returncode == 2, proc.stderr
    assert time.monotonic() - t0 < 30
    assert proc.stderr.startswith(f"hvwatch {argv[0]}: error: {flag}: not with --all ("), proc.stderr
    assert proc.stderr.count("\n") == 1  # one line, no traceback
    assert list(tmp_path.iterdir()) == []


def test_train_takes_a_run_of_your_own_network(tmp_path: Path, capsys) -> None:
    """`train --data` refused every run but its scenario's (a run of the user's network is "custom"),
    while calibrate and export take one; another built-in scenario's run is still refused."""
    other = _fake_run(tmp_path / "highway-run", "highway")
    assert main(["train", "--model", "meatp", "--scenario", "urban", "--data", str(other),
                 "--out", str(tmp_path / "out")]) == 2
    assert "is a highway run, not --scenario urban" in capsys.readouterr().err
    own = _fake_run(tmp_path / "own-run", "custom")  # no trajectories: refused further on, for that
    rc = main(["train", "--model", "meatp", "--scenario", "urban", "--data", str(own),
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "is a custom run" not in err and "--data" in err, err
