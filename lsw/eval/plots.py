"""Figures of the run report as PNG bytes (matplotlib, imported lazily with the Agg backend).

Every function takes plain numpy data and returns the bytes of one PNG; none touches files.
"""
from __future__ import annotations

import io

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


_preload = None


def preload() -> None:
    """Import matplotlib (Agg) in a background daemon thread, once, so the report written at the end of a run
    does not wait for the import (~0.5–1 s); a later ``_plt()`` waits for it through the import lock. A
    failure there is left to the report, which imports again and reports it."""
    global _preload
    if _preload is not None:
        return
    import threading

    def work():
        try:
            _plt()
        except Exception:  # noqa: BLE001 — the report's own import says what is wrong
            pass

    _preload = threading.Thread(target=work, name="lsw-preload-plots", daemon=True)
    _preload.start()


def _png(fig) -> bytes:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def top_view_axes(est_xyz: np.ndarray, gt_xyz: np.ndarray | None) -> tuple[int, int]:
    """The two world axes of the top view: the pair with the largest spread of the trajectory
    (ground truth if given), i.e. the plane the camera mostly moves in."""
    P = gt_xyz if gt_xyz is not None and len(gt_xyz) else est_xyz
    spread = np.ptp(P, axis=0) if len(P) else np.ones(3)
    a, b = sorted(np.argsort(spread)[::-1][:2].tolist())
    return int(a), int(b)


def plot_trajectory_top(est_xyz: np.ndarray, gt_xyz: np.ndarray | None = None, keyframe_rows=None,
                        loop_pairs=None) -> bytes:
    """Top view of the estimated positions (N,3) (already aligned to the ground truth) and the
    ground truth (N,3) or None; keyframe_rows marks keyframes; loop_pairs: [(row_a, row_b)] drawn
    as lines between the two positions."""
    plt = _plt()
    est_xyz = np.asarray(est_xyz, np.float64).reshape(-1, 3)
    a, b = top_view_axes(est_xyz, gt_xyz)
    names = "xyz"
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    if gt_xyz is not None and len(gt_xyz):
        ax.plot(gt_xyz[:, a], gt_xyz[:, b], "k--", lw=1.5, label="ground truth")
    ax.plot(est_xyz[:, a], est_xyz[:, b], color="tab:red", lw=1.5, label="estimate")
    if len(est_xyz):
        ax.plot(est_xyz[0, a], est_xyz[0, b], "o", color="tab:green", label="start")
    if keyframe_rows is not None and len(keyframe_rows):
        kr = np.asarray(keyframe_rows, int)
        kr = kr[(kr >= 0) & (kr < len(est_xyz))]
        ax.plot(est_xyz[kr, a], est_xyz[kr, b], ".", color="tab:blue", ms=5, label="keyframes")
    for k, (i, j) in enumerate(loop_pairs or []):
        if 0 <= i < len(est_xyz) and 0 <= j < len(est_xyz):
            ax.plot([est_xyz[i, a], est_xyz[j, a]], [est_xyz[i, b], est_xyz[j, b]], "-", color="tab:purple",
                    lw=1.0, label="loop edges" if k == 0 else None)
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("trajectory (top view)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def plot_ate_over_time(t: np.ndarray, err_m: np.ndarray) -> bytes:
    """Position error [cm] after alignment against time [s] (or frame number)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3), dpi=100)
    err_cm = np.asarray(err_m, np.float64) * 100.0
    ax.plot(t, err_cm, color="tab:red", lw=1.2)
    if len(err_cm):
        rmse = float(np.sqrt(np.mean(err_cm ** 2)))
        ax.axhline(rmse, color="k", ls=":", lw=1, label=f"RMSE {rmse:.2f} cm")
        ax.legend(fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [cm]")
    ax.set_title("absolute trajectory error over time")
    ax.grid(alpha=0.3)
    return _png(fig)


def plot_timings(rows: np.ndarray, tracking_s: np.ndarray, mapping_s: np.ndarray) -> bytes:
    """Per-frame tracking and mapping seconds (stacked areas, cheap for long runs) against the frame row."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3), dpi=100)
    rows = np.asarray(rows)
    ax.stackplot(rows, np.asarray(tracking_s, np.float64), np.asarray(mapping_s, np.float64), step="mid",
                 colors=("tab:blue", "tab:orange"), labels=("tracking", "mapping"))
    ax.set_xlabel("frame")
    ax.set_ylabel("seconds")
    ax.set_title("time per frame")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _png(fig)


def _fit_width(img: np.ndarray, width: int) -> np.ndarray:
    """``img`` (H,W[,C]) resized (area averaging when shrinking) to ``width`` columns, aspect kept."""
    import cv2
    if img.shape[1] == width:
        return img
    h = max(1, round(img.shape[0] * width / img.shape[1]))
    interp = cv2.INTER_AREA if img.shape[1] > width else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(img), (width, h), interpolation=interp)


def _panel(img, vmax, width: int, title: str) -> np.ndarray:
    """One labelled panel as uint8 RGB (h+label, width, 3): colour in [0,1], or depth [m] through the
    viridis colour map on [0, vmax] (0 = invalid drawn black); ``img`` None gives a grey panel."""
    import cv2
    if img is None:
        body = np.full((round(width * 0.75), width, 3), 128, np.uint8)
    elif vmax is None:
        body = _fit_width((np.clip(np.nan_to_num(np.asarray(img, np.float32)), 0, 1) * 255 + 0.5).astype(np.uint8), width)
    else:
        d = np.nan_to_num(np.asarray(img, np.float32))
        u8 = (np.clip(d / max(vmax, 1e-9), 0, 1) * 255 + 0.5).astype(np.uint8)
        body = cv2.applyColorMap(_fit_width(u8, width), cv2.COLORMAP_VIRIDIS)[:, :, ::-1]
        body[_fit_width((d > 0).astype(np.uint8) * 255, width) < 128] = 0
    label = np.full((20, width, 3), 255, np.uint8)
    cv2.putText(label, title[: max(8, width // 7)], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([label, np.ascontiguousarray(body)], axis=0)


def plot_views(views: list, panel_width: int = 320) -> bytes:
    """Grid as one PNG: one row per view (dict with name, rgb, render, and optionally depth,
    render_depth, psnr): input colour, rendered colour, input depth, rendered depth (the depth panels
    of a row share a colour scale, viridis on [0, 99th percentile]); each panel ``panel_width`` px wide
    with its title above. Composed with NumPy/OpenCV rather than matplotlib axes (16 axes cost seconds)."""
    import cv2
    has_depth = any(v.get("depth") is not None for v in views)
    rows = []
    for v in views:
        psnr = v.get("psnr")
        panels = [(v["rgb"], None, f"{v['name']}: input"),
                  (v["render"], None, f"rendered ({psnr:.1f} dB)" if psnr is not None else "rendered")]
        if has_depth:
            d_in, d_r = v.get("depth"), v.get("render_depth")
            vals = [d[d > 0] for d in (d_in, d_r) if d is not None and (np.asarray(d) > 0).any()]
            vmax = float(max(np.percentile(x, 99) for x in vals)) if vals else 1.0
            panels += [(d_in, vmax, "input depth"), (d_r, vmax, "rendered depth")]
        tiles = [_panel(img, vmax, panel_width, title) for img, vmax, title in panels]
        h = max(t.shape[0] for t in tiles)
        tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 4), (0, 0)), constant_values=255) for t in tiles]
        rows.append(np.concatenate(tiles, axis=1))
    if not rows:
        rows = [np.full((20, panel_width, 3), 255, np.uint8)]
    w = max(r.shape[1] for r in rows)
    grid = np.concatenate([np.pad(r, ((0, 4), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows])
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(grid[:, :, ::-1]))
    if not ok:
        raise ValueError("plot_views: PNG encoding failed")
    return buf.tobytes()
