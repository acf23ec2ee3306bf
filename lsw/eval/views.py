"""Evaluation views of a run: the dataset images re-read on demand, the training / held-out split, and
the rendering metrics of a Gaussian map on every view.

- :class:`FrameImages`: ``images[row]`` -> (rgb, depth) of trajectory row ``row`` re-read from the
  dataset and preprocessed as the run did (``run.downscale``, ``run.max_depth``); ``row in images``
  says whether the frame is readable (an unreadable frame is logged once and treated as absent).
- :class:`PosedViews`: a lazy sequence of (rgb, depth, c2w) for lsw.eval.refine.refine_map, optionally
  box-downscaled by an integer factor (the refinement resolution option).
- :func:`image_scores` / :func:`render_ssim`: the image metrics of one render, shared by every evaluation of
  lsw (this module, the run's keyframe metrics lsw.eval.keyframes, ``lsw eval``'s submap renders).
- :func:`render_metrics`: every view rendered from one map: PSNR (dB, over all pixels and channels of
  the clipped render), SSIM (scikit-image's definition, lsw.eval.metrics.ssim: 11×11 Gaussian window
  σ 1.5, mean without a 5-pixel border; computed on the device by lsw.kernels.ssim.ssim_value with
  ``border=5``, equal to the SciPy reference to float32 precision), MS-SSIM (pytorch_msssim's,
  which LoopSplat's evaluator reports as "SSIM"; lsw.eval.metrics.ms_ssim, on the host in a thread pool,
  images larger than 160×160 only), LPIPS (AlexNet v0.1,
  lsw.eval.lpips, batched on the device) and depth L1 (m, accumulated render depth Σ T α z against
  the input depth over its valid pixels, as the run's own keyframe metric).
"""
from __future__ import annotations

import logging
import os
import time

import numpy as np

from lsw.io import console

log = logging.getLogger(__name__)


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


def render_ssim(color: np.ndarray, rgb: np.ndarray, device) -> float:
    """SSIM of a clipped render ``color`` against ``rgb`` ((H,W,3) float32 in [0,1]) — scikit-image's definition
    (lsw.eval.metrics.ssim), computed on the Warp ``device`` (lsw.kernels.ssim.ssim_value, border 5); NaN
    for an image smaller than the 11×11 window."""
    import warp as wp

    from lsw.kernels.ssim import SKIMAGE_BORDER, ssim_value
    h, w = rgb.shape[:2]
    if min(h, w) < 2 * SKIMAGE_BORDER + 1:
        return float("nan")
    dev = wp.get_device(device)
    return ssim_value(wp.array(np.ascontiguousarray(color, np.float32), dtype=wp.vec3, device=dev),
                      wp.array(np.ascontiguousarray(rgb, np.float32), dtype=wp.vec3, device=dev),
                      border=SKIMAGE_BORDER)


def host_scores(color: np.ndarray, depth_acc: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> dict:
    """psnr (dB, every pixel and channel of the clipped render ``color``) and depth_l1 (m: the accumulated
    render depth ``depth_acc`` against ``depth`` over its valid pixels, NaN without any): NumPy only, so it can
    run in a thread beside device work."""
    from lsw.eval.metrics import psnr
    valid = depth > 0
    return {"psnr": psnr(color, rgb),
            "depth_l1": float(np.mean(np.abs(depth_acc[valid] - depth[valid]))) if valid.any() else float("nan")}


def image_scores(color: np.ndarray, depth_acc: np.ndarray, rgb: np.ndarray, depth: np.ndarray, device) -> dict:
    """psnr, ssim, depth_l1 of one render (``color`` (H,W,3), clipped to [0,1] here; ``depth_acc`` (H,W) m)
    against the input (``rgb``, ``depth``): ``host_scores`` plus ``render_ssim`` on ``device``."""
    color = np.clip(color, 0.0, 1.0).astype(np.float32)
    return {**host_scores(color, depth_acc, rgb, depth), "ssim": render_ssim(color, rgb, device)}


class FrameImages:
    """Frame images re-read from the dataset on demand (see module doc). ``assoc``: {row: dataset
    index}; keeps only the last ``keep`` frames in memory."""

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
        except Exception as exc:   # an unreadable image: skip that frame, logged
            log.warning("row %d: cannot read dataset frame %d (%s); skipped", row, self.assoc[row], exc)
            self._bad.add(row)
            return None
        if len(self._cache) >= self.keep:
            self._cache.pop(next(iter(self._cache)))
        self._cache[row] = img
        return img


class PosedViews:
    """Lazy sequence of (rgb, depth, c2w): ``images[rows[i]]`` at pose ``poses[i]``, box-downscaled by
    the integer ``downscale`` (1 = as read)."""

    def __init__(self, images, rows, poses, downscale: int = 1):
        if len(rows) != len(poses):
            raise ValueError(f"PosedViews: {len(rows)} rows for {len(poses)} poses")
        if int(downscale) != downscale or downscale < 1:
            raise ValueError(f"downscale: must be an integer >= 1, got {downscale!r}")
        self.images, self.rows, self.poses, self.downscale = images, list(rows), list(poses), int(downscale)

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        rgb, depth = self.images[self.rows[i]]
        if self.downscale > 1:
            from lsw.slam.submap import downscale_depth, downscale_rgb
            rgb, depth = downscale_rgb(rgb, self.downscale), downscale_depth(depth, self.downscale)
        return rgb, depth, np.asarray(self.poses[i], np.float64)


def _lpips_model(device, enabled: bool):
    if not enabled:
        return None
    try:
        from lsw.eval.lpips import LPIPS
    except ImportError as exc:      # pragma: no cover - lsw.eval.lpips ships with lsw
        log.warning("LPIPS unavailable (%s); skipped", exc)
        return None
    return LPIPS(device)


def summarise(rows: list, keys=("psnr", "ssim", "ms_ssim", "lpips", "depth_l1")) -> dict:
    """{"n", mean of each key over the rows (NaN-aware; keys absent from every row are left out),
    "per_view": rows}."""
    if not rows:
        return {}
    out: dict = {"n": len(rows)}
    for k in keys:
        vals = [r[k] for r in rows if k in r and r[k] is not None and np.isfinite(r[k])]
        if vals:
            out[k] = float(np.mean(vals))
    out["per_view"] = rows
    return out


def render_metrics(gaussians, intrinsics, views, device="cpu", lpips: bool = True, keep=(),
                   progress: bool = False, desc: str = "evaluate") -> tuple[list, list, dict]:
    """Render ``gaussians`` (a device lsw.kernels.Gaussians) at every view and score it.

    views: iterable of (row, rgb (H,W,3), depth (H,W), c2w (4,4)); keep: rows whose (rgb, render,
    depth, render depth) are returned for the report. Returns (rows [{row, psnr, ssim, ms_ssim?, lpips?,
    depth_l1}], kept [{row, rgb, render, depth, render_depth, psnr}], timing {"load", "metrics"} s:
    reading the images vs rendering + scoring, device synchronised)."""
    import warp as wp
    from concurrent.futures import ThreadPoolExecutor

    from lsw.eval.global_map import camera_for_image
    from lsw.eval.metrics import ms_ssim
    from lsw.kernels.rasterize import Renderer
    dev = wp.get_device(device)
    model = _lpips_model(dev, lpips)
    renderer = Renderer(dev)
    keep = set(keep)
    rows, kept, pending = [], [], []
    timing = {"load": 0.0, "metrics": 0.0}
    # MS-SSIM on the host (SciPy filters release the GIL) in a few threads beside the device work
    workers = max(1, min(8, (os.cpu_count() or 2) - 1))
    pool = ThreadPoolExecutor(max_workers=workers)
    host_jobs: list = []

    def ms_ssim_job(r, color, rgb):
        r["ms_ssim"] = ms_ssim(color, rgb)

    def flush():
        if pending and model is not None:
            d = model.batch([p[1] for p in pending], [p[2] for p in pending])
            for (r, _, _), v in zip(pending, d):
                r["lpips"] = float(v)
        pending.clear()

    def drain(limit: int):
        while len(host_jobs) > limit:
            host_jobs.pop(0).result()

    it = iter(views)
    bar = None
    if progress:
        bar = console.progress(None, desc=desc, unit="view")
    try:
        while True:
            t0 = time.perf_counter()
            try:
                row, rgb, depth, c2w = next(it)
            except StopIteration:
                break
            t1 = time.perf_counter()
            h, w = depth.shape
            out = renderer(gaussians, camera_for_image(intrinsics, w, h, c2w))
            color = np.clip(out.color.numpy(), 0.0, 1.0)
            dacc = out.depth.numpy()
            r = {"row": int(row), **image_scores(color, dacc, rgb, depth, dev)}
            rows.append(r)
            if min(h, w) > 160:
                host_jobs.append(pool.submit(ms_ssim_job, r, color, rgb))
                drain(2 * workers)
            if model is not None and min(h, w) >= 32:
                pending.append((r, color, rgb))
                if len(pending) >= 8:
                    flush()
            if row in keep:
                kept.append({"row": int(row), "rgb": rgb, "render": color, "depth": depth, "render_depth": dacc,
                             "psnr": r["psnr"]})
            timing["load"] += t1 - t0
            timing["metrics"] += time.perf_counter() - t1
            if bar is not None:
                bar.update(1)
        t1 = time.perf_counter()
        flush()
        drain(0)
        if dev.is_cuda:
            wp.synchronize_device(dev)
        timing["metrics"] += time.perf_counter() - t1
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    return rows, kept, timing


def stride_split(rows, every: int) -> tuple[list, list]:
    """(training rows, held-out rows): every ``every``-th row (positions every-1, 2·every-1, ...) is
    held out; every <= 0 holds out nothing."""
    rows = list(rows)
    if every <= 0:
        return rows, []
    if every == 1:
        raise ValueError("--holdout-every must be 0 (off) or >= 2 (1 would hold out every frame)")
    held = set(rows[every - 1::every])
    return [r for r in rows if r not in held], [r for r in rows if r in held]


def plot_view_metrics(rows: list, novel: list | None = None) -> bytes:
    """PNG: PSNR (left axis) and LPIPS (right axis) per view over the trajectory row; held-out views as dots."""
    from lsw.eval.plots import _plt, _png
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 2.8), dpi=100)
    x = [r["row"] for r in rows]
    ax.plot(x, [r.get("psnr") for r in rows], color="tab:blue", lw=1, label="PSNR (training views)")
    ax.set_xlabel("frame (trajectory row)")
    ax.set_ylabel("PSNR [dB]", color="tab:blue")
    if novel:
        ax.plot([r["row"] for r in novel], [r.get("psnr") for r in novel], "o", ms=3, color="tab:cyan",
                label="PSNR (held-out views)")
    if any(r.get("lpips") is not None for r in rows):
        ax2 = ax.twinx()
        ax2.plot(x, [r.get("lpips", np.nan) for r in rows], color="tab:red", lw=1, label="LPIPS")
        ax2.set_ylabel("LPIPS", color="tab:red")
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)
