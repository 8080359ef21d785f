"""Tests of the Monte Carlo study (tdoa_cli.analysis.study) and the `tdoa evaluate` command."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from tdoa_cli.analysis import study as ev
from tdoa_cli.analysis.metrics import normalised_error
from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.pipeline import BASELINE, PipelineConfig, prepare, run_chain
from tdoa_cli.sim.simulator import Simulation

SC30 = ev.paper_scenarios()[1]


def small_config(**kw):
    base = dict(
        scenarios=(SC30,),
        ks=(2, 4),
        methods=(ev.parse_method("ages"), ev.parse_method("es")),
        runs=12,
        deployments=2,
        n_boot=200,
        seed=3,
    )
    base.update(kw)
    return ev.StudyConfig(**base)


@pytest.fixture(scope="module")
def small_result():
    return ev.run_study(small_config())


def table(result):
    return [
        (r["scenario"], r["k"], r["method"], r["norm_err"], r["ci_low"], r["ci_high"])
        for r in result.rows
    ]


# ------------------------------------------------------------------------------------------
# determinism, baseline, pairing


def test_same_seed_same_table_other_seed_different(small_result):
    again = ev.run_study(small_config())
    assert table(again) == table(small_result)
    other = ev.run_study(small_config(seed=4))
    a = [r["mean_err_3d_m"] for r in small_result.rows]
    b = [r["mean_err_3d_m"] for r in other.rows]
    assert a != b


def test_baseline_normalised_error_is_exactly_one(small_result):
    base = [r for r in small_result.rows if r["method"] == "latest"]
    assert len(base) == 2
    for r in base:
        assert r["role"] == "baseline"
        assert r["norm_err"] == 1.0
        assert r["ci_low"] == 1.0 and r["ci_high"] == 1.0
        assert r["n_runs"] == 12


def test_rows_layout(small_result):
    rows = small_result.rows
    assert all(set(r) == set(ev.ROW_COLUMNS) for r in rows)
    # per K: baseline, 2 methods, 3 bounds
    assert len(rows) == 2 * (1 + 2 + 3)
    assert [r["method"] for r in rows[:6]] == ["latest", "ages", "es", *ev.BOUND_IDS]
    for r in rows:
        if r["role"] != "bound":
            assert r["base_mean_err_3d_m"] == pytest.approx(
                np.mean(small_result.errors[(SC30.name, "latest", r["k"])])
            )


def test_paired_runs_match_the_pipeline_on_the_same_windows(small_result):
    """Every method at K=k sees the last k instances of the same simulated windows, in run order."""
    cfg = small_result.config
    pc = PipelineConfig()
    m = cfg.windows_per_deployment
    for d in range(cfg.effective_deployments):
        sim = Simulation(ev.sim_config(cfg, SC30, d))
        full = next(iter(sim.batches(sim.n_windows)))
        full = full.take(np.arange(0, len(full), cfg.effective_stride))
        assert len(full) == m
        for k in cfg.ks:
            bk = ev.last_instances(full, k)
            for meth in cfg.methods:
                res = run_chain(bk, sim.deployment, meth.chain, pc)
                got = small_result.errors[(SC30.name, meth.id, k)][d * m : (d + 1) * m]
                np.testing.assert_allclose(got, res.errors["err_3d_m"], rtol=0, atol=1e-9)
            base = run_chain(bk, sim.deployment, BASELINE, pc)
            got = small_result.errors[(SC30.name, "latest", k)][d * m : (d + 1) * m]
            np.testing.assert_allclose(got, base.errors["err_3d_m"], rtol=0, atol=1e-9)


def test_window_length_groups_depend_on_each_k_alone():
    """Short window lengths share a call on windows cut to SHORT_CUT_K instances, the others a
    call on every simulated instance; the call of a k does not depend on the other ks."""
    cut = ev.SHORT_CUT_K
    assert ev.window_length_groups(tuple(range(2, 16)), 15) == [
        (cut, list(range(2, cut + 1))),
        (15, list(range(cut + 1, 16))),
    ]
    assert ev.window_length_groups((2, 3), 15) == [(cut, [2, 3])]
    assert ev.window_length_groups((9, 20), 20) == [(20, [9, 20])]
    for ks in ((2, 3, 12), (3, 5), (3, 14, 15)):
        groups = ev.window_length_groups(ks, 15)
        assert sorted(k for _, g in groups for k in g) == list(ks)
        assert all(max(g) <= c and (c == cut) == (max(g) <= cut) for c, g in groups)


def test_runs_of_both_window_length_groups_match_the_pipeline():
    """K = 3 (the short call, cut windows) and K = 11 (the full call) give the fixes of the
    pipeline on the windows cut to k, for a snapshot chain, the window estimator and the bounds'
    windows (sub-nanometre: only the summation order may differ)."""
    cfg = small_config(
        ks=(3, 11),
        methods=(ev.parse_method("savgol"), ev.parse_method("window-ls")),
        runs=6,
        deployments=1,
        n_boot=0,
    )
    assert [c for c, _ in ev.window_length_groups(cfg.ks, cfg.sim_k)] == [ev.SHORT_CUT_K, 15]
    res = ev.run_study(cfg)
    pc = PipelineConfig()
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    full = next(iter(sim.batches(sim.n_windows)))
    full = full.take(np.arange(0, len(full), cfg.effective_stride))
    for k in cfg.ks:
        bk = ev.last_instances(full, k)
        for meth in (*cfg.methods, ev.Method(BASELINE)):
            want = run_chain(bk, sim.deployment, meth.chain, pc).errors["err_3d_m"]
            got = res.errors[(SC30.name, meth.id, k)]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=f"{meth.id} k={k}")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_masking_leading_instances_equals_cutting_them(kind):
    """The study runs every K in one batch by marking the earlier instances missing; every
    registered filter and the window estimator must then give the fixes of the cut windows."""
    import warnings

    from tdoa_cli.estimation import filters
    from tdoa_cli.estimation.pipeline import make_chain

    cfg = small_config(kind=kind, runs=30, deployments=1, ks=(2, 3, 6, 9))
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    full = next(iter(sim.batches(sim.n_windows)))
    dep = sim.deployment
    pc = PipelineConfig()
    chains = [make_chain([(name, {})]) for name in filters.FILTERS]
    chains.append(make_chain([], estimator="window"))
    for k in cfg.ks:
        masked = ev.mask_leading_instances(full, k)
        assert masked.valid[:, : 9 - k].sum() == 0
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
            prep = prepare(masked, dep, pc)
        for ch in chains:
            a = run_chain(ev.last_instances(full, k), dep, ch, pc).errors["err_3d_m"]
            b = run_chain(masked, dep, ch, pc, prep).errors["err_3d_m"]
            np.testing.assert_allclose(b, a, rtol=1e-8, atol=1e-6, err_msg=f"{ch.chain_id} k={k}")


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_snapshot_chains_in_one_solver_call_give_each_chains_fixes(kind):
    """run_snapshot_chains_of (the study's path: the chains' windows stacked into one solver call)
    gives every chain the statuses of its own run_chain and the same positions up to the
    summation order (sub-nanometre); covariances are NaN when not asked for; a window chain
    is refused."""
    from tdoa_cli.estimation.pipeline import make_chain, run_snapshot_chains_of

    def run_snapshot_chains(batch, dep, chains, pc, prep, **kw):
        return run_snapshot_chains_of([(batch, prep)], dep, chains, pc, **kw)[0]

    cfg = small_config(kind=kind, runs=30, deployments=1, ks=(3,))
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    batch = next(iter(sim.batches(sim.n_windows)))
    dep = sim.deployment
    pc = PipelineConfig()
    chains = [BASELINE, *(make_chain([(name, {})]) for name in ("es", "median", "ages", "kalman"))]
    prep = prepare(batch, dep, pc)
    got = run_snapshot_chains(batch, dep, chains, pc, prep)
    bare = run_snapshot_chains(batch, dep, chains, pc, prep, covariance=False)
    assert len(got) == len(chains)
    for ch, res, res_bare in zip(chains, got, bare, strict=True):
        want = run_chain(batch, dep, ch, pc, prep)
        assert np.array_equal(res.fixes.status, want.fixes.status), ch.chain_id
        np.testing.assert_allclose(
            res.fixes.position_m, want.fixes.position_m, rtol=0, atol=1e-9, err_msg=ch.chain_id
        )
        np.testing.assert_allclose(
            res.fixes.covariance_m2, want.fixes.covariance_m2, rtol=1e-6, atol=1e-12
        )
        assert np.array_equal(res.denoised_m, want.denoised_m, equal_nan=True)
        assert np.array_equal(res_bare.fixes.status, res.fixes.status)
        assert np.isnan(res_bare.fixes.covariance_m2).all()
    with pytest.raises(ConfigError, match="not a snapshot chain"):
        run_snapshot_chains(batch, dep, [make_chain([], estimator="window")], pc, prep)
    # several batches of other lengths and sizes (the study's window-length groups), one call
    parts = [ev.last_instances(batch.take(np.arange(7)), 2), batch]
    multi = run_snapshot_chains_of([(p, None) for p in parts], dep, chains, pc, covariance=False)
    assert [len(r) for r in multi] == [len(chains)] * 2
    for part, results in zip(parts, multi, strict=True):
        for ch, res in zip(chains, results, strict=True):
            want = run_chain(part, dep, ch, pc)
            assert len(res.fixes.status) == len(part)
            assert np.array_equal(res.fixes.status, want.fixes.status), ch.chain_id
            np.testing.assert_allclose(
                res.fixes.position_m, want.fixes.position_m, rtol=0, atol=1e-9
            )
    with pytest.raises(ConfigError, match="share kind"):
        run_snapshot_chains_of(
            [(batch, None), (replace(batch, kind="pair"), None)], dep, chains, pc
        )


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_window_chains_in_one_call_give_each_chains_fixes(kind):
    """run_window_chains (the study's path for its window methods: the windows once per
    velocity prior in one fit) gives every chain the statuses, iterations and, up to the
    summation order, the positions and covariances of its own run_chain; a robust chain runs
    on its own; a snapshot chain is refused."""
    from tdoa_cli.estimation.pipeline import make_chain, run_window_chains

    cfg = small_config(kind=kind, runs=40, deployments=1, ks=(5,))
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    batch = ev.mask_leading_instances(next(iter(sim.batches(sim.n_windows))), 4)
    dep = sim.deployment
    pc = PipelineConfig()
    win = make_chain([], estimator="window")
    chains = [
        (win, pc),
        (win, replace(pc, velocity_prior_sigma_mps=(30.0, 3.0))),
        (win, replace(pc, velocity_prior_sigma_mps=(5.0, 0.5))),
        (win, replace(pc, robust="huber")),
    ]
    prep = prepare(batch, dep, pc)
    for covariance in (True, False):
        got = run_window_chains(batch, dep, chains, prep, covariance=covariance)
        assert len(got) == len(chains)
        for (ch, c), res in zip(chains, got, strict=True):
            want = run_chain(batch, dep, ch, c, prep, covariance=covariance)
            assert np.array_equal(res.fixes.status, want.fixes.status)
            assert np.array_equal(res.fixes.iterations, want.fixes.iterations)
            np.testing.assert_allclose(
                res.fixes.position_m, want.fixes.position_m, rtol=0, atol=1e-9
            )
            np.testing.assert_allclose(
                res.fixes.velocity_mps, want.fixes.velocity_mps, rtol=1e-9, atol=1e-9
            )
            np.testing.assert_allclose(
                res.fixes.covariance_m2, want.fixes.covariance_m2, rtol=1e-8, atol=1e-12
            )
            np.testing.assert_allclose(
                res.errors["err_3d_m"], want.errors["err_3d_m"], rtol=0, atol=1e-9
            )
    # the priors make a difference (the test is not comparing a chain with itself)
    assert not np.allclose(got[0].fixes.position_m, got[2].fixes.position_m, equal_nan=True)
    with pytest.raises(ConfigError, match="not a window chain"):
        run_window_chains(batch, dep, [(BASELINE, pc)], prep)


def test_concat_batches():
    cfg = small_config()
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    full = next(iter(sim.batches(sim.n_windows)))
    both = ev.concat_batches([full.take(np.arange(3)), full.take(np.arange(3, len(full)))])
    np.testing.assert_array_equal(both.value_s, full.value_s)
    np.testing.assert_array_equal(both.truth_pos_m, full.truth_pos_m)
    np.testing.assert_array_equal(both.window_id, full.window_id)
    assert both.kind == full.kind
    with pytest.raises(ConfigError):
        ev.concat_batches([full, ev.last_instances(full, 2)])


def test_baseline_does_not_depend_on_k(small_result):
    # the latest instance is common to every K: the unfiltered fix is the same run by run
    e2 = small_result.errors[(SC30.name, "latest", 2)]
    e4 = small_result.errors[(SC30.name, "latest", 4)]
    np.testing.assert_array_equal(e2, e4)
    # so is the snapshot bound
    np.testing.assert_array_equal(
        small_result.errors[(SC30.name, "crb-snapshot", 2)],
        small_result.errors[(SC30.name, "crb-snapshot", 4)],
    )


def test_last_instances_slices_every_instance_array():
    cfg = small_config(kind="rstd")
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    full = next(iter(sim.batches(sim.n_windows)))
    cut = ev.last_instances(full, 3)
    assert cut.shape == (len(full), 3, 8)
    np.testing.assert_array_equal(cut.value_s, full.value_s[:, -3:])
    np.testing.assert_array_equal(cut.t_ns, full.t_ns[:, -3:])
    np.testing.assert_array_equal(cut.truth_pos_m, full.truth_pos_m[:, -3:])
    np.testing.assert_array_equal(cut.valid, full.valid[:, -3:])
    np.testing.assert_array_equal(cut.ref, full.ref)
    np.testing.assert_array_equal(cut.window_id, full.window_id)
    assert full.shape[1] == ev.SIM_K  # whatever ks lists (here 2, 4)
    with pytest.raises(ConfigError, match=f"k must be in 1..{ev.SIM_K}"):
        ev.last_instances(full, ev.SIM_K + 1)


def test_deployments_share_seeds_across_scenarios():
    cfg = ev.StudyConfig(runs=10, deployments=2)
    sc20, sc30 = ev.paper_scenarios()[:2]
    a = Simulation(ev.sim_config(cfg, sc20, 1)).deployment.positions_m
    b = Simulation(ev.sim_config(cfg, sc30, 1)).deployment.positions_m
    c = Simulation(ev.sim_config(cfg, sc30, 0)).deployment.positions_m
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(b, c)
    assert ev.deployment_seed(0, 1) != ev.deployment_seed(1, 1)
    assert 0 <= ev.deployment_seed(2**63 - 1, 7) < 2**63


# ------------------------------------------------------------------------------------------
# bounds


def test_window_bound_at_k2_equals_snapshot_bound(small_result):
    """Two instances, no prior: the earlier one only determines the velocity, so the information
    about the latest position is the latest instance's alone (Schur complement J11 - J12 J22^-1
    J21 = Q_K)."""
    snap = small_result.errors[(SC30.name, "crb-snapshot", 2)]
    win = small_result.errors[(SC30.name, "crb-window", 2)]
    assert np.isfinite(snap).sum() >= 6
    np.testing.assert_allclose(win, snap, rtol=1e-6)
    # more instances and a prior can only add information (NaN: a window left out as not local)
    win4 = small_result.errors[(SC30.name, "crb-window", 4)]
    pri4 = small_result.errors[(SC30.name, "crb-window-prior", 4)]
    both = np.isfinite(win4) & np.isfinite(snap) & np.isfinite(pri4)
    assert both.sum() >= 6
    assert np.all(win4[both] <= snap[both] * (1 + 1e-9))
    assert np.all(pri4[both] <= win4[both] * (1 + 1e-9))
    # every bound row uses the same windows (where the snapshot bound is local), for every K
    np.testing.assert_array_equal(np.isfinite(win4), np.isfinite(snap))
    np.testing.assert_array_equal(np.isfinite(pri4), np.isfinite(snap))


def test_bound_rows_compare_rms_with_rms(small_result):
    """Whatever the study's statistic (mean here), a bound row is RMS PEB / RMSE of the baseline
    over the windows where the bound is local; a mean of PEBs over a mean error is not a bound."""
    assert small_result.config.statistic == "mean"
    for r in small_result.rows:
        if r["role"] == "bound":
            peb = small_result.errors[(SC30.name, r["method"], r["k"])]
            base = small_result.errors[(SC30.name, "latest", r["k"])]
            ok = np.isfinite(peb) & np.isfinite(base)
            assert r["statistic"] == "rmse"
            assert r["n_runs"] == int(ok.sum())
            want = math.sqrt(np.sum(peb[ok] ** 2) / np.sum(base[ok] ** 2))
            assert r["norm_err"] == pytest.approx(want)
            assert r["norm_rmse"] == pytest.approx(want)
        elif r["role"] == "method":
            e = small_result.errors[(SC30.name, r["method"], r["k"])]
            base = small_result.errors[(SC30.name, "latest", r["k"])]
            # over the windows the bound rows use (local: the snapshot bound is finite there)
            local = np.isfinite(small_result.errors[(SC30.name, "crb-snapshot", r["k"])])
            ok = np.isfinite(e) & np.isfinite(base) & local
            want = math.sqrt(np.sum(e[ok] ** 2) / np.sum(base[ok] ** 2))
            assert r["norm_rmse"] == pytest.approx(want)
            assert r["statistic"] == "mean"


def test_runs_of_a_k_do_not_depend_on_the_other_ks():
    """The same seed gives the same runs for K = 3 whether 2-5 or 3,5 are listed."""
    a = ev.run_study(small_config(ks=(3, 5), n_boot=0))
    b = ev.run_study(small_config(ks=(2, 3, 4, 5), n_boot=0))
    for mid in ("latest", "ages", "crb-window"):
        np.testing.assert_array_equal(a.errors[(SC30.name, mid, 3)], b.errors[(SC30.name, mid, 3)])


# ------------------------------------------------------------------------------------------
# the interval


@pytest.mark.parametrize("statistic", ["mean", "rmse", "mean-of-ratios"])
def test_interval_equals_metrics_normalised_error(statistic):
    rng = np.random.default_rng(5)
    n = 300
    base = rng.gamma(2.0, 1.0, n)
    chain = base * rng.uniform(0.4, 1.1, n)
    cfg = ev.StudyConfig(
        runs=n, deployments=1, n_boot=500, seed=9, statistic=statistic, ci_unit="window"
    )
    w = ev._bootstrap_weights(cfg)
    got = ev._ratio_ci(chain, base, w, cfg)
    ref = normalised_error(chain, base, statistic=statistic, n_boot=500, seed=9)
    assert got[0] == pytest.approx(ref.ratio, rel=1e-12)
    assert got[1] == pytest.approx(ref.ci_low, rel=1e-12)
    assert got[2] == pytest.approx(ref.ci_high, rel=1e-12)
    assert got[3] == n


def test_interval_drops_unsolved_runs_like_metrics():
    rng = np.random.default_rng(6)
    base = rng.gamma(2.0, 1.0, 100)
    chain = base * 0.7
    chain[[3, 50]] = np.nan
    base[7] = np.inf
    cfg = ev.StudyConfig(runs=100, deployments=4, n_boot=300)
    ratio, lo, hi, n = ev._ratio_ci(chain, base, ev._bootstrap_weights(cfg), cfg)
    ref = normalised_error(chain, base, n_boot=0)
    assert n == ref.n == 97
    assert ratio == pytest.approx(ref.ratio, rel=1e-12)
    assert lo == pytest.approx(0.7) and hi == pytest.approx(0.7)


def test_cluster_bootstrap_with_one_run_per_deployment_is_the_window_bootstrap():
    cfg_w = ev.StudyConfig(runs=50, deployments=50, n_boot=100, ci_unit="window")
    cfg_d = replace(cfg_w, ci_unit="deployment")
    np.testing.assert_array_equal(
        ev._bootstrap_weights(cfg_w).dense(), ev._bootstrap_weights(cfg_d).dense()
    )
    cfg = replace(cfg_w, deployments=5, ci_unit="deployment")
    reps = ev._bootstrap_weights(cfg)
    assert reps.unit_weights.shape == (100, 5) and reps.size == 10
    w = reps.dense()
    assert w.shape == (100, 50)
    # whole deployments are drawn: the weights are constant within each block of 10 runs
    assert np.all(w.reshape(100, 5, 10).std(axis=2) == 0)
    assert np.all(w.sum(axis=1) == 50)


def _dense_weights_reference(cfg):
    """The replicate weights ``[n_boot, runs]`` built run by run from the drawn units (the
    former dense implementation): replicate b counts run i once per draw of its unit."""
    from tdoa_cli.analysis.metrics import bootstrap_index_blocks

    rng = np.random.default_rng(cfg.seed)
    if cfg.effective_ci_unit == "window":
        units, size = cfg.runs, 1
    else:
        units, size = cfg.effective_deployments, cfg.windows_per_deployment
    w = np.zeros((cfg.n_boot, cfg.runs))
    b = 0
    for idx in bootstrap_index_blocks(rng, units, cfg.n_boot):
        for row in idx:
            for u in row:
                w[b, u * size : (u + 1) * size] += 1.0
            b += 1
    return w


def _ratio_ci_dense_reference(chain, base, w, cfg):
    """The former interval: replicate totals as the dense product ``w @ x``."""
    ok = np.isfinite(chain) & np.isfinite(base)
    if not ok.any():
        return math.nan, math.nan, math.nan, 0
    if cfg.statistic == "mean-of-ratios":
        ok = ok & (base > 0)
        num = np.where(ok, chain / np.where(ok, base, 1.0), 0.0)
        den = ok.astype(float)
    else:
        p = 2 if cfg.statistic == "rmse" else 1
        num = np.where(ok, chain, 0.0) ** p
        den = np.where(ok, base, 0.0) ** p
    point = num.sum() / den.sum()
    rn, rd = w @ num, w @ den
    keep = rd > 0
    reps = rn[keep] / rd[keep]
    if cfg.statistic == "rmse":
        point, reps = math.sqrt(point), np.sqrt(reps)
    a = 1.0 - cfg.ci
    lo, hi = np.percentile(reps, [100 * a / 2, 100 * (1 - a / 2)])
    return point, lo, hi, int(ok.sum())


@pytest.mark.parametrize("statistic", ["mean", "rmse", "mean-of-ratios"])
@pytest.mark.parametrize(("runs", "deployments"), [(60, 6), (40, 40), (36, 1)])
def test_per_deployment_totals_equal_the_dense_product(statistic, runs, deployments):
    """The cluster bootstrap computes replicate totals from per-deployment sums; the intervals
    must equal those of the dense [n_boot, runs] weights (up to the summation order)."""
    rng = np.random.default_rng(runs + deployments)
    cfg = ev.StudyConfig(
        runs=runs, deployments=deployments, n_boot=300, seed=2, statistic=statistic
    )
    assert cfg.effective_ci_unit == "deployment"
    reps = ev._bootstrap_weights(cfg)
    dense = _dense_weights_reference(cfg)
    np.testing.assert_array_equal(reps.dense(), dense)
    for trial in range(5):
        base = rng.gamma(2.0, 3.0, runs)
        chain = base * rng.uniform(0.3, 1.2, runs)
        if trial >= 2:  # unsolved runs, an unsolved baseline, a zero error
            chain[rng.choice(runs, 3, replace=False)] = np.nan
            base[rng.choice(runs, 2, replace=False)] = np.inf
            base[rng.integers(runs)] = 0.0
        got = ev._ratio_ci(chain, base, reps, cfg)
        ref = _ratio_ci_dense_reference(chain, base, dense, cfg)
        assert got[3] == ref[3]
        np.testing.assert_allclose(got[:3], ref[:3], rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    ("statistic", "unit"),
    [(s, u) for s in ("mean", "rmse", "mean-of-ratios") for u in ("deployment", "window")]
    + [("median", "window")],  # the cluster bootstrap supports the ratio statistics only
)
def test_all_rows_at_once_equal_row_by_row_bit_for_bit(statistic, unit):
    """_aggregate computes every row's statistics at once (_ratio_ci_many, _finite_stats_many);
    each row must be exactly what the row-by-row functions give, with unsolved runs, rows with
    no finite value, a zero baseline, rows without any paired run, and no bootstrap."""
    rng = np.random.default_rng(1717)
    runs = 40
    cfg = ev.StudyConfig(
        runs=runs, deployments=4, n_boot=250, seed=5, statistic=statistic, ci_unit=unit
    )
    base = rng.gamma(2.0, 3.0, (9, runs))
    chain = base * rng.uniform(0.3, 1.2, (9, runs))
    chain[2, rng.choice(runs, 5, replace=False)] = np.nan
    chain[3] = np.nan
    base[4, rng.choice(runs, 3, replace=False)] = np.inf
    base[5, 7] = 0.0
    chain[6, :] = np.nan
    base[6, :] = 1.0
    base[7, :] = np.nan
    for weights in (ev._bootstrap_weights(cfg), None):
        got = ev._ratio_ci_many(chain, base, weights, cfg)
        for i in range(chain.shape[0]):
            want = ev._ratio_ci(chain[i], base[i], weights, cfg)
            row = tuple(float(g[i]) for g in got[:3]) + (int(got[3][i]),)
            assert np.array_equal(row, want, equal_nan=True), (i, row, want)
    stats = ev._finite_stats_many(chain)
    for i in range(chain.shape[0]):
        want = ev._finite_stats(chain[i])
        assert np.array_equal([s[i] for s in stats], want, equal_nan=True), i
    empty = ev._ratio_ci_many(chain[:0], base[:0], ev._bootstrap_weights(cfg), cfg)
    assert all(e.shape == (0,) for e in empty)


def test_study_intervals_equal_the_dense_product(small_result):
    """Every row of a study (deployment unit) against the dense reference on its errors."""
    cfg = small_result.config
    dense = _dense_weights_reference(cfg)
    for r in small_result.rows:
        e = small_result.errors[(r["scenario"], r["method"], r["k"])]
        b = small_result.errors[(r["scenario"], "latest", r["k"])]
        # bound rows are always RMS over RMS
        rcfg = replace(cfg, statistic=r["statistic"])
        ref = _ratio_ci_dense_reference(e, b, dense, rcfg)
        got = (r["norm_err"], r["ci_low"], r["ci_high"])
        np.testing.assert_allclose(got, ref[:3], rtol=1e-12, atol=0, err_msg=r["method"])
        assert r["n_runs"] == ref[3]


# ------------------------------------------------------------------------------------------
# consistency with simulate -> denoise -> report


def test_evaluate_agrees_with_the_file_pipeline(tmp_path):
    from tdoa_cli.analysis.denoise import DenoiseOptions, denoise
    from tdoa_cli.analysis.report import chain_rows, read_report_data
    from tdoa_cli.estimation.pipeline import make_chain
    from tdoa_cli.io.writelog import simulate_to_log

    cfg = ev.StudyConfig(
        scenarios=(SC30,),
        ks=(ev.SIM_K,),  # the study simulates SIM_K instances per window; the log holds them all
        methods=(ev.parse_method("ages"),),
        runs=80,
        deployments=1,
        stride=1,
        seed=11,
        n_boot=500,
        with_bounds=False,
    )
    res = ev.run_study(cfg)
    row = next(r for r in res.rows if r["method"] == "ages")
    log = tmp_path / "run.mcap"
    sim = Simulation(ev.sim_config(cfg, SC30, 0))
    assert sim.config.k == ev.SIM_K and sim.config.n_windows == 80
    simulate_to_log(sim, str(log), scenario=SC30.name)
    opts = DenoiseOptions(chains=[make_chain([("ages", {})])], foxglove=False)
    denoise(str(log), str(log), opts)
    rep_rows = chain_rows([read_report_data(str(log))], n_boot=500, seed=0)
    rep = next(r for r in rep_rows if r["chain_id"] == "ages")
    assert row["ci_low"] <= rep["norm_err_mean"] <= row["ci_high"]
    # same windows, same code path: the numbers agree to the precision of the log
    assert rep["norm_err_mean"] == pytest.approx(row["norm_err"], rel=1e-6)
    assert rep["err_3d_m_mean"] == pytest.approx(row["mean_err_3d_m"], rel=1e-6)


# ------------------------------------------------------------------------------------------
# parsing and validation


def test_parse_method_specs():
    m = ev.parse_method("ages:alpha=0.7")
    assert m.id == "ages" and m.chain.filters[0][1]["alpha"] == 0.7
    m = ev.parse_method("median:window=3+ages")
    assert m.id == "median+ages" and [n for n, _ in m.chain.filters] == ["median", "ages"]
    m = ev.parse_method("es", {"alpha": 0.5, "q": 1.0})
    assert m.chain.filters[0][1] == {"alpha": 0.5}
    m = ev.parse_method("window-ls")
    assert m.chain.estimator == "window" and m.velocity_prior_sigma_mps is None
    m = ev.parse_method("window-ls:sigma_h=30,sigma_v=3")
    assert m.velocity_prior_sigma_mps == (30.0, 3.0) and m.id == "window-ls-prior"
    for name in ("track", "smooth"):
        m = ev.parse_method(name)
        assert m.id == name and m.chain.estimator == name and not m.chain.filters
    for bad, msg in [
        ("nope", "unknown filter"),
        ("ages:alpha", "name=value"),
        ("ages:alpha=2", "alpha"),
        ("window-ls:sigma_h=3", "both"),
        ("window-ls:speed=3", "no parameter"),
        ("median+window-ls", "alone"),
        ("track:gap_s=2", "no parameters"),
        ("ages+smooth", "alone"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            ev.parse_method(bad)


def test_repeated_filter_with_other_parameters_gets_its_label_as_id():
    cfg = small_config(
        methods=(ev.parse_method("ages:alpha=0.6"), ev.parse_method("ages:alpha=0.9")), ks=(3,)
    )
    res = ev.run_study(cfg)
    ids = {r["method"] for r in res.rows}
    assert {"ages(alpha=0.6)", "ages(alpha=0.9)"} <= ids
    with pytest.raises(ConfigError, match="twice"):
        ev.run_study(small_config(methods=(ev.parse_method("ages"), ev.parse_method("ages"))))


def test_parse_k_list():
    assert ev.parse_k_list("2-15") == tuple(range(2, 16))
    assert ev.parse_k_list("5,2,3,3") == (2, 3, 5)
    assert ev.parse_k_list("2-4,8") == (2, 3, 4, 8)
    for bad in ("", "a", "5-2"):
        with pytest.raises(ConfigError):
            ev.parse_k_list(bad)


def test_scenario_grid_names_paper_presets():
    grid = ev.scenario_grid([20, 30], [90])
    assert [s.name for s in grid] == ["paper-20m-90kmh", "paper-30m-90kmh"]
    assert ev.scenario_grid([60], None)[0].name == "60m-90kmh"


def test_auto_deployments_and_stride():
    assert ev.StudyConfig(runs=1000).effective_deployments == 50
    assert ev.StudyConfig(runs=37).effective_deployments == 37
    assert ev.StudyConfig(runs=53).effective_deployments == 1
    assert ev.StudyConfig(runs=1000).windows_per_deployment == 20
    # 20 windows of 15 occasions fit 6 times into one 2048-occasion simulator block
    assert ev.StudyConfig(runs=1000).effective_stride == 6
    assert ev.StudyConfig().effective_ci_unit == "deployment"
    assert ev.StudyConfig(statistic="median").effective_ci_unit == "window"


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        (dict(runs=10, deployments=3), "deployments must divide runs"),
        (dict(ks=(0, 2)), "window length k"),
        (dict(ks=(2, 33)), "window length k"),
        (dict(sim_options={"k": 5}), "set by the study"),
        (dict(sim_options={"bogus": 1}), "unknown simulator option"),
        (dict(sim_options={"noise_scale": -1.0}), "noise_scale"),
        (dict(statistic="max"), "statistic"),
        (dict(ci_unit="deployment", statistic="median"), "ci_unit deployment"),
        (dict(ci_unit="cluster"), "ci_unit must be"),
        (dict(ci=1.5), "ci must be"),
        (dict(kind="tdoa"), "kind"),
        (dict(methods=()), "at least one method"),
    ],
)
def test_invalid_configurations(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        ev.validate_study(small_config(**kw))


@pytest.mark.slow
def test_parallel_jobs_give_the_same_result(small_result):
    """The same table with two worker processes, and the workers have exited when run_study
    returns: their teardown overlaps the aggregation but is joined inside the call (left to the
    interpreter's exit, a Ctrl-C there printed a KeyboardInterrupt traceback after the output)."""
    import multiprocessing

    before = set(multiprocessing.active_children())
    par = ev.run_study(small_config(), jobs=2)
    assert set(multiprocessing.active_children()) - before == set()
    assert table(par) == table(small_result)


def test_a_stopped_study_leaves_no_pool_thread_or_worker():
    """A study stopped mid-way (here by its progress callback; by Ctrl-C or the CLI's SIGTERM in
    use) has ended its workers and the pool's manager thread when the exception leaves
    run_study. Left to the interpreter's exit, concurrent.futures' exit hook wakes that thread
    through a pipe the thread may be closing at that moment (unguarded in Python 3.11), and a
    stopped ``tdoa evaluate`` printed a threading traceback after its one line."""
    import multiprocessing
    import threading
    from concurrent.futures.process import _ExecutorManagerThread

    def stop(done: int, total: int) -> None:
        if done >= 1:  # (0, total) comes before the pool starts
            raise RuntimeError("stop")

    before = set(multiprocessing.active_children())
    with pytest.raises(RuntimeError, match="stop"):
        ev.run_study(small_config(), progress=stop, jobs=2)
    assert set(multiprocessing.active_children()) - before == set()
    alive = [t for t in threading.enumerate() if isinstance(t, _ExecutorManagerThread)]
    assert alive == []


def test_progress_is_reported():
    calls = []
    ev.run_study(
        small_config(ks=(2,), with_bounds=False, n_boot=0),
        progress=lambda d, t: calls.append((d, t)),
    )
    assert calls == [(0, 2), (1, 2), (2, 2)]


def test_scenarios_share_one_layout_per_deployment():
    cfg = small_config(scenarios=ev.paper_scenarios()[:2], ks=(3,), with_bounds=False)
    res = ev.run_study(cfg)
    # each scenario alone gives the same numbers (the batches are only joined, never mixed)
    alone = ev.run_study(replace(cfg, scenarios=(ev.paper_scenarios()[1],)))
    a = res.errors[(SC30.name, "ages", 3)]
    np.testing.assert_allclose(alone.errors[(SC30.name, "ages", 3)], a, rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------
# the command


def _cli(*args):
    from tdoa_cli.cli.main import main

    return CliRunner().invoke(main, ["evaluate", *args])


SMALL_ARGS = [
    "--scenario",
    "paper-30m-90kmh",
    "--runs",
    "8",
    "--deployments",
    "2",
    "-k",
    "2,3",
    "-m",
    "ages",
    "--bootstrap",
    "50",
    "--jobs",
    "1",
]


def test_cli_table():
    res = _cli(*SMALL_ARGS)
    assert res.exit_code == 0, res.stderr
    out = res.stdout
    assert "paper-30m-90kmh" in out and "K=2" in out and "K=3" in out
    assert "ages" in out and "crb-window-prior" in out and "latest: mean 3-D error" in out
    assert "seed: 0" in out


def test_cli_csv_and_json():
    res = _cli(*SMALL_ARGS, "--format", "csv")
    assert res.exit_code == 0, res.stderr
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert list(rows[0]) == list(ev.ROW_COLUMNS)
    assert len(rows) == 2 * (1 + 1 + 3)
    base = [r for r in rows if r["method"] == "latest"]
    assert all(float(r["norm_err"]) == 1.0 for r in base)
    res = _cli(*SMALL_ARGS, "--format", "json")
    assert res.exit_code == 0, res.stderr
    obj = json.loads(res.stdout)
    assert obj["header"]["seed"] == 0 and obj["header"]["runs"] == 8
    assert obj["columns"] == list(ev.ROW_COLUMNS)
    ages = [r for r in obj["rows"] if r["method"] == "ages"]
    assert len(ages) == 2 and all(math.isfinite(r["norm_err"]) for r in ages)


def test_cli_usage_errors():
    res = _cli("--runs", "10", "--deployments", "3")
    assert res.exit_code == 2 and "deployments must divide runs" in res.stderr
    res = _cli("--method", "bogus")
    assert res.exit_code == 2 and "unknown filter" in res.stderr
    res = _cli("--scenario", "paper-30m-90kmh", "--alt", "20")
    assert res.exit_code == 2
    res = _cli("--sim", "k=4")
    assert res.exit_code == 2 and "set by the study" in res.stderr


def test_cli_plot(tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "fig3.png"
    res = _cli(*SMALL_ARGS, "--plot", str(png), "--format", "csv")
    assert res.exit_code == 0, res.stderr
    data = png.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    res = _cli(*SMALL_ARGS, "--plot", str(png))
    assert res.exit_code == 1 and "already exists" in res.stderr


@pytest.mark.parametrize(
    ("name", "magic"),
    [("fig3.pdf", b"%PDF"), ("fig3.svg", b"<?xml"), ("fig3.jpg", b"\xff\xd8\xff")],
)
def test_cli_plot_format_follows_the_extension(tmp_path, name, magic):
    pytest.importorskip("matplotlib")
    out = tmp_path / name
    res = _cli(*SMALL_ARGS, "--plot", str(out), "--format", "csv")
    assert res.exit_code == 0, res.stderr
    assert out.read_bytes().startswith(magic)


def test_cli_plot_refuses_an_unknown_extension_before_the_study(tmp_path):
    res = _cli(*SMALL_ARGS, "--plot", str(tmp_path / "fig3.gif"))
    assert res.exit_code == 2 and "--plot" in res.stderr and ".gif" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "fig3.gif").exists()


# ------------------------------------------------------------------------------------------
# the tracker and the smoother (one flight per deployment)


def flight_config(**kw):
    base = dict(
        scenarios=(SC30,),
        ks=(3, 5),
        methods=(ev.parse_method("ages"), ev.parse_method("track"), ev.parse_method("smooth")),
        runs=100,
        deployments=10,
        n_boot=200,
        seed=11,
        with_bounds=False,
    )
    base.update(kw)
    return ev.StudyConfig(**base)


@pytest.fixture(scope="module")
def flight_result():
    return ev.run_study(flight_config())


def norm_err(result, method, k):
    (row,) = [r for r in result.rows if r["method"] == method and r["k"] == k]
    return row["norm_err"]


@pytest.mark.slow
def test_track_and_smooth_are_well_below_ages(flight_result):
    ages, track = norm_err(flight_result, "ages", 5), norm_err(flight_result, "track", 5)
    smooth = norm_err(flight_result, "smooth", 5)
    assert math.isfinite(track) and track < 0.6 * ages
    assert smooth < track  # the smoother also has the rest of the flight
    row = [r for r in flight_result.rows if r["method"] == "track" and r["k"] == 5][0]
    assert row["n_runs"] == 100 and row["n_unsolved"] == 0


@pytest.mark.slow
def test_track_results_are_reproducible_with_the_seed(flight_result):
    """The tracker alone, on the first three of the ten deployments (a deployment's flight
    depends on the seed and its index only): the same fixes as beside the other methods."""
    small = dict(methods=(ev.parse_method("track"),), runs=30, deployments=3)
    m = flight_result.config.windows_per_deployment
    assert flight_config(**small).windows_per_deployment == m
    again = ev.run_study(flight_config(**small))
    key = (SC30.name, "track", 5)
    np.testing.assert_array_equal(again.errors[key], flight_result.errors[key][:30])
    other = ev.run_study(flight_config(**small, seed=12))
    assert not np.array_equal(other.errors[key], flight_result.errors[key][:30])


@pytest.mark.slow
def test_track_runs_are_paired_with_the_windows_of_one_flight(flight_result):
    """Deployment d's tracker follows every simulated window of its flight in time order,
    fresh per deployment, and run i is its fix at the latest instance of the study's window i
    (the instance the baseline fixes): the same for every k."""
    cfg = flight_result.config
    pc = PipelineConfig()
    m, stride = cfg.windows_per_deployment, cfg.effective_stride
    assert stride > 1  # the skipped windows are part of the flight
    for d in (0, cfg.effective_deployments - 1):
        sim = Simulation(ev.sim_config(cfg, SC30, d))
        flight = next(iter(sim.batches(sim.n_windows)))
        used = np.arange(0, len(flight), stride)
        base = run_chain(flight.take(used), sim.deployment, BASELINE, pc)
        sl = slice(d * m, (d + 1) * m)
        for k in cfg.ks:
            got = flight_result.errors[(SC30.name, "latest", k)][sl]
            np.testing.assert_allclose(got, base.errors["err_3d_m"], rtol=0, atol=1e-9)
        for name in ("track", "smooth"):
            chain = ev.parse_method(name).chain
            res = run_chain(flight, sim.deployment, chain, pc)
            want = res.errors["err_3d_m"][used]
            for k in cfg.ks:
                got = flight_result.errors[(SC30.name, name, k)][sl]
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_cli_track_and_smooth():
    res = _cli(
        "--runs", "20", "-k", "5", "--scenario", SC30.name, "-m", "ages", "-m", "track",
        "-m", "smooth", "--bootstrap", "0", "--format", "json",
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    rows = {r["method"]: r for r in json.loads(res.stdout)["rows"]}
    assert {"ages", "track", "smooth"} <= set(rows)
    assert rows["track"]["n_runs"] == 20 and math.isfinite(rows["track"]["norm_err"])
