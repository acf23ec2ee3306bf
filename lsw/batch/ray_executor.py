"""The Ray executor (optional extra ``lsw[ray]``): every job is one Ray task running the same job
function as the local pool (lsw.batch.job.run_job).

    records = run_ray(tasks, devices, address="auto")     # tasks: [(job dict, job folder)]

- Resources: a CPU job asks for ``num_cpus=1``; a GPU job (device cuda:N or all) for ``num_gpus=1``
  (``1 / workers`` with ``--workers N``: N jobs share a GPU) and runs on the GPU Ray assigns (cuda:0
  of the task's CUDA_VISIBLE_DEVICES). Ray places the tasks; there is no scheduler of ours.
- ``address``: ``auto`` or ``HOST:PORT`` joins a running cluster (lsw and the datasets must be at the
  same paths on every node); None starts a local instance (``ray.init(num_cpus=workers)`` on CPU).
- Outputs: by default each task writes into its job folder under OUT, which must then be on a file
  system every node shares. With ``return_files`` the task runs in a temporary folder on its node and
  returns the record and the job folder's files (each up to ``MAX_RETURNED_FILE`` bytes; not the
  checkpoint), and the driver writes them under OUT; such a job cannot resume a checkpoint.
- Fault isolation: ``max_retries=0``; a task whose worker dies (killed, Ray's out-of-memory monitor)
  is recorded as failed with Ray's one-line reason and the batch goes on. Ctrl-C / SIGTERM cancels
  the tasks (running ones get KeyboardInterrupt and save their checkpoint); twice forces it.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from lsw.batch.job import read_record, run_job, write_record
from lsw.batch.local import _pythonpath, _Stop

MAX_RETURNED_FILE = 64 * 2**20


def require_ray():
    """``import ray`` or a one-line error naming the extra."""
    try:
        import ray
    except ImportError:
        raise ValueError('--executor ray needs Ray: pip install "lsw[ray]"') from None
    return ray


def ray_task_body(job: dict, job_dir: str, device: str, checkpoint_every: int, return_files: bool) -> dict:
    """What one Ray task runs: {"record": job record} and, with ``return_files``, {"files": {relative
    path: bytes}, "left_out": [relative paths too large to return]}."""
    import warp as wp
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if not return_files:
        return {"record": run_job(job, job_dir, device=device, checkpoint_every=checkpoint_every)}
    tmp = Path(tempfile.mkdtemp(prefix="lsw_batch_"))
    try:
        work = tmp / job["id"]
        rec = run_job(job, work, device=device, checkpoint_every=checkpoint_every)
        files, left_out = {}, []
        for p in sorted(work.rglob("*")):
            if not p.is_file() or p.name == "checkpoint.pkl":
                continue
            rel = p.relative_to(work).as_posix()
            if p.stat().st_size > MAX_RETURNED_FILE:
                left_out.append(rel)
            else:
                files[rel] = p.read_bytes()
        return {"record": rec, "files": files, "left_out": left_out}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_returned(job_dir: Path, out: dict) -> dict:
    """Write the files a task returned into ``job_dir`` (atomically; only plain relative paths)."""
    from lsw.io.atomic import atomic_write_bytes
    root = job_dir.resolve()
    for rel, data in (out.get("files") or {}).items():
        target = (root / rel).resolve()
        if root not in target.parents or not isinstance(data, bytes):
            raise ValueError(f"task of {job_dir.name} returned a file outside its folder: {rel!r}")
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, data)
    rec = dict(out["record"])
    if out.get("left_out"):
        rec["files_left_on_worker"] = list(out["left_out"])
    write_record(job_dir, rec)
    return rec


def _error_line(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    text = " ".join(str(cause if cause is not None else exc).split())
    return f"{type(exc).__name__}: {text[:400]}"


def run_ray(tasks: list, devices: list, address: str | None = None, workers: int | None = None,
            checkpoint_every: int = 0, return_files: bool = False, on_start=None, on_done=None, on_tick=None,
            init_kwargs: dict | None = None) -> tuple[dict, bool]:
    """Run ``tasks`` as Ray tasks (see the module doc); returns ({job id: record}, interrupted).
    ``init_kwargs`` go to ``ray.init`` when this call starts Ray (tests: ``{"num_cpus": 2}``)."""
    ray = require_ray()
    gpu = devices != ["cpu"]
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    started = False
    if not ray.is_initialized():
        kw = dict(init_kwargs or {})
        kw.setdefault("log_to_driver", False)
        old_path = os.environ.get("PYTHONPATH")
        if address:
            kw["address"] = address
        else:
            os.environ["PYTHONPATH"] = _pythonpath()   # the local instance's workers import this lsw
            if not gpu and workers is not None:
                kw.setdefault("num_cpus", workers)
        try:
            ray.init(**kw)
        except ConnectionError as exc:
            raise ValueError(f"--ray-address {address}: {' '.join(str(exc).split())}") from None
        finally:
            if old_path is None:
                os.environ.pop("PYTHONPATH", None)
            else:
                os.environ["PYTHONPATH"] = old_path
        started = True
    try:
        opts = {"num_cpus": 1, "max_retries": 0}
        if gpu:   # a fresh worker process per GPU task (Ray's default, made explicit): Warp then sees the
            # GPU Ray assigned to this task as cuda:0
            opts.update(num_gpus=1.0 / (workers or 1), max_calls=1)
        remote = ray.remote(**opts)(ray_task_body)
        device = "cuda:0" if gpu else "cpu"
        resources = ray.cluster_resources()
        capacity = max(1, int(resources.get("GPU", 0) / opts["num_gpus"]) if gpu else int(resources.get("CPU", 1)))
        refs = {}
        for job, job_dir in tasks:
            job_dir = Path(job_dir).resolve()          # workers may run in another folder (or on another node)
            job_dir.mkdir(parents=True, exist_ok=True)
            refs[remote.remote(job, str(job_dir), device, int(checkpoint_every), bool(return_files))] = (job, job_dir)
        shown = set()
        results, cancelled = {}, 0
        with _Stop() as stop:
            while refs:
                for ref in list(refs)[:capacity]:      # Ray runs them in about submission order
                    if ref not in shown and on_start is not None:
                        shown.add(ref)
                        on_start(refs[ref][0], None)
                if stop.count > cancelled:
                    cancelled = stop.count
                    for ref in refs:
                        ray.cancel(ref, force=cancelled >= 2)
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
                for ref in ready:
                    job, job_dir = refs.pop(ref)
                    rec = _collect(ray, ref, job, job_dir, stop.count > 0)
                    if rec is None:        # cancelled before it started: still pending
                        continue
                    results[job["id"]] = rec
                    if on_done is not None:
                        on_done(job, rec)
                if on_tick is not None:
                    on_tick()
        return results, bool(stop.count)
    finally:
        if started:
            ray.shutdown()


def _collect(ray, ref, job: dict, job_dir: Path, stopping: bool) -> dict | None:
    try:
        out = ray.get(ref)
        return _write_returned(job_dir, out) if "files" in out else out["record"]
    except ray.exceptions.TaskCancelledError:
        rec = read_record(job_dir)
        if rec is None or rec.get("status") != "running" or rec.get("fingerprint") != job["fingerprint"]:
            return None
        rec.update(status="interrupted", error="cancelled (Ctrl-C)")
    except (ray.exceptions.RayError, ValueError) as exc:
        rec = dict(read_record(job_dir) or {})
        if rec.get("fingerprint") != job["fingerprint"]:
            rec = {}
        rec.update(status="interrupted" if stopping else "failed", error=_error_line(exc))
    rec.update({"id": job["id"], "dataset": job["dataset_name"], "dataset_path": job["dataset"],
                "config": job["config_name"], "repeat": job["repeat"], "fingerprint": job["fingerprint"],
                "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    write_record(job_dir, rec)
    return rec
