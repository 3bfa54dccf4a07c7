"""The sizes a reader accepts before it allocates: a small file or message must not cost gigabytes.

Every reader checks what a file or a peer declares (an MCAP record's length, a chunk's uncompressed
size, a PNG's width and height, a PCD's point count, a network payload) against these limits before it
allocates, and refuses more with one line naming the place, the size and the limit. Each limit can be
raised for a run: by an environment variable (which child processes inherit), or by the top-level
option of the same name (`unloc --max-record-mb 2048 info big.mcap`).

* one MCAP record, decompressed chunk or message, one network payload: 256 MB
  (UNLOC_MAX_RECORD_MB, --max-record-mb);
* one decoded image (PNG or raw): 64 megapixels (UNLOC_MAX_IMAGE_MPIX, --max-image-mpix);
* one point cloud (a PCD file): 16 million points (UNLOC_MAX_POINTS, --max-points).
"""

from __future__ import annotations

import os

from unloc_stream.errors import ConfigError, FormatError

DEFAULTS = {"UNLOC_MAX_RECORD_MB": 256.0, "UNLOC_MAX_IMAGE_MPIX": 64.0, "UNLOC_MAX_POINTS": 16e6}
OPTIONS = {"UNLOC_MAX_RECORD_MB": "--max-record-mb", "UNLOC_MAX_IMAGE_MPIX": "--max-image-mpix",
           "UNLOC_MAX_POINTS": "--max-points"}


def _value(name: str) -> float:
    text = os.environ.get(name)
    if not text:
        return DEFAULTS[name]
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ConfigError(f"{name}={text!r}: must be a positive number")
    return value


def max_record_bytes() -> int:
    """The largest MCAP record, decompressed chunk, message or network payload taken (bytes)."""
    return int(_value("UNLOC_MAX_RECORD_MB") * 1e6)


def max_image_pixels() -> int:
    """The largest image decoded (pixels)."""
    return int(_value("UNLOC_MAX_IMAGE_MPIX") * 1e6)


def max_points() -> int:
    """The most points of one point cloud read."""
    return int(_value("UNLOC_MAX_POINTS"))


def how_to_raise(name: str) -> str:
    """The hint that ends a refusal: the variable and the option that raise the limit."""
    return f"raise it with {OPTIONS[name]} or {name} if the input is trusted"


def record_limit_text(size: int) -> str | None:
    """Why a record (chunk, message, payload) of `size` bytes is refused; None when it is within the limit."""
    limit = max_record_bytes()
    if size <= limit:
        return None
    return f"{size} bytes, more than the limit of {limit / 1e6:g} MB ({how_to_raise('UNLOC_MAX_RECORD_MB')})"


def check_image(width: int, height: int, where: str) -> None:
    """UnlocError naming `where` when an image of width × height pixels exceeds the image limit."""
    limit = max_image_pixels()
    if width * height > limit:
        raise FormatError(f"{where}: image of {width} × {height} pixels, more than the limit of "
                         f"{limit / 1e6:g} megapixels ({how_to_raise('UNLOC_MAX_IMAGE_MPIX')})")


def check_points(count: int, where: str) -> None:
    """UnlocError naming `where` when a point cloud declares more points than the limit."""
    limit = max_points()
    if count > limit:
        raise FormatError(f"{where}: {count} points, more than the limit of {limit} "
                         f"({how_to_raise('UNLOC_MAX_POINTS')})")


def set_from_options(record_mb: float | None, image_mpix: float | None, points: float | None) -> None:
    """The top-level options: set the variables, so this process and its children use them."""
    for name, value in (("UNLOC_MAX_RECORD_MB", record_mb), ("UNLOC_MAX_IMAGE_MPIX", image_mpix),
                        ("UNLOC_MAX_POINTS", points)):
        if value is None:
            continue
        if not value > 0 or value == float("inf"):
            raise ConfigError(f"{OPTIONS[name]} {value}: must be a positive number")
        os.environ[name] = repr(float(value))
