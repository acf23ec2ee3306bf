"""The colour-camera file: a :class:`lsw.io.types.ColorCamera` as YAML.

``color_camera.yaml`` in a dataset folder (or a path given with ``--set input.color_camera=FILE``)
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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lsw.io.atomic import atomic_write_text
from lsw.io.types import ColorCamera, Intrinsics

FILE_NAME = "color_camera.yaml"
_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "T_color_depth")


def read_color_camera(path) -> ColorCamera:
    """Read a colour-camera file -> ColorCamera; ValueError naming the file and the bad key."""
    from lsw.config_support import read_yaml_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: colour-camera file not found")
    return color_camera_from_dict(read_yaml_file(path), str(path), default_source=str(path))


def color_camera_from_dict(data, where: str, default_source: str = "") -> ColorCamera:
    """A ColorCamera from the mapping of the file format (keys above); ValueError naming ``where``."""
    path = where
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
        return ColorCamera(K, np.array(T, dtype=np.float64), source or default_source)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def color_camera_to_dict(cam: ColorCamera) -> dict:
    """The file format's mapping of ``cam`` (plain floats / lists / str: JSON- and YAML-safe)."""
    k = cam.intrinsics
    return {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy),
            "width": int(k.width), "height": int(k.height),
            "T_color_depth": [[float(v) for v in row] for row in cam.T_color_depth],
            "source": str(cam.source)}


def color_camera_yaml(cam: ColorCamera) -> str:
    """The file text of ``cam`` (round-trips through :func:`read_color_camera` to float64 precision)."""
    import yaml   # not at the top: lsw.io.datasets imports this module and stays free of yaml (test_import_is_light)

    data = color_camera_to_dict(cam)
    head = "# colour camera of an unregistered RGB-D sensor (lsw.io.color_camera; T: depth -> colour, metres)\n"
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def write_color_camera(path, cam: ColorCamera) -> Path:
    """Write ``cam`` to ``path`` atomically; returns the path."""
    return atomic_write_text(Path(path), color_camera_yaml(cam))


# ------------------------------------------------------------------------------ the loaders' option
AUTO = "auto"               # the dataset folder's color_camera.yaml, else the loader's default
REGISTERED = "registered"   # colour and depth are one camera (the depth intrinsics for both)


@dataclass(frozen=True)
class ColorCameraChoice:
    """Which colour camera a loader uses (``open_dataset(..., color_camera=...)``; built from the config's
    ``input`` section by :func:`color_camera_choice`).

    camera: ``"auto"`` (the folder's ``color_camera.yaml``, else the loader's default: the published
        estimate for 7-Scenes, registered for the others), ``"registered"``, a path to a
        ``color_camera.yaml``, or a :class:`ColorCamera`;
    fx, fy, cx, cy: replace those colour intrinsics [px] (None: keep);
    translation: replace the translation of ``T_color_depth`` [m] (3 numbers, depth -> colour coordinates;
        None: keep). With an override and no colour camera ("auto" on a registered dataset), the
        overrides apply to the depth intrinsics and the identity transform.
    """

    camera: object = AUTO
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    translation: tuple | None = None

    def __post_init__(self):
        cam = self.camera
        if not isinstance(cam, (ColorCamera, str, Path)) or (isinstance(cam, str) and not cam):
            raise ValueError(f"color_camera: expected 'auto', 'registered', a file or a ColorCamera, got {cam!r}")
        if self.translation is not None:
            t = np.asarray(self.translation, dtype=np.float64)
            if t.shape != (3,) or not np.all(np.isfinite(t)):
                raise ValueError(f"color_camera translation: expected 3 finite numbers [m], got {self.translation!r}")
            object.__setattr__(self, "translation", tuple(float(v) for v in t))
        if self.overrides() and cam == REGISTERED:
            raise ValueError(f"color_camera 'registered' has no colour camera to override "
                             f"({', '.join(self.overrides())} given)")

    def overrides(self) -> dict:
        """The overrides that are set, by name."""
        return {k: getattr(self, k) for k in ("fx", "fy", "cx", "cy", "translation") if getattr(self, k) is not None}

    def resolve(self, root, loader_default: ColorCamera | None, depth_intrinsics: Intrinsics) -> ColorCamera | None:
        """The colour camera of the dataset in ``root`` (None: registered). ValueError / FileNotFoundError
        naming the file for a bad ``color_camera.yaml``."""
        cam = self.camera
        if isinstance(cam, ColorCamera):
            base = cam
        elif cam == REGISTERED:
            return None
        elif cam == AUTO:
            folder_file = Path(root) / FILE_NAME
            base = read_color_camera(folder_file) if folder_file.is_file() else loader_default
        else:
            base = read_color_camera(cam)
        over = self.overrides()
        if not over:
            return base
        if base is None:
            base = ColorCamera(depth_intrinsics, np.eye(4), "the depth camera")
        k = base.intrinsics
        K = Intrinsics(*(over.get(n, getattr(k, n)) for n in ("fx", "fy", "cx", "cy")), k.width, k.height)
        T = np.array(base.T_color_depth)
        if "translation" in over:
            T[:3, 3] = over["translation"]
        text = ", ".join(f"{n}={v if n != 'translation' else list(v)}" for n, v in over.items())
        return ColorCamera(K, T, f"{base.source} with overrides {text}")


def color_camera_choice(input_config) -> ColorCameraChoice:
    """The loader option of a config's ``input`` section (``lsw.config.InputConfig``: ``color_camera``,
    ``color_fx``, ``color_fy``, ``color_cx``, ``color_cy``, ``color_translation``)."""
    t = input_config.color_translation
    return ColorCameraChoice(input_config.color_camera, input_config.color_fx, input_config.color_fy,
                             input_config.color_cx, input_config.color_cy, None if t is None else tuple(t))


def as_choice(value) -> ColorCameraChoice:
    """``open_dataset``'s ``color_camera`` option (None, a string / path, a ColorCamera or a choice) as a choice."""
    if value is None:
        return ColorCameraChoice()
    return value if isinstance(value, ColorCameraChoice) else ColorCameraChoice(value)


def camera_record(cam: ColorCamera | None) -> dict | None:
    """What a run records of the colour camera it used (metrics.json / checkpoint key "color_camera"):
    the file format's mapping, or None for registered colour."""
    return None if cam is None else color_camera_to_dict(cam)


def choice_from_record(record, where: str) -> ColorCameraChoice:
    """The loader option that reproduces a run's recorded colour camera (:func:`camera_record`);
    ValueError naming ``where`` for a malformed record."""
    if record is None:
        return ColorCameraChoice(REGISTERED)
    return ColorCameraChoice(color_camera_from_dict(record, f"{where}: color_camera"))
