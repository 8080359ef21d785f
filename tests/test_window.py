"""Tests of tdoa_cli.estimation.window: exact constant-velocity flights, the K=1 reduction, missing data, the
velocity prior, covariance and an independent scipy fit."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from numpy.typing import NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation import solve as solve_mod
from tdoa_cli.estimation import window as window_mod
from tdoa_cli.estimation.bounds import crlb_snapshot, crlb_window, fisher_snapshot, inv_info
from tdoa_cli.model.batch import STATUS_CONVERGED, STATUS_TOO_FEW

# UAVs above gNBs (the paper's geometry): the receiver side is declared, as the simulator does.
solve = partial(solve_mod.solve, receiver_side="above")
solve_window = partial(window_mod.solve_window, receiver_side="above")

F = NDArray[np.float64]
KINDS = ("toa", "rstd")


def layout(rng: np.random.Generator, n: int = 8) -> F:
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(20, 120, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 5, n)], axis=1)


def flight(rng: np.random.Generator, b: int, k: int, dt_s: float = 0.02) -> tuple[F, F, F]:
    """Latest positions [B, 3], velocities [B, 3] (14-25 m/s level, +-1 m/s vertical, the
    paper's 50-90 km/h) and instance times [B, K] (PRS every 20 ms, latest at 0)."""
    rr = 100 * np.sqrt(rng.uniform(0, 1, b))
    th = rng.uniform(0, 2 * np.pi, b)
    p = np.stack([rr * np.cos(th), rr * np.sin(th), rng.uniform(20, 30, b)], axis=1)
    sp = rng.uniform(14, 25, b)
    hd = rng.uniform(0, 2 * np.pi, b)
    v = np.stack([sp * np.cos(hd), sp * np.sin(hd), rng.uniform(-1, 1, b)], axis=1)
    t = np.tile(-dt_s * np.arange(k)[::-1], (b, 1))
    return p, v, t


def measure(a: F, p: F, v: F, t: F, kind: str, ref: NDArray[np.int64], noise: F | None = None) -> F:
    pos = p[:, None, :] + v[:, None, :] * t[..., None]
    d = np.linalg.norm(pos[:, :, None, :] - a[None, None], axis=3)
    if noise is not None:
        d = d + noise
    if kind == "rstd":
        d = d - d[np.arange(p.shape[0]), :, ref][:, :, None]
    return np.asarray(d)


@pytest.mark.parametrize("kind", KINDS)
def test_noise_free_constant_velocity_flight_is_solved_exactly(kind: str) -> None:
    rng = np.random.default_rng(30)
    for k in (2, 3, 5, 8):
        a = layout(rng)
        p, v, t = flight(rng, 300, k)
        ref = rng.integers(0, 8, 300)
        m = measure(a, p, v, t, kind, ref)
        var = rng.uniform(0.25, 4.0, m.shape)
        f = solve_window(a, m, var, np.ones(m.shape, bool), t, kind=kind, ref=ref)
        assert (f.status == STATUS_CONVERGED).all()
        assert np.abs(f.position_m - p).max() < 1e-3
        assert f.velocity_mps is not None
        assert np.abs(f.velocity_mps - v).max() < 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_single_instance_reduces_to_the_snapshot_solve(kind: str) -> None:
    rng = np.random.default_rng(31)
    a = layout(rng)
    p, v, t = flight(rng, 100, 1)
    ref = rng.integers(0, 8, 100)
    var = rng.uniform(0.25, 4.0, (100, 1, 8))
    m = measure(a, p, v, t, kind, ref, rng.standard_normal((100, 1, 8)) * np.sqrt(var))
    valid = np.ones(m.shape, bool)
    s = solve(a, m[:, 0], var[:, 0], valid[:, 0], kind=kind, ref=ref, tol_m=1e-9, max_iter=50)
    w = solve_window(a, m, var, valid, t, kind=kind, ref=ref, tol_m=1e-9, max_iter=50)
    both = s.solved & w.solved
    assert both.mean() > 0.98
    # Equal to within 1e-3 standard deviations (near the gNB plane the height is very flat).
    dp = w.position_m[both] - s.position_m[both]
    maha = np.einsum("bi,bij,bj->b", dp, np.linalg.inv(s.covariance_m2[both]), dp)
    assert maha.max() < 1e-6
    assert np.median(np.abs(dp)) < 1e-7
    c = crlb_snapshot(a, w.position_m[both], var[both, 0], valid[both, 0], kind=kind, ref=ref[both])
    np.testing.assert_allclose(w.covariance_m2[both], c, rtol=1e-7, atol=1e-10)
    assert (w.status == s.status).mean() > 0.98
    assert w.velocity_mps is not None and np.isnan(w.velocity_mps).all()  # unobservable
    wp = solve_window(
        a,
        m,
        var,
        valid,
        t,
        kind=kind,
        ref=ref,
        tol_m=1e-9,
        max_iter=50,
        velocity_prior_sigma_mps=(30.0, 3.0),
    )
    both = s.solved & wp.solved
    dp = wp.position_m[both] - s.position_m[both]
    maha = np.einsum("bi,bij,bj->b", dp, np.linalg.inv(s.covariance_m2[both]), dp)
    assert maha.max() < 1e-6
    assert wp.velocity_mps is not None
    np.testing.assert_allclose(wp.velocity_mps[both], 0.0, atol=1e-9)  # the prior's mean


@pytest.mark.parametrize("kind", KINDS)
def test_missing_entries_and_instances_drop_out(kind: str) -> None:
    rng = np.random.default_rng(32)
    a = layout(rng, 10)
    b, k = 200, 5
    p, v, t = flight(rng, b, k)
    ref = rng.integers(0, 10, b)
    m = measure(a, p, v, t, kind, ref)
    valid = rng.uniform(size=m.shape) > 0.3
    valid[np.arange(b), :, ref] = True
    valid[: b // 2, -1, :] = False  # the latest instance missing: p_K is extrapolated with v
    valid[b // 2 :, 1, :] = False  # a middle instance missing
    t[: b // 4, -1] = np.nan  # the time of a missing instance may be unknown
    m = np.where(valid, m, np.nan)
    var = np.where(valid, rng.uniform(0.5, 2.0, m.shape), np.nan)
    if kind == "rstd":
        var[np.arange(b), :, ref] = 1.0
        valid[np.arange(b), :, ref] = False
    f = solve_window(a, m, var, valid, t, kind=kind, ref=ref)
    assert (f.status == STATUS_CONVERGED).all()
    assert np.abs(f.position_m - p).max() < 1e-3
    assert f.velocity_mps is not None
    assert np.abs(f.velocity_mps - v).max() < 1e-3


def test_too_few_measurements() -> None:
    rng = np.random.default_rng(33)
    a = layout(rng, 6)
    p, v, t = flight(rng, 4, 3)
    m = measure(a, p, v, t, "toa", np.zeros(4, np.int64))
    valid = np.zeros(m.shape, bool)
    valid[0, :, :2] = True  # two gNBs only
    valid[1, :, :3] = True  # three gNBs in every instance: solvable
    valid[2, 0, :3] = True  # three measurements at one time, no prior: a snapshot
    valid[3, 0, :3] = True
    valid[3, 1, :2] = True  # five measurements for six unknowns
    f = solve_window(
        a, np.where(valid, m, np.nan), np.where(valid, 1.0, np.nan), valid, t, kind="toa"
    )
    np.testing.assert_array_equal(f.status == STATUS_TOO_FEW, [True, False, False, True])
    assert np.abs(f.position_m[1] - p[1]).max() < 1e-3
    # Row 2: only instance t[0] is present, so the fix is the position at t[0] (v = 0 assumed).
    np.testing.assert_allclose(f.position_m[2], p[2] + v[2] * t[2, 0], atol=1e-3)
    assert f.velocity_mps is not None and np.isnan(f.velocity_mps[[0, 2, 3]]).all()


@pytest.mark.parametrize("kind", KINDS)
def test_covariance_is_position_block_of_window_bound(kind: str) -> None:
    rng = np.random.default_rng(34)
    a = layout(rng)
    p, v, t = flight(rng, 50, 4)
    ref = rng.integers(0, 8, 50)
    var = rng.uniform(0.25, 4.0, (50, 4, 8))
    m = measure(a, p, v, t, kind, ref, rng.standard_normal(var.shape) * np.sqrt(var))
    valid = np.ones(m.shape, bool)
    for prior in (None, (30.0, 3.0)):
        f = solve_window(a, m, var, valid, t, kind=kind, ref=ref, velocity_prior_sigma_mps=prior)
        ok = f.solved
        assert ok.mean() > 0.95 and f.velocity_mps is not None
        c = crlb_window(
            a,
            f.position_m[ok],
            f.velocity_mps[ok],
            t[ok],
            var[ok],
            valid[ok],
            kind=kind,
            ref=ref[ok],
            velocity_prior_sigma_mps=prior,
        )
        np.testing.assert_allclose(f.covariance_m2[ok], c[:, :3, :3], rtol=1e-7, atol=1e-10)


def test_velocity_prior_pulls_towards_zero_and_vanishes_when_wide() -> None:
    rng = np.random.default_rng(35)
    a = layout(rng)
    p, v, t = flight(rng, 100, 4)
    m = measure(a, p, v, t, "toa", np.zeros(100, np.int64))
    var = np.ones(m.shape)
    valid = np.ones(m.shape, bool)
    f0 = solve_window(a, m, var, valid, t, kind="toa", tol_m=1e-9, max_iter=50)
    fw = solve_window(
        a,
        m,
        var,
        valid,
        t,
        kind="toa",
        velocity_prior_sigma_mps=(1e5, 1e5),
        tol_m=1e-9,
        max_iter=50,
    )
    fn = solve_window(
        a,
        m,
        var,
        valid,
        t,
        kind="toa",
        velocity_prior_sigma_mps=(1e-4, 1e-4),
        tol_m=1e-9,
        max_iter=50,
    )
    assert (
        f0.velocity_mps is not None and fw.velocity_mps is not None and fn.velocity_mps is not None
    )
    np.testing.assert_allclose(fw.velocity_mps, f0.velocity_mps, atol=1e-3)
    assert np.abs(fn.velocity_mps).max() < 1e-2
    # A static fit to a moving UAV: the position lands near the window's mean position.
    mean_pos = p + v * t.mean(axis=1, keepdims=True)
    assert np.median(np.linalg.norm(fn.position_m - mean_pos, axis=1)) < np.median(
        np.linalg.norm(fn.position_m - p, axis=1)
    )


def scipy_window_fit(a: F, m: F, var: F, t: F, kind: str, ref: int, z_min: float, x0: F) -> F:
    """Independent reference: 6-parameter least_squares, block-whitened per instance."""
    k = t.shape[0]
    if kind == "rstd":
        nb = [n for n in range(a.shape[0]) if n != ref]
        chol = [np.linalg.cholesky(np.diag(var[kk, nb]) + var[kk, ref]) for kk in range(k)]

    def res(x: F) -> F:
        out = []
        for kk in range(k):
            d = np.linalg.norm(x[:3] + x[3:] * t[kk] - a, axis=1)
            if kind == "toa":
                out.append((m[kk] - d) / np.sqrt(var[kk]))
            else:
                e = m[kk, nb] - (d[nb] - d[ref])
                out.append(scipy.linalg.solve_triangular(chol[kk], e, lower=True))
        return np.concatenate(out)

    # MINPACK LM (unbounded; checked to end above the bound): scipy's bounded "trf" stops
    # early along the weakly determined velocity, and 2-point differences limit the precision.
    sol = scipy.optimize.least_squares(
        res, x0, method="lm", jac="3-point", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000
    )
    assert sol.x[2] > z_min
    return np.asarray(sol.x)


@pytest.mark.parametrize("kind", KINDS)
def test_agrees_with_scipy_least_squares_on_noisy_windows(kind: str) -> None:
    rng = np.random.default_rng(36)
    a = layout(rng)
    b, k = 30, 4
    p, v, t = flight(rng, b, k)
    var = rng.uniform(0.25, 4.0, (b, k, 8))
    m = measure(
        a, p, v, t, kind, np.zeros(b, np.int64), rng.standard_normal(var.shape) * np.sqrt(var)
    )
    f = solve_window(
        a,
        m,
        var,
        np.ones(m.shape, bool),
        t,
        kind=kind,
        ref=np.zeros(b, np.int64),
        tol_m=1e-8,
        max_iter=60,
    )
    z_min = a[:, 2].max()
    assert f.velocity_mps is not None
    for i in range(b):
        assert f.status[i] == STATUS_CONVERGED
        x0 = np.concatenate([p[i] + rng.normal(0, 1, 3), np.zeros(3)])
        x0[2] = max(x0[2], z_min + 1.0)
        xs = scipy_window_fit(a, m[i], var[i], t[i], kind, 0, z_min, x0)
        assert np.linalg.norm(f.position_m[i] - xs[:3]) < 1e-3
        assert np.linalg.norm(f.velocity_mps[i] - xs[3:]) < 1e-3


def test_static_window_information_is_k_times_snapshot_in_the_solver() -> None:
    """A static UAV with white instances: the solver's position covariance with the velocity
    known (prior sigma -> 0) equals the snapshot covariance divided by K."""
    rng = np.random.default_rng(37)
    a = layout(rng)
    b, k = 20, 5
    p, _, t = flight(rng, b, k)
    v = np.zeros_like(p)
    var1 = rng.uniform(0.25, 4.0, (b, 8))
    var = np.repeat(var1[:, None], k, axis=1)
    m = measure(a, p, v, t, "toa", np.zeros(b, np.int64))
    f = solve_window(
        a, m, var, np.ones(m.shape, bool), t, kind="toa", velocity_prior_sigma_mps=(1e-4, 1e-4)
    )
    js = fisher_snapshot(a, f.position_m, var1, np.ones((b, 8), bool), kind="toa")
    np.testing.assert_allclose(f.covariance_m2, inv_info(k * js), rtol=1e-6)


def test_parameter_validation() -> None:
    a = np.zeros((4, 3))
    m = np.ones((1, 2, 4))
    v = np.ones((1, 2, 4), bool)
    t = np.zeros((1, 2))
    with pytest.raises(ConfigError, match="t_s must have shape"):
        solve_window(a, m, m, v, np.zeros((1, 3)), kind="toa")
    with pytest.raises(ConfigError, match=r"meas_m and valid must have shape \[B, K, 4\]"):
        solve_window(a, m[0], m[0], v[0], t, kind="toa")
    with pytest.raises(ConfigError, match="velocity_prior_sigma_mps vertical"):
        solve_window(a, m, m, v, t, kind="toa", velocity_prior_sigma_mps=(1.0, -1.0))
    with pytest.raises(ConfigError, match="max_iter must be an integer >= 1"):
        solve_window(a, m, m, v, t, kind="toa", max_iter=0)


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("states", [3, 6])
def test_small_batches_evaluate_bit_for_bit_as_large_ones(
    bias: bool, states: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """lsq.evaluate stacks the coordinates for small batches (2..SMALL_BATCH windows): the cost,
    step matrix and gradient must be those of the unstacked code exactly, with unused entries,
    windows with an unobservable velocity and a velocity prior."""
    from tdoa_cli.estimation import lsq

    rng = np.random.default_rng(17)
    n, k = 8, 5
    anchors = np.column_stack([rng.uniform(-300, 300, (n, 2)), rng.uniform(5, 30, n)])
    for b in (2, 3, 9, lsq.SMALL_BATCH):
        y = rng.uniform(50, 500, (b, k, n))
        w = np.where(rng.random((b, k, n)) < 0.8, rng.uniform(0.1, 2.0, (b, k, n)), 0.0)
        t = -0.02 * np.arange(k)[::-1] * np.ones((b, 1))
        prob = lsq.make_problem(anchors, y, w, t, bias=bias, prior=np.diag([1e-3, 1e-3, 0.1]))
        prob = prob._replace(vfix=rng.random(b) < 0.3)
        x = np.column_stack(
            [rng.uniform(-200, 200, (b, 2)), rng.uniform(20, 150, b), rng.normal(0, 10, (b, 3))]
        )[:, :states]
        for newton in (True, False):
            got = lsq.evaluate(x, prob, newton=newton)
            with monkeypatch.context() as m:
                m.setattr(lsq, "SMALL_BATCH", 0)  # the unstacked code for every size
                want = lsq.evaluate(x, prob, newton=newton)
            for g, wv in zip(got, want, strict=True):
                assert g.shape == wv.shape
                assert np.array_equal(g, wv), (b, newton)


def test_positive_pivots_is_the_smallest_eigenvalue_test() -> None:
    """lsq._prefer_pd tests large batches by the pivots of a symmetric elimination instead of
    the smallest eigenvalue: both must give the same answer on every matrix that is not within
    rounding of singular (positive definite, indefinite, and the window estimator's 6x6 shape
    with a zero velocity block made definite by the ridge of an unobservable velocity), and
    _prefer_pd must pick the same matrices on either side of the batch-size threshold."""
    from tdoa_cli.estimation import lsq

    rng = np.random.default_rng(1704)
    for s in (2, 3, 5, 6):
        b = 400
        a = rng.normal(size=(b, s, s + 2)) * rng.uniform(0.01, 100.0, (b, 1, 1))
        m = a @ a.transpose(0, 2, 1)
        m[::3] -= rng.uniform(0.0, 3.0, (len(m[::3]), 1, 1)) * np.eye(s) * np.abs(m[::3]).max()
        if s == 6:
            m[1::5, 3:, :] = 0.0
            m[1::5, :, 3:] = 0.0
            m[1::5, 3:, 3:] = np.eye(3)
        lam = np.linalg.eigvalsh(m)
        clear = np.abs(lam[:, 0]) > 1e-9 * np.abs(lam).max(axis=1)
        want = lam[:, 0] > 0
        got = lsq._positive_pivots(m)
        assert clear.sum() > 0.9 * b
        assert 0 < want[clear].sum() < clear.sum()
        assert np.array_equal(got[clear], want[clear]), s
    h = m[:64]
    alt = np.zeros_like(h)
    vfix = np.zeros(len(h), dtype=bool)
    big = lsq._prefer_pd(h, alt, vfix)
    small = np.concatenate(
        [lsq._prefer_pd(h[i : i + 8], alt[:8], vfix[:8]) for i in range(0, 64, 8)]
    )
    assert len(h) >= lsq.PIVOT_TEST_MIN_BATCH > 8
    assert np.array_equal(big, small)


def test_einsum_sums_are_the_product_sums_bit_for_bit() -> None:
    """lsq's _dot0, _dot1 and _dot01 replace ``(a * b).sum(axis)`` in the solvers' hot loop:
    they must give the same bits for every batch size, one window (where numpy's own sum
    runs over a contiguous axis in another order) included."""
    from tdoa_cli.estimation import lsq

    rng = np.random.default_rng(1718)
    for k in (1, 2, 7, 15):
        for n in (1, 3, 8, 16):
            for b in (1, 2, 3, 64, 65, 500):
                a = rng.normal(size=(k, n, b)) * rng.uniform(0.1, 1e3)
                c = rng.normal(size=(k, n, b))
                assert np.array_equal(lsq._dot1(a, c), (a * c).sum(axis=1)), (k, n, b)
                assert np.array_equal(lsq._dot01(a, c), (a * c).sum(axis=(0, 1))), (k, n, b)
                m2, c2 = a.reshape(k * n, b), c.reshape(k * n, b)
                assert np.array_equal(lsq._dot0(m2, c2), (m2 * c2).sum(axis=0)), (k, n, b)
                # window-major views (a [B, K] array transposed, as a solver's ``t`` can be)
                mt, ct = np.ascontiguousarray(m2.T).T, np.ascontiguousarray(c2.T).T
                assert np.array_equal(lsq._dot0(mt, c2), (mt * c2).sum(axis=0)), (k, n, b)
                assert np.array_equal(lsq._dot0(mt, ct), (mt * ct).sum(axis=0)), (k, n, b)
                at = np.ascontiguousarray(a.transpose(2, 0, 1)).transpose(1, 2, 0)
                assert np.array_equal(lsq._dot1(at, c), (at * c).sum(axis=1)), (k, n, b)
                assert np.array_equal(lsq._dot01(at, c), (at * c).sum(axis=(0, 1))), (k, n, b)


def test_the_einsum_probe_tells_a_fused_multiply_add_from_rounded_products() -> None:
    """``lsq.einsum_is_unfused`` is True for this NumPy's einsum when its sums are the plain
    ones, and False for an einsum that adds exact products (a fused multiply-add, emulated in
    extended precision), so such a build falls back to the plain sums."""
    from tdoa_cli.estimation import lsq

    a = np.random.default_rng(5).normal(size=(3, 8, 64))
    c = np.random.default_rng(6).normal(size=(3, 8, 64))
    same = np.array_equal(np.einsum("knb,knb->kb", a, c), (a * c).sum(axis=1))
    assert lsq.einsum_is_unfused() == lsq.EINSUM_UNFUSED
    if not same:  # this build fuses: the probe must have seen it
        assert not lsq.EINSUM_UNFUSED
    if np.finfo(np.longdouble).nmant < 63:
        pytest.skip("no extended precision to emulate a fused multiply-add on this platform")

    def fused(spec: str, *ops: np.ndarray) -> np.ndarray:
        return np.einsum(spec, *(np.asarray(o, dtype=np.longdouble) for o in ops)).astype(
            np.float64
        )

    assert not lsq.einsum_is_unfused(fused)
