"""Frame-to-model tracking (LoopSplat §3.1 / Gaussian-SLAM): optimise the camera pose of a frame
against the rendered active submap.

Loss: Σ_px M_in · α³ · (λc |Î − I|₁ + (1 − λc) |D̂ − D|) over pixels with valid depth
(``lsw.kernels.tracking_loss``). The inlier mask M_in drops pixels whose depth error exceeds
``inlier_factor`` × the median depth error; it is computed on the host from the render at the
initial pose (and refreshed every ``inlier_refresh_every`` iterations if that is > 0).

The pose is optimised as a left se(3) delta on the world→camera transform (``render(pose_delta=δ)``,
translation first) with Adam and per-element learning rates [l_t]*3 + [l_r]*3 (optionally decayed exponentially to
``lr_final_factor`` × their value over the iterations; 1 = constant, as in the paper). Each iteration's loss
and δ are copied into device buffers; the best one is read once at the end (no per-iteration sync).
"""
from __future__ import annotations

import logging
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

    def __init__(self, cfg, intrinsics, device="cpu"):
        self.cfg = cfg
        self.intr = intrinsics
        self.device = device
        self.running_loss = None      # running average of per-frame init losses (per valid pixel)
        self._n_losses = 0
        self._renderer = None         # lsw.kernels.Renderer: buffers reused across iterations and frames

    def _render(self, gaussians, camera, pose_delta=None):
        if self._renderer is None:
            from lsw.kernels import Renderer
            self._renderer = Renderer(self.device)
        return self._renderer(gaussians, camera, pose_delta=pose_delta)

    # -------------------------------------------------------------------------------- helpers
    def _render_depth(self, gaussians, T_cw):
        return self._render(gaussians, _camera(self.intr, T_cw))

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
                    c2w_init, T_cw0, mask_wp, init_loss, reinit = c2w_odo, T_cw_odo, mask_o_wp, loss_o, True
        T_best, best_loss, ok = self._optimise(gaussians, T_cw0, rgb_wp, depth_wp, mask_wp, depth)
        best_loss /= n_valid
        c2w = invert_pose(T_best)
        if not (ok and np.all(np.isfinite(c2w))):
            log.warning("tracking failed (non-finite pose or loss); keeping the initial pose")
            c2w, ok = np.array(c2w_init, dtype=np.float64), False
            best_loss = init_loss
        # running level of the initial loss (what the next frame's init loss is compared to)
        if np.isfinite(init_loss):
            self._n_losses += 1
            w = 1.0 / min(self._n_losses, 20)
            self.running_loss = init_loss if self.running_loss is None else (1 - w) * self.running_loss + w * init_loss
        return TrackResult(c2w=c2w, loss=float(best_loss), init_loss=float(init_loss), ok=ok,
                           reinitialised=reinit, iterations=self.cfg.iterations)

    def _optimise(self, gaussians, T_cw0, rgb_wp, depth_wp, mask_wp, depth_np):
        from lsw.kernels import Adam, tracking_loss
        render = self._render
        cfg = self.cfg
        n = int(cfg.iterations)
        if n == 0:
            return T_cw0, float("inf"), True
        lt, lr = cfg.lr_translation, cfg.lr_rotation
        delta = wp.zeros(6, dtype=float, device=self.device, requires_grad=True)
        opt = Adam([(delta, [lt, lt, lt, lr, lr, lr])])
        losses = wp.zeros(n + 1, dtype=float, device=self.device)
        deltas = wp.zeros(6 * (n + 1), dtype=float, device=self.device)
        cam = _camera(self.intr, T_cw0)
        loss = wp.zeros(1, dtype=float, device=self.device, requires_grad=True)
        for it in range(n + 1):
            if cfg.inlier_refresh_every > 0 and 0 < it < n and it % cfg.inlier_refresh_every == 0:
                T_now = se3_exp(delta.numpy().astype(np.float64)) @ T_cw0
                mask = inlier_mask(render(gaussians, _camera(self.intr, T_now)).depth.numpy(), depth_np,
                                   cfg.inlier_factor)
                mask_wp = wp.array(mask, dtype=float, device=self.device)
            loss.zero_()
            wp.copy(deltas, delta, dest_offset=6 * it, src_offset=0, count=6)
            if it == n:  # evaluate the final pose, no step
                out = render(gaussians, cam, pose_delta=delta)
                tracking_loss(out, rgb_wp, depth_wp, mask_wp, cfg.lambda_color, loss)
                wp.copy(losses, loss, dest_offset=it, src_offset=0, count=1)
                break
            tape = wp.Tape()
            with tape:
                out = render(gaussians, cam, pose_delta=delta)
                tracking_loss(out, rgb_wp, depth_wp, mask_wp, cfg.lambda_color, loss)
            wp.copy(losses, loss, dest_offset=it, src_offset=0, count=1)
            tape.backward(loss)
            if cfg.lr_final_factor != 1.0 and it > 0:
                f = cfg.lr_final_factor ** (it / max(n - 1, 1))
                opt.set_lr(0, [lt * f] * 3 + [lr * f] * 3)
            opt.step()
            tape.zero()
        losses_np = losses.numpy()
        deltas_np = deltas.numpy().reshape(n + 1, 6).astype(np.float64)
        finite = np.isfinite(losses_np) & np.all(np.isfinite(deltas_np), axis=1)
        if not finite.any():
            return T_cw0, float("inf"), False
        best = int(np.argmin(np.where(finite, losses_np, np.inf)))
        return se3_exp(deltas_np[best]) @ T_cw0, float(losses_np[best]), True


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
