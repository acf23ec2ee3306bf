"""Plain NumPy float64 reference renderer (no tiles): the same semantics as lsw.kernels.rasterize, for tests only.

Dense loops: Gaussians one at a time in front-to-back order (stable sort on view z), every pixel at once.
"""
from __future__ import annotations

import numpy as np

from lsw.geometry import quat_to_rotmat, se3_exp

NEAR_Z = 0.01
LOW_PASS = 0.3
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1.0e-4


def project_reference(means, log_scales, quats, opacity_logits, fx, fy, cx, cy, width, height, T_cw,
                      pose_delta=None):
    """Per-Gaussian screen-space data (float64): dict with visible (N,) bool, mean2d (N,2), conic (N,3) (A,B,C),
    radius (N,), z (N,), opacity (N,)."""
    means = np.asarray(means, np.float64).reshape(-1, 3)
    n = means.shape[0]
    T = np.asarray(T_cw, np.float64)
    if pose_delta is not None:
        T = se3_exp(np.asarray(pose_delta, np.float64)) @ T
    R, t = T[:3, :3], T[:3, 3]
    p = means @ R.T + t
    z = p[:, 2]
    s = np.exp(np.asarray(log_scales, np.float64).reshape(-1, 3))
    Rq = quat_to_rotmat(np.asarray(quats, np.float64).reshape(-1, 4)) if n else np.zeros((0, 3, 3))
    M = Rq * s[:, None, :]
    Sigma = M @ np.transpose(M, (0, 2, 1))
    Sc = R @ Sigma @ R.T
    lim_x = 1.3 * 0.5 * width / fx
    lim_y = 1.3 * 0.5 * height / fy
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        zs = np.where(z >= NEAR_Z, z, 1.0)
        u = np.clip(p[:, 0] / zs, -lim_x, lim_x)
        v = np.clip(p[:, 1] / zs, -lim_y, lim_y)
        J = np.zeros((n, 2, 3))
        J[:, 0, 0] = fx / zs
        J[:, 0, 2] = -fx * u / zs
        J[:, 1, 1] = fy / zs
        J[:, 1, 2] = -fy * v / zs
        cov = J @ Sc @ np.transpose(J, (0, 2, 1))
        a = cov[:, 0, 0] + LOW_PASS
        b = cov[:, 0, 1]
        c = cov[:, 1, 1] + LOW_PASS
        det = a * c - b * b
        mid = 0.5 * (a + c)
        lam = mid + np.sqrt(np.maximum(0.1, mid * mid - det))
        r = np.ceil(3.0 * np.sqrt(lam))
        mean2d = np.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], axis=1)
        conic = np.stack([c / det, -b / det, a / det], axis=1)
    visible = (z >= NEAR_Z) & (det > 0) & (r > 0)
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(opacity_logits, np.float64).reshape(-1)))
    return dict(visible=visible, mean2d=mean2d, conic=conic, radius=r, z=z, opacity=opacity)


def render_reference(means, log_scales, quats, opacity_logits, colors, fx, fy, cx, cy, width, height, T_cw,
                     background=(0.0, 0.0, 0.0), pose_delta=None):
    """Returns (color (H,W,3), depth (H,W), alpha (H,W)) float64; pixel (u, v) centre at (u, v)."""
    pr = project_reference(means, log_scales, quats, opacity_logits, fx, fy, cx, cy, width, height, T_cw,
                           pose_delta)
    colors = np.asarray(colors, np.float64).reshape(-1, 3)
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    T = np.ones((height, width))
    C = np.zeros((height, width, 3))
    D = np.zeros((height, width))
    A = np.zeros((height, width))
    done = np.zeros((height, width), bool)
    order = np.argsort(pr["z"], kind="stable")
    for i in order:
        if not pr["visible"][i]:
            continue
        mx, my = pr["mean2d"][i]
        r = pr["radius"][i]
        dx = uu - mx
        dy = vv - my
        box = (np.abs(dx) <= r) & (np.abs(dy) <= r) & ~done
        if not box.any():
            continue
        qa, qb, qc = pr["conic"][i]
        power = -0.5 * (qa * dx * dx + qc * dy * dy) - qb * dx * dy
        alpha = np.minimum(ALPHA_MAX, pr["opacity"][i] * np.exp(np.minimum(power, 0.0)))
        use = box & (power <= 0.0) & (alpha >= ALPHA_MIN)
        T_next = T * (1.0 - alpha)
        stop = use & (T_next < T_MIN)
        done |= stop
        use &= ~stop
        w = np.where(use, alpha * T, 0.0)
        C += w[..., None] * colors[i]
        D += w * pr["z"][i]
        A += w
        T = np.where(use, T_next, T)
    C += T[..., None] * np.asarray(background, np.float64)
    return C, D, A


def render_reference_camera(params: dict, camera, background=(0.0, 0.0, 0.0), pose_delta=None):
    """Convenience: ``params`` as Gaussians.numpy(), ``camera`` a lsw.kernels.Camera."""
    return render_reference(params["means"], params["log_scales"], params["quats"], params["opacity_logits"],
                            params["colors"], camera.fx, camera.fy, camera.cx, camera.cy, camera.width,
                            camera.height, camera.T_cw, background, pose_delta)
