"""Air-to-ground channel: LOS probability, path loss, shadow fading, Rician wideband fading.

NumPy-only functions, vectorised by broadcasting (``docs/background.md`` §A2G channel; TR 36.777 Annex B UMi-AV;
TR 38.901 §7.4.1-7.4.2 UMi-Street Canyon; the paper's Eq. 1-3).

Distances are metres, heights metres above ground, frequencies Hz, losses dB.

Altitude regimes (``low_altitude_los``):

``"umi-street-canyon"`` (default)
    TR 36.777 as prescribed: for UAV heights h <= 22.5 m use TR 38.901 UMi-Street Canyon (LOS
    probability, path loss and shadow fading); the UMi-AV formulas only above 22.5 m.
``"aerial"``
    The paper's literal use: the UMi-AV formulas at every altitude (also at 20 m).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.model.constants import C_MPS

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: TR 36.777: UMi-AV formulas apply for 22.5 m < h <= 300 m.
AERIAL_MIN_HEIGHT_M: float = 22.5
LowAltitudeLos = Literal["umi-street-canyon", "aerial"]
LOW_ALTITUDE_LOS_MODELS: tuple[LowAltitudeLos, ...] = ("umi-street-canyon", "aerial")

#: Effective environment height of TR 38.901 UMi (Table 7.4.1-1 note 1), metres.
UMI_ENV_HEIGHT_M: float = 1.0
#: Guard: smallest effective antenna height h' = h - h_E used in the breakpoint distance. A gNB at
#: or below the 1 m environment height (the paper draws heights U(0, 5) m) would make d'_BP <= 0.
MIN_EFFECTIVE_HEIGHT_M: float = 1.0


def _h(h_m: ArrayLike, *, name: str = "UAV height") -> FloatArray:
    h = np.asarray(h_m, dtype=np.float64)
    # p1 = 233.98 log10(h) - 0.95 must be positive: h > 1.0094 m.
    if np.any(~(h >= 1.5)):
        raise ConfigError(f"{name} must be >= 1.5 m, got min {float(np.min(h))}")
    return h


def los_probability_umi_av(d2d_m: ArrayLike, h_m: ArrayLike) -> FloatArray:
    """UMi-AV LOS probability (TR 36.777 Table B-1; paper Eq. 1-2).

    ``P = 1`` for ``d2D <= d1``, else ``d1/d2D + exp(-d2D/p1) (1 - d1/d2D)`` with
    ``d1 = max(294.05 log10 h - 432.94, 18)`` and ``p1 = 233.98 log10 h - 0.95``. The TR defines
    it for 22.5 m < h <= 300 m; this function evaluates it for any h >= 1.5 m (the paper's use).
    Shape: broadcast of the inputs.
    """
    d = np.asarray(d2d_m, dtype=np.float64)
    lh = np.log10(_h(h_m))
    d1 = np.maximum(294.05 * lh - 432.94, 18.0)
    p1 = 233.98 * lh - 0.95
    ds = np.maximum(d, 1e-9)
    p = d1 / ds + np.exp(-ds / p1) * (1.0 - d1 / ds)
    return np.asarray(np.where(d <= d1, 1.0, p), dtype=np.float64)


def los_probability_umi_street_canyon(d2d_m: ArrayLike) -> FloatArray:
    """TR 38.901 Table 7.4.2-1 UMi-Street Canyon (outdoor) LOS probability.

    ``P = 1`` for ``d2D <= 18 m``, else ``18/d2D + exp(-d2D/36) (1 - 18/d2D)`` (0.18 at 120 m).
    """
    d = np.asarray(d2d_m, dtype=np.float64)
    ds = np.maximum(d, 1e-9)
    p = 18.0 / ds + np.exp(-ds / 36.0) * (1.0 - 18.0 / ds)
    return np.asarray(np.where(d <= 18.0, 1.0, p), dtype=np.float64)


def _check_low(low_altitude_los: LowAltitudeLos) -> None:
    if low_altitude_los not in LOW_ALTITUDE_LOS_MODELS:
        raise ConfigError(
            "low_altitude_los must be one of "
            f"{', '.join(LOW_ALTITUDE_LOS_MODELS)}, got {low_altitude_los!r}"
        )


def uses_aerial_model(h_m: ArrayLike, low_altitude_los: LowAltitudeLos = "umi-street-canyon") -> BoolArray:
    """Return True where the UMi-AV (aerial) formulas apply: h > 22.5 m, or always for ``"aerial"``."""
    _check_low(low_altitude_los)
    h = np.asarray(h_m, dtype=np.float64)
    if low_altitude_los == "aerial":
        return np.ones(h.shape, dtype=bool)
    return np.asarray(h > AERIAL_MIN_HEIGHT_M, dtype=bool)


def los_model_name(h_m: float, low_altitude_los: LowAltitudeLos = "umi-street-canyon") -> str:
    """Name of the LOS-probability model applied at UAV height ``h_m`` (for logs and summaries)."""
    if bool(uses_aerial_model(h_m, low_altitude_los)):
        return "tr36777-umi-av"
    return "tr38901-umi-street-canyon"


def los_probability(
    d2d_m: ArrayLike, h_m: ArrayLike, *, low_altitude_los: LowAltitudeLos = "umi-street-canyon"
) -> FloatArray:
    """Return the LOS probability with the altitude selector (module docstring).

    UMi-AV above 22.5 m, below it TR 38.901 UMi-Street Canyon (``"umi-street-canyon"``) or UMi-AV (``"aerial"``).
    """
    aerial = uses_aerial_model(h_m, low_altitude_los)
    p_av = los_probability_umi_av(d2d_m, h_m)
    p_sc = los_probability_umi_street_canyon(d2d_m)
    return np.asarray(np.where(aerial, p_av, p_sc), dtype=np.float64)


def free_space_path_loss_1m_db(fc_hz: float) -> float:
    """``20 log10(4 pi fc / c)``: free-space loss at 1 m (43.3 dB at 3.5 GHz)."""
    if not fc_hz > 0:
        raise ConfigError(f"carrier frequency must be > 0 Hz, got {fc_hz}")
    return float(20.0 * np.log10(4.0 * np.pi * fc_hz / C_MPS))


def path_loss_exponent_paper(h_m: ArrayLike, p_los: ArrayLike) -> FloatArray:
    """Return the paper's average path-loss exponent (Eq. 3).

    From TR 36.777's UMi-AV slopes / 10::

    eta = (4.32 - 0.76 log10 h)(1 - P_LOS) + (2.225 - 0.05 log10 h) P_LOS
    """
    lh = np.log10(_h(h_m))
    p = np.asarray(p_los, dtype=np.float64)
    return np.asarray((4.32 - 0.76 * lh) * (1.0 - p) + (2.225 - 0.05 * lh) * p, dtype=np.float64)


def path_loss_paper_db(
    d3d_m: ArrayLike, h_m: ArrayLike, p_los: ArrayLike, *, fc_hz: float
) -> FloatArray:
    """Path loss of the paper's reading (``docs/background.md`` §A2G channel): ``PL(1 m) + 10 eta log10 d3D``.

    ``PL(1 m) = 20 log10(4 pi fc / c)``; ``eta`` from :func:`path_loss_exponent_paper` mixes the
    LOS and NLOS slopes by the LOS *probability* (no intercepts, no free-space floor, no shadow
    fading). ``d3D`` is clamped to >= 1 m.
    """
    d = np.maximum(np.asarray(d3d_m, dtype=np.float64), 1.0)
    eta = path_loss_exponent_paper(h_m, p_los)
    return np.asarray(free_space_path_loss_1m_db(fc_hz) + 10.0 * eta * np.log10(d))


def path_loss_umi_av_db(
    d3d_m: ArrayLike, h_m: ArrayLike, los: ArrayLike, *, fc_hz: float
) -> FloatArray:
    """Return the TR 36.777 Table B-2 UMi-AV path loss in dB.

    fc in GHz inside the formulas, distances in m::

    PL_FS   = 32.44 + 20 log10 d3D + 20 log10 fc
    PL_LOS  = max(PL_FS, 30.9 + (22.25 - 0.5 log10 h) log10 d3D + 20 log10 fc)
    PL_NLOS = max(PL_LOS, 32.4 + (43.2 - 7.6 log10 h) log10 d3D + 20 log10 fc)

    ``los`` (bool) selects per link. ``d3D`` is clamped to >= 1 m. Shadow fading not included.
    """
    d = np.maximum(np.asarray(d3d_m, dtype=np.float64), 1.0)
    lh = np.log10(_h(h_m))
    lf = 20.0 * np.log10(fc_hz / 1e9)
    ld = np.log10(d)
    fs = 32.44 + 20.0 * ld + lf
    pl_los = np.maximum(fs, 30.9 + (22.25 - 0.5 * lh) * ld + lf)
    pl_nlos = np.maximum(pl_los, 32.4 + (43.2 - 7.6 * lh) * ld + lf)
    return np.asarray(np.where(np.asarray(los, dtype=bool), pl_los, pl_nlos), dtype=np.float64)


def breakpoint_distance_umi_m(h_bs_m: ArrayLike, h_ut_m: ArrayLike, *, fc_hz: float) -> FloatArray:
    """TR 38.901 Table 7.4.1-1 note 1: ``d'_BP = 4 h'_BS h'_UT fc / c``, ``h' = h - 1 m``.

    Guard (``docs/background.md`` §A2G channel): h' is clamped to >= :data:`MIN_EFFECTIVE_HEIGHT_M` (1 m), so a gNB
    at 0-2 m (the paper's heights) never makes the breakpoint vanish or go negative.
    """
    hb = np.maximum(np.asarray(h_bs_m, dtype=np.float64) - UMI_ENV_HEIGHT_M, MIN_EFFECTIVE_HEIGHT_M)
    hu = np.maximum(np.asarray(h_ut_m, dtype=np.float64) - UMI_ENV_HEIGHT_M, MIN_EFFECTIVE_HEIGHT_M)
    return np.asarray(4.0 * hb * hu * fc_hz / C_MPS, dtype=np.float64)


def path_loss_umi_street_canyon_db(
    d2d_m: ArrayLike,
    d3d_m: ArrayLike,
    h_bs_m: ArrayLike,
    h_ut_m: ArrayLike,
    los: ArrayLike,
    *,
    fc_hz: float,
) -> FloatArray:
    """Return the TR 38.901 Table 7.4.1-1 UMi-Street Canyon path loss in dB.

    fc in GHz in the formulas::

    PL1 = 32.4 + 21 log10 d3D + 20 log10 fc                              (d2D <= d'_BP)
    PL2 = 32.4 + 40 log10 d3D + 20 log10 fc - 9.5 log10(d'_BP^2 + (h_BS - h_UT)^2)
    PL'_NLOS = 35.3 log10 d3D + 22.4 + 21.3 log10 fc - 0.3 (h_UT - 1.5)
    PL_NLOS = max(PL_LOS, PL'_NLOS)

    with the guarded breakpoint of :func:`breakpoint_distance_umi_m`. The TR's validity starts at
    d2D = 10 m; closer links use the same formulas (``d3D`` clamped to >= 1 m).
    """
    d2 = np.asarray(d2d_m, dtype=np.float64)
    d3 = np.maximum(np.asarray(d3d_m, dtype=np.float64), 1.0)
    hb = np.asarray(h_bs_m, dtype=np.float64)
    hu = np.asarray(h_ut_m, dtype=np.float64)
    dbp = breakpoint_distance_umi_m(hb, hu, fc_hz=fc_hz)
    lf = 20.0 * np.log10(fc_hz / 1e9)
    ld = np.log10(d3)
    pl1 = 32.4 + 21.0 * ld + lf
    pl2 = 32.4 + 40.0 * ld + lf - 9.5 * np.log10(dbp**2 + (hb - hu) ** 2)
    pl_los = np.where(d2 <= dbp, pl1, pl2)
    pl_nlos_p = 35.3 * ld + 22.4 + 21.3 * np.log10(fc_hz / 1e9) - 0.3 * (hu - 1.5)
    pl_nlos = np.maximum(pl_los, pl_nlos_p)
    return np.asarray(np.where(np.asarray(los, dtype=bool), pl_los, pl_nlos), dtype=np.float64)


def path_loss_tr36777_db(
    d2d_m: ArrayLike,
    d3d_m: ArrayLike,
    h_bs_m: ArrayLike,
    h_ut_m: ArrayLike,
    los: ArrayLike,
    *,
    fc_hz: float,
    low_altitude_los: LowAltitudeLos = "umi-street-canyon",
) -> FloatArray:
    """Return the TR 36.777 UMi-AV path loss (dB) with the altitude selector.

    It is :func:`path_loss_umi_av_db` where the aerial model applies (:func:`uses_aerial_model`), else
    :func:`path_loss_umi_street_canyon_db`. Shadow fading not included.
    """
    hu = _h(h_ut_m)
    aerial = uses_aerial_model(hu, low_altitude_los)
    av = path_loss_umi_av_db(d3d_m, hu, los, fc_hz=fc_hz)
    if np.all(aerial):
        return av
    sc = path_loss_umi_street_canyon_db(d2d_m, d3d_m, h_bs_m, hu, los, fc_hz=fc_hz)
    return np.asarray(np.where(aerial, av, sc), dtype=np.float64)


def shadow_fading_sigma_db(
    h_m: ArrayLike, los: ArrayLike, *, low_altitude_los: LowAltitudeLos = "umi-street-canyon"
) -> FloatArray:
    """Shadow-fading standard deviation (dB).

    UMi-AV (TR 36.777 Table B-2): LOS ``max(5 exp(-0.01 h), 2)``, NLOS 8. UMi-Street Canyon
    (TR 38.901 Table 7.4.1-1, used for h <= 22.5 m unless ``"aerial"``): LOS 4, NLOS 7.82.
    """
    h = _h(h_m)
    lo = np.asarray(los, dtype=bool)
    av = np.where(lo, np.maximum(5.0 * np.exp(-0.01 * h), 2.0), 8.0)
    sc = np.where(lo, 4.0, 7.82)
    return np.asarray(np.where(uses_aerial_model(h, low_altitude_los), av, sc), dtype=np.float64)


def dirichlet_mean(delta_s: ArrayLike, *, num_subcarriers: int, spacing_hz: float) -> FloatArray:
    """Return the mean of ``exp(-j 2 pi f_m delta)`` over ``M`` subcarriers centred on the carrier.

    With ``f_m = (m - (M-1)/2) spacing`` it is the real Dirichlet kernel
    ``sin(pi M spacing delta) / (M sin(pi spacing delta))`` (1 at delta = 0).
    """
    x = np.pi * spacing_hz * np.asarray(delta_s, dtype=np.float64)
    s = np.sin(x)
    small = np.abs(s) < 1e-12
    out = np.sin(num_subcarriers * x) / (num_subcarriers * np.where(small, 1.0, s))
    return np.asarray(np.where(small, 1.0, out), dtype=np.float64)


def rician_wideband_gain(
    k_factor: ArrayLike,
    scatter: NDArray[np.complex128],
    delays_s: ArrayLike,
    *,
    num_subcarriers: int,
    spacing_hz: float,
) -> FloatArray:
    """Wideband power gain of a Rician tapped-delay channel, averaged over the PRS subcarriers.

    Channel (paper Table I: K in (0.1, 3), 4 multipath components within 200 ns)::

        H(f) = sqrt(K/(K+1)) + sqrt(1/(K+1)) sum_p a_p exp(-j 2 pi f tau_p)

    with the direct path at delay 0 and phase 0 (only relative phases matter), scattered
    amplitudes ``a_p ~ CN(0, 1/P)``. ``E|H(f)|^2 = 1`` at every f, so the gain
    ``G = mean_f |H(f)|^2`` has unit mean; it is computed in closed form as
    ``sum_{p,q} c_p c_q^* D(tau_p - tau_q)`` with :func:`dirichlet_mean`.

    Shapes: ``k_factor`` ``[...]``, ``scatter`` and ``delays_s`` ``[..., P]``; returns ``[...]``.
    """
    kf = np.asarray(k_factor, dtype=np.float64)
    a = np.asarray(scatter, dtype=np.complex128)
    tau = np.asarray(delays_s, dtype=np.float64)
    n_p = a.shape[-1]
    c0 = np.sqrt(kf / (kf + 1.0))
    cs = a * np.sqrt(1.0 / (kf + 1.0))[..., None]
    coeff = np.concatenate([c0[..., None].astype(np.complex128), cs], axis=-1)
    delays = np.concatenate([np.zeros((*tau.shape[:-1], 1)), tau], axis=-1)
    gain = np.sum(np.abs(coeff) ** 2, axis=-1)
    for p in range(n_p + 1):
        for q in range(p + 1, n_p + 1):
            d = dirichlet_mean(
                delays[..., p] - delays[..., q],
                num_subcarriers=num_subcarriers,
                spacing_hz=spacing_hz,
            )
            gain = gain + 2.0 * np.real(coeff[..., p] * np.conj(coeff[..., q])) * d
    return np.asarray(gain, dtype=np.float64)


def draw_rician_paths(
    rng: np.random.Generator,
    shape: tuple[int, ...],
    *,
    k_min: float = 0.1,
    k_max: float = 3.0,
    n_paths: int = 4,
    max_delay_s: float = 2e-7,
    uniforms: FloatArray | None = None,
) -> tuple[FloatArray, NDArray[np.complex128], FloatArray]:
    """Draw the parameters of independent Rician tapped-delay channels of ``shape``.

    K ~ U(k_min, k_max) (linear), ``n_paths`` scattered components with delays U(0, max_delay_s)
    and CN(0, 1/n_paths) amplitudes (paper Table I; see :func:`rician_wideband_gain`). Consumes
    ``prod(shape) * (1 + 3 n_paths)`` doubles from ``rng`` (one ``random`` block, one
    ``standard_normal`` block), also when ``n_paths == 0``.

    ``uniforms`` ``[*shape, 1 + n_paths]`` in [0, 1): the U(0, 1) variates of the K-factor and
    the delays, given instead of drawn (the large-scale parameters correlated along the flight:
    then only the ``standard_normal`` block is drawn); the amplitudes stay independent.

    Returns ``(k_factor [...], scatter [..., P] complex, delays_s [..., P])``.
    """
    u, g = _rician_variates(rng, shape, k_min, k_max, n_paths, uniforms)
    return _rician_paths(u, g, k_min, k_max, n_paths, max_delay_s)


def _rician_variates(
    rng: np.random.Generator,
    shape: tuple[int, ...],
    k_min: float,
    k_max: float,
    n_paths: int,
    uniforms: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """Check the options and draw the variates of :func:`draw_rician_paths`: ``(u, g)``."""
    if not 0 <= k_min <= k_max:
        raise ConfigError(f"Rician K range must satisfy 0 <= k_min <= k_max, got {k_min}, {k_max}")
    if n_paths < 0:
        raise ConfigError(f"n_paths must be >= 0, got {n_paths}")
    if uniforms is None:
        u = rng.random((*shape, 1 + n_paths))
    else:
        u = np.asarray(uniforms, dtype=np.float64)
        if u.shape != (*shape, 1 + n_paths):
            raise ConfigError(f"uniforms must have shape {(*shape, 1 + n_paths)}, got {u.shape}")
    g = rng.standard_normal((*shape, n_paths, 2))
    return u, g


def _rician_paths(
    u: FloatArray, g: FloatArray, k_min: float, k_max: float, n_paths: int, max_delay_s: float
) -> tuple[FloatArray, NDArray[np.complex128], FloatArray]:
    """Return the channels ``(k_factor, scatter, delays_s)`` of the variates ``u``, ``g``.

    Element by element, so the channels of a subset of the rows are those rows' channels.
    """
    kf = k_min + (k_max - k_min) * u[..., 0]
    tau = max_delay_s * u[..., 1:]
    a = (g[..., 0] + 1j * g[..., 1]) * np.sqrt(0.5 / max(n_paths, 1))
    return kf, np.asarray(a, dtype=np.complex128), np.asarray(tau, dtype=np.float64)


def rician_mean_excess_delay_s(
    k_factor: ArrayLike, scatter: NDArray[np.complex128], delays_s: ArrayLike
) -> FloatArray:
    """Return the power-weighted mean excess delay (energy centroid) in seconds.

    The channel is that of :func:`rician_wideband_gain`::

        tau_bar = sum_p |c_p|^2 tau_p / (|c_0|^2 + sum_p |c_p|^2),
        c_0 = sqrt(K/(K+1)),  c_p = sqrt(1/(K+1)) a_p,  direct path at delay 0.

    A band-limited first-path (correlation-peak) estimator is pulled towards this centroid when the
    paths are not resolved (``docs/background.md`` §Ranging accuracy, biases). Non-negative, at most
    ``max(tau_p)``; 0 without scattered paths. Shapes: ``k_factor`` ``[...]``, ``scatter`` and
    ``delays_s`` ``[..., P]``; returns ``[...]``.
    """
    kf = np.asarray(k_factor, dtype=np.float64)
    tau = np.asarray(delays_s, dtype=np.float64)
    ps = np.abs(np.asarray(scatter, dtype=np.complex128)) ** 2 / (kf + 1.0)[..., None]
    p0 = kf / (kf + 1.0)
    total = p0 + np.sum(ps, axis=-1)
    num = np.sum(ps * tau, axis=-1)
    return np.asarray(num / np.where(total > 0, total, 1.0), dtype=np.float64)


def draw_rician_gain(
    rng: np.random.Generator,
    shape: tuple[int, ...],
    *,
    k_min: float = 0.1,
    k_max: float = 3.0,
    n_paths: int = 4,
    max_delay_s: float = 2e-7,
    num_subcarriers: int = 624,
    spacing_hz: float = 15e3,
) -> FloatArray:
    """Draw independent wideband Rician gains of ``shape``.

    K ~ U(k_min, k_max) (linear), ``n_paths`` scattered components with delays U(0, max_delay_s) and CN(0, 1/n_paths) amplitudes
    (see :func:`rician_wideband_gain`). Consumes ``prod(shape) * (1 + 3 n_paths)`` doubles from
    ``rng`` (one ``random`` block, one ``standard_normal`` block).
    """
    return draw_rician_gain_and_delay(
        rng,
        shape,
        k_min=k_min,
        k_max=k_max,
        n_paths=n_paths,
        max_delay_s=max_delay_s,
        num_subcarriers=num_subcarriers,
        spacing_hz=spacing_hz,
        with_delay=False,
    )[0]


def draw_rician_gain_and_delay(
    rng: np.random.Generator,
    shape: tuple[int, ...],
    *,
    k_min: float = 0.1,
    k_max: float = 3.0,
    n_paths: int = 4,
    max_delay_s: float = 2e-7,
    num_subcarriers: int = 624,
    spacing_hz: float = 15e3,
    with_delay: bool = True,
    uniforms: FloatArray | None = None,
    rows: NDArray[np.bool_] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Draw as :func:`draw_rician_gain` plus the mean excess delay of the *same* channels.

    The delay is :func:`rician_mean_excess_delay_s`; the draws and gains are identical. With
    ``with_delay=False`` the delay is not computed and returned as zeros. ``uniforms``: see
    :func:`draw_rician_paths`. ``rows`` ``[shape[0]]``: compute gain and delay only for these
    rows (every channel is still drawn, so ``rng`` advances as without it and the rows' values
    are the same); the other rows get gain 1 and delay 0.

    Returns
    -------
    gain : FloatArray
        ``[...]`` wideband gains.
    delay_s : FloatArray
        ``[...]`` mean excess delays (s).
    """
    if rows is None:
        kf, a, tau = draw_rician_paths(
            rng,
            shape,
            k_min=k_min,
            k_max=k_max,
            n_paths=n_paths,
            max_delay_s=max_delay_s,
            uniforms=uniforms,
        )
        if n_paths == 0:
            return np.ones(shape), np.zeros(shape)
        return _rician_gain_and_delay(kf, a, tau, num_subcarriers, spacing_hz, with_delay)
    u, g = _rician_variates(rng, shape, k_min, k_max, n_paths, uniforms)
    if n_paths == 0:
        return np.ones(shape), np.zeros(shape)
    sel = np.asarray(rows, dtype=bool)
    if sel.shape != shape[:1]:
        raise ConfigError(f"rows must have shape {shape[:1]}, got {sel.shape}")
    gain, delay = np.ones(shape), np.zeros(shape)
    # the channels of the selected rows only (the others' variates are drawn, never used)
    kf, a, tau = _rician_paths(u[sel], g[sel], k_min, k_max, n_paths, max_delay_s)
    gain[sel], delay[sel] = _rician_gain_and_delay(
        kf, a, tau, num_subcarriers, spacing_hz, with_delay
    )
    return gain, delay


def _rician_gain_and_delay(
    kf: FloatArray,
    a: NDArray[np.complex128],
    tau: FloatArray,
    num_subcarriers: int,
    spacing_hz: float,
    with_delay: bool,
) -> tuple[FloatArray, FloatArray]:
    """Return the gain and (``with_delay``, else zeros) the mean excess delay of drawn channels.

    The channels are ``(k_factor, scatter, delays_s)`` of :func:`draw_rician_paths`.
    """
    gain = rician_wideband_gain(kf, a, tau, num_subcarriers=num_subcarriers, spacing_hz=spacing_hz)
    delay = rician_mean_excess_delay_s(kf, a, tau) if with_delay else np.zeros(kf.shape)
    return gain, delay
