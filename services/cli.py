"""The one console script, `hvwatch`: each sub-command is a thin wrapper over a module's `run(args)`.

Modules are imported lazily so that `hvwatch --help` is instant and the service commands never
import torch or SUMO.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import signal
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

SCENARIOS = ("highway", "urban")
PREDICTORS = ("cv", "cslstm", "meatp-noshare", "meatp")
LEARNT_PREDICTORS = ("meatp", "meatp-noshare", "cslstm")
DETECTORS = ("cusum", "mcusum", "glrt")
NOISE_LEVELS = (0, 1, 2, 3, 4)
SUMO_MAX_SEED = 2**31 - 1  # SUMO's --seed is a C int


class CliError(Exception):
    """A user mistake: printed as one line naming the bad field, exit status 2."""


def _positive_float(at_most: float | None = None) -> Callable[[str], float]:
    """A number > 0 (and <= `at_most` when given), or argparse's error (which names the flag)."""
    bound = "positive and finite" if at_most is None else f"in (0, {at_most:g}]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not (math.isfinite(value) and value > 0 and (at_most is None or value <= at_most)):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text!r}")
        return value

    return parse


def _int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """A whole number >= `low` (and <= `high` when given), or argparse's error (which names the flag)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f"in {low}..{high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text!r}")
        return value

    return parse


def _writable_folder(target: Path, folder: Path) -> None:
    """argparse's error unless `folder` can be made (with its missing ancestors) and a file created in
    it, for writing `target`. Proved by doing it, not by os.access: root passes every access check,
    and /proc or a read-only mount refuse what the mode bits allow; so the work is not started to
    fail at its end. The probe file and the folders made for the check are removed again."""

    def refused(at: Path, why: str) -> argparse.ArgumentTypeError:
        # the path given first, when the trouble is one of its ancestors
        given = "" if at == target else f"{str(target)!r}: "
        return argparse.ArgumentTypeError(f"{given}{str(at)!r} {why}")

    missing = []
    ancestor = folder
    while not ancestor.exists() and ancestor != ancestor.parent:
        missing.append(ancestor)
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise refused(ancestor, "is not a folder")
    made: list[Path] = []
    try:
        for at in reversed(missing):
            try:
                at.mkdir()
            except OSError as exc:
                raise refused(at, f"cannot be made as a folder ({exc.strerror or exc})") from None
            made.append(at)
        try:
            fd, probe = tempfile.mkstemp(prefix=".hvwatch-probe-", dir=folder)
        except OSError as exc:
            raise refused(folder, f"takes no new file ({exc.strerror or exc})") from None
        os.close(fd)
        os.unlink(probe)
    finally:
        for made_folder in reversed(made):
            try:
                made_folder.rmdir()
            except OSError:  # something else put a file in it meanwhile: it is not ours alone
                pass


# The messages do not name the flag: argparse prefixes "argument --flag: " itself.
def _out_file(text: str) -> str:
    """A file path to write (a report, a figure): not a folder, and a file can be created beside it."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; give a file path")
    if path.exists() and not os.access(path, os.W_OK):  # protected by its owner: not replaced
        raise argparse.ArgumentTypeError(f"{text!r} is not writable")
    # services.files writes a temporary sibling and renames it: the folder must take a new file
    _writable_folder(path, path.parent)
    return text


def _out_dir(text: str) -> str:
    """A folder to write into: a folder if it exists, else one that can be made, and files created in."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a folder")
    _writable_folder(path, path)
    return text


def _http_url(text: str) -> str:
    if not re.match(r"^https?://[^/\s]+", text):
        raise argparse.ArgumentTypeError(f"must be an http:// or https:// URL, got {text!r}")
    return text.rstrip("/")


def _horizons(text: str) -> tuple[int, ...]:
    """Comma-separated model steps of the horizon study, each in 1..25 (the decoded points)."""
    from services.windows import FUTURE_POINTS  # here, not at the top: `hvwatch --help` stays instant

    try:
        values = tuple(int(h) for h in text.split(",") if h.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be whole numbers like 1,5, got {text!r}") from None
    if not values or not all(1 <= h <= FUTURE_POINTS for h in values):
        raise argparse.ArgumentTypeError(
            f"must be model steps in 1..{FUTURE_POINTS}, got {text!r}")
    return values


def _alpha(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text!r}")
    return value


def _add_world(p: argparse.ArgumentParser, *, minutes_default: float | None = 60.0,
               minutes_help: str = "simulated minutes") -> None:
    p.add_argument("--scenario", choices=SCENARIOS, help="built-in scenario (PROTOCOL §1)")
    p.add_argument("--net", help="your own SUMO network (.net.xml); needs --routes")
    p.add_argument("--routes", help="your own SUMO routes (.rou.xml); needs --net")
    p.add_argument("--minutes", type=_positive_float(), default=minutes_default, help=minutes_help)
    p.add_argument("--seed", type=_int_in(0, SUMO_MAX_SEED), default=0,
                   help="random seed (the run is reproducible from it)")


# name -> (module, function, help, argument builder)
_COMMANDS: dict[str, tuple[str, str, str, Callable[[argparse.ArgumentParser], None]]] = {}


def command(name: str, module: str, help_text: str, func: str = "run"):
    def register(build: Callable[[argparse.ArgumentParser], None]):
        _COMMANDS[name] = (module, func, help_text, build)
        return build

    return register


@command("simulate", "loadtest.simulate", "run a SUMO scenario and write its 10 Hz ground truth")
def _simulate(p: argparse.ArgumentParser) -> None:
    _add_world(p)
    p.add_argument("--out", type=_out_dir, required=True,
                   help="output folder (trajectories + meta.json)")
    p.add_argument("--cav-share", type=_positive_float(at_most=1.0),
                   default=0.3, help="share of vehicles that are CAVs")


@command("bench-sim", "loadtest.simulate", "time one simulated hour of a scenario", func="run_bench")
def _bench_sim(p: argparse.ArgumentParser) -> None:
    _add_world(p)
    p.add_argument("--json", type=_out_file, help="write the figures here as JSON")


@command("train", "models.train", "train a learnt predictor on simulated windows")
def _train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", choices=LEARNT_PREDICTORS, required=True)
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--data", required=True, help="an `hvwatch simulate` output folder")
    p.add_argument("--out", type=_out_dir, required=True,
                   help="artifact folder (ONNX graphs and model card)")
    p.add_argument("--epochs", type=_int_in(1), default=None)
    p.add_argument("--seed", type=_int_in(0), default=0)
    p.add_argument("--resume", action="store_true", help="resume from the checkpoint in --ckpt-dir")
    p.add_argument("--ckpt-dir", default=None, help="checkpoint folder (default .cache/train)")
    p.add_argument("--samples-per-epoch", type=_int_in(1), default=None,
                   help="training windows drawn per epoch (default 80000)")
    p.add_argument("--batch-size", type=_int_in(1), default=None)
    p.add_argument("--lr", type=_positive_float(),
                   default=None, help="peak learning rate (default: the model's)")
    p.add_argument("--max-minutes", type=_positive_float(), default=None,
                   help="wall-time budget of the whole command, in minutes (default 60): no epoch starts "
                   "that would not leave time for the final evaluation and export")
    p.add_argument("--threads", type=_int_in(1),
                   default=None, help="torch threads (default: all cores)")
    p.add_argument("--stride", type=_int_in(1),
                   default=None, help="t0 every N 10 Hz samples (default 10)")


@command("export", "models.export", "write a shipped predictor's ONNX graphs again, same weights")
def _export(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--model", choices=LEARNT_PREDICTORS, nargs="+", required=True)
    p.add_argument("--out", default="models/artifacts", help="artifact folder holding the card and graphs")
    p.add_argument("--source", choices=("auto", "checkpoint", "onnx"), default="auto",
                   help="weights from the training checkpoint or from the shipped 25-point graph "
                        "(MEATP); auto: the checkpoint when it reproduces the shipped graphs, "
                        "else the shipped graph")
    p.add_argument("--data", default=None, help="an `hvwatch simulate` folder: parity on its windows too")


@command("eval-predict", "models.eval_predict", "prediction RMSE/ADE/FDE of every predictor")
def _eval_predict(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=SCENARIOS, default="highway")
    p.add_argument("--data", help="an `hvwatch simulate` output folder")
    p.add_argument("--ngsim", help="an NGSIM trajectory file (feet, 10 Hz) instead of --data")
    p.add_argument("--noise", type=int, choices=NOISE_LEVELS, default=0)
    p.add_argument("--json", type=_out_file, help="write the result here")


@command("bench-infer", "models.bench_infer", "predictor inference throughput")
def _bench_infer(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=SCENARIOS, default="highway")
    p.add_argument("--json", type=_out_file, help="write the figures here")
    p.add_argument("--predictor", choices=LEARNT_PREDICTORS, default="meatp")
    p.add_argument("--seconds", type=_positive_float(), default=1.0, help="time per figure")


@command("calibrate", "services.calibrate", "fit f, g and the detector parameters from prediction errors")
def _calibrate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--predictor", choices=PREDICTORS, required=True)
    p.add_argument("--data", help="an `hvwatch simulate` output folder (default: the standard run); "
                   "needs --out")
    p.add_argument("--out", type=_out_file, help="the calibration file to write (default, without --data: "
                   "the shipped <artifacts>/S-P.detector.json, regenerated from the standard run)")


@command("eval-detect", "services.eval_detect", "detection rate, false alarms and ADD (PROTOCOL §4)")
def _eval_detect(p: argparse.ArgumentParser) -> None:
    # None, not the defaults: services.eval_detect refuses them with --all (which covers them all)
    p.add_argument("--scenario", choices=SCENARIOS, default=None, help="default highway; not with --all")
    p.add_argument("--predictor", choices=PREDICTORS, default=None, help="default meatp; not with --all")
    p.add_argument("--detector", choices=DETECTORS, default=None, help="default cusum; not with --all")
    p.add_argument("--noise", type=int, choices=NOISE_LEVELS, default=None, help="default 0; not with --all")
    p.add_argument("--alpha", type=_alpha, default=1e-3)
    p.add_argument("--data", help="an `hvwatch simulate` output folder (default: the standard test run)")
    p.add_argument("--json", type=_out_file, help="write the result here")
    p.add_argument("--all", action="store_true", help="the full grid into reports/")
    p.add_argument("--horizons", type=_horizons, default=None,
                   help="with --all: horizons h (model steps) of the sensitivity study, default 1,5; "
                        "'1' skips it")
    p.add_argument("--update-scenario", choices=SCENARIOS,
                   help="with --all: recompute this scenario only, keeping the other's cells of the report")
    p.add_argument("--update-predictor", choices=PREDICTORS,
                   help="with --update-scenario: recompute only this predictor's cells of the scenario")


@command("diagnose-detect", "services.diagnose_detect",
         "why the detectors false-alarm: causes and a kinematic reference")
def _diagnose_detect(p: argparse.ArgumentParser) -> None:
    # None, not highway: services.diagnose_detect refuses it with --all (which studies both)
    p.add_argument("--scenario", choices=SCENARIOS, default=None, help="default highway; not with --all")
    p.add_argument("--predictor", choices=PREDICTORS, default="meatp")
    p.add_argument("--detector", choices=DETECTORS, default="cusum")
    p.add_argument("--alpha", type=_alpha, default=1e-3)
    p.add_argument("--data", help="an `hvwatch simulate` output folder (default: the standard run)")
    p.add_argument("--json", type=_out_file, help="write the result here")
    p.add_argument("--all", action="store_true", help="both scenarios into reports/detection-diagnosis.*")


@command("bench-detect", "services.bench_detect", "detector target-updates per second", func="run_bench")
def _bench_detect(p: argparse.ArgumentParser) -> None:
    p.add_argument("--targets", type=_int_in(1, 10_000_000), default=100_000)
    p.add_argument("--steps", type=_int_in(1), default=50)
    p.add_argument("--json", type=_out_file, help="write the figures here")


@command("api", "services.run", "serve the HTTP/WebSocket API (uvicorn)", func="run_api")
def _api(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: %(default)s; "
                   "0.0.0.0 for every interface)")
    p.add_argument("--port", type=_int_in(1, 65535), default=8000,
                   help="TCP port (default: %(default)s)")


@command("worker", "services.run", "run one inference worker", func="run_worker")
def _worker(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", default=None, help="consumer name (default: host-pid)")


@command("up", "services.run", "everything on one machine: redis (if no URL), API and workers", func="run_up")
def _up(p: argparse.ArgumentParser) -> None:
    p.epilog = ("Configuration from HVWATCH_* variables (services/settings.py): HVWATCH_CAV_TOKENS and "
                "HVWATCH_SUBSCRIBER_TOKENS (comma-separated; random ones are made and printed when unset; "
                "a CAV token may be bound to its cav_ids: token@cav-id|prefix*), "
                "HVWATCH_REDIS_URL (unset: a private redis-server on a unix socket only this user can "
                "open, nothing on disk).")
    p.add_argument("--host", default="127.0.0.1", help="the API's address (default: %(default)s; "
                   "0.0.0.0 for every interface)")
    p.add_argument("--port", type=_int_in(1, 65535), default=8000,
                   help="the API's TCP port (default: %(default)s)")
    p.add_argument("--workers", type=_int_in(1), default=1,
                   help="inference workers, each one process (default: %(default)s)")


@command("settings", "services.settings", "every HVWATCH_* variable: its value here, default, meaning",
         func="run_show")
def _settings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--markdown", action="store_true", help="a markdown table of the defaults (for docs)")


@command("loadtest", "loadtest.client", "play the CAVs from SUMO against a running service")
def _loadtest(p: argparse.ArgumentParser) -> None:
    # live: 5 minutes unless given (`loadtest.client.LIVE_MINUTES`); a replay: all of it unless given
    _add_world(p, minutes_default=None, minutes_help="simulated minutes (live: 5; with --replay: the "
               "recording's first minutes, all of it when not given)")
    p.add_argument("--url", type=_http_url, default="http://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="CAV bearer token (also subscribes unless --sub-token)")
    p.add_argument("--sub-token", default=None, help="subscriber bearer token")
    p.add_argument("--rate", choices=("realtime", "max"), default="max",
                   help="realtime: dated as sent, at 10 Hz; max (default): as fast as the service takes "
                   "them, simulated time running ahead of the clock, so the service needs "
                   "HVWATCH_MAX_CLOCK_SKEW_S=0 (the load test reads GET /v1/status and refuses to start "
                   "otherwise)")
    p.add_argument("--noise", type=int, choices=NOISE_LEVELS, default=0)
    p.add_argument("--replay", help="replay a recorded `hvwatch simulate` folder instead of running SUMO")
    p.add_argument("--replicas", type=_int_in(1), default=1)
    p.add_argument("--gateway", action="store_true",
                   help="one POST /v1/shares:batch per replica and step instead of one request per CAV")
    p.add_argument("--connections", type=_int_in(1),
                   default=32, help="HTTP connection pool size")
    p.add_argument("--drain-s", type=_positive_float(), default=30.0,
                   help="after the sending, wait at most this long for the service to process the last "
                   "step (a run it has not caught up with by then exits 1: alarms would still come)")
    p.add_argument("--json", type=_out_file, help="write the report here")


@command("bench-e2e", "loadtest.bench_e2e", "largest number of targets one machine sustains at 10 Hz")
def _bench_e2e(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=_out_file, default="reports/bench-e2e.json")
    p.add_argument("--png", type=_out_file, default=None,
                   help="the curve (default: beside the JSON, with .png)")
    p.add_argument("--workers", type=_int_in(1), default=1,
                   help="inference workers `hvwatch up` starts")
    p.add_argument("--targets", type=_int_in(1), nargs="+", default=None,
                   help="target counts of the ramp")
    p.add_argument("--budget-s", type=_positive_float(),
                   default=None, help="stop ramping after this many seconds")
    p.add_argument("--measure-s", type=_positive_float(at_most=55.0), default=None,
                   help="measured seconds per level (default 15; longer narrows the p99's noise)")


@command("bench-service", "services.bench_service", "service figures: ingest, inference, obs-to-alarm")
def _bench_service(p: argparse.ArgumentParser) -> None:
    p.add_argument("--targets", type=_int_in(1),
                   default=2000, help="HVs of the synthetic fleet")
    p.add_argument("--seconds", type=_positive_float(), default=20.0, help="10 Hz run length")
    p.add_argument("--predictor", choices=PREDICTORS, default="meatp")
    p.add_argument("--ingest-requests", type=_int_in(1),
                   default=200, help="batch requests of the ingest figure")
    p.add_argument("--connections", type=_int_in(1), default=8)
    p.add_argument("--json", type=_out_file, default="reports/bench-service.json")


class _Parser(argparse.ArgumentParser):
    """The top-level parser. Its sub-commands hand the arguments they do not know back up to it, so
    argparse reported them as `hvwatch: error: unrecognized arguments` with the top-level usage: the
    sub-command's parser reports them instead, its name and usage saying which command they were for."""

    commands: dict[str, argparse.ArgumentParser]

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]  # argparse's overloads
        parsed, extra = self.parse_known_args(args, namespace)
        if extra:
            where = self.commands.get(getattr(parsed, "command", None) or "", self)
            where.error(f"unrecognized arguments: {' '.join(extra)}")
        return parsed


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="hvwatch",
        description="Spot human drivers who turn dangerous from what connected autonomous vehicles share.",
    )
    parser.commands = {}
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_module, _func, help_text, build) in _COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        build(p)
        parser.commands[name] = p
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    module_name, func_name, _help, _build = _COMMANDS[args.command]
    func = getattr(importlib.import_module(module_name), func_name)
    # SIGTERM (a timeout, `kill`, a container stop) unwinds like an exception, so the commands'
    # clean-ups run (a half-written output folder is removed); `up` and `worker` set their own
    previous = _exit_on_sigterm()
    try:
        result = func(args)
    except CliError as exc:
        print(f"hvwatch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:
        message = _input_error(exc, args)
        if message is None:
            raise
        print(f"hvwatch {args.command}: error: {message}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(result or 0)


def _input_error(exc: ValueError, args: argparse.Namespace) -> str | None:
    """The one-line message of a bad input found below the CLI, or None for any other ValueError (a
    bug: its traceback is wanted): a bad HVWATCH_* variable, a damaged predictor graph or detector
    calibration (their messages name the file), a damaged run folder, a run too short for any window
    (the last two prefixed with the flag that named the folder)."""
    from services.settings import SettingsError  # imported only here: --help stays instant

    if isinstance(exc, SettingsError):
        return str(exc)

    # only the modules already imported can have raised theirs (no SUMO import on this path)
    def kinds(*where: tuple[str, str]) -> tuple[type, ...]:
        return tuple(getattr(sys.modules[m], name) for m, name in where if m in sys.modules)

    if isinstance(exc, kinds(("models.runtime", "ModelFileError"),
                             ("services.calibrate", "DetectorFileError"))):
        return str(exc)
    if not isinstance(exc, kinds(("loadtest.simulate", "RunFormatError"),
                                 ("models.dataset", "NoWindowsError"))):
        return None
    flag = next((f"--{name}" for name in ("data", "replay") if getattr(args, name, None)), None)
    return f"{flag}: {exc}" if flag else str(exc)


def _exit_on_sigterm():
    """Install SystemExit(143) on SIGTERM where nothing else handles it; the previous handler."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        return None

    def on_term(_signum: int, _frame: object) -> None:
        raise SystemExit(143)

    signal.signal(signal.SIGTERM, on_term)
    return previous


if __name__ == "__main__":
    # `python -m services.cli`: run the importable module's main, so CliError raised by the
    # sub-command modules (which import services.cli) is the class caught there
    from services.cli import main as _main

    sys.exit(_main())
