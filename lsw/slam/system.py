"""The SLAM pipeline, top-down: one class a newcomer reads first.

    slam = SLAM(config, intrinsics, device="cpu")
    for frame in dataset:                  # or: slam.run(dataset, progress=callback)
        result = slam.step(frame)          # FrameResult: pose, flags, timings
    timestamps, c2w = slam.trajectory()    # (N,), (N,4,4) world poses (loop corrections applied)
    slam.submaps                           # list[Submap]; the last one is active (on the device)
    SLAM(config, intrinsics, observers=[obs])   # obs.on_frame / on_loop_closure / on_finish (SLAMObserver)

Per frame (``step``):
 1. first frame: pose = ground truth (if given and ``tracking.first_pose_from_gt``) or identity;
    otherwise constant-motion init and frame-to-model tracking against the active submap;
 2. if the camera left the active submap (``should_start_new_submap``) and this is a keyframe:
    finish it (Gaussians to the host), hand it to the loop closer, start a new one;
 3. at a keyframe (``mapping.keyframe_selection``): expand + optimise the active submap with it — at once,
    or with ``mapping.overlap`` (not a submap's first keyframe) as a ``MappingJob`` polled around the
    next frames' tracking (CUDA: on its own stream, tracking on a high-priority one) and swapped in
    before frame keyframe + ``mapping.overlap_frames`` (or the next keyframe / submap end), so those
    frames are tracked against the map before this keyframe (lsw.slam.frontend.mapping_job).
Poses are kept in the tracking (submap-local) frame; ``trajectory()`` applies each frame's submap
``T_correction`` (identity until loop closure).
"""
from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from lsw.geometry import project_to_so3
from lsw.kernels.deterministic import set_deterministic
from lsw.slam import records
from lsw.slam.checkpoint import RunInterrupted
from lsw.slam.frontend.mapping import Mapper, is_keyframe
from lsw.slam.submap import Submap, downscale_depth, downscale_rgb, gaussians_on_surface, should_start_new_submap
from lsw.slam.frontend.tracking import Tracker, constant_motion
from lsw.slam.loop.closer import LoopCloser
from lsw.slam.runner import run_sequence

log = logging.getLogger(__name__)


@dataclass
class FrameResult:
    index: int                 # frame index as given by the dataset
    timestamp: float
    c2w: np.ndarray            # (4,4) estimated camera-to-world (world frame, corrections applied)
    tracked: bool              # False: tracking failed, c2w is the constant-motion pose
    reinitialised: bool        # tracking was re-initialised with RGB-D odometry
    is_keyframe: bool
    new_submap: bool           # a new submap started at this frame
    submap_id: int
    tracking_loss: float       # per valid pixel (nan for the first frame)
    tracking_iterations: int   # Adam iterations / Gauss-Newton evaluations (0 for the first frame)
    tracking_s: float
    mapping_s: float           # expansion + optimisation of this keyframe (0 for other frames)
    loop_s: float              # finishing the previous submap + loop closure (0 unless new_submap)
    n_gaussians: int           # in the active submap after this frame
    loop_report: object = None  # what LoopCloser.on_submap_finished returned, if it ran


class SLAMObserver:
    """What a SLAM tells its observers (``SLAM(..., observers=[obs])``, ``slam.add_observer(obs)``), e.g. a
    logger (lsw.viz.rerun_log.RerunLogger). Every method is optional: an observer defines the ones it
    needs; a plain callable is taken as ``on_frame``. Observers run synchronously inside the frame loop
    (the active submap's device Gaussians are those the frame was tracked against) and are not saved in
    checkpoints.
    - ``on_frame(slam, frame, result)``: after each ``step``; ``frame`` the dataset Frame, ``result`` its
      FrameResult, ``slam.last_input`` its (rgb, depth) at the working resolution (``slam.intrinsics``);
    - ``on_loop_closure(slam, report)``: the loop closer ran on a finished submap (LoopClosureReport),
      corrections already applied; during a step it comes before that frame's ``on_frame``;
    - ``on_finish(slam)``: end of the sequence, after ``finish``."""

    def on_frame(self, slam, frame, result) -> None: ...

    def on_loop_closure(self, slam, report) -> None: ...

    def on_finish(self, slam) -> None: ...


class SLAM:
    """Gaussian-splatting RGB-D SLAM front end (LoopSplat/Gaussian-SLAM) with an optional loop closer."""

    def __init__(self, config, intrinsics, device="cpu", observers=()):
        config.validate()           # a Config built or changed in Python: bad values fail here, not mid-run
        # run.deterministic: process-wide switch of the kernels' reductions (CUDA launches), set before any
        # renderer / CUDA graph is built (lsw.kernels.deterministic)
        set_deterministic(config.run.deterministic)
        self.cfg = config
        self.input_intrinsics = intrinsics
        f = int(config.run.downscale)
        self.intrinsics = intrinsics if f == 1 else intrinsics.scaled(1.0 / f)   # lsw.io.types.Intrinsics
        self.device = str(wp.get_device(device))
        self.tracker = Tracker(config.tracking, self.intrinsics, self.device)
        self.mapper = Mapper(config.mapping, self.intrinsics, self.device, seed=config.run.seed)
        self.submaps: list[Submap] = []
        self.results: list[FrameResult] = []
        self._local_c2w: list[np.ndarray] = []    # per frame, submap-local
        self._frame_submap: list[int] = []        # per frame, index into self.submaps
        self._prev = None                          # (rgb, depth) of the previous frame
        self._n_frames = 0
        self._last_kf = None                       # (frame counter, c2w) of the last keyframe
        self._pending = None                       # mapping.overlap: {"apply_at": frame, "job": MappingJob}
        self.loop_closer = self._make_loop_closer()
        self.loop_reports = []
        self.observers = list(observers)           # SLAMObserver-like objects or on_frame callables

    # ------------------------------------------------------------------------------- observers
    def add_observer(self, observer) -> None:
        """Add a SLAMObserver-like object (or an ``on_frame(slam, frame, result)`` callable)."""
        self.observers.append(observer)

    def _notify(self, event: str, *args) -> None:
        for obs in self.__dict__.get("observers", ()):
            fn = getattr(obs, event, None)
            if fn is None and event == "on_frame" and callable(obs):
                fn = obs
            if fn is not None:
                fn(self, *args)

    @property
    def last_input(self):
        """(rgb (H,W,3) float32, depth (H,W) float32 m) of the last stepped frame at the working resolution."""
        return self._prev

    def __getstate__(self):
        state = dict(self.__dict__)
        state["observers"] = []                    # loggers / callbacks are not part of the SLAM state
        # the per-frame records as columns (lsw.slam.records: a save pickles a few arrays, not objects per frame)
        state["results"] = records.to_columns(self.results)
        state["_local_c2w"] = records.stack_poses(self._local_c2w)
        state["_frame_submap"] = np.asarray(self._frame_submap, dtype=np.int64)
        for k in ("_map_stream", "_track_stream", "_map_pool"):     # rebuilt lazily
            state.pop(k, None)
        if self._pending is not None and "job" in self._pending:
            # an overlapped update is computed to its end and saved as its result; it is still swapped in at
            # its frame, so a resumed run is the same as one never saved
            state["_pending"] = {"apply_at": self._pending["apply_at"], "result": self._pending["job"].wait()}
        return state

    def __setstate__(self, state):
        state = dict(state)
        if isinstance(state.get("results"), dict):
            state["results"] = records.from_columns(FrameResult, state["results"])
        state["_local_c2w"] = records.unstack_poses(state.get("_local_c2w", []))
        state["_frame_submap"] = [int(s) for s in state.get("_frame_submap", [])]
        self.__dict__.update(state)
        self.__dict__.setdefault("observers", [])
        self.__dict__.setdefault("_pending", None)
        set_deterministic(self.cfg.run.deterministic)     # a resumed run keeps its reductions (see __init__)

    # ------------------------------------------------------------------------- loop-closure hook
    def _make_loop_closer(self):
        if not self.cfg.loop.enabled:
            return None
        return LoopCloser(self.cfg, self.intrinsics, self.device)

    def _apply_corrections(self, report) -> None:
        """Set ``T_correction`` of submaps from a loop-closure report: ``report.corrections`` (or a
        dict key "corrections"), a mapping submap id → absolute (4,4) correction."""
        corr = getattr(report, "corrections", None)
        if corr is None and isinstance(report, dict):
            corr = report.get("corrections")
        if not corr:
            return
        by_id = {s.id: s for s in self.submaps}
        for sid, T in dict(corr).items():
            T = np.asarray(T, dtype=np.float64)
            if sid in by_id and T.shape == (4, 4) and np.all(np.isfinite(T)):
                by_id[sid].T_correction = T
        # the active submap shares the frame of the last finished one until it is corrected itself
        if len(self.submaps) >= 2 and self.submaps[-2].id in corr and self.submaps[-1].id not in corr:
            self.submaps[-1].T_correction = np.array(self.submaps[-2].T_correction)

    # ------------------------------------------------------------------------------- one frame
    def preprocess(self, frame):
        """(rgb, depth) of a Frame at the working resolution (``run.downscale``, ``run.max_depth``)."""
        rgb = np.asarray(frame.rgb, np.float32)
        depth = np.asarray(frame.depth, np.float32)
        if rgb.shape[:2] != (self.input_intrinsics.height, self.input_intrinsics.width) or depth.shape != rgb.shape[:2]:
            raise ValueError(f"frame {frame.index}: image size {rgb.shape[:2]}/{depth.shape} does not match the "
                             f"intrinsics ({self.input_intrinsics.height}, {self.input_intrinsics.width})")
        f = int(self.cfg.run.downscale)
        if f > 1:
            rgb, depth = downscale_rgb(rgb, f), downscale_depth(depth, f)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        if self.cfg.run.max_depth > 0:
            depth[depth > self.cfg.run.max_depth] = 0.0
        return np.ascontiguousarray(rgb), depth

    def step(self, frame) -> FrameResult:
        """Track and (at keyframes) map one frame; returns its FrameResult."""
        rgb, depth = self.preprocess(frame)
        j = self._n_frames
        map_s = self._advance_mapping(j)        # an overlapped update: swapped in if due, else polled
        t0 = time.perf_counter()
        tracked, reinit, loss, iters = True, False, float("nan"), 0
        if j == 0:
            gt = getattr(frame, "c2w_gt", None)
            use_gt = self.cfg.tracking.first_pose_from_gt and gt is not None and np.all(np.isfinite(gt))
            c2w = np.array(gt, dtype=np.float64) if use_gt else np.eye(4)
            c2w[:3, :3] = project_to_so3(c2w[:3, :3])   # e.g. 7-Scenes poses are rigid only to ~1e-4
            c2w[3] = (0.0, 0.0, 0.0, 1.0)
        else:
            prev2 = self._local_c2w[-2] if j >= 2 else None
            c2w_init = constant_motion(self._local_c2w[-1], prev2)
            active = self.submaps[-1]
            if len(active) == 0:
                c2w, tracked = c2w_init, False
                log.warning("frame %d: active submap is empty; using the constant-motion pose", frame.index)
            else:
                with self._tracking_scope():
                    res = self.tracker.track(active.gaussians, rgb, depth, c2w_init,
                                             prev_frame=self._prev, c2w_prev=self._local_c2w[-1])
                c2w, tracked, reinit, loss, iters = res.c2w, res.ok, res.reinitialised, res.loss, res.iterations
                if not tracked:
                    log.warning("frame %d: tracking failed; using the constant-motion pose%s", frame.index,
                                "; starting a new submap from it" if self.cfg.tracking.recovery else "")
        tracking_s = time.perf_counter() - t0
        map_s += self._advance_mapping(None)

        t1 = time.perf_counter()
        # recovery (tracking.recovery): a frame whose tracking failed starts a new submap (mapped from it)
        restart = j > 0 and not tracked and self.cfg.tracking.recovery and len(self.submaps[-1]) > 0
        last_j, last_c2w = self._last_kf or (0, None)
        is_kf = is_keyframe(j, c2w, last_c2w, j - last_j, self.cfg.mapping) or restart
        new_submap, report = False, None
        loop_s = 0.0
        if is_kf:                               # (a restart is a keyframe)
            self._apply_mapping()               # the previous keyframe's update first (it maps the same submap)
        if j == 0:
            self._start_submap(j, c2w)
            new_submap = True
        elif restart or (is_kf and should_start_new_submap(self.submaps[-1], c2w, j, self.cfg.submaps)):
            t_loop = time.perf_counter()
            report = self._finish_active()
            loop_s = time.perf_counter() - t_loop
            self._start_submap(j, c2w)
            if self.cfg.submaps.carry_over and not restart:
                self._carry_over(self.submaps[-2], self.submaps[-1], c2w, depth)
            new_submap = True
        if is_kf:
            sm = self.submaps[-1]
            if self.cfg.mapping.overlap and sm.keyframe_ids and not new_submap:
                self._start_mapping(sm, int(frame.index), rgb, depth, c2w, j)
            else:                               # a submap's first keyframe is mapped before the next frame
                self.mapper.add_keyframe(sm, int(frame.index), rgb, depth, c2w)
            self._last_kf = (j, c2w)
        mapping_s = map_s + (time.perf_counter() - t1 - loop_s if is_kf or new_submap else 0.0)

        self._local_c2w.append(c2w)
        self._frame_submap.append(len(self.submaps) - 1)
        self._prev = (rgb, depth)
        self._n_frames += 1
        active = self.submaps[-1]
        result = FrameResult(index=int(frame.index), timestamp=float(frame.timestamp),
                             c2w=active.T_correction @ c2w, tracked=bool(tracked), reinitialised=bool(reinit),
                             is_keyframe=bool(is_kf), new_submap=bool(new_submap), submap_id=int(active.id),
                             tracking_loss=float(loss), tracking_iterations=int(iters), tracking_s=float(tracking_s),
                             mapping_s=float(mapping_s), loop_s=float(loop_s), n_gaussians=int(len(active)),
                             loop_report=report)
        self.results.append(result)
        self._notify("on_frame", frame, result)
        return result

    # --------------------------------------------------------------- overlapped mapping (mapping.overlap)
    def _start_mapping(self, submap, frame_id: int, rgb, depth, c2w, j: int) -> None:
        """Start the update of keyframe ``frame_id`` as a MappingJob on the mapping stream (CUDA) and worker
        thread; it is swapped in before frame j + ``mapping.overlap_frames`` (``_advance_mapping``)."""
        from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415
        from lsw.slam.frontend.mapping_job import MappingJob  # noqa: PLC0415
        if self.__dict__.get("_map_pool") is None:
            self._map_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lsw-mapping")
        dev = wp.get_device(self.device)
        if dev.is_cuda and self.__dict__.get("_map_stream") is None:
            self._map_stream = wp.Stream(dev)
        job = MappingJob(self.mapper.keyframe_stages(submap, frame_id, rgb, depth, c2w, pool=self._map_pool),
                         stream=self.__dict__.get("_map_stream"))
        self._pending = {"apply_at": j + int(self.cfg.mapping.overlap_frames), "job": job}
        job.poll()

    def _tracking_scope(self):
        """While an overlapped update runs on CUDA: tracking on a high-priority stream of its own, so its
        kernels are scheduled before the update's waiting ones (otherwise the device's current stream)."""
        if self._pending is None or "job" not in self._pending or not wp.get_device(self.device).is_cuda:
            return contextlib.nullcontext()
        if self.__dict__.get("_track_stream") is None:
            self._track_stream = wp.Stream(wp.get_device(self.device), priority=-1)
        return wp.ScopedStream(self._track_stream)

    def _advance_mapping(self, j) -> float:
        """Swap in the pending update if frame ``j`` is its frame, else poll it (j None: poll only);
        returns the seconds spent."""
        if self._pending is None:
            return 0.0
        t0 = time.perf_counter()
        if j is not None and j >= self._pending["apply_at"]:
            self._apply_mapping()
        elif "job" in self._pending:
            self._pending["job"].poll()
        return time.perf_counter() - t0

    def _apply_mapping(self) -> None:
        """Finish the pending update (blocking) and swap its Gaussians into the active submap."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        _, g = pending["job"].wait() if "job" in pending else pending["result"]
        if g is not None:
            self.submaps[-1].gaussians = g

    def _start_submap(self, j: int, c2w: np.ndarray) -> None:
        T = np.array(self.submaps[-1].T_correction) if self.submaps else np.eye(4)
        self.submaps.append(Submap(id=len(self.submaps), T_correction=T, first_frame=j))
        self.mapper.reset_cache()

    def _carry_over(self, old: Submap, new: Submap, c2w: np.ndarray, depth: np.ndarray) -> None:
        """``submaps.carry_over``: seed ``new`` with the Gaussians of the finished ``old`` on the surface the
        frame (local ``c2w``, working-resolution ``depth``) sees; both share the tracking frame."""
        carried = gaussians_on_surface(old.host_gaussians(), c2w, self.intrinsics, depth)
        if len(carried["means"]):
            new.gaussians = carried
        log.debug("submap %d starts with %d Gaussians of submap %d", new.id, len(carried["means"]), old.id)

    def _finish_active(self):
        """Finish the active submap (Gaussians to the host) and hand it to the loop closer;
        returns the loop closer's report (None without one)."""
        sm = self.submaps[-1]
        sm.finish(self.cfg.submaps.max_keyframe_side)
        self.mapper.reset_cache()
        if self.loop_closer is None:
            return None
        report = self.loop_closer.on_submap_finished(sm)
        self.loop_reports.append(report)
        self._apply_corrections(report)
        self._notify("on_loop_closure", report)
        return report

    def finish(self) -> None:
        """End of sequence: finish the active submap (Gaussians to the host, loop closer run; an
        offline loop closer runs its single pass here)."""
        self._apply_mapping()
        if self.submaps and not self.submaps[-1].finished:
            self._finish_active()
            offline = hasattr(self.loop_closer, "finalize") and not self.loop_closer.cfg.online
            if self.loop_closer is not None and offline and hasattr(self.loop_closer, "finalize"):
                report = self.loop_closer.finalize()
                self.loop_reports.append(report)
                self._apply_corrections(report)
                self._notify("on_loop_closure", report)
            self._notify("on_finish")

    # ----------------------------------------------------------------------------- whole runs
    def run(self, dataset, progress=None, checkpointer=None) -> list[FrameResult]:
        """Step through ``dataset`` (an iterable of Frames) and finish the last submap, with the frame
        loop of ``lsw run`` (``lsw.slam.runner.run_sequence``): ``progress(result)`` is called after each
        frame; ``checkpointer`` (e.g. ``lsw.slam.checkpoint.RunCheckpointer``) saves the state every N
        frames. Ctrl-C / SIGTERM stop after the current frame (saved by the checkpointer) and raise
        ``lsw.slam.checkpoint.RunInterrupted`` (a KeyboardInterrupt). Returns the FrameResults."""
        run = run_sequence(self, dataset, checkpointer=checkpointer, progress=progress)
        if run.interrupted:
            raise RunInterrupted(getattr(checkpointer, "path", None), len(self.results), run.signum)
        return self.results

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(timestamps (N,), c2w (N,4,4)) of all frames so far, loop corrections applied."""
        ts = np.array([r.timestamp for r in self.results], dtype=np.float64)
        if not self._local_c2w:
            return ts, np.zeros((0, 4, 4))
        c2w = np.stack([self.submaps[s].T_correction @ T for s, T in zip(self._frame_submap, self._local_c2w)])
        return ts, c2w

    @property
    def timings(self) -> dict:
        """Per-frame tracking seconds (frames after the first), per-keyframe mapping seconds, and the
        seconds spent finishing submaps + loop closure."""
        return {"tracking_s": [r.tracking_s for r in self.results[1:]],
                "mapping_s": [r.mapping_s for r in self.results if r.is_keyframe],
                "loop_s": float(sum(r.loop_s for r in self.results))}
