"""A SLAM run as a rerun recording (``lsw run --rrd FILE``) or a live rerun view (``lsw run --viz``).

    logger = RerunLogger.to_file("run.rrd", every=1)      # or .live() / .live("web") / .live("rerun+http://...")
    slam = SLAM(cfg, intrinsics, observers=[logger])      # any SLAMObserver: on_frame / on_loop_closure / on_finish
    slam.run(dataset); logger.close()

Timeline ``frame`` (the dataset frame index). Entities (world = the SLAM world frame, metres; cameras OpenCV):
- ``world/camera`` Transform3D (c2w of the frame, loop corrections applied), ``world/camera/image`` Pinhole
  (the working-resolution intrinsics, static), ``world/camera/image/rgb`` Image and ``.../depth`` DepthImage:
  the input at the working resolution; ``render/rgb`` and ``render/depth``: the active submap rendered at
  the tracked pose (depth = Σ T α z / Σ T α where the rendered opacity > 0.5, else 0);
- ``world/trajectory/estimated/NNN`` the estimated camera path as it was estimated online, in pieces of
  ``TRAIL_PIECE`` frames (so a frame re-logs at most one short strip); ``world/trajectory/ground_truth/NNN``
  the ground truth (if present) in the estimate's world frame (aligned at the first frame with ground truth);
  ``world/trajectory/corrected`` the whole path after each pose-graph optimisation;
- ``world/map/active`` the active submap's Gaussian centres (at most ``max_points``, uniformly subsampled,
  coloured, opacity > 0.1) after each logged keyframe; ``world/map/submap_NNN`` each finished submap
  (at most ``max_points // 2``), re-logged in the corrected frame after each PGO;
- ``world/loop_edges`` a line between the two submaps' keyframe centres per loop edge (green: kept by the
  latest PGO, red: rejected) when one is added or a PGO ran; ``events`` a TextLog line per loop-closure call;
- ``metrics/tracking_loss``, ``metrics/tracking_iterations``, ``metrics/time_s`` (three series: tracking,
  mapping, loop closure), ``metrics/gaussians``, ``metrics/ate_cm`` (live ATE after rigid alignment, frames
  with ground truth). Depth images are uint16 millimetres.

Scalars, the camera pose and the trajectory are logged every frame; images, the render and the map every
``every``-th frame (keyframes: the map at the first keyframe after every ``every`` frames). The render is
one forward pass of the active submap at the working resolution, made only for the frames logged.
"""
from __future__ import annotations

import logging
import uuid
from pathlib import Path

import numpy as np

from lsw.geometry import invert_pose
from lsw.viz import require

log = logging.getLogger(__name__)

TRAIL_PIECE = 128          # frames per logged piece of the estimated / ground-truth path


def _rerun(feature: str = "--rrd / --viz"):
    return require("rerun", feature)


def _u8(rgb) -> np.ndarray:
    return (np.clip(np.asarray(rgb, np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _subsample(n: int, k: int, seed: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))


def _has_display() -> bool:
    import os
    import sys
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _world_up(c2w) -> str:
    """Name of the rerun ViewCoordinates whose up axis is nearest to the camera's up (−y of an OpenCV camera)."""
    up = -np.asarray(c2w)[:3, 1]
    k = int(np.argmax(np.abs(up)))
    return f"RIGHT_HAND_{'XYZ'[k]}_{'UP' if up[k] > 0 else 'DOWN'}"


class _Trail:
    """A growing path logged in pieces of TRAIL_PIECE points (consecutive pieces share an end point)."""

    def __init__(self, entity: str, color):
        self.entity, self.color = entity, color
        self.piece, self.points = 0, []

    def add(self, rec, rr, p, log_now: bool) -> None:
        self.points.append(np.asarray(p, np.float32))
        full = len(self.points) >= TRAIL_PIECE
        if log_now or full:
            self.flush(rec, rr)
        if full:
            self.piece, self.points = self.piece + 1, [self.points[-1]]

    def flush(self, rec, rr) -> None:
        if len(self.points) >= 2:
            rec.log(f"{self.entity}/{self.piece:03d}", rr.LineStrips3D([np.stack(self.points)], colors=[self.color],
                                                                       radii=rr.Radius.ui_points(1.5)))


class RerunLogger:
    """SLAMObserver writing to a rerun RecordingStream ``recording`` (see the module doc for what is
    logged). ``every``: images, render and map every N-th frame (>= 1); ``max_points``: Gaussian centres
    of the active submap per log; ``render``: log the render at the tracked pose; ``jpeg_quality``: JPEG
    compress the colour images (None: lossless)."""

    def __init__(self, recording, *, every: int = 1, max_points: int = 20000, render: bool = True,
                 jpeg_quality: int | None = None):
        if int(every) < 1:
            raise ValueError(f"viz every: must be >= 1, got {every}")
        if int(max_points) < 0:
            raise ValueError(f"viz max_points: must be >= 0, got {max_points}")
        self.rr = _rerun()
        self.rec = recording
        self.every, self.max_points, self.render = int(every), int(max_points), bool(render)
        self.jpeg_quality = jpeg_quality
        self._n = 0                       # frames seen
        self._static_done = False
        self._last_map_log = None         # frame counter of the last active-map log
        self._pending = []                # loop-closure reports not yet logged (logged at the next frame)
        self._gt_to_world = None          # (4,4): ground-truth world → SLAM world
        self._gts = []                    # per frame: ground-truth c2w (SLAM world) or None
        self._est = _Trail("world/trajectory/estimated", (255, 140, 0))
        self._gt = _Trail("world/trajectory/ground_truth", (60, 120, 255))
        self._closed = False
        self.viewer_url, self.ports = None, ()     # set by live() when it serves the web viewer

    # ------------------------------------------------------------------------------ construction
    @classmethod
    def blueprint(cls):
        """The default layout: the 3D world, input / render images, the scalars."""
        rrb = _rerun().blueprint
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="map and trajectory"),
            rrb.Vertical(rrb.Grid(rrb.Spatial2DView(origin="world/camera/image/rgb", name="input rgb"),
                                  rrb.Spatial2DView(origin="render/rgb", name="render rgb"),
                                  rrb.Spatial2DView(origin="world/camera/image/depth", name="input depth"),
                                  rrb.Spatial2DView(origin="render/depth", name="render depth")),
                         rrb.TimeSeriesView(origin="metrics", name="metrics"),
                         rrb.TextLogView(origin="events", name="loop closure")),
            column_shares=[3, 2]))

    @classmethod
    def _stream(cls):
        rr = _rerun()
        return rr.RecordingStream("lsw", recording_id=str(uuid.uuid4()))

    @classmethod
    def to_file(cls, path, **kwargs) -> "RerunLogger":
        """Logger writing the recording to the .rrd file ``path`` (its folder must exist; overwritten)."""
        path = Path(path)
        if not path.parent.is_dir():
            raise FileNotFoundError(f"--rrd {path}: folder {path.parent} does not exist")
        if path.is_dir():
            raise ValueError(f"--rrd {path}: is a folder, expected a .rrd file name")
        rec = cls._stream()
        rec.save(str(path), default_blueprint=cls.blueprint())
        return cls(rec, **kwargs)

    @classmethod
    def live(cls, url: str | None = None, web_port: int = 9090, grpc_port: int = 9876, **kwargs) -> "RerunLogger":
        """Logger streaming to a rerun viewer. ``url``: connect to that viewer (e.g.
        ``rerun+http://127.0.0.1:9876/proxy`` of a ``rerun`` started elsewhere); None: spawn the native viewer
        when there is a display, else (or with ``url="web"``) serve the web viewer from this process
        (``web_port``; data on ``grpc_port``, at most 1 GiB kept for late viewers): ``viewer_url`` says where."""
        rr = _rerun()
        rec = cls._stream()
        viewer_url, ports = None, ()
        if url and url != "web":
            rec.connect_grpc(url, default_blueprint=cls.blueprint())
        elif url == "web" or not _has_display():
            try:
                grpc = rec.serve_grpc(grpc_port=grpc_port, default_blueprint=cls.blueprint())
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc)
            except Exception as exc:
                raise OSError(f"--viz: could not serve the rerun web viewer on ports {web_port} / {grpc_port} "
                              f"({exc})") from None
            viewer_url, ports = f"http://localhost:{web_port}/", (web_port, grpc_port)
        else:
            try:
                rec.spawn(default_blueprint=cls.blueprint())
            except Exception as exc:
                raise OSError(f"--viz: could not start the rerun viewer ({exc}); write a file with --rrd FILE "
                              f"or use --viz web") from None
        logger = cls(rec, **kwargs)
        logger.viewer_url, logger.ports = viewer_url, ports
        return logger

    def close(self) -> None:
        """Flush and close the recording (idempotent). A viewer that went away is a warning, not an error."""
        if not self._closed:
            self._closed = True
            try:
                self.rec.flush(timeout_sec=30.0)
            except RuntimeError as exc:
                log.warning("rerun: could not deliver the whole recording (%s)", exc)
            self.rec.disconnect()

    # ------------------------------------------------------------------------------ observer
    def on_frame(self, slam, frame, result) -> None:
        rr, rec = self.rr, self.rec
        j = self._n
        self._n += 1
        rec.set_time("frame", sequence=int(result.index))
        if not self._static_done:
            self._log_static(slam, result)
        thin = j % self.every == 0
        R, t = result.c2w[:3, :3], result.c2w[:3, 3]
        rec.log("world/camera", rr.Transform3D(translation=t, mat3x3=R))
        self._est.add(rec, rr, t, log_now=thin)
        self._log_ground_truth(frame, result, thin)
        self._log_scalars(slam, result, thin)
        if thin:
            self._log_images(slam, result)
        if result.new_submap and len(slam.submaps) >= 2:
            self._log_submap(slam.submaps[-2])        # just finished
        if result.is_keyframe and (self._last_map_log is None or j - self._last_map_log >= self.every
                                   or result.new_submap):
            self._log_active_map(slam)
            self._last_map_log = j
        for report in self._pending:
            self._log_loop(slam, report)
        self._pending = []

    def on_loop_closure(self, slam, report) -> None:
        self._pending.append(report)   # logged at the frame it happened in (its on_frame follows)

    def on_finish(self, slam) -> None:
        self._est.flush(self.rec, self.rr)        # the whole path, whatever the thinning
        self._gt.flush(self.rec, self.rr)
        for report in self._pending:
            self._log_loop(slam, report)
        self._pending = []
        if slam.submaps:
            self._log_submap(slam.submaps[-1])
        self.rec.log("world/map/active", self.rr.Clear(recursive=False))

    # ------------------------------------------------------------------------------ pieces
    def _log_static(self, slam, result) -> None:
        rr, rec = self.rr, self.rec
        it = slam.intrinsics
        rec.log("world", getattr(rr.ViewCoordinates, _world_up(result.c2w)), static=True)
        rec.log("world/camera/image", rr.Pinhole(focal_length=[it.fx, it.fy], principal_point=[it.cx, it.cy],
                                                 width=it.width, height=it.height,
                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.2),
                static=True)
        rec.log("metrics/time_s", rr.SeriesLines(names=["tracking", "mapping", "loop closure"]), static=True)
        self._static_done = True

    def _log_ground_truth(self, frame, result, thin: bool) -> None:
        gt = getattr(frame, "c2w_gt", None)
        ok = gt is not None and np.all(np.isfinite(gt))
        if ok and self._gt_to_world is None:
            self._gt_to_world = result.c2w @ invert_pose(np.asarray(gt, np.float64))
        g = self._gt_to_world @ np.asarray(gt, np.float64) if ok else None
        self._gts.append(g)
        if g is not None:
            self._gt.add(self.rec, self.rr, g[:3, 3], log_now=thin)

    def _log_scalars(self, slam, result, thin: bool) -> None:
        rr, rec = self.rr, self.rec
        vals = {"metrics/tracking_loss": result.tracking_loss, "metrics/tracking_iterations": result.tracking_iterations,
                "metrics/gaussians": result.n_gaussians}
        for name, v in vals.items():
            if np.isfinite(v):
                rec.log(name, rr.Scalars(float(v)))
        rec.log("metrics/time_s", rr.Scalars([result.tracking_s, result.mapping_s, result.loop_s]))
        if thin and len(self._gts) >= 3 and all(g is not None for g in self._gts):
            from lsw.eval.run_outputs import ate_summary
            _, est = slam.trajectory()
            try:
                rec.log("metrics/ate_cm", rr.Scalars(100.0 * ate_summary(est, np.stack(self._gts))["rmse"]))
            except (ValueError, np.linalg.LinAlgError) as exc:   # degenerate alignment: no figure this frame
                log.debug("live ATE failed: %s", exc)

    def _image(self, rgb):
        img = self.rr.Image(_u8(rgb))
        return img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else img

    def _depth(self, depth):
        mm = np.clip(np.asarray(depth, np.float32) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
        return self.rr.DepthImage(mm, meter=1000.0)

    def _log_images(self, slam, result) -> None:
        rec = self.rec
        images = slam.last_input
        if images is not None:
            rgb, depth = images
            rec.log("world/camera/image/rgb", self._image(rgb))
            rec.log("world/camera/image/depth", self._depth(depth))
        active = slam.submaps[-1] if slam.submaps else None
        if self.render and active is not None and not active.finished and len(active) > 0:
            from lsw.eval.global_map import render_views
            local = invert_pose(active.T_correction) @ result.c2w      # the pose the frame was tracked at
            color, depth, _ = render_views(active.gaussians, slam.intrinsics, local)
            rec.log("render/rgb", self._image(color))
            rec.log("render/depth", self._depth(depth))

    def _centres(self, g: dict, T, k: int, seed: int):
        """(positions (M,3), colours (M,3) uint8) of at most k Gaussians with opacity > 0.1, world frame."""
        keep = np.flatnonzero(np.asarray(g["opacity_logits"]).reshape(-1) > -2.197)   # sigmoid > 0.1
        keep = keep[_subsample(len(keep), k, seed)]
        means = np.asarray(g["means"], np.float64)[keep]
        T = np.asarray(T, np.float64)
        return (means @ T[:3, :3].T + T[:3, 3]).astype(np.float32), _u8(np.asarray(g["colors"])[keep])

    def _points(self, entity: str, pos, col) -> None:
        self.rec.log(entity, self.rr.Points3D(pos, colors=col, radii=self.rr.Radius.ui_points(2.0)))

    def _log_active_map(self, slam) -> None:
        active = slam.submaps[-1]
        if len(active) == 0 or active.finished or self.max_points == 0:
            return
        g = active.gaussians
        host = {"means": g.means.numpy(), "colors": g.colors.numpy(), "opacity_logits": g.opacity_logits.numpy()}
        self._points("world/map/active", *self._centres(host, active.T_correction, self.max_points, active.id))

    def _log_submap(self, sm) -> None:
        if self.max_points == 0 or len(sm) == 0:
            return
        self._points(f"world/map/submap_{sm.id:03d}",
                     *self._centres(sm.host_gaussians(), sm.T_correction, max(1, self.max_points // 2), sm.id))

    def _log_loop(self, slam, report) -> None:
        """A loop-closure report: the finished submap's map, new loop edges, the corrected path after a PGO."""
        rr, rec = self.rr, self.rec
        by_id = {s.id: s for s in slam.submaps}
        new = [c for c in getattr(report, "candidates", ()) if getattr(c, "registered", False)]
        text = report.summary() if hasattr(report, "summary") else str(report)
        rec.log("events", rr.TextLog(text, level="INFO"))
        if report.pgo_ran:
            _, c2w = slam.trajectory()
            if len(c2w) >= 2:
                rec.log("world/trajectory/corrected", rr.LineStrips3D([c2w[:, :3, 3].astype(np.float32)],
                                                                      colors=[(0, 200, 120)],
                                                                      radii=rr.Radius.ui_points(2.0)))
            for sm in slam.submaps[:-1]:
                if sm.finished:
                    self._log_submap(sm)
        if new or report.pgo_ran:
            self._log_loop_edges(slam, by_id)

    def _log_loop_edges(self, slam, by_id) -> None:
        edges = getattr(slam.loop_closer, "loop_edges", None) or []
        strips, colors = [], []
        for e in edges:
            a, b = by_id.get(e.P), by_id.get(e.Q)
            if a is None or b is None or not a.keyframe_c2w or not b.keyframe_c2w:
                continue
            pa = a.world_keyframe_c2w()[:, :3, 3].mean(axis=0)
            pb = b.world_keyframe_c2w()[:, :3, 3].mean(axis=0)
            strips.append(np.stack([pa, pb]).astype(np.float32))
            colors.append((40, 220, 40) if e.kept else (230, 40, 40))
        if strips:
            self.rec.log("world/loop_edges", self.rr.LineStrips3D(strips, colors=colors,
                                                                  radii=self.rr.Radius.ui_points(3.0)))
