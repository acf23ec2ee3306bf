#!/usr/bin/env python
"""Tracking / mapping optimisation time per frame / keyframe, eager vs CUDA graph, on a fixed scene; JSON.
Tracking runs twice on the same frame: Adam (``--track-iters`` iterations, the paper's path) and
Gauss–Newton (``tracking.method: gn`` with the ``--gn-preset`` settings); ``gn_speedup_vs_adam`` is
the ratio of their median times; ``gn_evaluation_split`` times one evaluation per pyramid level as the
tracker runs it (a host round trip each) and queued back to back (device time alone).

The scene is scripts/bench_kernels.py's random-Gaussian frustum scene (N Gaussians at 1–5 m). Observed
images are rendered at a true pose; tracking starts from a pose ~2 cm / ~1° off and runs
``--track-iters`` iterations (TUM: 200); mapping optimises all Gaussians over ``--keyframes`` views for
``--map-iters`` iterations (TUM: 100). Each mode ("eager", "graph"; "capacity" = fixed capacity, not
captured) runs the same work; the poses / parameters of the modes are compared (max abs difference).

    python scripts/bench_frontend_step.py --device cuda:0 --size 640x480 --n 100000 --out bench_frontend_step.json
    python scripts/bench_frontend_step.py --device cpu --size 64x48 --n 2000 --track-iters 20 --map-iters 10
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def evaluation_split(gn, sync, n: int) -> dict:
    """Per Gauss–Newton evaluation at each pyramid level of the last tracked frame: ``round_trip_ms`` (what
    the tracker does: launch, wait, read the normal equations — one host round trip each) against
    ``queued_ms`` (the same launches queued back to back, one wait at the end: the device time when no host
    decision sits between evaluations). Their difference bounds what moving the LM decision onto the device
    could save; on the CPU, where launches run as they are made, they are the same."""
    out = {}
    for f in gn.factors:
        step, h = gn.steps[f], gn.harnesses[f]
        delta, expo = np.zeros(6), np.zeros(6)
        gn._evaluate(step, h, delta, expo, 0.0)          # warm (graph captured / replayed)
        sync()
        t0 = time.perf_counter()
        for _ in range(n):
            gn._evaluate(step, h, delta, expo, 0.0)
        rt = (time.perf_counter() - t0) / n
        sync()
        t0 = time.perf_counter()
        for _ in range(n):
            h.launch(step)
        sync()
        q = (time.perf_counter() - t0) / n
        out[f"1/{f}"] = {"round_trip_ms": 1e3 * rt, "queued_ms": 1e3 * q, "host_share": 1.0 - q / rt if rt > 0 else None,
                         "hw": list(step.hw)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--n", type=int, default=100000)
    ap.add_argument("--track-iters", type=int, default=200)
    ap.add_argument("--map-iters", type=int, default=100)
    ap.add_argument("--keyframes", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=5, help="timed frames / keyframe updates per mode")
    ap.add_argument("--modes", default=None, help="comma list (default: eager,graph on CUDA, eager,capacity on CPU)")
    ap.add_argument("--gn-preset", default="tum", help="preset whose tracking.gn_* settings the GN run uses")
    ap.add_argument("--out", default="bench_frontend_step.json")
    args = ap.parse_args(argv)

    wp.config.quiet = True
    wp.init()
    from bench_kernels import make_scene
    from lsw.geometry import invert_pose, make_pose, se3_exp, so3_exp
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels import Camera, Gaussians, render
    from lsw.slam.frontend.mapping import Mapper
    from lsw.slam.submap import Submap
    from lsw.slam.frontend.tracking import Tracker

    device = wp.get_device(args.device)
    w, h = (int(x) for x in args.size.lower().split("x"))
    modes = (args.modes.split(",") if args.modes else
             (["eager", "graph"] if device.is_cuda else ["eager", "capacity"]))
    host, (fx, fy, cx, cy) = make_scene(args.n, w, h, seed=0)
    host = {k: v.astype(np.float32) for k, v in host.items()}
    intr = Intrinsics(fx, fy, cx, cy, w, h)
    g_true = Gaussians.from_numpy(**host, device=device, requires_grad=True)

    def view(c2w):
        out = render(g_true, Camera.from_c2w(fx, fy, cx, cy, w, h, c2w))
        a = out.alpha.numpy()
        return (out.color.numpy().astype(np.float32),
                np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), 0.0).astype(np.float32))

    cfg = load_config("tum-paper", overrides=[f"tracking.iterations={args.track_iters}",
                                        f"mapping.iterations={args.map_iters}"])
    cfg_gn = load_config(args.gn_preset, overrides=["tracking.method=gn"])
    c2w_true = make_pose(so3_exp(np.array([0.01, -0.01, 0.005])), np.array([0.02, -0.01, 0.03]))
    rgb, depth = view(c2w_true)
    c2w_init = c2w_true @ se3_exp(np.array([0.015, -0.01, 0.01, 0.01, -0.01, 0.015]))
    kf_poses = [make_pose(so3_exp(np.array([0.0, 0.02 * k, 0.0])), np.array([0.03 * k, 0.0, 0.0]))
                for k in range(args.keyframes)]
    kf_views = [view(p) for p in kf_poses]

    def sync():
        wp.synchronize_device(device)

    def time_tracking(tracker):
        """Seconds of ``--repeat`` tracked frames (after one untimed frame: module loads, capture) and the
        last result."""
        tracker.track(g_true, rgb, depth, c2w_init)
        sync()
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            res = tracker.track(g_true, rgb, depth, c2w_init)
            sync()
            times.append(time.perf_counter() - t0)
        return times, res

    report = {"device": str(device), "device_name": getattr(device, "name", str(device)), "size": [w, h],
              "n": args.n, "track_iters": args.track_iters, "map_iters": args.map_iters,
              "keyframes": args.keyframes, "modes": {}}
    poses, params = {}, {}
    for mode in modes:
        tr = Tracker(cfg.tracking, intr, device, mode=mode)
        times, res = time_tracking(tr)
        poses[mode] = res.c2w
        err = invert_pose(c2w_true) @ res.c2w
        mp = Mapper(cfg.mapping, intr, device, seed=0, mode=mode)
        sub = Submap(id=0, gaussians=None)
        for k, p in enumerate(kf_poses):
            sub.add_keyframe(k, p, *kf_views[k])
        mtimes = []
        for r in range(args.repeat + 1):
            mp.rng = np.random.default_rng(0)
            g = Gaussians.from_numpy(**host, device=device, requires_grad=True)
            sync()
            t0 = time.perf_counter()
            mp.optimise(g, sub, args.map_iters)
            sync()
            if r > 0:
                mtimes.append(time.perf_counter() - t0)
        params[mode] = g.numpy()
        # the same frame with the Gauss–Newton tracker (tracking.method: gn, its preset defaults)
        tr_gn = Tracker(cfg_gn.tracking, intr, device, mode=mode)
        gtimes, res_gn = time_tracking(tr_gn)
        err_gn = invert_pose(c2w_true) @ res_gn.c2w
        split = evaluation_split(tr_gn._gn, sync, args.repeat * 10)
        report["modes"][mode] = {
            "gn_evaluation_split": split,
            "gn_tracking_s_median": float(np.median(gtimes)), "gn_evaluations": int(res_gn.iterations),
            "gn_tracking_translation_error_m": float(np.linalg.norm(err_gn[:3, 3])),
            "gn_speedup_vs_adam": float(np.median(times) / np.median(gtimes)),
            "gn_captures": tr_gn.n_captures, "gn_overflows": tr_gn.n_overflows,
            "tracking_s_median": float(np.median(times)), "tracking_ms_per_iteration":
                float(np.median(times)) * 1e3 / max(args.track_iters, 1),
            "tracking_translation_error_m": float(np.linalg.norm(err[:3, 3])),
            "tracking_captures": tr.n_captures, "tracking_overflows": tr.n_overflows,
            "mapping_optimise_s_median": float(np.median(mtimes)),
            "mapping_ms_per_iteration": float(np.median(mtimes)) * 1e3 / max(args.map_iters, 1),
            "mapping_captures": mp.n_captures, "mapping_overflows": mp.n_overflows,
            "final_mode_tracking": tr.mode, "final_mode_mapping": mp.mode}
        print(mode, json.dumps(report["modes"][mode]), flush=True)
    base = modes[0]
    for mode in modes[1:]:
        report["modes"][mode]["pose_max_abs_diff_vs_" + base] = float(np.abs(poses[mode] - poses[base]).max())
        report["modes"][mode]["params_max_abs_diff_vs_" + base] = float(
            max(np.abs(params[mode][k] - params[base][k]).max() for k in params[base]))
    report["note"] = ("tracking_s: Tracker.track of one frame (init render, inlier mask, iterations, final "
                      "evaluation); mapping: Mapper.optimise only (no expansion / pruning); wall clock with "
                      "device sync, median over --repeat after one warm-up")
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=1)
    os.replace(tmp, args.out)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
