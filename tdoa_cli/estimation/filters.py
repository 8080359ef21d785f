"""The registry of per-gNB denoising filters over measurement windows (paper §III-B, ``docs/background.md`` §Filter traps).

Every filter works on each gNB's column of a window independently and returns the *causal*
estimate at every instance: the estimate at instance ``k`` uses instances ``<= k`` only, so filters
compose into chains (:func:`apply_chain`) and the pipeline takes the last instance (:func:`latest`).

Shapes: ``B`` windows, ``K`` instances (1..32), ``N`` gNBs.

Inputs (see :func:`apply_filter`)
    ``values`` ``[B, K, N]`` metres (ranges for TOA, range differences for RSTD; the filters do not
    care), ``var`` ``[B, K, N]`` m^2 (finite and > 0 wherever ``valid`` for the quality-aware
    filters; call :func:`tdoa_cli.model.quality.fill_unknown_variance` first; the others ignore it),
    ``valid`` ``[B, K, N]`` bool, ``t_s``
    ``[B, K]`` instance times in seconds relative to the latest instance (``<= 0``, latest ``= 0``;
    only differences matter). Invalid entries may hold anything (NaN, garbage): they are skipped,
    never read as zero. A valid entry whose value is not finite is treated as invalid.

Output: :class:`FilterOutput`, ``values`` ``[B, K, N]`` (NaN where no estimate) and ``valid``.

Exponential weights (``es``, ``ages``, ``ivw``) count PRS occasions by *instance index*, as the
paper writes them (``alpha^(k-i)``), not by elapsed time; filters with a motion model (``savgol``,
``wls-trend``, ``kalman``) use the instance times ``t_s``.

The numbers and names in this module are documented in ``docs/filters.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.polynomial import legendre as _leg
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.model.constants import MAX_INSTANCES
from tdoa_cli.model.quality import MIN_VARIANCE_M2, fill_unknown_variance

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "FILTERS",
    "FilterOutput",
    "FilterSpec",
    "Param",
    "apply_chain",
    "apply_filter",
    "chain_label",
    "latest",
    "latest_estimates",
    "resolve_params",
]


# --------------------------------------------------------------------------------------------
# Registry types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Param:
    """One keyword parameter of a filter.

    ``kind`` is ``"float"``, ``"int"`` or ``"choice"``; numeric parameters lie in the interval
    ``[lo, hi]`` (``None`` = unbounded; ``lo_open``/``hi_open`` make that end open); a choice
    parameter takes one of ``choices``. ``unit`` is empty for dimensionless parameters.
    """

    name: str
    default: float | int | str
    kind: Literal["float", "int", "choice"]
    help: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()

    def range_text(self) -> str:
        """Return the allowed values as text, e.g. ``(0, 1]`` or ``one of level+trend, level``."""
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        lo = "-inf" if self.lo is None else _num(self.lo)
        hi = "inf" if self.hi is None else _num(self.hi)
        left = "(" if (self.lo_open or self.lo is None) else "["
        right = ")" if (self.hi_open or self.hi is None) else "]"
        return f"{left}{lo}, {hi}{right}"


@dataclass
class FilterOutput:
    """Causal per-gNB estimates.

    ``values`` ``[B, K, N]`` metres (NaN where not valid) and ``valid`` ``[B, K, N]`` (an estimate
    exists at instance ``k``).
    """

    values: FloatArray
    valid: BoolArray


@dataclass(frozen=True)
class FilterSpec:
    """A registered filter.

    ``func(values, var, valid, t_s, **params) -> FilterOutput`` receives validated inputs
    (``values`` zeroed where not valid, ``var`` finite > 0 where valid, ``valid`` already masked
    by finite values) and resolved parameters. ``quality_aware`` says whether it reads ``var``.
    ``check`` optionally validates combinations of parameters (raises :class:`ConfigError`).
    """

    name: str
    summary: str
    params: tuple[Param, ...]
    quality_aware: bool
    func: Callable[..., FilterOutput]
    check: Callable[[Mapping[str, object]], None] | None = None


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


def _get_spec(name: str) -> FilterSpec:
    spec = FILTERS.get(name)
    if spec is None:
        raise ConfigError(f"unknown filter {name!r} (filters: {', '.join(FILTERS)})")
    return spec


def _to_number(raw: object, *, integer: bool) -> float | int | None:
    """``raw`` (a number or a command-line string) as an int or float, or None if it is not one."""
    try:
        if isinstance(raw, str):
            return int(raw.strip()) if integer else float(raw.strip())
        if isinstance(raw, int | np.integer):
            return int(raw) if integer else float(raw)
        if isinstance(raw, float | np.floating):
            if not integer:
                return float(raw)
            if float(raw).is_integer():
                return int(raw)
    except (ValueError, OverflowError):
        return None
    return None


def _convert(filt: str, p: Param, raw: object) -> float | int | str:
    """One parameter value converted (strings from the command line too) and range-checked."""
    where = f"filter {filt!r}: {p.name}"
    if p.kind == "choice":
        value = str(raw).strip() if isinstance(raw, str) else raw
        if value not in p.choices:
            raise ConfigError(f"{where} must be {p.range_text()}, got {raw!r}")
        return str(value)
    if isinstance(raw, bool):
        raise ConfigError(f"{where} must be a number in {p.range_text()}, got {raw!r}")
    number = _to_number(raw, integer=p.kind == "int")
    if number is None:
        kind = "an integer" if p.kind == "int" else "a number"
        raise ConfigError(f"{where} must be {kind} in {p.range_text()}, got {raw!r}")
    if not math.isfinite(number):
        raise ConfigError(f"{where} must be in {p.range_text()}, got {raw!r}")
    ok = True
    if p.lo is not None:
        ok &= number > p.lo if p.lo_open else number >= p.lo
    if p.hi is not None:
        ok &= number < p.hi if p.hi_open else number <= p.hi
    if not ok:
        raise ConfigError(f"{where} must be in {p.range_text()}, got {raw!r}")
    return number


def resolve_params(name: str, given: Mapping[str, object]) -> dict[str, object]:
    """Return the filter's full parameter set.

    ``given`` is converted and validated, and defaults are filled in.

    Strings (from the command line) are converted to the parameter's kind; ``-`` in a name is read
    as ``_``. Raises :class:`ConfigError` naming the filter, the parameter and its allowed range or
    choices for an unknown filter, an unknown parameter or a value out of range.
    """
    spec = _get_spec(name)
    by_name = {p.name: p for p in spec.params}
    out: dict[str, object] = {p.name: p.default for p in spec.params}
    for key, raw in given.items():
        pname = str(key).strip().replace("-", "_")
        p = by_name.get(pname)
        if p is None:
            allowed = ", ".join(by_name) if by_name else "none"
            raise ConfigError(f"filter {name!r} has no parameter {key!r} (parameters: {allowed})")
        out[pname] = _convert(name, p, raw)
    if spec.check is not None:
        spec.check(out)
    return out


def chain_label(chain: Sequence[tuple[str, Mapping[str, object]]]) -> str:
    """Return a chain's provenance label with effective parameters.

    For example ``es(alpha=0.8)>latest``.
    """
    parts = []
    for name, given in chain:
        params = resolve_params(name, given)
        inner = ",".join(f"{k}={v}" for k, v in params.items())
        parts.append(f"{name}({inner})" if inner else name)
    return ">".join(parts)


# --------------------------------------------------------------------------------------------
# Input validation and public entry points
# --------------------------------------------------------------------------------------------


def _validate(
    values: ArrayLike, var: ArrayLike, valid: ArrayLike, t_s: ArrayLike, *, need_var: bool
) -> tuple[FloatArray, FloatArray, BoolArray, FloatArray]:
    """Convert and check the arrays.

    Checked are the shapes, finite times, and (``need_var``: for quality-aware filters) var finite
    and > 0 where valid; otherwise a missing variance is read as 1 m^2.

    Returns ``(y, r, valid, t)`` with ``y`` zero and ``r`` one where not valid (so no garbage
    can leak into a sum), and ``valid`` masked by finite values.
    """
    v = np.asarray(values, dtype=np.float64)
    r = np.asarray(var, dtype=np.float64)
    m = np.asarray(valid)
    t = np.asarray(t_s, dtype=np.float64)
    if v.ndim != 3:
        raise ConfigError(f"filter values must have shape [B, K, N], got shape {v.shape}")
    if r.shape != v.shape or m.shape != v.shape:
        raise ConfigError(
            f"filter inputs disagree: values {v.shape}, var {r.shape}, valid {m.shape} "
            "(all must be [B, K, N])"
        )
    if m.dtype != np.bool_:
        raise ConfigError(f"filter valid mask must be bool, got dtype {m.dtype}")
    if t.shape != v.shape[:2]:
        raise ConfigError(
            f"filter times t_s must have shape [B, K] = {v.shape[:2]}, got shape {t.shape}"
        )
    if v.shape[1] < 1:
        raise ConfigError(f"filter windows need at least one instance, got shape {v.shape}")
    if not np.all(np.isfinite(t)):
        raise ConfigError("filter times t_s must be finite")
    if v.shape[1] > 1 and np.any(np.diff(t, axis=1) < 0):
        raise ConfigError("filter times t_s must be non-decreasing along K")
    ok = m & np.isfinite(v)
    good_r = np.isfinite(r) & (r > 0)
    if need_var and not np.all(good_r[ok]):
        raise ConfigError(
            "filter variances must be finite and > 0 wherever valid "
            "(call quality.fill_unknown_variance first)"
        )
    y = np.where(ok, v, 0.0)
    r = np.where(ok & good_r, r, 1.0)
    return y, r, ok, t


def apply_filter(
    name: str,
    values: ArrayLike,
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    **params: object,
) -> FilterOutput:
    """Apply one registered filter to ``[B, K, N]`` windows (see the module docstring for inputs).

    ``params`` are the filter's keyword parameters (validated by :func:`resolve_params`; strings
    are accepted). Returns the causal estimate at every instance.
    """
    return _apply_resolved(name, values, var, valid, t_s, resolve_params(name, params))


def _apply_resolved(
    name: str,
    values: ArrayLike,
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    params: Mapping[str, object],
) -> FilterOutput:
    """:func:`apply_filter` with parameters already resolved (:func:`resolve_params`)."""
    spec = _get_spec(name)
    y, r, ok, t = _validate(values, var, valid, t_s, need_var=spec.quality_aware)
    out = spec.func(y, r, ok, t, **params)
    est_ok = out.valid & np.isfinite(out.values)
    return FilterOutput(values=np.where(est_ok, out.values, np.nan), valid=est_ok)


def apply_chain(
    chain: Sequence[tuple[str, Mapping[str, object]]],
    values: ArrayLike,
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
) -> FilterOutput:
    """Apply ``chain`` = ``[(name, params), ...]`` in order, each stage on the previous estimates.

    The variance passes through unchanged: every stage sees the *measurement* variances ``var``,
    not a variance of the previous stage's estimate (the filters here do not propagate one). Where
    a stage makes an estimate at an instance that had no measurement (e.g. ``es`` carries over a
    missing sample), the next stage sees the gNB's most recent earlier measurement variance there
    (or, without one, :func:`tdoa_cli.model.quality.fill_unknown_variance`'s window median). An empty
    chain is the identity (``latest``).
    """
    return _apply_chain(chain, values, var, valid, t_s, latest_only=False)


def _apply_chain(
    chain: Sequence[tuple[str, Mapping[str, object]]],
    values: ArrayLike,
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    *,
    latest_only: bool,
) -> FilterOutput:
    """:func:`apply_chain`; ``latest_only``: only the last instance of the last stage is needed.

    Then a last stage in :data:`LATEST_ONLY_FILTERS` computes that instance alone (its other
    instances are not valid); every other output is that of :func:`apply_chain`.

    The inputs are checked once (:func:`_validate`); each stage then gets exactly what
    :func:`apply_filter` would pass its filter, without checking again what holds by
    construction: a stage's inputs are the previous stage's estimates (finite where valid) and
    the carried variances (finite and > 0 where valid, :func:`_carry_variance`).
    """
    all_params = [resolve_params(name, p) for name, p in chain]  # fail before any work
    need_var = any(_get_spec(name).quality_aware for name, _ in chain)
    y, r, ok, t = _validate(values, var, valid, t_s, need_var=need_var)
    out_y, out_ok = _run_stages(chain, all_params, y, r, ok, t, latest_only=latest_only)
    cur_ok = out_ok & np.isfinite(out_y)
    return FilterOutput(values=np.where(cur_ok, out_y, np.nan), valid=cur_ok)


def _run_stages(
    chain: Sequence[tuple[str, Mapping[str, object]]],
    all_params: Sequence[Mapping[str, object]],
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    latest_only: bool,
) -> tuple[FloatArray, BoolArray]:
    """Run the stages of a chain on validated inputs (:func:`_validate`'s ``y, r, ok, t``).

    Returns the last stage's raw output ``(values, valid)`` (the input when the chain is
    empty); the caller masks it with the finite values. See :func:`_apply_chain`.
    """
    meas_var = np.where(ok, r, np.nan) if len(chain) > 1 else r
    cur_y, cur_ok = y, ok  # a stage's input: values zero where not valid
    out_y, out_ok = y, ok
    for i, ((name, _), params) in enumerate(zip(chain, all_params, strict=True)):
        if i == 0:
            # _carry_variance of the first stage (every input a measurement), 1 where not valid
            stage_var = np.where(ok, np.maximum(r, MIN_VARIANCE_M2), 1.0)
        else:
            cur_ok = out_ok & np.isfinite(out_y)
            cur_y = np.where(cur_ok, out_y, 0.0)
            stage_var = np.where(cur_ok, _carry_variance(meas_var, ok, cur_ok), 1.0)
        last = latest_only and i == len(chain) - 1 and name in LATEST_ONLY_FILTERS
        stage_params = {**params, "latest_only": True} if last else params
        out = _get_spec(name).func(cur_y, stage_var, cur_ok, t, **stage_params)
        out_y, out_ok = out.values, out.valid
    return out_y, out_ok


#: Filters that can compute their latest output alone (keyword ``latest_only``): their estimate
#: at one instance is not built on their estimates at earlier ones (a fit per window end).
LATEST_ONLY_FILTERS: frozenset[str] = frozenset({"savgol", "wls-trend", "median"})
#: Largest batch of impulse rows (``[rows, K, N]`` values) in one chain call of :func:`latest_weights`.
IMPULSE_CHUNK_VALUES = 250_000


def latest_estimates(
    chain: Sequence[tuple[str, Mapping[str, object]]],
    values: ArrayLike,
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
) -> tuple[FloatArray, BoolArray]:
    """Return ``latest(apply_chain(...))``: the chain's estimates at the last instance, ``[B, N]``.

    The same values, computed with less work where the last stage allows it
    (:data:`LATEST_ONLY_FILTERS`: only the latest window end is fitted).
    """
    return latest(_apply_chain(chain, values, var, valid, t_s, latest_only=True))


#: Filters whose output is not a linear function of their inputs (no weights, no propagated
#: variance: a chain with one of them has an unknown output variance).
NONLINEAR_FILTERS: frozenset[str] = frozenset({"median"})


def chain_is_linear(chain: Sequence[tuple[str, Mapping[str, object]]]) -> bool:
    """Return whether every stage of ``chain`` is linear in the measured values.

    Linear for fixed variances, validity and times: then its latest output is ``sum_k w_k y_k``
    (:func:`latest_weights`).
    """
    return not any(name in NONLINEAR_FILTERS for name, _ in chain)


def latest_weights(
    chain: Sequence[tuple[str, Mapping[str, object]]],
    var: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
) -> FloatArray:
    """Return the weights ``w`` ``[B, K, N]`` of a linear chain's latest output on its inputs.

    The latest estimate of gNB ``n`` is ``sum_k w[b, k, n] y[b, k, n]`` (zero on missing inputs,
    NaN where the chain has no latest estimate).

    Every filter here except :data:`NONLINEAR_FILTERS` is linear in the values for given
    variances, validity and times (the gains of AGES, ivw, wls-trend and the Kalman filter depend
    on the variances only), so the weights are the chain's response to a unit impulse at each
    instance. An impulse on a missing instance has no response (every filter skips missing
    inputs), so only the impulses on instances with a measurement of some gNB run; they go
    through the chain as one batch of impulse rows (a copy of window ``b`` with the impulse at
    instance ``j``, at most :data:`IMPULSE_CHUNK_VALUES` values per call), and the last stage
    computes its latest output only where the filter allows it (:data:`LATEST_ONLY_FILTERS`).
    Every filter treats each window on its own, so the weights are those of ``K`` separate
    runs, bit for bit. Raises :class:`ConfigError` for a non-linear chain.
    """
    if not chain_is_linear(chain):
        raise ConfigError("latest_weights: the chain is not linear (median)")
    all_params = [resolve_params(name, p) for name, p in chain]  # fail before any work
    need_var = any(_get_spec(name).quality_aware for name, _ in chain)
    raw_ok = np.asarray(valid, dtype=bool)
    # checked once for the whole batch; impulse values are finite, so ok is valid itself
    _, r, ok, t = _validate(np.zeros(np.shape(raw_ok)), var, raw_ok, t_s, need_var=need_var)
    if len(chain) == 1 and chain[0][0] in _IMPULSE_RESPONSES:
        name, params = chain[0][0], all_params[0]
        try:
            if not need_var:
                return _per_distinct_window(
                    lambda rr, oo, tt: _direct_latest_weights(name, params, rr, oo, tt), r, ok, t
                )
            return _direct_latest_weights(name, params, r, ok, t)
        except np.linalg.LinAlgError:  # a singular fit: the impulse rows, as below
            pass
    b, kk, n = ok.shape
    w = np.zeros((b, kk, n))
    has = np.zeros((b, n), dtype=bool)
    # impulse rows (window, instance) in window order, instances ascending: a window's last
    # row is its latest measured instance, whose run gives the validity of the latest output
    rows_b, rows_j = np.nonzero(ok.any(axis=2))
    last_row = np.append(rows_b[1:] != rows_b[:-1], True)
    per = max(1, IMPULSE_CHUNK_VALUES // max(1, kk * n))
    for lo in range(0, len(rows_b), per):
        bi, ji = rows_b[lo : lo + per], rows_j[lo : lo + per]
        m = len(bi)
        y = np.zeros((m, kk, n))
        y[np.arange(m), ji, :] = ok[bi, ji, :]  # the unit impulse, zero where not valid
        out_y, out_ok = _run_stages(chain, all_params, y, r[bi], ok[bi], t[bi], latest_only=True)
        vals = out_y[:, -1, :]
        got = out_ok[:, -1, :] & np.isfinite(vals)
        w[bi, ji, :] = np.where(got, vals, 0.0)
        sel = last_row[lo : lo + per]
        has[bi[sel]] = got[sel]
    return np.where(has[:, None, :], np.where(ok, w, 0.0), np.nan)


#: :func:`_per_distinct_window` computes per distinct window only when at most this share of
#: the windows is distinct (else the search for them costs more than it saves).
DISTINCT_SHARE = 0.5


def _per_distinct_window(
    fn: Callable[[FloatArray, BoolArray, FloatArray], FloatArray],
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
) -> FloatArray:
    """Return ``fn(r, ok, t)`` ``[B, ...]`` for a function of the validity and times alone.

    Windows with the same validity ``ok`` and the same times ``t``, bit for bit, have the same
    result: ``fn`` runs once per distinct window and the results are copied to the others (each
    row of ``fn`` depends on its own window only, so the values are those of the whole batch,
    to the bit). A study's windows of one length share a few patterns (every instance measured,
    the same PRS periodicity), so the filters' weights that do not read the variances are
    computed for a handful of windows instead of hundreds. ``r`` is passed through.
    """
    b = ok.shape[0]
    if b < 4:
        return fn(r, ok, t)
    key = np.concatenate(
        [
            np.ascontiguousarray(ok).reshape(b, -1).view(np.uint8),
            np.ascontiguousarray(t).view(np.uint8).reshape(b, -1),
        ],
        axis=1,
    )
    rows = key.view(np.dtype((np.void, key.shape[1]))).reshape(b)  # a row's bytes, compared whole
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    if first.size > DISTINCT_SHARE * b:
        return fn(r, ok, t)
    out = fn(r[first], ok[first], t[first])
    return np.asarray(out[inverse.reshape(-1)], dtype=np.float64)


def _direct_latest_weights(
    name: str, params: Mapping[str, object], r: FloatArray, ok: BoolArray, t: FloatArray
) -> FloatArray:
    """:func:`latest_weights` of the one-stage chain ``name``, from :data:`_IMPULSE_RESPONSES`.

    ``r, ok, t`` as :func:`_validate` returns them. The same values as the impulse rows, bit for
    bit: the response function runs the filter's own arithmetic on every impulse at once, with
    the parts that do not depend on the values (gains, variances, normalisers) computed once per
    window instead of once per impulse row.
    """
    stage_var = np.where(ok, np.maximum(r, MIN_VARIANCE_M2), 1.0)  # as _run_stages' first stage
    vals, got = _IMPULSE_RESPONSES[name](stage_var, ok, t, **params)
    w = np.where(got, vals, 0.0)
    # the validity of the latest output: that of the window's last impulse row (its latest
    # measured instance); a window without any measurement has none
    inst: BoolArray = np.asarray(ok.any(axis=2), dtype=bool)
    kk = ok.shape[1]
    last_j = kk - 1 - np.argmax(inst[:, ::-1], axis=1)
    any_inst: BoolArray = np.asarray(inst.any(axis=1), dtype=bool)
    has = got[np.arange(ok.shape[0]), last_j, :] & any_inst[:, None]
    return np.where(has[:, None, :], np.where(ok, w, 0.0), np.nan)


def _es_impulses(ok: BoolArray, alpha: float, upto: int) -> tuple[FloatArray, BoolArray]:
    """Return the ``es`` outputs at instance ``upto`` of every unit impulse ``[B, K, N]``.

    Entry ``[b, j, n]`` is what :func:`_weighted_mean_recursive` (weights one) returns at
    ``upto`` for window ``b`` whose only non-zero value is 1 at ``(j, n)`` (zero for ``j >
    upto``), NaN where it has no estimate; with the estimate's validity ``[B, 1, N]``. The
    recursion's numerator of impulse ``j`` is 0 before ``j``, ``1 * 1`` at ``j`` and is then
    multiplied by the same decay factors as the window's denominator, in the same order.
    """
    b, kk, n = ok.shape
    num = np.zeros((b, kk, n))
    den = np.zeros((b, n))
    last = np.full((b, n), -1)
    powers = alpha ** np.arange(kk + 1, dtype=np.float64)
    for k in range(upto + 1):
        v = ok[:, k, :]
        wk = np.where(v, 1.0, 0.0)
        if alpha != 1.0:
            fac = np.where(v, powers[k - last], 1.0)
            num[:, :k, :] *= fac[:, None, :]
            den = fac * den + wk
        else:
            den = 1.0 * den + wk
        num[:, k, :] = 0.0 + wk * 1.0
        last = np.where(v, k, last)
    good = den > 0
    out = np.where(good[:, None, :], num / np.where(good, den, 1.0)[:, None, :], np.nan)
    return out, good[:, None, :]


def _es_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float
) -> tuple[FloatArray, BoolArray]:
    """Latest ``es`` output of every unit impulse, and whether it is valid (see :func:`_f_es`)."""
    out, good = _es_impulses(ok, alpha, ok.shape[1] - 1)
    return out, good & np.isfinite(out)


def _ages_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float
) -> tuple[FloatArray, BoolArray]:
    """Latest ``ages`` output of every unit impulse (:func:`_ages_core`, ``printed=False``)."""
    b, kk, n = ok.shape
    x = np.zeros((b, kk, n))
    x[:, -1, :] = np.where(ok[:, -1, :], 1.0, 0.0)  # the impulse value at the latest instance
    v = ok[:, -1:, :]
    if kk == 1:
        out = np.where(v, x, np.nan)
        return out, v & np.isfinite(out)
    x_pre, _ = _es_impulses(ok, alpha, kk - 2)
    m = ok[:, :-1, :].sum(axis=1, keepdims=True)  # cnt[:, k - 1]
    has_prev = m > 0
    m_safe = np.maximum(m, 1)
    p_pre = np.cumsum(np.where(ok, r, 0.0), axis=1)[:, -2:-1, :] / m_safe
    gain = p_pre / (p_pre + r[:, -1:, :])
    x_cur = x_pre + gain * (x - x_pre)
    est = np.where(v & has_prev, x_cur, np.where(v, x, x_pre))
    good = v | has_prev
    out = np.where(good, est, np.nan)
    return out, good & np.isfinite(out)


def _kalman_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, q: float, sigma_v0_mps: float
) -> tuple[FloatArray, BoolArray]:
    """Latest ``kalman`` output of every unit impulse (see :func:`_f_kalman`).

    The covariances and gains do not depend on the values: they run once per window, the two
    states once per impulse (impulse ``j``'s states are exactly zero before ``j``).
    """
    b, kk, n = ok.shape
    x0 = np.zeros((b, kk, n))
    x1 = np.zeros((b, kk, n))
    p00 = np.ones((b, n))
    p01 = np.zeros((b, n))
    p11 = np.ones((b, n))
    init = np.zeros((b, n), dtype=bool)
    v0 = sigma_v0_mps**2
    for k in range(kk):
        s0, s1 = x0[:, : k + 1, :], x1[:, : k + 1, :]
        if k > 0:
            dt = (t[:, k] - t[:, k - 1])[:, None]
            s0 = s0 + dt[:, :, None] * s1
            p00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + q * dt**3 / 3.0
            p01 = p01 + dt * p11 + q * dt**2 / 2.0
            p11 = p11 + q * dt
        v = ok[:, k, :]
        z = np.zeros((b, k + 1, n))
        z[:, k, :] = np.where(v, 1.0, 0.0)
        rk = r[:, k, :]
        upd = (v & init)[:, None, :]
        s = p00 + rk
        k0 = p00 / s
        k1 = p01 / s
        innov = z - s0
        u_x0 = s0 + k0[:, None, :] * innov
        u_x1 = s1 + k1[:, None, :] * innov
        u_p00 = (1.0 - k0) * p00
        u_p01 = (1.0 - k0) * p01
        u_p11 = p11 - k1 * p01
        start = v & ~init
        st = start[:, None, :]
        x0[:, : k + 1, :] = np.where(st, z, np.where(upd, u_x0, s0))
        x1[:, : k + 1, :] = np.where(st, 0.0, np.where(upd, u_x1, s1))
        p00 = np.where(start, rk, np.where(v & init, u_p00, p00))
        p01 = np.where(start, 0.0, np.where(v & init, u_p01, p01))
        p11 = np.where(start, v0, np.where(v & init, u_p11, p11))
        init = init | v
    out = np.where(init[:, None, :], x0, np.nan)
    return out, init[:, None, :] & np.isfinite(out)


def _des_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float, beta: float, output: str
) -> tuple[FloatArray, BoolArray]:
    """Latest ``des`` output of every unit impulse (see :func:`_f_des`).

    Which instances start or update the recursion depends on the validity only: it runs once
    per window, the level and trend once per impulse, with :func:`_f_des`'s operations in its
    order (impulse ``j``'s level and trend are exactly zero before ``j``, so they are not
    computed there).
    """
    b, kk, n = ok.shape
    level = np.zeros((b, kk, n))
    trend = np.zeros((b, kk, n))
    init = np.zeros((b, n), dtype=bool)
    for k in range(kk):
        lv, tr = level[:, : k + 1, :], trend[:, : k + 1, :]
        v = ok[:, k, :]
        x = np.zeros((b, k + 1, n))
        x[:, k, :] = np.where(v, 1.0, 0.0)
        vb = v[:, None, :]
        forecast = lv + tr
        obs = np.where(vb, x, forecast)
        new_level = alpha * obs + (1.0 - alpha) * forecast
        new_trend = beta * (new_level - lv) + (1.0 - beta) * tr
        start = (v & ~init)[:, None, :]
        ib = init[:, None, :]
        level[:, : k + 1, :] = np.where(start, x, np.where(ib, new_level, lv))
        trend[:, : k + 1, :] = np.where(start, 0.0, np.where(ib, new_trend, tr))
        init = init | v
    est = level + trend if output == "level+trend" else level
    out = np.where(init[:, None, :], est, np.nan)
    return out, init[:, None, :] & np.isfinite(out)


def _poly_latest_response(
    w: FloatArray, ok: BoolArray, t: FloatArray, *, order: int, window: int
) -> tuple[FloatArray, BoolArray]:
    """Latest end-point fit of every unit impulse (:func:`_poly_endpoint_fit`, ``latest_only``).

    The basis, the moments and the orders depend on the times and the validity only: they are
    built once per window; each impulse ``(j, n)`` then solves the same normal equations as its
    own run, with the right-hand side ``w_j phi_j`` (the one non-zero term of its moment sum),
    one solve per measured impulse instead of one per impulse row and order. Raises
    :class:`numpy.linalg.LinAlgError` where a matrix is singular (the caller then runs the
    impulse rows, whose least-squares fallback depends on the batch).
    """
    b, kk, n = ok.shape
    k = kk - 1
    lo = _window_start(k, window)
    sl = slice(lo, k + 1)
    tau = t[:, sl] - t[:, k : k + 1]  # [B, L], <= 0
    span = -tau[:, :1]
    span = np.where(span > 0, span, 1.0)
    u = 1.0 + 2.0 * tau / span
    ww = np.where(ok[:, sl, :], w[:, sl, :], 0.0)  # [B, L, N]
    count = ok[:, sl, :].sum(axis=1)  # [B, N]
    p_eff = np.minimum(order, count - 1)
    top = min(order, k - lo)
    phi = _leg.legvander(u, top)  # [B, L, m]
    m = top + 1
    outer = (phi[:, :, :, None] * phi[:, :, None, :]).reshape(b, -1, m * m)
    mom = np.matmul(ww.transpose(0, 2, 1), outer).reshape(b, n, m, m)
    good = count > 0
    # an impulse on a gNB's unmeasured entry has a zero right-hand side: estimate 0
    est = np.where(good[:, None, :], 0.0, np.nan) * np.ones((1, k + 1 - lo, 1))
    okw = ok[:, sl, :]
    for p in range(top + 1):
        sel = p_eff == p
        if not sel.any():
            continue
        eb, el, en = np.nonzero(okw & sel[:, None, :])
        mat = mom[eb, en, : p + 1, : p + 1]
        rhs = (ww[eb, el, en] * 1.0)[:, None] * phi[eb, el, : p + 1]
        coef = np.linalg.solve(mat, rhs[..., None])[..., 0]
        est[eb, el, en] = coef.sum(axis=-1)
    out = np.zeros((b, kk, n))  # impulses before the window: a zero estimate
    out[:, sl, :] = est
    out = np.where(good[:, None, :], out, np.nan)
    return out, good[:, None, :] & np.isfinite(out)


def _savgol_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, order: int, window: int
) -> tuple[FloatArray, BoolArray]:
    """Latest ``savgol`` output of every unit impulse (:func:`_f_savgol`)."""
    return _poly_latest_response(np.ones_like(r), ok, t, order=order, window=window)


def _wls_trend_response(
    r: FloatArray, ok: BoolArray, t: FloatArray, *, window: int
) -> tuple[FloatArray, BoolArray]:
    """Latest ``wls-trend`` output of every unit impulse (:func:`_f_wls_trend`)."""
    return _poly_latest_response(1.0 / r, ok, t, order=1, window=window)


#: One-stage chains whose :func:`latest_weights` have a direct form (:func:`_direct_latest_weights`):
#: filter name -> ``f(var, ok, t, **params) -> (latest output of every unit impulse [B, K, N],
#: its validity)``, the same arithmetic as the filter's run on each impulse.
_IMPULSE_RESPONSES: dict[str, Callable[..., tuple[FloatArray, BoolArray]]] = {
    "es": _es_response,
    "des": _des_response,
    "ages": _ages_response,
    "kalman": _kalman_response,
    "savgol": _savgol_response,
    "wls-trend": _wls_trend_response,
}


def latest(out: FilterOutput) -> tuple[FloatArray, BoolArray]:
    """Return the estimates at each window's last instance: ``([B, N] values, [B, N] valid)``."""
    return out.values[:, -1, :].copy(), out.valid[:, -1, :].copy()


def _carry_variance(meas_var: FloatArray, meas_ok: BoolArray, est_ok: BoolArray) -> FloatArray:
    """Return the variances for a stage's inputs ``est_ok``.

    The measurement's own where it exists, else the most recent earlier one of the same gNB, else
    the window median (via fill_unknown_variance).
    """
    if est_ok is meas_ok or np.array_equal(est_ok, meas_ok):
        # every input is a measurement with its own variance (the first stage): what the general
        # path returns, without the carry-over and fill passes (meas_var is finite > 0 there)
        return np.where(meas_ok, np.maximum(meas_var, MIN_VARIANCE_M2), np.nan)
    k = meas_var.shape[1]
    idx = np.arange(k)[None, :, None]
    last = np.maximum.accumulate(np.where(meas_ok, idx, -1), axis=1)
    has = last >= 0
    carried = np.take_along_axis(meas_var, np.maximum(last, 0), axis=1)
    carried = np.where(has, carried, np.nan)
    return fill_unknown_variance(np.where(est_ok, carried, np.nan), est_ok)


# --------------------------------------------------------------------------------------------
# Helpers (all vectorised over windows and gNBs; loops only over K <= 32 instances)
# --------------------------------------------------------------------------------------------


def _window_start(k: int, window: int) -> int:
    return 0 if window <= 0 else max(0, k - window + 1)


def _weighted_mean(
    y: FloatArray, ok: BoolArray, w: FloatArray, *, alpha: float, window: int
) -> tuple[FloatArray, BoolArray]:
    """Compute the causal decaying weighted mean, ``[B, K, N]``.

    It is ``sum_i a_i w_i y_i / sum_i a_i w_i`` over valid ``i`` in the window ending at ``k``,
    with ``a_i = alpha^(k - i)``.

    The decay is computed relative to the most recent valid instance ``j <= k`` (``alpha^(j - i)``,
    the same ratios since the weights are normalised): the newest sample always has weight 1, so
    no sum underflows for small ``alpha``. Over all instances so far (``window=0``) this is the
    O(K) recursion ``S <- alpha^g S + w_k y_k`` at each valid ``k``, ``g`` instances after the
    previous valid one; a finite window sums directly (O(K W)).
    """
    b, kk, n = y.shape
    if window <= 0 or window >= kk:
        return _weighted_mean_recursive(y, ok, w, alpha=alpha)
    idx = np.arange(kk)
    last = np.maximum.accumulate(np.where(ok, idx[None, :, None], -1), axis=1)
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    for k in range(kk):
        lo = _window_start(k, window)
        sl = slice(lo, k + 1)
        expo = np.maximum(last[:, k : k + 1, :] - idx[None, sl, None], 0)
        a = alpha**expo if alpha != 1.0 else np.ones_like(expo, dtype=np.float64)
        ww = np.where(ok[:, sl, :], a * w[:, sl, :], 0.0)
        den = ww.sum(axis=1)
        num = (ww * y[:, sl, :]).sum(axis=1)
        good = den > 0
        has[:, k, :] = good
        out[:, k, :] = np.where(good, num / np.where(good, den, 1.0), np.nan)
    return out, has


def _weighted_mean_recursive(
    y: FloatArray, ok: BoolArray, w: FloatArray, *, alpha: float
) -> tuple[FloatArray, BoolArray]:
    """Compute :func:`_weighted_mean` over all instances so far, recursively.

    The sums are relative to the newest valid sample, so the denominator never underflows.
    """
    b, kk, n = y.shape
    num = np.zeros((b, n))
    den = np.zeros((b, n))
    last = np.full((b, n), -1)
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    # alpha^g for every gap g = k - last in 1..K (np.power of the same doubles: the same values)
    powers = alpha ** np.arange(kk + 1, dtype=np.float64)
    for k in range(kk):
        v = ok[:, k, :]
        fac = np.where(v, powers[k - last], 1.0) if alpha != 1.0 else 1.0
        wk = np.where(v, w[:, k, :], 0.0)
        num = fac * num + wk * y[:, k, :]
        den = fac * den + wk
        last = np.where(v, k, last)
        good = den > 0
        has[:, k, :] = good
        out[:, k, :] = np.where(good, num / np.where(good, den, 1.0), np.nan)
    return out, has


def _poly_endpoint_fit(
    y: FloatArray,
    ok: BoolArray,
    w: FloatArray,
    t: FloatArray,
    *,
    order: int,
    window: int,
    latest_only: bool = False,
) -> tuple[FloatArray, BoolArray]:
    """Fit a causal weighted least-squares polynomial over the window ending at ``k``.

    It is evaluated at ``t_k`` (the end point), ``[B, K, N]``.

    The order is ``min(order, count - 1)`` with ``count`` the valid samples in the window (with
    ``count <= order`` the polynomial interpolates and the estimate is the latest sample). The
    basis is Legendre polynomials on the window's time span mapped to ``[-1, 1]`` (well
    conditioned normal equations); ``P_j(1) = 1``, so the end-point value is the sum of the
    coefficients. ``latest_only``: fit the last window end only (no estimate at the others).
    """
    b, kk, n = y.shape
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    for k in range(kk - 1 if latest_only else 0, kk):
        lo = _window_start(k, window)
        sl = slice(lo, k + 1)
        tau = t[:, sl] - t[:, k : k + 1]  # [B, L], <= 0
        span = -tau[:, :1]
        span = np.where(span > 0, span, 1.0)
        u = 1.0 + 2.0 * tau / span  # [-1, 1], end point at 1
        ww = np.where(ok[:, sl, :], w[:, sl, :], 0.0)  # [B, L, N]
        yy = y[:, sl, :]
        count = ok[:, sl, :].sum(axis=1)  # [B, N]
        p_eff = np.minimum(order, count - 1)
        est = np.full((b, n), np.nan)
        top = min(order, k - lo)  # highest order any (b, n) can use in this window
        # Legendre bases of lower degree are prefixes of the top one, so one set of moments
        # serves every order: M = sum_l w phi phi^T and rhs = sum_l w y phi (batched matmul).
        phi = _leg.legvander(u, top)  # [B, L, m]
        m = top + 1
        outer = (phi[:, :, :, None] * phi[:, :, None, :]).reshape(b, -1, m * m)
        mom = np.matmul(ww.transpose(0, 2, 1), outer).reshape(b, n, m, m)
        rhs_all = np.matmul((ww * yy).transpose(0, 2, 1), phi)  # [B, N, m]
        for p in range(top + 1):
            sel = p_eff == p
            if not sel.any():
                continue
            mat = np.where(sel[:, :, None, None], mom[:, :, : p + 1, : p + 1], np.eye(p + 1))
            rhs = rhs_all[:, :, : p + 1, None]
            try:
                coef = np.linalg.solve(mat, rhs)[..., 0]
            except np.linalg.LinAlgError:  # repeated times: minimum-norm least squares
                coef = (np.linalg.pinv(mat) @ rhs)[..., 0]
            est = np.where(sel, coef.sum(axis=-1), est)
        good = count > 0
        has[:, k, :] = good
        out[:, k, :] = np.where(good, est, np.nan)
    return out, has


# --------------------------------------------------------------------------------------------
# Filters
# --------------------------------------------------------------------------------------------


def _f_latest(y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray) -> FilterOutput:
    """Identity: the raw measurement at each instance (the paper's "without denoising")."""
    return FilterOutput(values=np.where(ok, y, np.nan), valid=ok.copy())


def _f_mean(
    y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray, *, window: int
) -> FilterOutput:
    """Arithmetic mean of the valid samples in the window."""
    v, h = _weighted_mean(y, ok, np.ones_like(y), alpha=1.0, window=window)
    return FilterOutput(v, h)


def _f_es(
    y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float
) -> FilterOutput:
    """Exponential smoothing (paper §III-B): ``x_k = sum w_i x_i / sum w_i``, ``w_i = alpha^(k-i)``."""
    v, h = _weighted_mean(y, ok, np.ones_like(y), alpha=alpha, window=0)
    return FilterOutput(v, h)


def _f_ivw(
    y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray, *, window: int, alpha: float
) -> FilterOutput:
    """Inverse-variance weighted mean: ``sum a_i x_i / r_i / sum a_i / r_i``, ``a_i = alpha^(k-i)``."""
    v, h = _weighted_mean(y, ok, 1.0 / r, alpha=alpha, window=window)
    return FilterOutput(v, h)


def _f_des(
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    alpha: float,
    beta: float,
    output: str,
) -> FilterOutput:
    """Holt double exponential smoothing (paper §III-B), level_1 = x_1, trend_1 = 0.

    A missing sample is replaced by the forecast ``l + b``: the level advances by the trend and
    the trend is carried over unchanged.
    """
    b, kk, n = y.shape
    level = np.zeros((b, n))
    trend = np.zeros((b, n))
    init = np.zeros((b, n), dtype=bool)
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    for k in range(kk):
        x = y[:, k, :]
        v = ok[:, k, :]
        forecast = level + trend
        obs = np.where(v, x, forecast)
        new_level = alpha * obs + (1.0 - alpha) * forecast
        new_trend = beta * (new_level - level) + (1.0 - beta) * trend
        start = v & ~init
        level = np.where(start, x, np.where(init, new_level, level))
        trend = np.where(start, 0.0, np.where(init, new_trend, trend))
        init = init | v
        est = level + trend if output == "level+trend" else level
        has[:, k, :] = init
        out[:, k, :] = np.where(init, est, np.nan)
    return FilterOutput(out, has)


def _f_median(
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    window: int,
    latest_only: bool = False,
) -> FilterOutput:
    """Median of the valid samples in the window (``np.nanmedian`` semantics, no zero padding).

    ``latest_only``: the window ending at the last instance only (no estimate at the others).
    """
    b, kk, n = y.shape
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    for k in range(kk - 1 if latest_only else 0, kk):
        sl = slice(_window_start(k, window), k + 1)
        s = np.sort(np.where(ok[:, sl, :], y[:, sl, :], np.inf), axis=1)  # invalid last
        cnt = ok[:, sl, :].sum(axis=1)
        good = cnt > 0
        lo_i = np.maximum((cnt - 1) // 2, 0)[:, None, :]
        hi_i = np.maximum(cnt // 2, 0)[:, None, :]
        a = np.take_along_axis(s, lo_i, axis=1)[:, 0, :]
        c = np.take_along_axis(s, hi_i, axis=1)[:, 0, :]
        med = np.where(good, 0.5 * (np.where(good, a, 0.0) + np.where(good, c, 0.0)), np.nan)
        has[:, k, :] = good
        out[:, k, :] = med
    return FilterOutput(out, has)


def _f_savgol(
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    order: int,
    window: int,
    latest_only: bool = False,
) -> FilterOutput:
    """Savitzky-Golay at the end point: least-squares polynomial over the window, value at t_k."""
    v, h = _poly_endpoint_fit(
        y, ok, np.ones_like(y), t, order=order, window=window, latest_only=latest_only
    )
    return FilterOutput(v, h)


def _f_wls_trend(
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    window: int,
    latest_only: bool = False,
) -> FilterOutput:
    """Straight line fitted with weights 1/r over the window, evaluated at t_k."""
    v, h = _poly_endpoint_fit(y, ok, 1.0 / r, t, order=1, window=window, latest_only=latest_only)
    return FilterOutput(v, h)


def _ages_core(
    y: FloatArray, r: FloatArray, ok: BoolArray, *, alpha: float, printed: bool
) -> FilterOutput:
    """AGES (paper Alg. 1) at every instance; ``printed`` selects the literal printed X_pre."""
    b, kk, n = y.shape
    idx = np.arange(kk)
    es_prev, _ = _weighted_mean(y, ok, np.ones_like(y), alpha=alpha, window=0)
    cnt = np.cumsum(ok, axis=1)  # valid samples up to and including k
    csum_r = np.cumsum(np.where(ok, r, 0.0), axis=1)
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    for k in range(kk):
        v = ok[:, k, :]
        x = y[:, k, :]
        if k == 0:
            has[:, 0, :] = v
            out[:, 0, :] = np.where(v, x, np.nan)
            continue
        prev_ok = ok[:, :k, :]
        m = cnt[:, k - 1, :]  # valid previous samples
        has_prev = m > 0
        m_safe = np.maximum(m, 1)
        p_pre = csum_r[:, k - 1, :] / m_safe  # mean previous variance
        if printed:
            # Alg. 1 as printed, 1-based: w_i = alpha^(K-2-i) for i = 1..K-1, sums divided by
            # K-1. With 0-based i here and K-1 = k: exponent (k+1) - 2 - (i+1) = k - 2 - i.
            w = alpha ** (k - 2 - idx[:k]).astype(np.float64)
            x_pre = np.where(prev_ok, w[None, :, None] * y[:, :k, :], 0.0).sum(axis=1) / m_safe
        else:
            x_pre = es_prev[:, k - 1, :]
        gain = p_pre / (p_pre + r[:, k, :])
        x_cur = x_pre + gain * (x - x_pre)
        est = np.where(v & has_prev, x_cur, np.where(v, x, x_pre))
        good = v | has_prev
        has[:, k, :] = good
        out[:, k, :] = np.where(good, est, np.nan)
    return FilterOutput(out, has)


def _f_ages(
    y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float
) -> FilterOutput:
    """AGES with normalised weights (the typo in Alg. 1 corrected; ``docs/background.md`` §Filter traps)."""
    return _ages_core(y, r, ok, alpha=alpha, printed=False)


def _f_ages_printed(
    y: FloatArray, r: FloatArray, ok: BoolArray, t: FloatArray, *, alpha: float
) -> FilterOutput:
    """AGES exactly as printed in Alg. 1 (X_pre divided by K-1): biased, for comparison only."""
    return _ages_core(y, r, ok, alpha=alpha, printed=True)


def _f_kalman(
    y: FloatArray,
    r: FloatArray,
    ok: BoolArray,
    t: FloatArray,
    *,
    q: float,
    sigma_v0_mps: float,
) -> FilterOutput:
    """Per-gNB constant-velocity Kalman filter, state (d, d_dot), R_k = var, filtered d at t_k.

    Continuous white-acceleration model: F = [[1, dt], [0, 1]],
    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]. Initial state (d_first, 0) with covariance
    diag(r_first, sigma_v0^2). A missing sample is a prediction only.
    """
    b, kk, n = y.shape
    x0 = np.zeros((b, n))
    x1 = np.zeros((b, n))
    p00 = np.ones((b, n))
    p01 = np.zeros((b, n))
    p11 = np.ones((b, n))
    init = np.zeros((b, n), dtype=bool)
    out = np.full((b, kk, n), np.nan)
    has = np.zeros((b, kk, n), dtype=bool)
    v0 = sigma_v0_mps**2
    for k in range(kk):
        if k > 0:
            dt = (t[:, k] - t[:, k - 1])[:, None]
            x0 = x0 + dt * x1
            p00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + q * dt**3 / 3.0
            p01 = p01 + dt * p11 + q * dt**2 / 2.0
            p11 = p11 + q * dt
        v = ok[:, k, :]
        z = y[:, k, :]
        rk = r[:, k, :]
        upd = v & init
        s = p00 + rk
        k0 = p00 / s
        k1 = p01 / s
        innov = z - x0
        u_x0 = x0 + k0 * innov
        u_x1 = x1 + k1 * innov
        u_p00 = (1.0 - k0) * p00
        u_p01 = (1.0 - k0) * p01
        u_p11 = p11 - k1 * p01
        start = v & ~init
        x0 = np.where(start, z, np.where(upd, u_x0, x0))
        x1 = np.where(start, 0.0, np.where(upd, u_x1, x1))
        p00 = np.where(start, rk, np.where(upd, u_p00, p00))
        p01 = np.where(start, 0.0, np.where(upd, u_p01, p01))
        p11 = np.where(start, v0, np.where(upd, u_p11, p11))
        init = init | v
        has[:, k, :] = init
        out[:, k, :] = np.where(init, x0, np.nan)
    return FilterOutput(out, has)


def _check_savgol(p: Mapping[str, object]) -> None:
    order = p["order"]
    window = p["window"]
    assert isinstance(order, int) and isinstance(window, int)
    if window > 0 and order >= window:
        raise ConfigError(
            f"filter 'savgol': order must be < window, got order={order}, window={window} "
            "(window=0 uses all instances so far)"
        )


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------

_ALPHA_HELP = "forgetting factor: weight alpha^(k-i) of the sample i instances before k (1 = mean)"


def _alpha(default: float, help_text: str = _ALPHA_HELP) -> Param:
    return Param("alpha", default, "float", help_text, lo=0.0, hi=1.0, lo_open=True)


def _window(help_text: str = "last W instances (0 = all instances so far)") -> Param:
    return Param("window", 0, "int", help_text, unit="instances", lo=0, hi=MAX_INSTANCES)


FILTERS: dict[str, FilterSpec] = {
    s.name: s
    for s in (
        FilterSpec(
            "latest",
            "raw measurement at each instance, no denoising (the paper's baseline)",
            (),
            False,
            _f_latest,
        ),
        FilterSpec("mean", "arithmetic mean of the window", (_window(),), False, _f_mean),
        FilterSpec(
            "es",
            "exponential smoothing, normalised weights alpha^(k-i) (paper §III-B)",
            (_alpha(0.8),),
            False,
            _f_es,
        ),
        FilterSpec(
            "des",
            "Holt double exponential smoothing, level_1 = x_1, trend_1 = 0 (paper §III-B)",
            (
                Param(
                    "alpha", 0.3, "float", "level smoothing factor", lo=0.0, hi=1.0, lo_open=True
                ),
                Param("beta", 0.1, "float", "trend smoothing factor", lo=0.0, hi=1.0, lo_open=True),
                Param(
                    "output",
                    "level+trend",
                    "choice",
                    "estimate: level+trend (paper's x = l + b) or level",
                    choices=("level+trend", "level"),
                ),
            ),
            False,
            _f_des,
        ),
        FilterSpec(
            "median",
            "median of the window (np.nanmedian semantics, not medfilt; paper §III-B)",
            (_window(),),
            False,
            _f_median,
        ),
        FilterSpec(
            "savgol",
            "Savitzky-Golay end-point polynomial fit on the instance times (paper §III-B)",
            (
                Param(
                    "order",
                    2,
                    "int",
                    "polynomial order (reduced to samples-1 when fewer samples)",
                    lo=0,
                    hi=6,
                ),
                _window(),
            ),
            False,
            _f_savgol,
            _check_savgol,
        ),
        FilterSpec(
            "ages",
            "AGES, paper Alg. 1 with weights normalised by their sum (quality-aware)",
            (_alpha(0.8),),
            True,
            _f_ages,
        ),
        FilterSpec(
            "ages-printed",
            "AGES literally as printed in Alg. 1 (sum divided by K-1; biased, comparison only)",
            (_alpha(0.8),),
            True,
            _f_ages_printed,
        ),
        FilterSpec(
            "kalman",
            "per-gNB constant-velocity Kalman filter, R_k from the quality reports",
            (
                Param(
                    "q",
                    5.0,
                    "float",
                    "white-acceleration spectral density of the range",
                    unit="m^2/s^3",
                    lo=0.0,
                ),
                Param(
                    "sigma_v0_mps",
                    50.0,
                    "float",
                    "initial range-rate standard deviation",
                    unit="m/s",
                    lo=0.0,
                    lo_open=True,
                ),
            ),
            True,
            _f_kalman,
        ),
        FilterSpec(
            "ivw",
            "inverse-variance weighted mean of the window (quality-aware)",
            (_window(), _alpha(1.0)),
            True,
            _f_ivw,
        ),
        FilterSpec(
            "wls-trend",
            "straight line fitted with weights 1/var, evaluated at the latest instance",
            (_window(),),
            True,
            _f_wls_trend,
        ),
    )
}


def parse_step(
    spec: str,
    shared: Mapping[str, object] | None = None,
    *,
    option: str = "--filter",
    also: Sequence[str] = (),
) -> tuple[str, dict[str, object]]:
    """One chain step from its command-line form ``NAME`` or ``NAME:p=v,...``.

    ``shared`` values (e.g. ``--alpha``; None = not given) fill the parameters the filter has;
    the inline ``p=v`` values win. Values stay strings: :func:`resolve_params` converts and
    validates them. ``option`` names the command-line option in error messages, ``also`` lists
    other accepted names for the message (e.g. the window estimator). Raises ConfigError.
    """
    name, _, rest = spec.partition(":")
    name = name.strip()
    if name not in FILTERS:
        choices = ", ".join([*FILTERS, *also])
        raise ConfigError(f"{option} {spec}: unknown filter {name!r}; choose from {choices}")
    pnames = {p.name for p in FILTERS[name].params}
    given: dict[str, object] = {
        k: v for k, v in (shared or {}).items() if v is not None and k in pnames
    }
    for part in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, val = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"{option} {spec}: parameters are written name=value, got {part!r}")
        given[key.strip()] = val.strip()
    return name, given
