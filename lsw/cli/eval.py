"""``lsw eval RUN_DIR [--dataset DIR] [--gt-mesh M] [--device D]``: evaluate a finished run folder
(``lsw.eval.run_eval.evaluate_run``: ATE/RPE, rendering on the keyframes, TSDF mesh and F1) and print the
results; writes them into RUN_DIR/metrics.json (key "eval") and RUN_DIR/report.html.
"""
from __future__ import annotations


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a run folder (ATE/RPE, rendering, TSDF mesh, F1)",
                              description="Evaluate RUN_DIR written by `lsw run`: trajectory, rendering and "
                                          "reconstruction metrics into RUN_DIR/metrics.json, mesh.ply, report.html.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="output folder of `lsw run`")
    p.add_argument("--dataset", default=None, help="the dataset folder the run used (ground truth, keyframe images)")
    p.add_argument("--gt-mesh", default=None, help="reference mesh (default: mesh.ply inside the dataset folder)")
    p.add_argument("--device", default="cpu", help="Warp device, e.g. cpu or cuda:0 (default cpu)")
    p.add_argument("--voxel-size", type=float, default=0.02, help="TSDF voxel size in metres (default 0.02)")
    p.add_argument("--no-mesh", action="store_true", help="skip the TSDF mesh and reconstruction metrics")
    p.add_argument("--refine-iterations", type=int, default=0,
                   help="refine the merged global map on the keyframes for N iterations (default 0)")
    p.add_argument("--f1-threshold", type=float, default=0.05, help="distance threshold of precision/recall/F1 [m]")
    p.add_argument("--mesh-points", type=int, default=200000, help="points sampled on each mesh (default 200000)")
    p.add_argument("--no-report", action="store_true", help="do not (re)write report.html")
    p.set_defaults(func=run)


def format_eval(ev: dict) -> str:
    """Readable table of the "eval" results."""
    from lsw.eval.report import metrics_rows
    rows = [(k, v) for s, k, v in metrics_rows({"eval": ev}) if s == "eval"]
    rows += [(f"time: {k}", f"{v:.2f} s") for k, v in (ev.get("timing") or {}).items()]
    if not rows:
        return "  (nothing to evaluate: pass --dataset DIR for ground truth and keyframe images)"
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


def run(args) -> int:
    from lsw.eval.run_eval import evaluate_run
    ev, views = evaluate_run(args.run_dir, dataset=args.dataset, gt_mesh=args.gt_mesh, device=args.device,
                             voxel_size=args.voxel_size, mesh=not args.no_mesh,
                             refine_iterations=args.refine_iterations, f1_threshold=args.f1_threshold,
                             mesh_points=args.mesh_points)
    print(f"lsw eval: {args.run_dir}" + (f" against {ev['dataset']}" if ev.get("dataset") else ""))
    print(format_eval(ev))
    if not args.no_report:
        from lsw.eval.report import write_report
        p = write_report(args.run_dir, views=views)
        print(f"  report: {p}")
    return 0
