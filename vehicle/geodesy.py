"""Local metres <-> latitude/longitude about a home point (docs/conventions.md, "Geodesy").

Azimuthal-equidistant projection on a sphere of radius 6,371,000 m, the projection PX4 uses
(``map_projection`` in its geo library), so that a path drawn here and a path shown by a ground
station agree to well under a millimetre over the paper's 50 m paths.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import asin, atan2, cos, degrees, radians, sin, sqrt

EARTH_RADIUS = 6_371_000.0  # m


@dataclass(frozen=True)
class Home:
    """The origin of the local frame: latitude, longitude (deg) and altitude AMSL (m)."""

    lat: float = 47.397742  # PX4's default SITL home (Zurich)
    lon: float = 8.545594
    alt: float = 488.0


def ned_to_geodetic_at(north: float, east: float, down: float, lat_deg: float, lon_deg: float,
                       alt: float) -> tuple[float, float, float]:
    """``ned_to_geodetic`` about the home (``lat_deg``, ``lon_deg``, ``alt``): plain numbers, so that
    numba compiles the same source for the HIL link (``mavlink_bridge.wire``)."""
    lat0, lon0 = radians(lat_deg), radians(lon_deg)
    xr, yr = north / EARTH_RADIUS, east / EARTH_RADIUS
    c = sqrt(xr * xr + yr * yr)
    if c == 0.0:
        return lat_deg, lon_deg, alt - down
    sin_c, cos_c = sin(c), cos(c)
    lat = asin(cos_c * sin(lat0) + xr * sin_c * cos(lat0) / c)
    lon = lon0 + atan2(yr * sin_c, c * cos(lat0) * cos_c - xr * sin(lat0) * sin_c)
    return degrees(lat), degrees(lon), alt - down


def ned_to_geodetic(north: float, east: float, down: float, home: Home) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt AMSL m) of a point ``(north, east, down)`` metres from home."""
    return ned_to_geodetic_at(north, east, down, home.lat, home.lon, home.alt)


def geodetic_to_ned_at(lat: float, lon: float, alt: float, lat_deg: float, lon_deg: float,
                       alt0: float) -> tuple[float, float, float]:
    """``geodetic_to_ned`` about the home (``lat_deg``, ``lon_deg``, ``alt0``): plain numbers, as
    ``ned_to_geodetic_at``."""
    lat0 = radians(lat_deg)
    la, dlon = radians(lat), radians(lon) - radians(lon_deg)
    cos_c = sin(lat0) * sin(la) + cos(lat0) * cos(la) * cos(dlon)
    cos_c = min(1.0, max(-1.0, cos_c))
    c = atan2(sqrt(max(0.0, 1.0 - cos_c * cos_c)), cos_c)
    k = 1.0 if c == 0.0 else c / sin(c)
    north = k * (cos(lat0) * sin(la) - sin(lat0) * cos(la) * cos(dlon)) * EARTH_RADIUS
    east = k * cos(la) * sin(dlon) * EARTH_RADIUS
    return north, east, alt0 - alt


def geodetic_to_ned(lat: float, lon: float, alt: float, home: Home) -> tuple[float, float, float]:
    """(north, east, down) metres from home of the point (lat deg, lon deg, alt AMSL m)."""
    return geodetic_to_ned_at(lat, lon, alt, home.lat, home.lon, home.alt)

