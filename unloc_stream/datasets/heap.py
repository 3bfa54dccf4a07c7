"""Keep freed heap memory for reuse instead of handing it back to the kernel (glibc's malloc).

A converter's frame allocates and frees several megabyte-sized buffers (file bytes, inflated rows,
the image, its message). By default glibc serves such sizes from fresh mappings and returns freed
memory, so every frame faults its pages in again: about 2 µs a page here, a sixth of a decoder's
time. Served from the heap and kept there, the same pages are reused; the process then keeps its
peak size until it exits, which for a converter is the size it needed anyway.
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20
"""Allocations below this come from the heap (32 MiB: glibc's largest allowed value on 64-bit)."""
TRIM_THRESHOLD = 256 << 20
"""Free memory at the top of the heap up to this much is kept, not returned."""


def retain_freed_memory() -> bool:
    """Apply both settings to this process; False (nothing changed) where the C library is not glibc."""
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - present in glibc only (musl has a mallopt that does nothing)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
