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

The warp intrinsics (warp_lanes.py) are native CUDA snippets guarded by ``__CUDA_ARCH__``: on the CPU every
thread is its own "warp", so the same kernels are exact there too and the CPU tests (``tile_major=False``)
cover them.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.composite import (ALPHA_MAX, ALPHA_MIN, T_MIN, entry_grads, gaussian_power, pixel_of,
                                  unblend_entry)
from lsw.kernels.types import RASTER_MODULE
from lsw.kernels.warp_lanes import lane_id, warp_any, warp_max, warp_sum3, warp_sum4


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
        dx = fu - P[0]
        dy = fv - P[1]
        if wp.abs(dx) > P[2] or wp.abs(dy) > P[2]:
            continue
        power = gaussian_power(Q, dx, dy)
        if power > 0.0:
            continue
        alpha = wp.min(ALPHA_MAX, Q[3] * wp.exp(power))
        if alpha < ALPHA_MIN:
            continue
        T_next = T * (1.0 - alpha)
        if T_next < T_MIN:
            break
        w = alpha * T
        C += w * colors[g]
        D += w * P[3]
        T = T_next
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
                             g_color: wp.array(dtype=wp.vec3)):
    """Back to front from the saved T_final and last contributor: dL/d(mean2d, z) -> g_pix (x, y, -, z),
    dL/d(conic, opacity) -> g_conic_o, dL/dcolor -> g_color (one atomic per warp and Gaussian). Launch with
    dim = tiles·256 and block_dim 256: every warp is full; pixels outside the image take part with no
    contribution."""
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
        dx = fu - P[0]
        dy = fv - P[1]
        power = gaussian_power(Q, dx, dy)
        G = wp.exp(wp.min(power, 0.0))
        a0 = Q[3] * G
        alpha = wp.min(ALPHA_MAX, a0)
        valid = (j < stop and wp.abs(dx) <= P[2] and wp.abs(dy) <= P[2] and power <= 0.0
                 and alpha >= ALPHA_MIN)
        if warp_any(int(valid)) == 0:
            continue
        acc_co = wp.vec4(0.0)
        acc_pix = wp.vec3(0.0)   # (d mean_x, d mean_y, d z)
        acc_c = wp.vec3(0.0)
        if valid:
            T, S_C, S_D, w, dL_dalpha = unblend_entry(colors[g], P[3], alpha, T, S_C, S_D, gC, gD, gA, Tf)
            acc_c = w * gC
            acc_co, d_mean = entry_grads(Q, dx, dy, G, a0, dL_dalpha)
            acc_pix = wp.vec3(d_mean[0], d_mean[1], w * gD)
        acc_co = warp_sum4(acc_co)
        acc_pix = warp_sum3(acc_pix)
        acc_c = warp_sum3(acc_c)
        if leader:
            wp.atomic_add(g_conic_o, g, acc_co)
            wp.atomic_add(g_pix, g, wp.vec4(acc_pix[0], acc_pix[1], 0.0, acc_pix[2]))
            wp.atomic_add(g_color, g, acc_c)
