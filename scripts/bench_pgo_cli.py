#!/usr/bin/env python
"""Wall time of ``lsw pgo IN OUT`` as a user runs it, against a GTSAM script doing the same work; writes JSON.

    python scripts/bench_pgo_cli.py [--out bench_results/pgo_cli_cpu.json] [--data ../shared/data/g2o]
                                    [--cases sphere2500,parking-garage,torus3D] [--repeat 5]
                                    [--lsw-src DIR] [--before-src DIR [--before-label TEXT]] [--no-gtsam]

Per graph, both tools start from the same initial guess: the chordal relaxation for sphere2500 and torus3D
(torus3D's file vertices lead LM into a local minimum, see ../shared/data/g2o/SOURCES.md), the file's vertices
for parking-garage (``lsw pgo``'s default ``--init file``), as in scripts/bench_pgo.py:

(a) ``lsw pgo IN OUT --init INIT`` as a subprocess: the console script beside the interpreter (``python -m lsw``
    when there is none; not a PATH lookup, which may find a wrapper such as a pyenv shim, ~0.15 s of shell per
    run), or with ``--lsw-src DIR`` ``python -m lsw`` from DIR; ``--before-src DIR`` adds a third tool timed
    the same way, e.g. a ``git archive`` of an older commit for a before/after comparison. Children run in a
    temporary folder, so the checkout is not imported by accident from the working directory;
(b) ``python scripts/bench_pgo_cli.py --gtsam IN OUT --init INIT``, a subprocess that imports only gtsam and
    NumPy: ``gtsam.readG2o(IN, is3D=True)``, a PriorFactorPose3 on the first (smallest) key at its file pose
    (lsw holds that vertex fixed; variances (1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4) as GTSAM's
    examples/Pose3SLAMExample_g2o.py), the chordal initial guess
    ``gtsam.InitializePose3.initialize(graph_with_prior)`` or the file's values, ``LevenbergMarquardtOptimizer``
    with default parameters, ``gtsam.writeG2o(graph, result, OUT)``. gtsam is a benchmark-only dependency
    (``pip install gtsam``); without it (b) is skipped with a message.

Runs alternate (lsw, gtsam, lsw, gtsam, ...) so that load from other processes on a shared machine hits both
alike; one untimed warm-up run of each comes first. Children get a bytecode cache in a temporary
PYTHONPYCACHEPREFIX (an installed package has .pyc files; PYTHONDONTWRITEBYTECODE would make every run
recompile lsw, ~50 ms). Reported per tool: median wall seconds (and CPU seconds of the child, user + sys, from
getrusage), and both final objectives recomputed by lsw on the written files against the input graph:
θ convention (what lsw minimises; GTSAM's own, 2·graph.error, uses the SE(3) log and is reported beside it)
and g2o convention. GTSAM's writeG2o prints 6 significant digits, which moves its θ χ² a little.
"""
from __future__ import annotations

import json
import sys
import time

# the GTSAM child (``--gtsam IN OUT --init INIT``) imports only the above, gtsam and NumPy; the parent the rest
if __name__ != "__main__" or sys.argv[1:2] != ["--gtsam"]:
    import argparse
    import os
    import platform
    import resource
    import shutil
    import statistics
    import subprocess
    import tempfile
    from pathlib import Path

    REPO = Path(__file__).resolve().parents[1]
# name -> initial guess used by both tools (as scripts/bench_pgo.py)
CASES = {"sphere2500": "chordal", "parking-garage": "file", "torus3D": "chordal"}
TARGET_RATIO = 1.5


# ----------------------------------------------------------------------------- GTSAM child (imports gtsam only)

def gtsam_main(inp: str, out: str, init: str) -> int:
    t0 = time.perf_counter()
    try:
        import gtsam
    except ImportError:
        print(json.dumps({"error": "gtsam is not installed (pip install gtsam)"}))
        return 3
    import numpy as np
    t1 = time.perf_counter()
    graph, initial = gtsam.readG2o(inp, True)
    t2 = time.perf_counter()
    first = min(initial.keys())
    prior_model = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))
    with_prior = gtsam.NonlinearFactorGraph(graph)
    with_prior.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), prior_model))
    if init == "chordal":
        initial = gtsam.InitializePose3.initialize(with_prior)
    elif init != "file":
        raise SystemExit(f"--init must be chordal or file, got {init!r}")
    t3 = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(with_prior, initial, gtsam.LevenbergMarquardtParams())
    result = optimizer.optimize()
    t4 = time.perf_counter()
    gtsam.writeG2o(graph, result, out)
    t5 = time.perf_counter()
    print(json.dumps({"iterations": int(optimizer.iterations()), "chi2_gtsam": 2.0 * graph.error(result),
                      "seconds": {"import": t1 - t0, "read": t2 - t1, "init": t3 - t2, "optimize": t4 - t3,
                                  "write": t5 - t4}}))
    return 0


# ----------------------------------------------------------------------------- parent

def _timed(cmd, env, cwd) -> tuple[float, float, subprocess.CompletedProcess]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"bench_pgo_cli: {' '.join(map(str, cmd))} failed ({proc.returncode}):\n{proc.stderr}")
    return wall, cpu, proc


def _score(inp: Path, out: Path) -> dict:
    """θ and g2o χ² of the vertices in ``out`` on the graph in ``inp`` (lsw's definitions)."""
    sys.path.insert(0, str(REPO))
    from lsw.slam.pgo.g2o import read_g2o
    from lsw.slam.pgo.solver import pose_graph_objective

    g, sol = read_g2o(inp), read_g2o(out)
    if sol.node_ids != g.node_ids:
        raise SystemExit(f"bench_pgo_cli: {out} does not have the vertex ids of {inp}")
    return {"objective_theta": pose_graph_objective(g, sol.poses, "theta"),
            "objective_g2o": pose_graph_objective(g, sol.poses, "g2o"),
            "nodes": g.num_nodes, "edges": len(g.edges)}


def _summary(walls, cpus) -> dict:
    return {"wall_s": statistics.median(walls), "wall_s_all": walls, "cpu_s": statistics.median(cpus),
            "cpu_s_all": cpus}


def _src_env(env: dict, src: Path) -> dict:
    env = dict(env)
    env["PYTHONPATH"] = os.pathsep.join([str(src.resolve())] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench_results/pgo_cli_cpu.json"))
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "g2o")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--lsw-src", type=Path, default=None,
                    help="run `python -m lsw` with this folder first on PYTHONPATH instead of the console script")
    ap.add_argument("--before-src", type=Path, default=None,
                    help="also time `python -m lsw` from this folder (e.g. `git archive` of an older commit), "
                         "in the same alternation, recorded as lsw_before")
    ap.add_argument("--before-label", default=None, help="what --before-src is (recorded in the JSON)")
    ap.add_argument("--no-gtsam", action="store_true", help="time lsw only")
    args = ap.parse_args(argv)

    args.data = args.data.resolve()
    names = [c for c in args.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        raise SystemExit(f"bench_pgo_cli: unknown case(s) {unknown}; known: {list(CASES)}")
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    cache = tempfile.mkdtemp(prefix="bench_pgo_cli_pycache_")
    env["PYTHONPYCACHEPREFIX"] = cache
    # tool -> (argv before "pgo ..." / script args, env, command as recorded)
    tools = {}
    # the console script beside this interpreter (a PATH lookup may find a wrapper such as a pyenv shim, which
    # adds ~0.15 s of shell to every run; the GTSAM child is started with this interpreter directly too)
    script = Path(sys.executable).parent / "lsw"
    if args.lsw_src is not None:
        tools["lsw"] = ([sys.executable, "-m", "lsw"], _src_env(env, args.lsw_src), "python -m lsw")
    elif script.is_file() and os.access(script, os.X_OK):
        tools["lsw"] = ([str(script)], env, "lsw")
    else:
        tools["lsw"] = ([sys.executable, "-m", "lsw"], env, "python -m lsw")
    if args.before_src is not None:
        tools["lsw_before"] = ([sys.executable, "-m", "lsw"], _src_env(env, args.before_src), "python -m lsw")
    gtsam_version = None
    if not args.no_gtsam:
        probe = subprocess.run([sys.executable, "-c", "import gtsam, importlib.metadata as m; print(m.version('gtsam'))"],
                               capture_output=True, text=True, env=env)
        if probe.returncode == 0:
            gtsam_version = probe.stdout.strip()
            tools["gtsam"] = ([sys.executable, str(Path(__file__).resolve()), "--gtsam"], env,
                              "python scripts/bench_pgo_cli.py --gtsam")
        else:
            print("bench_pgo_cli: gtsam is not installed (pip install gtsam): timing lsw only", file=sys.stderr)

    results = []
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_pgo_cli_") as tmp:
        tmp = Path(tmp)
        for name in names:
            init = CASES[name]
            inp = args.data / f"{name}.g2o"
            walls = {t: [] for t in tools}
            cpus = {t: [] for t in tools}
            outs, stdouts = {}, {}
            for rep in range(args.repeat + 1):  # rep 0: warm-up (bytecode cache, page cache), not timed
                for tool, (argv0, tenv, _) in tools.items():
                    outs[tool] = tmp / f"{name}.{tool}.g2o"
                    if tool == "gtsam":
                        cmd = argv0 + [str(inp), str(outs[tool]), "--init", init]
                    else:
                        cmd = argv0 + ["pgo", str(inp), str(outs[tool]), "--init", init]
                    w, c, proc = _timed(cmd, tenv, tmp)
                    stdouts[tool] = proc.stdout
                    if rep:
                        walls[tool].append(w)
                        cpus[tool].append(c)
            rec = {"name": name, "init": init}
            for tool, (_, _, shown) in tools.items():
                score = _score(inp, outs[tool])
                rec["nodes"], rec["edges"] = score.pop("nodes"), score.pop("edges")
                r = {"command": (f"{shown} {name}.g2o OUT.g2o --init {init}" if tool == "gtsam"
                                 else f"{shown} pgo {name}.g2o OUT.g2o --init {init}"),
                     **_summary(walls[tool], cpus[tool]), **score}
                if tool == "gtsam":
                    info = json.loads(stdouts[tool].strip().splitlines()[-1])
                    r.update({"objective_gtsam_internal": info["chi2_gtsam"], "iterations": info["iterations"],
                              "seconds_last_run": info["seconds"]})
                else:
                    r["stdout"] = stdouts[tool].replace(str(tmp), "TMP").replace(str(args.data), "DATA")
                rec[tool] = r
            line = f"{name:15s} init {init:8s} lsw {rec['lsw']['wall_s']:.2f} s (cpu {rec['lsw']['cpu_s']:.2f})"
            if "lsw_before" in rec:
                rec["speedup_vs_before"] = rec["lsw_before"]["wall_s"] / rec["lsw"]["wall_s"]
                line += f"  before {rec['lsw_before']['wall_s']:.2f} s"
            if "gtsam" in rec:
                rec["ratio_wall"] = rec["lsw"]["wall_s"] / rec["gtsam"]["wall_s"]
                rec["ratio_cpu"] = rec["lsw"]["cpu_s"] / rec["gtsam"]["cpu_s"]
                rec["ratio_ok"] = bool(rec["ratio_wall"] <= TARGET_RATIO)
                if "lsw_before" in rec:
                    rec["ratio_wall_before"] = rec["lsw_before"]["wall_s"] / rec["gtsam"]["wall_s"]
                line += (f"  gtsam {rec['gtsam']['wall_s']:.2f} s (cpu {rec['gtsam']['cpu_s']:.2f})  ratio "
                         f"{rec['ratio_wall']:.2f}")
            line += "  chi2 theta " + " ".join(f"{t} {rec[t]['objective_theta']:.6g}" for t in tools)
            print(line, flush=True)
            results.append(rec)
    shutil.rmtree(cache, ignore_errors=True)
    out = {
        "what": "wall time of the whole command as a user runs it (subprocess, median of --repeat after one "
                "warm-up, the tools' runs alternating); objectives recomputed by lsw from the written files",
        "convention": "theta: chi2 = sum e^T Omega e (no 1/2), e = (translation of dT, Log dR), dT = Z^-1 Ti^-1 Tj; "
                      "g2o: rotation residual = quaternion vector part; gtsam internal = 2 * graph.error",
        "gtsam": gtsam_version or "not installed (or --no-gtsam): skipped",
        "gtsam_setup": "readG2o(is3D=True), PriorFactorPose3 on the smallest key at its file pose (variances "
                       "1e-6 x3, 1e-4 x3), InitializePose3.initialize (chordal) or the file values as lsw, "
                       "LevenbergMarquardtParams() defaults, writeG2o",
        "init": "both tools from the same guess: chordal for sphere2500 and torus3D, the file's vertices for "
                "parking-garage (lsw pgo's default --init file; torus3D's file vertices end in a local minimum)",
        "repeat": args.repeat,
        "lsw_src": None if args.lsw_src is None else "given (--lsw-src)",
        "lsw_before": None if args.before_src is None else (args.before_label or "given (--before-src)"),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_start": load_start, "loadavg_end": os.getloadavg()},
        "target_ratio": TARGET_RATIO,
        "cases": results,
    }
    if "gtsam" in tools:
        out["all_ratios_ok"] = all(r["ratio_ok"] for r in results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.out.with_name(args.out.name + ".tmp")
    tmp_out.write_text(json.dumps(out, indent=2) + "\n")
    os.replace(tmp_out, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--gtsam"]:
        if len(sys.argv) != 6 or sys.argv[4] != "--init":
            raise SystemExit("usage: bench_pgo_cli.py --gtsam IN OUT --init chordal|file")
        sys.exit(gtsam_main(sys.argv[2], sys.argv[3], sys.argv[5]))
    sys.exit(main())
