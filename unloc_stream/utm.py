"""UTM to WGS84: the latitude and longitude of a UTM point by Krüger's series, so that a map with a UTM
origin gives its positions as LocationFix without pyproj."""

from __future__ import annotations

import math

_A = 6378137.0
_F = 1 / 298.257223563
_K0 = 0.9996
BANDS = "CDEFGHJKLMNPQRSTUVWX"
"""UTM latitude bands, south to north; N and later are north of the equator."""


def parse_zone(zone: str) -> tuple[int, bool]:
    """`30U` -> (30, north); `55H` -> (55, south); ValueError on anything else."""
    text = zone.strip().upper()
    digits = "".join(ch for ch in text if ch.isdigit())
    letter = text[len(digits):]
    if not digits or not 1 <= int(digits) <= 60 or (letter and (len(letter) > 1 or letter not in BANDS)):
        raise ValueError(f"UTM zone {zone!r} is not a zone number 1..60 and a latitude band letter")
    return int(digits), (letter or "N") >= "N"


def utm_to_wgs84(easting: float, northing: float, zone: str) -> tuple[float, float]:
    """Latitude and longitude (degrees) of a UTM point, by Krüger's series (sub-millimetre in a zone)."""
    number, north = parse_zone(zone)
    n = _F / (2 - _F)
    a_hat = _A / (1 + n) * (1 + n**2 / 4 + n**4 / 64)
    beta = (n / 2 - 2 * n**2 / 3 + 37 * n**3 / 96, n**2 / 48 + n**3 / 15, 17 * n**3 / 480)
    delta = (2 * n - 2 * n**2 / 3 - 2 * n**3, 7 * n**2 / 3 - 8 * n**3 / 5, 56 * n**3 / 15)
    xi = (northing - (0.0 if north else 10_000_000.0)) / (_K0 * a_hat)
    eta = (easting - 500_000.0) / (_K0 * a_hat)
    xi_p = xi - sum(b * math.sin(2 * j * xi) * math.cosh(2 * j * eta) for j, b in enumerate(beta, 1))
    eta_p = eta - sum(b * math.cos(2 * j * xi) * math.sinh(2 * j * eta) for j, b in enumerate(beta, 1))
    chi = math.asin(math.sin(xi_p) / math.cosh(eta_p))
    lat = chi + sum(d * math.sin(2 * j * chi) for j, d in enumerate(delta, 1))
    lon0 = math.radians(number * 6 - 183)
    lon = lon0 + math.atan2(math.sinh(eta_p), math.cos(xi_p))
    return math.degrees(lat), math.degrees(lon)
