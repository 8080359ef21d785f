"""Consistency of the published fix covariances: the normalised estimation error squared
(NEES, ``e^T C^-1 e`` with ``e`` the 3-D error against the simulated truth) of a chain whose
covariance is right is chi-square with 3 degrees of freedom, mean 3.

Before each filter's own output variance and lag bias were propagated, every chain published the
raw snapshot covariance: on the simulator's default scenario (K = 10, 900 fixes) ES's mean NEES
was ~38, ivw's ~93, median's ~98, AGES's ~12.5. The interval below, [2, 4.5], is wide on purpose: the covariance is a linearised model
(straight-line lag bias, one reference share for RSTD), and 3 +- 1 would be tuned to one seed.
"""

from __future__ import annotations

import copy
import functools

import numpy as np
import pytest

from tdoa_cli.estimation import filters
from tdoa_cli.estimation.pipeline import (
    Chain,
    PipelineConfig,
    make_chain,
    prepare,
    reference_share_estimate,
    run_chain,
)
from tdoa_cli.model.batch import Deployment, WindowBatch
from tdoa_cli.sim.simulator import Simulation, config_from_dict

NEES_INTERVAL = (2.0, 4.5)
SEEDS = (11, 12, 13, 14)

CHAINS: tuple[Chain, ...] = (
    make_chain([]),
    *(
        make_chain([(name, {})])
        for name in ("es", "des", "savgol", "ages", "kalman", "ivw", "wls-trend", "mean")
    ),
    make_chain([("savgol", {}), ("es", {})]),
    make_chain([], estimator="window"),
)


@functools.cache
def _simulated(options: tuple[tuple[str, object], ...]) -> tuple[Deployment, list[WindowBatch]]:
    """The deployment and batches of a seeded run, simulated once for all the tests of the file
    (the 34 NEES tests read the same eight runs)."""
    sim = Simulation(config_from_dict(dict(options)))
    return sim.deployment, list(sim.batches())


def _run(**options: object) -> tuple[Deployment, list[WindowBatch]]:
    """:func:`_simulated`, as fresh copies (a test cannot change what the next one reads)."""
    return copy.deepcopy(_simulated(tuple(sorted(options.items()))))


def _nees(chain: Chain, cfg: PipelineConfig) -> tuple[float, int, int]:
    """Mean NEES over the seeds' windows, the fixes with a known covariance, and all fixes."""
    total, known, solved = 0.0, 0, 0
    for seed in SEEDS:
        dep, batches = _run(k=8, n_windows=120, seed=seed)
        for batch in batches:
            res = run_chain(batch, dep, chain, cfg, prepare(batch, dep, cfg))
            assert batch.truth_pos_m is not None
            err = res.fixes.position_m - batch.truth_pos_m[:, -1, :]
            cov = res.fixes.covariance_m2
            ok = res.fixes.solved
            solved += int(ok.sum())
            ok &= np.isfinite(cov).all(axis=(1, 2))
            x = np.linalg.solve(cov[ok], err[ok][..., None])[..., 0]
            total += float(np.einsum("bi,bi->", err[ok], x))
            known += int(ok.sum())
    return (total / known if known else float("nan")), known, solved


@pytest.mark.parametrize("chain", CHAINS, ids=lambda c: c.chain_id)
def test_mean_nees_near_three(chain: Chain) -> None:
    nees, known, solved = _nees(chain, PipelineConfig())
    assert solved > 400
    assert known == solved  # every solved fix of a linear chain claims a covariance
    lo, hi = NEES_INTERVAL
    assert lo <= nees <= hi, f"{chain.chain_id}: mean NEES {nees:.2f} over {known} fixes"


def test_median_covariance_is_unknown() -> None:
    chain = make_chain([("median", {})])
    assert not filters.chain_is_linear(chain.filters)
    _, known, solved = _nees(chain, PipelineConfig())
    assert solved > 400
    assert known == 0


def test_latest_weights_reproduce_the_chain() -> None:
    """The impulse weights of a linear chain give its latest output as sum_k w_k y_k."""
    rng = np.random.default_rng(5)
    b, k, n = 7, 9, 4
    y = rng.normal(50.0, 3.0, (b, k, n))
    var = rng.uniform(0.1, 2.0, (b, k, n))
    valid = rng.uniform(size=(b, k, n)) > 0.2
    t = np.cumsum(rng.uniform(0.01, 0.03, (b, k)), axis=1)
    t = t - t[:, -1:]
    for steps in (
        [("ages", {"alpha": 0.7})],
        [("kalman", {})],
        [("des", {})],
        [("median", {"window": 3})],
    ):
        chain = make_chain(steps).filters
        if not filters.chain_is_linear(chain):
            continue
        w = filters.latest_weights(list(chain), var, valid, t)
        got, ok = filters.latest(filters.apply_chain(list(chain), y, var, valid, t))
        lin = np.einsum("bkn,bkn->bn", np.where(valid, w, 0.0), np.where(valid, y, 0.0))
        np.testing.assert_allclose(lin[ok], got[ok], rtol=1e-9, atol=1e-8)
        assert np.all(np.isnan(w[~ok[:, None, :].repeat(k, axis=1)]))


def test_report_shows_mean_nees_and_peb_notes(tmp_path) -> None:
    """`tdoa report`'s NEES column is the mean of e^T C^-1 e of the published covariances: near 3
    for chains with a covariance, empty (NaN, no windows) for the median; the PEB note names the
    biased smoothers and leaves the unbiased chains' bound alone."""
    from tdoa_cli.analysis.denoise import DenoiseOptions, denoise
    from tdoa_cli.analysis.report import chain_rows, read_report_data
    from tdoa_cli.io.writelog import simulate_to_log

    log = tmp_path / "run.mcap"
    sim = Simulation(config_from_dict({"k": 8, "n_windows": 300, "seed": 21}))
    simulate_to_log(sim, str(log), scenario=None)
    chains = [make_chain([(n, {})]) for n in ("ages", "median", "wls-trend")]
    denoise(str(log), str(log), DenoiseOptions(chains=chains, foxglove=False))
    rows = {r["chain_id"]: r for r in chain_rows([read_report_data(str(log))], n_boot=0)}
    lo, hi = NEES_INTERVAL
    for cid in ("latest", "ages", "wls-trend"):
        assert rows[cid]["nees_windows"] > 250
        assert lo <= rows[cid]["nees_mean"] <= hi, (cid, rows[cid]["nees_mean"])
    assert rows["median"]["nees_windows"] == 0 and np.isnan(rows["median"]["nees_mean"])
    assert rows["latest"]["peb_note"] == "" and rows["wls-trend"]["peb_note"] == ""
    assert rows["ages"]["peb_note"] == "biased" and rows["median"]["peb_note"] == "biased"


# --------------------------------------------------------------------------------------------
# RSTD: every chain's NEES, and the reference's share of a timing-quality report

RSTD_SOURCES = ("snr", "timing-quality")


def _rstd_nees(chain: Chain, cfg: PipelineConfig, alt_m: float = 30.0) -> tuple[float, int, int]:
    """Mean NEES of ``chain`` on seeded RSTD logs (K = 8, as :func:`_nees`)."""
    total, known, solved = 0.0, 0, 0
    for seed in SEEDS:
        dep, batches = _run(k=8, n_windows=120, seed=seed, kind="rstd", altitude_m=alt_m)
        for batch in batches:
            res = run_chain(batch, dep, chain, cfg, prepare(batch, dep, cfg))
            assert batch.truth_pos_m is not None
            err = res.fixes.position_m - batch.truth_pos_m[:, -1, :]
            cov = res.fixes.covariance_m2
            ok = res.fixes.solved
            solved += int(ok.sum())
            ok &= np.isfinite(cov).all(axis=(1, 2))
            x = np.linalg.solve(cov[ok], err[ok][..., None])[..., 0]
            total += float(np.einsum("bi,bi->", err[ok], x))
            known += int(ok.sum())
    return (total / known if known else float("nan")), known, solved


#: RSTD chains measured above the interval, with either source (so not the reference share):
#: savgol+es 4.57 (snr) / 4.53 (timing quality). The excess is in the tail (median NEES 2.5-2.7
#: for every RSTD chain, chi2_3: 2.37) and even the baseline exceeds its CRB at the truth (mean
#: 3.71): the RSTD fix is not efficient in these geometries (docs/solvers.md). Strict: a fix
#: that brings them into the interval makes this test fail until the mark is removed.
RSTD_KNOWN_OVERCONFIDENT = {"savgol+es"}


@pytest.mark.parametrize("source", RSTD_SOURCES)
@pytest.mark.parametrize(
    "chain",
    [
        pytest.param(
            c,
            marks=pytest.mark.xfail(
                strict=True, reason="RSTD NEES above 4.5, see RSTD_KNOWN_OVERCONFIDENT"
            ),
        )
        if c.chain_id in RSTD_KNOWN_OVERCONFIDENT
        else c
        for c in CHAINS
    ],
    ids=lambda c: c.chain_id,
)
def test_rstd_mean_nees_near_three(chain: Chain, source: str) -> None:
    """Every chain on RSTD logs, with SNR (each gNB's own variance, the reference's included)
    and with timing quality (each difference's total; the reference's share estimated)."""
    nees, known, solved = _rstd_nees(chain, PipelineConfig(variance_source=source))
    assert solved > 400
    assert known == solved
    lo, hi = NEES_INTERVAL
    assert lo <= nees <= hi, f"{chain.chain_id} ({source}): mean NEES {nees:.2f} over {known}"


def _rstd_windows(
    q: float, b: int, k: int, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Synthetic RSTDs: each neighbour a straight line in time plus e_n - e_ref, where the
    reference's variance is ``q`` times the instance's smallest total variance."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.015, 0.025, (b, k)), axis=1)
    tot = rng.uniform(0.5, 6.0, (b, k, n))
    ref = rng.integers(0, n, b)
    valid = np.ones((b, k, n), dtype=bool)
    valid[np.arange(b), :, ref] = False
    smallest = np.min(np.where(valid, tot, np.inf), axis=2)
    v_ref = q * smallest
    v_n = np.where(valid, tot - v_ref[:, :, None], np.nan)
    e_ref = rng.normal(size=(b, k)) * np.sqrt(v_ref)
    e_n = rng.normal(size=(b, k, n)) * np.sqrt(np.where(valid, v_n, 1.0))
    line = rng.normal(0.0, 30.0, (b, 1, n)) + rng.normal(0.0, 20.0, (b, 1, n)) * t[:, :, None]
    meas = np.where(valid, line + e_n - e_ref[:, :, None], np.nan)
    return meas, np.where(valid, tot, np.nan), valid, t


@pytest.mark.parametrize("q", [0.2, 0.5, 0.8])
def test_reference_share_estimate_recovers_the_share(q: float) -> None:
    meas, tot, valid, t = _rstd_windows(q, b=400, k=6, n=7, seed=31)
    got, dof = reference_share_estimate(meas, tot, valid, t)
    assert dof == 400 * 15 * 4  # 6 neighbours: 15 pairs; 6 instances - 2 for the line
    assert abs(got - q) < 0.06, got


def test_reference_share_estimate_skips_windows_too_short_to_detrend() -> None:
    meas, tot, valid, t = _rstd_windows(0.4, b=50, k=6, n=5, seed=32)
    valid[:, :4, :] = False  # two instances left: a line through them leaves nothing
    got, dof = reference_share_estimate(np.where(valid, meas, np.nan), tot, valid, t)
    assert dof == 0 and np.isnan(got)


def test_reference_share_of_the_simulator() -> None:
    """On simulated RSTD logs the estimate is close to the simulator's own split (the SNR
    source reports the reference's variance, which timing quality does not), and closer than
    the earlier reading of one half. The tolerance is the estimate's noise over 200 windows
    (measured 0.02-0.08 on seeds 41-44) plus the model's (the reference's variance is not
    exactly a fixed share of the smallest total)."""
    for seed in (41, 42, 43, 44):
        sim = Simulation(config_from_dict({"k": 5, "n_windows": 200, "seed": seed, "kind": "rstd"}))
        dep = sim.deployment
        for batch in sim.batches():
            tq = prepare(batch, dep, PipelineConfig(variance_source="timing-quality"))
            snr = prepare(batch, dep, PipelineConfig(variance_source="snr"))
            rows = np.arange(len(batch))
            smallest = np.min(np.where(tq.valid, tq.filt_var_m2, np.inf), axis=2)
            true_ref = snr.var_m2[rows, :, batch.ref]
            true_q = float(np.sum(true_ref) / np.sum(smallest))
            assert tq.reference_share is not None
            miss = abs(tq.reference_share - true_q)
            assert miss < 0.1 and miss < abs(0.5 - true_q), (tq.reference_share, true_q)
            ref_var = tq.var_m2[rows, :, batch.ref]
            np.testing.assert_allclose(ref_var, tq.reference_share * smallest, rtol=1e-12)


def test_half_min_keeps_the_earlier_reading() -> None:
    sim = Simulation(config_from_dict({"k": 5, "n_windows": 60, "seed": 43, "kind": "rstd"}))
    dep = sim.deployment
    batch = next(iter(sim.batches()))
    cfg = PipelineConfig(variance_source="timing-quality", rstd_reference_share="half-min")
    prep = prepare(batch, dep, cfg)
    rows = np.arange(len(batch))
    smallest = np.min(np.where(prep.valid, prep.filt_var_m2, np.inf), axis=2)
    np.testing.assert_allclose(prep.var_m2[rows, :, batch.ref], 0.5 * smallest, rtol=1e-12)
    assert prep.reference_share == 0.5
    assert cfg.as_metadata()["rstd_reference_share"] == "half-min"
    assert "rstd_reference_share" not in PipelineConfig().as_metadata()
    # TOA (and RSTD from SNR) has no share to find
    toa = Simulation(config_from_dict({"k": 5, "n_windows": 20, "seed": 43}))
    tb = next(iter(toa.batches()))
    assert prepare(tb, toa.deployment, cfg).reference_share is None


def test_too_few_data_fall_back_to_half() -> None:
    sim = Simulation(config_from_dict({"k": 3, "n_windows": 2, "seed": 44, "kind": "rstd"}))
    dep = sim.deployment
    batch = next(iter(sim.batches()))
    prep = prepare(batch, dep, PipelineConfig(variance_source="timing-quality"))
    assert prep.reference_share == 0.5


@pytest.mark.parametrize("share", ["estimate", "half-min"])
def test_denoise_records_the_reference_share(tmp_path, share: str) -> None:
    """An RSTD log denoised with timing quality names the share it used in its provenance; the
    non-default reading is also in the chain's metadata."""
    from tdoa_cli.analysis.denoise import DenoiseOptions, denoise
    from tdoa_cli.analysis.report import read_report_data
    from tdoa_cli.io.writelog import simulate_to_log

    log = tmp_path / "rstd.mcap"
    sim = Simulation(config_from_dict({"k": 5, "n_windows": 80, "seed": 45, "kind": "rstd"}))
    simulate_to_log(sim, str(log), scenario=None)
    cfg = PipelineConfig(variance_source="timing-quality", rstd_reference_share=share)
    denoise(
        str(log),
        str(log),
        DenoiseOptions(chains=[make_chain([("ages", {})])], pipeline=cfg, foxglove=False),
    )
    meta = dict(read_report_data(str(log)).provenance)["tdoa.denoise"]
    used = float(meta["rstd_reference_share_used"])
    batch = next(iter(sim.batches()))
    expect = prepare(batch, sim.deployment, cfg).reference_share
    assert expect is not None and used == pytest.approx(expect, rel=1e-3)
    assert (used == 0.5) == (share == "half-min")
    assert ("rstd_reference_share" in cfg.as_metadata()) == (share == "half-min")


@pytest.mark.parametrize(
    ("used", "note"),
    [
        ("snr", ""),
        ("timing-quality", ""),
        ("snr (40 windows) | timing-quality (2 windows)", ""),
        ("snr (40 windows) | constant 1 m^2 (no snr quality reports) (2 windows)", "weights"),
        ("log (no snr quality reports)", "weights"),
    ],
)
def test_peb_note_reads_several_weight_sources(used: str, note: str) -> None:
    from tdoa_cli.analysis.report import FileReport, peb_note

    rep = FileReport(name="x.mcap", provenance=[("tdoa.denoise", {"variance_source_used": used})])
    assert peb_note("latest", [rep]) == note
