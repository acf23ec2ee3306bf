"""Ray casting of a triangle mesh with per-vertex colours (Warp, CPU or CUDA): the renderer of the sensor-like
benchmark (lsw.io.sensor_bench), whose scene is a mesh fused from real frames rather than lsw.io.synthetic's
procedural room.

One ray per pixel through the pixel centre (u, v) (integer coordinates, OpenCV camera), the closest hit of
``wp.mesh_query_ray``. Per pixel: depth = z of the hit in the camera frame (0 = no hit), the cosine of the
incidence angle (|normal · ray|), the colour interpolated barycentrically from the hit triangle's vertex
colours, and — when a projector offset is given — whether the hit point is hidden from a point light at
``camera + R · projector_offset`` (the structured-light projector's IR shadow): a second ray from the projector
towards the point that meets the mesh more than ``3 mm + 0.5 %`` of the distance before it. No atomics: the
same inputs give the same bytes. :func:`raycast_reference` is the slow NumPy twin (brute-force Möller–Trumbore
over all triangles) for tests.
"""
from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["MeshScene", "raycast", "raycast_reference", "SHADOW_EPS_M", "SHADOW_EPS_REL"]

SHADOW_EPS_M, SHADOW_EPS_REL = 0.003, 0.005   # a projector ray blocked this much short of the point = shadow


@wp.func
def _barycentric(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """Barycentric weights (wa, wb, wc) of ``p`` in triangle abc (p projected onto its plane)."""
    v0 = b - a
    v1 = c - a
    v2 = p - a
    d00 = wp.dot(v0, v0)
    d01 = wp.dot(v0, v1)
    d11 = wp.dot(v1, v1)
    d20 = wp.dot(v2, v0)
    d21 = wp.dot(v2, v1)
    den = d00 * d11 - d01 * d01
    if den <= 0.0:
        return wp.vec3(1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0)
    wb = (d11 * d20 - d01 * d21) / den
    wc = (d00 * d21 - d01 * d20) / den
    return wp.vec3(1.0 - wb - wc, wb, wc)


@wp.kernel
def _cast_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), indices: wp.array(dtype=wp.int32),
                 vcolor: wp.array(dtype=wp.vec3), rot_c2w: wp.array(dtype=wp.mat33),
                 cam_pos: wp.array(dtype=wp.vec3), fx: float, fy: float, cx: float, cy: float, max_t: float,
                 projector: wp.vec3, with_shadow: int, eps_m: float, eps_rel: float,
                 out_depth: wp.array3d(dtype=float), out_cos: wp.array3d(dtype=float),
                 out_rgb: wp.array3d(dtype=wp.vec3), out_shadow: wp.array3d(dtype=wp.int32)):
    f, y, x = wp.tid()
    d_cam = wp.vec3((float(x) - cx) / fx, (float(y) - cy) / fy, 1.0)
    inv_len = 1.0 / wp.length(d_cam)
    d = wp.normalize(rot_c2w[f] * d_cam)
    q = wp.mesh_query_ray(mesh, cam_pos[f], d, max_t)
    out_shadow[f, y, x] = 0
    if not q.result:
        out_depth[f, y, x] = 0.0
        out_cos[f, y, x] = 0.0
        out_rgb[f, y, x] = wp.vec3(0.0, 0.0, 0.0)
        return
    n = wp.normalize(q.normal)
    p = cam_pos[f] + d * q.t
    i0 = indices[q.face * 3]
    i1 = indices[q.face * 3 + 1]
    i2 = indices[q.face * 3 + 2]
    w = _barycentric(p, points[i0], points[i1], points[i2])
    out_depth[f, y, x] = q.t * inv_len
    out_cos[f, y, x] = wp.abs(wp.dot(n, d))
    out_rgb[f, y, x] = w[0] * vcolor[i0] + w[1] * vcolor[i1] + w[2] * vcolor[i2]
    if with_shadow != 0:
        src = cam_pos[f] + rot_c2w[f] * projector
        to_p = p - src
        dist = wp.length(to_p)
        if dist > 1.0e-6:
            reach = dist - (eps_m + eps_rel * dist)
            if reach > 0.0:
                qs = wp.mesh_query_ray(mesh, src, to_p / dist, reach)
                if qs.result:
                    out_shadow[f, y, x] = 1


class MeshScene:
    """A triangle mesh with vertex colours uploaded to one Warp device (BVH built once).

    vertices (V,3) world metres, faces (F,3) integer indices, colors (V,3) float in [0,1] (None = grey)."""

    def __init__(self, vertices, faces, colors=None, device=None):
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"MeshScene: vertices must be finite (V,3) with V > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"MeshScene: faces must be (F,3) indices into {len(v)} vertices, got {f.shape}")
        c = np.full((len(v), 3), 0.5, np.float32) if colors is None else np.ascontiguousarray(colors, np.float32)
        if c.shape != v.shape:
            raise ValueError(f"MeshScene: colors must be (V,3) = {v.shape}, got {c.shape}")
        self.device = wp.get_device(device)
        self.points = wp.array(v, dtype=wp.vec3, device=self.device)
        self.indices = wp.array(f.reshape(-1), dtype=wp.int32, device=self.device)
        self.colors = wp.array(c, dtype=wp.vec3, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        self.max_t = float(2.0 * np.linalg.norm(v.max(0) - v.min(0)) + 100.0)


def raycast(scene: MeshScene, c2w, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
            projector_offset=None, batch: int = 8) -> dict:
    """Ray cast views of ``scene`` from camera-to-world poses ``c2w`` ((4,4) or (N,4,4)) with a pinhole camera.

    projector_offset: (3,) projector centre in camera coordinates [m] for the IR-shadow test, or None (no test).
    Returns dict of float32/bool numpy arrays: depth (N,H,W) m (0 = no hit), cos (N,H,W), rgb (N,H,W,3),
    shadow (N,H,W) bool (all False without a projector)."""
    poses = np.asarray(c2w, np.float64)
    poses = poses[None] if poses.ndim == 2 else poses
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
        raise ValueError(f"raycast: c2w must be finite (N,4,4) poses, got {poses.shape}")
    W, H = int(width), int(height)
    N = len(poses)
    out = {"depth": np.empty((N, H, W), np.float32), "cos": np.empty((N, H, W), np.float32),
           "rgb": np.empty((N, H, W, 3), np.float32), "shadow": np.empty((N, H, W), bool)}
    proj = np.zeros(3) if projector_offset is None else np.asarray(projector_offset, np.float64).reshape(3)
    dev = scene.device
    for s in range(0, N, batch):
        P = poses[s:s + batch]
        B = len(P)
        rot = wp.array(np.ascontiguousarray(P[:, :3, :3], np.float32), dtype=wp.mat33, device=dev)
        pos = wp.array(np.ascontiguousarray(P[:, :3, 3], np.float32), dtype=wp.vec3, device=dev)
        depth = wp.empty((B, H, W), dtype=float, device=dev)
        cos = wp.empty((B, H, W), dtype=float, device=dev)
        rgb = wp.empty((B, H, W), dtype=wp.vec3, device=dev)
        shadow = wp.empty((B, H, W), dtype=wp.int32, device=dev)
        wp.launch(_cast_kernel, dim=(B, H, W),
                  inputs=[scene.mesh.id, scene.points, scene.indices, scene.colors, rot, pos, float(fx), float(fy),
                          float(cx), float(cy), scene.max_t, wp.vec3(*proj.astype(np.float32)),
                          int(projector_offset is not None), SHADOW_EPS_M, SHADOW_EPS_REL],
                  outputs=[depth, cos, rgb, shadow], device=dev)
        out["depth"][s:s + B] = depth.numpy()
        out["cos"][s:s + B] = cos.numpy()
        out["rgb"][s:s + B] = rgb.numpy().reshape(B, H, W, 3)
        out["shadow"][s:s + B] = shadow.numpy().astype(bool)
    return out


# ------------------------------------------------------------------------------------ NumPy reference
def _ray_triangles(o, d, A, E1, E2):
    """Möller–Trumbore: distances (F,) along unit ray (o, d) to every triangle (inf = miss)."""
    pvec = np.cross(d, E2)
    det = (E1 * pvec).sum(1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o - A
    u = (tvec * pvec).sum(1) * inv
    qvec = np.cross(tvec, E1)
    v = (qvec @ d) * inv
    t = (qvec * E2).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, np.inf), u, v


def raycast_reference(vertices, faces, colors, c2w, fx, fy, cx, cy, width, height, projector_offset=None) -> dict:
    """NumPy twin of :func:`raycast` for one pose (4,4) (slow: every ray against every triangle; tests only).
    Returns the same dict with a leading axis of 1."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    C = np.asarray(colors, np.float64)
    T = np.asarray(c2w, np.float64)
    A, B_, Cc = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    E1, E2 = B_ - A, Cc - A
    N = np.cross(E1, E2)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-30)
    H, W = int(height), int(width)
    out = {"depth": np.zeros((1, H, W), np.float32), "cos": np.zeros((1, H, W), np.float32),
           "rgb": np.zeros((1, H, W, 3), np.float32), "shadow": np.zeros((1, H, W), bool)}
    o = T[:3, 3]
    src = o + T[:3, :3] @ (np.zeros(3) if projector_offset is None else np.asarray(projector_offset, np.float64))
    for y in range(H):
        for x in range(W):
            dc = np.array([(x - cx) / fx, (y - cy) / fy, 1.0])
            d = T[:3, :3] @ dc
            d /= np.linalg.norm(d)
            t, u, v = _ray_triangles(o, d, A, E1, E2)
            k = int(np.argmin(t))
            if not np.isfinite(t[k]):
                continue
            out["depth"][0, y, x] = t[k] / np.linalg.norm(dc)
            out["cos"][0, y, x] = abs(N[k] @ d)
            out["rgb"][0, y, x] = (1 - u[k] - v[k]) * C[F[k, 0]] + u[k] * C[F[k, 1]] + v[k] * C[F[k, 2]]
            if projector_offset is not None:
                p = o + d * t[k]
                dist = np.linalg.norm(p - src)
                ts, _, _ = _ray_triangles(src, (p - src) / dist, A, E1, E2)
                out["shadow"][0, y, x] = ts.min() < dist - (SHADOW_EPS_M + SHADOW_EPS_REL * dist)
    return out
