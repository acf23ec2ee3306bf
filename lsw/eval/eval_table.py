"""Paper-style result tables of ``lsw eval``: one row per run with the columns of the LoopSplat tables
(tracking ATE, rendering on all training views of the refined global map, novel views, mesh), as
markdown and JSON.

    row = table_row(ev)                      # flat dict of one run's "eval" results (units in the keys)
    text = markdown_table([("run A", row_a), ("run B", row_b)])
    write_tables(folder, ev, name)           # folder/eval.md + folder/eval.json
"""
from __future__ import annotations

import json
import math
from pathlib import Path

# (key, header, format): key of table_row, column header, value format
COLUMNS = [
    ("ate_rmse_cm", "ATE RMSE [cm] ↓", ".2f"),
    ("psnr", "PSNR [dB] ↑", ".2f"),
    ("ssim", "SSIM ↑", ".3f"),
    ("ms_ssim", "MS-SSIM ↑", ".3f"),
    ("lpips", "LPIPS ↓", ".3f"),
    ("depth_l1_cm", "Depth L1 [cm] ↓", ".2f"),
    ("views", "views", "d"),
    ("nvs_psnr", "NVS PSNR [dB] ↑", ".2f"),
    ("nvs_ssim", "NVS SSIM ↑", ".3f"),
    ("nvs_ms_ssim", "NVS MS-SSIM ↑", ".3f"),
    ("nvs_lpips", "NVS LPIPS ↓", ".3f"),
    ("accuracy_cm", "Acc. [cm] ↓", ".2f"),
    ("completion_cm", "Comp. [cm] ↓", ".2f"),
    ("precision", "Prec. ↑", ".3f"),
    ("recall", "Recall ↑", ".3f"),
    ("f1", "F1 ↑", ".3f"),
    ("mesh_depth_l1_cm", "Mesh depth L1 [cm] ↓", ".2f"),
    ("f1_culled", "F1 culled ↑", ".3f"),
    ("gaussians", "Gaussians", "d"),
    ("refine_iterations", "refine its", "d"),
]


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _cm(x):
    return None if x is None else 100.0 * float(x)


def table_row(ev: dict) -> dict:
    """The table's numbers of one run's "eval" dict (None where not evaluated)."""
    rg, nv, rec = ev.get("render_global") or {}, ev.get("render_novel") or {}, ev.get("reconstruction") or {}
    return {
        "ate_rmse_cm": _cm(_get(ev, "trajectory", "ate", "rmse")),
        "psnr": rg.get("psnr"), "ssim": rg.get("ssim"), "ms_ssim": rg.get("ms_ssim"), "lpips": rg.get("lpips"),
        "depth_l1_cm": _cm(rg.get("depth_l1")), "views": rg.get("n"),
        "nvs_psnr": nv.get("psnr"), "nvs_ssim": nv.get("ssim"), "nvs_ms_ssim": nv.get("ms_ssim"),
        "nvs_lpips": nv.get("lpips"),
        "nvs_source": nv.get("source"),
        "accuracy_cm": _cm(rec.get("accuracy")), "completion_cm": _cm(rec.get("completion")),
        "precision": rec.get("precision"), "recall": rec.get("recall"), "f1": rec.get("f1"),
        "f1_threshold_cm": _cm(rec.get("f1_threshold")),
        "f1_culled": (rec.get("culled_to_views") or {}).get("f1"),
        "mesh_depth_l1_cm": _cm(rec.get("depth_l1")),
        "gaussians": _get(ev, "global_map", "gaussians"),
        "refine_iterations": _get(ev, "refine", "iterations") or 0,
        "keyframe_psnr_per_submap": _get(ev, "render_submaps", "psnr"),
    }


def _cell(v, fmt) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(int(v), "d") if fmt == "d" else format(float(v), fmt)


def markdown_table(named_rows: list) -> str:
    """Markdown table, one line per (name, table_row) — runs side by side; columns no run has are left out."""
    cols = [c for c in COLUMNS if any(r.get(c[0]) is not None for _, r in named_rows)]
    head = "| run | " + " | ".join(h for _, h, _ in cols) + " |"
    sep = "|---|" + "|".join("---:" for _ in cols) + "|"
    lines = [head, sep]
    for name, r in named_rows:
        lines.append(f"| {name} | " + " | ".join(_cell(r.get(k), f) for k, _, f in cols) + " |")
    return "\n".join(lines) + "\n"


def notes(ev: dict) -> str:
    """Protocol lines under the table (what the numbers were computed on)."""
    out = []
    rg = ev.get("render_global") or {}
    if rg:
        ref = ev.get("refine") or {}
        how = (f"refined for {ref.get('iterations')} iterations (3DGS recipe, mesh-vertex initialisation)"
               if ref.get("iterations") else "merged submaps, not refined")
        out.append(f"- rendering: all {rg.get('n')} training views from the global map, {how}; SSIM: 3DGS "
                   "formula (11x11 Gaussian, zero padding); MS-SSIM: pytorch_msssim's (what LoopSplat's evaluator "
                   "reports as SSIM); LPIPS: AlexNet v0.1")
    nv = ev.get("render_novel") or {}
    if nv:
        out.append(f"- novel views: {nv.get('n')} held-out views ({nv.get('source')})")
    rec = ev.get("reconstruction") or {}
    if rec:
        cv = rec.get("culled_to_views") or {}
        out.append(f"- mesh: {_cell(_cm((ev.get('mesh') or {}).get('voxel_size')), '.0f')} cm TSDF against "
                   f"{Path(str(rec.get('reference', '?'))).name}; vertex precision / recall / F1 at "
                   f"{_cell(_cm(rec.get('f1_threshold')), '.0f')} cm after ICP, depth L1 at "
                   f"{rec.get('depth_l1_views', 0)} novel views; F1 culled: points sampled on both meshes, the "
                   f"reference culled to the keyframe views, at {_cell(_cm(cv.get('threshold')), '.0f')} cm")
    if ev.get("device"):
        out.append(f"- evaluated on {ev['device']} ({ev.get('device_source', 'as given')})")
    for k, d in (ev.get("defaults") or {}).items():
        out.append(f"- {k} = {d['value']}: {d['rule']}")
    if ev.get("render_submaps"):
        out.append(f"- per-submap keyframe PSNR (the run's own setting): "
                   f"{_cell(ev['render_submaps'].get('psnr'), '.2f')} dB")
    return "\n".join(out) + ("\n" if out else "")


def write_tables(folder, ev: dict, name: str) -> tuple[Path, Path]:
    """folder/eval.md (table + protocol notes) and folder/eval.json ({"run": name, **table_row, device,
    device_source, defaults: the amounts chosen per device, lsw.eval.eval_defaults})."""
    from lsw.io.atomic import atomic_write_text
    folder = Path(folder)
    row = table_row(ev)
    md = atomic_write_text(folder / "eval.md", f"# lsw eval: {name}\n\n" + markdown_table([(name, row)])
                           + "\n" + notes(ev))
    from lsw.eval.report import jsonable
    how = {k: ev[k] for k in ("device", "device_source", "defaults") if k in ev}
    js = atomic_write_text(folder / "eval.json", json.dumps(jsonable({"run": name, **row, **how}), indent=1) + "\n")
    return md, js
