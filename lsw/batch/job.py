"""One batch job: what ``lsw run`` + ``lsw eval`` do, into the job's own folder, with its own log.

    record = run_job(job, job_dir, device="cpu")   # job: lsw.batch.spec.Job.to_dict(); never raises
                                                   # for a failing job: the record says "failed"

The job folder holds the run outputs (trajectory.txt, submaps/, metrics.json with its "eval" key,
config.yaml, report.html, mesh.ply, ...), ``log.txt`` (everything the job printed, Warp's own output
included) and ``job.json`` (the job record: status ok | failed | interrupted | running, its one-line
error, fingerprint, timings, peak memory). Stages, in order:

1. SLAM (lsw.slam.runner.run_sequence, lsw.eval.run_outputs.collect_metrics / write_outputs, as
   ``lsw run``), with ``lsw.slam.checkpoint.RunCheckpointer``: every ``checkpoint_every`` frames and on
   SIGINT / SIGTERM the state goes to ``checkpoint.pkl`` (so ``lsw run --resume JOB_DIR`` works too).
   A checkpoint of the same job (same fingerprint) left by a killed or interrupted run is resumed.
2. Evaluation (lsw.eval.run_eval.evaluate_run, lsw.eval.report.write_report, as ``lsw eval``). A job
   whose SLAM stage finished but whose evaluation did not repeats only the evaluation.

While it runs, the job holds the folder's run lock (lsw.io.run_lock, as ``lsw run``). A job is
finished when job.json says "ok" with the job's fingerprint and metrics.json has "eval"
(:func:`finished`).
"""
from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import socket
import sys
import time
import traceback
from pathlib import Path

log = logging.getLogger(__name__)

RECORD = "job.json"
LOG = "log.txt"


def read_record(job_dir) -> dict | None:
    """The job.json of a job folder, or None if absent or unreadable."""
    p = Path(job_dir) / RECORD
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return d if isinstance(d, dict) else None


def write_record(job_dir, record: dict) -> None:
    from lsw.io.atomic import atomic_write_text
    from lsw.eval.report import jsonable
    atomic_write_text(Path(job_dir) / RECORD, json.dumps(jsonable(record), indent=1))


def _has_eval(job_dir) -> bool:
    try:
        m = json.loads((Path(job_dir) / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(m, dict) and isinstance(m.get("eval"), dict)


def finished(job: dict, job_dir) -> bool:
    """Whether ``job_dir`` holds the finished, evaluated result of ``job`` (same fingerprint)."""
    rec = read_record(job_dir)
    return (rec is not None and rec.get("status") == "ok" and rec.get("fingerprint") == job["fingerprint"]
            and _has_eval(job_dir))


def one_line(exc: BaseException) -> str:
    """The one-line error of a job: the message (first line), with the type for unexpected errors."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, (ValueError, FileNotFoundError, PermissionError)):
        return text
    return f"{type(exc).__name__}: {text}"


def _utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@contextlib.contextmanager
def _output_to(path: Path):
    """Send stdout / stderr (file descriptors 1 and 2, so C-level output too) and the root logger to
    ``path`` (appended) for the block; restored afterwards."""
    sys.stdout.flush()
    sys.stderr.flush()
    f = open(path, "a", encoding="utf-8", buffering=1)
    saved = [os.dup(1), os.dup(2)]
    root = logging.getLogger()
    handler = logging.StreamHandler(f)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    old_handlers, old_level = root.handlers[:], root.level
    try:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        root.handlers = [handler]
        root.setLevel(logging.INFO)
        yield f
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        root.handlers, root.level = old_handlers, old_level
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        f.close()


def _reset_peak_rss() -> None:
    """Reset the process's peak resident set (Linux: /proc/self/clear_refs 5) so a reused worker
    (a Ray worker) reports each job's own peak."""
    with contextlib.suppress(OSError):
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")


def peak_host_mb() -> float | None:
    """Peak resident set of this process [MiB] (VmHWM; ru_maxrss where /proc is absent)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    with contextlib.suppress(Exception):
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return None


def _peak_device_mb(device: str) -> float | None:
    """High-water mark of Warp's memory pool on a CUDA device [MiB] (None on the CPU)."""
    if not str(device).startswith("cuda"):
        return None
    with contextlib.suppress(Exception):
        import warp as wp
        return wp.get_mempool_used_mem_high(device) / 2**20
    return None


def _slam_stage(job: dict, job_dir: Path, device: str, checkpoint_every: int, rec: dict) -> bool:
    """SLAM into ``job_dir`` (resuming a checkpoint of this job); returns False if interrupted."""
    from lsw.config import config_from_dict
    from lsw.eval.run_outputs import collect_metrics, write_outputs
    from lsw.io.color_camera import camera_record
    from lsw.io.datasets import open_dataset
    from lsw.slam.checkpoint import CHECKPOINT_NAME, RunCheckpointer, read_checkpoint
    from lsw.slam.runner import resume_point, run_sequence
    from lsw.slam.system import SLAM

    cfg = config_from_dict(job["config"], f"job {job['id']}")
    ds = open_dataset(job["dataset"], stride=job["stride"], max_frames=job["max_frames"], input=cfg.input)
    info = {"dataset": job["dataset"], "stride": job["stride"], "max_frames": job["max_frames"],
            "dataset_len": len(ds), "checkpoint_every": checkpoint_every, "batch_job": job["fingerprint"],
            "color_camera": camera_record(ds.color_camera)}
    slam, where = None, {}
    ck_path = job_dir / CHECKPOINT_NAME
    if ck_path.is_file():
        try:
            ck = read_checkpoint(ck_path, device=device)
            if (ck.extra.get("run") or {}).get("batch_job") != job["fingerprint"]:
                raise ValueError("it belongs to another configuration of this job")
            slam, where = ck.slam, resume_point(ck)
            rec["resumed_at_frame"] = where["start"]
            log.info("resuming %s at frame %d from %s", job["id"], where["start"], ck_path)
        except Exception as exc:  # a stale or unreadable checkpoint: start again
            log.warning("not resuming from %s (%s); starting from the first frame", ck_path, one_line(exc))
    if slam is None:
        with contextlib.suppress(FileNotFoundError):
            (job_dir / "metrics.json").unlink()   # no stale "eval" from an earlier, different run
        slam = SLAM(cfg, ds.intrinsics, device=device)
    (job_dir / "submaps").mkdir(exist_ok=True)
    ckpt = RunCheckpointer(job_dir, checkpoint_every, info)
    run = run_sequence(slam, ds, **where, checkpointer=ckpt)
    metrics = collect_metrics(slam, run.gts, run.wall_s, ds, cfg)
    write_outputs(job_dir, slam, run.gts, metrics, cfg)
    rec["run_s"] = run.wall_s
    if run.interrupted:
        rec["error"] = f"interrupted after {len(slam.results)} frames; state saved to {ckpt.path}"
        return False
    ckpt.remove()
    return True


def run_job(job: dict, job_dir, device: str = "cpu", checkpoint_every: int = 0, capture: bool = True) -> dict:
    """Run ``job`` (a ``Job.to_dict()``) on ``device`` into ``job_dir`` (see the module doc) and return
    its record (also in job_dir/job.json). ``capture``: send this process's output to job_dir/log.txt
    for the duration (a worker process whose output already goes there passes False).
    Failures (bad data, out of memory, any exception) give status "failed" with a one-line error;
    Ctrl-C / SIGTERM give "interrupted" (the state is checkpointed)."""
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    old = read_record(job_dir) or {}
    rec = {"id": job["id"], "dataset": job["dataset_name"], "dataset_path": job["dataset"],
           "config": job["config_name"], "repeat": job["repeat"], "fingerprint": job["fingerprint"],
           "device": device, "host": socket.gethostname(), "pid": os.getpid(), "status": "running",
           "error": None, "started_utc": _utc(), "attempt": int(old.get("attempt", 0)) + 1}
    slam_done = (old.get("fingerprint") == job["fingerprint"] and old.get("slam_done")
                 and (job_dir / "trajectory.txt").is_file() and (job_dir / "metrics.json").is_file())
    if slam_done:
        rec.update({k: old.get(k) for k in ("run_s", "resumed_at_frame", "peak_host_mb_slam") if k in old})
    write_record(job_dir, rec)
    _reset_peak_rss()
    t0 = time.perf_counter()
    ctx = _output_to(job_dir / LOG) if capture else contextlib.nullcontext()
    with ctx, contextlib.ExitStack() as held:
        print(f"=== lsw batch job {job['id']} (attempt {rec['attempt']}, {rec['started_utc']}, pid {os.getpid()} "
              f"on {rec['host']}, device {device})", flush=True)
        try:
            if job.get("error"):
                raise ValueError(job["error"])
            from lsw.io.run_lock import RunLock
            held.enter_context(RunLock(job_dir))    # as lsw run: not while another run writes the folder
            import warp as wp
            wp.config.quiet = True
            wp.init()
            if not slam_done:
                if not _slam_stage(job, job_dir, device, checkpoint_every, rec):
                    rec["status"] = "interrupted"
                    return _finish(job_dir, rec, t0, device)
                rec["slam_done"] = True
                rec["peak_host_mb_slam"] = peak_host_mb()
                write_record(job_dir, rec)
            else:
                log.info("SLAM outputs of this job are complete; running the evaluation only")
            t1 = time.perf_counter()
            from lsw.eval.run_eval import evaluate_run
            opts = {k: v for k, v in job["eval"].items() if k != "report"}
            ev, views = evaluate_run(job_dir, dataset=job["dataset"], device=device, **opts)
            if job["eval"].get("report", True):
                from lsw.eval.report import write_report
                write_report(job_dir, views=views)
            rec["eval_s"] = time.perf_counter() - t1
            rec["status"] = "ok"
        except KeyboardInterrupt as exc:
            rec["status"], rec["error"] = "interrupted", one_line(exc) if str(exc) else "interrupted"
        except Exception as exc:
            from lsw.slam.checkpoint import is_out_of_memory, out_of_memory_error
            if is_out_of_memory(exc):
                exc = out_of_memory_error(exc, device, job_dir / "checkpoint.pkl")
            else:
                traceback.print_exc()
            rec["status"], rec["error"] = "failed", one_line(exc)
        print(f"=== {rec['status']}" + (f": {rec['error']}" if rec["error"] else ""), flush=True)
    return _finish(job_dir, rec, t0, device)


def _finish(job_dir: Path, rec: dict, t0: float, device: str) -> dict:
    rec["total_s"] = time.perf_counter() - t0
    rec["finished_utc"] = _utc()
    rec["peak_host_mb"] = max(x for x in (peak_host_mb(), rec.get("peak_host_mb_slam"), 0.0) if x is not None)
    rec["peak_device_mb"] = _peak_device_mb(device)
    write_record(job_dir, rec)
    return rec
