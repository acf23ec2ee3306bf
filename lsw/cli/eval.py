"""``lsw eval RUN_DIR [RUN_DIR ...] [--dataset DIR] [--refine-iterations N] [--holdout-every K] [--device D]``:
evaluate finished run folders with the LoopSplat protocol (``lsw.eval.run_eval.evaluate_run``: ATE/RPE,
global-map refinement, PSNR/SSIM/LPIPS on every training view and on held-out views, TSDF mesh and F1),
print the results and write RUN_DIR/eval.md + eval.json (paper-style table), metrics.json (key "eval"),
global_map.ply, mesh.ply and report.html. With several run folders the runs are set side by side in one
table at the end (``--table PATH`` also writes it as markdown).

Defaults (lsw.eval.eval_defaults): the device the run used (metrics.json), else CUDA when present, else the
CPU; on CUDA the paper's amounts (30000 refinement iterations, 1000 mesh views, 200000 mesh points), on the
CPU scaled-down ones (refinement iterations scaled to the image size); explicit options override both. The
choice is printed and recorded in eval.json ("device_source", "defaults").
"""
from __future__ import annotations



def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate run folders (ATE/RPE, refined global map PSNR/SSIM/LPIPS, mesh)",
                              description="Evaluate RUN_DIR(s) written by `lsw run` as the LoopSplat paper does: "
                                          "trajectory, global-map refinement and rendering on every frame, "
                                          "novel views, TSDF mesh and reconstruction metrics. Writes eval.md, "
                                          "eval.json, metrics.json, global_map.ply, mesh.ply, report.html into "
                                          "each RUN_DIR (all at the end: Ctrl-C leaves a run folder as it was).")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="output folder(s) of `lsw run`")
    p.add_argument("--dataset", default=None, help="the dataset folder the run used (default: the one recorded in "
                                                   "metrics.json)")
    p.add_argument("--gt-mesh", default=None, help="reference mesh (default: mesh.ply inside the dataset folder)")
    p.add_argument("--device", default=None,
                   help="Warp device, e.g. cpu or cuda:0 (default: the device the run used, recorded in its "
                        "metrics.json; else cuda:0 when present, else cpu)")
    p.add_argument("--refine-iterations", type=int, default=None, metavar="N",
                   help="global-map refinement iterations, 3DGS recipe (default: 30000 as the paper on CUDA; on "
                        "the CPU 1.2e6 / refinement pixels in [100, 2000], the recipe's first iterations; 0: no "
                        "refinement, the merged submaps are evaluated)")
    p.add_argument("--refine-downscale", type=int, default=1, metavar="F",
                   help="integer factor by which the refinement images are box-downscaled (default 1: full)")
    p.add_argument("--holdout-every", type=int, default=0, metavar="K",
                   help="hold every K-th frame out of the refinement and score it as a novel view (default 0: "
                        "off; ScanNet++ uses its test split)")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    p.add_argument("--voxel-size", type=float, default=0.01, metavar="M",
                   help="TSDF voxel size in metres (default 0.01, the paper's marching cubes)")
    p.add_argument("--no-mesh", action="store_true", help="skip writing the mesh and the reconstruction metrics")
    p.add_argument("--mesh-views", type=int, default=None, metavar="N",
                   help="novel views of the mesh depth L1 (NICE-SLAM protocol; default 1000 on CUDA, 50 on the "
                        "CPU; 0: skip)")
    p.add_argument("--f1-threshold", type=float, default=0.05,
                   help="distance threshold [m] of the view-culled F1 (the paper's vertex F1 uses 1 cm)")
    p.add_argument("--mesh-points", type=int, default=None,
                   help="points sampled on each mesh (default 200000 on CUDA, 20000 on the CPU)")
    p.add_argument("--table", default=None, metavar="PATH", help="also write the side-by-side table (markdown)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-report", action="store_true", help="do not (re)write report.html")
    p.set_defaults(func=run)


def format_eval(ev: dict) -> str:
    """Readable table of the "eval" results."""
    from lsw.eval.report import metrics_rows
    rows = [(k, v) for s, k, v in metrics_rows({"eval": ev}) if s == "eval"]
    rows += [(f"{k} (default)", f"{d['value']}: {d['rule']}") for k, d in (ev.get("defaults") or {}).items()]
    rows += [(f"time: {k}", f"{v:.2f} s") for k, v in (ev.get("timing") or {}).items()]
    if not rows:
        return "  (nothing to evaluate: pass --dataset DIR for ground truth and images)"
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


def run(args) -> int:
    from pathlib import Path

    from lsw.eval.eval_defaults import eval_device
    from lsw.eval.eval_table import markdown_table, table_row
    from lsw.eval.report import read_metrics
    from lsw.eval.run_eval import evaluate_run
    named = []
    for run_dir in args.run_dirs:
        metrics = read_metrics(run_dir) if Path(run_dir).is_dir() else {}
        device, source = eval_device(args.device, metrics)   # (evaluate_run makes the same choice)
        print(f"lsw eval: {run_dir} on {device} ({source})", flush=True)
        ev, views = evaluate_run(run_dir, dataset=args.dataset, gt_mesh=args.gt_mesh, device=args.device,
                                 voxel_size=args.voxel_size, mesh=not args.no_mesh,
                                 refine_iterations=args.refine_iterations, refine_downscale=args.refine_downscale,
                                 holdout_every=args.holdout_every, lpips=not args.no_lpips,
                                 f1_threshold=args.f1_threshold, mesh_points=args.mesh_points,
                                 mesh_views=args.mesh_views,
                                 progress=not args.no_progress)
        print(f"lsw eval: {run_dir}" + (f" against {ev['dataset']}" if ev.get("dataset") else ""))
        print(format_eval(ev))
        print(f"  table: {Path(run_dir) / 'eval.md'}")
        if not args.no_report:
            from lsw.eval.report import write_report
            p = write_report(run_dir, views=views)
            print(f"  report: {p}")
        named.append((str(run_dir), table_row(ev)))
    table = markdown_table(named)
    if len(named) > 1:
        print("\n" + table, end="")
    if args.table:
        from lsw.io.atomic import atomic_write_text
        print(f"  side-by-side table: {atomic_write_text(args.table, table)}")
    return 0
