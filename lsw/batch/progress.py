"""Live progress of a batch: counts, elapsed time and ETA, as one line for a person.

    p = Progress(total=8, skipped=2, slots=2)
    p.started("scene_a__fast"); p.finished("scene_a__fast", "ok", 41.0)
    p.line()   # "batch: 3/8 done (2 skipped), 0 failed, 1 running | elapsed 0:00:41 | ETA 0:01:22"
"""
from __future__ import annotations

import time


def hms(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    s = int(round(max(0.0, seconds)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    """Jobs done / failed / running of a batch and an ETA from the mean duration of the jobs run in
    this session (the remaining work spread over ``slots`` parallel workers)."""

    def __init__(self, total: int, skipped: int = 0, slots: int = 1, clock=time.monotonic):
        self.total, self.skipped, self.slots, self.clock = total, skipped, max(1, slots), clock
        self.t0 = clock()
        self.done = skipped
        self.failed = 0
        self.interrupted = 0
        self.running: dict = {}     # job id -> start time
        self.durations: list = []

    def started(self, job_id: str) -> None:
        self.running[job_id] = self.clock()

    def finished(self, job_id: str, status: str, seconds: float | None = None) -> None:
        t = self.running.pop(job_id, None)
        if seconds is None and t is not None:
            seconds = self.clock() - t
        if status == "ok":
            self.done += 1
        elif status == "interrupted":
            self.interrupted += 1
        else:
            self.failed += 1
        if status == "ok" and seconds is not None:
            self.durations.append(seconds)

    def eta(self) -> float | None:
        """Seconds until every job is done, or None before the first finished job."""
        pending = self.total - self.done - self.failed - self.interrupted - len(self.running)
        if not self.durations:
            return None if (pending or self.running) else 0.0
        mean = sum(self.durations) / len(self.durations)
        now = self.clock()
        left = pending * mean + sum(max(mean - (now - t), 0.0) for t in self.running.values())
        return left / self.slots

    def line(self) -> str:
        done = f"{self.done}/{self.total} done" + (f" ({self.skipped} skipped)" if self.skipped else "")
        parts = [done, f"{self.failed} failed", f"{len(self.running)} running"]
        if self.interrupted:
            parts.append(f"{self.interrupted} interrupted")
        return (f"batch: {', '.join(parts)} | elapsed {hms(self.clock() - self.t0)} | ETA {hms(self.eta())}")
