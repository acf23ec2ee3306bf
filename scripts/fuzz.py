"""Seeded fuzzing of every file lsw reads from strangers (issue 13).

    python scripts/fuzz.py --cases 5000 --seed 1 --time-limit 10      # long mode, writes bench_results/fuzz.json
    python scripts/fuzz.py --cases 200 --targets ply,g2o --out /tmp/f.json

Targets (``TARGETS``): 3DGS PLY (lsw.io.ply), g2o (lsw.slam.pgo.g2o), YAML configs with ``inherit_from``
(lsw.config) and intrinsics.yaml, the dataset layouts TUM / Replica / ScanNet / 7-Scenes / ScanNet++ /
generic (text indices, poses, json, and their images: opened with ``open_dataset`` and iterated), PNG /
JPEG / TIFF / EXR colour and depth (lsw.io.images), and checkpoints (lsw.slam.checkpoint: raw bytes,
and payloads re-hashed so they reach the unpickler). Each case copies a small valid seed, applies 1-3
mutations drawn from a ``random.Random`` seeded by (seed, target, case) — byte flips, truncations,
inserted/deleted/duplicated chunks, inflated declared counts (PLY ``element vertex 10^9``, g2o vertex ids
up to 10^8 and beyond int64, PNG/JPEG/EXR headers of 10^5 x 10^5 with valid CRCs), wrong types, NaN/inf,
duplicated / reordered / deleted lines and timestamps, mixed colour/depth resolutions, deep nesting and
alias bombs in YAML/JSON — and runs the reader.

Contract (``judge``): a case ends in a result (``ok``), a result with a logged warning (``skip``), or one
``ValueError`` / ``OSError`` whose message is one line and names the file or folder (``error``), within
``--time-limit`` seconds and a traced allocation peak (tracemalloc) and peak-RSS growth of at most
``64 MiB + 256 x the input's bytes``. Anything else is a failure, grouped into classes by
(target, kind, exception type, innermost lsw frame). A case is reproducible from (seed, target, index).
The JSON summary holds the cases run per target and outcome, and every failure class with a count and
its first case (mutations and message).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "fuzz"))
# the lsw tree to fuzz: this checkout, or --lsw-root DIR (e.g. an exported older commit, for a baseline)
sys.path.insert(0, sys.argv[sys.argv.index("--lsw-root") + 1] if "--lsw-root" in sys.argv[:-1] else str(REPO))

from fuzz_harness import fuzz  # noqa: E402
from fuzz_targets import TARGETS  # noqa: E402


def attach_baseline(summary: dict, baseline_path) -> dict:
    """Record in ``summary`` the failure classes of an earlier run (e.g. of the tree before the fixes) and
    which of them this run no longer finds (``fixed_classes``)."""
    base = json.loads(Path(baseline_path).read_text())
    found = sorted(base["failure_classes"])
    summary["baseline"] = {"file": str(baseline_path), "command": base.get("command"), "note": base.get("note"),
                           "cases_run": base["cases_run"], "outcomes": base.get("outcomes"),
                           "distinct_failure_classes": len(found),
                           "failure_classes": {k: {"count": v["count"], "mutations": v["first"]["mutations"],
                                                   "example": v["first"].get("message", "")[:200]}
                                               for k, v in base["failure_classes"].items()}}
    summary["fixed_classes"] = [k for k in found if k not in summary["failure_classes"]]
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Seeded fuzzing of the files lsw reads (see the module doc).")
    ap.add_argument("--cases", type=int, default=2000, help="number of cases (spread over the targets)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per case")
    ap.add_argument("--budget", type=float, default=None, help="stop after this many seconds in all")
    ap.add_argument("--targets", default=None, help=f"comma-separated subset of: {', '.join(TARGETS)}")
    ap.add_argument("--out", default=str(REPO / "bench_results" / "fuzz.json"))
    ap.add_argument("--lsw-root", default=None, help="fuzz the lsw package under this folder instead of this checkout")
    ap.add_argument("--baseline", default=None, help="JSON of an earlier run: record its classes and which are gone")
    ap.add_argument("--note", default=None, help="free text stored in the JSON (e.g. which lsw tree was fuzzed)")
    args = ap.parse_args(argv)
    targets = args.targets.split(",") if args.targets else None
    summary = fuzz(args.cases, args.seed, args.time_limit, targets, args.budget, log_every=500)
    summary["command"] = "python scripts/fuzz.py " + " ".join(argv if argv is not None else sys.argv[1:])
    summary["lsw"] = str(Path(sys.modules["lsw"].__file__).parent) if "lsw" in sys.modules else None
    if args.note:
        summary["note"] = args.note
    if args.baseline:
        attach_baseline(summary, args.baseline)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1, default=str) + "\n")
    o = summary["outcomes"]
    print(f"fuzz: {summary['cases_run']} cases in {summary['wall_s']} s: {o['ok']} ok, {o['skip']} skip, "
          f"{o['error']} clean errors, {o['fail']} failures in {summary['distinct_failure_classes']} classes -> {out}")
    for name, c in sorted(summary["failure_classes"].items(), key=lambda kv: -kv[1]["count"]):
        f = c["first"]
        print(f"  {c['count']:5d}  {name}\n         e.g. case {f['case']} {f['mutations']}: {f.get('message', '')[:160]}")
    return 1 if summary["failure_classes"] else 0


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
