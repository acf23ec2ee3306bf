"""Front-to-back alpha compositing over each tile's depth-sorted Gaussians: the rules, shared helpers, and the
tile-major kernels (forward + adjoint; the default on CPU). The per-pixel kernels (default on CUDA) are in
composite_staged.py (warp-staged, the default) and composite_pixel.py; all give the same per-pixel results.

Per-pixel threads are laid out tile-major (256 consecutive threads = one 16×16 tile) so a CUDA block of 256
shares one tile's list (``pixel_of``). Pixel (u, v) has its centre at image coordinates (u, v). A Gaussian
contributes to a pixel only if |u − mean_x| ≤ r and |v − mean_y| ≤ r (r = its 3σ radius);
α = min(0.99, o·exp(−½ dᵀ Q d)); α < 1/255 is skipped; a Gaussian that would take the transmittance T below
1e-4 is not composited and ends the pixel.
Outputs: color = Σ T_i α_i c_i + T_final·background, depth = Σ T_i α_i z_i, alpha = 1 − T_final (= Σ T_i α_i).
The arithmetic every kernel shares is here as ``wp.func``: ``gaussian_power``, the adjoint step of one
(pixel, Gaussian) ``unblend_entry`` (per-pixel kernels) and its conic / mean gradients ``entry_grads`` (all),
and the per-entry bodies of the per-pixel kernels, ``blend_entry`` (forward) and ``adjoint_entry`` (adjoint),
which composite_pixel.py and composite_staged.py walk in their own load orders.
"""
from __future__ import annotations

import warp as wp

from lsw.kernels.types import RASTER_MODULE

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1.0e-4
TILE = 16
TILE_PIXELS = TILE * TILE


@wp.func
def pixel_of(tid: int, tiles_x: int):
    tile = tid / TILE_PIXELS
    local = tid - tile * TILE_PIXELS
    ty = tile / tiles_x
    tx = tile - ty * tiles_x
    return tile, tx * TILE + local % TILE, ty * TILE + local / TILE


@wp.func
def tile_box(tile: int, tiles_x: int, width: int, height: int):
    """Pixel box [u0, u1] × [v0, v1] (inclusive, clipped to the image) of tile ``tile``."""
    ty = tile / tiles_x
    tx = tile - ty * tiles_x
    u0 = tx * TILE
    v0 = ty * TILE
    return u0, v0, wp.min(u0 + TILE, width) - 1, wp.min(v0 + TILE, height) - 1


@wp.func
def gaussian_power(Q: wp.vec4, dx: float, dy: float):
    """−½ dᵀ Q d of the offset d = (dx, dy) from the mean, conic Q = (A, B, C, opacity)."""
    return -0.5 * (Q[0] * dx * dx + Q[2] * dy * dy) - Q[1] * dx * dy


@wp.func
def unblend_entry(c: wp.vec3, z: float, alpha: float, T: float, S_C: wp.vec3, S_D: float, gC: wp.vec3,
                  gD: float, gA: float, Tf: float):
    """One back-to-front step of a per-pixel adjoint: the Gaussian (colour c, depth z, α) in front of what
    has been walked so far (S_C, S_D: colour and depth composited behind it, background included in S_C; T:
    the transmittance behind it), output gradients gC, gD, gA and the final transmittance Tf. Returns T in
    front of it, S_C and S_D with it included, its weight w = α·T and dL/dα."""
    one_m = 1.0 - alpha
    T = T / one_m
    w = alpha * T
    dL_dalpha = wp.dot(gC, c * T - S_C / one_m) + gD * (z * T - S_D / one_m) + gA * Tf / one_m
    return T, S_C + w * c, S_D + w * z, w, dL_dalpha


@wp.func
def entry_grads(Q: wp.vec4, dx: float, dy: float, G: float, a0: float, dL_dalpha: float):
    """The adjoint of α = min(ALPHA_MAX, o·G), G = exp(gaussian_power(Q, dx, dy)), for one (pixel, Gaussian)
    with α = min(ALPHA_MAX, a0), a0 = o·G: dL/d(A, B, C, o) and dL/d(mean_x, mean_y) from dL/dα (zero where
    α is clamped at ALPHA_MAX). The same arithmetic in every compositing adjoint."""
    if a0 > ALPHA_MAX:
        return wp.vec4(0.0), wp.vec2(0.0)
    g_pow = a0 * dL_dalpha
    return (wp.vec4(-0.5 * g_pow * dx * dx, -g_pow * dx * dy, -0.5 * g_pow * dy * dy, G * dL_dalpha),
            wp.vec2(g_pow * (Q[0] * dx + Q[1] * dy), g_pow * (Q[1] * dx + Q[2] * dy)))



@wp.func
def blend_entry(P: wp.vec4, Q: wp.vec4, colors: wp.array(dtype=wp.vec3), g: int, fu: float, fv: float, T: float,
                C: wp.vec3, D: float):
    """One front-to-back step of a per-pixel forward: Gaussian ``g`` (pix P = (x, y, radius, z), conic Q) over
    pixel (fu, fv) with transmittance T, colour C and depth D composited so far. Returns (state, T, C, D):
    state 0 = no contribution (outside the box, power > 0 or α < 1/255), 1 = composited, 2 = it would take T
    below T_MIN: not composited, the pixel is finished."""
    dx = fu - P[0]
    dy = fv - P[1]
    if wp.abs(dx) > P[2] or wp.abs(dy) > P[2]:
        return 0, T, C, D
    power = gaussian_power(Q, dx, dy)
    if power > 0.0:
        return 0, T, C, D
    alpha = wp.min(ALPHA_MAX, Q[3] * wp.exp(power))
    if alpha < ALPHA_MIN:
        return 0, T, C, D
    T_next = T * (1.0 - alpha)
    if T_next < T_MIN:
        return 2, T, C, D
    w = alpha * T
    return 1, T_next, C + w * colors[g], D + w * P[3]


@wp.func
def adjoint_entry(P: wp.vec4, Q: wp.vec4, colors: wp.array(dtype=wp.vec3), g: int, in_list: bool, fu: float,
                  fv: float, T: float, S_C: wp.vec3, S_D: float, gC: wp.vec3, gD: float, gA: float, Tf: float):
    """One back-to-front step of a per-pixel adjoint for Gaussian ``g`` over pixel (fu, fv) (``in_list``: the
    entry is before the pixel's last contributor; state T, S_C, S_D and output gradients as unblend_entry).
    Returns (valid, T, S_C, S_D, d conic_o (4), d (mean_x, mean_y, z) (3), d colour (3)): valid = 0 and zero
    gradients, state unchanged, where the entry did not contribute to the pixel."""
    dx = fu - P[0]
    dy = fv - P[1]
    power = gaussian_power(Q, dx, dy)
    G = wp.exp(wp.min(power, 0.0))
    a0 = Q[3] * G
    alpha = wp.min(ALPHA_MAX, a0)
    valid = in_list and wp.abs(dx) <= P[2] and wp.abs(dy) <= P[2] and power <= 0.0 and alpha >= ALPHA_MIN
    T_out = T
    S_C_out = S_C
    S_D_out = S_D
    acc_co = wp.vec4(0.0)
    acc_pix = wp.vec3(0.0)
    acc_c = wp.vec3(0.0)
    if valid:
        T_out, S_C_out, S_D_out, w, dL_dalpha = unblend_entry(colors[g], P[3], alpha, T, S_C, S_D, gC, gD, gA,
                                                              Tf)
        acc_c = w * gC
        acc_co, d_mean = entry_grads(Q, dx, dy, G, a0, dL_dalpha)
        acc_pix = wp.vec3(d_mean[0], d_mean[1], w * gD)
    return int(valid), T_out, S_C_out, S_D_out, acc_co, acc_pix, acc_c

# ------------------------------------------------------------------------------------------------------------
# CPU variants: Warp runs a CPU kernel on one thread, so instead of every pixel scanning its whole tile list,
# one thread per tile walks the list once and touches only the pixels inside each Gaussian's box. The
# per-pixel order of operations is that of composite_pixel.py, so results are identical to the per-pixel kernels.

@wp.func
def tile_rows(P: wp.vec4, Q: wp.vec4, v0: int, v1: int):
    """Rows [by0, by1] of the tile that can hold a pixel passing both the box test and α ≥ 1/255, the level k
    of the conservative ellipse dᵀQd ≤ k (its true level 2·ln(255·o) plus a 0.1 margin) that holds every such
    pixel, and the row-span coefficients S = (B/A, k/A, det/A²) of row_span. by1 < by0 if no row can.
    The ellipse bounds are rounded inwards (a pixel centre inside the true ellipse is ≥ 0.008 px inside the
    margined one for A ≤ 1/LOW_PASS, far above float rounding), the box bounds outwards; the exact tests are
    still applied per pixel."""
    o = Q[3]
    if o < ALPHA_MIN:   # α ≤ o < 1/255 everywhere
        return 1, 0, 0.0, wp.vec3(0.0)
    k = 2.0 * wp.log(o / ALPHA_MIN) + 0.1
    inv_a = 1.0 / Q[0]
    det = Q[0] * Q[2] - Q[1] * Q[1]
    ey = wp.sqrt(k * Q[0] / det)
    by0 = int(wp.max(float(v0), wp.max(wp.floor(P[1] - P[2]), wp.ceil(P[1] - ey))))
    by1 = int(wp.min(float(v1), wp.min(wp.ceil(P[1] + P[2]), wp.floor(P[1] + ey))))
    return by0, by1, k, wp.vec3(Q[1] * inv_a, k * inv_a, det * inv_a * inv_a)


@wp.func
def row_span(P: wp.vec4, S: wp.vec3, dy: float, u0: int, u1: int):
    """Columns [bx0, bx1] of row dy (relative to the mean) inside the k-ellipse (rounded inwards) and the box
    (rounded outwards); S from tile_rows. The ellipse row is centred at −(B/A)·dy, half-width
    sqrt(k/A − (det/A²)·dy²)."""
    h2 = S[1] - S[2] * dy * dy
    if h2 < 0.0:
        return 1, 0
    h = wp.sqrt(h2)
    c = P[0] - S[0] * dy
    bx0 = int(wp.max(float(u0), wp.max(wp.floor(P[0] - P[2]), wp.ceil(c - h))))
    bx1 = int(wp.min(float(u1), wp.min(wp.ceil(P[0] + P[2]), wp.floor(c + h))))
    return bx0, bx1


# The kernels get exp(power) without one exp per pixel: power(x, y) = −½(A x² + 2B x y + C y²) is
# quadratic, so G = exp(power), E = G(x + 1, y) / G(x, y) and F = G(x, y + 1) / G(x, y) step by products:
#   x + 1: G·E, E·e^(−A), F·e^(−B);   x − 1: E·e^(A), G/E, F·e^(B);   y + 1: G·F, F·e^(−C), E·e^(−B).
# A walker W = (G, E, F) (float64: the few dozen products of a tile lose nothing against expf) follows the
# first column of each row; it is started with exps at the first pixel of a row (again after an empty row),
# so it only visits points near the ellipse and stays far from float64 over/underflow.

@wp.func
def walk_start(P: wp.vec4, Q: wp.vec4, u: int, v: int):
    """Walker (G, E, F) at pixel (u, v)."""
    half = wp.float64(0.5)
    A = wp.float64(Q[0])
    B = wp.float64(Q[1])
    C = wp.float64(Q[2])
    x = wp.float64(u) - wp.float64(P[0])
    y = wp.float64(v) - wp.float64(P[1])
    G = wp.exp(-half * (A * x * x + wp.float64(2.0) * B * x * y + C * y * y))
    return wp.vec3d(G, wp.exp(-A * (x + half) - B * y), wp.exp(-C * (y + half) - B * x))


@wp.func
def walk_row(P: wp.vec4, Q: wp.vec4, S: wp.vec3, K: wp.vec3d, W: wp.vec3d, us: int, v: int, u0: int, u1: int):
    """Columns [bx0, bx1] of row v (row_span; empty if the row fails the box test) and the walker moved
    there: returns bx0, bx1, W at (bx0, v), us = bx0 (−1 after an empty row: restart). On entry W is at
    (us, v − 1) unless us < 0. K = (e^(−A), e^(−B), e^(−C))."""
    G = W[0]
    E = W[1]
    F = W[2]
    if us >= 0:   # down one row
        G = G * F
        F = F * K[2]
        E = E * K[1]
    dy = float(v) - P[1]
    bx0 = int(1)
    bx1 = int(0)
    if wp.abs(dy) <= P[2]:
        bx0, bx1 = row_span(P, S, dy, u0, u1)
    if bx1 < bx0:
        return bx0, bx1, W, -1
    if us < 0:
        return bx0, bx1, walk_start(P, Q, bx0, v), bx0
    while us < bx0:
        G = G * E
        E = E * K[0]
        F = F * K[1]
        us += 1
    while us > bx0:
        E = E / K[0]
        G = G / E
        F = F / K[1]
        us -= 1
    return bx0, bx1, wp.vec3d(G, E, F), bx0


@wp.func
def walk_factors(Q: wp.vec4):
    """K = (e^(−A), e^(−B), e^(−C)) of walk_row."""
    return wp.vec3d(wp.exp(-wp.float64(Q[0])), wp.exp(-wp.float64(Q[1])), wp.exp(-wp.float64(Q[2])))


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_tiles_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int), pix: wp.array(dtype=wp.vec4),
                           conic_o: wp.array(dtype=wp.vec4), colors: wp.array(dtype=wp.vec3),
                           width: int, height: int, tiles_x: int, background: wp.vec3,
                           out_color: wp.array2d(dtype=wp.vec3), out_depth: wp.array2d(dtype=float),
                           out_alpha: wp.array2d(dtype=float), T_final: wp.array2d(dtype=float),
                           last: wp.array2d(dtype=int), grad_color: wp.array2d(dtype=wp.vec3),
                           grad_depth: wp.array2d(dtype=float), grad_alpha: wp.array2d(dtype=float),
                           tile_stride: int, tile_offset: int):
    """Thread t handles tile t·tile_stride + tile_offset (the CPU splits the tiles over a few host threads).
    A finished pixel (the next Gaussian would take T below T_MIN) keeps −T in T_final until the last pass."""
    tile = wp.tid() * tile_stride + tile_offset
    u0, v0, u1, v1 = tile_box(tile, tiles_x, width, height)
    start = ranges[tile, 0]
    end = ranges[tile, 1]
    for v in range(v0, v1 + 1):
        for u in range(u0, u1 + 1):
            out_color[v, u] = wp.vec3(0.0)
            out_depth[v, u] = 0.0
            T_final[v, u] = 1.0
            last[v, u] = start
            grad_color[v, u] = wp.vec3(0.0)
            grad_depth[v, u] = 0.0
            grad_alpha[v, u] = 0.0
    active = (u1 - u0 + 1) * (v1 - v0 + 1)
    for j in range(start, end):
        g = ids[j]
        P = pix[g]
        Q = conic_o[g]
        c = colors[g]
        by0, by1, kq, S = tile_rows(P, Q, v0, v1)
        pmin = -0.5 * kq   # below the (margined) level of α = 1/255
        K = walk_factors(Q)
        W = wp.vec3d()
        us = int(-1)
        for v in range(by0, by1 + 1):
            bx0, bx1, W, us = walk_row(P, Q, S, K, W, us, v, u0, u1)
            if bx1 < bx0:
                continue
            dy = float(v) - P[1]
            p0 = -0.5 * Q[2] * dy * dy   # power = p0 + dx·(p1 − ½A·dx), row terms hoisted
            p1 = -Q[1] * dy
            hA = 0.5 * Q[0]
            Gd = W[0]   # exp(power) along the row: Gd·Ed, Ed·e^(−A)
            Ed = W[1]
            for u in range(bx0, bx1 + 1):
                G = float(Gd)   # = exp(power) of this pixel
                Gd = Gd * Ed
                Ed = Ed * K[0]
                T = T_final[v, u]
                if T < 0.0:   # finished
                    continue
                dx = float(u) - P[0]
                if wp.abs(dx) > P[2]:
                    continue
                power = p0 + dx * (p1 - hA * dx)
                if power > 0.0 or power < pmin:   # power < pmin ⇒ α < 1/255
                    continue
                alpha = wp.min(ALPHA_MAX, Q[3] * G)
                if alpha < ALPHA_MIN:
                    continue
                T_next = T * (1.0 - alpha)
                if T_next < T_MIN:
                    T_final[v, u] = -T
                    active -= 1
                    continue
                w = alpha * T
                out_color[v, u] = out_color[v, u] + w * c
                out_depth[v, u] = out_depth[v, u] + w * P[3]
                T_final[v, u] = T_next
                last[v, u] = j + 1
        if active == 0:
            break
    for v in range(v0, v1 + 1):
        for u in range(u0, u1 + 1):
            T = wp.abs(T_final[v, u])
            T_final[v, u] = T
            out_color[v, u] = out_color[v, u] + T * background
            out_alpha[v, u] = 1.0 - T


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def composite_tiles_adjoint_kernel(ranges: wp.array2d(dtype=int), ids: wp.array(dtype=int),
                                   pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4),
                                   colors: wp.array(dtype=wp.vec3), width: int, height: int, tiles_x: int,
                                   background: wp.vec3, T_final: wp.array2d(dtype=float),
                                   last: wp.array2d(dtype=int),
                                   d_color: wp.array2d(dtype=wp.vec3), d_depth: wp.array2d(dtype=float),
                                   d_alpha: wp.array2d(dtype=float),
                                   state: wp.array2d(dtype=wp.vec2), grad_in: wp.array2d(dtype=wp.vec4),
                                   g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4),
                                   g_color: wp.array(dtype=wp.vec3), tile_stride: int, tile_offset: int):
    """Tile-major adjoint (CPU). Per-pixel scratch: grad_in = (dL/dcolor, dL/ddepth) and state = (T, B),
    B = grad_in · (colour, depth) accumulated behind (background included) − dL/dalpha · T_final: then
    dL/dα_i = T_i·(grad_in · (c_i, z_i)) − B/(1 − α_i), and B += w_i·(grad_in · (c_i, z_i)). Thread t handles tile
    t·tile_stride + tile_offset; host threads running different offsets need their own g_* arrays (CPU
    atomics are plain adds), summed afterwards by accumulate_clear_kernel."""
    tile = wp.tid() * tile_stride + tile_offset
    u0, v0, u1, v1 = tile_box(tile, tiles_x, width, height)
    start = ranges[tile, 0]
    stop = start
    for v in range(v0, v1 + 1):
        for u in range(u0, u1 + 1):
            Tf = T_final[v, u]
            gc = d_color[v, u]
            state[v, u] = wp.vec2(Tf, Tf * (wp.dot(gc, background) - d_alpha[v, u]))
            grad_in[v, u] = wp.vec4(gc[0], gc[1], gc[2], d_depth[v, u])
            stop = wp.max(stop, last[v, u])
    for k in range(stop - start):
        j = stop - 1 - k
        g = ids[j]
        P = pix[g]
        Q = conic_o[g]
        c = colors[g]
        z = P[3]
        acc_pix = wp.vec4(0.0)
        acc_co = wp.vec4(0.0)
        acc_c = wp.vec3(0.0)
        by0, by1, kq, S = tile_rows(P, Q, v0, v1)
        pmin = -0.5 * kq
        K = walk_factors(Q)
        W = wp.vec3d()
        us = int(-1)
        for v in range(by0, by1 + 1):
            bx0, bx1, W, us = walk_row(P, Q, S, K, W, us, v, u0, u1)
            if bx1 < bx0:
                continue
            dy = float(v) - P[1]
            p0 = -0.5 * Q[2] * dy * dy
            p1 = -Q[1] * dy
            hA = 0.5 * Q[0]
            Gd = W[0]   # exp(power) along the row: Gd·Ed, Ed·e^(−A)
            Ed = W[1]
            for u in range(bx0, bx1 + 1):
                G = float(Gd)
                Gd = Gd * Ed
                Ed = Ed * K[0]
                if j >= last[v, u]:
                    continue
                dx = float(u) - P[0]
                if wp.abs(dx) > P[2]:
                    continue
                power = p0 + dx * (p1 - hA * dx)
                if power > 0.0 or power < pmin:
                    continue
                a0 = Q[3] * G
                alpha = wp.min(ALPHA_MAX, a0)
                if alpha < ALPHA_MIN:
                    continue
                st = state[v, u]
                gi = grad_in[v, u]
                inv = 1.0 / (1.0 - alpha)
                T = st[0] * inv
                w = alpha * T
                gdot = gi[0] * c[0] + gi[1] * c[1] + gi[2] * c[2] + gi[3] * z
                dL_dalpha = T * gdot - st[1] * inv
                state[v, u] = wp.vec2(T, st[1] + w * gdot)
                acc_c += w * wp.vec3(gi[0], gi[1], gi[2])
                d_co, d_mean = entry_grads(Q, dx, dy, G, a0, dL_dalpha)
                acc_co += d_co
                acc_pix += wp.vec4(d_mean[0], d_mean[1], 0.0, w * gi[3])
        wp.atomic_add(g_pix, g, acc_pix)
        wp.atomic_add(g_conic_o, g, acc_co)
        wp.atomic_add(g_color, g, acc_c)


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def accumulate_clear_kernel(g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4),
                            g_color: wp.array(dtype=wp.vec3), part_pix: wp.array(dtype=wp.vec4),
                            part_conic_o: wp.array(dtype=wp.vec4), part_color: wp.array(dtype=wp.vec3)):
    """g_* += part_*, then part_* = 0 (merges one host thread's share of the tile-major adjoint)."""
    i = wp.tid()
    g_pix[i] = g_pix[i] + part_pix[i]
    g_conic_o[i] = g_conic_o[i] + part_conic_o[i]
    g_color[i] = g_color[i] + part_color[i]
    part_pix[i] = wp.vec4(0.0)
    part_conic_o[i] = wp.vec4(0.0)
    part_color[i] = wp.vec3(0.0)
