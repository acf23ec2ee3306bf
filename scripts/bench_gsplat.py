#!/usr/bin/env python
"""gsplat's ``rasterization()`` on the scenes of ``scripts/bench_kernels.py`` (same Gaussians, same camera: the
same ``make_scene`` with the same seed), so both can be run back to back on one GPU and compared; writes JSON.

Needs torch and gsplat (``pip install "lsw[bench]"``; gsplat compiles its CUDA code on first use, timed as
first_use_ms) and a CUDA device. Without them it says why in one line, writes a JSON recording the reason
and exits 0.

Camera: K = [[fx, 0, cx + ½], [0, fy, cy + ½], [0, 0, 1]] (gsplat puts pixel centres at +½, lsw at integers),
viewmat = identity; scales = exp(log_scales), opacities = sigmoid(logits), colours as given (no SH);
``render_mode="RGB+D"``: colour plus the accumulated depth Σ w·z, what lsw renders. Backward: unit gradients
on colour, depth and alpha (the sum of all three outputs), as bench_kernels does.

    python scripts/bench_kernels.py --device cuda:0 --cases 640x480:100000,1200x680:1000000 --out lsw.json
    python scripts/bench_gsplat.py --cases 640x480:100000,1200x680:1000000 --out gsplat.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(1, os.path.dirname(os.path.abspath(__file__)))
from bench_kernels import make_scene, parse_cases  # noqa: E402  (the one scene definition)
from lsw.io.atomic import atomic_write_text  # noqa: E402


def write_json(path: str, doc: dict) -> None:
    atomic_write_text(path, json.dumps(doc, indent=2))


def unavailable_reason():
    """None when torch, gsplat and a CUDA device are there; otherwise the one-line reason."""
    try:
        import torch
    except ImportError:
        return 'torch is not installed (pip install "lsw[bench]")'
    if not torch.cuda.is_available():
        return "no CUDA device: gsplat's rasterization() runs on CUDA only"
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return 'gsplat is not installed (pip install "lsw[bench]")'
    return None


def torch_scene(n, width, height, seed):
    """The bench_kernels scene as gsplat's inputs (float32 CUDA tensors) and the render call."""
    import torch
    from gsplat import rasterization

    host, (fx, fy, cx, cy) = make_scene(n, width, height, seed)
    dev = torch.device("cuda")

    def t(a):
        return torch.tensor(np.asarray(a, np.float32), device=dev, requires_grad=True)

    params = dict(means=t(host["means"]), quats=t(host["quats"]), log_scales=t(host["log_scales"]),
                  logits=t(host["opacity_logits"]), colors=t(host["colors"]))
    K = torch.tensor([[fx, 0.0, cx + 0.5], [0.0, fy, cy + 0.5], [0.0, 0.0, 1.0]], dtype=torch.float32,
                     device=dev)[None]
    viewmat = torch.eye(4, dtype=torch.float32, device=dev)[None]

    def render():
        rgbd, alpha, meta = rasterization(params["means"], params["quats"], torch.exp(params["log_scales"]),
                                          torch.sigmoid(params["logits"]), params["colors"], viewmat, K,
                                          width, height, render_mode="RGB+D", packed=False)
        return rgbd, alpha, meta

    return params, render


def bench_case(width, height, n, repeat, seed):
    import torch

    params, render = torch_scene(n, width, height, seed)

    def fwd_bwd():
        rgbd, alpha, _ = render()
        (rgbd.sum() + alpha.sum()).backward()

    def timed(fn):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        return (time.perf_counter() - t0) * 1e3

    first_ms = timed(fwd_bwd)            # includes gsplat's JIT/kernel load on a fresh machine
    for p in params.values():
        p.grad = None

    def forward_no_grad():
        with torch.no_grad():
            render()

    fwd, fwd_grad, both = [], [], []
    for _ in range(repeat):
        fwd.append(timed(forward_no_grad))
        fwd_grad.append(timed(render))
        both.append(timed(fwd_bwd))
        for p in params.values():
            p.grad = None
    with torch.no_grad():
        _, _, meta = render()
    isect = meta.get("isect_ids")
    return dict(width=width, height=height, n=n, intersections=int(isect.numel()) if isect is not None else None,
                forward_ms=float(np.median(fwd)), forward_with_grad_ms=float(np.median(fwd_grad)),
                forward_backward_ms=float(np.median(both)), first_use_ms=first_ms, repeat=repeat)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="640x480:100000,1200x680:1000000", help="WxH:N pairs")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="scene seed (bench_kernels' default is 0)")
    ap.add_argument("--out", default="bench_gsplat.json")
    args = ap.parse_args(argv)
    doc = dict(tool="gsplat.rasterization", seed=args.seed, python=sys.version.split()[0],
               platform=platform.platform(), cases=args.cases)
    reason = unavailable_reason()
    if reason is not None:
        print(f"bench_gsplat: skipped: {reason}")
        write_json(args.out, dict(doc, skipped=True, reason=reason, results=[]))
        return 0
    import gsplat
    import torch
    doc.update(skipped=False, gsplat=gsplat.__version__, torch=torch.__version__,
               device_name=torch.cuda.get_device_name(0),
               note="median ms over --repeat (wall clock, torch.cuda.synchronize before stopping it); "
                    "forward_ms under torch.no_grad(), forward_with_grad_ms with autograd recording, "
                    "forward_backward_ms = forward + backward of the sum of colour, depth and alpha; "
                    "first_use_ms = the first forward+backward (gsplat's CUDA build/load on a fresh machine)")
    results = []
    for (w, h, n) in parse_cases(args.cases, "", ""):
        r = bench_case(w, h, n, args.repeat, args.seed)
        results.append(r)
        print(f"{w}x{h} N={n:>8} gsplat: fwd {r['forward_ms']:8.2f} ms  fwd (autograd) "
              f"{r['forward_with_grad_ms']:8.2f} ms  fwd+bwd {r['forward_backward_ms']:8.2f} ms", flush=True)
    write_json(args.out, dict(doc, results=results))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
