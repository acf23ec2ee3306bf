"""The one iteration harness: every iterative device loop of lsw (tracking, mapping, registration; Adam
or Gauss–Newton) is a *step* run by a ``StepHarness``.

A step is an object with ``iteration(renderer)`` that only *launches* device work on fixed buffers (no
host read, no allocation once warmed up) and renders through the renderer it is given. The harness owns
everything around it:

* **Modes.** ``"eager"``: a default-mode ``lsw.kernels.Renderer`` (exact intersection count, one host read
  per render). ``"capacity"``: a fixed-capacity renderer (no host read per render; a render whose list
  overflowed the capacity is detected afterwards). ``"graph"``: capacity, with one iteration captured as a
  CUDA graph (``wp.ScopedCapture``) after one warm-up launch and replayed (``wp.capture_launch``); on the
  CPU ``"graph"`` uses Warp's APIC capture (tests only). ``resolve_mode`` picks the default.
* **Capacity sizing** (``capacity_for``, the one formula): 1.5 × an exact count plus head-room, rounded
  up; the renderer is kept while its capacity is within [1.2, 4] × the count (+ head-room), so a slowly
  growing map re-sizes (and re-captures) rarely.
* **Status.** After each iteration a one-thread kernel folds the renderer's status (intersection count,
  non-finite flags; ``Renderer.status``) into a running maximum. ``status()`` reads it once (optionally
  from a pinned host copy made inside the launch, ``status_to_host``, so a caller that synchronises anyway
  for its own results pays no extra read): non-finite Gaussians raise ``ValueError`` (as an eager render
  does), a count above the capacity means the renders since ``begin`` were incomplete — the capacity is
  raised for the next ``begin`` and the graph dropped; the caller redoes that work.
* **Capture failures** never fail a run: a warning, and plain fixed-capacity launches from then on.

Typical use (one frame / one keyframe update / one pyramid level)::

    h.begin(count, key)            # exact count of a representative render; key: what a graph depends on
    for _ in range(n):
        h.launch(step)             # replay, capture or plain launch of step.iteration(h.renderer)
    st = h.status()                # one read; st.fits False → redo eagerly / with the new capacity
"""
from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass

import warp as wp

log = logging.getLogger(__name__)

MODES = ("eager", "capacity", "graph")
CAPACITY_FACTOR = 1.5          # capacity = 1.5 × count + head-room …
CAPACITY_HEADROOM = 16384      # … rounded up to a multiple of this
KEEP_BAND = (1.2, 4.0)         # a capacity in [1.2, 4] × count (+ 4 × head-room) is kept


@wp.kernel
def _fold_status(status: wp.array(dtype=int), status_max: wp.array(dtype=int)):
    for k in range(status.shape[0]):
        status_max[k] = wp.max(status_max[k], status[k])


def capacity_for(count: int) -> int:
    """Fixed render capacity (intersections) for an exact count: never below 1.5 × count + head-room."""
    need = CAPACITY_FACTOR * max(int(count), 1) + CAPACITY_HEADROOM
    return int(math.ceil(need / CAPACITY_HEADROOM)) * CAPACITY_HEADROOM


def resolve_mode(mode: str | None, device, cuda_graph: bool = True) -> str:
    """The mode to run in: ``mode`` if given (checked), else "graph" on CUDA when ``cuda_graph``, "eager"
    otherwise ("auto" is the same as None)."""
    if mode is None or mode == "auto":
        return "graph" if (wp.get_device(device).is_cuda and cuda_graph) else "eager"
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)} or 'auto', got {mode!r}")
    return mode


@dataclass
class HarnessStatus:
    count: int          # largest intersection count of the renders since begin() (-1: not tracked, eager)
    fits: bool          # every render since begin() fitted its capacity (always True in eager mode)
    bad_pose: bool      # some render saw a non-finite pose delta (the step keeps its best finite iterate)


class StepHarness:
    """Runs ``step.iteration(renderer)`` in eager / capacity / graph mode (see the module docstring).

    ``stream``: a ``wp.Stream`` every launch (and capture / replay) goes to (None: the device's current
    stream). ``status_to_host``: each launch also copies the folded status into a pinned host array, read
    by ``status(synced=True)`` after the caller's own synchronisation."""

    def __init__(self, device, mode: str | None = None, *, name: str = "step", stream=None,
                 status_to_host: bool = False, cuda_graph: bool = True, check_inputs: bool = True):
        from lsw.kernels import Renderer  # noqa: PLC0415
        self.device = wp.get_device(device)
        self.mode = resolve_mode(mode, self.device, cuda_graph)
        self.name = name
        self.stream = stream
        self.eager = Renderer(self.device, check_inputs=check_inputs)
        self.fixed = None if self.mode == "eager" else Renderer(self.device, check_inputs=check_inputs,
                                                                 capacity=capacity_for(1))
        cuda = self.device.is_cuda
        self.status_max = wp.zeros(8, dtype=int, device=self.device)
        self.status_host = wp.zeros(8, dtype=int, device="cpu", pinned=cuda) if status_to_host else None
        self.graph = None
        self.key = None
        self._warm = False             # one plain launch done with the current buffers (capture may follow)
        self._overflow_count = 0       # a count that overflowed: the next begin() sizes for it
        self.n_captures = 0
        self.n_overflows = 0
        self.n_launches = 0

    # ---------------------------------------------------------------------------------- state
    @property
    def renderer(self):
        """The renderer ``launch`` gives the step: fixed-capacity (capacity / graph) or default-mode."""
        return self.fixed if self.fixed is not None else self.eager

    @property
    def capacity(self) -> int | None:
        return None if self.fixed is None else self.fixed.capacity

    def scope(self):
        """Context that directs launches to this harness's stream."""
        return wp.ScopedStream(self.stream) if self.stream is not None else contextlib.nullcontext()

    def invalidate(self) -> None:
        """Drop the captured graph (a buffer the step launches on was reallocated)."""
        self.graph = None
        self._warm = False

    def begin(self, count: int = 0, key=None) -> None:
        """Start a run: size the capacity for ``count`` (an exact intersection count of a representative
        render; ignored in eager mode), drop the graph if ``key`` (anything a captured iteration depends
        on: buffer lengths, image size, …) changed, zero the status."""
        if key != self.key:
            self.invalidate()
            self.key = key
        if self.fixed is not None:
            need = max(int(count), self._overflow_count)
            self._overflow_count = 0
            cap = self.fixed.capacity
            lo, hi = KEEP_BAND
            if cap < lo * need or cap > hi * need + 4 * CAPACITY_HEADROOM:
                self.fixed.set_capacity(capacity_for(need))
                self.invalidate()
        with self.scope():
            self.status_max.zero_()

    # --------------------------------------------------------------------------------- launch
    def _plain(self, step) -> None:
        step.iteration(self.renderer)
        if self.fixed is not None:
            wp.launch(_fold_status, dim=1, inputs=[self.fixed.status, self.status_max], device=self.device,
                      record_tape=False)
            if self.status_host is not None:
                wp.copy(self.status_host, self.status_max)

    def launch(self, step) -> None:
        """One iteration of ``step``: graph replay, or capture (graph mode, after one warm-up launch), or a
        plain launch."""
        self.n_launches += 1
        if self.graph is not None:
            wp.capture_launch(self.graph, stream=self.stream)
            return
        if self.mode == "graph" and self._warm:
            try:
                if self.stream is not None:
                    self.stream.wait_stream(wp.get_stream(self.device))
                with self.scope(), wp.ScopedCapture(self.device, force_module_load=False) as cap:
                    self._plain(step)
                self.graph = cap.graph
                self.n_captures += 1
                wp.capture_launch(self.graph, stream=self.stream)
                return
            except Exception as exc:   # never fail a run because of capture
                log.warning("%s: CUDA graph capture failed (%s: %s); plain fixed-capacity launches from now on",
                            self.name, type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
                self.mode, self.graph = "capacity", None
        with self.scope():
            self._plain(step)
        self._warm = self.fixed is not None

    def launch_plain(self, step) -> None:
        """One plain launch of ``step`` with this harness's renderer (status folded), never captured or
        replayed: for an occasional different launch sequence (e.g. a forward-only final evaluation)."""
        with self.scope():
            self._plain(step)

    def exact_count(self, step) -> int:
        """Run ``step.iteration`` once with the default-mode renderer and return its exact intersection
        count (one host read; for sizing with ``begin``). The step's outputs are those of that render."""
        with self.scope():
            step.iteration(self.eager)
            return self.eager.read_status()

    # --------------------------------------------------------------------------------- status
    def status(self, synced: bool = False) -> HarnessStatus:
        """The folded status of the launches since ``begin``: one host read (none with ``synced`` and
        ``status_to_host``: the caller synchronised already). Raises ValueError for non-finite Gaussians.
        On an overflow the capacity is raised for the next ``begin`` and the graph dropped."""
        if self.fixed is None:
            return HarnessStatus(count=-1, fits=True, bad_pose=False)
        from lsw.kernels.project import STATUS_BAD, STATUS_COUNT  # noqa: PLC0415
        if synced and self.status_host is not None:
            st = self.status_host.numpy().copy()
        else:
            st = self.status_max.numpy().copy()
        slot = STATUS_BAD["pose_delta"]
        bad_pose = bool(st[slot])
        st[slot] = 0
        count = self.fixed.check_status(st)
        fits = count <= self.fixed.capacity
        if not fits:
            log.info("%s: %d intersections > capacity %d; redoing with a larger capacity", self.name, count,
                     self.fixed.capacity)
            self.n_overflows += 1
            self._overflow_count = count
            self.fixed.set_capacity(capacity_for(count))
            self.invalidate()
        return HarnessStatus(count=int(st[STATUS_COUNT]), fits=fits, bad_pose=bad_pose)
