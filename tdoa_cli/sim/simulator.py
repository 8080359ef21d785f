"""The A2G DL-TDOA simulator: deployment, UAV flight, per-occasion links, measurement windows.

A :class:`Simulation` built from a :class:`SimConfig` yields :class:`~tdoa_cli.model.batch.WindowBatch`
chunks in time order, exactly what the MCAP reader would produce from a log of the same run. The
model, every formula and every default are documented in ``docs/simulator.md``; in short:

* gNBs uniform in a disc of radius R, heights U(h_min, h_max) (paper Table I).
* The UAV flies at near-constant velocity at a fixed altitude (speed jitter per occasion, a
  random-walk course) and turns back towards the centre at a bounded turn rate near the edge.
* Per PRS occasion and link: LOS state (spatially consistent), path loss, shadowing, Rician
  wideband fading -> link SNR -> ranging sigma from :func:`tdoa_cli.model.quality.crb_range_var_m2`
  -> Gaussian ranging error (+ optional NLOS bias, + optional multipath first-path bias) -> TOA = d/c + gNB offset + error/c.
* RSTD windows: per-window reference, LPP-coded at granularity k and decoded.

Randomness: one :class:`numpy.random.SeedSequence` per seed, spawned into independent streams per
purpose; occasions are generated in fixed blocks of :data:`BLOCK_OCCASIONS`, so the arrays do not
depend on ``chunk_windows`` and a shorter run is a prefix of a longer one with the same options.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from dataclasses import MISSING, dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.model import lpp
from tdoa_cli.model.batch import Deployment, Origin, RangingModel, WindowBatch
from tdoa_cli.model.constants import C_MPS
from tdoa_cli.model.quality import crb_range_var_m2
from tdoa_cli.sim import channel
from tdoa_cli.sim.config import CHANNEL_PAIRS, SCENARIOS, SimConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "BLOCK_OCCASIONS",
    "SCENARIOS",
    "SimConfig",
    "Simulation",
    "config_from_dict",
    "option_defaults",
    "scenario_config",
    "simulate",
    "validate_config",
]


#: element steps of :func:`_first_order_loop` a process runs before it imports ``scipy.signal``
#: (about 0.7 s of loop at 0.14 us a step, against the import's 1 s; the two give the same
#: bits). A worker of the default ``tdoa evaluate`` runs about 2.5 million.
LOOP_BUDGET_STEPS = 5_000_000
#: element steps this process ran through the loop so far
_LOOP_STEPS = [0]


def _lfilter(b0: float, rho: float, x: FloatArray, zi: ArrayLike) -> FloatArray:
    """Filter ``x`` along axis 0 with ``y[n] = rho y[n-1] + b0 x[n]``, the state ``zi`` given.

    This is ``scipy.signal.lfilter([b0], [1, -rho], x, axis=0, zi=zi)[0]``. A process that
    simulates little (a short ``tdoa simulate``, a test) runs it as the loop of
    :func:`_first_order_loop`, which gives the same bits, instead of importing ``scipy.signal``,
    which costs about a second of CPU (it loads ``scipy.stats``, ``scipy.interpolate`` and
    rewrites hundreds of docstrings); past :data:`LOOP_BUDGET_STEPS` element steps, or once
    ``scipy.signal`` is loaded anyway, it calls scipy. A process that only configures studies
    (the parent of ``tdoa evaluate``'s worker processes) never simulates and pays neither.
    """
    x = np.asarray(x, dtype=np.float64)
    if "scipy.signal" not in sys.modules and _LOOP_STEPS[0] + x.size <= LOOP_BUDGET_STEPS:
        _LOOP_STEPS[0] += x.size
        return _first_order_loop(b0, rho, x, zi)
    from scipy.signal import lfilter as _scipy_lfilter

    y, _ = _scipy_lfilter([b0], [1.0, -rho], x, axis=0, zi=np.asarray(zi, dtype=np.float64))
    return np.asarray(y, dtype=np.float64)


def _first_order_loop(b0: float, rho: float, x: FloatArray, zi: ArrayLike) -> FloatArray:
    """Return ``lfilter([b0], [1, -rho], x, axis=0, zi=zi)[0]`` computed as scipy does.

    scipy's direct form II transposed of order one is ``y[n] = z + b0 x[n]``, ``z = 0 x[n] -
    (-rho) y[n]``; in IEEE arithmetic the second is ``rho y[n]`` exactly (but for the sign of
    an exact zero), so each column is that loop on Python floats (doubles, no fused
    multiply-add), and the result has scipy's bits (``tests/test_simulate.py`` checks it
    against scipy on random filters, states and shapes). More than :data:`_ROW_LOOP_COLUMNS`
    columns (the LOS and shadowing states of many gNBs, the multipath states of every link and
    path) run as one loop over the rows instead, each step two NumPy operations on a row: the
    same additions and products on every element, in the same order (so the same bits), at
    about 2 ms per 1000 rows whatever the width, against 0.13 us per element for the loop on
    floats.
    """
    bx = b0 * x
    if bx.ndim > 1 and bx.size > _ROW_LOOP_COLUMNS * bx.shape[0]:
        rows = bx.reshape(bx.shape[0], -1)
        out = np.empty_like(rows)
        zs = np.array(zi, dtype=np.float64).reshape(-1)
        add, mul = np.add, np.multiply
        for xn, yn in zip(rows, out, strict=True):
            add(zs, xn, out=yn)  # y[n] = z + b0 x[n]
            mul(yn, rho, out=zs)  # z = rho y[n]
        return out.reshape(bx.shape)
    if bx.ndim == 1:
        cols = [bx.tolist()]
        state = [float(np.asarray(zi, dtype=np.float64).reshape(-1)[0])]
    else:
        cols = bx.reshape(bx.shape[0], -1).T.tolist()
        state = np.asarray(zi, dtype=np.float64).reshape(-1).tolist()
    for col, z0 in zip(cols, state, strict=True):
        z = z0
        for n, v in enumerate(col):
            z = z + v
            col[n] = z
            z = rho * z
    y = np.array(cols, dtype=np.float64).T
    return np.ascontiguousarray(y.reshape(bx.shape))


#: columns above which :func:`_first_order_loop` loops over rows (NumPy) instead of elements
_ROW_LOOP_COLUMNS = 16


def _ndtr(z: FloatArray) -> FloatArray:
    """Return :func:`scipy.special.ndtr` (the standard normal CDF), imported on first use.

    Like :func:`_lfilter`: ``scipy.special`` takes about half a second to import.
    """
    from scipy.special import ndtr

    return np.asarray(ndtr(z), dtype=np.float64)


#: Occasions generated per internal block (fixed: results never depend on the caller's chunking).
BLOCK_OCCASIONS = 2048
#: Course offset (rad) of a turn-back manoeuvre around the direction to the centre: U(-45°, 45°).
TURN_OFFSET_RAD = math.radians(45.0)
#: Time constant (s) of the speed hold of the ``ou`` motion model: the autopilot pulls the speed
#: back to the nominal one (docs/simulator.md §Flight).
SPEED_HOLD_TIME_S = 5.0


def _turn_radius_m(cfg: SimConfig) -> float:
    """Conservative turning radius: speed at +2 jitter sigma over the turn rate."""
    v_max = cfg.speed_mps * (1.0 + 2.0 * cfg.speed_jitter)
    return v_max / math.radians(cfg.max_turn_rate_deg_s)


def _turn_start_radius_m(cfg: SimConfig) -> float:
    """Radius beyond which an outbound UAV starts its turn-back manoeuvre.

    The manoeuvre turns towards the side of the centre, so the turning circle's centre lies within
    ``sqrt(R_t^2 + rho^2)`` of the origin and the flight stays within ``sqrt(R_t^2 + rho^2) + rho``
    whatever the turn angle; two (fast) steps of margin for the step that crosses R_t.
    """
    rho = _turn_radius_m(cfg)
    step = 2.0 * cfg.speed_mps * (1.0 + 3.0 * cfg.speed_jitter) * cfg.periodicity_s
    inner = (cfg.radius_m - step - rho) ** 2 - rho**2
    return math.sqrt(inner) if inner > 0 and cfg.radius_m - step - rho > 0 else -math.inf


def validate_config(cfg: SimConfig) -> None:
    """Raise :class:`ConfigError` naming the first option outside its allowed range."""
    for f in fields(cfg):
        val = getattr(cfg, f.name)
        meta = f.metadata
        if val is None:
            if f.default is None:
                continue
            raise ConfigError(f"{f.name} must be set, got None", option=f.name)
        if isinstance(f.default, bool):
            if not isinstance(val, bool | np.bool_):
                raise ConfigError(f"{f.name} must be true or false, got {val!r}", option=f.name)
            continue
        if "choices" in meta:
            if val not in meta["choices"]:
                allowed = ", ".join(str(c) for c in meta["choices"])
                raise ConfigError(f"{f.name} must be one of {allowed}, got {val!r}", option=f.name)
            continue
        if isinstance(f.default, int) or f.name == "hop":
            if isinstance(val, bool) or not isinstance(val, int | np.integer):
                raise ConfigError(f"{f.name} must be an integer, got {val!r}", option=f.name)
        elif isinstance(f.default, float):
            if isinstance(val, bool) or not isinstance(val, int | float | np.number):
                raise ConfigError(f"{f.name} must be a number, got {val!r}", option=f.name)
            if not math.isfinite(float(val)):
                raise ConfigError(f"{f.name} must be finite, got {val!r}", option=f.name)
        lo, hi = meta.get("min"), meta.get("max")
        if (lo is not None and val < lo) or (hi is not None and val > hi):
            raise ConfigError(f"{f.name} must be in [{lo}, {hi}], got {val!r}", option=f.name)
    if cfg.hop is not None and cfg.hop > cfg.k:
        raise ConfigError(f"hop must be in 1..k (= {cfg.k}), got {cfg.hop}", option="hop")
    if (cfg.num_prb - 24) % 4:
        raise ConfigError(
            f"num_prb must be 24 + 4 m (24, 28, ..., 272), got {cfg.num_prb}", option="num_prb"
        )
    if cfg.gnb_height_min_m > cfg.gnb_height_max_m:
        raise ConfigError(
            f"gnb_height_min_m must be <= gnb_height_max_m ({cfg.gnb_height_max_m}), "
            f"got {cfg.gnb_height_min_m}",
            option="gnb_height_min_m",
        )
    if cfg.rician_k_min > cfg.rician_k_max:
        raise ConfigError(
            f"rician_k_min must be <= rician_k_max ({cfg.rician_k_max}), got {cfg.rician_k_min}",
            option="rician_k_min",
        )
    if cfg.flight == "uniform-disc" and cfg.effective_hop != cfg.k:
        raise ConfigError(
            f"flight uniform-disc flies one segment per window and needs hop = k (= {cfg.k}), "
            f"got hop = {cfg.hop}",
            option="hop",
        )
    if abs(cfg.periodicity_s * 1e9 - cfg.periodicity_ns) > 1e-3:
        raise ConfigError(
            f"periodicity_s must be a whole number of ns, got {cfg.periodicity_s}",
            option="periodicity_s",
        )
    if (
        cfg.flight == "turn-back"
        and cfg.speed_mps > 0
        and _turn_start_radius_m(cfg) < 0.25 * cfg.radius_m
    ):
        raise ConfigError(
            f"radius_m must be larger for speed_kmh={cfg.speed_kmh} at "
            f"max_turn_rate_deg_s={cfg.max_turn_rate_deg_s}: the turn-back circle (radius "
            f"{_turn_radius_m(cfg):.1f} m) does not fit; got radius_m={cfg.radius_m} "
            "(raise radius_m or max_turn_rate_deg_s, or lower speed_kmh)",
            option="radius_m",
        )


def config_from_dict(options: dict[str, Any], *, scenario: str | None = None) -> SimConfig:
    """Build a validated :class:`SimConfig` from a scenario preset (optional) and overrides.

    Raises
    ------
    ConfigError
        An unknown key (strict configuration), an unknown scenario or an invalid value.
    """
    base: dict[str, Any] = {}
    if scenario is not None:
        if scenario not in SCENARIOS:
            raise ConfigError(f"scenario must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
        base.update(SCENARIOS[scenario])
    names = {f.name for f in fields(SimConfig)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(f"unknown simulator option(s): {', '.join(unknown)}")
    base.update(options)
    preset = base.get("channel")
    if preset in CHANNEL_PAIRS:
        for key, want in zip(("path_loss", "low_altitude_los"), CHANNEL_PAIRS[preset], strict=True):
            if key in options and options[key] is not None and options[key] != want:
                raise ConfigError(
                    f"channel {preset} sets {key} = {want}; got {key} = {options[key]} "
                    "(give the preset or the two options, not both)",
                    option="channel",
                )
    cfg = SimConfig(**base)
    validate_config(cfg)
    return cfg


def scenario_config(name: str, **overrides: Any) -> SimConfig:
    """Return the paper scenario ``name`` (a key of :data:`SCENARIOS`) with option overrides."""
    return config_from_dict(overrides, scenario=name)


def option_defaults() -> dict[str, Any]:
    """Default value of every option (for help texts)."""
    out: dict[str, Any] = {}
    for f in fields(SimConfig):
        out[f.name] = None if f.default is MISSING else f.default
    return out


# --------------------------------------------------------------------------------------------
# occasion generation


@dataclass
class _Occasions:
    """Per-occasion arrays of a contiguous occasion range ``[start, start + M)``."""

    start: int
    t_ns: IntArray  # [M]
    pos_m: FloatArray  # [M, 3]
    vel_mps: FloatArray  # [M, 3]
    los: BoolArray  # [M, N]
    p_los: FloatArray  # [M, N]
    snr_db: FloatArray  # [M, N]
    rsrp_code: IntArray  # [M, N]
    sigma_m: FloatArray  # [M, N] predicted (reported) ranging std
    toa_s: FloatArray  # [M, N]
    dist_m: FloatArray  # [M, N] true 3D distance
    err_m: FloatArray  # [M, N] ranging error incl. NLOS and multipath bias
    mp_bias_m: FloatArray  # [M, N] multipath first-path bias (0 when off)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def slice(self, a: int, b: int) -> _Occasions:
        """Occasions with absolute indices [a, b)."""
        i, j = a - self.start, b - self.start
        kw: dict[str, Any] = {"start": a}
        for f in fields(self):
            if f.name != "start":
                kw[f.name] = getattr(self, f.name)[i:j]
        return _Occasions(**kw)

    @staticmethod
    def concat(parts: list[_Occasions]) -> _Occasions:
        if len(parts) == 1:
            return parts[0]
        kw: dict[str, Any] = {"start": parts[0].start}
        for f in fields(_Occasions):
            if f.name != "start":
                kw[f.name] = np.concatenate([getattr(p, f.name) for p in parts], axis=0)
        return _Occasions(**kw)


def _ar1_coefficient(step_m: float, corr_distance_m: float) -> float:
    """AR(1) correlation between consecutive occasions ``exp(-step / d_corr)`` (0: independent)."""
    if corr_distance_m <= 0:
        return 0.0
    return math.exp(-step_m / corr_distance_m)


class _Generator:
    """Stateful block generator of occasions (one pass of a run)."""

    def __init__(self, cfg: SimConfig, gnb_pos_m: FloatArray, offset_true_s: FloatArray) -> None:
        self.cfg = cfg
        self.gnb = gnb_pos_m
        self.offset = offset_true_s
        n = gnb_pos_m.shape[0]
        ss = np.random.SeedSequence(cfg.seed).spawn(10)
        # streams 0, 1 are used by Simulation (deployment, synchronisation)
        self.rng_flight = np.random.default_rng(ss[2])
        self.flight_seq = ss[2]
        self.rng_turn = np.random.default_rng(ss[3])
        self.rng_los = np.random.default_rng(ss[4])
        self.rng_sf = np.random.default_rng(ss[5])
        self.rng_fade = np.random.default_rng(ss[6])
        self.rng_noise = np.random.default_rng(ss[7])
        self.rng_bias = np.random.default_rng(ss[8])
        self.dt = cfg.periodicity_s
        self.v0 = cfg.speed_mps
        self.r_turn = _turn_start_radius_m(cfg) if self.v0 > 0 else math.inf
        self.omega = math.radians(cfg.max_turn_rate_deg_s)
        init = self.rng_flight.random(3)
        r0 = (
            0.5 * max(self.r_turn, 0.0) * math.sqrt(init[0])
            if self.v0 > 0
            else 0.5 * cfg.radius_m * math.sqrt(init[0])
        )
        a0 = 2 * math.pi * init[1]
        self.x = r0 * math.cos(a0)
        self.y = r0 * math.sin(a0)
        self.psi = 2 * math.pi * init[2]
        self.pending = np.zeros(0)  # heading increments of a manoeuvre running into the next block
        self.search_from = 0
        step = self.v0 * self.dt
        self.rho_los = _ar1_coefficient(step, cfg.los_corr_distance_m)
        self.rho_sf = _ar1_coefficient(step, cfg.shadow_corr_distance_m)
        self.z_los: FloatArray = np.asarray(self.rng_los.standard_normal((n,)))
        self.z_sf: FloatArray = np.asarray(self.rng_sf.standard_normal((n,)))
        # OU motion state: along/cross-track acceleration (m/s^2) and speed (m/s)
        self.acc = np.zeros(2)
        if cfg.motion == "ou":  # start in the stationary distribution
            self.acc = np.clip(
                cfg.accel_sigma_mps2 * self.rng_flight.standard_normal(2),
                -cfg.max_accel_mps2,
                cfg.max_accel_mps2,
            )
        self.speed = self.v0
        # correlated multipath large-scale parameters: Gaussian copula states [N, 1 + P]
        self.rho_mp = _ar1_coefficient(step, cfg.multipath_corr_distance_m)
        self.z_mp: FloatArray | None = None
        # UE clock: offset at occasion 0 (s), frequency error (s/s); stream 9
        self.rng_clock = np.random.default_rng(ss[9])
        self.clock_on = cfg.ue_clock_offset_s > 0 or cfg.ue_clock_drift_ppm > 0
        self.clock_on = self.clock_on or cfg.ue_clock_jitter_s > 0
        g = self.rng_clock.standard_normal(2) if self.clock_on else np.zeros(2)
        self.clock0_s = cfg.ue_clock_offset_s * float(g[0])
        self.clock_drift = cfg.ue_clock_drift_ppm * 1e-6 * float(g[1])
        self.next_index = 0
        self.sc_prs = lpp.slots_per_frame(cfg.subcarrier_spacing_hz)  # validates the SCS
        prs = cfg.prs()
        self.bandwidth_hz = prs.bandwidth_hz
        self.num_sc = prs.num_subcarriers // prs.comb_size
        self.sc_spacing = cfg.subcarrier_spacing_hz * prs.comb_size
        self.re_db = 10.0 * math.log10(prs.num_subcarriers)

    # flight ------------------------------------------------------------------------------
    def _ou_motion(
        self, noise: FloatArray, acc0: FloatArray, speed0: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
        """Draw course increments (rad) and speeds (m/s) of the ``ou`` motion model.

        The model is in docs/simulator.md §Flight. Over ``len(noise)`` occasions from the state
        ``acc0`` (along/cross-track acceleration, m/s^2) and ``speed0`` (m/s): per axis a_{i+1} = phi a_i +
        sigma sqrt(1 - phi^2) xi_i, clipped to +-max_accel; speed s_{i+1} = s_i + a_t,i dt -
        (s_i - v0) dt / tau_s, clipped to v0 (1 +- 3 speed_jitter); course step a_n,i dt / s_i.
        Returns ``(dpsi, speed, next acc, next speed)``.
        """
        cfg, dt = self.cfg, self.dt
        phi = math.exp(-dt / cfg.accel_time_constant_s)
        gain = cfg.accel_sigma_mps2 * math.sqrt(1.0 - phi * phi)
        acc = _lfilter(gain, phi, noise, (phi * acc0)[None, :])
        acc = np.asarray(acc, dtype=np.float64)
        acc = np.concatenate([acc0[None, :], acc[:-1]], axis=0)  # a_0 is the state
        acc = np.clip(acc, -cfg.max_accel_mps2, cfg.max_accel_mps2)
        lam = dt / SPEED_HOLD_TIME_S
        lo = self.v0 * max(1.0 - 3.0 * cfg.speed_jitter, 0.0)
        hi = self.v0 * (1.0 + 3.0 * cfg.speed_jitter)
        drive = acc[:, 0] * dt + lam * self.v0
        sp = _lfilter(1.0, 1.0 - lam, drive, [(1.0 - lam) * speed0])
        sp = np.clip(np.concatenate([[speed0], np.asarray(sp)[:-1]]), lo, hi)
        nxt_speed = float(np.clip((1.0 - lam) * sp[-1] + lam * self.v0 + acc[-1, 0] * dt, lo, hi))
        nxt_acc = np.clip(phi * acc[-1] + gain * noise[-1], -cfg.max_accel_mps2, cfg.max_accel_mps2)
        dpsi = acc[:, 1] * dt / np.maximum(sp, 1.0)
        return np.asarray(dpsi, dtype=np.float64), sp, nxt_acc, nxt_speed

    def _motion(self, noise: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Course increments (rad) and speeds (m/s) of one block of the continuous flight."""
        cfg = self.cfg
        if cfg.motion == "ou":
            dpsi, speed, self.acc, self.speed = self._ou_motion(noise, self.acc, self.speed)
            return dpsi, speed
        dpsi = math.radians(cfg.heading_jitter_deg) * noise[:, 0]
        speed = self.v0 * np.maximum(1.0 + cfg.speed_jitter * noise[:, 1], 0.0)
        return dpsi, speed

    def _segment(self, seg: int) -> tuple[FloatArray, FloatArray]:
        """Draw occasions ``seg k .. seg k + k - 1`` of the ``uniform-disc`` flight.

        They form a straight (jittered) segment with its own random stream (a child of the flight stream), its course
        uniform and its latest occasion uniform in the disc.
        """
        cfg, dt, k = self.cfg, self.dt, self.cfg.k
        parent = self.flight_seq
        rng = np.random.default_rng(
            np.random.SeedSequence(parent.entropy, spawn_key=(*parent.spawn_key, seg))
        )
        u = rng.random(3)
        noise = rng.standard_normal((k, 2))
        if cfg.motion == "ou":
            acc0 = np.clip(
                cfg.accel_sigma_mps2 * rng.standard_normal(2),
                -cfg.max_accel_mps2,
                cfg.max_accel_mps2,
            )
            dpsi, speed, _, _ = self._ou_motion(noise, acc0, self.v0)
        else:
            dpsi = math.radians(cfg.heading_jitter_deg) * noise[:, 0]
            speed = self.v0 * np.maximum(1.0 + cfg.speed_jitter * noise[:, 1], 0.0)
        psi = 2 * math.pi * u[2] + np.cumsum(dpsi) - dpsi[0]
        vx, vy = speed * np.cos(psi), speed * np.sin(psi)
        x = np.concatenate([[0.0], np.cumsum(vx * dt)[:-1]])
        y = np.concatenate([[0.0], np.cumsum(vy * dt)[:-1]])
        r, ang = cfg.radius_m * math.sqrt(u[0]), 2 * math.pi * u[1]
        x = x - x[-1] + r * math.cos(ang)
        y = y - y[-1] + r * math.sin(ang)
        pos = np.stack([x, y, np.full(k, cfg.altitude_m)], axis=1)
        vel = np.stack([vx, vy, np.zeros(k)], axis=1)
        return pos, vel

    def _segments(self, start: int, m: int) -> tuple[FloatArray, FloatArray]:
        """Occasions ``[start, start + m)`` of the ``uniform-disc`` flight."""
        k = self.cfg.k
        first, last = start // k, (start + m - 1) // k
        parts = [self._segment(s) for s in range(first, last + 1)]
        pos = np.concatenate([p for p, _ in parts])[start - first * k :][:m]
        vel = np.concatenate([v for _, v in parts])[start - first * k :][:m]
        return pos, vel

    def _flight(self, m: int) -> tuple[FloatArray, FloatArray]:
        cfg, dt = self.cfg, self.dt
        noise = self.rng_flight.standard_normal((m, 2))
        dpsi, speed = self._motion(noise)
        steer = np.zeros(m)
        n_pend = min(self.pending.shape[0], m)
        steer[:n_pend] = self.pending[:n_pend]
        dpsi[:n_pend] = 0.0  # course noise is suspended during a manoeuvre
        pending = self.pending[n_pend:]
        search_from = self.search_from
        while True:
            psi = self.psi + np.cumsum(dpsi + steer)
            vx = speed * np.cos(psi)
            vy = speed * np.sin(psi)
            x = self.x + np.concatenate([[0.0], np.cumsum(vx * dt)[:-1]])
            y = self.y + np.concatenate([[0.0], np.cumsum(vy * dt)[:-1]])
            if self.v0 <= 0 or search_from >= m:
                break
            out = (x * x + y * y > self.r_turn**2) & (x * vx + y * vy > 0)
            out[:search_from] = False
            if not out.any():
                break
            j = int(np.argmax(out))
            target = math.atan2(-y[j], -x[j]) + self.rng_turn.uniform(
                -TURN_OFFSET_RAD, TURN_OFFSET_RAD
            )
            # turn towards the side of the centre (keeps the turning circle inside the disc)
            left = vy[j] * x[j] - vx[j] * y[j] > 0
            two_pi = 2 * math.pi
            delta = (target - psi[j]) % two_pi if left else -((psi[j] - target) % two_pi)
            full = self.omega * dt
            n_full = int(abs(delta) // full)
            incs = np.full(n_full, math.copysign(full, delta))
            rest = delta - float(np.sum(incs))
            if abs(rest) > 1e-12 or n_full == 0:
                incs = np.append(incs, rest)
            a = j + 1
            b = min(a + incs.shape[0], m)
            steer[a:b] = incs[: b - a]
            dpsi[a:b] = 0.0
            pending = incs[b - a :]
            search_from = a + incs.shape[0]
        self.psi = float(psi[-1])
        self.x = float(x[-1] + vx[-1] * dt)
        self.y = float(y[-1] + vy[-1] * dt)
        self.pending = pending
        self.search_from = max(search_from - m, 0)
        pos = np.stack([x, y, np.full(m, cfg.altitude_m)], axis=1)
        vel = np.stack([vx, vy, np.zeros(m)], axis=1)
        return pos, vel

    def _ar1(
        self, rng: np.random.Generator, rho: float, state: FloatArray, m: int
    ) -> tuple[FloatArray, FloatArray]:
        eps = rng.standard_normal((m, state.shape[0]))
        if rho == 0.0:
            return eps, eps[-1]
        z = _lfilter(math.sqrt(1.0 - rho * rho), rho, eps, (rho * state)[None, :])
        return z, z[-1]

    def block(self, need: BoolArray | None = None) -> _Occasions:
        """Return the next :data:`BLOCK_OCCASIONS` occasions.

        ``need`` ``[BLOCK_OCCASIONS]``: the occasions whose measurements will be used (None:
        all). Every random number is drawn for every occasion either way, so the streams and
        the needed occasions' values do not depend on it; the wideband fading gain and the
        multipath delay of the others are not computed (gain 1, delay 0: their measurements
        are placeholders, never to be used).
        """
        cfg, m = self.cfg, BLOCK_OCCASIONS
        start = self.next_index
        self.next_index += m
        t_ns = cfg.t0_ns + (start + np.arange(m, dtype=np.int64)) * cfg.periodicity_ns
        if cfg.flight == "uniform-disc":
            pos, vel = self._segments(start, m)
        else:
            pos, vel = self._flight(m)
        diff = pos[:, None, :] - self.gnb[None, :, :]
        d2 = np.hypot(diff[..., 0], diff[..., 1])
        d3 = np.sqrt(d2 * d2 + diff[..., 2] ** 2)
        h = cfg.altitude_m
        p_los = channel.los_probability(d2, h, low_altitude_los=cfg.low_altitude_los)
        z_los, self.z_los = self._ar1(self.rng_los, self.rho_los, self.z_los, m)
        los = _ndtr(z_los) < p_los
        fc = cfg.carrier_frequency_hz
        if cfg.path_loss == "paper":
            pl = channel.path_loss_paper_db(d3, h, p_los, fc_hz=fc)
        else:
            h_bs = np.broadcast_to(self.gnb[None, :, 2], d2.shape)
            pl = channel.path_loss_tr36777_db(
                d2, d3, h_bs, h, los, fc_hz=fc, low_altitude_los=cfg.low_altitude_los
            )
            if cfg.shadowing:
                z_sf, self.z_sf = self._ar1(self.rng_sf, self.rho_sf, self.z_sf, m)
                sig = channel.shadow_fading_sigma_db(h, los, low_altitude_los=cfg.low_altitude_los)
                pl = pl + sig * z_sf
        # large-scale multipath parameters correlated along the flight: Gaussian copula of an
        # AR(1) per link and parameter (K-factor, each path delay); amplitudes stay independent
        uniforms = None
        if self.rho_mp > 0:
            if self.z_mp is None:
                self.z_mp = np.asarray(
                    self.rng_fade.standard_normal((d2.shape[1] * (1 + cfg.n_paths),))
                )
            z_mp, self.z_mp = self._ar1(self.rng_fade, self.rho_mp, self.z_mp, m)
            uniforms = np.minimum(_ndtr(z_mp), np.nextafter(1.0, 0.0)).reshape(
                (*d2.shape, 1 + cfg.n_paths)
            )
        # the multipath bias uses the same drawn paths as the gain (no extra draws)
        gain, excess_delay_s = channel.draw_rician_gain_and_delay(
            self.rng_fade,
            d2.shape,
            k_min=cfg.rician_k_min,
            k_max=cfg.rician_k_max,
            n_paths=cfg.n_paths,
            max_delay_s=cfg.max_delay_spread_s,
            num_subcarriers=self.num_sc,
            spacing_hz=self.sc_spacing,
            with_delay=cfg.multipath_bias_scale > 0,
            uniforms=uniforms,
            rows=need,
        )
        rx_dbm = cfg.tx_power_dbm - pl + 10.0 * np.log10(np.maximum(gain, 1e-30))
        snr_db = rx_dbm - cfg.noise_floor_dbm
        var = crb_range_var_m2(
            snr_db,
            self.bandwidth_hz,
            model=cfg.ranging_model,
            processing_gain_db=cfg.processing_gain_db,
        )
        sigma = np.sqrt(var)
        err = sigma * cfg.noise_scale * self.rng_noise.standard_normal(d2.shape)
        if cfg.nlos_bias_m > 0:
            bias = self.rng_bias.exponential(cfg.nlos_bias_m, d2.shape)
            err = err + np.where(los, 0.0, bias)
        # multipath first-path bias: unknown to the UE, so not in sigma / timing quality / SNR
        mp_bias = cfg.multipath_bias_scale * C_MPS * excess_delay_s
        if cfg.multipath_bias_scale > 0:
            err = err + mp_bias
        toa = d3 / C_MPS + self.offset[None, :] + err / C_MPS
        if self.clock_on:  # UE clock bias, common to every gNB of an occasion
            t_s = (start + np.arange(m)) * cfg.periodicity_s
            clock = self.clock0_s + self.clock_drift * t_s
            if cfg.ue_clock_jitter_s > 0:
                clock = clock + cfg.ue_clock_jitter_s * self.rng_clock.standard_normal(m)
            toa = toa + clock[:, None]
        rsrp_code = lpp.rsrp_encode(rx_dbm - self.re_db)
        return _Occasions(
            start=start,
            t_ns=t_ns,
            pos_m=pos,
            vel_mps=vel,
            los=np.asarray(los, dtype=bool),
            p_los=p_los,
            snr_db=snr_db,
            rsrp_code=rsrp_code,
            sigma_m=sigma,
            toa_s=toa,
            dist_m=d3,
            err_m=err,
            mp_bias_m=mp_bias,
        )


def _needed(starts: IntArray, k: int, block_start: int) -> BoolArray:
    """Return which occasions of the block at ``block_start`` lie in a window of ``starts``.

    ``starts`` are the first occasions of the kept windows (sorted), each ``k`` occasions long;
    the result is ``[BLOCK_OCCASIONS]``.
    """
    m = BLOCK_OCCASIONS
    # only the windows that overlap the block (``starts`` is sorted)
    i0, i1 = np.searchsorted(starts, [block_start - k + 1, block_start + m])
    near = starts[i0:i1]
    lo = np.clip(near - block_start, 0, m)
    hi = np.clip(near + k - block_start, 0, m)
    delta = np.zeros(m + 1, dtype=np.int64)
    np.add.at(delta, lo, 1)
    np.add.at(delta, hi, -1)
    return np.asarray(np.cumsum(delta[:m]) > 0, dtype=bool)


# --------------------------------------------------------------------------------------------
# the simulation


class Simulation:
    """A simulated flight and its measurement windows, fully determined by a :class:`SimConfig`.

    Attributes
    ----------
    config : SimConfig
        The validated options.
    deployment : Deployment
        The :class:`~tdoa_cli.model.batch.Deployment` the LMF knows (gNB IDs 0..N-1, positions,
        PRS config, RTD offsets = true offsets + residual error when ``rtd`` else None, tx power,
        noise floor, origin, the ranging model used).
    true_offset_s : FloatArray
        ``[N]`` the true per-gNB transmit-time offsets (s).
    """

    def __init__(self, config: SimConfig) -> None:
        validate_config(config)
        self.config = config
        cfg = config
        ss = np.random.SeedSequence(cfg.seed).spawn(10)
        rng_dep = np.random.default_rng(ss[0])
        rng_sync = np.random.default_rng(ss[1])
        n = cfg.n_gnbs
        u = rng_dep.random((n, 3))
        r = cfg.radius_m * np.sqrt(u[:, 0])
        a = 2.0 * np.pi * u[:, 1]
        hgt = cfg.gnb_height_min_m + (cfg.gnb_height_max_m - cfg.gnb_height_min_m) * u[:, 2]
        self.gnb_positions_m: FloatArray = np.stack([r * np.cos(a), r * np.sin(a), hgt], axis=1)
        g = rng_sync.standard_normal((2, n))
        self.true_offset_s: FloatArray = cfg.sync_error_s * g[0]
        rtd_off = self.true_offset_s + cfg.rtd_residual_s * g[1] if cfg.rtd else None
        rtd_q = np.full(n, cfg.rtd_residual_s) if cfg.rtd else None
        self.deployment = Deployment(
            gnb_ids=np.arange(n, dtype=np.int64),
            positions_m=self.gnb_positions_m.copy(),
            prs=cfg.prs(),
            rtd_offset_s=rtd_off,
            rtd_quality_s=rtd_q,
            pci=None,
            tx_power_dbm=cfg.tx_power_dbm,
            noise_floor_dbm=cfg.noise_floor_dbm,
            origin=Origin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_height_m),
            ranging=RangingModel(
                model="paper" if cfg.ranging_model == "paper" else "textbook",
                processing_gain_db=cfg.processing_gain_db,
            ),
            # the UAV flies at a constant altitude: above every gNB when higher than the highest
            receiver_side="above"
            if cfg.altitude_m > float(self.gnb_positions_m[:, 2].max())
            else "either",
        )
        self._summary: dict[str, float | str] | None = None

    @property
    def n_windows(self) -> int:
        """Number of windows of the run."""
        return self.config.n_windows

    def _new_generator(self) -> _Generator:
        return _Generator(self.config, self.gnb_positions_m, self.true_offset_s)

    def occasions(self) -> Iterator[_Occasions]:
        """Per-occasion arrays of the run in blocks (internal; last block truncated)."""
        gen = self._new_generator()
        total = self.config.n_occasions
        while gen.next_index < total:
            blk = gen.block()
            yield blk if blk.start + len(blk) <= total else blk.slice(blk.start, total)

    def batches(
        self, chunk_windows: int = 4096, *, every: int = 1, summarise: bool = False
    ) -> Iterator[WindowBatch]:
        """Yield the run's windows in time order, ``chunk_windows`` windows per batch.

        The last batch may be shorter. Memory is bounded by the chunk size; the arrays do not depend on it.
        Each call starts a fresh, identical pass. With ``summarise``, a complete pass of every
        window (``every`` 1) also leaves :meth:`summary` computed, so a log's writer simulates
        the run once, not twice (off by default: about 9 % of the occasions' cost, which a
        study's deployments do not need).

        ``every`` > 1 yields only the first window of every ``every`` (windows ``0, every,
        2 every, ...``; ``chunk_windows`` still counts all windows, so a batch holds
        ``chunk_windows / every`` of them when ``every`` divides ``chunk_windows``): the
        same arrays as taking those windows from the full batches, at less cost, since the
        occasions no kept window uses are simulated for their random draws only
        (:meth:`_Generator.block`).
        """
        for name, val in (("chunk_windows", chunk_windows), ("every", every)):
            if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {val!r}")
        cfg = self.config
        hop, k, e = cfg.effective_hop, cfg.k, int(every)
        gen = self._new_generator()
        cache: list[_Occasions] = []
        kept_starts = np.arange(0, cfg.n_windows, e, dtype=np.int64) * hop
        total = cfg.n_occasions
        # the summary comes with a complete pass (the blocks of :meth:`occasions`, in order);
        # a pass with every > 1 leaves the unused occasions' channel uncomputed
        acc = _RunSummary(cfg) if summarise and self._summary is None and e == 1 else None
        for w0 in range(0, cfg.n_windows, int(chunk_windows)):
            w1 = min(w0 + int(chunk_windows), cfg.n_windows)
            w = np.arange(-(-w0 // e) * e, w1, e, dtype=np.int64)
            if w.size == 0:
                continue
            a, b = int(w[0]) * hop, int(w[-1]) * hop + k
            while not cache or cache[-1].start + len(cache[-1]) < b:
                need = None if e == 1 else _needed(kept_starts, k, gen.next_index)
                blk = gen.block(need)
                cache.append(blk)
                if acc is not None:
                    acc.add(blk if blk.start + len(blk) <= total else blk.slice(blk.start, total))
            cache = [c for c in cache if c.start + len(c) > a]
            occ = _Occasions.concat(cache).slice(a, b)
            yield self._assemble(occ, w)
        if acc is not None and self._summary is None:
            self._summary = acc.result(self.true_offset_s)

    def _assemble(self, occ: _Occasions, w: IntArray) -> WindowBatch:
        """Return the windows ``w`` (indices, ``[B]``) from the occasions ``occ`` that hold them."""
        cfg = self.config
        hop, k, n = cfg.effective_hop, cfg.k, cfg.n_gnbs
        idx = (w * hop - occ.start)[:, None] + np.arange(k)[None, :]  # [B, K]
        bsz = w.shape[0]
        batch = WindowBatch.empty(bsz, k, n, kind="toa" if cfg.kind == "toa" else "rstd")
        batch.window_id = w
        batch.t_ns = occ.t_ns[idx]
        sfn, slot = lpp.sfn_slot(batch.t_ns, cfg.subcarrier_spacing_hz)
        batch.sfn, batch.slot = sfn, slot
        snr = occ.snr_db[idx]
        batch.snr_db = snr
        code = occ.rsrp_code[idx]
        batch.rsrp_code = code
        batch.rsrp_dbm = lpp.rsrp_decode(code)
        sigma = occ.sigma_m[idx]
        toa = occ.toa_s[idx]
        batch.truth_pos_m = occ.pos_m[idx]
        batch.truth_vel_mps = occ.vel_mps[idx]
        batch.truth_los = occ.los[idx].astype(np.int8)
        if cfg.kind == "toa":
            batch.ref = np.zeros(bsz, dtype=np.int64)
            batch.value_s = toa
            batch.valid = np.ones((bsz, k, n), dtype=bool)
            batch.tq_value, batch.tq_resolution_m = lpp.timing_quality_encode(sigma)
            return batch
        if cfg.reference == "strongest":
            ref = np.argmax(snr.mean(axis=1), axis=1).astype(np.int64)
        else:
            ref = np.zeros(bsz, dtype=np.int64)
        batch.ref = ref
        is_ref = np.arange(n)[None, None, :] == ref[:, None, None]  # [B, 1, N]
        is_ref = np.broadcast_to(is_ref, (bsz, k, n))
        toa_ref = np.take_along_axis(toa, ref[:, None, None].repeat(k, axis=1), axis=2)
        sig_ref = np.take_along_axis(sigma, ref[:, None, None].repeat(k, axis=1), axis=2)
        gk = cfg.granularity_k
        rcode = lpp.rstd_encode(toa - toa_ref, gk)
        value = lpp.rstd_decode(rcode, gk)
        batch.rstd_code = np.where(is_ref, -1, rcode)
        batch.value_s = np.where(is_ref, 0.0, value)
        batch.valid = ~is_ref
        batch.granularity_k = np.where(is_ref, -1, gk).astype(np.int64)
        tq_v, tq_r = lpp.timing_quality_encode(np.sqrt(sigma**2 + sig_ref**2))
        batch.tq_value = np.where(is_ref, -1, tq_v)
        batch.tq_resolution_m = np.where(is_ref, np.nan, tq_r)
        return batch

    def summary(self) -> dict[str, float | str]:
        """Run statistics for the log's metadata (cached).

        Computed by a full :meth:`batches` pass as a by-product, else by one extra pass over
        the occasions; both see the same occasions in the same order, so the values are the
        same to the bit.

        Keys: ``channel_model`` (the path-loss + LOS pair, :attr:`SimConfig.channel_model`),
        ``los_model`` (LOS model at this altitude), ``path_loss_model``, ``n_occasions``,
        ``n_windows``, ``duration_s``, ``los_fraction``, ``mean_los_probability``,
        ``median_sigma_d_m`` (predicted ranging std, per link and occasion; histogram median,
        0.1 % resolution), ``median_snr_db``, ``mean_speed_mps``, ``motion_per_occasion_m``
        (mean distance flown between occasions), ``max_radius_m`` (largest horizontal distance
        from the centre), ``mean_radius_m`` (its mean over the occasions), ``accel_rms_mps2``
        (RMS horizontal acceleration between consecutive occasions, turn-backs included),
        ``turn_start_radius_m``, ``turning_fraction`` (share of occasion steps
        flown in a turn-back manoeuvre), ``sync_offset_rms_s``.
        """
        if self._summary is None:
            acc = _RunSummary(self.config)
            for occ in self.occasions():
                acc.add(occ)
            self._summary = acc.result(self.true_offset_s)
        return dict(self._summary)


def _hist_median(hist: IntArray, edges: FloatArray) -> float:
    c = np.cumsum(hist)
    i = int(np.searchsorted(c, c[-1] / 2.0))
    return float(0.5 * (edges[i] + edges[i + 1]))


class _RunSummary:
    """The statistics of :meth:`Simulation.summary`, accumulated block by block in time order."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        self.edges_sig = np.linspace(-4.0, 4.0, 8001)  # log10(sigma / m)
        self.edges_snr = np.linspace(-100.0, 150.0, 25001)
        self.h_sig = np.zeros(self.edges_sig.shape[0] - 1, dtype=np.int64)
        self.h_snr = np.zeros(self.edges_snr.shape[0] - 1, dtype=np.int64)
        self.n_links = 0
        self.n_los = 0
        self.sum_p = 0.0
        self.sum_speed = 0.0
        self.n_occ = 0
        self.max_r = 0.0
        self.n_turn = 0
        self.sum_r = 0.0
        self.sum_a2 = 0.0
        self.n_a = 0
        self.prev_vel: FloatArray | None = None
        self.turn_step = math.radians(cfg.max_turn_rate_deg_s) * cfg.periodicity_s
        self.prev_psi: float | None = None

    def add(self, occ: _Occasions) -> None:
        """Count the next block of occasions (blocks must come in order, without gaps)."""
        cfg = self.cfg
        psi = np.arctan2(occ.vel_mps[:, 1], occ.vel_mps[:, 0])
        if self.prev_psi is not None:
            psi = np.concatenate([[self.prev_psi], psi])
        dpsi = np.abs((np.diff(psi) + math.pi) % (2 * math.pi) - math.pi)
        self.n_turn += int(np.sum(np.abs(dpsi - self.turn_step) < 1e-9))
        self.prev_psi = float(psi[-1])
        self.n_links += occ.los.size
        self.n_los += int(occ.los.sum())
        self.sum_p += float(occ.p_los.sum())
        self.h_sig += np.histogram(np.clip(np.log10(occ.sigma_m), -4.0, 4.0), self.edges_sig)[0]
        self.h_snr += np.histogram(np.clip(occ.snr_db, -100.0, 150.0), self.edges_snr)[0]
        self.sum_speed += float(np.linalg.norm(occ.vel_mps, axis=1).sum())
        self.n_occ += len(occ)
        radius = np.hypot(occ.pos_m[:, 0], occ.pos_m[:, 1])
        self.max_r = max(self.max_r, float(radius.max()))
        self.sum_r += float(radius.sum())
        prev_vel = self.prev_vel
        vel = occ.vel_mps if prev_vel is None else np.concatenate([prev_vel, occ.vel_mps])
        acc = np.diff(vel, axis=0) / cfg.periodicity_s
        if cfg.flight == "uniform-disc":  # no acceleration across segment boundaries
            idx = occ.start - (prev_vel is not None) + np.arange(1, vel.shape[0])
            acc = acc[idx % cfg.k != 0]
        self.sum_a2 += float(np.sum(acc**2))
        self.n_a += acc.shape[0]
        self.prev_vel = occ.vel_mps[-1:]

    def result(self, true_offset_s: FloatArray) -> dict[str, float | str]:
        """Return the summary of the blocks counted (all of the run's occasions)."""
        cfg, n_occ, n_links = self.cfg, self.n_occ, self.n_links
        mean_speed = self.sum_speed / n_occ
        return {
            "channel_model": cfg.channel_model,
            "los_model": channel.los_model_name(cfg.altitude_m, cfg.low_altitude_los),
            "path_loss_model": (
                "paper-average-exponent"
                if cfg.path_loss == "paper"
                else (
                    "tr36777-umi-av"
                    if bool(channel.uses_aerial_model(cfg.altitude_m, cfg.low_altitude_los))
                    else "tr38901-umi-street-canyon"
                )
            ),
            "n_occasions": float(n_occ),
            "n_windows": float(cfg.n_windows),
            "duration_s": float(n_occ * cfg.periodicity_s),
            "los_fraction": self.n_los / n_links,
            "mean_los_probability": self.sum_p / n_links,
            "median_sigma_d_m": 10.0 ** _hist_median(self.h_sig, self.edges_sig),
            "median_snr_db": _hist_median(self.h_snr, self.edges_snr),
            "mean_speed_mps": mean_speed,
            "motion_per_occasion_m": mean_speed * cfg.periodicity_s,
            "max_radius_m": self.max_r,
            "mean_radius_m": self.sum_r / n_occ,
            "accel_rms_mps2": math.sqrt(self.sum_a2 / max(self.n_a, 1)),
            "turning_fraction": self.n_turn / max(n_occ - 1, 1),
            "turn_start_radius_m": _turn_start_radius_m(cfg) if cfg.speed_mps > 0 else math.inf,
            "sync_offset_rms_s": float(np.sqrt(np.mean(true_offset_s**2))),
        }


def simulate(config: SimConfig | None = None, /, **options: Any) -> Simulation:
    """Make a :class:`Simulation` from a config, or from option keywords (a convenience)."""
    if config is None:
        config = config_from_dict(options)
    elif options:
        config = replace(config, **options)
    return Simulation(config)
