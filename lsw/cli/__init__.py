"""The ``lsw`` command line: argument parsing and printing only; the work is in the library.

Each sub-command lives in its own module exposing ``add_parser(subparsers)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# sub-command name -> module under lsw.cli
_COMMANDS = {
    "demo": "run",      # lsw demo: synthetic loop scene, SLAM, metrics
    "run": "run",       # lsw run DATASET --out DIR
    "synth": "synth",   # lsw synth OUT --size ...
    "pgo": "pgo",       # lsw pgo IN.g2o OUT.g2o
    "eval": "eval",     # lsw eval RUN_DIR
    "batch": "batch",   # lsw batch SPEC.yaml --out DIR
    "view": "view",     # lsw view RUN_DIR: the map in a browser (lsw[viz])
    "warmup": "warmup",  # lsw warmup: compile the Warp kernels ahead of the first run
}


def quiet_warp() -> None:
    """No Warp banner or per-module load lines in the command's output (Warp 1.19 prints module loads
    at log level INFO; ``quiet`` only covers the init banner)."""
    import warp as wp
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lsw", description="Gaussian-splatting RGB-D SLAM (LoopSplat) in NVIDIA Warp")
    parser.add_argument("--version", action="version", version=f"lsw {importlib.import_module('lsw').__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    seen = set()
    for mod_name in _COMMANDS.values():
        if mod_name in seen:
            continue
        seen.add(mod_name)
        try:
            mod = importlib.import_module(f"lsw.cli.{mod_name}")
        except ModuleNotFoundError as exc:  # a command whose module is not there yet
            if exc.name != f"lsw.cli.{mod_name}":
                raise
            continue
        mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not args.verbose and getattr(args, "uses_warp", True):
        quiet_warp()  # commands that never touch Warp (pgo) set uses_warp=False and skip its import (~1 s)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, PermissionError, OSError) as exc:
        # user mistakes and bad input: one clear line, no traceback (use -v for one)
        if args.verbose:
            raise
        print(f"lsw {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
