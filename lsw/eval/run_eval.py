"""Evaluation of a finished run folder (what ``lsw eval RUN_DIR`` runs): ``evaluate_run(run_dir, dataset=...)``,
the LoopSplat protocol (paper §4 and supplementary).

Reads what ``lsw run`` wrote (trajectory.txt, metrics.json, config.yaml, submaps/submap_NNN.ply in
the corrected world frame) and the dataset's images again, then computes:
- trajectory: ATE (rigid and Sim(3) Umeyama alignment) and RPE (1-frame) against the dataset's
  ground truth, frames matched by timestamp (the only place ground truth is read);
- per-submap keyframe rendering ("render_submaps": each keyframe from its own submap, the run's
  own easy setting, for comparison);
- the TSDF mesh (1 cm block-sparse TSDF, lsw.eval.mesh_metrics.tsdf_mesh, of the depth rendered from the
  submaps at the estimated keyframe poses) → RUN_DIR/mesh.ply (the estimate's frame) and, with a reference mesh,
  the paper's mesh metrics (lsw.eval.mesh_metrics.evaluate_mesh; plus a view-culled F1) after the rigid
  pose alignment (lsw.eval.metrics.pose_alignment) has brought the mesh into the ground-truth frame;
- the global map: with ``refine_iterations`` > 0 (default 30000) a fresh 3DGS map initialised on the
  mesh vertices and refined on every training frame at its estimated pose (lsw.eval.refine), else
  the merged submaps → RUN_DIR/global_map.ply (standard 3DGS PLY);
- rendering metrics of the global map on every training frame ("render_global": PSNR, SSIM, MS-SSIM,
  LPIPS, depth L1; lsw.eval.views) and on held-out views ("render_novel"): the ScanNet++ test split (its
  ground-truth poses brought into the estimate's frame by the inverse rigid pose alignment), or every
  ``holdout_every``-th frame, which the refinement then does not see;
- RUN_DIR/eval.md + eval.json (the paper-style table, lsw.eval.eval_table).
Everything is written at the end only (lsw.eval.staging): an error or Ctrl-C leaves the run folder as it
was. Results also go into RUN_DIR/metrics.json under the key "eval".
"""
from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import numpy as np

from lsw.eval.eval_defaults import eval_device, eval_plan
from lsw.eval.reconstruction import cull_points_to_views, reconstruction
from lsw.eval.views import FrameImages, PosedViews, preprocess, render_metrics, stride_split, summarise

log = logging.getLogger(__name__)

__all__ = ["evaluate_run", "read_submap_plys", "keyframe_table", "intrinsics_from_metrics", "cull_points_to_views"]


# ------------------------------------------------------------------------------------ run folder
def read_submap_plys(run_dir: Path) -> list:
    """[(submap id, host Gaussian dict in the corrected world frame)] from RUN_DIR/submaps/submap_NNN.ply."""
    from lsw.io.ply import read_gaussians_ply
    out = []
    for p in sorted((Path(run_dir) / "submaps").glob("submap_*.ply")):
        m = re.fullmatch(r"submap_(\d+)\.ply", p.name)
        if m:
            out.append((int(m.group(1)), read_gaussians_ply(p)))
    return out


def keyframe_table(metrics: dict, n_rows: int, cfg) -> list:
    """[(trajectory row, submap id or None)] of the run's keyframes."""
    per_frame = (metrics.get("timing") or {}).get("per_frame") or []
    per_kf = (metrics.get("keyframe_render") or {}).get("per_keyframe") or []
    if len(per_frame) == n_rows:
        row_of = {int(r["index"]): i for i, r in enumerate(per_frame) if r.get("index") is not None}
        if per_kf:
            rows = [(row_of[int(k["keyframe"])], int(k["submap"])) for k in per_kf
                    if k.get("keyframe") is not None and int(k["keyframe"]) in row_of and k.get("submap") is not None]
            if rows:
                return rows
        return [(i, None) for i, r in enumerate(per_frame) if r.get("keyframe")]
    every = int(cfg.mapping.keyframe_every)
    log.warning("metrics.json has no per-frame record of this trajectory; assuming a keyframe every %d frames", every)
    return [(i, None) for i in range(0, n_rows, every)]


def intrinsics_from_metrics(metrics: dict):
    """Intrinsics of the tracked images from metrics.json key "intrinsics" (fx, fy, cx, cy, width,
    height; optional, written by the front end), or None."""
    d = metrics.get("intrinsics")
    if not isinstance(d, dict):
        return None
    from lsw.io.types import Intrinsics
    try:
        return Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]),
                          int(d["height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"metrics.json: bad \"intrinsics\" entry {d!r} ({exc})") from None


def _render_acc(g, intr, c2w):
    from lsw.geometry import invert_pose
    from lsw.kernels import Camera
    from lsw.kernels.rasterize import render
    out = render(g, Camera.from_intrinsics(intr, invert_pose(c2w)))
    return out.color.numpy(), out.depth.numpy()


def _pick(items: list, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))]


def _check_args(run_dir: Path, voxel_size, refine_iterations, refine_downscale, holdout_every, f1_threshold,
                mesh_points, mesh_views, gt_mesh):
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN_DIR {run_dir}: no such folder")
    if not (run_dir / "trajectory.txt").is_file():
        raise FileNotFoundError(f"{run_dir / 'trajectory.txt'}: not found (is {run_dir} an `lsw run` output folder?)")
    for name, ok in (("--voxel-size must be > 0", voxel_size > 0),
                     ("--refine-iterations must be >= 0", refine_iterations is None or refine_iterations >= 0),
                     ("--refine-downscale must be an integer >= 1",
                      int(refine_downscale) == refine_downscale and refine_downscale >= 1),
                     ("--holdout-every must be 0 or >= 2", holdout_every == 0 or holdout_every >= 2),
                     ("--f1-threshold must be > 0", f1_threshold > 0),
                     ("--mesh-points must be >= 1", mesh_points is None or mesh_points >= 1),
                     ("--mesh-views must be >= 0", mesh_views is None or mesh_views >= 0)):
        if not ok:
            raise ValueError(name)
    if gt_mesh is not None and not Path(gt_mesh).is_file():
        raise FileNotFoundError(f"--gt-mesh {gt_mesh}: no such file")


def _open_dataset(dataset, metrics, cfg):
    """The run's dataset, with the colour camera the run used (metrics.json "color_camera"; a run folder
    older than that key was registered: lsw had no colour camera model), so renders are scored against the
    same colour; a recording with the run's ``input`` keys (topics, tolerances)."""
    from lsw.io.color_camera import REGISTERED, ColorCameraChoice, choice_from_record
    from lsw.io.datasets import open_dataset
    what = "--dataset"
    if dataset is None and metrics.get("dataset_path"):
        dataset, what = metrics["dataset_path"], "the run's dataset (metrics.json dataset_path)"
    if dataset is None:
        return None
    if not Path(dataset).exists():
        raise FileNotFoundError(f"{what} {dataset}: no such folder or recording (pass --dataset DIR)")
    if "color_camera" in metrics:
        camera = choice_from_record(metrics["color_camera"], "metrics.json")
    else:
        camera = ColorCameraChoice(REGISTERED)
    return open_dataset(dataset, input=getattr(cfg, "input", None), color_camera=camera)


def _trajectory(ev, ds, ts, est, staged_dir):
    """ATE / RPE into ev; returns (assoc {row: dataset index}, T_align (4,4): gt ≈ T_align · est, the rigid
    alignment of whole poses (lsw.eval.metrics.pose_alignment), or None without ground truth)."""
    from lsw.eval.metrics import associate, ate, pose_alignment, rpe
    from lsw.eval.report import write_gt_trajectory
    gaps = np.diff(np.sort(ds.timestamps))
    max_dt = 0.5 * float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 1e-3
    ia, ib = associate(ts, ds.timestamps, max_dt=max_dt)
    assoc = {int(a): int(b) for a, b in zip(ia, ib)}
    if not assoc:
        raise ValueError(f"dataset {ds.root}: none of its timestamps matches the run's trajectory.txt")
    gt_all = ds.gt_poses
    gt_rows = [None] * len(est)
    if gt_all is not None:
        for a, b in assoc.items():
            if np.all(np.isfinite(gt_all[b])):
                gt_rows[a] = gt_all[b]
    rows = [i for i, g in enumerate(gt_rows) if g is not None]
    if len(rows) < 2:
        log.warning("%s: fewer than 2 estimated frames have a ground-truth pose; no ATE/RPE", ds.root)
        return assoc, None
    E, G = est[rows], np.stack([gt_rows[i] for i in rows])
    rigid = ate(E, G)
    ev["frame_alignment"] = pose_alignment(E, G)
    strip = lambda d: {k: v for k, v in d.items() if k != "T_align"}  # noqa: E731
    ev["trajectory"] = {"ate": strip(rigid), "ate_sim3": strip(ate(E, G, sim3=True)), "rpe": rpe(E, G, delta=1),
                        "matched_frames": len(rows)}
    write_gt_trajectory(staged_dir, ts, gt_rows)
    return assoc, ev.pop("frame_alignment")


def _render_submaps(ev, submaps, kf_table, images, intr, est, device):
    from lsw.eval import global_map as gm
    from lsw.eval.views import image_scores
    rows = []
    by_id = dict(submaps)
    for sid in sorted({s for _, s in kf_table if s is not None}):
        if sid not in by_id or len(by_id[sid]["means"]) == 0:
            continue
        g = gm.to_device(by_id[sid], device)
        for row, s in kf_table:
            if s == sid and row in images:
                rgb, depth = images[row]
                rows.append({"row": row, "submap": sid, **image_scores(*_render_acc(g, intr, est[row]), rgb, depth,
                                                                        device)})
    if rows:
        ev["render_submaps"] = {"n": len(rows), **{k: float(np.nanmean([r[k] for r in rows]))
                                                   for k in ("psnr", "ssim", "depth_l1")}, "per_keyframe": rows}


def _mesh(submaps, merged, kf_table, est, intr, cfg, device, voxel_size):
    """(vertices, faces, colours, info) of the TSDF fusion (block-sparse, lsw.eval.mesh_metrics.tsdf_mesh) of
    the depth rendered from each submap at its estimated keyframe poses (lsw.eval.global_map.rendered_frames)."""
    from lsw.eval import global_map as gm
    from lsw.eval.mesh_metrics import tsdf_mesh
    from lsw.slam.submap import Submap
    if all(s is not None for _, s in kf_table):
        sms = [Submap(id=sid, gaussians=g, keyframe_c2w=[est[r] for r, s in kf_table if s == sid])
               for sid, g in submaps]
    else:
        sms = [Submap(id=0, gaussians=merged, keyframe_c2w=[est[r] for r, _ in kf_table])]
    dmax = cfg.run.max_depth if cfg.run.max_depth > 0 else None
    return tsdf_mesh(gm.rendered_frames(sms, intr, device), intr.fx, intr.fy, intr.cx, intr.cy,
                     voxel_size=voxel_size, depth_max=dmax, device=device)


def _reconstruction(v_gt, fc, ref_mesh, ds, assoc, kf_table, images, intr, f1_threshold, mesh_points, mesh_views,
                    device) -> dict:
    """The paper's mesh metrics (lsw.eval.mesh_metrics.evaluate_mesh: vertex F1 at 1 cm after ICP, NICE-SLAM
    accuracy / completion, depth L1 at ``mesh_views`` novel views) and, under "culled_to_views", the
    point-sampled F1 at ``f1_threshold`` against the reference culled to the keyframe views."""
    from lsw.eval.mesh_metrics import evaluate_mesh
    try:
        out = evaluate_mesh((v_gt, fc), ref_mesh, n_points=mesh_points, n_views=mesh_views, device=device)
    except ValueError as exc:     # e.g. no component of 200 vertices, nothing visible in the novel views
        log.warning("mesh metrics of %s: %s", ref_mesh, exc)
        out = {"error": str(exc)}
    out["reference"] = str(Path(ref_mesh).resolve())
    out["culled_to_views"] = reconstruction(v_gt, fc, ref_mesh, ds, assoc, kf_table, images, intr, f1_threshold,
                                            mesh_points)
    return out


def _novel_views(ds, cfg, est, assoc, held_rows, holdout_every, T_align):
    """(source, iterator of (row, rgb, depth, c2w)) of the held-out views, or (None, None)."""
    if held_rows:
        images = FrameImages(ds, assoc, cfg)
        return (f"stride split: every {holdout_every}-th frame, {len(held_rows)} frames",
                ((r, *images[r], est[r]) for r in held_rows if r in images))
    if getattr(ds, "kind", None) == "scannetpp":
        if T_align is None:
            log.warning("ScanNet++ test views need the ground-truth alignment of the trajectory; skipped")
            return None, None
        from lsw.io.datasets import open_dataset
        try:
            test = open_dataset(ds.root, kind="scannetpp", split="test", image_scale=ds.image_scale)
        except ValueError as exc:
            log.warning("ScanNet++ test split of %s: %s; no novel views", ds.root, exc)
            return None, None
        T_inv = np.linalg.inv(T_align)

        def gen():
            for i in range(len(test)):
                fr = test[i]
                if fr.c2w_gt is not None and np.all(np.isfinite(fr.c2w_gt)):
                    yield (i, *preprocess(fr, cfg), T_inv @ fr.c2w_gt)
        return f"ScanNet++ test split, {len(test)} frames", gen()
    return None, None


# ------------------------------------------------------------------------------------- evaluate
def evaluate_run(run_dir, dataset=None, gt_mesh=None, device=None, voxel_size: float = 0.01,
                 mesh: bool = True, refine_iterations: int | None = None, refine_downscale: int = 1,
                 holdout_every: int = 0, refine_config=None, lpips: bool = True, f1_threshold: float = 0.05,
                 mesh_points: int | None = None, mesh_views: int | None = None, max_views: int = 4,
                 progress: bool = False, refine_callback=None) -> tuple[dict, list]:
    """Evaluate a run folder (module doc); returns (the "eval" dict merged into metrics.json, report views).

    device None: the run's device, else CUDA when present, else the CPU; refine_iterations / mesh_views /
    mesh_points None: the paper's 30000 / 1000 / 200000 on CUDA, scaled-down CPU defaults on the CPU
    (lsw.eval.eval_defaults; eval.json "device_source" and "defaults" say what was chosen and why).

    refine_config: an lsw.eval.refine.RefineConfig (its ``iterations`` is replaced by
    ``refine_iterations``); refine_downscale: integer factor of the refinement images; holdout_every:
    K >= 2 holds every K-th frame out of the refinement and scores it as a novel view;
    refine_callback(iteration, n_gaussians): called by the refinement after every iteration;
    voxel_size: TSDF voxel [m] (the paper: 1 cm); mesh_views: novel views of the mesh depth L1 (0: skip);
    f1_threshold: distance [m] of the view-culled point-sampled F1 (the paper's vertex F1 uses 1 cm).
    """
    import dataclasses

    import warp as wp

    from lsw.config import Config, load_config
    from lsw.eval import global_map as gm
    from lsw.eval.eval_table import write_tables
    from lsw.eval.report import read_metrics
    from lsw.eval.staging import Staging
    from lsw.io.trajectory import read_tum_trajectory
    from lsw.slam.submap import Submap

    wp.config.quiet = True
    wp.init()
    run_dir = Path(run_dir)
    _check_args(run_dir, voxel_size, refine_iterations, refine_downscale, holdout_every, f1_threshold, mesh_points,
                mesh_views, gt_mesh)
    ts, est = read_tum_trajectory(run_dir / "trajectory.txt")
    metrics = read_metrics(run_dir)
    device, device_source = eval_device(device, metrics)
    cfg = load_config(run_dir / "config.yaml") if (run_dir / "config.yaml").is_file() else Config()
    submaps = read_submap_plys(run_dir)
    if not submaps:
        raise FileNotFoundError(f"{run_dir / 'submaps'}: no submap_NNN.ply files (the run folder holds no map)")
    ds = _open_dataset(dataset, metrics, cfg)
    ref_mesh = Path(gt_mesh) if gt_mesh is not None else (Path(ds.root) / "mesh.ply" if ds is not None else None)
    if mesh and ref_mesh is not None and ref_mesh.is_file():
        from lsw.io.mesh import read_mesh
        read_mesh(ref_mesh)       # a reference mesh that does not load fails now, not after the refinement
    timing: dict = {}
    ev: dict = {"run_dir": str(run_dir.resolve()), "device": device, "device_source": device_source}
    views: list = []
    with Staging(run_dir) as stage:
        assoc, T_align, intr = {}, None, None
        if ds is not None:
            ev["dataset"] = str(Path(ds.root).resolve())
            t0 = time.perf_counter()
            assoc, T_align = _trajectory(ev, ds, ts, est, stage.dir)
            timing["trajectory"] = time.perf_counter() - t0
            f = int(cfg.run.downscale)
            intr = ds.intrinsics if f == 1 else ds.intrinsics.scaled(1.0 / f)
        else:
            log.warning("no dataset: rendering metrics, refinement and the reference mesh are skipped")
        plan = eval_plan(device, None if intr is None else (intr.width // int(refine_downscale),
                                                            intr.height // int(refine_downscale)),
                         refine_iterations, mesh_views, mesh_points)
        refine_iterations, mesh_views, mesh_points = plan.refine_iterations, plan.mesh_views, plan.mesh_points
        ev["defaults"] = {k: {"value": getattr(plan, k), "rule": r} for k, r in plan.defaults.items()}
        log.info("evaluating on %s (%s); %s", device, device_source,
                 ", ".join(f"{k} {getattr(plan, k)} ({r})" for k, r in plan.defaults.items()) or "options as given")
        kf_table = keyframe_table(metrics, len(est), cfg)
        images = FrameImages(ds, assoc, cfg) if ds is not None else {}
        merged = gm.merge_submaps([Submap(id=sid, gaussians=g) for sid, g in submaps])
        if intr is not None:
            t0 = time.perf_counter()
            _render_submaps(ev, submaps, kf_table, images, intr, est, device)
            timing["render_submaps"] = time.perf_counter() - t0

        # ---- TSDF mesh of the submaps' rendered depth at the estimated keyframe poses
        mesh_intr = intr if intr is not None else intrinsics_from_metrics(metrics)
        v = fc = col = None
        want_mesh = mesh or (refine_iterations > 0 and intr is not None)
        if want_mesh and mesh_intr is None:
            log.warning("no dataset (and no \"intrinsics\" in metrics.json): the TSDF mesh needs the camera "
                        "intrinsics; skipped")
        elif want_mesh and len(merged["means"]):
            t0 = time.perf_counter()
            v, fc, col, info = _mesh(submaps, merged, kf_table, est, mesh_intr, cfg, device, voxel_size)
            timing["mesh"] = time.perf_counter() - t0
            if mesh:
                ev["mesh"] = {"vertices": int(len(v)), "faces": int(len(fc)), "voxel_size": float(voxel_size),
                              "path": "mesh.ply" if len(fc) else None, "tsdf_bytes": info.get("peak_nbytes"),
                              "frames": info.get("frames")}
                if len(fc):
                    gm.write_mesh(stage.path("mesh.ply"), v, fc, col)

        # ---- training / held-out frames; the global map (refined from the mesh vertices)
        all_rows = [r for r in range(len(est)) if r in assoc]
        train_rows, held_rows = stride_split(all_rows, holdout_every)
        global_map = merged
        if refine_iterations > 0 and intr is not None and v is not None and len(v) >= 2:
            from lsw.eval.refine import RefineConfig, gaussians_from_points, refine_map
            rc = dataclasses.replace(refine_config or RefineConfig(), iterations=int(refine_iterations))
            train = PosedViews(images, [r for r in train_rows if r in images], [est[r] for r in train_rows
                                                                                  if r in images], refine_downscale)
            init = gaussians_from_points(v, col)
            if device.startswith("cpu") and refine_iterations >= 2000:
                log.warning("refining the global map for %d iterations on the CPU takes long (--device cuda:0, "
                            "--refine-iterations N, 0 to skip, or --refine-downscale F)", refine_iterations)
            global_map, info = refine_map(init, train, intr, rc, device=device, progress=progress,
                                          callback=refine_callback)
            ev["refine"] = {**info, "downscale": int(refine_downscale), "train_views": len(train),
                            "init": f"{len(init['means'])} TSDF mesh vertices (2 cm voxels)",
                            "schedule": {k: getattr(rc, k) for k in ("densify_from", "densify_until",
                                         "densification_interval", "opacity_reset_interval")}}
            ev["refine_iterations"] = int(refine_iterations)      # (top-level, as earlier readers expect it)
            timing["refine"] = info["seconds"]
        elif refine_iterations > 0:
            log.warning("refinement needs the dataset images and a non-empty TSDF mesh; the global map is the "
                        "merged submaps")
        if len(global_map["means"]):
            gm.write_global_map(stage.path("global_map.ply"), global_map)
            ev["global_map"] = {"gaussians": int(len(global_map["means"])), "path": "global_map.ply",
                                "refined": "refine" in ev}

        # ---- rendering metrics of the global map: every training view, then the novel views
        if intr is not None and len(global_map["means"]):
            g = gm.to_device(global_map, device)
            show = set(_pick(train_rows, max_views))
            rows, kept, t = render_metrics(g, intr, ((r, *images[r], est[r]) for r in train_rows if r in images),
                                           device, lpips=lpips, keep=show, progress=progress, desc="train views")
            ev["render_global"] = summarise(rows)
            timing["render_global"] = t["metrics"]
            timing["render_global_load"] = t["load"]
            label = "refined global map" if "refine" in ev else "merged submaps"
            views = [{"name": f"frame {k['row']} ({label})", **{x: k[x] for x in
                      ("rgb", "render", "depth", "render_depth", "psnr")}} for k in kept]
            source, novel = _novel_views(ds, cfg, est, assoc, held_rows, holdout_every, T_align)
            if novel is not None:
                rows, _, t = render_metrics(g, intr, novel, device, lpips=lpips, progress=progress, desc="novel views")
                if rows:
                    ev["render_novel"] = {**summarise(rows), "source": source}
                    timing["render_novel"] = t["metrics"]

        # ---- reconstruction metrics against the reference mesh
        if mesh and v is not None and len(fc):
            if ref_mesh is not None and ref_mesh.is_file() and T_align is None:
                log.warning("%s: the reference mesh is compared in the ground-truth frame, which needs the "
                            "trajectory's ground truth (rigid pose alignment); skipped", ref_mesh)
            elif ref_mesh is not None and ref_mesh.is_file():
                t0 = time.perf_counter()
                v_gt = v @ T_align[:3, :3].T + T_align[:3, 3]     # estimate frame -> ground-truth frame
                ev["reconstruction"] = _reconstruction(v_gt, fc, ref_mesh, ds, assoc, kf_table, images, intr,
                                                       f1_threshold, mesh_points, mesh_views, device)
                timing["reconstruction"] = time.perf_counter() - t0
        ev["timing"] = timing
        write_tables(stage.dir, ev, run_dir.name)
        stage.commit(metrics={"eval": ev})
    return ev, views
