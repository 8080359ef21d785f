"""Robust estimation (tdoa_cli.estimation.robust): FDE excludes a grossly biased anchor and
recovers the fix, IRLS reduces the error, no outlier gives (almost) no exclusion, the window
estimator, the command line and the estimate message."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from numpy.typing import NDArray

from tdoa_cli.cli import tools
from tdoa_cli.cli.main import main
from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation import robust
from tdoa_cli.estimation.pipeline import PipelineConfig
from tdoa_cli.estimation.solve import solve
from tdoa_cli.estimation.window import solve_window
from tdoa_cli.io.writelog import simulate_to_log
from tdoa_cli.sim.simulator import Simulation, config_from_dict

F = NDArray[np.float64]
N = 8
BAD = 3  # the column of the biased anchor


def geometry(seed: int, b: int) -> tuple[F, F]:
    """8 gNBs spread in bearing at 60-120 m, 0-5 m high; UAVs at 20-30 m within 80 m."""
    rng = np.random.default_rng(seed)
    ang = 2 * np.pi * (np.arange(N) + rng.uniform(-0.3, 0.3, N)) / N
    rad = rng.uniform(60, 120, N)
    a = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 5, N)], axis=1)
    rr = 80 * np.sqrt(rng.uniform(0, 1, b))
    th = rng.uniform(0, 2 * np.pi, b)
    p = np.stack([rr * np.cos(th), rr * np.sin(th), rng.uniform(20, 30, b)], axis=1)
    return a, p


def snapshot(
    kind: str, seed: int, b: int, sigma_m: float, bias_m: float, bad: int = BAD, ref: int = 0
) -> tuple[F, F, F, F, NDArray[np.int64]]:
    """anchors, truth, measurements [B, N], variances [B, N], ref [B]: ranges with white noise
    of sigma_m and ``bias_m`` added to anchor ``bad``'s range (an NLOS excess path)."""
    a, p = geometry(seed, b)
    rng = np.random.default_rng(seed + 1000)
    d = np.linalg.norm(p[:, None, :] - a[None], axis=2) + rng.normal(0, sigma_m, (b, N))
    d[:, bad] += bias_m
    refs = np.full(b, ref, dtype=np.int64)
    y = d - d[np.arange(b), refs][:, None] if kind == "rstd" else d
    return a, p, y, np.full((b, N), sigma_m**2), refs


def err3d(fixes_pos: F, truth: F) -> F:
    """3-D errors, inf where unsolved."""
    e = np.linalg.norm(fixes_pos - truth, axis=1)
    return np.asarray(np.where(np.isfinite(e), e, np.inf))


KW = {"receiver_side": "above"}


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize("bad", [BAD, 0])  # RSTD: 0 is the reference
def test_fde_excludes_exactly_the_biased_anchor_and_recovers_the_fix(kind: str, bad: int) -> None:
    a, p, y, var, ref = snapshot(kind, seed=11, b=300, sigma_m=0.5, bias_m=25.0, bad=bad)
    ok = np.ones_like(y, dtype=bool)
    if kind == "rstd":
        ok[:, 0] = False
    f = robust.robust_solve(a, y, var, ok, kind=kind, robust="fde", ref=ref, **KW)
    assert f.excluded is not None
    want = np.zeros((len(y), N), dtype=bool)
    want[:, bad] = True
    assert (f.excluded == want).all(axis=1).mean() >= 0.99
    # the fix is the plain solver's without that anchor (the oracle: the mask by hand)
    ok2 = ok.copy()
    ok2[:, bad] = False
    if kind == "rstd" and bad == 0:  # re-reference to column 1 to drop the reference
        y2 = y - y[:, [1]]
        ok2 = np.ones_like(ok)
        ok2[:, [0, 1]] = False
        clean = solve(a, y2, var, ok2, kind=kind, ref=np.ones(len(y), dtype=np.int64), **KW)
    else:
        clean = solve(a, y, var, ok2, kind=kind, ref=ref, **KW)
    hit = (f.excluded == want).all(axis=1)
    np.testing.assert_allclose(f.position_m[hit], clean.position_m[hit], atol=1e-3)
    assert (f.n_used[hit] == N - 1).all()
    plain = solve(a, y, var, ok, kind=kind, ref=ref, **KW)
    assert np.median(err3d(f.position_m, p)) < 0.3 * np.median(err3d(plain.position_m, p))


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_irls_reduces_the_error_of_a_biased_anchor(kind: str, loss: str) -> None:
    a, p, y, var, ref = snapshot(kind, seed=12, b=300, sigma_m=0.5, bias_m=15.0)
    ok = np.ones_like(y, dtype=bool)
    plain = solve(a, y, var, ok, kind=kind, ref=ref, **KW)
    f = robust.robust_solve(a, y, var, ok, kind=kind, robust=loss, ref=ref, **KW)
    assert f.excluded is None
    e_plain = np.median(err3d(plain.position_m, p))
    e_rob = np.median(err3d(f.position_m, p))
    assert e_rob < 0.7 * e_plain, (e_rob, e_plain)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_irls_without_outliers_costs_little(loss: str) -> None:
    a, p, y, var, ref = snapshot("toa", seed=13, b=1000, sigma_m=0.5, bias_m=0.0)
    ok = np.ones_like(y, dtype=bool)
    plain = solve(a, y, var, ok, kind="toa", **KW)
    f = robust.robust_solve(a, y, var, ok, kind="toa", robust=loss, **KW)
    rms = lambda q: float(np.sqrt(np.mean(err3d(q, p) ** 2)))  # noqa: E731
    # 95 % efficiency at the normal: the RMS error grows by a few per cent, not more
    assert rms(f.position_m) < 1.15 * rms(plain.position_m)


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize("scale_known", [True, False])
def test_no_outlier_no_exclusion_in_99_percent_of_windows(kind: str, scale_known: bool) -> None:
    a, _p, y, var, ref = snapshot(kind, seed=14, b=2000, sigma_m=0.5, bias_m=0.0)
    if not scale_known:  # a log without quality reports: equal weights of 1 m^2
        var = np.ones_like(var)
    ok = np.ones_like(y, dtype=bool)
    f = robust.robust_solve(
        a, y, var, ok, kind=kind, robust="fde", ref=ref, scale_known=scale_known, **KW
    )
    assert f.excluded is not None
    rate = f.excluded.any(axis=1).mean()
    # P_fa = 1e-3 per window: 2000 windows give ~2 false alarms; 1 % would be 10 sigma away
    assert rate <= 0.01, rate


def test_fde_unknown_scale_still_finds_the_outlier() -> None:
    """Equal weights of 1 m^2 while the noise is 0.3 m: the scale-free test finds a 10 m bias."""
    a, p, y, _var, ref = snapshot("toa", seed=15, b=300, sigma_m=0.3, bias_m=10.0)
    ok = np.ones_like(y, dtype=bool)
    ones = np.ones_like(y)
    f = robust.robust_solve(a, y, ones, ok, kind="toa", robust="fde", scale_known=False, **KW)
    assert f.excluded is not None
    want = np.zeros(N, dtype=bool)
    want[BAD] = True
    assert (f.excluded == want).all(axis=1).mean() >= 0.95
    plain = solve(a, y, ones, ok, kind="toa", **KW)
    assert np.median(err3d(f.position_m, p)) < 0.3 * np.median(err3d(plain.position_m, p))


def test_window_fde_excludes_the_biased_anchor() -> None:
    b, k = 100, 5
    a, p = geometry(16, b)
    rng = np.random.default_rng(17)
    v = np.array([20.0, -5.0, 0.0])
    t = np.tile(np.arange(-(k - 1), 1) * 0.02, (b, 1))
    pos = p[:, None, :] + t[..., None] * v
    d = np.linalg.norm(pos[:, :, None, :] - a[None, None], axis=-1)
    y = d + rng.normal(0, 0.5, d.shape)
    y[:, :, BAD] += 20.0
    var = np.full(y.shape, 0.25)
    ok = np.ones(y.shape, dtype=bool)
    f = robust.robust_solve_window(a, y, var, ok, t, kind="toa", robust="fde", **KW)
    assert f.excluded is not None
    want = np.zeros(N, dtype=bool)
    want[BAD] = True
    assert (f.excluded == want).all(axis=1).mean() >= 0.99
    plain = solve_window(a, y, var, ok, t, kind="toa", **KW)
    assert np.median(err3d(f.position_m, p)) < 0.3 * np.median(err3d(plain.position_m, p))


def test_loss_weights_and_method_check() -> None:
    u = np.array([0.0, 1.0, robust.HUBER_K, 2 * robust.HUBER_K, robust.CAUCHY_C])
    np.testing.assert_allclose(robust.loss_weight("huber", u), [1, 1, 1, 0.5, 1.345 / 2.385])
    np.testing.assert_allclose(
        robust.loss_weight("cauchy", u)[[0, 4]], [1.0, 0.5]
    )  # w(c) = 1/2 by definition
    with pytest.raises(ConfigError, match="robust method must be one of"):
        PipelineConfig(robust="tukey")
    assert tools.ROBUST_METHODS == robust.METHODS  # the command line's NumPy-free copy
    assert "robust" not in PipelineConfig().as_metadata()
    assert PipelineConfig(robust="fde").as_metadata()["robust"] == "fde"


def test_denoise_robust_fde_writes_the_excluded_anchors(tmp_path: Path) -> None:
    cfg = config_from_dict({"n_windows": 80, "nlos_bias_m": 30.0, "seed": 3})
    path = tmp_path / "nlos.mcap"
    simulate_to_log(Simulation(cfg), str(path))
    r = CliRunner().invoke(
        main, ["denoise", str(path), "-f", "latest", "--robust", "fde", "--name", "fde"]
    )
    assert r.exit_code == 0, r.stderr
    schema = json.loads(
        (Path(__file__).parents[1] / "schemas" / "tdoa.PositionEstimate.json").read_text()
    )
    # what jsonschema.validate does for every message, with the schema checked once, not 80 times
    validator_cls = jsonschema.validators.validator_for(schema)
    validator_cls.check_schema(schema)
    validator = validator_cls(schema)
    msgs: dict[str, list[dict[str, object]]] = {}
    meta: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _s, c, m in reader.iter_messages():
            if c.topic.startswith("/tdoa/estimate/"):
                msgs.setdefault(c.topic, []).append(json.loads(m.data))
                if c.topic.endswith("/fde"):
                    meta = dict(c.metadata)
    fde = msgs["/tdoa/estimate/fde"]
    assert meta["robust"] == "fde"
    n_excl = 0
    for m in fde:
        validator.validate(m)
        ex = m["excluded_dl_prs_id"]
        assert isinstance(ex, list) and set(ex) <= set(m["dl_prs_id"])  # type: ignore[arg-type]
        n_excl += bool(ex)
    assert n_excl > 0  # NLOS links with a 30 m mean bias are caught
    assert f"fde 80/80 solved ({n_excl} with an anchor excluded)" in r.stderr
    # the plain baseline tests nothing and says nothing about exclusions
    assert all("excluded_dl_prs_id" not in m for m in msgs["/tdoa/estimate/latest"])
    bad = CliRunner().invoke(main, ["denoise", str(path), "--robust", "tukey"])
    assert bad.exit_code == 2 and "tukey" in bad.stderr
