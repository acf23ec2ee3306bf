"""Files in and out: dataset loaders, trajectory / Gaussian PLY / mesh writers, atomic writes.

Submodules are imported on first attribute access so ``import lsw.io`` stays cheap (no cv2, no
trimesh). ``lsw.io.synthetic``, ``lsw.config`` and ``lsw.slam.pgo.g2o`` are owned elsewhere.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "Intrinsics": "lsw.io.types",
    "Frame": "lsw.io.types",
    "ColorCamera": "lsw.io.types",
    "read_color_camera": "lsw.io.color_camera",
    "write_color_camera": "lsw.io.color_camera",
    "register_color": "lsw.io.color_registration",
    "open_dataset": "lsw.io.datasets",
    "detect_kind": "lsw.io.datasets",
    "write_tum_trajectory": "lsw.io.trajectory",
    "read_tum_trajectory": "lsw.io.trajectory",
    "write_gaussians_ply": "lsw.io.ply",
    "read_gaussians_ply": "lsw.io.ply",
    "write_mesh_ply": "lsw.io.mesh",
    "atomic_write_bytes": "lsw.io.atomic",
    "atomic_open": "lsw.io.atomic",
    "atomic_write_text": "lsw.io.atomic",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lsw.io' has no attribute {name!r}")
