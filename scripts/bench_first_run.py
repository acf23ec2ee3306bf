#!/usr/bin/env python
"""What the first ``lsw`` run on a fresh machine pays for compiling Warp kernels: the same command twice in
fresh processes, first with an empty Warp kernel cache (``WARP_CACHE_PATH`` pointed at a new folder), then
with that cache filled; writes JSON with both wall times and, per Warp module, the seconds of its first load
in each (compile + load cold, load from the cache warm).

The command (``--command``): ``run`` = ``lsw run`` on a tiny synthetic scene (64x48, 10 frames, made once
with the normal cache before timing), ``demo`` = ``lsw demo``, ``warmup`` = ``lsw warmup`` (compile only).
``--warmup-first``: run ``lsw warmup`` into the empty cache before the cold run and time it separately (the
"compile ahead" path: cold = warmup + run).

    python scripts/bench_first_run.py --device cpu --out bench_results/first_run_cpu.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from lsw.io.atomic import atomic_write_text  # noqa: E402

# runs the lsw CLI with Module.load wrapped: the first load of each (module, device) is timed
_WRAPPER = r"""
import json, sys, time
import warp._src.context as ctx
_orig = ctx.Module.load
_first = {}
def _load(self, device, *args, **kwargs):
    key = (self.name, str(ctx.runtime.get_device(device)))
    if key in _first:
        return _orig(self, device, *args, **kwargs)
    t0 = time.perf_counter()
    try:
        return _orig(self, device, *args, **kwargs)
    finally:
        _first[key] = time.perf_counter() - t0
ctx.Module.load = _load
def _dump():
    rows = [{"module": m, "device": d, "seconds": s} for (m, d), s in _first.items()]
    with open(sys.argv[1], "w") as f:
        json.dump(rows, f)
import atexit
atexit.register(_dump)
from lsw.cli import main
code = main(sys.argv[2:])
sys.exit(code)
"""



def _pythonpath() -> str:
    """The repository first, then what PYTHONPATH already held (e.g. a Warp unpacked beside the tree)."""
    return os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)

def timed_lsw(argv, cache_dir: Path, record: Path) -> dict:
    """Run ``lsw argv`` in a fresh process on the Warp cache ``cache_dir``: wall seconds, module loads."""
    env = dict(os.environ, WARP_CACHE_PATH=str(cache_dir), PYTHONPATH=_pythonpath())
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _WRAPPER, str(record)] + list(argv), cwd=str(REPO), env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"lsw {' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    modules = json.loads(record.read_text()) if record.is_file() else []
    modules.sort(key=lambda r: -r["seconds"])
    return {"wall_s": wall, "module_load_s": sum(r["seconds"] for r in modules), "modules": modules}


def command_argv(command: str, device: str, scene: Path, out: Path) -> list:
    if command == "run":
        return ["run", str(scene), "--out", str(out), "--device", device, "--no-progress"]
    if command == "demo":
        return ["demo", "--device", device, "--no-progress"]
    return ["warmup", "--device", device]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--command", choices=("run", "demo", "warmup"), default="run")
    ap.add_argument("--warmup-first", action="store_true",
                    help="cold case: `lsw warmup` into the empty cache first, then the command (both timed)")
    ap.add_argument("--out", default="bench_first_run.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lsw_first_run_") as tmp:
        tmp = Path(tmp)
        scene = tmp / "scene"
        if args.command == "run":
            subprocess.run([sys.executable, "-m", "lsw", "synth", str(scene), "--size", "tiny"], cwd=str(REPO),
                           env=dict(os.environ, PYTHONPATH=_pythonpath()), check=True, capture_output=True)
        cache = tmp / "warp_cache"
        cache.mkdir()
        doc = {"device": args.device, "command": args.command, "warmup_first": args.warmup_first,
               "python": sys.version.split()[0], "platform": platform.platform(), "cpu_count": os.cpu_count(),
               "load_average_before": os.getloadavg()}
        if args.warmup_first:
            doc["warmup"] = timed_lsw(["warmup", "--device", args.device], cache, tmp / "warmup.json")
        doc["cold"] = timed_lsw(command_argv(args.command, args.device, scene, tmp / "run_cold"), cache,
                                tmp / "cold.json")
        doc["warm"] = timed_lsw(command_argv(args.command, args.device, scene, tmp / "run_warm"), cache,
                                tmp / "warm.json")
        doc["load_average_after"] = os.getloadavg()
    doc["cold_minus_warm_s"] = doc["cold"]["wall_s"] - doc["warm"]["wall_s"]
    doc["note"] = ("wall_s: the whole command in a fresh process (Python start, imports, the run); module_load_s: "
                   "sum over Warp modules of their first Module.load in that process (cold: code generation + "
                   "compile + load; warm: load from the kernel cache); modules sorted by seconds")
    atomic_write_text(args.out, json.dumps(doc, indent=2))
    for case in ("warmup", "cold", "warm"):
        if case in doc:
            top = ", ".join(f"{r['module']} {r['seconds']:.2f}" for r in doc[case]["modules"][:5])
            print(f"{case:6s}: {doc[case]['wall_s']:6.2f} s wall, {doc[case]['module_load_s']:6.2f} s in module "
                  f"loads ({top})")
    print(f"cold - warm: {doc['cold_minus_warm_s']:.2f} s; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
