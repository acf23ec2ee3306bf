"""A Kinect-v1-like RGB-D sensor model (host NumPy, seeded): what the sensor-like benchmark
(lsw.io.sensor_bench) applies to exact ray-cast depth and colour.

Depth (structured light: an IR projector ``baseline_m`` along the IR camera's +x, depth from disparity
``d = f·b / z`` in pixels of the IR camera, focal length f = the depth camera's fx):

* axial noise: Gaussian in disparity, so that ``sigma_z(z) = sigma_z_coeff · z²`` *including* the quantisation
  below (Khoshelham & Elberink 2012, Sensors 12(2):1437: random error grows with z², "a few millimetres up to
  about 4 cm at the maximum range" of 5 m; sigma_z ≈ 1.43e-3 z² m). The disparity noise has
  ``sigma_d = sqrt((c·f·b)² − q²/12)`` px with q the disparity step; it is spatially correlated over
  ``noise_correlation_px`` (Gaussian filter of white noise, renormalised to unit variance), as block matching is;
* disparity quantisation: the sensor reports disparity in steps of ``disparity_step_px`` = 1/8 px
  (the ROS kinect_calibration technical notes, Konolige & Mihelich 2011; the real 7-Scenes depth shows steps
  z²/346, scripts/sensor_bench_stats.py), so depth comes in steps ``z²·q/(f·b)`` (1/8 px, f = 585 px, b = 7.5 cm:
  z²/351 m, 11.4 mm at 2 m);
* missing depth: outside [min_depth_m, max_depth_m] (Kinect for Windows default range 0.8–4 m); at grazing
  incidence (drop probability rising from 0 at cos = ``grazing_cos[0]`` to 1 at ``grazing_cos[1]``; Nguyen,
  Izadi & Lovell 2012 report the axial noise blowing up beyond ~70°); in a band of ``edge_band_px`` around depth
  discontinuities (relative jump > ``edge_jump_rel``) with probability ``edge_drop_p`` (the correlation window
  straddles the edge); in the projector's IR shadow (exact: the hit point is occluded from the projector, ray cast
  by lsw.io.mesh_raycast); plus lsw.io.sensor_noise's drifting blobs and dark-surface dropouts (the mesh colour as
  the IR reflectance proxy) — ``sensor_noise.kinect_hole_mask``'s other parts (its own range limit and scan-line
  IR shadow) are replaced by the ones above.

Colour (a second camera: own intrinsics and pose, lsw.io.types.ColorCamera): exposure and white balance that
change over time — a smooth log-gain drift (three sinusoids, periods 3–20 s, random phases, overall standard
deviation ``gain_drift_sigma``) plus ``gain_steps`` auto-exposure steps of ±[0.1, 0.25] in log gain at random
frames, and per-channel white-balance log gains drifting with sigma ``wb_drift_sigma`` — applied in linear light
(sRGB ↔ linear with gamma 2.2); then a slight Gaussian blur (``blur_sigma_px``), additive noise
(``color_noise_sigma``) and 8-bit quantisation; the writer may encode JPEG.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter, uniform_filter

from lsw.io import sensor_noise as sn
from lsw.io.types import ColorCamera, Intrinsics

__all__ = ["KinectV1Model", "disparity_depth", "depth_dropout_mask", "exposure_gains", "apply_color_pipeline",
           "default_color_camera", "depth_step"]


@dataclass(frozen=True)
class KinectV1Model:
    """Parameters of the Kinect-v1-like sensor (units in the names; see the module docstring for sources)."""

    baseline_m: float = 0.075             # IR projector along the IR camera's +x
    disparity_step_px: float = 0.125      # 1/8-pixel disparity steps
    sigma_z_coeff: float = 1.43e-3        # sigma_z = c·z² [m], quantisation included
    noise_correlation_px: float = 1.0     # Gaussian sigma of the disparity noise's spatial correlation (0 = white)
    min_depth_m: float = 0.8
    max_depth_m: float = 4.0
    grazing_cos: tuple = (0.30, 0.15)     # drop probability 0 above the first, 1 below the second
    edge_jump_rel: float = 0.05           # a 4-neighbour farther by this fraction of z marks a depth edge
    edge_band_px: int = 1                 # dilation of the edge pixels
    edge_drop_p: float = 0.6
    blobs: bool = True                    # sensor_noise's drifting blobs
    dark_surfaces: bool = True            # sensor_noise's dark-surface dropouts (mesh colour as IR reflectance)
    # colour camera
    gain_drift_sigma: float = 0.12        # std of the smooth log-gain drift
    gain_steps: int = 3                   # auto-exposure steps over the sequence
    wb_drift_sigma: float = 0.04          # std of each channel's white-balance log gain
    blur_sigma_px: float = 0.6
    color_noise_sigma: float = 0.006

    def __post_init__(self):
        for k in ("baseline_m", "disparity_step_px", "sigma_z_coeff", "min_depth_m", "max_depth_m"):
            if not (float(getattr(self, k)) > 0 and np.isfinite(getattr(self, k))):
                raise ValueError(f"KinectV1Model.{k}: must be a finite number > 0, got {getattr(self, k)!r}")
        if self.max_depth_m <= self.min_depth_m:
            raise ValueError(f"KinectV1Model: max_depth_m {self.max_depth_m} must exceed min_depth_m {self.min_depth_m}")
        g0, g1 = self.grazing_cos
        if not 0 <= g1 < g0 <= 1:
            raise ValueError(f"KinectV1Model.grazing_cos: expected (hi, lo) with 0 <= lo < hi <= 1, got {self.grazing_cos}")
        for k in ("noise_correlation_px", "edge_jump_rel", "edge_drop_p", "gain_drift_sigma", "wb_drift_sigma",
                  "blur_sigma_px", "color_noise_sigma"):
            if not (float(getattr(self, k)) >= 0):
                raise ValueError(f"KinectV1Model.{k}: must be >= 0, got {getattr(self, k)!r}")
        if self.edge_drop_p > 1 or self.gain_steps < 0 or self.edge_band_px < 0:
            raise ValueError("KinectV1Model: edge_drop_p must be <= 1, gain_steps and edge_band_px >= 0")

    def disparity_sigma_px(self, fx: float) -> float:
        """sigma of the disparity noise [px] that, with the quantisation, gives sigma_z = c·z² at focal fx."""
        total = self.sigma_z_coeff * fx * self.baseline_m
        return float(np.sqrt(max(total ** 2 - self.disparity_step_px ** 2 / 12.0, 0.0)))

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def depth_step(z, fx: float, model: KinectV1Model) -> np.ndarray:
    """Depth quantisation step [m] at depth z [m]: z²·q / (f·b)."""
    z = np.asarray(z, np.float64)
    return z * z * model.disparity_step_px / (fx * model.baseline_m)


def _correlated_normal(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Unit-variance Gaussian noise, correlated by a Gaussian filter of ``sigma_px`` (0 = white)."""
    n = rng.standard_normal(shape)
    if sigma_px <= 0:
        return n
    delta = np.zeros((8 * int(np.ceil(sigma_px)) + 1,) * 2)
    delta[delta.shape[0] // 2, delta.shape[1] // 2] = 1.0
    norm = np.sqrt((gaussian_filter(delta, sigma_px, mode="constant") ** 2).sum())
    return gaussian_filter(n, sigma_px, mode="reflect") / norm


def disparity_depth(z_exact: np.ndarray, fx: float, model: KinectV1Model, rng: np.random.Generator) -> np.ndarray:
    """Noisy, quantised depth (H,W) float32 [m] of exact depth (H,W) [m] (0 = no surface, kept 0): disparity
    d = f·b/z plus correlated Gaussian noise, rounded to the disparity step, back to depth."""
    z = np.asarray(z_exact, np.float64)
    valid = z > 0
    fb = fx * model.baseline_m
    d = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
    d = d + model.disparity_sigma_px(fx) * _correlated_normal(rng, z.shape, model.noise_correlation_px)
    q = model.disparity_step_px
    dq = np.round(d / q) * q
    ok = valid & (dq > 0)
    return np.where(ok, fb / np.where(ok, dq, 1.0), 0.0).astype(np.float32)


def _edge_mask(z: np.ndarray, rel: float) -> np.ndarray:
    """Pixels with a surface whose 4-neighbour differs by more than ``rel``·z (or has no surface)."""
    H, W = z.shape
    pad = np.pad(z, 1, mode="edge")
    jump = np.zeros_like(z)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + H, dx:dx + W]
        jump = np.maximum(jump, np.where(nb > 0, np.abs(nb - z), np.inf))
    return (z > 0) & (jump > rel * np.maximum(z, 1e-6))


def depth_dropout_mask(z_exact, z_measured, cos_incidence, shadow, albedo, model: KinectV1Model,
                       rng: np.random.Generator, seed: int, index: int) -> np.ndarray:
    """(H,W) bool: where the sensor returns no depth. z_exact / z_measured (H,W) m (0 = none), cos of incidence
    (H,W), shadow (H,W) bool (IR shadow of the projector), albedo (H,W,3) in [0,1] (mesh colour seen by the depth
    camera), ``seed`` / ``index`` for the temporally coherent blobs."""
    z = np.asarray(z_exact, np.float64)
    H, W = z.shape
    drop = (z_measured < model.min_depth_m) | (z_measured > model.max_depth_m)
    hi, lo = model.grazing_cos
    drop |= rng.random((H, W)) < np.clip((hi - np.asarray(cos_incidence, np.float64)) / (hi - lo), 0.0, 1.0)
    edge = _edge_mask(z, model.edge_jump_rel)
    if model.edge_band_px > 0:
        edge = binary_dilation(edge, iterations=int(model.edge_band_px)) & (z > 0)
    drop |= edge & (rng.random((H, W)) < model.edge_drop_p)
    drop |= np.asarray(shadow, bool)
    if model.dark_surfaces:
        lum = np.asarray(albedo, np.float64) @ np.array([0.299, 0.587, 0.114])
        lum = uniform_filter(lum, size=2 * max(1, round(2 * W / 640)) + 1, mode="nearest")
        d0, d1 = sn.HOLE_DARK_LUM
        drop |= rng.random((H, W)) < np.clip((d1 - lum) / (d1 - d0), 0.0, 1.0)
    if model.blobs:
        drop |= sn._hole_blobs(H, W, seed, index)
    return drop & (z > 0)


def exposure_gains(num_frames: int, fps: float, model: KinectV1Model, seed: int) -> np.ndarray:
    """(N,3) float64 per-frame, per-channel gains (linear light): exp(smooth drift + AE steps + WB drift)."""
    rng = np.random.default_rng([int(seed), 52711])
    t = np.arange(int(num_frames)) / float(fps)
    log_g = np.zeros(len(t))
    periods = rng.uniform(3.0, 20.0, 3)
    for p in periods:   # three sinusoids of equal amplitude: total std = gain_drift_sigma
        log_g += np.sqrt(2.0 / 3.0) * model.gain_drift_sigma * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi))
    if model.gain_steps and len(t) > 2:
        at = rng.choice(np.arange(1, len(t)), size=min(model.gain_steps, len(t) - 1), replace=False)
        for k in at:
            log_g[k:] += rng.choice([-1.0, 1.0]) * rng.uniform(0.10, 0.25)
    wb = np.zeros((len(t), 3))
    for c in (0, 2):    # red and blue drift against green
        for p in rng.uniform(5.0, 30.0, 2):
            wb[:, c] += np.sqrt(0.5) * model.wb_drift_sigma * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi))
    return np.exp(log_g[:, None] + wb)


def apply_color_pipeline(rgb: np.ndarray, gain, model: KinectV1Model, rng: np.random.Generator) -> np.ndarray:
    """(H,W,3) float32 in [0,1]: exact colour × per-channel ``gain`` (3,) in linear light (gamma 2.2), blurred,
    noisy, clipped (8-bit quantisation is the writer's)."""
    lin = np.clip(np.asarray(rgb, np.float64), 0.0, 1.0) ** 2.2 * np.asarray(gain, np.float64).reshape(1, 1, 3)
    out = np.clip(lin, 0.0, 1.0) ** (1.0 / 2.2)
    if model.blur_sigma_px > 0:
        out = gaussian_filter(out, sigma=(model.blur_sigma_px, model.blur_sigma_px, 0), mode="nearest")
    if model.color_noise_sigma > 0:
        out = out + rng.standard_normal(out.shape) * model.color_noise_sigma
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def default_color_camera(width: int = 640, height: int = 480) -> ColorCamera:
    """The benchmark's colour camera (exact truth by construction): fx 525.0, fy 524.0, principal point
    (318.3, 243.7) at 640x480 (scaled for other sizes), centre 2.5 cm along the depth camera's +x (and 1 mm
    down, 2 mm back), rotated by the rotation vector (0.30°, −0.20°, 0.15°) — Kinect-v1-like (the colour camera
    sits between the IR camera and the projector), deliberately not the estimate the mesh was textured with."""
    from lsw.geometry import make_pose, so3_exp

    s = width / 640.0
    K = Intrinsics(525.0 * s, 524.0 * s, 318.3 * s, 243.7 * height / 480.0, int(width), int(height))
    R = so3_exp(np.radians([0.30, -0.20, 0.15]))
    centre_in_depth = np.array([0.025, 0.001, -0.002])
    T = make_pose(R, -R @ centre_in_depth)          # p_c = R (p_d − centre)
    return ColorCamera(K, T, "lsw.io.kinect_v1.default_color_camera (exact truth of the sensor-like benchmark)")
