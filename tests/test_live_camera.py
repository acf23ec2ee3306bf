"""The live-camera path: frames pushed through SLAM.step as they arrive, stale frames dropped and counted,
Ctrl-C ending the run with every output written; the RealSense SDK playing a RealSense-layout bag through
the same path (``lsw run --camera realsense --camera-file``)."""
from __future__ import annotations

import json
import signal
import sys
import threading
import time

import numpy as np
import pytest

from lsw.cli import main
from lsw.io.datasets import open_dataset
from lsw.io.live import FrameGrabber

FAST = ["tracking.iterations=10", "mapping.iterations=8", "mapping.new_submap_iterations=15",
        "mapping.keyframe_every=4", "run.plot=false"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("live") / "tiny", size="tiny", seed=0)


class FakeCamera:
    """A camera delivering the scene's frames (``every`` seconds apart when realtime); after ``stop_after``
    frames it raises SIGINT in the main thread, as Ctrl-C would."""

    def __init__(self, scene, realtime=False, every=0.0, stop_after=None, limit=None):
        self.ds = open_dataset(scene)
        self.frames = iter(list(self.ds)[:limit])
        self.intrinsics, self.realtime, self.every = self.ds.intrinsics, realtime, every
        self.stop_after, self.sent = stop_after, 0
        self.name, self.kind, self.root = "fake", "camera", None

    def read(self):
        if self.stop_after is not None and self.sent == self.stop_after:
            signal.raise_signal(signal.SIGINT)
        time.sleep(self.every)
        self.sent += 1
        return next(self.frames, None)


def test_grabber_drops_stale_frames_and_counts_them():
    produced = iter(range(40))

    def read():
        time.sleep(0.002)
        k = next(produced, None)
        if k is None:
            return None
        from lsw.io.types import Frame
        return Frame(index=99, timestamp=float(k), rgb=np.zeros((2, 2, 3)), depth=np.zeros((2, 2)))
    g = FrameGrabber(read, realtime=True)
    got = []
    for f in g:
        got.append(f)
        time.sleep(0.02)                      # a slow consumer
    assert [f.index for f in got] == list(range(len(got)))
    stamps = [f.timestamp for f in got]
    assert stamps == sorted(stamps) and g.dropped > 0 and g.received == 40
    assert g.delivered + g.dropped == 40


def test_grabber_stop_ends_the_iteration():
    from lsw.io.types import Frame

    def read():
        time.sleep(0.001)
        return Frame(index=0, timestamp=0.0, rgb=np.zeros((2, 2, 3)), depth=np.zeros((2, 2)))
    g = FrameGrabber(read)
    threading.Timer(0.05, g.stop).start()
    n = sum(1 for _ in g)
    g.close()
    assert n >= 1 and g.stopped


def test_live_slam_on_played_back_frames_is_the_dataset_run(scene, tmp_path):
    """realtime=False (a file): no frame dropped, the same trajectory as run_slam over the dataset."""
    from lsw.cli.live import live_slam
    from lsw.cli.run import run_slam
    from lsw.config import load_config
    cfg = load_config("demo", overrides=FAST)
    cam = FakeCamera(scene, limit=6)
    (tmp_path / "live").mkdir()
    slam, m = live_slam(cam, cfg, "cpu", tmp_path / "live", progress=False)
    assert m["live"] == {"received": 6, "processed": 6, "dropped": 0, "realtime": False, "stopped_by_user": False}
    ref, _ = run_slam(open_dataset(scene, max_frames=6), cfg, progress=False)
    np.testing.assert_array_equal(slam.trajectory()[1], ref.trajectory()[1])
    assert (tmp_path / "live" / "trajectory.txt").is_file()


def test_ctrl_c_ends_a_live_run_and_writes_every_output(scene, tmp_path):
    from lsw.cli.live import live_slam
    from lsw.config import load_config
    cfg = load_config("demo", overrides=FAST)
    cam = FakeCamera(scene, realtime=True, every=0.01, stop_after=4)
    out = tmp_path / "live"
    out.mkdir()
    slam, m = live_slam(cam, cfg, "cpu", out, progress=False)
    assert m["live"]["stopped_by_user"] and 1 <= m["live"]["processed"] <= 4
    assert m["live"]["received"] >= m["live"]["processed"]
    assert m["live"]["processed"] + m["live"]["dropped"] <= m["live"]["received"]
    for name in ("trajectory.txt", "metrics.json", "config.yaml"):
        assert (out / name).is_file()
    assert json.loads((out / "metrics.json").read_text())["live"]["stopped_by_user"] is True
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_camera_without_the_sdk_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    assert main(["run", "--camera", "realsense", "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    assert 'pip install "lsw[realsense]"' in capsys.readouterr().err


def test_realsense_sdk_plays_a_bag_through_the_live_path(scene, tmp_path):
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) writes the test recording")
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (lsw[realsense]) is not installed for this platform")
    from lsw.io.recordings.writer import write_bag
    bag = write_bag(open_dataset(scene, max_frames=6), tmp_path / "rs.bag", layout="realsense")
    out = tmp_path / "run"
    args = ["run", "--camera", "realsense", "--camera-file", str(bag), "--out", str(out), "--no-progress",
            "--config", "demo", "--set", "input.camera_align=false", *[a for kv in FAST for a in ("--set", kv)]]
    assert main(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["live"]["processed"] == 6 and m["live"]["dropped"] == 0
    # the SDK's frames are the recording's: the same trajectory as lsw run on the bag itself
    from lsw.io.trajectory import read_tum_trajectory
    ref = tmp_path / "ref"
    assert main(["run", str(bag), "--out", str(ref), "--no-progress", "--config", "demo",
                 *[a for kv in FAST for a in ("--set", kv)]]) == 0
    a, b = read_tum_trajectory(out / "trajectory.txt")[1], read_tum_trajectory(ref / "trajectory.txt")[1]
    assert np.abs(a - b).max() < 1e-3
