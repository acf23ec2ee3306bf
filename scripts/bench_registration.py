#!/usr/bin/env python
"""3DGS submap registration benchmark (LoopSplat issue: a true loop's relative pose within 1 cm / 0.5°,
≤ 0.2 s per edge on an H100) in isolation from tracking; writes JSON.

Scene: the synthetic loop scene (lsw.io.synthetic; generated, or reused with --scene DIR), or any
sequence with ground truth that lsw reads (--scene DIR, e.g. the 7-Scenes frames with --map-preset tum
--preset real). Two submaps
are built from ground-truth poses with the real mapper (lsw.slam.frontend.mapping.Mapper, the map preset's
mapping config, a keyframe every ``mapping.keyframe_every`` frames) and finished like the SLAM system
does (Submap.finish, descriptors from lsw.slam.loop.detection.PlaceRecognizer):

  * Q: the first --keyframes keyframes of the trajectory (frames 0, e, 2e, …), in the world frame;
  * P: as many keyframes (same spacing) starting after the first third of the sequence and at least
    --min-gap frames (default max(2·spacing, frames/4)) after Q's last one, the window whose ground-truth poses are closest to Q's
    (symmetric mean nearest-pose distance ‖Δt‖ + 0.5 m/rad·angle); it is mapped in a perturbed
    local frame: c2w_P = T_err · c2w_gt, T_err a rotation of --perturb-deg about a seeded random axis
    through the centroid of P's camera centres followed by a translation of --perturb-cm in a seeded
    random direction. (--keyframes is reduced when the sequence is too short for both windows.)

So the truth is T_PQ* = T_err⁻¹ (x_Q = T_PQ x_P, lsw.slam.loop.registration.register) and the initial guess is the
identity (both T_correction = I: "odometry says the frames agree"). Errors of an estimate T: rotation
angle of T_err·T; translation ‖t − t*‖ (the T_PQ translation difference, as scripts/eval_loop_closure.py
reports it); also the mean displacement of P's keyframe camera centres (``t_err_cm_at_cameras``).

Each --config NAME:key=value,… is RegistrationConfig.preset(--preset, **overrides) (any field,
values parsed as int / float / bool / none / str): one warm-up registration (compile, allocation;
not timed), then --repeat timed ones (wall time of register_submaps with the device synchronised).

    python scripts/bench_registration.py --device cpu --size small --config default: --repeat 1
    python scripts/bench_registration.py --device cuda:0 --size bench --repeat 5 \\
        --config eager:mode=eager --config graph_ds2:mode=graph,image_downscale=2
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGET_S = 0.2          # per edge on an H100
TARGET_CM, TARGET_DEG = 1.0, 0.5
POSE_ROT_WEIGHT = 0.5   # m per rad in the pose distance of the window choice


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------ --config parsing
def parse_value(raw: str):
    """'3' → 3, '0.5' / '1e-3' → float, 'true'/'false' (yes/no/on/off) → bool, 'none'/'null' → None,
    anything else → the string (stripped)."""
    s = raw.strip()
    low = s.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return s


def parse_config_spec(spec: str) -> tuple[str, dict]:
    """'NAME:key=value,key=value' → (NAME, {key: value}); 'NAME' or 'NAME:' → (NAME, {})."""
    name, _, rest = spec.partition(":")
    name = name.strip()
    if not name:
        raise ValueError(f"--config {spec!r}: expected NAME:key=value,key=value (NAME must not be empty)")
    overrides = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"--config {spec!r}: {item!r} is not key=value")
        overrides[key.strip()] = parse_value(raw)
    return name, overrides


def make_registration_config(preset: str, overrides: dict, spec: str = ""):
    """RegistrationConfig.preset(preset, **overrides) with the overrides checked against the fields of
    the RegistrationConfig this lsw has (so new fields pass through) and ints widened to floats (and 0/1
    to bools) where the field's preset value has that type; the result is validated (lsw.config.validate)."""
    from lsw.config import RegistrationConfig, validate

    base = RegistrationConfig.preset(preset)
    if dataclasses.is_dataclass(base):
        known = {f.name for f in dataclasses.fields(base)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"--config {spec!r}: unknown RegistrationConfig field(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(known))})")
    kw = {}
    for k, v in overrides.items():
        cur = getattr(base, k, None)
        if isinstance(cur, bool) and isinstance(v, int) and not isinstance(v, bool) and v in (0, 1):
            v = bool(v)
        elif isinstance(cur, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        kw[k] = v
    try:
        return validate(RegistrationConfig.preset(preset, **kw), "RegistrationConfig")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--config {spec!r}: {exc}") from None


def config_dict(cfg) -> dict:
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(vars(cfg))


# ------------------------------------------------------------------------------------ scene and windows
def pose_distance(A: np.ndarray, B: np.ndarray, rot_weight: float = POSE_ROT_WEIGHT) -> np.ndarray:
    """(n,m) ‖t_a − t_b‖ + rot_weight·angle(R_a, R_b) [rad] of c2w poses A (n,4,4), B (m,4,4)."""
    dt = np.linalg.norm(A[:, None, :3, 3] - B[None, :, :3, 3], axis=-1)
    Rrel = np.einsum("aji,bjk->abik", A[:, :3, :3], B[:, :3, :3])
    cos = np.clip((np.trace(Rrel, axis1=2, axis2=3) - 1.0) * 0.5, -1.0, 1.0)
    return dt + rot_weight * np.arccos(cos)


def choose_windows(gt: np.ndarray, every: int, keyframes: int, min_gap: int):
    """(Q frame indices, P frame indices, window cost) — see the module docstring. Uses the largest
    number of keyframes ≤ ``keyframes`` for which both windows fit in the sequence."""
    n = len(gt)
    finite = np.all(np.isfinite(gt.reshape(n, -1)), axis=1)
    for k in range(int(keyframes), 0, -1):
        q = [i * every for i in range(k)]
        if q[-1] >= n or not finite[q].all():
            continue
        s_min = max(int(math.ceil(n / 3.0)), q[-1] + 1 + int(min_gap))
        best = None
        for s in range(s_min, n - (k - 1) * every):
            p = [s + i * every for i in range(k)]
            if not finite[p].all():
                continue
            D = pose_distance(gt[p], gt[q])
            cost = 0.5 * (float(D.min(axis=1).mean()) + float(D.min(axis=0).mean()))
            if best is None or cost < best[2]:
                best = (q, p, cost)
        if best is not None:
            return best
    raise ValueError(f"bench_registration: {n} frames are too few for two keyframe windows "
                     f"(a keyframe every {every} frames, gap >= {min_gap}); use a larger --size or a smaller "
                     f"--keyframe-every / --min-gap")


def make_perturbation(pivot: np.ndarray, cm: float, deg: float, seed: int) -> np.ndarray:
    """T_err (4,4): rotation by ``deg`` about a random axis through ``pivot``, then a translation of
    ``cm`` in a random direction (both seeded)."""
    from lsw.geometry import so3_exp

    rng = np.random.default_rng([int(seed), 4242])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    R = so3_exp(axis * math.radians(deg))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot - R @ pivot + direction * (cm / 100.0)
    return T


def build_submap(slam, ds, sid: int, frames, c2w_of) -> tuple:
    """A finished Submap from ``frames`` mapped at poses ``c2w_of(i)``, as lsw.slam.system does it
    (Submap, Mapper.add_keyframe per keyframe, Submap.finish, Mapper.reset_cache); returns (submap, s)."""
    import warp as wp

    from lsw.slam.submap import Submap

    t0 = time.perf_counter()
    sm = Submap(id=sid, T_correction=np.eye(4), first_frame=int(frames[0]))
    slam.mapper.reset_cache()
    for i in frames:
        frame = ds[int(i)]
        rgb, depth = slam.preprocess(frame)
        slam.mapper.add_keyframe(sm, int(frame.index), rgb, depth, c2w_of(int(i)))
    sm.finish(slam.cfg.submaps.max_keyframe_side)
    slam.mapper.reset_cache()
    wp.synchronize_device(slam.device)
    return sm, time.perf_counter() - t0


# ------------------------------------------------------------------------------------ measurements
def pose_errors(T_est: np.ndarray, T_true: np.ndarray, centres_P: np.ndarray) -> dict:
    from lsw.geometry import invert_pose, rotation_angle_deg

    T_est = np.asarray(T_est, np.float64)
    if not np.all(np.isfinite(T_est)):
        return {"rot_err_deg": float("nan"), "t_err_cm": float("nan"), "t_err_cm_at_cameras": float("nan")}
    E = invert_pose(T_true) @ T_est
    cam = centres_P @ T_est[:3, :3].T + T_est[:3, 3] - (centres_P @ T_true[:3, :3].T + T_true[:3, 3])
    return {"rot_err_deg": rotation_angle_deg(E[:3, :3]),
            "t_err_cm": float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 100.0),
            "t_err_cm_at_cameras": float(np.linalg.norm(cam, axis=1).mean() * 100.0)}


def _scalar_fields(obj) -> dict:
    """JSON-able scalar fields of a (dataclass) result, so fields added later are recorded too."""
    names = [f.name for f in dataclasses.fields(obj)] if dataclasses.is_dataclass(obj) else list(vars(obj))
    out = {}
    for k in names:
        v = getattr(obj, k, None)
        if isinstance(v, (bool, int, float, str, np.integer, np.floating, np.bool_)) or v is None:
            out[k] = v.item() if isinstance(v, np.generic) else v
    return out


def run_one(P, Q, intr, cfg, device, T_true, centres_P, frames_P, frames_Q) -> dict:
    """One registration, timed with the device synchronised on both ends."""
    import warp as wp

    from lsw.slam.loop.registration.register import register_submaps

    wp.synchronize_device(device)
    t0 = time.perf_counter()
    res = register_submaps(P, Q, intr, cfg, device=device, T_PQ_init=np.eye(4))
    wp.synchronize_device(device)
    seconds = time.perf_counter() - t0
    views = []
    for e in getattr(res, "estimates", None) or []:
        kf = int(e.get("keyframe", -1))
        own = frames_P if e.get("direction") == "PQ" else frames_Q
        view = {"direction": e.get("direction"), "keyframe": kf,
                "frame": int(own[kf]) if 0 <= kf < len(own) else None,
                "residual": float(e.get("residual", float("nan"))), "iterations": int(e.get("iterations", -1))}
        if "T_PQ" in e:
            view.update(pose_errors(e["T_PQ"], T_true, centres_P))
        views.append(view)
    fields = _scalar_fields(res)
    fields["seconds_internal"] = fields.pop("seconds", None)   # register_submaps' own clock
    out = {**fields, "seconds": seconds, "success": bool(res.success),
           **pose_errors(res.T_PQ, T_true, centres_P),
           "pairs": [[int(a), int(b), float(s)] for a, b, s in (getattr(res, "pairs", None) or [])],
           "views": views, "T_PQ": np.asarray(res.T_PQ, np.float64).tolist()}
    return out


def bench_config(name, overrides, cfg, P, Q, intr, device, repeat, T_true, centres_P, frames_P, frames_Q):
    rec = {"name": name, "overrides": overrides, "config": config_dict(cfg)}
    try:
        t0 = time.perf_counter()
        warm = run_one(P, Q, intr, cfg, device, T_true, centres_P, frames_P, frames_Q)
        rec["warmup_s"] = time.perf_counter() - t0
        rec["warmup_success"] = warm["success"]
        runs = [run_one(P, Q, intr, cfg, device, T_true, centres_P, frames_P, frames_Q) for _ in range(repeat)]
    except Exception as exc:  # noqa: BLE001 - one bad config (e.g. a mode this lsw lacks) must not stop the rest
        rec["error"] = f"{type(exc).__name__}: {exc}"
        _log(f"config {name}: {rec['error']}")
        return rec
    secs = [r["seconds"] for r in runs]
    last = runs[-1]
    rec.update({
        "repeat": repeat, "seconds": secs,
        "seconds_median": float(np.median(secs)), "seconds_min": float(np.min(secs)),
        "rot_err_deg": float(np.median([r["rot_err_deg"] for r in runs])),
        "t_err_cm": float(np.median([r["t_err_cm"] for r in runs])),
        "t_err_cm_at_cameras": float(np.median([r["t_err_cm_at_cameras"] for r in runs])),
        "success": all(r["success"] for r in runs),
        "residual": last.get("residual"), "message": last.get("message", ""),
        "n_correspondences": last.get("n_correspondences"),
        "iterations": [v.get("iterations") for v in last["views"]],
        "runs_agree_cm": float(max(np.linalg.norm(np.asarray(r["T_PQ"])[:3, 3] - np.asarray(last["T_PQ"])[:3, 3])
                                   for r in runs) * 100.0) if all(np.all(np.isfinite(r["T_PQ"])) for r in runs)
        else float("nan"),
        "runs": runs,
    })
    rec["meets_accuracy_target"] = bool(rec["success"] and rec["t_err_cm"] <= TARGET_CM
                                        and rec["rot_err_deg"] <= TARGET_DEG)
    return rec


# ------------------------------------------------------------------------------------ output
def device_tag(name: str, alias: str) -> str:
    """'cpu', or a short GPU name for file names ('NVIDIA H100 80GB HBM3' → 'h100'), else the alias."""
    if alias.startswith("cpu"):
        return "cpu"
    m = re.search(r"\b([A-Z]{1,2}\d{2,4})\b", name or "")
    return m.group(1).lower() if m else re.sub(r"[^a-z0-9]+", "", alias.lower())


def _git_state() -> dict:
    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None
    import hashlib
    status = git("status", "--porcelain", "--", "lsw")
    # sha1 of the measured sources, read when the run starts (a copied tree's .git may be stale)
    names = ("slam/loop/registration/register.py", "slam/loop/registration/adam.py",
             "slam/loop/registration/gauss_newton.py", "slam/loop/registration/fusion.py",
             "slam/loop/registration/common.py", "slam/align.py", "slam/harness.py", "kernels/dense_align.py",
             "kernels/rasterize.py")
    sources = {name: hashlib.sha1((REPO / "lsw" / name).read_bytes()).hexdigest()
               for name in names if (REPO / "lsw" / name).is_file()}
    return {"commit": git("rev-parse", "HEAD"),
            "dirty_lsw_files": status.splitlines() if status else [],
            "source_sha1": sources}


def _fmt(x, spec):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def print_table(result: dict) -> None:
    s = result["submaps"]
    print(f"registration benchmark: {result['device_name']} ({result['device']}), warp {result['warp_version']}, "
          f"scene {result['scene']['size']} {result['image_size'][0]}x{result['image_size'][1]}, "
          f"Q frames {s['Q']['frames']} ({s['Q']['n_gaussians']} Gaussians), "
          f"P frames {s['P']['frames']} ({s['P']['n_gaussians']} Gaussians), "
          f"perturbation {result['perturbation']['translation_cm']:g} cm / {result['perturbation']['rotation_deg']:g} deg")
    head = (f"{'config':<16} {'median s':>9} {'min s':>8} {'warm-up s':>9} {'rot deg':>8} {'t cm':>7} "
            f"{'cam cm':>7} {'ok':>3} {'residual':>9}  iterations  message")
    print(head)
    print("-" * len(head))
    for r in result["results"]:
        if "error" in r:
            print(f"{r['name']:<16} ERROR {r['error']}")
            continue
        print(f"{r['name']:<16} {_fmt(r['seconds_median'], '9.3f')} {_fmt(r['seconds_min'], '8.3f')} "
              f"{_fmt(r['warmup_s'], '9.2f')} {_fmt(r['rot_err_deg'], '8.3f')} {_fmt(r['t_err_cm'], '7.3f')} "
              f"{_fmt(r['t_err_cm_at_cameras'], '7.3f')} {'yes' if r['success'] else 'no':>3} "
              f"{_fmt(r['residual'], '9.4f')}  {','.join(str(i) for i in r['iterations'])}  {r['message']}")
    print(f"targets: <= {TARGET_CM:g} cm / {TARGET_DEG:g} deg; <= {TARGET_S:g} s per edge on an H100")


# ------------------------------------------------------------------------------------ main
def run(args) -> dict:
    import warp as wp

    git_state = _git_state()      # at the start: what is measured
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()

    from lsw.geometry import invert_pose
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.io.synthetic import generate_sequence
    from lsw.slam.loop.detection import PlaceRecognizer
    from lsw.slam.system import SLAM

    # configs first: a typo fails before minutes of mapping
    specs = args.config or ["default:"]
    configs = []
    for spec in specs:
        name, ov = parse_config_spec(spec)
        configs.append((name, ov, make_registration_config(args.preset, ov, spec)))
    if len({c[0] for c in configs}) != len(configs):
        raise ValueError("--config: names must be distinct")

    dev = wp.get_device(args.device)
    device = str(dev)

    # scene
    scene = Path(args.scene) if args.scene else Path(f"/tmp/lsw_synthetic_{args.size}_seed{args.seed}")
    generated, gen_s = False, 0.0
    if not scene.exists() or (scene.is_dir() and not any(scene.iterdir())):
        # only a missing or empty folder is generated into: any other --scene is a dataset to read
        # (lsw.io.datasets.open_dataset: e.g. a 7-Scenes or TUM folder), never overwritten
        t0 = time.perf_counter()
        generate_sequence(scene, size=args.size, seed=args.seed, device=device, overwrite=True)
        gen_s, generated = time.perf_counter() - t0, True
        _log(f"generated the {args.size} scene in {scene} ({gen_s:.1f} s)")
    size = args.size
    meta = scene / "scene.yaml"
    if meta.is_file():
        import yaml
        info = yaml.safe_load(meta.read_text()) or {}
        if info.get("size") and info["size"] != args.size:
            _log(f"note: {scene} holds the {info['size']!r} scene (not --size {args.size!r}); using it")
            size = info["size"]
    ds = open_dataset(scene)
    gt = ds.gt_poses
    if gt is None:
        raise ValueError(f"{scene}: the dataset has no ground-truth poses")
    from lsw.geometry import project_to_so3
    gt = np.array(gt, dtype=np.float64)   # real datasets store rounded rotations: the mapper needs rigid poses
    for T in gt:
        if np.all(np.isfinite(T)):
            T[:3, :3] = project_to_so3(T[:3, :3])

    # map config and the front end's pieces (preprocess, mapper), no tracking, no loop closer
    overrides = list(args.overrides or [])
    if args.keyframe_every is not None:
        overrides.append(f"mapping.keyframe_every={int(args.keyframe_every)}")
    cfg = load_config(args.map_preset, overrides=overrides)
    cfg_front = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, enabled=False))
    slam = SLAM(cfg_front, ds.intrinsics, device=device)
    every = int(cfg.mapping.keyframe_every)
    if args.min_gap is not None:
        gaps = [int(args.min_gap)]
    else:   # default: no P keyframe within a quarter of the sequence of Q's (a loop, not a neighbour)
        gaps = sorted({max(2 * every, len(ds) // 4), every, 1}, reverse=True)
    for k, min_gap in enumerate(gaps):
        try:
            frames_Q, frames_P, window_cost = choose_windows(gt, every, args.keyframes, min_gap)
            break
        except ValueError:
            if k == len(gaps) - 1:
                raise
    if args.min_gap is None and min_gap != gaps[0]:
        _log(f"note: {len(ds)} frames are too few for a gap of {gaps[0]} frames; using {min_gap}")
    if len(frames_Q) < args.keyframes:
        _log(f"note: {len(ds)} frames fit {len(frames_Q)} keyframes per submap (asked {args.keyframes})")

    centres_true_P = gt[frames_P][:, :3, 3]
    T_err = make_perturbation(centres_true_P.mean(axis=0), args.perturb_cm, args.perturb_deg, args.seed)
    T_true = invert_pose(T_err)                    # P-local → Q-local
    _log(f"mapping Q (frames {frames_Q}) and P (frames {frames_P}) on {device} ...")
    Q, q_s = build_submap(slam, ds, 0, frames_Q, lambda i: gt[i])
    P, p_s = build_submap(slam, ds, 1, frames_P, lambda i: T_err @ gt[i])
    centres_P = np.stack(P.keyframe_c2w)[:, :3, 3]   # P-local

    # descriptors as the loop closer fills them (LoopCloser._add_submap / _refresh_descriptors)
    t0 = time.perf_counter()
    if args.pairs == "descriptors":
        rec = PlaceRecognizer(cfg.loop.closure)
        for s in (Q, P):
            rec.add_submap(s)
        for s in (Q, P):
            s.descriptors = rec.descriptors(s.id)
    desc_s = time.perf_counter() - t0

    intr = slam.intrinsics
    kh, kw_ = P.keyframe_rgb[0].shape[:2]
    results = []
    for name, ov, rcfg in configs:
        _log(f"config {name}: warm-up + {args.repeat} timed registration(s) ...")
        results.append(bench_config(name, ov, rcfg, P, Q, intr, device, args.repeat, T_true, centres_P,
                                    frames_P, frames_Q))

    for r in results:   # the time target is an H100 one; elsewhere it is not judged (None)
        if "seconds_median" in r:
            r["meets_time_target"] = bool(r["seconds_median"] <= TARGET_S) if "H100" in dev.name else None
    init = pose_errors(np.eye(4), T_true, centres_P)
    return {
        "benchmark": "registration",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": ["python", *sys.argv] if args.argv is None else ["main", *args.argv],   # no machine paths
        "device": device, "device_name": dev.name, "device_tag": device_tag(dev.name, device),
        "warp_version": wp.__version__, "python": platform.python_version(), "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "git": git_state,
        "scene": {"dir": str(scene), "size": size, "seed": args.seed, "frames": len(ds), "generated": generated,
                  "generate_s": gen_s},
        "input_image_size": [int(ds.intrinsics.width), int(ds.intrinsics.height)],
        "image_size": [int(kw_), int(kh)],       # of the stored keyframes that registration renders
        "map_preset": cfg.name, "map_overrides": overrides,
        "mapping": {"keyframe_every": every, "iterations": cfg.mapping.iterations,
                    "new_submap_iterations": cfg.mapping.new_submap_iterations, "mode": slam.mapper.mode},
        "registration_preset": args.preset,
        "keyframes_requested": args.keyframes, "keyframes": len(frames_Q), "min_gap": min_gap,
        "window_cost": window_cost, "pairs_from": args.pairs, "descriptors_s": desc_s,
        "submaps": {
            "Q": {"id": Q.id, "frames": frames_Q, "n_gaussians": len(Q), "build_s": q_s},
            "P": {"id": P.id, "frames": frames_P, "n_gaussians": len(P), "build_s": p_s},
        },
        "n_gaussians_P": len(P), "n_gaussians_Q": len(Q),
        "perturbation": {"translation_cm": args.perturb_cm, "rotation_deg": args.perturb_deg,
                         "pivot": centres_true_P.mean(axis=0).tolist(), "T_err": T_err.tolist(),
                         "initial_error": init},
        "T_PQ_true": T_true.tolist(), "T_PQ_init": np.eye(4).tolist(),
        "targets": {"t_err_cm": TARGET_CM, "rot_err_deg": TARGET_DEG, "seconds_per_edge_h100": TARGET_S},
        "results": results,
    }


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda:0, …")
    ap.add_argument("--size", default="small", choices=["tiny", "small", "bench"],
                    help="synthetic scene size to generate (default small)")
    ap.add_argument("--scene", default=None,
                    help="sequence folder: any dataset lsw reads (synthetic, TUM, 7-Scenes, ...); a missing or "
                         "empty folder gets the synthetic --size scene (default /tmp/lsw_synthetic_<size>_seed<seed>)")
    ap.add_argument("--out", default=None, help="JSON output (default bench_results/registration_<device>.json)")
    ap.add_argument("--config", action="append", default=None, metavar="NAME:key=value,…",
                    help="a registration config to measure (repeatable; default 'default:')")
    ap.add_argument("--repeat", type=int, default=3, help="timed registrations per config (after one warm-up)")
    ap.add_argument("--preset", default="synthetic", help="RegistrationConfig.preset name (synthetic, replica, real)")
    ap.add_argument("--map-preset", default="synthetic", help="lsw config preset for mapping (load_config)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override of the map preset (e.g. mapping.iterations=50); repeatable")
    ap.add_argument("--seed", type=int, default=0, help="scene and perturbation seed")
    ap.add_argument("--keyframes", type=int, default=10, help="keyframes per submap (reduced if they do not fit)")
    ap.add_argument("--keyframe-every", type=int, default=None, help="default: the preset's mapping.keyframe_every")
    ap.add_argument("--min-gap", type=int, default=None,
                    help="frames between Q's last and P's first keyframe, at least (default "
                         "max(2 keyframe_every, frames/4), less where the sequence is too short)")
    ap.add_argument("--perturb-cm", type=float, default=3.0, help="translation of P's frame error T_err (cm)")
    ap.add_argument("--perturb-deg", type=float, default=1.0, help="rotation of P's frame error T_err (deg)")
    ap.add_argument("--pairs", choices=["descriptors", "poses"], default="descriptors",
                    help="keyframe pairs from loop-detection descriptors (as the SLAM system) or nearest poses")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = None if argv is None else list(argv)
    if args.repeat < 1:
        raise SystemExit("--repeat must be >= 1")
    result = run(args)
    out = Path(args.out) if args.out else REPO / "bench_results" / f"registration_{result['device_tag']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    from lsw.io.atomic import atomic_write_text
    from lsw.eval.report import jsonable

    atomic_write_text(out, json.dumps(jsonable(result), indent=1, allow_nan=False) + "\n")
    print_table(result)
    print(f"wrote {out}")
    return 1 if any("error" in r for r in result["results"]) else 0


if __name__ == "__main__":
    sys.exit(main())
