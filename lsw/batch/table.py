"""The result table of a batch folder: OUT/results.csv, results.md, results.html (atomic writes).

    rows = collect_rows(out)          # one dict per job of OUT/batch.json (COLUMNS keys)
    write_tables(out)                 # the three files; returns their paths

One row per job: dataset, config, repeat, status, ATE RMSE / RPE (lsw eval, rigid alignment),
rendering PSNR / SSIM / LPIPS / depth L1 of the global map on the training views and PSNR on novel
views where evaluated (lsw.eval.eval_table.table_row, the row ``lsw eval`` prints; without an
evaluation, the run's own keyframe rendering), reconstruction F1 / accuracy / completion where a
reference mesh was there, FPS (frames / SLAM wall
time), per-stage times, peak memory, error. Then, as papers print them, the mean (± standard deviation
over repeats) of every (dataset, config), and one table per headline metric with a row per config, a
column per dataset and their average ("Avg." only over configs with a value for every dataset), the
best config of each column in bold.
The CSV keeps every column; the Markdown and HTML tables leave out the columns no job has.
"""
from __future__ import annotations

import csv
import datetime
import html
import io
import json
import math
from pathlib import Path

from lsw.batch.job import read_record

PLAN = "batch.json"
RUNS = "runs"

# key, header, digits (None: text)
COLUMNS = [
    ("dataset", "dataset", None), ("config", "config", None), ("repeat", "rep", None), ("status", "status", None),
    ("ate_rmse_cm", "ATE [cm]", 2), ("rpe_trans_cm", "RPE t [cm]", 2), ("rpe_rot_deg", "RPE r [°]", 2),
    ("psnr", "PSNR [dB]", 2), ("ssim", "SSIM", 3), ("lpips", "LPIPS", 3), ("depth_l1_cm", "depth L1 [cm]", 2),
    ("nvs_psnr", "NVS PSNR [dB]", 2), ("f1_pct", "F1 [%]", 1), ("accuracy_cm", "acc. [cm]", 2), ("completion_cm", "comp. [cm]", 2),
    ("frames", "frames", 0), ("fps", "FPS", 2), ("tracking_ms", "track [ms/f]", 0), ("mapping_ms", "map [ms/kf]", 0),
    ("loop_s", "loop [s]", 1), ("slam_s", "SLAM [s]", 1), ("eval_s", "eval [s]", 1), ("total_s", "job [s]", 1),
    ("peak_host_mib", "peak RAM [MiB]", 0), ("peak_gpu_mib", "peak GPU [MiB]", 0), ("device", "device", None),
    ("error", "error", None), ("folder", "folder", None),
]
METRICS = ["ate_rmse_cm", "rpe_trans_cm", "rpe_rot_deg", "psnr", "ssim", "lpips", "depth_l1_cm", "nvs_psnr",
           "f1_pct", "fps"]
# (key, title, lower is better)
HEADLINE = [("ate_rmse_cm", "ATE RMSE [cm] ↓", True), ("psnr", "PSNR [dB] ↑", False), ("lpips", "LPIPS ↓", True),
            ("f1_pct", "F1 [%] ↑", False)]
_FMT = {k: d for k, _, d in COLUMNS}
_HEAD = {k: h for k, h, _ in COLUMNS}


def _num(x, scale=1.0):
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return None
    return float(x) * scale


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict):
            return None
        d = d.get(p)
    return d


def read_plan(out) -> dict:
    p = Path(out) / PLAN
    if not p.is_file():
        raise FileNotFoundError(f"{out}: no {PLAN} (not a folder written by lsw batch)")
    try:
        plan = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(plan, dict) or not isinstance(plan.get("jobs"), list):
        raise ValueError(f"{p}: expected an object with a 'jobs' list")
    return plan


def job_row(job: dict, job_dir: Path) -> dict:
    """The table row of one job from its job.json and metrics.json (missing values: None)."""
    rec = read_record(job_dir) or {}
    try:
        m = json.loads((job_dir / "metrics.json").read_text(encoding="utf-8"))
        m = m if isinstance(m, dict) else {}
    except (OSError, ValueError, UnicodeDecodeError):
        m = {}
    ev = m.get("eval") if isinstance(m.get("eval"), dict) else {}
    stale = rec.get("fingerprint") not in (None, job.get("fingerprint"))
    status = "pending" if not rec or stale else rec.get("status", "pending")
    if job.get("error") and status == "pending":
        status = "failed"
    row = {k: None for k, _, _ in COLUMNS}
    row.update(dataset=job.get("dataset_name"), config=job.get("config_name"), repeat=job.get("repeat"),
               status=status, folder=f"{RUNS}/{job.get('id')}")
    if status in ("failed", "interrupted"):
        row["error"] = rec.get("error") or job.get("error")
    if stale or not m:
        return row
    from lsw.eval.eval_table import table_row
    paper = table_row(ev) if ev else {}
    ate = paper.get("ate_rmse_cm")
    if ev.get("render_global"):
        render = {k: paper.get(k) for k in ("psnr", "ssim", "lpips")}
        render["depth_l1_cm"] = paper.get("depth_l1_cm")
    else:   # not evaluated (or no global render): the run's own keyframe rendering
        kr = m.get("keyframe_render") or {}
        render = {"psnr": kr.get("psnr"), "ssim": kr.get("ssim"), "lpips": kr.get("lpips"),
                  "depth_l1_cm": _num(kr.get("depth_l1"), 100.0)}
    slam_s = _num(m.get("wall_s"))
    frames = m.get("frames") if isinstance(m.get("frames"), int) else None
    row.update(
        ate_rmse_cm=_num(ate) if ate is not None else _num(_get(m, "ate", "rmse"), 100.0),
        rpe_trans_cm=_num(_get(ev, "trajectory", "rpe", "trans_rmse"), 100.0),
        rpe_rot_deg=_num(_get(ev, "trajectory", "rpe", "rot_rmse")),
        psnr=_num(render["psnr"]), ssim=_num(render["ssim"]), lpips=_num(render["lpips"]),
        depth_l1_cm=_num(render["depth_l1_cm"]),
        nvs_psnr=_num(paper.get("nvs_psnr")),
        f1_pct=_num(paper.get("f1"), 100.0), accuracy_cm=_num(paper.get("accuracy_cm")),
        completion_cm=_num(paper.get("completion_cm")),
        frames=frames, fps=(frames / slam_s) if frames and slam_s else None,
        tracking_ms=_num(_get(m, "timing", "tracking_s_mean"), 1000.0),
        mapping_ms=_num(_get(m, "timing", "mapping_s_mean"), 1000.0),
        loop_s=_num(_get(m, "timing", "loop_s_total")), slam_s=slam_s,
        eval_s=_num(rec.get("eval_s")), total_s=_num(rec.get("total_s")),
        peak_host_mib=_num(rec.get("peak_host_mb")), peak_gpu_mib=_num(rec.get("peak_device_mb")),
        device=m.get("device") or rec.get("device"))
    return row


def collect_rows(out) -> list:
    """One row per job of OUT/batch.json, in plan order."""
    out = Path(out)
    return [job_row(j, out / RUNS / str(j.get("id"))) for j in read_plan(out)["jobs"] if isinstance(j, dict)]


def _mean_std(values):
    v = [x for x in values if x is not None]
    if not v:
        return None, None
    m = sum(v) / len(v)
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else None
    return m, s


def summary_rows(rows: list) -> list:
    """Per (dataset, config): n ok / n, and mean (std over repeats) of METRICS over the ok jobs."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["config"]), []).append(r)
    out = []
    for (ds, cfg), rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        s = {"dataset": ds, "config": cfg, "jobs": f"{len(ok)}/{len(rs)}"}
        for k in METRICS:
            s[k], s[k + "_std"] = _mean_std([r[k] for r in ok])
        out.append(s)
    return out


def pivot(summary: list, key: str) -> tuple[list, list]:
    """(datasets, [(config, [value per dataset], average or None)]) of one metric."""
    datasets = list(dict.fromkeys(s["dataset"] for s in summary))
    configs = list(dict.fromkeys(s["config"] for s in summary))
    val = {(s["dataset"], s["config"]): s[key] for s in summary}
    table = []
    for c in configs:
        vals = [val.get((d, c)) for d in datasets]
        avg = sum(vals) / len(vals) if vals and all(v is not None for v in vals) else None
        table.append((c, vals, avg))
    return datasets, table


class _Best(str):
    """A table cell holding the best value of its column (bold in md / html)."""


def fmt(key: str, v) -> str:
    d = _FMT.get(key, 2)
    if v is None:
        return "" if d is None else "–"
    if d is None or not isinstance(v, (int, float)) or isinstance(v, bool):
        return str(v)
    return f"{v:.{d}f}"


def _pm(key, mean, std):
    return "" if mean is None else fmt(key, mean) + (f" ± {fmt(key, std)}" if std is not None else "")


def _used(rows: list) -> list:
    return [k for k, _, _ in COLUMNS if k != "folder" and any(r.get(k) not in (None, "") for r in rows)
            or k in ("dataset", "config", "status")]


def _tables(rows: list):
    """(job table, summary table, [(title, pivot table)]) as (headers, [cells]) lists for md / html."""
    cols = _used(rows)
    jobs = ([_HEAD[k] for k in cols], [[fmt(k, r[k]) for k in cols] for r in rows])
    summ = summary_rows(rows)
    mcols = [k for k in METRICS if any(s[k] is not None for s in summ)]
    summary = (["dataset", "config", "ok jobs"] + [_HEAD[k] for k in mcols],
               [[s["dataset"], s["config"], s["jobs"]] + [_pm(k, s[k], s[k + "_std"]) for k in mcols] for s in summ])
    pivots = []
    for key, title, lower in HEADLINE:
        if key not in mcols:
            continue
        datasets, table = pivot(summ, key)
        values = [vals + [avg] for _, vals, avg in table]
        body = [[c] + [fmt(key, v) for v in vs] for (c, _, _), vs in zip(table, values)]
        for j in range(len(datasets) + 1):          # the best config of each column, if there is a choice
            col = [(vs[j], i) for i, vs in enumerate(values) if vs[j] is not None]
            if len(col) >= 2:
                best = (min if lower else max)(v for v, _ in col)
                for v, i in col:
                    if v == best:
                        body[i][j + 1] = _Best(body[i][j + 1])
        pivots.append((title, (["config"] + datasets + ["Avg."], body)))
    return jobs, summary, pivots


def _md_table(head, body) -> str:
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = ["| " + " | ".join(esc(h) for h in head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(f"**{esc(c)}**" if isinstance(c, _Best) else esc(c) for c in row) + " |"
              for row in body]
    return "\n".join(lines)


def _counts(rows) -> str:
    st = [r["status"] for r in rows]
    return ", ".join(f"{st.count(s)} {s}" for s in ("ok", "failed", "interrupted", "pending", "running") if s in st)


NOTE = ("Bold: the best config of a column. ATE: RMSE after rigid alignment; RPE: 1-frame relative pose error; PSNR/SSIM/LPIPS/depth L1: the "
        "global map rendered on the training views (lsw eval; refined if refine_iterations > 0); NVS: held-out "
        "views; FPS: frames / SLAM wall time; per-dataset tables: mean over "
        "repeats of each config, Avg. over datasets.")


def render_markdown(rows: list, title: str = "lsw batch") -> str:
    jobs, summary, pivots = _tables(rows)
    parts = [f"# {title}", "", f"{len(rows)} jobs: {_counts(rows)}. {NOTE}", ""]
    for t, (h, b) in pivots:
        parts += [f"## {t}", "", _md_table(h, b), ""]
    parts += ["## Per dataset and config", "", _md_table(*summary), "", "## Jobs", "", _md_table(*jobs), ""]
    return "\n".join(parts)


_CSS = """body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2}td:nth-child(-n+2),th:nth-child(-n+2){text-align:left}
tr:nth-child(even) td{background:#fafafa}.ok{color:#176b2c;font-weight:600}.failed{color:#b00020;font-weight:600}
.interrupted,.pending,.running{color:#a15c00;font-weight:600}td.err{text-align:left;color:#b00020;max-width:40em}
.note{color:#555}"""


def _html_table(head, body, status_col=None, err_col=None, link_col=None, links=None) -> str:
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for i, row in enumerate(body):
        cells = []
        for j, c in enumerate(row):
            text = html.escape(str(c))
            if j == status_col:
                cells.append(f'<td class="{html.escape(str(c))}">{text}</td>')
            elif j == err_col:
                cells.append(f'<td class="err">{text}</td>')
            elif j == link_col and links and links[i]:
                cells.append(f'<td><a href="{html.escape(links[i])}">{text}</a></td>')
            elif isinstance(c, _Best):
                cells.append(f"<td><b>{text}</b></td>")
            else:
                cells.append(f"<td>{text}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(out + ["</table>"])


def render_html(rows: list, out: Path | None = None, title: str = "lsw batch") -> str:
    """Self-contained HTML (inline CSS, no scripts or external files; job names link to their report)."""
    jobs, summary, pivots = _tables(rows)
    cols = _used(rows)
    links = []
    for r in rows:
        rep = (out / r["folder"] / "report.html") if out is not None else None
        links.append(f"{r['folder']}/report.html" if rep is not None and rep.is_file() else None)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>",
             f"<p>{len(rows)} jobs: {html.escape(_counts(rows))} &middot; {stamp}</p>",
             f"<p class='note'>{html.escape(NOTE)}</p>"]
    for t, (h, b) in pivots:
        parts += [f"<h2>{html.escape(t)}</h2>", _html_table(h, b)]
    parts += ["<h2>Per dataset and config</h2>", _html_table(*summary), "<h2>Jobs</h2>",
              _html_table(*jobs, status_col=cols.index("status"),
                          err_col=cols.index("error") if "error" in cols else None, link_col=1, links=links),
              "</body></html>"]
    return "\n".join(parts)


def render_csv(rows: list) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([k for k, _, _ in COLUMNS])
    for r in rows:
        w.writerow(["" if r[k] is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k])
                    for k, _, _ in COLUMNS])
    return buf.getvalue()


def write_tables(out) -> list:
    """Write OUT/results.csv, results.md and results.html from the job folders; returns the paths."""
    from lsw.io.atomic import atomic_write_text
    out = Path(out)
    rows = collect_rows(out)
    title = f"lsw batch: {out.resolve().name}"
    paths = [out / "results.csv", out / "results.md", out / "results.html"]
    for p, text in zip(paths, (render_csv(rows), render_markdown(rows, title), render_html(rows, out, title))):
        atomic_write_text(p, text)
    return paths
