"""The space-time window estimator.

It fits the latest position and one constant velocity of the UAV to all ``K x N`` measurements
of a window at once (``docs/background.md`` §Filter traps, last item; the natural stronger
baseline beside AGES, which smooths each gNB's distances before a snapshot fix).

Model (ENU metres, seconds; ``t_k <= 0`` with the latest instance at ``t = 0``):

    p(t_k) = p_K + v t_k
    toa:  y_kn = ||p(t_k) - a_n|| + e_kn
    rstd: m_kn = ||p(t_k) - a_n|| - ||p(t_k) - a_ref|| + e_kn - e_kref   (n != ref)
    pair: m_kp = ||p(t_k) - a_A(p)|| - ||p(t_k) - a_B(p)|| + e_kp

with independent ``e_kn ~ N(0, sigma_kn^2)``. RSTD differences are correlated through their
reference within an instance and independent across instances (block-diagonal covariance); each
instance's block is handled as in :mod:`tdoa_cli.estimation.solve`, by eliminating one common bias per
instance. An optional zero-mean Gaussian prior on ``v`` with ``(horizontal, vertical)`` sigmas
adds ``v^T diag(1/sh^2, 1/sh^2, 1/sv^2) v`` to the cost (a MAP estimate).

The estimate minimises the weighted cost by the same bound-constrained Levenberg-Marquardt
iteration as the snapshot solver (six states instead of three), started from the closed-form
snapshot start of all the window's measurements pooled as if static (:func:`~tdoa_cli.estimation.solve.
closed_form_start`) with ``v = 0``. The height bound applies to ``p_K``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.bounds import (
    as_ref,
    check_kind,
    inv_info,
    measurement_weights,
    velocity_prior_info,
)
from tdoa_cli.estimation.lsq import (
    BoolArray,
    Bounds,
    FloatArray,
    IntArray,
    Problem,
    closed_form_start,
    data_cost,
    grid_start,
    lm_core,
    make_bounds,
    make_problem,
)
from tdoa_cli.estimation.solve import (
    MIN_GNBS,
    MIN_PAIRS,
    anchors_used,
    best_of_starts_evaluated,
    check_anchors,
    check_positive_float,
    check_positive_int,
    height_limits,
    mark_bounded,
    pair_anchors,
    reject_implausible,
    start_signs,
    unsolved_fixes,
)
from tdoa_cli.model.batch import (
    STATUS_FAILED,
    STATUS_TOO_FEW,
    STATUS_VELOCITY_UNOBSERVABLE,
    Fixes,
    MeasurementKind,
    ReceiverSide,
)

#: Suggested velocity prior (horizontal, vertical) in m/s for the paper's UAVs (50-90 km/h =
#: 14-25 m/s level flight); the default of :func:`solve_window` is no prior.
SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS = (30.0, 3.0)

#: Default speed bound (m/s): a fitted velocity faster than this, or one whose covariance is not
#: finite, is not determined by the window. 100 m/s is well above any multirotor UAV (3GPP
#: TR 36.777 evaluates aerial UEs up to 160 km/h = 44 m/s) and far below the 1e5 m/s a
#: diverging fit reaches on a short window.
DEFAULT_MAX_SPEED_MPS = 100.0
#: How many standard deviations of the fitted speed above the bound mark a diverged fit: a
#: noisy but sound fit (sigma of tens of m/s on a 80 ms window) is kept.
SPEED_SIGMAS = 5.0


def solve_window(
    anchors_m: ArrayLike,
    meas_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    *,
    kind: MeasurementKind,
    ref: ArrayLike | None = None,
    velocity_prior_sigma_mps: tuple[float, float] | None = None,
    max_iter: int = 20,
    tol_m: float = 1e-4,
    z_min_m: float | None = None,
    z_max_m: float | None = None,
    receiver_side: ReceiverSide = "either",
    max_speed_mps: float = DEFAULT_MAX_SPEED_MPS,
    gate_m: float | None = None,
    anchors_b_m: ArrayLike | None = None,
) -> Fixes:
    """Fit ``(p_K, v)`` to every window of a batch (see the module docstring).

    Parameters
    ----------
    anchors_m : array_like
        ``[N, 3]`` gNB positions, ENU m.
    meas_m : array_like
        ``[B, K, N]`` ranges (``toa``) or range differences to ``ref`` (``rstd``), m.
    var_m2 : array_like
        ``[B, K, N]`` per-measurement variances, m^2 (RSTD: the reference's included),
        finite and > 0 wherever ``valid``.
    valid : array_like
        ``[B, K, N]`` bool; missing entries (and non-finite values or times) drop out.
    t_s : array_like
        ``[B, K]`` instance times, s, relative to the latest (``<= 0``; ``WindowBatch.t_s``).
    kind : MeasurementKind
        ``"toa"`` or ``"rstd"``.
    ref : array_like or None
        ``[B]`` reference column (RSTD).
    velocity_prior_sigma_mps : tuple of (float, float) or None
        ``(horizontal, vertical)`` m/s of a zero-mean velocity prior, or
        ``None`` (default: no prior; see :data:`SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS`).
    max_iter, tol_m : int and float
        Iteration limit and step tolerance (m; the velocity step counts times the
        window's time span).
    gate_m : float or None
        Plausibility gate (m), :func:`tdoa_cli.estimation.solve.reject_implausible`.
    receiver_side, z_min_m, z_max_m : ReceiverSide, float or None, float or None
        Where the receiver may be, as for the snapshot solver
        (:func:`tdoa_cli.estimation.solve.height_limits`; the bounds apply to ``p_K``).
    max_speed_mps : float
        Speed bound (m/s, > 0). A window whose fitted speed exceeds it by more than
        :data:`SPEED_SIGMAS` standard deviations of the fit along its direction (a speed the
        bound and the fit's own uncertainty cannot explain), or whose velocity covariance is
        not finite, has no determined velocity: it is solved again with
        a zero-mean velocity prior of that sigma on every axis (a regularised, damped fit), its
        position is reported with that fit's covariance, its velocity as NaN, and its status is
        ``velocity_unobservable``.
    anchors_b_m : array_like or None
        ``pair`` only (then required): ``[P, 3]`` the B anchor of each column; every
        pair measurement is used at its own instance's time; ``n_used`` counts distinct anchors.

    Returns
    -------
    Fixes
        :class:`~tdoa_cli.model.batch.Fixes` at ``t = 0``: ``position_m`` = ``p_K``, ``velocity_mps`` = ``v``,
        ``covariance_m2`` the position block of the inverse Fisher information of ``(p_K, v)`` at
        the solution (velocity unknown; with the prior's information added), ``n_used`` the distinct
        gNBs used. Without a prior, a window whose usable measurements all share one time has no
        observable velocity: it is solved as a static snapshot (``v = 0`` assumed, reported as NaN,
        position covariance of the snapshot). Too few measurements (fewer distinct gNBs than
        :data:`~tdoa_cli.estimation.solve.MIN_GNBS`, or fewer measurements than unknowns) give
        ``STATUS_TOO_FEW``.
    """
    prior = velocity_prior_info(velocity_prior_sigma_mps)
    b = np.shape(meas_m)[0] if np.ndim(meas_m) == 3 else 0
    return _solve_window(
        anchors_m,
        meas_m,
        var_m2,
        valid,
        t_s,
        kind=kind,
        ref=ref,
        prior=prior,
        has_prior=np.full(b, velocity_prior_sigma_mps is not None),
        max_iter=max_iter,
        tol_m=tol_m,
        z_min_m=z_min_m,
        z_max_m=z_max_m,
        receiver_side=receiver_side,
        max_speed_mps=max_speed_mps,
        gate_m=gate_m,
        anchors_b_m=anchors_b_m,
    )


def solve_window_priors(
    anchors_m: ArrayLike,
    meas_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    *,
    kind: MeasurementKind,
    priors: Sequence[tuple[float, float] | None],
    ref: ArrayLike | None = None,
    **kwargs: Any,
) -> list[Fixes]:
    """Return :func:`solve_window` of the same windows once per velocity prior of ``priors``.

    The windows are stacked once per prior (``len(priors) x B``, prior after prior) and fitted
    in one call, each with its own prior information, so the fit's fixed cost per call and per
    iteration is paid once. Every window is fitted on its own, as by :func:`solve_window` with
    that prior: the priors are diagonal, so a window's arithmetic is the same, up to the last
    bit where numpy's summation order depends on the batch's shape. ``kwargs``: the other
    options of :func:`solve_window`.
    """
    infos = [velocity_prior_info(p) for p in priors]
    y = np.asarray(meas_m, dtype=np.float64)
    if y.ndim != 3 or not priors:
        raise ConfigError(f"meas_m must have shape [B, K, N] and priors one entry, got {y.shape}")
    b, c = y.shape[0], len(priors)
    r = None if ref is None else np.tile(np.broadcast_to(np.asarray(ref), (b,)), c)
    fixes = _solve_window(
        anchors_m,
        np.concatenate([y] * c),
        np.concatenate([np.asarray(var_m2, dtype=np.float64)] * c),
        np.concatenate([np.asarray(valid, dtype=bool)] * c),
        np.concatenate([np.asarray(t_s, dtype=np.float64)] * c),
        kind=kind,
        ref=r,
        prior=np.repeat(np.stack(infos), b, axis=0),
        has_prior=np.repeat([p is not None for p in priors], b),
        **kwargs,
    )
    return [fixes_rows(fixes, slice(i * b, (i + 1) * b)) for i in range(c)]


def fixes_rows(fixes: Fixes, rows: slice) -> Fixes:
    """Return the fixes of the windows ``rows`` (copies)."""
    return Fixes(
        position_m=fixes.position_m[rows].copy(),
        covariance_m2=fixes.covariance_m2[rows].copy(),
        residual_rms_m=fixes.residual_rms_m[rows].copy(),
        iterations=fixes.iterations[rows].copy(),
        status=fixes.status[rows].copy(),
        n_used=fixes.n_used[rows].copy(),
        velocity_mps=None if fixes.velocity_mps is None else fixes.velocity_mps[rows].copy(),
        excluded=None if fixes.excluded is None else fixes.excluded[rows].copy(),
    )


def _solve_window(
    anchors_m: ArrayLike,
    meas_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    t_s: ArrayLike,
    *,
    kind: MeasurementKind,
    ref: ArrayLike | None,
    prior: FloatArray,
    has_prior: BoolArray,
    max_iter: int = 20,
    tol_m: float = 1e-4,
    z_min_m: float | None = None,
    z_max_m: float | None = None,
    receiver_side: ReceiverSide = "either",
    max_speed_mps: float = DEFAULT_MAX_SPEED_MPS,
    gate_m: float | None = None,
    anchors_b_m: ArrayLike | None = None,
) -> Fixes:
    """:func:`solve_window` with the prior information ``prior`` given.

    ``[3, 3]`` for every window or ``[B, 3, 3]`` per window; ``has_prior`` ``[B]``: the windows
    with a prior.
    """
    check_kind(kind)
    max_iter = check_positive_int("max_iter", max_iter)
    tol_m = check_positive_float("tol_m", tol_m)
    max_speed_mps = check_positive_float("max_speed_mps", max_speed_mps)
    a = check_anchors(anchors_m)
    ab = pair_anchors(kind, a, anchors_b_m)
    site = a if ab is None else np.concatenate([a, ab], axis=0)
    n = a.shape[0]
    y = np.asarray(meas_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    t = np.asarray(t_s, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != n or ok.shape != y.shape:
        raise ConfigError(
            f"meas_m and valid must have shape [B, K, {n}], got {y.shape} and {ok.shape}"
        )
    b, k, _ = y.shape
    if t.shape != (b, k):
        raise ConfigError(f"t_s must have shape ({b}, {k}), got {t.shape}")
    r = as_ref(0 if ref is None else ref, b, n)
    ok = ok & np.isfinite(y) & np.isfinite(t)[..., None]
    w = measurement_weights(var_m2, ok, kind=kind, ref=r)
    used: BoolArray = np.asarray(
        w > 0
    )  # [B, K, N]; RSTD: the reference counts in instances with a neighbour
    yk = np.where(used, y, 0.0)
    if kind == "rstd":
        yk[np.arange(b), :, r] = 0.0
    t0 = np.where(used.any(axis=2), t, 0.0)

    # Counting: distinct gNBs, measurements (RSTD: differences), distinct times.
    gnb_used = used.any(axis=1)  # [B, N]
    n_used = gnb_used.sum(axis=1).astype(np.int64)
    n_meas = used.sum(axis=(1, 2))
    pairs_ok = np.ones(b, dtype=bool)
    if ab is not None:
        pairs_ok = n_used >= MIN_PAIRS
        n_used = anchors_used(a, ab, np.asarray(gnb_used, dtype=bool))
    if kind == "rstd":
        n_meas = n_meas - used.any(axis=2).sum(axis=1)  # minus one reference per instance
    inst: BoolArray = np.asarray(used.any(axis=2), dtype=bool)
    t_hi = np.where(inst, t0, -np.inf).max(axis=1)
    t_lo = np.where(inst, t0, np.inf).min(axis=1)
    moving = inst.any(axis=1) & (t_hi > t_lo)
    vfix: BoolArray = ~moving & ~has_prior
    n_unknown = np.where(vfix | has_prior, 3, 6)
    enough = (n_used >= MIN_GNBS[kind]) & (n_meas >= n_unknown) & pairs_ok

    out = unsolved_fixes(b, with_velocity=True)
    out.n_used = n_used
    out.status[~enough] = STATUS_TOO_FEW
    idx = np.flatnonzero(enough)
    if idx.size == 0:
        return out
    prob = make_problem(
        a,
        yk[idx],
        w[idx],
        t0[idx],
        bias=kind == "rstd",
        prior=prior[idx] if prior.ndim == 3 else prior,
        anchors_b_m=ab,
    )
    prob = prob._replace(vfix=vfix[idx])
    lo, hi = height_limits(site, receiver_side, z_min_m, z_max_m)
    bounds = make_bounds(site, lo, hi, idx.size)
    starts = [
        np.concatenate([p0, np.zeros((idx.size, 3))], axis=1)
        for p0 in (
            grid_start(prob, bounds, sign=sign)
            if ab is not None
            else closed_form_start(
                np.tile(a, (k, 1)),
                prob.y.reshape(k * n, -1),
                prob.w.reshape(k * n, -1),
                kind=kind,
                ref_pos_m=a[r[idx]] if kind == "rstd" else None,
                bounds=bounds,
                sign=sign,
            )
            for sign in start_signs(receiver_side, bounds)
        )
    ]
    dof = (n_meas - n_unknown)[idx].astype(np.int64)
    x, iters, status, info = _fit(prob, starts, bounds, max_iter, tol_m, dof)
    # the inverse of each window's information, computed once (the velocity test reads its
    # velocity block, the covariance its position block; refitted windows are inverted again)
    inv = inv_info(info)
    lost = ~prob.vfix & _velocity_lost(x[:, 3:], inv[:, 3:, 3:], max_speed_mps)
    lost &= status != STATUS_FAILED
    if lost.any():
        li = np.flatnonzero(lost)
        sigma = (max_speed_mps, max_speed_mps)
        pl = prob.take(li)
        pl = pl._replace(prior=pl.prior + velocity_prior_info(sigma))
        sl = [np.concatenate([x0[li, :3], np.zeros((li.size, 3))], axis=1) for x0 in starts]
        xl, il, stl, infl = _fit(pl, sl, bounds.take(li), max_iter, tol_m, dof[li])
        x[li], info[li], iters[li] = xl, infl, iters[li] + il
        inv[li] = inv_info(infl)
        status[li] = np.where(stl == STATUS_FAILED, STATUS_FAILED, STATUS_VELOCITY_UNOBSERVABLE)
    chi2, sw = data_cost(x, prob)
    good = np.isfinite(x).all(axis=1) & np.isfinite(chi2) & (status != STATUS_FAILED)
    status = np.where(good, status, STATUS_FAILED)
    cov = _position_covariance(inv, info, prob.vfix)
    vel = np.where((good & ~prob.vfix & ~lost)[:, None], x[:, 3:], np.nan)
    out.position_m[idx] = np.where(good[:, None], x[:, :3], np.nan)
    assert out.velocity_mps is not None
    out.velocity_mps[idx] = vel
    out.covariance_m2[idx] = np.where(good[:, None, None], cov, np.nan)
    out.residual_rms_m[idx] = np.where(good, np.sqrt(np.maximum(chi2, 0.0) / sw), np.nan)
    out.iterations[idx] = iters
    out.status[idx] = status
    reject_implausible(out, site, gate_m, receiver_side)
    return out


def _position_covariance(inv: FloatArray, info: FloatArray, vfix: BoolArray) -> FloatArray:
    """Return the position block ``[B, 3, 3]`` of ``inv``, the inverse of the information ``info``.

    For windows with an unobservable velocity it is the inverse of the position block of
    ``info`` alone (velocity taken as known).
    """
    cov = inv[:, :3, :3].copy()
    if vfix.any():
        cov[vfix] = inv_info(info[vfix, :3, :3])
    return np.asarray(cov, dtype=np.float64)


def _fit(
    prob: Problem,
    starts: list[FloatArray],
    bounds: Bounds,
    max_iter: int,
    tol_m: float,
    dof: IntArray,
) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
    """Fit from the best of the starts; mark the bounded status.

    Also returns the information ``[B, 6, 6]`` at the solution (zero state where it failed).
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        # the information at the kept solution comes with it (not evaluated again; where the
        # solution is not finite the fit fails and it is not used)
        x, iters, status, _, info = best_of_starts_evaluated(
            lambda pp, xs, bb: lm_core(pp, xs, bb, max_iter=max_iter, tol_m=tol_m),
            prob,
            starts,
            bounds,
            dof,
        )
        ok: BoolArray = np.asarray(np.isfinite(x).all(axis=1), dtype=bool)
        status = np.where(ok, mark_bounded(status, x[:, 2], bounds, 10 * tol_m), STATUS_FAILED)
    return x, iters, status, info


def _velocity_lost(v: FloatArray, cov_v: FloatArray, max_speed_mps: float) -> BoolArray:
    """Return the windows ``[B]`` whose fitted velocity is not determined.

    The velocity is ``[B, 3]`` (covariance ``[B, 3, 3]``); undetermined means not finite, a
    singular covariance, or faster than the bound by more than :data:`SPEED_SIGMAS` of its own
    standard deviation along its direction.
    """
    fin: BoolArray = np.asarray(
        np.isfinite(v).all(axis=1) & np.isfinite(cov_v.reshape(len(v), -1)).all(axis=1)
    )
    vv = np.where(fin[:, None], v, 0.0)
    cc = np.where(fin[:, None, None], cov_v, 0.0)
    speed = np.linalg.norm(vv, axis=1)
    u = vv / np.maximum(speed, 1e-300)[:, None]
    sd = np.sqrt(np.maximum(np.einsum("bi,bij,bj->b", u, cc, u), 0.0))
    return np.asarray(~fin | (speed - max_speed_mps > SPEED_SIGMAS * sd), dtype=bool)
