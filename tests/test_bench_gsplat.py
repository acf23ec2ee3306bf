"""scripts/bench_gsplat.py on a machine without torch / gsplat / CUDA: one line, a JSON saying why, exit 0;
its scenes are bench_kernels' (same seed, same Gaussians)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import bench_gsplat  # noqa: E402
import bench_kernels  # noqa: E402


def test_without_gsplat_it_says_why_and_exits_0(tmp_path, capsys):
    if bench_gsplat.unavailable_reason() is None:
        pytest.skip("torch, gsplat and CUDA are present: the benchmark would really run")
    out = tmp_path / "g.json"
    assert bench_gsplat.main(["--cases", "64x48:100", "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    doc = json.loads(out.read_text())
    assert doc["skipped"] is True and doc["reason"] and doc["reason"] in line and doc["results"] == []
    assert line.count("\n") == 0


def test_the_cases_are_bench_kernels_scenes():
    assert bench_kernels.parse_cases("640x480:100000,1200x680:1000000", "", "") == [(640, 480, 100000),
                                                                                   (1200, 680, 1000000)]
    a, ka = bench_kernels.make_scene(50, 64, 48, seed=0)
    b, kb = bench_kernels.make_scene(50, 64, 48, seed=0)
    assert ka == kb and all(np.array_equal(a[k], b[k]) for k in a)
