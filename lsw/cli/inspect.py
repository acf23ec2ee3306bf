"""``lsw inspect PATH``: what a recording holds (topics, message types, counts, rates, image sizes and
encodings) and which topics lsw would use and why; for a dataset folder its kind, frames and camera.
The logic is in :mod:`lsw.io.recordings.describe`."""
from __future__ import annotations

import json


def add_parser(subparsers):
    p = subparsers.add_parser("inspect", help="describe a recording (ROS bag, RealSense file) or dataset folder",
                              description="List a recording's topics and the ones lsw would use (and why), or a "
                                          "dataset folder's kind, frames and intrinsics.")
    p.add_argument("path", metavar="PATH", help="ROS 1 .bag, ROS 2 bag folder / .mcap / .db3, RealSense .bag, "
                                                "or a dataset folder")
    p.add_argument("--config", default=None, help="preset or YAML whose input.* keys name topics (default base)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set input.depth_topic=/camera/depth/image_raw")
    p.add_argument("--json", action="store_true", help="print the description as JSON")
    p.set_defaults(func=run, uses_warp=False)
    return p


def run(args) -> int:
    from lsw.config import load_config
    from lsw.io.recordings.describe import describe, format_description
    cfg = load_config(args.config or "base", overrides=args.overrides)
    d = describe(args.path, input=cfg.input)
    print(json.dumps(d, indent=2, default=str) if args.json else format_description(d))
    return 0 if not d.get("problem") else 1
