"""The sensor-like exact-truth benchmark writer: a vertex-coloured mesh rendered along a camera path as a
Kinect-v1-like RGB-D sensor (lsw.io.kinect_v1), written in the TUM layout lsw reads.

``write_sensor_sequence(out, mesh, c2w, ...)`` ray casts (lsw.io.mesh_raycast, Warp) per frame

* the depth camera at the exact pose ``c2w[i]`` (intrinsics ``depth_intrinsics``, default fx = fy = 585,
  (320, 240), 640x480), with the projector's IR-shadow test; exact depth → disparity noise, 1/8-px
  quantisation and the dropouts of :mod:`lsw.io.kinect_v1`;
* the colour camera at ``c2w[i] · T_color_depth⁻¹`` with its own intrinsics (``color_camera``, default
  :func:`lsw.io.kinect_v1.default_color_camera`) → exposure / white-balance gains of the frame, blur, noise,
  8-bit (PNG, or JPEG with ``jpeg_quality``); pixels whose ray misses the mesh take the nearest hit's colour,
  as a real camera sees *something* there;

and writes ``rgb/``, ``depth/`` (16-bit PNG, 5000 per metre), ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
(the exact depth-camera camera-to-world poses), ``intrinsics.yaml`` (the depth camera), ``color_camera.yaml``
(the exact colour camera, lsw.io.color_camera), ``exposure.txt`` (``index gain_r gain_g gain_b``, linear light),
``mesh.ply`` (the scene) and ``sensor_bench.yaml`` (generator, seed, model parameters, provenance). Colour and
depth carry the same timestamps (i / fps). Deterministic: per-frame draws from ``default_rng([seed, 31337, i])``.
"""
from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import numpy as np

from lsw.geometry import invert_pose
from lsw.io.atomic import atomic_write_bytes, atomic_write_text
from lsw.io.color_camera import FILE_NAME as COLOR_CAMERA_FILE
from lsw.io.color_camera import write_color_camera
from lsw.io.kinect_v1 import (KinectV1Model, apply_color_pipeline, default_color_camera, depth_dropout_mask,
                              disparity_depth, exposure_gains)
from lsw.io.mesh_raycast import MeshScene, raycast
from lsw.io.synthetic import _prepare_folder, _yaml_text, write_tum_lists
from lsw.io.types import ColorCamera, Intrinsics

__all__ = ["write_sensor_sequence", "KINECT_DEPTH_INTRINSICS", "DEPTH_SCALE", "extend_path", "smooth_path"]

log = logging.getLogger("lsw.io")

KINECT_DEPTH_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
DEPTH_SCALE = 5000.0
_OWN_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.yaml", "mesh.ply", COLOR_CAMERA_FILE,
              "exposure.txt", "sensor_bench.yaml")
_FRAME_RE = re.compile(r"^\d{6}\.(png|jpg)$")


def extend_path(c2w, frames: int) -> np.ndarray:
    """The path (N,4,4) cut to ``frames`` or continued back and forth (N-1 … 0 … N-1 …) to reach it."""
    c2w = np.asarray(c2w, np.float64)
    n = len(c2w)
    if frames < 1 or n < 1:
        raise ValueError(f"extend_path: need frames >= 1 and a non-empty path, got {frames} and {n}")
    if n == 1:
        return np.repeat(c2w, frames, axis=0)
    period = 2 * (n - 1)
    k = np.arange(frames) % period
    return c2w[np.where(k < n, k, period - k)]


def smooth_path(c2w, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing (``sigma_frames``) of positions and of sign-aligned quaternions (renormalised)."""
    from scipy.ndimage import gaussian_filter1d

    from lsw.geometry import quat_to_rotmat, rotmat_to_quat

    c2w = np.asarray(c2w, np.float64)
    if sigma_frames <= 0:
        return c2w.copy()
    q = rotmat_to_quat(c2w[:, :3, :3])
    for i in range(1, len(q)):
        if q[i] @ q[i - 1] < 0:
            q[i] = -q[i]
    q = gaussian_filter1d(q, sigma_frames, axis=0, mode="nearest")
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out = c2w.copy()
    out[:, :3, :3] = quat_to_rotmat(q)
    out[:, :3, 3] = gaussian_filter1d(c2w[:, :3, 3], sigma_frames, axis=0, mode="nearest")
    return out


def _encode(img_bgr_or_depth: np.ndarray, ext: str, jpeg_quality=None) -> bytes:
    import cv2

    params = [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, img_bgr_or_depth, params)
    if not ok:
        raise ValueError(f"cv2.imencode failed to encode a {ext} image")
    return buf.tobytes()


def _fill_misses(rgb8: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """The pixels whose colour ray missed the mesh take the colour of the nearest pixel that hit it."""
    from scipy.ndimage import distance_transform_edt

    if not miss.any() or miss.all():
        return rgb8
    _, (iy, ix) = distance_transform_edt(miss, return_indices=True)
    return rgb8[iy, ix]


def _check_args(c2w, K: Intrinsics, cam: ColorCamera, jpeg_quality):
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(c2w) == 0 or not np.all(np.isfinite(c2w)):
        raise ValueError(f"c2w: expected finite (N,4,4) camera-to-world poses, got {c2w.shape}")
    if not isinstance(K, Intrinsics) or not isinstance(cam, ColorCamera):
        raise ValueError("depth_intrinsics / color_camera: expected lsw.io.types.Intrinsics / ColorCamera")
    if jpeg_quality is not None and not (isinstance(jpeg_quality, int) and 1 <= jpeg_quality <= 100):
        raise ValueError(f"jpeg_quality: expected an integer in [1, 100] or None, got {jpeg_quality!r}")
    return c2w


def _render_frames(scene, c2w, idx, K, cam, model, gains, seed):
    """Depth (B,H,W) float32 m and colour (B,h,w,3) uint8 of frames ``idx`` (the sensor model applied)."""
    P = c2w[idx]
    d = raycast(scene, P, K.fx, K.fy, K.cx, K.cy, K.width, K.height, projector_offset=(model.baseline_m, 0.0, 0.0))
    T_dc = invert_pose(cam.T_color_depth)
    Kc = cam.intrinsics
    c = raycast(scene, P @ T_dc, Kc.fx, Kc.fy, Kc.cx, Kc.cy, Kc.width, Kc.height)
    depths, colors = [], []
    for j, i in enumerate(idx):
        rng = np.random.default_rng([int(seed), 31337, int(i)])
        z = disparity_depth(d["depth"][j], K.fx, model, rng)
        drop = depth_dropout_mask(d["depth"][j], z, d["cos"][j], d["shadow"][j], d["rgb"][j], model, rng, seed, int(i))
        depths.append(np.where(drop, 0.0, z).astype(np.float32))
        rgb = apply_color_pipeline(c["rgb"][j], gains[i], model, rng)
        rgb8 = np.round(rgb * 255.0).astype(np.uint8)
        colors.append(_fill_misses(rgb8, c["depth"][j] <= 0))
    return depths, colors


def write_sensor_sequence(out_dir, vertices, faces, colors, c2w, *, depth_intrinsics: Intrinsics = KINECT_DEPTH_INTRINSICS,
                          color_camera: ColorCamera | None = None, model: KinectV1Model | None = None, seed: int = 0,
                          fps: float = 30.0, device=None, overwrite: bool = False, progress=None,
                          jpeg_quality: int | None = None, provenance: dict | None = None, batch: int = 4) -> Path:
    """Render the mesh (vertices (V,3) m, faces (F,3), colors (V,3) in [0,1]) along ``c2w`` (N,4,4) depth-camera
    camera-to-world poses as the Kinect-v1-like sensor and write the sequence to ``out_dir`` (see the module
    docstring). progress: optional callable(done, total); provenance: dict stored in sensor_bench.yaml (where
    the mesh and the path come from). Returns the folder Path; FileExistsError for a non-empty folder without
    ``overwrite``; ValueError for bad arguments."""
    cam = color_camera or default_color_camera(depth_intrinsics.width, depth_intrinsics.height)
    model = model or KinectV1Model()
    c2w = _check_args(c2w, depth_intrinsics, cam, jpeg_quality)
    out = Path(out_dir)
    _prepare_folder(out, overwrite, own_files=_OWN_FILES, frame_re=_FRAME_RE)
    t0 = time.perf_counter()
    scene = MeshScene(vertices, faces, colors, device=device)
    n = len(c2w)
    gains = exposure_gains(n, fps, model, seed)
    ext = ".jpg" if jpeg_quality is not None else ".png"
    for s in range(0, n, batch):
        idx = np.arange(s, min(n, s + batch))
        depths, rgbs = _render_frames(scene, c2w, idx, depth_intrinsics, cam, model, gains, seed)
        for i, z, rgb8 in zip(idx, depths, rgbs):
            d16 = np.round(np.clip(z, 0.0, 65535.0 / DEPTH_SCALE) * DEPTH_SCALE).astype(np.uint16)
            atomic_write_bytes(out / "depth" / f"{i:06d}.png", _encode(d16, ".png"))
            atomic_write_bytes(out / "rgb" / f"{i:06d}{ext}",
                               _encode(np.ascontiguousarray(rgb8[:, :, ::-1]), ext, jpeg_quality))
        if progress is not None:
            progress(int(idx[-1]) + 1, n)
    _write_metadata(out, vertices, faces, colors, c2w, depth_intrinsics, cam, model, gains, seed, fps, ext,
                    jpeg_quality, provenance)
    log.info("sensor-like sequence: %d frames written to %s in %.1f s", n, out, time.perf_counter() - t0)
    return out


def _write_metadata(out, vertices, faces, colors, c2w, K, cam, model, gains, seed, fps, ext, jpeg_quality,
                    provenance):
    from lsw.io.mesh import write_mesh_ply

    n = len(c2w)
    write_tum_lists(out, np.arange(n) / float(fps), c2w, f"lsw sensor-like benchmark, seed {seed}",
                    rgb_ext=ext.lstrip("."))
    atomic_write_text(out / "intrinsics.yaml", _yaml_text({
        "fx": float(K.fx), "fy": float(K.fy), "cx": float(K.cx), "cy": float(K.cy), "width": int(K.width),
        "height": int(K.height), "depth_scale": DEPTH_SCALE}))
    write_color_camera(out / COLOR_CAMERA_FILE, cam)
    lines = ["# per-frame colour gains (linear light): index gain_r gain_g gain_b"]
    lines += [f"{i} {g[0]:.6f} {g[1]:.6f} {g[2]:.6f}" for i, g in enumerate(gains)]
    atomic_write_text(out / "exposure.txt", "\n".join(lines) + "\n")
    write_mesh_ply(out / "mesh.ply", vertices, faces, vertex_colors=colors)
    atomic_write_text(out / "sensor_bench.yaml", _yaml_text({
        "generator": "lsw.io.sensor_bench", "version": 1, "sensor": "kinect1", "seed": int(seed), "frames": n,
        "fps": float(fps), "depth_scale": DEPTH_SCALE, "rgb_format": ext.lstrip("."),
        "jpeg_quality": jpeg_quality, "depth_camera": "intrinsics.yaml; poses = groundtruth.txt (exact)",
        "color_camera": f"{COLOR_CAMERA_FILE} (exact); colour frame pose = c2w · inv(T_color_depth)",
        "model": model.as_dict(), "mesh": {"vertices": int(len(vertices)), "faces": int(len(faces))},
        "provenance": provenance or {}}))
