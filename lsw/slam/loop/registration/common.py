"""What both keyframe-localisation methods (lsw.slam.loop.registration.gauss_newton and .adam) share: the
view to localise, its checked images, and the residual ε both report. Imports flow one way: common ◀
gauss_newton, adam ◀ register."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LocalizationView:
    """One keyframe to localise: gaussians (lsw.kernels.Gaussians, fixed, on the device), pinhole
    (fx, fy, cx, cy) for its image, rgb (H,W,3) float32, depth (H,W) float32 m, c2w_init (4,4) in the
    Gaussians' frame."""
    gaussians: object
    pinhole: tuple
    rgb: np.ndarray
    depth: np.ndarray
    c2w_init: np.ndarray
    levels: dict | None = None     # optional {factor: (rgb, depth)}: rgb/depth downscaled by factor (cache)


def checked_view_images(view) -> tuple:
    """(rgb (H,W,3) float32, depth (H,W) float32 with non-finite / non-positive → 0) of a
    LocalizationView; ValueError when their shapes do not match."""
    rgb = np.ascontiguousarray(view.rgb, dtype=np.float32)
    depth = np.ascontiguousarray(view.depth, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(f"registration: keyframe rgb {rgb.shape} / depth {depth.shape} do not match")
    return rgb, np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def render_residual(color, depth, alpha, rgb, target, n_valid: int, exposure, cfg) -> float:
    """ε of a render (host arrays: color (H,W,3), depth, alpha (H,W)) against a keyframe (rgb (H,W,3),
    target depth (H,W), n_valid of its depths > 0): Σ w·(c_w·Σ_c|Î−I| + d_w·|D̂−D|) / Σ w (w = α^p, 0
    without valid depth), so that a view that drifted off the other submap does not look good; inf if
    the weight covers less than ``min_coverage`` of the valid-depth pixels. exposure (6,) or None;
    cfg: a RegistrationConfig."""
    valid = target > 0
    a = np.clip(alpha, 0.0, 1.0)
    w = np.where(valid & (a > cfg.min_alpha), a ** cfg.alpha_power if cfg.alpha_power > 0 else 1.0, 0.0)
    if exposure is not None:
        ex = np.asarray(exposure, dtype=np.float64)
        color = np.exp(ex[:3]) * color + ex[3:]
    err = cfg.color_weight * np.abs(color - rgb).sum(-1) + cfg.depth_weight * np.abs(depth - target)
    wsum = float(w.sum())
    if wsum <= 0 or wsum < cfg.min_coverage * n_valid:
        return float("inf")
    return float((w * err).sum() / wsum)
