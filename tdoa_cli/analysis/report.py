"""``tdoa report``: error statistics of every filter chain in annotated logs, and gNB statistics.

The gNB statistics are measurement-level, per gNB. One streaming pass per input; per-window numbers
are kept (a few floats per window and chain), measurements are reduced per batch.

Definitions: ``docs/metrics.md``.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from array import array
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Schema
from numpy.typing import NDArray

from tdoa_cli import __version__
from tdoa_cli.analysis.cluster import map_files
from tdoa_cli.analysis.metrics import (
    STAT_NAMES,
    delta_vs_baseline,
    horizontal_accuracy,
    normalised_errors,
    summary_stats,
)
from tdoa_cli.errors import ConfigError, LogFormatError, TdoaError
from tdoa_cli.estimation.pipeline import BASELINE_ID
from tdoa_cli.io.jsonenc import decode_message, relaxed_gc
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.schema import (
    POSITION_ESTIMATE,
    TOPIC_ESTIMATE_PREFIX,
    estimate_time_ns,
    range_error,
)
from tdoa_cli.io.stream import LogSummary, ProgressFn, file_progress, read_segments
from tdoa_cli.model.batch import (
    SOLVED_STATUSES,
    STATUS_NAMES,
    Deployment,
    WindowBatch,
    corrected_ranges_m,
)
from tdoa_cli.model.quality import measurement_variance_m2

ERR_KEYS: tuple[str, ...] = ("err_h_m", "err_v_m", "err_3d_m")
_ENU_ERR_KEYS: tuple[str, ...] = ("err_e_m", "err_n_m", "err_u_m")
_REAL = frozenset({int, float})
STATUS_SOLVED = tuple(STATUS_NAMES[s] for s in SOLVED_STATUSES)
GROUPINGS: tuple[str, ...] = ("chain", "gnb", "scenario")


def _floats() -> array[float]:
    return array("d")


@dataclass
class ChainData:
    """Per-window numbers of one chain, in compact arrays.

    8 bytes a value, not a Python float object each: a long log's report stays small.
    """

    chain_id: str
    label: str = ""
    window_id: array[int] = field(default_factory=lambda: array("q"))
    solved: array[int] = field(default_factory=lambda: array("b"))
    err: dict[str, array[float]] = field(default_factory=lambda: defaultdict(_floats))
    residual_rms_m: array[float] = field(default_factory=_floats)
    sigma_3d_m: array[float] = field(default_factory=_floats)
    sigma_h_m: array[float] = field(default_factory=_floats)
    peb_m: array[float] = field(default_factory=_floats)
    peb_window_m: array[float] = field(default_factory=_floats)
    #: posterior CRB of the tracking problem (track and smooth chains; NaN elsewhere)
    pcrb_m: array[float] = field(default_factory=_floats)
    #: normalised estimation error squared ``e^T C^-1 e`` of the published covariance (NaN:
    #: unknown covariance or no truth)
    nees: array[float] = field(default_factory=_floats)
    #: the covariances (row-major lists, None: absent) of the windows read since the last
    #: :meth:`flush`, whose sigmas and NEES are computed there, one batch at a time
    pending_cov: list[Any] = field(default_factory=list)

    def flush(self) -> None:
        """Compute the sigmas and the NEES of the pending windows (vectorised over them).

        A covariance counts when it is 9 finite JSON numbers; the NEES also needs the window's
        ENU error and a positive definite (symmetrised) covariance, else it is NaN.
        """
        m = len(self.pending_cov)
        if not m:
            return
        cov = np.full((m, 9), np.nan)
        for i, c in enumerate(self.pending_cov):
            if type(c) is list and len(c) == 9 and set(map(type, c)) <= _REAL:
                cov[i] = c
        self.pending_cov = []
        ok = np.isfinite(cov).all(axis=1)
        with np.errstate(invalid="ignore", over="ignore"):  # the rows not ok are dropped
            s3 = np.sqrt(np.maximum(cov[:, 0] + cov[:, 4] + cov[:, 8], 0.0))
            sh = np.sqrt(np.maximum(cov[:, 0] + cov[:, 4], 0.0))
        self.sigma_3d_m.extend(np.where(ok, s3, np.nan).tolist())
        self.sigma_h_m.extend(np.where(ok, sh, np.nan).tolist())
        err = np.stack(
            [np.frombuffer(self.err[k], dtype=np.float64)[-m:] for k in _ENU_ERR_KEYS], axis=1
        )
        self.nees.extend(nees_batch(cov.reshape(m, 3, 3), err, ok).tolist())

    def arrays(self) -> dict[str, NDArray[np.float64]]:
        """Return the per-window numbers as float64 arrays ``[W]``, in window-id order."""
        self.flush()
        wid = (
            np.frombuffer(self.window_id, dtype=np.int64)
            if self.window_id
            else np.zeros(0, np.int64)
        )
        order = np.argsort(wid, kind="stable")

        def f(a: array[Any]) -> NDArray[np.float64]:
            return np.asarray(np.array(a, dtype=np.float64)[order], dtype=np.float64)

        out = {k: f(v) for k, v in self.err.items()}
        out["window_id"] = wid[order].astype(np.float64)
        out["solved"] = f(self.solved)
        out["residual_rms_m"] = f(self.residual_rms_m)
        out["sigma_3d_m"] = f(self.sigma_3d_m)
        out["sigma_h_m"] = f(self.sigma_h_m)
        out["peb_m"] = f(self.peb_m)
        out["peb_window_m"] = f(self.peb_window_m)
        out["pcrb_m"] = f(self.pcrb_m)
        out["nees"] = f(self.nees)
        return out


class _Moments:
    """Count, mean and sum of squared deviations per column, merged batch by batch.

    Chan et al.'s parallel update: no cancellation when the mean is large beside the spread.
    """

    def __init__(self) -> None:
        self.n: NDArray[np.float64] | None = None
        self.mean: NDArray[np.float64] | None = None
        self.m2: NDArray[np.float64] | None = None

    def add(self, x: NDArray[np.float64], use: NDArray[np.bool_]) -> None:
        """Columns of ``x`` ``[M, N]`` where ``use``."""
        nb = use.sum(axis=0).astype(np.float64)
        xs = np.where(use, x, 0.0)
        mb = np.divide(xs.sum(axis=0), nb, out=np.zeros_like(nb), where=nb > 0)
        m2b = np.where(use, (x - mb) ** 2, 0.0).sum(axis=0)
        if self.n is None or self.mean is None or self.m2 is None:
            self.n, self.mean, self.m2 = nb, mb, m2b
            return
        n = self.n + nb
        delta = mb - self.mean
        frac = np.divide(nb, n, out=np.zeros_like(n), where=n > 0)
        self.mean = self.mean + delta * frac
        self.m2 = self.m2 + m2b + delta**2 * self.n * frac
        self.n = n


class _ValueCounts:
    """Exact distinct values and their counts per column.

    For discrete quantities such as RSRP codes and timing-quality sigmas, whose percentiles then
    need no list of every value.
    """

    def __init__(self) -> None:
        self.counts: list[dict[float, int]] = []

    def add(self, x: NDArray[np.float64]) -> None:
        """Finite entries of the columns of ``x`` ``[M, N]``."""
        if not self.counts:
            self.counts = [{} for _ in range(x.shape[1])]
        for j, cnt in enumerate(self.counts):
            col = x[:, j]
            vals, num = np.unique(col[np.isfinite(col)], return_counts=True)
            for v, c in zip(vals.tolist(), num.tolist(), strict=True):
                cnt[v] = cnt.get(v, 0) + c

    def column(self, j: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Sorted distinct values and their counts of column ``j``."""
        cnt = self.counts[j] if j < len(self.counts) else {}
        vals = np.array(sorted(cnt), dtype=np.float64)
        return vals, np.array([cnt[v] for v in vals.tolist()], dtype=np.int64)


def _lerp(a: float, b: float, t: float) -> float:
    """Interpolate two order statistics linearly, as numpy does.

    That is ``np.percentile``'s ``linear`` method, including its switch to the upper end for
    ``t >= 0.5``.
    """
    d = b - a
    return b - d * (1.0 - t) if t >= 0.5 else a + d * t


def percentile_from_counts(
    values: NDArray[np.float64], counts: NDArray[np.int64], q: float
) -> float:
    """``np.percentile(x, q)`` of the sample with sorted distinct ``values`` and ``counts``.

    Order statistic ``i`` (0-based) is the value whose cumulative count first exceeds ``i``;
    the ``linear`` method interpolates between ranks ``floor(h)`` and ``floor(h) + 1`` with
    ``h = (n - 1) q / 100``.
    """
    n = int(counts.sum())
    if n == 0:
        return math.nan
    cum = np.cumsum(counts)
    h = (n - 1) * (float(np.true_divide(q, 100)))
    lo = math.floor(h)
    t = h - lo
    a = float(values[int(np.searchsorted(cum, lo, side="right"))])
    b = float(values[int(np.searchsorted(cum, min(lo + 1, n - 1), side="right"))])
    return _lerp(a, b, t)


def median_from_counts(values: NDArray[np.float64], counts: NDArray[np.int64]) -> float:
    """``np.median`` of the sample with sorted distinct ``values`` and ``counts``."""
    n = int(counts.sum())
    if n == 0:
        return math.nan
    cum = np.cumsum(counts)
    a = float(values[int(np.searchsorted(cum, (n - 1) // 2, side="right"))])
    if n % 2:
        return a
    b = float(values[int(np.searchsorted(cum, n // 2, side="right"))])
    return float(np.mean(np.array([a, b])))


class _GnbAccumulator:
    """Per-gNB measurement statistics, reduced batch by batch.

    Memory does not grow with the log except for the finite SNR values (8 bytes per measurement,
    kept for exact percentiles of a continuous quantity): counts and sums are accumulated,
    RSRP and timing-quality sigmas (discrete) as value counts, means and standard deviations
    with a stable merge (:class:`_Moments`).
    """

    def __init__(self) -> None:
        self.ids: NDArray[np.int64] | None = None
        self.ids_b: NDArray[np.int64] | None = None  # pair logs: anchor B of each row
        self.n_expected: NDArray[np.float64] | None = None
        self.n_reported: NDArray[np.float64] | None = None
        self.los_sum: NDArray[np.float64] | None = None
        self.los_n: NDArray[np.float64] | None = None
        self.snr: list[list[NDArray[np.float64]]] = []
        self.discrete = {"rsrp_dbm": _ValueCounts(), "tq_sigma_m": _ValueCounts()}
        self.cv_sum: NDArray[np.float64] | None = None
        self.cv_n: NDArray[np.float64] | None = None
        self.err = _Moments()  # range error where finite
        self.err_both = _Moments()  # range error where the claimed variance is usable too
        self.both_cv_sum: NDArray[np.float64] | None = None
        self.both_chi2_sum: NDArray[np.float64] | None = None
        self.has_truth = False

    @staticmethod
    def _acc(old: NDArray[np.float64] | None, new: NDArray[np.float64]) -> NDArray[np.float64]:
        return new if old is None else old + new

    def add(self, batch: WindowBatch, dep: Deployment, variance_source: str) -> None:
        b, k, n = batch.shape
        self.ids = dep.gnb_ids
        if batch.kind == "pair":  # one row per anchor pair (A = dl_prs_id, B = dl_prs_id_b)
            ca, cb = batch.pair_cols
            self.ids, self.ids_b = dep.gnb_ids[ca], dep.gnb_ids[cb]
        if not self.snr or len(self.snr) != n:
            self.snr = [[] for _ in range(n)]
        reported = batch.valid.copy()
        is_ref = np.zeros_like(reported)
        if batch.kind == "rstd":
            is_ref[np.arange(b), :, batch.ref] = True
        expected = ~is_ref

        def flat(x: np.ndarray[Any, np.dtype[Any]]) -> np.ndarray[Any, np.dtype[Any]]:
            return x.reshape(b * k, n)

        rep = flat(reported)
        self.n_expected = self._acc(self.n_expected, flat(expected).sum(axis=0, dtype=np.float64))
        self.n_reported = self._acc(
            self.n_reported, flat(reported & expected).sum(axis=0, dtype=np.float64)
        )
        snr = flat(batch.snr_db)
        for j in range(n):
            col = snr[:, j][rep[:, j]]
            col = col[np.isfinite(col)]
            if col.size:
                self.snr[j].append(col)
        self.discrete["rsrp_dbm"].add(flat(np.where(reported, batch.rsrp_dbm, np.nan)))
        tq = np.where(
            reported & (batch.tq_value >= 0),
            np.maximum(batch.tq_value, 0.5) * batch.tq_resolution_m,
            np.nan,
        )
        self.discrete["tq_sigma_m"].add(flat(tq))
        try:
            var = measurement_variance_m2(batch, dep, variance_source)
        except ConfigError:
            var = np.full((b, k, n), np.nan)
        cv = flat(np.where(reported, var, np.nan))
        cv_ok = np.isfinite(cv)
        self.cv_sum = self._acc(self.cv_sum, np.where(cv_ok, cv, 0.0).sum(axis=0))
        self.cv_n = self._acc(self.cv_n, cv_ok.sum(axis=0, dtype=np.float64))
        if batch.truth_los is not None:
            los = np.where(batch.truth_los >= 0, batch.truth_los.astype(np.float64), np.nan)
            los = flat(np.where(expected, los, np.nan))
            fin = np.isfinite(los)
            self.los_sum = self._acc(self.los_sum, np.where(fin, los, 0.0).sum(axis=0))
            self.los_n = self._acc(self.los_n, fin.sum(axis=0, dtype=np.float64))
        if batch.truth_pos_m is not None:
            self.has_truth = True
            meas = corrected_ranges_m(batch, dep)
            d = np.linalg.norm(
                batch.truth_pos_m[:, :, None, :] - dep.positions_m[None, None], axis=-1
            )
            if batch.kind == "pair":
                ca, cb = batch.pair_cols
                true = d[:, :, ca] - d[:, :, cb]
            elif batch.kind == "rstd":
                d_ref = d[np.arange(b), :, batch.ref]
                true = d - d_ref[:, :, None]
            else:
                true = d
            err = flat(np.where(reported, meas - true, np.nan))
            ok = np.isfinite(err)
            both = ok & cv_ok & (np.where(cv_ok, cv, 0.0) > 0)
            self.err.add(err, ok)
            self.err_both.add(err, both)
            self.both_cv_sum = self._acc(self.both_cv_sum, np.where(both, cv, 0.0).sum(axis=0))
            chi2 = np.divide(err**2, cv, out=np.zeros_like(err), where=both)
            self.both_chi2_sum = self._acc(self.both_chi2_sum, chi2.sum(axis=0))

    def rows(self) -> list[dict[str, Any]]:
        if self.ids is None or self.n_expected is None or self.n_reported is None:
            return []
        nan = math.nan
        rows = []
        for j, gid in enumerate(self.ids.tolist()):
            exp = float(self.n_expected[j])
            rep = float(self.n_reported[j])
            row: dict[str, Any] = {"dl_prs_id": gid}
            if self.ids_b is not None:
                row["dl_prs_id_b"] = int(self.ids_b[j])
            row |= {
                "measurements": int(rep),
                "missing_fraction": float(1 - rep / exp) if exp else nan,
            }
            if self.los_n is not None and self.los_sum is not None:
                row["los_fraction"] = (
                    float(self.los_sum[j] / self.los_n[j]) if self.los_n[j] > 0 else nan
                )
            snr = np.concatenate(self.snr[j]) if j < len(self.snr) and self.snr[j] else None
            row["snr_db_p5"] = float(np.percentile(snr, 5)) if snr is not None else nan
            row["snr_db_median"] = float(np.median(snr)) if snr is not None else nan
            row["snr_db_p95"] = float(np.percentile(snr, 95)) if snr is not None else nan
            for key, vc in self.discrete.items():
                vals, cnt = vc.column(j)
                row[f"{key}_p5"] = percentile_from_counts(vals, cnt, 5)
                row[f"{key}_median"] = median_from_counts(vals, cnt)
                row[f"{key}_p95"] = percentile_from_counts(vals, cnt, 95)
            assert self.cv_sum is not None and self.cv_n is not None
            row["claimed_sigma_m"] = (
                float(np.sqrt(self.cv_sum[j] / self.cv_n[j])) if self.cv_n[j] > 0 else nan
            )
            if self.has_truth:
                e, eb = self.err, self.err_both
                assert e.n is not None and e.mean is not None and e.m2 is not None
                assert eb.n is not None and eb.m2 is not None
                assert self.both_cv_sum is not None and self.both_chi2_sum is not None
                n_ok, n_both = float(e.n[j]), float(eb.n[j])
                row["range_bias_m"] = float(e.mean[j]) if n_ok > 0 else nan
                row["range_std_m"] = float(np.sqrt(e.m2[j] / (n_ok - 1))) if n_ok > 1 else nan
                row["std_over_claimed"] = (
                    float(np.sqrt(eb.m2[j] / (n_both - 1)) / np.sqrt(self.both_cv_sum[j] / n_both))
                    if n_both > 1
                    else nan
                )
                row["chi2_mean"] = float(self.both_chi2_sum[j] / n_both) if n_both > 0 else nan
            rows.append(row)
        return rows


@dataclass
class FileReport:
    """What one read pass of a log gives the report: per-chain numbers, gNB rows, provenance."""

    name: str
    sha256: str = ""
    chains: dict[str, ChainData] = field(default_factory=dict)
    gnb_rows: list[dict[str, Any]] = field(default_factory=list)
    provenance: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    has_truth: bool = False
    windows: int = 0
    skipped: str = ""

    @property
    def scenario(self) -> str:
        """The scenario of a simulated log (its name, else altitude-speed-K); empty otherwise."""
        for name, meta in self.provenance:
            if name == "tdoa.simulate":
                return meta.get("scenario") or _alt_speed(meta)
        return ""


def _alt_speed(meta: dict[str, str]) -> str:
    try:
        opts = json.loads(meta.get("options", "{}"))
        return f"{opts['altitude_m']:g}m-{opts['speed_kmh']:g}kmh-K{opts['k']}"
    except (ValueError, KeyError, TypeError, RecursionError):  # hostile options: no label
        return ""


def _check_range(name: str, msg: Message, ch: Channel, wid: int, d: Any) -> None:
    """Refuse an estimate whose ``window_id`` or time a signed 64-bit integer cannot hold.

    The report never prints an estimate's time (its rows are per window id), but such a record
    is refused by ``export`` and ``plot``; the same file gives the same error here (a time that
    is missing or not a number stays the other commands' concern: they skip the record).
    """
    try:
        t: float = estimate_time_ns(d)
    except (KeyError, TypeError, ValueError):
        t = 0
    for what, v in (("window_id", wid), ("time", t)):
        err = range_error(what, v)
        if err:
            raise LogFormatError(f"{name}: channel {ch.topic}, message {msg.sequence}: {err}")


def read_report_data(
    path: str, *, variance_source: str = "snr", progress: ProgressFn | None = None
) -> FileReport:
    """One pass over an annotated log: per-window estimates of every chain, per-gNB stats.

    ``progress(done, total)``: the bytes read (:data:`tdoa_cli.io.stream.ProgressFn`).
    """
    rep = FileReport(path)
    gnb = _GnbAccumulator()
    bad_estimates: Counter[str] = Counter()

    def estimates(ch: Channel, schema: Schema | None) -> bool:
        return (
            schema is not None
            and schema.name == POSITION_ESTIMATE
            and ch.topic.startswith(TOPIC_ESTIMATE_PREFIX)
        )

    def on_message(msg: Message, ch: Channel, schema: Schema | None) -> None:
        # only the estimate channels' messages (read_segments asks estimates() per channel)
        try:
            d = decode_message(msg.data)
            cid = d["chain_id"]
            wid = d["window_id"]
            status = d["status"]
            if not (isinstance(cid, str) and isinstance(status, str)):
                raise TypeError
            if isinstance(wid, bool) or not isinstance(wid, int):
                raise TypeError
            # beyond int64: refused like export and plot (one line naming the record)
            _check_range(rep.name, msg, ch, wid, d)
            if wid < 0:
                raise TypeError
        except (ValueError, KeyError, TypeError, OverflowError, RecursionError):
            bad_estimates[ch.topic] += 1
            return
        c = rep.chains.get(cid)
        if c is None:
            c = rep.chains[cid] = ChainData(cid, str(d.get("chain", cid)))
        c.window_id.append(wid)
        pos = d.get("position_m")
        c.solved.append(int(status in STATUS_SOLVED and isinstance(pos, list)))
        # a float is taken as it is (what _num gives it); anything else through _num
        for key in ("err_e_m", "err_n_m", "err_u_m", "err_h_m", "err_v_m", "err_3d_m"):
            v = d.get(key)
            c.err[key].append(v if type(v) is float else _num(v))
        r = d.get("residual_rms_m")
        c.residual_rms_m.append(r if type(r) is float else _num(r))
        c.pending_cov.append(d.get("covariance_m2"))  # sigmas and NEES: ChainData.flush
        for key, lst in (
            ("peb_m", c.peb_m),
            ("peb_window_m", c.peb_window_m),
            ("pcrb_m", c.pcrb_m),
        ):
            p = d.get(key)
            lst.append(p if type(p) is float else _num(p))

    with relaxed_gc(), open_input(path) as log:
        summ = LogSummary(log.name)
        rep.name = log.name
        for seg in read_segments(
            log,
            summary=summ,
            on_message=on_message,
            on_message_if=estimates,
            keep_records=False,  # nothing is copied
            progress=progress,
        ):
            for batch in seg.batches:
                assert seg.deployment is not None
                rep.windows += len(batch)
                rep.has_truth |= batch.truth_pos_m is not None
                gnb.add(batch, seg.deployment, variance_source)
            for c in rep.chains.values():
                c.flush()
        rep.sha256 = log.sha256
    rep.provenance = summ.metadata
    rep.gnb_rows = gnb.rows()
    parts = [summ.stats.describe()] if summ.stats.describe() else []
    parts += [
        f"{n} malformed position estimate(s) ignored on {topic}"
        for topic, n in sorted(bad_estimates.items())
    ]
    rep.skipped = "; ".join(parts)
    return rep


def nees_batch(
    cov_m2: NDArray[np.float64], err_m: NDArray[np.float64], ok: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """Return ``e^T C^-1 e`` of covariances ``[M, 3, 3]`` (m^2) and ENU errors ``[M, 3]`` (m).

    Where ``ok`` and the error is finite; NaN elsewhere and where the symmetrised covariance is
    not positive definite. The same Cholesky factor and triangular solve as :func:`_nees`, for
    all windows at once (LAPACK per matrix); a batch with a matrix that is not positive definite
    is done window by window.
    """
    out = np.full(len(err_m), np.nan)
    use = ok & np.isfinite(err_m).all(axis=1)
    if not use.any():
        return out
    c, e = cov_m2[use], err_m[use]
    try:
        low = np.linalg.cholesky(0.5 * (c + np.swapaxes(c, 1, 2)))
    except np.linalg.LinAlgError:
        idx = np.flatnonzero(use).tolist()
        out[idx] = [_nees(ci.ravel().tolist(), ei.tolist()) for ci, ei in zip(c, e, strict=True)]
        return out
    z = np.linalg.solve(low, e[:, :, None])[:, :, 0]
    out[use] = (z[:, None, :] @ z[:, :, None])[:, 0, 0]  # z @ z per window, as _nees
    return out


def _nees(cov: list[Any], err_m: list[float]) -> float:
    """Return ``e^T C^-1 e`` of a row-major 3x3 covariance (m^2) and an ENU error (m).

    NaN if either is missing or the covariance is not positive definite.
    """
    e = np.asarray(err_m, dtype=np.float64)
    if not np.isfinite(e).all():
        return math.nan
    c = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    try:
        low = np.linalg.cholesky(0.5 * (c + c.T))
    except np.linalg.LinAlgError:
        return math.nan
    z = np.linalg.solve(low, e)
    return float(z @ z)


def _num(v: object) -> float:
    """Return a JSON number as float; anything else (null, bool, str, ...) as NaN."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return math.nan
    return float(v)


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------
def chain_columns() -> list[str]:
    """Return the columns of the per-chain table, in the stable machine order."""
    cols = ["file", "scenario", "chain_id", "chain", "windows", "solved", "solve_rate"]
    for q in ERR_KEYS:
        cols += [f"{q}_{s}" for s in STAT_NAMES if s != "count"]
    cols += ["cep50_m", "drms_m", "twodrms_m"]
    cols += ["norm_err_mean", "norm_err_ci_low", "norm_err_ci_high", "norm_err_windows"]
    cols += ["norm_err_median", "norm_err_median_ci_low", "norm_err_median_ci_high"]
    cols += ["boot_block_windows", "outlier_m", "outliers", "outlier_share"]
    cols += ["delta_rmse_3d_pct", "delta_p90_3d_pct", "delta_mean_3d_m"]
    cols += ["residual_rms_m_median", "sigma_3d_m_median", "sigma_h_m_median"]
    cols += [
        "peb_snapshot_m_mean",
        "peb_window_m_mean",
        "err_over_peb_snapshot",
        "err_over_peb_window",
        "pcrb_m_rms",
        "err_over_pcrb",
        "nees_mean",
        "nees_windows",
        "peb_note",
    ]
    return cols


#: the columns the terminal table shows (all columns go to csv/tsv/json/jsonl)
TABLE_COLUMNS: tuple[str, ...] = (
    "chain_id",
    "solved",
    "err_3d_m_mean",
    "err_3d_m_rmse",
    "err_3d_m_median",
    "err_3d_m_p90",
    "err_3d_m_p95",
    "cep50_m",
    "err_v_m_mean",
    "norm_err_mean",
    "norm_err_ci_low",
    "norm_err_ci_high",
    "norm_err_median",
    "outliers",
    "err_over_peb_window",
    "err_over_pcrb",
    "nees_mean",
    "peb_note",
)

#: the terminal table's columns in the order they are left out when the terminal is too
#: narrow (least needed first; the machine formats always carry every column)
TABLE_DROP_ORDER: tuple[str, ...] = (
    "err_over_pcrb",
    "err_over_peb_window",
    "norm_err_median",
    "err_3d_m_p95",
    "err_3d_m_rmse",
    "cep50_m",
    "outliers",
    "err_v_m_mean",
    "norm_err_ci_low",
    "norm_err_ci_high",
    "err_3d_m_median",
    "solve_rate",
    "sigma_h_m_median",
    "sigma_3d_m_median",
    "scenario",
    "file",
    "solved",
    "err_3d_m_p90",
    "norm_err_mean",
)

#: the default outlier threshold is this many times the baseline's median 3-D error
OUTLIER_MEDIAN_FACTOR = 3.0


#: the weight sources whose variances are the measurements' own (reported or simulated)
_REAL_VARIANCE_SOURCES = ("snr", "rsrp", "timing-quality")
#: the per-source window count ``denoise`` appends when a file used several weight sources
_WINDOW_COUNT = re.compile(r" \(\d+ windows?\)$")


def _unbiased_step(step: str) -> bool:
    """Return whether a filter step is unbiased on a straight-line track.

    Such are the raw ranges, or a polynomial fit of order >= 1 evaluated at the latest instance
    (``wls-trend``, ``savgol`` with order >= 1).
    """
    name, _, params = step.partition("(")
    if name in (BASELINE_ID, "wls-trend"):
        return True
    return name == "savgol" and "order=0" not in params


def peb_note(chain_label: str, reports: Sequence[FileReport]) -> str:
    """Why the window PEB is not a bound for this chain's RMSE (empty when it is one).

    The PEB is the CRB of an *unbiased* window estimator (velocity unknown, no prior) with the
    variances the weights used: ``biased`` for smoothers that trade lag bias for variance (they can
    go below it; straight-line fits are not biased, :func:`_unbiased_step`), ``prior`` for the
    window estimator with a velocity prior (a Bayesian estimator), ``weights`` when a file's weights
    were not the measurements' own variances (``variance_source_used`` of ``tdoa.denoise``:
    constant, the ``log`` estimate, or missing quality reports), so the PEB is computed with a
    claimed, not the real, noise.
    """
    notes = []
    label = chain_label.strip()
    if label.startswith("window-ls("):
        if "velocity_prior_sigma_mps=none" not in label:
            notes.append("prior")
    elif not all(_unbiased_step(step) for step in label.split(">")):
        notes.append("biased")
    for rep in reports:
        for name, meta in rep.provenance:
            if name != "tdoa.denoise":
                continue
            used = meta.get("variance_source_used") or meta.get("variance_source", "")
            # "snr" alone, or "snr (40 windows) | timing-quality (2 windows)" when several
            parts = [_WINDOW_COUNT.sub("", p.strip()) for p in used.split("|")] if used else [""]
            if any(p not in _REAL_VARIANCE_SOURCES for p in parts):
                notes.append("weights")
    return ",".join(dict.fromkeys(notes))


def _paired(
    a: dict[str, NDArray[np.float64]], b: dict[str, NDArray[np.float64]], key: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    wa, wb = a["window_id"], b["window_id"]
    common, ia, ib = np.intersect1d(wa, wb, assume_unique=False, return_indices=True)
    del common
    return a[key][ia], b[key][ib]


def _solved_err3(a: dict[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    e = a.get("err_3d_m", np.full(a["solved"].shape, np.nan))
    return np.where(a["solved"] > 0, e, np.nan)


def chain_rows(
    reports: Sequence[FileReport],
    *,
    by: str = "chain",
    n_boot: int = 2000,
    seed: int = 0,
    outlier_m: float | None = None,
    block_windows: int | str = "auto",
    requirements: Sequence[Requirement] = (),
) -> list[dict[str, Any]]:
    """One row per (file, chain), or per (scenario, chain) with ``by="scenario"`` (pooled).

    Outliers: solved windows whose 3-D error exceeds ``outlier_m``; by default
    :data:`OUTLIER_MEDIAN_FACTOR` x the median 3-D error of the ``latest`` baseline of the same
    file(s) (of the chain itself when there is no baseline). The normalised-error intervals use
    a paired bootstrap with ``block_windows`` (``"auto"``: moving blocks of a length from the
    data, :func:`tdoa_cli.analysis.metrics.block_length_politis_white`; 1: i.i.d. windows).
    ``requirements`` add their columns (:func:`add_requirement_columns`). Rows come in the
    order of ``reports`` (of the first file of each scenario with ``by="scenario"``).
    """
    groups: dict[tuple[str, str], list[tuple[FileReport, ChainData]]] = defaultdict(list)
    for rep in reports:
        for cid, c in rep.chains.items():
            key = (rep.scenario or rep.name, cid) if by == "scenario" else (rep.name, cid)
            groups[key].append((rep, c))
    rows = []
    for (gname, cid), members in groups.items():

        arrs = [c.arrays() for _, c in members]
        bases = [rep.chains.get(BASELINE_ID) for rep, _ in members]
        cat = {k: np.concatenate([a[k] for a in arrs]) for k in arrs[0]}
        row: dict[str, Any] = {
            "file": gname if by != "scenario" else ",".join(sorted({r.name for r, _ in members})),
            "scenario": members[0][0].scenario if by != "scenario" else gname,
            "chain_id": cid,
            "chain": members[0][1].label,
            "windows": int(cat["solved"].size),
            "solved": int(cat["solved"].sum()),
        }
        row["solve_rate"] = row["solved"] / row["windows"] if row["windows"] else math.nan
        for q in ERR_KEYS:
            st = summary_stats(
                np.where(
                    cat["solved"] > 0, cat.get(q, np.full(cat["solved"].shape, np.nan)), np.nan
                )
            )
            for s in STAT_NAMES:
                if s != "count":
                    row[f"{q}_{s}"] = st[s]
        if "err_e_m" in cat:
            ha = horizontal_accuracy(
                np.where(cat["solved"] > 0, cat["err_e_m"], np.nan),
                np.where(cat["solved"] > 0, cat["err_n_m"], np.nan),
            )
            row["cep50_m"], row["drms_m"], row["twodrms_m"] = (
                ha["cep50_m"],
                ha["drms_m"],
                ha["twodrms_m"],
            )
        row["residual_rms_m_median"] = (
            float(np.nanmedian(cat["residual_rms_m"]))
            if np.isfinite(cat["residual_rms_m"]).any()
            else math.nan
        )
        row["sigma_3d_m_median"] = (
            float(np.nanmedian(cat["sigma_3d_m"]))
            if np.isfinite(cat["sigma_3d_m"]).any()
            else math.nan
        )
        row["sigma_h_m_median"] = (
            float(np.nanmedian(cat["sigma_h_m"]))
            if np.isfinite(cat["sigma_h_m"]).any()
            else math.nan
        )
        ok = cat["solved"] > 0
        err3 = cat.get("err_3d_m", np.full(ok.shape, np.nan))
        for name, col in (("snapshot", "peb_m"), ("window", "peb_window_m")):
            peb = np.where(ok, cat[col], np.nan)
            row[f"peb_{name}_m_mean"] = (
                float(np.nanmean(peb)) if np.isfinite(peb).any() else math.nan
            )
            both = ok & np.isfinite(cat[col]) & np.isfinite(err3)
            # the bound is on the mean squared error: compare RMS with RMS
            row[f"err_over_peb_{name}"] = (
                float(np.sqrt(np.mean(err3[both] ** 2) / np.mean(cat[col][both] ** 2)))
                if both.any()
                else math.nan
            )
        # the posterior CRB (track, smooth): RMS bound and RMSE over it, over the same windows
        both = ok & np.isfinite(cat["pcrb_m"]) & np.isfinite(err3)
        row["pcrb_m_rms"] = (
            float(np.sqrt(np.mean(cat["pcrb_m"][both] ** 2))) if both.any() else math.nan
        )
        row["err_over_pcrb"] = (
            float(np.sqrt(np.mean(err3[both] ** 2)) / row["pcrb_m_rms"]) if both.any() else math.nan
        )
        nees = np.where(ok, cat["nees"], np.nan)
        fin = np.isfinite(nees)
        row["nees_mean"] = float(np.mean(nees[fin])) if fin.any() else math.nan
        row["nees_windows"] = int(fin.sum())
        row["peb_note"] = peb_note(row["chain"], [rep for rep, _ in members])
        # outliers: against a threshold of the baseline's scale (or the one given)
        if "err_3d_m" in cat:
            thr = outlier_m
            if thr is None:
                ref = (
                    np.concatenate([_solved_err3(b.arrays()) for b in bases if b is not None])
                    if all(b is not None for b in bases)
                    else _solved_err3(cat)
                )
                ref = ref[np.isfinite(ref)]
                thr = OUTLIER_MEDIAN_FACTOR * float(np.median(ref)) if ref.size else math.nan
            e3 = _solved_err3(cat)
            fin = np.isfinite(e3)
            row["outlier_m"] = thr
            if np.isfinite(thr) and fin.any():
                row["outliers"] = int(np.count_nonzero(e3[fin] > thr))
                row["outlier_share"] = row["outliers"] / int(fin.sum())
        # the paper's metric, paired over the same windows of the same file
        if all(b is not None for b in bases) and "err_3d_m" in cat:
            ch_e, ba_e = [], []
            for a, b in zip(arrs, bases, strict=True):
                assert b is not None
                x, y = _paired(a, b.arrays(), "err_3d_m")
                ch_e.append(x)
                ba_e.append(y)
            ce, be = np.concatenate(ch_e), np.concatenate(ba_e)
            if np.isfinite(ce).any() and np.isfinite(be).any():
                # the mean's interval and the median's from the same draws (one pass; the
                # median takes the mean's block length, "auto" computes it once)
                ne, nm = normalised_errors(
                    ce,
                    be,
                    statistics=("mean", "median"),
                    n_boot=n_boot,
                    seed=seed,
                    block_windows=block_windows,
                )
                row["norm_err_mean"], row["norm_err_ci_low"], row["norm_err_ci_high"] = (
                    ne.ratio,
                    ne.ci_low,
                    ne.ci_high,
                )
                row["norm_err_windows"] = ne.n
                row["boot_block_windows"] = ne.block_windows
                row["norm_err_median"] = nm.ratio
                row["norm_err_median_ci_low"] = nm.ci_low
                row["norm_err_median_ci_high"] = nm.ci_high
                dv = delta_vs_baseline(ce, be)
                row["delta_rmse_3d_pct"] = dv.get("delta_rmse_pct", math.nan)
                row["delta_p90_3d_pct"] = dv.get("delta_p90_pct", math.nan)
                row["delta_mean_3d_m"] = dv.get("delta_mean_m", math.nan)
        if requirements:
            add_requirement_columns([row], [cat], requirements)
        rows.append(row)
    # files (or scenarios) in the order given, the baseline first, then the chains by name
    first = {g: i for i, g in enumerate(dict.fromkeys(g for g, _ in groups))}
    group_of = {id(r): g for r, (g, _) in zip(rows, groups, strict=True)}
    rows.sort(key=lambda r: (first[group_of[id(r)]], r["chain_id"] != BASELINE_ID, r["chain_id"]))
    return rows


def gnb_columns(with_truth: bool, with_pairs: bool = False) -> list[str]:
    """Return the columns of the per-gNB table.

    ``with_pairs``: pair logs, one row per anchor pair, with anchor B in ``dl_prs_id_b``.
    """
    cols = ["file", "dl_prs_id", *(["dl_prs_id_b"] if with_pairs else [])]
    cols += ["measurements", "missing_fraction", "los_fraction"]
    for key in ("snr_db", "rsrp_dbm", "tq_sigma_m"):
        cols += [f"{key}_p5", f"{key}_median", f"{key}_p95"]
    cols += ["claimed_sigma_m"]
    if with_truth:
        cols += ["range_bias_m", "range_std_m", "std_over_claimed", "chi2_mean"]
    return cols


def gnb_rows(reports: Sequence[FileReport]) -> list[dict[str, Any]]:
    """Return the per-gNB rows of every report, each with its file name."""
    return [{"file": rep.name, **r} for rep in reports for r in rep.gnb_rows]


def header(reports: Sequence[FileReport]) -> dict[str, Any]:
    """Provenance recorded in the logs (simulator options and seed, chains, versions)."""
    files = []
    for rep in reports:
        entry: dict[str, Any] = {
            "file": rep.name,
            "sha256": rep.sha256,
            "windows": rep.windows,
            "ground_truth": rep.has_truth,
        }
        for name, meta in rep.provenance:
            if name == "tdoa.simulate":
                entry["simulate"] = {
                    k: meta[k] for k in ("scenario", "seed", "tdoa_version") if k in meta
                }
                with contextlib.suppress(ValueError, RecursionError):  # hostile: left out
                    entry["simulate"]["options"] = json.loads(meta.get("options", "{}"))
            elif name == "tdoa.denoise":
                entry.setdefault("denoise", []).append(
                    {
                        k: meta[k]
                        for k in (
                            "chains",
                            "variance_source",
                            "variance_source_used",
                            "solver",
                            "tdoa_version",
                            "command",
                        )
                        if k in meta
                    }
                )
        files.append(entry)
    return {"report": f"tdoa report {__version__}", "files": files}


#: short headers of the terminal table (machine formats keep the column names)
TABLE_LABELS: dict[str, str] = {
    "chain_id": "chain",
    "solved": "solved",
    "err_3d_m_mean": "3D mean",
    "err_3d_m_rmse": "3D RMSE",
    "err_3d_m_median": "3D p50",
    "err_3d_m_p90": "3D p90",
    "err_3d_m_p95": "3D p95",
    "cep50_m": "CEP50",
    "err_v_m_mean": "vert mean",
    "norm_err_mean": "norm err",
    "norm_err_ci_low": "CI low",
    "norm_err_ci_high": "CI high",
    "norm_err_median": "norm err p50",
    "outliers": "outliers",
    "solve_rate": "solve rate",
    "residual_rms_m_median": "resid RMS p50",
    "sigma_3d_m_median": "cov sigma3D p50",
    "sigma_h_m_median": "cov sigmaH p50",
    "dl_prs_id": "gNB",
    "dl_prs_id_b": "gNB B",
    "measurements": "meas",
    "missing_fraction": "missing",
    "los_fraction": "LOS",
    "claimed_sigma_m": "claimed sigma",
    "range_bias_m": "bias",
    "range_std_m": "std",
    "std_over_claimed": "std/claimed",
    "chi2_mean": "chi2",
    "err_over_peb_window": "RMSE/PEB win",
    "err_over_pcrb": "RMSE/PCRB",
    "nees_mean": "NEES",
    "peb_note": "PEB note",
}


def header_lines(reports: Sequence[FileReport]) -> list[str]:
    """Provenance for the terminal table: one line per input (and its processing steps)."""
    lines = []
    for rep in reports:
        parts = [f"{rep.name} (sha256 {rep.sha256[:12]}, {rep.windows} windows)"]
        for name, meta in rep.provenance:
            if name == "tdoa.simulate":
                try:
                    o = json.loads(meta.get("options", "{}"))
                    parts.append(
                        f"simulated {meta.get('scenario') or 'custom'}: {o['altitude_m']:g} m, {o['speed_kmh']:g} km/h, "
                        f"K={o['k']}, {o['kind']}, seed {meta.get('seed')}, tdoa {meta.get('tdoa_version')}"
                    )
                except (ValueError, KeyError, TypeError, RecursionError):  # hostile: no details
                    parts.append("simulated")
            elif name == "tdoa.denoise":
                parts.append(
                    f"denoised [{meta.get('chains', '')}] weights "
                    f"{meta.get('variance_source_used') or meta.get('variance_source', '')}, "
                    f"solver {meta.get('solver', '')}"
                )
        lines.append("; ".join(parts))
    return lines


def legend_line(rows: Sequence[dict[str, Any]], outlier_m: float | None = None) -> str:
    """Return the legend of the chain table.

    Units, the normalised errors and their interval (with the block lengths used), the outlier
    rule, err/PEB.
    """
    blocks = sorted(
        {
            int(r["boot_block_windows"])
            for r in rows
            if r.get("boot_block_windows") is not None and r["chain_id"] != BASELINE_ID
        }
    )
    b = "/".join(str(x) for x in blocks) if blocks else "1"
    boot = f"paired block bootstrap (block {b} windows)"
    rule = (
        f"3-D error > {outlier_m:g} m"
        if outlier_m is not None
        else f"3-D error > {OUTLIER_MEDIAN_FACTOR:g} x the median 3-D error of latest"
    )
    return (
        "units: metres; norm err = mean 3-D error / that of latest over the same windows, 95 % "
        f"{boot} interval; norm err p50 = the same with medians; outliers = solved windows with "
        f"{rule}; RMSE/PEB win = 3-D RMSE / RMS PEB of the window problem, the CRB of an "
        "unbiased window estimator, velocity unknown, no prior (biased smoothers, a velocity "
        "prior and the height constraint can go below 1); RMSE/PCRB = 3-D RMSE / RMS posterior "
        "CRB of the tracking problem (track and smooth only: constant-velocity model with the "
        "tracker's acceleration PSD, reported variances taken as true); NEES = mean e^T C^-1 e of the "
        "published covariance (3 if it is right, empty: covariance unknown); PEB note: why the "
        "PEB is no bound for the chain (biased = a lagging smoother, prior = Bayesian "
        "estimator, weights = the weights were not the measurements' own variances)"
    )


# --------------------------------------------------------------------------------------------
# Accuracy requirements: "h90=1,v90=3"
# --------------------------------------------------------------------------------------------
#: requirement quantity -> the error it is stated on
REQUIREMENT_ERRORS: dict[str, str] = {"h": "err_h_m", "v": "err_v_m", "3d": "err_3d_m"}


@dataclass(frozen=True)
class Requirement:
    """An accuracy target of a chain's windows.

    The ``percentile`` % point of the ``quantity`` error (``h`` horizontal, ``v`` vertical,
    ``3d``) of a chain's windows must be <= ``target_m``.
    """

    quantity: str
    percentile: int
    target_m: float

    @property
    def name(self) -> str:
        """The requirement's name, e.g. ``h90``."""
        return f"{self.quantity}{self.percentile}"

    @property
    def columns(self) -> tuple[str, str]:
        """The names of its value and pass columns: ``req_<name>_m``, ``req_<name>_pass``."""
        return f"req_{self.name}_m", f"req_{self.name}_pass"


def parse_requirements(text: str) -> list[Requirement]:
    """Parse requirements ``NAME=METRES[,NAME=METRES ...]``.

    NAME is ``h|v|3d`` followed by a percentile 50..99 (``h90=1,v90=3``: 90 % of the horizontal
    errors within 1 m and of the vertical within 3 m). Raises :class:`ConfigError` naming the bad
    part.
    """
    reqs: list[Requirement] = []
    for part in (x.strip() for x in text.split(",")):
        name, eq, val = part.partition("=")
        name = name.strip().lower()
        qty = next((q for q in ("3d", "h", "v") if name.startswith(q)), None)
        pct = name[len(qty) :] if qty else ""
        if not eq or qty is None or not pct.isdigit() or not 50 <= int(pct) <= 99:
            raise ConfigError(
                f"--requirement {part!r}: write NAME=METRES with NAME h|v|3d and a percentile "
                "50..99, e.g. h90=1,v90=3"
            )
        try:
            target = float(val)
        except ValueError:
            target = math.nan
        if not (math.isfinite(target) and target > 0):
            raise ConfigError(f"--requirement {part!r}: the target must be metres > 0")
        req = Requirement(qty, int(pct), target)
        if any(r.name == req.name for r in reqs):
            raise ConfigError(f"--requirement: {req.name} is given twice")
        reqs.append(req)
    return reqs


def requirement_value_m(err_m: NDArray[np.float64], solved: NDArray[np.bool_], pct: int) -> float:
    """Return the ``pct`` % point (NumPy ``linear``) of the errors of a chain's windows.

    An unsolved window counts as an error beyond any target (a missing fix meets no accuracy);
    solved windows without a finite error (no truth) are left out. ``inf`` when the point falls
    among the unsolved windows, NaN when there is no window to count.
    """
    use = ~solved | np.isfinite(err_m)
    e = np.where(solved, err_m, np.inf)[use]
    if e.size == 0:
        return math.nan
    e = np.sort(e)
    pos = (e.size - 1) * pct / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    if not np.isfinite(e[hi]):
        return math.inf
    return float(e[lo] + (e[hi] - e[lo]) * (pos - lo))


def add_requirement_columns(
    rows: Sequence[dict[str, Any]],
    arrays: Sequence[dict[str, NDArray[np.float64]]],
    reqs: Sequence[Requirement],
) -> None:
    """Add the requirement columns to each row, from the row's per-window ``arrays``.

    They are ``req_<name>_m`` (the chain's percentile, :func:`requirement_value_m`),
    ``req_<name>_pass`` (value <= target) and ``req_windows`` (windows counted).
    """
    for row, a in zip(rows, arrays, strict=True):
        solved = a["solved"] > 0
        counted = 0
        for req in reqs:
            err = a.get(REQUIREMENT_ERRORS[req.quantity], np.full(solved.shape, np.nan))
            v = requirement_value_m(err, solved, req.percentile)
            col_m, col_pass = req.columns
            row[col_m] = v
            row[col_pass] = bool(v <= req.target_m) if not math.isnan(v) else None
            counted = max(counted, int(np.count_nonzero(~solved | np.isfinite(err))))
        row["req_windows"] = counted


def requirement_failures(rows: Sequence[dict[str, Any]], reqs: Sequence[Requirement]) -> list[str]:
    """``name (chain, file)`` of every requirement a row does not meet."""
    return [
        f"{req.name}<={req.target_m:g} m: {r['chain_id']} ({r['file']}, "
        f"{_fmt_m(r[req.columns[0]])})"
        for req in reqs
        for r in rows
        if r.get(req.columns[1]) is not True
    ]


def _fmt_m(v: float) -> str:
    if math.isnan(v):
        return "no window"
    return "more unsolved windows than the percentile allows" if math.isinf(v) else f"{v:.3g} m"


# --------------------------------------------------------------------------------------------
# The report of a set of files, as the command shows it
# --------------------------------------------------------------------------------------------
#: the columns of the terminal table when no file has ground truth
NO_TRUTH_TABLE_COLUMNS: tuple[str, ...] = (
    "chain_id",
    "solved",
    "solve_rate",
    "residual_rms_m_median",
    "sigma_3d_m_median",
    "sigma_h_m_median",
)


@dataclass
class ReportTable:
    """What ``tdoa report`` renders: the rows, the columns to show, and what is said about them.

    ``notes``: every note (no truth, chains with no solved window, data that could not be
    used); ``losses``: the data-loss notes among them; ``problems``: input that could not be
    read (exit code 3). Unsolved windows, even all of a chain's, are results (exit code 0).
    """

    title: str
    columns: list[str]
    rows: list[dict[str, Any]]
    header: dict[str, Any]
    header_lines: list[str]
    notes: list[str]
    losses: list[str]
    problems: list[str]
    drop_order: tuple[str, ...] = TABLE_DROP_ORDER
    #: short headers of the terminal table
    labels: dict[str, str] = field(default_factory=lambda: dict(TABLE_LABELS))
    #: the requirements not met, ``name<=target m: chain (file, value)`` (exit code 4)
    failed: list[str] = field(default_factory=list)


def build_report(
    files: Sequence[str],
    *,
    by: str = "chain",
    variance_source: str = "snr",
    n_boot: int = 2000,
    seed: int = 0,
    human: bool = False,
    outlier_m: float | None = None,
    block_windows: int | str = "auto",
    requirements: Sequence[Requirement] = (),
    progress: ProgressFn | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
) -> ReportTable:
    """Read ``files`` (``-`` at most once) and tabulate them.

    Each file is read by one pass of its own (:func:`read_report_data`), here one after another
    or, with ``scheduler`` or ``workers``, as one task per file on a Dask cluster
    (:func:`tdoa_cli.analysis.cluster.map_files`); the table is built here from the passes in
    the order of ``files``, so it is the same whatever ran them.

    Per chain (``by="chain"``), per chain pooled by scenario (``"scenario"``) or per gNB
    (``"gnb"``). ``human`` picks the columns of the terminal table; otherwise every column, in the
    stable machine order. ``requirements`` (:func:`parse_requirements`) add pass/fail columns per
    chain and fill :attr:`ReportTable.failed`. Raises :class:`ConfigError` when a chain table is
    asked of a log without estimates, or requirements of the per-gNB table or of logs without truth.
    ``progress(done, total)``: the bytes read of all files together (total None when one is a
    pipe).
    """
    if by not in GROUPINGS:
        raise ConfigError(f"report rows must be one of {', '.join(GROUPINGS)}, got {by!r}")
    if list(files).count("-") > 1:
        raise ConfigError("stdin (-) can be given once")
    if requirements and by == "gnb":
        raise ConfigError("--requirement checks chains; it does nothing with --by gnb")
    reps: list[FileReport] = []
    if scheduler is None and workers is None:
        reps = [
            read_report_data(f, variance_source=variance_source, progress=p)
            for f, p in zip(files, file_progress(files, progress), strict=True)
        ]
    else:
        if "-" in files:
            raise ConfigError("stdin (-) is read here: leave it out with --scheduler or --workers")
        for got in map_files(
            read_report_data,
            list(files),
            scheduler=scheduler,
            workers=workers,
            variance_source=variance_source,
        ):
            if isinstance(got, TdoaError):
                raise got
            reps.append(got)
    if requirements and not all(r.has_truth for r in reps):
        bad = next(r.name for r in reps if not r.has_truth)
        raise ConfigError(f"{bad}: no ground truth, so no errors to check --requirement against")
    notes = [
        f"{r.name}: no ground truth: position errors need truth; showing solve rate, residuals "
        "and covariance-based accuracy"
        for r in reps
        if not r.has_truth
    ]
    losses = [f"{r.name}: {r.skipped}" for r in reps if r.skipped]
    notes += losses
    head, lines = header(reps), header_lines(reps)
    if by == "gnb":
        cols = gnb_columns(
            any(r.has_truth for r in reps),
            any("dl_prs_id_b" in g for r in reps for g in r.gnb_rows),
        )
        show = [c for c in cols if c != "file" or len(reps) > 1] if human else cols
        return ReportTable(
            "per-gNB measurement statistics",
            show,
            gnb_rows(reps),
            head,
            lines,
            notes,
            losses,
            list(losses),
        )
    empty = [r.name for r in reps if not r.chains]
    if empty:
        raise ConfigError(
            f"{empty[0]}: holds no position estimates; run `tdoa denoise {empty[0]}` first"
        )
    if outlier_m is not None and not (math.isfinite(outlier_m) and outlier_m > 0):
        raise ConfigError(f"the outlier threshold must be a number of metres > 0, got {outlier_m}")
    rows = chain_rows(
        reps,
        by=by,
        n_boot=n_boot,
        seed=seed,
        outlier_m=outlier_m,
        block_windows=block_windows,
        requirements=requirements,
    )
    lines.append(legend_line(rows, outlier_m))
    if human:
        show = list(TABLE_COLUMNS)
        if len(reps) > 1 or by == "scenario":
            show.insert(0, "scenario" if by == "scenario" else "file")
        if not any(r.has_truth for r in reps):
            show = list(NO_TRUTH_TABLE_COLUMNS)
    else:
        show = chain_columns()
    labels = dict(TABLE_LABELS)
    for req in requirements:
        col_m, col_pass = req.columns
        show += [col_m, col_pass]
        labels[col_m] = f"{req.name} m"
        labels[col_pass] = f"{req.name}<={req.target_m:g}"
    if requirements:
        show.append("req_windows")
        labels["req_windows"] = "req windows"
    failed = requirement_failures(rows, requirements)
    if human:
        for r in rows:
            for req in requirements:
                ok = r[req.columns[1]]
                r[req.columns[1]] = "pass" if ok else "FAIL"
        if requirements:
            lines.append(
                "requirements: pass when the chain's percentile of the error is <= the target "
                "(NumPy linear percentile over the windows counted, an unsolved window counting "
                "as a miss; an empty value: more unsolved windows than the percentile allows)"
            )
    dead = [f"{r['chain_id']} ({r['file']})" for r in rows if r["solved"] == 0]
    if dead:  # a result, not a failure: the row says so (solved 0), the note says why it is empty
        notes.append(f"no solved windows for chain(s): {', '.join(dead)}")
    return ReportTable(
        "position error by chain (m)",
        show,
        rows,
        head,
        lines,
        notes,
        losses,
        list(losses),
        labels=labels,
        failed=failed,
    )
