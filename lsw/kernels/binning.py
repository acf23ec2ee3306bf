"""Tile intersection: one (tile, Gaussian) pair per tile a Gaussian's rect touches, 64-bit keys
``(tile_id << 32) | float_bits(z)`` (z > 0, so its IEEE bits sort like the float), radix sort restricted to the
bits in use, and per-tile [start, end) ranges into the sorted list.

Offsets come from an inclusive ``wp.utils.array_scan`` of the per-Gaussian tile counts on the device; the
total is the only value read back to the host per render call.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.types import RASTER_MODULE

_FLOAT_BITS = """
union { float f; int i; } u;
u.f = x;
return u.i;
"""


@wp.func_native(_FLOAT_BITS)
def float_bits(x: float) -> int:
    """IEEE-754 bits of a float32 as int32 (monotone in x for x >= 0)."""
    ...


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def finish_scan_kernel(ends: wp.array(dtype=int), n: int, status: wp.array(dtype=int)):
    """status[0] = total intersections = inclusive-scan[n-1] (so the count and flags come back in one copy)."""
    status[0] = ends[n - 1]


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def emit_keys_kernel(touched: wp.array(dtype=int), ends: wp.array(dtype=int), rect: wp.array(dtype=wp.vec4i),
                     pix: wp.array(dtype=wp.vec4), tiles_x: int,
                     keys: wp.array(dtype=wp.int64), values: wp.array(dtype=int)):
    i = wp.tid()
    n = touched[i]
    if n == 0:
        return
    k = ends[i] - n
    r = rect[i]
    zbits = wp.int64(float_bits(pix[i][3]))
    for ty in range(r[1], r[3] + 1):
        for tx in range(r[0], r[2] + 1):
            keys[k] = wp.lshift(wp.int64(ty * tiles_x + tx), wp.int64(32)) | zbits
            values[k] = i
            k += 1


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def tile_ranges_kernel(keys: wp.array(dtype=wp.int64), count: int, ranges: wp.array2d(dtype=int)):
    """ranges[tile] = [start, end) in the sorted intersection list (tiles without Gaussians keep [0, 0])."""
    i = wp.tid()
    tile = int(wp.rshift(keys[i], wp.int64(32)))
    if i == 0:
        ranges[tile, 0] = 0
    else:
        prev = int(wp.rshift(keys[i - 1], wp.int64(32)))
        if prev != tile:
            ranges[tile, 0] = i
            ranges[prev, 1] = i
    if i == count - 1:
        ranges[tile, 1] = count


def bits_for(n: int) -> int:
    """Number of bits needed to store values 0..n-1 (at least 1)."""
    return max(1, int(n - 1).bit_length())
