"""The paper's Monte Carlo study (Fig. 3).

The normalised error of each denoising method against the window length K, for several flight
scenarios, with the Cramér-Rao bounds as reference lines.

One library call, :func:`run_study`, does it all; ``tdoa evaluate`` parses options, calls it and
renders the :class:`StudyResult`. Nothing here re-implements the science: windows come from
:class:`tdoa_cli.sim.simulator.Simulation`, every method runs through
:func:`tdoa_cli.estimation.pipeline.run_chain` (the code path of ``tdoa denoise``; the snapshot
chains through :func:`~tdoa_cli.estimation.pipeline.run_snapshot_chains_of`, the same steps with
one solver call for all of them), bounds come
from :mod:`tdoa_cli.estimation.bounds`.

Design (``docs/results.md`` documents it for users)
---------------------------------------------------
* **Runs and deployments.** ``runs`` windows per scenario, split evenly over ``deployments``
  independent gNB layouts (one :class:`~tdoa_cli.sim.simulator.Simulation` each, seed
  :func:`deployment_seed`). The seeds do not depend on the scenario, so every scenario sees the
  same gNB layouts and random streams (common random numbers).
* **One simulation for every K.** Each deployment simulates its windows once with
  ``K = max(15, max(ks))`` instances (:data:`SIM_K`); window length ``k`` takes the *last* ``k``
  instances of each (:func:`last_instances`). Every method and every ``k`` therefore sees the
  same measurements, the latest instance (the one every fix is for) is the same for all ``k``,
  and the runs of a ``k`` do not depend on which other window lengths are listed (up to 15).
  The windows of a deployment are ``stride`` back-to-back windows apart along the flight (the
  first of every ``stride``), so consecutive runs are ``stride * K`` PRS occasions apart.
* **Paired.** For every ``k`` the same windows go through each method and through the ``latest``
  baseline (no denoising); the normalised error is ``stat(method) / stat(latest)`` over the same
  windows (:data:`tdoa_cli.analysis.metrics.NORMALISED_STATISTICS`), with a paired percentile bootstrap
  interval. The replicate indices are drawn once per scenario and shared by every method and
  every ``k``, from the same generator as :func:`tdoa_cli.analysis.metrics.normalised_error` (``seed``),
  so with no dropped windows the interval equals that function's; the bootstrap unit is a
  window (``ci_unit="window"``) or a whole deployment (``"deployment"``, a cluster bootstrap
  that accounts for the correlation of windows of one flight).
* **Bounds**: per window, from :func:`tdoa_cli.estimation.pipeline.position_bounds` (the one
  bound function ``denoise`` uses too; here for both priors in one call,
  ``position_bounds_priors``: true position, chord velocity of the true track over the
  valid instances, the variances in force and the RTD residuals): the snapshot PEB (latest
  instance only), the window PEB of an unbiased estimator of position plus constant velocity
  over the ``k`` instances, and the Bayesian bound with a velocity prior (averaged over that
  prior). A bound is on the mean squared error, so a bound row is always RMS PEB / RMSE of the
  baseline (statistic ``rmse``, whatever the study's statistic); compare it with the methods'
  ``norm_rmse``, RMSE / RMSE of the baseline over the same windows. Only windows where the
  height constraint cannot bind (:data:`LOCAL_BOUND_SIGMAS`) enter a bound row and
  ``norm_rmse``; the bound rows' ``n_runs`` says how many (the same for every K).

Cost: the solvers take one deployment per call: per deployment, the windows of every scenario
and of the window lengths of a group (:func:`window_length_groups`, two groups by default) form
one batch; the snapshot fixes of both groups come from one solver call, the window methods of a
small batch from one fit (:data:`MERGE_WINDOW_VALUES`), and the simulator computes the channel
of the kept windows only (``docs/benchmarks.md``, "The default study and where its CPU goes"). Memory: one deployment's windows
at a time, plus one float per run, method and K, and the bootstrap weights per resampling unit
(``[n_boot, deployments]`` for the cluster bootstrap, :class:`_Replicates`).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tdoa_cli import __version__
from tdoa_cli.analysis.cluster import dask_client, spawn_with_signals_blocked
from tdoa_cli.analysis.metrics import (
    NORMALISED_STATISTICS,
    bootstrap_index_blocks,
    normalised_error,
)
from tdoa_cli.errors import ConfigError, require_matplotlib
from tdoa_cli.estimation import bounds, filters
from tdoa_cli.estimation.pipeline import (
    BASELINE,
    BASELINE_ID,
    WINDOW_CHAIN_ID,
    Chain,
    ChainResult,
    PipelineConfig,
    Prepared,
    make_chain,
    position_bounds_priors,
    prepare,
    run_chain,
    run_snapshot_chains_of,
    run_window_chains,
)
from tdoa_cli.estimation.solve import height_limits
from tdoa_cli.estimation.window import SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS
from tdoa_cli.model.batch import Deployment, WindowBatch
from tdoa_cli.model.constants import MAX_INSTANCES
from tdoa_cli.sim.simulator import (
    BLOCK_OCCASIONS,
    SCENARIOS,
    SimConfig,
    Simulation,
    config_from_dict,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

__all__ = [
    "BOUND_IDS",
    "CI_UNITS",
    "DEFAULT_KS",
    "DEFAULT_METHOD_SPECS",
    "FLIGHT_ESTIMATORS",
    "RESERVED_SIM_OPTIONS",
    "ROW_COLUMNS",
    "Method",
    "Scenario",
    "StudyConfig",
    "StudyResult",
    "concat_batches",
    "default_methods",
    "deployment_seed",
    "last_instances",
    "mask_leading_instances",
    "paper_scenarios",
    "parse_k_list",
    "parse_method",
    "plot_study",
    "run_study",
    "scenario_grid",
    "sim_config",
    "validate_study",
]

#: The paper's window lengths (Fig. 3: 2..15 PRS occasions).
DEFAULT_KS: tuple[int, ...] = tuple(range(2, 16))
#: The paper's five methods (§III-B), a per-gNB Kalman filter, and the window estimator without
#: and with its suggested velocity prior (:data:`tdoa_cli.estimation.window.SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS`).
DEFAULT_METHOD_SPECS: tuple[str, ...] = (
    "es",
    "des",
    "median",
    "savgol",
    "ages",
    "kalman",
    WINDOW_CHAIN_ID,
    f"{WINDOW_CHAIN_ID}:sigma_h={SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS[0]:g},"
    f"sigma_v={SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS[1]:g}",
)
#: Instances simulated per window (the longest default window length): window length ``k``
#: takes the last ``k`` of them, so the runs of a ``k`` do not depend on the other ``ks`` listed.
SIM_K: int = max(DEFAULT_KS)
#: A bound row uses only windows whose true height is more than this many vertical bound sigmas
#: from the solver's height limits: there the height constraint cannot bind and the bound is the
#: local (unconstrained) one; elsewhere a constrained solver may go below it.
LOCAL_BOUND_SIGMAS = 3.0
#: Ids of the bound rows: snapshot PEB, window PEB without and with the velocity prior.
BOUND_IDS: tuple[str, ...] = ("crb-snapshot", "crb-window", "crb-window-prior")
CI_UNITS: tuple[str, ...] = ("window", "deployment")
#: Methods that follow a whole flight instead of one window: the causal tracker and the RTS
#: smoother (:mod:`tdoa_cli.estimation.track`); ``-m track`` / ``-m smooth``, no parameters.
FLIGHT_ESTIMATORS: tuple[str, ...] = ("track", "smooth")
#: A flight method ``M`` with the bounds on adds the bound row ``pcrb-M``: the posterior CRB of
#: the tracking problem at each run's window (:mod:`tdoa_cli.estimation.track`).
PCRB_PREFIX = "pcrb-"
#: Simulator options the study sets itself (per scenario, per deployment, per K).
RESERVED_SIM_OPTIONS: tuple[str, ...] = ("altitude_m", "speed_kmh", "k", "n_windows", "hop", "seed")
#: Largest default number of deployments (gNB layouts) per scenario.
MAX_AUTO_DEPLOYMENTS = 50
#: Largest batch of one pipeline call (windows of all scenarios and K of one deployment chunk).
CHUNK_WINDOWS = 16384
#: Deployments whose simulator summary is averaged into :attr:`StudyResult.scenario_info`.
SUMMARY_DEPLOYMENTS = 5
#: Default velocity prior of the ``crb-window-prior`` bound (horizontal, vertical), m/s; the
#: window estimator's suggested prior (:data:`tdoa_cli.estimation.window.SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS`).
DEFAULT_BOUND_PRIOR_MPS: tuple[float, float] = SUGGESTED_VELOCITY_PRIOR_SIGMA_MPS

#: Columns of :attr:`StudyResult.rows` (long format, one row per scenario, K and method).
ROW_COLUMNS: tuple[str, ...] = (
    "scenario",
    "altitude_m",
    "speed_kmh",
    "kind",
    "k",
    "method",
    "role",
    "label",
    "statistic",
    "norm_err",
    "ci_low",
    "ci_high",
    "norm_rmse",
    "mean_err_3d_m",
    "mean_err_h_m",
    "median_err_3d_m",
    "rmse_3d_m",
    "p90_err_3d_m",
    "base_mean_err_3d_m",
    "n_runs",
    "n_unsolved",
)


# --------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class Scenario:
    """One flight scenario: UAV altitude (m above ground) and nominal ground speed (km/h)."""

    name: str
    altitude_m: float
    speed_kmh: float


def paper_scenarios() -> tuple[Scenario, ...]:
    """Return the paper's three scenarios (Fig. 3 a-c).

    They come from :data:`tdoa_cli.sim.simulator.SCENARIOS`.
    """
    return tuple(
        Scenario(name, float(o["altitude_m"]), float(o["speed_kmh"]))
        for name, o in SCENARIOS.items()
    )


def scenario_grid(
    altitudes_m: Sequence[float] | None, speeds_kmh: Sequence[float] | None
) -> tuple[Scenario, ...]:
    """Scenarios for every altitude x speed (a missing list takes the simulator's default).

    A combination that matches a paper preset gets the preset's name, others ``<alt>m-<speed>kmh``.
    """
    defaults = SimConfig()
    alts = list(altitudes_m) if altitudes_m else [defaults.altitude_m]
    speeds = list(speeds_kmh) if speeds_kmh else [defaults.speed_kmh]
    presets = {(s.altitude_m, s.speed_kmh): s.name for s in paper_scenarios()}
    out = []
    for a in alts:
        for v in speeds:
            key = (float(a), float(v))
            out.append(Scenario(presets.get(key, f"{a:g}m-{v:g}kmh"), key[0], key[1]))
    return tuple(out)


def select_scenarios(
    names: Sequence[str] = (),
    altitudes_m: Sequence[float] | None = None,
    speeds_kmh: Sequence[float] | None = None,
) -> tuple[Scenario, ...]:
    """Return the scenarios of a study.

    The paper presets ``names`` (each once, in order), or the grid of ``altitudes_m`` x
    ``speeds_kmh`` (:func:`scenario_grid`), or, with neither, the paper's three. Raises
    :class:`ConfigError` when both presets and a grid are given.
    """
    if names and (altitudes_m is not None or speeds_kmh is not None):
        raise ConfigError("give either --scenario or --alt/--speed, not both")
    if altitudes_m is not None or speeds_kmh is not None:
        return scenario_grid(altitudes_m, speeds_kmh)
    presets = {s.name: s for s in paper_scenarios()}
    unknown = [n for n in names if n not in presets]
    if unknown:
        raise ConfigError(f"scenario must be one of {', '.join(presets)}, got {unknown[0]!r}")
    return tuple(presets[n] for n in dict.fromkeys(names)) if names else tuple(presets.values())


#: studies with fewer method-windows than this run in one process (workers start in ~1-3 s)
PARALLEL_MIN_WORK = 50_000
#: most worker processes chosen automatically
AUTO_MAX_JOBS = 2


def auto_jobs(cfg: StudyConfig) -> int:
    """Return the number of worker processes for ``cfg`` when the user gives none.

    1 for a small study, else the number of CPUs, at most :data:`AUTO_MAX_JOBS` (results never
    depend on it).
    """
    work = cfg.runs * len(cfg.ks) * len(cfg.scenarios) * (len(cfg.methods) + 1)
    if work < PARALLEL_MIN_WORK:
        return 1
    return max(1, min(AUTO_MAX_JOBS, os.cpu_count() or 1))


@dataclass(frozen=True)
class Method:
    """A method of the study: a filter chain (snapshot solve) or the window estimator.

    ``velocity_prior_sigma_mps`` (window estimator only) overrides the study's pipeline prior.
    """

    chain: Chain
    velocity_prior_sigma_mps: tuple[float, float] | None = None

    @property
    def id(self) -> str:
        """The method's id: its chain's id."""
        return self.chain.chain_id

    @property
    def label(self) -> str:
        """The method's label: its chain's label."""
        return self.chain.label


_SHARED_PARAMS = ("alpha", "beta", "window", "order", "q")


def parse_method(text: str, shared: Mapping[str, Any] | None = None) -> Method:
    """Parse a method from its command-line spec.

    ``NAME[:p=v,...]`` is one filter (names: :data:`tdoa_cli.estimation.filters.FILTERS`); steps
    joined by ``+`` make a chain (``median:window=3+ages:alpha=0.7``, applied left to right);
    ``window-ls`` is the window estimator, optionally ``window-ls:sigma_h=30,sigma_v=3`` (a velocity
    prior, m/s); ``track`` and ``smooth`` are the tracker and the smoother over each deployment's
    whole flight (:func:`_run_flights`). ``shared`` values (``alpha``, ``beta``, ``window``,
    ``order``, ``q``; None = not given) fill the parameters a filter has, unless the spec sets
    them. Raises :class:`ConfigError` naming the bad part.
    """
    shared = {k: v for k, v in (shared or {}).items() if v is not None}
    text = text.strip()
    if not text:
        raise ConfigError("--method: empty method spec")
    head, _, rest = text.partition(":")
    if head.strip() in FLIGHT_ESTIMATORS:
        if "+" in text:
            raise ConfigError(f"--method {text}: {head.strip()} takes no filters; give it alone")
        params = _parse_params(text, rest) if rest.strip() else {}
        if set(params) - {"model"}:
            raise ConfigError(
                f"--method {text}: {head.strip()} takes no parameters but model (cv or imm)"
            )
        model = params.get("model")
        if model is None:
            return Method(make_chain([], estimator=head.strip()))
        est = head.strip()
        return Method(make_chain([], estimator=est, chain_id=f"{est}-{model}", motion_model=model))
    if head.strip() == WINDOW_CHAIN_ID:
        params = _parse_params(text, rest)
        unknown = sorted(set(params) - {"sigma_h", "sigma_v"})
        if unknown:
            raise ConfigError(
                f"--method {text}: window-ls has no parameter {unknown[0]!r} "
                "(parameters: sigma_h, sigma_v in m/s)"
            )
        prior: tuple[float, float] | None = None
        if params:
            if set(params) != {"sigma_h", "sigma_v"}:
                raise ConfigError(f"--method {text}: give both sigma_h and sigma_v (m/s)")
            try:
                sh, sv = float(params["sigma_h"]), float(params["sigma_v"])
            except ValueError as err:
                raise ConfigError(f"--method {text}: sigma_h and sigma_v must be numbers") from err
            bounds.velocity_prior_info((sh, sv))  # validates: both in (0, inf)
            prior = (sh, sv)
        chain = make_chain(
            [],
            estimator="window",
            chain_id=WINDOW_CHAIN_ID if prior is None else f"{WINDOW_CHAIN_ID}-prior",
            velocity_prior_sigma_mps=prior,
        )
        return Method(chain, prior)
    steps: list[tuple[str, dict[str, object]]] = []
    for part in text.split("+"):
        name = part.partition(":")[0].strip()
        if name == WINDOW_CHAIN_ID or name in FLIGHT_ESTIMATORS:
            raise ConfigError(f"--method {text}: {name} replaces the filters; give it alone")
        steps.append(filters.parse_step(part, shared, option="--method", also=(WINDOW_CHAIN_ID,)))
    return Method(make_chain(steps))


def _parse_params(text: str, rest: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for part in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, val = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--method {text}: parameters are written name=value, got {part!r}")
        out[key.strip()] = val.strip()
    return out


def default_methods(shared: Mapping[str, Any] | None = None) -> tuple[Method, ...]:
    """Return the default methods (:data:`DEFAULT_METHOD_SPECS`) with their default parameters."""
    return tuple(parse_method(s, shared) for s in DEFAULT_METHOD_SPECS)


def parse_k_list(text: str) -> tuple[int, ...]:
    """Window lengths from ``2-15``, ``2,3,5`` or a mix (``2-5,8,10-12``); sorted, unique."""
    out: set[int] = set()
    for part in filter(None, (x.strip() for x in text.split(","))):
        lo, dash, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if dash else a
        except ValueError as err:
            raise ConfigError(f"-k: window lengths are like 2-15 or 2,3,5, got {text!r}") from err
        if a > b:
            raise ConfigError(f"-k: range {part!r} is empty (low > high)")
        out.update(range(a, b + 1))
    if not out:
        raise ConfigError(f"-k: no window length in {text!r}")
    return tuple(sorted(out))


def _unique_methods(methods: Sequence[Method]) -> tuple[Method, ...]:
    """Methods with unique ids: a repeated id becomes the chain label (which has the params)."""
    ids = [m.id for m in methods]
    out = []
    for meth in methods:
        if ids.count(meth.id) > 1:
            out.append(replace(meth, chain=replace(meth.chain, chain_id=meth.label)))
        else:
            out.append(meth)
    final = [m.id for m in out]
    dup = sorted({i for i in final if final.count(i) > 1})
    if dup:
        raise ConfigError(f"--method: the same method is given twice: {dup[0]}")
    if BASELINE_ID in final or any(b in final for b in BOUND_IDS):
        raise ConfigError(
            f"--method: {BASELINE_ID} (the baseline) and the bounds are always reported; "
            "do not list them"
        )
    return tuple(out)


@dataclass(frozen=True)
class StudyConfig:
    """Every option of a study (all recorded in :meth:`StudyResult.provenance`).

    Attributes
    ----------
    scenarios : tuple of Scenario
        Flight scenarios (default: the paper's three).
    ks : tuple of int
        Window lengths, 1..32 (default 2..15).
    methods : tuple of Method
        Methods compared with the ``latest`` baseline (default :func:`default_methods`).
    runs : int
        Windows (Monte Carlo runs) per scenario, >= 1 (default 1000).
    deployments : int or None
        Independent gNB layouts per scenario, dividing ``runs``; ``None``: the largest divisor of
        ``runs`` not above :data:`MAX_AUTO_DEPLOYMENTS` (50 for 1000 runs).
    stride : int or None
        Use every ``stride``-th back-to-back window of a flight, >= 1; ``None``: the largest that
        keeps a deployment's flight within one simulator block (2048 occasions), at most 8.
    seed : int
        Master seed (deployments: :func:`deployment_seed`; bootstrap: ``seed``).
    kind : str
        ``toa`` (the paper) or ``rstd``.
    sim_options : Mapping[str, Any]
        Further :class:`~tdoa_cli.sim.simulator.SimConfig` overrides for every scenario (not those
        in :data:`RESERVED_SIM_OPTIONS`).
    pipeline : PipelineConfig
        Variance source, solver and velocity prior of the LMF (the ranging model defaults to the
        simulator's, which the deployment records).
    statistic : str
        Aggregation of the normalised error
        (:data:`tdoa_cli.analysis.metrics.NORMALISED_STATISTICS`, default ``mean``: ratio of mean
        3-D errors, the paper's).
    n_boot, ci, ci_unit : int, float, str or None
        Bootstrap replicates (>= 0; 0 = no interval), level in (0, 1), unit (``window`` or
        ``deployment``, a cluster bootstrap, which supports mean, rmse and mean-of-ratios;
        ``None``: ``deployment`` where supported, else ``window``).
    with_bounds : bool
        Compute the bound rows.
    bound_prior_sigma_mps : tuple of float
        Velocity prior (horizontal, vertical) m/s of ``crb-window-prior``.
    """

    scenarios: tuple[Scenario, ...] = field(default_factory=paper_scenarios)
    ks: tuple[int, ...] = DEFAULT_KS
    methods: tuple[Method, ...] = field(default_factory=default_methods)
    runs: int = 1000
    deployments: int | None = None
    stride: int | None = None
    seed: int = 0
    kind: str = "toa"
    sim_options: Mapping[str, Any] = field(default_factory=dict)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    statistic: str = "mean"
    n_boot: int = 2000
    ci: float = 0.95
    ci_unit: str | None = None
    with_bounds: bool = True
    bound_prior_sigma_mps: tuple[float, float] = DEFAULT_BOUND_PRIOR_MPS

    @property
    def k_max(self) -> int:
        """The longest window length of ``ks``."""
        return max(self.ks)

    @property
    def sim_k(self) -> int:
        """Instances simulated per window: :data:`SIM_K` (or ``max(ks)`` when larger).

        Whatever else ``ks`` lists, so a seed gives the same runs for a window length ``k``.
        """
        return max(SIM_K, self.k_max)

    @property
    def effective_deployments(self) -> int:
        """``deployments``, or when None the largest divisor of ``runs`` up to the maximum."""
        if self.deployments is not None:
            return int(self.deployments)
        return max(
            d for d in range(1, min(MAX_AUTO_DEPLOYMENTS, self.runs) + 1) if self.runs % d == 0
        )

    @property
    def windows_per_deployment(self) -> int:
        """Windows (runs) per deployment and scenario: ``runs / effective_deployments``."""
        return self.runs // self.effective_deployments

    @property
    def effective_ci_unit(self) -> str:
        """``ci_unit``, or when None: ``deployment`` where supported, else ``window``."""
        if self.ci_unit is not None:
            return self.ci_unit
        return "window" if self.statistic in ("median", "p90") else "deployment"

    @property
    def effective_stride(self) -> int:
        """``stride``, or when None the largest keeping a deployment's flight in a block (<= 8)."""
        if self.stride is not None:
            return int(self.stride)
        span = self.windows_per_deployment * self.sim_k
        return max(1, min(8, BLOCK_OCCASIONS // max(span, 1)))


def _check_int(name: str, value: object, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise ConfigError(f"{name} must be {rng}, got {v}")
    return v


def validate_study(cfg: StudyConfig) -> None:
    """Raise :class:`ConfigError` naming the first invalid option of ``cfg``."""
    if not cfg.scenarios:
        raise ConfigError("scenarios: give at least one scenario")
    names = [s.name for s in cfg.scenarios]
    if len(set(names)) != len(names):
        raise ConfigError(f"scenarios: two scenarios share a name: {names}")
    if not cfg.ks:
        raise ConfigError("ks: give at least one window length")
    for k in cfg.ks:
        _check_int("window length k", k, 1, MAX_INSTANCES)
    if len(set(cfg.ks)) != len(cfg.ks):
        raise ConfigError(f"ks: window lengths must be unique, got {cfg.ks}")
    if not cfg.methods:
        raise ConfigError("methods: give at least one method")
    _unique_methods(cfg.methods)
    runs = _check_int("runs", cfg.runs, 1)
    if cfg.deployments is not None:
        d = _check_int("deployments", cfg.deployments, 1, runs)
        if runs % d:
            raise ConfigError(
                f"deployments must divide runs ({runs}) so every layout has as many windows, got {d}"
            )
    if cfg.stride is not None:
        _check_int("stride", cfg.stride, 1, 1000)
    _check_int("seed", cfg.seed, 0, 2**63 - 1)
    if cfg.kind not in ("toa", "rstd"):
        raise ConfigError(f"kind must be one of toa, rstd, got {cfg.kind!r}")
    bad = sorted(set(cfg.sim_options) & set(RESERVED_SIM_OPTIONS))
    if bad:
        raise ConfigError(
            f"simulator option {bad[0]} is set by the study itself (scenarios, window lengths, "
            "runs, seed); use the study's own options"
        )
    if "kind" in cfg.sim_options and cfg.sim_options["kind"] != cfg.kind:
        raise ConfigError("simulator option kind: use the study's kind option")
    if cfg.statistic not in NORMALISED_STATISTICS:
        raise ConfigError(
            f"statistic must be one of {', '.join(NORMALISED_STATISTICS)}, got {cfg.statistic!r}"
        )
    _check_int("n_boot", cfg.n_boot, 0, 1_000_000)
    if not (isinstance(cfg.ci, int | float) and 0.0 < float(cfg.ci) < 1.0):
        raise ConfigError(f"ci must be in (0, 1), got {cfg.ci!r}")
    if cfg.ci_unit is not None and cfg.ci_unit not in CI_UNITS:
        raise ConfigError(f"ci_unit must be one of {', '.join(CI_UNITS)}, got {cfg.ci_unit!r}")
    if cfg.effective_ci_unit == "deployment" and cfg.statistic in ("median", "p90"):
        raise ConfigError(
            f"ci_unit deployment supports the statistics mean, rmse, mean-of-ratios, got "
            f"{cfg.statistic!r} (use ci_unit window)"
        )
    bounds.velocity_prior_info(cfg.bound_prior_sigma_mps)
    for sc in cfg.scenarios:
        sim_config(cfg, sc, 0)  # validates the simulator options of every scenario


def deployment_seed(seed: int, index: int) -> int:
    """Return the simulator seed of deployment ``index`` of a study with master ``seed`` (63-bit).

    Independent of the scenario: every scenario of a study uses the same gNB layouts.
    """
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


def sim_config(cfg: StudyConfig, scenario: Scenario, index: int) -> SimConfig:
    """Return the simulator configuration of deployment ``index`` of ``scenario``.

    :attr:`StudyConfig.sim_k` instances per window, back-to-back, ``windows_per_deployment *
    stride`` windows.
    """
    opts = dict(cfg.sim_options)
    opts.update(
        altitude_m=scenario.altitude_m,
        speed_kmh=scenario.speed_kmh,
        kind=cfg.kind,
        k=cfg.sim_k,
        n_windows=cfg.windows_per_deployment * cfg.effective_stride,
        seed=deployment_seed(cfg.seed, index),
    )
    try:
        return config_from_dict(opts)
    except ConfigError as err:
        raise ConfigError(f"scenario {scenario.name}: {err}") from err


# --------------------------------------------------------------------------------------------
# results


@dataclass
class StudyResult:
    """What :func:`run_study` measured.

    ``rows``: long-format rows with the keys of :data:`ROW_COLUMNS` (per scenario, in order of
    ``ks``: the ``latest`` baseline, each method, the bounds). ``errors[(scenario, method, k)]``:
    the per-run 3-D error (m; NaN = unsolved), ``[runs]``, for methods and the baseline, and the
    per-run PEB for the bounds, in the same run order everywhere (paired). ``scenario_info``:
    per scenario, simulator summary statistics averaged over the deployments.
    """

    config: StudyConfig
    rows: list[dict[str, Any]]
    errors: dict[tuple[str, str, int], FloatArray]
    scenario_info: dict[str, dict[str, float]]
    elapsed_s: float

    def provenance(self) -> dict[str, Any]:
        """Return the effective options (for output headers and JSON)."""
        c = self.config
        pipe = c.pipeline.as_metadata()
        return {
            "tool": f"tdoa {__version__} evaluate",
            "scenarios": ", ".join(
                f"{s.name} ({s.altitude_m:g} m, {s.speed_kmh:g} km/h)" for s in c.scenarios
            ),
            "k": ",".join(str(k) for k in c.ks),
            "methods": "; ".join(f"{m.id}={m.label}" for m in c.methods),
            "runs": c.runs,
            "deployments": c.effective_deployments,
            "windows_per_deployment": c.windows_per_deployment,
            "stride": c.effective_stride,
            "seed": c.seed,
            "kind": c.kind,
            "sim_options": ",".join(f"{k}={v}" for k, v in sorted(c.sim_options.items()))
            or "(defaults)",
            **{f"pipeline.{k}": v for k, v in pipe.items()},
            "statistic": c.statistic,
            "bootstrap": f"{c.n_boot} replicates, {c.ci:g} interval, unit {c.effective_ci_unit}",
            "bound_prior_sigma_mps": f"{c.bound_prior_sigma_mps[0]:g},{c.bound_prior_sigma_mps[1]:g}",
        }

    def rows_for(self, scenario: str) -> list[dict[str, Any]]:
        """Return the result rows of ``scenario``."""
        return [r for r in self.rows if r["scenario"] == scenario]


# --------------------------------------------------------------------------------------------
# the study


def last_instances(batch: WindowBatch, k: int) -> WindowBatch:
    """Return the windows of ``batch`` cut to their last ``k`` instances, ``1 <= k <= K``.

    Every ``[B, K, ...]`` array is cut; the RSTD reference chosen over the full window is kept.
    """
    b, kk, _ = batch.shape
    if not 1 <= k <= kk:
        raise ConfigError(f"k must be in 1..{kk}, got {k}")
    kw: dict[str, Any] = {}
    for f in fields(batch):
        v = getattr(batch, f.name)
        if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == (b, kk):
            kw[f.name] = v[:, kk - k :]
    return replace(batch, **kw)


def mask_leading_instances(batch: WindowBatch, k: int) -> WindowBatch:
    """Return the windows of ``batch`` with all but their last ``k`` instances marked missing.

    Missing is ``valid`` False; ``1 <= k <= K``.

    Every filter, the solvers and the bounds skip missing instances, so running the pipeline on
    this batch gives the fixes of :func:`last_instances` (the same arithmetic up to rounding,
    ~1e-11 m for the polynomial fits, up to ~1e-8 m for an ill-conditioned RSTD fix; tested),
    while windows of every ``k`` keep one array shape and can share one pipeline call.
    """
    kk = batch.shape[1]
    if not 1 <= k <= kk:
        raise ConfigError(f"k must be in 1..{kk}, got {k}")
    valid = batch.valid.copy()
    valid[:, : kk - k, :] = False
    return replace(batch, valid=valid)


def concat_batches(parts: Sequence[WindowBatch]) -> WindowBatch:
    """One batch of the windows of ``parts`` in order (same K, N and kind)."""
    if not parts:
        raise ConfigError("concat_batches needs at least one batch")
    first = parts[0]
    if any(p.kind != first.kind or p.shape[1:] != first.shape[1:] for p in parts):
        raise ConfigError("concat_batches: batches must share kind, K and N")
    kw: dict[str, Any] = {}
    for f in fields(first):
        vals = [getattr(p, f.name) for p in parts]
        if isinstance(vals[0], np.ndarray):
            kw[f.name] = np.concatenate(vals, axis=0)
    return replace(first, **kw)


class _Store:
    """Per-run 3-D and horizontal errors of every (scenario, method, k), filled per deployment."""

    def __init__(self, runs: int) -> None:
        self.runs = runs
        self.err3: dict[tuple[str, str, int], FloatArray] = {}
        self.errh: dict[tuple[str, str, int], FloatArray] = {}

    def put(self, key: tuple[str, str, int], sl: slice, e3: FloatArray, eh: FloatArray) -> None:
        if key not in self.err3:
            self.err3[key] = np.full(self.runs, np.nan)
            self.errh[key] = np.full(self.runs, np.nan)
        self.err3[key][sl] = e3
        self.errh[key][sl] = eh


@dataclass(frozen=True)
class _Replicates:
    """Bootstrap replicate weights, stored per resampling unit.

    ``unit_weights[b, u]``: how often unit ``u`` is drawn in replicate ``b``, ``[n_boot, units]``.
    A unit is ``size`` consecutive runs (a deployment's windows; ``size == 1`` for the window
    bootstrap), so the weight of run ``i`` is ``unit_weights[b, i // size]``.
    """

    unit_weights: FloatArray
    size: int

    def totals(self, x: FloatArray) -> FloatArray:
        """Replicate totals ``sum_i w[b, i] x[i]`` of per-run values ``x`` ``[runs]``, ``[n_boot]``.

        The weights repeat within a unit, so ``w @ x == unit_weights @ (per-unit sums of x)``:
        for a cluster bootstrap of 50 deployments x 20 windows that is 20x fewer operations than
        the dense ``[n_boot, runs]`` product (equal up to the summation order, ~1e-15 relative).
        The window bootstrap (``size == 1``) is the dense product itself.
        """
        per_unit = x if self.size == 1 else x.reshape(-1, self.size).sum(axis=1)
        out: FloatArray = self.unit_weights @ per_unit
        return out

    def dense(self) -> FloatArray:
        """Return the weight of every run in every replicate, ``[n_boot, runs]``."""
        if self.size == 1:
            return self.unit_weights
        return np.repeat(self.unit_weights, self.size, axis=1)


def _bootstrap_weights(cfg: StudyConfig) -> _Replicates | None:
    """Return the replicate weights (``None`` for ``n_boot == 0``).

    They are how often each unit is drawn in each replicate.

    Window unit: the indices of :func:`tdoa_cli.analysis.metrics.bootstrap_index_blocks` with a
    generator seeded like :func:`tdoa_cli.analysis.metrics.normalised_error` (so the replicates are
    that function's). Deployment unit: whole deployments drawn with replacement (a cluster
    bootstrap).
    """
    if cfg.n_boot == 0:
        return None
    rng = np.random.default_rng(cfg.seed)
    n = cfg.runs
    if cfg.effective_ci_unit == "window":
        units, size = n, 1
    else:
        units, size = cfg.effective_deployments, cfg.windows_per_deployment
    w = np.empty((cfg.n_boot, units))
    at = 0
    for idx in bootstrap_index_blocks(rng, units, cfg.n_boot):
        r = idx.shape[0]
        flat = idx + (np.arange(r, dtype=np.int64) * units)[:, None]
        w[at : at + r] = np.bincount(flat.ravel(), minlength=r * units).reshape(r, units)
        at += r
    return _Replicates(w, size)


def _ratio_ci(
    chain: FloatArray, base: FloatArray, weights: _Replicates | None, cfg: StudyConfig
) -> tuple[float, float, float, int]:
    """Normalised error, interval and paired run count of one (method, k).

    ``chain``, ``base``: per-run errors ``[runs]`` (m; NaN/inf = unsolved, dropped pairwise).
    Ratio estimators ``sum(num) / sum(den)`` (mean, rmse before the root, mean-of-ratios), each
    replicate's ratio from the weighted totals (:meth:`_Replicates.totals`).
    """
    ok = np.isfinite(chain) & np.isfinite(base)
    n_ok = int(ok.sum())
    nan = math.nan
    if n_ok == 0:
        return nan, nan, nan, 0
    if cfg.statistic in ("median", "p90"):
        ne = normalised_error(
            chain, base, statistic=cfg.statistic, n_boot=cfg.n_boot, ci=cfg.ci, seed=cfg.seed
        )
        return ne.ratio, ne.ci_low, ne.ci_high, ne.n
    c = np.where(ok, chain, 0.0)
    b = np.where(ok, base, 0.0)
    if cfg.statistic == "mean-of-ratios":
        pos = ok & (base > 0)
        n_ok = int(pos.sum())
        if n_ok == 0:
            return nan, nan, nan, 0
        num, den = np.where(pos, chain / np.where(pos, base, 1.0), 0.0), pos.astype(np.float64)
    elif cfg.statistic == "rmse":
        num, den = c * c, b * b
    else:
        num, den = c, b
    point = float(num.sum() / den.sum()) if den.sum() > 0 else nan
    if cfg.statistic == "rmse":
        point = math.sqrt(point)
    if weights is None:
        return point, nan, nan, n_ok
    rn, rd = weights.totals(num), weights.totals(den)
    reps = np.full(rn.shape, np.nan)
    np.divide(rn, rd, out=reps, where=rd > 0)
    if cfg.statistic == "rmse":
        reps = np.sqrt(reps)
    reps = reps[np.isfinite(reps)]
    if reps.size == 0:
        return point, nan, nan, n_ok
    a = 1.0 - float(cfg.ci)
    lo, hi = np.percentile(reps, [100.0 * a / 2.0, 100.0 * (1.0 - a / 2.0)])
    return point, float(lo), float(hi), n_ok


def _finite_stats(x: FloatArray) -> tuple[float, float, float, float]:
    v = x[np.isfinite(x)]
    if v.size == 0:
        return (math.nan,) * 4
    p50, p90 = np.percentile(v, [50.0, 90.0])  # one call: the same order statistics
    return (float(v.mean()), float(p50), float(np.sqrt(np.mean(v * v))), float(p90))


def _finite_stats_many(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`_finite_stats` of every row of ``x`` ``[R, runs]``: mean, median, RMS, p90 ``[R]``.

    Rows without a non-finite value in one vectorised pass (a reduction or percentile along
    the last axis of a C-ordered array runs each row as the one-dimensional call does, so
    the values are the same to the bit; tested), the others row by row.
    """
    out = np.empty((4, x.shape[0]))
    full = np.isfinite(x).all(axis=1)
    if full.any():
        v = x[full]
        out[0, full] = v.mean(axis=1)
        out[1:4:2, full] = np.percentile(v, [50.0, 90.0], axis=1)
        out[2, full] = np.sqrt(np.mean(v * v, axis=1))
    for i in np.flatnonzero(~full):
        out[:, i] = _finite_stats(x[i])
    return out[0], out[1], out[2], out[3]


def _ratio_ci_many(
    chain: FloatArray, base: FloatArray, weights: _Replicates | None, cfg: StudyConfig
) -> tuple[FloatArray, FloatArray, FloatArray, IntArray]:
    """:func:`_ratio_ci` of every row of ``chain`` and ``base`` ``[R, runs]``, each ``[R]``.

    The ratio estimators (mean, rmse, mean-of-ratios) with the row sums and the replicates'
    percentiles computed for all rows at once (the same values as row by row, tested); the
    replicate totals stay one matrix-vector product per row (a matrix product would sum in
    another order). The median and p90 statistics go row by row.
    """
    r = chain.shape[0]
    ratio, lo, hi = np.full(r, np.nan), np.full(r, np.nan), np.full(r, np.nan)
    n_ok = np.zeros(r, dtype=np.int64)
    if r == 0:
        return ratio, lo, hi, n_ok
    if cfg.statistic in ("median", "p90"):
        for i in range(r):
            ratio[i], lo[i], hi[i], n_ok[i] = _ratio_ci(chain[i], base[i], weights, cfg)
        return ratio, lo, hi, n_ok
    ok = np.isfinite(chain) & np.isfinite(base)
    if cfg.statistic == "mean-of-ratios":
        ok = ok & (base > 0)
        num = np.where(ok, chain / np.where(ok, base, 1.0), 0.0)
        den = ok.astype(np.float64)
    else:
        c = np.where(ok, chain, 0.0)
        b = np.where(ok, base, 0.0)
        num, den = (c * c, b * b) if cfg.statistic == "rmse" else (c, b)
    n_ok = ok.sum(axis=1).astype(np.int64)
    sn, sd = num.sum(axis=1), den.sum(axis=1)
    point = np.full(r, np.nan)
    np.divide(sn, sd, out=point, where=sd > 0)
    if cfg.statistic == "rmse":
        point = np.sqrt(point)
    has = n_ok > 0
    ratio[has] = point[has]
    if weights is None:
        return ratio, lo, hi, n_ok
    rows = np.flatnonzero(has)
    reps = np.full((rows.size, weights.unit_weights.shape[0]), np.nan)
    for j, row in enumerate(rows.tolist()):
        rn, rd = weights.totals(num[row]), weights.totals(den[row])
        np.divide(rn, rd, out=reps[j], where=rd > 0)
    if cfg.statistic == "rmse":
        reps = np.sqrt(reps)
    a = 1.0 - float(cfg.ci)
    qs = [100.0 * a / 2.0, 100.0 * (1.0 - a / 2.0)]
    full = np.isfinite(reps).all(axis=1)
    if full.any():
        lo[rows[full]], hi[rows[full]] = np.percentile(reps[full], qs, axis=1)
    for j in np.flatnonzero(~full).tolist():
        v = reps[j][np.isfinite(reps[j])]
        if v.size:
            lo[rows[j]], hi[rows[j]] = np.percentile(v, qs)
    return ratio, lo, hi, n_ok


ProgressFn = Callable[[int, int | None], None]


@dataclass
class _DeploymentErrors:
    """The per-window errors of one deployment index, every scenario (a worker's result)."""

    index: int
    # (scenario, method, k) -> (3-D, horizontal) errors of the deployment's windows, [m] each
    err: dict[tuple[str, str, int], tuple[FloatArray, FloatArray]]
    summary: dict[str, dict[str, float]]  # scenario -> simulator summary (first deployments)


def _method_pipelines(cfg: StudyConfig, methods: Sequence[Method]) -> dict[str, PipelineConfig]:
    pc = cfg.pipeline
    return {
        meth.id: replace(pc, velocity_prior_sigma_mps=meth.velocity_prior_sigma_mps)
        if meth.velocity_prior_sigma_mps is not None
        else pc
        for meth in methods
    }


def _same_deployment(a: Deployment, b: Deployment) -> bool:
    def eq(x: object, y: object) -> bool:
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            return (
                isinstance(x, np.ndarray)
                and isinstance(y, np.ndarray)
                and np.array_equal(x, y, equal_nan=True)
            )
        return x == y

    return all(eq(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))


#: Window lengths up to this many instances run on windows cut to it (one pipeline call), the
#: longer ones on the simulated windows (a second call); see :func:`window_length_groups`.
SHORT_CUT_K: int = 7


def window_length_groups(ks: Sequence[int], sim_k: int) -> list[tuple[int, list[int]]]:
    """Return the pipeline calls of a deployment: ``(instances kept, window lengths)`` each.

    Window lengths up to :data:`SHORT_CUT_K` share one call on windows cut to their last
    :data:`SHORT_CUT_K` instances, the others one call on all ``sim_k`` simulated instances; in
    each call a length ``k`` masks the leading instances it does not use
    (:func:`mask_leading_instances`). Which call a ``k`` is in depends on ``k`` alone, not on the
    other lengths listed. Two calls instead of one: 23 % fewer instance slots for the default
    2..15 (162 instead of 210 per window and scenario), more calls cost more than they save
    (each call has a fixed cost, mostly the solvers' last iterations on a few windows; measured
    in ``docs/benchmarks.md``).
    """
    short = [k for k in ks if k <= SHORT_CUT_K]
    rest = [k for k in ks if k > SHORT_CUT_K]
    out = [(SHORT_CUT_K, short)] if short else []
    return [*out, (sim_k, rest)] if rest else out


#: The window-estimator methods of a batch are fitted in one call
#: (:func:`tdoa_cli.estimation.pipeline.run_window_chains`) when their windows' values (methods x
#: windows x instances x gNBs) are at most this many: the call's fixed cost is then paid once;
#: larger stacked arrays cost more per value than that saves (measured in docs/benchmarks.md;
#: the default study's short window lengths are fitted together, 40 320 values, the long ones
#: apart, 2 x 57 600).
MERGE_WINDOW_VALUES = 65536


def _run_deployment(cfg: StudyConfig, index: int) -> _DeploymentErrors:
    """Run deployment ``index`` of every scenario.

    Simulate each scenario's windows once (``K = sim_k``), and run the baseline, every method and
    the bounds on all of them at once: the windows of every scenario sharing the gNB layout (all,
    unless the layout depended on the scenario) and every ``k`` of a group of
    :func:`window_length_groups` (cut to the group's instances, :func:`last_instances`, and
    masked to ``k``, :func:`mask_leading_instances`) form one batch per pipeline call, in
    chunks of at most :data:`CHUNK_WINDOWS` windows.
    """
    all_methods = _unique_methods(cfg.methods)
    method_pc = _method_pipelines(cfg, all_methods)
    methods = [meth for meth in all_methods if meth.chain.estimator not in FLIGHT_ESTIMATORS]
    flight_methods = [meth for meth in all_methods if meth.chain.estimator in FLIGHT_ESTIMATORS]
    pc = cfg.pipeline
    m, stride = cfg.windows_per_deployment, cfg.effective_stride
    sims = [Simulation(sim_config(cfg, sc, index)) for sc in cfg.scenarios]
    groups: list[list[int]] = []
    for i, sim in enumerate(sims):
        for g in groups:
            if _same_deployment(sims[g[0]].deployment, sim.deployment):
                g.append(i)
                break
        else:
            groups.append([i])
    err: dict[tuple[str, str, int], tuple[FloatArray, FloatArray]] = {}
    ids = [BASELINE_ID, *(meth.id for meth in all_methods)]
    if cfg.with_bounds:
        ids += list(BOUND_IDS)
        ids += [PCRB_PREFIX + meth.id for meth in flight_methods]
    for sc in cfg.scenarios:
        for mid in ids:
            for k in cfg.ks:
                err[(sc.name, mid, k)] = (np.full(m, np.nan), np.full(m, np.nan))
    k_groups = window_length_groups(cfg.ks, cfg.sim_k)
    for g in groups:
        dep = sims[g[0]].deployment
        chunk = max(1, CHUNK_WINDOWS // (len(g) * len(cfg.ks)))
        # the flight methods need every window; the others only the kept ones, which the
        # simulator then yields alone (the same arrays, the unused occasions not computed)
        every = 1 if flight_methods else stride
        streams = [sims[i].batches(chunk_windows=chunk * stride, every=every) for i in g]
        at = 0
        flights: list[list[WindowBatch]] = [[] for _ in g]
        for parts in zip(*streams, strict=True):
            if flight_methods:
                for fl, p in zip(flights, parts, strict=True):
                    fl.append(p)
            took = [p.take(np.arange(0, len(p), stride)) for p in parts] if every == 1 else parts
            n_c = len(took[0])
            bigs = [
                concat_batches(
                    [mask_leading_instances(last_instances(t, cut), k) for t in took for k in group]
                )
                for cut, group in k_groups
            ]
            outs = _run_batches(cfg, methods, method_pc, pc, bigs, dep)
            for (_, group), out in zip(k_groups, outs, strict=True):
                pieces = [(cfg.scenarios[i].name, k) for i in g for k in group]
                for mid, (e3, eh) in out.items():
                    for j, (name, k) in enumerate(pieces):
                        sl = slice(j * n_c, (j + 1) * n_c)
                        err[(name, mid, k)][0][at : at + n_c] = e3[sl]
                        err[(name, mid, k)][1][at : at + n_c] = eh[sl]
            at += n_c
        assert at == m
        for i, fl in zip(g, flights, strict=True):
            if fl:
                name = cfg.scenarios[i].name
                out_f = _run_flights(flight_methods, method_pc, pc, concat_batches(fl), dep, stride)
                for mid, (e3, eh) in out_f.items():
                    if mid.startswith(PCRB_PREFIX) and not cfg.with_bounds:
                        continue
                    for k in cfg.ks:
                        if mid.startswith(PCRB_PREFIX):
                            # the windows of the other bound rows (where the bounds are local)
                            local = np.isfinite(err[(name, BOUND_IDS[0], k)][0])
                            err[(name, mid, k)] = (np.where(local, e3, np.nan), eh)
                        else:
                            err[(name, mid, k)] = (e3, eh)
    summ: dict[str, dict[str, float]] = {}
    if index < SUMMARY_DEPLOYMENTS:
        for sc, sim in zip(cfg.scenarios, sims, strict=True):
            summ[sc.name] = {
                key: val for key, val in sim.summary().items() if isinstance(val, float)
            }
    return _DeploymentErrors(index, err, summ)


def _run_batches(
    cfg: StudyConfig,
    methods: Sequence[Method],
    method_pc: Mapping[str, PipelineConfig],
    pc: PipelineConfig,
    batches: Sequence[WindowBatch],
    dep: Deployment,
) -> list[dict[str, tuple[FloatArray, FloatArray]]]:
    """Baseline, methods and bounds on each batch: ``id -> (err_3d_m, err_h_m)`` (bounds: PEBs).

    The batches are one deployment's windows cut to different lengths
    (:func:`window_length_groups`); the snapshot fixes of all of them (the baseline and the
    snapshot methods of the study's own configuration) come from one solver call.
    """
    with warnings.catch_warnings():
        # RSTD instances with no valid neighbour (the masked ones) make prepare() take the
        # median of an empty set; the value is never used (the instance is not valid).
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        preps = [prepare(batch, dep, pc) for batch in batches]
    # the study uses the positions only: no covariances (the same positions, less work)
    shared = [m for m in methods if m.chain.estimator == "snapshot" and method_pc[m.id] is pc]
    snaps = run_snapshot_chains_of(
        list(zip(batches, preps, strict=True)),
        dep,
        [BASELINE, *(m.chain for m in shared)],
        pc,
        covariance=False,
    )
    return [
        _batch_errors(cfg, methods, method_pc, pc, batch, dep, prep, snap, shared)
        for batch, prep, snap in zip(batches, preps, snaps, strict=True)
    ]


def _batch_errors(
    cfg: StudyConfig,
    methods: Sequence[Method],
    method_pc: Mapping[str, PipelineConfig],
    pc: PipelineConfig,
    batch: WindowBatch,
    dep: Deployment,
    prep: Prepared,
    snap: Sequence[ChainResult],
    shared: Sequence[Method],
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Return the errors of one batch, given the fixes ``snap`` of the baseline and ``shared``."""
    out: dict[str, tuple[FloatArray, FloatArray]] = {}
    results = {BASELINE_ID: snap[0], **{m.id: r for m, r in zip(shared, snap[1:], strict=True)}}
    wins = [m for m in methods if m.chain.estimator == "window"]
    if len(wins) > 1 and len(wins) * batch.valid.size <= MERGE_WINDOW_VALUES:
        fits = run_window_chains(
            batch, dep, [(m.chain, method_pc[m.id]) for m in wins], prep, covariance=False
        )
        results.update({m.id: r for m, r in zip(wins, fits, strict=True)})
    for mid in (BASELINE_ID, *(m.id for m in methods)):
        res = results.get(mid)
        if res is None:
            meth = next(m for m in methods if m.id == mid)
            res = run_chain(batch, dep, meth.chain, method_pc[mid], prep, covariance=False)
        assert res.errors is not None
        out[mid] = (res.errors["err_3d_m"], res.errors["err_h_m"])
    if cfg.with_bounds:
        assert batch.truth_pos_m is not None
        lo, hi = height_limits(
            dep.positions_m,
            pc.side_of(dep),
            pc.z_min_m,
            pc.z_max_m,
        )
        z = batch.truth_pos_m[:, -1, 2]
        pb, pp = position_bounds_priors(
            batch, dep, prep, velocity_prior_sigmas_mps=(None, cfg.bound_prior_sigma_mps)
        )
        # the bounds are local (the height constraint cannot bind) only where the truth is more
        # than LOCAL_BOUND_SIGMAS vertical snapshot-bound sigmas from both height limits; the
        # window bounds are smaller, so they are local there too, and the set is the same for
        # every K (the latest instance is)
        sv = bounds.peb_vertical_m(pb.snapshot)
        local = (z - lo > LOCAL_BOUND_SIGMAS * sv) & (hi - z > LOCAL_BOUND_SIGMAS * sv)
        for bid, peb, peb_h in (
            (BOUND_IDS[0], pb.snapshot_peb_m, pb.snapshot_peb_h_m),
            (BOUND_IDS[1], pb.window_peb_m, pb.window_peb_h_m),
            (BOUND_IDS[2], pp.window_peb_m, pp.window_peb_h_m),
        ):
            out[bid] = (np.where(local, peb, np.nan), np.where(local, peb_h, np.nan))
    return out


def _run_flights(
    methods: Sequence[Method],
    method_pc: Mapping[str, PipelineConfig],
    pc: PipelineConfig,
    flight: WindowBatch,
    dep: Deployment,
    stride: int,
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Run the tracker and smoother methods on one deployment's whole flight.

    Returns ``id -> (err_3d_m, err_h_m)`` of the study's windows (every ``stride``-th),
    ``[windows_per_deployment]``, and for each method ``pcrb-<id> -> (posterior CRB, NaN)`` (the
    RMS position bound ``sqrt(trace)``, m, of the tracking problem at the same windows).

    ``flight`` holds every simulated window of the deployment in time order, back-to-back (hop =
    K, so every PRS occasion of the flight once, with all its instances), the skipped windows
    between the study's ones included. Each method runs on it through :func:`run_chain` with a
    fresh :class:`~tdoa_cli.estimation.track.TrackState` (a new tracker per deployment and
    scenario; the smoother smooths the whole flight). A window's fix is the posterior at its
    latest instance: the instance, truth and measurements up to it are those the window
    methods and the baseline see for that window, so the runs stay paired; the fix does not
    depend on the window length ``k`` (the tracker has the whole history before it; the smoother
    also the rest of the flight), so it is reported at every ``k``.
    """
    from tdoa_cli.estimation.track import TrackState, config_for

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        prep = prepare(flight, dep, pc)
    used = np.arange(0, len(flight), stride)
    out: dict[str, tuple[FloatArray, FloatArray]] = {}
    for meth in methods:
        cfg = method_pc[meth.id]
        state = TrackState(meth.chain.estimator, config_for(meth.chain.motion_model or None))
        res = run_chain(flight, dep, meth.chain, cfg, prep, state)
        assert res.errors is not None
        out[meth.id] = (res.errors["err_3d_m"][used], res.errors["err_h_m"][used])
        out[PCRB_PREFIX + meth.id] = (state.last_pcrb_m[used], np.full(used.size, np.nan))
    return out


def _deployment_task(index: int, cfg: StudyConfig) -> _DeploymentErrors:
    """One Dask task: deployment ``index`` (the configuration is scattered once)."""
    return _run_deployment(cfg, index)


def _dask_results(
    cfg: StudyConfig, n_dep: int, scheduler: str | None, workers: int | None
) -> Iterator[_DeploymentErrors]:
    """Yield the deployments' results from a Dask cluster, as they finish.

    The cluster is the scheduler at ``scheduler``, or a local cluster of ``workers``
    single-threaded worker processes (:func:`tdoa_cli.analysis.cluster.dask_client`).
    """
    with dask_client(scheduler, workers) as client:
        from dask.distributed import as_completed

        cfg_future = client.scatter(cfg, broadcast=True)
        futures = client.map(_deployment_task, range(n_dep), cfg=cfg_future, pure=False)
        for fut in as_completed(futures):
            yield fut.result()
            fut.release()


#: signals that stop the parent (``cli/main.py``); blocked while the pool spawns its workers,
#: so a worker is born with them blocked and never sees them before :func:`_pool_worker_init`
_POOL_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: ``prctl`` option: the signal the kernel sends a process when its parent dies (linux/prctl.h)
_PR_SET_PDEATHSIG = 1
#: how often a worker without ``prctl`` checks that its parent still lives [s]
_PARENT_POLL_S = 0.5
#: how long the parent waits for a worker to end after SIGTERM before it sends SIGKILL [s]
_WORKER_TERM_WAIT_S = 5.0
#: how often the waiting parent wakes up to run signal handlers that landed on another thread [s]
_POOL_WAIT_S = 1.0


def _watch_parent(parent_pid: int) -> None:
    """End this worker when its parent is gone (a watchdog for systems without ``prctl``)."""
    while os.getppid() == parent_pid:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)


def _pool_worker_init(parent_pid: int) -> None:
    """Set up a worker process: it ignores Ctrl-C and dies with its parent.

    SIGINT is ignored (a terminal sends Ctrl-C to the whole process group; the parent handles
    it and ends the workers, so the user sees one line). On Linux the kernel sends SIGTERM to
    the worker when the parent dies (``prctl(PR_SET_PDEATHSIG)``), even by SIGKILL; elsewhere a
    daemon thread polls ``os.getppid()``. SIGTERM and SIGHUP keep their default action (end).
    """
    if hasattr(signal, "pthread_sigmask"):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _POOL_STOP_SIGNALS)
    else:  # pragma: no cover - Windows
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    armed = False
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _end_pool(pool: Any) -> None:
    """Cancel the pending deployments and end the workers now (they may be mid-deployment)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            proc.terminate()
    deadline = time.monotonic() + _WORKER_TERM_WAIT_S
    for proc in processes:
        with contextlib.suppress(OSError, ValueError, AttributeError, AssertionError):
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join()
    # The pool's manager thread ends once it has seen its workers gone (it closes its wakeup
    # pipe as it goes). It is joined here, not left to the interpreter's exit: there
    # concurrent.futures' exit hook wakes it through that pipe without a lock (Python 3.11), and
    # when the thread was closing the pipe at that moment, a stopped command printed a threading
    # traceback after its one line.
    if manager is not None and manager.is_alive():
        manager.join(_WORKER_TERM_WAIT_S)


def _pool_results(
    cfg: StudyConfig, n_dep: int, jobs: int, teardown: list[threading.Thread] | None = None
) -> Generator[_DeploymentErrors, None, None]:
    """Yield the deployments' results from ``jobs`` local worker processes (``spawn``), as they finish.

    When the caller stops early (an exception such as Ctrl-C or the CLI's SIGTERM/SIGHUP stop,
    or a failed deployment) the pending deployments are cancelled and the workers terminated at
    once instead of running the rest of the study; the workers also die with the parent.
    Once every result is in, the workers are told to exit without waiting for them; the thread
    that joins them is appended to ``teardown`` (the caller joins it when it is done).
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_pool_worker_init, initargs=(os.getpid(),)
    )
    finished = False
    try:
        # workers (and the pool's threads) inherit the block: a signal meant for the parent
        # reaches its main thread, and a worker never sees Ctrl-C before it ignores it
        with spawn_with_signals_blocked(_POOL_STOP_SIGNALS):
            pending = {pool.submit(_run_deployment, cfg, d) for d in range(n_dep)}
        while pending:
            done, pending = wait(pending, timeout=_POOL_WAIT_S, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
        finished = True
    finally:
        if finished:
            # every result is in: the workers are told to exit, and the parent aggregates while
            # they tear their interpreters down (0.1-0.4 s of wall time otherwise spent waiting);
            # the pool's manager thread joins them, and run_study joins that thread before it
            # returns: left to the interpreter's exit, a Ctrl-C in that join printed a
            # KeyboardInterrupt traceback after the command had ended (exit 0)
            manager = getattr(pool, "_executor_manager_thread", None)
            pool.shutdown(wait=False)
            if manager is not None and teardown is not None:
                teardown.append(manager)
        else:
            _end_pool(pool)


def run_study(
    cfg: StudyConfig,
    progress: ProgressFn | None = None,
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    workers: int | None = None,
) -> StudyResult:
    """Run the Monte Carlo study of ``cfg``.

    Deterministic for a given configuration and seed, whatever ``jobs``, ``scheduler`` or
    ``workers``.

    ``jobs`` > 1 runs the deployments in that many worker processes (``spawn`` start method).
    ``scheduler`` (an address such as ``tcp://host:8786``) runs them as tasks of that Dask
    cluster, ``workers`` on a local Dask cluster of that many processes (both need the ``dask``
    extra; ``docs/cluster.md``). Every deployment is computed alone and stored at its index, so
    the results do not depend on where or in which order the deployments ran.
    ``progress(done, total)`` is called after each deployment of each scenario. Raises
    :class:`ConfigError` for invalid options (see :func:`validate_study`).
    """
    validate_study(cfg)
    jobs = _check_int("jobs", jobs, 1, 256)
    if workers is not None:
        workers = _check_int("workers", workers, 1, 4096)
    if scheduler is not None and workers is not None:
        raise ConfigError(
            "--scheduler and --workers exclude each other: a remote cluster has its own workers",
            option="workers",
        )
    if (scheduler is not None or workers is not None) and jobs != 1:
        raise ConfigError(
            "--jobs counts local processes: leave it out with --scheduler or --workers",
            option="jobs",
        )
    t_start = time.perf_counter()
    methods = _unique_methods(cfg.methods)
    n_dep, m = cfg.effective_deployments, cfg.windows_per_deployment
    store = _Store(cfg.runs)
    summ_by_index: dict[int, dict[str, dict[str, float]]] = {}
    teardown: list[threading.Thread] = []  # threads that join the local pool's exiting workers
    total = n_dep
    if progress is not None:
        progress(0, total)

    def collect(res: _DeploymentErrors, done: int) -> None:
        sl = slice(res.index * m, (res.index + 1) * m)
        for ekey, (e3, eh) in res.err.items():
            store.put(ekey, sl, e3, eh)
        if res.summary:
            summ_by_index[res.index] = res.summary
        if progress is not None:
            progress(done, total)

    if scheduler is not None or workers is not None:
        for i, res in enumerate(_dask_results(cfg, n_dep, scheduler, workers)):
            collect(res, i + 1)
    elif jobs == 1 or total == 1:
        for d in range(n_dep):
            collect(_run_deployment(cfg, d), d + 1)
    else:
        # closed at once when collect raises (a signal may land there), not when collected
        with contextlib.closing(_pool_results(cfg, n_dep, min(jobs, total), teardown)) as results:
            for i, res in enumerate(results):
                collect(res, i + 1)
    info: dict[str, dict[str, float]] = {}
    for sc in cfg.scenarios:
        per = [summ_by_index[i][sc.name] for i in sorted(summ_by_index)]
        keys = sorted({key for p in per for key in p})
        info[sc.name] = {key: float(np.mean([p[key] for p in per if key in p])) for key in keys}
    rows = _aggregate(cfg, methods, store)
    for thread in teardown:  # the local pool's workers have exited when the study returns
        thread.join()
    return StudyResult(
        config=cfg,
        rows=rows,
        errors=store.err3,
        scenario_info=info,
        elapsed_s=time.perf_counter() - t_start,
    )


def _aggregate(cfg: StudyConfig, methods: Sequence[Method], store: _Store) -> list[dict[str, Any]]:
    weights = _bootstrap_weights(cfg)
    entries: list[tuple[str, str, str]] = [(BASELINE_ID, "baseline", BASELINE.label)]
    entries += [(m.id, "method", m.label) for m in methods]
    if cfg.with_bounds:
        prior = f"{cfg.bound_prior_sigma_mps[0]:g},{cfg.bound_prior_sigma_mps[1]:g}"
        entries += [
            (BOUND_IDS[0], "bound", "RMS PEB of the latest instance (CRB, unbiased snapshot)"),
            (
                BOUND_IDS[1],
                "bound",
                "RMS PEB of an unbiased window estimator, velocity unknown, no prior (CRB)",
            ),
            (
                BOUND_IDS[2],
                "bound",
                f"RMS PEB, Bayesian bound averaged over a zero-mean velocity prior sigma {prior} "
                "m/s (the simulated velocities are not drawn from it)",
            ),
        ]
        entries += [
            (
                PCRB_PREFIX + m.id,
                "bound",
                f"RMS posterior CRB of the tracking problem for {m.id} (Tichavsky recursion over "
                "the flight; constant-velocity model with the tracker's acceleration PSD, "
                "reported variances taken as true)",
            )
            for m in methods
            if m.chain.estimator in FLIGHT_ESTIMATORS
        ]
    rms_cfg = replace(cfg, statistic="rmse")
    # every row's inputs first, then each statistic for all rows at once (_ratio_ci_many,
    # _finite_stats_many: the same values as row by row, with fewer numpy calls)
    specs: list[tuple[Scenario, int, str, str, str]] = []
    for sc in cfg.scenarios:
        for k in cfg.ks:
            specs += [(sc, k, mid, role, label) for mid, role, label in entries]
    e3s = np.stack([store.err3[(sc.name, mid, k)] for sc, k, mid, _, _ in specs])
    ehs = np.stack([store.errh[(sc.name, mid, k)] for sc, k, mid, _, _ in specs])
    bases = np.stack([store.err3[(sc.name, BASELINE_ID, k)] for sc, k, _, _, _ in specs])
    is_bound = np.array([role == "bound" for _, _, _, role, _ in specs], dtype=bool)
    stats3 = _finite_stats_many(e3s)
    mean_h = _finite_stats_many(ehs)[0]
    base_mean = _finite_stats_many(bases)[0]
    ratio = np.empty(len(specs))
    lo = np.empty(len(specs))
    hi = np.empty(len(specs))
    n_ok = np.empty(len(specs), dtype=np.int64)
    for sel, row_cfg in ((~is_bound, cfg), (is_bound, rms_cfg)):
        ratio[sel], lo[sel], hi[sel], n_ok[sel] = _ratio_ci_many(
            e3s[sel], bases[sel], weights, row_cfg
        )
    # RMSE ratio over the windows the bound rows use (where the bounds are local)
    if cfg.with_bounds:
        local = np.stack(
            [np.isfinite(store.err3[(sc.name, BOUND_IDS[0], k)]) for sc, k, _, _, _ in specs]
        )
        masked = np.where(local, e3s, np.nan)
    else:
        masked = e3s
    rmse_ratio = np.where(is_bound, ratio, _ratio_ci_many(masked, bases, None, rms_cfg)[0])
    unsolved = np.count_nonzero(~np.isfinite(e3s), axis=1)
    rows: list[dict[str, Any]] = []
    for i, (sc, k, mid, role, label) in enumerate(specs):
        rows.append(
            {
                "scenario": sc.name,
                "altitude_m": sc.altitude_m,
                "speed_kmh": sc.speed_kmh,
                "kind": cfg.kind,
                "k": k,
                "method": mid,
                "role": role,
                "label": label,
                "statistic": rms_cfg.statistic if role == "bound" else cfg.statistic,
                "norm_err": float(ratio[i]),
                "ci_low": float(lo[i]),
                "ci_high": float(hi[i]),
                "norm_rmse": float(rmse_ratio[i]),
                "mean_err_3d_m": float(stats3[0][i]),
                "mean_err_h_m": float(mean_h[i]),
                "median_err_3d_m": float(stats3[1][i]),
                "rmse_3d_m": float(stats3[2][i]),
                "p90_err_3d_m": float(stats3[3][i]),
                "base_mean_err_3d_m": float(base_mean[i]),
                "n_runs": int(n_ok[i]),
                "n_unsolved": int(unsolved[i]),
            }
        )
    return rows


# --------------------------------------------------------------------------------------------
# the figure


def plot_study(result: StudyResult, path: str, *, force: bool = False) -> None:
    """Draw the Fig. 3 panels to ``path`` (PNG); an existing ``path`` is replaced only with ``force``.

    One panel per scenario, the normalised error against K, one line per method with its interval as
    a band, the baseline at 1 and the bounds dashed. Needs matplotlib (the ``plot`` extra); raises
    :class:`MissingExtraError` without it.
    """
    require_matplotlib("--plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = result.config
    n = len(cfg.scenarios)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.2), squeeze=False, sharey=True)
    cmap = plt.get_cmap("tab10")
    palette = [cmap(i) for i in (0, 1, 2, 3, 4, 5, 6, 8, 9)]  # tab10 without its grey
    ids = [m.id for m in _unique_methods(cfg.methods)]
    for ax, sc in zip(axes[0], cfg.scenarios, strict=True):
        rows = result.rows_for(sc.name)
        ks = np.array(cfg.ks)
        for i, mid in enumerate(ids):
            r = [x for x in rows if x["method"] == mid]
            y = np.array([x["norm_err"] for x in r], dtype=float)
            lo = np.array([x["ci_low"] for x in r], dtype=float)
            hi = np.array([x["ci_high"] for x in r], dtype=float)
            col = palette[i % len(palette)]
            lw = 2.6 if mid == "ages" else 1.5
            ax.plot(ks, y, marker="o", ms=3, lw=lw, color=col, label=mid)
            if np.isfinite(lo).any():
                ax.fill_between(ks, lo, hi, color=col, alpha=0.18, lw=0)
        ax.axhline(1.0, color="0.3", lw=1.0, label=f"{BASELINE_ID} (no denoising)")
        styles = {BOUND_IDS[0]: ":", BOUND_IDS[1]: "--", BOUND_IDS[2]: "-."}
        for bid in BOUND_IDS if cfg.with_bounds else ():
            r = [x for x in rows if x["method"] == bid]
            y = np.array([x["norm_err"] for x in r], dtype=float)
            # a bound row is RMS PEB / RMSE of the baseline over the local runs, whatever the
            # statistic of the method lines: the label says so
            ax.plot(
                ks, y, color="k", ls=styles[bid], lw=1.2, label=f"{bid} (RMS PEB / RMSE, local)"
            )
        ax.set_title(f"{sc.name}: {sc.altitude_m:g} m, {sc.speed_kmh:g} km/h")
        ax.set_xlabel("window length K (PRS occasions)")
        ax.set_xticks(ks)
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel(f"normalised error ({cfg.statistic} 3-D error / {BASELINE_ID})")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), frameon=False)
    fig.suptitle(
        f"{cfg.runs} runs per point ({cfg.effective_deployments} deployments), {cfg.kind}, "
        f"{int(100 * cfg.ci)} % paired-bootstrap bands",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    from tdoa_cli.io.textout import atomic_text, image_format

    try:
        with atomic_text(path, force=force, binary=True) as fh:
            fig.savefig(fh, format=image_format(path, "--plot"), dpi=110)
    finally:
        plt.close(fig)
