#!/usr/bin/env python
"""Camera-model benchmark → JSON: the cost of colour registration (lsw.io.color_registration) per frame
and what ``lsw calibrate`` (lsw.io.calibration) estimates on a real unregistered sequence.

- registration: ``register_color`` on 640x480 7-Scenes frames (Warp kernels; first call = module load /
  compile, then ``--repeats`` calls per frame: median and p95), the NumPy reference once per frame, and
  the loader's ``ds[i]`` with the default colour camera vs ``color_camera="registered"`` (decode only);
- calibration: the estimate on ``--frames`` frames spread over the sequence (focal, principal point,
  translation, baseline), the edge-alignment scores of the depth camera (registered), the loader's
  default camera and the estimate, and the seconds it took; compared with the published figures
  (colour focal 525.5 px, 2.56 cm; Brachmann et al., ICCV 2021).

    python scripts/bench_camera_model.py --dataset /work/shared/data/7scenes-redkitchen-0-499 \\
        --out bench_results/camera_model_cpu.json

``--runs NAME=RUN_DIR ...`` instead: the ATE (rigid and Sim(3)) of those ``lsw run`` output folders (e.g. the
ones ``scripts/bench_slam.py --keep-outputs`` leaves) against the dataset's reference poses and against
``--reference`` (a TUM file; default the dataset's ``pgt-sfm-depth-camera.txt``, the SfM pseudo ground
truth), with the runs' keyframe depth L1 / PSNR / SSIM from their metrics.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:      # the lsw of this checkout, not an installed one
    sys.path.insert(0, str(REPO))

PUBLISHED = {"color_focal_px": 525.5, "baseline_m": 0.0256,
             "source": "Brachmann et al., On the Limits of Pseudo Ground Truth in Visual Camera Re-localisation, "
                       "ICCV 2021 (SfM pseudo ground truth colour focal; depth-to-colour offset 2.56 cm, 0.67 deg)"}


def _stats(xs) -> dict:
    xs = np.asarray(xs, float)
    return {"median_s": float(np.median(xs)), "p95_s": float(np.percentile(xs, 95)), "n": int(xs.size)}


def bench_registration(root: Path, n_frames: int, repeats: int, device: str) -> dict:
    from lsw.io.color_registration import register_color, register_color_reference
    from lsw.io.datasets import open_dataset

    ds = open_dataset(root)
    plain = open_dataset(root, color_camera="registered")
    idx = np.linspace(0, len(ds) - 1, n_frames).round().astype(int)
    t0 = time.perf_counter()
    rgb, depth = ds.read_stored(int(idx[0]))
    register_color(rgb, depth, ds.source_intrinsics, ds.color_camera, device=device)
    first = time.perf_counter() - t0
    kernel, reference, load_model, load_plain, valid = [], [], [], [], []
    for i in idx:
        rgb, depth = ds.read_stored(int(i))
        for _ in range(repeats):
            t = time.perf_counter()
            _, v = register_color(rgb, depth, ds.source_intrinsics, ds.color_camera, device=device)
            kernel.append(time.perf_counter() - t)
        valid.append(float(v.mean()))
        t = time.perf_counter()
        register_color_reference(rgb, depth, ds.source_intrinsics, ds.color_camera)
        reference.append(time.perf_counter() - t)
        t = time.perf_counter()
        ds[int(i)]
        load_model.append(time.perf_counter() - t)
        t = time.perf_counter()
        plain[int(i)]
        load_plain.append(time.perf_counter() - t)
    k = ds.source_intrinsics
    return {"dataset": str(root), "size": [k.width, k.height], "device": device, "frames": idx.tolist(),
            "first_call_s": first, "register_color": _stats(kernel), "numpy_reference": _stats(reference),
            "load_frame_with_model": _stats(load_model), "load_frame_registered": _stats(load_plain),
            "valid_fraction_mean": float(np.mean(valid)), "color_camera": ds.color_camera.source}


def bench_calibration(root: Path, n_frames: int) -> dict:
    from lsw.io.calibration import calibrate_color_camera, edge_score, sample_frames
    from lsw.io.datasets import open_dataset

    ds = open_dataset(root)
    used, frames = sample_frames(ds, n_frames)
    t = time.perf_counter()
    res = calibrate_color_camera(frames, ds.source_intrinsics)
    seconds = time.perf_counter() - t
    cam = res.camera
    k, T = cam.intrinsics, cam.T_color_depth
    centre = -T[:3, :3].T @ T[:3, 3]
    return {"frames": used, "seconds": seconds, "points": res.points, "evaluations": res.evaluations,
            "estimate": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "translation_m": T[:3, 3].tolist(),
                         "colour_centre_in_depth_m": centre.tolist(), "baseline_m": cam.baseline},
            "score": {"depth_camera_registered": res.score_initial,
                      "loader_default": edge_score(frames, ds.source_intrinsics, ds.color_camera),
                      "estimate": res.score},
            "vs_published": {**PUBLISHED, "focal_diff_px": k.fx - PUBLISHED["color_focal_px"],
                             "baseline_diff_m": cam.baseline - PUBLISHED["baseline_m"]}}


def slam_against_references(runs, root: Path, reference: Path | None) -> dict:
    """ATE of each run's trajectory.txt vs the dataset's poses and vs ``reference`` (TUM file)."""
    from lsw.eval.metrics import ate, associate
    from lsw.io.datasets import open_dataset
    from lsw.io.trajectory import read_tum_trajectory

    ds = open_dataset(root, color_camera="registered")
    refs = {"dataset_poses": (ds.timestamps, ds.gt_poses)}
    if reference is not None:
        refs[reference.name] = read_tum_trajectory(reference)
    out = {}
    for spec in runs:
        name, run_dir = spec.split("=", 1)
        run_dir = Path(run_dir)
        ts, est = read_tum_trajectory(run_dir / "trajectory.txt")
        m = json.loads((run_dir / "metrics.json").read_text())
        row = {"run_dir": str(run_dir), "color_camera": (m.get("color_camera") or {}).get("source", "registered"),
               "keyframe_render": {k: m["keyframe_render"][k] for k in ("psnr", "ssim", "depth_l1")}}
        for rname, (t_ref, P_ref) in refs.items():
            ia, ib = associate(ts, t_ref, max_dt=0.5 / 30)
            row[f"ate_{rname}"] = {kind: ate(est[ia], P_ref[ib], sim3=(kind == "sim3"))["rmse"]
                                   for kind in ("rigid", "sim3")} | {"n": int(len(ia))}
        out[name] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="/work/shared/data/7scenes-redkitchen-0-499")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--frames", type=int, default=10, help="frames timed for the registration (default 10)")
    ap.add_argument("--repeats", type=int, default=3, help="register_color calls per timed frame")
    ap.add_argument("--calibrate-frames", type=int, default=20, help="frames of the calibration (0: skip it)")
    ap.add_argument("--out", default="bench_results/camera_model_cpu.json")
    ap.add_argument("--runs", nargs="+", default=None, metavar="NAME=RUN_DIR",
                    help="instead: ATE of these lsw run folders against both references")
    ap.add_argument("--reference", default=None, help="second reference (TUM file; default "
                    "DATASET/pgt-sfm-depth-camera.txt if present)")
    args = ap.parse_args(argv)
    if args.runs:
        root = Path(args.dataset)
        ref = Path(args.reference) if args.reference else root / "pgt-sfm-depth-camera.txt"
        table = slam_against_references(args.runs, root, ref if ref.is_file() else None)
        from lsw.io.atomic import atomic_write_text
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out), json.dumps({"command": "python scripts/bench_camera_model.py " + " ".join(
            argv or sys.argv[1:]), "runs": table}, indent=1) + "\n")
        for name, row in table.items():
            print(name, json.dumps({k: v for k, v in row.items() if k != "run_dir"}))
        return 0
    import warp as wp
    wp.config.quiet = True
    wp.init()
    root = Path(args.dataset)
    result = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": platform.processor() or
              platform.machine(), "cpu_count": os.cpu_count(), "load_average_at_start": list(os.getloadavg()),
              "command": "python scripts/bench_camera_model.py " + " ".join(argv or sys.argv[1:]),
              "registration": bench_registration(root, args.frames, args.repeats, args.device)}
    if args.calibrate_frames > 0:
        result["calibration"] = bench_calibration(root, args.calibrate_frames)
    result["load_average_at_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from lsw.io.atomic import atomic_write_text
    atomic_write_text(out, json.dumps(result, indent=1) + "\n")
    r = result["registration"]
    print(f"register_color {r['size'][0]}x{r['size'][1]} on {args.device}: median {1000 * r['register_color']['median_s']:.1f} ms "
          f"(NumPy reference {1000 * r['numpy_reference']['median_s']:.0f} ms; frame load {1000 * r['load_frame_with_model']['median_s']:.1f} "
          f"vs {1000 * r['load_frame_registered']['median_s']:.1f} ms registered)")
    if "calibration" in result:
        c = result["calibration"]
        e = c["estimate"]
        print(f"calibrate: f {e['fx']:.2f} px, baseline {100 * e['baseline_m']:.2f} cm (published 525.5 px, 2.56 cm), "
              f"scores {c['score']}, {c['seconds']:.1f} s")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
