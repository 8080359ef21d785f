"""Weights without quality reports: detection, constant sigma, and the ``log`` estimate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import toy_batch, toy_deployment

from tdoa_cli.cli import registry
from tdoa_cli.cli.main import main
from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation.pipeline import BASELINE, PipelineConfig, prepare, run_chain
from tdoa_cli.model import quality
from tdoa_cli.model.constants import C_MPS

FLIGHT = Path("/work/shared/data/uwb-twr-flight")


def _no_reports(batch):  # type: ignore[no-untyped-def]
    batch.snr_db = np.full(batch.shape, np.nan)
    batch.tq_value = np.full(batch.shape, -1, dtype=np.int64)
    batch.tq_resolution_m = np.full(batch.shape, np.nan)
    return batch


def _denoise_meta(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        got = [dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "tdoa.denoise"]
    assert len(got) == 1
    return got[0]


def test_registry_copy_of_weight_sources() -> None:
    assert registry.WEIGHT_SOURCES == quality.WEIGHT_SOURCES


def test_missing_reports_are_stated_not_hidden() -> None:
    dep = toy_deployment()
    batch = _no_reports(toy_batch(dep, b=8))
    cfg = PipelineConfig(variance_source="snr", no_report_weights="constant")
    prep = prepare(batch, dep, cfg)
    assert prep.weights_used == "constant 1 m^2 (no snr quality reports)"
    assert np.allclose(prep.var_m2[prep.valid], 1.0)
    # the default for a TOA log without reports: each anchor's sigma from the log's residuals
    prep = prepare(batch, dep, PipelineConfig(variance_source="snr"))
    assert prep.weights_used == "log (no snr quality reports)"
    assert prep.sigma_by_gnb_m is not None and np.isfinite(prep.sigma_by_gnb_m).all()
    with_reports = prepare(toy_batch(dep, b=8), dep, PipelineConfig(variance_source="snr"))
    assert with_reports.weights_used == "snr"


def test_sigma_m_gives_constant_weights_and_overrides() -> None:
    dep = toy_deployment()
    batch = toy_batch(dep, b=8)
    cfg = PipelineConfig(variance_source="snr", sigma_m=0.1)
    prep = prepare(batch, dep, cfg)
    assert np.allclose(prep.var_m2[prep.valid], 0.01)
    assert prep.weights_used == "constant 0.01 m^2"
    meta = cfg.as_metadata()
    assert meta["variance_source"] == "constant" and meta["sigma_m"] == "0.1"
    assert "sigma_m" not in PipelineConfig().as_metadata()
    rstd = prepare(toy_batch(dep, b=8, kind="rstd"), dep, cfg)
    assert np.allclose(rstd.filt_var_m2[rstd.valid], 0.02)
    with pytest.raises(ConfigError, match="sigma"):
        PipelineConfig(sigma_m=-1.0)
    with pytest.raises(ConfigError, match="log"):
        PipelineConfig(variance_source="log", sigma_m=0.1)


def test_robust_sigma_ignores_outliers_and_bias() -> None:
    rng = np.random.default_rng(11)
    r = rng.normal(0.0, 0.3, (4000, 2)) + np.array([0.0, 0.5])
    r[:200, 0] = 50.0  # 5 % wild
    sigma, count = quality.robust_sigma_per_gnb_m(r, np.ones_like(r, dtype=bool))
    assert np.all(np.abs(sigma / 0.3 - 1.0) < 0.1)
    assert count.tolist() == [4000, 4000]
    few = np.ones((4000, 2), dtype=bool)
    few[5:, 1] = False
    sigma, _ = quality.robust_sigma_per_gnb_m(r, few)
    assert sigma[1] == sigma[0]  # too few residuals: the others' median


def test_log_weights_recover_per_anchor_sigma_toy() -> None:
    """Equal white noise of 0.3 m on 6 anchors: each estimate within 15 % (without the
    degrees-of-freedom correction the residuals of 6 ranges and 3 unknowns would say about
    0.3 x sqrt(3/6) = 0.21 m)."""
    dep = toy_deployment(n=6, rtd=False)
    batch = _no_reports(toy_batch(dep, b=600, k=5))
    true = np.full(6, 0.3)
    rng = np.random.default_rng(3)
    batch.value_s = batch.value_s + rng.normal(0, 1, batch.value_s.shape) * true / C_MPS
    prep = prepare(batch, dep, PipelineConfig(variance_source="log"))
    assert prep.weights_used == "log"
    assert prep.sigma_by_gnb_m is not None
    ratio = prep.sigma_by_gnb_m / true
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
    expect = np.broadcast_to(prep.sigma_by_gnb_m**2, batch.shape)
    assert np.allclose(prep.var_m2[prep.valid], expect[prep.valid])


def test_log_weights_agree_with_simulator_sigma() -> None:
    """Seeded simulation (SNR varies along the flight): each gNB's estimate within a factor 1.4
    of the RMS of the simulator's true sigma of that gNB, and the noisiest gNB is found."""
    from tdoa_cli.sim.simulator import simulate

    sim = simulate(n_windows=800, k=4, n_gnbs=6, seed=5, kind="toa")
    dep = sim.deployment
    (batch,) = list(sim.batches(4096))
    true_var = quality.measurement_variance_m2(batch, dep, "snr")
    true = np.sqrt(np.nanmean(np.where(batch.valid, true_var, np.nan), axis=(0, 1)))
    prep = prepare(batch, dep, PipelineConfig(variance_source="log"))
    assert prep.sigma_by_gnb_m is not None
    ratio = prep.sigma_by_gnb_m / true
    assert np.all((ratio > 1 / 1.4) & (ratio < 1.4)), ratio
    assert np.argmax(prep.sigma_by_gnb_m) == np.argmax(true)


def test_log_weights_refuse_rstd() -> None:
    dep = toy_deployment()
    with pytest.raises(ConfigError, match="TOA"):
        prepare(toy_batch(dep, b=8, kind="rstd"), dep, PipelineConfig(variance_source="log"))


def test_denoise_warns_and_records_weight_source(tmp_path: Path) -> None:
    from tdoa_cli.analysis import denoise as dn
    from tdoa_cli.io.logio import OutputLog
    from tdoa_cli.io.writelog import write_log

    dep = toy_deployment()
    src = tmp_path / "noq.mcap"
    with OutputLog(str(src)) as out:
        write_log(out, dep, [_no_reports(toy_batch(dep, b=30, sigma_m=0.2))])
        out.commit()
    out = tmp_path / "out.mcap"
    opts = dn.plan(
        dn.DenoiseRequest(filters=("latest",), chain_name="f", no_report_weights="constant")
    )
    res = dn.denoise(str(src), str(out), opts)
    assert any("no snr quality reports" in n for n in res.notes())
    meta = _denoise_meta(out)
    assert meta["variance_source"] == "snr"
    assert meta["no_report_weights"] == "constant"
    assert meta["variance_source_used"] == "constant 1 m^2 (no snr quality reports)"
    res = dn.denoise(
        str(src),
        str(tmp_path / "log.mcap"),
        dn.plan(dn.DenoiseRequest(filters=("latest",), chain_name="f", variance_source="log")),
    )
    meta = _denoise_meta(tmp_path / "log.mcap")
    assert "variance_source_used" not in meta
    ids = [int(kv.split("=")[0]) for kv in meta["variance_sigma_m_by_gnb"].split(",")]
    assert ids == dep.gnb_ids.tolist()


@pytest.mark.skipif(not FLIGHT.is_dir(), reason="real UWB flight not available")
def test_real_flight_log_weights_beat_equal_weights(tmp_path: Path) -> None:
    """The real UWB flight (no quality reports): `latest` with log weights has a smaller median
    3-D error than with the equal weights the tool falls back to."""
    from tdoa_cli.io.logio import open_input
    from tdoa_cli.io.stream import read_segments

    mcap = tmp_path / "twr.mcap"
    # in this process: the point is the imported log, not the command's process
    res = CliRunner().invoke(
        main,
        [
            *("-q", "import", str(FLIGHT / "measurements.csv")),
            *("-d", str(FLIGHT / "deployment.csv"), "-t", str(FLIGHT / "truth.csv")),
            *("-o", str(mcap)),
        ],
    )
    assert res.exit_code == 0, res.output
    med = {}
    with open_input(str(mcap)) as log:
        for seg in read_segments(log, batch_windows=4096):
            assert seg.deployment is not None
            (batch,) = seg.batches
            for src in ("constant", "log"):
                cfg = PipelineConfig(variance_source=src)
                prep = prepare(batch, seg.deployment, cfg)
                res = run_chain(batch, seg.deployment, BASELINE, cfg, prep)
                assert res.errors is not None
                med[src] = float(np.nanmedian(res.errors["err_3d_m"][res.fixes.solved]))
            assert prep.weights_used == "log"
    assert med["log"] < 0.8 * med["constant"], med
