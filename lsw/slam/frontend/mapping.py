"""Keyframe mapping (LoopSplat §3.1 "Submap Expansion" / "Submap Update", Gaussian-SLAM).

Expansion: back-project the keyframe's RGB-D; candidates are valid-depth pixels where the rendered
alpha < α_thre or the depth error > ``depth_error_factor`` × median; sample M_k of them uniformly,
drop those within ρ of an existing mean (scipy cKDTree); initial scale = mean distance to the 3
nearest means of the submap (clamped), identity rotation, opacity ``opacity_init``, pixel colour.

Update: optimise all Gaussians of the submap for ``iterations`` over its keyframes, the first
``newest_fraction`` of them on the newest keyframe and the rest on keyframes drawn uniformly;
L = λcolor((1−λssim)·L1 + λssim·(1−SSIM)) + λdepth·L1_depth + λreg·iso-reg (L1 terms are means, as
in Gaussian-SLAM). A fresh Adam (Gaussian-SLAM's per-group learning rates) per keyframe; no
densification; after the update, Gaussians with opacity < o_thre are pruned.

Execution: every update iteration is ``lsw.slam.frontend.mapping_step.MappingStep.iteration`` (keyframes in device
stacks, selected by an on-device schedule), run eagerly or replayed from a CUDA graph — see ``Mapper``.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp
from scipy.spatial import cKDTree

from lsw.geometry import invert_pose

log = logging.getLogger(__name__)


def backproject(depth: np.ndarray, intr, c2w: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World points (N,3) float64 of flat pixel indices ``pixels`` of ``depth`` (H,W) m."""
    w = depth.shape[1]
    v, u = np.divmod(pixels, w)
    z = depth.reshape(-1)[pixels].astype(np.float64)
    x = (u + 0.0 - intr.cx) / intr.fx * z
    y = (v + 0.0 - intr.cy) / intr.fy * z
    pts = np.stack([x, y, z], axis=1)
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


def expansion_candidates(depth: np.ndarray, rendered_alpha: np.ndarray | None,
                         rendered_depth: np.ndarray | None, alpha_thre: float, depth_factor: float) -> np.ndarray:
    """Flat indices of valid-depth pixels with alpha < alpha_thre or depth error > factor × median.
    ``rendered_alpha`` None (empty submap): every valid pixel. ``rendered_depth`` is the accumulated
    render depth Σ T_i α_i z_i."""
    valid = (depth > 0).reshape(-1)
    if rendered_alpha is None:
        return np.flatnonzero(valid)
    a = rendered_alpha.reshape(-1)
    err = np.abs(rendered_depth.reshape(-1) - depth.reshape(-1))
    med = float(np.median(err[valid])) if valid.any() else 0.0
    cand = valid & ((a < alpha_thre) | (err > depth_factor * max(med, 1e-6)))
    return np.flatnonzero(cand)


def sample_new_gaussians(rgb, depth, intr, c2w, existing_means: np.ndarray, candidates: np.ndarray,
                         n_samples: int, cfg, rng: np.random.Generator) -> dict:
    """New Gaussians (host dict, keys of Gaussians.numpy()) from ``candidates`` pixels: at most
    ``n_samples`` (−1 = all) sampled uniformly, none within ``cfg.min_distance`` of ``existing_means``."""
    if n_samples >= 0 and candidates.size > n_samples:
        candidates = rng.choice(candidates, size=n_samples, replace=False)
    pts = backproject(depth, intr, c2w, candidates)
    cols = rgb.reshape(-1, 3)[candidates].astype(np.float32)
    if existing_means.shape[0] > 0 and pts.shape[0] > 0:
        d, _ = cKDTree(existing_means).query(pts, k=1, distance_upper_bound=cfg.min_distance)
        keep = ~(d < cfg.min_distance)
        pts, cols = pts[keep], cols[keep]
    n = pts.shape[0]
    allp = np.concatenate([existing_means.astype(np.float64), pts]) if existing_means.shape[0] else pts
    if n == 0:
        scales = np.zeros((0,), np.float64)
    elif allp.shape[0] < 2:
        scales = np.full(n, cfg.max_scale)
    else:
        k = min(4, allp.shape[0])
        d, _ = cKDTree(allp).query(pts, k=k)
        d = np.asarray(d).reshape(n, k)[:, 1:]          # drop the point itself
        scales = np.sqrt(np.mean(d ** 2, axis=1))
    scales = np.clip(scales, cfg.min_scale, cfg.max_scale)
    logit = math.log(cfg.opacity_init / (1.0 - cfg.opacity_init))
    return {
        "means": pts.astype(np.float32),
        "log_scales": np.repeat(np.log(scales)[:, None], 3, axis=1).astype(np.float32),
        "quats": np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1)),
        "opacity_logits": np.full(n, logit, np.float32),
        "colors": np.clip(cols, 0.0, 1.0),
    }


def _concat(a: dict, b: dict) -> dict:
    return {k: np.concatenate([a[k], b[k]]) for k in a}


def _select(a: dict, keep: np.ndarray) -> dict:
    return {k: np.ascontiguousarray(v[keep]) for k, v in a.items()}


def _camera(intr, c2w):
    from lsw.kernels import Camera
    return Camera(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, invert_pose(c2w))


class Mapper:
    """Expand and optimise the active submap at keyframes. ``cfg`` is a ``MappingConfig``.

    ``mode`` (default "graph" on CUDA when ``mapping.cuda_graph`` is on, else "eager"; "graph" on the CPU
    only when asked for, with Warp's APIC capture): all modes run the
    same iteration (``lsw.slam.frontend.mapping_step``). "capacity" uses a fixed-capacity ``Renderer`` (1.5 × the
    largest intersection count seen in this submap, rounded up) and reads the status every ``CHECK_EVERY``
    iterations: on overflow the rest of the update runs eagerly and the capacity grows (the iterations since
    the last check ran with an incomplete intersection list; logged). "graph" = "capacity" with iterations
    1.. replayed from one CUDA graph captured per update (iteration 0 runs eagerly and warms up); a failed
    capture logs a warning and the mapper stays eager for the run."""

    CHECK_EVERY = 25

    def __init__(self, cfg, intrinsics, device="cpu", seed: int = 0, mode: str | None = None):
        self.cfg = cfg
        self.intr = intrinsics
        self.device = device
        self.rng = np.random.default_rng(seed)
        dev = wp.get_device(device)
        if mode is None:
            mode = "graph" if (dev.is_cuda and getattr(cfg, "cuda_graph", False)) else "eager"
        if mode not in ("eager", "capacity", "graph"):   # "graph" on CPU: Warp's APIC capture (tests)
            raise ValueError(f"Mapper mode: expected 'eager', 'capacity' or 'graph', got {mode!r}")
        self.mode = mode
        self._renderer = None  # default-mode lsw.kernels.Renderer (buffers reused)
        self._fixed = None     # fixed-capacity Renderer ("capacity" / "graph")
        self._step = None      # lsw.slam.frontend.mapping_step.MappingStep (keyframe stacks, fixed buffers)
        self._max_count = 0    # largest intersection count seen in the active submap
        self.n_captures = 0
        self.n_overflows = 0

    def __getstate__(self):
        """Pickling (checkpoints): device caches are dropped and rebuilt lazily."""
        state = dict(self.__dict__)
        state.update(_renderer=None, _fixed=None, _step=None)
        return state

    def _render(self, gaussians, camera):
        return self._eager_renderer()(gaussians, camera)

    def _eager_renderer(self):
        if self._renderer is None:
            from lsw.kernels import Renderer
            self._renderer = Renderer(self.device)
        return self._renderer

    def reset_cache(self):
        """Drop device copies of keyframe images (call when a submap is finished)."""
        if self._step is not None:
            self._step.reset()
        self._max_count = 0

    def expand(self, submap, rgb, depth, c2w, first: bool) -> dict:
        """Host dict of the expanded Gaussians of ``submap`` (existing + new) for keyframe (rgb, depth, c2w)."""
        render = self._render
        host = submap.host_gaussians()
        if len(host["means"]) == 0:
            cand = expansion_candidates(depth, None, None, 0, 0)
        else:
            out = render(submap.gaussians, _camera(self.intr, c2w))
            cand = expansion_candidates(depth, out.alpha.numpy(), out.depth.numpy(),
                                        self.cfg.alpha_threshold, self.cfg.depth_error_factor)
        n = self.cfg.new_submap_samples if first else self.cfg.samples_per_keyframe
        new = sample_new_gaussians(rgb, depth, self.intr, c2w, host["means"], cand, n, self.cfg, self.rng)
        return _concat(host, new) if len(host["means"]) else new

    def add_keyframe(self, submap, frame_id: int, rgb, depth, c2w) -> dict:
        """Register the keyframe in ``submap``, expand, optimise, prune. Returns stats."""
        from lsw.kernels import Gaussians
        first = len(submap.keyframe_ids) == 0
        submap.add_keyframe(frame_id, c2w, rgb, depth)
        params = self.expand(submap, rgb, depth, c2w, first)
        n_before = len(submap)
        if params["means"].shape[0] == 0:
            return {"added": 0, "pruned": 0, "gaussians": 0, "loss": float("nan")}
        g = Gaussians.from_numpy(params["means"], params["log_scales"], params["quats"],
                                 params["opacity_logits"], params["colors"], device=self.device, requires_grad=True)
        iters = self.cfg.new_submap_iterations if first else self.cfg.iterations
        last_loss = self.optimise(g, submap, iters)
        out = g.numpy()
        opacity = 1.0 / (1.0 + np.exp(-out["opacity_logits"]))
        keep = opacity >= self.cfg.prune_opacity
        pruned = int((~keep).sum())
        if pruned:
            out = _select(out, keep)
            g = Gaussians.from_numpy(out["means"], out["log_scales"], out["quats"], out["opacity_logits"],
                                     out["colors"], device=self.device, requires_grad=True)
        submap.gaussians = g
        return {"added": int(params["means"].shape[0] - n_before), "pruned": pruned,
                "gaussians": int(out["means"].shape[0]), "loss": last_loss}

    def optimise(self, g, submap, iterations: int) -> float:
        """Adam over all Gaussian parameters of ``g`` against the submap's keyframes. Returns the loss
        of the last iteration (one host read)."""
        from lsw.kernels import Adam
        cfg = self.cfg
        if iterations <= 0:
            return float("nan")
        opt = Adam([(g.means, cfg.lr_means), (g.log_scales, cfg.lr_log_scales), (g.quats, cfg.lr_quats),
                    (g.opacity_logits, cfg.lr_opacity), (g.colors, cfg.lr_colors)])
        n_kf = len(submap.keyframe_ids)
        n_newest = int(math.ceil(cfg.newest_fraction * iterations))
        schedule = [n_kf - 1 if (it < n_newest or n_kf == 1) else int(self.rng.integers(n_kf))
                    for it in range(iterations)]
        if self._step is None:
            from lsw.slam.frontend.mapping_step import MappingStep
            self._step = MappingStep(cfg, self.intr, self.device)
        step = self._step
        step.load(submap, schedule, iterations)
        it = 0
        if self.mode != "eager":
            it = self._run_fixed_capacity(step, g, opt, submap, iterations)
        eager = self._eager_renderer()
        for _ in range(it, iterations):
            step.iteration(eager, g, opt)
        if it < iterations:
            self._max_count = max(self._max_count, int(step.read_status()[0].max()))
        return float(step.loss.numpy()[0])

    def _run_fixed_capacity(self, step, g, opt, submap, iterations: int) -> int:
        """Iterations with the fixed-capacity renderer (iteration 0 eager-launched, the rest replayed from a
        CUDA graph in "graph" mode), status read every CHECK_EVERY. Returns the number of iterations done
        (< iterations: overflow or failed capture; the caller runs the rest eagerly)."""
        from lsw.kernels import Renderer
        from lsw.kernels.project import STATUS_COUNT
        if self._max_count == 0:   # a render from the newest keyframe measures the count
            out = self._eager_renderer()(g, _camera(self.intr, submap.keyframe_c2w[-1]))
            self._max_count = out.n_intersections
        need = self._max_count
        if self._fixed is None or self._fixed.capacity < 1.2 * need or self._fixed.capacity > 4 * need + 65536:
            self._fixed = Renderer(self.device, capacity=int(math.ceil(1.5 * max(need, 1) / 16384.0)) * 16384)
        r = self._fixed
        step.iteration(r, g, opt)          # iteration 0 (also the warm-up before a capture)
        done = 1
        graph = None
        if self.mode == "graph" and iterations > 1:
            try:
                wp.synchronize_device(self.device)
                with wp.ScopedCapture(self.device, force_module_load=False) as cap:
                    step.iteration(r, g, opt)
                graph = cap.graph
                self.n_captures += 1
            except Exception as exc:       # never fail a run because of capture
                log.warning("mapping: CUDA graph capture failed (%s: %s); using eager iterations for this run",
                            type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
                self.mode = "eager"
                return done
        while True:
            chunk = min(self.CHECK_EVERY - (done % self.CHECK_EVERY), iterations - done)
            for _ in range(chunk):
                if graph is not None:
                    wp.capture_launch(graph)
                else:
                    step.iteration(r, g, opt)
            done += chunk
            if done % self.CHECK_EVERY == 0 or done >= iterations:
                counts, status = step.read_status()
                bad = status.copy()
                bad[STATUS_COUNT] = 0
                r._check_status(bad)       # non-finite parameters: ValueError, as the eager path
                count = int(counts[:done].max())
                self._max_count = max(self._max_count, count)
                if count > r.capacity:
                    log.info("mapping: %d intersections > capacity %d within iterations ..%d; the remaining "
                             "iterations run eagerly", count, r.capacity, done)
                    self.n_overflows += 1
                    self._fixed = None
                    return done
            if done >= iterations:
                return done
