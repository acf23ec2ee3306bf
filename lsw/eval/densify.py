"""Adaptive density control of 3D Gaussian Splatting (Kerbl et al. 2023, §5.2 and the reference code's
``densify_and_prune``) for the global-map refinement (lsw.eval.refine).

- :class:`ViewStats` accumulates, per Gaussian, the norm of the view-space positional gradient over the
  renders where the Gaussian is visible (``touched`` tiles > 0, the reference's ``radii > 0``) and the
  largest screen radius seen. The gradient is the reference's ``viewspace_point_tensor.grad[:, :2]``:
  dL/d(mean in NDC) = dL/d(mean in pixels) · (W/2, H/2).
- :class:`StatsRenderer` is the lsw rasterizer (lsw.kernels.rasterize.Renderer) with one extra kernel in
  its backward pass: right before the projection adjoint consumes the per-Gaussian pixel-mean adjoint
  ``dL/d(mean_x, mean_y)`` it adds that adjoint's NDC norm into a ViewStats.
- :func:`densify_and_prune` (host, NumPy) clones small Gaussians with a large mean gradient
  (max scale ≤ percent_dense · extent), splits large ones into 2 samples drawn from the Gaussian with
  scales / 1.6, then prunes those with opacity < min_opacity and (when ``prune_big``) those larger than
  0.1 · extent in world space. As in the reference code, the screen-size test of the prune step sees
  the radii just reset by the densification, so only the world-space size test acts.
- :func:`reset_opacity`: opacity ← min(opacity, 0.01).

Host dicts have the keys of ``lsw.kernels.Gaussians.numpy()``: means (N,3) m, log_scales (N,3),
quats (N,4) wxyz, opacity_logits (N,), colors (N,3).
"""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.kernels.rasterize import Renderer

wp.set_module_options({"enable_backward": False})

GAUSSIAN_KEYS = ("means", "log_scales", "quats", "opacity_logits", "colors")


@wp.kernel
def _accumulate_view_stats(g_pix: wp.array(dtype=wp.vec4), pix: wp.array(dtype=wp.vec4),
                           touched: wp.array(dtype=int), half_w: float, half_h: float,
                           grad_accum: wp.array(dtype=float), denom: wp.array(dtype=float),
                           max_radii: wp.array(dtype=float)):
    i = wp.tid()
    if touched[i] > 0:
        gp = g_pix[i]
        gx = gp[0] * half_w
        gy = gp[1] * half_h
        grad_accum[i] = grad_accum[i] + wp.sqrt(gx * gx + gy * gy)
        denom[i] = denom[i] + 1.0
        max_radii[i] = wp.max(max_radii[i], pix[i][2])


class ViewStats:
    """Device accumulators for N Gaussians: grad_accum (sum of NDC gradient norms), denom (number of
    renders where the Gaussian was visible), max_radii (px)."""

    def __init__(self, n: int, device):
        self.device = wp.get_device(device)
        self.resize(n)

    def resize(self, n: int) -> None:
        """Zeroed accumulators for ``n`` Gaussians (after densification the reference resets them all)."""
        self.n = int(n)
        self.grad_accum = wp.zeros(max(self.n, 1), dtype=float, device=self.device)
        self.denom = wp.zeros(max(self.n, 1), dtype=float, device=self.device)
        self.max_radii = wp.zeros(max(self.n, 1), dtype=float, device=self.device)

    def accumulate(self, g_pix, pix, touched, n: int, width: int, height: int) -> None:
        if n != self.n:
            raise ValueError(f"ViewStats: sized for {self.n} Gaussians, the render had {n}")
        if n:
            wp.launch(_accumulate_view_stats, dim=n,
                      inputs=[g_pix, pix, touched, 0.5 * float(width), 0.5 * float(height), self.grad_accum,
                              self.denom, self.max_radii], device=self.device, record_tape=False)

    def mean_grad(self) -> np.ndarray:
        """(N,) host: accumulated gradient norm / visible count (0 where never visible)."""
        acc = self.grad_accum.numpy()[:self.n]
        den = self.denom.numpy()[:self.n]
        return np.where(den > 0, acc / np.maximum(den, 1.0), 0.0).astype(np.float32)

    def radii(self) -> np.ndarray:
        return self.max_radii.numpy()[:self.n].copy()


class StatsRenderer(Renderer):
    """lsw Renderer whose backward pass also feeds ``self.stats`` (a ViewStats, or None to skip): see the
    module doc. Record at most one render per tape (as Renderer)."""

    def __init__(self, device, stats: ViewStats | None = None):
        super().__init__(device)
        self.stats = stats
        project_adjoint = self._launch_project_adj

        def with_stats(dim, args):
            # the pixel-mean adjoints of this render are complete here (the composite adjoint has run)
            if self.stats is not None:
                h, w = self._hw
                self.stats.accumulate(self._g_pix, self._pix, self._touched, int(dim), w, h)
            project_adjoint(dim, args)

        self._launch_project_adj = with_stats


# ------------------------------------------------------------------------------------- host side
def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def _logit(p):
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1.0 - 1e-7)
    return np.log(p / (1.0 - p))


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(N,4) wxyz (normalised here) -> (N,3,3)."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)


def densify_and_prune(g: dict, mean_grad: np.ndarray, extent: float, *, grad_threshold: float = 2e-4,
                      percent_dense: float = 0.01, min_opacity: float = 0.005, prune_big: bool = False,
                      split_n: int = 2, rng=None) -> tuple[dict, np.ndarray, dict]:
    """One densification step of the reference 3DGS (clone, split, prune) on a host dict.

    mean_grad: (N,) mean NDC positional-gradient norm (ViewStats.mean_grad); extent: scene extent [m];
    prune_big: also prune Gaussians with max scale > 0.1 · extent (the reference does after the first
    opacity reset). Returns (new dict, parent (M,) int64: the old row each new row continues — its Adam
    moments are kept — or −1 for a clone / split sample (zero moments, as the reference), counts dict).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(g["means"])
    grads = np.nan_to_num(np.asarray(mean_grad, np.float64).reshape(-1))
    if grads.shape != (n,):
        raise ValueError(f"mean_grad: expected {n} values, got {grads.shape}")
    if not extent > 0:
        raise ValueError(f"extent: must be > 0, got {extent}")
    max_scale = np.exp(np.asarray(g["log_scales"], np.float64)).max(axis=1) if n else np.zeros(0)
    big_grad = grads >= grad_threshold
    clone = big_grad & (max_scale <= percent_dense * extent)
    split = big_grad & (max_scale > percent_dense * extent)
    # clones are appended with the parent's parameters (the split test below sees them with zero gradient)
    parts = {k: [np.asarray(g[k])] for k in GAUSSIAN_KEYS}
    parent = [np.arange(n, dtype=np.int64)]
    for k in GAUSSIAN_KEYS:
        parts[k].append(np.asarray(g[k])[clone])
    parent.append(np.full(int(clone.sum()), -1, np.int64))
    # split: split_n samples per selected Gaussian, from N(0, scale) in its frame; scales / (0.8 split_n)
    idx = np.repeat(np.flatnonzero(split), split_n)
    if len(idx):
        scales = np.exp(np.asarray(g["log_scales"], np.float64)[idx])
        samples = rng.normal(size=scales.shape) * scales
        R = quat_to_rotmat(np.asarray(g["quats"])[idx])
        parts["means"].append((np.einsum("nij,nj->ni", R, samples) + np.asarray(g["means"], np.float64)[idx])
                              .astype(np.float32))
        parts["log_scales"].append(np.log(scales / (0.8 * split_n)).astype(np.float32))
        for k in ("quats", "opacity_logits", "colors"):
            parts[k].append(np.asarray(g[k])[idx])
    parent.append(np.full(len(idx), -1, np.int64))
    out = {k: np.ascontiguousarray(np.concatenate(v).astype(np.float32)) for k, v in parts.items()}
    parent = np.concatenate(parent)
    drop = np.zeros(len(parent), bool)
    drop[:n] = split                                   # the split originals go
    drop |= _sigmoid(out["opacity_logits"]) < min_opacity
    if prune_big:
        drop |= np.exp(out["log_scales"].astype(np.float64)).max(axis=1) > 0.1 * extent
    keep = ~drop
    counts = {"cloned": int(clone.sum()), "split": int(split.sum()),
              "pruned": int(drop.sum() - split.sum()), "before": n, "after": int(keep.sum())}
    return {k: np.ascontiguousarray(v[keep]) for k, v in out.items()}, parent[keep], counts


def prune(g: dict, min_opacity: float) -> tuple[dict, np.ndarray]:
    """Drop Gaussians with opacity < min_opacity; returns (dict, kept old row indices)."""
    keep = np.flatnonzero(_sigmoid(g["opacity_logits"]) >= min_opacity)
    return {k: np.ascontiguousarray(np.asarray(g[k])[keep]) for k in GAUSSIAN_KEYS}, keep


def reset_opacity(opacity_logits: np.ndarray, ceiling: float = 0.01) -> np.ndarray:
    """Opacity logits with opacity ← min(opacity, ceiling) (the reference's periodic reset)."""
    o = np.asarray(opacity_logits, np.float64)
    return np.minimum(o, _logit(ceiling)).astype(np.float32)
