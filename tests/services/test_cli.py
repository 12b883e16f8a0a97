"""The console script's argument checks: a bad value is refused before anything runs, naming the flag."""

from __future__ import annotations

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
        (["bench-detect", "--targets", "0"], "--targets"),
        (["loadtest", "--scenario", "highway", "--url", "notaurl"], "--url"),
        (["loadtest", "--scenario", "highway", "--replicas", "0"], "--replicas"),
        (["up", "--port", "70000"], "--port"),
        (["up", "--workers", "0"], "--workers"),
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
