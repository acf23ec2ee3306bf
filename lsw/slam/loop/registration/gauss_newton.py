"""Keyframe localisation by Levenberg–Marquardt on dense RGB-D alignment (``RegistrationConfig.method =
"gauss_newton"``, the default).

The same problem as the Adam path of lsw.slam.loop.registration.register: find the camera pose of a keyframe in fixed
Gaussians, plus the per-view exposure (out = exp(a)⊙colour + b), so that the render matches the
keyframe's colour and depth. Instead of ~150 gradient steps through the rasteriser's adjoint, each
iteration renders once (forward only) and solves the 12×12 normal equations of the linearised render
(lsw.kernels.dense_align: the direct-alignment Jacobians of dense visual odometry, Huber-robust, with the
L1 loss's α^p pixel weights), coarse to fine over an image pyramid (``gn_levels``, factor 2, the
coarsest at least ``gn_min_width`` pixels wide; Huber thresholds × the factor). A step is kept when it
lowers the weight-normalised robust cost (else the damping grows ×10 and the step is re-solved from the
same normal equations); a level ends after ``gn_iterations`` evaluations, or when a kept step moved the
pose by less than ``gn_tol`` (m and rad). ε is the paper's weight-normalised L1 loss at the final pose
(summed by the same kernel), the quantity the Adam path reports too.

Execution: the views run in lock step. In each round every active view solves its step on the host and
launches its evaluation (on its own CUDA stream with ``streams``), then one synchronisation collects all
the sums. ``mode`` "capacity" / "graph" (and "auto" on CUDA): a view's first render of a level runs in
the default (exact-count) mode and sets a fixed capacity (1.5 × that count + head-room) for the level's
later renders, so they make no host read of their own (a render whose count exceeded the capacity is
redone with a larger one); with "graph" (CUDA) one evaluation per view and level is captured as a CUDA
graph and replayed. "eager" (and "auto" on the CPU): default-mode renders, one host read each.
"""
from __future__ import annotations

import contextlib
import logging

import numpy as np

from lsw.geometry import invert_pose, se3_exp, se3_log

log = logging.getLogger(__name__)

_CAPACITY_FACTOR = 1.5
_CAPACITY_HEADROOM = 65536


def _capacity_for(count: int) -> int:
    """Fixed render capacity for a measured intersection count (never below the count itself)."""
    return max(int(_CAPACITY_FACTOR * count) + _CAPACITY_HEADROOM, int(count), 1)


def pyramid_factors(width: int, levels: int, min_width: int) -> list:
    """Downscale factors, coarsest first: 2^(L−1), …, 2, 1, dropping those below min_width pixels."""
    out = [2 ** k for k in range(max(int(levels), 1)) if k == 0 or width // (2 ** k) >= min_width]
    return out[::-1]


class _View:
    """The state of one view: images per level, pose, exposure, LM state, device buffers, stream, graph.

    The render of an evaluation is at exp(δ)·T_level (T_level: the pose at the level's start, δ a device
    array), so the launches of one evaluation (upload δ and the exposure, render, reduce, copy the sums
    back) are the same every time and, on CUDA, are captured once per level as a CUDA graph."""

    def __init__(self, view, cfg, device, n_params):
        import warp as wp  # noqa: PLC0415

        from lsw.kernels import Renderer  # noqa: PLC0415
        from lsw.kernels.dense_align import N_OUT  # noqa: PLC0415
        from lsw.slam.loop.registration.adam_step import checked_view_images  # noqa: PLC0415
        self.view, self.cfg, self.device, self.n_params = view, cfg, device, n_params
        self.rgb, self.depth = checked_view_images(view)
        self.n_valid = int((self.depth > 0).sum())
        self.T_cw_init = invert_pose(np.asarray(view.c2w_init, dtype=np.float64))
        self.T_level = self.T_cw_init.copy()   # the pose is exp(delta)·T_level (see T_cw)
        self.delta = np.zeros(6)
        self.expo = np.zeros(6)
        self.evaluations = 0
        self.failed = self.n_valid == 0
        self.active = False
        cuda = device.is_cuda
        mode = cfg.mode if cfg.mode != "auto" else ("graph" if cuda else "eager")
        self.use_capacity = mode in ("capacity", "graph")
        self.capture = cuda and mode == "graph"
        self.stream = wp.Stream(device) if cuda and cfg.streams else None
        self.graph = None
        self.renderer = Renderer(device, check_inputs=True)
        self.sums = wp.zeros(N_OUT, dtype=wp.float64, device=device)
        self.sums_host = wp.zeros(N_OUT, dtype=wp.float64, device="cpu", pinned=cuda)
        self.status_host = wp.zeros(8, dtype=int, device="cpu", pinned=cuda)
        self.delta_dev = wp.zeros(6, dtype=float, device=device)
        self.expo_dev = wp.zeros(6, dtype=float, device=device)
        self.delta_host = wp.zeros(6, dtype=float, device="cpu", pinned=cuda)
        self.expo_host = wp.zeros(6, dtype=float, device="cpu", pinned=cuda)

    @property
    def T_cw(self) -> np.ndarray:
        """The current pose (4,4) world → camera: exp(delta)·T_level."""
        return se3_exp(self.delta) @ self.T_level

    def _scope(self):
        import warp as wp  # noqa: PLC0415
        return wp.ScopedStream(self.stream) if self.stream is not None else contextlib.nullcontext()

    # ------------------------------------------------------------------ one level
    def start_level(self, factor: int) -> None:
        """Upload this level's images and evaluate the current pose (synchronously: on CUDA its exact
        intersection count sets the fixed capacity of the level's later renders)."""
        import warp as wp  # noqa: PLC0415

        from lsw.kernels import Camera  # noqa: PLC0415
        from lsw.slam.submap import downscale_depth, downscale_rgb  # noqa: PLC0415
        levels = getattr(self.view, "levels", None) or {}
        if factor in levels:
            rgb, depth = levels[factor]
        elif factor > 1:
            rgb, depth = downscale_rgb(self.rgb, factor), downscale_depth(self.depth, factor)
        else:
            rgb, depth = self.rgb, self.depth
        fx, fy, cx, cy = self.view.pinhole
        self.factor = factor
        self.pinhole = (fx / factor, fy / factor, (cx + 0.5) / factor - 0.5, (cy + 0.5) / factor - 0.5)
        h, w = depth.shape
        self.level_valid = int((depth > 0).sum())
        self.T_level, self.delta = self.T_cw, np.zeros(6)
        self.camera = Camera(*self.pinhole, w, h, self.T_level)
        self.graph = None
        self.eager_capacity_evals = 0
        d = self.device
        with self._scope():
            self.obs_rgb = wp.array(np.ascontiguousarray(rgb, dtype=np.float32), dtype=wp.vec3, device=d)
            self.obs_depth = wp.array(np.ascontiguousarray(depth, dtype=np.float32), dtype=float, device=d)
        self.renderer.set_capacity(None)
        self.launch(self.delta, self.expo)
        wp.synchronize_device(d)
        cur = self.collect()
        self.active = cur is not None
        if cur is None:
            self.failed = True
            return
        self.cur, self.lam, self.left = cur, float(self.cfg.gn_damping), int(self.cfg.gn_iterations) - 1
        self.active = self.left > 0
        if self.use_capacity:
            self.renderer.set_capacity(_capacity_for(self._count))

    def _evaluation(self) -> None:
        """The launches of one evaluation (captured as a graph on CUDA)."""
        import warp as wp  # noqa: PLC0415

        from lsw.kernels.dense_align import launch_align  # noqa: PLC0415
        cfg, f = self.cfg, self.factor
        wp.copy(self.delta_dev, self.delta_host)
        wp.copy(self.expo_dev, self.expo_host)
        out = self.renderer(self.view.gaussians, self.camera, background=(0.0, 0.0, 0.0),
                            pose_delta=self.delta_dev)
        launch_align(out.color, out.depth, out.alpha, self.obs_rgb, self.obs_depth, self.expo_dev, self.pinhole,
                     self.sums, color_weight=cfg.color_weight, depth_weight=cfg.depth_weight,
                     alpha_power=cfg.alpha_power, min_alpha=cfg.min_alpha,
                     huber_color=cfg.gn_huber_color * f, huber_depth=cfg.gn_huber_depth * f,
                     max_depth_step=cfg.gn_max_depth_step)
        wp.copy(self.sums_host, self.sums)
        if self.renderer.capacity:
            wp.copy(self.status_host, self.renderer.status)
        self._count = out.n_intersections

    def launch(self, delta, expo) -> None:
        """Evaluate exp(delta)·T_level with exposure ``expo`` (host arrays); the sums (and the render
        status) reach the host asynchronously: read them with ``collect`` after a synchronisation."""
        import warp as wp  # noqa: PLC0415

        self.delta_host.numpy()[:] = np.asarray(delta, dtype=np.float32)
        self.expo_host.numpy()[:] = np.asarray(expo, dtype=np.float32)
        self.evaluations += 1
        if self.graph is not None:
            wp.capture_launch(self.graph, stream=self.stream)
            return
        if self.capture and self.renderer.capacity and self.eager_capacity_evals >= 1:
            try:   # one eager fixed-capacity evaluation has allocated every buffer: capture the next
                if self.stream is not None:
                    self.stream.wait_stream(wp.get_stream(self.device))
                with self._scope(), wp.ScopedCapture(device=self.device) as cap:
                    self._evaluation()
                self.graph = cap.graph
                wp.capture_launch(self.graph, stream=self.stream)
                return
            except Exception as exc:             # never fail a registration because of capture
                log.warning("registration: CUDA graph capture failed (%s: %s); running launches eagerly",
                            type(exc).__name__, exc)
                self.capture, self.graph = False, None
        with self._scope():
            self._evaluation()
        if self.renderer.capacity:
            self.eager_capacity_evals += 1

    def collect(self):
        """(H, g, normalised robust cost, ε) of the last launch, None if it covers too little or is not
        finite, "overflow" if its fixed capacity was too small (the capacity has been raised)."""
        from lsw.kernels.dense_align import unpack_normal_equations  # noqa: PLC0415
        if self.renderer.capacity:
            try:
                count = self.renderer.check_status(self.status_host.numpy())
            except ValueError as exc:
                log.warning("registration: view stopped: %s", exc)
                return None
            if count > self.renderer.capacity:
                self.renderer.set_capacity(_capacity_for(count))
                self.graph, self.eager_capacity_evals = None, 0     # buffers may have been reallocated
                return "overflow"
        H, g, cost, wsum, _, _, l1 = unpack_normal_equations(self.sums_host.numpy())
        if not (np.isfinite(cost) and np.isfinite(l1) and np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
            return None
        if wsum <= 0 or wsum < self.cfg.min_coverage * self.level_valid:
            return None
        n = self.n_params
        return H[:n, :n], g[:n], cost / wsum, l1 / wsum

    def propose(self) -> bool:
        """Solve the damped step from the current normal equations and launch its evaluation."""
        H, g, _, _ = self.cur
        while True:
            A = H + self.lam * np.diag(np.maximum(np.diag(H), 1e-12 * max(np.abs(np.diag(H)).max(), 1.0)))
            try:
                step = -np.linalg.solve(A, g)
                break
            except np.linalg.LinAlgError:
                self.lam *= 10.0
                if self.lam > 1e8:
                    self.active = False
                    return False
        self.step = step
        self.delta_new = se3_log(se3_exp(step[:6]) @ self.T_cw @ invert_pose(self.T_level))
        self.expo_new = self.expo.copy()
        self.expo_new[:self.n_params - 6] += step[6:]
        self.launch(self.delta_new, self.expo_new)
        self.left -= 1
        return True

    def accept_or_reject(self) -> bool:
        """Keep or reject the evaluated step; True when the render overflowed its fixed capacity and the
        same step was launched again (collect once more after a synchronisation)."""
        new = self.collect()
        if isinstance(new, str):               # overflow: the capacity was raised, evaluate the step again
            self.launch(self.delta_new, self.expo_new)
            return True
        c0 = self.cur[2]
        if log.isEnabledFor(logging.DEBUG):
            log.debug("gn level %d: cost %.6g -> %s, step %.2e m %.2e rad, lambda %.1e", self.factor, c0,
                      "none" if new is None else f"{new[2]:.6g}", np.linalg.norm(self.step[:3]),
                      np.linalg.norm(self.step[3:6]), self.lam)
        if new is not None and new[2] <= c0:
            self.delta, self.expo, self.cur = self.delta_new, self.expo_new, new
            self.lam = max(self.lam * 0.25, 1e-9)
            if np.linalg.norm(self.step[:3]) < self.cfg.gn_tol and np.linalg.norm(self.step[3:6]) < self.cfg.gn_tol:
                self.active = False
        else:
            self.lam *= 10.0
            if self.lam > 1e8:
                self.active = False
        if self.left <= 0:
            self.active = False
        return False


def localize_views_gn(views, cfg, device) -> list:
    """[(c2w (4,4) float64, ε, evaluations, exposure (6,))] per view: the contract of
    lsw.slam.loop.registration.register.localize_keyframes (ε = inf for a view that failed)."""
    import warp as wp  # noqa: PLC0415

    if cfg.gn_iterations < 1:
        raise ValueError(f"registration: gn_iterations must be >= 1, got {cfg.gn_iterations}")
    device = wp.get_device(device)
    n_params = 12 if cfg.optimize_exposure else 6
    states = [_View(v, cfg, device, n_params) for v in views]
    factors = [pyramid_factors(st.depth.shape[1], cfg.gn_levels, cfg.gn_min_width) for st in states]
    n_levels = max((len(f) for f in factors), default=0)
    for level in range(n_levels):          # aligned at the finest level (a narrower image has fewer)
        for st, fs in zip(states, factors):
            k = level - (n_levels - len(fs))
            if k >= 0 and not st.failed:
                st.start_level(fs[k])
        while True:
            launched = [st for st in states if st.active and not st.failed and st.propose()]
            if not launched:
                break
            while launched:        # one synchronisation per round (more only after an overflow)
                wp.synchronize_device(device)
                launched = [st for st in launched if st.accept_or_reject()]
    wp.synchronize_device(device)
    results = []
    for st in states:
        st.graph = None
        if st.failed:
            results.append((invert_pose(st.T_cw_init), float("inf"), st.evaluations, np.zeros(6)))
        else:   # the finest level is the view's own image: cur[3] is ε at the final pose
            results.append((invert_pose(st.T_cw), float(st.cur[3]), st.evaluations, st.expo))
    return results
