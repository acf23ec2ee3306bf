"""Keyframe localisation by Adam through the rasteriser's adjoint (``RegistrationConfig.method = "adam"``):
the paper's optimiser (LoopSplat supplementary, "3DGS Registration").

Each view's pose_delta δ (T_cw' = se3_exp(δ)·T_cw) and exposure (out = exp(a)⊙colour + b) are optimised
with Adam on L1 colour + L1 depth, all views in lock step. One iteration of one view is ``AdamView.iteration``
(render, alpha weight, exposure, the two L1 losses, bookkeeping, backward, Adam): launches only, on fixed
buffers, so it runs unchanged through a ``lsw.slam.harness.StepHarness`` (one per view, on its own CUDA
stream with ``streams``) in every ``mode``:

* "eager" (and "auto" on the CPU): default-mode renders (one host read each);
* "capacity": fixed-capacity renders (1.5 × the count of the view's initial render + head-room, no host
  read of their own); "graph" (and "auto" on CUDA): the same iteration captured once per view as a CUDA
  graph and replayed. A view whose render overflowed its capacity (seen in the harness status at the next
  check) is re-run on the eager path.

The bookkeeping kernel (one thread, after the loss, before the Adam step) keeps the best finite
(loss, δ, exposure) and sets this iteration's learning rates from a table (lr·decay^(it/(n−1)) × the plateau
scale, computed on the host in float64 as a host-side schedule would set them) indexed by an on-device
counter — so no host round trip is needed inside the loop. The host reads the best losses only every
``check_every`` iterations: the learning rates drop by ``plateau_lr_factor`` at a view's first plateau and
the view stops at its second (``plateau_update``). The result is each view's best iterate.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, se3_exp
from lsw.slam.harness import StepHarness, resolve_mode
from lsw.slam.loop.registration.common import checked_view_images, render_residual

log = logging.getLogger("lsw.slam.loop.registration.register")   # this module's messages are the registration's

wp.set_module_options({"enable_backward": False})

_FLOAT_MAX = float(np.finfo(np.float32).max)


@wp.kernel
def _bookkeep(loss: wp.array(dtype=float), delta: wp.array(dtype=float), expo: wp.array(dtype=float),
              best: wp.array(dtype=float), best_delta: wp.array(dtype=float), best_expo: wp.array(dtype=float),
              counter: wp.array(dtype=int), phase: wp.array(dtype=int), lr_table: wp.array3d(dtype=float),
              lr_pose: wp.array(dtype=float), lr_expo: wp.array(dtype=float)):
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
    it = wp.min(counter[0], lr_table.shape[1] - 1)
    p = phase[0]
    for k in range(6):
        lr_pose[k] = lr_table[p, it, k]
    lr_expo[0] = lr_table[p, it, 6]
    counter[0] = counter[0] + 1


def lr_table(cfg) -> np.ndarray:
    """(2, iterations, 7) float32: the learning rates (pose (6), exposure) of each iteration, without (0)
    and with (1) the plateau factor: lr·decay^(it/(n−1))·scale, in float64, then rounded."""
    n = int(cfg.iterations)
    lt, lr = float(cfg.lr_translation), float(cfg.lr_rotation)
    pose = np.array([lt, lt, lt, lr, lr, lr])
    decay = float(cfg.lr_decay)
    factor = float(cfg.plateau_lr_factor)
    out = np.zeros((2, n, 7), np.float32)
    for p, scale in enumerate((1.0, factor if 0.0 < factor < 1.0 else 1.0)):
        for it in range(n):
            f = decay ** (it / max(n - 1, 1)) if decay != 1.0 else 1.0
            out[p, it, :6] = (pose * f * scale).astype(np.float32)
            out[p, it, 6] = np.float32(float(cfg.lr_exposure) * f * scale)
    return out


class AdamView:
    """Fixed device buffers of one view and its one iteration (see the module docstring). Host state:
    ``active``, ``iterations``, the plateau state (``last_check``, ``lr_scale``) and ``harness``."""

    def __init__(self, view, cfg, device, harness: StepHarness, table=None):
        from lsw.kernels import Adam, Camera  # noqa: PLC0415
        d = self.device = wp.get_device(device)
        self.cfg, self.harness = cfg, harness
        rgb, depth = checked_view_images(view)
        h, w = depth.shape
        self.T_cw_init = invert_pose(view.c2w_init)
        self.camera = Camera(*view.pinhole, w, h, self.T_cw_init)
        self.gaussians = view.gaussians
        self.n_valid = int((depth > 0).sum())
        self.inv_n = 1.0 / max(self.n_valid, 1)
        self.rgb_host, self.depth_host = rgb, depth
        with harness.scope():
            self.rgb = wp.array(rgb, dtype=wp.vec3, device=d)
            self.depth = wp.array(depth, dtype=float, device=d)
            self.weight = wp.zeros((h, w), dtype=float, device=d)
            self.exposed = wp.zeros((h, w), dtype=wp.vec3, device=d, requires_grad=True)
            self.pose_delta = wp.zeros(6, dtype=float, device=d, requires_grad=True)
            self.exposure = wp.zeros(6, dtype=float, device=d, requires_grad=True)
            self.loss = wp.zeros(1, dtype=float, device=d, requires_grad=True)
            self.best_loss = wp.array([_FLOAT_MAX], dtype=float, device=d)
            self.best_pose_delta = wp.zeros(6, dtype=float, device=d)
            self.best_exposure = wp.zeros(6, dtype=float, device=d)
            self.counter = wp.zeros(1, dtype=int, device=d)
            self.phase = wp.zeros(1, dtype=int, device=d)     # 0, or 1 after the first plateau (fine phase)
            self.lr_table = wp.array(lr_table(cfg) if table is None else table, dtype=float, device=d)
        lt, lr = float(cfg.lr_translation), float(cfg.lr_rotation)
        self.optimizer = Adam([(self.pose_delta, [lt, lt, lt, lr, lr, lr]), (self.exposure, float(cfg.lr_exposure))])
        self.active = self.n_valid > 0
        self.iterations = 0
        self.last_check = np.inf
        self.lr_scale = 1.0        # 1, or plateau_lr_factor after the first plateau (fine phase)
        self.overflowed = False

    def iteration(self, renderer) -> None:
        """zero grads → render(δ) → weight → exposure → L1 colour + depth → bookkeeping (best, learning
        rates) → backward → Adam. Launches only, on fixed buffers (no host read with a fixed-capacity
        renderer): capturable."""
        from lsw.kernels import l1_depth, l1_rgb  # noqa: PLC0415
        from lsw.kernels.exposure import alpha_weight, apply_exposure  # noqa: PLC0415
        cfg = self.cfg
        for a in (self.loss, self.loss.grad, self.pose_delta.grad, self.exposure.grad, self.exposed.grad):
            a.zero_()
        tape = wp.Tape()
        with tape:
            out = renderer(self.gaussians, self.camera, background=(0.0, 0.0, 0.0), pose_delta=self.pose_delta)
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
                          self.best_exposure, self.counter, self.phase, self.lr_table, opt.groups[0].lr_arr,
                          opt.groups[1].lr_arr], device=self.device, record_tape=False)
        tape.backward(self.loss)
        opt.step()

    def best(self) -> float:
        """The best loss so far (one host read)."""
        return float(self.best_loss.numpy()[0])

    def final_residual(self) -> float:
        """ε at the best iterate (``render_residual``): one render, no tape."""
        wp.copy(self.pose_delta, self.best_pose_delta)
        out = self.harness.eager(self.gaussians, self.camera, background=(0.0, 0.0, 0.0), pose_delta=self.pose_delta)
        ex = self.best_exposure.numpy().astype(np.float64) if self.cfg.optimize_exposure else None
        return render_residual(out.color.numpy(), out.depth.numpy(), out.alpha.numpy(), self.rgb_host,
                               self.depth_host, self.n_valid, ex, self.cfg)


def plateau_update(st, best: float, cfg) -> bool:
    """At a check (every ``check_every`` iterations): True when ``best`` improved less than
    ``early_stop_rel`` since the last check. The first plateau of a view drops its learning-rate scale to
    ``plateau_lr_factor`` (``st.lr_scale``: the fine phase) and returns False; the next one (or the first,
    with a factor of 1) means the view has converged: the caller stops it."""
    stalled = np.isfinite(st.last_check) and best > st.last_check * (1.0 - cfg.early_stop_rel)
    st.last_check = best
    if not stalled:
        return False
    factor = float(cfg.plateau_lr_factor)
    if st.lr_scale == 1.0 and 0.0 < factor < 1.0:
        st.lr_scale = factor
        st.last_check = np.inf
        return False
    return True


def _run(views, cfg, device, mode: str) -> list:
    """Localise ``views`` in lock step, each through its own harness in ``mode``; returns their AdamViews
    (``overflowed``: the fixed capacity of that view overflowed, its result is incomplete)."""
    n_iter = int(cfg.iterations)
    use_streams = bool(cfg.streams) and device.is_cuda and len(views) > 1 and mode != "eager"
    main = wp.get_stream(device) if device.is_cuda else None
    table = lr_table(cfg)
    states = []
    for v in views:
        h = StepHarness(device, mode, name="registration", stream=wp.Stream(device) if use_streams else None,
                        status_to_host=True)
        st = AdamView(v, cfg, device, h, table)
        if st.active and mode != "eager":   # the view's initial render sizes its capacity
            with h.scope():
                count = h.eager(st.gaussians, st.camera, background=(0.0, 0.0, 0.0),
                                pose_delta=st.pose_delta).n_intersections
            h.begin(count, key=id(st))
        if h.stream is not None:
            h.stream.wait_stream(main)
        states.append(st)
    check = int(cfg.check_every) if cfg.check_every > 0 else n_iter
    early = cfg.check_every > 0 and cfg.early_stop_rel > 0
    for it in range(n_iter):
        for st in states:
            if not st.active:
                continue
            try:
                st.harness.launch(st)
            except ValueError as exc:   # eager: the renderer found a non-finite pose_delta (diverged)
                log.warning("registration: view stopped at iteration %d: %s", st.iterations, exc)
                st.active = False
                continue
            st.iterations += 1
        last = it + 1 == n_iter
        if not ((it + 1) % check == 0 or last):
            continue
        if mode != "eager":
            wp.synchronize_device(device)
        for st in states:
            if not st.active:
                continue
            if mode != "eager":
                try:
                    status = st.harness.status(synced=True)
                except ValueError as exc:
                    status = exc
                if isinstance(status, Exception) or status.bad_pose:
                    log.warning("registration: view stopped at iteration %d: %s", st.iterations,
                                status if isinstance(status, Exception) else "non-finite pose or exposure")
                    st.active = False
                    continue
                if not status.fits:
                    st.overflowed, st.active = True, False
                    continue
            if last or not early:
                continue
            scale = st.lr_scale
            if plateau_update(st, st.best(), cfg):
                st.active = False
            elif st.lr_scale != scale:   # fine phase: the next iterations read the other table row
                with st.harness.scope():
                    st.phase.fill_(1)
        if not any(st.active for st in states):
            break
    wp.synchronize_device(device)
    for st in states:
        st.harness.invalidate()
    return states


def localize_views_adam(views, cfg, device=None) -> list:
    """[(c2w (4,4) float64, ε, iterations, exposure (6,))] per view: the contract of
    lsw.slam.loop.registration.register.localize_keyframes. The pose is the iterate with the lowest loss
    (mean per valid-depth pixel); ε is the weight-normalised loss there (``AdamView.final_residual``)."""
    if cfg.iterations < 1:
        raise ValueError(f"registration: iterations must be >= 1, got {cfg.iterations}")
    if not (float(cfg.lr_decay) > 0.0 and math.isfinite(float(cfg.lr_decay))):
        raise ValueError(f"registration: lr_decay must be a finite number > 0, got {cfg.lr_decay}")
    device = wp.get_device(device)
    mode = resolve_mode(None if cfg.mode == "auto" else cfg.mode, device)
    states = _run(views, cfg, device, mode)
    redo = [k for k, st in enumerate(states) if st.overflowed]
    if redo:
        log.info("registration: %d view(s) overflowed the fixed render capacity; re-running eagerly", len(redo))
        for k, st in zip(redo, _run([views[k] for k in redo], cfg, device, "eager")):
            states[k] = st
    results = []
    for st in states:
        best = st.best() if st.n_valid > 0 else np.inf
        if not np.isfinite(best) or best >= _FLOAT_MAX:
            results.append((invert_pose(st.T_cw_init), float("inf"), st.iterations, np.zeros(6)))
            continue
        T_cw = se3_exp(st.best_pose_delta.numpy().astype(np.float64)) @ st.T_cw_init
        results.append((invert_pose(T_cw), st.final_residual(), st.iterations,
                        st.best_exposure.numpy().astype(np.float64)))
    return results
