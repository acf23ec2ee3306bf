"""Global-map refinement as in the LoopSplat supplementary: a fresh 3DGS map initialised on the TSDF
mesh vertices, optimised on the RGB-D input at the estimated poses with the original 3DGS recipe.

    g0 = gaussians_from_points(vertices, vertex_colors)          # 3DGS create_from_pcd
    g, info = refine_map(g0, views, intrinsics, RefineConfig(iterations=30000), device="cuda:0")

Recipe (Kerbl et al. 2023, the reference ``train.py`` / ``arguments``; defaults of :class:`RefineConfig`):
- Adam (eps 1e-15) with position lr 1.6e-4 → 1.6e-6 · extent (exponential decay over the run),
  colour lr C0 · 2.5e-3 (lsw colours are RGB; the reference's 2.5e-3 acts on the degree-0 SH
  coefficient f_dc with rgb = 0.5 + C0 f_dc, so the same step in colour is C0 times smaller),
  opacity 0.05 (logits), scaling 5e-3 (log scales), rotation 1e-3 (unnormalised quaternions);
- loss (1 − λ_DSSIM) L1 + λ_DSSIM (1 − SSIM), λ_DSSIM = 0.2, plus ``lambda_depth`` · mean |D̂ − D| over
  pixels with input depth (the "RGB-D input" of the supplementary; LoopSplat's code weights it 1);
  D̂ is the accumulated depth Σ T α z of the renderer;
- one view per iteration, drawn without replacement from a reshuffled stack (as the reference);
- densification from iteration 500 to 15000 every 100 (clone / split at mean NDC gradient ≥ 2e-4,
  percent dense 0.01, prune opacity < 0.005, world-size prune after the first reset), opacity reset
  every 3000 (lsw.eval.densify);
- extent: the reference's camera extent, 1.1 × the largest distance of a camera centre from their mean
  (at least ``min_extent``).
Initialisation (``create_from_pcd``): one isotropic Gaussian per point, scale = sqrt(mean squared
distance to the 3 nearest points), opacity 0.1, identity rotation, the point's colour; the points are
first averaged per ``init_voxel`` cell (LoopSplat's 2 cm voxel down-sampling of the mesh vertices).
Colours only (no higher SH bands: the lsw renderer has none).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from lsw.io import console

log = logging.getLogger(__name__)

C0 = 0.28209479177387814


@dataclass
class RefineConfig:
    """Hyperparameters of :func:`refine_map` (3DGS defaults; iteration numbers are 1-based as there)."""
    iterations: int = 30000
    position_lr_init: float = 1.6e-4
    position_lr_final: float = 1.6e-6
    feature_lr: float = 2.5e-3           # on f_dc (applied to RGB as C0 · feature_lr)
    opacity_lr: float = 0.05
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    lambda_dssim: float = 0.2
    lambda_depth: float = 1.0
    densify_from: int = 500
    densify_until: int = 15000
    densification_interval: int = 100
    opacity_reset_interval: int = 3000
    densify_grad_threshold: float = 2e-4
    percent_dense: float = 0.01
    min_opacity: float = 0.005
    max_gaussians: int = 20_000_000      # densification stops growing the map beyond this
    min_extent: float = 0.1              # m, floor of the camera extent
    seed: int = 0

    def validate(self) -> "RefineConfig":
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise ValueError(f"iterations: must be an integer >= 0, got {self.iterations!r}")
        for name in ("position_lr_init", "position_lr_final", "feature_lr", "opacity_lr", "scaling_lr",
                     "rotation_lr", "densify_grad_threshold", "percent_dense", "min_extent"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.lambda_dssim <= 1.0 or self.lambda_depth < 0:
            raise ValueError("lambda_dssim must lie in [0, 1] and lambda_depth be >= 0")
        if self.densification_interval < 1 or self.opacity_reset_interval < 1:
            raise ValueError("densification_interval and opacity_reset_interval must be >= 1")
        return self


# ------------------------------------------------------------------------------------ initialisation
def voxel_downsample(points, colors, voxel: float):
    """Mean point and colour per ``voxel`` m cell (voxel <= 0: unchanged). (M,3) float64, (M,3) float32."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    C = np.asarray(colors, np.float32).reshape(-1, 3)
    if voxel <= 0 or len(P) == 0:
        return P, C
    keys = np.floor(P / voxel).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    Pm = np.zeros((len(cnt), 3))
    Cm = np.zeros((len(cnt), 3))
    np.add.at(Pm, inv, P)
    np.add.at(Cm, inv, C)
    return Pm / cnt[:, None], (Cm / cnt[:, None]).astype(np.float32)


def gaussians_from_points(points, colors, voxel: float = 0.02) -> dict:
    """3DGS ``create_from_pcd`` on the points (after :func:`voxel_downsample` at ``voxel`` m): host dict."""
    from scipy.spatial import cKDTree
    P, C = voxel_downsample(points, colors, voxel)
    if len(P) < 2:
        raise ValueError(f"gaussians_from_points: need at least 2 points, got {len(P)}")
    k = min(4, len(P))
    d, _ = cKDTree(P).query(P, k=k)
    dist2 = np.maximum(np.mean(d[:, 1:] ** 2, axis=1), 1e-7)
    n = len(P)
    return {"means": P.astype(np.float32),
            "log_scales": np.repeat(np.log(np.sqrt(dist2))[:, None], 3, axis=1).astype(np.float32),
            "quats": np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1)),
            "opacity_logits": np.full(n, np.log(0.1 / 0.9), np.float32),
            "colors": np.clip(C, 0.0, 1.0).astype(np.float32)}


def camera_extent(c2ws, min_extent: float = 0.1) -> float:
    """3DGS ``getNerfppNorm`` radius: 1.1 × max distance of the camera centres from their mean [m]."""
    centres = np.asarray(c2ws, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    if len(centres) == 0:
        return float(min_extent)
    r = 1.1 * float(np.max(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))
    return max(r, float(min_extent))


def position_lr(it: int, total: int, lr_init: float, lr_final: float) -> float:
    """Log-linear decay from lr_init (it = 0) to lr_final (it = total), as 3DGS ``get_expon_lr_func``."""
    t = float(np.clip(it / max(total, 1), 0.0, 1.0))
    return float(np.exp(np.log(lr_init) * (1.0 - t) + np.log(lr_final) * t))


# ------------------------------------------------------------------------------------ refinement
class _DeviceViews:
    """Training views on the device, uploaded on first use; kept while they take at most ``max_bytes``
    (the others are read again whenever drawn)."""

    def __init__(self, views, device, max_bytes: int):
        self.views, self.device, self.max_bytes = views, device, int(max_bytes)
        self.cache: dict = {}
        self.nbytes = 0

    def __getitem__(self, i):
        if i in self.cache:
            return self.cache[i]
        import warp as wp
        rgb, depth, c2w = self.views[i]
        if np.shape(rgb)[:2] != np.shape(depth) or np.shape(rgb)[2:] != (3,) or np.shape(c2w) != (4, 4):
            raise ValueError(f"view {i}: rgb {np.shape(rgb)}, depth {np.shape(depth)}, c2w {np.shape(c2w)} do "
                             "not fit (expected (H,W,3), (H,W), (4,4))")
        item = (wp.array(np.ascontiguousarray(rgb, np.float32), dtype=wp.vec3, device=self.device),
                wp.array(np.ascontiguousarray(depth, np.float32), dtype=float, device=self.device),
                np.asarray(c2w, np.float64), max(int((np.asarray(depth) > 0).sum()), 1))
        size = item[0].capacity + item[1].capacity
        if self.nbytes + size <= self.max_bytes:
            self.cache[i] = item
            self.nbytes += size
        return item


def _params_to_optimiser(g, cfg: RefineConfig, extent: float):
    from lsw.kernels import Adam
    return Adam([(g.means, cfg.position_lr_init * extent), (g.log_scales, cfg.scaling_lr),
                 (g.quats, cfg.rotation_lr), (g.opacity_logits, cfg.opacity_lr), (g.colors, C0 * cfg.feature_lr)],
                eps=1e-15)


def _replace(g, opt, host: dict, keep, device):
    """New device Gaussians from ``host``; the optimiser's groups follow with moments of rows ``keep``."""
    from lsw.eval.global_map import to_device
    new = to_device(host, device, requires_grad=True)
    for i, arr in enumerate(new.params()):
        opt.resize(i, arr, keep)
    return new


def refine_map(gaussians: dict, views, intrinsics, cfg: RefineConfig | None = None, device="cpu",
               progress: bool = False, callback=None, max_cache_bytes: int = 8 << 30,
               extent: float | None = None, losses: list | None = None) -> tuple[dict, dict]:
    """Optimise ``gaussians`` (host dict, world frame) on ``views``; returns (refined host dict, info).

    views: a sequence (``len``, indexing, may load lazily) of (rgb (H,W,3) float32 [0,1], depth (H,W) m
    (0 = invalid), c2w (4,4) world) — any uniform scaling of the ``intrinsics`` image
    (lsw.eval.global_map.camera_for_image); cfg: RefineConfig (default: 3DGS, 30000 iterations);
    progress: a progress display (lsw.io.console); callback(iteration, n_gaussians) after every iteration (it may raise, e.g.
    KeyboardInterrupt, which propagates); extent: scene extent [m] (None: :func:`camera_extent` of the
    views' poses, ``views.poses`` when the sequence has it); max_cache_bytes: device memory for the
    training images (8 GiB: 640×480 views take 4.9 MB each); losses: if a list, (iteration, loss) is
    appended every 100 iterations.
    info: iterations, seconds, gaussians_initial/final, extent, densify (list of per-step counts),
    peak_device_bytes (CUDA mempool high-water mark, None on the CPU).
    """
    import warp as wp
    from lsw.eval.densify import (StatsRenderer, ViewStats, densify_and_prune, reset_opacity)
    from lsw.eval.global_map import _check_gaussians, camera_for_image, to_device
    from lsw.kernels import l1_depth, l1_rgb, ssim_loss
    cfg = (cfg or RefineConfig()).validate()
    host = _check_gaussians(gaussians)
    n_views = len(views)
    if n_views == 0:
        raise ValueError("refine_map: no training views")
    if len(host["means"]) == 0:
        raise ValueError("refine_map: the initial map holds no Gaussians")
    dev = wp.get_device(device)
    if extent is None:      # a lazy view sequence with a ``poses`` attribute (PosedViews) is not loaded here
        poses = getattr(views, "poses", None)
        extent = camera_extent(poses if poses is not None else [views[i][2] for i in range(n_views)], cfg.min_extent)
    iters = int(cfg.iterations)
    rng = np.random.default_rng(cfg.seed)
    g = to_device(host, dev, requires_grad=True)
    opt = _params_to_optimiser(g, cfg, extent)
    stats = ViewStats(len(g), dev)
    renderer = StatsRenderer(dev, stats)
    dviews = _DeviceViews(views, dev, max_cache_bytes)
    loss = wp.zeros(1, dtype=float, device=dev, requires_grad=True)
    info = {"iterations": iters, "gaussians_initial": len(g), "extent": float(extent), "densify": []}
    if dev.is_cuda:
        wp.synchronize_device(dev)
    t0 = time.perf_counter()
    stack: list = []
    bar = None
    if progress:
        bar = console.progress(iters, desc="refine", unit="it")
    try:
        for it in range(1, iters + 1):
            opt.set_lr(0, position_lr(it, iters, cfg.position_lr_init * extent, cfg.position_lr_final * extent))
            if not stack:
                stack = list(rng.permutation(n_views))
            rgb_wp, depth_wp, c2w, n_valid = dviews[int(stack.pop())]
            h, w = depth_wp.shape
            cam = camera_for_image(intrinsics, w, h, c2w)
            renderer.stats = stats if it < cfg.densify_until else None
            loss.zero_()
            tape = wp.Tape()
            with tape:
                out = renderer(g, cam)
                l1_rgb(out.color, rgb_wp, loss, scale=(1.0 - cfg.lambda_dssim) / (3.0 * h * w))
                if cfg.lambda_dssim > 0:
                    ssim_loss(out.color, rgb_wp, loss, scale=cfg.lambda_dssim)
                if cfg.lambda_depth > 0:
                    l1_depth(out.depth, depth_wp, loss, scale=cfg.lambda_depth / n_valid)
            tape.backward(loss)
            opt.step()
            tape.zero()
            g.zero_grad()
            if it < cfg.densify_until:
                if it > cfg.densify_from and it % cfg.densification_interval == 0:
                    cur = g.numpy()
                    thr = cfg.densify_grad_threshold if len(g) < cfg.max_gaussians else np.inf
                    new, keep, counts = densify_and_prune(
                        cur, stats.mean_grad(), extent, grad_threshold=thr, percent_dense=cfg.percent_dense,
                        min_opacity=cfg.min_opacity, prune_big=it > cfg.opacity_reset_interval, rng=rng)
                    if len(new["means"]) == 0:
                        raise ValueError(f"refine_map: densification at iteration {it} pruned every Gaussian")
                    g = _replace(g, opt, new, keep, dev)
                    stats.resize(len(g))
                    info["densify"].append({"iteration": it, **counts})
                if it % cfg.opacity_reset_interval == 0:
                    g.opacity_logits.assign(reset_opacity(g.opacity_logits.numpy()))
                    opt.resize(3, g.opacity_logits, np.full(len(g), -1))    # zero opacity moments
            if it % 100 == 0 or it == iters:
                if losses is not None or bar is not None:
                    lv = float(loss.numpy()[0])
                    if losses is not None:
                        losses.append((it, lv))
                    if bar is not None:
                        bar.set_postfix({"loss": f"{lv:.4f}", "gaussians": len(g)})
            if bar is not None:
                bar.update(1)
            if callback is not None:
                callback(it, len(g))
    finally:
        if bar is not None:
            bar.close()
    if dev.is_cuda:
        wp.synchronize_device(dev)
    info["seconds"] = time.perf_counter() - t0
    res = g.numpy()
    info["gaussians_final"] = len(res["means"])
    info["peak_device_bytes"] = int(wp.get_mempool_used_mem_high(dev)) if dev.is_cuda else None
    return res, info

