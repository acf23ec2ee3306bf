#!/usr/bin/env python
"""Front-end targets (issue 4) → JSON: the SLAM front end (loop closure off) on

  * the synthetic loop scene ("bench", 640×480, exact ground truth; generated if missing):
    ATE RMSE ≤ 1 cm, keyframe PSNR ≥ 30 dB;
  * the 50 real 7-Scenes frames in ../shared/data/7scenes-redkitchen-150-199: ATE ≤ 2 cm;
  * timing (GPU, 640×480, TUM-preset iterations): tracking ≤ 0.1 s/frame, mapping ≤ 0.15 s/keyframe.

    python scripts/eval_frontend.py --device cuda:0 --out frontend.json
    python scripts/eval_frontend.py --device cpu --downscale 4 --max-frames 60 --out frontend_cpu.json

Each JSON entry records what was measured (resolution, frames, preset, iterations, device), so a
reduced CPU run is never mistaken for the full target run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SEVEN_SCENES = SHARED / "data" / "7scenes-redkitchen-150-199"


def _summary(m: dict, cfg) -> dict:
    t = m["timing"]
    per = t["per_frame"]
    return {
        "frames": m["frames"], "keyframes": m["keyframes"], "submaps": m["submaps"], "gaussians": m["gaussians"],
        "resolution": m["resolution"], "preset": cfg.name,
        "tracking_iterations": cfg.tracking.iterations, "mapping_iterations": cfg.mapping.iterations,
        "ate_rmse_m": (m.get("ate") or {}).get("rmse"),
        "keyframe_psnr_db": m["keyframe_render"]["psnr"], "keyframe_ssim": m["keyframe_render"]["ssim"],
        "keyframe_depth_l1_m": m["keyframe_render"]["depth_l1"],
        "tracking_s_mean": t["tracking_s_mean"], "mapping_s_mean": t["mapping_s_mean"],
        # steady state: without the first frames (Warp module compile / load on first use)
        "tracking_s_median": _median([p["tracking_s"] for p in per[1:]]),
        "mapping_s_median": _median([p["mapping_s"] for p in per if p["keyframe"]][1:]),
        "tracking_s_per_frame": [p["tracking_s"] for p in per],
        "mapping_s_per_keyframe": [p["mapping_s"] for p in per if p["keyframe"]],
        "tracking_failures": m["tracking_failures"], "wall_s": m["wall_s"],
    }


def _median(xs):
    import numpy as np
    return float(np.median(xs)) if xs else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="frontend_eval.json")
    ap.add_argument("--scene-dir", default="/tmp/lsw_synthetic_bench",
                    help="where the synthetic bench scene is (generated there if missing)")
    ap.add_argument("--size", default="bench", help="synthetic size: bench (640×480) | small | tiny")
    ap.add_argument("--synthetic-preset", default="synthetic")
    ap.add_argument("--sevenscenes-preset", default="tum")
    ap.add_argument("--sevenscenes-dir", default=str(SEVEN_SCENES),
                    help="the 7-Scenes frame folder (default: ../shared/data/7scenes-redkitchen-150-199)")
    ap.add_argument("--downscale", type=int, default=1, help="image downscale for both runs (CPU)")
    ap.add_argument("--max-frames", type=int, default=None, help="limit the synthetic run")
    ap.add_argument("--skip", choices=["synthetic", "7scenes"], action="append", default=[])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)

    import warp as wp
    wp.config.quiet = True
    wp.init()
    from lsw.cli.run import run_slam
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset

    overrides = ["loop.enabled=false", f"run.downscale={args.downscale}"] + list(args.overrides)
    report = {"device": str(wp.get_device(args.device)), "downscale": args.downscale,
              "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "targets": {}, "runs": {}}
    if wp.get_device(args.device).is_cuda:
        report["device_name"] = wp.get_device(args.device).name

    if "synthetic" not in args.skip:
        scene = Path(args.scene_dir)
        if not (scene / "rgb.txt").is_file():
            from lsw.io.synthetic import generate_sequence
            print(f"generating synthetic '{args.size}' scene in {scene} ...", file=sys.stderr)
            generate_sequence(scene, size=args.size, seed=0)
        ds = open_dataset(scene, max_frames=args.max_frames)
        cfg = load_config(args.synthetic_preset, overrides=overrides)
        _, m = run_slam(ds, cfg, device=args.device, progress=True)
        s = _summary(m, cfg)
        report["runs"]["synthetic"] = s
        report["targets"]["synthetic_ate_le_1cm"] = s["ate_rmse_m"] is not None and s["ate_rmse_m"] <= 0.01
        report["targets"]["synthetic_psnr_ge_30db"] = s["keyframe_psnr_db"] is not None and s["keyframe_psnr_db"] >= 30

    if "7scenes" not in args.skip:
        seven = Path(args.sevenscenes_dir)
        if not seven.is_dir():
            print(f"{seven} missing; skipping 7-Scenes", file=sys.stderr)
        else:
            ds = open_dataset(seven)
            cfg = load_config(args.sevenscenes_preset, overrides=overrides)
            _, m = run_slam(ds, cfg, device=args.device, progress=True)
            s = _summary(m, cfg)
            report["runs"]["7scenes"] = s
            report["targets"]["7scenes_ate_le_2cm"] = s["ate_rmse_m"] is not None and s["ate_rmse_m"] <= 0.02
            full = s["resolution"] == [640, 480] and cfg.name == "tum"
            if full and report["device"].startswith("cuda"):
                report["targets"]["tracking_le_0.1s"] = s["tracking_s_median"] <= 0.1
                report["targets"]["mapping_le_0.15s"] = s["mapping_s_median"] is not None and s["mapping_s_median"] <= 0.15

    Path(args.out).write_text(json.dumps(report, indent=1))
    brief = {k: v for k, v in report.items() if k != "runs"}
    brief["runs"] = {k: {kk: vv for kk, vv in v.items() if not kk.endswith(("per_frame", "per_keyframe"))}
                     for k, v in report["runs"].items()}
    print(json.dumps(brief, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
