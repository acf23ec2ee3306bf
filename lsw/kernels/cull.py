"""Frustum culling and camera-frame copies of Gaussians (tracking renders only what the camera can see).

``cull_to_camera`` writes the Gaussians that can reach the (widened) image of a camera at ``T_cw``,
transformed into that camera's frame (μ' = R μ + t, q' = q_R ⊗ q; scales, opacity and colours copied),
compacted in their original order into fixed-length buffers; the rows after them are padding Gaussians
behind the camera (z = −1000 m, culled by the projection). A Gaussian is kept when its centre is in
front of the near plane and the bounding sphere of its 3σ ellipsoid (largest scale) reaches the frustum
of the image widened by ``margin`` × its size (+ 2 px) on every side — a predicted pose plus the motion
tracking may still apply.

With ``cull=False`` every Gaussian is kept: the plain camera-frame copy of the tracking step.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.geometry import rotmat_to_quat

wp.set_module_options({"enable_backward": False})

PAD_Z = -1000.0     # camera-frame z of the padding Gaussians (behind the camera: culled by the projection)
NEAR = 0.01         # m, as the projection's near plane


@wp.kernel
def _visible_kernel(means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3), R: wp.mat33d,
                    t: wp.vec3d, fx: float, fy: float, cx: float, cy: float, width: float, height: float,
                    margin: float, cull: int, flags: wp.array(dtype=int)):
    i = wp.tid()
    if cull == 0:
        flags[i] = 1
        return
    m = means[i]
    p = R * wp.vec3d(wp.float64(m[0]), wp.float64(m[1]), wp.float64(m[2])) + t
    z = float(p[2])
    if z <= NEAR:
        flags[i] = 0
        return
    s = log_scales[i]
    r = 3.0 * wp.exp(wp.max(s[0], wp.max(s[1], s[2])))     # bounding sphere of the 3σ ellipsoid
    x = float(p[0])
    y = float(p[1])
    # the sphere against the four side planes of the widened frustum (2 px more for the low-pass filter)
    mx = margin * width + 2.0
    my = margin * height + 2.0
    a0 = (-mx - cx) / fx
    a1 = (width - 1.0 + mx - cx) / fx
    b0 = (-my - cy) / fy
    b1 = (height - 1.0 + my - cy) / fy
    keep = ((x - a0 * z) >= -r * wp.sqrt(1.0 + a0 * a0) and (a1 * z - x) >= -r * wp.sqrt(1.0 + a1 * a1)
            and (y - b0 * z) >= -r * wp.sqrt(1.0 + b0 * b0) and (b1 * z - y) >= -r * wp.sqrt(1.0 + b1 * b1))
    flags[i] = wp.where(keep, 1, 0)


@wp.kernel
def _scatter_kernel(means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3),
                    quats: wp.array(dtype=wp.vec4), opacity_logits: wp.array(dtype=float),
                    colors: wp.array(dtype=wp.vec3), n: int, kept: int, flags: wp.array(dtype=int),
                    offsets: wp.array(dtype=int), R: wp.mat33d, t: wp.vec3d, qr: wp.vec4d,
                    out_means: wp.array(dtype=wp.vec3), out_log_scales: wp.array(dtype=wp.vec3),
                    out_quats: wp.array(dtype=wp.vec4), out_opacity: wp.array(dtype=float),
                    out_colors: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    if i >= kept and i < out_means.shape[0]:    # padding rows
        out_means[i] = wp.vec3(0.0, 0.0, PAD_Z)
        out_log_scales[i] = wp.vec3(-4.6, -4.6, -4.6)
        out_quats[i] = wp.vec4(1.0, 0.0, 0.0, 0.0)
        out_opacity[i] = -20.0
        out_colors[i] = wp.vec3(0.0, 0.0, 0.0)
    if i >= n or flags[i] == 0:
        return
    o = offsets[i]
    m = means[i]
    p = R * wp.vec3d(wp.float64(m[0]), wp.float64(m[1]), wp.float64(m[2])) + t
    out_means[o] = wp.vec3(float(p[0]), float(p[1]), float(p[2]))
    q = quats[i]
    w1 = qr[0]
    x1 = qr[1]
    y1 = qr[2]
    z1 = qr[3]
    w2 = wp.float64(q[0])
    x2 = wp.float64(q[1])
    y2 = wp.float64(q[2])
    z2 = wp.float64(q[3])
    out_quats[o] = wp.vec4(float(w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2),
                           float(w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2),
                           float(w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2),
                           float(w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2))
    out_log_scales[o] = log_scales[i]
    out_opacity[o] = opacity_logits[i]
    out_colors[o] = colors[i]


def gaussian_buffers(n: int, device):
    """A ``Gaussians`` of ``n`` zeroed rows (no gradients): the fixed buffers ``FrustumCuller.write`` fills."""
    from lsw.kernels.types import Gaussians  # noqa: PLC0415
    return Gaussians(wp.zeros(n, dtype=wp.vec3, device=device), wp.zeros(n, dtype=wp.vec3, device=device),
                     wp.zeros(n, dtype=wp.vec4, device=device), wp.zeros(n, dtype=float, device=device),
                     wp.zeros(n, dtype=wp.vec3, device=device))


class FrustumCuller:
    """Reusable scratch for ``count`` + ``write`` (flags and offsets grow with the number of Gaussians)."""

    def __init__(self, device):
        self.device = wp.get_device(device)
        self._flags = None
        self._offsets = None
        self._n = 0
        self._pose = None

    def count(self, gaussians, T_cw: np.ndarray, pinhole, width: int, height: int, margin: float,
              cull: bool = True) -> int:
        """Number of Gaussians kept for a camera at ``T_cw`` (4,4) world→camera with ``pinhole``
        (fx, fy, cx, cy) and image size (one host read). Call ``write`` next to fill the buffers."""
        n = len(gaussians)
        d = self.device
        if self._flags is None or self._flags.shape[0] < n:
            cap = max(n, 1024)
            self._flags = wp.zeros(cap, dtype=int, device=d)
            self._offsets = wp.zeros(cap, dtype=int, device=d)
        self._n = n
        T = np.asarray(T_cw, np.float64)
        R = wp.mat33d(*T[:3, :3].reshape(-1))
        t = wp.vec3d(*T[:3, 3])
        self._pose = (R, t, wp.vec4d(*rotmat_to_quat(T[:3, :3]).reshape(4)))
        if n == 0:
            return 0
        fx, fy, cx, cy = (float(v) for v in pinhole)
        flags = self._flags[:n]
        wp.launch(_visible_kernel, dim=n, device=d,
                  inputs=[gaussians.means, gaussians.log_scales, R, t, fx, fy, cx, cy, float(width), float(height),
                          float(margin), int(bool(cull)), flags])
        offsets = self._offsets[:n]
        wp.utils.array_scan(flags, offsets, inclusive=False)
        last = np.concatenate([offsets[n - 1:n].numpy(), flags[n - 1:n].numpy()])
        return int(last[0] + last[1])

    def write(self, gaussians, kept: int, out) -> None:
        """Write the kept Gaussians of the last ``count`` (camera frame, in order) into ``out`` (a
        ``Gaussians`` with fixed buffers of length ≥ kept) and pad the rest of its rows."""
        n_out = len(out)
        if kept > n_out:
            raise ValueError(f"cull: {kept} kept Gaussians do not fit buffers of {n_out}")
        R, t, qr = self._pose
        dim = max(self._n, n_out)
        if dim == 0:
            return
        n = self._n
        g = gaussians
        flags = self._flags if n else wp.zeros(1, dtype=int, device=self.device)
        offsets = self._offsets if n else flags
        wp.launch(_scatter_kernel, dim=dim, device=self.device,
                  inputs=[g.means, g.log_scales, g.quats, g.opacity_logits, g.colors, n, int(kept), flags, offsets,
                          R, t, qr, out.means, out.log_scales, out.quats, out.opacity_logits, out.colors])
