"""Depth maps of a triangle mesh by ray casting (``wp.Mesh`` BVH, ``wp.mesh_query_ray``), for mesh evaluation.

Pinhole OpenCV camera (x right, y down, z forward; pixel centres at integer coordinates), camera-to-world
poses (4, 4). A pixel's ray leaves the camera centre through ``((u − cx)/fx, (v − cy)/fy, 1)``; its value is
the z (camera frame, metres) of the closest hit within ``max_depth`` along that axis, 0 where the ray misses.
Both faces of a triangle are hit (no back-face culling, as Open3D's renderer with ``mesh_show_back_face``).
"""
from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _raycast_depth(mesh: wp.uint64, rot: wp.array(dtype=wp.mat33), pos: wp.array(dtype=wp.vec3), fx: float,
                   fy: float, cx: float, cy: float, max_depth: float, depth: wp.array3d(dtype=float)):
    f, v, u = wp.tid()
    d_cam = wp.vec3((float(u) - cx) / fx, (float(v) - cy) / fy, 1.0)
    scale = wp.length(d_cam)
    d = rot[f] * (d_cam / scale)
    q = wp.mesh_query_ray(mesh, pos[f], d, max_depth * scale)
    z = float(0.0)
    if q.result:
        z = q.t / scale
    depth[f, v, u] = z


class MeshRaycaster:
    """A mesh on a Warp device for repeated depth rendering. vertices (V, 3) m, faces (F, 3) int."""

    def __init__(self, vertices, faces, device="cpu"):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"mesh vertices must be finite (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"mesh faces must be (F, 3) integers with F > 0, got {f.shape} {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"mesh face indices out of range [0, {len(v)})")
        self.device = wp.get_device(device)
        self.points = wp.array(v.astype(np.float32), dtype=wp.vec3, device=self.device)
        self.indices = wp.array(f.astype(np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)

    def render_depth(self, c2w, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                     max_depth: float = 1.0e6) -> np.ndarray:
        """c2w (4, 4) or (N, 4, 4) -> z-depth (H, W) or (N, H, W) float32 metres, 0 = no hit."""
        T = np.asarray(c2w, dtype=np.float64)
        single = T.ndim == 2
        T = T.reshape(-1, 4, 4)
        if not np.all(np.isfinite(T)):
            raise ValueError("render_depth: c2w contains non-finite values")
        if not (fx > 0 and fy > 0) or int(width) < 1 or int(height) < 1:
            raise ValueError(f"render_depth: bad camera fx={fx} fy={fy} size={width}x{height}")
        rot = wp.array(T[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=self.device)
        pos = wp.array(T[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=self.device)
        out = wp.zeros((T.shape[0], int(height), int(width)), dtype=float, device=self.device)
        wp.launch(_raycast_depth, dim=out.shape, inputs=[self.mesh.id, rot, pos, float(fx), float(fy), float(cx),
                                                          float(cy), float(max_depth)], outputs=[out],
                  device=self.device)
        d = out.numpy()
        return d[0] if single else d
