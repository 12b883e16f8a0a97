"""Region tiles (services.keys): one tile per position, and a halo stitched across the antimeridian."""

from __future__ import annotations

import numpy as np
import pytest

from services import keys
from services.regions import RegionFrame

DEG = 0.05


def test_lon_180_and_minus_180_are_one_tile() -> None:
    assert keys.region_of(-17.0, 180.0, DEG) == keys.region_of(-17.0, -180.0, DEG) == "-340_-3600"
    assert keys.region_of(-17.0, 179.999, DEG) == "-340_3599"
    assert keys.regions_of([41.82, -17.0], [-72.26, 180.0], DEG) == ["836_-1446", "-340_-3600"]


@pytest.mark.parametrize("region", ["-340_3599", "-340_-3600", "836_-1446"])
def test_the_halo_is_the_3x3_block_around_the_tile(region: str) -> None:
    halo = keys.neighbour_regions(region, DEG)
    assert halo[0] == region and len(set(halo)) == 9
    lat0, lon0 = keys.region_indices(region)
    n_lon = keys.lon_tiles(DEG)
    for other in halo:
        lat, lon = keys.region_indices(other)
        assert abs(lat - lat0) <= 1
        assert min((lon - lon0) % n_lon, (lon0 - lon) % n_lon) <= 1  # adjacent around the circle
        assert -n_lon // 2 <= lon < n_lon // 2  # every name is a tile region_of can return


def test_the_halos_of_the_two_tiles_at_the_antimeridian_hold_each_other() -> None:
    west_of_180, east_of_180 = "-340_3599", "-340_-3600"
    assert east_of_180 in keys.neighbour_regions(west_of_180, DEG)
    assert west_of_180 in keys.neighbour_regions(east_of_180, DEG)


def test_region_frame_owns_and_is_near_across_the_antimeridian() -> None:
    west = RegionFrame.of("-340_3599", DEG)
    east = RegionFrame.of("-340_-3600", DEG)
    lon = np.array([179.99, 180.0, -180.0, -179.999, -179.9])
    lat = np.full(lon.shape, -16.99)
    assert west.owns(lon, lat).tolist() == [True, False, False, False, False]
    assert east.owns(lon, lat).tolist() == [False, True, True, True, False]
    # 250 m is ~0.0024 degrees of lon at 17 S: the last point (0.1 degrees east) is not near
    assert west.near(lon, lat, 250.0).tolist() == [True, True, True, True, False]
    # the tile centres' metric frames agree on the distance across the seam
    xy_w, xy_e = west.to_m(lon[:2], lat[:2]), east.to_m(lon[:2], lat[:2])
    assert np.allclose(np.diff(xy_w, axis=0), np.diff(xy_e, axis=0), atol=1e-6)


def test_lon_unwrap_and_wrap_are_the_identity_away_from_the_seam() -> None:
    from services.geo import wrap_lon

    west = RegionFrame.of("-340_3599", DEG)
    straddling = np.array([179.9999999, -179.9999999])
    unwrapped = west.unwrap_lon(straddling)
    assert np.allclose(unwrapped, [179.9999999, 180.0000001], rtol=0, atol=1e-9)
    assert np.allclose(wrap_lon(unwrapped.mean(keepdims=True)), [-180.0])
    usual = np.array([-72.2540123456789, -72.26])
    frame = RegionFrame.of(keys.region_of(41.8, -72.254, DEG), DEG)
    assert frame.unwrap_lon(usual) is usual and wrap_lon(usual) is usual


def test_region_centre_is_lon_lat_of_the_tile_middle() -> None:
    # tile 836_-1446: lat [41.80, 41.85), lon [-72.30, -72.25)
    assert keys.region_centre("836_-1446", DEG) == pytest.approx((-72.275, 41.825), abs=1e-9)
    assert keys.region_of(41.825, -72.275, DEG) == "836_-1446"
    # the last tile west of the antimeridian and the first east of it
    assert keys.region_centre("-340_3599", DEG) == pytest.approx((179.975, -16.975), abs=1e-9)
    assert keys.region_centre("-340_-3600", DEG) == pytest.approx((-179.975, -16.975), abs=1e-9)


def test_partitions_are_crc32_of_the_region_name() -> None:
    """Every process (API, workers, any machine) must agree on a region's partition: crc32, never
    Python's hash(), which is salted per process."""
    import zlib

    assert keys.partition_of("836_-1446", 16) == 3
    assert keys.partition_of("-340_-3600", 16) == zlib.crc32(b"-340_-3600") % 16
    regions = [f"{lat}_{lon}" for lat in range(-3, 4) for lon in range(-3600, 3600, 450)]
    assert [keys.partition_of(r, 16) for r in regions] == [zlib.crc32(r.encode()) % 16 for r in regions]
    assert [keys.partition_of(r, 5) for r in regions] == [zlib.crc32(r.encode()) % 5 for r in regions]
