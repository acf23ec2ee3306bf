"""RGB-D dataset loaders and kind detection.

``open_dataset(path, kind=None, stride=1, max_frames=None, **options)`` returns a lazily decoded
sequence (see :mod:`lsw.io.datasets.base`). When ``kind`` is None the folder is checked against
these rules, in this order; the first that matches wins:

1. ``tum``       — ``rgb.txt`` and ``depth.txt``
2. ``replica``   — ``results/`` holding ``frame*.jpg|png`` (NICE-SLAM layout, ``traj.txt`` optional)
3. ``scannet``   — ``color/`` and ``depth/`` folders and an ``intrinsic/`` folder
4. ``scannetpp`` — ``dslr/nerfstudio/transforms_undistorted.json``
5. ``7scenes``   — ``frame-NNNNNN.color.png|jpg`` files
6. ``generic``   — ``rgb/`` and ``depth/`` folders (intrinsics must be given as options)

A recording — a ROS 1 ``.bag`` (RealSense SDK files too), a ROS 2 bag folder or ``.mcap`` / ``.db3``
file — is kind ``rosbag`` (:mod:`lsw.io.recordings`; the dataset reports ``realsense`` for SDK files);
its topics and tolerances come from ``input=`` (an ``lsw.config.InputConfig``), which folder kinds ignore.

A missing folder raises FileNotFoundError; a folder matching no rule raises ValueError naming
it and listing what was looked for. Options a loader does not take raise ValueError.
"""
from __future__ import annotations

import importlib
import inspect
from pathlib import Path

from lsw.io.color_camera import color_camera_choice
from lsw.io.datasets.base import BadFrameError, FrameRecord, RGBDDataset
from lsw.io.recordings import is_recording

KINDS = {
    "tum": ("lsw.io.datasets.tum", "TUMDataset"),
    "replica": ("lsw.io.datasets.replica", "ReplicaDataset"),
    "scannet": ("lsw.io.datasets.scannet", "ScanNetDataset"),
    "scannetpp": ("lsw.io.datasets.scannetpp", "ScanNetPPDataset"),
    "7scenes": ("lsw.io.datasets.sevenscenes", "SevenScenesDataset"),
    "generic": ("lsw.io.datasets.generic", "GenericDataset"),
    "rosbag": ("lsw.io.recordings.dataset", "RecordingDataset"),
}
RECORDING_KINDS = ("rosbag", "realsense")

_RULES = [
    ("tum", "rgb.txt and depth.txt"),
    ("replica", "results/frame*.jpg (Replica, NICE-SLAM layout)"),
    ("scannet", "color/, depth/ and intrinsic/ (ScanNet export)"),
    ("scannetpp", "dslr/nerfstudio/transforms_undistorted.json (ScanNet++ DSLR)"),
    ("7scenes", "frame-NNNNNN.color.png|jpg (7-Scenes)"),
    ("generic", "rgb/ and depth/ folders (generic)"),
]


def _matches(kind: str, root: Path) -> bool:
    if kind == "tum":
        return (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()
    if kind == "replica":
        res = root / "results"
        return res.is_dir() and (any(res.glob("frame*.jpg")) or any(res.glob("frame*.png")))
    if kind == "scannet":
        return all((root / d).is_dir() for d in ("color", "depth", "intrinsic"))
    if kind == "scannetpp":
        return (root / "dslr" / "nerfstudio" / "transforms_undistorted.json").is_file()
    if kind == "7scenes":
        return any(root.glob("frame-*.color.png")) or any(root.glob("frame-*.color.jpg"))
    if kind == "generic":
        return (root / "rgb").is_dir() and (root / "depth").is_dir()
    return False


def detect_kind(path) -> str:
    """The dataset kind of a folder (or recording) by the rules in the module docstring."""
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"{root}: dataset folder not found")
    if is_recording(root):
        return "rosbag"
    if not root.is_dir():
        raise ValueError(f"{root}: is not a folder")
    for kind, _ in _RULES:
        if _matches(kind, root):
            return kind
    looked = "; ".join(desc for _, desc in _RULES)
    raise ValueError(f"{root}: not a known RGB-D dataset layout (looked for: {looked})")


def dataset_class(kind: str):
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r} (known: {', '.join(KINDS)})")
    mod, name = KINDS[kind]
    return getattr(importlib.import_module(mod), name)


def open_dataset(path, kind=None, stride=1, max_frames=None, input=None, **options) -> RGBDDataset:
    """Open an RGB-D dataset folder or recording -> RGBDDataset (``len``, ``ds[i]`` -> Frame, iteration).

    kind: None (detect), "tum", "replica", "scannet", "scannetpp", "7scenes", "generic" or "rosbag";
    input: the ``input`` section of the config (``lsw.config.InputConfig``): a recording's options, and for
    a folder the colour camera (``lsw.io.color_camera.color_camera_choice``) unless ``color_camera`` is given;
    stride / max_frames: keep every stride-th frame, then at most max_frames; options: the
    loader's keyword options (e.g. ``crop``, ``intrinsics``, ``fx``...; see each loader).
    Options set to None are ignored.
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"{root}: dataset folder not found")
    kind = detect_kind(root) if kind is None else str(kind).lower()
    if kind in ("7-scenes", "sevenscenes"):
        kind = "7scenes"
    if kind in RECORDING_KINDS:
        options["input"] = input
        # a recording's colour camera is its own (CameraInfo, /tf_static or the RealSense extrinsics)
        options.pop("color_camera", None)
    elif not root.is_dir():
        raise ValueError(f"{root}: is not a folder")
    elif options.get("color_camera") is None and input is not None:
        options["color_camera"] = color_camera_choice(input)
    cls = dataset_class("rosbag" if kind in RECORDING_KINDS else kind)
    options = {k: v for k, v in options.items() if v is not None}
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "root")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(f"{kind} dataset: unknown option(s) {', '.join(unknown)} "
                         f"(accepted: {', '.join(a for a in accepted if a not in ('stride', 'max_frames'))})")
    return cls(root, stride=stride, max_frames=max_frames, **options)


__all__ = ["open_dataset", "detect_kind", "dataset_class", "KINDS", "RECORDING_KINDS", "is_recording", "RGBDDataset", "BadFrameError", "FrameRecord"]
