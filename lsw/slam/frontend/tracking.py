"""Frame-to-model tracking (LoopSplat §3.1 / Gaussian-SLAM): optimise the camera pose of a frame
against the rendered active submap.

Loss: Σ_px M_in · α³ · (λc |Î − I|₁ + (1 − λc) |D̂ − D|) over pixels with valid depth
(``lsw.kernels.tracking_loss``). The inlier mask M_in drops pixels whose depth error exceeds
``inlier_factor`` × the median depth error; it is computed on the host from the render at the
initial pose (and refreshed every ``inlier_refresh_every`` iterations if that is > 0).

The pose is optimised as a left se(3) delta on the world→camera transform (T_cw = exp(δ)·T_cw0,
translation first) with Adam and per-element learning rates [l_t]*3 + [l_r]*3 (optionally decayed
exponentially to ``lr_final_factor`` × their value over the iterations; 1 = constant, as in the paper).
The best finite (loss, δ) over the iterations is kept on the device and read once at the end.

Execution modes (``Tracker(mode=...)``; default "graph" on CUDA when ``tracking.cuda_graph`` is on, else
"eager"; "graph" on the CPU, only when asked for, uses Warp's APIC capture/replay — the tests do). All
three run the same iteration (``lsw.slam.frontend.tracking_step.TrackingStep.iteration``) on fixed device buffers
(camera-frame copies of the Gaussians, frame images copied in place; see that module):

* "eager": default-mode ``Renderer`` (one host read of the intersection count per render).
* "capacity": a fixed-capacity ``Renderer`` (capacity = 1.5 × the count of the frame's initial eager render,
  rounded up, kept while ≥ 1.2 × the count), no host read per iteration; the renderer's status is folded
  into a running maximum on the device and checked once per frame. Overflow (some iteration had more
  intersections than the capacity) → the frame is re-run eagerly and the capacity grows. Testable on CPU.
* "graph": "capacity" with the iteration captured once as a CUDA graph (``wp.ScopedCapture``) and replayed
  ``iterations`` times (``wp.capture_launch``). Re-captured when the Gaussian buffer length (n_cap, with
  25 % head-room), the capacity or the iteration count changes; a failed capture logs a warning and the
  tracker uses "eager" for the rest of the run.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, project_to_so3, se3_exp

log = logging.getLogger(__name__)


def constant_motion(c2w_prev: np.ndarray, c2w_prev2: np.ndarray | None) -> np.ndarray:
    """T_j = T_{j−1} · T_{j−2}⁻¹ · T_{j−1} (c2w, 4×4 float64); T_{j−1} when there is no T_{j−2}."""
    if c2w_prev2 is None:
        return np.array(c2w_prev, dtype=np.float64)
    T = c2w_prev @ invert_pose(c2w_prev2) @ c2w_prev
    T[:3, :3] = project_to_so3(T[:3, :3])
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def inlier_mask(rendered_depth: np.ndarray, depth: np.ndarray, factor: float) -> np.ndarray:
    """(H,W) float32 0/1: valid-depth pixels whose |D̂ − D| ≤ factor × median error over valid pixels."""
    valid = depth > 0
    mask = np.zeros(depth.shape, np.float32)
    if not valid.any():
        return mask
    err = np.abs(rendered_depth - depth)
    med = float(np.median(err[valid]))
    keep = valid & (err <= factor * max(med, 1e-6))
    mask[keep] = 1.0
    return mask


@dataclass
class TrackResult:
    c2w: np.ndarray            # (4,4) float64 estimated camera-to-world (submap-local frame)
    loss: float                # best tracking loss (sum over pixels)
    init_loss: float           # loss at the initial pose
    ok: bool                   # False: the optimisation failed, c2w is the initial pose
    reinitialised: bool        # the pose was re-initialised with RGB-D odometry
    iterations: int


def _camera(intr, T_cw):
    from lsw.kernels import Camera
    return Camera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, T_cw)


class Tracker:
    """Optimise frame poses against the active submap. ``cfg`` is a ``TrackingConfig``."""

    def __init__(self, cfg, intrinsics, device="cpu", mode: str | None = None):
        self.cfg = cfg
        self.intr = intrinsics
        self.device = wp.get_device(device)
        if mode is None:
            mode = "graph" if (self.device.is_cuda and getattr(cfg, "cuda_graph", False)) else "eager"
        if mode not in ("eager", "capacity", "graph"):   # "graph" on CPU: Warp's APIC capture (tests)
            raise ValueError(f"Tracker mode: expected 'eager', 'capacity' or 'graph', got {mode!r}")
        self.mode = mode              # "graph": captured iterations; "capacity": same, not captured
        self.running_loss = None      # running average of per-frame init losses (per valid pixel)
        self._n_losses = 0
        self._residuals: list[float] = []   # median depth residuals [m] of the last tracked frames (jump check)
        self._renderer = None         # default-mode lsw.kernels.Renderer (init render, eager iterations)
        self._fixed = None            # fixed-capacity Renderer of the "capacity"/"graph" modes
        self._step = None             # lsw.slam.frontend.tracking_step.TrackingStep (fixed device buffers)
        self._graph = None            # captured iteration and the key it is valid for
        self._graph_key = None
        self._last_count = 0          # intersection count of the last initial render
        self._overflow_count = 0      # max count of a frame that overflowed the capacity
        self.n_captures = 0
        self.n_overflows = 0

    def __getstate__(self):
        """Pickling (checkpoints): device caches (buffers, renderers, graphs) are dropped, rebuilt lazily."""
        state = dict(self.__dict__)
        state.update(_renderer=None, _fixed=None, _step=None, _graph=None, _graph_key=None)
        return state

    def _eager_renderer(self):
        if self._renderer is None:
            from lsw.kernels import Renderer
            self._renderer = Renderer(self.device)
        return self._renderer

    def _render(self, gaussians, camera, pose_delta=None):
        return self._eager_renderer()(gaussians, camera, pose_delta=pose_delta)

    # -------------------------------------------------------------------------------- helpers
    def _render_depth(self, gaussians, T_cw):
        return self._render(gaussians, _camera(self.intr, T_cw))

    def _depth_residual(self, gaussians, T_cw, depth: np.ndarray) -> float:
        """Median |D̂/α − D| [m] over pixels with valid depth and rendered α > 0.5 (NaN if < 10 such).

        Jump check (``tracking.jump_residual_ratio``, lsw option, 0 = off): the α³ weight hides the pixels
        a sudden camera jump uncovers, so the loss barely rises (1 m jump of the tiny synthetic scene:
        init loss 2.4× its running level, far below ``reinit_loss_ratio`` = 50, and RGB-D odometry finds
        0.07 m of the 1.01 m at 64×48). This residual at the tracked pose does rise (8.5 cm vs ~1 cm,
        7.7× the median of the last 10 frames; at most 1.7× on 7-Scenes redkitchen 150–199 at 160×120):
        above the ratio the frame is reported as a tracking failure (``ok`` False, the initial pose).
        Costs one forward render per frame; needs a converged map (with very few mapping iterations the
        running level is 4–7 cm and the same jump gives ~3×, not reported)."""
        out = self._render_depth(gaussians, T_cw)
        a, d = out.alpha.numpy(), out.depth.numpy()
        cov = (a > 0.5) & (depth > 0)
        if int(cov.sum()) < 10:
            return float("nan")
        return float(np.median(np.abs(d[cov] / a[cov] - depth[cov])))

    def _loss_of(self, out, rgb_wp, depth_wp, mask_wp) -> float:
        """Tracking loss (one host read) of a render output."""
        from lsw.kernels import tracking_loss
        loss = wp.zeros(1, dtype=float, device=self.device)
        tracking_loss(out, rgb_wp, depth_wp, mask_wp, self.cfg.lambda_color, loss)
        return float(loss.numpy()[0])

    # ---------------------------------------------------------------------------------- track
    def track(self, gaussians, rgb: np.ndarray, depth: np.ndarray, c2w_init: np.ndarray,
              prev_frame=None, c2w_prev: np.ndarray | None = None) -> TrackResult:
        """Track one frame. rgb (H,W,3) float32, depth (H,W) float32 m; ``c2w_init`` (4,4) from
        constant motion. ``prev_frame`` ((rgb, depth) of the previous frame) and ``c2w_prev`` enable
        the RGB-D odometry re-initialisation. Never returns a non-finite pose."""
        rgb_wp = wp.array(np.ascontiguousarray(rgb, np.float32), dtype=wp.vec3, device=self.device)
        depth_wp = wp.array(np.ascontiguousarray(depth, np.float32), dtype=float, device=self.device)
        n_valid = max(int((depth > 0).sum()), 1)
        T_cw0 = invert_pose(c2w_init)
        out0 = self._render_depth(gaussians, T_cw0)
        count0 = out0.n_intersections
        mask = inlier_mask(out0.depth.numpy(), depth, self.cfg.inlier_factor)
        mask_wp = wp.array(mask, dtype=float, device=self.device)
        init_loss = self._loss_of(out0, rgb_wp, depth_wp, mask_wp) / n_valid
        reinit = False
        if (self.cfg.reinit_with_odometry and self.running_loss is not None and prev_frame is not None
                and c2w_prev is not None and init_loss > self.cfg.reinit_loss_ratio * self.running_loss):
            rel = rgbd_odometry(prev_frame[0], prev_frame[1], rgb, depth, self.intr)
            if rel is not None:
                c2w_odo = c2w_prev @ rel
                T_cw_odo = invert_pose(c2w_odo)
                out0 = self._render_depth(gaussians, T_cw_odo)
                mask_o = inlier_mask(out0.depth.numpy(), depth, self.cfg.inlier_factor)
                mask_o_wp = wp.array(mask_o, dtype=float, device=self.device)
                loss_o = self._loss_of(out0, rgb_wp, depth_wp, mask_o_wp) / n_valid
                log.info("tracking: init loss %.4g > %.0f× running %.4g; odometry re-init gives %.4g",
                         init_loss, self.cfg.reinit_loss_ratio, self.running_loss, loss_o)
                if loss_o < init_loss:
                    c2w_init, T_cw0, mask, init_loss, reinit = c2w_odo, T_cw_odo, mask_o, loss_o, True
                    count0 = out0.n_intersections
        self._last_count = count0
        T_best, best_loss, ok = self._optimise(gaussians, T_cw0, rgb, depth, mask)
        best_loss /= n_valid
        c2w = invert_pose(T_best)
        if not (ok and np.all(np.isfinite(c2w))):
            log.warning("tracking failed (non-finite pose or loss); keeping the initial pose")
            c2w, ok = np.array(c2w_init, dtype=np.float64), False
            best_loss = init_loss
        elif self.cfg.jump_residual_ratio > 0:
            resid = self._depth_residual(gaussians, T_best, depth)
            level = float(np.median(self._residuals)) if self._residuals else None
            if level is not None and resid > self.cfg.jump_residual_ratio * max(level, 1e-4):
                log.warning("tracking: median depth residual %.3g m is %.1f× its running level %.3g m (sudden "
                            "jump?); reporting a tracking failure", resid, resid / max(level, 1e-4), level)
                c2w, ok, best_loss = np.array(c2w_init, dtype=np.float64), False, init_loss
            elif np.isfinite(resid):
                self._residuals = (self._residuals + [resid])[-10:]
        # running level of the initial loss (what the next frame's init loss is compared to)
        if np.isfinite(init_loss):
            self._n_losses += 1
            w = 1.0 / min(self._n_losses, 20)
            self.running_loss = init_loss if self.running_loss is None else (1 - w) * self.running_loss + w * init_loss
        return TrackResult(c2w=c2w, loss=float(best_loss), init_loss=float(init_loss), ok=ok,
                           reinitialised=reinit, iterations=self.cfg.iterations)

    def _optimise(self, gaussians, T_cw0, rgb_np, depth_np, mask_np):
        """Optimise δ (T_cw = exp(δ)·T_cw0) for ``iterations`` steps; (best T_cw, best loss, ok)."""
        n = int(self.cfg.iterations)
        if n == 0:
            return T_cw0, float("inf"), True
        if self._step is None:
            from lsw.slam.frontend.tracking_step import TrackingStep
            self._step = TrackingStep(self.cfg, self.intr, self.device, pad=self.mode != "eager")
        step = self._step
        grown = step.load_frame(gaussians, T_cw0, rgb_np, depth_np, mask_np)
        status = None
        fixed = self.mode != "eager"
        if fixed:
            status = self._run_fixed_capacity(step, grown, n, depth_np)
        if status is None:            # eager mode, or the fixed-capacity run overflowed / failed
            if fixed:
                step.reset()
                step.set_mask(mask_np)
            self._run_iterations(step, n, depth_np, lambda: step.iteration(self._eager_renderer()))
            step.iteration(self._eager_renderer(), backward=False)
            best_delta, best_loss, _ = step.result()
        else:
            best_delta, best_loss = status
        if not (np.isfinite(best_loss) and np.all(np.isfinite(best_delta))):
            return T_cw0, float("inf"), False
        return se3_exp(best_delta) @ T_cw0, float(best_loss), True

    def _run_iterations(self, step, n, depth_np, one_iteration):
        """n iterations of ``one_iteration``; the inlier mask is refreshed on the host every
        ``inlier_refresh_every`` iterations (0: never) from a render at the current δ."""
        every = int(self.cfg.inlier_refresh_every)
        for it in range(n):
            if every > 0 and 0 < it < n and it % every == 0:
                out = self._eager_renderer()(step.g, step.cam, pose_delta=step.delta)
                step.set_mask(inlier_mask(out.depth.numpy(), depth_np, self.cfg.inlier_factor))
            one_iteration()

    def _ensure_capacity(self, need: int):
        """Fixed-capacity renderer with room for 1.5 × ``need`` intersections (rounded up to 16384), kept
        while its capacity is in [1.2, 4] × need (+ 65536)."""
        from lsw.kernels import Renderer
        need = max(need, self._overflow_count)   # a count that overflowed an earlier frame
        self._overflow_count = 0
        if self._fixed is None or self._fixed.capacity < 1.2 * need or self._fixed.capacity > 4 * need + 65536:
            cap = int(math.ceil(1.5 * max(need, 1) / 16384.0)) * 16384
            self._fixed = Renderer(self.device, capacity=cap)
            self._graph = None

    def _run_fixed_capacity(self, step, grown, n, depth_np):
        """Iterations with the fixed-capacity renderer, captured as one CUDA graph in "graph" mode.
        Returns (best δ, best loss), or None when the capacity overflowed or capture failed (the caller
        then runs the frame eagerly)."""
        from lsw.kernels.project import STATUS_BAD, STATUS_COUNT
        self._ensure_capacity(self._last_count)
        key = (step.n_cap, self._fixed.capacity, step.hw, n)
        if grown or self._graph_key != key:
            self._graph = None
        r = self._fixed
        if self.mode == "graph" and self._graph is None:
            try:
                step.iteration(r)                    # warm-up: allocations, sort scratch, module loads
                wp.synchronize_device(self.device)
                with wp.ScopedCapture(self.device, force_module_load=False) as cap:
                    step.iteration(r)
                self._graph, self._graph_key = cap.graph, key
                self.n_captures += 1
            except Exception as exc:                 # never fail a run because of capture
                log.warning("tracking: CUDA graph capture failed (%s: %s); using eager iterations for this run",
                            type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
                self.mode = "eager"
                self._graph = None
                return None
            step.reset()                             # undo the warm-up iteration
        if self.mode == "graph":
            graph = self._graph
            self._run_iterations(step, n, depth_np, lambda: wp.capture_launch(graph))
        else:                                        # "capacity": same iteration, not captured (CPU tests)
            self._run_iterations(step, n, depth_np, lambda: step.iteration(r))
        step.iteration(r, backward=False)            # loss of the final δ
        best_delta, best_loss, status = step.result()
        count = int(status[STATUS_COUNT])
        bad_pose = bool(status[STATUS_BAD["pose_delta"]])
        status[STATUS_BAD["pose_delta"]] = 0
        r._check_status(status)                      # non-finite Gaussians: ValueError, as the eager path
        if count > r.capacity:
            log.info("tracking: %d intersections > capacity %d; re-running the frame eagerly", count, r.capacity)
            self.n_overflows += 1
            self._overflow_count = count             # next frame: capacity ≥ 1.5× this
            self._fixed, self._graph = None, None
            return None
        if bad_pose:
            log.warning("tracking: pose delta became non-finite; keeping the best finite iterate")
        return best_delta, best_loss


# ----------------------------------------------------------------------------- RGB-D odometry

def rgbd_odometry(rgb_src, depth_src, rgb_dst, depth_dst, intr) -> np.ndarray | None:
    """Relative camera motion T (4,4) with ``c2w_dst = c2w_src @ T``, from OpenCV 5 ``cv2.Odometry``
    (RGB + depth, OdometryType_RGB_DEPTH); None when it fails or is not finite. Images as in Frame."""
    try:
        import cv2
    except ImportError:  # pragma: no cover
        return None
    K = np.asarray(intr.K, dtype=np.float32)
    try:
        settings = cv2.OdometrySettings()
        settings.setCameraMatrix(K)
        odo = cv2.Odometry(cv2.OdometryType_RGB_DEPTH, settings, cv2.OdometryAlgoType_COMMON)
        g_src = (cv2.cvtColor((np.clip(rgb_src, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
        g_dst = (cv2.cvtColor((np.clip(rgb_dst, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY))
        ok, Rt = odo.compute(np.ascontiguousarray(depth_src, np.float32), g_src,
                             np.ascontiguousarray(depth_dst, np.float32), g_dst)
    except cv2.error as exc:
        log.warning("cv2.Odometry failed: %s", str(exc).splitlines()[0] if str(exc) else exc)
        return None
    if not ok or Rt is None or not np.all(np.isfinite(Rt)):
        return None
    # Rt maps points of src into dst: p_dst = Rt p_src  →  T_dst←src; c2w_dst = c2w_src @ inv(Rt)
    return invert_pose(np.asarray(Rt, dtype=np.float64))
