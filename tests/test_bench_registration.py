"""scripts/bench_registration.py: CLI parsing, window choice, and one end-to-end run on the tiny scene
(fields and finite numbers only; the tiny scene is too small and too short for accuracy)."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_registration.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_registration", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_parse_config_spec(bench):
    assert bench.parse_config_spec("default:") == ("default", {})
    assert bench.parse_config_spec("plain") == ("plain", {})
    name, ov = bench.parse_config_spec("g2:mode=graph, image_downscale=2,lr_decay=0.1,streams=false,x=none")
    assert name == "g2"
    assert ov == {"mode": "graph", "image_downscale": 2, "lr_decay": 0.1, "streams": False, "x": None}
    assert isinstance(ov["image_downscale"], int) and isinstance(ov["streams"], bool)
    assert bench.parse_value("1e-3") == pytest.approx(1e-3)
    with pytest.raises(ValueError):
        bench.parse_config_spec(":iterations=3")
    with pytest.raises(ValueError):
        bench.parse_config_spec("a:iterations")


def test_make_registration_config(bench):
    cfg = bench.make_registration_config("synthetic", {"iterations": 7, "lr_rotation": 1}, "q")
    assert cfg.iterations == 7 and isinstance(cfg.lr_rotation, float) and cfg.lr_rotation == 1.0
    assert cfg.lr_translation == pytest.approx(0.001)          # the synthetic preset's rate is kept
    with pytest.raises(ValueError, match="no_such_field"):
        bench.make_registration_config("synthetic", {"no_such_field": 1}, "bad")


def test_choose_windows_finds_the_revisit(bench):
    from lsw.io.synthetic_scene import make_trajectory

    gt = make_trajectory("small")                                # 60 frames, one loop
    q, p, cost = bench.choose_windows(gt, 5, 10, 15)
    assert q == [0, 5, 10, 15, 20] and len(p) == len(q)         # reduced to what fits
    assert p[0] >= 20 and p[0] - q[-1] > 15 and p[-1] < 60 and np.isfinite(cost)
    assert min(bench.pose_distance(gt[p], gt[q]).ravel()) < 0.1  # the revisit of the start
    with pytest.raises(ValueError):
        bench.choose_windows(gt[:10], 5, 2, 15)


def test_perturbation_is_rigid_with_the_asked_size(bench):
    from lsw.geometry import rigid_error, rotation_angle_deg

    pivot = np.array([2.0, 1.0, 1.4])
    T = bench.make_perturbation(pivot, 3.0, 1.0, seed=0)
    assert rigid_error(T) < 1e-9
    assert rotation_angle_deg(T[:3, :3]) == pytest.approx(1.0)
    assert np.linalg.norm(T[:3, :3] @ pivot + T[:3, 3] - pivot) == pytest.approx(0.03)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_tiny_end_to_end(bench, tmp_path, device):
    out = tmp_path / "reg.json"
    rc = bench.main(["--device", device, "--size", "tiny", "--scene", str(tmp_path / "scene"),
                     "--out", str(out), "--config", "quick:iterations=20", "--repeat", "1",
                     "--keyframe-every", "2", "--keyframes", "2",
                     "--set", "mapping.iterations=10", "--set", "mapping.new_submap_iterations=10"])
    assert rc == 0
    d = json.loads(out.read_text())
    for key in ("device", "device_name", "warp_version", "image_size", "n_gaussians_P", "n_gaussians_Q",
                "submaps", "perturbation", "T_PQ_true", "results", "scene", "git"):
        assert key in d, key
    assert d["device_name"] and d["warp_version"]
    assert d["image_size"] == [64, 48] and d["scene"]["size"] == "tiny"
    assert d["n_gaussians_P"] > 0 and d["n_gaussians_Q"] > 0
    assert d["submaps"]["Q"]["frames"] == [0, 2] and d["submaps"]["P"]["frames"] == [7, 9]
    assert d["perturbation"]["initial_error"]["rot_err_deg"] == pytest.approx(1.0)
    (r,) = d["results"]
    assert r["name"] == "quick" and "error" not in r
    assert r["config"]["iterations"] == 20 and r["overrides"] == {"iterations": 20}
    assert r["repeat"] == 1 and len(r["seconds"]) == 1 and len(r["runs"]) == 1
    for key in ("seconds_median", "seconds_min", "warmup_s", "rot_err_deg", "t_err_cm", "t_err_cm_at_cameras",
                "residual"):
        assert _finite(r[key]), (key, r[key])
    assert r["seconds_median"] > 0 and r["seconds_min"] <= r["seconds_median"]
    assert isinstance(r["success"], bool) and isinstance(r["message"], str)
    assert r["iterations"] and all(1 <= it <= 20 for it in r["iterations"])
    run = r["runs"][0]
    assert np.all(np.isfinite(np.asarray(run["T_PQ"], float)))
    assert {v["direction"] for v in run["views"]} == {"PQ", "QP"}
