"""The fast paths of the paired bootstrap give the numbers of the plain computation, bit for bit.

The reference here is the textbook form: draw the index matrix with
:func:`bootstrap_index_blocks`, gather both chains, take each row's statistic with
``numpy.mean`` / ``numpy.percentile`` and the percentile interval of the ratios.
"""

from __future__ import annotations

import numpy as np
import pytest

from tdoa_cli.analysis.metrics import (
    _runs_to_indices,
    bootstrap_index_blocks,
    normalised_error,
    normalised_errors,
)
from tdoa_cli.errors import ConfigError


def _row_stat(x: np.ndarray, statistic: str) -> np.ndarray:
    if statistic == "mean":
        return np.mean(x, axis=-1)
    if statistic == "rmse":
        return np.sqrt(np.mean(x * x, axis=-1))
    return np.percentile(x, {"median": 50.0, "p90": 90.0}[statistic], axis=-1)


def _reference(
    c: np.ndarray, b: np.ndarray, statistic: str, n_boot: int, seed: int, block: int
) -> tuple[float, float]:
    ok = np.isfinite(c) & np.isfinite(b)
    c, b = c[ok], b[ok]
    rng = np.random.default_rng(seed)
    reps = []
    for idx in bootstrap_index_blocks(rng, c.size, n_boot, block):
        num, den = _row_stat(c[idx], statistic), _row_stat(b[idx], statistic)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(np.isfinite(den) & (den != 0), num / den, np.nan)
        reps.append(q)
    r = np.concatenate(reps)
    r = r[np.isfinite(r)]
    alpha = 1.0 - 0.95  # the (1 - ci) / 2 and (1 + ci) / 2 percentiles, ci = 0.95
    lo, hi = np.percentile(r, [100.0 * alpha / 2.0, 100.0 * (1.0 - alpha / 2.0)])
    return float(lo), float(hi)


def _cases() -> list[tuple[np.ndarray, np.ndarray, int]]:
    rng = np.random.default_rng(20261218)
    out = []
    for n in (2, 3, 4, 5, 8, 9, 33, 64, 257, 1000):
        base = np.abs(rng.normal(2.0, 1.0, n))
        out.append((base * np.abs(rng.normal(0.8, 0.3, n)), base, n))  # a chain
        out.append((np.round(base * 2) / 2, np.round(base), n))  # ties and zeros
        walk = np.cumsum(rng.normal(size=n)) ** 2  # correlated from window to window
        out.append((walk, walk * 1.2 + 0.05, n))
    return out


@pytest.mark.parametrize("block", [1, 2, 3, 7])
def test_several_statistics_match_the_plain_bootstrap(block: int) -> None:
    stats = ("mean", "median", "rmse", "p90")
    for c, b, n in _cases():
        got = normalised_errors(c, b, statistics=stats, n_boot=101, seed=n, block_windows=block)
        for s, g in zip(stats, got, strict=True):
            lo, hi = _reference(c, b, s, 101, n, min(block, n))
            assert (g.ci_low, g.ci_high) == (lo, hi), (n, s, block)
            one = normalised_error(c, b, statistic=s, n_boot=101, seed=n, block_windows=block)
            assert one == g


def test_a_chain_against_itself_is_exactly_one_and_matches_the_plain_bootstrap() -> None:
    rng = np.random.default_rng(3)
    x = np.abs(rng.normal(5.0, 2.0, 500)) + 0.01
    for s in ("mean", "median"):
        r = normalised_error(x, x.copy(), statistic=s, n_boot=300, seed=1, block_windows=4)
        assert (r.ratio, r.ci_low, r.ci_high) == (1.0, 1.0, 1.0)
        assert (r.ci_low, r.ci_high) == _reference(x, x, s, 300, 1, 4)
    # zero errors: a replicate of zeros has no ratio (0 / 0); the general path drops it, and
    # with every replicate dropped there is no interval
    z = np.zeros(6)
    z[0] = 1.0
    r = normalised_error(z, z.copy(), statistic="median", n_boot=200, seed=2)
    assert (r.ci_low, r.ci_high) == _reference(z, z, "median", 200, 2, 1)
    r = normalised_error(np.zeros(6), np.zeros(6), statistic="median", n_boot=50, seed=2)
    assert np.isnan(r.ci_low) and np.isnan(r.ci_high)


@pytest.mark.parametrize("b", [2, 3, 4, 5, 6, 11])
def test_runs_to_indices_is_the_joined_runs(b: int) -> None:
    rng = np.random.default_rng(b)
    n = 97
    runs = -(-n // b)
    starts = rng.integers(0, n - b + 1, size=(5, runs), dtype=np.int64)
    want = np.array(
        [np.concatenate([np.arange(s, s + b) for s in row])[:n] for row in starts.tolist()]
    )
    np.testing.assert_array_equal(_runs_to_indices(starts, n, b), want)


def test_mean_of_ratios_only_alone() -> None:
    with pytest.raises(ConfigError, match="mean-of-ratios"):
        normalised_errors([1.0, 2.0], [1.0, 3.0], statistics=("mean", "mean-of-ratios"))
    with pytest.raises(ConfigError, match="at least one"):
        normalised_errors([1.0, 2.0], [1.0, 3.0], statistics=())
