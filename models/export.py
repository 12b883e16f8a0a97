"""ONNX export of the learnt predictors, parity against torch, artifact names and hashes.

Every graph has the contract of `services/windows.py` (ARCHITECTURE.md, Predictors):
inputs `target_hist` [B, 16, 2], `nbr_hist` [B, 8, 16, 2], `nbr_mask` [B, 8] float32, output
`pred` [B, T, 5] float32, with a dynamic batch axis. Two graphs per model: T = 25
(`<scenario>-<name>.onnx`) and T = 1 (`<scenario>-<name>.h1.onnx`, all the detector needs). MEATP's
autoregressive decoding is unrolled; its encoders and every encoder's K, V are computed once
(`MEATP.decode`).

Precision. The first-point graphs compute in float32 (one decoding step: torch and onnxruntime
agree to 5e-7 m). MEATP's 25-point graph computes in float64 inside (inputs cast up, output cast
down): a 5 s extrapolation amplifies rounding, so the float32 network is itself up to 2.5e-3 m
from its float64 form at the 25th point of real windows, and two float32 implementations (torch,
onnxruntime) then agree within the 1e-4 parity bound only by luck (on 2 of 2,048 real highway
windows they did not). In float64 they agree to the final float32 rounding, and the graph is the
trained network to 1e-6 m. Float64 costs the 25-point graph about half the speed of the same
graph in float32 (timed by hand; bench-infer times the shipped graphs only), the first-point graph
nothing. Parity compares a graph with torch computing in the graph's precision.
"""

from __future__ import annotations

import copy
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models.runtime import sha256_file
from services.windows import FUTURE_POINTS, HIST_POINTS, MODEL_STEP_S, N_MAX

INPUT_NAMES = ("target_hist", "nbr_hist", "nbr_mask")
OUTPUT_NAME = "pred"
OPSET = 17
PARITY_BATCHES = (1, 7, 64)
PARITY_TOLERANCE = 1e-4
WEIGHTS_CHECK_POINTS = 5  # the first second of a shipped 25-point graph identifies its weights (`reexport`)


def graph_dtype(model: nn.Module, horizon_points: int) -> torch.dtype:
    """The precision a graph of `model` decoding `horizon_points` computes in (module docstring)."""
    if horizon_points > 1 and getattr(model, "export_float64_multi_point", False):
        return torch.float64
    return torch.float32


class DecodeGraph(nn.Module):
    """forward(target_hist, nbr_hist, nbr_mask) -> pred [B, horizon_points, 5] float32 of any model
    with `decode`, computed in `dtype` (default `graph_dtype`): what is exported, and the torch side
    of parity."""

    def __init__(self, model: nn.Module, horizon_points: int, dtype: torch.dtype | None = None):
        super().__init__()
        self.dtype = graph_dtype(model, horizon_points) if dtype is None else dtype
        # a float64 copy: the caller's model keeps its float32 weights
        self.model = model if self.dtype == torch.float32 else copy.deepcopy(model).to(self.dtype)
        self.horizon_points = horizon_points

    def forward(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor,
                nbr_mask: torch.Tensor) -> torch.Tensor:
        # MEATP (shared neighbour encoders): the packed form, whose work follows the neighbours
        # present (2 of 8 slots on average); any other model: the dense form, fixed shapes
        packed = bool(getattr(self.model, "export_packed", False))
        if self.dtype != torch.float32:
            target_hist, nbr_hist, nbr_mask = (x.to(self.dtype) for x in (target_hist, nbr_hist, nbr_mask))
        pred = self.model.decode(target_hist, nbr_hist, nbr_mask, self.horizon_points, packed=packed)
        return pred if self.dtype == torch.float32 else pred.float()


def artifact_paths(out_dir: Path | str, scenario: str, name: str) -> dict[str, Path]:
    out = Path(out_dir)
    stem = f"{scenario}-{name}"
    return {"onnx": out / f"{stem}.onnx", "h1": out / f"{stem}.h1.onnx", "card": out / f"{stem}.card.json"}


def random_inputs(batch: int, seed: int = 0, hist_len: int = HIST_POINTS,
                  n_nbr: int = N_MAX) -> tuple[np.ndarray, ...]:
    """Plausible random inputs in the target frame (metres), some neighbour slots empty."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 30.0, size=(batch, 1, 1))
    lateral_speed = rng.normal(0.0, 0.3, size=(batch, 1, 1))
    t_s = (np.arange(hist_len) - (hist_len - 1)) * MODEL_STEP_S
    # smooth tracks (a driven vehicle does not zigzag) with centimetre observation noise
    target = np.concatenate([lateral_speed * t_s[None, :, None], speed * t_s[None, :, None]], axis=-1)
    target = target + rng.normal(0.0, 0.02, target.shape) * (t_s[None, :, None] < 0)
    offset = np.stack([rng.uniform(-5, 5, (batch, n_nbr)), rng.uniform(-30, 30, (batch, n_nbr))], -1)
    nbr = offset[:, :, None, :] + target[:, None, :, :] * rng.uniform(0.7, 1.3, (batch, n_nbr, 1, 1))
    mask = (rng.random((batch, n_nbr)) < 0.6).astype(np.float32)
    nbr = np.where(mask[..., None, None] > 0, nbr, 0.0)
    return target.astype(np.float32), nbr.astype(np.float32), mask


def compact_graph(model_proto):
    """The same graph in fewer bytes: Constant nodes become shared initializers (one per distinct
    value), Identity nodes of initializers go, and intermediate values get short names. The unrolled
    25-point decoding has thousands of nodes, and their long traced names were most of the file."""
    import onnx

    graph = model_proto.graph
    keep = {v.name for v in graph.input} | {v.name for v in graph.output}
    initializers = {t.name for t in graph.initializer}
    by_value: dict[tuple, str] = {}
    rename: dict[str, str] = {}
    nodes = []
    for node in graph.node:
        node.input[:] = [rename.get(x, x) for x in node.input]
        if node.op_type == "Constant" and len(node.attribute) == 1 and node.attribute[0].name == "value":
            tensor = onnx.TensorProto()
            tensor.CopyFrom(node.attribute[0].t)
            tensor.name = ""
            key = (tensor.data_type, tuple(tensor.dims), tensor.SerializeToString())
            if key not in by_value:
                tensor.name = by_value[key] = f"c{len(by_value)}"
                graph.initializer.append(tensor)
            rename[node.output[0]] = by_value[key]
            continue
        if node.op_type == "Identity" and node.input[0] in initializers and node.output[0] not in keep:
            rename[node.output[0]] = node.input[0]
            continue
        for i, out in enumerate(node.output):
            if out and out not in keep:
                rename[out] = node.output[i] = f"v{len(rename)}"
        node.name, node.doc_string = "", ""
        nodes.append(node)
    del graph.node[:]
    graph.node.extend(nodes)
    del graph.value_info[:]
    return model_proto


def export_onnx(model: nn.Module, horizon_points: int, path: Path | str) -> Path:
    """Trace `model.decode` for `horizon_points` and write the ONNX graph (dynamic batch)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = DecodeGraph(model, horizon_points).eval()
    sample = tuple(torch.from_numpy(a) for a in random_inputs(7))
    dynamic = {name: {0: "batch"} for name in (*INPUT_NAMES, OUTPUT_NAME)}
    tmp = path.with_suffix(".tmp")
    with warnings.catch_warnings(), torch.no_grad():
        # the tracer warns when a size becomes a constant: that is the intent (only batch is dynamic)
        warnings.simplefilter("ignore")
        torch.onnx.export(graph, sample, str(tmp), dynamo=False, opset_version=OPSET,
                          input_names=list(INPUT_NAMES), output_names=[OUTPUT_NAME], dynamic_axes=dynamic,
                          do_constant_folding=True)
    import onnx

    compact = compact_graph(onnx.load(str(tmp)))
    onnx.checker.check_model(compact)
    onnx.save(compact, str(tmp))
    tmp.replace(path)
    return path


def onnx_session(path: Path | str, threads: int = 1):
    """A session as `models.runtime` opens it (same optimisation level, so parity is the service's)."""
    import onnxruntime as ort

    from models.runtime import GRAPH_OPTIMIZATION, inference_session

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, GRAPH_OPTIMIZATION)
    return inference_session(path, options)


def onnx_compute_dtype(path: Path | str) -> torch.dtype:
    """float64 when the graph's floating-point weights are float64 (a float64 graph), else float32."""
    import onnx

    kinds = {t.data_type for t in onnx.load(str(path)).graph.initializer}
    return torch.float64 if onnx.TensorProto.DOUBLE in kinds else torch.float32


def parity(model: nn.Module, path: Path | str, inputs: tuple[np.ndarray, ...], horizon_points: int,
           batches: tuple[int, ...] = PARITY_BATCHES, points: int | None = None) -> float:
    """Max |onnxruntime - torch| over the first b inputs for every b in `batches` (and the first
    `points` predicted points, default all), torch computing in the precision of the graph at `path`."""
    session = onnx_session(path)
    reference = DecodeGraph(model.eval(), horizon_points, onnx_compute_dtype(path)).eval()
    worst = 0.0
    for b in batches:
        feed = {name: np.ascontiguousarray(a[:b], dtype=np.float32) for name, a in zip(INPUT_NAMES, inputs,
                                                                                        strict=True)}
        (got,) = session.run([OUTPUT_NAME], feed)
        with torch.no_grad():
            want = reference(*(torch.from_numpy(feed[n]) for n in INPUT_NAMES)).numpy()
        worst = max(worst, float(np.abs(got[:, :points] - want[:, :points]).max()))
    return worst


def export_predictor(model: nn.Module, out_dir: Path | str, scenario: str, name: str,
                     real_inputs: tuple[np.ndarray, ...] | None = None) -> dict:
    """Both graphs of one model, checked for parity; returns paths, sha256 and parity figures."""
    paths = artifact_paths(out_dir, scenario, name)
    model = model.eval()
    report: dict = {"files": {}, "parity_max_abs": {}}
    staged = {}
    # both graphs are written beside the artifacts and only moved into place once both pass parity
    for key, horizon in (("onnx", FUTURE_POINTS), ("h1", 1)):
        staged[key] = export_onnx(model, horizon, paths[key].with_name(paths[key].name + ".new"))
        checks = {"random": parity(model, staged[key], random_inputs(max(PARITY_BATCHES), seed=1), horizon)}
        if real_inputs is not None and len(real_inputs[0]) >= max(PARITY_BATCHES):
            checks["real"] = parity(model, staged[key], real_inputs, horizon)
        worst = max(checks.values())
        if worst >= PARITY_TOLERANCE:
            for path in staged.values():
                path.unlink(missing_ok=True)
            raise RuntimeError(f"ONNX parity of {paths[key].name}: max abs diff {worst:.2e} "
                               f">= {PARITY_TOLERANCE}")
        report["files"][paths[key].name] = {"sha256": sha256_file(staged[key]), "horizon_points": horizon,
                                            "bytes": staged[key].stat().st_size}
        report["parity_max_abs"][paths[key].name] = checks
    for key, path in staged.items():
        path.replace(paths[key])
    return report


# ------------------------------------------------------------------------------------------- re-export


def weights_from_onnx(path: Path | str, model: nn.Module) -> dict[str, torch.Tensor]:
    """`model`'s parameters read back from a graph it was exported to (`export_onnx`).

    For re-exporting a shipped predictor when its training checkpoint is not at hand. A parameter
    used as it is stays an initialiser under its own name (`model.<name>`); a Linear's weight may be
    exported under a generated name: transposed, as the second input of the MatMul whose output
    its bias is added to, or as the second input of a Gemm whose third is its bias. An LSTM's
    (CS-LSTM's) weights are the W, R and B inputs of its LSTM node, found by the node's input and
    hidden sizes, with ONNX's gate order (i, o, f, c) put back in torch's (i, f, g, o). Every
    parameter must be found with its shape, or ValueError (as when the exporter merged parameters
    of equal values, say untrained layer norms, into one initialiser)."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    wanted = dict(model.named_parameters())
    found: dict[str, np.ndarray] = {}
    for name, value in init.items():
        if name.startswith("model.") and name[len("model."):] in wanted:
            found[name[len("model."):]] = value
    consumers: dict[str, list] = {}
    for node in graph.node:
        for x in node.input:
            consumers.setdefault(x, []).append(node)
    for node in graph.node:
        if node.op_type == "Gemm" and len(node.input) == 3 and node.input[1] in init \
                and node.input[2].startswith("model.") and node.input[2].endswith(".bias"):
            # a 2-D linear layer whose weight the exporter folded into a new initialiser
            trans_b = next((a.i for a in node.attribute if a.name == "transB"), 0)
            weight = node.input[2][len("model."):-len(".bias")] + ".weight"
            if weight in wanted:
                found.setdefault(weight, init[node.input[1]] if trans_b else init[node.input[1]].T)
            continue
        if node.op_type != "MatMul" or node.input[1] not in init or node.input[1].startswith("model."):
            continue
        for add in consumers.get(node.output[0], []):
            bias = next((x for x in add.input if x.startswith("model.") and x.endswith(".bias")), None)
            if add.op_type == "Add" and bias is not None:
                weight = bias[len("model."):-len(".bias")] + ".weight"
                if weight in wanted:
                    found.setdefault(weight, init[node.input[1]].T)
    found.update(_lstm_weights(graph, init, model))
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise ValueError(f"{Path(path).name}: no weights found for {', '.join(missing[:4])}"
                         f"{' ...' if len(missing) > 4 else ''}")
    state = {}
    for name, param in wanted.items():
        value = torch.from_numpy(np.array(found[name], dtype=np.float32))
        if tuple(value.shape) != tuple(param.shape):
            raise ValueError(f"{Path(path).name}: {name} has shape {tuple(value.shape)}, "
                             f"the model {tuple(param.shape)}")
        state[name] = value
    return state


def _lstm_weights(graph, init: dict[str, np.ndarray], model: nn.Module) -> dict[str, np.ndarray]:
    """The parameters of `model`'s one-layer, one-direction LSTMs from the graph's LSTM nodes, each
    node matched to the one module of its input and hidden size (none matched: nothing found)."""
    lstms = {name: m for name, m in model.named_modules() if isinstance(m, nn.LSTM)
             and m.num_layers == 1 and not m.bidirectional and m.bias}
    found: dict[str, np.ndarray] = {}
    for node in graph.node:
        if node.op_type != "LSTM" or len(node.input) < 4 or not all(x in init for x in node.input[1:4]):
            continue
        w, r, b = (init[x] for x in node.input[1:4])             # [1, 4H, I], [1, 4H, H], [1, 8H]
        hidden = next((a.i for a in node.attribute if a.name == "hidden_size"), r.shape[-1])
        match = [n for n, m in lstms.items() if (m.input_size, m.hidden_size) == (w.shape[-1], hidden)]
        if len(match) != 1:
            continue

        def torch_gates(x: np.ndarray) -> np.ndarray:
            i, o, f, c = np.split(x, 4, axis=0)                     # ONNX's gate blocks
            return np.concatenate([i, f, c, o], axis=0)             # torch's: i, f, g (= c), o

        prefix = match[0]
        found[f"{prefix}.weight_ih_l0"] = torch_gates(w[0])
        found[f"{prefix}.weight_hh_l0"] = torch_gates(r[0])
        found[f"{prefix}.bias_ih_l0"] = torch_gates(b[0, : 4 * hidden])
        found[f"{prefix}.bias_hh_l0"] = torch_gates(b[0, 4 * hidden:])
    return found


def reexport(scenario: str, name: str, directory: Path | str, source: str = "auto",
             ckpt_dir: Path | str | None = None, real_inputs: tuple[np.ndarray, ...] | None = None,
             log=print) -> dict:
    """Write `<scenario>-<name>`'s two graphs again with this code's exporter, same weights, and
    update its card (files, sha256, parity, provenance). The weights come from the training
    checkpoint (`source` 'checkpoint') or from the shipped 25-point graph ('onnx'); 'auto' takes the
    checkpoint when there is one and it reproduces the shipped graphs (not a checkpoint of another or
    of a running training), else the shipped graph. Nothing is replaced unless the weights reproduce
    the shipped graphs and the new graphs reproduce the weights, each within the parity bound."""
    import json

    from loadtest.scenarios import repo_label
    from models.train import DEFAULT_CKPT_DIR, build_model, checkpoint_path, write_card

    paths = artifact_paths(directory, scenario, name)
    if not paths["card"].is_file():
        raise FileNotFoundError(f"no model card {paths['card']}")
    try:
        card = json.loads(paths["card"].read_text())
        config = card["config"]
    except (ValueError, KeyError, TypeError) as exc:  # bad JSON, not UTF-8, no config object
        raise ValueError(f"{paths['card']} is not a model card ({type(exc).__name__}: {exc})") from None
    for key in ("onnx", "h1"):  # damaged shipped graphs: refused here, naming the file, before any work
        if not paths[key].is_file():
            raise FileNotFoundError(f"no shipped graph {paths[key]}")
        onnx_session(paths[key])
    model = build_model(name, config).eval()
    ckpt = checkpoint_path(ckpt_dir or DEFAULT_CKPT_DIR, scenario, name)
    tries = {"auto": ["checkpoint", "onnx"] if ckpt.is_file() else ["onnx"],
             "checkpoint": ["checkpoint"], "onnx": ["onnx"]}.get(source)
    if tries is None:
        raise ValueError(f"source must be auto, checkpoint or onnx, got {source!r}")
    # the weights must reproduce the shipped graphs (the parity bound of an export), and the new
    # graphs are then held to the same bound against them (`export_predictor`). The 25-point graph
    # is compared on its first second: every weight is used by then, while a float32 graph's
    # rounding has not yet grown (it does by 5 s: module docstring)
    inputs = real_inputs if real_inputs is not None else random_inputs(max(PARITY_BATCHES), seed=2)
    for attempt, where in enumerate(tries, start=1):
        if where == "checkpoint":
            try:
                state = torch.load(ckpt, map_location="cpu", weights_only=False)
            except Exception as exc:  # torch raises whatever unpickling a damaged file raises
                raise ValueError(f"checkpoint {ckpt} is not readable ({type(exc).__name__}: {exc}); "
                                 "--source onnx reads the weights from the shipped graph") from None
            model.load_state_dict(state["state"]["best_state"] or state["model"])
            origin = repo_label(ckpt)
        else:
            model.load_state_dict(weights_from_onnx(paths["onnx"], model), strict=False)
            origin = f"{paths['onnx'].name} sha256 {sha256_file(paths['onnx'])}"
        shipped = max(parity(model, paths["onnx"], inputs, FUTURE_POINTS, (len(inputs[0]),),
                             points=WEIGHTS_CHECK_POINTS),
                      parity(model, paths["h1"], inputs, 1, (len(inputs[0]),)))
        log(f"export: {scenario}-{name}: weights from {origin} reproduce the shipped graphs "
            f"to {shipped:.1e} m")
        if shipped < PARITY_TOLERANCE:
            break
        if attempt < len(tries):  # auto: a checkpoint of another training (or one in progress)
            log(f"export: {scenario}-{name}: {origin} is not the shipped graphs' training; "
                "reading the weights from the shipped graph instead")
            continue
        raise ValueError(f"the weights from {origin} differ from the shipped graphs by {shipped:.1e} m "
                         "(not the weights they were exported from; --source onnx reads those)")
    with tempfile.TemporaryDirectory(dir=paths["card"].parent) as tmp:
        report = export_predictor(model, tmp, scenario, name, real_inputs=real_inputs)
        staged = artifact_paths(tmp, scenario, name)
        for key in ("onnx", "h1"):
            staged[key].replace(paths[key])
    card.update(onnx=report["files"], parity_max_abs=report["parity_max_abs"])
    card["exported"] = {"weights_from": origin, "weights_vs_previous_graphs_max_abs_m": shipped,
                        "torch": torch.__version__}
    write_card(paths["card"], card)
    return card


def _check_run_scenario(data: Path, scenario: str) -> None:
    """CliError naming --data when `data` is a run of the other built-in scenario: the parity would be
    measured on windows the predictor was not made for, and the card would record them as its own.
    A user's own network (scenario "custom") is allowed, as calibrate allows it. Checked from
    meta.json alone, before any graph is read."""
    from services.cli import SCENARIOS, CliError

    try:
        meta = json.loads((data / "meta.json").read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or not UTF-8
        raise CliError(f"--data: {data}: meta.json is not readable JSON ({exc})") from None
    run_scenario = meta.get("scenario") if isinstance(meta, dict) else None
    if run_scenario in SCENARIOS and run_scenario != scenario:
        raise CliError(f"--data: {data} is a {run_scenario} run, not --scenario {scenario}")


def run(args) -> int:
    import sys

    from services.cli import CliError

    data = Path(args.data) if args.data else None
    if data is not None:
        if not (data / "meta.json").is_file():
            raise CliError(f"--data: {data} is not an `hvwatch simulate` folder (no meta.json)")
        _check_run_scenario(data, args.scenario)
    for name in args.model:
        card = artifact_paths(args.out, args.scenario, name)["card"]
        if not card.is_file():  # checked before any work, and named as the folder it is
            raise CliError(f"--out: {args.out} holds no model card {card.name} (it must be the folder of "
                           "the shipped card and graphs, default models/artifacts)")
        inputs = None
        if data is not None:
            from models.dataset import sample_inputs

            # the windows this predictor reads: without sharing, the ego CAV's perception alone
            inputs = sample_inputs(data, 256, share=name != "meatp-noshare")
        try:
            reexport(args.scenario, name, args.out, args.source, real_inputs=inputs,
                     log=lambda m: print(m, file=sys.stderr))
        except (FileNotFoundError, ValueError) as exc:
            raise CliError(f"--model {name}: {exc}") from None
    return 0
