"""``lsw pgo IN.g2o OUT.g2o``: optimise a 3D g2o pose graph and write the result (g2o)."""
from __future__ import annotations

import time
from pathlib import Path


def add_parser(subparsers):
    p = subparsers.add_parser(
        "pgo", help="optimise a g2o pose graph (SE(3) Levenberg-Marquardt, optional line processes)",
        description="Read IN.g2o (VERTEX_SE3:QUAT / EDGE_SE3:QUAT), optimise, write OUT.g2o with the optimised "
                    "vertices and the kept edges. Objective: chi2 = sum e^T Omega e (no 1/2), theta convention "
                    "e = (translation of dT, Log of dR), dT = Z^-1 T_i^-1 T_j.")
    p.add_argument("input", type=Path, metavar="IN.g2o")
    p.add_argument("output", type=Path, metavar="OUT.g2o")
    p.add_argument("--robust", action="store_true",
                   help="line processes on loop edges (non-consecutive ids), prune weight < 0.25, re-solve")
    p.add_argument("--mu", type=float, default=None,
                   help="line-process weight mu for --robust (default: Open3D's rule, "
                        "0.03^2 * mean information[2,2])")
    p.add_argument("--init", choices=("file", "chordal", "tree"), default="file",
                   help="initial guess: the file's vertices, chordal relaxation, or spanning tree (default file)")
    p.add_argument("--max-iterations", type=int, default=100, metavar="N", help="LM iterations (default 100)")
    p.add_argument("--fix", type=int, default=None, metavar="NODE",
                   help="g2o vertex id held fixed (default: the smallest id)")
    p.set_defaults(func=run, uses_warp=False)  # NumPy/SciPy only: lsw.cli.main does not import Warp for it
    return p


def run(args) -> int:
    import atexit
    import gc

    from lsw.slam.pgo.g2o import read_g2o, write_g2o
    from lsw.slam.pgo.solver import optimize_pose_graph, pose_graph_objective

    # At exit, the interpreter's last full garbage collection walks every object NumPy and SciPy created
    # (~0.12 s, a tenth of a small graph's whole run); frozen objects are skipped. Registered here, it runs
    # only as the process ends, after the output is written and closed.
    atexit.unregister(gc.freeze)
    atexit.register(gc.freeze)

    if args.max_iterations < 1:
        raise ValueError(f"--max-iterations must be >= 1, got {args.max_iterations}")
    if args.mu is not None and not args.mu > 0:
        raise ValueError(f"--mu must be > 0, got {args.mu}")
    if args.output.resolve() == args.input.resolve():
        raise ValueError(f"OUT.g2o must differ from IN.g2o ({args.input})")
    if not args.output.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {args.output.parent}")
    t0 = time.perf_counter()
    graph = read_g2o(args.input)
    t_read = time.perf_counter() - t0
    fixed = 0
    if args.fix is not None:
        if args.fix not in graph.node_ids:
            raise ValueError(f"--fix {args.fix}: {args.input} has no vertex with that id")
        fixed = graph.node_ids.index(args.fix)
    n_loop = sum(e.is_loop for e in graph.edges)
    print(f"{args.input.name}: {graph.num_nodes} nodes, {len(graph.edges)} edges ({n_loop} loop), "
          f"read in {t_read:.2f} s")
    res = optimize_pose_graph(graph, robust=args.robust, fixed_node=fixed, max_iterations=args.max_iterations,
                              init=args.init, mu=args.mu)
    g2o_obj = pose_graph_objective(graph, res.poses, "g2o", res.kept)
    print(f"  init {args.init}: objective {res.initial_objective:.6g} -> {res.objective:.6f} "
          f"(theta convention, sum e'Oe, no 1/2)")
    print(f"  iterations {res.iterations}{'' if res.converged else ' (max reached)'}, {res.seconds:.3f} s; "
          f"g2o-convention objective {g2o_obj:.6f}")
    if args.robust:
        n_kept = int(res.kept.sum())
        print(f"  robust: kept {n_kept} of {len(graph.edges)} edges "
              f"({len(graph.edges) - n_kept} loop edges pruned)")
    kept_edges = [e for e, k in zip(graph.edges, res.kept) if k]
    write_g2o(args.output, graph, res.poses, kept_edges)
    print(f"  wrote {args.output}")
    return 0
