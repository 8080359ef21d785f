"""The pair measurement kind (UWB TDoA2/TDoA3, LMF pair logs): rows (t, anchor A, anchor B,
difference) imported as they are, solved with one independent noise per pair (no reference, no
bias), the pair Fisher information, symmetry (A, B, d) == (B, A, -d), and one-line errors for
bad pair tables. The oracle of the geometry is scipy's least_squares on the pair residuals."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.optimize import least_squares

from tdoa_cli.cli.main import main
from tdoa_cli.errors import TableError
from tdoa_cli.estimation import bounds, solve, window
from tdoa_cli.interop.importer import ImportOptions, import_tables
from tdoa_cli.io.logio import open_input
from tdoa_cli.io.stream import LogSummary, read_segments
from tdoa_cli.model.batch import WindowBatch
from tdoa_cli.model.constants import C_MPS

ROOT = Path(__file__).resolve().parents[1]
PAIRS = ROOT / "sample_logs" / "tables" / "pairs"
# a room-sized site with anchors above and below the receiver (UWB)
ANCHORS_M = np.array(
    [
        [0.0, 0.0, 0.2],
        [10.0, 0.0, 2.5],
        [10.0, 8.0, 0.2],
        [0.0, 8.0, 2.5],
        [5.0, -1.0, 2.6],
        [5.0, 9.0, 0.3],
    ]
)
RING = [(i, (i + 1) % 6) for i in range(6)]  # TDoA2-like
RANDOM = [(0, 2), (4, 1), (5, 3), (2, 4)]  # TDoA3-like, mixed orientation
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 20_000_000


def _diff_m(x: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[:, None] - ANCHORS_M[pa], axis=-1) - np.linalg.norm(
        x[:, None] - ANCHORS_M[pb], axis=-1
    )


def _oracle(y: np.ndarray, pa: np.ndarray, pb: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """scipy least_squares on the pair residuals y_p - (||x - a_A|| - ||x - a_B||)."""

    def res(x: np.ndarray) -> np.ndarray:
        return y - (
            np.linalg.norm(x - ANCHORS_M[pa], axis=1) - np.linalg.norm(x - ANCHORS_M[pb], axis=1)
        )

    return np.asarray(least_squares(res, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14).x)


def _positions(rng: np.random.Generator, b: int) -> np.ndarray:
    return np.column_stack(
        [rng.uniform(1.0, 9.0, b), rng.uniform(1.0, 7.0, b), rng.uniform(0.6, 2.0, b)]
    )


@pytest.mark.parametrize(
    "pairs", [RING, RANDOM, RING[:3] + RANDOM[:2]], ids=["ring", "random", "mixed"]
)
def test_noise_free_pairs_solve_exactly(pairs: list[tuple[int, int]]) -> None:
    rng = np.random.default_rng(3)
    x = _positions(rng, 12)
    pa, pb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    y = _diff_m(x, pa, pb)
    ok = np.ones(y.shape, dtype=bool)
    for method in ("gn", "gd"):
        f = solve.solve(
            ANCHORS_M[pa],
            y,
            np.full(y.shape, 0.01),
            ok,
            kind="pair",
            anchors_b_m=ANCHORS_M[pb],
            method=method,
        )
        assert f.solved.all(), method
        np.testing.assert_allclose(f.position_m, x, atol=1e-5)
        assert (f.n_used == len({a for p in pairs for a in p})).all()


def test_noisy_pairs_match_the_scipy_oracle() -> None:
    rng = np.random.default_rng(5)
    pairs = RING + RANDOM
    pa, pb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    x = _positions(rng, 8)
    sigma = rng.uniform(0.05, 0.3, size=(8, len(pairs)))
    y = _diff_m(x, pa, pb) + rng.normal(0.0, 1.0, size=sigma.shape) * sigma
    f = solve.solve(
        ANCHORS_M[pa], y, sigma**2, np.ones(y.shape, bool), kind="pair", anchors_b_m=ANCHORS_M[pb]
    )
    assert f.solved.all()
    for i in range(8):
        # the weighted problem: scale each residual by 1/sigma
        def res(p: np.ndarray, i: int = i) -> np.ndarray:
            model = np.linalg.norm(p - ANCHORS_M[pa], axis=1) - np.linalg.norm(
                p - ANCHORS_M[pb], axis=1
            )
            return (y[i] - model) / sigma[i]

        want = least_squares(res, x[i], xtol=1e-14, ftol=1e-14, gtol=1e-14).x
        np.testing.assert_allclose(f.position_m[i], want, atol=1e-4)


def test_swapping_a_pair_and_its_sign_changes_nothing() -> None:
    rng = np.random.default_rng(9)
    pairs = RING + RANDOM
    pa, pb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    x = _positions(rng, 6)
    y = _diff_m(x, pa, pb) + rng.normal(0.0, 0.1, size=(6, len(pairs)))
    var = np.full(y.shape, 0.01)
    ok = np.ones(y.shape, bool)
    f1 = solve.solve(ANCHORS_M[pa], y, var, ok, kind="pair", anchors_b_m=ANCHORS_M[pb])
    flip = np.arange(len(pairs)) % 2 == 0
    qa, qb = np.where(flip, pb, pa), np.where(flip, pa, pb)
    f2 = solve.solve(
        ANCHORS_M[qa], np.where(flip, -y, y), var, ok, kind="pair", anchors_b_m=ANCHORS_M[qb]
    )
    np.testing.assert_allclose(f1.position_m, f2.position_m, atol=1e-9)
    j1 = bounds.fisher_snapshot(ANCHORS_M[pa], x, var, ok, kind="pair", anchors_b_m=ANCHORS_M[pb])
    j2 = bounds.fisher_snapshot(ANCHORS_M[qa], x, var, ok, kind="pair", anchors_b_m=ANCHORS_M[qb])
    np.testing.assert_allclose(j1, j2, rtol=1e-12)


def test_pair_fisher_information_is_the_jacobian_outer_product() -> None:
    """J = H^T W H with H the finite-difference Jacobian of the pair model (independent of the
    code's unit vectors)."""
    rng = np.random.default_rng(2)
    pairs = RING + RANDOM
    pa, pb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    x = _positions(rng, 3)
    var = rng.uniform(0.01, 0.2, size=(3, len(pairs)))
    ok = np.ones(var.shape, bool)
    ok[:, 1] = False
    j = bounds.fisher_snapshot(ANCHORS_M[pa], x, var, ok, kind="pair", anchors_b_m=ANCHORS_M[pb])
    h = 1e-6
    for i in range(3):
        jac = np.stack(
            [
                (_diff_m(x[i : i + 1] + h * e, pa, pb) - _diff_m(x[i : i + 1] - h * e, pa, pb))[0]
                / (2 * h)
                for e in np.eye(3)
            ],
            axis=1,
        )
        w = np.where(ok[i], 1.0 / var[i], 0.0)
        np.testing.assert_allclose(j[i], jac.T @ (w[:, None] * jac), rtol=1e-6)


def test_too_few_pairs_or_anchors_are_not_solved() -> None:
    x = np.array([[5.0, 4.0, 1.2]])
    for pairs in ([(0, 1), (2, 3)], [(0, 1), (1, 2), (2, 0)]):  # 2 pairs; 3 anchors only
        pa, pb = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        y = _diff_m(x, pa, pb)
        f = solve.solve(
            ANCHORS_M[pa],
            y,
            np.ones(y.shape),
            np.ones(y.shape, bool),
            kind="pair",
            anchors_b_m=ANCHORS_M[pb],
        )
        assert not f.solved.any()


def test_window_estimator_uses_each_pair_at_its_own_time() -> None:
    """A moving receiver seen by one random pair per instance (TDoA3): the window fit recovers
    the latest position and the velocity exactly from noise-free pairs."""
    rng = np.random.default_rng(4)
    k = 16
    p_last = np.array([5.0, 4.0, 1.3])
    v = np.array([0.6, -0.3, 0.05])
    t = -np.arange(k)[::-1] * 0.05  # [K], latest at 0
    cols = RING + RANDOM
    pa, pb = np.array([p[0] for p in cols]), np.array([p[1] for p in cols])
    y = np.full((1, k, len(cols)), np.nan)
    ok = np.zeros((1, k, len(cols)), bool)
    for kk in range(k):
        c = int(rng.integers(len(cols)))
        pos = p_last + v * t[kk]
        y[0, kk, c] = _diff_m(pos[None], pa[c : c + 1], pb[c : c + 1])[0, 0]
        ok[0, kk, c] = True
    f = window.solve_window(
        ANCHORS_M[pa],
        y,
        np.where(ok, 0.01, np.nan),
        ok,
        t[None],
        kind="pair",
        anchors_b_m=ANCHORS_M[pb],
    )
    assert f.solved.all()
    np.testing.assert_allclose(f.position_m[0], p_last, atol=1e-5)
    assert f.velocity_mps is not None
    np.testing.assert_allclose(f.velocity_mps[0], v, atol=1e-4)


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------
def _write(path: Path, header: list[str], rows: list[list[object]]) -> str:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
    return str(path)


def _deployment(tmp: Path) -> str:
    rows = [[10 + i, *a, 0.02] for i, a in enumerate(ANCHORS_M.tolist())]
    return _write(tmp / "dep.csv", ["dl_prs_id", "e_m", "n_m", "u_m", "periodicity_s"], rows)


def _pair_rows(x: np.ndarray, rounds: list[list[tuple[int, int]]]) -> list[list[object]]:
    """One round per instance (20 ms apart), its rows 1 ms apart, receiver static at x."""
    rows: list[list[object]] = []
    for r, pairs in enumerate(rounds):
        for j, (a, b) in enumerate(pairs):
            d = _diff_m(x[None], np.array([a]), np.array([b]))[0, 0]
            rows.append(
                [T0 + r * PERIOD_NS + j * 1_000_000, 10 + a, 10 + b, repr(float(d) / C_MPS)]
            )
    return rows


def _one_batch(res_batches: list[WindowBatch]) -> WindowBatch:
    assert len(res_batches) == 1
    return res_batches[0]


def test_import_groups_rounds_and_keeps_pairs_that_change_per_row(tmp_path: Path) -> None:
    x = np.array([4.0, 3.0, 1.1])
    rounds = [RING, RANDOM[:1], RANDOM[1:3], RING[:2] + RANDOM[3:]]
    m = _write(
        tmp_path / "m.csv", ["t_ns", "dl_prs_id_a", "dl_prs_id_b", "tdoa_s"], _pair_rows(x, rounds)
    )
    res = import_tables(m, _deployment(tmp_path), options=ImportOptions(window=4))
    b = _one_batch(res.batches)
    assert b.kind == "pair"
    assert res.stats.instances == 4
    # the distinct pairs, stored once with anchor A the lower id
    want = sorted({tuple(sorted(p)) for r in rounds for p in r})
    assert b.pairs == tuple(want)
    assert b.valid.sum(axis=2).tolist() == [[6, 1, 2, 3]]
    np.testing.assert_array_equal(b.t_ns[0], T0 + np.arange(4) * PERIOD_NS)
    # a reversed row is stored as its pair with the opposite sign
    col = want.index((1, 4))  # RANDOM[1] = (4, 1) in round 2
    d14 = _diff_m(x[None], np.array([1]), np.array([4]))[0, 0]
    assert b.value_s[0, 2, col] * C_MPS == pytest.approx(d14, abs=1e-9)


def test_rounds_without_a_stated_period_follow_the_pair_revisit_interval(tmp_path: Path) -> None:
    """No periodicity_s column and no --period-s: the median step between rows (1 ms, the rows
    of one round) is not the round; how often a pair comes back (20 ms) is."""
    x = np.array([4.0, 3.0, 1.1])
    rounds = [RING] * 6
    m = _write(
        tmp_path / "m.csv", ["t_ns", "dl_prs_id_a", "dl_prs_id_b", "tdoa_s"], _pair_rows(x, rounds)
    )
    rows = [[10 + i, *a] for i, a in enumerate(ANCHORS_M.tolist())]
    dep = _write(tmp_path / "dep_np.csv", ["dl_prs_id", "e_m", "n_m", "u_m"], rows)
    res = import_tables(m, dep, options=ImportOptions(window=3))
    assert res.stats.instances == 6  # one instance per round, not one per row
    b = _one_batch(res.batches)
    assert b.valid.sum(axis=2).tolist() == [[len(RING)] * 3] * 2  # back-to-back windows


def test_import_sign_option_and_metres(tmp_path: Path) -> None:
    x = np.array([4.0, 3.0, 1.1])
    rows = _pair_rows(x, [RING, RING])
    a_minus_b = import_tables(
        _write(tmp_path / "a.csv", ["t_ns", "dl_prs_id_a", "dl_prs_id_b", "tdoa_s"], rows),
        _deployment(tmp_path),
        options=ImportOptions(window=2),
    )
    # the same measurements as d_B - d_A in metres, columns named as in UTIL
    util = [[t, a, b, repr(-float(v) * C_MPS)] for t, a, b, v in rows]
    b_minus_a = import_tables(
        _write(tmp_path / "u.csv", ["t_ns", "idA", "idB", "tdoa_meas"], util),
        _deployment(tmp_path),
        options=ImportOptions(
            window=2,
            pair_sign="b-a",
            columns={"dl_prs_id_a": "idA", "dl_prs_id_b": "idB", "tdoa_m": "tdoa_meas"},
        ),
    )
    b1, b2 = _one_batch(a_minus_b.batches), _one_batch(b_minus_a.batches)
    assert b1.pairs == b2.pairs
    np.testing.assert_allclose(b1.value_s, b2.value_s, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize(
    ("row", "expect"),
    [
        (
            [T0, 10, 99, "1e-9"],
            r"m\.csv:3: column 'dl_prs_id_b': anchor 99 is not in the deployment",
        ),
        ([T0, 12, 12, "1e-9"], r"m\.csv:3: column 'dl_prs_id_b': anchor B is anchor A \(12\)"),
        ([T0, 10, 11, "2e-9"], r"m\.csv:3: column 'dl_prs_id_b': pair \(10, 11\) appears twice"),
    ],
)
def test_bad_pair_tables_give_one_line_errors(
    tmp_path: Path, row: list[object], expect: str
) -> None:
    m = _write(
        tmp_path / "m.csv",
        ["t_ns", "dl_prs_id_a", "dl_prs_id_b", "tdoa_s"],
        [[T0, 10, 11, "1e-9"], row],
    )
    with pytest.raises(TableError, match=expect) as info:
        import_tables(m, _deployment(tmp_path), options=ImportOptions(window=1))
    assert "\n" not in str(info.value)
    r = CliRunner().invoke(
        main, ["import", m, "-d", _deployment(tmp_path), "-k", "1", "-o", str(tmp_path / "o.mcap")]
    )
    assert r.exit_code == 1
    assert len(r.stderr.strip().splitlines()) == 1


def _read(path: str) -> list[WindowBatch]:
    with open_input(path) as log:
        summ = LogSummary(log.name)
        return [b for seg in read_segments(log, summary=summ) for b in seg.batches]


def test_example_set_imports_denoises_and_reports(tmp_path: Path) -> None:
    """sample_logs/tables/pairs/ through import, denoise -f ages, the window estimator and
    report: every window solved, the pairs round-trip through the log, and the per-pair range
    error matches the generator's independent noise (0.5 m)."""
    run = CliRunner()
    log, den = str(tmp_path / "p.mcap"), str(tmp_path / "d.mcap")
    r = run.invoke(
        main,
        [
            "import",
            str(PAIRS / "measurements.csv"),
            "-d",
            str(PAIRS / "deployment.csv"),
            "-t",
            str(PAIRS / "truth.csv"),
            "-o",
            log,
        ],
    )
    assert r.exit_code == 0, r.stderr
    batches = _read(log)
    assert {b.kind for b in batches} == {"pair"}
    pairs = batches[0].pairs
    assert pairs is not None and len(pairs) >= 6
    res = import_tables(
        str(PAIRS / "measurements.csv"),
        str(PAIRS / "deployment.csv"),
        truth=str(PAIRS / "truth.csv"),
    )
    np.testing.assert_array_equal(
        np.concatenate([b.value_s for b in batches]),
        np.concatenate([b.value_s for b in res.batches]),
    )
    r = run.invoke(main, ["denoise", log, "-f", "ages", "-o", den])
    assert r.exit_code == 0, r.stderr
    r = run.invoke(main, ["denoise", den, "--estimator", "window", "-o", str(tmp_path / "w.mcap")])
    assert r.exit_code == 0, r.stderr
    r = run.invoke(main, ["report", str(tmp_path / "w.mcap"), "--format", "json"])
    assert r.exit_code == 0, r.stderr
    rows = {row["chain_id"]: row for row in json.loads(r.stdout)["rows"]}
    assert set(rows) == {"latest", "ages", "window-ls"}
    for row in rows.values():
        assert row["solved"] == row["windows"] == 8
        assert row["err_3d_m_mean"] < 5.0  # a 200 m site, 0.5 m pair noise
    r = run.invoke(main, ["report", den, "--by", "gnb", "--format", "json"])
    assert r.exit_code == 0, r.stderr
    g = json.loads(r.stdout)["rows"]
    assert all(row["dl_prs_id"] < row["dl_prs_id_b"] for row in g)
    busiest = max(g, key=lambda row: row["measurements"])
    assert busiest["range_std_m"] == pytest.approx(0.5, rel=0.4)


def test_pair_log_round_trips_through_exported_tables(tmp_path: Path) -> None:
    """import -> export --format tables -> import rebuilds the same pair windows, and a second
    export of the rebuilt log writes the same tables byte for byte."""
    run = CliRunner()
    log, again = str(tmp_path / "p.mcap"), str(tmp_path / "p2.mcap")
    args = ["-d", str(PAIRS / "deployment.csv"), "-t", str(PAIRS / "truth.csv")]
    r = run.invoke(main, ["import", str(PAIRS / "measurements.csv"), *args, "-o", log])
    assert r.exit_code == 0, r.stderr
    tabs = tmp_path / "tabs"
    r = run.invoke(main, ["export", log, "--format", "tables", "-o", str(tabs)])
    assert r.exit_code == 0, r.stderr
    header = (tabs / "measurements.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["t_ns", "dl_prs_id_a", "dl_prs_id_b", "tdoa_s"]
    r = run.invoke(
        main,
        [
            "import",
            str(tabs / "measurements.csv"),
            "-d",
            str(tabs / "deployment.csv"),
            "-t",
            str(tabs / "truth.csv"),
            "-o",
            again,
        ],
    )
    assert r.exit_code == 0, r.stderr
    first, second = _read(log), _read(again)
    assert [len(b) for b in first] == [len(b) for b in second]
    for a, b in zip(first, second, strict=True):
        assert b.kind == "pair"
        assert a.pairs == b.pairs
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.value_s[a.valid], b.value_s[b.valid])
        assert a.truth_pos_m is not None and b.truth_pos_m is not None
        np.testing.assert_allclose(a.truth_pos_m, b.truth_pos_m, rtol=0, atol=1e-9)
    tabs2 = tmp_path / "tabs2"
    r = run.invoke(main, ["export", again, "--format", "tables", "-o", str(tabs2)])
    assert r.exit_code == 0, r.stderr
    for name in ("measurements.csv", "deployment.csv", "truth.csv"):
        assert (tabs / name).read_bytes() == (tabs2 / name).read_bytes(), name


@pytest.mark.parametrize("b", [1, 2, 3, 7])
def test_grid_costs_are_data_cost_of_each_candidate(b: int) -> None:
    """The grid's candidates scored together give each candidate's own ``data_cost``, to the bit."""
    from tdoa_cli.estimation import lsq

    rng = np.random.default_rng(20 + b)
    pa, pb = np.array([i for i, _ in RING]), np.array([j for _, j in RING])
    k = 4
    y = rng.normal(0.0, 3.0, (b, k, pa.size))
    w = np.where(rng.random((b, k, pa.size)) < 0.8, rng.uniform(0.5, 2.0, (b, k, pa.size)), 0.0)
    prob = lsq.make_problem(
        ANCHORS_M[pa], y, w, np.zeros((b, k)), bias=False, anchors_b_m=ANCHORS_M[pb]
    )
    points = rng.normal(0.0, 12.0, (605, b, 3))
    got = lsq.grid_costs(points, prob)
    want = np.stack([lsq.data_cost(points[g], prob)[0] for g in range(points.shape[0])])
    assert got.shape == (605, b)
    assert np.array_equal(got, want)
    # in chunks (several calls) as in one
    small = lsq.grid_costs.__globals__["_GRID_CHUNK_VALUES"]
    try:
        lsq.grid_costs.__globals__["_GRID_CHUNK_VALUES"] = k * pa.size * b * 7
        assert np.array_equal(lsq.grid_costs(points, prob), want)
    finally:
        lsq.grid_costs.__globals__["_GRID_CHUNK_VALUES"] = small
