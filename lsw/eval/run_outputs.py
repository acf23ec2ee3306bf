"""What a finished (or interrupted) run writes: the metrics record and the run folder.

    metrics = collect_metrics(slam, gts, wall_s, dataset, cfg)   # the metrics.json dict
    write_outputs(out, slam, gts, metrics, cfg)                  # trajectory.txt, submaps/*.ply, ...

Run folder: trajectory.txt (TUM format, loop corrections applied), submaps/submap_NNN.ply (standard 3DGS
PLY in the corrected world frame, ``run.save_ply``), metrics.json, config.yaml; with ``run.plot``
report.html, its figures (lsw.eval.report) and trajectory.png (the report's top view, rigidly aligned to
the ground truth when there is one, keyframes and loop edges marked).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lsw.eval.keyframes import evaluate_keyframes
from lsw.eval.metrics import mapping_s_per_keyframe
from lsw.eval.report import jsonable
from lsw.io.color_camera import camera_record


def ate_summary(est, gt) -> dict:
    """rmse, mean, median, max [m] and n of lsw.eval.metrics.ate (rigid alignment) as plain numbers."""
    from lsw.eval.metrics import ate
    r = ate(est, gt)
    return {k: float(r[k]) if k != "n" else int(r[k]) for k in ("rmse", "mean", "median", "max", "n")}


def collect_metrics(slam, gts, wall_s, dataset, cfg) -> dict:
    """The metrics.json record of a run: sizes, ATE (frames with ground truth ``gts``), keyframe rendering
    (lsw.eval.keyframes.evaluate_keyframes), timings, loop closure; non-finite values as None."""
    ts, est = slam.trajectory()
    res = slam.results
    m = {"dataset": str(getattr(dataset, "name", "")), "kind": str(getattr(dataset, "kind", "")),
         "config": cfg.name, "device": slam.device, "frames": len(res),
         "resolution": [slam.intrinsics.width, slam.intrinsics.height],
         "keyframes": sum(r.is_keyframe for r in res), "submaps": len(slam.submaps),
         "gaussians": int(sum(len(s) for s in slam.submaps)),
         "tracking_failures": [r.index for r in res if not r.tracked and r is not res[0]],
         "reinitialisations": [r.index for r in res if r.reinitialised],
         "wall_s": wall_s}
    root = getattr(dataset, "root", None)
    if root is not None:
        m["dataset_path"] = str(Path(root).resolve())
    m["color_camera"] = camera_record(getattr(dataset, "color_camera", None))   # what eval / resume reopen with
    it = slam.intrinsics
    m["intrinsics"] = {"fx": it.fx, "fy": it.fy, "cx": it.cx, "cy": it.cy, "width": it.width, "height": it.height}
    gt_ok = [g is not None for g in gts]
    if len(gts) >= 2 and all(gt_ok):
        m["ate"] = ate_summary(est, np.stack(gts))
    elif any(gt_ok):
        idx = [i for i, ok in enumerate(gt_ok) if ok]
        if len(idx) >= 2:
            m["ate"] = ate_summary(est[idx], np.stack([gts[i] for i in idx]))
    kf = evaluate_keyframes(slam)
    m["keyframe_render"] = {
        "psnr": float(np.mean([k["psnr"] for k in kf])) if kf else float("nan"),
        "ssim": float(np.mean([k["ssim"] for k in kf])) if kf else float("nan"),
        "depth_l1": float(np.nanmean([k["depth_l1"] for k in kf])) if kf else float("nan"),
        "per_keyframe": kf}
    tr = [r.tracking_s for r in res[1:]]
    mp = mapping_s_per_keyframe([r.mapping_s for r in res], [r.is_keyframe for r in res])
    m["timing"] = {"tracking_s_mean": float(np.mean(tr)) if tr else 0.0,
                   "mapping_s_mean": float(np.mean(mp)) if mp else 0.0,
                   "loop_s_total": float(sum(r.loop_s for r in res)),
                   "per_frame": [{"index": r.index, "tracking_s": r.tracking_s, "mapping_s": r.mapping_s,
                                  "loop_s": r.loop_s, "keyframe": r.is_keyframe} for r in res]}
    if slam.loop_closer is not None:
        reps = slam.loop_reports
        m["loop_closure"] = {"reports": len(reps), "pgo_runs": sum(bool(getattr(r, "pgo_ran", False)) for r in reps),
                             "loop_edges": int(max([getattr(r, "num_loop_edges_kept", 0) or 0 for r in reps] or [0]))}
    return jsonable(m)


def write_outputs(out: Path, slam, gts, metrics, cfg) -> None:
    """Write the run folder ``out`` (see the module doc) atomically file by file."""
    from lsw.io.atomic import atomic_open, atomic_write_bytes
    from lsw.config import dump_config
    from lsw.io.trajectory import write_tum_trajectory
    from lsw.slam.submap import transform_gaussians
    ts, est = slam.trajectory()
    write_tum_trajectory(out / "trajectory.txt", ts, est)
    if cfg.run.save_ply:
        from lsw.io.ply import write_gaussians_ply
        (out / "submaps").mkdir(exist_ok=True)
        for sm in slam.submaps:
            g = sm.host_gaussians()
            if len(g["means"]) == 0:
                continue
            # write in the corrected world frame: means ← R μ + t, quats ← q_R ⊗ q
            g = transform_gaussians(g, sm.T_correction)
            write_gaussians_ply(out / "submaps" / f"submap_{sm.id:03d}.ply", g["means"], g["log_scales"],
                                g["quats"], g["opacity_logits"], g["colors"])
    with atomic_open(out / "metrics.json", "w") as f:
        json.dump(metrics, f, indent=1)
    with atomic_open(out / "config.yaml", "w") as f:
        f.write(dump_config(cfg))
    if cfg.run.plot:   # the report and its figures; trajectory.png is the report's trajectory figure
        from lsw.eval.report import write_report
        write_report(out, slam=slam, gt_c2w=gts)
        fig = out / "report_trajectory.png"
        if fig.is_file():
            atomic_write_bytes(out / "trajectory.png", fig.read_bytes())
