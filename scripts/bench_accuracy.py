#!/usr/bin/env python
"""Trajectory-accuracy benchmark → JSON: lsw beside two classic dense RGB-D trackers, on the same frames, in one run.

Methods (``--methods``, comma separated; default all):

* ``lsw-fast``: the preset ``lsw run`` picks for the dataset (lsw.cli.run.default_preset, e.g. ``tum``);
* ``lsw-paper``: that preset's ``-paper`` twin (e.g. ``tum-paper``); ``lsw-cpu``: the ``cpu`` preset;
* ``open3d``: Open3D's frame-to-model TSDF tracker (``open3d.t.pipelines.slam.Model``: track_frame_to_model,
  integrate, synthesize_model_frame — its examples' dense_slam.py with that script's default settings:
  voxel 3/512 m, 16³ blocks, 40000 blocks, depth 0.1–3 m, odometry distance 0.07 m, truncation 8 voxels);
  ``--o3d-downscale K`` feeds it every K-th pixel (intrinsics scaled) where the full 640x480 is too slow;
* ``opencv``: OpenCV 5 RGB-D odometry (``cv2.Odometry``, RGB + depth, frame to frame, chained;
  lsw.slam.frontend.odometry.rgbd_odometry); a failed pair keeps the previous motion.
A missing peer (``pip install "lsw[bench]"``) is reported in one line and recorded as skipped; the others run.

Datasets (``--datasets NAME=PATH``, repeatable or comma separated): any folder lsw opens. References: the
dataset's own poses (``gt``; exact for lsw synth and the sensor-like benchmark, KinectFusion for 7-Scenes) and,
where the folder holds ``pgt-sfm-depth-camera.txt`` (TUM lines), that SfM pseudo ground truth (``sfm-pgt``),
associated by timestamp. Per (dataset, method, reference) lsw.eval.metrics.trajectory_errors: ATE RMSE after
SE(3) and Sim(3) alignment, the Sim(3) scale, drift over 30-frame windows (relative pose error), per-100-frame
errors; per (dataset, method): FPS (frames / seconds of the method's own loop, images loaded beforehand for
the peers, as lsw run loads them), tracking failures, lsw's keyframe depth L1.

    python scripts/bench_accuracy.py --device cpu --methods lsw-cpu,open3d,opencv \\
        --datasets sensor=/tmp/kinect1_redkitchen --out bench_results/accuracy_sensor_cpu.json
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

METHODS = ("lsw-fast", "lsw-paper", "lsw-cpu", "open3d", "opencv")
PGT_FILE = "pgt-sfm-depth-camera.txt"
DEFAULT_OUT = "bench_results/accuracy.json"


def _log(msg: str) -> None:
    print(f"bench_accuracy: {msg}", file=sys.stderr, flush=True)


class PeerMissing(RuntimeError):
    """A peer method's package is not installed (one-line message naming the extra)."""


# ------------------------------------------------------------------------------------------------ methods
def run_lsw(ds, preset: str, device: str, overrides) -> dict:
    """lsw's SLAM (lsw.cli.run.run_slam, no outputs written) with ``preset`` → trajectory and figures."""
    from lsw.cli.run import run_slam
    from lsw.config import load_config

    cfg = load_config(preset, overrides=list(overrides))
    slam, m = run_slam(ds, cfg, device=device, progress=False, out=None)
    ts, c2w = slam.trajectory()
    return {"timestamps": ts, "c2w": c2w, "seconds": float(m["wall_s"]), "preset": preset, "overrides": list(overrides),
            "keyframes": int(m["keyframes"]), "tracking_failures": len(m["tracking_failures"]),
            "keyframe_depth_l1_m": m["keyframe_render"]["depth_l1"], "keyframe_psnr": m["keyframe_render"]["psnr"]}


def _frames(ds, downscale: int = 1):
    """All frames as (rgb uint8 (H,W,3), depth float32 m, timestamp), every ``downscale``-th pixel."""
    out = []
    for fr in ds:
        rgb = np.round(np.clip(fr.rgb, 0, 1) * 255).astype(np.uint8)[::downscale, ::downscale]
        out.append((np.ascontiguousarray(rgb), np.ascontiguousarray(fr.depth[::downscale, ::downscale]),
                    float(fr.timestamp)))
    return out


def run_open3d(ds, device: str, downscale: int = 1) -> dict:
    """Open3D's frame-to-model tracker (dense_slam.py's loop and default settings) → trajectory."""
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError as e:
        raise PeerMissing(f"open3d is not installed ({e}); pip install \"lsw[bench]\"") from None
    K = ds.intrinsics
    frames = _frames(ds, downscale)
    s = 1.0 / downscale
    intr = o3c.Tensor(np.array([[K.fx * s, 0, K.cx * s], [0, K.fy * s, K.cy * s], [0, 0, 1]]), o3c.float64)
    dev = o3c.Device("CUDA:0" if str(device).startswith("cuda") else "CPU:0")
    voxel, block_res, blocks, depth_scale = 3.0 / 512, 16, 40000, 1000.0
    depth_min, depth_max, dist_thr, trunc_mult = 0.1, 3.0, 0.07, 8.0
    T = o3c.Tensor(np.eye(4), o3c.float64)
    model = o3d.t.pipelines.slam.Model(voxel, block_res, blocks, T, dev)
    H, W = frames[0][1].shape
    inp = o3d.t.pipelines.slam.Frame(H, W, intr, dev)
    ray = o3d.t.pipelines.slam.Frame(H, W, intr, dev)
    poses, failures = [], 0
    t0 = time.perf_counter()
    for i, (rgb, depth, _) in enumerate(frames):
        d16 = np.round(np.clip(depth, 0, 65.0) * depth_scale).astype(np.uint16)
        inp.set_data_from_image("depth", o3d.t.geometry.Image(o3c.Tensor(d16)).to(dev))
        inp.set_data_from_image("color", o3d.t.geometry.Image(o3c.Tensor(rgb)).to(dev))
        if i > 0:
            try:
                res = model.track_frame_to_model(inp, ray, depth_scale, depth_max, dist_thr)
                T = T @ res.transformation
            except RuntimeError as e:   # Open3D raises when too few correspondences
                failures += 1
                _log(f"open3d: frame {i}: tracking failed ({str(e).splitlines()[0][:80]}); pose kept")
        poses.append(T.cpu().numpy().astype(np.float64))
        model.update_frame_pose(i, T)
        model.integrate(inp, depth_scale, depth_max, trunc_mult)
        model.synthesize_model_frame(ray, depth_scale, depth_min, depth_max, trunc_mult, False)
    return {"timestamps": np.array([f[2] for f in frames]), "c2w": np.stack(poses),
            "seconds": time.perf_counter() - t0, "tracking_failures": failures, "downscale": int(downscale),
            "settings": {"voxel_m": voxel, "block_resolution": block_res, "block_count": blocks,
                         "depth_min_m": depth_min, "depth_max_m": depth_max, "odometry_distance_thr_m": dist_thr,
                         "trunc_voxel_multiplier": trunc_mult, "open3d": o3d.__version__}}


def run_opencv(ds) -> dict:
    """OpenCV 5 RGB-D odometry frame to frame (cv2.Odometry RGB_DEPTH), chained → trajectory."""
    try:
        import cv2
    except ImportError as e:
        raise PeerMissing(f"opencv is not installed ({e}); pip install opencv-python-headless") from None
    if not hasattr(cv2, "Odometry"):
        raise PeerMissing(f"OpenCV {cv2.__version__} has no cv2.Odometry (needs OpenCV 5)")
    from lsw.slam.frontend.odometry import rgbd_odometry

    frames = [(fr.rgb, fr.depth, float(fr.timestamp)) for fr in ds]
    c2w = [np.eye(4)]
    motion, failures = np.eye(4), 0
    t0 = time.perf_counter()
    for (rgb0, d0, _), (rgb1, d1, _) in zip(frames[:-1], frames[1:]):
        T = rgbd_odometry(rgb0, d0, rgb1, d1, ds.intrinsics)
        if T is None:
            failures += 1
        else:
            motion = T
        c2w.append(c2w[-1] @ motion)
    return {"timestamps": np.array([f[2] for f in frames]), "c2w": np.stack(c2w),
            "seconds": time.perf_counter() - t0, "tracking_failures": failures, "opencv": cv2.__version__}


def run_method(name: str, ds, args) -> dict:
    from lsw.cli.run import default_preset

    if name.startswith("lsw-"):
        preset = {"lsw-fast": default_preset(ds), "lsw-cpu": "cpu"}.get(name, f"{default_preset(ds)}-paper")
        return run_lsw(ds, preset, args.device, args.set)
    if name == "open3d":
        return run_open3d(ds, args.device, args.o3d_downscale)
    return run_opencv(ds)


# ---------------------------------------------------------------------------------------------- references
def references(ds) -> dict:
    """name → (timestamps (M,), c2w (M,4,4)): the dataset's poses and, if present, the SfM pGT file."""
    from lsw.io.trajectory import read_tum_trajectory

    refs = {}
    gt = ds.gt_poses
    if gt is not None:
        ok = np.isfinite(gt).all(axis=(1, 2))
        refs["gt"] = (ds.timestamps[ok], gt[ok])
    pgt = Path(ds.root) / PGT_FILE
    if pgt.is_file():
        refs["sfm-pgt"] = read_tum_trajectory(pgt)
    return refs


def evaluate(run: dict, refs: dict, window: int, segment: int) -> dict:
    from lsw.eval.metrics import associate, trajectory_errors

    out = {}
    for name, (t_ref, T_ref) in refs.items():
        ia, ib = associate(run["timestamps"], t_ref, max_dt=0.02)
        if len(ia) < 3:
            out[name] = {"error": f"only {len(ia)} poses associate with the reference"}
            continue
        out[name] = trajectory_errors(run["c2w"][ia], T_ref[ib], window=window, segment=segment)
    return out


def bench_dataset(name: str, path: str, methods, args) -> dict:
    from lsw.config import load_config
    from lsw.io.color_camera import color_camera_choice
    from lsw.io.datasets import open_dataset

    # the frames every method gets: opened with the colour camera that the input.* of --set name (as lsw run does)
    camera = color_camera_choice(load_config("base", overrides=[o for o in args.set if o.startswith("input.")]).input)
    ds = open_dataset(path, max_frames=args.max_frames, color_camera=camera)
    refs = references(ds)
    entry = {"path": str(Path(path).resolve()), "kind": ds.kind, "frames": len(ds),
             "resolution": [ds.intrinsics.width, ds.intrinsics.height], "references": sorted(refs),
             "color_camera": ds.color_camera.source if ds.color_camera is not None else "registered", "methods": {}}
    for m in methods:
        _log(f"{name}: {m} on {len(ds)} frames ...")
        try:
            run = run_method(m, ds, args)
        except PeerMissing as e:
            _log(f"{m}: skipped — {e}")
            entry["methods"][m] = {"skipped": str(e)}
            continue
        figures = {k: v for k, v in run.items() if k not in ("timestamps", "c2w")}
        figures["fps"] = len(run["c2w"]) / run["seconds"] if run["seconds"] > 0 else None
        figures["accuracy"] = evaluate(run, refs, args.window, args.segment)
        entry["methods"][m] = figures
        if args.trajectories:
            from lsw.io.trajectory import write_tum_trajectory

            Path(args.trajectories).mkdir(parents=True, exist_ok=True)
            write_tum_trajectory(Path(args.trajectories) / f"{name}_{m}.txt", run["timestamps"], run["c2w"])
        acc = figures["accuracy"].get("gt", {})
        if "ate_rigid" in acc:
            _log(f"{name}: {m}: ATE {acc['ate_rigid']['rmse'] * 100:.2f} cm rigid, "
                 f"{acc['ate_sim3']['rmse'] * 100:.2f} cm Sim(3), {figures['fps']:.2f} FPS")
    return entry


# ------------------------------------------------------------------------------------------------- output
def _cm(x):
    return "-" if x is None else f"{x * 100:.2f}"


def table_rows(doc: dict) -> list:
    """One row per (dataset, method, reference): the figures the docs' table shows."""
    rows = []
    for dname, d in doc["datasets"].items():
        for m, r in d["methods"].items():
            if "skipped" in r:
                rows.append([dname, m, "-", "skipped: " + r["skipped"]])
                continue
            for ref, a in r["accuracy"].items():
                if "error" in a:
                    rows.append([dname, m, ref, a["error"]])
                    continue
                segs = " ".join(_cm(s["global_rmse"]) for s in a["segments"])
                label = m + "".join(f" {o}" for o in r.get("overrides", []))
                rows.append([dname, label, ref, _cm(a["ate_rigid"]["rmse"]), _cm(a["ate_sim3"]["rmse"]),
                             f"{a['ate_sim3']['scale']:.4f}", _cm(a["drift"]["trans_rmse"]),
                             f"{a['drift']['rot_rmse']:.2f}", segs, _cm(r.get("keyframe_depth_l1_m")),
                             f"{r['fps']:.2f}" if r.get("fps") else "-"])
    return rows


def print_table(doc: dict) -> None:
    head = ["dataset", "method", "ref", "ATE SE3 cm", "ATE Sim3 cm", "scale", "drift30 cm", "drift30 deg",
            "per-100 cm", "kf depth L1 cm", "FPS"]
    rows = table_rows(doc)
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r + [""] * (len(head) - len(r))) + " |")


def parse_datasets(specs) -> dict:
    out = {}
    for spec in specs:
        for item in filter(None, spec.split(",")):
            if "=" not in item:
                raise SystemExit(f"bench_accuracy: --datasets expects NAME=PATH, got {item!r}")
            name, path = item.split("=", 1)
            if not Path(path).exists():
                raise SystemExit(f"bench_accuracy: dataset {name}: {path} does not exist")
            out[name] = path
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--datasets", action="append", default=[], metavar="NAME=PATH",
                   help="dataset folders (repeatable or comma separated)")
    p.add_argument("--table", nargs="+", default=None, metavar="JSON",
                   help="only print the table of earlier results (no runs)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma separated subset of {', '.join(METHODS)}")
    p.add_argument("--device", default="cpu", help="Warp device for lsw (cpu, cuda:0); CUDA:0 for Open3D if cuda")
    p.add_argument("--max-frames", type=int, default=None, help="use the first N frames of each dataset")
    p.add_argument("--window", type=int, default=30, help="drift window [frames] (default 30)")
    p.add_argument("--segment", type=int, default=100, help="per-segment error chunk [frames] (default 100)")
    p.add_argument("--o3d-downscale", type=int, default=1, help="feed Open3D every K-th pixel (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="lsw config override")
    p.add_argument("--trajectories", default=None, metavar="DIR", help="also write each trajectory (TUM) here")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"JSON output (default {DEFAULT_OUT})")
    return p


def main(argv=None) -> int:
    import warp as wp

    from lsw.eval.report import jsonable

    args = build_parser().parse_args(argv)
    if args.table:
        for path in args.table:
            print_table(json.loads(Path(path).read_text()))
        return 0
    if not args.datasets:
        raise SystemExit("bench_accuracy: give --datasets NAME=PATH (or --table JSON)")
    wp.config.quiet = True
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise SystemExit(f"bench_accuracy: unknown method(s) {bad}; choose from {', '.join(METHODS)}")
    if args.max_frames is not None and args.max_frames < 3 or args.o3d_downscale < 1:
        raise SystemExit("bench_accuracy: --max-frames must be >= 3 and --o3d-downscale >= 1")
    datasets = parse_datasets(args.datasets)
    doc = {"benchmark": "accuracy", "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": ["python", "scripts/bench_accuracy.py", *(argv if argv is not None else sys.argv[1:])],
           "device": args.device, "cpu_count": os.cpu_count(), "platform": platform.platform(),
           "python": platform.python_version(), "methods": methods, "window": args.window, "segment": args.segment,
           "datasets": {}}
    for name, path in datasets.items():
        doc["datasets"][name] = bench_dataset(name, path, methods, args)
    doc["load_average_at_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False))
    print_table(doc)
    _log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
