#!/usr/bin/env python
"""Benchmark of the paper's evaluation protocol (issue 16) → JSON: ``lsw eval`` on a run of the synthetic
bench scene (640×480, 600 frames): the refined global map's PSNR against the run's own per-submap
keyframe PSNR, SSIM / LPIPS on every frame, the all-view evaluation time (render + PSNR + SSIM + LPIPS
of every frame, image loading excluded), the refinement time at ``--iterations`` (default 30000) and the
peak device memory (Warp's mempool high-water mark; this process does nothing else on the device).

    python scripts/bench_eval.py --device cuda:0 --out bench_results/eval_bench_h100.json
    python scripts/bench_eval.py --device cpu --size tiny --iterations 50 --mesh-views 3 --voxel-size 0.03 \\
        --out /tmp/eval_tiny.json                  # smoke test

Steps: the scene is generated into ``--work`` (``lsw synth --size SIZE``) when missing; the run is made
with ``lsw run SCENE --out WORK/run_SIZE`` (``--config``, ``--run-set``) unless ``--run-dir`` names one;
both in child processes, as a user types them. Then ``evaluate_run`` in this process (a fresh copy of
the run folder, so the run stays reusable). Targets (issue 16): refined PSNR ≥ keyframe PSNR, all-view
evaluation of 600 frames ≤ 120 s, refinement at 30K iterations ≤ 300 s (H100); the JSON records each
measured value next to its target and whether it is met (the time targets scaled to 600 frames /
30000 iterations when the run has other counts, marked "scaled").
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"all_view_eval_s_600": 120.0, "refine_s_30k": 300.0}


def _log(msg: str) -> None:
    print(f"[bench_eval] {msg}", file=sys.stderr, flush=True)


def _lsw(*args) -> None:
    cmd = [sys.executable, "-m", "lsw", *map(str, args)]
    _log(" ".join(cmd[2:]))
    subprocess.run(cmd, check=True, cwd=ROOT)


def prepare(args) -> tuple[Path, Path]:
    """(scene folder, run folder), made when missing."""
    work = Path(args.work)
    scene = Path(args.scene) if args.scene else work / f"scene_{args.size}"
    if not (scene / "scene.yaml").is_file():
        _lsw("synth", scene, "--size", args.size, "--device", args.device, *(["--overwrite"] if scene.exists() else []))
    run = Path(args.run_dir) if args.run_dir else work / f"run_{args.size}"
    if not (run / "metrics.json").is_file():
        extra = [a for s in args.run_set for a in ("--set", s)]
        _lsw("run", scene, "--out", run, "--device", args.device, "--no-progress", "--overwrite",
             *(["--config", args.config] if args.config else []), *extra)
    return scene, run


def time_metrics_alone(run_dir: Path, scene: Path, device: str, lpips: bool = True) -> dict:
    """Render + PSNR + SSIM + LPIPS of every frame from RUN_DIR/global_map.ply, the images already in host
    memory, after a 2-view warm-up (kernel compilation): the issue's "metrics alone" time."""
    import numpy as np
    import warp as wp

    from lsw.config import load_config
    from lsw.eval.global_map import to_device
    from lsw.eval.metrics import associate
    from lsw.eval.views import preprocess, render_metrics
    from lsw.io.datasets import open_dataset
    from lsw.io.ply import read_gaussians_ply
    from lsw.io.trajectory import read_tum_trajectory
    cfg = load_config(run_dir / "config.yaml")
    ds = open_dataset(scene)
    ts, est = read_tum_trajectory(run_dir / "trajectory.txt")
    ia, ib = associate(ts, ds.timestamps, max_dt=1e-3)
    f = int(cfg.run.downscale)
    intr = ds.intrinsics if f == 1 else ds.intrinsics.scaled(1.0 / f)
    views = [(int(a), *preprocess(ds[int(b)], cfg), est[int(a)]) for a, b in zip(ia, ib)]
    g = to_device(read_gaussians_ply(run_dir / "global_map.ply"), device)
    render_metrics(g, intr, views[:2], device, lpips=lpips)
    dev = wp.get_device(device)
    if dev.is_cuda:
        wp.synchronize_device(dev)
    t0 = time.perf_counter()
    rows, _, t = render_metrics(g, intr, views, device, lpips=lpips)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "views": len(rows), "per_view_ms": 1000.0 * seconds / max(len(rows), 1),
            "psnr": float(np.mean([r["psnr"] for r in rows])), "render_and_metrics_s": t["metrics"]}


def bench(args) -> dict:
    import warp as wp

    from lsw.eval.run_eval import evaluate_run
    scene, run = prepare(args)
    wp.config.quiet = True
    wp.init()
    dev = wp.get_device(args.device)
    metrics = json.loads((run / "metrics.json").read_text())
    work_copy = Path(args.work) / f"eval_{args.size}"
    shutil.rmtree(work_copy, ignore_errors=True)
    shutil.copytree(run, work_copy, ignore=shutil.ignore_patterns("eval.*", "global_map.ply", "mesh.ply"))
    t0 = time.perf_counter()
    ev, _ = evaluate_run(work_copy, dataset=scene, device=args.device, refine_iterations=args.iterations,
                         voxel_size=args.voxel_size, mesh=not args.no_mesh, mesh_views=args.mesh_views,
                         mesh_points=args.mesh_points, lpips=not args.no_lpips, progress=args.progress or sys.stderr.isatty())
    total = time.perf_counter() - t0
    metrics_alone = time_metrics_alone(work_copy, scene, args.device, lpips=not args.no_lpips)
    rg, ref, tm = ev.get("render_global") or {}, ev.get("refine") or {}, ev.get("timing") or {}
    n_views = int(rg.get("n") or 0)
    res = metrics.get("resolution")
    kf_psnr = (metrics.get("keyframe_render") or {}).get("psnr")
    eval_s = metrics_alone["seconds"]
    refine_s = ref.get("seconds")
    out = {
        "what": "lsw eval: refined global map (3DGS recipe) and all-view PSNR/SSIM/LPIPS (issue 16)",
        "device": str(dev), "device_name": getattr(dev, "name", str(dev)),
        "warp_version": wp.config.version, "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]) if args.record_argv else None,
        "scene": str(scene), "size": args.size, "run_dir": str(run), "frames": metrics.get("frames"),
        "resolution": res, "run_preset": metrics.get("config"),
        "run_keyframe_psnr_per_submap": kf_psnr,
        "refined_psnr": rg.get("psnr"), "refined_ssim": rg.get("ssim"), "refined_lpips": rg.get("lpips"),
        "refined_depth_l1_m": rg.get("depth_l1"), "views_evaluated": n_views,
        "all_view_eval_s": eval_s, "all_view_eval": metrics_alone,
        "all_view_eval_in_lsw_eval_s": tm.get("render_global"), "all_view_image_load_s": tm.get("render_global_load"),
        "refine_iterations": ref.get("iterations"), "refine_s": refine_s,
        "refine_ms_per_iteration": (1000.0 * refine_s / ref["iterations"] if refine_s and ref.get("iterations")
                                    else None),
        "gaussians_initial": ref.get("gaussians_initial"), "gaussians_final": ref.get("gaussians_final"),
        "peak_device_bytes": ref.get("peak_device_bytes"),
        "peak_device_bytes_eval": int(wp.get_mempool_used_mem_high(dev)) if dev.is_cuda else None,
        "ate_rmse_m": ((ev.get("trajectory") or {}).get("ate") or {}).get("rmse"),
        "mesh": ev.get("mesh"), "reconstruction": {k: v for k, v in (ev.get("reconstruction") or {}).items()
                                                  if not isinstance(v, (list, dict))},
        "timing": tm, "evaluate_run_s": total,
    }
    eval_600 = eval_s * 600.0 / n_views if eval_s is not None and n_views else None
    ref_30k = refine_s * 30000.0 / ref["iterations"] if refine_s and ref.get("iterations") else None
    out["targets"] = {
        "refined_psnr_ge_keyframe_psnr": {"value": rg.get("psnr"), "target": kf_psnr,
                                          "met": None if rg.get("psnr") is None or kf_psnr is None
                                          else bool(rg["psnr"] >= kf_psnr)},
        "all_view_eval_s_600": {"value": eval_600, "target": TARGETS["all_view_eval_s_600"],
                                "scaled": n_views != 600, "met": None if eval_600 is None
                                else bool(eval_600 <= TARGETS["all_view_eval_s_600"])},
        "refine_s_30k": {"value": ref_30k, "target": TARGETS["refine_s_30k"], "scaled": ref.get("iterations") != 30000,
                         "met": None if ref_30k is None else bool(ref_30k <= TARGETS["refine_s_30k"])},
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", help="Warp device (cuda:0 for the targets)")
    ap.add_argument("--size", default="bench", choices=("tiny", "small", "bench"), help="synthetic scene size")
    ap.add_argument("--scene", default=None, help="an existing `lsw synth` folder (default WORK/scene_SIZE)")
    ap.add_argument("--run-dir", default=None, help="an existing `lsw run` folder of the scene (default: made)")
    ap.add_argument("--config", default=None, help="preset of the run (default: lsw run's choice)")
    ap.add_argument("--run-set", action="append", default=[], metavar="KEY=VALUE", help="override for the run")
    ap.add_argument("--iterations", type=int, default=30000, help="refinement iterations (default 30000)")
    ap.add_argument("--voxel-size", type=float, default=0.01, help="TSDF voxel [m] (default 0.01)")
    ap.add_argument("--mesh-views", type=int, default=1000, help="novel views of the mesh depth L1")
    ap.add_argument("--mesh-points", type=int, default=200000, help="points sampled on each mesh")
    ap.add_argument("--no-mesh", action="store_true", help="skip the mesh metrics (the mesh is still made)")
    ap.add_argument("--no-lpips", action="store_true", help="skip LPIPS (smoke tests)")
    ap.add_argument("--progress", action="store_true", help="progress bars even when stderr is not a terminal")
    ap.add_argument("--work", default="/tmp/lsw_bench_eval", help="scene / run / evaluation folder")
    ap.add_argument("--out", default=None, help="JSON path (default: print only)")
    args = ap.parse_args(argv)
    args.record_argv = argv is None
    doc = bench(args)
    from lsw.eval.report import jsonable
    text = json.dumps(jsonable(doc), indent=1)
    if args.out:
        from lsw.io.atomic import atomic_write_text
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, text + "\n")
        _log(f"wrote {args.out}")
    t = doc["targets"]
    print(f"refined PSNR {doc['refined_psnr']} dB vs keyframe PSNR {doc['run_keyframe_psnr_per_submap']} dB; "
          f"LPIPS {doc['refined_lpips']}; all-view eval {doc['all_view_eval_s']} s for {doc['views_evaluated']} "
          f"views; refine {doc['refine_s']} s for {doc['refine_iterations']} its; peak device "
          f"{doc['peak_device_bytes']} B; targets met: {[k for k, v in t.items() if v['met']]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
