"""The one frame loop over a dataset, used by ``SLAM.run`` and ``lsw run``.

    run = run_sequence(slam, dataset, checkpointer=RunCheckpointer(out, every=50), progress=bar_update)
    if run.interrupted: ...             # Ctrl-C / SIGTERM: stopped after a frame, state saved

Per frame: ``slam.step(frame)``, the frame's ground-truth pose appended to ``run.gts`` (after a frame that
started a submap, and every ``TRIM_EVERY`` frames, the host heap's free pages go back to the OS:
``lsw.io.host_memory``), ``progress(result)``,
then ``checkpointer.after_frame(...)`` (every N frames, and at once when a stop was asked). Ctrl-C and
SIGTERM are deferred to the end of the current frame (``InterruptGuard``: a second
one aborts at once); the loop then stops without finishing the last submap, so the run can be resumed
from the checkpoint. A signal during ``slam.finish()`` lets the run complete. Resuming:
``run_sequence(ck.slam, dataset, **resume_point(ck), checkpointer=...)`` continues a run saved by
``RunCheckpointer`` at the next frame, with the ground truth and wall time seen so far.
"""
from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

import warp as wp

from lsw.io.host_memory import TRIM_EVERY, release_free_heap
from lsw.slam.records import unstack_poses

log = logging.getLogger(__name__)


def frames_from(dataset, start: int = 0, device=None):
    """Iterate the frames of ``dataset`` whose position is >= ``start`` (positions 0..len-1), with the
    dataset's own skipping and logging of bad frames; positions before ``start`` are not decoded. From
    the start, a dataset's ``iter_prefetch`` (decoding the next frames in background threads) is used;
    with a CUDA ``device`` (the SLAM's) the colour of an unregistered sensor is registered on it, in this
    thread (on the CPU the loader threads register it)."""
    if start <= 0:
        prefetch = getattr(dataset, "iter_prefetch", None)
        on_gpu = device is not None and wp.get_device(device).is_cuda
        yield from (prefetch(device=device if on_gpu else None) if prefetch is not None else dataset)
        return
    iterate = getattr(dataset, "_iterate", None)
    if iterate is None:  # a plain iterable of Frames
        for frame in dataset:
            if frame.index >= start:
                yield frame
        return
    skipped = object()
    for frame in iterate(lambda i: skipped if i < start else dataset[i]):
        if frame is not skipped:
            yield frame


class InterruptGuard:
    """Defer Ctrl-C (SIGINT) and SIGTERM (e.g. a job scheduler's preemption) to a safe point: inside the
    ``with`` block the first signal only sets ``requested`` and ``signum`` (the loop checks it between
    frames, saves and stops); a second one raises KeyboardInterrupt at once. Outside the main thread
    (where signals cannot be caught) it does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.signum = None
        self._old = {}

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested, self.signum = True, signum
        log.warning("%s: finishing the current frame, then saving the state (again to abort)",
                    signal.Signals(signum).name)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                with contextlib.suppress(ValueError, OSError):
                    self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}
        return False



@dataclass
class SequenceRun:
    """What ``run_sequence`` did: ``gts`` the ground-truth c2w (or None) of every frame processed so far
    (those of a resumed run included), ``wall_s`` the wall time of the loop (plus the resumed run's),
    ``interrupted`` True when a signal stopped it before the end (``signum`` which one; the last
    submap is then not finished)."""
    gts: list = field(default_factory=list)
    wall_s: float = 0.0
    interrupted: bool = False
    signum: int | None = None


def resume_point(checkpoint) -> dict:
    """Keyword arguments of :func:`run_sequence` (start, gts, wall_s) that continue the run saved in
    ``checkpoint`` (an ``lsw.slam.checkpoint.Checkpoint`` written by ``RunCheckpointer``)."""
    extra = checkpoint.extra
    return {"start": int(extra["next_index"]), "gts": unstack_poses(extra["gts"]),
            "wall_s": float(extra.get("wall_s", 0.0))}


def run_sequence(slam, dataset, *, start: int = 0, gts: list | None = None, wall_s: float = 0.0,
                 checkpointer=None, progress=None) -> SequenceRun:
    """Step ``slam`` through the frames of ``dataset`` from position ``start`` and finish it (see the
    module doc). ``gts``: ground truth of the frames before ``start`` (a resumed run; the list is
    extended in place); ``wall_s``: their wall time; ``checkpointer``: an object with
    ``after_frame(slam, frame_index, gts, wall_s, stop=)`` (``lsw.slam.checkpoint.RunCheckpointer``);
    ``progress(result)``: called after every frame with its FrameResult."""
    run = SequenceRun(gts=[] if gts is None else gts, wall_s=float(wall_s))
    t0 = time.perf_counter()
    with InterruptGuard() as interrupt:
        for frame in frames_from(dataset, start, device=slam.device):
            result = slam.step(frame)
            run.gts.append(frame.c2w_gt)
            if result.new_submap or len(run.gts) % TRIM_EVERY == 0:
                release_free_heap()            # freed heap pages back to the OS (lsw.io.host_memory)
            if progress is not None:
                progress(result)
            if checkpointer is not None:
                checkpointer.after_frame(slam, frame.index, run.gts, wall_s + time.perf_counter() - t0,
                                         stop=interrupt.requested)
            if interrupt.requested:
                break
        run.interrupted = interrupt.requested   # a signal during finish() lets the run complete
        if not run.interrupted:
            slam.finish()
    run.wall_s = wall_s + time.perf_counter() - t0
    run.signum = interrupt.signum if run.interrupted else None
    return run
