#!/usr/bin/env python
"""Depth statistics of RGB-D folders side by side → JSON: how much the sensor-like benchmark looks like the real
Kinect v1 frames it was built from (a check of the model, not a fit: nothing here feeds back into it).

Per folder (every ``--every``-th frame): the fraction of pixels with depth; the depth range; the quantisation
constant ``k`` of the depth steps ``Δz = z²/k`` (median over adjacent distinct depth values between 1.2 and 2.8 m;
1/8-px disparity steps with f·b = 585 px · 7.5 cm give k = 351).

    python scripts/sensor_bench_stats.py --folders real=/work/shared/data/7scenes-redkitchen-0-499 \\
        sensor=/tmp/kinect1_redkitchen --out bench_results/sensor_bench_stats.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def folder_stats(path: str, every: int, max_frames=None) -> dict:
    from lsw.io.datasets import open_dataset

    ds = open_dataset(path, max_frames=max_frames)
    valid, ks, zs = [], [], []
    for k in range(0, len(ds), every):
        z = ds[k].depth.astype(np.float64)
        valid.append(float((z > 0).mean()))
        zs.append(z[z > 0])
        levels = np.unique(np.round(z[(z > 1.2) & (z < 2.8)], 5))
        if len(levels) > 3:
            dz = np.diff(levels)
            mid = 0.5 * (levels[1:] + levels[:-1])
            ok = dz < 0.05
            ks.append(float(np.median(mid[ok] ** 2 / dz[ok])))
    allz = np.concatenate(zs) if zs else np.zeros(1)
    return {"path": str(Path(path).resolve()), "frames_used": len(valid), "valid_fraction": float(np.mean(valid)),
            "depth_m": {"min": float(allz.min()), "p1": float(np.percentile(allz, 1)),
                        "median": float(np.median(allz)), "p99": float(np.percentile(allz, 99)),
                        "max": float(allz.max())},
            "quantisation_k": float(np.median(ks)) if ks else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--folders", nargs="+", required=True, metavar="NAME=PATH")
    p.add_argument("--every", type=int, default=10, help="use every k-th frame (default 10)")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each folder")
    p.add_argument("--out", default="bench_results/sensor_bench_stats.json")
    args = p.parse_args(argv)
    doc = {"what": "depth statistics, real vs sensor-like", "command": ["python", "scripts/sensor_bench_stats.py",
                                                                        *(argv if argv is not None else sys.argv[1:])],
           "folders": {}}
    for spec in args.folders:
        name, path = spec.split("=", 1)
        doc["folders"][name] = folder_stats(path, args.every, args.max_frames)
        print(name, json.dumps(doc["folders"][name]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
