"""Evaluation of a finished run folder (what ``lsw eval RUN_DIR`` runs): ``evaluate_run(run_dir, dataset=...)``.

Reads what ``lsw run`` wrote (trajectory.txt, metrics.json, config.yaml, submaps/submap_NNN.ply in
the corrected world frame) and computes:
- trajectory: ATE (rigid and Sim(3) Umeyama alignment) and RPE (1-frame) against the dataset's
  ground truth; estimated and dataset frames are matched by timestamp (so ``--stride`` /
  ``--max-frames`` of the run need not be repeated);
- rendering on the keyframes (the keyframe list and each keyframe's submap come from
  metrics.json ``keyframe_render.per_keyframe`` and ``timing.per_frame``; the images are re-read from
  the dataset and preprocessed as the run did: ``run.downscale``, ``run.max_depth``): PSNR, SSIM and
  depth L1 (accumulated rendered depth Σ T α z vs input depth over valid pixels, as the run's own
  ``keyframe_render``), each keyframe rendered from its own submap ("render_submaps") and from the
  merged global map ("render_global", after ``--refine-iterations`` if given);
- a TSDF mesh (lsw.eval.global_map.extract_mesh) written to RUN_DIR/mesh.ply, and, when a reference
  mesh exists (``--gt-mesh``, or mesh.ply in the dataset folder as the synthetic generator writes),
  accuracy / completion / precision / recall / F1 (lsw.eval.metrics.reconstruction_metrics) between
  points sampled on both meshes; the reference points are culled to the keyframe views (inside a
  keyframe's image at its ground-truth pose, not behind the input depth by more than 5 cm) when
  the dataset has ground-truth poses.
Also writes RUN_DIR/global_map.ply (merged, refined if asked) and trajectory_gt.txt (``lsw eval`` then
writes report.html with the returned views).
Results go into RUN_DIR/metrics.json under the key "eval" (atomic merge).
"""
from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------ run folder
def read_submap_plys(run_dir: Path) -> list:
    """[(submap id, host Gaussian dict in the corrected world frame)] from RUN_DIR/submaps/submap_NNN.ply."""
    from lsw.io.ply import read_gaussians_ply
    out = []
    for p in sorted((run_dir / "submaps").glob("submap_*.ply")):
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


def preprocess(frame, cfg):
    """(rgb, depth) as SLAM.preprocess makes them (run.downscale, run.max_depth)."""
    from lsw.slam.submap import downscale_depth, downscale_rgb
    rgb = np.asarray(frame.rgb, np.float32)
    depth = np.asarray(frame.depth, np.float32)
    f = int(cfg.run.downscale)
    if f > 1:
        rgb, depth = downscale_rgb(rgb, f), downscale_depth(depth, f)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    if cfg.run.max_depth > 0:
        depth[depth > cfg.run.max_depth] = 0.0
    return np.ascontiguousarray(rgb), depth


def _image_metrics(color, depth_acc, rgb, depth) -> dict:
    from lsw.eval.metrics import psnr, ssim
    color = np.clip(color, 0.0, 1.0)
    valid = depth > 0
    return {"psnr": psnr(color, rgb),
            "ssim": ssim(color, rgb) if min(rgb.shape[:2]) >= 11 else float("nan"),
            "depth_l1": float(np.mean(np.abs(depth_acc[valid] - depth[valid]))) if valid.any() else float("nan")}


def _summary(rows: list) -> dict:
    if not rows:
        return {}
    return {"n": len(rows), **{k: float(np.nanmean([r[k] for r in rows])) for k in ("psnr", "ssim", "depth_l1")},
            "per_keyframe": rows}


def _render_acc(g, intr, c2w):
    from lsw.geometry import invert_pose
    from lsw.kernels import Camera
    from lsw.kernels.rasterize import render
    out = render(g, Camera.from_intrinsics(intr, invert_pose(c2w)))
    return out.color.numpy(), out.depth.numpy()


def cull_points_to_views(points, views, intr, occlusion_margin: float = 0.05) -> np.ndarray:
    """Bool mask of world points (N,3) seen by at least one of ``views`` (an iterable of (c2w (4,4),
    depth (H,W) or None)):
    in front of the camera, inside the image, and not more than ``occlusion_margin`` m behind the
    view's valid depth (a point over an invalid depth pixel counts as seen)."""
    P = np.asarray(points, np.float64)
    seen = np.zeros(len(P), bool)
    for c2w, depth in views:
        R, t = c2w[:3, :3], c2w[:3, 3]
        pc = (P - t) @ R
        z = pc[:, 2]
        ok = z > 1e-6
        u = np.full(len(P), -1)
        v = np.full(len(P), -1)
        u[ok] = np.floor(intr.fx * pc[ok, 0] / z[ok] + intr.cx + 0.5).astype(np.int64)
        v[ok] = np.floor(intr.fy * pc[ok, 1] / z[ok] + intr.cy + 0.5).astype(np.int64)
        ok &= (u >= 0) & (v >= 0) & (u < intr.width) & (v < intr.height)
        if depth is not None:
            d = np.zeros(len(P))
            d[ok] = depth[v[ok], u[ok]]
            ok &= (d <= 0) | (z <= d + occlusion_margin)
        seen |= ok
    return seen


# ------------------------------------------------------------------------------------- evaluate
def evaluate_run(run_dir, dataset=None, gt_mesh=None, device="cpu", voxel_size: float = 0.02,
                 mesh: bool = True, refine_iterations: int = 0, f1_threshold: float = 0.05,
                 mesh_points: int = 200000, max_views: int = 4) -> tuple[dict, list]:
    """Evaluate a run folder; returns (the "eval" dict merged into metrics.json, report views)."""
    import warp as wp

    from lsw.config import Config, load_config
    from lsw.io.trajectory import read_tum_trajectory
    from lsw.eval.report import read_metrics, update_metrics, write_gt_trajectory
    from lsw.eval import global_map as gm
    from lsw.slam.submap import Submap

    wp.config.quiet = True
    wp.init()
    device = str(wp.get_device(device))
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN_DIR {run_dir}: no such folder")
    traj = run_dir / "trajectory.txt"
    if not traj.is_file():
        raise FileNotFoundError(f"{traj}: not found (is {run_dir} an `lsw run` output folder?)")
    if not (voxel_size > 0):
        raise ValueError(f"--voxel-size must be > 0, got {voxel_size}")
    if refine_iterations < 0:
        raise ValueError(f"--refine-iterations must be >= 0, got {refine_iterations}")
    if not (f1_threshold > 0):
        raise ValueError(f"--f1-threshold must be > 0, got {f1_threshold}")
    if mesh_points < 1:
        raise ValueError(f"--mesh-points must be >= 1, got {mesh_points}")
    if gt_mesh is not None and not Path(gt_mesh).is_file():
        raise FileNotFoundError(f"--gt-mesh {gt_mesh}: no such file")
    timing: dict = {}
    ts, est = read_tum_trajectory(traj)
    metrics = read_metrics(run_dir)
    cfg_path = run_dir / "config.yaml"
    cfg = load_config(cfg_path) if cfg_path.is_file() else Config()
    submaps = read_submap_plys(run_dir)
    ev: dict = {"run_dir": str(run_dir.resolve()), "device": device}

    # ---- dataset, association, trajectory metrics
    ds, assoc = None, {}
    if dataset is None and metrics.get("dataset_path"):
        dataset = metrics["dataset_path"]
    if dataset is not None:
        from lsw.io.datasets import open_dataset
        from lsw.eval.metrics import associate
        if not Path(dataset).is_dir():
            raise FileNotFoundError(f"--dataset {dataset}: no such folder")
        ds = open_dataset(dataset)
        ev["dataset"] = str(Path(dataset).resolve())
        t_ds = ds.timestamps
        gaps = np.diff(np.sort(t_ds))
        max_dt = 0.5 * float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 1e-3
        ia, ib = associate(ts, t_ds, max_dt=max_dt)
        assoc = {int(a): int(b) for a, b in zip(ia, ib)}
        if not assoc:
            raise ValueError(f"--dataset {dataset}: none of its timestamps matches {traj}")
        t0 = time.perf_counter()
        gt_all = ds.gt_poses
        gt_rows = [None] * len(est)
        if gt_all is not None:
            for a, b in assoc.items():
                if np.all(np.isfinite(gt_all[b])):
                    gt_rows[a] = gt_all[b]
        rows = [i for i, g in enumerate(gt_rows) if g is not None]
        if len(rows) >= 2:
            from lsw.eval.metrics import ate, rpe
            E, G = est[rows], np.stack([gt_rows[i] for i in rows])
            strip = lambda d: {k: v for k, v in d.items() if k != "T_align"}  # noqa: E731
            ev["trajectory"] = {"ate": strip(ate(E, G)), "ate_sim3": strip(ate(E, G, sim3=True)),
                                "rpe": rpe(E, G, delta=1), "matched_frames": len(rows)}
            write_gt_trajectory(run_dir, ts, gt_rows)
        else:
            log.warning("%s: fewer than 2 estimated frames have a ground-truth pose; no ATE/RPE", dataset)
        timing["trajectory"] = time.perf_counter() - t0

    # ---- keyframes and their images
    intr = None
    if ds is not None:
        f = int(cfg.run.downscale)
        intr = ds.intrinsics if f == 1 else ds.intrinsics.scaled(1.0 / f)
    elif metrics.get("resolution"):
        log.warning("no --dataset: rendering metrics and the reference mesh are skipped")
    kf_table = keyframe_table(metrics, len(est), cfg)
    kf_images = KeyframeImages(ds, assoc, cfg) if ds is not None else {}
    view_rows = set(_pick_views([r for r, _ in kf_table], max_views))

    by_id = {sid: g for sid, g in submaps}
    merged = gm.merge_submaps([Submap(id=sid, gaussians=g) for sid, g in submaps])
    views: list = []
    # ---- rendering from each submap
    if intr is not None and kf_images:
        t0 = time.perf_counter()
        rows_sub = []
        for sid in sorted({s for _, s in kf_table if s is not None}):
            if sid not in by_id or len(by_id[sid]["means"]) == 0:
                continue
            g = gm.to_device(by_id[sid], device)
            for row, s in kf_table:
                if s != sid or row not in kf_images:
                    continue
                rgb, depth = kf_images[row]
                color, dacc = _render_acc(g, intr, est[row])
                r = {"row": row, "submap": sid, **_image_metrics(color, dacc, rgb, depth)}
                rows_sub.append(r)
                if row in view_rows:
                    views.append({"name": f"frame {row} (submap {sid})", "rgb": rgb, "render": np.clip(color, 0, 1),
                              "depth": depth, "render_depth": dacc, "psnr": r["psnr"]})
        if rows_sub:
            ev["render_submaps"] = _summary(rows_sub)
        timing["render_submaps"] = time.perf_counter() - t0
        # ---- global map (refined on the keyframes if asked)
        if len(merged["means"]):
            if refine_iterations > 0:
                t0 = time.perf_counter()
                kfs = _PosedKeyframes(kf_images, [r for r, _ in kf_table if r in kf_images], est)
                merged = gm.refine_global_map(merged, kfs, intr, iterations=refine_iterations, device=device,
                                              mapping_cfg=cfg.mapping, seed=cfg.run.seed)
                ev["refine_iterations"] = refine_iterations
                timing["refine"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            g = gm.to_device(merged, device)
            rows_glob = []
            for row, _ in kf_table:
                if row in kf_images:
                    color, dacc = _render_acc(g, intr, est[row])
                    rgb, depth = kf_images[row]
                    rows_glob.append({"row": row, **_image_metrics(color, dacc, rgb, depth)})
                    if not rows_sub and row in view_rows:     # no per-submap record: show global renders
                        views.append({"name": f"frame {row} (global map)", "rgb": rgb, "render": np.clip(color, 0, 1),
                                      "depth": depth, "render_depth": dacc, "psnr": rows_glob[-1]["psnr"]})
            if rows_glob:
                ev["render_global"] = _summary(rows_glob)
            timing["render_global"] = time.perf_counter() - t0
    if len(merged["means"]):
        gm.write_global_map(run_dir / "global_map.ply", merged)
        ev["global_map"] = {"gaussians": int(len(merged["means"])), "path": "global_map.ply"}

    # ---- TSDF mesh and reconstruction metrics
    if mesh and submaps:
        mesh_intr = intr if intr is not None else intrinsics_from_metrics(metrics)
        if mesh_intr is None:
            log.warning("no --dataset (and no \"intrinsics\" in metrics.json): the TSDF mesh needs the camera "
                        "intrinsics; skipped")
        if mesh_intr is not None:
            t0 = time.perf_counter()
            have_sub = all(s is not None for _, s in kf_table)
            if have_sub:
                sms = [Submap(id=sid, gaussians=g, keyframe_c2w=[est[r] for r, s in kf_table if s == sid])
                       for sid, g in submaps]
            else:
                sms = [Submap(id=0, gaussians=merged, keyframe_c2w=[est[r] for r, _ in kf_table])]
            dmax = cfg.run.max_depth if cfg.run.max_depth > 0 else None
            v, fc, col = gm.extract_mesh(sms, mesh_intr, device=device, voxel_size=voxel_size, depth_max=dmax)
            timing["mesh"] = time.perf_counter() - t0
            ev["mesh"] = {"vertices": int(len(v)), "faces": int(len(fc)), "voxel_size": float(voxel_size),
                          "path": "mesh.ply" if len(fc) else None}
            if len(fc):
                gm.write_mesh(run_dir / "mesh.ply", v, fc, col)
            ref = Path(gt_mesh) if gt_mesh is not None else (Path(ds.root) / "mesh.ply" if ds is not None else None)
            if ref is not None and ref.is_file() and len(fc):
                t0 = time.perf_counter()
                ev["reconstruction"] = reconstruction(v, fc, ref, ds, assoc, kf_table, kf_images, intr,
                                                      f1_threshold, mesh_points)
                timing["reconstruction"] = time.perf_counter() - t0
    ev["timing"] = timing
    update_metrics(run_dir, {"eval": ev})
    return ev, views


def reconstruction(v, f, ref_path, ds, assoc, kf_table, kf_images, intr, threshold, n_points) -> dict:
    """reconstruction_metrics between points sampled on the TSDF mesh and on the reference mesh
    (culled to the keyframe views at their ground-truth poses when the dataset has them)."""
    from lsw.eval.metrics import reconstruction_metrics, sample_mesh_points
    pred = sample_mesh_points((v, f), n_points, seed=0)
    ref = sample_mesh_points(ref_path, n_points, seed=1)
    culled = False
    gt = ds.gt_poses if ds is not None else None
    if gt is not None and intr is not None:
        rows = [r for r, _ in kf_table if r in assoc and np.all(np.isfinite(gt[assoc[r]]))]

        def seen_by_keyframes(points):
            views = ((gt[assoc[r]], kf_images[r][1]) for r in rows if r in kf_images)  # lazy: one depth at a time
            return cull_points_to_views(points, views, intr)

        if rows:
            seen = seen_by_keyframes(ref)
            frac = float(seen.mean())
            if 0.0 < frac < 0.95:
                # culling thins the reference: resample densely enough that ~n_points survive, so the
                # nearest-neighbour distances measure the surface, not the sample spacing
                ref = sample_mesh_points(ref_path, int(min(1.1 * n_points / frac, 20 * n_points)), seed=1)
                seen = seen_by_keyframes(ref)
            if seen.sum() >= 100:
                ref, culled = ref[seen], True
                if len(ref) > n_points:
                    ref = ref[np.random.default_rng(2).choice(len(ref), n_points, replace=False)]
    out = reconstruction_metrics(pred, ref, threshold=threshold)
    out.update({"reference": str(Path(ref_path).resolve()), "reference_culled_to_views": culled})
    return out


class KeyframeImages:
    """Keyframe images re-read from the dataset on demand, preprocessed as the run did: ``row in
    images`` (the row has a readable dataset frame) and ``images[row]`` -> (rgb, depth). Keeps only
    the last few frames in memory; an unreadable frame is logged and treated as absent."""

    def __init__(self, ds, assoc: dict, cfg, keep: int = 4):
        self.ds, self.assoc, self.cfg, self.keep = ds, assoc, cfg, keep
        self._cache: dict = {}
        self._bad: set = set()

    def __contains__(self, row) -> bool:
        return row in self.assoc and row not in self._bad and self._load(row) is not None

    def __getitem__(self, row):
        img = self._load(row)
        if img is None:
            raise KeyError(row)
        return img

    def _load(self, row):
        if row in self._cache:
            return self._cache[row]
        if row in self._bad or row not in self.assoc:
            return None
        try:
            img = preprocess(self.ds[self.assoc[row]], self.cfg)
        except Exception as exc:   # an unreadable keyframe image: skip it, logged
            log.warning("keyframe row %d: cannot read dataset frame %d (%s); skipped", row, self.assoc[row], exc)
            self._bad.add(row)
            return None
        if len(self._cache) >= self.keep:
            self._cache.pop(next(iter(self._cache)))
        self._cache[row] = img
        return img


class _PosedKeyframes:
    """Lazy sequence of (rgb, depth, c2w) for refine_global_map."""

    def __init__(self, images, rows, est):
        self.images, self.rows, self.est = images, list(rows), est

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        rgb, depth = self.images[self.rows[i]]
        return rgb, depth, self.est[self.rows[i]]


def _pick_views(views: list, n: int) -> list:
    if len(views) <= n:
        return views
    return [views[i] for i in np.unique(np.linspace(0, len(views) - 1, n).round().astype(int))]
