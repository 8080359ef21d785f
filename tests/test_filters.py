"""Tests of tdoa_cli.estimation.filters: analytic oracles, independent slow references, properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.signal import medfilt, savgol_filter

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.filters import (
    FILTERS,
    FilterOutput,
    apply_chain,
    apply_filter,
    chain_label,
    latest,
    resolve_params,
)

F = NDArray[np.float64]
DT = 0.02
ALL = sorted(FILTERS)
#: Filters that reproduce a constant and commute with adding a constant (all but the literal
#: printed AGES, whose bias is the point of keeping it).
UNBIASED = [f for f in ALL if f != "ages-printed"]


def grid_times(b: int, k: int, dt: float = DT) -> F:
    return np.tile((np.arange(k) - (k - 1)) * dt, (b, 1))


def random_case(
    seed: int,
    *,
    b: int = 6,
    k: int = 9,
    n: int = 4,
    p_missing: float = 0.3,
    jitter: bool = True,
) -> tuple[F, F, NDArray[np.bool_], F]:
    """Moving ranges with noise, random variances, random missing samples (NaN there)."""
    rng = np.random.default_rng(seed)
    t = grid_times(b, k)
    if jitter:  # irregular instance times, still increasing
        t = t + rng.uniform(-0.004, 0.004, t.shape)
        t = t - t[:, -1:]
    d0 = rng.uniform(30, 150, (b, 1, n))
    rate = rng.uniform(-25, 25, (b, 1, n))
    vals = d0 + rate * t[:, :, None] + rng.normal(0, 0.8, (b, k, n))
    var = rng.uniform(0.1, 2.0, (b, k, n))
    valid = rng.random((b, k, n)) > p_missing
    valid[0, :, 0] = False  # a gNB never seen
    valid[1, :, 1] = True  # a complete column
    vals = np.where(valid, vals, np.nan)
    var = np.where(valid, var, np.nan)
    return vals, var, valid, t


def run(name: str, vals: F, var: F, valid: NDArray[np.bool_], t: F, **kw: object) -> FilterOutput:
    return apply_filter(name, vals, var, valid, t, **kw)


# ---------------------------------------------------------------- independent slow references


def ref_es(x: list[float], ok: list[bool], alpha: float) -> list[float]:
    out = []
    for k in range(len(x)):
        num = den = 0.0
        for i in range(k + 1):
            if ok[i]:
                w = alpha ** (k - i)
                num += w * x[i]
                den += w
        out.append(num / den if den > 0 else np.nan)
    return out


def ref_ages(x: list[float], r: list[float], ok: list[bool], alpha: float) -> list[float]:
    """Alg. 1 with sum(w) normalisation, written out at each instance k (1-based K = k + 1)."""
    out = []
    for k in range(len(x)):
        prev = [i for i in range(k) if ok[i]]
        if not prev:
            out.append(x[k] if ok[k] else np.nan)
            continue
        w = [alpha ** (k - 1 - i) for i in prev]
        x_pre = sum(wi * x[i] for wi, i in zip(w, prev, strict=True)) / sum(w)
        p_pre = sum(r[i] for i in prev) / len(prev)
        if not ok[k]:
            out.append(x_pre)
            continue
        g = p_pre / (p_pre + r[k])
        out.append(x_pre + g * (x[k] - x_pre))
    return out


def ref_ages_printed_window(d: list[float], r: list[float], alpha: float) -> float:
    """Algorithm 1 exactly as printed (1-based loop k = 1..K-1, w_k = alpha^(K-2-k))."""
    big_k = len(d)
    if big_k == 1:
        return d[0]
    p_pre = x_pre = 0.0
    for k in range(1, big_k):  # k = 1 .. K-1
        w = alpha ** (big_k - 2 - k)
        p_pre += r[k - 1] / (big_k - 1)
        x_pre += d[k - 1] * w / (big_k - 1)
    gain = p_pre / (p_pre + r[big_k - 1])
    return x_pre + gain * (d[big_k - 1] - x_pre)


def ref_holt(x: list[float], ok: list[bool], a: float, b: float, level_only: bool) -> list[float]:
    out: list[float] = []
    lev = tr = 0.0
    started = False
    for k in range(len(x)):
        if not started:
            if ok[k]:
                lev, tr, started = x[k], 0.0, True
            out.append(lev + (0.0 if level_only else tr) if started else np.nan)
            continue
        if ok[k]:
            new = a * x[k] + (1 - a) * (lev + tr)
            tr = b * (new - lev) + (1 - b) * tr
            lev = new
        else:
            lev = lev + tr
        out.append(lev if level_only else lev + tr)
    return out


def ref_kalman(
    z: list[float], r: list[float], ok: list[bool], t: list[float], *, q: float, sv0: float
) -> list[float]:
    """Textbook KF in matrix form (Joseph-form covariance update) over one sequence."""
    x = np.zeros(2)
    p = np.eye(2)
    h = np.array([[1.0, 0.0]])
    started = False
    out = []
    for k in range(len(z)):
        if started and k > 0:
            dt = t[k] - t[k - 1]
            f = np.array([[1.0, dt], [0.0, 1.0]])
            qm = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
            x = f @ x
            p = f @ p @ f.T + qm
        if ok[k]:
            if not started:
                x = np.array([z[k], 0.0])
                p = np.diag([r[k], sv0**2])
                started = True
            else:
                s = (h @ p @ h.T)[0, 0] + r[k]
                gain = (p @ h.T)[:, 0] / s
                x = x + gain * (z[k] - x[0])
                ikh = np.eye(2) - np.outer(gain, h[0])
                p = ikh @ p @ ikh.T + r[k] * np.outer(gain, gain)
        out.append(x[0] if started else np.nan)
    return out


def per_sequence(fn, vals: F, var: F, valid: NDArray[np.bool_], t: F) -> F:  # type: ignore[no-untyped-def]
    b, k, n = vals.shape
    out = np.full((b, k, n), np.nan)
    for bi in range(b):
        for ni in range(n):
            out[bi, :, ni] = fn(
                list(vals[bi, :, ni]), list(var[bi, :, ni]), list(valid[bi, :, ni]), list(t[bi])
            )
    return out


def assert_same(out: FilterOutput, ref: F, atol: float = 1e-9) -> None:
    np.testing.assert_array_equal(out.valid, np.isfinite(ref))
    np.testing.assert_allclose(out.values, ref, rtol=0, atol=atol, equal_nan=True)


# ---------------------------------------------------------------- properties of every filter


@pytest.mark.parametrize("name", UNBIASED)
@pytest.mark.parametrize("missing", [False, True])
def test_constant_sequence_is_unchanged(name: str, missing: bool) -> None:
    rng = np.random.default_rng(1)
    b, k, n = 5, 8, 3
    c = rng.uniform(50, 150, (b, 1, n))
    vals = np.broadcast_to(c, (b, k, n)).copy()
    var = rng.uniform(0.2, 3.0, (b, k, n))
    valid = np.ones((b, k, n), dtype=bool)
    if missing:
        valid = rng.random((b, k, n)) > 0.4
        valid[:, 0, :] = True
    out = run(name, vals, var, valid, grid_times(b, k))
    expected = np.broadcast_to(c, (b, k, n))
    assert out.valid[valid].all()
    np.testing.assert_allclose(out.values[out.valid], expected[out.valid], rtol=1e-12)
    if name == "latest":
        np.testing.assert_array_equal(out.valid, valid)
    else:
        assert out.valid.all()  # once started, every filter but latest carries an estimate


def test_ages_printed_does_not_keep_a_constant() -> None:
    vals = np.full((1, 4, 1), 100.0)
    out = run("ages-printed", vals, np.ones_like(vals), np.ones(vals.shape, bool), grid_times(1, 4))
    # K = 2: X_pre = 100/0.8 = 125, gain 1/2 -> 112.5 (the printed form's bias, docs/background.md §Filter traps)
    assert out.values[0, 1, 0] == pytest.approx(112.5, abs=1e-12)
    assert abs(out.values[0, 3, 0] - 100.0) > 0.1


@pytest.mark.parametrize("name", ALL)
def test_invalid_slots_are_ignored_not_zero(name: str) -> None:
    vals, var, valid, t = random_case(2)
    base = run(name, vals, var, valid, t)
    for garbage in (0.0, 1e300, -7.0):
        v2 = np.where(valid, vals, garbage)
        r2 = np.where(valid, var, garbage)
        out = run(name, v2, r2, valid, t)
        np.testing.assert_array_equal(out.valid, base.valid)
        np.testing.assert_array_equal(out.values, base.values)
    # a NaN value flagged valid counts as missing
    v3 = vals.copy()
    valid3 = valid.copy()
    valid3[1, 4, 1] = True
    v3[1, 4, 1] = np.nan
    valid_ref = valid.copy()
    valid_ref[1, 4, 1] = False
    np.testing.assert_array_equal(
        run(name, v3, var, valid3, t).values, run(name, vals, var, valid_ref, t).values
    )


@pytest.mark.parametrize("name", ALL)
def test_causal(name: str) -> None:
    vals, var, valid, t = random_case(3)
    base = run(name, vals, var, valid, t)
    for k in range(vals.shape[1]):
        v2 = vals.copy()
        r2 = var.copy()
        v2[:, k:, :] += 17.0
        r2[:, k:, :] *= 3.0
        out = run(name, v2, r2, valid, t)
        np.testing.assert_array_equal(out.values[:, :k], base.values[:, :k])
        if k < vals.shape[1] - 1:
            changed = ~np.isclose(out.values[:, k:], base.values[:, k:], equal_nan=True)
            assert changed.any()  # the perturbation is visible afterwards (test can fail)


@pytest.mark.parametrize("name", UNBIASED)
def test_shift_equivariant(name: str) -> None:
    vals, var, valid, t = random_case(4)
    base = run(name, vals, var, valid, t)
    out = run(name, vals + 123.25, var, valid, t)
    np.testing.assert_array_equal(out.valid, base.valid)
    np.testing.assert_allclose(out.values, base.values + 123.25, rtol=0, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("name", [f for f in UNBIASED if f != "median"])
def test_linear_filters_are_linear(name: str) -> None:
    vals, var, valid, t = random_case(5)
    other, _, _, _ = random_case(6)
    other = np.where(valid, np.nan_to_num(other, nan=3.0), np.nan)
    a = run(name, vals, var, valid, t).values
    b = run(name, other, var, valid, t).values
    ab = run(name, 2.0 * vals - 0.5 * other, var, valid, t).values
    np.testing.assert_allclose(ab, 2.0 * a - 0.5 * b, rtol=0, atol=1e-8, equal_nan=True)


@pytest.mark.parametrize("name", ALL)
def test_vectorised_equals_one_window_at_a_time(name: str) -> None:
    vals, var, valid, t = random_case(7)
    whole = run(name, vals, var, valid, t)
    for bi in range(vals.shape[0]):
        one = run(name, vals[bi : bi + 1], var[bi : bi + 1], valid[bi : bi + 1], t[bi : bi + 1])
        np.testing.assert_allclose(one.values[0], whole.values[bi], atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("name", ALL)
def test_single_instance_window(name: str) -> None:
    vals = np.array([[[101.5, np.nan]]])
    valid = np.array([[[True, False]]])
    out = run(name, vals, np.where(valid, 0.5, np.nan), valid, np.zeros((1, 1)))
    assert out.values.shape == (1, 1, 2)
    assert out.values[0, 0, 0] == pytest.approx(101.5, abs=1e-12)
    np.testing.assert_array_equal(out.valid, valid)
    assert np.isnan(out.values[0, 0, 1])


def test_all_missing_gives_no_estimate() -> None:
    vals, var, valid, t = random_case(8)
    for name in ALL:
        out = run(name, vals, var, valid, t)
        assert not out.valid[0, :, 0].any()
        assert np.isnan(out.values[0, :, 0]).all()


# ---------------------------------------------------------------- each filter against a reference


def test_latest_is_identity() -> None:
    vals, var, valid, t = random_case(9)
    out = run("latest", vals, var, valid, t)
    np.testing.assert_array_equal(out.valid, valid)
    np.testing.assert_array_equal(out.values, vals)
    v, ok = latest(out)
    np.testing.assert_array_equal(v, vals[:, -1])
    np.testing.assert_array_equal(ok, valid[:, -1])


@pytest.mark.parametrize("window", [0, 1, 3])
def test_mean_and_median_match_numpy(window: int) -> None:
    vals, var, valid, t = random_case(10)
    out_mean = run("mean", vals, var, valid, t, window=window)
    out_med = run("median", vals, var, valid, t, window=window)
    b, k, n = vals.shape
    for bi in range(b):
        for ki in range(k):
            lo = 0 if window == 0 else max(0, ki - window + 1)
            for ni in range(n):
                xs = vals[bi, lo : ki + 1, ni][valid[bi, lo : ki + 1, ni]]
                if xs.size == 0:
                    assert not out_mean.valid[bi, ki, ni]
                    assert not out_med.valid[bi, ki, ni]
                    continue
                assert out_mean.values[bi, ki, ni] == pytest.approx(np.mean(xs), abs=1e-9)
                assert out_med.values[bi, ki, ni] == pytest.approx(np.median(xs), abs=1e-12)


def test_median_is_not_medfilt() -> None:
    x = np.array([100.0, 103.0, 101.0, 250.0, 102.0])
    vals = x[None, :, None]
    out = run("median", vals, np.ones_like(vals), np.ones(vals.shape, bool), grid_times(1, 5))
    np.testing.assert_allclose(out.values[0, :, 0], [100.0, 101.5, 101.0, 102.0, 102.0])
    # medfilt zero-pads the end: its last output is the median of [101, 250, 102, 0, 0]
    assert medfilt(x, 5)[-1] == 101.0


@pytest.mark.parametrize("alpha", [0.3, 0.8, 1.0])
def test_es_matches_loop(alpha: float) -> None:
    vals, var, valid, t = random_case(11)
    ref = per_sequence(lambda x, r, ok, tt: ref_es(x, ok, alpha), vals, var, valid, t)
    assert_same(run("es", vals, var, valid, t, alpha=alpha), ref)


def test_es_tiny_alpha_is_latest_valid() -> None:
    vals, var, valid, t = random_case(12, k=32)
    out = run("es", vals, var, valid, t, alpha=1e-200)
    # the most recent valid sample so far (alpha^j underflows for every older one)
    ref = per_sequence(
        lambda x, r, ok, tt: [
            next((x[i] for i in range(k, -1, -1) if ok[i]), np.nan) for k in range(len(x))
        ],
        vals,
        var,
        valid,
        t,
    )
    assert_same(out, ref)


@pytest.mark.parametrize(("alpha", "beta"), [(0.3, 0.1), (0.5, 0.5), (1.0, 1.0)])
@pytest.mark.parametrize("output", ["level+trend", "level"])
def test_des_matches_loop(alpha: float, beta: float, output: str) -> None:
    vals, var, valid, t = random_case(13)
    ref = per_sequence(
        lambda x, r, ok, tt: ref_holt(x, ok, alpha, beta, output == "level"), vals, var, valid, t
    )
    assert_same(run("des", vals, var, valid, t, alpha=alpha, beta=beta, output=output), ref)


def test_des_tracks_a_line_exactly_after_start() -> None:
    # with alpha = beta = 1 Holt's level is the sample and its trend the last difference
    x = 100.0 + 0.5 * np.arange(6)
    vals = x[None, :, None]
    out = run("des", vals, np.ones_like(vals), np.ones(vals.shape, bool), grid_times(1, 6),
              alpha=1.0, beta=1.0, output="level")  # fmt: skip
    np.testing.assert_allclose(out.values[0, :, 0], x, atol=1e-12)


@pytest.mark.parametrize(("order", "window"), [(2, 0), (2, 5), (1, 4), (3, 7), (0, 3)])
def test_savgol_matches_scipy_on_complete_data(order: int, window: int) -> None:
    vals, var, _, t = random_case(14, k=12, jitter=False)
    vals = np.nan_to_num(vals, nan=0.0) + 50.0
    var = np.nan_to_num(var, nan=1.0)
    valid = np.ones(vals.shape, bool)
    out = run("savgol", vals, var, valid, t, order=order, window=window)
    k = vals.shape[1]
    for ki in range(k):
        length = ki + 1 if window == 0 else min(window, ki + 1)
        if length <= order:
            # order reduced to count-1: interpolation, the estimate is the latest sample
            np.testing.assert_allclose(out.values[:, ki], vals[:, ki], atol=1e-9)
            continue
        ref = savgol_filter(vals[:, : ki + 1], length, order, mode="interp", axis=1)[:, -1]
        np.testing.assert_allclose(out.values[:, ki], ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("order", "window"), [(2, 0), (2, 6), (1, 0)])
def test_savgol_with_missing_and_jitter_matches_polyfit(order: int, window: int) -> None:
    vals, var, valid, t = random_case(15, k=12)
    out = run("savgol", vals, var, valid, t, order=order, window=window)
    b, k, n = vals.shape
    for bi in range(b):
        for ki in range(k):
            lo = 0 if window == 0 else max(0, ki - window + 1)
            for ni in range(n):
                m = valid[bi, lo : ki + 1, ni]
                tt = t[bi, lo : ki + 1][m] - t[bi, ki]
                xs = vals[bi, lo : ki + 1, ni][m]
                if xs.size == 0:
                    assert not out.valid[bi, ki, ni]
                    continue
                deg = min(order, xs.size - 1)
                ref = np.polyval(np.polyfit(tt, xs, deg), 0.0)
                assert out.values[bi, ki, ni] == pytest.approx(ref, abs=1e-8)


def test_savgol_keeps_a_polynomial_of_its_order() -> None:
    t = grid_times(1, 10)
    x = 80.0 + 12.0 * t + 40.0 * t**2  # a quadratic in time
    vals = x[:, :, None]
    out = run("savgol", vals, np.ones_like(vals), np.ones(vals.shape, bool), t, order=2)
    np.testing.assert_allclose(out.values[0, :, 0], x[0], atol=1e-9)


def test_wls_trend_matches_weighted_polyfit() -> None:
    vals, var, valid, t = random_case(16, k=10)
    out = run("wls-trend", vals, var, valid, t, window=6)
    b, k, n = vals.shape
    for bi in range(b):
        for ki in range(k):
            lo = max(0, ki - 5)
            for ni in range(n):
                m = valid[bi, lo : ki + 1, ni]
                xs = vals[bi, lo : ki + 1, ni][m]
                if xs.size == 0:
                    assert not out.valid[bi, ki, ni]
                    continue
                tt = t[bi, lo : ki + 1][m] - t[bi, ki]
                w = 1.0 / np.sqrt(var[bi, lo : ki + 1, ni][m])  # polyfit weights are 1/sigma
                ref = np.polyval(np.polyfit(tt, xs, min(1, xs.size - 1), w=w), 0.0)
                assert out.values[bi, ki, ni] == pytest.approx(ref, abs=1e-8)


@pytest.mark.parametrize("window", [0, 4])
def test_ivw_matches_loop(window: int) -> None:
    vals, var, valid, t = random_case(17)
    out = run("ivw", vals, var, valid, t, window=window, alpha=0.7)
    b, k, n = vals.shape
    for bi in range(b):
        for ki in range(k):
            lo = 0 if window == 0 else max(0, ki - window + 1)
            for ni in range(n):
                num = den = 0.0
                for i in range(lo, ki + 1):
                    if valid[bi, i, ni]:
                        w = 0.7 ** (ki - i) / var[bi, i, ni]
                        num += w * vals[bi, i, ni]
                        den += w
                if den == 0:
                    assert not out.valid[bi, ki, ni]
                else:
                    assert out.values[bi, ki, ni] == pytest.approx(num / den, abs=1e-9)


def test_ivw_prefers_the_better_measurement() -> None:
    vals = np.array([[[100.0], [104.0]]])
    var = np.array([[[1.0], [3.0]]])
    out = run("ivw", vals, var, np.ones(vals.shape, bool), grid_times(1, 2))
    assert out.values[0, 1, 0] == pytest.approx((100.0 + 104.0 / 3.0) / (1.0 + 1.0 / 3.0))


@pytest.mark.parametrize(("q", "sv0"), [(5.0, 50.0), (0.0, 10.0), (300.0, 2.0)])
def test_kalman_matches_matrix_loop(q: float, sv0: float) -> None:
    vals, var, valid, t = random_case(18, k=16)
    ref = per_sequence(
        lambda x, r, ok, tt: ref_kalman(x, r, ok, tt, q=q, sv0=sv0), vals, var, valid, t
    )
    assert_same(run("kalman", vals, var, valid, t, q=q, sigma_v0_mps=sv0), ref)


def test_kalman_with_huge_velocity_prior_and_no_process_noise_is_a_weighted_line() -> None:
    # q = 0 and a diffuse velocity prior: the filtered position is the WLS line fit at t_k
    vals, var, valid, t = random_case(19, k=8, p_missing=0.0)
    out = run("kalman", vals, var, valid, t, q=0.0, sigma_v0_mps=1e5)
    line = run("wls-trend", vals, var, valid, t)
    np.testing.assert_allclose(out.values[1:], line.values[1:], atol=1e-4)


# ---------------------------------------------------------------- AGES


@pytest.mark.parametrize("alpha", [0.5, 0.8, 1.0])
def test_ages_matches_written_out_algorithm(alpha: float) -> None:
    vals, var, valid, t = random_case(20)
    ref = per_sequence(lambda x, r, ok, tt: ref_ages(x, r, ok, alpha), vals, var, valid, t)
    assert_same(run("ages", vals, var, valid, t, alpha=alpha), ref)


@pytest.mark.parametrize("alpha", [0.5, 0.8])
def test_ages_equal_variances_oracle(alpha: float) -> None:
    vals, _, _, t = random_case(21, p_missing=0.0)
    vals = np.nan_to_num(vals, nan=75.0)
    valid = np.ones(vals.shape, bool)
    var = np.full(vals.shape, 0.7)
    ages = run("ages", vals, var, valid, t, alpha=alpha).values
    es = run("es", vals, var, valid, t, alpha=alpha).values
    # AGES = 0.5 d_K + 0.5 ES(d_1..d_{K-1}) at every K >= 2 (docs/background.md §Filter traps)
    np.testing.assert_allclose(ages[:, 1:], 0.5 * vals[:, 1:] + 0.5 * es[:, :-1], atol=1e-9)
    # K = 2: the mean of the two samples
    np.testing.assert_allclose(ages[:, 1], 0.5 * (vals[:, 0] + vals[:, 1]), atol=1e-9)
    np.testing.assert_allclose(ages[:, 0], vals[:, 0], atol=0)


def test_ages_latest_missing_is_x_pre() -> None:
    vals = np.array([[[100.0], [102.0], [np.nan]]])
    valid = np.array([[[True], [True], [False]]])
    var = np.where(valid, 1.0, np.nan)
    out = run("ages", vals, var, valid, grid_times(1, 3), alpha=0.8)
    assert out.valid[0, 2, 0]
    assert out.values[0, 2, 0] == pytest.approx((0.8 * 100.0 + 102.0) / 1.8)


def test_ages_gain_follows_quality() -> None:
    vals = np.array([[[100.0], [100.0], [110.0]]])
    ok = np.ones(vals.shape, bool)
    good_latest = run("ages", vals, np.array([[[4.0], [4.0], [1.0]]]), ok, grid_times(1, 3))
    bad_latest = run("ages", vals, np.array([[[1.0], [1.0], [4.0]]]), ok, grid_times(1, 3))
    assert good_latest.values[0, 2, 0] == pytest.approx(100.0 + 0.8 * 10.0)
    assert bad_latest.values[0, 2, 0] == pytest.approx(100.0 + 0.2 * 10.0)


@pytest.mark.parametrize("alpha", [0.5, 0.8, 0.95])
def test_ages_printed_is_the_literal_algorithm(alpha: float) -> None:
    vals, var, _, t = random_case(22, p_missing=0.0)
    vals = np.nan_to_num(vals, nan=60.0)
    var = np.nan_to_num(var, nan=0.5)
    valid = np.ones(vals.shape, bool)
    out = run("ages-printed", vals, var, valid, t, alpha=alpha)
    b, k, n = vals.shape
    for bi in range(b):
        for ni in range(n):
            for kk in range(1, k + 1):
                ref = ref_ages_printed_window(
                    list(vals[bi, :kk, ni]), list(var[bi, :kk, ni]), alpha
                )
                assert out.values[bi, kk - 1, ni] == pytest.approx(ref, abs=1e-9)


def test_ages_printed_differs_from_ages_by_the_normalisation() -> None:
    vals, var, _, t = random_case(23, p_missing=0.0)
    vals = np.nan_to_num(vals, nan=60.0)
    var = np.nan_to_num(var, nan=0.5)
    valid = np.ones(vals.shape, bool)
    alpha = 0.8
    a = run("ages", vals, var, valid, t, alpha=alpha).values
    p = run("ages-printed", vals, var, valid, t, alpha=alpha).values
    es = run("es", vals, var, valid, t, alpha=alpha).values
    for kk in range(2, vals.shape[1] + 1):  # window of kk instances, index kk-1
        j = kk - 1
        s = sum(alpha ** (kk - 2 - i) for i in range(1, kk))  # printed weights, 1-based
        p_pre = var[:, :j].mean(axis=1)
        g = p_pre / (p_pre + var[:, j])
        x_pre = es[:, j - 1]
        # printed X_pre = (sum w / (K-1)) * normalised X_pre, and X = X_pre + g (d - X_pre)
        expected_diff = (1.0 - g) * x_pre * (s / (kk - 1) - 1.0)
        np.testing.assert_allclose(p[:, j] - a[:, j], expected_diff, atol=1e-9)
    # the bias vanishes by accident where sum w = K-1: K = 4, alpha near 0.8 (docs/background.md §Filter traps)
    s4 = 1 / alpha + 1 + alpha
    assert abs(s4 / 3 - 1) < 0.02


# ---------------------------------------------------------------- chains


def test_chain_applies_in_order() -> None:
    vals, var, valid, t = random_case(24)
    chain = [("median", {"window": 3}), ("es", {"alpha": 0.6})]
    out = apply_chain(chain, vals, var, valid, t)
    first = run("median", vals, var, valid, t, window=3)
    # stage 2 sees the measurement variance, carried to instances that had no measurement
    second = run("es", first.values, np.where(first.valid, 1.0, np.nan), first.valid, t, alpha=0.6)
    np.testing.assert_allclose(out.values, second.values, atol=1e-12, equal_nan=True)
    swapped = apply_chain(chain[::-1], vals, var, valid, t)
    assert not np.allclose(swapped.values, out.values, equal_nan=True)


def test_chain_passes_measurement_variance_through() -> None:
    vals, var, valid, t = random_case(25)
    chain = [("latest", {}), ("ages", {"alpha": 0.7})]
    np.testing.assert_allclose(
        apply_chain(chain, vals, var, valid, t).values,
        run("ages", vals, var, valid, t, alpha=0.7).values,
        atol=1e-12,
        equal_nan=True,
    )
    # after es, a missing instance carries the gNB's most recent earlier variance
    chain2 = [("es", {}), ("ages", {})]
    out = apply_chain(chain2, vals, var, valid, t)
    es = run("es", vals, var, valid, t)
    b, k, n = vals.shape
    carried = np.full(vals.shape, np.nan)
    for bi in range(b):
        for ni in range(n):
            last = np.nan
            for ki in range(k):
                if valid[bi, ki, ni]:
                    last = var[bi, ki, ni]
                carried[bi, ki, ni] = last
    ref = run("ages", es.values, carried, es.valid, t)
    np.testing.assert_allclose(out.values, ref.values, atol=1e-12, equal_nan=True)


def test_empty_chain_is_identity_and_label() -> None:
    vals, var, valid, t = random_case(26)
    out = apply_chain([], vals, var, valid, t)
    np.testing.assert_array_equal(out.values, vals)
    assert chain_label([("es", {"alpha": "0.5"}), ("latest", {})]) == "es(alpha=0.5)>latest"


# ---------------------------------------------------------------- parameters and validation


def test_defaults_and_string_conversion() -> None:
    assert resolve_params("ages", {}) == {"alpha": 0.8}
    p = resolve_params("savgol", {"order": "3", "window": "5"})
    assert p == {"order": 3, "window": 5}
    assert isinstance(p["order"], int)
    assert resolve_params("des", {"alpha": "0.4", "output": "level"})["alpha"] == 0.4
    assert resolve_params("kalman", {"sigma-v0-mps": 10})["sigma_v0_mps"] == 10.0
    for spec in FILTERS.values():  # every default is itself valid
        resolve_params(spec.name, {p.name: p.default for p in spec.params})


@pytest.mark.parametrize(
    ("name", "given", "message"),
    [
        ("es", {"alpha": 1.3}, "filter 'es': alpha must be in (0, 1], got 1.3"),
        ("es", {"alpha": 0}, "filter 'es': alpha must be in (0, 1], got 0"),
        ("es", {"alpha": "abc"}, "filter 'es': alpha must be a number in (0, 1], got 'abc'"),
        ("es", {"alpha": "nan"}, "alpha must be in (0, 1]"),
        ("es", {"alpha": True}, "alpha must be a number"),
        ("es", {"beta": 0.5}, "filter 'es' has no parameter 'beta' (parameters: alpha)"),
        ("latest", {"x": 1}, "filter 'latest' has no parameter 'x' (parameters: none)"),
        ("median", {"window": -1}, "filter 'median': window must be in [0, 32], got -1"),
        ("median", {"window": 2.5}, "window must be an integer in [0, 32], got 2.5"),
        ("des", {"output": "trend"}, "output must be one of level+trend, level, got 'trend'"),
        ("kalman", {"q": -1}, "filter 'kalman': q must be in [0, inf), got -1"),
        ("savgol", {"order": 2, "window": 2}, "order must be < window"),
        ("nope", {}, "unknown filter 'nope' (filters: latest, mean, es,"),
    ],
)
def test_parameter_errors(name: str, given: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_params(name, given)
    assert message in str(err.value)


def test_apply_filter_validates_parameters_and_shapes() -> None:
    vals, var, valid, t = random_case(27)
    with pytest.raises(ConfigError, match=r"alpha must be in \(0, 1\]"):
        apply_filter("es", vals, var, valid, t, alpha=2)
    with pytest.raises(ConfigError, match=r"t_s must have shape \[B, K\]"):
        apply_filter("es", vals, var, valid, t[:, :-1])
    with pytest.raises(ConfigError, match=r"values .* var .* valid"):
        apply_filter("es", vals, var[:, :-1], valid, t)
    with pytest.raises(ConfigError, match=r"shape \[B, K, N\]"):
        apply_filter("es", vals[0], var[0], valid[0], t[0])
    with pytest.raises(ConfigError, match="must be bool"):
        apply_filter("es", vals, var, valid.astype(int), t)
    with pytest.raises(ConfigError, match="non-decreasing"):
        apply_filter("kalman", vals, var, valid, t[:, ::-1])
    bad = var.copy()
    bad[1, 0, 1] = np.nan  # valid measurement without a variance
    with pytest.raises(ConfigError, match="fill_unknown_variance"):
        apply_filter("ages", vals, bad, valid, t)
    with pytest.raises(ConfigError, match="unknown filter"):
        apply_chain([("es", {}), ("bogus", {})], vals, var, valid, t)
    # filters that do not read the variance do not need one
    no_var = np.full(vals.shape, np.nan)
    np.testing.assert_array_equal(
        apply_filter("median", vals, no_var, valid, t).values,
        apply_filter("median", vals, var, valid, t).values,
    )
    np.testing.assert_array_equal(
        apply_chain([("es", {}), ("savgol", {})], vals, no_var, valid, t).values,
        apply_chain([("es", {}), ("savgol", {})], vals, var, valid, t).values,
    )
    with pytest.raises(ConfigError, match="fill_unknown_variance"):
        apply_chain([("es", {}), ("kalman", {})], vals, no_var, valid, t)


def test_registry_is_complete_and_documented() -> None:
    assert set(FILTERS) >= {
        "latest", "mean", "es", "des", "median", "savgol", "ages", "ages-printed", "kalman",
        "ivw", "wls-trend",
    }  # fmt: skip
    doc = (Path(__file__).resolve().parent.parent / "docs" / "filters.md").read_text("utf-8")
    for spec in FILTERS.values():
        assert spec.name == spec.name.strip() and spec.summary
        assert f"`{spec.name}`" in doc
        for p in spec.params:
            assert p.help
            assert f"`{p.name}`" in doc
    assert {n for n, s in FILTERS.items() if s.quality_aware} == {
        "ages", "ages-printed", "kalman", "ivw", "wls-trend",
    }  # fmt: skip


def test_parse_step_reads_the_command_line_form() -> None:
    from tdoa_cli.estimation.filters import parse_step

    assert parse_step("ages") == ("ages", {})
    assert parse_step("ages:alpha=0.7", {"alpha": 0.9, "q": 3.0}) == ("ages", {"alpha": "0.7"})
    assert parse_step("kalman", {"alpha": 0.9, "q": 3.0, "beta": None}) == ("kalman", {"q": 3.0})
    with pytest.raises(ConfigError, match=r"--method agess: unknown filter 'agess'.*window-ls"):
        parse_step("agess", option="--method", also=("window-ls",))
    with pytest.raises(ConfigError, match="name=value"):
        parse_step("ages:0.7")


def _impulse_weights_one_run_each(chain, var, valid, t) -> F:
    """The latest-output weights by definition: one public apply_chain run per impulse."""
    b, k, n = valid.shape
    w = np.zeros((b, k, n))
    has = np.zeros((b, n), dtype=bool)
    for j in range(k):
        y = np.zeros((b, k, n))
        y[:, j, :] = 1.0
        vals, got = latest(apply_chain(chain, y, var, valid, t))
        w[:, j, :] = np.where(got, vals, 0.0)
        has = got
    return np.where(has[:, None, :], np.where(valid, w, 0.0), np.nan)


@pytest.mark.parametrize(
    "chain",
    [
        [("es", {})],
        [("es", {"alpha": 1.0})],
        [("es", {"alpha": 0.05})],
        [("des", {})],
        [("des", {"alpha": 1.0, "beta": 1.0, "output": "level"})],
        [("des", {"alpha": 0.05, "beta": 0.5})],
        [("ages", {})],
        [("ages", {"alpha": 1.0})],
        [("kalman", {})],
        [("kalman", {"q": 0.0, "sigma_v0_mps": 3.0})],
        [("savgol", {})],
        [("savgol", {"order": 1, "window": 3})],
        [("savgol", {"order": 3, "window": 0})],
        [("wls-trend", {"window": 4})],
        [("wls-trend", {})],
    ],
)
@pytest.mark.parametrize("k", [1, 2, 15])
def test_direct_latest_weights_are_the_impulse_responses_bit_for_bit(chain, k) -> None:
    """The one-stage chains with a direct form of their weights (all impulses at once, the
    value-independent parts once per window) give K separate runs of the public chain exactly,
    for one, two and fifteen instances, with leading instances masked and missing values."""
    from tdoa_cli.estimation import filters

    assert chain[0][0] in filters._IMPULSE_RESPONSES
    rng = np.random.default_rng(1700 + k)
    b, n = 60, 5
    var = rng.uniform(0.1, 2.0, (b, k, n))
    valid = rng.uniform(size=(b, k, n)) > 0.15
    for i in range(b // 2):  # shorter windows, as the study's mask_leading_instances makes them
        valid[i, : i % k, :] = False
    valid[-3:] = False
    valid[-6:-3, -1, :] = False
    t = np.cumsum(rng.uniform(0.005, 0.04, (b, k)), axis=1)
    t = t - t[:, -1:]
    got = filters.latest_weights(chain, var, valid, t)
    want = _impulse_weights_one_run_each(chain, var, valid, t)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got[-3:]).all()


@pytest.mark.parametrize(
    "chain",
    [
        [("es", {})],
        [("des", {})],
        [("savgol", {})],
        [("savgol", {"order": 3, "window": 5})],
        [("wls-trend", {"window": 4})],
        [("ages", {"alpha": 0.7})],
        [("kalman", {})],
        [("ivw", {"window": 3})],
        [("es", {}), ("savgol", {})],
        [("kalman", {}), ("wls-trend", {})],
        [],
    ],
)
@pytest.mark.parametrize("chunk", [None, 3 * 9 * 4])
def test_latest_weights_are_the_impulse_responses_bit_for_bit(chain, chunk, monkeypatch) -> None:
    """latest_weights (one batch of impulse rows, missing instances skipped, the last savgol
    stage fitted at the latest end only, in chunks) equals K separate runs of the public chain
    exactly, with leading instances masked (as the study does), whole instances missing and
    windows without any measurement."""
    from tdoa_cli.estimation import filters

    if chunk is not None:
        monkeypatch.setattr(filters, "IMPULSE_CHUNK_VALUES", chunk)
    rng = np.random.default_rng(17)
    b, k, n = 40, 9, 4
    var = rng.uniform(0.1, 2.0, (b, k, n))
    valid = rng.uniform(size=(b, k, n)) > 0.2
    valid[:10, :5, :] = False  # a shorter window, as mask_leading_instances makes it
    valid[10:14, -1, :] = False  # no measurement at the latest instance
    valid[14:16] = False  # no measurement at all
    valid[16:20, 2:4, :] = False
    t = np.cumsum(rng.uniform(0.01, 0.03, (b, k)), axis=1)
    t = t - t[:, -1:]
    got = filters.latest_weights(chain, var, valid, t)
    want = _impulse_weights_one_run_each(chain, var, valid, t)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got[14:16]).all()
    y = rng.normal(50.0, 3.0, (b, k, n))
    vals, ok = filters.latest_estimates(chain, y, var, valid, t)
    ref_vals, ref_ok = latest(apply_chain(chain, y, var, valid, t))
    assert np.array_equal(ok, ref_ok)
    assert np.array_equal(vals, ref_vals, equal_nan=True)


@pytest.mark.parametrize(
    "chain",
    [
        [("es", {})],
        [("des", {})],
        [("savgol", {})],
        [("savgol", {"order": 1, "window": 3})],
        [("ages", {})],  # reads the variances: every window computed
    ],
)
def test_latest_weights_per_distinct_window_are_those_of_every_window(chain, monkeypatch) -> None:
    """Weights that do not read the variances are computed once per distinct (validity, times)
    window and copied (as in a study, whose windows of one length share a few patterns): they
    must equal, bit for bit, the weights computed for every window and K separate runs of the
    public chain, with windows repeated out of order, masked leading instances, a window
    without any measurement and times that differ in the last bit only."""
    from tdoa_cli.estimation import filters

    rng = np.random.default_rng(1720)
    k, n = 9, 4
    base_valid = rng.uniform(size=(5, k, n)) > 0.2
    base_valid[1, :4, :] = False
    base_valid[2] = False
    base_t = np.cumsum(rng.uniform(0.01, 0.03, (5, k)), axis=1)
    base_t = base_t - base_t[:, -1:]
    pick = rng.integers(0, 5, 60)
    valid = base_valid[pick]
    t = base_t[pick].copy()
    t[7, 0] = np.nextafter(t[7, 0], 0.0)  # a distinct window by one bit
    var = rng.uniform(0.1, 2.0, (60, k, n))
    got = filters.latest_weights(chain, var, valid, t)
    with monkeypatch.context() as m:
        m.setattr(filters, "DISTINCT_SHARE", 0.0)  # every window computed
        every = filters.latest_weights(chain, var, valid, t)
    assert np.array_equal(got, every, equal_nan=True)
    want = _impulse_weights_one_run_each(chain, var, valid, t)
    assert np.array_equal(got, want, equal_nan=True)


@pytest.mark.parametrize(
    "chain",
    [
        [("median", {})],
        [("median", {"window": 3})],
        [("es", {}), ("median", {"window": 4})],
        [("median", {"window": 3}), ("es", {})],
    ],
)
def test_latest_estimates_of_median_chains_are_the_full_run(chain) -> None:
    """A last median stage computes the window ending at the latest instance only
    (LATEST_ONLY_FILTERS): latest_estimates must equal the latest output of the full chain
    exactly, with masked leading instances, a missing latest instance and empty windows."""
    from tdoa_cli.estimation import filters

    assert "median" in filters.LATEST_ONLY_FILTERS
    rng = np.random.default_rng(1721)
    b, k, n = 40, 9, 4
    var = rng.uniform(0.1, 2.0, (b, k, n))
    valid = rng.uniform(size=(b, k, n)) > 0.2
    valid[:10, :5, :] = False
    valid[10:14, -1, :] = False
    valid[14:16] = False
    t = np.cumsum(rng.uniform(0.01, 0.03, (b, k)), axis=1)
    t = t - t[:, -1:]
    y = rng.normal(50.0, 3.0, (b, k, n))
    vals, ok = filters.latest_estimates(chain, y, var, valid, t)
    ref_vals, ref_ok = latest(apply_chain(chain, y, var, valid, t))
    assert np.array_equal(ok, ref_ok)
    assert np.array_equal(vals, ref_vals, equal_nan=True)
    assert ok.any() and not ok.all()
