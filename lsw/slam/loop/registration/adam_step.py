"""Device-resident keyframe localisation for 3DGS registration: fixed buffers, a capturable iteration,
CUDA-graph replay and (optionally) one CUDA stream per view.

Why: localising one keyframe is up to ``iterations`` Adam steps of ~40 small launches each (render,
alpha weight, exposure, two L1 losses, keep-best, backward, Adam). Run eagerly, every render also
reads the intersection count back to the host (one sync). Here each view owns

* a fixed-capacity ``Renderer`` (capacity = 1.5 × the count of its initial render + head-room, so the
  render makes no host read; an overflow in any iteration is seen in ``status_max`` at the next check
  and the view is re-run on the eager path),
* fixed image / parameter / Adam buffers, and
* ``_bookkeep`` (one thread, after the loss, before the Adam step): keep the best finite
  (loss, δ, exposure), set this iteration's learning rates lr·decay^(it/(n−1)) from an on-device
  counter, and fold the renderer's status into a running maximum,

so one iteration is pure launches on fixed buffers: ``mode="graph"`` captures it once per view
(``wp.ScopedCapture``) and replays it (``wp.capture_launch``); ``mode="capacity"`` runs the same
launches without capture (CPU-testable). With ``streams`` (CUDA) each view is captured and replayed on
its own stream, so the small per-view kernels of the 2k views overlap on the GPU. The host reads the
best losses only every ``check_every`` iterations (early stop), exactly like the eager path, and the
result is the best iterate of each view: the same contract as ``registration.localize_keyframes``.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp

from lsw.slam.frontend.tracking_step import _round_up

log = logging.getLogger(__name__)

wp.set_module_options({"enable_backward": False})

_CAPACITY_FACTOR = 1.5        # capacity = factor × initial intersection count + head-room
_CAPACITY_HEADROOM = 65536
_CAPACITY_STEP = 16384         # capacities are rounded up to a multiple of this


@wp.kernel
def _bookkeep(loss: wp.array(dtype=float), delta: wp.array(dtype=float), expo: wp.array(dtype=float),
              best: wp.array(dtype=float), best_delta: wp.array(dtype=float), best_expo: wp.array(dtype=float),
              counter: wp.array(dtype=int), lr_pose_base: wp.array(dtype=float), lr_pose: wp.array(dtype=float),
              lr_expo_base: float, lr_expo: wp.array(dtype=float), lr_scale: wp.array(dtype=float),
              log_decay: float, denom: float,
              status: wp.array(dtype=int), status_max: wp.array(dtype=int)):
    l = loss[0]
    finite = wp.isfinite(l)
    for k in range(6):
        if not wp.isfinite(delta[k]) or not wp.isfinite(expo[k]):
            finite = False
    if finite and l < best[0]:
        best[0] = l
        for k in range(6):
            best_delta[k] = delta[k]
            best_expo[k] = expo[k]
    it = counter[0]
    f = wp.exp(log_decay * float(it) / denom) * lr_scale[0]
    for k in range(6):
        lr_pose[k] = lr_pose_base[k] * f
    lr_expo[0] = lr_expo_base * f
    counter[0] = it + 1
    for k in range(status.shape[0]):
        status_max[k] = wp.max(status_max[k], status[k])


def checked_view_images(view) -> tuple:
    """(rgb (H,W,3) float32, depth (H,W) float32 with non-finite / non-positive → 0) of a
    LocalizationView; ValueError when their shapes do not match."""
    rgb = np.ascontiguousarray(view.rgb, dtype=np.float32)
    depth = np.ascontiguousarray(view.depth, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(f"registration: keyframe rgb {rgb.shape} / depth {depth.shape} do not match")
    return rgb, np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def load_view_buffers(obj, view, device) -> None:
    """Set the per-view attributes both localisation paths share on ``obj``: the checked host images
    (rgb_host (H,W,3), depth_host (H,W), invalid depth → 0), n_valid, camera (Camera at T_cw_init),
    gaussians, and the device buffers rgb, depth, weight, exposed (grad), pose_delta (6, grad),
    exposure (6, grad), loss (1, grad), best_pose_delta (6), best_exposure (6)."""
    from lsw.geometry import invert_pose
    from lsw.kernels import Camera
    rgb, depth = checked_view_images(view)
    h, w = depth.shape
    fx, fy, cx, cy = view.pinhole
    obj.T_cw_init = invert_pose(view.c2w_init)
    obj.camera = Camera(fx, fy, cx, cy, w, h, obj.T_cw_init)
    obj.gaussians = view.gaussians
    obj.n_valid = int((depth > 0).sum())
    obj.rgb_host, obj.depth_host = rgb, depth
    obj.rgb = wp.array(rgb, dtype=wp.vec3, device=device)
    obj.depth = wp.array(depth, dtype=float, device=device)
    obj.weight = wp.zeros((h, w), dtype=float, device=device)
    obj.exposed = wp.zeros((h, w), dtype=wp.vec3, device=device, requires_grad=True)
    obj.pose_delta = wp.zeros(6, dtype=float, device=device, requires_grad=True)
    obj.exposure = wp.zeros(6, dtype=float, device=device, requires_grad=True)
    obj.loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    obj.best_pose_delta = wp.zeros(6, dtype=float, device=device)
    obj.best_exposure = wp.zeros(6, dtype=float, device=device)


class ViewStep:
    """Fixed device buffers of one view and its one iteration (see the module docstring)."""

    def __init__(self, view, cfg, device):
        from lsw.kernels import Adam
        d = self.device = wp.get_device(device)
        self.cfg = cfg
        load_view_buffers(self, view, d)
        self.best_loss = wp.zeros(1, dtype=float, device=d)
        self.counter = wp.zeros(1, dtype=int, device=d)
        self.lr_scale_arr = wp.ones(1, dtype=float, device=d)   # plateau scale, set by the host at checks
        self.status_max = wp.zeros(8, dtype=int, device=d)
        self._inf = wp.array([np.finfo(np.float32).max], dtype=float, device=d)
        lt, lr = float(cfg.lr_translation), float(cfg.lr_rotation)
        self.lr_pose_base = wp.array(np.array([lt, lt, lt, lr, lr, lr], np.float32), dtype=float, device=d)
        self.lr_expo_base = float(cfg.lr_exposure)
        self.optimizer = Adam([(self.pose_delta, [lt, lt, lt, lr, lr, lr]), (self.exposure, self.lr_expo_base)])
        self.log_decay = math.log(float(cfg.lr_decay))   # checked > 0 by registration.localize_keyframes
        self.denom = float(max(int(cfg.iterations) - 1, 1))
        self.inv_n = 1.0 / max(self.n_valid, 1)
        self.renderer = None      # fixed-capacity lsw.kernels.Renderer (set by localize_views)
        self.stream = None        # wp.Stream of this view (CUDA, streams=True)
        self.graph = None
        self.active = self.n_valid > 0
        self.iterations = 0
        self.last_check = np.inf
        self.lr_scale = 1.0
        self.overflowed = False
        self.diverged = False

    def reset(self):
        """δ = 0, exposure = 0, fresh Adam state and learning rates, best = +max, counters zero."""
        for a in (self.pose_delta, self.exposure):
            a.zero_()
            a.grad.zero_()
        self.optimizer.reset()
        wp.copy(self.optimizer.groups[0].lr_arr, self.lr_pose_base)
        self.optimizer.groups[1].lr_arr.fill_(self.lr_expo_base)
        wp.copy(self.best_loss, self._inf)
        self.best_pose_delta.zero_()
        self.best_exposure.zero_()
        self.counter.zero_()
        self.lr_scale_arr.fill_(1.0)
        self.status_max.zero_()

    def iteration(self):
        """zero grads → render(δ) → weight → exposure → L1 colour + depth → keep-best/lr/status → backward
        → Adam. Launches only, on fixed buffers (no host read with the fixed-capacity renderer)."""
        from lsw.kernels import l1_depth, l1_rgb
        from lsw.kernels.exposure import alpha_weight, apply_exposure
        cfg = self.cfg
        self.loss.zero_()
        self.loss.grad.zero_()
        self.pose_delta.grad.zero_()
        self.exposure.grad.zero_()
        self.exposed.grad.zero_()
        tape = wp.Tape()
        with tape:
            out = self.renderer(self.gaussians, self.camera, background=(0.0, 0.0, 0.0),
                                pose_delta=self.pose_delta)
        alpha_weight(out.alpha, self.depth, self.weight, power=cfg.alpha_power, min_alpha=cfg.min_alpha)
        with tape:
            color = apply_exposure(out.color, self.exposure, self.exposed) if cfg.optimize_exposure else out.color
            if cfg.color_weight > 0:
                l1_rgb(color, self.rgb, self.loss, weight=self.weight, scale=cfg.color_weight * self.inv_n)
            if cfg.depth_weight > 0:
                l1_depth(out.depth, self.depth, self.loss, weight=self.weight, scale=cfg.depth_weight * self.inv_n)
        opt = self.optimizer
        wp.launch(_bookkeep, dim=1,
                  inputs=[self.loss, self.pose_delta, self.exposure, self.best_loss, self.best_pose_delta,
                          self.best_exposure, self.counter, self.lr_pose_base, opt.groups[0].lr_arr,
                          self.lr_expo_base, opt.groups[1].lr_arr, self.lr_scale_arr, self.log_decay, self.denom,
                          self.renderer._status, self.status_max], device=self.device, record_tape=False)
        tape.backward(self.loss)
        opt.step()

    def launch(self):
        """One iteration: the captured graph (on this view's stream) or the launches themselves."""
        if self.graph is not None:
            wp.capture_launch(self.graph, stream=self.stream)
        elif self.stream is not None:
            with wp.ScopedStream(self.stream):
                self.iteration()
        else:
            self.iteration()
        self.iterations += 1


def _check_status(st: ViewStep) -> None:
    """Overflow / non-finite flags of the iterations since the last reset (one small read)."""
    from lsw.kernels import project
    status = st.status_max.numpy()
    if int(status[project.STATUS_COUNT]) > st.renderer.capacity:
        st.overflowed = True
        st.active = False
    elif any(status[slot] for slot in project.STATUS_BAD.values()):
        st.diverged = True
        st.active = False


def localize_views(views, cfg, device, capture: bool, streams: bool):
    """Localise ``views`` (registration.LocalizationView) with fixed-capacity renderers, captured as CUDA
    graphs when ``capture``. Returns [(ViewStep, ok)] where ok is False for a view whose fixed capacity
    overflowed (the caller re-runs it eagerly); best loss / δ / exposure are in the ViewStep buffers."""
    from lsw.kernels import Renderer
    from lsw.slam.loop.registration.adam import plateau_update
    dev = wp.get_device(device)
    states = [ViewStep(v, cfg, dev) for v in views]
    probe = Renderer(dev, check_inputs=True)
    use_streams = bool(streams) and dev.is_cuda and len(states) > 1
    main_stream = wp.get_stream(dev) if dev.is_cuda else None
    for st in states:
        if not st.active:
            continue
        count = probe(st.gaussians, st.camera, background=(0.0, 0.0, 0.0), pose_delta=st.pose_delta).n_intersections
        st.renderer = Renderer(dev, check_inputs=True,
                               capacity=_round_up(_CAPACITY_FACTOR * count + _CAPACITY_HEADROOM, _CAPACITY_STEP))
        if use_streams:
            st.stream = wp.Stream(dev)
        # warm-up: one iteration allocates every buffer the iteration touches; then start afresh
        st.reset()
        st.iteration()
        st.reset()
    if capture:
        for st in states:
            if not st.active:
                continue
            try:
                if st.stream is not None:
                    st.stream.wait_stream(main_stream)
                    with wp.ScopedStream(st.stream), wp.ScopedCapture(device=dev) as cap:
                        st.iteration()
                else:
                    with wp.ScopedCapture(device=dev) as cap:
                        st.iteration()
                st.graph = cap.graph
            except Exception as exc:             # never fail a registration because of capture
                log.warning("registration: CUDA graph capture failed (%s: %s); running launches eagerly",
                            type(exc).__name__, exc)
                st.graph = None
    elif use_streams:
        for st in states:
            if st.stream is not None:
                st.stream.wait_stream(main_stream)

    n_iter = int(cfg.iterations)
    check = int(cfg.check_every) if cfg.check_every > 0 else n_iter
    for it in range(n_iter):
        for st in states:
            if st.active:
                st.launch()
        last = it + 1 == n_iter
        if (it + 1) % check == 0 or last:
            wp.synchronize_device(dev)
            for st in states:
                if not st.active:
                    continue
                _check_status(st)
                if not st.active or last or cfg.check_every <= 0 or cfg.early_stop_rel <= 0:
                    continue
                scale = st.lr_scale
                if plateau_update(st, float(st.best_loss.numpy()[0]), cfg):
                    st.active = False
                elif st.lr_scale != scale:   # fine phase: the next iterations read the new scale
                    st.lr_scale_arr.fill_(st.lr_scale)
            if not any(st.active for st in states):
                break
            if use_streams:   # order the host's small writes (lr scale) before the views' next iterations
                for st in states:
                    if st.active:
                        st.stream.wait_stream(main_stream)
    wp.synchronize_device(dev)
    for st in states:
        if st.diverged:
            log.warning("registration: view stopped at iteration %d: non-finite pose or exposure", st.iterations)
        st.graph = None
    return [(st, not st.overflowed) for st in states]
