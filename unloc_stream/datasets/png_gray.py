"""8-bit single-channel PNG decoding, fast for the files Oxford's sensors ship.

Oxford's radar, Velodyne and camera PNGs are written as OpenCV writes them: every row Sub-filtered,
zlib level 1. For those, libdeflate inflates (about 2× zlib) and numpy undoes the Sub filter, which
halves the cost of a camera image against libpng. Every other file (Up, Average or Paeth rows,
interlacing, other bit depths or colour types, anything odd) goes to libpng through OpenCV; when
that fails, the file's own structure says where it is damaged (libpng's own complaint on stderr is
kept out, so the error stays one line).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager

import deflate
import numpy as np

from unloc_stream.errors import FormatError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHUNK_HEAD = struct.Struct(">I4s")
_IHDR = struct.Struct(">IIBBBBB")
_FILTER_NONE, _FILTER_SUB = 0, 1
_MAX_INFLATE_RATIO = 1032
"""Deflate's largest expansion: a 258-byte match costs at least two bits."""


def decode_png_gray(data: bytes, source: str) -> np.ndarray:
    """Decode an 8-bit single-channel PNG; UnlocError naming `source` if it is not one or is damaged."""
    if len(data) < len(PNG_SIGNATURE) or not data.startswith(PNG_SIGNATURE):
        raise FormatError(f"{source}: byte 0: not a PNG file (signature missing)")
    if b"IEND" not in data[-16:]:
        raise FormatError(f"{source}: byte {len(data)}: truncated PNG (no IEND chunk at the end)")
    check_png_size(data, source)
    image = _decode_sub_filtered(data)
    if image is not None:
        return image
    import cv2  # a module-level import would cost every process its half second

    try:
        with _stderr_silenced():
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # e.g. a header claiming more pixels than OpenCV accepts
        reason = (getattr(exc, "err", "") or str(exc)).strip()
        raise FormatError(f"{source}: PNG cannot be decoded (OpenCV: {reason})") from None
    if image is None:
        raise FormatError(f"{source}: {where_damaged(data)}")
    if image.dtype != np.uint8 or image.ndim != 2:
        raise FormatError(
            f"{source}: expected an 8-bit single-channel PNG, got dtype {image.dtype} shape {image.shape}"
        )
    return image


def check_png_size(data: bytes, source: str) -> None:
    """UnlocError when the PNG's header (IHDR, the first chunk) declares more pixels than the image limit
    (limits.py), before anything is inflated: a 389 KB file can declare 20000 × 20000 pixels."""
    from unloc_stream.limits import check_image

    at = len(PNG_SIGNATURE)
    if len(data) >= at + 8 + _IHDR.size and data[at + 4 : at + 8] == b"IHDR":
        width, height = struct.unpack_from(">II", data, at + 8)
        check_image(width, height, source)


@contextmanager
def _stderr_silenced() -> Iterator[None]:
    """File descriptor 2 points at /dev/null meanwhile: libpng prints its errors there itself."""
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # per colour type


def where_damaged(data: bytes) -> str:
    """`byte N: damaged PNG (what)`, or `row R: ...`, for a PNG that does not decode: the first chunk that
    runs past the end or fails its CRC, image data that does not inflate or is short, or a row whose
    filter type is unknown."""
    ihdr, idat, idat_at, pos = None, [], None, len(PNG_SIGNATURE)
    try:
        for at, kind, payload in _chunks(data, checked=None):
            pos = at if kind == b"IEND" else at + 12 + len(payload)  # where the walk stands after it
            if kind == b"IHDR" and len(payload) == _IHDR.size:
                ihdr = _IHDR.unpack_from(payload)
            elif kind == b"IDAT":
                idat_at = at if idat_at is None else idat_at
                idat.append(payload)
    except _BadChunk as exc:
        return f"byte {exc.pos}: damaged PNG ({exc.what})"
    if ihdr is None or idat_at is None:
        return f"byte {pos}: damaged PNG (no {'IHDR' if ihdr is None else 'IDAT'} chunk)"
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        return f"byte {idat_at}: damaged PNG (the image data does not inflate: {exc})"
    width, height, depth, colour, _, _, interlace = ihdr
    if interlace == 0 and colour in _CHANNELS:
        stride = 1 + (width * _CHANNELS[colour] * depth + 7) // 8
        if len(raw) < stride * height:
            return f"byte {idat_at}: damaged PNG (the image data holds {len(raw)} of {stride * height} bytes)"
        for row in range(height):
            if raw[row * stride] > 4:
                return f"row {row}: damaged PNG (unknown filter type {raw[row * stride]})"
    return f"byte {idat_at}: damaged PNG (the image data does not decode)"


def _decode_sub_filtered(data: bytes) -> np.ndarray | None:
    """The image of a well-formed 8-bit grey PNG whose rows use only the None and Sub filters, else None.

    None means "let libpng decide": it decodes what this path leaves out and reports what is damaged.
    """
    ihdr, idat = _image_chunks(data)
    if ihdr is None or not idat:
        return None
    width, height, depth, colour, compression, filtering, interlace = ihdr
    if (depth, colour, compression, filtering, interlace) != (8, 0, 0, 0, 0) or not width or not height:
        return None
    stride = width + 1
    stream = b"".join(idat)
    if stride * height > _MAX_INFLATE_RATIO * len(stream):
        return None  # more than deflate can encode in these bytes: not a buffer worth allocating
    try:
        raw = deflate.zlib_decompress(stream, stride * height)
    except deflate.DeflateError:
        return None
    if len(raw) != stride * height:
        return None
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, stride)
    filters = rows[:, 0]
    if not np.all(filters <= _FILTER_SUB):
        return None
    image = _undo_sub(rows[:, 1:])
    plain = filters == _FILTER_NONE
    if plain.any():
        image[plain] = rows[plain, 1:]
    return image


class _BadChunk(Exception):
    """Where and how a PNG's chunk layout breaks."""

    def __init__(self, pos: int, what: str) -> None:
        super().__init__(what)
        self.pos, self.what = pos, what


_IMAGE_KINDS = frozenset({b"IHDR", b"IDAT"})


def _chunks(data: bytes, checked: frozenset[bytes] | None = _IMAGE_KINDS
            ) -> Iterator[tuple[int, bytes, memoryview]]:
    """(offset, type, payload) of each chunk up to and with IEND, the CRC checked for the `checked` types
    (None: all); _BadChunk where a chunk runs past the end or fails its CRC."""
    view = memoryview(data)
    pos = len(PNG_SIGNATURE)
    while pos + 12 <= len(data):
        length, kind = _CHUNK_HEAD.unpack_from(data, pos)
        end = pos + 8 + length
        if end + 4 > len(data):
            raise _BadChunk(pos, f"the {kind.decode('latin-1')} chunk runs past the end of the file")
        if checked is None or kind in checked:
            (crc,) = struct.unpack_from(">I", data, end)
            if deflate.crc32(view[pos + 4 : end]) != crc:
                raise _BadChunk(pos, f"CRC mismatch in the {kind.decode('latin-1')} chunk")
        yield pos, kind, view[pos + 8 : end]
        if kind == b"IEND":
            return
        pos = end + 4


def _image_chunks(data: bytes) -> tuple[tuple[int, ...] | None, list[memoryview]]:
    """IHDR's fields and the IDAT payloads, their CRCs checked; (None, []) if the layout is off."""
    ihdr, idat = None, []
    try:
        for _pos, kind, payload in _chunks(data):
            if kind == b"IHDR":
                if ihdr is not None or len(payload) != _IHDR.size:
                    return None, []
                ihdr = _IHDR.unpack_from(payload)
            elif kind == b"IDAT":
                idat.append(payload)
            elif kind == b"IEND":
                return ihdr, idat
            elif ihdr is None:
                return None, []
    except _BadChunk:
        return None, []
    return None, []


def _undo_sub(diffs: np.ndarray) -> np.ndarray:
    """Undo the Sub filter for one byte per pixel: each row's running sum mod 256.

    The running sum is built by doubling: after the pass with step k every byte holds the sum of
    the 2k bytes ending at it. Each pass adds the whole image as one flat array (fast, vectorised)
    and then restores the first k bytes of every row, which took bytes from the row above.
    """
    height, width = diffs.shape
    src = np.array(diffs, dtype=np.uint8, order="C").reshape(-1)
    dst = np.empty_like(src)
    step = 1
    while step < width:
        np.add(src[step:], src[:-step], out=dst[step:])
        dst.reshape(height, width)[:, :step] = src.reshape(height, width)[:, :step]
        src, dst = dst, src
        step *= 2
    return src.reshape(height, width)
