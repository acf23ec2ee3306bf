"""Differentiable Gaussian rendering: project → bin (tile keys, radix sort, ranges) → composite, with the
hand-written adjoint recorded on the active ``wp.Tape``.

    out = render(gaussians, camera, background=(0, 0, 0), pose_delta=None)
    out.color (H,W) vec3, out.depth (H,W) float = Σ T_i α_i z_i (not normalised), out.alpha (H,W) = Σ T_i α_i

``Renderer`` keeps its buffers between calls (they grow to the largest N / intersection count seen, never
shrink) and overwrites its outputs (and zeroes their .grad) on every call: record at most one render per
Renderer on a tape before ``tape.backward()``. ``render()`` builds a fresh Renderer per call, so several
renders can share one tape.
Host synchronisation: one small copy per call (intersection count + non-finite flags).
"""
from __future__ import annotations

import sys as _sys
import types as _types
from dataclasses import dataclass

import numpy as np
import warp as wp
import warp._src.context as _wp_context

from lsw.kernels import binning, composite, project
from lsw.kernels.types import Camera, Gaussians

_TILE = project.TILE


@dataclass
class RenderOutput:
    """color (H,W) vec3; depth (H,W) float metres, accumulated Σ T_i α_i z_i; alpha (H,W) float = Σ T_i α_i;
    n_intersections: number of (tile, Gaussian) pairs of this render."""

    color: wp.array
    depth: wp.array
    alpha: wp.array
    n_intersections: int = 0


def _active_tape():
    rt = _wp_context.runtime
    return getattr(rt, "tape", None) if rt is not None else None


def _check_pose_delta(pose_delta, device):
    if pose_delta is None:
        return
    if not isinstance(pose_delta, wp.array):
        raise ValueError(f"pose_delta: expected a wp.array of 6 float32, got {type(pose_delta).__name__}")
    if pose_delta.dtype != wp.float32 or pose_delta.shape != (6,):
        raise ValueError(f"pose_delta: expected shape (6,) float32, got shape {pose_delta.shape} "
                         f"dtype {getattr(pose_delta.dtype, '__name__', pose_delta.dtype)}")
    if pose_delta.device != device:
        raise ValueError(f"pose_delta: on device {pose_delta.device}, Gaussians are on {device}")


class Renderer:
    """Reusable renderer for one device. ``check_inputs``: raise ValueError if a parameter (or pose_delta) is
    non-finite; the check is fused into the projection kernel and read back with the intersection count, so
    it costs one extra int per Gaussian-parameter read and nothing measurable on CUDA.

    ``tile_major``: composite with one thread per tile walking its list once and touching only the pixels in
    each Gaussian's box (default on CPU, where Warp runs a kernel on one thread) instead of one thread per
    pixel scanning its tile's list (default on CUDA). Both give the same per-pixel results."""

    def __init__(self, device=None, check_inputs: bool = True, tile_major: bool | None = None):
        self.device = wp.get_device(device)
        self.check_inputs = check_inputs
        self.tile_major = self.device.is_cpu if tile_major is None else bool(tile_major)
        self._cap_n = 0
        self._cap_m = 0
        self._hw = None
        d = self.device
        self._status = wp.zeros(8, dtype=int, device=d)
        self._status_host = wp.zeros(8, dtype=int, device="cpu", pinned=d.is_cuda)
        self._cam = wp.zeros(12, dtype=float, device=d, requires_grad=True)
        self._zero_delta = wp.zeros(6, dtype=float, device=d)
        self._pose_partial = None   # (12·N,) per-Gaussian dL/dcam, allocated when pose gradients are asked for
        self._grow_n(1)
        self._grow_m(1)

    # ------------------------------------------------------------------------------------ buffers
    def _grow_n(self, n: int):
        if n <= self._cap_n:
            return
        cap = max(n, int(self._cap_n * 1.5))
        d = self.device
        self._pix = wp.zeros(cap, dtype=wp.vec4, device=d)
        self._conic_o = wp.zeros(cap, dtype=wp.vec4, device=d)
        self._rect = wp.zeros(cap, dtype=wp.vec4i, device=d)
        self._touched = wp.zeros(cap, dtype=int, device=d)
        self._ends = wp.zeros(cap, dtype=int, device=d)
        self._g_pix = wp.zeros(cap, dtype=wp.vec4, device=d)
        self._g_conic_o = wp.zeros(cap, dtype=wp.vec4, device=d)
        self._g_color = wp.zeros(cap, dtype=wp.vec3, device=d)
        self._cap_n = cap

    def _grow_m(self, m: int):
        if m <= self._cap_m:
            return
        cap = max(m, int(self._cap_m * 1.5))
        self._keys = wp.zeros(2 * cap, dtype=wp.int64, device=self.device)   # radix sort needs 2×count
        self._values = wp.zeros(2 * cap, dtype=int, device=self.device)
        self._cap_m = cap

    def _image_buffers(self, h: int, w: int):
        if self._hw == (h, w):
            return
        d = self.device
        self._tiles_x = (w + _TILE - 1) // _TILE
        self._tiles_y = (h + _TILE - 1) // _TILE
        self._color = wp.zeros((h, w), dtype=wp.vec3, device=d, requires_grad=True)
        self._depth = wp.zeros((h, w), dtype=float, device=d, requires_grad=True)
        self._alpha = wp.zeros((h, w), dtype=float, device=d, requires_grad=True)
        self._T_final = wp.zeros((h, w), dtype=float, device=d)
        self._last = wp.zeros((h, w), dtype=int, device=d)
        self._ranges = wp.zeros((self._tiles_x * self._tiles_y, 2), dtype=int, device=d)
        if self.tile_major:   # per-pixel scratch of the tile-major kernels
            self._done = wp.zeros((h, w), dtype=int, device=d)
            self._state = wp.zeros((h, w), dtype=wp.vec4, device=d)
            self._S_D = wp.zeros((h, w), dtype=float, device=d)
            self._grad_in = wp.zeros((h, w), dtype=wp.vec4, device=d)
            self._grad_a = wp.zeros((h, w), dtype=float, device=d)
        self._hw = (h, w)

    # ------------------------------------------------------------------------------------ forward
    def __call__(self, gaussians: Gaussians, camera: Camera, background=(0.0, 0.0, 0.0),
                 pose_delta: wp.array | None = None) -> RenderOutput:
        if not isinstance(gaussians, Gaussians):
            raise ValueError(f"gaussians: expected lsw.kernels.Gaussians, got {type(gaussians).__name__}")
        if not isinstance(camera, Camera):
            raise ValueError(f"camera: expected lsw.kernels.Camera, got {type(camera).__name__}")
        n = len(gaussians)
        for name, a in zip(("means", "log_scales", "quats", "opacity_logits", "colors"), gaussians.params()):
            if a.shape[0] != n:
                raise ValueError(f"gaussians.{name}: length {a.shape[0]} does not match means length {n}")
            if a.device != self.device:
                raise ValueError(f"gaussians.{name}: on device {a.device}, renderer is on {self.device}")
        bg = np.asarray(background, dtype=np.float64).reshape(-1)
        if bg.shape != (3,) or not np.all(np.isfinite(bg)):
            raise ValueError(f"background: expected 3 finite floats, got {background!r}")
        _check_pose_delta(pose_delta, self.device)

        h, w = camera.height, camera.width
        d = self.device
        self._image_buffers(h, w)
        self._grow_n(n)
        lim_x, lim_y = camera.fov_limits()
        background = wp.vec3(*[float(x) for x in bg])
        T = camera.T_cw
        R0 = wp.mat33d(*[float(x) for x in T[:3, :3].reshape(-1)])
        t0 = wp.vec3d(*[float(x) for x in T[:3, 3]])
        self._status.zero_()
        delta = pose_delta if pose_delta is not None else self._zero_delta
        wp.launch(project.pose_kernel, dim=1, inputs=[delta, R0, t0, self._cam, self._status], device=d,
                  record_tape=False)
        count = 0
        if n > 0:
            g = gaussians
            wp.launch(project.project_kernel, dim=n,
                      inputs=[g.means, g.log_scales, g.quats, g.opacity_logits, g.colors, self._cam,
                              camera.fx, camera.fy, camera.cx, camera.cy, lim_x, lim_y, w, h],
                      outputs=[self._pix, self._conic_o, self._rect, self._touched, self._status],
                      device=d, record_tape=False)
            wp.utils.array_scan(self._touched[:n], self._ends[:n], inclusive=True)
            wp.launch(binning.finish_scan_kernel, dim=1, inputs=[self._ends, n, self._status], device=d,
                      record_tape=False)
        if n > 0 or pose_delta is not None:
            wp.copy(self._status_host, self._status)          # the one host sync per call
            if d.is_cuda:
                wp.synchronize_stream(wp.get_stream(d))
            status = self._status_host.numpy()
            if self.check_inputs:
                for name, slot in project.STATUS_BAD.items():
                    if status[slot]:
                        what = "non-finite values" if name != "quats" else "non-finite or zero-norm values"
                        raise ValueError(f"{'pose_delta' if name == 'pose_delta' else 'gaussians.' + name}: "
                                         f"contains {what}")
            count = int(status[project.STATUS_COUNT]) if n > 0 else 0

        self._ranges.zero_()
        for a in (self._color, self._depth, self._alpha):   # gradients of the previous call's outputs are stale
            a.grad.zero_()
        if count > 0:
            self._grow_m(count)
            wp.launch(binning.emit_keys_kernel, dim=n,
                      inputs=[self._touched, self._ends, self._rect, self._pix, self._tiles_x],
                      outputs=[self._keys, self._values], device=d, record_tape=False)
            n_tiles = self._tiles_x * self._tiles_y
            wp.utils.radix_sort_pairs(self._keys, self._values, count, begin_bit=0,
                                      end_bit=32 + binning.bits_for(n_tiles))
            wp.launch(binning.tile_ranges_kernel, dim=count, inputs=[self._keys, count], outputs=[self._ranges],
                      device=d, record_tape=False)
        n_tiles = self._tiles_x * self._tiles_y
        args = [self._ranges, self._values, self._pix, self._conic_o, gaussians.colors, w, h, self._tiles_x,
                background, self._color, self._depth, self._alpha, self._T_final, self._last]
        if self.tile_major:
            wp.launch(composite.composite_tiles_kernel, dim=n_tiles, inputs=args + [self._done], device=d,
                      record_tape=False)
        else:
            wp.launch(composite.composite_kernel, dim=n_tiles * composite.TILE_PIXELS, inputs=args, device=d,
                      block_dim=composite.TILE_PIXELS if d.is_cuda else 256, record_tape=False)
        out = RenderOutput(self._color, self._depth, self._alpha, count)

        tape = _active_tape()
        if tape is not None:
            wants = [a for a in gaussians.params() if a.requires_grad]
            pose_grad = pose_delta is not None and pose_delta.requires_grad
            if wants or pose_grad:
                ctx = dict(g=gaussians, camera=camera, n=n, count=count, background=background,
                           delta=delta, pose_grad=pose_grad, lims=(lim_x, lim_y), R0=R0, t0=t0)
                arrays = [self._color, self._depth, self._alpha] + wants + ([pose_delta] if pose_grad else [])
                tape.record_func(backward=lambda: self._backward(ctx), arrays=arrays)
        return out

    # ------------------------------------------------------------------------------------ backward
    def _backward(self, ctx):
        """Adjoint of the last forward: reads color/depth/alpha .grad, adds into the parameters' .grad."""
        n, g, camera = ctx["n"], ctx["g"], ctx["camera"]
        d = self.device
        h, w = camera.height, camera.width
        if n > 0 and ctx["count"] > 0:
            self._g_pix.zero_()
            self._g_conic_o.zero_()
            self._g_color.zero_()
            n_tiles = self._tiles_x * self._tiles_y
            args = [self._ranges, self._values, self._pix, self._conic_o, g.colors, w, h, self._tiles_x,
                    ctx["background"], self._T_final, self._last, self._color.grad, self._depth.grad,
                    self._alpha.grad]
            outs = [self._g_pix, self._g_conic_o, self._g_color]
            if self.tile_major:
                wp.launch(composite.composite_tiles_adjoint_kernel, dim=n_tiles,
                          inputs=args + [self._state, self._S_D, self._grad_in, self._grad_a] + outs, device=d,
                          record_tape=False)
            else:
                wp.launch(composite.composite_adjoint_kernel, dim=n_tiles * composite.TILE_PIXELS,
                          inputs=args + outs, device=d, block_dim=composite.TILE_PIXELS if d.is_cuda else 256,
                          record_tape=False)
            flags = 0
            bits = (project.GRAD_MEANS, project.GRAD_LOG_SCALES, project.GRAD_QUATS, project.GRAD_OPACITY,
                    project.GRAD_COLORS)
            grads = []
            for bit, a in zip(bits, g.params()):
                if a.requires_grad and a.grad is not None:
                    flags |= bit
                    grads.append(a.grad)
                else:
                    grads.append(a)   # placeholder, never written
            if ctx["pose_grad"]:
                flags |= project.GRAD_POSE
                self._cam.grad.zero_()
                if self._pose_partial is None or self._pose_partial.shape[0] < 12 * n:
                    self._pose_partial = wp.zeros(12 * self._cap_n, dtype=float, device=d)
            lim_x, lim_y = ctx["lims"]
            wp.launch(project.project_adjoint_kernel, dim=n,
                      inputs=[g.means, g.log_scales, g.quats, g.opacity_logits, self._cam, camera.fx, camera.fy,
                              lim_x, lim_y, self._touched, self._g_pix, self._g_conic_o, self._g_color, flags],
                      outputs=grads + [self._pose_partial if ctx["pose_grad"] else self._cam.grad], device=d,
                      record_tape=False)
            if ctx["pose_grad"]:
                n_chunks = (n + project.POSE_CHUNK - 1) // project.POSE_CHUNK
                wp.launch(project.pose_reduce_kernel, dim=12 * n_chunks,
                          inputs=[self._pose_partial, self._touched, n, self._cam.grad], device=d, record_tape=False)
                delta = ctx["delta"]
                wp.launch(project.pose_kernel, dim=1, inputs=[delta, ctx["R0"], ctx["t0"], self._cam, self._status],
                          adj_inputs=[delta.grad, wp.mat33d(), wp.vec3d(), self._cam.grad, None], adjoint=True,
                          device=d, record_tape=False)


def render(gaussians: Gaussians, camera: Camera, background=(0.0, 0.0, 0.0), pose_delta: wp.array | None = None,
           check_inputs: bool = True, tile_major: bool | None = None) -> RenderOutput:
    """Render ``gaussians`` seen by ``camera`` (see module doc). Fresh output arrays per call; recorded on the
    active wp.Tape if any parameter array or ``pose_delta`` has requires_grad."""
    if not isinstance(gaussians, Gaussians):
        raise ValueError(f"gaussians: expected lsw.kernels.Gaussians, got {type(gaussians).__name__}")
    return Renderer(gaussians.device, check_inputs, tile_major)(gaussians, camera, background, pose_delta)


# ``lsw.kernels.render`` is both this module and the function above: once the module is imported Python binds
# the package attribute ``render`` to the module, so ``from lsw.kernels import render`` yields the module.
# Making the module callable (forwarding to render()) keeps the contract working until the file is renamed.
class _CallableModule(_types.ModuleType):
    def __call__(self, *args, **kwargs):
        return render(*args, **kwargs)


_sys.modules[__name__].__class__ = _CallableModule
