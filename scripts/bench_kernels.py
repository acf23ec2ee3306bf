#!/usr/bin/env python
"""Benchmark of the lsw rasterizer (forward, backward, forward+backward) on a fixed random scene; writes JSON.

Scene (seed fixed, so other renderers can be run on the same input): N Gaussians, means uniform in the view
frustum at depth 1–5 m, log_scales U(ln 0.005, ln 0.03), random unit rotations, opacity U(0.1, 0.9) (stored as
its logit), colours U(0, 1); camera at the origin looking down +z, fx = fy = 0.8·W, principal point at the
image centre. Backward is seeded with unit gradients on colour, depth and alpha.

Ways of calling the rasterizer timed on each scene (``--api``), taking turns every repeat: a reused
``Renderer`` (keys forward_ms, backward_ms, forward_backward_ms), ``lsw.kernels.render()`` as the README's
library example calls it, a new tape per iteration (keys render_forward_ms, ...), and optionally ``fresh``, a
new Renderer per call (what render() did before its renderer cache; keys fresh_*).
``scripts/bench_gsplat.py`` times gsplat's ``rasterization()`` on the same scenes (``make_scene``, same seed).

    python scripts/bench_kernels.py --device cpu --cases 64x48:2000,160x120:20000 --out bench_cpu.json
    python scripts/bench_kernels.py --device cuda:0 --cases 640x480:100000,1200x680:1000000 --out k.json
    python scripts/bench_kernels.py --device cuda:0 --sizes 640x480,1200x680 --n 20000,100000,300000,1000000 --graph
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's lsw, not an installed one


def make_scene(n: int, width: int, height: int, seed: int = 0):
    """Host arrays of the benchmark scene (see module doc) and the intrinsics (fx, fy, cx, cy)."""
    rng = np.random.default_rng(seed)
    fx = fy = 0.8 * width
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    z = rng.uniform(1.0, 5.0, n)
    u = rng.uniform(0.0, width - 1.0, n)
    v = rng.uniform(0.0, height - 1.0, n)
    means = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    log_scales = rng.uniform(np.log(0.005), np.log(0.03), (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    opacity = rng.uniform(0.1, 0.9, n)
    opacity_logits = np.log(opacity / (1.0 - opacity))
    colors = rng.uniform(0.0, 1.0, (n, 3))
    return dict(means=means, log_scales=log_scales, quats=q, opacity_logits=opacity_logits, colors=colors), \
        (fx, fy, cx, cy)


def _peak_reset(device):
    """CUDA: Warp's mempool high-water mark has no reset in Warp 1.19, so it is read as a process-wide peak
    (cases run in ascending size); CPU: the max-RSS delta of the case is used instead."""
    if device.is_cuda:
        wp.synchronize_device(device)
        return int(wp.get_mempool_used_mem_current(device))
    return 0


def _peak_read(device, base):
    if device.is_cuda:
        wp.synchronize_device(device)
        return int(wp.get_mempool_used_mem_high(device))
    return None


def _taped(render_fn, g, cam, ones3, ones1):
    """A forward of ``render_fn`` on a new tape, its outputs' gradients set to ones: (tape, output)."""
    tape = wp.Tape()
    with tape:
        out = render_fn(g, cam)
    wp.copy(out.color.grad, ones3)
    wp.copy(out.depth.grad, ones1)
    wp.copy(out.alpha.grad, ones1)
    return tape, out


def _fwd_bwd(render_fn, g, cam, ones3, ones1):
    tape, out = _taped(render_fn, g, cam, ones3, ones1)
    tape.backward()
    return tape, out


def _one_round(device, render_fn, g, cam, ones3, ones1, times, keep):
    """One forward, one backward (of a taped forward) and one forward+backward, appended to ``times``."""
    wp.synchronize_device(device)
    t0, c0 = time.perf_counter(), time.process_time()
    out = render_fn(g, cam)
    wp.synchronize_device(device)
    times["forward_ms"].append((time.perf_counter() - t0) * 1e3)
    times["forward_process_cpu_ms"].append((time.process_time() - c0) * 1e3)

    tape, out = _taped(render_fn, g, cam, ones3, ones1)
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    tape.backward()
    wp.synchronize_device(device)
    times["backward_ms"].append((time.perf_counter() - t0) * 1e3)
    tape.zero()

    t0, c0 = time.perf_counter(), time.process_time()
    keep[0], keep[1] = _fwd_bwd(render_fn, g, cam, ones3, ones1)   # the tape lives on until the next round
    wp.synchronize_device(device)
    times["forward_backward_ms"].append((time.perf_counter() - t0) * 1e3)
    times["forward_backward_process_cpu_ms"].append((time.process_time() - c0) * 1e3)
    keep[0].zero()


def time_eager(device, render_fns: dict, g, cam, ones3, ones1, repeat):
    """Median ms of forward, backward and forward+backward through each ``render_fns[label](g, cam)``, the
    labels taking turns within every repeat (so a shared machine's load drift hits all alike), and the first
    forward+backward's ms. Returns ({label: {key: ms}}, the last output)."""
    keys = ("forward_ms", "forward_process_cpu_ms", "backward_ms", "forward_backward_ms",
            "forward_backward_process_cpu_ms")
    times = {label: {k: [] for k in keys} for label in render_fns}
    first, keep = {}, {label: [None, None] for label in render_fns}
    for label, fn in render_fns.items():   # warm-up (first use compiles the module if it is not cached)
        t0 = time.perf_counter()
        keep[label][:] = _fwd_bwd(fn, g, cam, ones3, ones1)
        wp.synchronize_device(device)
        first[label] = (time.perf_counter() - t0) * 1e3
        g.zero_grad()
    for _ in range(repeat):
        for label, fn in render_fns.items():
            _one_round(device, fn, g, cam, ones3, ones1, times[label], keep[label])
    g.zero_grad()
    stats = {label: dict({k: float(np.median(v)) for k, v in times[label].items()}, first_use_ms=first[label])
             for label in render_fns}
    return stats, keep[next(iter(render_fns))][1]


def bench_case(device, width, height, n, repeat, graph, seed=0, profile=False, staged=True, rank_keys=None,
               apis=("renderer", "render")):
    """One scene: the reused ``Renderer`` (keys forward_ms, ...; ``apis`` has "renderer") and ``render()`` as
    the README's library example calls it (keys render_forward_ms, ...; "render")."""
    from lsw.kernels import Camera, Gaussians, Renderer, render

    host, (fx, fy, cx, cy) = make_scene(n, width, height, seed)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    mem_base = _peak_reset(device)
    g = Gaussians.from_numpy(**host, device=device, requires_grad=True)
    cam = Camera(fx, fy, cx, cy, width, height, np.eye(4))
    renderer = Renderer(device, staged=staged, rank_keys=rank_keys)
    ones3 = wp.array(np.ones((height, width, 3), np.float32), dtype=wp.vec3, device=device)
    ones1 = wp.array(np.ones((height, width), np.float32), dtype=float, device=device)
    def fresh(gs, c):
        return Renderer(gs.device, staged=staged, rank_keys=rank_keys)(gs, c)

    fns = {label: fn for label, fn in (("renderer", renderer), ("render", render), ("fresh", fresh))
           if label in apis}
    stats, out = time_eager(device, fns, g, cam, ones3, ones1, repeat)
    res = {}
    for label, values in stats.items():
        res.update({("" if label == "renderer" else label + "_") + k: v for k, v in values.items()})
    profile_ms = None
    if profile and device.is_cuda:
        # per-kernel device time of one eager forward+backward (CUDA events around every launch)
        wp.synchronize_device(device)
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        tape, out = _fwd_bwd(renderer, g, cam, ones3, ones1)
        results = wp.timing_end()
        profile_ms = {}
        for r in results:
            key = r.name.split("_cuda_kernel")[0]
            profile_ms[key] = profile_ms.get(key, 0.0) + float(r.elapsed)
        tape.zero()

    graph_full = None
    if graph and device.is_cuda:
        graph_full = bench_graph(device, g, cam, ones3, ones1, out, int(out.n_intersections), repeat, staged,
                                 rank_keys)

    graph_bwd = None
    if graph and device.is_cuda:
        # the forward reads the intersection count on the host, so only the backward launch sequence is
        # captured (replayed on the buffers of the last forward)
        tape, out = _taped(renderer, g, cam, ones3, ones1)
        with wp.ScopedCapture(device) as cap:
            tape.backward()
        times = []
        for _ in range(repeat):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            wp.capture_launch(cap.graph)
            wp.synchronize_device(device)
            times.append((time.perf_counter() - t0) * 1e3)
        graph_bwd = float(np.median(times))

    peak = _peak_read(device, mem_base)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res.update(width=width, height=height, n=n, intersections=int(out.n_intersections), backward_graph_ms=graph_bwd,
               peak_device_mem_bytes=peak, device_mem_before_case_bytes=mem_base if device.is_cuda else None,
               peak_rss_delta_bytes=None if device.is_cuda else int((rss1 - rss0) * 1024), repeat=repeat)
    if graph_full is not None:
        res.update(graph_full)
    if profile_ms is not None:
        res["profile_kernel_ms"] = profile_ms
    return res


def bench_graph(device, g, cam, ones3, ones1, eager_out, count, repeat, staged=True, rank_keys=None):
    """Fixed-capacity renderer (capacity 1.25× this scene's count): capture the forward, and the whole
    forward+backward, as CUDA graphs and time their replay; also check the replayed outputs and gradients
    against an eager render with 64-bit keys (so a long list also checks the 32-bit rank keys)."""
    from lsw.kernels import Renderer

    g.zero_grad()
    ref_r = Renderer(device, staged=staged, rank_keys=False)
    tape, o = _fwd_bwd(ref_r, g, cam, ones3, ones1)
    eager = [o.color.numpy(), o.depth.numpy(), o.alpha.numpy()]
    eager_diff = max(float(np.abs(a - b).max()) for a, b in
                     zip(eager, [eager_out.color.numpy(), eager_out.depth.numpy(), eager_out.alpha.numpy()]))
    ref_grads = [a.grad.numpy() for a in g.params()]
    g.zero_grad()

    r = Renderer(device, capacity=int(1.25 * count) + 1024, check_inputs=False, staged=staged,
                 rank_keys=rank_keys)

    def fwd_bwd():
        return _fwd_bwd(r, g, cam, ones3, ones1)[1]

    fwd_bwd()   # warm-up outside capture (allocations, sort scratch)
    wp.synchronize_device(device)
    with wp.ScopedCapture(device) as cap_fwd:
        out = r(g, cam)
    with wp.ScopedCapture(device) as cap_both:
        out = fwd_bwd()

    def timed(graph_exec):
        times = []
        for _ in range(repeat):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            wp.capture_launch(graph_exec)
            wp.synchronize_device(device)
            times.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(times))

    fwd_ms = timed(cap_fwd.graph)
    g.zero_grad()
    wp.capture_launch(cap_both.graph)
    wp.synchronize_device(device)
    got = [out.color.numpy(), out.depth.numpy(), out.alpha.numpy()]
    got_grads = [a.grad.numpy() for a in g.params()]
    both_ms = timed(cap_both.graph)
    g.zero_grad()
    out_diff = max(float(np.abs(a - b).max()) for a, b in zip(eager, got))
    grad_rel = max(float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12)) for a, b in zip(ref_grads, got_grads))
    return dict(graph_capacity=r.capacity, graph_status_count=r.read_status(), graph_forward_ms=fwd_ms,
                graph_forward_backward_ms=both_ms, graph_output_max_abs_diff=out_diff,
                graph_grad_max_rel_diff=grad_rel, eager_vs_64bit_keys_max_abs_diff=eager_diff)


def parse_cases(cases: str, sizes: str, ns: str) -> list[tuple[int, int, int]]:
    """(width, height, n) of each case: the WxH:N pairs of ``cases``, else every size of ``sizes`` with every
    N of ``ns``."""
    def size(text):
        w, h = text.lower().split("x")
        return int(w), int(h)
    if cases:
        return [size(c.split(":")[0]) + (int(c.split(":")[1]),) for c in cases.split(",") if c]
    return [size(s) + (int(n),) for s in sizes.split(",") if s for n in ns.split(",") if n]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="640x480,1200x680")
    ap.add_argument("--n", default="20000,100000,300000,1000000")
    ap.add_argument("--cases", default="",
                    help="WxH:N pairs, e.g. 640x480:100000,1200x680:1000000 (instead of --sizes x --n)")
    ap.add_argument("--api", default="renderer,render",
                    help="comma list: renderer (a reused Renderer), render (lsw.kernels.render per call), fresh "
                         "(a new Renderer per call: what render() did before its renderer cache)")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--graph", action="store_true",
                    help="also time CUDA-graph replays: the backward of the default renderer, and the forward "
                         "and forward+backward of a fixed-capacity renderer (checked against eager)")
    ap.add_argument("--profile", action="store_true", help="also record per-kernel device ms of one fwd+bwd")
    ap.add_argument("--rank-keys", choices=("auto", "on", "off"), default="auto",
                    help="32-bit (tile | depth rank) sort keys: renderer default, always, never")
    ap.add_argument("--no-staged", action="store_true",
                    help="per-pixel kernels with per-entry loads instead of the warp-staged ones")
    ap.add_argument("--out", default="bench_kernels.json")
    args = ap.parse_args(argv)

    wp.config.quiet = True
    t0 = time.perf_counter()
    wp.init()
    device = wp.get_device(args.device)
    import lsw.kernels.rasterize  # noqa: F401  (registers the rasterizer kernels)
    from lsw.kernels import project

    t1 = time.perf_counter()
    wp.load_module(project.project_kernel.module, device=device)
    compile_ms = (time.perf_counter() - t1) * 1e3
    apis = tuple(a for a in args.api.split(",") if a)
    results = []
    for (w, h, n) in parse_cases(args.cases, args.sizes, args.n):
        r = bench_case(device, w, h, n, args.repeat, args.graph, args.seed, args.profile, not args.no_staged,
                       {"auto": None, "on": True, "off": False}[args.rank_keys], apis)
        results.append(r)
        for label, prefix in (("Renderer", ""), ("render()", "render_"), ("fresh", "fresh_")):
            if prefix + "forward_ms" in r:
                print(f"{w}x{h} N={n:>8} {label:9s}: fwd {r[prefix + 'forward_ms']:8.2f} ms  "
                      f"bwd {r[prefix + 'backward_ms']:8.2f} ms  fwd+bwd {r[prefix + 'forward_backward_ms']:8.2f} ms"
                      f"  isect {r['intersections']}", flush=True)
        if "graph_forward_ms" in r:
            print(f"    graph (capacity {r['graph_capacity']}): fwd {r['graph_forward_ms']:8.2f} ms  "
                  f"fwd+bwd {r['graph_forward_backward_ms']:8.2f} ms  bwd-only graph "
                  f"{r['backward_graph_ms']:8.2f} ms  out diff {r['graph_output_max_abs_diff']:.2e}  "
                  f"grad rel diff {r['graph_grad_max_rel_diff']:.2e}  eager vs 64-bit keys "
                  f"{r['eager_vs_64bit_keys_max_abs_diff']:.2e}", flush=True)
        if "profile_kernel_ms" in r:
            print("    kernels (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in
                                                 sorted(r["profile_kernel_ms"].items(), key=lambda kv: -kv[1])),
                  flush=True)
    doc = dict(apis=list(apis), seed=args.seed, staged=not args.no_staged, rank_keys=args.rank_keys,
               device=str(device),
               device_name=getattr(device, "name", str(device)),
               warp=wp.__version__,
               python=sys.version.split()[0], platform=platform.platform(), cpu_count=os.cpu_count(),
               module_load_ms=compile_ms, init_ms=(t1 - t0) * 1e3, results=results,
               load_average=os.getloadavg(),
               note="median ms over --repeat (wall clock, wp.synchronize before stopping it); render_* = the same "
                    "through lsw.kernels.render() (new tape per iteration), fresh_* through a new Renderer per "
                    "call (render() before its cache), the rest through a reused Renderer; "
                    "forward_backward_process_cpu_ms = CPU time of this process (meaningful on a shared CPU); "
                    "first_use_ms = first forward+backward of a case; module_load_ms "
                    "= compile (or cache load) of the rasterizer module; CUDA memory = mempool high-water mark "
                    "since the "
                    "process started (no reset in Warp 1.19); CPU memory = max-RSS delta of the case")
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=2)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
