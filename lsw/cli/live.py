"""SLAM on a live camera for ``lsw run --camera realsense --out DIR`` (and ``--camera-file REC.bag``: the
same path with the SDK playing a recording): frames as they arrive; frames that arrive while SLAM is busy
are dropped (counted and reported); Ctrl-C ends the run and writes every output (trajectory, submaps,
metrics with a ``live`` record, report)."""
from __future__ import annotations

import sys
from pathlib import Path


def live_slam(camera, cfg, device, out, progress=True):
    """Run SLAM on ``camera`` (an object with ``intrinsics``, ``realtime``, ``read()``, ``name``/``kind``/
    ``root`` for the metrics) and write the outputs into ``out``. Returns (slam, metrics)."""
    import warp as wp

    from lsw.eval.run_outputs import collect_metrics, write_outputs
    from lsw.io.live import FrameGrabber
    from lsw.slam.live import run_live
    from lsw.slam.system import SLAM
    wp.config.quiet = True
    wp.init()
    slam = SLAM(cfg, camera.intrinsics, device=device)
    grabber = FrameGrabber(camera.read, realtime=camera.realtime)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(unit="frame", desc=getattr(camera, "name", "camera"), file=sys.stderr)

    def on_frame(result):
        bar.set_postfix({"dropped": grabber.dropped, "G": result.n_gaussians}, refresh=False)
        bar.update(1)
    run = run_live(slam, grabber, progress=on_frame if bar is not None else None)
    if bar is not None:
        bar.close()
    if not slam.results:
        raise ValueError(f"{getattr(camera, 'name', 'camera')}: no frame arrived")
    metrics = collect_metrics(slam, run.gts, run.wall_s, camera, cfg)
    metrics["live"] = dict(grabber.stats(), stopped_by_user=run.stopped_by_user)
    write_outputs(Path(out), slam, run.gts, metrics, cfg)
    return slam, metrics


class CameraInput:
    """The camera as the metrics see a dataset: name, kind, root."""

    def __init__(self, cam, name, root):
        self.cam, self.name, self.kind, self.root = cam, name, "realsense-live", root
        self.intrinsics, self.realtime, self.read = cam.intrinsics, cam.realtime, cam.read
