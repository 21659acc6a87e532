"""WGS-84 model against published values, and geodesy round trips."""

import math

import numpy as np
import pytest

from services.fusion import earth


def test_normal_gravity_published_values():
    # NIMA TR8350.2 table 3.4: equator and poles on the ellipsoid
    assert earth.gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert earth.gravity(math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    # free-air gradient about -3.086e-6 s^-2 near the surface
    grad = (earth.gravity(math.radians(45), 100.0) - earth.gravity(math.radians(45), 0.0)) / 100.0
    assert grad == pytest.approx(-3.086e-6, rel=0.01)


def test_radii_at_45_degrees():
    r_n, r_e = earth.radii(math.radians(45.0))
    assert r_n == pytest.approx(6367381.816, abs=0.01)    # meridian
    assert r_e == pytest.approx(6388838.290, abs=0.01)    # prime vertical
    assert earth.radii(0.0) == pytest.approx((earth.A_M * (1 - earth.E2), earth.A_M))


def test_ecef_known_points():
    assert earth.lla_to_ecef(0.0, 0.0, 0.0) == pytest.approx([earth.A_M, 0.0, 0.0])
    assert earth.lla_to_ecef(math.pi / 2, 0.0, 0.0) == pytest.approx([0.0, 0.0, earth.B_M], abs=1e-6)


@pytest.mark.parametrize("lat_deg,lon_deg,h_m", [(52.3, 5.24, 48.0), (-33.9, 151.2, 1200.0), (0.0, -179.9, -50.0),
                                                  (89.5, 10.0, 30.0), (10.0, 100.0, 8000.0)])
def test_lla_ecef_round_trip(lat_deg, lon_deg, h_m):
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    back = earth.ecef_to_lla(earth.lla_to_ecef(lat, lon, h_m))
    assert back[0] == pytest.approx(lat, abs=1e-11)
    assert back[1] == pytest.approx(lon, abs=1e-11)
    assert back[2] == pytest.approx(h_m, abs=1e-5)


def test_ned_round_trip_and_small_area_offsets():
    lat0, lon0, h0 = math.radians(52.3), math.radians(5.24), 48.0
    ned = np.array([120.0, -340.0, 2.5])
    lat, lon, h = earth.ned_to_lla(ned, lat0, lon0, h0)
    assert earth.lla_to_ned(lat, lon, h, lat0, lon0, h0) == pytest.approx(ned, abs=1e-6)
    north, east = earth.local_ne_m(math.degrees(lat), math.degrees(lon), 52.3, 5.24)
    assert float(north) == pytest.approx(ned[0], abs=0.05)
    assert float(east) == pytest.approx(ned[1], abs=0.05)


def test_rates():
    w = earth.omega_ie_n(math.radians(52.0))
    assert np.linalg.norm(w) == pytest.approx(earth.OMEGA_IE_RADPS)
    assert w[2] < 0 and w[1] == 0.0
    # transport rate of an eastward walker: omega_en_n[0] = v_E / (R_E + h)
    _, r_e = earth.radii(0.5)
    assert earth.omega_en_n(0.5, 0.0, np.array([0.0, 2.0, 0.0]))[0] == pytest.approx(2.0 / r_e)
