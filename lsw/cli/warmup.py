"""``lsw warmup [--device D] [--workers N]``: compile every Warp module of lsw for a device into Warp's kernel
cache ahead of the first run, in parallel (``warp.load_module`` per module on a thread pool: code generation
takes turns, the C++/CUDA compilers run side by side).

A fresh machine otherwise pays the compilation inside its first ``lsw run`` / ``lsw eval`` (Warp compiles a
module on the first launch of any of its kernels); afterwards every process loads the modules from the cache
(``WARP_CACHE_PATH`` or ``~/.cache/warp/<version>``), also across Python processes and users of that folder.
Not run automatically: on the 2-core CPU it was measured on, compiling every kernel module of lsw.kernels
and lsw.slam side by side at the start of ``lsw run`` made a cold tiny run slower (92 s against 67 s:
the run itself compiles the 8 modules it uses, one after the other, and two cores buy little parallelism).
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import sys
import time

# lsw packages whose modules define Warp kernels (lsw.viz / lsw.cli / lsw.batch define none)
_PACKAGES = ("lsw.kernels", "lsw.slam", "lsw.eval", "lsw.io")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("warmup", help="compile lsw's Warp kernels for a device ahead of the first run",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: cuda:0 when present, "
                                                  "else cpu)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="modules compiled at once (default: the CPU count)")
    p.set_defaults(func=run)


def lsw_warp_modules(device, packages=_PACKAGES) -> list:
    """The Warp modules (warp Module objects) of the lsw ``packages`` that define Warp kernels (modules of
    functions only are compiled into their callers); the rasterizer's module always."""
    import warp._src.context as wp_context
    from lsw.kernels import types
    prefixes = tuple(p + "." for p in packages)
    for pkg_name in packages:
        pkg = importlib.import_module(pkg_name)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=pkg_name + "."):
            importlib.import_module(info.name)
    return [m for name, m in sorted(wp_context.user_modules.items())
            if (name.startswith(prefixes) or name == types.RASTER_MODULE) and m.kernels]


def warm_up(device, workers: int | None = None, packages=_PACKAGES) -> list:
    """Compile (or load from the cache) the Warp modules of ``packages`` for ``device`` on ``workers``
    threads (default: the CPU count): [(module name, seconds)], slowest first."""
    from concurrent.futures import ThreadPoolExecutor

    import warp as wp

    modules = lsw_warp_modules(device, packages)

    def load(module):
        t0 = time.perf_counter()
        wp.load_module(module, device=device, max_workers=0)
        return module.name, time.perf_counter() - t0

    with ThreadPoolExecutor(max_workers=max(1, workers or os.cpu_count() or 1)) as pool:
        timings = list(pool.map(load, modules))
    return sorted(timings, key=lambda t: -t[1])


def run(args) -> int:
    import warp as wp
    wp.init()
    device = str(wp.get_device(args.device if args.device is not None
                               else ("cuda:0" if wp.get_cuda_device_count() else "cpu")))
    if args.workers is not None and args.workers < 1:
        raise ValueError("--workers must be >= 1")
    print(f"lsw warmup: compiling lsw's Warp modules for {device} into {wp.config.kernel_cache_dir} ...",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    timings = warm_up(device, args.workers)
    wall = time.perf_counter() - t0
    for name, s in timings:
        print(f"  {name:42s} {s:7.2f} s")
    print(f"lsw warmup: {len(timings)} modules ready on {device} in {wall:.1f} s (later runs load them from the "
          f"cache)")
    return 0
