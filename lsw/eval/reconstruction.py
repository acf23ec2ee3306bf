"""Reconstruction metrics of the TSDF mesh against a reference mesh: accuracy / completion / precision /
recall / F1 (lsw.eval.metrics.reconstruction_metrics) between points sampled on both meshes, the
reference points culled to the keyframe views at their ground-truth poses (inside a keyframe's image,
not behind its input depth by more than 5 cm) when the dataset has ground-truth poses.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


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
