"""3DGS registration as keyframe localisation (LoopSplat §3.2, supplementary "3DGS Registration").

For a loop between submaps P and Q (each in its own submap-local frame, see lsw.slam.submap):

1. ``select_keyframe_pairs``: the top-k (k = 2) keyframe pairs by descriptor cosine similarity
   (distinct keyframes first; nearest poses when a submap has no descriptors).
2. ``localize_keyframes``: each selected keyframe of P is localised in Q — Q's Gaussians, fixed, are
   rendered at the keyframe's pose (T_cw' = se3_exp(δ)·T_cw) and δ plus a per-view exposure
   (out = exp(a)⊙colour + b, lsw.kernels.exposure) are fitted to the keyframe's colour and depth —
   and each selected keyframe of Q is localised in P. ``method="gauss_newton"`` (default,
   lsw.slam.loop.registration.gauss_newton): Levenberg–Marquardt on the dense-alignment normal equations of the
   render, coarse to fine, with a Huber cost close to the L1 loss (3× faster than Adam on an H100
   and as accurate on the benchmarks: README "Registration benchmark"). ``method="adam"``
   (lsw.slam.loop.registration.adam): the paper's Adam on L1 colour + L1 depth through the rasteriser's
   adjoint. Both report ε, the weight-normalised L1 loss at the final pose.
3. ``fuse_estimates``: T_P→Q from each view (T_i^q · T_i⁻¹, or the inverse for a Q→P view), rotation
   by weighted chordal L2 averaging (weights 1/ε), translation by the weighted mean.
4. ``information_matrix``: Σ GᵀG over Gaussian-centre correspondences (Open3D's
   get_information_matrix_from_point_clouds in translation-first order).

Frames: ``T_PQ`` maps P-local coordinates to Q-local coordinates (x_Q = T_PQ x_P). With submap
corrections as PGO nodes (world ← local), a consistent correction pair satisfies T_c^Q T_PQ = T_c^P,
so the pose-graph loop edge is ``Edge(i=Q.id, j=P.id, T_ij=T_PQ, information=result.information)``
(lsw.slam.pgo.solver: Z ≈ T_i⁻¹ T_j, residual a right perturbation of Z in node j's frame, so the
information is computed with P's points in P's frame, ``frame="P"``).
"""
from __future__ import annotations

import logging
import time
import types
from dataclasses import dataclass, field

import numpy as np

from lsw.config import RegistrationConfig
from lsw.geometry import invert_pose, rotation_angle_deg, scale_pinhole

log = logging.getLogger(__name__)


@dataclass
class RegistrationResult:
    """T_PQ (4,4) float64: P-local → Q-local; information (6,6) translation-first, for
    Edge(i=Q, j=P, T_PQ) (P's centres in P's frame); residual: harmonic mean of the fused views' ε
    (= the 1/ε-weighted mean). The fused views are those with ε ≤ max_residual when both directions
    have one, else all finite ones. success: finite, a view with ε ≤ max_residual in each direction
    (P→Q and Q→P), enough correspondences, fused views consistent (spread); n_correspondences:
    centre correspondences within correspondence_distance (of the subsample when subsampled);
    pairs: [(keyframe index in P, keyframe index in Q, score)];
    estimates: per view dict(direction 'PQ'|'QP', keyframe, T_PQ, residual, iterations, exposure);
    spread_deg / spread_m: largest deviation of a fused estimate from the result; seconds: wall time;
    message: why success is False ("" when it is True)."""
    T_PQ: np.ndarray
    information: np.ndarray
    residual: float
    success: bool
    n_correspondences: int
    pairs: list
    estimates: list = field(default_factory=list)
    spread_deg: float = float("nan")
    spread_m: float = float("nan")
    seconds: float = 0.0
    message: str = ""


# the Adam path's plateau schedule, the view and residual both methods share, and the pure NumPy parts
# (pair selection, fusion, information), re-exported as part of this module's API
from lsw.slam.loop.registration.adam import plateau_update  # noqa: E402,F401
from lsw.slam.loop.registration.common import LocalizationView, render_residual  # noqa: E402,F401
from lsw.slam.loop.registration.fusion import (  # noqa: E402,F401
    fuse_estimates, information_matrix, select_keyframe_pairs)


def _scaled_intrinsics(intrinsics, height: int, width: int):
    """(fx, fy, cx, cy) for an image of (height, width) box-filtered from intrinsics' size
    (pixel centres at integer coordinates: c' = (c + 0.5)·s − 0.5)."""
    sx = width / float(intrinsics.width)
    sy = height / float(intrinsics.height)
    if abs(sx - sy) > 0.02 * max(sx, sy):
        raise ValueError(f"registration: keyframe image {width}x{height} is not a uniform scaling of "
                         f"the intrinsics' {intrinsics.width}x{intrinsics.height}")
    return scale_pinhole(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width,
                         intrinsics.height, (sx, sy))[:4]


# ------------------------------------------------------------------------------ localisation
def _kernel(name: str):
    """lsw.kernels.<name> (a function/class; robust to a submodule of the same name shadowing it)."""
    import lsw.kernels as K  # noqa: PLC0415

    obj = getattr(K, name)
    return getattr(obj, name) if isinstance(obj, types.ModuleType) else obj


def localize_keyframes(views, cfg: RegistrationConfig, device=None) -> list:
    """Localise several keyframes in lock step; returns [(c2w (4,4) float64, ε, iterations,
    exposure (6,) = (a_rgb, b_rgb): rendered colour exp(a)·c + b matches the keyframe)] per view.

    ε is the weight-normalised L1 loss at the returned pose (``render_residual``). A view with no valid
    depth, too little coverage, or whose loss never became finite, has ε = inf (and c2w_init).

    ``cfg.method``: "gauss_newton" (lsw.slam.loop.registration.gauss_newton) or "adam"
    (lsw.slam.loop.registration.adam).
    ``cfg.mode`` for both: "eager" (default-mode renders, one host read each), "capacity" (fixed-capacity
    renders, no host read of their own), "graph" ("capacity" captured as CUDA graphs, on one stream per
    view with ``cfg.streams``) or "auto" (graph on CUDA, eager on the CPU)."""
    if cfg.method not in ("gauss_newton", "adam"):
        raise ValueError(f"registration: method must be 'gauss_newton' or 'adam', got {cfg.method!r}")
    if cfg.mode not in ("auto", "eager", "capacity", "graph"):
        raise ValueError(f"registration: mode must be 'auto', 'eager', 'capacity' or 'graph', got {cfg.mode!r}")
    if cfg.method == "gauss_newton":
        from lsw.slam.loop.registration.gauss_newton import localize_views_gn  # noqa: PLC0415
        return localize_views_gn(views, cfg, device)
    from lsw.slam.loop.registration.adam import localize_views_adam  # noqa: PLC0415
    return localize_views_adam(views, cfg, device)


def localize_keyframe(gaussians, intrinsics, rgb, depth, c2w_init, cfg: RegistrationConfig,
                      device=None) -> tuple[np.ndarray, float]:
    """Localise one RGB-D keyframe in fixed Gaussians (lsw.kernels.Gaussians, or a host dict).

    intrinsics: lsw.io.types.Intrinsics (scaled here to the image size); rgb (H,W,3) float32 in [0,1];
    depth (H,W) float32 m (0 = invalid); c2w_init (4,4) in the Gaussians' frame.
    Returns (c2w (4,4) float64, ε: weight-normalised loss at c2w, inf on failure)."""
    g = _to_device_gaussians(gaussians, device)
    rgb, depth = _downscale(rgb, depth, _downscale_factor(cfg, np.asarray(rgb).shape[1]))
    view = LocalizationView(g, _scaled_intrinsics(intrinsics, *depth.shape), rgb, depth,
                            np.asarray(c2w_init, dtype=np.float64))
    c2w, eps, _, _ = localize_keyframes([view], cfg, device=g.device)[0]
    return c2w, eps


def _to_device_gaussians(g, device):
    Gaussians = _kernel("Gaussians")
    if isinstance(g, dict):
        import warp as wp  # noqa: PLC0415
        d = wp.get_device(device)
        return Gaussians.from_numpy(g["means"], g["log_scales"], g["quats"], g["opacity_logits"],
                                    g["colors"], device=d, requires_grad=False)
    return g


def _downscale_factor(cfg: RegistrationConfig, width: int) -> int:
    """cfg.image_downscale, or for 0 (auto) the smallest factor giving a width <= cfg.max_image_width."""
    f = int(cfg.image_downscale)
    if f < 0:
        raise ValueError(f"registration: image_downscale must be >= 0 (0 = auto), got {f}")
    if f == 0:
        f = max(1, -(-int(width) // max(int(cfg.max_image_width), 1)))
    return f


def _downscale(rgb, depth, factor: int):
    rgb = np.asarray(rgb, dtype=np.float32)
    depth = np.asarray(depth, dtype=np.float32)
    factor = int(factor)
    if factor < 1:
        raise ValueError(f"registration: image_downscale must be >= 1, got {factor}")
    if factor > 1:
        from lsw.slam.submap import downscale_depth, downscale_rgb  # noqa: PLC0415
        rgb, depth = downscale_rgb(rgb, factor), downscale_depth(depth, factor)
    return rgb, depth


# ------------------------------------------------------------------------------ submap registration
def register_submaps(P, Q, intrinsics, cfg: RegistrationConfig | None = None, device=None,
                     T_PQ_init=None) -> RegistrationResult:
    """Register submap P to submap Q (lsw.slam.submap.Submap, finished or active).

    intrinsics: the tracked camera's Intrinsics (scaled to the stored keyframe image size here).
    T_PQ_init: initial P-local → Q-local transform; default T_correction_Q⁻¹ · T_correction_P
    (identity while both submaps are uncorrected, i.e. in one drifted world frame).
    Returns a RegistrationResult; see its docstring (and the module's for the frame conventions)."""
    import warp as wp  # noqa: PLC0415

    cfg = cfg or RegistrationConfig()
    t0 = time.perf_counter()
    dev = wp.get_device(device)
    if T_PQ_init is None:
        T_PQ_init = invert_pose(np.asarray(Q.T_correction)) @ np.asarray(P.T_correction)
    T_PQ_init = np.asarray(T_PQ_init, dtype=np.float64)
    kfP, kfQ = np.asarray(P.keyframe_c2w).reshape(-1, 4, 4), np.asarray(Q.keyframe_c2w).reshape(-1, 4, 4)
    for S, kf, name in ((P, kfP, "P"), (Q, kfQ, "Q")):
        if len(kf) == 0 or len(S.keyframe_rgb) != len(kf) or len(S.keyframe_depth) != len(kf):
            raise ValueError(f"register_submaps: submap {name} (id {S.id}) has {len(kf)} keyframe poses, "
                             f"{len(S.keyframe_rgb)} rgb, {len(S.keyframe_depth)} depth images")
    kfP_in_Q = np.einsum("ij,njk->nik", T_PQ_init, kfP)
    pairs = select_keyframe_pairs(P.descriptors, Q.descriptors, kfP_in_Q, kfQ, cfg.top_k,
                                  cfg.pose_rotation_weight)
    hostP, hostQ = P.host_gaussians(), Q.host_gaussians()
    full = {}

    def gaussians_for(S, host, name):
        """The device Gaussians of submap S (uploaded once per registration; reused when resident)."""
        if name not in full:
            on_dev = not isinstance(S.gaussians, dict) and S.gaussians is not None and S.gaussians.device == dev
            full[name] = _to_device_gaussians(S.gaussians if on_dev else host, dev)
        return full[name]

    views, meta = [], []
    T_QP_init = invert_pose(T_PQ_init)
    for direction, S, T_init, kfs, idx, target, host_t, name in (
            ("PQ", P, T_PQ_init, kfP, sorted({p[0] for p in pairs}), Q, hostQ, "Q"),   # P's keyframes in Q
            ("QP", Q, T_QP_init, kfQ, sorted({p[1] for p in pairs}), P, hostP, "P")):  # Q's keyframes in P
        for a in idx:
            factor = _downscale_factor(cfg, np.asarray(S.keyframe_rgb[a]).shape[1])
            rgb, depth = S.keyframe_images(a, factor)
            pinhole = _scaled_intrinsics(intrinsics, *depth.shape)
            c2w0 = T_init @ kfs[a]
            levels = None
            if cfg.method == "gauss_newton":
                from lsw.slam.align import pyramid_factors  # noqa: PLC0415
                levels = {f: S.keyframe_images(a, factor * f)
                          for f in pyramid_factors(depth.shape[1], cfg.gn_levels, cfg.gn_min_width) if f > 1}
            views.append(LocalizationView(gaussians_for(target, host_t, name), pinhole, rgb, depth, c2w0,
                                          levels))
            meta.append((direction, a, kfs[a]))
    located = localize_keyframes(views, cfg, device=dev)

    estimates, Ts, eps, dirs = [], [], [], []
    for (direction, kf, c2w_own), (c2w_loc, e, iters, expo) in zip(meta, located):
        T = c2w_loc @ invert_pose(c2w_own)       # T_PQ (direction PQ) or T_QP (direction QP)
        T_pq = T if direction == "PQ" else invert_pose(T)
        estimates.append(dict(direction=direction, keyframe=kf, T_PQ=T_pq, residual=e, iterations=iters,
                              exposure=expo))
        Ts.append(T)
        eps.append(e)
        dirs.append(direction)
    eps = np.asarray(eps)
    dirs_arr = np.asarray(dirs)
    finite = np.isfinite(eps) & (eps > 0)
    fits = finite & (eps <= cfg.max_residual)
    reasons = []
    both = all(np.any(fits & (dirs_arr == d)) for d in ("PQ", "QP"))
    if both:
        used = fits                    # fuse the views that fit, in both directions
    else:
        used = finite
        for d, what in (("PQ", "P's keyframes in Q"), ("QP", "Q's keyframes in P")):
            m = finite & (dirs_arr == d)
            if not np.any(fits & (dirs_arr == d)):
                best = f"{eps[m].min():.4f}" if m.any() else "inf"
                reasons.append(f"no fit of {what} (best residual {best} > {cfg.max_residual})")
    nan6 = np.full((6, 6), np.nan)
    if not used.any():
        return RegistrationResult(np.full((4, 4), np.nan), nan6, float("inf"), False, 0, pairs,
                                  estimates, seconds=time.perf_counter() - t0,
                                  message="no keyframe localisation converged")
    T_PQ = fuse_estimates(np.stack(Ts), np.where(used, eps, np.inf), dirs)
    residual = float(used.sum() / np.sum(1.0 / eps[used]))
    spread_deg = max(rotation_angle_deg(T_PQ[:3, :3].T @ est["T_PQ"][:3, :3])
                     for est, u in zip(estimates, used) if u)
    spread_m = max(float(np.linalg.norm(T_PQ[:3, 3] - est["T_PQ"][:3, 3]))
                   for est, u in zip(estimates, used) if u)
    info, n_corr = information_matrix(hostP["means"], hostQ["means"], T_PQ, cfg.correspondence_distance,
                                      frame="P", max_points=cfg.information_max_points,
                                      tree_Q=Q.centre_tree())
    if not np.all(np.isfinite(T_PQ)):
        reasons.append("non-finite transform")
    if n_corr < cfg.min_correspondences:
        reasons.append(f"{n_corr} correspondences < {cfg.min_correspondences}")
    if spread_deg > cfg.max_spread_deg or spread_m > cfg.max_spread_m:
        reasons.append(f"estimates disagree ({spread_deg:.2f} deg, {spread_m:.3f} m)")
    success = not reasons
    seconds = time.perf_counter() - t0
    log.debug("registration %s->%s: success=%s residual=%.4f corr=%d spread=%.2fdeg/%.3fm %.3fs %s",
              P.id, Q.id, success, residual, n_corr, spread_deg, spread_m, seconds, "; ".join(reasons))
    return RegistrationResult(T_PQ, info, residual, success, n_corr, pairs, estimates, spread_deg,
                              spread_m, seconds, "; ".join(reasons))
