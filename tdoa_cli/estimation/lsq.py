"""The shared batched least-squares core of the position solvers and the window estimator.

One problem layout (:class:`Problem`: windows on the last axis), one cost with an optional
common bias per instance eliminated in closed form (RSTD), the Gauss-Newton/Newton step matrix,
the bound-constrained Levenberg-Marquardt and projected gradient-descent iterations, the restart
from above the height bound, and the linearised closed-form start. :mod:`tdoa_cli.estimation.solve`
(snapshot fixes) and :mod:`tdoa_cli.estimation.window` (position plus velocity) are built on it;
the models and methods are described in their docstrings and in ``docs/solvers.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from tdoa_cli.estimation.bounds import inv_info
from tdoa_cli.model.batch import (
    STATUS_CONVERGED,
    STATUS_FAILED,
    STATUS_MAX_ITER,
    MeasurementKind,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Largest distance from the bound (or the anchors' plane) of the fallback start when the closed
#: form fails, metres; smaller sites use their own horizontal radius (:func:`site_scale_m`).
FALLBACK_HEIGHT_M = 20.0
#: Windows that end less than this above the height bound are restarted from above, metres.
RESTART_BAND_M = 8.0
#: The restart band as a share of the site's horizontal radius, where that is smaller.
RESTART_BAND_SHARE = 0.25


class Bounds(NamedTuple):
    """Height bounds of the receiver, per window: ``lo <= z <= hi``.

    In m; ``-inf``/``inf`` where there is none. With the distances used to restart a run that ended near a bound
    (``band_m``) and to place a fallback start (``fallback_m``).
    """

    lo: FloatArray
    hi: FloatArray
    band_m: float
    fallback_m: float

    def take(self, idx: IntArray) -> Bounds:
        """Return the bounds of the windows ``idx``."""
        return self._replace(lo=self.lo[idx], hi=self.hi[idx])

    def clip(self, z: FloatArray) -> FloatArray:
        """Return the heights ``z`` ``[B]`` (m) clipped to the bounds."""
        return np.asarray(np.minimum(np.maximum(z, self.lo), self.hi), dtype=np.float64)


def site_scale_m(anchors_m: FloatArray) -> float:
    """Return the site's horizontal radius (m).

    It is the largest horizontal distance of an anchor from the anchors' centroid (at least 1 mm). Gates, restart bands and fallback starts scale with it.
    """
    xy = anchors_m[:, :2]
    return max(float(np.max(np.linalg.norm(xy - xy.mean(axis=0), axis=1))), 1e-3)


def make_bounds(anchors_m: FloatArray, lo: float, hi: float, b: int) -> Bounds:
    """:class:`Bounds` for ``b`` windows with the same limits, bands scaled to the site."""
    scale = site_scale_m(anchors_m)
    return Bounds(
        lo=np.full(b, lo),
        hi=np.full(b, hi),
        band_m=min(RESTART_BAND_M, RESTART_BAND_SHARE * scale),
        fallback_m=min(FALLBACK_HEIGHT_M, scale),
    )
_LAMBDA0 = 1e-3
_LAMBDA_MIN = 1e-12
_LAMBDA_STUCK = 1e10
_RIDGE = 1e-12
_ACCEPT_RTOL = 1e-12
_START_PASSES = 4


class Problem(NamedTuple):
    """Arrays of a batched least-squares problem (internal).

    Windows are on the LAST axis so that sums over gNBs and instances are contiguous row
    additions (fast in numpy).

    ``anchors`` ``[N, 3]``; ``y`` ``[K, N, B]`` measurements (0 where unused); ``w`` ``[K, N, B]``
    weights (0 where unused); ``t`` ``[K, B]`` instance times (s, 0 where unused); ``bias``: one
    common bias per instance is eliminated (RSTD); ``prior`` ``[3, 3]`` velocity information
    (or ``[B, 3, 3]``, one per window, diagonal: :func:`prior_velocity`);
    ``vfix`` ``[B]`` windows whose velocity is unobservable (damped to stay at its start).
    ``anchors_b`` ``[N, 3]`` (pair measurements only): the second anchor of each column; the
    model is then ``||p - a_n|| - ||p - b_n||`` with gradient ``u_a - u_b`` (no bias).
    """

    anchors: FloatArray
    y: FloatArray
    w: FloatArray
    t: FloatArray
    bias: bool
    prior: FloatArray
    vfix: BoolArray
    anchors_b: FloatArray | None = None

    def take(self, idx: IntArray) -> Problem:
        """Return the problem of the windows ``idx``."""
        return self._replace(
            y=self.y[:, :, idx],
            w=self.w[:, :, idx],
            t=self.t[:, idx],
            vfix=self.vfix[idx],
            prior=self.prior[idx] if self.prior.ndim == 3 else self.prior,
        )


def prior_velocity(v: FloatArray, prior: FloatArray) -> FloatArray:
    """Return ``v P`` ``[B, 3]`` of velocities ``v`` ``[B, 3]`` and the prior information ``P``.

    ``P`` is ``[3, 3]`` for every window (a matrix product) or ``[B, 3, 3]``, one per window:
    then the sum over ``i`` of ``v_i P_ij`` runs in order; for the diagonal priors of the window
    estimator both give ``v_j P_jj`` exactly (the other terms are exact zeros).
    """
    if prior.ndim == 3:
        out: FloatArray = (v[:, :, None] * prior).sum(axis=1)
        return out
    return np.asarray(v @ prior, dtype=np.float64)


def make_problem(
    anchors_m: FloatArray,
    y_bkn: FloatArray,
    w_bkn: FloatArray,
    t_bk: FloatArray,
    *,
    bias: bool,
    prior: FloatArray | None = None,
    vfix: BoolArray | None = None,
    anchors_b_m: FloatArray | None = None,
) -> Problem:
    """Make a :class:`Problem` from window-first arrays ``[B, K, N]`` / ``[B, K]``.

    ``anchors_b_m``: pair measurements, see :class:`Problem`.
    """
    b = y_bkn.shape[0]
    return Problem(
        anchors=anchors_m,
        y=np.ascontiguousarray(np.where(w_bkn > 0, y_bkn, 0.0).transpose(1, 2, 0)),
        w=np.ascontiguousarray(w_bkn.transpose(1, 2, 0)),
        t=np.ascontiguousarray(t_bk.T),
        bias=bias,
        prior=np.zeros((3, 3)) if prior is None else prior,
        vfix=np.zeros(b, dtype=bool) if vfix is None else vfix,
        anchors_b=anchors_b_m,
    )


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _geometry(
    x: FloatArray, prob: Problem
) -> tuple[FloatArray, tuple[FloatArray, FloatArray, FloatArray], FloatArray]:
    """Return residuals, unit vectors and distances at states ``x`` ``[B, S]``.

    Residuals ``r`` ``[K, N, B]`` (m; meaningless where ``w = 0``), unit vectors (east, north,
    up: three ``[K, N, B]`` arrays) and distances ``d`` ``[K, N, B]``.

    With a bias (RSTD) each instance's weighted mean residual is removed explicitly:
    ``sum w r^2 - (sum w r)^2 / sum w`` cancels catastrophically when the bias is ~100 m.
    """
    comps = []
    pks = []
    for i in range(3):
        if x.shape[1] == 3:
            pk = np.broadcast_to(x[:, i], prob.t.shape)  # [K, B]
        else:
            pk = x[:, i] + x[:, 3 + i] * prob.t
        pks.append(pk)
        comps.append(pk[:, None, :] - prob.anchors[:, i, None])
    dx, dy, dz = comps
    d = np.sqrt(dx * dx + dy * dy + dz * dz)
    inv_d = 1.0 / np.maximum(d, 1e-12)
    if prob.anchors_b is not None:  # pairs: d_a - d_b, gradient u_a - u_b
        ab = prob.anchors_b
        bx, by, bz = (pks[i][:, None, :] - ab[:, i, None] for i in range(3))
        db = np.sqrt(bx * bx + by * by + bz * bz)
        inv_db = 1.0 / np.maximum(db, 1e-12)
        u = (dx * inv_d - bx * inv_db, dy * inv_d - by * inv_db, dz * inv_d - bz * inv_db)
        return prob.y - (d - db), u, d
    # Unused entries (w = 0) hold garbage residuals; every use below is weighted by w.
    r = prob.y - d
    if prob.bias:
        sw = prob.w.sum(axis=1, keepdims=True)
        r = r - (prob.w * r).sum(axis=1, keepdims=True) / np.where(sw > 0, sw, 1.0)
    return r, (dx * inv_d, dy * inv_d, dz * inv_d), d


def data_cost(x: FloatArray, prob: Problem) -> tuple[FloatArray, FloatArray]:
    """Bias-eliminated weighted residual cost ``chi^2`` ``[B]`` and the total weight ``[B]``."""
    r, _, _ = _geometry(x, prob)
    c = _dot01(prob.w * r, r)
    return np.asarray(c, dtype=np.float64), np.asarray(prob.w.sum(axis=(0, 1)))


def einsum_is_unfused(einsum: Callable[..., FloatArray] = np.einsum) -> bool:
    """Return True if ``einsum`` rounds each product before adding it, as ``(a * b).sum`` does.

    The einsum paths below (:func:`_dot1`, :func:`_evaluate_stacked`) claim the plain sums' bits,
    which holds only where NumPy's einsum kernels do not fuse the multiply and the add (an FMA:
    NumPy's NEON kernels on aarch64, some older x86 builds). Probed once at import with every
    contraction those paths use, on 64 windows (the SIMD loop): ``-1 + (1 + e)(1 - e)`` with
    ``e = 2^-30`` is 0 with the product rounded first (``1 - e^2`` rounds to 1) and ``-e^2``
    fused. Where it fuses, the plain sums are used instead (:data:`EINSUM_UNFUSED`).
    """
    e = 2.0**-30
    a = np.empty((1, 2, 64))
    c = np.empty((1, 2, 64))
    a[0, 0], a[0, 1] = -1.0, 1.0 + e
    c[0, 0], c[0, 1] = 1.0, 1.0 - e
    got = [
        einsum("knb,knb->kb", a, c),
        einsum("knb,knb->b", a, c),
        einsum("kb,kb->b", a[0], c[0]),
        einsum("kb,pkb->pb", a[0], c),
        einsum("knb,cknb->ckb", a, c[None]),
        einsum("pknb,pknb->pkb", a[None], c[None]),
    ]
    return all(bool(np.all(np.asarray(g) == 0.0)) for g in got)


#: whether this NumPy's einsum gives the plain product sums' bits (:func:`einsum_is_unfused`)
EINSUM_UNFUSED = einsum_is_unfused()


def _dot1(a: FloatArray, b: FloatArray) -> FloatArray:
    """Return ``(a * b).sum(axis=1)`` of ``[K, N, B]`` arrays, ``[K, B]``, without the product array.

    For two or more windows :func:`numpy.einsum` multiplies and adds in the same order as the
    product followed by the sum over the gNB axis (the terms added one gNB after the other,
    the windows' axis being the contiguous one), so the values are the same to the bit
    (tested), at about half the time for the full batches (no ``[K, N, B]`` temporary;
    ``docs/benchmarks.md``, the default study). One window, or an input that is not C-contiguous
    (a transposed view such as a window-major ``t``), is summed as before: there NumPy's own
    sum runs over a contiguous axis, pairwise, and einsum's order differs (measured: RSTD
    fixes moved by 2e-11 relative).
    """
    if a.shape[-1] < 2 or not (EINSUM_UNFUSED and a.flags.c_contiguous and b.flags.c_contiguous):
        return np.asarray((a * b).sum(axis=1), dtype=np.float64)
    out: FloatArray = np.einsum("knb,knb->kb", a, b)
    return out


def _dot0(a: FloatArray, b: FloatArray) -> FloatArray:
    """Return ``(a * b).sum(axis=0)`` of ``[M, B]`` arrays, ``[B]`` (as :func:`_dot1`)."""
    if a.shape[-1] < 2 or not (EINSUM_UNFUSED and a.flags.c_contiguous and b.flags.c_contiguous):
        return np.asarray((a * b).sum(axis=0), dtype=np.float64)
    out: FloatArray = np.einsum("kb,kb->b", a, b)
    return out


def _dot01(a: FloatArray, b: FloatArray) -> FloatArray:
    """Return ``(a * b).sum(axis=(0, 1))`` of ``[K, N, B]`` arrays, ``[B]`` (as :func:`_dot1`)."""
    if a.shape[-1] < 2 or not (EINSUM_UNFUSED and a.flags.c_contiguous and b.flags.c_contiguous):
        return np.asarray((a * b).sum(axis=(0, 1)), dtype=np.float64)
    out: FloatArray = np.einsum("knb,knb->b", a, b)
    return out


def _assemble(
    qe: dict[tuple[int, int], FloatArray], t: FloatArray, s: int, prior: FloatArray
) -> FloatArray:
    """Assemble the ``[B, S, S]`` information from per-instance entries ``q_ij`` ``[K, B]``.

    The position block is ``sum_k Q_k``, and for ``S = 6`` also ``sum_k t_k Q_k``, ``sum_k t_k^2 Q_k + prior``.
    """
    b = t.shape[1]
    out = np.empty((b, s, s))
    for i, j in _PAIRS:
        qk = qe[(i, j)]
        blocks = [(0, 0, qk.sum(axis=0))]
        if s == 6:
            blocks += [(0, 3, _dot0(t, qk)), (3, 3, _dot0(t * t, qk))]
        for oi, oj, val in blocks:
            out[:, oi + i, oj + j] = val
            out[:, oj + j, oi + i] = val
            if oi != oj:
                out[:, oi + j, oj + i] = val
                out[:, oj + i, oi + j] = val
    if s == 6:
        out[:, 3:, 3:] += prior
    return out


def evaluate(
    x: FloatArray, prob: Problem, *, newton: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return cost, step matrix and right-hand side at states ``x`` ``[B, S]``.

    Cost (data + prior) ``[B]``, step matrix ``[B, S, S]`` and right-hand side ``[B, S]`` (the
    negative half-gradient).

    The step matrix is the Gauss-Newton matrix ``sum w ubar ubar^T`` (the Fisher information)
    plus, with ``newton=True`` and where the sum stays positive definite, the second-order term
    ``-sum w rbar (I - u u^T) / d`` of the exact Hessian. Without it Gauss-Newton converges only
    linearly, oscillating in height, when the residuals are not small against the weak vertical
    information (nearly coplanar gNBs, ``docs/background.md`` §Position bound). Pair problems
    use the Gauss-Newton matrix only (their second-order term has two curvatures per row).
    """
    if 2 <= x.shape[0] <= SMALL_BATCH and prob.anchors_b is None and EINSUM_UNFUSED:
        return _evaluate_stacked(x, prob, newton)
    s = x.shape[1]
    r, u, d = _geometry(x, prob)
    w = prob.w
    wr = w * r
    cost = _dot01(wr, r)
    wu = [w * ui for ui in u]
    # sum w (u - ubar) r = sum w u r because r is centred.
    gk = [_dot1(wr, ui) for ui in u]  # 3 x [K, B]
    qe = {(i, j): _dot1(wu[i], u[j]) for i, j in _PAIRS}
    if prob.bias:
        sw = w.sum(axis=1)
        inv_sw = 1.0 / np.where(sw > 0, sw, 1.0)
        swu = [v.sum(axis=1) for v in wu]
        for i, j in _PAIRS:
            qe[(i, j)] = qe[(i, j)] - swu[i] * swu[j] * inv_sw
    a = _assemble(qe, prob.t, s, prob.prior)
    if newton and prob.anchors_b is None:
        c = wr / np.maximum(d, 1e-12)
        sc = c.sum(axis=1)
        cu = [c * ui for ui in u]  # c u_i u_j is (c u_i) u_j: the products shared by the pairs
        he = {}
        for i, j in _PAIRS:
            cuu = _dot1(cu[i], u[j])
            he[(i, j)] = qe[(i, j)] + cuu - sc if i == j else qe[(i, j)] + cuu
        a = _prefer_pd(_assemble(he, prob.t, s, prob.prior), a, prob.vfix)
    g = np.empty((x.shape[0], s))
    for i in range(3):
        g[:, i] = gk[i].sum(axis=0)
        if s == 6:
            g[:, 3 + i] = _dot0(prob.t, gk[i])
    if s == 6:
        pv = prior_velocity(x[:, 3:], prob.prior)
        g[:, 3:] -= pv
        cost = cost + (pv * x[:, 3:]).sum(axis=1)
    return cost, a, g


#: Batches of at most this many windows (and at least 2) are evaluated with the three
#: coordinates and the six products stacked on a leading axis (:func:`_evaluate_stacked`):
#: fewer, larger numpy calls, the same arithmetic. Most iterations of a batched solve run on a
#: few unconverged windows, where the cost is numpy's fixed cost per call; above about 100
#: windows the stacked arrays' copies cost more than the calls they save (measured in
#: ``docs/benchmarks.md``).
SMALL_BATCH = 64
_PI = np.array([i for i, _ in _PAIRS])
_PJ = np.array([j for _, j in _PAIRS])
_PDIAG = np.array([p for p, (i, j) in enumerate(_PAIRS) if i == j])


def _pair_map(s: int) -> NDArray[np.intp]:
    """Return, for each entry of an ``s x s`` step matrix in row order, its value's index.

    Index into the values ``[position sums, cross sums, velocity sums]`` of the six pairs of
    :data:`_PAIRS` (six each; ``s == 3``: the position sums only).
    """
    pair = {}
    for p, (i, j) in enumerate(_PAIRS):
        pair[(i, j)] = pair[(j, i)] = p
    return np.array(
        [6 * ((r >= 3) + (c >= 3)) + pair[(r % 3, c % 3)] for r in range(s) for c in range(s)],
        dtype=np.intp,
    )


_MAP3 = _pair_map(3)
_MAP6 = _pair_map(6)


def _assemble_stacked(q: FloatArray, t: FloatArray, s: int, prior: FloatArray) -> FloatArray:
    """:func:`_assemble` of the six entries stacked, ``q`` ``[6, K, B]`` in :data:`_PAIRS` order.

    The sums go to their places in one gather (:func:`_pair_map`): the same values in the
    same places as :func:`_assemble`, with fewer numpy calls.
    """
    s0 = q.sum(axis=1).T
    if s == 3:
        return np.asarray(s0[:, _MAP3].reshape(-1, 3, 3), dtype=np.float64)
    s1 = np.einsum("kb,pkb->pb", t, q).T
    s2 = np.einsum("kb,pkb->pb", t * t, q).T
    out = np.concatenate([s0, s1, s2], axis=1)[:, _MAP6].reshape(-1, 6, 6)
    out[:, 3:, 3:] += prior
    return np.asarray(out, dtype=np.float64)


def _evaluate_stacked(
    x: FloatArray, prob: Problem, newton: bool
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`evaluate` (not pairs) with the coordinates on a leading axis, for small batches.

    Every value is computed by the same operations in the same order as there (each element
    of a stacked product is the same product; the sums run over the same axes of gNBs and
    instances, in the same order), so the results are bit-identical to the unstacked code
    (tested); only the number of numpy calls is smaller. Not for a single window: with one
    window the arrays' last axis has length 1 and numpy may sum the gNB axis in another order.
    """
    s = x.shape[1]
    t = prob.t
    if s == 3:
        pk = np.broadcast_to(x.T[:, None, :], (3, *t.shape))  # [3, K, B]
    else:
        pk = x[:, :3].T[:, None, :] + x[:, 3:].T[:, None, :] * t
    comps = pk[:, :, None, :] - prob.anchors.T[:, None, :, None]  # [3, K, N, B]
    sq = comps * comps
    d = sq[0] + sq[1]
    d += sq[2]
    np.sqrt(d, out=d)
    d_safe = np.maximum(d, 1e-12)
    u = comps * (1.0 / d_safe)
    w = prob.w
    r = prob.y - d
    if prob.bias:
        sw1 = w.sum(axis=1, keepdims=True)
        r = r - (w * r).sum(axis=1, keepdims=True) / np.where(sw1 > 0, sw1, 1.0)
    wr = w * r
    cost = np.einsum("knb,knb->b", wr, r)
    wu = w * u
    gk = np.einsum("knb,cknb->ckb", wr, u)  # [3, K, B]
    qe = np.einsum("pknb,pknb->pkb", wu[_PI], u[_PJ])  # [6, K, B]
    if prob.bias:
        sw = w.sum(axis=1)
        inv_sw = 1.0 / np.where(sw > 0, sw, 1.0)
        swu = wu.sum(axis=2)
        qe = qe - swu[_PI] * swu[_PJ] * inv_sw
    a = _assemble_stacked(qe, t, s, prob.prior)
    if newton:
        c = wr / d_safe
        sc = c.sum(axis=1)
        he = qe + np.einsum("pknb,pknb->pkb", (c * u)[_PI], u[_PJ])
        he[_PDIAG] -= sc
        a = _prefer_pd(_assemble_stacked(he, t, s, prob.prior), a, prob.vfix)
    g = np.empty((x.shape[0], s))
    g[:, :3] = gk.sum(axis=1).T
    if s == 6:
        g[:, 3:] = (t * gk).sum(axis=1).T
        pv = prior_velocity(x[:, 3:], prob.prior)
        g[:, 3:] -= pv
        cost = cost + (pv * x[:, 3:]).sum(axis=1)
    return cost, a, g


def _prefer_pd(h: FloatArray, a: FloatArray, vfix: BoolArray) -> FloatArray:
    """Return ``h`` where it is positive definite, else ``a``.

    Sylvester's criterion for 3x3, eigenvalues above. For windows with an unobservable velocity (``vfix``) only the position block is
    tested: the velocity block is zero and the step adds a ridge there.
    """
    if h.shape[-1] == 3:
        m1 = h[:, 0, 0]
        m2 = h[:, 0, 0] * h[:, 1, 1] - h[:, 0, 1] * h[:, 1, 0]
        m3 = (
            h[:, 0, 0] * (h[:, 1, 1] * h[:, 2, 2] - h[:, 1, 2] * h[:, 2, 1])
            - h[:, 0, 1] * (h[:, 1, 0] * h[:, 2, 2] - h[:, 1, 2] * h[:, 2, 0])
            + h[:, 0, 2] * (h[:, 1, 0] * h[:, 2, 1] - h[:, 1, 1] * h[:, 2, 0])
        )
        pd = (m1 > 0) & (m2 > 0) & (m3 > 0)
    else:
        test = h.copy()
        if vfix.any():
            test[vfix, 3:, 3:] += np.eye(3)
        fin = np.asarray(np.isfinite(test).all(axis=(1, 2)), dtype=bool)
        safe = np.where(fin[:, None, None], test, 0.0)
        if h.shape[0] >= PIVOT_TEST_MIN_BATCH:
            pd = fin & _positive_pivots(safe)
        else:
            pd = fin & (np.linalg.eigvalsh(safe)[:, 0] > 0)
    return np.where(pd[:, None, None], h, a)


#: From this many matrices on, :func:`_prefer_pd` tests positive definiteness by the pivots of
#: a symmetric elimination (:func:`_positive_pivots`, about 10x cheaper than LAPACK's
#: eigenvalues for the window estimator's full batches), below by the smallest eigenvalue
#: (cheaper there: the elimination is a fixed number of numpy calls; measured in
#: ``docs/benchmarks.md``, "The default study and where its CPU goes").
PIVOT_TEST_MIN_BATCH = 32


def _positive_pivots(m: FloatArray) -> BoolArray:
    """Return whether each finite symmetric matrix of ``m`` ``[B, S, S]`` is positive definite.

    Symmetric Gaussian elimination without pivoting (the pivots of ``L D L^T``), vectorised
    with the batch on the last axis: a symmetric matrix is positive definite exactly when every
    pivot is positive. In floating point this agrees with the sign of the smallest eigenvalue
    except for matrices within rounding of singular, where either answer is as good (the
    caller then keeps the Newton matrix or the Gauss-Newton one, and both steps are damped).
    """
    s = m.shape[-1]
    w = np.ascontiguousarray(m.transpose(1, 2, 0))  # [S, S, B]
    ok = np.ones(m.shape[0], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for k in range(s):
            piv = w[k, k]
            ok &= piv > 0
            if k + 1 < s:
                f = w[k + 1 :, k] / np.where(piv > 0, piv, 1.0)
                w[k + 1 :, k + 1 :] -= f[:, None, :] * w[None, k, k + 1 :]
    return ok


def _solve_lin(m: FloatArray, g: FloatArray) -> FloatArray:
    """Solve batched ``m x = g`` (``[B, S, S]``, ``[B, S]``); singular rows give non-finite x."""
    s = m.shape[-1]
    if s == 1:
        return g / m[:, 0]
    if s == 2:
        det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            x0 = (m[:, 1, 1] * g[:, 0] - m[:, 0, 1] * g[:, 1]) / det
            x1 = (m[:, 0, 0] * g[:, 1] - m[:, 1, 0] * g[:, 0]) / det
        return np.stack([x0, x1], axis=1)
    if s == 3:
        # Cramer's rule; the matrices here are damped and symmetric.
        c00 = m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1]
        c01 = m[:, 1, 2] * m[:, 2, 0] - m[:, 1, 0] * m[:, 2, 2]
        c02 = m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]
        det = m[:, 0, 0] * c00 + m[:, 0, 1] * c01 + m[:, 0, 2] * c02
        g0, g1, g2 = g[:, 0], g[:, 1], g[:, 2]
        x0 = g0 * c00 + g1 * (m[:, 0, 2] * m[:, 2, 1] - m[:, 0, 1] * m[:, 2, 2])
        x0 += g2 * (m[:, 0, 1] * m[:, 1, 2] - m[:, 0, 2] * m[:, 1, 1])
        x1 = g0 * c01 + g1 * (m[:, 0, 0] * m[:, 2, 2] - m[:, 0, 2] * m[:, 2, 0])
        x1 += g2 * (m[:, 0, 2] * m[:, 1, 0] - m[:, 0, 0] * m[:, 1, 2])
        x2 = g0 * c02 + g1 * (m[:, 0, 1] * m[:, 2, 0] - m[:, 0, 0] * m[:, 2, 1])
        x2 += g2 * (m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.stack([x0, x1, x2], axis=1) / det[:, None]
    try:
        return np.asarray(np.linalg.solve(m, g[..., None])[..., 0], dtype=np.float64)
    except np.linalg.LinAlgError:
        x: FloatArray = np.einsum("bij,bj->bi", inv_info(m), g)
        return x


def _damped_step(
    a: FloatArray,
    g: FloatArray,
    lam: FloatArray,
    x: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    vfix: BoolArray,
) -> FloatArray:
    """Levenberg-Marquardt step with the bounds ``lo <= x[:, 2] <= hi`` (active set on ``z``)."""
    s = a.shape[1]
    diag = np.diagonal(a, axis1=1, axis2=2)
    scale = np.maximum(diag.max(axis=1), 1e-300)
    m = a.copy()
    idx = np.arange(s)
    m[:, idx, idx] += lam[:, None] * diag + _RIDGE * scale[:, None]
    if s == 6 and vfix.any():
        m[vfix, 3:, 3:] += np.eye(3) * scale[vfix, None, None]
    delta = _solve_lin(m, g)
    zt = x[:, 2] + delta[:, 2]
    low = (zt < lo) | (zt > hi)
    if low.any():
        rest = np.array([i for i in range(s) if i != 2])
        dz = np.where(zt[low] < lo[low], lo[low], hi[low]) - x[low, 2]
        ml = m[low]
        rhs = g[low][:, rest] - ml[:, rest, 2] * dz[:, None]
        dr = _solve_lin(ml[:, rest][:, :, rest], rhs)
        dl = np.empty((int(low.sum()), s))
        dl[:, rest] = dr
        dl[:, 2] = dz
        delta[low] = dl
    return delta


def _step_size(delta: FloatArray, span: FloatArray) -> FloatArray:
    """Return the length of a step for the stopping rule (m).

    The larger of the position step and the velocity step times the window's time span.
    """
    n = np.sqrt((delta[:, :3] ** 2).sum(axis=1))
    if delta.shape[1] == 6:
        n = np.maximum(n, np.sqrt((delta[:, 3:] ** 2).sum(axis=1)) * span)
    return np.asarray(n, dtype=np.float64)


def lm_core(
    prob: Problem, x0: FloatArray, bounds: Bounds, *, max_iter: int, tol_m: float
) -> tuple[FloatArray, IntArray, IntArray]:
    """Run batched bound-constrained Levenberg-Marquardt.

    Returns states ``[B, S]``, iterations ``[B]`` and status ``[B]`` (converged / max_iter /
    failed).
    """
    b = x0.shape[0]
    x = x0.copy()
    iters = np.zeros(b, dtype=np.int64)
    status = np.full(b, STATUS_MAX_ITER, dtype=np.int64)
    span = np.abs(prob.t).max(axis=0) if prob.t.size else np.zeros(b)
    cost, a, g = evaluate(x, prob)
    bad = ~np.isfinite(cost)
    status[bad] = STATUS_FAILED
    act = np.flatnonzero(~bad)
    p = prob.take(act)
    xa, ca, aa, ga = x[act], cost[act], a[act], g[act]
    lam = np.full(act.size, _LAMBDA0)
    lo, hi, sp = bounds.lo[act], bounds.hi[act], span[act]
    for _ in range(max_iter):
        if act.size == 0:
            break
        delta = _damped_step(aa, ga, lam, xa, lo, hi, p.vfix)
        xt = xa + delta
        ct, at, gt = evaluate(xt, p)
        acc = np.isfinite(ct) & np.isfinite(xt).all(axis=1)
        acc &= ct <= ca + _ACCEPT_RTOL * np.maximum(ca, 1.0)
        xa[acc], ca[acc], aa[acc], ga[acc] = xt[acc], ct[acc], at[acc], gt[acc]
        size = _step_size(delta, sp)
        # A rejected but tiny step at light damping is the rounding floor of the cost: with
        # lambda <= 1 the Gauss-Newton step is at most about twice the damped one.
        done = (size < tol_m) & (acc | (lam <= 1.0) & (size < 0.5 * tol_m))
        lam = np.where(acc, np.maximum(lam * 0.1, _LAMBDA_MIN), lam * 10.0)
        iters[act] += 1
        done |= lam > _LAMBDA_STUCK
        if done.any():
            x[act[done]] = xa[done]
            status[act[done]] = STATUS_CONVERGED
            keep = ~done
            act, xa, ca, aa, ga, lam = act[keep], xa[keep], ca[keep], aa[keep], ga[keep], lam[keep]
            lo, hi, sp = lo[keep], hi[keep], sp[keep]
            p = p.take(np.flatnonzero(keep))
    x[act] = xa
    return x, iters, status


def gd_core(
    prob: Problem, x0: FloatArray, bounds: Bounds, *, step: float, max_iter: int, tol_m: float
) -> tuple[FloatArray, IntArray, IntArray]:
    """Batched projected fixed-step gradient descent on positions ``[B, 3]`` (see module doc)."""
    b = x0.shape[0]
    x = x0.copy()
    iters = np.zeros(b, dtype=np.int64)
    status = np.full(b, STATUS_MAX_ITER, dtype=np.int64)
    _, sw = data_cost(x, prob)
    sw_safe = np.where(sw > 0, sw, 1.0)
    if prob.anchors_b is not None:  # pair rows u_A - u_B have norm up to 2: curvature up to 4 sw
        sw_safe = 4.0 * sw_safe
    act = np.arange(b)
    p = prob
    xa, swa = x.copy(), sw_safe.copy()
    for _ in range(max_iter):
        if act.size == 0:
            break
        _, _, g = evaluate(xa, p, newton=False)
        delta = step * g / swa[:, None]
        xn = xa + delta
        xn[:, 2] = np.minimum(np.maximum(xn[:, 2], bounds.lo[act]), bounds.hi[act])
        moved = np.sqrt(((xn - xa) ** 2).sum(axis=1))
        xa = xn
        iters[act] += 1
        fin = np.asarray(np.isfinite(xa).all(axis=1), dtype=bool)
        done = (moved < tol_m) | ~fin
        if done.any():
            x[act[done]] = xa[done]
            status[act[done]] = np.where(fin[done], STATUS_CONVERGED, STATUS_FAILED)
            keep = ~done
            act, xa, swa = act[keep], xa[keep], swa[keep]
            p = p.take(np.flatnonzero(keep))
    x[act] = xa
    return x, iters, status


def _wls(cols: list[FloatArray], rhs: FloatArray, w: FloatArray) -> FloatArray:
    """Solve batched weighted least squares ``min sum_m w (sum_i x_i cols_i - rhs)^2``.

    Every array is ``[M, B]``; returns ``[B, P]`` (non-finite where singular).
    """
    p = len(cols)
    nmat = np.empty((w.shape[1], p, p))
    vec = np.empty((w.shape[1], p))
    for i in range(p):
        wc = w * cols[i]
        vec[:, i] = _dot0(wc, rhs)
        for j in range(i, p):
            nmat[:, i, j] = nmat[:, j, i] = _dot0(wc, cols[j])
    return _solve_lin(nmat, vec)


Runner = Callable[[Problem, FloatArray, Bounds], tuple[FloatArray, IntArray, IntArray]]


def iterate_with_restart(
    run: Runner, prob: Problem, x0: FloatArray, bounds: Bounds
) -> tuple[FloatArray, IntArray, IntArray]:
    """Run an iteration from ``x0``, restarting the windows that end near a height bound.

    Windows that end within ``bounds.band_m`` of a finite height bound are run again from ``bounds.fallback_m`` inside it (same horizontal position,
    zero velocity) and keep whichever solution has the lower cost.

    With noise and anchors nearly coplanar the height profile of the cost can descend from a
    local maximum just above the anchors onto the bound: a start below that maximum (a low
    closed-form height) then ends in a spurious local minimum near the bound.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        x, iters, status = run(prob, x0, bounds)
        z = x[:, 2]
        fin = np.isfinite(z)
        for lim, inward in ((bounds.lo, 1.0), (bounds.hi, -1.0)):
            near = np.isfinite(lim) & fin & (inward * (z - lim) < bounds.band_m)
            low = np.flatnonzero(near)
            if not low.size:
                continue
            pl = prob.take(low)
            x1 = np.zeros_like(x[low])
            x1[:, :2] = x[low, :2]
            x1[:, 2] = bounds.clip(lim + inward * bounds.fallback_m)[low]
            xr, ir, sr = run(pl, x1, bounds.take(low))
            c0, _, _ = evaluate(x[low], pl, newton=False)
            c1, _, _ = evaluate(xr, pl, newton=False)
            better = np.isfinite(c1) & (sr != STATUS_FAILED) & ~(c1 >= c0)
            sel = low[better]
            x[sel], status[sel] = xr[better], sr[better]
            iters[low] += ir
            z = x[:, 2]
            fin = np.isfinite(z)
    return x, iters, status


def closed_form_start(
    anchors_m: FloatArray,
    y: FloatArray,
    w: FloatArray,
    *,
    kind: MeasurementKind,
    ref_pos_m: FloatArray | None,
    bounds: Bounds,
    sign: float = 1.0,
) -> FloatArray:
    """Linearised closed-form start ``[B, 3]`` from pooled measurements.

    ``anchors_m`` ``[M, 3]`` (the gNB of each measurement), ``y``/``w`` ``[M, B]`` (``w = 0``
    where unused; windows last), ``ref_pos_m`` ``[B, 3]`` (RSTD). Squared ranges are linear in
    the horizontal position once a weighted mean (TOA) or the reference range ``R`` (RSTD,
    spherical intersection: ``2 c_n^T q + 2 m_n R = ||c_n||^2 - m_n^2``, ``c_n = a_n - a_ref``)
    is eliminated; the height then follows from ``||q||`` with the root of ``sign`` (``+1``: the
    solution above the anchors' plane, ``-1``: its mirror below). The anchors' own height spread
    is handled by a few fixed-point passes. Rows where this fails start over the anchors'
    centroid, ``bounds.fallback_m`` inside the bound on the chosen side (or from the centroid's
    height where there is no bound). The start is clipped to the bounds.
    """
    sw = w.sum(axis=0)
    sw_safe = np.where(sw > 0, sw, 1.0)
    centroid = np.stack([(w * anchors_m[:, i, None]).sum(axis=0) for i in range(3)], 1)
    centroid /= sw_safe[:, None]
    origin = centroid if kind == "toa" else ref_pos_m
    assert origin is not None
    c = [anchors_m[:, i, None] - origin[:, i] for i in range(3)]  # 3 x [M, B]
    nc2 = c[0] ** 2 + c[1] ** 2 + c[2] ** 2
    qz = np.zeros(y.shape[1])
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if kind == "toa":
            # 2 b_n^T q = ||b_n||^2 - mean||b||^2 - (d_n^2 - mean d^2), b_n = a_n - centroid
            mean_nb2 = (w * nc2).sum(axis=0) / sw_safe
            mean_d2 = (w * y**2).sum(axis=0) / sw_safe
            r2 = mean_d2 - mean_nb2
            rhs0 = nc2 - mean_nb2 - (y**2 - mean_d2)
            for _ in range(_START_PASSES):
                qxy = _wls([2.0 * c[0], 2.0 * c[1]], rhs0 - 2.0 * c[2] * qz, w)
                qz = sign * np.sqrt(np.maximum(r2 - (qxy**2).sum(axis=1), 0.0))
        else:
            rhs0 = nc2 - y**2
            for _ in range(_START_PASSES):
                sol = _wls([2.0 * c[0], 2.0 * c[1], 2.0 * y], rhs0 - 2.0 * c[2] * qz, w)
                qxy = sol[:, :2]
                qz = sign * np.sqrt(np.maximum(sol[:, 2] ** 2 - (qxy**2).sum(axis=1), 0.0))
        p0 = np.concatenate([origin[:, :2] + qxy, (origin[:, 2] + qz)[:, None]], axis=1)
    ok = np.isfinite(p0).all(axis=1)
    side_lim = bounds.lo if sign > 0 else bounds.hi
    z_base = np.where(np.isfinite(side_lim), side_lim, centroid[:, 2])
    z_fb = z_base + sign * bounds.fallback_m
    fallback = np.concatenate([centroid[:, :2], z_fb[:, None]], axis=1)
    p0 = np.where(ok[:, None], p0, fallback)
    p0[:, 2] = bounds.clip(p0[:, 2])
    return np.asarray(p0, dtype=np.float64)


#: Grid of the pair start: horizontal offsets (times the site's radius) and heights above (or,
#: mirrored, below) the anchors' centroid (times the radius); the best few grid points are
#: refined and the best refined one is the start.
_GRID_XY = np.linspace(-1.25, 1.25, 11)
_GRID_Z = (0.0, 0.25, 0.5, 1.0, 2.0)
_GRID_REFINE = 4
#: at most this many values ``[K, N]`` x windows per call when the grid's candidates are scored
#: together (:func:`grid_costs`): about 8 MB per temporary
_GRID_CHUNK_VALUES = 1 << 20


def grid_costs(points: FloatArray, prob: Problem) -> FloatArray:
    """Return :func:`data_cost` of every candidate ``points`` ``[G, B, 3]``, as ``[G, B]``.

    The ``G`` candidates are scored in few calls, as one problem of ``G x B`` windows (in chunks
    of :data:`_GRID_CHUNK_VALUES` values) instead of ``G`` calls on ``B`` windows: a pair fix
    scores 605 grid points, and one call per point cost ~50 us of NumPy overhead each. The
    values are those of ``data_cost(points[g], prob)`` to the bit (tested): the residuals are
    elementwise, and each window's sum over instances and anchors is added in the order
    ``data_cost`` uses for that many windows (for two or more windows one anchor after the other;
    for one window NumPy's sum over the contiguous ``K x N`` block, reproduced here on a
    contiguous copy). ``prob`` must have no bias and no time dependence (``x`` has 3 columns).
    """
    g, b, _ = points.shape
    kn = prob.y.shape[0] * prob.y.shape[1]
    out = np.empty((g, b))
    per = max(1, _GRID_CHUNK_VALUES // max(1, kn * b))
    for s in range(0, g, per):
        x = points[s : s + per]
        n = x.shape[0]
        tiled = prob._replace(
            y=np.tile(prob.y, (1, 1, n)),
            w=np.tile(prob.w, (1, 1, n)),
            t=np.tile(prob.t, (1, n)),
            vfix=np.tile(prob.vfix, n),
        )
        if b >= 2:
            c, _ = data_cost(x.reshape(n * b, 3), tiled)
        else:
            r, _, _ = _geometry(x.reshape(n, 3), tiled)
            wrr = tiled.w * r * r  # [K, N, n]
            c = np.ascontiguousarray(wrr.reshape(kn, n).T).sum(axis=1)
        out[s : s + n] = np.asarray(c, dtype=np.float64).reshape(n, b)
    return out


def grid_start(prob: Problem, bounds: Bounds, *, sign: float = 1.0) -> FloatArray:
    """Return the start ``[B, 3]`` of a pair problem (``prob.anchors_b`` set).

    All of the problem's instances are pooled as if static: the cost on a coarse grid about the anchors' centroid
    (:data:`_GRID_XY` x :data:`_GRID_Z` times the site's radius, on the side ``sign``: ``+1``
    above the centroid, ``-1`` below; heights clipped to the bounds), then Levenberg-Marquardt
    from each of the :data:`_GRID_REFINE` lowest grid points; the refined point of lowest cost.

    Pair differences have no linear closed form without a common reference (the spherical
    intersection of :func:`closed_form_start` needs one), and chaining pairs to a reference is
    what the pair kind avoids. On a coarse grid a far-field point (where every difference tends
    to a constant) can cost less than the grid points next to the receiver, so one grid point
    is not enough; a few refined ones are.
    """
    assert prob.anchors_b is not None
    every = np.concatenate([prob.anchors, prob.anchors_b], axis=0)
    centre = every.mean(axis=0)
    scale = site_scale_m(every)
    b = prob.y.shape[2]
    gx, gy, gz = np.meshgrid(_GRID_XY, _GRID_XY, np.asarray(_GRID_Z), indexing="ij")
    cands = centre + scale * np.stack([gx.ravel(), gy.ravel(), sign * gz.ravel()], axis=1)
    points = np.repeat(cands[:, None, :], b, axis=1)  # [G, B, 3]
    points[:, :, 2] = bounds.clip(points[:, :, 2])
    stat = prob._replace(t=np.zeros_like(prob.t), prior=np.zeros((3, 3)))
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        costs = grid_costs(points, stat)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        order = np.argsort(costs, axis=0, kind="stable")[:_GRID_REFINE]  # [R, B]
        best = np.full(b, np.inf)
        out = points[order[0], np.arange(b)]
        for r in range(order.shape[0]):
            x0 = points[order[r], np.arange(b)]
            x, _, status = lm_core(stat, x0, bounds, max_iter=20, tol_m=1e-3 * scale)
            cost, _ = data_cost(np.where(np.isfinite(x), x, 0.0), stat)
            cost = np.where(np.isfinite(x).all(axis=1) & (status != STATUS_FAILED), cost, np.inf)
            take = cost < best
            best = np.where(take, cost, best)
            out[take] = x[take]
    out[:, 2] = bounds.clip(out[:, 2])
    return np.asarray(out, dtype=np.float64)
