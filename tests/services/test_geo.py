"""Coordinate transforms (services.geo): the target frame's axes and the local frame's metric scale."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.geo import WGS84_A_M, from_target_frame, lonlat_to_local_m, to_target_frame

MM = 3e-3  # the tangent-plane frame and the reference series agree to about a millimetre over 0.01 deg


def metres_per_degree(lat_deg: float) -> tuple[float, float]:
    """(north, east) metres per degree at a latitude: the standard WGS84 series, independent of the code.

    Checked against a numerical integration of the meridian arc and the parallel's arc length: within
    0.2 mm per 0.01 degree at 45 N, 1.5 mm at the equator (where the east series is truncated).
    """
    r = math.radians(lat_deg)
    north = 111_132.954 - 559.822 * math.cos(2 * r) + 1.175 * math.cos(4 * r)
    east = 111_412.84 * math.cos(r) - 93.5 * math.cos(3 * r)
    return north, east


def test_target_frame_round_trips_for_any_heading() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-500, 500, (2, 1000))
    ox, oy = rng.uniform(-500, 500, (2, 1000))
    heading = rng.uniform(-2 * np.pi, 2 * np.pi, 1000)
    back_x, back_y = from_target_frame(*to_target_frame(x, y, ox, oy, heading), ox, oy, heading)
    np.testing.assert_allclose(back_x, x, atol=1e-9)
    np.testing.assert_allclose(back_y, y, atol=1e-9)


@pytest.mark.parametrize(
    ("heading_rad", "world_offset"),
    [
        (0.0, (5.0, -1.0)),  # heading east: ahead is east, right is south
        (np.pi / 2, (1.0, 5.0)),  # heading north: ahead is north, right is east
        (np.pi, (-5.0, 1.0)),  # heading west: right is north
    ],
)
def test_target_frame_axes_are_lateral_right_and_along_the_heading(
    heading_rad: float, world_offset: tuple[float, float]
) -> None:
    """A point 1 m to the right of the direction of travel and 5 m ahead is (x, y) = (1, 5), both ways."""
    ox, oy = 100.0, -40.0
    wx, wy = ox + world_offset[0], oy + world_offset[1]
    lateral, along = to_target_frame(np.array(wx), np.array(wy), ox, oy, heading_rad)
    assert (float(lateral), float(along)) == pytest.approx((1.0, 5.0), abs=1e-12)
    x, y = from_target_frame(np.array(1.0), np.array(5.0), ox, oy, heading_rad)
    assert (float(x), float(y)) == pytest.approx((wx, wy), abs=1e-12)


@pytest.mark.parametrize("lat0", [45.0, -45.0, 41.825, 0.0])
def test_local_frame_has_the_wgs84_scale(lat0: float) -> None:
    north_per_deg, east_per_deg = metres_per_degree(lat0)
    east, north = lonlat_to_local_m(np.array([0.01, 0.0]), np.array([lat0, lat0 + 0.01]), 0.0, lat0)
    assert east[0] == pytest.approx(0.01 * east_per_deg, abs=MM) and north[0] == 0.0
    assert north[1] == pytest.approx(0.01 * north_per_deg, abs=MM) and east[1] == 0.0


def test_local_frame_scale_at_45_degrees_and_on_the_equator_in_metres() -> None:
    east, north = lonlat_to_local_m(np.array([0.01]), np.array([45.01]), 0.0, 45.0)
    assert (east[0], north[0]) == pytest.approx((788.468, 1111.318), abs=MM)
    east, north = lonlat_to_local_m(np.array([0.01]), np.array([0.01]), 0.0, 0.0)
    # the equator is a circle of radius a: its arc is exact
    assert east[0] == pytest.approx(WGS84_A_M * math.radians(0.01), abs=1e-6)
    assert north[0] == pytest.approx(1105.743, abs=MM)


@pytest.mark.parametrize("lon0", [179.999, -179.999, 180.0, -180.0])
def test_points_either_side_of_the_antimeridian_are_metres_apart(lon0: float) -> None:
    east, north = lonlat_to_local_m(np.array([179.999, -179.999]), np.array([0.0, 0.0]), lon0, 0.0)
    assert east[1] - east[0] == pytest.approx(WGS84_A_M * math.radians(0.002), abs=1e-6)  # 222.6 m
    np.testing.assert_array_equal(north, 0.0)
