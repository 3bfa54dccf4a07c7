"""The grey PNG decoder: the fast path against Pillow on OpenCV-written and real files, the libpng fallback,
and damaged files."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from tools.fixtures.realdata import REALDATA
from unloc_stream.datasets.png_gray import PNG_SIGNATURE, _decode_sub_filtered, decode_png_gray
from unloc_stream.errors import UnlocError

REAL_RADAR = sorted((REALDATA / "oxford-radar").glob("*.png"))


def pillow(data: bytes) -> np.ndarray:
    """Pillow's decoding, independent of both of ours."""
    return np.asarray(Image.open(io.BytesIO(data)))


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_from_rows(filtered: np.ndarray, width: int, height: int, idat_size: int = 1000) -> bytes:
    """A grey 8-bit PNG from already filtered rows (filter byte first), its IDAT split into pieces."""
    stream = zlib.compress(filtered.tobytes(), 1)
    pieces = [stream[i : i + idat_size] for i in range(0, len(stream), idat_size)]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = b"".join(chunk(b"IDAT", p) for p in pieces)
    return PNG_SIGNATURE + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def opencv_png(pixels: np.ndarray) -> bytes:
    """The PNG OpenCV writes (as Oxford's files were): every row Sub-filtered, zlib level 1."""
    ok, buf = cv2.imencode(".png", pixels)
    assert ok
    return buf.tobytes()


def fix_crc(data: bytearray, body: int) -> None:
    """Recompute the CRC of the chunk whose body starts at `body`."""
    (length,) = struct.unpack(">I", bytes(data[body - 8 : body - 4]))
    end = body + length
    data[end : end + 4] = struct.pack(">I", zlib.crc32(bytes(data[body - 4 : end])))


def image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """Noise on a gradient: rows that compress a little, like a Bayer mosaic."""
    rng = np.random.default_rng(seed)
    ramp = np.add.outer(np.arange(height), np.arange(width)) % 256
    return ((ramp + rng.integers(0, 40, (height, width))) % 256).astype(np.uint8)


SHAPES = [(1, 1), (3, 1), (1, 7), (5, 8), (7, 9), (64, 255), (960, 1280), (400, 3779)]


@pytest.mark.parametrize("shape", SHAPES)
def test_opencv_written_images_take_the_fast_path_and_match_pillow(shape):
    data = opencv_png(image(*shape))
    fast = _decode_sub_filtered(data)
    assert fast is not None
    expected = pillow(data)
    assert fast.shape == shape and fast.dtype == np.uint8 and fast.flags.c_contiguous
    np.testing.assert_array_equal(fast, expected)
    np.testing.assert_array_equal(decode_png_gray(data, "x.png"), expected)


def test_real_oxford_radar_scans_take_the_fast_path():
    for path in REAL_RADAR:
        data = path.read_bytes()
        fast = _decode_sub_filtered(data)
        assert fast is not None, path
        np.testing.assert_array_equal(fast, pillow(data))


def test_rows_without_filter_between_sub_rows():
    pixels = image(6, 10, seed=3)
    filtered = np.zeros((6, 11), dtype=np.uint8)
    for r in range(6):
        if r % 3 == 1:
            filtered[r, 1:] = pixels[r]
        else:
            filtered[r, 0] = 1
            filtered[r, 1:] = np.diff(pixels[r], prepend=np.uint8(0))
    data = png_from_rows(filtered, 10, 6, idat_size=7)
    np.testing.assert_array_equal(pillow(data), pixels)
    np.testing.assert_array_equal(_decode_sub_filtered(data), pixels)


def test_other_filters_are_left_to_libpng():
    pixels = image(40, 50, seed=5)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    data = buf.getvalue()
    assert _decode_sub_filtered(data) is None
    np.testing.assert_array_equal(decode_png_gray(data, "x.png"), pixels)
    up = np.zeros((40, 51), dtype=np.uint8)
    up[:, 0] = 2
    up[:, 1:] = np.diff(pixels, axis=0, prepend=np.zeros((1, 50), np.uint8))
    data = png_from_rows(up, 50, 40)
    assert _decode_sub_filtered(data) is None
    np.testing.assert_array_equal(decode_png_gray(data, "x.png"), pixels)


def test_colour_and_16_bit_images_are_refused():
    for pixels in (np.zeros((4, 6, 3), np.uint8), np.zeros((4, 6), np.uint16)):
        with pytest.raises(UnlocError, match=r"^x\.png: expected an 8-bit single-channel PNG"):
            decode_png_gray(opencv_png(pixels), "x.png")


def test_damaged_files_are_errors_naming_the_file_and_the_place(capfd):
    good = bytearray(opencv_png(image(30, 40)))
    start = good.index(b"IDAT") + 4
    at = start - 8  # where the IDAT chunk begins
    flipped_crc = bytearray(good)
    flipped_crc[start + 10] ^= 0x40  # payload changed, CRC left stale
    recrc = bytearray(flipped_crc)  # the same with a matching CRC: only zlib's Adler-32 sees it
    fix_crc(recrc, start)
    tall = bytearray(good)
    ihdr = good.index(b"IHDR") + 4
    tall[ihdr + 4 : ihdr + 8] = struct.pack(">I", 31)  # one row more than the data holds
    fix_crc(tall, ihdr)
    cut = bytes(good[: start + 20]) + chunk(b"IEND", b"")
    filters = b"".join(b"\x07" + bytes(40) for _ in range(30))  # a filter type PNG does not have
    odd = (PNG_SIGNATURE + chunk(b"IHDR", struct.pack(">IIBBBBB", 40, 30, 8, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(filters)) + chunk(b"IEND", b""))
    for damaged, place in ((flipped_crc, rf"byte {at}: damaged PNG \(CRC mismatch in the IDAT chunk\)"),
                           (recrc, rf"byte {at}: damaged PNG \(the image data does not inflate: "),
                           (tall, rf"byte {at}: damaged PNG \(the image data holds 1230 of 1271 bytes\)"),
                           (cut, rf"byte {at}: damaged PNG \(the IDAT chunk runs past the end of the file\)"),
                           (odd, r"row 0: damaged PNG \(unknown filter type 7\)")):
        assert _decode_sub_filtered(bytes(damaged)) is None
        with pytest.raises(UnlocError, match=rf"^cam/1\.png: {place}"):
            decode_png_gray(bytes(damaged), "cam/1.png")
    assert capfd.readouterr().err == ""  # libpng's own complaints are kept off stderr


def test_a_header_claiming_a_huge_image_is_an_error_not_an_allocation():
    stream = zlib.compress(b"\x01" + bytes(100), 1)
    for width, height in ((60000, 20000), (20000, 20000)):
        ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
        data = PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", stream) + chunk(b"IEND", b"")
        assert _decode_sub_filtered(data) is None
        # Refused on the header's sizes, against the image limit, before anything is inflated.
        with pytest.raises(UnlocError, match=rf"^big\.png: image of {width} × {height} pixels, more than "
                                             r"the limit of 64 megapixels"):
            decode_png_gray(data, "big.png")
