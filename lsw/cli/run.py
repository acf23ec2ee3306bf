"""``lsw run DATASET_DIR --out DIR`` and ``lsw demo``: run the SLAM front end (+ loop closure when the
preset enables it) and write the trajectory (TUM), submaps (3DGS PLY), metrics.json and a plot.

Outputs in DIR: trajectory.txt, submaps/submap_NNN.ply, metrics.json, trajectory.png, config.yaml.
While a run (or ``--resume``) writes DIR it holds DIR/.lsw-run.lock (lsw.io.run_lock: a second run on the
same DIR is refused); every file is written atomically (lsw.io.atomic), so a full disk or a read-only DIR
stops the run with one line and leaves the last checkpoint and the files already written intact.
"""
from __future__ import annotations

import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lsw.io import console

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("run", help="run SLAM on an RGB-D dataset folder",
                              description="Run SLAM on DATASET_DIR and write trajectory, submaps, metrics and a plot.")
    p.add_argument("dataset", metavar="DATASET", nargs="?", default=None,
                   help="TUM / Replica / ScanNet / ScanNet++ / 7-Scenes folder, or a recording: ROS 1 .bag, ROS 2 "
                        "bag folder / .mcap, RealSense SDK .bag (needs lsw[ros]; topics: --set input.*) (not with "
                        "--resume or --camera)")
    p.add_argument("--config", default=None, help="preset name (tum, replica, scannet, scannetpp, synthetic: the fast "
                   "front end; tum-paper, replica-paper, ...: the paper's settings; cpu; demo) or YAML file; "
                   "default: chosen from the dataset kind")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default cpu; with --resume "
                   "the saved one)")
    p.add_argument("--out", default=None, help="output folder (must be empty unless --overwrite); required "
                   "unless --resume")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--stride", type=int, default=1, help="use every S-th frame")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set mapping.iterations=50 (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="save the full SLAM state to OUT/checkpoint.pkl every N frames (default 0: only on "
                        "Ctrl-C); deleted when the run finishes")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue the interrupted run in RUN_DIR from its checkpoint.pkl (same dataset, "
                        "config and options) and write its outputs there")
    p.add_argument("--camera", default=None, choices=["realsense"],
                   help="run on a live camera (needs lsw[realsense]); Ctrl-C ends the run and writes every output")
    p.add_argument("--camera-file", default=None, metavar="BAG",
                   help="with --camera realsense: play this RealSense SDK recording through the SDK instead of a "
                        "connected camera (as fast as SLAM takes frames)")
    add_viz_arguments(p)
    p.set_defaults(func=run)

    d = subparsers.add_parser("demo", help="generate the synthetic loop scene and run SLAM on it (< 5 min on CPU)",
                              description="Generate the small synthetic loop scene, run SLAM with the demo preset "
                                          "and print the metrics.")
    d.add_argument("--out", default=None, help="output folder (default: a temporary folder)")
    d.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    d.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    d.add_argument("--overwrite", action="store_true")
    d.add_argument("--no-progress", action="store_true")
    add_viz_arguments(d)
    d.set_defaults(func=run_demo)


_PRESET_FOR_KIND = {"tum": "tum", "replica": "replica", "scannet": "scannet", "scannetpp": "scannetpp",
                    "7scenes": "tum", "generic": "tum", "rosbag": "tum", "realsense": "tum"}


def default_preset(ds) -> str:
    """Preset for a dataset: by kind, and 'synthetic' for folders written by ``lsw synth``
    (TUM layout with the generator's scene.yaml and intrinsics.yaml)."""
    return preset_for(ds.kind, Path(getattr(ds, "root", ".")))


def preset_for(kind: str, root: Path) -> str:
    """:func:`default_preset` of a dataset folder ``root`` of ``kind`` (before it is opened)."""
    if kind == "tum" and (root / "scene.yaml").is_file() and (root / "intrinsics.yaml").is_file():
        return "synthetic"
    return _PRESET_FOR_KIND.get(kind, "base")


def _prepare_out(out, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    from lsw.io.run_lock import LOCK_NAME
    if out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()) and not overwrite:
        raise ValueError(f"--out {out}: folder is not empty (pass --overwrite to write into it)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "submaps").mkdir(exist_ok=True)
    return out


def add_viz_arguments(p) -> None:
    """--rrd / --viz / --viz-every (lsw.viz.rerun_log; the optional viz extra)."""
    p.add_argument("--rrd", default=None, metavar="FILE", help="write a rerun recording of the run (input and "
                   "rendered images, trajectories, map, scalars, loop closures; needs lsw[viz])")
    p.add_argument("--viz", nargs="?", const="", default=None, metavar="URL|web",
                   help="stream the run to a live rerun viewer: spawn one (without a display, or with 'web': "
                        "serve the web viewer on port 9090, data on 9876), or connect to URL (needs lsw[viz])")
    p.add_argument("--viz-every", type=int, default=1, metavar="N",
                   help="with --rrd / --viz: log images, the render and the map every N-th frame (default 1)")


def check_viz_arguments(args) -> bool:
    """Whether --rrd / --viz were given; bad values or a missing viz extra: one-line errors before any work."""
    if getattr(args, "rrd", None) is None and getattr(args, "viz", None) is None:
        return False
    if args.rrd is not None and args.viz is not None:
        raise ValueError("--rrd and --viz: give one (a file, or a live viewer)")
    if args.viz_every < 1:
        raise ValueError(f"--viz-every must be >= 1, got {args.viz_every}")
    if args.rrd is not None and not Path(args.rrd).resolve().parent.is_dir():
        raise FileNotFoundError(f"--rrd {args.rrd}: folder {Path(args.rrd).resolve().parent} does not exist")
    from lsw.viz import require
    require("rerun", "--rrd" if args.rrd is not None else "--viz")
    return True


def make_viz_logger(args):
    """The RerunLogger that --rrd / --viz ask for, or None."""
    if not check_viz_arguments(args):
        return None
    from lsw.viz.rerun_log import RerunLogger
    if args.rrd is not None:
        return RerunLogger.to_file(args.rrd, every=args.viz_every)
    logger = RerunLogger.live(args.viz or None, every=args.viz_every)
    if logger.viewer_url:
        web, grpc = logger.ports
        print(f"lsw run: rerun web viewer at {logger.viewer_url} (on a remote machine forward both ports: "
              f"ssh -N -L {web}:localhost:{web} -L {grpc}:localhost:{grpc} HOST)", file=sys.stderr)
    return logger


def run_slam(dataset, cfg, device="cpu", progress=True, out=None, checkpoint_every=0, resume=None,
             run_info=None, observers=()) -> tuple[object, dict]:
    """Run SLAM over ``dataset``; if ``out`` is a folder, write the outputs there. Returns (slam, metrics).

    Checkpoints (``lsw.slam.checkpoint``): with ``out``, the state is saved to ``out/checkpoint.pkl``
    every ``checkpoint_every`` frames and on Ctrl-C / SIGTERM (which stop after the current frame, write
    the partial outputs and raise ``RunInterrupted``); ``resume`` (a ``Checkpoint``) continues from one.
    ``run_info`` (dataset path and options) is stored in the checkpoints for ``lsw run --resume``;
    ``observers``: SLAMObservers (lsw.slam.system) added to the SLAM, e.g. an lsw.viz RerunLogger."""
    import warp as wp

    from lsw.eval.run_outputs import ate_summary, collect_metrics, write_outputs
    from lsw.slam.checkpoint import RunCheckpointer, RunInterrupted
    from lsw.slam.runner import resume_point, run_sequence
    from lsw.slam.system import SLAM
    wp.init()
    if resume is not None:
        slam, where = resume.slam, resume_point(resume)
    else:
        slam, where = SLAM(cfg, dataset.intrinsics, device=device), {}
    for obs in observers:
        slam.add_observer(obs)
    gts = where.setdefault("gts", [])
    if out is not None and cfg.run.plot:   # the report's matplotlib, imported while the frames run
        from lsw.eval.plots import preload
        preload()
    ckpt = RunCheckpointer(out, checkpoint_every or 0, run_info) if out is not None else None
    bar = None
    if progress:
        try:
            total = len(dataset)
        except TypeError:
            total = None
        bar = console.progress(total, desc=getattr(dataset, "name", "slam"), unit="frame",
                               initial=where.get("start", 0))

    def on_frame(r):
        post = {"kf": sum(x.is_keyframe for x in slam.results), "submaps": len(slam.submaps), "G": r.n_gaussians}
        have = [g is not None for g in gts]
        if all(have) and len(gts) >= 3 and (len(gts) % 5 == 0):
            try:
                _, est = slam.trajectory()
                post["ATE"] = f"{ate_summary(est, np.stack(gts))['rmse'] * 100:.2f}cm"
            except Exception as exc:  # a progress figure must never stop a run
                log.debug("live ATE failed: %s", exc)
        bar.update(1, post)

    try:   # log lines go through the display's writer (lsw.io.console): the bar stays whole
        run = run_sequence(slam, dataset, **where, checkpointer=ckpt, progress=on_frame if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    metrics = collect_metrics(slam, gts, run.wall_s, dataset, cfg)
    if out is not None:
        write_outputs(Path(out), slam, gts, metrics, cfg)     # with run.plot: report.html and the figures
    if run.interrupted:
        raise RunInterrupted(ckpt.path if ckpt is not None else None, len(slam.results), run.signum)
    if ckpt is not None:
        ckpt.remove()
    return slam, metrics


def format_metrics(m: dict) -> str:
    """Short human-readable table of a metrics dict."""
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)
    rows = [("frames / keyframes / submaps", f"{m['frames']} / {m['keyframes']} / {m['submaps']}"),
            ("resolution", f"{m['resolution'][0]}x{m['resolution'][1]}"),
            ("Gaussians", str(m["gaussians"]))]
    if "ate" in m:
        rows.append(("ATE RMSE", f"{f(m['ate']['rmse'] * 100 if m['ate']['rmse'] is not None else None, '.2f')} cm"))
    kr = m["keyframe_render"]
    rows += [("keyframe PSNR", f"{f(kr['psnr'], '.2f')} dB"), ("keyframe SSIM", f(kr["ssim"], ".3f")),
             ("keyframe depth L1", f"{f(kr['depth_l1'] * 100 if kr['depth_l1'] is not None else None, '.2f')} cm"),
             ("tracking / frame", f"{m['timing']['tracking_s_mean']:.3f} s"),
             ("mapping / keyframe", f"{m['timing']['mapping_s_mean']:.3f} s"),
             ("tracking failures", str(len(m["tracking_failures"]))),
             *([("loop closure", f"{m['loop_closure']['pgo_runs']} PGO runs, {m['loop_closure']['loop_edges']} loop edges kept")]
               if "loop_closure" in m else []),
             ("wall time", f"{m['wall_s']:.1f} s ({m['device']})")]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


def run(args) -> int:
    from lsw.io.color_camera import camera_record
    check_viz_arguments(args)
    if args.resume is not None:
        return _resume(args)
    if args.camera is not None or args.camera_file is not None:
        return run_camera(args)
    if args.dataset is None or args.out is None:
        raise ValueError("lsw run needs DATASET (a folder or recording) and --out DIR (or --resume RUN_DIR)")
    check_run_counts(args)
    ds, cfg = open_with_config(args.dataset, args.config, args.overrides, args.stride, args.max_frames)
    from lsw.io.run_lock import RunLock
    with RunLock(args.out):        # one writer per --out (refused while another run writes it)
        out = _prepare_out(args.out, args.overwrite)
        device = args.device or "cpu"
        info = {"dataset": str(Path(args.dataset).resolve()), "stride": args.stride, "max_frames": args.max_frames,
                "dataset_len": len(ds), "checkpoint_every": args.checkpoint_every or 0,
                "color_camera": camera_record(ds.color_camera)}
        return _run_and_report(ds, cfg, device, args, out, info, resume=None)


def check_run_counts(args) -> None:
    """--checkpoint-every / --stride / --max-frames in range (one-line errors before any work)."""
    if args.checkpoint_every is not None and args.checkpoint_every < 0:
        raise ValueError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")


def open_with_config(dataset, config, overrides, stride=1, max_frames=None):
    """(dataset, Config) for ``lsw run``: a folder is opened first and picks its preset; a recording needs
    the config first (its ``input`` section names topics and tolerances; default preset tum)."""
    from lsw.config import load_config
    from lsw.io.datasets import detect_kind, open_dataset
    from lsw.io.recordings import is_recording
    if not Path(dataset).exists():
        raise FileNotFoundError(f"DATASET {dataset}: no such folder or recording")
    if is_recording(dataset):
        cfg = load_config(config or "tum", overrides=overrides)
    else:   # a folder: its kind picks the preset, whose input section (the colour camera) opens it
        cfg = load_config(config or preset_for(detect_kind(dataset), Path(dataset)), overrides=overrides)
    return open_dataset(dataset, stride=stride, max_frames=max_frames, input=cfg.input), cfg


def _run_and_report(ds, cfg, device, args, out, info, resume) -> int:
    """run_slam + the summary; Ctrl-C / SIGTERM: exit code 130 / 143 with the state saved; out of memory:
    one line."""
    from lsw.slam import checkpoint
    logger = make_viz_logger(args)
    try:
        _, m = run_slam(ds, cfg, device=device, progress=not args.no_progress, out=out,
                        checkpoint_every=info["checkpoint_every"], resume=resume, run_info=info,
                        observers=[logger] if logger is not None else [])
    except checkpoint.RunInterrupted as exc:
        print(f"lsw run: {exc}; continue with: lsw run --resume {out}", file=sys.stderr)
        return exc.exit_code
    except (RuntimeError, MemoryError) as exc:
        if not checkpoint.is_out_of_memory(exc):
            raise
        raise checkpoint.out_of_memory_error(exc, device, out / checkpoint.CHECKPOINT_NAME) from None
    except OSError as exc:     # a full disk / read-only folder (lsw.io.atomic): say what can be resumed
        from lsw.io.atomic import WRITE_ERRNOS
        ck_path = out / checkpoint.CHECKPOINT_NAME
        if exc.errno not in WRITE_ERRNOS or not ck_path.is_file():
            raise
        frames = checkpoint.checkpoint_info(ck_path)["frames"]
        raise type(exc)(exc.errno, f"{exc.strerror}; the last checkpoint ({ck_path}, {frames} frames) is intact: "
                                   f"once the folder is writable, continue with 'lsw run --resume {out}'") from None
    finally:
        if logger is not None:
            logger.close()
    if args.rrd is not None:
        log.info("lsw run: rerun recording %s (open with: rerun %s)", args.rrd, args.rrd)
    print(f"lsw run: {ds.name} ({ds.kind}, preset {cfg.name}) -> {out}")
    print(format_metrics(m))
    return 0


def run_camera(args) -> int:
    """``lsw run --camera realsense [--camera-file BAG] --out DIR`` (lsw.cli.live)."""
    from lsw.cli.live import CameraInput, live_slam
    from lsw.config import load_config
    from lsw.io.realsense import RealSenseCamera
    from lsw.io.run_lock import RunLock
    if args.dataset is not None or args.resume is not None:
        raise ValueError("--camera: do not pass DATASET or --resume (the camera is the input)")
    if args.camera_file is not None and args.camera is None:
        raise ValueError("--camera-file needs --camera realsense")
    if args.out is None:
        raise ValueError("--camera needs --out DIR")
    cfg = load_config(args.config or "tum", overrides=args.overrides)
    inp = cfg.input
    with RunLock(args.out):
        out = _prepare_out(args.out, args.overwrite)
        cam = RealSenseCamera(inp.camera_width, inp.camera_height, inp.camera_fps, align=inp.camera_align,
                              playback=args.camera_file)
        name = Path(args.camera_file).stem if args.camera_file else "realsense"
        try:
            _, m = live_slam(CameraInput(cam, name, args.camera_file), cfg, args.device or "cpu", out,
                             progress=not args.no_progress)
        finally:
            cam.close()
    live = m["live"]
    print(f"lsw run: {name} (camera, preset {cfg.name}) -> {out}; {live['processed']} frames processed, "
          f"{live['dropped']} dropped while SLAM was busy"
          + (" (stopped with Ctrl-C)" if live["stopped_by_user"] else ""))
    print(format_metrics(m))
    return 0


def _resume(args) -> int:
    """``lsw run --resume RUN_DIR``: the saved config, dataset and options; only --device (where the
    arrays are restored), --checkpoint-every and --no-progress may be given."""
    from lsw.slam import checkpoint
    given = [name for name, v in (("DATASET_DIR", args.dataset), ("--out", args.out), ("--config", args.config),
                                  ("--set", args.overrides), ("--max-frames", args.max_frames),
                                  ("--stride", args.stride != 1 or None)) if v]
    if given:
        raise ValueError(f"--resume continues with the saved dataset, config and options; do not pass "
                         f"{', '.join(given)}")
    from lsw.io.run_lock import RunLock
    if not Path(args.resume).is_dir():
        raise FileNotFoundError(f"--resume {args.resume}: no such folder")
    with RunLock(args.resume, create=False):     # not while another run (or resume) writes the folder
        ck, ds = checkpoint.open_resume(args.resume, device=args.device)
        info = dict(ck.extra["run"])
        if args.checkpoint_every is not None:
            if args.checkpoint_every < 0:
                raise ValueError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
            info["checkpoint_every"] = args.checkpoint_every
        out = Path(args.resume)
        log.info("lsw run: resuming %s at frame %d of %d (%d frames done)", out, ck.extra["next_index"], len(ds),
                 len(ck.slam.results))
        return _run_and_report(ds, ck.slam.cfg, ck.slam.device, args, out, info, resume=ck)


def run_demo(args) -> int:
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.io.synthetic import generate_sequence
    cfg = load_config("demo", overrides=args.overrides)
    check_viz_arguments(args)
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="lsw_demo_")
        out = Path(tmp.name) / "run"
        out.mkdir()
        (out / "submaps").mkdir()
        scene_dir = Path(tmp.name) / "scene"
    else:
        out = _prepare_out(args.out, args.overwrite)
        scene_dir = out / "scene"
    t0 = time.perf_counter()
    log.info("lsw demo: generating the synthetic loop scene ...")
    scene = generate_sequence(scene_dir, size="small", seed=0)
    ds = open_dataset(scene)
    log.info("lsw demo: %d frames %dx%d, running SLAM (preset demo) on %s ...", len(ds), ds.intrinsics.width,
             ds.intrinsics.height, args.device)
    logger = make_viz_logger(args)
    try:
        _, m = run_slam(ds, cfg, device=args.device, progress=not args.no_progress, out=out,
                        observers=[logger] if logger is not None else [])
    finally:
        if logger is not None:
            logger.close()
    print(f"lsw demo: done in {time.perf_counter() - t0:.1f} s" + (f", outputs in {out}" if tmp is None else ""))
    print(format_metrics(m))
    if tmp is not None:
        tmp.cleanup()
    return 0
