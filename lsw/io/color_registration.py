"""Colour registration onto the depth camera: resample the colour image of an unregistered RGB-D
sensor (Kinect v1, a RealSense without alignment) on the depth camera's pixel grid.

``register_color(rgb, depth, depth_intrinsics, color_camera)`` -> ``(rgb_on_depth, valid)``:

1. **hole fill** — a depth pixel without a measurement takes, of the first valid depth met along
   each of the 8 pixel directions within ``fill_radius`` pixels, the farthest (the background side:
   a structured-light sensor's holes are mostly the IR shadow beside a foreground edge); none within
   the radius: the mean valid depth of the frame (1 m if the frame has none). The filled depth only
   says where to sample colour so the image stays whole; those pixels are marked not valid.
2. **z-buffer** — every valid depth pixel, back-projected with the depth K and moved by
   ``T_color_depth``, is splatted into the colour image (the 2x2 pixels around its projection) with an
   atomic minimum of its colour-camera z.
3. **sample** — every depth pixel (filled depth where it has none) is projected into the colour
   image and the colour sampled bilinearly (pixel centres at integer coordinates). ``valid`` is
   true where the pixel had a depth measurement, lands inside the colour image (``0 <= u <= W-1``,
   ``0 <= v <= H-1``; outside, the nearest edge sample is taken) and is not occluded: its z is at
   most ``occlusion_abs + occlusion_rel * z`` behind the z-buffer at its nearest colour pixel.

Warp kernels (any Warp device; on the CPU Warp runs one thread per launch), device buffers cached
per (device, sizes) and per thread (the loaders decode frames in background threads).
:func:`register_color_reference` is the NumPy implementation of the same steps (slow; tests check
that they agree). All images float32; depth in metres, 0 = no measurement.
"""
from __future__ import annotations

import threading

import numpy as np
import warp as wp

from lsw.io.types import ColorCamera, Intrinsics

__all__ = ["register_color", "register_color_reference", "FILL_RADIUS", "OCCLUSION_ABS", "OCCLUSION_REL"]

FILL_RADIUS = 32          # pixels searched along each direction for a hole's fill depth
OCCLUSION_ABS = 0.02      # [m] a depth pixel is occluded if it lies more than abs + rel * z ...
OCCLUSION_REL = 0.02      # ... behind the z-buffer of the colour camera
_Z_MIN = wp.constant(1e-6)  # [m] points closer to (or behind) the colour camera's plane project nowhere
_Z_EMPTY = wp.constant(1e30)


# ----------------------------------------------------------------------------------------- kernels
@wp.kernel
def _row_depth_sums(depth: wp.array2d(dtype=float), sums: wp.array(dtype=wp.vec2)):
    """Per row: (sum of valid depths, their count) — serial in x, so the result is deterministic."""
    y = wp.tid()
    s = float(0.0)
    n = float(0.0)
    for x in range(depth.shape[1]):
        d = depth[y, x]
        if d > 0.0:
            s += d
            n += 1.0
    sums[y] = wp.vec2(s, n)


@wp.kernel
def _mean_depth(sums: wp.array(dtype=wp.vec2), mean: wp.array(dtype=float)):
    """One thread: the mean valid depth from the row sums (1 m without any)."""
    s = float(0.0)
    n = float(0.0)
    for y in range(sums.shape[0]):
        s += sums[y][0]
        n += sums[y][1]
    if n > 0.0:
        mean[0] = s / n
    else:
        mean[0] = 1.0


@wp.kernel
def _fill_depth(depth: wp.array2d(dtype=float), radius: int, fallback: wp.array(dtype=float),
                filled: wp.array2d(dtype=float)):
    y, x = wp.tid()
    d = depth[y, x]
    if d > 0.0:
        filled[y, x] = d
        return
    h = depth.shape[0]
    w = depth.shape[1]
    best = float(0.0)
    for k in range(9):
        if k != 4:
            dx = k % 3 - 1
            dy = k / 3 - 1
            for s in range(1, radius + 1):
                xx = x + s * dx
                yy = y + s * dy
                if xx < 0 or xx >= w or yy < 0 or yy >= h:
                    break
                v = depth[yy, xx]
                if v > 0.0:
                    best = wp.max(best, v)
                    break
    if best == 0.0:
        best = fallback[0]
    filled[y, x] = best


@wp.func
def _to_color(x: int, y: int, d: float, k_depth: wp.vec4, R: wp.mat33, t: wp.vec3) -> wp.vec3:
    """Depth pixel (x, y) at depth d -> the point in colour-camera coordinates."""
    p = wp.vec3((float(x) - k_depth[2]) / k_depth[0] * d, (float(y) - k_depth[3]) / k_depth[1] * d, d)
    return R * p + t


@wp.kernel
def _splat_zbuffer(depth: wp.array2d(dtype=float), k_depth: wp.vec4, R: wp.mat33, t: wp.vec3, k_color: wp.vec4,
                   zbuf: wp.array2d(dtype=float)):
    y, x = wp.tid()
    d = depth[y, x]
    if d <= 0.0:
        return
    q = _to_color(x, y, d, k_depth, R, t)
    if q[2] <= _Z_MIN:
        return
    u = k_color[0] * q[0] / q[2] + k_color[2]
    v = k_color[1] * q[1] / q[2] + k_color[3]
    u0 = int(wp.floor(u))
    v0 = int(wp.floor(v))
    for j in range(2):
        for i in range(2):
            uu = u0 + i
            vv = v0 + j
            if uu >= 0 and uu < zbuf.shape[1] and vv >= 0 and vv < zbuf.shape[0]:
                wp.atomic_min(zbuf, vv, uu, q[2])


@wp.kernel
def _sample_color(depth: wp.array2d(dtype=float), filled: wp.array2d(dtype=float), color: wp.array2d(dtype=wp.vec3),
                  zbuf: wp.array2d(dtype=float), k_depth: wp.vec4, R: wp.mat33, t: wp.vec3, k_color: wp.vec4,
                  occ_abs: float, occ_rel: float, out: wp.array2d(dtype=wp.vec3), valid: wp.array2d(dtype=wp.uint8)):
    y, x = wp.tid()
    d0 = depth[y, x]
    q = _to_color(x, y, filled[y, x], k_depth, R, t)
    hc = color.shape[0]
    wc = color.shape[1]
    u = k_color[2]
    v = k_color[3]
    ok = q[2] > _Z_MIN
    if ok:
        u = k_color[0] * q[0] / q[2] + k_color[2]
        v = k_color[1] * q[1] / q[2] + k_color[3]
        ok = u >= 0.0 and u <= float(wc - 1) and v >= 0.0 and v <= float(hc - 1)
    uc = wp.clamp(u, 0.0, float(wc - 1))
    vc = wp.clamp(v, 0.0, float(hc - 1))
    x0 = wp.min(int(wp.floor(uc)), wc - 2)
    y0 = wp.min(int(wp.floor(vc)), hc - 2)
    ax = uc - float(x0)
    ay = vc - float(y0)
    top = color[y0, x0] * (1.0 - ax) + color[y0, x0 + 1] * ax
    bottom = color[y0 + 1, x0] * (1.0 - ax) + color[y0 + 1, x0 + 1] * ax
    out[y, x] = top * (1.0 - ay) + bottom * ay
    if ok and d0 > 0.0:
        zb = zbuf[int(wp.floor(vc + 0.5)), int(wp.floor(uc + 0.5))]
        ok = q[2] <= zb + occ_abs + occ_rel * q[2]
    else:
        ok = False
    valid[y, x] = wp.uint8(1) if ok else wp.uint8(0)


# ------------------------------------------------------------------------------------------ checks
def _check_inputs(rgb, depth, depth_intrinsics: Intrinsics, color_camera: ColorCamera):
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    kc, kd = color_camera.intrinsics, depth_intrinsics
    if rgb.shape != (kc.height, kc.width, 3):
        raise ValueError(f"register_color: colour image is {rgb.shape}, the colour camera expects "
                         f"({kc.height}, {kc.width}, 3)")
    if depth.shape != (kd.height, kd.width):
        raise ValueError(f"register_color: depth is {depth.shape}, the depth intrinsics expect ({kd.height}, {kd.width})")
    if min(kc.width, kc.height) < 2:
        raise ValueError(f"register_color: colour image {kc.width}x{kc.height} is too small (>= 2x2)")
    return rgb, depth


def _params(depth_intrinsics: Intrinsics, color_camera: ColorCamera):
    kd, kc = depth_intrinsics, color_camera.intrinsics
    T = color_camera.T_color_depth
    return (np.array([kd.fx, kd.fy, kd.cx, kd.cy], np.float32), T[:3, :3].astype(np.float32),
            T[:3, 3].astype(np.float32), np.array([kc.fx, kc.fy, kc.cx, kc.cy], np.float32))


# ------------------------------------------------------------------------------------------ kernel path
class _Buffers:
    """Device buffers of one (device, depth size, colour size)."""

    def __init__(self, device, hd, wd, hc, wc):
        self.depth = wp.empty((hd, wd), dtype=float, device=device)
        self.filled = wp.empty((hd, wd), dtype=float, device=device)
        self.color = wp.empty((hc, wc), dtype=wp.vec3, device=device)
        self.zbuf = wp.empty((hc, wc), dtype=float, device=device)
        self.row_sums = wp.empty(hd, dtype=wp.vec2, device=device)
        self.mean = wp.empty(1, dtype=float, device=device)
        self.out = wp.empty((hd, wd), dtype=wp.vec3, device=device)
        self.valid = wp.empty((hd, wd), dtype=wp.uint8, device=device)


_local = threading.local()
_load_lock = threading.Lock()
_loaded: set = set()


def _buffers(device, hd, wd, hc, wc) -> _Buffers:
    cache = getattr(_local, "buffers", None)
    if cache is None:
        cache = _local.buffers = {}
    key = (str(device), hd, wd, hc, wc)
    if key not in cache:
        with _load_lock:        # compile / load the module once, not from two loader threads at a time
            if str(device) not in _loaded:
                wp.load_module(device=device)
                _loaded.add(str(device))
        cache[key] = _Buffers(device, hd, wd, hc, wc)
    return cache[key]


def register_color(rgb, depth, depth_intrinsics: Intrinsics, color_camera: ColorCamera, device="cpu", *,
                   fill_radius: int = FILL_RADIUS, occlusion_abs: float = OCCLUSION_ABS,
                   occlusion_rel: float = OCCLUSION_REL) -> tuple[np.ndarray, np.ndarray]:
    """Resample the colour image on the depth camera's grid (module docstring).

    rgb: (Hc,Wc,3) float32 colour image of ``color_camera.intrinsics``' size; depth: (Hd,Wd) float32
    metres of ``depth_intrinsics``' size, 0 = none. Returns (rgb_on_depth (Hd,Wd,3) float32,
    valid (Hd,Wd) bool). ValueError on sizes that do not match the cameras."""
    rgb, depth = _check_inputs(rgb, depth, depth_intrinsics, color_camera)
    device = wp.get_device(device)
    hd, wd = depth.shape
    hc, wc = rgb.shape[:2]
    b = _buffers(device, hd, wd, hc, wc)
    kd, R, t, kc = _params(depth_intrinsics, color_camera)
    kd, R, t, kc = wp.vec4(*kd), wp.mat33(*R.reshape(-1)), wp.vec3(*t), wp.vec4(*kc)
    b.depth.assign(depth)
    b.color.assign(rgb.reshape(hc, wc, 3))
    b.zbuf.fill_(_Z_EMPTY)
    wp.launch(_row_depth_sums, dim=hd, inputs=[b.depth], outputs=[b.row_sums], device=device)
    wp.launch(_mean_depth, dim=1, inputs=[b.row_sums], outputs=[b.mean], device=device)
    wp.launch(_fill_depth, dim=(hd, wd), inputs=[b.depth, int(fill_radius), b.mean], outputs=[b.filled], device=device)
    wp.launch(_splat_zbuffer, dim=(hd, wd), inputs=[b.depth, kd, R, t, kc], outputs=[b.zbuf], device=device)
    wp.launch(_sample_color, dim=(hd, wd),
              inputs=[b.depth, b.filled, b.color, b.zbuf, kd, R, t, kc, float(occlusion_abs), float(occlusion_rel)],
              outputs=[b.out, b.valid], device=device)
    out = b.out.numpy().reshape(hd, wd, 3).copy()
    return out, b.valid.numpy().astype(bool)


# ------------------------------------------------------------------------------------ NumPy reference
def _fill_reference(depth: np.ndarray, radius: int) -> np.ndarray:
    h, w = depth.shape
    valid = depth > 0
    mean = np.float32(depth[valid].astype(np.float64).mean()) if valid.any() else np.float32(1.0)
    best = np.zeros_like(depth)
    ys, xs = np.nonzero(~valid)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            found = np.zeros(len(ys), np.float32)
            alive = np.ones(len(ys), bool)
            for s in range(1, radius + 1):
                yy, xx = ys + s * dy, xs + s * dx
                alive &= (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
                v = np.where(alive, depth[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], 0.0)
                hit = alive & (v > 0)
                found[hit] = v[hit]
                alive &= ~hit
            best[ys, xs] = np.maximum(best[ys, xs], found)
    filled = depth.copy()
    filled[ys, xs] = np.where(best[ys, xs] > 0, best[ys, xs], mean)
    return filled


def _project_reference(filled, kd, R, t, kc):
    h, w = filled.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    p = np.stack([(x - kd[2]) / kd[0] * filled, (y - kd[3]) / kd[1] * filled, filled], -1)
    q = p @ R.T + t
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > _Z_MIN, kc[0] * q[..., 0] / z + kc[2], kc[2]).astype(np.float32)
        v = np.where(z > _Z_MIN, kc[1] * q[..., 1] / z + kc[3], kc[3]).astype(np.float32)
    return u, v, z


def register_color_reference(rgb, depth, depth_intrinsics: Intrinsics, color_camera: ColorCamera, *,
                             fill_radius: int = FILL_RADIUS, occlusion_abs: float = OCCLUSION_ABS,
                             occlusion_rel: float = OCCLUSION_REL) -> tuple[np.ndarray, np.ndarray]:
    """NumPy implementation of :func:`register_color` (same steps, same results up to float rounding)."""
    rgb, depth = _check_inputs(rgb, depth, depth_intrinsics, color_camera)
    kd, R, t, kc = _params(depth_intrinsics, color_camera)
    hc, wc = rgb.shape[:2]
    filled = _fill_reference(depth, int(fill_radius))
    u, v, z = _project_reference(filled, kd, R, t, kc)
    has = depth > 0
    zbuf = np.full(hc * wc, _Z_EMPTY, np.float32)
    src = has & (z > _Z_MIN)
    u0, v0, zs = np.floor(u[src]).astype(np.int64), np.floor(v[src]).astype(np.int64), z[src]
    for j in (0, 1):
        for i in (0, 1):
            uu, vv = u0 + i, v0 + j
            ins = (uu >= 0) & (uu < wc) & (vv >= 0) & (vv < hc)
            np.minimum.at(zbuf, vv[ins] * wc + uu[ins], zs[ins])
    zbuf = zbuf.reshape(hc, wc)
    inside = (z > _Z_MIN) & (u >= 0) & (u <= wc - 1) & (v >= 0) & (v <= hc - 1)
    uc, vc = np.clip(u, 0, wc - 1), np.clip(v, 0, hc - 1)
    x0 = np.minimum(np.floor(uc).astype(np.int64), wc - 2)
    y0 = np.minimum(np.floor(vc).astype(np.int64), hc - 2)
    ax, ay = (uc - x0)[..., None], (vc - y0)[..., None]
    top = rgb[y0, x0] * (1 - ax) + rgb[y0, x0 + 1] * ax
    bottom = rgb[y0 + 1, x0] * (1 - ax) + rgb[y0 + 1, x0 + 1] * ax
    out = (top * (1 - ay) + bottom * ay).astype(np.float32)
    zb = zbuf[np.floor(vc + 0.5).astype(np.int64), np.floor(uc + 0.5).astype(np.int64)]
    valid = has & inside & (z <= zb + occlusion_abs + occlusion_rel * z)
    return out, valid
