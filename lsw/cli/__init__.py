"""The ``lsw`` command line: argument parsing and printing only; the work is in the library.

Each sub-command lives in its own module exposing ``add_parser(subparsers)`` and ``run(args) -> int``.
``-q/--quiet`` and ``-v/--verbose`` are accepted before or after the sub-command; log lines and progress
bars go through lsw.io.console, so a log line never cuts a bar.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from lsw.io.console import NORMAL, QUIET, VERBOSE, setup_logging

# sub-command name -> module under lsw.cli
_COMMANDS = {
    "demo": "run",      # lsw demo: synthetic loop scene, SLAM, metrics
    "run": "run",       # lsw run DATASET --out DIR
    "synth": "synth",   # lsw synth OUT --size ...
    "pgo": "pgo",       # lsw pgo IN.g2o OUT.g2o
    "eval": "eval",     # lsw eval RUN_DIR
    "batch": "batch",   # lsw batch SPEC.yaml --out DIR
    "view": "view",     # lsw view RUN_DIR: the map in a browser (lsw[viz])
    "config": "config",  # lsw config show PRESET / keys / presets
    "inspect": "inspect",  # lsw inspect RECORDING|DIR: topics / kind, and what lsw would use
    "calibrate": "calibrate",   # lsw calibrate DATASET: fit the colour camera, write color_camera.yaml
    "warmup": "warmup",  # lsw warmup: compile the Warp kernels ahead of the first run
}


def quiet_warp() -> None:
    """No Warp banner or per-module load lines in the command's output (Warp prints module loads at log
    level INFO; ``quiet`` only covers the init banner), and Warp started with its native start-up notes
    (on a machine without an NVIDIA driver: "Warp CUDA warning: Could not find or load the NVIDIA CUDA
    driver", printed by Warp's C library straight to file descriptor 2) kept off the terminal; ``-v``
    shows them. A device that is not there is still an error when a command asks for it."""
    import warp as wp
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if getattr(getattr(wp, "_src", None), "context", None) is not None and wp._src.context.runtime is not None:
        return                                   # already started
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:                              # no file descriptor 2 (an embedding without stderr)
        wp.init()
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _add_verbosity_flags(parser, default) -> None:
    """-q/--quiet and -v/--verbose on ``parser``; sub-command parsers get them with SUPPRESS as default, so
    the flags work before or after the sub-command."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-q", "--quiet", action="store_true", default=default,
                       help="warnings and errors only: no progress bars, no info lines")
    group.add_argument("-v", "--verbose", action="store_true", default=default,
                       help="debug lines (with the logger's name), Warp's messages, tracebacks of errors")


def _subparsers_of(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield sub
                yield from _subparsers_of(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lsw", description="Gaussian-splatting RGB-D SLAM (LoopSplat) in NVIDIA Warp")
    parser.add_argument("--version", action="version", version=f"lsw {importlib.import_module('lsw').__version__}")
    _add_verbosity_flags(parser, False)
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
    for p in _subparsers_of(parser):
        _add_verbosity_flags(p, argparse.SUPPRESS)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quiet and args.verbose:
        parser.error("-q/--quiet and -v/--verbose: give one")
    setup_logging(VERBOSE if args.verbose else QUIET if args.quiet else NORMAL)
    if getattr(args, "uses_warp", True):   # commands that never touch Warp (pgo, config) skip its import (~1 s)
        if args.verbose:
            import warp
            warp.config.quiet = False          # Warp's banner and module loads too
            warp.config.log_level = warp.LOG_INFO
        else:
            quiet_warp()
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
