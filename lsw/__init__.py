"""lsw — dense, globally consistent RGB-D SLAM with 3D Gaussian Splatting, kernels in NVIDIA Warp.

Layers: ``lsw.kernels`` (Warp kernels: rendering, losses, optimisers), ``lsw.slam`` (the algorithm),
``lsw.io`` (datasets, writers, configs), ``lsw.eval.metrics``, ``lsw.cli`` (the ``lsw`` command).
Submodules are imported on first use so ``import lsw`` stays cheap.

Warp's start-up banner ("Warp 1.x initialized: ...") and module-load lines are not printed when lsw
starts Warp: importing lsw sets ``warp.config.quiet = True`` (and ``log_level`` to warnings) as soon as
Warp is imported (now, if it already is and has not started yet). Set them back after importing lsw to
see them (``warp.config.quiet = False; warp.config.log_level = warp.LOG_INFO``).
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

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


def _quiet(warp) -> None:
    """Warp's banner off: ``config.quiet`` (Warp 1.19) and, where Warp has it, ``config.log_level`` at
    warnings (Warp 1.20 prints the banner and each module load at INFO)."""
    warp.config.quiet = True
    if hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = warp.LOG_WARNING


class _QuietWarpOnImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself: when ``warp`` is about to be imported it wraps the loader of the spec the
    other finders give, so that Warp's config is set quiet right after ``warp/__init__`` ran (before
    anything can start Warp's runtime, which prints the banner). Removes itself on first use."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "warp":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_then_quiet(module):
            exec_module(module)
            _quiet(module)

        loader.exec_module = exec_then_quiet
        return spec


def _quiet_warp_banner() -> None:
    warp = sys.modules.get("warp")
    if warp is None:
        if not any(isinstance(f, _QuietWarpOnImport) for f in sys.meta_path):
            sys.meta_path.insert(0, _QuietWarpOnImport())
    elif getattr(getattr(warp, "_src", None), "context", None) is None or \
            getattr(warp._src.context, "runtime", None) is None:
        _quiet(warp)


_quiet_warp_banner()
