"""Device-resident Adam tracking iteration (``tracking.method: adam``, the paper's path): a step of
``lsw.slam.harness``, run eagerly or replayed as a CUDA graph by ``Tracker``.

Why: a tracking iteration is ~30 small kernel launches; at 640×480 on an H100 their Python launch cost is
larger than the kernels, and the default ``Renderer`` reads the intersection count back every call. Here
everything one iteration touches lives in fixed device buffers, so the iteration can be captured once with
``wp.ScopedCapture`` and replayed ``iter_t`` times with ``wp.capture_launch``:

* **Camera-frame Gaussians.** Per frame, ``lsw.kernels.cull`` writes the submap's Gaussians (those that
  can reach the widened frustum with ``tracking.cull``, else all) transformed into the
  camera frame of the initial pose (μ' = R μ + t, q' = q_R ⊗ q, the other parameters copied) into buffers
  of a fixed length ``n_cap`` ≥ N; rows N..n_cap-1 are padding Gaussians behind the camera (z = −1000 m,
  culled by the projection). The render then uses the identity camera and T_cw' = exp(δ) · I, which is the
  same left-perturbation model as exp(δ) · T_cw0 on the world-frame Gaussians. So neither a new initial
  pose nor mapping changing / reallocating the submap arrays invalidates a captured graph: only
  ``n_cap`` growing, the render capacity changing or the image size changing does. The copies have no
  ``requires_grad``, so tracking computes only the 6 pose gradients (not gradients of every Gaussian).
* **Fixed image buffers.** rgb, depth and the inlier mask are copied in place (``assign``) per frame.
* **On-device bookkeeping** (``_bookkeep``, one thread, after the loss and before the Adam step): keep the
  best finite (loss, δ), set the Adam learning rates of this iteration (base · factor^(it/(n−1)), an
  on-device counter it). The harness folds the renderer's status into a running maximum, so an overflow of
  the fixed capacity in *any* iteration is seen by one read at the end.
* Adam (``lsw.kernels.Adam``) keeps its step count and learning rates on the device; it is reset per frame.

``TrackingStep.iteration(renderer, backward)`` is the one iteration both paths run: with a default-mode
``Renderer`` (eager; one host read per render) or a fixed-capacity one (no host read: capturable).
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _bookkeep(loss: wp.array(dtype=float), delta: wp.array(dtype=float), best: wp.array(dtype=float),
              best_delta: wp.array(dtype=float), counter: wp.array(dtype=int), lr_base: wp.array(dtype=float),
              lr: wp.array(dtype=float), log_factor: float, denom: float):
    l = loss[0]
    finite = wp.isfinite(l)
    for k in range(6):
        if not wp.isfinite(delta[k]):
            finite = False
    if finite and l < best[0]:
        best[0] = l
        for k in range(6):
            best_delta[k] = delta[k]
    it = counter[0]
    f = wp.exp(log_factor * float(it) / denom)
    for k in range(6):
        lr[k] = lr_base[k] * f
    counter[0] = it + 1


def _round_up(x: float, step: int) -> int:
    return int(math.ceil(max(x, 1.0) / step) * step)


class TrackingStep:
    """Fixed device buffers and the one tracking iteration (see the module docstring).

    ``pad``: give the Gaussian buffers head-room (n_cap = 1.25·N rounded up), so a graph survives mapping
    adding Gaussians; False (eager path): n_cap = N exactly."""

    def __init__(self, cfg, intr, device, pad: bool):
        from lsw.kernels import Adam, Camera
        self.cfg = cfg
        self.device = wp.get_device(device)
        self.pad = pad
        self.n_iter = int(cfg.iterations)
        h, w = intr.height, intr.width
        d = self.device
        self.hw = (h, w)
        self.cam = Camera.from_intrinsics(intr, np.eye(4))
        self.rgb = wp.zeros((h, w), dtype=wp.vec3, device=d)
        self.depth = wp.zeros((h, w), dtype=float, device=d)
        self.mask = wp.zeros((h, w), dtype=float, device=d)
        self.loss = wp.zeros(1, dtype=float, device=d, requires_grad=True)
        self.delta = wp.zeros(6, dtype=float, device=d, requires_grad=True)
        self.best = wp.zeros(1, dtype=float, device=d)
        self.best_delta = wp.zeros(6, dtype=float, device=d)
        self.counter = wp.zeros(1, dtype=int, device=d)
        self._inf = wp.array([np.inf], dtype=float, device=d)
        lt, lr = float(cfg.lr_translation), float(cfg.lr_rotation)
        self.lr_base = wp.array(np.array([lt, lt, lt, lr, lr, lr], np.float32), dtype=float, device=d)
        self.opt = Adam([(self.delta, [lt, lt, lt, lr, lr, lr])])
        factor = float(cfg.lr_final_factor)
        if not (factor > 0.0 and math.isfinite(factor)):
            raise ValueError(f"tracking.lr_final_factor: must be a finite number > 0, got {factor}")
        self.log_factor = math.log(factor)
        self.denom = float(max(self.n_iter - 1, 1))
        self.n = 0
        self.n_cap = 0
        self.generation = 0   # bumped when the Gaussian buffers are reallocated (a captured graph is stale)
        self.g = None   # lsw.kernels.Gaussians: camera-frame copies (n_cap rows)
        from lsw.kernels.cull import FrustumCuller
        self.culler = FrustumCuller(d)
        self.intr = intr

    # ------------------------------------------------------------------------------------ per frame
    def load_frame(self, gaussians, T_cw0: np.ndarray, rgb: np.ndarray, depth: np.ndarray,
                   mask: np.ndarray) -> bool:
        """Copy the frame and the camera-frame Gaussians (culled to the widened frustum of T_cw0 when
        ``tracking.cull``; lsw.kernels.cull) into the fixed buffers; reset δ, Adam and the bookkeeping.
        Returns True when the Gaussian buffers were reallocated (a captured graph is stale)."""
        from lsw.kernels.cull import gaussian_buffers
        intr, cfg = self.intr, self.cfg
        n = self.culler.count(gaussians, T_cw0, (intr.fx, intr.fy, intr.cx, intr.cy), intr.width, intr.height,
                              cfg.cull_margin, cull=cfg.cull)
        grown = False
        need = _round_up(1.25 * n, 1024) if self.pad else n
        stale = n > self.n_cap or (self.n_cap > 2 * need if self.pad else n != self.n_cap)
        if self.g is None or stale:
            self.n_cap = need
            self.g = gaussian_buffers(need, self.device)
            self.generation += 1
            grown = True
        self.n = n
        self.culler.write(gaussians, n, self.g)
        self.rgb.assign(np.ascontiguousarray(rgb, np.float32))
        self.depth.assign(np.ascontiguousarray(depth, np.float32))
        self.mask.assign(np.ascontiguousarray(mask, np.float32))
        self.reset()
        return grown

    def reset(self):
        """δ = 0, fresh Adam moments / step count / learning rates, best = +inf, counters zero."""
        self.delta.zero_()
        self.delta.grad.zero_()
        self.opt.reset()
        wp.copy(self.opt.groups[0].lr_arr, self.lr_base)
        wp.copy(self.best, self._inf)
        self.best_delta.zero_()
        self.counter.zero_()

    def set_mask(self, mask: np.ndarray):
        self.mask.assign(np.ascontiguousarray(mask, np.float32))

    # ------------------------------------------------------------------------------------ iteration
    def iteration(self, renderer, backward: bool = True):
        """One iteration: zero grads → render(δ) → tracking loss → [backward] → bookkeeping → [Adam step].
        Launches only (no host read with a fixed-capacity renderer), on fixed buffers: capturable."""
        from lsw.kernels import tracking_loss
        self.loss.zero_()
        if backward:
            self.delta.grad.zero_()
            tape = wp.Tape()
            with tape:
                out = renderer(self.g, self.cam, pose_delta=self.delta)
                tracking_loss(out, self.rgb, self.depth, self.mask, self.cfg.lambda_color, self.loss)
            tape.backward(self.loss)
        else:
            out = renderer(self.g, self.cam, pose_delta=self.delta)
            tracking_loss(out, self.rgb, self.depth, self.mask, self.cfg.lambda_color, self.loss)
        wp.launch(_bookkeep, dim=1,
                  inputs=[self.loss, self.delta, self.best, self.best_delta, self.counter, self.lr_base,
                          self.opt.groups[0].lr_arr, self.log_factor, self.denom], device=self.device,
                  record_tape=False)
        if backward:
            self.opt.step()

    def result(self):
        """(best δ (6,) float64, best loss float): one read at the end of a frame."""
        return self.best_delta.numpy().astype(np.float64), float(self.best.numpy()[0])


class FinalEvaluation:
    """The forward-only evaluation of the final δ (loss + bookkeeping, no Adam step), as a harness step."""

    def __init__(self, step: TrackingStep):
        self.step = step

    def iteration(self, renderer):
        self.step.iteration(renderer, backward=False)
