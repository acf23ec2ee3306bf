#!/usr/bin/env python
"""Benchmark lsw's pose graph optimiser on the shared g2o graphs and write JSON.

    python scripts/bench_pgo.py [--out bench_out/pgo.json] [--data ../shared/data/g2o] [--cases sphere2500,...]
                                [--repeat 3]

Each case runs in its own subprocess (so ru_maxrss is that case's peak resident memory): read the file,
optimise ``--repeat`` times (seconds = the fastest optimisation, file reading excluded and reported apart),
then once more under tracemalloc (peak Python/NumPy heap). The objective is χ² = Σ eᵀΩe (no ½) in the θ
convention (see lsw.slam.pgo.solver) and is compared with the best θ reference of ../shared/data/g2o/SOURCES.md.
Targets: objective ≤ (1 + 1e-3) × reference; sphere2500 in ≤ 1 s and ≤ 0.5 GB.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# name -> (init, best θ-convention reference χ² from SOURCES.md)
CASES = {
    "sphere2500": ("chordal", 1351.36),
    "parking-garage": ("file", 1.26838),
    "torus3D": ("chordal", 24233.0),
    "smallGrid3D": ("chordal", 1033.9),
}


def run_case(name: str, data: Path, repeat: int) -> dict:
    sys.path.insert(0, str(REPO))
    from lsw.slam.pgo.g2o import read_g2o
    from lsw.slam.pgo.solver import optimize_pose_graph, pose_graph_objective

    init, ref = CASES[name]
    t0 = time.perf_counter()
    graph = read_g2o(data / f"{name}.g2o")
    t_read = time.perf_counter() - t0
    best = None
    times, cpu = [], []
    for _ in range(max(repeat, 1)):
        c0 = time.process_time()
        res = optimize_pose_graph(graph, init=init)
        cpu.append(time.process_time() - c0)
        times.append(res.seconds)
        best = res
    tracemalloc.start()
    optimize_pose_graph(graph, init=init)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    maxrss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    ratio = best.objective / ref
    return {
        "name": name, "init": init, "nodes": graph.num_nodes, "edges": len(graph.edges),
        "iterations": best.iterations, "converged": bool(best.converged),
        "initial_objective": best.initial_objective, "objective": best.objective,
        "objective_g2o_convention": pose_graph_objective(graph, best.poses, "g2o"),
        "reference_best": ref, "ratio": ratio, "objective_ok": bool(ratio <= 1 + 1e-3),
        "seconds": min(times), "seconds_all": times, "cpu_seconds": min(cpu), "seconds_read": t_read,
        "peak_tracemalloc_mb": peak / 2**20, "maxrss_mb": maxrss_kb / 1024.0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench_out/pgo.json"))
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "g2o")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case, print JSON
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case, args.data, args.repeat)))
        return 0
    names = [c for c in args.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        raise SystemExit(f"bench_pgo: unknown case(s) {unknown}; known: {list(CASES)}")
    results = []
    for name in names:
        proc = subprocess.run([sys.executable, __file__, "--case", name, "--data", str(args.data),
                               "--repeat", str(args.repeat)], capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(f"bench_pgo: case {name} failed")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        print(f"{name:15s} init {r['init']:8s} it {r['iterations']:3d}  chi2 {r['objective']:.6g} "
              f"(ref {r['reference_best']:.6g}, ratio {r['ratio']:.6f})  {r['seconds']:.3f} s wall, "
              f"{r['cpu_seconds']:.3f} s cpu "
              f"(+{r['seconds_read']:.2f} s read)  peak {r['peak_tracemalloc_mb']:.0f} MB heap, "
              f"{r['maxrss_mb']:.0f} MB rss")
    sphere = next((r for r in results if r["name"] == "sphere2500"), None)
    out = {
        "convention": "theta: chi2 = sum e^T Omega e (no 1/2), e = (translation of dT, Log dR), dT = Z^-1 Ti^-1 Tj",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "cases": results,
        "targets": {
            "objective_within_1e-3": all(r["objective_ok"] for r in results),
            "sphere2500_seconds_le_1": None if sphere is None else sphere["seconds"] <= 1.0,
            "sphere2500_memory_le_0.5GB": None if sphere is None else sphere["maxrss_mb"] <= 512,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(out, indent=2))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
