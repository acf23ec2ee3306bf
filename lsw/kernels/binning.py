"""Tile intersection: one (tile, Gaussian) pair per tile of a Gaussian's rect that its α ≥ 1/255 ellipse
reaches (exact, conservative test ``tile_hit``: culling changes no pixel), 64-bit keys
``(tile_id << 32) | float_bits(z)`` (z > 0, so its IEEE bits sort like the float) or, for long lists, 32-bit
keys ``(tile_id << rank_bits) | depth_rank`` (same order), radix sort restricted to the bits in use, and
per-tile [start, end) ranges into the sorted list by binary search.

Offsets come from an inclusive ``wp.utils.array_scan`` of the per-Gaussian tile counts on the device; the
total is the only value read back to the host per render call (none in the fixed-capacity mode, where unused
slots get sentinel keys that sort after every tile).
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


STATUS_OVERFLOW = 7   # status slot: 1 if the intersections did not fit the fixed capacity


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def finish_scan_kernel(ends: wp.array(dtype=int), n: int, capacity: int, status: wp.array(dtype=int)):
    """status[0] = total intersections = inclusive-scan[n-1] (so the count and flags come back in one copy);
    status[7] = 1 if it exceeds ``capacity`` (fixed-capacity mode; pass a huge value otherwise)."""
    total = ends[n - 1]
    status[0] = total
    if total > capacity:
        status[STATUS_OVERFLOW] = 1


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def fill_sentinel_kernel(status: wp.array(dtype=int), sentinel: wp.int64, keys: wp.array(dtype=wp.int64),
                         values: wp.array(dtype=int)):
    """Fixed-capacity mode: slots [total, capacity) of the key list get the sentinel key (tile = n_tiles, so
    they sort last and fall in no tile's range); launched over the capacity, total read on the device."""
    i = wp.tid()
    if i >= status[0]:
        keys[i] = sentinel
        values[i] = 0


ALPHA_MIN = 1.0 / 255.0   # as composite.ALPHA_MIN (α below it is skipped)
BOX_MARGIN = 0.01         # px; the square-box bounds of the tile test are widened by this against rounding


@wp.func
def alpha_level(o: float):
    """Level k such that α = min(0.99, o·exp(−½ dᵀQd)) ≥ 1/255 implies dᵀQd ≤ k: 2·ln(255·o), plus a 0.1
    margin so the test stays conservative under float rounding (call only for o ≥ 1/255)."""
    return 2.0 * wp.log(o / ALPHA_MIN) + 0.1


@wp.func
def edge_min(A: float, B: float, C: float, a: float, lo: float, hi: float):
    """min over t in [lo, hi] of A·a² + 2B·a·t + C·t² (C > 0)."""
    t = wp.clamp(-B * a / C, lo, hi)
    return A * a * a + 2.0 * B * a * t + C * t * t


@wp.func
def tile_hit(P: wp.vec4, Q: wp.vec4, kq: float, u0: float, u1: float, v0: float, v1: float):
    """Can a pixel centre (u, v) in [u0, u1]×[v0, v1] pass the compositing tests of the Gaussian with
    P = (mean_x, mean_y, r, z), Q = (A, B, C, o): |u − mean_x| ≤ r, |v − mean_y| ≤ r and dᵀQd ≤ kq?
    Exact minimum of the (convex) quadratic form over the rectangle ∩ box, so the tile list drops only tiles
    where no pixel can receive α ≥ 1/255 — per-pixel results are unchanged."""
    x0 = wp.max(u0 - P[0], -P[2] - BOX_MARGIN)
    x1 = wp.min(u1 - P[0], P[2] + BOX_MARGIN)
    y0 = wp.max(v0 - P[1], -P[2] - BOX_MARGIN)
    y1 = wp.min(v1 - P[1], P[2] + BOX_MARGIN)
    if x0 > x1 or y0 > y1:
        return False
    if x0 <= 0.0 and x1 >= 0.0 and y0 <= 0.0 and y1 >= 0.0:
        return True
    A = Q[0]
    B = Q[1]
    C = Q[2]
    m = wp.min(wp.min(edge_min(A, B, C, x0, y0, y1), edge_min(A, B, C, x1, y0, y1)),
               wp.min(edge_min(C, B, A, y0, x0, x1), edge_min(C, B, A, y1, x0, x1)))
    return m <= kq


@wp.func
def count_tiles(P: wp.vec4, Q: wp.vec4, r: wp.vec4i, tile: int):
    """Number of tiles of the rect r = (tx0, ty0, tx1, ty1) that pass tile_hit."""
    kq = alpha_level(Q[3])
    n = int(0)
    for ty in range(r[1], r[3] + 1):
        for tx in range(r[0], r[2] + 1):
            if tile_hit(P, Q, kq, float(tx * tile), float(tx * tile + tile - 1), float(ty * tile),
                        float(ty * tile + tile - 1)):
                n += 1
    return n


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def emit_keys_kernel(touched: wp.array(dtype=int), ends: wp.array(dtype=int), rect: wp.array(dtype=wp.vec4i),
                     pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4), tiles_x: int, tile: int,
                     sentinel: wp.int64, capacity: int, keys: wp.array(dtype=wp.int64), values: wp.array(dtype=int)):
    """Keys of Gaussian i (one per tile of its rect passing tile_hit, as counted by the projection) go to slots
    [ends[i] − touched[i], ends[i]); slots this kernel does not fill (a rounding difference between the two
    kernels' tests) get the sentinel key (tile = n_tiles: sorts last, in no tile's range). Slots ≥ capacity
    are dropped (fixed-capacity mode only, where the overflow is flagged in status)."""
    i = wp.tid()
    n = touched[i]
    if n == 0:
        return
    k = ends[i] - n
    k_end = wp.min(ends[i], capacity)
    if k >= k_end:
        return
    r = rect[i]
    P = pix[i]
    Q = conic_o[i]
    kq = alpha_level(Q[3])
    zbits = wp.int64(float_bits(P[3]))
    for ty in range(r[1], r[3] + 1):
        for tx in range(r[0], r[2] + 1):
            if k < k_end:
                if tile_hit(P, Q, kq, float(tx * tile), float(tx * tile + tile - 1), float(ty * tile),
                            float(ty * tile + tile - 1)):
                    keys[k] = wp.lshift(wp.int64(ty * tiles_x + tx), wp.int64(32)) | zbits
                    values[k] = i
                    k += 1
    while k < k_end:
        keys[k] = sentinel
        values[k] = i
        k += 1


@wp.func
def first_key_of_tile(keys: wp.array(dtype=wp.int64), count: int, tile: int):
    """Smallest i in [0, count] with tile_of(keys[i]) >= tile (keys sorted ascending; binary search)."""
    lo = int(0)
    hi = count
    while lo < hi:
        mid = (lo + hi) / 2
        if int(wp.rshift(keys[mid], wp.int64(32))) < tile:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def tile_ranges_kernel(keys: wp.array(dtype=wp.int64), count: int, ranges: wp.array2d(dtype=int)):
    """One thread per tile: ranges[tile] = [start, end) in the sorted intersection list (empty tiles get an
    empty range), by binary search — so no zero-fill is needed and the launch size does not depend on count."""
    tile = wp.tid()
    ranges[tile, 0] = first_key_of_tile(keys, count, tile)
    ranges[tile, 1] = first_key_of_tile(keys, count, tile + 1)


def bits_for(n: int) -> int:
    """Number of bits needed to store values 0..n-1 (at least 1)."""
    return max(1, int(n - 1).bit_length())


# ------------------------------------------------------------------------------------------------------------
# 32-bit keys (used when they fit and the list is long): the depth part of the key is the Gaussian's rank in a
# stable depth sort of the N Gaussians instead of its 32 float bits, so key = tile << rank_bits | rank fits in
# 31 bits and the long sort moves 8 instead of 12 bytes per entry in fewer passes. Same order as the 64-bit
# keys: ranks follow the float order and ties keep Gaussian-index order in both (stable radix sorts).

@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def rank_kernel(order: wp.array(dtype=int), rank: wp.array(dtype=int)):
    """rank[order[k]] = k: position of each Gaussian in the depth-sorted order."""
    k = wp.tid()
    rank[order[k]] = k


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def emit_keys32_kernel(touched: wp.array(dtype=int), ends: wp.array(dtype=int), rect: wp.array(dtype=wp.vec4i),
                       pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4), rank: wp.array(dtype=int),
                       tiles_x: int, tile: int, rank_bits: int, sentinel: int, capacity: int,
                       keys: wp.array(dtype=int), values: wp.array(dtype=int)):
    """As emit_keys_kernel with 32-bit keys (tile << rank_bits) | rank[i]."""
    i = wp.tid()
    n = touched[i]
    if n == 0:
        return
    k = ends[i] - n
    k_end = wp.min(ends[i], capacity)
    if k >= k_end:
        return
    r = rect[i]
    P = pix[i]
    Q = conic_o[i]
    kq = alpha_level(Q[3])
    ri = rank[i]
    for ty in range(r[1], r[3] + 1):
        for tx in range(r[0], r[2] + 1):
            if k < k_end:
                if tile_hit(P, Q, kq, float(tx * tile), float(tx * tile + tile - 1), float(ty * tile),
                            float(ty * tile + tile - 1)):
                    keys[k] = wp.lshift(ty * tiles_x + tx, rank_bits) | ri
                    values[k] = i
                    k += 1
    while k < k_end:
        keys[k] = sentinel
        values[k] = i
        k += 1


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def fill_sentinel32_kernel(status: wp.array(dtype=int), sentinel: int, keys: wp.array(dtype=int),
                           values: wp.array(dtype=int)):
    """As fill_sentinel_kernel, 32-bit keys."""
    i = wp.tid()
    if i >= status[0]:
        keys[i] = sentinel
        values[i] = 0


@wp.func
def first_key32_of_tile(keys: wp.array(dtype=int), count: int, rank_bits: int, tile: int):
    lo = int(0)
    hi = count
    while lo < hi:
        mid = (lo + hi) / 2
        if wp.rshift(keys[mid], rank_bits) < tile:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def tile_ranges32_kernel(keys: wp.array(dtype=int), count: int, rank_bits: int, ranges: wp.array2d(dtype=int)):
    """As tile_ranges_kernel, 32-bit keys."""
    tile = wp.tid()
    ranges[tile, 0] = first_key32_of_tile(keys, count, rank_bits, tile)
    ranges[tile, 1] = first_key32_of_tile(keys, count, rank_bits, tile + 1)
