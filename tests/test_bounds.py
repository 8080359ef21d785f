"""Tests of tdoa_cli.estimation.bounds against closed forms and slow explicit-matrix implementations."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.bounds import (
    crlb_snapshot,
    crlb_window,
    crlb_window_priors,
    fisher_snapshot,
    fisher_window,
    fisher_window_priors,
    inv_info,
    measurement_weights,
    peb_horizontal_m,
    peb_m,
    peb_vertical_m,
    velocity_prior_info,
)

F = NDArray[np.float64]


def layout(rng: np.random.Generator, n: int = 8) -> F:
    """gNBs within 120 m at 0-5 m height (the paper's deployment, Tab. I)."""
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(20, 120, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 5, n)], axis=1)


def uav(rng: np.random.Generator, b: int) -> F:
    rr = 100 * np.sqrt(rng.uniform(0, 1, b))
    th = rng.uniform(0, 2 * np.pi, b)
    return np.stack([rr * np.cos(th), rr * np.sin(th), rng.uniform(20, 30, b)], axis=1)


def unit(p: F, a: F) -> F:
    d = p - a
    return d / np.linalg.norm(d)


def slow_toa_info(a: F, p: F, var: F, valid: NDArray[np.bool_]) -> F:
    j = np.zeros((3, 3))
    for n in range(a.shape[0]):
        if valid[n]:
            u = unit(p, a[n])
            j += np.outer(u, u) / var[n]
    return j


def slow_rstd_info(a: F, p: F, var: F, valid: NDArray[np.bool_], ref: int) -> F:
    """docs/background.md §Position bound literally: H rows (u_i - u_ref)^T, R = diag(sigma_i^2) + sigma_ref^2 11^T."""
    nb = [n for n in range(a.shape[0]) if valid[n] and n != ref]
    h = np.array([unit(p, a[n]) - unit(p, a[ref]) for n in nb])
    r = np.diag(var[nb]) + var[ref] * np.ones((len(nb), len(nb)))
    return np.asarray(h.T @ np.linalg.solve(r, h))


def test_toa_fisher_matches_sum_of_outer_products() -> None:
    rng = np.random.default_rng(1)
    a = layout(rng)
    p = uav(rng, 20)
    var = rng.uniform(0.2, 5.0, (20, 8))
    valid = rng.uniform(size=(20, 8)) > 0.2
    j = fisher_snapshot(a, p, var, valid, kind="toa")
    for i in range(20):
        np.testing.assert_allclose(j[i], slow_toa_info(a, p[i], var[i], valid[i]), atol=1e-12)


def test_rstd_fisher_matches_explicit_gls_and_does_not_depend_on_reference() -> None:
    rng = np.random.default_rng(2)
    a = layout(rng)
    p = uav(rng, 10)
    var = rng.uniform(0.2, 5.0, (10, 8))
    valid = np.ones((10, 8), dtype=bool)
    ref_infos = []
    for ref in range(8):
        j = fisher_snapshot(a, p, var, valid, kind="rstd", ref=np.full(10, ref))
        for i in range(10):
            np.testing.assert_allclose(
                j[i], slow_rstd_info(a, p[i], var[i], valid[i], ref), rtol=1e-9, atol=1e-12
            )
        ref_infos.append(j)
    for j in ref_infos[1:]:
        np.testing.assert_allclose(j, ref_infos[0], rtol=1e-9, atol=1e-12)


def test_rstd_fisher_equals_toa_with_unknown_clock_bias_eliminated() -> None:
    rng = np.random.default_rng(3)
    a = layout(rng)
    p = uav(rng, 10)
    var = rng.uniform(0.2, 5.0, (10, 8))
    valid = np.ones((10, 8), dtype=bool)
    j = fisher_snapshot(a, p, var, valid, kind="rstd", ref=np.full(10, 3))
    for i in range(10):
        # TOA with a common bias b: Jacobian rows [u_n^T, 1]; Schur complement on b.
        g = np.array([[*unit(p[i], a[n]), 1.0] for n in range(8)])
        full = g.T @ np.diag(1.0 / var[i]) @ g
        schur = full[:3, :3] - np.outer(full[:3, 3], full[3, :3]) / full[3, 3]
        np.testing.assert_allclose(j[i], schur, rtol=1e-9, atol=1e-12)


def test_static_window_gives_k_times_the_snapshot_information() -> None:
    rng = np.random.default_rng(4)
    a = layout(rng)
    b, k = 6, 5
    p = uav(rng, b)
    var1 = rng.uniform(0.2, 5.0, (b, 8))
    var = np.repeat(var1[:, None, :], k, axis=1)
    valid = np.ones((b, k, 8), dtype=bool)
    t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
    for kind in ("toa", "rstd"):
        js = fisher_snapshot(a, p, var1, valid[:, 0], kind=kind, ref=np.zeros(b, dtype=np.int64))
        jw = fisher_window(
            a, p, np.zeros((b, 3)), t, var, valid, kind=kind, ref=np.zeros(b, dtype=np.int64)
        )
        np.testing.assert_allclose(jw[:, :3, :3], k * js, rtol=1e-10)
        # Unknown velocity can only lose information on the position: C_w - (K J)^-1 >= 0.
        cw = crlb_window(
            a, p, np.zeros((b, 3)), t, var, valid, kind=kind, ref=np.zeros(b, dtype=np.int64)
        )
        diff = cw[:, :3, :3] - inv_info(k * js)
        assert np.linalg.eigvalsh(diff).min() > -1e-9


def numeric_window_info(
    a: F,
    p: F,
    v: F,
    t: F,
    var: F,
    valid: NDArray[np.bool_],
    kind: str,
    ref: int,
    gnb_bias_var: F | None = None,
) -> F:
    """Slow oracle: finite-difference Jacobian of the stacked measurement model and the explicit
    block-diagonal covariance (RSTD: one reference-correlated block per instance). With
    ``gnb_bias_var``, every pair of measurements of gNB ``n`` (any instances) shares the variance
    of its constant offset (RSTD: ``b_n - b_ref``, so the reference's is shared by all)."""

    def model(x: F) -> F:
        out = []
        for kk in range(t.shape[0]):
            pk = x[:3] + x[3:] * t[kk]
            d = np.linalg.norm(pk - a, axis=1)
            if kind == "toa":
                out += [d[n] for n in range(a.shape[0]) if valid[kk, n]]
            else:
                out += [d[n] - d[ref] for n in range(a.shape[0]) if valid[kk, n] and n != ref]
        return np.array(out)

    x0 = np.concatenate([p, v])
    h = np.zeros((model(x0).size, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1e-5
        h[:, i] = (model(x0 + e) - model(x0 - e)) / 2e-5
    blocks = []
    for kk in range(t.shape[0]):
        if kind == "toa":
            blocks.append(np.diag([var[kk, n] for n in range(a.shape[0]) if valid[kk, n]]))
        else:
            nb = [n for n in range(a.shape[0]) if valid[kk, n] and n != ref]
            blocks.append(np.diag(var[kk, nb]) + var[kk, ref] * np.ones((len(nb), len(nb))))
    m = sum(bl.shape[0] for bl in blocks)
    r = np.zeros((m, m))
    o = 0
    for bl in blocks:
        r[o : o + bl.shape[0], o : o + bl.shape[0]] = bl
        o += bl.shape[0]
    if gnb_bias_var is not None:
        gnb = [
            n
            for kk in range(t.shape[0])
            for n in range(a.shape[0])
            if valid[kk, n] and (kind == "toa" or n != ref)
        ]
        same = np.equal.outer(gnb, gnb)
        r = r + same * gnb_bias_var[np.array(gnb)][:, None]
        if kind == "rstd":
            r = r + gnb_bias_var[ref]
    return np.asarray(h.T @ np.linalg.solve(r, h))


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_window_fisher_matches_numeric_jacobian(kind: str) -> None:
    rng = np.random.default_rng(5)
    a = layout(rng)
    b, k = 4, 4
    p = uav(rng, b)
    v = rng.uniform(-25, 25, (b, 3))
    t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
    var = rng.uniform(0.2, 5.0, (b, k, 8))
    valid = rng.uniform(size=(b, k, 8)) > 0.25
    valid[:, :, 2] = True  # the reference
    jw = fisher_window(a, p, v, t, var, valid, kind=kind, ref=np.full(b, 2))
    for i in range(b):
        ref_info = numeric_window_info(a, p[i], v[i], t[i], var[i], valid[i], kind, 2)
        np.testing.assert_allclose(jw[i], ref_info, rtol=1e-6, atol=1e-8)


def test_velocity_prior_shrinks_the_bound() -> None:
    rng = np.random.default_rng(6)
    a = layout(rng)
    b, k = 5, 4
    p = uav(rng, b)
    v = rng.uniform(-20, 20, (b, 3))
    t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
    var = rng.uniform(0.2, 5.0, (b, k, 8))
    valid = np.ones((b, k, 8), dtype=bool)
    c0 = crlb_window(a, p, v, t, var, valid, kind="toa")
    c1 = crlb_window(a, p, v, t, var, valid, kind="toa", velocity_prior_sigma_mps=(30.0, 3.0))
    assert np.linalg.eigvalsh(c0 - c1).min() > -1e-9
    assert (peb_m(c1) < peb_m(c0)).all()
    j0 = fisher_window(a, p, v, t, var, valid, kind="toa")
    j1 = fisher_window(a, p, v, t, var, valid, kind="toa", velocity_prior_sigma_mps=(30.0, 3.0))
    np.testing.assert_allclose(
        j1 - j0, np.broadcast_to(np.diag([0, 0, 0, 1 / 900, 1 / 900, 1 / 9]), j0.shape), atol=1e-12
    )


def test_singular_information_gives_infinite_bound_not_an_exception() -> None:
    rng = np.random.default_rng(7)
    a = layout(rng, 4)
    p = uav(rng, 3)
    var = np.ones((3, 4))
    valid = np.array([[True, True, False, False], [True, False, False, False], [True] * 4])
    c = crlb_snapshot(a, p, var, valid, kind="toa")
    assert np.isinf(peb_m(c[:2])).all()
    assert np.isfinite(peb_m(c[2:])).all()
    # RSTD with three gNBs (two differences) is singular in 3-D.
    valid_r = np.array([[True, True, True, False]] * 3)
    cr = crlb_snapshot(a, p, var, valid_r, kind="rstd", ref=np.zeros(3, dtype=np.int64))
    assert np.isinf(peb_m(cr)).all()
    # A window of one instance has no velocity information.
    cw = crlb_window(
        a, p, np.zeros((3, 3)), np.zeros((3, 1)), var[:, None], valid[:, None], kind="toa"
    )
    assert np.isinf(peb_m(cw)).all()


def test_inverse_matches_numpy_and_peb_parts() -> None:
    rng = np.random.default_rng(8)
    m3 = rng.standard_normal((50, 3, 3))
    s3 = m3 @ m3.transpose(0, 2, 1) + 0.1 * np.eye(3)
    m6 = rng.standard_normal((50, 6, 6))
    s6 = m6 @ m6.transpose(0, 2, 1) + 0.1 * np.eye(6)
    np.testing.assert_allclose(inv_info(s3), np.linalg.inv(s3), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(inv_info(s6), np.linalg.inv(s6), rtol=1e-8, atol=1e-10)
    c = np.array([np.diag([4.0, 9.0, 16.0])])
    np.testing.assert_allclose(peb_m(c), [np.sqrt(29.0)])
    np.testing.assert_allclose(peb_horizontal_m(c), [np.sqrt(13.0)])
    np.testing.assert_allclose(peb_vertical_m(c), [4.0])


def test_rstd_reference_variance_falls_back_to_neighbour_median() -> None:
    var = np.array([[np.nan, 1.0, 4.0, 9.0]])
    valid = np.array([[False, True, True, True]])
    w = measurement_weights(var, valid, kind="rstd", ref=np.array([0]))
    np.testing.assert_allclose(w, [[1 / 4.0, 1.0, 1 / 4.0, 1 / 9.0]])
    w2 = measurement_weights(
        np.array([[2.0, 1.0, 4.0, 9.0]]), valid, kind="rstd", ref=np.array([0])
    )
    np.testing.assert_allclose(w2, [[0.5, 1.0, 0.25, 1 / 9.0]])


def test_invalid_inputs_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="var_m2 must be finite"):
        measurement_weights(np.array([[np.nan, 1.0]]), np.array([[True, True]]), kind="toa")
    with pytest.raises(ConfigError, match="kind must be one of"):
        measurement_weights(np.ones((1, 2)), np.ones((1, 2), dtype=bool), kind="tdoa")
    with pytest.raises(ConfigError, match="ref must be in"):
        measurement_weights(np.ones((1, 2)), np.ones((1, 2), dtype=bool), kind="rstd", ref=5)
    with pytest.raises(ConfigError, match="velocity_prior_sigma_mps horizontal"):
        crlb_window(
            np.zeros((3, 3)),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            np.zeros((1, 1)),
            np.ones((1, 1, 3)),
            np.ones((1, 1, 3), dtype=bool),
            kind="toa",
            velocity_prior_sigma_mps=(0.0, 1.0),
        )


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_unknown_velocity_bound_is_line_fit_endpoint_factor(kind: str) -> None:
    """Static geometry (v = 0): J = M (x) Q with M = [[K, sum t], [sum t, sum t^2]], so the
    latest-position bound is the snapshot bound times the end-point variance factor of a
    straight-line fit, 2 (2K - 1) / (K (K + 1)) for equally spaced instances ending at 0."""
    rng = np.random.default_rng(9)
    a = layout(rng)
    b = 5
    p = uav(rng, b)
    var1 = rng.uniform(0.2, 5.0, (b, 8))
    ref = np.zeros(b, dtype=np.int64)
    cs = crlb_snapshot(a, p, var1, np.ones((b, 8), dtype=bool), kind=kind, ref=ref)
    for k in (2, 3, 5, 10):
        t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
        var = np.repeat(var1[:, None, :], k, axis=1)
        cw = crlb_window(
            a, p, np.zeros((b, 3)), t, var, np.ones((b, k, 8), dtype=bool), kind=kind, ref=ref
        )
        np.testing.assert_allclose(cw[:, :3, :3], cs * 2 * (2 * k - 1) / (k * (k + 1)), rtol=1e-7)


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_gnb_offset_is_a_covariance_fully_correlated_across_instances(kind: str) -> None:
    """An RTD residual per gNB: the bound equals the explicit GLS bound with that variance shared
    by every instance of the gNB, and it no longer shrinks like 1/K."""
    rng = np.random.default_rng(9)
    a = layout(rng)
    b, k = 3, 5
    p = uav(rng, b)
    v = rng.uniform(-25, 25, (b, 3))
    t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
    var = rng.uniform(0.2, 5.0, (b, k, 8))
    valid = rng.uniform(size=(b, k, 8)) > 0.25
    valid[:, :, 2] = True
    s2 = rng.uniform(0.0, 3.0, 8)
    s2[4] = 0.0  # a gNB without a residual
    jw = fisher_window(a, p, v, t, var, valid, kind=kind, ref=np.full(b, 2), gnb_bias_var_m2=s2)
    for i in range(b):
        oracle = numeric_window_info(a, p[i], v[i], t[i], var[i], valid[i], kind, 2, s2)
        np.testing.assert_allclose(jw[i], oracle, rtol=1e-6, atol=1e-8)
    js = fisher_snapshot(
        a, p, var[:, -1], valid[:, -1], kind=kind, ref=np.full(b, 2), gnb_bias_var_m2=s2
    )
    for i in range(b):
        one = numeric_window_info(a, p[i], v[i], t[i, -1:], var[i, -1:], valid[i, -1:], kind, 2, s2)
        np.testing.assert_allclose(js[i], one[:3, :3], rtol=1e-6, atol=1e-8)
    # static, all valid: the offset's share does not average out (K copies of one instance)
    full = np.ones((1, 40, 8), dtype=bool)
    vv = np.full((1, 40, 8), 1.0)
    tt = -0.02 * np.arange(40)[::-1][None, :]
    big = np.full(8, 1.0)
    c_off = crlb_window(a, p[:1], np.zeros((1, 3)), tt, vv, full, kind="toa", gnb_bias_var_m2=big)
    c_snap = crlb_snapshot(a, p[:1], vv[:, -1], full[:, -1], kind="toa", gnb_bias_var_m2=big)
    # the window bound can never fall below the offset-only snapshot bound (offset var alone)
    c_floor = crlb_snapshot(a, p[:1], big[None, :] * 1.0, full[:, -1], kind="toa")
    assert peb_m(c_off)[0] >= peb_m(c_floor)[0] * (1 - 1e-9)
    assert peb_m(c_off)[0] < peb_m(c_snap)[0]


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_window_bounds_of_several_priors_are_one_call_each(kind: str) -> None:
    """crlb_window_priors shares the per-instance information and the RTD loss between the
    priors: each result must be crlb_window with that prior exactly, the prior must enter the
    velocity block alone, and the results must not share memory (no in-place reuse)."""
    rng = np.random.default_rng(1719)
    a = layout(rng)
    b, k = 30, 6
    p = uav(rng, b)
    v = rng.uniform(-25, 25, (b, 3))
    t = np.tile(-0.02 * np.arange(k)[::-1], (b, 1))
    var = rng.uniform(0.2, 5.0, (b, k, 8))
    valid = rng.uniform(size=(b, k, 8)) > 0.25
    valid[:, :, 2] = True
    bias = rng.uniform(0.0, 2.0, 8)
    priors = [None, (30.0, 3.0), (5.0, 1.0)]
    kw = {"kind": kind, "ref": np.full(b, 2), "gnb_bias_var_m2": bias}
    got = crlb_window_priors(a, p, v, t, var, valid, velocity_prior_sigmas_mps=priors, **kw)
    infos = fisher_window_priors(a, p, v, t, var, valid, velocity_prior_sigmas_mps=priors, **kw)
    assert len(got) == len(infos) == 3
    for prior, c, j in zip(priors, got, infos, strict=True):
        want = crlb_window(a, p, v, t, var, valid, velocity_prior_sigma_mps=prior, **kw)
        assert np.array_equal(c, want, equal_nan=True)
        assert np.array_equal(
            j, fisher_window(a, p, v, t, var, valid, velocity_prior_sigma_mps=prior, **kw)
        )
        extra = np.zeros((6, 6))
        extra[3:, 3:] = velocity_prior_info(prior)
        np.testing.assert_allclose(
            j - infos[0], np.broadcast_to(extra, j.shape), rtol=1e-12, atol=1e-9
        )
    assert not np.shares_memory(infos[0], infos[1])
