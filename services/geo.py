"""Coordinate transforms: WGS84 lon/lat <-> a local metric frame, and world <-> a target's frame.

Pure numpy, vectorised. The local frame is equirectangular around an origin chosen per region (not
one global origin), so positions anywhere on Earth are valid: east = dlon scaled by the east radius
at lat0, north = dlat by the meridian radius at lat0. It is affine in lon/lat (straight tracks stay
straight, means commute with it), but not a tangent plane: lengths drift with distance from lat0.
Over 30 m at a 0.05-degree tile's edge the drift is 1.4 cm at 45 degrees, 8 cm at 80, 30 cm at
87.3 (headings 0.01 to 0.3 degrees); over 1 km from the origin, 9 cm at 45, 50 cm at 80.
"""

from __future__ import annotations

import numpy as np

WGS84_A_M = 6_378_137.0
WGS84_E2 = 6.69437999014e-3


def _radii_m(lat0_deg: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Meridian (north) and prime-vertical (east) radii of curvature at latitude lat0."""
    s = np.sin(np.radians(lat0_deg))
    w = np.sqrt(1.0 - WGS84_E2 * s * s)
    meridian = WGS84_A_M * (1.0 - WGS84_E2) / w**3
    prime_vertical = WGS84_A_M / w
    return meridian, prime_vertical


def lonlat_to_local_m(
    lon: np.ndarray, lat: np.ndarray, lon0: float, lat0: float
) -> tuple[np.ndarray, np.ndarray]:
    """East/north metres of (lon, lat) from the origin (lon0, lat0)."""
    meridian, prime_vertical = _radii_m(lat0)
    dlon = (np.asarray(lon, dtype=np.float64) - lon0 + 180.0) % 360.0 - 180.0  # across the antimeridian
    east = np.radians(dlon) * prime_vertical * np.cos(np.radians(lat0))
    north = np.radians(np.asarray(lat, dtype=np.float64) - lat0) * meridian
    return east, north


def local_m_to_lonlat(
    east: np.ndarray, north: np.ndarray, lon0: float, lat0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `lonlat_to_local_m`."""
    meridian, prime_vertical = _radii_m(lat0)
    lat = lat0 + np.degrees(np.asarray(north, dtype=np.float64) / meridian)
    lon = lon0 + np.degrees(np.asarray(east, dtype=np.float64) / (prime_vertical * np.cos(np.radians(lat0))))
    lon = (lon + 180.0) % 360.0 - 180.0
    return lon, lat


def wrap_lon(lon: np.ndarray) -> np.ndarray:
    """lon into [-180, 180) (the identity, same floats, where it already is)."""
    out = (lon >= 180.0) | (lon < -180.0)
    return np.where(out, (lon + 180.0) % 360.0 - 180.0, lon) if out.any() else lon


def to_target_frame(
    x_m: np.ndarray, y_m: np.ndarray, origin_x_m: np.ndarray, origin_y_m: np.ndarray, heading_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World (east, north) -> target frame: origin at the target, y along its heading, x lateral (right).

    `heading_rad` is the direction of travel measured counter-clockwise from east. Broadcasting: the
    origin and heading arrays carry the target axis, the positions any trailing axes after it.
    """
    dx = x_m - origin_x_m
    dy = y_m - origin_y_m
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    along = dx * c + dy * s
    lateral = dx * s - dy * c  # positive to the right of the direction of travel
    return lateral, along


def from_target_frame(
    lateral_m: np.ndarray,
    along_m: np.ndarray,
    origin_x_m: np.ndarray,
    origin_y_m: np.ndarray,
    heading_rad: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `to_target_frame`."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    x = origin_x_m + along_m * c + lateral_m * s
    y = origin_y_m + along_m * s - lateral_m * c
    return x, y
