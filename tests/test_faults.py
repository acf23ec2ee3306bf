"""Bad input and faults through the real ``lsw run`` (in-process ``lsw.cli.main``): every case ends in a
clear one-line error (exit code != 0, the message names the file or argument, no traceback) or in a
logged skip with a finite trajectory. Scene: the tiny synthetic sequence (64x48, 10 frames), few
iterations, loop closure off (it has its own tests)."""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal

import numpy as np
import pytest

from lsw.cli import main

FAST = ["--config", "synthetic", "--no-progress",
        "--set", "tracking.iterations=3", "--set", "mapping.iterations=3", "--set", "mapping.new_submap_iterations=3",
        "--set", "loop.enabled=false", "--set", "run.plot=false", "--set", "run.save_ply=false"]
N_FRAMES = 10


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("faults") / "tiny", size="tiny", seed=0)


@pytest.fixture
def scene(tiny_scene, tmp_path):
    """A private copy of the tiny scene to damage."""
    return shutil.copytree(tiny_scene, tmp_path / "scene")


def run_lsw(args, out=None, extra=()):
    argv = ["run", *[str(a) for a in args]] + (["--out", str(out)] if out is not None else [])
    argv += FAST + [str(e) for e in extra]
    return main(argv)


def expect_error(capsys, rc, *needles):
    """rc != 0 and exactly one line on stderr naming every needle, no traceback."""
    assert rc not in (0, None)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("INFO", "WARNING"))]
    assert "Traceback" not in err
    assert len(lines) == 1, lines
    assert lines[0].startswith("lsw run: error:"), lines[0]
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


def trajectory(out):
    from lsw.io.trajectory import read_tum_trajectory
    ts, c2w = read_tum_trajectory(out / "trajectory.txt")
    assert np.all(np.isfinite(ts)) and np.all(np.isfinite(c2w))
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == len(ts)
    return ts, c2w, m


def expect_skip(caplog, rc, out, n_frames, *needles):
    """rc 0, a warning naming the needles, a finite trajectory of n_frames poses."""
    assert rc == 0
    text = "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    for n in needles:
        assert str(n) in text, (n, text)
    ts, c2w, m = trajectory(out)
    assert len(ts) == n_frames
    return ts, c2w, m


def depth_png(scene, i):
    import cv2
    return cv2.imread(str(scene / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)


def write_png(path, img):
    import cv2
    assert cv2.imwrite(str(path), img)


def replace_in(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


# ------------------------------------------------------------------------------ folders and files
def test_missing_folder(tmp_path, capsys):
    expect_error(capsys, run_lsw([tmp_path / "nope"], tmp_path / "out"), "nope", "no such folder")


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    expect_error(capsys, run_lsw([tmp_path / "empty"], tmp_path / "out"), "empty", "not a known RGB-D dataset")


def test_missing_image_file_is_skipped(scene, tmp_path, caplog):
    (scene / "rgb" / "000007.png").unlink()
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000007.png", "not found")


def test_corrupt_png_is_skipped(scene, tmp_path, caplog):
    (scene / "rgb" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000003.png")


def test_truncated_depth_png_is_skipped(scene, tmp_path, caplog):
    p = scene / "depth" / "000004.png"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000004.png", "truncated")


def test_truncated_jpeg_is_skipped(scene, tmp_path, caplog):
    import cv2
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(scene / "rgb" / "000002.png")))
    assert ok
    (scene / "rgb" / "000002.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    replace_in(scene / "rgb.txt", "rgb/000002.png", "rgb/000002.jpg")
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000002.jpg", "JPEG")


def test_colour_depth_size_mismatch_is_skipped(scene, tmp_path, caplog):
    import cv2
    d = depth_png(scene, 5)
    write_png(scene / "depth" / "000005.png", cv2.resize(d, (32, 24), interpolation=cv2.INTER_NEAREST))
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000005.png", "32x24")


def test_all_frames_bad(scene, tmp_path, capsys):
    for i in range(N_FRAMES):
        (scene / "rgb" / f"{i:06d}.png").write_bytes(b"not an image")
    expect_error(capsys, run_lsw([scene], tmp_path / "out"), str(scene), "bad frames in a row")


# ------------------------------------------------------------------------------ depth content
@pytest.mark.parametrize("frame", [0, 5])
def test_all_zero_depth_frame(scene, tmp_path, caplog, frame):
    write_png(scene / "depth" / f"{frame:06d}.png", np.zeros((48, 64), np.uint16))
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES,
                f"{frame:06d}.png", "no valid pixel")


def test_depth_65535_is_invalid(scene, tmp_path, caplog):
    """65535 (uint16 saturation, 13.1 m at the TUM scale) is no measurement: a patch of it becomes 0,
    a frame of it has no valid pixel (logged)."""
    from lsw.io.datasets import open_dataset
    d = depth_png(scene, 3)
    d[10:30, 10:40] = 65535
    write_png(scene / "depth" / "000003.png", d)
    write_png(scene / "depth" / "000006.png", np.full((48, 64), 65535, np.uint16))
    ds = open_dataset(scene)
    assert np.all(ds[3].depth[10:30, 10:40] == 0) and ds[3].depth.max() < 13.0
    _, _, m = expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES,
                          "000006.png", "no valid pixel")
    assert m["keyframe_render"]["depth_l1"] < 1.0   # no 13 m depths in the map


def test_depth_nan_inf_negative(scene, tmp_path, caplog):
    """A float32 TIFF depth with NaN / +inf / -inf pixels: those pixels become invalid, the run is finite."""
    import cv2
    from lsw.io.datasets import open_dataset
    d = depth_png(scene, 5).astype(np.float32)
    d[5:20, 5:20] = np.nan
    d[30:40, 30:50] = np.inf
    d[0:3] = -np.inf
    assert cv2.imwrite(str(scene / "depth" / "000005.tiff"), d)
    replace_in(scene / "depth.txt", "depth/000005.png", "depth/000005.tiff")
    f = open_dataset(scene)[5]
    assert np.all(np.isfinite(f.depth)) and np.all(f.depth[5:20, 5:20] == 0) and np.all(f.depth[0:3] == 0)
    assert run_lsw([scene], tmp_path / "out") == 0
    ts, _, _ = trajectory(tmp_path / "out")
    assert len(ts) == N_FRAMES


# ------------------------------------------------------------------------------ timestamps and poses
def test_timestamp_going_backwards_is_skipped(scene, tmp_path, caplog):
    lines = (scene / "rgb.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if "000006.png" in ln)
    lines[k] = "0.010000 rgb/000006.png"
    (scene / "rgb.txt").write_text("\n".join(lines) + "\n")
    ts, _, _ = expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1,
                           "rgb.txt", "does not increase")
    assert np.all(np.diff(ts) > 0)


def _edit_gt(scene, row, fields):
    lines = (scene / "groundtruth.txt").read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    parts = lines[data[row]].split()
    for j, v in fields.items():
        parts[j] = v
    lines[data[row]] = " ".join(parts)
    (scene / "groundtruth.txt").write_text("\n".join(lines) + "\n")


def test_non_finite_gt_pose_is_skipped(scene, tmp_path, caplog):
    _edit_gt(scene, 5, {1: "nan"})
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "not finite")


def test_degenerate_gt_rotation_is_skipped(scene, tmp_path, caplog):
    """A zero quaternion is no rotation (TUM stores quaternions, so this is its non-rigid pose)."""
    _edit_gt(scene, 6, {4: "0", 5: "0", 6: "0", 7: "0"})
    expect_skip(caplog, run_lsw([scene], tmp_path / "out"), tmp_path / "out", N_FRAMES - 1, "000006.png")


def test_non_rigid_gt_matrix_is_skipped(scene, tmp_path, caplog):
    """Matrix poses (generic layout: pose/STEM.txt, 4x4 camera-to-world) that are not rigid are skipped."""
    from lsw.io.trajectory import read_tum_trajectory
    _, gt = read_tum_trajectory(scene / "groundtruth.txt")
    root = tmp_path / "generic"
    for sub in ("rgb", "depth"):
        shutil.copytree(scene / sub, root / sub)
    shutil.copy(scene / "intrinsics.yaml", root / "intrinsics.yaml")
    (root / "pose").mkdir()
    for i, T in enumerate(gt):
        if i == 6:
            T = T.copy()
            T[:3, :3] *= 1.2                      # a scaled rotation
        np.savetxt(root / "pose" / f"{i:06d}.txt", T)
    rc = run_lsw([root], tmp_path / "out")
    expect_skip(caplog, rc, tmp_path / "out", N_FRAMES - 1, "not rigid", "000006.png")


# ------------------------------------------------------------------------------ intrinsics and config
@pytest.mark.parametrize("key,value", [("fx", "0.0"), ("fy", "-52.5")])
def test_bad_focal_length(scene, tmp_path, capsys, key, value):
    replace_in(scene / "intrinsics.yaml", f"{key}: 52.5", f"{key}: {value}")
    expect_error(capsys, run_lsw([scene], tmp_path / "out"), "intrinsics.yaml", "focal")


def test_unknown_config_key(tiny_scene, tmp_path, capsys):
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "out", ["--set", "tracking.iterationz=3"]),
                 "tracking.iterationz", "unknown key")
    y = tmp_path / "bad.yaml"
    y.write_text("inherit_from: synthetic\ntracking:\n  bogus: 1\n")
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "out", ["--config", y]), "bad.yaml", "tracking.bogus")


def test_config_value_of_wrong_type(tiny_scene, tmp_path, capsys):
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "out", ["--set", "tracking.iterations=abc"]),
                 "tracking.iterations", "integer")
    y = tmp_path / "bad.yaml"
    y.write_text("inherit_from: synthetic\nmapping:\n  iterations: [1, 2]\n")
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "out", ["--config", y]), "bad.yaml", "mapping.iterations")


def test_bad_cli_numbers(tiny_scene, tmp_path, capsys):
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "o1", ["--stride", "0"]), "--stride")
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "o2", ["--max-frames", "0"]), "--max-frames")
    expect_error(capsys, run_lsw([tiny_scene], tmp_path / "o3", ["--checkpoint-every", "-1"]), "--checkpoint-every")


def test_second_run_into_same_folder_refuses(tiny_scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_lsw([tiny_scene], out, ["--max-frames", "2"]) == 0
    before = (out / "trajectory.txt").read_bytes()
    capsys.readouterr()
    expect_error(capsys, run_lsw([tiny_scene], out, ["--max-frames", "3"]), str(out), "--overwrite")
    assert (out / "trajectory.txt").read_bytes() == before
    assert run_lsw([tiny_scene], out, ["--max-frames", "3", "--overwrite"]) == 0
    assert len(trajectory(out)[0]) == 3


# ------------------------------------------------------------------------------ runtime faults
def test_single_frame_sequence(tiny_scene, tmp_path):
    assert run_lsw([tiny_scene], tmp_path / "out", ["--max-frames", "1"]) == 0
    ts, c2w, m = trajectory(tmp_path / "out")
    assert len(ts) == 1 and "ate" not in m and m["keyframes"] == 1


def test_out_of_device_memory(tiny_scene, tmp_path, capsys, monkeypatch):
    """Simulated: the CPU allocator fails (Warp's own "Failed to allocate" RuntimeError) from frame 4 on.
    No fallback: a clear one-line message, exit code 1, and the last checkpoint stays resumable."""
    import warp as wp

    import lsw.slam.system as system
    alloc = wp.get_device("cpu").default_allocator
    real_allocate = alloc.allocate
    state = {"fail": False}

    def allocate(size_in_bytes):
        if state["fail"] and size_in_bytes > 1024:
            raise RuntimeError(f"Failed to allocate {size_in_bytes} bytes on device 'cpu'")
        return real_allocate(size_in_bytes)

    real_step = system.SLAM.step

    def step(self, frame):
        state["fail"] = frame.index >= 4
        return real_step(self, frame)

    monkeypatch.setattr(alloc, "allocate", allocate)
    monkeypatch.setattr(system.SLAM, "step", step)
    out = tmp_path / "out"
    try:
        rc = run_lsw([tiny_scene], out, ["--checkpoint-every", "2"])
    finally:
        state["fail"] = False
    line = expect_error(capsys, rc, "out of memory on device cpu", "Failed to allocate", "--resume")
    assert str(out) in line
    monkeypatch.undo()
    from lsw.slam.checkpoint import checkpoint_info
    assert checkpoint_info(out / "checkpoint.pkl")["frames"] == 4
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert len(trajectory(out)[0]) == N_FRAMES


def test_sudden_1m_jump(scene, tiny_scene, tmp_path, caplog):
    """Frames 5.. rendered 1 m to the side of their path: tracking reports frame 5 as a failure (the
    depth-residual jump check; RGB-D odometry cannot re-initialise a 1 m jump at 64x48), the run
    completes with finite, rigid poses; the clean scene has no failure."""
    from lsw.geometry import rigid_error, rotmat_to_quat
    from lsw.io.synthetic import render_frames
    from lsw.io.synthetic_scene import make_scene
    sc = make_scene("tiny", 0)
    c2w = sc.c2w.copy()
    c2w[5:, 0, 3] -= 1.0
    rgb, dep = render_frames(sc, c2w=c2w[5:])
    for k, i in enumerate(range(5, N_FRAMES)):
        write_png(scene / "rgb" / f"{i:06d}.png", np.round(rgb[k][:, :, ::-1] * 255).astype(np.uint8))
        write_png(scene / "depth" / f"{i:06d}.png", np.round(dep[k] * 5000).astype(np.uint16))
    lines = (scene / "groundtruth.txt").read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    rows = [ln for ln in lines if not ln.startswith("#")]
    q = rotmat_to_quat(c2w[:, :3, :3])
    rows = [f"{r.split()[0]} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {w[1]:.9f} {w[2]:.9f} {w[3]:.9f} {w[0]:.9f}"
            for r, T, w in zip(rows, c2w, q)]
    (scene / "groundtruth.txt").write_text("\n".join(head + rows) + "\n")
    converged = ["--set", "tracking.iterations=30", "--set", "mapping.iterations=100",   # the check needs a
                 "--set", "mapping.new_submap_iterations=100"]                          # converged map
    assert run_lsw([scene], tmp_path / "out", converged) == 0
    ts, est, m = trajectory(tmp_path / "out")
    assert len(ts) == N_FRAMES
    assert max(rigid_error(T) for T in est) < 1e-6
    assert np.isfinite(m["ate"]["rmse"])
    assert 5 in m["tracking_failures"]
    assert any("sudden jump" in r.getMessage() for r in caplog.records)
    assert run_lsw([tiny_scene], tmp_path / "clean", converged) == 0
    assert trajectory(tmp_path / "clean")[2]["tracking_failures"] == []


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_saves_state_and_exits_130(tiny_scene, tmp_path, capsys, monkeypatch, signum, code):
    """A real SIGINT (Ctrl-C) or SIGTERM sent to this process during frame 3: the frame completes, the
    state is saved, the partial outputs are written, exit code 128 + signal; --resume finishes the run."""
    import lsw.slam.system as system
    real_step = system.SLAM.step

    def step(self, frame):
        if frame.index == 3:
            os.kill(os.getpid(), signum)
        return real_step(self, frame)

    monkeypatch.setattr(system.SLAM, "step", step)
    out = tmp_path / "out"
    assert run_lsw([tiny_scene], out) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted after 4 frames" in err and "--resume" in err
    ts, _, _ = trajectory(out)                 # partial outputs
    assert len(ts) == 4
    monkeypatch.undo()
    from lsw.slam.checkpoint import checkpoint_info
    assert checkpoint_info(out / "checkpoint.pkl")["frames"] == 4
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert len(trajectory(out)[0]) == N_FRAMES
    assert not (out / "checkpoint.pkl").exists()   # removed once the run finished


def test_resume_errors(tiny_scene, tmp_path, capsys):
    expect_error(capsys, main(["run", "--resume", str(tmp_path / "nope")]), "nope", "no such folder")
    (tmp_path / "done").mkdir()
    expect_error(capsys, main(["run", "--resume", str(tmp_path / "done")]), "checkpoint.pkl")
    (tmp_path / "done" / "checkpoint.pkl").write_bytes(b"LSW-CHECKPOINT\n{\"format\": 1}\n")
    expect_error(capsys, main(["run", "--resume", str(tmp_path / "done")]), "checkpoint.pkl")
    expect_error(capsys, main(["run", str(tiny_scene), "--resume", str(tmp_path / "done")]), "DATASET_DIR")
    expect_error(capsys, main(["run", str(tiny_scene)]), "--out")
