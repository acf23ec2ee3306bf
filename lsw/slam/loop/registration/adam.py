"""Keyframe localisation by Adam through the rasteriser's adjoint (``RegistrationConfig.method = "adam"``):
the paper's optimiser (LoopSplat supplementary, "3DGS Registration").

Each view's pose_delta δ (T_cw' = se3_exp(δ)·T_cw) and exposure (out = exp(a)⊙colour + b) are optimised
with Adam on L1 colour + L1 depth, all views in lock step, on the device, with no host round trip inside
the loop (the best iterate is kept by a device kernel; the loss is read only at ``check_every``
intervals, or once at the end). ``mode``: "eager" (one default-mode renderer shared by the views, one
host read per render: here), "capacity" / "graph" (fixed-capacity renderers, CUDA graphs:
lsw.slam.loop.registration.adam_step; a view whose capacity overflowed is re-run eagerly), "auto" (graph on CUDA,
eager on the CPU). The learning rates drop by ``plateau_lr_factor`` at a view's first plateau and the
view stops at its second (``plateau_update``).
"""
from __future__ import annotations

import logging

import numpy as np

from lsw.geometry import invert_pose, se3_exp
from lsw.kernels.exposure import alpha_weight, apply_exposure, keep_best

log = logging.getLogger("lsw.slam.loop.registration.register")   # this module's messages are the registration's


class _ViewState:
    """Device buffers of one view, allocated once and reused over the iterations."""

    def __init__(self, view, cfg, device, renderer):
        import warp as wp  # noqa: PLC0415

        from lsw.kernels.adam import Adam  # noqa: PLC0415
        from lsw.slam.loop.registration.adam_step import load_view_buffers  # noqa: PLC0415
        load_view_buffers(self, view, device)
        self.best_loss = wp.array([np.finfo(np.float32).max], dtype=float, device=device)
        lt, lr = cfg.lr_translation, cfg.lr_rotation
        self.lrs = (np.array([lt, lt, lt, lr, lr, lr]), cfg.lr_exposure)
        self.optimizer = Adam([(self.pose_delta, list(self.lrs[0])), (self.exposure, self.lrs[1])])
        self.tape = wp.Tape()
        self.renderer = renderer   # shared by the views: each one's backward runs before the next render
        self.active = self.n_valid > 0
        self.iterations = 0
        self.last_check = np.inf
        self.lr_scale = 1.0        # 1, or plateau_lr_factor after the first plateau (fine phase)
        self.lr_scale_set = 1.0    # the scale the optimiser's rates were last set with


def _iterate(st: _ViewState, cfg, l1_rgb, l1_depth) -> None:
    """One optimisation step of one view (forward, keep-best, backward, Adam), all on the device."""
    tape = st.tape
    st.loss.zero_()
    with tape:
        out = st.renderer(st.gaussians, st.camera, background=(0.0, 0.0, 0.0), pose_delta=st.pose_delta)
    alpha_weight(out.alpha, st.depth, st.weight, power=cfg.alpha_power, min_alpha=cfg.min_alpha)
    inv_n = 1.0 / st.n_valid
    with tape:
        color = apply_exposure(out.color, st.exposure, st.exposed) if cfg.optimize_exposure else out.color
        if cfg.color_weight > 0:
            l1_rgb(color, st.rgb, st.loss, weight=st.weight, scale=cfg.color_weight * inv_n)
        if cfg.depth_weight > 0:
            l1_depth(out.depth, st.depth, st.loss, weight=st.weight, scale=cfg.depth_weight * inv_n)
    keep_best(st.loss, st.pose_delta, st.exposure, st.best_loss, st.best_pose_delta, st.best_exposure)
    tape.backward(st.loss)
    st.optimizer.step()
    tape.reset()  # zeroes every .grad the tape touched: render outputs, exposed image, pose_delta, exposure
    st.iterations += 1


def localize_views_adam(views, cfg, device=None) -> list:
    """[(c2w (4,4) float64, ε, iterations, exposure (6,))] per view: the contract of
    lsw.slam.loop.registration.register.localize_keyframes. The pose is the iterate with the lowest loss (mean per
    valid-depth pixel); ε is the weight-normalised loss there (``_final_residual``)."""
    import warp as wp  # noqa: PLC0415

    from lsw.kernels.rasterize import Renderer  # noqa: PLC0415
    if cfg.iterations < 1:
        raise ValueError(f"registration: iterations must be >= 1, got {cfg.iterations}")
    if not (float(cfg.lr_decay) > 0.0 and np.isfinite(float(cfg.lr_decay))):
        raise ValueError(f"registration: lr_decay must be a finite number > 0, got {cfg.lr_decay}")
    device = wp.get_device(device)
    mode = cfg.mode if cfg.mode != "auto" else ("graph" if device.is_cuda else "eager")
    renderer = Renderer(device, check_inputs=True)
    if mode == "eager":
        states = _localize_eager(views, cfg, device, renderer)
    else:
        from lsw.slam.loop.registration.adam_step import localize_views  # noqa: PLC0415
        states = [None] * len(views)
        redo = []
        for k, (st, ok) in enumerate(localize_views(views, cfg, device, capture=(mode == "graph"),
                                                    streams=cfg.streams)):
            if ok:
                states[k] = st
            else:
                redo.append(k)
        if redo:
            log.info("registration: %d view(s) overflowed the fixed render capacity; re-running eagerly",
                     len(redo))
            for k, st in zip(redo, _localize_eager([views[k] for k in redo], cfg, device, renderer)):
                states[k] = st
    results = []
    for st in states:
        best = float(st.best_loss.numpy()[0]) if st.n_valid > 0 else np.inf
        if not np.isfinite(best) or best >= float(np.finfo(np.float32).max):
            results.append((invert_pose(st.T_cw_init), float("inf"), st.iterations, np.zeros(6)))
            continue
        delta = st.best_pose_delta.numpy().astype(np.float64)
        T_cw = se3_exp(delta) @ st.T_cw_init
        eps = _final_residual(st, cfg, renderer)
        results.append((invert_pose(T_cw), eps, st.iterations,
                        st.best_exposure.numpy().astype(np.float64)))
    return results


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


def _localize_eager(views, cfg, device, renderer) -> list:
    """The eager loop: all views in lock step on one default-mode renderer; returns their _ViewStates."""
    from lsw.kernels.losses import l1_depth, l1_rgb  # noqa: PLC0415
    states = [_ViewState(v, cfg, device, renderer) for v in views]
    decay = float(cfg.lr_decay)
    for it in range(cfg.iterations):
        f = decay ** (it / max(cfg.iterations - 1, 1)) if decay != 1.0 else 1.0
        for st in states:
            if st.active and (it > 0 and (decay != 1.0 or st.lr_scale != st.lr_scale_set)):
                st.optimizer.set_lr(0, list(st.lrs[0] * f * st.lr_scale))
                st.optimizer.set_lr(1, st.lrs[1] * f * st.lr_scale)
                st.lr_scale_set = st.lr_scale
        for st in states:
            if st.active:
                try:
                    _iterate(st, cfg, l1_rgb, l1_depth)
                except ValueError as exc:   # the renderer found a non-finite pose_delta: diverged
                    log.warning("registration: view stopped at iteration %d: %s", st.iterations, exc)
                    st.tape.reset()
                    st.active = False
        if cfg.check_every > 0 and cfg.early_stop_rel > 0 and (it + 1) % cfg.check_every == 0:
            for st in states:
                if st.active and plateau_update(st, float(st.best_loss.numpy()[0]), cfg):
                    st.active = False
        if not any(st.active for st in states):
            break
    return states


def _final_residual(st, cfg, renderer) -> float:
    """ε at the best iterate of an Adam-path view (``render_residual``): one render, no tape."""
    import warp as wp  # noqa: PLC0415

    from lsw.slam.loop.registration.register import render_residual  # noqa: PLC0415
    wp.copy(st.pose_delta, st.best_pose_delta)
    out = renderer(st.gaussians, st.camera, background=(0.0, 0.0, 0.0), pose_delta=st.pose_delta)
    ex = st.best_exposure.numpy().astype(np.float64) if cfg.optimize_exposure else None
    return render_residual(out.color.numpy(), out.depth.numpy(), out.alpha.numpy(), st.rgb_host,
                           st.depth_host, st.n_valid, ex, cfg)
