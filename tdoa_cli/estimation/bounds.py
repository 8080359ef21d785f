"""Fisher information and Cramér-Rao bounds of a position, or of a position plus velocity.

A position (snapshot) or a position plus velocity (space-time window), for TOA ranges and RSTD
range differences (``docs/background.md`` §Position bound).

Measurement models (metres, ENU, anchors ``a_n`` = gNB positions):

``toa``
    ``y_n = ||p - a_n|| + e_n``, ``e_n ~ N(0, sigma_n^2)`` independent (the paper's reading,
    §III-A, after RTD removal; no clock bias).
``rstd``
    ``m_n = d_n - d_ref + e_n - e_ref`` for ``n != ref``: the differences have the covariance
    ``R = diag(sigma_n^2, n != ref) + sigma_ref^2 * 1 1^T`` (``docs/background.md`` §Ranging accuracy, §Position bound).
``pair``
    ``m_p = ||p - a_A(p)|| - ||p - a_B(p)|| + e_p`` with ``e_p ~ N(0, sigma_p^2)`` independent
    per pair measurement (UWB TDoA, each pair its own noise): ``J = sum_p w_p g_p g_p^T`` with
    ``g_p = u_A(p) - u_B(p)`` (``anchors_b_m`` gives the B anchor of each column).

With unit vectors ``u_n = (p - a_n) / ||p - a_n||`` and weights ``w_n = 1 / sigma_n^2``:

* TOA: ``J = sum_n w_n u_n u_n^T``.
* RSTD: ``J = H^T R^-1 H`` with rows ``(u_n - u_ref)^T``. By Sherman-Morrison this equals the TOA
  information with an unknown common clock bias eliminated,
  ``J = sum_n w_n u_n u_n^T - (sum_n w_n u_n)(sum_n w_n u_n)^T / sum_n w_n`` (sums over the
  reference and the valid neighbours), which does not depend on which gNB is the reference.
  Equivalently ``J = sum_n w_n (u_n - ubar)(u_n - ubar)^T`` with ``ubar`` the weighted mean:
  the "centred" form used throughout this package (and by :mod:`tdoa_cli.estimation.solve`).

Window (``K`` instances at times ``t_k <= 0``, the latest at 0, constant velocity):
``p(t_k) = p_K + v t_k``; the Jacobian of measurement ``(k, n)`` with respect to ``(p_K, v)`` is
``[u_kn^T, t_k u_kn^T]``, RSTD differences are taken per instance (one clock bias per instance,
block-diagonal ``R`` across instances), so ``J = sum_k [[Q_k, t_k Q_k], [t_k Q_k, t_k^2 Q_k]]``
with ``Q_k`` the snapshot information of instance ``k``, plus an optional zero-mean Gaussian prior
on the velocity (``diag(1/sh^2, 1/sh^2, 1/sv^2)`` added to the velocity block). With the prior
the whole ``(p_K, v)`` bound, its position block included, is a Bayesian (van Trees-type) bound:
it holds for the mean squared error *averaged over velocities drawn from that prior*, not for
each velocity (an estimator using the prior can beat it at velocities the prior favours, and
does worse at others). Without the prior it is the CRB of an unbiased estimator with the
velocity unknown. Neither accounts for a height constraint (a solver held at ``z >= z_min``
is biased near the bound and can go below it there), nor for biased (lagging) smoothers.

A per-gNB range offset constant over the window (an RTD residual with known variance,
``gnb_bias_var_m2``) is a nuisance parameter per gNB with a Gaussian prior: eliminated, it is a
term of the measurement covariance fully correlated across instances, which averaging over ``K``
cannot remove (:func:`gnb_bias_info_loss`).

Singular information (too few gNBs, degenerate geometry) gives a bound with ``+inf`` on the
diagonal and NaN elsewhere, never an exception.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.model.batch import MEASUREMENT_KINDS

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: A symmetric information matrix is treated as singular when its smallest eigenvalue (or, for
#: 3x3, its determinant relative to trace^3) falls below this fraction of its scale.
SINGULAR_RTOL = 1e-12


def check_kind(kind: str) -> None:
    """Raise :class:`ConfigError` unless ``kind`` is a measurement kind (``toa``/``rstd``/``pair``)."""
    if kind not in MEASUREMENT_KINDS:
        raise ConfigError(f"kind must be one of {', '.join(MEASUREMENT_KINDS)}, got {kind!r}")


def as_ref(ref: ArrayLike, b: int, n: int) -> IntArray:
    """Return the RSTD reference columns ``ref`` (scalar or ``[B]``) as checked int64 ``[B]``.

    Raises :class:`ConfigError` unless they are integer gNB column indices in ``[0, n)``.
    """
    r = np.asarray(ref)
    if r.ndim == 0:
        r = np.full(b, int(r), dtype=np.int64)
    if r.shape != (b,):
        raise ConfigError(f"ref must be a scalar or have shape ({b},), got {r.shape}")
    if not np.issubdtype(r.dtype, np.integer):
        raise ConfigError(f"ref must be integer gNB column indices, got dtype {r.dtype}")
    r = r.astype(np.int64)
    if r.size and (r.min() < 0 or r.max() >= n):
        raise ConfigError(f"ref must be in [0, {n - 1}], got values in [{r.min()}, {r.max()}]")
    return r


def measurement_weights(
    var_m2: ArrayLike, valid: ArrayLike, *, kind: str, ref: ArrayLike | None = None
) -> FloatArray:
    """Per-measurement weights ``w = 1/sigma^2`` (1/m^2), zero where a measurement is not used.

    ``var_m2``, ``valid``: ``[B, N]`` (snapshot) or ``[B, K, N]`` (window). ``var_m2`` must be
    finite and > 0 wherever ``valid`` (see :func:`tdoa_cli.model.quality.fill_unknown_variance`);
    other entries are ignored (they may be NaN).

    For ``rstd`` the reference column of ``valid`` is ignored: the reference is used (weight
    ``1/var_ref``) in every instance that has at least one valid neighbour. A reference variance
    that is not finite and > 0 (the batch marks the reference column not valid, so the quality
    step may leave it NaN) is replaced by the median variance of that instance's valid
    neighbours: unknown quality means equal weight, never zero weight.
    """
    check_kind(kind)
    var = np.asarray(var_m2, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if var.shape != ok.shape or var.ndim not in (2, 3):
        raise ConfigError(
            f"var_m2 and valid must have the same shape [B, N] or [B, K, N], got {var.shape} "
            f"and {ok.shape}"
        )
    squeeze = var.ndim == 2
    if squeeze:
        var = var[:, None, :]
        ok = ok[:, None, :]
    b, _, n = var.shape
    if kind == "rstd":
        r = as_ref(0 if ref is None else ref, b, n)
        is_ref = np.arange(n)[None, :] == r[:, None]  # [B, N]
        ok = ok & ~is_ref[:, None, :]
    bad = ok & ~(np.isfinite(var) & (var > 0))
    if bad.any():
        raise ConfigError(
            f"var_m2 must be finite and > 0 wherever valid; {int(bad.sum())} entries are not "
            "(fill them with tdoa_cli.model.quality.fill_unknown_variance)"
        )
    w = np.zeros(var.shape)
    np.divide(1.0, var, out=w, where=ok)
    if kind == "rstd":
        has = ok.any(axis=2)  # [B, K]
        bidx = np.arange(b)
        var_ref = var[bidx, :, r]  # [B, K]
        good = np.isfinite(var_ref) & (var_ref > 0)
        if not good.all():
            nb = np.where(ok, var, np.nan)
            fill = np.ones(var_ref.shape)
            rows = has & ~good
            if rows.any():
                fill[rows] = np.nanmedian(nb[rows], axis=-1)
            var_ref = np.where(good, var_ref, fill)
        w_ref = np.where(has, 1.0 / var_ref, 0.0)
        w[bidx, :, r] = w_ref
    return w[:, 0, :] if squeeze else w


def _units(anchors_m: FloatArray, pos_m: FloatArray) -> FloatArray:
    diff = pos_m[:, :, None, :] - anchors_m[None, None, :, :]
    d = np.sqrt(np.einsum("bkni,bkni->bkn", diff, diff))
    return np.asarray(diff / np.where(d > 0, d, 1.0)[..., None], dtype=np.float64)


def instance_info(
    anchors_m: FloatArray,
    pos_m: FloatArray,
    w: FloatArray,
    *,
    bias: bool,
    anchors_b_m: FloatArray | None = None,
) -> FloatArray:
    """Per-instance position information ``Q_k``, ``[B, K, 3, 3]`` (1/m^2).

    ``anchors_m`` ``[N, 3]``, ``pos_m`` ``[B, K, 3]`` (position at each instance), ``w``
    ``[B, K, N]`` weights (zero where unused). ``bias=True`` eliminates one common clock bias per
    instance (the RSTD/GLS information, see the module docstring). ``anchors_b_m`` ``[N, 3]``:
    pair columns, rows ``u_A - u_B``.
    """
    u = _units(anchors_m, pos_m)
    if anchors_b_m is not None:
        u = u - _units(anchors_b_m, pos_m)
    wu = w[..., None] * u
    q = np.einsum("bkni,bknj->bkij", wu, u)
    if bias:
        sw = w.sum(axis=2)
        swu = wu.sum(axis=2)  # [B, K, 3]
        q = q - swu[..., :, None] * swu[..., None, :] / np.where(sw > 0, sw, 1.0)[..., None, None]
    return np.asarray(q, dtype=np.float64)


def gnb_bias_info_loss(
    anchors_m: FloatArray,
    pos_m: FloatArray,
    w: FloatArray,
    t_s: FloatArray | None,
    bias_var_m2: FloatArray,
    *,
    bias: bool,
) -> FloatArray:
    """Return the information lost to a per-gNB range offset constant over the window.

    Such an offset is an RTD residual; the result is ``[B, S, S]`` with ``S = 3`` (``t_s`` None:
    one instance, position only) or 6.

    gNB ``n``'s offset ``b_n ~ N(0, bias_var_m2[n])`` (0: no offset) is a nuisance parameter of
    every measurement of that gNB (design row ``e_n``, centred per instance like the position rows
    when ``bias``, RSTD); eliminating it (Schur complement) is the same as a measurement covariance
    with ``bias_var_m2[n]`` fully correlated across instances. The bound's information is
    ``J - J_xb J_bb^-1 J_xb^T``: this function returns the subtracted term.
    """
    s2 = np.asarray(bias_var_m2, dtype=np.float64)
    has = np.isfinite(s2) & (s2 > 0)
    b, _, n = w.shape
    dim = 3 if t_s is None else 6
    if not has.any():
        return np.zeros((b, dim, dim))
    jxb, jbb = _offset_blocks(anchors_m, pos_m, w, t_s, bias=bias)
    jxb = np.where(has[None, :, None], jxb, 0.0)
    keep = has[None, :, None] & has[None, None, :]
    jbb = np.where(keep, jbb, np.eye(n)[None])
    jbb[:, np.arange(n), np.arange(n)] += np.where(has, 1.0 / np.where(has, s2, 1.0), 0.0)
    sol = np.linalg.solve(jbb, jxb)  # [B, N, S]
    return np.asarray(np.einsum("bns,bnt->bst", jxb, sol), dtype=np.float64)


def offset_sensitivity(
    anchors_m: FloatArray,
    pos_m: FloatArray,
    w: FloatArray,
    t_s: FloatArray | None,
    cov: FloatArray,
    *,
    bias: bool,
) -> FloatArray:
    """Return how a weighted least-squares estimate moves per metre of each gNB's range offset.

    The estimate has covariance ``cov`` ``[B, S, S]`` (the inverse of its information); the result
    is its shift per metre of a constant offset of each gNB's ranges: ``[B, S, N]``
    (``cov J_xb^T``; arguments as :func:`gnb_bias_info_loss`).
    """
    jxb, _ = _offset_blocks(anchors_m, pos_m, w, t_s, bias=bias)
    good = np.asarray(np.isfinite(cov).all(axis=(1, 2)), dtype=bool)
    c = np.where(good[:, None, None], cov, 0.0)
    out = np.einsum("bst,bnt->bsn", c, jxb)
    return np.where(good[:, None, None], out, np.nan)


def _offset_blocks(
    anchors_m: FloatArray, pos_m: FloatArray, w: FloatArray, t_s: FloatArray | None, *, bias: bool
) -> tuple[FloatArray, FloatArray]:
    """Return the information blocks of the per-gNB offsets.

    They are the cross information ``J_xb`` ``[B, N, S]`` of the state and per-gNB offsets, and the
    offsets' own information ``J_bb`` ``[B, N, N]`` (no prior).
    """
    b, _, n = w.shape
    diff = pos_m[:, :, None, :] - anchors_m[None, None, :, :]
    d = np.sqrt(np.einsum("bkni,bkni->bkn", diff, diff))
    u = diff / np.where(d > 0, d, 1.0)[..., None]
    x = u if t_s is None else np.concatenate([u, t_s[:, :, None, None] * u], axis=-1)
    wx = w[..., None] * x  # [B, K, N, S]
    jxb = wx.sum(axis=1)  # [B, N, S]
    jbb = np.zeros((b, n, n))
    jbb[:, np.arange(n), np.arange(n)] = w.sum(axis=1)
    if bias:
        sw = w.sum(axis=2)  # [B, K]
        inv = np.where(sw > 0, 1.0 / np.where(sw > 0, sw, 1.0), 0.0)
        swx = wx.sum(axis=2)  # [B, K, S]
        jxb = jxb - np.einsum("bks,bkn,bk->bns", swx, w, inv)
        jbb = jbb - np.einsum("bkn,bkm,bk->bnm", w, w, inv)
    return jxb, jbb


def _check_anchors(anchors_m: ArrayLike, n: int) -> FloatArray:
    a = np.asarray(anchors_m, dtype=np.float64)
    if a.shape != (n, 3):
        raise ConfigError(f"anchors_m must have shape ({n}, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ConfigError("anchors_m must be finite")
    return a


def fisher_snapshot(
    anchors_m: ArrayLike,
    pos_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    ref: ArrayLike | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> FloatArray:
    """Fisher information of a position from one snapshot, ``[B, 3, 3]`` (1/m^2).

    ``anchors_m`` ``[N, 3]`` ENU m; ``pos_m`` ``[B, 3]`` the position at which it is evaluated;
    ``var_m2``/``valid`` ``[B, N]`` (per-gNB variance, the reference's included for RSTD);
    ``ref`` ``[B]`` (RSTD only). ``docs/background.md`` §Position bound: TOA ``sum w u u^T``; RSTD ``H^T R^-1 H``
    (evaluated in the reference-free centred form); pair (``anchors_b_m`` ``[P, 3]``, the B
    anchor of each column) ``sum_p w_p (u_A - u_B)(u_A - u_B)^T``. ``gnb_bias_var_m2`` ``[N]``: variance of a
    per-gNB range offset (an RTD residual, :func:`gnb_bias_info_loss`); None: none.
    """
    w = measurement_weights(var_m2, valid, kind=kind, ref=ref)
    a = _check_anchors(anchors_m, w.shape[1])
    ab = _pair_anchors(kind, anchors_b_m, w.shape[-1])
    p = np.asarray(pos_m, dtype=np.float64).reshape(w.shape[0], 1, 3)
    q = instance_info(a, p, w[:, None, :], bias=kind == "rstd", anchors_b_m=ab)[:, 0]
    if gnb_bias_var_m2 is not None:
        s2 = _check_bias_var(gnb_bias_var_m2, w.shape[1])
        q = q - gnb_bias_info_loss(a, p, w[:, None, :], None, s2, bias=kind == "rstd")
    return np.asarray(q, dtype=np.float64)


def _check_bias_var(v: ArrayLike, n: int) -> FloatArray:
    s2 = np.asarray(v, dtype=np.float64)
    if s2.shape != (n,):
        raise ConfigError(f"gnb_bias_var_m2 must have shape ({n},), got {s2.shape}")
    if np.any(s2[np.isfinite(s2)] < 0):
        raise ConfigError("gnb_bias_var_m2 must be >= 0")
    return s2


def _pair_anchors(kind: str, anchors_b_m: ArrayLike | None, n: int) -> FloatArray | None:
    """Return the B anchors ``[P, 3]`` of a pair problem.

    They are required for ``pair`` and refused otherwise.
    """
    if (kind == "pair") != (anchors_b_m is not None):
        raise ConfigError("anchors_b_m is required for kind pair and only for it")
    return None if anchors_b_m is None else _check_anchors(anchors_b_m, n)


def velocity_prior_info(
    velocity_prior_sigma_mps: tuple[float, float] | None,
) -> FloatArray:
    """Return the information ``[3, 3]`` (s^2/m^2) of a zero-mean Gaussian velocity prior.

    Its ``(horizontal, vertical)`` sigmas are in m/s; zeros for ``None``.
    """
    if velocity_prior_sigma_mps is None:
        return np.zeros((3, 3))
    try:
        sh, sv = (float(s) for s in velocity_prior_sigma_mps)
    except (TypeError, ValueError) as err:
        raise ConfigError(
            "velocity_prior_sigma_mps must be (horizontal, vertical) in m/s, or None, got "
            f"{velocity_prior_sigma_mps!r}"
        ) from err
    for name, s in (("horizontal", sh), ("vertical", sv)):
        if not (np.isfinite(s) and s > 0):
            raise ConfigError(
                f"velocity_prior_sigma_mps {name} sigma must be in (0, inf) m/s, got {s}"
            )
    return np.diag([1.0 / sh**2, 1.0 / sh**2, 1.0 / sv**2])


def window_info_from_instances(q: FloatArray, t_s: FloatArray, prior: FloatArray) -> FloatArray:
    """Assemble the ``[B, 6, 6]`` information of ``(p_K, v)``.

    From per-instance ``Q_k`` ``[B, K, 3, 3]``, instance times ``t_s`` ``[B, K]`` and the velocity
    prior ``[3, 3]``.
    """
    return _window_info_with_prior(_window_info_sums(q, t_s), prior)


def _window_info_sums(q: FloatArray, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return ``sum_k Q_k``, ``sum_k t_k Q_k`` and ``sum_k t_k^2 Q_k``, each ``[B, 3, 3]``."""
    t = t_s[..., None, None]
    return q.sum(axis=1), (t * q).sum(axis=1), (t * t * q).sum(axis=1)


def _window_info_with_prior(
    sums: tuple[FloatArray, FloatArray, FloatArray], prior: FloatArray
) -> FloatArray:
    """Assemble the ``[B, 6, 6]`` information from :func:`_window_info_sums` and a prior."""
    s0, s1, s2 = sums
    j = np.empty((s0.shape[0], 6, 6))
    j[:, :3, :3] = s0
    j[:, :3, 3:] = s1
    j[:, 3:, :3] = j[:, :3, 3:].transpose(0, 2, 1)
    j[:, 3:, 3:] = s2 + prior
    return j


def fisher_window(
    anchors_m: ArrayLike,
    pos_latest_m: ArrayLike,
    vel_mps: ArrayLike,
    t_s: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    ref: ArrayLike | None = None,
    velocity_prior_sigma_mps: tuple[float, float] | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> FloatArray:
    """Fisher information of ``(p_K, v)`` from a window of ``K`` instances, ``[B, 6, 6]``.

    ``pos_latest_m`` ``[B, 3]`` (position at ``t = 0``), ``vel_mps`` ``[B, 3]``, ``t_s``
    ``[B, K]`` (s, <= 0, latest at 0), ``var_m2``/``valid`` ``[B, K, N]``. Order of the state:
    ``(e, n, u, ve, vn, vu)``; units 1/m^2, s/m^2, s^2/m^2 in the blocks. Instances with a
    non-finite time drop out. See the module docstring for the model; ``gnb_bias_var_m2`` as in
    :func:`fisher_snapshot` (one offset per gNB for the whole window).
    """
    return fisher_window_priors(
        anchors_m,
        pos_latest_m,
        vel_mps,
        t_s,
        var_m2,
        valid,
        kind=kind,
        ref=ref,
        velocity_prior_sigmas_mps=(velocity_prior_sigma_mps,),
        anchors_b_m=anchors_b_m,
        gnb_bias_var_m2=gnb_bias_var_m2,
    )[0]


def fisher_window_priors(
    anchors_m: ArrayLike,
    pos_latest_m: ArrayLike,
    vel_mps: ArrayLike,
    t_s: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    velocity_prior_sigmas_mps: Sequence[tuple[float, float] | None],
    ref: ArrayLike | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> list[FloatArray]:
    """Return :func:`fisher_window` once per velocity prior of ``velocity_prior_sigmas_mps``.

    The prior enters the velocity block alone, so the per-instance information and the RTD
    residuals' loss are computed once and the prior added to each copy: every matrix is the
    one :func:`fisher_window` gives with that prior, to the bit.
    """
    w = measurement_weights(var_m2, valid, kind=kind, ref=ref)
    if w.ndim != 3:
        raise ConfigError(f"var_m2 and valid must have shape [B, K, N], got {w.shape}")
    b, k, n = w.shape
    a = _check_anchors(anchors_m, n)
    ab = _pair_anchors(kind, anchors_b_m, n)
    t = np.asarray(t_s, dtype=np.float64)
    if t.shape != (b, k):
        raise ConfigError(f"t_s must have shape ({b}, {k}), got {t.shape}")
    infos = [velocity_prior_info(p) for p in velocity_prior_sigmas_mps]  # fail before any work
    w = np.where(np.isfinite(t)[..., None], w, 0.0)
    t = np.where(np.isfinite(t), t, 0.0)
    p = np.asarray(pos_latest_m, dtype=np.float64).reshape(b, 3)
    v = np.asarray(vel_mps, dtype=np.float64).reshape(b, 3)
    pos_k = p[:, None, :] + v[:, None, :] * t[..., None]
    q = instance_info(a, pos_k, w, bias=kind == "rstd", anchors_b_m=ab)
    loss = None
    if gnb_bias_var_m2 is not None:
        s2 = _check_bias_var(gnb_bias_var_m2, n)
        loss = gnb_bias_info_loss(a, pos_k, w, t, s2, bias=kind == "rstd")
    sums = _window_info_sums(q, t)
    out = []
    for prior in infos:
        j = _window_info_with_prior(sums, prior)
        out.append(j if loss is None else j - loss)
    return out


def inv_info(j: ArrayLike) -> FloatArray:
    """Inverse of batched symmetric positive semi-definite matrices ``[..., S, S]``.

    Singular (or non-finite) matrices give ``+inf`` on the diagonal and NaN off it. 3x3 uses the
    closed-form adjugate (fast; relative determinant test), larger sizes an eigendecomposition
    (relative smallest-eigenvalue test).
    """
    m = np.asarray(j, dtype=np.float64)
    s = m.shape[-1]
    flat = m.reshape(-1, s, s)
    finite = np.asarray(np.isfinite(flat).all(axis=(1, 2)), dtype=bool)
    safe = np.where(finite[:, None, None], flat, np.eye(s))
    if s == 3:
        inv, ok = _inv3(safe)
    else:
        lam, vec = np.linalg.eigh(safe)
        scale = np.abs(lam).max(axis=1)
        ok = (lam[:, 0] > SINGULAR_RTOL * scale) & (scale > 0)
        lam_safe = np.where(ok[:, None], lam, 1.0)
        inv = np.einsum("bij,bj,bkj->bik", vec, 1.0 / lam_safe, vec)
    ok = ok & finite
    bad = np.where(np.eye(s, dtype=bool), np.inf, np.nan)
    out = np.where(ok[:, None, None], inv, bad[None])
    return out.reshape(m.shape)


def _inv3(m: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Closed-form inverse of ``[B, 3, 3]`` matrices and a non-singularity mask."""
    a, b, c = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    d, e, f = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    g, h, i = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    co = np.empty_like(m)
    co[:, 0, 0] = e * i - f * h
    co[:, 0, 1] = c * h - b * i
    co[:, 0, 2] = b * f - c * e
    co[:, 1, 0] = f * g - d * i
    co[:, 1, 1] = a * i - c * g
    co[:, 1, 2] = c * d - a * f
    co[:, 2, 0] = d * h - e * g
    co[:, 2, 1] = b * g - a * h
    co[:, 2, 2] = a * e - b * d
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    scale = np.abs(m).max(axis=(1, 2)) ** 3
    ok = (np.abs(det) > SINGULAR_RTOL * scale) & (scale > 0)
    inv = co / np.where(ok, det, 1.0)[:, None, None]
    return inv, ok


def crlb_snapshot(
    anchors_m: ArrayLike,
    pos_m: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    ref: ArrayLike | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> FloatArray:
    """Return the Cramér-Rao bound on the position covariance, ``[B, 3, 3]`` (m^2).

    It is the inverse of :func:`fisher_snapshot` (``docs/background.md`` §Position bound:
    CRLB = J^-1). Singular -> inf diagonal.
    """
    return inv_info(
        fisher_snapshot(
            anchors_m,
            pos_m,
            var_m2,
            valid,
            kind=kind,
            ref=ref,
            anchors_b_m=anchors_b_m,
            gnb_bias_var_m2=gnb_bias_var_m2,
        )
    )


def crlb_window(
    anchors_m: ArrayLike,
    pos_latest_m: ArrayLike,
    vel_mps: ArrayLike,
    t_s: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    ref: ArrayLike | None = None,
    velocity_prior_sigma_mps: tuple[float, float] | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> FloatArray:
    """Return the bound on the covariance of ``(p_K, v)``, ``[B, 6, 6]``.

    It is the inverse of :func:`fisher_window`. The block ``[:3, :3]`` (m^2) bounds the latest
    position with the velocity unknown. Singular -> inf diagonal.
    """
    return inv_info(
        fisher_window(
            anchors_m,
            pos_latest_m,
            vel_mps,
            t_s,
            var_m2,
            valid,
            kind=kind,
            ref=ref,
            velocity_prior_sigma_mps=velocity_prior_sigma_mps,
            anchors_b_m=anchors_b_m,
            gnb_bias_var_m2=gnb_bias_var_m2,
        )
    )


def crlb_window_priors(
    anchors_m: ArrayLike,
    pos_latest_m: ArrayLike,
    vel_mps: ArrayLike,
    t_s: ArrayLike,
    var_m2: ArrayLike,
    valid: ArrayLike,
    *,
    kind: str,
    velocity_prior_sigmas_mps: Sequence[tuple[float, float] | None],
    ref: ArrayLike | None = None,
    anchors_b_m: ArrayLike | None = None,
    gnb_bias_var_m2: ArrayLike | None = None,
) -> list[FloatArray]:
    """Return :func:`crlb_window` once per velocity prior (:func:`fisher_window_priors`)."""
    return [
        inv_info(j)
        for j in fisher_window_priors(
            anchors_m,
            pos_latest_m,
            vel_mps,
            t_s,
            var_m2,
            valid,
            kind=kind,
            ref=ref,
            velocity_prior_sigmas_mps=velocity_prior_sigmas_mps,
            anchors_b_m=anchors_b_m,
            gnb_bias_var_m2=gnb_bias_var_m2,
        )
    ]


def peb_m(cov: ArrayLike) -> FloatArray:
    """Return the position error bound ``sqrt(tr C_pos)`` (m), ``[B]``.

    Of ``[B, S, S]`` covariances whose first three states are the ENU position (``S`` = 3 or 6).
    """
    c = np.asarray(cov, dtype=np.float64)
    return np.asarray(np.sqrt(c[..., 0, 0] + c[..., 1, 1] + c[..., 2, 2]), dtype=np.float64)


def peb_horizontal_m(cov: ArrayLike) -> FloatArray:
    """Horizontal position error bound ``sqrt(C_ee + C_nn)`` (m), ``[B]``."""
    c = np.asarray(cov, dtype=np.float64)
    return np.asarray(np.sqrt(c[..., 0, 0] + c[..., 1, 1]), dtype=np.float64)


def peb_vertical_m(cov: ArrayLike) -> FloatArray:
    """Vertical position error bound ``sqrt(C_uu)`` (m), ``[B]``."""
    c = np.asarray(cov, dtype=np.float64)
    return np.asarray(np.sqrt(c[..., 2, 2]), dtype=np.float64)
