"""``lsw synth OUT``: write a synthetic RGB-D loop sequence (TUM layout) with exact ground truth; with
``--sensor kinect1 --from-frames DIR`` the sensor-like benchmark (a mesh fused from real frames, rendered
along their path as a Kinect v1 with a separate colour camera; lsw.eval.sensor_mesh)."""
from __future__ import annotations

import time


def add_parser(subparsers):
    p = subparsers.add_parser(
        "synth", help="write a synthetic RGB-D loop sequence (TUM layout + ground truth mesh)",
        description="Ray cast a furnished, textured room along a looping camera path and write it in the TUM "
                    "RGB-D layout (rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt) with intrinsics.yaml, "
                    "mesh.ply and scene.yaml.")
    p.add_argument("out", metavar="OUT", help="output folder (must be empty or absent unless --overwrite)")
    p.add_argument("--size", choices=("tiny", "small", "bench"), default="small",
                   help="tiny: 64x48, 10 frames; small: 160x120, 60 frames, one loop (default); "
                        "bench: 640x480, 600 frames, two loops")
    p.add_argument("--seed", type=int, default=0, help="scene colours/clutter and sensor noise (default 0)")
    p.add_argument("--no-noise", dest="noise", action="store_false",
                   help="exact depth (no Kinect-like noise or holes) and noise-free colour")
    p.add_argument("--holes", action="store_true",
                   help="add Kinect-like missing-depth regions: drifting blobs, dark / specular-looking and far "
                        "surfaces, IR-shadow bands beside depth edges (off by default)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="sequence length other than the size's (the same camera path cut short or continued "
                        "periodically, e.g. --size small --frames 2000 for a long run)")
    p.add_argument("--device", default=None, help="Warp device for ray casting, e.g. cpu or cuda:0 (default: Warp's)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier sequence in OUT")
    g = p.add_argument_group("sensor-like benchmark (--sensor kinect1)")
    g.add_argument("--sensor", choices=("kinect1",), default=None,
                   help="render a mesh fused from real frames (--from-frames) as a Kinect v1: disparity noise and "
                        "1/8-px quantisation, IR shadows, edge/grazing/range dropouts, a separate colour camera "
                        "with exposure drift; writes color_camera.yaml (exact) beside the TUM layout")
    g.add_argument("--from-frames", metavar="DIR", default=None,
                   help="real RGB-D frames with reference poses (e.g. a 7-Scenes folder): the mesh and the path")
    g.add_argument("--source-frames", type=int, default=None, metavar="N", help="use only the first N of them")
    g.add_argument("--voxel", type=float, default=0.012, help="TSDF voxel of the fused mesh [m] (default 0.012)")
    g.add_argument("--fuse-stride", type=int, default=1, help="fuse every k-th source frame (default 1)")
    g.add_argument("--color-stride", type=int, default=5, help="texture from every k-th source frame (default 5)")
    g.add_argument("--subdivide", type=int, default=1, metavar="K",
                   help="midpoint-subdivide the fused mesh K times before texturing (default 1)")
    g.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian smoothing of the path [frames] (default 0: the reference poses as they are)")
    g.add_argument("--mesh", default=None, metavar="PLY",
                   help="render this coloured mesh (e.g. an earlier benchmark's mesh.ply) instead of fusing one; "
                        "--from-frames still gives the path")
    g.add_argument("--registered-color", action="store_true",
                   help="control variant: the colour camera is the depth camera (registered colour)")
    g.add_argument("--color-camera", default=None, metavar="YAML",
                   help="the colour camera's truth from a color_camera.yaml (default: the Kinect-v1-like one)")
    g.add_argument("--model-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a lsw.io.kinect_v1.KinectV1Model parameter, e.g. gain_steps=0 (repeatable)")
    g.add_argument("--jpeg-quality", type=int, default=None, metavar="Q", help="write colour as JPEG of quality Q")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from lsw.io.console import progress as progress_display
    from lsw.io.synthetic import SIZES, generate_sequence

    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.sensor is not None or args.from_frames is not None:
        return run_sensor(args)
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    cfg = SIZES[args.size]
    frames = cfg["frames"] if args.frames is None else args.frames
    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            bar = progress_display(total, desc=f"synth {args.size}", unit="frame", leave=False)
        bar.update(done - bar.n)

    t0 = time.perf_counter()
    try:
        out = generate_sequence(args.out, size=args.size, seed=args.seed, noise=args.noise, device=args.device,
                                overwrite=args.overwrite, progress=progress, holes=args.holes, frames=args.frames)
    finally:
        if bar is not None:
            bar.close()
    print(f"wrote {frames} frames {cfg['width']}x{cfg['height']} ({args.size}, seed {args.seed}, "
          f"{'noisy' if args.noise else 'exact'} depth{' with holes' if args.holes else ''}) to {out} in "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


def run_sensor(args) -> int:
    """``lsw synth OUT --sensor kinect1 --from-frames DIR``."""
    from lsw.eval.sensor_mesh import make_sensor_benchmark
    from lsw.io.sensor_bench import KINECT_DEPTH_INTRINSICS

    if args.sensor is None or args.from_frames is None:
        raise ValueError("--sensor kinect1 and --from-frames DIR go together")
    for name in ("fuse_stride", "color_stride"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.voxel > 0 or args.smooth < 0 or not 0 <= args.subdivide <= 3:
        raise ValueError(f"--voxel must be > 0, --smooth >= 0 and --subdivide in 0..3, got {args.voxel}, "
                         f"{args.smooth} and {args.subdivide}")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    model = sensor_model(args.model_set)
    cam = None
    if args.color_camera is not None:
        from lsw.io.color_camera import read_color_camera

        cam = read_color_camera(args.color_camera)
    t0 = time.perf_counter()
    out, info = make_sensor_benchmark(
        args.from_frames, args.out, frames=args.frames, voxel_size=args.voxel, fuse_stride=args.fuse_stride,
        color_stride=args.color_stride, smooth_sigma=args.smooth, seed=args.seed, jpeg_quality=args.jpeg_quality,
        device=args.device or "cpu", overwrite=args.overwrite, max_source_frames=args.source_frames,
        subdivide=args.subdivide, registered_color=args.registered_color, mesh_file=args.mesh, model=model,
        color_camera=cam)
    mesh = (f"mesh {args.mesh}" if args.mesh else
            f"mesh fused from {info['fused_frames']} frames at {info['voxel_size_m']} m")
    print(f"wrote {info['path']['frames']} frames {KINECT_DEPTH_INTRINSICS.width}x{KINECT_DEPTH_INTRINSICS.height} (kinect1 sensor model, seed {args.seed}, "
          f"{'registered' if args.registered_color else 'separate'} colour camera; {mesh}, {info['vertices']} "
          f"vertices) to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def sensor_model(settings):
    """KinectV1Model with ``KEY=VALUE`` settings (values parsed as YAML scalars/lists); ValueError naming a bad key."""
    import dataclasses

    import yaml

    from lsw.io.kinect_v1 import KinectV1Model

    fields = {f.name: f.default for f in dataclasses.fields(KinectV1Model)}
    values = {}
    for item in settings:
        key, sep, raw = item.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"--model-set {item!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(fields))}")
        val = yaml.safe_load(raw)
        val = tuple(val) if isinstance(val, list) else val
        want = fields[key]
        numeric = isinstance(val, (int, float)) and not isinstance(val, bool)
        ok = (isinstance(val, bool) if isinstance(want, bool) else
              (isinstance(val, int) and numeric) if isinstance(want, int) else
              numeric if isinstance(want, float) else
              isinstance(val, tuple) and len(val) == len(want) and all(isinstance(v, (int, float)) for v in val))
        if not ok:
            raise ValueError(f"--model-set {item!r}: {key} expects a value like {want!r}")
        values[key] = val
    return KinectV1Model(**values)
