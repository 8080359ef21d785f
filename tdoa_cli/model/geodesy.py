"""WGS-84 geodetic coordinates and the local ENU frame of a deployment.

The ENU frame of ``tdoa`` (:class:`tdoa_cli.model.batch.Origin`) is the East-North-Up tangent frame at a
WGS-84 origin: x east, y north, z along the ellipsoid normal, metres. Conversions go through
Earth-centred Earth-fixed (ECEF) coordinates (EPSG Guidance Note 7-2, methods 9602
"Geographic/geocentric conversions" and 9836 "Geocentric/topocentric conversions"), computed by
``pymap3d``, imported at the first conversion (most runs never convert: a log without a WGS-84
origin writes no geodetic output, and every ``tdoa`` process would otherwise pay the ~25 ms import of
pymap3d and the date parser it loads). Heights are ellipsoidal (above the WGS-84 ellipsoid), not
above mean sea level.

All functions are vectorised: inputs broadcast against each other (any shape), outputs are float64
arrays of the broadcast shape.
"""

from __future__ import annotations

import functools
import math
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tdoa_cli.errors import ConfigError
from tdoa_cli.model.batch import Origin

FloatArray = NDArray[np.float64]


@functools.cache
def _pymap3d() -> tuple[ModuleType, Any]:
    """Return ``pymap3d`` and its WGS-84 ellipsoid, importing it on the first call.

    The ellipsoid (a = 6378137 m, 1/f = 298.257223563) is passed explicitly to every conversion.
    """
    import pymap3d

    return pymap3d, pymap3d.Ellipsoid.from_name("wgs84")

__all__ = [
    "check_origin",
    "enu_cov_to_locationfix",
    "enu_rotation",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "rotate_enu_covariance",
]


def check_origin(origin: Origin | None) -> Origin:
    """Return ``origin`` if it is a usable WGS-84 origin, else raise :class:`ConfigError`.

    Latitude must be in [-90, 90] degrees, longitude in [-180, 180] degrees, height finite (m).
    """
    if origin is None:
        raise ConfigError(
            "origin is required (WGS-84 latitude_deg, longitude_deg, height_m of the ENU frame), "
            "got None"
        )
    lat, lon, h = origin.latitude_deg, origin.longitude_deg, origin.height_m
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ConfigError(f"origin.latitude_deg must be in [-90, 90], got {lat}")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise ConfigError(f"origin.longitude_deg must be in [-180, 180], got {lon}")
    if not math.isfinite(h):
        raise ConfigError(f"origin.height_m must be finite, got {h}")
    return origin


def geodetic_to_enu(
    lat_deg: ArrayLike, lon_deg: ArrayLike, h_m: ArrayLike, origin: Origin
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """WGS-84 latitude/longitude (degrees) and ellipsoidal height (m) to ENU metres about ``origin``.

    Geodetic -> ECEF (EPSG 9602), then the rotation of ECEF offsets into the origin's tangent frame
    (EPSG 9836). Inputs broadcast; returns ``(e_m, n_m, u_m)``, float64 arrays.
    """
    o = check_origin(origin)
    lat = np.asarray(lat_deg, dtype=np.float64)
    if np.any(np.abs(lat) > 90.0):
        raise ConfigError("lat_deg must be in [-90, 90]")
    pm, wgs84 = _pymap3d()
    e, n, u = pm.geodetic2enu(
        lat,
        np.asarray(lon_deg, dtype=np.float64),
        np.asarray(h_m, dtype=np.float64),
        o.latitude_deg,
        o.longitude_deg,
        o.height_m,
        ell=wgs84,
    )
    return _f64(e), _f64(n), _f64(u)


def enu_to_geodetic(
    e_m: ArrayLike, n_m: ArrayLike, u_m: ArrayLike, origin: Origin
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ENU metres about ``origin`` to WGS-84 latitude, longitude (degrees) and ellipsoidal height (m).

    The inverse of :func:`geodetic_to_enu` (EPSG 9836 inverse, then ECEF -> geodetic). Inputs
    broadcast; returns ``(lat_deg, lon_deg, h_m)``, float64 arrays, longitude in (-180, 180].
    """
    o = check_origin(origin)
    pm, wgs84 = _pymap3d()
    lat, lon, h = pm.enu2geodetic(
        np.asarray(e_m, dtype=np.float64),
        np.asarray(n_m, dtype=np.float64),
        np.asarray(u_m, dtype=np.float64),
        o.latitude_deg,
        o.longitude_deg,
        o.height_m,
        ell=wgs84,
    )
    return _f64(lat), _f64(lon), _f64(h)


def enu_rotation(lat_deg: ArrayLike, lon_deg: ArrayLike) -> FloatArray:
    """Rotation from ECEF axes to the ENU axes at geodetic ``(lat, lon)``, shape ``[..., 3, 3]``.

    Rows are the east, north and up unit vectors in ECEF (EPSG 9836):
    ``e = (-sin lon, cos lon, 0)``, ``n = (-sin lat cos lon, -sin lat sin lon, cos lat)``,
    ``u = (cos lat cos lon, cos lat sin lon, sin lat)``.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    lat, lon = np.broadcast_arrays(lat, lon)
    sp, cp, sl, cl = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    rows = [
        np.stack([-sl, cl, zero], axis=-1),
        np.stack([-sp * cl, -sp * sl, cp], axis=-1),
        np.stack([cp * cl, cp * sl, sp], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def rotate_enu_covariance(
    cov_m2: ArrayLike, lat_deg: ArrayLike, lon_deg: ArrayLike, origin: Origin
) -> FloatArray:
    """Re-express ENU covariances about ``origin`` in the ENU tangent frame at ``(lat, lon)``.

    ``cov_m2`` ``[..., 3, 3]`` (m^2, the origin's ENU axes) -> ``M C M^T`` with
    ``M = R(lat, lon) R(origin)^T`` (:func:`enu_rotation`), shape ``[..., 3, 3]``. This is what
    ``foxglove.LocationFix`` asks for (the tangent plane through the reported position); the
    rotation angle is about distance / Earth radius, 1.6e-4 rad at 1 km.
    """
    o = check_origin(origin)
    c = np.asarray(cov_m2, dtype=np.float64)
    if c.shape[-2:] != (3, 3):
        raise ConfigError(f"cov_m2 must have shape [..., 3, 3], got {c.shape}")
    r0 = enu_rotation(o.latitude_deg, o.longitude_deg)
    m = enu_rotation(lat_deg, lon_deg) @ r0.T
    return np.asarray(m @ c @ np.swapaxes(m, -1, -2), dtype=np.float64)


def enu_cov_to_locationfix(cov_m2: ArrayLike) -> FloatArray:
    """ENU covariance ``[..., 3, 3]`` (m^2) -> ``foxglove.LocationFix.position_covariance`` ``[..., 9]``.

    Row-major flattening (E, N, U order as the schema defines it); the matrix is symmetrised,
    ``(C + C^T) / 2``, so round-off asymmetry does not reach the file. Rotate first with
    :func:`rotate_enu_covariance` when the fix is far from the origin.
    """
    c = np.asarray(cov_m2, dtype=np.float64)
    if c.shape[-2:] != (3, 3):
        raise ConfigError(f"cov_m2 must have shape [..., 3, 3], got {c.shape}")
    sym = 0.5 * (c + np.swapaxes(c, -1, -2))
    return sym.reshape(*c.shape[:-2], 9)


def _f64(x: object) -> FloatArray:
    return np.asarray(x, dtype=np.float64)
