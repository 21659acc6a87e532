"""The WGS-84 model against published values and against pymap3d, an independent implementation.

pymap3d (its own WGS-84 ellipsoid, its own geodetic <-> ECEF <-> ENU/NED code) is
the reference for the conversions; the radii of curvature are checked against
its ``rcurve``; constants and normal gravity against NIMA TR8350.2; the rates
against the frame rotations they stand for.
"""

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import geodesy
from geodesy import ops

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")

lat_deg = st.floats(-90.0, 90.0)
lon_deg = st.floats(-180.0, 180.0)
h_m = st.floats(-1.0e4, 1.0e5)
# points within 50 km of a reference, the region the product works in (and far beyond a building)
offset_m = st.floats(-5.0e4, 5.0e4)
ref_lat_deg = st.floats(-85.0, 85.0)


# ------------------------------------------------------------------ constants, radii, gravity
def test_constants_against_tr8350_2():
    # NIMA TR8350.2 (2000) tables 3.1 and 3.3
    assert geodesy.A_M == 6378137.0
    assert 1.0 / geodesy.F == 298.257223563
    assert geodesy.B_M == pytest.approx(6356752.3142, abs=1e-4)
    assert geodesy.E2 == pytest.approx(6.69437999014e-3, abs=1e-14)
    # k from the 10-digit gamma_e and gamma_p of table 3.4: equal to the table's k to their rounding
    assert geodesy.K_SOMIGLIANA == pytest.approx(0.00193185265241, abs=1e-11)
    assert geodesy.M_RATIO == pytest.approx(0.00344978650684, abs=1e-14)
    assert geodesy.B_M == pytest.approx(WGS84.semiminor_axis, abs=1e-8)


def test_normal_gravity_published_values():
    # NIMA TR8350.2 table 3.4: equator and poles on the ellipsoid
    assert geodesy.gravity_mps2(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert geodesy.gravity_mps2(math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    # free-air gradient: -2 gamma / a (1 + f + m - 2 f sin^2 lat), about -3.086e-6 s^-2 at 45 deg
    grad = (geodesy.gravity_mps2(math.radians(45), 100.0) - geodesy.gravity_mps2(math.radians(45), 0.0)) / 100.0
    assert grad == pytest.approx(-3.086e-6, rel=0.01)
    assert geodesy.gravity_n_mps2(0.3, 5.0) == pytest.approx([0.0, 0.0, geodesy.gravity_mps2(0.3, 5.0)])


def test_radii_at_45_degrees():
    r_n, r_e = geodesy.radii_m(math.radians(45.0))
    assert r_n == pytest.approx(6367381.816, abs=0.01)    # meridian
    assert r_e == pytest.approx(6388838.290, abs=0.01)    # prime vertical
    assert geodesy.radii_m(0.0) == pytest.approx((geodesy.A_M * (1 - geodesy.E2), geodesy.A_M))


@given(lat_deg)
def test_radii_against_pymap3d(lat):
    r_n, r_e = geodesy.radii_m(math.radians(lat))
    assert r_n == pytest.approx(pymap3d.rcurve.meridian(lat, WGS84), rel=1e-14)
    assert r_e == pytest.approx(pymap3d.rcurve.transverse(lat, WGS84), rel=1e-14)


# ------------------------------------------------------------------ geodetic <-> ECEF
def test_ecef_known_points():
    assert geodesy.lla_to_ecef_m(0.0, 0.0, 0.0) == pytest.approx([geodesy.A_M, 0.0, 0.0])
    assert geodesy.lla_to_ecef_m(math.pi / 2, 0.0, 0.0) == pytest.approx([0.0, 0.0, geodesy.B_M], abs=1e-6)


@given(lat_deg, lon_deg, h_m)
def test_geodetic_to_ecef_against_pymap3d(lat, lon, h):
    ours = geodesy.lla_to_ecef_m(math.radians(lat), math.radians(lon), h)
    assert ours == pytest.approx(pymap3d.geodetic2ecef(lat, lon, h, WGS84), abs=1e-6)


@given(lat_deg, lon_deg, h_m)
def test_ecef_to_geodetic_against_pymap3d(lat, lon, h):
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h, WGS84)
    ref = pymap3d.ecef2geodetic(x, y, z, WGS84, deg=False)
    ours = geodesy.ecef_to_lla(np.array([x, y, z]))
    assert ours[0] == pytest.approx(ref[0], abs=1e-12)      # 6 um on the ground
    assert math.cos(ref[0]) * abs(math.remainder(ours[1] - ref[1], 2 * math.pi)) < 1e-12
    assert ours[2] == pytest.approx(ref[2], abs=1e-6)


@pytest.mark.parametrize("lat_deg,lon_deg,h_m", [(52.3, 5.24, 48.0), (-33.9, 151.2, 1200.0), (0.0, -179.9, -50.0),
                                                  (89.5, 10.0, 30.0), (90.0, 0.0, 10.0), (-90.0, 0.0, 0.0),
                                                  (10.0, 100.0, 8000.0)])
def test_lla_ecef_round_trip(lat_deg, lon_deg, h_m):
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    back = geodesy.ecef_to_lla(geodesy.lla_to_ecef_m(lat, lon, h_m))
    assert back[0] == pytest.approx(lat, abs=1e-11)
    if abs(lat_deg) < 90.0:
        assert back[1] == pytest.approx(lon, abs=1e-11)
    assert back[2] == pytest.approx(h_m, abs=1e-5)


# ------------------------------------------------------------------ ECEF <-> NED / ENU, local offsets
def _near(lat0, lon0, north, east, up):
    """A point ``north``, ``east``, ``up`` metres from (lat0, lon0, 0), built by pymap3d."""
    return pymap3d.ned2geodetic(north, east, -up, lat0, lon0, 0.0, WGS84)


@given(ref_lat_deg, lon_deg, h_m, offset_m, offset_m, st.floats(-2000.0, 2000.0))
def test_ecef_to_ned_and_enu_against_pymap3d(lat0, lon0, h0, dx, dy, dz):
    x0, y0, z0 = pymap3d.geodetic2ecef(lat0, lon0, h0, WGS84)
    r = np.array([x0 + dx, y0 + dy, z0 + dz])
    ned = geodesy.ecef_to_ned_m(r, math.radians(lat0), math.radians(lon0), h0)
    assert ned == pytest.approx(pymap3d.ecef2ned(*r, lat0, lon0, h0, WGS84), abs=1e-6)
    e, n, u = pymap3d.ecef2enu(*r, lat0, lon0, h0, WGS84)
    assert ned == pytest.approx([n, e, -u], abs=1e-6)
    back = geodesy.ned_to_ecef_m(ned, math.radians(lat0), math.radians(lon0), h0)
    assert back == pytest.approx(r, abs=1e-6)


@given(ref_lat_deg, lon_deg, offset_m, offset_m, st.floats(-100.0, 100.0))
def test_geodetic_to_ned_against_pymap3d_and_back(lat0, lon0, north, east, up):
    lat, lon, h = _near(lat0, lon0, north, east, up)
    args0 = (math.radians(lat0), math.radians(lon0), 0.0)
    ned = geodesy.lla_to_ned_m(math.radians(lat), math.radians(lon), h, *args0)
    assert ned == pytest.approx([north, east, -up], abs=1e-6)
    back = geodesy.ned_to_lla(ned, *args0)
    assert back[0] == pytest.approx(math.radians(lat), abs=1e-12)
    assert back[2] == pytest.approx(h, abs=1e-6)


@given(ref_lat_deg, lon_deg, offset_m, offset_m)
def test_local_north_east_against_pymap3d(lat0, lon0, north, east):
    lat, lon, _ = _near(lat0, lon0, north, east, 0.0)
    n_ref, e_ref, _ = pymap3d.geodetic2ned(lat, lon, 0.0, lat0, lon0, 0.0, WGS84)
    n, e = geodesy.local_ne_m(lat, lon, lat0, lon0)
    assert float(n) == pytest.approx(n_ref, abs=1e-6)
    assert float(e) == pytest.approx(e_ref, abs=1e-6)


def test_local_north_east_is_exact_where_the_small_area_formula_is_not():
    # 3 km north-east of a point at 52 deg: radii-at-the-reference times the angle is off by 0.9 m north, 1.8 m east
    lat0, lon0 = 52.3, 5.24
    lat, lon = np.array([_near(lat0, lon0, n, e, 0.0)[:2] for n, e in [(500.0, 500.0), (3000.0, 3000.0)]]).T
    n_ref, e_ref, d_ref = pymap3d.geodetic2ned(lat, lon, 0.0, lat0, lon0, 0.0, WGS84)
    n, e = geodesy.local_ne_m(lat, lon, lat0, lon0)
    assert n.shape == e.shape == (2,)
    assert np.abs(n - n_ref).max() < 1e-6 and np.abs(e - e_ref).max() < 1e-6
    r_n, r_e = geodesy.radii_m(math.radians(lat0))
    e_small = np.radians(lon - lon0) * r_e * math.cos(math.radians(lat0))
    assert abs(e_small[1] - e_ref[1]) > 1.0      # what the old formula gave: the test can tell
    assert d_ref[1] == pytest.approx(1.41, abs=0.01)  # the curvature that the north/east offsets leave out


# ------------------------------------------------------------------ rotations and rates
@given(lat_deg, lon_deg)
def test_C_en_against_pymap3d(lat, lon):
    C_en = geodesy.C_en(math.radians(lat), math.radians(lon))
    for k, v_n in enumerate(np.eye(3)):
        v_e = pymap3d.enu2uvw(v_n[1], v_n[0], -v_n[2], lat, lon)
        assert C_en[:, k] == pytest.approx(v_e, abs=1e-15)
    assert C_en @ C_en.T == pytest.approx(np.eye(3), abs=1e-15)


@given(lat_deg, lon_deg)
def test_earth_rate_is_the_ecef_z_axis_in_ned(lat, lon):
    expected = pymap3d.ecef2nedv(0.0, 0.0, geodesy.OMEGA_IE_RADPS, lat, lon)
    assert geodesy.omega_ie_n_radps(math.radians(lat)) == pytest.approx(expected, abs=1e-20)


@settings(max_examples=30)
@given(st.floats(-80.0, 80.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-100.0, 3000.0))
def test_transport_rate_is_the_rotation_of_ned_along_the_motion(lat, v_north, v_east, h):
    # move for dt at v_n and compare the NED frames: C_ne(t + dt) C_en(t) = I - [omega_en_n x] dt
    lat0, lon0 = math.radians(lat), 0.3
    r_n, r_e = geodesy.radii_m(lat0)
    dt = 1.0e-3
    lat1 = lat0 + v_north / (r_n + h) * dt
    lon1 = lon0 + v_east / ((r_e + h) * math.cos(lat0)) * dt
    d = geodesy.C_en(lat1, lon1).T @ geodesy.C_en(lat0, lon0) - np.eye(3)
    w = geodesy.omega_en_n_radps(lat0, h, np.array([v_north, v_east, 0.0]))
    assert [d[1, 2] / dt, d[2, 0] / dt, d[0, 1] / dt] == pytest.approx(list(w), abs=1e-12)


# ------------------------------------------------------------------ one formula for floats and arrays
def test_arrays_give_what_floats_give():
    lat = np.radians([-60.0, 0.0, 10.0, 52.3, 80.0])
    h = np.array([0.0, 100.0, -20.0, 2000.0, 5.0])
    v = np.array([[1.0, 2.0, 0.1]] * 5)
    lon = np.radians([0.0, -170.0, 33.0, 5.24, 100.0])
    for i in range(5):
        a, b = float(lat[i]), float(h[i])
        assert geodesy.gravity_mps2(lat, h)[i] == pytest.approx(geodesy.gravity_mps2(a, b), rel=1e-15)
        assert geodesy.gravity_n_mps2(lat, h)[i] == pytest.approx(geodesy.gravity_n_mps2(a, b), rel=1e-15)
        assert geodesy.radii_m(lat)[1][i] == pytest.approx(geodesy.radii_m(a)[1], rel=1e-15)
        assert geodesy.omega_ie_n_radps(lat)[i] == pytest.approx(geodesy.omega_ie_n_radps(a), rel=1e-15)
        assert geodesy.omega_en_n_radps(lat, h, v)[i] == pytest.approx(geodesy.omega_en_n_radps(a, b, v[i]),
                                                                       rel=1e-15)
        r = geodesy.lla_to_ecef_m(lat, lon, h)
        assert r[i] == pytest.approx(geodesy.lla_to_ecef_m(a, float(lon[i]), b), rel=1e-15)
        assert geodesy.C_en(lat, lon)[i] == pytest.approx(geodesy.C_en(a, float(lon[i])), abs=1e-15)
        assert np.array(geodesy.ecef_to_lla(r))[:, i] == pytest.approx(geodesy.ecef_to_lla(r[i]), abs=1e-9)


def test_floats_stay_python_floats_for_the_filter():
    # the strapdown works on Python floats: numpy scalars there would be slower and could change its bits
    assert ops.ops_for(0.5, 2) is ops.SCALAR and ops.ops_for(0.5, np.zeros(2)) is ops.ARRAY
    r_n, r_e = geodesy.radii_m(0.9)
    assert type(r_n) is float and type(r_e) is float
    assert type(geodesy.gravity_mps2(0.9, 12.0)) is float
    s2 = math.sin(0.9) ** 2
    assert r_e == geodesy.A_M / math.sqrt(1.0 - geodesy.E2 * s2)      # the math module's result, to the bit
