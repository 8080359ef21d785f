"""Error statistics: the numbers behind ``tdoa report`` and ``tdoa evaluate``.

Pure NumPy; no printing. Definitions, formulas and column names are in ``docs/metrics.md``.

Conventions
-----------
- Positions and errors are ENU metres; an error is ``estimate - truth`` (ranging: measured -
  true). Per-window errors are 1-D arrays ``[M]`` over windows.
- Non-finite values (NaN, +/-inf: unsolved or diverged windows) are ignored by every statistic;
  ``count`` says how many values were used.
- Sample standard deviation uses ``ddof=1`` (NaN for fewer than two values).
- Percentiles use NumPy's default ``method="linear"`` (Hyndman & Fan 1996, type 7):
  for sorted ``x_(0..n-1)`` and ``h = (n-1) p/100``, ``Q(p) = x_(floor h) + (h - floor h)
  (x_(floor h + 1) - x_(floor h))``.
- Paired comparisons (:func:`normalised_error`, :func:`delta_vs_baseline`) use only windows where
  both errors are finite and report how many were dropped.
- Column names: ``<quantity>_<statistic>`` with the quantity carrying its unit, e.g.
  ``err_h_m_p95`` (metres) or ``err_h_m_count`` (a count); see :func:`stat_columns`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError

FloatArray = NDArray[np.float64]

#: Statistic column suffixes of :func:`summary_stats`, in their stable output order.
STAT_NAMES: tuple[str, ...] = (
    "count",
    "mean",
    "rmse",
    "std",
    "median",
    "p67",
    "p80",
    "p90",
    "p95",
    "max",
)

#: Percentiles (in %) behind the ``p..`` and ``median`` statistics.
_PERCENTILES: dict[str, float] = {
    "median": 50.0,
    "p67": 67.0,
    "p80": 80.0,
    "p90": 90.0,
    "p95": 95.0,
}

#: Keys of :func:`distribution`, in order.
DISTRIBUTION_NAMES: tuple[str, ...] = ("count", "mean", "p5", "median", "p95")

#: Keys of :func:`horizontal_accuracy` with their human labels (for table headers and docs).
HORIZONTAL_ACCURACY_LABELS: dict[str, str] = {
    "count": "windows with a finite horizontal error",
    "cep50_m": "CEP50: median horizontal error, empirical (m)",
    "drms_m": "DRMS: horizontal RMS radial error (m), not a percentile",
    "twodrms_m": "2DRMS: 2 x DRMS (m), not a percentile",
}

#: Statistics accepted by :func:`normalised_error`.
NORMALISED_STATISTICS: tuple[str, ...] = ("mean", "median", "rmse", "p90", "mean-of-ratios")

#: Keys of :func:`ranging_error_stats` (each an ``[N]`` array), in order.
RANGING_STAT_NAMES: tuple[str, ...] = (
    "count",
    "bias_m",
    "std_m",
    "rmse_m",
    "count_claimed",
    "claimed_sigma_m",
    "std_over_claimed",
    "chi2_mean",
)

#: Upper bound on the number of elements of one bootstrap resampling block (``rows x n``):
#: 2^21 int64 indices are 16 MiB, plus two gathered float64 blocks of the same size.
_BOOT_BLOCK_ELEMENTS = 1 << 21

#: Longest run (windows) for which :func:`_runs_to_indices` fills the index matrix phase by
#: phase; longer runs use one broadcast sum (measured faster above about 4, docs/benchmarks.md).
_PHASE_FILL_MAX_RUN = 4

#: :func:`normalised_errors` takes a chain compared with itself (the same values) to have
#: every replicate ratio exactly 1 when all values lie in ``[_SELF_MIN, _SELF_MAX]``: then no
#: resampled mean, RMS or percentile can be 0, overflow or underflow, and ``x / x == 1`` in
#: IEEE arithmetic.
_SELF_MIN, _SELF_MAX = 1e-100, 1e100


# --------------------------------------------------------------------------------------------
# helpers


def _finite_1d(x: ArrayLike, name: str) -> FloatArray:
    """``x`` flattened to float64 with non-finite values removed."""
    try:
        a = np.asarray(x, dtype=np.float64).ravel()
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name} must be an array of numbers") from err
    return a[np.isfinite(a)]


def _as_float(x: ArrayLike, name: str) -> FloatArray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name} must be an array of numbers") from err


def _safe_div(num: FloatArray, den: FloatArray) -> FloatArray:
    """``num / den`` with NaN where ``den`` is 0 or non-finite (no warnings)."""
    num_b, den_b = np.broadcast_arrays(np.asarray(num, np.float64), np.asarray(den, np.float64))
    out = np.full(num_b.shape, np.nan)
    ok = np.isfinite(den_b) & (den_b != 0)
    np.divide(num_b, den_b, out=out, where=ok)
    return out


def _paired(chain_err: ArrayLike, base_err: ArrayLike) -> tuple[FloatArray, FloatArray, int]:
    """Keep the windows where both errors are finite: ``(chain, base, n_dropped)``."""
    c = _as_float(chain_err, "chain_err")
    b = _as_float(base_err, "base_err")
    if c.shape != b.shape:
        raise ConfigError(
            f"chain_err and base_err must have the same shape (one error per window), "
            f"got {c.shape} and {b.shape}"
        )
    c = c.ravel()
    b = b.ravel()
    both = np.isfinite(c) & np.isfinite(b)
    return c[both], b[both], int(c.size - np.count_nonzero(both))


# --------------------------------------------------------------------------------------------
# per-window position errors and their statistics


def summary_stats(x: ArrayLike) -> dict[str, float]:
    """Summary statistics of the finite values of ``x`` (flattened), keys in :data:`STAT_NAMES`.

    ``count`` (int) is the number of finite values; ``mean``; ``rmse = sqrt(mean(x^2))``;
    ``std`` the sample standard deviation with ``ddof=1`` (NaN when ``count < 2``); ``median``,
    ``p67``, ``p80``, ``p90``, ``p95`` percentiles with NumPy's ``linear`` method (Hyndman-Fan
    type 7); ``max``. With no finite values every statistic is NaN and ``count`` is 0.
    Units are those of ``x``.
    """
    v = _finite_1d(x, "x")
    n = int(v.size)
    out: dict[str, float] = dict.fromkeys(STAT_NAMES, float("nan"))
    out["count"] = n
    if n == 0:
        return out
    out["mean"] = float(np.mean(v))
    out["rmse"] = float(np.sqrt(np.mean(v * v)))
    out["std"] = float(np.std(v, ddof=1)) if n > 1 else float("nan")
    pct = np.percentile(v, list(_PERCENTILES.values()))
    for key, val in zip(_PERCENTILES, pct, strict=True):
        out[key] = float(val)
    out["max"] = float(np.max(v))
    return out


def stat_columns(quantity: str, x: ArrayLike) -> dict[str, float]:
    """:func:`summary_stats` of ``x`` as table columns ``<quantity>_<statistic>``.

    ``quantity`` carries the unit (``"err_h_m"``), so ``err_h_m_p95`` is in metres and
    ``err_h_m_count`` is a count. Columns come in :data:`STAT_NAMES` order.
    """
    return {f"{quantity}_{k}": v for k, v in summary_stats(x).items()}


def horizontal_accuracy(err_e: ArrayLike, err_n: ArrayLike) -> dict[str, float]:
    """Horizontal accuracy measures from East and North errors (metres, ``[M]`` each).

    Only windows with both components finite are used (``count``).

    - ``cep50_m``: the empirical median of ``r = sqrt(e^2 + n^2)`` (linear percentile method);
      no distributional assumption.
    - ``drms_m``: the horizontal RMS radial error, ``sqrt(mean(e^2 + n^2))``.
    - ``twodrms_m``: ``2 * drms_m``.

    DRMS and 2DRMS are RMS-based scales, **not** percentiles: the fraction of fixes inside
    2DRMS depends on the error distribution (about 95-98 % for Gaussian errors). Labels in
    :data:`HORIZONTAL_ACCURACY_LABELS`.
    """
    e = _as_float(err_e, "err_e").ravel()
    n = _as_float(err_n, "err_n").ravel()
    if e.shape != n.shape:
        raise ConfigError(f"err_e and err_n must have the same shape, got {e.shape} and {n.shape}")
    ok = np.isfinite(e) & np.isfinite(n)
    r2 = e[ok] ** 2 + n[ok] ** 2
    cnt = int(r2.size)
    if cnt == 0:
        return {
            "count": 0,
            "cep50_m": float("nan"),
            "drms_m": float("nan"),
            "twodrms_m": float("nan"),
        }
    drms = float(np.sqrt(np.mean(r2)))
    return {
        "count": cnt,
        "cep50_m": float(np.percentile(np.sqrt(r2), 50.0)),
        "drms_m": drms,
        "twodrms_m": 2.0 * drms,
    }


def distribution(x: ArrayLike) -> dict[str, float]:
    """Summarise the distribution of the finite values of ``x`` in a few numbers.

    ``x`` is e.g. SNR in dB, RSRP in dBm or timing-quality sigma in metres. The summary is
    ``count`` (int), ``mean``, ``p5``, ``median``, ``p95``
    (linear percentile method). Units are those of ``x``; all NaN when ``count`` is 0.
    """
    v = _finite_1d(x, "x")
    n = int(v.size)
    if n == 0:
        out: dict[str, float] = dict.fromkeys(DISTRIBUTION_NAMES, float("nan"))
        out["count"] = 0
        return out
    p5, med, p95 = (float(q) for q in np.percentile(v, [5.0, 50.0, 95.0]))
    return {"count": n, "mean": float(np.mean(v)), "p5": p5, "median": med, "p95": p95}


# --------------------------------------------------------------------------------------------
# comparison against a baseline chain (the paper's normalised error, Fig. 3)


@dataclass(frozen=True)
class NormalisedError:
    """A chain's error relative to a baseline over the same windows, with a bootstrap CI.

    ``ratio`` is ``stat(chain) / stat(base)`` (or the mean of per-window ratios for
    ``statistic="mean-of-ratios"``); ``ci_low``/``ci_high`` the two-sided percentile-bootstrap
    interval; ``n`` the paired windows used; ``n_dropped`` windows left out (an error not finite
    in either chain, or a zero baseline error for ``mean-of-ratios``); ``block_windows`` the
    block length of the bootstrap (1: i.i.d. windows).
    """

    ratio: float
    ci_low: float
    ci_high: float
    n: int
    statistic: str
    method: str
    n_dropped: int = 0
    block_windows: int = 1

    def as_dict(self) -> dict[str, float | int | str]:
        """Return the fields as a flat dict (for table rows and JSON)."""
        return asdict(self)


def _stat_rows(x: FloatArray, statistic: str) -> FloatArray:
    """Return the statistic of each row of ``x`` (``[R, n]`` -> ``[R]``).

    ``mean-of-ratios`` is a mean of the per-window ratios already in ``x``.
    """
    if statistic in ("mean", "mean-of-ratios"):
        return np.asarray(np.mean(x, axis=-1), dtype=np.float64)
    if statistic == "rmse":
        return np.asarray(np.sqrt(np.mean(x * x, axis=-1)), dtype=np.float64)
    if statistic == "median":
        return np.asarray(np.percentile(x, 50.0, axis=-1), dtype=np.float64)
    if statistic == "p90":
        return np.asarray(np.percentile(x, 90.0, axis=-1), dtype=np.float64)
    raise ConfigError(  # pragma: no cover - validated by the caller
        f"statistic must be one of {', '.join(NORMALISED_STATISTICS)}, got {statistic!r}"
    )


def bootstrap_index_blocks(
    rng: np.random.Generator, n: int, n_boot: int, block_windows: int = 1
) -> Iterator[NDArray[np.int64]]:
    """Yield the resampling matrix ``[n_boot, n]`` of window indices (drawn with replacement).

    It comes in row blocks of at most ``_BOOT_BLOCK_ELEMENTS`` elements, so memory stays bounded.

    ``block_windows = 1``: i.i.d. indices. ``block_windows = b > 1``: the moving-block bootstrap
    (Kuensch 1989): each row joins ``ceil(n / b)`` runs of ``b`` consecutive indices, each run
    starting uniformly in ``0..n-b``, cut to ``n``; the correlation of neighbouring windows is
    kept inside a run. The row block size depends only on ``n``, so a given ``(seed, n, n_boot,
    block_windows)`` always yields the same indices.
    """
    b = max(1, min(int(block_windows), max(n, 1)))
    rows = max(1, _BOOT_BLOCK_ELEMENTS // max(n, 1))
    done = 0
    while done < n_boot:
        r = min(rows, n_boot - done)
        if b == 1:
            yield rng.integers(0, n, size=(r, n), dtype=np.int64)
        else:
            runs = -(-n // b)
            starts = rng.integers(0, n - b + 1, size=(r, runs), dtype=np.int64)
            yield _runs_to_indices(starts, n, b)
        done += r


def _runs_to_indices(starts: NDArray[np.int64], n: int, b: int) -> NDArray[np.int64]:
    """Join runs of ``b`` consecutive indices from ``starts`` ``[R, runs]`` into ``[R, n]``.

    Row ``i`` is ``starts[i, 0], starts[i, 0] + 1, ..., starts[i, 1], ...`` cut to ``n``. For
    short runs the matrix is filled one phase ``j`` of the run at a time (every ``b``-th
    column is ``starts + j``), which is faster than the broadcast sum with a last axis of
    length ``b``; the indices are the same either way.
    """
    r, runs = starts.shape
    if b > _PHASE_FILL_MAX_RUN:
        idx = starts[:, :, None] + np.arange(b, dtype=np.int64)[None, None, :]
        return np.ascontiguousarray(idx.reshape(r, runs * b)[:, :n])
    out = np.empty((r, n), dtype=np.int64)
    for j in range(b):
        np.add(starts[:, : len(range(j, n, b))], j, out=out[:, j::b])
    return out


def block_length_politis_white(x: ArrayLike) -> int:
    """Automatic block length (windows) of the moving-block bootstrap for the series ``x``.

    Politis & White (2004), "Automatic block-length selection for the dependent bootstrap",
    Econometric Reviews 23(1), with the correction of Patton, Politis & White (2009), 28(4):
    ``b = (2 G^2 / D)^(1/3) n^(1/3)``, ``G = sum_k lambda(k/M) |k| R(k)``, ``D = (4/3) (sum_k
    lambda(k/M) R(k))^2`` over ``|k| <= M``, with ``R(k)`` the sample autocovariance,
    ``lambda`` the flat-top lag window (1 up to 1/2, then linear to 0 at 1) and ``M = 2 m``,
    where ``m`` is the smallest lag after which ``K = max(5, sqrt(log10 n))`` consecutive
    autocorrelations are all below ``2 sqrt(log10(n) / n)`` in magnitude. Rounded up, within
    ``1 .. ceil(min(3 sqrt(n), n / 3))``; 1 (i.i.d.) for fewer than 8 values or no spread.
    Non-finite values are dropped first (the series keeps its order).
    """
    v = _finite_1d(x, "x")
    n = int(v.size)
    if n < 8:
        return 1
    d = v - np.mean(v)
    r0 = float(np.add.reduce(d * d)) / n
    if not r0 > 0:
        return 1
    max_lag = min(n - 1, int(np.ceil(min(3.0 * np.sqrt(n), n / 3.0))) * 2 + 10)
    # numpy's own (pairwise) sums, not BLAS dot: BLAS splits a long dot product over its
    # threads, which costs more than the product here and makes the sum's rounding depend on
    # the number of cores (docs/benchmarks.md)
    acov = np.array(
        [float(np.add.reduce(d[: n - k] * d[k:])) / n for k in range(max_lag + 1)]
    )
    rho = acov / r0
    kn = max(5, int(np.ceil(np.sqrt(np.log10(n)))))
    crit = 2.0 * np.sqrt(np.log10(n) / n)
    small = np.abs(rho[1:]) < crit  # small[k - 1]: lag k
    m = max_lag
    for lag in range(1, max_lag - kn + 2):
        if small[lag - 1 : lag - 1 + kn].all():
            m = lag - 1
            break
    big_m = min(2 * max(m, 1), max_lag)
    k = np.arange(-big_m, big_m + 1)
    t = np.abs(k) / big_m
    lam = np.where(t <= 0.5, 1.0, np.where(t <= 1.0, 2.0 * (1.0 - t), 0.0))
    r = acov[np.abs(k)]
    g = float(np.sum(lam * np.abs(k) * r))
    g0 = float(np.sum(lam * r))
    b_max = int(np.ceil(min(3.0 * np.sqrt(n), n / 3.0)))
    if not g0 > 0:
        return 1
    b = (2.0 * g * g / ((4.0 / 3.0) * g0 * g0)) ** (1.0 / 3.0) * n ** (1.0 / 3.0)
    return int(max(1, min(int(np.ceil(b)), b_max)))


def normalised_error(
    chain_err: ArrayLike,
    base_err: ArrayLike,
    *,
    statistic: str = "mean",
    n_boot: int = 2000,
    ci: float = 0.95,
    seed: int | None = 0,
    block_windows: int | str = 1,
) -> NormalisedError:
    """Compute the normalised error of a filter chain against a baseline (paper Fig. 3).

    The ratio comes with a paired percentile-bootstrap confidence interval.

    Parameters
    ----------
    chain_err, base_err : array_like
        Per-window error magnitudes (metres, >= 0, e.g. ``err_3d_m``) of the chain and of the
        baseline (the paper: no denoising, ``latest``), same shape ``[M]``, same windows in the same
        order. Windows where either is not finite are dropped (``n_dropped``).
    statistic : str
        ``"mean"`` (default; the paper's metric: mean error of the chain / mean error of the
        baseline), ``"median"``, ``"rmse"``, ``"p90"`` (ratio of that statistic), or
        ``"mean-of-ratios"`` (the per-window ratio ``chain_i / base_i`` averaged; windows with
        ``base_i == 0`` are dropped). Percentiles use the linear method.
    n_boot : int
        Bootstrap replicates, integer >= 0 (default 2000). 0 gives no interval (NaN bounds).
    ci : float
        Two-sided confidence level in (0, 1) (default 0.95).
    seed : int or None
        Seed of ``numpy.random.default_rng`` (default 0; ``None`` draws fresh entropy). The same
        inputs and seed give the same interval.
    block_windows : int or "auto"
        1 (default): i.i.d. paired bootstrap. An integer ``b > 1``: the paired moving-block
        bootstrap with runs of ``b`` consecutive windows (:func:`bootstrap_index_blocks`), for
        errors correlated from window to window. ``"auto"``: ``b`` from
        :func:`block_length_politis_white` of the ratio's influence series ``chain_i - ratio * base_i``
        (the linearisation of a ratio of means), in window order.

    Returns
    -------
    NormalisedError
        The ratio, its interval and how it was computed.

    Notes
    -----
    Paired bootstrap: each replicate draws ``n`` window indices with replacement and applies the
    *same* indices to both chains, so the interval reflects the per-window correlation between
    chain and baseline (a chain that is exactly ``0.5 x`` the baseline has the interval
    ``[0.5, 0.5]``). The interval bounds are the ``(1-ci)/2`` and ``(1+ci)/2`` percentiles
    (linear method) of the replicate ratios (Efron's percentile method). Replicates whose
    baseline statistic is 0 are undefined and left out. Fully vectorised; the resampling
    matrix is processed in blocks of at most 2^21 elements. Several statistics of the same
    pair of chains: :func:`normalised_errors` (one set of draws for all).
    """
    (out,) = normalised_errors(
        chain_err,
        base_err,
        statistics=(statistic,),
        n_boot=n_boot,
        ci=ci,
        seed=seed,
        block_windows=block_windows,
    )
    return out


def normalised_errors(
    chain_err: ArrayLike,
    base_err: ArrayLike,
    *,
    statistics: Sequence[str] = ("mean",),
    n_boot: int = 2000,
    ci: float = 0.95,
    seed: int | None = 0,
    block_windows: int | str = 1,
) -> tuple[NormalisedError, ...]:
    """Compute :func:`normalised_error` for several statistics from one set of bootstrap draws.

    Parameters
    ----------
    chain_err, base_err : array_like
        As in :func:`normalised_error`.
    statistics : sequence of str
        Statistics of :data:`NORMALISED_STATISTICS`; ``"mean-of-ratios"`` only alone (it drops
        other windows). One result per statistic, in this order.
    n_boot, ci, seed, block_windows : int, float, int or None, int or str
        As in :func:`normalised_error`; ``"auto"`` gives every statistic the block length of
        the influence series of the ratio of means.

    Returns
    -------
    tuple of NormalisedError
        Each result is the one :func:`normalised_error` gives for that statistic with the same
        arguments, bit for bit: the draws depend only on ``(seed, n, n_boot, block)``, so one
        draw serves every statistic.

    Notes
    -----
    Computed once per row block of the resampling matrix: the gathered errors of both chains;
    the means and RMS from them (numpy's row sums, in the same order as before); the medians
    by one selection (``numpy.partition`` at the lower middle, the next order statistic as the
    minimum of the upper part) instead of ``numpy.percentile``'s two-point partition, the two
    order statistics then interpolated by ``numpy.percentile`` itself, so the value is the
    same. A chain compared with itself (``chain_err`` equal to ``base_err`` value for value,
    every value in ``[1e-100, 1e100]``) has every replicate ratio exactly 1: it is not
    resampled (``docs/metrics.md``).
    """
    stats = tuple(statistics)
    if not stats:
        raise ConfigError("statistics must name at least one statistic")
    for statistic in stats:
        if statistic not in NORMALISED_STATISTICS:
            raise ConfigError(
                f"statistic must be one of {', '.join(NORMALISED_STATISTICS)}, "
                f"got {statistic!r}"
            )
    if "mean-of-ratios" in stats and len(stats) > 1:
        raise ConfigError("statistic 'mean-of-ratios' cannot be computed with other statistics")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int | np.integer) or n_boot < 0:
        raise ConfigError(f"n_boot must be an integer >= 0, got {n_boot!r}")
    n_boot = int(n_boot)
    if not (isinstance(ci, int | float | np.floating) and 0.0 < float(ci) < 1.0):
        raise ConfigError(f"ci must be in (0, 1), got {ci!r}")
    c, b, dropped = _paired(chain_err, base_err)
    if np.any(c < 0) or np.any(b < 0):
        raise ConfigError(
            "chain_err and base_err must be error magnitudes >= 0 (e.g. err_h_m, err_3d_m), "
            "got negative values"
        )
    of_ratios = stats == ("mean-of-ratios",)
    if of_ratios:
        pos = b > 0
        dropped += int(np.count_nonzero(~pos))
        c, b = c[pos], b[pos]
    auto = isinstance(block_windows, str)
    if auto and block_windows != "auto":
        raise ConfigError(f"block_windows must be an integer >= 1 or 'auto', got {block_windows!r}")
    if not auto and (
        isinstance(block_windows, bool)
        or not isinstance(block_windows, int | np.integer)
        or int(block_windows) < 1
    ):
        raise ConfigError(f"block_windows must be an integer >= 1 or 'auto', got {block_windows!r}")
    n = int(c.size)
    nan = float("nan")
    if n == 0:
        method = (
            "no interval (n_boot=0)"
            if n_boot == 0
            else f"paired bootstrap, percentile, n_boot={n_boot}, ci={float(ci):g}"
        )
        return tuple(NormalisedError(nan, nan, nan, 0, s, method, dropped) for s in stats)

    r = c / b if of_ratios else c
    if of_ratios:
        ratios = [float(np.mean(r))]
    else:
        ratios = [float(_safe_div(_stat_rows(c, s), _stat_rows(b, s))) for s in stats]
    if auto:
        mean_ratio = float(_safe_div(np.asarray(np.mean(c)), np.asarray(np.mean(b))))
        infl = r if of_ratios else c - (mean_ratio if np.isfinite(mean_ratio) else 0.0) * b
        blk = block_length_politis_white(infl)
    else:
        blk = max(1, min(int(block_windows), n))
    kind = "paired bootstrap" if blk == 1 else f"paired moving-block bootstrap, block={blk}"
    method = f"{kind}, percentile, n_boot={n_boot}, ci={float(ci):g}"
    if n_boot == 0:
        return tuple(
            NormalisedError(ratio, nan, nan, n, s, "no interval (n_boot=0)", dropped, blk)
            for ratio, s in zip(ratios, stats, strict=True)
        )

    if _all_ones(c, b, n):
        reps_all = [np.ones(n_boot) for _ in stats]
    else:
        reps_all = _replicates(c, b, r, stats, n_boot, blk, seed, of_ratios)
    alpha = 1.0 - float(ci)
    out = []
    for ratio, s, all_reps in zip(ratios, stats, reps_all, strict=True):
        reps = all_reps[np.isfinite(all_reps)]
        if reps.size == 0:
            out.append(NormalisedError(ratio, nan, nan, n, s, method, dropped, blk))
            continue
        lo, hi = np.percentile(reps, [100.0 * alpha / 2.0, 100.0 * (1.0 - alpha / 2.0)])
        out.append(NormalisedError(ratio, float(lo), float(hi), n, s, method, dropped, blk))
    return tuple(out)


def _all_ones(c: FloatArray, b: FloatArray, n: int) -> bool:
    """Tell whether every replicate ratio is exactly 1: the chain is the baseline itself.

    The same values, all in ``[_SELF_MIN, _SELF_MAX]``: a replicate's statistic (a mean, RMS or
    percentile of at most ``n`` resampled values) is then the same finite, non-zero number for
    both chains, and their quotient is 1 in IEEE arithmetic.
    """
    return (
        n < (1 << 40)
        and bool(np.array_equal(c, b))
        and float(np.min(c)) >= _SELF_MIN
        and float(np.max(c)) <= _SELF_MAX
    )


#: Order in which :func:`_replicates` computes the statistics of one gathered block: the
#: sums first (they depend on the order of the values), the median last (it partitions the
#: gathered values in place).
_STAT_ORDER = {"mean": 0, "rmse": 1, "p90": 2, "median": 3, "mean-of-ratios": 0}


def _replicates(
    c: FloatArray,
    b: FloatArray,
    r: FloatArray,
    stats: tuple[str, ...],
    n_boot: int,
    blk: int,
    seed: int | None,
    of_ratios: bool,
) -> list[FloatArray]:
    """Return the bootstrap replicate ratios ``[n_boot]`` of each statistic (same draws)."""
    n = int(c.size)
    rng = np.random.default_rng(seed)
    reps = [np.empty(n_boot) for _ in stats]
    order = sorted(range(len(stats)), key=lambda i: _STAT_ORDER[stats[i]])
    at = 0
    for idx in bootstrap_index_blocks(rng, n, n_boot, blk):
        if of_ratios:
            rep = _stat_rows(r[idx], "mean-of-ratios")
            reps[0][at : at + rep.size] = rep
            at += rep.size
            continue
        xc, xb = c[idx], b[idx]
        for i in order:
            s = stats[i]
            if s == "median":
                rep = _safe_div(_median_rows_inplace(xc), _median_rows_inplace(xb))
            else:
                rep = _safe_div(_stat_rows(xc, s), _stat_rows(xb, s))
            reps[i][at : at + rep.size] = rep
        at += idx.shape[0]
    return reps


def _median_rows_inplace(x: FloatArray) -> FloatArray:
    """Return ``numpy.percentile(x, 50, axis=-1)`` of finite ``x`` ``[R, n]``, bit for bit.

    ``x`` is partitioned in place at the lower middle ``k = (n - 1) // 2``; the order statistic
    ``k + 1`` is the minimum of the part above it. ``numpy.percentile`` of the pair, at the same
    interpolation weight (0.5 for even ``n``, 0 for odd), gives the median from those two
    values exactly as it would from the whole row.
    """
    n = x.shape[-1]
    if n < 2:
        return np.asarray(np.percentile(x, 50.0, axis=-1), dtype=np.float64)
    k = (n - 1) // 2
    x.partition(k, axis=-1)
    pair = np.stack([x[:, k], x[:, k + 1 :].min(axis=-1)], axis=-1)
    return np.asarray(np.percentile(pair, 50.0 if n % 2 == 0 else 0.0, axis=-1), dtype=np.float64)


def delta_vs_baseline(chain_err: ArrayLike, base_err: ArrayLike) -> dict[str, float]:
    """Change of the mean, RMSE and p90 of the error against a baseline, over paired windows.

    ``chain_err``, ``base_err``: per-window errors in metres, same shape ``[M]``; only windows
    where both are finite are used (``count``; ``n_dropped`` the rest).

    Returns ``count``, ``n_dropped`` and, for each ``s`` in ``mean``, ``rmse``, ``p90``:
    ``<s>_chain_m``, ``<s>_base_m``, ``delta_<s>_m = chain - base`` (negative = the chain is
    better) and ``delta_<s>_pct = 100 (chain - base) / base`` (NaN when the baseline is 0).
    """
    c, b, dropped = _paired(chain_err, base_err)
    out: dict[str, float] = {"count": int(c.size), "n_dropped": dropped}
    sc, sb = summary_stats(c), summary_stats(b)
    for s in ("mean", "rmse", "p90"):
        vc, vb = sc[s], sb[s]
        out[f"{s}_chain_m"] = vc
        out[f"{s}_base_m"] = vb
        out[f"delta_{s}_m"] = vc - vb
        out[f"delta_{s}_pct"] = float(_safe_div(np.asarray(100.0 * (vc - vb)), np.asarray(vb)))
    return out


# --------------------------------------------------------------------------------------------
# ranging (per-gNB measurement) errors against the claimed quality


def ranging_error_stats(
    err_m: ArrayLike, claimed_var_m2: ArrayLike, valid: ArrayLike
) -> dict[str, FloatArray]:
    """Per-gNB statistics of ranging errors and of how well the claimed variance fits them.

    Parameters
    ----------
    err_m:
        Ranging errors ``measured - true`` in metres (a range for TOA, a range difference
        ``d_n - d_ref`` for RSTD), shape ``[M, N]``; any shape ``[..., N]`` works (the leading
        axes, e.g. ``[B, K]``, are pooled). The last axis is the gNB.
    claimed_var_m2:
        The variance each measurement claims (m^2, from :mod:`tdoa_cli.model.quality`), same shape.
    valid:
        Boolean mask, same shape: entries used.

    Returns
    -------
    Each an ``[N]`` array (keys in :data:`RANGING_STAT_NAMES`):

    - ``count``: valid entries with a finite error;
    - ``bias_m`` (mean error), ``std_m`` (``ddof=1``), ``rmse_m`` over those entries;
    - ``count_claimed``: the subset that also has a finite claimed variance > 0;
    - ``claimed_sigma_m = sqrt(mean(var))``: the RMS of the claimed sigmas;
    - ``std_over_claimed = std_m / claimed_sigma_m`` (1 for a calibrated quality report; bias
      excluded);
    - ``chi2_mean = mean(err^2 / var)``: normalised squared error per measurement (1 for an
      unbiased, calibrated report; bias included).

    Statistics of an empty column are NaN (``std_m`` needs two entries).
    """
    e = _as_float(err_m, "err_m")
    v = _as_float(claimed_var_m2, "claimed_var_m2")
    ok = np.asarray(valid, dtype=bool)
    if e.ndim < 1 or e.shape != v.shape or e.shape != ok.shape:
        raise ConfigError(
            f"err_m, claimed_var_m2 and valid must have the same shape [M, N], got {e.shape}, "
            f"{v.shape} and {ok.shape}"
        )
    n_cols = e.shape[-1]
    e = e.reshape(-1, n_cols)
    v = v.reshape(-1, n_cols)
    ok = ok.reshape(-1, n_cols)

    m_err = ok & np.isfinite(e)
    cnt = m_err.sum(axis=0)
    e0 = np.where(m_err, e, 0.0)
    bias = _safe_div(e0.sum(axis=0), cnt.astype(np.float64))
    dev = np.where(m_err, e - bias[None, :], 0.0)
    std = np.sqrt(_safe_div((dev * dev).sum(axis=0), (cnt - 1).astype(np.float64)))
    std = np.where(cnt > 1, std, np.nan)
    rmse = np.sqrt(_safe_div((e0 * e0).sum(axis=0), cnt.astype(np.float64)))

    m_cl = m_err & np.isfinite(v) & (v > 0)
    cnt_cl = m_cl.sum(axis=0)
    v0 = np.where(m_cl, v, 1.0)
    claimed_sigma = np.sqrt(
        _safe_div(np.where(m_cl, v, 0.0).sum(axis=0), cnt_cl.astype(np.float64))
    )
    chi2 = _safe_div(np.where(m_cl, e0 * e0 / v0, 0.0).sum(axis=0), cnt_cl.astype(np.float64))
    return {
        "count": cnt.astype(np.int64),
        "bias_m": bias,
        "std_m": std,
        "rmse_m": rmse,
        "count_claimed": cnt_cl.astype(np.int64),
        "claimed_sigma_m": claimed_sigma,
        "std_over_claimed": _safe_div(std, claimed_sigma),
        "chi2_mean": chi2,
    }


# --------------------------------------------------------------------------------------------
# aggregation over batches


class ErrorAccumulator:
    """Collects per-window error arrays batch by batch and concatenates them on demand.

    Errors are one float per window and column (``err_h_m`` of chain ``ages``, ...), so keeping
    them all is cheap (8 bytes per window and column: 10^6 windows x 10 columns = 80 MB) and
    makes every statistic exact, percentiles and paired bootstrap included. Memory grows with the
    number of windows; nothing else is kept. Keys keep their first-insertion order.

    >>> acc = ErrorAccumulator()
    >>> acc.add("latest/err_h_m", [1.0, 2.0]); acc.add("latest/err_h_m", [3.0])
    >>> acc.values("latest/err_h_m").tolist()
    [1.0, 2.0, 3.0]
    """

    def __init__(self) -> None:
        self._chunks: dict[str, list[FloatArray]] = {}

    def add(self, key: str, values: ArrayLike) -> None:
        """Append the per-window values (flattened to 1-D float64) of one batch under ``key``."""
        arr = np.array(values, dtype=np.float64, copy=True).ravel()
        self._chunks.setdefault(key, []).append(arr)

    def add_many(self, columns: Mapping[str, ArrayLike], *, prefix: str = "") -> None:
        """Add each column (e.g. the output of :func:`position_errors`) under ``prefix + name``.

        Each column goes through :meth:`add`.
        """
        for name, values in columns.items():
            self.add(prefix + name, values)

    def keys(self) -> list[str]:
        """Return the keys collected so far, in insertion order."""
        return list(self._chunks)

    def __contains__(self, key: object) -> bool:
        return key in self._chunks

    def values(self, key: str) -> FloatArray:
        """All values collected under ``key``, in insertion order (``[M_total]``)."""
        if key not in self._chunks:
            raise KeyError(key)
        parts = self._chunks[key]
        if len(parts) != 1:
            joined = np.concatenate(parts) if parts else np.empty(0)
            self._chunks[key] = [joined]
        return self._chunks[key][0]

    def count(self, key: str) -> int:
        """Return the number of values (finite or not) collected under ``key``."""
        return int(sum(p.size for p in self._chunks.get(key, [])))

    def summary(self, key: str) -> dict[str, float]:
        """:func:`summary_stats` of the values under ``key``."""
        return summary_stats(self.values(key))
