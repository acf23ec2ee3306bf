"""Differentiable Gaussian rendering: project → bin (tile keys, radix sort, ranges) → composite, with the
hand-written adjoint recorded on the active ``wp.Tape``.

    out = render(gaussians, camera, background=(0, 0, 0), pose_delta=None)
    out.color (H,W) vec3, out.depth (H,W) float = Σ T_i α_i z_i (not normalised), out.alpha (H,W) = Σ T_i α_i

``Renderer`` keeps its buffers between calls (they grow to the largest N / intersection count seen, never
shrink) and overwrites its outputs (and zeroes their .grad) on every call: record at most one render per
Renderer on a tape before ``tape.backward()``.
``render()`` takes a cached Renderer (``lsw.kernels.render_pool``: per thread, device, stream, image size) that
no live tape still needs, and returns **new output arrays on every call**: outputs of earlier calls stay
valid, several renders can share one tape, and the call costs what a reused Renderer costs. The explicit
``Renderer`` stays the way to capture CUDA graphs (stable output buffers, fixed capacity).
Host synchronisation: one small copy per call (intersection count + non-finite flags); none at all in the
fixed-capacity mode (``Renderer(capacity=...)``), which makes a whole iteration capturable as a CUDA graph:

    r = Renderer("cuda:0", capacity=int(1.5 * measured_count))   # measured_count: n_intersections of a normal call
    step()                                   # one eager iteration first (allocations, sort scratch)
    with wp.ScopedCapture("cuda:0") as cap:
        step()                               # tape: r(g, cam, pose_delta=d) → loss → tape.backward() → Adam
    for it in range(iters): wp.capture_launch(cap.graph)
    r.read_status()                          # every few iterations: raises on non-finite input; > capacity = overflow

Launch overhead: each kernel's packed argument block is kept between calls (``lsw.kernels.launch.Launcher``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.kernels import binning, composite, composite_pixel, composite_staged, deterministic, project, render_pool
from lsw.kernels.launch import MAX_CPU_PARTS, Launcher, active_tape, capturing, part_dim, run_parts
from lsw.kernels.render_inputs import check_types, checked_capacity, checked_render_inputs
from lsw.kernels.types import Camera, Gaussians

_TILE = project.TILE
RANK_KEYS_MIN = 1 << 19      # intersections from which the 32-bit rank keys are used by default
_NO_CAPACITY = 2 ** 31 - 1   # capacity argument of the binning kernels in the default (exact-count) mode
_MAX_CPU_PARTS = MAX_CPU_PARTS   # host threads of a CPU tile-major launch (read per Renderer; tests lower it)


@dataclass
class RenderOutput:
    """color (H,W) vec3; depth (H,W) float metres, accumulated Σ T_i α_i z_i; alpha (H,W) float = Σ T_i α_i;
    n_intersections: number of (tile, Gaussian) pairs of this render."""

    color: wp.array
    depth: wp.array
    alpha: wp.array
    n_intersections: int = 0


class Renderer:
    """Reusable renderer for one device. ``check_inputs``: raise ValueError if a parameter (or pose_delta) is
    non-finite; the check is fused into the projection kernel and read back with the intersection count, so
    it costs one extra int per Gaussian-parameter read and nothing measurable on CUDA.

    ``tile_major``: composite with one thread per tile walking its list once and touching only the pixels in
    each Gaussian's box (default on CPU, where Warp runs a kernel on one thread) instead of one thread per
    pixel scanning its tile's list (default on CUDA). Both give the same per-pixel results; on the CPU the
    tile-major kernels split the tiles over min(4, cpu_count) host threads. ``staged`` (per-pixel
    path only): the warp-staged kernels of composite_staged.py (default) or the per-entry-load ones of
    composite_pixel.py.
    ``rank_keys``: sort 32-bit (tile | depth rank) keys instead of 64-bit (tile | depth bits) ones — same order;
    None = when they fit and the list has ≥ RANK_KEYS_MIN entries.

    ``capacity``: fixed-capacity mode for CUDA-graph capture of whole iterations. The intersection list has
    room for ``capacity`` pairs and is sorted at that length (unused slots hold sentinel keys), so a call makes
    no host read at all: no synchronisation, inputs are not checked per call and ``RenderOutput.n_intersections``
    is -1. Call ``read_status()`` every few iterations: it raises on non-finite inputs and returns the true
    count; if that exceeded ``capacity`` the renders since were missing intersections (use a larger capacity,
    e.g. 1.5× a count measured in the default mode). Warm up (one call) before capturing, and keep N fixed
    inside a captured graph (buffers only grow outside capture).

    ``reuse_outputs``: True (default) writes every call into this Renderer's own color/depth/alpha arrays
    (stable pointers, as graph capture needs); False returns newly allocated ones per call (what ``render()``
    uses), so a caller may keep the outputs of earlier calls. A Renderer is not thread-safe: one call at a
    time; ``render()`` keeps one pool per thread."""

    def __init__(self, device=None, check_inputs: bool = True, tile_major: bool | None = None,
                 capacity: int | None = None, staged: bool = True, rank_keys: bool | None = None,
                 reuse_outputs: bool = True):
        self.capacity = checked_capacity(capacity)
        self.reuse_outputs = bool(reuse_outputs)
        self.lease = None   # render_pool.TapeLease of the tape holding this Renderer's last backward
        self.rank_keys = rank_keys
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
        tile_block = composite.TILE_PIXELS
        self._launch_pose = Launcher(project.pose_kernel, d)
        self._launch_project = Launcher(project.project_kernel, d)
        self._launch_finish = Launcher(binning.finish_scan_kernel, d)
        self._launch_emit = Launcher(binning.emit_keys_kernel, d)
        self._launch_fill = Launcher(binning.fill_sentinel_kernel, d)
        self._launch_rank = Launcher(binning.rank_kernel, d)
        self._launch_emit32 = Launcher(binning.emit_keys32_kernel, d)
        self._launch_fill32 = Launcher(binning.fill_sentinel32_kernel, d)
        self._launch_ranges32 = Launcher(binning.tile_ranges32_kernel, d)
        self._launch_ranges = Launcher(binning.tile_ranges_kernel, d)
        fwd, adj = ((composite_staged.composite_staged_kernel, composite_staged.composite_staged_adjoint_kernel)
                    if staged else (composite_pixel.composite_kernel, composite_pixel.composite_adjoint_kernel))
        self._launch_composite = Launcher(fwd, d, block_dim=tile_block)
        self._launch_composite_adj = Launcher(adj, d, block_dim=tile_block)
        self._fixed = None   # split fixed-point gradient sums of the deterministic adjoint (lsw.kernels.deterministic)
        self._chunk_sums = None   # per-chunk pose-gradient sums of the deterministic pose reduction
        # tile-major path: on the CPU the tiles are split over a few host threads (Warp runs one CPU kernel
        # on one thread and releases the GIL while it runs); part k takes tiles k, k + parts, ...
        self._max_parts = max(1, min(_MAX_CPU_PARTS, os.cpu_count() or 1)) if d.is_cpu and self.tile_major else 1
        self._launch_tile_parts = [Launcher(composite.composite_tiles_kernel, d) for _ in range(self._max_parts)]
        self._launch_tile_adj_parts = [Launcher(composite.composite_tiles_adjoint_kernel, d)
                                       for _ in range(self._max_parts)]
        self._launch_accumulate = Launcher(composite.accumulate_clear_kernel, d)
        self._g_parts = []   # per extra host thread: its own (g_pix, g_conic_o, g_color)
        self._launch_project_adj = Launcher(project.project_adjoint_kernel, d)
        self._scan_views = (None, None, None)   # (n, touched[:n], ends[:n])
        self._grow_n(1)
        self._grow_m(self.capacity or 1)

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
        self._g_parts = [[wp.zeros(cap, dtype=wp.vec4, device=d), wp.zeros(cap, dtype=wp.vec4, device=d),
                          wp.zeros(cap, dtype=wp.vec3, device=d)] for _ in range(self._max_parts - 1)]
        self._depth_keys = wp.zeros(2 * cap, dtype=int, device=d)   # depth sort of the 32-bit-key path
        self._depth_ids = wp.zeros(2 * cap, dtype=int, device=d)
        self._rank = wp.zeros(cap, dtype=int, device=d)
        self._cap_n = cap
        self._scan_views = (None, None, None)

    def _grow_m(self, m: int):
        if m <= self._cap_m:
            return
        cap = max(m, int(self._cap_m * 1.5))
        self._keys = wp.zeros(2 * cap, dtype=wp.int64, device=self.device)   # radix sort needs 2×count
        self._keys32 = wp.zeros(2 * cap, dtype=int, device=self.device)
        self._values = wp.zeros(2 * cap, dtype=int, device=self.device)
        self._cap_m = cap

    def _image_buffers(self, h: int, w: int):
        if self._hw == (h, w):
            return
        d = self.device
        self._tiles_x = (w + _TILE - 1) // _TILE
        self._tiles_y = (h + _TILE - 1) // _TILE
        # own outputs (reuse_outputs=False: only their .grad is used, as the sink of an untaped call's zeroing)
        self._color = wp.zeros((h, w), dtype=wp.vec3, device=d, requires_grad=True)
        self._depth = wp.zeros((h, w), dtype=float, device=d, requires_grad=True)
        self._alpha = wp.zeros((h, w), dtype=float, device=d, requires_grad=True)
        self._T_final = wp.zeros((h, w), dtype=float, device=d)
        self._last = wp.zeros((h, w), dtype=int, device=d)
        self._ranges = wp.zeros((self._tiles_x * self._tiles_y, 2), dtype=int, device=d)
        if self.tile_major:   # per-pixel scratch of the tile-major kernels
            self._state = wp.zeros((h, w), dtype=wp.vec2, device=d)
            self._grad_in = wp.zeros((h, w), dtype=wp.vec4, device=d)
        self._hw = (h, w)

    def _outputs(self, h: int, w: int, taped: bool):
        """[color, depth, alpha] of this call and the three arrays their gradients go to: this Renderer's own,
        or new ones (``reuse_outputs=False``; left uninitialised: the composite kernels write every pixel).
        New outputs get new .grad arrays only when the call is recorded on a tape (``taped``); otherwise the
        kernels' gradient zeroing goes to this Renderer's own .grad arrays and the outputs have no .grad."""
        own = [self._color, self._depth, self._alpha]
        if self.reuse_outputs:
            return own, [a.grad for a in own]
        d = self.device
        outs = [wp.empty((h, w), dtype=dtype, device=d) for dtype in (wp.vec3, float, float)]
        if not taped:
            return outs, [a.grad for a in own]
        for a in outs:
            a.grad = wp.empty((h, w), dtype=a.dtype, device=d)
        return outs, [a.grad for a in outs]

    # ------------------------------------------------------------------------------------ forward
    def __call__(self, gaussians: Gaussians, camera: Camera, background=(0.0, 0.0, 0.0),
                 pose_delta: wp.array | None = None) -> RenderOutput:
        bg = checked_render_inputs(gaussians, camera, background, pose_delta, self.device)
        n = len(gaussians)

        h, w = camera.height, camera.width
        d = self.device
        self._image_buffers(h, w)
        self._grow_n(n)
        lim_x, lim_y = camera.fov_limits()
        background = wp.vec3(*[float(x) for x in bg])
        T = camera.T_cw
        R0 = wp.mat33d(*[float(x) for x in T[:3, :3].reshape(-1)])
        t0 = wp.vec3d(*[float(x) for x in T[:3, 3]])
        delta = pose_delta if pose_delta is not None else self._zero_delta
        self._launch_pose(1, [delta, R0, t0, self._cam, self._status])   # also zeroes status
        count = 0
        if n > 0:
            g = gaussians
            self._launch_project(n, [g.means, g.log_scales, g.quats, g.opacity_logits, g.colors, self._cam,
                                     camera.fx, camera.fy, camera.cx, camera.cy, lim_x, lim_y, w, h,
                                     self._pix, self._conic_o, self._rect, self._touched, self._depth_keys,
                                     self._depth_ids, self._status])
            if self._scan_views[0] != n:
                self._scan_views = (n, self._touched[:n], self._ends[:n])
            wp.utils.array_scan(self._scan_views[1], self._scan_views[2], inclusive=True)
            self._launch_finish(1, [self._ends, n, self.capacity if self.capacity else _NO_CAPACITY, self._status])
        n_tiles = self._tiles_x * self._tiles_y
        if self.capacity:
            # fixed capacity: no host read; sort the whole capacity, unused slots hold sentinel keys
            count = self.capacity
            self._bin(n, n_tiles, count, count, fill=True)
        else:
            if n > 0 or pose_delta is not None:
                wp.copy(self._status_host, self._status)          # the one host sync per call
                if d.is_cuda:
                    wp.synchronize_stream(wp.get_stream(d))
                count = self._check_status(self._status_host.numpy())   # 0 when n == 0
            if count > 0:
                self._grow_m(count)
            self._bin(n, n_tiles, count, _NO_CAPACITY, fill=False)
        # the composite kernels also zero the outputs' .grad (stale from the previous call)
        tape = active_tape()
        wants = [a for a in gaussians.params() if a.requires_grad] if tape is not None else []
        pose_grad = tape is not None and pose_delta is not None and pose_delta.requires_grad
        (color, depth, alpha), grads = self._outputs(h, w, bool(wants) or pose_grad)
        outs = [color, depth, alpha, self._T_final, self._last] + grads
        args = [self._ranges, self._values, self._pix, self._conic_o, gaussians.colors, w, h, self._tiles_x,
                background] + outs
        if self.tile_major:
            parts = self._parts(n_tiles)
            run_parts([lambda k=k: self._launch_tile_parts[k](part_dim(n_tiles, parts, k),
                                                                     args + [parts, k])
                             for k in range(parts)])
        else:
            self._launch_composite(n_tiles * composite.TILE_PIXELS, args)
        out = RenderOutput(color, depth, alpha, -1 if self.capacity else count)

        if wants or pose_grad:
            ctx = dict(g=gaussians, camera=camera, n=n, count=count, background=background,
                       delta=delta, pose_grad=pose_grad, lims=(lim_x, lim_y), R0=R0, t0=t0, out=out)
            arrays = [color, depth, alpha] + wants + ([pose_delta] if pose_grad else [])
            backward = lambda: self._backward(ctx)   # noqa: E731
            tape.record_func(backward=backward, arrays=arrays)
            self.lease = render_pool.TapeLease(backward)
        return out

    def _bin(self, n: int, n_tiles: int, count: int, capacity: int, fill: bool):
        """Keys of the ``count`` intersection slots (tile | depth), sorted, and the per-tile ranges. fill: the
        slots the Gaussians do not use get sentinel keys (fixed-capacity mode). 32-bit rank keys when they fit
        and the list is long enough for their extra depth sort of the N Gaussians to pay (``rank_keys``)."""
        rank_bits = binning.bits_for(max(n, 1))
        tile_bits = binning.bits_for(n_tiles + 1)
        use32 = rank_bits + tile_bits <= 31 and n > 0 and (
            self.rank_keys if self.rank_keys is not None else count >= RANK_KEYS_MIN)
        if use32:
            sentinel = n_tiles << rank_bits    # tile n_tiles sorts after every real tile, in no range
            keys = self._keys32
            if fill:
                self._launch_fill32(count, [self._status, sentinel, keys, self._values])
            if count > 0:
                wp.utils.radix_sort_pairs(self._depth_keys, self._depth_ids, n, begin_bit=0, end_bit=31)
                self._launch_rank(n, [self._depth_ids, self._rank])
                self._launch_emit32(n, [self._touched, self._ends, self._rect, self._pix, self._conic_o, self._rank,
                                        self._tiles_x, _TILE, rank_bits, sentinel, capacity, keys, self._values])
                wp.utils.radix_sort_pairs(keys, self._values, count, begin_bit=0, end_bit=rank_bits + tile_bits)
            self._launch_ranges32(n_tiles, [keys, count, rank_bits, self._ranges])
        else:
            sentinel = wp.int64(n_tiles << 32)
            keys = self._keys
            if fill:
                self._launch_fill(count, [self._status, sentinel, keys, self._values])
            if count > 0 and n > 0:
                self._launch_emit(n, [self._touched, self._ends, self._rect, self._pix, self._conic_o, self._tiles_x,
                                      _TILE, sentinel, capacity, keys, self._values])
            if count > 0:
                wp.utils.radix_sort_pairs(keys, self._values, count, begin_bit=0, end_bit=32 + tile_bits)
            # binary search per tile: empty tiles (and count == 0) get empty ranges without a zero-fill
            self._launch_ranges(n_tiles, [keys, count, self._ranges])

    def _parts(self, n_tiles: int) -> int:
        """Host threads for the tile-major kernels of this call (1 while a Warp graph capture is recording)."""
        if self._max_parts > 1 and capturing(self.device):
            return 1
        return max(1, min(self._max_parts, n_tiles))

    def _check_status(self, status) -> int:
        """Raise ValueError for the non-finite flags (if check_inputs); return the intersection count."""
        if self.check_inputs:
            for name, slot in project.STATUS_BAD.items():
                if status[slot]:
                    what = "non-finite values" if name != "quats" else "non-finite or zero-norm values"
                    raise ValueError(f"{'pose_delta' if name == 'pose_delta' else 'gaussians.' + name}: "
                                     f"contains {what}")
        return int(status[project.STATUS_COUNT])

    def set_capacity(self, capacity: int | None) -> None:
        """Switch to the fixed-capacity mode with ``capacity`` intersections (see the class docstring), or
        back to the default exact-count mode (None). Buffers only grow."""
        self.capacity = checked_capacity(capacity)
        if self.capacity:
            self._grow_m(self.capacity)

    @property
    def status(self) -> wp.array:
        """(8,) int device array of the last call's status; copy it to the host (e.g. asynchronously into
        a pinned array) and pass that to ``check_status``."""
        return self._status

    def check_status(self, status) -> int:
        """For a host copy (8,) of ``status``: raise ValueError on non-finite inputs (if check_inputs) and
        return that call's intersection count (exact iff ≤ ``capacity`` in fixed-capacity mode)."""
        return self._check_status(np.asarray(status))

    def read_status(self) -> int:
        """Copy back the last call's status (one device sync): raises ValueError on non-finite inputs (if
        check_inputs) and returns that call's number of (tile, Gaussian) intersections. In fixed-capacity mode
        the render was exact iff the returned count ≤ ``capacity`` (call it every few iterations)."""
        wp.copy(self._status_host, self._status)
        if self.device.is_cuda:
            wp.synchronize_stream(wp.get_stream(self.device))
        return self._check_status(self._status_host.numpy())

    # ------------------------------------------------------------------------------------ backward
    def _g_dummy(self) -> wp.array:
        """Stand-in fixed-point array of the per-pixel adjoint when the deterministic mode is off."""
        if getattr(self, "_fixed_dummy", None) is None:
            self._fixed_dummy = wp.zeros(1, dtype=wp.int64, device=self.device)
        return self._fixed_dummy

    def _backward(self, ctx):
        """Adjoint of the last forward: reads color/depth/alpha .grad, adds into the parameters' .grad."""
        n, g, camera = ctx["n"], ctx["g"], ctx["camera"]
        d = self.device
        h, w = camera.height, camera.width
        det = deterministic.deterministic(d)     # CUDA launches (the CPU's tile-major adjoint is in a fixed order)
        if n > 0 and ctx["count"] > 0:
            # g_pix / g_conic_o / g_color are zero here: the projection adjoint consumes (and clears) them
            n_tiles = self._tiles_x * self._tiles_y
            out = ctx["out"]
            common = [w, h, self._tiles_x, ctx["background"], self._T_final, self._last, out.color.grad,
                      out.depth.grad, out.alpha.grad]
            outs = [self._g_pix, self._g_conic_o, self._g_color]
            lists = [self._ranges, self._values, self._pix, self._conic_o, g.colors]
            if self.tile_major and not det:
                parts = self._parts(n_tiles)
                scratch = [self._state, self._grad_in]
                part_outs = [outs] + self._g_parts[:parts - 1]
                run_parts([lambda k=k: self._launch_tile_adj_parts[k](
                    part_dim(n_tiles, parts, k), lists + common + scratch + part_outs[k] + [parts, k])
                    for k in range(parts)])
                for extra in part_outs[1:]:
                    self._launch_accumulate(n, outs + extra)
            else:
                # per-pixel adjoint; in the deterministic mode (also on a tile-major renderer) its order-independent
                # per-Gaussian sums, moved into g_* by one thread per Gaussian
                slots = composite_pixel.GRAD_SLOTS * self._cap_n
                fixed = self._g_dummy()
                if det:
                    if self._fixed is None or self._fixed.shape[0] != 2 * slots + 1:
                        self._fixed = wp.zeros(2 * slots + 1, dtype=wp.int64, device=d)
                    fixed = self._fixed
                self._launch_composite_adj(n_tiles * composite.TILE_PIXELS,
                                           lists + common + outs + [int(det), fixed, 2 * slots])
                if det:
                    wp.launch(composite_pixel.fixed_to_grads_kernel, dim=n, inputs=[self._fixed, 2 * slots] + outs,
                              device=d, record_tape=False)
                    wp.launch(deterministic.clear_flag_kernel, dim=1, inputs=[self._fixed, 2 * slots], device=d,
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
                    grads.append(a)   # stand-in argument: its flag bit is off, so the kernel never writes it
            if ctx["pose_grad"]:
                flags |= project.GRAD_POSE
                self._cam.grad.zero_()
                if self._pose_partial is None or self._pose_partial.shape[0] < 12 * n:
                    self._pose_partial = wp.zeros(12 * self._cap_n, dtype=float, device=d)
            lim_x, lim_y = ctx["lims"]
            self._launch_project_adj(n, [g.means, g.log_scales, g.quats, g.opacity_logits, self._cam, camera.fx,
                                         camera.fy, lim_x, lim_y, self._touched, self._g_pix, self._g_conic_o,
                                         self._g_color, flags] + grads
                                     + [self._pose_partial if ctx["pose_grad"] else self._cam.grad])
            if ctx["pose_grad"]:
                n_chunks = (n + project.POSE_CHUNK - 1) // project.POSE_CHUNK
                ordered = deterministic.deterministic(d)
                if ordered and (self._chunk_sums is None or self._chunk_sums.shape[0] < 12 * n_chunks):
                    self._chunk_sums = wp.zeros(12 * ((self._cap_n + project.POSE_CHUNK - 1) // project.POSE_CHUNK),
                                                dtype=float, device=d)
                sums = self._chunk_sums if ordered else self._cam.grad
                wp.launch(project.pose_reduce_kernel, dim=12 * n_chunks,
                          inputs=[self._pose_partial, self._touched, n, int(ordered), sums, self._cam.grad],
                          device=d, record_tape=False)
                if ordered:
                    wp.launch(deterministic.ordered_sum_kernel, dim=12, inputs=[sums, n_chunks, 12],
                              outputs=[self._cam.grad], device=d, record_tape=False)
                delta = ctx["delta"]
                wp.launch(project.pose_kernel, dim=1, inputs=[delta, ctx["R0"], ctx["t0"], self._cam, self._status],
                          adj_inputs=[delta.grad, wp.mat33d(), wp.vec3d(), self._cam.grad, None], adjoint=True,
                          device=d, record_tape=False)


def render(gaussians: Gaussians, camera: Camera, background=(0.0, 0.0, 0.0), pose_delta: wp.array | None = None,
           check_inputs: bool = True, tile_major: bool | None = None) -> RenderOutput:
    """Render ``gaussians`` seen by ``camera`` (see module doc). New output arrays per call (earlier outputs stay
    valid); recorded on the active wp.Tape if any parameter array or ``pose_delta`` has requires_grad. Runs on
    a cached Renderer of this thread (``lsw.kernels.render_pool``): as fast as a reused one."""
    check_types(gaussians, camera)
    device = gaussians.device
    key = render_pool.pool_key(device, camera.height, camera.width, check_inputs, tile_major)
    renderer = render_pool.acquire(key, lambda: Renderer(device, check_inputs, tile_major, reuse_outputs=False))
    return renderer(gaussians, camera, background, pose_delta)
