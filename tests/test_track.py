"""The tracker, smoother and posterior CRB of :mod:`tdoa_cli.estimation.track` (docs/tracking.md)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.stats import chi2

from tdoa_cli.estimation import track
from tdoa_cli.estimation.pipeline import (
    PipelineConfig,
    make_chain,
    prepare,
    run_chain,
    tracker_solver_kwargs,
)
from tdoa_cli.model.batch import WindowBatch
from tdoa_cli.sim.simulator import SimConfig, Simulation

CFG = PipelineConfig()


def _flight(**opts: object) -> tuple[Simulation, WindowBatch]:
    sim = Simulation(SimConfig(**opts))  # type: ignore[arg-type]
    batches = list(sim.batches())
    assert len(batches) == 1
    return sim, batches[0]


def _track(
    sim: Simulation,
    batch: WindowBatch,
    estimator: str = "track",
    chunk: int = 0,
    model: str | None = None,
):
    """Fixes of ``estimator`` over ``batch`` run in chunks of ``chunk`` windows (0: one batch)."""
    dep = sim.deployment
    chain = make_chain([], estimator=estimator, motion_model=model)
    state = track.TrackState(estimator, track.config_for(model))
    n = len(batch)
    parts = (
        [slice(0, n)] if chunk == 0 else [slice(a, min(a + chunk, n)) for a in range(0, n, chunk)]
    )
    if estimator == "smooth":
        for sl in parts:
            b = batch.take(sl)
            state.prepass(
                dep.positions_m,
                b.kind,
                prepare(b, dep, CFG),
                b.t_ns,
                b.ref,
                tracker_solver_kwargs(dep, CFG),
            )
        state.finish()
    out = [run_chain(batch.take(sl), dep, chain, CFG, state=state).fixes for sl in parts]
    pos = np.concatenate([f.position_m for f in out])
    cov = np.concatenate([f.covariance_m2 for f in out])
    return pos, cov, state


def _nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    return np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov), err)


#: NEES samples are taken every this many windows (2.5 s at K = 5, 20 ms): the measured lag
#: autocorrelation of the tracker's NEES at this spacing is below 0.1 (docs/tracking.md), so the
#: samples are treated as independent in the chi-square interval.
NEES_SPACING_WINDOWS = 25
WARMUP_WINDOWS = 10


@pytest.fixture(scope="module")
def nees_flights() -> list[tuple[Simulation, WindowBatch]]:
    """The NEES test's four seeded flights, simulated once for its four cases (not modified)."""
    return [_flight(n_windows=300, seed=seed) for seed in (1, 2, 3, 4)]


@pytest.mark.parametrize("model", ["cv", "imm"])
@pytest.mark.parametrize("estimator", ["track", "smooth"])
def test_nees_is_consistent_with_chi_square_3_dof(
    estimator: str, model: str, nees_flights: list[tuple[Simulation, WindowBatch]]
) -> None:
    samples = []
    for sim, batch in nees_flights:
        pos, cov, _ = _track(sim, batch, estimator, model=model)
        assert batch.truth_pos_m is not None
        err = pos - batch.truth_pos_m[:, -1]
        sel = slice(WARMUP_WINDOWS, None, NEES_SPACING_WINDOWS)
        samples.append(_nees(err[sel], cov[sel]))
    x = np.concatenate(samples)
    n = x.size
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert lo <= x.mean() <= hi, (x.mean(), lo, hi, n)


def test_tracker_and_smoother_beat_the_snapshot_fix() -> None:
    sim, batch = _flight(n_windows=300, seed=5)
    assert batch.truth_pos_m is not None
    truth = batch.truth_pos_m[:, -1]
    base = run_chain(batch, sim.deployment, make_chain([]), CFG).fixes.position_m
    e_base = np.linalg.norm(base - truth, axis=1)[WARMUP_WINDOWS:].mean()
    e_track = np.linalg.norm(_track(sim, batch)[0] - truth, axis=1)[WARMUP_WINDOWS:].mean()
    e_smooth = np.linalg.norm(_track(sim, batch, "smooth")[0] - truth, axis=1)[
        WARMUP_WINDOWS:
    ].mean()
    assert e_smooth < e_track < e_base


@pytest.mark.parametrize("model", ["cv", "imm"])
@pytest.mark.parametrize("estimator", ["track", "smooth"])
def test_state_is_carried_across_batches(estimator: str, model: str) -> None:
    sim, batch = _flight(n_windows=120, seed=6)
    whole = _track(sim, batch, estimator, model=model)[0]
    chunked = _track(sim, batch, estimator, chunk=17, model=model)[0]
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-9)


def test_overlapping_windows_feed_each_instance_once() -> None:
    # the same occasions cut into back-to-back windows (hop 5) and into windows sliding by one
    # occasion (hop 1): every 5th sliding window ends where a back-to-back window ends
    sim_a, a = _flight(n_windows=60, seed=7, k=5)
    sim_b, b = _flight(n_windows=5 * 59 + 1, seed=7, k=5, hop=1)
    np.testing.assert_array_equal(b.t_ns[::5, -1], a.t_ns[:, -1])
    pos_a, _, st_a = _track(sim_a, a)
    pos_b, _, st_b = _track(sim_b, b)
    np.testing.assert_allclose(pos_b[::5], pos_a, rtol=0, atol=1e-9)
    assert st_b.counts.instances == st_a.counts.instances == 60 * 5
    assert st_b.counts.skipped_instances == len(b) * 5 - 60 * 5


def test_outlier_is_gated_and_counted() -> None:
    sim, batch = _flight(n_windows=80, seed=8)
    clean, _, st_clean = _track(sim, batch)
    bad = batch.take(slice(None))
    bad.value_s = bad.value_s.copy()
    w, i, n = 50, 2, int(np.flatnonzero(bad.valid[50, 2])[0])
    bad.value_s[w, i, n] += 60.0 / 299_792_458.0  # +60 m, an NLOS-like excess
    dirty, _, st_dirty = _track(sim, bad)
    assert st_dirty.counts.gated == st_clean.counts.gated + 1
    # without the gate the update would pull the fix by metres; gated, the fix is unchanged
    np.testing.assert_allclose(dirty[w], clean[w], atol=0.5)


def test_gap_restarts_the_track() -> None:
    sim, batch = _flight(n_windows=200, seed=9)
    keep = np.r_[0:60, 150:200]  # 90 windows = 9 s missing
    _, _, st = _track(sim, batch.take(keep))
    assert st.counts.reinit_gap == 1
    assert st.counts.inits == 2


def test_posterior_crb_matches_the_full_trajectory_information() -> None:
    # oracle: the Bayesian information of the whole trajectory (prior of x0, dynamics, and the
    # measurement information at the truth), inverted as one matrix
    rng = np.random.default_rng(3)
    anchors = rng.uniform(-50, 50, (5, 3))
    anchors[:, 2] = rng.uniform(0, 5, 5)
    n, q = 6, 4.0
    t = np.cumsum(rng.uniform(0.01, 0.05, n))
    pos = np.column_stack([np.linspace(0, 5, n), np.linspace(3, -2, n), np.full(n, 20.0)])
    var = rng.uniform(0.1, 2.0, (n, 5))
    valid = rng.random((n, 5)) > 0.2
    p0 = np.diag([4.0, 4.0, 9.0, 100.0, 100.0, 4.0])
    for kind in ("toa", "rstd"):
        ref = np.zeros(n, dtype=np.int64)
        valid_k = valid.copy()
        pf, ps = track.posterior_crb(anchors, pos, var, valid_k, t, ref, kind, p0, q)
        big = np.zeros((6 * n, 6 * n))
        big[:6, :6] += np.linalg.inv(p0)
        for k in range(n):
            use = valid_k[k].copy()
            m = track.measurement_model(pos[k], anchors, np.zeros(5), var[k], use, kind, 0)
            if m is not None:
                _, h, r, _ = m
                big[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] += h.T @ np.linalg.inv(r) @ h
            if k:
                f, qm = track.transition(t[k] - t[k - 1], q)
                qi = np.linalg.inv(qm)
                a = np.hstack([-f, np.eye(6)])  # x_k - F x_{k-1} ~ N(0, Q)
                sl = slice(6 * (k - 1), 6 * k + 6)
                big[sl, sl] += a.T @ qi @ a
        cov = np.linalg.inv(big)
        for k in range(n):
            np.testing.assert_allclose(ps[k], cov[6 * k : 6 * k + 3, 6 * k : 6 * k + 3], rtol=1e-6)
        np.testing.assert_allclose(pf[-1], ps[-1], rtol=1e-9)
        # the filtering bound of an earlier instance ignores later data: never below the smoother
        assert np.all(np.trace(pf, axis1=1, axis2=2) >= np.trace(ps, axis1=1, axis2=2) - 1e-12)


def test_smooth_from_stdin_is_a_one_line_error(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from tdoa_cli.cli.main import main

    log = tmp_path / "s.mcap"
    r = CliRunner().invoke(main, ["simulate", "--windows", "20", "-o", str(log)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(
        main,
        ["denoise", "-", "--estimator", "smooth", "-o", str(tmp_path / "o.mcap")],
        input=log.read_bytes(),
    )
    assert r.exit_code != 0
    assert "smooth" in r.stderr and "stdin" in r.stderr and "Traceback" not in r.stderr
    r = CliRunner().invoke(
        main, ["denoise", str(log), "--estimator", "smooth", "-o", str(tmp_path / "o.mcap")]
    )
    assert r.exit_code == 0, r.stderr
    assert "smooth 20/20 solved" in r.stderr or "smooth" in r.stderr


ROOT = Path(__file__).resolve().parents[1]
FLIGHT = Path(os.environ.get("TDOA_FIELD_DATA", ROOT.parent / "shared" / "data" / "uwb-twr-flight"))


@pytest.mark.skipif(
    not (FLIGHT / "measurements.csv").is_file(), reason=f"real flight not found at {FLIGHT}"
)
def test_real_flight_tracks_nearly_every_window(tmp_path: Path) -> None:
    import json

    from click.testing import CliRunner

    from tdoa_cli.cli.main import main

    log, out = tmp_path / "twr.mcap", tmp_path / "t.mcap"
    run = CliRunner().invoke
    r = run(
        main,
        [
            "import",
            str(FLIGHT / "measurements.csv"),
            "-d",
            str(FLIGHT / "deployment.csv"),
            "-t",
            str(FLIGHT / "truth.csv"),
            "-o",
            str(log),
        ],
    )
    assert r.exit_code == 0, r.stderr
    r = run(main, ["denoise", str(log), "--estimator", "track", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    r = run(main, ["report", str(out), "--format", "json"])
    rows = {x["chain_id"]: x for x in json.loads(r.stdout)["rows"]}
    assert rows["track"]["solved"] / rows["track"]["windows"] >= 0.99
    assert rows["track"]["err_3d_m_median"] < 0.5


def _assert_same_track(fa: Any, pa: Any, fb: Any, pb: Any) -> None:
    """Fixes (positions, covariances, velocities) and bounds ``pa``/``pb`` agree to 1e-9."""
    for xa, xb in (
        (fa.position_m, fb.position_m),
        (fa.covariance_m2, fb.covariance_m2),
        (fa.velocity_mps, fb.velocity_mps),
        (pa, pb),
    ):
        np.testing.assert_allclose(xa, xb, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize("hop", [0, 2])
def test_the_one_mode_fast_path_equals_the_general_step(kind: str, hop: int) -> None:
    """The joint 13-state path of the CV tracker gives the general step's results (1e-9).

    The flight has a 2 s hole (a restart after the gap), batches of 64 windows, overlapping
    windows with ``hop`` 2 (skipped instances), and instances the gate check sends to the general
    path; the bound runs along.
    """
    opts: dict[str, object] = {"n_windows": 220, "seed": 3, "kind": kind}
    if hop:
        opts["hop"] = hop
    sim, batch = _flight(**opts)
    hole = 20 if not hop else 40  # windows: 2 s at hop K = 5, 1.6 s at hop 2 (20 ms a step)
    batch = batch.take(np.r_[0:90, 90 + hole : len(batch)])
    dep = sim.deployment
    prep = prepare(batch, dep, CFG)
    out = []
    for fast in (True, False):
        tr = track.Tracker(dep.positions_m, batch.kind, None, tracker_solver_kwargs(dep, CFG))
        tr.use_fast = fast
        got = []
        for a in range(0, len(batch), 64):
            sl = slice(a, a + 64)
            fx, pcrb = tr.run(
                prep.meas_m[sl],
                prep.var_m2[sl],
                prep.valid[sl],
                batch.t_ns[sl],
                batch.ref[sl],
                None,
                batch.truth_pos_m[sl],
            )
            got.append((fx, pcrb))
        assert bool(tr._fq13) == fast  # noqa: SLF001 - the fast path ran (or did not)
        out.append((tr.counts, got))
    (c_fast, f_fast), (c_slow, f_slow) = out
    assert c_fast == c_slow
    assert c_fast.reinit_gap == 1 and c_fast.gated > 0
    if hop:
        assert c_fast.skipped_instances > 0
    for (fa, pa), (fb, pb) in zip(f_fast, f_slow, strict=True):
        np.testing.assert_array_equal(fa.status, fb.status)
        np.testing.assert_array_equal(fa.n_used, fb.n_used)
        _assert_same_track(fa, pa, fb, pb)


@pytest.mark.parametrize("p", [0.5, 0.9, 0.95, 0.99, 0.997, 0.999, 0.9999, 0.999999])
def test_gate_is_scipy_chi2_quantile_to_the_bit(p: float) -> None:
    """The gate is computed without scipy.stats; it must be SciPy's chi2.ppf(p, 1) exactly."""
    assert track.TrackConfig(gate_probability=p).gate_chi2 == float(chi2.ppf(p, 1))


def test_denoise_does_not_import_scipy_stats() -> None:
    """``scipy.stats`` costs ~0.8 CPU s to import; a denoise of any chain must not pay it."""
    import subprocess
    import sys

    code = (
        "import sys, tdoa_cli.analysis.denoise, tdoa_cli.estimation.track;"
        "print('scipy.stats' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_the_fast_path_gates_an_outlier_itself(kind: str) -> None:
    """A 30 m outlier in one column of some instances is gated inside the fast path.

    Only the start takes the general step; the fixes, covariances, bounds and counts equal the
    general step's (1e-9), and every outlier is counted as gated.
    """
    sim, batch = _flight(n_windows=80, seed=5, kind=kind)
    dep = sim.deployment
    prep = prepare(batch, dep, CFG)
    meas = prep.meas_m.copy()
    hit = np.arange(10, 80, 7)  # windows; their latest instance gets the outlier
    col = (batch.ref[hit] + 1) % meas.shape[2]  # never the RSTD reference
    meas[hit, -1, col] += 30.0
    out = []
    for fast in (True, False):
        tr = track.Tracker(dep.positions_m, batch.kind, None, tracker_solver_kwargs(dep, CFG))
        tr.use_fast = fast
        general = 0
        step = tr._step  # noqa: SLF001 - counted, not changed

        def counted(*a: object, _step: object = step) -> int:
            nonlocal general
            general += 1
            return _step(*a)  # type: ignore[operator,no-any-return]

        tr._step = counted  # type: ignore[method-assign]  # noqa: SLF001
        fx, pcrb = tr.run(
            meas, prep.var_m2, prep.valid, batch.t_ns, batch.ref, None, batch.truth_pos_m
        )
        out.append((tr.counts, fx, pcrb, general))
    (c_fast, f_fast, p_fast, g_fast), (c_slow, f_slow, p_slow, g_slow) = out
    assert c_fast == c_slow
    assert c_fast.gated >= hit.size
    assert g_fast == c_fast.inits == 1
    assert g_slow == c_slow.instances
    np.testing.assert_array_equal(f_fast.n_used, f_slow.n_used)
    assert (f_fast.n_used[hit] < f_fast.n_used.max()).all()
    _assert_same_track(f_fast, p_fast, f_slow, p_slow)


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_the_smoothers_recording_on_the_fast_path_equals_the_general_step(kind: str) -> None:
    """The smoother records through the one-mode fast path: its smoothed fixes, covariances,
    velocities and smoothing bound equal those recorded through the general step (1e-9), over a
    2 s hole (two segments) in batches of 64 windows, and the histories have the same steps."""
    sim, batch = _flight(n_windows=160, seed=4, kind=kind)
    batch = batch.take(np.r_[0:70, 90 : len(batch)])
    dep = sim.deployment
    prep = prepare(batch, dep, CFG)
    out = []
    for fast in (True, False):
        tr = track.Tracker(
            dep.positions_m, batch.kind, None, tracker_solver_kwargs(dep, CFG), record=True
        )
        tr.use_fast = fast
        for a in range(0, len(batch), 64):
            sl = slice(a, a + 64)
            tr.run(
                prep.meas_m[sl],
                prep.var_m2[sl],
                prep.valid[sl],
                batch.t_ns[sl],
                batch.ref[sl],
                None,
                batch.truth_pos_m[sl],
            )
        assert bool(tr._fq13) == fast  # noqa: SLF001 - the fast path ran (or did not)
        assert tr.history is not None and tr.b_history is not None
        steps = (tr.history.t_s, tr.history.segment, tr.window_step, tr.window_bound_step)
        out.append((tr.counts, steps, len(tr.b_history), *track.smoothed_fixes(tr)))
    (c_fast, s_fast, nb_fast, f_fast, p_fast), (c_slow, s_slow, nb_slow, f_slow, p_slow) = out
    assert c_fast == c_slow and c_fast.reinit_gap == 1
    assert s_fast == s_slow and nb_fast == nb_slow
    np.testing.assert_array_equal(f_fast.status, f_slow.status)
    _assert_same_track(f_fast, p_fast, f_slow, p_slow)


def test_the_batched_transitions_are_those_of_transition_bit_for_bit() -> None:
    """``rts_smooth`` builds ``F`` and ``Q`` of all its steps at once (``_transitions``): every
    entry must be the one :func:`track.transition` gives for that step, to the bit. NumPy's
    array square differs from a float's ``pow`` in the last bit for about one step length in
    a thousand, so 20 000 seeded lengths would catch a ``dt_s**2`` of the array."""
    rng = np.random.default_rng(1807)
    dt = np.concatenate([rng.uniform(0.001, 0.5, 20_000), rng.uniform(0.5, 5.0, 200)])
    q = rng.uniform(0.1, 20.0, dt.size)
    f, qm = track._transitions(dt, q)  # noqa: SLF001 - the helper rts_smooth uses
    for i in range(dt.size):
        fi, qi = track.transition(float(dt[i]), float(q[i]))
        assert np.array_equal(f[i], fi) and np.array_equal(qm[i], qi), i


def test_rts_smooth_is_the_step_by_step_smoother_bit_for_bit() -> None:
    """The batched smoother equals the textbook backward recursion written step by step
    (``F``, ``Q`` from :func:`track.transition`, ``C = P_f F^T P_p^-1``), to the bit, with
    segments that are not linked, one PSD per step or one for all, and zero means."""
    rng = np.random.default_rng(1808)
    for trial in range(24):  # about 10 000 linked steps: ~10 with a last-bit dt**2 trap
        s = int(rng.integers(2, 800))
        x = rng.normal(0.0, 50.0, (s, 6)) if trial % 3 else np.zeros((s, 6))
        # covariances of the size of the process noise, so that a last bit of Q shows
        a = rng.normal(size=(s, 6, 6)) * rng.uniform(0.001, 0.3, (s, 1, 1))
        p = a @ a.transpose(0, 2, 1) + 1e-6 * np.eye(6)
        t = np.cumsum(rng.uniform(0.001, 0.5, s))
        seg = np.cumsum(rng.random(s) < 0.05)
        q = rng.uniform(0.1, 20.0, s) if trial % 2 else float(rng.uniform(0.1, 20.0))
        qa = np.broadcast_to(np.asarray(q, dtype=np.float64), (s,))
        xs, ps = x.copy(), p.copy()
        for i in range(s - 2, -1, -1):
            if seg[i] != seg[i + 1]:
                continue
            f, qm = track.transition(float(t[i + 1] - t[i]), float(qa[i]))
            xp = f @ x[i]
            pp = f @ p[i] @ f.T + qm
            c = np.linalg.solve(pp, f @ p[i]).T
            xs[i] = x[i] + c @ (xs[i + 1] - xp)
            pi = p[i] + c @ (ps[i + 1] - pp) @ c.T
            ps[i] = 0.5 * (pi + pi.T)
        got_x, got_p = track.rts_smooth(t, seg, x, p, q)
        assert np.array_equal(got_x, xs), trial
        assert np.array_equal(got_p, ps), trial
