"""Mapping that overlaps tracking (``mapping.overlap``, lsw.slam.frontend.mapping_job).

The stage driver on fakes (no Warp): ``poll`` never blocks on a stage that is not ready, ``wait`` and
``drive`` run to the end. Then the tiny synthetic sequence with a keyframe every 3 frames and
``overlap_frames`` 2: an update is swapped in exactly at keyframe + 2 (or at the next keyframe), runs are
repeatable, a checkpoint taken while an update is pending resumes bit for bit, and the trajectory stays
as accurate as the synchronous mapper's. ``LSW_TEST_DEVICE=cuda:0`` runs them on a GPU (the job's own
CUDA stream, tracking on a high-priority one)."""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lsw.slam.checkpoint import load_checkpoint, save_checkpoint
from lsw.slam.frontend.mapping_job import MappingJob, drive
from lsw.slam.runner import frames_from

BASE = ["tracking.iterations=8", "mapping.iterations=6", "mapping.new_submap_iterations=10",
        "mapping.keyframe_selection=every", "mapping.keyframe_every=3", "submaps.trigger=interval",
        "submaps.interval=100", "loop.enabled=false", "run.plot=false",
        "run.deterministic=true"]       # CUDA: repeatable runs (no effect on the CPU, which always is)
OVERLAP = BASE + ["mapping.overlap=true", "mapping.overlap_frames=2"]


# ----------------------------------------------------------------------------- the stage driver
def _stages(log, gate, pool):
    log.append("a")
    fut = pool.submit(gate.wait, 10.0)
    yield fut
    log.append("b")
    yield None
    log.append("c")
    return 42


def test_poll_does_not_block_on_a_pending_stage():
    log, gate = [], threading.Event()
    with ThreadPoolExecutor(1) as pool:
        job = MappingJob(_stages(log, gate, pool))
        assert job.poll() is False and log == ["a"]          # the worker's future is not done: no block
        assert job.poll() is False and log == ["a"]
        gate.set()
        assert job.wait() == 42 and log == ["a", "b", "c"] and job.done


def test_drive_runs_to_the_end():
    log, gate = [], threading.Event()
    gate.set()
    with ThreadPoolExecutor(1) as pool:
        assert drive(_stages(log, gate, pool)) == 42 and log == ["a", "b", "c"]


def test_a_failing_stage_raises_from_wait():
    def bad():
        yield None
        raise ValueError("stage failed")
    job = MappingJob(bad())
    with pytest.raises(ValueError, match="stage failed"):
        job.wait()
    assert job.done


# ----------------------------------------------------------------------------- in a run
@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from lsw.io.datasets import open_dataset
    from lsw.io.synthetic import generate_sequence
    return open_dataset(generate_sequence(tmp_path_factory.mktemp("ov") / "tiny", size="tiny", seed=0))


def _run(ds, overrides, device, stop=None):
    from lsw.config import load_config
    from lsw.slam.system import SLAM
    slam = SLAM(load_config("synthetic", overrides=overrides), ds.intrinsics, device=device)
    for f in ds:
        if stop is not None and f.index >= stop:
            return slam
        slam.step(f)
    slam.finish()
    return slam


@pytest.fixture(scope="module")
def overlapped(ds, device):
    return _run(ds, OVERLAP, device)


def test_updates_are_swapped_in_at_their_frame(overlapped):
    res = overlapped.results
    kf = [j for j, r in enumerate(res) if r.is_keyframe]
    assert kf[:3] == [0, 3, 6]
    due = set(kf) | {k + 2 for k in kf[1:]}
    changed = {j for j in range(1, len(res)) if res[j].n_gaussians != res[j - 1].n_gaussians}
    assert changed <= due, (changed, due)
    assert changed & {k + 2 for k in kf[1:]}                 # the lagged swap did happen
    assert all(r.tracked for r in res)


def test_overlap_runs_repeat_and_differ_from_the_synchronous_mapper(ds, overlapped, device):
    again = _run(ds, OVERLAP, device)
    assert np.array_equal(overlapped.trajectory()[1], again.trajectory()[1])
    sync = _run(ds, BASE, device)
    assert not np.array_equal(overlapped.trajectory()[1], sync.trajectory()[1])   # tracked on the older map
    from lsw.eval.metrics import ate
    gt = np.stack([f.c2w_gt for f in ds])
    e_ov, e_sync = ate(overlapped.trajectory()[1], gt)["rmse"], ate(sync.trajectory()[1], gt)["rmse"]
    assert e_ov < max(1.5 * e_sync, 0.01), (e_ov, e_sync)


def test_checkpoint_while_an_update_is_pending_resumes_bit_identical(ds, overlapped, tmp_path, device):
    slam = _run(ds, OVERLAP, device, stop=4)                         # keyframe 3's update pending until frame 5
    assert slam._pending is not None and "job" in slam._pending
    path = save_checkpoint(slam, tmp_path / "ck.pkl")
    assert slam._pending is not None                         # saving does not swap it in early
    slam = load_checkpoint(path)
    assert "result" in slam._pending and slam._pending["apply_at"] == 5
    for f in frames_from(ds, 4):
        slam.step(f)
    slam.finish()
    assert np.array_equal(overlapped.trajectory()[1], slam.trajectory()[1])
    ga, gb = overlapped.submaps[-1].host_gaussians(), slam.submaps[-1].host_gaussians()
    assert all(np.array_equal(ga[k], gb[k]) for k in ga)
