#!/usr/bin/env python
"""Long-run stability benchmark (issue 13) → JSON: an N-frame tiny synthetic run as ``lsw run`` does it
(``--checkpoint-every`` on), with a curve every ``--sample-every`` frames of host RSS, open file
descriptors, checkpoint size, submaps, device memory (CUDA: Warp's mempool in use) and the bytes the
map legitimately holds (every submap's Gaussians, keyframe images and descriptors, the place
recogniser's per-keyframe features), and a pass / fail judgement of "flat after the first submaps".

    python scripts/bench_long_run.py --device cpu --frames 5000 --out bench_results/long_run_5000_tiny_cpu.json
    python scripts/bench_long_run.py --device cuda:0 --frames 5000 --out bench_results/long_run_5000_tiny_h100.json

What is judged (the steady window: samples after ``--first-submaps`` submaps have started and after
``--skip-fraction`` of the frames), each by the least-squares slope per 1000 frames over the window's
second half (the whole window's slope is reported too: a leak grows in any stretch, while the ramp of
the first submaps — allocator high-water marks that follow the growing checkpoint's serialisation
buffers, first-use code paths — settles):

  * open file descriptors: |slope| <= ``--tol-fds`` per 1000 frames and at most ``--tol-fds-range`` apart;
  * device memory in use (CUDA; finished submaps live on the host): |slope| <= ``--tol-device-mib``;
  * host RSS minus the map's retained bytes: |slope| <= ``--tol-host-mib`` (a global map grows with its
    submaps by design: what must not grow is everything else; the raw RSS slope is reported too, and its
    anonymous and file-backed parts, /proc/self/status RssAnon / RssFile: shared libraries' pages come and
    go with the page cache);
  * the live heap (glibc ``mallinfo2`` in-use bytes, ``lsw.io.host_memory``) minus the map's retained
    bytes, same tolerance: a leak of allocations shows here, allocator free pages (which the frame loop
    hands back with ``malloc_trim``) do not;
  * checkpoint size minus the map's saved bytes (the retained bytes without the caches, which a
    checkpoint drops, with the active submap): |slope| <= ``--tol-checkpoint-mib`` (a checkpoint holds
    the whole map and the per-frame records: pose, ground truth, frame result).

The tiny path is a 120-frame periodic figure-of-eight whose every pose stays within the default
0.5 m / 50 deg of frame 0, so the motion trigger would keep one submap: the default ``--set`` starts a
submap every 250 frames (``submaps.trigger=interval``), 20 submaps in 5000 frames, and registers at
most 2 loop candidates per finished submap (``loop.closure.max_candidates=2``; every submap overlaps
every earlier one on this path).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from lsw.io.host_memory import heap_stats  # noqa: E402
from scripts.bench_slam import (_command, _git_state, _log, _portable, _quiet_warp, _rss_bytes,  # noqa: E402
                                resolve_dataset, run_like_lsw_run)

MIB = 2.0 ** 20
DEFAULT_SETS = ("submaps.trigger=interval", "submaps.interval=250", "loop.closure.max_candidates=2",
                "run.plot=false")


def open_fds() -> int | None:
    """Open file descriptors of this process (/proc/self/fd; None where there is no /proc)."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return None


def rss_split_bytes() -> dict:
    """Resident bytes by kind (/proc/self/status RssAnon, RssFile, RssShmem; {} where there is no /proc):
    anonymous pages are the process's own memory, file-backed ones (shared libraries, mapped files) come
    and go with the system's page cache."""
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in ("RssAnon", "RssFile", "RssShmem"):
                    out[key] = int(rest.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        return {}
    return out


def checkpoint_bytes(out: Path) -> int:
    """Bytes of the run's checkpoint in ``out`` (files or folders named checkpoint*, temporaries excluded);
    0 before the first save."""
    total = 0
    for p in out.glob("checkpoint*"):
        if p.is_file():
            total += p.stat().st_size
        elif p.is_dir():
            total += sum(q.stat().st_size for q in p.rglob("*") if q.is_file())
    return total


def _nbytes(x) -> int:
    if x is None:
        return 0
    if isinstance(x, np.ndarray):
        return int(x.nbytes)
    if isinstance(x, dict):
        return sum(_nbytes(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return sum(_nbytes(v) for v in x)
    return int(getattr(x, "nbytes", 0) or 0)


_KDTREE_NODE_BYTES = 72     # scipy's ckdtreenode: 4 intp, 1 double, 2 pointers, 2 intp


def _tree_bytes(tree) -> int:
    """Approximate bytes of a scipy cKDTree: its data copy, index array and nodes."""
    if tree is None:
        return 0
    return _nbytes(getattr(tree, "data", None)) + _nbytes(getattr(tree, "indices", None)) + \
        _KDTREE_NODE_BYTES * int(getattr(tree, "size", 0) or 0)


def retained_map_bytes(slam) -> dict:
    """Bytes the map holds by design, per kind: finished submaps' host Gaussians, the active submap's
    Gaussians (device; 56 bytes each), stored keyframe images, submap descriptors, the loop closer's
    per-keyframe place-recognition features (ORB descriptors, thumbnails, BoW histograms, the descriptor
    matrix) and the per-submap caches the loop closer reads (the Gaussian-centre KD-tree of every finished
    submap, downscaled keyframe images of registration)."""
    host_g = dev_g = images = desc = caches = 0
    for sm in slam.submaps:
        if isinstance(sm.gaussians, dict):
            host_g += _nbytes(sm.gaussians)
        elif sm.gaussians is not None:
            dev_g += 56 * len(sm)
        images += _nbytes(sm.keyframe_rgb) + _nbytes(sm.keyframe_depth)
        desc += _nbytes(sm.descriptors)
        tree = sm.__dict__.get("_centre_tree")
        caches += _tree_bytes(tree[1]) if isinstance(tree, tuple) and len(tree) == 2 else 0
        for hit in (sm.__dict__.get("_keyframe_cache") or {}).values():
            caches += _nbytes(list(hit[2:]))            # (source rgb, source depth, small rgb, small depth)
    rec = getattr(getattr(slam, "loop_closer", None), "recognizer", None)
    features = sum(_nbytes(getattr(rec, k, None)) for k in ("_orb", "_thumb", "_hist", "_cache")) \
        if rec is not None else 0
    records = len(getattr(slam, "results", [])) * _record_bytes(slam)
    out = {"host_gaussians": host_g, "active_gaussians": dev_g, "keyframe_images": images,
           "submap_descriptors": desc, "place_features": features, "submap_caches": caches,
           "per_frame_records": records}
    out["host_total"] = host_g + images + desc + features + caches + records
    return out


def _record_bytes(slam) -> int:
    """Host bytes one processed frame adds by design: its FrameResult (object, dict, c2w) and the
    submap-local pose kept for trajectory(), plus the ground-truth pose the frame loop keeps (estimated
    from the last frame)."""
    res = getattr(slam, "results", None)
    if not res:
        return 0
    r = res[-1]
    pose = sys.getsizeof(np.eye(4))                   # a (4,4) float64 array with its header
    return sys.getsizeof(r) + sys.getsizeof(getattr(r, "__dict__", {})) + 3 * pose + 8


def fit_slope(frames, values) -> dict | None:
    """Least-squares slope per 1000 frames, intercept, residual std and range of ``values``."""
    f = np.asarray(frames, np.float64)
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    f, v = f[ok], v[ok]
    if f.size < 3 or np.ptp(f) == 0:
        return None
    a, b = np.polyfit(f, v, 1)
    resid = v - (a * f + b)
    return {"slope_per_1k_frames": float(a * 1000.0), "intercept": float(b), "residual_std": float(resid.std()),
            "min": float(v.min()), "max": float(v.max()), "first": float(v[0]), "last": float(v[-1]),
            "samples": int(f.size)}


def judge(curve: list, frames: int, first_submaps: int, skip_fraction: float, tol: dict) -> dict:
    """The steady window and the pass / fail of each quantity (see the module doc): each is fitted over the
    whole window (``window``) and over its second half (``second_half``, what is judged: a leak grows in
    any stretch, while a bounded ramp of the first submaps — allocator high-water marks, first-use code
    paths — settles)."""
    start = max(int(skip_fraction * frames), 0)
    for s in curve:
        if s["submaps"] >= first_submaps + 1:
            start = max(start, s["frame"])
            break
    else:
        start = None
    res = {"steady_from_frame": start, "first_submaps": first_submaps, "tolerances": tol, "checks": {}}
    if start is None:
        res["pass"] = False
        res["why"] = f"fewer than {first_submaps + 1} submaps: nothing after the first submaps to judge"
        return res
    st = [s for s in curve if s["frame"] >= start]
    fr = np.array([s["frame"] for s in st], np.float64)
    half = fr >= (fr[0] + fr[-1]) / 2.0
    res["second_half_from_frame"] = int(fr[half][0]) if half.any() else None
    ret = np.array([s["retained"]["host_total"] for s in st], np.float64)
    # what a checkpoint holds of it: not the caches (dropped on save), but the active submap (host copies)
    saved = np.array([s["retained"]["host_total"] - s["retained"].get("submap_caches", 0)
                      + s["retained"].get("active_gaussians", 0) for s in st], np.float64)

    def series(key):
        return np.array([np.nan if s.get(key) is None else s[key] for s in st], np.float64)

    def fits(values, keep=None):
        keep = np.isfinite(values) if keep is None else keep
        return {"window": fit_slope(fr[keep], values[keep]), "second_half": fit_slope(fr[keep & half], values[keep & half])}

    def slope_ok(f, limit):
        return f is not None and abs(f["slope_per_1k_frames"]) <= limit

    checks = res["checks"]
    fds = series("open_fds")
    if np.isfinite(fds).any():
        f = fits(fds)
        checks["open_fds"] = {**f, "tolerance_per_1k_frames": tol["fds"], "tolerance_range": tol["fds_range"],
                              "pass": slope_ok(f["second_half"], tol["fds"])
                              and f["window"]["max"] - f["window"]["min"] <= tol["fds_range"]}
    dev = series("device_mem_bytes")
    if np.isfinite(dev).any():
        f = fits(dev)
        checks["device_mem"] = {**f, "tolerance_mib_per_1k_frames": tol["device_mib"],
                                "pass": slope_ok(f["second_half"], tol["device_mib"] * MIB)}
    rss = series("host_rss_bytes")
    f = fits(rss - ret)
    split = {f"{k}_rss": fits(series(f"host_{k}_rss_bytes")) for k in ("anon", "file")
             if np.isfinite(series(f"host_{k}_rss_bytes")).sum() >= 3}
    if "anon_rss" in split:
        split["anon_rss_minus_map"] = fits(series("host_anon_rss_bytes") - ret)
    checks["host_rss_minus_map"] = {**f, "raw_rss": fits(rss), "map": fits(ret), **split,
                                    "tolerance_mib_per_1k_frames": tol["host_mib"],
                                    "pass": slope_ok(f["second_half"], tol["host_mib"] * MIB)}
    heap = series("heap_in_use_bytes")          # live allocations (glibc mallinfo2): a leak shows here
    if np.isfinite(heap).any():
        f = fits(heap - ret)
        checks["heap_in_use_minus_map"] = {**f, "tolerance_mib_per_1k_frames": tol["host_mib"],
                                           "pass": slope_ok(f["second_half"], tol["host_mib"] * MIB)}
    ck = series("checkpoint_bytes")
    have = np.isfinite(ck) & (ck > 0)
    if (have & half).sum() >= 3:
        f = fits(ck - saved, have)
        checks["checkpoint_minus_map"] = {**f, "raw_checkpoint": fits(ck, have),
                                          "tolerance_mib_per_1k_frames": tol["checkpoint_mib"],
                                          "pass": slope_ok(f["second_half"], tol["checkpoint_mib"] * MIB)}
    else:
        checks["checkpoint_minus_map"] = {"window": None, "second_half": None, "pass": False,
                                          "why": "fewer than 3 checkpoints in the window's second half"}
    res["pass"] = all(c["pass"] for c in checks.values())
    return res


class _TimeUp(Exception):
    """Raised from the frame hook when ``--max-seconds`` has passed (the run stops at that frame)."""


def measure(args, dataset_path: str, preset: str, overrides: list, out_dir: Path) -> dict:
    """Run and sample; returns the curve and the run's figures. With ``args.max_seconds`` > 0 the run stops
    at the first frame after that many seconds (``run.stopped_at_frame``; no finish, metrics or outputs):
    the curve so far is judged as a run of that many frames."""
    import warp as wp
    device = wp.get_device(args.device)
    mempool = bool(device.is_cuda) and bool(wp.is_mempool_enabled(device))
    curve: list = []
    state = {"slam": None, "t0": time.perf_counter()}

    def sample(k, phase):
        slam = state["slam"]
        curve.append({
            "frame": int(k), "phase": phase, "t_s": round(time.perf_counter() - state["t0"], 3),
            "host_rss_bytes": _rss_bytes(), "open_fds": open_fds(),
            **{f"host_{k[3:].lower()}_rss_bytes": v for k, v in rss_split_bytes().items()},
            "heap_in_use_bytes": (heap_stats() or {}).get("in_use_bytes"),
            "device_mem_bytes": int(wp.get_mempool_used_mem_current(device)) if mempool else None,
            "checkpoint_bytes": checkpoint_bytes(out_dir),
            "submaps": len(slam.submaps) if slam is not None else 0,
            "keyframes": int(sum(r.is_keyframe for r in slam.results)) if slam is not None else 0,
            "retained": retained_map_bytes(slam) if slam is not None else retained_map_bytes(_Empty())})

    import lsw.slam.system as system
    real_init = system.SLAM.__init__

    def init_and_keep(self, *a, **kw):         # the run's SLAM object, for the submap / map figures
        real_init(self, *a, **kw)
        state["slam"] = self

    def hook(k, load):
        stop = load is not None and args.max_seconds > 0 and k and time.perf_counter() - state["t0"] > args.max_seconds
        if stop or load is None or k % args.sample_every == 0:
            if mempool:
                wp.synchronize_device(device)
            sample(k, "loop" if load is not None else "end_of_frames")
        if stop:
            raise _TimeUp(k)
        if load is not None and args.print_every and k and k % args.print_every == 0:
            s = curve[-1]
            _log(f"frame {k}: {k / (time.perf_counter() - state['t0']):.2f} frames/s, {s['submaps']} submaps, "
                 f"RSS {s['host_rss_bytes'] / MIB:.0f} MiB (map {s['retained']['host_total'] / MIB:.1f}), "
                 f"fds {s['open_fds']}, checkpoint {s['checkpoint_bytes'] / MIB:.1f} MiB")

    system.SLAM.__init__ = init_and_keep
    stopped = None
    try:
        state["t0"] = time.perf_counter()
        slam, metrics, ds, cfg, open_s = run_like_lsw_run(dataset_path, preset, overrides, args.device, out_dir,
                                                          frame_hook=hook, checkpoint_every=args.checkpoint_every)
    except _TimeUp as up:
        stopped = int(up.args[0])
    finally:
        system.SLAM.__init__ = real_init
    wall = time.perf_counter() - state["t0"]
    if stopped is None:
        sample(len(slam.results), "after_run")
    else:
        slam, metrics = state["slam"], {}
        _log(f"--max-seconds {args.max_seconds:g} reached: stopped at frame {stopped} ({wall:.1f} s)")
    res = slam.results
    frames = len(res) if stopped is None else stopped
    ate = metrics.get("ate") or {}
    failures = metrics.get("tracking_failures")
    return {"curve": curve, "run": {
        "frames": frames, "keyframes": int(sum(r.is_keyframe for r in res)), "submaps": len(slam.submaps),
        "gaussians": metrics.get("gaussians"), "tracking_failures": None if stopped else len(failures or []),
        "loop_edges": len(getattr(slam.loop_closer, "loop_edges", []) or []) if slam.loop_closer else 0,
        "pgo_runs": int(getattr(slam.loop_closer, "pgo_count", 0) or 0) if slam.loop_closer else 0,
        "ate_rmse_m": ate.get("rmse"), "wall_s": wall, "fps": frames / wall if wall > 0 else None,
        "submaps_on_device_at_end": sum(not s.finished for s in slam.submaps),
        "config_name": slam.cfg.name, "resolution": [int(slam.intrinsics.width), int(slam.intrinsics.height)],
        **({"frames_requested": int(args.frames), "stopped_at_frame": stopped} if stopped is not None else {})}}


class _Empty:
    submaps: list = []
    loop_closer = None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda:0, ... (default cpu)")
    ap.add_argument("--frames", type=int, default=5000, help="frames of the synthetic sequence (default %(default)s)")
    ap.add_argument("--size", default="tiny", choices=("tiny", "small", "bench"))
    ap.add_argument("--config", default="synthetic", help="preset (default %(default)s: the fast front end)")
    ap.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                    help=f"config overrides (repeatable; default {' '.join(DEFAULT_SETS)}; giving any replaces them)")
    ap.add_argument("--checkpoint-every", type=int, default=100, help="as lsw run (default %(default)s)")
    ap.add_argument("--sample-every", type=int, default=10, help="curve sample every N frames (default %(default)s)")
    ap.add_argument("--first-submaps", type=int, default=2,
                    help="the steady window starts when submap N+1 starts (default %(default)s)")
    ap.add_argument("--skip-fraction", type=float, default=0.1,
                    help="... and not before this fraction of the frames (default %(default)s)")
    ap.add_argument("--tol-fds", type=float, default=1.0, help="open fds: max |slope| per 1000 frames")
    ap.add_argument("--tol-fds-range", type=float, default=4.0, help="open fds: max spread in the window")
    ap.add_argument("--tol-device-mib", type=float, default=1.0, help="device memory: MiB per 1000 frames")
    ap.add_argument("--tol-host-mib", type=float, default=4.0, help="RSS minus the map: MiB per 1000 frames")
    ap.add_argument("--tol-checkpoint-mib", type=float, default=2.0,
                    help="checkpoint minus the map: MiB per 1000 frames")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "lsw_bench_slam"),
                    help="scenes/ (generated once, reused) and the run folder go here (default %(default)s)")
    ap.add_argument("--keep-outputs", action="store_true", help="keep the lsw run output folder (WORK/runs/...)")
    ap.add_argument("--print-every", type=int, default=250, help="progress line every N frames (0: none)")
    ap.add_argument("--max-seconds", type=float, default=0.0,
                    help="stop the run at the first frame after this many seconds and judge what ran (0: off)")
    ap.add_argument("--out", default="bench_results/long_run.json", help="JSON output (default %(default)s)")
    ap.add_argument("--rejudge", default=None, metavar="JSON",
                    help="judge the curve of an earlier run's JSON again (window / tolerance options) into --out; "
                         "the judgement written at run time is kept as judgement_at_run")
    return ap


def rejudge(args, argv) -> int:
    doc = json.loads(Path(args.rejudge).read_text())
    tol = {"fds": args.tol_fds, "fds_range": args.tol_fds_range, "device_mib": args.tol_device_mib,
           "host_mib": args.tol_host_mib, "checkpoint_mib": args.tol_checkpoint_mib}
    doc.setdefault("judgement_at_run", doc.get("judgement"))
    loop_curve = [s for s in doc["curve"] if s["phase"] == "loop"]
    doc["judgement"] = judge(loop_curve, int(doc["run"]["frames"]), args.first_submaps, args.skip_fraction, tol)
    doc["rejudge_command"] = ["python", "scripts/bench_long_run.py", *argv]
    from lsw.eval.report import jsonable
    from lsw.io.atomic import atomic_write_text
    atomic_write_text(Path(args.out), json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    print_summary(doc)
    print(f"wrote {args.out}")
    return 0 if doc["judgement"]["pass"] else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    for name in ("frames", "checkpoint_every", "sample_every"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    if args.rejudge:
        return rejudge(args, argv)
    import warp as wp
    _quiet_warp(wp)
    wp.init()
    dev = wp.get_device(args.device)
    git_state = _git_state()
    work = Path(args.work)
    spec = dict(size=args.size, seed=0, holes=False, frames=int(args.frames))
    info = resolve_dataset({"name": "long", "path": None, "preset": None}, work, args.device, 0, spec)
    overrides = list(DEFAULT_SETS if args.overrides is None else args.overrides)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out_dir = work / "runs" / f"long-{stamp}-{os.getpid()}"
    _log(f"{args.frames} frames ({args.size}) on {dev}, preset {args.config} {' '.join(overrides)}, "
         f"checkpoint every {args.checkpoint_every} -> {out_dir}")
    m = measure(args, info["path"], args.config, overrides, out_dir)
    tol = {"fds": args.tol_fds, "fds_range": args.tol_fds_range, "device_mib": args.tol_device_mib,
           "host_mib": args.tol_host_mib, "checkpoint_mib": args.tol_checkpoint_mib}
    loop_curve = [s for s in m["curve"] if s["phase"] == "loop"]
    verdict = judge(loop_curve, m["run"]["frames"], args.first_submaps, args.skip_fraction, tol)
    if not args.keep_outputs:
        import shutil
        shutil.rmtree(out_dir, ignore_errors=True)
    doc = {
        "benchmark": "long_run",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": _command(argv)[:1] + ["scripts/bench_long_run.py"] + _command(argv)[2:],
        "device": str(dev), "device_name": getattr(dev, "name", str(dev)), "warp_version": wp.__version__,
        "python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "load_average_at_end": list(os.getloadavg()), "git": git_state,
        "environment": {k: v for k, v in sorted(os.environ.items()) if k.startswith(("MALLOC_", "LSW_"))},
        "dataset": {**info, "path": _portable(info["path"])}, "preset": args.config, "overrides": overrides,
        "checkpoint_every": args.checkpoint_every, "sample_every": args.sample_every,
        "outputs": _portable(out_dir) if args.keep_outputs else None,
        "run": m["run"], "judgement": verdict, "curve": m["curve"],
        "notes": {"retained": "bytes the map holds by design (see retained_map_bytes); host_total excludes the "
                              "active submap (on the device on CUDA)",
                  "slopes": "least-squares over the steady window, per 1000 frames"},
    }
    from lsw.eval.report import jsonable
    from lsw.io.atomic import atomic_write_text
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    print_summary(doc)
    print(f"wrote {out}")
    return 0 if verdict["pass"] else 1


def print_summary(doc: dict) -> None:
    r, j = doc["run"], doc["judgement"]
    ate = r["ate_rmse_m"] * 100 if r.get("ate_rmse_m") is not None else float("nan")
    print(f"long run on {doc['device_name']}: {r['frames']} frames, {r['submaps']} submaps, {r['keyframes']} keyframes, "
          f"{r['fps']:.2f} frames/s, ATE {ate:.2f} cm")
    print(f"steady window from frame {j['steady_from_frame']}, judged from frame {j.get('second_half_from_frame')}: "
          f"{'PASS' if j['pass'] else 'FAIL'}")
    for name, c in j["checks"].items():
        scale, unit = (1.0, "") if name == "open_fds" else (1.0 / MIB, " MiB")
        w, h = c.get("window"), c.get("second_half")
        if h is None:
            print(f"  {name}: - ({c.get('why', 'no data')})")
            continue
        raw = (c.get("raw_rss") or c.get("raw_checkpoint") or {}).get("second_half")
        extra = f" (raw {raw['slope_per_1k_frames'] * scale:+.2f}{unit})" if raw else ""
        print(f"  {name}: slope {h['slope_per_1k_frames'] * scale:+.3f}{unit} / 1000 frames{extra} "
              f"[whole window {w['slope_per_1k_frames'] * scale:+.3f}], range {w['min'] * scale:.1f}.."
              f"{w['max'] * scale:.1f}{unit}: {'pass' if c['pass'] else 'FAIL'}")


if __name__ == "__main__":
    sys.exit(main())
