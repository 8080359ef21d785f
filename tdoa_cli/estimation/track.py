"""Tracking across windows (``docs/tracking.md``).

A causal extended Kalman filter over position and velocity, the Rauch-Tung-Striebel smoother of
a whole log, and the posterior Cramer-Rao bound of both.

The tracker is fed with the raw per-instance measurements of each window as
:func:`tdoa_cli.estimation.pipeline.prepare` gives them (metres after RTD removal, variances from
the quality reports) and processes the instances in time order across windows. An instance whose
time is not later than the last one processed is skipped, so overlapping windows (hop < K) do not
feed an instance twice.

Model (ENU metres, seconds), state ``x = [p, v]``:

    x_{k+1} = F x_k + w_k,  F = [[I, dt I], [0, I]],
    Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]   (continuous white-noise acceleration, PSD q)
    toa:  y_n = ||p - a_n|| + e_n
    rstd: m_n = ||p - a_n|| - ||p - a_ref|| + e_n - e_ref  (R = diag(var_n) + var_ref 11^T)
    pair: z_p = ||p - a_A|| - ||p - a_B|| + e_p  (R = diag(var_p))

Every measurement is gated on its own normalised innovation ``nu_n^2 / S_nn`` against the
chi-square (1 dof) quantile of :data:`GATE_PROBABILITY`; the rejected ones are counted. The filter
re-initialises from a snapshot fix (:func:`tdoa_cli.estimation.solve.solve`) after a time gap
longer than :data:`GAP_S`, after :data:`DIVERGENCE_INSTANCES` consecutive instances whose every
measurement was gated out, or when the position standard deviation exceeds
:data:`MAX_POSITION_SIGMA_M`.

The motion model is one constant-velocity model or an IMM of two (``TrackConfig.motion_model``);
pair logs are tracked with the difference of two ranges as the measurement. The posterior CRB at
the truth (when the batch has truth) shares the tracker's state, so each instance costs one
prediction and one update of both. Two implementations of that step give the same results to
rounding: the general one (:meth:`Tracker._step`, stacked ``[M+1,6,6]`` arrays; the IMM,
starts, restarts and instances with every measurement gated) and the one-mode fast path
(:meth:`Tracker._fast`, the track and the bound as one block-diagonal 13-state, 2-D products
only), which takes nearly every instance of a CV track, the smoother's recording pass included
(docs/tracking.md, "The tracker", "Speed"). The RTS smoother computes the gains of all steps at
once. The flights of a study are run one after the other.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.estimation import solve
from tdoa_cli.model.batch import (
    STATUS_CONVERGED,
    STATUS_FAILED,
    Fixes,
    MeasurementKind,
    ReceiverSide,
)

FloatArray = NDArray[np.float64]

#: Manoeuvre acceleration of a multirotor (m/s^2): g * tan(30 deg), the horizontal acceleration at
#: the 30 deg lean-angle limit of common autopilot defaults (ArduPilot ANGLE_MAX = 30 deg).
MULTIROTOR_ACCEL_MPS2 = 9.80665 * math.tan(math.radians(30.0))
#: Time over which that acceleration is sustained in the model (s): the velocity change over
#: this time has a standard deviation of ``MULTIROTOR_ACCEL_MPS2 * MANOEUVRE_TIME_S``.
MANOEUVRE_TIME_S = 1.0
#: Default white-acceleration PSD ``q = a^2 * T_m`` (m^2/s^3), about 32.
DEFAULT_ACCEL_PSD_M2PS3 = MULTIROTOR_ACCEL_MPS2**2 * MANOEUVRE_TIME_S
#: Acceleration of steady flight (m/s^2) for the IMM's quiet mode: 0.1 g, the order of the speed
#: and course holding of a multirotor in cruise (our choice, docs/tracking.md).
CRUISE_ACCEL_MPS2 = 0.1 * 9.80665
#: The IMM's two constant-velocity modes, quiet (cruise) and manoeuvring, as PSDs (m^2/s^3),
#: ``a^2 * T_m`` each; the manoeuvring mode is the CV default.
IMM_ACCEL_PSD_M2PS3 = (CRUISE_ACCEL_MPS2**2 * MANOEUVRE_TIME_S, DEFAULT_ACCEL_PSD_M2PS3)
#: Mean time (s) the IMM's Markov chain stays in each mode (cruise, manoeuvre): legs of ~10 s,
#: turns of ~2 s (a 90-180 deg turn at 45-90 deg/s); our choice, docs/tracking.md.
IMM_SOJOURN_S = (10.0, 2.0)
#: Motion models of the tracker: one constant-velocity model, or the two-mode IMM.
MOTION_MODELS: tuple[str, ...] = ("cv", "imm")
#: The default motion model (docs/tracking.md, "IMM": measured, not better than CV).
DEFAULT_MOTION_MODEL = "cv"
#: Probability that a correct measurement passes its innovation gate.
GATE_PROBABILITY = 0.999
#: A time step longer than this (s) restarts the track from a snapshot fix.
GAP_S = 1.0
#: This many consecutive instances with every measurement gated out restart the track.
DIVERGENCE_INSTANCES = 5
#: A position standard deviation (sqrt of the trace, m) above this restarts the track.
MAX_POSITION_SIGMA_M = 50.0
#: Initial velocity standard deviations (horizontal, vertical; m/s): a multirotor's speed range.
INIT_VELOCITY_SIGMA_MPS = (30.0, 5.0)
#: Prior standard deviations of the posterior CRB's first state (east, north, up in m; velocity
#: east, north, up in m/s): a coarse a-priori position and the speed range above.
PCRB_PRIOR_SIGMA = (5.0, 5.0, 10.0, 30.0, 30.0, 5.0)

_TRI = np.triu_indices(6)


@dataclass(frozen=True)
class TrackConfig:
    """The tracker's parameters; the defaults are the module constants above.

    ``motion_model`` ``cv`` uses ``accel_psd_m2ps3``; ``imm`` the two modes
    ``imm_accel_psd_m2ps3`` (ascending) with mean sojourn times ``imm_sojourn_s``.
    """

    accel_psd_m2ps3: float = DEFAULT_ACCEL_PSD_M2PS3
    motion_model: str = DEFAULT_MOTION_MODEL
    imm_accel_psd_m2ps3: tuple[float, float] = IMM_ACCEL_PSD_M2PS3
    imm_sojourn_s: tuple[float, float] = IMM_SOJOURN_S
    gate_probability: float = GATE_PROBABILITY
    gap_s: float = GAP_S
    divergence_instances: int = DIVERGENCE_INSTANCES
    max_position_sigma_m: float = MAX_POSITION_SIGMA_M
    init_velocity_sigma_mps: tuple[float, float] = INIT_VELOCITY_SIGMA_MPS

    @property
    def gate_chi2(self) -> float:
        """The chi-square (1 degree of freedom) gate of one innovation at ``gate_probability``.

        ``2 gammaincinv(1/2, p)``: the quantile SciPy's ``chi2.ppf(p, 1)`` computes, to the bit,
        without importing ``scipy.stats`` (about 0.8 CPU s at every ``denoise`` start).
        """
        from scipy.special import gammaincinv

        return float(2.0 * gammaincinv(0.5, self.gate_probability))

    @property
    def psds(self) -> FloatArray:
        """The white-acceleration PSD of each mode (m^2/s^3), ascending, ``[M]``."""
        if self.motion_model == "imm":
            return np.asarray(self.imm_accel_psd_m2ps3, dtype=np.float64)
        return np.array([self.accel_psd_m2ps3])


_D3 = np.arange(3)


def _unit_q(dt_s: float) -> FloatArray:
    """Return ``Q / q`` over ``dt_s``: ``[[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``.

    Set entry by entry (``np.block`` costs ~40 us a call; the same values).
    """
    u = np.zeros((6, 6))
    u[_D3, _D3] = dt_s**3 / 3
    u[_D3, _D3 + 3] = u[_D3 + 3, _D3] = dt_s**2 / 2
    u[_D3 + 3, _D3 + 3] = dt_s
    return u


def transition(dt_s: float, q: float) -> tuple[FloatArray, FloatArray]:
    """``F`` and ``Q`` of the constant-velocity model over ``dt_s``."""
    f = np.eye(6)
    f[_D3, _D3 + 3] = dt_s
    return f, q * _unit_q(dt_s)


def _transitions(dt_s: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``F`` and ``Q`` of :func:`transition` for every step ``dt_s`` [L] with PSD ``q`` [L].

    The same entries as :func:`transition` (``dt``, ``q dt^3 / 3``, ``q dt^2 / 2``, ``q dt``),
    ``[L,6,6]`` each, without a Python call per step. The powers are those of Python floats,
    as in :func:`transition`: NumPy's array ``dt**2`` (a square) differs from the float's
    ``pow`` in the last bit for about 1 step length in 1000 (tested).
    """
    n = dt_s.shape[0]
    f = np.zeros((n, 6, 6))
    qm = np.zeros((n, 6, 6))
    d = np.arange(3)
    f[:, np.arange(6), np.arange(6)] = 1.0
    f[:, d, d + 3] = dt_s[:, None]
    dts = dt_s.tolist()
    q3 = (q * np.array([v**3 / 3 for v in dts], dtype=np.float64))[:, None]
    q2 = (q * np.array([v**2 / 2 for v in dts], dtype=np.float64))[:, None]
    qm[:, d, d] = q3
    qm[:, d, d + 3] = q2
    qm[:, d + 3, d] = q2
    qm[:, d + 3, d + 3] = (q * dt_s)[:, None]
    return f, qm


def measurement_model(
    p: FloatArray,
    anchors_m: FloatArray,
    meas_m: FloatArray,
    var_m2: FloatArray,
    use: NDArray[np.bool_],
    kind: MeasurementKind,
    ref: int,
    anchors_b_m: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[Any]] | None:
    """Linearise one instance at position ``p``; None when nothing is usable.

    ``anchors_m``: the (A) anchor of each column; ``anchors_b_m``: the B anchor of each pair
    column (kind ``pair``: ``z = ||p - a|| - ||p - b||``). Returns the innovation ``z - h(p)``,
    the Jacobian ``H`` [M,6], the covariance ``R`` [M,M] and the used columns.
    """
    if kind == "rstd":
        use = use.copy()
        use[ref] = False
    cols = np.flatnonzero(use)
    if cols.size == 0:
        return None
    diff = p[None, :] - anchors_m
    dist = np.sqrt(np.sum(diff * diff, axis=1))
    u = diff / np.maximum(dist, 1e-9)[:, None]
    h = np.zeros((cols.size, 6))
    if kind == "rstd":
        pred = dist[cols] - dist[ref]
        h[:, :3] = u[cols] - u[ref][None, :]
        r = np.diag(var_m2[cols]) + var_m2[ref]
    elif kind == "pair":
        assert anchors_b_m is not None
        db = p[None, :] - anchors_b_m[cols]
        rb = np.sqrt(np.sum(db * db, axis=1))
        pred = dist[cols] - rb
        h[:, :3] = u[cols] - db / np.maximum(rb, 1e-9)[:, None]
        r = np.diag(var_m2[cols])
    else:
        pred = dist[cols]
        h[:, :3] = u[cols]
        r = np.diag(var_m2[cols])
    return meas_m[cols] - pred, h, r, cols


@dataclass
class TrackCounts:
    """What the tracker did.

    Instances processed (and skipped as already seen), measurements used and gated out,
    re-initialisations by cause.
    """

    instances: int = 0
    skipped_instances: int = 0
    measurements: int = 0
    gated: int = 0
    inits: int = 0
    reinit_gap: int = 0
    reinit_divergence: int = 0

    def as_metadata(self) -> dict[str, str]:
        """Return the counts as strings, for the log's metadata."""
        return {
            "instances": str(self.instances),
            "skipped_instances": str(self.skipped_instances),
            "measurements": str(self.measurements),
            "gated": str(self.gated),
            "inits": str(self.inits),
            "reinit_gap": str(self.reinit_gap),
            "reinit_divergence": str(self.reinit_divergence),
        }


@dataclass
class History:
    """Per-step filtered means and covariances for the smoother.

    6 + 21 floats per step plus its time, segment (a re-initialisation starts a new segment) and
    the white-acceleration PSD of the step to the next (the IMM's mode-weighted one).
    """

    t_s: list[float] = field(default_factory=list)
    segment: list[int] = field(default_factory=list)
    x: list[FloatArray] = field(default_factory=list)
    p_tri: list[FloatArray] = field(default_factory=list)
    q: list[float] = field(default_factory=list)


_EYE3 = np.eye(3)
_XYZ = np.array([1.0, 1.0, 1.0, 0.0])
_EYES: dict[int, FloatArray] = {}  # I_3 stacked S times (a same-shape add is cheaper)
#: The one-mode tracker's joint state (:meth:`Tracker._fast`): the track's and the bound's state
#: in one 13-vector ``[p_track, 1, p_bound, v_track, v_bound]``; index 3 is a dummy that stays
#: 1 with zero variance (its row and column of ``P`` are 0), so the 7 x 7 position block carries
#: ``b`` in its column 3 and the anchor differences are one affine product.
_I13 = (np.array([0, 1, 2, 7, 8, 9]), np.array([4, 5, 6, 10, 11, 12]))
_IX13 = (np.ix_(_I13[0], _I13[0]), np.ix_(_I13[1], _I13[1]))
#: flat indices into the joint ``P`` [13,13] of the upper triangle (:data:`_TRI`) of the track's
#: and of the bound's covariance: what the smoother records (:class:`History`), in one ``take``
_TRI13 = tuple(ix[_TRI[0]] * 13 + ix[_TRI[1]] for ix in _I13)


def _affine_selection(anchors_m: FloatArray, rolled: bool = False) -> FloatArray:
    """``S`` [3N,13] with ``S x = [p_x - a_x, p_y - a_y, p_z - a_z]`` (each [N]) of the joint state.

    ``x`` is the fast path's 13-state (:data:`_I13`) with 1 in its dummy entry 3; ``p`` its
    track position, ``a`` [N,3] the anchor of each column. ``rolled``: [9N,13], the same
    followed by the coordinates rolled once and twice (``[y, z, x]``, ``[z, x, y]``), so that
    two ``hypot`` of same-shape [3N] arrays give every range three times.
    """
    n = anchors_m.shape[0]
    sel = np.zeros((3 * n, 13))
    for c in range(3):
        sel[c * n : (c + 1) * n, c] = 1.0
        sel[c * n : (c + 1) * n, 3] = -anchors_m[:, c]
    if rolled:
        sel = np.concatenate([sel, np.roll(sel, -n, axis=0), np.roll(sel, -2 * n, axis=0)])
    return sel


class _FastBuffers:
    """The preallocated arrays of the fast path (:meth:`Tracker._fast`) for ``N`` columns.

    The joint state is one C-contiguous ``[P; x^T]`` [14,13] (``P`` [13,13] and ``x`` its rows),
    twice: the step predicts into the other one and keeps it only when it goes through; its
    prediction is then two products (``[F P; x^T] F^T``). Every operation writes into an array
    allocated here (``out=``), through views made once, and every product's operands are
    C-contiguous or transposes of such where the algebra allows (NumPy copies other strided
    operands first, ~1 us a call). :attr:`kit` holds it all as one tuple for one unpacking.
    """

    def __init__(self, n: int) -> None:
        # LAPACK's dgesv through SciPy's wrapper: ~1 us a call less than NumPy's solve gufunc
        # for one 7 x 7 system; imported here, so that only the tracker pays the import
        from scipy.linalg.lapack import dgesv

        self.n = n
        self.cur = 0
        self.ms = (np.zeros((14, 13)), np.zeros((14, 13)))
        #: per state: ``[P; x^T]``, ``x`` [13], ``P`` [13,13], ``P[:7, :]``, ``P[:, :7]``
        self.st = tuple((m, m[13], m[:13], m[:7], m[:13, :7]) for m in self.ms)
        d = np.empty(9 * n)  # p - a per coordinate, [3N], then rolled twice
        db = np.empty(3 * n)  # pair: p - b
        # [sqrt(w) H | sqrt(w) nu | 0 0 0]^T, [7,N]: its rows 0..2 times its transpose are the
        # rows [Y | b | 0] of the 7 x 7 information of the joint position block
        gt = np.zeros((7, n))
        bp = np.empty((7, 13))  # B P[:7, :], then + [I | 0]; its [:, :7] is I + B P77
        t = np.empty((13, 7))
        r3 = np.empty(3 * n)
        self.kit = (
            np.empty((14, 13)),  # fm: F_aug [P; x^T]
            d,
            d[: 3 * n].reshape(3, n),
            d[: 3 * n],
            d[3 * n : 6 * n],
            d[6 * n :],
            db,
            db.reshape(3, n),
            db[:n],
            db[n : 2 * n],
            db[2 * n :],
            r3,  # the ranges, three times
            r3[:n],
            np.empty(n),  # rb
            np.empty(n),  # c
            np.empty(3 * n),  # c3
            np.empty(n),  # nu
            np.empty((3, n)),  # u3: pair / rstd unit vectors
            gt,
            gt[:3],
            gt[:3].reshape(3 * n),
            gt[3],
            gt.T,
            np.empty(7),  # s
            bp,
            bp[:, :7],
            t,
            t[:, 3],
            np.empty((13, 13)),  # u
            dgesv,
        )


_EYE7_13 = np.eye(7, 13)
_MUL, _SUB = operator.mul, operator.sub


def _solve_np(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.solve(a, b), dtype=np.float64)


try:  # the LAPACK gufunc behind np.linalg.solve without its Python wrapper (~20 us a call on
    # a loaded 2-core machine; the systems solved here, I + Y P, are never singular)
    from numpy.linalg import _umath_linalg

    _GUFUNC_SOLVE = _umath_linalg.solve
    _GUFUNC_SLOGDET = _umath_linalg.slogdet

    def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.asarray(_GUFUNC_SOLVE(a, b, signature="dd->d"), dtype=np.float64)

    def _logdet(a: FloatArray) -> FloatArray:
        return np.asarray(_GUFUNC_SLOGDET(a, signature="d->dd")[1], dtype=np.float64)

    _solve(np.eye(3)[None], np.ones((1, 3, 4)))
    _logdet(np.eye(3)[None])
except (ImportError, AttributeError, TypeError):  # pragma: no cover - other NumPy builds
    _solve = _solve_np

    def _logdet(a: FloatArray) -> FloatArray:
        return np.asarray(np.linalg.slogdet(a)[1], dtype=np.float64)


class _Linear:
    """The per-column anchors of one batch and the linearisation at one or two positions."""

    def __init__(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        pair_cols: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
    ) -> None:
        self.kind = kind
        if kind == "pair":
            assert pair_cols is not None
            self.col_a = anchors_m[pair_cols[0]]
            self.col_b: FloatArray | None = anchors_m[pair_cols[1]]
        else:
            self.col_a = anchors_m
            self.col_b = None
        # one position, flat: each column's row [x, y, z, *] as 4 consecutive values, so that
        # every operation is on same-shape 1-D arrays (NumPy's broadcasting costs ~3 us a call)
        n = self.col_a.shape[0]
        self.n = n
        self.idx4 = np.tile(np.arange(4), n)  # the state's [x, y, z, vx] for every column
        self.rep4 = np.repeat(np.arange(n), 4)
        self.sum4 = np.kron(np.eye(n), _XYZ[:, None])  # [4N, N]: x^2 + y^2 + z^2 of each column
        self.a4 = np.concatenate([self.col_a, np.zeros((n, 1))], axis=1).ravel()
        self.b4: FloatArray | None = None
        if self.col_b is not None:
            self.b4 = np.concatenate([self.col_b, np.zeros((n, 1))], axis=1).ravel()
        # the fast path's (Tracker._fast) differences to the anchors as one product with the
        # joint 13-state, whose dummy entry 3 holds 1: row c * N + n gives p_c - a_nc
        self.sel_a = _affine_selection(self.col_a, rolled=True)
        self.sel_b = None if self.col_b is None else _affine_selection(self.col_b)
        # the IMM's two modes (:meth:`modes`): the same rolled differences, from the modes'
        # states [2,6] by one product with ``S6`` [6,9N] (rows 3..5, the velocity, zero) plus
        # ``-a`` (the dummy's column of ``sel_a``), into buffers kept here
        self.s6 = np.zeros((6, 9 * n))
        self.s6[:3] = self.sel_a[:, :3].T
        self.neg_a9 = self.sel_a[:, 3].copy()
        self.neg_b9: FloatArray | None = None
        if self.col_b is not None:
            self.neg_b9 = _affine_selection(self.col_b, rolled=True)[:, 3].copy()
        self.d9 = np.empty((2, 9 * n))
        self.e9 = np.empty((2, 9 * n))
        self.r3 = np.empty((2, 3 * n))
        self.rb3 = np.empty((2, 3 * n))
        self.gt = np.empty((2, 4 * n))
        self.gt3 = self.gt.reshape(2, 4, n)

    def modes(self, x2: FloatArray, meas: FloatArray, ref: int) -> FloatArray:
        """``[H | nu]^T`` ``[2,4,N]`` of every column at the positions of two states ``x2`` [2,6].

        Rows 0..2: the position Jacobian's columns (``H^T``), row 3 the innovation; ``meas`` [N]
        holds finite values (zeros where unused); RSTD columns are ``d_n - d_ref`` (the
        reference column is then zero). The ranges are two ``hypot`` of the rolled differences
        (as in :meth:`Tracker._fast`), so the three copies of each range divide ``H^T`` without
        broadcasting. The result is a buffer of this object, valid until the next call.
        """
        n, n3 = self.n, 3 * self.n
        d9, r3, gt = self.d9, self.r3, self.gt
        np.dot(x2, self.s6, out=d9)
        np.add(d9, self.neg_a9, out=d9)
        np.hypot(d9[:, :n3], d9[:, n3 : 2 * n3], out=r3)
        np.hypot(r3, d9[:, 2 * n3 :], out=r3)
        h = gt[:, :n3]
        np.divide(d9[:, :n3], r3, out=h)
        r = r3[:, :n]
        if self.kind == "toa":
            np.subtract(meas, r, out=gt[:, n3:])
        elif self.kind == "pair":
            assert self.neg_b9 is not None
            e9, rb3 = self.e9, self.rb3
            np.dot(x2, self.s6, out=e9)
            np.add(e9, self.neg_b9, out=e9)
            np.hypot(e9[:, :n3], e9[:, n3 : 2 * n3], out=rb3)
            np.hypot(rb3, e9[:, 2 * n3 :], out=rb3)
            h -= e9[:, :n3] / rb3
            np.subtract(meas, r - rb3[:, :n], out=gt[:, n3:])
        else:
            h3 = self.gt3[:, :3]
            h3 -= h3[:, :, ref : ref + 1].copy()
            np.subtract(meas, r - r[:, ref : ref + 1], out=gt[:, n3:])
        return self.gt3

    def one(self, x: FloatArray, meas: FloatArray, ref: int) -> FloatArray:
        """``[H | nu]`` ``[N,4]`` of every column at the position of the state ``x`` [6].

        Flat: each column's row ``[x, y, z, *]`` as 4 consecutive values, so that every
        operation is on same-shape 1-D arrays.
        """
        xf = x.take(self.idx4)
        d = xf - self.a4
        r = np.sqrt((d * d).dot(self.sum4))
        g: FloatArray = (d / r.take(self.rep4)).reshape(self.n, 4)
        if self.kind == "toa":
            g[:, 3] = meas - r
        elif self.kind == "pair":
            assert self.b4 is not None
            db = xf - self.b4
            rb = np.sqrt((db * db).dot(self.sum4))
            g -= (db / rb.take(self.rep4)).reshape(self.n, 4)
            g[:, 3] = meas - (r - rb)
        else:
            g -= g[ref].copy()
            g[:, 3] = meas - (r - r[ref])
        return g


def _info_update(
    x: FloatArray, p: FloatArray, yb: FloatArray, likelihood: int
) -> tuple[FloatArray, FloatArray, list[float] | None]:
    """Kalman update of ``S`` states at once with position-only information (Woodbury form).

    ``yb`` = ``[Y | b]`` ``[S,3,4]``. ``P+ = P - P E (I + Y P_pp)^-1 Y E^T P`` and ``x+ = x +
    P+ E b = x + P E (I + Y P_pp)^-1 b`` (``E`` selects the position): the gain form with ``H =
    [H_p 0]``, one 3 x 3 solve per state. ``likelihood`` = M > 0: for the first ``M`` states
    ``(b^T P_pp (I + Y P_pp)^-1 b - log det(I + Y P_pp)) / 2`` (M floats), the measurement
    log-likelihood up to ``-nu^T R^-1 nu / 2`` and terms common to all of them.
    """
    ppp = p[:, :3, :3]
    a = yb[..., :3] @ ppp
    eye = _EYES.get(a.shape[0])
    if eye is None:
        eye = _EYES[a.shape[0]] = np.tile(_EYE3, (a.shape[0], 1, 1))
    a += eye
    z = _solve(a, yb)  # [(I + Y Ppp)^-1 Y | (I + Y Ppp)^-1 b]
    t = p[:, :, :3] @ z  # [P E (I + Y Ppp)^-1 Y | gain b]
    lik = None
    if likelihood:  # rows :3 of the gain column are P_pp (I + Y P_pp)^-1 b; in Python floats
        m = likelihood
        lik = [
            0.5 * (b0 * g0 + b1 * g1 + b2 * g2) - 0.5 * ld
            for (b0, b1, b2), (g0, g1, g2), ld in zip(
                yb[:m, :, 3].tolist(), t[:m, :3, 3].tolist(), _logdet(a[:m]).tolist(), strict=True
            )
        ]
    # the rows E^T P, not (P E)^T: with these the antisymmetric part of the rounding errors is
    # damped like the covariance itself; with (P E)^T it grew to 1e9 in a few thousand steps
    # on the real UWB flight. Symmetrised where it is output (Tracker.run, the history).
    return x + t[..., 3], p - t[..., :3] @ p[:, :3, :], lik


class Tracker:
    """A causal EKF (or IMM of CV models) over one flight; :meth:`run` takes consecutive batches.

    The ``M`` modes of the tracker and the posterior CRB at the truth share one state array of
    ``M + 1`` slots (the last is the bound's covariance, mean 0), so that every prediction and
    update of both is one batched NumPy call.
    """

    def __init__(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        config: TrackConfig | None = None,
        solver_kwargs: Mapping[str, Any] | None = None,
        record: bool = False,
    ) -> None:
        self.anchors = np.asarray(anchors_m, dtype=np.float64)
        self.kind = kind
        self.cfg = config or TrackConfig()
        self.solver_kwargs = dict(solver_kwargs or {})
        self.gate = self.cfg.gate_chi2
        self.psds = self.cfg.psds
        self.m = int(self.psds.size)
        if self.m > 2:  # the IMM's mixing and mode update are written for two modes
            raise ConfigError(f"the IMM has two modes, got {self.m} PSDs")
        self._psd_all = np.append(self.psds, self.cfg.accel_psd_m2ps3)
        tau = np.asarray(self.cfg.imm_sojourn_s, dtype=np.float64)[: self.m]
        self.mu0 = tau / tau.sum() if self.m > 1 else np.ones(1)
        geo = self.solver_kwargs
        # validated by height_limits
        self.side = cast(ReceiverSide, str(geo.get("receiver_side", "either")))
        self.z_lo, self.z_hi = solve.height_limits(
            self.anchors, self.side, geo.get("z_min_m"), geo.get("z_max_m")
        )
        self.bounds = (self.z_lo, self.z_hi)
        s = self.m + 1
        self.xa = np.zeros((s, 6))  # [M modes | bound] means (the bound's stays 0)
        self.Pa = np.tile(np.diag(np.square(PCRB_PRIOR_SIGMA)), (s, 1, 1))
        self.active = False  # the tracker's slots hold a track
        self.b_on = False  # the bound's slot has started (truth seen)
        self.b_t = -math.inf  # time of the bound's last update at the truth
        self.mu = self.mu0.copy()
        self.t_s = -math.inf
        self.t_ns = -(2**63)
        self.t0_ns: int | None = None  # time origin of the state's clock (first instance seen)
        self.bad_run = 0
        self.segment = -1
        self.counts = TrackCounts()
        self.history: History | None = History() if record else None
        self.window_step: list[int] = []  # history step of each window's output (record only)
        self.b_history: list[tuple[float, FloatArray]] | None = [] if record else None
        self.window_bound_step: list[int] = []
        self._lin = _Linear(self.anchors, kind, None) if kind != "pair" else None
        self._fq: dict[float, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self._fq13: dict[float, tuple[FloatArray, FloatArray, FloatArray]] = {}
        self._gap_s = self.cfg.gap_s
        #: use the one-mode fast path (:meth:`_fast`) where it applies (False: tests compare)
        self.use_fast = True
        self._max_var = self.cfg.max_position_sigma_m**2
        self._q_one = float(self.mu0 @ self.psds)  # the recorded PSD of the one mode (CV)
        #: the joint 13-state ``(x, P)`` of the one-mode fast path while it is current (then
        #: ``xa``, ``Pa`` are stale; :meth:`_sync` writes them back)
        self._j13: tuple[FloatArray, FloatArray] | None = None
        self._fb: _FastBuffers | None = None

    # ------------------------------------------------------------------------------------
    def _init(
        self, meas: FloatArray, var: FloatArray, use: NDArray[np.bool_], ref: int, ref_var: float
    ) -> bool:
        assert self._lin is not None
        extra: dict[str, Any] = {}
        if self.kind == "rstd":  # the snapshot solver takes the reference's share in its column
            var = var.copy()
            var[ref] = ref_var if ref_var > 0 else 1.0
        if self.kind == "pair":
            assert self._lin.col_b is not None
            extra["anchors_b_m"] = self._lin.col_b
        fx = solve.solve(
            self._lin.col_a,
            meas[None, :],
            var[None, :],
            use[None, :],
            kind=self.kind,
            ref=np.array([ref]),
            **self.solver_kwargs,
            **extra,
        )
        if not bool(fx.solved[0]):
            return False
        sh, sv = self.cfg.init_velocity_sigma_mps
        p = np.zeros((6, 6))
        p[:3, :3] = fx.covariance_m2[0]
        p[3:, 3:] = np.diag([sh * sh, sh * sh, sv * sv])
        xa, pa = self.xa.copy(), self.Pa.copy()
        xa[: self.m] = np.concatenate([fx.position_m[0], np.zeros(3)])
        pa[: self.m] = p
        self.xa, self.Pa = xa, pa
        self.mu = self.mu0.copy()
        if self.side == "either":  # keep the side of the anchors the first fix is on
            lo, hi = self.z_lo, self.z_hi
            if fx.position_m[0, 2] >= self.anchors[:, 2].max():
                lo = max(lo, float(self.anchors[:, 2].max()))
            elif fx.position_m[0, 2] <= self.anchors[:, 2].min():
                hi = min(hi, float(self.anchors[:, 2].min()))
            self.bounds = (lo, hi)
        self.active = True
        self.bad_run = 0
        self.segment += 1
        self.counts.inits += 1
        return True

    def _deactivate(self) -> None:
        """End the track; its slots get finite placeholders (the bound's slot goes on)."""
        xa, pa = self.xa.copy(), self.Pa.copy()
        xa[: self.m] = 0.0
        pa[: self.m] = np.diag(np.square(PCRB_PRIOR_SIGMA))
        self.xa, self.Pa = xa, pa
        self.active = False

    def _fq_of(self, dt: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(F kron F)^T``, ``F^T``, every slot's ``Q`` and the modes' transition matrix, cached.

        ``vec(F P F^T) = (F kron F) vec(P)`` (row-major ``vec``): the prediction of all slots'
        covariances is then one 2-D product ``[M+1,36] x [36,36]``.
        """
        got = self._fq.get(dt)
        if got is None:
            f, qu = transition(dt, 1.0)
            qs = self._psd_all[:, None, None] * qu[None]
            if self.m > 1:
                sw = 1.0 - np.exp(-dt / np.asarray(self.cfg.imm_sojourn_s, dtype=np.float64))
                pi = np.array([[1.0 - sw[0], sw[0]], [sw[1], 1.0 - sw[1]]])
            else:
                pi = np.ones((1, 1))
            got = (np.ascontiguousarray(np.kron(f, f).T), np.ascontiguousarray(f.T), qs, pi)
            if len(self._fq) < 1024:
                self._fq[dt] = got
        return got

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if not dt > 0 or self.t_s == -math.inf:
            return
        kt, ft, qs, pi = self._fq_of(dt)
        xa, pa = self.xa, self.Pa
        s = pa.shape[0]
        if self.m > 1 and self.active:  # IMM mixing (Blom & Bar-Shalom 1988), two modes
            # w[i, j] = P(mode i before | mode j now) = pi_ij mu_i / c_j, c = mu pi (the
            # predicted mode probabilities). Mode j starts from x0_j = w_0j x_0 + w_1j x_1 and
            # P0_j = sum_i w_ij (P_i + (x_i - x0_j)(x_i - x0_j)^T) = w_0j P_0 + w_1j P_1 +
            # w_0j w_1j D with D = (x_0 - x_1)(x_0 - x_1)^T (x_0 - x0_j = w_1j (x_0 - x_1),
            # x_1 - x0_j = -w_0j (x_0 - x_1), w_0j + w_1j = 1): one [3,4] x [4,36] product
            # of the slots and D (the bound's slot kept), then the prediction
            (p00, p01), (p10, p11) = pi.tolist()
            mu0, mu1 = self.mu.tolist()
            c0 = mu0 * p00 + mu1 * p10
            c1 = mu0 * p01 + mu1 * p11
            d0, d1 = max(c0, 1e-300), max(c1, 1e-300)
            w00, w10, w01, w11 = p00 * mu0 / d0, p10 * mu1 / d0, p01 * mu0 / d1, p11 * mu1 / d1
            dx = xa[0] - xa[1]
            stack = np.concatenate((pa.reshape(s, 36), np.multiply.outer(dx, dx).reshape(1, 36)))
            mix_x = np.array([[w00, w10, 0.0], [w01, w11, 0.0], [0.0, 0.0, 1.0]])
            mix_p = np.array(
                [[w00, w10, 0.0, w00 * w10], [w01, w11, 0.0, w01 * w11], [0.0, 0.0, 1.0, 0.0]]
            )
            self.xa = mix_x.dot(xa).dot(ft)
            self.Pa = mix_p.dot(stack).dot(kt).reshape(s, 6, 6) + qs
            self.mu = np.array([c0, c1])
            return
        self.xa = xa.dot(ft)
        self.Pa = pa.reshape(s, 36).dot(kt).reshape(s, 6, 6) + qs

    def _merged(self) -> tuple[FloatArray, FloatArray]:
        if self.m == 1:
            return self.xa[0], self.Pa[0]
        # two modes: the spread sum_i mu_i (x_i - xm)(x_i - xm)^T is mu_0 mu_1 D (see _predict)
        mu0, mu1 = self.mu.tolist()
        xa = self.xa
        dx = xa[0] - xa[1]
        stack = np.concatenate(
            (self.Pa[:2].reshape(2, 36), np.multiply.outer(dx, dx).reshape(1, 36))
        )
        return self.mu.dot(xa[:2]), np.array([mu0, mu1, mu0 * mu1]).dot(stack).reshape(6, 6)

    def _gate(
        self,
        meas: FloatArray,
        w: FloatArray,
        gthr: FloatArray,
        sdv: FloatArray,
        n_use: int,
        ref: int,
        ref_var: float,
        wsum: float,
        out: FloatArray,
        w4: FloatArray | None = None,
    ) -> int:
        """Write the tracker's information after gating into ``out`` [M,4,4]; the kept count.

        ``out`` is ``[[Y, b], [b^T, nu^T R^-1 nu]]`` of each mode (``Y = H^T R^-1 H``, ``b = H^T
        R^-1 nu``; RSTD: ``R = diag(var) + ref_var 11^T``, inverted by Sherman-Morrison), left
        untouched when nothing is kept.

        Gated on the most manoeuvring mode's innovation variance (the last; one mode: itself):
        ``nu^2 <= chi2 * S_nn``. Since ``S_nn >= sdv``, all pass when ``nu^2 <= chi2 * sdv``
        (``gthr = chi2 * sdv``, infinite where unused), which is checked first.
        """
        assert self._lin is not None
        m = self.m
        if m == 1:
            g = self._lin.one(self.xa[0], meas, ref)
            nu = g[:, 3]
        else:  # two modes, transposed: [H | nu]^T [2,4,N]
            g = self._lin.modes(self.xa[:2], meas, ref)
            nu = g[1, 3]
        nu2 = nu * nu
        n_keep = n_use
        if np.count_nonzero(nu2 > gthr):
            if m == 1:
                hl = g[:, :3]
                sd = ((hl @ self.Pa[0, :3, :3]) * hl).sum(axis=1) + sdv
            else:
                ht = g[1, :3]
                sd = (ht * self.Pa[1, :3, :3].dot(ht)).sum(axis=0) + sdv
            keep = (nu2 <= self.gate * sd) & (w > 0)
            n_keep = int(np.count_nonzero(keep))
            if n_keep < n_use:
                w = np.where(keep, w, 0.0)
                wsum = float(w.sum())
        self.counts.measurements += n_use
        self.counts.gated += n_use - n_keep
        if n_keep:
            if m == 1:
                gw = g * w[:, None] if w4 is None or n_keep < n_use else g * w4
                np.dot(gw.T, g, out=out[0])
                if ref_var > 0:
                    s = w.dot(g)
                    out[0] -= s[:, None] * (s[None, :] / (1.0 / ref_var + wsum))
            else:  # [[Y, b], [b^T, nu^T R^-1 nu]] of each mode; RSTD: R^-1 by Sherman-Morrison
                np.matmul(g * w, g.transpose(0, 2, 1), out=out)
                if ref_var > 0:
                    s = g.dot(w)  # [2,4]: (1^T R_d^-1 [H | nu])
                    out -= s[:, :, None] * (s[:, None, :] / (1.0 / ref_var + wsum))
        return n_keep

    def _project(self) -> None:
        """Keep the height within the bounds.

        Each mode's mean is projected onto the bound in the metric of ``P^-1`` (Simon & Chia
        2002, estimate projection); the covariance is kept.
        """
        lo, hi = self.bounds
        for j in range(self.m):
            z = float(self.xa[j, 2])
            target = lo if z < lo else hi if z > hi else None
            if target is not None:
                col = self.Pa[j, :, 2]
                self.xa[j] = self.xa[j] - col * (z - target) / col[2]

    def _record(self) -> None:
        if self.history is not None and self.active:
            xm, pm = self._merged()
            self.history.t_s.append(self.t_s)
            self.history.segment.append(self.segment)
            self.history.x.append(xm.copy())
            self.history.p_tri.append(pm[_TRI].copy())
            self.history.q.append(float(self.mu @ self.psds))

    def step(
        self,
        t_ns: int,
        t_s: float,
        meas: FloatArray,
        var: FloatArray,
        use: NDArray[np.bool_],
        ref: int,
        *,
        bound_info: FloatArray | None = None,
    ) -> int:
        """Process one instance; returns the measurements used (0 when none, -1 not tracking).

        ``meas``, ``var``, ``use`` [N]. ``bound_info`` (``Y`` [3,3] of the measurements at the
        true position) advances the posterior CRB. :meth:`run` prepares a whole batch at once and
        calls :meth:`_step` directly.
        """
        self._sync()
        use = use & np.isfinite(meas) & np.isfinite(var) & (var > 0)
        ref_var = 0.0
        if self.kind == "rstd":  # the reference's share of the variance; its flag is not used
            rv = float(var[ref])
            ref_var = rv if math.isfinite(rv) and rv > 0 else 0.0
            use = use.copy()
            use[ref] = False
            if not ref_var > 0:
                use = np.zeros_like(use)
        var = np.where(use, var, 1.0)
        w = np.where(use, 1.0 / var, 0.0)
        sdv = var + ref_var
        blk = np.zeros((self.m + 1, 4, 4))
        if bound_info is not None:
            blk[self.m, :3, :3] = bound_info
        return self._step(
            t_ns,
            t_s,
            np.where(use, meas, 0.0),
            w,
            np.where(use, self.gate * sdv, np.inf),
            sdv,
            int(use.sum()),
            ref,
            ref_var,
            float(w.sum()),
            var,
            use,
            blk,
            bound_info is not None,
        )

    def _step(
        self,
        t_ns: int,
        t_s: float,
        meas: FloatArray,
        w: FloatArray,
        gthr: FloatArray,
        sdv: FloatArray,
        n_use: int,
        ref: int,
        ref_var: float,
        wsum: float,
        var: FloatArray,
        use: NDArray[np.bool_],
        blk: FloatArray,
        has_bound: bool,
        w4: FloatArray | None = None,
    ) -> int:
        """Process one prepared instance (see :meth:`run`); the return value as :meth:`step`.

        ``meas`` 0 where unused; ``w`` ``1 / var`` (0 where unused); ``gthr`` the gate's
        ``chi2 * sdv`` (infinite where unused); ``sdv`` each measurement's noise variance in the
        innovation; ``var``, ``use``: for a (re)start. ``blk`` [M+1,4,4]: zeros, with the bound's
        information at the truth in the last slot when ``has_bound``; the tracker's
        information is written into the other slots. ``w4`` [N,4]: ``w`` in every column (one
        mode only; None: formed from ``w``).
        """
        if t_ns <= self.t_ns:
            self.counts.skipped_instances += 1
            return -2
        self.counts.instances += 1
        m = self.m
        if self.active and t_s - self.t_s > self.cfg.gap_s:
            self.counts.reinit_gap += 1
            self._deactivate()
        was_active = self.active
        self._predict(t_s)
        if has_bound and not self.b_on:  # the bound starts at its prior
            pa = self.Pa.copy()
            pa[m] = np.diag(np.square(PCRB_PRIOR_SIGMA))
            self.Pa = pa
            self.b_on = True
        used = -1
        if was_active:
            if n_use:
                used = self._gate(meas, w, gthr, sdv, n_use, ref, ref_var, wsum, blk[:m], w4)
        elif n_use and self._init(meas, var, use, ref, ref_var):
            used = n_use
        upd = was_active and used > 0
        if upd or has_bound:
            self.xa, self.Pa, lik = _info_update(
                self.xa, self.Pa, blk[:, :3, :], m if upd and m > 1 else 0
            )
            if lik is not None:  # two modes
                n0, n1 = blk[:m, 3, 3].tolist()
                l0, l1 = lik[0] - 0.5 * n0, lik[1] - 0.5 * n1
                top = max(l0, l1)
                mu0, mu1 = self.mu.tolist()
                e0, e1 = mu0 * math.exp(l0 - top), mu1 * math.exp(l1 - top)
                tot = e0 + e1
                self.mu = np.array([e0 / tot, e1 / tot])
            if has_bound:
                self.b_t = t_s
                if self.b_history is not None:
                    self.b_history.append((t_s, self.Pa[m][_TRI].copy()))
            if upd:
                self._project()
        if was_active:
            if used == 0:
                self.bad_run += 1
            elif used > 0:
                self.bad_run = 0
            pa = self.Pa
            o = (m - 1) * 36
            sig = math.sqrt(max(pa.item(o) + pa.item(o + 7) + pa.item(o + 14), 0.0))
            if (
                self.bad_run >= self.cfg.divergence_instances
                or not sig <= self.cfg.max_position_sigma_m
            ):
                self.counts.reinit_divergence += 1
                self._deactivate()
                used = -1
        self.t_ns, self.t_s = t_ns, t_s
        if self.history is not None:
            self._record()
        return used

    def _sync(self) -> None:
        """Write the fast path's joint state back into ``xa``, ``Pa`` (when it is current)."""
        if self._j13 is not None:
            x, p = self._j13
            self.xa = np.stack([x[_I13[0]], x[_I13[1]]])
            self.Pa = np.stack([p[_IX13[0]], p[_IX13[1]]])
            self._j13 = None

    def _fast(
        self,
        t_ns: int,
        t_s: float,
        meas: FloatArray,
        sw3: FloatArray,
        gts: list[float],
        n_use: int,
        ref: int,
        ref_var: float,
        wsum: float,
        b7: FloatArray,
        b73: FloatArray,
        has_bound: bool,
    ) -> int:
        """One instance of the one-mode tracker in the common case, on the joint 13-state.

        The same algebra as :meth:`_step` (prediction, gate check, information update, height
        projection, divergence check) for an active track, a later instance within the gap,
        usable measurements of which the gate keeps at least one, and a bound already started
        (or none): returns the measurements used; -1 (nothing changed) otherwise, and
        :meth:`_step` takes it. The
        track and the bound are one 13 x 13 block-diagonal covariance, so each product is one
        2-D call, and every call writes into the preallocated arrays of :class:`_FastBuffers`
        (NumPy's per-call overhead, ~0.5-1 us, is nearly all of the cost at this size).

        ``sw3`` [3N]: ``sqrt(1 / var)`` of each used measurement, 0 for the others, three times
        (``sw``: the first N); the rows of ``H`` and ``nu`` are whitened by it, so that ``Y | b``
        is one product. ``gts``: the gate
        check's ``chi2 * sdv / var`` (0 where unused) against the whitened ``nu^2``, as a list.
        ``b7`` [7,7]: the bound's ``Y`` in ``[4:7, 4:7]`` (when ``has_bound``), zeros elsewhere;
        ``b73`` its rows ``:3``, into which the track's ``[Y | b | 0]`` is written.
        """
        dt = t_s - self.t_s
        if not (
            t_ns > self.t_ns
            and 0 < dt <= self._gap_s
            and self.active
            and n_use
            and (self.b_on or not has_bound)
        ):
            return -1
        lin = self._lin
        assert lin is not None
        fb = self._fb
        if fb is None or fb.n != lin.n:
            self._sync()
            fb = self._fb = _FastBuffers(lin.n)
        src = fb.cur
        if self._j13 is None:  # enter the joint state (dummy entry 3 = 1)
            m0, x0, p0 = fb.st[src][:3]
            m0.fill(0.0)
            for s in (0, 1):
                x0[_I13[s]] = self.xa[s]
                p0[_IX13[s]] = self.Pa[s]
            x0[3] = 1.0
        got = self._fq13.get(dt)
        if got is None:
            f, qu = transition(dt, 1.0)
            f13 = np.zeros((13, 13))
            q14 = np.zeros((14, 13))
            for s in (0, 1):
                f13[_IX13[s]] = f
                q14[_IX13[s]] = self._psd_all[s] * qu
            f13[3, 3] = 1.0
            fa = np.eye(14)  # [[F, 0], [0, 1]]: F_aug [P; x^T] F^T = [F P F^T; (F x)^T]
            fa[:13, :13] = f13
            got = (fa, np.ascontiguousarray(f13.T), q14)
            if len(self._fq13) < 1024:
                self._fq13[dt] = got
        fa, f13t, q14 = got
        (fm, d, d3, d0, d1, d2, db, db3, dbx, dby, dbz, r3, r, rb, c, c3, nu, u3, gt, h3, h3f,
         nus, gtt, sv, bp, bp7, t, t3, u, dgesv) = fb.kit  # fmt: skip
        sw = sw3[: fb.n]
        dst = 1 - src
        m, x, p, rows, cols = fb.st[dst]
        fa.dot(fb.ms[src], out=fm)
        fm.dot(f13t, out=m)
        np.add(m, q14, out=m)
        lin.sel_a.dot(x, out=d)
        np.hypot(d0, d1, out=r3)
        np.hypot(r3, d2, out=r3)
        kind = self.kind
        if kind == "toa":
            np.subtract(meas, r, out=nu)
            np.divide(sw3, r3, out=c3)
            np.multiply(d0, c3, out=h3f)
        else:
            np.divide(d3, r, out=u3)
            if kind == "pair":
                assert lin.sel_b is not None
                lin.sel_b.dot(x, out=db)
                np.hypot(dbx, dby, out=rb)
                np.hypot(rb, dbz, out=rb)
                np.subtract(r, rb, out=c)
                np.divide(db3, rb, out=h3)
                np.subtract(u3, h3, out=u3)
            else:
                np.subtract(r, r.item(ref), out=c)
                np.subtract(u3, u3[:, ref : ref + 1].copy(), out=u3)
            np.subtract(meas, c, out=nu)
            np.multiply(u3, sw, out=h3)
        np.multiply(nu, sw, out=nus)
        nl = nus.tolist()
        used = n_use
        if max(map(_SUB, map(_MUL, nl, nl), gts)) > 0.0:  # the gate must look closer (as
            # _gate, on the whitened rows)
            used, sw, wsum = self._fast_gate(nl, gts, p, h3, gt, sw, n_use, wsum)
            if not used:  # every measurement gated out: the general path
                return -1
        h3.dot(gtt, out=b73)  # [Y | b | 0] of the track
        if ref_var > 0:
            gt.dot(sw, out=sv)  # 1^T R_d^-1 [H | nu | 0]
            b73 -= np.multiply.outer(sv[:3], sv / (1.0 / ref_var + wsum))
        b7.dot(rows, out=bp)
        np.add(bp, _EYE7_13, out=bp)
        z = dgesv(bp7, b7)[2]  # (I + B P77)^-1 B
        cols.dot(z, out=t)
        np.add(x, t3, out=x)
        t.dot(rows, out=u)
        np.subtract(p, u, out=p)
        cn = self.counts
        cn.instances += 1
        cn.measurements += n_use
        cn.gated += n_use - used
        lo, hi = self.bounds
        zz = x.item(2)
        if zz < lo or zz > hi:  # the projection of _project, on the track's part
            i0 = _I13[0]
            col = p[i0, 2]
            x[i0] -= col * (zz - (lo if zz < lo else hi)) / col[2]
        self.bad_run = 0
        self.t_ns = t_ns
        self.t_s = t_s
        if has_bound:
            self.b_t = t_s
            if self.b_history is not None:
                self.b_history.append((t_s, p.take(_TRI13[1])))
        fb.cur = dst
        self._j13 = (x, p)
        if not p.item(0) + p.item(14) + p.item(28) <= self._max_var:
            self._sync()
            self.counts.reinit_divergence += 1
            self._deactivate()
        elif self.history is not None:  # what _record keeps of the one mode
            h = self.history
            h.t_s.append(t_s)
            h.segment.append(self.segment)
            h.x.append(x.take(_I13[0]))
            h.p_tri.append(p.take(_TRI13[0]))
            h.q.append(self._q_one)
        return used

    def _fast_gate(
        self,
        nl: list[float],
        gts: list[float],
        p: FloatArray,
        h3: FloatArray,
        gt: FloatArray,
        sw: FloatArray,
        n_use: int,
        wsum: float,
    ) -> tuple[int, FloatArray, float]:
        """Apply the gate of :meth:`_gate` in the fast path, when its cheap check flags a value.

        ``nl``: the whitened innovations ``nu / sigma`` [N]; ``p`` the predicted joint covariance
        (the track's position block ``[:3, :3]``), ``h3`` the whitened ``H^T`` [3,N] (a view of
        ``gt``). A measurement is kept when ``(nu / sigma)^2 <= chi2 (h P h^T / sigma^2) + gts``
        (``nu^2 <= chi2 S_nn``, both sides over ``sigma^2``). The columns of ``gt`` of the others
        are zeroed. Returns the count kept, the weights ``sqrt(1 / var)`` of the kept ones and
        their sum of ``1 / var``.
        """
        hph: list[float] = (h3 * p[:3, :3].dot(h3)).sum(axis=0).tolist()
        gate = self.gate
        drop = [
            n
            for n, (a_n, g_n, s_n) in enumerate(zip(nl, gts, hph, strict=True))
            if g_n > 0 and not a_n * a_n <= gate * s_n + g_n
        ]
        if not drop:
            return n_use, sw, wsum
        if len(drop) >= n_use:
            return 0, sw, wsum
        gt[:, drop] = 0.0
        sw = sw.copy()
        sw[drop] = 0.0
        return n_use - len(drop), sw, float((sw * sw).sum())

    def coast_to(self, t_ns: int, t_s: float) -> None:
        """Predict the state to a window's time when its latest instance was already seen or empty."""
        self._sync()
        if (self.active or self.b_on) and t_s > self.t_s:
            self._predict(t_s)
            self.t_s = t_s
            self.t_ns = t_ns
            self._record()

    def _bound_information(
        self,
        truth: FloatArray,
        w: FloatArray,
        ref: NDArray[np.int64],
        ref_var: FloatArray,
    ) -> FloatArray:
        """``Y`` of the measurements at the true positions ``truth`` [B,K,3], ``[B,K,3,3]``."""
        assert self._lin is not None
        d = truth[:, :, None, :] - self._lin.col_a[None, None]
        h = d / np.sqrt(np.sum(d * d, axis=3))[..., None]
        if self.kind == "pair":
            assert self._lin.col_b is not None
            db = truth[:, :, None, :] - self._lin.col_b[None, None]
            h = h - db / np.sqrt(np.sum(db * db, axis=3))[..., None]
        elif self.kind == "rstd":
            h = h - np.take_along_axis(h, ref[:, None, None, None], axis=2)
        hw = h * w[..., None]
        y = np.einsum("bkni,bknj->bkij", hw, h)
        if self.kind == "rstd":
            g = np.sum(hw, axis=2)
            with np.errstate(divide="ignore"):
                c = np.where(ref_var > 0, 1.0 / np.where(ref_var > 0, ref_var, 1.0), 0.0)
            c = c + w.sum(axis=2)
            y = y - np.where(c > 0, 1.0 / np.where(c > 0, c, 1.0), 0.0)[..., None, None] * (
                g[..., :, None] * g[..., None, :]
            )
        return np.asarray(y, dtype=np.float64)

    def run(
        self,
        meas_m: FloatArray,
        var_m2: FloatArray,
        valid: NDArray[np.bool_],
        t_ns: NDArray[np.int64],
        ref: NDArray[np.int64],
        pair_cols: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
        truth_pos_m: FloatArray | None = None,
    ) -> tuple[Fixes, FloatArray]:
        """Track through a batch ``[B,K,N]`` with instance times ``t_ns`` [B,K] (ns).

        One fix per window at its latest instance (the posterior at that instance), unsolved
        before the first fix and after a divergence. ``pair_cols``: the deployment columns of the
        A and B anchor of every pair column (kind ``pair``). With ``truth_pos_m`` [B,K,3] the
        posterior CRB runs along; returned is its RMS position bound ``sqrt(trace)`` (m) at each
        window's latest instance, ``[B]`` (NaN without truth).
        """
        b, k, _ = meas_m.shape
        if self.kind == "pair":
            self._lin = _Linear(self.anchors, self.kind, pair_cols)
        if self.t0_ns is None:
            self.t0_ns = int(t_ns[0, 0])
        t_s = (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) * 1e-9
        ref = np.asarray(ref, dtype=np.int64)
        # everything that does not depend on the state, for the whole batch at once
        use_all = valid & np.isfinite(meas_m) & np.isfinite(var_m2) & (var_m2 > 0)
        ref_var = np.zeros((b, k))
        if self.kind == "rstd":  # the reference column holds its share of the variance only (its
            # valid flag and value are not used, as in the snapshot solver)
            rows = np.arange(b)
            rv = var_m2[rows, :, ref]  # [B,K]
            ref_ok = np.isfinite(rv) & (rv > 0)
            ref_var = np.where(ref_ok, rv, 0.0)
            use_all = use_all.copy()
            use_all[rows, :, ref] = False
            use_all &= ref_ok[..., None]
        var1 = np.where(use_all, var_m2, 1.0)
        w_all = np.where(use_all, 1.0 / var1, 0.0)
        sdv_all = var1 + ref_var[..., None]
        gthr_all = np.where(use_all, self.gate * sdv_all, np.inf)
        meas0 = np.where(use_all, meas_m, 0.0)
        n_use: list[list[int]] = use_all.sum(axis=2).tolist()
        wsum: list[list[float]] = w_all.sum(axis=2).tolist()
        truth_ok: NDArray[np.bool_] = np.zeros((b, k), dtype=bool)
        if truth_pos_m is not None:
            truth_ok = np.asarray(np.isfinite(truth_pos_m).all(axis=2), dtype=bool)
        # per instance: the tracker's information goes into slots :M, the bound's is in slot M
        blk_all = np.zeros((b, k, self.m + 1, 4, 4))
        if truth_pos_m is not None and truth_ok.any():
            assert self._lin is not None
            y_b = self._bound_information(
                np.where(truth_ok[..., None], truth_pos_m, 0.0), w_all, ref, ref_var
            )
            blk_all[:, :, self.m, :3, :3] = np.where(truth_ok[..., None, None], y_b, 0.0)
        t_list = t_ns.tolist()
        ts_list = t_s.tolist()
        ref_list = ref.tolist()
        rv_list = ref_var.tolist()
        tok_list: list[list[bool]] = truth_ok.tolist()
        xs = np.full((b, 6), np.nan)
        ps = np.full((b, 6, 6), np.nan)
        pb = np.full((b, 3, 3), np.nan)
        n_used = np.zeros(b, dtype=np.int64)
        w4_all = np.repeat(w_all[..., None], 4, axis=3) if self.m == 1 else None
        step = self._step
        fast = self.use_fast and self.m == 1
        if fast:
            b7_all = np.zeros((b, k, 7, 7))
            b7_all[:, :, 4:7, 4:7] = blk_all[:, :, 1, :3, :3]
            b73_all = b7_all[:, :, :3]
            sw_all = np.tile(np.sqrt(w_all), 3)  # [B,K,3N]
            gts_all: list[list[list[float]]] = np.where(
                use_all, self.gate * sdv_all * w_all, 0.0
            ).tolist()
        # windows that end on the fast path: their joint state, unpacked after the loop
        nf = b if fast else 0
        x13s = np.zeros((nf, 13))
        p13s = np.zeros((nf, 13, 13))
        on13 = np.zeros(b, dtype=bool)
        b13 = np.zeros(b, dtype=bool)
        for wi in range(b):
            r = ref_list[wi]
            got = 0
            tw, tsw, tok, nu_w, ws_w, rv_w = (
                t_list[wi],
                ts_list[wi],
                tok_list[wi],
                n_use[wi],
                wsum[wi],
                rv_list[wi],
            )
            mw, ww, gw, sw, vw, uw, bw = (
                meas0[wi],
                w_all[wi],
                gthr_all[wi],
                sdv_all[wi],
                var1[wi],
                use_all[wi],
                blk_all[wi],
            )
            w4w = w4_all[wi] if w4_all is not None else None
            if fast:
                b7w, b73w, sww, gtw = b7_all[wi], b73_all[wi], sw_all[wi], gts_all[wi]
            for i in range(k):
                if fast:
                    used = self._fast(
                        tw[i],
                        tsw[i],
                        mw[i],
                        sww[i],
                        gtw[i],
                        nu_w[i],
                        r,
                        rv_w[i],
                        ws_w[i],
                        b7w[i],
                        b73w[i],
                        tok[i],
                    )
                    if used >= 0:
                        got = used if self.active else -1
                        continue
                    self._sync()
                got = step(
                    tw[i],
                    tsw[i],
                    mw[i],
                    ww[i],
                    gw[i],
                    sw[i],
                    nu_w[i],
                    r,
                    rv_w[i],
                    ws_w[i],
                    vw[i],
                    uw[i],
                    bw[i],
                    tok[i],
                    None if w4w is None else w4w[i],
                )
            last_used = max(got, 0)
            if tw[-1] > self.t_ns:
                self.coast_to(tw[-1], tsw[-1])
            ok_b = self.b_on and tok[-1] and self.b_t == tsw[-1]
            j13 = self._j13
            if j13 is not None:
                x13s[wi] = j13[0]
                p13s[wi] = j13[1]
                on13[wi] = self.active
                b13[wi] = ok_b
            elif ok_b:
                pb[wi] = self.Pa[self.m, :3, :3]
            if self.b_history is not None:
                self.window_bound_step.append(len(self.b_history) - 1 if ok_b else -1)
            if self.history is not None:
                self.window_step.append(len(self.history.t_s) - 1 if self.active else -1)
            if not self.active:
                continue
            if j13 is None:
                if self.m == 1:
                    xs[wi] = self.xa[0]
                    ps[wi] = self.Pa[0]
                else:
                    xs[wi], ps[wi] = self._merged()
            n_used[wi] = last_used
        self._sync()
        if on13.any() or b13.any():
            i0 = _I13[0]
            xs[on13] = x13s[on13][:, i0]
            ps[on13] = p13s[on13][:, i0[:, None], i0[None, :]]
            pb[b13] = p13s[b13, 4:7, 4:7]
        ok = np.isfinite(xs[:, 0])
        status = np.where(ok, STATUS_CONVERGED, STATUS_FAILED).astype(np.int64)
        pos = xs[:, :3].copy()
        cov = ps[:, :3, :3]
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        pcrb = np.sqrt(np.maximum(np.trace(pb, axis1=1, axis2=2), 0.0))
        res = self._residual_rms(pos, meas_m[:, -1], var_m2[:, -1], use_all[:, -1], ref)
        fixes = Fixes(pos, cov, res, np.zeros(b, dtype=np.int64), status, n_used, xs[:, 3:].copy())
        return fixes, pcrb

    def _residual_rms(
        self,
        pos: FloatArray,
        meas: FloatArray,
        var: FloatArray,
        use: NDArray[np.bool_],
        ref: NDArray[np.int64],
    ) -> FloatArray:
        """Weighted RMS residual (m) of each window's latest instance at its fix, ``[B]``.

        ``sqrt(mean(nu^2 / r) * mean(r))`` over the used measurements (``r`` the variance of each
        one's innovation from the measurement noise); NaN where unsolved or nothing used.
        """
        assert self._lin is not None
        b = pos.shape[0]
        col_a = self._lin.col_a
        d = pos[:, None, :] - col_a[None]
        rng = np.sqrt(np.einsum("bni,bni->bn", d, d))
        use = use & np.isfinite(pos[:, :1])
        var_r = var
        if self.kind == "pair":
            assert self._lin.col_b is not None
            db = pos[:, None, :] - self._lin.col_b[None]
            pred = rng - np.sqrt(np.einsum("bni,bni->bn", db, db))
        elif self.kind == "rstd":
            rows = np.arange(b)
            pred = rng - rng[rows, ref][:, None]
            var_r = var + var[rows, ref][:, None]
            use = use.copy()
            use[rows, ref] = False
        else:
            pred = rng
        nu2 = np.where(use, (meas - pred) ** 2, 0.0)
        vr = np.where(use, var_r, 0.0)
        n = use.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(
                n > 0,
                np.sqrt(
                    np.sum(np.where(use, nu2 / np.where(use, vr, 1.0), 0.0), axis=1)
                    / n
                    * (vr.sum(axis=1) / n)
                ),
                np.nan,
            )


# ------------------------------------------------------------------------------------------
# smoothing


def rts_smooth(
    t_s: FloatArray,
    segment: NDArray[np.int64],
    x: FloatArray,
    p: FloatArray,
    q: float | FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Smooth filtered means and covariances (Rauch-Tung-Striebel, fixed interval).

    The means ``x`` are [S,6], the covariances ``p`` [S,6,6] at times ``t_s`` [S]; steps of
    different ``segment`` are not linked. ``q``: the white-acceleration PSD, one for all steps or
    one per step ``[S]`` (that of the step to the next).

    What does not depend on the smoothed states (each step's ``F``, ``Q``, predicted mean and
    covariance, and the gain ``C = P_f F^T P_p^-1``) is computed for all steps at once; the
    backward pass is then two products per step.
    """
    xs = x.copy()
    ps = p.copy()
    n = len(t_s)
    if n < 2:
        return xs, ps
    qa = np.broadcast_to(np.asarray(q, dtype=np.float64), (n,))
    seg = np.asarray(segment)
    link = np.flatnonzero(seg[:-1] == seg[1:])  # steps i linked to i + 1
    if link.size == 0:
        return xs, ps
    t = np.asarray(t_s, dtype=np.float64)
    f, qm = _transitions(t[link + 1] - t[link], qa[link])
    xl, pl = x[link], p[link]
    fp = f @ pl
    xp = (f @ xl[:, :, None])[..., 0]
    pp = fp @ f.transpose(0, 2, 1) + qm
    c = _solve_np(pp, fp).transpose(0, 2, 1)  # P_f F^T P_p^-1 (P_p symmetric)
    ct = c.transpose(0, 2, 1)
    dot = np.dot
    means = bool(np.any(x))  # all zero (the bound's history): the smoothed means stay zero
    for j, i in zip(range(link.size - 1, -1, -1), link[::-1].tolist(), strict=True):
        cj = c[j]
        if means:
            xs[i] = xl[j] + dot(cj, xs[i + 1] - xp[j])
        pi = pl[j] + dot(dot(cj, ps[i + 1] - pp[j]), ct[j])
        ps[i] = 0.5 * (pi + pi.T)
    return xs, ps


def unpack_history(h: History) -> tuple[FloatArray, NDArray[np.int64], FloatArray, FloatArray]:
    """Return the history as arrays: times [S], segments [S], means [S,6], covariances [S,6,6]."""
    n = len(h.t_s)
    p = np.zeros((n, 6, 6))
    if n:
        tri = np.asarray(h.p_tri)
        p[:, _TRI[0], _TRI[1]] = tri
        p[:, _TRI[1], _TRI[0]] = tri
    x = np.asarray(h.x).reshape(n, 6)
    return np.asarray(h.t_s, dtype=np.float64), np.asarray(h.segment, dtype=np.int64), x, p


def _tri_to_full(tri: FloatArray) -> FloatArray:
    n = tri.shape[0]
    p = np.zeros((n, 6, 6))
    if n:
        p[:, _TRI[0], _TRI[1]] = tri
        p[:, _TRI[1], _TRI[0]] = tri
    return p


def smoothed_fixes(tracker: Tracker) -> tuple[Fixes, FloatArray]:
    """Return the smoothed fix of every window the (recording) tracker has output, in order.

    With them the smoothing posterior CRB ``sqrt(trace)`` (m) of each window ``[B]`` (NaN where
    the tracker ran without truth).
    """
    assert tracker.history is not None
    t, seg, x, p = unpack_history(tracker.history)
    xs, ps = rts_smooth(t, seg, x, p, np.asarray(tracker.history.q, dtype=np.float64))
    idx = np.asarray(tracker.window_step, dtype=np.int64)
    b = idx.size
    ok = idx >= 0
    pos = np.full((b, 3), np.nan)
    vel = np.full((b, 3), np.nan)
    cov = np.full((b, 3, 3), np.nan)
    pos[ok] = xs[idx[ok], :3]
    vel[ok] = xs[idx[ok], 3:]
    cov[ok] = ps[idx[ok], :3, :3]
    status = np.where(ok, STATUS_CONVERGED, STATUS_FAILED).astype(np.int64)
    zeros = np.zeros(b, dtype=np.int64)
    pcrb = np.full(b, np.nan)
    bh = tracker.b_history
    if bh:
        bt = np.array([s[0] for s in bh])
        bp = _tri_to_full(np.array([s[1] for s in bh]))
        _, bps = rts_smooth(
            bt,
            np.zeros(bt.size, dtype=np.int64),
            np.zeros((bt.size, 6)),
            bp,
            tracker.cfg.accel_psd_m2ps3,
        )
        bi = np.asarray(tracker.window_bound_step, dtype=np.int64)
        okb = bi >= 0
        tr = np.trace(bps[bi[okb], :3, :3], axis1=1, axis2=2)
        pcrb[okb] = np.sqrt(np.maximum(tr, 0.0))
    return Fixes(pos, cov, np.full(b, np.nan), zeros, status, zeros.copy(), vel), pcrb


# ------------------------------------------------------------------------------------------
# the posterior Cramer-Rao bound


def posterior_crb(
    anchors_m: FloatArray,
    truth_pos_m: FloatArray,
    var_m2: FloatArray,
    valid: NDArray[np.bool_],
    t_s: FloatArray,
    ref: NDArray[np.int64],
    kind: MeasurementKind,
    p0: FloatArray,
    q: float,
    anchors_b_m: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Compute the filtering and smoothing posterior CRB (position covariance [S,3,3]).

    The bound runs over a flight's instances ``[S]`` in time order (Tichavsky, Muravchik,
    Nehorai 1998):
    ``J_{k+1} = (Q + F J_k^-1 F^T)^-1 + H^T R^-1 H`` with ``H`` at the true position and ``R``
    from the reported variances (the realised ones stand in for the expectation over the
    channel). For linear-Gaussian dynamics the smoothing bound is the RTS backward pass of the
    same recursion (the full-trajectory information matrix is block tridiagonal). ``p0``: the
    prior covariance of the first state (its inverse is ``J_0``). Kind ``pair``: ``anchors_m``
    and ``anchors_b_m`` are the A and B anchor of each column. :class:`Tracker` runs the same
    recursion along its instances (with :data:`PCRB_PRIOR_SIGMA`).
    """
    n = truth_pos_m.shape[0]
    pf = np.zeros((n, 6, 6))
    p = p0.copy()
    zero6 = np.zeros(6)
    for i in range(n):
        if i > 0:
            f, qm = transition(float(t_s[i] - t_s[i - 1]), q)
            p = f @ p @ f.T + qm
        use = valid[i] & np.isfinite(var_m2[i]) & (var_m2[i] > 0)
        m = measurement_model(
            truth_pos_m[i],
            anchors_m,
            np.zeros(anchors_m.shape[0]),
            var_m2[i],
            use,
            kind,
            int(ref[i]),
            anchors_b_m,
        )
        if m is not None:
            _, h, r, _ = m
            info = np.linalg.inv(p) + h.T @ np.linalg.solve(r, h)
            p = np.linalg.inv(info)
            p = 0.5 * (p + p.T)
        pf[i] = p
    _, ps = rts_smooth(t_s, np.zeros(n, dtype=np.int64), np.tile(zero6, (n, 1)), pf, q)
    return pf[:, :3, :3], ps[:, :3, :3]


# ------------------------------------------------------------------------------------------
# a log's tracker state across batches (what ``run_chain`` carries for the track/smooth chains)

TrackEstimator = Literal["track", "smooth"]
ESTIMATORS: tuple[TrackEstimator, ...] = ("track", "smooth")


@dataclass
class _Part:
    tracker: Tracker
    anchors_m: FloatArray


PairCols = tuple[NDArray[np.int64], NDArray[np.int64]]


class TrackState:
    """One chain's tracker over the batches of a log, in order.

    ``track``: each batch continues the causal filter. ``smooth``: :meth:`prepass` the whole log
    first (the tracker records its state history, then :meth:`finish` smooths it), after which
    :meth:`fixes` hands out the smoothed fixes batch by batch; without a prepass each batch is
    smoothed on its own. A change of the gNB positions (a new deployment) starts a new tracker.
    After each :meth:`fixes`, :attr:`last_pcrb_m` holds the posterior CRB of that batch's
    windows (``sqrt(trace)`` of the position bound, m; NaN without truth).
    """

    def __init__(self, estimator: str, config: TrackConfig | None = None) -> None:
        self.estimator = estimator
        self.config = config or TrackConfig()
        self.parts: list[_Part] = []
        self._smoothed: list[tuple[Fixes, FloatArray]] | None = None
        self._cursor = (0, 0)  # (part, window)
        self.last_pcrb_m: FloatArray = np.zeros(0)

    @property
    def counts(self) -> TrackCounts:
        """The counts of all parts' trackers, summed."""
        total = TrackCounts()
        for part in self.parts:
            for k, v in part.tracker.counts.__dict__.items():
                setattr(total, k, getattr(total, k) + v)
        return total

    def _tracker(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        solver_kwargs: Mapping[str, Any],
        record: bool,
    ) -> Tracker:
        if not self.parts or not np.array_equal(self.parts[-1].anchors_m, anchors_m):
            self.parts.append(
                _Part(Tracker(anchors_m, kind, self.config, solver_kwargs, record), anchors_m)
            )
        return self.parts[-1].tracker

    def _run(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        prep: Any,
        t_ns: NDArray[np.int64],
        ref: NDArray[np.int64],
        solver_kwargs: Mapping[str, Any],
        record: bool,
        pair_cols: PairCols | None,
        truth_pos_m: FloatArray | None,
    ) -> tuple[Fixes, FloatArray]:
        tr = self._tracker(np.asarray(anchors_m, dtype=np.float64), kind, solver_kwargs, record)
        return tr.run(prep.meas_m, prep.var_m2, prep.valid, t_ns, ref, pair_cols, truth_pos_m)

    def prepass(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        prep: Any,
        t_ns: NDArray[np.int64],
        ref: NDArray[np.int64],
        solver_kwargs: Mapping[str, Any],
        pair_cols: PairCols | None = None,
        truth_pos_m: FloatArray | None = None,
    ) -> None:
        """Feed one batch of the first pass (smooth)."""
        self._run(anchors_m, kind, prep, t_ns, ref, solver_kwargs, True, pair_cols, truth_pos_m)

    def finish(self) -> None:
        """Smooth the recorded history of the prepass."""
        self._smoothed = [smoothed_fixes(part.tracker) for part in self.parts]
        for part in self.parts:  # the history is no longer needed
            part.tracker.history = None
            part.tracker.b_history = None
        self._cursor = (0, 0)

    def fixes(
        self,
        anchors_m: FloatArray,
        kind: MeasurementKind,
        prep: Any,
        t_ns: NDArray[np.int64],
        ref: NDArray[np.int64],
        solver_kwargs: Mapping[str, Any],
        pair_cols: PairCols | None = None,
        truth_pos_m: FloatArray | None = None,
    ) -> Fixes:
        """Return the fixes of the next batch ``[B]`` (the bound in :attr:`last_pcrb_m`)."""
        if self.estimator == "track":
            fx, self.last_pcrb_m = self._run(
                anchors_m, kind, prep, t_ns, ref, solver_kwargs, False, pair_cols, truth_pos_m
            )
            return fx
        if self._smoothed is None:  # no prepass: smooth this batch alone
            tr = Tracker(
                np.asarray(anchors_m, dtype=np.float64), kind, self.config, solver_kwargs, True
            )
            tr.run(prep.meas_m, prep.var_m2, prep.valid, t_ns, ref, pair_cols, truth_pos_m)
            self.parts.append(_Part(tr, np.asarray(anchors_m, dtype=np.float64)))
            fx, self.last_pcrb_m = smoothed_fixes(tr)
            return fx
        b = int(np.asarray(t_ns).shape[0])
        out: list[Fixes] = []
        bound: list[FloatArray] = []
        part, w = self._cursor
        need = b
        while need:
            if part >= len(self._smoothed):
                raise RuntimeError("the smoother's first pass saw fewer windows than the second")
            fx, pb = self._smoothed[part]
            take = min(need, len(fx) - w)
            sl = slice(w, w + take)
            out.append(
                Fixes(
                    fx.position_m[sl],
                    fx.covariance_m2[sl],
                    fx.residual_rms_m[sl],
                    fx.iterations[sl],
                    fx.status[sl],
                    fx.n_used[sl],
                    None if fx.velocity_mps is None else fx.velocity_mps[sl],
                )
            )
            bound.append(pb[sl])
            need -= take
            w += take
            if w >= len(fx):
                part, w = part + 1, 0
        self._cursor = (part, w)
        self.last_pcrb_m = np.concatenate(bound) if bound else np.zeros(0)
        if len(out) == 1:
            return out[0]

        def cat(k: str) -> Any:
            return np.concatenate([getattr(f, k) for f in out])

        return Fixes(
            cat("position_m"),
            cat("covariance_m2"),
            cat("residual_rms_m"),
            cat("iterations"),
            cat("status"),
            cat("n_used"),
            velocity_mps=cat("velocity_mps"),
        )


def config_for(motion_model: str | None) -> TrackConfig:
    """Return the default configuration with ``motion_model`` (None: the default model).

    Raises
    ------
    ConfigError
        ``motion_model`` is not one of :data:`MOTION_MODELS`.
    """
    if motion_model is None:
        return TrackConfig()
    if motion_model not in MOTION_MODELS:
        raise ConfigError(
            f"motion model must be one of {', '.join(MOTION_MODELS)}, got {motion_model!r}"
        )
    return TrackConfig(motion_model=motion_model)


def chain_label(estimator: str, config: TrackConfig | None = None) -> str:
    """Return the chain label of a track/smooth estimator with every parameter in effect."""
    c = config or TrackConfig()
    if c.motion_model == "imm":
        name = "imm-cv2" if estimator == "track" else "imm-cv2+rts"
        q = (
            f"accel_psd_m2ps3={c.imm_accel_psd_m2ps3[0]:.4g}/{c.imm_accel_psd_m2ps3[1]:.4g},"
            f"sojourn_s={c.imm_sojourn_s[0]:g}/{c.imm_sojourn_s[1]:g}"
        )
    else:
        name = "ekf-cv" if estimator == "track" else "ekf-cv+rts"
        q = f"accel_psd_m2ps3={c.accel_psd_m2ps3:.4g}"
    return (
        f"{name}({q},"
        f"gate_probability={c.gate_probability:g},gap_s={c.gap_s:g},"
        f"divergence_instances={c.divergence_instances},max_position_sigma_m={c.max_position_sigma_m:g})"
    )
