"""Per-pixel compositing, warp-staged (the default per-pixel path, ``Renderer(staged=True)``): forward and
adjoint with the per-pixel arithmetic and warp reductions of composite_pixel.py.

Warp-staged variants (the default): a warp loads 32 consecutive list entries at once (lane l loads entry
base + l: ids → pix, conic, 32 loads in flight instead of one dependent chain per entry) and then walks them
with register broadcasts (__shfl_sync). Finished lanes keep taking part in the broadcasts; the warp leaves
the list when all its lanes are done. On the CPU the "warp" is one thread and a batch is one entry.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.composite import (ALPHA_MAX, ALPHA_MIN, T_MIN, entry_grads, gaussian_power, pixel_of,
                                  unblend_entry)
from lsw.kernels.deterministic import fixed_add, fixed_value
from lsw.kernels.types import RASTER_MODULE
from lsw.kernels.warp_lanes import (lane_id, warp_all, warp_any, warp_bcast4, warp_bcast_int, warp_max, warp_sum3,
                                    warp_sum4, warp_width)


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_staged_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int), pix: wp.array(dtype=wp.vec4),
                            conic_o: wp.array(dtype=wp.vec4), colors: wp.array(dtype=wp.vec3),
                            width: int, height: int, tiles_x: int, background: wp.vec3,
                            out_color: wp.array2d(dtype=wp.vec3), out_depth: wp.array2d(dtype=float),
                            out_alpha: wp.array2d(dtype=float), T_final: wp.array2d(dtype=float),
                            last: wp.array2d(dtype=int), grad_color: wp.array2d(dtype=wp.vec3),
                            grad_depth: wp.array2d(dtype=float), grad_alpha: wp.array2d(dtype=float)):
    """As composite_kernel, warp-staged (launch with dim = tiles·256, block_dim 256)."""
    tid = wp.tid()
    tile, u, v = pixel_of(tid, tiles_x)
    inside = u < width and v < height
    start = ranges[tile, 0]
    end = ranges[tile, 1]
    ws = warp_width()
    lane = lane_id()
    fu = float(u)
    fv = float(v)
    T = float(1.0)
    C = wp.vec3(0.0)
    D = float(0.0)
    last_j = start
    done = int(1)
    if inside:
        done = 0
    base = start
    while base < end:
        if warp_all(done) != 0:
            break
        jl = base + lane
        gl = int(0)
        Pl = wp.vec4(0.0)
        Ql = wp.vec4(0.0)
        if jl < end:
            gl = ids[jl]
            Pl = pix[gl]
            Ql = conic_o[gl]
        nb = wp.min(ws, end - base)
        for k in range(nb):
            P = warp_bcast4(Pl, k)
            Q = warp_bcast4(Ql, k)
            g = warp_bcast_int(gl, k)
            if done != 0:
                continue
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
                done = 1
                continue
            w = alpha * T
            C += w * colors[g]
            D += w * P[3]
            T = T_next
            last_j = base + k + 1
        base += ws
    if inside:
        grad_color[v, u] = wp.vec3(0.0)
        grad_depth[v, u] = 0.0
        grad_alpha[v, u] = 0.0
        out_color[v, u] = C + T * background
        out_depth[v, u] = D
        out_alpha[v, u] = 1.0 - T
        T_final[v, u] = T
        last[v, u] = last_j


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_staged_adjoint_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int),
                                    pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4),
                                    colors: wp.array(dtype=wp.vec3), width: int, height: int, tiles_x: int,
                                    background: wp.vec3, T_final: wp.array2d(dtype=float),
                                    last: wp.array2d(dtype=int),
                                    d_color: wp.array2d(dtype=wp.vec3), d_depth: wp.array2d(dtype=float),
                                    d_alpha: wp.array2d(dtype=float),
                                    g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4),
                                    g_color: wp.array(dtype=wp.vec3), det: int, fixed: wp.array(dtype=wp.int64),
                                    flag: int):
    """As composite_adjoint_kernel, warp-staged (batches of 32 entries walked back to front). ``det``
    (lsw.kernels.deterministic): instead of float atomics into g_*, order-independent split fixed-point adds
    into ``fixed`` (10 slots per Gaussian, flag word ``flag``), moved into g_* by fixed_to_grads_kernel."""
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
    top = warp_max(stop)   # entries [start, top) are walked, in batches [top − nb, top)
    ws = warp_width()
    lane = lane_id()
    leader = lane == 0
    fu = float(u)
    fv = float(v)
    T = Tf
    S_C = Tf * background
    S_D = float(0.0)
    while top > start:
        jl = top - 1 - lane
        gl = int(0)
        Pl = wp.vec4(0.0)
        Ql = wp.vec4(0.0)
        if jl >= start:
            gl = ids[jl]
            Pl = pix[gl]
            Ql = conic_o[gl]
        nb = wp.min(ws, top - start)
        for k in range(nb):
            j = top - 1 - k
            P = warp_bcast4(Pl, k)
            Q = warp_bcast4(Ql, k)
            g = warp_bcast_int(gl, k)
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
            acc_pix = wp.vec3(0.0)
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
                if det != 0:
                    for q in range(4):
                        fixed_add(fixed, 10 * g + q, flag, acc_co[q])
                    for q in range(3):
                        fixed_add(fixed, 10 * g + 4 + q, flag, acc_pix[q])
                        fixed_add(fixed, 10 * g + 7 + q, flag, acc_c[q])
                else:
                    wp.atomic_add(g_conic_o, g, acc_co)
                    wp.atomic_add(g_pix, g, wp.vec4(acc_pix[0], acc_pix[1], 0.0, acc_pix[2]))
                    wp.atomic_add(g_color, g, acc_c)
        top -= nb


GRAD_SLOTS = 10   # fixed-point slots per Gaussian: conic_o (4), pix x, y, depth (3), colour (3)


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
