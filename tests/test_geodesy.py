"""Tests of tdoa_cli.model.geodesy against published reference values and an independent oracle.

Published reference values: IOGP/EPSG Guidance Note 7-2 (Coordinate Conversions and
Transformations), worked examples, as also transcribed at https://epsg.io/9602-method and in
PROJ's ``topocentric`` documentation:

* method 9602 (geographic/geocentric), WGS 84: 53°48'33.820"N, 2°07'46.380"E, h = 73.000 m
  -> X = 3771793.968 m, Y = 140253.342 m, Z = 5124304.349 m;
* method 9836 (geocentric/topocentric), WGS 84, topocentric origin 55°N, 5°E, h = 200 m
  (X0 = 3652755.3058, Y0 = 319574.6799, Z0 = 5201547.3536): the point X, Y, Z above has
  E = -189013.869 m, N = -128642.040 m, U = -4220.171 m.

The oracle below is written from the closed-form ECEF formulas of that note, independently of
pymap3d (which the module uses).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tdoa_cli.errors import ConfigError
from tdoa_cli.model.batch import Origin
from tdoa_cli.model.geodesy import (
    enu_cov_to_locationfix,
    enu_rotation,
    enu_to_geodetic,
    geodetic_to_enu,
    rotate_enu_covariance,
)

A_M = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)

MM = 1e-3

# EPSG GN 7-2 examples (see module docstring).
NORTH_SEA_LAT = 53.0 + 48.0 / 60.0 + 33.820 / 3600.0
NORTH_SEA_LON = 2.0 + 7.0 / 60.0 + 46.380 / 3600.0
NORTH_SEA_H = 73.0
NORTH_SEA_ECEF = (3771793.968, 140253.342, 5124304.349)
TOPO_ORIGIN = Origin(latitude_deg=55.0, longitude_deg=5.0, height_m=200.0)
TOPO_ORIGIN_ECEF = (3652755.3058, 319574.6799, 5201547.3536)
TOPO_ENU = (-189013.869, -128642.040, -4220.171)


def oracle_geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> np.ndarray:
    """EPSG 9602 forward: X = (nu + h) cos P cos L, Y = (nu + h) cos P sin L, Z = ((1-e²) nu + h) sin P."""
    p, lam = math.radians(lat_deg), math.radians(lon_deg)
    nu = A_M / math.sqrt(1.0 - E2 * math.sin(p) ** 2)
    return np.array(
        [
            (nu + h_m) * math.cos(p) * math.cos(lam),
            (nu + h_m) * math.cos(p) * math.sin(lam),
            ((1.0 - E2) * nu + h_m) * math.sin(p),
        ]
    )


def oracle_ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """EPSG 9602 reverse by fixed-point iteration: P = atan((Z + e² nu sin P) / sqrt(X² + Y²))."""
    r = math.hypot(x, y)
    lam = math.atan2(y, x)
    p = math.atan2(z, r * (1.0 - E2))
    for _ in range(50):
        nu = A_M / math.sqrt(1.0 - E2 * math.sin(p) ** 2)
        p = math.atan2(z + E2 * nu * math.sin(p), r)
    nu = A_M / math.sqrt(1.0 - E2 * math.sin(p) ** 2)
    h = r / math.cos(p) - nu
    return math.degrees(p), math.degrees(lam), h


def oracle_enu(lat: float, lon: float, h: float, origin: Origin) -> np.ndarray:
    """ENU of a geodetic point: rows east/north/up of the origin applied to the ECEF offset."""
    d = oracle_geodetic_to_ecef(lat, lon, h) - oracle_geodetic_to_ecef(
        origin.latitude_deg, origin.longitude_deg, origin.height_m
    )
    p, lam = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    r = np.array(
        [
            [-math.sin(lam), math.cos(lam), 0.0],
            [-math.sin(p) * math.cos(lam), -math.sin(p) * math.sin(lam), math.cos(p)],
            [math.cos(p) * math.cos(lam), math.cos(p) * math.sin(lam), math.sin(p)],
        ]
    )
    return r @ d


# --- the oracle itself against the published values -------------------------------------------


def test_oracle_reproduces_epsg_9602_example() -> None:
    xyz = oracle_geodetic_to_ecef(NORTH_SEA_LAT, NORTH_SEA_LON, NORTH_SEA_H)
    np.testing.assert_allclose(xyz, NORTH_SEA_ECEF, atol=MM)
    np.testing.assert_allclose(
        oracle_geodetic_to_ecef(TOPO_ORIGIN.latitude_deg, TOPO_ORIGIN.longitude_deg, 200.0),
        TOPO_ORIGIN_ECEF,
        atol=MM,
    )


# --- the module against the published values --------------------------------------------------


def test_geodetic_to_enu_matches_epsg_9836_example() -> None:
    # Published geocentric point -> geodetic with the independent oracle, then the module.
    lat, lon, h = oracle_ecef_to_geodetic(*NORTH_SEA_ECEF)
    e, n, u = geodetic_to_enu(lat, lon, h, TOPO_ORIGIN)
    np.testing.assert_allclose([float(e), float(n), float(u)], TOPO_ENU, atol=MM)


def test_enu_to_geodetic_matches_epsg_9836_example() -> None:
    lat, lon, h = enu_to_geodetic(*TOPO_ENU, TOPO_ORIGIN)
    xyz = oracle_geodetic_to_ecef(float(lat), float(lon), float(h))
    np.testing.assert_allclose(xyz, NORTH_SEA_ECEF, atol=MM)


def test_enu_to_geodetic_matches_epsg_9602_geodetic_values() -> None:
    # The published ENU was computed from the published ECEF, whose geodetic form is the
    # published DMS point to the rounding of 0.001" (3 cm) and of the 1 mm XYZ.
    lat, lon, h = enu_to_geodetic(*TOPO_ENU, TOPO_ORIGIN)
    assert float(lat) == pytest.approx(NORTH_SEA_LAT, abs=0.001 / 3600.0)
    assert float(lon) == pytest.approx(NORTH_SEA_LON, abs=0.001 / 3600.0)
    assert float(h) == pytest.approx(NORTH_SEA_H, abs=0.002)


# --- the module against the oracle on a deployment-sized neighbourhood -----------------------


@pytest.mark.parametrize(
    "origin",
    [
        Origin(49.4447, 7.7690, 250.0),  # Kaiserslautern
        Origin(-33.8688, 151.2093, 40.0),
        Origin(0.0, -179.9, 0.0),  # across the antimeridian
        Origin(78.2232, 15.6267, 10.0),
    ],
)
def test_geodetic_to_enu_matches_oracle(origin: Origin) -> None:
    rng = np.random.default_rng(20240607)
    lat = origin.latitude_deg + rng.uniform(-0.05, 0.05, 40)
    lon = origin.longitude_deg + rng.uniform(-0.05, 0.05, 40)
    lon = (lon + 180.0) % 360.0 - 180.0
    h = origin.height_m + rng.uniform(-50.0, 500.0, 40)
    e, n, u = geodetic_to_enu(lat, lon, h, origin)
    got = np.stack([e, n, u], axis=-1)
    want = np.array([oracle_enu(a, b, c, origin) for a, b, c in zip(lat, lon, h, strict=True)])
    np.testing.assert_allclose(got, want, atol=MM)


def test_origin_maps_to_zero_and_vertical_to_up() -> None:
    o = Origin(49.4447, 7.7690, 250.0)
    e, n, u = geodetic_to_enu(o.latitude_deg, o.longitude_deg, [250.0, 280.0], o)
    np.testing.assert_allclose(e, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(n, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(u, [0.0, 30.0], atol=1e-6)


def test_round_trip_enu_geodetic_enu() -> None:
    rng = np.random.default_rng(7)
    o = Origin(49.4447, 7.7690, 250.0)
    enu = rng.uniform([-5000, -5000, -100], [5000, 5000, 500], size=(1000, 3))
    lat, lon, h = enu_to_geodetic(enu[:, 0], enu[:, 1], enu[:, 2], o)
    e, n, u = geodetic_to_enu(lat, lon, h, o)
    np.testing.assert_allclose(np.stack([e, n, u], axis=-1), enu, atol=1e-6)


def test_round_trip_geodetic_enu_geodetic() -> None:
    rng = np.random.default_rng(8)
    o = Origin(-33.8688, 151.2093, 40.0)
    lat = o.latitude_deg + rng.uniform(-0.03, 0.03, 500)
    lon = o.longitude_deg + rng.uniform(-0.03, 0.03, 500)
    h = rng.uniform(0.0, 300.0, 500)
    lat2, lon2, h2 = enu_to_geodetic(*geodetic_to_enu(lat, lon, h, o), o)
    np.testing.assert_allclose(lat2, lat, atol=1e-10)  # 1e-10 deg ~ 11 um
    np.testing.assert_allclose(lon2, lon, atol=1e-10)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def test_shapes_broadcast_and_dtype() -> None:
    o = Origin(49.0, 8.0, 100.0)
    e = np.zeros((4, 5))
    lat, lon, h = enu_to_geodetic(e, e, 10.0, o)
    assert lat.shape == lon.shape == h.shape == (4, 5)
    assert lat.dtype == np.float64
    e2, _, _ = geodetic_to_enu(lat, lon, h, o)
    assert e2.shape == (4, 5)


@pytest.mark.parametrize(
    ("origin", "word"),
    [
        (None, "origin is required"),
        (Origin(91.0, 0.0, 0.0), "latitude_deg must be in [-90, 90]"),
        (Origin(0.0, 181.0, 0.0), "longitude_deg must be in [-180, 180]"),
        (Origin(0.0, 0.0, math.nan), "height_m must be finite"),
    ],
)
def test_invalid_origin_raises(origin: Origin | None, word: str) -> None:
    with pytest.raises(ConfigError, match=word.replace("[", r"\[").replace("]", r"\]")):
        enu_to_geodetic(0.0, 0.0, 0.0, origin)  # type: ignore[arg-type]


def test_invalid_latitude_raises() -> None:
    with pytest.raises(ConfigError, match="lat_deg"):
        geodetic_to_enu([0.0, 95.0], 0.0, 0.0, Origin(0.0, 0.0, 0.0))


# --- covariance ---------------------------------------------------------------------------------


def test_enu_rotation_is_orthonormal_and_up_is_normal() -> None:
    rng = np.random.default_rng(3)
    lat, lon = rng.uniform(-89, 89, 20), rng.uniform(-180, 180, 20)
    r = enu_rotation(lat, lon)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # Up is the ellipsoid normal: the direction of d(ECEF)/dh from the oracle.
    for k in range(3):
        normal = oracle_geodetic_to_ecef(lat[k], lon[k], 1.0) - oracle_geodetic_to_ecef(
            lat[k], lon[k], 0.0
        )
        np.testing.assert_allclose(r[k, 2], normal, atol=1e-9)


def test_rotate_covariance_identity_at_origin() -> None:
    o = Origin(49.0, 8.0, 100.0)
    c = np.array([[4.0, 1.0, 0.5], [1.0, 9.0, -0.3], [0.5, -0.3, 16.0]])
    np.testing.assert_allclose(rotate_enu_covariance(c, 49.0, 8.0, o), c, atol=1e-12)


def test_rotate_covariance_along_meridian_is_rotation_about_east() -> None:
    # Moving north along the meridian by d_lat tilts up towards the old north:
    # v_n' = cos(d) v_n - sin(d) v_u,  v_u' = sin(d) v_n + cos(d) v_u,  v_e' = v_e.
    o = Origin(45.0, 10.0, 0.0)
    d = math.radians(0.5)
    m = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(d), -math.sin(d)], [0.0, math.sin(d), math.cos(d)]]
    )
    c = np.diag([1.0, 4.0, 25.0])
    got = rotate_enu_covariance(c[None], [45.5], [10.0], o)[0]
    np.testing.assert_allclose(got, m @ c @ m.T, atol=1e-12)
    assert np.trace(got) == pytest.approx(30.0)


def test_enu_cov_to_locationfix_row_major_and_symmetric() -> None:
    c = np.arange(9.0).reshape(3, 3)
    out = enu_cov_to_locationfix(np.stack([c, 2 * c]))
    assert out.shape == (2, 9)
    sym = 0.5 * (c + c.T)
    np.testing.assert_array_equal(out[0], sym.ravel())
    np.testing.assert_array_equal(out[1], 2 * sym.ravel())
    assert out[0, 1] == out[0, 3] == 2.0  # (0,1) and (1,0) both (1 + 3) / 2


def test_bad_covariance_shape_raises() -> None:
    with pytest.raises(ConfigError, match="cov_m2"):
        enu_cov_to_locationfix(np.zeros((3, 2)))


def test_pymap3d_is_imported_at_the_first_conversion_only() -> None:
    """The writers import geodesy; pymap3d (and its date parser) loads only when a log converts."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import tdoa_cli.io.foxglove, tdoa_cli.analysis.denoise, tdoa_cli.model.geodesy as g\n"
        "from tdoa_cli.model.batch import Origin\n"
        "before = 'pymap3d' in sys.modules\n"
        "e, n, u = g.geodetic_to_enu(55.001, 5.0, 200.0, Origin(55.0, 5.0, 200.0))\n"
        "print(before, 'pymap3d' in sys.modules, round(float(n), 1))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["False", "True", "111.3"]
