#!/usr/bin/env python
"""Loop-closure targets (issue 5) → JSON: SLAM on the synthetic loop scene with loop closure on or off.

Per run: final ATE RMSE, loop edges found/kept, and for every registration attempted: the wall time
and its error against the ground-truth relative transform between the two submaps' drifted frames.
That reference is T_PQ* = D_Q · D_P⁻¹, where D_s (world-of-submap ← ground-truth world) is the rigid
average of T_local_i · G_i⁻¹ over the frames i tracked in submap s (T_local: lsw's submap-local
estimate; G: ground truth).

    python scripts/eval_loop_closure.py --device cuda:0 --loop on  --out bench_out/lc_on.json
    python scripts/eval_loop_closure.py --device cuda:0 --loop off --out bench_out/lc_off.json
    python scripts/eval_loop_closure.py --merge bench_out/lc_on.json bench_out/lc_off.json --out bench_out/loop_closure.json

Targets (bench scene, 640×480): ATE with loop closure ≤ 0.7 × ATE without and ≤ 0.5 cm; a true loop's
registration within 1 cm / 0.5°; registration ≤ 0.2 s per edge on an H100.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def submap_drift(slam, gts) -> dict:
    """{submap id: D_s (4,4)} with T_local ≈ D_s · G for the frames tracked in submap s."""
    from lsw.geometry import invert_pose, project_to_so3
    groups: dict = {}
    for s_idx, T_loc, G in zip(slam._frame_submap, slam._local_c2w, gts):
        if G is None:
            continue
        groups.setdefault(slam.submaps[s_idx].id, []).append(T_loc @ invert_pose(G))
    out = {}
    for sid, Ds in groups.items():
        Ds = np.stack(Ds)
        D = np.eye(4)
        D[:3, :3] = project_to_so3(Ds[:, :3, :3].mean(axis=0))
        D[:3, 3] = Ds[:, :3, 3].mean(axis=0)
        out[sid] = D
    return out


def run(args) -> dict:
    import warp as wp

    import lsw.slam.loop.registration.register as registration
    from lsw.cli.run import run_slam
    from lsw.geometry import invert_pose, rotation_angle_deg
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.io.synthetic import generate_sequence

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    scene = Path(args.scene_dir)
    if not (scene / "groundtruth.txt").is_file():
        t0 = time.perf_counter()
        generate_sequence(scene, size=args.size, seed=args.seed, device=args.device, overwrite=True)
        print(f"generated {args.size} scene in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    ds = open_dataset(scene, max_frames=args.max_frames)
    overrides = list(args.overrides) + [f"loop.enabled={'true' if args.loop == 'on' else 'false'}"]
    cfg = load_config(args.preset, overrides=overrides)

    attempts = []
    real_register = registration.register_submaps

    def timed_register(P, Q, intrinsics, cfg_reg=None, device=None, **kw):
        if device is not None:
            wp.synchronize_device(device)
        t0 = time.perf_counter()
        res = real_register(P, Q, intrinsics, cfg_reg, device=device, **kw)
        if device is not None:
            wp.synchronize_device(device)
        attempts.append({"P": P.id, "Q": Q.id, "seconds": time.perf_counter() - t0, "success": bool(res.success),
                         "T_PQ": np.asarray(res.T_PQ).tolist(), "residual": float(res.residual),
                         "message": getattr(res, "message", "")})
        return res

    registration.register_submaps = timed_register
    t0 = time.perf_counter()
    slam, m = run_slam(ds, cfg, device=args.device, progress=False, out=None)
    wall = time.perf_counter() - t0
    registration.register_submaps = real_register

    gts = list(ds.gt_poses) if hasattr(ds, "gt_poses") else [ds[i].c2w_gt for i in range(len(ds))]
    D = submap_drift(slam, gts)
    for a in attempts:
        if a["P"] in D and a["Q"] in D:
            T_true = D[a["Q"]] @ invert_pose(D[a["P"]])
            E = invert_pose(T_true) @ np.asarray(a["T_PQ"])
            a["error_cm"] = float(np.linalg.norm(E[:3, 3]) * 100)
            a["error_deg"] = rotation_angle_deg(E[:3, :3])
    kept = []
    if slam.loop_closer is not None:
        kept = [{"P": e.P, "Q": e.Q, "kept": bool(e.kept), "residual": e.residual}
                for e in slam.loop_closer.loop_edges]
    ok = [a for a in attempts if a["success"]]
    return {
        "loop": args.loop, "device": slam.device, "scene": str(scene), "size": args.size, "preset": cfg.name,
        "frames": m["frames"], "keyframes": m["keyframes"], "submaps": m["submaps"],
        "resolution": m["resolution"], "ate_rmse_m": (m.get("ate") or {}).get("rmse"),
        "keyframe_psnr_db": m["keyframe_render"]["psnr"],
        "tracking_s_mean": m["timing"]["tracking_s_mean"], "mapping_s_mean": m["timing"]["mapping_s_mean"],
        "wall_s": wall, "registrations": attempts, "loop_edges": kept,
        "registration_s_median": float(np.median([a["seconds"] for a in attempts])) if attempts else None,
        "registration_error_cm_median": float(np.median([a["error_cm"] for a in ok if "error_cm" in a]))
        if any("error_cm" in a for a in ok) else None,
        "registration_error_deg_median": float(np.median([a["error_deg"] for a in ok if "error_deg" in a]))
        if any("error_deg" in a for a in ok) else None,
        "overrides": overrides,
    }


def merge(paths) -> dict:
    runs = {}
    for p in paths:
        d = json.loads(Path(p).read_text())
        runs[d["loop"]] = d
    out = {"runs": runs}
    on, off = runs.get("on"), runs.get("off")
    if on and off and on.get("ate_rmse_m") and off.get("ate_rmse_m"):
        ratio = on["ate_rmse_m"] / off["ate_rmse_m"]
        out["ate_ratio_on_off"] = ratio
        out["targets"] = {
            "ate_ratio_le_0.7": ratio <= 0.7,
            "ate_with_lc_le_0.5cm": on["ate_rmse_m"] <= 0.005,
            "registration_le_1cm_0.5deg": [a.get("error_cm", 1e9) <= 1.0 and a.get("error_deg", 1e9) <= 0.5
                                           for a in on["registrations"] if a["success"]],
            "registration_s_median": on.get("registration_s_median"),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--loop", choices=["on", "off"], default="on")
    ap.add_argument("--scene-dir", default="/tmp/lsw_synthetic_bench")
    ap.add_argument("--size", default="bench")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="synthetic")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--merge", nargs="+", default=None, help="merge per-run JSON files instead of running")
    ap.add_argument("--out", default="bench_out/loop_closure.json")
    args = ap.parse_args(argv)
    result = merge(args.merge) if args.merge else run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    brief = {k: v for k, v in result.items() if k not in ("registrations", "runs")}
    print(json.dumps(brief, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
