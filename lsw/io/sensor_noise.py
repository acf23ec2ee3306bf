"""Kinect-like sensor corruption of exact synthetic RGB-D frames (host NumPy, seeded): depth noise and
dropouts (``kinect_noise``) and missing-depth regions (``kinect_hole_mask``: drifting blobs, dark /
specular-looking / far surfaces, IR shadows). Used by lsw.io.synthetic."""
from __future__ import annotations

import numpy as np

MIN_DEPTH, MAX_DEPTH = 0.3, 6.0        # metres, range of the simulated sensor (noise=True)
# holes=True (kinect_hole_mask); pixel sizes are for 640 px wide images and scale with the width
HOLE_BASELINE_M = 0.075                # projector offset along the camera's +x (IR shadows on the left)
HOLE_MAX_RANGE_M = 3.5                 # no depth beyond
HOLE_FAR_START_M = 2.0                 # sparse dropouts rise from 0 here to HOLE_FAR_P at the max range
HOLE_FAR_P = 0.5
HOLE_DARK_LUM = (0.10, 0.13)           # local luminance: always dropped below, never above
HOLE_SPECULAR = (0.99, 0.25)           # cos of incidence above (always at 0.995+), local luminance above
HOLE_BLOBS_ACTIVE = 3.0                # mean number of live blobs per frame
HOLE_BLOB_LIFE = (8, 40)               # frames a blob lives (uniform, inclusive)
HOLE_BLOB_AXES_PX = (6.0, 30.0)        # semi-axes (uniform), at 640 px width
HOLE_BLOB_SPEED_PX = 1.5               # drift per frame (normal sigma), at 640 px width


def kinect_noise(rgb: np.ndarray, depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator):
    """Sensor-like corruption of one exact frame -> (rgb (H,W,3) float32, depth (H,W) float32, 0 = hole).

    Depth: Gaussian noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2; dropouts (prob. 0.7) where the depth
    jumps by > 4 % to a 4-neighbour, growing dropouts at grazing incidence (cos < 0.25), a few round
    holes of 1-4 px (scaled to 640 px width), 0.2 % isolated dropouts; range [0.3, 6] m.
    Colour: additive Gaussian noise, sigma 0.008.
    """
    H, W = depth.shape
    z = depth.astype(np.float64)
    valid = z > 0
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    noisy = z + rng.standard_normal(z.shape) * sigma
    # depth discontinuities (relative jump to any 4-neighbour, or a neighbour without a hit)
    pad = np.pad(z, 1, mode="edge")
    jump = np.zeros_like(z)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + H, dx:dx + W]
        jump = np.maximum(jump, np.where(nb > 0, np.abs(nb - z), np.inf))
    edge = valid & (jump > 0.04 * np.maximum(z, 1e-6))
    drop = edge & (rng.random(z.shape) < 0.7)
    p_graze = np.clip((0.25 - cos_incidence) / 0.15, 0.0, 1.0)
    drop |= rng.random(z.shape) < p_graze
    drop |= rng.random(z.shape) < 0.002
    n_holes = rng.poisson(4.0 * H * W / (640.0 * 480.0))
    r_scale = W / 640.0
    yy, xx = np.mgrid[0:H, 0:W]
    for _ in range(n_holes):
        hx, hy = rng.uniform(0, W), rng.uniform(0, H)
        r = max(0.75, rng.uniform(1.0, 4.0) * r_scale)
        drop |= (xx - hx) ** 2 + (yy - hy) ** 2 <= r * r
    noisy[drop | ~valid | (noisy < MIN_DEPTH) | (noisy > MAX_DEPTH)] = 0.0
    rgb_noisy = np.clip(rgb + rng.standard_normal(rgb.shape).astype(np.float32) * np.float32(0.008), 0.0, 1.0)
    return rgb_noisy.astype(np.float32), noisy.astype(np.float32)


def ir_shadow_mask(depth: np.ndarray, fx: float, baseline: float = HOLE_BASELINE_M) -> np.ndarray:
    """(H,W) bool: pixels the projector cannot light, for a projector ``baseline`` metres along the
    camera's +x axis (so the bands lie on the left of foreground edges, fx·b·(1/z_near - 1/z_far) px
    wide). A pixel at column u and depth z is at u - fx·b/z in the projector's image (scanline
    approximation); it is shadowed where a pixel to its right lands at or left of that. 0 = no surface."""
    z = np.asarray(depth, np.float64)
    H, W = z.shape
    valid = z > 0
    up = np.where(valid, np.arange(W, dtype=np.float64)[None, :] - fx * baseline / np.where(valid, z, 1.0), np.inf)
    suffix_min = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]   # min over columns >= u
    right = np.concatenate([suffix_min[:, 1:], np.full((H, 1), np.inf)], axis=1)  # min over columns > u
    return valid & (up > right + 0.25)


def _hole_blobs(H: int, W: int, seed: int, index: int) -> np.ndarray:
    """(H,W) bool: the elliptical blobs alive at frame ``index``. Blob births at frame f come from
    ``default_rng([seed, 104730, f + max life])`` alone, so a frame's blobs depend on (seed, index) only
    and a blob keeps its shape and drifts slowly over its life (temporally coherent)."""
    lo, hi = HOLE_BLOB_LIFE
    rate = HOLE_BLOBS_ACTIVE / (0.5 * (lo + hi))    # births per frame
    scale = W / 640.0
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    mask = np.zeros((H, W), bool)
    for f in range(index - hi + 1, index + 1):
        rng = np.random.default_rng([int(seed), 104730, f + hi])
        for _ in range(rng.poisson(rate)):
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
            vx, vy = rng.normal(0.0, HOLE_BLOB_SPEED_PX * scale, 2)
            a, b = rng.uniform(*HOLE_BLOB_AXES_PX, 2) * scale
            ang = rng.uniform(0.0, np.pi)
            life = int(rng.integers(lo, hi + 1))
            if not f <= index < f + life:
                continue
            age = index - f
            dx, dy = xx - (cx + vx * age), yy - (cy + vy * age)
            c, s = np.cos(ang), np.sin(ang)
            mask |= ((c * dx + s * dy) / max(a, 0.75)) ** 2 + ((-s * dx + c * dy) / max(b, 0.75)) ** 2 <= 1.0
    return mask


def kinect_hole_mask(rgb: np.ndarray, depth: np.ndarray, cos_incidence: np.ndarray, fx: float, seed: int,
                     index: int) -> np.ndarray:
    """(H,W) bool: where a Kinect-like structured-light sensor returns no depth for the exact frame
    ``index`` (rgb (H,W,3) in [0,1], depth (H,W) metres with 0 = no hit, cos of incidence (H,W)).

    * blobs: about HOLE_BLOBS_ACTIVE live ellipses (semi-axes 6-30 px at 640 px), each living 8-40 frames
      and drifting ~1.5 px per frame (``_hole_blobs``);
    * dark surfaces: local (box-filtered) luminance below 0.10 always, up to 0.13 with falling probability;
    * specular-looking surfaces: bright (local luminance > 0.25) and seen head-on: always dropped at
      cos of incidence > 0.995, with falling probability down to 0.99;
    * range: nothing beyond 3.5 m; beyond 2 m sparse dropouts, rising quadratically to 0.5 at 3.5 m;
    * IR shadows (``ir_shadow_mask``), projector 7.5 cm to the camera's right.
    Deterministic: per-pixel draws from ``default_rng([seed, 104729, index])``."""
    z = np.asarray(depth, np.float64)
    H, W = z.shape
    rng = np.random.default_rng([int(seed), 104729, int(index)])
    from scipy.ndimage import uniform_filter

    lum = np.asarray(rgb, np.float64) @ np.array([0.299, 0.587, 0.114])
    lum = uniform_filter(lum, size=2 * max(1, round(2 * W / 640)) + 1, mode="nearest")
    u = rng.random((3, H, W))
    d0, d1 = HOLE_DARK_LUM
    drop = u[0] < np.clip((d1 - lum) / (d1 - d0), 0.0, 1.0)
    c0, l0 = HOLE_SPECULAR
    drop |= (lum > l0) & (u[1] < np.clip((cos_incidence - c0) / (0.5 * (1.0 - c0)), 0.0, 1.0))
    far = np.clip((z - HOLE_FAR_START_M) / (HOLE_MAX_RANGE_M - HOLE_FAR_START_M), 0.0, 1.0)
    drop |= (u[2] < HOLE_FAR_P * far ** 2) | (z > HOLE_MAX_RANGE_M)
    drop |= ir_shadow_mask(z, fx)
    drop |= _hole_blobs(H, W, seed, index)
    return drop & (z > 0)
