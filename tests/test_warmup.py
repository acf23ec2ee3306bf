"""``lsw warmup``: every Warp module of lsw that defines kernels is compiled (or loaded from the cache) ahead
of the first run."""
from __future__ import annotations

import re
from pathlib import Path

import lsw
from lsw.cli.warmup import lsw_warp_modules
from lsw.kernels import types

SOURCE = Path(lsw.__file__).parent


def _kernel_modules_in_source() -> set:
    """Warp module names of the lsw files that define kernels: the module named with ``module=...`` (the
    rasterizer's), else the file's Python module name."""
    names = set()
    for p in SOURCE.rglob("*.py"):
        text = p.read_text()
        if "@wp.kernel" not in text:
            continue
        explicit = re.findall(r"@wp\.kernel\(module=(\w+)", text)
        names |= {getattr(types, e) for e in explicit}
        if re.search(r"@wp\.kernel(?!\(module=)", text):
            names.add(".".join(p.relative_to(SOURCE.parent).with_suffix("").parts))
    return names


def test_every_kernel_module_is_compiled():
    got = {m.name for m in lsw_warp_modules("cpu")}
    assert got == _kernel_modules_in_source()
    assert {types.RASTER_MODULE, "lsw.kernels.ssim", "lsw.slam.frontend.mapping_step", "lsw.io.synthetic"} <= got
    assert "lsw.kernels.warp_lanes" not in got      # functions only: compiled into the modules calling them


def test_lsw_warmup_reports_every_module(capsys):
    from lsw.cli import main
    assert main(["warmup", "--device", "cpu", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    n = len(lsw_warp_modules("cpu"))
    assert f"{n} modules ready on cpu" in out
    assert re.search(r"lsw_raster\s+\d+\.\d\d s", out)
