"""Warp kernels of lsw: Gaussian rendering (project → bin → composite) with adjoints on ``wp.Tape``,
losses, regularisers and optimisers. No SLAM logic lives here.

Public names are resolved lazily (a submodule compiles its Warp kernels only when first used).
"""
from __future__ import annotations

import importlib

_LAZY = {
    # types.py
    "Gaussians": "types", "Camera": "types",
    # rasterize.py (named so that the module does not shadow the function `render`)
    "render": "rasterize", "Renderer": "rasterize", "RenderOutput": "rasterize",
    # losses.py / ssim.py / adam.py
    "l1_rgb": "losses", "l1_depth": "losses", "tracking_loss": "losses", "isotropic_reg": "losses",
    "ssim_loss": "ssim", "ssim_value": "ssim",
    "Adam": "adam",
    # tsdf.py
    "TSDFVolume": "tsdf",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"lsw.kernels.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'lsw.kernels' has no attribute {name!r}")
