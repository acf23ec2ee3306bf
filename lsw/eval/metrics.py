"""Evaluation metrics (NumPy / SciPy only; trimesh imported lazily for mesh sampling).

- Trajectories: ``associate`` (timestamps), ``umeyama_alignment``, ``ate`` (RMSE of positions
  after rigid or Sim(3) alignment, metres), ``ate_tum_files``, ``rpe`` (relative pose error per frame
  delta), ``pose_alignment`` (rigid alignment of whole poses, for maps), ``trajectory_errors`` (the
  accuracy benchmark's report: rigid and Sim(3) ATE, windowed drift, per-segment errors and scale).
- Images: ``psnr`` (dB, images in [0,1]), ``ssim`` (11x11 Gaussian window, sigma 1.5, C1=0.01²,
  C2=0.03², equal to scikit-image's ``structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=-1)``), ``ms_ssim`` (pytorch_msssim's
  multi-scale SSIM, what LoopSplat's evaluator reports as SSIM), ``depth_l1`` (metres, over pixels
  with gt > 0).
- Reconstruction: ``reconstruction_metrics`` (accuracy, completion, precision, recall, F1 at a
  distance threshold between point sets, via scipy cKDTree), ``sample_mesh_points``.
"""
from __future__ import annotations

import numpy as np

from lsw.geometry import invert_pose, so3_log


# ---- trajectories ------------------------------------------------------------------------------
def associate(t_a, t_b, max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Match timestamps one-to-one: for each t_a the nearest t_b within max_dt [s], each t_b used
    at most once (closest wins). Returns index arrays (ia, ib), increasing in ia."""
    a = np.asarray(t_a, dtype=np.float64).reshape(-1)
    b = np.asarray(t_b, dtype=np.float64).reshape(-1)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    j = np.clip(np.searchsorted(bs, a), 1, len(bs) - 1) if len(bs) > 1 else np.zeros(len(a), dtype=np.int64)
    if len(bs) > 1:
        left = np.abs(a - bs[j - 1])
        right = np.abs(a - bs[j])
        j = np.where(left <= right, j - 1, j)
    d = np.abs(a - bs[j])
    best = {}
    for i in np.argsort(d, kind="stable"):
        if d[i] > max_dt:
            break
        jb = int(order[j[i]])
        if jb not in best:
            best[jb] = int(i)
    pairs = sorted((ia, jb) for jb, ia in best.items())
    ia = np.array([p[0] for p in pairs], dtype=np.int64)
    ib = np.array([p[1] for p in pairs], dtype=np.int64)
    return ia, ib


def _positions(name, P):
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 3 and P.shape[1:] == (4, 4):
        P = P[:, :3, 3]
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"{name}: expected (N,4,4) poses or (N,3) positions, got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: contains non-finite values")
    return P


def umeyama_alignment(src, dst, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares (R, t, s) with dst ≈ s R src + t (Umeyama 1991) for (N,3) point sets.
    Returns (T (4,4) float64 = [[s R, t], [0, 1]], s)."""
    src = _positions("src", src)
    dst = _positions("dst", dst)
    if len(src) != len(dst) or len(src) == 0:
        raise ValueError(f"umeyama_alignment: need the same non-zero number of points, got {len(src)} and {len(dst)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs ** 2).sum() / len(src))
    s = float(np.trace(np.diag(D) @ S) / var_s) if (with_scale and var_s > 1e-18) else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T, s


def pose_alignment(est_c2w, gt_c2w, axis_length: float = 1.0) -> np.ndarray:
    """Rigid T (4,4) with gt ≈ T · est for associated poses (N,4,4), using orientations as well as
    positions: Umeyama on each camera's centre and the tips of its three axes at ``axis_length`` m.
    Well-posed for a single pose or a straight trajectory, where the position-only alignment of
    :func:`ate` leaves the rotation about the path undetermined; used to bring maps (meshes, held-out
    ground-truth views) from the estimate's frame into the ground-truth frame."""
    E = np.asarray(est_c2w, np.float64).reshape(-1, 4, 4)
    G = np.asarray(gt_c2w, np.float64).reshape(-1, 4, 4)
    if len(E) != len(G) or len(E) == 0:
        raise ValueError(f"pose_alignment: need the same non-zero number of poses, got {len(E)} and {len(G)}")

    def pts(P):
        tips = P[:, None, :3, 3] + axis_length * np.swapaxes(P[:, :3, :3], 1, 2)   # (N,3 axes,3)
        return np.concatenate([P[:, :3, 3], tips.reshape(-1, 3)])

    T, _ = umeyama_alignment(pts(E), pts(G))
    return T


def ate(est_c2w, gt_c2w, sim3: bool = False, align: bool = True) -> dict:
    """Absolute trajectory error of already associated poses (N,4,4) (or positions (N,3)).

    The estimate is aligned to the ground truth (rigid, or Sim(3) with ``sim3``; ``align=False``
    skips it). Returns dict(rmse, mean, median, max, n, T_align (4,4) with gt ≈ T_align·est,
    scale), distances in metres of the ground-truth frame.
    """
    est = _positions("est_c2w", est_c2w)
    gt = _positions("gt_c2w", gt_c2w)
    if len(est) != len(gt) or len(est) == 0:
        raise ValueError(f"ate: need the same non-zero number of poses, got {len(est)} and {len(gt)}")
    if align:
        T, s = umeyama_alignment(est, gt, with_scale=sim3)
    else:
        T, s = np.eye(4), 1.0
    aligned = est @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(aligned - gt, axis=1)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
            "max": float(err.max()), "n": int(len(err)), "T_align": T, "scale": float(s)}


def ate_tum_files(est_path, gt_path, max_dt: float = 0.08, sim3: bool = False) -> dict:
    """ATE between two TUM trajectory files, poses associated by timestamp (``associate`` with
    max_dt [s]). Returns ``ate``'s dict; ValueError naming the files if no pose pairs up."""
    from lsw.io.trajectory import read_tum_trajectory

    t_est, est = read_tum_trajectory(est_path)
    t_gt, gt = read_tum_trajectory(gt_path)
    ia, ib = associate(t_est, t_gt, max_dt=max_dt)
    if len(ia) == 0:
        raise ValueError(f"{est_path} and {gt_path}: no timestamps within {max_dt} s of each other")
    return ate(est[ia], gt[ib], sim3=sim3)


def rpe(est_c2w, gt_c2w, delta: int = 1) -> dict:
    """Relative pose error over pairs (i, i+delta) of associated poses (N,4,4).

    E_i = (gt_i⁻¹ gt_{i+δ})⁻¹ (est_i⁻¹ est_{i+δ}); returns dict(trans_rmse, trans_mean [m],
    rot_rmse, rot_mean [deg], n). Independent of a global alignment.
    """
    est = np.asarray(est_c2w, dtype=np.float64)
    gt = np.asarray(gt_c2w, dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"rpe: need two (N,4,4) arrays of equal shape, got {est.shape} and {gt.shape}")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(gt))):
        raise ValueError("rpe: poses contain non-finite values")
    if not isinstance(delta, (int, np.integer)) or delta < 1:
        raise ValueError(f"rpe: delta must be an integer >= 1, got {delta!r}")
    n = len(est) - delta
    if n < 1:
        raise ValueError(f"rpe: need more than delta={delta} poses, got {len(est)}")
    te, re = np.empty(n), np.empty(n)
    for i in range(n):
        d_gt = invert_pose(gt[i]) @ gt[i + delta]
        d_est = invert_pose(est[i]) @ est[i + delta]
        E = invert_pose(d_gt) @ d_est
        te[i] = np.linalg.norm(E[:3, 3])
        re[i] = np.degrees(np.linalg.norm(so3_log(E[:3, :3])))
    return {"trans_rmse": float(np.sqrt(np.mean(te ** 2))), "trans_mean": float(te.mean()),
            "rot_rmse": float(np.sqrt(np.mean(re ** 2))), "rot_mean": float(re.mean()), "n": int(n)}


def trajectory_errors(est_c2w, gt_c2w, window: int = 30, segment: int = 100) -> dict:
    """The accuracy report of one trajectory against one reference, associated poses (N,4,4), metres/degrees:

    - ``ate_rigid`` / ``ate_sim3``: :func:`ate` after an SE(3) / Sim(3) alignment of the whole trajectory
      (rmse, mean, median, max, n; ``scale`` of the Sim(3) fit = reference metres per estimate metre);
    - ``drift``: :func:`rpe` over ``window``-frame pairs (trans_rmse [m], rot_rmse [deg], ...), plus
      ``trans_per_m`` = trans_rmse / RMS reference path length over a window (relative drift);
    - ``segments``: per ``segment``-frame chunk [start, end): ``global_rmse`` (error of the rigidly aligned
      whole trajectory inside the chunk) and ``local_sim3_rmse`` / ``local_scale`` (the chunk aligned alone).
    """
    est = np.asarray(est_c2w, np.float64)
    gt = np.asarray(gt_c2w, np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4) or len(est) < 3:
        raise ValueError(f"trajectory_errors: need two (N,4,4) arrays of equal shape, N >= 3, got {est.shape} "
                         f"and {gt.shape}")
    rigid = ate(est, gt)
    sim = ate(est, gt, sim3=True)
    out = {"frames": int(len(est)), "ate_rigid": {k: v for k, v in rigid.items() if k != "T_align"},
           "ate_sim3": {k: v for k, v in sim.items() if k != "T_align"}}
    w = min(int(window), len(est) - 1)
    drift = rpe(est, gt, delta=w)
    steps = np.linalg.norm(gt[w:, :3, 3] - gt[:-w, :3, 3], axis=1)
    rms_len = float(np.sqrt(np.mean(steps ** 2)))
    drift.update({"window": w, "trans_per_m": drift["trans_rmse"] / rms_len if rms_len > 0 else None})
    out["drift"] = drift
    T = rigid["T_align"]
    err = np.linalg.norm(est[:, :3, 3] @ T[:3, :3].T + T[:3, 3] - gt[:, :3, 3], axis=1)
    segs = []
    for s in range(0, len(est), int(segment)):
        e = slice(s, min(len(est), s + int(segment)))
        seg = {"start": s, "end": e.stop, "global_rmse": float(np.sqrt(np.mean(err[e] ** 2)))}
        if e.stop - s >= 3:
            loc = ate(est[e], gt[e], sim3=True)
            seg.update({"local_sim3_rmse": loc["rmse"], "local_scale": loc["scale"]})
        segs.append(seg)
    out["segments"] = segs
    return out


# ---- images --------------------------------------------------------------------------------------
def _pair(name, pred, gt):
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape:
        raise ValueError(f"{name}: shapes differ, {p.shape} vs {g.shape}")
    if p.size == 0:
        raise ValueError(f"{name}: empty images")
    return p, g


def psnr(pred, gt, mask=None) -> float:
    """PSNR in dB of images in [0,1] ((H,W) or (H,W,C)); mask (H,W) bool selects pixels. inf if equal."""
    p, g = _pair("psnr", pred, gt)
    sq = (p - g) ** 2
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != p.shape[:2]:
            raise ValueError(f"psnr: mask shape {m.shape} != image shape {p.shape[:2]}")
        if not m.any():
            raise ValueError("psnr: mask selects no pixel")
        sq = sq[m]
    mse = float(np.mean(sq))
    if not np.isfinite(mse):
        raise ValueError("psnr: images contain non-finite values")
    return float("inf") if mse == 0.0 else float(-10.0 * np.log10(mse))


def ssim(pred, gt, data_range: float = 1.0) -> float:
    """Mean SSIM of (H,W) or (H,W,C) images: Gaussian window sigma 1.5 truncated to 11x11,
    reflect padding, population covariances, C1=(0.01 L)², C2=(0.03 L)², mean over the image
    without a 5-pixel border and over channels — scikit-image's definition (see module doc)."""
    from scipy.ndimage import gaussian_filter

    p, g = _pair("ssim", pred, gt)
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    if p.ndim != 3 or min(p.shape[:2]) < 11:
        raise ValueError(f"ssim: need (H,W[,C]) images of at least 11x11, got {np.shape(pred)}")
    C1, C2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2

    def filt(x):
        return gaussian_filter(x, sigma=1.5, truncate=3.5, mode="reflect")

    vals = []
    for c in range(p.shape[2]):
        x, y = p[..., c], g[..., c]
        mx, my = filt(x), filt(y)
        vx = filt(x * x) - mx * mx
        vy = filt(y * y) - my * my
        vxy = filt(x * y) - mx * my
        S = ((2 * mx * my + C1) * (2 * vxy + C2)) / ((mx * mx + my * my + C1) * (vx + vy + C2))
        vals.append(S[5:-5, 5:-5].mean())
    return float(np.mean(vals))


MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


def _valid_blur(x, win):
    """'valid' separable correlation of (C,H,W) with the 1-D window along H then W."""
    from scipy.ndimage import correlate1d
    r = len(win) // 2
    y = correlate1d(x, win, axis=1, mode="constant")[:, r:x.shape[1] - r]
    return correlate1d(y, win, axis=2, mode="constant")[:, :, r:x.shape[2] - r]


def _ssim_cs(X, Y, win, C1, C2):
    mu1, mu2 = _valid_blur(X, win), _valid_blur(Y, win)
    s11 = _valid_blur(X * X, win) - mu1 ** 2
    s22 = _valid_blur(Y * Y, win) - mu2 ** 2
    s12 = _valid_blur(X * Y, win) - mu1 * mu2
    cs = (2 * s12 + C2) / (s11 + s22 + C2)
    ssim_map = (2 * mu1 * mu2 + C1) / (mu1 ** 2 + mu2 ** 2 + C1) * cs
    return ssim_map.reshape(len(X), -1).mean(axis=1), cs.reshape(len(X), -1).mean(axis=1)


def ms_ssim(pred, gt, data_range: float = 1.0) -> float:
    """Multi-scale SSIM of (H,W,C) images as ``pytorch_msssim.ms_ssim`` computes it (LoopSplat's and
    Gaussian-SLAM's evaluators): 11-tap Gaussian window σ 1.5, 'valid' filtering, 5 scales with weights
    MS_SSIM_WEIGHTS, 2×2 average pooling between them (zero padding of 1 on odd sides, counted in the
    average), contrast-structure terms (ReLU) of the first 4 scales and SSIM of the last, per channel,
    then the mean over channels. Needs min(H, W) > 160."""
    p, g = _pair("ms_ssim", pred, gt)
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    if p.ndim != 3 or min(p.shape[:2]) <= 160:
        raise ValueError(f"ms_ssim: need (H,W[,C]) images larger than 160x160, got {np.shape(pred)}")
    x = np.arange(11, dtype=np.float64) - 5
    win = np.exp(-(x ** 2) / (2 * 1.5 ** 2))
    win /= win.sum()
    C1, C2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    X, Y = np.moveaxis(p, -1, 0), np.moveaxis(g, -1, 0)
    terms = []
    for level in range(len(MS_SSIM_WEIGHTS)):
        s, cs = _ssim_cs(X, Y, win, C1, C2)
        if level == len(MS_SSIM_WEIGHTS) - 1:
            terms.append(np.maximum(s, 0.0))
            break
        terms.append(np.maximum(cs, 0.0))
        pad = [(0, 0)] + [(d % 2, d % 2) for d in X.shape[1:]]
        X, Y = (np.pad(a, pad) for a in (X, Y))
        h, w = X.shape[1] // 2 * 2, X.shape[2] // 2 * 2
        X, Y = (0.25 * (a[:, 0:h:2, 0:w:2] + a[:, 1:h:2, 0:w:2] + a[:, 0:h:2, 1:w:2] + a[:, 1:h:2, 1:w:2])
                for a in (X, Y))
    val = np.prod(np.stack(terms) ** np.asarray(MS_SSIM_WEIGHTS)[:, None], axis=0)
    return float(val.mean())


def depth_l1(pred, gt) -> float:
    """Mean |pred - gt| in metres over pixels with gt > 0 (and finite pred)."""
    p, g = _pair("depth_l1", pred, gt)
    valid = (g > 0) & np.isfinite(g) & np.isfinite(p)
    if not valid.any():
        raise ValueError("depth_l1: no pixel with valid ground-truth depth")
    return float(np.mean(np.abs(p[valid] - g[valid])))


# ---- reconstruction ------------------------------------------------------------------------------
def reconstruction_metrics(pred_points, gt_points, threshold: float = 0.05) -> dict:
    """Point-set reconstruction quality, distances in metres.

    accuracy = mean distance pred -> nearest gt; completion = mean distance gt -> nearest pred;
    precision = fraction of pred within ``threshold`` of gt; recall (completion ratio) = fraction
    of gt within threshold of pred; f1 = 2PR/(P+R). Returns those plus n_pred, n_gt, threshold.
    """
    from scipy.spatial import cKDTree

    P = _positions("pred_points", pred_points)
    G = _positions("gt_points", gt_points)
    if len(P) == 0 or len(G) == 0:
        raise ValueError(f"reconstruction_metrics: empty point set (pred {len(P)}, gt {len(G)})")
    if not (threshold > 0):
        raise ValueError(f"reconstruction_metrics: threshold must be > 0, got {threshold}")
    d_pg, _ = cKDTree(G).query(P, workers=-1)     # (the queries split over every core)
    d_gp, _ = cKDTree(P).query(G, workers=-1)
    precision = float(np.mean(d_pg < threshold))
    recall = float(np.mean(d_gp < threshold))
    f1 = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return {"accuracy": float(d_pg.mean()), "completion": float(d_gp.mean()), "precision": precision,
            "recall": recall, "f1": float(f1), "n_pred": int(len(P)), "n_gt": int(len(G)),
            "threshold": float(threshold)}


def sample_mesh_points(mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n,3) float64 points sampled uniformly (by area) on a mesh: a trimesh.Trimesh, a path, or a
    (vertices (V,3), faces (F,3)) tuple. Deterministic for a seed."""
    import trimesh

    if isinstance(mesh, (tuple, list)):
        mesh = trimesh.Trimesh(vertices=np.asarray(mesh[0]), faces=np.asarray(mesh[1]), process=False)
    elif not isinstance(mesh, trimesh.Trimesh):
        from lsw.io.mesh import read_mesh

        mesh = read_mesh(mesh)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"sample_mesh_points: n must be a positive integer, got {n!r}")
    if mesh.area <= 0:
        raise ValueError("sample_mesh_points: mesh has zero area")
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=int(seed))
    return np.asarray(pts, dtype=np.float64)


def mapping_s_per_keyframe(mapping_s, is_keyframe) -> list:
    """Per keyframe, the mapping seconds of its frame and of the frames up to the next keyframe (with
    ``mapping.overlap`` an update is polled and swapped in during later frames); (n,) floats and flags."""
    out: list = []
    for s, kf in zip(mapping_s, is_keyframe):
        if kf or not out:
            out.append(0.0)
        out[-1] += float(s or 0.0)
    return out if any(is_keyframe) else []
