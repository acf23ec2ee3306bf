"""Checkpoint / resume (lsw.slam.checkpoint and ``lsw run --checkpoint-every / --resume``).

Scene: the tiny synthetic sequence with a config that makes 4 submaps of 3 keyframes and closes loops
(3 PGO runs), so the saved state covers finished and active submaps, corrections, the place
recognizer, loop edges and the mapper's RNG. Exact resume is checked bit for bit through the API and,
with a real kill (SIGKILL / SIGINT of a subprocess ``lsw run``), to <= 1e-6 m through the CLI."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lsw.cli import main
from lsw.slam.checkpoint import FORMAT_VERSION, checkpoint_info, load_checkpoint, read_checkpoint, save_checkpoint
from lsw.slam.runner import frames_from

LOOP = ["tracking.iterations=8", "mapping.iterations=5", "mapping.new_submap_iterations=8",
        "mapping.keyframe_every=1", "submaps.trigger=interval", "submaps.interval=3",
        "loop.closure.min_interval=1", "loop.closure.self_similarity_percentile=0.0",
        "loop.closure.overlap_min=0.0", "loop.registration.iterations=10", "loop.registration.top_k=1",
        "run.plot=false"]
CLI = ["--config", "synthetic", "--no-progress"] + [a for kv in LOOP for a in ("--set", kv)]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("ckpt") / "tiny", size="tiny", seed=0)


@pytest.fixture(scope="module")
def setup(scene):
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    return load_config("synthetic", overrides=LOOP), open_dataset(scene)


@pytest.fixture(scope="module")
def reference(setup):
    from lsw.slam.system import SLAM
    cfg, ds = setup
    slam = SLAM(cfg, ds.intrinsics)
    slam.run(ds)
    assert sum(bool(getattr(r, "pgo_ran", False)) for r in slam.loop_reports) >= 1   # loop state is exercised
    assert len(slam.submaps) >= 3
    return slam


@pytest.fixture(scope="module")
def reference_cli(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(["run", str(scene), "--out", str(out), *CLI]) == 0
    return out


def read_traj(path):
    from lsw.io.trajectory import read_tum_trajectory
    return read_tum_trajectory(path)


def run_until(cfg, ds, k):
    from lsw.slam.system import SLAM
    slam = SLAM(cfg, ds.intrinsics)
    for f in ds:
        if f.index >= k:
            break
        slam.step(f)
    return slam


# ------------------------------------------------------------------------------ API
@pytest.mark.parametrize("k", [1, 4, 8])
def test_resume_is_bit_identical(setup, reference, tmp_path, k):
    cfg, ds = setup
    slam = run_until(cfg, ds, k)
    path = save_checkpoint(slam, tmp_path / "ck.pkl")
    del slam
    slam = load_checkpoint(path)
    for f in frames_from(ds, k):
        slam.step(f)
    slam.finish()
    ts_a, a = reference.trajectory()
    ts_b, b = slam.trajectory()
    assert np.array_equal(ts_a, ts_b) and np.array_equal(a, b)
    for sa, sb in zip(reference.submaps, slam.submaps, strict=True):
        assert np.array_equal(sa.T_correction, sb.T_correction)
        ga, gb = sa.host_gaussians(), sb.host_gaussians()
        assert all(np.array_equal(ga[key], gb[key]) for key in ga)


def test_state_round_trip(setup, tmp_path):
    import warp as wp
    cfg, ds = setup
    slam = run_until(cfg, ds, 7)           # 3 submaps finished (loops closed), the active one on the device
    ck = read_checkpoint(save_checkpoint(slam, tmp_path / "ck.pkl", extra={"note": [1, 2]}), device="cpu")
    s = ck.slam
    assert ck.extra == {"note": [1, 2]} and ck.header["frames"] == 7 and ck.header["submaps"] == len(slam.submaps)
    assert s._n_frames == slam._n_frames and s.device == "cpu"
    assert s.mapper.rng.bit_generator.state == slam.mapper.rng.bit_generator.state
    assert s.tracker.running_loss == slam.tracker.running_loss
    assert s.tracker._harness is None and s.tracker._gn is None and s.mapper._harness is None   # rebuilt lazily
    act_a, act_b = slam.submaps[-1].gaussians, s.submaps[-1].gaussians
    assert isinstance(act_b.means, wp.array) and act_b.means.requires_grad == act_a.means.requires_grad
    assert np.array_equal(act_a.means.numpy(), act_b.means.numpy())
    lc_a, lc_b = slam.loop_closer, s.loop_closer
    assert all(x is y for x, y in zip(lc_b.submaps, s.submaps))         # shared references stay shared
    assert len(lc_b.loop_edges) == len(lc_a.loop_edges) >= 1 and lc_b._tried == lc_a._tried
    assert np.array_equal(lc_b.recognizer._vocab, lc_a.recognizer._vocab)
    for sa, sb in zip(slam.submaps, s.submaps):
        assert np.array_equal(sa.T_correction, sb.T_correction)
        assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(sa.keyframe_rgb, sb.keyframe_rgb))
    assert any(x.dtype == np.uint8 for sa in slam.submaps if sa.finished for x in sa.keyframe_rgb)  # 8-bit kept


def test_bad_checkpoint_files(setup, tmp_path):
    cfg, ds = setup
    good = save_checkpoint(run_until(cfg, ds, 1), tmp_path / "good.pkl")
    data = good.read_bytes()
    cases = {"truncated": data[:-100], "foreign": b"\x80\x04hello", "empty": b"",
             "flipped": data[:-10] + bytes([data[-10] ^ 1]) + data[-9:],
             "version": data.replace(b'"lsw_version": "', b'"lsw_version": "9', 1),
             "format": data.replace(f'"format": {FORMAT_VERSION}'.encode(), b'"format": 7', 1)}
    msgs = {"truncated": "truncated", "foreign": "not an lsw checkpoint", "empty": "not an lsw checkpoint",
            "flipped": "checksum", "version": "written by lsw 9", "format": "format version 7"}
    for name, blob in cases.items():
        p = tmp_path / f"{name}.pkl"
        p.write_bytes(blob)
        with pytest.raises(ValueError, match=msgs[name]):
            load_checkpoint(p)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.pkl")


def test_failed_save_keeps_previous_checkpoint(setup, tmp_path, monkeypatch):
    cfg, ds = setup
    slam = run_until(cfg, ds, 2)
    path = save_checkpoint(slam, tmp_path / "ck.pkl")
    before = path.read_bytes()
    slam.step(ds[2])
    slam.unpicklable = lambda: None                    # something that cannot be saved
    with pytest.raises(ValueError, match="cannot be saved"):
        save_checkpoint(slam, path)
    del slam.unpicklable
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):   # a crash between write and rename
        save_checkpoint(slam, path)
    monkeypatch.undo()
    assert path.read_bytes() == before and checkpoint_info(path)["frames"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pkl"]    # no temporary files left


# ------------------------------------------------------------------------------ CLI, real signals
def _start(scene, out, log_path):
    """``lsw run ... --checkpoint-every 1`` in a subprocess (stderr to ``log_path``: no pipe to fill)."""
    env = dict(os.environ, PYTHONHASHSEED="12345")
    with open(log_path, "w") as log:
        return subprocess.Popen([sys.executable, "-m", "lsw", "run", str(scene), "--out", str(out), *CLI,
                                 "--checkpoint-every", "1"], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=log, text=True)


def _wait_for_checkpoint(proc, path, k, timeout=120.0):
    """Poll until the checkpoint of frame >= k is on disk; returns its frame count."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            n = checkpoint_info(path)["frames"]
            if n >= k:
                return n
        except (FileNotFoundError, ValueError):
            pass
        assert proc.poll() is None, f"lsw run ended (rc {proc.returncode}) before the checkpoint of frame {k}"
        time.sleep(0.01)
    proc.kill()
    raise AssertionError(f"no checkpoint of frame {k} after {timeout} s")


def _assert_same_trajectory(ref_dir, out, what):
    ts_a, a = read_traj(ref_dir / "trajectory.txt")
    ts_b, b = read_traj(out / "trajectory.txt")
    assert np.array_equal(ts_a, ts_b), what
    err = float(np.abs(a[:, :3, 3] - b[:, :3, 3]).max())
    assert err <= 1e-6, f"{what}: trajectories differ by {err:.3g} m"
    assert np.abs(a - b).max() <= 1e-6, what


def test_sigkill_at_random_frame_then_resume(scene, reference_cli, tmp_path):
    k = int(np.random.default_rng().integers(2, 8))   # a random frame; printed on failure
    out = tmp_path / "run"
    proc = _start(scene, out, tmp_path / "stderr.txt")
    try:
        n = _wait_for_checkpoint(proc, out / "checkpoint.pkl", k)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    info = checkpoint_info(out / "checkpoint.pkl")       # intact even if the kill hit a save
    assert info["frames"] >= n
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    _assert_same_trajectory(reference_cli, out, f"killed after the checkpoint of frame {k} (saved {info['frames']})")
    assert not (out / "checkpoint.pkl").exists() and not list(out.glob(".checkpoint.pkl.*"))


def test_sigint_then_resume(scene, reference_cli, tmp_path):
    out = tmp_path / "run"
    proc = _start(scene, out, tmp_path / "stderr.txt")
    try:
        _wait_for_checkpoint(proc, out / "checkpoint.pkl", 3)
        proc.send_signal(signal.SIGINT)
        proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = (tmp_path / "stderr.txt").read_text()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    saved = checkpoint_info(out / "checkpoint.pkl")["frames"]
    ts, _ = read_traj(out / "trajectory.txt")            # partial outputs of the frames done
    assert len(ts) == saved and (out / "metrics.json").is_file()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    _assert_same_trajectory(reference_cli, out, f"interrupted after {saved} frames")
