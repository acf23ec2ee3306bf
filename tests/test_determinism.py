"""Determinism on CPU: the same inputs and seed give a bit-identical trajectory and map, in one process
and across processes (a different PYTHONHASHSEED, so no set/dict order of strings leaks into results);
a different ``run.seed`` changes the run (the seed is really used). Why GPU runs differ: see the
docstring of lsw.slam.checkpoint."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lsw.cli import main

# 4 submaps of 3 keyframes, loops closed (PGO), several keyframes per submap (the mapper's RNG draws)
LOOP = ["tracking.iterations=8", "mapping.iterations=5", "mapping.new_submap_iterations=8",
        "mapping.keyframe_every=1", "submaps.trigger=interval", "submaps.interval=3",
        "loop.closure.min_interval=1", "loop.closure.self_similarity_percentile=0.0",
        "loop.closure.overlap_min=0.0", "loop.registration.iterations=10", "loop.registration.top_k=1",
        "run.plot=false"]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("det") / "tiny", size="tiny", seed=0)


def run_api(scene, overrides=()):
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    cfg = load_config("synthetic", overrides=LOOP + list(overrides))
    ds = open_dataset(scene)
    slam = SLAM(cfg, ds.intrinsics)
    slam.run(ds)
    return slam


def test_two_runs_bit_identical(scene):
    a, b = run_api(scene), run_api(scene)
    assert sum(bool(getattr(r, "pgo_ran", False)) for r in a.loop_reports) >= 1
    ta, tb = a.trajectory()[1], b.trajectory()[1]
    assert np.array_equal(ta, tb), f"max difference {np.abs(ta - tb).max():.3g}"
    for sa, sb in zip(a.submaps, b.submaps, strict=True):
        assert np.array_equal(sa.T_correction, sb.T_correction)
        ga, gb = sa.host_gaussians(), sb.host_gaussians()
        assert all(np.array_equal(ga[k], gb[k]) for k in ga)
    assert [r.tracking_loss for r in a.results[1:]] == [r.tracking_loss for r in b.results[1:]]


def test_seed_changes_the_run(scene):
    a, b = run_api(scene), run_api(scene, ["run.seed=1"])
    assert not np.array_equal(a.trajectory()[1], b.trajectory()[1])


def test_across_processes_bit_identical(scene, tmp_path):
    cli = ["--config", "synthetic", "--no-progress"] + [x for kv in LOOP for x in ("--set", kv)]
    assert main(["run", str(scene), "--out", str(tmp_path / "a"), *cli]) == 0
    env = dict(os.environ, PYTHONHASHSEED="4242")
    p = subprocess.run([sys.executable, "-m", "lsw", "run", str(scene), "--out", str(tmp_path / "b"), *cli],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    # trajectory.txt holds repr() floats: equal text = bit-identical poses
    assert (tmp_path / "a" / "trajectory.txt").read_text() == (tmp_path / "b" / "trajectory.txt").read_text()
    for ply in sorted((tmp_path / "a" / "submaps").glob("*.ply")):
        assert ply.read_bytes() == (tmp_path / "b" / "submaps" / ply.name).read_bytes(), ply.name
