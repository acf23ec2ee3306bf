"""Where and how much ``lsw eval`` / ``lsw batch`` evaluate by default (lsw.eval.eval_defaults): the run's
device, CUDA when present, else the CPU; the paper's amounts on CUDA, scaled-down ones on the CPU; explicit
options as given; the choice printed and written to eval.json."""
from __future__ import annotations

import json
import shutil

import pytest
import warp as wp
from helpers import tiny_lsw_run

from lsw.eval.eval_defaults import (CPU_MAX_ITERATIONS, CPU_MESH_POINTS, CPU_MESH_VIEWS, CPU_MIN_ITERATIONS,
                                    eval_device, eval_plan)

HAS_CUDA = wp.get_cuda_device_count() > 0


def test_device_follows_the_run_then_cuda_then_cpu():
    assert eval_device("cpu", {"device": "cuda:0"}) == ("cpu", "--device")
    assert eval_device(None, {"device": "cpu"}) == ("cpu", "the run's device (metrics.json)")
    dev, why = eval_device(None, {"device": "cuda:0"})
    assert (dev, why) == (("cuda:0", "the run's device (metrics.json)") if HAS_CUDA
                          else ("cpu", "the run used cuda:0; no CUDA device here"))
    dev, why = eval_device(None, {})
    assert dev == ("cuda:0" if HAS_CUDA else "cpu") and why.startswith("no device recorded in metrics.json")
    dev, why = eval_device(None, {"device": "cuda:57"})
    assert dev == ("cuda:0" if HAS_CUDA else "cpu") and "cuda:57" in why


def test_cuda_keeps_the_paper_and_the_cpu_scales_to_the_image():
    gpu = eval_plan("cuda:0", (640, 480))
    assert (gpu.refine_iterations, gpu.mesh_views, gpu.mesh_points) == (30000, 1000, 200000)
    assert set(gpu.defaults.values()) == {"the paper's"}
    tiny, small, full = (eval_plan("cpu", s) for s in ((64, 48), (160, 120), (640, 480)))
    assert tiny.refine_iterations == 391 and small.refine_iterations == full.refine_iterations == CPU_MIN_ITERATIONS
    assert eval_plan("cpu", (8, 6)).refine_iterations == CPU_MAX_ITERATIONS
    assert (tiny.mesh_views, tiny.mesh_points) == (CPU_MESH_VIEWS, CPU_MESH_POINTS)
    assert "64x48" in tiny.defaults["refine_iterations"] and "30000" in tiny.defaults["refine_iterations"]
    explicit = eval_plan("cpu", (64, 48), refine_iterations=30000, mesh_views=1000, mesh_points=200000)
    assert (explicit.refine_iterations, explicit.mesh_views, explicit.mesh_points) == (30000, 1000, 200000)
    assert explicit.defaults == {}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    scene, out, _, _ = tiny_lsw_run(tmp_path_factory.mktemp("evaldefaults"))
    return scene, out


def test_lsw_eval_prints_and_records_the_choice(tiny_run, tmp_path, capsys):
    """A CPU run evaluated without --device / amounts: on the CPU (the run's device), CPU defaults."""
    from lsw.cli import main
    scene, run = tiny_run
    d = tmp_path / "a"
    shutil.copytree(run, d)
    assert json.loads((d / "metrics.json").read_text())["device"] == "cpu"
    assert main(["eval", str(d), "--dataset", str(scene), "--voxel-size", "0.03", "--no-lpips", "--no-report",
                 "--mesh-points", "3000", "--mesh-views", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"lsw eval: {d} on cpu (the run's device (metrics.json))" in printed
    assert "refine_iterations (default)" in printed and "391: CPU default" in printed
    tab = json.loads((d / "eval.json").read_text())
    assert tab["device"] == "cpu" and tab["device_source"] == "the run's device (metrics.json)"
    assert tab["defaults"]["refine_iterations"]["value"] == 391 and set(tab["defaults"]) == {"refine_iterations"}
    ev = json.loads((d / "metrics.json").read_text())["eval"]
    assert ev["refine"]["iterations"] == 391 and "the first iterations" in ev["defaults"]["refine_iterations"]["rule"]
    assert "refine_iterations = 391" in (d / "eval.md").read_text()


def test_a_batch_spec_leaves_the_amounts_to_the_device_or_sets_them(tmp_path):
    from lsw.batch.spec import parse_spec
    (tmp_path / "seq").mkdir()
    spec = parse_spec({"datasets": ["seq"]}, base=tmp_path)
    assert {k: spec.eval[k] for k in ("refine_iterations", "mesh_views", "mesh_points")} == dict.fromkeys(
        ("refine_iterations", "mesh_views", "mesh_points"))
    spec = parse_spec({"datasets": ["seq"], "eval": {"refine_iterations": 30000, "mesh_views": None}}, base=tmp_path)
    assert spec.eval["refine_iterations"] == 30000 and spec.eval["mesh_views"] is None
    with pytest.raises(ValueError, match="eval.refine_iterations: must be an integer >= 0"):
        parse_spec({"datasets": ["seq"], "eval": {"refine_iterations": -1}}, base=tmp_path)
