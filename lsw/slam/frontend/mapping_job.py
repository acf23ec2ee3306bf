"""Running a keyframe update as stages, so that mapping can overlap tracking (``mapping.overlap``).

``Mapper.keyframe_stages`` is a generator: each ``yield`` hands back what the next stage waits for —
``None`` (nothing), a ``concurrent.futures.Future`` (host work in a worker thread: the expansion's NumPy /
SciPy sampling, which makes no Warp call) or a ``wp.Event`` recorded after device work it enqueued (a
chunk of update iterations) — and its ``return`` value is the result. ``drive`` runs such a generator to
the end at once (the synchronous mapper). ``MappingJob`` runs it piecewise from the frame loop, all on
the calling thread (Warp's current stream and graph capture are per device, not per thread, so every
Warp call stays on one thread):

* ``poll()`` resumes the generator while what it waits for is complete, without blocking: on CUDA one
  chunk of iterations is enqueued on the job's own stream and runs on the GPU while the frame loop
  tracks the next frames on the default stream; on the CPU a stage runs when polled (Warp runs CPU
  launches as they are made), only the worker thread's sampling overlaps tracking;
* ``wait()`` blocks until the result is there.

Every resume runs inside ``wp.ScopedStream(job stream)``, so the stages' launches, copies and host reads
are ordered on that stream; ``wait`` ends with a host read of the updated Gaussians (``keyframe_stages``
reads them to prune), so their device memory is complete before anything else uses them. The job does
not touch ``submap.gaussians``: the caller swaps the result in at a frame fixed in advance
(``lsw.slam.system``), which keeps runs independent of how fast the device is.
"""
from __future__ import annotations

import contextlib
from concurrent.futures import Future


def _ready(token) -> bool:
    if token is None:
        return True
    if isinstance(token, Future):
        return token.done()
    return bool(token.is_complete)            # wp.Event


def _block(token) -> None:
    if isinstance(token, Future):
        token.result()                        # an exception in the worker is raised by the stage itself
    elif token is not None:
        import warp as wp
        wp.synchronize_event(token)


def drive(stages):
    """Run a stage generator to its end at once; returns its return value. Device work is not waited for
    (the stages' own host reads order it on the stream, as in a plain loop); a worker's future is."""
    try:
        token = next(stages)
        while True:
            if isinstance(token, Future):
                token.result()
            token = stages.send(None)
    except StopIteration as stop:
        return stop.value


class MappingJob:
    """A stage generator run piecewise (see the module docstring). ``stream``: the ``wp.Stream`` its device
    work goes to (None: the device's current stream, e.g. on the CPU). The frame loop's cost of the update is
    timed by the caller (``lsw.slam.system`` counts it as the frame's mapping time)."""

    def __init__(self, stages, stream=None):
        self._stages = stages
        self._stream = stream
        self._token = None
        self._started = False
        self.done = False
        self.result = None

    def _scope(self):
        if self._stream is None:
            return contextlib.nullcontext()
        import warp as wp
        return wp.ScopedStream(self._stream)

    def _resume(self) -> None:
        with self._scope():
            try:
                self._token = next(self._stages) if not self._started else self._stages.send(None)
                self._started = True
            except StopIteration as stop:
                self.done, self.result, self._token = True, stop.value, None
            except BaseException:
                self.done = True
                raise

    def poll(self) -> bool:
        """Resume while what the next stage waits for is complete; never blocks on it. True when done."""
        while not self.done and (not self._started or _ready(self._token)):
            self._resume()
        return self.done

    def wait(self):
        """Run to the end (blocking); returns the generator's return value."""
        while not self.done:
            if self._started:
                _block(self._token)
            self._resume()
        return self.result
