"""scripts/bench_slam.py: spec parsing, helpers, and one end-to-end run on the tiny synthetic scene with
two configs (one child process each, as the benchmark runs them) plus a missing preset (recorded as
skipped). Structure and finite numbers only: 4 tiny frames say nothing about speed or accuracy."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_slam.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_slam", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_parse_specs(bench):
    assert bench.parse_dataset_spec("bench") == {"name": "bench", "path": None, "preset": None}
    assert bench.parse_dataset_spec("k=/data/x:tum") == {"name": "k", "path": "/data/x", "preset": "tum"}
    assert bench.parse_dataset_spec("k=/data/x") == {"name": "k", "path": "/data/x", "preset": None}
    assert bench.parse_dataset_spec("bench=:synthetic-paper")["preset"] == "synthetic-paper"
    with pytest.raises(ValueError, match="unknown dataset"):
        bench.parse_dataset_spec("nowhere")
    assert bench.parse_config_spec("cpu") == {"name": "cpu", "preset": "cpu", "overrides": []}
    c = bench.parse_config_spec("paper={preset}-paper,tracking.iterations=3, mapping.lr_means=1e-4")
    assert c == {"name": "paper", "preset": "{preset}-paper",
                 "overrides": ["tracking.iterations=3", "mapping.lr_means=1e-4"]}
    # a comma inside a value (a YAML list) stays with its key
    assert bench.parse_config_spec("a=tum,x.y=[1,2],z.w=3")["overrides"] == ["x.y=[1,2]", "z.w=3"]
    with pytest.raises(ValueError):
        bench.parse_config_spec("a=,tracking.iterations=3")
    # recorded commands carry no machine paths
    assert bench._command(["--dataset", f"k={bench.REPO}/data", f"{bench.REPO.parent}/shared/x"]) == \
        ["python", "scripts/bench_slam.py", "--dataset", "k=data", "../shared/x"]


def test_memory_flatness_and_stats(bench):
    flat = [{"frame": k, "phase": "loop", "m": 100 + (k < 10) * k} for k in range(0, 100, 5)]
    f = bench.memory_flatness(flat, "m")
    assert f["slope_second_half_bytes_per_1k_frames"] == pytest.approx(0.0)
    assert f["max_first_half_bytes"] == 105 and f["max_second_half_bytes"] == 100
    growing = [{"frame": k, "phase": "loop", "m": 10 * k} for k in range(0, 100, 5)]
    assert bench.memory_flatness(growing, "m")["slope_second_half_bytes_per_1k_frames"] == pytest.approx(1e4)
    assert bench.memory_flatness(flat[:2], "m") is None
    s = bench._stats([1.0, 2.0, 3.0, float("nan"), None])
    assert s["n"] == 3 and s["mean"] == 2.0 and s["total"] == 6.0 and s["max"] == 3.0
    assert bench._stats([])["mean"] is None


def test_registration_timer_wraps_and_restores(bench, monkeypatch):
    import lsw.slam.loop.registration.register as reg

    class Res:
        success = True

    class Sub:
        def __init__(self, i):
            self.id = i

    monkeypatch.setattr(reg, "register_submaps", lambda P, Q, *a, **kw: Res())
    fake = reg.register_submaps
    calls = []
    with bench._registration_timer(calls, lambda: 7) as patched:
        assert patched and reg.register_submaps is not fake
        assert reg.register_submaps(Sub(3), Sub(1), None, None, device="cpu").success
    assert reg.register_submaps is fake
    (c,) = calls
    assert (c["P"], c["Q"], c["frame"], c["success"]) == (3, 1, 7, True) and c["seconds"] >= 0


def test_tiny_end_to_end(bench, tmp_path, device):
    out = tmp_path / "slam.json"
    quick = ["--set", "tracking.iterations=3", "--set", "mapping.iterations=3",
             "--set", "mapping.new_submap_iterations=3", "--set", "mapping.keyframe_every=2",
             "--set", "run.plot=false"]   # the HTML report and plots: seconds per run on a 2-core CPU
    rc = bench.main(["--device", device, "--dataset", "tiny", "--max-frames", "4", "--work", str(tmp_path / "w"),
                     "--out", str(out), "--mem-every", "1", "--warmup", "1", *quick,
                     "--config", "fast=synthetic", "--config", "paper=synthetic,tracking.iterations=4",
                     "--config", "missing={preset}-no-such-preset"])
    assert rc == 0
    d = json.loads(out.read_text())
    for key in ("command", "device", "device_name", "warp_version", "git", "datasets", "runs", "summary", "notes"):
        assert key in d, key
    assert d["command"][:2] == ["python", "scripts/bench_slam.py"]
    assert d["git"]["source_sha1"]["lsw/slam/system.py"] and d["git"]["sources_sha1"]
    (ds,) = d["datasets"]
    assert ds["name"] == "tiny" and ds["generated"] and ds["frames"] == 4 and ds["resolution"] == [64, 48]
    runs = {r["config"]: r for r in d["runs"]}
    assert set(runs) == {"fast", "paper", "missing"}
    assert runs["missing"]["skipped"] and "synthetic-no-such-preset" in runs["missing"]["error"]
    for name in ("fast", "paper"):
        r = runs[name]
        assert "error" not in r, r.get("error")
        assert r["frames"] == 4 and r["keyframes"] == 2 and r["submaps"] >= 1 and r["resolution"] == [64, 48]
        assert r["preset"] == "synthetic" and r["device"] == d["device"]
        for key in ("wall_s", "fps", "fps_excl_warmup", "ate_rmse_m", "keyframe_psnr_db", "peak_host_rss_bytes",
                    "open_s", "frame_loop_s", "finish_s", "metrics_and_outputs_s", "outputs_bytes"):
            assert _finite(r[key]), (name, key, r[key])
        assert r["wall_s"] >= r["frame_loop_s"] > 0 and r["fps"] == pytest.approx(4 / r["wall_s"])
        st = r["stages"]
        assert set(st) >= {"tracking", "mapping", "registration", "pgo", "loop_s", "frame_wall"}
        assert st["tracking"]["per_event"]["n"] == 3 and st["mapping"]["per_event"]["n"] == 2
        for stage in ("tracking", "mapping"):
            for key in ("mean", "p95"):
                assert _finite(st[stage]["per_event"][key]) and _finite(st[stage]["per_frame"][key])
            assert _finite(st[stage]["amortised_s_per_frame"])
        assert st["mapping"]["amortised_s_per_frame"] == pytest.approx(st["mapping"]["total_s"] / 4)
        assert st["registration"]["amortised_s_per_frame"] == st["registration"]["total_s"] / 4
        assert len(r["per_frame"]["tracking_s"]) == 4 and len(r["per_frame"]["wall_s"]) == 4
        curve = [c for c in r["memory_curve"] if c["phase"] == "loop"]
        assert [c["frame"] for c in curve] == [0, 1, 2, 3, 4]
        assert all(_finite(c["host_rss_bytes"]) for c in r["memory_curve"])
        if d["device"].startswith("cuda"):
            assert _finite(r["peak_device_mem_bytes"]) and r["peak_device_mem_bytes"] > 0
        assert r["config_resolved"]["tracking"]["iterations"] == (3 if name == "fast" else 4)
    s = d["summary"]
    assert set(s["per_dataset"]["tiny"]) == {"fast", "paper"}
    cmp = s["fast_vs_paper"]["tiny"]
    assert _finite(cmp["fps_speedup"]) and _finite(cmp["tracking_speedup"])
    assert len(s["skipped_or_failed"]) == 1
    assert not (tmp_path / "w" / "runs").exists() or not any((tmp_path / "w" / "runs").rglob("*.ply"))


def test_summary_targets(bench):
    def run(ds, cfg, ate, fps, track, preset="synthetic"):
        return {"dataset": ds, "config": cfg, "preset": preset, "resolution": [640, 480], "ate_rmse_m": ate,
                "fps": fps, "keyframe_psnr_db": 38.0, "frames": 600,
                "stages": {"tracking": {"per_event": {"mean": track, "p95": track}},
                           "mapping": {"per_event": {"mean": 0.1}, "amortised_s_per_frame": 0.02}}}
    runs = [run("bench", "fast", 0.002, 20.0, 0.015), run("bench", "paper", 0.0024, 2.0, 0.3),
            run("7scenes", "fast", 0.016, 10.0, 0.02, "tum"),
            {"dataset": "kinect", "config": "paper", "skipped": True, "error": "config: no such preset"}]
    datasets = [{"name": "bench", "frames": 600, "frames_total": 600},
                {"name": "7scenes", "frames": 50, "frames_total": 50}]
    s = bench.summarize(runs, datasets, "cuda:0", "NVIDIA H100 80GB HBM3")
    c = s["fast_vs_paper"]["bench"]
    assert c["fast_at_least_as_accurate"] and c["fps_speedup"] == pytest.approx(10.0)
    assert c["tracking_speedup"] == pytest.approx(20.0)
    t = s["targets"]["bench/fast"]
    assert t["h100_fps_ge_15"]["met"] and t["h100_tracking_le_0.02s"]["met"]
    assert t["h100_mapping_le_0.04s_per_frame"]["met"] and t["ate_le_paper_path"]["met"]
    assert s["targets"]["7scenes/fast"]["ate_le_1.5cm"]["met"] is False
    assert s["skipped_or_failed"] == ["kinect/paper: config: no such preset"]
    # elsewhere than on an H100 the GPU targets are recorded but not judged
    s = bench.summarize(runs, datasets, "cuda:0", "NVIDIA H200")
    assert s["targets"]["bench/fast"]["h100_fps_ge_15"]["met"] is None
