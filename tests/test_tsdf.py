"""TSDF fusion: depth maps of an analytic sphere on a floor plane (NumPy ray casting) are fused;
the marching-cubes mesh must lie within one voxel of the true surface, cover it, and carry colour."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import make_pose
from lsw.kernels.tsdf import TSDFVolume

CENTER = np.array([0.0, 0.0, 0.0])
RADIUS = 0.3
FLOOR_Y = 0.3          # plane y = +0.3 (OpenCV-style world: y down, the sphere rests on it)
W, H, F = 80, 60, 70.0
VOXEL = 0.02


def look_at(eye, target, down=(0.0, 1.0, 0.0)):
    """c2w of an OpenCV camera at eye looking at target (x right, y down, z forward)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def raycast(c2w):
    """Depth (z in camera, m) and colour of the sphere + floor (nearest hit), 0 where nothing."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d_cam = np.stack([(u - W / 2) / F, (v - H / 2) / F, np.ones_like(u)], -1)  # z = 1
    R, o = c2w[:3, :3], c2w[:3, 3]
    d = d_cam @ R.T
    # sphere |o + t d − c|² = r²
    oc = o - CENTER
    a = np.sum(d * d, -1)
    b = 2 * np.sum(d * oc, -1)
    c = oc @ oc - RADIUS ** 2
    disc = b * b - 4 * a * c
    t_s = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    t_s = np.where(t_s > 0, t_s, np.inf)
    # floor y = FLOOR_Y, within |x|, |z| < 0.45
    with np.errstate(divide="ignore", invalid="ignore"):
        t_p = (FLOOR_Y - o[1]) / d[..., 1]
    hit_p = o + t_p[..., None] * d
    t_p = np.where((t_p > 0) & (np.abs(hit_p[..., 0]) < 0.45) & (np.abs(hit_p[..., 2]) < 0.45), t_p, np.inf)
    t = np.minimum(t_s, t_p)
    depth = np.where(np.isfinite(t), t, 0.0)  # d_cam has z = 1, so t is the camera z
    hit = o + np.where(np.isfinite(t), t, 0)[..., None] * d
    rgb = np.where((t_s <= t_p)[..., None], surface_color(hit), 0.5)
    return depth.astype(np.float32), rgb.astype(np.float32)


def surface_color(p):
    """Sphere colour: 0.5 + 0.5 · unit normal."""
    n = (p - CENTER) / RADIUS
    return np.clip(0.5 + 0.5 * n, 0, 1)


def dist_to_surface(p):
    ds = np.abs(np.linalg.norm(p - CENTER, axis=1) - RADIUS)
    dp = np.abs(p[:, 1] - FLOOR_Y)
    return np.minimum(ds, dp), ds < dp


def test_fused_mesh_lies_on_the_surface(device):
    vol = TSDFVolume([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], VOXEL, trunc=4 * VOXEL, device=device)
    assert vol.shape == (51, 51, 51)
    for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        eye = np.array([1.2 * np.sin(ang), -0.6, 1.2 * np.cos(ang)])
        c2w = look_at(eye, CENTER)
        depth, rgb = raycast(c2w)
        vol.integrate(depth, rgb, F, F, W / 2, H / 2, c2w)
    verts, faces, colors = vol.extract_mesh()
    assert verts.shape[1] == 3 and faces.shape[1] == 3 and colors.shape == verts.shape
    assert faces.shape[0] > 1000 and faces.max() < len(verts)
    dist, on_sphere = dist_to_surface(verts)
    assert dist.max() < VOXEL, f"max distance {dist.max():.4f} m"
    assert np.median(dist) < 0.25 * VOXEL
    # coverage: the visible upper part of the sphere is meshed (points sampled on it have a vertex nearby)
    rng = np.random.default_rng(0)
    s = rng.standard_normal((300, 3))
    s = s / np.linalg.norm(s, axis=1, keepdims=True)
    s = s[s[:, 1] < -0.3] * RADIUS + CENTER   # upper cap (y up is negative), seen by every camera
    nearest = np.min(np.linalg.norm(s[:, None] - verts[None], axis=2), axis=1)
    assert nearest.max() < 1.5 * VOXEL
    # vertex colours on the sphere follow the analytic colour
    err = np.abs(colors[on_sphere] - surface_color(verts[on_sphere]))
    assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.2


def test_plane_only_and_bad_input(device):
    vol = TSDFVolume([-0.3, -0.3, 0.5], [0.3, 0.3, 1.5], 0.025, trunc=0.08, device=device)
    depth = np.full((H, W), 1.0, np.float32)   # fronto-parallel wall at z = 1 m
    depth[:5] = 0.0                            # invalid rows are skipped
    vol.integrate(depth, None, F, F, W / 2, H / 2, np.eye(4))
    verts, faces, colors = vol.extract_mesh()
    assert faces.shape[0] > 100
    assert np.abs(verts[:, 2] - 1.0).max() < 0.025
    with pytest.raises(ValueError, match="c2w"):
        vol.integrate(depth, None, F, F, W / 2, H / 2, np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="rgb"):
        vol.integrate(depth, np.zeros((H, W + 1, 3)), F, F, W / 2, H / 2, np.eye(4))
    with pytest.raises(ValueError, match="fx"):
        vol.integrate(depth, None, 0.0, F, W / 2, H / 2, np.eye(4))
    with pytest.raises(ValueError, match="voxel_size"):
        TSDFVolume([0, 0, 0], [1, 1, 1], -0.1, 0.1, device=device)
    with pytest.raises(ValueError, match="bounds_max"):
        TSDFVolume([0, 0, 0], [1, 0, 1], 0.1, 0.1, device=device)
    empty = TSDFVolume([0, 0, 0], [1, 1, 1], 0.1, 0.3, device=device).extract_mesh()
    assert empty[0].shape == (0, 3) and empty[1].shape == (0, 3)
