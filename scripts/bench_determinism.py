#!/usr/bin/env python
"""Run-to-run determinism of SLAM runs (issue 13) → JSON: the same synthetic sequence run ``--repeats`` times
in one process with ``run.deterministic`` off and on, per tracker config; the trajectory difference of
every repeat to the first (max / mean translation in mm and rotation in degrees over the frames, whether
bit-identical, whether every submap's Gaussians are bit-identical) and the speed cost of the mode
(median wall time of the repeats, on / off).

    python scripts/bench_determinism.py --device cuda:0 --out bench_results/determinism_h100.json
    python scripts/bench_determinism.py --device cpu --size tiny --frames 10 --repeats 2 --out /tmp/det.json

Configs (``--config NAME=PRESET[,key=value,...]``, repeatable; default ``gn=synthetic`` (the fast front end:
Gauss-Newton tracking) and ``adam=synthetic,tracking.method=adam`` (the paper's Adam tracking through the
rasteriser adjoint)). Each (config, mode) first runs ``--warmup-frames`` frames once (kernel compilation,
CUDA graph capture), so the timed repeats are warm. On the CPU both modes are deterministic (Warp runs a
CPU launch on one thread); on CUDA only the deterministic mode is expected to be (see README, "Determinism").
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from scripts.bench_slam import (_git_state, _log, _portable, _quiet_warp, parse_config_spec,  # noqa: E402
                                resolve_dataset)

DEFAULT_CONFIGS = ("gn=synthetic", "adam=synthetic,tracking.method=adam")


def trajectory_difference(a: np.ndarray, b: np.ndarray) -> dict:
    """Per-frame difference of two (N,4,4) c2w trajectories: translation (mm) and rotation angle (deg) of
    a_i⁻¹ b_i, max and mean over the frames, and whether they are bit-identical."""
    from lsw.geometry import invert_pose, rotation_angle_deg
    if a.shape != b.shape:
        return {"comparable": False, "frames": [int(a.shape[0]), int(b.shape[0])]}
    t_mm = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1) * 1e3
    r_deg = np.array([rotation_angle_deg((invert_pose(x) @ y)[:3, :3]) for x, y in zip(a, b)])
    first = int(np.flatnonzero((t_mm > 0) | (r_deg > 0))[0]) if np.any((t_mm > 0) | (r_deg > 0)) else None
    return {"comparable": True, "bit_identical": bool(np.array_equal(a, b)),
            "translation_mm_max": float(t_mm.max()), "translation_mm_mean": float(t_mm.mean()),
            "rotation_deg_max": float(r_deg.max()), "rotation_deg_mean": float(r_deg.mean()),
            "first_differing_frame": first}


def maps_identical(a, b) -> bool:
    if len(a.submaps) != len(b.submaps):
        return False
    for sa, sb in zip(a.submaps, b.submaps):
        ga, gb = sa.host_gaussians(), sb.host_gaussians()
        if set(ga) != set(gb) or not all(np.array_equal(ga[k], gb[k]) for k in ga):
            return False
    return True


def run_once(dataset_path, preset, overrides, device, max_frames=None):
    """One SLAM run (``SLAM.run`` over the dataset, no output files): (slam, wall seconds)."""
    import warp as wp
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    ds = open_dataset(dataset_path, max_frames=max_frames)
    cfg = load_config(preset, overrides=list(overrides))
    slam = SLAM(cfg, ds.intrinsics, device=device)
    t0 = time.perf_counter()
    slam.run(ds)
    wp.synchronize_device(device)
    return slam, time.perf_counter() - t0


def measure(args, dataset_path, spec: dict) -> dict:
    rows, first = {}, {}
    for mode in ("off", "on"):
        overrides = list(args.overrides) + list(spec["overrides"]) + [f"run.deterministic={'true' if mode == 'on' else 'false'}"]
        if args.warmup_frames:
            run_once(dataset_path, spec["preset"], overrides, args.device, max_frames=args.warmup_frames)
        runs, walls = [], []
        for k in range(args.repeats):
            slam, wall = run_once(dataset_path, spec["preset"], overrides, args.device, max_frames=args.frames)
            runs.append(slam)
            walls.append(wall)
            _log(f"{spec['name']} deterministic={mode}: repeat {k + 1}/{args.repeats} {len(slam.results)} frames "
                 f"in {wall:.1f} s")
        ref = runs[0].trajectory()[1]
        first[mode] = ref
        diffs = [trajectory_difference(ref, r.trajectory()[1]) for r in runs[1:]]
        for d, r in zip(diffs, runs[1:]):
            d["maps_bit_identical"] = maps_identical(runs[0], r)
        frames = len(runs[0].results)
        rows[mode] = {"overrides": overrides, "frames": frames, "submaps": len(runs[0].submaps),
                      "wall_s": walls, "wall_s_median": float(np.median(walls)),
                      "fps_median": frames / float(np.median(walls)),
                      "vs_first_repeat": diffs,
                      "all_bit_identical": all(d.get("bit_identical") and d.get("maps_bit_identical") for d in diffs),
                      "translation_mm_max": max((d.get("translation_mm_max", float("nan")) for d in diffs), default=None),
                      "rotation_deg_max": max((d.get("rotation_deg_max", float("nan")) for d in diffs), default=None)}
    on, off = rows["on"], rows["off"]
    rows["speed_cost"] = {"wall_on_over_off": on["wall_s_median"] / off["wall_s_median"],
                          "fps_off": off["fps_median"], "fps_on": on["fps_median"]}
    # the two modes' first repeats (on CUDA they differ by the reductions' rounding; on the CPU the switch
    # leaves every launch as it is, so they are equal)
    rows["off_vs_on_first_repeat"] = trajectory_difference(first["off"], first["on"])
    return rows


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--device", default="cuda:0", help="Warp device (default %(default)s)")
    ap.add_argument("--size", default="small", choices=("tiny", "small", "bench"),
                    help="synthetic sequence size (default %(default)s: 160x120, 60 frames)")
    ap.add_argument("--frames", type=int, default=None, help="frames per run (default: the size's length)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per (config, mode) (default %(default)s)")
    ap.add_argument("--warmup-frames", type=int, default=5, help="untimed warm-up run length (0: none)")
    ap.add_argument("--config", dest="configs", action="append", default=None, metavar="NAME=PRESET[,k=v,...]",
                    help=f"repeatable; default {' '.join(DEFAULT_CONFIGS)}")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every run (repeatable)")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "lsw_bench_slam"),
                    help="scenes/ go here (default %(default)s)")
    ap.add_argument("--out", default="bench_results/determinism.json", help="JSON output (default %(default)s)")
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.repeats < 2:
        raise SystemExit("--repeats must be >= 2")
    if args.frames is not None and args.frames < 2:
        raise SystemExit("--frames must be >= 2")
    import warp as wp
    _quiet_warp(wp)
    wp.init()
    dev = wp.get_device(args.device)
    git_state = _git_state()
    synth = dict(size=args.size, seed=0, holes=False, frames=None)
    info = resolve_dataset({"name": args.size, "path": None, "preset": None}, Path(args.work), args.device, 0, synth)
    specs = [parse_config_spec(c) for c in (args.configs or DEFAULT_CONFIGS)]
    results = {s["name"]: {"preset": s["preset"], "overrides": s["overrides"], **measure(args, info["path"], s)}
               for s in specs}
    doc = {"benchmark": "determinism",
           "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": ["python", "scripts/bench_determinism.py", *argv],
           "device": str(dev), "device_name": getattr(dev, "name", str(dev)), "warp_version": wp.__version__,
           "python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
           "git": git_state, "dataset": {**info, "path": _portable(info["path"])}, "frames": args.frames,
           "repeats": args.repeats, "warmup_frames": args.warmup_frames, "configs": results,
           "notes": {"vs_first_repeat": "each later repeat against the first: translation ‖t_a − t_b‖ (mm) and "
                                        "rotation angle of R_aᵀR_b (deg) per frame, max / mean over the frames",
                     "speed_cost": "median wall time of the repeats, deterministic on / off (warm: after the "
                                   "warm-up run)"}}
    from lsw.eval.report import jsonable
    from lsw.io.atomic import atomic_write_text
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    print(f"determinism on {doc['device_name']} ({args.size}, {args.repeats} repeats):")
    for name, r in results.items():
        for mode in ("off", "on"):
            m = r[mode]
            print(f"  {name} deterministic={mode}: bit-identical {m['all_bit_identical']}, max diff "
                  f"{m['translation_mm_max']:.3g} mm / {m['rotation_deg_max']:.3g} deg, {m['fps_median']:.2f} frames/s")
        print(f"  {name}: deterministic costs {r['speed_cost']['wall_on_over_off']:.2f}x the wall time")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
