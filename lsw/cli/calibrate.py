"""``lsw calibrate DATASET``: estimate the colour camera of an unregistered RGB-D sequence (focal length,
principal point, colour-to-depth translation) from the alignment of colour edges with depth edges
(lsw.io.calibration) and write the ``color_camera.yaml`` that ``lsw run`` reads (docs/camera-model.md)."""
from __future__ import annotations

import sys
import time
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="estimate the colour camera of an unregistered RGB-D dataset",
                              description="Fit the colour camera (focal length, principal point, translation from "
                                          "the depth camera) to the depth edges of a sample of frames and write "
                                          "color_camera.yaml (read by lsw run, eval, batch).")
    p.add_argument("dataset", metavar="DATASET", help="RGB-D dataset folder (any layout lsw run reads)")
    p.add_argument("--frames", type=int, default=20, metavar="N", help="frames sampled evenly over the sequence "
                   "(default 20)")
    p.add_argument("--out", default=None, metavar="FILE", help="where to write the estimate (default "
                   "DATASET/color_camera.yaml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--separate-focal", action="store_true", help="fit fx and fy separately (default fx = fy)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides (input.*: the colour camera the estimate is compared with)")
    p.set_defaults(func=run)


def run(args) -> int:
    from lsw.config import load_config
    from lsw.io.calibration import calibrate_color_camera, edge_score, sample_frames
    from lsw.io.color_camera import FILE_NAME, write_color_camera
    from lsw.io.datasets import open_dataset

    if not Path(args.dataset).is_dir():
        raise FileNotFoundError(f"DATASET {args.dataset}: no such folder")
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    out = Path(args.out) if args.out is not None else Path(args.dataset) / FILE_NAME
    if out.exists() and not args.force:
        raise ValueError(f"--out {out}: exists (pass --force to overwrite it)")
    if not out.resolve().parent.is_dir():
        raise FileNotFoundError(f"--out {out}: folder {out.resolve().parent} does not exist")
    cfg = load_config("base", overrides=args.overrides)
    ds = open_dataset(args.dataset, input=cfg.input)
    t0 = time.perf_counter()
    used, frames = sample_frames(ds, args.frames)
    print(f"lsw calibrate: {ds.name} ({ds.kind}), {len(used)} frames ({used[0]}..{used[-1]}), depth camera "
          f"fx={ds.source_intrinsics.fx:g} fy={ds.source_intrinsics.fy:g}", file=sys.stderr)
    res = calibrate_color_camera(frames, ds.source_intrinsics, separate_focal=args.separate_focal,
                                 source=f"lsw calibrate {Path(args.dataset).resolve()}")
    elapsed = time.perf_counter() - t0
    rows = [("depth camera (registered)", res.score_initial)]
    if ds.color_camera is not None:
        print(f"current colour camera: {ds.color_camera.source}", file=sys.stderr)
        rows.append(("current colour camera", edge_score(frames, ds.source_intrinsics, ds.color_camera)))
    rows.append(("estimate", res.score))
    cam = res.camera
    k, t = cam.intrinsics, cam.T_color_depth[:3, 3]
    centre = -cam.T_color_depth[:3, :3].T @ t
    print(f"colour camera: fx={k.fx:.2f} fy={k.fy:.2f} cx={k.cx:.2f} cy={k.cy:.2f} ({k.width}x{k.height}); "
          f"T_color_depth translation [{t[0]:+.4f}, {t[1]:+.4f}, {t[2]:+.4f}] m: colour centre "
          f"{100 * cam.baseline:.2f} cm from the depth camera (x {100 * centre[0]:+.2f}, y {100 * centre[1]:+.2f} cm)")
    print("edge-alignment score (mean saturated colour gradient at projected depth silhouettes; higher = aligned):")
    w = max(len(a) for a, _ in rows)
    for name, score in rows:
        print(f"  {name:<{w}}  {score:.4f}")
    write_color_camera(out, cam)
    print(f"lsw calibrate: {res.points} silhouette points, {res.evaluations} evaluations, {elapsed:.1f} s -> {out}")
    return 0
