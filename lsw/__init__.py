"""lsw — dense, globally consistent RGB-D SLAM with 3D Gaussian Splatting, kernels in NVIDIA Warp.

Layers: ``lsw.kernels`` (Warp kernels: rendering, losses, optimisers), ``lsw.slam`` (the algorithm),
``lsw.io`` (datasets, writers, configs), ``lsw.eval.metrics``, ``lsw.cli`` (the ``lsw`` command).
Submodules are imported on first use so ``import lsw`` stays cheap.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "SLAM": ("lsw.slam.system", "SLAM"),
    "Config": ("lsw.config", "Config"),
    "load_config": ("lsw.config", "load_config"),
    "open_dataset": ("lsw.io.datasets", "open_dataset"),
}


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name in ("kernels", "slam", "io", "eval", "config", "geometry", "cli"):
        return importlib.import_module(f"lsw.{name}")
    raise AttributeError(f"module 'lsw' has no attribute {name!r}")
