"""Frames from a live source, as they arrive: :class:`FrameGrabber`.

A camera delivers frames at its own rate; SLAM takes them at its own. ``FrameGrabber(read_frame)``
calls the blocking ``read_frame() -> Frame | None`` (None: the source has ended) in a background
thread and keeps only the newest frame: one that SLAM has not taken before the next arrives is dropped
and counted (``dropped``), so SLAM always works on the latest view and never on a growing backlog.
With ``realtime=False`` (a recording played back, which waits for its reader) every frame is read in
the caller's thread and none is dropped.

Iterating yields Frames with consecutive ``index`` values (0, 1, ...: the frames SLAM received) until
the source ends, ``stop()`` is called (e.g. by a Ctrl-C handler) or the source raises (the error is
re-raised in the iterating thread).
"""
from __future__ import annotations

import threading
from dataclasses import replace


class FrameGrabber:
    """See the module doc. ``received`` / ``dropped`` / ``delivered``: counts of frames read from the
    source, dropped because a newer one arrived, and handed to the caller."""

    def __init__(self, read_frame, realtime: bool = True):
        self._read = read_frame
        self.realtime = bool(realtime)
        self.received = self.dropped = self.delivered = 0
        self._cond = threading.Condition()
        self._latest = None
        self._ended = False
        self._error = None
        self._stop = threading.Event()
        self._thread = None

    def stop(self) -> None:
        """End the iteration after the frame in progress (safe from a signal handler)."""
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def _pump(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._read()
                with self._cond:
                    if frame is None:
                        self._ended = True
                    else:
                        self.received += 1
                        if self._latest is not None:
                            self.dropped += 1
                        self._latest = frame
                    self._cond.notify_all()
                if frame is None:
                    return
        except BaseException as exc:   # handed to the iterating thread
            with self._cond:
                self._error, self._ended = exc, True
                self._cond.notify_all()

    def _take(self):
        with self._cond:
            while self._latest is None and not self._ended and not self._stop.is_set():
                self._cond.wait(timeout=0.1)
            if self._error is not None:
                raise self._error
            frame, self._latest = self._latest, None
            return frame

    def __iter__(self):
        if not self.realtime:
            while not self._stop.is_set():
                frame = self._read()
                if frame is None:
                    return
                self.received += 1
                yield self._deliver(frame)
            return
        self._thread = threading.Thread(target=self._pump, name="lsw-camera", daemon=True)
        self._thread.start()
        while not self._stop.is_set():
            frame = self._take()
            if frame is None:
                return
            yield self._deliver(frame)

    def _deliver(self, frame):
        frame = replace(frame, index=self.delivered)
        self.delivered += 1
        return frame

    def close(self) -> None:
        self.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def stats(self) -> dict:
        return {"received": self.received, "processed": self.delivered, "dropped": self.dropped,
                "realtime": self.realtime}
