"""Per-pixel compositing (the default on CUDA), one list entry loaded at a time: forward and adjoint.

One thread per pixel, threads laid out tile-major (a CUDA block of 256 = one 16×16 tile, a warp = two rows of
it). Both kernels issue the next list entry's loads (ids[j±1] → pix, conic) before processing the current one.
(A gather of pix/conic/colour into sorted order was tried: it cost more than it saved at 1M Gaussians.)
The warp-staged variants in composite_staged.py (the default: ``Renderer(staged=True)``) load 32 entries
at once; these run with ``Renderer(tile_major=False, staged=False)``.

Adjoint: the per-pixel arithmetic is the same as ``composite.composite_tiles_adjoint_kernel``, but the loop over
the tile's list is kept uniform across the warp (it starts at the warp's largest last-contributor index; each
lane masks the entries it must skip), Gaussians that touch no lane of the warp are skipped with one vote, and
the others have their 10 gradient components summed across the warp with register shuffles before lane 0
issues one atomic per array (as gsplat does) — instead of three vector atomics per (pixel, Gaussian).
Both per-pixel adjoints run the same per-entry body (``composite.adjoint_entry``) and the same accumulation
(``add_warp_grads``): float atomics, or with ``det`` (lsw.kernels.deterministic, the ``run.deterministic``
mode) order-independent split fixed-point adds that ``fixed_to_grads_kernel`` moves into the gradients.

The warp intrinsics (warp_lanes.py) are native CUDA snippets guarded by ``__CUDA_ARCH__``: on the CPU every
thread is its own "warp", so the same kernels are exact there too and the CPU tests (``tile_major=False``)
cover them.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.composite import adjoint_entry, blend_entry, pixel_of
from lsw.kernels.deterministic import fixed_add, fixed_value
from lsw.kernels.types import RASTER_MODULE
from lsw.kernels.warp_lanes import lane_id, warp_any, warp_max, warp_sum3, warp_sum4

GRAD_SLOTS = 10   # fixed-point slots per Gaussian of the deterministic adjoint: conic_o (4), pix x, y, depth, colour (3)


@wp.func
def add_warp_grads(leader: bool, g: int, acc_co: wp.vec4, acc_pix: wp.vec3, acc_c: wp.vec3,
                   g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4), g_color: wp.array(dtype=wp.vec3),
                   det: int, fixed: wp.array(dtype=wp.int64), flag: int):
    """Sum one list entry's gradient contributions over the warp (every lane calls it: register shuffles) and
    let lane 0 add them to Gaussian ``g``: float atomics into g_* (det == 0), or order-independent split
    fixed-point adds into ``fixed`` (GRAD_SLOTS per Gaussian, flag word ``flag``; det != 0)."""
    co = warp_sum4(acc_co)
    px = warp_sum3(acc_pix)
    c = warp_sum3(acc_c)
    if leader:
        if det != 0:
            for q in range(4):
                fixed_add(fixed, GRAD_SLOTS * g + q, flag, co[q])
            for q in range(3):
                fixed_add(fixed, GRAD_SLOTS * g + 4 + q, flag, px[q])
                fixed_add(fixed, GRAD_SLOTS * g + 7 + q, flag, c[q])
        else:
            wp.atomic_add(g_conic_o, g, co)
            wp.atomic_add(g_pix, g, wp.vec4(px[0], px[1], 0.0, px[2]))
            wp.atomic_add(g_color, g, c)


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int), pix: wp.array(dtype=wp.vec4),
                     conic_o: wp.array(dtype=wp.vec4), colors: wp.array(dtype=wp.vec3),
                     width: int, height: int, tiles_x: int, background: wp.vec3,
                     out_color: wp.array2d(dtype=wp.vec3), out_depth: wp.array2d(dtype=float),
                     out_alpha: wp.array2d(dtype=float), T_final: wp.array2d(dtype=float),
                     last: wp.array2d(dtype=int), grad_color: wp.array2d(dtype=wp.vec3),
                     grad_depth: wp.array2d(dtype=float), grad_alpha: wp.array2d(dtype=float)):
    """Front to back over the tile's list (see composite.py for the rules). grad_*: the outputs' .grad arrays,
    zeroed here (they are stale from the previous call)."""
    tid = wp.tid()
    tile, u, v = pixel_of(tid, tiles_x)
    if u >= width or v >= height:
        return
    grad_color[v, u] = wp.vec3(0.0)
    grad_depth[v, u] = 0.0
    grad_alpha[v, u] = 0.0
    start = ranges[tile, 0]
    end = ranges[tile, 1]
    fu = float(u)
    fv = float(v)
    T = float(1.0)
    C = wp.vec3(0.0)
    D = float(0.0)
    last_j = start
    gn = int(0)
    Pn = wp.vec4(0.0)
    Qn = wp.vec4(0.0)
    if start < end:
        gn = ids[start]
        Pn = pix[gn]
        Qn = conic_o[gn]
    for j in range(start, end):
        g = gn
        P = Pn
        Q = Qn
        if j + 1 < end:   # prefetch the next entry
            gn = ids[j + 1]
            Pn = pix[gn]
            Qn = conic_o[gn]
        state, T, C, D = blend_entry(P, Q, colors, g, fu, fv, T, C, D)
        if state == 2:
            break
        if state == 1:
            last_j = j + 1
    out_color[v, u] = C + T * background
    out_depth[v, u] = D
    out_alpha[v, u] = 1.0 - T
    T_final[v, u] = T
    last[v, u] = last_j


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_adjoint_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int),
                             pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4),
                             colors: wp.array(dtype=wp.vec3), width: int, height: int, tiles_x: int,
                             background: wp.vec3, T_final: wp.array2d(dtype=float), last: wp.array2d(dtype=int),
                             d_color: wp.array2d(dtype=wp.vec3), d_depth: wp.array2d(dtype=float),
                             d_alpha: wp.array2d(dtype=float),
                             g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4),
                             g_color: wp.array(dtype=wp.vec3), det: int, fixed: wp.array(dtype=wp.int64),
                             flag: int):
    """Back to front from the saved T_final and last contributor: dL/d(mean2d, z) -> g_pix (x, y, -, z),
    dL/d(conic, opacity) -> g_conic_o, dL/dcolor -> g_color (one add per warp and Gaussian, add_warp_grads).
    Launch with dim = tiles·256 and block_dim 256: every warp is full; pixels outside the image take part
    with no contribution."""
    tid = wp.tid()
    tile, u, v = pixel_of(tid, tiles_x)
    inside = u < width and v < height
    start = ranges[tile, 0]
    stop = start
    gC = wp.vec3(0.0)
    gD = float(0.0)
    gA = float(0.0)
    Tf = float(1.0)
    if inside:
        stop = last[v, u]
        gC = d_color[v, u]
        gD = d_depth[v, u]
        gA = d_alpha[v, u]
        Tf = T_final[v, u]
    stop_w = warp_max(stop)
    leader = lane_id() == 0
    fu = float(u)
    fv = float(v)
    T = Tf
    S_C = Tf * background   # colour of everything behind the current Gaussian (incl. background)
    S_D = float(0.0)
    gn = int(0)
    Pn = wp.vec4(0.0)
    Qn = wp.vec4(0.0)
    if stop_w > start:
        gn = ids[stop_w - 1]
        Pn = pix[gn]
        Qn = conic_o[gn]
    for k in range(stop_w - start):
        j = stop_w - 1 - k
        g = gn
        P = Pn
        Q = Qn
        if j > start:   # prefetch the next entry (towards the front)
            gn = ids[j - 1]
            Pn = pix[gn]
            Qn = conic_o[gn]
        valid, T, S_C, S_D, acc_co, acc_pix, acc_c = adjoint_entry(P, Q, colors, g, j < stop, fu, fv, T, S_C, S_D,
                                                                    gC, gD, gA, Tf)
        if warp_any(valid) == 0:
            continue
        add_warp_grads(leader, g, acc_co, acc_pix, acc_c, g_pix, g_conic_o, g_color, det, fixed, flag)


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def fixed_to_grads_kernel(fixed: wp.array(dtype=wp.int64), flag: int, g_pix: wp.array(dtype=wp.vec4),
                          g_conic_o: wp.array(dtype=wp.vec4), g_color: wp.array(dtype=wp.vec3)):
    """g_* += the fixed-point sums of the deterministic adjoint (one thread per Gaussian); clears its slots
    (the flag word is cleared by deterministic.clear_flag_kernel after this kernel)."""
    g = wp.tid()
    b = GRAD_SLOTS * g
    g_conic_o[g] = g_conic_o[g] + wp.vec4(fixed_value(fixed, b, flag), fixed_value(fixed, b + 1, flag),
                                          fixed_value(fixed, b + 2, flag), fixed_value(fixed, b + 3, flag))
    g_pix[g] = g_pix[g] + wp.vec4(fixed_value(fixed, b + 4, flag), fixed_value(fixed, b + 5, flag), 0.0,
                                  fixed_value(fixed, b + 6, flag))
    g_color[g] = g_color[g] + wp.vec3(fixed_value(fixed, b + 7, flag), fixed_value(fixed, b + 8, flag),
                                      fixed_value(fixed, b + 9, flag))
    for k in range(2 * GRAD_SLOTS):
        fixed[2 * b + k] = wp.int64(0)
