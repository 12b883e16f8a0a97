"""Change detectors on prediction-error streams: CuSum, MCuSum and GLRT (paper §4.3, PROTOCOL §4).

Pure numpy, no I/O. Each detector is a vectorised state machine over K targets:

    det = build_detector("cusum", params, alpha)      # params: one noise level's detector-JSON section
    state = det.init(k)                               # dict of numpy arrays over k targets
    state, alarms = det.update(state, errors_m, valid)

`update` never mutates its input state (so a retried step is idempotent); targets with
`valid == False` (no error this step) keep their state untouched. After an alarm a target's
statistic resets to 0 and monitoring continues. Every state carries `stat`: the statistic W_n
computed at that target's last valid step, *before* a reset (so a plot shows the crossing value),
and `n_updates`: how many valid errors it has seen.

Statistics (e = prediction error in metres; f = N(mu0, sigma0), g = N(mu1, sigma1)):

* CuSum (Page 1954): W_n = max(W_{n-1} + log L(e_n), 0) with the paper's Gaussian log-likelihood
  ratio log L(e) = (e-mu0)^2/(2 sigma0^2) - (e-mu1)^2/(2 sigma1^2) + log(sigma0/sigma1); alarm when
  W_n >= b, b = |log alpha|.
* MCuSum (Tartakovsky 2008): M CuSums in parallel, one per candidate (mu_j, sigma_j); alarm when
  max_j W_n(theta_j) >= b, b = log(M/alpha); all M reset together after an alarm.
* GLRT (paper §4.3.3, Lorden 1971), window-limited (Lai 1998):
      W_n = max(0, max_{n-m < k <= n} S_k^n),
      S_k^n = sum_{i=k}^n [ nu_k (e_i-mu0)/sigma0^2 - nu_k^2/(2 sigma0^2) + log(sigma0/(sigma0+delta_m)) ],
      nu_k  = ( sum_{i=k}^n |e_i-mu0| / (n-k+1) - nu_m )^+ + nu_m.
  This is the paper's statistic as written. Interpretations, documented here:
  - The paper maximises over 1 <= k <= n (O(n) per step, unbounded memory). We maximise over the
    last `window` samples since the last alarm only (Lai's window-limited GLRT), so each step
    costs O(m) and the state is a fixed-size buffer. Default m = 50 samples (5 s at 10 Hz): Lai
    shows window-limiting keeps first-order optimality when m is large compared with the expected
    delay |log alpha| / KL(g, f). At alpha = 1e-3 (b = 6.9) the paper's GLRT ADD is 21-25 samples,
    which 50 covers twice. Our noise-0 calibrations give KL(g, f) from 0.02 (urban cv) to 5; at
    noise >= 1 it is below 0.05 in every shipped calibration (f and g nearly coincide, see
    `reports/detection.md`), an expected delay of hundreds of samples that no window of seconds
    reaches: Lai's condition does not hold there. Measured on those calibrations (synthetic g), m =
    50 and m = 400 detect the same (the statistic lives on short bursts, not slow accumulation), so
    50 stays, at 50 multiply-adds per target-step.
  - The per-sample term uses (e_i - mu0), the estimate nu_k uses |e_i - mu0|, exactly as the paper
    writes. nu_k is then the exact constrained maximiser (nu >= nu_m) of the sum whenever the
    suffix has e_i >= mu0; otherwise it over-estimates the mean shift and S_k^n is a lower bound of
    the exact sup (a more conservative statistic). delta_hat = delta_m is the exact sup over
    delta >= delta_m since log(sigma0/(sigma0+delta)) decreases in delta.
  - W_n is floored at 0 (the empty suffix, "no change", is a candidate), like CuSum.

State bytes (`state_to_bytes` / `state_from_bytes`): a 16-byte little-endian header
(magic b"HVDT", format version, detector kind, K, width: M for MCuSum, m for GLRT, 1 for CuSum)
followed by the raw float64/int32 arrays in a fixed order. Compact (CuSum: 20 bytes per target)
and checked on load (magic, version, kind, width, length).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import Any

import numpy as np

from services.cli import DETECTORS as KINDS  # the detector kinds, as `--detector` offers them

State = dict[str, np.ndarray]

GLRT_DEFAULT_WINDOW = 50
STATE_MAGIC = b"HVDT"
STATE_VERSION = 1
_HEADER = struct.Struct("<4sBBxxII")  # magic, version, kind code, pad, k, width
_KIND_CODE = {"cusum": 1, "mcusum": 2, "glrt": 3}


def cusum_threshold(alpha: float) -> float:
    """b = |log alpha| (paper Algorithm 1, Proposition 1)."""
    _check_alpha(alpha)
    return abs(math.log(alpha))


def mcusum_threshold(alpha: float, n_candidates: int) -> float:
    """b = log(M / alpha) (paper Algorithm 1, Proposition 2)."""
    _check_alpha(alpha)
    return math.log(n_candidates / alpha)


def _check_alpha(alpha: float) -> None:
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")


# Below 1 um a standard deviation is no calibration (the fits floor theirs at 1 mm) and, with errors
# clipped at MAX_ERROR_M, keeps every square of the likelihood ratios finite.
SIGMA_MIN_M = 1e-6
# Errors are clipped to +-1000 km before the arithmetic: any error that large is the same overwhelming
# evidence, and a square of 1e160 m would overflow to inf - inf = NaN and freeze a CuSum for good.
MAX_ERROR_M = 1e6


def _check_sigma(name: str, sigma: float) -> float:
    sigma = float(sigma)
    if not (math.isfinite(sigma) and sigma >= SIGMA_MIN_M):
        raise ValueError(f"{name} must be a finite number >= {SIGMA_MIN_M:g}, got {sigma!r}")
    return sigma


def _check_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def gaussian_llr(e: np.ndarray, mu0: float, sigma0: float, mu1: float, sigma1: float) -> np.ndarray:
    """The paper's log g(e)/f(e) for Gaussian f = N(mu0, sigma0), g = N(mu1, sigma1)."""
    quad0 = ((e - mu0) ** 2) * (0.5 / (sigma0 * sigma0))
    quad1 = ((e - mu1) ** 2) * (0.5 / (sigma1 * sigma1))
    return quad0 - quad1 + math.log(sigma0 / sigma1)


def _prepare(errors: np.ndarray, valid: np.ndarray | None, k: int) -> tuple[np.ndarray, np.ndarray]:
    errors = np.asarray(errors, dtype=np.float64)
    if errors.shape != (k,):
        raise ValueError(f"errors must have shape ({k},), got {errors.shape}")
    if valid is None:
        valid = np.isfinite(errors)
    else:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (k,):
            raise ValueError(f"valid must have shape ({k},), got {valid.shape}")
        valid = valid & np.isfinite(errors)
    # Invalid entries may hold NaN: replace them so no warning or NaN leaks into arithmetic.
    errors = np.clip(np.where(valid, errors, 0.0), -MAX_ERROR_M, MAX_ERROR_M)
    return errors, valid


def _n_targets(state: State) -> int:
    return int(state["stat"].shape[0])


_NOT_IDENTITY = ("threshold", "chunk_rows")  # fields that do not change what W_n means


@dataclass(frozen=True)
class Detector:
    """Common interface. Subclasses implement `init` and `_update`."""

    kind: str = field(init=False, default="")
    threshold: float = 0.0

    def init(self, k: int) -> State:
        raise NotImplementedError

    def _update(self, state: State, errors: np.ndarray, valid: np.ndarray) -> tuple[State, np.ndarray]:
        raise NotImplementedError

    def update(self, state: State, errors: np.ndarray,
               valid: np.ndarray | None = None) -> tuple[State, np.ndarray]:
        """One step for every target: returns (new state, alarms bool [K]). `state` is not modified."""
        errors, valid = _prepare(errors, valid, _n_targets(state))
        return self._update(state, errors, valid)

    def statistic(self, state: State) -> np.ndarray:
        """W_n of each target at its last valid step (before any reset)."""
        return state["stat"]

    def run(self, errors: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Offline helper: errors [K, T] -> (statistic [K, T], alarms [K, T]) from a fresh state."""
        errors = np.asarray(errors, dtype=np.float64)
        if errors.ndim != 2:
            raise ValueError(f"errors must be [K, T], got shape {errors.shape}")
        k, t = errors.shape
        if valid is None:
            valid = np.isfinite(errors)
        state = self.init(k)
        stats = np.zeros((k, t))
        alarms = np.zeros((k, t), dtype=bool)
        for n in range(t):
            state, alarms[:, n] = self.update(state, errors[:, n], valid[:, n])
            stats[:, n] = state["stat"]
        return stats, alarms

    def width(self) -> int:
        return 1

    def identity(self) -> str:
        """A digest of what the statistic means: the kind and the distributions, not the threshold (a
        new alpha keeps every W_n valid) nor the speed knobs. A stored state whose identity differs was
        summed under other f and g: it must restart, not resume (`services.regions.RegionState`)."""
        return _identity(self)

    def state_to_bytes(self, state: State) -> bytes:
        return state_to_bytes(self.kind, state)

    def state_from_bytes(self, blob: bytes) -> State:
        kind, state = state_from_bytes(blob)
        if kind != self.kind:
            raise ValueError(f"state bytes are for a {kind} detector, not {self.kind}")
        if _width_of(kind, state) != self.width():
            raise ValueError(f"state width {_width_of(kind, state)} is not this detector's {self.width()}")
        return state


@dataclass(frozen=True)
class CuSum(Detector):
    mu0: float = 0.0
    sigma0: float = 1.0
    mu1: float = 1.0
    sigma1: float = 1.0
    kind: str = field(init=False, default="cusum")

    def init(self, k: int) -> State:
        return {"w": np.zeros(k), "stat": np.zeros(k), "n_updates": np.zeros(k, dtype=np.int32)}

    def _update(self, state: State, errors: np.ndarray, valid: np.ndarray) -> tuple[State, np.ndarray]:
        llr = gaussian_llr(errors, self.mu0, self.sigma0, self.mu1, self.sigma1)
        w_next = np.maximum(state["w"] + llr, 0.0)
        stat = np.where(valid, w_next, state["stat"])
        alarms = valid & (w_next >= self.threshold)
        w = np.where(valid & ~alarms, w_next, np.where(alarms, 0.0, state["w"]))
        return {"w": w, "stat": stat, "n_updates": state["n_updates"] + valid}, alarms


@dataclass(frozen=True)
class MCuSum(Detector):
    mu0: float = 0.0
    sigma0: float = 1.0
    mu1s: tuple[float, ...] = ()
    sigma1s: tuple[float, ...] = ()
    kind: str = field(init=False, default="mcusum")

    def width(self) -> int:
        return len(self.mu1s)

    def init(self, k: int) -> State:
        m = self.width()
        return {"w": np.zeros((k, m)), "stat": np.zeros(k), "n_updates": np.zeros(k, dtype=np.int32)}

    def _update(self, state: State, errors: np.ndarray, valid: np.ndarray) -> tuple[State, np.ndarray]:
        mu1 = np.asarray(self.mu1s)
        sigma1 = np.asarray(self.sigma1s)
        e = errors[:, None]
        llr = ((e - self.mu0) ** 2) * (0.5 / (self.sigma0 * self.sigma0)) - ((e - mu1) ** 2) * (
            0.5 / (sigma1 * sigma1)
        ) + np.log(self.sigma0 / sigma1)
        w_next = np.maximum(state["w"] + llr, 0.0)
        top = w_next.max(axis=1)
        stat = np.where(valid, top, state["stat"])
        alarms = valid & (top >= self.threshold)
        keep = (valid & ~alarms)[:, None]
        w = np.where(keep, w_next, np.where(alarms[:, None], 0.0, state["w"]))
        return {"w": w, "stat": stat, "n_updates": state["n_updates"] + valid}, alarms


@dataclass(frozen=True)
class GLRT(Detector):
    mu0: float = 0.0
    sigma0: float = 1.0
    nu_m: float = 0.1
    delta_m: float = 0.1
    window: int = GLRT_DEFAULT_WINDOW
    kind: str = field(init=False, default="glrt")
    chunk_rows: int = 4096  # rows per block so the [rows, m] temporaries stay in cache

    def width(self) -> int:
        return self.window

    def init(self, k: int) -> State:
        # `x`: the last m values of (e - mu0) since the last alarm, newest first (column 0);
        # columns at or beyond `count` are 0.
        return {
            "x": np.zeros((k, self.window)),
            "count": np.zeros(k, dtype=np.int32),
            "stat": np.zeros(k),
            "n_updates": np.zeros(k, dtype=np.int32),
        }

    def _step_block(self, x_old: np.ndarray, count_old: np.ndarray, x0: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Push x0 (= e - mu0) into rows of the newest-first buffer and evaluate W_n.

        Works lag by lag on a time-major copy of the block, so every numpy call runs over a
        contiguous row of R targets (column-wise cumsum over [R, m] is several times slower).
        Returns the new buffer block [R, m] (not yet reset), the new counts and W_n.
        """
        m = self.window
        r = x_old.shape[0]
        xt = np.empty((m, r))
        xt[0] = x0
        xt[1:] = x_old[:, : m - 1].T
        count = np.minimum(count_old + 1, m).astype(np.int32)
        inv_var = 1.0 / (self.sigma0 * self.sigma0)
        drift = math.log(self.sigma0 / (self.sigma0 + self.delta_m))
        sum_x = np.zeros(r)
        sum_abs = np.zeros(r)
        best = np.zeros(r)  # the empty suffix: W_n >= 0
        nu = np.empty(r)
        s = np.empty(r)
        tmp = np.empty(r)
        for j in range(int(count.max(initial=0))):
            length = j + 1
            row = xt[j]
            np.add(sum_x, row, out=sum_x)
            np.abs(row, out=tmp)
            np.add(sum_abs, tmp, out=sum_abs)
            # nu_k = (mean|x| - nu_m)^+ + nu_m, written as max(mean|x|, nu_m)
            np.multiply(sum_abs, 1.0 / length, out=nu)
            np.maximum(nu, self.nu_m, out=nu)
            # S = nu * (sum_x - L nu / 2) / sigma0^2 + L * log(sigma0 / (sigma0 + delta_m))
            np.multiply(nu, -0.5 * length, out=tmp)
            np.add(tmp, sum_x, out=tmp)
            np.multiply(tmp, nu, out=s)
            np.multiply(s, inv_var, out=s)
            np.add(s, length * drift, out=s)
            np.maximum(best, s, out=best, where=count >= length)  # only suffixes since the last reset
        return xt.T, count, best

    def _update(self, state: State, errors: np.ndarray, valid: np.ndarray) -> tuple[State, np.ndarray]:
        x_new = state["x"].copy()
        count = state["count"].copy()
        stat = state["stat"].copy()
        alarms = np.zeros(errors.shape[0], dtype=bool)
        rows = np.arange(errors.shape[0]) if valid.all() else np.flatnonzero(valid)
        for lo in range(0, rows.shape[0], self.chunk_rows):
            idx = rows[lo : lo + self.chunk_rows]
            contiguous = idx.shape[0] > 0 and idx[-1] - idx[0] + 1 == idx.shape[0]
            sel = slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx
            block, cnt, w = self._step_block(state["x"][sel], state["count"][sel], errors[sel] - self.mu0)
            fired = w >= self.threshold
            block[fired] = 0.0  # reset: forget every sample up to and including the alarm
            cnt[fired] = 0
            x_new[sel] = block
            count[sel] = cnt
            stat[sel] = w
            alarms[sel] = fired
        return {"x": x_new, "count": count, "stat": stat, "n_updates": state["n_updates"] + valid}, alarms


def build_detector(kind: str, params: dict[str, Any], alpha: float) -> Detector:
    """A detector from one noise level's section of `<scenario>-<predictor>.detector.json`.

    `params` holds `cusum` {mu0, sigma0, mu1, sigma1}, `mcusum` {mu0, sigma0, candidates:
    [[mu, sigma], ...]} and `glrt` {mu0, sigma0, nu_m, delta_m, window}. A dict with just the one
    kind's fields (no nesting) is accepted too.
    """
    if kind not in KINDS:
        raise ValueError(f"detector kind must be one of {KINDS}, got {kind!r}")
    p = params.get(kind, params)
    try:
        if kind == "cusum":
            return CuSum(
                mu0=_check_finite("mu0", p["mu0"]), sigma0=_check_sigma("sigma0", p["sigma0"]),
                mu1=_check_finite("mu1", p["mu1"]), sigma1=_check_sigma("sigma1", p["sigma1"]),
                threshold=cusum_threshold(alpha),
            )
        if kind == "mcusum":
            candidates = p["candidates"]
            if len(candidates) < 1:
                raise ValueError("mcusum candidates must not be empty")
            return MCuSum(
                mu0=_check_finite("mu0", p["mu0"]), sigma0=_check_sigma("sigma0", p["sigma0"]),
                mu1s=tuple(_check_finite("candidates mu", c[0]) for c in candidates),
                sigma1s=tuple(_check_sigma("candidates sigma", c[1]) for c in candidates),
                threshold=mcusum_threshold(alpha, len(candidates)),
            )
        window = int(p.get("window", GLRT_DEFAULT_WINDOW))
        if window < 1:
            raise ValueError(f"glrt window must be >= 1, got {window}")
        nu_m = _check_finite("nu_m", p["nu_m"])
        delta_m = _check_finite("delta_m", p["delta_m"])
        if nu_m <= 0 or delta_m < 0:
            raise ValueError(f"glrt needs nu_m > 0 and delta_m >= 0, got {nu_m}, {delta_m}")
        return GLRT(
            mu0=_check_finite("mu0", p["mu0"]), sigma0=_check_sigma("sigma0", p["sigma0"]),
            nu_m=nu_m, delta_m=delta_m, window=window, threshold=cusum_threshold(alpha),
        )
    except KeyError as exc:
        raise ValueError(f"{kind} parameters lack field {exc.args[0]!r}") from None


# ---------------------------------------------------------------------------------------------
# State (de)serialisation
# ---------------------------------------------------------------------------------------------

_FIELDS: dict[str, tuple[tuple[str, str], ...]] = {
    # (name, dtype) in wire order; 2-D fields are [K, width]
    "cusum": (("w", "<f8"), ("stat", "<f8"), ("n_updates", "<i4")),
    "mcusum": (("w", "<f8"), ("stat", "<f8"), ("n_updates", "<i4")),
    "glrt": (("x", "<f8"), ("count", "<i4"), ("stat", "<f8"), ("n_updates", "<i4")),
}
_TWO_D = {"mcusum": "w", "glrt": "x"}


def _width_of(kind: str, state: State) -> int:
    name = _TWO_D.get(kind)
    return 1 if name is None else int(state[name].shape[1])


@lru_cache(maxsize=64)
def _identity(detector: Detector) -> str:
    """`Detector.identity`, once per detector (frozen, hashable): every region commit and load asks."""
    params = {f.name: getattr(detector, f.name) for f in fields(detector) if f.name not in _NOT_IDENTITY}
    # default=float: a numpy scalar given directly (np.float32, np.int64) digests as its value
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=float).encode()).hexdigest()[:16]


def state_to_bytes(kind: str, state: State) -> bytes:
    """Versioned, compact bytes of a detector state (see the module docstring)."""
    if kind not in _FIELDS:
        raise ValueError(f"unknown detector kind {kind!r}")
    names = {name for name, _dtype in _FIELDS[kind]}
    if set(state) != names:
        raise ValueError(f"a {kind} state has the fields {sorted(names)}, got {sorted(state)}")
    k = _n_targets(state)
    width = _width_of(kind, state)
    for name, _dtype in _FIELDS[kind]:
        want = (k, width) if _TWO_D.get(kind) == name else (k,)
        if np.shape(state[name]) != want:
            raise ValueError(f"{kind} state field {name!r} has shape {np.shape(state[name])}, want {want}")
    parts = [_HEADER.pack(STATE_MAGIC, STATE_VERSION, _KIND_CODE[kind], k, width)]
    for name, dtype in _FIELDS[kind]:
        parts.append(np.ascontiguousarray(state[name], dtype=dtype).tobytes())
    return b"".join(parts)


def state_from_bytes(blob: bytes) -> tuple[str, State]:
    """Inverse of `state_to_bytes`: returns (kind, state). Raises ValueError on foreign bytes."""
    blob = bytes(blob)
    if len(blob) < _HEADER.size:
        raise ValueError("detector state bytes are too short for the header")
    magic, version, code, k, width = _HEADER.unpack_from(blob)
    if magic != STATE_MAGIC:
        raise ValueError("detector state bytes have the wrong magic")
    if version != STATE_VERSION:
        raise ValueError(f"detector state format version {version} is not supported (want {STATE_VERSION})")
    kinds = {v: key for key, v in _KIND_CODE.items()}
    if code not in kinds:
        raise ValueError(f"detector state has unknown kind code {code}")
    kind = kinds[code]
    if kind == "cusum" and width != 1:
        raise ValueError(f"a cusum state has width 1, got {width}")
    if k * width > len(blob):  # Python ints: a forged header cannot overflow the size check
        raise ValueError(f"detector state header claims {k} x {width} entries, more than its bytes")
    offset = _HEADER.size
    state: State = {}
    for name, dtype in _FIELDS[kind]:
        shape = (k, width) if _TWO_D.get(kind) == name else (k,)
        n_bytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if offset + n_bytes > len(blob):
            raise ValueError(f"detector state bytes end inside field {name!r}")
        arr = np.frombuffer(blob, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)
        state[name] = arr.astype(np.float64 if dtype == "<f8" else np.int32)  # native, writable copy
        offset += n_bytes
    if offset != len(blob):
        raise ValueError(f"detector state bytes have {len(blob) - offset} trailing bytes")
    if kind == "glrt" and not ((state["count"] >= 0) & (state["count"] <= width)).all():
        raise ValueError(f"a glrt state's sample counts must lie in 0..{width}")
    return kind, state


def state_take(state: State, index: np.ndarray | list[int]) -> State:
    """The sub-state of the targets at `index` (for splitting a batch into per-target Redis values)."""
    idx = np.asarray(index, dtype=np.int64)
    return {name: arr[idx].copy() for name, arr in state.items()}


def state_concat(states: list[State]) -> State:
    """Stack per-target (or per-batch) states of one detector into one batch state."""
    if not states:
        raise ValueError("state_concat needs at least one state")
    return {name: np.concatenate([s[name] for s in states], axis=0) for name in states[0]}
