"""Dense RGB-D alignment by Levenberg–Marquardt on the normal equations of a render — the one
implementation that tracking (``tracking.method: gn``) and registration (``method: gauss_newton``) share.

``AlignStep`` holds the device buffers of one evaluation at one image size and launches it (upload δ and
the exposure, render at exp(δ)·T_cw of the camera it is given, sum the normal equations with
``lsw.kernels.dense_align``, copy the sums to pinned host memory) — a step of ``lsw.slam.harness``, so
the same evaluation runs eagerly, with a fixed capacity or as a replayed CUDA graph.

``LevenbergMarquardt`` is the host side: from the sums of an evaluation it keeps (H, g, cost, ε), solves
the damped step (H + λ·diag H) s = −g, and accepts a step when the weight-normalised robust cost did not
rise (λ × 0.25) or rejects it (λ × 10); it stops after ``iterations`` evaluations, when a kept step
moved less than ``tol`` (m and rad), when λ exceeds 1e8, and optionally when a kept step lowered the
cost by less than ``min_decrease`` (relative) or after ``max_rejections`` rejected steps in a row. With
``take_converged_step`` a proposed step below ``tol`` is taken without evaluating it and the level ends
(the evaluation would only confirm convergence; ``cur`` stays that of the last evaluated pose, < tol away).

The parameters are a left perturbation of the camera (translation first, camera frame) and, with 12
parameters, the affine exposure of ``lsw.kernels.exposure`` (out_c = exp(a_c)·C_c + b_c).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.geometry import scale_pinhole, se3_exp, se3_log

log = logging.getLogger(__name__)


def pyramid_factors(width: int, levels: int, min_width: int) -> list:
    """Downscale factors, coarsest first: 2^(L−1), …, 2, 1, dropping those below min_width pixels."""
    out = [2 ** k for k in range(max(int(levels), 1)) if k == 0 or width // (2 ** k) >= min_width]
    return out[::-1]


def level_pinhole(pinhole, factor: int) -> tuple:
    """(fx, fy, cx, cy) of an image block-downscaled by ``factor`` (lsw.geometry.scale_pinhole)."""
    fx, fy, cx, cy = (float(v) for v in pinhole)
    return scale_pinhole(fx, fy, cx, cy, 1, 1, 1.0 / float(factor))[:4]


@dataclass
class AlignWeights:
    """Per-pixel weights of the alignment cost (see lsw.kernels.dense_align)."""
    color_weight: float = 1.0
    depth_weight: float = 1.0
    alpha_power: float = 3.0         # pixel weight A^p
    min_alpha: float = 0.0           # pixels with A ≤ this are left out
    huber_color: float = 0.05        # Huber thresholds (multiplied by the pyramid factor)
    huber_depth: float = 0.02        # m
    max_depth_step: float = 0.05     # relative depth step that drops a depth residual
    depth_residual: str = "blended"  # "blended": D − O_d (the paper's rendered depth); "surface": D / A − O_d
    depth_noise: str = "constant"    # "z2": depth residuals divided by (O_d / median O_d)², the z² noise of
                                     # structured-light depth relative to the frame's median depth


class AlignStep:
    """Device buffers of one dense-alignment evaluation at an image size (h, w): observed colour and
    depth (copied in place), δ and exposure (pinned host → device), the sums (device → pinned host).

    ``set_target(gaussians, camera)`` chooses what is rendered (a change of either changes the captured
    launches: the harness key must change with them); ``iteration(renderer)`` launches one evaluation."""

    def __init__(self, device, hw: tuple, weights: AlignWeights, factor: int = 1):
        from lsw.kernels.dense_align import N_OUT  # noqa: PLC0415
        self.device = wp.get_device(device)
        d, cuda = self.device, self.device.is_cuda
        self.hw = (int(hw[0]), int(hw[1]))
        self.weights = weights
        self.factor = int(factor)
        self.obs_rgb = wp.zeros(self.hw, dtype=wp.vec3, device=d)
        self.obs_depth = wp.zeros(self.hw, dtype=float, device=d)
        self.sums = wp.zeros(N_OUT, dtype=wp.float64, device=d)
        self.sums_host = wp.zeros(N_OUT, dtype=wp.float64, device="cpu", pinned=cuda)
        self.delta_dev = wp.zeros(6, dtype=float, device=d)
        self.expo_dev = wp.zeros(6, dtype=float, device=d)
        self.delta_host = wp.zeros(6, dtype=float, device="cpu", pinned=cuda)
        self.expo_host = wp.zeros(6, dtype=float, device="cpu", pinned=cuda)
        self.inlier_dev = wp.zeros(1, dtype=float, device=d)     # tracking's depth inlier threshold [m], 0 = off
        self.inlier_host = wp.zeros(1, dtype=float, device="cpu", pinned=cuda)
        self.sigma_ref_dev = wp.zeros(1, dtype=float, device=d)  # depth-noise reference depth [m], 0 = off
        self.gaussians = None
        self.camera = None
        self.n_valid = 0
        self.last_output = None

    def set_images(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Copy the observed (h,w,3) colour and (h,w) depth [m, 0 = invalid] into the fixed buffers."""
        if depth.shape != self.hw:
            raise ValueError(f"align: image {depth.shape} does not match the step's size {self.hw}")
        self.obs_rgb.assign(np.ascontiguousarray(rgb, np.float32))
        self.obs_depth.assign(np.ascontiguousarray(depth, np.float32))
        valid = depth > 0
        self.n_valid = int(valid.sum())
        if self.weights.depth_noise == "z2":
            ref = float(np.median(depth[valid])) if self.n_valid else 0.0
            self.sigma_ref_dev.assign(np.array([ref], np.float32))

    def set_images_from(self, finer: "AlignStep", factor: int) -> None:
        """Fill the observed images by block-downscaling (on the device, lsw.kernels.image) those of a step
        ``factor`` times larger; ``n_valid`` is estimated as the finer step's / factor²."""
        from lsw.kernels.image import downscale_depth, downscale_rgb  # noqa: PLC0415
        downscale_rgb(finer.obs_rgb, factor, self.obs_rgb)
        downscale_depth(finer.obs_depth, factor, self.obs_depth)
        self.n_valid = int(finer.n_valid // (factor * factor))
        wp.copy(self.sigma_ref_dev, finer.sigma_ref_dev)

    def set_target(self, gaussians, camera) -> None:
        self.gaussians, self.camera = gaussians, camera

    def set_params(self, delta, expo, max_depth_residual: float | None = None) -> None:
        """The δ (6,), exposure (6,) and (if given) depth inlier threshold [m, 0 = off] of the next launch
        (written into pinned host memory; the launch copies them to the device)."""
        self.delta_host.numpy()[:] = np.asarray(delta, dtype=np.float32)
        self.expo_host.numpy()[:] = np.asarray(expo, dtype=np.float32)
        if max_depth_residual is not None:
            self.inlier_host.numpy()[0] = float(max_depth_residual)

    def iteration(self, renderer) -> None:
        wp.copy(self.delta_dev, self.delta_host)
        out = renderer(self.gaussians, self.camera, background=(0.0, 0.0, 0.0), pose_delta=self.delta_dev)
        self.last_output = out
        self._reduce(out)

    def reduce_last(self) -> None:
        """The sums of the last render again (no new render) with the exposure and inlier threshold of the last
        ``set_params`` — the δ must be the one it was rendered at. Launches only; read after a sync."""
        if self.last_output is None:
            raise RuntimeError("align: reduce_last before any render")
        self._reduce(self.last_output)

    def _reduce(self, out) -> None:
        from lsw.kernels.dense_align import launch_align  # noqa: PLC0415
        w, f, cam = self.weights, self.factor, self.camera
        wp.copy(self.expo_dev, self.expo_host)
        wp.copy(self.inlier_dev, self.inlier_host)
        launch_align(out.color, out.depth, out.alpha, self.obs_rgb, self.obs_depth, self.expo_dev,
                     (cam.fx, cam.fy, cam.cx, cam.cy), self.sums, color_weight=w.color_weight,
                     depth_weight=w.depth_weight, alpha_power=w.alpha_power, min_alpha=w.min_alpha,
                     huber_color=w.huber_color * f, huber_depth=w.huber_depth * f,
                     max_depth_step=w.max_depth_step, max_depth_residual=self.inlier_dev,
                     depth_normalized=w.depth_residual == "surface", depth_sigma_ref=self.sigma_ref_dev)
        wp.copy(self.sums_host, self.sums)

    def read(self, n_params: int, min_coverage: float = 0.0):
        """(H, g, normalised robust cost, ε) of the last evaluation (call after a synchronisation), or None
        when it is not finite or its weight covers less than ``min_coverage`` × the valid pixels."""
        from lsw.kernels.dense_align import unpack_normal_equations  # noqa: PLC0415
        H, g, cost, wsum, _, _, l1 = unpack_normal_equations(self.sums_host.numpy())
        if not (np.isfinite(cost) and np.isfinite(l1) and np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
            return None
        if wsum <= 0 or wsum < min_coverage * self.n_valid:
            return None
        return H[:n_params, :n_params], g[:n_params], cost / wsum, l1 / wsum


class LevenbergMarquardt:
    """Host side of one pyramid level (see the module docstring). The pose is exp(delta)·T_base, the
    exposure ``expo`` (6,); ``n_params`` 6 (pose) or 12 (pose + exposure)."""

    def __init__(self, n_params: int, damping: float, iterations: int, tol: float, min_decrease: float = 0.0,
                 max_rejections: int = 0, take_converged_step: bool = False):
        self.n_params, self.damping, self.iterations, self.tol = int(n_params), float(damping), int(iterations), tol
        self.min_decrease = float(min_decrease)      # > 0: stop when a kept step lowers the cost by less (relative)
        self.max_rejections = int(max_rejections)    # > 0: stop after this many rejected steps in a row
        self.take_converged_step = bool(take_converged_step)   # a step below tol: taken unevaluated, level ends
        self.unevaluated_steps = 0                   # steps taken that way (all levels of this instance)
        self.delta = np.zeros(6)
        self.expo = np.zeros(6)
        self.cur = None
        self.active = False
        self.evaluations = 0

    def start(self, first, delta, expo) -> bool:
        """Begin a level at (delta, expo) whose evaluation gave ``first`` ((H, g, cost, ε) or None)."""
        self.delta, self.expo = np.array(delta, np.float64), np.array(expo, np.float64)
        self.cur, self.lam = first, self.damping
        self.rejections = 0
        self.left = self.iterations - 1
        self.active = first is not None and self.left > 0
        return first is not None

    def propose(self):
        """(delta, expo) of the damped step from the current normal equations to evaluate, or None (stop; with
        ``take_converged_step`` a step below ``tol`` has then been taken)."""
        H, g, _, _ = self.cur
        scale = np.maximum(np.diag(H), 1e-12 * max(np.abs(np.diag(H)).max(), 1.0))
        while True:
            try:
                step = -np.linalg.solve(H + self.lam * np.diag(scale), g)
                break
            except np.linalg.LinAlgError:
                self.lam *= 10.0
                if self.lam > 1e8:
                    self.active = False
                    return None
        self.step = step
        self.delta_new = se3_log(se3_exp(step[:6]) @ se3_exp(self.delta))
        self.expo_new = self.expo.copy()
        self.expo_new[:self.n_params - 6] += step[6:]
        if self.take_converged_step and self._converged(step):
            self.delta, self.expo = self.delta_new, self.expo_new
            self.unevaluated_steps += 1
            self.active = False
            return None
        self.left -= 1
        self.evaluations += 1
        return self.delta_new, self.expo_new

    def _converged(self, step) -> bool:
        return bool(np.linalg.norm(step[:3]) < self.tol and np.linalg.norm(step[3:6]) < self.tol)

    def update(self, new) -> None:
        """Keep or reject the proposed step given its evaluation ``new`` ((H, g, cost, ε) or None)."""
        if new is not None and new[2] <= self.cur[2]:
            c0 = self.cur[2]
            self.delta, self.expo, self.cur = self.delta_new, self.expo_new, new
            self.lam = max(self.lam * 0.25, 1e-9)
            self.rejections = 0
            if self._converged(self.step):
                self.active = False
            if self.min_decrease > 0 and c0 - new[2] < self.min_decrease * abs(c0):
                self.active = False
        else:
            self.lam *= 10.0
            self.rejections += 1
            if self.lam > 1e8 or (self.max_rejections > 0 and self.rejections >= self.max_rejections):
                self.active = False
        if self.left <= 0:
            self.active = False
