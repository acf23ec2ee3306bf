"""The colour-camera file: a :class:`lsw.io.types.ColorCamera` as YAML.

``color_camera.yaml`` in a dataset folder (or a path given with ``--set input.color_camera_file=``)
says that the folder's colour images come from a camera other than the depth camera. Written by
``lsw calibrate`` and by the sensor-like synthetic generator (the exact truth there); read by the
loaders. Format (all lengths in metres, pixels for the intrinsics; ``#`` comments allowed)::

    fx: 525.5          # colour focal lengths [px]
    fy: 525.5
    cx: 319.5          # colour principal point [px], pixel centres at integer coordinates
    cy: 239.5
    width: 640         # colour image size [px]
    height: 480
    T_color_depth:     # 4x4 rigid: depth-camera coordinates -> colour-camera coordinates
      - [1, 0, 0, -0.025]
      - [0, 1, 0, 0]
      - [0, 0, 1, 0]
      - [0, 0, 0, 1]
    source: "free text: where the numbers come from"

The file is untrusted input: read with the bounded ``safe_load`` of :mod:`lsw.config_support`, every
value checked, one ValueError naming the file and the key on a bad one; written atomically.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from lsw.io.atomic import atomic_write_text
from lsw.io.types import ColorCamera, Intrinsics

FILE_NAME = "color_camera.yaml"
_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "T_color_depth")


def read_color_camera(path) -> ColorCamera:
    """Read a colour-camera file -> ColorCamera; ValueError naming the file and the bad key."""
    from lsw.config_support import read_yaml_file

    path = Path(path)
    data = read_yaml_file(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping with keys {', '.join(_KEYS)}")
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(map(str, data)) - set(_KEYS) - {"source"})
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)} (expected {', '.join(_KEYS)}, source)")
    for k in _KEYS[:6]:
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{path}: {k} must be a number, got {v!r}")
    T = data["T_color_depth"]
    if not (isinstance(T, list) and len(T) == 4 and all(isinstance(r, list) and len(r) == 4 for r in T)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in T for v in r)):
        raise ValueError(f"{path}: T_color_depth must be a 4x4 list of numbers")
    source = data.get("source", "")
    if not isinstance(source, str):
        raise ValueError(f"{path}: source must be a string, got {type(source).__name__}")
    try:
        K = Intrinsics(*(data[k] for k in _KEYS[:6]))
        return ColorCamera(K, np.array(T, dtype=np.float64), source or str(path))
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def color_camera_yaml(cam: ColorCamera) -> str:
    """The file text of ``cam`` (round-trips through :func:`read_color_camera` to float64 precision)."""
    k = cam.intrinsics
    data = {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy),
            "width": int(k.width), "height": int(k.height),
            "T_color_depth": [[float(v) for v in row] for row in cam.T_color_depth],
            "source": str(cam.source)}
    head = "# colour camera of an unregistered RGB-D sensor (lsw.io.color_camera; T: depth -> colour, metres)\n"
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def write_color_camera(path, cam: ColorCamera) -> Path:
    """Write ``cam`` to ``path`` atomically; returns the path."""
    return atomic_write_text(Path(path), color_camera_yaml(cam))
