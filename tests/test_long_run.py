"""scripts/bench_long_run.py: the flatness judgement on made-up curves (a leak fails, noise passes) and one
short run through the script (samples, checkpoint sizes, several submaps, finished submaps off the device).
The long run itself is a benchmark (bench_results/long_run_5000_tiny_cpu.json), not a test."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

_SPEC = importlib.util.spec_from_file_location(
    "bench_long_run", Path(__file__).resolve().parents[1] / "scripts" / "bench_long_run.py")
blr = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(blr)

MIB = 2 ** 20
TOL = {"fds": 1.0, "fds_range": 4.0, "device_mib": 1.0, "host_mib": 4.0, "checkpoint_mib": 2.0}


def _curve(frames=2000, every=10, rss_leak_per_frame=0.0, fd_leak_every=0, ckpt_leak_per_frame=0.0, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for f in range(0, frames, every):
        sub = 1 + f // 200
        map_bytes = sub * 3 * MIB                        # the map grows by design: not a leak
        out.append({"frame": f, "phase": "loop", "submaps": sub, "open_fds": 6 + (f // fd_leak_every if fd_leak_every else 0),
                    "device_mem_bytes": None, "retained": {"host_total": map_bytes},
                    "host_rss_bytes": 300 * MIB + map_bytes + rng.normal(0, 2 * MIB) + rss_leak_per_frame * f,
                    "checkpoint_bytes": (map_bytes + 500 * f + ckpt_leak_per_frame * f) if f >= 100 else 0})
    return out


def test_flat_curve_passes_and_map_growth_is_not_a_leak():
    v = blr.judge(_curve(), 2000, 2, 0.1, TOL)
    assert v["pass"], v
    assert v["steady_from_frame"] == 400
    raw = v["checks"]["host_rss_minus_map"]["raw_rss"]["second_half"]["slope_per_1k_frames"]
    assert raw > 10 * MIB                    # the raw RSS grows with the map ...
    assert abs(v["checks"]["host_rss_minus_map"]["second_half"]["slope_per_1k_frames"]) < 4 * MIB   # ... the rest not
    assert v["second_half_from_frame"] == 1200


def test_leaks_fail():
    assert not blr.judge(_curve(rss_leak_per_frame=20 * 1024), 2000, 2, 0.1, TOL)["checks"]["host_rss_minus_map"]["pass"]
    assert not blr.judge(_curve(fd_leak_every=300), 2000, 2, 0.1, TOL)["checks"]["open_fds"]["pass"]
    v = blr.judge(_curve(ckpt_leak_per_frame=5000), 2000, 2, 0.1, TOL)
    assert not v["checks"]["checkpoint_minus_map"]["pass"] and not v["pass"]


def test_a_ramp_that_settles_passes_a_slow_leak_does_not():
    ramp = [dict(s, host_rss_bytes=s["host_rss_bytes"] + min(s["frame"], 1000) * 40 * 1024) for s in _curve()]
    v = blr.judge(ramp, 2000, 2, 0.1, TOL)
    assert v["checks"]["host_rss_minus_map"]["pass"]
    assert v["checks"]["host_rss_minus_map"]["window"]["slope_per_1k_frames"] > 4 * MIB    # reported, not judged
    slow = blr.judge(_curve(rss_leak_per_frame=6 * 1024), 2000, 2, 0.1, TOL)
    assert not slow["checks"]["host_rss_minus_map"]["pass"]


def test_one_submap_is_not_judged():
    curve = [dict(s, submaps=1) for s in _curve()]
    v = blr.judge(curve, 2000, 2, 0.1, TOL)
    assert not v["pass"] and "fewer than 3 submaps" in v["why"]


def test_short_run_through_the_script(tmp_path):
    out = tmp_path / "long.json"
    rc = blr.main(["--frames", "12", "--checkpoint-every", "3", "--sample-every", "2", "--print-every", "0",
                   "--first-submaps", "1", "--work", str(tmp_path / "work"), "--out", str(out),
                   "--set", "submaps.trigger=interval", "--set", "submaps.interval=4", "--set", "loop.enabled=false",
                   "--set", "tracking.iterations=3", "--set", "mapping.iterations=3",
                   "--set", "mapping.new_submap_iterations=3", "--set", "mapping.keyframe_selection=every",
                   "--set", "mapping.keyframe_every=1", "--set", "run.plot=false"])
    doc = json.loads(out.read_text())
    assert rc in (0, 1) and doc["run"]["frames"] == 12
    assert doc["run"]["submaps"] >= 3 and doc["run"]["submaps_on_device_at_end"] == 0
    loop = [s for s in doc["curve"] if s["phase"] == "loop"]
    assert [s["frame"] for s in loop] == list(range(0, 12, 2))
    assert all(s["open_fds"] > 0 and s["host_rss_bytes"] > 0 for s in loop)
    assert loop[0]["checkpoint_bytes"] == 0 and all(s["checkpoint_bytes"] > 0 for s in loop if s["frame"] >= 4)
    assert loop[-1]["retained"]["host_gaussians"] > 0            # finished submaps' Gaussians on the host
    assert set(doc["judgement"]["checks"]) >= {"open_fds", "host_rss_minus_map", "checkpoint_minus_map"}
    assert not (tmp_path / "work" / "runs").exists() or not any((tmp_path / "work" / "runs").iterdir())
    again = tmp_path / "again.json"
    blr.main(["--rejudge", str(out), "--first-submaps", "2", "--out", str(again)])
    redo = json.loads(again.read_text())
    assert redo["judgement_at_run"] == doc["judgement"] and redo["judgement"]["first_submaps"] == 2
    assert redo["curve"] == doc["curve"]



def test_max_seconds_stops_the_run_and_judges_what_ran(tmp_path):
    """--max-seconds: the run stops at the first frame after the limit and the JSON (curve, judgement, the
    frame it stopped at) is still written — a long run given a fixed budget loses nothing it measured."""
    out = tmp_path / "long.json"
    rc = blr.main(["--frames", "12", "--sample-every", "2", "--print-every", "0", "--max-seconds", "1e-9",
                   "--work", str(tmp_path / "work"), "--out", str(out),
                   "--set", "loop.enabled=false", "--set", "mapping.iterations=2",
                   "--set", "mapping.new_submap_iterations=2", "--set", "run.plot=false"])
    doc = json.loads(out.read_text())
    assert rc == 1 and not doc["judgement"]["pass"]                 # one frame: nothing steady to judge
    assert doc["run"]["stopped_at_frame"] == 1 and doc["run"]["frames"] == 1
    assert doc["run"]["frames_requested"] == 12 and doc["run"]["ate_rmse_m"] is None
    assert [s["frame"] for s in doc["curve"] if s["phase"] == "loop"] == [0, 1]


def test_heap_stats_count_live_allocations():
    """lsw.io.host_memory (glibc): heap_stats' in-use bytes follow a live allocation, mapped or not (what
    bench_long_run judges); release_free_heap answers. Elsewhere both are None / False."""
    from lsw.io import host_memory as hm
    if hm.heap_stats() is None:
        assert hm.release_free_heap() is False
        return
    for size in (64 << 10, 8 << 20):                # a heap block and (by default) a mapped one
        before = hm.heap_stats()["in_use_bytes"]
        block = np.ones(size, np.uint8)
        assert hm.heap_stats()["in_use_bytes"] - before >= size
        del block
        assert hm.heap_stats()["in_use_bytes"] - before < size
    assert isinstance(hm.release_free_heap(), bool)
    assert all(isinstance(v, int) and v >= 0 for v in hm.heap_stats().values())
