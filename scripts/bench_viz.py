#!/usr/bin/env python
"""What ``lsw run --rrd`` costs (issue 15: logging ≤ 5 % of the run time at the default level) → JSON.

A synthetic run (``--size tiny`` 64×48 / ``small`` 160×120 / ``bench`` 640×480; ``--frames`` of it) is run
``--repeat`` times without and with a RerunLogger writing a .rrd (``--every``, default 1 = the default
level), alternating, on one device, in this process after one warm-up run (Warp kernels compiled). Per
run: wall time of the frame loop + finish (``lsw.slam.runner.run_sequence``), and for the logged runs the
time spent inside the logger (every observer call and the final close, timed around the calls) and the
recording's size. Reported: ``logger_fraction`` = logger time / wall time of the logged run (median over
repeats; robust on a shared machine, where wall times of separate runs are noisy) and
``wall_overhead`` = (median wall with − median wall without) / median wall without.

    python scripts/bench_viz.py --device cpu --size tiny --repeat 3          # bench_results/viz_overhead_cpu.json
    python scripts/bench_viz.py --device cuda:0 --size bench --frames 200 --config synthetic \\
        --out bench_results/viz_overhead_h100.json
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


class TimedObserver:
    """Forwards the SLAMObserver calls to ``inner`` and adds up the seconds spent in them."""

    def __init__(self, inner):
        self.inner, self.seconds, self.calls = inner, 0.0, 0

    def _timed(self, name, *args):
        t0 = time.perf_counter()
        getattr(self.inner, name)(*args)
        self.seconds += time.perf_counter() - t0
        self.calls += 1

    def on_frame(self, slam, frame, result):
        self._timed("on_frame", slam, frame, result)

    def on_loop_closure(self, slam, report):
        self._timed("on_loop_closure", slam, report)

    def on_finish(self, slam):
        self._timed("on_finish", slam)

    def close(self):
        self._timed("close")


def one_run(ds, cfg, device, rrd=None, every=1):
    from lsw.slam.runner import run_sequence
    from lsw.slam.system import SLAM
    obs = None
    slam = SLAM(cfg, ds.intrinsics, device=device)
    if rrd is not None:
        from lsw.viz.rerun_log import RerunLogger
        obs = TimedObserver(RerunLogger.to_file(rrd, every=every))
        slam.add_observer(obs)
    t0 = time.perf_counter()
    run = run_sequence(slam, ds)
    if obs is not None:
        obs.close()
    wall = time.perf_counter() - t0
    rec = {"wall_s": wall, "frames": len(slam.results), "loop_wall_s": run.wall_s}
    if obs is not None:
        rec.update(logger_s=obs.seconds, logger_calls=obs.calls, rrd_bytes=Path(rrd).stat().st_size,
                   logger_fraction=obs.seconds / wall)
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default="tiny", choices=["tiny", "small", "bench"])
    ap.add_argument("--frames", type=int, default=None, help="frames of the sequence (default: the size's)")
    ap.add_argument("--config", default="demo", help="preset (default demo)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--every", type=int, default=1, help="RerunLogger every (default 1: the default level)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", default=None, help="folder for the scene and recordings (default: a temp folder)")
    ap.add_argument("--out", default=None, help="JSON (default bench_results/viz_overhead_<device>.json)")
    a = ap.parse_args(argv)
    import warp as wp
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    import rerun
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.io.synthetic import generate_sequence
    work = Path(a.work or tempfile.mkdtemp(prefix="lsw_bench_viz_"))
    work.mkdir(parents=True, exist_ok=True)
    scene = work / f"scene_{a.size}_{a.frames}"
    if not (scene / "scene.yaml").is_file():
        generate_sequence(scene, size=a.size, seed=0, frames=a.frames)
    ds = open_dataset(scene)
    cfg = load_config(a.config, overrides=a.overrides)
    one_run(ds, cfg, a.device, rrd=work / "warmup.rrd")     # warm-up: kernels compiled, modules imported
    without, with_ = [], []
    for i in range(a.repeat):
        without.append(one_run(ds, cfg, a.device))
        with_.append(one_run(ds, cfg, a.device, rrd=work / f"run_{i}.rrd", every=a.every))
        print(f"repeat {i}: without {without[-1]['wall_s']:.2f} s, with {with_[-1]['wall_s']:.2f} s "
              f"(logger {with_[-1]['logger_s']:.3f} s = {100 * with_[-1]['logger_fraction']:.2f} %)", file=sys.stderr)
    med = statistics.median
    w0, w1 = med(r["wall_s"] for r in without), med(r["wall_s"] for r in with_)
    res = {"what": "lsw run --rrd overhead (RerunLogger, default level every=1)", "device": str(wp.get_device(a.device)),
           "size": a.size, "frames": without[0]["frames"], "resolution": [ds.intrinsics.width, ds.intrinsics.height],
           "config": a.config, "overrides": a.overrides, "every": a.every, "repeat": a.repeat,
           "rerun_sdk": rerun.__version__, "python": platform.python_version(), "machine": platform.machine(),
           "logger_fraction_median": med(r["logger_fraction"] for r in with_),
           "logger_s_per_frame_median": med(r["logger_s"] / r["frames"] for r in with_),
           "wall_without_s_median": w0, "wall_with_s_median": w1, "wall_overhead": (w1 - w0) / w0,
           "rrd_bytes_per_frame": med(r["rrd_bytes"] / r["frames"] for r in with_),
           "target_fraction": 0.05, "runs_without": without, "runs_with": with_,
           "command": "python scripts/bench_viz.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    res["meets_target"] = res["logger_fraction_median"] <= 0.05
    dev = "cpu" if a.device == "cpu" else a.device.replace(":", "")
    out = Path(a.out or REPO / "bench_results" / f"viz_overhead_{dev}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"logger {100 * res['logger_fraction_median']:.2f} % of the run time (median), wall {w0:.2f} s → "
          f"{w1:.2f} s ({100 * res['wall_overhead']:+.1f} %), {res['rrd_bytes_per_frame'] / 1e3:.0f} kB/frame → {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
