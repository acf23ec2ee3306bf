"""``lsw batch SPEC.yaml --out DIR``: every (dataset, config, repeat) of SPEC as one ``lsw run`` +
``lsw eval`` job, on a local process pool or a Ray cluster, and the result table DIR/results.{csv,md,html};
``lsw batch --table DIR`` re-renders the table. The work is in lsw.batch (see lsw.batch.driver).
"""
from __future__ import annotations

import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "batch", help="run many datasets x configs (local pool or Ray) and write a result table",
        description="Run every (dataset, config, repeat) of SPEC.yaml as `lsw run` + `lsw eval` into "
                    "DIR/runs/<job>/ and write DIR/results.csv, results.md, results.html. Run again to "
                    "continue: finished jobs are skipped, failed / interrupted ones run again. Exit code 0 "
                    "when every job is ok, 1 when one failed, 130 when stopped by Ctrl-C.")
    p.add_argument("spec", metavar="SPEC.yaml", nargs="?", default=None,
                   help="datasets, configs (preset / set / grid), repeats, device, eval options")
    p.add_argument("--out", default=None, help="batch folder (created; reused to continue a batch)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: worker processes on this machine (default); ray: Ray tasks (pip install 'lsw[ray]')")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="parallel jobs: N CPU workers (device cpu, default 1) or N per GPU (default 1); with "
                        "ray and no --ray-address, the CPUs of the local Ray instance")
    p.add_argument("--ray-address", default=None, metavar="auto|HOST:PORT",
                   help="join a running Ray cluster (default: start a local one)")
    p.add_argument("--no-shared-fs", dest="return_files", action="store_true",
                   help="ray: the workers do not share DIR's file system; tasks return their outputs and "
                        "the driver writes them (no checkpoint resume)")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="each job saves its SLAM state every N frames (always on Ctrl-C); a job that "
                        "crashed or was stopped resumes from it on the next run")
    p.add_argument("--dry-run", action="store_true",
                   help="list the jobs (grid expanded, configs validated) and which are already done; run nothing")
    p.add_argument("--table", default=None, metavar="DIR", help="only re-render DIR's result table")
    p.set_defaults(func=run)


def _printer(stream):
    """on_event for run_batch: one line per finished job, and on a terminal a live summary line
    (lsw.io.console.LiveLine: log lines print above it)."""
    from lsw.io.console import LiveLine, write_line
    live = LiveLine(stream)

    def on_event(kind, prog, job, rec):
        if kind == "plan":
            live.show(prog.line(), final=not live.tty)
        elif kind == "done":
            st = rec.get("status", "failed")
            write_line(f"  {st:<11} {job['id']}" + (f": {rec['error']}" if rec.get("error") and st != "ok" else ""),
                       stream)
            live.show(prog.line(), final=not live.tty)
        elif kind in ("start", "tick") and live.tty:
            live.show(prog.line())
        elif kind == "end":
            if live.tty:
                live.show(prog.line(), final=True)
            live.close()
    return on_event


def _dry_run(args, default_preset) -> int:
    from pathlib import Path

    from lsw.batch.job import finished
    from lsw.batch.spec import load_spec, plan_jobs
    from lsw.batch.table import RUNS
    jobs = plan_jobs(load_spec(args.spec), default_preset=default_preset)
    width = max(len(j.id) for j in jobs)
    for j in jobs:
        d = j.to_dict()
        state = ("cannot run: " + j.error if j.error else
                 "done" if finished(d, Path(args.out) / RUNS / j.id) else "to run")
        preset = (j.config or {}).get("name", "?")
        print(f"  {j.id:<{width}}  preset {preset:<16} {state}")
    print(f"lsw batch: {len(jobs)} jobs (dry run, nothing started)")
    return 0


def run(args) -> int:
    from lsw.batch.table import write_tables
    if args.table is not None:
        if args.spec is not None or args.out is not None:
            raise ValueError("--table DIR re-renders a table; do not pass SPEC or --out with it")
        for p in write_tables(args.table):
            print(p)
        return 0
    if args.spec is None or args.out is None:
        raise ValueError("lsw batch needs SPEC.yaml and --out DIR (or --table DIR)")
    from lsw.batch.driver import run_batch
    from lsw.cli.run import default_preset
    if args.dry_run:
        return _dry_run(args, default_preset)
    res = run_batch(args.spec, args.out, executor=args.executor, workers=args.workers,
                    ray_address=args.ray_address, checkpoint_every=args.checkpoint_every,
                    return_files=args.return_files, default_preset=default_preset, on_event=_printer(sys.stderr))
    c = res.counts
    print(f"lsw batch: {res.jobs} jobs: {c['ok']} ok, {c['skipped']} already done, {c['failed']} failed"
          + (f", {c['interrupted']} interrupted" if c["interrupted"] else "")
          + (f", {c['pending']} not started" if c["pending"] else "") + f" -> {args.out}")
    for p in res.tables:
        print(f"  {p}")
    if res.interrupted:
        print("lsw batch: stopped; continue with the same command", file=sys.stderr)
        return 130
    return 1 if c["failed"] else 0
