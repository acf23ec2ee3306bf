"""Mesh reconstruction metrics as LoopSplat reports them (Replica table: Depth L1 [cm], F1 [%]).

The paper (§4, "Evaluation metrics"): "we follow Point-SLAM and evaluate via meshes extracted with marching
cubes, using a voxel size of 1 cm. We measure rendered mesh depth error at sampled novel views as in NICE-SLAM
and the F1-score, i.e. the harmonic mean of precision and recall w.r.t. ground truth mesh vertices." The
thresholds and sampling below are those of the released evaluation code of LoopSplat
(``src/evaluation/evaluate_reconstruction.py``, inherited from Gaussian-SLAM / Point-SLAM) and of NICE-SLAM's
``eval_recon.py``; the accuracy / completion numbers are NICE-SLAM's 3-D metrics, reported alongside.

Protocol implemented by :func:`evaluate_mesh` (distances in metres):

1. **Mesh** (:class:`lsw.kernels.tsdf_sparse.SparseTSDFVolume`, :func:`tsdf_mesh`): TSDF fusion of the depth maps
   at the estimated poses, marching cubes at ``voxel_size = 0.01`` m, on a block-sparse grid (a whole room at
   1 cm fits; see that module).
2. **Cleaning** (``clean=True``, LoopSplat's ``clean_mesh``): keep the connected components (vertices joined by
   triangle edges) of at least 200 vertices.
3. **Alignment** (``align=True``, LoopSplat's ``get_align_transformation``): point-to-point ICP of the
   reconstructed vertices onto the ground-truth vertices from the identity, correspondences within 0.1 m,
   at most 30 iterations (Open3D's defaults; reconstructions of more than 500 000 vertices are subsampled for
   the fit); the transform is applied to the reconstruction for 4.–6.
4. **Precision / recall / F1** (Point-SLAM's ``evaluate_3d_reconstruction_lib`` as LoopSplat calls it,
   ``distance_thresh=0.01``, no cropping or down-sampling): precision = fraction of reconstructed mesh vertices
   whose nearest ground-truth vertex is closer than 1 cm; recall = fraction of ground-truth vertices with a
   reconstructed vertex closer than 1 cm; F1 = 2PR / (P + R).
5. **Accuracy / completion / completion ratio** (NICE-SLAM ``calc_3d_metric``): 200 000 points sampled
   uniformly by area on each mesh; accuracy = mean distance reconstruction → ground truth, completion = mean
   ground truth → reconstruction, completion ratio = fraction of ground-truth samples within 5 cm
   (via :func:`lsw.eval.metrics.reconstruction_metrics`).
6. **Depth L1 at novel views** (NICE-SLAM ``calc_2d_metric`` as in LoopSplat): 1000 views of 500 × 500 pixels,
   fx = fy = 300, cx = cy = 249.5. Camera centres are drawn uniformly in the ground-truth mesh's oriented
   bounding box scaled by (0.3, 0.7, 0.7) along its own axes and moved up 0.4 m in world z; the viewing
   direction is towards a point drawn uniformly in [−10⁴, 10⁴]³ (so uniformly random), with ``up = (0, 0, −1)``
   (``viewmatrix``). A view is redrawn while any of the optional ``unseen_points`` (ground-truth points that no
   input camera saw) projects into it. Both meshes are ray cast (z-depth, both triangle faces, far plane 20 m);
   the view's error is the mean |d_gt − d_rec| over the pixels where the reconstruction has depth
   (``depth_mask="rec"``, LoopSplat; ``"all"``: every pixel, NICE-SLAM's original); views where the reconstruction
   shows nothing are skipped; depth L1 = mean over the views. NICE-SLAM/LoopSplat draw with Python's global
   ``random``; here a seeded NumPy generator makes the views reproducible (``seed``).
"""
from __future__ import annotations

import numpy as np

from lsw.eval.metrics import reconstruction_metrics, sample_mesh_points, umeyama_alignment

VIEW_W = VIEW_H = 500
VIEW_FOCAL = 300.0
F1_THRESHOLD = 0.01
COMPLETION_THRESHOLD = 0.05


def _as_trimesh(mesh, name="mesh"):
    import trimesh

    if isinstance(mesh, trimesh.Trimesh):
        m = mesh
    elif isinstance(mesh, (tuple, list)):
        v, f = np.asarray(mesh[0], dtype=np.float64), np.asarray(mesh[1])
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"{name}: expected (vertices (V, 3), faces (F, 3)), got {v.shape}, {f.shape}")
        m = trimesh.Trimesh(vertices=v, faces=f.astype(np.int64), process=False)
    else:
        from lsw.io.mesh import read_mesh

        m = read_mesh(mesh)
    if len(m.faces) == 0 or len(m.vertices) == 0:
        raise ValueError(f"{name}: mesh has no triangles")
    if not np.all(np.isfinite(m.vertices)):
        raise ValueError(f"{name}: mesh vertices contain non-finite values")
    return m


def clean_mesh(mesh, min_component_vertices: int = 200):
    """Keep the connected components with at least ``min_component_vertices`` vertices (LoopSplat's cleaning).
    Returns a trimesh.Trimesh with unused vertices removed."""
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = _as_trimesh(mesh)
    f = np.asarray(m.faces)
    nv = len(m.vertices)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, label = connected_components(adj, directed=False)
    size = np.bincount(label)
    keep_v = size[label] >= int(min_component_vertices)
    keep_f = keep_v[f].all(axis=1)
    out = trimesh.Trimesh(vertices=np.asarray(m.vertices), faces=f[keep_f], process=False)
    if hasattr(m.visual, "vertex_colors") and len(getattr(m.visual, "vertex_colors", [])) == nv:
        out.visual.vertex_colors = np.asarray(m.visual.vertex_colors)
    out.remove_unreferenced_vertices()
    return out


def icp_point_to_point(src, dst, max_distance: float = 0.1, max_iterations: int = 30, tol: float = 1e-6,
                       max_points: int | None = 500_000, seed: int = 0):
    """Rigid T (4, 4) with dst ≈ T·src by point-to-point ICP from the identity: nearest neighbours within
    ``max_distance`` (m), Umeyama fit, stop when fitness and inlier RMSE change by less than ``tol`` (relative).
    Sources larger than ``max_points`` are subsampled (seeded) for speed; None uses every point."""
    from scipy.spatial import cKDTree

    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if max_points is not None and len(src) > max_points:
        src = src[np.random.default_rng(seed).choice(len(src), int(max_points), replace=False)]
    tree = cKDTree(dst)
    T = np.eye(4)
    prev = None
    for _ in range(int(max_iterations)):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=max_distance, workers=-1)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            break
        fitness, rmse = ok.mean(), float(np.sqrt(np.mean(d[ok] ** 2)))
        if prev is not None and abs(fitness - prev[0]) <= tol * max(prev[0], 1e-12) and \
                abs(rmse - prev[1]) <= tol * max(prev[1], 1e-12):
            break
        prev = (fitness, rmse)
        dT, _ = umeyama_alignment(p[ok], dst[j[ok]])
        T = dT @ T
    return T


def vertex_f1(rec_vertices, gt_vertices, threshold: float = F1_THRESHOLD) -> dict:
    """Precision / recall / F1 of reconstructed against ground-truth vertices at ``threshold`` (m), strict <."""
    from scipy.spatial import cKDTree

    R = np.asarray(rec_vertices, dtype=np.float64).reshape(-1, 3)
    G = np.asarray(gt_vertices, dtype=np.float64).reshape(-1, 3)
    if len(R) == 0 or len(G) == 0:
        raise ValueError(f"vertex_f1: empty vertex set (reconstruction {len(R)}, ground truth {len(G)})")
    d_rg, _ = cKDTree(G).query(R, workers=-1)
    d_gr, _ = cKDTree(R).query(G, workers=-1)
    p, r = float(np.mean(d_rg < threshold)), float(np.mean(d_gr < threshold))
    return {"precision": p, "recall": r, "f1": 0.0 if p + r == 0 else 2 * p * r / (p + r),
            "f1_threshold": float(threshold), "n_rec_vertices": int(len(R)), "n_gt_vertices": int(len(G))}


def view_matrix(forward, up, position) -> np.ndarray:
    """NICE-SLAM's ``viewmatrix`` as a 4x4 OpenCV c2w: z = forward, x = up × z, y = z × x."""
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, position
    return T


def _projects_into(points, c2w, fx, fy, cx, cy, W, H) -> bool:
    w2c = np.linalg.inv(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    u = fx * pc[front, 0] / z[front] + cx
    v = fy * pc[front, 1] / z[front] + cy
    return bool(np.any((u > 0) & (u < W) & (v > 0) & (v < H)))


def sample_novel_views(gt_mesh, n_views: int = 1000, seed: int = 0, unseen_points=None,
                       width: int = VIEW_W, height: int = VIEW_H, focal: float = VIEW_FOCAL,
                       max_tries: int = 1000) -> np.ndarray:
    """(n_views, 4, 4) c2w of NICE-SLAM's random evaluation views for a ground-truth mesh (see module doc)."""
    import trimesh

    m = _as_trimesh(gt_mesh, "gt_mesh")
    to_origin, extents = trimesh.bounds.oriented_bounds(m)
    extents = np.asarray(extents, dtype=np.float64) * np.array([0.3, 0.7, 0.7])
    box = np.linalg.inv(to_origin)
    box[2, 3] += 0.4
    rng = np.random.default_rng(seed)
    unseen = None if unseen_points is None else np.asarray(unseen_points, dtype=np.float64).reshape(-1, 3)
    cx, cy = width / 2.0 - 0.5, height / 2.0 - 0.5
    views = []
    for _ in range(int(n_views)):
        for _try in range(int(max_tries)):
            local = (rng.uniform(size=3) - 0.5) * extents
            origin = box[:3, :3] @ local + box[:3, 3]
            target = np.round(rng.uniform(-10000.0, 10000.0, 3), 2)
            c2w = view_matrix(target - origin, (0.0, 0.0, -1.0), origin)
            if unseen is None or not _projects_into(unseen, c2w, focal, focal, cx, cy, width, height):
                break
        else:
            raise ValueError(f"sample_novel_views: no view without unseen points after {max_tries} draws")
        views.append(c2w)
    return np.stack(views)


def depth_l1_novel_views(rec_mesh, gt_mesh, views=None, n_views: int = 1000, seed: int = 0, unseen_points=None,
                         width: int = VIEW_W, height: int = VIEW_H, focal: float = VIEW_FOCAL,
                         depth_mask: str = "rec", device="cpu", batch: int = 8) -> dict:
    """Depth L1 (m) of the reconstructed mesh against the ground truth at random novel views (module doc, 6.).
    views: (N, 4, 4) c2w or None (drawn by :func:`sample_novel_views`). Returns depth_l1, per_view, n_views."""
    from lsw.kernels.mesh_raycast import MeshRaycaster

    if depth_mask not in ("rec", "all"):
        raise ValueError(f"depth_l1_novel_views: depth_mask must be 'rec' or 'all', got {depth_mask!r}")
    rec, gt = _as_trimesh(rec_mesh, "rec_mesh"), _as_trimesh(gt_mesh, "gt_mesh")
    if views is None:
        views = sample_novel_views(gt, n_views, seed, unseen_points, width, height, focal)
    views = np.asarray(views, dtype=np.float64).reshape(-1, 4, 4)
    rc_rec = MeshRaycaster(rec.vertices, rec.faces, device)
    rc_gt = MeshRaycaster(gt.vertices, gt.faces, device)
    cx, cy = width / 2.0 - 0.5, height / 2.0 - 0.5
    errs = np.full(len(views), np.nan)
    for s in range(0, len(views), batch):
        T = views[s:s + batch]
        d_gt = rc_gt.render_depth(T, focal, focal, cx, cy, width, height, max_depth=20.0)
        d_rec = rc_rec.render_depth(T, focal, focal, cx, cy, width, height, max_depth=20.0)
        for i in range(len(T)):
            m = d_rec[i] > 0 if depth_mask == "rec" else np.ones(d_rec[i].shape, bool)
            if m.any():
                errs[s + i] = float(np.mean(np.abs(d_gt[i][m] - d_rec[i][m])))
    used = np.isfinite(errs)
    if not used.any():
        raise ValueError("depth_l1_novel_views: the reconstruction is visible in none of the views")
    return {"depth_l1": float(errs[used].mean()), "per_view": errs, "n_views": int(used.sum()),
            "n_views_drawn": int(len(views)), "depth_mask": depth_mask}


def evaluate_mesh(rec_mesh, gt_mesh, *, clean: bool = True, align: bool = True, f1_threshold: float = F1_THRESHOLD,
                  completion_threshold: float = COMPLETION_THRESHOLD, n_points: int = 200_000,
                  n_views: int = 1000, unseen_points=None, depth_mask: str = "rec", seed: int = 0,
                  device="cpu") -> dict:
    """All mesh metrics of the module doc for a reconstruction against a ground-truth mesh (trimesh.Trimesh,
    path, or (vertices, faces)). Metres. n_views = 0 skips depth L1. Returns a flat dict (JSON-ready):
    depth_l1, f1, precision, recall, accuracy, completion, completion_ratio, icp (4x4 list) and the settings."""
    rec = _as_trimesh(rec_mesh, "rec_mesh")
    gt = _as_trimesh(gt_mesh, "gt_mesh")
    n_in = len(rec.vertices)
    if clean:
        rec = clean_mesh(rec)
        if len(rec.faces) == 0:
            raise ValueError("evaluate_mesh: no connected component of >= 200 vertices in the reconstruction")
    T = icp_point_to_point(rec.vertices, gt.vertices) if align else np.eye(4)
    rec = rec.copy()
    rec.apply_transform(T)
    out = {"protocol": "LoopSplat/Point-SLAM F1 on vertices + NICE-SLAM 3D and depth L1 (lsw.eval.mesh_metrics)",
           "clean": bool(clean), "align": bool(align), "n_rec_vertices_before_clean": int(n_in),
           "icp": T.tolist()}
    out.update(vertex_f1(rec.vertices, gt.vertices, f1_threshold))
    rm = reconstruction_metrics(sample_mesh_points(rec, n_points, seed), sample_mesh_points(gt, n_points, seed + 1),
                                threshold=completion_threshold)
    out.update({"accuracy": rm["accuracy"], "completion": rm["completion"], "completion_ratio": rm["recall"],
                "completion_threshold": float(completion_threshold), "n_points": int(n_points)})
    if n_views:
        dl = depth_l1_novel_views(rec, gt, n_views=n_views, seed=seed, unseen_points=unseen_points,
                                  depth_mask=depth_mask, device=device)
        out.update({"depth_l1": dl["depth_l1"], "depth_l1_views": dl["n_views"], "depth_mask": depth_mask})
    return out


def tsdf_mesh(frames, fx: float, fy: float, cx: float, cy: float, voxel_size: float = 0.01,
              trunc: float | None = None, depth_max: float | None = None, device="cpu", with_color: bool = True):
    """Fuse frames (an iterable of (depth (H, W) m, rgb (H, W, 3) or None, c2w (4, 4))) into a
    :class:`~lsw.kernels.tsdf_sparse.SparseTSDFVolume` at ``voxel_size`` (trunc default 4 voxels) and mesh it.
    Returns (vertices (V, 3), faces (F, 3), colors (V, 3), info {num_blocks, nbytes, peak_nbytes, frames})."""
    from lsw.kernels.tsdf_sparse import SparseTSDFVolume

    vol = SparseTSDFVolume(voxel_size, 4.0 * voxel_size if trunc is None else trunc, device=device,
                           with_color=with_color)
    for depth, rgb, c2w in frames:
        vol.integrate(depth, rgb, fx, fy, cx, cy, c2w, depth_max=depth_max)
    v, f, c = vol.extract_mesh()
    return v, f, c, {"num_blocks": vol.num_blocks, "nbytes": vol.nbytes, "peak_nbytes": vol.peak_nbytes,
                     "frames": vol.num_integrated}
