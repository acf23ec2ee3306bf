"""Run a batch SPEC into OUT: plan, skip what is finished, run the rest on an executor, write the table.

    result = run_batch("suite.yaml", "out/", executor="local", workers=2)
    result.counts      # {"ok": 6, "failed": 1, "skipped": 4, ...}; result.tables: the written paths

OUT layout: ``batch.json`` (the plan: every job with its resolved config and fingerprint),
``runs/<dataset>__<config>[__r<k>]/`` (one folder per job: lsw run + lsw eval outputs, log.txt,
job.json), ``results.csv|md|html``. Running the same command again continues: finished jobs (same
fingerprint, evaluated) are skipped, failed and interrupted ones run again (an interrupted one from its
checkpoint). Only one ``lsw batch`` at a time may use OUT (a lock file, ``.batch.lock``).
"""
from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from lsw.batch.job import finished, read_record, write_record
from lsw.batch.progress import Progress
from lsw.batch.spec import load_spec, plan_jobs
from lsw.batch.table import PLAN, RUNS, write_tables

EXECUTORS = ("local", "ray")
log = logging.getLogger(__name__)


@dataclass
class BatchResult:
    counts: dict = field(default_factory=dict)   # status -> number of jobs (this session's view)
    records: dict = field(default_factory=dict)  # job id -> record of the jobs run now
    tables: list = field(default_factory=list)
    interrupted: bool = False
    jobs: int = 0


@contextlib.contextmanager
def _lock(out: Path):
    """Exclusive use of OUT by this process (fcntl lock on OUT/.batch.lock; released on exit or death)."""
    import fcntl
    f = open(out / ".batch.lock", "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        who = f.read().strip()
        f.close()
        raise ValueError(f"--out {out}: in use by another lsw batch{f' ({who})' if who else ''}") from None
    try:
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}")
        f.flush()
        yield
    finally:
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        f.close()


def _write_plan(out: Path, spec_path, jobs: list) -> None:
    from lsw.io.atomic import atomic_write_text
    import lsw
    plan = {"spec": str(Path(spec_path).resolve()), "lsw_version": lsw.__version__,
            "written_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "jobs": [j.to_dict() for j in jobs]}
    atomic_write_text(out / PLAN, json.dumps(plan, indent=1))


def _record_unrunnable(job: dict, job_dir: Path) -> dict:
    """A job whose dataset is missing / unreadable: failed at once, without a worker."""
    job_dir.mkdir(parents=True, exist_ok=True)
    rec = {"id": job["id"], "dataset": job["dataset_name"], "dataset_path": job["dataset"],
           "config": job["config_name"], "repeat": job["repeat"], "fingerprint": job["fingerprint"],
           "status": "failed", "error": job["error"], "attempt": int((read_record(job_dir) or {}).get("attempt", 0)) + 1}
    write_record(job_dir, rec)
    return rec


def run_batch(spec_path, out, executor: str = "local", workers: int | None = None, ray_address: str | None = None,
              checkpoint_every: int = 0, return_files: bool = False, default_preset=None, on_event=None,
              ray_init: dict | None = None, worker_argv: list | None = None) -> BatchResult:
    """Run the batch (see the module doc). ``on_event(kind, progress, job, record)`` with kind "plan",
    "start", "done", "tick" or "end" (the CLI prints from it). ``default_preset``: the ``lsw run`` rule
    for datasets without a preset. ``ray_init``: keyword arguments of a local ``ray.init``;
    ``worker_argv``: the local worker command (tests). Raises ValueError for a bad SPEC or option."""
    if executor not in EXECUTORS:
        raise ValueError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise ValueError(f"--checkpoint-every must be an integer >= 0, got {checkpoint_every!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if executor == "local" and (ray_address or return_files):
        raise ValueError("--ray-address / --no-shared-fs need --executor ray")
    if executor == "ray":
        from lsw.batch.ray_executor import require_ray
        require_ray()
    spec = load_spec(spec_path)
    jobs = plan_jobs(spec, default_preset=default_preset)      # every config validated before any job
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    (out / RUNS).mkdir(parents=True, exist_ok=True)
    emit = on_event or (lambda *a: None)
    result = BatchResult(jobs=len(jobs))
    with _lock(out):
        _write_plan(out, spec_path, jobs)
        todo, skipped = [], 0
        for j in jobs:
            d = j.to_dict()
            job_dir = out / RUNS / j.id
            if j.error is None and finished(d, job_dir):
                skipped += 1
                continue
            old = read_record(job_dir)
            if old is not None and old.get("fingerprint") not in (None, d["fingerprint"]):
                log.warning("%s: its folder holds a run of a different dataset / config / eval options; "
                            "running the job again over it", j.id)
            todo.append((d, job_dir))
        slots = None
        if executor == "local":
            from lsw.batch.local import LocalPool, worker_slots
            slots = worker_slots(spec.devices, workers) if any(d["error"] is None for d, _ in todo) else []
            n_slots = max(1, len(slots))
        else:
            n_slots = workers or 1
        prog = Progress(len(jobs), skipped=skipped, slots=n_slots)
        emit("plan", prog, None, None)

        def on_start(job, slot):
            prog.started(job["id"])
            emit("start", prog, job, None)

        def on_done(job, rec):
            prog.finished(job["id"], rec.get("status", "failed"), rec.get("total_s"))
            result.records[job["id"]] = rec
            emit("done", prog, job, rec)

        runnable = []
        for d, job_dir in todo:
            if d["error"] is not None:
                on_done(d, _record_unrunnable(d, job_dir))
            else:
                runnable.append((d, job_dir))
        try:
            if runnable and executor == "local":
                pool = LocalPool(slots, worker_argv=worker_argv, checkpoint_every=checkpoint_every)
                pool.run(runnable, on_start=on_start, on_done=on_done, on_tick=lambda: emit("tick", prog, None, None))
                result.interrupted = pool.interrupted
            elif runnable:
                from lsw.batch.ray_executor import run_ray
                _, result.interrupted = run_ray(runnable, spec.devices, address=ray_address, workers=workers,
                                                checkpoint_every=checkpoint_every, return_files=return_files,
                                                on_start=on_start, on_done=on_done,
                                                on_tick=lambda: emit("tick", prog, None, None), init_kwargs=ray_init)
        finally:
            result.tables = write_tables(out)
        statuses = [r.get("status") for r in result.records.values()]
        result.counts = {"ok": statuses.count("ok"), "failed": statuses.count("failed"),
                         "interrupted": statuses.count("interrupted"), "skipped": skipped,
                         "pending": len(jobs) - skipped - len(statuses)}
        emit("end", prog, None, None)
    return result
