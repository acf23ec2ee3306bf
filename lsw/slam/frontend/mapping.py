"""Keyframe mapping (LoopSplat §3.1 "Submap Expansion" / "Submap Update", Gaussian-SLAM).

Expansion: back-project the keyframe's RGB-D; candidates are valid-depth pixels where the rendered
alpha < α_thre or the depth error > ``depth_error_factor`` × median; sample M_k of them uniformly,
drop those within ρ of an existing mean; initial scale = mean distance to the 3 nearest means of the
submap (clamped), identity rotation, opacity ``opacity_init``, pixel colour. The neighbour searches are
SciPy KD-trees on the host or Warp hash grids on the device (``mapping.neighbour_search``, the same
distances: ``lsw.kernels.neighbours``).

Update: optimise all Gaussians of the submap for ``iterations`` over its keyframes, the first
``newest_fraction`` of them on the newest keyframe and the rest on keyframes drawn uniformly;
L = λcolor((1−λssim)·L1 + λssim·(1−SSIM)) + λdepth·L1_depth + λreg·iso-reg (L1 terms are means, as
in Gaussian-SLAM). A fresh Adam (Gaussian-SLAM's per-group learning rates) per keyframe; no
densification; after the update, Gaussians with opacity < o_thre are pruned.

Lean mapping (lsw options, off by default): ``is_keyframe`` picks keyframes every ``keyframe_every``
frames ("every", the paper) or by camera motion ("motion"); with ``early_stop_window`` N > 0 an update
stops when the mean loss of its last N iterations fell by less than ``early_stop_rel`` against the N
before (see ``Mapper.optimise``).

Execution: every update iteration is ``lsw.slam.frontend.mapping_step.MappingStep.iteration`` (keyframes in
device stacks, selected by an on-device schedule), run through a ``lsw.slam.harness.StepHarness``: eagerly,
with a fixed render capacity, or replayed from a CUDA graph — see ``Mapper``. ``Mapper.keyframe_stages`` is
the same update as a generator of stages (``lsw.slam.frontend.mapping_job``): ``add_keyframe`` drives it
to the end at once; ``mapping.overlap`` runs it piecewise while the next frames are tracked.
"""
from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from lsw.geometry import invert_pose, rotation_angle_deg
from lsw.slam.frontend.mapping_job import drive
from lsw.slam.harness import StepHarness, resolve_mode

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


def _inside_box(means: np.ndarray, pts: np.ndarray, r: float) -> np.ndarray:
    """The rows of ``means`` (M,3) inside the bounding box of ``pts`` (N,3) grown by ``r`` (a conservative
    float32 box: bounds rounded outwards, so no mean the float64 box holds is lost)."""
    if means.shape[0] == 0 or pts.shape[0] == 0:
        return means[:0]
    lo = np.nextafter((pts.min(axis=0) - r).astype(np.float32), np.float32(-np.inf))
    hi = np.nextafter((pts.max(axis=0) + r).astype(np.float32), np.float32(np.inf))
    m = np.asarray(means, np.float32)
    inside = (m[:, 0] >= lo[0]) & (m[:, 0] <= hi[0])
    for a in (1, 2):
        inside &= (m[:, a] >= lo[a]) & (m[:, a] <= hi[a])
    return means[inside]


def neighbour_radius(cfg) -> float:
    """r [m]: only existing means within r of a new point can change a result of the expansion (the ρ test,
    or a scale below max_scale: sqrt(mean of 3 squared distances) < max_scale needs all 3 within
    sqrt(3)·max_scale). ``cfg``: a MappingConfig."""
    return max(float(cfg.min_distance), math.sqrt(3.0) * float(cfg.max_scale))


def sample_new_gaussians(rgb, depth, intr, c2w, existing_means, candidates: np.ndarray,
                         n_samples: int, cfg, rng: np.random.Generator, search=None) -> dict:
    """New Gaussians (host dict, keys of Gaussians.numpy()) from ``candidates`` pixels: at most
    ``n_samples`` (−1 = all) sampled uniformly, none within ``cfg.min_distance`` of ``existing_means``
    ((M,3) host array). With ``search`` (a ``lsw.kernels.neighbours.NeighbourSearch``; ``existing_means``
    may then be the submap's device array) its hash grids answer the ρ test and the scales' nearest
    neighbours instead of SciPy KD-trees — the same distances, so the same Gaussians."""
    if n_samples >= 0 and candidates.size > n_samples:
        candidates = rng.choice(candidates, size=n_samples, replace=False)
    pts = backproject(depth, intr, c2w, candidates)
    cols = rgb.reshape(-1, 3)[candidates].astype(np.float32)
    r = neighbour_radius(cfg)
    if search is not None:
        keep, d = search.expansion(existing_means, pts, cfg.min_distance, r)
        pts, cols = pts[keep], cols[keep]
    else:
        pts, cols, d = _kdtree_neighbours(np.asarray(existing_means), pts, cols, r, cfg.min_distance)
    n = pts.shape[0]
    n_all = int(existing_means.shape[0]) + n   # the submap's count
    if n == 0:
        scales = np.zeros((0,), np.float64)
    elif n_all < 2:
        scales = np.full(n, cfg.max_scale)
    else:
        d = d[:, :min(3, n_all - 1)]     # neighbours beyond r (or missing) are +inf: the scale clips to max_scale
        with np.errstate(invalid="ignore", over="ignore"):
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


def _kdtree_neighbours(existing_means: np.ndarray, pts: np.ndarray, cols: np.ndarray, r: float,
                       min_distance: float):
    """The host searches of ``sample_new_gaussians``: (kept points, their colours, (K,3) distances of each
    kept point's 3 nearest of existing ∪ kept points closer than r, ascending, +inf where fewer)."""
    k = 3
    # the tree holds the existing means inside the new points' bounding box grown by r — the same results,
    # a smaller tree
    near = _inside_box(existing_means, pts, r)
    d_near = None                                      # (n,3) distances to the 3 nearest existing means (≤ r)
    if near.shape[0] > 0 and pts.shape[0] > 0:
        # one tree over the existing means serves the ρ test (the nearest within ρ, every point) and the
        # scales (the 3 nearest within r, only the points kept: most samples of a covered view fail ρ);
        # unbalanced, uncompacted trees build and query faster here and find the same neighbours
        tree = cKDTree(near, balanced_tree=False, compact_nodes=False)
        keep = ~(tree.query(pts, k=1, distance_upper_bound=min_distance, workers=-1)[0] < min_distance)
        pts, cols = pts[keep], cols[keep]
        d_near = np.asarray(tree.query(pts, k=k, distance_upper_bound=r, workers=-1)[0]).reshape(-1, k)
    n = pts.shape[0]
    if n == 0:
        return pts, cols, np.zeros((0, k))
    # the k nearest of existing ∪ new = the k smallest of (k nearest existing) ∪ (k nearest other new points):
    # a small tree over the new points (the point itself first, at 0, dropped)
    tree_new = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    d_new = np.asarray(tree_new.query(pts, k=k + 1, distance_upper_bound=r, workers=-1)[0]).reshape(n, -1)[:, 1:]
    d = d_new if d_near is None else np.sort(np.concatenate([d_near, d_new], axis=1), axis=1)[:, :k]
    return pts, cols, d


def _concat(a: dict, b: dict) -> dict:
    return {k: np.concatenate([a[k], b[k]]) for k in a}


def _device(host: dict, device, requires_grad: bool = False):
    """lsw.kernels.Gaussians on ``device`` from a host dict with the Gaussians.numpy() keys."""
    from lsw.kernels import Gaussians
    from lsw.kernels.types import PARAM_NAMES
    return Gaussians.from_numpy(**{k: host[k] for k in PARAM_NAMES}, device=device, requires_grad=requires_grad)


def is_keyframe(frame_index: int, c2w: np.ndarray, last_kf_c2w: np.ndarray | None, frames_since_kf: int,
                cfg) -> bool:
    """Whether frame ``frame_index`` (0-based count of frames seen) at pose ``c2w`` is a keyframe
    (``cfg``: a MappingConfig). ``last_kf_c2w``: pose of the last keyframe (None: none yet, in the same
    frame as ``c2w``); ``frames_since_kf``: frames since it (1 for the next frame).

    "every": every ``keyframe_every`` frames (frame_index % keyframe_every == 0). "motion": the first
    frame, and a frame whose camera moved more than ``keyframe_translation`` m or rotated more than
    ``keyframe_rotation_deg`` from the last keyframe, or ``keyframe_every`` frames after it (the longest
    gap; keyframe_every = 1 makes every frame a keyframe)."""
    if cfg.keyframe_selection == "every":
        return frame_index % cfg.keyframe_every == 0
    if last_kf_c2w is None or frame_index == 0 or frames_since_kf >= cfg.keyframe_every:
        return True
    c2w = np.asarray(c2w, dtype=np.float64)
    last = np.asarray(last_kf_c2w, dtype=np.float64)
    if not (np.all(np.isfinite(c2w)) and np.all(np.isfinite(last))):
        return True
    if float(np.linalg.norm(c2w[:3, 3] - last[:3, 3])) > cfg.keyframe_translation:
        return True
    return rotation_angle_deg(last[:3, :3].T @ c2w[:3, :3]) > cfg.keyframe_rotation_deg


def _event(device):
    """A ``wp.Event`` recorded on the current stream of a CUDA device (None on the CPU, where launches
    have run by the time they return)."""
    import warp as wp
    d = wp.get_device(device)
    return wp.get_stream(d).record_event() if d.is_cuda else None


def _camera(intr, c2w):
    from lsw.kernels import Camera
    return Camera.from_intrinsics(intr, invert_pose(c2w))


class Mapper:
    """Expand and optimise the active submap at keyframes. ``cfg`` is a ``MappingConfig``.

    ``mode`` (``lsw.slam.harness.resolve_mode``: "graph" on CUDA when ``mapping.cuda_graph`` is on, else
    "eager"; "graph" on the CPU only when asked for, with Warp's APIC capture): the mode of the mapper's
    ``StepHarness``; all modes run the same iteration (``lsw.slam.frontend.mapping_step``). "capacity": a
    fixed-capacity renderer sized by the harness for the largest intersection count seen in this submap
    (the first update measures it with one render from the newest keyframe); the status is read every
    ``CHECK_EVERY`` iterations (every ``early_stop_window`` with the early stop): after an overflow the
    harness raises the capacity and the update goes on with it (the iterations since the last check ran with
    an incomplete intersection list; logged). "graph": "capacity" with the iterations from the second one
    replayed from one CUDA graph captured per update; a failed capture logs a warning and the harness goes on
    with plain fixed-capacity launches."""

    CHECK_EVERY = 25

    def __init__(self, cfg, intrinsics, device="cpu", seed: int = 0, mode: str | None = None):
        self.cfg = cfg
        self.intr = intrinsics
        self.device = device
        self.rng = np.random.default_rng(seed)
        self._mode = resolve_mode(mode, device, cfg.cuda_graph)   # checked here
        self._harness = None   # lsw.slam.harness.StepHarness (renderers, capacity, graph; built lazily)
        self._step = None      # lsw.slam.frontend.mapping_step.MappingStep (keyframe stacks, fixed buffers)
        self._max_count = 0    # largest intersection count seen in the active submap (capacity sizing)
        self._updates = 0      # optimise() calls: the harness key (a captured graph belongs to one update)
        self.last_iterations = 0   # iterations the last update ran (< its budget after an early stop)
        self._search = None    # lsw.kernels.neighbours.NeighbourSearch (mapping.neighbour_search grid; lazily)

    def __getstate__(self):
        """Pickling (checkpoints): device caches are dropped and rebuilt lazily."""
        state = dict(self.__dict__)
        state.update(_harness=None, _step=None, _search=None)
        return state

    def __setstate__(self, state):
        if "_mode" not in state:   # a checkpoint of the mapper before the harness
            state["_mode"] = state.get("mode", "eager")
        state.pop("mode", None)
        for k in ("_renderer", "_fixed", "n_captures", "n_overflows"):
            state.pop(k, None)
        state.setdefault("_harness", None)
        state.setdefault("_updates", 0)
        state.setdefault("last_iterations", 0)
        state.setdefault("_search", None)
        self.__dict__.update(state)

    @property
    def harness(self) -> StepHarness:
        if self._harness is None:
            self._harness = StepHarness(self.device, self._mode, name="mapping", cuda_graph=self.cfg.cuda_graph)
        return self._harness

    @property
    def mode(self) -> str:
        return self._harness.mode if self._harness is not None else self._mode

    @property
    def n_captures(self) -> int:
        return self._harness.n_captures if self._harness is not None else 0

    @property
    def n_overflows(self) -> int:
        return self._harness.n_overflows if self._harness is not None else 0

    def _render(self, gaussians, camera):
        return self.harness.eager(gaussians, camera)

    def _neighbours(self):
        """The device neighbour search of the expansion (``mapping.neighbour_search``: "grid", or "auto" on
        CUDA), or None for the host KD-trees."""
        import warp as wp
        how = self.cfg.neighbour_search
        if how == "kdtree" or (how == "auto" and not wp.get_device(self.device).is_cuda):
            return None
        if self._search is None:
            from lsw.kernels.neighbours import NeighbourSearch  # noqa: PLC0415
            self._search = NeighbourSearch(self.device, self.cfg.min_distance, neighbour_radius(self.cfg))
        return self._search

    def reset_cache(self):
        """Drop device copies of keyframe images (call when a submap is finished)."""
        if self._step is not None:
            self._step.reset()
        self._max_count = 0

    def expand(self, submap, rgb, depth, c2w, first: bool) -> dict:
        """Host dict of the expanded Gaussians of ``submap`` (existing + new) for keyframe (rgb, depth, c2w)."""
        base, new = drive(self._expand_stages(submap, rgb, depth, c2w, first, None))
        return new if base is None else _concat(base.numpy(), new)

    def _expand_stages(self, submap, rgb, depth, c2w, first: bool, pool):
        """Stages of ``expand``: returns (the existing Gaussians as device ``Gaussians`` — the submap's own, or a
        host map uploaded once — or None when it has none, and the host dict of the new ones). With a ``pool``
        (concurrent.futures executor) the host sampling (NumPy, SciPy KD-trees: no Warp call) runs there and
        the generator yields its future; with the device neighbour search it runs here (Warp calls stay on this
        thread). Of a device map only the means come to the host (none with the device search)."""
        base = submap.gaussians if len(submap) else None
        if isinstance(base, dict):
            base = _device(base, self.device)
        search = self._neighbours()
        if base is None:
            means = np.zeros((0, 3), np.float32)
            cand = expansion_candidates(depth, None, None, 0, 0)
        else:
            means = base.means if search is not None else base.means.numpy()
            out = self._render(base, _camera(self.intr, c2w))
            cand = expansion_candidates(depth, out.alpha.numpy(), out.depth.numpy(),
                                        self.cfg.alpha_threshold, self.cfg.depth_error_factor)
        n = self.cfg.new_submap_samples if first else self.cfg.samples_per_keyframe
        args = (rgb, depth, self.intr, c2w, means, cand, n, self.cfg, self.rng)
        if pool is None or search is not None:
            new = sample_new_gaussians(*args, search=search)
        else:
            fut = pool.submit(sample_new_gaussians, *args)
            yield fut
            new = fut.result()
        return base, new

    def add_keyframe(self, submap, frame_id: int, rgb, depth, c2w) -> dict:
        """Register the keyframe in ``submap``, expand, optimise, prune (``submap.gaussians`` replaced).
        Returns stats."""
        stats, g = drive(self.keyframe_stages(submap, frame_id, rgb, depth, c2w))
        if g is not None:
            submap.gaussians = g
        return stats

    def keyframe_stages(self, submap, frame_id: int, rgb, depth, c2w, pool=None):
        """``add_keyframe`` as a generator of stages (``lsw.slam.frontend.mapping_job``): it yields what the
        next stage waits for (None, a future of ``pool``, a ``wp.Event`` after enqueued device work) and
        returns (stats, the updated Gaussians or None); ``submap.gaussians`` is left as it was (the caller
        swaps it in). The keyframe is registered in ``submap`` at once."""
        first = len(submap.keyframe_ids) == 0
        submap.add_keyframe(frame_id, c2w, rgb, depth)
        base, new = yield from self._expand_stages(submap, rgb, depth, c2w, first, pool)
        # the existing rows are copied on the device and the new ones uploaded after them
        g = base.append_numpy(new, requires_grad=True) if base is not None else \
            _device(new, self.device, requires_grad=True)
        if len(g) == 0:
            return {"added": 0, "pruned": 0, "gaussians": 0, "loss": float("nan"), "iterations": 0}, None
        iters = self.cfg.new_submap_iterations if first else self.cfg.iterations
        last_loss = yield from self._optimise_stages(g, submap, iters)
        opacity = 1.0 / (1.0 + np.exp(-g.opacity_logits.numpy()))     # of the map only the opacities come back
        keep = opacity >= self.cfg.prune_opacity
        pruned = int((~keep).sum())
        if pruned:
            g = g.take(np.flatnonzero(keep), requires_grad=True)
        return {"added": int(new["means"].shape[0]), "pruned": pruned,
                "gaussians": len(g), "loss": last_loss, "iterations": self.last_iterations}, g

    def optimise(self, g, submap, iterations: int) -> float:
        """Adam over all Gaussian parameters of ``g`` against the submap's keyframes, at most ``iterations``
        steps. Returns the loss of the last iteration run (one host read).

        The schedule: the first ``newest_fraction`` of the iterations on the newest keyframe, the rest on
        keyframes drawn uniformly (drawn up front with the mapper's RNG). Early stop (``early_stop_window``
        N > 0): every N iterations of a phase (newest / drawn), from 2N on, the mean loss of its last N
        iterations is compared with the N before; a relative decrease below ``early_stop_rel`` ends the
        phase — the drawn phase follows at once (the same draws), or the update stops."""
        return drive(self._optimise_stages(g, submap, iterations))

    def _optimise_stages(self, g, submap, iterations: int):
        """``optimise`` as stages: after each chunk of launches (``period`` iterations) it yields a
        ``wp.Event`` recorded after them (None on the CPU) before the host reads that decide what follows."""
        from lsw.kernels import Adam
        cfg = self.cfg
        self.last_iterations = 0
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
        step.bind(g, opt)
        h = self.harness
        self._updates += 1
        fixed = h.mode != "eager"
        if fixed and self._max_count == 0:   # a render from the newest keyframe measures the count
            self._max_count = self._render(g, _camera(self.intr, submap.keyframe_c2w[-1])).n_intersections
        h.begin(self._max_count, key=self._updates)
        window = int(cfg.early_stop_window)
        period = window if window > 0 else self.CHECK_EVERY
        end = iterations                                   # iterations to run (early stop lowers it)
        split = n_newest if (window > 0 and n_kf > 1 and n_newest < iterations) else None   # phase change
        done = start = 0                                   # iterations run; start of the current phase
        while done < end:
            chunk = min(period - (done - start) % period, (end if split is None else split) - done)
            for _ in range(chunk):
                h.launch(step)
            done += chunk
            yield _event(self.device)
            if fixed:
                st = h.status()            # non-finite parameters: ValueError, as the eager path
                self._max_count = max(self._max_count, st.count)
                if not st.fits:
                    log.info("mapping: intersections > capacity within iterations ..%d; the harness raised the "
                             "capacity for the remaining ones", done)
            n = done - start
            plateau = window > 0 and n >= 2 * window and n % window == 0 and self._plateau(step, done, window)
            if split is not None and (plateau or done == split):   # the newest-keyframe phase ends here
                if done < split:
                    step.skip(done, split, end)
                    end -= split - done
                split, start = None, done
            elif plateau:
                end = done
        self.last_iterations = done
        return float(step.loss.numpy()[0])

    def _plateau(self, step, done: int, window: int) -> bool:
        """The mean loss of iterations [done − N, done) fell by less than early_stop_rel against the N
        before (one host read)."""
        losses = step.losses.numpy()[done - 2 * window:done].astype(np.float64)
        prev, last = float(losses[:window].mean()), float(losses[window:].mean())
        if not (np.isfinite(prev) and np.isfinite(last)):
            return False
        return prev - last <= self.cfg.early_stop_rel * abs(prev)
