"""Seeing a run (optional extra ``pip install "lsw[viz]"``: rerun-sdk, viser; imported lazily).

- :mod:`lsw.viz.rerun_log`: ``RerunLogger``, a SLAM observer that writes a rerun recording (``lsw run --rrd``)
  or streams to a live rerun viewer (``lsw run --viz``);
- :mod:`lsw.viz.map_view`: the Gaussian map and trajectory of a run folder served with viser (``lsw view``).

Without the extra, lsw works as before; the features above fail with :class:`MissingExtraError` (one line
naming the extra).
"""
from __future__ import annotations

import importlib

#: the import name of each package of the viz extra → its PyPI name
VIZ_PACKAGES = {"rerun": "rerun-sdk", "viser": "viser"}


class MissingExtraError(ImportError, ValueError):
    """An optional extra is not installed (a ValueError too, so the CLI prints it as one line)."""


def require(module: str, feature: str):
    """Import and return ``module`` of the viz extra, or raise MissingExtraError naming ``feature``, the
    missing package and the install command."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name is not None and exc.name.split(".")[0] != module.split(".")[0]:
            raise          # the package is there but one of its own imports failed: show that
        pkg = VIZ_PACKAGES.get(module.split(".")[0], module)
        raise MissingExtraError(f"{feature} needs the optional viz extra ({pkg} is not installed): "
                                f"pip install \"lsw[viz]\"") from None
