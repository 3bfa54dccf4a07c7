"""The Navtech CTS350-X polar radar PNG of Oxford Radar RobotCar: parse, validate, Cartesian preview.

Each of the 400 rows is one azimuth: int64 LE µs timestamp (bytes 0-7), uint16 LE encoder angle
(8-9), uint8 valid flag (10) and 3768 uint8 FFT power bins (11-3778) at 0.0432 m per bin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unloc_stream.datasets.png_gray import decode_png_gray
from unloc_stream.errors import FormatError

AZIMUTHS = 400
RANGE_BINS = 3768
COLUMNS = 11 + RANGE_BINS
ENCODER_SIZE = 5600
RESOLUTION_M = 0.0432


@dataclass(frozen=True)
class NavtechScan:
    """One decoded polar scan; fft stays uint8 (scale by 1/255 for the SDK's float power)."""

    timestamps_us: np.ndarray
    encoder: np.ndarray
    valid: np.ndarray
    fft: np.ndarray

    @property
    def azimuths_rad(self) -> np.ndarray:
        """Encoder ticks as radians (tick / 5600 · 2π)."""
        return encoder_to_rad(self.encoder)


CART_RESOLUTION_M = 0.25
"""Metres per pixel of the Cartesian preview by default."""
CART_WIDTH_PX = 501
"""Width and height in pixels of the Cartesian preview by default."""

def encoder_to_rad(encoder: np.ndarray) -> np.ndarray:
    """Convert encoder ticks (0..5599) to radians as float64."""
    return np.asarray(encoder, dtype=np.float64) * (2.0 * np.pi / ENCODER_SIZE)


def parse_image(image: np.ndarray, source: str) -> NavtechScan:
    """Split a 400 × 3779 uint8 polar image into its columns and check the encoder is increasing."""
    if image.shape != (AZIMUTHS, COLUMNS):
        raise FormatError(
            f"{source}: radar PNG is {image.shape[0]} × {image.shape[1]}, expected {AZIMUTHS} × {COLUMNS}"
        )
    times = np.ascontiguousarray(image[:, 0:8]).view("<i8").reshape(-1).astype(np.int64)
    encoder = np.ascontiguousarray(image[:, 8:10]).view("<u2").reshape(-1).astype(np.uint16)
    step = np.diff(encoder.astype(np.int64))
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        row = int(bad[0]) + 1
        raise FormatError(
            f"{source}: row {row}: encoder {int(encoder[row])} does not increase "
            f"(row {row - 1} has {int(encoder[row - 1])})"
        )
    if int(encoder[-1]) >= ENCODER_SIZE:
        raise FormatError(
            f"{source}: row {AZIMUTHS - 1}: encoder {int(encoder[-1])} is not below {ENCODER_SIZE}"
        )
    return NavtechScan(timestamps_us=times, encoder=encoder, valid=image[:, 10].copy(), fft=image[:, 11:])


def parse_png(data: bytes, source: str) -> NavtechScan:
    """Decode and validate the bytes of one `radar/<ts>.png`."""
    return parse_image(decode_png_gray(data, source), source)


def polar_to_cartesian(
    azimuths: np.ndarray,
    fft: np.ndarray,
    radar_resolution: float = RESOLUTION_M,
    cart_resolution: float = CART_RESOLUTION_M,
    cart_pixel_width: int = CART_WIDTH_PX,
    interpolate_crossover: bool = True,
) -> np.ndarray:
    """Resample a polar scan onto a square grid (forward up, vehicle right to the right), bilinear.

    The grid and sampling follow the Oxford SDK's description: angle atan2(Y, X) in [0, 2π), row index
    from the first azimuth and the azimuth step, column (r - res/2) / res clipped at 0.
    """
    if cart_pixel_width % 2 == 0:
        half = (cart_pixel_width / 2 - 0.5) * cart_resolution
    else:
        half = (cart_pixel_width // 2) * cart_resolution
    coords = np.linspace(-half, half, cart_pixel_width, dtype=np.float32)
    y, x = np.meshgrid(coords, -coords)
    sample_range = np.sqrt(y * y + x * x)
    sample_angle = np.arctan2(y, x)
    sample_angle = np.where(sample_angle < 0, sample_angle + 2 * np.pi, sample_angle)
    az = np.asarray(azimuths, dtype=np.float64)
    step = float(az[1] - az[0])
    polar = np.asarray(fft, dtype=np.float32)
    u = ((sample_range - radar_resolution / 2) / radar_resolution).astype(np.float32)
    v = ((sample_angle - az[0]) / step).astype(np.float32)
    if interpolate_crossover:
        polar = np.concatenate([polar[-1:], polar, polar[:1]], axis=0)
        v = v + 1
    u = np.maximum(u, 0).astype(np.float32)
    import cv2  # only the Cartesian view needs OpenCV, slow to import

    return cv2.remap(polar, u, v.astype(np.float32), cv2.INTER_LINEAR)


def cartesian_preview_png(
    scan: NavtechScan, cart_resolution: float = CART_RESOLUTION_M, cart_pixel_width: int = CART_WIDTH_PX
) -> bytes:
    """A PNG of the Cartesian scan for viewing, power rescaled so the scan's 99.9th percentile is white."""
    cart = polar_to_cartesian(scan.azimuths_rad, scan.fft, RESOLUTION_M, cart_resolution, cart_pixel_width)
    top = float(np.percentile(cart, 99.9)) or 1.0
    image = np.clip(cart * (255.0 / top), 0, 255).astype(np.uint8)
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise FormatError("radar Cartesian preview: PNG encoding failed")
    return buf.tobytes()
