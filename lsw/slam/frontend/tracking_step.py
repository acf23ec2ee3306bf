"""Device-resident tracking iteration, shared by the eager path and the CUDA-graph path of ``Tracker``.

Why: a tracking iteration is ~30 small kernel launches; at 640×480 on an H100 their Python launch cost is
larger than the kernels, and the default ``Renderer`` reads the intersection count back every call. Here
everything one iteration touches lives in fixed device buffers, so the iteration can be captured once with
``wp.ScopedCapture`` and replayed ``iter_t`` times with ``wp.capture_launch``:

* **Camera-frame Gaussians.** Per frame, one kernel writes the submap's Gaussians transformed into the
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
  on-device counter it), and fold the renderer's status (intersection count, non-finite flags) into a
  running maximum, so an overflow of the fixed capacity in *any* iteration is seen by one read at the end.
* Adam (``lsw.kernels.Adam``) keeps its step count and learning rates on the device; it is reset per frame.

``TrackingStep.iteration(renderer, backward)`` is the one iteration both paths run: with a default-mode
``Renderer`` (eager; one host read per render) or a fixed-capacity one (no host read: capturable).
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from lsw.geometry import rotmat_to_quat

wp.set_module_options({"enable_backward": False})

PAD_Z = -1000.0     # camera-frame z of the padding Gaussians (behind the camera: culled)


@wp.kernel
def _to_camera_frame(means: wp.array(dtype=wp.vec3), log_scales: wp.array(dtype=wp.vec3),
                     quats: wp.array(dtype=wp.vec4), opacity_logits: wp.array(dtype=float),
                     colors: wp.array(dtype=wp.vec3), n: int, R: wp.mat33d, t: wp.vec3d, qr: wp.vec4d,
                     out_means: wp.array(dtype=wp.vec3), out_log_scales: wp.array(dtype=wp.vec3),
                     out_quats: wp.array(dtype=wp.vec4), out_opacity: wp.array(dtype=float),
                     out_colors: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    if i >= n:
        out_means[i] = wp.vec3(0.0, 0.0, PAD_Z)
        out_log_scales[i] = wp.vec3(-4.6, -4.6, -4.6)
        out_quats[i] = wp.vec4(1.0, 0.0, 0.0, 0.0)
        out_opacity[i] = -20.0
        out_colors[i] = wp.vec3(0.0, 0.0, 0.0)
        return
    m = means[i]
    p = R * wp.vec3d(wp.float64(m[0]), wp.float64(m[1]), wp.float64(m[2])) + t
    out_means[i] = wp.vec3(float(p[0]), float(p[1]), float(p[2]))
    q = quats[i]
    w1 = qr[0]
    x1 = qr[1]
    y1 = qr[2]
    z1 = qr[3]
    w2 = wp.float64(q[0])
    x2 = wp.float64(q[1])
    y2 = wp.float64(q[2])
    z2 = wp.float64(q[3])
    out_quats[i] = wp.vec4(float(w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2),
                           float(w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2),
                           float(w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2),
                           float(w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2))
    out_log_scales[i] = log_scales[i]
    out_opacity[i] = opacity_logits[i]
    out_colors[i] = colors[i]


@wp.kernel
def _bookkeep(loss: wp.array(dtype=float), delta: wp.array(dtype=float), best: wp.array(dtype=float),
              best_delta: wp.array(dtype=float), counter: wp.array(dtype=int), lr_base: wp.array(dtype=float),
              lr: wp.array(dtype=float), log_factor: float, denom: float, status: wp.array(dtype=int),
              status_max: wp.array(dtype=int)):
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
    for k in range(status.shape[0]):
        status_max[k] = wp.max(status_max[k], status[k])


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
        self.cam = Camera(intr.fx, intr.fy, intr.cx, intr.cy, w, h, np.eye(4))
        self.rgb = wp.zeros((h, w), dtype=wp.vec3, device=d)
        self.depth = wp.zeros((h, w), dtype=float, device=d)
        self.mask = wp.zeros((h, w), dtype=float, device=d)
        self.loss = wp.zeros(1, dtype=float, device=d, requires_grad=True)
        self.delta = wp.zeros(6, dtype=float, device=d, requires_grad=True)
        self.best = wp.zeros(1, dtype=float, device=d)
        self.best_delta = wp.zeros(6, dtype=float, device=d)
        self.counter = wp.zeros(1, dtype=int, device=d)
        self.status_max = wp.zeros(8, dtype=int, device=d)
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
        self.g = None   # lsw.kernels.Gaussians: camera-frame copies (n_cap rows)

    # ------------------------------------------------------------------------------------ per frame
    def load_frame(self, gaussians, T_cw0: np.ndarray, rgb: np.ndarray, depth: np.ndarray,
                   mask: np.ndarray) -> bool:
        """Copy the frame and the camera-frame Gaussians into the fixed buffers; reset δ, Adam and the
        bookkeeping. Returns True when the Gaussian buffers were reallocated (a captured graph is stale)."""
        from lsw.kernels import Gaussians
        n = len(gaussians)
        grown = False
        need = _round_up(1.25 * n, 1024) if self.pad else n
        stale = n > self.n_cap or (self.n_cap > 2 * need if self.pad else n != self.n_cap)
        if self.g is None or stale:
            d = self.device
            self.n_cap = need
            self.g = Gaussians(wp.zeros(need, dtype=wp.vec3, device=d), wp.zeros(need, dtype=wp.vec3, device=d),
                               wp.zeros(need, dtype=wp.vec4, device=d), wp.zeros(need, dtype=float, device=d),
                               wp.zeros(need, dtype=wp.vec3, device=d))
            grown = True
        self.n = n
        R = np.asarray(T_cw0[:3, :3], np.float64)
        qr = rotmat_to_quat(R).reshape(4)
        src = gaussians
        g = self.g
        if self.n_cap > 0:
            wp.launch(_to_camera_frame, dim=self.n_cap,
                      inputs=[src.means, src.log_scales, src.quats, src.opacity_logits, src.colors, n,
                              wp.mat33d(*R.reshape(-1)), wp.vec3d(*np.asarray(T_cw0[:3, 3], np.float64)),
                              wp.vec4d(*qr), g.means, g.log_scales, g.quats, g.opacity_logits, g.colors],
                      device=self.device)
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
        self.status_max.zero_()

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
                          self.opt.groups[0].lr_arr, self.log_factor, self.denom, renderer._status,
                          self.status_max], device=self.device, record_tape=False)
        if backward:
            self.opt.step()

    def current_delta(self) -> np.ndarray:
        return self.delta.numpy().astype(np.float64)

    def result(self):
        """(best δ (6,) float64, best loss float, status_max (8,) int): one read at the end of a frame."""
        return (self.best_delta.numpy().astype(np.float64), float(self.best.numpy()[0]),
                self.status_max.numpy().copy())
