"""Colour-camera calibration of an unregistered RGB-D sequence from the alignment of colour edges with
depth edges (what ``lsw calibrate`` runs): ``calibrate_color_camera(frames, depth_intrinsics)``.

Model: the colour camera is a pinhole (fx = fy = f unless ``separate_focal``, principal point cx, cy)
at translation t = (tx, ty, 0) from the depth camera, rotation identity: a small rotation (Kinect v1:
~0.7 deg) moves the colour image almost uniformly, so the principal point absorbs it (to first order),
and tz hardly changes the image of a room seen at 1-4 m.

Edge-alignment score: depth-discontinuity pixels on the near side (a 4-neighbour at least
``max(4 cm, 4 %)`` deeper) are the silhouettes of objects; moved half a pixel towards the far side
(where the silhouette lies between the two pixels) at the near depth, back-projected with the depth K and moved
into the colour camera they should land on colour edges running the same way. For every such point
the colour gradient across the silhouette is sampled — ``|Ix|·|nx| + |Iy|·|ny|`` (blurred absolute
gradients of the grey image, n the image direction of the depth step), saturated per frame as
``s / (s + mean)`` so a few strong texture edges cannot dominate — and averaged over all points
(0 for points outside the colour image). Texture edges in the colour image that have no depth step
are a constant background of the score; only silhouettes move it.

Search: a coarse grid over (f, tx) at a wide blur, then Nelder-Mead over (f, [fy,] cx, cy, tx, ty) at
blurs 4, 2 and 1 px (times width / 640). Everything in NumPy/OpenCV on the host (a few hundred
evaluations of ~10^5 points).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from lsw.io.types import ColorCamera, Intrinsics

log = logging.getLogger("lsw.io")

__all__ = ["CalibrationFrame", "CalibrationResult", "calibrate_color_camera", "depth_edges", "edge_score"]

EDGE_JUMP_ABS = 0.04      # [m] a depth step of at least this ...
EDGE_JUMP_REL = 0.04      # ... or this fraction of the depth makes a silhouette pixel
EDGE_MARGIN = 0.03        # fraction of the width kept free of edge points at the depth image's border
MAX_POINTS_PER_FRAME = 4000
BLURS = (4.0, 2.0, 1.0)   # Nelder-Mead levels: Gaussian sigma [px at 640 wide]
GRID_BLUR = 6.0


@dataclass
class CalibrationFrame:
    """One frame as stored: colour (Hc,Wc,3) float32 in [0,1], depth (Hd,Wd) float32 metres (0 = none)."""
    rgb: np.ndarray
    depth: np.ndarray


@dataclass
class CalibrationResult:
    """The estimate and its edge-alignment scores (mean saturated colour gradient at projected depth
    silhouettes, 0..1, higher = better aligned) at the finest blur."""
    camera: ColorCamera
    score_initial: float          # the start: depth intrinsics (scaled to the colour size), t = 0
    score: float                  # the estimate
    points: int                   # silhouette points used
    frames: int
    evaluations: int


# ------------------------------------------------------------------------------------------ features
def depth_edges(depth: np.ndarray, margin_px: int):
    """Silhouette pixels of a depth image: (ys, xs) int arrays and (N,2) unit image directions (x, y)
    from the near side to the far side."""
    h, w = depth.shape
    d = depth.astype(np.float32)
    is_edge = np.zeros((h, w), bool)
    direction = np.zeros((h, w, 2), np.float32)
    thr = np.maximum(EDGE_JUMP_ABS, EDGE_JUMP_REL * d)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = np.zeros_like(d)
        ys = slice(max(0, -dy), h - max(0, dy))
        yt = slice(max(0, dy), h - max(0, -dy))
        xs = slice(max(0, -dx), w - max(0, dx))
        xt = slice(max(0, dx), w - max(0, -dx))
        nb[ys, xs] = d[yt, xt]                     # nb[y, x] = d[y + dy, x + dx]
        jump = (d > 0) & (nb > 0) & (nb - d > thr)
        is_edge |= jump
        direction[jump] += np.array([dx, dy], np.float32)
    m = int(margin_px)
    is_edge[:m], is_edge[h - m:], is_edge[:, :m], is_edge[:, w - m:] = False, False, False, False
    ys, xs = np.nonzero(is_edge)
    n = direction[ys, xs]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
    return ys, xs, n


def _gradient_images(rgb: np.ndarray, sigma: float):
    """Blurred |dI/dx|, |dI/dy| of the grey image (float32), and their mean over the image."""
    import cv2
    grey = np.ascontiguousarray(rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32))
    gx = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)) / 8.0
    gy = np.abs(cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    if sigma > 0:
        gx = cv2.GaussianBlur(gx, (0, 0), sigma)
        gy = cv2.GaussianBlur(gy, (0, 0), sigma)
    return gx, gy, float(0.5 * (gx.mean() + gy.mean())) + 1e-6


def _bilinear(img: np.ndarray, k: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of the (F,H,W) image stack at frame k, pixel (u, v) (clamped to the image)."""
    _, h, w = img.shape
    x0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
    ax, ay = u - x0, v - y0
    flat = img.reshape(-1)
    i00 = (k * h + y0) * w + x0
    top = flat[i00] * (1 - ax) + flat[i00 + 1] * ax
    bottom = flat[i00 + w] * (1 - ax) + flat[i00 + w + 1] * ax
    return top * (1 - ay) + bottom * ay


class _Problem:
    """The silhouette points of all frames (depth-camera coordinates) and the colour gradients at one blur."""

    def __init__(self, frames, depth_intrinsics: Intrinsics, rng):
        kd = depth_intrinsics
        self.frames = frames
        points, normals, frame_of = [], [], []
        margin = max(2, int(round(EDGE_MARGIN * kd.width)))
        for i, fr in enumerate(frames):
            ys, xs, n = depth_edges(fr.depth, margin)
            if len(ys) > MAX_POINTS_PER_FRAME:
                keep = np.sort(rng.choice(len(ys), MAX_POINTS_PER_FRAME, replace=False))
                ys, xs, n = ys[keep], xs[keep], n[keep]
            z = fr.depth[ys, xs].astype(np.float64)
            u, v = xs + 0.5 * n[:, 0], ys + 0.5 * n[:, 1]     # the silhouette: half a pixel to the far side
            points.append(np.stack([(u - kd.cx) / kd.fx * z, (v - kd.cy) / kd.fy * z, z], 1))
            normals.append(np.abs(n).astype(np.float64))
            frame_of.append(np.full(len(ys), i, np.int64))
        self.points = np.concatenate(points) if points else np.zeros((0, 3))
        self.normals = np.concatenate(normals) if normals else np.zeros((0, 2))
        self.frame_of = np.concatenate(frame_of) if frame_of else np.zeros(0, np.int64)
        self.n_points = len(self.points)
        self.sigma = None
        self.evaluations = 0

    def set_blur(self, sigma: float):
        if sigma != self.sigma:
            grads = [_gradient_images(fr.rgb, sigma) for fr in self.frames]
            self.gx = np.stack([g[0] for g in grads])
            self.gy = np.stack([g[1] for g in grads])
            self.mean = np.array([g[2] for g in grads])[self.frame_of]
            self.sigma = sigma

    def score(self, fx, fy, cx, cy, t) -> float:
        """Mean saturated edge response of all points for colour camera (fx, fy, cx, cy, t)."""
        self.evaluations += 1
        if self.n_points == 0:
            return 0.0
        q = self.points + np.asarray(t, np.float64)
        z = np.maximum(q[:, 2], 1e-6)
        u = fx * q[:, 0] / z + cx
        v = fy * q[:, 1] / z + cy
        _, h, w = self.gx.shape
        inside = (q[:, 2] > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        k = self.frame_of
        s = _bilinear(self.gx, k, u, v) * self.normals[:, 0] + _bilinear(self.gy, k, u, v) * self.normals[:, 1]
        return float(np.sum(np.where(inside, s / (s + self.mean), 0.0))) / self.n_points


# ------------------------------------------------------------------------------------------ search
def _unpack(x, separate_focal: bool):
    """Search vector -> (fx, fy, cx, cy, t [m]); translation searched in cm."""
    if separate_focal:
        fx, fy, cx, cy, tx, ty = x
    else:
        fx, cx, cy, tx, ty = x
        fy = fx
    return fx, fy, cx, cy, (tx / 100.0, ty / 100.0, 0.0)


def _grid_start(prob: _Problem, f0, cx0, cy0, scale):
    prob.set_blur(GRID_BLUR * scale)
    best = (-1.0, f0, 0.0)
    for f in f0 * np.arange(0.84, 1.0801, 0.03):
        for tx in np.arange(-4.0, 4.01, 1.0):
            s = prob.score(f, f, cx0, cy0, (tx / 100.0, 0.0, 0.0))
            if s > best[0]:
                best = (s, f, tx)
    return best[1], best[2]


def calibrate_color_camera(frames, depth_intrinsics: Intrinsics, *, separate_focal: bool = False,
                           seed: int = 0, source: str = "lsw calibrate") -> CalibrationResult:
    """Estimate the colour camera of ``frames`` (a list of :class:`CalibrationFrame`, colour as stored,
    depth of ``depth_intrinsics``' size) — module docstring. ValueError when the frames hold no depth
    silhouettes (a flat scene, no depth)."""
    from scipy.optimize import minimize

    frames = list(frames)
    if not frames:
        raise ValueError("calibrate: no frames")
    hc, wc = frames[0].rgb.shape[:2]
    if any(f.rgb.shape[:2] != (hc, wc) for f in frames) or min(hc, wc) < 8:
        raise ValueError("calibrate: the colour images must all have one size (at least 8x8)")
    if any(f.depth.shape != (depth_intrinsics.height, depth_intrinsics.width) for f in frames):
        raise ValueError(f"calibrate: every depth image must be {depth_intrinsics.width}x{depth_intrinsics.height} "
                         f"(the depth intrinsics)")
    prob = _Problem(frames, depth_intrinsics, np.random.default_rng(seed))
    if prob.n_points < 50:
        raise ValueError(f"calibrate: only {prob.n_points} depth-silhouette points in {len(frames)} frames "
                         f"(need >= 50; frames with more depth structure)")
    k0 = depth_intrinsics.scaled((wc / depth_intrinsics.width, hc / depth_intrinsics.height))
    scale = wc / 640.0
    prob.set_blur(BLURS[-1] * scale)
    score0 = prob.score(k0.fx, k0.fy, k0.cx, k0.cy, (0.0, 0.0, 0.0))
    f, tx = _grid_start(prob, 0.5 * (k0.fx + k0.fy), k0.cx, k0.cy, scale)
    x = np.array([f, f, k0.cx, k0.cy, tx, 0.0] if separate_focal else [f, k0.cx, k0.cy, tx, 0.0])
    steps = np.array([0.02 * f, 0.02 * f, 4 * scale, 4 * scale, 0.5, 0.5] if separate_focal
                     else [0.02 * f, 4 * scale, 4 * scale, 0.5, 0.5])
    for level, sigma in enumerate(BLURS):
        prob.set_blur(sigma * scale)
        simplex = np.vstack([x] + [x + np.eye(len(x))[k] * steps[k] / (2 ** level) for k in range(len(x))])
        res = minimize(lambda v: -prob.score(*_unpack(v, separate_focal)), x, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "xatol": 0.01, "fatol": 1e-6, "maxfev": 400})
        x = res.x
        log.info("calibrate: blur %.1f px: score %.4f at %s", sigma * scale, -res.fun, np.round(x, 3).tolist())
    fx, fy, cx, cy, t = _unpack(x, separate_focal)
    score = prob.score(fx, fy, cx, cy, t)
    T = np.eye(4)
    T[:3, 3] = t
    cam = ColorCamera(Intrinsics(fx, fy, cx, cy, wc, hc), T,
                      f"{source} ({len(frames)} frames, edge score {score0:.4f} -> {score:.4f})")
    return CalibrationResult(cam, score0, score, prob.n_points, len(frames), prob.evaluations)


def edge_score(frames, depth_intrinsics: Intrinsics, camera: ColorCamera, blur: float = BLURS[-1],
               seed: int = 0) -> float:
    """The edge-alignment score of ``camera`` on ``frames`` (its rotation applied too), at ``blur`` px
    (times width / 640)."""
    frames = list(frames)
    prob = _Problem(frames, depth_intrinsics, np.random.default_rng(seed))
    prob.points = prob.points @ camera.T_color_depth[:3, :3].T
    k = camera.intrinsics
    prob.set_blur(blur * frames[0].rgb.shape[1] / 640.0)
    return prob.score(k.fx, k.fy, k.cx, k.cy, camera.T_color_depth[:3, 3])


def sample_frames(dataset, n: int) -> tuple[list, list]:
    """``n`` frames spread evenly over ``dataset`` (an lsw.io.datasets RGBDDataset) as stored
    (``read_stored``): (indices, CalibrationFrames); unreadable frames are skipped with a warning."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"frames must be an integer >= 1, got {n!r}")
    want = np.unique(np.linspace(0, len(dataset) - 1, min(n, len(dataset))).round().astype(int))
    used, frames = [], []
    for i in want:
        try:
            rgb, depth = dataset.read_stored(int(i))
        except (ValueError, OSError) as exc:
            log.warning("calibrate: skipping frame %d (%s)", i, exc)
            continue
        used.append(int(i))
        frames.append(CalibrationFrame(rgb, depth))
    if not frames:
        raise ValueError(f"{dataset.root}: none of the {len(want)} sampled frames could be read")
    return used, frames
