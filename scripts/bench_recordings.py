"""How fast lsw reads recordings, and that its memory does not grow with the recording's length.

    python scripts/bench_recordings.py --out bench_results/recordings_cpu.json

Writes 640x480 recordings (the synthetic ``bench`` scene's first frames, repeated at 30 Hz) of two lengths
per storage kind — ROS 1 bag, ROS 2 sqlite3, ROS 2 MCAP (raw rgb8 + 16UC1) and ROS 1 with PNG colour +
compressedDepth; on request (``--kinds``) ROS 1 with lz4 chunks and MCAP with zstd chunks — then, each in a fresh process: opening time, frames/s (wall and per CPU second: the
machine is shared) of ``for frame in ds`` and of ``ds.iter_prefetch()`` (what ``lsw run`` iterates:
messages read in file order, deserialised and decoded to float32 frames in 2 threads), the process's
peak RSS and the load average; each the best (and median) of ``--repeats`` passes. ``--cut 0.5`` reads
each recording cut to half its size instead (the damaged-bag readers). Needs lsw[ros].
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
KINDS = {"ros1_raw": dict(storage="ros1"), "sqlite3_raw": dict(storage="sqlite3"),
         "mcap_raw": dict(storage="mcap"), "ros1_png_compresseddepth": dict(storage="ros1", color="png",
                                                                            depth="compressedDepth"),
         "ros1_lz4_raw": dict(storage="ros1", compression="lz4"), "mcap_zstd_raw": dict(storage="mcap", compression="zstd")}
DEFAULT_KINDS = ["ros1_raw", "sqlite3_raw", "mcap_raw", "ros1_png_compresseddepth"]   # --kinds names the others


class Repeated:
    """``n`` frames cycling through ``frames`` at ``rate`` Hz (what write_bag needs of a dataset)."""

    def __init__(self, ds, frames, n, rate=30.0):
        self.intrinsics, self.depth_scale = ds.intrinsics, ds.depth_scale
        self.frames, self.n, self.rate = frames, n, rate

    def __iter__(self):
        for k in range(self.n):
            yield replace(self.frames[k % len(self.frames)], index=k, timestamp=k / self.rate)


def measure(path: str, repeats: int) -> dict:
    """Open and stream one recording in this process (called in a child process). ``open_s``: the first
    opening, as ``lsw run`` does (imports included; input.stamp auto: header stamps read); then opened
    again, imports done: ``reopen_header_stamps_s`` (auto) and ``reopen_log_times_s`` (input.stamp log:
    no header stamps read)."""
    from lsw.io.datasets import open_dataset
    t0 = time.perf_counter()
    ds = open_dataset(path)
    out = {"open_s": round(time.perf_counter() - t0, 4)}
    for key, stamp in (("reopen_header_stamps_s", "auto"), ("reopen_log_times_s", "log")):
        t0 = time.perf_counter()
        open_dataset(path, input={"stamp": stamp}).source.close()
        out[key] = round(time.perf_counter() - t0, 4)
    out.update(stamp=ds.pairing["stamp"], frames=len(ds), damage=ds.damage, repeats=repeats)
    for name, frames in (("iter", lambda: iter(ds)), ("prefetch", lambda: ds.iter_prefetch())):
        walls, cpus = [], []
        for _ in range(repeats):          # best of: the machine is shared
            t0, c0 = time.perf_counter(), time.process_time()
            n = sum(1 for _ in frames())
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        out.update({f"{name}_frames": n, f"{name}_frames_per_s": round(n / min(walls), 1),
                    f"{name}_frames_per_s_median": round(n / sorted(walls)[len(walls) // 2], 1),
                    f"{name}_frames_per_cpu_s": round(n / min(cpus), 1)})
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out["load_avg_1min"] = round(__import__("os").getloadavg()[0], 1)
    return out


def cut_short(path: Path, fraction: float) -> None:
    """Truncate a recording (a ``.bag`` file, or the storage file of a ROS 2 bag folder) to ``fraction``
    of its size, as a recorder killed mid-write or a copy cut short leaves it."""
    f = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    with f.open("r+b") as fh:
        fh.truncate(int(f.stat().st_size * fraction))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "bench_results" / "recordings_cpu.json"))
    ap.add_argument("--lengths", type=int, nargs=2, default=[150, 600], metavar=("SHORT", "LONG"))
    ap.add_argument("--kinds", nargs="+", default=DEFAULT_KINDS, choices=list(KINDS))
    ap.add_argument("--repeats", type=int, default=3, help="passes over each recording (best and median reported)")
    ap.add_argument("--cut", type=float, default=None, metavar="FRACTION",
                    help="cut each recording's file (ROS 2: its storage file) to this fraction of its size before "
                         "reading it: the damaged-bag path (ROS 1 scan, MCAP record scan, sqlite3 row scan)")
    ap.add_argument("--measure", default=None, help=argparse.SUPPRESS)   # child process: one recording
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.repeats)))
        return 0
    from lsw.io.datasets import open_dataset
    from lsw.io.recordings.writer import write_bag
    from lsw.io.synthetic import generate_sequence
    tmp = Path(tempfile.mkdtemp(prefix="lsw_bench_rec_"))
    results = {"machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} CPUs",
               "python": sys.version.split()[0], "resolution": "640x480", "runs": []}
    try:
        scene = generate_sequence(tmp / "scene", size="bench", frames=20)
        ds = open_dataset(scene)
        frames = list(ds)
        for kind in args.kinds:
            for n in args.lengths:
                path = tmp / (f"{kind}_{n}" + (".bag" if KINDS[kind]["storage"] == "ros1" else ""))
                t0 = time.perf_counter()
                write_bag(Repeated(ds, frames, n), path, depth_scale=ds.depth_scale, gt=False, **KINDS[kind])
                size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.iterdir()))
                if args.cut is not None:
                    cut_short(path, args.cut)
                proc = subprocess.run([sys.executable, __file__, "--measure", str(path), "--repeats", str(args.repeats)],
                                      capture_output=True,
                                      text=True, check=True, cwd=REPO)
                row = dict(kind=kind, length=n, file_mb=round(size / 2**20, 1), cut=args.cut,
                           write_s=round(time.perf_counter() - t0, 1), **json.loads(proc.stdout.splitlines()[-1]))
                print(json.dumps(row), flush=True)
                results["runs"].append(row)
                shutil.rmtree(path) if path.is_dir() else path.unlink()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
