"""The run report: one self-contained ``report.html`` in the run folder (opens offline: inline CSS,
images embedded as base64 PNG, no scripts, no external links), plus the same plots as PNG files.

    from lsw.eval.report import write_report
    write_report(run_dir)                              # from the files of a run folder
    write_report(run_dir, slam=slam, gt_c2w=gts)       # at the end of ``lsw run`` (richer content)

Content: metrics table (run + ``lsw eval`` results), trajectory top view vs ground truth (rigidly
aligned, Umeyama), position error over time, rendered vs input views of a few keyframes, loop
edges found, timings per stage.

Sources, from the run folder: ``metrics.json`` (written by ``lsw run``, extended by ``lsw eval``),
``trajectory.txt``, ``trajectory_gt.txt`` (the ground truth of the estimated frames, TUM format;
written here when ``gt_c2w`` is given and by ``lsw eval``). With ``slam`` the views are rendered from
its submaps and the loop edges / loop-closure timings are read from ``slam.loop_closer`` and
``slam.loop_reports``; those two are also merged into metrics.json (keys ``loop_edges``,
``loop_candidates``, ``loop_timing``) so a later report from the files alone still has them.

PNG files written: report_trajectory.png, report_ate.png, report_views.png (inputs next to the renders:
the refined global map's after ``lsw eval``), report_view_metrics.png (PSNR and LPIPS of every view,
after ``lsw eval``), report_timing.png (each only when its data exists).
"""
from __future__ import annotations

import base64
import datetime
import html
import json
import logging
import math
from pathlib import Path

import numpy as np

from lsw.eval.metrics import mapping_s_per_keyframe

log = logging.getLogger(__name__)

GT_TRAJECTORY = "trajectory_gt.txt"


# ------------------------------------------------------------------------------- data gathering
def read_metrics(run_dir) -> dict:
    """metrics.json of a run folder ({} if absent); ValueError naming the file if it is not JSON."""
    p = Path(run_dir) / "metrics.json"
    if not p.is_file():
        return {}
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(m, dict):
        raise ValueError(f"{p}: expected a JSON object at the top level")
    return m


def update_metrics(run_dir, updates: dict) -> dict:
    """Merge ``updates`` (top-level keys replaced) into RUN_DIR/metrics.json atomically; returns the
    merged dict. Non-finite floats are stored as null."""
    from lsw.io.atomic import atomic_open
    m = read_metrics(run_dir)
    m.update(jsonable(updates))
    with atomic_open(Path(run_dir) / "metrics.json", "w") as f:
        json.dump(m, f, indent=1)
    return m


def jsonable(x):
    """Numpy → Python (dicts, lists, scalars), non-finite floats → None: strict JSON."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (bool, int, float, str)) or x is None:
        return x
    return str(x)


def write_gt_trajectory(run_dir, timestamps, gt_c2w) -> Path | None:
    """Write the ground truth of the estimated frames (rows whose gt is not None) as
    RUN_DIR/trajectory_gt.txt; returns the path (None when no row has a ground truth)."""
    from lsw.io.trajectory import write_tum_trajectory
    rows = [i for i, g in enumerate(gt_c2w) if g is not None and np.all(np.isfinite(g))]
    if not rows:
        return None
    return write_tum_trajectory(Path(run_dir) / GT_TRAJECTORY, np.asarray(timestamps, np.float64)[rows],
                                np.stack([np.asarray(gt_c2w[i], np.float64) for i in rows]))


def read_gt_for(run_dir, timestamps) -> list:
    """Ground-truth c2w per estimated timestamp (None where RUN_DIR/trajectory_gt.txt has none)."""
    from lsw.io.trajectory import read_tum_trajectory
    from lsw.eval.metrics import associate
    p = Path(run_dir) / GT_TRAJECTORY
    out = [None] * len(timestamps)
    if not p.is_file():
        return out
    t_gt, gt = read_tum_trajectory(p)
    ia, ib = associate(timestamps, t_gt, max_dt=1e-4)
    for a, b in zip(ia, ib):
        out[int(a)] = gt[int(b)]
    return out


def aligned_errors(est_c2w, gt_c2w):
    """Rigid (Umeyama) alignment of the estimate to the ground truth over the rows that have one.
    Returns (rows (M,), est positions aligned (N,3), gt positions (M,3), errors (M,) m) or None."""
    from lsw.eval.metrics import ate
    rows = np.array([i for i, g in enumerate(gt_c2w) if g is not None], dtype=np.int64)
    if len(rows) < 2:
        return None
    est = np.asarray(est_c2w, np.float64)
    gt = np.stack([np.asarray(gt_c2w[i], np.float64) for i in rows])
    T = ate(est[rows], gt)["T_align"]
    est_xyz = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    gt_xyz = gt[:, :3, 3]
    return rows, est_xyz, gt_xyz, np.linalg.norm(est_xyz[rows] - gt_xyz, axis=1)


def loop_info_from_slam(slam) -> dict:
    """{"loop_edges": [...], "loop_candidates": [...], "loop_timing": {stage: {total_s, count}}} from
    ``slam.loop_closer`` (LoopEdgeRecord: P, Q, T_PQ, residual, kept) and ``slam.loop_reports``."""
    from lsw.geometry import rotation_angle_deg
    edges, cands, timing = [], [], {}
    lc = getattr(slam, "loop_closer", None)
    for e in getattr(lc, "loop_edges", []) or []:
        T = np.asarray(e.T_PQ, np.float64)
        edges.append({"P": int(e.P), "Q": int(e.Q), "kept": bool(getattr(e, "kept", True)),
                      "residual": float(getattr(e, "residual", float("nan"))),
                      "translation_m": float(np.linalg.norm(T[:3, 3])),
                      "rotation_deg": float(rotation_angle_deg(T[:3, :3]))})
    reports = list(getattr(slam, "loop_reports", []) or [])
    for r in reports:
        for c in getattr(r, "candidates", []) or []:
            cands.append({"query": int(c.query), "match": int(c.match), "s_cross": float(c.s_cross),
                          "threshold": float(c.threshold), "overlap": float(c.overlap),
                          "accepted": bool(c.accepted), "registered": bool(c.registered),
                          "message": str(getattr(c, "message", ""))})
        for stage, s in (getattr(r, "seconds", {}) or {}).items():
            t = timing.setdefault(f"loop {stage}", {"total_s": 0.0, "count": 0})
            t["total_s"] += float(s)
            t["count"] += 1
    return {"loop_edges": edges, "loop_candidates": cands, "loop_timing": timing}


def views_from_slam(slam, max_views: int = 4) -> list:
    """Rendered vs input views of up to ``max_views`` keyframes spread over the run, each rendered
    from its own submap (local frame) with the images stored in the submap."""
    from lsw.eval.global_map import render_views, to_device
    from lsw.eval.metrics import psnr
    items = [(sm, k) for sm in slam.submaps for k in range(len(sm.keyframe_ids)) if len(sm) > 0]
    if not items:
        return []
    pick = np.unique(np.linspace(0, len(items) - 1, min(max_views, len(items))).round().astype(int))
    views, dev_cache = [], {}
    for p in pick:
        sm, k = items[p]
        if sm.id not in dev_cache:
            dev_cache = {sm.id: to_device(sm.host_gaussians(), slam.device)}
        rgb, depth = sm.keyframe_color(k), sm.keyframe_depth[k]
        color, rdepth, _ = render_views(dev_cache[sm.id], slam.intrinsics, sm.keyframe_c2w[k],
                                        scale=sm.keyframe_scale)
        color = np.clip(color, 0, 1)
        views.append({"name": f"keyframe {sm.keyframe_ids[k]} (submap {sm.id})", "rgb": rgb, "render": color,
                      "depth": depth, "render_depth": rdepth, "psnr": psnr(color, rgb)})
    return views


# ----------------------------------------------------------------------------------------- HTML
_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1100px;color:#222}
h1{font-size:22px;margin-bottom:4px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd;padding-bottom:3px}
table{border-collapse:collapse;font-size:13px;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}
th{background:#f3f3f3}td.n{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%;border:1px solid #eee}
.muted{color:#777;font-size:12px}.row{display:flex;flex-wrap:wrap;gap:16px}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def _fmt(v, spec=".4g", scale=1.0, unit="") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)
    return f"{(v * scale if scale != 1.0 else v):{spec}}{unit}"


def _table(header, rows, numeric_from: int = 1) -> str:
    h = "".join(f"<th>{_e(c)}</th>" for c in header)
    body = []
    for r in rows:
        cells = "".join(f'<td class="n">{_e(c)}</td>' if i >= numeric_from else f"<td>{_e(c)}</td>"
                        for i, c in enumerate(r))
        body.append(f"<tr>{cells}</tr>")
    return f"<table><tr>{h}</tr>{''.join(body)}</table>"


def metrics_rows(m: dict) -> list:
    """(section, metric, value) rows of the run's and the evaluation's metrics."""
    def g(d, *keys):
        for k in keys:
            if not isinstance(d, dict):
                return None
            d = d.get(k)
        return d
    rows = [("run", "frames / keyframes / submaps", f"{m.get('frames', 'n/a')} / {m.get('keyframes', 'n/a')} / "
                                                     f"{m.get('submaps', 'n/a')}"),
            ("run", "Gaussians", _fmt(m.get("gaussians"), "d") if isinstance(m.get("gaussians"), int) else "n/a"),
            ("run", "resolution", "x".join(map(str, m["resolution"])) if m.get("resolution") else "n/a"),
            ("run", "ATE RMSE (online)", _fmt(g(m, "ate", "rmse"), ".2f", 100, " cm")),
            ("run", "keyframe PSNR (per submap)", _fmt(g(m, "keyframe_render", "psnr"), ".2f", 1, " dB")),
            ("run", "keyframe SSIM", _fmt(g(m, "keyframe_render", "ssim"), ".3f")),
            ("run", "keyframe depth L1", _fmt(g(m, "keyframe_render", "depth_l1"), ".2f", 100, " cm")),
            ("run", "tracking failures", str(len(m.get("tracking_failures") or []))),
            ("run", "wall time", _fmt(m.get("wall_s"), ".1f", 1, f" s ({m.get('device', '?')})"))]
    ev = m.get("eval") or {}
    tr = ev.get("trajectory") or {}
    if tr:
        rows += [("eval", "ATE RMSE (rigid)", _fmt(g(tr, "ate", "rmse"), ".2f", 100, " cm")),
                 ("eval", "ATE mean / max", f"{_fmt(g(tr, 'ate', 'mean'), '.2f', 100)} / "
                                            f"{_fmt(g(tr, 'ate', 'max'), '.2f', 100)} cm"),
                 ("eval", "ATE RMSE (Sim(3))", _fmt(g(tr, "ate_sim3", "rmse"), ".2f", 100, " cm")),
                 ("eval", "RPE translation RMSE (1 frame)", _fmt(g(tr, "rpe", "trans_rmse"), ".2f", 100, " cm")),
                 ("eval", "RPE rotation RMSE (1 frame)", _fmt(g(tr, "rpe", "rot_rmse"), ".3f", 1, " deg"))]
    ref = ev.get("refine") or {}
    glob = "refined global map" if ref else "global map"
    for key, label, what in (("render_submaps", "submap maps", "keyframes"), ("render_global", glob, "views"),
                             ("render_novel", f"{glob}, novel", "held-out views")):
        r = ev.get(key)
        if r:
            rows += [("eval", f"PSNR ({label}, {r.get('n', '?')} {what})", _fmt(r.get("psnr"), ".2f", 1, " dB")),
                     ("eval", f"SSIM ({label})", _fmt(r.get("ssim"), ".3f"))]
            if r.get("ms_ssim") is not None:
                rows.append(("eval", f"MS-SSIM ({label})", _fmt(r.get("ms_ssim"), ".3f")))
            if r.get("lpips") is not None:
                rows.append(("eval", f"LPIPS ({label})", _fmt(r.get("lpips"), ".3f")))
            if r.get("depth_l1") is not None:
                rows.append(("eval", f"depth L1 ({label})", _fmt(r.get("depth_l1"), ".2f", 100, " cm")))
    if ref:
        rows.append(("eval", "refinement", f"{ref.get('iterations')} iterations on {ref.get('train_views', '?')} "
                                           f"views, {ref.get('gaussians_initial', '?')} → "
                                           f"{ref.get('gaussians_final', '?')} Gaussians"))
    rec = ev.get("reconstruction")
    if rec:
        if rec.get("error"):
            rows.append(("eval", "mesh metrics", f"not computed: {rec['error']}"))
        else:
            thr = _fmt(rec.get("f1_threshold"), ".0f", 100, " cm")
            rows += [("eval", "mesh depth L1 (novel views)", _fmt(rec.get("depth_l1"), ".2f", 100, " cm")),
                     ("eval", "accuracy", _fmt(rec.get("accuracy"), ".2f", 100, " cm")),
                     ("eval", "completion", _fmt(rec.get("completion"), ".2f", 100, " cm")),
                     ("eval", f"precision / recall (vertices, < {thr})", f"{_fmt(rec.get('precision'), '.3f')} / "
                                                                         f"{_fmt(rec.get('recall'), '.3f')}"),
                     ("eval", f"F1 (vertices, < {thr})", _fmt(rec.get("f1"), ".3f"))]
        cv = rec.get("culled_to_views") or {}
        if cv:
            thr_c = _fmt(cv.get("threshold"), ".0f", 100, " cm")
            rows.append(("eval", f"F1 (reference culled to the views, < {thr_c})", _fmt(cv.get("f1"), ".3f")))
    mesh = ev.get("mesh")
    if mesh:
        rows.append(("eval", "TSDF mesh", f"{mesh.get('vertices', '?')} vertices, {mesh.get('faces', '?')} faces "
                                           f"(voxel {_fmt(mesh.get('voxel_size'), '.0f', 1000, ' mm')})"))
    return rows


def timing_rows(m: dict) -> list:
    """(stage, count, total s, mean s) rows."""
    rows = []
    per = (m.get("timing") or {}).get("per_frame") or []
    tr = [float(r.get("tracking_s") or 0.0) for r in per[1:]]
    mp = mapping_s_per_keyframe([r.get("mapping_s") for r in per], [bool(r.get("keyframe")) for r in per])
    for name, vals in (("tracking (per frame)", tr), ("mapping (per keyframe)", mp)):
        if vals:
            rows.append((name, len(vals), f"{sum(vals):.2f}", f"{sum(vals) / len(vals):.3f}"))
    for stage, t in sorted((m.get("loop_timing") or {}).items()):
        c, tot = int(t.get("count") or 0), float(t.get("total_s") or 0)
        rows.append((stage, c, f"{tot:.2f}", f"{tot / max(c, 1):.3f}"))
    for stage, s in ((m.get("eval") or {}).get("timing") or {}).items():
        rows.append((f"eval {stage}", 1, f"{float(s):.2f}", f"{float(s):.3f}"))
    if m.get("wall_s") is not None:
        rows.append(("SLAM wall time", 1, f"{float(m['wall_s']):.2f}", f"{float(m['wall_s']):.3f}"))
    return rows


# ---------------------------------------------------------------------------------------- entry
def write_report(run_dir, slam=None, gt_c2w=None, views=None, max_views: int = 4) -> Path:
    """Write RUN_DIR/report.html (self-contained) and the report PNGs; returns the report's Path.

    run_dir: a run folder (trajectory.txt, metrics.json as written by ``lsw run``); slam: the SLAM
    object of the run (optional: views, loop edges and loop-closure timings come from it); gt_c2w:
    per-frame ground-truth (4,4) c2w or None, in the order of the trajectory (optional; else
    RUN_DIR/trajectory_gt.txt is used if present); views: list of dicts (name, rgb, render, and
    optionally depth, render_depth, psnr) to show instead of rendering from ``slam``.
    """
    from lsw.io.atomic import atomic_write_bytes, atomic_write_text
    from lsw.eval.plots import plot_ate_over_time, plot_timings, plot_trajectory_top, plot_views
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN_DIR {run_dir}: no such folder")
    if slam is not None:
        ts, est = slam.trajectory()
        metrics = update_metrics(run_dir, loop_info_from_slam(slam)) if (run_dir / "metrics.json").is_file() \
            else {**read_metrics(run_dir), **jsonable(loop_info_from_slam(slam))}
    else:
        from lsw.io.trajectory import read_tum_trajectory
        traj = run_dir / "trajectory.txt"
        ts, est = read_tum_trajectory(traj) if traj.is_file() else (np.zeros(0), np.zeros((0, 4, 4)))
        metrics = read_metrics(run_dir)
    if gt_c2w is not None:
        if len(gt_c2w) != len(est):
            raise ValueError(f"gt_c2w: {len(gt_c2w)} poses for {len(est)} trajectory rows")
        write_gt_trajectory(run_dir, ts, gt_c2w)
        gt_list = list(gt_c2w)
    else:
        gt_list = read_gt_for(run_dir, ts) if len(ts) else []
    if views is None and slam is not None:
        try:
            views = views_from_slam(slam, max_views)
        except Exception as exc:  # a report figure must never stop a run
            log.warning("report: rendering keyframe views failed: %s", exc)
            views = []
    views = list(views or [])[:max(max_views, 0)] if views else []

    sections, pngs = [], {}
    # -- metrics
    sections.append("<h2>Metrics</h2>" + _table(("", "metric", "value"), metrics_rows(metrics), numeric_from=2))
    # -- trajectory
    per_frame = (metrics.get("timing") or {}).get("per_frame") or []
    kf_rows = [i for i, r in enumerate(per_frame) if r.get("keyframe")] if len(per_frame) == len(est) else None
    loop_pairs = _loop_rows(metrics, per_frame) if len(per_frame) == len(est) else []
    al = aligned_errors(est, gt_list) if len(est) else None
    if len(est):
        if al is not None:
            rows, est_xyz, gt_xyz, err = al
            pngs["report_trajectory.png"] = plot_trajectory_top(est_xyz, gt_xyz, kf_rows, loop_pairs)
            pngs["report_ate.png"] = plot_ate_over_time(np.asarray(ts)[rows] - ts[0], err)
            note = (f"Estimate rigidly aligned to the ground truth (Umeyama) over {len(rows)} frames; "
                    f"RMSE {np.sqrt(np.mean(err ** 2)) * 100:.2f} cm, max {err.max() * 100:.2f} cm.")
        else:
            pngs["report_trajectory.png"] = plot_trajectory_top(est[:, :3, 3], None, kf_rows, loop_pairs)
            note = "No ground truth available (run <code>lsw eval RUN_DIR --dataset DIR</code> to add it)."
        body = f'<p class="muted">{note}</p><div class="row">{_img(pngs["report_trajectory.png"], "trajectory")}</div>'
        if "report_ate.png" in pngs:
            body += f'<div>{_img(pngs["report_ate.png"], "ATE over time")}</div>'
        sections.append("<h2>Trajectory</h2>" + body)
    # -- views
    if views:
        pngs["report_views.png"] = plot_views(views)
        rows_v = [(v["name"], _fmt(v.get("psnr"), ".2f", 1, " dB")) for v in views]
        sections.append("<h2>Rendered vs input views</h2>" + _img(pngs["report_views.png"], "views")
                        + _table(("view", "PSNR"), rows_v))
    else:
        sections.append('<h2>Rendered vs input views</h2><p class="muted">No views: the report was written '
                        "without the SLAM object or the dataset (<code>lsw eval RUN_DIR --dataset DIR</code> "
                        "adds them).</p>")
    # -- per-view rendering metrics of the global map (PSNR and LPIPS over the frames)
    from lsw.eval.views import plot_view_metrics
    rg = (metrics.get("eval") or {}).get("render_global") or {}
    if rg.get("per_view"):
        pngs["report_view_metrics.png"] = plot_view_metrics(rg["per_view"], (metrics.get("eval") or {}).get(
            "render_novel", {}).get("per_view"))
        sections.append("<h2>Rendering on every view</h2>" + _img(pngs["report_view_metrics.png"], "PSNR and LPIPS")
                        + f'<p class="muted">{rg.get("n")} training views of the global map; mean PSNR '
                        f'{_fmt(rg.get("psnr"), ".2f", 1, " dB")}, SSIM {_fmt(rg.get("ssim"), ".3f")}, LPIPS '
                        f'{_fmt(rg.get("lpips"), ".3f")}.</p>')
    # -- loop edges
    sections.append("<h2>Loop closure</h2>" + _loop_html(metrics))
    # -- timings
    if per_frame:
        pngs["report_timing.png"] = plot_timings(np.arange(len(per_frame)),
                                                 np.array([float(r.get("tracking_s") or 0) for r in per_frame]),
                                                 np.array([float(r.get("mapping_s") or 0) for r in per_frame]))
    t_rows = timing_rows(metrics)
    sec = "<h2>Timings per stage</h2>" + (_table(("stage", "count", "total [s]", "mean [s]"), t_rows) if t_rows
                                          else '<p class="muted">No timings recorded.</p>')
    if "report_timing.png" in pngs:
        sec += _img(pngs["report_timing.png"], "timings")
    sections.append(sec)

    for name, data in pngs.items():
        atomic_write_bytes(run_dir / name, data)
    title = f"lsw run report: {metrics.get('dataset') or run_dir.name}"
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    head = (f"<h1>{_e(title)}</h1><p class=\"muted\">{_e(run_dir.resolve())} · preset "
            f"{_e(metrics.get('config', '?'))} · {_e(metrics.get('kind', '?'))} · device "
            f"{_e(metrics.get('device', '?'))} · written {stamp}</p>")
    doc = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
           f"<style>{_CSS}</style></head><body>{head}{''.join(sections)}</body></html>\n")
    return atomic_write_text(run_dir / "report.html", doc)


def _loop_rows(metrics: dict, per_frame: list) -> list:
    """(row_P, row_Q) trajectory rows of the first keyframe of each loop edge's submaps."""
    kf = (metrics.get("keyframe_render") or {}).get("per_keyframe") or []
    row_of_index = {int(r["index"]): i for i, r in enumerate(per_frame) if "index" in r}
    first = {}
    for k in kf:
        sid, idx = k.get("submap"), k.get("keyframe")
        if sid is not None and idx is not None and int(idx) in row_of_index:
            first.setdefault(int(sid), row_of_index[int(idx)])
    return [(first[e["P"]], first[e["Q"]]) for e in metrics.get("loop_edges") or []
            if e.get("P") in first and e.get("Q") in first]


def _loop_html(metrics: dict) -> str:
    edges = metrics.get("loop_edges")
    cands = metrics.get("loop_candidates") or []
    if edges is None and not cands:
        n = metrics.get("loop_reports")
        return ('<p class="muted">No loop-closure record in metrics.json'
                + (f" ({n} loop-closure reports were produced)" if n else "") + ".</p>")
    out = ""
    if edges:
        out += _table(("newer submap P", "earlier submap Q", "|t| [cm]", "rotation [deg]", "residual", "kept by PGO"),
                      [(e.get("P"), e.get("Q"), _fmt(e.get("translation_m"), ".2f", 100),
                        _fmt(e.get("rotation_deg"), ".2f"), _fmt(e.get("residual"), ".4g"),
                        "yes" if e.get("kept") else "no") for e in edges], numeric_from=2)
    else:
        out += '<p class="muted">No loop edges were found.</p>'
    if cands:
        acc = sum(bool(c.get("accepted")) for c in cands)
        reg = sum(bool(c.get("registered")) for c in cands)
        out += (f'<p class="muted">{len(cands)} loop candidates, {acc} passed the overlap test, '
                f"{reg} registered.</p>")
        out += _table(("query", "match", "s_cross", "threshold", "overlap", "accepted", "registered", "note"),
                      [(c.get("query"), c.get("match"), _fmt(c.get("s_cross"), ".3f"), _fmt(c.get("threshold"), ".3f"),
                        _fmt(c.get("overlap"), ".3f"), "yes" if c.get("accepted") else "no",
                        "yes" if c.get("registered") else "no", c.get("message", "")) for c in cands[:50]],
                      numeric_from=2)
        if len(cands) > 50:
            out += f'<p class="muted">(first 50 of {len(cands)} candidates shown; all are in metrics.json)</p>'
    return out
