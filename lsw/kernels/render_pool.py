"""The renderers behind ``lsw.kernels.render()``: kept between calls so that the simple call costs what a
reused ``Renderer`` costs (no per-call kernel-argument packing, no buffer allocation beyond the outputs).

One pool per host thread (``threading.local``), keyed by (device, CUDA stream, image height, width,
check_inputs, tile_major): a renderer keeps its image-size buffers, and its Gaussian / intersection buffers
grow to the largest call it served. A renderer is handed to a call only while it is **free**:

- it was not recorded on a ``wp.Tape``, or
- the tape it was recorded on is gone (garbage-collected) or no longer holds its backward (``tape.reset()``).

A renderer whose backward is still on a live tape keeps its scratch (sorted lists, per-pixel transmittance)
for that backward, so a second render on the same tape (or while an old tape is kept) gets another renderer.
The outputs of ``render()`` are new arrays on every call (``Renderer(reuse_outputs=False)``), so arrays a
caller still holds are never overwritten.

At most ``MAX_KEYS`` keys per thread (least recently used dropped) and ``MAX_PER_KEY`` renderers per key (a
renderer dropped while a tape still needs it lives on with that tape). ``clear()`` empties this thread's pool.
"""
from __future__ import annotations

import threading
import weakref
from collections import OrderedDict

import warp as wp

MAX_KEYS = 8
MAX_PER_KEY = 4

_LOCAL = threading.local()


def _pool() -> OrderedDict:
    pool = getattr(_LOCAL, "pool", None)
    if pool is None:
        pool = _LOCAL.pool = OrderedDict()
    return pool


def pool_key(device, height: int, width: int, check_inputs: bool, tile_major) -> tuple:
    """Key of the renderers that may serve a call: the stream is part of it on CUDA (a renderer's scratch
    must not be rewritten on another stream while the first is still reading it)."""
    stream = wp.get_stream(device).cuda_stream if device.is_cuda else None
    return device.alias, stream, int(height), int(width), bool(check_inputs), tile_major


class TapeLease:
    """A renderer's backward recorded on a tape, held weakly: the tape is its only strong holder, so it is
    alive exactly while a tape can still run it (gone with the tape or with ``tape.reset()``)."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        self.fn = weakref.ref(fn)

    def active(self) -> bool:
        return self.fn() is not None


def acquire(key: tuple, make):
    """A free renderer for ``key`` from this thread's pool, or a new one from ``make()`` (kept in the pool)."""
    pool = _pool()
    renderers = pool.get(key)
    if renderers is None:
        renderers = pool[key] = []
        while len(pool) > MAX_KEYS:
            pool.popitem(last=False)
    else:
        pool.move_to_end(key)
    for r in renderers:
        if r.lease is None or not r.lease.active():
            r.lease = None
            return r
    r = make()
    renderers.append(r)
    if len(renderers) > MAX_PER_KEY:
        renderers.pop(0)   # leased (all are): it stays alive with its tape, the pool forgets it
    return r


def clear() -> None:
    """Drop this thread's cached renderers (their device memory is freed once no tape needs them)."""
    _pool().clear()


def cached_renderers() -> int:
    """Number of renderers in this thread's pool."""
    return sum(len(v) for v in _pool().values())
