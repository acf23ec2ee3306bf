"""Host heap statistics and release (glibc), for long runs.

A long run keeps a growing map on the host (finished submaps' Gaussians, keyframe images for loop
closure) and frees large temporaries all the time (decoded frames, render read-backs, checkpoint
buffers). glibc keeps freed heap pages in its arenas, so the process's resident size drifts above its
live allocations in proportion to the heap (measured, tiny 5000-frame run: live heap beyond the map flat,
RSS beyond the map +8 MiB per 1000 frames). ``release_free_heap`` hands those pages back to the OS
(``malloc_trim(0)``); the frame loop (``lsw.slam.runner``) calls it when a submap was finished and every
``TRIM_EVERY`` frames. ``heap_stats`` reads ``mallinfo2`` (live and free heap bytes). Elsewhere than glibc
(macOS, Windows, musl) both do nothing / return None.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

TRIM_EVERY = 100       # frames

_LIBC = None


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]


def _libc():
    global _LIBC
    if _LIBC is None:
        _LIBC = False
        if sys.platform.startswith("linux"):
            try:
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                lib.malloc_trim.argtypes, lib.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
                _LIBC = lib
            except (OSError, AttributeError):
                _LIBC = False
    return _LIBC or None


def release_free_heap() -> bool:
    """Return the heap's free pages to the OS (glibc ``malloc_trim(0)``); True if memory was released."""
    lib = _libc()
    return bool(lib.malloc_trim(0)) if lib is not None else False


def heap_stats() -> dict | None:
    """{"in_use_bytes", "free_bytes", "mmap_bytes"} of the glibc heap (``mallinfo2``; None elsewhere or
    with a glibc older than 2.33)."""
    lib = _libc()
    fn = getattr(lib, "mallinfo2", None) if lib is not None else None
    if fn is None:
        return None
    fn.restype = _MallInfo2
    m = fn()
    return {"in_use_bytes": int(m.uordblks) + int(m.hblkhd), "free_bytes": int(m.fordblks),
            "mmap_bytes": int(m.hblkhd)}
