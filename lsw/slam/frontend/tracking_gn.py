"""Gauss–Newton frame-to-model tracking (``tracking.method: gn``, the fast path).

The pose of a frame is found by Levenberg–Marquardt on dense RGB-D alignment against the render of the
active submap (``lsw.slam.align``: the normal equations of ``lsw.kernels.dense_align``, shared with
registration), coarse to fine over an image pyramid (``gn_levels`` levels, factor 2, the coarsest at
least ``gn_min_width`` pixels wide), instead of ``iterations`` Adam steps through the rasteriser's adjoint.

Per frame, from the constant-motion pose T_cw0:
 1. **Culling** (``tracking.cull``): the Gaussians that can reach the image at T_cw0, widened by
    ``cull_margin`` on every side, are copied — compacted, in the camera frame of T_cw0 — into fixed
    buffers (``lsw.kernels.cull``); tracking time follows what the camera sees, not the submap size.
    The render then uses the identity camera and the pose exp(δ)·T_cw0, so captured evaluations do not
    depend on the frame.
 2. **Cost** (the paper's tracking loss, robustified): per pixel with valid depth, α³ · (λ_c · Huber of
    the colour residuals + (1 − λ_c) · Huber of the depth residual), Huber thresholds ``gn_huber_*`` ×
    the pyramid factor; the paper's inlier mask M_in as a depth threshold: pixels whose |D̂ − D| exceeds
    ``inlier_factor`` × the median depth error of the render at T_cw0 (measured at the coarsest level)
    are left out. With ``gn_exposure`` a per-frame affine exposure is estimated too (12 parameters).
 3. **Levels**: at each level at most ``gn_iterations`` evaluations (one forward render + one reduction
    each); a level ends early when a step moves less than ``gn_tol`` (m and rad): that step is taken without
    rendering it (``gn_evaluate_converged: true`` renders and checks it first), or when a kept step lowers
    the cost by less than ``gn_min_decrease`` (relative) or a step is rejected.
Every evaluation is a step of ``lsw.slam.harness`` (one harness per pyramid level): eager on the CPU, a
replayed CUDA graph on CUDA (the capacity of the previous frame's renders is kept; an overflow is
detected with the sums and that evaluation is redone).

``loss`` / ``init_loss`` are the paper's (α³-weighted, weight-normalised) L1 tracking loss ε at the last
evaluated pose of the finest level (< gn_tol from the final one) / at the initial pose (coarsest level),
summed by the same kernel.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.geometry import se3_exp
from lsw.slam.align import AlignStep, AlignWeights, LevenbergMarquardt, pyramid_factors
from lsw.slam.harness import StepHarness, resolve_mode

log = logging.getLogger(__name__)

MIN_COVERAGE = 0.05        # an evaluation whose α^p weight covers < 5 % of the valid pixels fails


@dataclass
class GNResult:
    T_cw: np.ndarray         # (4,4) world → camera
    loss: float              # ε at the final pose (finest level)
    init_loss: float         # ε at T_cw0 (coarsest level)
    ok: bool                 # False: some level could not be evaluated (too little overlap / non-finite)
    evaluations: int
    kept: int                # Gaussians rendered after culling
    exposure: np.ndarray     # (6,) a_rgb, b_rgb (zeros without gn_exposure)


def median_depth_residual(out, depth: np.ndarray) -> float:
    """Median |D̂/α − D| [m] of a render ``out`` against ``depth`` (same size) over pixels with valid depth
    and α > 0.5 (NaN if < 10 such): the tracker's jump-check statistic."""
    a, d = out.alpha.numpy(), out.depth.numpy()
    cov = (a > 0.5) & (depth > 0)
    if int(cov.sum()) < 10:
        return float("nan")
    return float(np.median(np.abs(d[cov] / a[cov] - depth[cov])))


def _round_up(x: float, step: int) -> int:
    return int(np.ceil(max(x, 1.0) / step) * step)


class GaussNewtonTracker:
    """Device buffers, per-level steps and harnesses of the Gauss–Newton tracker (one per ``Tracker``)."""

    def __init__(self, cfg, intr, device, mode: str | None = None):
        from lsw.kernels.cull import FrustumCuller  # noqa: PLC0415
        self.cfg = cfg
        self.intr = intr
        self.device = wp.get_device(device)
        self.mode = resolve_mode(mode, self.device, cfg.cuda_graph)
        self.pinhole = (intr.fx, intr.fy, intr.cx, intr.cy)
        self.factors = pyramid_factors(intr.width, cfg.gn_levels, cfg.gn_min_width)
        lc = float(cfg.lambda_color)
        self.weights = AlignWeights(color_weight=lc, depth_weight=1.0 - lc, alpha_power=3.0, min_alpha=0.0,
                                    huber_color=cfg.gn_huber_color, huber_depth=cfg.gn_huber_depth,
                                    max_depth_step=cfg.gn_max_depth_step, depth_residual=cfg.gn_depth_residual,
                                    depth_noise=cfg.gn_depth_noise)
        self.n_params = 12 if cfg.gn_exposure else 6
        self.culler = FrustumCuller(self.device)
        self.g_cam = None            # camera-frame, culled Gaussians (n_cap rows)
        self.n_cap = 0
        self.generation = 0          # bumped when g_cam is reallocated (graphs keyed on it)
        self.steps: dict = {}        # factor → AlignStep
        self.harnesses: dict = {}    # factor → StepHarness
        self.counts: dict = {}       # factor → last intersection count (capacity of the next frame)
        self.expo = np.zeros(6)
        self._coarse = None          # (step, depth) of the coarsest level of the last frame
        self._final_delta = np.zeros(6)

    # ---------------------------------------------------------------------------- buffers
    def _load_gaussians(self, gaussians, T_cw0) -> int:
        from lsw.kernels.cull import gaussian_buffers  # noqa: PLC0415
        cfg, intr = self.cfg, self.intr
        kept = self.culler.count(gaussians, T_cw0, self.pinhole, intr.width, intr.height, cfg.cull_margin,
                                 cull=cfg.cull)
        need = _round_up(1.25 * kept, 1024)
        if self.g_cam is None or kept > self.n_cap or self.n_cap > 2 * need:
            self.n_cap = need
            self.g_cam = gaussian_buffers(need, self.device)
            self.generation += 1
        self.culler.write(gaussians, kept, self.g_cam)
        return kept

    def _level(self, factor: int):
        """(step, harness) of a pyramid level, created on first use."""
        if factor not in self.steps:
            from lsw.kernels import Camera  # noqa: PLC0415
            cam = Camera.from_intrinsics(self.intr, np.eye(4), scale=1.0 / factor)
            step = AlignStep(self.device, (cam.height, cam.width), self.weights, factor=factor)
            step.camera_identity = cam
            self.steps[factor] = step
            self.harnesses[factor] = StepHarness(self.device, self.mode, name=f"tracking (level 1/{factor})",
                                                 status_to_host=True)
        return self.steps[factor], self.harnesses[factor]

    def _sync(self, h: StepHarness) -> None:
        if self.device.is_cuda:
            wp.synchronize_stream(h.stream if h.stream is not None else wp.get_stream(self.device))

    def _evaluate(self, step, h, delta, expo, thr) -> object:
        """Launch one evaluation at (delta, expo) and read it; redone after a capacity overflow."""
        for _ in range(3):
            step.set_params(delta, expo, thr)
            h.launch(step)
            self._sync(h)
            if h.status(synced=True).fits:
                return step.read(self.n_params, MIN_COVERAGE)
        return None

    def _inlier_threshold(self, step, depth: np.ndarray) -> float:
        """inlier_factor × the median |D̂ − D| of the last render of ``step`` over valid-depth pixels."""
        out = step.last_output
        if out is None or self.cfg.inlier_factor <= 0:
            return 0.0
        valid = depth > 0
        if not valid.any():
            return 0.0
        err = np.abs(out.depth.numpy()[valid] - depth[valid])
        return float(self.cfg.inlier_factor * max(float(np.median(err)), 1e-6))

    def depth_residual(self) -> float:
        """Median |D̂/α − D| [m] of the last tracked frame at its final pose, at the coarsest level, over
        pixels with valid depth and α > 0.5 (NaN if < 10 such): the jump check of ``Tracker``."""
        step, depth = self._coarse
        delta = wp.array(np.asarray(self._final_delta, np.float32), dtype=float, device=self.device)
        return median_depth_residual(self.harnesses[self.factors[0]].eager(self.g_cam, step.camera_identity,
                                                                           pose_delta=delta), depth)

    # ------------------------------------------------------------------------------ track
    def track(self, gaussians, rgb: np.ndarray, depth: np.ndarray, T_cw0: np.ndarray) -> GNResult:
        """Align a frame (rgb (H,W,3), depth (H,W) m at the tracker's intrinsics) starting at T_cw0."""
        cfg = self.cfg
        kept = self._load_gaussians(gaussians, T_cw0)
        delta, expo = np.zeros(6), self.expo.copy() if cfg.gn_exposure else np.zeros(6)
        init_loss, loss, ok, evaluations = float("nan"), float("nan"), kept > 0, 0
        thr = 0.0
        lm = LevenbergMarquardt(self.n_params, cfg.gn_damping, cfg.gn_iterations, cfg.gn_tol,
                                min_decrease=cfg.gn_min_decrease, max_rejections=cfg.gn_max_rejections,
                                take_converged_step=not cfg.gn_evaluate_converged)
        started = False        # a level has evaluated the initial pose (ε₀, the inlier threshold)
        fine = self._level(1)[0]
        fine.set_images(rgb, depth)      # one upload; coarser levels are block-downscaled on the device
        for li, f in enumerate(self.factors):
            if not ok:
                break
            step, h = self._level(f)
            if f > 1:
                step.set_images_from(fine, f)
            step.set_target(self.g_cam, step.camera_identity)
            key = (self.generation, self.n_cap)
            if not started:    # the initial pose: exact count (sizes the capacity), ε₀ and the inlier threshold
                step.set_params(delta, expo, 0.0)
                count = h.exact_count(step)
                d = depth if f == 1 else step.obs_depth.numpy()
                thr = self._inlier_threshold(step, d)
                h.begin(count, key)
                if thr > 0:    # the same render reduced again, now with the inlier mask (no second render)
                    step.set_params(delta, expo, thr)
                    with h.scope():
                        step.reduce_last()
                    self._sync(h)
                first = step.read(self.n_params, MIN_COVERAGE)
                if first is not None:
                    init_loss, started = first[3], True
                    self._coarse = (step, d)
            else:
                if h.fixed is not None and f not in self.counts:   # first use of this level: exact count
                    step.set_params(delta, expo, thr)
                    h.begin(h.exact_count(step), key)
                else:
                    h.begin(self.counts.get(f, 0), key)
                first = self._evaluate(step, h, delta, expo, thr)
            evaluations += 1
            if not lm.start(first, delta, expo):
                # a coarse level may have too few valid pixels (block-downscaled depth is 0 across depth
                # steps): skip it; the finest level must evaluate
                if f == 1:
                    ok = False
                continue
            while lm.active:
                p = lm.propose()
                if p is None:
                    break
                lm.update(self._evaluate(step, h, p[0], p[1], thr))
                evaluations += 1
            delta, expo = lm.delta, lm.expo
            loss = lm.cur[3]
            st = h.status(synced=True)          # count -1 in eager mode
            if st.count > 0:
                self.counts[f] = st.count
        if ok and cfg.gn_exposure:
            self.expo = expo
        T_cw = se3_exp(delta) @ T_cw0
        if not np.all(np.isfinite(T_cw)):
            ok = False
        self._final_delta = delta
        return GNResult(T_cw=T_cw, loss=float(loss), init_loss=float(init_loss), ok=ok, evaluations=evaluations,
                        kept=kept, exposure=expo)
