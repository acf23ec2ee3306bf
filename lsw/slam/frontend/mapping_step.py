"""The mapping iteration: one step of ``lsw.slam.harness.StepHarness`` (``Mapper`` runs it eagerly, with a
fixed render capacity or replayed from a CUDA graph — the same launches in every mode).

A mapping iteration renders the submap from one of its keyframes (which one changes per iteration) and
steps Adam over all Gaussian parameters. To make it one fixed launch sequence (capturable with
``wp.ScopedCapture``, replayed with ``wp.capture_launch``):

* The keyframes of the active submap live in device stacks (rgb (K,H,W) vec3, depth (K,H,W), 1/valid-pixel
  count (K,), and the pose as the se(3) tangent δ_k = log(T_cw,k) (K,6)); the keyframe of each iteration
  comes from a schedule (int array, drawn on the host with the mapper's RNG, as the eager loop did) indexed
  by an on-device counter. ``_select_keyframe`` copies the scheduled keyframe into fixed (H,W) buffers and
  its δ into ``pose_delta``; the render uses the identity camera with that pose_delta (no pose gradient),
  i.e. T_cw = exp(δ_k). The per-keyframe depth normalisation 1/n_valid is a per-pixel weight image.
* ``_advance`` (after the loss) stores this iteration's loss in ``losses`` (the history the early stop
  reads) and advances the counter. The render status is folded by the harness.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, se3_log

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _select_keyframe(rgb_stack: wp.array3d(dtype=wp.vec3), depth_stack: wp.array3d(dtype=float),
                     inv_valid: wp.array(dtype=float), deltas: wp.array2d(dtype=float),
                     schedule: wp.array(dtype=int), counter: wp.array(dtype=int),
                     rgb: wp.array2d(dtype=wp.vec3), depth: wp.array2d(dtype=float),
                     weight: wp.array2d(dtype=float), pose_delta: wp.array(dtype=float)):
    i, j = wp.tid()
    k = schedule[wp.min(counter[0], schedule.shape[0] - 1)]
    rgb[i, j] = rgb_stack[k, i, j]
    depth[i, j] = depth_stack[k, i, j]
    weight[i, j] = inv_valid[k]
    if i == 0 and j == 0:
        for c in range(6):
            pose_delta[c] = deltas[k, c]


@wp.kernel
def _advance(counter: wp.array(dtype=int), loss: wp.array(dtype=float), losses: wp.array(dtype=float)):
    it = counter[0]
    if it < losses.shape[0]:
        losses[it] = loss[0]
    counter[0] = it + 1


class MappingStep:
    """Keyframe stacks of the active submap, the fixed per-iteration buffers and the one mapping iteration."""

    def __init__(self, cfg, intr, device):
        from lsw.kernels import Camera
        self.cfg = cfg
        self.device = wp.get_device(device)
        h, w = intr.height, intr.width
        d = self.device
        self.hw = (h, w)
        self.cam = Camera.from_intrinsics(intr, np.eye(4))
        self.rgb = wp.zeros((h, w), dtype=wp.vec3, device=d)
        self.depth = wp.zeros((h, w), dtype=float, device=d)
        self.weight = wp.zeros((h, w), dtype=float, device=d)
        self.delta = wp.zeros(6, dtype=float, device=d)
        self.loss = wp.zeros(1, dtype=float, device=d, requires_grad=True)
        self.counter = wp.zeros(1, dtype=int, device=d)
        self.losses = wp.zeros(1, dtype=float, device=d)
        self.schedule = wp.zeros(1, dtype=int, device=d)
        self.schedule_host = np.zeros(1, np.int32)
        self.g = None            # the Gaussians and the Adam of the current update (``bind``)
        self.opt = None
        self.k_cap = 0
        self.slots = {}          # keyframe id -> stack slot
        self.submap_id = None
        self._alloc(4)

    def _alloc(self, k_cap: int):
        h, w = self.hw
        d = self.device
        rgb = wp.zeros((k_cap, h, w), dtype=wp.vec3, device=d)
        depth = wp.zeros((k_cap, h, w), dtype=float, device=d)
        if self.k_cap:
            wp.copy(rgb, self.rgb_stack)
            wp.copy(depth, self.depth_stack)
        self.rgb_stack, self.depth_stack = rgb, depth
        self.inv_valid_host = np.zeros(k_cap, np.float32) if not self.k_cap else \
            np.concatenate([self.inv_valid_host, np.zeros(k_cap - self.k_cap, np.float32)])
        self.inv_valid = wp.zeros(k_cap, dtype=float, device=d)
        self.deltas = wp.zeros((k_cap, 6), dtype=float, device=d)
        self.k_cap = k_cap

    def reset(self):
        """Forget the keyframes (a new submap starts)."""
        self.slots = {}

    def load(self, submap, schedule: list[int], iterations: int):
        """Upload the submap's keyframes not yet on the device, all keyframe poses (they may have been
        corrected), the keyframe schedule (stack slots, one per iteration); zero the counter."""
        ids = list(submap.keyframe_ids)
        if getattr(submap, "id", None) != self.submap_id:
            self.slots, self.submap_id = {}, getattr(submap, "id", None)
        n_new = sum(i not in self.slots for i in ids)
        if len(self.slots) + n_new > self.k_cap:
            self._alloc(max(2 * self.k_cap, len(self.slots) + n_new))
        for k, kf in enumerate(ids):
            if kf not in self.slots:
                s = len(self.slots)
                self.slots[kf] = s
                self.rgb_stack[s].assign(np.ascontiguousarray(submap.keyframe_color(k), np.float32))
                dep = np.ascontiguousarray(submap.keyframe_depth[k], np.float32)
                self.depth_stack[s].assign(dep)
                self.inv_valid_host[s] = 1.0 / max(int((dep > 0).sum()), 1)
        self.inv_valid.assign(self.inv_valid_host)
        deltas = np.zeros((self.k_cap, 6), np.float32)
        for k, kf in enumerate(ids):
            deltas[self.slots[kf]] = se3_log(invert_pose(np.asarray(submap.keyframe_c2w[k], np.float64)))
        self.deltas.assign(deltas)
        slots = np.array([self.slots[ids[k]] for k in schedule], np.int32)
        if self.schedule.shape[0] != iterations:
            self.schedule = wp.zeros(iterations, dtype=int, device=self.device)
            self.losses = wp.zeros(iterations, dtype=float, device=self.device)
        self.schedule_host = slots
        self.schedule.assign(slots)
        self.counter.zero_()

    def skip(self, at: int, to: int, end: int) -> None:
        """Iteration ``at`` and the following ones run what the schedule had from ``to`` to ``end``
        (written in place: a captured graph stays valid). Call when no launch is in flight."""
        s = self.schedule_host.copy()
        s[at:at + (end - to)] = self.schedule_host[to:end]
        self.schedule_host = s
        self.schedule.assign(s)

    def bind(self, g, opt) -> None:
        """The Gaussians and their Adam that ``iteration`` optimises (a captured graph depends on them)."""
        self.g, self.opt = g, opt

    def iteration(self, renderer):
        """select keyframe → zero grads → render → L_render → backward → loss history → Adam step.
        Launches only (no host read with a fixed-capacity renderer), on fixed buffers: capturable."""
        from lsw.kernels import isotropic_reg, l1_depth, l1_rgb, ssim_loss
        cfg, g, opt = self.cfg, self.g, self.opt
        h, w = self.hw
        wp.launch(_select_keyframe, dim=(h, w),
                  inputs=[self.rgb_stack, self.depth_stack, self.inv_valid, self.deltas, self.schedule,
                          self.counter, self.rgb, self.depth, self.weight, self.delta],
                  device=self.device, record_tape=False)
        self.loss.zero_()
        g.zero_grad()
        tape = wp.Tape()
        with tape:
            out = renderer(g, self.cam, pose_delta=self.delta)
            c = cfg.lambda_color
            l1_rgb(out.color, self.rgb, self.loss, scale=c * (1.0 - cfg.lambda_ssim) / (3.0 * h * w))
            if cfg.lambda_ssim > 0:
                ssim_loss(out.color, self.rgb, self.loss, scale=c * cfg.lambda_ssim)
            l1_depth(out.depth, self.depth, self.loss, weight=self.weight, scale=cfg.lambda_depth)
            if cfg.lambda_reg > 0:
                isotropic_reg(g.log_scales, self.loss, scale=cfg.lambda_reg)
        tape.backward(self.loss)
        wp.launch(_advance, dim=1, inputs=[self.counter, self.loss, self.losses], device=self.device,
                  record_tape=False)
        opt.step()
