"""Batched position solvers for TOA ranges and RSTD range differences (paper §IV; ``docs/background.md`` §Position bound).

Measurements are metres after RTD removal (:func:`tdoa_cli.model.batch.corrected_ranges_m`):

``toa``
    ``y_n = ||p - a_n|| + e_n`` (the paper's per-gNB "distances", §III-A; no clock bias).
``pair``
    ``m_p = ||p - a_A(p)|| - ||p - a_B(p)|| + e_p``, one independent noise per pair measurement
    (``anchors_b_m`` gives the B anchor of each column): plain weighted least squares, no bias
    and no reference; started from the best point of a coarse grid (:func:`grid_start`).
``rstd``
    ``m_n = ||p - a_n|| - ||p - a_ref|| + e_n - e_ref`` for ``n != ref`` (the reference column is
    ignored), solved by generalised least squares with the difference covariance
    ``R = diag(sigma_n^2, n != ref) + sigma_ref^2 11^T``. We use the equivalent reference-free
    form: pseudo-ranges ``y_n = m_n`` (``y_ref = 0``) with one unknown common bias ``b`` that is
    eliminated in closed form, so the cost is
    ``chi^2(p) = sum_n w_n r_n^2 - (sum_n w_n r_n)^2 / sum_n w_n`` with ``r_n = y_n - d_n(p)``,
    ``w_n = 1/sigma_n^2`` over the reference and the valid neighbours. This equals
    ``r_diff^T R^-1 r_diff`` exactly (Sherman-Morrison) and does not depend on the reference.

Methods (``method=``):

``gn`` (default)
    Weighted Gauss-Newton with Levenberg-Marquardt damping (Marquardt's diagonal scaling,
    per-window damping ``lambda``: x0.1 on an accepted step, x10 on a rejected one), batched
    over windows; converged when an accepted step is shorter than ``tol_m``.
``gd``
    The paper's plain fixed-step gradient descent (§IV cites it without its parameters):
    ``p <- p + gd_step * g / sum(w)`` with ``g = sum_n w_n ubar_n rbar_n`` the negative
    half-gradient of ``chi^2``; dividing by the total weight makes ``gd_step`` dimensionless and
    the iteration stable for ``0 < gd_step < 2`` whatever the variances. It stops when a step is
    shorter than ``gd_tol_m`` or after ``gd_max_iter`` iterations.

Both start from a closed-form linearised solution (:func:`closed_form_start`) and keep the UAV
above the gNB plane: ``z >= z_min_m`` (default: highest gNB + :data:`Z_MARGIN_M`). Gauss-Newton
enforces it as a bound (active set: a step that would cross it is replaced by the constrained
Gauss-Newton step with ``z`` on the bound); gradient descent projects. gNBs at 0-5 m and a UAV at
20-30 m are nearly coplanar, so the cost has a mirror minimum below the gNB plane (``docs/background.md``
§Position bound); the bound excludes it.

The covariance of a fix is the inverse Fisher information at the solution
(:mod:`tdoa_cli.estimation.bounds`), not scaled by the residuals.
"""

from __future__ import annotations

from typing import Literal, cast

import numpy as np
from numpy.typing import ArrayLike

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.bounds import as_ref, check_kind, inv_info, measurement_weights
from tdoa_cli.estimation.lsq import (
    BoolArray,
    Bounds,
    FloatArray,
    IntArray,
    Problem,
    Runner,
    closed_form_start,
    evaluate,
    gd_core,
    grid_start,
    iterate_with_restart,
    lm_core,
    make_bounds,
    make_problem,
    site_scale_m,
)
from tdoa_cli.model.batch import (
    RECEIVER_SIDES,
    SOLVED_STATUSES,
    STATUS_BOUNDED,
    STATUS_CONVERGED,
    STATUS_FAILED,
    STATUS_OUTSIDE_GATE,
    STATUS_TOO_FEW,
    Fixes,
    MeasurementKind,
    ReceiverSide,
)

SolverMethod = Literal["gn", "gd"]
METHODS: tuple[SolverMethod, ...] = ("gn", "gd")

#: Two candidate fixes (one from each side of the anchors) whose costs differ by less than this
#: share of the larger are a tie: the data cannot tell the side (exactly coplanar anchors give
#: mirror images with equal costs); the one above is then taken.
TIE_RTOL = 1e-9
#: With the side not declared, the fix below the anchors is taken only when its cost is lower
#: than the fix above by more than this chi-square margin (times the reduced chi-square of the
#: fix above where that exceeds 1, so wrong weights do not decide): a likelihood ratio of about
#: 90:1. Below that the data cannot tell the side of nearly coplanar anchors (gNBs at 0-5 m
#: under a UAV at 20-30 m): the fix above is kept and the window counted as side-ambiguous.
SIDE_MARGIN_CHI2 = 9.0
#: Fewest gNBs for a snapshot fix: TOA 3 (the height bound resolves the two-fold ambiguity of
#: three spheres), RSTD 4 including the reference (three differences), pair 4 distinct anchors
#: (with at least :data:`MIN_PAIRS` pairs: then the pairs' rows ``u_A - u_B`` span 3-D).
MIN_GNBS = {"toa": 3, "rstd": 4, "pair": 4}
MIN_PAIRS = 3

#: Gradient-descent defaults (see ``docs/solvers.md`` for how they were chosen and measured).
GD_STEP = 1.0
GD_MAX_ITER = 50000
GD_TOL_M = 1e-7


def height_limits(
    anchors_m: FloatArray,
    receiver_side: ReceiverSide = "either",
    z_min_m: float | None = None,
    z_max_m: float | None = None,
) -> tuple[float, float]:
    """Return the receiver's height bounds ``(lo, hi)`` in m (``-inf``/``inf``: none).

    ``receiver_side`` is what the log declares: ``"above"`` every anchor (a UAV over ground
    gNBs: ``lo`` = the highest anchor), ``"below"`` every anchor (``hi`` = the lowest one) or
    ``"either"`` (no bound; the solver then tries both sides of the anchors, see :func:`solve`).
    An explicit ``z_min_m`` / ``z_max_m`` replaces the side's bound on that side (``-inf`` /
    ``inf`` removes it).
    """
    if receiver_side not in RECEIVER_SIDES:
        raise ConfigError(
            f"receiver side must be one of {', '.join(RECEIVER_SIDES)}, got {receiver_side!r}"
        )
    lo, hi = -np.inf, np.inf
    if receiver_side == "above":
        lo = float(anchors_m[:, 2].max())
    elif receiver_side == "below":
        hi = float(anchors_m[:, 2].min())
    for name, v in (("z_min_m", z_min_m), ("z_max_m", z_max_m)):
        if v is not None and np.isnan(float(v)):
            raise ConfigError(f"{name} must be a height in m (or -inf/inf), got {v}")
    if z_min_m is not None:
        lo = float(z_min_m)
    if z_max_m is not None:
        hi = float(z_max_m)
    if not lo < hi or lo == np.inf or hi == -np.inf:
        raise ConfigError(
            f"the height bounds leave no room: z_min {lo:g} m, z_max {hi:g} m (receiver side "
            f"{receiver_side}); widen --z-min-m/--z-max-m or change --receiver-side"
        )
    return lo, hi


def check_positive_int(name: str, value: int) -> int:
    """Return ``value`` as an int, or raise :class:`ConfigError` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def check_positive_float(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise :class:`ConfigError` unless it is in (0, inf)."""
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be in (0, inf), got {value!r}")
    return v


def check_anchors(anchors_m: ArrayLike) -> FloatArray:
    """Return the anchors as a float array ``[N, 3]`` (m), or raise :class:`ConfigError`.

    The anchors must have shape ``[N, 3]`` with ``N >= 1`` and be finite.
    """
    a = np.asarray(anchors_m, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
        raise ConfigError(f"anchors_m must have shape [N, 3], got {a.shape}")
    if not np.isfinite(a).all():
        raise ConfigError("anchors_m must be finite")
    return a


def pair_anchors(
    kind: str, anchors_m: FloatArray, anchors_b_m: ArrayLike | None
) -> FloatArray | None:
    """Return the checked B anchors ``[P, 3]`` of a pair problem (None for the other kinds)."""
    if (kind == "pair") != (anchors_b_m is not None):
        raise ConfigError("anchors_b_m is required for kind pair and only for it")
    if anchors_b_m is None:
        return None
    ab = check_anchors(anchors_b_m)
    if ab.shape != anchors_m.shape:
        raise ConfigError(
            f"anchors_b_m must have the shape of anchors_m {anchors_m.shape}, got {ab.shape}"
        )
    return ab


def anchors_used(a: FloatArray, ab: FloatArray, used: BoolArray) -> IntArray:
    """Distinct anchors ``[B]`` of the pair columns that are ``used`` (``[B, P]``)."""
    every = np.concatenate([a, ab], axis=0)
    _, inv = np.unique(every, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    p = a.shape[0]
    m = int(inv.max()) + 1
    hit = np.zeros((used.shape[0], m), dtype=bool)
    rows = np.nonzero(used)
    hit[rows[0], inv[rows[1]]] = True
    hit[rows[0], inv[p + rows[1]]] = True
    return np.asarray(hit.sum(axis=1), dtype=np.int64)


def unsolved_fixes(b: int, with_velocity: bool) -> Fixes:
    """Make a batch of ``b`` fixes with every window marked failed (callers overwrite rows)."""
    return Fixes(
        position_m=np.full((b, 3), np.nan),
        covariance_m2=np.full((b, 3, 3), np.nan),
        residual_rms_m=np.full(b, np.nan),
        iterations=np.zeros(b, dtype=np.int64),
        status=np.full(b, STATUS_FAILED, dtype=np.int64),
        n_used=np.zeros(b, dtype=np.int64),
        velocity_mps=np.full((b, 3), np.nan) if with_velocity else None,
    )


def solve(
    anchors_m: ArrayLike,
    meas_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    ref: ArrayLike | None = None,
    method: str = "gn",
    max_iter: int = 20,
    tol_m: float = 1e-4,
    z_min_m: float | None = None,
    z_max_m: float | None = None,
    receiver_side: ReceiverSide = "either",
    gd_step: float = GD_STEP,
    gd_max_iter: int = GD_MAX_ITER,
    gd_tol_m: float = GD_TOL_M,
    gate_m: float | None = None,
    anchors_b_m: ArrayLike | None = None,
    clock_bias: bool = False,
) -> Fixes:
    """Solve ``B`` snapshot position fixes (batched; see the module docstring for the models).

    Parameters
    ----------
    anchors_m : array_like
        ``[N, 3]`` gNB positions, ENU m.
    meas_m : array_like
        ``[B, N]`` ranges (``toa``) or range differences ``d_n - d_ref`` (``rstd``), m.
    var_m2 : array_like
        ``[B, N]`` per-gNB measurement variances, m^2 (RSTD: the reference's included),
        finite and > 0 wherever ``valid``.
    valid : array_like
        ``[B, N]`` bool; a measurement is used where valid and finite (RSTD: the reference
        column's flag is ignored).
    kind : MeasurementKind
        ``"toa"`` or ``"rstd"``.
    ref : array_like or None
        ``[B]`` (or scalar) reference column, RSTD only.
    method : SolverMethod
        ``"gn"`` (Gauss-Newton / Levenberg-Marquardt) or ``"gd"`` (fixed-step descent).
    max_iter, tol_m : int and float
        GN iteration limit (>= 1) and step tolerance (m, > 0).
    receiver_side, z_min_m, z_max_m : ReceiverSide, float or None, float or None
        Where the receiver may be (:func:`height_limits`). With
        ``"either"`` and no explicit bound the solver runs from a start on each side of the
        anchors and keeps the fix with the lower cost (a tie, as with coplanar anchors, takes
        the one above); a declared side bounds the height at the anchors' top (``above``) or
        bottom (``below``). A fix that ends on a bound has ``STATUS_BOUNDED``.
    gd_step, gd_max_iter, gd_tol_m : float, int and float
        GD step (dimensionless, in (0, 2)), iteration limit and
        step tolerance (m).
    gate_m : float or None
        Plausibility gate (m), see :func:`reject_implausible`; default
        :func:`gate_radius_m`.
    anchors_b_m : array_like or None
        ``pair`` only (then required): ``[P, 3]`` the B anchor of each column
        (``anchors_m`` the A anchor); ``meas_m`` holds ``d_A - d_B``. ``n_used`` counts the
        distinct anchors of the pairs used; heights, bounds and gate use every anchor.
    clock_bias : bool
        TOA only: estimate one unknown receiver clock bias per fix (pseudo-range form
        ``y_n = ||p - a_n|| + b``, the bias machinery of RSTD; needs 4 gNBs). The ranges are
        shifted by the best-weighted gNB's so the RSTD closed-form start applies; the fix does
        not depend on the shift (the bias absorbs it).

    Returns
    -------
    Fixes
        :class:`~tdoa_cli.model.batch.Fixes` with ``covariance_m2`` the inverse Fisher information at the
        solution, ``residual_rms_m = sqrt(chi^2 / sum w)``, ``n_used`` the gNBs used (RSTD: with the
        reference). Windows with fewer than :data:`MIN_GNBS` gNBs are ``STATUS_TOO_FEW`` (NaN
        position); non-finite results are ``STATUS_FAILED``.
    """
    check_kind(kind)
    if method not in METHODS:
        raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    max_iter = check_positive_int("max_iter", max_iter)
    tol_m = check_positive_float("tol_m", tol_m)
    gd_max_iter = check_positive_int("gd_max_iter", gd_max_iter)
    gd_tol_m = check_positive_float("gd_tol_m", gd_tol_m)
    if not (0.0 < float(gd_step) < 2.0):
        raise ConfigError(f"gd_step must be in (0, 2), got {gd_step!r}")
    a = check_anchors(anchors_m)
    ab = pair_anchors(kind, a, anchors_b_m)
    site = a if ab is None else np.concatenate([a, ab], axis=0)
    n = a.shape[0]
    y = np.asarray(meas_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if y.ndim != 2 or y.shape[1] != n or ok.shape != y.shape:
        raise ConfigError(
            f"meas_m and valid must have shape [B, {n}], got {y.shape} and {ok.shape}"
        )
    b = y.shape[0]
    r = as_ref(0 if ref is None else ref, b, n)
    ok = ok & np.isfinite(y)
    w = measurement_weights(var_m2, ok, kind=kind, ref=r)
    yk = np.where(w > 0, y, 0.0)
    if kind == "rstd":
        yk[np.arange(b), r] = 0.0
    solve_kind = cast(MeasurementKind, kind)  # validated by check_kind
    if clock_bias and kind == "toa":
        r = np.argmax(w, axis=1).astype(np.int64)
        yk = np.where(w > 0, yk - yk[np.arange(b), r][:, None], 0.0)
        solve_kind = "rstd"
    prob = make_problem(
        a, yk[:, None, :], w[:, None, :], np.zeros((b, 1)), bias=solve_kind == "rstd", anchors_b_m=ab
    )
    n_used = (w > 0).sum(axis=1).astype(np.int64)
    enough = n_used >= MIN_GNBS[solve_kind]
    if ab is not None:
        enough = n_used >= MIN_PAIRS
        n_used = anchors_used(a, ab, w > 0)
        enough &= n_used >= MIN_GNBS[kind]
    lo, hi = height_limits(site, receiver_side, z_min_m, z_max_m)
    fixes = _solve_problem(
        prob,
        n_used,
        enough,
        make_bounds(site, lo, hi, b),
        receiver_side,
        kind=solve_kind,
        ref=r,
        method=method,
        max_iter=max_iter,
        tol_m=tol_m,
        gd=(float(gd_step), gd_max_iter, gd_tol_m),
    )
    reject_implausible(fixes, site, gate_m, receiver_side)
    return fixes


#: The default plausibility gate as a multiple of the site's extent (:func:`gate_radius_m`).
GATE_SITE_FACTOR = 3.0
#: With the receiver declared above every anchor (a UAV over ground gNBs) the default gate
#: upwards is at least this (m): TR 36.777 evaluates aerial UEs up to 300 m.
UAV_GATE_UP_M = 500.0


def gate_radius_m(anchors_m: ArrayLike, gate_m: float | None = None) -> float:
    """Return the plausibility gate (m).

    It is ``gate_m``, or :data:`GATE_SITE_FACTOR` x the site's extent (the larger of its horizontal radius, :func:`~tdoa_cli.estimation.lsq.site_scale_m`, and
    the anchors' height spread): 360 m for the paper's 120 m disc, about 17 m for a room 11 m
    across. No floor: the gate follows the site, from a room to a city.
    """
    if gate_m is not None:
        g = float(gate_m)
        if not (np.isfinite(g) and g > 0):
            raise ConfigError(f"gate_m must be a distance > 0 m, got {gate_m!r}")
        return g
    a = np.asarray(anchors_m, dtype=np.float64)
    if not len(a):
        return np.inf
    spread = float(a[:, 2].max() - a[:, 2].min())
    return GATE_SITE_FACTOR * max(site_scale_m(a), spread)


def reject_implausible(
    fixes: Fixes,
    anchors_m: ArrayLike,
    gate_m: float | None = None,
    receiver_side: ReceiverSide = "either",
) -> int:
    """Mark solved fixes that cannot be trusted as unsolved, in place.

    Two checks, both on fixes that have a position: (1) the position is outside the plausible
    region — horizontally farther than the gate (:func:`gate_radius_m`) from the anchors'
    centroid, or farther than the gate above the highest anchor or below the lowest one
    (``STATUS_OUTSIDE_GATE``; with the default gate and the receiver declared ``above``, the gate
    upwards is at least :data:`UAV_GATE_UP_M`; an explicit ``gate_m`` applies everywhere). RSTD hyperbolae have far-field branches along which noisy
    differences can lead Gauss-Newton kilometres away with a small residual; the LMF knows the
    receiver is near the anchors that serve it. (2) The covariance is not finite (degenerate
    geometry: the fix is not determined; ``STATUS_FAILED``). Returns how many fixes were
    rejected.
    """
    a = np.asarray(anchors_m, dtype=np.float64)
    limit = gate_radius_m(a, gate_m)
    pos = fixes.position_m
    solved = np.isin(fixes.status, SOLVED_STATUSES)
    finite = np.asarray(np.isfinite(pos).all(axis=1))
    with np.errstate(invalid="ignore", over="ignore"):
        horiz = np.linalg.norm(
            np.where(finite[:, None], pos[:, :2], 0.0) - a[:, :2].mean(axis=0), axis=1
        )
        z = np.where(finite, pos[:, 2], 0.0)
        up = z - float(a[:, 2].max())
        down = float(a[:, 2].min()) - z
    up_limit = max(limit, UAV_GATE_UP_M) if gate_m is None and receiver_side == "above" else limit
    far = finite & ((horiz > limit) | (up > up_limit) | (down > limit))
    bad_cov = ~np.isfinite(fixes.covariance_m2.reshape(len(pos), -1)).all(axis=1)
    out = solved & (far | bad_cov | ~finite)
    n = int(out.sum())
    if n:
        fixes.position_m[out] = np.nan
        fixes.covariance_m2[out] = np.nan
        if fixes.velocity_mps is not None:
            fixes.velocity_mps[out] = np.nan
        fixes.status[out] = np.where(far[out], STATUS_OUTSIDE_GATE, STATUS_FAILED)
    return n


def _solve_problem(
    prob: Problem,
    n_used: IntArray,
    enough: BoolArray,
    bounds: Bounds,
    receiver_side: ReceiverSide,
    *,
    kind: MeasurementKind,
    ref: IntArray,
    method: SolverMethod,
    max_iter: int,
    tol_m: float,
    gd: tuple[float, int, float],
) -> Fixes:
    """Start, iterate and package snapshot fixes (shared by :func:`solve` and :func:`solve_one`)."""
    b = prob.y.shape[2]
    out = unsolved_fixes(b, with_velocity=False)
    out.n_used = n_used
    out.status[~enough] = STATUS_TOO_FEW
    idx = np.flatnonzero(enough)
    if idx.size == 0:
        return out
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _solve_subset(
            prob, idx, out, bounds, receiver_side, kind, ref, method, max_iter, tol_m, gd
        )


def start_signs(receiver_side: ReceiverSide, bounds: Bounds) -> tuple[float, ...]:
    """Return the sides (``+1`` above the anchors, ``-1`` below) the iteration starts from.

    Both when the side is not declared and the bounds leave room on both sides of the anchors.
    """
    if receiver_side == "above":
        return (1.0,)
    if receiver_side == "below":
        return (-1.0,)
    return (1.0, -1.0)


def best_of_starts_evaluated(
    run: Runner,
    prob: Problem,
    starts: list[FloatArray],
    bounds: Bounds,
    dof: IntArray | None = None,
) -> tuple[FloatArray, IntArray, IntArray, FloatArray, FloatArray]:
    """Iterate from each start ``[B, S]`` and keep, per window, the solution of lowest cost.

    Each run includes the restart near a bound. The first start wins ties (:data:`TIE_RTOL`) and, when the
    degrees of freedom ``dof`` ``[B]`` are given, keeps its place unless a later one is better
    by :data:`SIDE_MARGIN_CHI2` (scaled by the first's reduced chi-square where above 1). The
    iteration count and status are those of the run that was kept.

    Returns the solution ``[B, S]``, iterations and status ``[B]``, and the cost ``[B]`` and
    information ``[B, S, S]`` of :func:`~tdoa_cli.estimation.lsq.evaluate` (``newton=False``:
    the Gauss-Newton matrix, the Fisher information) at the kept solution with its non-finite
    entries set to 0: the evaluation that chose between the starts, so the caller need not
    repeat it (where the solution is finite, the same numbers as evaluating it again).
    """
    best: tuple[FloatArray, IntArray, IntArray, FloatArray, FloatArray] | None = None
    best_cost = np.full(starts[0].shape[0], np.inf)
    margin = np.zeros(starts[0].shape[0])
    for x0 in starts:
        x, iters, status = iterate_with_restart(run, prob, x0, bounds)
        raw, info, _ = evaluate(np.where(np.isfinite(x), x, 0.0), prob, newton=False)
        cost = np.where(np.isfinite(x).all(axis=1) & (status != STATUS_FAILED), raw, np.inf)
        if best is None:
            best, best_cost = (x, iters, status, raw, info), cost
            if dof is not None:
                red = np.where(np.isfinite(cost), cost, 0.0) / np.maximum(dof, 1)
                margin = SIDE_MARGIN_CHI2 * np.maximum(red, 1.0)
            continue
        tol = TIE_RTOL * np.maximum(np.abs(best_cost), 1.0) + margin
        take = cost < best_cost - np.where(np.isfinite(best_cost), tol, 0.0)
        bx, bi, bs, br, ba = best
        best = (
            np.where(take[:, None], x, bx),
            np.where(take, iters, bi),
            np.where(take, status, bs),
            np.where(take, raw, br),
            np.where(take[:, None, None], info, ba),
        )
        best_cost = np.where(take, cost, best_cost)
    assert best is not None
    return best


def mark_bounded(status: IntArray, z: FloatArray, bounds: Bounds, tol_m: float) -> IntArray:
    """``STATUS_BOUNDED`` for converged fixes whose height sits on a finite bound."""
    eps = np.maximum(tol_m, 1e-9 * np.maximum(np.abs(z), 1.0))
    with np.errstate(invalid="ignore"):
        on = (np.isfinite(bounds.lo) & (z - bounds.lo <= eps)) | (
            np.isfinite(bounds.hi) & (bounds.hi - z <= eps)
        )
    return np.where(on & (status == STATUS_CONVERGED), STATUS_BOUNDED, status)


def _solve_subset(
    prob: Problem,
    idx: IntArray,
    out: Fixes,
    bounds: Bounds,
    receiver_side: ReceiverSide,
    kind: MeasurementKind,
    ref: IntArray,
    method: SolverMethod,
    max_iter: int,
    tol_m: float,
    gd: tuple[float, int, float],
) -> Fixes:
    p = prob.take(idx)
    bd = bounds.take(idx)
    pair = p.anchors_b is not None
    starts = [
        grid_start(p, bd, sign=sign)
        if pair
        else closed_form_start(
            p.anchors,
            p.y[0],
            p.w[0],
            kind=kind,
            ref_pos_m=p.anchors[ref[idx]] if kind == "rstd" else None,
            bounds=bd,
            sign=sign,
        )
        for sign in start_signs(receiver_side, bd)
    ]

    def run(pp: Problem, xs: FloatArray, bb: Bounds) -> tuple[FloatArray, IntArray, IntArray]:
        if method == "gn":
            return lm_core(pp, xs, bb, max_iter=max_iter, tol_m=tol_m)
        return gd_core(pp, xs, bb, step=gd[0], max_iter=gd[1], tol_m=gd[2])

    n_meas = (p.w[0] > 0).sum(axis=0) if pair else out.n_used[idx]
    dof = n_meas - 3 - (1 if kind == "rstd" else 0)
    # the cost of the kept starts is the data cost (no prior for positions) and their
    # information the Gauss-Newton matrix: not evaluated again (where they are not finite the
    # fix fails and neither is used)
    x, iters, status, chi2, info = best_of_starts_evaluated(run, p, starts, bd, dof)
    sw = np.asarray(p.w.sum(axis=(0, 1)))
    good = np.isfinite(x).all(axis=1) & np.isfinite(chi2) & (status != STATUS_FAILED)
    status = np.where(good, mark_bounded(status, x[:, 2], bd, 10 * tol_m), STATUS_FAILED)
    cov = inv_info(info)
    out.position_m[idx] = np.where(good[:, None], x, np.nan)
    out.covariance_m2[idx] = np.where(good[:, None, None], cov, np.nan)
    out.residual_rms_m[idx] = np.where(good, np.sqrt(np.maximum(chi2, 0.0) / sw), np.nan)
    out.iterations[idx] = iters
    out.status[idx] = status
    return out


def solve_one(
    anchors_m: ArrayLike,
    meas_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: MeasurementKind,
    ref: int = 0,
    method: SolverMethod = "gn",
    max_iter: int = 20,
    tol_m: float = 1e-4,
    z_min_m: float | None = None,
    z_max_m: float | None = None,
    receiver_side: ReceiverSide = "either",
    gd_step: float = GD_STEP,
    gd_max_iter: int = GD_MAX_ITER,
    gd_tol_m: float = GD_TOL_M,
) -> Fixes:
    """Solve one window (the LMF's latency case).

    ``meas_m``, ``var_m2``, ``valid`` are ``[N]``, ``ref`` an int. Same code and parameters as
    :func:`solve`; returns ``Fixes`` of length 1.
    """
    return solve(
        anchors_m,
        np.asarray(meas_m, dtype=np.float64)[None, :],
        np.asarray(var_m2, dtype=np.float64)[None, :],
        np.asarray(valid, dtype=bool)[None, :],
        kind=kind,
        ref=np.array([ref], dtype=np.int64),
        method=method,
        max_iter=max_iter,
        tol_m=tol_m,
        z_min_m=z_min_m,
        z_max_m=z_max_m,
        receiver_side=receiver_side,
        gd_step=gd_step,
        gd_max_iter=gd_max_iter,
        gd_tol_m=gd_tol_m,
    )
