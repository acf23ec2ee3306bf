"""EWA projection of 3D Gaussians to screen space (forward + hand-written adjoint), and the camera pose
update T_cw' = se3_exp(pose_delta) · T_cw on the device.

Per-camera data lives in a 12-float device array ``cam``: R' row-major (9) then t' (3), world->camera.
Per Gaussian the forward writes ``pix`` = (mean_x, mean_y, radius, z) in pixels / metres, ``conic_o`` =
(A, B, C, opacity) with the inverse 2D covariance [[A, B], [B, C]], the rect of tiles its footprint can reach
(square 3σ box ∩ bounding box of the α ≥ 1/255 ellipse) and how many of them ``binning.tile_hit`` keeps.
Pixel centres are at integer image coordinates (OpenCV): pixel (u, v) ↔ (u, v).
"""
from __future__ import annotations

import warp as wp

from lsw.kernels import binning
from lsw.kernels.types import RASTER_MODULE

NEAR_Z = 0.01          # metres; Gaussians with camera-frame z below this are culled
LOW_PASS = 0.3         # px², added to the diagonal of the 2D covariance
TILE = 16              # tile side in pixels
RECT_MARGIN = 0.5      # px; tile rect is widened by this so float rounding never drops a pixel (the exact
                       # per-tile test, binning.tile_hit, then drops the tiles the ellipse does not reach)

# status slots (int32 array of 8) written by the kernels and read once per call with the intersection count
STATUS_COUNT = 0
STATUS_BAD = {"means": 1, "log_scales": 2, "quats": 3, "opacity_logits": 4, "colors": 5, "pose_delta": 6}

# bits of the ``flags`` argument of the projection adjoint: which gradients to accumulate
GRAD_MEANS, GRAD_LOG_SCALES, GRAD_QUATS, GRAD_OPACITY, GRAD_COLORS, GRAD_POSE = 1, 2, 4, 8, 16, 32


# --------------------------------------------------------------------------------------------- pose

@wp.func
def se3_exp_left(rho: wp.vec3d, phi: wp.vec3d, R0: wp.mat33d, t0: wp.vec3d):
    """(R', t') of se3_exp((rho, phi)) @ [R0 | t0] in float64 (translation-first tangent, as lsw.geometry)."""
    one = wp.float64(1.0)
    theta2 = wp.dot(phi, phi)
    # Taylor series (error < 1e-16 for theta < 0.01), exact formulas above
    A = one - theta2 / wp.float64(6.0) + theta2 * theta2 / wp.float64(120.0)
    B = wp.float64(0.5) - theta2 / wp.float64(24.0) + theta2 * theta2 / wp.float64(720.0)
    C = one / wp.float64(6.0) - theta2 / wp.float64(120.0) + theta2 * theta2 / wp.float64(5040.0)
    if theta2 > wp.float64(1.0e-4):
        th = wp.sqrt(theta2)
        sn = wp.sin(th)
        A = sn / th
        B = (one - wp.cos(th)) / theta2
        C = (th - sn) / (theta2 * th)
    K = wp.skew(phi)
    K2 = K @ K
    eye = wp.identity(n=3, dtype=wp.float64)
    R = eye + A * K + B * K2
    V = eye + B * K + C * K2
    return R @ R0, R @ t0 + V @ rho


@wp.kernel(module=RASTER_MODULE, enable_backward=True)
def pose_kernel(delta: wp.array(dtype=float), R0: wp.mat33d, t0: wp.vec3d, cam: wp.array(dtype=float),
                status: wp.array(dtype=int)):
    """One thread: cam = se3_exp(delta) @ [R0 | t0] (cam: R row-major then t, float32); zeroes status first.
    T_cw travels as a
    kernel argument (no host->device copy). Differentiated by Warp (straight-line code) to map dL/dcam to
    dL/ddelta."""
    rho = wp.vec3d(wp.float64(delta[0]), wp.float64(delta[1]), wp.float64(delta[2]))
    phi = wp.vec3d(wp.float64(delta[3]), wp.float64(delta[4]), wp.float64(delta[5]))
    for k in range(8):   # fresh status for this call (saves a memset launch)
        status[k] = 0
    s = delta[0] + delta[1] + delta[2] + delta[3] + delta[4] + delta[5]
    if not wp.isfinite(s):
        status[6] = 1
    R, t = se3_exp_left(rho, phi, R0, t0)
    for r in range(3):
        for c in range(3):
            cam[3 * r + c] = float(R[r, c])
        cam[9 + r] = float(t[r])


# --------------------------------------------------------------------------------------- helpers

@wp.func
def load_rotation(cam: wp.array(dtype=float)):
    return wp.mat33(cam[0], cam[1], cam[2], cam[3], cam[4], cam[5], cam[6], cam[7], cam[8])


@wp.func
def load_translation(cam: wp.array(dtype=float)):
    return wp.vec3(cam[9], cam[10], cam[11])


@wp.func
def quat_to_mat(q: wp.vec4):
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    return wp.mat33(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
                    2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
                    2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


@wp.func
def quat_to_mat_adjoint(q: wp.vec4, G: wp.mat33):
    """dL/dq (unit quaternion, before normalisation's Jacobian) given G = dL/dR."""
    w = q[0]
    x = q[1]
    y = q[2]
    z = q[3]
    gw = 2.0 * (z * (G[1, 0] - G[0, 1]) + y * (G[0, 2] - G[2, 0]) + x * (G[2, 1] - G[1, 2]))
    gx = 2.0 * (y * (G[1, 0] + G[0, 1]) + z * (G[2, 0] + G[0, 2]) + w * (G[2, 1] - G[1, 2])
                - 2.0 * x * (G[1, 1] + G[2, 2]))
    gy = 2.0 * (x * (G[1, 0] + G[0, 1]) + w * (G[0, 2] - G[2, 0]) + z * (G[2, 1] + G[1, 2])
                - 2.0 * y * (G[0, 0] + G[2, 2]))
    gz = 2.0 * (w * (G[1, 0] - G[0, 1]) + x * (G[2, 0] + G[0, 2]) + y * (G[2, 1] + G[1, 2])
                - 2.0 * z * (G[0, 0] + G[1, 1]))
    return wp.vec4(gw, gx, gy, gz)


@wp.func
def ewa_jacobian(p: wp.vec3, fx: float, fy: float, lim_x: float, lim_y: float):
    """Perspective Jacobian (rows 0-1 of a mat33, row 2 zero) with x/z, y/z clamped to ±lim."""
    z = p[2]
    u = wp.clamp(p[0] / z, -lim_x, lim_x)
    v = wp.clamp(p[1] / z, -lim_y, lim_y)
    return wp.mat33(fx / z, 0.0, -fx * u / z, 0.0, fy / z, -fy * v / z, 0.0, 0.0, 0.0)


# --------------------------------------------------------------------------------------- forward

@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def project_kernel(means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3),
                   quats: wp.array(dtype=wp.vec4), opacity_logits: wp.array(dtype=float),
                   colors: wp.array(dtype=wp.vec3), cam: wp.array(dtype=float),
                   fx: float, fy: float, cx: float, cy: float, lim_x: float, lim_y: float,
                   width: int, height: int,
                   pix: wp.array(dtype=wp.vec4), conic_o: wp.array(dtype=wp.vec4), rect: wp.array(dtype=wp.vec4i),
                   touched: wp.array(dtype=int), depth_keys: wp.array(dtype=int), depth_ids: wp.array(dtype=int),
                   status: wp.array(dtype=int)):
    """depth_keys/depth_ids: input of the depth sort of the 32-bit-key path (float bits of z, or INT32_MAX for
    a Gaussian that touches no tile; Gaussian index)."""
    i = wp.tid()
    touched[i] = 0
    depth_keys[i] = 2147483647
    depth_ids[i] = i
    m = means[i]
    ls = log_scales[i]
    q = quats[i]
    ol = opacity_logits[i]
    # non-finite check, fused here so it costs no extra pass (read back with the intersection count)
    if not wp.isfinite(m[0] + m[1] + m[2]):
        status[1] = 1
    if not wp.isfinite(ls[0] + ls[1] + ls[2]):
        status[2] = 1
    qn2 = wp.dot(q, q)
    if not (wp.isfinite(qn2) and qn2 > 1.0e-24):
        status[3] = 1
    if not wp.isfinite(ol):
        status[4] = 1
    c = colors[i]
    if not wp.isfinite(c[0] + c[1] + c[2]):
        status[5] = 1

    R = load_rotation(cam)
    p = R @ m + load_translation(cam)
    z = p[2]
    if not (z >= NEAR_Z):
        return
    Rq = quat_to_mat(q / wp.sqrt(qn2))
    M = Rq @ wp.diag(wp.vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2])))
    Sc = R @ (M @ wp.transpose(M)) @ wp.transpose(R)
    J = ewa_jacobian(p, fx, fy, lim_x, lim_y)
    cov = J @ Sc @ wp.transpose(J)
    a = cov[0, 0] + LOW_PASS
    b = cov[0, 1]
    cc = cov[1, 1] + LOW_PASS
    det = a * cc - b * b
    if not (det > 0.0):
        return
    mid = 0.5 * (a + cc)
    lam = mid + wp.sqrt(wp.max(0.1, mid * mid - det))
    r = wp.ceil(3.0 * wp.sqrt(lam))
    o = 1.0 / (1.0 + wp.exp(-ol))
    if o < binning.ALPHA_MIN:   # α ≤ o < 1/255 at every pixel: contributes nowhere
        return
    # rect of tiles: the square 3σ box (the per-pixel test) ∩ the bounding box of the ellipse where α ≥ 1/255
    kq = binning.alpha_level(o)
    ex = wp.min(r, wp.sqrt(kq * a))
    ey = wp.min(r, wp.sqrt(kq * cc))
    mx = fx * p[0] / z + cx
    my = fy * p[1] / z + cy
    x0 = wp.max(wp.ceil(mx - ex - RECT_MARGIN), 0.0)
    x1 = wp.min(wp.floor(mx + ex + RECT_MARGIN), float(width - 1))
    y0 = wp.max(wp.ceil(my - ey - RECT_MARGIN), 0.0)
    y1 = wp.min(wp.floor(my + ey + RECT_MARGIN), float(height - 1))
    if not (r > 0.0 and x0 <= x1 and y0 <= y1):
        return
    rc = wp.vec4i(int(x0) / TILE, int(y0) / TILE, int(x1) / TILE, int(y1) / TILE)
    inv = 1.0 / det
    P = wp.vec4(mx, my, r, z)
    Q = wp.vec4(cc * inv, -b * inv, a * inv, o)
    pix[i] = P
    conic_o[i] = Q
    rect[i] = rc
    nt = binning.count_tiles(P, Q, rc, TILE)   # tiles of the rect the ellipse really reaches
    touched[i] = nt
    if nt > 0:
        depth_keys[i] = binning.float_bits(z)


# --------------------------------------------------------------------------------------- adjoint

@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def project_adjoint_kernel(means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3),
                           quats: wp.array(dtype=wp.vec4), opacity_logits: wp.array(dtype=float),
                           cam: wp.array(dtype=float), fx: float, fy: float, lim_x: float, lim_y: float,
                           touched: wp.array(dtype=int),
                           g_pix: wp.array(dtype=wp.vec4), g_conic_o: wp.array(dtype=wp.vec4),
                           g_color: wp.array(dtype=wp.vec3), flags: int,
                           means_grad: wp.array(dtype=wp.vec3), log_scales_grad: wp.array(dtype=wp.vec3),
                           quats_grad: wp.array(dtype=wp.vec4), opacity_grad: wp.array(dtype=float),
                           colors_grad: wp.array(dtype=wp.vec3), pose_partial: wp.array(dtype=float)):
    """Per Gaussian: dL/d(pix, conic_o, color) -> dL/d(params) (+=), and if GRAD_POSE this Gaussian's dL/dcam
    (12 floats) into pose_partial[12 i : 12 i + 12] (summed by pose_reduce_kernel). g_pix, g_conic_o and g_color
    are consumed: reset to zero here, so they are zero for the next backward without a memset (entries of
    Gaussians that touch no tile never receive atomics and stay zero)."""
    i = wp.tid()
    if touched[i] == 0:
        return
    gp = g_pix[i]      # (d mean_x, d mean_y, unused, d z)
    gq = g_conic_o[i]  # (d A, d B, d C, d opacity)
    gc = g_color[i]
    g_pix[i] = wp.vec4(0.0)
    g_conic_o[i] = wp.vec4(0.0)
    g_color[i] = wp.vec3(0.0)
    if (flags & GRAD_COLORS) != 0:
        colors_grad[i] = colors_grad[i] + gc
    if (flags & GRAD_OPACITY) != 0:
        o = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
        opacity_grad[i] = opacity_grad[i] + gq[3] * o * (1.0 - o)

    # recompute the forward
    m = means[i]
    ls = log_scales[i]
    q = quats[i]
    R = load_rotation(cam)
    p = R @ m + load_translation(cam)
    z = p[2]
    nrm = wp.length(q)
    qn = q / nrm
    Rq = quat_to_mat(qn)
    s = wp.vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2]))
    M = Rq @ wp.diag(s)
    Sigma = M @ wp.transpose(M)
    Sc = R @ Sigma @ wp.transpose(R)
    J = ewa_jacobian(p, fx, fy, lim_x, lim_y)
    cov = J @ Sc @ wp.transpose(J)
    a = cov[0, 0] + LOW_PASS
    b = cov[0, 1]
    cc = cov[1, 1] + LOW_PASS
    inv = 1.0 / (a * cc - b * b)
    Qm = wp.mat33(cc * inv, -b * inv, 0.0, -b * inv, a * inv, 0.0, 0.0, 0.0, 0.0)

    # conic = inverse(cov2d): dL/dcov = -Q Gq Q (Gq symmetric, off-diagonal stored once)
    Gq = wp.mat33(gq[0], 0.5 * gq[1], 0.0, 0.5 * gq[1], gq[2], 0.0, 0.0, 0.0, 0.0)
    Gcov = -(Qm @ Gq @ Qm)
    GSc = wp.transpose(J) @ Gcov @ J
    GJ = 2.0 * (Gcov @ J @ Sc)

    # dL/dp from mean2d, z and the Jacobian
    iz = 1.0 / z
    iz2 = iz * iz
    dpx = fx * iz * gp[0]
    dpy = fy * iz * gp[1]
    dpz = -(fx * p[0] * gp[0] + fy * p[1] * gp[1]) * iz2 + gp[3]
    dpz += -(fx * GJ[0, 0] + fy * GJ[1, 1]) * iz2
    ux = p[0] * iz
    uy = p[1] * iz
    u = wp.clamp(ux, -lim_x, lim_x)
    v = wp.clamp(uy, -lim_y, lim_y)
    du_dx = 0.0
    du_dz = 0.0
    if ux >= -lim_x and ux <= lim_x:
        du_dx = iz
        du_dz = -p[0] * iz2
    dv_dy = 0.0
    dv_dz = 0.0
    if uy >= -lim_y and uy <= lim_y:
        dv_dy = iz
        dv_dz = -p[1] * iz2
    # J02 = -fx u / z, J12 = -fy v / z
    dpx += GJ[0, 2] * (-fx * iz * du_dx)
    dpz += GJ[0, 2] * (fx * u * iz2 - fx * iz * du_dz)
    dpy += GJ[1, 2] * (-fy * iz * dv_dy)
    dpz += GJ[1, 2] * (fy * v * iz2 - fy * iz * dv_dz)
    dp = wp.vec3(dpx, dpy, dpz)

    if (flags & GRAD_MEANS) != 0:
        means_grad[i] = means_grad[i] + wp.transpose(R) @ dp
    GS = wp.transpose(R) @ GSc @ R
    GM = 2.0 * (GS @ M)
    if (flags & GRAD_LOG_SCALES) != 0:
        RtG = wp.transpose(Rq) @ GM
        log_scales_grad[i] = log_scales_grad[i] + wp.vec3(RtG[0, 0] * s[0], RtG[1, 1] * s[1], RtG[2, 2] * s[2])
    if (flags & GRAD_QUATS) != 0:
        gqn = quat_to_mat_adjoint(qn, GM @ wp.diag(s))
        quats_grad[i] = quats_grad[i] + (gqn - qn * wp.dot(qn, gqn)) / nrm
    if (flags & GRAD_POSE) != 0:
        GW = wp.outer(dp, m) + 2.0 * (GSc @ R @ Sigma)
        for r in range(3):
            for c in range(3):
                pose_partial[12 * i + 3 * r + c] = GW[r, c]
            pose_partial[12 * i + 9 + r] = dp[r]


POSE_CHUNK = 256   # Gaussians summed per thread of pose_reduce_kernel


@wp.kernel(module=RASTER_MODULE, enable_backward=False)
def pose_reduce_kernel(pose_partial: wp.array(dtype=float), touched: wp.array(dtype=int), n: int,
                       ordered: int, chunk_sums: wp.array(dtype=float), cam_grad: wp.array(dtype=float)):
    """cam_grad[k] += Σ_i pose_partial[12 i + k] over visible Gaussians: one thread per (chunk, k), so the
    same-address atomics are n/POSE_CHUNK per component instead of n. ``ordered`` (lsw.kernels.deterministic):
    no atomics, the chunk's sum goes to chunk_sums[12 chunk + k] and ``ordered_sum_kernel`` adds the chunks in
    order (the same bits every run)."""
    t = wp.tid()
    k = t % 12
    chunk = t / 12
    i0 = chunk * POSE_CHUNK
    i1 = wp.min(i0 + POSE_CHUNK, n)
    acc = float(0.0)
    for i in range(i0, i1):
        if touched[i] > 0:
            acc += pose_partial[12 * i + k]
    if ordered != 0:
        chunk_sums[t] = acc
    else:
        wp.atomic_add(cam_grad, k, acc)
