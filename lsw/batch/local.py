"""The local executor: a pool of worker processes, one job per process, each pinned to its device.

    pool = LocalPool(worker_slots(["cpu"], workers=2))
    records = pool.run([(job, job_dir), ...], on_start=..., on_done=...)

Each job runs in a fresh ``python -m lsw.batch.worker`` process (its own session, stdout / stderr to
the job's log.txt), so a crash, an out-of-memory kill or a hung job's kill affects that job only: the
pool records "worker process killed by SIGKILL ..." from the exit status and starts the next job.
GPU slots see one device each (``CUDA_VISIBLE_DEVICES``, the job runs on cuda:0); CPU slots cap the
BLAS/OpenMP threads of each worker at cores / workers.

Ctrl-C or SIGTERM of the batch: no new jobs start; the signal is passed once to every running worker,
which finishes its current frame, saves its checkpoint and exits ("interrupted"); a second one is
passed on too (the workers stop at once); a third kills them.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from lsw.batch.job import LOG, read_record, write_record

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class Slot:
    """One worker slot: the device string the job gets, the environment it runs with, a label."""
    device: str
    env: dict = field(default_factory=dict)
    label: str = "cpu"


def visible_gpus() -> list:
    """Physical ids of the visible CUDA devices (honouring CUDA_VISIBLE_DEVICES), via Warp."""
    import warp as wp
    wp.config.quiet = True
    wp.init()
    n = wp.get_cuda_device_count()
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    ids = [s.strip() for s in env.split(",") if s.strip()] if env else [str(i) for i in range(n)]
    return ids[:n]


def worker_slots(devices: list, workers: int | None = None) -> list:
    """Slots for ``devices`` (["cpu"], ["all"] or ["cuda:N", ...]): ``workers`` CPU workers (default 1),
    or ``workers`` per GPU (default 1), each GPU worker pinned to its device."""
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    per = workers or 1
    if devices == ["cpu"]:
        threads = str(max(1, (os.cpu_count() or 1) // per))
        env = {v: os.environ.get(v, threads) for v in _THREAD_VARS}
        return [Slot("cpu", env, f"cpu#{i}") for i in range(per)]
    ids = visible_gpus()
    if devices == ["all"]:
        if not ids:
            raise ValueError("device all: no CUDA device is visible")
        chosen = ids
    else:
        chosen = []
        for d in devices:
            k = int(d.split(":")[1])
            if k >= len(ids):
                raise ValueError(f"device {d}: only {len(ids)} CUDA device(s) visible")
            chosen.append(ids[k])
    return [Slot("cuda:0", {"CUDA_VISIBLE_DEVICES": g}, f"gpu{g}#{i}") for g in chosen for i in range(per)]


def _pythonpath() -> str:
    """PYTHONPATH for a worker: the folder holding this lsw first (also when lsw is not installed)."""
    root = str(Path(__file__).resolve().parents[2])
    old = os.environ.get("PYTHONPATH")
    return root if not old else root + os.pathsep + old


def died_error(returncode: int, log_path) -> str:
    """One line for a worker that ended without writing its result."""
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        hint = " (out of memory? the kernel's OOM killer sends SIGKILL)" if -returncode == signal.SIGKILL else ""
        return f"worker process killed by {name}{hint}; see {log_path}"
    return f"worker process exited with code {returncode} before writing its result; see {log_path}"


class _Stop:
    """Counts SIGINT / SIGTERM received by the batch while the pool runs (main thread only)."""

    def __init__(self):
        self.count, self.signum, self._old = 0, signal.SIGINT, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(ValueError, OSError):
                    self._old[s] = signal.signal(s, self._handler)
        return self

    def _handler(self, signum, frame):
        self.count += 1
        self.signum = signum

    def __exit__(self, *exc):
        for s, old in self._old.items():
            signal.signal(s, old)
        return False


class LocalPool:
    """Run jobs in worker processes on ``slots`` (see the module doc). ``worker_argv``: the command of
    a worker before its arguments (default ``python -m lsw.batch.worker``)."""

    def __init__(self, slots: list, worker_argv: list | None = None, checkpoint_every: int = 0,
                 poll_s: float = 0.2):
        if not slots:
            raise ValueError("LocalPool: no worker slots")
        self.slots = list(slots)
        self.worker_argv = list(worker_argv or [sys.executable, "-m", "lsw.batch.worker"])
        self.checkpoint_every = int(checkpoint_every)
        self.poll_s = poll_s
        self.interrupted = False

    def _start(self, job: dict, job_dir: Path, slot: Slot):
        job_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.update(slot.env)
        env["PYTHONPATH"] = _pythonpath()
        env.setdefault("PYTHONUNBUFFERED", "1")
        with open(job_dir / LOG, "a", encoding="utf-8") as logf:
            proc = subprocess.Popen(self.worker_argv + [str(job_dir), slot.device, str(self.checkpoint_every)],
                                    stdin=subprocess.PIPE, stdout=logf, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True)
        with contextlib.suppress(BrokenPipeError):
            proc.stdin.write(json.dumps(job).encode())
            proc.stdin.close()
        return proc

    def _collect(self, job: dict, job_dir: Path, proc, stop: _Stop) -> dict:
        rec = read_record(job_dir)
        if rec is not None and rec.get("pid") == proc.pid and rec.get("status") in ("ok", "failed", "interrupted"):
            return rec
        rec = dict(rec or {}) if (rec or {}).get("pid") == proc.pid else {}
        rec.update({"id": job["id"], "dataset": job["dataset_name"], "dataset_path": job["dataset"],
                    "config": job["config_name"], "repeat": job["repeat"], "fingerprint": job["fingerprint"],
                    "pid": proc.pid})
        if stop.count:
            rec.update(status="interrupted", error=f"stopped ({died_error(proc.returncode, job_dir / LOG)})")
        else:
            rec.update(status="failed", error=died_error(proc.returncode, job_dir / LOG))
        write_record(job_dir, rec)
        return rec

    def run(self, tasks: list, on_start=None, on_done=None, on_tick=None) -> dict:
        """Run ``tasks`` ([(job dict, job folder)]) and return {job id: record}. ``on_start(job, slot)``,
        ``on_done(job, record)`` and ``on_tick()`` (every poll) are called from this thread. After Ctrl-C / SIGTERM the jobs not started are left out and ``interrupted`` is set."""
        pending = list(tasks)
        free = list(range(len(self.slots)))
        running = {}   # slot index -> (proc, job, job_dir)
        results = {}
        forwarded = 0
        with _Stop() as stop:
            while pending or running:
                while pending and free and not stop.count:
                    i = free.pop(0)
                    job, job_dir = pending.pop(0)
                    running[i] = (self._start(job, Path(job_dir), self.slots[i]), job, Path(job_dir))
                    if on_start is not None:
                        on_start(job, self.slots[i])
                if stop.count > forwarded:
                    forwarded = stop.count
                    for proc, _, _ in running.values():
                        sig = stop.signum if forwarded <= 2 else signal.SIGKILL
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(proc.pid, sig)
                if stop.count and not running:
                    break
                time.sleep(self.poll_s)
                for i in [i for i, (p, _, _) in running.items() if p.poll() is not None]:
                    proc, job, job_dir = running.pop(i)
                    free.append(i)
                    results[job["id"]] = rec = self._collect(job, job_dir, proc, stop)
                    if on_done is not None:
                        on_done(job, rec)
                if on_tick is not None:
                    on_tick()
        self.interrupted = bool(stop.count)
        return results
