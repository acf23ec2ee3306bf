#!/usr/bin/env python
"""Check that the CUDA rasterizer and losses agree with the CPU ones (forward and gradients); writes JSON.

    python scripts/check_cuda_parity.py --device cuda:0 --out bench_out/parity.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from scripts.bench_kernels import make_scene  # noqa: E402


def run_once(device, params, intr, width, height, seed_grad):
    from lsw.kernels import Camera, Gaussians, l1_rgb, l1_depth, ssim_loss
    from lsw.kernels.rasterize import render
    g = Gaussians.from_numpy(**params, device=device, requires_grad=True)
    fx, fy, cx, cy = intr
    cam = Camera(fx, fy, cx, cy, width, height, np.eye(4))
    pose_delta = wp.array(np.array([0.01, -0.02, 0.005, 0.01, 0.02, -0.01], np.float32), dtype=float,
                          device=device, requires_grad=True)
    rng = np.random.default_rng(seed_grad)
    tgt_rgb = wp.array(rng.uniform(0, 1, (height, width, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    tgt_d = wp.array(rng.uniform(1, 5, (height, width)).astype(np.float32), dtype=float, device=device)
    loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = render(g, cam, pose_delta=pose_delta)
        l1_rgb(out.color, tgt_rgb, loss, scale=1.0 / (width * height))
        l1_depth(out.depth, tgt_d, loss, scale=1.0 / (width * height))
        ssim_loss(out.color, tgt_rgb, loss, scale=0.2)
    tape.backward(loss=loss)
    res = {"color": out.color.numpy(), "depth": out.depth.numpy(), "alpha": out.alpha.numpy(),
           "loss": loss.numpy()}
    for name, arr in zip(["means", "log_scales", "quats", "opacity_logits", "colors"], g.params()):
        res["grad_" + name] = arr.grad.numpy()
    res["grad_pose_delta"] = pose_delta.grad.numpy()
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--out", default="bench_out/parity.json")
    a = ap.parse_args()
    w, h = (int(s) for s in a.size.split("x"))
    params, intr = make_scene(a.n, w, h, seed=3)
    cpu = run_once("cpu", params, intr, w, h, 7)
    dev = run_once(a.device, params, intr, w, h, 7)
    report = {"device": a.device, "n": a.n, "size": a.size}
    for k in cpu:
        c, d = np.asarray(cpu[k], np.float64), np.asarray(dev[k], np.float64)
        scale = max(np.abs(c).max(), 1e-12)
        report[k] = {"max_abs_diff": float(np.abs(c - d).max()), "rel_to_max": float(np.abs(c - d).max() / scale)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=1))
    for k, v in report.items():
        print(k, v)


if __name__ == "__main__":
    main()
