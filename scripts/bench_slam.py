#!/usr/bin/env python
"""End-to-end SLAM benchmark (issue 12) → JSON: what ``lsw run`` does (loading, tracking, mapping, loop
closure, writing the outputs), per (dataset, config), fast path and paper path side by side in one run.

Datasets (``--dataset NAME[=PATH][:PRESET]``, repeatable; default bench, kinect, 7scenes):

  * ``bench``: the synthetic bench scene (640×480, 600 frames, two loops; lsw.io.synthetic, seed 0);
  * ``kinect``: a synthetic 640×480 sequence with Kinect-like depth noise *and holes* (drifting blobs,
    dark / specular-looking / far surfaces, IR shadows; ``generate_sequence(holes=True)``), the bench
    camera path's first loop (``--kinect-frames``, default 300; 600 for both loops), seed 1;
  * ``7scenes``: the real frames in ../shared/data/7scenes-redkitchen-150-199 (preset tum);
  * also ``small`` / ``tiny`` (synthetic 160×120 / 64×48), or any dataset folder: ``NAME=PATH[:PRESET]``.
Synthetic scenes are generated into ``--work`` (default /tmp/lsw_bench_slam/scenes) when missing (or
into a given PATH that is missing or empty), never into a non-empty folder; an existing one is checked
against its scene.yaml.

Configs (``--config NAME=PRESET[,key=value,...]``, repeatable; ``{preset}`` = the dataset's preset):
default ``fast={preset}`` and ``paper={preset}-paper`` (e.g. synthetic / synthetic-paper, tum /
tum-paper). A preset that does not load is recorded as skipped with its error. ``--set key=value``
applies to every config (before a config's own values).

Each (dataset, config) runs in a fresh child process by default (``--in-process`` to share one), one
after the other on the same device, so peak device memory (Warp's mempool high-water mark, which has no
reset) and peak host RSS are per run. Per run: frames, keyframes, submaps, loop edges; per stage
(tracking per frame, mapping per keyframe and amortised per frame, registration per edge and amortised,
PGO per run and amortised, loop_s per frame) mean and p95; wall clock from opening the dataset to the
outputs written, FPS = frames / wall and FPS without the first ``--warmup`` frames (JIT compile); peak
device memory and host peak RSS; a memory curve (device mempool and host RSS every ``--mem-every``
frames); ATE RMSE and keyframe PSNR as ``lsw run`` writes them to metrics.json; tracking failures.

    python scripts/bench_slam.py --device cuda:0 --out bench_results/slam_bench_h100.json
    python scripts/bench_slam.py --device cuda:0 --long 2000 --out bench_results/slam_long_h100.json
    python scripts/bench_slam.py --device cpu --dataset 7scenes --config cpu=cpu --out bench_results/slam_bench_cpu.json
    python scripts/bench_slam.py --device cpu --dataset tiny --max-frames 4 --set tracking.iterations=3 \\
        --set mapping.iterations=3 --config fast=synthetic --config paper=synthetic,tracking.method=adam

The whole default set takes a while (the paper path on 600 + 300 frames); it can be split into
commands per dataset (``--dataset bench --out a.json``, ``--dataset kinect --dataset 7scenes --out
b.json``, same device) joined with ``--merge a.json b.json --out bench_results/slam_bench_h100.json``.

``--long N``: one synthetic run of N frames (``--long-size``, default small, 160×120; the camera path
continued periodically, so loops recur) with the fast config unless ``--config`` is given, to show the
device and host memory staying flat after the first submaps (``memory_flatness`` in each run).
``scripts/bench_long_run.py`` runs a long sequence with checkpoints on and also records open file
descriptors, the checkpoint size and the bytes the map holds (the issue-13 long-run benchmark).
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import hashlib
import json
import math
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_WORK = Path(tempfile.gettempdir()) / "lsw_bench_slam"
DEFAULT_OUT = "bench_results/slam_bench.json"
# synthetic datasets by name: lsw.io.synthetic.generate_sequence arguments (noise always on)
SYNTHETIC = {
    "bench": dict(size="bench", seed=0, holes=False, frames=None),
    "kinect": dict(size="bench", seed=1, holes=True, frames=300),
    "small": dict(size="small", seed=0, holes=False, frames=None),
    "tiny": dict(size="tiny", seed=0, holes=False, frames=None),
}
REAL = {"7scenes": (SHARED / "data" / "7scenes-redkitchen-150-199", "tum")}
DEFAULT_DATASETS = ("bench", "kinect", "7scenes")
DEFAULT_CONFIGS = ("fast={preset}", "paper={preset}-paper")
# issue 12 targets
TARGET_FPS_GPU, TARGET_TRACK_S, TARGET_MAP_S = 15.0, 0.02, 0.04
TARGET_ATE_7SCENES_M, TARGET_FPS_CPU, TARGET_ATE_CPU_M = 0.015, 1.0, 0.025


def _quiet_warp(wp) -> None:
    wp.config.quiet = True
    wp.config.log_level = getattr(wp, "LOG_WARNING", wp.config.log_level)   # no per-module load lines


def _log(msg: str) -> None:
    print(f"bench_slam: {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------- coupling
def run_like_lsw_run(dataset_path, preset, overrides, device, out, max_frames=None, frame_hook=None,
                     checkpoint_every=0):
    """What ``lsw run DATASET --out OUT --config PRESET --set ... [--checkpoint-every N]`` runs, in this
    process: open the dataset, load the config, make the output folder, ``lsw.cli.run.run_slam`` (frame
    loop with checkpoints every ``checkpoint_every`` frames, finish, metrics, outputs written). The only place that knows the CLI's pieces. ``frame_hook(k, load_s)`` is
    called before the k-th frame (k = 0, 1, ...) is handed to the SLAM, with the seconds it took to load,
    and ``frame_hook(N, None)`` when the frames have run out.
    Returns (slam, metrics, dataset, config, seconds spent opening the dataset and loading the config)."""
    from lsw.cli.run import run_slam
    from lsw.config import load_config
    from lsw.io.color_camera import color_camera_choice
    from lsw.io.datasets import open_dataset

    t0 = time.perf_counter()
    cfg = load_config(preset, overrides=list(overrides))
    ds = open_dataset(dataset_path, max_frames=max_frames, color_camera=color_camera_choice(cfg.input))
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out}: output folder is not empty")
    (out / "submaps").mkdir(parents=True, exist_ok=True)     # as lsw run's _prepare_out
    open_s = time.perf_counter() - t0
    frames = _FrameTap(ds, frame_hook) if frame_hook is not None else ds
    slam, metrics = run_slam(frames, cfg, device=device, progress=False, out=out,
                             checkpoint_every=int(checkpoint_every))
    return slam, metrics, ds, cfg, open_s


class _FrameTap:
    """A dataset seen through a hook (see run_like_lsw_run): plain and prefetching iteration
    (``iter_prefetch``) go through it; everything else (len, name, kind, root, intrinsics, ...) is the
    dataset's."""

    def __init__(self, ds, hook):
        self._ds, self._hook = ds, hook

    def __getattr__(self, name):
        return getattr(self._ds, name)

    def __len__(self):
        return len(self._ds)

    def __getitem__(self, i):
        return self._ds[i]

    def __iter__(self):
        return self._tap(iter(self._ds))

    def iter_prefetch(self, *args, **kwargs):
        return self._tap(iter(self._ds.iter_prefetch(*args, **kwargs)))

    def _tap(self, it):
        k = 0
        while True:
            t0 = time.perf_counter()
            try:
                frame = next(it)
            except StopIteration:
                self._hook(k, None)
                return
            self._hook(k, time.perf_counter() - t0)
            k += 1
            yield frame


@contextlib.contextmanager
def _registration_timer(calls: list, current_frame):
    """Time every registration the loop closer runs (lsw.slam.loop.registration.register.register_submaps,
    which the closer looks up when it first registers); ``calls`` gets one dict per edge attempt. Where
    that function is not there, nothing is patched and per-edge times come from the reports."""
    try:
        import lsw.slam.loop.registration.register as reg
    except ImportError:
        yield False
        return
    real = getattr(reg, "register_submaps", None)
    if real is None:
        yield False
        return

    def timed(P, Q, *a, **kw):
        t0 = time.perf_counter()
        res = real(P, Q, *a, **kw)
        calls.append({"P": int(getattr(P, "id", -1)), "Q": int(getattr(Q, "id", -1)), "frame": current_frame(),
                      "seconds": time.perf_counter() - t0, "success": bool(getattr(res, "success", False))})
        return res

    reg.register_submaps = timed
    try:
        yield True
    finally:
        reg.register_submaps = real


@contextlib.contextmanager
def _output_timer(times: dict):
    """Seconds spent in the parts of what follows the frame loop (keyframe evaluation, PLY writing, the
    report) added up in ``times``: wraps the module attributes lsw.eval.run_outputs looks up."""
    import lsw.eval.run_outputs as ro
    import lsw.eval.report as rep
    import lsw.io.ply as ply
    targets = [(ro, "evaluate_keyframes", "keyframe_eval_s"), (rep, "write_report", "report_s"),
               (ply, "write_gaussians_ply", "ply_s")]
    saved = []
    for mod, name, key in targets:
        real = getattr(mod, name, None)
        if real is None:
            continue
        times.setdefault(key, 0.0)

        def timed(*a, _real=real, _key=key, **kw):
            t = time.perf_counter()
            try:
                return _real(*a, **kw)
            finally:
                times[_key] += time.perf_counter() - t
        setattr(mod, name, timed)
        saved.append((mod, name, real))
    try:
        yield
    finally:
        for mod, name, real in saved:
            setattr(mod, name, real)


# ---------------------------------------------------------------------------------------- measuring
def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _peak_rss_bytes() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


def _stats(xs) -> dict:
    xs = np.asarray([x for x in xs if x is not None and math.isfinite(x)], np.float64)
    if xs.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "max": None, "total": 0.0}
    return {"n": int(xs.size), "mean": float(xs.mean()), "p50": float(np.percentile(xs, 50)),
            "p95": float(np.percentile(xs, 95)), "max": float(xs.max()), "total": float(xs.sum())}


def _series(xs, warmup: int) -> dict:
    """Mean and p95 of a per-frame series, over all frames and without the first ``warmup``."""
    xs = np.asarray(xs, np.float64)
    out = {}
    for key, part in (("per_frame", xs), ("per_frame_steady", xs[warmup:])):
        out[key] = {"mean": float(part.mean()) if part.size else None,
                    "p95": float(np.percentile(part, 95)) if part.size else None}
    return out


def _stage(per_event, per_frame, frames: int, warmup: int, total=None) -> dict:
    """One stage: stats per event (a frame, a keyframe, an edge, a PGO run), per-frame series
    (0 where the stage did not run) and the amortised seconds per frame (total / frames)."""
    ev = _stats(per_event)
    total = ev["total"] if total is None else total
    return {"per_event": ev, **_series(per_frame, warmup),
            "amortised_s_per_frame": total / frames if frames else None, "total_s": total}


def memory_flatness(curve: list, key: str) -> dict | None:
    """Whether memory (``key`` of each curve sample) stays flat: max over the first and second half of
    the frames, and the least-squares slope over the second half in bytes per 1000 frames."""
    pts = [(s["frame"], s[key]) for s in curve if s.get(key) is not None and s.get("phase") == "loop"]
    if len(pts) < 4:
        return None
    f = np.array([p[0] for p in pts], np.float64)
    v = np.array([p[1] for p in pts], np.float64)
    half = f >= f.max() / 2
    slope = float(np.polyfit(f[half], v[half], 1)[0] * 1000) if half.sum() >= 2 else None
    first, second = float(v[~half].max()) if (~half).any() else None, float(v[half].max())
    return {"max_first_half_bytes": first, "max_second_half_bytes": second,
            "ratio_second_to_first": second / first if first else None,
            "slope_second_half_bytes_per_1k_frames": slope, "samples": len(pts)}


def measure_run(job: dict) -> dict:
    """One (dataset, config) run as ``lsw run`` does it, with timings, memory and accuracy."""
    t_proc = time.perf_counter()
    import warp as wp
    _quiet_warp(wp)
    wp.init()
    device = wp.get_device(job["device"])
    cuda = bool(device.is_cuda)
    mempool = cuda and bool(wp.is_mempool_enabled(device))
    startup_s = time.perf_counter() - t_proc + float(job.get("import_s", 0.0))
    ds_spec, cfg_spec = job["dataset"], job["config"]
    tag = f"{ds_spec['name']}/{cfg_spec['name']}"
    mem_every, warmup, print_every = int(job["mem_every"]), int(job["warmup"]), int(job["print_every"])
    curve: list = []
    yields: list = []          # perf_counter when frame k is handed over (k = 0..N-1), then at the end
    load_s: list = []
    done = [False]

    def dev_mem():
        return int(wp.get_mempool_used_mem_current(device)) if mempool else None

    def sample(k, phase):
        curve.append({"frame": int(k), "t_s": time.perf_counter() - t0, "phase": phase,
                      "device_mem_bytes": dev_mem(), "host_rss_bytes": _rss_bytes()})

    def hook(k, load):
        yields.append(time.perf_counter())
        if load is None:
            done[0] = True
        else:
            load_s.append(load)
        if k % mem_every == 0 or load is None:
            sample(k, "loop")
        if print_every and load is not None and k and k % print_every == 0:
            w = yields[-1] - yields[0]
            _log(f"{tag}: frame {k}, {k / w if w > 0 else float('nan'):.2f} frames/s so far")

    def current_frame():
        return -1 if done[0] else len(yields) - 1      # -1: after the frame loop (finish)

    result = {"dataset": ds_spec["name"], "config": cfg_spec["name"], "preset": cfg_spec["preset"],
              "overrides": list(cfg_spec["overrides"]), "device": str(device),
              "device_name": getattr(device, "name", str(device))}
    out_dir = Path(job["out_dir"])
    calls: list = []
    mem_before = dev_mem()
    rss_before = _rss_bytes()
    t0 = time.perf_counter()
    output_times: dict = {}
    with _registration_timer(calls, current_frame) as patched, _output_timer(output_times):
        slam, metrics, ds, cfg, open_s = run_like_lsw_run(ds_spec["path"], cfg_spec["preset"],
                                                          cfg_spec["overrides"], job["device"], out_dir,
                                                          ds_spec.get("max_frames"), hook)
    if cuda:
        wp.synchronize_device(device)
    t_end = time.perf_counter()
    sample(len(slam.results), "after_run")
    wall = t_end - t0
    res = slam.results
    n = len(res)
    t_loop_end = yields[-1] if len(yields) > n else t_end

    w = min(warmup, max(n - 1, 0))
    # ---- stages
    track = [r.tracking_s for r in res[1:]]
    track_pf = [r.tracking_s for r in res]
    from lsw.eval.metrics import mapping_s_per_keyframe
    mapping_kf = mapping_s_per_keyframe([r.mapping_s for r in res], [r.is_keyframe for r in res])
    mapping_pf = [r.mapping_s for r in res]
    loop_pf = [r.loop_s for r in res]
    frame_pf = [r.tracking_s + r.mapping_s + r.loop_s for r in res]
    wall_pf = list(np.diff(np.asarray(yields[: n + 1]))) if len(yields) > n else []
    reports = list(getattr(slam, "loop_reports", []) or [])
    in_loop = {id(r.loop_report): r.index for r in res if r.loop_report is not None}
    pos_of = {r.index: i for i, r in enumerate(res)}

    def per_frame(key):
        """(the reports' seconds[key] values, per-frame series with each added at its frame)."""
        vals, pf = [], np.zeros(n)
        for rep in reports:
            v = (getattr(rep, "seconds", None) or {}).get(key)
            if v is None:
                continue
            vals.append(float(v))
            if in_loop.get(id(rep)) is not None:
                pf[pos_of[in_loop[id(rep)]]] += v
        return vals, pf

    pgo_runs, pgo_pf = per_frame("pgo")
    detect, detect_pf = per_frame("detect")
    reg_pf = np.zeros(n)
    if patched and calls:
        reg_edges = [c["seconds"] for c in calls]
        for c in calls:
            if 0 <= c["frame"] < n:
                reg_pf[c["frame"]] += c["seconds"]
        reg_source = "per call (timed around register_submaps)"
    else:       # the reports' registration seconds, shared by the edges they attempted
        reg_edges = []
        for rep in reports:
            att = sum(bool(getattr(c, "accepted", False)) for c in getattr(rep, "candidates", []))
            s = (getattr(rep, "seconds", {}) or {}).get("register", 0.0)
            if att:
                reg_edges += [s / att] * att
                fidx = in_loop.get(id(rep))
                if fidx is not None:
                    reg_pf[pos_of[fidx]] += s
        reg_source = "report seconds['register'] / edges attempted"
    stages = {
        "tracking": _stage(track, track_pf, n, w),
        "mapping": _stage(mapping_kf, mapping_pf, n, w),
        "registration": _stage(reg_edges, reg_pf, n, w),
        "pgo": _stage(pgo_runs, pgo_pf, n, w),
        "loop_detection": _stage(detect, detect_pf, n, w),
        "loop_s": _stage([x for x in loop_pf if x > 0], loop_pf, n, w),
        "frame_step": _stage(frame_pf, frame_pf, n, w),
        "frame_wall": _stage(wall_pf, wall_pf, n, w),
    }
    loop_closer = getattr(slam, "loop_closer", None)
    edges = list(getattr(loop_closer, "loop_edges", []) or []) if loop_closer is not None else []
    t_w = yields[w] if len(yields) > w else t0
    # run_slam's own clock (metrics wall_s) starts just before the first frame is loaded and stops after
    # finish(): it splits what follows the frame loop into finish and metrics + outputs
    slam_t0 = (yields[0] - load_s[0]) if yields and load_s else t0 + open_s
    finish_end = slam_t0 + float(metrics.get("wall_s") or 0.0)
    finish_end = min(max(finish_end, t_loop_end), t_end)
    dev_peak = int(wp.get_mempool_used_mem_high(device)) if mempool else None
    out_bytes = sum(p.stat().st_size for p in out_dir.rglob("*") if p.is_file())
    ate = (metrics.get("ate") or {})
    kr = metrics.get("keyframe_render") or {}
    result.update({
        "dataset_path": _portable(ds_spec["path"]), "dataset_kind": str(getattr(ds, "kind", "")),
        "max_frames": ds_spec.get("max_frames"), "config_name": cfg.name,
        "resolution": [int(slam.intrinsics.width), int(slam.intrinsics.height)],
        "input_resolution": [int(ds.intrinsics.width), int(ds.intrinsics.height)],
        "frames": n, "keyframes": int(sum(r.is_keyframe for r in res)), "submaps": len(slam.submaps),
        "gaussians": metrics.get("gaussians"),
        "loop_enabled": bool(cfg.loop.enabled),
        "loop_edges": len(edges), "loop_edges_kept": int(sum(bool(getattr(e, "kept", True)) for e in edges)),
        "registrations_attempted": len(reg_edges), "pgo_runs": len(pgo_runs),
        "tracking_failures": list(metrics.get("tracking_failures") or []),
        # Adam iterations / Gauss-Newton evaluations (renders) per tracked frame, mean
        "tracking_evaluations_per_frame": (float(np.mean([r.tracking_iterations for r in res[1:]]))
                                           if n > 1 else None),
        "reinitialisations": list(metrics.get("reinitialisations") or []),
        "ate_rmse_m": ate.get("rmse"), "ate": ate or None,
        "keyframe_psnr_db": kr.get("psnr"), "keyframe_ssim": kr.get("ssim"),
        "keyframe_depth_l1_m": kr.get("depth_l1"),
        "wall_s": wall, "startup_s": startup_s, "open_s": open_s,
        "frame_loop_s": t_loop_end - (yields[0] if yields else t0),
        "after_loop_s": t_end - t_loop_end,
        "setup_s": slam_t0 - (t0 + open_s),            # SLAM construction (and what run_slam does first)
        "finish_s": finish_end - t_loop_end,           # finish(): last submap, its loop closure
        "metrics_and_outputs_s": t_end - finish_end,   # keyframe evaluation, trajectory, PLYs, plot, report
        "outputs_breakdown_s": output_times,          # of which: keyframe evaluation, PLY writing, report
        "run_slam_wall_s": metrics.get("wall_s"),
        "fps": n / wall if wall > 0 else None,
        "fps_excl_warmup": (n - w) / (t_end - t_w) if n > w and t_end > t_w else None,
        "fps_frame_loop_excl_warmup": (n - w) / (t_loop_end - t_w) if n > w and t_loop_end > t_w else None,
        "warmup_frames": w, "frame_hook_ran": bool(yields),
        "stages": stages,
        "registration_timing": reg_source,
        "registrations": calls,
        "load_s": _stats(load_s),
        "peak_device_mem_bytes": dev_peak, "device_mem_before_bytes": mem_before,
        "peak_host_rss_bytes": _peak_rss_bytes(), "host_rss_before_bytes": rss_before,
        "memory_curve": curve,
        "memory_flatness": {"device": memory_flatness(curve, "device_mem_bytes"),
                            "host": memory_flatness(curve, "host_rss_bytes")},
        "outputs_bytes": out_bytes,
        "per_frame": {"tracking_s": _r(track_pf), "mapping_s": _r(mapping_pf), "loop_s": _r(loop_pf),
                      "wall_s": _r(wall_pf), "keyframe": [bool(r.is_keyframe) for r in res],
                      "tracked": [bool(r.tracked) for r in res], "n_gaussians": [int(r.n_gaussians) for r in res]},
        "config_resolved": cfg.to_dict(),
    })
    return result


def _r(xs, nd=6):
    return [round(float(x), nd) for x in xs]


# ---------------------------------------------------------------------------------------- datasets
def _portable(p) -> str:
    """A path without this machine's layout: relative to the repository (or its parent's shared/)."""
    p = Path(p)
    try:
        rp = p.resolve()
    except OSError:
        return str(p)
    for q in (p.absolute(), rp):        # as given first: a shared/ that is a symlink stays ../shared
        for base, prefix in ((REPO, ""), (REPO.parent, "../")):
            try:
                return prefix + str(q.relative_to(base))
            except ValueError:
                continue
    home = Path.home()
    try:
        return "~/" + str(rp.relative_to(home))
    except ValueError:
        return str(p)


def parse_dataset_spec(spec: str) -> dict:
    """``NAME``, ``NAME=PATH`` or ``NAME=PATH:PRESET`` (also ``NAME=:PRESET``) → dict(name, path, preset)."""
    name, _, rest = spec.partition("=")
    name = name.strip()
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name or ""):
        raise ValueError(f"--dataset {spec!r}: expected NAME[=PATH][:PRESET] with a plain NAME")
    path, preset = rest, None
    m = re.fullmatch(r"(.*):([A-Za-z0-9_.-]+)", rest)
    if m:
        path, preset = m.group(1), m.group(2)
    path = path.strip() or None
    if path is None and name not in SYNTHETIC and name not in REAL:
        raise ValueError(f"--dataset {spec!r}: unknown dataset {name!r} without a PATH (known: "
                         f"{', '.join([*SYNTHETIC, *REAL])})")
    return {"name": name, "path": path, "preset": preset}


def parse_config_spec(spec: str) -> dict:
    """``NAME=PRESET[,key=value,...]`` (or ``NAME`` = preset NAME) → dict(name, preset, overrides)."""
    name, sep, rest = spec.partition("=")
    name = name.strip()
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name or ""):
        raise ValueError(f"--config {spec!r}: expected NAME=PRESET[,key=value,...]")
    if not sep:
        return {"name": name, "preset": name, "overrides": []}
    parts = re.split(r",(?=\s*[A-Za-z_][\w.]*\s*=)", rest)
    preset = parts[0].strip()
    if not preset or "=" in preset:
        raise ValueError(f"--config {spec!r}: missing PRESET before the key=value pairs")
    overrides = [p.strip() for p in parts[1:] if p.strip()]
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"--config {spec!r}: {o!r} is not key=value")
    return {"name": name, "preset": preset, "overrides": overrides}


def _synthetic_folder_ok(folder: Path, want: dict) -> tuple[bool, str]:
    """(is a sequence generated with ``want``, why not)."""
    import yaml
    try:
        meta = yaml.safe_load((folder / "scene.yaml").read_text())
    except (OSError, yaml.YAMLError) as exc:
        return False, f"no readable scene.yaml ({exc})"
    from lsw.io.synthetic_scene import SIZES
    frames = want["frames"] or SIZES[want["size"]]["frames"]
    have = {"size": meta.get("size"), "seed": meta.get("seed"), "frames": meta.get("frames"),
            "holes": "depth_holes" in meta, "noise": meta.get("noise")}
    need = {"size": want["size"], "seed": want["seed"], "frames": frames, "holes": bool(want["holes"]),
            "noise": True}
    if meta.get("generator") != "lsw.io.synthetic" or have != need:
        return False, f"scene.yaml says {have}, wanted {need}"
    if not (folder / "rgb.txt").is_file() or not (folder / "groundtruth.txt").is_file():
        return False, "rgb.txt / groundtruth.txt missing"
    return True, ""


def resolve_dataset(spec: dict, work: Path, device: str, kinect_frames: int, long_spec=None) -> dict:
    """Path, preset and (synthetic) generation of one dataset; raises FileNotFoundError / ValueError."""
    name = spec["name"]
    info = {"name": name, "generated": False, "generate_s": None, "synthetic": None}
    synth = dict(long_spec) if long_spec is not None else (dict(SYNTHETIC[name]) if name in SYNTHETIC else None)
    if synth is not None and name == "kinect" and long_spec is None:
        synth["frames"] = kinect_frames
    if synth is not None:
        if spec["path"] is not None:
            folder = Path(spec["path"])
        else:
            tag = f"{name}-{synth['size']}-s{synth['seed']}" + ("-holes" if synth["holes"] else "") + \
                  (f"-{synth['frames']}f" if synth["frames"] else "")
            folder = work / "scenes" / tag
        if folder.is_dir() and any(folder.iterdir()):
            ok, why = _synthetic_folder_ok(folder, synth)
            if not ok:
                raise ValueError(f"{folder}: not the synthetic '{name}' sequence ({why}); it is not empty, so "
                                 "nothing is generated there (give another --work or PATH)")
        else:
            from lsw.io.synthetic import generate_sequence
            _log(f"generating the synthetic '{name}' sequence ({synth}) in {folder} on {device} ...")
            t0 = time.perf_counter()
            generate_sequence(folder, size=synth["size"], seed=synth["seed"], noise=True, device=device,
                              holes=synth["holes"], frames=synth["frames"])
            info.update(generated=True, generate_s=time.perf_counter() - t0)
        info.update(path=str(folder), preset=spec["preset"] or "synthetic", synthetic=synth)
        return info
    if name in REAL and spec["path"] is None:
        path, preset = REAL[name]
    else:
        path, preset = Path(spec["path"]), None
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: dataset folder not found")
    if spec["preset"] is not None:
        preset = spec["preset"]
    if preset is None:
        from lsw.cli.run import default_preset
        from lsw.io.datasets import open_dataset
        preset = default_preset(open_dataset(path))
    info.update(path=str(path), preset=preset)
    return info


# ---------------------------------------------------------------------------------------- running
def _run_child(job: dict, tmp: Path) -> dict:
    """measure_run(job) in a fresh Python process (its own mempool high-water mark and peak RSS)."""
    jpath = tmp / f"job_{os.getpid()}_{time.monotonic_ns()}.json"
    rpath = jpath.with_suffix(".result.json")
    jpath.write_text(json.dumps({**job, "result_path": str(rpath)}))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--_child", str(jpath)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    tail: list = []

    def pump():
        for line in proc.stderr:
            sys.stderr.write(line)
            tail.append(line.rstrip("\n"))
            del tail[:-40]

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        raise
    th.join(timeout=5)
    if rc == 0 and rpath.is_file():
        return json.loads(rpath.read_text())
    return {"error": f"child process exited with {rc}", "stderr_tail": tail[-20:]}


def _profiled(fn, job: dict, top: int) -> dict:
    """fn(job) under cProfile; the result gains ``profile``: the ``top`` functions by own time and by
    cumulative time (seconds, calls) — host work; a CUDA wait shows as time in the synchronising call."""
    import cProfile
    import pstats
    prof = cProfile.Profile()
    result = prof.runcall(fn, job)
    st = pstats.Stats(prof)
    rows = [{"function": f"{Path(k[0]).name}:{k[1]}:{k[2]}", "calls": int(v[1]), "tottime_s": float(v[2]),
             "cumtime_s": float(v[3])} for k, v in st.stats.items()]
    result["profile"] = {"top_tottime": sorted(rows, key=lambda r: -r["tottime_s"])[:top],
                         "top_cumtime": sorted(rows, key=lambda r: -r["cumtime_s"])[:top],
                         "note": "cProfile of the child's measure_run (profiling overhead included in its timings)"}
    return result


def _child_main(job_path: str) -> int:
    t0 = time.perf_counter()
    job = json.loads(Path(job_path).read_text())
    job["import_s"] = time.perf_counter() - t0
    try:
        if job.get("profile"):
            result = _profiled(measure_run, job, int(job["profile"]))
        else:
            result = measure_run(job)
    except Exception as exc:   # recorded by the parent; the traceback is on stderr
        import traceback
        traceback.print_exc()
        result = {"error": f"{type(exc).__name__}: {exc}"}
    from lsw.eval.report import jsonable
    Path(job["result_path"]).write_text(json.dumps(jsonable(result), allow_nan=False))
    return 0


def _git_state() -> dict:
    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None
    status = git("status", "--porcelain", "--", "lsw", "scripts/bench_slam.py")
    files = sorted([*(REPO / "lsw").rglob("*.py"), *(REPO / "lsw" / "configs").glob("*.yaml"),
                    REPO / "scripts" / "bench_slam.py"])
    sources = {str(p.relative_to(REPO)): hashlib.sha1(p.read_bytes()).hexdigest() for p in files if p.is_file()}
    tree = hashlib.sha1("".join(f"{k} {v}\n" for k, v in sources.items()).encode()).hexdigest()
    return {"commit": git("rev-parse", "HEAD"), "dirty_files": status.splitlines() if status else [],
            "sources_sha1": tree, "source_sha1": sources}


def _command(argv) -> list:
    """The command line as typed, with this machine's paths made relative (see _portable)."""
    out = ["python", "scripts/bench_slam.py"]
    for a in argv:
        if "=" in a and not a.startswith("-"):
            k, v = a.split("=", 1)
            out.append(f"{k}={_portable(v) if v.startswith('/') else v}")
        else:
            out.append(_portable(a) if a.startswith("/") else a)
    return out


def run_all(args, argv) -> dict:
    import warp as wp
    _quiet_warp(wp)
    wp.init()
    dev = wp.get_device(args.device)
    git_state = _git_state()        # at the start: what is measured
    work = Path(args.work)
    long_spec = None
    if args.long:
        long_spec = dict(size=args.long_size, seed=0, holes=False, frames=int(args.long))
        ds_specs = [{"name": "long", "path": None, "preset": None}]
        cfg_specs = [parse_config_spec(c) for c in (args.configs or ["fast={preset}"])]
    else:
        ds_specs = [parse_dataset_spec(d) for d in (args.datasets or DEFAULT_DATASETS)]
        cfg_specs = [parse_config_spec(c) for c in (args.configs or DEFAULT_CONFIGS)]
    for what, names in (("--config", [c["name"] for c in cfg_specs]), ("--dataset", [d["name"] for d in ds_specs])):
        if len(set(names)) != len(names):
            raise ValueError(f"{what} names must differ, got {names}")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    runs_dir = Path(args.runs_dir) if args.runs_dir else work / "runs" / stamp
    mem_every = args.mem_every or (max(1, int(args.long) // 400) if args.long else 5)
    datasets, runs = [], []
    interrupted = False
    tmp = Path(tempfile.mkdtemp(prefix="bench_slam_"))
    try:
        for spec in ds_specs:
            try:
                info = resolve_dataset(spec, work, args.device, args.kinect_frames, long_spec)
            except (FileNotFoundError, ValueError) as exc:
                _log(f"dataset {spec['name']}: skipped ({exc})")
                datasets.append({"name": spec["name"], "skipped": True, "error": str(exc)})
                for c in cfg_specs:
                    runs.append({"dataset": spec["name"], "config": c["name"], "skipped": True,
                                 "error": f"dataset: {exc}"})
                continue
            from lsw.io.datasets import open_dataset
            ds = open_dataset(info["path"], max_frames=args.max_frames)
            datasets.append({**info, "path": _portable(info["path"]), "kind": ds.kind, "frames_total": len(
                open_dataset(info["path"])), "frames": len(ds),
                "resolution": [int(ds.intrinsics.width), int(ds.intrinsics.height)]})
            for c in cfg_specs:
                preset = c["preset"].replace("{preset}", info["preset"])
                overrides = list(args.overrides) + list(c["overrides"])
                entry = {"dataset": spec["name"], "config": c["name"], "preset": preset, "overrides": overrides}
                try:
                    from lsw.config import load_config
                    load_config(preset, overrides=overrides)
                except (FileNotFoundError, ValueError) as exc:
                    _log(f"{spec['name']}/{c['name']}: skipped (preset {preset!r}: {exc})")
                    runs.append({**entry, "skipped": True, "error": f"config: {exc}"})
                    continue
                out_dir = runs_dir / f"{spec['name']}-{c['name']}"
                job = {"dataset": {"name": spec["name"], "path": info["path"], "max_frames": args.max_frames},
                       "config": {"name": c["name"], "preset": preset, "overrides": overrides},
                       "device": args.device, "out_dir": str(out_dir), "mem_every": mem_every,
                       "warmup": args.warmup, "print_every": args.print_every, "profile": args.profile}
                _log(f"{spec['name']}/{c['name']}: preset {preset} {' '.join(overrides)} on {args.device} "
                     f"({'this process' if args.in_process else 'child process'}) ...")
                t0 = time.perf_counter()
                if args.in_process:
                    try:
                        r = measure_run(job)
                    except Exception as exc:
                        import traceback
                        traceback.print_exc()
                        r = {"error": f"{type(exc).__name__}: {exc}"}
                else:
                    r = _run_child(job, tmp)
                if "error" in r:
                    _log(f"{spec['name']}/{c['name']}: FAILED ({r['error']})")
                    r = {**entry, **r, "failed": True}
                else:
                    _log(f"{spec['name']}/{c['name']}: {r['frames']} frames in {r['wall_s']:.1f} s "
                         f"({time.perf_counter() - t0:.1f} s with start-up)")
                runs.append(r)
                if not args.keep_outputs and out_dir.is_dir():
                    shutil.rmtree(out_dir, ignore_errors=True)
    except KeyboardInterrupt:
        interrupted = True
        _log("interrupted: writing the runs finished so far")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not args.keep_outputs and runs_dir.is_dir() and not any(runs_dir.iterdir()):
            runs_dir.rmdir()
    return {
        "benchmark": "slam_end_to_end",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": _command(argv),
        "device": str(dev), "device_name": getattr(dev, "name", str(dev)),
        "warp_version": wp.__version__, "python": platform.python_version(), "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "load_average_at_end": list(os.getloadavg()), "git": git_state,
        "isolation": "in-process" if args.in_process else "one child process per run",
        "mode": "long" if args.long else "bench", "interrupted": interrupted,
        "max_frames": args.max_frames, "warmup_frames": args.warmup,
        "mem_every": mem_every, "outputs": _portable(runs_dir) if args.keep_outputs else None,
        "datasets": datasets, "configs": cfg_specs, "global_overrides": list(args.overrides),
        "runs": runs,
        "summary": summarize(runs, datasets, str(dev), getattr(dev, "name", "")),
        "notes": NOTES,
    }


NOTES = {
    "wall_s": "from opening the dataset to lsw run's outputs written (trajectory, PLYs, metrics.json, plot, "
              "report); the process start-up (imports, warp.init) is startup_s, not included",
    "fps": "frames / wall_s; fps_excl_warmup: (frames - warmup) / (wall from handing over frame `warmup` to "
           "the end); fps_frame_loop_excl_warmup: the same up to the last frame (no finish / writing)",
    "stages": "seconds; per_event: per frame (tracking, frame_*), keyframe (mapping), edge attempt "
              "(registration), PGO run (pgo), loop-closer call (loop_detection), frame with loop work "
              "(loop_s); per_frame: the per-frame series (0 where the stage did not run) mean / p95, _steady "
              "without the warm-up frames; amortised_s_per_frame = total / frames (includes the loop closure "
              "run by finish() at the end). loop_s = finishing a submap + loop closure (FrameResult.loop_s); "
              "frame_step = tracking + mapping + loop_s inside SLAM.step; frame_wall = between two frames "
              "handed to the SLAM (loading included)",
    "memory": "device: Warp mempool (CUDA): peak = high-water mark of the process (a child per run unless "
              "in-process, then cumulative), curve = current use every mem_every frames; host: peak RSS "
              "(getrusage), curve = current RSS; memory_flatness: max over the first / second half of the "
              "frames and the slope over the second half",
    "accuracy": "ate_rmse_m and keyframe_psnr_db as lsw run writes them to metrics.json (lsw.eval.metrics.ate on "
                "all frames against the dataset's ground truth; PSNR of the keyframes rendered from their "
                "submaps)",
}


# ---------------------------------------------------------------------------------------- summary
def _brief(r: dict) -> dict:
    st = r.get("stages", {})
    g = lambda s, k: (st.get(s, {}).get(k) if isinstance(st.get(s, {}).get(k), (int, float)) else None)  # noqa: E731
    return {"ate_rmse_m": r.get("ate_rmse_m"), "keyframe_psnr_db": r.get("keyframe_psnr_db"),
            "fps": r.get("fps"), "fps_excl_warmup": r.get("fps_excl_warmup"),
            "tracking_s_mean": st.get("tracking", {}).get("per_event", {}).get("mean"),
            "tracking_s_p95": st.get("tracking", {}).get("per_event", {}).get("p95"),
            "tracking_evaluations_per_frame": r.get("tracking_evaluations_per_frame"),
            "mapping_s_per_keyframe": st.get("mapping", {}).get("per_event", {}).get("mean"),
            "mapping_s_per_frame": g("mapping", "amortised_s_per_frame"),
            "registration_s_per_edge": st.get("registration", {}).get("per_event", {}).get("mean"),
            "pgo_s_per_run": st.get("pgo", {}).get("per_event", {}).get("mean"),
            "loop_edges_kept": r.get("loop_edges_kept"), "frames": r.get("frames"),
            "peak_device_mem_bytes": r.get("peak_device_mem_bytes"),
            "peak_host_rss_bytes": r.get("peak_host_rss_bytes"),
            "memory_flatness": r.get("memory_flatness"),
            "tracking_failures": len(r.get("tracking_failures") or [])}


def _ratio(a, b):
    return a / b if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b else None


def summarize(runs: list, datasets: list, device: str, device_name: str) -> dict:
    ok = [r for r in runs if not r.get("skipped") and not r.get("failed")]
    by_ds: dict = {}
    for r in ok:
        by_ds.setdefault(r["dataset"], {})[r["config"]] = _brief(r)
    out = {"per_dataset": by_ds, "fast_vs_paper": {}, "targets": {}}
    for ds, cf in by_ds.items():
        f, p = cf.get("fast"), cf.get("paper")
        if f and p:
            out["fast_vs_paper"][ds] = {
                "ate_fast_over_paper": _ratio(f["ate_rmse_m"], p["ate_rmse_m"]),
                "fast_at_least_as_accurate": (f["ate_rmse_m"] <= p["ate_rmse_m"])
                if f["ate_rmse_m"] is not None and p["ate_rmse_m"] is not None else None,
                "fps_speedup": _ratio(f["fps"], p["fps"]),
                "tracking_speedup": _ratio(p["tracking_s_mean"], f["tracking_s_mean"]),
                "mapping_per_frame_speedup": _ratio(p["mapping_s_per_frame"], f["mapping_s_per_frame"]),
                "psnr_fast_minus_paper_db": (f["keyframe_psnr_db"] - p["keyframe_psnr_db"])
                if f["keyframe_psnr_db"] is not None and p["keyframe_psnr_db"] is not None else None}
    full = {d["name"]: (d.get("frames") == d.get("frames_total")) for d in datasets if not d.get("skipped")}
    h100 = "H100" in (device_name or "")
    for r in ok:
        key = f"{r['dataset']}/{r['config']}"
        b = _brief(r)
        judged_full = full.get(r["dataset"], False) and r.get("resolution") == [640, 480]
        t = {}
        if r["dataset"] == "bench" and r["config"] == "fast":
            t["h100_fps_ge_15"] = {"measured": b["fps"], "target": TARGET_FPS_GPU,
                                   "met": (b["fps"] >= TARGET_FPS_GPU) if h100 and judged_full and b["fps"] else None}
            t["h100_tracking_le_0.02s"] = {"measured": b["tracking_s_mean"], "target": TARGET_TRACK_S,
                                           "met": (b["tracking_s_mean"] <= TARGET_TRACK_S)
                                           if h100 and judged_full and b["tracking_s_mean"] is not None else None}
            t["h100_mapping_le_0.04s_per_frame"] = {
                "measured": b["mapping_s_per_frame"], "target": TARGET_MAP_S,
                "met": (b["mapping_s_per_frame"] <= TARGET_MAP_S)
                if h100 and judged_full and b["mapping_s_per_frame"] is not None else None}
            p = by_ds.get("bench", {}).get("paper")
            if p:
                t["ate_le_paper_path"] = {"measured": b["ate_rmse_m"], "target": p["ate_rmse_m"],
                                          "met": out["fast_vs_paper"].get("bench", {}).get("fast_at_least_as_accurate")
                                          if judged_full else None}
        if r["dataset"] == "7scenes" and r["config"] == "fast":
            t["ate_le_1.5cm"] = {"measured": b["ate_rmse_m"], "target": TARGET_ATE_7SCENES_M,
                                 "met": (b["ate_rmse_m"] <= TARGET_ATE_7SCENES_M)
                                 if judged_full and b["ate_rmse_m"] is not None else None}
        if r["dataset"] == "7scenes" and r.get("preset") == "cpu" and device.startswith("cpu"):
            t["cpu_fps_ge_1"] = {"measured": b["fps"], "target": TARGET_FPS_CPU,
                                 "met": (b["fps"] >= TARGET_FPS_CPU) if judged_full and b["fps"] else None}
            t["cpu_ate_le_2.5cm"] = {"measured": b["ate_rmse_m"], "target": TARGET_ATE_CPU_M,
                                     "met": (b["ate_rmse_m"] <= TARGET_ATE_CPU_M)
                                     if judged_full and b["ate_rmse_m"] is not None else None}
        if t:
            out["targets"][key] = t
    skipped = [f"{r['dataset']}/{r['config']}: {r.get('error')}" for r in runs
               if r.get("skipped") or r.get("failed")]
    out["skipped_or_failed"] = skipped
    return out


def _f(x, spec, scale=1.0):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x * scale, spec)


def print_table(doc: dict) -> None:
    print(f"SLAM end to end on {doc['device_name']} ({doc['device']}), warp {doc['warp_version']}, "
          f"{doc['isolation']}")
    head = ("dataset", "config", "preset", "frames", "kf", "sub", "edges", "ATE cm", "PSNR", "track ms",
            "p95", "ev/fr", "map/kf ms", "map/fr ms", "reg/edge s", "PGO s", "FPS", "FPS>wu", "dev MB", "RSS MB", "fail")
    rows = []
    for r in doc["runs"]:
        if r.get("skipped") or r.get("failed"):
            rows.append((r["dataset"], r["config"], r.get("preset", "-"),
                         "skipped" if r.get("skipped") else "FAILED", *["" for _ in head[4:]]))
            continue
        b = _brief(r)
        rows.append((r["dataset"], r["config"], r["preset"], str(r["frames"]), str(r["keyframes"]),
                     str(r["submaps"]), f"{r['loop_edges_kept']}/{r['loop_edges']}",
                     _f(b["ate_rmse_m"], ".2f", 100), _f(b["keyframe_psnr_db"], ".1f"),
                     _f(b["tracking_s_mean"], ".1f", 1e3), _f(b["tracking_s_p95"], ".1f", 1e3),
                     _f(b["tracking_evaluations_per_frame"], ".1f"),
                     _f(b["mapping_s_per_keyframe"], ".1f", 1e3), _f(b["mapping_s_per_frame"], ".1f", 1e3),
                     _f(b["registration_s_per_edge"], ".3f"), _f(b["pgo_s_per_run"], ".3f"),
                     _f(b["fps"], ".2f"), _f(b["fps_excl_warmup"], ".2f"),
                     _f(b["peak_device_mem_bytes"], ".0f", 2 ** -20), _f(b["peak_host_rss_bytes"], ".0f", 2 ** -20),
                     str(b["tracking_failures"])))
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    for ds, c in doc["summary"]["fast_vs_paper"].items():
        print(f"  {ds}: fast/paper ATE {_f(c['ate_fast_over_paper'], '.2f')}x, FPS {_f(c['fps_speedup'], '.2f')}x, "
              f"tracking {_f(c['tracking_speedup'], '.1f')}x faster")
    for r in doc["runs"]:
        mf = (r.get("memory_flatness") or {}).get("device") or (r.get("memory_flatness") or {}).get("host")
        if doc["mode"] == "long" and mf:
            mb = 2 ** -20
            print(f"  {r['dataset']}/{r['config']} memory: max first half {_f(mf['max_first_half_bytes'], '.0f', mb)}"
                  f" MB, second half {_f(mf['max_second_half_bytes'], '.0f', mb)} MB, slope "
                  f"{_f(mf['slope_second_half_bytes_per_1k_frames'], '.1f', mb)} MB / 1000 frames")
    for s in doc["summary"]["skipped_or_failed"]:
        print(f"  skipped/failed: {s}")


def merge(paths) -> dict:
    """One document from several bench_slam JSON files (e.g. datasets run in separate commands):
    their runs and datasets in order, the summary recomputed; the parts' commands and devices kept."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    first = docs[0]
    names = {d.get("device_name") for d in docs}
    if len(names) > 1:
        _log(f"warning: merging runs from different devices: {sorted(map(str, names))}")
    out = {k: v for k, v in first.items() if k not in ("runs", "datasets", "summary", "command")}
    out["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    out["merged_from"] = [{"command": d.get("command"), "created": d.get("created"),
                           "device_name": d.get("device_name"),
                           "git_sources_sha1": (d.get("git") or {}).get("sources_sha1")} for d in docs]
    out["command"] = ["python", "scripts/bench_slam.py", "--merge", *(_portable(p) for p in paths)]
    out["datasets"] = [ds for d in docs for ds in d.get("datasets", [])]
    out["runs"] = [r for d in docs for r in d.get("runs", [])]
    out["summary"] = summarize(out["runs"], out["datasets"], out.get("device", ""), out.get("device_name", ""))
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda:0, ... (default cpu)")
    ap.add_argument("--dataset", dest="datasets", action="append", default=None, metavar="NAME[=PATH][:PRESET]",
                    help=f"repeatable; default {', '.join(DEFAULT_DATASETS)}; known names: "
                         f"{', '.join([*SYNTHETIC, *REAL])}")
    ap.add_argument("--config", dest="configs", action="append", default=None, metavar="NAME=PRESET[,k=v,...]",
                    help="repeatable; {preset} = the dataset's preset; default fast={preset} paper={preset}-paper")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every run (repeatable)")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of each dataset")
    ap.add_argument("--kinect-frames", type=int, default=SYNTHETIC["kinect"]["frames"],
                    help="frames of the synthetic kinect sequence (default %(default)s: the bench path's first loop)")
    ap.add_argument("--long", type=int, default=None, metavar="N",
                    help="long-run mode: one synthetic run of N frames recording the memory curve")
    ap.add_argument("--long-size", default="small", choices=("tiny", "small", "bench"))
    ap.add_argument("--work", default=str(DEFAULT_WORK), help="scenes/ and runs/ go here (default %(default)s)")
    ap.add_argument("--runs-dir", default=None, help="lsw run output folders (default WORK/runs/<UTC time>)")
    ap.add_argument("--keep-outputs", action="store_true", help="keep each run's lsw run outputs")
    ap.add_argument("--in-process", action="store_true",
                    help="all runs in this process (peak memory is then cumulative over the runs)")
    ap.add_argument("--warmup", type=int, default=5, help="frames left out of the steady-state FPS (default 5)")
    ap.add_argument("--mem-every", type=int, default=None,
                    help="memory curve sample every N frames (default 5; --long: N/400)")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="cProfile each run (child processes only) and record its top N functions")
    ap.add_argument("--print-every", type=int, default=50, help="progress line every N frames (0: none)")
    ap.add_argument("--out", default=DEFAULT_OUT, help="JSON output (default %(default)s)")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="merge bench_slam JSON files (e.g. datasets run in separate commands) into --out")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args._child:
        return _child_main(args._child)
    for name in ("max_frames", "long", "kinect_frames", "mem_every"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if args.warmup < 0 or args.print_every < 0:
        raise SystemExit("--warmup and --print-every must be >= 0")
    doc = merge(args.merge) if args.merge else run_all(args, argv)
    from lsw.eval.report import jsonable
    from lsw.io.atomic import atomic_write_text
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    print_table(doc)
    print(f"wrote {out}")
    return 1 if any(r.get("failed") for r in doc["runs"]) else 0


if __name__ == "__main__":
    sys.exit(main())
