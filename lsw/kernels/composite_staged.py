"""Per-pixel compositing, warp-staged (the default per-pixel path, ``Renderer(staged=True)``): forward and
adjoint with the per-entry bodies of composite.py (``blend_entry``, ``adjoint_entry``) and the warp reduction
and accumulation of composite_pixel.py (``add_warp_grads``: float atomics or, with ``det``, the deterministic
mode's fixed-point sums); only the order in which list entries are loaded differs.

Warp-staged variants (the default): a warp loads 32 consecutive list entries at once (lane l loads entry
base + l: ids → pix, conic, 32 loads in flight instead of one dependent chain per entry) and then walks them
with register broadcasts (__shfl_sync). Finished lanes keep taking part in the broadcasts; the warp leaves
the list when all its lanes are done. On the CPU the "warp" is one thread and a batch is one entry.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.composite import adjoint_entry, blend_entry, pixel_of
from lsw.kernels.composite_pixel import add_warp_grads
from lsw.kernels.types import RASTER_MODULE
from lsw.kernels.warp_lanes import lane_id, warp_all, warp_any, warp_bcast4, warp_bcast_int, warp_max, warp_width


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
            state, T, C, D = blend_entry(P, Q, colors, g, fu, fv, T, C, D)
            if state == 2:
                done = 1
            elif state == 1:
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
    """As composite_adjoint_kernel, warp-staged (batches of 32 entries walked back to front); ``det``,
    ``fixed``, ``flag`` as add_warp_grads."""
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
            valid, T, S_C, S_D, acc_co, acc_pix, acc_c = adjoint_entry(P, Q, colors, g, j < stop, fu, fv, T, S_C,
                                                                        S_D, gC, gD, gA, Tf)
            if warp_any(valid) == 0:
                continue
            add_warp_grads(leader, g, acc_co, acc_pix, acc_c, g_pix, g_conic_o, g_color, det, fixed, flag)
        top -= nb
