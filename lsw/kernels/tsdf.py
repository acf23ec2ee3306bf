"""Projective TSDF fusion of depth (+ colour) maps on a dense voxel grid, and mesh extraction.

Grid: nodes at ``bounds_min + (i, j, k) · voxel_size`` for i < nx = floor(extent / voxel) + 1 (etc.),
world frame, metres. Per node: truncated signed distance normalised to [−1, 1] (positive in front
of the surface, i.e. in observed free space), an integration weight (number of observations) and
an RGB colour. Integration is projective (as KinectFusion / Open3D): a node is projected into the
depth map (nearest pixel, OpenCV camera, pixel centres at integer coordinates), ``sdf = d − z``
along the optical axis; nodes with ``sdf < −trunc`` (hidden behind the surface) or without valid
depth are left alone, the others get ``tsdf ← (W·tsdf + min(1, sdf/trunc)) / (W + 1)``,
``colour ← (W·colour + rgb) / (W + 1)``, ``W ← W + 1``.

Meshing: marching cubes (``wp.MarchingCubes``) at tsdf = 0 on the whole grid, where unobserved
nodes hold +1; triangles touching an edge with an unobserved end node (the spurious surface at the
border of the observed band) are dropped, vertex colours are interpolated along the vertex's edge.

Memory: 20 bytes per node (a 5 m × 5 m × 3 m room at 2 cm: 9.5 M nodes, 190 MB).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from lsw.geometry import check_rigid, invert_pose

wp.set_module_options({"enable_backward": False})


@wp.func
def tsdf_observation(p: wp.vec3, depth: wp.array2d(dtype=float), R_cw: wp.mat33, t_cw: wp.vec3, fx: float,
                     fy: float, cx: float, cy: float, trunc: float, depth_max: float):
    """The projective TSDF observation of world point ``p`` [m] in a depth image (camera ``R_cw``, ``t_cw``,
    nearest pixel): vec3(truncated SDF / trunc clipped to ≤ 1, pixel column, pixel row); column −1 when
    ``p`` is not observed (behind the camera, off the image, invalid or farther than depth_max, or more
    than ``trunc`` behind the surface). Shared by the dense and the sparse (block) volumes."""
    pc = R_cw * p + t_cw
    z = pc[2]
    none = wp.vec3(0.0, -1.0, -1.0)
    if z <= 1.0e-6:
        return none
    px = int(wp.floor(fx * pc[0] / z + cx + 0.5))
    py = int(wp.floor(fy * pc[1] / z + cy + 0.5))
    if px < 0 or py < 0 or px >= depth.shape[1] or py >= depth.shape[0]:
        return none
    d = depth[py, px]
    if d <= 0.0 or d > depth_max:
        return none
    sdf = d - z
    if sdf < -trunc:
        return none
    return wp.vec3(wp.min(1.0, sdf / trunc), float(px), float(py))


@wp.func
def running_mean(mean: Any, w_old: float, obs: Any):
    """(W·mean + obs) / (W + 1): a node's TSDF or colour after one more observation (dense and sparse)."""
    return (w_old * mean + obs) / (w_old + 1.0)


@wp.kernel
def _integrate(tsdf: wp.array3d(dtype=float), weight: wp.array3d(dtype=float),
               color: wp.array3d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
               rgb: wp.array2d(dtype=wp.vec3), use_rgb: int, origin: wp.vec3, voxel: float,
               R_cw: wp.mat33, t_cw: wp.vec3, fx: float, fy: float, cx: float, cy: float,
               trunc: float, depth_max: float):
    i, j, k = wp.tid()
    p = origin + voxel * wp.vec3(float(i), float(j), float(k))
    o = tsdf_observation(p, depth, R_cw, t_cw, fx, fy, cx, cy, trunc, depth_max)
    if o[1] < 0.0:
        return
    w_old = weight[i, j, k]
    tsdf[i, j, k] = running_mean(tsdf[i, j, k], w_old, o[0])
    if use_rgb != 0:
        color[i, j, k] = running_mean(color[i, j, k], w_old, rgb[int(o[2]), int(o[1])])
    weight[i, j, k] = w_old + 1.0


@wp.kernel
def _vertex_attrs(verts: wp.array(dtype=wp.vec3), weight: wp.array3d(dtype=float),
                  color: wp.array3d(dtype=wp.vec3), origin: wp.vec3, voxel: float,
                  valid: wp.array(dtype=wp.int32), vcolor: wp.array(dtype=wp.vec3)):
    """Trilinear colour at each vertex; valid = all nodes with trilinear weight > 1e-4 observed."""
    t = wp.tid()
    g = (verts[t] - origin) / voxel
    nx = weight.shape[0]
    ny = weight.shape[1]
    nz = weight.shape[2]
    i0 = wp.clamp(int(wp.floor(g[0])), 0, nx - 2)
    j0 = wp.clamp(int(wp.floor(g[1])), 0, ny - 2)
    k0 = wp.clamp(int(wp.floor(g[2])), 0, nz - 2)
    f = wp.vec3(g[0] - float(i0), g[1] - float(j0), g[2] - float(k0))
    ok = int(1)
    c = wp.vec3(0.0)
    for corner in range(8):
        di = corner & 1
        dj = (corner >> 1) & 1
        dk = (corner >> 2) & 1
        wx = wp.where(di == 1, f[0], 1.0 - f[0])
        wy = wp.where(dj == 1, f[1], 1.0 - f[1])
        wz = wp.where(dk == 1, f[2], 1.0 - f[2])
        wc = wx * wy * wz
        if wc > 1.0e-4:
            if weight[i0 + di, j0 + dj, k0 + dk] <= 0.0:
                ok = 0
            c += wc * color[i0 + di, j0 + dj, k0 + dk]
    valid[t] = ok
    vcolor[t] = c


class TSDFVolume:
    """Dense TSDF volume on a Warp device.

    bounds_min, bounds_max: (3,) world corners (m); voxel_size (m) > 0; trunc: truncation
    distance (m) > 0 (typically 3–5 voxels); device: Warp device ("cpu", "cuda:0").
    """

    def __init__(self, bounds_min, bounds_max, voxel_size: float, trunc: float, device="cpu"):
        lo = np.asarray(bounds_min, dtype=np.float64).reshape(-1)
        hi = np.asarray(bounds_max, dtype=np.float64).reshape(-1)
        if lo.shape != (3,) or not np.all(np.isfinite(lo)):
            raise ValueError(f"bounds_min: expected 3 finite numbers, got {bounds_min!r}")
        if hi.shape != (3,) or not np.all(np.isfinite(hi)):
            raise ValueError(f"bounds_max: expected 3 finite numbers, got {bounds_max!r}")
        if np.any(hi <= lo):
            raise ValueError(f"bounds_max: must exceed bounds_min on every axis ({hi} vs {lo})")
        voxel_size = float(voxel_size)
        trunc = float(trunc)
        if not np.isfinite(voxel_size) or voxel_size <= 0.0:
            raise ValueError(f"voxel_size: must be > 0, got {voxel_size}")
        if not np.isfinite(trunc) or trunc <= 0.0:
            raise ValueError(f"trunc: must be > 0, got {trunc}")
        dims = np.floor((hi - lo) / voxel_size + 1e-9).astype(np.int64) + 1
        if np.any(dims < 2):
            raise ValueError("bounds_min/bounds_max: the box must span at least one voxel per axis")
        if int(np.prod(dims)) > 2 ** 31 - 1:
            raise ValueError(f"voxel_size: {voxel_size} m gives {int(np.prod(dims))} nodes "
                             "(more than 2^31); use a larger voxel or a smaller box")
        self.device = wp.get_device(device)
        self.origin = lo
        self.voxel_size = voxel_size
        self.trunc = trunc
        self.shape = tuple(int(d) for d in dims)
        self.tsdf = wp.full(self.shape, 1.0, dtype=float, device=self.device)
        self.weight = wp.zeros(self.shape, dtype=float, device=self.device)
        self.color = wp.zeros(self.shape, dtype=wp.vec3, device=self.device)
        self._dummy_rgb = wp.zeros((1, 1), dtype=wp.vec3, device=self.device)
        self.num_integrated = 0

    @property
    def bounds_max(self) -> np.ndarray:
        return self.origin + self.voxel_size * (np.asarray(self.shape) - 1)

    def _image(self, a, name, dtype, shape=None):
        if isinstance(a, wp.array):
            want_ndim = 2
            if a.dtype != dtype or a.ndim != want_ndim:
                raise ValueError(f"{name}: expected a 2-D wp.array of {wp.types.type_repr(dtype)}")
            if a.device != self.device:
                raise ValueError(f"{name}: on device {a.device}, volume is on {self.device}")
            arr = a
        else:
            n = np.asarray(a)
            comps = 1 if dtype == wp.float32 else 3
            ok = n.ndim == 2 if comps == 1 else (n.ndim == 3 and n.shape[2] == 3)
            if not ok:
                raise ValueError(f"{name}: expected shape (H, W{'' if comps == 1 else ', 3'}), "
                                 f"got {n.shape}")
            arr = wp.array(np.ascontiguousarray(n, dtype=np.float32), dtype=dtype, device=self.device)
        if shape is not None and tuple(arr.shape) != tuple(shape):
            raise ValueError(f"{name}: shape {tuple(arr.shape)} does not match depth {tuple(shape)}")
        if arr.shape[0] == 0 or arr.shape[1] == 0:
            raise ValueError(f"{name}: empty image")
        return arr

    def integrate(self, depth, rgb, fx: float, fy: float, cx: float, cy: float, c2w,
                  depth_max: float | None = None):
        """Fuse one frame. depth: (H, W) metres (0 = invalid); rgb: (H, W, 3) in [0, 1] or None;
        fx, fy, cx, cy: pinhole intrinsics (px); c2w: (4, 4) camera-to-world; depth_max: ignore
        depth beyond it (m), None = no limit. numpy or Warp arrays (vec3 for rgb) on the device."""
        d_arr = self._image(depth, "depth", wp.float32)
        rgb_arr = self._image(rgb, "rgb", wp.vec3, d_arr.shape) if rgb is not None else self._dummy_rgb
        for name, val in (("fx", fx), ("fy", fy)):
            if not np.isfinite(val) or val <= 0:
                raise ValueError(f"{name}: focal length must be > 0, got {val}")
        for name, val in (("cx", cx), ("cy", cy)):
            if not np.isfinite(val):
                raise ValueError(f"{name}: must be finite, got {val}")
        T_cw = invert_pose(check_rigid(c2w, "c2w"))
        dmax = float("inf") if depth_max is None else float(depth_max)
        if not dmax > 0:
            raise ValueError(f"depth_max: must be > 0, got {depth_max}")
        wp.launch(_integrate, dim=self.shape,
                  inputs=[self.tsdf, self.weight, self.color, d_arr, rgb_arr, int(rgb is not None),
                          wp.vec3(*self.origin.astype(np.float32)), self.voxel_size,
                          wp.mat33(*T_cw[:3, :3].astype(np.float32).ravel()),
                          wp.vec3(*T_cw[:3, 3].astype(np.float32)), float(fx), float(fy),
                          float(cx), float(cy), self.trunc, min(dmax, 3.0e38)],
                  device=self.device)
        self.num_integrated += 1

    def extract_mesh(self):
        """Marching cubes at tsdf = 0. Returns (vertices (V, 3) float64 world m, faces (F, 3) int64,
        colors (V, 3) float32 in [0, 1]); empty arrays when nothing was observed."""
        if self.num_integrated == 0:
            return empty_mesh()
        return extract_mesh_from_grid(self.tsdf, self.weight, self.color, self.origin, self.voxel_size)


def empty_mesh():
    """(vertices (0, 3) float64, faces (0, 3) int64, colors (0, 3) float32)."""
    return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32)


def extract_mesh_from_grid(tsdf: wp.array, weight: wp.array, color: wp.array, origin, voxel_size: float):
    """Marching cubes at tsdf = 0 on one dense grid (Warp 3-D arrays on one device; node (i, j, k) at
    ``origin + (i, j, k) · voxel_size``), dropping triangles that touch an unobserved node (weight 0), vertex
    colours trilinear. Returns (vertices (V, 3) float64, faces (F, 3) int64, colors (V, 3) float32)."""
    origin = np.asarray(origin, dtype=np.float64)
    shape = np.asarray(tsdf.shape)
    lower = wp.vec3(*origin.astype(np.float32))
    upper = wp.vec3(*(origin + voxel_size * (shape - 1)).astype(np.float32))
    device = tsdf.device
    verts, indices = wp.MarchingCubes.extract(tsdf, 0.0, lower=lower, upper=upper)
    n_v = verts.shape[0]
    if n_v == 0 or indices.shape[0] == 0:
        return empty_mesh()
    valid = wp.zeros(n_v, dtype=wp.int32, device=device)
    vcol = wp.zeros(n_v, dtype=wp.vec3, device=device)
    wp.launch(_vertex_attrs, dim=n_v, inputs=[verts, weight, color, lower, float(voxel_size)],
              outputs=[valid, vcol], device=device)
    v = verts.numpy().astype(np.float64)
    c = np.clip(vcol.numpy(), 0.0, 1.0).astype(np.float32)
    f = indices.numpy().reshape(-1, 3).astype(np.int64)
    ok = valid.numpy().astype(bool)
    f = f[ok[f].all(axis=1)]
    if f.shape[0] == 0:
        return empty_mesh()
    used = np.unique(f)
    remap = np.full(n_v, -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    return v[used], remap[f], c[used]
