"""Tests of the A2G DL-TDOA simulator (seeded; statistical checks within sampling error)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import fields, replace
from typing import Any

import numpy as np
import pytest
from scipy import stats

from tdoa_cli.errors import ConfigError
from tdoa_cli.model import lpp
from tdoa_cli.model.batch import WindowBatch, corrected_ranges_m
from tdoa_cli.model.constants import C_MPS
from tdoa_cli.model.quality import measurement_variance_m2, snr_from_rsrp_db
from tdoa_cli.sim import channel
from tdoa_cli.sim.simulator import (
    SCENARIOS,
    SimConfig,
    Simulation,
    config_from_dict,
    scenario_config,
    validate_config,
)

ARRAY_FIELDS = [
    "window_id",
    "t_ns",
    "ref",
    "value_s",
    "valid",
    "snr_db",
    "rsrp_dbm",
    "rsrp_code",
    "tq_value",
    "tq_resolution_m",
    "rstd_code",
    "granularity_k",
    "sfn",
    "slot",
    "truth_pos_m",
    "truth_vel_mps",
    "truth_los",
]


def run(cfg: SimConfig, chunk: int = 4096) -> WindowBatch:
    """All windows of a run in one batch."""
    parts = list(Simulation(cfg).batches(chunk))
    out = parts[0]
    for name in ARRAY_FIELDS:
        setattr(out, name, np.concatenate([getattr(p, name) for p in parts]))
    return out


def true_dist(batch: WindowBatch, sim: Simulation) -> np.ndarray:
    assert batch.truth_pos_m is not None
    diff = batch.truth_pos_m[:, :, None, :] - sim.deployment.positions_m[None, None]
    return np.linalg.norm(diff, axis=-1)


# ---------------------------------------------------------------- configuration


def test_defaults_follow_table_i() -> None:
    c = SimConfig()
    assert (c.n_gnbs, c.radius_m, c.gnb_height_min_m, c.gnb_height_max_m) == (8, 120.0, 0.0, 5.0)
    assert (c.carrier_frequency_hz, c.num_prb, c.subcarrier_spacing_hz) == (3.5e9, 52, 15e3)
    assert (c.periodicity_s, c.tx_power_dbm, c.noise_floor_dbm) == (0.020, 15.0, -91.0)
    assert (c.altitude_m, c.speed_kmh, c.speed_jitter) == (30.0, 90.0, 0.10)
    assert (c.rician_k_min, c.rician_k_max, c.n_paths, c.max_delay_spread_s) == (0.1, 3.0, 4, 2e-7)
    assert (c.k, c.hop, c.effective_hop, c.kind, c.sync_error_s) == (5, None, 5, "toa", 1e-6)
    assert c.prs().bandwidth_hz == pytest.approx(9.36e6)
    validate_config(c)


def test_every_option_is_self_describing() -> None:
    for f in fields(SimConfig):
        meta = f.metadata
        assert meta.get("help"), f.name
        if isinstance(f.default, bool):
            continue
        if isinstance(f.default, str):
            assert f.default in meta["choices"], f.name
        elif "choices" not in meta:
            assert "min" in meta and "max" in meta, f.name
        if f.name.endswith("_m"):
            assert meta["unit"] == "m", f.name
        if f.name.endswith("_s") and not f.name.endswith("_deg_s"):
            assert meta["unit"] == "s", f.name


@pytest.mark.parametrize(
    ("opts", "name"),
    [
        ({"speed_kmh": -1.0}, "speed_kmh"),
        ({"k": 0}, "k"),
        ({"k": 33}, "k"),
        ({"n_gnbs": 3}, "n_gnbs"),
        ({"hop": 6}, "hop"),
        ({"hop": 0}, "hop"),
        ({"kind": "tdoa"}, "kind"),
        ({"granularity_k": 6}, "granularity_k"),
        ({"num_prb": 50}, "num_prb"),
        ({"gnb_height_min_m": 6.0}, "gnb_height_min_m"),
        ({"rician_k_min": 4.0}, "rician_k_min"),
        ({"altitude_m": 1.0}, "altitude_m"),
        ({"subcarrier_spacing_hz": 20e3}, "subcarrier_spacing_hz"),
        ({"n_windows": 2.5}, "n_windows"),
        ({"radius_m": float("nan")}, "radius_m"),
        ({"speed_kmh": 300.0}, "radius_m"),
        ({"rtd": 1}, "rtd"),
        ({"multipath_bias_scale": -0.1}, "multipath_bias_scale"),
        ({"multipath_bias_scale": 10.5}, "multipath_bias_scale"),
        ({"multipath_bias_scale": float("inf")}, "multipath_bias_scale"),
    ],
)
def test_validation_names_the_option(opts: dict[str, object], name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        validate_config(replace(SimConfig(), **opts))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=name):
        Simulation(replace(SimConfig(), **opts))  # type: ignore[arg-type]


def test_validation_message_gives_range() -> None:
    with pytest.raises(ConfigError, match=r"k must be in \[1, 32\], got 0"):
        validate_config(SimConfig(k=0))


def test_config_from_dict_and_scenarios() -> None:
    with pytest.raises(ConfigError, match="unknown simulator option"):
        config_from_dict({"speed": 3})
    with pytest.raises(ConfigError, match="scenario"):
        scenario_config("paper-10m")
    assert set(SCENARIOS) == {"paper-20m-90kmh", "paper-30m-90kmh", "paper-30m-50kmh"}
    for name, over in SCENARIOS.items():
        c = scenario_config(name, n_windows=7)
        assert c.n_windows == 7
        h, v = name.split("-")[1:]
        assert c.altitude_m == float(h.rstrip("m")) == over["altitude_m"]
        assert c.speed_kmh == float(v.removesuffix("kmh")) == over["speed_kmh"]


# ---------------------------------------------------------------- deployment


def test_deployment() -> None:
    cfg = SimConfig(n_gnbs=12, ranging_model="paper", processing_gain_db=7.0)
    sim = Simulation(cfg)
    dep = sim.deployment
    assert dep.n_gnbs == 12
    assert dep.gnb_ids.tolist() == list(range(12))
    assert np.all(np.hypot(dep.positions_m[:, 0], dep.positions_m[:, 1]) <= 120.0)
    assert np.all((dep.positions_m[:, 2] >= 0) & (dep.positions_m[:, 2] <= 5))
    assert dep.ranging.model == "paper"
    assert dep.ranging.processing_gain_db == 7.0
    assert dep.tx_power_dbm == 15.0
    assert dep.noise_floor_dbm == -91.0
    assert dep.origin is not None
    assert dep.origin.latitude_deg == cfg.origin_lat_deg
    assert dep.rtd_offset_s is not None
    assert np.array_equal(dep.rtd_offset_s, sim.true_offset_s)  # residual 0
    assert np.all(dep.rtd_quality_s == 0.0)
    no_rtd = Simulation(replace(cfg, rtd=False)).deployment
    assert no_rtd.rtd_offset_s is None
    assert no_rtd.rtd_quality_s is None
    assert np.array_equal(no_rtd.positions_m, dep.positions_m)


def test_gnbs_uniform_in_disc() -> None:
    pos = Simulation(SimConfig(n_gnbs=256, seed=4)).deployment.positions_m
    r = np.hypot(pos[:, 0], pos[:, 1])
    # uniform in the disc: (r/R)^2 ~ U(0,1); heights ~ U(0,5)
    assert stats.kstest((r / 120.0) ** 2, "uniform").pvalue > 1e-3
    assert stats.kstest(pos[:, 2] / 5.0, "uniform").pvalue > 1e-3


# ---------------------------------------------------------------- determinism, chunking, layout


@pytest.mark.parametrize("kind", ["toa", "rstd"])
def test_deterministic_and_independent_of_chunking(kind: str) -> None:
    cfg = SimConfig(n_windows=1500, hop=3, kind=kind, path_loss="tr36777", nlos_bias_m=1.0)
    a = run(cfg, 4096)
    b = run(cfg, 7)
    c = run(cfg, 1500)
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
        assert np.array_equal(getattr(a, name), getattr(c, name), equal_nan=True), name
    # a shorter run is a prefix of a longer one
    short = run(replace(cfg, n_windows=111), 50)
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(short, name), getattr(a, name)[:111], equal_nan=True)
    other = run(replace(cfg, seed=1))
    assert not np.array_equal(other.value_s, a.value_s)


@pytest.mark.parametrize("kind", ["toa", "rstd"])
@pytest.mark.parametrize(("hop", "every", "chunk"), [(None, 6, 60), (3, 4, 7), (2, 5, 300)])
def test_every_nth_window_equals_taking_them_from_all(
    kind: str, hop: int | None, every: int, chunk: int
) -> None:
    """batches(every=e) gives the windows 0, e, 2e, ... with the arrays of the full run (the
    other occasions are drawn, not computed), back-to-back and overlapping windows, with the
    multipath bias (the delay of the same channels) and blocks of several batches."""
    cfg = SimConfig(
        n_windows=1200, k=6, hop=hop, kind=kind, path_loss="tr36777", multipath_bias_scale=1.0
    )
    sim = Simulation(cfg)
    full = run(cfg, 4096)
    parts = list(sim.batches(chunk, every=every))
    assert all(len(p) > 0 for p in parts) and len(parts) > 1
    want = full.take(np.arange(0, cfg.n_windows, every))
    got = _concat(parts)
    assert got.window_id.tolist() == list(range(0, cfg.n_windows, every))
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
    with pytest.raises(ConfigError, match="every"):
        next(sim.batches(10, every=0))


def _concat(parts: list[WindowBatch]) -> WindowBatch:
    kw = {}
    for f in fields(parts[0]):
        vals = [getattr(p, f.name) for p in parts]
        if isinstance(vals[0], np.ndarray):
            kw[f.name] = np.concatenate(vals, axis=0)
    return replace(parts[0], **kw)


def test_batches_shape_and_order() -> None:
    cfg = SimConfig(n_windows=10, k=4)
    parts = list(Simulation(cfg).batches(chunk_windows=3))
    assert [len(p) for p in parts] == [3, 3, 3, 1]
    assert all(p.shape == (len(p), 4, 8) for p in parts)
    b = run(cfg)
    assert b.window_id.tolist() == list(range(10))
    occ = np.arange(40).reshape(10, 4)
    assert np.array_equal(b.t_ns, cfg.t0_ns + occ * 20_000_000)
    assert np.all(np.diff(b.t_ns.ravel()) > 0)
    sfn, slot = lpp.sfn_slot(b.t_ns, 15e3)
    assert np.array_equal(b.sfn, sfn)
    assert np.array_equal(b.slot, slot)
    with pytest.raises(ConfigError, match="chunk_windows"):
        next(Simulation(cfg).batches(0))


def test_overlapping_windows_share_occasions() -> None:
    b = run(SimConfig(n_windows=50, k=5, hop=2, kind="toa"))
    # window w instance i is occasion 2w + i: window w+1 instance 0 = window w instance 2
    for name in ["value_s", "snr_db", "t_ns", "truth_pos_m", "tq_value", "rsrp_code"]:
        arr = getattr(b, name)
        assert np.array_equal(arr[1:, :3], arr[:-1, 2:]), name


# ---------------------------------------------------------------- flight


def test_flight_speed_altitude_and_continuity() -> None:
    cfg = SimConfig(n_windows=4000, speed_kmh=50.0)
    b = run(cfg)
    assert b.truth_pos_m is not None and b.truth_vel_mps is not None
    pos = b.truth_pos_m.reshape(-1, 3)
    vel = b.truth_vel_mps.reshape(-1, 3)
    assert np.all(pos[:, 2] == 30.0)
    assert np.all(vel[:, 2] == 0.0)
    speed = np.linalg.norm(vel, axis=1)
    v0 = 50 / 3.6
    n = speed.size
    # per-occasion speed: v0 * (1 + 0.1 * N(0,1)), i.i.d.
    assert abs(speed.mean() - v0) < 5 * 0.1 * v0 / math.sqrt(n)
    assert np.std(speed) / v0 == pytest.approx(0.10, rel=0.05)
    # no teleporting: p[i+1] = p[i] + v[i] dt
    assert np.allclose(pos[1:] - pos[:-1], vel[:-1] * 0.020, atol=1e-9)
    # course changes: random walk of 2 deg per occasion outside manoeuvres, <= 45 deg/s * 20 ms
    psi = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    dpsi = np.degrees(np.diff(psi))
    assert np.max(np.abs(dpsi)) < 2.0 * 6
    turning = np.isclose(np.abs(dpsi), 45.0 * 0.020)
    assert 0.05 < turning.mean() < 0.5
    assert np.std(dpsi[~turning]) == pytest.approx(2.0, rel=0.05)
    s = Simulation(cfg).summary()
    assert s["turning_fraction"] == pytest.approx(turning.mean(), abs=0.01)


@pytest.fixture
def without_wideband_gains(monkeypatch: pytest.MonkeyPatch) -> None:
    """:func:`skip_wideband_gains` for the test."""
    skip_wideband_gains(monkeypatch)


def skip_wideband_gains(monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulator with every channel still drawn but no wideband gain or multipath delay
    computed (gain 1, delay 0), as for the occasions that no kept window uses
    (``Simulation.batches(every=...)``): about two thirds of a simulation's cost.

    For the tests of the flight and of the LOS draws over long runs: the positions, velocities,
    LOS states and probabilities come before the gain, from streams of their own, and
    ``rng_fade`` advances as without it, so they are those of the unpatched run to the bit
    (:func:`test_skipping_the_wideband_gains_keeps_the_flight_and_the_los_draws`); only the
    gain's dependants (SNR, sigma, errors) are placeholders, which these tests do not read."""
    real = channel.draw_rician_gain_and_delay

    def draw(rng: np.random.Generator, shape: tuple[int, ...], **kw: Any) -> Any:
        kw["rows"] = np.zeros(shape[:1], dtype=bool)
        return real(rng, shape, **kw)

    monkeypatch.setattr(channel, "draw_rician_gain_and_delay", draw)


def test_skipping_the_wideband_gains_keeps_the_flight_and_the_los_draws(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The premise of :func:`skip_wideband_gains`, on a correlated, shadowed, multipath run
    of three blocks: the flight and LOS arrays are the same bits, the gain's dependants not."""
    cfg = SimConfig(
        n_windows=1000, los_corr_distance_m=10.0, path_loss="tr36777", multipath_bias_scale=1.0,
        multipath_corr_distance_m=5.0, seed=11,
    )
    full = list(Simulation(cfg).occasions())
    skip_wideband_gains(monkeypatch)
    lean = list(Simulation(cfg).occasions())
    assert len(full) == len(lean) == 3
    for a, b in zip(full, lean, strict=True):
        for name in ("t_ns", "pos_m", "vel_mps", "los", "p_los", "dist_m"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert not np.array_equal(a.snr_db, b.snr_db)
        assert not np.array_equal(a.mp_bias_m, b.mp_bias_m)


def summary_watching(sim: Simulation, visit: Callable[[Any], None]) -> dict[str, Any]:
    """``sim.summary()``, with ``visit`` called on each block of occasions of the summary's own
    pass: one pass over a long flight instead of two (a second pass draws the same blocks again;
    the draws' determinism is tested above). Asserts that every occasion was visited."""
    passes = sim.occasions
    n_occ = 0

    def watched() -> Iterator[Any]:
        nonlocal n_occ
        for occ in passes():
            visit(occ)
            n_occ += len(occ)
            yield occ

    sim.occasions = watched  # type: ignore[method-assign]
    try:
        summary = sim.summary()
    finally:
        sim.occasions = passes  # type: ignore[method-assign]
    assert n_occ == sim.config.n_occasions
    return summary


@pytest.mark.slow
@pytest.mark.parametrize(("speed", "radius"), [(90.0, 120.0), (50.0, 120.0), (150.0, 300.0)])
@pytest.mark.usefixtures("without_wideband_gains")  # the flight only: no gains computed
def test_uav_stays_inside_disc(speed: float, radius: float) -> None:
    sim = Simulation(SimConfig(n_windows=30_000, speed_kmh=speed, radius_m=radius, seed=7))
    r_max = 0.0

    def visit(occ: Any) -> None:
        nonlocal r_max
        r_max = max(r_max, float(np.hypot(occ.pos_m[:, 0], occ.pos_m[:, 1]).max()))

    summary = summary_watching(sim, visit)
    assert r_max <= radius
    # and it does explore the disc, not a small core
    assert r_max > 0.8 * radius
    assert summary["max_radius_m"] == pytest.approx(r_max)


def test_hover() -> None:
    b = run(SimConfig(n_windows=20, speed_kmh=0.0))
    assert b.truth_pos_m is not None
    assert np.all(b.truth_pos_m == b.truth_pos_m[0, 0])


# ---------------------------------------------------------------- links and measurements


@pytest.mark.usefixtures("without_wideband_gains")  # the LOS draws only: no gains computed
def test_los_fraction_matches_probability() -> None:
    cfg = SimConfig(n_windows=20_000, los_corr_distance_m=0.0, altitude_m=30.0)
    sim = Simulation(cfg)
    los_sum, p_sum, var_sum, n = 0.0, 0.0, 0.0, 0

    def visit(occ: Any) -> None:
        nonlocal los_sum, p_sum, var_sum, n
        los_sum += occ.los.sum()
        p_sum += occ.p_los.sum()
        var_sum += (occ.p_los * (1 - occ.p_los)).sum()
        n += occ.los.size
        # p_los is the model's probability at the true horizontal distance
        d2 = np.hypot(*(occ.pos_m[:, None, :2] - sim.deployment.positions_m[None, :, :2]).T).T
        assert np.allclose(occ.p_los, channel.los_probability_umi_av(d2, 30.0))

    s = summary_watching(sim, visit)
    assert abs(los_sum - p_sum) < 4 * math.sqrt(var_sum)
    assert s["los_fraction"] == pytest.approx(los_sum / n)
    assert s["los_model"] == "tr36777-umi-av"


@pytest.mark.slow
@pytest.mark.usefixtures("without_wideband_gains")  # the LOS draws only: no gains computed
def test_los_fraction_with_spatial_correlation_and_low_altitude() -> None:
    # correlated LOS states keep the marginal probability (TR 38.901 UMi-SC at 20 m)
    cfg = SimConfig(n_windows=20_000, altitude_m=20.0, n_gnbs=32, seed=3)
    sim = Simulation(cfg)
    s = sim.summary()
    assert s["los_model"] == "tr38901-umi-street-canyon"
    assert s["los_fraction"] == pytest.approx(s["mean_los_probability"], abs=0.03)
    # the two models on one flight: the probabilities need no long run (0.47 apart at 2000
    # windows as at 20 000; the LOS fraction above does)
    short = replace(cfg, n_windows=2000)
    canyon = Simulation(short).summary()
    aerial = Simulation(replace(short, low_altitude_los="aerial")).summary()
    assert canyon["los_model"] == "tr38901-umi-street-canyon"
    assert aerial["los_model"] == "tr36777-umi-av"
    assert aerial["mean_los_probability"] > canyon["mean_los_probability"] + 0.2


@pytest.mark.parametrize("noise_scale", [1.0, 2.0])
def test_range_error_variance_matches_reported_crb(noise_scale: float) -> None:
    cfg = SimConfig(n_windows=3000, noise_scale=noise_scale, rtd_residual_s=0.0)
    sim = Simulation(cfg)
    b = run(cfg)
    var = measurement_variance_m2(b, sim.deployment, "snr")
    err = corrected_ranges_m(b, sim.deployment) - true_dist(b, sim)
    z2 = (err**2 / var).ravel()
    n = z2.size
    # sum z^2 / s^2 ~ chi2(n): mean s^2 within ~5 sigma of the chi2 spread
    ratio = z2.mean() / noise_scale**2
    assert abs(ratio - 1.0) < 5 * math.sqrt(2.0 / n)
    assert stats.kstest((err / np.sqrt(var)).ravel() / noise_scale, "norm").pvalue > 1e-4


def test_snr_variance_source_reproduces_simulator_sigma() -> None:
    cfg = SimConfig(n_windows=200, path_loss="tr36777")
    sim = Simulation(cfg)
    b = run(cfg)
    var = measurement_variance_m2(b, sim.deployment, "snr")
    for occ in sim.occasions():
        sig = occ.sigma_m[: 200 * 5].reshape(200, 5, 8)
        assert np.allclose(np.sqrt(var), sig, rtol=1e-12)
    # timing quality: value x resolution within half a step of sigma
    tq_sigma = lpp.timing_quality_decode(b.tq_value, b.tq_resolution_m)
    assert np.all(np.abs(tq_sigma - np.sqrt(var)) <= b.tq_resolution_m / 2 + 1e-12)
    # RSRP per resource element + noise floor give back the SNR within the 1 dB code step
    snr_r = snr_from_rsrp_db(b.rsrp_dbm, -91.0, 624)
    inside = (b.rsrp_code > 0) & (b.rsrp_code < 126)
    assert np.all(np.abs(snr_r - b.snr_db)[inside] <= 0.5 + 1e-9)


def test_default_sigma_scale_and_snr_variation() -> None:
    s = Simulation(SimConfig(n_windows=2000)).summary()
    # docs/background.md §Ranging accuracy: ~0.5-1 m at typical geometry with 10 dB processing gain
    assert 0.4 < s["median_sigma_d_m"] < 1.2
    assert s["motion_per_occasion_m"] == pytest.approx(0.5, abs=0.01)
    b = run(SimConfig(n_windows=2000))
    # SNR fades from occasion to occasion: per-link std over time of several dB
    per_link_std = b.snr_db.reshape(-1, 8).std(axis=0)
    assert np.all(per_link_std > 1.5)
    paper = Simulation(SimConfig(n_windows=200, ranging_model="paper")).summary()
    assert paper["median_sigma_d_m"] < 0.1  # Eq. 6 literally: centimetres


def test_rtd_correction_gives_true_ranges_plus_noise() -> None:
    cfg = SimConfig(n_windows=400, sync_error_s=1e-6)
    sim = Simulation(cfg)
    b = run(cfg)
    occ = next(iter(sim.occasions()))
    err = occ.err_m[:2000].reshape(400, 5, 8)
    r = corrected_ranges_m(b, sim.deployment)
    assert np.allclose(r - true_dist(b, sim), err, atol=1e-6)
    # without RTD the offsets (hundreds of metres) stay in
    raw = corrected_ranges_m(b, sim.deployment, rtd=False)
    assert np.allclose(raw - r, C_MPS * sim.true_offset_s[None, None, :], atol=1e-6)
    assert np.max(np.abs(raw - r)) > 100.0


def test_rtd_residual_is_a_constant_floor() -> None:
    cfg = SimConfig(n_windows=400, rtd_residual_s=50e-9)
    sim = Simulation(cfg)
    b = run(cfg)
    assert sim.deployment.rtd_offset_s is not None
    resid = C_MPS * (sim.true_offset_s - sim.deployment.rtd_offset_s)
    assert np.all(sim.deployment.rtd_quality_s == 50e-9)
    err = corrected_ranges_m(b, sim.deployment) - true_dist(b, sim)
    occ = next(iter(sim.occasions()))
    assert np.allclose(err - occ.err_m[:2000].reshape(400, 5, 8), resid, atol=1e-6)


@pytest.mark.parametrize("gk", [0, 3, 5])
def test_rstd_windows(gk: int) -> None:
    cfg = SimConfig(n_windows=300, kind="rstd", granularity_k=gk)
    sim = Simulation(cfg)
    b = run(cfg)
    assert b.kind == "rstd"
    ref = b.ref
    assert np.array_equal(ref, np.argmax(b.snr_db.mean(axis=1), axis=1))
    rows = np.arange(300)
    assert np.all(b.value_s[rows, :, ref] == 0.0)
    assert not b.valid[rows, :, ref].any()
    assert np.all(b.rstd_code[rows, :, ref] == -1)
    assert b.valid.sum() == 300 * 5 * 7
    v = b.valid
    assert np.all(b.granularity_k[v] == gk)
    assert np.array_equal(lpp.rstd_decode(b.rstd_code[v], gk), b.value_s[v])
    # corrected values are range differences d_n - d_ref + e_n - e_ref + quantisation
    d = true_dist(b, sim)
    occ = next(iter(sim.occasions()))
    e = occ.err_m[:1500].reshape(300, 5, 8)
    d_ref = np.take_along_axis(d, ref[:, None, None].repeat(5, 1), 2)
    e_ref = np.take_along_axis(e, ref[:, None, None].repeat(5, 1), 2)
    r = corrected_ranges_m(b, sim.deployment)
    q = r - (d - d_ref) - (e - e_ref)
    step_m = lpp.rstd_step_s(gk) * C_MPS
    assert np.all(np.abs(q[v]) <= step_m / 2 + 1e-6)
    # timing quality of an RSTD: sqrt(sigma_n^2 + sigma_ref^2)
    s = occ.sigma_m[:1500].reshape(300, 5, 8)
    s_ref = np.take_along_axis(s, ref[:, None, None].repeat(5, 1), 2)
    tq = lpp.timing_quality_decode(b.tq_value, b.tq_resolution_m)
    assert np.all(np.abs(tq - np.hypot(s, s_ref))[v] <= b.tq_resolution_m[v] / 2 + 1e-12)
    assert np.all(b.tq_value[~v] == -1)


def test_rstd_first_reference_and_truth_los() -> None:
    b = run(SimConfig(n_windows=50, kind="rstd", reference="first"))
    assert np.all(b.ref == 0)
    assert b.truth_los is not None
    assert set(np.unique(b.truth_los).tolist()) <= {0, 1}


def test_nlos_bias_is_positive_on_nlos_links() -> None:
    cfg = SimConfig(n_windows=3000, nlos_bias_m=3.0, altitude_m=20.0, los_corr_distance_m=0.0)
    sim = Simulation(cfg)
    occ = next(iter(sim.occasions()))
    los = occ.los
    # LOS errors are zero-mean; NLOS errors have mean 3 m (exponential bias)
    assert abs(occ.err_m[los].mean()) < 5 * occ.err_m[los].std() / math.sqrt(los.sum())
    nl = occ.err_m[~los]
    assert nl.mean() == pytest.approx(3.0, abs=5 * nl.std() / math.sqrt(nl.size))


def test_tr36777_shadowing_changes_snr_only_through_its_stream() -> None:
    cfg = SimConfig(n_windows=500, path_loss="tr36777")
    a = run(cfg)
    b = run(replace(cfg, shadowing=False))
    assert np.array_equal(a.truth_pos_m, b.truth_pos_m)  # type: ignore[arg-type]
    assert np.array_equal(a.truth_los, b.truth_los)  # type: ignore[arg-type]
    diff = (a.snr_db - b.snr_db).ravel()
    # LOS sigma at 30 m = 5 exp(-0.3) = 3.7 dB, NLOS 8 dB
    assert 3.0 < np.std(diff) < 8.0
    s = Simulation(cfg).summary()
    assert s["path_loss_model"] == "tr36777-umi-av"


def test_convenience_constructors() -> None:
    from tdoa_cli.sim.simulator import option_defaults, simulate

    assert option_defaults()["k"] == 5
    assert option_defaults()["hop"] is None
    a = simulate(n_windows=3, kind="rstd")
    assert a.config.kind == "rstd"
    b = simulate(SimConfig(), n_windows=4)
    assert b.config.n_windows == 4
    with pytest.raises(ConfigError, match="unknown simulator option"):
        simulate(windows=3)
    with pytest.raises(ConfigError, match="k must be"):
        simulate(SimConfig(), k=40)
    assert SimConfig().to_dict()["seed"] == 0


# ---- multipath first-path bias -------------------------------------------------------------


def expected_centroid_delay_s(k_min: float, k_max: float, n_paths: int, tau_max_s: float) -> float:
    """Analytic E[sum_p |c_p|^2 tau_p / (|c_0|^2 + sum_p |c_p|^2)] of the simulator's channel.

    Delays are independent of the amplitudes, so E = (tau_max / 2) E[X / (K + X)] with
    X = sum_p |a_p|^2 ~ Gamma(P, 1/P) and K ~ U(k_min, k_max); the K average is closed-form:
    E_K[X/(K+X)] = X ln((k_max + X)/(k_min + X)) / (k_max - k_min).
    """
    from scipy import integrate

    def inner(x: float) -> float:
        return x * math.log((k_max + x) / (k_min + x)) / (k_max - k_min)

    pdf = stats.gamma(a=n_paths, scale=1.0 / n_paths).pdf
    val, _ = integrate.quad(lambda x: inner(x) * pdf(x), 0.0, np.inf, limit=200)
    return 0.5 * tau_max_s * val


def test_mean_excess_delay_matches_slow_reference() -> None:
    rng = np.random.default_rng(11)
    kf, a, tau = channel.draw_rician_paths(rng, (50,), n_paths=3, max_delay_s=2e-7)
    got = channel.rician_mean_excess_delay_s(kf, a, tau)
    for i in range(50):
        p = [kf[i] / (kf[i] + 1.0)] + [abs(a[i, j]) ** 2 / (kf[i] + 1.0) for j in range(3)]
        t = [0.0] + [tau[i, j] for j in range(3)]
        ref = sum(pj * tj for pj, tj in zip(p, t, strict=True)) / sum(p)
        assert got[i] == pytest.approx(ref, rel=1e-12)
    assert np.all((got >= 0) & (got <= tau.max(axis=1)))
    # pure LOS (no scattered power) and K -> 0 with one path: 0 and that path's delay
    assert channel.rician_mean_excess_delay_s(np.array([2.0]), np.zeros((1, 2)), np.ones((1, 2)))[
        0
    ] == pytest.approx(0.0)
    one = channel.rician_mean_excess_delay_s(np.array([0.0]), np.array([[0.3 + 0.4j]]), [[1e-7]])
    assert one[0] == pytest.approx(1e-7)


def test_gain_and_delay_draws_are_the_gain_draws() -> None:
    g0 = channel.draw_rician_gain(np.random.default_rng(5), (300, 8))
    g1, d1 = channel.draw_rician_gain_and_delay(np.random.default_rng(5), (300, 8))
    assert np.array_equal(g0, g1)
    assert np.all(d1 > 0)
    g2, d2 = channel.draw_rician_gain_and_delay(np.random.default_rng(5), (4,), n_paths=0)
    assert np.array_equal(g2, np.ones(4)) and np.array_equal(d2, np.zeros(4))


def test_multipath_bias_is_exactly_zero_when_off() -> None:
    cfg = SimConfig(n_windows=50)
    assert cfg.multipath_bias_scale == 0.0
    assert cfg.to_dict()["multipath_bias_scale"] == 0.0  # every option is recorded, off ones too
    assert replace(cfg, multipath_bias_scale=1.0).to_dict()["multipath_bias_scale"] == 1.0
    occ = next(iter(Simulation(cfg).occasions()))
    assert np.all(occ.mp_bias_m == 0.0)


def test_multipath_bias_mean_matches_centroid_and_is_hidden_from_reports() -> None:
    base = SimConfig(n_windows=800, seed=3)
    on = replace(base, multipath_bias_scale=1.0)
    sim = Simulation(on)
    a, b = run(base), run(on)
    # the bias is unknown to the UE: SNR, RSRP, timing quality, truth unchanged
    for name in ("snr_db", "rsrp_code", "tq_value", "tq_resolution_m", "truth_pos_m", "truth_los"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    err = (corrected_ranges_m(b, sim.deployment) - true_dist(b, sim)).ravel()
    expected_m = C_MPS * expected_centroid_delay_s(0.1, 3.0, 4, 2e-7)
    assert 5.0 < expected_m < 25.0  # metres at 200 ns, as argued in docs/simulator.md
    se = err.std() / math.sqrt(err.size)
    assert err.mean() == pytest.approx(expected_m, abs=4.0 * se)
    # the added part is the (non-negative) bias itself, linear in the scale
    diff = (b.value_s - a.value_s) * C_MPS
    assert np.all(diff >= -1e-6)
    half = run(replace(base, multipath_bias_scale=0.5))
    assert np.allclose((half.value_s - a.value_s) * C_MPS, 0.5 * diff, atol=1e-6)


def test_multipath_bias_in_rstd_windows() -> None:
    cfg = SimConfig(n_windows=300, kind="rstd", multipath_bias_scale=2.0)
    b = run(cfg)
    ref = run(replace(cfg, multipath_bias_scale=0.0))
    assert np.array_equal(b.ref, ref.ref) and np.array_equal(b.tq_value, ref.tq_value)
    assert not np.array_equal(b.value_s, ref.value_s)


@pytest.mark.parametrize(
    ("n_windows", "hop", "chunk"), [(1, None, 4096), (7, 2, 3), (900, 1, 50), (1300, None, 4096)]
)
def test_a_complete_batch_pass_leaves_the_summary_of_the_summary_pass(
    n_windows: int, hop: int | None, chunk: int
) -> None:
    """The summary a writer gets from its one pass equals, to the bit, the summary pass's."""
    cfg = SimConfig(n_windows=n_windows, hop=hop, seed=n_windows)
    alone = Simulation(cfg).summary()
    sim = Simulation(cfg)
    for _ in sim.batches(chunk):  # not asked for: no summary
        pass
    assert sim._summary is None
    batches = sim.batches(chunk, summarise=True)
    next(batches)
    assert sim._summary is None  # not before the pass is complete
    for _ in batches:
        pass
    assert sim._summary == alone and sim.summary() == alone


def test_a_log_is_written_from_one_simulation_pass(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    from tdoa_cli.io.writelog import simulate_to_log
    from tdoa_cli.sim import simulator

    drawn: list[int] = []
    real = simulator._Generator.block

    def counted(self: Any, *args: Any) -> Any:
        drawn.append(self.next_index)
        return real(self, *args)

    monkeypatch.setattr(simulator._Generator, "block", counted)
    sim = Simulation(SimConfig(n_windows=1000, seed=2))  # 5000 occasions: three blocks
    simulate_to_log(sim, str(tmp_path / "a.mcap"))
    assert drawn == [0, 2048, 4096]
    assert sim.summary()["n_occasions"] == 5000.0 and drawn == [0, 2048, 4096]


def test_first_order_loop_has_the_bits_of_scipy_lfilter() -> None:
    """The simulator's AR(1) loop (used instead of importing scipy.signal in short runs)."""
    from scipy.signal import lfilter

    from tdoa_cli.sim.simulator import _first_order_loop

    rng = np.random.default_rng(20261218)
    for trial in range(120):
        # up to 40 columns: the loop over elements, and over rows (above 16 columns)
        m, c = int(rng.integers(1, 1500)), int(rng.integers(0, 41))
        rho = float(rng.random()) if trial % 5 else float(np.exp(-10.0 * rng.random()))
        b0 = math.sqrt(1.0 - rho * rho) * float(5.0 * rng.random())
        if c == 0:
            x, zi = rng.standard_normal(m), np.array([rho * float(rng.standard_normal())])
            ref = lfilter([b0], [1.0, -rho], x, zi=zi)[0]
        else:
            x, zi = rng.standard_normal((m, c)), (rho * rng.standard_normal(c))[None, :]
            ref = lfilter([b0], [1.0, -rho], x, axis=0, zi=zi)[0]
        got = _first_order_loop(b0, rho, x, zi)
        assert got.shape == ref.shape and got.view(np.int64).tolist() == ref.view(np.int64).tolist()


def test_a_short_simulation_does_not_import_scipy_signal() -> None:
    import subprocess
    import sys

    code = (
        "import sys\nfrom tdoa_cli.sim.simulator import Simulation, SimConfig\n"
        "for b in Simulation(SimConfig(n_windows=300, seed=1)).batches(): pass\n"
        "print('scipy.signal' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "False"
