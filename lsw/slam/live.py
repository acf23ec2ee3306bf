"""SLAM on a live frame source: frames pushed through ``SLAM.step`` as they arrive, and Ctrl-C ends the
run (not an interruption to resume: the run is finished and every output written).

    grabber = FrameGrabber(camera.read, realtime=camera.realtime)    # lsw.io.live: drops stale frames
    run = run_live(slam, grabber, progress=bar_update)
    run.gts, run.wall_s, run.stopped_by_user, grabber.stats()

The first Ctrl-C (or SIGTERM) stops the source after the frame in progress, then ``slam.finish()`` closes
the last submap; a second one aborts at once (KeyboardInterrupt). Outside the main thread no handler
is installed (stop the source with ``grabber.stop()``).
"""
from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

from lsw.io.host_memory import TRIM_EVERY, release_free_heap

log = logging.getLogger(__name__)


@dataclass
class LiveRun:
    """What :func:`run_live` did: the frames' ground truth (None for a camera), wall time, and whether
    the user stopped it (else the source ended)."""
    gts: list = field(default_factory=list)
    wall_s: float = 0.0
    stopped_by_user: bool = False


@contextlib.contextmanager
def _stop_on_signal(grabber):
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}

    def handler(signum, frame):
        if grabber.stopped:
            raise KeyboardInterrupt
        log.warning("%s: ending the run after the current frame (again to abort)", signal.Signals(signum).name)
        grabber.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):
            old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def run_live(slam, grabber, progress=None) -> LiveRun:
    """Step ``slam`` through the frames ``grabber`` (an lsw.io.live.FrameGrabber) yields until the source
    ends or the user stops it, then finish the map. ``progress(result)`` after every frame."""
    run = LiveRun()
    t0 = time.perf_counter()
    with _stop_on_signal(grabber):
        try:
            for frame in grabber:
                result = slam.step(frame)
                run.gts.append(frame.c2w_gt)
                if result.new_submap or len(run.gts) % TRIM_EVERY == 0:
                    release_free_heap()
                if progress is not None:
                    progress(result)
        finally:
            run.stopped_by_user = grabber.stopped
            grabber.close()
        if run.gts:
            slam.finish()
    run.wall_s = time.perf_counter() - t0
    return run
