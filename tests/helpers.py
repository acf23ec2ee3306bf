"""Helpers shared by several test modules (imported as ``from helpers import ...``; pytest puts tests/ on
sys.path)."""
from __future__ import annotations


def tiny_capacity_at_begin(monkeypatch):
    """Every StepHarness.begin sets a far too small fixed capacity (16 intersections): the next renders
    overflow; the capacity the harness raises after the overflow is kept until the next begin."""
    from lsw.slam.harness import StepHarness
    begin = StepHarness.begin

    def tiny_begin(self, count=0, key=None):
        begin(self, count, key)
        if self.fixed is not None:
            self.fixed.set_capacity(16)
            self.invalidate()

    monkeypatch.setattr(StepHarness, "begin", tiny_begin)


def tiny_lsw_run(root):
    """A real ``lsw run`` (library path of the CLI) on the tiny synthetic scene, 8 frames with few
    iterations, under the folder ``root``: (scene folder, run folder, SLAM, per-frame ground-truth c2w)."""
    from lsw.cli.run import _prepare_out, run_slam
    from lsw.config import load_config
    from lsw.io import synthetic as synth
    from lsw.io.datasets import open_dataset
    scene = synth.generate_sequence(root / "scene", size="tiny", seed=0)
    ds = open_dataset(scene, max_frames=8)
    cfg = load_config("demo", overrides=["tracking.iterations=10", "mapping.iterations=8",
                                         "mapping.new_submap_iterations=15", "mapping.keyframe_every=4"])
    out = _prepare_out(root / "run", overwrite=False)
    slam, _ = run_slam(ds, cfg, device="cpu", progress=False, out=out)
    return scene, out, slam, [ds[i].c2w_gt for i in range(len(ds))]


def fast_recording_run(depth_scale: float) -> list:
    """``lsw run`` arguments for a quick CPU run (6 frames, few iterations) on a recording of the tiny
    synthetic scene written with ``depth_scale`` and ground truth on /ground_truth/pose."""
    return ["--config", "demo", "--no-progress", "--max-frames", "6", "--set", "tracking.iterations=10",
            "--set", "mapping.iterations=8", "--set", "mapping.new_submap_iterations=15",
            "--set", "mapping.keyframe_every=4", "--set", "run.plot=false",
            "--set", f"input.depth_scale={depth_scale}", "--set", "input.gt_topic=/ground_truth/pose"]
