"""Gauss–Newton normal equations of dense RGB-D alignment against a rendered view (keyframe localisation).

A rendered view (colour C, accumulated depth D = Σ T_i α_i z_i, alpha A) of fixed Gaussians at camera
pose T_cw is compared with an observed keyframe (colour O, depth O_d, 0 = invalid). The parameters are a
left perturbation of the camera δ = (ρ, φ) (T_cw' = exp(δ)·T_cw, translation first, camera frame) and the
exposure of lsw.kernels.exposure (out_c = exp(a_c)·C_c + b_c), 12 in all: [ρ, φ, a_rgb, b_rgb].

Residuals per pixel (u, v): colour r_c = exp(a_c)·C_c − O_c + b_c (3) and depth r_d = D − O_d (1) (or, with
``depth_normalized``, the surface depth z̄ = D / A − O_d; either optionally divided by the relative z² noise
of the observed depth, ``depth_sigma_ref``). Their
pose Jacobians linearise the render about T_cw (the direct-alignment model of dense visual odometry):
the surface point seen at the pixel, p = (u − cx, v − cy, ·)·z̄ with z̄ = D / A, moves to
p + ρ + φ × p, so the image content moves by Δu = ∂π/∂p · (ρ + φ × p) and

    ∂r_c/∂δ = −exp(a_c)·∇C_c · ∂π/∂p · [I | −[p]×]
    ∂r_d/∂δ = (A·e_z − ∇D · ∂π/∂p) · [I | −[p]×]

(∇ by central differences). Residuals are robustified with Huber weights (IRLS) and weighted by the
pixel weight A^p of the L1 registration loss (lsw.slam.loop.registration.register), times the colour / depth weights.
Pixels on the image border, without valid observed depth, with A ≤ min_alpha, optionally those whose
depth residual exceeds ``max_depth_residual`` (tracking's inlier mask), and depth
residuals across a depth step (|ΔD| > max_depth_step · z̄ between the two neighbours) are left out.

``launch_align`` accumulates, on the device and with no host read, H (12,12) and g (12,) (δ = −H⁻¹g is
the Gauss–Newton step), the robust cost Σ s·ρ(r), and the registration's L1 loss and weight sum (their
ratio is ε), all float64, over a fixed number of grid-stride threads whose per-thread sums are added in
order by a second kernel (deterministic); ``unpack_normal_equations`` unpacks a host copy.
"""
from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

_REDUCE_THREADS_CPU = 1024    # grid-stride threads; each sums a strided subset of the pixels (CPU: in thread order)
_REDUCE_THREADS_CUDA = 8192   # CUDA: enough threads to fill the GPU
mat36 = wp.types.matrix(shape=(3, 6), dtype=float)
N_OUT = 98                  # outputs: see _OUT_* below
_OUT_HPP, _OUT_GP, _OUT_HPA, _OUT_HPB = 0, 36, 42, 60
_OUT_HAA, _OUT_HAB, _OUT_HBB, _OUT_GA, _OUT_GB = 78, 81, 84, 87, 90
_OUT_COST, _OUT_WSUM, _OUT_NCOLOR, _OUT_NDEPTH, _OUT_L1 = 93, 94, 95, 96, 97


@wp.func
def huber_weight(r: float, k: float):
    """IRLS weight ρ'(r)/r of the Huber function with threshold k (k ≤ 0: plain least squares)."""
    a = wp.abs(r)
    if k <= 0.0 or a <= k:
        return 1.0
    return k / a


@wp.func
def huber_cost(r: float, k: float):
    a = wp.abs(r)
    if k <= 0.0 or a <= k:
        return 0.5 * r * r
    return k * (a - 0.5 * k)


@wp.func
def pose_row(q: wp.vec3, p: wp.vec3):
    """q · [I | −[p]×] for a row q (1,3) of ∂r/∂p: (q, p × q)."""
    c = wp.cross(p, q)
    return wp.spatial_vector(q[0], q[1], q[2], c[0], c[1], c[2])


@wp.func
def surface_depth(depth: wp.array2d(dtype=float), alpha: wp.array2d(dtype=float), i: int, j: int):
    """The α-normalised depth z̄ = D / A of a pixel (0 where A < 1e-3): the depth of the surface the
    render sees, without the blended depth's pull towards the camera where A < 1."""
    a = alpha[i, j]
    if a < 1.0e-3:
        return 0.0
    return depth[i, j] / a


@wp.func
def depth_information(od: float, sigma_ref: float):
    """1 / σ_rel of an observed depth ``od`` [m] under the structured-light noise model σ(z) ∝ z²,
    relative to the noise at ``sigma_ref`` [m] (σ_rel = (z / sigma_ref)², clamped to [0.1, 10]);
    1 when sigma_ref ≤ 0 (every depth equally reliable)."""
    if sigma_ref <= 0.0:
        return 1.0
    rel = (od / sigma_ref) * (od / sigma_ref)
    return 1.0 / wp.clamp(rel, 0.1, 10.0)


@wp.kernel
def _align_kernel(color: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
                  alpha: wp.array2d(dtype=float), obs_rgb: wp.array2d(dtype=wp.vec3),
                  obs_depth: wp.array2d(dtype=float), exposure: wp.array(dtype=float),
                  fx: float, fy: float, cx: float, cy: float,
                  color_weight: float, depth_weight: float, alpha_power: float, min_alpha: float,
                  huber_color: float, huber_depth: float, max_depth_step: float,
                  max_depth_residual: wp.array(dtype=float), depth_normalized: int,
                  depth_sigma_ref: wp.array(dtype=float), n_threads: int, out: wp.array2d(dtype=wp.float64)):
    t = wp.tid()
    gain = wp.vec3(wp.exp(exposure[0]), wp.exp(exposure[1]), wp.exp(exposure[2]))
    bias = wp.vec3(exposure[3], exposure[4], exposure[5])
    h = depth.shape[0]
    w = depth.shape[1]
    n = h * w
    max_res = float(0.0)
    if max_depth_residual.shape[0] > 0:
        max_res = max_depth_residual[0]
    sigma_ref = float(0.0)
    if depth_sigma_ref.shape[0] > 0:
        sigma_ref = depth_sigma_ref[0]
    Hpp = wp.spatial_matrix()
    gp = wp.spatial_vector()
    hpa = mat36()         # row c: Σ w·∂r_c/∂a_c·∂r_c/∂δ (pose × exposure gain of channel c)
    hpb = mat36()         # row c: Σ w·∂r_c/∂δ (pose × exposure offset of channel c)
    haa = wp.vec3()
    hab = wp.vec3()
    hbb = wp.vec3()
    ga = wp.vec3()
    gb = wp.vec3()
    cost = float(0.0)
    wsum = float(0.0)
    ncol = float(0.0)
    ndep = float(0.0)
    l1 = float(0.0)
    k = t
    while k < n:
        i = k // w
        j = k - i * w
        k += n_threads
        od = obs_depth[i, j]
        a = wp.clamp(alpha[i, j], 0.0, 1.0)
        if od <= 0.0 or a <= min_alpha:
            continue
        d = depth[i, j]
        dres = d          # the depth the residual compares: blended D, or the surface depth D / A
        if depth_normalized != 0:
            dres = surface_depth(depth, alpha, i, j)
        if max_res > 0.0 and wp.abs(dres - od) > max_res:
            continue      # the tracking inlier mask: depth error above a multiple of its median
        s = float(1.0)
        if alpha_power > 0.0:
            s = wp.pow(a, alpha_power)
        c = color[i, j]
        o = obs_rgb[i, j]
        # the registration's L1 loss (ε): every pixel with valid observed depth and alpha > min_alpha
        wsum += s
        l1 += s * (color_weight * (wp.abs(gain[0] * c[0] + bias[0] - o[0]) + wp.abs(gain[1] * c[1] + bias[1] - o[1])
                                   + wp.abs(gain[2] * c[2] + bias[2] - o[2])) + depth_weight * wp.abs(d - od))
        if i == 0 or j == 0 or i == h - 1 or j == w - 1 or a < 1.0e-3:
            continue
        z = depth[i, j] / a
        if z <= 1.0e-4:
            continue
        p = wp.vec3((float(j) - cx) * z / fx, (float(i) - cy) * z / fy, z)
        du = wp.vec3(fx / z, 0.0, -fx * p[0] / (z * z))     # ∂u/∂p
        dv = wp.vec3(0.0, fy / z, -fy * p[1] / (z * z))     # ∂v/∂p
        gx = (color[i, j + 1] - color[i, j - 1]) * 0.5
        gy = (color[i + 1, j] - color[i - 1, j]) * 0.5
        if color_weight > 0.0:
            ncol += 1.0
            for ch in range(3):
                r = gain[ch] * c[ch] + bias[ch] - o[ch]
                wr = s * color_weight * huber_weight(r, huber_color)
                cost += s * color_weight * huber_cost(r, huber_color)
                J = pose_row(-gain[ch] * (gx[ch] * du + gy[ch] * dv), p)
                ka = gain[ch] * c[ch]
                Hpp += wr * wp.outer(J, J)
                gp += (wr * r) * J
                e = wp.vec3(0.0)
                e[ch] = wr
                hpa += wp.outer(ka * e, J)
                hpb += wp.outer(e, J)
                haa += (ka * ka) * e
                hab += ka * e
                hbb += e
                ga += (r * ka) * e
                gb += r * e
        if depth_weight > 0.0:
            dxm = depth[i, j - 1]
            dxp = depth[i, j + 1]
            dym = depth[i - 1, j]
            dyp = depth[i + 1, j]
            ez = a        # ∂D/∂z of the blended depth D = A·z̄; the surface depth z̄ moves with z itself
            if depth_normalized != 0:
                dxm = surface_depth(depth, alpha, i, j - 1)
                dxp = surface_depth(depth, alpha, i, j + 1)
                dym = surface_depth(depth, alpha, i - 1, j)
                dyp = surface_depth(depth, alpha, i + 1, j)
                ez = 1.0
            step = max_depth_step * z
            if (wp.abs(dxp - dres) <= step and wp.abs(dres - dxm) <= step and wp.abs(dyp - dres) <= step
                    and wp.abs(dres - dym) <= step):
                ndep += 1.0
                inv_sigma = depth_information(od, sigma_ref)
                r = (dres - od) * inv_sigma
                wr = s * depth_weight * huber_weight(r, huber_depth)
                cost += s * depth_weight * huber_cost(r, huber_depth)
                q = (wp.vec3(0.0, 0.0, ez) - ((dxp - dxm) * 0.5 * du + (dyp - dym) * 0.5 * dv)) * inv_sigma
                J = pose_row(q, p)
                Hpp += wr * wp.outer(J, J)
                gp += (wr * r) * J
    for r6 in range(6):
        for c6 in range(6):
            out[t, _OUT_HPP + r6 * 6 + c6] = wp.float64(Hpp[r6, c6])
        out[t, _OUT_GP + r6] = wp.float64(gp[r6])
    for ch in range(3):
        for r6 in range(6):
            out[t, _OUT_HPA + ch * 6 + r6] = wp.float64(hpa[ch, r6])
            out[t, _OUT_HPB + ch * 6 + r6] = wp.float64(hpb[ch, r6])
        out[t, _OUT_HAA + ch] = wp.float64(haa[ch])
        out[t, _OUT_HAB + ch] = wp.float64(hab[ch])
        out[t, _OUT_HBB + ch] = wp.float64(hbb[ch])
        out[t, _OUT_GA + ch] = wp.float64(ga[ch])
        out[t, _OUT_GB + ch] = wp.float64(gb[ch])
    out[t, _OUT_COST] = wp.float64(cost)
    out[t, _OUT_WSUM] = wp.float64(wsum)
    out[t, _OUT_NCOLOR] = wp.float64(ncol)
    out[t, _OUT_NDEPTH] = wp.float64(ndep)
    out[t, _OUT_L1] = wp.float64(l1)


@wp.kernel
def _sum_partials_kernel(partials: wp.array2d(dtype=wp.float64), n_threads: int, out: wp.array(dtype=wp.float64)):
    """out[k] = Σ_t partials[t, k] in thread order: the same sum on every run (no float atomics)."""
    k = wp.tid()
    s = wp.float64(0.0)
    for t in range(n_threads):
        s += partials[t, k]
    out[k] = s


_NO_THRESHOLD = {}


def _no_threshold(device):
    key = str(device)
    if key not in _NO_THRESHOLD:
        _NO_THRESHOLD[key] = wp.zeros(0, dtype=float, device=device)
    return _NO_THRESHOLD[key]


def launch_align(color, depth, alpha, obs_rgb, obs_depth, exposure, pinhole, out, *, color_weight=1.0,
                 depth_weight=1.0, alpha_power=3.0, min_alpha=0.0, huber_color=0.05, huber_depth=0.02,
                 max_depth_step=0.05, max_depth_residual=None, depth_normalized=False, depth_sigma_ref=None,
                 stream=None) -> None:
    """Write the sums into ``out`` (N_OUT,) float64 (no host read: capturable): each of a fixed number of
    grid-stride threads sums its pixels into a row of a scratch array kept with ``out``, and one thread per
    output adds the rows in order — so the sums are the same on every run (no float atomics).
    color/depth/alpha: a render (H,W); obs_rgb (H,W) vec3, obs_depth (H,W) float m; exposure (6,) float
    device array (a_rgb, b_rgb); pinhole (fx, fy, cx, cy) of the (H,W) image. ``max_depth_residual``: None, or a
    (1,) float device array m whose value > 0 leaves out the pixels with |D − O_d| above it from every sum
    (the tracking inlier mask; a device array so a captured launch follows a new threshold).
    ``depth_normalized``: the depth residual compares the surface depth D / A (not the blended D) with O_d.
    ``depth_sigma_ref``: None, or a (1,) float device array m: when > 0 each depth residual and its Jacobian
    are divided by (O_d / ref)² (the z² noise of structured-light depth, relative to depth ``ref``)."""
    fx, fy, cx, cy = (float(v) for v in pinhole)
    if max_depth_residual is None:
        max_depth_residual = _no_threshold(out.device)
    if depth_sigma_ref is None:
        depth_sigma_ref = _no_threshold(out.device)
    cap = _REDUCE_THREADS_CUDA if out.device.is_cuda else _REDUCE_THREADS_CPU
    n_threads = min(cap, max(1, depth.shape[0] * depth.shape[1]))
    partials = getattr(out, "_lsw_partials", None)      # per-thread sums, kept with ``out`` (capturable)
    if partials is None or partials.shape[0] < n_threads:
        partials = wp.zeros((n_threads, N_OUT), dtype=wp.float64, device=out.device)
        out._lsw_partials = partials
    wp.launch(_align_kernel, dim=n_threads, device=out.device, stream=stream,
              inputs=[color, depth, alpha, obs_rgb, obs_depth, exposure, fx, fy, cx, cy,
                      float(color_weight), float(depth_weight), float(alpha_power), float(min_alpha),
                      float(huber_color), float(huber_depth), float(max_depth_step),
                      max_depth_residual, int(bool(depth_normalized)), depth_sigma_ref, n_threads, partials])
    wp.launch(_sum_partials_kernel, dim=N_OUT, device=out.device, stream=stream, inputs=[partials, n_threads, out])


def unpack_normal_equations(sums: np.ndarray):
    """(H (12,12), g (12,), cost, weight_sum, n_color, n_depth, l1) from the N_OUT sums (host float64).
    Parameter order: [ρ (3), φ (3), a_rgb (3), b_rgb (3)]. weight_sum = Σ A^p and l1 = Σ A^p·(c_w·Σ_c|r_c|
    + d_w·|r_d|) over every pixel with valid observed depth and A > min_alpha (borders and depth steps
    included): l1 / weight_sum is the registration's ε."""
    s = np.asarray(sums, dtype=np.float64)
    H = np.zeros((12, 12))
    g = np.zeros(12)
    H[:6, :6] = s[_OUT_HPP:_OUT_HPP + 36].reshape(6, 6)
    g[:6] = s[_OUT_GP:_OUT_GP + 6]
    hpa = s[_OUT_HPA:_OUT_HPA + 18].reshape(3, 6)
    hpb = s[_OUT_HPB:_OUT_HPB + 18].reshape(3, 6)
    for ch in range(3):
        ia, ib = 6 + ch, 9 + ch
        H[:6, ia] = H[ia, :6] = hpa[ch]
        H[:6, ib] = H[ib, :6] = hpb[ch]
        H[ia, ia] = s[_OUT_HAA + ch]
        H[ia, ib] = H[ib, ia] = s[_OUT_HAB + ch]
        H[ib, ib] = s[_OUT_HBB + ch]
        g[ia] = s[_OUT_GA + ch]
        g[ib] = s[_OUT_GB + ch]
    return (H, g, float(s[_OUT_COST]), float(s[_OUT_WSUM]), float(s[_OUT_NCOLOR]), float(s[_OUT_NDEPTH]),
            float(s[_OUT_L1]))
