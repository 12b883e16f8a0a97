"""Detectors: vectorised state machines against scalar references, state bytes, and run lengths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.detectors import (
    GLRT,
    CuSum,
    MCuSum,
    build_detector,
    cusum_threshold,
    mcusum_threshold,
    state_concat,
    state_from_bytes,
    state_take,
    state_to_bytes,
)

PARAMS = {
    "cusum": {"mu0": 0.4, "sigma0": 0.3, "mu1": 1.1, "sigma1": 0.7},
    "mcusum": {"mu0": 0.4, "sigma0": 0.3, "candidates": [[0.9, 0.6], [1.3, 0.6], [0.9, 0.8], [1.3, 0.8]]},
    "glrt": {"mu0": 0.4, "sigma0": 0.3, "nu_m": 0.35, "delta_m": 0.2, "window": 12},
}


# ---------------------------------------------------------------- scalar references (paper formulas)

def llr_scalar(e: float, mu0: float, s0: float, mu1: float, s1: float) -> float:
    return (e - mu0) ** 2 / (2 * s0**2) - (e - mu1) ** 2 / (2 * s1**2) + math.log(s0 / s1)


def cusum_scalar(errors: list[float | None], p: dict, b: float) -> tuple[list[float], list[bool]]:
    w, stats, alarms, last = 0.0, [], [], 0.0
    for e in errors:
        if e is None:
            stats.append(last)
            alarms.append(False)
            continue
        w = max(w + llr_scalar(e, p["mu0"], p["sigma0"], p["mu1"], p["sigma1"]), 0.0)
        last = w
        fired = w >= b
        if fired:
            w = 0.0
        stats.append(last)
        alarms.append(fired)
    return stats, alarms


def mcusum_scalar(errors: list[float | None], p: dict, b: float) -> tuple[list[float], list[bool]]:
    ws = [0.0] * len(p["candidates"])
    stats, alarms, last = [], [], 0.0
    for e in errors:
        if e is None:
            stats.append(last)
            alarms.append(False)
            continue
        pairs = zip(ws, p["candidates"], strict=True)
        ws = [max(w + llr_scalar(e, p["mu0"], p["sigma0"], mu, s), 0.0) for w, (mu, s) in pairs]
        last = max(ws)
        fired = last >= b
        if fired:
            ws = [0.0] * len(ws)
        stats.append(last)
        alarms.append(fired)
    return stats, alarms


def glrt_brute(errors: list[float | None], p: dict, b: float) -> tuple[list[float], list[bool]]:
    """The window-limited double maximisation of paper §4.3.3, by explicit sums for every k."""
    mu0, s0, nu_m, delta_m, m = p["mu0"], p["sigma0"], p["nu_m"], p["delta_m"], p["window"]
    since_reset: list[float] = []
    stats, alarms, last = [], [], 0.0
    for e in errors:
        if e is None:
            stats.append(last)
            alarms.append(False)
            continue
        since_reset.append(e)
        n = len(since_reset)
        w = 0.0
        for k in range(max(0, n - m), n):
            suffix = since_reset[k:]
            nu = max(sum(abs(x - mu0) for x in suffix) / len(suffix) - nu_m, 0.0) + nu_m
            drift = math.log(s0 / (s0 + delta_m))
            s = sum(nu * (x - mu0) / s0**2 - nu**2 / (2 * s0**2) + drift for x in suffix)
            w = max(w, s)
        last = w
        fired = w >= b
        if fired:
            since_reset = []
        stats.append(last)
        alarms.append(fired)
    return stats, alarms


SCALAR = {"cusum": cusum_scalar, "mcusum": mcusum_scalar, "glrt": glrt_brute}

errors_strategy = st.lists(
    st.lists(st.one_of(st.none(), st.floats(0.0, 4.0, allow_nan=False)), min_size=1, max_size=40),
    min_size=1, max_size=5,
)


def to_arrays(rows: list[list[float | None]]) -> tuple[np.ndarray, np.ndarray]:
    t = max(len(r) for r in rows)
    errors = np.full((len(rows), t), np.nan)
    for i, r in enumerate(rows):
        for j, e in enumerate(r):
            if e is not None:
                errors[i, j] = e
    return errors, np.isfinite(errors)


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
@settings(max_examples=60, deadline=None)
@given(rows=errors_strategy, alpha=st.sampled_from([0.3, 0.05, 1e-3]))
def test_vectorised_equals_scalar_reference(kind: str, rows: list[list[float | None]], alpha: float) -> None:
    det = build_detector(kind, PARAMS, alpha)
    errors, valid = to_arrays(rows)
    stats, alarms = det.run(errors, valid)
    for i, row in enumerate(rows):
        padded = row + [None] * (errors.shape[1] - len(row))
        ref_stats, ref_alarms = SCALAR[kind](padded, PARAMS[kind], det.threshold)
        np.testing.assert_allclose(stats[i], ref_stats, rtol=1e-9, atol=1e-9)
        # alarms must agree except where W_n sits on the threshold within rounding
        near = np.abs(np.asarray(ref_stats) - det.threshold) < 1e-9
        assert np.array_equal(alarms[i][~near], np.asarray(ref_alarms)[~near])


@settings(max_examples=40, deadline=None)
@given(
    xs=st.lists(st.floats(0.0, 3.0, allow_nan=False), min_size=1, max_size=25),
    nu_m=st.floats(0.05, 1.0), delta_m=st.floats(0.0, 0.5), window=st.integers(1, 30),
)
def test_glrt_is_the_exact_double_maximisation_when_errors_exceed_mu0(
    xs: list[float], nu_m: float, delta_m: float, window: int
) -> None:
    """With e_i >= mu0 the paper's nu_k is the exact maximiser: compare with a grid over (k, nu, delta)."""
    mu0, s0 = 0.2, 0.4
    errors = [mu0 + x for x in xs]
    det = GLRT(mu0=mu0, sigma0=s0, nu_m=nu_m, delta_m=delta_m, window=window, threshold=1e9)
    state = det.init(1)
    for e in errors:
        state, _ = det.update(state, np.array([e]))
    n = len(errors)
    best = 0.0
    exact = [max(np.mean(xs[k:]), nu_m) for k in range(n)]
    nu_grid = np.concatenate([nu_m + np.linspace(0.0, 4.0, 801), exact])
    delta_grid = delta_m + np.array([0.0, 0.1, 1.0])
    for k in range(max(0, n - window), n):
        x = np.asarray(xs[k:])
        for delta in delta_grid:
            s = (nu_grid[:, None] * x / s0**2 - nu_grid[:, None] ** 2 / (2 * s0**2)
                 + math.log(s0 / (s0 + delta))).sum(axis=1)
            best = max(best, float(s.max()))
    assert state["stat"][0] == pytest.approx(best, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
@settings(max_examples=40, deadline=None)
@given(rows=errors_strategy)
def test_statistic_never_negative(kind: str, rows: list[list[float | None]]) -> None:
    det = build_detector(kind, PARAMS, 0.01)
    errors, valid = to_arrays(rows)
    stats, _ = det.run(errors, valid)
    assert (stats >= 0).all()


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
@settings(max_examples=40, deadline=None)
@given(rows=errors_strategy, alphas=st.tuples(st.floats(1e-6, 0.5), st.floats(1e-6, 0.5)))
def test_smaller_alpha_never_alarms_earlier(kind: str, rows: list[list[float | None]],
                                            alphas: tuple[float, float]) -> None:
    small, large = sorted(alphas)
    errors, valid = to_arrays(rows)
    first = []
    for alpha in (small, large):
        _, alarms = build_detector(kind, PARAMS, alpha).run(errors, valid)
        first.append(np.where(alarms.any(axis=1), alarms.argmax(axis=1), np.iinfo(np.int64).max))
    assert (first[0] >= first[1]).all()


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
def test_state_round_trips_through_bytes(kind: str) -> None:
    rng = np.random.default_rng(1)
    det = build_detector(kind, PARAMS, 0.01)
    state = det.init(7)
    for _ in range(20):
        state, _ = det.update(state, np.abs(rng.normal(0.8, 0.6, 7)), rng.random(7) < 0.8)
    blob = det.state_to_bytes(state)
    back = det.state_from_bytes(blob)
    assert back.keys() == state.keys()
    for name in state:
        assert back[name].dtype == state[name].dtype
        assert np.array_equal(back[name], state[name])
    # the restored state continues exactly like the original
    e = np.abs(rng.normal(1.0, 0.6, 7))
    s1, a1 = det.update(state, e)
    s2, a2 = det.update(back, e)
    assert np.array_equal(a1, a2) and np.array_equal(s1["stat"], s2["stat"])
    # per-target values (what Redis stores) split and join back
    parts = [state_take(state, [i]) for i in range(7)]
    joined = state_concat([state_from_bytes(state_to_bytes(kind, p))[1] for p in parts])
    for name in state:
        assert np.array_equal(joined[name], state[name])


def test_state_bytes_are_checked() -> None:
    det = build_detector("glrt", PARAMS, 0.01)
    blob = det.state_to_bytes(det.init(3))
    with pytest.raises(ValueError, match="magic"):
        state_from_bytes(b"XXXX" + blob[4:])
    with pytest.raises(ValueError, match="version"):
        state_from_bytes(blob[:4] + bytes([99]) + blob[5:])
    with pytest.raises(ValueError, match="inside field"):
        state_from_bytes(blob[:-1])
    with pytest.raises(ValueError, match="trailing"):
        state_from_bytes(blob + b"\0")
    with pytest.raises(ValueError, match="glrt detector, not cusum"):
        build_detector("cusum", PARAMS, 0.01).state_from_bytes(blob)
    other_window = build_detector("glrt", {**PARAMS["glrt"], "window": 5}, 0.01)
    with pytest.raises(ValueError, match="width"):
        other_window.state_from_bytes(blob)
    assert len(build_detector("cusum", PARAMS, 0.01).state_to_bytes(
        build_detector("cusum", PARAMS, 0.01).init(100))) == 16 + 100 * 20


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
def test_invalid_targets_keep_their_state_and_input_is_not_mutated(kind: str) -> None:
    det = build_detector(kind, PARAMS, 0.01)
    state = det.init(4)
    state, _ = det.update(state, np.array([1.5, 1.5, 1.5, 1.5]))
    before = {k: v.copy() for k, v in state.items()}
    new, alarms = det.update(state, np.array([2.0, np.nan, 2.0, 3.0]), np.array([True, True, False, False]))
    for name in state:
        assert np.array_equal(state[name], before[name])  # input untouched
        assert np.array_equal(new[name][1:], before[name][1:])  # NaN / invalid: unchanged
    assert not alarms[1:].any()
    assert new["n_updates"].tolist() == [2, 1, 1, 1]


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
def test_resets_after_alarm_and_keeps_monitoring(kind: str) -> None:
    det = build_detector(kind, PARAMS, 0.01)
    errors = np.full((1, 60), 2.5)  # far into g: alarms again and again
    stats, alarms = det.run(errors)
    hits = np.flatnonzero(alarms[0])
    assert len(hits) >= 3
    assert (stats[0, hits] >= det.threshold).all()
    # after each alarm the statistic restarts from one sample's worth
    assert stats[0, hits[0] + 1] == pytest.approx(stats[0, 0])
    assert np.all(np.diff(hits) == hits[0] + 1)


def test_thresholds_follow_the_paper() -> None:
    assert cusum_threshold(1e-3) == pytest.approx(math.log(1000))
    assert mcusum_threshold(1e-3, 4) == pytest.approx(math.log(4000))
    assert build_detector("mcusum", PARAMS, 1e-3).threshold == pytest.approx(math.log(4000))
    assert build_detector("glrt", PARAMS, 1e-3).threshold == pytest.approx(math.log(1000))
    assert isinstance(build_detector("cusum", PARAMS["cusum"], 0.1), CuSum)  # flat section accepted
    assert isinstance(build_detector("mcusum", PARAMS, 0.1), MCuSum)


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ValueError, match="sigma0"):
        build_detector("cusum", {"mu0": 0, "sigma0": 0.0, "mu1": 1, "sigma1": 1}, 0.1)
    with pytest.raises(ValueError, match="'mu1'"):
        build_detector("cusum", {"mu0": 0, "sigma0": 1, "sigma1": 1}, 0.1)
    with pytest.raises(ValueError, match="alpha"):
        build_detector("cusum", PARAMS, 1.5)
    with pytest.raises(ValueError, match="kind"):
        build_detector("bocpd", PARAMS, 0.1)
    with pytest.raises(ValueError, match="window"):
        build_detector("glrt", {**PARAMS["glrt"], "window": 0}, 0.1)
    det = build_detector("cusum", PARAMS, 0.1)
    with pytest.raises(ValueError, match="shape"):
        det.update(det.init(3), np.zeros(4))


@pytest.mark.parametrize("kind,alpha", [("cusum", 0.02), ("mcusum", 0.02), ("glrt", 0.02)])
def test_mean_run_length_under_f_is_at_least_one_over_alpha(kind: str, alpha: float) -> None:
    """i.i.d. errors from f: false alarms arrive no more often than once per 1/alpha samples.

    With reset-and-continue the alarms form a renewal process, so the mean run length is
    (target-steps) / (alarms). Its relative standard error is about 1/sqrt(alarms); we allow
    three of them below 1/alpha.
    """
    rng = np.random.default_rng(12)
    p = PARAMS[kind]
    det = build_detector(kind, PARAMS, alpha)
    k, t = 4000, 400
    state = det.init(k)
    n_alarms = 0
    for _ in range(t):
        state, alarms = det.update(state, rng.normal(p["mu0"], p["sigma0"], k))
        n_alarms += int(alarms.sum())
    assert n_alarms > 0, "the test needs some false alarms to measure anything"
    mean_run_length = k * t / n_alarms
    assert mean_run_length >= (1 / alpha) * (1 - 3 / math.sqrt(n_alarms)), (mean_run_length, n_alarms)


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
def test_empty_batches_and_all_invalid_steps(kind: str) -> None:
    det = build_detector(kind, PARAMS, 0.01)
    state, alarms = det.update(det.init(0), np.zeros(0))
    assert alarms.shape == (0,) and det.state_from_bytes(det.state_to_bytes(state))["stat"].shape == (0,)
    state = det.init(3)
    new, alarms = det.update(state, np.array([np.nan, 1.0, 2.0]), np.zeros(3, dtype=bool))
    assert not alarms.any()
    for name in state:
        assert np.array_equal(new[name], state[name])


@pytest.mark.parametrize("every_third_invalid", [False, True])
def test_glrt_in_row_blocks_equals_glrt_in_one_block(every_third_invalid: bool) -> None:
    """The update runs over blocks of `chunk_rows` targets: blocks of 3 must give what one block gives,
    with all targets valid (contiguous blocks) and with gaps (blocks of scattered rows)."""
    rng = np.random.default_rng(4)
    k, t = 10, 80
    errors = np.abs(rng.normal(0.9, 0.7, (k, t)))
    valid = np.ones((k, t), dtype=bool)
    if every_third_invalid:
        valid[::3] = False
    one_block = build_detector("glrt", PARAMS, 0.01)
    small_blocks = GLRT(**PARAMS["glrt"], threshold=one_block.threshold, chunk_rows=3)
    assert one_block.chunk_rows >= k > small_blocks.chunk_rows
    s_one, s_small = one_block.init(k), small_blocks.init(k)
    n_alarms = 0
    for n in range(t):
        s_one, a_one = one_block.update(s_one, errors[:, n], valid[:, n])
        s_small, a_small = small_blocks.update(s_small, errors[:, n], valid[:, n])
        assert np.array_equal(a_one, a_small), n
        for name in s_one:
            assert np.array_equal(s_one[name], s_small[name]), (n, name)
        n_alarms += int(a_one.sum())
    assert n_alarms > 0  # the comparison covered resets too
    assert (s_one["n_updates"] == valid.sum(axis=1)).all()


def test_glrt_updates_every_target_of_a_batch_larger_than_one_block() -> None:
    det = build_detector("glrt", PARAMS, 0.01)
    k = 5000
    assert k > det.chunk_rows
    state, alarms = det.update(det.init(k), np.full(k, 3.0))
    assert (det.statistic(state) > 0).all()
    assert (det.statistic(state) == det.statistic(state)[0]).all() and alarms.all()
    assert (state["n_updates"] == 1).all()


@pytest.mark.parametrize("alpha", [0.02, 0.005])
def test_cusum_false_alarm_run_length_matches_siegmund(alpha: float) -> None:
    """A calibrated check of the run length under f (the 1/alpha bound above is loose: halving b
    still passes it). For a Gaussian mean shift theta (f = N(0, 1), g = N(theta, 1)) Siegmund's
    approximation gives ARL0 = (exp(b + 1.166 theta) - b - 1.166 theta - 1) / (theta^2 / 2), within
    a few % here: 671 samples at b = |log 0.02|, 2,807 at |log 0.005|. A wrong threshold (b - 1 gives
    -60 %), a missing log(sigma0/sigma1) term or a sign error lands far outside +-15 %."""
    theta = 0.5
    det = build_detector("cusum", {"mu0": 0.0, "sigma0": 1.0, "mu1": theta, "sigma1": 1.0}, alpha)
    b = det.threshold
    expected = (math.exp(b + 1.166 * theta) - b - 1.166 * theta - 1) / (theta**2 / 2)
    rng = np.random.default_rng(3)
    k, t = 2000, int(0.5 * expected)  # about 500+ alarms: a relative standard error of ~4 %
    state, n_alarms = det.init(k), 0
    for _ in range(t):
        state, alarms = det.update(state, rng.normal(0.0, 1.0, k))
        n_alarms += int(alarms.sum())
    assert abs(k * t / n_alarms / expected - 1) < 0.15, (k * t / n_alarms, expected, n_alarms)


def test_enormous_errors_alarm_instead_of_freezing_the_statistic() -> None:
    """An error of 1e160 m squared overflowed to inf - inf = NaN, and a NaN statistic never alarms
    again: errors are clipped (MAX_ERROR_M), so such a sample is overwhelming evidence, finitely."""
    for kind in ("cusum", "mcusum", "glrt"):
        det = build_detector(kind, PARAMS, 0.01)
        state, alarms = det.update(det.init(3), np.array([1e160, 1e300, 0.4]))
        assert np.isfinite(state["stat"]).all() and alarms.tolist() == [True, True, False], kind


def test_sigmas_too_small_for_the_arithmetic_are_refused() -> None:
    with pytest.raises(ValueError, match="sigma0"):
        build_detector("cusum", {**PARAMS["cusum"], "sigma0": 1e-200}, 0.01)
    with pytest.raises(ValueError, match="sigma"):
        build_detector("mcusum", {**PARAMS["mcusum"], "candidates": [[0.9, 1e-160]]}, 0.01)


def test_state_bytes_refuse_a_state_that_does_not_fit_its_kind() -> None:
    cusum = build_detector("cusum", PARAMS, 0.01)
    mcusum = build_detector("mcusum", PARAMS, 0.01)
    glrt = build_detector("glrt", PARAMS, 0.01)
    with pytest.raises(ValueError, match="fields"):
        state_to_bytes("mcusum", glrt.init(2))  # a GLRT state written as MCuSum
    with pytest.raises(ValueError, match="shape"):
        state_to_bytes("cusum", mcusum.init(2))  # an MCuSum state (w is [K, 4]) written as CuSum
    forged = bytearray(cusum.state_to_bytes(cusum.init(2)))
    forged[12:16] = (999).to_bytes(4, "little")  # the header's width
    with pytest.raises(ValueError, match="width"):
        state_from_bytes(bytes(forged))
    state = glrt.init(2)
    state["count"][0] = -5  # a sample count outside 0..m would read W = 0 for 5 valid steps
    with pytest.raises(ValueError, match="counts"):
        state_from_bytes(glrt.state_to_bytes(state))


def test_identity_names_the_distributions_not_the_threshold_or_speed_knobs() -> None:
    """A stored statistic may resume only under the same f and g (the worker restarts it otherwise);
    a new alpha or a GLRT block size does not change what W_n means."""
    ids = {kind: build_detector(kind, PARAMS[kind], 1e-3).identity() for kind in PARAMS}
    assert len(set(ids.values())) == 3
    for kind in PARAMS:
        assert build_detector(kind, PARAMS[kind], 1e-2).identity() == ids[kind]
    moved = {**PARAMS["cusum"], "sigma1": 0.7000001}
    assert build_detector("cusum", moved, 1e-3).identity() != ids["cusum"]
    glrt = build_detector("glrt", PARAMS["glrt"], 1e-3)
    assert GLRT(**{**glrt.__dict__, "chunk_rows": 7}).identity() == ids["glrt"]
    assert build_detector("glrt", {**PARAMS["glrt"], "window": 13}, 1e-3).identity() != ids["glrt"]
