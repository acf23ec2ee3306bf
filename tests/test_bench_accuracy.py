"""scripts/bench_accuracy.py on the tiny synthetic sequence (lsw synth --size tiny): every method's record, the
references, a missing peer reported and skipped, and lsw.eval.metrics.trajectory_errors on known trajectories.
Structure and exact cases only: 4 tiny frames say nothing about accuracy or speed."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from lsw.eval.metrics import trajectory_errors
from lsw.geometry import make_pose, so3_exp

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_accuracy.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_accuracy", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("acc") / "tiny", size="tiny", seed=0, device="cpu")


def _path(n=60):
    return np.stack([make_pose(so3_exp([0, 0.01 * i, 0]), [0.02 * i, 0.1 * np.sin(i / 9), 0]) for i in range(n)])


def test_trajectory_errors_exact_cases():
    gt = _path()
    T = make_pose(so3_exp([0.1, -0.2, 0.3]), [1.0, 2.0, 3.0])
    moved = T @ gt
    r = trajectory_errors(moved, gt)
    assert r["ate_rigid"]["rmse"] < 1e-9 and r["drift"]["trans_rmse"] < 1e-9 and r["drift"]["window"] == 30
    scaled = gt.copy()
    scaled[:, :3, 3] *= 0.5
    r = trajectory_errors(scaled, gt, segment=25)
    assert r["ate_sim3"]["rmse"] < 1e-9 and abs(r["ate_sim3"]["scale"] - 2.0) < 1e-9 and r["ate_rigid"]["rmse"] > 0.1
    assert [s["start"] for s in r["segments"]] == [0, 25, 50] and r["segments"][-1]["end"] == 60
    assert all(abs(s["local_scale"] - 2.0) < 1e-9 for s in r["segments"])
    drift = gt.copy()   # a constant 1 mm per frame error along x: drift over 30 frames = 3 cm
    drift[:, 0, 3] += 0.001 * np.arange(len(gt))
    r = trajectory_errors(drift, gt)
    assert abs(r["drift"]["trans_rmse"] - 0.03) < 2e-3
    with pytest.raises(ValueError):
        trajectory_errors(gt[:2], gt[:2])


def test_bench_on_tiny(bench, tiny, tmp_path, capsys):
    out = tmp_path / "acc.json"
    assert bench.main(["--datasets", f"tiny={tiny}", "--methods", "lsw-fast,lsw-paper,opencv,open3d",
                       "--max-frames", "4", "--set", "tracking.iterations=2", "--set", "mapping.iterations=2",
                       "--window", "2", "--segment", "3", "--trajectories", str(tmp_path / "traj"),
                       "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    d = doc["datasets"]["tiny"]
    assert d["frames"] == 4 and d["references"] == ["gt"]
    for m in ("lsw-fast", "lsw-paper", "opencv"):
        r = d["methods"][m]
        acc = r["accuracy"]["gt"]
        assert acc["frames"] == 4 and math.isfinite(acc["ate_rigid"]["rmse"]) and math.isfinite(r["fps"])
        assert acc["drift"]["window"] == 2 and [s["start"] for s in acc["segments"]] == [0, 3]
        assert (tmp_path / "traj" / f"tiny_{m}.txt").is_file()
    assert d["methods"]["lsw-fast"]["preset"] == "synthetic" and d["methods"]["lsw-paper"]["preset"] == "synthetic-paper"
    assert d["methods"]["lsw-fast"]["keyframe_depth_l1_m"] >= 0
    o3d = d["methods"]["open3d"]
    assert "skipped" in o3d or math.isfinite(o3d["accuracy"]["gt"]["ate_sim3"]["rmse"])
    assert "| tiny | lsw-fast tracking.iterations=2 mapping.iterations=2 | gt |" in capsys.readouterr().out
    assert bench.main(["--table", str(out)]) == 0 and "| tiny | opencv | gt |" in capsys.readouterr().out


def test_missing_peer_is_skipped_with_one_line(bench, tiny, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "open3d", None)      # import open3d -> ImportError
    out = tmp_path / "acc.json"
    assert bench.main(["--datasets", f"tiny={tiny}", "--methods", "open3d,opencv", "--max-frames", "4",
                       "--out", str(out)]) == 0
    d = json.loads(out.read_text())["datasets"]["tiny"]["methods"]
    assert 'pip install "lsw[bench]"' in d["open3d"]["skipped"] and "accuracy" in d["opencv"]
    err = [ln for ln in capsys.readouterr().err.splitlines() if "open3d: skipped" in ln]
    assert len(err) == 1


def test_reference_pgt_file_is_read(bench, tiny, tmp_path):
    import shutil

    from lsw.io.datasets import open_dataset
    from lsw.io.trajectory import write_tum_trajectory

    folder = tmp_path / "withpgt"
    shutil.copytree(tiny, folder)
    ds = open_dataset(folder)
    write_tum_trajectory(folder / bench.PGT_FILE, ds.timestamps, ds.gt_poses)
    refs = bench.references(open_dataset(folder))
    assert sorted(refs) == ["gt", "sfm-pgt"] and len(refs["sfm-pgt"][0]) == len(ds)
    with pytest.raises(SystemExit, match="unknown method"):
        bench.main(["--datasets", f"t={folder}", "--methods", "nope"])
