"""The scene of the sensor-like benchmark: a mesh fused from real RGB-D frames with their reference poses,
textured from the registered colour camera, and the camera path to render it along.

``fused_scene_mesh(dataset, color_estimate)``:

1. geometry: projective TSDF fusion (lsw.kernels.tsdf.TSDFVolume, dense grid over the box holding the frames'
   back-projected depth, ``voxel_size`` default 1.2 cm, truncation 4 voxels, depth up to ``depth_max`` m) of every
   ``fuse_stride``-th frame's depth with its reference pose, marching cubes at 0, then ``subdivide`` rounds of
   midpoint subdivision (default 1: vertices every ~6 mm, so the vertex colours can hold texture finer than the
   voxel; the surface is unchanged);
2. colour: every ``color_stride``-th frame's colour image is treated as the image of a *separate* colour camera
   (``color_estimate``: intrinsics and T_color_depth, e.g. fx = fy = 525.5 and 2.56 cm along x for Kinect v1)
   at ``c2w_depth · T_color_depth⁻¹``; the mesh is ray cast from there (lsw.io.mesh_raycast) and each vertex that
   is visible (its depth within max(1 cm, 1 %) of the ray-cast depth at its pixel, at least 12 px inside the
   image) takes the bilinear colour at its projection, weighted by cos(view angle) / z²; the weighted mean over
   frames is its colour (vertices never seen: the mean colour). Projecting through the colour camera rather than
   the depth camera is what keeps the texture from being smeared by the 10–25 px colour/depth offset.

``reference_path(dataset)``: the frames' reference poses (N,4,4). ``make_sensor_benchmark`` (what
``lsw synth OUT --sensor kinect1 --from-frames DIR`` runs): both, then lsw.io.sensor_bench renders the sequence.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from lsw.geometry import invert_pose, project_to_so3
from lsw.io.mesh_raycast import MeshScene, raycast
from lsw.io.types import ColorCamera
from lsw.kernels.tsdf import TSDFVolume

__all__ = ["fused_scene_mesh", "reference_path", "fusion_bounds", "vertex_colors_from_frames",
           "kinect_color_estimate", "make_sensor_benchmark"]

log = logging.getLogger("lsw.eval")


def kinect_color_estimate(width: int = 640, height: int = 480) -> ColorCamera:
    """The published Kinect-v1 colour-camera estimate used to texture 7-Scenes meshes: fx = fy = 525.5 px, principal
    point at the image centre, centre 2.56 cm along the depth camera's +x, no rotation (SOURCE.md of the shared
    7-Scenes frames: the pGT's constant depth-to-colour offset)."""
    from lsw.io.types import Intrinsics

    s = width / 640.0
    K = Intrinsics(525.5 * s, 525.5 * s, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))
    T = np.eye(4)
    T[0, 3] = -0.0256
    return ColorCamera(K, T, "Kinect v1 colour-camera estimate: f 525.5 px, 2.56 cm along +x")


def reference_path(dataset) -> np.ndarray:
    """(N,4,4) reference camera-to-world poses of the dataset's frames, rotations projected onto SO(3)
    (ValueError if one lacks a pose)."""
    poses = dataset.gt_poses
    if poses is None or not np.all(np.isfinite(poses)):
        bad = list(range(len(dataset))) if poses is None else np.nonzero(~np.isfinite(poses).all(axis=(1, 2)))[0]
        raise ValueError(f"{dataset.root}: {len(bad)} frame(s) without a reference pose (first: {bad[0]})")
    poses = np.array(poses, np.float64)
    for T in poses:   # KinectFusion poses are orthonormal to ~1e-4 only
        T[:3, :3] = project_to_so3(T[:3, :3])
    return poses


def fusion_bounds(frames, intr, depth_max: float, stride_px: int = 8, margin: float = 0.1):
    """World box (lo (3,), hi (3,)) holding 99.6 % of the back-projected depth (every ``stride_px``-th pixel,
    depth in (0, depth_max]) of ``frames`` (iterable of (depth (H,W) m, c2w (4,4))), plus ``margin`` m."""
    pts = []
    for depth, c2w in frames:
        v, u = np.mgrid[0:depth.shape[0]:stride_px, 0:depth.shape[1]:stride_px]
        z = depth[::stride_px, ::stride_px]
        m = (z > 0) & (z <= depth_max)
        P = np.stack([(u[m] - intr.cx) / intr.fx * z[m], (v[m] - intr.cy) / intr.fy * z[m], z[m]], 1)
        pts.append(P @ c2w[:3, :3].T + c2w[:3, 3])
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(P) == 0:
        raise ValueError("fusion_bounds: no valid depth in the frames")
    return np.percentile(P, 0.2, axis=0) - margin, np.percentile(P, 99.8, axis=0) + margin


def _vertex_normals(v, f):
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _bilinear(img, x, y):
    H, W = img.shape[:2]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1] + (1 - fx) * fy * img[y0 + 1, x0]
            + fx * fy * img[y0 + 1, x0 + 1])


def vertex_colors_from_frames(vertices, faces, frames, cam: ColorCamera, device=None, border_px: int = 12):
    """(V,3) float32 colours of the mesh from ``frames`` (iterable of (rgb (h,w,3) in [0,1] of the colour camera,
    c2w (4,4) of the *depth* camera)), each seen through ``cam`` at ``c2w · inv(T_color_depth)`` (module doc)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    normals = _vertex_normals(v, f)
    scene = MeshScene(v, f, None, device=device)
    K = cam.intrinsics
    T_dc = invert_pose(cam.T_color_depth)
    acc = np.zeros((len(v), 3))
    wsum = np.zeros(len(v))
    for rgb, c2w in frames:
        c2w_c = np.asarray(c2w, np.float64) @ T_dc
        zbuf = raycast(scene, c2w_c, K.fx, K.fy, K.cx, K.cy, K.width, K.height)["depth"][0]
        T_cw = invert_pose(c2w_c)
        pc = v @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        front = z > 0.1
        x = np.where(front, K.fx * pc[:, 0] / np.where(front, z, 1) + K.cx, -1e9)
        y = np.where(front, K.fy * pc[:, 1] / np.where(front, z, 1) + K.cy, -1e9)
        ok = front & (x >= border_px) & (x < K.width - 1 - border_px) & (y >= border_px) & (y < K.height - 1 - border_px)
        idx = np.nonzero(ok)[0]
        zb = zbuf[np.round(y[idx]).astype(np.int64), np.round(x[idx]).astype(np.int64)]
        vis = (zb > 0) & (np.abs(zb - z[idx]) < np.maximum(0.01, 0.01 * z[idx]))
        idx = idx[vis]
        view = c2w_c[:3, 3] - v[idx]
        cosv = np.abs((normals[idx] * view).sum(1)) / np.maximum(np.linalg.norm(view, axis=1), 1e-9)
        w = cosv / z[idx] ** 2
        acc[idx] += w[:, None] * _bilinear(np.asarray(rgb, np.float64), x[idx], y[idx])
        wsum[idx] += w
    seen = wsum > 0
    out = np.empty((len(v), 3))
    out[seen] = acc[seen] / wsum[seen, None]
    out[~seen] = out[seen].mean(0) if seen.any() else 0.5
    return out.astype(np.float32), seen


def fused_scene_mesh(dataset, color_estimate: ColorCamera, voxel_size: float = 0.012, depth_max: float = 3.5,
                     fuse_stride: int = 1, color_stride: int = 5, subdivide: int = 1, device="cpu"):
    """(vertices (V,3) float64, faces (F,3) int64, colors (V,3) float32, info dict) of the scene seen by
    ``dataset`` (an lsw RGBDDataset whose frames have reference poses), as the module docstring describes."""
    t0 = time.perf_counter()
    intr = dataset.intrinsics
    poses = reference_path(dataset)
    n = len(poses)
    lo, hi = fusion_bounds(((dataset[k].depth, poses[k]) for k in range(0, n, max(1, n // 50))), intr, depth_max)
    vol = TSDFVolume(lo, hi, voxel_size, 4.0 * voxel_size, device=device)
    for k in range(0, n, fuse_stride):
        vol.integrate(dataset[k].depth, None, intr.fx, intr.fy, intr.cx, intr.cy, poses[k], depth_max=depth_max)
    v, f, _ = vol.extract_mesh()
    t_fuse = time.perf_counter() - t0
    log.info("fused %d frames into %s nodes at %.3g m -> %d vertices, %d faces (%.1f s)", vol.num_integrated,
             "x".join(map(str, vol.shape)), voxel_size, len(v), len(f), t_fuse)
    if len(f) == 0:
        raise ValueError(f"{dataset.root}: TSDF fusion produced no surface")
    if subdivide:
        import trimesh

        for _ in range(int(subdivide)):   # midpoint subdivision: finer texture, the same surface
            v, f = trimesh.remesh.subdivide(v, f)
    colors, seen = vertex_colors_from_frames(
        v, f, ((dataset[k].rgb, poses[k]) for k in range(0, n, color_stride)), color_estimate, device=device)
    info = {"frames": n, "fused_frames": int(vol.num_integrated), "fuse_stride": int(fuse_stride),
            "subdivide": int(subdivide),
            "color_frames": len(range(0, n, color_stride)), "voxel_size_m": float(voxel_size),
            "depth_max_m": float(depth_max), "grid": list(vol.shape), "vertices": int(len(v)), "faces": int(len(f)),
            "vertices_coloured": float(seen.mean()), "color_estimate": {
                "fx": color_estimate.intrinsics.fx, "fy": color_estimate.intrinsics.fy,
                "cx": color_estimate.intrinsics.cx, "cy": color_estimate.intrinsics.cy,
                "T_color_depth": color_estimate.T_color_depth.tolist(), "source": color_estimate.source},
            "seconds": {"fuse": t_fuse, "color": time.perf_counter() - t0 - t_fuse}}
    return v, f, colors, info


def _read_colored_mesh(path):
    """(vertices (V,3) float64, faces (F,3) int64, colours (V,3) float32 in [0,1]) of a PLY with vertex colours."""
    from lsw.io.mesh import read_mesh

    m = read_mesh(path)
    c = np.asarray(getattr(m.visual, "vertex_colors", None) if hasattr(m, "visual") else None)
    if c.ndim != 2 or len(c) != len(m.vertices):
        raise ValueError(f"{path}: mesh has no per-vertex colours")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), (c[:, :3] / 255.0).astype(np.float32)


def make_sensor_benchmark(frames_dir, out_dir, *, frames: int | None = None, voxel_size: float = 0.012,
                          fuse_stride: int = 1, color_stride: int = 5, smooth_sigma: float = 0.0, seed: int = 0,
                          jpeg_quality: int | None = None, model=None, device="cpu", overwrite: bool = False,
                          progress=None, max_source_frames: int | None = None, subdivide: int = 1,
                          registered_color: bool = False, mesh_file=None, color_camera: ColorCamera | None = None):
    """Build the sensor-like exact-truth benchmark from real frames: fuse ``frames_dir`` (any lsw dataset with
    reference poses, e.g. 7-Scenes) into a textured mesh (:func:`fused_scene_mesh`, colour through
    :func:`kinect_color_estimate`), take the frames' reference path (continued back and forth to ``frames``,
    smoothed with ``smooth_sigma`` frames; lsw.io.sensor_bench.extend_path / smooth_path) and render it as the
    Kinect-v1-like sensor (lsw.io.sensor_bench.write_sensor_sequence). ``registered_color``: the colour camera
    is the depth camera itself (same intrinsics, identity T_color_depth) — the control that isolates what colour
    misregistration costs. ``mesh_file``: a coloured mesh (e.g. an earlier benchmark's mesh.ply) used instead of
    fusing, so variants of one benchmark share their scene. ``color_camera``: the colour camera's truth other than
    lsw.io.kinect_v1.default_color_camera. Returns (out Path, info dict)."""
    from pathlib import Path

    from lsw.io.datasets import open_dataset
    from lsw.io.sensor_bench import KINECT_DEPTH_INTRINSICS, extend_path, smooth_path, write_sensor_sequence

    if registered_color and color_camera is not None:
        raise ValueError("registered_color and color_camera exclude each other")
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out}: folder is not empty (use --overwrite to replace it)")
    ds = open_dataset(frames_dir, max_frames=max_source_frames)
    if mesh_file is not None:
        v, f, c = _read_colored_mesh(mesh_file)
        info = {"mesh_file": str(Path(mesh_file).resolve()), "vertices": int(len(v)), "faces": int(len(f)),
                "fused_frames": 0, "voxel_size_m": None}
    else:
        estimate = kinect_color_estimate(ds.intrinsics.width, ds.intrinsics.height)
        v, f, c, info = fused_scene_mesh(ds, estimate, voxel_size=voxel_size, fuse_stride=fuse_stride,
                                         color_stride=color_stride, subdivide=subdivide, device=device)
        c = (np.round(np.clip(c, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)   # render what mesh.ply holds
    path = smooth_path(extend_path(reference_path(ds), frames or len(ds)), smooth_sigma)
    info.update({"source_frames": str(Path(frames_dir).resolve()), "source_kind": ds.kind,
                 "path": {"frames": int(len(path)), "from": "the source frames' reference poses",
                          "continued": "back and forth" if len(path) > len(ds) else None,
                          "smooth_sigma_frames": float(smooth_sigma)}})
    cam = ColorCamera(KINECT_DEPTH_INTRINSICS, np.eye(4), "registered: the depth camera") if registered_color \
        else color_camera
    info["registered_color"] = bool(registered_color)
    write_sensor_sequence(out, v, f, c, path, color_camera=cam, seed=seed, model=model, device=device,
                          overwrite=overwrite,
                          progress=progress, jpeg_quality=jpeg_quality, provenance=info)
    return out, info
