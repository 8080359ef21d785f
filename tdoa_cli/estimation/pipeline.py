"""The one place that composes quality reports, filters and solvers over batches of windows.

``denoise`` (from a log) and ``evaluate`` (from the simulator, no file in between) both call
:func:`run_chain`, so the science cannot drift between them.

For a batch: reported times become metres after RTD removal (:func:`corrected_ranges_m`), the
quality reports become variances (:func:`measurement_variance_m2`, unknown ones filled), the filter
chain runs per gNB over the K instances, and the solver fixes the latest instance. The window
estimator (``estimator="window"``) replaces filter + snapshot solve by one fit of position and
velocity to all K x N measurements.

Pair batches (kind ``pair``, UWB TDoA): the columns are anchor pairs (``WindowBatch.pairs``),
the filters run per pair over the window's instances, and the snapshot fix uses each pair's
latest valid filtered value in the window (an instance of random pairs may hold one pair only),
weighted by its own variance, with no reference and no bias elimination.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation import bounds, filters, robust, solve
from tdoa_cli.estimation.window import fixes_rows, solve_window_priors
from tdoa_cli.model.batch import (
    RECEIVER_SIDES,
    Deployment,
    Fixes,
    ReceiverSide,
    WindowBatch,
    corrected_ranges_m,
    position_errors,
)
from tdoa_cli.model.constants import C_MPS
from tdoa_cli.model.quality import (
    DEFAULT_SIGMA_M,
    MIN_VARIANCE_M2,
    WEIGHT_SOURCES,
    fill_unknown_variance,
    measurement_variance_m2,
    robust_sigma_per_gnb_m,
)

ESTIMATORS: tuple[str, ...] = ("snapshot", "window", "track", "smooth")
SOLVERS: tuple[str, ...] = ("gn", "gd")
#: chain id of the window estimator (it replaces filter + snapshot solve)
WINDOW_CHAIN_ID = "window-ls"
BASELINE_ID = "latest"


@dataclass(frozen=True)
class Chain:
    """A filter chain (resolved parameters) and how its result is solved.

    ``chain_id`` names the output topics (``/tdoa/estimate/<chain_id>``); ``label`` holds every
    parameter in effect, e.g. ``ages(alpha=0.8)``.
    """

    filters: tuple[tuple[str, Mapping[str, object]], ...]
    chain_id: str
    label: str
    estimator: str = "snapshot"
    #: the tracker's motion model (``track``/``smooth``; :data:`tdoa_cli.estimation.track.MOTION_MODELS`)
    motion_model: str = ""


def make_chain(
    steps: Sequence[tuple[str, Mapping[str, object]]],
    *,
    estimator: str = "snapshot",
    chain_id: str | None = None,
    velocity_prior_sigma_mps: tuple[float, float] | None = None,
    motion_model: str | None = None,
) -> Chain:
    """Validate a chain; unknown filters or parameters raise ConfigError naming them.

    ``motion_model`` (``track``/``smooth`` only): ``cv`` or ``imm`` (None: the default).
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    if estimator == "window":
        prior = (
            "none"
            if velocity_prior_sigma_mps is None
            else f"{velocity_prior_sigma_mps[0]:g},{velocity_prior_sigma_mps[1]:g}"
        )
        return Chain(
            (),
            chain_id or WINDOW_CHAIN_ID,
            f"window-ls(velocity_prior_sigma_mps={prior})",
            "window",
        )
    if estimator in ("track", "smooth"):
        from tdoa_cli.estimation import track

        cfg = track.config_for(motion_model)
        return Chain(
            (),
            chain_id or estimator,
            track.chain_label(estimator, cfg),
            estimator,
            cfg.motion_model,
        )
    if not steps:
        steps = [(BASELINE_ID, {})]
    resolved = tuple((name, filters.resolve_params(name, given)) for name, given in steps)
    label = filters.chain_label(list(resolved))
    cid = chain_id or "+".join(name for name, _ in resolved)
    if not re.fullmatch(r"[A-Za-z0-9_.+\-]+", cid):
        raise ConfigError(f"chain name may hold letters, digits and _ . + - only, got {cid!r}")
    return Chain(resolved, cid, label, "snapshot")


BASELINE = Chain(((BASELINE_ID, {}),), BASELINE_ID, BASELINE_ID)

#: How the reference's share of an RSTD's reported total variance is found (timing quality only;
#: SNR and RSRP report each gNB's own quality). ``estimate``: the share ``q`` of the smallest
#: total of each instance, estimated from the batch's own data (the covariance between the
#: detrended RSTDs of different neighbours in one instance is the reference's variance,
#: :func:`reference_share_estimate`); ``half-min``: ``q = 1/2`` (the reading before, which
#: assumes the best neighbour is measured as well as the reference). docs/solvers.md.
RSTD_REFERENCE_SHARES: tuple[str, ...] = ("estimate", "half-min")
#: ``estimate`` needs this many degrees of freedom (neighbour pairs x detrended instances) in a
#: batch; with fewer it falls back to ``half-min``
REFERENCE_SHARE_MIN_DOF = 50
#: the estimated share is kept within these limits (the reference's variance is > 0 and below
#: the smallest total)
REFERENCE_SHARE_LIMITS = (0.05, 0.95)


@dataclass(frozen=True)
class PipelineConfig:
    """Options shared by every chain of a run (all recorded in the output's provenance)."""

    variance_source: str = "snr"
    #: constant ranging sigma (m) of every anchor; given with a quality source it overrides it
    sigma_m: float | None = None
    #: weights of a log without the chosen quality report (:data:`NO_REPORT_FALLBACKS`)
    no_report_weights: str = "log"
    ranging_model: str | None = None  # None: the deployment's recorded model
    processing_gain_db: float | None = None
    rtd_correction: bool = True
    solver: str = "gn"
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    #: TOA: estimate a receiver clock bias per fix (pseudo-range form, :func:`solve.solve`)
    clock_bias: bool = False
    velocity_prior_sigma_mps: tuple[float, float] | None = None
    #: fixes farther than this (m, horizontally from the anchors' centroid, or above the highest /
    #: below the lowest anchor) are implausible and reported unsolved; None: 3 x the site's extent
    gate_m: float | None = None
    #: where the receiver is (above/below/either); None: what the deployment declares
    receiver_side: str | None = None
    #: explicit height bounds (m); None: from the receiver side
    z_min_m: float | None = None
    z_max_m: float | None = None
    #: window estimator: a faster fitted velocity is not determined by the window (m/s)
    max_speed_mps: float = 100.0
    #: outlier-robust solving (:data:`tdoa_cli.estimation.robust.METHODS`): none, huber, cauchy
    #: (IRLS) or fde (fault detection and exclusion of anchors)
    robust: str = "none"
    #: RSTD with timing quality (which reports only each difference's total variance): how the
    #: reference's share is found (:data:`RSTD_REFERENCE_SHARES`)
    rstd_reference_share: str = "estimate"

    def __post_init__(self) -> None:
        if "clock_bias" in self.solver_options:  # a request passes every solver option there
            opts = dict(self.solver_options)
            object.__setattr__(self, "clock_bias", bool(opts.pop("clock_bias")) or self.clock_bias)
            object.__setattr__(self, "solver_options", opts)
        if self.no_report_weights not in NO_REPORT_FALLBACKS:
            raise ConfigError(
                f"weights without quality reports must be one of {', '.join(NO_REPORT_FALLBACKS)}, "
                f"got {self.no_report_weights!r}"
            )
        if self.variance_source not in WEIGHT_SOURCES:
            raise ConfigError(
                f"variance source must be one of {', '.join(WEIGHT_SOURCES)}, got {self.variance_source!r}"
            )
        if self.sigma_m is not None:
            if not (self.sigma_m > 0 and np.isfinite(self.sigma_m)):
                raise ConfigError(f"--sigma-m must be a distance > 0 m, got {self.sigma_m}")
            if self.variance_source == "log":
                raise ConfigError(
                    "--sigma-m sets a constant sigma; it does not go with --variance-source log"
                )
        if self.solver not in SOLVERS:
            raise ConfigError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.gate_m is not None and not (self.gate_m > 0 and np.isfinite(self.gate_m)):
            raise ConfigError(f"plausibility gate must be a distance > 0 m, got {self.gate_m}")
        if self.receiver_side is not None and self.receiver_side not in RECEIVER_SIDES:
            raise ConfigError(
                f"receiver side must be one of {', '.join(RECEIVER_SIDES)}, got {self.receiver_side!r}"
            )
        if not (self.max_speed_mps > 0 and np.isfinite(self.max_speed_mps)):
            raise ConfigError(f"max speed must be > 0 m/s, got {self.max_speed_mps}")
        robust.check_method(self.robust)
        if self.rstd_reference_share not in RSTD_REFERENCE_SHARES:
            raise ConfigError(
                "RSTD reference share must be one of "
                f"{', '.join(RSTD_REFERENCE_SHARES)}, got {self.rstd_reference_share!r}"
            )

    @property
    def source_in_force(self) -> str:
        """The weight source asked for: ``constant`` when ``sigma_m`` is given."""
        return "constant" if self.sigma_m is not None else self.variance_source

    def side_of(self, dep: Deployment) -> ReceiverSide:
        """Return the receiver side in force: the option, else the deployment's declaration."""
        side = self.receiver_side or dep.receiver_side
        return cast(ReceiverSide, side)  # checked in __post_init__ and by the codec

    def geometry_kwargs(self, dep: Deployment) -> dict[str, Any]:
        """Height and gate options of the solvers for ``dep``."""
        return {
            "receiver_side": self.side_of(dep),
            "z_min_m": self.z_min_m,
            "z_max_m": self.z_max_m,
            "gate_m": self.gate_m,
        }

    def as_metadata(self) -> dict[str, str]:
        """Return the provenance of a run.

        ``sigma_m`` and ``robust`` are recorded when given (so plain runs keep their metadata).
        """
        extra = {} if self.sigma_m is None else {"sigma_m": f"{self.sigma_m:g}"}
        if self.robust != "none":
            extra["robust"] = self.robust
        if self.rstd_reference_share != RSTD_REFERENCE_SHARES[0]:
            extra["rstd_reference_share"] = self.rstd_reference_share
        return {
            "variance_source": self.source_in_force,
            "no_report_weights": self.no_report_weights,
            **extra,
            "ranging_model": self.ranging_model or "(from deployment)",
            "processing_gain_db": "(from deployment)"
            if self.processing_gain_db is None
            else f"{self.processing_gain_db:g}",
            "rtd_correction": str(self.rtd_correction).lower(),
            "solver": self.solver,
            "solver_options": ",".join(f"{k}={v}" for k, v in sorted(self.solver_options.items())),
            "clock_bias": str(self.clock_bias).lower(),
            "gate_m": "auto" if self.gate_m is None else f"{self.gate_m:g}",
            "receiver_side": self.receiver_side or "(from deployment)",
            "z_min_m": "auto" if self.z_min_m is None else f"{self.z_min_m:g}",
            "z_max_m": "auto" if self.z_max_m is None else f"{self.z_max_m:g}",
            "max_speed_mps": f"{self.max_speed_mps:g}",
            "velocity_prior_sigma_mps": "none"
            if self.velocity_prior_sigma_mps is None
            else f"{self.velocity_prior_sigma_mps[0]:g},{self.velocity_prior_sigma_mps[1]:g}",
            **extra,
        }


@dataclass
class Prepared:
    """A batch turned into metres and variances, shared by every chain run on it."""

    meas_m: NDArray[np.float64]  # [B,K,N] ranges (toa), range differences (rstd, pair)
    var_m2: NDArray[np.float64]  # [B,K,N] per-gNB variance (finite > 0 where valid)
    filt_var_m2: NDArray[np.float64]  # [B,K,N] variance of each filtered quantity
    valid: NDArray[np.bool_]
    t_s: NDArray[np.float64]
    #: the weight source really used for this batch, e.g. ``snr`` or
    #: ``constant 1 m^2 (no snr quality reports)``
    weights_used: str = ""
    #: ``log`` source: each gNB's estimated sigma (m) and the residuals behind it, ``[N]``
    sigma_by_gnb_m: NDArray[np.float64] | None = None
    sigma_samples: NDArray[np.int64] | None = None
    #: variance (m^2) ``[N]`` of each gNB's RTD residual (:func:`rtd_variance_m2`), or None
    rtd_var_m2: NDArray[np.float64] | None = None
    #: [B] every valid measurement of the window has a quality report (the variances have a
    #: known scale); False where some were filled in (:func:`fill_unknown_variance`) or where a
    #: default constant stands in for missing reports
    scale_known: NDArray[np.bool_] | None = None
    #: the requested quality source is reported by no valid measurement of the batch
    reports_missing: bool = False
    #: the variances are the ``log`` estimate (:func:`_prepare_from_log`)
    from_log: bool = False
    #: RSTD with timing quality: the reference's share of each instance's smallest reported
    #: variance (:data:`RSTD_REFERENCE_SHARES`); None otherwise
    reference_share: float | None = None


#: What a log without the chosen quality report is weighted with: ``log`` (TOA: each anchor's
#: sigma estimated from the log's own residuals, :func:`_prepare_from_log`; other kinds fall
#: back to the constant) or ``constant`` (:data:`DEFAULT_SIGMA_M` squared for every anchor).
#: Default ``log``: equal weights ignore how unequal real anchors are (0.08-0.27 m on the real
#: UWB flight, docs/field-data.md), and the estimate is named in the output.
NO_REPORT_FALLBACKS: tuple[str, ...] = ("log", "constant")


def _constant_label(sigma_m: float) -> str:
    return f"constant {sigma_m**2:g} m^2"


def prepare(batch: WindowBatch, dep: Deployment, cfg: PipelineConfig) -> Prepared:
    """Metres and variances of a batch (see :class:`Prepared`), and which weights were used.

    A quality source whose field no valid measurement of the batch carries gives, with
    ``no_report_weights="log"`` and a TOA log, the ``log`` estimate, else equal weights of
    :data:`DEFAULT_SIGMA_M` squared; either is stated in ``weights_used``. ``log``: see
    :func:`_prepare_from_log`.
    """
    source = cfg.source_in_force
    if source == "log":
        prep = _prepare_from_log(batch, dep, cfg)
    else:
        prep = _prepare(batch, dep, cfg, source)
        if prep.reports_missing and cfg.no_report_weights == "log" and batch.kind == "toa":
            prep = _prepare_from_log(batch, dep, cfg)
            if prep.from_log:
                prep.weights_used = f"log (no {source} quality reports)"
    prep.rtd_var_m2 = rtd_variance_m2(dep, cfg)
    b = len(batch)
    if prep.from_log:
        # the log's own estimate sets the scale (a residual-based estimate, docs/solvers.md)
        prep.scale_known = np.ones(b, dtype=bool)
    elif prep.reports_missing or (source == "constant" and cfg.sigma_m is None):
        # a default constant stands in for reports nobody gave: its scale is not known
        prep.scale_known = np.zeros(b, dtype=bool)
    return prep


def _prepare(batch: WindowBatch, dep: Deployment, cfg: PipelineConfig, source: str) -> Prepared:
    """Metres and variances of a batch from ``source`` (a quality source or ``constant``).

    TOA: ``var`` is each range's variance from the chosen quality source.

    RSTD: the GLS solver needs each gNB's own TOA-level variance, the reference's included
    (``docs/background.md`` §Position bound), and the filters need the variance of each difference,
    ``var_n + var_ref``. From SNR or RSRP both come directly (the reference's column carries its
    report). LPP's timing quality describes the whole RSTD (``sigma^2 = var_n + var_ref``); the
    reference's share is then a share ``q`` of the smallest reported RSTD variance of the
    instance and the rest is the neighbour's: ``q`` estimated from the batch
    (:func:`reference_share_estimate`, ``rstd_reference_share="estimate"``) or ``1/2``
    (``"half-min"``, the reading before); ``docs/solvers.md``.
    """
    meas = corrected_ranges_m(batch, dep, rtd=cfg.rtd_correction)
    valid = batch.valid & np.isfinite(meas)
    b = len(batch)
    if batch.kind != "rstd":  # toa, and pair: a pair's quality describes its own difference
        raw = measurement_variance_m2(
            batch,
            dep,
            source,
            model=cfg.ranging_model,
            processing_gain_db=cfg.processing_gain_db,
            sigma_m=cfg.sigma_m,
        )
        known = _reported(raw, valid)
        var = fill_unknown_variance(raw, valid)
        missing = _reports_missing(source, raw, valid)
        used = _weights_used(source, missing, cfg.sigma_m)
        return Prepared(
            meas, var, var, valid, batch.t_s, used, scale_known=known, reports_missing=missing
        )
    rows = np.arange(b)
    is_ref = np.zeros_like(valid)
    is_ref[rows, :, batch.ref] = True
    with_ref = replace(batch, valid=batch.valid | is_ref)
    raw = measurement_variance_m2(
        with_ref,
        dep,
        source,
        model=cfg.ranging_model,
        processing_gain_db=cfg.processing_gain_db,
        sigma_m=cfg.sigma_m,
    )
    missing = _reports_missing(source, raw, valid)
    used = _weights_used(source, missing, cfg.sigma_m)
    known = _reported(raw, valid)
    if source == "timing-quality":
        rstd_var = fill_unknown_variance(np.where(valid, raw, np.nan), valid)
        smallest = np.min(np.where(valid, rstd_var, np.inf), axis=2)  # [B,K]
        share = 0.5
        if cfg.rstd_reference_share == "estimate":
            q, dof = reference_share_estimate(meas, rstd_var, valid, batch.t_s)
            if dof >= REFERENCE_SHARE_MIN_DOF and np.isfinite(q):
                share = float(np.clip(q, *REFERENCE_SHARE_LIMITS))
        var_ref = share * smallest
        var_ref = np.where(np.isfinite(var_ref), var_ref, 1.0)
        var = np.where(valid, np.maximum(rstd_var - var_ref[:, :, None], MIN_VARIANCE_M2), np.nan)
    else:
        var = fill_unknown_variance(np.where(valid, raw, np.nan), valid)
        var_ref = raw[rows, :, batch.ref]  # [B,K]; NaN where the reference's report is missing
        # an instance without any valid neighbour gets 1 m^2 (it is not used by anything)
        fallback = np.ones((b, batch.shape[1]))
        has = valid.any(axis=2)
        if has.any():
            fallback[has] = np.nanmedian(np.where(valid, var, np.nan)[has], axis=-1)
        var_ref = np.where(np.isfinite(var_ref) & (var_ref > 0), var_ref, fallback)
        var_ref = np.where(np.isfinite(var_ref), var_ref, 1.0)
    var[rows[:, None], np.arange(batch.shape[1])[None, :], batch.ref[:, None]] = var_ref
    filt_var = np.where(valid, var + var_ref[:, :, None], np.nan)
    return Prepared(
        meas,
        var,
        filt_var,
        valid,
        batch.t_s,
        used,
        scale_known=known,
        reports_missing=missing,
        reference_share=share if source == "timing-quality" else None,
    )


def reference_share_estimate(
    meas_m: NDArray[np.float64],
    total_var_m2: NDArray[np.float64],
    valid: NDArray[np.bool_],
    t_s: NDArray[np.float64],
) -> tuple[float, int]:
    """Estimate the reference's share of RSTD variances from the cross-neighbour covariance.

    An RSTD is ``m_n = d_n - d_ref + e_n - e_ref``: the differences of one instance share the
    reference's error, so two neighbours' errors have covariance ``v_ref`` and each its total
    ``t_n = v_n + v_ref`` (the reported timing quality). With the model ``v_ref,k = q min_n t_kn``
    (the reference's variance a fixed share of the instance's smallest total), ``q`` is the one
    unknown. Per window, each neighbour's series is detrended by a straight line over the
    instances (the motion; residual projector ``P``), and for two neighbours ``i != j``,
    ``E[sum_k r_ki r_kj] = q sum_k P_kk m_k``. ``q`` is the weighted ratio of the sums of these
    products and of their expectations per unit ``q``, over all pairs and windows of the batch
    (a moment estimator), weights ``1 / (t_i t_j)`` (the products' variance is about
    ``t_i t_j``).

    Parameters
    ----------
    meas_m : ndarray, shape (B, K, N)
        Range differences (m); the reference column is not valid.
    total_var_m2 : ndarray, shape (B, K, N)
        Reported variance of each difference (m^2), finite where ``valid``.
    valid : ndarray of bool, shape (B, K, N)
        Valid differences.
    t_s : ndarray, shape (B, K)
        Instance times (s).

    Returns
    -------
    q : float
        The estimated share (NaN without data); not clipped.
    dof : int
        Degrees of freedom behind it: neighbour pairs times (instances - 2), summed over the
        windows used.

    Notes
    -----
    A window enters with the instances that have a valid difference and the neighbours valid in
    all of them (at least 3 instances and 2 neighbours).
    """
    inst = np.asarray(valid.any(axis=2), dtype=bool)  # [B, K]
    cols = np.asarray(np.all(valid | ~inst[:, :, None], axis=1) & valid.any(axis=1), dtype=bool)
    n_inst = inst.sum(axis=1)
    n_cols = cols.sum(axis=1)
    use = (n_inst >= 3) & (n_cols >= 2)
    if not use.any():
        return float("nan"), 0
    inst, cols = inst[use], cols[use]
    mask = inst[:, :, None] & cols[:, None, :]
    t = np.where(inst, t_s[use], 0.0)
    tbar = t.sum(axis=1) / inst.sum(axis=1)
    x = np.stack([inst.astype(np.float64), np.where(inst, t - tbar[:, None], 0.0)], axis=2)
    xtx = np.einsum("bki,bkj->bij", x, x)
    proj = np.eye(x.shape[1])[None] * inst[:, :, None] - np.einsum(
        "bki,bij,blj->bkl", x, np.linalg.pinv(xtx), x
    )  # [B, K, K] residual projector on the window's instances
    y = np.where(mask, meas_m[use], 0.0)
    r = np.einsum("bkl,bln->bkn", proj, y)
    tot = np.where(mask, total_var_m2[use], 0.0)
    tmean = tot.sum(axis=1) / inst.sum(axis=1)[:, None]
    a = np.where(cols, 1.0 / np.where(cols & (tmean > 0), tmean, 1.0), 0.0)  # [B, N]
    ar = np.einsum("bkn,bn->bk", r, a)
    cross = 0.5 * ((ar**2).sum(axis=1) - np.einsum("bkn,bn->b", r**2, a**2))
    smallest = np.min(np.where(valid[use], total_var_m2[use], np.inf), axis=2)
    smallest = np.where(inst & np.isfinite(smallest), smallest, 0.0)
    expect = np.einsum("bkk,bk->b", proj, smallest)
    pair_w = 0.5 * (a.sum(axis=1) ** 2 - (a**2).sum(axis=1))
    den = float((pair_w * expect).sum())
    dof = int((n_cols[use] * (n_cols[use] - 1) // 2 * (n_inst[use] - 2)).sum())
    if not den > 0:
        return float("nan"), dof
    return float(cross.sum() / den), dof


def _residual_sigma_m(
    a: NDArray[np.float64],
    meas: NDArray[np.float64],
    ok: NDArray[np.bool_],
    sigma_m: NDArray[np.float64],
    kind: str,
    cfg: PipelineConfig,
    dep: Deployment,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Run one pass of the ``log`` estimate.

    Solve every snapshot ``[I, N]`` with weights ``1/sigma_m^2``, then each gNB's sigma from the
    residuals (see :func:`_prepare_from_log`).
    """
    w = 1.0 / np.where(np.isfinite(sigma_m), sigma_m, DEFAULT_SIGMA_M) ** 2  # [N]
    fixes = solve.solve(
        a,
        np.where(ok, meas, np.nan),
        np.where(ok, 1.0 / w[None, :], np.nan),
        ok,
        kind=kind,
        method=cfg.solver,
        **cfg.geometry_kwargs(dep),
        **_solve_kwargs(cfg),
    )
    pos = np.where(fixes.solved[:, None], fixes.position_m, 0.0)
    diff = pos[:, None, :] - a[None, :, :]
    rng = np.linalg.norm(diff, axis=-1)
    use = ok & fixes.solved[:, None] & (rng > 0)
    jac = np.where(use[..., None], diff / np.where(rng > 0, rng, 1.0)[..., None], 0.0)
    info = np.einsum("bni,n,bnj->bij", jac, w, jac)
    good = np.abs(np.linalg.det(info)) > 1e-12
    inv = np.zeros_like(info)
    inv[good] = np.linalg.inv(info[good])
    lev = np.einsum("bni,bij,bnj->bn", jac, inv, jac) * w[None, :]  # weighted hat diagonal
    use = use & good[:, None] & (lev < 0.99)
    stud = np.where(use, (meas - rng) / np.sqrt(np.clip(1.0 - lev, 1e-6, None)), np.nan)
    return robust_sigma_per_gnb_m(stud, use)


def _reports_missing(source: str, raw: NDArray[np.float64], valid: NDArray[np.bool_]) -> bool:
    """Tell whether no valid measurement of the batch carries the quality source ``source``."""
    if source == "constant":
        return False
    known = valid & np.isfinite(raw) & (raw > 0)
    return bool(valid.any() and not known.any())


def _weights_used(source: str, missing: bool, sigma_m: float | None) -> str:
    """Return what the weights of a batch really came from (see :attr:`Prepared.weights_used`)."""
    if source == "constant":
        return _constant_label(DEFAULT_SIGMA_M if sigma_m is None else sigma_m)
    if missing:
        return f"{_constant_label(DEFAULT_SIGMA_M)} (no {source} quality reports)"
    return source


def _prepare_from_log(batch: WindowBatch, dep: Deployment, cfg: PipelineConfig) -> Prepared:
    """``log`` weights: each gNB's ranging sigma estimated from this batch's own residuals.

    Every instance of every window is solved alone, first with equal weights; each residual is
    studentised, ``r_n / sqrt(1 - h_nn)`` with ``h_nn`` the weighted leverage of the fit (with 3
    unknowns the leverages sum to 3, so this is the per-anchor form of the ``n / (n - 3)``
    correction of a residual variance); each gNB's sigma is the MAD-based
    :func:`robust_sigma_per_gnb_m` over the batch's solved instances. Every measurement of a
    gNB then gets that variance and the chains solve again with it. One pass only: with unequal
    noise the equal-weight residuals smear the noisy anchors' error into the precise ones', so
    the estimates are pulled towards a common level (``docs/solvers.md``); iterating to the
    fixed point removes that in simulation but collapses onto a few anchors on real data.
    TOA logs only.
    """
    if batch.kind != "toa":
        raise ConfigError(
            f"--variance-source log supports TOA logs only; use constant (--sigma-m) for "
            f"{batch.kind} logs"
        )
    base = _prepare(
        batch, dep, replace(cfg, variance_source="constant", sigma_m=DEFAULT_SIGMA_M), "constant"
    )
    a = dep.positions_m
    n = a.shape[0]
    meas = base.meas_m.reshape(-1, n)  # every instance of every window is one snapshot
    ok = base.valid.reshape(-1, n)
    sigma = np.full(n, DEFAULT_SIGMA_M)
    count = np.zeros(n, dtype=np.int64)
    sigma, count = _residual_sigma_m(a, meas, ok, sigma, batch.kind, cfg, dep)
    if not np.isfinite(sigma).any():
        base.weights_used = (
            f"{_constant_label(DEFAULT_SIGMA_M)} (log estimate: too few solved fixes)"
        )
        return base
    raw = np.where(base.valid, (sigma**2)[None, None, :], np.nan)
    var = fill_unknown_variance(raw, base.valid)
    return Prepared(
        base.meas_m, var, var, base.valid, batch.t_s, "log", sigma, count, from_log=True
    )


def _reported(var_m2: NDArray[np.float64], valid: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """[B]: every valid measurement of the window has a reported (finite, > 0) variance."""
    with np.errstate(invalid="ignore"):
        bad = valid & ~(np.isfinite(var_m2) & (var_m2 > 0))
    return np.asarray(~bad.reshape(len(bad), -1).any(axis=1), dtype=bool)


@dataclass
class ChainResult:
    """One chain over a batch: its fixes, denoised latest ranges and, with truth, fix errors."""

    chain: Chain
    fixes: Fixes
    denoised_m: NDArray[np.float64]  # [B,N] at the latest instance
    errors: (
        dict[str, NDArray[np.float64]] | None
    )  # err_*_m [B] against truth at the latest instance


def _solve_kwargs(cfg: PipelineConfig) -> dict[str, Any]:
    return {**cfg.solver_options, "clock_bias": cfg.clock_bias}


def column_anchors(
    batch: WindowBatch, dep: Deployment
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Return the anchor of each column of ``batch`` (``[N, 3]``), and the solvers' extra keyword.

    The keyword is for pair batches (``anchors_b_m``, the B anchor of each pair column).
    """
    if batch.kind != "pair":
        return dep.positions_m, {}
    ca, cb = batch.pair_cols
    return dep.positions_m[ca], {"anchors_b_m": dep.positions_m[cb]}


def run_chain(
    batch: WindowBatch,
    dep: Deployment,
    chain: Chain,
    cfg: PipelineConfig,
    prepared: Prepared | None = None,
    state: Any = None,
    *,
    covariance: bool = True,
) -> ChainResult:
    """Filter and solve every window of ``batch`` with ``chain``.

    ``state``: the :class:`tdoa_cli.estimation.track.TrackState` that carries a ``track`` or
    ``smooth`` chain from batch to batch (None: this batch alone). ``covariance=False``: the
    caller needs no covariance (the study uses the positions only); the fixes'
    ``covariance_m2`` is then NaN, and the terms only it needs (the filtered-error model's noise
    and lag bias, the window's RTD share) are not computed. Positions and statuses are the same.
    """
    prep = prepared if prepared is not None else prepare(batch, dep, cfg)
    b, _, n = batch.shape
    anchors, extra = column_anchors(batch, dep)
    if chain.estimator in ("track", "smooth"):
        from tdoa_cli.estimation import track

        st = (
            state
            if state is not None
            else track.TrackState(chain.estimator, track.config_for(chain.motion_model or None))
        )
        fixes = st.fixes(*tracker_inputs(batch, dep, cfg, prep))
        denoised = np.full((b, n), np.nan)
    elif chain.estimator == "window":
        if cfg.clock_bias and batch.kind == "toa":
            raise ConfigError(
                f"{chain.chain_id}: the window estimator has no clock-bias term; use a snapshot "
                "method with --clock-bias, or an RSTD log"
            )

        fixes = robust.robust_solve_window(
            anchors,
            prep.meas_m,
            prep.var_m2,
            prep.valid,
            prep.t_s,
            kind=batch.kind,
            robust=cfg.robust,
            scale_known=prep.scale_known,
            ref=batch.ref,
            velocity_prior_sigma_mps=cfg.velocity_prior_sigma_mps,
            max_speed_mps=cfg.max_speed_mps,
            **cfg.geometry_kwargs(dep),
            **extra,
        )
        if prep.rtd_var_m2 is not None and covariance:
            fixes.covariance_m2 = _with_window_offsets(batch, dep, cfg, prep, fixes)
        denoised = np.full((b, n), np.nan)
    else:
        inputs = _snapshot_inputs(batch, dep, chain, cfg, prep, covariance)
        fixes = _snapshot_solve(dep, cfg, [(batch, prep, [inputs])])
        return _snapshot_result(batch, dep, chain, inputs, fixes, covariance)
    if not covariance:
        fixes.covariance_m2 = np.full_like(fixes.covariance_m2, np.nan)
    errors = None
    if batch.truth_pos_m is not None:
        errors = position_errors(fixes.position_m, batch.truth_pos_m[:, -1, :])
    return ChainResult(chain, fixes, denoised, errors)


def run_window_chains(
    batch: WindowBatch,
    dep: Deployment,
    chains: Sequence[tuple[Chain, PipelineConfig]],
    prepared: Prepared | None = None,
    *,
    covariance: bool = True,
) -> list[ChainResult]:
    """Return :func:`run_chain` of each window-estimator chain, with its configuration, on ``batch``.

    Chains whose configurations differ only in the velocity prior (the study's ``window-ls``
    with and without one) are fitted in one call of
    :func:`~tdoa_cli.estimation.window.solve_window_priors` (the windows once per prior), so
    the fit's fixed cost per call and per iteration is paid once; each window is fitted on its
    own, the same as by :func:`run_chain` up to the last bit of a position (numpy's summation
    order depends on the batch's shape). The others (a robust fit, another configuration, the
    TOA clock bias) go through :func:`run_chain` one by one. ``prepared`` must be
    :func:`prepare` of the first chain's configuration (the velocity prior is not used there).
    Raises :class:`ConfigError` for a chain that is not a window estimator.
    """
    for chain, _ in chains:
        if chain.estimator != "window":
            raise ConfigError(f"{chain.chain_id}: not a window chain ({chain.estimator})")
    if not chains:
        return []
    cfg0 = chains[0][1]
    prep = prepared if prepared is not None else prepare(batch, dep, cfg0)
    base = replace(cfg0, velocity_prior_sigma_mps=None)
    together = [
        i
        for i, (_, cfg) in enumerate(chains)
        if replace(cfg, velocity_prior_sigma_mps=None) == base
        and cfg.robust == "none"
        and not (cfg.clock_bias and batch.kind == "toa")
    ]
    out: list[ChainResult | None] = [None] * len(chains)
    if len(together) > 1:
        anchors, extra = column_anchors(batch, dep)
        fixes = solve_window_priors(
            anchors,
            prep.meas_m,
            prep.var_m2,
            prep.valid,
            prep.t_s,
            kind=batch.kind,
            priors=[chains[i][1].velocity_prior_sigma_mps for i in together],
            ref=batch.ref,
            max_speed_mps=base.max_speed_mps,
            **base.geometry_kwargs(dep),
            **extra,
        )
        for i, fx in zip(together, fixes, strict=True):
            chain, cfg = chains[i]
            out[i] = _window_result(batch, dep, chain, cfg, prep, fx, covariance)
    for i, (chain, cfg) in enumerate(chains):
        if out[i] is None:
            out[i] = run_chain(batch, dep, chain, cfg, prep, covariance=covariance)
    return [r for r in out if r is not None]


def _window_result(
    batch: WindowBatch,
    dep: Deployment,
    chain: Chain,
    cfg: PipelineConfig,
    prep: Prepared,
    fixes: Fixes,
    covariance: bool,
) -> ChainResult:
    """Return the :class:`ChainResult` of a window chain from its fixes (as :func:`run_chain`)."""
    if prep.rtd_var_m2 is not None and covariance:
        fixes.covariance_m2 = _with_window_offsets(batch, dep, cfg, prep, fixes)
    if not covariance:
        fixes.covariance_m2 = np.full_like(fixes.covariance_m2, np.nan)
    errors = None
    if batch.truth_pos_m is not None:
        errors = position_errors(fixes.position_m, batch.truth_pos_m[:, -1, :])
    return ChainResult(chain, fixes, np.full(batch.shape[::2], np.nan), errors)


def run_snapshot_chains_of(
    parts: Sequence[tuple[WindowBatch, Prepared | None]],
    dep: Deployment,
    chains: Sequence[Chain],
    cfg: PipelineConfig,
    *,
    covariance: bool = True,
) -> list[list[ChainResult]]:
    """Return :func:`run_chain` of each snapshot chain of ``chains`` on each batch of ``parts``.

    ``parts``: ``(batch, prepared or None)``; the result is ``[part][chain]``. The chains'
    filters and error models run one by one; their fixes come from one solver call over every
    part's and chain's windows (part after part, chain after chain), so the solver's fixed cost
    per call and per iteration (most iterations run on a few unconverged windows) is paid once.
    The batches may differ in their number of windows and instances (the study's window lengths
    cut to different lengths), not in kind or columns: a snapshot fix uses each chain's latest
    estimates ``[B, N]`` only. Every window is solved on its own, as in :func:`run_chain`; the
    only difference can be in the last bit of a position, where numpy's summation order depends
    on the batch's shape. Raises :class:`ConfigError` for a chain that is not a snapshot
    estimator.
    """
    for chain in chains:
        if chain.estimator != "snapshot":
            raise ConfigError(f"{chain.chain_id}: not a snapshot chain ({chain.estimator})")
    if not chains or not parts:
        return [[] for _ in parts]
    first = parts[0][0]
    for batch, _ in parts:
        if batch.kind != first.kind or batch.shape[2] != first.shape[2]:
            raise ConfigError("run_snapshot_chains_of: the batches must share kind and columns")
        if batch.kind == "pair" and not all(
            np.array_equal(x, y) for x, y in zip(batch.pair_cols, first.pair_cols, strict=True)
        ):
            raise ConfigError("run_snapshot_chains_of: the batches must share their pair columns")
    preps = [p if p is not None else prepare(b, dep, cfg) for b, p in parts]
    inputs = [
        [_snapshot_inputs(b, dep, chain, cfg, prep, covariance) for chain in chains]
        for (b, _), prep in zip(parts, preps, strict=True)
    ]
    groups = [(b, prep, inp) for (b, _), prep, inp in zip(parts, preps, inputs, strict=True)]
    fixes = _snapshot_solve(dep, cfg, groups)
    out: list[list[ChainResult]] = []
    at = 0
    for b, _, inp in groups:
        n = len(b)
        res = []
        for chain, ci in zip(chains, inp, strict=True):
            rows = fixes_rows(fixes, slice(at, at + n))
            res.append(_snapshot_result(b, dep, chain, ci, rows, covariance))
            at += n
        out.append(res)
    return out


@dataclass
class _SnapshotInputs:
    """What the snapshot solver gets from one chain: latest estimates ``[B, N]`` and weights."""

    denoised: NDArray[np.float64]
    ok: NDArray[np.bool_]
    weight_var_m2: NDArray[np.float64]
    model: FilteredErrorModel | None


def _snapshot_inputs(
    batch: WindowBatch,
    dep: Deployment,
    chain: Chain,
    cfg: PipelineConfig,
    prep: Prepared,
    covariance: bool,
) -> _SnapshotInputs:
    """Filter ``batch`` with a snapshot ``chain``: its latest estimates and solver weights."""
    args = (list(chain.filters), prep.meas_m, prep.filt_var_m2, prep.valid, prep.t_s)
    if batch.kind == "pair":  # each pair's latest valid filtered value in the window
        out = filters.apply_chain(*args)
        denoised, ok = _last_valid(out.values, out.valid), np.any(out.valid, axis=1)
    else:
        denoised, ok = filters.latest_estimates(*args)
    ok = ok & np.isfinite(denoised)
    model = None
    if batch.kind == "pair":
        # the filtered-error model is built for per-anchor ranges: a pair chain is weighted
        # with each pair's last valid variance and keeps the solver's covariance
        weight_var = _last_valid(prep.var_m2, prep.valid)
    else:
        model = filtered_error_model(batch, dep, chain, cfg, prep, ok, noise_terms=covariance)
        weight_var = model.weight_var_m2
    return _SnapshotInputs(denoised, ok, weight_var, model)


def _snapshot_solve(
    dep: Deployment,
    cfg: PipelineConfig,
    groups: Sequence[tuple[WindowBatch, Prepared, Sequence[_SnapshotInputs]]],
) -> Fixes:
    """Solve the snapshot fixes of every chain's inputs in one call.

    ``groups``: ``(batch, prepared, inputs of each chain)``, solved batch after batch, chain
    after chain; the batches share kind and columns.
    """
    anchors, extra = column_anchors(groups[0][0], dep)
    if len(groups) == 1 and len(groups[0][2]) == 1:
        batch, prep, (inp,) = groups[0]
        meas, var, ok = np.where(inp.ok, inp.denoised, np.nan), inp.weight_var_m2, inp.ok
        scale_known, ref = prep.scale_known, batch.ref
    else:
        every = [(batch, prep, i) for batch, prep, inputs in groups for i in inputs]
        meas = np.concatenate([np.where(i.ok, i.denoised, np.nan) for _, _, i in every])
        var = np.concatenate([i.weight_var_m2 for _, _, i in every])
        ok = np.concatenate([i.ok for _, _, i in every])
        scale_known = np.concatenate(
            [
                np.broadcast_to(np.asarray(prep.scale_known, dtype=bool), (len(batch),))
                for batch, prep, _ in every
            ]
        )
        ref = np.concatenate([batch.ref for batch, _, _ in every])
    return robust.robust_solve(
        anchors,
        meas,
        var,
        ok,
        kind=groups[0][0].kind,
        robust=cfg.robust,
        scale_known=scale_known,
        ref=ref,
        method=cfg.solver,
        **cfg.geometry_kwargs(dep),
        **_solve_kwargs(cfg),
        **extra,
    )


def _snapshot_result(
    batch: WindowBatch,
    dep: Deployment,
    chain: Chain,
    inp: _SnapshotInputs,
    fixes: Fixes,
    covariance: bool,
) -> ChainResult:
    """Return the :class:`ChainResult` of a snapshot chain from its inputs and its fixes."""
    if not covariance:
        fixes.covariance_m2 = np.full_like(fixes.covariance_m2, np.nan)
    elif inp.model is not None:
        fixes.covariance_m2 = inp.model.fix_covariance_m2(dep.positions_m, fixes, inp.ok, batch)
    errors = None
    if batch.truth_pos_m is not None:
        errors = position_errors(fixes.position_m, batch.truth_pos_m[:, -1, :])
    return ChainResult(chain, fixes, np.where(inp.ok, inp.denoised, np.nan), errors)


def tracker_solver_kwargs(dep: Deployment, cfg: PipelineConfig) -> dict[str, Any]:
    """Options of the snapshot fix that starts (and restarts) a track."""
    return {"method": cfg.solver, **cfg.geometry_kwargs(dep), **_solve_kwargs(cfg)}


def tracker_inputs(
    batch: WindowBatch, dep: Deployment, cfg: PipelineConfig, prep: Prepared
) -> tuple[Any, ...]:
    """Return the arguments of ``TrackState.fixes`` and ``TrackState.prepass`` for one batch.

    The anchors, the kind, the prepared measurements, the instance times, the RSTD references,
    the snapshot fix's options (:func:`tracker_solver_kwargs`), the pair columns (pair logs
    only) and the truth (for the posterior bound; None without one).
    """
    return (
        dep.positions_m,
        batch.kind,
        prep,
        batch.t_ns,
        batch.ref,
        tracker_solver_kwargs(dep, cfg),
        batch.pair_cols if batch.kind == "pair" else None,
        batch.truth_pos_m,
    )


def rtd_variance_m2(dep: Deployment, cfg: PipelineConfig) -> NDArray[np.float64] | None:
    """Return the variance (m^2) ``[N]`` of each gNB's RTD residual, ``(rtd_quality_s * c)^2``.

    Only when the RTD offsets are removed and their quality is reported (unknown qualities count as
    0); else None. The residual is constant over a window: averaging over instances does not
    reduce it.
    """
    if not cfg.rtd_correction or dep.rtd_offset_s is None or dep.rtd_quality_s is None:
        return None
    q = np.asarray(dep.rtd_quality_s, dtype=np.float64)
    q = np.where(np.isfinite(q) & (q > 0), q, 0.0)
    if not q.any():
        return None
    return np.asarray((q * C_MPS) ** 2, dtype=np.float64)


@dataclass
class FilteredErrorModel:
    """Error model of the filtered latest ranges of one chain, ``[B, N]`` each.

    At TOA level: for RSTD the reference column holds the reference's share, its bias is 0.

    ``noise_var_m2``: variance of the filtered range, ``sum_k w_k^2 var_k`` for a linear chain with
    latest-output weights ``w`` (:func:`tdoa_cli.estimation.filters.latest_weights`), plus the
    variance of the bias estimate (below), plus the RTD residual's variance (constant over the
    window, so averaging does not reduce it). ``bias_m``: the estimated lag bias
    ``(sum_k w_k - 1) d_0 + d' sum_k w_k t_k`` with ``d_0``, ``d'`` the intercept and range rate of
    a weighted straight line through the window; the rate's variance enters ``noise_var_m2`` as
    ``(sum_k w_k t_k)^2 var(d')``, so the covariance is the mean squared error given the bias
    estimate, not a bet on it. ``weight_var_m2``: what the solver weights with,
    ``sum_k w_k^2 var_k`` plus the RTD residual's variance: only what follows from the reported
    variances and the filter, no term estimated from the data (the lag bias and its variance
    are too noisy to weight with: with ``noise + bias^2`` the ES and AGES fixes were 4-7 % worse
    in RMSE in simulation, docs/solvers.md). ``known``: False for a chain that is not linear (median): its covariance
    is reported unknown (NaN) and the solver weights with the raw variances.
    """

    noise_var_m2: NDArray[np.float64]
    bias_m: NDArray[np.float64]
    weight_var_m2: NDArray[np.float64]
    known: bool

    def fix_covariance_m2(
        self,
        anchors_m: NDArray[np.float64],
        fixes: Fixes,
        ok: NDArray[np.bool_],
        batch: WindowBatch,
    ) -> NDArray[np.float64]:
        """Return the mean squared error matrix ``[B, 3, 3]`` (m^2) of the fixes.

        It is the linearised solver map ``G = C_w H^T W`` (``C_w`` the solver's inverse Fisher
        information with the weights ``1/weight_var``, ``H`` the centred unit vectors for RSTD)
        applied to the noise, ``G diag(noise) G^T``, plus the bias term ``(G b)(G b)^T``. NaN where
        unknown.
        """
        cw = fixes.covariance_m2
        if not self.known:
            return np.full_like(cw, np.nan)
        rstd = batch.kind == "rstd"
        w = bounds.measurement_weights(
            np.where(ok, self.weight_var_m2, np.nan) if not rstd else self._with_ref(ok, batch),
            ok,
            kind=batch.kind,
            ref=batch.ref if rstd else None,
        )
        pos = np.where(np.isfinite(fixes.position_m), fixes.position_m, 0.0)
        diff = pos[:, None, :] - anchors_m[None, :, :]
        d = np.linalg.norm(diff, axis=-1)
        u = diff / np.where(d > 0, d, 1.0)[..., None]
        if rstd:
            sw = w.sum(axis=1)
            ubar = (w[..., None] * u).sum(axis=1) / np.where(sw > 0, sw, 1.0)[:, None]
            u = u - ubar[:, None, :]
        good = np.asarray(np.isfinite(cw).all(axis=(1, 2)), dtype=bool)
        cws = np.where(good[:, None, None], cw, 0.0)
        g = np.einsum("bij,bnj->bin", cws, w[..., None] * u)  # [B, 3, N]
        used = w > 0
        noise = np.where(used, self.noise_var_m2, 0.0)
        bias = np.where(used, self.bias_m, 0.0)
        noise = np.where(np.isfinite(noise), noise, 0.0)
        bias = np.where(np.isfinite(bias), bias, 0.0)
        c = np.einsum("bin,bn,bjn->bij", g, noise, g)
        dp = np.einsum("bin,bn->bi", g, bias)
        c = c + dp[:, :, None] * dp[:, None, :]
        return np.where(good[:, None, None], c, np.nan)

    def _with_ref(self, ok: NDArray[np.bool_], batch: WindowBatch) -> NDArray[np.float64]:
        v = np.where(ok, self.weight_var_m2, np.nan)
        rows = np.arange(len(batch))
        v[rows, batch.ref] = self.weight_var_m2[rows, batch.ref]
        return v


def filtered_error_model(
    batch: WindowBatch,
    dep: Deployment,
    chain: Chain,
    cfg: PipelineConfig,
    prep: Prepared,
    ok: NDArray[np.bool_],
    *,
    noise_terms: bool = True,
) -> FilteredErrorModel:
    """Return the :class:`FilteredErrorModel` of ``chain``'s latest estimates ``ok`` ``[B, N]``.

    ``noise_terms=False``: only the solver's weights are needed; ``noise_var_m2`` and ``bias_m``
    are then NaN (the lag bias, which only they use, is not estimated).
    """
    b, _, n = batch.shape
    rows = np.arange(b)
    rstd = batch.kind == "rstd"
    rtd = prep.rtd_var_m2
    known = filters.chain_is_linear(chain.filters)
    if known:
        if chain.filters == BASELINE.filters:
            w = np.zeros(prep.valid.shape)
            w[:, -1, :] = np.where(prep.valid[:, -1, :], 1.0, np.nan)
        else:
            w = filters.latest_weights(list(chain.filters), prep.filt_var_m2, prep.valid, prep.t_s)
        w = np.where(np.isfinite(w), w, 0.0)
        var = np.where(prep.valid, prep.var_m2, 0.0)
        noise = np.einsum("bkn,bkn->bn", w * w, var)
        if noise_terms:
            bias, bias_var = _lag_bias_m(w, prep)
        else:
            bias, bias_var = np.zeros((b, n)), np.zeros((b, n))
        if rstd:
            vref = prep.var_m2[rows, :, batch.ref]  # [B, K]
            per_n = np.einsum("bkn,bk->bn", w * w, np.where(np.isfinite(vref), vref, 0.0))
            nb = ok.copy()
            nb[rows, batch.ref] = False
            ref_var = np.nanmedian(np.where(nb, per_n, np.nan), axis=1) if nb.any() else None
            noise[rows, batch.ref] = (
                np.where(np.isfinite(ref_var), ref_var, 1.0) if ref_var is not None else 1.0
            )
            bias[rows, batch.ref] = 0.0
            bias_var[rows, batch.ref] = 0.0
        weight = noise.copy()
        noise = noise + bias_var
    else:
        noise = _latest_variance(batch, prep, ok)
        weight = noise
        bias = np.zeros((b, n))
    if rtd is not None:
        noise = noise + rtd[None, :]
        weight = weight + rtd[None, :]
    used = ok | _ref_mask(batch)
    noise = np.where(used, np.maximum(noise, MIN_VARIANCE_M2), np.nan)
    weight = np.where(used, np.maximum(weight, MIN_VARIANCE_M2), np.nan)
    bias = np.where(np.isfinite(bias), bias, 0.0)
    if not noise_terms:
        noise, bias = np.full((b, n), np.nan), np.full((b, n), np.nan)
    return FilteredErrorModel(noise, bias, weight, known)


def _ref_mask(batch: WindowBatch) -> NDArray[np.bool_]:
    b, _, n = batch.shape
    m = np.zeros((b, n), dtype=bool)
    if batch.kind == "rstd":
        m[np.arange(b), batch.ref] = True
    return m


def _latest_variance(
    batch: WindowBatch, prep: Prepared, ok: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """Return the raw variance of each gNB's latest report.

    A gNB whose latest instance is missing but whose filter still has an estimate: its last valid
    report; RSTD: the reference's in its column. These are the weights of a chain without a
    propagated variance.
    """
    b = len(batch)
    var_last = prep.var_m2[:, -1, :]
    if not np.all(ok <= prep.valid[:, -1, :]):
        last_var = _last_valid(prep.var_m2, prep.valid)
        var_last = np.where(prep.valid[:, -1, :], var_last, last_var)
    if batch.kind == "rstd":
        var_last = var_last.copy()
        var_last[np.arange(b), batch.ref] = prep.var_m2[np.arange(b), -1, batch.ref]
    return np.asarray(var_last, dtype=np.float64)


def _lag_bias_m(
    w: NDArray[np.float64], prep: Prepared
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the lag bias ``[B, N]`` (m) of latest-output weights ``w`` ``[B, K, N]``.

    On a straight-line track, with the variance of that estimate (m^2), see
    :class:`FilteredErrorModel`.
    """
    ok = prep.valid
    t = np.where(ok, prep.t_s[:, :, None], 0.0)
    lam = np.where(ok, 1.0 / np.where(ok, prep.filt_var_m2, 1.0), 0.0)
    y = np.where(ok, prep.meas_m, 0.0)
    sw = lam.sum(axis=1)
    sws = np.where(sw > 0, sw, 1.0)
    tbar = (lam * t).sum(axis=1) / sws
    ybar = (lam * y).sum(axis=1) / sws
    dt = np.where(ok, t - tbar[:, None, :], 0.0)
    stt = (lam * dt * dt).sum(axis=1)
    has = stt > 0
    stts = np.where(has, stt, 1.0)
    rate = np.where(has, (lam * dt * (y - ybar[:, None, :])).sum(axis=1) / stts, 0.0)
    rate_var = np.where(has, 1.0 / stts, 0.0)  # one sample: no rate, no lag term
    d0 = ybar - rate * tbar
    s = w.sum(axis=1)
    lag = (w * t).sum(axis=1)
    bias = (s - 1.0) * d0 + rate * lag
    # the variance of that estimate: the rate's, and the intercept's when sum(w) != 1
    slope_of_bias = lag - (s - 1.0) * tbar
    bias_var = np.where(has, slope_of_bias**2 * rate_var + (s - 1.0) ** 2 / sws, 0.0)
    return np.asarray(bias, dtype=np.float64), np.asarray(bias_var, dtype=np.float64)


def _with_window_offsets(
    batch: WindowBatch, dep: Deployment, cfg: PipelineConfig, prep: Prepared, fixes: Fixes
) -> NDArray[np.float64]:
    """Return the window estimator's position covariance plus its RTD residuals' share.

    A constant offset per gNB moves the fit by ``C J_xb^T b`` (:func:`tdoa_cli.estimation.bounds.
    offset_sensitivity`, ``C`` the fit's ``(p, v)`` covariance at the solution).
    """
    assert prep.rtd_var_m2 is not None
    rstd = batch.kind == "rstd"
    pos = np.where(np.isfinite(fixes.position_m), fixes.position_m, 0.0)
    vel = fixes.velocity_mps if fixes.velocity_mps is not None else np.zeros_like(pos)
    vel = np.where(np.isfinite(vel), vel, 0.0)
    w = bounds.measurement_weights(prep.var_m2, prep.valid, kind=batch.kind, ref=batch.ref)
    t = np.where(np.isfinite(prep.t_s), prep.t_s, 0.0)
    pos_k = pos[:, None, :] + vel[:, None, :] * t[..., None]
    q = bounds.instance_info(dep.positions_m, pos_k, w, bias=rstd)
    prior = bounds.velocity_prior_info(cfg.velocity_prior_sigma_mps)
    c6 = bounds.inv_info(bounds.window_info_from_instances(q, t, prior))
    g = bounds.offset_sensitivity(dep.positions_m, pos_k, w, t, c6, bias=rstd)[:, :3, :]
    extra = np.einsum("bin,n,bjn->bij", g, prep.rtd_var_m2, g)
    return np.asarray(fixes.covariance_m2 + extra, dtype=np.float64)


def _last_valid(x: NDArray[np.float64], valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Value of each (window, gNB) at its last valid instance, [B,N] (NaN if none)."""
    k = x.shape[1]
    idx = np.where(valid, np.arange(k)[None, :, None], -1).max(axis=1)
    got = np.take_along_axis(x, np.maximum(idx, 0)[:, None, :], axis=1)[:, 0, :]
    return np.where(idx >= 0, got, np.nan)


@dataclass
class PositionBounds:
    """The position bounds of a batch (:func:`position_bounds`), covariances (m^2).

    ``snapshot`` ``[B, 3, 3]``: CRB of the latest instance alone. ``window`` ``[B, 6, 6]``:
    CRB of an unbiased window estimator of ``(p_K, v)`` from all valid instances, velocity
    unknown, no prior (with ``velocity_prior_sigma_mps``: the Bayesian bound averaged over that
    prior). Both include the RTD residuals (:attr:`Prepared.rtd_var_m2`). NaN where the batch
    has no point to evaluate them at.
    """

    snapshot: NDArray[np.float64]
    window: NDArray[np.float64]

    @property
    def snapshot_peb_m(self) -> NDArray[np.float64]:
        """Position error bound ``[B]`` (m) of :attr:`snapshot`, NaN where not finite."""
        return _finite_or_nan(bounds.peb_m(self.snapshot))

    @property
    def window_peb_m(self) -> NDArray[np.float64]:
        """Position error bound ``[B]`` (m) of :attr:`window`, NaN where not finite."""
        return _finite_or_nan(bounds.peb_m(self.window))

    @property
    def snapshot_peb_h_m(self) -> NDArray[np.float64]:
        """Horizontal position error bound ``[B]`` (m) of :attr:`snapshot`, NaN where not finite."""
        return _finite_or_nan(bounds.peb_horizontal_m(self.snapshot))

    @property
    def window_peb_h_m(self) -> NDArray[np.float64]:
        """Horizontal position error bound ``[B]`` (m) of :attr:`window`, NaN where not finite."""
        return _finite_or_nan(bounds.peb_horizontal_m(self.window))


def _finite_or_nan(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(np.where(np.isfinite(x), x, np.nan), dtype=np.float64)


def chord_velocity_mps(batch: WindowBatch, valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Return the mean velocity ``[B, 3]`` of the true track over each window.

    From each window's first instance with a valid measurement to its latest instance (zero where
    they coincide or without truth): the constant velocity that best represents the track over the
    instances the window problem uses.
    """
    b, k, _ = batch.shape
    if batch.truth_pos_m is None:
        return np.zeros((b, 3))
    has = np.asarray(valid.any(axis=2), dtype=bool)  # [B, K]
    first = np.where(has.any(axis=1), np.argmax(has, axis=1), k - 1)
    rows = np.arange(b)
    dt = (batch.t_ns[:, -1] - batch.t_ns[rows, first]).astype(np.float64) * 1e-9
    dp = batch.truth_pos_m[:, -1, :] - batch.truth_pos_m[rows, first, :]
    out = np.zeros((b, 3))
    np.divide(dp, dt[:, None], out=out, where=(dt[:, None] > 0) & np.isfinite(dp))
    return out


def position_bounds(
    batch: WindowBatch,
    dep: Deployment,
    prep: Prepared,
    fallback_position_m: NDArray[np.float64] | None = None,
    *,
    velocity_prior_sigma_mps: tuple[float, float] | None = None,
) -> PositionBounds:
    """Return the position bounds of ``denoise`` and ``evaluate`` (:class:`PositionBounds`).

    The one bound function of both, from the geometry and the variances in force
    (``docs/background.md`` §Position bound, :mod:`tdoa_cli.estimation.bounds`).

    Evaluated at the true latest position and the chord velocity of the true track over the valid
    instances (:func:`chord_velocity_mps`) where the batch has truth, else at
    ``fallback_position_m`` (e.g. the baseline fix) with zero velocity; NaN where neither exists.
    """
    return position_bounds_priors(
        batch, dep, prep, fallback_position_m, velocity_prior_sigmas_mps=(velocity_prior_sigma_mps,)
    )[0]


def position_bounds_priors(
    batch: WindowBatch,
    dep: Deployment,
    prep: Prepared,
    fallback_position_m: NDArray[np.float64] | None = None,
    *,
    velocity_prior_sigmas_mps: Sequence[tuple[float, float] | None],
) -> list[PositionBounds]:
    """Return :func:`position_bounds` once per velocity prior of ``velocity_prior_sigmas_mps``.

    The snapshot bound does not depend on the prior and is computed once (the same array in
    every result); the window bounds share their per-instance information
    (:func:`tdoa_cli.estimation.bounds.crlb_window_priors`). Each result is the one
    :func:`position_bounds` gives with that prior, to the bit.
    """
    b = len(batch)
    if batch.truth_pos_m is not None:
        pos = batch.truth_pos_m[:, -1, :]
        vel = chord_velocity_mps(batch, prep.valid)
    elif fallback_position_m is not None:
        pos = fallback_position_m
        vel = np.zeros((b, 3))
    else:
        return [
            PositionBounds(np.full((b, 3, 3), np.nan), np.full((b, 6, 6), np.nan))
            for _ in velocity_prior_sigmas_mps
        ]
    have = np.asarray(np.isfinite(pos).all(axis=1))
    pos = np.where(have[:, None], pos, 0.0)
    anchors, extra = column_anchors(batch, dep)
    var_snap, valid_snap = prep.var_m2[:, -1, :], prep.valid[:, -1, :]
    bias_var = prep.rtd_var_m2
    if batch.kind == "pair":  # the pairs the snapshot uses: each one's latest valid report
        var_snap = _last_valid(prep.var_m2, prep.valid)
        valid_snap = np.asarray(prep.valid.any(axis=1), dtype=bool)
        bias_var = None  # RTD residuals are per anchor, not per pair column
        extra_b: dict[str, Any] = extra
    else:
        extra_b = {"gnb_bias_var_m2": bias_var}
    snap = bounds.crlb_snapshot(
        anchors,
        pos,
        var_snap,
        valid_snap,
        kind=batch.kind,
        ref=batch.ref,
        **extra_b,
    )
    args = (anchors, pos, vel, prep.t_s, prep.var_m2, prep.valid)
    if len(velocity_prior_sigmas_mps) == 1:  # denoise: one prior
        wins = [
            bounds.crlb_window(
                *args,
                kind=batch.kind,
                ref=batch.ref,
                velocity_prior_sigma_mps=velocity_prior_sigmas_mps[0],
                **extra_b,
            )
        ]
    else:
        wins = bounds.crlb_window_priors(
            *args,
            kind=batch.kind,
            ref=batch.ref,
            velocity_prior_sigmas_mps=velocity_prior_sigmas_mps,
            **extra_b,
        )
    snap = np.where(have[:, None, None], snap, np.nan)
    return [PositionBounds(snap, np.where(have[:, None, None], win, np.nan)) for win in wins]
