"""The lsw fuzz harness: run seeded cases against the readers and judge each outcome (scripts/fuzz.py is
its command line; tests/fuzz/test_fuzz_inputs.py runs a fixed-seed slice in CI). See scripts/fuzz.py for
the contract."""
from __future__ import annotations

import logging
import os
import random
import resource
import shutil
import signal
import sys
import tempfile
import time
import tracemalloc
import traceback
import warnings
from pathlib import Path

from fuzz_mutators import mutate_file
from fuzz_targets import TARGETS, build_seeds


# ------------------------------------------------------------------------------------------ running
class CaseTimeout(BaseException):
    """Raised in the main thread when a case runs past the time limit (a BaseException: lsw's
    ``except Exception`` handlers do not swallow it)."""


_armed = False     # the alarm raises only while a reader runs (a late signal is then ignored)


def _on_alarm(signum, frame):
    if _armed:
        raise CaseTimeout()


class _WarningCounter(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record):
        self.count += 1


def _where(tb) -> str:
    """The innermost traceback frame inside lsw (file:function), else the innermost frame."""
    frames = traceback.extract_tb(tb)
    inside = [f for f in frames if "/lsw/" in f.filename.replace(os.sep, "/")]
    f = (inside or frames or [None])[-1]
    if f is None:
        return "?"
    name = f.filename.replace(os.sep, "/")
    name = name[name.rindex("/lsw/") + 1:] if "/lsw/" in name else os.path.basename(name)
    return f"{name}:{f.name}"


def judge(exc: BaseException | None, names: list[str], elapsed: float, peak: int, rss_growth: int,
          input_bytes: int, time_limit: float, warnings: int) -> tuple[str, str | None]:
    """(outcome, failure detail) of one case: outcome ok / skip / error, or fail with a class suffix."""
    bound = 64 * 2 ** 20 + 256 * input_bytes
    if isinstance(exc, CaseTimeout) or elapsed > time_limit:
        return "fail", "timeout"
    if isinstance(exc, MemoryError) or peak > bound:
        return "fail", "memory(traced)"
    if rss_growth > bound:
        return "fail", "memory(rss)"
    if exc is None:
        return ("skip" if warnings else "ok"), None
    if not isinstance(exc, (ValueError, OSError)):
        return "fail", f"crash:{type(exc).__name__}"
    msg = str(exc)
    if "\n" in msg.strip():
        return "fail", f"multiline:{type(exc).__name__}"
    if not any(n and n in msg for n in names):
        return "fail", f"unnamed:{type(exc).__name__}"
    return "error", None


def run_case(target: str, index: int, seed: int, seeds: dict, work: Path, time_limit: float) -> dict:
    spec = TARGETS[target]
    r = random.Random(f"{seed}:{target}:{index}")
    case_dir = work / f"{target}-{index}"
    src = seeds[target]
    if src.is_dir():
        shutil.copytree(src, case_dir)
        files = spec["files"](case_dir)
        n_mut = r.choice([1, 1, 2])
        mutations = []
        for _ in range(n_mut):
            rel, kind = r.choice(files)
            mutate = spec.get("mutate_file", mutate_file)
            mutations += [f"{rel}:{m}" for m in mutate(case_dir / rel, kind, r, seeds.get("_images"))]
        entry = case_dir
    else:
        case_dir.mkdir()
        entry = case_dir / src.name
        shutil.copyfile(src, entry)
        mutations = (spec["mutate"](entry, r, seeds) if "mutate" in spec
                     else mutate_file(entry, spec["kind"], r, seeds.get("_images")))
    input_bytes = sum(p.stat().st_size for p in case_dir.rglob("*") if p.is_file())
    names = [str(case_dir)] + [p.name for p in case_dir.rglob("*")]
    counter = _WarningCounter()
    lsw_log = logging.getLogger("lsw")
    lsw_log.addHandler(counter)
    exc = None
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    tracemalloc.reset_peak()
    traced0 = tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    global _armed
    try:
        try:
            _armed = True
            signal.setitimer(signal.ITIMER_REAL, time_limit)
            with warnings.catch_warnings():   # overflow in a norm of 1e308 etc.: the result is what is judged
                warnings.simplefilter("ignore", RuntimeWarning)
                spec["read"](entry)
        finally:
            _armed = False
            signal.setitimer(signal.ITIMER_REAL, 0)
    except BaseException as e:            # noqa: BLE001 — classified below (KeyboardInterrupt re-raised)
        if isinstance(e, KeyboardInterrupt):
            raise
        exc = e
    finally:
        lsw_log.removeHandler(counter)
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - traced0      # allocated during the case
    rss_growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0
    outcome, detail = judge(exc, names, elapsed, peak, rss_growth, input_bytes, time_limit, counter.count)
    shutil.rmtree(case_dir, ignore_errors=True)
    rec = {"target": target, "case": index, "outcome": outcome, "mutations": mutations, "seconds": round(elapsed, 4),
           "peak_traced_bytes": int(peak), "input_bytes": int(input_bytes)}
    if exc is not None:
        rec["message"] = f"{type(exc).__name__}: {str(exc)[:300]}"
        rec["where"] = _where(exc.__traceback__)
    if detail is not None and detail.startswith("memory"):
        rec["message"] = (f"traced peak {peak >> 20} MiB, RSS peak +{rss_growth >> 20} MiB for {input_bytes} input "
                          f"bytes; " + rec.get("message", "no exception"))
    if detail is not None:
        rec["failure_class"] = f"{target}:{detail}@{rec.get('where', '-')}"
    return rec


def _silence_native_stderr() -> int:
    """Point fd 2 at /dev/null (C libraries' messages about corrupt files); returns the saved fd."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    return saved


def fuzz(cases: int, seed: int, time_limit: float, targets: list[str] | None = None, budget_s: float | None = None,
         log_every: int = 0, quiet: bool = True) -> dict:
    """Run ``cases`` cases spread round-robin over ``targets`` (default all); returns the summary dict."""
    targets = list(targets or TARGETS)
    unknown = sorted(set(targets) - set(TARGETS))
    if unknown:
        raise ValueError(f"unknown fuzz target(s) {', '.join(unknown)} (known: {', '.join(TARGETS)})")
    lsw_log = logging.getLogger("lsw")
    old_log = (lsw_log.level, lsw_log.propagate)
    lsw_log.setLevel(logging.WARNING)
    lsw_log.propagate = False       # skips are counted, not printed
    old_alarm = signal.signal(signal.SIGALRM, _on_alarm)
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    stderr_fd = _silence_native_stderr() if quiet else None   # libpng / libtiff print to fd 2
    tracemalloc.start()
    t_start = time.perf_counter()
    per_target = {t: {"cases": 0, "ok": 0, "skip": 0, "error": 0, "fail": 0, "seconds": 0.0} for t in targets}
    classes: dict = {}
    slowest = {"seconds": 0.0}
    peak_max = 0
    run = 0
    try:
        with tempfile.TemporaryDirectory(prefix="lsw_fuzz_") as tmp:
            seeds = build_seeds(Path(tmp) / "seeds", targets)
            work = Path(tmp) / "cases"
            work.mkdir()
            for t in targets:                       # the seeds themselves must read cleanly
                try:
                    TARGETS[t]["read"](seeds[t])
                except (ValueError, OSError):
                    if not TARGETS[t].get("seed_may_fail"):   # EXR: OpenCV may be built without it
                        raise
            for i in range(cases):
                if budget_s is not None and time.perf_counter() - t_start > budget_s:
                    break
                t = targets[i % len(targets)]
                rec = run_case(t, i // len(targets), seed, seeds, work, time_limit)
                run += 1
                per_target[t]["cases"] += 1
                per_target[t][rec["outcome"]] += 1
                per_target[t]["seconds"] = round(per_target[t]["seconds"] + rec["seconds"], 3)
                peak_max = max(peak_max, rec["peak_traced_bytes"])
                if rec["seconds"] > slowest["seconds"]:
                    slowest = {k: rec[k] for k in ("target", "case", "seconds", "mutations")}
                if "failure_class" in rec:
                    c = classes.setdefault(rec["failure_class"], {"count": 0, "first": rec})
                    c["count"] += 1
                if log_every and run % log_every == 0:
                    line = f"fuzz: {run} cases, {len(classes)} failure classes, {time.perf_counter() - t_start:.0f} s\n"
                    os.write(stderr_fd if stderr_fd is not None else 2, line.encode())
    finally:
        lsw_log.setLevel(old_log[0])
        lsw_log.propagate = old_log[1]
        tracemalloc.stop()
        signal.signal(signal.SIGALRM, old_alarm)
        if stderr_fd is not None:
            sys.stderr.flush()
            os.dup2(stderr_fd, 2)
            os.close(stderr_fd)
    return {"seed": seed, "cases_requested": cases, "cases_run": run, "time_limit_s": time_limit,
            "wall_s": round(time.perf_counter() - t_start, 2), "targets": targets, "per_target": per_target,
            "outcomes": {k: sum(p[k] for p in per_target.values()) for k in ("ok", "skip", "error", "fail")},
            "seconds_in_readers": round(sum(p["seconds"] for p in per_target.values()), 2),
            "failure_classes": classes, "distinct_failure_classes": len(classes),
            "peak_traced_bytes_max": int(peak_max), "slowest_case": slowest}
