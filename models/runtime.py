"""Predictors at run time: constant velocity (numpy) or the shipped ONNX graphs through onnxruntime.

No torch here: the service runs without it (tested).

`load_predictor(scenario, name, horizon_points)` -> an object with
`predict(target_hist, nbr_hist, nbr_mask) -> pred float32 [B, horizon_points, 5]`.
For a learnt predictor the graph is `<scenario>-<name>.h1.onnx` when horizon_points == 1 (the
detector's decode length), else `<scenario>-<name>.onnx` (25 points; fewer are its first points,
the decoding being autoregressive). Artifacts are read from the `models_dir` argument, else from
the settings' `artifacts_dir` (`HVWATCH_ARTIFACTS_DIR`, by default `models/artifacts/`): one
variable for the service and the offline commands.

Large batches are run in chunks of `chunk_targets`: the intermediate tensors of a chunk stay in
the CPU caches, which is faster than one pass over a huge batch (bench-infer). `threads` = T opens
T single-threaded sessions and runs the chunks on them in parallel (onnxruntime releases the GIL):
this graph is hundreds of tiny operators, which onnxruntime's intra-op threads split badly (two of
them gave 1.1x one on 2 cores, two sessions 1.9x; bench-infer). Each chunk is computed by one
single-threaded session either way, so the numbers do not depend on T. MEATP's graphs encode the
present neighbours only (a NonZero of the mask inside the graph; `models.export`), so the work
follows the neighbours present whatever slots they hold.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from services.cli import LEARNT_PREDICTORS
from services.settings import artifacts_dir
from services.windows import FUTURE_POINTS, HIST_POINTS, N_MAX

DEFAULT_CHUNK_TARGETS = 128
# onnxruntime's basic graph optimisations (constant folding, redundant nodes). Its extended fusions
# round differently enough that a 25-step autoregressive decoding can drift 2e-4 m from torch on
# some inputs (float32 itself is no better there), past the 1e-4 parity bound, and they gain ~3 % here.
GRAPH_OPTIMIZATION = "ORT_ENABLE_BASIC"


def models_dir(override: Path | str | None = None) -> Path:
    if override is not None:
        return Path(override)
    return artifacts_dir()


class ModelFileError(ValueError):
    """A predictor graph onnxruntime cannot load (truncated, empty, not ONNX); the message names the file."""


def inference_session(path: Path | str, options):
    """An onnxruntime CPU session of `path`, or ModelFileError naming it: onnxruntime's own errors
    (InvalidProtobuf, Fail, ...) share no base class below Exception, and came out as tracebacks."""
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ModelFileError(f"{path}: not a loadable ONNX graph ({type(exc).__name__}: {exc})") from None


def sha256_file(path: Path | str) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_sha256(path: Path, expected: str) -> None:
    if sha256_file(path) != expected:
        raise ModelFileError(f"{path}: sha256 differs from its model card's (the graph was replaced or "
                             "damaged; export it again: `hvwatch export`, or restore the file)")


def check_inputs(target_hist: np.ndarray, nbr_hist: np.ndarray, nbr_mask: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float32 C-contiguous arrays of the contract shapes, or ValueError naming the bad field."""
    t = np.ascontiguousarray(target_hist, dtype=np.float32)
    n = np.ascontiguousarray(nbr_hist, dtype=np.float32)
    m = np.ascontiguousarray(nbr_mask, dtype=np.float32)
    if t.ndim != 3 or t.shape[1:] != (HIST_POINTS, 2):
        raise ValueError(f"target_hist must have shape [B, {HIST_POINTS}, 2], got {t.shape}")
    b = t.shape[0]
    if n.shape != (b, N_MAX, HIST_POINTS, 2):
        raise ValueError(f"nbr_hist must have shape [{b}, {N_MAX}, {HIST_POINTS}, 2], got {n.shape}")
    if m.shape != (b, N_MAX):
        raise ValueError(f"nbr_mask must have shape [{b}, {N_MAX}], got {m.shape}")
    return t, n, m


class OnnxPredictor:
    """One shipped graph in an onnxruntime session (CPU)."""

    def __init__(self, path: Path, horizon_points: int, threads: int | None = None,
                 chunk_targets: int = DEFAULT_CHUNK_TARGETS):
        import onnxruntime as ort

        if not path.is_file():
            raise FileNotFoundError(f"no predictor graph {path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, GRAPH_OPTIMIZATION)
        n_sessions = max(1, threads or os.cpu_count() or 1)
        self.sessions = [inference_session(path, options) for _ in range(n_sessions)]
        self._pool = ThreadPoolExecutor(n_sessions, thread_name_prefix="onnx") if n_sessions > 1 else None
        self.path, self.horizon_points, self.chunk_targets = path, horizon_points, max(1, chunk_targets)
        self.sha256: str | None = None  # the graph's, once `load_predictor` checked it against its card

    def predict(self, target_hist: np.ndarray, nbr_hist: np.ndarray, nbr_mask: np.ndarray) -> np.ndarray:
        t, n, m = check_inputs(target_hist, nbr_hist, nbr_mask)
        out = np.empty((t.shape[0], self.horizon_points, 5), dtype=np.float32)
        chunks = [slice(lo, lo + self.chunk_targets) for lo in range(0, t.shape[0], self.chunk_targets)]

        def run_chunk(i: int) -> None:
            rows = chunks[i]
            session = self.sessions[i % len(self.sessions)]
            feed = {"target_hist": t[rows], "nbr_hist": n[rows], "nbr_mask": m[rows]}
            (pred,) = session.run(["pred"], feed)
            out[rows] = pred[:, : self.horizon_points]

        if self._pool is None or len(chunks) == 1:
            for i in range(len(chunks)):
                run_chunk(i)
        else:
            # chunk i on session i mod T: no session runs two chunks at once
            n_lanes = len(self.sessions)

            def run_lane(lane: int) -> None:
                for i in range(lane, len(chunks), n_lanes):
                    run_chunk(i)

            for done in [self._pool.submit(run_lane, lane) for lane in range(n_lanes)]:
                done.result()
        return out


class CvPredictor:
    """`models.cv.ConstantVelocity` behind the same interface (input checks included)."""

    def __init__(self, horizon_points: int):
        from models.cv import ConstantVelocity

        self.model = ConstantVelocity(horizon_points=horizon_points)
        self.horizon_points = horizon_points

    def predict(self, target_hist: np.ndarray, nbr_hist: np.ndarray, nbr_mask: np.ndarray) -> np.ndarray:
        t, n, m = check_inputs(target_hist, nbr_hist, nbr_mask)
        return self.model.predict(t, n, m)


def load_card(scenario: str, name: str, directory: Path | str | None = None) -> dict:
    path = models_dir(directory) / f"{scenario}-{name}.card.json"
    if not path.is_file():
        raise FileNotFoundError(f"no model card {path}")
    return json.loads(path.read_text())


LANE_WIDTH_TOLERANCE_M = 0.01  # roads this close to the training roads' width are "as wide"


def trained_lane_width_m(scenario: str, name: str, directory: Path | str | None = None) -> float | None:
    """The lane width of a predictor's training data (its model card, `data.lane_width_m`); None
    without a card (the constant-velocity baseline learns nothing) or without the figure. A card
    that is no JSON is a ModelFileError naming the file."""
    path = models_dir(directory) / f"{scenario}-{name}.card.json"
    try:
        card = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except ValueError as exc:  # bad JSON or not UTF-8: one line naming the file, not a traceback
        raise ModelFileError(f"{path}: not readable JSON ({exc})") from None
    data = card.get("data") if isinstance(card, dict) else None
    width = data.get("lane_width_m") if isinstance(data, dict) else None
    return None if width is None else float(width)


def load_predictor(scenario: str, name: str, horizon_points: int = FUTURE_POINTS, *,
                   directory: Path | str | None = None, threads: int | None = None,
                   chunk_targets: int = DEFAULT_CHUNK_TARGETS, verify_sha256: bool = False):
    """The predictor `name` ('cv' or a learnt one) of `scenario`, decoding `horizon_points` points."""
    if not 1 <= horizon_points <= FUTURE_POINTS:
        raise ValueError(f"horizon_points must be in 1..{FUTURE_POINTS}, got {horizon_points}")
    if name == "cv":
        return CvPredictor(horizon_points)
    if name not in LEARNT_PREDICTORS:
        raise ValueError(f"predictor must be one of cv, {', '.join(LEARNT_PREDICTORS)}; got {name!r}")
    base = models_dir(directory)
    path = base / (f"{scenario}-{name}.h1.onnx" if horizon_points == 1 else f"{scenario}-{name}.onnx")
    predictor = OnnxPredictor(path, horizon_points, threads=threads, chunk_targets=chunk_targets)
    if verify_sha256:  # once the graph loads: a missing or damaged one is named first, not its card
        files = load_card(scenario, name, base).get("onnx", {})
        expected = files.get(path.name, {}).get("sha256")
        if expected is None:
            raise ValueError(f"{scenario}-{name}.card.json has no sha256 for {path.name}")
        check_sha256(path, expected)
        predictor.sha256 = expected
    return predictor
