#!/usr/bin/env python
"""Benchmark of LPIPS-Alex v0.1 (lsw.eval.lpips) per back end, and of the per-frame rendering metrics
(PSNR + SSIM + LPIPS) of an all-view evaluation; writes JSON.

Input: ``--frames`` pairs of (H, W, 3) float32 images (a structured scene and a noisy, shifted copy, fixed
seed) at ``--size`` (default 640x480). Reported per back end: seconds per pair (median of the timed passes,
after one warm-up pass that compiles kernels), the projected time for ``--project-frames`` (600) frames, the
distances' max difference to the NumPy reference on the first pair, and (CUDA) Warp's peak mempool bytes.
PSNR/SSIM are lsw.eval.metrics (NumPy/SciPy) timed on the same frames.

    python scripts/bench_lpips.py                                  # CPU: NumPy and Warp-CPU at a small size
    python scripts/bench_lpips.py --device cuda:0 --frames 600     # GPU: Warp, 600 frames at 640x480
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_frames(n, w, h, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 9.0) * np.cos(yy / 13.0)], -1).astype(np.float32)
    out0, out1 = [], []
    for i in range(n):
        a = np.roll(base, (i % 17, (3 * i) % 23), axis=(0, 1))
        b = np.clip(np.roll(a, 1, axis=1) + rng.normal(0, 0.03, a.shape), 0, 1).astype(np.float32)
        out0.append(a)
        out1.append(b)
    return out0, out1


def bench_backend(model, imgs0, imgs1, repeat):
    import warp as wp

    if model.device.is_cuda:
        wp.synchronize_device(model.device)
        base = int(wp.get_mempool_used_mem_current(model.device))
    t0 = time.perf_counter()
    model.batch(imgs0[:1], imgs1[:1])                      # warm-up (kernel compilation / load)
    warm = time.perf_counter() - t0
    times, vals = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        vals = model.batch(imgs0, imgs1)
        times.append((time.perf_counter() - t0) / len(imgs0))
    rec = {"backend": model.backend, "device": str(model.device), "batch_size": model.batch_size,
           "warmup_s": warm, "s_per_pair": float(np.median(times)), "s_per_pair_all": times,
           "mean_lpips": float(np.mean(vals))}
    if model.device.is_cuda:
        wp.synchronize_device(model.device)
        rec["peak_mempool_bytes"] = int(wp.get_mempool_used_mem_high(model.device)) - base
    return rec, vals


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", default=None, help="WxH (default 640x480 on CUDA, 160x120 on the CPU)")
    ap.add_argument("--frames", type=int, default=None, help="pairs timed (default 600 on CUDA, 4 on the CPU)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--project-frames", type=int, default=600)
    ap.add_argument("--out", default=None, help="JSON path (default bench_results/lpips_<cpu|cuda>.json)")
    args = ap.parse_args(argv)

    import warp as wp

    from lsw.eval.lpips import LPIPS
    from lsw.eval.metrics import psnr, ssim

    dev = wp.get_device(args.device)
    size = args.size or ("640x480" if dev.is_cuda else "160x120")
    w, h = (int(v) for v in size.lower().split("x"))
    n = args.frames or (600 if dev.is_cuda else 4)
    imgs0, imgs1 = make_frames(n, w, h)

    backends = ["warp"] if dev.is_cuda else ["numpy", "warp"]
    results = {}
    vals = {}
    for be in backends:
        model = LPIPS(dev, backend=be, batch_size=args.batch_size)
        results[be], vals[be] = bench_backend(model, imgs0, imgs1, args.repeat)
        results[be]["projected_s_for_frames"] = results[be]["s_per_pair"] * args.project_frames
    ref = LPIPS("cpu", backend="numpy")(imgs0[0], imgs1[0])
    for be in backends:
        results[be]["abs_diff_vs_numpy_pair0"] = float(abs(vals[be][0] - ref))

    m = min(n, 4)
    t0 = time.perf_counter()
    for a, b in zip(imgs0[:m], imgs1[:m]):
        psnr(a, b)
        ssim(a, b)
    psnr_ssim = (time.perf_counter() - t0) / m
    fastest = min(results.values(), key=lambda r: r["s_per_pair"])
    doc = {
        "what": "LPIPS-Alex v0.1 per frame pair, and PSNR+SSIM+LPIPS per frame (all-view evaluation)",
        "command": "python scripts/bench_lpips.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "device": str(dev), "device_name": dev.name, "size": [w, h], "frames": n,
        "host": platform.node(), "cpu_count": os.cpu_count(),
        "lpips": results,
        "psnr_ssim_numpy_s_per_frame": psnr_ssim,
        "metrics_s_per_frame": psnr_ssim + fastest["s_per_pair"],
        "projected_metrics_s_for_frames": (psnr_ssim + fastest["s_per_pair"]) * args.project_frames,
        "project_frames": args.project_frames,
    }
    out = Path(args.out) if args.out else ROOT / "bench_results" / f"lpips_{'cuda' if dev.is_cuda else 'cpu'}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps({k: v for k, v in doc.items() if k != "lpips"}, indent=2))
    for be, r in results.items():
        print(f"{be:6s} {r['s_per_pair'] * 1e3:9.1f} ms/pair  -> {r['projected_s_for_frames']:8.1f} s for "
              f"{args.project_frames} frames  (|diff| to NumPy {r['abs_diff_vs_numpy_pair0']:.2e})")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
