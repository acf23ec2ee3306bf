"""What ``lsw inspect`` reports: for a recording its topics (message types, counts, rates, what the first
image says) and which ones lsw would use and why; for a dataset folder its kind, frames and camera.

``describe(path, input=None) -> dict`` (JSON-ready) and ``format_description(d) -> str``.
A recording lsw cannot use is still described: ``problem`` holds the one-line reason.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsw.io.recordings import is_recording


def _intrinsics(k) -> dict:
    return {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}


def describe_folder(path) -> dict:
    from lsw.io.datasets import open_dataset
    ds = open_dataset(path)
    t = ds.timestamps
    gt = ds.gt_poses
    return {"path": str(Path(path)), "kind": ds.kind, "frames": len(ds), "intrinsics": _intrinsics(ds.intrinsics),
            "depth_scale": ds.depth_scale, "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
            "ground_truth": 0 if gt is None else int(np.isfinite(gt[:, 0, 0]).sum()),
            "color_camera": getattr(ds, "color_camera", None) is not None}


def _topic_rows(source, streams) -> list:
    from lsw.io.recordings.streams import IMAGE_TYPES
    source.index(list(source.topics))
    details = {im.name: im.description for im in (streams.images if streams else [])}
    if streams is None:                      # the survey failed: still say what the images are
        from lsw.io.recordings.streams import survey_images
        try:
            details = {im.name: im.description for im in survey_images(source)}
        except ValueError:
            details = {}
    use = {}
    if streams is not None:
        use = {streams.rgb: "colour", streams.depth: "depth"}
        for role, t in (("colour camera", streams.color_info), ("depth camera", streams.depth_info)):
            if t:
                use[t] = use.get(t, "") + (" + " if t in use else "") + role
    rows = []
    for name, info in source.topics.items():
        t = source.times(name)
        span = (t[-1] - t[0]) * 1e-9 if len(t) > 1 else 0.0
        rows.append({"topic": name, "type": info.msgtype.replace("/msg/", "/"), "count": info.count,
                     "rate_hz": round((len(t) - 1) / span, 2) if span > 0 else None,
                     "image": details.get(name) if info.msgtype in IMAGE_TYPES else None,
                     "used_as": use.get(name), "reason": streams.reasons.get(name) if streams else None})
    return rows


def describe_recording(path, input=None) -> dict:
    from lsw.io.recordings.bag import BagSource
    from lsw.io.recordings.dataset import RecordingDataset, input_options
    from lsw.io.recordings.streams import select_streams
    source = BagSource(path)
    out = {"path": str(Path(path)), "format": "ROS 1 bag" if source.format == "ros1" else "ROS 2 bag",
           "damage": source.damage, "problem": None}
    streams = None
    try:
        streams = select_streams(source, input_options(input))
        ds = RecordingDataset(path, input=input)
        out.update(kind=ds.kind, frames=len(ds), pairing=ds.pairing, intrinsics=_intrinsics(ds.intrinsics),
                   depth_scale=ds.depth_scale, distortion=ds.depth_model.model if ds.depth_model.distorted else "none",
                   registered=ds.color_camera is None,
                   color_camera=None if ds.color_camera is None else {
                       "intrinsics": _intrinsics(ds.color_camera.intrinsics), "source": ds.color_camera.source,
                       "baseline_m": ds.color_camera.baseline},
                   ground_truth=0 if ds.gt_poses is None else int(np.isfinite(ds.gt_poses[:, 0, 0]).sum()))
        ds.source.close()
    except ValueError as exc:
        out["problem"] = str(exc)
    out["topics"] = _topic_rows(source, streams)
    source.close()
    return out


def describe(path, input=None) -> dict:
    """The description of a recording or dataset folder (see the module doc)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such folder or recording")
    return describe_recording(p, input) if is_recording(p) else describe_folder(p)


def _camera_line(k: dict) -> str:
    return f"{k['width']}x{k['height']} fx={k['fx']:.2f} fy={k['fy']:.2f} cx={k['cx']:.2f} cy={k['cy']:.2f}"


def format_description(d: dict) -> str:
    """Human-readable text of :func:`describe`'s dict."""
    if "topics" not in d:
        return "\n".join([f"{d['path']}: {d['kind']} dataset folder, {d['frames']} frames over {d['duration_s']:.1f} s",
                          f"  camera       {_camera_line(d['intrinsics'])}, depth scale {d['depth_scale']:g}/m",
                          f"  ground truth {d['ground_truth']} of {d['frames']} frames"])
    lines = [f"{d['path']}: {d['format']}" + (f" ({d.get('kind')})" if d.get("kind") else "")]
    if d.get("damage"):
        lines.append(f"  damaged: {d['damage']}")
    w = max([len(r["topic"]) for r in d["topics"]] + [5])
    wt = max([len(r["type"]) for r in d["topics"]] + [4])
    lines.append(f"  {'topic':<{w}}  {'type':<{wt}}  {'count':>6}  {'rate':>8}  image / use")
    for r in d["topics"]:
        rate = f"{r['rate_hz']:.1f} Hz" if r["rate_hz"] else "-"
        extra = " ".join(x for x in (r["image"] or "", f"<- {r['used_as']}: {r['reason']}" if r["used_as"] else "") if x)
        lines.append(f"  {r['topic']:<{w}}  {r['type']:<{wt}}  {r['count']:>6}  {rate:>8}  {extra}")
    if d.get("problem"):
        lines.append(f"  lsw cannot use it: {d['problem']}")
        return "\n".join(lines)
    p = d["pairing"]
    lines += [f"  frames       {d['frames']} colour-depth pairs within {p['max_dt']} s on {p['stamp']} "
              f"({p['unpaired_color']} colour, {p['unpaired_depth']} depth messages unpaired)",
              f"  camera       {_camera_line(d['intrinsics'])} (depth), distortion {d['distortion']}, "
              f"depth scale {d['depth_scale']:g}/m"]
    if d["registered"]:
        lines.append("  colour       registered to depth")
    else:
        cc = d["color_camera"]
        lines.append(f"  colour       a separate camera {_camera_line(cc['intrinsics'])}, baseline "
                     f"{cc['baseline_m'] * 100:.1f} cm ({cc['source']})")
    from lsw.io.recordings.messages import POSE_TYPES
    poses = [r["topic"] for r in d["topics"] if r["type"].replace("/", "/msg/", 1) in POSE_TYPES and r["count"] > 1]
    hint = f" (pose topics: {', '.join(poses)}; use one with --set input.gt_topic=TOPIC)" if poses else ""
    lines.append(f"  ground truth {d['ground_truth']} of {d['frames']} frames" + ("" if d["ground_truth"] else hint))
    return "\n".join(lines)
