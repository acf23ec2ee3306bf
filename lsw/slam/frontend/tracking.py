"""Frame-to-model tracking (LoopSplat §3.1 / Gaussian-SLAM): the camera pose of a frame against the
rendered active submap, from the constant-motion pose. Two methods (``tracking.method``):

* ``"gn"`` (the fast path; lsw.slam.frontend.tracking_gn): Gauss–Newton / Levenberg–Marquardt on dense
  RGB-D alignment, coarse to fine, against the frustum-culled submap — the normal equations registration
  uses (lsw.kernels.dense_align).
* ``"adam"`` (the paper's path): loss Σ_px M_in · α³ · (λc |Î − I|₁ + (1 − λc) |D̂ − D|) over pixels with
  valid depth (``lsw.kernels.tracking_loss``). The inlier mask M_in drops pixels whose depth error exceeds
  ``inlier_factor`` × the median depth error; it is computed on the host from the render at the initial
  pose (and refreshed every ``inlier_refresh_every`` iterations if that is > 0). The pose is a left se(3)
  delta on the world→camera transform (T_cw = exp(δ)·T_cw0, translation first), optimised with Adam and
  per-element learning rates [l_t]*3 + [l_r]*3 (optionally decayed exponentially to ``lr_final_factor`` ×
  their value over the iterations; 1 = constant, as in the paper). The best finite (loss, δ) over the
  iterations is kept on the device and read once at the end.

Both run their iterations through ``lsw.slam.harness`` (``Tracker(mode=...)``; default "graph" on CUDA
when ``tracking.cuda_graph`` is on, else "eager"; "capacity" = fixed capacity, not captured; "graph" on the
CPU, only when asked for, uses Warp's APIC capture/replay — the tests do). The Adam iteration
(``lsw.slam.frontend.tracking_step``) is captured once and replayed ``iterations`` times; a frame whose
renders overflowed the capacity is re-run eagerly and the capacity grows for the next frame.

Failures: RGB-D odometry re-initialisation when the initial loss jumps (``reinit_loss_ratio``), the
depth-residual jump check (``jump_residual_ratio``), and with ``recovery`` (Gauss–Newton) a failed frame
is retried from the odometry pose and, with ``depth_only_retry``, once more on depth alone (an
exposure step or glare can break the colour term while the geometry still aligns); a frame still
failed is reported (``ok`` False) and, with ``recovery``, lsw.slam.system starts a new submap from it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, project_to_so3, se3_exp
from lsw.slam.frontend.odometry import rgbd_odometry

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
    return Camera.from_intrinsics(intr, T_cw)


class Tracker:
    """Optimise frame poses against the active submap. ``cfg`` is a ``TrackingConfig``."""

    def __init__(self, cfg, intrinsics, device="cpu", mode: str | None = None):
        self.cfg = cfg
        self.intr = intrinsics
        self.device = wp.get_device(device)
        if mode is None:
            mode = "graph" if (self.device.is_cuda and cfg.cuda_graph) else "eager"
        if mode not in ("eager", "capacity", "graph"):   # "graph" on CPU: Warp's APIC capture (tests)
            raise ValueError(f"Tracker mode: expected 'eager', 'capacity' or 'graph', got {mode!r}")
        self.mode = mode              # "graph": captured iterations; "capacity": same, not captured
        self.running_loss = None      # running average of per-frame init losses (per valid pixel)
        self._n_losses = 0
        self._residuals: list[float] = []   # median depth residuals [m] of the last tracked frames (jump check)
        self._final_losses: list[float] = []   # final losses of the last tracked frames (gn: fail_loss_ratio)
        self._harness = None          # lsw.slam.harness.StepHarness of the Adam step (its eager renderer: init
                                      # render, jump check, eager iterations)
        self._step = None             # lsw.slam.frontend.tracking_step.TrackingStep (fixed device buffers)
        self._last_count = 0          # intersection count of the last initial render
        self._gn = None               # lsw.slam.frontend.tracking_gn.GaussNewtonTracker (method "gn")
        self._gn_depth = None         # ... its depth-only twin (``depth_only_retry``), made on first use
        self.depth_only_frames = 0    # frames kept by the depth-only retry

    def __getstate__(self):
        """Pickling (checkpoints): device caches (buffers, renderers, graphs) are dropped, rebuilt lazily."""
        state = dict(self.__dict__)
        state.update(_harness=None, _step=None, _gn=None, _gn_depth=None)
        return state

    def __setstate__(self, state):
        """Checkpoints of older versions lack the depth-only retry's fields."""
        state.setdefault("_gn_depth", None)
        state.setdefault("depth_only_frames", 0)
        self.__dict__.update(state)

    def _get_harness(self):
        if self._harness is None:
            from lsw.slam.harness import StepHarness
            self._harness = StepHarness(self.device, self.mode, name="tracking")
        return self._harness

    def _eager_renderer(self):
        return self._get_harness().eager

    @property
    def n_captures(self) -> int:
        """CUDA-graph captures so far (both methods)."""
        gn = sum(h.n_captures for h in self._gn.harnesses.values()) if self._gn is not None else 0
        return gn + (self._harness.n_captures if self._harness is not None else 0)

    @property
    def n_overflows(self) -> int:
        """Renders that overflowed their fixed capacity and were redone (both methods)."""
        gn = sum(h.n_overflows for h in self._gn.harnesses.values()) if self._gn is not None else 0
        return gn + (self._harness.n_overflows if self._harness is not None else 0)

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
        from lsw.slam.frontend.tracking_gn import median_depth_residual
        return median_depth_residual(self._render_depth(gaussians, T_cw), depth)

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
        if self.cfg.method == "gn":
            return self._track_gn(gaussians, rgb, depth, c2w_init, prev_frame, c2w_prev)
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
            if self._jumped(resid):
                c2w, ok, best_loss = np.array(c2w_init, dtype=np.float64), False, init_loss
            elif np.isfinite(resid):
                self._residuals = (self._residuals + [resid])[-10:]
        self._update_running_loss(init_loss)
        return TrackResult(c2w=c2w, loss=float(best_loss), init_loss=float(init_loss), ok=ok,
                           reinitialised=reinit, iterations=self.cfg.iterations)

    # ------------------------------------------------------------------------------ Gauss–Newton
    def _track_gn(self, gaussians, rgb, depth, c2w_init, prev_frame, c2w_prev) -> TrackResult:
        """``tracking.method: gn`` (lsw.slam.frontend.tracking_gn). Failure handling as the Adam path, plus
        recovery (``tracking.recovery``): a failed alignment or a failed jump check is retried once from
        the RGB-D odometry pose; if that fails too the frame is reported as failed (``ok`` False) and the
        caller starts a new submap from it."""
        if self._gn is None:
            from lsw.slam.frontend.tracking_gn import GaussNewtonTracker
            self._gn = GaussNewtonTracker(self.cfg, self.intr, self.device,
                                          mode=self.mode)
        gn, cfg = self._gn, self.cfg
        res = gn.track(gaussians, rgb, depth, invert_pose(c2w_init))
        init_loss = res.init_loss
        resid, failed = self._gn_check(res)
        high = (self.running_loss is not None and np.isfinite(init_loss)
                and init_loss > cfg.reinit_loss_ratio * self.running_loss)
        reinit = False
        if ((failed and cfg.recovery) or high) and cfg.reinit_with_odometry and prev_frame is not None \
                and c2w_prev is not None:
            rel = rgbd_odometry(prev_frame[0], prev_frame[1], rgb, depth, self.intr)
            if rel is not None:
                res_o = gn.track(gaussians, rgb, depth, invert_pose(c2w_prev @ rel))
                resid_o, failed_o = self._gn_check(res_o)
                log.info("tracking: %s; odometry re-init gives loss %.4g (was %.4g)",
                         "alignment failed" if failed else f"init loss {init_loss:.4g} > "
                         f"{cfg.reinit_loss_ratio:.0f}x running {self.running_loss:.4g}", res_o.loss, res.loss)
                if not failed_o and (failed or res_o.loss < res.loss):
                    res, resid, failed, reinit = res_o, resid_o, False, True
        if failed and cfg.recovery and cfg.depth_only_retry:
            res, resid, failed = self._retry_depth_only(gaussians, rgb, depth, c2w_init, res, resid)
        if failed:
            c2w, ok, loss = np.array(c2w_init, dtype=np.float64), False, init_loss
        else:
            c2w, ok, loss = invert_pose(res.T_cw), True, res.loss
            if np.isfinite(resid):
                self._residuals = (self._residuals + [resid])[-10:]
            if np.isfinite(res.loss):
                self._final_losses = (self._final_losses + [res.loss])[-10:]
        self._update_running_loss(init_loss)
        return TrackResult(c2w=c2w, loss=float(loss), init_loss=float(init_loss), ok=ok, reinitialised=reinit,
                           iterations=res.evaluations)

    def _retry_depth_only(self, gaussians, rgb, depth, c2w_init, res, resid):
        """``depth_only_retry``: align the failed frame again from ``c2w_init`` with the colour term off (its
        own GaussNewtonTracker, λ_c = 0, no exposure); kept when it passes the alignment and jump checks
        and its median depth residual is within ``depth_only_residual_ratio`` × the running level (depth alone
        can fit a wrong pose: a 1 m jump fitted at 3.9x the level in tests/test_faults.py), and then the running level of the final loss (``fail_loss_ratio``) starts again: the colour loss of
        the next frames is the new normal, not a failure. Returns (result, depth residual, failed)."""
        if self._gn_depth is None:
            from lsw.slam.frontend.tracking_gn import GaussNewtonTracker
            depth_cfg = replace(self.cfg, lambda_color=0.0, gn_exposure=False)
            self._gn_depth = GaussNewtonTracker(depth_cfg, self.intr, self.device, mode=self.mode)
        res_d = self._gn_depth.track(gaussians, rgb, depth, invert_pose(c2w_init))
        resid_d, failed_d = self._gn_check(res_d, self._gn_depth, check_loss=False)
        level = float(np.median(self._residuals)) if self._residuals else float("nan")
        ratio = self.cfg.depth_only_residual_ratio
        if not failed_d and np.isfinite(level) and not resid_d <= ratio * max(level, 1e-4):
            failed_d = True      # depth alone fits, but worse than the recent frames: not the frame's own pose
        log.info("tracking: depth-only retry %s (median depth residual %.3g m, running level %.3g m)",
                 "failed" if failed_d else "kept", resid_d, level)
        if failed_d:
            return res, resid, True
        self.depth_only_frames += 1
        self._final_losses = []   # the colour loss level changed (an exposure step stays): measure it anew
        return res_d, resid_d, False

    def _gn_check(self, res, gn=None, check_loss: bool = True):
        """(depth residual, failed) of a Gauss–Newton result of ``gn`` (default the tracker's): failed when
        the alignment failed, the final loss jumped (``fail_loss_ratio``, with ``check_loss``) or the jump
        check (``jump_residual_ratio``) fires."""
        gn = self._gn if gn is None else gn
        if not res.ok:
            log.warning("tracking: Gauss-Newton alignment failed (too little overlap or non-finite sums)")
            return float("nan"), True
        ratio = self.cfg.fail_loss_ratio
        if check_loss and ratio > 0 and len(self._final_losses) >= 3 and np.isfinite(res.loss):
            level = float(np.median(self._final_losses))
            if res.loss > ratio * max(level, 1e-9):
                log.warning("tracking: final loss %.3g is %.1fx its running level %.3g (sudden jump?)", res.loss,
                            res.loss / max(level, 1e-9), level)
                return float("nan"), True
        if self.cfg.jump_residual_ratio <= 0:
            return float("nan"), False
        resid = gn.depth_residual()
        return resid, self._jumped(resid)

    def _jumped(self, resid: float) -> bool:
        """The jump check: ``resid`` above ``jump_residual_ratio`` × the median of the last frames' (logged)."""
        level = float(np.median(self._residuals)) if self._residuals else None
        if level is not None and resid > self.cfg.jump_residual_ratio * max(level, 1e-4):
            log.warning("tracking: median depth residual %.3g m is %.1fx its running level %.3g m (sudden jump?); "
                        "a tracking failure", resid, resid / max(level, 1e-4), level)
            return True
        return False

    def _update_running_loss(self, init_loss: float) -> None:
        """Running level of the initial loss (what the next frame's init loss is compared to)."""
        if np.isfinite(init_loss):
            self._n_losses += 1
            w = 1.0 / min(self._n_losses, 20)
            self.running_loss = init_loss if self.running_loss is None else (1 - w) * self.running_loss + w * init_loss

    def _optimise(self, gaussians, T_cw0, rgb_np, depth_np, mask_np):
        """Optimise δ (T_cw = exp(δ)·T_cw0) for ``iterations`` steps; (best T_cw, best loss, ok)."""
        n = int(self.cfg.iterations)
        if n == 0:
            return T_cw0, float("inf"), True
        if self._step is None:
            from lsw.slam.frontend.tracking_step import TrackingStep
            self._step = TrackingStep(self.cfg, self.intr, self.device, pad=self.mode != "eager")
        step = self._step
        step.load_frame(gaussians, T_cw0, rgb_np, depth_np, mask_np)
        status = None
        fixed = self.mode != "eager"
        if fixed:
            status = self._run_fixed_capacity(step, n, depth_np)
        if status is None:            # eager mode, or the fixed-capacity run overflowed
            if fixed:
                step.reset()
                step.set_mask(mask_np)
            self._run_iterations(step, n, depth_np, lambda: step.iteration(self._eager_renderer()))
            step.iteration(self._eager_renderer(), backward=False)
            best_delta, best_loss = step.result()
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

    def _run_fixed_capacity(self, step, n, depth_np):
        """The n iterations through the harness (fixed capacity; captured once and replayed in "graph"
        mode), then the forward-only evaluation of the final δ. Returns (best δ, best loss), or None when
        some render overflowed the capacity (the caller re-runs the frame eagerly; the capacity has been
        raised for the next frame)."""
        h = self._get_harness()
        h.begin(self._last_count, key=(step.generation, step.n_cap, step.hw, n))
        self._run_iterations(step, n, depth_np, lambda: h.launch(step))
        from lsw.slam.frontend.tracking_step import FinalEvaluation
        h.launch_plain(FinalEvaluation(step))        # loss of the final δ
        best_delta, best_loss = step.result()
        st = h.status()                              # non-finite Gaussians: ValueError, as the eager path
        if not st.fits:
            return None
        if st.bad_pose:
            log.warning("tracking: pose delta became non-finite; keeping the best finite iterate")
        return best_delta, best_loss
