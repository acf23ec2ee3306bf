"""Recordings (ROS 1 / ROS 2 sqlite3 / MCAP bags, RealSense SDK layout) read back frame-exact against the
folder they were written from, through ``lsw run`` / ``lsw eval`` / resume, and each kind of damage."""
from __future__ import annotations

import json
import logging
import shutil
import signal
import sys

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from helpers import fast_recording_run  # noqa: E402
from lsw.cli import main  # noqa: E402
from lsw.io.datasets import BadFrameError, open_dataset  # noqa: E402
from lsw.io.recordings.writer import write_bag  # noqa: E402

SCALE = 5000.0          # the synthetic scene's depth units per metre, written as is (lossless)
INPUT = {"depth_scale": SCALE, "gt_topic": "/ground_truth/pose"}
T0 = 1.0                # message time = frame timestamp + T0 seconds
FAST = fast_recording_run(SCALE)

LOSSLESS = {
    "ros1-raw": dict(name="raw.bag"),
    "sqlite3-bgr8-32FC1": dict(name="sq", storage="sqlite3", color="bgr8", depth="32FC1"),
    "mcap-png-compressedDepth": dict(name="mc", storage="mcap", color="png", depth="compressedDepth"),
    "ros1-unregistered-tf": dict(name="unreg.bag", registered=False),
    "realsense": dict(name="rs.bag", layout="realsense"),
}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("rec") / "tiny", size="tiny", seed=0)


@pytest.fixture(scope="module")
def folder(scene):
    return open_dataset(scene)


@pytest.fixture(scope="module")
def bags(folder, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for key, kw in LOSSLESS.items():
        kw = dict(kw)
        out[key] = write_bag(folder, root / kw.pop("name"), depth_scale=SCALE, t0=T0, **kw)
    return out


def _same_frames(a, b, color_camera=None, intrinsics=None):
    """``b`` (read from a bag) is the folder frame ``a``: depth bit for bit; colour bit for bit, or, for
    separate cameras, the folder colour registered onto the depth camera by the same function."""
    expect = a.rgb
    if color_camera is not None:
        from lsw.io.color_registration import register_color
        expect = register_color(a.rgb, a.depth, intrinsics, color_camera)[0]
    assert np.array_equal(expect, b.rgb) and np.array_equal(a.depth, b.depth)


@pytest.mark.parametrize("key", list(LOSSLESS))
def test_lossless_recording_is_the_folder_frame_for_frame(key, bags, folder):
    ds = open_dataset(bags[key], input=INPUT)
    assert len(ds) == len(folder) and ds.intrinsics == folder.intrinsics
    assert ds.pairing["unpaired_color"] == 0 and ds.pairing["unpaired_depth"] == 0
    streamed = list(ds)                                       # one pass in file order
    for f, s in zip(folder, streamed):
        _same_frames(f, s, ds.color_camera, ds.intrinsics)
        assert s.timestamp == pytest.approx(f.timestamp + T0, abs=1e-6)
    _same_frames(folder[7], ds[7], ds.color_camera, ds.intrinsics)           # random access through the bag's index
    np.testing.assert_allclose(ds.gt_poses, folder.gt_poses, atol=1e-12)
    expect_kind = "realsense" if key == "realsense" else "rosbag"
    assert ds.kind == expect_kind
    if key in ("realsense", "ros1-unregistered-tf"):          # separate cameras: the parsed ColorCamera
        assert ds.color_camera is not None
        np.testing.assert_allclose(ds.color_camera.T_color_depth[:3, 3], [-0.015, 0, 0], atol=1e-9)
        here = list(ds.iter_prefetch(device="cpu"))           # registered in the iterating thread (as on CUDA)
        assert len(here) == len(streamed)
        for f, s in zip(streamed, here):
            assert np.array_equal(f.rgb, s.rgb) and np.array_equal(f.color_valid, s.color_valid)
    else:
        assert ds.color_camera is None


def test_realsense_depth_units_come_from_the_file(bags, folder):
    ds = open_dataset(bags["realsense"])                      # no input.depth_scale: Depth Units option
    assert ds.depth_scale == pytest.approx(SCALE, rel=1e-6)
    _same_frames(folder[3], ds[3], ds.color_camera, ds.intrinsics)


def test_jpeg_colour_is_close_and_depth_exact(folder, tmp_path):
    ds = open_dataset(write_bag(folder, tmp_path / "j.bag", color="jpeg", depth_scale=SCALE), input=INPUT)
    for f, s in zip(folder, ds):
        assert np.array_equal(f.depth, s.depth)
        assert np.abs(f.rgb - s.rgb).mean() < 0.05


def test_iteration_streams_instead_of_random_reads(bags, folder, monkeypatch):
    ds = open_dataset(bags["mcap-png-compressedDepth"], input=INPUT)

    def no_random_access(*a, **k):
        raise AssertionError("iteration must stream, not read message by message")
    monkeypatch.setattr(ds.source, "read", no_random_access)
    assert len(list(ds)) == len(folder)
    for f, s in zip(folder, ds.iter_prefetch(workers=2, ahead=3)):    # what lsw run iterates
        _same_frames(f, s)


def test_pairing_tolerance_and_counts(folder, tmp_path):
    """Depth logged 5 ms after colour (same header stamps) pairs by log time within 20 ms but not within
    2 ms; on the header stamps (the default) within 2 ms too; counts are reported."""
    from lsw.io.recordings.bag import BagSource
    from lsw.io.recordings.writer import _Out, _color_message, _depth_message
    path = tmp_path / "skew.bag"
    w = _Out(path, "ros1")
    K = folder.intrinsics
    from lsw.io.recordings.writer import _camera_info
    for n, f in enumerate(folder):
        t = int((f.timestamp + T0) * 1e9)
        w.put("/cam/color/image_raw", t, _color_message(w, t, "c", f.rgb, "rgb8"))
        w.put("/cam/color/camera_info", t, _camera_info(w, t, "c", K.K, K.width, K.height))
        if n != 4:                                            # one colour frame without depth
            w.put("/cam/aligned_depth_to_color/image_raw", t + 5_000_000,
                  _depth_message(w, t, "c", f.depth, "16UC1", SCALE))
    w.close()
    assert set(BagSource(path).topics) == {"/cam/color/image_raw", "/cam/color/camera_info",
                                           "/cam/aligned_depth_to_color/image_raw"}
    for stamp in ("log", "auto"):
        ds = open_dataset(path, input={"depth_scale": SCALE, "stamp": stamp})
        assert ds.pairing["frames"] == 9 and ds.pairing["unpaired_color"] == 1
        assert ds.pairing["stamp"] == ("log times" if stamp == "log" else "header stamps")
        _same_frames(ds[4], folder[5])
    with pytest.raises(ValueError, match="within 0.002 s on their log times"):
        open_dataset(path, input={"max_dt": 0.002, "stamp": "log"})
    assert len(open_dataset(path, input={"max_dt": 0.002})) == 9


def test_lsw_run_on_a_bag_gives_the_folder_trajectory_bit_for_bit(scene, bags, tmp_path):
    from lsw.io.trajectory import read_tum_trajectory
    runs = {}
    for name, src in (("folder", scene), ("bag", bags["ros1-raw"])):
        assert main(["run", str(src), "--out", str(tmp_path / name), *FAST]) == 0
        runs[name] = (read_tum_trajectory(tmp_path / name / "trajectory.txt")[1],
                      json.loads((tmp_path / name / "metrics.json").read_text()))
    assert np.array_equal(runs["bag"][0], runs["folder"][0])
    assert runs["bag"][1]["ate"]["rmse"] == pytest.approx(runs["folder"][1]["ate"]["rmse"], rel=1e-9)
    assert runs["bag"][1]["kind"] == "rosbag"
    # lsw eval reopens the bag with the run's input keys (config.yaml): the same ATE
    assert main(["eval", str(tmp_path / "bag"), "--refine-iterations", "0", "--no-mesh", "--no-lpips",
                 "--no-progress", "--no-report"]) == 0
    ev = json.loads((tmp_path / "bag" / "eval.json").read_text())
    assert ev["ate_rmse_cm"] == pytest.approx(runs["folder"][1]["ate"]["rmse"] * 100, rel=1e-6)


def test_interrupted_bag_run_resumes_with_its_input_keys(bags, tmp_path, monkeypatch):
    """Ctrl-C during frame 3 of a bag run, then ``lsw run --resume``: the dataset is reopened with the
    run's input.* keys and the trajectory equals the uninterrupted run's."""
    from lsw.io.recordings import dataset as rec_dataset
    from lsw.io.trajectory import read_tum_trajectory
    bag = bags["sqlite3-bgr8-32FC1"]
    assert main(["run", str(bag), "--out", str(tmp_path / "ref"), *FAST]) == 0
    calls = []
    decode = rec_dataset.decode_color

    def interrupt_at_frame_3(msg, source):
        calls.append(source)
        if len(calls) == 4:
            signal.raise_signal(signal.SIGINT)
        return decode(msg, source)
    monkeypatch.setattr(rec_dataset, "decode_color", interrupt_at_frame_3)
    out = tmp_path / "run"
    assert main(["run", str(bag), "--out", str(out), *FAST]) == 130
    assert (out / "checkpoint.pkl").is_file()
    monkeypatch.setattr(rec_dataset, "decode_color", decode)
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    ref = read_tum_trajectory(tmp_path / "ref" / "trajectory.txt")[1]
    np.testing.assert_array_equal(read_tum_trajectory(out / "trajectory.txt")[1], ref)


# ---- damage -----------------------------------------------------------------------------------------

def test_no_depth_topic_lists_the_topics(folder, tmp_path):
    from lsw.io.recordings.writer import _Out, _color_message
    path = tmp_path / "colour_only.bag"
    w = _Out(path, "ros1")
    for f in list(folder)[:2]:
        t = int((f.timestamp + T0) * 1e9)
        w.put("/camera/color/image_raw", t, _color_message(w, t, "c", f.rgb, "rgb8"))
    w.close()
    with pytest.raises(ValueError, match=r"colour_only.bag: no depth image topic \(topics: /camera/color/image_raw"):
        open_dataset(path)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 1


def test_unknown_encoding_and_size_mismatch_name_the_message(folder, tmp_path):
    from lsw.io.recordings.writer import _Out, _camera_info, _depth_message, _image
    path = tmp_path / "odd.bag"
    w = _Out(path, "ros1")
    K = folder.intrinsics
    for f in list(folder)[:3]:
        t = int((f.timestamp + T0) * 1e9)
        yuv = np.zeros((K.height, K.width, 2), np.uint8)
        w.put("/cam/color/image_raw", t, _image(w, t, "c", yuv, "yuv422"))
        w.put("/cam/depth/image_raw", t, _depth_message(w, t, "c", f.depth, "16UC1", SCALE))
        w.put("/cam/depth/camera_info", t, _camera_info(w, t, "c", K.K, K.width + 2, K.height))
    w.close()
    with pytest.raises(ValueError, match="no colour image topic"):
        open_dataset(path)
    ds = open_dataset(path, input={"rgb_topic": "/cam/color/image_raw"})
    with pytest.raises(BadFrameError, match=r"/cam/color/image_raw#0: unknown image encoding 'yuv422'"):
        ds[0]
    from lsw.io.recordings.dataset import RecordingDataset
    with pytest.raises(BadFrameError, match="depth is 64x48, its CameraInfo .* says 66x48"):
        RecordingDataset._read_depth(ds, ds._records[0])


def test_unknown_distortion_model_is_refused(folder, tmp_path, monkeypatch):
    from lsw.io.recordings import writer
    orig = writer._camera_info

    def fisheye(*a, **k):
        msg = orig(*a, **k)
        msg.distortion_model = "equidistant"
        return msg
    monkeypatch.setattr(writer, "_camera_info", fisheye)
    path = write_bag(folder, tmp_path / "fish.bag", distortion=[0.1, 0.01, 0, 0, 0], max_frames=2)
    with pytest.raises(ValueError, match="distortion model 'equidistant' is not supported"):
        open_dataset(path)


def test_plumb_bob_distortion_is_undistorted(folder, tmp_path):
    import cv2
    D = np.array([0.05, -0.01, 0.001, 0.0005, 0.0])
    ds = open_dataset(write_bag(folder, tmp_path / "dist.bag", depth_scale=SCALE, distortion=D, max_frames=2),
                      input=INPUT)
    K = folder.intrinsics
    mx, my = cv2.initUndistortRectifyMap(K.K, D, None, K.K, (K.width, K.height), cv2.CV_32FC1)
    expect = cv2.remap(folder[1].depth, mx, my, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    assert np.array_equal(ds[1].depth, expect)


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_truncated_ros1_bag_uses_the_frames_before_the_damage(folder, tmp_path, caplog, compression):
    whole = write_bag(folder, tmp_path / "whole.bag", depth_scale=SCALE, compression=compression, chunk_bytes=30000)
    cut = tmp_path / "cut.bag"
    data = whole.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.6)])
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(cut, input=INPUT)
    assert "cut.bag" in caplog.text and "damaged or cut short" in caplog.text
    assert 2 <= len(ds) < len(folder) and ds.damage
    for f, s in zip(folder, ds):
        _same_frames(f, s)
    _same_frames(ds[1], folder[1])
    assert main(["inspect", str(cut)]) == 0


def test_missing_rosbags_names_the_extra(bags, monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(ValueError, match=r'pip install "lsw\[ros\]"'):
        open_dataset(bags["ros1-raw"])


# ---- inspect, folders, live ---------------------------------------------------------------------------

def test_inspect_recording_and_folder(bags, scene, capsys):
    assert main(["inspect", str(bags["realsense"])]) == 0
    text = capsys.readouterr().out
    for s in ("/device_0/sensor_0/Depth_0/image/data", "<- depth", "<- colour", "64x48 16UC1",
              "a separate camera", "depth scale 5000"):
        assert s in text
    assert main(["inspect", str(bags["ros1-raw"]), "--json", "--set", "input.gt_topic=/ground_truth/pose"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["frames"] == 10 and d["ground_truth"] == 10 and d["registered"]
    used = {r["topic"]: r["used_as"] for r in d["topics"] if r["used_as"]}
    assert used["/camera/color/image_raw"] == "colour" and used["/camera/aligned_depth_to_color/image_raw"] == "depth"
    assert main(["inspect", str(scene)]) == 0
    assert "tum dataset folder, 10 frames" in capsys.readouterr().out


@pytest.mark.parametrize("name,text", [("calibration.txt", "52.5 52.5 31.5 23.5\n"),
                                       ("camera-intrinsics.txt", "52.5 0 31.5\n0 52.5 23.5\n0 0 1\n")])
def test_tum_folder_with_benchmark_intrinsics(scene, folder, tmp_path, name, text):
    d = tmp_path / "seq"
    shutil.copytree(scene, d)
    (d / "intrinsics.yaml").unlink()
    with pytest.raises(ValueError, match="cannot tell the TUM camera"):
        open_dataset(d)
    (d / name).write_text(text)
    ds = open_dataset(d)
    assert ds.intrinsics == folder.intrinsics
    _same_frames(ds[2], folder[2])


def test_tf_ground_truth_is_interpolated_to_the_frame_times(folder, tmp_path):
    """Ground truth on /tf at every other frame time (child frame 'camera'): the frames on a sample take
    it, the others lie on the geodesic between their neighbours."""
    from lsw.io.recordings.dataset import interpolate_poses
    from lsw.io.recordings.writer import _Out, _camera_info, _color_message, _depth_message, _transform
    path = tmp_path / "tf.bag"
    w = _Out(path, "ros1")
    K, T = folder.intrinsics, w.T
    frames = list(folder)
    for n, f in enumerate(frames):
        t = int((f.timestamp + T0) * 1e9)
        w.put("/cam/color/image_raw", t, _color_message(w, t, "c", f.rgb, "rgb8"))
        w.put("/cam/color/camera_info", t, _camera_info(w, t, "c", K.K, K.width, K.height))
        w.put("/cam/aligned_depth_to_color/image_raw", t, _depth_message(w, t, "c", f.depth, "16UC1", SCALE))
        if n % 2 == 0:
            tfs = [T["geometry_msgs/msg/TransformStamped"](header=w.header(t, "world"), child_frame_id=child,
                                                           transform=_transform(w, pose))
                   for child, pose in (("base", np.eye(4)), ("camera", f.c2w_gt))]
            w.put("/tf", t, T["tf2_msgs/msg/TFMessage"](transforms=tfs))
    w.close()
    with pytest.raises(ValueError, match="no usable pose"):
        open_dataset(path, input={"gt_topic": "/tf"})          # two children: which one?
    ds = open_dataset(path, input={"gt_topic": "/tf", "gt_frame": "camera", "depth_scale": SCALE})
    gt = ds.gt_poses
    np.testing.assert_allclose(gt[0::2], folder.gt_poses[0::2], atol=1e-12)
    assert np.all(np.isnan(gt[-1])) and len(frames) % 2 == 0      # after the last sample: none
    stamps = (folder.timestamps * 1e9).astype(np.int64)
    mid = interpolate_poses(stamps[1:2], stamps[0::2], folder.gt_poses[0::2], 10**9)[0]
    np.testing.assert_allclose(gt[1], mid, atol=1e-12)
    assert np.abs(gt[1][:3, 3] - folder.gt_poses[1][:3, 3]).max() < 0.05


def test_colour_of_another_size_is_put_on_the_depth_grid(folder, tmp_path, caplog):
    """Unregistered streams, colour at twice the depth's size, no extrinsics: a ColorCamera of the colour
    stream (identity extrinsic, with a warning) and frames registered onto the depth grid."""
    import cv2
    from lsw.io.recordings.writer import _Out, _camera_info, _color_message, _depth_message
    path = tmp_path / "big_colour.bag"
    w = _Out(path, "ros1")
    K = folder.intrinsics
    Kc = K.scaled(2.0)
    for f in list(folder)[:3]:
        t = int((f.timestamp + T0) * 1e9)
        big = cv2.resize(f.rgb, (Kc.width, Kc.height), interpolation=cv2.INTER_NEAREST)
        w.put("/cam/color/image_raw", t, _color_message(w, t, "cam_color", big, "rgb8"))
        w.put("/cam/color/camera_info", t, _camera_info(w, t, "cam_color", Kc.K, Kc.width, Kc.height))
        w.put("/cam/depth/image_raw", t, _depth_message(w, t, "cam_depth", f.depth, "16UC1", SCALE))
        w.put("/cam/depth/camera_info", t, _camera_info(w, t, "cam_depth", K.K, K.width, K.height))
    w.close()
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(path, input={"depth_scale": SCALE})
        frame = ds[1]
    assert ds.color_camera is not None and ds.color_camera.intrinsics == Kc
    assert np.array_equal(ds.color_camera.T_color_depth, np.eye(4))
    assert "identity assumed" in caplog.text
    assert frame.rgb.shape == (K.height, K.width, 3) and np.array_equal(frame.depth, folder[1].depth)
    # the same camera centre and direction: registration samples the colour image where the depth pixel looks
    ok = frame.color_valid
    assert ok is not None and ok.mean() > 0.9 * (frame.depth > 0).mean()
    assert np.abs(frame.rgb[ok] - folder[1].rgb[ok]).mean() < 0.02


def test_lsw_batch_runs_a_recording_with_its_configs_input_keys(bags, tmp_path):
    """A SPEC listing a bag: each job opens it with its config's input.* keys (here the depth scale and
    the ground-truth topic), so the job's ATE is the one lsw run gives."""
    import csv
    from lsw.batch.driver import run_batch
    from lsw.cli.run import default_preset
    sets = {"mapping.iterations": 3, "mapping.new_submap_iterations": 4, "run.plot": False,
            "input.depth_scale": SCALE, "input.gt_topic": "/ground_truth/pose"}
    spec = tmp_path / "suite.yaml"
    spec.write_text(json.dumps({"datasets": [{"path": str(bags["ros1-raw"]), "max_frames": 3}],
                                "configs": {"fast": {"set": sets}},
                                "eval": {"mesh": False, "report": False, "refine_iterations": 0}}))
    res = run_batch(spec, tmp_path / "out", workers=1, default_preset=default_preset)
    assert res.counts["ok"] == 1, res.counts
    with open(tmp_path / "out" / "results.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert row["status"] == "ok" and int(row["frames"]) == 3 and 0 < float(row["ate_rmse_cm"]) < 20
