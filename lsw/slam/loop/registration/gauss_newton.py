"""Keyframe localisation by Levenberg–Marquardt on dense RGB-D alignment (``RegistrationConfig.method =
"gauss_newton"``, the default).

The same problem as the Adam path (lsw.slam.loop.registration.adam): find the camera pose of a keyframe in
fixed Gaussians, plus the per-view exposure (out = exp(a)⊙colour + b), so that the render matches the
keyframe's colour and depth. Instead of ~150 gradient steps through the rasteriser's adjoint, each
evaluation renders once (forward only) and sums the 12×12 normal equations of the linearised render
(lsw.kernels.dense_align: the direct-alignment Jacobians of dense visual odometry, Huber-robust, with the
L1 loss's α^p pixel weights), coarse to fine over an image pyramid (``gn_levels``, factor 2, the
coarsest at least ``gn_min_width`` pixels wide; Huber thresholds × the factor). The evaluation and the
host-side LM are those of the Gauss–Newton tracker (lsw.slam.align: ``AlignStep``,
``LevenbergMarquardt``): a step is kept when it lowers the weight-normalised robust cost (else the
damping grows ×10 and the step is re-solved from the same normal equations); a level ends after
``gn_iterations`` evaluations, or when a kept step moved the pose by less than ``gn_tol`` (m and rad).
ε is the paper's weight-normalised L1 loss at the final pose (summed by the same kernel), the quantity
the Adam path reports too.

Execution: the views run in lock step. In each round every active view solves its step on the host and
launches its evaluation through its own ``lsw.slam.harness.StepHarness`` (on its own CUDA stream with
``streams``), then one synchronisation collects all the sums (and, with them, the harness status:
``status_to_host``). A view's first evaluation of a level runs in the default (exact-count) mode
(``StepHarness.exact_count``) and sizes the fixed capacity of the level's later evaluations ("capacity"
/ "graph" modes, "auto" on CUDA); an evaluation whose render overflowed is redone with the raised
capacity. With "graph" (CUDA) the evaluation is captured once per view and level (the level's camera is
baked into the captured launches: the harness key changes with the level) and replayed. "eager" ("auto"
on the CPU): default-mode renders, one host read each.
"""
from __future__ import annotations

import logging

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, se3_exp
from lsw.slam.align import AlignStep, AlignWeights, LevenbergMarquardt, level_pinhole, pyramid_factors
from lsw.slam.harness import StepHarness, resolve_mode
from lsw.slam.loop.registration.common import checked_view_images

log = logging.getLogger(__name__)

# AlignSteps (image-sized device buffers and pinned host copies) kept between registrations, per
# (device, image size, pyramid factor): loop closure registers many submap pairs with keyframes of one size,
# and pinned allocations are slow. Only free steps are here; a registration takes and gives them back.
_FREE_STEPS: dict = {}


def _take_step(device, hw: tuple, weights: AlignWeights, factor: int) -> AlignStep:
    free = _FREE_STEPS.get((device.alias, hw, factor))
    if not free:
        return AlignStep(device, hw, weights, factor=factor)
    step = free.pop()
    step.weights = weights
    step.set_target(None, None)
    return step


def _give_steps(steps) -> None:
    for step in steps:
        _FREE_STEPS.setdefault((step.device.alias, step.hw, step.factor), []).append(step)


class _View:
    """One view: its images, LM state (pose exp(δ)·T_level, exposure), harness (stream) and the
    ``AlignStep`` of the current level."""

    def __init__(self, view, cfg, device, n_params: int, weights: AlignWeights, mode: str):
        self.view, self.cfg, self.device, self.n_params, self.weights = view, cfg, device, n_params, weights
        self.rgb, self.depth = checked_view_images(view)
        self.T_cw_init = invert_pose(np.asarray(view.c2w_init, dtype=np.float64))
        self.T_level = self.T_cw_init.copy()   # the pose is exp(lm.delta)·T_level (see T_cw)
        self.lm = LevenbergMarquardt(n_params, cfg.gn_damping, cfg.gn_iterations, cfg.gn_tol)
        self.evaluations = 0
        self.n_levels = 0
        self.failed = int((self.depth > 0).sum()) == 0
        stream = wp.Stream(device) if device.is_cuda and cfg.streams else None
        self.h = StepHarness(device, mode, name="registration", stream=stream, status_to_host=True)
        self.step = None
        self.steps = []            # this view's AlignSteps (one per level), given back at the end

    @property
    def T_cw(self) -> np.ndarray:
        """The current pose (4,4) world → camera: exp(delta)·T_level."""
        return se3_exp(self.lm.delta) @ self.T_level

    def _read(self):
        return self.step.read(self.n_params, self.cfg.min_coverage)

    def start_level(self, factor: int) -> None:
        """Upload this level's images and evaluate the current pose synchronously, in the exact-count
        mode: the count sizes the level's fixed capacity."""
        from lsw.kernels import Camera  # noqa: PLC0415
        from lsw.slam.submap import downscale_depth, downscale_rgb  # noqa: PLC0415
        levels = getattr(self.view, "levels", None) or {}
        if factor in levels:
            rgb, depth = levels[factor]
        elif factor > 1:
            rgb, depth = downscale_rgb(self.rgb, factor), downscale_depth(self.depth, factor)
        else:
            rgb, depth = self.rgb, self.depth
        h, w = depth.shape
        self.T_level = self.T_cw
        expo = self.lm.expo
        step = _take_step(self.device, (h, w), self.weights, factor)
        self.steps.append(step)
        with self.h.scope():
            if self.h.stream is not None:
                self.h.stream.wait_stream(wp.get_stream(self.device))
            step.set_images(rgb, depth)
        step.set_target(self.view.gaussians, Camera(*level_pinhole(self.view.pinhole, factor), w, h, self.T_level))
        step.set_params(np.zeros(6), expo)
        self.step, self.factor = step, factor
        self.n_levels += 1
        count = self.h.exact_count(step)
        self.h.begin(count, key=(self.n_levels, factor, (h, w)))   # T_level is baked into a captured graph
        self.evaluations += 1
        wp.synchronize_device(self.device)
        first = self._read()
        if not self.lm.start(first, np.zeros(6), expo):
            self.failed = True

    def launch(self, delta, expo) -> None:
        """Evaluate exp(delta)·T_level with exposure ``expo``; the sums and the status reach the host
        asynchronously (read after a synchronisation)."""
        self.step.set_params(delta, expo)
        self.h.launch(self.step)
        self.evaluations += 1

    def propose(self) -> bool:
        """Solve the damped step from the current normal equations and launch its evaluation."""
        p = self.lm.propose()
        if p is None:
            return False
        self.launch(*p)
        return True

    def accept_or_reject(self) -> bool:
        """Keep or reject the evaluated step; True when its render overflowed the fixed capacity and the
        same step was launched again (the harness raised the capacity; collect again after a sync)."""
        try:
            fits = self.h.status(synced=True).fits
        except ValueError as exc:
            log.warning("registration: view stopped: %s", exc)
            fits, new = True, None
        else:
            new = self._read() if fits else None
        if not fits:
            self.launch(self.lm.delta_new, self.lm.expo_new)
            return True
        if log.isEnabledFor(logging.DEBUG):
            log.debug("gn level %d: cost %.6g -> %s, step %.2e m %.2e rad, lambda %.1e", self.factor,
                      self.lm.cur[2], "none" if new is None else f"{new[2]:.6g}",
                      np.linalg.norm(self.lm.step[:3]), np.linalg.norm(self.lm.step[3:6]), self.lm.lam)
        self.lm.update(new)
        return False


def localize_views_gn(views, cfg, device) -> list:
    """[(c2w (4,4) float64, ε, evaluations, exposure (6,))] per view: the contract of
    lsw.slam.loop.registration.register.localize_keyframes (ε = inf for a view that failed)."""
    if cfg.gn_iterations < 1:
        raise ValueError(f"registration: gn_iterations must be >= 1, got {cfg.gn_iterations}")
    device = wp.get_device(device)
    mode = resolve_mode(None if cfg.mode == "auto" else cfg.mode, device)
    n_params = 12 if cfg.optimize_exposure else 6
    weights = AlignWeights(color_weight=cfg.color_weight, depth_weight=cfg.depth_weight,
                           alpha_power=cfg.alpha_power, min_alpha=cfg.min_alpha, huber_color=cfg.gn_huber_color,
                           huber_depth=cfg.gn_huber_depth, max_depth_step=cfg.gn_max_depth_step)
    states = [_View(v, cfg, device, n_params, weights, mode) for v in views]
    factors = [pyramid_factors(st.depth.shape[1], cfg.gn_levels, cfg.gn_min_width) for st in states]
    n_levels = max((len(f) for f in factors), default=0)
    for level in range(n_levels):          # aligned at the finest level (a narrower image has fewer)
        for st, fs in zip(states, factors):
            k = level - (n_levels - len(fs))
            if k >= 0 and not st.failed:
                st.start_level(fs[k])
        while True:
            launched = [st for st in states if not st.failed and st.lm.active and st.propose()]
            if not launched:
                break
            while launched:        # one synchronisation per round (more only after an overflow)
                wp.synchronize_device(device)
                launched = [st for st in launched if st.accept_or_reject()]
    wp.synchronize_device(device)
    results = []
    for st in states:
        st.h.invalidate()
        _give_steps(st.steps)
        if st.failed:
            results.append((invert_pose(st.T_cw_init), float("inf"), st.evaluations, np.zeros(6)))
        else:   # the finest level is the view's own image: cur[3] is ε at the final pose
            results.append((invert_pose(st.T_cw), float(st.lm.cur[3]), st.evaluations, st.lm.expo))
    return results
