#!/usr/bin/env python
"""``lsw batch`` executors (issue 14) → JSON: the overhead per job of each executor (seconds beyond the
job's own run time) and the speed-up of 2 workers over 1.

Jobs: ``--scenes`` synthetic sequences (``--size``, ``--frames``; seeds 0, 1, ...) x ``--configs``
configurations of the ``synthetic`` preset (``mapping.iterations`` 10, 20, ...), each job
``lsw run`` + ``lsw eval`` (no refinement, no mesh; LPIPS on), exactly as ``lsw batch`` runs them.

Measured, each batch into a fresh folder (so nothing is skipped), ``--repeat`` times interleaved, each
figure from its fastest repeat:
  * ``local_1``: local executor, 1 worker; ``local_2``: 2 workers;
  * ``ray_1`` (if Ray is installed): Ray executor on a local instance with 1 CPU (``ray.init(num_cpus=1)``
    timed separately as ``ray_init_s``; the batch itself joins the running instance).
Per batch: wall time of ``run_batch`` (plan + jobs + table), the jobs' own time (``total_s`` in each
job.json: from the job's start in its worker — Warp init, dataset, SLAM, evaluation — to its record),
and overhead per job = (wall x workers - sum of the jobs' own times) / jobs (process start, imports,
scheduling, result transfer, table); also against ``in_process``: the same jobs run by run_job one
after the other in this (warm) process, so that fresh workers' Warp init and kernel-module loading count
as overhead too. Speed-up = wall(local_1) / wall(local_2).

    nice python scripts/bench_batch.py --out bench_results/batch_cpu.json
    python scripts/bench_batch.py --device cuda:0 --size small --frames 30 --out bench_results/batch_h100.json

On a GPU, ``--workers2`` 2 means two jobs sharing the one GPU (lsw batch's --workers is per GPU).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _batch(spec, out, **kw):
    from lsw.batch.driver import run_batch
    from lsw.batch.job import read_record
    from lsw.cli.run import default_preset
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    res = run_batch(spec, out, default_preset=default_preset, **kw)
    wall = time.perf_counter() - t0
    recs = [read_record(p) for p in sorted((out / "runs").iterdir())]
    own = [r["total_s"] for r in recs if r and r.get("status") == "ok"]
    return {"wall_s": wall, "jobs_ok": res.counts["ok"], "jobs_failed": res.counts["failed"],
            "job_own_s": own, "job_own_sum_s": sum(own),
            "job_slam_s": [r.get("run_s") for r in recs], "job_eval_s": [r.get("eval_s") for r in recs]}


def _in_process(spec, out, device):
    """The jobs' own time in one warm process: lsw.batch.job.run_job directly, after a warm-up job
    (Warp init, kernel modules loaded), no worker processes."""
    from lsw.batch.job import run_job
    from lsw.batch.spec import load_spec, plan_jobs
    from lsw.cli.run import default_preset
    if out.exists():
        shutil.rmtree(out)
    jobs = [j.to_dict() for j in plan_jobs(load_spec(spec), default_preset=default_preset)]
    dev = "cpu" if device == "cpu" else device
    run_job(jobs[0], out / "warmup", device=dev)
    own = []
    for j in jobs:
        t0 = time.perf_counter()
        rec = run_job(j, out / j["id"], device=dev)
        assert rec["status"] == "ok", rec
        own.append(time.perf_counter() - t0)
    return {"job_own_s": own, "job_own_sum_s": sum(own)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="tiny", choices=("tiny", "small", "bench"))
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--configs", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--repeat", type=int, default=2, help="interleaved repeats; each figure from the fastest")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one, removed)")
    ap.add_argument("--note", default="", help="appended to the JSON note")
    ap.add_argument("--out", default="bench_results/batch_cpu.json")
    args = ap.parse_args(argv)

    import warp as wp
    wp.config.quiet = True
    from lsw.io.synthetic import generate_sequence
    tmp = None
    work = Path(args.work) if args.work else Path(tmp := tempfile.mkdtemp(prefix="lsw_bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        names = []
        for s in range(args.scenes):
            d = work / f"scene{s}"
            if not d.is_dir():
                generate_sequence(d, size=args.size, seed=s, frames=args.frames)
            names.append(d.name)
        cfgs = "\n".join(f"  m{10 * (c + 1)}: {{set: {{mapping.iterations: {10 * (c + 1)}, run.plot: false}}}}"
                         for c in range(args.configs))
        device = args.device if args.device == "cpu" else f"[{args.device}]"
        spec = work / "spec.yaml"
        spec.write_text(f"datasets: [{', '.join(names)}]\nconfigs:\n{cfgs}\ndevice: {device}\n"
                        "eval: {refine_iterations: 0, mesh: false, report: false}\n")
        n = args.scenes * args.configs
        load0 = os.getloadavg()
        try:
            import ray
        except ImportError:
            ray = None
        ray = None if args.no_ray else ray
        runs = {"in_process": [], "local_1": [], "local_2": [], "ray_1": [], "ray_init_s": []}
        for rep in range(args.repeat):          # the measurements interleaved: A B C D A B C D ...
            runs["in_process"].append(_in_process(spec, work / "out_in_process", args.device))
            runs["local_1"].append(_batch(spec, work / "out_local_1", workers=1))
            runs["local_2"].append(_batch(spec, work / "out_local_2", workers=2))
            if ray is not None:
                t0 = time.perf_counter()
                env_old = os.environ.get("PYTHONPATH")
                from lsw.batch.local import _pythonpath
                os.environ["PYTHONPATH"] = _pythonpath()
                ray.init(num_cpus=1, num_gpus=0 if args.device == "cpu" else 1, include_dashboard=False,
                         log_to_driver=False)
                if env_old is None:
                    os.environ.pop("PYTHONPATH")
                else:
                    os.environ["PYTHONPATH"] = env_old
                runs["ray_init_s"].append(time.perf_counter() - t0)
                try:
                    runs["ray_1"].append(_batch(spec, work / "out_ray_1", executor="ray"))
                finally:
                    ray.shutdown()
        # each figure from its fastest repeat (the least disturbed by the other load on the machine)
        result = {k: min(v, key=lambda r: r.get("wall_s", r.get("job_own_sum_s"))) for k, v in runs.items()
                  if v and k != "ray_init_s"}
        result["all_repeats"] = runs
        if runs["ray_init_s"]:
            result["ray_init_s"] = min(runs["ray_init_s"])
            result["ray_version"] = ray.__version__
        load1 = os.getloadavg()
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    warm = result["in_process"]["job_own_sum_s"]
    for k, workers in (("local_1", 1), ("local_2", 2), ("ray_1", 1)):
        if k in result:
            r = result[k]
            r["overhead_per_job_s"] = (r["wall_s"] * workers - r["job_own_sum_s"]) / n
            r["overhead_per_job_vs_warm_in_process_s"] = (r["wall_s"] * workers - warm) / n
    r1, r2 = result["local_1"], result["local_2"]
    result["speedup_2_workers_over_1"] = r1["wall_s"] / r2["wall_s"]
    out = {"benchmark": "lsw batch executors", "device": args.device, "size": args.size, "frames": args.frames,
           "jobs": n, "scenes": args.scenes, "configs": args.configs, "cpu_count": os.cpu_count(),
           "platform": platform.platform(), "python": platform.python_version(),
           "load_average_1_5_15_before": load0, "load_average_1_5_15_after": load1,
           "command": "python scripts/bench_batch.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "note": ("overhead_per_job_s = (wall x workers - sum of the jobs' own total_s as each job.json records "
                    "it, from the start of the job in its worker) / jobs: process start and imports, scheduling, "
                    "result transfer, table; overhead_per_job_vs_warm_in_process_s uses instead the same jobs run "
                    "one after the other by run_job in one warm process (in_process), so it also counts Warp init "
                    "and kernel-module loading in each fresh worker. For local_2 both also hold the time the two "
                    "workers slow each other down. Thread settings differ: Ray runs each num_cpus=1 task with "
                    "OMP_NUM_THREADS=1 (its default) and reuses its worker process, so the jobs' own times under Ray "
                    "are shorter than in fresh local workers (cores / workers threads, Warp init and kernel-module "
                    "loading inside each job) and than in_process; the *_vs_warm_in_process_s figures mix that in. "
                    "The machine's 2 cores were shared "
                    "with other processes during the run (see the load averages), so the speed-up of 2 workers "
                    "is a shared-machine figure, not an idle-machine one. " + args.note).strip(),
           **result}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    summary = {k: round(v, 2) for k, v in [("local_1_wall_s", r1["wall_s"]), ("local_2_wall_s", r2["wall_s"]),
                                            ("speedup", result["speedup_2_workers_over_1"]),
                                            ("local_overhead_per_job_s", r1["overhead_per_job_s"])]}
    if "ray_1" in result:
        summary.update(ray_init_s=round(result["ray_init_s"], 2), ray_wall_s=round(result["ray_1"]["wall_s"], 2),
                       ray_overhead_per_job_s=round(result["ray_1"]["overhead_per_job_s"], 2))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
