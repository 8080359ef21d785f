"""The tracker on pair logs (kind ``pair``: ``z = ||p - a_A|| - ||p - a_B|| + e``, one independent
noise per pair), the posterior CRB it carries along (against :func:`track.posterior_crb`, itself
checked against the whole trajectory's information matrix in tests/test_track.py) for every kind,
and the IMM's honest covariances. Flights here are drawn from the tracker's own model (constant
velocity, white acceleration of PSD q), so NEES and RMSE / PCRB have known targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.stats import chi2

from tdoa_cli.cli.main import main
from tdoa_cli.estimation import track

# a 40 m x 40 m x 12 m box of 8 anchors, the receiver inside (UWB-like)
ANCHORS_M = np.array([[x, y, z] for x in (-20.0, 20.0) for y in (-20.0, 20.0) for z in (0.0, 12.0)])
PAIRS = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 7), (5, 2)]
PA = np.array([p[0] for p in PAIRS])
PB = np.array([p[1] for p in PAIRS])
Q = 1.0  # m^2/s^3: the truth's and the tracker's white-acceleration PSD
DT_S, K, B = 0.02, 5, 60  # 300 instances = 6 s per flight
SIGMA_M = 0.1
PERIOD_NS = 20_000_000
#: independent flights of the consistency test (one NEES sample each, at its last window)
FLIGHTS = 30


def _truth(rng: np.random.Generator) -> np.ndarray:
    """Positions ``[B*K, 3]`` of the exact discrete CV model with PSD ``Q``."""
    f, qm = track.transition(DT_S, Q)
    x = np.concatenate([rng.uniform(-3, 3, 2), [6.0], rng.normal(0, 1.0, 3)])
    out = []
    chol = np.linalg.cholesky(qm)
    for _ in range(B * K):
        out.append(x[:3].copy())
        x = f @ x + chol @ rng.standard_normal(6)
    return np.array(out)


def _measure(
    kind: str, pos: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurements, variances, validity ``[B,K,N]`` and the RSTD reference ``[B]`` (0)."""
    if kind == "pair":
        d = np.linalg.norm(pos[:, None] - ANCHORS_M[PA], axis=2) - np.linalg.norm(
            pos[:, None] - ANCHORS_M[PB], axis=2
        )
        y = d + rng.normal(0, SIGMA_M, d.shape)
    else:
        r = np.linalg.norm(pos[:, None] - ANCHORS_M, axis=2) + rng.normal(
            0, SIGMA_M, (pos.shape[0], len(ANCHORS_M))
        )
        y = r - r[:, :1] if kind == "rstd" else r  # RSTD: the noise of the reference shared
    n = y.shape[1]
    var = np.full((B, K, n), SIGMA_M**2)
    return y.reshape(B, K, n), var, np.ones((B, K, n), dtype=bool), np.zeros(B, dtype=np.int64)


Flight = tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def _draw(kind: str, seed: int) -> Flight:
    """The truth ``[B*K, 3]`` and the measurements (:func:`_measure`) of flight ``seed``."""
    rng = np.random.default_rng(seed)
    pos = _truth(rng)
    return pos, _measure(kind, pos, rng)


def _run(
    kind: str,
    seed: int,
    config: track.TrackConfig,
    record: bool = False,
    flight: Flight | None = None,
) -> tuple[track.Tracker, np.ndarray, tuple[object, np.ndarray]]:
    """Track flight ``seed`` (``flight``: that flight drawn before, by :func:`_draw`)."""
    pos, (y, var, valid, ref) = _draw(kind, seed) if flight is None else flight
    t_ns = (np.arange(B * K, dtype=np.int64) * PERIOD_NS).reshape(B, K)
    tr = track.Tracker(ANCHORS_M, kind, config, {}, record=record)  # type: ignore[arg-type]
    out = tr.run(
        y,
        var,
        valid,
        t_ns,
        ref,
        (PA, PB) if kind == "pair" else None,
        pos.reshape(B, K, 3),
    )
    return tr, pos, out


@pytest.fixture(scope="module")
def pair_flights() -> list[Flight]:
    """The consistency test's flights, drawn once for both motion models (read only)."""
    return [_draw("pair", seed) for seed in range(FLIGHTS)]


@pytest.mark.parametrize("model", ["cv", "imm"])
def test_pair_tracker_is_consistent_and_reaches_its_bound(
    model: str, pair_flights: list[Flight]
) -> None:
    cfg = track.TrackConfig(accel_psd_m2ps3=Q, motion_model=model, imm_accel_psd_m2ps3=(Q / 30, Q))
    nees, err2, bound2 = [], [], []
    for seed in range(FLIGHTS):
        tr, pos, (fx, pcrb) = _run("pair", seed, cfg, flight=pair_flights[seed])
        assert tr.counts.inits == 1 and tr.counts.reinit_divergence == 0
        e = fx.position_m[-1] - pos[-1]  # type: ignore[attr-defined]
        nees.append(e @ np.linalg.solve(fx.covariance_m2[-1], e))  # type: ignore[attr-defined]
        err2.append(e @ e)
        bound2.append(pcrb[-1] ** 2)
    x = np.array(nees)
    lo, hi = chi2.ppf([0.005, 0.995], 3 * x.size) / x.size
    assert lo <= x.mean() <= hi, (x.mean(), lo, hi)
    # the model is the truth's and nearly linear here: the EKF is close to efficient
    ratio = np.sqrt(np.mean(err2) / np.mean(bound2))
    assert 0.75 <= ratio <= 1.3, ratio


@pytest.mark.parametrize("kind", ["toa", "rstd", "pair"])
def test_bound_carried_along_equals_the_posterior_crb(kind: str) -> None:
    cfg = track.TrackConfig(accel_psd_m2ps3=Q)
    tr, pos, (_, pcrb) = _run(kind, 1, cfg, record=True)
    _, pcrb_s = track.smoothed_fixes(tr)
    rng = np.random.default_rng(1)
    _truth(rng)
    _, var, valid, _ = _measure(kind, pos, rng)
    n = var.shape[2]
    a, bb = (ANCHORS_M[PA], ANCHORS_M[PB]) if kind == "pair" else (ANCHORS_M, None)
    pf, ps = track.posterior_crb(
        a,
        pos,
        var.reshape(-1, n),
        valid.reshape(-1, n),
        np.arange(B * K) * DT_S,
        np.zeros(B * K, dtype=np.int64),
        kind,  # type: ignore[arg-type]
        np.diag(np.square(track.PCRB_PRIOR_SIGMA)),
        Q,
        bb,
    )
    last = np.arange(K - 1, B * K, K)
    np.testing.assert_allclose(pcrb, np.sqrt(np.trace(pf[last], axis1=1, axis2=2)), rtol=1e-7)
    np.testing.assert_allclose(pcrb_s, np.sqrt(np.trace(ps[last], axis1=1, axis2=2)), rtol=1e-7)


def test_pair_flight_is_not_refused_and_tracks(tmp_path: Path) -> None:
    pairs = Path(__file__).resolve().parents[1] / "sample_logs" / "tables" / "pairs"
    run = CliRunner()
    log = str(tmp_path / "p.mcap")
    r = run.invoke(
        main,
        [
            "import",
            str(pairs / "measurements.csv"),
            "-d",
            str(pairs / "deployment.csv"),
            "-t",
            str(pairs / "truth.csv"),
            "-o",
            log,
        ],
    )
    assert r.exit_code == 0, r.stderr
    for est in ("track", "smooth"):
        out = str(tmp_path / f"{est}.mcap")
        r = run.invoke(main, ["denoise", log, "--estimator", est, "-o", out])
        assert r.exit_code == 0, r.stderr
        r = run.invoke(main, ["report", out, "--format", "json"])
        rows = {row["chain_id"]: row for row in json.loads(r.stdout)["rows"]}
        assert rows[est]["solved"] == rows[est]["windows"] == 8
        assert rows[est]["err_3d_m_mean"] < 5.0  # a 200 m site, 0.5 m pair noise
        assert np.isfinite(rows[est]["err_over_pcrb"])


@pytest.mark.parametrize("kind", ["toa", "rstd", "pair"])
def test_step_by_step_equals_the_batch_run(kind: str) -> None:
    """``Tracker.step`` fed one raw instance at a time (its own preparation) gives the fixes of
    ``Tracker.run`` (the batch's vectorised preparation)."""
    cfg = track.TrackConfig(accel_psd_m2ps3=Q)
    tr, pos, (fx, _) = _run(kind, 2, cfg)
    rng = np.random.default_rng(2)
    _truth(rng)
    y, var, valid, ref = _measure(kind, pos, rng)
    one = track.Tracker(ANCHORS_M, kind, cfg, {})  # type: ignore[arg-type]
    one._lin = track._Linear(ANCHORS_M, kind, (PA, PB) if kind == "pair" else None)  # noqa: SLF001
    last = []
    for j in range(B * K):
        w, i = divmod(j, K)
        one.step(j * PERIOD_NS, j * DT_S, y[w, i], var[w, i], valid[w, i], int(ref[w]))
        if i == K - 1:
            last.append(one.xa[0, :3].copy() if one.active else np.full(3, np.nan))
    np.testing.assert_allclose(np.array(last), fx.position_m, rtol=0, atol=1e-9)  # type: ignore[attr-defined]


def test_rstd_flight_uses_the_reference_share_whatever_its_valid_flag() -> None:
    """In prepared RSTD batches the reference column carries only its share of the variance
    (its valid flag is not set): the tracker must start and beat the snapshot fix."""
    from tdoa_cli.estimation.pipeline import (
        BASELINE,
        PipelineConfig,
        make_chain,
        prepare,
        run_chain,
    )
    from tdoa_cli.sim.simulator import SimConfig, Simulation

    cfg = PipelineConfig()
    sim = Simulation(SimConfig(n_windows=150, seed=3, kind="rstd"))
    (batch,) = list(sim.batches())
    prep = prepare(batch, sim.deployment, cfg)
    assert not prep.valid[np.arange(len(batch)), :, batch.ref].any()  # the case this is about
    st = track.TrackState("track")
    res = run_chain(batch, sim.deployment, make_chain([], estimator="track"), cfg, prep, st)
    base = run_chain(batch, sim.deployment, BASELINE, cfg, prep)
    assert res.errors is not None and base.errors is not None
    assert st.counts.inits >= 1 and st.counts.measurements > 0
    assert np.nanmean(res.errors["err_3d_m"][10:]) < 0.6 * np.nanmean(base.errors["err_3d_m"][10:])
