"""Host-side launching of the rasterizer's kernels: cached launches and CPU work splitting.

- ``Launcher``: ``wp.launch`` of one kernel whose packed argument block is kept between calls.
- ``worker_pool`` / ``run_parts`` / ``part_dim``: on the CPU (where Warp runs one kernel on one thread
  and releases the GIL while it runs) the tile-major compositing launches are split over up to
  ``MAX_CPU_PARTS`` host threads; part k of ``parts`` takes tiles k, k + parts, ...
- ``capturing(device)``: whether a Warp graph capture is recording on ``device``; ``active_tape()``:
  the ``wp.Tape`` being recorded, or None.
"""
from __future__ import annotations

import warp as wp
import warp._src.context as _wp_context

MAX_CPU_PARTS = 4
_POOL = None


class Launcher:
    """``wp.launch`` of one kernel whose packed argument block is kept between calls (``record_cmd``): on a
    later call only the arguments that changed (array pointer/shape, scalar value) are re-packed, which cuts
    the per-launch Python cost several-fold on the hot path."""

    def __init__(self, kernel, device, block_dim=None):
        self.kernel = kernel
        self.device = device
        self.block_dim = block_dim
        self.cmd = None
        self.keys = None
        self.dim = None

    @staticmethod
    def _key(a):
        if isinstance(a, wp.array):
            return (a.ptr, a.shape, a.strides)
        if isinstance(a, (int, float)):
            return (type(a), a)
        return None   # composite values (vectors, matrices): always re-packed

    def __call__(self, dim, args):
        if self.cmd is None:
            self.cmd = wp.launch(self.kernel, dim=dim, inputs=args, device=self.device, block_dim=self.block_dim,
                                 record_tape=False, record_cmd=True)
            self.keys = [self._key(a) for a in args]
            self.dim = dim
        else:
            keys = self.keys
            for i, a in enumerate(args):
                k = self._key(a)
                if k is None or k != keys[i]:
                    self.cmd.set_param_at_index(i, a)
                    keys[i] = k
            if dim != self.dim:
                self.cmd.set_dim(dim)
                self.dim = dim
        self.cmd.launch()


def worker_pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor
        _POOL = ThreadPoolExecutor(max_workers=MAX_CPU_PARTS - 1, thread_name_prefix="lsw-raster")
    return _POOL


def part_dim(n_tiles: int, parts: int, k: int) -> int:
    """Number of tiles k, k + parts, k + 2·parts, ... below n_tiles."""
    return max(0, (n_tiles - k + parts - 1) // parts)


def capturing(device) -> bool:
    get = getattr(_wp_context, "_get_apic_capture_for_device", None)
    return get is not None and get(device) is not None


def active_tape():
    rt = _wp_context.runtime
    return getattr(rt, "tape", None) if rt is not None else None


def run_parts(jobs) -> None:
    """Run jobs[0] here and the others on the shared worker threads; wait for all (errors propagate)."""
    if len(jobs) == 1:
        jobs[0]()
        return
    futures = [worker_pool().submit(job) for job in jobs[1:]]
    try:
        jobs[0]()
    finally:
        for f in futures:
            f.result()
